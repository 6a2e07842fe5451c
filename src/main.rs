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
        Command::FramesGateway(a) => robot::frames_gateway(&a),
        Command::Replay(a) => robot::replay(&a),
        Command::Run(a) => robot::run(&a),
        Command::Demos(a) => flowactor_sim::demos::record_demos(&a.settings()?).map(|_| ()),
        Command::Eval(a) => flowactor_sim::eval::evaluate(&a.settings()?).map(|_| ()),
        Command::BenchTransport(a) => robot::bench_transport(&a),
    }
}

fn main() -> ExitCode {
    match dispatch(Cli::parse().command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", flowactor_runtime::report::error_chain(e.as_ref()));
            ExitCode::FAILURE
        }
    }
}
