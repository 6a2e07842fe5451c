//! `flowactor teleop`: teleoperated demonstrations in the simulated ALOHA, recorded by `record`.
//!
//! What it is for: the owner's path on a robot (a human on the leader arms, the followers
//! mirroring them, `flowactor record` storing what the leaders commanded) played end to end
//! without one. The simulator runs in real time (physics on the wall clock, frames rendered on
//! its own thread); a simulated teleoperator moves the leader arms: the task's
//! [`ScriptedExpert`] (through the bridge's IK and safety layer) followed with a human's
//! [`HumanLag`] (a reaction delay, then a first-order lag), its joints published as each leader's
//! joint states at the leader driver's rate. ALOHA's teleoperation node is played too: each
//! leader state becomes its follower's command ([`follower_command`], through the follower's
//! [`SafetyLayer`]). The bridge's recorder ([`flowactor_bridge::jobs::record`], with the robot
//! file's leaders) runs beside them on the same topics, each episode appended to the store; the
//! episode's seed and success are listed in `teleop.json` beside the store's arrays.
//!
//! What it must never do: give the recorder anything but the topics (the expert's plan and the
//! simulator's object poses stay on this side), or command a follower with what did not pass
//! its safety layer.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result, anyhow, bail};
use flowactor_bridge::clock::{Clock, MonotonicClock};
use flowactor_bridge::codecs::{
    Header, JointGroupCommand, JointSingleCommand, JointState, StringMsg, Time, TypeHashMode,
};
use flowactor_bridge::control::gripper_openness;
use flowactor_bridge::jobs::record::{RecordReport, RecordSettings, record};
use flowactor_bridge::kinematics::{Joints, START_ARM_POSE};
use flowactor_bridge::safety::{ArmState, SafetyLayer, Target};
use flowactor_bridge::teleop::{follower_command, leader_gripper_angle};
use flowactor_bridge::transport::zenoh_io::{Delivery, Keys, LatestSubscriber, RosPublisher};
use flowactor_runtime::config::RobotConfig;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use zenoh::Wait;

use super::expert::ScriptedExpert;
use super::{EPISODE_TICKS, EpisodeLine, Process, instruction, start_sim};

/// The control period: the leaders' driver publishes and the teleoperation node commands at it.
const DT: Duration = Duration::from_millis(20);

/// What to record.
#[derive(Debug, Clone)]
pub struct TeleopSettings {
    /// Repository root (where `sim/` lives).
    pub root: PathBuf,
    /// The robot file, cameras already at the size to record, every arm with its leader.
    pub robot: RobotConfig,
    pub tasks: Vec<String>,
    /// Episodes per task.
    pub episodes: u32,
    pub first_seed: u64,
    /// The store to create or append to.
    pub out: PathBuf,
    /// Frames per second the recorder stores (the policy's rate).
    pub record_hz: f64,
    pub lag: HumanLag,
}

/// How a teleoperator's hand follows what they mean to do: `reaction` late, then through a
/// first-order lag of `time_constant`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HumanLag {
    pub reaction: Duration,
    pub time_constant: Duration,
}

impl Default for HumanLag {
    /// 100 ms of reaction and a 60 ms lag: a practised operator moving smoothly.
    fn default() -> Self {
        Self { reaction: Duration::from_millis(100), time_constant: Duration::from_millis(60) }
    }
}

/// One task's tally.
#[derive(Debug, Clone, Default)]
pub struct TaskTeleop {
    pub task: String,
    pub episodes: u32,
    pub successes: u32,
    pub frames: u64,
    /// Seeds whose teleoperation did not succeed (their episodes are in the store too, as a
    /// teleoperator's failed demonstrations would be until someone deletes them).
    pub failed_seeds: Vec<u64>,
    /// Control ticks that started more than a tick late (the machine could not keep real time).
    pub late_ticks: u64,
    pub elapsed: Duration,
}

/// One episode as `teleop.json` lists it.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct TeleopEpisode {
    pub task: String,
    pub seed: u64,
    pub success: bool,
    pub frames: u64,
}

/// The file beside a store's arrays that lists its teleoperated episodes, in store order.
pub fn episode_list(store: &Path) -> PathBuf {
    store.join("teleop.json")
}

/// Reads a store's `teleop.json`.
pub fn read_episode_list(store: &Path) -> Result<Vec<TeleopEpisode>> {
    let path = episode_list(store);
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not an episode list", path.display()))
}

/// The simulator in real time, and a session to it.
struct RealtimeSim {
    _process: Process,
    session: zenoh::Session,
}

impl RealtimeSim {
    fn start(root: &Path, robot: &RobotConfig, task: &str) -> Result<Self> {
        let (process, session, _) = start_sim(root, robot, task, &["--realtime", "--camera-hz", "10"])?;
        Ok(Self { _process: process, session })
    }

    /// Resets to `seed` (the control plane answers with the reset's line).
    fn reset(&self, seed: u64) -> Result<EpisodeLine> {
        let selector = format!("flowactor/sim/reset?seed={seed}");
        let started = Instant::now();
        loop {
            let replies = self
                .session
                .get(&selector)
                .timeout(Duration::from_secs(5))
                .wait()
                .map_err(|e| anyhow!("`{selector}`: {e}"))?;
            if let Ok(reply) = replies.recv_timeout(Duration::from_secs(5))
                && let Some(reply) = reply
            {
                return match reply.result() {
                    Ok(sample) => Ok(EpisodeLine::parse(&sample.payload().try_to_string()?)),
                    Err(e) => bail!("`{selector}`: {}", e.payload().try_to_string().unwrap_or_default()),
                };
            }
            // The control plane is declared a moment after the session opens.
            if started.elapsed() > Duration::from_secs(90) {
                bail!("`{selector}`: the simulator does not answer");
            }
        }
    }
}

/// A hand that follows a target `lag` behind: a delay line, then a first-order filter.
struct Hand {
    delay: std::collections::VecDeque<(Joints, f64)>,
    delay_ticks: usize,
    alpha: f64,
    at: Option<(Joints, f64)>,
}

impl Hand {
    fn new(lag: HumanLag) -> Self {
        let delay_ticks = (lag.reaction.as_secs_f64() / DT.as_secs_f64()).round() as usize;
        let dt = DT.as_secs_f64();
        Self {
            delay: std::collections::VecDeque::with_capacity(delay_ticks + 1),
            delay_ticks,
            alpha: dt / (lag.time_constant.as_secs_f64() + dt),
            at: None,
        }
    }

    /// Where the hand is after one tick of aiming at `target` (joints, openness).
    fn step(&mut self, target: (Joints, f64)) -> (Joints, f64) {
        self.delay.push_back(target);
        let aim =
            if self.delay.len() > self.delay_ticks { self.delay.pop_front() } else { self.delay.front().copied() };
        let aim = aim.unwrap_or(target);
        let at = match self.at {
            None => aim,
            Some((q, o)) => (q + (aim.0 - q) * self.alpha, o + (aim.1 - o) * self.alpha),
        };
        self.at = Some(at);
        at
    }
}

fn unix_ns() -> i64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX))
}

/// The leader drivers' and the teleoperation node's publishers.
struct Teleoperation {
    leaders: Vec<RosPublisher<JointState>>,
    groups: Vec<RosPublisher<JointGroupCommand>>,
    singles: Vec<RosPublisher<JointSingleCommand>>,
    layers: Vec<SafetyLayer>,
    previous: Vec<Option<ArmState>>,
    names: Vec<String>,
}

impl Teleoperation {
    fn declare(session: &zenoh::Session, robot: &RobotConfig) -> Result<Self> {
        let keys = Keys::new(&robot.transport, TypeHashMode::Humble);
        let mut t = Self {
            leaders: Vec::new(),
            groups: Vec::new(),
            singles: Vec::new(),
            layers: Vec::new(),
            previous: vec![None; robot.arms.len()],
            names: robot.arms[0]
                .joints
                .iter()
                .map(|j| j.name.clone())
                .chain(["gripper", "left_finger", "right_finger"].map(String::from))
                .collect(),
        };
        for (i, a) in robot.arms.iter().enumerate() {
            let leader = a.leader.as_ref().ok_or_else(|| {
                anyhow!("robot `{}`: arm `{}` names no leader (`arms.leader`) to teleoperate with", robot.name, a.name)
            })?;
            let id = 100 + 3 * i as u32;
            t.leaders.push(RosPublisher::declare(session, &keys, &leader.joint_states, id, Delivery::Block)?);
            t.groups.push(RosPublisher::declare(session, &keys, &a.topics.joint_group, id + 1, Delivery::Block)?);
            t.singles.push(RosPublisher::declare(session, &keys, &a.topics.joint_single, id + 2, Delivery::Block)?);
            t.layers.push(SafetyLayer::new(a, &robot.safety)?);
        }
        Ok(t)
    }

    /// One tick: each leader at `hands` (joints, openness) publishes its joint state, and the
    /// teleoperation node commands its follower from it.
    fn tick(&mut self, robot: &RobotConfig, hands: &[(Joints, f64)]) -> Result<()> {
        let now = unix_ns();
        let header = Header {
            stamp: Time { sec: (now / 1_000_000_000) as i32, nanosec: (now % 1_000_000_000) as u32 },
            frame_id: String::new(),
        };
        for (arm, &(q, openness)) in hands.iter().enumerate() {
            let cfg = &robot.arms[arm];
            let Some(leader) = cfg.leader.as_ref() else { continue };
            let mut position: Vec<f64> = q.iter().copied().collect();
            position.extend([leader_gripper_angle(leader, openness), 0.0, 0.0]);
            let msg =
                JointState { header: header.clone(), name: self.names.clone(), position, ..JointState::default() };
            self.leaders[arm].publish(&msg, now)?;
            // ALOHA's teleoperation node: the follower takes the leader's joints and mapped gripper.
            let c = follower_command(&msg, cfg, 0).map_err(|e| anyhow!("{e}"))?;
            let layer = &self.layers[arm];
            let measured = self.previous[arm]
                .unwrap_or(ArmState { joints: Joints::from(START_ARM_POSE), gripper: layer.gripper_joint(1.0) });
            let target = Target { joints: c.joints, gripper_openness: c.openness };
            let safe = layer.limit(self.previous[arm].as_ref(), &measured, &target, DT.as_secs_f64())?;
            self.previous[arm] = Some(safe.command);
            let joints: Vec<f32> = safe.command.joints.iter().map(|&x| x as f32).collect();
            self.groups[arm].publish(&JointGroupCommand { name: "arm".into(), cmd: joints }, now)?;
            self.singles[arm]
                .publish(&JointSingleCommand { name: "gripper".into(), cmd: safe.command.gripper as f32 }, now)?;
        }
        Ok(())
    }
}

/// Teleoperates every task's episodes and records them; prints one line per task.
pub fn teleoperate(s: &TeleopSettings) -> Result<Vec<TaskTeleop>> {
    if s.episodes == 0 || !(s.record_hz.is_finite() && s.record_hz > 0.0) {
        bail!("--episodes must be at least 1 and the recording rate positive");
    }
    for t in &s.tasks {
        instruction(t)?;
    }
    let mut listed = if episode_list(&s.out).exists() { read_episode_list(&s.out)? } else { Vec::new() };
    if s.out.exists() {
        let stored = flowactor_runtime::episode::EpisodeStore::open(&s.out)?.episodes().len();
        if stored != listed.len() {
            bail!(
                "{} holds {stored} episodes and lists {} in teleop.json: teleoperated episodes go into a store of \
                 their own (the list names each one's seed)",
                s.out.display(),
                listed.len()
            );
        }
    }
    let mut out = Vec::new();
    for task in &s.tasks {
        let started = Instant::now();
        let sim = RealtimeSim::start(&s.root, &s.robot, task)?;
        let mut teleop = Teleoperation::declare(&sim.session, &s.robot)?;
        let keys = Keys::new(&s.robot.transport, TypeHashMode::Humble);
        let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
        let episode_line =
            LatestSubscriber::<StringMsg>::declare(&sim.session, &keys, "/flowactor/sim/episode", clock)?;
        let mut tally = TaskTeleop { task: task.clone(), ..TaskTeleop::default() };
        let bar = progress(u64::from(s.episodes), task);
        for e in 0..s.episodes {
            let seed = s.first_seed + u64::from(e);
            let (success, report, late) = episode(s, &sim, &mut teleop, &episode_line, task, seed)?;
            tally.episodes += 1;
            tally.successes += u32::from(success);
            tally.frames += report.progress.flushed;
            tally.late_ticks += late;
            if !success {
                tally.failed_seeds.push(seed);
            }
            listed.push(TeleopEpisode { task: task.clone(), seed, success, frames: report.progress.flushed });
            let path = episode_list(&s.out);
            std::fs::write(&path, serde_json::to_string_pretty(&listed)?)
                .with_context(|| format!("writing {}", path.display()))?;
            bar.inc(1);
            bar.set_message(format!("{}/{} succeeded", tally.successes, tally.episodes));
        }
        bar.finish_and_clear();
        tally.elapsed = started.elapsed();
        println!(
            "{task}: {} of {} teleoperated episodes succeeded (seeds {}..{}), {} frames recorded, {} late ticks, {:.0} s",
            tally.successes,
            tally.episodes,
            s.first_seed,
            s.first_seed + u64::from(s.episodes) - 1,
            tally.frames,
            tally.late_ticks,
            tally.elapsed.as_secs_f64()
        );
        out.push(tally);
    }
    println!("wrote {} (episodes listed in {})", s.out.display(), episode_list(&s.out).display());
    Ok(out)
}

fn progress(len: u64, task: &str) -> ProgressBar {
    let pb = ProgressBar::with_draw_target(Some(len), ProgressDrawTarget::stderr());
    if let Ok(style) = ProgressStyle::with_template("{prefix} {bar:30} {pos}/{len} episodes {msg} [{elapsed}<{eta}]") {
        pb.set_style(style);
    }
    pb.set_prefix(format!("teleop {task}"));
    pb
}

/// One teleoperated episode, recorded: (success, the recorder's report, late ticks).
fn episode(
    s: &TeleopSettings,
    sim: &RealtimeSim,
    teleop: &mut Teleoperation,
    episode_line: &LatestSubscriber<StringMsg>,
    task: &str,
    seed: u64,
) -> Result<(bool, RecordReport, u64)> {
    let reset = sim.reset(seed)?;
    let mut expert = ScriptedExpert::new(&s.robot, task, &reset)?;
    let arms = s.robot.arms.len();
    let mut hands: Vec<Hand> = (0..arms).map(|_| Hand::new(s.lag)).collect();
    let start: Vec<(Joints, f64)> = s
        .robot
        .arms
        .iter()
        .map(|a| (Joints::from(START_ARM_POSE), gripper_openness(&a.gripper, a.gripper.joint_open)))
        .collect();
    teleop.previous = vec![None; arms];
    // The leaders rest at the start pose while the recorder starts.
    let rest = Instant::now();
    while rest.elapsed() < Duration::from_millis(300) {
        teleop.tick(&s.robot, &start)?;
        std::thread::sleep(DT);
    }
    let stop = Arc::new(AtomicBool::new(false));
    let settings = RecordSettings {
        out: s.out.clone(),
        instruction: instruction(task)?.to_owned(),
        rate_hz: s.record_hz,
        max_frames: None,
        max_duration: None,
        hash: TypeHashMode::Humble,
        queue: 64,
        leaders: true,
    };
    let recorder = {
        let (robot, session, stop) = (s.robot.clone(), sim.session.clone(), stop.clone());
        std::thread::Builder::new()
            .name("flowactor-teleop-record".into())
            .spawn(move || record(&robot, &session, &settings, &stop, &mut |_| {}))?
    };
    let mut line = reset;
    let mut seen = 0;
    let mut success = false;
    let mut late = 0u64;
    let t0 = Instant::now();
    let mut next = t0;
    let result = (|| -> Result<()> {
        for t in 1..=EPISODE_TICKS {
            if let Some((n, l)) = episode_line.latest().read_if_newer(seen, |r| EpisodeLine::parse(&r.message.data)) {
                seen = n;
                success |= l.success();
                line = l;
            }
            let commands = expert.commands(t, &line)?;
            let mut at = start.clone();
            for c in &commands {
                let o = gripper_openness(&s.robot.arms[c.arm].gripper, c.command.gripper);
                at[c.arm] = hands[c.arm].step((c.command.joints, o));
            }
            teleop.tick(&s.robot, &at)?;
            next += DT;
            let now = Instant::now();
            if next > now {
                std::thread::sleep(next - now);
            } else {
                late += u64::from(now - next > DT);
                next = now;
            }
        }
        // The last moves settle, then the episode's last line says whether it succeeded.
        let settle = Instant::now();
        while settle.elapsed() < Duration::from_millis(300) {
            if let Some((n, l)) = episode_line.latest().read_if_newer(seen, |r| EpisodeLine::parse(&r.message.data)) {
                seen = n;
                success |= l.success();
            }
            std::thread::sleep(DT);
        }
        Ok(())
    })();
    stop.store(true, std::sync::atomic::Ordering::Release);
    let report = recorder.join().map_err(|_| anyhow!("the recorder thread panicked"))?;
    result?;
    let report = report.with_context(|| format!("recording {task} seed {seed}"))?;
    if !report.episode_closed {
        bail!("{task} seed {seed}: the recorder stored no frame ({} ticks waited for inputs)", report.progress.waiting);
    }
    Ok((success, report, late))
}
