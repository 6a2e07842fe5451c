//! rmw_zenoh graph tokens: how the bridge shows up in `ros2 node list` and `ros2 topic list`.
//!
//! What it is for: rmw_zenoh builds the ROS graph from Zenoh liveliness tokens, one per node and
//! one per publisher or subscription (rmw_zenoh `docs/design.md`, "Graph Cache"; the key layout
//! is in `shared/reference/messaging-data-stack.md` A.4):
//!
//! ```text
//! @ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/<enclave>/<namespace>/<node>
//! @ros2_lv/<domain>/<zid>/<node id>/<entity id>/MP|MS/<enclave>/<namespace>/<node>/<topic>/<DDS type>/<type hash>/<qos>
//! ```
//!
//! Names are mangled (`/` becomes `%`, an empty enclave or the root namespace is `%`); the QoS
//! string is rmw_zenoh's compact form, here the default (`::,10:,:,:,,`: reliable, volatile, keep
//! last 10). A token lives as long as its [`GraphTokens`], so a process that exits or dies leaves
//! the graph by itself (Zenoh retracts the tokens of a closed session).
//!
//! Data flows without these tokens (rmw_zenoh matches on data keys); they only make the bridge
//! visible to ROS tools and let `ros2 topic pub` see a matched subscriber. Only for
//! `key_style = "rmw_zenoh"`.
//!
//! What it must never do: declare a token on a key outside `@ros2_lv/`, or a token for a topic
//! whose data key the bridge does not use (the topic names pass the same check as data keys).

use zenoh::Wait;

use super::zenoh_io::{Keys, ZenohError};
use crate::codecs::{KeyError, RosMessage, TypeHashMode, rmw_zenoh_key};

/// rmw_zenoh's compact QoS string for the default profile (reliable, volatile, keep last 10).
pub const DEFAULT_QOS: &str = "::,10:,:,:,,";

/// The bridge's ROS node name.
pub const NODE_NAME: &str = "flowactor_bridge";

/// A publisher (`MP`) or a subscription (`MS`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EndpointKind {
    Publisher,
    Subscription,
}

impl EndpointKind {
    fn code(self) -> &'static str {
        match self {
            EndpointKind::Publisher => "MP",
            EndpointKind::Subscription => "MS",
        }
    }
}

/// One endpoint of the node: a topic and its message type.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Endpoint {
    pub kind: EndpointKind,
    pub topic: String,
    pub dds_type: &'static str,
    /// What the type-hash position says for the configured distribution.
    pub type_hash: &'static str,
}

impl Endpoint {
    /// `topic` carrying `M`, with the hash the ROS 2 distribution `hash` uses (`Any` is not a
    /// distribution: it reads as Humble's).
    pub fn of<M: RosMessage>(kind: EndpointKind, topic: &str, hash: TypeHashMode) -> Result<Self, KeyError> {
        // The same name check as the data key.
        rmw_zenoh_key::<M>(0, topic, TypeHashMode::Humble)?;
        let type_hash = match hash {
            TypeHashMode::Jazzy => M::TYPE_HASH,
            TypeHashMode::Humble | TypeHashMode::Any => "TypeHashNotSupported",
        };
        Ok(Self { kind, topic: topic.to_owned(), dds_type: M::DDS_TYPE, type_hash })
    }
}

/// A ROS name in a token: `/` to `%`; empty is `%`.
pub fn mangle(name: &str) -> String {
    if name.is_empty() { "%".to_owned() } else { name.replace('/', "%") }
}

/// Who the node is in the graph.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeIdentity {
    pub domain: u32,
    /// The Zenoh session id (as `ZenohId`'s `Display` writes it).
    pub zid: String,
    pub node_id: u32,
    pub namespace: String,
    pub name: String,
}

impl NodeIdentity {
    fn prefix(&self, entity: u32, kind: &str) -> String {
        format!(
            "@ros2_lv/{}/{}/{}/{entity}/{kind}/%/{}/{}",
            self.domain,
            self.zid,
            self.node_id,
            mangle(if self.namespace == "/" { "" } else { &self.namespace }),
            self.name
        )
    }

    /// The node's token key.
    pub fn node_key(&self) -> String {
        self.prefix(self.node_id, "NN")
    }

    /// An endpoint's token key; `entity` is unique within the node.
    pub fn endpoint_key(&self, entity: u32, e: &Endpoint) -> String {
        format!(
            "{}/{}/{}/{}/{DEFAULT_QOS}",
            self.prefix(entity, e.kind.code()),
            mangle(&e.topic),
            e.dds_type,
            e.type_hash
        )
    }
}

/// The node's live tokens; dropping it removes the node from the graph.
#[derive(Debug, Default)]
pub struct GraphTokens {
    keys: Vec<String>,
    _tokens: Vec<zenoh::liveliness::LivelinessToken>,
}

impl GraphTokens {
    /// Declares the node token and one token per endpoint (entity ids 1, 2, ... in order).
    pub fn declare(session: &zenoh::Session, keys: &Keys, endpoints: &[Endpoint]) -> Result<Self, ZenohError> {
        let node = NodeIdentity {
            domain: keys.domain,
            zid: session.zid().to_string(),
            node_id: 0,
            namespace: String::new(),
            name: NODE_NAME.to_owned(),
        };
        let mut all = vec![node.node_key()];
        all.extend(endpoints.iter().zip(1u32..).map(|(e, id)| node.endpoint_key(id, e)));
        let mut tokens = Vec::with_capacity(all.len());
        for key in &all {
            let token = session
                .liveliness()
                .declare_token(key.clone())
                .wait()
                .map_err(|e| ZenohError::Declare { key: key.clone(), reason: e.to_string() })?;
            tokens.push(token);
        }
        Ok(Self { keys: all, _tokens: tokens })
    }

    /// The declared token keys (node first).
    pub fn keys(&self) -> &[String] {
        &self.keys
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codecs::{JointGroupCommand, JointState};

    #[test]
    fn token_keys_follow_the_rmw_zenoh_layout() {
        let node = NodeIdentity {
            domain: 0,
            zid: "aaf1bb2e9d7f5c3a".into(),
            node_id: 0,
            namespace: String::new(),
            name: NODE_NAME.into(),
        };
        assert_eq!(node.node_key(), "@ros2_lv/0/aaf1bb2e9d7f5c3a/0/0/NN/%/%/flowactor_bridge");
        let sub =
            Endpoint::of::<JointState>(EndpointKind::Subscription, "/follower_left/joint_states", TypeHashMode::Humble)
                .unwrap();
        assert_eq!(
            node.endpoint_key(3, &sub),
            "@ros2_lv/0/aaf1bb2e9d7f5c3a/0/3/MS/%/%/flowactor_bridge/%follower_left%joint_states/\
             sensor_msgs::msg::dds_::JointState_/TypeHashNotSupported/::,10:,:,:,,"
        );
        let publ = Endpoint::of::<JointGroupCommand>(
            EndpointKind::Publisher,
            "/follower_left/commands/joint_group",
            TypeHashMode::Jazzy,
        )
        .unwrap();
        assert!(node.endpoint_key(4, &publ).contains(
            "/4/MP/%/%/flowactor_bridge/%follower_left%commands%joint_group/\
             interbotix_xs_msgs::msg::dds_::JointGroupCommand_/RIHS01_"
        ));
        assert!(Endpoint::of::<JointState>(EndpointKind::Publisher, "/bad*topic", TypeHashMode::Humble).is_err());
    }
}
