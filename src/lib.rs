//! The `flowactor` command: a thin layer over the crates.
//!
//! - `flowactor demo`: the main job on an embedded default (no robot, no router): validates
//!   every configuration, checks the geometry core (and against the official 3DFA reference case
//!   when `shared/` is present), then runs the committed policy on a committed recorded episode
//!   through the bridge and, when the simulator's environment exists, in closed loop
//!   ([`demo`], [`demo_loop`]).
//! - `flowactor check FILE...`: validate configuration files.
//! - `flowactor record`, `replay`, `run`, `frames-gateway`, `bench-transport` ([`robot`]): the robot workflow over
//!   the bridge; [`policy`] plugs a model artifact into the bridge's `ChunkSource` trait.
//! - `flowactor demos`, `eval` ([`sim`]): scripted demonstrations and closed-loop evaluation in
//!   the simulated ALOHA.
//!
//! Everything here reports; nothing here computes what the crates compute.

pub mod demo;
pub mod demo_loop;
pub mod policy;
pub mod robot;
pub mod sim;

use std::path::Path;

use anyhow::{Context, Result, bail};
use flowactor_runtime::config::train::TrainingSetup;
use flowactor_runtime::config::{PolicyConfig, RobotConfig, load};

/// What a configuration file describes, recognised by a key only that kind has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConfigKind {
    Robot,
    Policy,
    Training,
}

impl ConfigKind {
    /// Recognises a file by its top-level keys.
    pub fn detect(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read", path.display()))?;
        let table: toml::Table = text.parse().with_context(|| format!("{}: not valid TOML", path.display()))?;
        Ok(if table.contains_key("arms") {
            ConfigKind::Robot
        } else if table.contains_key("embedding_dim") {
            ConfigKind::Policy
        } else if table.contains_key("optimizer") {
            ConfigKind::Training
        } else {
            bail!("{}: not a flowactor configuration (no `arms`, `embedding_dim` or `optimizer` key)", path.display())
        })
    }
}

/// Validates one configuration file, returning a one-line summary.
pub fn check_config(path: &Path) -> Result<String> {
    Ok(match ConfigKind::detect(path)? {
        ConfigKind::Robot => {
            let r: RobotConfig = load(path)?;
            flowactor_bridge::run::check_runnable(&r).with_context(|| path.display().to_string())?;
            format!(
                "robot `{}`: {} camera(s), {} arm(s), control {} Hz",
                r.name,
                r.cameras.len(),
                r.arms.len(),
                r.rates.control_hz
            )
        }
        ConfigKind::Policy => {
            let p: PolicyConfig = load(path)?;
            format!(
                "policy `{}`: {:?} backbone, C = {}, {} camera(s), N = {} scene tokens, M = {} sampled, horizon {}",
                p.name,
                p.backbone,
                p.embedding_dim,
                p.cameras.len(),
                p.scene_tokens(),
                p.sampled_tokens(),
                p.horizon
            )
        }
        ConfigKind::Training => {
            let s = TrainingSetup::load(path)?;
            format!(
                "training: policy `{}`, {:?} targets, batch {}, {} steps",
                s.policy.name, s.train.dataset.targets, s.train.batch_size, s.train.steps
            )
        }
    })
}
