//! `flowactor check`: configuration files and model artifacts recognised, loaded and validated.
//!
//! What it is for: telling a robot, policy or training file apart by a key only that kind has,
//! loading it with the runtime's validation, and for a robot file also what only the bridge can
//! know ([`check_runnable`], and whether its Zenoh session is exposed to the network); an artifact
//! (its folder or its manifest.toml) opened and verified as `run` opens it; each gives a
//! one-line summary.
//!
//! What it must never do: write a file, or call a file valid that `flowactor run`, `eval` or
//! training would refuse at load.

use std::path::{Path, PathBuf};

use flowactor_runtime::artifact::{Artifact, ArtifactError};
use flowactor_runtime::config::train::TrainingSetup;
use flowactor_runtime::config::{ConfigError, PolicyConfig, RobotConfig, load};

use crate::transport::{Unrunnable, check_runnable};

/// What a configuration file describes, recognised by a key only that kind has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConfigKind {
    Robot,
    Policy,
    Training,
    /// A model artifact: a folder with a manifest.toml, or the manifest itself.
    Artifact,
}

/// Why a file is not a usable configuration.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CheckError {
    #[error("{}: cannot read: {source}", .file.display())]
    Read {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: not valid TOML: {message}", .file.display())]
    NotToml { file: PathBuf, message: String },
    #[error("{}: not a flowactor configuration (no `arms`, `embedding_dim` or `optimizer` key)", .file.display())]
    Unknown { file: PathBuf },
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Artifact(#[from] ArtifactError),
    #[error("{}: {source}", .file.display())]
    Unrunnable {
        file: PathBuf,
        #[source]
        source: Unrunnable,
    },
}

impl ConfigKind {
    /// Recognises a file by its top-level keys.
    pub fn detect(path: &Path) -> Result<Self, CheckError> {
        if path.is_dir() {
            return Ok(ConfigKind::Artifact);
        }
        let text =
            std::fs::read_to_string(path).map_err(|source| CheckError::Read { file: path.to_path_buf(), source })?;
        let table: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| CheckError::NotToml { file: path.to_path_buf(), message: e.to_string() })?;
        Ok(if table.contains_key("arms") {
            ConfigKind::Robot
        } else if table.contains_key("embedding_dim") {
            ConfigKind::Policy
        } else if table.contains_key("optimizer") {
            ConfigKind::Training
        } else if table.contains_key("graphs") && table.contains_key("format_version") {
            ConfigKind::Artifact
        } else {
            return Err(CheckError::Unknown { file: path.to_path_buf() });
        })
    }
}

/// Validates one configuration file, returning a one-line summary.
pub fn check_config(path: &Path) -> Result<String, CheckError> {
    Ok(match ConfigKind::detect(path)? {
        ConfigKind::Robot => {
            let r: RobotConfig = load(path)?;
            check_runnable(&r).map_err(|source| CheckError::Unrunnable { file: path.to_path_buf(), source })?;
            let network = match (
                crate::transport::zenoh_io::network_exposure(&r.transport.zenoh),
                &r.transport.zenoh.config,
            ) {
                (None, _) => "loopback only".to_owned(),
                (Some(_), Some(c)) => format!("reachable, secured by {}", c.display()),
                (Some(why), None) => {
                    format!(
                        "reachable without access control ({why}): run, record and frames-gateway refuse it without --insecure"
                    )
                }
            };
            format!(
                "robot `{}`: {} camera(s), {} arm(s), control {} Hz; network: {network}",
                r.name,
                r.cameras.len(),
                r.arms.len(),
                r.rates.control_hz
            )
        }
        ConfigKind::Artifact => {
            let dir = if path.is_dir() { path } else { path.parent().unwrap_or(Path::new(".")) };
            let a = Artifact::open(dir)?;
            format!(
                "artifact `{}`: policy `{}`, {} camera(s), horizon {}, graphs verified",
                dir.display(),
                a.manifest.policy.name,
                a.manifest.cameras.len(),
                a.manifest.horizon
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
