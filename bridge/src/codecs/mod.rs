//! Wire formats of the ROS 2 ALOHA drivers: CDR messages, rmw_zenoh key expressions and the
//! rmw_zenoh sample attachment (docs/PROTOCOL.md describes all three).
//!
//! What it is for: bytes that an rmw_zenoh (or zenoh-bridge-ros2dds) ROS 2 node reads without
//! glue, and decoding what such nodes publish. The CDR code is written here by hand (it is small,
//! and owning it lets every length be checked before anything is allocated); its bytes are
//! checked against the Python `rosbags` library in `bridge/tests/cdr_rosbags.rs`.
//!
//! What it must never do: panic or allocate without bound on bytes from the network. A truncated
//! buffer, a wrong encapsulation header, a length larger than what is left of the buffer or a
//! string that is not UTF-8 is a [`CodecError`] naming the message and the field.

mod attachment;
mod cdr;
mod keyexpr;
mod messages;

pub use attachment::{ATTACHMENT_LEN, Attachment};
pub use keyexpr::{KeyError, TypeHashMode, dds_type_name, rmw_zenoh_key, ros2dds_key};
pub use messages::{
    BoolMsg, CameraInfo, Header, Image, JointGroupCommand, JointSingleCommand, JointState, RegionOfInterest,
    RosMessage, StringMsg, Time,
};

/// Bytes that are not a valid encoding of the expected message.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum CodecError {
    /// The buffer ends before the field does.
    #[error("{message}: truncated at `{field}`: needs {needed} bytes at offset {offset}, {available} left")]
    Truncated { message: &'static str, field: &'static str, offset: usize, needed: usize, available: usize },
    /// The 4-byte encapsulation header is not CDR little endian (`00 01 00 00`).
    #[error("{message}: encapsulation header {found:02x?} is not CDR little endian (00 01 ..)")]
    BadEncapsulation { message: &'static str, found: [u8; 2] },
    /// A string or sequence length is larger than what is left of the buffer.
    #[error("{message}: `{field}` claims {length} elements of {element_size} bytes, only {available} bytes left")]
    LengthTooLarge { message: &'static str, field: &'static str, length: u64, element_size: usize, available: usize },
    /// A string is not NUL-terminated or not UTF-8.
    #[error("{message}: string `{field}` {reason}")]
    BadString { message: &'static str, field: &'static str, reason: &'static str },
    /// An attachment of the wrong size or layout.
    #[error("rmw_zenoh attachment: {reason} (got {len} bytes)")]
    BadAttachment { reason: &'static str, len: usize },
}
