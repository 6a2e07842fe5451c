#![allow(clippy::unwrap_used)]
//! Access control on the robot's Zenoh network, configured the way a user configures it: the node
//! that guards it (a listening bridge, or rmw_zenohd as a router) starts from
//! `configs/zenoh/robot-session.json5`: user-password authentication (or mutual TLS) and a
//! default-deny, least-privilege access-control list. Each role may publish only its own keys:
//! the operator the enable, the bridge the commands and status, a driver joint states and
//! images; an observer nothing. Every refused peer is first shown to be connected (it receives,
//! or its allowed keys arrive), so the refusal is the list's; a peer without credentials gets
//! nothing through. Everything on 127.0.0.1, multicast scouting off.

use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use flowactor_bridge::codecs::{BoolMsg, JointGroupCommand, JointState, RosMessage, StringMsg, TypeHashMode};
use flowactor_bridge::transport::robot_io::{ENABLE_TOPIC, STATUS_TOPIC};
use flowactor_bridge::transport::zenoh_io::{Keys, open_session};
use flowactor_runtime::config::robot::{KeyStyle, TransportConfig, ZenohConfig, ZenohMode};
use zenoh::Wait;

const COMMANDS: &str = "/follower_left/commands/joint_group";
const JOINT_STATES: &str = "/follower_left/joint_states";

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn key<M: RosMessage>(topic: &str) -> String {
    let t = TransportConfig {
        key_style: KeyStyle::RmwZenoh,
        ros_domain_id: 0,
        zenoh: zenoh_cfg(vec![], vec![], None),
        shared_memory_frames: false,
    };
    Keys::new(&t, TypeHashMode::Jazzy).publish::<M>(topic).unwrap()
}

fn zenoh_cfg(listen: Vec<String>, connect: Vec<String>, config: Option<&Path>) -> ZenohConfig {
    ZenohConfig {
        mode: ZenohMode::Peer,
        connect,
        listen,
        multicast_scouting: false,
        shared_memory: false,
        config: config.map(Path::to_path_buf),
    }
}

/// `configs/zenoh/robot-session.json5` with its dictionary swapped for this test's.
fn robot_config(dir: &Path) -> std::path::PathBuf {
    let users = dir.join("users.txt");
    std::fs::write(
        &users,
        "operator:operator-secret\nbridge:bridge-secret\ndriver:driver-secret\nobserver:observer-secret\n",
    )
    .unwrap();
    let example =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/zenoh/robot-session.json5"))
            .unwrap();
    assert!(example.contains("/etc/flowactor/zenoh-users.txt"), "the example names its dictionary");
    let text = example.replace("/etc/flowactor/zenoh-users.txt", users.to_str().unwrap());
    let path = dir.join("robot-session.json5");
    std::fs::write(&path, text).unwrap();
    path
}

fn peer_config(dir: &Path, user: &str, password: &str) -> std::path::PathBuf {
    let path = dir.join(format!("{user}-{password}.json5"));
    std::fs::write(
        &path,
        format!("{{ transport: {{ auth: {{ usrpwd: {{ user: {user:?}, password: {password:?} }} }} }} }}"),
    )
    .unwrap();
    path
}

type Received = Arc<Mutex<Vec<(String, Vec<u8>)>>>;

fn subscribe(session: &zenoh::Session, key: &str, into: &Received) -> zenoh::pubsub::Subscriber<()> {
    let into = into.clone();
    session
        .declare_subscriber(key)
        .callback(move |s| {
            into.lock().unwrap().push((s.key_expr().to_string(), s.payload().to_bytes().to_vec()));
        })
        .wait()
        .unwrap()
}

/// `session` puts `label` on `denied` then `allowed`, over and over, until each allowed key has
/// arrived (at most 10 s: it is connected and let through); none of the denied did, though each
/// was sent before an allowed one on the same link.
fn allowed_only(session: &zenoh::Session, label: &str, allowed: &[&str], denied: &[&str], received: &Received) {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let got = received.lock().unwrap().clone();
        if allowed.iter().all(|k| got.iter().any(|(key, p)| key == k && p == label.as_bytes())) {
            break;
        }
        assert!(Instant::now() < deadline, "{label}'s allowed puts never arrived: {got:?}");
        for k in denied.iter().chain(allowed) {
            session.put(*k, label).wait().unwrap();
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(100));
    let got = received.lock().unwrap().clone();
    let through: Vec<_> = got.iter().filter(|(k, p)| p == label.as_bytes() && denied.contains(&k.as_str())).collect();
    assert!(through.is_empty(), "{label} got through where it has no right: {through:?}");
}

/// Puts `label` on every key for a second; nothing of it may arrive.
fn nothing_through(session: &zenoh::Session, label: &str, keys: &[&str], received: &Received) {
    for _ in 0..50 {
        for k in keys {
            session.put(*k, label).wait().unwrap();
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let got = received.lock().unwrap().clone();
    assert!(got.iter().all(|(_, p)| p != label.as_bytes()), "{label} got through: {got:?}");
}

#[test]
fn each_role_publishes_only_its_own_keys_on_a_listening_bridge() {
    let dir = std::env::temp_dir().join(format!("flowactor-acl-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let port = free_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let (enable, commands, status, states) = (
        key::<BoolMsg>(ENABLE_TOPIC),
        key::<JointGroupCommand>(COMMANDS),
        key::<StringMsg>(STATUS_TOPIC),
        key::<JointState>(JOINT_STATES),
    );
    let all = [enable.as_str(), commands.as_str(), states.as_str()];

    let robot = open_session(&zenoh_cfg(vec![ep.clone()], vec![], Some(&robot_config(&dir)))).unwrap();
    let received: Received = Arc::default();
    let _subs: Vec<_> = all.iter().map(|k| subscribe(&robot, k, &received)).collect();
    let robot_status = robot.declare_publisher(status.clone()).wait().unwrap();

    let connect = |user: Option<(&str, &str)>| {
        let file = user.map(|(u, p)| peer_config(&dir, u, p));
        open_session(&zenoh_cfg(vec![], vec![ep.clone()], file.as_deref()))
    };
    // The observer is connected: the status reaches it. Then every put it makes is dropped.
    let observer = connect(Some(("observer", "observer-secret"))).unwrap();
    let observed: Received = Arc::default();
    let _s = subscribe(&observer, &status, &observed);
    let deadline = Instant::now() + Duration::from_secs(10);
    while observed.lock().unwrap().is_empty() {
        assert!(Instant::now() < deadline, "the observer never received the status: it may watch");
        robot_status.put("state=hold").wait().unwrap();
        std::thread::sleep(Duration::from_millis(20));
    }
    nothing_through(&observer, "observer", &all, &received);
    // Without credentials, or with a wrong password: no session, or nothing through.
    if let Ok(intruder) = connect(None) {
        nothing_through(&intruder, "intruder", &all, &received);
    }
    if let Ok(impostor) = connect(Some(("operator", "guess"))) {
        nothing_through(&impostor, "impostor", &all, &received);
    }
    // Each role: its own key arrives, the others' do not.
    let operator = connect(Some(("operator", "operator-secret"))).unwrap();
    allowed_only(&operator, "operator", &[&enable], &[&commands, &states], &received);
    let bridge = connect(Some(("bridge", "bridge-secret"))).unwrap();
    allowed_only(&bridge, "bridge", &[&commands], &[&enable, &states], &received);
    let driver = connect(Some(("driver", "driver-secret"))).unwrap();
    allowed_only(&driver, "driver", &[&states], &[&enable, &commands], &received);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_bridge_as_a_client_of_a_locked_router_commands_the_arms_and_the_operator_cannot() {
    let dir = std::env::temp_dir().join(format!("flowactor-acl-router-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let port = free_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let (enable, commands) = (key::<BoolMsg>(ENABLE_TOPIC), key::<JointGroupCommand>(COMMANDS));
    // rmw_zenohd's part, as the example says: the file with `mode: "router"` and a listener.
    let mut c = zenoh::Config::from_file(robot_config(&dir)).unwrap();
    c.insert_json5("mode", "\"router\"").unwrap();
    c.insert_json5("listen/endpoints", &format!("[{ep:?}]")).unwrap();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    let _router = zenoh::open(c).wait().unwrap();
    let client = |user: &str, password: &str| {
        let file = peer_config(&dir, user, password);
        let mut z = zenoh_cfg(vec![], vec![ep.clone()], Some(&file));
        z.mode = ZenohMode::Client;
        open_session(&z).unwrap()
    };
    // A driver (client) takes the commands; the bridge (client) takes the enable.
    let driver = client("driver", "driver-secret");
    let at_driver: Received = Arc::default();
    let _d = subscribe(&driver, &commands, &at_driver);
    let bridge = client("bridge", "bridge-secret");
    let at_bridge: Received = Arc::default();
    let _b = subscribe(&bridge, &enable, &at_bridge);
    let operator = client("operator", "operator-secret");
    // The operator's enable reaches the bridge (connected, allowed); its commands never reach the
    // driver, while the bridge's do.
    allowed_only(&operator, "operator", &[&enable], &[], &at_bridge);
    nothing_through(&operator, "operator", &[&commands], &at_driver);
    allowed_only(&bridge, "bridge", &[&commands], &[], &at_driver);
    std::fs::remove_dir_all(&dir).ok();
}

/// Runs openssl (Debian's, on every machine of this project) with `args` in `dir`.
fn openssl(dir: &Path, args: &[&str]) {
    let out = std::process::Command::new("openssl").current_dir(dir).args(args).output().unwrap();
    assert!(out.status.success(), "openssl {args:?}: {}", String::from_utf8_lossy(&out.stderr));
}

/// A CA in `dir/<ca>.pem` and, for each name, a certificate it signed (`<name>-cert.pem`,
/// `<name>-key.pem`) with that common name, valid for 127.0.0.1.
fn certificates(dir: &Path, ca: &str, names: &[&str]) {
    let ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"];
    let (ca_pem, ca_key) = (format!("{ca}.pem"), format!("{ca}-key.pem"));
    let subject = format!("/CN={ca}");
    let mut args = vec!["req", "-x509", "-days", "1", "-subj", &subject, "-keyout", &ca_key, "-out", &ca_pem];
    args.extend(ec);
    openssl(dir, &args);
    std::fs::write(dir.join("san.ext"), "subjectAltName=IP:127.0.0.1\n").unwrap();
    for name in names {
        let (key, csr, cert, subject) =
            (format!("{name}-key.pem"), format!("{name}.csr"), format!("{name}-cert.pem"), format!("/CN={name}"));
        let mut args = vec!["req", "-subj", &subject, "-keyout", &key, "-out", &csr];
        args.extend(ec);
        openssl(dir, &args);
        openssl(
            dir,
            &[
                "x509",
                "-req",
                "-in",
                &csr,
                "-CA",
                &ca_pem,
                "-CAkey",
                &ca_key,
                "-CAcreateserial",
                "-days",
                "1",
                "-extfile",
                "san.ext",
                "-out",
                &cert,
            ],
        );
    }
}

#[test]
fn with_mutual_tls_each_certificate_name_publishes_only_its_roles_keys() {
    let dir = std::env::temp_dir().join(format!("flowactor-acl-tls-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    certificates(&dir, "robot-ca", &["robot", "operator", "observer", "bridge"]);
    let rogue = dir.join("rogue");
    std::fs::create_dir_all(&rogue).unwrap();
    certificates(&rogue, "rogue-ca", &["operator"]);
    let d = |f: &str| dir.join(f).to_str().unwrap().to_string();
    let port = free_port();
    let ep = format!("tls/127.0.0.1:{port}");
    let (enable, commands) = (key::<BoolMsg>(ENABLE_TOPIC), key::<JointGroupCommand>(COMMANDS));

    // The robot's node: mutual TLS, and the example's rules with subjects by certificate name.
    let example =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/zenoh/robot-session.json5"))
            .unwrap();
    let rules_start = example.find("access_control").unwrap();
    let acl = example[rules_start..].replace("usernames", "cert_common_names");
    let robot_file = dir.join("robot-tls.json5");
    std::fs::write(
        &robot_file,
        format!(
            "{{ transport: {{ link: {{ tls: {{ root_ca_certificate: {:?}, listen_private_key: {:?}, \
             listen_certificate: {:?}, enable_mtls: true }} }} }},\n{acl}",
            d("robot-ca.pem"),
            d("robot-key.pem"),
            d("robot-cert.pem")
        ),
    )
    .unwrap();
    let robot = open_session(&zenoh_cfg(vec![ep.clone()], vec![], Some(&robot_file))).unwrap();
    let received: Received = Arc::default();
    let _e = subscribe(&robot, &enable, &received);
    let _c = subscribe(&robot, &commands, &received);

    let connect = |ca: String, key: String, cert: String, name: &str| {
        let file = dir.join(format!("{name}-session.json5"));
        std::fs::write(
            &file,
            format!(
                "{{ transport: {{ link: {{ tls: {{ root_ca_certificate: {ca:?}, connect_private_key: {key:?}, \
                 connect_certificate: {cert:?}, enable_mtls: true }} }} }} }}"
            ),
        )
        .unwrap();
        open_session(&zenoh_cfg(vec![], vec![ep.clone()], Some(&file)))
    };
    let tries = |session: &zenoh::Session, payload: &str| {
        for _ in 0..40 {
            session.put(&enable, payload).wait().unwrap();
            session.put(&commands, payload).wait().unwrap();
            std::thread::sleep(Duration::from_millis(25));
        }
    };
    // Same CA, observer's name: authenticated, no rights.
    let observer = connect(d("robot-ca.pem"), d("observer-key.pem"), d("observer-cert.pem"), "observer").unwrap();
    tries(&observer, "observer");
    // The operator's name on a certificate of another CA: no session, or nothing through.
    let r = |f: &str| rogue.join(f).to_str().unwrap().to_string();
    if let Ok(s) = connect(d("robot-ca.pem"), r("operator-key.pem"), r("operator-cert.pem"), "rogue") {
        tries(&s, "rogue");
    }
    let operator = connect(d("robot-ca.pem"), d("operator-key.pem"), d("operator-cert.pem"), "operator").unwrap();
    allowed_only(&operator, "operator", &[&enable], &[&commands], &received);
    let bridge = connect(d("robot-ca.pem"), d("bridge-key.pem"), d("bridge-cert.pem"), "bridge").unwrap();
    allowed_only(&bridge, "bridge", &[&commands], &[&enable], &received);
    let got = received.lock().unwrap().clone();
    assert!(got.iter().all(|(_, p)| p != b"observer" && p != b"rogue"), "a peer without rights got through: {got:?}");
    std::fs::remove_dir_all(&dir).ok();
}
