#![allow(clippy::unwrap_used)]
//! Fault family "holds", on a manual clock: a hold's goal is frozen when it starts and no input
//! moves it; a hold keeps the gripper's last command (a grasp survives a camera gap); a joint
//! trailing its command stops the arm at the measured joints at once and stays latched until the
//! operator enables again; a second publisher and a crashed policy thread hold the arms the same
//! way.

mod support;

use flowactor_bridge::clock::MS;
use flowactor_bridge::control::{HoldReason, SecondPublishers};
use support::control::Rig;

fn running_rig() -> Rig {
    let mut rig = Rig::new();
    rig.run(300 * MS, true);
    let (status, cmds) = rig.tick();
    assert!(!status.holding, "a healthy rig runs: {:?}", status.reasons.iter().collect::<Vec<_>>());
    assert_eq!(cmds.len(), 2);
    rig
}

fn reasons(s: &flowactor_bridge::control::Status) -> Vec<HoldReason> {
    s.reasons.iter().collect()
}

#[test]
fn a_second_publisher_on_joint_states_moves_no_joint_while_the_operator_has_the_arms_disabled() {
    let mut rig = running_rig();
    rig.operator_enabled = false;
    let (s, held) = rig.tick();
    assert!(s.holding && s.reasons.contains(HoldReason::EnableReleased));
    let goal: Vec<_> = held.iter().map(|c| c.command).collect();
    // Another publisher's joint states, believed (as a topic without pinning would): every joint
    // 0.3 rad away from the arm, moving further each tick, for two seconds.
    for k in 0..100 {
        for m in &mut rig.measured {
            for j in 0..6 {
                m.joints[j] = goal[0].joints[j] + 0.3 + 0.001 * f64::from(k);
            }
            m.gripper_joint = 1.0;
        }
        let (s, cmds) = rig.tick();
        assert!(s.holding);
        for c in &cmds {
            let g = goal[c.arm];
            let moved = (c.command.joints - g.joints).amax().max((c.command.gripper - g.gripper).abs());
            assert!(moved <= 1e-6, "tick {k}: arm {} moved {moved} rad", c.arm);
        }
    }
}

#[test]
fn a_hold_during_a_grasp_keeps_the_gripper_command() {
    let mut rig = running_rig();
    // The gripper was commanded toward closed; the object stops it open at its width.
    let before = rig.tick().1;
    let object_width = before[0].command.gripper + 0.4;
    rig.measured[0].gripper_joint = object_width;
    rig.measured[1].gripper_joint = object_width;
    // A camera gap: the arms hold.
    rig.camera_live = false;
    let mut held = 0;
    // aloha-sim.toml's camera limit is 500 ms: 25 ticks running, then the hold.
    for k in 0..60 {
        // The policy goes on planning (it has older frames): only the camera holds the arms.
        if k % 5 == 0 {
            let c = rig.chunk(rig.now - 5 * MS, 30, 0.0);
            let _ = rig.ctl.offer_chunk(c, rig.now);
        }
        let sent: Vec<_> = rig.history.last().unwrap().2.iter().map(|c| c.command.gripper).collect();
        let (s, cmds) = rig.tick();
        // The rig's servos follow every command; the object keeps the fingers at its width.
        rig.measured[0].gripper_joint = object_width;
        rig.measured[1].gripper_joint = object_width;
        if s.holding {
            assert!(s.reasons.contains(HoldReason::CameraStale), "{:?}", reasons(&s));
            held += 1;
            for c in &cmds {
                assert_eq!(c.command.gripper, sent[c.arm], "the grasp is kept through the hold");
            }
        }
    }
    assert!(held >= 20, "held {held} ticks");
}

#[test]
fn a_trailing_joint_stops_at_the_measured_joints_at_once_and_stays_held_until_a_new_enable() {
    let mut rig = running_rig();
    let limit = rig.robot.safety.max_tracking_error;
    rig.measured[0].joints[1] += limit + 0.1;
    let pushed = rig.measured[0].joints;
    let (s, cmds) = rig.tick();
    assert!(s.holding && s.reasons.contains(HoldReason::TrackingError), "{:?}", reasons(&s));
    let left = cmds.iter().find(|c| c.arm == 0).unwrap();
    assert!((left.command.joints - pushed).amax() < 1e-9, "stopped where the arm is, at once");
    // The obstacle is gone and the policy goes on planning: still held, no chunk releases it.
    rig.run(500 * MS, true);
    let s = rig.tick().0;
    assert!(s.holding && s.reasons.contains(HoldReason::TrackingError), "{:?}", reasons(&s));
    assert!(s.joint_lags[0] < 1e-9, "the cause is gone: {:?}", s.joint_lags);
    let mut text = String::new();
    flowactor_bridge::control::status_text(&s, &mut text);
    assert!(text.ends_with("joint_lags=0.000,0.000"), "the status line carries the lags: {text}");
    // A new rising edge: off, then on; then a new chunk runs the arms.
    rig.operator_enabled = false;
    rig.tick();
    rig.operator_enabled = true;
    rig.run(300 * MS, true);
    let s = rig.tick().0;
    assert!(!s.holding, "{:?}", reasons(&s));
}

#[test]
fn a_second_publisher_holds_latched_until_the_operator_enables_again() {
    let mut rig = running_rig();
    rig.second_publishers = SecondPublishers { arms: 0b01, ..SecondPublishers::default() };
    let (s, _) = rig.tick();
    assert!(s.holding && s.reasons.contains(HoldReason::SecondPublisher));
    assert_eq!(s.arms_affected & 1, 1);
    let mut text = String::new();
    flowactor_bridge::control::status_text(&s, &mut text);
    assert!(text.contains("second_publisher"), "{text}");
    rig.second_publishers = SecondPublishers::default();
    rig.run(400 * MS, true);
    let s = rig.tick().0;
    assert!(s.holding && s.reasons.contains(HoldReason::SecondPublisher), "latched: {:?}", reasons(&s));
    // An enable that was never released does not clear it; a release and a new enable does.
    rig.operator_enabled = false;
    rig.tick();
    rig.operator_enabled = true;
    rig.run(300 * MS, true);
    assert!(!rig.tick().0.holding);
    // A second publisher on the enable itself holds the same way.
    rig.second_publishers = SecondPublishers { enable: true, ..SecondPublishers::default() };
    let s = rig.tick().0;
    assert!(s.holding && s.reasons.contains(HoldReason::SecondPublisher));
}

#[test]
fn a_crashed_policy_thread_holds_the_arms_with_its_reason() {
    let mut rig = running_rig();
    rig.policy_crashed = true;
    let (s, cmds) = rig.tick();
    assert!(s.holding && s.reasons.contains(HoldReason::PolicyCrashed), "{:?}", reasons(&s));
    assert_eq!(cmds.len(), 2, "the hold is still commanded");
    let mut text = String::new();
    flowactor_bridge::control::status_text(&s, &mut text);
    assert!(text.contains("policy_crashed"), "{text}");
}

#[test]
fn an_arm_never_commanded_freezes_at_its_first_measurement() {
    let mut rig = Rig::new();
    let start = rig.measured[0].joints;
    let (s, cmds) = rig.tick();
    assert!(s.holding && s.reasons.contains(HoldReason::NoChunk));
    assert!((cmds[0].command.joints - start).amax() < 1e-12);
    // The measurement drifts (or another publisher speaks): the goal does not follow.
    rig.joints_live = false;
    for k in 1..=20 {
        rig.measured[0].joints[0] = start[0] + 0.01 * f64::from(k);
        rig.measured[0].received = rig.now;
        let (_, cmds) = rig.tick();
        assert!((cmds[0].command.joints - start).amax() < 1e-12, "tick {k}");
    }
}
