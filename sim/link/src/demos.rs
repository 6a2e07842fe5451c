//! `flowactor demos`: scripted demonstrations in the simulated ALOHA, recorded into an episode
//! store (docs/DATASET.md) for training.
//!
//! Each episode: a seeded reset, then 400 ticks of the task's [`ScriptedExpert`] through the
//! bridge's IK and safety layer; a frame is recorded at the reset and on every camera tick
//! (`camera_every` ticks: 10 Hz by default, the policy's rate), in the layout `flowactor record`
//! writes (RGB planes, depth in metres as f16, the robot file's calibration, joints and the
//! forward kinematics' tool poses with the measured gripper openness), plus the openness the
//! expert commanded (`gripper_command`) and the tool pose it commanded (`ee_command`, forward
//! kinematics of the safe joint command), which training uses for its targets. Failed episodes are
//! counted and, unless `keep_failures`, not written: the store holds only what a policy should
//! imitate.
//!
//! With `noise`, the executed tool poses drift off the plan (see [`ToolNoise`]) while the recorded
//! target stays the unperturbed plan's: the frames show states off the expert's path, labelled
//! with the way back, which is what a policy needs once its own errors take it there.
//!
//! What it must never do: write part of an episode (frames are buffered until the episode ends,
//! then written and closed together) or overwrite a store.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use flowactor_bridge::control::gripper_openness;
use flowactor_bridge::kinematics::ArmKinematics;
use flowactor_bridge::observation::{ArmSample, ReceivedFrame};
use flowactor_bridge::store_layout::{self, JOINTS_PER_ARM, hwc_to_chw};
use flowactor_runtime::config::RobotConfig;
use flowactor_runtime::episode::{EpisodeFrame, EpisodeWriter};
use half::f16;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use super::expert::{ExpertStats, ScriptedExpert, ToolNoise};
use super::{EPISODE_TICKS, SimLink, instruction};

/// What to record.
#[derive(Debug, Clone)]
pub struct DemoSettings {
    /// Repository root (where `sim/` lives).
    pub root: PathBuf,
    /// The robot file, cameras already at the size to record.
    pub robot: RobotConfig,
    pub tasks: Vec<String>,
    /// Successful episodes wanted per task.
    pub episodes: u32,
    /// Attempts allowed per task (failures included) before giving up.
    pub max_attempts: u32,
    pub first_seed: u64,
    pub camera_every: u32,
    pub out: PathBuf,
    pub keep_failures: bool,
    /// Perturb the executed poses (None: the plan as it is).
    pub noise: Option<ToolNoise>,
    /// Insertion: how far past the seated depth the expert pushes the peg (m).
    pub insertion_press: f64,
}

/// One task's tally.
#[derive(Debug, Clone, Default)]
pub struct TaskDemos {
    pub task: String,
    pub attempts: u32,
    pub successes: u32,
    pub written: u32,
    pub frames: u64,
    /// Seeds that failed.
    pub failed_seeds: Vec<u64>,
    pub stats: ExpertStats,
    pub elapsed: Duration,
}

/// One buffered frame.
struct Row {
    rgb: Vec<u8>,
    depth: Vec<f16>,
    joints: Vec<f32>,
    ee_pose: Vec<f32>,
    gripper_command: Vec<f32>,
    ee_command: Vec<f32>,
}

/// Records the demonstrations; prints one line per task.
pub fn record_demos(s: &DemoSettings) -> Result<Vec<TaskDemos>> {
    if s.camera_every == 0 || s.episodes == 0 {
        bail!("--camera-every and --episodes must be at least 1");
    }
    for t in &s.tasks {
        instruction(t)?;
    }
    let fps = 50.0 / f64::from(s.camera_every);
    let layout = store_layout::layout(&s.robot, fps)?;
    let mut writer = EpisodeWriter::create(&s.out, layout).with_context(|| format!("creating {}", s.out.display()))?;
    let calib = Calibration::of(&s.robot)?;
    let kin: Vec<ArmKinematics> =
        s.robot.arms.iter().map(|a| ArmKinematics::new(a, &s.robot.safety)).collect::<Result<_, _>>()?;
    let mut out = Vec::new();
    for task in &s.tasks {
        let started = Instant::now();
        let mut link = SimLink::start(&s.root, &s.robot, task, s.camera_every)?;
        let mut tally = TaskDemos { task: task.clone(), ..TaskDemos::default() };
        let bar = progress(u64::from(s.episodes), task);
        let mut seed = s.first_seed;
        while tally.written < s.episodes && tally.attempts < s.max_attempts {
            let (success, rows, stats) =
                episode(&mut link, task, seed, s.camera_every, &kin, s.noise, s.insertion_press)?;
            tally.attempts += 1;
            tally.stats.ik_failures += stats.ik_failures;
            tally.stats.interventions += stats.interventions;
            tally.stats.kinds |= stats.kinds;
            if success {
                tally.successes += 1;
            } else {
                tally.failed_seeds.push(seed);
            }
            if success || s.keep_failures {
                writer.begin_episode(instruction(task)?)?;
                for r in &rows {
                    writer.push(&EpisodeFrame {
                        rgb: &r.rgb,
                        depth: &r.depth,
                        intrinsics: &calib.intrinsics,
                        extrinsics: &calib.extrinsics,
                        joints: &r.joints,
                        ee_pose: &r.ee_pose,
                        gripper_command: &r.gripper_command,
                        ee_command: &r.ee_command,
                    })?;
                }
                writer.end_episode()?;
                tally.written += 1;
                tally.frames += rows.len() as u64;
                bar.inc(1);
            }
            bar.set_message(format!("{}/{} successful", tally.successes, tally.attempts));
            seed += 1;
        }
        bar.finish_and_clear();
        tally.elapsed = started.elapsed();
        println!(
            "{task}: {} of {} expert episodes succeeded (seeds {}..{}), {} episodes ({} frames) written, \
             {} IK failures, {} safety interventions, {:.0} s",
            tally.successes,
            tally.attempts,
            s.first_seed,
            seed - 1,
            tally.written,
            tally.frames,
            tally.stats.ik_failures,
            tally.stats.interventions,
            tally.elapsed.as_secs_f64()
        );
        if tally.written < s.episodes {
            bail!("{task}: only {} successful episodes in {} attempts", tally.written, tally.attempts);
        }
        out.push(tally);
    }
    println!("wrote {} ({} frames at {fps} fps)", s.out.display(), writer.frames());
    Ok(out)
}

fn progress(len: u64, task: &str) -> ProgressBar {
    let pb = ProgressBar::with_draw_target(Some(len), ProgressDrawTarget::stderr());
    if let Ok(style) = ProgressStyle::with_template("{prefix} {bar:30} {pos}/{len} episodes {msg} [{elapsed}<{eta}]") {
        pb.set_style(style);
    }
    pb.set_prefix(task.to_owned());
    pb
}

/// The fixed cameras' calibration as the store keeps it (row-major K and camera-to-world).
struct Calibration {
    intrinsics: Vec<f32>,
    extrinsics: Vec<f32>,
}

impl Calibration {
    fn of(robot: &RobotConfig) -> Result<Self> {
        let (mut intrinsics, mut extrinsics) = (Vec::new(), Vec::new());
        for c in &robot.cameras {
            if c.mount != "world" {
                bail!("camera `{}` is mounted on `{}`: the simulator has fixed cameras only", c.name, c.mount);
            }
            let k = c.k();
            intrinsics.extend((0..9).map(|i| k[(i / 3, i % 3)]));
            let e = c.camera_to_mount.matrix();
            extrinsics.extend((0..16).map(|i| e[(i / 4, i % 4)] as f32));
        }
        Ok(Self { intrinsics, extrinsics })
    }
}

fn row(
    frames: &[ReceivedFrame],
    arms: &[ArmSample],
    kin: &[ArmKinematics],
    gripper_command: Vec<f32>,
    ee_command: Vec<f32>,
) -> Result<Row> {
    let Some(first) = frames.first() else { bail!("no camera frame") };
    let pixels = (first.width * first.height) as usize;
    let mut rgb = vec![0u8; frames.len() * 3 * pixels];
    let mut depth = vec![f16::ZERO; frames.len() * pixels];
    for (c, f) in frames.iter().enumerate() {
        hwc_to_chw(&f.rgb, &mut rgb[c * 3 * pixels..(c + 1) * 3 * pixels]);
        f.depth.to_f16_metres(&mut depth[c * pixels..(c + 1) * pixels]);
    }
    let mut joints = Vec::with_capacity(arms.len() * JOINTS_PER_ARM);
    let mut ee_pose = Vec::with_capacity(arms.len() * 8);
    for (s, k) in arms.iter().zip(kin) {
        joints.extend(s.joints.iter().map(|&x| x as f32));
        joints.push(s.gripper_joint as f32);
        store_layout::ee_row(&k.forward(&s.joints), s.gripper_openness, &mut ee_pose)?;
    }
    Ok(Row { rgb, depth, joints, ee_pose, gripper_command, ee_command })
}

/// One expert episode: (success, frames, stats).
fn episode(
    link: &mut SimLink,
    task: &str,
    seed: u64,
    camera_every: u32,
    kin: &[ArmKinematics],
    noise: Option<ToolNoise>,
    insertion_press: f64,
) -> Result<(bool, Vec<Row>, ExpertStats)> {
    let mut line = link.reset(seed)?;
    let mut expert = ScriptedExpert::new(link.robot(), task, &line)?.with_insertion_press(insertion_press);
    if let Some(n) = noise {
        // Its own stream per episode, apart from the scene's seed.
        expert = expert.with_noise(n, seed ^ 0xD1B5_4A32_D192_ED03);
    }
    // Nothing was commanded before the first tick.
    let arms = link.robot().arms.len();
    let mut rows = vec![row(&link.frames()?, &link.arms()?, kin, vec![f32::NAN; arms], vec![f32::NAN; arms * 8])?];
    let mut success = false;
    for t in 1..=EPISODE_TICKS {
        let commands = expert.commands(t, &line)?;
        let camera_tick = t % camera_every == 0;
        line = link.advance(&commands, t, camera_tick)?;
        success |= line.success();
        if camera_tick {
            // The openness and the tool pose this tick's (safe) command asks for: what the policy
            // must learn (the measured pose trails the command); with noise, the unperturbed
            // plan's pose instead.
            let mut openness = vec![f32::NAN; arms];
            let mut pose = vec![f32::NAN; arms * 8];
            for c in &commands {
                let (Some(o), Some(k)) = (openness.get_mut(c.arm), kin.get(c.arm)) else { continue };
                *o = gripper_openness(&link.robot().arms[c.arm].gripper, c.command.gripper) as f32;
                let mut p = Vec::with_capacity(8);
                let joints = expert.intended(c.arm).unwrap_or(c.command.joints);
                store_layout::ee_row(&k.forward(&joints), f64::from(*o), &mut p)?;
                pose[c.arm * 8..c.arm * 8 + 8].copy_from_slice(&p);
            }
            rows.push(row(&link.frames()?, &link.arms()?, kin, openness, pose)?);
        }
    }
    Ok((success, rows, expert.stats()))
}
