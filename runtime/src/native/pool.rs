//! A small persistent thread pool for the native plan: the caller plus `threads - 1` workers,
//! started at load, that split one kernel's tasks between them.
//!
//! It must never allocate after construction: a job is a borrowed closure whose pointer is
//! published through a sequence lock, tasks are claimed from an atomic counter, and completion is
//! counted per task, so the caller never waits for a worker that is asleep (it just does the work
//! itself). Workers spin briefly for the next job, then park.

use std::cell::UnsafeCell;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::thread::{self, JoinHandle, Thread};
use std::time::{Duration, Instant};

/// How long an idle worker spins before it parks: long enough to bridge consecutive kernels of one
/// step, short enough not to burn a core between control steps.
const SPIN: Duration = Duration::from_micros(200);

type Task = dyn Fn(usize, usize) + Sync;

#[derive(Clone, Copy)]
struct Job {
    /// Lifetime-erased `&Task`; valid while `Pool::run` has not returned.
    f: *const Task,
    tasks: usize,
    /// The caller was inside `alloc_counter::count`: workers count their allocations too.
    counting: bool,
}

struct Shared {
    /// Even: a job is published (or none yet); odd: the caller is replacing it.
    epoch: AtomicUsize,
    /// Workers between "I saw this epoch" and "I am done reading the job".
    busy: AtomicUsize,
    next: AtomicUsize,
    done: AtomicUsize,
    stop: AtomicBool,
    job: UnsafeCell<Job>,
}

// SAFETY: `job` is written only while `epoch` is odd and `busy` is zero (no worker reads it), and
// read only by workers that registered in `busy` and then saw an even epoch; the pointed-to closure
// is `Sync` and outlives every task (see `Pool::run`).
unsafe impl Sync for Shared {}
// SAFETY: as above; the raw pointer is only dereferenced under that protocol.
unsafe impl Send for Shared {}

fn noop(_: usize, _: usize) {}

/// The pool. Dropping it stops and joins the workers.
pub(crate) struct Pool {
    shared: Arc<Shared>,
    threads: Vec<Thread>,
    handles: Vec<JoinHandle<()>>,
}

impl std::fmt::Debug for Pool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pool").field("threads", &self.threads()).finish()
    }
}

impl Pool {
    /// A pool of `threads` in total (the caller counts as one; 0 is taken as 1).
    pub(crate) fn new(threads: usize) -> std::io::Result<Self> {
        let noop: &'static Task = &noop;
        let shared = Arc::new(Shared {
            epoch: AtomicUsize::new(0),
            busy: AtomicUsize::new(0),
            next: AtomicUsize::new(0),
            done: AtomicUsize::new(0),
            stop: AtomicBool::new(false),
            job: UnsafeCell::new(Job { f: noop as *const Task, tasks: 0, counting: false }),
        });
        let mut handles = Vec::new();
        for id in 1..threads.max(1) {
            let shared = shared.clone();
            handles
                .push(thread::Builder::new().name(format!("flowactor-plan-{id}")).spawn(move || worker(&shared, id))?);
        }
        let threads = handles.iter().map(|h| h.thread().clone()).collect();
        Ok(Self { shared, threads, handles })
    }

    /// Threads that run tasks, the caller included.
    pub(crate) fn threads(&self) -> usize {
        self.handles.len() + 1
    }

    /// Runs `f(task, thread)` for every `task in 0..tasks`, spread over the pool; `thread` is in
    /// `0..self.threads()` and no two tasks run on the same `thread` index at once. Returns when
    /// every task is done.
    pub(crate) fn run(&self, tasks: usize, f: &(dyn Fn(usize, usize) + Sync)) {
        if tasks == 0 {
            return;
        }
        if self.handles.is_empty() || tasks == 1 {
            (0..tasks).for_each(|t| f(t, 0));
            return;
        }
        let s = &*self.shared;
        // Sequence lock: make the epoch odd, wait for readers of the previous job to leave.
        s.epoch.fetch_add(1, Ordering::SeqCst);
        while s.busy.load(Ordering::SeqCst) != 0 {
            std::hint::spin_loop();
        }
        // SAFETY: only the lifetime is erased. Every task of this job has completed (`done ==
        // tasks` below) before `run` returns, and a late worker that reads the pointer afterwards
        // finds no task left to claim, so it never calls it once `f` is gone.
        let erased: *const Task = unsafe { std::mem::transmute::<*const (dyn Fn(usize, usize) + Sync + '_), _>(f) };
        // SAFETY: epoch is odd and busy is zero: no worker reads `job` now.
        unsafe { *s.job.get() = Job { f: erased, tasks, counting: crate::alloc_counter::counting() } };
        s.next.store(0, Ordering::SeqCst);
        s.done.store(0, Ordering::SeqCst);
        s.epoch.fetch_add(1, Ordering::SeqCst);
        for t in &self.threads {
            t.unpark();
        }
        loop {
            let task = s.next.fetch_add(1, Ordering::AcqRel);
            if task >= tasks {
                break;
            }
            f(task, 0);
            s.done.fetch_add(1, Ordering::AcqRel);
        }
        let mut spins = 0u32;
        while s.done.load(Ordering::Acquire) < tasks {
            spins += 1;
            if spins < 1 << 10 {
                std::hint::spin_loop();
            } else {
                thread::yield_now();
            }
        }
    }
}

fn worker(s: &Shared, id: usize) {
    let mut seen = 0usize;
    loop {
        let started = Instant::now();
        loop {
            if s.stop.load(Ordering::Acquire) {
                return;
            }
            s.busy.fetch_add(1, Ordering::SeqCst);
            let epoch = s.epoch.load(Ordering::SeqCst);
            if epoch.is_multiple_of(2) && epoch != seen {
                seen = epoch;
                break;
            }
            s.busy.fetch_sub(1, Ordering::SeqCst);
            let waited = started.elapsed();
            if waited < SPIN / 10 {
                std::hint::spin_loop();
            } else if waited < SPIN {
                // Give the core away if something else wants it (the caller, the bridge).
                thread::yield_now();
            } else {
                thread::park_timeout(Duration::from_millis(50));
            }
        }
        // SAFETY: registered in `busy` and saw an even epoch: the caller does not write `job` until
        // we leave `busy`.
        let job = unsafe { *s.job.get() };
        crate::alloc_counter::set_counting(job.counting);
        loop {
            let task = s.next.fetch_add(1, Ordering::AcqRel);
            if task >= job.tasks {
                break;
            }
            // SAFETY: a task was claimed, so `run` is still waiting for it and `f` is alive.
            unsafe { (*job.f)(task, id) };
            s.done.fetch_add(1, Ordering::AcqRel);
        }
        crate::alloc_counter::set_counting(false);
        s.busy.fetch_sub(1, Ordering::SeqCst);
    }
}

impl Drop for Pool {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Release);
        for t in &self.threads {
            t.unpark();
        }
        for h in self.handles.drain(..) {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicU64;

    #[test]
    fn every_task_runs_once_on_a_distinct_thread_slot() {
        let pool = Pool::new(3).unwrap();
        for round in 0..200 {
            let tasks = 1 + round % 17;
            let hits: Vec<AtomicU64> = (0..tasks).map(|_| AtomicU64::new(0)).collect();
            let in_use: Vec<AtomicBool> = (0..pool.threads()).map(|_| AtomicBool::new(false)).collect();
            pool.run(tasks, &|t, th| {
                assert!(!in_use[th].swap(true, Ordering::SeqCst), "thread slot {th} used twice at once");
                hits[t].fetch_add(1, Ordering::SeqCst);
                in_use[th].store(false, Ordering::SeqCst);
            });
            assert!(hits.iter().all(|h| h.load(Ordering::SeqCst) == 1), "round {round}");
        }
    }
}
