#![allow(clippy::unwrap_used)]
//! Zenoh round trips between two processes on 127.0.0.1, multicast scouting off.
//!
//! The test process is the bridge; a child (this test binary re-executed with
//! `FLOWACTOR_ZENOH_CHILD` set, running only `zenoh_child_process`) is a driver stand-in: it
//! publishes a joint state for every joint-group command it receives, with the command's values
//! as positions. Each round trip checks the CDR payload, the key style and the attachment.

mod support;

use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use flowactor_bridge::clock::{Clock, MonotonicClock};
use flowactor_bridge::codecs::{JointGroupCommand, JointState, TypeHashMode};
use flowactor_bridge::transport::zenoh_io::{
    Delivery, Keys, LatestSubscriber, RosPublisher, open_session, session_config,
};
use flowactor_runtime::config::robot::{KeyStyle, ZenohConfig, ZenohMode};

const ROUNDS: usize = 20;
const STATES: &str = "/follower_left/joint_states";
const COMMANDS: &str = "/follower_left/commands/joint_group";

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn keys(style: KeyStyle) -> Keys {
    Keys { style, domain: 0, hash: TypeHashMode::Jazzy }
}

fn style_from(s: &str) -> KeyStyle {
    if s == "ros2dds" { KeyStyle::Ros2dds } else { KeyStyle::RmwZenoh }
}

fn wait_for(what: &str, timeout: Duration, mut ok: impl FnMut() -> bool) {
    let start = Instant::now();
    while !ok() {
        assert!(start.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// The driver stand-in. Does nothing unless started by `round_trip`.
#[test]
fn zenoh_child_process() {
    let Ok(port) = std::env::var("FLOWACTOR_ZENOH_CHILD") else { return };
    let style = style_from(&std::env::var("FLOWACTOR_ZENOH_STYLE").unwrap());
    let z = ZenohConfig {
        mode: ZenohMode::Peer,
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        listen: vec![],
        multicast_scouting: false,
        shared_memory: false,
        config: None,
    };
    let session = open_session(&z).unwrap();
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
    let commands = LatestSubscriber::<JointGroupCommand>::declare(&session, &keys(style), COMMANDS, clock).unwrap();
    let mut states = RosPublisher::<JointState>::declare(&session, &keys(style), STATES, 1, Delivery::Block).unwrap();
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut seen = 0;
    let mut echoed = 0;
    while echoed < ROUNDS && Instant::now() < deadline {
        if let Some((seq, cmd)) = commands.latest().read_if_newer(seen, |r| r.message.cmd.clone()) {
            seen = seq;
            let msg = JointState {
                name: vec!["waist".into()],
                position: cmd.iter().map(|&x| f64::from(x)).collect(),
                ..JointState::default()
            };
            states.publish(&msg, 1_700_000_000_000_000_000).unwrap();
            echoed += 1;
        } else {
            std::thread::sleep(Duration::from_micros(200));
        }
    }
    assert_eq!(echoed, ROUNDS, "child echoed every command");
    // Let the last sample leave before the session closes.
    std::thread::sleep(Duration::from_millis(200));
}

fn round_trip(style: &str) {
    let port = free_port();
    let z = ZenohConfig {
        mode: ZenohMode::Peer,
        connect: vec![],
        listen: vec![format!("tcp/127.0.0.1:{port}")],
        multicast_scouting: false,
        shared_memory: false,
        config: None,
    };
    let session = open_session(&z).unwrap();
    let k = keys(style_from(style));
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
    let states = LatestSubscriber::<JointState>::declare(&session, &k, STATES, clock.clone()).unwrap();
    let mut commands = RosPublisher::<JointGroupCommand>::declare(&session, &k, COMMANDS, 7, Delivery::Block).unwrap();
    match style {
        "ros2dds" => assert_eq!(commands.key(), "follower_left/commands/joint_group"),
        _ => assert!(commands.key().starts_with(
            "0/follower_left/commands/joint_group/interbotix_xs_msgs::msg::dds_::JointGroupCommand_/RIHS01_"
        )),
    }
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "zenoh_child_process", "--nocapture", "--test-threads=1"])
        .env("FLOWACTOR_ZENOH_CHILD", port.to_string())
        .env("FLOWACTOR_ZENOH_STYLE", style)
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    wait_for("the child's subscriber", Duration::from_secs(15), || commands.has_subscribers());
    let mut seen = 0;
    let mut rtts = Vec::new();
    for i in 1..=ROUNDS {
        let value = i as f32 * 0.01;
        let sent = Instant::now();
        commands.publish(&JointGroupCommand { name: "arm".into(), cmd: vec![value; 6] }, 0).unwrap();
        let mut got = None;
        wait_for("the echo", Duration::from_secs(5), || {
            if let Some((seq, r)) = states.latest().read_if_newer(seen, |r| r.clone()) {
                seen = seq;
                if (r.message.position[0] - f64::from(value)).abs() < 1e-7 {
                    got = Some(r);
                }
            }
            got.is_some()
        });
        rtts.push(sent.elapsed());
        let r = got.unwrap();
        assert_eq!(r.message.position.len(), 6);
        assert_eq!(r.message.name, ["waist"]);
        match style {
            "ros2dds" => assert!(r.attachment.is_none(), "plain keys carry no attachment"),
            _ => {
                let a = r.attachment.expect("rmw_zenoh samples carry the 33-byte attachment");
                assert_eq!(a.source_timestamp_ns, 1_700_000_000_000_000_000);
                assert_eq!(a.sequence_number, i as i64, "per-publisher sequence from 1");
                assert_eq!(&a.gid[12..], &1u32.to_le_bytes());
            }
        }
    }
    assert!(child.wait().unwrap().success(), "child failed");
    assert_eq!(states.stats().decode_errors.load(std::sync::atomic::Ordering::Relaxed), 0);
    rtts.sort();
    eprintln!("zenoh {style} round trip p50 {:?}, max {:?}", rtts[ROUNDS / 2], rtts[ROUNDS - 1]);
}

#[test]
fn rmw_zenoh_round_trip_between_two_processes() {
    round_trip("rmw_zenoh");
}

#[test]
fn ros2dds_round_trip_between_two_processes() {
    round_trip("ros2dds");
}

#[test]
fn session_config_is_exactly_the_robot_file() {
    let z = ZenohConfig {
        mode: ZenohMode::Peer,
        connect: vec![],
        listen: vec![],
        multicast_scouting: false,
        shared_memory: false,
        config: None,
    };
    let c = session_config(&z).unwrap();
    assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
    assert_eq!(c.get_json("mode").unwrap(), "\"peer\"");
    // No listen endpoint configured means none, not Zenoh's default of every interface.
    assert_eq!(c.get_json("listen/endpoints").unwrap().replace(' ', ""), "[]");
    let robot = support::sim_robot();
    let c = session_config(&robot.transport.zenoh).unwrap();
    assert!(c.get_json("listen/endpoints").unwrap().contains("tcp/127.0.0.1:0"));
    let bad = ZenohConfig {
        mode: ZenohMode::Client,
        connect: vec!["not an endpoint".into()],
        listen: vec![],
        multicast_scouting: false,
        shared_memory: false,
        config: None,
    };
    let err = session_config(&bad).map(|_| ()).unwrap_err().to_string();
    assert!(err.contains("connect/endpoints"), "{err}");
}

#[test]
fn attachment_bytes_equal_zenoh_ext_serialization() {
    use flowactor_bridge::codecs::Attachment;
    // rmw_zenoh builds its attachment with zenoh-ext's serializer from (i64, i64, [u8; 16]).
    for (seq, ts, gid) in [(1i64, 0x0102_0304_0506_0708i64, [0xabu8; 16]), (i64::MAX, -1, [0; 16])] {
        let ours = Attachment { sequence_number: seq, source_timestamp_ns: ts, gid }.encode();
        let theirs = zenoh_ext::z_serialize(&(seq, ts, gid));
        assert_eq!(theirs.to_bytes().as_ref(), &ours[..]);
        let back: (i64, i64, [u8; 16]) = zenoh_ext::z_deserialize(&zenoh::bytes::ZBytes::from(ours.to_vec())).unwrap();
        assert_eq!(back, (seq, ts, gid));
    }
}
