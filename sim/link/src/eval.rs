//! `flowactor eval`: closed-loop evaluation of a model artifact, or of an oracle, in the
//! simulated ALOHA.
//!
//! Per episode: a seeded reset (seeds the training never saw: pick them past the demos'), then
//! up to 400 control ticks of what `flowactor run` does on the robot, in lockstep: the bridge's
//! [`ObservationAssembler`] builds the observation (newest frame, joint states, proprioception
//! history at the policy's period), the policy runs on every camera tick, and the [`Controller`]
//! turns the chunk into joint commands through IK and the safety layer at 50 Hz. The policy is a
//! model artifact on the runtime (`native` plan by default) or an [`Oracle`] serving the scripted
//! expert's episode of the same seed, recorded on a second, non-rendering simulator just before
//! (the ladder that tells the execution path's failures from learning's); beside an oracle, a
//! model can run on every observation without driving (its chunks measured against the oracle's:
//! [`super::shadow`]). The episode ends at
//! the task's success (gym-aloha's highest reward) or after 400 ticks. Reported per task: the
//! success rate with a 95% Wilson interval, the policy step's latency (median, p99), safety
//! interventions (by kind and by joint), holds and refused chunks, and the execution path's
//! diagnostics: IK seeds and jumps, and how far the commands fell behind the schedule; for
//! insertion, where each episode left the peg in the socket's frame (short of the seat, or off
//! its axis).
//!
//! What it must never do: skip the safety layer or count an episode the simulator did not report
//! as a success.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use flowactor_bridge::clock::{Nanos, ms_to_nanos};
use flowactor_bridge::control::{ChunkSource, ControlInputs, ControlSettings, Controller, Enable};
use flowactor_bridge::kinematics::JOINT_COUNT;
use flowactor_bridge::observation::{MAX_CAMERAS, ObservationAssembler, ObservationSettings};
use flowactor_bridge::safety::Intervention;
use flowactor_runtime::config::RobotConfig;
use flowactor_runtime::policy::Engine;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use super::oracle::{Oracle, OracleKind, Recording, Targets, record_expert, recording_from_store};
use super::shadow::ShadowStats;
use super::strip::Strip;
use super::{EPISODE_TICKS, SimLink, instruction, quantile, wilson_interval};
use flowactor_bridge::control::{AdapterOptions, ArtifactPolicy};

/// An oracle instead of a model artifact.
#[derive(Debug, Clone, Copy)]
pub struct OracleSettings {
    pub kind: OracleKind,
    pub targets: Targets,
    /// Steps per chunk (the compact policy's 8).
    pub horizon: usize,
}

/// What drives the arms.
#[derive(Debug, Clone)]
pub enum Driver {
    /// A model artifact directory.
    Model(PathBuf),
    /// An oracle, and a model artifact run beside it whose chunks are measured, not executed.
    Oracle(OracleSettings, Option<PathBuf>),
    /// The replay oracle on a teleoperated store (`flowactor teleop`): each listed episode of the
    /// task replayed as commanded on its own seed.
    Recorded(OracleSettings, PathBuf),
}

/// The policy of one task's episodes.
enum TaskPolicy {
    Model(Box<ArtifactPolicy>),
    /// The oracle, the simulator its expert runs on and the model run beside it, if any.
    Oracle(Box<Oracle>, Box<SimLink>, Option<Box<ArtifactPolicy>>),
    /// The oracle on stored recordings, one per episode in order.
    Recorded(Box<Oracle>, Vec<(u64, Recording)>),
}

impl TaskPolicy {
    /// What drives the arms, and the model that only watches.
    fn parts(&mut self) -> (&mut dyn ChunkSource, Option<&mut ArtifactPolicy>) {
        match self {
            Self::Model(p) => (p.as_mut(), None),
            Self::Oracle(o, _, shadow) => (o.as_mut(), shadow.as_deref_mut()),
            Self::Recorded(o, _) => (o.as_mut(), None),
        }
    }

    fn nhist(&self) -> usize {
        match self {
            Self::Model(p) | Self::Oracle(_, _, Some(p)) => p.nhist(),
            Self::Oracle(_, _, None) | Self::Recorded(..) => 1,
        }
    }
}

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct EvalSettings {
    pub root: PathBuf,
    /// The robot file, cameras already at the artifact's image size.
    pub robot: RobotConfig,
    pub driver: Driver,
    pub tasks: Vec<String>,
    pub episodes: u32,
    pub first_seed: u64,
    pub camera_every: u32,
    pub engine: Engine,
    pub threads: usize,
    pub pin_workers: bool,
    /// The native plan's kernels (`None`: `FLOWACTOR_KERNEL`, else the best this CPU runs).
    pub kernel: Option<flowactor_runtime::KernelKind>,
    /// How the native plan stores its weights.
    pub weights: flowactor_runtime::WeightPrecision,
    pub seed: u64,
    /// Time between the policy's trajectory steps (training's `trajectory_interval / fps`).
    pub chunk_step: Nanos,
    /// The controller's execution choices (`blend` included); its timing comes from the robot.
    pub control: ControlSettings,
    /// Where to write each task's image strip of its first episode (`<dir>/<task>.png`).
    pub strip_dir: Option<PathBuf>,
}

/// One task's result.
#[derive(Debug, Clone, Default)]
pub struct TaskEval {
    pub task: String,
    pub episodes: u32,
    pub successes: u32,
    /// 95% Wilson interval of the success rate.
    pub interval: (f64, f64),
    pub successful_seeds: Vec<u64>,
    /// Policy step times (observation to chunk), every step of every episode.
    pub step_ms: Vec<f64>,
    /// Ticks on which the safety layer changed an arm's target.
    pub intervention_ticks: u64,
    /// Per intervention kind (in `Intervention::ALL` order): ticks on which some arm had it.
    pub intervention_kinds: [u64; Intervention::ALL.len()],
    /// Ticks the controller held the arms (no chunk yet, a stale input, a refused plan...).
    pub held_ticks: u64,
    pub ticks: u64,
    pub chunks_refused: u64,
    pub policy_errors: u64,
    pub elapsed: Duration,
    pub strip: Option<PathBuf>,
    /// Per joint: ticks on which some arm's step was shortened for that joint's velocity limit.
    pub velocity_limited_joints: [u64; JOINT_COUNT],
    /// Arm-ticks whose IK solution came from a seed other than the warm start.
    pub ik_cold_seeds: u64,
    /// Arm-ticks whose IK solution is more than [`IK_JUMP_RAD`] from the warm start in some joint.
    pub ik_jumps: u64,
    /// Per running arm-tick: how far the command's tool position is from the schedule's (m).
    pub tracking_m: Vec<f64>,
    /// The largest lag of a measured joint behind the last command (radians), over every tick.
    pub joint_lag_max: f64,
    /// Oracle runs: seeds the expert itself failed on its own simulator.
    pub expert_failures: Vec<u64>,
    /// Oracle runs with a model beside them: how far its chunks are from the oracle's.
    pub shadow: Option<ShadowStats>,
    /// Insertion's failed episodes: where the peg ended, in the socket's frame (m).
    pub failed_pegs: Vec<[f64; 3]>,
}

/// An IK solution this far from its warm start in some joint (radians) counts as a jump.
pub const IK_JUMP_RAD: f64 = 0.5;

impl TaskEval {
    /// The interventions that happened, most frequent first: `reason (ticks)`.
    pub fn intervention_breakdown(&self) -> String {
        let mut kinds: Vec<(u64, Intervention)> =
            self.intervention_kinds.iter().copied().zip(Intervention::ALL).filter(|(n, _)| *n > 0).collect();
        kinds.sort_by_key(|k| std::cmp::Reverse(k.0));
        let parts: Vec<String> = kinds.iter().map(|(n, k)| format!("{} ({n})", k.reason())).collect();
        if parts.is_empty() { "none".into() } else { parts.join("; ") }
    }

    /// The velocity-limited share of ticks and the execution path's diagnostics, one line.
    pub fn execution_summary(&self) -> String {
        let limited = self.intervention_kinds
            [Intervention::ALL.iter().position(|&k| k == Intervention::JointVelocity).unwrap_or(0)];
        let names = ["waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate"];
        let joints: Vec<String> =
            names.iter().zip(&self.velocity_limited_joints).map(|(n, c)| format!("{n} {c}")).collect();
        format!(
            "velocity-limited on {limited} of {} ticks ({:.1}%; by joint: {}); IK from a cold seed on {} arm-ticks, \
             jumps over {IK_JUMP_RAD} rad on {}; command behind the schedule by median {:.1} mm, p99 {:.1} mm, max {:.1} mm; \
             measured joints behind the command by at most {:.3} rad",
            self.ticks,
            100.0 * limited as f64 / self.ticks.max(1) as f64,
            joints.join(", "),
            self.ik_cold_seeds,
            self.ik_jumps,
            1e3 * quantile(&self.tracking_m, 0.5),
            1e3 * quantile(&self.tracking_m, 0.99),
            1e3 * self.tracking_m.iter().copied().fold(0.0, f64::max),
            self.joint_lag_max,
        )
    }

    /// Where the failed insertions left the peg: the medians of its offsets in the socket's
    /// frame, off the axis and along it (`None` without such failures).
    pub fn failed_peg_summary(&self) -> Option<String> {
        if self.failed_pegs.is_empty() {
            return None;
        }
        let axis = |i: usize| self.failed_pegs.iter().map(|p| p[i]).collect::<Vec<f64>>();
        let off: Vec<f64> = self.failed_pegs.iter().map(|p| p[1].hypot(p[2])).collect();
        let abs = |v: Vec<f64>| v.into_iter().map(f64::abs).collect::<Vec<f64>>();
        Some(format!(
            "failures' peg in the socket's frame (x along its axis), median over {}: {:.0} mm along the axis, \
             {:.0} mm off it (|y| {:.0}, |z| {:.0})",
            self.failed_pegs.len(),
            1e3 * quantile(&axis(0), 0.5),
            1e3 * quantile(&off, 0.5),
            1e3 * quantile(&abs(axis(1)), 0.5),
            1e3 * quantile(&abs(axis(2)), 0.5),
        ))
    }

    /// One line for people.
    pub fn summary(&self) -> String {
        let rate = if self.episodes == 0 { 0.0 } else { f64::from(self.successes) / f64::from(self.episodes) };
        format!(
            "{}: {}/{} successes ({:.0}%, 95% CI {:.0}-{:.0}%); policy step median {:.1} ms, p99 {:.1} ms over {} steps; \
             safety interventions on {} of {} ticks, held {} ticks, {} chunks refused, {} policy errors; {:.0} s",
            self.task,
            self.successes,
            self.episodes,
            100.0 * rate,
            100.0 * self.interval.0,
            100.0 * self.interval.1,
            quantile(&self.step_ms, 0.5),
            quantile(&self.step_ms, 0.99),
            self.step_ms.len(),
            self.intervention_ticks,
            self.ticks,
            self.held_ticks,
            self.chunks_refused,
            self.policy_errors,
            self.elapsed.as_secs_f64()
        )
    }
}

/// Evaluates every task; prints one line per episode and one per task.
pub fn evaluate(s: &EvalSettings) -> Result<Vec<TaskEval>> {
    if s.camera_every == 0 || s.episodes == 0 {
        bail!("--camera-every and --episodes must be at least 1");
    }
    let mut out = Vec::new();
    for task in &s.tasks {
        let text = instruction(task)?;
        let started = Instant::now();
        let options = AdapterOptions {
            engine: s.engine,
            threads: s.threads,
            seed: s.seed,
            chunk_step: s.chunk_step,
            pin_workers: s.pin_workers,
            kernel: s.kernel,
            weights: s.weights,
        };
        let mut policy = match &s.driver {
            Driver::Model(model) => TaskPolicy::Model(Box::new(ArtifactPolicy::open(model, &s.robot, text, options)?)),
            Driver::Oracle(o, shadow) => {
                let oracle = Oracle::new(&s.robot, o.kind, o.targets, o.horizon, s.chunk_step, s.seed)?;
                // The expert's own simulator renders nothing but the reset's frame.
                let expert = SimLink::start(&s.root, &s.robot, task, 1_000_000)?;
                let shadow = match shadow {
                    Some(m) => Some(Box::new(ArtifactPolicy::open(m, &s.robot, text, options)?)),
                    None => None,
                };
                TaskPolicy::Oracle(Box::new(oracle), Box::new(expert), shadow)
            }
            Driver::Recorded(o, store) => {
                let oracle = Oracle::new(&s.robot, o.kind, o.targets, o.horizon, s.chunk_step, s.seed)?;
                let listed = super::teleop::read_episode_list(store)?;
                let episodes = flowactor_runtime::episode::EpisodeStore::open(store)?;
                if episodes.episodes().len() != listed.len() {
                    bail!(
                        "{}: {} episodes in the store, {} in its teleop.json: they must be the same, in order",
                        store.display(),
                        episodes.episodes().len(),
                        listed.len()
                    );
                }
                let mut recordings = Vec::new();
                for (e, l) in listed.iter().enumerate().filter(|(_, l)| l.task == *task).take(s.episodes as usize) {
                    recordings.push((l.seed, recording_from_store(&episodes, e, &s.robot, l.success)?));
                }
                if recordings.is_empty() {
                    bail!("{}: no episode of {task} listed in its teleop.json", store.display());
                }
                TaskPolicy::Recorded(Box::new(oracle), recordings)
            }
        };
        let episodes = match &policy {
            TaskPolicy::Recorded(_, r) => u32::try_from(r.len())?,
            _ => s.episodes,
        };
        let mut link = SimLink::start(&s.root, &s.robot, task, s.camera_every)?;
        let mut r = TaskEval { task: task.clone(), episodes, ..TaskEval::default() };
        if matches!(policy, TaskPolicy::Oracle(_, _, Some(_))) {
            r.shadow = Some(ShadowStats::default());
        }
        let bar = ProgressBar::with_draw_target(Some(u64::from(episodes)), ProgressDrawTarget::stderr());
        if let Ok(style) =
            ProgressStyle::with_template("{prefix} {bar:30} {pos}/{len} episodes {msg} [{elapsed}<{eta}]")
        {
            bar.set_style(style);
        }
        bar.set_prefix(task.clone());
        for i in 0..episodes {
            let seed = match &policy {
                TaskPolicy::Recorded(_, r) => r[i as usize].0,
                _ => s.first_seed + u64::from(i),
            };
            let mut strip = (i == 0 && s.strip_dir.is_some()).then(Strip::default);
            let shadow_from = r.shadow.as_ref().map_or(0, |s| s.position_m[1].len());
            let Ending { success, ticks, reward, peg } =
                episode(&mut link, &mut policy, s, seed, &mut r, strip.as_mut())
                    .with_context(|| format!("{task}, seed {seed}"))?;
            let peg_line = peg.map_or(String::new(), |p| {
                format!("; peg in the socket's frame ({:+.0}, {:+.0}, {:+.0}) mm", 1e3 * p[0], 1e3 * p[1], 1e3 * p[2])
            });
            if let (Some(p), false) = (peg, success) {
                r.failed_pegs.push(p);
            }
            let beside = r.shadow.as_ref().map_or(String::new(), |sh| {
                let e = &sh.position_m[1][shadow_from..];
                let within = e.iter().filter(|&&x| x <= 0.01).count() as f64 / e.len().max(1) as f64;
                format!(
                    "; model beside it: median {:.1} mm, {:.0}% within 1 cm",
                    1e3 * quantile(e, 0.5),
                    100.0 * within
                )
            });
            bar.suspend(|| {
                println!(
                    "{task} seed {seed}: {} after {ticks} ticks (highest reward {reward}){peg_line}{beside}",
                    if success { "success" } else { "failure" }
                )
            });
            if success {
                r.successes += 1;
                r.successful_seeds.push(seed);
            }
            if let (Some(strip), Some(dir)) = (strip, &s.strip_dir) {
                std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
                let path = dir.join(format!("{task}.png"));
                strip.write(&path, if success { "success" } else { "failure" })?;
                r.strip = Some(path);
            }
            bar.inc(1);
            bar.set_message(format!("{}/{} successes", r.successes, i + 1));
        }
        bar.finish_and_clear();
        r.interval = wilson_interval(u64::from(r.successes), u64::from(r.episodes));
        r.elapsed = started.elapsed();
        println!("{}", r.summary());
        println!("{task}: interventions by kind (ticks): {}", r.intervention_breakdown());
        println!("{task}: execution: {}", r.execution_summary());
        if let Some(shadow) = &r.shadow {
            println!("{task}: {}", shadow.summary());
        }
        if let Some(line) = r.failed_peg_summary() {
            println!("{task}: {line}");
        }
        if !r.expert_failures.is_empty() {
            println!("{task}: the expert itself failed on seeds {:?}", r.expert_failures);
        }
        if let Some(p) = &r.strip {
            println!("{task}: image strip of seed {} in {}", s.first_seed, p.display());
        }
        out.push(r);
    }
    Ok(out)
}

fn episode(
    link: &mut SimLink,
    task_policy: &mut TaskPolicy,
    s: &EvalSettings,
    seed: u64,
    r: &mut TaskEval,
    mut strip: Option<&mut Strip>,
) -> Result<Ending> {
    let robot = link.robot().clone();
    // Staleness is in sim time here; the alignment of a camera tick's inputs is exact.
    let obs_settings = ObservationSettings::from_robot(&robot, ms_to_nanos(1.0), task_policy.nhist());
    let mut asm = ObservationAssembler::new(&robot, obs_settings)?;
    let mut ctl = Controller::new(&robot, s.control)?;
    let task = r.task.clone();
    let recording = match task_policy {
        TaskPolicy::Oracle(_, expert, _) => {
            let rec = record_expert(expert, &task, seed).context("recording the expert's episode")?;
            if !rec.success {
                r.expert_failures.push(seed);
            }
            Some(rec)
        }
        TaskPolicy::Recorded(_, recordings) => {
            let rec = recordings.iter().find(|(s, _)| *s == seed).map(|(_, r)| r.clone());
            if rec.as_ref().is_some_and(|r| !r.success) {
                r.expert_failures.push(seed);
            }
            rec
        }
        TaskPolicy::Model(_) => None,
    };
    let reset = link.reset(seed)?;
    if let (TaskPolicy::Oracle(o, _, _) | TaskPolicy::Recorded(o, _), Some(rec)) = (&mut *task_policy, recording) {
        o.begin(rec, reset.stamp()?, seed);
    }
    let (policy, mut shadow) = task_policy.parts();
    let n_cams = robot.cameras.len().min(MAX_CAMERAS);
    let mut cams: [Option<Nanos>; MAX_CAMERAS] = [None; MAX_CAMERAS];
    let mut reward = 0;
    let mut peg = None;
    for t in 0..EPISODE_TICKS {
        let now = link.now();
        let arms = link.arms()?;
        for (i, a) in arms.iter().enumerate() {
            asm.push_arm(i, *a)?;
        }
        if t % s.camera_every == 0 {
            for f in link.frames()? {
                if let Some(c) = cams.get_mut(usize::from(f.camera)) {
                    *c = Some(now);
                }
                if let Some(strip) = strip.as_deref_mut() {
                    strip.offer(t, &f);
                }
                asm.push_frame(f)?;
            }
            let obs = asm.assemble(now).map_err(|e| anyhow!("observation at tick {t}: {e}"))?;
            let began = Instant::now();
            match policy.step(&obs) {
                Ok(chunk) => {
                    r.step_ms.push(began.elapsed().as_secs_f64() * 1e3);
                    if let (Some(model), Some(stats)) = (shadow.as_deref_mut(), r.shadow.as_mut()) {
                        match model.step(&obs) {
                            Ok(m) => stats.compare(&m, &chunk),
                            Err(_) => stats.errors += 1,
                        }
                    }
                    if ctl.offer_chunk(Box::new(chunk), now).is_err() {
                        r.chunks_refused += 1;
                    }
                }
                // The controller holds on its last plan and times it out, as on the robot.
                Err(_) => r.policy_errors += 1,
            }
        }
        let arm_opts: Vec<_> = arms.iter().copied().map(Some).collect();
        let inputs = ControlInputs {
            arms: &arm_opts,
            cameras_received: &cams[..n_cams],
            enable: Enable::at(now),
            publish_busy_since: None,
            second_publishers: Default::default(),
            policy_crashed: false,
            cameras_unpaired: 0,
        };
        let (commands, status) = ctl.tick(now, &inputs);
        r.ticks += 1;
        r.held_ticks += u64::from(status.holding);
        r.intervention_ticks += u64::from(status.interventions.iter().any(|i| !i.is_empty()));
        for (count, kind) in r.intervention_kinds.iter_mut().zip(Intervention::ALL) {
            *count += u64::from(status.interventions.iter().any(|i| i.contains(kind)));
        }
        for (j, count) in r.velocity_limited_joints.iter_mut().enumerate() {
            *count += u64::from(status.interventions.iter().any(|i| i.velocity_limited_joints & (1 << j) != 0));
        }
        if !status.holding {
            let arms = commands.len();
            r.ik_cold_seeds += status.ik_seeds.iter().take(arms).filter(|&&k| k != 0 && k != u8::MAX).count() as u64;
            r.ik_jumps += status.ik_jumps.iter().take(arms).filter(|&&j| j > IK_JUMP_RAD).count() as u64;
            r.tracking_m.extend(status.tracking_errors.iter().take(arms));
        }
        r.joint_lag_max = status.joint_lags.iter().take(commands.len()).fold(r.joint_lag_max, |m, &l| m.max(l));
        let line = link.advance(&commands, t + 1, (t + 1) % s.camera_every == 0)?;
        reward = line.highest_reward()?;
        // Only where the episode ends is the peg reported.
        if line.success() || t + 1 == EPISODE_TICKS {
            peg = peg_in_socket(&line);
        }
        if line.success() {
            return Ok(Ending { success: true, ticks: t + 1, reward, peg });
        }
    }
    Ok(Ending { success: false, ticks: EPISODE_TICKS, reward, peg })
}

/// How an episode ended.
struct Ending {
    success: bool,
    ticks: u32,
    reward: u32,
    /// Insertion: the peg's centre in the socket's frame at the last tick (m).
    peg: Option<[f64; 3]>,
}

/// The red peg's centre in the blue socket's frame (x along the socket's axis, the way the peg
/// goes in): `None` when the episode line has no such objects (every task but insertion).
fn peg_in_socket(line: &super::EpisodeLine) -> Option<[f64; 3]> {
    let (p, s) = (line.pose("red_peg").ok()?, line.pose("blue_socket").ok()?);
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(s[3], s[4], s[5], s[6]));
    let local = q.inverse() * nalgebra::Vector3::new(p[0] - s[0], p[1] - s[1], p[2] - s[2]);
    Some([local.x, local.y, local.z])
}
