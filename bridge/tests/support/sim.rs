//! The simulated ALOHA (`sim/`) as a child process on a free 127.0.0.1 port, and a bridge
//! session connected to it. The simulator's Python environment is needed (`sim/setup.sh`;
//! `.ci/run` creates it); without it the caller fails with a message saying so.

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use flowactor_bridge::transport::zenoh_io::open_session;
use flowactor_runtime::config::robot::{ZenohConfig, ZenohMode};

/// The simulator child process, killed when dropped (the test passing or not).
pub struct Sim(pub Child);

impl Drop for Sim {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The sim venv's python (sim/setup.sh makes it); a missing venv fails the test and says so.
pub fn python() -> PathBuf {
    let sim_dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../sim");
    let venv = std::env::var_os("FLOWACTOR_SIM_VENV").map_or_else(|| sim_dir.join(".venv"), PathBuf::from);
    let python = venv.join("bin/python");
    assert!(
        python.exists(),
        "the simulator's Python environment is missing ({} does not exist): run sim/setup.sh \
         (or set FLOWACTOR_SIM_VENV to the venv it made)",
        python.display()
    );
    python
}

/// Starts `python -m flowactor_sim --listen <endpoint> <args>` with the sim venv's python.
pub fn start(endpoint: &str, args: &[&str]) -> Sim {
    let python = python();
    let sim_dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../sim");
    let child = Command::new(&python)
        .args(["-m", "flowactor_sim", "--listen", endpoint])
        .args(args)
        .current_dir(&sim_dir)
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start the simulator with {}: {e}", python.display()));
    Sim(child)
}

/// A free loopback endpoint, `tcp/127.0.0.1:<port>`.
pub fn free_endpoint() -> String {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    format!("tcp/127.0.0.1:{port}")
}

/// A peer session connected to `endpoint` (retried while the simulator starts), multicast off.
pub fn connect(sim: &mut Sim, endpoint: &str) -> zenoh::Session {
    let cfg = ZenohConfig {
        mode: ZenohMode::Peer,
        connect: vec![endpoint.to_owned()],
        listen: vec![],
        multicast_scouting: false,
        shared_memory: false,
        config: None,
    };
    let start = Instant::now();
    loop {
        match open_session(&cfg) {
            Ok(s) => return s,
            Err(e) => {
                assert!(start.elapsed() < Duration::from_secs(60), "cannot connect to the simulator: {e}");
                assert!(sim.0.try_wait().unwrap().is_none(), "the simulator exited early");
                std::thread::sleep(Duration::from_millis(200));
            }
        }
    }
}

/// Polls `ok` every 5 ms until it holds; fails after `secs` seconds naming `what`.
pub fn wait_for(what: &str, secs: u64, mut ok: impl FnMut() -> bool) {
    let start = Instant::now();
    while !ok() {
        assert!(start.elapsed() < Duration::from_secs(secs), "timed out after {secs} s waiting for {what}");
        std::thread::sleep(Duration::from_millis(5));
    }
}
