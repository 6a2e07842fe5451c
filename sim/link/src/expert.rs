//! Scripted experts for the simulated ALOHA's tasks: end-effector waypoints planned from the
//! object poses of the episode line, turned into joint commands by the bridge's IK (warm-started
//! from the previous solution) and limited by the bridge's [`SafetyLayer`] like any policy's.
//!
//! What it is for: demonstrations (`flowactor demos`) and the check that IK, safety and the
//! simulator's driver work together (`tests/sim_loop.rs`). The plans are
//! `sim/flowactor_sim/expert.py`'s, with the tool yaw following the arm (see [`radial`]), also
//! between waypoints (see [`interpolate`]).
//!
//! What it must never do: publish a command the safety layer did not return.

use std::f64::consts::PI;

use anyhow::{Result, bail};
use flowactor_bridge::control::ArmCommand;
use flowactor_bridge::kinematics::{ArmKinematics, Joints, START_ARM_POSE};
use flowactor_bridge::safety::{ArmState, SafetyLayer, Target};
use flowactor_runtime::config::RobotConfig;
use flowactor_runtime::rng::Rng;
use nalgebra::{Matrix4, Quaternion, Rotation3, UnitQuaternion, Vector3};

use super::EpisodeLine;

/// Seconds per control tick.
const DT: f64 = 0.02;

#[derive(Clone, Copy)]
struct Waypoint {
    t: u32,
    pos: Vector3<f64>,
    rot: UnitQuaternion<f64>,
    /// Set when `rot` is [`radial`]: between two such waypoints of one arm the yaw is recomputed
    /// from the interpolated position instead of slerped (see [`interpolate`]).
    aim: Option<Aim>,
    open: f64,
}

/// The parameters of a [`radial`] orientation.
#[derive(Clone, Copy, PartialEq)]
struct Aim {
    base: [f64; 2],
    pitch: f64,
    roll: f64,
}

fn wp(t: u32, pos: Vector3<f64>, rot: UnitQuaternion<f64>, open: f64) -> Waypoint {
    Waypoint { t, pos, rot, aim: None, open }
}

/// A waypoint whose tool points away from `base` toward `pos` (see [`radial`]).
fn aimed(t: u32, base: [f64; 2], pos: Vector3<f64>, pitch: f64, roll: f64, open: f64) -> Waypoint {
    Waypoint { t, pos, rot: radial(base, &pos, pitch, roll), aim: Some(Aim { base, pitch, roll }), open }
}

/// The plan at tick `t`: positions and openness linear between waypoints, orientation slerped,
/// except between two radial waypoints of the same base, where pitch and roll are linear and the
/// yaw is the radial yaw of the interpolated position. A slerped yaw differs from that by up to a
/// few degrees mid-segment, and the moves out of ALOHA's start pose take the wrist through
/// wrist_angle 0, where a vx300s can only make such a yaw offset by swinging forearm_roll and
/// wrist_rotate by up to pi: the IK then answered with the flipped wrist (forearm_roll near -pi,
/// wrist_rotate near +pi), which the safety layer's joint velocity limit turned into a lag of up
/// to 14 cm behind the plan at the grasp. With the radial yaw, both joints stay near 0.
fn interpolate(w: &[Waypoint], t: u32) -> (Vector3<f64>, UnitQuaternion<f64>, f64) {
    if t <= w[0].t {
        return (w[0].pos, w[0].rot, w[0].open);
    }
    for pair in w.windows(2) {
        let (a, b) = (pair[0], pair[1]);
        if t <= b.t {
            let s = f64::from(t - a.t) / f64::from(b.t - a.t);
            let pos = a.pos + (b.pos - a.pos) * s;
            let rot = match (a.aim, b.aim) {
                (Some(x), Some(y)) if x.base == y.base => {
                    radial(x.base, &pos, x.pitch + s * (y.pitch - x.pitch), x.roll + s * (y.roll - x.roll))
                }
                _ => a.rot.slerp(&b.rot, s),
            };
            return (pos, rot, a.open + s * (b.open - a.open));
        }
    }
    let l = w[w.len() - 1];
    (l.pos, l.rot, l.open)
}

fn rot(axis: Vector3<f64>, angle: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle)
}

/// Arm bases in the world (configs/aloha-sim.toml).
const LEFT_BASE: [f64; 2] = [-0.469, 0.5];
const RIGHT_BASE: [f64; 2] = [0.469, 0.5];
const ARM_BASES: [[f64; 2]; 2] = [LEFT_BASE, RIGHT_BASE];

/// The tool pointing away from the arm's base toward `pos` (seen from above), then tipped down by
/// `pitch` and rolled by `roll` about its pointing axis.
///
/// Unlike expert.py, which points the right gripper exactly along -x, the yaw follows the arm:
/// an off-axis yaw costs a vx300s a forearm_roll/wrist_rotate pair that grows as 1/sin(wrist
/// angle), and near ALOHA's start pose (wrist_angle -0.3) the bridge's IK, which converges to
/// 1e-4 rad, answered targets 5 mm apart with those two joints 1.8 rad apart, which the safety
/// layer then slowed to its velocity limit.
fn radial(base: [f64; 2], pos: &Vector3<f64>, pitch: f64, roll: f64) -> UnitQuaternion<f64> {
    let yaw = (pos.y - base[1]).atan2(pos.x - base[0]);
    rot(Vector3::z(), yaw) * rot(Vector3::y(), pitch) * rot(Vector3::x(), roll)
}

/// The pitch and roll of `q` if it is [`radial`] from `base` at `pos` (within 1 mrad), so that
/// the start pose blends into radial waypoints without a slerp; `None` (slerp) otherwise.
fn radial_aim(base: [f64; 2], pos: &Vector3<f64>, q: &UnitQuaternion<f64>) -> Option<Aim> {
    let x = q * Vector3::x();
    let pitch = (-x.z).atan2(x.xy().norm());
    let yaw = (pos.y - base[1]).atan2(pos.x - base[0]);
    let rest = (rot(Vector3::z(), yaw) * rot(Vector3::y(), pitch)).inverse() * q;
    let roll = rest.scaled_axis().x;
    let aim = Aim { base, pitch, roll };
    (radial(base, pos, pitch, roll).angle_to(q) < 1e-3).then_some(aim)
}

fn pose_of(line: &EpisodeLine, name: &str) -> Result<([f64; 3], UnitQuaternion<f64>)> {
    let v = line.pose(name)?;
    Ok(([v[0], v[1], v[2]], UnitQuaternion::from_quaternion(Quaternion::new(v[3], v[4], v[5], v[6]))))
}

/// An expert: waypoints per arm, and what it does with the object poses of each tick.
trait Expert {
    fn observe(&mut self, _t: u32, _line: &EpisodeLine) -> Result<()> {
        Ok(())
    }
    fn plan(&self, t: u32) -> [(Vector3<f64>, UnitQuaternion<f64>, f64); 2];
    /// How much of the tool noise `arm` takes at tick `t` (0 to 1): none where the task needs
    /// the plan's precision, so that noisy demonstrations still succeed. With `quiet_grasps` false
    /// the grasps and releases take the noise too (the hand closes off the object's centre, which
    /// what follows must then make up for); the task's own quiet stays.
    fn noise_envelope(&self, arm: usize, t: u32, quiet_grasps: bool) -> f64;
    /// Insertion: push the peg this far past its seated depth (m). Other tasks ignore it.
    fn set_press(&mut self, _press: f64) {}
}

/// Ticks of full quiet on each side of a grasp or release, and of the ramp beyond them.
const NOISE_QUIET: u32 = 10;
const NOISE_RAMP: u32 = 25;

/// 0 from [`NOISE_QUIET`] ticks before each segment of `w` that opens or closes the gripper until
/// as long after it, rising linearly to 1 over [`NOISE_RAMP`] ticks on both sides. Without
/// `quiet_grasps` only the first segment, the move out of the start pose, stays quiet:
/// the start pose is near the wrist singularity, where a drifted target flips the wrist's IK
/// branch and the velocity limit then holds the arm back by centimetres.
fn grasp_envelope(w: &[Waypoint], t: u32, quiet_grasps: bool) -> f64 {
    w.windows(2)
        .enumerate()
        .filter(|(i, p)| (quiet_grasps || *i == 0) && (p[0].open - p[1].open).abs() > 1e-9)
        .map(|(_, p)| quiet(p[0].t, p[1].t, t))
        .fold(1.0, f64::min)
}

/// The envelope of quiet from tick `from` to tick `to`: 0 inside, ramps beside.
fn quiet(from: u32, to: u32, t: u32) -> f64 {
    ramp(if t < from { from - t } else { t.saturating_sub(to) })
}

/// 0 up to [`NOISE_QUIET`] ticks away, then linear to 1 over [`NOISE_RAMP`] ticks.
fn ramp(ticks_away: u32) -> f64 {
    (f64::from(ticks_away.saturating_sub(NOISE_QUIET)) / f64::from(NOISE_RAMP)).min(1.0)
}

/// expert.py's TransferCubeExpert: the right arm picks, the left takes over (planned once the box
/// is in the right gripper).
struct TransferCube {
    left: Vec<Waypoint>,
    right: Vec<Waypoint>,
    start_left: Waypoint,
}

impl TransferCube {
    const HANDOVER_PLAN: u32 = 215;
    /// The right hand has let go of the cube.
    const RELEASE: u32 = 320;

    fn new(line: &EpisodeLine, start: [Waypoint; 2]) -> Result<Self> {
        let (b, _) = pose_of(line, "red_box")?;
        let box_ = Vector3::new(b[0], b[1], 0.02);
        let meet = Vector3::new(0.0, 0.5, 0.25);
        let pitch = 60f64.to_radians();
        let r = |t, p: Vector3<f64>, open| aimed(t, RIGHT_BASE, p, pitch, 0.0, open);
        let grasp = box_ + Vector3::new(0.0, 0.0, 0.022);
        let right = vec![
            start[1],
            r(60, grasp + Vector3::new(0.0, 0.0, 0.10), 1.0),
            r(100, grasp + Vector3::new(0.0, 0.0, 0.03), 1.0),
            r(125, grasp, 1.0),
            r(150, grasp, 0.0),
            r(210, meet, 0.0),
            r(300, meet, 0.0),
            r(Self::RELEASE, meet, 1.0),
            r(360, meet + Vector3::new(0.1, 0.0, 0.05), 1.0),
            r(400, meet + Vector3::new(0.1, 0.0, 0.05), 1.0),
        ];
        let mut e = Self { left: Vec::new(), right, start_left: start[0] };
        e.plan_left(meet + Vector3::new(0.0, 0.0, -0.028));
        Ok(e)
    }

    fn plan_left(&mut self, box_: Vector3<f64>) {
        // Pointing +x (the box is on the left base's axis, y = 0.5), fingers opening vertically.
        let lr = rot(Vector3::x(), PI / 2.0);
        let g = box_ + Vector3::new(-0.015, 0.0, 0.0);
        let back = Vector3::new(-0.12, 0.0, 0.0);
        let away = Vector3::new(-0.1, 0.0, 0.0);
        self.left = vec![
            self.start_left,
            wp(100, g + back, lr, 1.0),
            wp(Self::HANDOVER_PLAN, g + back, lr, 1.0),
            wp(260, g, lr, 1.0),
            wp(290, g, lr, 0.0),
            wp(360, g + away, lr, 0.0),
            wp(400, g + away, lr, 0.0),
        ];
    }
}

impl Expert for TransferCube {
    fn observe(&mut self, t: u32, line: &EpisodeLine) -> Result<()> {
        if t == Self::HANDOVER_PLAN {
            let (b, _) = pose_of(line, "red_box")?;
            self.plan_left(Vector3::from(b));
        }
        Ok(())
    }

    fn plan(&self, t: u32) -> [(Vector3<f64>, UnitQuaternion<f64>, f64); 2] {
        [interpolate(&self.left, t), interpolate(&self.right, t)]
    }

    /// Quiet around the grasps and releases, and for the right hand from the left's plan (made
    /// from where the cube is then) until its release: the cube must stay where it was seen.
    fn noise_envelope(&self, arm: usize, t: u32, quiet_grasps: bool) -> f64 {
        if arm == 0 {
            grasp_envelope(&self.left, t, quiet_grasps)
        } else {
            grasp_envelope(&self.right, t, quiet_grasps).min(quiet(Self::HANDOVER_PLAN, Self::RELEASE, t))
        }
    }
}

/// How far past the peg's seat the insertion expert pushes it unless told otherwise (m).
pub const INSERTION_PRESS: f64 = 0.01;

/// expert.py's InsertionExpert: both objects lifted to face each other, the peg servoed onto the
/// socket's axis (sideways errors integrated, depth along the axis commanded).
struct Insertion {
    left: Vec<Waypoint>,
    right: Vec<Waypoint>,
    grip: Option<(Vector3<f64>, f64)>,
    lateral: Vector3<f64>,
    servo_target: Option<Vector3<f64>>,
    /// The peg centre's final distance from the socket's along its axis (m).
    final_depth: f64,
}

impl Insertion {
    const SERVO_FROM: u32 = 245;
    const BLEND: u32 = 30;
    const PUSH: u32 = 100;
    const GAIN: f64 = 0.05;
    /// The peg centre's distance from the socket's along its axis when the peg touches the
    /// socket's pin, the task's success (measured on the replay oracle: about 100 mm).
    pub(crate) const SEATED_DEPTH: f64 = 0.10;

    fn new(line: &EpisodeLine, start: [Waypoint; 2]) -> Result<Self> {
        let (p, _) = pose_of(line, "red_peg")?;
        let (s, _) = pose_of(line, "blue_socket")?;
        let (peg, socket) = (Vector3::new(p[0], p[1], 0.01), Vector3::new(s[0], s[1], 0.022));
        let meet = Vector3::new(0.0, 0.5, 0.15);
        let pitch = 60f64.to_radians();
        let l = |t, p: Vector3<f64>, open| aimed(t, LEFT_BASE, p, pitch, 0.0, open);
        let r = |t, p: Vector3<f64>, open| aimed(t, RIGHT_BASE, p, pitch, 0.0, open);
        let sg = socket + Vector3::new(0.0, 0.0, 0.022);
        let pg = peg + Vector3::new(0.0, 0.0, 0.03);
        let up = |h| Vector3::new(0.0, 0.0, h);
        let left = vec![
            start[0],
            l(90, sg + up(0.12), 1.0),
            l(130, sg + up(0.03), 1.0),
            l(150, sg, 1.0),
            l(175, sg, 0.0),
            l(240, meet + Vector3::new(-0.1, 0.0, 0.0), 0.0),
            l(400, meet + Vector3::new(-0.1, 0.0, 0.0), 0.0),
        ];
        let right = vec![
            start[1],
            r(90, pg + up(0.12), 1.0),
            r(130, pg + up(0.03), 1.0),
            r(150, pg, 1.0),
            r(175, pg, 0.0),
            r(240, meet + Vector3::new(0.12, 0.0, 0.02), 0.0),
            r(400, meet + Vector3::new(0.12, 0.0, 0.02), 0.0),
        ];
        Ok(Self {
            left,
            right,
            grip: None,
            lateral: Vector3::zeros(),
            servo_target: None,
            final_depth: Self::SEATED_DEPTH - INSERTION_PRESS,
        })
    }
}

impl Expert for Insertion {
    fn observe(&mut self, t: u32, line: &EpisodeLine) -> Result<()> {
        if t < Self::SERVO_FROM {
            return Ok(());
        }
        let (p, _) = pose_of(line, "red_peg")?;
        let (s, q) = pose_of(line, "blue_socket")?;
        let (peg, socket) = (Vector3::from(p), Vector3::from(s));
        let axis = q * Vector3::x();
        let (grip, depth0) =
            *self.grip.get_or_insert_with(|| (interpolate(&self.right, t).0 - peg, (peg - socket).dot(&axis)));
        let s = (f64::from(t - Self::SERVO_FROM) / f64::from(Self::PUSH)).min(1.0);
        let want = socket + axis * (depth0 + s * (self.final_depth - depth0));
        if t >= Self::SERVO_FROM + Self::BLEND {
            let err = want - peg;
            self.lateral += (err - axis * err.dot(&axis)) * Self::GAIN;
            let n = self.lateral.norm();
            if n > 0.03 {
                self.lateral *= 0.03 / n;
            }
        }
        self.servo_target = Some(want + grip + self.lateral);
        Ok(())
    }

    fn plan(&self, t: u32) -> [(Vector3<f64>, UnitQuaternion<f64>, f64); 2] {
        let (mut pos, r, g) = interpolate(&self.right, t);
        if let Some(target) = self.servo_target {
            let b = (f64::from(t.saturating_sub(Self::SERVO_FROM)) / f64::from(Self::BLEND)).min(1.0);
            pos += (target - pos) * b;
        }
        [interpolate(&self.left, t), (pos, r, g)]
    }

    /// Quiet around the grasps and from the servo on: the peg goes in within millimetres.
    fn noise_envelope(&self, arm: usize, t: u32, quiet_grasps: bool) -> f64 {
        let servo = ramp(Self::SERVO_FROM.saturating_sub(t));
        grasp_envelope(if arm == 0 { &self.left } else { &self.right }, t, quiet_grasps).min(servo)
    }

    fn set_press(&mut self, press: f64) {
        self.final_depth = Self::SEATED_DEPTH - press;
    }
}

/// Where an arm's tool is at ALOHA's start pose, at tick 0, closed.
fn start_waypoint(kinematics: &ArmKinematics, base: [f64; 2]) -> Waypoint {
    let f = kinematics.forward(&Joints::from(START_ARM_POSE));
    let r = Rotation3::from_matrix_unchecked(f.fixed_view::<3, 3>(0, 0).into_owned());
    let mut w = wp(0, f.fixed_view::<3, 1>(0, 3).into_owned(), UnitQuaternion::from_rotation_matrix(&r), 0.0);
    w.aim = radial_aim(base, &w.pos, &w.rot);
    w
}

fn homogeneous(pos: &Vector3<f64>, rot: &UnitQuaternion<f64>) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(rot.to_rotation_matrix().matrix());
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(pos);
    m
}

/// What an expert did in one episode, beyond success.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ExpertStats {
    /// Ticks (per arm) whose target IK could not reach: that arm kept its previous target.
    pub ik_failures: u32,
    /// Ticks (per arm) on which the safety layer changed the target.
    pub interventions: u32,
    /// The union of the interventions' bits (`safety::Intervention`).
    pub kinds: u16,
}

/// A perturbation of the expert's executed tool poses (DART-style demonstrations: the arm is
/// pushed off the plan, the recorded target stays the plan, so a policy learns to come back).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ToolNoise {
    /// Root mean square of the position offset (metres).
    pub position_rms: f64,
    /// Root mean square of the rotation offset (radians).
    pub rotation_rms: f64,
    /// Correlation time (seconds): the offset drifts (Ornstein-Uhlenbeck) instead of jittering
    /// per tick, which position control would only filter out.
    pub correlation_s: f64,
    /// Keep the noise on through grasps and releases. Off, the hands close exactly where the
    /// plan says; on, they close off the object's centre and the demonstration shows how the rest
    /// of the task makes up for a grasp the policy's own errors will also put off centre.
    pub through_grasps: bool,
}

impl ToolNoise {
    /// Quiet at grasps and releases; refuses what is not a finite, non-negative size or a positive
    /// correlation time.
    pub fn new(position_rms: f64, rotation_rms: f64, correlation_s: f64) -> Result<Self> {
        if !(position_rms.is_finite() && position_rms >= 0.0 && rotation_rms.is_finite() && rotation_rms >= 0.0) {
            bail!("tool noise must be finite and not negative (got {position_rms} m, {rotation_rms} rad)");
        }
        if !(correlation_s.is_finite() && correlation_s > 0.0) {
            bail!("tool noise correlation time must be positive (got {correlation_s} s)");
        }
        Ok(Self { position_rms, rotation_rms, correlation_s, through_grasps: false })
    }
}

/// The drifting offsets of both arms: per arm a position and a rotation vector, each stationary
/// with the configured root mean square norm.
struct Drift {
    config: ToolNoise,
    noise: Rng,
    offsets: [[Vector3<f64>; 2]; 2],
}

impl Drift {
    fn new(config: ToolNoise, seed: u64) -> Self {
        let mut d = Self { config, noise: Rng::new(seed), offsets: [[Vector3::zeros(); 2]; 2] };
        // Start from the stationary distribution, not from zero.
        for arm in 0..2 {
            d.offsets[arm] = [d.draw(config.position_rms), d.draw(config.rotation_rms)];
        }
        d
    }

    fn draw(&mut self, rms: f64) -> Vector3<f64> {
        Vector3::new(self.noise.normal(), self.noise.normal(), self.noise.normal()) * (rms / 3f64.sqrt())
    }

    /// One tick of the process for `arm`: (position offset, rotation offset).
    fn step(&mut self, arm: usize) -> (Vector3<f64>, UnitQuaternion<f64>) {
        let a = (-DT / self.config.correlation_s).exp();
        let b = (1.0 - a * a).sqrt();
        let (p, r) = (self.draw(self.config.position_rms), self.draw(self.config.rotation_rms));
        let [op, or] = &mut self.offsets[arm];
        *op = *op * a + p * b;
        *or = *or * a + r * b;
        (*op, UnitQuaternion::from_scaled_axis(*or))
    }
}

/// A scripted expert of one episode, from its plan to safe joint commands.
pub struct ScriptedExpert {
    plan: Box<dyn Expert>,
    layers: [SafetyLayer; 2],
    iks: [ArmKinematics; 2],
    previous: [Option<ArmState>; 2],
    ik_seed: [Joints; 2],
    /// With noise: the IK solution of the unperturbed plan (the target to record) and the drift.
    intended: Option<([Joints; 2], Drift)>,
    stats: ExpertStats,
}

impl std::fmt::Debug for ScriptedExpert {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ScriptedExpert").field("stats", &self.stats).finish_non_exhaustive()
    }
}

impl ScriptedExpert {
    /// The expert of `task` for the episode whose reset line is `reset` (two arms, left first).
    pub fn new(robot: &RobotConfig, task: &str, reset: &EpisodeLine) -> Result<Self> {
        if robot.arms.len() != 2 {
            bail!("the scripted experts drive two arms; robot `{}` has {}", robot.name, robot.arms.len());
        }
        let layers =
            [SafetyLayer::new(&robot.arms[0], &robot.safety)?, SafetyLayer::new(&robot.arms[1], &robot.safety)?];
        let iks =
            [ArmKinematics::new(&robot.arms[0], &robot.safety)?, ArmKinematics::new(&robot.arms[1], &robot.safety)?];
        let start_q = Joints::from(START_ARM_POSE);
        let start: [Waypoint; 2] = std::array::from_fn(|i| start_waypoint(layers[i].kinematics(), ARM_BASES[i]));
        let plan: Box<dyn Expert> = match task {
            "transfer_cube" => Box::new(TransferCube::new(reset, start)?),
            "insertion" => Box::new(Insertion::new(reset, start)?),
            other => bail!("no scripted expert for task `{other}`"),
        };
        Ok(Self {
            plan,
            layers,
            iks,
            previous: [None, None],
            ik_seed: [start_q; 2],
            intended: None,
            stats: ExpertStats::default(),
        })
    }

    /// Executes the plan pushed off by `noise` (seeded by `seed`); [`Self::intended`] then gives
    /// the unperturbed targets.
    pub fn with_noise(mut self, noise: ToolNoise, seed: u64) -> Self {
        self.intended = Some((self.ik_seed, Drift::new(noise, seed)));
        self
    }

    /// Insertion: the expert pushes the peg `press` metres past its seated depth (default
    /// [`INSERTION_PRESS`]; other tasks ignore it). The demonstrations then show the push going
    /// on until the peg seats: a policy that cannot tell the objects' offsets in the hands to the
    /// millimetre stops short of the seat by the spread of those offsets (the hands' separation it
    /// aims for is the demonstrations' mean), and a deeper press moves that aim past the seat.
    pub fn with_insertion_press(mut self, press: f64) -> Self {
        self.plan.set_press(press);
        self
    }

    /// With noise, the joints of the unperturbed plan at the last tick (IK of the plan's pose,
    /// before the safety layer) for `arm`; `None` without noise, where the command is the plan.
    pub fn intended(&self, arm: usize) -> Option<Joints> {
        self.intended.as_ref().and_then(|(j, _)| j.get(arm).copied())
    }

    /// The commands of tick `t` (1-based) given the previous tick's line.
    pub fn commands(&mut self, t: u32, line: &EpisodeLine) -> Result<Vec<ArmCommand>> {
        self.plan.observe(t, line)?;
        let mut out = Vec::with_capacity(2);
        for (arm, (mut pos, mut rot, open)) in self.plan.plan(t).into_iter().enumerate() {
            if let Some((clean, drift)) = &mut self.intended {
                // The unperturbed plan keeps its own warm start, so the recorded target is the
                // one the noiseless expert would command.
                if let Ok(sol) = self.iks[arm].inverse(&homogeneous(&pos, &rot), &clean[arm]) {
                    clean[arm] = sol.joints;
                }
                let (dp, dr) = drift.step(arm);
                let e = self.plan.noise_envelope(arm, t, !drift.config.through_grasps);
                pos += dp * e;
                rot = UnitQuaternion::from_scaled_axis(dr.scaled_axis() * e) * rot;
            }
            match self.iks[arm].inverse(&homogeneous(&pos, &rot), &self.ik_seed[arm]) {
                Ok(sol) => self.ik_seed[arm] = sol.joints,
                // Keep the last solution: the arm holds its target.
                Err(_) => self.stats.ik_failures += 1,
            }
            let layer = &self.layers[arm];
            // As in the expert's original check: the previous command stands for the measured
            // state (position control tracks it within a tick here).
            let measured = self.previous[arm]
                .unwrap_or(ArmState { joints: Joints::from(START_ARM_POSE), gripper: layer.gripper_joint(0.0) });
            let target = Target { joints: self.ik_seed[arm], gripper_openness: open };
            let safe = layer.limit(self.previous[arm].as_ref(), &measured, &target, DT)?;
            if !safe.interventions.is_empty() {
                self.stats.interventions += 1;
                self.stats.kinds |= safe.interventions.bits();
            }
            self.previous[arm] = Some(safe.command);
            out.push(ArmCommand { arm, command: safe.command, interventions: safe.interventions });
        }
        Ok(out)
    }

    pub fn stats(&self) -> ExpertStats {
        self.stats
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    /// Quiet grasps silence the noise from NOISE_QUIET ticks before a grasp until as long after,
    /// ramping back beside; noise through the grasps leaves it on everywhere.
    #[test]
    fn grasps_are_quiet_unless_the_noise_goes_through_them() {
        let p = Vector3::new(0.1, 0.5, 0.1);
        let r = UnitQuaternion::identity();
        // Open until tick 150, closed from 175: the grasp is the segment 150..175.
        let w = [wp(0, p, r, 1.0), wp(150, p, r, 1.0), wp(175, p, r, 0.0), wp(300, p, r, 0.0)];
        for t in [140, 150, 160, 175, 185] {
            assert_eq!(grasp_envelope(&w, t, true), 0.0, "tick {t}");
        }
        assert_eq!(grasp_envelope(&w, 100, true), 1.0);
        let ramping = grasp_envelope(&w, 200, true);
        assert!(ramping > 0.0 && ramping < 1.0, "tick 200: {ramping}");
        for t in [140, 160, 185, 200, 300] {
            assert_eq!(grasp_envelope(&w, t, false), 1.0, "tick {t}");
        }
        // The move out of the start pose (here opening, 0..90) stays quiet either way.
        let start = [wp(0, p, r, 0.0), wp(90, p, r, 1.0), wp(150, p, r, 1.0), wp(175, p, r, 0.0)];
        assert_eq!(grasp_envelope(&start, 50, false), 0.0);
        assert_eq!(grasp_envelope(&start, 160, false), 1.0);
        assert_eq!(grasp_envelope(&start, 160, true), 0.0);
    }

    /// The move out of the start pose down to a grasp keeps the wrist on its branch: forearm_roll
    /// and wrist_rotate near 0 on every tick, and no step the safety layer would slow.
    #[test]
    fn moves_out_of_the_start_pose_keep_the_wrist_unflipped() {
        let root = &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let robot: RobotConfig = flowactor_runtime::config::load(root.join("configs/aloha-sim.toml")).unwrap();
        let pitch = 60f64.to_radians();
        // Seed 1's socket and peg (the left and right arm), 12 cm above their grasps.
        let goals = [Vector3::new(-0.170, 0.429, 0.164), Vector3::new(0.142, 0.544, 0.160)];
        for (arm, goal) in goals.iter().enumerate() {
            let kinematics = ArmKinematics::new(&robot.arms[arm], &robot.safety).unwrap();
            let layer = SafetyLayer::new(&robot.arms[arm], &robot.safety).unwrap();
            let start = start_waypoint(&kinematics, ARM_BASES[arm]);
            assert!(start.aim.is_some(), "arm {arm}: the start pose is not radial");
            let plan = [start, aimed(90, ARM_BASES[arm], *goal, pitch, 0.0, 1.0)];
            let mut q = Joints::from(START_ARM_POSE);
            for t in 1..=90 {
                let (pos, rot, _) = interpolate(&plan, t);
                let next = kinematics.inverse(&homogeneous(&pos, &rot), &q).unwrap().joints;
                let limits = layer.joint_speed_limits() * DT;
                assert!((next - q).abs().iter().zip(limits.iter()).all(|(d, l)| d <= l), "arm {arm} tick {t}");
                assert!(next[3].abs() < 0.1 && next[5].abs() < 0.1, "arm {arm} tick {t}: {next:?}");
                q = next;
            }
        }
    }

    /// The press moves the servo's goal along the socket's axis by exactly the difference of the
    /// presses, and nothing else: the same peg, socket and tick give the same lateral target.
    #[test]
    fn a_deeper_press_moves_the_peg_goal_along_the_socket_axis_only() {
        let root = &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let robot: RobotConfig = flowactor_runtime::config::load(root.join("configs/aloha-sim.toml")).unwrap();
        // The socket turned 90 degrees about z: its axis is world y, not x.
        let (c, s) = (std::f64::consts::FRAC_PI_4.cos(), std::f64::consts::FRAC_PI_4.sin());
        let line = EpisodeLine::parse(&format!(
            "episode=0 tick=0 red_peg=0.15,0.5,0.01,1,0,0,0 blue_socket=-0.1,0.5,0.02,{c},0,0,{s}"
        ));
        let goal = |press: f64| {
            let mut e = ScriptedExpert::new(&robot, "insertion", &line).unwrap().with_insertion_press(press);
            let end = Insertion::SERVO_FROM + Insertion::PUSH;
            for t in [Insertion::SERVO_FROM, end] {
                e.plan.observe(t, &line).unwrap();
            }
            e.plan.plan(end)[1].0
        };
        let (shallow, deep) = (goal(INSERTION_PRESS), goal(0.04));
        let d = deep - shallow;
        assert!((d.y + 0.03).abs() < 1e-9, "along the axis: {d:?}");
        assert!(d.x.abs() < 1e-9 && d.z.abs() < 1e-9, "off the axis: {d:?}");
    }
}
