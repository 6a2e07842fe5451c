//! The bridge's vx300s FK against the simulator's MuJoCo model.
//!
//! For random joint vectors within the limits of configs/aloha-sim.toml, `sim/fk_poses.py` sets
//! the arm's joints in gym-aloha's scene and prints MuJoCo's world poses; this test compares them
//! with [`ArmKinematics::forward`] on the configured arms:
//! - the tool frame (`ee_gripper_link`, the point between the fingertips, the home pose `M` of the
//!   Interbotix model, `tool_offset = 0`): the sim has no body there, so fk_poses.py builds it from
//!   the finger bodies (URDF `ee_bar`) plus the URDF's 0.0385 m to `ee_gripper_link`;
//! - the sim's `gripper_link` body, the wrist_rotate frame 0.1072 m behind the tool frame along its
//!   x axis (0.042825 + 0.025875 + 0.0385, the URDF's ee_arm, ee_bar and ee_gripper offsets): the
//!   same FK with `tool_offset = [-0.1072, 0, 0]`. Comparing the tool frame with `gripper_link`
//!   directly would be off by exactly those 107.2 mm (the trap sim-notes.md warns about);
//! - each arm's `base_to_world` against the sim's `vx300s_left` / `vx300s_right` bodies.
//!
//! Positions must agree to 1 mm and orientations to 0.01 rad. The simulator's Python
//! environment is needed (`sim/setup.sh`; `.ci/run` creates it). Without it the test fails with
//! a message saying so: it never skips.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

mod support;

use std::io::Write;
use std::path::PathBuf;
use std::process::{Command, Stdio};

use flowactor_bridge::kinematics::{ArmKinematics, JOINT_COUNT, Joints, rotation_angle};
use nalgebra::{Matrix3, Matrix4, Vector3};

const POSITION_TOLERANCE: f64 = 1e-3;
const ROTATION_TOLERANCE: f64 = 1e-2;
/// Random joint vectors per arm.
const SAMPLES: usize = 200;
/// `gripper_link` to `ee_gripper_link` along x: URDF ee_arm 0.042825 + ee_bar 0.025875 + ee_gripper 0.0385.
const GRIPPER_LINK_TO_TOOL: f64 = 0.1072;

/// splitmix64: a fixed, dependency-free sequence, so a failure names reproducible joint vectors.
struct Rng(u64);

impl Rng {
    fn next_f64(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64
    }
}

struct SimPose {
    arm: String,
    gripper_link: Matrix4<f64>,
    ee: Vector3<f64>,
}

fn floats(s: &[&str]) -> Vec<f64> {
    s.iter().map(|x| x.parse::<f64>().unwrap_or_else(|e| panic!("fk_poses.py printed `{x}`: {e}"))).collect()
}

fn pose(v: &[f64]) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    for i in 0..3 {
        m[(i, 3)] = v[i];
        for j in 0..3 {
            m[(i, j)] = v[3 + 3 * i + j];
        }
    }
    m
}

/// Runs fk_poses.py on `inputs` (arm name, joints); returns the base poses and one pose per input.
fn mujoco_poses(inputs: &[(String, Joints)]) -> (Vec<(String, Matrix4<f64>)>, Vec<SimPose>) {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../sim/fk_poses.py");
    let mut child = Command::new(support::sim::python())
        .arg(&script)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {}: {e}; run sim/setup.sh", script.display()));
    let mut text = String::new();
    for (arm, q) in inputs {
        let qs: Vec<String> = q.iter().map(|x| format!("{x:?}")).collect();
        text.push_str(&format!("{arm} {}\n", qs.join(" ")));
    }
    child.stdin.take().unwrap().write_all(text.as_bytes()).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{} failed ({}): {}\nrun sim/setup.sh if the simulator's packages are missing",
        script.display(),
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let mut bases = Vec::new();
    let mut poses = Vec::new();
    for line in String::from_utf8(out.stdout).unwrap().lines() {
        let p: Vec<&str> = line.split_whitespace().collect();
        match p.as_slice() {
            ["base", arm, rest @ ..] if rest.len() == 12 => bases.push(((*arm).to_owned(), pose(&floats(rest)))),
            ["pose", arm, _, "gripper_link", g @ .., "ee", ex, ey, ez] if g.len() == 12 => poses.push(SimPose {
                arm: (*arm).to_owned(),
                gripper_link: pose(&floats(g)),
                ee: Vector3::from_vec(floats(&[ex, ey, ez])),
            }),
            _ => panic!("unexpected line from fk_poses.py: {line}"),
        }
    }
    assert_eq!(poses.len(), inputs.len(), "fk_poses.py answered {} of {} inputs", poses.len(), inputs.len());
    (bases, poses)
}

fn rotation(m: &Matrix4<f64>) -> Matrix3<f64> {
    m.fixed_view::<3, 3>(0, 0).into_owned()
}

fn translation(m: &Matrix4<f64>) -> Vector3<f64> {
    m.fixed_view::<3, 1>(0, 3).into_owned()
}

#[test]
fn bridge_fk_matches_mujoco_and_the_bases_are_the_simulators() {
    let robot = support::sim_robot();
    let mut rng = Rng(0x5EED_F00D);
    let mut inputs = Vec::new();
    for arm in &robot.arms {
        assert_eq!(arm.tool_offset, [0.0; 3], "arm `{}`: the tool frame is ee_gripper_link (tool_offset 0)", arm.name);
        // ALOHA's start pose first, then random vectors over the full joint ranges.
        inputs.push((arm.name.clone(), Joints::from(flowactor_bridge::kinematics::START_ARM_POSE)));
        for _ in 0..SAMPLES {
            let q = Joints::from_fn(|i, _| {
                let j = &arm.joints[i];
                j.lower + (j.upper - j.lower) * rng.next_f64()
            });
            inputs.push((arm.name.clone(), q));
        }
    }
    let (bases, poses) = mujoco_poses(&inputs);

    // Arm bases: the configuration's base_to_world is the simulator's body pose. The right arm's
    // XML rotation is `euler="0 0 3.1416"`, 7.3e-6 rad past pi; the file says pi exactly.
    for arm in &robot.arms {
        let (_, sim) = bases.iter().find(|(n, _)| *n == arm.name).unwrap_or_else(|| panic!("no base `{}`", arm.name));
        let cfg = arm.base_to_world.matrix();
        let dp = (translation(&cfg) - translation(sim)).norm();
        let dr = rotation_angle(&rotation(&cfg), &rotation(sim));
        println!("base `{}`: {:.2e} m, {:.2e} rad from the simulator's body", arm.name, dp, dr);
        assert!(dp < 1e-9 && dr < 1e-5, "arm `{}`: base_to_world is {dp:.2e} m, {dr:.2e} rad off the sim", arm.name);
    }

    // FK: the tool frame, and gripper_link through the explicit offset.
    let mut worst = [(0.0f64, 0.0f64); 2]; // (position, rotation) for tool frame, gripper_link
    for arm in &robot.arms {
        let tool = ArmKinematics::new(arm, &robot.safety).unwrap();
        let mut at_gripper_link = arm.clone();
        at_gripper_link.tool_offset = [-GRIPPER_LINK_TO_TOOL, 0.0, 0.0];
        let wrist = ArmKinematics::new(&at_gripper_link, &robot.safety).unwrap();
        for ((_, q), sim) in inputs.iter().zip(&poses).filter(|((n, _), _)| *n == arm.name) {
            assert_eq!(sim.arm, arm.name);
            let fk = tool.forward(q);
            let e_tool =
                ((translation(&fk) - sim.ee).norm(), rotation_angle(&rotation(&fk), &rotation(&sim.gripper_link)));
            let fw = wrist.forward(q);
            let e_wrist = (
                (translation(&fw) - translation(&sim.gripper_link)).norm(),
                rotation_angle(&rotation(&fw), &rotation(&sim.gripper_link)),
            );
            for (k, (name, (dp, dr))) in
                [("ee_gripper_link", e_tool), ("gripper_link", e_wrist)].into_iter().enumerate()
            {
                assert!(
                    dp <= POSITION_TOLERANCE && dr <= ROTATION_TOLERANCE,
                    "arm `{}` q = {:?}: bridge FK {name} is {dp:.2e} m and {dr:.2e} rad off MuJoCo's",
                    arm.name,
                    q.as_slice(),
                );
                worst[k] = (worst[k].0.max(dp), worst[k].1.max(dr));
            }
        }
    }
    println!(
        "{} joint vectors per arm (+ the start pose), {JOINT_COUNT} joints: worst ee_gripper_link error {:.2e} m, \
         {:.2e} rad; worst gripper_link error {:.2e} m, {:.2e} rad",
        SAMPLES, worst[0].0, worst[0].1, worst[1].0, worst[1].1
    );

    // The offset matters: treating the sim's gripper_link as the tool frame is off by 107.2 mm.
    let q = Joints::from(flowactor_bridge::kinematics::START_ARM_POSE);
    let fk = ArmKinematics::new(&robot.arms[0], &robot.safety).unwrap().forward(&q);
    let off = (translation(&fk) - translation(&poses[0].gripper_link)).norm();
    assert!((off - GRIPPER_LINK_TO_TOOL).abs() < 1e-6, "tool frame to gripper_link: {off} m");
}
