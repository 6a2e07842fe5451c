//! The ROS 2 messages the ALOHA drivers exchange, with their CDR encoding.
//!
//! Field names and order are the ROS 2 Humble/Jazzy definitions (`sensor_msgs`, `std_msgs`,
//! `builtin_interfaces`) and Interbotix's `interbotix_xs_msgs` (JointGroupCommand: `string name`,
//! `float32[] cmd`; JointSingleCommand: `string name`, `float32 cmd`). Decoding reuses the
//! message's buffers ([`RosMessage::decode_into`]), so a subscriber that keeps one message per
//! topic stops allocating once the buffers have grown to size.
//!
//! Must never panic on bytes from the network (see the module above).

use super::CodecError;
use super::cdr::{CdrReader, CdrWriter};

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

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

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

/// `sensor_msgs/msg/RegionOfInterest`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RegionOfInterest {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}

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

/// `interbotix_xs_msgs/msg/JointGroupCommand`: one command per joint of a group (ALOHA: group
/// `arm`, six positions in radians).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct JointGroupCommand {
    pub name: String,
    pub cmd: Vec<f32>,
}

/// `interbotix_xs_msgs/msg/JointSingleCommand`: one joint (ALOHA: `gripper`, motor radians).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct JointSingleCommand {
    pub name: String,
    pub cmd: f32,
}

impl Time {
    fn write(&self, w: &mut CdrWriter<'_>) {
        w.i32(self.sec);
        w.u32(self.nanosec);
    }

    fn read(&mut self, r: &mut CdrReader<'_>) -> Result<(), CodecError> {
        self.sec = r.i32("header.stamp.sec")?;
        self.nanosec = r.u32("header.stamp.nanosec")?;
        Ok(())
    }
}

impl Header {
    fn write(&self, w: &mut CdrWriter<'_>) {
        self.stamp.write(w);
        w.string("header.frame_id", &self.frame_id);
    }

    fn read(&mut self, r: &mut CdrReader<'_>) -> Result<(), CodecError> {
        self.stamp.read(r)?;
        r.string_into("header.frame_id", &mut self.frame_id)
    }
}

impl RosMessage for JointState {
    const ROS_TYPE: &'static str = "sensor_msgs/msg/JointState";
    const DDS_TYPE: &'static str = "sensor_msgs::msg::dds_::JointState_";
    const TYPE_HASH: &'static str = "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e";

    fn encode(&self, out: &mut Vec<u8>) -> Result<(), CodecError> {
        let mut w = CdrWriter::new(out, Self::ROS_TYPE);
        self.header.write(&mut w);
        w.string_seq("name", &self.name);
        w.f64_seq("position", &self.position);
        w.f64_seq("velocity", &self.velocity);
        w.f64_seq("effort", &self.effort);
        w.finish()
    }

    fn decode_into(&mut self, bytes: &[u8]) -> Result<(), CodecError> {
        let mut r = CdrReader::new(bytes, Self::ROS_TYPE)?;
        self.header.read(&mut r)?;
        r.string_seq_into("name", &mut self.name)?;
        r.f64_seq_into("position", &mut self.position)?;
        r.f64_seq_into("velocity", &mut self.velocity)?;
        r.f64_seq_into("effort", &mut self.effort)
    }
}

impl RosMessage for Image {
    const ROS_TYPE: &'static str = "sensor_msgs/msg/Image";
    const DDS_TYPE: &'static str = "sensor_msgs::msg::dds_::Image_";
    const TYPE_HASH: &'static str = "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47";

    fn encode(&self, out: &mut Vec<u8>) -> Result<(), CodecError> {
        let mut w = CdrWriter::new(out, Self::ROS_TYPE);
        self.header.write(&mut w);
        w.u32(self.height);
        w.u32(self.width);
        w.string("encoding", &self.encoding);
        w.u8(self.is_bigendian);
        w.u32(self.step);
        w.bytes("data", &self.data);
        w.finish()
    }

    fn decode_into(&mut self, bytes: &[u8]) -> Result<(), CodecError> {
        let mut r = CdrReader::new(bytes, Self::ROS_TYPE)?;
        self.header.read(&mut r)?;
        self.height = r.u32("height")?;
        self.width = r.u32("width")?;
        r.string_into("encoding", &mut self.encoding)?;
        self.is_bigendian = r.u8("is_bigendian")?;
        self.step = r.u32("step")?;
        r.bytes_into("data", &mut self.data)
    }
}

impl RosMessage for CameraInfo {
    const ROS_TYPE: &'static str = "sensor_msgs/msg/CameraInfo";
    const DDS_TYPE: &'static str = "sensor_msgs::msg::dds_::CameraInfo_";
    const TYPE_HASH: &'static str = "RIHS01_b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275";

    fn encode(&self, out: &mut Vec<u8>) -> Result<(), CodecError> {
        let mut w = CdrWriter::new(out, Self::ROS_TYPE);
        self.header.write(&mut w);
        w.u32(self.height);
        w.u32(self.width);
        w.string("distortion_model", &self.distortion_model);
        w.f64_seq("d", &self.d);
        w.f64_array(&self.k);
        w.f64_array(&self.r);
        w.f64_array(&self.p);
        w.u32(self.binning_x);
        w.u32(self.binning_y);
        w.u32(self.roi.x_offset);
        w.u32(self.roi.y_offset);
        w.u32(self.roi.height);
        w.u32(self.roi.width);
        w.bool(self.roi.do_rectify);
        w.finish()
    }

    fn decode_into(&mut self, bytes: &[u8]) -> Result<(), CodecError> {
        let mut r = CdrReader::new(bytes, Self::ROS_TYPE)?;
        self.header.read(&mut r)?;
        self.height = r.u32("height")?;
        self.width = r.u32("width")?;
        r.string_into("distortion_model", &mut self.distortion_model)?;
        r.f64_seq_into("d", &mut self.d)?;
        r.f64_array("k", &mut self.k)?;
        r.f64_array("r", &mut self.r)?;
        r.f64_array("p", &mut self.p)?;
        self.binning_x = r.u32("binning_x")?;
        self.binning_y = r.u32("binning_y")?;
        self.roi.x_offset = r.u32("roi.x_offset")?;
        self.roi.y_offset = r.u32("roi.y_offset")?;
        self.roi.height = r.u32("roi.height")?;
        self.roi.width = r.u32("roi.width")?;
        self.roi.do_rectify = r.bool("roi.do_rectify")?;
        Ok(())
    }
}

impl RosMessage for JointGroupCommand {
    const ROS_TYPE: &'static str = "interbotix_xs_msgs/msg/JointGroupCommand";
    const DDS_TYPE: &'static str = "interbotix_xs_msgs::msg::dds_::JointGroupCommand_";
    const TYPE_HASH: &'static str = "RIHS01_c43821d89bd439eeca1db1f2b48778277e465bde9daad1b0839077bcfbdb3e3b";

    fn encode(&self, out: &mut Vec<u8>) -> Result<(), CodecError> {
        let mut w = CdrWriter::new(out, Self::ROS_TYPE);
        w.string("name", &self.name);
        w.f32_seq("cmd", &self.cmd);
        w.finish()
    }

    fn decode_into(&mut self, bytes: &[u8]) -> Result<(), CodecError> {
        let mut r = CdrReader::new(bytes, Self::ROS_TYPE)?;
        r.string_into("name", &mut self.name)?;
        r.f32_seq_into("cmd", &mut self.cmd)
    }
}

impl RosMessage for JointSingleCommand {
    const ROS_TYPE: &'static str = "interbotix_xs_msgs/msg/JointSingleCommand";
    const DDS_TYPE: &'static str = "interbotix_xs_msgs::msg::dds_::JointSingleCommand_";
    const TYPE_HASH: &'static str = "RIHS01_ed9575e22584aa1f25c9e13a546641d38066caa37454ced810f165d66d842e4d";

    fn encode(&self, out: &mut Vec<u8>) -> Result<(), CodecError> {
        let mut w = CdrWriter::new(out, Self::ROS_TYPE);
        w.string("name", &self.name);
        w.f32(self.cmd);
        w.finish()
    }

    fn decode_into(&mut self, bytes: &[u8]) -> Result<(), CodecError> {
        let mut r = CdrReader::new(bytes, Self::ROS_TYPE)?;
        r.string_into("name", &mut self.name)?;
        self.cmd = r.f32("cmd")?;
        Ok(())
    }
}

/// `std_msgs/msg/String`: our status/heartbeat topic (see docs/PROTOCOL.md).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct StringMsg {
    pub data: String,
}

/// `std_msgs/msg/Bool`: the operator enable/disable input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BoolMsg {
    pub data: bool,
}

impl RosMessage for StringMsg {
    const ROS_TYPE: &'static str = "std_msgs/msg/String";
    const DDS_TYPE: &'static str = "std_msgs::msg::dds_::String_";
    const TYPE_HASH: &'static str = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18";

    fn encode(&self, out: &mut Vec<u8>) -> Result<(), CodecError> {
        let mut w = CdrWriter::new(out, Self::ROS_TYPE);
        w.string("data", &self.data);
        w.finish()
    }

    fn decode_into(&mut self, bytes: &[u8]) -> Result<(), CodecError> {
        let mut r = CdrReader::new(bytes, Self::ROS_TYPE)?;
        r.string_into("data", &mut self.data)
    }
}

impl RosMessage for BoolMsg {
    const ROS_TYPE: &'static str = "std_msgs/msg/Bool";
    const DDS_TYPE: &'static str = "std_msgs::msg::dds_::Bool_";
    const TYPE_HASH: &'static str = "RIHS01_feb91e995ff9ebd09c0cb3d2aed18b11077585839fb5db80193b62d74528f6c9";

    fn encode(&self, out: &mut Vec<u8>) -> Result<(), CodecError> {
        let mut w = CdrWriter::new(out, Self::ROS_TYPE);
        w.bool(self.data);
        w.finish()
    }

    fn decode_into(&mut self, bytes: &[u8]) -> Result<(), CodecError> {
        let mut r = CdrReader::new(bytes, Self::ROS_TYPE)?;
        self.data = r.bool("data")?;
        Ok(())
    }
}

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
