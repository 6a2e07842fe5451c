//! The 64-byte aligned f32 buffers the arena and the packed weights are made of ([`Aligned`]).
//!
//! What it is for: every buffer a run touches is allocated once, at load, on a cache line (the
//! packed panels are read by aligned loads). What it must never do: grow or reallocate after load.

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
