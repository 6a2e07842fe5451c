//! The `flowactor` command: parse, dispatch, report.
//!
//! The root crate holds no job of its own. [`cli`] defines the subcommands and their flags and
//! validates them into the crates' settings; [`robot`] runs the robot's subcommands (`record`,
//! `replay`, `run`, `enable`, `frames-gateway`, `bench-transport`) on the bridge's jobs
//! (`flowactor_bridge::jobs`) with a Zenoh session, a stop flag on Ctrl-C and progress bars;
//! `check` is the bridge's configuration check; `demo`, `demos` and `eval` are the simulator
//! crate's (`flowactor_sim`). The package also owns the end-to-end tests in `tests/`, which drive
//! every crate together. [`terminal`] is `enable`'s terminal: raw mode and the first key.
//!
//! What it must never do: compute what the crates compute, or validate a flag anywhere but in
//! [`cli`].

pub mod cli;
pub mod robot;
pub mod terminal;
