//! The `flowactor` command line: parses, dispatches to the crates' jobs and reports. See the
//! library docs for what each subcommand does.

use std::process::ExitCode;

use anyhow::Result;
use clap::Parser;
use flowactor::cli::{Cli, Command};
use flowactor::robot;

fn dispatch(command: Command) -> Result<()> {
    match command {
        Command::Demo { root } => flowactor_sim::demo::run(&root).map(|_| ()),
        Command::Check { files } => files.iter().try_for_each(|f| {
            let summary = flowactor_bridge::jobs::check::check_config(f)?;
            println!("ok  {}: {summary}", f.display());
            Ok(())
        }),
        Command::Record(a) => robot::record(&a),
        Command::Import(a) => robot::import(&a),
        Command::FramesGateway(a) => robot::frames_gateway(&a),
        Command::Replay(a) => robot::replay(&a),
        Command::Run(a) => robot::run(&a),
        Command::Enable(a) => robot::enable(&a),
        Command::Demos(a) => flowactor_sim::demos::record_demos(&a.settings()?).map(|_| ()),
        Command::Teleop(a) => flowactor_sim::teleop::teleoperate(&a.settings()?).map(|_| ()),
        Command::Eval(a) => flowactor_sim::eval::evaluate(&a.settings()?).map(|_| ()),
        Command::BenchTransport(a) => robot::bench_transport(&a),
    }
}

/// Logs on stderr, ours and Zenoh's, filtered by `RUST_LOG` (default: flowactor's at info,
/// the libraries' errors; `RUST_LOG=flowactor=info,zenoh=info` shows Zenoh's sessions too).
fn init_logs() {
    use std::io::IsTerminal;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("error,flowactor=info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_target(false)
        .try_init();
}

fn main() -> ExitCode {
    init_logs();
    match dispatch(Cli::parse().command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", flowactor_runtime::report::error_chain(e.as_ref()));
            ExitCode::FAILURE
        }
    }
}
