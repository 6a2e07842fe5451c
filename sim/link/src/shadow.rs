//! `flowactor eval --oracle <rung> --shadow <model>`: a model artifact run beside an oracle on
//! every observation of the oracle's episodes, its chunks measured against the oracle's and never
//! executed.
//!
//! What it is for: telling a policy that is inaccurate from a policy that sees something else in
//! closed loop than in training. The oracle keeps the arms on the expert's path, so the model is
//! asked about exactly the states its demonstrations cover, through the live observation path
//! (the simulator's frames, the bridge's assembler, the runtime); its errors here should match its
//! validation figures on held-out demonstration frames. Errors far above them point at the
//! observation path (cameras, depth, proprioception), errors lowest at a shifted step at the
//! chunk's timing.
//!
//! What it must never do: send the model's chunks to the controller.

use flowactor_bridge::control::TimedChunk;
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use super::quantile;

/// Shifts (in chunk steps) at which the model's step `i` is compared with the oracle's `i + s`.
pub const SHIFTS: [isize; 3] = [-1, 0, 1];
/// An oracle step whose openness is inside this range and below the step before it is mid-grasp:
/// the scripted experts hold the tool still while the gripper closes, so these steps' positions
/// are the grasp pose.
const CLOSING: (f64, f64) = (0.05, 0.95);

/// How far a model's chunks are from the oracle's, over every compared step and arm.
#[derive(Debug, Clone, Default)]
pub struct ShadowStats {
    /// Per shift in [`SHIFTS`]: tool position errors (metres) over each chunk's inner steps (all but
    /// the first and the last, so that every shift compares the same model steps).
    pub position_m: [Vec<f64>; SHIFTS.len()],
    /// Tool rotation errors at shift 0 (radians).
    pub rotation_rad: Vec<f64>,
    /// Gripper openness errors at shift 0 (absolute).
    pub openness: Vec<f64>,
    /// Position errors at shift 0 of the first step only (metres).
    pub first_step_m: Vec<f64>,
    /// Position errors at shift 0 on the oracle's steps mid-grasp (see [`CLOSING`]; metres).
    pub grasp_m: Vec<f64>,
    /// Their horizontal and vertical parts, and the step index of each in its chunk.
    pub grasp_xy_m: Vec<f64>,
    pub grasp_z_m: Vec<f64>,
    pub grasp_step: Vec<usize>,
    pub grasp_hand: Vec<usize>,
    /// Per chunk with a mid-grasp step, per hand: how close the model's chunk comes to the
    /// oracle's grasp position at any of its steps (metres), with the hand. Small where the model
    /// knows the place but not the time, large where it does not know the place.
    pub grasp_reach_m: Vec<(usize, f64)>,
    /// Model steps that failed.
    pub errors: u64,
}

fn rotation(q: &[f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(q[3], q[0], q[1], q[2]))
}

impl ShadowStats {
    /// Adds one observation's pair of chunks (the same observation, the same step time).
    pub fn compare(&mut self, model: &TimedChunk, oracle: &TimedChunk) {
        let hands = model.hands.min(oracle.hands);
        let steps = model.actions.len().min(oracle.actions.len());
        for hand in 0..hands {
            let mut grasp_at = None;
            for i in 0..steps {
                let m = &model.actions[i][hand];
                for (k, &s) in SHIFTS.iter().enumerate() {
                    let Some(j) = i.checked_add_signed(s).filter(|&j| j < steps) else { continue };
                    // Every shift is compared over the same model steps, so their medians compare.
                    if i == 0 || i + 1 == steps {
                        continue;
                    }
                    let o = &oracle.actions[j][hand];
                    self.position_m[k].push((Vector3::from(m.position) - Vector3::from(o.position)).norm());
                }
                let o = &oracle.actions[i][hand];
                let d = (Vector3::from(m.position) - Vector3::from(o.position)).norm();
                if i == 0 {
                    self.first_step_m.push(d);
                }
                let before = if i == 0 { None } else { Some(oracle.actions[i - 1][hand].gripper_openness) };
                let g = o.gripper_openness;
                if before.is_some_and(|b| g < b) && g > CLOSING.0 && g < CLOSING.1 {
                    self.grasp_m.push(d);
                    self.grasp_xy_m.push((m.position[0] - o.position[0]).hypot(m.position[1] - o.position[1]));
                    self.grasp_z_m.push(m.position[2] - o.position[2]);
                    self.grasp_step.push(i);
                    self.grasp_hand.push(hand);
                    grasp_at.get_or_insert(o.position);
                }
                self.rotation_rad.push(rotation(&m.rotation_xyzw).angle_to(&rotation(&o.rotation_xyzw)));
                self.openness.push((m.gripper_openness - o.gripper_openness).abs());
            }
            if let Some(g) = grasp_at {
                let reach = model.actions[..steps]
                    .iter()
                    .map(|a| (Vector3::from(a[hand].position) - Vector3::from(g)).norm())
                    .fold(f64::INFINITY, f64::min);
                self.grasp_reach_m.push((hand, reach));
            }
        }
    }

    /// One line for people.
    pub fn summary(&self) -> String {
        let within = |v: &[f64], m: f64| 100.0 * v.iter().filter(|&&x| x <= m).count() as f64 / v.len().max(1) as f64;
        let shifts: Vec<String> = SHIFTS
            .iter()
            .zip(&self.position_m)
            .map(|(s, v)| format!("{s:+}: {:.1} mm", 1e3 * quantile(v, 0.5)))
            .collect();
        let all = &self.position_m[1];
        let hands = self.grasp_hand.iter().copied().max().map_or(0, |h| h + 1);
        let per_hand: Vec<String> = (0..hands)
            .map(|h| {
                let v: Vec<f64> =
                    self.grasp_m.iter().zip(&self.grasp_hand).filter(|&(_, &g)| g == h).map(|(&d, _)| d).collect();
                let reach: Vec<f64> = self.grasp_reach_m.iter().filter(|r| r.0 == h).map(|r| r.1).collect();
                format!(
                    "{h}: {:.1} mm over {} steps, nearest step of the chunk to the grasp {:.1} mm",
                    1e3 * quantile(&v, 0.5),
                    v.len(),
                    1e3 * quantile(&reach, 0.5)
                )
            })
            .collect();
        let early: Vec<f64> =
            self.grasp_m.iter().zip(&self.grasp_step).filter(|&(_, &i)| i < 2).map(|(&d, _)| d).collect();
        format!(
            "model beside the oracle: tool position error (inner steps) median {:.1} mm, p90 {:.1} mm, {:.1}% within 1 cm, {:.1}% within 5 mm \
             (first step median {:.1} mm; mid-grasp, where the oracle's gripper closes on a still tool: median {:.1} mm, {:.1}% within 1 cm, {} steps, \
             horizontal median {:.1} mm, height above the oracle's median {:+.1} mm, median on the chunk's first two steps {:.1} mm, per hand {}); \
             rotation median {:.1} degrees; openness median {:.3}; by step shift (model i against oracle i+s, inner steps): {}; \
             {} model steps failed",
            1e3 * quantile(all, 0.5),
            1e3 * quantile(all, 0.9),
            within(all, 0.01),
            within(all, 0.005),
            1e3 * quantile(&self.first_step_m, 0.5),
            1e3 * quantile(&self.grasp_m, 0.5),
            within(&self.grasp_m, 0.01),
            self.grasp_m.len(),
            1e3 * quantile(&self.grasp_xy_m, 0.5),
            1e3 * quantile(&self.grasp_z_m, 0.5),
            1e3 * quantile(&early, 0.5),
            per_hand.join(", "),
            quantile(&self.rotation_rad, 0.5).to_degrees(),
            quantile(&self.openness, 0.5),
            shifts.join(", "),
            self.errors,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use flowactor_bridge::control::HandAction;
    use flowactor_bridge::observation::MAX_ARMS;

    fn chunk(xs: impl Iterator<Item = f64>) -> TimedChunk {
        let mut actions = heapless::Vec::new();
        for x in xs {
            let a = HandAction { position: [x, 0.0, 0.2], rotation_xyzw: [0.0, 0.0, 0.0, 1.0], gripper_openness: 1.0 };
            let _ = actions.push([a; MAX_ARMS]);
        }
        TimedChunk { observation_time: 0, step: 1, hands: 1, actions }
    }

    #[test]
    fn the_same_chunk_is_zero_and_a_late_one_is_nearest_at_its_shift() {
        let oracle = chunk((0..8).map(|i| 0.01 * f64::from(i)));
        let mut same = ShadowStats::default();
        same.compare(&oracle, &oracle);
        assert_eq!(quantile(&same.position_m[1], 0.5), 0.0);
        assert_eq!(same.first_step_m.len(), 1);
        // A model one step ahead of the oracle: its step i is the oracle's i + 1.
        let ahead = chunk((1..9).map(|i| 0.01 * f64::from(i)));
        let mut s = ShadowStats::default();
        s.compare(&ahead, &oracle);
        let medians: Vec<f64> = s.position_m.iter().map(|v| quantile(v, 0.5)).collect();
        assert!(
            medians[2] < 1e-12 && (medians[1] - 0.01).abs() < 1e-12 && (medians[0] - 0.02).abs() < 1e-12,
            "{medians:?}"
        );
        assert!(s.summary().contains("+1: 0.0 mm"), "{}", s.summary());
    }

    #[test]
    fn only_steps_where_the_oracle_closes_its_gripper_count_as_mid_grasp() {
        let mut oracle = chunk(std::iter::repeat_n(0.1, 8));
        for (a, g) in oracle.actions.iter_mut().zip([1.0, 1.0, 0.7, 0.4, 0.1, 0.0, 0.0, 0.5]) {
            a[0].gripper_openness = g;
        }
        let model = chunk(std::iter::repeat_n(0.11, 8));
        let mut s = ShadowStats::default();
        s.compare(&model, &oracle);
        // 0.7, 0.4 and 0.1 are falling and inside the range; the opening 0.5 is not.
        assert_eq!(s.grasp_m.len(), 3);
        assert!(s.grasp_m.iter().all(|d| (d - 0.01).abs() < 1e-12), "{:?}", s.grasp_m);
    }
}
