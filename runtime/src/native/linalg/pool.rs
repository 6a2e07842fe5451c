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

/// One value per cache line pair (the adjacent-line prefetcher fetches two): the counters that
/// tasks hammer (`next`, `done`) and the ones idle workers watch (`epoch`) do not share a line.
#[repr(align(128))]
struct Padded<T>(T);

impl<T> std::ops::Deref for Padded<T> {
    type Target = T;
    fn deref(&self) -> &T {
        &self.0
    }
}

/// What a waking worker reads, on one line: the epoch and the job it publishes.
struct Published {
    /// Even: a job is published (or none yet); odd: the caller is replacing it.
    epoch: AtomicUsize,
    stop: AtomicBool,
    job: UnsafeCell<Job>,
}

struct Shared {
    published: Padded<Published>,
    /// Workers between "I saw this epoch" and "I am done reading the job".
    busy: Padded<AtomicUsize>,
    /// Workers parked (or about to park): only then does `run` pay for waking them.
    parked: Padded<AtomicUsize>,
    next: Padded<AtomicUsize>,
    done: Padded<AtomicUsize>,
}

// SAFETY: `job` is written only while `epoch` is odd and `busy` is zero (no worker reads it), and
// read only by workers that registered in `busy` and then saw an even epoch; the pointed-to closure
// is `Sync` and outlives every task (see `Pool::run`).
unsafe impl Sync for Shared {}
// SAFETY: as above; the raw pointer is only dereferenced under that protocol.
unsafe impl Send for Shared {}

fn noop(_: usize, _: usize) {}

/// Pointers the tasks of one job share (the operands' bases, a product's C, each thread's
/// scratch): a `Copy` value the job's closure can capture although raw pointers are not `Sync`.
/// Read it through [`Self::get`], so a closure captures the wrapper and not the raw pointers.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SharedPtrs<T>(pub(crate) T);

impl<T: Copy> SharedPtrs<T> {
    pub(crate) fn get(&self) -> T {
        self.0
    }
}

// SAFETY: a job's tasks only read through the pointers they share and write disjoint parts of
// what they point to (tiles or row ranges of an output, heads of an attention output, each
// thread's own scratch block); every job that makes one keeps to this.
unsafe impl<T> Sync for SharedPtrs<T> {}
// SAFETY: as above.
unsafe impl<T> Send for SharedPtrs<T> {}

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
    /// A pool of `threads` in total (the caller counts as one; 0 is taken as 1). With
    /// `pin_workers`, worker `id` is pinned to the `id`-th core the process may run on (an error
    /// if there are not that many, or off Linux).
    pub(crate) fn new(threads: usize, pin_workers: bool) -> std::io::Result<Self> {
        let cores = if pin_workers { affinity::allowed_cores()? } else { Vec::new() };
        if pin_workers && cores.len() < threads.max(1) {
            return Err(std::io::Error::other(format!(
                "pinning {} worker threads needs {} allowed cores after the caller's first, the process has {}",
                threads.max(1) - 1,
                threads.max(1),
                cores.len()
            )));
        }
        let noop: &'static Task = &noop;
        let shared = Arc::new(Shared {
            published: Padded(Published {
                epoch: AtomicUsize::new(0),
                stop: AtomicBool::new(false),
                job: UnsafeCell::new(Job { f: noop as *const Task, tasks: 0, counting: false }),
            }),
            busy: Padded(AtomicUsize::new(0)),
            parked: Padded(AtomicUsize::new(0)),
            next: Padded(AtomicUsize::new(0)),
            done: Padded(AtomicUsize::new(0)),
        });
        let mut handles = Vec::new();
        let (pinned, ready) = std::sync::mpsc::channel();
        for id in 1..threads.max(1) {
            let shared = shared.clone();
            let core = cores.get(id).copied();
            let pinned = pinned.clone();
            handles.push(thread::Builder::new().name(format!("flowactor-plan-{id}")).spawn(move || {
                // Pinned before the first task: a step never runs on a worker that may still move.
                let _ = pinned.send(core.map_or(Ok(()), affinity::pin_current_thread));
                // The loader waits for every worker's sender to go.
                drop(pinned);
                worker(&shared, id)
            })?);
        }
        drop(pinned);
        let failed = ready.iter().find_map(Result::err);
        let threads = handles.iter().map(|h| h.thread().clone()).collect();
        let pool = Self { shared, threads, handles };
        // Dropping the pool stops and joins the workers already started.
        failed.map_or(Ok(pool), Err)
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
        s.published.epoch.fetch_add(1, Ordering::SeqCst);
        while s.busy.load(Ordering::SeqCst) != 0 {
            std::hint::spin_loop();
        }
        // SAFETY: only the lifetime is erased. Every task of this job has completed (`done ==
        // tasks` below) before `run` returns, and a late worker that reads the pointer afterwards
        // finds no task left to claim, so it never calls it once `f` is gone.
        let erased: *const Task = unsafe { std::mem::transmute::<*const (dyn Fn(usize, usize) + Sync + '_), _>(f) };
        // SAFETY: epoch is odd and busy is zero: no worker reads `job` now.
        unsafe { *s.published.job.get() = Job { f: erased, tasks, counting: crate::alloc_counter::counting() } };
        s.next.store(0, Ordering::SeqCst);
        s.done.store(0, Ordering::SeqCst);
        s.published.epoch.fetch_add(1, Ordering::SeqCst);
        // A worker counts itself parked before its last look at the epoch (SeqCst both sides):
        // either it sees this job or we see it parked and wake it.
        if s.parked.load(Ordering::SeqCst) != 0 {
            for t in &self.threads {
                t.unpark();
            }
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
        let mut polls = 0u32;
        loop {
            if s.published.stop.load(Ordering::Acquire) {
                return;
            }
            // Watch the epoch read-only (a write per poll would take the line from the caller),
            // and register only when a new job is there; then check it is still the same one.
            let epoch = s.published.epoch.load(Ordering::SeqCst);
            if epoch.is_multiple_of(2) && epoch != seen {
                s.busy.fetch_add(1, Ordering::SeqCst);
                if s.published.epoch.load(Ordering::SeqCst) == epoch {
                    seen = epoch;
                    break;
                }
                s.busy.fetch_sub(1, Ordering::SeqCst);
            }
            polls += 1;
            if !polls.is_multiple_of(64) {
                std::hint::spin_loop();
                continue;
            }
            let waited = started.elapsed();
            if waited < SPIN / 10 {
                std::hint::spin_loop();
            } else if waited < SPIN {
                // Give the core away if something else wants it (the caller, the bridge).
                thread::yield_now();
            } else {
                s.parked.fetch_add(1, Ordering::SeqCst);
                let e = s.published.epoch.load(Ordering::SeqCst);
                if (!e.is_multiple_of(2) || e == seen) && !s.published.stop.load(Ordering::SeqCst) {
                    thread::park_timeout(Duration::from_millis(50));
                }
                s.parked.fetch_sub(1, Ordering::SeqCst);
            }
        }
        // SAFETY: registered in `busy` and saw an even epoch: the caller does not write `job` until
        // we leave `busy`.
        let job = unsafe { *s.published.job.get() };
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
        self.shared.published.stop.store(true, Ordering::Release);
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

    #[cfg(target_os = "linux")]
    #[test]
    fn pinned_workers_run_on_their_own_core() {
        let cores = affinity::allowed_cores().unwrap();
        if cores.len() < 2 {
            // One allowed core: pinning a worker must be refused, not silently skipped.
            assert!(Pool::new(2, true).is_err());
            return;
        }
        let pool = Pool::new(2, true).unwrap();
        let seen = std::sync::Mutex::new(Vec::new());
        // Enough tasks that the worker takes some.
        pool.run(64, &|_, thread| {
            if thread == 1 {
                seen.lock().unwrap().push(affinity::current_cores().unwrap());
            }
            std::thread::sleep(std::time::Duration::from_micros(200));
        });
        let seen = seen.into_inner().unwrap();
        assert!(!seen.is_empty(), "the worker ran no task");
        assert!(seen.iter().all(|c| c == &vec![cores[1]]), "worker affinity {seen:?}, expected [{}]", cores[1]);
        let too_many = Pool::new(cores.len() + 1, true).unwrap_err();
        assert!(too_many.to_string().contains("allowed cores"), "{too_many}");
    }
    use std::sync::atomic::AtomicU64;

    #[test]
    fn every_task_runs_once_on_a_distinct_thread_slot() {
        let pool = Pool::new(3, false).unwrap();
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

/// CPU affinity of the pool's workers (Linux: `sched_getaffinity` / `sched_setaffinity`).
mod affinity {
    #[cfg(target_os = "linux")]
    pub(super) fn allowed_cores() -> std::io::Result<Vec<usize>> {
        // SAFETY: cpu_set_t is plain data (a bit array) for which all-zero is the empty set, and
        // sched_getaffinity writes at most size_of::<cpu_set_t>() bytes into it.
        let set = unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            set
        };
        // SAFETY: CPU_ISSET only reads the set, for indices below CPU_SETSIZE.
        Ok((0..libc::CPU_SETSIZE as usize).filter(|&c| unsafe { libc::CPU_ISSET(c, &set) }).collect())
    }

    #[cfg(target_os = "linux")]
    pub(super) fn pin_current_thread(core: usize) -> std::io::Result<()> {
        // SAFETY: as above; CPU_SET writes one bit of the set, `core` < CPU_SETSIZE because it
        // came from allowed_cores; pid 0 is the calling thread.
        unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            libc::CPU_SET(core, &mut set);
            if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
                return Err(std::io::Error::last_os_error());
            }
        }
        Ok(())
    }

    #[cfg(target_os = "linux")]
    #[cfg(test)]
    pub(super) fn current_cores() -> std::io::Result<Vec<usize>> {
        allowed_cores()
    }

    #[cfg(not(target_os = "linux"))]
    pub(super) fn allowed_cores() -> std::io::Result<Vec<usize>> {
        Err(std::io::Error::other("pinning the plan's threads is supported on Linux only"))
    }

    #[cfg(not(target_os = "linux"))]
    pub(super) fn pin_current_thread(_core: usize) -> std::io::Result<()> {
        Err(std::io::Error::other("pinning the plan's threads is supported on Linux only"))
    }
}
