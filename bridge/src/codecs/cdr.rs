//! CDR (XCDR1, little endian) reading and writing, as ROS 2 serialises messages.
//!
//! Layout rules (the OMG CDR rules ROS 2's type support and `rosbags` follow):
//! - a 4-byte encapsulation header `00 01 00 00` (CDR_LE, no options) comes first, and alignment
//!   is counted from the byte after it;
//! - primitives are aligned to their own size (u32 to 4, f64 to 8, u8 and bool to 1);
//! - a string is a u32 length that counts a terminating NUL, the bytes, then the NUL;
//! - a sequence is a u32 element count, then the elements aligned to their size; an empty
//!   sequence adds no padding after its count (what rosbags writes);
//! - a fixed-size array is its elements, aligned, with no count;
//! - no padding after the last field.
//!
//! Never panics and never allocates more than the buffer can hold: every length is checked against
//! what is left before a byte is copied.

use super::CodecError;

/// The encapsulation header of CDR little endian with no options.
pub(crate) const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Appends a CDR body to a buffer. The first length that does not fit a u32 is remembered and
/// reported by [`CdrWriter::finish`] (writing carries on so callers need no error plumbing).
pub(crate) struct CdrWriter<'a> {
    out: &'a mut Vec<u8>,
    message: &'static str,
    error: Option<CodecError>,
}

impl<'a> CdrWriter<'a> {
    /// Clears `out` (keeping its capacity) and writes the encapsulation header.
    pub(crate) fn new(out: &'a mut Vec<u8>, message: &'static str) -> Self {
        out.clear();
        out.extend_from_slice(&CDR_LE_HEADER);
        Self { out, message, error: None }
    }

    pub(crate) fn finish(self) -> Result<(), CodecError> {
        self.error.map_or(Ok(()), Err)
    }

    fn align(&mut self, n: usize) {
        let pos = self.out.len() - CDR_LE_HEADER.len();
        let pad = (n - pos % n) % n;
        self.out.resize(self.out.len() + pad, 0);
    }

    pub(crate) fn u8(&mut self, v: u8) {
        self.out.push(v);
    }

    pub(crate) fn bool(&mut self, v: bool) {
        self.out.push(u8::from(v));
    }

    pub(crate) fn u32(&mut self, v: u32) {
        self.align(4);
        self.out.extend_from_slice(&v.to_le_bytes());
    }

    pub(crate) fn i32(&mut self, v: i32) {
        self.align(4);
        self.out.extend_from_slice(&v.to_le_bytes());
    }

    pub(crate) fn f32(&mut self, v: f32) {
        self.align(4);
        self.out.extend_from_slice(&v.to_le_bytes());
    }

    pub(crate) fn f64(&mut self, v: f64) {
        self.align(8);
        self.out.extend_from_slice(&v.to_le_bytes());
    }

    fn length(&mut self, field: &'static str, len: usize) {
        match u32::try_from(len) {
            Ok(n) => self.u32(n),
            Err(_) => {
                if self.error.is_none() {
                    self.error = Some(CodecError::LengthTooLarge {
                        message: self.message,
                        field,
                        length: len as u64,
                        element_size: 1,
                        available: u32::MAX as usize,
                    });
                }
                self.u32(0);
            }
        }
    }

    pub(crate) fn string(&mut self, field: &'static str, s: &str) {
        self.length(field, s.len() + 1);
        self.out.extend_from_slice(s.as_bytes());
        self.out.push(0);
    }

    pub(crate) fn string_seq(&mut self, field: &'static str, v: &[String]) {
        self.length(field, v.len());
        for s in v {
            self.string(field, s);
        }
    }

    pub(crate) fn f64_seq(&mut self, field: &'static str, v: &[f64]) {
        self.length(field, v.len());
        self.f64_array(v);
    }

    pub(crate) fn f32_seq(&mut self, field: &'static str, v: &[f32]) {
        self.length(field, v.len());
        if !v.is_empty() {
            self.align(4);
        }
        for x in v {
            self.out.extend_from_slice(&x.to_le_bytes());
        }
    }

    pub(crate) fn bytes(&mut self, field: &'static str, v: &[u8]) {
        self.length(field, v.len());
        self.out.extend_from_slice(v);
    }

    /// A fixed-size array (or a sequence's elements): aligned to 8, packed.
    pub(crate) fn f64_array(&mut self, v: &[f64]) {
        // Only the first element can need padding; the rest are then aligned.
        for &x in v {
            self.f64(x);
        }
    }
}

/// Reads a CDR body, checking every length against what is left.
pub(crate) struct CdrReader<'a> {
    body: &'a [u8],
    pos: usize,
    message: &'static str,
}

impl<'a> CdrReader<'a> {
    /// Checks the encapsulation header and positions the reader after it.
    pub(crate) fn new(bytes: &'a [u8], message: &'static str) -> Result<Self, CodecError> {
        let Some((header, body)) = bytes.split_first_chunk::<4>() else {
            return Err(CodecError::Truncated {
                message,
                field: "encapsulation header",
                offset: 0,
                needed: 4,
                available: bytes.len(),
            });
        };
        // Bytes 2 and 3 are options (padding count in XCDR1); ROS ignores them and so do we.
        if header[..2] != CDR_LE_HEADER[..2] {
            return Err(CodecError::BadEncapsulation { message, found: [header[0], header[1]] });
        }
        Ok(Self { body, pos: 0, message })
    }

    fn remaining(&self) -> usize {
        self.body.len() - self.pos
    }

    fn truncated(&self, field: &'static str, needed: usize) -> CodecError {
        CodecError::Truncated {
            message: self.message,
            field,
            offset: self.pos + CDR_LE_HEADER.len(),
            needed,
            available: self.remaining(),
        }
    }

    fn take(&mut self, field: &'static str, n: usize) -> Result<&'a [u8], CodecError> {
        if n > self.remaining() {
            return Err(self.truncated(field, n));
        }
        let out = &self.body[self.pos..self.pos + n];
        self.pos += n;
        Ok(out)
    }

    fn align(&mut self, field: &'static str, n: usize) -> Result<(), CodecError> {
        let pad = (n - self.pos % n) % n;
        self.take(field, pad).map(|_| ())
    }

    fn array<const N: usize>(&mut self, field: &'static str) -> Result<[u8; N], CodecError> {
        self.align(field, N)?;
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(field, N)?);
        Ok(out)
    }

    pub(crate) fn u8(&mut self, field: &'static str) -> Result<u8, CodecError> {
        Ok(self.take(field, 1)?[0])
    }

    pub(crate) fn bool(&mut self, field: &'static str) -> Result<bool, CodecError> {
        // CDR booleans are 0 or 1; anything else non-zero is read as true rather than refused.
        Ok(self.u8(field)? != 0)
    }

    pub(crate) fn u32(&mut self, field: &'static str) -> Result<u32, CodecError> {
        self.array::<4>(field).map(u32::from_le_bytes)
    }

    pub(crate) fn i32(&mut self, field: &'static str) -> Result<i32, CodecError> {
        self.array::<4>(field).map(i32::from_le_bytes)
    }

    pub(crate) fn f32(&mut self, field: &'static str) -> Result<f32, CodecError> {
        self.array::<4>(field).map(f32::from_le_bytes)
    }

    pub(crate) fn f64(&mut self, field: &'static str) -> Result<f64, CodecError> {
        self.array::<8>(field).map(f64::from_le_bytes)
    }

    /// A sequence count, checked so that `count * min_element_size` bytes are left, and the
    /// alignment of the first element (only when there is one).
    fn count(&mut self, field: &'static str, min_element_size: usize, align: usize) -> Result<usize, CodecError> {
        let n = self.u32(field)? as usize;
        if n == 0 {
            return Ok(0);
        }
        // The length is checked before the padding is consumed, so that an absurd count is
        // reported as such even when the buffer ends right after it.
        let pad = (align - self.pos % align) % align;
        let available = self.remaining().saturating_sub(pad);
        if n.saturating_mul(min_element_size) > available {
            return Err(CodecError::LengthTooLarge {
                message: self.message,
                field,
                length: n as u64,
                element_size: min_element_size,
                available,
            });
        }
        self.align(field, align)?;
        Ok(n)
    }

    /// Reads a string into `out` (reusing its capacity).
    pub(crate) fn string_into(&mut self, field: &'static str, out: &mut String) -> Result<(), CodecError> {
        let n = self.count(field, 1, 1)?;
        out.clear();
        if n == 0 {
            // A zero length is not valid CDR (the NUL is counted), but some writers use it for "".
            return Ok(());
        }
        let bytes = self.take(field, n)?;
        let Some((&0, text)) = bytes.split_last() else {
            return Err(CodecError::BadString { message: self.message, field, reason: "is not NUL-terminated" });
        };
        // Copied first, then validated in the copy: the bytes may lie in Zenoh shared memory,
        // which the producer can still write between a check and a second read. The buffer is
        // `out`'s own, so a warm decode allocates nothing.
        let mut buf = std::mem::take(out).into_bytes();
        buf.extend_from_slice(text);
        match String::from_utf8(buf) {
            Ok(s) => {
                *out = s;
                Ok(())
            }
            Err(e) => {
                let mut buf = e.into_bytes();
                buf.clear();
                *out = String::from_utf8(buf).unwrap_or_default();
                Err(CodecError::BadString { message: self.message, field, reason: "is not valid UTF-8" })
            }
        }
    }

    pub(crate) fn string_seq_into(&mut self, field: &'static str, out: &mut Vec<String>) -> Result<(), CodecError> {
        // Each string takes at least its 4-byte length.
        let n = self.count(field, 4, 4)?;
        out.truncate(n);
        out.resize_with(n, String::new);
        for s in out.iter_mut() {
            self.string_into(field, s)?;
        }
        Ok(())
    }

    pub(crate) fn f64_seq_into(&mut self, field: &'static str, out: &mut Vec<f64>) -> Result<(), CodecError> {
        let n = self.count(field, 8, 8)?;
        let bytes = self.take(field, n * 8)?;
        out.clear();
        out.extend(bytes.chunks_exact(8).map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]])));
        Ok(())
    }

    pub(crate) fn f32_seq_into(&mut self, field: &'static str, out: &mut Vec<f32>) -> Result<(), CodecError> {
        let n = self.count(field, 4, 4)?;
        let bytes = self.take(field, n * 4)?;
        out.clear();
        out.extend(bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])));
        Ok(())
    }

    pub(crate) fn bytes_into(&mut self, field: &'static str, out: &mut Vec<u8>) -> Result<(), CodecError> {
        let n = self.count(field, 1, 1)?;
        out.clear();
        out.extend_from_slice(self.take(field, n)?);
        Ok(())
    }

    /// A fixed-size array of f64.
    pub(crate) fn f64_array(&mut self, field: &'static str, out: &mut [f64]) -> Result<(), CodecError> {
        for x in out.iter_mut() {
            *x = self.f64(field)?;
        }
        Ok(())
    }
}

/// A value in a CDR message, written and read by one description so the two cannot disagree:
/// the primitives, strings, sequences and fixed arrays here, and the structs and messages that
/// `messages.rs` declares field by field. `field` is the name errors report, a path from the
/// message (`header.frame_id`); a struct names its own fields and ignores it.
pub(crate) trait CdrField {
    fn write(&self, w: &mut CdrWriter<'_>, field: &'static str);
    fn read(&mut self, r: &mut CdrReader<'_>, field: &'static str) -> Result<(), CodecError>;
}

/// [`CdrField`] for primitives: the writer's and the reader's method of the same name.
macro_rules! primitive_field {
    ($($ty:ident),*) => {$(
        impl CdrField for $ty {
            fn write(&self, w: &mut CdrWriter<'_>, _field: &'static str) {
                w.$ty(*self);
            }

            fn read(&mut self, r: &mut CdrReader<'_>, field: &'static str) -> Result<(), CodecError> {
                *self = r.$ty(field)?;
                Ok(())
            }
        }
    )*};
}

primitive_field!(u8, bool, u32, i32, f32, f64);

/// [`CdrField`] for a buffer the reader fills in place (reusing its capacity).
macro_rules! buffer_field {
    ($($ty:ty => $write:ident, $read:ident;)*) => {$(
        impl CdrField for $ty {
            fn write(&self, w: &mut CdrWriter<'_>, field: &'static str) {
                w.$write(field, self);
            }

            fn read(&mut self, r: &mut CdrReader<'_>, field: &'static str) -> Result<(), CodecError> {
                r.$read(field, self)
            }
        }
    )*};
}

buffer_field! {
    String => string, string_into;
    Vec<String> => string_seq, string_seq_into;
    Vec<f64> => f64_seq, f64_seq_into;
    Vec<f32> => f32_seq, f32_seq_into;
    Vec<u8> => bytes, bytes_into;
}

/// A fixed-size array: its elements, no count.
impl<const N: usize> CdrField for [f64; N] {
    fn write(&self, w: &mut CdrWriter<'_>, _field: &'static str) {
        w.f64_array(self);
    }

    fn read(&mut self, r: &mut CdrReader<'_>, field: &'static str) -> Result<(), CodecError> {
        r.f64_array(field, self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn alignment_counts_from_after_the_header() {
        let mut buf = Vec::new();
        let mut w = CdrWriter::new(&mut buf, "test");
        w.u8(7);
        w.f64(1.0);
        w.finish().unwrap();
        // Header, the u8, 7 bytes of padding (offset 1 -> 8 in the body), the f64.
        assert_eq!(buf.len(), 4 + 8 + 8);
        let mut r = CdrReader::new(&buf, "test").unwrap();
        assert_eq!(r.u8("a").unwrap(), 7);
        assert_eq!(r.f64("b").unwrap(), 1.0);
    }

    #[test]
    fn a_huge_count_is_refused_before_allocating() {
        let mut buf = CDR_LE_HEADER.to_vec();
        buf.extend_from_slice(&u32::MAX.to_le_bytes());
        let mut v = Vec::new();
        let err = CdrReader::new(&buf, "test").unwrap().f64_seq_into("data", &mut v).unwrap_err();
        assert!(matches!(err, CodecError::LengthTooLarge { field: "data", .. }), "{err}");
        assert_eq!(v.capacity(), 0);
    }

    #[test]
    fn big_endian_is_refused() {
        let err = CdrReader::new(&[0, 0, 0, 0, 1, 2, 3, 4], "m").err().unwrap();
        assert_eq!(err, CodecError::BadEncapsulation { message: "m", found: [0, 0] });
    }

    #[test]
    fn strings_must_end_in_nul() {
        let mut buf = CDR_LE_HEADER.to_vec();
        buf.extend_from_slice(&2u32.to_le_bytes());
        buf.extend_from_slice(b"ab");
        let mut s = String::new();
        let err = CdrReader::new(&buf, "m").unwrap().string_into("name", &mut s).unwrap_err();
        assert!(matches!(err, CodecError::BadString { field: "name", .. }), "{err}");
    }
}
