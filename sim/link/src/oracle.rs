//! Oracle policies for `flowactor eval --oracle`: the scripted expert's own episode of the
//! evaluated seed, served to the bridge as action chunks in place of a network.
//!
//! What it is for: separating the execution path (observation, chunk schedule, IK, safety layer)
//! from learning. An oracle sees the same [`RobotObservation`] a model artifact sees and answers with
//! an [`TimedChunk`] of the same shape (`horizon` steps `chunk_step` apart), which goes through
//! the same [`Controller`]; if the task fails under an oracle, no policy trained on the expert's
//! demonstrations can do better through this path. The rungs:
//!
//! - [`OracleKind::Replay`]: step `i` of the chunk observed at episode tick `k` is the expert's
//!   recorded target at tick `k + (i + 1) * chunk_step` (by time, blind to the state).
//! - [`OracleKind::Nearest`]: the recorded tick whose measured state (both tool poses and
//!   gripper openness) is nearest the observed one, then its next targets, so the chunk is a
//!   function of the state as a learned policy's is. The search only moves forward (from the
//!   last match to one second past it) and, among ticks within [`TIE_M`] of the nearest, takes
//!   the latest: a state that stands still while the demonstration waits (a gripper closed on
//!   the cube) would otherwise match the same tick for ever.
//! - [`OracleKind::NoisyNearest`]: nearest, with one random rigid offset per arm per chunk (root
//!   mean square 5 mm in position and 3 degrees in rotation), the imprecision of a good policy.
//!
//! The recording comes from running the [`ScriptedExpert`] on a simulator of its own (without
//! rendering) for the seed before the evaluated episode starts. What a recorded "target" is
//! follows [`Targets`]: the tool pose the expert commanded (FK of the safe joint command) or the
//! tool pose the arm then reached (FK of the measured joints), which is what the episode store
//! records and training learns today.
//!
//! What it must never do: look at the simulator's object poses (only the recording made before
//! the episode and the observation), or send anything itself: its chunks go through the
//! controller's IK and safety layer like a network's.
//!
//! [`RobotObservation`]: flowactor_bridge::observation::RobotObservation
//! [`Controller`]: flowactor_bridge::control::Controller

use anyhow::{Result, bail};
use flowactor_bridge::clock::Nanos;
use flowactor_bridge::control::{ChunkSource, HandAction, MAX_HORIZON, PolicyError, TimedChunk, gripper_openness};
use flowactor_bridge::kinematics::ArmKinematics;
use flowactor_bridge::observation::{HandPose, MAX_ARMS, RobotObservation};
use flowactor_runtime::config::RobotConfig;
use flowactor_runtime::rng::Rng;
use nalgebra::{UnitQuaternion, Vector3};

use super::expert::ScriptedExpert;
use super::{EPISODE_TICKS, SimLink};

/// Which rung of the ladder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OracleKind {
    Replay,
    Nearest,
    NoisyNearest,
}

impl std::str::FromStr for OracleKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "replay" => Ok(Self::Replay),
            "nearest" => Ok(Self::Nearest),
            "noisy-nearest" => Ok(Self::NoisyNearest),
            _ => Err(format!("`{s}`: expected replay, nearest or noisy-nearest")),
        }
    }
}

impl OracleKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::Replay => "replay",
            Self::Nearest => "nearest",
            Self::NoisyNearest => "noisy-nearest",
        }
    }
}

/// What a recorded target is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Targets {
    /// The tool pose of the expert's safe command of that tick: what the arm was told.
    Commanded,
    /// The tool pose the arm measured at that tick (what the episode store records as `ee_pose`),
    /// with the commanded gripper openness (what it records as `gripper_command`).
    Measured,
}

impl std::str::FromStr for Targets {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "commanded" => Ok(Self::Commanded),
            "measured" => Ok(Self::Measured),
            _ => Err(format!("`{s}`: expected commanded or measured")),
        }
    }
}

/// Root mean square of the noisy rung's position offset (metres).
pub const NOISE_POSITION_M: f64 = 0.005;
/// Root mean square of the noisy rung's rotation offset (radians): 3 degrees.
pub const NOISE_ROTATION_RAD: f64 = 3.0 * std::f64::consts::PI / 180.0;

/// Metres a radian of tool rotation weighs in the nearest search (0.01 rad like 1 mm).
const ROTATION_M_PER_RAD: f64 = 0.1;
/// Metres a unit of gripper openness weighs in the nearest search (0.1 like 1 cm).
const OPENNESS_M: f64 = 0.1;
/// Ticks past the last match the nearest search looks at (one second).
const SEARCH_TICKS: usize = 50;
/// Ticks within this distance of the nearest count as equally near; the latest of them wins.
pub const TIE_M: f64 = 0.002;

/// The expert's episode of one seed.
#[derive(Debug, Clone)]
pub struct Recording {
    /// Index `k`: the tool pose (FK) and openness of the safe command published at episode tick
    /// `k` (the expert's tick `k + 1`), `0..EPISODE_TICKS`.
    commanded: Vec<[HandAction; MAX_ARMS]>,
    /// Index `k`: the tool pose (FK) of the joints measured at episode tick `k` and the measured
    /// openness, `0..=EPISODE_TICKS`.
    measured: Vec<[HandAction; MAX_ARMS]>,
    arms: usize,
    /// Whether the expert itself succeeded.
    pub success: bool,
}

impl Recording {
    /// The target to execute at episode tick `k` (clamped to the episode).
    fn target(&self, k: usize, targets: Targets) -> [HandAction; MAX_ARMS] {
        let last = |v: &Vec<[HandAction; MAX_ARMS]>, k: usize| v[k.min(v.len() - 1)];
        match targets {
            Targets::Commanded => last(&self.commanded, k),
            Targets::Measured => {
                // The store pairs the pose measured at a frame with the openness commanded on the
                // tick that led to it.
                let mut out = last(&self.measured, k);
                let command = last(&self.commanded, k.saturating_sub(1));
                for (a, c) in out.iter_mut().zip(&command) {
                    a.gripper_openness = c.gripper_openness;
                }
                out
            }
        }
    }

    /// The last tick.
    fn last(&self) -> usize {
        self.measured.len() - 1
    }
}

fn action(k: &ArmKinematics, joints: &flowactor_bridge::kinematics::Joints, openness: f64) -> HandAction {
    HandAction::from_hand_pose(&HandPose { pose: k.forward(joints), gripper_openness: openness })
}

const STILL: HandAction = HandAction { position: [0.0; 3], rotation_xyzw: [0.0, 0.0, 0.0, 1.0], gripper_openness: 0.0 };

/// Runs the scripted expert of `task` on `link` (a simulator that need not render) for `seed` and
/// records its commands and the measured poses per tick.
pub fn record_expert(link: &mut SimLink, task: &str, seed: u64) -> Result<Recording> {
    let robot = link.robot().clone();
    if robot.arms.len() > MAX_ARMS {
        bail!("robot `{}` has {} arms, the bridge takes {MAX_ARMS}", robot.name, robot.arms.len());
    }
    let kin: Vec<ArmKinematics> =
        robot.arms.iter().map(|a| ArmKinematics::new(a, &robot.safety)).collect::<Result<_, _>>()?;
    let measure = |link: &SimLink| -> Result<[HandAction; MAX_ARMS]> {
        let mut out = [STILL; MAX_ARMS];
        for ((o, s), k) in out.iter_mut().zip(link.arms()?).zip(&kin) {
            *o = action(k, &s.joints, s.gripper_openness);
        }
        Ok(out)
    };
    let mut line = link.reset(seed)?;
    let mut expert = ScriptedExpert::new(&robot, task, &line)?;
    let ticks = EPISODE_TICKS as usize;
    let (mut commanded, mut measured) = (Vec::with_capacity(ticks), Vec::with_capacity(ticks + 1));
    measured.push(measure(link)?);
    let mut success = false;
    for t in 1..=EPISODE_TICKS {
        let commands = expert.commands(t, &line)?;
        let mut c = [STILL; MAX_ARMS];
        for cmd in &commands {
            let g = gripper_openness(&robot.arms[cmd.arm].gripper, cmd.command.gripper);
            c[cmd.arm] = action(&kin[cmd.arm], &cmd.command.joints, g);
        }
        commanded.push(c);
        line = link.advance(&commands, t, false)?;
        success |= line.success();
        measured.push(measure(link)?);
    }
    Ok(Recording { commanded, measured, arms: robot.arms.len(), success })
}

/// A stored episode as a recording: episode `episode` of `store` (a teleoperated recording,
/// `flowactor teleop`), its commanded poses (`ee_command`) and measured ones (`ee_pose`) held from
/// frame to frame over the control ticks (frame `j` is tick `j * control_hz / fps`, the first
/// frame the episode's start). `success` is whether the teleoperation succeeded.
pub fn recording_from_store(
    store: &flowactor_runtime::episode::EpisodeStore,
    episode: usize,
    robot: &RobotConfig,
    success: bool,
) -> Result<Recording> {
    let Some(frames) = store.episodes().get(episode).cloned() else {
        bail!("{}: no episode {episode} (it has {})", store.path().display(), store.episodes().len());
    };
    let arms = store.layout().nhand;
    if arms != robot.arms.len() || arms > MAX_ARMS {
        bail!("{}: {arms} arms, robot `{}` has {}", store.path().display(), robot.name, robot.arms.len());
    }
    let per_frame = robot.rates.control_hz / store.layout().fps;
    let row = |v: &[f32], a: usize| HandAction {
        position: [f64::from(v[a * 8]), f64::from(v[a * 8 + 1]), f64::from(v[a * 8 + 2])],
        rotation_xyzw: std::array::from_fn(|i| f64::from(v[a * 8 + 3 + i])),
        gripper_openness: f64::from(v[a * 8 + 7]),
    };
    let at = |k: usize| frames.start + ((k as f64 / per_frame) as usize).min(frames.len() - 1);
    let (mut commanded, mut measured) = (Vec::new(), Vec::new());
    for k in 0..=EPISODE_TICKS as usize {
        let t = at(k);
        let (c, m) = (store.ee_command(t), store.ee_pose(t));
        if c.iter().any(|x| !x.is_finite()) {
            bail!(
                "{}: episode {episode}, frame {} has no command (ee_command is NaN): a recording without leader arms                  cannot be replayed as commanded",
                store.path().display(),
                t - frames.start
            );
        }
        let (mut cs, mut ms) = ([STILL; MAX_ARMS], [STILL; MAX_ARMS]);
        for a in 0..arms {
            cs[a] = row(c, a);
            ms[a] = row(m, a);
        }
        if k < EPISODE_TICKS as usize {
            commanded.push(cs);
        }
        measured.push(ms);
    }
    Ok(Recording { commanded, measured, arms, success })
}

/// A random vector whose root mean square norm is `rms` (per-axis sigma rms / sqrt(3)).
fn random_vector(noise: &mut Rng, rms: f64) -> Vector3<f64> {
    Vector3::new(noise.normal(), noise.normal(), noise.normal()) * (rms / 3f64.sqrt())
}

/// An oracle behind the bridge's [`ChunkSource`] trait, for one episode at a time.
#[derive(Debug)]
pub struct Oracle {
    kind: OracleKind,
    targets: Targets,
    horizon: usize,
    chunk_step: Nanos,
    /// Ticks per chunk step.
    stride: usize,
    period: Nanos,
    recording: Option<Recording>,
    reset_stamp: Nanos,
    last_match: usize,
    noise: Rng,
    seed: u64,
}

impl Oracle {
    /// An oracle answering `horizon` steps `chunk_step` apart for a robot with `robot`'s control rate.
    pub fn new(
        robot: &RobotConfig,
        kind: OracleKind,
        targets: Targets,
        horizon: usize,
        chunk_step: Nanos,
        seed: u64,
    ) -> Result<Self> {
        let period = flowactor_bridge::clock::ms_to_nanos(1000.0 / robot.rates.control_hz);
        if horizon == 0 || horizon > MAX_HORIZON {
            bail!("oracle horizon {horizon}: must be in 1..={MAX_HORIZON}");
        }
        if period == 0 || chunk_step == 0 || !chunk_step.is_multiple_of(period) {
            bail!("oracle chunk step {chunk_step} ns must be a positive multiple of the control period ({period} ns)");
        }
        let stride = usize::try_from(chunk_step / period)?;
        Ok(Self {
            kind,
            targets,
            horizon,
            chunk_step,
            stride,
            period,
            recording: None,
            reset_stamp: 0,
            last_match: 0,
            noise: Rng::new(seed),
            seed,
        })
    }

    /// Starts an episode: the expert's recording of its seed and the stamp of its reset.
    pub fn begin(&mut self, recording: Recording, reset_stamp: Nanos, episode_seed: u64) {
        self.recording = Some(recording);
        self.reset_stamp = reset_stamp;
        self.last_match = 0;
        // Each episode's noise depends on its seed only, not on the episodes before it.
        self.noise = Rng::new(self.seed ^ episode_seed.wrapping_mul(0x2545_f491_4f6c_dd1d));
    }

    fn tick_of(&self, t: Nanos) -> usize {
        let since = t.saturating_sub(self.reset_stamp);
        usize::try_from((since + self.period / 2) / self.period).unwrap_or(usize::MAX)
    }

    /// The recorded tick nearest `hands` from the last match on (see the module docs).
    fn nearest(&mut self, rec: &Recording, hands: &[HandPose]) -> usize {
        let now: Vec<HandAction> = hands.iter().map(HandAction::from_hand_pose).collect();
        let last = rec.last();
        let (from, to) = (self.last_match.min(last), (self.last_match + SEARCH_TICKS).min(last));
        let distance = |k: usize| -> f64 {
            let m = &rec.measured[k];
            now.iter()
                .zip(m.iter())
                .take(rec.arms)
                .map(|(a, b)| {
                    let dp = (Vector3::from(a.position) - Vector3::from(b.position)).norm();
                    let dr = rotation(a).angle_to(&rotation(b));
                    dp + ROTATION_M_PER_RAD * dr + OPENNESS_M * (a.gripper_openness - b.gripper_openness).abs()
                })
                .sum()
        };
        let d: Vec<f64> = (from..=to).map(distance).collect();
        let best = d.iter().copied().fold(f64::INFINITY, f64::min);
        let pick = d.iter().rposition(|&x| x <= best + TIE_M).unwrap_or(0);
        self.last_match = from + pick;
        self.last_match
    }
}

fn rotation(a: &HandAction) -> UnitQuaternion<f64> {
    let [x, y, z, w] = a.rotation_xyzw;
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z))
}

impl ChunkSource for Oracle {
    fn step(&mut self, obs: &RobotObservation<'_>) -> Result<TimedChunk, PolicyError> {
        let rec =
            self.recording.take().ok_or_else(|| PolicyError::new("the oracle has no recording: begin() first"))?;
        if obs.hands.len() != rec.arms {
            let e =
                PolicyError::new(format_args!("observation has {} arms, the recording {}", obs.hands.len(), rec.arms));
            self.recording = Some(rec);
            return Err(e);
        }
        let from = match self.kind {
            OracleKind::Replay => self.tick_of(obs.time),
            OracleKind::Nearest | OracleKind::NoisyNearest => self.nearest(&rec, &obs.hands),
        };
        let mut offsets = [(Vector3::zeros(), UnitQuaternion::identity()); MAX_ARMS];
        if self.kind == OracleKind::NoisyNearest {
            for o in offsets.iter_mut().take(rec.arms) {
                let p = random_vector(&mut self.noise, NOISE_POSITION_M);
                let r = UnitQuaternion::from_scaled_axis(random_vector(&mut self.noise, NOISE_ROTATION_RAD));
                *o = (p, r);
            }
        }
        let mut actions = heapless::Vec::new();
        for i in 0..self.horizon {
            let mut step = rec.target(from + self.stride * (i + 1), self.targets);
            for (a, (dp, dr)) in step.iter_mut().zip(&offsets).take(rec.arms) {
                let p = Vector3::from(a.position) + dp;
                let q = dr * rotation(a);
                a.position = [p.x, p.y, p.z];
                a.rotation_xyzw = [q.i, q.j, q.k, q.w];
            }
            // The horizon was checked against MAX_HORIZON in `new`.
            let _ = actions.push(step);
        }
        let hands = rec.arms;
        self.recording = Some(rec);
        Ok(TimedChunk { observation_time: obs.time, step: self.chunk_step, hands, actions })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_has_the_asked_root_mean_square() {
        let mut n = Rng::new(7);
        let count = 20_000;
        let ms: f64 = (0..count).map(|_| random_vector(&mut n, 0.005).norm_squared()).sum::<f64>() / f64::from(count);
        assert!((ms.sqrt() - 0.005).abs() < 1e-4, "{}", ms.sqrt());
    }

    #[test]
    fn oracle_names_parse() {
        assert_eq!("noisy-nearest".parse::<OracleKind>(), Ok(OracleKind::NoisyNearest));
        assert!("nearer".parse::<OracleKind>().unwrap_err().contains("nearer"));
        assert_eq!("measured".parse::<Targets>(), Ok(Targets::Measured));
    }
}
