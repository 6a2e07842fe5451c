//! The arms' commands leave the control thread through a hand-off to a publisher thread.
//!
//! What it is for: publishing can block (Zenoh's blocking congestion control waits for room when
//! a link stalls, up to seconds), and the control thread must never wait on the network. The
//! control thread leaves each arm's newest command in a slot and wakes the publisher thread, which
//! sends whatever is newest. A command replaced before it went out is counted as superseded, never
//! queued: after a stall the drivers get the newest command, not a burst of old ones. While a
//! publish has not returned, [`CommandLink::busy_since`] says since when; the controller holds the
//! arms once that exceeds `safety.max_publish_stall_ms` (`HoldReason::CommandLinkStalled`), so the
//! first command through a recovered link is a hold.
//!
//! What it must never do: block or allocate in [`CommandLink::send`], send an arm an older command
//! after a newer one, or send one command twice.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError, TryLockError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::zenoh_io::ZenohError;
use crate::clock::{Clock, Nanos};
use crate::control::ArmCommand;
use crate::observation::MAX_ARMS;

/// Where the publisher thread sends commands (the drivers' topics, or a test's stand-in).
pub trait CommandSink: Send + 'static {
    /// Sends one arm's command; may block while the link has no room.
    fn publish(&mut self, command: &ArmCommand, unix_ns: i64) -> Result<(), ZenohError>;
}

/// `busy_since` while no publish is in progress.
const IDLE: u64 = u64::MAX;
/// How often `send` retries a slot the publisher thread is reading (it holds it for a copy).
const SLOT_TRIES: usize = 16;
/// The publisher thread's sleep between checks when nothing wakes it.
const POLL: Duration = Duration::from_millis(5);

/// What the link did so far.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LinkStats {
    /// Commands the sink accepted.
    pub sent: u64,
    /// Commands replaced by a newer one before they went out.
    pub superseded: u64,
    /// Commands not handed over because their slot stayed busy (the next tick's replaces them).
    pub missed: u64,
    /// Publishes that returned an error.
    pub errors: u64,
}

#[derive(Debug)]
struct Shared {
    slots: [Mutex<Option<(ArmCommand, i64)>>; MAX_ARMS],
    busy_since: AtomicU64,
    sent: AtomicU64,
    superseded: AtomicU64,
    missed: AtomicU64,
    errors: AtomicU64,
    stop: AtomicBool,
}

/// The control thread's end of the link; the publisher thread runs until it is dropped.
#[derive(Debug)]
pub struct CommandLink {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

impl CommandLink {
    /// Starts the publisher thread, sending into `sink`; `clock` stamps `busy_since`.
    pub fn spawn(mut sink: impl CommandSink, clock: Arc<dyn Clock>) -> std::io::Result<Self> {
        let shared = Arc::new(Shared {
            slots: std::array::from_fn(|_| Mutex::new(None)),
            busy_since: AtomicU64::new(IDLE),
            sent: AtomicU64::new(0),
            superseded: AtomicU64::new(0),
            missed: AtomicU64::new(0),
            errors: AtomicU64::new(0),
            stop: AtomicBool::new(false),
        });
        let s = shared.clone();
        let thread = std::thread::Builder::new().name("flowactor-commands".into()).spawn(move || {
            loop {
                // Read the flag before draining: a command left before `stop` still goes out.
                let stopping = s.stop.load(Ordering::Acquire);
                let mut any = false;
                for slot in &s.slots {
                    let next = slot.lock().unwrap_or_else(PoisonError::into_inner).take();
                    if let Some((command, unix_ns)) = next {
                        any = true;
                        s.busy_since.store(clock.now(), Ordering::Release);
                        let r = sink.publish(&command, unix_ns);
                        s.busy_since.store(IDLE, Ordering::Release);
                        let counter = if r.is_ok() { &s.sent } else { &s.errors };
                        counter.fetch_add(1, Ordering::Relaxed);
                    }
                }
                if stopping && !any {
                    return;
                }
                if !any {
                    std::thread::park_timeout(POLL);
                }
            }
        })?;
        Ok(Self { shared, thread: Some(thread) })
    }

    /// Leaves `command` for the publisher thread (replacing one of the same arm not yet sent) and
    /// wakes it. Never waits.
    pub fn send(&self, command: &ArmCommand, unix_ns: i64) {
        let Some(slot) = self.shared.slots.get(command.arm) else { return };
        for _ in 0..SLOT_TRIES {
            match slot.try_lock() {
                Ok(mut s) => return self.replace(&mut s, command, unix_ns),
                Err(TryLockError::Poisoned(p)) => return self.replace(&mut p.into_inner(), command, unix_ns),
                Err(TryLockError::WouldBlock) => std::hint::spin_loop(),
            }
        }
        self.shared.missed.fetch_add(1, Ordering::Relaxed);
    }

    fn replace(&self, slot: &mut Option<(ArmCommand, i64)>, command: &ArmCommand, unix_ns: i64) {
        if slot.replace((*command, unix_ns)).is_some() {
            self.shared.superseded.fetch_add(1, Ordering::Relaxed);
        }
        if let Some(t) = &self.thread {
            t.thread().unpark();
        }
    }

    /// When the publish in progress began (`None`: none is in progress).
    pub fn busy_since(&self) -> Option<Nanos> {
        let t = self.shared.busy_since.load(Ordering::Acquire);
        (t != IDLE).then_some(t)
    }

    pub fn stats(&self) -> LinkStats {
        let s = &self.shared;
        LinkStats {
            sent: s.sent.load(Ordering::Relaxed),
            superseded: s.superseded.load(Ordering::Relaxed),
            missed: s.missed.load(Ordering::Relaxed),
            errors: s.errors.load(Ordering::Relaxed),
        }
    }

    /// Sends what is left and stops the publisher thread, waiting at most `timeout`; `false`
    /// when the link was still stuck (the thread is left to finish or die with the process).
    pub fn finish(mut self, timeout: Duration) -> bool {
        self.shared.stop.store(true, Ordering::Release);
        let Some(t) = self.thread.take() else { return true };
        t.thread().unpark();
        let deadline = Instant::now() + timeout;
        while !t.is_finished() {
            if Instant::now() >= deadline {
                return false;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        t.join().is_ok()
    }
}

impl Drop for CommandLink {
    fn drop(&mut self) {
        // Without `finish`: stop the thread, and never wait on a stuck link.
        self.shared.stop.store(true, Ordering::Release);
        if let Some(t) = &self.thread {
            t.thread().unpark();
        }
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Condvar;

    use super::*;
    use crate::clock::MonotonicClock;
    use crate::kinematics::Joints;
    use crate::safety::{ArmState, Interventions};

    /// A sink whose publishes wait until the test opens the gate: a stalled link.
    struct Gate {
        open: Arc<(Mutex<bool>, Condvar)>,
        sent: Arc<Mutex<Vec<(usize, f64)>>>,
    }

    impl CommandSink for Gate {
        fn publish(&mut self, c: &ArmCommand, _unix_ns: i64) -> Result<(), ZenohError> {
            let (lock, cv) = &*self.open;
            let mut open = lock.lock().unwrap();
            while !*open {
                open = cv.wait(open).unwrap();
            }
            self.sent.lock().unwrap().push((c.arm, c.command.gripper));
            Ok(())
        }
    }

    fn command(arm: usize, tag: f64) -> ArmCommand {
        ArmCommand {
            arm,
            command: ArmState { joints: Joints::zeros(), gripper: tag },
            interventions: Interventions::default(),
        }
    }

    fn wait_until(what: &str, f: impl Fn() -> bool) {
        let deadline = Instant::now() + Duration::from_secs(10);
        while !f() {
            assert!(Instant::now() < deadline, "{what} did not happen within 10 s");
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    #[test]
    fn a_stalled_link_never_blocks_the_sender_and_gets_the_newest_command_when_it_moves() {
        let open = Arc::new((Mutex::new(false), Condvar::new()));
        let sent = Arc::new(Mutex::new(Vec::new()));
        let sink = Gate { open: open.clone(), sent: sent.clone() };
        let link = Arc::new(CommandLink::spawn(sink, Arc::new(MonotonicClock::new())).unwrap());
        assert_eq!(link.busy_since(), None);
        link.send(&command(0, 1.0), 0);
        wait_until("the first publish starting", || link.busy_since().is_some());

        // While the publish is stuck, the control thread goes on sending: every call returns.
        let (tx, rx) = std::sync::mpsc::channel();
        let sender = {
            let link = link.clone();
            std::thread::spawn(move || {
                for i in 0..100 {
                    link.send(&command(0, 2.0 + f64::from(i)), 0);
                    link.send(&command(1, -1.0 - f64::from(i)), 0);
                }
                tx.send(()).unwrap();
            })
        };
        rx.recv_timeout(Duration::from_secs(10)).expect("send waited on a stalled link");
        sender.join().unwrap();
        assert!(link.busy_since().is_some());
        let s = link.stats();
        // One slot per arm: 100 sends each, all but the last replaced (or, rarely, missed).
        assert_eq!(s.superseded + s.missed, 2 * 99, "{s:?}");
        assert_eq!(s.sent, 0);

        // The link moves: only the newest command of each arm goes out, after the stuck one.
        *open.0.lock().unwrap() = true;
        open.1.notify_all();
        let link = Arc::try_unwrap(link).unwrap();
        assert!(link.finish(Duration::from_secs(10)));
        let sent = sent.lock().unwrap().clone();
        assert_eq!(sent[0], (0, 1.0));
        let mut rest = sent[1..].to_vec();
        rest.sort_by_key(|a| a.0);
        assert_eq!(rest, vec![(0, 101.0), (1, -100.0)], "{sent:?}");
    }
}
