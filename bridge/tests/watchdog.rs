#![allow(clippy::unwrap_used)]
//! Watchdogs on a controllable clock: every hold starts within 100 ms of its input going stale
//! (one 20 ms tick in fact), the operator's enable included (a dead-man switch that expires), and
//! a joint that trails its command holds at once, and a command publish that does not return holds
//! once it passes the stall limit; commands during a hold never go beyond the
//! measured position, and control resumes only once the inputs are fresh again and a chunk newer
//! than the hold arrives.

mod support;

use flowactor_bridge::clock::MS;
use flowactor_bridge::control::{ChunkError, HoldReason};
use support::control::{PERIOD, Rig};

fn running_rig() -> Rig {
    let mut rig = Rig::new();
    rig.run(300 * MS, true);
    let (status, cmds) = rig.tick();
    assert!(!status.holding, "a healthy rig runs: {:?}", status.reasons.iter().collect::<Vec<_>>());
    assert_eq!(cmds.len(), 2);
    rig
}

#[test]
fn starts_holding_until_a_first_chunk() {
    let mut rig = Rig::new();
    let (status, cmds) = rig.tick();
    assert!(status.holding && status.reasons.contains(HoldReason::NoChunk));
    // Holding at the measured position: commands equal the measurement.
    for c in &cmds {
        assert!((c.command.joints - rig.measured[c.arm].joints).norm() < 1e-12);
    }
    rig.run(200 * MS, true);
    assert!(rig.first_run_since(0).is_some());
}

#[test]
fn stale_joint_state_holds_within_100_ms_and_resumes_when_fresh() {
    let mut rig = running_rig();
    let stale_limit = 100 * MS; // aloha-sim.toml: stale_joint_state_ms = 100
    let last_fresh = rig.measured[0].received;
    rig.joints_live = false;
    rig.run(400 * MS, true);
    let held = rig.first_hold_since(last_fresh, HoldReason::JointStateStale).expect("held");
    assert!(held > last_fresh + stale_limit, "not before the limit");
    assert!(
        held - (last_fresh + stale_limit) <= 100 * MS,
        "held {} ms after the limit",
        (held - last_fresh - stale_limit) / MS
    );
    assert!(held - (last_fresh + stale_limit) <= PERIOD, "in fact within one tick");
    // While holding, every command lies between the previous command and the measured position.
    let measured = rig.measured;
    let holds: Vec<_> = rig.history.iter().filter(|(t, s, _)| *t >= held && s.holding).collect();
    assert!(!holds.is_empty());
    for (_, _, cmds) in &holds {
        for c in cmds {
            assert!((c.command.joints - measured[c.arm].joints).norm() < 1e-9, "hold = measured position");
        }
    }
    let back = rig.now;
    rig.joints_live = true;
    rig.run(400 * MS, true);
    let resumed = rig.first_run_since(back).expect("resumed");
    assert!(resumed - back <= 200 * MS, "resumed {} ms after fresh inputs", (resumed - back) / MS);
    // Never resumed on stale inputs.
    assert!(rig.history.iter().filter(|(t, _, _)| *t > held && *t < back).all(|(_, s, _)| s.holding));
}

#[test]
fn stale_camera_holds_within_100_ms_and_resumes() {
    let mut rig = running_rig();
    let limit = 500 * MS; // stale_camera_ms = 500
    let last = rig.camera_received.unwrap();
    rig.camera_live = false;
    rig.run(800 * MS, true);
    let held = rig.first_hold_since(last, HoldReason::CameraStale).expect("held");
    assert!(held > last + limit && held - (last + limit) <= 100 * MS);
    let s = rig.history.iter().find(|(t, _, _)| *t == held).unwrap().1;
    assert_eq!(s.cameras_affected, 1);
    let back = rig.now;
    rig.camera_live = true;
    rig.run(300 * MS, true);
    assert!(rig.first_run_since(back).unwrap() - back <= 200 * MS);
}

#[test]
fn no_fresh_chunk_holds_within_100_ms_of_the_heartbeat_timeout() {
    let mut rig = running_rig();
    let last_chunk = rig.last_offer;
    rig.run(1_000 * MS, false);
    // The chunk (30 steps of 20 ms) runs out after 600 ms; the heartbeat (500 ms) trips first.
    let held = rig.first_hold_since(last_chunk, HoldReason::ChunkTimedOut).expect("held");
    assert!(held - (last_chunk + 500 * MS) <= 100 * MS, "held {} ms after the timeout", (held - last_chunk) / MS);
    let back = rig.now;
    rig.run(300 * MS, true);
    assert!(rig.first_run_since(back).unwrap() - back <= 200 * MS);
}

#[test]
fn a_non_finite_chunk_holds_at_once_and_a_good_one_resumes() {
    let mut rig = running_rig();
    let mut bad = rig.chunk(rig.now - 5 * MS, 30, 0.0);
    bad.actions[3][1].rotation_xyzw[2] = f64::NAN;
    let err = rig.ctl.offer_chunk(bad, rig.now).unwrap_err();
    assert_eq!(err, ChunkError::NonFinite { step: 3, hand: 1 });
    let (s, cmds) = rig.tick();
    assert!(s.holding && s.reasons.contains(HoldReason::PolicyNonFinite));
    assert!(cmds.iter().all(|c| c.command.joints.iter().all(|x| x.is_finite())));
    rig.tick();
    // Observed after the hold began (one tick ago).
    let fresh = rig.chunk(rig.now - 5 * MS, 30, 0.0);
    rig.ctl.offer_chunk(fresh, rig.now).unwrap();
    let (s, _) = rig.tick();
    assert!(!s.holding, "{:?}", s.reasons.iter().collect::<Vec<_>>());
}

#[test]
fn operator_disable_holds_and_resume_needs_a_chunk_made_after_the_hold() {
    let mut rig = running_rig();
    let old = rig.chunk(rig.now - 5 * MS, 30, 0.0);
    rig.operator_enabled = false;
    let (s, _) = rig.tick();
    let held = rig.now;
    assert!(s.holding && s.reasons.contains(HoldReason::EnableReleased));
    rig.operator_enabled = true;
    // A chunk observed before the hold is refused: it was planned for a world that moved on.
    assert!(matches!(rig.ctl.offer_chunk(old, rig.now), Err(ChunkError::NotNewer { .. })));
    let (s, _) = rig.tick();
    assert!(s.holding && s.reasons.contains(HoldReason::NoChunk));
    rig.ctl.offer_chunk(rig.chunk(held + MS, 30, 0.0), rig.now).unwrap();
    let (s, _) = rig.tick();
    assert!(!s.holding);
}

#[test]
fn non_finite_joint_state_holds_and_never_publishes_nan() {
    let mut rig = running_rig();
    rig.measured[1].joints[2] = f64::NAN;
    let (s, cmds) = rig.tick();
    assert!(s.holding && s.reasons.contains(HoldReason::JointStateNonFinite));
    assert_eq!(s.arms_affected, 0b10);
    for c in &cmds {
        assert!(c.command.joints.iter().all(|x| x.is_finite()) && c.command.gripper.is_finite());
    }
}

#[test]
fn an_enable_that_is_not_refreshed_expires_within_one_tick_of_its_timeout() {
    let mut rig = running_rig();
    let timeout = flowactor_bridge::clock::ms_to_nanos(rig.robot.safety.enable_timeout_ms);
    let last = rig.enable_received;
    // The operator's publisher stops (a dead-man switch let go, or its link died); the policy
    // keeps planning.
    rig.operator_live = false;
    rig.run(2 * timeout, true);
    let held = rig.first_hold_since(last, HoldReason::EnableExpired).unwrap();
    assert!(held > last + timeout && held <= last + timeout + PERIOD, "expired at {held}, last enable {last}");
    assert!(rig.history.iter().filter(|(t, ..)| *t < held && *t > last).all(|(_, s, _)| !s.holding));
    let (s, _) = rig.tick();
    let mut text = String::new();
    flowactor_bridge::control::status_text(&s, &mut text);
    assert!(text.contains("state=hold") && text.contains("enable_expired"), "{text}");
    // Refreshed again, motion resumes with a new chunk.
    rig.operator_live = true;
    rig.run(300 * MS, true);
    assert!(rig.first_run_since(rig.now - 200 * MS).is_some());
}

#[test]
fn a_joint_that_trails_its_command_holds_the_arms_on_the_next_tick() {
    let mut rig = running_rig();
    let limit = rig.robot.safety.max_tracking_error;
    // A collision pushes the left arm's shoulder away from where it was commanded.
    rig.measured[0].joints[1] += limit + 0.1;
    let pushed = rig.measured[0].joints;
    let (s, cmds) = rig.tick();
    assert!(s.holding && s.reasons.contains(HoldReason::TrackingError), "{:?}", s.reasons.iter().collect::<Vec<_>>());
    assert_eq!(s.arms_affected & 1, 1);
    assert!(s.joint_lags[0] > limit && s.joint_lags[1] < 1e-9, "{:?}", s.joint_lags);
    // Held as every hold is: toward where the arm is measured, not back against the obstacle.
    let left = cmds.iter().find(|c| c.arm == 0).unwrap();
    assert!((left.command.joints - pushed).amax() < limit + 0.1, "{:?} vs {pushed:?}", left.command.joints);
    let mut text = String::new();
    flowactor_bridge::control::status_text(&s, &mut text);
    assert!(text.contains("tracking_error"), "{text}");
}

#[test]
fn a_command_publish_that_does_not_return_holds_within_100_ms() {
    let mut rig = running_rig();
    let limit = flowactor_bridge::clock::ms_to_nanos(rig.robot.safety.max_publish_stall_ms);
    // The link to the drivers stalls: the publish the command link began does not return.
    let stalled = rig.now;
    rig.publish_busy_since = Some(stalled);
    rig.run(200 * MS, true);
    let held = rig.first_hold_since(stalled, HoldReason::CommandLinkStalled).unwrap();
    assert!(held > stalled + limit && held <= stalled + limit + PERIOD, "held at {held}, stalled at {stalled}");
    assert!(held - stalled <= 100 * MS);
    assert!(rig.history.iter().filter(|(t, ..)| *t < held && *t >= stalled).all(|(_, s, _)| !s.holding));
    let (s, _) = rig.tick();
    let mut text = String::new();
    flowactor_bridge::control::status_text(&s, &mut text);
    assert!(text.contains("state=hold") && text.contains("command_link_stalled"), "{text}");
    // The link moves again: control resumes with a chunk made after the hold.
    rig.publish_busy_since = None;
    rig.run(300 * MS, true);
    assert!(rig.first_run_since(rig.now - 200 * MS).is_some());
}
