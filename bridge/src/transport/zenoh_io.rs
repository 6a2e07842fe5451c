//! Zenoh sessions, publishers and subscribers for the ROS 2 topics of the robot file.
//!
//! What it is for: one helper ([`session_config`]) that turns the robot file's
//! `[transport.zenoh]` into a Zenoh config, so every session the bridge opens (and every test) is
//! configured the same way: the mode from the file (`peer`, the embedded default, needs no
//! router), exactly the configured `connect` and `listen` endpoints (an empty `listen` list means
//! no listener, not Zenoh's default of every interface), multicast scouting only when the file
//! asks for it; TLS, authentication and access control from the Zenoh configuration file it
//! names (`config`), which the session starts from; Zenoh's shared memory with peers on this host
//! unless the file turns it off. On top: typed publishers ([`RosPublisher`]) that CDR-encode with the existing
//! codecs, key the topic in the configured style and add the rmw_zenoh attachment, and
//! newest-only subscribers ([`LatestSubscriber`]) that decode on Zenoh's thread into a
//! [`Latest`] slot and count what they overwrite unread and what they cannot decode.
//!
//! A driver topic has one publisher. With [`Pinning::First`] (rmw_zenoh keys, which carry the
//! publisher's GID in the attachment) a subscription believes the first publisher it hears and
//! drops every sample from another GID, without an attachment, or whose sequence number does not
//! increase (a replay), counting them and the time of the last one ([`SubscriberStats::foreign`],
//! `foreign_at`) so the control loop holds with `second_publisher`. When the pinned publisher has
//! been silent for [`REPIN_AFTER`] (a driver restarted with a new GID), the next one is pinned,
//! and that too counts as foreign once: the operator enables again to accept it.
//!
//! Secure by default ([`require_secure`]): a session the network can reach (client mode, whose
//! router is what the network reaches; or any endpoint beyond loopback) is refused unless the
//! robot file names a Zenoh `config` that turns on access control, authentication or TLS, or the
//! caller says `--insecure` (and then says so at every start and on the status line).
//!
//! What it must never do: open a session with Zenoh's defaults (multicast on, listening on
//! `[::]`), drop a command silently (command publishers use blocking congestion control), or
//! panic in a Zenoh callback on bytes from the network.

use std::marker::PhantomData;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use flowactor_runtime::config::robot::{KeyStyle, TransportConfig, ZenohConfig, ZenohMode};
use zenoh::Wait;
use zenoh::qos::{CongestionControl, Priority};

use crate::clock::{Clock, Nanos};
use crate::codecs::{Attachment, CodecError, KeyError, RosMessage, TypeHashMode, rmw_zenoh_key, ros2dds_key};
use crate::handoff::Latest;

/// A Zenoh operation that failed, naming what it was for.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ZenohError {
    #[error("zenoh config `{key}` = {value}: {reason}")]
    Config { key: &'static str, value: String, reason: String },
    #[error("{}: zenoh configuration: {reason}", .path.display())]
    ConfigFile { path: std::path::PathBuf, reason: String },
    #[error("zenoh session could not be opened: {0}")]
    Open(String),
    #[error(
        "zenoh shared memory is on (`transport.zenoh.shared_memory`), but this process may lock only {locked_mib} MiB of memory (RLIMIT_MEMLOCK) and Zenoh locks every segment it maps ({needed_mib} MiB for its own pool and three peers'): a peer's images would be dropped unseen. Raise the limit (`ulimit -l unlimited`, systemd `LimitMEMLOCK=infinity`, docker `--ulimit memlock=-1`) or turn shared_memory off"
    )]
    MemoryLock { locked_mib: u64, needed_mib: u64 },
    #[error(
        "the robot file's Zenoh session can be reached from the network ({why}) and names no access-control config. Give `[transport.zenoh] config` a Zenoh file with access control, user/password or TLS (configs/zenoh/bridge-session.json5; docs/PROTOCOL.md has the router's matching file), or pass --insecure to go on without (a warning at every start, `security=off` on the status)"
    )]
    Insecure { why: String },
    #[error("{}: names no access control, authentication or TLS (`access_control.enabled`, `transport.auth.usrpwd.user`, `transport.link.tls`), so it does not secure a session the network can reach ({why})", .path.display())]
    ConfigNotSecure { path: std::path::PathBuf, why: String },
    #[error("zenoh: declaring `{key}` failed: {reason}")]
    Declare { key: String, reason: String },
    #[error("zenoh: publishing on `{key}` failed: {reason}")]
    Put { key: String, reason: String },
    #[error(transparent)]
    Key(#[from] KeyError),
    #[error(transparent)]
    Codec(#[from] CodecError),
}

fn json_list(items: &[String]) -> String {
    let quoted: Vec<String> = items.iter().map(|s| format!("{s:?}")).collect();
    format!("[{}]", quoted.join(","))
}

/// The Zenoh config for the robot file's `[transport.zenoh]`.
pub fn session_config(z: &ZenohConfig) -> Result<zenoh::Config, ZenohError> {
    let mut c = match &z.config {
        Some(path) => zenoh::Config::from_file(path)
            .map_err(|e| ZenohError::ConfigFile { path: path.clone(), reason: e.to_string() })?,
        None => zenoh::Config::default(),
    };
    let mode = match z.mode {
        ZenohMode::Peer => "\"peer\"",
        ZenohMode::Client => "\"client\"",
    };
    let mut entries: Vec<(&'static str, String)> = vec![
        ("mode", mode.to_owned()),
        ("scouting/multicast/enabled", z.multicast_scouting.to_string()),
        ("transport/shared_memory/enabled", z.shared_memory.to_string()),
    ];
    // Without a file the endpoints are exactly the robot file's (none means none); with one, the
    // file's stand unless the robot file (or --connect / --listen) names others.
    if z.config.is_none() || !z.connect.is_empty() {
        entries.push(("connect/endpoints", json_list(&z.connect)));
    }
    if z.config.is_none() || !z.listen.is_empty() {
        entries.push(("listen/endpoints", json_list(&z.listen)));
    }
    for (key, value) in entries {
        c.insert_json5(key, &value).map_err(|e| ZenohError::Config { key, value, reason: e.to_string() })?;
    }
    Ok(c)
}

/// Whether an endpoint (`tcp/127.0.0.1:7447`, `udp/[::1]:7447`, `unixsock-stream/...`) stays on
/// this computer.
fn is_local_endpoint(endpoint: &str) -> bool {
    let Some((proto, rest)) = endpoint.split_once('/') else { return false };
    if proto == "unixsock-stream" {
        return true;
    }
    // Drop `#` metadata and `?` options, then the port.
    let addr = rest.split(['#', '?']).next().unwrap_or(rest);
    let host = match addr.rsplit_once(':') {
        Some((h, _)) => h,
        None => addr,
    };
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host == "localhost" || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

/// Why a session for `z` can be reached from beyond this computer (`None`: it cannot).
pub fn network_exposure(z: &ZenohConfig) -> Option<String> {
    if z.mode == ZenohMode::Client {
        return Some(
            "`mode = \"client\"` joins a router, and the router is what the network reaches (rmw_zenohd listens on every interface unless its own config says otherwise)"
                .to_owned(),
        );
    }
    if z.multicast_scouting {
        return Some("multicast scouting is on".to_owned());
    }
    z.connect
        .iter()
        .chain(&z.listen)
        .find(|e| !is_local_endpoint(e))
        .map(|e| format!("endpoint `{e}` is not on loopback"))
}

/// How a session is protected, from [`require_secure`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Security {
    /// Nothing beyond this computer can reach it.
    LocalOnly,
    /// Reachable, with the access control, authentication or TLS of the named Zenoh file.
    Secured,
    /// Reachable and unprotected, as `--insecure` asked: the reason, for the warning.
    Insecure(String),
}

/// Refuses a session the network can reach without protection, unless `insecure`.
pub fn require_secure(z: &ZenohConfig, insecure: bool) -> Result<Security, ZenohError> {
    let Some(why) = network_exposure(z) else { return Ok(Security::LocalOnly) };
    match &z.config {
        Some(path) => {
            let c = zenoh::Config::from_file(path)
                .map_err(|e| ZenohError::ConfigFile { path: path.clone(), reason: e.to_string() })?;
            let set = |key: &str| c.get_json(key).ok().is_some_and(|v| v != "null" && v != "false" && v != "\"\"");
            let secured = c.get_json("access_control/enabled").ok().as_deref() == Some("true")
                || set("transport/auth/usrpwd/user")
                || set("transport/link/tls/root_ca_certificate");
            match (secured, insecure) {
                (true, _) => Ok(Security::Secured),
                (false, true) => Ok(Security::Insecure(why)),
                (false, false) => Err(ZenohError::ConfigNotSecure { path: path.clone(), why }),
            }
        }
        None if insecure => Ok(Security::Insecure(why)),
        None => Err(ZenohError::Insecure { why }),
    }
}

/// Opens a session for the robot file's `[transport.zenoh]`; with shared memory on, only if this
/// process can lock the segments Zenoh maps ([`shared_memory_lock_check`]).
pub fn open_session(z: &ZenohConfig) -> Result<zenoh::Session, ZenohError> {
    if z.shared_memory {
        shared_memory_lock_check(memory_lock_limit(), can_lock_without_limit())?;
    }
    zenoh::open(session_config(z)?).wait().map_err(|e| ZenohError::Open(e.to_string()))
}

/// Zenoh's shared-memory pool per session (its default `transport_optimization/pool_size`).
const SHM_POOL_BYTES: u64 = 16 << 20;
/// Segments a bridge session maps: its own pool and three drivers' (a camera node each).
const SHM_SEGMENTS: u64 = 4;

/// Zenoh 1.10 `mlock`s every shared-memory segment it creates or attaches, and a segment it
/// cannot lock is not read: the samples in it are lost without an error (zenoh issues 2478,
/// 2788). So a session with shared memory opens only where the locks will succeed: a limit of
/// `locked` bytes (`None`: unlimited) at least the pools it will map, or the right to lock
/// without limit (CAP_IPC_LOCK, which root has).
pub(crate) fn shared_memory_lock_check(locked: Option<u64>, unlimited_right: bool) -> Result<(), ZenohError> {
    let needed = SHM_POOL_BYTES * SHM_SEGMENTS;
    match locked {
        Some(l) if l < needed && !unlimited_right => {
            Err(ZenohError::MemoryLock { locked_mib: l >> 20, needed_mib: needed >> 20 })
        }
        _ => Ok(()),
    }
}

/// This process's soft RLIMIT_MEMLOCK in bytes, `None` when unlimited (or unknown: Zenoh then
/// reports for itself).
fn memory_lock_limit() -> Option<u64> {
    let mut r = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: getrlimit writes one `rlimit` through a valid pointer to a local.
    let ok = unsafe { libc::getrlimit(libc::RLIMIT_MEMLOCK, &mut r) } == 0;
    (ok && r.rlim_cur != libc::RLIM_INFINITY).then_some(r.rlim_cur)
}

/// Whether this process holds CAP_IPC_LOCK (bit 14 of the effective set in /proc/self/status).
fn can_lock_without_limit() -> bool {
    const CAP_IPC_LOCK: u32 = 14;
    std::fs::read_to_string("/proc/self/status").ok().is_some_and(|s| {
        s.lines()
            .find_map(|l| l.strip_prefix("CapEff:"))
            .and_then(|v| u64::from_str_radix(v.trim(), 16).ok())
            .is_some_and(|caps| caps & (1 << CAP_IPC_LOCK) != 0)
    })
}

/// How topic names become keys for this robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Keys {
    pub style: KeyStyle,
    pub domain: u32,
    /// The ROS 2 distribution's hash mode for keys we publish (subscriptions accept both).
    pub hash: TypeHashMode,
}

impl Keys {
    pub fn new(t: &TransportConfig, hash: TypeHashMode) -> Self {
        Self { style: t.key_style, domain: t.ros_domain_id, hash }
    }

    /// The key we publish `M` on.
    pub fn publish<M: RosMessage>(&self, topic: &str) -> Result<String, KeyError> {
        match self.style {
            KeyStyle::RmwZenoh => rmw_zenoh_key::<M>(self.domain, topic, self.hash),
            KeyStyle::Ros2dds => ros2dds_key(topic),
        }
    }

    /// The key we subscribe to `M` on: in rmw_zenoh style any type hash, so a Humble and a Jazzy
    /// driver are both heard.
    pub fn subscribe<M: RosMessage>(&self, topic: &str) -> Result<String, KeyError> {
        match self.style {
            KeyStyle::RmwZenoh => rmw_zenoh_key::<M>(self.domain, topic, TypeHashMode::Any),
            KeyStyle::Ros2dds => ros2dds_key(topic),
        }
    }
}

/// How a publisher treats a full transmit queue.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Delivery {
    /// Wait for room: joint commands, whose loss would leave an arm on an old goal.
    Block,
    /// Drop: status and other best-effort data that must not stall the control loop.
    Drop,
}

/// A typed publisher on one topic.
pub struct RosPublisher<M> {
    publisher: zenoh::pubsub::Publisher<'static>,
    key: String,
    attach: bool,
    sequence: i64,
    gid: [u8; 16],
    encoded_len: usize,
    _message: PhantomData<fn(&M)>,
}

impl<M> std::fmt::Debug for RosPublisher<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RosPublisher").field("key", &self.key).field("sequence", &self.sequence).finish()
    }
}

/// A GID unique to (session, `entity`): the session id's first 12 bytes, then `entity`.
fn gid(session: &zenoh::Session, entity: u32) -> [u8; 16] {
    let mut g = session.zid().to_le_bytes();
    g[12..].copy_from_slice(&entity.to_le_bytes());
    g
}

impl<M: RosMessage> RosPublisher<M> {
    /// Declares a publisher of `M` on `topic`. `entity` distinguishes publishers of one session
    /// in the attachment's GID.
    pub fn declare(
        session: &zenoh::Session,
        keys: &Keys,
        topic: &str,
        entity: u32,
        delivery: Delivery,
    ) -> Result<Self, ZenohError> {
        let key = keys.publish::<M>(topic)?;
        let (cc, priority) = match delivery {
            Delivery::Block => (CongestionControl::Block, Priority::RealTime),
            Delivery::Drop => (CongestionControl::Drop, Priority::Data),
        };
        let publisher = session
            .declare_publisher(key.clone())
            .congestion_control(cc)
            .priority(priority)
            // Commands are small and latency-critical: do not wait to batch them.
            .express(true)
            .wait()
            .map_err(|e| ZenohError::Declare { key: key.clone(), reason: e.to_string() })?;
        Ok(Self {
            publisher,
            key,
            attach: keys.style == KeyStyle::RmwZenoh,
            sequence: 0,
            gid: gid(session, entity),
            encoded_len: 64,
            _message: PhantomData,
        })
    }

    /// The key expression published on.
    pub fn key(&self) -> &str {
        &self.key
    }

    /// Whether a subscriber matches (for waiting out discovery before the first sample).
    pub fn has_subscribers(&self) -> bool {
        self.publisher.matching_status().wait().map(|m| m.matching()).unwrap_or(false)
    }

    /// Encodes and publishes `msg`; `source_time_ns` (Unix epoch) goes into the attachment.
    pub fn publish(&mut self, msg: &M, source_time_ns: i64) -> Result<(), ZenohError> {
        // Zenoh takes ownership of the payload, so each sample needs its own buffer; sizing it
        // from the last one avoids regrowth.
        let mut buf = Vec::with_capacity(self.encoded_len);
        msg.encode(&mut buf)?;
        self.encoded_len = buf.len();
        self.sequence += 1;
        let put = self.publisher.put(buf);
        let put = if self.attach {
            let a = Attachment { sequence_number: self.sequence, source_timestamp_ns: source_time_ns, gid: self.gid };
            put.attachment(a.encode().to_vec())
        } else {
            put
        };
        put.wait().map_err(|e| ZenohError::Put { key: self.key.clone(), reason: e.to_string() })
    }
}

/// A decoded sample and when it arrived.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Received<M> {
    pub message: M,
    /// Bridge time of arrival.
    pub received: Nanos,
    /// The rmw_zenoh attachment, when the sample had a valid one.
    pub attachment: Option<Attachment>,
}

/// Which publishers a subscription believes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pinning {
    /// Every sample (keys without attachments, data no one acts on).
    Any,
    /// Only the first publisher's samples, in increasing sequence (driver topics and the enable).
    First,
}

/// How long a pinned publisher must be silent before another may take its place (nanoseconds).
pub const REPIN_AFTER: Nanos = 1_000_000_000;

/// The pinned publisher of one subscription (on Zenoh's callback thread only).
#[derive(Debug, Clone, Copy)]
struct Pin {
    gid: [u8; 16],
    sequence: i64,
    source_time: i64,
    heard: Nanos,
}

/// Whether a sample from `a` at `now` is the pinned publisher's next one, pinning it when there
/// is none yet (or the pinned one fell silent). `Err(true)`: drop it as foreign; a re-pin is
/// accepted but reported as foreign too (`Ok(true)`).
fn admit(pin: &mut Option<Pin>, a: Option<&Attachment>, now: Nanos) -> Result<bool, ()> {
    let Some(a) = a else { return Err(()) };
    let next = Pin { gid: a.gid, sequence: a.sequence_number, source_time: a.source_timestamp_ns, heard: now };
    match pin {
        Some(p) if p.gid == a.gid => {
            if a.sequence_number <= p.sequence || a.source_timestamp_ns < p.source_time {
                return Err(());
            }
            *p = next;
            Ok(false)
        }
        Some(p) if now.saturating_sub(p.heard) > REPIN_AFTER => {
            *p = next;
            Ok(true)
        }
        Some(_) => Err(()),
        None => {
            *pin = Some(next);
            Ok(false)
        }
    }
}

/// Counters of one subscription.
#[derive(Debug, Default)]
pub struct SubscriberStats {
    /// Samples whose payload did not decode as the topic's type.
    pub decode_errors: AtomicU64,
    /// Samples received.
    pub received: AtomicU64,
    /// Of those, samples whose payload arrived in Zenoh's shared memory (a peer on this host
    /// with shared memory on): read in place, never copied off the socket.
    pub shared_memory: AtomicU64,
    /// With [`Pinning::First`]: samples from a publisher other than the pinned one, without an
    /// attachment, or out of sequence (dropped), and re-pins.
    pub foreign: AtomicU64,
    /// Bridge time of the last of them (0: none).
    pub foreign_at: AtomicU64,
    /// The GID of the last foreign publisher (its first 8 bytes, little endian), for reports.
    pub foreign_gid: AtomicU64,
}

impl SubscriberStats {
    /// Whether a foreign sample arrived after `since` (bridge time).
    pub fn foreign_since(&self, since: Nanos) -> bool {
        let at = self.foreign_at.load(Ordering::Acquire);
        at != 0 && at > since
    }
}

/// A subscription that keeps only the newest decoded sample.
pub struct LatestSubscriber<M> {
    _subscriber: zenoh::pubsub::Subscriber<()>,
    key: String,
    latest: Arc<Latest<Received<M>>>,
    stats: Arc<SubscriberStats>,
}

impl<M> std::fmt::Debug for LatestSubscriber<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LatestSubscriber").field("key", &self.key).finish_non_exhaustive()
    }
}

impl<M: RosMessage + Send + Sync + 'static> LatestSubscriber<M> {
    /// Subscribes to `topic`; arrival times come from `clock`.
    pub fn declare(
        session: &zenoh::Session,
        keys: &Keys,
        topic: &str,
        clock: Arc<dyn Clock>,
    ) -> Result<Self, ZenohError> {
        Self::declare_pinned(session, keys, topic, clock, Pinning::Any)
    }

    /// As [`declare`](Self::declare), believing only the publishers `pinning` says. Pinning needs
    /// the rmw_zenoh attachment: with ros2dds keys every sample is believed.
    pub fn declare_pinned(
        session: &zenoh::Session,
        keys: &Keys,
        topic: &str,
        clock: Arc<dyn Clock>,
        pinning: Pinning,
    ) -> Result<Self, ZenohError> {
        let key = keys.subscribe::<M>(topic)?;
        let pinning = if keys.style == KeyStyle::RmwZenoh { pinning } else { Pinning::Any };
        let mut pin: Option<Pin> = None;
        let latest = Arc::new(Latest::<Received<M>>::new());
        let stats = Arc::new(SubscriberStats::default());
        let (slot, counters) = (latest.clone(), stats.clone());
        // The previous sample's buffers, reused for the next decode: no allocation once warm.
        let mut spare: Option<Received<M>> = None;
        let subscriber = session
            .declare_subscriber(key.clone())
            .callback_mut(move |sample: zenoh::sample::Sample| {
                let received = clock.now();
                counters.received.fetch_add(1, Ordering::Relaxed);
                if sample.payload().as_shm().is_some() {
                    counters.shared_memory.fetch_add(1, Ordering::Relaxed);
                }
                let attachment = sample.attachment().and_then(|a| Attachment::decode(&a.to_bytes()).ok());
                if pinning == Pinning::First {
                    let foreign = |gid: Option<[u8; 16]>| {
                        counters.foreign.fetch_add(1, Ordering::Relaxed);
                        let mut g = [0u8; 8];
                        g.copy_from_slice(&gid.unwrap_or_default()[..8]);
                        counters.foreign_gid.store(u64::from_le_bytes(g), Ordering::Relaxed);
                        counters.foreign_at.store(received.max(1), Ordering::Release);
                    };
                    match admit(&mut pin, attachment.as_ref(), received) {
                        Ok(false) => {}
                        Ok(true) => foreign(attachment.map(|a| a.gid)),
                        Err(()) => {
                            foreign(attachment.map(|a| a.gid));
                            return;
                        }
                    }
                }
                let mut r = spare.take().unwrap_or_default();
                let payload = sample.payload().to_bytes();
                if r.message.decode_into(&payload).is_err() {
                    counters.decode_errors.fetch_add(1, Ordering::Relaxed);
                    spare = Some(r);
                    return;
                }
                r.received = received;
                r.attachment = attachment;
                spare = slot.write(r);
            })
            .wait()
            .map_err(|e| ZenohError::Declare { key: key.clone(), reason: e.to_string() })?;
        Ok(Self { _subscriber: subscriber, key, latest, stats })
    }
}

impl<M> LatestSubscriber<M> {
    /// The key expression subscribed to.
    pub fn key(&self) -> &str {
        &self.key
    }

    /// The slot the newest sample lands in.
    pub fn latest(&self) -> &Arc<Latest<Received<M>>> {
        &self.latest
    }

    /// Samples overwritten before they were read.
    pub fn dropped(&self) -> u64 {
        self.latest.dropped()
    }

    pub fn stats(&self) -> &SubscriberStats {
        &self.stats
    }
}

#[cfg(test)]
mod tests {
    use super::{Attachment, REPIN_AFTER, Security, ZenohError, admit, require_secure, shared_memory_lock_check};
    use flowactor_runtime::config::robot::{ZenohConfig, ZenohMode};

    fn zenoh(mode: ZenohMode, connect: &[&str], listen: &[&str]) -> ZenohConfig {
        ZenohConfig {
            mode,
            connect: connect.iter().map(|s| s.to_string()).collect(),
            listen: listen.iter().map(|s| s.to_string()).collect(),
            multicast_scouting: false,
            shared_memory: false,
            config: None,
        }
    }

    #[test]
    fn a_session_the_network_can_reach_needs_access_control_or_insecure() {
        let sim = zenoh(ZenohMode::Peer, &[], &["tcp/127.0.0.1:0"]);
        assert_eq!(require_secure(&sim, false).unwrap(), Security::LocalOnly);
        let v6 = zenoh(ZenohMode::Peer, &["tcp/[::1]:7447", "unixsock-stream//tmp/z.sock"], &["udp/localhost:7000"]);
        assert_eq!(require_secure(&v6, false).unwrap(), Security::LocalOnly);
        for (z, what) in [
            (zenoh(ZenohMode::Client, &["tcp/127.0.0.1:7447"], &[]), "joins a router"),
            (zenoh(ZenohMode::Peer, &[], &["tcp/0.0.0.0:7447"]), "`tcp/0.0.0.0:7447` is not on loopback"),
            (zenoh(ZenohMode::Peer, &["tcp/192.168.1.20:7447"], &[]), "`tcp/192.168.1.20:7447`"),
        ] {
            let msg = require_secure(&z, false).unwrap_err().to_string();
            assert!(msg.contains(what) && msg.contains("--insecure") && msg.contains("config"), "{msg}");
            assert!(matches!(require_secure(&z, true).unwrap(), Security::Insecure(w) if w.contains(what)));
        }
    }

    #[test]
    fn a_named_config_must_secure_the_session() {
        let dir = std::env::temp_dir().join(format!("flowactor-zenoh-secure-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let open = dir.join("open.json5");
        std::fs::write(&open, "{ scouting: { multicast: { enabled: false } } }").unwrap();
        let locked = dir.join("locked.json5");
        std::fs::write(&locked, "{ transport: { auth: { usrpwd: { user: \"robot\", password: \"x\" } } } }").unwrap();
        let mut z = zenoh(ZenohMode::Client, &["tcp/127.0.0.1:7447"], &[]);
        z.config = Some(open.clone());
        let msg = require_secure(&z, false).unwrap_err().to_string();
        assert!(msg.contains("open.json5") && msg.contains("access control"), "{msg}");
        z.config = Some(locked);
        assert_eq!(require_secure(&z, false).unwrap(), Security::Secured);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_pinned_subscription_believes_only_its_first_publisher_in_increasing_sequence() {
        let a = |gid: u8, seq: i64, t: i64| Attachment { sequence_number: seq, source_timestamp_ns: t, gid: [gid; 16] };
        let mut pin = None;
        assert_eq!(admit(&mut pin, Some(&a(1, 1, 10)), 100), Ok(false), "the first is pinned");
        assert_eq!(admit(&mut pin, Some(&a(1, 2, 20)), 200), Ok(false));
        assert_eq!(admit(&mut pin, Some(&a(2, 9, 30)), 300), Err(()), "another GID");
        assert_eq!(admit(&mut pin, None, 300), Err(()), "no attachment");
        assert_eq!(admit(&mut pin, Some(&a(1, 2, 20)), 400), Err(()), "a replay of the last sample");
        assert_eq!(admit(&mut pin, Some(&a(1, 3, 19)), 400), Err(()), "source time going back");
        assert_eq!(admit(&mut pin, Some(&a(1, 3, 40)), 500), Ok(false), "the pinned one goes on");
        // The pinned publisher falls silent (a driver restarted): the next is pinned, reported.
        let later = 500 + REPIN_AFTER + 1;
        assert_eq!(admit(&mut pin, Some(&a(3, 1, 50)), later), Ok(true));
        assert_eq!(admit(&mut pin, Some(&a(3, 2, 60)), later + 1), Ok(false));
        assert_eq!(admit(&mut pin, Some(&a(1, 4, 70)), later + 2), Err(()), "the old one is foreign now");
    }

    #[test]
    fn shared_memory_needs_room_to_lock_the_segments_or_the_right_to() {
        let err = shared_memory_lock_check(Some(8 << 20), false).unwrap_err();
        assert!(matches!(err, ZenohError::MemoryLock { locked_mib: 8, needed_mib: 64 }), "{err}");
        let msg = err.to_string();
        assert!(msg.contains("RLIMIT_MEMLOCK") && msg.contains("ulimit -l") && msg.contains("shared_memory"), "{msg}");
        assert!(shared_memory_lock_check(Some(8 << 20), true).is_ok(), "CAP_IPC_LOCK locks without limit");
        assert!(shared_memory_lock_check(Some(64 << 20), false).is_ok());
        assert!(shared_memory_lock_check(None, false).is_ok(), "unlimited");
    }
}
