//! Hand-offs between threads that never make the control thread wait.
//!
//! What it is for:
//! - [`Mailbox`]: one producer hands whole values (action chunks) to one consumer, newest wins.
//!   A single atomic pointer swap on each side: lock-free, so the control thread taking a chunk
//!   can never be blocked by the policy thread publishing one (or by a preempted policy thread).
//! - [`Latest`]: a transport callback stores the newest sample of a topic; readers copy it out.
//!   Writers (zenoh RX threads) may wait briefly for the lock; the control thread only ever
//!   uses [`Latest::try_read`], which gives up instead of waiting, so it keeps its previous copy
//!   and decides on that (its staleness check covers the rare miss). Overwritten samples that were
//!   never read are counted as drops.
//!
//! What it must never do: block the reader of a [`Mailbox`] or the `try_read` of a [`Latest`],
//! lose track of ownership (a value is dropped exactly once), or panic on a poisoned lock (a
//! panicked writer leaves the last complete value, which is still a valid sample).

use std::ptr;
use std::sync::atomic::{AtomicPtr, AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard, PoisonError, TryLockError};

/// A single-slot, newest-wins, lock-free hand-off of boxed values.
#[derive(Debug)]
pub struct Mailbox<T> {
    slot: AtomicPtr<T>,
    /// Values replaced before anyone took them.
    overwritten: AtomicU64,
}

// SAFETY: the slot owns at most one `T`, moved between threads whole; `T: Send` is enough for that.
// No `&T` is ever shared through the mailbox, so `T: Sync` is not needed.
unsafe impl<T: Send> Send for Mailbox<T> {}
// SAFETY: as above: all access to the pointer is through atomic swaps.
unsafe impl<T: Send> Sync for Mailbox<T> {}

impl<T> Default for Mailbox<T> {
    fn default() -> Self {
        Self { slot: AtomicPtr::new(ptr::null_mut()), overwritten: AtomicU64::new(0) }
    }
}

impl<T> Mailbox<T> {
    pub fn new() -> Self {
        Self::default()
    }

    /// Leaves `value` for the consumer, dropping an older value it has not taken.
    pub fn put(&self, value: Box<T>) {
        let old = self.slot.swap(Box::into_raw(value), Ordering::AcqRel);
        if !old.is_null() {
            self.overwritten.fetch_add(1, Ordering::Relaxed);
            // SAFETY: `old` came from `Box::into_raw` in an earlier `put`, and the swap removed it
            // from the slot, so no one else can reach it: we own it.
            drop(unsafe { Box::from_raw(old) });
        }
    }

    /// The newest value, if one arrived since the last take.
    pub fn take(&self) -> Option<Box<T>> {
        let p = self.slot.swap(ptr::null_mut(), Ordering::AcqRel);
        if p.is_null() {
            None
        } else {
            // SAFETY: non-null pointers in the slot come from `Box::into_raw` in `put`; the swap
            // removed it from the slot, so ownership is ours alone.
            Some(unsafe { Box::from_raw(p) })
        }
    }

    /// How many values were replaced before being taken.
    pub fn overwritten(&self) -> u64 {
        self.overwritten.load(Ordering::Relaxed)
    }
}

impl<T> Drop for Mailbox<T> {
    fn drop(&mut self) {
        drop(self.take());
    }
}

#[derive(Debug)]
struct Slot<T> {
    value: Option<T>,
    /// Incremented on every write; readers compare it with what they saw last.
    sequence: u64,
    read: bool,
}

/// The newest sample of a topic, shared between a writer callback and readers.
#[derive(Debug)]
pub struct Latest<T> {
    slot: Mutex<Slot<T>>,
    dropped: AtomicU64,
}

impl<T> Default for Latest<T> {
    fn default() -> Self {
        Self { slot: Mutex::new(Slot { value: None, sequence: 0, read: true }), dropped: AtomicU64::new(0) }
    }
}

impl<T> Latest<T> {
    pub fn new() -> Self {
        Self::default()
    }

    fn lock(&self) -> MutexGuard<'_, Slot<T>> {
        self.slot.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Stores `value` as the newest sample; returns the previous value for buffer reuse.
    pub fn write(&self, value: T) -> Option<T> {
        let mut s = self.lock();
        if !s.read {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
        s.sequence += 1;
        s.read = false;
        s.value.replace(value)
    }

    /// Applies `f` to the newest sample if it is newer than `seen` (a sequence number from an
    /// earlier call, 0 at first); waits for the lock. Returns the new sequence number.
    pub fn read_if_newer<R>(&self, seen: u64, f: impl FnOnce(&T) -> R) -> Option<(u64, R)> {
        let mut s = self.lock();
        Self::read_slot(&mut s, seen, f)
    }

    /// As [`Latest::read_if_newer`], but gives up at once (returning `None`) if a writer holds
    /// the lock: for the control thread.
    pub fn try_read<R>(&self, seen: u64, f: impl FnOnce(&T) -> R) -> Option<(u64, R)> {
        let mut s = match self.slot.try_lock() {
            Ok(s) => s,
            Err(TryLockError::Poisoned(p)) => p.into_inner(),
            Err(TryLockError::WouldBlock) => return None,
        };
        Self::read_slot(&mut s, seen, f)
    }

    fn read_slot<R>(s: &mut Slot<T>, seen: u64, f: impl FnOnce(&T) -> R) -> Option<(u64, R)> {
        if s.sequence == seen {
            return None;
        }
        let v = s.value.as_ref()?;
        let r = f(v);
        s.read = true;
        Some((s.sequence, r))
    }

    /// Samples overwritten before anyone read them.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;
    use std::sync::atomic::AtomicUsize;

    use super::*;

    #[test]
    fn mailbox_is_newest_wins_and_drops_each_value_once() {
        struct Counted(Arc<AtomicUsize>, u32);
        impl Drop for Counted {
            fn drop(&mut self) {
                self.0.fetch_add(1, Ordering::SeqCst);
            }
        }
        let drops = Arc::new(AtomicUsize::new(0));
        let m = Mailbox::new();
        assert!(m.take().is_none());
        m.put(Box::new(Counted(drops.clone(), 1)));
        m.put(Box::new(Counted(drops.clone(), 2)));
        assert_eq!(drops.load(Ordering::SeqCst), 1);
        assert_eq!(m.overwritten(), 1);
        let v = m.take().unwrap();
        assert_eq!(v.1, 2);
        assert!(m.take().is_none());
        drop(v);
        m.put(Box::new(Counted(drops.clone(), 3)));
        drop(m);
        assert_eq!(drops.load(Ordering::SeqCst), 3);
    }

    #[test]
    fn mailbox_across_threads_delivers_in_order_without_loss_of_ownership() {
        let m = Arc::new(Mailbox::<u64>::new());
        let p = m.clone();
        let producer = std::thread::spawn(move || {
            for i in 1..=10_000u64 {
                p.put(Box::new(i));
            }
        });
        let mut last = 0;
        let mut got = 0;
        while last < 10_000 {
            if let Some(v) = m.take() {
                assert!(*v > last, "values arrive newest-wins, in order");
                last = *v;
                got += 1;
            }
        }
        producer.join().unwrap();
        assert_eq!(got + m.overwritten(), 10_000);
    }

    #[test]
    fn latest_counts_unread_overwrites() {
        let l = Latest::new();
        assert!(l.try_read(0, |v: &u32| *v).is_none());
        l.write(1);
        l.write(2);
        assert_eq!(l.dropped(), 1);
        let (seq, v) = l.try_read(0, |v| *v).unwrap();
        assert_eq!(v, 2);
        assert!(l.try_read(seq, |v| *v).is_none(), "nothing newer");
        l.write(3);
        assert_eq!(l.dropped(), 1, "2 was read");
        assert_eq!(l.read_if_newer(seq, |v| *v).unwrap().1, 3);
    }
}
