//! `flowactor-bench-transport`: one-way latency of 256x256 RGB-D frames between two processes
//! (the same benchmark as `flowactor bench-transport`; see `flowactor_bridge::bench`).
//!
//! ```text
//! flowactor-bench-transport [--frames 300] [--rate 100]
//! ```
//! Prints a Markdown table. Loopback only, multicast off.

use std::process::ExitCode;

use flowactor_bridge::bench;

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("--child") && args.len() == 6 {
        let (frames, rate) = (args[4].parse().unwrap_or(0), args[5].parse().unwrap_or(1.0));
        return match bench::child(&args[2], &args[3], frames, rate) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("bench child {}: {e}", args[2]);
                ExitCode::FAILURE
            }
        };
    }
    let (mut frames, mut rate) = (300u64, 100.0f64);
    let mut it = args.iter().skip(1);
    while let Some(a) = it.next() {
        let v = it.next().and_then(|v| v.parse::<f64>().ok());
        match (a.as_str(), v) {
            ("--frames", Some(v)) if v >= 1.0 => frames = v as u64,
            ("--rate", Some(v)) if v > 0.0 => rate = v,
            _ => {
                eprintln!("usage: flowactor-bench-transport [--frames N] [--rate HZ]");
                return ExitCode::from(2);
            }
        }
    }
    let exe = match std::env::current_exe() {
        Ok(e) => e,
        Err(e) => {
            eprintln!("flowactor-bench-transport: cannot find its own executable to start the publisher: {e}");
            return ExitCode::FAILURE;
        }
    };
    print!("{}", bench::run(&[exe.into_os_string()], frames, rate));
    ExitCode::SUCCESS
}
