//! flowactor-sim: the simulated ALOHA's Rust side. The MuJoCo driver (Python, `sim/flowactor_sim`)
//! is driven in lockstep through the bridge: scripted demonstrations (`flowactor demos`,
//! [`demos`], with the waypoint experts of [`expert`]), closed-loop evaluation of a model artifact
//! or an oracle (`flowactor eval`, [`eval`], [`oracle`], [`shadow`]), teleoperated
//! demonstrations recorded by the bridge's recorder in real time (`flowactor teleop`, [`teleop`])
//! and `flowactor demo` ([`demo`]). It depends on the runtime and the bridge; neither depends on it.
//!
//! What it is for: the whole loop (demonstrations, training data, closed-loop evaluation) on a
//! machine without a robot. [`SimLink`] starts
//! `python -m flowactor_sim --lockstep` on a free loopback port (the venv `sim/setup.sh` makes),
//! talks to it over the drivers' topics exactly as `flowactor run` talks to the real drivers
//! ([`RobotIo`]: joint states, camera frames, arm and gripper commands) and uses only the
//! simulator's control plane (`flowactor/sim/reset`, `/step`, the episode line) for what a robot
//! has no topic for: seeded resets and task success. In lockstep the simulator advances one
//! control tick when both arms' commands arrived, so an episode is a deterministic function of
//! its seed and the commands, and a slow policy step costs wall time, not success.
//!
//! What it must never do: command the arms with anything that did not pass the bridge's IK and
//! safety layer (experts and policies alike go through [`SafetyLayer`] or the [`Controller`]),
//! or leave the simulator process running (it is killed when the link drops).
//!
//! [`SafetyLayer`]: flowactor_bridge::safety::SafetyLayer
//! [`Controller`]: flowactor_bridge::control::Controller

pub mod demo;
pub mod demos;
pub mod eval;
pub mod expert;
pub mod oracle;
pub mod shadow;
mod strip;
pub mod teleop;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use flowactor_bridge::clock::{Clock, Nanos};
use flowactor_bridge::codecs::{StringMsg, TypeHashMode};
use flowactor_bridge::control::ArmCommand;
use flowactor_bridge::observation::{ArmSample, ReceivedFrame, arm_sample_from_joint_state};
use flowactor_bridge::transport::robot_io::{RobotIo, frame_from_images};
use flowactor_bridge::transport::zenoh_io::{Keys, LatestSubscriber, open_session};
use flowactor_runtime::config::RobotConfig;
use flowactor_runtime::config::robot::{ZenohConfig, ZenohMode};
use zenoh::Wait;

/// The tasks the simulator has, with the instruction each is recorded and evaluated under.
pub const TASKS: [(&str, &str); 2] = [
    ("transfer_cube", "transfer the red cube to the left gripper"),
    ("insertion", "insert the red peg into the blue socket"),
];

/// The instruction of a task (`transfer_cube`, `insertion`).
pub fn instruction(task: &str) -> Result<&'static str> {
    TASKS.iter().find(|(t, _)| *t == task).map(|(_, i)| *i).ok_or_else(|| {
        anyhow!("unknown task `{task}`; expected one of {:?}", TASKS.iter().map(|(t, _)| *t).collect::<Vec<_>>())
    })
}

/// Control ticks per episode (gym-aloha's 400 at 50 Hz: 8 s).
pub const EPISODE_TICKS: u32 = 400;

/// The robot file with every camera resized to `size` (width, height), the lens unchanged.
pub fn with_camera_size(robot: &RobotConfig, size: Option<[u32; 2]>) -> RobotConfig {
    let mut r = robot.clone();
    if let Some([w, h]) = size {
        for c in &mut r.cameras {
            *c = c.resized(w, h);
        }
    }
    r
}

/// A clock the link sets to the simulator's stamp of the newest tick: in lockstep, sim time is
/// the only time that means anything (staleness, chunk timing, history spacing).
#[derive(Debug, Default)]
pub struct SimClock(AtomicU64);

impl SimClock {
    fn set(&self, t: Nanos) {
        self.0.fetch_max(t, Ordering::AcqRel);
    }
}

impl Clock for SimClock {
    fn now(&self) -> Nanos {
        self.0.load(Ordering::Acquire)
    }
}

/// One status line of the simulator (`key=value ...`, docs/PROTOCOL.md "Simulator").
#[derive(Debug, Clone)]
pub struct EpisodeLine {
    fields: HashMap<String, String>,
}

impl EpisodeLine {
    pub(crate) fn parse(line: &str) -> Self {
        let fields = line
            .split_whitespace()
            .filter_map(|kv| kv.split_once('='))
            .map(|(k, v)| (k.to_owned(), v.to_owned()))
            .collect();
        Self { fields }
    }

    /// A field, or an error naming it.
    pub fn get(&self, key: &str) -> Result<&str> {
        self.fields.get(key).map(String::as_str).ok_or_else(|| anyhow!("the episode line has no `{key}`"))
    }

    fn number<T: std::str::FromStr>(&self, key: &str) -> Result<T>
    where
        T::Err: std::fmt::Display,
    {
        let v = self.get(key)?;
        v.parse().map_err(|e| anyhow!("episode line `{key}={v}`: {e}"))
    }

    pub fn tick(&self) -> Result<u32> {
        self.number("tick")
    }

    pub fn stamp(&self) -> Result<Nanos> {
        self.number("stamp_ns")
    }

    pub fn highest_reward(&self) -> Result<u32> {
        self.number("highest_reward")
    }

    pub fn success(&self) -> bool {
        self.fields.get("success").is_some_and(|s| s == "true")
    }

    /// An object's pose: position and quaternion (w, x, y, z as MuJoCo writes it).
    pub fn pose(&self, object: &str) -> Result<[f64; 7]> {
        let v = self.get(object)?;
        let xs: Vec<f64> =
            v.split(',').map(str::parse).collect::<Result<_, _>>().map_err(|e| anyhow!("`{object}`: {e}"))?;
        xs.try_into().map_err(|_| anyhow!("`{object}={v}`: expected 7 numbers"))
    }
}

/// Where the simulator's Python lives: `$FLOWACTOR_SIM_VENV`, else `<root>/sim/.venv`.
pub fn sim_python(root: &Path) -> Result<PathBuf> {
    let venv = std::env::var_os("FLOWACTOR_SIM_VENV").map_or_else(|| root.join("sim/.venv"), PathBuf::from);
    let python = venv.join("bin/python");
    if !python.exists() {
        bail!(
            "the simulator's Python environment is missing ({} does not exist): run sim/setup.sh \
             (or set FLOWACTOR_SIM_VENV to the venv it made)",
            python.display()
        );
    }
    // Absolute (the simulator runs in sim/), but not canonical: the venv's python is a symlink
    // whose target would run outside the venv.
    Ok(std::path::absolute(&python)?)
}

/// [`sim_python`], after making the environment with `sim/setup.sh` when it is missing (once: it
/// installs MuJoCo, gym-aloha and eclipse-zenoh into the venv, a few minutes, printing each step).
/// A venv named by `$FLOWACTOR_SIM_VENV` is made there too.
pub fn sim_python_or_setup(root: &Path) -> Result<PathBuf> {
    if let Ok(python) = sim_python(root) {
        return Ok(python);
    }
    let script = root.join("sim/setup.sh");
    println!("   the simulator's Python environment is missing: making it once with {}", script.display());
    let status =
        Command::new("bash").arg(&script).status().with_context(|| format!("cannot run {}", script.display()))?;
    if !status.success() {
        bail!("{} failed ({status}); its last lines above say why", script.display());
    }
    sim_python(root)
}

/// The simulator process, killed when dropped.
#[derive(Debug)]
pub(crate) struct Process(pub(crate) Child);

impl Drop for Process {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts `python -m flowactor_sim` of `task` in `mode` (its mode's flags) on a free loopback
/// port, rendering `robot`'s first camera size, episodes [`EPISODE_TICKS`] long, and opens a
/// session to it: (the process, the session, its endpoint).
pub(crate) fn start_sim(
    root: &Path,
    robot: &RobotConfig,
    task: &str,
    mode: &[&str],
) -> Result<(Process, zenoh::Session, String)> {
    let python = sim_python(root)?;
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .context("cannot find a free loopback port for the simulator")?
        .port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let cam = robot.cameras.first().ok_or_else(|| anyhow!("robot `{}` has no camera", robot.name))?;
    let child = Command::new(&python)
        .args(["-m", "flowactor_sim", "--listen", &endpoint, "--task", task])
        .args(mode)
        .args(["--width", &cam.width.to_string(), "--height", &cam.height.to_string()])
        .args(["--max-ticks", &EPISODE_TICKS.to_string()])
        .current_dir(root.join("sim"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .with_context(|| format!("cannot start the simulator with {}", python.display()))?;
    let mut process = Process(child);
    let cfg = ZenohConfig {
        mode: ZenohMode::Peer,
        connect: vec![endpoint.clone()],
        listen: vec![],
        multicast_scouting: false,
        shared_memory: false,
        config: None,
    };
    let started = Instant::now();
    let session = loop {
        match open_session(&cfg) {
            Ok(s) => break s,
            Err(e) if started.elapsed() > Duration::from_secs(60) => {
                bail!("cannot connect to the simulator at {endpoint}: {e}")
            }
            Err(_) => {
                if let Some(status) = process.0.try_wait()? {
                    bail!(
                        "the simulator exited at start ({status}); run it by hand to see why: {} -m flowactor_sim",
                        python.display()
                    );
                }
                std::thread::sleep(Duration::from_millis(200));
            }
        }
    };
    Ok((process, session, endpoint))
}

/// A lockstep simulator and the bridge's session to it.
pub struct SimLink {
    robot: RobotConfig,
    process: Process,
    session: zenoh::Session,
    io: RobotIo,
    episode_line: LatestSubscriber<StringMsg>,
    clock: Arc<SimClock>,
    episode: String,
}

impl std::fmt::Debug for SimLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimLink").field("robot", &self.robot.name).field("episode", &self.episode).finish()
    }
}

/// How long any one answer of the simulator may take (a reset renders; a tick may render).
const ANSWER: Duration = Duration::from_secs(30);

impl SimLink {
    /// Starts the simulator of `task` for `robot` (whose camera sizes it renders at) from the
    /// repository `root` and connects to it.
    pub fn start(root: &Path, robot: &RobotConfig, task: &str, camera_every: u32) -> Result<Self> {
        let every = camera_every.to_string();
        let (process, session, endpoint) = start_sim(root, robot, task, &["--lockstep", "--camera-every", &every])?;
        let keys = Keys::new(&robot.transport, TypeHashMode::Humble);
        let clock = Arc::new(SimClock::default());
        let dyn_clock: Arc<dyn Clock> = clock.clone();
        let io = RobotIo::declare(&session, robot, &keys, dyn_clock.clone())?;
        let episode_line =
            LatestSubscriber::<StringMsg>::declare(&session, &keys, "/flowactor/sim/episode", dyn_clock)?;
        let link = Self { robot: robot.clone(), process, session, io, episode_line, clock, episode: String::new() };
        let up = Instant::now();
        let answers = || -> Result<bool> {
            let replies = link
                .session
                .get("flowactor/sim/step?ticks=0")
                .timeout(Duration::from_secs(1))
                .wait()
                .map_err(|e| anyhow!("{e}"))?;
            Ok(replies.recv().is_ok())
        };
        while !answers()? {
            if up.elapsed() > Duration::from_secs(90) {
                bail!("the simulator at {endpoint} does not answer its control plane");
            }
        }
        Ok(link)
    }

    fn query(&self, selector: &str) -> Result<EpisodeLine> {
        let replies = self.session.get(selector).timeout(ANSWER).wait().map_err(|e| anyhow!("`{selector}`: {e}"))?;
        let reply = replies.recv_timeout(ANSWER).map_err(|e| anyhow!("`{selector}`: {e}"))?;
        let reply = reply.ok_or_else(|| anyhow!("`{selector}`: no reply within {ANSWER:?}"))?;
        match reply.result() {
            Ok(sample) => Ok(EpisodeLine::parse(&sample.payload().try_to_string()?)),
            Err(e) => bail!("`{selector}`: {}", e.payload().try_to_string().unwrap_or_default()),
        }
    }

    /// Resets to `seed`; returns the first line once its joint states and frames have arrived.
    pub fn reset(&mut self, seed: u64) -> Result<EpisodeLine> {
        let line = self.query(&format!("flowactor/sim/reset?seed={seed}"))?;
        self.episode = line.get("episode")?.to_owned();
        self.clock.set(line.stamp()?);
        self.wait_inputs(&line, true)?;
        Ok(line)
    }

    /// Publishes this tick's commands (both arms; an arm without one holds: a step query then
    /// advances the simulator) and waits for the next tick's line and inputs.
    pub fn advance(&mut self, commands: &[ArmCommand], tick: u32, frame_expected: bool) -> Result<EpisodeLine> {
        for c in commands {
            self.io.publish_command(c, 0)?;
        }
        if commands.len() < self.robot.arms.len() {
            self.query("flowactor/sim/step?ticks=1")?;
        }
        let (ep, want) = (self.episode.clone(), tick.to_string());
        let started = Instant::now();
        let line = loop {
            let got =
                self.episode_line.latest().try_read(0, |r| EpisodeLine::parse(&r.message.data)).map(|(_, l)| l).filter(
                    |l| l.get("episode").ok() == Some(ep.as_str()) && l.get("tick").ok() == Some(want.as_str()),
                );
            if let Some(l) = got {
                break l;
            }
            if let Some(status) = self.process.0.try_wait()? {
                bail!("the simulator exited during episode {ep} ({status})");
            }
            if started.elapsed() > ANSWER {
                bail!("no line for tick {tick} of episode {ep} within {ANSWER:?}");
            }
            std::thread::sleep(Duration::from_micros(200));
        };
        self.clock.set(line.stamp()?);
        self.wait_inputs(&line, frame_expected)?;
        Ok(line)
    }

    /// Waits until every arm's joint state (and, on a camera tick, every frame) of `line`'s stamp
    /// is here: the simulator publishes them before the line, but on separate keys.
    fn wait_inputs(&self, line: &EpisodeLine, frames: bool) -> Result<()> {
        let stamp = line.stamp()?;
        let ns =
            |h: &flowactor_bridge::codecs::Header| i64::from(h.stamp.sec) * 1_000_000_000 + i64::from(h.stamp.nanosec);
        let started = Instant::now();
        loop {
            let arms_ok = self.io.arms.iter().all(|a| {
                a.joint_states.latest().try_read(0, |r| ns(&r.message.header)).is_some_and(|(_, s)| s as Nanos == stamp)
            });
            let cams_ok = !frames
                || self.io.cameras.iter().all(|c| {
                    let at = |l: &LatestSubscriber<flowactor_bridge::codecs::Image>| {
                        l.latest().try_read(0, |r| ns(&r.message.header)).is_some_and(|(_, s)| s as Nanos == stamp)
                    };
                    c.images.as_ref().is_some_and(|im| at(&im.color) && at(&im.depth))
                });
            if arms_ok && cams_ok {
                return Ok(());
            }
            if started.elapsed() > ANSWER {
                bail!("the inputs of sim stamp {stamp} did not arrive within {ANSWER:?}");
            }
            std::thread::sleep(Duration::from_micros(200));
        }
    }

    /// Sim time of the newest tick.
    pub fn now(&self) -> Nanos {
        self.clock.now()
    }

    /// The newest joint state of each arm, received now.
    pub fn arms(&self) -> Result<Vec<ArmSample>> {
        let now = self.now();
        self.io
            .arms
            .iter()
            .zip(&self.robot.arms)
            .map(|(a, cfg)| {
                let (_, s) = a
                    .joint_states
                    .latest()
                    .try_read(0, |r| arm_sample_from_joint_state(&r.message, cfg, now))
                    .ok_or_else(|| anyhow!("no joint state of arm `{}`", cfg.name))?;
                Ok(s?)
            })
            .collect()
    }

    /// The newest frame of each camera, received now (checked against the robot file).
    pub fn frames(&self) -> Result<Vec<ReceivedFrame>> {
        let now = self.now();
        let mut out = Vec::new();
        for (i, (c, cfg)) in self.io.cameras.iter().zip(&self.robot.cameras).enumerate() {
            let im = c.images.as_ref().ok_or_else(|| {
                anyhow!("camera `{}`: the simulator's robot file takes frames from iceoryx2", cfg.name)
            })?;
            let (_, color) = im
                .color
                .latest()
                .try_read(0, |r| r.message.clone())
                .ok_or_else(|| anyhow!("no colour image of `{}`", cfg.name))?;
            let (_, depth) = im
                .depth
                .latest()
                .try_read(0, |r| r.message.clone())
                .ok_or_else(|| anyhow!("no depth image of `{}`", cfg.name))?;
            let index = u16::try_from(i).unwrap_or(u16::MAX);
            out.push(frame_from_images(index, cfg, &color, &depth, now)?);
        }
        Ok(out)
    }

    /// The robot file the simulator was started for (cameras at the size it renders).
    pub fn robot(&self) -> &RobotConfig {
        &self.robot
    }
}

pub(crate) use flowactor_runtime::stats::quantile;

/// Wilson score interval (95%) of `k` successes in `n` trials, as fractions.
pub fn wilson_interval(k: u64, n: u64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (k, n, z) = (k as f64, n as f64, 1.959_963_984_540_054);
    let p = k / n;
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_known_values() {
        // 45/50: the textbook Wilson interval is [0.786, 0.957].
        let (lo, hi) = wilson_interval(45, 50);
        assert!((lo - 0.7864).abs() < 1e-3 && (hi - 0.9565).abs() < 1e-3, "{lo} {hi}");
        let (lo, hi) = wilson_interval(0, 50);
        assert!(lo.abs() < 1e-12 && (hi - 0.0713).abs() < 1e-3, "{lo} {hi}");
    }

    #[test]
    fn episode_line_fields() {
        let l = EpisodeLine::parse(
            "episode=3 tick=7 stamp_ns=140000000 success=true highest_reward=4 red_box=0.1,0.5,0.02,1,0,0,0",
        );
        assert_eq!((l.tick().unwrap(), l.stamp().unwrap(), l.highest_reward().unwrap()), (7, 140_000_000, 4));
        assert!(l.success());
        assert_eq!(l.pose("red_box").unwrap()[1], 0.5);
        assert!(l.pose("peg").unwrap_err().to_string().contains("`peg`"));
    }
}
