//! The training file: dataset, optimiser, loss, noise and augmentation settings.
//!
//! Defaults in `configs/train/` are the official PerAct2 recipe (AdamW 0.9/0.95, lr 1e-4
//! constant, global-norm clipping at 10, loss 30/10/1, logit-normal t with std 1.5) scaled to
//! what a CPU can train.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::{ConfigError, Invalid, PolicyConfig, Validate, at_least, fraction, load, non_negative, ordered, positive};

/// Which on-disk layout the dataset uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DatasetLayout {
    /// Episodes recorded by `flowactor record` (time-major arrays, `meta/episode_ends`).
    Flowactor,
    /// The official 3DFA zarr rows (one observation per keyframe).
    #[serde(rename = "3dfa")]
    ThreeDfa,
}

/// What the policy learns to predict.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Targets {
    /// The next keypose (PerAct2 rule); needs `horizon = 1`.
    Keypose,
    /// The next `horizon` poses, `trajectory_interval` frames apart.
    Trajectory,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetConfig {
    /// Zarr store, relative to the training file.
    pub path: PathBuf,
    pub layout: DatasetLayout,
    pub targets: Targets,
    /// Frames between consecutive trajectory targets.
    pub trajectory_interval: usize,
    /// Fraction of episodes held out for validation.
    pub validation_fraction: f64,
    /// Safetensors file mapping instructions to CLIP features; absent = the per-task fallback.
    pub instructions: Option<PathBuf>,
}

/// Learning-rate schedule.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Schedule {
    Constant,
    Cosine,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimizerConfig {
    pub learning_rate: f64,
    pub betas: [f64; 2],
    /// Applied to weight matrices only (0 on biases and norm parameters).
    pub weight_decay: f64,
    pub schedule: Schedule,
    pub warmup_steps: usize,
    /// Global gradient-norm clip (over all parameters together).
    pub grad_clip_norm: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossConfig {
    /// Weight of the L1 loss on position velocity.
    pub position: f64,
    /// Weight of the L1 loss on 6D rotation velocity.
    pub rotation: f64,
    /// Weight of the BCE loss on openness.
    pub openness: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AugmentationConfig {
    pub enabled: bool,
    /// Per-camera random zoom range.
    pub scale: [f64; 2],
    /// Probability of zooming a camera's image.
    pub probability: f64,
}

/// A training run.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Policy file, relative to the training file.
    pub policy: PathBuf,
    pub dataset: DatasetConfig,
    pub batch_size: usize,
    pub steps: usize,
    pub seed: u64,
    pub optimizer: OptimizerConfig,
    pub loss: LossConfig,
    /// Standard deviation of the logit-normal distribution of t.
    pub logit_normal_std: f64,
    pub augmentation: AugmentationConfig,
    /// Margin added around the training positions' bounds (metres).
    pub workspace_buffer: f64,
    pub checkpoint_every: usize,
    pub validate_every: usize,
    /// Checkpoints, logs and curves go here, relative to the training file.
    pub output_dir: PathBuf,
    /// Fine-tune: start from the weights and workspace bounds of this checkpoint folder or model
    /// artifact (a folder with `manifest.toml`; relative to the training file), with a fresh
    /// optimiser, schedule and step count. A resumed run ignores
    /// it: the run's own checkpoint already holds what it started from.
    #[serde(default)]
    pub init: Option<PathBuf>,
}

impl Validate for TrainConfig {
    fn validate(&self) -> Result<(), Invalid> {
        at_least("batch_size", self.batch_size, 1)?;
        at_least("steps", self.steps, 1)?;
        at_least("dataset.trajectory_interval", self.dataset.trajectory_interval, 1)?;
        fraction("dataset.validation_fraction", self.dataset.validation_fraction, false)?;
        let o = &self.optimizer;
        positive("optimizer.learning_rate", o.learning_rate)?;
        fraction("optimizer.betas[0]", o.betas[0], false)?;
        fraction("optimizer.betas[1]", o.betas[1], false)?;
        non_negative("optimizer.weight_decay", o.weight_decay)?;
        positive("optimizer.grad_clip_norm", o.grad_clip_norm)?;
        if o.warmup_steps >= self.steps {
            return Err(Invalid::new(
                "optimizer.warmup_steps",
                format!("{} is not below steps = {}", o.warmup_steps, self.steps),
            ));
        }
        non_negative("loss.position", self.loss.position)?;
        non_negative("loss.rotation", self.loss.rotation)?;
        non_negative("loss.openness", self.loss.openness)?;
        positive("logit_normal_std", self.logit_normal_std)?;
        let a = &self.augmentation;
        positive("augmentation.scale[0]", a.scale[0])?;
        ordered("augmentation.scale", a.scale[0], a.scale[1])?;
        fraction("augmentation.probability", a.probability, true)?;
        non_negative("workspace_buffer", self.workspace_buffer)?;
        at_least("checkpoint_every", self.checkpoint_every, 1)?;
        at_least("validate_every", self.validate_every, 1)
    }
}

/// A training file with its policy file, both validated and checked against each other.
#[derive(Debug, Clone)]
pub struct TrainingSetup {
    pub train: TrainConfig,
    pub policy: PolicyConfig,
    /// The policy file as resolved.
    pub policy_path: PathBuf,
}

impl TrainingSetup {
    /// Loads `path` and the policy file it names (relative paths resolve against the training
    /// file's folder).
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        let path = path.as_ref();
        let train: TrainConfig = load(path)?;
        let policy_path = resolve(path, &train.policy);
        let policy: PolicyConfig = load(&policy_path)?;
        if train.dataset.targets == Targets::Keypose && policy.horizon != 1 {
            return Err(Invalid::new(
                "dataset.targets",
                format!(
                    "keypose targets need horizon = 1, but {} has horizon = {}",
                    policy_path.display(),
                    policy.horizon
                ),
            )
            .into_error(path));
        }
        Ok(Self { train, policy, policy_path })
    }
}

/// `relative` as seen from the folder of `file`.
pub fn resolve(file: &Path, relative: &Path) -> PathBuf {
    if relative.is_absolute() { relative.to_path_buf() } else { file.parent().unwrap_or(Path::new(".")).join(relative) }
}
