#![allow(clippy::unwrap_used)]
//! Whatever the policy outputs (NaN, degenerate rotations, targets metres away, gripper values
//! far outside [0, 1]) and whatever the operator does, every command the controller publishes is
//! finite, inside the joint limits minus the margin, within `velocity_scale * max_velocity * dt`
//! of the previous command, and its gripper angle is inside the gripper's range.

mod support;

use flowactor_bridge::clock::{MS, Nanos};
use flowactor_bridge::control::HandAction;
use flowactor_bridge::observation::MAX_ARMS;
use flowactor_bridge::safety::MAX_DT;
use proptest::prelude::*;
use support::control::Rig;

#[derive(Debug, Clone)]
enum Event {
    Tick,
    /// A chunk of (dx, dy, dz, quaternion, gripper) per step, NaN possibly injected.
    Chunk(Vec<([f64; 3], [f64; 4], f64)>, bool),
    ToggleOperator,
    FreezeJoints(bool),
}

fn value() -> impl Strategy<Value = f64> {
    prop_oneof![4 => -0.2f64..0.2, 1 => -5.0f64..5.0, 1 => Just(f64::NAN), 1 => Just(f64::INFINITY)]
}

fn event() -> impl Strategy<Value = Event> {
    let step = ([value(), value(), value()], [-1.0f64..1.0, -1.0f64..1.0, -1.0f64..1.0, -1.0f64..1.0], -2.0f64..3.0);
    prop_oneof![
        8 => Just(Event::Tick),
        3 => (prop::collection::vec(step, 1..20), any::<bool>()).prop_map(|(s, nan)| Event::Chunk(s, nan)),
        1 => Just(Event::ToggleOperator),
        1 => any::<bool>().prop_map(Event::FreezeJoints),
    ]
}

/// Drives a rig through `events`, asserting the limits on every command; returns the number of
/// ticks that ran (not held) and the safety interventions seen.
fn drive(events: Vec<Event>) -> (usize, u16) {
    let (mut ran, mut seen) = (0usize, 0u16);
    let mut rig = Rig::new();
    let mut previous: [Option<flowactor_bridge::safety::ArmState>; MAX_ARMS] = [None; MAX_ARMS];
    let mut last_tick = rig.now;
    for e in events {
        match e {
            Event::Tick => {}
            Event::Chunk(steps, inject_nan) => {
                let mut c = rig.chunk(rig.now - 5 * MS, steps.len(), 0.0);
                for (i, (d, q, g)) in steps.iter().enumerate() {
                    for hand in 0..MAX_ARMS {
                        let h: &mut HandAction = &mut c.actions[i][hand];
                        for (p, d) in h.position.iter_mut().zip(d) {
                            *p += d;
                        }
                        // Mostly near the start orientation, sometimes arbitrary or degenerate.
                        if q[0] > 0.5 {
                            h.rotation_xyzw = *q;
                        }
                        h.gripper_openness = *g;
                        if inject_nan && i == steps.len() / 2 {
                            h.gripper_openness = f64::NAN;
                        }
                    }
                }
                let _ = rig.ctl.offer_chunk(c, rig.now);
                continue;
            }
            Event::ToggleOperator => rig.operator_enabled = !rig.operator_enabled,
            Event::FreezeJoints(f) => rig.joints_live = !f,
        }
        let (status, cmds) = rig.tick();
        ran += usize::from(!status.holding);
        for c in &cmds {
            seen |= c.interventions.bits();
        }
        let dt = ((rig.now - last_tick) as f64 * 1e-9).min(MAX_DT);
        last_tick = rig.now;
        for c in cmds {
            let safety = rig.ctl.safety(c.arm).unwrap();
            let k = safety.kinematics();
            let q = c.command.joints;
            assert!(q.iter().all(|x| x.is_finite()) && c.command.gripper.is_finite());
            for i in 0..6 {
                assert!(
                    q[i] >= k.lower_limits()[i] - 1e-12 && q[i] <= k.upper_limits()[i] + 1e-12,
                    "arm {} joint {i} = {} outside [{}, {}]",
                    c.arm,
                    q[i],
                    k.lower_limits()[i],
                    k.upper_limits()[i]
                );
            }
            let g = &rig.robot.arms[c.arm].gripper;
            assert!(
                c.command.gripper >= g.joint_close.min(g.joint_open)
                    && c.command.gripper <= g.joint_close.max(g.joint_open)
            );
            if let Some(p) = previous[c.arm] {
                for i in 0..6 {
                    let limit = safety.joint_speed_limits()[i] * dt + 1e-9;
                    assert!(
                        (q[i] - p.joints[i]).abs() <= limit,
                        "arm {} joint {i} moved {} in {dt} s (limit {limit})",
                        c.arm,
                        (q[i] - p.joints[i]).abs()
                    );
                }
            }
            previous[c.arm] = Some(c.command);
        }
    }
    (ran, seen)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn every_published_command_is_within_limits(events in prop::collection::vec(event(), 10..80)) {
        drive(events);
    }
}

#[test]
fn a_far_target_is_slowed_to_the_limits_while_running() {
    let far = vec![([0.25, -0.2, 0.15], [0.0, 0.0, 0.0, 1.0], 2.0); 15];
    let mut events = vec![Event::Chunk(far, false)];
    events.extend(std::iter::repeat_n(Event::Tick, 12));
    let (ran, seen) = drive(events);
    assert!(ran > 0, "the controller ran on the chunk");
    let limited = flowactor_bridge::safety::Intervention::JointVelocity as u16
        | flowactor_bridge::safety::Intervention::ToolSpeed as u16
        | flowactor_bridge::safety::Intervention::Workspace as u16;
    assert!(seen & limited != 0, "a far target was limited (interventions {seen:#06x})");
}

/// With acceleration limits in the robot file, the controller's commands change velocity by at
/// most `max_acceleration * dt` per tick while it runs toward a far target, and it still gets
/// there (the same chunk without limits is the baseline).
#[test]
fn acceleration_limits_from_the_robot_file_smooth_the_commands() {
    use flowactor_bridge::safety::Intervention;
    let a = 3.0;
    let mut robot = support::sim_robot();
    for arm in &mut robot.arms {
        for j in &mut arm.joints {
            j.max_acceleration = Some(a);
        }
    }
    let mut rig = Rig::with_robot(robot);
    let mut c = rig.chunk(rig.now - 5 * MS, 40, 0.0);
    for step in c.actions.iter_mut() {
        for h in step.iter_mut() {
            h.position[2] += 0.08;
        }
    }
    rig.ctl.offer_chunk(c, rig.now).unwrap();
    let mut last: [Option<(flowactor_bridge::kinematics::Joints, Nanos)>; MAX_ARMS] = [None; MAX_ARMS];
    let mut velocity = [flowactor_bridge::kinematics::Joints::zeros(); MAX_ARMS];
    let (mut accel_limited, mut moved) = (0, 0.0f64);
    let mut ran = 0;
    for _ in 0..30 {
        let (status, cmds) = rig.tick();
        // The chunk ages out after about half a second: what matters is the motion before.
        if status.holding {
            break;
        }
        ran += 1;
        for cmd in cmds {
            let iv = cmd.interventions;
            accel_limited += usize::from(iv.contains(Intervention::JointAcceleration));
            if let Some((q, t)) = last[cmd.arm] {
                let dt = (rig.now - t) as f64 * 1e-9;
                let v = (cmd.command.joints - q) / dt;
                if !iv.contains(Intervention::ToolSpeed) {
                    for i in 0..6 {
                        assert!(
                            (v[i] - velocity[cmd.arm][i]).abs() <= a * dt + 1e-6,
                            "arm {} joint {i}: velocity {} -> {}",
                            cmd.arm,
                            velocity[cmd.arm][i],
                            v[i]
                        );
                    }
                }
                moved = moved.max((cmd.command.joints - q).amax());
                velocity[cmd.arm] = v;
            }
            last[cmd.arm] = Some((cmd.command.joints, rig.now));
        }
    }
    assert!(ran >= 10, "ran {ran} ticks");
    assert!(accel_limited > 0, "the limit never acted");
    assert!(moved > 0.0, "the arms did not move");
}
