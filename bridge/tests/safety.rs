//! The safety layer through its public API, on the left arm of configs/aloha-sim.toml.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

mod support;

use flowactor_bridge::kinematics::{JOINT_COUNT, Joints, START_ARM_POSE};
use flowactor_bridge::safety::{ArmState, Intervention, MAX_DT, SafetyError, SafetyLayer, Target};
use proptest::prelude::*;

const DT: f64 = 0.02;

fn layer() -> SafetyLayer {
    let robot = support::sim_robot();
    SafetyLayer::new(&robot.arms[0], &robot.safety).unwrap()
}

/// Gripper half open (openness 0.5), so the tests' half-open targets leave it where it is.
const HALF_OPEN: f64 = -0.6213 + 0.5 * (1.491 + 0.6213);

fn start() -> ArmState {
    ArmState { joints: Joints::from(START_ARM_POSE), gripper: HALF_OPEN }
}

fn target(joints: Joints, gripper_openness: f64) -> Target {
    Target { joints, gripper_openness }
}

#[test]
fn a_small_step_inside_every_limit_passes_unchanged() {
    let s = layer();
    let goal = Joints::from(START_ARM_POSE) + Joints::from_element(0.01);
    let out = s.limit(Some(&start()), &start(), &target(goal, 0.5), DT).unwrap();
    assert!(out.interventions.is_empty(), "{:?}", out.interventions.iter().collect::<Vec<_>>());
    assert_eq!(out.command.joints, goal);
    // Gripper: joint_close + 0.5 (joint_open - joint_close) with ALOHA's puppet constants.
    assert!((out.command.gripper - HALF_OPEN).abs() < 1e-12);
}

#[test]
fn nan_holds_the_previous_command_and_says_why() {
    let s = layer();
    let prev = ArmState { joints: Joints::from(START_ARM_POSE), gripper: 0.3 };
    let measured = ArmState { joints: Joints::zeros(), gripper: 0.0 };
    let mut goal = Joints::from(START_ARM_POSE);
    goal[2] = f64::NAN;
    let out = s.limit(Some(&prev), &measured, &target(goal, 0.5), DT).unwrap();
    assert_eq!(out.command, prev);
    assert!(out.interventions.contains(Intervention::NonFiniteTarget) && out.interventions.is_hold());
    let out = s.limit(Some(&prev), &measured, &target(Joints::from(START_ARM_POSE), f64::INFINITY), DT).unwrap();
    assert_eq!(out.command, prev);
    // Before the first command, a hold is the measured position.
    let out = s.limit(None, &measured, &target(goal, 0.5), DT).unwrap();
    assert_eq!(out.command, measured);
}

#[test]
fn nothing_to_hold_is_an_error_naming_the_arm() {
    let s = layer();
    let measured = ArmState { joints: Joints::from_element(f64::NAN), gripper: 0.0 };
    let err = s.limit(None, &measured, &target(Joints::zeros(), 0.5), DT).unwrap_err();
    assert!(matches!(&err, SafetyError::NoSafeReference { arm } if arm == "left"), "{err}");
}

#[test]
fn a_far_target_is_clamped_and_slowed_to_the_velocity_limit() {
    let s = layer();
    let goal = Joints::from([0.0, 10.0, 1.16, 0.0, -0.3, 0.0]);
    let out = s.limit(Some(&start()), &start(), &target(goal, 0.5), DT).unwrap();
    let iv = out.interventions;
    assert!(iv.contains(Intervention::JointLimit) && iv.clamped_joints == 0b10, "{iv:?}");
    assert!(iv.contains(Intervention::JointVelocity) && iv.velocity_limited_joints == 0b10, "{iv:?}");
    let step = out.command.joints - Joints::from(START_ARM_POSE);
    // velocity_scale 0.5 of pi rad/s for 20 ms, unless the tool-speed limit cut it further.
    let bound = s.joint_speed_limits()[1] * DT;
    assert!(step[1] > 0.0 && step[1] <= bound + 1e-12, "{}", step[1]);
    if !iv.contains(Intervention::ToolSpeed) {
        assert!((step[1] - bound).abs() < 1e-12);
    }
}

#[test]
fn the_tool_speed_limit_shortens_a_fast_step() {
    let s = layer();
    // Every joint at its velocity bound (0.5 pi rad/s) at once moves the tool faster than
    // 0.5 m/s from the start pose.
    let goal = Joints::from(START_ARM_POSE) + Joints::from_element(0.3);
    let dt = 0.05;
    let out = s.limit(Some(&start()), &start(), &target(goal, 0.5), dt).unwrap();
    let moved =
        (s.kinematics().tool_position(&out.command.joints) - s.kinematics().tool_position(&start().joints)).norm();
    assert!(moved <= 0.5 * dt + 1e-12, "tool moved {moved} m");
    assert!(out.interventions.contains(Intervention::ToolSpeed), "{:?}", out.interventions);
}

#[test]
fn leaving_the_workspace_holds_and_coming_back_is_allowed() {
    let s = layer();
    let kin = s.kinematics();
    // Waist near pi points the left arm backwards, past workspace_min.x = -0.6.
    let mut outside = Joints::from(START_ARM_POSE);
    outside[0] = 3.0;
    assert!(kin.tool_position(&outside).x < -0.6);
    let mut near_edge = Joints::from(START_ARM_POSE);
    near_edge[0] = 2.0;
    let mut step_out = near_edge;
    step_out[0] = 2.0 + 0.03;
    // Find an inside pose whose next waist step crosses the boundary.
    let mut q = near_edge;
    while kin.tool_position(&step_out).x >= -0.6 {
        q[0] += 0.01;
        step_out[0] = q[0] + 0.03;
    }
    let prev = ArmState { joints: q, gripper: 0.0 };
    let out = s.limit(Some(&prev), &prev, &target(step_out, 0.5), DT).unwrap();
    assert!(out.interventions.contains(Intervention::Workspace) && out.interventions.is_hold());
    assert_eq!(out.command, prev);
    // From outside, a step back toward the box goes through.
    let prev = ArmState { joints: outside, gripper: 0.0 };
    let mut back = outside;
    back[0] -= 0.02;
    let out = s.limit(Some(&prev), &prev, &target(back, 0.5), DT).unwrap();
    assert!(out.interventions.contains(Intervention::WorkspaceRecovery), "{:?}", out.interventions);
    assert_eq!(out.command.joints, back);
}

#[test]
fn gripper_openness_maps_to_the_motor_angle_and_is_clamped() {
    let s = layer();
    let q = Joints::from(START_ARM_POSE);
    for (o, joint, clamped) in [(0.0, -0.6213, false), (1.0, 1.491, false), (-3.0, -0.6213, true), (7.0, 1.491, true)] {
        assert!((s.gripper_joint(o) - joint).abs() < 1e-12, "openness {o}");
        // From a gripper already there, the command is the mapped angle itself.
        let at = ArmState { joints: q, gripper: joint };
        let out = s.limit(Some(&at), &at, &target(q, o), DT).unwrap();
        assert!((out.command.gripper - joint).abs() < 1e-12, "openness {o}");
        assert_eq!(out.interventions.contains(Intervention::GripperClamped), clamped);
        assert!(!out.interventions.contains(Intervention::GripperSpeed));
    }
}

#[test]
fn the_gripper_moves_at_most_its_speed_limit_and_says_so() {
    let robot = support::sim_robot();
    let s = layer();
    let q = Joints::from(START_ARM_POSE);
    let stroke = 1.491 + 0.6213;
    let per_tick = robot.safety.max_gripper_speed * stroke * DT;
    // Open to closed in one target: the command walks there, one limited step per tick.
    let mut state = ArmState { joints: q, gripper: 1.491 };
    let mut ticks = 0;
    while (state.gripper - -0.6213).abs() > 1e-12 {
        let remaining = (state.gripper - -0.6213).abs();
        let out = s.limit(Some(&state), &state, &target(q, 0.0), DT).unwrap();
        let step = (out.command.gripper - state.gripper).abs();
        assert!(step <= per_tick + 1e-12, "step {step}");
        assert_eq!(out.interventions.contains(Intervention::GripperSpeed), remaining > per_tick, "tick {ticks}");
        state = out.command;
        ticks += 1;
        assert!(ticks < 100);
    }
    // Five strokes a second at 50 Hz: ten ticks from open to closed.
    assert_eq!(ticks, 10, "{per_tick} rad per tick");
    // The speed is a safety setting: a zero or non-finite one is refused by name.
    let mut cfg = robot.safety.clone();
    cfg.max_gripper_speed = 0.0;
    assert!(SafetyLayer::new(&robot.arms[0], &cfg).unwrap_err().to_string().contains("max_gripper_speed"));
}

#[test]
fn bad_and_long_dt() {
    let s = layer();
    let goal = Joints::from(START_ARM_POSE) + Joints::from_element(1.0);
    for dt in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let out = s.limit(Some(&start()), &start(), &target(goal, 0.5), dt).unwrap();
        assert!(out.interventions.contains(Intervention::BadDt), "dt {dt}");
        assert_eq!(out.command, start());
    }
    let out = s.limit(Some(&start()), &start(), &target(goal, 0.5), 5.0).unwrap();
    assert!(out.interventions.contains(Intervention::DtCapped));
    let step = out.command.joints - start().joints;
    assert!(step.amax() <= s.joint_speed_limits().max() * MAX_DT + 1e-12);
}

/// A joint value of any kind a broken policy or IK could produce.
fn wild() -> impl Strategy<Value = f64> {
    prop_oneof![
        6 => -4.0f64..4.0,
        1 => -1e9f64..1e9,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => Just(f64::MAX),
    ]
}

fn wild_dt() -> impl Strategy<Value = f64> {
    prop_oneof![8 => 0.001f64..0.2, 1 => Just(0.0), 1 => Just(f64::NAN), 1 => -1.0f64..0.0, 1 => 0.2f64..100.0]
}

fn inside_limits() -> impl Strategy<Value = Joints> {
    let s = layer();
    let (lo, hi) = (*s.kinematics().lower_limits(), *s.kinematics().upper_limits());
    (0..JOINT_COUNT).map(|i| lo[i]..=hi[i]).collect::<Vec<_>>().prop_map(Joints::from_iterator)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2048, failure_persistence: None, ..ProptestConfig::default() })]

    /// Whatever the target (NaN, infinities, huge, far away) and dt, the command is finite, inside
    /// the joint limits, within the joint velocity bound and the tool speed bound of the previous
    /// command, keeps an inside tool inside the workspace, and the gripper angle is in range.
    #[test]
    fn every_command_is_inside_the_limits(
        prev in inside_limits(),
        first in any::<bool>(),
        measured_noise in proptest::array::uniform6(-0.5f64..0.5),
        goal in proptest::array::uniform6(wild()),
        near in any::<bool>(),
        openness in wild(),
        dt in wild_dt(),
    ) {
        let s = layer();
        let kin = s.kinematics();
        let prev_state = ArmState { joints: prev, gripper: 0.1 };
        // Before the first command the reference is the measured state, here inside the limits.
        let measured = if first { prev_state } else {
            ArmState { joints: prev + Joints::from(measured_noise), gripper: 0.0 }
        };
        // Half the targets sit near the reference, so that the unclamped paths run too.
        let goal = if near { prev + Joints::from(goal).map(|x| if x.is_finite() { x.clamp(-1.0, 1.0) * 0.05 } else { x }) }
            else { Joints::from(goal) };
        let previous = if first { None } else { Some(&prev_state) };
        let out = s.limit(previous, &measured, &target(goal, openness), dt).unwrap();
        let c = out.command;
        prop_assert!(c.joints.iter().all(|x| x.is_finite()) && c.gripper.is_finite());
        let dt_eff = if dt.is_finite() && dt > 0.0 { dt.min(MAX_DT) } else { 0.0 };
        for i in 0..JOINT_COUNT {
            prop_assert!(c.joints[i] >= kin.lower_limits()[i] && c.joints[i] <= kin.upper_limits()[i], "joint {i}: {}", c.joints[i]);
            let step = (c.joints[i] - prev[i]).abs();
            prop_assert!(step <= s.joint_speed_limits()[i] * dt_eff + 1e-12, "joint {i} step {step}");
        }
        let p_prev = kin.tool_position(&prev);
        let p = kin.tool_position(&c.joints);
        prop_assert!((p - p_prev).norm() <= 0.5 * dt_eff + 1e-9);
        let robot = support::sim_robot();
        let (lo, hi) = (robot.safety.workspace_min, robot.safety.workspace_max);
        let inside = |p: &nalgebra::Vector3<f64>| (0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a]);
        if inside(&p_prev) {
            prop_assert!(inside(&p), "left the workspace: {p:?}");
        }
        let held = out.interventions.is_hold();
        if held {
            prop_assert_eq!(c, prev_state);
        } else {
            prop_assert!((-0.6213..=1.491).contains(&c.gripper));
            let reference = if first { measured.gripper } else { prev_state.gripper };
            let g_step = (c.gripper - reference).abs();
            prop_assert!(g_step <= robot.safety.max_gripper_speed * (1.491 + 0.6213) * dt_eff + 1e-12, "gripper step {g_step}");
        }
    }
}

/// The left arm with every joint's acceleration limited to `a` (radians per second squared).
fn accelerating_layer(a: [f64; JOINT_COUNT]) -> SafetyLayer {
    let mut robot = support::sim_robot();
    for (j, a) in robot.arms[0].joints.iter_mut().zip(a) {
        j.max_acceleration = Some(a);
    }
    SafetyLayer::new(&robot.arms[0], &robot.safety).unwrap()
}

#[test]
fn an_acceleration_limit_ramps_up_brakes_and_stops_on_the_goal() {
    let a = 4.0;
    let s = accelerating_layer([a; JOINT_COUNT]);
    let vmax = s.joint_speed_limits()[0];
    let from = start();
    let mut goal = from.joints;
    goal[0] += 1.0; // the waist, 1 rad away
    let (mut state, mut velocity) = (from, Joints::zeros());
    let mut peak = 0.0f64;
    let mut ticks = 0;
    while (state.joints[0] - goal[0]).abs() > 1e-6 {
        ticks += 1;
        assert!(ticks < 1000, "never arrived: {} of {}", state.joints[0], goal[0]);
        let out = s.limit_moving(Some(&state), Some(&velocity), &state, &target(goal, 0.5), DT).unwrap();
        assert!(!out.interventions.is_hold(), "{:?}", out.interventions);
        let v = (out.command.joints - state.joints) / DT;
        assert!((v[0] - velocity[0]).abs() <= a * DT + 1e-9, "tick {ticks}: velocity {} -> {}", velocity[0], v[0]);
        assert!(out.command.joints[0] <= goal[0] + 1e-9, "overshot the goal at tick {ticks}");
        peak = peak.max(v[0]);
        (state, velocity) = (out.command, v);
    }
    // The trapezoid's duration for 1 rad: ramp to vmax, cruise, brake (plus a tick or two of
    // discretisation).
    let ramp = vmax / a;
    let ideal =
        if a * ramp * ramp >= 1.0 { 2.0 * (1.0 / a).sqrt() } else { 2.0 * ramp + (1.0 - a * ramp * ramp) / vmax };
    let took = f64::from(ticks) * DT;
    assert!(took >= ideal - DT && took <= ideal * 1.25 + 2.0 * DT, "took {took} s, the trapezoid {ideal} s");
    assert!(peak <= vmax + 1e-9);
    // Without the velocity, the same layer starts from rest and holds stop at once.
    let out = s.limit_moving(Some(&from), None, &from, &target(goal, 0.5), DT).unwrap();
    assert!(out.interventions.contains(Intervention::JointVelocity));
    assert!(!out.interventions.contains(Intervention::JointAcceleration));
}

#[test]
fn a_non_positive_acceleration_limit_is_refused() {
    let mut robot = support::sim_robot();
    robot.arms[0].joints[2].max_acceleration = Some(0.0);
    let err = SafetyLayer::new(&robot.arms[0], &robot.safety).unwrap_err();
    assert!(err.to_string().contains("max_acceleration"), "{err}");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 1024, failure_persistence: None, ..ProptestConfig::default() })]

    /// With acceleration limits, every command still keeps the hard limits, and each joint's
    /// velocity changes by at most its limit unless a hard limit forced more (the joint at its
    /// range, or the tool speed or workspace shortening the whole step).
    #[test]
    fn acceleration_limits_hold_unless_a_hard_limit_wins(
        prev in inside_limits(),
        accel in proptest::array::uniform6(0.5f64..40.0),
        velocity_frac in proptest::array::uniform6(-1.0f64..1.0),
        goal in proptest::array::uniform6(wild()),
        near in any::<bool>(),
        dt in wild_dt(),
    ) {
        let s = accelerating_layer(accel);
        let kin = s.kinematics();
        let v = Joints::from_iterator((0..JOINT_COUNT).map(|i| velocity_frac[i] * s.joint_speed_limits()[i]));
        let state = ArmState { joints: prev, gripper: 0.1 };
        let goal = if near { prev + Joints::from(goal).map(|x| if x.is_finite() { x.clamp(-1.0, 1.0) * 0.05 } else { x }) }
            else { Joints::from(goal) };
        let out = s.limit_moving(Some(&state), Some(&v), &state, &target(goal, 0.5), dt).unwrap();
        let c = out.command;
        prop_assert!(c.joints.iter().all(|x| x.is_finite()));
        let dt_eff = if dt.is_finite() && dt > 0.0 { dt.min(MAX_DT) } else { 0.0 };
        let shortened = out.interventions.contains(Intervention::ToolSpeed) || out.interventions.is_hold();
        for i in 0..JOINT_COUNT {
            let (lo, hi) = (kin.lower_limits()[i], kin.upper_limits()[i]);
            prop_assert!(c.joints[i] >= lo && c.joints[i] <= hi, "joint {i}: {}", c.joints[i]);
            let step = c.joints[i] - prev[i];
            prop_assert!(step.abs() <= s.joint_speed_limits()[i] * dt_eff + 1e-12, "joint {i} step {step}");
            let at_range = c.joints[i] == lo || c.joints[i] == hi;
            if !shortened && !at_range && dt_eff > 0.0 {
                let u = step / dt_eff;
                prop_assert!((u - v[i]).abs() <= accel[i] * dt_eff + 1e-6, "joint {i}: {} -> {u}", v[i]);
            }
        }
    }
}
