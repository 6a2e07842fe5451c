//! A counting global allocator: the evidence behind "this path allocates nothing".
//!
//! Tests and benchmarks install [`CountingAllocator`] as their `#[global_allocator]` and wrap the
//! code under test in [`count`]. Only allocations made by the calling thread while [`count`] runs
//! are counted, so a test harness's other threads cannot disturb the figure; the native plan's
//! thread pool carries the flag to its workers for each job, so their work counts too. It forwards every
//! call to the system allocator unchanged; it must never be installed in the robot's binaries.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

/// Held for the whole of each [`count`].
static COUNT_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

/// The system allocator, counting allocations and reallocations of threads inside [`count`].
#[derive(Debug, Clone, Copy, Default)]
pub struct CountingAllocator;

// SAFETY: every call is forwarded unchanged to the system allocator; the counter only reads a
// const-initialised thread-local (which never allocates) and bumps an atomic.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.with(Cell::get) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as our caller's.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as our caller's.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if COUNTING.with(Cell::get) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as our caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Runs `f` and returns its result with the number of heap allocations this thread made in it
/// (zero unless [`CountingAllocator`] is the global allocator).
pub fn count<R>(f: impl FnOnce() -> R) -> (R, usize) {
    // One count at a time: the total is shared, so two tests counting at once (the test harness
    // runs them on parallel threads) would see each other's allocations.
    let _one = COUNT_LOCK.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    COUNTING.with(|c| c.set(true));
    let r = f();
    COUNTING.with(|c| c.set(false));
    (r, ALLOCATIONS.load(Ordering::Relaxed) - before)
}

/// Whether this thread is inside [`count`]: the native plan's pool hands it to its workers with
/// each job, so the figure covers the work a counted call spreads over the pool.
pub(crate) fn counting() -> bool {
    COUNTING.with(Cell::get)
}

/// Sets this thread's counting flag (pool workers, for the duration of one job).
pub(crate) fn set_counting(on: bool) {
    COUNTING.with(|c| c.set(on));
}
