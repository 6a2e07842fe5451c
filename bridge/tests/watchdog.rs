#![allow(clippy::unwrap_used)]
//! Watchdogs on a controllable clock: every hold starts within 100 ms of its input going stale
//! (one 20 ms tick in fact), commands during a hold never go beyond the measured position, and
//! control resumes only once the inputs are fresh again and a chunk newer than the hold arrives.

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
    assert!(s.holding && s.reasons.contains(HoldReason::OperatorDisabled));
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
