//! The operator's dead-man switch: `true` on the enable topic while it runs, the bridge's status
//! line read back as it comes.
//!
//! What it is for: what `flowactor enable` calls (the terminal, its key and the display are the
//! command line's). While the stop flag is clear, [`hold_enable`] publishes `true` on
//! [`ENABLE_TOPIC`] every `period` (the bridge's `safety.enable_timeout_ms`, 250 ms by default,
//! must be several periods) and hands every new status line, parsed ([`BridgeStatus`]), to the
//! caller. When the flag is set, or [`Release::now`] is called from another thread (a key
//! pressed), it publishes `false` at once, a few times over so one lost sample does not matter,
//! and returns: the bridge then holds with `enable_released` on its next tick. If this process
//! dies instead, the bridge holds with `enable_expired` one timeout after the last `true`.
//!
//! What it must never do: publish `true` after it was told to stop, or wait on the bridge (a
//! bridge that is not running leaves the display empty, nothing blocks).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use flowactor_runtime::config::robot::RobotConfig;

use crate::clock::{Clock, MonotonicClock};
use crate::codecs::{BoolMsg, StringMsg, TypeHashMode};
use crate::transport::robot_io::{ENABLE_TOPIC, STATUS_TOPIC};
use crate::transport::zenoh_io::{Delivery, Keys, LatestSubscriber, RosPublisher, ZenohError};

/// How often `true` goes out, and the key-style hash.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnableSettings {
    pub hash: TypeHashMode,
    /// Between two `true`s. The bridge's enable timeout should be at least three of these.
    pub period: Duration,
}

/// How many `false`s go out on release (a lost sample must not leave the arms enabled until
/// the timeout).
const RELEASES: usize = 3;

/// The bridge's status line, the parts an operator watches.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct BridgeStatus {
    pub tick: u64,
    /// `run` or `hold`.
    pub holding: bool,
    /// The hold reasons' names (empty while running).
    pub reasons: Vec<String>,
    /// The newest policy step (ms), when the bridge says.
    pub policy_ms: Option<f64>,
    /// Each arm's largest joint lag behind its command (rad).
    pub joint_lags: Vec<f64>,
    /// Images received per camera so far.
    pub frames: Vec<u64>,
    /// The bridge runs without access control (`--insecure`).
    pub insecure: bool,
}

impl BridgeStatus {
    /// Parses a status line (docs/PROTOCOL.md); `None` when it has no `state=`.
    pub fn parse(line: &str) -> Option<Self> {
        let mut s = BridgeStatus::default();
        let mut state = None;
        let list = |v: &str| v.split(',').filter(|x| !x.is_empty()).map(str::to_owned).collect::<Vec<_>>();
        for kv in line.split_whitespace() {
            let Some((k, v)) = kv.split_once('=') else { continue };
            match k {
                "tick" => s.tick = v.parse().unwrap_or(0),
                "state" => state = Some(v == "hold"),
                "reasons" => s.reasons = if v == "none" { Vec::new() } else { list(v) },
                "policy_ms" => s.policy_ms = v.parse().ok(),
                "joint_lags" => s.joint_lags = v.split(',').filter_map(|x| x.parse().ok()).collect(),
                "frames" => s.frames = v.split(',').filter_map(|x| x.parse().ok()).collect(),
                "security" => s.insecure = v == "off",
                _ => {}
            }
        }
        s.holding = state?;
        Some(s)
    }
}

/// What holding the enable did.
#[derive(Debug, Clone, PartialEq)]
pub struct EnableReport {
    /// `true`s published.
    pub enables: u64,
    /// Status lines read.
    pub statuses: u64,
    /// How long `true` went out.
    pub held: Duration,
    /// Publishes that failed (the session's; the bridge's timeout covers them).
    pub publish_errors: u64,
}

/// Ends [`hold_enable`] from another thread, at once (no waiting for the next period).
#[derive(Debug, Clone)]
pub struct Release(SyncSender<()>);

impl Release {
    /// Releases the switch: `false` goes out now.
    pub fn now(&self) {
        let _ = self.0.try_send(());
    }
}

/// A [`Release`] and the receiving end [`hold_enable`] waits on.
pub fn release_channel() -> (Release, Receiver<()>) {
    let (tx, rx) = std::sync::mpsc::sync_channel(1);
    (Release(tx), rx)
}

fn unix_ns() -> i64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX))
}

/// Publishes `true` every `settings.period` until `stop` is set or `released` hears from a
/// [`Release`] (or its last sender is gone); then `false`. `on_status` gets every new status line.
pub fn hold_enable(
    robot: &RobotConfig,
    session: &zenoh::Session,
    settings: &EnableSettings,
    stop: &AtomicBool,
    released: &Receiver<()>,
    on_status: &mut dyn FnMut(&BridgeStatus),
) -> Result<EnableReport, ZenohError> {
    let keys = Keys::new(&robot.transport, settings.hash);
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
    let mut enable = RosPublisher::<BoolMsg>::declare(session, &keys, ENABLE_TOPIC, 1, Delivery::Block)?;
    let status = LatestSubscriber::<StringMsg>::declare(session, &keys, STATUS_TOPIC, clock)?;
    let mut report = EnableReport { enables: 0, statuses: 0, held: Duration::ZERO, publish_errors: 0 };
    let start = Instant::now();
    let mut seen = 0;
    let mut next = start;
    while !stop.load(Ordering::Acquire) {
        if enable.publish(&BoolMsg { data: true }, unix_ns()).is_ok() {
            report.enables += 1;
        } else {
            report.publish_errors += 1;
        }
        if let Some((s, line)) = status.latest().read_if_newer(seen, |r| BridgeStatus::parse(&r.message.data)) {
            seen = s;
            report.statuses += 1;
            if let Some(line) = line {
                on_status(&line);
            }
        }
        next += settings.period;
        let wait = next.saturating_duration_since(Instant::now());
        match released.recv_timeout(wait) {
            Ok(()) | Err(RecvTimeoutError::Disconnected) => break,
            Err(RecvTimeoutError::Timeout) => {}
        }
    }
    report.held = start.elapsed();
    for _ in 0..RELEASES {
        if enable.publish(&BoolMsg { data: false }, unix_ns()).is_err() {
            report.publish_errors += 1;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::BridgeStatus;

    #[test]
    fn a_status_line_parses_into_what_the_operator_watches() {
        let s = BridgeStatus::parse(
            "tick=812 time_ns=16240000000 state=hold reasons=enable_released,no_chunk arms=01 cameras=0 \
             interventions=0000,0010 chunks_accepted=80 chunks_refused=1 joint_lags=0.012,0.031 policy_ms=6.4 \
             frames=120 security=off",
        )
        .expect("a status line");
        assert_eq!(s.tick, 812);
        assert!(s.holding && s.insecure);
        assert_eq!(s.reasons, ["enable_released", "no_chunk"]);
        assert_eq!(s.policy_ms, Some(6.4));
        assert_eq!(s.joint_lags, [0.012, 0.031]);
        assert_eq!(s.frames, [120]);
        let run = BridgeStatus::parse("tick=1 state=run reasons=none").expect("a status line");
        assert!(!run.holding && run.reasons.is_empty() && run.policy_ms.is_none());
        assert_eq!(BridgeStatus::parse("hello world"), None);
    }
}
