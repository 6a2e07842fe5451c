//! The `flowactor` command line. See the library docs for what each subcommand does.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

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
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
