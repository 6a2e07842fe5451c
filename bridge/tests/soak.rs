#![allow(clippy::unwrap_used)]
//! The soak: the control loop on a manual clock for many ticks (100 000 here; 10^6 for the figures
//! in docs/BENCHMARKS.md: `FLOWACTOR_SOAK_TICKS=1000000 cargo test --release -p flowactor-bridge
//! --test soak -- --nocapture`), faults sprinkled at random from the fault suite's list: joint
//! states that freeze, go non-finite, jump (a push) or come from a second publisher; cameras that
//! drop or burst; the enable released, expired or replayed; chunks of NaN; a policy thread that
//! crashes; the clock jumping back and forward. Every tick: `Controller::tick` allocates nothing
//! after warm-up, every command is finite, inside the joint limits and one velocity step from the
//! last command (or from where the arm is measured, for the stop at a trailing joint), and a
//! held arm's command never follows a topic. Memory stays flat (peak RSS before and after).

mod support;

use flowactor_bridge::clock::{MS, Nanos};
use flowactor_bridge::control::{ControlInputs, Enable, HoldReason, SecondPublishers};
use flowactor_bridge::kinematics::{ArmKinematics, Joints};
use flowactor_bridge::observation::{ArmSample, MAX_ARMS};
use flowactor_bridge::safety::MAX_DT;
use flowactor_runtime::alloc_counter::{CountingAllocator, count};
use flowactor_runtime::rng::Rng;
use support::control::{PERIOD, Rig};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

/// Peak resident memory of this process (kB), from /proc.
fn peak_rss_kb() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find_map(|l| l.strip_prefix("VmHWM:").map(|v| v.trim().trim_end_matches(" kB").to_owned()))
        })
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

/// One fault, active for a number of ticks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Fault {
    JointsFreeze,
    JointsNan,
    Push,
    SecondPublisher,
    CameraDrop,
    CameraBurst,
    EnableOff,
    EnableExpired,
    NanChunk,
    PolicyCrash,
    ClockBack,
    ClockForward,
}

const FAULTS: [Fault; 12] = [
    Fault::JointsFreeze,
    Fault::JointsNan,
    Fault::Push,
    Fault::SecondPublisher,
    Fault::CameraDrop,
    Fault::CameraBurst,
    Fault::EnableOff,
    Fault::EnableExpired,
    Fault::NanChunk,
    Fault::PolicyCrash,
    Fault::ClockBack,
    Fault::ClockForward,
];

#[test]
fn a_long_run_with_faults_allocates_nothing_and_every_command_stays_inside_its_limits() {
    let ticks: u64 = std::env::var("FLOWACTOR_SOAK_TICKS").ok().and_then(|v| v.parse().ok()).unwrap_or(100_000);
    let mut rig = Rig::new();
    let kin: Vec<ArmKinematics> =
        rig.robot.arms.iter().map(|a| ArmKinematics::new(a, &rig.robot.safety).unwrap()).collect();
    let speed: Vec<Joints> = rig
        .robot
        .arms
        .iter()
        .map(|a| Joints::from_iterator(a.joints.iter().map(|j| rig.robot.safety.velocity_scale * j.max_velocity)))
        .collect();
    let mut rng = Rng::new(2026);
    let mut now: Nanos = 1_000 * MS;
    let mut last_now = now;
    let mut measured = rig.measured;
    let mut camera: Option<Nanos> = None;
    let mut enable = Enable { on: true, received: now };
    let mut previous: [Option<Joints>; MAX_ARMS] = [None; MAX_ARMS];
    let mut held_goal: [Option<Joints>; MAX_ARMS] = [None; MAX_ARMS];
    let mut fault: Option<(Fault, u64)> = None;
    let (mut allocations, mut held, mut faults_injected, mut releases) = (0usize, 0u64, 0u64, 0u64);
    let mut reasons_seen = 0u32;
    let rss_start = peak_rss_kb();
    let mut rss_warm = rss_start;
    let warm_up = 2_000;
    for t in 0..ticks {
        if t == warm_up {
            rss_warm = peak_rss_kb();
        }
        // A new fault now and then (about one tick in 200), for 1 to 40 ticks.
        if fault.is_none() && t > 500 && rng.next_u64().is_multiple_of(200) {
            let f = FAULTS[(rng.next_u64() % FAULTS.len() as u64) as usize];
            fault = Some((f, t + 1 + rng.next_u64() % 40));
            faults_injected += 1;
        }
        let active = fault.map(|(f, _)| f);
        now = match active {
            Some(Fault::ClockBack) => now.saturating_sub(7 * MS),
            Some(Fault::ClockForward) => now + 300 * MS,
            _ => now + PERIOD,
        };
        if active != Some(Fault::JointsFreeze) {
            for m in &mut measured {
                m.received = now.saturating_sub(2 * MS);
            }
        }
        let mut arms: [Option<ArmSample>; MAX_ARMS] = [Some(measured[0]), Some(measured[1])];
        match active {
            Some(Fault::JointsNan) => {
                if let Some(a) = arms[1].as_mut() {
                    a.joints[2] = f64::NAN;
                }
            }
            // A collision, or a second publisher's joint states (a topic not pinned): 0.6 rad off.
            Some(Fault::Push) | Some(Fault::SecondPublisher) => {
                if let Some(a) = arms[0].as_mut() {
                    a.joints[1] += 0.6;
                }
            }
            _ => {}
        }
        match active {
            Some(Fault::CameraDrop) => {}
            Some(Fault::CameraBurst) => camera = Some(now),
            _ => camera = Some(now.saturating_sub(5 * MS)),
        }
        match active {
            Some(Fault::EnableOff) => enable = Enable { on: false, received: now },
            // The operator's publisher stops: the last `true` ages.
            Some(Fault::EnableExpired) => {}
            _ => enable = Enable { on: true, received: now.saturating_sub(MS) },
        }
        // The policy: a chunk every 100 ms (a NaN one during that fault, none after a crash).
        if t.is_multiple_of(5) && !matches!(active, Some(Fault::PolicyCrash)) {
            let mut c = rig.chunk(now.saturating_sub(5 * MS), 30, 0.01 * ((t / 50) % 3) as f64);
            if active == Some(Fault::NanChunk) {
                c.actions[2][0].position[1] = f64::NAN;
            }
            let _ = rig.ctl.offer_chunk(c, now);
        }
        let cams = [camera];
        let inputs = ControlInputs {
            arms: &arms,
            cameras_received: &cams,
            enable: Some(enable),
            publish_busy_since: None,
            second_publishers: SecondPublishers {
                arms: u8::from(active == Some(Fault::SecondPublisher)),
                ..SecondPublishers::default()
            },
            policy_crashed: active == Some(Fault::PolicyCrash),
            cameras_unpaired: 0,
        };
        let ((cmds, status), n) = count(|| rig.ctl.tick(now, &inputs));
        if t >= warm_up {
            allocations += n;
        }
        reasons_seen |= status.reasons.bits();
        let dt = (now.saturating_sub(last_now) as f64 * 1e-9).min(MAX_DT);
        last_now = now;
        if status.holding {
            held += 1;
        }
        for c in &cmds {
            let (q, k) = (c.command.joints, &kin[c.arm]);
            assert!(q.iter().all(|x| x.is_finite()) && c.command.gripper.is_finite(), "tick {t}: non-finite");
            for j in 0..6 {
                assert!(
                    q[j] >= k.lower_limits()[j] - 1e-9 && q[j] <= k.upper_limits()[j] + 1e-9,
                    "tick {t}: arm {} joint {j} = {} outside its limits",
                    c.arm,
                    q[j]
                );
            }
            let step_ok = |from: &Joints| (0..6).all(|j| (q[j] - from[j]).abs() <= speed[c.arm][j] * dt + 1e-9);
            let from_measured = arms[c.arm].map(|m| m.joints).filter(|m| m.iter().all(|x| x.is_finite()));
            assert!(
                previous[c.arm].is_none_or(|p| step_ok(&p)) || from_measured.is_some_and(|m| step_ok(&m) || m == q),
                "tick {t}: arm {} stepped beyond its velocity limit ({:?})",
                c.arm,
                status.reasons.iter().collect::<Vec<_>>()
            );
            // A held arm's goal does not follow the measurement: the command stays where the
            // hold froze it (unless it is still stepping into its limits, which it is not here).
            if status.holding && !status.reasons.contains(HoldReason::TrackingError) {
                match held_goal[c.arm] {
                    Some(g) => assert!((q - g).amax() < 1e-9, "tick {t}: a held arm moved"),
                    None => held_goal[c.arm] = Some(q),
                }
            }
            previous[c.arm] = Some(q);
            // The servos follow their commands (a push is on top of that, for its ticks).
            measured[c.arm].joints = q;
            measured[c.arm].gripper_joint = c.command.gripper;
        }
        if !status.holding {
            held_goal = [None; MAX_ARMS];
        }
        if let Some((_, until)) = fault
            && t >= until
        {
            fault = None;
            // The operator looks, and enables again (a new rising edge) once the fault is gone.
            enable = Enable { on: false, received: now };
            let cams = [camera];
            let inputs = ControlInputs {
                arms: &[Some(measured[0]), Some(measured[1])],
                cameras_received: &cams,
                enable: Some(enable),
                publish_busy_since: None,
                second_publishers: SecondPublishers::default(),
                policy_crashed: false,
                cameras_unpaired: 0,
            };
            now += PERIOD;
            last_now = now;
            let (cmds, _) = rig.ctl.tick(now, &inputs);
            for c in &cmds {
                previous[c.arm] = Some(c.command.joints);
                measured[c.arm].joints = c.command.joints;
            }
            held_goal = [None; MAX_ARMS];
            releases += 1;
        }
    }
    let rss_end = peak_rss_kb();
    eprintln!(
        "soak: {ticks} ticks, {faults_injected} faults ({releases} released by the operator), {held} ticks held, \
         {allocations} allocations in Controller::tick after {warm_up} ticks of warm-up, peak RSS {rss_start} kB at \
         the start, {rss_warm} kB after warm-up, {rss_end} kB at the end; reasons seen: {:?}",
        flowactor_bridge::control::HoldReason::ALL
            .iter()
            .filter(|r| reasons_seen & (**r as u32) != 0)
            .map(|r| r.name())
            .collect::<Vec<_>>()
    );
    assert_eq!(allocations, 0, "Controller::tick allocated after warm-up");
    assert!(faults_injected >= ticks / 400, "faults were injected: {faults_injected}");
    assert!(held > 0 && held < ticks, "the arms both held and ran: {held} of {ticks}");
    // Flat memory: the run after warm-up adds no more than 1 MiB to the peak.
    assert!(rss_end <= rss_warm + 1024, "peak RSS grew from {rss_warm} kB to {rss_end} kB");
    for r in
        [HoldReason::TrackingError, HoldReason::SecondPublisher, HoldReason::PolicyCrashed, HoldReason::CameraStale]
    {
        assert!(reasons_seen & (r as u32) != 0, "{} was never raised", r.name());
    }
}
