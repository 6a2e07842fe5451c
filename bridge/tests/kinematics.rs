//! vx300s FK and IK through the public API, on the arms of configs/aloha-sim.toml.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

mod support;

use std::time::Instant;

use flowactor_bridge::kinematics::{
    ArmKinematics, IkError, IkOptions, JOINT_COUNT, Joints, START_ARM_POSE, rotation_angle,
};
use nalgebra::{Matrix4, Vector3};
use proptest::prelude::*;

/// IK accuracy asked of every solution in these tests: 1 mm and 0.01 rad.
fn strict_options() -> IkOptions {
    IkOptions {
        max_iterations: 60,
        position_tolerance: 1e-5,
        rotation_tolerance: 1e-4,
        max_position_error: 1e-3,
        max_rotation_error: 1e-2,
    }
}

fn arm(index: usize) -> ArmKinematics {
    let robot = support::sim_robot();
    ArmKinematics::with_options(&robot.arms[index], robot.safety.joint_limit_margin, strict_options()).unwrap()
}

fn translation(t: &Matrix4<f64>) -> Vector3<f64> {
    t.fixed_view::<3, 1>(0, 3).into_owned()
}

fn pose_errors(a: &Matrix4<f64>, b: &Matrix4<f64>) -> (f64, f64) {
    let ra = a.fixed_view::<3, 3>(0, 0).into_owned();
    let rb = b.fixed_view::<3, 3>(0, 0).into_owned();
    ((translation(a) - translation(b)).norm(), rotation_angle(&ra, &rb))
}

fn joints_within(lower: &Joints, upper: &Joints) -> impl Strategy<Value = Joints> {
    let ranges: Vec<_> = (0..JOINT_COUNT).map(|i| lower[i]..=upper[i]).collect();
    ranges.prop_map(Joints::from_iterator)
}

#[test]
fn fk_at_zero_is_base_times_home_times_tool_offset() {
    let mut robot = support::sim_robot();
    // The right arm: its base is turned by pi about z, so a wrong composition order shows.
    let mut cfg = robot.arms.remove(1);
    cfg.tool_offset = [0.01, -0.02, 0.03];
    let kin = ArmKinematics::new(&cfg, &robot.safety).unwrap();
    let mut m = Matrix4::<f64>::identity();
    m[(0, 3)] = 0.536494;
    m[(2, 3)] = 0.42705;
    let mut offset = Matrix4::<f64>::identity();
    offset[(0, 3)] = 0.01;
    offset[(1, 3)] = -0.02;
    offset[(2, 3)] = 0.03;
    let expected = cfg.base_to_world.matrix() * m * offset;
    let got = kin.forward(&Joints::zeros());
    assert!((got - expected).abs().max() < 1e-12, "got {got}, expected {expected}");
    // Spelled out: base at x = 0.469 facing -x, tool 0.536494 + 0.01 along -x, y flipped.
    let p = translation(&got);
    assert!((p - Vector3::new(0.469 - 0.546494, 0.5 + 0.02, 0.42705 + 0.03)).norm() < 1e-12, "{p}");
}

#[test]
fn fk_at_the_start_pose_is_in_front_of_the_arm_above_the_table() {
    let robot = support::sim_robot();
    let kin = ArmKinematics::new(&robot.arms[0], &robot.safety).unwrap();
    let base = robot.arms[0].base_to_world.translation;
    let p = kin.tool_position(&Joints::from(START_ARM_POSE));
    let local = p - Vector3::from(base);
    // The left base has the identity rotation: local = base frame. Reach of the vx300s is
    // about 0.75 m; the start pose holds the gripper forward and low, over the table.
    assert!(local.x > 0.2 && local.x < 0.6, "x {:.4}", local.x);
    assert!(local.y.abs() < 1e-9, "the waist is at 0, so y must be 0: {:.4}", local.y);
    assert!(local.z > 0.1 && local.z < 0.45, "z {:.4}", local.z);
    // The right arm mirrors it across x = 0.
    let right = ArmKinematics::new(&robot.arms[1], &robot.safety).unwrap();
    let q = right.tool_position(&Joints::from(START_ARM_POSE));
    assert!((q - Vector3::new(-p.x, p.y, p.z)).norm() < 1e-12, "{p} vs {q}");
    println!("start pose tool position (left arm, world): {p:?}");
}

#[test]
fn unreachable_target_two_metres_away_is_reported_with_the_arm_name() {
    let kin = arm(0);
    let mut target = kin.forward(&Joints::from(START_ARM_POSE));
    target[(0, 3)] += 2.0;
    let err = kin.inverse(&target, &Joints::from(START_ARM_POSE)).unwrap_err();
    match &err {
        IkError::Unreachable { arm, position_error, .. } => {
            assert_eq!(&**arm, "left");
            assert!(*position_error > 1.0, "{err}");
        }
        other => panic!("expected Unreachable, got {other:?}"),
    }
    let msg = err.to_string();
    assert!(msg.contains("`left`") && msg.contains("unreachable"), "{msg}");
}

#[test]
fn non_finite_and_non_rotation_targets_are_errors() {
    let kin = arm(1);
    let mut t = kin.forward(&Joints::zeros());
    t[(1, 3)] = f64::NAN;
    assert!(matches!(kin.inverse(&t, &Joints::zeros()), Err(IkError::NonFiniteTarget { .. })));
    let mut t = kin.forward(&Joints::zeros());
    t[(0, 0)] = 2.0;
    assert!(matches!(kin.inverse(&t, &Joints::zeros()), Err(IkError::InvalidRotation { .. })));
}

#[test]
fn wrapping_moves_by_whole_turns_then_clamps() {
    let kin = arm(0);
    let q = Joints::from([3.5, 0.0, 0.0, -3.5, 0.0, 100.0]);
    let w = kin.wrap_into_limits(&q);
    let two_pi = 2.0 * std::f64::consts::PI;
    assert!((w[0] - (3.5 - two_pi)).abs() < 1e-12);
    assert!((w[3] - (-3.5 + two_pi)).abs() < 1e-12);
    // 100 rad lands within the range after wrapping; the pose is unchanged.
    assert!((kin.forward(&q) - kin.forward(&w)).abs().max() < 1e-9);
    // Shoulder 5 rad is -1.283 rad, inside [-1.830, 1.237]; 2 rad has no turn inside: clamped.
    let w = kin.wrap_into_limits(&Joints::from([0.0, 5.0, 0.0, 0.0, 0.0, 0.0]));
    assert!((w[1] - (5.0 - two_pi)).abs() < 1e-12, "{}", w[1]);
    let w = kin.wrap_into_limits(&Joints::from([0.0, 2.0, 0.0, 0.0, 0.0, 0.0]));
    assert_eq!(w[1], kin.upper_limits()[1]);
    assert!(kin.wrap_into_limits(&Joints::from_element(f64::NAN))[0].is_nan());
}

/// Success rate, iterations and time per call over many random reachable targets, printed
/// (`cargo test -p flowactor-bridge --test kinematics -- --nocapture ik_statistics`).
#[test]
fn ik_statistics_warm_and_cold() {
    use proptest::strategy::ValueTree;
    use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
    let kin = arm(0);
    let mut runner = TestRunner::new_with_rng(Config::default(), TestRng::from_seed(RngAlgorithm::ChaCha, &[7; 32]));
    let strategy = joints_within(kin.lower_limits(), kin.upper_limits());
    let n = 2000;
    for (label, perturbation) in [("warm (seed = q + 0.1 rad)", Some(0.1)), ("cold (seed = zeros)", None)] {
        let (mut ok, mut iterations, mut worst_iterations) = (0, 0u64, 0u32);
        let mut elapsed = 0.0;
        for i in 0..n {
            let q = strategy.new_tree(&mut runner).unwrap().current();
            let target = kin.forward(&q);
            let seed = match perturbation {
                // A deterministic +-0.1 rad pattern per joint.
                Some(d) => q + Joints::from_fn(|j, _| if (i + j) % 2 == 0 { d } else { -d }),
                None => Joints::zeros(),
            };
            let start = Instant::now();
            let r = kin.inverse(&target, &seed);
            elapsed += start.elapsed().as_secs_f64();
            if let Ok(s) = r {
                ok += 1;
                iterations += u64::from(s.iterations);
                worst_iterations = worst_iterations.max(s.iterations);
                let (dp, dr) = pose_errors(&kin.forward(&s.joints), &target);
                assert!(dp <= 1e-3 && dr <= 1e-2);
            }
        }
        let rate = f64::from(ok) / f64::from(n as u32);
        println!(
            "IK {label}: {ok}/{n} solved ({:.1}%), mean {:.1} iterations (worst {worst_iterations}), {:.1} us per call",
            100.0 * rate,
            iterations as f64 / f64::from(ok.max(1)),
            1e6 * elapsed / f64::from(n as u32),
        );
        let floor = if perturbation.is_some() { 0.99 } else { 0.9 };
        assert!(rate >= floor, "{label}: success rate {rate} below {floor}");
    }
}

/// Near the wrist singularity (wrist_angle 0.02 rad, forearm_roll and wrist_rotate nearly on one
/// axis) a 1 degree turn of the tool about the axis the wrist can barely make: the exact IK swings
/// forearm_roll and wrist_rotate, the continuous one moves no joint by more than 0.05 rad and
/// stays within the accepted errors; repeated from where it ended, it closes on the target.
#[test]
fn continuous_ik_does_not_swing_the_wrist_at_the_singularity() {
    let robot = support::sim_robot();
    let kin = ArmKinematics::new(&robot.arms[1], &robot.safety).unwrap();
    let q = Joints::from([0.1, -0.4, 0.6, 0.0, 0.02, 0.0]);
    let pose = kin.forward(&q);
    // The tool's z axis is the one a rotation of forearm_roll against wrist_rotate cannot make
    // at wrist_angle 0 (both turn the tool about x, its pointing axis).
    let r = pose.fixed_view::<3, 3>(0, 0).into_owned();
    let turn =
        nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(r * Vector3::z()), 1f64.to_radians());
    let mut target = pose;
    target.fixed_view_mut::<3, 3>(0, 0).copy_from(&(turn.matrix() * r));
    let exact = kin.inverse(&target, &q).unwrap();
    let near = kin.inverse_near(&target, &q, 1e-4).unwrap();
    let (swing_exact, swing_near) = ((exact.joints - q).amax(), (near.joints - q).amax());
    assert!(swing_exact > 0.3, "the exact IK did not swing the wrist ({swing_exact} rad): not a singular case");
    assert!(swing_near < 0.05, "the continuous IK swung a joint by {swing_near} rad");
    assert!(near.rotation_error <= robot.safety.max_ik_rotation_error && near.position_error < 1e-3);
    let mut joints = near.joints;
    for _ in 0..200 {
        joints = kin.inverse_near(&target, &joints, 1e-4).unwrap().joints;
    }
    let (dp, dr) = pose_errors(&kin.forward(&joints), &target);
    assert!(
        dr < near.rotation_error / 2.0 && dp < 1e-3,
        "repeated calls left {dp} m, {dr} rad (first {})",
        near.rotation_error
    );
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, failure_persistence: None, ..ProptestConfig::default() })]

    /// Away from the singularity the continuous IK is nearly the exact one: from a seed within
    /// 0.02 rad of q, one call reaches FK(q) within 0.2 mm and 3 mrad (what is left is the pull
    /// toward the seed, which the next call, starting there, takes up again; with the elbow
    /// folded, q = [0, 0.68, 1.50, 2.65, -0.41, 0], one call left 0.105 mm).
    #[test]
    fn continuous_ik_of_fk_reaches_the_pose_away_from_the_singularity(
        side in 0usize..2,
        q in joints_within(arm(0).lower_limits(), arm(0).upper_limits()),
        noise in proptest::array::uniform6(-0.02f64..0.02),
    ) {
        prop_assume!(q[4].abs() > 0.3 && q[4].abs() < 1.5 && q[2] > -1.2);
        let kin = arm(side);
        let target = kin.forward(&q);
        let seed = kin.wrap_into_limits(&(q + Joints::from(noise)));
        let s = kin.inverse_near(&target, &seed, 1e-4).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let (dp, dr) = pose_errors(&kin.forward(&s.joints), &target);
        prop_assert!(dp <= 2e-4 && dr <= 3e-3, "position error {dp}, rotation error {dr} at {q:?}");
    }

    /// IK(FK(q)) from a seed near q reaches FK(q) within 1 mm and 0.01 rad, inside the limits.
    #[test]
    fn ik_of_fk_reaches_the_pose(
        side in 0usize..2,
        q in joints_within(arm(0).lower_limits(), arm(0).upper_limits()),
        noise in proptest::array::uniform6(-0.1f64..0.1),
    ) {
        let kin = arm(side);
        let target = kin.forward(&q);
        let seed = q + Joints::from(noise);
        let s = kin.inverse(&target, &seed).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let (dp, dr) = pose_errors(&kin.forward(&s.joints), &target);
        prop_assert!(dp <= 1e-3, "position error {dp}");
        prop_assert!(dr <= 1e-2, "rotation error {dr}");
        prop_assert!((s.position_error - dp).abs() < 1e-9 && (s.rotation_error - dr).abs() < 1e-9);
        for i in 0..JOINT_COUNT {
            prop_assert!(s.joints[i] >= kin.lower_limits()[i] && s.joints[i] <= kin.upper_limits()[i]);
        }
    }

    /// Any target at least 2 m from the shoulder is reported as unreachable, never solved.
    #[test]
    fn far_targets_are_unreachable(
        q in joints_within(arm(0).lower_limits(), arm(0).upper_limits()),
        dir in proptest::array::uniform3(-1.0f64..1.0),
    ) {
        let kin = arm(0);
        let d = Vector3::from(dir);
        prop_assume!(d.norm() > 0.1);
        let mut target = kin.forward(&q);
        let p = translation(&target) + d.normalize() * 2.0;
        target.fixed_view_mut::<3, 1>(0, 3).copy_from(&p);
        let is_unreachable = matches!(kin.inverse(&target, &q), Err(IkError::Unreachable { .. }));
        prop_assert!(is_unreachable);
    }
}
