//! The bridge's time base: monotonic nanoseconds from an injectable clock.
//!
//! What it is for: every staleness check, watchdog and chunk schedule reads time through
//! [`Clock`], so tests drive the control loop with a [`ManualClock`] and assert "hold within
//! 100 ms" without sleeping. Production uses [`MonotonicClock`].
//!
//! Two kinds of time appear in the bridge and must not be mixed:
//! - *bridge time* ([`Nanos`] from a [`Clock`]): when we received something, when a tick ran.
//!   Staleness is always bridge time minus bridge time, so a wall-clock jump (NTP) can neither
//!   make old data look fresh nor fresh data look old.
//! - *source stamps*: the capture time a driver wrote into a message (ROS header, frame header).
//!   They are only compared with each other (time alignment between sensors of one host).
//!
//! What it must never do: go backwards. [`ManualClock::set`] refuses to.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

/// Nanoseconds on the bridge's monotonic time base.
pub type Nanos = u64;

/// Nanoseconds in a millisecond.
pub const MS: Nanos = 1_000_000;

/// Milliseconds (as in the robot file) to nanoseconds; negative or NaN gives 0, huge saturates.
pub fn ms_to_nanos(ms: f64) -> Nanos {
    if ms.is_nan() || ms <= 0.0 {
        0
    } else {
        // `as` saturates at u64::MAX for huge values: an effectively infinite timeout.
        (ms * MS as f64) as Nanos
    }
}

/// A source of bridge time.
pub trait Clock: Send + Sync {
    /// Now, in nanoseconds since an arbitrary fixed origin; never decreases.
    fn now(&self) -> Nanos;
}

/// `std::time::Instant` since the clock was made.
#[derive(Debug, Clone, Copy)]
pub struct MonotonicClock {
    origin: Instant,
}

impl MonotonicClock {
    pub fn new() -> Self {
        Self { origin: Instant::now() }
    }
}

impl Default for MonotonicClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for MonotonicClock {
    fn now(&self) -> Nanos {
        // u64 nanoseconds last 584 years: the truncation from u128 cannot happen in practice.
        self.origin.elapsed().as_nanos() as Nanos
    }
}

/// A clock that moves only when told to; clones share the same time.
#[derive(Debug, Clone, Default)]
pub struct ManualClock {
    now: Arc<AtomicU64>,
}

impl ManualClock {
    /// A clock at `start`.
    pub fn new(start: Nanos) -> Self {
        Self { now: Arc::new(AtomicU64::new(start)) }
    }

    /// Moves the clock forward by `d`.
    pub fn advance(&self, d: Nanos) {
        self.now.fetch_add(d, Ordering::AcqRel);
    }

    /// Sets the clock to `t` if that is not in the past; returns whether it moved.
    pub fn set(&self, t: Nanos) -> bool {
        self.now.fetch_max(t, Ordering::AcqRel) <= t
    }
}

impl Clock for ManualClock {
    fn now(&self) -> Nanos {
        self.now.load(Ordering::Acquire)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manual_clock_never_goes_back() {
        let c = ManualClock::new(10);
        let c2 = c.clone();
        c.advance(5);
        assert_eq!(c2.now(), 15);
        assert!(!c.set(3));
        assert_eq!(c.now(), 15);
        assert!(c.set(20));
        assert_eq!(c2.now(), 20);
    }

    #[test]
    fn milliseconds_convert_safely() {
        assert_eq!(ms_to_nanos(1.5), 1_500_000);
        assert_eq!(ms_to_nanos(-1.0), 0);
        assert_eq!(ms_to_nanos(f64::NAN), 0);
        assert_eq!(ms_to_nanos(f64::INFINITY), u64::MAX);
    }
}
