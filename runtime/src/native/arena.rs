//! The memory a plan runs in: where each value lives ([`Loc`]), the 64-byte aligned buffers the
//! arena and the packed weights are made of ([`Aligned`]), and the first-fit placement the
//! planner assigns arena offsets with ([`FreeList`]).
//!
//! What it is for: every buffer a run touches is allocated once, at load. What it must never do:
//! allocate or grow during a run; it only hands out offsets while a plan is built.

/// Where a value lives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Loc {
    /// Offset into the f32 arena.
    Arena(usize),
    /// Index into the constants.
    Const(usize),
    /// Offset into the i64 arena.
    Index(usize),
    /// A value of the draft plan, by id, not placed yet: only in a draft, never in a plan
    /// (placement replaces every one).
    Value(usize),
}

/// A 64-byte aligned f32 buffer (aligned loads of packed panels), allocated once.
#[derive(Debug, Default)]
pub(crate) struct Aligned {
    raw: Vec<f32>,
    offset: usize,
    len: usize,
}

impl Aligned {
    pub(crate) fn zeroed(len: usize) -> Self {
        let raw = vec![0.0f32; len + 16];
        let offset = raw.as_ptr().align_offset(64).min(16);
        Self { raw, offset, len }
    }

    pub(crate) fn as_slice(&self) -> &[f32] {
        &self.raw[self.offset..self.offset + self.len]
    }

    pub(crate) fn as_mut_ptr(&mut self) -> *mut f32 {
        self.raw[self.offset..].as_mut_ptr()
    }
}

/// Offsets of the f32 arena by first fit over a sorted free list; every block is a whole number
/// of 16 floats (64 bytes), so every value starts on a cache line.
#[derive(Debug, Default)]
pub(crate) struct FreeList {
    /// Free (offset, length) blocks, sorted by offset, neighbours merged.
    free: Vec<(usize, usize)>,
    /// The arena's length so far.
    top: usize,
}

impl FreeList {
    fn align(len: usize) -> usize {
        len.max(1).div_ceil(16) * 16
    }

    /// An offset for `len` floats: the first free block that holds them, else the end.
    pub(crate) fn place(&mut self, len: usize) -> usize {
        let len = Self::align(len);
        if let Some(i) = self.free.iter().position(|&(_, l)| l >= len) {
            let (off, l) = self.free[i];
            if l == len {
                self.free.remove(i);
            } else {
                self.free[i] = (off + len, l - len);
            }
            off
        } else {
            let off = self.top;
            self.top += len;
            off
        }
    }

    /// Gives back the `len` floats at `off` (as placed).
    pub(crate) fn release(&mut self, off: usize, len: usize) {
        let len = Self::align(len);
        let free = &mut self.free;
        let at = free.partition_point(|&(o, _)| o < off);
        free.insert(at, (off, len));
        // Merge with neighbours.
        if at + 1 < free.len() && free[at].0 + free[at].1 == free[at + 1].0 {
            free[at].1 += free[at + 1].1;
            free.remove(at + 1);
        }
        if at > 0 && free[at - 1].0 + free[at - 1].1 == free[at].0 {
            free[at - 1].1 += free[at].1;
            free.remove(at);
        }
    }

    /// Floats the arena needs: the end of the highest block placed.
    pub(crate) fn end(&self) -> usize {
        self.top
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn released_blocks_are_reused_first_fit_and_merged() {
        let mut f = FreeList::default();
        let (a, b, c) = (f.place(10), f.place(20), f.place(5));
        assert_eq!((a, b, c), (0, 16, 48));
        f.release(a, 10);
        f.release(b, 20);
        // 0..48 is one free block again: 40 floats fit at 0.
        assert_eq!(f.place(40), 0);
        assert_eq!(f.place(1), 64);
        assert_eq!(f.end(), 80);
    }
}
