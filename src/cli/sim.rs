//! `demos`, `teleop` and `eval`: the simulated ALOHA's commands.
//!
//! What it is for: their flags, validated into the sim crate's [`DemoSettings`] and
//! [`EvalSettings`]. What it must never do: run anything (the sim crate does), or let an
//! impossible combination of flags through to a run.

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::Args;
use flowactor_bridge::control::{ControlSettings, artifact_manifest};
use flowactor_runtime::artifact::ExecutionSpec;
use flowactor_sim::demos::DemoSettings;
use flowactor_sim::eval::{Driver, EvalSettings, OracleSettings};
use flowactor_sim::expert::{INSERTION_PRESS, ToolNoise};
use flowactor_sim::teleop::{HumanLag, TeleopSettings};
use flowactor_sim::with_camera_size;

use super::policy::PolicyArgs;
use super::values::{OracleFlag, TargetsFlag, TaskFlag};
use crate::robot::{Endpoints, load_robot};

/// Camera frames of an oracle's evaluation (width, height).
const ORACLE_CAMERA_SIZE: [u32; 2] = [64, 64];

#[derive(Debug, Args)]
pub struct SimArgs {
    /// The simulated robot's file.
    #[arg(long, default_value = "configs/aloha-sim.toml")]
    pub robot: PathBuf,
    /// Tasks, comma-separated.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "transfer_cube,insertion")]
    pub tasks: Vec<TaskFlag>,
    /// Control ticks between camera frames (5: 10 Hz, the policy's rate).
    #[arg(long, default_value_t = 5)]
    pub camera_every: u32,
    /// Repository root (where sim/ lives).
    #[arg(long, default_value = ".")]
    pub root: PathBuf,
}

impl SimArgs {
    fn tasks(&self) -> Vec<String> {
        self.tasks.iter().map(|t| t.name().to_owned()).collect()
    }
}

/// `128` or `128x96` (width x height).
fn parse_size(s: &str) -> Result<[u32; 2], String> {
    let (w, h) = s.split_once('x').unwrap_or((s, s));
    let p = |v: &str| v.parse::<u32>().ok().filter(|&n| (8..=4096).contains(&n));
    match (p(w), p(h)) {
        (Some(w), Some(h)) => Ok([w, h]),
        _ => Err(format!("`{s}`: expected WIDTHxHEIGHT or one side, each 8..4096")),
    }
}

#[derive(Debug, Args)]
pub struct DemosArgs {
    #[command(flatten)]
    pub sim: SimArgs,
    /// The store to create.
    #[arg(long)]
    pub out: PathBuf,
    /// Successful episodes per task.
    #[arg(long, default_value_t = 50)]
    pub episodes: u32,
    #[arg(long, default_value_t = 0)]
    pub first_seed: u64,
    /// Camera (and recorded) width and height (default: the robot file's).
    #[arg(long, value_parser = parse_size)]
    pub camera_size: Option<[u32; 2]>,
    /// Also write the episodes the expert failed.
    #[arg(long)]
    pub keep_failures: bool,
    /// Push the executed tool poses off the plan by a drifting offset of this root mean
    /// square (millimetres), recording the unperturbed plan as the target (0: no noise).
    #[arg(long, default_value_t = 0.0)]
    pub noise_mm: f64,
    /// The drifting offset's rotation, root mean square (degrees).
    #[arg(long, default_value_t = 0.0)]
    pub noise_deg: f64,
    /// The drift's correlation time (seconds).
    #[arg(long, default_value_t = 1.0)]
    pub noise_correlation_s: f64,
    /// Keep the drift on through grasps and releases, so the hands close off the objects'
    /// centres and the rest of each demonstration makes up for it (default: quiet there).
    #[arg(long)]
    pub noise_through_grasps: bool,
    /// Insertion: how far past its seated depth the expert pushes the peg (millimetres, 0 to
    /// 50). Deeper, and a policy that aims for the demonstrations' mean hand separation still
    /// seats a peg held off centre.
    #[arg(long, default_value_t = 1e3 * INSERTION_PRESS)]
    pub press_mm: f64,
}

impl DemosArgs {
    /// The sim crate's settings, or why these flags do not make one.
    pub fn settings(&self) -> Result<DemoSettings> {
        if !(0.0..=50.0).contains(&self.press_mm) {
            bail!("--press-mm {}: the insertion expert presses 0 to 50 mm past the seat", self.press_mm);
        }
        let noise = (self.noise_mm != 0.0 || self.noise_deg != 0.0)
            .then(|| {
                ToolNoise::new(self.noise_mm / 1000.0, self.noise_deg.to_radians(), self.noise_correlation_s)
                    .map(|n| ToolNoise { through_grasps: self.noise_through_grasps, ..n })
            })
            .transpose()?;
        if self.noise_through_grasps && noise.is_none() {
            bail!("--noise-through-grasps needs a drift to keep on: set --noise-mm or --noise-deg");
        }
        let robot = load_robot(&self.sim.robot, &Endpoints::default())?;
        Ok(DemoSettings {
            root: self.sim.root.clone(),
            robot: with_camera_size(&robot, self.camera_size),
            tasks: self.sim.tasks(),
            episodes: self.episodes,
            max_attempts: self.episodes.saturating_mul(2),
            first_seed: self.first_seed,
            camera_every: self.sim.camera_every,
            out: self.out.clone(),
            keep_failures: self.keep_failures,
            noise,
            insertion_press: self.press_mm / 1000.0,
        })
    }
}

#[derive(Debug, Args)]
pub struct TeleopArgs {
    #[command(flatten)]
    pub sim: SimArgs,
    /// The store to create, or to append the episodes to (`teleop.json` beside its arrays lists
    /// each episode's task, seed and outcome).
    #[arg(long)]
    pub out: PathBuf,
    /// Episodes per task (failed ones are kept and listed, as a teleoperator's would be).
    #[arg(long, default_value_t = 50)]
    pub episodes: u32,
    #[arg(long, default_value_t = 0)]
    pub first_seed: u64,
    /// Camera (and recorded) width and height (default: the robot file's).
    #[arg(long, value_parser = parse_size)]
    pub camera_size: Option<[u32; 2]>,
    /// Frames per second recorded.
    #[arg(long, default_value_t = 10.0)]
    pub rate: f64,
    /// The teleoperator's reaction time (milliseconds).
    #[arg(long, default_value_t = 100)]
    pub reaction_ms: u64,
    /// The teleoperator's hand lag, a first-order time constant (milliseconds).
    #[arg(long, default_value_t = 60)]
    pub lag_ms: u64,
}

impl TeleopArgs {
    /// The sim crate's settings.
    pub fn settings(&self) -> Result<TeleopSettings> {
        if self.reaction_ms > 1000 || self.lag_ms > 1000 {
            bail!("--reaction-ms and --lag-ms are at most 1000: a slower hand is not teleoperating");
        }
        let robot = load_robot(&self.sim.robot, &Endpoints::default())?;
        Ok(TeleopSettings {
            root: self.sim.root.clone(),
            robot: with_camera_size(&robot, self.camera_size),
            tasks: self.sim.tasks(),
            episodes: self.episodes,
            first_seed: self.first_seed,
            out: self.out.clone(),
            record_hz: self.rate,
            lag: HumanLag {
                reaction: std::time::Duration::from_millis(self.reaction_ms),
                time_constant: std::time::Duration::from_millis(self.lag_ms),
            },
        })
    }
}

#[derive(Debug, Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub sim: SimArgs,
    /// Model artifact directory (its image size sets the cameras').
    #[arg(long, required_unless_present = "oracle", conflicts_with = "oracle")]
    pub model: Option<PathBuf>,
    /// Drive the arms with an oracle instead of a model, through the same path.
    #[arg(long, value_enum)]
    pub oracle: Option<OracleFlag>,
    /// What the oracle's targets are.
    #[arg(long, value_enum, default_value_t = TargetsFlag::Commanded)]
    pub oracle_targets: TargetsFlag,
    /// The oracle's steps per chunk.
    #[arg(long, default_value_t = 8)]
    pub oracle_horizon: usize,
    /// With --oracle: also run this model artifact on every observation, its chunks measured
    /// against the oracle's and never executed (what the model predicts on the expert's path).
    #[arg(long, requires = "oracle")]
    pub shadow: Option<PathBuf>,
    /// With --oracle replay: replay the episodes of this teleoperated store (`flowactor teleop`)
    /// as commanded, each on the seed its teleop.json lists, instead of the expert's own.
    #[arg(long, requires = "oracle", conflicts_with = "shadow")]
    pub recording: Option<PathBuf>,
    #[arg(long, default_value_t = 50)]
    pub episodes: u32,
    /// First seed: pick seeds the demonstrations did not use.
    #[arg(long, default_value_t = 1000)]
    pub first_seed: u64,
    #[command(flatten)]
    pub policy: PolicyArgs,
    /// Write an image strip of each task's first episode into this folder.
    #[arg(long)]
    pub strip: Option<PathBuf>,
}

/// An artifact's image size as a camera size (width, height), and its execution.
fn artifact_camera(model: &std::path::Path) -> Result<([u32; 2], ExecutionSpec)> {
    let m = artifact_manifest(model)?;
    let [h, w] = m.image_size;
    Ok(([u32::try_from(w)?, u32::try_from(h)?], m.execution))
}

impl EvalArgs {
    /// The sim crate's settings, or why these flags do not make one.
    pub fn settings(&self) -> Result<EvalSettings> {
        let robot = load_robot(&self.sim.robot, &Endpoints::default())?;
        let (driver, size, spec) = match (&self.model, self.oracle) {
            (Some(model), _) => {
                let (size, spec) = artifact_camera(model)?;
                (Driver::Model(model.clone()), size, spec)
            }
            (None, Some(kind)) => {
                let o = OracleSettings {
                    kind: kind.into(),
                    targets: self.oracle_targets.into(),
                    horizon: self.oracle_horizon,
                };
                // An oracle does not look at the images: small frames keep rendering cheap,
                // unless a model beside it does (whose chunk timing the oracle's then takes).
                // At the trained pace: the shadow compares the model's poses step by step with
                // the expert's at training's step, and the oracle replays the expert at its own
                // speed; a manifest's faster pace only schedules the model's own execution.
                let (size, spec) = match &self.shadow {
                    Some(m) => {
                        let (size, spec) = artifact_camera(m)?;
                        (size, ExecutionSpec { pace: 1.0, ..spec })
                    }
                    None => (ORACLE_CAMERA_SIZE, ExecutionSpec::default()),
                };
                match &self.recording {
                    Some(store) if o.kind == flowactor_sim::oracle::OracleKind::Replay => {
                        (Driver::Recorded(o, store.clone()), size, spec)
                    }
                    Some(_) => bail!("--recording replays a store: it takes --oracle replay"),
                    None => (Driver::Oracle(o, self.shadow.clone()), size, spec),
                }
            }
            (None, None) => bail!("eval needs --model or --oracle"),
        };
        let robot = with_camera_size(&robot, Some(size));
        let (chunk_step, choices) = self.policy.execution.resolve(&spec)?;
        let control = ControlSettings::from_robot(&robot, choices);
        let p = self.policy.adapter_options(chunk_step);
        Ok(EvalSettings {
            root: self.sim.root.clone(),
            robot,
            driver,
            tasks: self.sim.tasks(),
            episodes: self.episodes,
            first_seed: self.first_seed,
            camera_every: self.sim.camera_every,
            engine: p.engine,
            threads: p.threads,
            pin_workers: p.pin_workers,
            kernel: p.kernel,
            weights: p.weights,
            seed: p.seed,
            chunk_step,
            control,
            strip_dir: self.strip.clone(),
        })
    }
}
