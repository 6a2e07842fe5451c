//! The ROS 2 messages the ALOHA drivers exchange, with their CDR encoding.
//!
//! Field names and order are the ROS 2 Humble/Jazzy definitions (`sensor_msgs`, `std_msgs`,
//! `builtin_interfaces`) and Interbotix's `interbotix_xs_msgs` (JointGroupCommand: `string name`,
//! `float32[] cmd`; JointSingleCommand: `string name`, `float32 cmd`). Decoding reuses the
//! message's buffers ([`RosMessage::decode_into`]), so a subscriber that keeps one message per
//! topic stops allocating once the buffers have grown to size.
//!
//! Each struct's fields are listed once, in `cdr_struct!`: that list is the struct, its
//! encoder and its decoder (wire order is declaration order), so encoding and decoding cannot
//! drift apart.
//!
//! Must never panic on bytes from the network (see the module above).

use super::CodecError;
use super::cdr::{CdrField, CdrReader, CdrWriter};

/// Declares a struct and its CDR encoding from one field list: the fields are written and read
/// in declaration order, each with [`CdrField`]. Errors name a field by its name after the
/// prefix given with `in` (none for a message): a struct that appears in one place only names
/// its fields as a path from the message there (`Time` in `"header.stamp."`).
macro_rules! cdr_struct {
    (
        $(#[$meta:meta])*
        pub struct $name:ident in $prefix:literal {
            $( $(#[$field_meta:meta])* pub $field:ident: $ty:ty, )*
        }
    ) => {
        $(#[$meta])*
        pub struct $name {
            $( $(#[$field_meta])* pub $field: $ty, )*
        }

        impl CdrField for $name {
            fn write(&self, w: &mut CdrWriter<'_>, _field: &'static str) {
                $( CdrField::write(&self.$field, w, concat!($prefix, stringify!($field))); )*
            }

            fn read(&mut self, r: &mut CdrReader<'_>, _field: &'static str) -> Result<(), CodecError> {
                $( CdrField::read(&mut self.$field, r, concat!($prefix, stringify!($field)))?; )*
                Ok(())
            }
        }
    };
    (
        $(#[$meta:meta])*
        pub struct $name:ident { $($fields:tt)* }
    ) => {
        cdr_struct! { $(#[$meta])* pub struct $name in "" { $($fields)* } }
    };
}

/// [`RosMessage`] for a struct of `cdr_struct!`: its type names and hash, and the body after
/// the encapsulation header.
macro_rules! ros_message {
    ($name:ident, ros: $ros:literal, dds: $dds:literal, hash: $hash:literal) => {
        impl RosMessage for $name {
            const ROS_TYPE: &'static str = $ros;
            const DDS_TYPE: &'static str = $dds;
            const TYPE_HASH: &'static str = $hash;

            fn encode(&self, out: &mut Vec<u8>) -> Result<(), CodecError> {
                let mut w = CdrWriter::new(out, Self::ROS_TYPE);
                CdrField::write(self, &mut w, Self::ROS_TYPE);
                w.finish()
            }

            fn decode_into(&mut self, bytes: &[u8]) -> Result<(), CodecError> {
                let mut r = CdrReader::new(bytes, Self::ROS_TYPE)?;
                CdrField::read(self, &mut r, Self::ROS_TYPE)
            }
        }
    };
}

/// A ROS 2 message with its CDR encoding.
pub trait RosMessage: Default {
    /// The ROS 2 type name, `package/msg/Type`.
    const ROS_TYPE: &'static str;
    /// The DDS type name rmw_zenoh puts in key expressions, `package::msg::dds_::Type_`.
    const DDS_TYPE: &'static str;
    /// The REP-2011 type hash of the Jazzy definition (computed with `rosbags`, checked by
    /// `bridge/tests/cdr_rosbags.rs`).
    const TYPE_HASH: &'static str;

    /// Writes the CDR encoding, encapsulation header included, into `out` (cleared first; its
    /// capacity is kept). Fails only for a length that does not fit CDR's u32.
    fn encode(&self, out: &mut Vec<u8>) -> Result<(), CodecError>;

    /// Reads `bytes` into `self`, reusing its buffers. On error `self` holds a partial message.
    fn decode_into(&mut self, bytes: &[u8]) -> Result<(), CodecError>;

    /// Reads a new message from `bytes`.
    fn decode(bytes: &[u8]) -> Result<Self, CodecError> {
        let mut m = Self::default();
        m.decode_into(bytes)?;
        Ok(m)
    }
}

cdr_struct! {
    /// `builtin_interfaces/msg/Time`.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
    pub struct Time in "header.stamp." {
        pub sec: i32,
        pub nanosec: u32,
    }
}

cdr_struct! {
    /// `std_msgs/msg/Header`.
    #[derive(Debug, Clone, PartialEq, Eq, Default)]
    pub struct Header in "header." {
        pub stamp: Time,
        pub frame_id: String,
    }
}

cdr_struct! {
    /// `sensor_msgs/msg/JointState`. ALOHA's vx300s order: six arm joints, gripper, left_finger,
    /// right_finger; effort in mA.
    #[derive(Debug, Clone, PartialEq, Default)]
    pub struct JointState {
        pub header: Header,
        pub name: Vec<String>,
        pub position: Vec<f64>,
        pub velocity: Vec<f64>,
        pub effort: Vec<f64>,
    }
}

ros_message!(
    JointState,
    ros: "sensor_msgs/msg/JointState",
    dds: "sensor_msgs::msg::dds_::JointState_",
    hash: "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
);

cdr_struct! {
    /// `sensor_msgs/msg/Image` (`rgb8`; depth as `16UC1` millimetres or `32FC1` metres).
    #[derive(Debug, Clone, PartialEq, Eq, Default)]
    pub struct Image {
        pub header: Header,
        pub height: u32,
        pub width: u32,
        pub encoding: String,
        pub is_bigendian: u8,
        /// Bytes per row.
        pub step: u32,
        pub data: Vec<u8>,
    }
}

ros_message!(
    Image,
    ros: "sensor_msgs/msg/Image",
    dds: "sensor_msgs::msg::dds_::Image_",
    hash: "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47"
);

cdr_struct! {
    /// `sensor_msgs/msg/RegionOfInterest`.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
    pub struct RegionOfInterest in "roi." {
        pub x_offset: u32,
        pub y_offset: u32,
        pub height: u32,
        pub width: u32,
        pub do_rectify: bool,
    }
}

cdr_struct! {
    /// `sensor_msgs/msg/CameraInfo` (ROS 2 field names: lower-case `d`, `k`, `r`, `p`).
    #[derive(Debug, Clone, PartialEq, Default)]
    pub struct CameraInfo {
        pub header: Header,
        pub height: u32,
        pub width: u32,
        pub distortion_model: String,
        pub d: Vec<f64>,
        /// Intrinsics, row-major 3x3.
        pub k: [f64; 9],
        /// Rectification rotation, row-major 3x3.
        pub r: [f64; 9],
        /// Projection, row-major 3x4.
        pub p: [f64; 12],
        pub binning_x: u32,
        pub binning_y: u32,
        pub roi: RegionOfInterest,
    }
}

ros_message!(
    CameraInfo,
    ros: "sensor_msgs/msg/CameraInfo",
    dds: "sensor_msgs::msg::dds_::CameraInfo_",
    hash: "RIHS01_b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275"
);

cdr_struct! {
    /// `interbotix_xs_msgs/msg/JointGroupCommand`: one command per joint of a group (ALOHA: group
    /// `arm`, six positions in radians).
    #[derive(Debug, Clone, PartialEq, Default)]
    pub struct JointGroupCommand {
        pub name: String,
        pub cmd: Vec<f32>,
    }
}

ros_message!(
    JointGroupCommand,
    ros: "interbotix_xs_msgs/msg/JointGroupCommand",
    dds: "interbotix_xs_msgs::msg::dds_::JointGroupCommand_",
    hash: "RIHS01_c43821d89bd439eeca1db1f2b48778277e465bde9daad1b0839077bcfbdb3e3b"
);

cdr_struct! {
    /// `interbotix_xs_msgs/msg/JointSingleCommand`: one joint (ALOHA: `gripper`, motor radians).
    #[derive(Debug, Clone, PartialEq, Default)]
    pub struct JointSingleCommand {
        pub name: String,
        pub cmd: f32,
    }
}

ros_message!(
    JointSingleCommand,
    ros: "interbotix_xs_msgs/msg/JointSingleCommand",
    dds: "interbotix_xs_msgs::msg::dds_::JointSingleCommand_",
    hash: "RIHS01_ed9575e22584aa1f25c9e13a546641d38066caa37454ced810f165d66d842e4d"
);

cdr_struct! {
    /// `std_msgs/msg/String`: our status/heartbeat topic (see docs/PROTOCOL.md).
    #[derive(Debug, Clone, PartialEq, Eq, Default)]
    pub struct StringMsg {
        pub data: String,
    }
}

ros_message!(
    StringMsg,
    ros: "std_msgs/msg/String",
    dds: "std_msgs::msg::dds_::String_",
    hash: "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
);

cdr_struct! {
    /// `std_msgs/msg/Bool`: the operator enable/disable input.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
    pub struct BoolMsg {
        pub data: bool,
    }
}

ros_message!(
    BoolMsg,
    ros: "std_msgs/msg/Bool",
    dds: "std_msgs::msg::dds_::Bool_",
    hash: "RIHS01_feb91e995ff9ebd09c0cb3d2aed18b11077585839fb5db80193b62d74528f6c9"
);

#[cfg(test)]
mod std_msgs_tests {
    use super::*;

    #[test]
    fn std_msgs_bytes_equal_rosbags() {
        // rosbags 0.11 `serialize_cdr` (Stores.ROS2_JAZZY), run once by hand: Bool(True), String("hold").
        let mut out = Vec::new();
        BoolMsg { data: true }.encode(&mut out).unwrap();
        assert_eq!(out, [0x00, 0x01, 0x00, 0x00, 0x01]);
        StringMsg { data: "hold".into() }.encode(&mut out).unwrap();
        assert_eq!(out, [0, 1, 0, 0, 5, 0, 0, 0, b'h', b'o', b'l', b'd', 0]);
        assert_eq!(StringMsg::decode(&out).unwrap().data, "hold");
        assert!(BoolMsg::decode(&[0, 1, 0, 0]).is_err());
    }
}
