//! `flowactor-export`: import, train, export, check and inspect 3D FlowMatch Actor policies
//! (`--help` lists the commands and their flags).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use burn::tensor::Device;
use clap::{Parser, Subcommand};
use flowactor_export::cli;
use flowactor_export::import::Checkpoint;
use flowactor_export::model::{FlowMatchActor, flops};
use flowactor_export::train::{self, TrainOptions};
use flowactor_runtime::artifact::ExecutionSpec;
use flowactor_runtime::config::{PolicyConfig, load};

#[derive(Debug, Parser)]
#[command(name = "flowactor-export", version, about = "Train, import and export 3D FlowMatch Actor policies")]
struct Cli {
    /// Compute device (cuda and wgpu only in builds with that feature).
    #[arg(long, global = true, value_enum, default_value_t = cli::Device::Cpu)]
    device: cli::Device,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Read an official 3DFA checkpoint (.pth) into the Burn model and save a Burn record.
    Import {
        /// The official checkpoint (`{"weight": {"module.<key>": tensor}}`).
        #[arg(long)]
        checkpoint: PathBuf,
        /// Policy file matching the checkpoint (e.g. configs/policy/peract2.toml).
        #[arg(long)]
        config: PathBuf,
        /// Where to write the Burn record (burnpack).
        #[arg(long)]
        out: PathBuf,
    },
    /// Train a policy as a training file describes it (checkpoints, log.csv and loss.png go to
    /// its output_dir).
    Train {
        /// The training file (e.g. configs/train/compact-sim.toml).
        #[arg(long)]
        config: PathBuf,
        /// Continue from the latest checkpoint in the output folder.
        #[arg(long)]
        resume: bool,
        /// Hide the progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Time training steps of a policy on random inputs: median and p99 step time, samples/s.
    BenchTrain {
        /// Policy file (e.g. configs/policy/compact.toml).
        #[arg(long)]
        config: PathBuf,
        #[arg(long, default_value_t = 8)]
        batch: usize,
        /// Keep only the first N cameras of the policy.
        #[arg(long, default_value_t = 1)]
        cameras: usize,
        #[arg(long, default_value_t = 20)]
        steps: usize,
        #[arg(long, default_value_t = 3)]
        warmup: usize,
        /// Also time the steps with Burn running the frozen CLIP trunk (training runs it on the
        /// native plan), in the same run, and print the ratio.
        #[arg(long)]
        compare_trunk: bool,
    },
    /// Trace a Burn record to a model artifact: encoder.onnx, denoiser.onnx, manifest.toml.
    Export {
        /// Burn record (from `import`), or a training checkpoint folder (`runs/.../step-N`).
        #[arg(long)]
        checkpoint: PathBuf,
        /// The policy file the record was made with.
        #[arg(long)]
        config: PathBuf,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// Instruction tokens the encoder takes (static shape). Default: the --instructions
        /// table's, else the fallback features' 8.
        #[arg(long)]
        text_tokens: Option<usize>,
        /// The instruction features the policy was trained with (the training file's
        /// `dataset.instructions` table): the artifact carries them, so `flowactor run
        /// --instruction` can pick one by name.
        #[arg(long)]
        instructions: Option<PathBuf>,
        /// Time between the trajectory's poses: the training's trajectory_interval / fps
        /// (recorded into the manifest, which `flowactor run` and `eval` execute by).
        #[arg(long, default_value_t = 100.0)]
        chunk_step_ms: f64,
        /// Schedule the chunk's poses this many times faster than the trajectory step (1: as
        /// trained). 1.176 (85 ms for a 100 ms step) measured best for the compact sim policy
        /// (docs/BENCHMARKS.md).
        #[arg(long, default_value_t = 1.0)]
        pace: f64,
        /// How long a new chunk takes to blend in.
        #[arg(long, default_value_t = 100.0)]
        blend_ms: f64,
        /// Chunks averaged per scheduled pose (temporal ensembling; 1: the newest alone). 8, every
        /// chunk of 8 poses at the 10 Hz replan that still plans for the instant, measured best
        /// for the learned compact policy (docs/BENCHMARKS.md).
        #[arg(long, default_value_t = 8)]
        ensemble: usize,
        /// Gripper command. The threshold measured best for the learned compact policy
        /// (docs/BENCHMARKS.md, "The gripper open or closed").
        #[arg(long, value_enum, default_value_t = cli::Gripper::Threshold)]
        gripper: cli::Gripper,
        /// The controller's IK continuity (the weight of the joint distance from the warm start
        /// against the pose error; 0: the exact solution). 1e-3 measured best for the learned
        /// compact policy (docs/BENCHMARKS.md).
        #[arg(long, default_value_t = 1e-3)]
        ik_continuity: f64,
    },
    /// Open an artifact with tract, run it on random inputs, and optionally compare with Burn.
    Check {
        /// The artifact directory.
        artifact: PathBuf,
        /// Also run this Burn record (made with the artifact's policy config) and compare.
        #[arg(long)]
        compare: Option<PathBuf>,
    },
    /// Print an artifact's native plans (encoder, then denoiser) as the runtime compiles them
    /// for this machine: sizes, where inputs and outputs live, every step with its kernel and
    /// multiply-adds.
    Plan {
        /// The artifact directory.
        artifact: PathBuf,
        /// The kernels to plan for (default: FLOWACTOR_KERNEL, else the best this CPU runs).
        #[arg(long, value_enum)]
        kernel: Option<cli::Kernel>,
        /// Threads the plan runs on (per-thread scratch is sized by it).
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Print the plans as drafted, before arena placement: each step's values (ids and
        /// shapes) instead of where they live.
        #[arg(long)]
        draft: bool,
    },
    /// Print a policy's parameter count and FLOPs per observation.
    Info {
        #[arg(long)]
        config: PathBuf,
        /// Instruction tokens assumed for the FLOP count.
        #[arg(long, default_value_t = 16)]
        text_len: usize,
    },
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", flowactor_runtime::report::error_chain(e.as_ref()));
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    let device: Device = cli.device.open().map_err(anyhow::Error::msg)?;
    match cli.command {
        Command::Import { checkpoint, config, out } => {
            let cfg: PolicyConfig = load(&config)?;
            let ckpt = Checkpoint::from_pth(&checkpoint)?;
            let tensors = ckpt.len();
            let model = FlowMatchActor::from_checkpoint(&cfg, ckpt, &device)
                .with_context(|| format!("{} does not fit {}", checkpoint.display(), config.display()))?;
            model.save(&out)?;
            let (min, max) = model.workspace()?;
            println!(
                "imported {} ({tensors} tensors) as policy `{}`: {} trainable parameters, workspace {min:?} .. {max:?}\nsaved {}",
                checkpoint.display(),
                cfg.name,
                model.trainable_parameters(),
                out.display()
            );
        }
        Command::Export {
            checkpoint,
            config,
            out,
            text_tokens,
            instructions,
            chunk_step_ms,
            blend_ms,
            ensemble,
            gripper,
            ik_continuity,
            pace,
        } => {
            let cfg: PolicyConfig = load(&config)?;
            let bank = match &instructions {
                Some(p) => Some(flowactor_export::language::InstructionBank::load(p, cfg.text_dim)?),
                None => None,
            };
            let text_tokens = match (text_tokens, &bank) {
                (Some(n), _) => n,
                (None, Some(b)) => match b.token_counts()[..] {
                    [n] => n,
                    ref lts => anyhow::bail!(
                        "--instructions: entries have {lts:?} tokens; the encoder takes one count (pad them to one length)"
                    ),
                },
                (None, None) => flowactor_export::language::FALLBACK_TOKENS,
            };
            let gripper = gripper.into();
            let execution = ExecutionSpec { chunk_step_ms, blend_ms, ensemble, gripper, ik_continuity, pace };
            execution.validate().map_err(|(key, reason)| anyhow::anyhow!("--{}: {reason}", key.replace('_', "-")))?;
            // A training checkpoint folder holds its weights as model.bpk.
            let record = if checkpoint.is_dir() { checkpoint.join("model.bpk") } else { checkpoint.clone() };
            let model = FlowMatchActor::load(&cfg, &record, &device)?;
            let m = flowactor_export::onnx::export_with(&model, &cfg, text_tokens, execution, bank.as_ref(), &out)?;
            println!(
                "exported policy `{}` to {}: {} cameras, {} instruction tokens, encoder {} inputs / {} outputs, denoiser {} inputs",
                cfg.name,
                out.display(),
                m.cameras.len(),
                m.text_tokens,
                m.graphs.encoder.inputs.len(),
                m.graphs.encoder.outputs.len(),
                m.graphs.denoiser.inputs.len()
            );
        }
        Command::Check { artifact, compare } => {
            let burn = match &compare {
                Some(record) => {
                    let m = flowactor_runtime::artifact::Artifact::open(&artifact)?.manifest;
                    Some(FlowMatchActor::load(&m.policy, record, &device)?)
                }
                None => None,
            };
            let report = flowactor_export::onnx::check::check(&artifact, None, burn.as_ref())?;
            println!(
                "{}: manifest, checksums and declared shapes verified; tract ran encoder + {} denoising steps in {:.0} ms, all outputs finite",
                artifact.display(),
                report.manifest.denoising_steps,
                report.tract_ms
            );
            if let Some(c) = &report.comparison {
                for (what, err) in &c.errors {
                    println!("  {what:<28} relative L2 error vs Burn {err:.2e}");
                }
                println!("  density-biased sample vs Burn: {}", c.sample);
                if !c.sample.only_near_ties(c.sample.samples / 10) {
                    anyhow::bail!(
                        "tract's and Burn's density-biased samples differ beyond near-ties of the scores: {}",
                        c.sample
                    );
                }
                if c.worst() > 1e-4 {
                    anyhow::bail!("tract and Burn differ by {:.2e} (bound 1e-4)", c.worst());
                }
            }
        }
        Command::Train { config, resume, quiet } => {
            let opts = TrainOptions { device, progress: !quiet, resume, stop_at: None };
            let report = train::train(&config, &opts).with_context(|| format!("training {}", config.display()))?;
            let first = report.losses.first().copied().unwrap_or(f32::NAN);
            let last = report.losses.last().copied().unwrap_or(f32::NAN);
            println!(
                "trained to step {}: loss {first:.4} -> {last:.4}, {:.1} samples/s (median)",
                report.step, report.samples_per_s
            );
            if let Some((step, v)) = report.validations.last() {
                println!(
                    "validation at step {step}: loss {:.4}, positions within 1 cm {:.1}%",
                    v.loss,
                    100.0 * v.pos_acc_1cm
                );
            }
            if let Some(c) = &report.checkpoint {
                println!("checkpoint {}; log and loss curve in {}", c.display(), report.output_dir.display());
            }
        }
        Command::BenchTrain { config, batch, cameras, steps, warmup, compare_trunk } => {
            let mut cfg: PolicyConfig = load(&config)?;
            cfg.cameras.truncate(cameras.max(1));
            let what = format!("{} ({} camera)", cfg.name, cfg.cameras.len());
            let r = train::bench::bench(&cfg, batch, warmup, steps, &device, true)?;
            println!("{}", r.summary(&what));
            if compare_trunk {
                let burn = train::bench::bench(&cfg, batch, warmup, steps, &device, false)?;
                println!("{}", burn.summary(&format!("{what}, frozen trunk in Burn")));
                println!("native trunk: {:.2}x the samples/s of Burn's", r.samples_per_s() / burn.samples_per_s());
            }
        }
        Command::Plan { artifact, kernel, threads, draft } => {
            let kernel = kernel.map(flowactor_runtime::KernelKind::from);
            let options = flowactor_runtime::RuntimeOptions { threads, kernel, ..Default::default() };
            let policy = flowactor_runtime::Policy::load(&artifact, options)
                .with_context(|| format!("opening the artifact {}", artifact.display()))?;
            let plans = if draft { policy.describe_draft() } else { policy.describe() };
            let [encoder, denoiser] = plans.context("the artifact did not plan on the native engine")?;
            let kind = policy.kernel().map_or("none".to_owned(), |k| k.name().to_owned());
            println!("encoder ({kind} kernels, {threads} thread(s)):\n{encoder}");
            println!(
                "denoiser, run {} times per step (the steps marked skip only the first):\n{denoiser}",
                policy.manifest().denoising_steps
            );
        }
        Command::Info { config, text_len } => {
            let cfg: PolicyConfig = load(&config)?;
            let model = FlowMatchActor::random(&cfg, ([-1.0; 3], [1.0; 3]), &device);
            let f = flops::estimate(&cfg, text_len);
            println!("policy `{}`: {} trainable parameters", cfg.name, model.trainable_parameters());
            println!(
                "FLOPs: backbone {:.2} G, rest of encoder {:.2} G, denoising step {:.3} G, per observation ({} steps) {:.2} G",
                f.backbone / 1e9,
                f.encoder_rest / 1e9,
                f.denoising_step / 1e9,
                cfg.denoising_steps,
                f.per_observation(cfg.denoising_steps) / 1e9
            );
        }
    }
    Ok(())
}
