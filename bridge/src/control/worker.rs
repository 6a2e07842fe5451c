//! The policy thread: observations in, action chunks out, never in the control thread's way.
//!
//! What it is for: running [`ChunkSource::step`] (slow: tens to hundreds of milliseconds) on its own
//! thread, paced to at most `policy_hz`, each time on an observation newer than the last one, and
//! leaving each chunk in a [`Mailbox`] that the control thread empties without waiting.
//!
//! A panic in the policy or the feed ends the thread, is caught, and is kept: [`WorkerStats::crashed`]
//! is set (the control loop then holds with `policy_crashed`) and [`WorkerStats::crash`] holds
//! the panic's message.
//!
//! What it must never do: share a lock with the control thread, spin (it sleeps while inputs are
//! not ready), or outlive its [`PolicyWorker`] handle (dropping it stops and joins the thread).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use super::chunk::TimedChunk;
use crate::clock::{Clock, Nanos};
use crate::handoff::Mailbox;
use crate::observation::{ObservationAssembler, RobotObservation};

/// A policy failed to produce a chunk. The message is held inline, cut at
/// [`POLICY_ERROR_BYTES`] bytes on a character boundary, so a failing step allocates nothing.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("policy step failed: {message}")]
pub struct PolicyError {
    message: heapless::String<POLICY_ERROR_BYTES>,
}

/// The longest message a [`PolicyError`] keeps.
pub const POLICY_ERROR_BYTES: usize = 256;

impl PolicyError {
    /// Formats `what` into the error's inline buffer (`format_args!` formats without allocating).
    pub fn new(what: impl std::fmt::Display) -> Self {
        /// Writes until the buffer is full and drops the rest.
        struct Cut<'a>(&'a mut heapless::String<POLICY_ERROR_BYTES>);
        impl std::fmt::Write for Cut<'_> {
            fn write_str(&mut self, s: &str) -> std::fmt::Result {
                for ch in s.chars() {
                    if self.0.push(ch).is_err() {
                        break;
                    }
                }
                Ok(())
            }
        }
        let mut message = heapless::String::new();
        let _ = std::fmt::Write::write_fmt(&mut Cut(&mut message), format_args!("{what}"));
        Self { message }
    }

    /// The message.
    pub fn message(&self) -> &str {
        &self.message
    }
}

/// What the bridge needs from a policy (the runtime's artifact implements it; tests use doubles).
pub trait ChunkSource: Send {
    /// One inference on `observation`. The chunk's `observation_time` must be `observation.time`.
    fn step(&mut self, observation: &RobotObservation<'_>) -> Result<TimedChunk, PolicyError>;
}

/// Moves new inputs (from the transports) into the assembler; called before each attempt.
pub type Feed = Box<dyn FnMut(&mut ObservationAssembler) + Send>;

/// A feed that lives on the policy thread only (for handles that are not `Send`, like iceoryx2
/// ports).
pub type LocalFeed = Box<dyn FnMut(&mut ObservationAssembler)>;

/// Builds a [`LocalFeed`] on the policy thread; an error stops the worker (the control loop's
/// watchdog then holds the arms for want of chunks).
pub type FeedFactory = Box<dyn FnOnce() -> Result<LocalFeed, String> + Send>;

/// Counters the worker keeps, readable from any thread.
#[derive(Debug, Default)]
pub struct WorkerStats {
    pub steps: AtomicU64,
    pub errors: AtomicU64,
    /// Attempts where the observation was not ready (stale, missing, misaligned).
    pub not_ready: AtomicU64,
    /// Why the latest such attempt had no observation (tried like `last_error`).
    pub last_not_ready: std::sync::Mutex<Option<crate::observation::NotReady>>,
    /// Why the feed factory failed (the worker then stopped at once).
    pub feed_error: std::sync::Mutex<Option<String>>,
    /// Why the latest failed step failed (the policy thread only tries the lock: a reader
    /// holding it costs one update, never a wait).
    pub last_error: std::sync::Mutex<Option<PolicyError>>,
    /// Durations of the successful steps, from taking the inputs to the chunk.
    pub step_time: super::LatencyHistogram,
    /// The policy thread panicked and runs no more.
    pub crashed: AtomicBool,
    /// The panic's message.
    pub crash: std::sync::Mutex<Option<String>>,
}

/// The message a caught panic carries (`panic!` with a literal or a formatted string).
fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    match (payload.downcast_ref::<&str>(), payload.downcast_ref::<String>()) {
        (Some(s), _) => (*s).to_owned(),
        (_, Some(s)) => s.clone(),
        _ => "a panic without a message".to_owned(),
    }
}

/// Timing of the worker.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorkerSettings {
    /// At least this long between the starts of two steps (1 / `policy_hz`).
    pub min_period: Duration,
    /// Sleep while the observation is not ready or not new.
    pub poll: Duration,
}

/// A running policy thread.
#[derive(Debug)]
pub struct PolicyWorker {
    stop: Arc<AtomicBool>,
    stats: Arc<WorkerStats>,
    thread: Option<JoinHandle<()>>,
}

impl PolicyWorker {
    /// Starts the thread. Chunks land in `chunks`.
    pub fn spawn(
        policy: Box<dyn ChunkSource>,
        assembler: ObservationAssembler,
        feed: Feed,
        clock: Arc<dyn Clock>,
        chunks: Arc<Mailbox<TimedChunk>>,
        settings: WorkerSettings,
    ) -> std::io::Result<Self> {
        let factory: FeedFactory = Box::new(move || Ok(feed as LocalFeed));
        Self::spawn_with(policy, assembler, factory, clock, chunks, settings)
    }

    /// As [`PolicyWorker::spawn`], with the feed built on the policy thread.
    pub fn spawn_with(
        mut policy: Box<dyn ChunkSource>,
        mut assembler: ObservationAssembler,
        make_feed: FeedFactory,
        clock: Arc<dyn Clock>,
        chunks: Arc<Mailbox<TimedChunk>>,
        settings: WorkerSettings,
    ) -> std::io::Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let stats = Arc::new(WorkerStats::default());
        let (stop2, stats2) = (stop.clone(), stats.clone());
        let thread = std::thread::Builder::new().name("flowactor-policy".into()).spawn(move || {
            let mut feed = match make_feed() {
                Ok(f) => f,
                Err(e) => {
                    *stats2.feed_error.lock().unwrap_or_else(std::sync::PoisonError::into_inner) = Some(e);
                    return;
                }
            };
            let mut last_obs: Option<Nanos> = None;
            // The policy and the feed are not ours to trust: a panic in them becomes a hold.
            let run = std::panic::AssertUnwindSafe(|| {
                while !stop2.load(Ordering::Acquire) {
                    let started = std::time::Instant::now();
                    feed(&mut assembler);
                    let now = clock.now();
                    let outcome = match assembler.assemble(now) {
                        Ok(obs) if last_obs.is_none_or(|t| obs.time > t) => {
                            last_obs = Some(obs.time);
                            Some(policy.step(&obs))
                        }
                        Ok(_) => None,
                        Err(why) => {
                            stats2.not_ready.fetch_add(1, Ordering::Relaxed);
                            if let Ok(mut last) = stats2.last_not_ready.try_lock() {
                                *last = Some(why);
                            }
                            None
                        }
                    };
                    match outcome {
                        Some(Ok(chunk)) => {
                            stats2.steps.fetch_add(1, Ordering::Relaxed);
                            let took = started.elapsed();
                            stats2.step_time.record(took);
                            chunks.put(Box::new(chunk));
                            let rest = settings.min_period.saturating_sub(started.elapsed());
                            std::thread::sleep(rest);
                        }
                        Some(Err(e)) => {
                            stats2.errors.fetch_add(1, Ordering::Relaxed);
                            if let Ok(mut last) = stats2.last_error.try_lock() {
                                *last = Some(e);
                            }
                            std::thread::sleep(settings.poll);
                        }
                        None => std::thread::sleep(settings.poll),
                    }
                }
            });
            if let Err(payload) = std::panic::catch_unwind(run) {
                *stats2.crash.lock().unwrap_or_else(std::sync::PoisonError::into_inner) =
                    Some(panic_message(&*payload));
                stats2.crashed.store(true, Ordering::Release);
            }
        })?;
        Ok(Self { stop, stats, thread: Some(thread) })
    }

    pub fn stats(&self) -> &WorkerStats {
        &self.stats
    }

    /// Stops the thread after its current step and waits for it.
    pub fn stop(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            // The thread catches its own panics (`crashed`), so joining cannot fail on one.
            let _ = t.join();
        }
    }
}

impl Drop for PolicyWorker {
    fn drop(&mut self) {
        self.stop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_policy_error_keeps_its_message_inline_and_cuts_it_on_a_character_boundary() {
        let e = PolicyError::new(format_args!("camera `{}`: no frame", "top"));
        assert_eq!(e.message(), "camera `top`: no frame");
        assert_eq!(e.to_string(), "policy step failed: camera `top`: no frame");
        // 200 two-byte characters: 400 bytes do not fit; the cut falls between characters.
        let long = "é".repeat(200);
        let e = PolicyError::new(&long);
        assert_eq!(e.message().len(), POLICY_ERROR_BYTES);
        assert!(long.starts_with(e.message()));
    }
}
