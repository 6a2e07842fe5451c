//! Latency histograms that the policy and control threads record into while they run, read from
//! any thread: how long policy steps take and how late control ticks start, as p50, p99 and max.
//!
//! What it must never do: allocate, lock or wait when recording. Buckets are atomics in a fixed
//! array: 8 per power of two from 1 us to about 69 s (a percentile is read as its bucket's upper
//! edge, at most 12.5% above the true value; the maximum is exact).

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// Sub-buckets per power of two.
const SUB: usize = 8;
/// Durations under 2^FIRST ns (about 1 us) share the first bucket.
const FIRST: u32 = 10;
/// Powers of two covered above that (up to 2^36 ns, about 69 s; longer ones land in the last).
const OCTAVES: usize = 26;
const BUCKETS: usize = 1 + OCTAVES * SUB;

/// A fixed-size, lock-free histogram of durations.
#[derive(Debug)]
pub struct LatencyHistogram {
    buckets: [AtomicU64; BUCKETS],
    count: AtomicU64,
    max_ns: AtomicU64,
    /// The newest duration recorded (what a live display shows).
    last_ns: AtomicU64,
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self {
            buckets: std::array::from_fn(|_| AtomicU64::new(0)),
            count: AtomicU64::new(0),
            max_ns: AtomicU64::new(0),
            last_ns: AtomicU64::new(0),
        }
    }
}

/// What a histogram holds, in milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LatencySummary {
    pub count: u64,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
}

impl std::fmt::Display for LatencySummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms ({})", self.p50_ms, self.p99_ms, self.max_ms, self.count)
    }
}

fn bucket(ns: u64) -> usize {
    if ns < 1 << FIRST {
        return 0;
    }
    let octave = (63 - ns.leading_zeros() - FIRST) as usize;
    if octave >= OCTAVES {
        return BUCKETS - 1;
    }
    // The three bits after the leading one.
    let sub = ((ns >> (octave as u32 + FIRST - 3)) & (SUB as u64 - 1)) as usize;
    1 + octave * SUB + sub
}

/// The largest duration bucket `i` holds (ns).
fn upper_edge(i: usize) -> u64 {
    if i == 0 {
        return (1 << FIRST) - 1;
    }
    let (octave, sub) = ((i - 1) / SUB, (i - 1) % SUB);
    let base = 1u64 << (octave as u32 + FIRST);
    base + (sub as u64 + 1) * (base / SUB as u64) - 1
}

impl LatencyHistogram {
    pub fn record(&self, d: Duration) {
        self.record_ns(u64::try_from(d.as_nanos()).unwrap_or(u64::MAX));
    }

    pub fn record_ns(&self, ns: u64) {
        self.buckets[bucket(ns)].fetch_add(1, Ordering::Relaxed);
        self.count.fetch_add(1, Ordering::Relaxed);
        self.max_ns.fetch_max(ns, Ordering::Relaxed);
        self.last_ns.store(ns, Ordering::Relaxed);
    }

    /// The newest duration recorded (ns; 0 before the first).
    pub fn last_ns(&self) -> u64 {
        self.last_ns.load(Ordering::Relaxed)
    }

    /// p50, p99 and max of what was recorded so far (zeros when nothing was).
    pub fn summary(&self) -> LatencySummary {
        let counts: [u64; BUCKETS] = std::array::from_fn(|i| self.buckets[i].load(Ordering::Relaxed));
        let count: u64 = counts.iter().sum();
        let max_ns = self.max_ns.load(Ordering::Relaxed);
        let quantile = |q: f64| -> f64 {
            if count == 0 {
                return 0.0;
            }
            let rank = ((q * count as f64).ceil() as u64).max(1);
            let mut seen = 0;
            for (i, c) in counts.iter().enumerate() {
                seen += c;
                if seen >= rank {
                    return upper_edge(i).min(max_ns) as f64 / 1e6;
                }
            }
            max_ns as f64 / 1e6
        };
        LatencySummary { count, p50_ms: quantile(0.5), p99_ms: quantile(0.99), max_ms: max_ns as f64 / 1e6 }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_are_contiguous_and_each_within_an_eighth_of_its_values() {
        for i in 1..BUCKETS - 1 {
            assert_eq!(bucket(upper_edge(i)), i, "bucket {i}'s upper edge");
            assert_eq!(bucket(upper_edge(i) + 1), i + 1, "the next value starts bucket {}", i + 1);
            let lower = upper_edge(i - 1) + 1;
            assert!(
                (upper_edge(i) - lower) as f64 <= lower as f64 / 8.0,
                "bucket {i} spans {lower}..{}",
                upper_edge(i)
            );
        }
        assert_eq!(bucket(0), 0);
        assert_eq!(bucket(u64::MAX), BUCKETS - 1);
    }

    #[test]
    fn percentiles_are_within_an_eighth_above_the_exact_ones_and_the_maximum_is_exact() {
        let h = LatencyHistogram::default();
        // 1000 steps of 10..19.99 ms, ten of 200 ms and one of 250 ms: p99 falls on a 200 ms one.
        let mut exact: Vec<u64> = (0..1000u64).map(|i| 10_000_000 + i * 10_000).collect();
        exact.extend([200_000_000; 10]);
        for &ns in &exact {
            h.record_ns(ns);
        }
        h.record(Duration::from_millis(250));
        exact.push(250_000_000);
        exact.sort_unstable();
        let s = h.summary();
        assert_eq!(s.count, 1011);
        assert_eq!(s.max_ms, 250.0);
        for (q, got) in [(0.5, s.p50_ms), (0.99, s.p99_ms)] {
            let want = exact[((q * exact.len() as f64).ceil() as usize).max(1) - 1] as f64 / 1e6;
            assert!(got >= want && got <= want * 1.125, "q{q}: {got} ms, exact {want} ms");
        }
    }

    #[test]
    fn an_empty_histogram_reads_as_zeros() {
        assert_eq!(LatencyHistogram::default().summary(), LatencySummary::default());
    }
}
