#![allow(clippy::unwrap_used)]
//! `flowactor enable` in a pseudo-terminal, as an operator runs it, drives `flowactor run` with the
//! committed policy on the simulated ALOHA in real time: while it runs the bridge leaves its hold
//! and the followers move; one key and the bridge holds, with `enable_released`, within 100 ms
//! of the key (a timing bound, measured from this process: key written to the hold's status line
//! received); the console exits, says why, and gives the terminal its settings back.
//!
//! Needs the simulator's Python environment (`sim/setup.sh`; `.ci/run` creates it): without it
//! the test fails and says so.

mod support;

use std::io::{Read, Write};
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use flowactor_bridge::codecs::{JointGroupCommand, StringMsg, TypeHashMode};
use flowactor_bridge::transport::robot_io::STATUS_TOPIC;
use flowactor_bridge::transport::zenoh_io::Keys;
use support::{Killed, collect, free_port, root, session, sim_python, sim_robot};

/// A pseudo-terminal: (master, slave).
fn openpty() -> (OwnedFd, OwnedFd) {
    let (mut master, mut slave) = (-1, -1);
    // SAFETY: both out-pointers are valid; name, termios and window size may be null.
    let r = unsafe { libc::openpty(&mut master, &mut slave, std::ptr::null_mut(), std::ptr::null(), std::ptr::null()) };
    assert_eq!(r, 0, "openpty: {}", std::io::Error::last_os_error());
    // SAFETY: openpty returned two new descriptors that nothing else owns.
    unsafe { (OwnedFd::from_raw_fd(master), OwnedFd::from_raw_fd(slave)) }
}

fn local_flags(fd: &OwnedFd) -> libc::tcflag_t {
    // SAFETY: an all-zero termios is a valid value; tcgetattr fills it from a valid descriptor.
    let mut t: libc::termios = unsafe { std::mem::zeroed() };
    // SAFETY: `fd` is an open terminal descriptor and `t` is writable.
    assert_eq!(unsafe { libc::tcgetattr(fd.as_raw_fd(), &mut t) }, 0);
    t.c_lflag
}

type Statuses = Arc<Mutex<Vec<(Instant, String)>>>;
/// The left arm's joint commands, when each arrived.
type Commands = Arc<Mutex<Vec<(Instant, Vec<f32>)>>>;

fn first_after(statuses: &Statuses, after: Instant, f: impl Fn(&str) -> bool) -> Option<(Instant, String)> {
    statuses.lock().unwrap().iter().find(|(t, s)| *t >= after && f(s)).cloned()
}

#[test]
fn enable_in_a_terminal_drives_the_sim_in_real_time_and_one_key_holds_within_100_ms() {
    let robot = sim_robot();
    let (sim_port, run_port) = (free_port(), free_port());
    let (sim_ep, run_ep) = (format!("tcp/127.0.0.1:{sim_port}"), format!("tcp/127.0.0.1:{run_port}"));
    let _sim = Killed(
        Command::new(sim_python())
            .args(["-m", "flowactor_sim", "--realtime", "--task", "transfer_cube", "--seed", "2000"])
            .args(["--width", "128", "--height", "128", "--camera-hz", "10", "--listen", &sim_ep])
            .current_dir(root().join("sim"))
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap(),
    );
    let _run = Killed(
        Command::new(env!("CARGO_BIN_EXE_flowactor"))
            .args(["run", "--robot"])
            .arg(root().join("configs/aloha-sim.toml"))
            .args(["--connect", &sim_ep, "--listen", &run_ep, "--model"])
            .arg(root().join("assets/sim/compact-128"))
            .args(["--instruction", flowactor_sim::instruction("transfer_cube").unwrap()])
            .args(["--seconds", "90", "--threads", "1", "--alignment-ms", "300"])
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap(),
    );
    let observer = session(None, Some(run_port));
    let keys = Keys::new(&robot.transport, TypeHashMode::Humble);
    let statuses: Statuses = Arc::default();
    let commands: Commands = Arc::default();
    let _subs = [
        collect(&observer, &keys, STATUS_TOPIC, &statuses, |m: StringMsg| (Instant::now(), m.data)),
        collect(&observer, &keys, &robot.arms[0].topics.joint_group, &commands, |m: JointGroupCommand| {
            (Instant::now(), m.cmd)
        }),
    ];
    let wait = |what: &str, limit: Duration, done: &dyn Fn() -> bool| {
        let deadline = Instant::now() + limit;
        while !done() {
            assert!(Instant::now() < deadline, "{what} within {limit:?}");
            std::thread::sleep(Duration::from_millis(20));
        }
    };
    // The bridge is up and holding for the operator before the console starts.
    wait("a status line saying operator_disabled", Duration::from_secs(60), &|| {
        statuses.lock().unwrap().iter().any(|(_, s)| s.contains("operator_disabled"))
    });

    let (master, slave) = openpty();
    let mut console = Killed(
        Command::new(env!("CARGO_BIN_EXE_flowactor"))
            .args(["enable", "--robot"])
            .arg(root().join("configs/aloha-sim.toml"))
            .args(["--connect", &run_ep])
            .stdin(Stdio::from(slave.try_clone().unwrap()))
            .stdout(Stdio::from(slave.try_clone().unwrap()))
            .stderr(Stdio::from(slave.try_clone().unwrap()))
            .spawn()
            .unwrap(),
    );
    // What the console writes, drained so that it never blocks on a full terminal.
    let screen = Arc::new(Mutex::new(Vec::<u8>::new()));
    let mut reader = std::fs::File::from(master.try_clone().unwrap());
    let drained = {
        let screen = screen.clone();
        std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            while let Ok(n) = reader.read(&mut buf) {
                if n == 0 {
                    break;
                }
                screen.lock().unwrap().extend_from_slice(&buf[..n]);
            }
        })
    };
    let text = || String::from_utf8_lossy(&screen.lock().unwrap()).into_owned();

    // Enabled: the loop runs (50 status lines saying so, a second of ticks) and the policy's
    // commands move the left arm (a held arm's command does not change).
    let enabled_at = Instant::now();
    wait("a second of state=run after the console started", Duration::from_secs(60), &|| {
        statuses.lock().unwrap().iter().filter(|(t, s)| *t >= enabled_at && s.contains("state=run")).count() >= 50
    });
    let moved = |since: Instant| {
        let c = commands.lock().unwrap();
        let mut after = c.iter().filter(|(t, _)| *t >= since).map(|(_, q)| q);
        let Some(first) = after.next() else { return 0.0 };
        after.map(|q| q.iter().zip(first).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max)).fold(0.0, f32::max)
    };
    assert!(moved(enabled_at) > 0.02, "the policy moved the left arm while enabled: {} rad", moved(enabled_at));
    assert!(text().contains("the arms may move"), "the console says it is enabled: {}", text());

    // One key: the bridge holds, released.
    let mut keyboard = std::fs::File::from(master);
    let key_at = Instant::now();
    keyboard.write_all(b"q").unwrap();
    wait("a hold after the key", Duration::from_secs(5), &|| {
        first_after(&statuses, key_at, |s| s.contains("state=hold")).is_some()
    });
    let (held_at, line) = first_after(&statuses, key_at, |s| s.contains("state=hold")).unwrap();
    let latency = held_at - key_at;
    eprintln!("key to hold: {:.1} ms ({line})", latency.as_secs_f64() * 1e3);
    assert!(
        line.contains("enable_released") || line.contains("enable_expired"),
        "the hold names the released switch: {line}"
    );
    assert!(latency <= Duration::from_millis(100), "the bridge held {latency:?} after the key: {line}");
    // And stays held: no `true` follows, and the held arm's command stands still.
    std::thread::sleep(Duration::from_millis(500));
    let later = statuses.lock().unwrap().iter().filter(|(t, s)| *t > held_at && s.contains("state=run")).count();
    assert_eq!(later, 0, "the bridge ran again after the key");
    // (From 100 ms on: a command of the last running tick may still be on its way.)
    let settled = held_at + Duration::from_millis(100);
    assert!(moved(settled) < 1e-6, "a held arm's command moved {} rad", moved(settled));

    let deadline = Instant::now() + Duration::from_secs(5);
    let status = loop {
        if let Some(s) = console.0.try_wait().unwrap() {
            break s;
        }
        assert!(Instant::now() < deadline, "the console did not exit after the key: {}", text());
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "the console exited with {status:?}: {}", text());
    let flags = local_flags(&slave);
    assert!(flags & libc::ICANON != 0 && flags & libc::ECHO != 0, "the terminal is out of raw mode again");
    drop(slave);
    drained.join().unwrap();
    let out = text();
    assert!(out.contains("released (a key ('q'))") && out.contains("enable_released"), "{out}");
    assert!(out.contains(": run"), "the console showed the bridge running: {out}");
}

#[test]
fn enable_without_a_terminal_refuses_to_start_and_says_why() {
    // Standard input and output from pipes: a dead-man switch nobody can let go of by a key.
    let out = Command::new(env!("CARGO_BIN_EXE_flowactor"))
        .args(["enable", "--robot"])
        .arg(root().join("configs/aloha-sim.toml"))
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "enable ran without a terminal: {text}");
    assert!(text.contains("needs a terminal"), "{text}");
    // A period that one lost sample would turn into a hold is refused before anything opens.
    let out = Command::new(env!("CARGO_BIN_EXE_flowactor"))
        .args(["enable", "--period-ms", "200", "--robot"])
        .arg(root().join("configs/aloha-sim.toml"))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && text.contains("enable_timeout_ms"), "{text}");
}
