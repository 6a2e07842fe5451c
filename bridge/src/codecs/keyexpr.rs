//! Zenoh key expressions for ROS 2 topics.
//!
//! - rmw_zenoh: `<domain>/<topic without leading '/'>/<DDS type name>/<type hash>`, e.g.
//!   `0/follower_left/joint_states/sensor_msgs::msg::dds_::JointState_/TypeHashNotSupported` on
//!   Humble, `.../RIHS01_a13e...` on Jazzy and later (REP-2011 hashes; a Humble and a Jazzy node
//!   never match, rmw_zenoh #569). A subscriber may put `*` in the hash position to accept both.
//! - zenoh-bridge-ros2dds: the topic name without its leading `/`, nothing else.
//!
//! Source: `shared/reference/messaging-data-stack.md` A.4 and `aloha-and-anchors.md` 7.4.
//! Must never build a key from a name that is not a valid absolute ROS topic: a stray `*`, `$`,
//! `#` or `?` would turn a publisher's key into a wildcard or an invalid key expression.

use super::RosMessage;

/// What goes in the type-hash position of an rmw_zenoh key.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TypeHashMode {
    /// ROS 2 Humble: the literal `TypeHashNotSupported`.
    Humble,
    /// ROS 2 Jazzy and later: the type's `RIHS01_<sha256>` hash.
    Jazzy,
    /// `*`: subscribers only, matches both.
    Any,
}

/// A topic or type name that cannot become a key expression.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum KeyError {
    #[error("topic `{topic}` {reason}")]
    BadTopic { topic: String, reason: &'static str },
    #[error("ROS type `{ros_type}` is not of the form `package/msg/Type`")]
    BadType { ros_type: String },
}

/// Checks an absolute ROS 2 topic name: `/` then `/`-separated tokens of ASCII letters, digits
/// and underscores, none empty and none starting with a digit (ROS 2 name rules).
fn check_topic(topic: &str) -> Result<&str, KeyError> {
    let bad = |reason| Err(KeyError::BadTopic { topic: topic.to_owned(), reason });
    let Some(rest) = topic.strip_prefix('/') else {
        return bad("must be absolute (start with `/`)");
    };
    if rest.is_empty() {
        return bad("has no name after `/`");
    }
    for token in rest.split('/') {
        if token.is_empty() {
            return bad("has an empty token (`//` or a trailing `/`)");
        }
        if token.starts_with(|c: char| c.is_ascii_digit()) {
            return bad("has a token starting with a digit");
        }
        if !token.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
            return bad("may only contain ASCII letters, digits, `_` and `/`");
        }
    }
    Ok(rest)
}

/// `pkg/msg/Type` -> `pkg::msg::dds_::Type_`.
pub fn dds_type_name(ros_type: &str) -> Result<String, KeyError> {
    let bad = || KeyError::BadType { ros_type: ros_type.to_owned() };
    let mut parts = ros_type.split('/');
    let (Some(pkg), Some(kind), Some(name), None) = (parts.next(), parts.next(), parts.next(), parts.next()) else {
        return Err(bad());
    };
    let ident = |s: &str| !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
    if !(ident(pkg) && ident(kind) && ident(name)) {
        return Err(bad());
    }
    Ok(format!("{pkg}::{kind}::dds_::{name}_"))
}

/// The rmw_zenoh data key of `topic` carrying `M` in ROS domain `domain`.
pub fn rmw_zenoh_key<M: RosMessage>(domain: u32, topic: &str, mode: TypeHashMode) -> Result<String, KeyError> {
    let name = check_topic(topic)?;
    let hash = match mode {
        TypeHashMode::Humble => "TypeHashNotSupported",
        TypeHashMode::Jazzy => M::TYPE_HASH,
        TypeHashMode::Any => "*",
    };
    Ok(format!("{domain}/{name}/{}/{hash}", M::DDS_TYPE))
}

/// The zenoh-bridge-ros2dds key of `topic` (no domain, type or hash).
pub fn ros2dds_key(topic: &str) -> Result<String, KeyError> {
    check_topic(topic).map(str::to_owned)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codecs::{CameraInfo, Image, JointGroupCommand, JointSingleCommand, JointState};

    #[test]
    fn keys_follow_the_design_doc_example() {
        let k = rmw_zenoh_key::<JointState>(0, "/robot/joint_states", TypeHashMode::Jazzy).unwrap();
        assert_eq!(
            k,
            "0/robot/joint_states/sensor_msgs::msg::dds_::JointState_/\
             RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
        );
        let k =
            rmw_zenoh_key::<JointGroupCommand>(3, "/follower_left/commands/joint_group", TypeHashMode::Humble).unwrap();
        assert_eq!(
            k,
            "3/follower_left/commands/joint_group/interbotix_xs_msgs::msg::dds_::JointGroupCommand_/TypeHashNotSupported"
        );
        let k = rmw_zenoh_key::<Image>(0, "/cam_high/camera/color/image_rect_raw", TypeHashMode::Any).unwrap();
        assert_eq!(k, "0/cam_high/camera/color/image_rect_raw/sensor_msgs::msg::dds_::Image_/*");
        assert_eq!(ros2dds_key("/follower_right/joint_states").unwrap(), "follower_right/joint_states");
    }

    #[test]
    fn dds_names_agree_with_the_constants() {
        fn check<M: RosMessage>() {
            assert_eq!(dds_type_name(M::ROS_TYPE).unwrap(), M::DDS_TYPE);
        }
        check::<JointState>();
        check::<Image>();
        check::<CameraInfo>();
        check::<JointGroupCommand>();
        check::<JointSingleCommand>();
    }

    #[test]
    fn bad_topics_are_refused_with_a_reason() {
        for t in ["relative", "/", "/a//b", "/a/", "/a/*", "/a/$b", "/9lives", "/a b", "/a/**"] {
            let err = ros2dds_key(t).unwrap_err();
            assert!(matches!(&err, KeyError::BadTopic { topic, .. } if topic == t), "{t}: {err}");
        }
        assert!(dds_type_name("sensor_msgs/JointState").is_err());
        assert!(dds_type_name("a/msg/b/c").is_err());
    }
}
