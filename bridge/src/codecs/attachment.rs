//! The attachment rmw_zenoh requires on every published sample.
//!
//! Layout, as `shared/reference/messaging-data-stack.md` section A.4 states it (zenoh-ext
//! serialisation of `(i64, i64, [u8; 16])`): sequence number (i64 little endian), source
//! timestamp in nanoseconds since the Unix epoch (i64 little endian), the GID's length as one
//! byte (`0x10`, a LEB128 varint), then the 16 GID bytes: 33 bytes. An rmw_zenoh subscriber
//! drops samples without it ("Unable to obtain attachment"). Checked against zenoh-ext 1.10.2's
//! serializer (`bridge/tests/zenoh_loopback.rs`), not yet against a ROS 2 node (see docs/PROTOCOL.md).
//!
//! Must never panic on received bytes: a wrong size or prefix is a [`CodecError`].

use super::CodecError;

/// Bytes of an rmw_zenoh attachment.
pub const ATTACHMENT_LEN: usize = 33;

/// Length prefix zenoh-ext writes before the 16-byte GID array.
const GID_LEN_PREFIX: u8 = 16;

/// The per-sample metadata rmw_zenoh expects.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Attachment {
    /// Per-publisher counter, starting at 1 in rmw_zenoh.
    pub sequence_number: i64,
    /// When the sample was published, nanoseconds since the Unix epoch.
    pub source_timestamp_ns: i64,
    /// The publisher's global id.
    pub gid: [u8; 16],
}

impl Attachment {
    /// The 33 wire bytes.
    pub fn encode(&self) -> [u8; ATTACHMENT_LEN] {
        let mut out = [0u8; ATTACHMENT_LEN];
        out[..8].copy_from_slice(&self.sequence_number.to_le_bytes());
        out[8..16].copy_from_slice(&self.source_timestamp_ns.to_le_bytes());
        out[16] = GID_LEN_PREFIX;
        out[17..].copy_from_slice(&self.gid);
        out
    }

    /// Reads the wire bytes.
    pub fn decode(bytes: &[u8]) -> Result<Self, CodecError> {
        let Ok(b) = <&[u8; ATTACHMENT_LEN]>::try_from(bytes) else {
            return Err(CodecError::BadAttachment { reason: "expected 33 bytes", len: bytes.len() });
        };
        if b[16] != GID_LEN_PREFIX {
            return Err(CodecError::BadAttachment { reason: "the GID length prefix is not 16", len: bytes.len() });
        }
        let mut seq = [0u8; 8];
        let mut ts = [0u8; 8];
        let mut gid = [0u8; 16];
        seq.copy_from_slice(&b[..8]);
        ts.copy_from_slice(&b[8..16]);
        gid.copy_from_slice(&b[17..]);
        Ok(Self { sequence_number: i64::from_le_bytes(seq), source_timestamp_ns: i64::from_le_bytes(ts), gid })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_matches_the_reference_example() {
        // messaging-data-stack.md A.4: `0100000000000000 <8-byte ns timestamp> 10 <16-byte gid>`.
        let a = Attachment { sequence_number: 1, source_timestamp_ns: 0x0102_0304_0506_0708, gid: [0xab; 16] };
        let b = a.encode();
        assert_eq!(&b[..8], &[1, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(&b[8..16], &[8, 7, 6, 5, 4, 3, 2, 1]);
        assert_eq!(b[16], 0x10);
        assert_eq!(&b[17..], &[0xab; 16]);
        assert_eq!(Attachment::decode(&b).unwrap(), a);
    }

    #[test]
    fn a_32_byte_attachment_is_refused() {
        let err = Attachment::decode(&[0u8; 32]).unwrap_err();
        assert_eq!(err, CodecError::BadAttachment { reason: "expected 33 bytes", len: 32 });
        let mut b = Attachment::default().encode();
        b[16] = 15;
        assert!(Attachment::decode(&b).is_err());
    }
}
