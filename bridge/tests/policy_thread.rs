#![allow(clippy::unwrap_used)]
//! The policy on its own thread never slows the control thread: a test-double policy that takes
//! 150 ms per step (or panics) runs beside a 50 Hz control loop on real time, and every control
//! tick still takes well under a millisecond; chunks flow through the lock-free mailbox and the
//! watchdog holds the arms when the policy dies.

mod support;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use flowactor_bridge::clock::{Clock, MS, MonotonicClock};
use flowactor_bridge::control::{
    ChunkSource, ControlInputs, ControlSettings, Controller, Enable, ExecutionChoices, HandAction, HoldReason,
    PolicyError, PolicyWorker, TimedChunk, WorkerSettings,
};
use flowactor_bridge::handoff::{Latest, Mailbox};
use flowactor_bridge::kinematics::{Joints, START_ARM_POSE};
use flowactor_bridge::observation::{
    ArmSample, DepthPixels, ObservationAssembler, ObservationSettings, ReceivedFrame, RobotObservation,
};

/// Holds the current poses for 30 steps, after `delay`; panics on step `panic_at` if set.
struct SlowPolicy {
    delay: Duration,
    steps: u32,
    panic_at: Option<u32>,
}

impl ChunkSource for SlowPolicy {
    fn step(&mut self, obs: &RobotObservation<'_>) -> Result<TimedChunk, PolicyError> {
        self.steps += 1;
        if Some(self.steps) == self.panic_at {
            panic!("test double: policy crashed");
        }
        std::thread::sleep(self.delay);
        let mut actions = heapless::Vec::new();
        let mut step =
            [HandAction { position: [0.0; 3], rotation_xyzw: [0.0, 0.0, 0.0, 1.0], gripper_openness: 0.5 }; 2];
        for (i, h) in obs.hands.iter().enumerate() {
            step[i] = HandAction::from_hand_pose(h);
        }
        for _ in 0..30 {
            actions.push(step).map_err(|_| PolicyError::new("horizon"))?;
        }
        Ok(TimedChunk { observation_time: obs.time, step: 20 * MS, hands: 2, actions })
    }
}

struct Outcome {
    max_tick: Duration,
    accepted: u64,
    last_reasons: Vec<HoldReason>,
    ran: bool,
}

fn run(policy: SlowPolicy, seconds: f64) -> Outcome {
    let robot = support::sim_robot();
    let clock = Arc::new(MonotonicClock::new());
    // The "driver": arm states and camera arrival times the transports would fill in.
    let arm_slots: Arc<[Latest<ArmSample>; 2]> = Arc::new([Latest::new(), Latest::new()]);
    let camera_slot: Arc<Latest<u64>> = Arc::new(Latest::new());
    let stop = Arc::new(AtomicBool::new(false));
    let driver = {
        let (arms, cam, stop, clock) = (arm_slots.clone(), camera_slot.clone(), stop.clone(), clock.clone());
        std::thread::spawn(move || {
            while !stop.load(Ordering::Acquire) {
                let now = clock.now();
                for a in arms.iter() {
                    let joints = Joints::from(START_ARM_POSE);
                    a.write(ArmSample { joints, gripper_joint: 0.0, gripper_openness: 0.3, stamp: now, received: now });
                }
                cam.write(now);
                std::thread::sleep(Duration::from_millis(10));
            }
        })
    };
    let assembler = ObservationAssembler::new(&robot, ObservationSettings::from_robot(&robot, 50 * MS, 2)).unwrap();
    let feed = {
        let (arms, cam) = (arm_slots.clone(), camera_slot.clone());
        let mut seen = [0u64; 3];
        Box::new(move |a: &mut ObservationAssembler| {
            for (i, slot) in arms.iter().enumerate() {
                if let Some((s, v)) = slot.read_if_newer(seen[i], |v| *v) {
                    seen[i] = s;
                    a.push_arm(i, v).unwrap();
                }
            }
            if let Some((s, t)) = cam.read_if_newer(seen[2], |v| *v) {
                seen[2] = s;
                let f = ReceivedFrame {
                    camera: 0,
                    sequence: s,
                    stamp: t,
                    received: t,
                    width: 1,
                    height: 1,
                    rgb: vec![0; 3],
                    depth: DepthPixels::F32Metres(vec![0.0; 1]),
                    // A 1x1 frame is not the robot file's size: it carries a camera info.
                    intrinsics: Some([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
                };
                a.push_frame(f).unwrap();
            }
        })
    };
    let mailbox = Arc::new(Mailbox::<TimedChunk>::new());
    let settings = WorkerSettings { min_period: Duration::from_millis(100), poll: Duration::from_millis(2) };
    let mut worker =
        PolicyWorker::spawn(Box::new(policy), assembler, feed, clock.clone(), mailbox.clone(), settings).unwrap();

    let mut ctl =
        Controller::new(&robot, ControlSettings::from_robot(&robot, ExecutionChoices::basic(100 * MS))).unwrap();
    let (mut arms, mut cams) = ([None; 2], [None]);
    let mut seen = [0u64; 3];
    let mut max_tick = Duration::ZERO;
    let mut ran = false;
    let start = Instant::now();
    let mut next = start;
    while start.elapsed().as_secs_f64() < seconds {
        let t0 = Instant::now();
        let now = clock.now();
        if let Some(c) = mailbox.take() {
            let _ = ctl.offer_chunk(c, now);
        }
        for (i, slot) in arm_slots.iter().enumerate() {
            if let Some((s, v)) = slot.try_read(seen[i], |v| *v) {
                seen[i] = s;
                arms[i] = Some(v);
            }
        }
        if let Some((s, v)) = camera_slot.try_read(seen[2], |v| *v) {
            seen[2] = s;
            cams[0] = Some(v);
        }
        let inputs = ControlInputs {
            arms: &arms,
            cameras_received: &cams,
            enable: Enable::at(now),
            publish_busy_since: None,
            second_publishers: Default::default(),
            policy_crashed: false,
            cameras_unpaired: 0,
        };
        let (_, status) = ctl.tick(now, &inputs);
        ran |= !status.holding;
        max_tick = max_tick.max(t0.elapsed());
        next += Duration::from_millis(20);
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
    }
    stop.store(true, Ordering::Release);
    worker.stop();
    driver.join().unwrap();
    let s = *ctl.status();
    Outcome { max_tick, accepted: s.chunks_accepted, last_reasons: s.reasons.iter().collect(), ran }
}

#[test]
fn a_slow_policy_never_delays_a_control_tick() {
    let o = run(SlowPolicy { delay: Duration::from_millis(150), steps: 0, panic_at: None }, 1.5);
    assert!(o.accepted >= 4, "chunks flowed: {}", o.accepted);
    assert!(o.ran, "the arms ran on the policy's chunks");
    // A tick is IK for two arms plus the safety layer: far below the 20 ms period even on a
    // loaded 2-core machine; a tick waiting on the 150 ms step would show here.
    assert!(o.max_tick < Duration::from_millis(15), "slowest tick {:?}", o.max_tick);
    eprintln!("slowest control tick beside a 150 ms policy: {:?}", o.max_tick);
}

#[test]
fn a_crashed_policy_holds_the_arms() {
    let o = run(SlowPolicy { delay: Duration::from_millis(10), steps: 0, panic_at: Some(3) }, 1.5);
    assert!(o.ran, "ran before the crash");
    assert!(
        o.last_reasons.contains(&HoldReason::ChunkTimedOut) || o.last_reasons.contains(&HoldReason::NoChunk),
        "{:?}",
        o.last_reasons
    );
}
