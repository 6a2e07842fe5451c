//! `flowactor-export`: import official checkpoints (and, next, train and export models).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use burn::tensor::Device;
use clap::{Parser, Subcommand};
use flowactor_export::import::Checkpoint;
use flowactor_export::model::{FlowMatchActor, flops};
use flowactor_runtime::config::{PolicyConfig, load};

#[derive(Debug, Parser)]
#[command(name = "flowactor-export", version, about = "Train, import and export 3D FlowMatch Actor policies")]
struct Cli {
    /// Compute device: cpu, or cuda / wgpu in builds with that feature.
    #[arg(long, global = true, default_value = "cpu")]
    device: String,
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
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    let device: Device = flowactor_export::device(&cli.device).map_err(anyhow::Error::msg)?;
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
