//! Scripted experts through the bridge's IK and safety layer, on the simulated ALOHA (issue 8
//! item 3): the same waypoint plans as `sim/flowactor_sim/expert.py`, but every tick's tool poses
//! go through [`ArmKinematics::inverse`] (warm-started from the last command) and
//! [`SafetyLayer::limit`] like any policy's, and out through the bridge's [`RobotIo`] to the
//! lockstep simulator. Success is the simulator's (gym-aloha's reward 4 at some tick).
//!
//! Episodes per task: `FLOWACTOR_SIM_EPISODES` (default 1, seed 2000, to keep CI short), seeds
//! from `FLOWACTOR_SIM_FIRST_SEED`; each task's test fails below 95% successes. Measured with 50
//! (seeds 0..49, 2 minutes per task): transfer-cube 50/50, insertion 42/50, so insertion does not
//! yet meet the 95% of issue 8 through the bridge (the Python IK of expert.py gets 50/50): its
//! failures end at reward 3, the peg touching the socket but not the pin, and its arms are slowed
//! by the safety layer's joint velocity limit on most ticks. Needs the simulator's Python
//! environment (`sim/setup.sh`); without it the test fails, it never skips.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

mod support;

use std::collections::HashMap;
use std::f64::consts::PI;
use std::sync::Arc;
use std::time::{Duration, Instant};

use flowactor_bridge::clock::{Clock, MonotonicClock};
use flowactor_bridge::codecs::{StringMsg, TypeHashMode};
use flowactor_bridge::control::ArmCommand;
use flowactor_bridge::kinematics::{ArmKinematics, Joints, START_ARM_POSE};
use flowactor_bridge::safety::{ArmState, SafetyLayer, Target};
use flowactor_bridge::transport::robot_io::RobotIo;
use flowactor_bridge::transport::zenoh_io::{Keys, LatestSubscriber};
use nalgebra::{Matrix4, Quaternion, Rotation3, UnitQuaternion, Vector3};
use support::sim::wait_for;
use zenoh::Wait;

const TICKS: u32 = 400;
const DT: f64 = 0.02;

#[derive(Clone, Copy)]
struct Waypoint {
    t: u32,
    pos: Vector3<f64>,
    rot: UnitQuaternion<f64>,
    open: f64,
}

fn wp(t: u32, pos: Vector3<f64>, rot: UnitQuaternion<f64>, open: f64) -> Waypoint {
    Waypoint { t, pos, rot, open }
}

fn interpolate(w: &[Waypoint], t: u32) -> (Vector3<f64>, UnitQuaternion<f64>, f64) {
    if t <= w[0].t {
        return (w[0].pos, w[0].rot, w[0].open);
    }
    for pair in w.windows(2) {
        let (a, b) = (pair[0], pair[1]);
        if t <= b.t {
            let s = f64::from(t - a.t) / f64::from(b.t - a.t);
            return (a.pos + (b.pos - a.pos) * s, a.rot.slerp(&b.rot, s), a.open + s * (b.open - a.open));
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

/// The episode line (`key=value ...`) as a map.
fn parse_line(line: &str) -> HashMap<String, String> {
    line.split_whitespace().filter_map(|kv| kv.split_once('=')).map(|(k, v)| (k.to_owned(), v.to_owned())).collect()
}

fn pose_of(line: &HashMap<String, String>, name: &str) -> ([f64; 3], UnitQuaternion<f64>) {
    let v: Vec<f64> = line[name].split(',').map(|x| x.parse().unwrap()).collect();
    ([v[0], v[1], v[2]], UnitQuaternion::from_quaternion(Quaternion::new(v[3], v[4], v[5], v[6])))
}

/// An expert: waypoints per arm, and what it does with the object poses of each tick.
trait Expert {
    fn observe(&mut self, _t: u32, _line: &HashMap<String, String>) {}
    fn plan(&self, t: u32) -> [(Vector3<f64>, UnitQuaternion<f64>, f64); 2];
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

    fn new(line: &HashMap<String, String>, start: [Waypoint; 2]) -> Self {
        let (b, _) = pose_of(line, "red_box");
        let box_ = Vector3::new(b[0], b[1], 0.02);
        let meet = Vector3::new(0.0, 0.5, 0.25);
        let pitch = 60f64.to_radians();
        let r = |t, p: Vector3<f64>, open| wp(t, p, radial(RIGHT_BASE, &p, pitch, 0.0), open);
        let grasp = box_ + Vector3::new(0.0, 0.0, 0.022);
        let right = vec![
            start[1],
            r(60, grasp + Vector3::new(0.0, 0.0, 0.10), 1.0),
            r(100, grasp + Vector3::new(0.0, 0.0, 0.03), 1.0),
            r(125, grasp, 1.0),
            r(150, grasp, 0.0),
            r(210, meet, 0.0),
            r(300, meet, 0.0),
            r(320, meet, 1.0),
            r(360, meet + Vector3::new(0.1, 0.0, 0.05), 1.0),
            r(400, meet + Vector3::new(0.1, 0.0, 0.05), 1.0),
        ];
        let mut e = Self { left: Vec::new(), right, start_left: start[0] };
        e.plan_left(meet + Vector3::new(0.0, 0.0, -0.028));
        e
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
    fn observe(&mut self, t: u32, line: &HashMap<String, String>) {
        if t == Self::HANDOVER_PLAN {
            let (b, _) = pose_of(line, "red_box");
            self.plan_left(Vector3::from(b));
        }
    }

    fn plan(&self, t: u32) -> [(Vector3<f64>, UnitQuaternion<f64>, f64); 2] {
        [interpolate(&self.left, t), interpolate(&self.right, t)]
    }
}

/// expert.py's InsertionExpert: both objects lifted to face each other, the peg servoed onto the
/// socket's axis (sideways errors integrated, depth along the axis commanded).
struct Insertion {
    left: Vec<Waypoint>,
    right: Vec<Waypoint>,
    grip: Option<(Vector3<f64>, f64)>,
    lateral: Vector3<f64>,
    servo_target: Option<Vector3<f64>>,
}

impl Insertion {
    const SERVO_FROM: u32 = 245;
    const BLEND: u32 = 30;
    const PUSH: u32 = 100;
    const GAIN: f64 = 0.05;
    const FINAL_DEPTH: f64 = 0.09;

    fn new(line: &HashMap<String, String>, start: [Waypoint; 2]) -> Self {
        let (p, _) = pose_of(line, "red_peg");
        let (s, _) = pose_of(line, "blue_socket");
        let (peg, socket) = (Vector3::new(p[0], p[1], 0.01), Vector3::new(s[0], s[1], 0.022));
        let meet = Vector3::new(0.0, 0.5, 0.15);
        let pitch = 60f64.to_radians();
        let l = |t, p: Vector3<f64>, open| wp(t, p, radial(LEFT_BASE, &p, pitch, 0.0), open);
        let r = |t, p: Vector3<f64>, open| wp(t, p, radial(RIGHT_BASE, &p, pitch, 0.0), open);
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
        Self { left, right, grip: None, lateral: Vector3::zeros(), servo_target: None }
    }
}

impl Expert for Insertion {
    fn observe(&mut self, t: u32, line: &HashMap<String, String>) {
        if t < Self::SERVO_FROM {
            return;
        }
        let (p, _) = pose_of(line, "red_peg");
        let (s, q) = pose_of(line, "blue_socket");
        let (peg, socket) = (Vector3::from(p), Vector3::from(s));
        let axis = q * Vector3::x();
        let (grip, depth0) =
            *self.grip.get_or_insert_with(|| (interpolate(&self.right, t).0 - peg, (peg - socket).dot(&axis)));
        let s = (f64::from(t - Self::SERVO_FROM) / f64::from(Self::PUSH)).min(1.0);
        let want = socket + axis * (depth0 + s * (Self::FINAL_DEPTH - depth0));
        if t >= Self::SERVO_FROM + Self::BLEND {
            let err = want - peg;
            self.lateral += (err - axis * err.dot(&axis)) * Self::GAIN;
            let n = self.lateral.norm();
            if n > 0.03 {
                self.lateral *= 0.03 / n;
            }
        }
        self.servo_target = Some(want + grip + self.lateral);
    }

    fn plan(&self, t: u32) -> [(Vector3<f64>, UnitQuaternion<f64>, f64); 2] {
        let (mut pos, r, g) = interpolate(&self.right, t);
        if let Some(target) = self.servo_target {
            let b = (f64::from(t.saturating_sub(Self::SERVO_FROM)) / f64::from(Self::BLEND)).min(1.0);
            pos += (target - pos) * b;
        }
        [interpolate(&self.left, t), (pos, r, g)]
    }
}

fn homogeneous(pos: &Vector3<f64>, rot: &UnitQuaternion<f64>) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(rot.to_rotation_matrix().matrix());
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(pos);
    m
}

struct Outcome {
    success: bool,
    highest_reward: u32,
    ik_failures: u32,
    interventions: u32,
    /// The union of the interventions' bits (`safety::Intervention`).
    kinds: u16,
}

fn query_line(session: &zenoh::Session, selector: &str) -> HashMap<String, String> {
    let replies = session.get(selector).timeout(Duration::from_secs(30)).wait().unwrap();
    let reply =
        replies.recv_timeout(Duration::from_secs(30)).unwrap().unwrap_or_else(|| panic!("`{selector}`: no reply"));
    match reply.result() {
        Ok(sample) => parse_line(&sample.payload().try_to_string().unwrap()),
        Err(e) => panic!("`{selector}`: {}", e.payload().try_to_string().unwrap_or_default()),
    }
}

#[allow(clippy::too_many_arguments)]
fn episode(
    session: &zenoh::Session,
    io: &mut RobotIo,
    episode_line: &LatestSubscriber<StringMsg>,
    layers: &[SafetyLayer; 2],
    iks: &[ArmKinematics; 2],
    task: &str,
    seed: u64,
) -> Outcome {
    let reset = query_line(session, &format!("flowactor/sim/reset?seed={seed}"));
    assert_eq!(reset["task"], task);
    let start_q = Joints::from(START_ARM_POSE);
    let start: [Waypoint; 2] = std::array::from_fn(|i| {
        let f = layers[i].kinematics().forward(&start_q);
        let r = Rotation3::from_matrix_unchecked(f.fixed_view::<3, 3>(0, 0).into_owned());
        wp(0, f.fixed_view::<3, 1>(0, 3).into_owned(), UnitQuaternion::from_rotation_matrix(&r), 0.0)
    });
    let mut expert: Box<dyn Expert> = match task {
        "transfer_cube" => Box::new(TransferCube::new(&reset, start)),
        _ => Box::new(Insertion::new(&reset, start)),
    };
    let mut previous: [Option<ArmState>; 2] = [None, None];
    let mut ik_seed = [start_q; 2];
    let (mut ik_failures, mut interventions, mut kinds) = (0, 0, 0u16);
    let mut line = reset.clone();
    for t in 1..=TICKS {
        expert.observe(t, &line);
        for (arm, (pos, rot, open)) in expert.plan(t).into_iter().enumerate() {
            let kin = &iks[arm];
            match kin.inverse(&homogeneous(&pos, &rot), &ik_seed[arm]) {
                Ok(sol) => ik_seed[arm] = sol.joints,
                Err(_) => ik_failures += 1, // keep the last solution: the arm holds its target
            }
            let measured =
                previous[arm].unwrap_or(ArmState { joints: start_q, gripper: layers[arm].gripper_joint(0.0) });
            let target = Target { joints: ik_seed[arm], gripper_openness: open };
            let safe = layers[arm].limit(previous[arm].as_ref(), &measured, &target, DT).unwrap();
            if !safe.interventions.is_empty() {
                interventions += 1;
                kinds |= safe.interventions.bits();
            }
            previous[arm] = Some(safe.command);
            io.publish_command(&ArmCommand { arm, command: safe.command, interventions: safe.interventions }, 0)
                .unwrap();
        }
        let (ep, tick) = (reset["episode"].clone(), t.to_string());
        let mut next = None;
        wait_for(&format!("tick {t} of episode {ep}"), 30, || {
            next = episode_line
                .latest()
                .try_read(0, |r| parse_line(&r.message.data))
                .map(|(_, l)| l)
                .filter(|l| l.get("episode") == Some(&ep) && l.get("tick") == Some(&tick));
            next.is_some()
        });
        line = next.unwrap();
    }
    Outcome {
        success: line["success"] == "true",
        highest_reward: line["highest_reward"].parse().unwrap(),
        ik_failures,
        interventions,
        kinds,
    }
}

fn env_u64(name: &str, default: u64) -> u64 {
    std::env::var(name).map_or(default, |v| v.parse().unwrap_or_else(|e| panic!("{name}={v}: {e}")))
}

fn run_task(task: &str) {
    let robot = support::sim_robot();
    let episodes = env_u64("FLOWACTOR_SIM_EPISODES", 1);
    let first = env_u64("FLOWACTOR_SIM_FIRST_SEED", 2000);
    let endpoint = support::sim::free_endpoint();
    let mut sim = support::sim::start(&endpoint, &["--task", task, "--lockstep", "--camera-every", "1000000"]);
    let session = support::sim::connect(&mut sim, &endpoint);
    let keys = Keys::new(&robot.transport, TypeHashMode::Humble);
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
    let mut io = RobotIo::declare(&session, &robot, &keys, clock.clone()).unwrap();
    let episode_line =
        LatestSubscriber::<StringMsg>::declare(&session, &keys, "/flowactor/sim/episode", clock).unwrap();
    let layers = [0, 1].map(|i| SafetyLayer::new(&robot.arms[i], &robot.safety).unwrap());
    let iks = [0, 1].map(|i| ArmKinematics::new(&robot.arms[i], &robot.safety).unwrap());
    // The simulator answers queries once it is up.
    wait_for("the simulator's control plane", 60, || {
        session.get("flowactor/sim/step?ticks=0").timeout(Duration::from_secs(1)).wait().unwrap().recv().is_ok()
    });
    let started = Instant::now();
    let mut successes = 0;
    for seed in first..first + episodes {
        let o = episode(&session, &mut io, &episode_line, &layers, &iks, task, seed);
        println!(
            "{task} seed {seed}: {} (highest reward {}, IK failures {}, ticks with safety interventions {}, kinds {:#06x})",
            if o.success { "success" } else { "failure" },
            o.highest_reward,
            o.ik_failures,
            o.interventions,
            o.kinds
        );
        successes += u64::from(o.success);
    }
    println!(
        "{task}: {successes}/{episodes} successes through the bridge's IK and safety layer, seeds {first}..{}, {:.0} s",
        first + episodes - 1,
        started.elapsed().as_secs_f64()
    );
    // At least 95% (issue 8); with one episode that is all of them.
    assert!(successes * 100 >= episodes * 95, "{task}: {successes}/{episodes} successes, below 95%");
    assert!(sim.0.try_wait().unwrap().is_none(), "the simulator died during the test");
}

#[test]
fn transfer_cube_expert_through_the_bridge() {
    run_task("transfer_cube");
}

#[test]
fn insertion_expert_through_the_bridge() {
    run_task("insertion");
}
