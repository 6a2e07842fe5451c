//! Action chunks and their schedule: which tool pose the arms should be at, at a given instant.
//!
//! A chunk is the policy's answer to one observation: `H` steps of one [`HandAction`] per arm,
//! step `i` being the target for `observation_time + (i + 1) * step`. Scheduling against the
//! observation's time (not the arrival time) means inference latency skips the chunk's past
//! steps instead of delaying the whole plan. Between steps the pose is interpolated (position
//! linearly, rotation by slerp, gripper linearly), which is how 10 Hz plans become 50 Hz targets.
//!
//! How successive chunks combine is the [`Execution`]: with [`Execution::Blend`] a new chunk is
//! blended with the one in flight ("newest wins, with smoothing"): over `blend` nanoseconds from
//! its arrival, the target moves linearly from the old plan's pose to the new plan's pose at the
//! same instant; after that only the new plan counts. With [`Execution::Ensemble`] the target is
//! the mean of what the newest few chunks plan for the same instant (temporal ensembling, as ACT
//! executes its chunks), so independent errors of successive chunks average out instead of
//! showing up as jitter. Either way, when nothing is in flight (start, or resuming after a hold)
//! the first chunk blends in from the pose the arms were last commanded to, held still.
//!
//! What it must never do: panic (antipodal slerp falls back to the nearer end), or produce a
//! non-finite pose from a chunk that passed [`TimedChunk::validate`].

use nalgebra::{Matrix4, Quaternion, Translation3, UnitQuaternion, Vector3};

use crate::clock::Nanos;
use crate::observation::{HandPose, MAX_ARMS};

/// Steps one chunk holds at most.
pub const MAX_HORIZON: usize = 64;

/// Chunks an [`Execution::Ensemble`] averages at most (an artifact's `execution.ensemble` too).
pub use flowactor_runtime::artifact::MAX_ENSEMBLE;

/// How successive chunks make one plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Execution {
    /// The newest chunk, blended in from the plan in flight over the blend time.
    Blend,
    /// The mean of the newest `chunks` chunks (1..=[`MAX_ENSEMBLE`]) that still plan for the
    /// instant, equally weighted.
    Ensemble { chunks: usize },
}

/// One arm's target at one step: a tool pose in the world frame and the gripper openness.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandAction {
    /// Metres, world frame.
    pub position: [f64; 3],
    /// Unit quaternion `[x, y, z, w]` (3DFA's order); normalised when used.
    pub rotation_xyzw: [f64; 4],
    /// 0 closed, 1 open.
    pub gripper_openness: f64,
}

impl HandAction {
    fn values(&self) -> impl Iterator<Item = f64> + '_ {
        self.position.iter().chain(&self.rotation_xyzw).copied().chain(std::iter::once(self.gripper_openness))
    }

    fn rotation(&self) -> UnitQuaternion<f64> {
        let [x, y, z, w] = self.rotation_xyzw;
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z))
    }

    /// The pose as the IK takes it.
    pub fn to_hand_pose(&self) -> HandPose {
        let t = Translation3::from(Vector3::from(self.position));
        let pose = nalgebra::Isometry3::from_parts(t, self.rotation()).to_homogeneous();
        HandPose { pose, gripper_openness: self.gripper_openness }
    }

    /// The action that reproduces `pose`.
    pub fn from_hand_pose(p: &HandPose) -> Self {
        let r = nalgebra::Rotation3::from_matrix_unchecked(p.pose.fixed_view::<3, 3>(0, 0).into_owned());
        let q = UnitQuaternion::from_rotation_matrix(&r);
        Self {
            position: [p.pose[(0, 3)], p.pose[(1, 3)], p.pose[(2, 3)]],
            rotation_xyzw: [q.i, q.j, q.k, q.w],
            gripper_openness: p.gripper_openness,
        }
    }
}

/// One inference's output on the bridge's clock: a policy's action chunk (the runtime's
/// `ActionChunk`) with the time of the observation it answers and the time between its steps.
#[derive(Debug, Clone, PartialEq)]
pub struct TimedChunk {
    /// The observation's time (bridge time, [`crate::observation::RobotObservation::time`]).
    pub observation_time: Nanos,
    /// Time between steps.
    pub step: Nanos,
    /// Arms per step (the robot's arm count).
    pub hands: usize,
    /// Steps, each with `hands` valid entries.
    pub actions: heapless::Vec<[HandAction; MAX_ARMS], MAX_HORIZON>,
}

/// A chunk the control loop refuses.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ChunkError {
    #[error("action chunk has no steps")]
    Empty,
    #[error("action chunk step must be positive")]
    ZeroStep,
    #[error("action chunk has {got} hands, the robot has {expected} arms")]
    HandCount { expected: usize, got: usize },
    #[error("action chunk step {step}, hand {hand}: non-finite value")]
    NonFinite { step: usize, hand: usize },
    #[error("action chunk step {step}, hand {hand}: rotation quaternion has norm {norm:.3e}")]
    DegenerateRotation { step: usize, hand: usize, norm: f64 },
    #[error(
        "action chunk observed at {observation_time} ns is not newer than the one in flight or the hold ({newest} ns)"
    )]
    NotNewer { observation_time: Nanos, newest: Nanos },
}

impl TimedChunk {
    /// Checks the chunk for the robot's `arms`: steps present, finite, proper rotations.
    pub fn validate(&self, arms: usize) -> Result<(), ChunkError> {
        if self.actions.is_empty() {
            return Err(ChunkError::Empty);
        }
        if self.step == 0 {
            return Err(ChunkError::ZeroStep);
        }
        if self.hands != arms || arms > MAX_ARMS {
            return Err(ChunkError::HandCount { expected: arms, got: self.hands });
        }
        for (step, a) in self.actions.iter().enumerate() {
            for (hand, h) in a.iter().take(arms).enumerate() {
                if !h.values().all(f64::is_finite) {
                    return Err(ChunkError::NonFinite { step, hand });
                }
                let norm = h.rotation_xyzw.iter().map(|x| x * x).sum::<f64>().sqrt();
                if norm < 1e-6 {
                    return Err(ChunkError::DegenerateRotation { step, hand, norm });
                }
            }
        }
        Ok(())
    }

    /// Time of step `i`'s target.
    fn time_of(&self, i: usize) -> Nanos {
        self.observation_time.saturating_add(self.step.saturating_mul(i as u64 + 1))
    }

    /// When the last step is due.
    pub fn end_time(&self) -> Nanos {
        self.time_of(self.actions.len().saturating_sub(1))
    }

    /// The interpolated target of `hand` at `t`; `None` past the last step. Before the first
    /// step's time the first step is the target (the blend smooths the way there).
    pub fn sample(&self, hand: usize, t: Nanos) -> Option<Pose> {
        if t > self.end_time() || hand >= self.hands.min(MAX_ARMS) {
            return None;
        }
        let first = self.time_of(0);
        if t <= first {
            return self.actions.first().map(|a| Pose::from_action(&a[hand]));
        }
        let since = t - first;
        let i = usize::try_from(since / self.step).unwrap_or(usize::MAX);
        let frac = (since % self.step) as f64 / self.step as f64;
        let a = self.actions.get(i)?;
        let b = self.actions.get(i + 1).unwrap_or(a);
        Some(Pose::from_action(&a[hand]).interpolate(&Pose::from_action(&b[hand]), frac))
    }
}

/// A target pose in a form that interpolates well.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub position: Vector3<f64>,
    pub rotation: UnitQuaternion<f64>,
    pub gripper_openness: f64,
}

impl Pose {
    fn from_action(a: &HandAction) -> Self {
        Self { position: Vector3::from(a.position), rotation: a.rotation(), gripper_openness: a.gripper_openness }
    }

    /// From a homogeneous tool pose (FK output).
    pub fn from_hand_pose(p: &HandPose) -> Self {
        Self::from_action(&HandAction::from_hand_pose(p))
    }

    /// The homogeneous matrix the IK takes.
    pub fn matrix(&self) -> Matrix4<f64> {
        nalgebra::Isometry3::from_parts(Translation3::from(self.position), self.rotation).to_homogeneous()
    }

    /// `self` at `s = 0`, `other` at `s = 1`.
    pub fn interpolate(&self, other: &Pose, s: f64) -> Pose {
        let s = s.clamp(0.0, 1.0);
        // Antipodal rotations have no unique slerp: take the nearer end rather than panic.
        let rotation = self.rotation.try_slerp(&other.rotation, s, 1e-9).unwrap_or(if s < 0.5 {
            self.rotation
        } else {
            other.rotation
        });
        Pose {
            position: self.position.lerp(&other.position, s),
            rotation,
            gripper_openness: self.gripper_openness + s * (other.gripper_openness - self.gripper_openness),
        }
    }
}

/// Where the blend comes from.
#[derive(Debug, Clone)]
enum From {
    /// The chunk that was in flight.
    Chunk(Box<TimedChunk>),
    /// Fixed poses (what the arms were last commanded to); `None` for an arm never commanded,
    /// which then starts on the new plan directly (the safety layer limits that first step).
    Still([Option<Pose>; MAX_ARMS]),
}

/// The plan being executed: the newest chunk (or the mean of the newest few), blended in from
/// what came before.
#[derive(Debug, Clone)]
pub struct Schedule {
    from: From,
    to: Box<TimedChunk>,
    /// Ensemble only: the chunks before `to`, oldest first.
    older: heapless::Vec<Box<TimedChunk>, MAX_ENSEMBLE>,
    execution: Execution,
    start: Nanos,
    blend: Nanos,
}

impl Schedule {
    /// Starts `chunk` at `now` from still poses, blended in with [`Execution::Blend`].
    pub fn from_still(still: [Option<Pose>; MAX_ARMS], chunk: Box<TimedChunk>, now: Nanos, blend: Nanos) -> Self {
        Self::with_execution(still, chunk, now, blend, Execution::Blend)
    }

    /// Starts `chunk` at `now` from still poses; later chunks combine as `execution` says.
    pub fn with_execution(
        still: [Option<Pose>; MAX_ARMS],
        chunk: Box<TimedChunk>,
        now: Nanos,
        blend: Nanos,
        execution: Execution,
    ) -> Self {
        let execution = match execution {
            Execution::Ensemble { chunks } => Execution::Ensemble { chunks: chunks.clamp(1, MAX_ENSEMBLE) },
            Execution::Blend => Execution::Blend,
        };
        Self { from: From::Still(still), to: chunk, older: heapless::Vec::new(), execution, start: now, blend }
    }

    /// Replaces the plan with `chunk`, blending from the current one (or adds it to the ensemble).
    pub fn replace(mut self, chunk: Box<TimedChunk>, now: Nanos) -> Self {
        match self.execution {
            Execution::Blend => {
                // If the previous blend has not finished, blend from where it was heading: the
                // small jump this makes is bounded by the safety layer's speed limits.
                Self { from: From::Chunk(self.to), to: chunk, start: now, ..self }
            }
            Execution::Ensemble { chunks } => {
                let previous = std::mem::replace(&mut self.to, chunk);
                while self.older.len() + 1 >= chunks && !self.older.is_empty() {
                    self.older.remove(0);
                }
                if chunks > 1 {
                    // Room was made above (len < chunks - 1 <= MAX_ENSEMBLE - 1).
                    let _ = self.older.push(previous);
                }
                self
            }
        }
    }

    /// The newest chunk.
    pub fn chunk(&self) -> &TimedChunk {
        &self.to
    }

    /// The plan of the chunks at `t` before any blend: the newest chunk's, or the ensemble mean.
    fn planned(&self, hand: usize, t: Nanos) -> Option<Pose> {
        let newest = self.to.sample(hand, t)?;
        if self.older.is_empty() {
            return Some(newest);
        }
        let reference = newest.rotation.coords;
        let (mut position, mut rotation, mut openness, mut n) =
            (newest.position, reference, newest.gripper_openness, 1.0);
        for c in &self.older {
            let Some(p) = c.sample(hand, t) else { continue };
            position += p.position;
            // q and -q are one rotation: add the one on the newest's side.
            let q = p.rotation.coords;
            rotation += if q.dot(&reference) < 0.0 { -q } else { q };
            openness += p.gripper_openness;
            n += 1.0;
        }
        let norm = rotation.norm();
        let rotation = if norm > 1e-9 {
            UnitQuaternion::from_quaternion(Quaternion::from_vector(rotation / norm))
        } else {
            newest.rotation
        };
        Some(Pose { position: position / n, rotation, gripper_openness: openness / n })
    }

    /// Target of `hand` at `t`; `None` when the newest chunk has run out.
    pub fn sample(&self, hand: usize, t: Nanos) -> Option<Pose> {
        let to = self.planned(hand, t)?;
        let elapsed = t.saturating_sub(self.start);
        if self.blend == 0 || elapsed >= self.blend {
            return Some(to);
        }
        let from = match &self.from {
            From::Chunk(c) => c.sample(hand, t).unwrap_or(to),
            From::Still(p) => p[hand].unwrap_or(to),
        };
        Some(from.interpolate(&to, elapsed as f64 / self.blend as f64))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(obs: Nanos, xs: &[f64]) -> Box<TimedChunk> {
        let mut actions = heapless::Vec::new();
        for &x in xs {
            let h = HandAction { position: [x, 0.0, 0.3], rotation_xyzw: [0.0, 0.0, 0.0, 1.0], gripper_openness: x };
            actions.push([h; MAX_ARMS]).unwrap();
        }
        Box::new(TimedChunk { observation_time: obs, step: 100, hands: 2, actions })
    }

    #[test]
    fn samples_interpolate_between_steps_and_end_after_the_last() {
        let c = chunk(1000, &[0.0, 1.0, 2.0]);
        assert_eq!(c.sample(0, 1100).unwrap().position.x, 0.0);
        assert!((c.sample(0, 1150).unwrap().position.x - 0.5).abs() < 1e-12);
        assert!((c.sample(0, 1275).unwrap().gripper_openness - 1.75).abs() < 1e-12);
        assert_eq!(c.sample(0, 1300).unwrap().position.x, 2.0);
        assert!(c.sample(0, 1301).is_none());
        assert_eq!(c.sample(0, 0).unwrap().position.x, 0.0, "before the first step: the first step");
        assert!(c.sample(2, 1100).is_none(), "no third hand");
    }

    #[test]
    fn blend_moves_from_the_old_plan_to_the_new() {
        let still = [Some(Pose::from_action(&chunk(0, &[5.0]).actions[0][0])); 2];
        let s = Schedule::from_still(still, chunk(0, &[0.0; 10]), 0, 0);
        assert_eq!(s.sample(0, 50).unwrap().position.x, 0.0, "no blend time: the chunk at once");
        let s = Schedule::from_still(still, chunk(0, &[0.0; 10]), 0, 100);
        assert!((s.sample(0, 50).unwrap().position.x - 2.5).abs() < 1e-12, "half way from the still pose");
        let s = s.replace(chunk(200, &[1.0; 10]), 300);
        assert_eq!(s.sample(0, 300).unwrap().position.x, 0.0, "starts at the old plan");
        assert!((s.sample(0, 350).unwrap().position.x - 0.5).abs() < 1e-12);
        assert_eq!(s.sample(0, 400).unwrap().position.x, 1.0, "then only the new plan");
    }

    #[test]
    fn an_ensemble_averages_the_newest_chunks_that_cover_the_instant() {
        let still = [None; MAX_ARMS];
        let e = Execution::Ensemble { chunks: 2 };
        let s = Schedule::with_execution(still, chunk(0, &[0.0; 10]), 0, 0, e);
        let s = s.replace(chunk(100, &[1.0; 10]), 100);
        assert!((s.sample(0, 300).unwrap().position.x - 0.5).abs() < 1e-12, "the mean of two");
        let s = s.replace(chunk(200, &[3.0; 10]), 200);
        assert!((s.sample(0, 300).unwrap().position.x - 2.0).abs() < 1e-12, "only the newest two");
        // Past the older chunk's end only the newest plans.
        let s = s.replace(chunk(300, &[5.0; 20]), 300);
        assert!((s.sample(0, 1_500).unwrap().position.x - 5.0).abs() < 1e-12);
        let single = Schedule::with_execution(still, chunk(0, &[0.0; 10]), 0, 0, Execution::Ensemble { chunks: 1 });
        let single = single.replace(chunk(100, &[1.0; 10]), 100);
        assert_eq!(single.sample(0, 300).unwrap().position.x, 1.0, "one chunk: the newest only");
    }

    #[test]
    fn validation_names_the_bad_value() {
        let mut c = chunk(0, &[0.0, 1.0]);
        assert_eq!(c.validate(2), Ok(()));
        assert_eq!(c.validate(1), Err(ChunkError::HandCount { expected: 1, got: 2 }));
        c.actions[1][1].position[2] = f64::NAN;
        assert_eq!(c.validate(2), Err(ChunkError::NonFinite { step: 1, hand: 1 }));
        c.actions[1][1].position[2] = 0.0;
        c.actions[0][0].rotation_xyzw = [0.0; 4];
        assert!(matches!(c.validate(2), Err(ChunkError::DegenerateRotation { step: 0, hand: 0, .. })));
    }

    #[test]
    fn antipodal_slerp_does_not_panic() {
        let a = Pose { position: Vector3::zeros(), rotation: UnitQuaternion::identity(), gripper_openness: 0.0 };
        let b = Pose { rotation: UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI), ..a };
        let m = a.interpolate(&b, 0.5);
        assert!(m.rotation.coords.iter().all(|x| x.is_finite()));
    }
}
