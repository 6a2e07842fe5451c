//! The `flowactor` command line. See the library docs for what each subcommand does.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};
use flowactor::robot::{self, Endpoints};
use flowactor_bridge::clock::Nanos;
use flowactor_bridge::control::ExecutionChoices;
use flowactor_runtime::artifact::{ExecutionSpec, GripperSpec};

#[derive(Debug, Parser)]
#[command(name = "flowactor", version, about = "3D FlowMatch Actor on a Mobile ALOHA")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the main job on the embedded default: no robot, no router.
    Demo {
        /// Repository root (where configs/ lives).
        #[arg(long, default_value = ".")]
        root: PathBuf,
    },
    /// Validate configuration files (robot, policy or training; recognised by their keys).
    Check {
        #[arg(required = true)]
        files: Vec<PathBuf>,
    },
    /// Record an episode from the robot's cameras and joint states into a zarr episode store.
    Record {
        #[command(flatten)]
        robot: RobotArgs,
        /// The store to create (docs/DATASET.md).
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        instruction: String,
        /// Stop after this many frames.
        #[arg(long)]
        frames: Option<u64>,
        /// Stop after this many seconds.
        #[arg(long)]
        seconds: Option<f64>,
        /// Frames per second (default: the robot's control rate).
        #[arg(long)]
        rate: Option<f64>,
        /// Frames the writer may lag behind before frames are dropped (and counted).
        #[arg(long, default_value_t = 32)]
        queue: usize,
        /// Print `flushed N` on stdout whenever frame N is on disk.
        #[arg(long)]
        print_flushed: bool,
    },
    /// Serve the drivers' Zenoh camera images over iceoryx2 shared memory to every reader on this
    /// host (`run` and `record` with `transport.shared_memory_frames = true`).
    FramesGateway {
        #[command(flatten)]
        robot: RobotArgs,
        /// Largest capture-time gap between a colour image and the depth image it is paired with.
        #[arg(long, default_value_t = 60.0)]
        alignment_ms: f64,
        /// Stop after this many frames, all cameras together (default: until Ctrl-C).
        #[arg(long)]
        frames: Option<u64>,
        /// Stop after this many seconds (default: until Ctrl-C).
        #[arg(long)]
        seconds: Option<f64>,
    },
    /// Publish a recorded episode on the drivers' topics (Zenoh, or iceoryx2 frames).
    Replay {
        #[command(flatten)]
        robot: RobotArgs,
        /// The episode store.
        #[arg(long)]
        store: PathBuf,
        /// Episode index (default: the last finished one).
        #[arg(long)]
        episode: Option<usize>,
        /// Publish frames back to back instead of at the recorded rate.
        #[arg(long)]
        as_fast_as_possible: bool,
        /// Play the episode this many times.
        #[arg(long, default_value_t = 1)]
        repeat: u32,
        /// Wait at most this many seconds for subscribers before the first frame.
        #[arg(long, default_value_t = 3.0)]
        wait_for_subscribers: f64,
    },
    /// Run a policy artifact on the robot: inputs, policy thread, safety, commands at the servo rate.
    Run {
        #[command(flatten)]
        robot: RobotArgs,
        /// Model artifact directory (flowactor-export export).
        #[arg(long)]
        model: PathBuf,
        /// The task's instruction: a name in the artifact's instruction table (an unknown one is
        /// refused with the table's names), or any text for the fallback features.
        #[arg(long)]
        instruction: String,
        /// Take the instruction's features from this table (safetensors, (tokens, 512) f32 per
        /// instruction; docs/ARTIFACT.md) instead of the artifact's.
        #[arg(long)]
        instruction_features: Option<PathBuf>,
        #[command(flatten)]
        policy: PolicyArgs,
        /// Largest spread of capture stamps in one observation.
        #[arg(long, default_value_t = 60.0)]
        alignment_ms: f64,
        /// Stop after this many seconds (default: until Ctrl-C).
        #[arg(long)]
        seconds: Option<f64>,
        /// Also record the run's inputs into this new store.
        #[arg(long)]
        record: Option<PathBuf>,
    },
    /// Scripted demonstrations in the simulated ALOHA (lockstep), recorded into an episode store.
    Demos {
        #[command(flatten)]
        sim: SimArgs,
        /// The store to create.
        #[arg(long)]
        out: PathBuf,
        /// Successful episodes per task.
        #[arg(long, default_value_t = 50)]
        episodes: u32,
        #[arg(long, default_value_t = 0)]
        first_seed: u64,
        /// Camera (and recorded) width and height (default: the robot file's).
        #[arg(long, value_parser = parse_size)]
        camera_size: Option<[u32; 2]>,
        /// Also write the episodes the expert failed.
        #[arg(long)]
        keep_failures: bool,
        /// Push the executed tool poses off the plan by a drifting offset of this root mean
        /// square (millimetres), recording the unperturbed plan as the target (0: no noise).
        #[arg(long, default_value_t = 0.0)]
        noise_mm: f64,
        /// The drifting offset's rotation, root mean square (degrees).
        #[arg(long, default_value_t = 0.0)]
        noise_deg: f64,
        /// The drift's correlation time (seconds).
        #[arg(long, default_value_t = 1.0)]
        noise_correlation_s: f64,
        /// Keep the drift on through grasps and releases, so the hands close off the objects'
        /// centres and the rest of each demonstration makes up for it (default: quiet there).
        #[arg(long)]
        noise_through_grasps: bool,
        /// Insertion: how far past its seated depth the expert pushes the peg (millimetres, 0 to
        /// 50). Deeper, and a policy that aims for the demonstrations' mean hand separation still
        /// seats a peg held off centre.
        #[arg(long, default_value_t = 1e3 * flowactor::sim::expert::INSERTION_PRESS)]
        press_mm: f64,
    },
    /// Closed-loop evaluation of a model artifact (or an oracle) in the simulated ALOHA (lockstep).
    Eval {
        #[command(flatten)]
        sim: SimArgs,
        /// Model artifact directory (its image size sets the cameras').
        #[arg(long, required_unless_present = "oracle", conflicts_with = "oracle")]
        model: Option<PathBuf>,
        /// Drive the arms with an oracle instead of a model, through the same path: `replay` (the
        /// expert's episode of the seed, by time), `nearest` (its tick nearest the observed
        /// state), `noisy-nearest` (nearest with 5 mm / 3 degree noise per chunk).
        #[arg(long)]
        oracle: Option<flowactor::sim::oracle::OracleKind>,
        /// What the oracle's targets are: `commanded` (the expert's commands) or `measured` (the
        /// poses the arm reached, as the episode store records them).
        #[arg(long, default_value = "commanded")]
        oracle_targets: flowactor::sim::oracle::Targets,
        /// The oracle's steps per chunk.
        #[arg(long, default_value_t = 8)]
        oracle_horizon: usize,
        /// With --oracle: also run this model artifact on every observation, its chunks measured
        /// against the oracle's and never executed (what the model predicts on the expert's path).
        #[arg(long, requires = "oracle")]
        shadow: Option<PathBuf>,
        #[arg(long, default_value_t = 50)]
        episodes: u32,
        /// First seed: pick seeds the demonstrations did not use.
        #[arg(long, default_value_t = 1000)]
        first_seed: u64,
        #[command(flatten)]
        policy: PolicyArgs,
        /// Write an image strip of each task's first episode into this folder.
        #[arg(long)]
        strip: Option<PathBuf>,
    },
    /// One-way latency of 256x256 RGB-D frames over iceoryx2 and Zenoh, next to the raw library floor.
    BenchTransport {
        #[arg(long, default_value_t = 300)]
        frames: u64,
        #[arg(long, default_value_t = 100.0)]
        rate: f64,
        /// Frame size, WxH (a RealSense's colour stream by default).
        #[arg(long, default_value = "640x480")]
        size: flowactor_bridge::bench::FrameSize,
        /// Internal: the publishing child (mode, argument, frames, rate, size).
        #[arg(long, num_args = 5, hide = true)]
        child: Option<Vec<String>>,
    },
}

/// Camera frames of an oracle's evaluation (width, height).
const ORACLE_CAMERA_SIZE: [u32; 2] = [64, 64];

/// How the controller executes chunks (`run`, `eval`); each left out keeps the artifact's
/// `execution` (an oracle: the defaults).
#[derive(Debug, Args)]
struct ExecutionArgs {
    /// Time between the policy's trajectory steps (training's trajectory_interval / fps).
    #[arg(long)]
    chunk_step_ms: Option<f64>,
    /// Schedule the chunk's poses this many times faster than training's step (1: as trained).
    #[arg(long)]
    pace: Option<f64>,
    /// How long a new chunk takes to blend in.
    #[arg(long)]
    blend_ms: Option<f64>,
    /// IK warm start: `previous-command` (default) or `previous-solution`.
    #[arg(long)]
    ik_seed: Option<String>,
    /// IK continuity: weight of the joint distance from the warm start against the pose error
    /// (0: the exact solution; near the wrist singularity a small change of orientation then
    /// swings forearm_roll and wrist_rotate).
    #[arg(long)]
    ik_continuity: Option<f64>,
    /// How a step too fast for a joint is shortened: `uniform` (the whole step; default) or
    /// `per-joint`.
    #[arg(long)]
    velocity_limit: Option<String>,
    /// How chunks combine: `blend` (newest wins, blended in) or `ensemble:N` (mean of the newest N).
    #[arg(long)]
    execution: Option<String>,
    /// Gripper command: `threshold` (open or closed, with hysteresis) or `continuous`.
    #[arg(long)]
    gripper: Option<GripperSpec>,
}

impl ExecutionArgs {
    /// The artifact's `spec` with these flags over it: the chunk step and the controller's choices.
    fn resolve(&self, spec: &ExecutionSpec) -> anyhow::Result<(Nanos, ExecutionChoices)> {
        use flowactor_bridge::control::{IkSeed, MAX_ENSEMBLE};
        use flowactor_bridge::safety::VelocityLimit;
        let mut spec = *spec;
        if let Some(v) = self.chunk_step_ms {
            spec.chunk_step_ms = v;
        }
        if let Some(v) = self.pace {
            spec.pace = v;
        }
        if let Some(v) = self.blend_ms {
            spec.blend_ms = v;
        }
        if let Some(v) = &self.execution {
            spec.ensemble = match v.split_once(':') {
                None if v == "blend" => 1,
                Some(("ensemble", n)) => match n.parse::<usize>() {
                    Ok(chunks) if (1..=MAX_ENSEMBLE).contains(&chunks) => chunks,
                    _ => anyhow::bail!("--execution `{v}`: N must be 1..={MAX_ENSEMBLE}"),
                },
                _ => anyhow::bail!("--execution `{v}`: expected blend or ensemble:N"),
            };
        }
        if let Some(g) = self.gripper {
            spec.gripper = g;
        }
        spec.validate().map_err(|(key, reason)| anyhow::anyhow!("--{}: {reason}", key.replace('_', "-")))?;
        let (chunk_step, mut choices) = flowactor::policy::execution_choices(&spec);
        if let Some(v) = &self.ik_seed {
            choices.ik_seed = match v.as_str() {
                "previous-solution" => IkSeed::PreviousSolution,
                "previous-command" => IkSeed::PreviousCommand,
                o => anyhow::bail!("--ik-seed `{o}`: expected previous-solution or previous-command"),
            };
        }
        if let Some(v) = self.ik_continuity {
            if !(v.is_finite() && v >= 0.0) {
                anyhow::bail!("--ik-continuity {v}: expected a finite weight, 0 or more");
            }
            choices.ik_continuity = v;
        }
        if let Some(v) = &self.velocity_limit {
            choices.velocity_limit = match v.as_str() {
                "per-joint" => VelocityLimit::PerJoint,
                "uniform" => VelocityLimit::Uniform,
                o => anyhow::bail!("--velocity-limit `{o}`: expected per-joint or uniform"),
            };
        }
        Ok((chunk_step, choices))
    }
}

/// How a command runs a model artifact (`run`, `eval`).
#[derive(Debug, Args)]
struct PolicyArgs {
    #[command(flatten)]
    execution: ExecutionArgs,
    /// Seed of the denoising noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Executor: `native` (the runtime's allocation-free static plan) or `tract` (reference).
    #[arg(long, default_value = "native")]
    engine: String,
    /// Threads of the native plan (0: all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Pin the native plan's worker threads, one allowed core each after the first (Linux).
    #[arg(long)]
    pin_workers: bool,
    /// The native plan's kernels: `avx512`, `avx2`, `neon` or `portable` (default: the
    /// FLOWACTOR_KERNEL environment variable, else the best this CPU runs). A kind this CPU
    /// cannot run is refused at load.
    #[arg(long)]
    kernel: Option<flowactor_runtime::KernelKind>,
    /// How the native plan stores its weights: `f32` (default), `f16` (half the memory), `int8`
    /// (the 1x1 convolutions in 8-bit integers: a ResNet trunk's bulk, about twice as fast on
    /// AVX2) or `int8-winograd` (the Winograd 3x3 products too: faster again, for more
    /// trajectory error); docs/BENCHMARKS.md gives their speed and trajectory error.
    #[arg(long, default_value = "f32")]
    weights: flowactor_runtime::WeightPrecision,
}

#[derive(Debug, Args)]
struct SimArgs {
    /// The simulated robot's file.
    #[arg(long, default_value = "configs/aloha-sim.toml")]
    robot: PathBuf,
    /// Tasks, comma-separated: transfer_cube, insertion.
    #[arg(long, value_delimiter = ',', default_value = "transfer_cube,insertion")]
    tasks: Vec<String>,
    /// Control ticks between camera frames (5: 10 Hz, the policy's rate).
    #[arg(long, default_value_t = 5)]
    camera_every: u32,
    /// Repository root (where sim/ lives).
    #[arg(long, default_value = ".")]
    root: PathBuf,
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
struct RobotArgs {
    /// The robot file (configs/...).
    #[arg(long)]
    robot: PathBuf,
    /// Zenoh endpoints to connect to, replacing the robot file's (repeatable).
    #[arg(long)]
    connect: Vec<String>,
    /// Zenoh endpoints to listen on, replacing the robot file's (repeatable).
    #[arg(long)]
    listen: Vec<String>,
    /// ROS 2 distribution of the drivers: `humble` or `jazzy` (type hashes in keys).
    #[arg(long, default_value = "humble")]
    ros: String,
}

impl RobotArgs {
    fn endpoints(&self) -> Endpoints {
        let given = |v: &Vec<String>| (!v.is_empty()).then(|| v.clone());
        Endpoints { connect: given(&self.connect), listen: given(&self.listen) }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Demo { root } => flowactor::demo::run(&root).map(|_| ()),
        Command::Check { files } => files.iter().try_for_each(|f| {
            let summary = flowactor::check_config(f)?;
            println!("ok  {}: {summary}", f.display());
            Ok(())
        }),
        Command::FramesGateway { robot: r, alignment_ms, frames, seconds } => {
            robot::frames_gateway(&robot::GatewayArgs {
                endpoints: r.endpoints(),
                robot: r.robot,
                ros: r.ros,
                alignment_ms,
                frames,
                seconds,
            })
        }
        Command::Record { robot: r, out, instruction, frames, seconds, rate, queue, print_flushed } => {
            robot::record(&robot::RecordArgs {
                endpoints: r.endpoints(),
                robot: r.robot,
                out,
                instruction,
                frames,
                seconds,
                rate,
                ros: r.ros,
                queue,
                print_flushed,
            })
        }
        Command::Replay { robot: r, store, episode, as_fast_as_possible, repeat, wait_for_subscribers } => {
            robot::replay(&robot::ReplayArgs {
                endpoints: r.endpoints(),
                robot: r.robot,
                store,
                episode,
                as_fast_as_possible,
                repeat,
                ros: r.ros,
                wait_for_subscribers,
            })
        }
        Command::Run {
            robot: r,
            model,
            instruction,
            instruction_features,
            policy: p,
            alignment_ms,
            seconds,
            record,
        } => (|| {
            let spec = flowactor::policy::artifact_manifest(&model)?.execution;
            let (chunk_step, execution) = p.execution.resolve(&spec)?;
            robot::run(&robot::RunArgs {
                endpoints: r.endpoints(),
                robot: r.robot,
                model,
                instruction,
                instruction_features,
                ros: r.ros,
                chunk_step,
                execution,
                alignment_ms,
                seconds,
                seed: p.seed,
                engine: p.engine,
                threads: p.threads,
                pin_workers: p.pin_workers,
                kernel: p.kernel,
                weights: p.weights,
                record,
            })
        })(),
        Command::Demos {
            sim,
            out,
            episodes,
            first_seed,
            camera_size,
            keep_failures,
            noise_mm,
            noise_deg,
            noise_correlation_s,
            noise_through_grasps,
            press_mm,
        } => (|| {
            if !(0.0..=50.0).contains(&press_mm) {
                anyhow::bail!("--press-mm {press_mm}: the insertion expert presses 0 to 50 mm past the seat");
            }
            let noise = (noise_mm != 0.0 || noise_deg != 0.0)
                .then(|| {
                    flowactor::sim::expert::ToolNoise::new(
                        noise_mm / 1000.0,
                        noise_deg.to_radians(),
                        noise_correlation_s,
                    )
                    .map(|n| flowactor::sim::expert::ToolNoise { through_grasps: noise_through_grasps, ..n })
                })
                .transpose()?;
            if noise_through_grasps && noise.is_none() {
                anyhow::bail!("--noise-through-grasps needs a drift to keep on: set --noise-mm or --noise-deg");
            }
            let robot = flowactor::robot::load_robot(&sim.robot, &Endpoints::default())?;
            flowactor::sim::demos::record_demos(&flowactor::sim::demos::DemoSettings {
                root: sim.root,
                robot: flowactor::sim::with_camera_size(&robot, camera_size),
                tasks: sim.tasks,
                episodes,
                max_attempts: episodes.saturating_mul(2),
                first_seed,
                camera_every: sim.camera_every,
                out,
                keep_failures,
                noise,
                insertion_press: press_mm / 1000.0,
            })
            .map(|_| ())
        })(),
        Command::Eval {
            sim,
            model,
            oracle,
            oracle_targets,
            oracle_horizon,
            shadow,
            episodes,
            first_seed,
            policy: p,
            strip,
        } => (|| {
            use flowactor::sim::eval::{Driver, OracleSettings};
            let robot = flowactor::robot::load_robot(&sim.robot, &Endpoints::default())?;
            let (driver, robot, spec) = match (model, oracle) {
                (Some(model), _) => {
                    let m = flowactor::policy::artifact_manifest(&model)?;
                    let [h, w] = m.image_size;
                    let size = [u32::try_from(w)?, u32::try_from(h)?];
                    (Driver::Model(model), flowactor::sim::with_camera_size(&robot, Some(size)), m.execution)
                }
                (None, Some(kind)) => {
                    let o = OracleSettings { kind, targets: oracle_targets, horizon: oracle_horizon };
                    // An oracle does not look at the images: small frames keep rendering cheap,
                    // unless a model beside it does (whose chunk timing the oracle's then takes).
                    // At the trained pace: the shadow compares the model's poses step by step with
                    // the expert's at training's step, and the oracle replays the expert at its own
                    // speed; a manifest's faster pace only schedules the model's own execution.
                    let (size, spec) = match &shadow {
                        Some(m) => {
                            let m = flowactor::policy::artifact_manifest(m)?;
                            let [h, w] = m.image_size;
                            ([u32::try_from(w)?, u32::try_from(h)?], ExecutionSpec { pace: 1.0, ..m.execution })
                        }
                        None => (ORACLE_CAMERA_SIZE, ExecutionSpec::default()),
                    };
                    let robot = flowactor::sim::with_camera_size(&robot, Some(size));
                    (Driver::Oracle(o, shadow), robot, spec)
                }
                (None, None) => anyhow::bail!("eval needs --model or --oracle"),
            };
            let engine = p.engine.parse().map_err(|e: String| anyhow::anyhow!("--engine: {e}"))?;
            let (chunk_step, choices) = p.execution.resolve(&spec)?;
            let control = flowactor_bridge::control::ControlSettings::from_robot(&robot, choices);
            flowactor::sim::eval::evaluate(&flowactor::sim::eval::EvalSettings {
                root: sim.root,
                robot,
                driver,
                tasks: sim.tasks,
                episodes,
                first_seed,
                camera_every: sim.camera_every,
                engine,
                threads: p.threads,
                pin_workers: p.pin_workers,
                kernel: p.kernel,
                weights: p.weights,
                seed: p.seed,
                chunk_step,
                control,
                strip_dir: strip,
            })
            .map(|_| ())
        })(),
        Command::BenchTransport { child: Some(c), .. } => {
            let (frames, rate) = (c[2].parse().unwrap_or(0), c[3].parse().unwrap_or(1.0));
            match c[4].parse() {
                Ok(size) => robot::bench_child(&c[0], &c[1], frames, rate, size),
                Err(e) => Err(anyhow::anyhow!("bench child: {e}")),
            }
        }
        Command::BenchTransport { frames, rate, size, child: None } => robot::bench_transport(frames, rate, size),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", flowactor_runtime::report::error_chain(e.as_ref()));
            ExitCode::FAILURE
        }
    }
}
