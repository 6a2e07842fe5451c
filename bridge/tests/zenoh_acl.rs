#![allow(clippy::unwrap_used)]
//! Access control on the robot's Zenoh network, configured the way a user configures it: the robot
//! file's `[transport.zenoh] config` names a Zenoh configuration file with user-password
//! authentication and a default-deny access-control list. An authenticated operator may enable
//! motion and command the arms; an authenticated observer may only watch the status; a peer
//! without credentials gets nothing through. Everything on 127.0.0.1, multicast scouting off.

use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use flowactor_bridge::codecs::{BoolMsg, JointGroupCommand, RosMessage, StringMsg, TypeHashMode};
use flowactor_bridge::transport::robot_io::{ENABLE_TOPIC, STATUS_TOPIC};
use flowactor_bridge::transport::zenoh_io::{Keys, open_session};
use flowactor_runtime::config::robot::{KeyStyle, TransportConfig, ZenohConfig, ZenohMode};
use zenoh::Wait;

const COMMANDS: &str = "/follower_left/commands/joint_group";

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

/// The robot side: the bridge's enable subscription and a driver's command subscription, behind
/// the access-control list of `configs/zenoh/robot-session.json5` (its dictionary swapped for
/// this test's).
fn robot_config(dir: &Path) -> std::path::PathBuf {
    let users = dir.join("users.txt");
    std::fs::write(&users, "operator:operator-secret\nobserver:observer-secret\n").unwrap();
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
    let path = dir.join(format!("{user}.json5"));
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

/// The operator's puts on every key arrive (retried until its session is up, at most 10 s), and
/// nothing else had arrived before or with them.
fn only_the_operator_gets_through(operator: &zenoh::Session, keys: &[&str], received: &Received) {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let got = received.lock().unwrap().clone();
        if keys.iter().all(|k| got.iter().any(|(key, p)| key == k && p == b"operator")) {
            break;
        }
        assert!(Instant::now() < deadline, "the operator's puts never arrived: {got:?}");
        for k in keys {
            operator.put(*k, "operator").wait().unwrap();
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let got = received.lock().unwrap().clone();
    let others: Vec<_> = got.iter().filter(|(_, p)| p != b"operator").collect();
    assert!(others.is_empty(), "a peer without rights got through: {others:?}");
}

#[test]
fn only_the_operator_can_enable_motion_or_command_the_arms() {
    let dir = std::env::temp_dir().join(format!("flowactor-acl-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let port = free_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let (enable, commands, status) =
        (key::<BoolMsg>(ENABLE_TOPIC), key::<JointGroupCommand>(COMMANDS), key::<StringMsg>(STATUS_TOPIC));

    let robot = open_session(&zenoh_cfg(vec![ep.clone()], vec![], Some(&robot_config(&dir)))).unwrap();
    let received: Received = Arc::default();
    let _e = subscribe(&robot, &enable, &received);
    let _c = subscribe(&robot, &commands, &received);
    let robot_status = robot.declare_publisher(status.clone()).wait().unwrap();

    let connect = |user: Option<(&str, &str)>| {
        let file = user.map(|(u, p)| peer_config(&dir, u, p));
        open_session(&zenoh_cfg(vec![], vec![ep.clone()], file.as_deref()))
    };
    let observer = connect(Some(("observer", "observer-secret"))).unwrap();
    let observed: Received = Arc::default();
    let _s = subscribe(&observer, &status, &observed);
    // The observer's link is up once the status reaches it (its subscription was let in).
    let deadline = Instant::now() + Duration::from_secs(10);
    while observed.lock().unwrap().is_empty() {
        assert!(Instant::now() < deadline, "the observer never received the status: it may watch");
        robot_status.put("state=hold").wait().unwrap();
        std::thread::sleep(Duration::from_millis(20));
    }
    // Then it tries to enable motion and to command an arm, for a second.
    for _ in 0..50 {
        observer.put(&enable, "observer").wait().unwrap();
        observer.put(&commands, "observer").wait().unwrap();
        std::thread::sleep(Duration::from_millis(20));
    }
    // A peer without credentials does not get a session with the robot at all, or nothing through.
    if let Ok(intruder) = connect(None) {
        for _ in 0..25 {
            intruder.put(&enable, "intruder").wait().unwrap();
            intruder.put(&commands, "intruder").wait().unwrap();
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    // A peer whose password is wrong, likewise.
    if let Ok(impostor) = connect(Some(("operator", "guess"))) {
        for _ in 0..25 {
            impostor.put(&enable, "impostor").wait().unwrap();
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    // The operator gets through, on both keys.
    let operator = connect(Some(("operator", "operator-secret"))).unwrap();
    only_the_operator_gets_through(&operator, &[&enable, &commands], &received);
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
fn with_tls_only_certificates_of_the_robots_ca_and_the_operators_name_move_the_arms() {
    let dir = std::env::temp_dir().join(format!("flowactor-acl-tls-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    certificates(&dir, "robot-ca", &["robot", "operator", "observer"]);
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
    only_the_operator_gets_through(&operator, &[&enable, &commands], &received);
    std::fs::remove_dir_all(&dir).ok();
}
