//! The 3D FlowMatch Actor in Burn, one file per component, names following the official module
//! tree (so checkpoint keys map one to one):
//!
//! | file | component | official key prefix |
//! |---|---|---|
//! | [`clip_rn50`] | CLIP RN50 trunk (frozen) | `encoder.backbone` |
//! | [`fpn`] | feature pyramid truncated at stride 8 | `encoder.feature_pyramid` |
//! | [`compact`] | flowactor's compact backbone | `encoder.compact_backbone` (ours) |
//! | [`encoder`] | language, vision-language attention, proprioception, DBS | `encoder` |
//! | [`dbs`] | density-biased sampling | |
//! | [`head`] | the denoiser | `prediction_head` |
//! | [`layers`] | attention, feed-forward, AdaLN | |
//! | [`position`] | sinusoid and 3D rotary encodings | |
//! | [`vars`] | random init or checkpoint tensors, by key | |
//!
//! [`FlowMatchActor`] ties them with the trajectory encoder and the rectified-flow sampler:
//! x_1 = noise, then K Euler steps from t = 1 to 0 (`x <- x - dt v(x, t)`), the gripper from the
//! last call; positions are un-normalised with the workspace bounds and 6D rotations turned into
//! quaternions (xyzw) by the runtime geometry core.

pub mod clip_rn50;
pub mod compact;
pub mod dbs;
pub mod encoder;
pub mod flops;
pub mod fpn;
pub mod head;
pub mod layers;
pub mod position;
pub mod vars;

use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Tensor, TensorData};
use flowactor_runtime::config::PolicyConfig;
use flowactor_runtime::geometry::rot6d_to_quat_xyzw;

pub use encoder::{EncoderOutput, ObservationBatch};
use vars::{Init, Vars};

use crate::import::{Checkpoint, ImportError, check_unused};

/// Width of the noisy trajectory: normalised xyz (3) + 6D rotation (6).
pub const ACTION_DIM: usize = 9;
/// Denoiser output width: velocity (9) + openness logit (1).
pub const OUTPUT_DIM: usize = 10;

/// Why a forward pass could not run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ModelError {
    #[error("{what}: expected shape {expected:?}, got {got:?}")]
    Shape { what: &'static str, expected: Vec<usize>, got: Vec<usize> },
    #[error("predicted rotation of step {step}, hand {hand} is degenerate: {reason}")]
    Rotation { step: usize, hand: usize, reason: String },
    #[error("model record: {0}")]
    Record(String),
    #[error("reading a tensor back from the device failed: {0}")]
    Readback(String),
}

/// The whole policy.
#[derive(Module, Debug)]
pub struct FlowMatchActor {
    pub(crate) encoder: encoder::Encoder,
    pub(crate) traj_encoder: Linear,
    pub(crate) prediction_head: head::PredictionHead,
    /// (2, 3): workspace min and max, world metres. Not trained.
    pub(crate) workspace_normalizer: Param<Tensor<2>>,
    pub(crate) nhand: usize,
    pub(crate) horizon: usize,
    pub(crate) steps: usize,
    pub(crate) scene_tokens: usize,
}

/// A sampled trajectory (B, T, nhand, 8): xyz metres, quaternion xyzw, openness in [0, 1].
#[derive(Debug, Clone)]
pub struct Trajectory {
    pub values: Vec<f32>,
    pub shape: [usize; 4],
    /// The denoiser output of the first Euler step (t = 1), (B, T, nhand, 10), for parity checks.
    pub first_step: Tensor<4>,
}

impl FlowMatchActor {
    /// A randomly initialised model (seed the device first for a reproducible one).
    pub fn random(cfg: &PolicyConfig, workspace: ([f32; 3], [f32; 3]), device: &Device) -> Self {
        let vars = Vars::random(device);
        // Random initialisation has no fallible source.
        let mut model = Self::build(&vars, cfg).unwrap_or_else(|e| unreachable!("random init failed: {e}"));
        model.set_workspace(workspace);
        model
    }

    /// The model with the tensors of an official checkpoint.
    pub fn from_checkpoint(cfg: &PolicyConfig, checkpoint: Checkpoint, device: &Device) -> Result<Self, ImportError> {
        let vars = Vars::checkpoint(checkpoint, device);
        let model = Self::build(&vars, cfg)?;
        check_unused(&vars.unused_keys())?;
        Ok(model)
    }

    fn build(vars: &Vars, cfg: &PolicyConfig) -> Result<Self, ImportError> {
        Ok(Self {
            encoder: encoder::Encoder::new(&vars.pp("encoder"), cfg)?,
            traj_encoder: vars.pp("traj_encoder").linear(ACTION_DIM, cfg.embedding_dim)?,
            prediction_head: head::PredictionHead::new(&vars.pp("prediction_head"), cfg)?,
            workspace_normalizer: vars.frozen("workspace_normalizer", [2, 3], Init::Zeros)?,
            nhand: cfg.nhand,
            horizon: cfg.horizon,
            steps: cfg.denoising_steps,
            scene_tokens: cfg.scene_tokens(),
        })
    }

    /// Saves the weights (and workspace bounds) as a Burn record (burnpack).
    pub fn save(&self, path: impl AsRef<std::path::Path>) -> Result<(), ModelError> {
        self.clone()
            .save_file(path.as_ref())
            .map_err(|e| ModelError::Record(format!("{}: {e}", path.as_ref().display())))
    }

    /// Loads a record saved by [`FlowMatchActor::save`] for the same policy config.
    pub fn load(cfg: &PolicyConfig, path: impl AsRef<std::path::Path>, device: &Device) -> Result<Self, ModelError> {
        let path = path.as_ref();
        let err = |e: String| ModelError::Record(format!("{}: {e}", path.display()));
        // Read the whole file now: a record loaded lazily from disk fails later, mid-run, if the
        // file is replaced or removed.
        let bytes = std::fs::read(path).map_err(|e| err(e.to_string()))?;
        let record = burn::store::ModuleRecord::from_bytes(burn::tensor::Bytes::from_bytes_vec(bytes))
            .map_err(|e| err(e.to_string()))?;
        Self::random(cfg, ([-1.0; 3], [1.0; 3]), device).try_load_record(record).map_err(|e| err(e.to_string()))
    }

    /// Replaces the workspace bounds (computed from a training set).
    pub fn set_workspace(&mut self, (min, max): ([f32; 3], [f32; 3])) {
        let device = self.workspace_normalizer.val().device();
        let data = TensorData::new([min, max].concat(), [2, 3]);
        self.workspace_normalizer = Param::from_tensor(Tensor::from_data(data, &device)).set_require_grad(false);
    }

    /// The workspace bounds (min, max).
    pub fn workspace(&self) -> Result<([f32; 3], [f32; 3]), ModelError> {
        let v = read(self.workspace_normalizer.val())?;
        Ok(([v[0], v[1], v[2]], [v[3], v[4], v[5]]))
    }

    /// Trainable parameters (the frozen CLIP trunk, buffers and workspace bounds not counted).
    pub fn trainable_parameters(&self) -> usize {
        let frozen = self.encoder.frozen_parameters() + self.workspace_normalizer.num_params();
        self.num_params() - frozen
    }

    /// Runs the encoder once for an observation.
    pub fn encode(&self, obs: &ObservationBatch) -> Result<EncoderOutput, ModelError> {
        let [b, _, _, _, _] = obs.rgb.dims();
        let got = obs.scene_xyz.dims().to_vec();
        if got != [b, self.scene_tokens, 3] {
            return Err(ModelError::Shape { what: "scene_xyz", expected: vec![b, self.scene_tokens, 3], got });
        }
        Ok(self.encoder.forward(obs))
    }

    /// One denoising step: x_t (B, T, nhand, 9) at time t (B,) -> (B, T, nhand, 10).
    pub fn denoise(&self, x_t: Tensor<4>, t: Tensor<1>, enc: &EncoderOutput) -> Tensor<4> {
        let [b, horizon, nhand, _] = x_t.dims();
        let traj = self.prediction_head.embed_hands(self.traj_encoder.forward(x_t.clone()));
        let xyz = self.denormalize(x_t.narrow(3, 0, 3)).reshape([b, horizon * nhand, 3]);
        self.prediction_head.forward(traj, xyz, t, enc).reshape([b, horizon, nhand, OUTPUT_DIM])
    }

    /// Normalised positions (.., 3) to world metres.
    fn denormalize(&self, n: Tensor<4>) -> Tensor<4> {
        let ws = self.workspace_normalizer.val();
        let min = ws.clone().narrow(0, 0, 1).reshape([1, 1, 1, 3]);
        let max = ws.narrow(0, 1, 1).reshape([1, 1, 1, 3]);
        (n + 1.0) * 0.5 * (max - min.clone()) + min
    }

    /// Samples a trajectory from `noise` (B, T, nhand, 9), the sample at t = 1.
    pub fn sample(&self, obs: &ObservationBatch, noise: Tensor<4>) -> Result<Trajectory, ModelError> {
        let [b, t, h, d] = noise.dims();
        if [t, h, d] != [self.horizon, self.nhand, ACTION_DIM] {
            return Err(ModelError::Shape {
                what: "noise",
                expected: vec![b, self.horizon, self.nhand, ACTION_DIM],
                got: noise.dims().to_vec(),
            });
        }
        let enc = self.encode(obs)?;
        self.sample_from(&enc, noise)
    }

    /// Samples a trajectory from `noise` (B, T, nhand, 9) on given encoder outputs (another
    /// engine's density-biased sample, for example).
    pub fn sample_from(&self, enc: &EncoderOutput, noise: Tensor<4>) -> Result<Trajectory, ModelError> {
        let [b, t, h, _] = noise.dims();
        let device = noise.device();
        let mut x = noise;
        let mut first_step = None;
        let mut logits = None;
        for k in 0..self.steps {
            let t_now = (self.steps - k) as f32 / self.steps as f32;
            let t_next = (self.steps - k - 1) as f32 / self.steps as f32;
            let out = self.denoise(x.clone(), Tensor::<1>::full([b], t_now, &device), enc);
            let v = out.clone().narrow(3, 0, ACTION_DIM);
            logits = Some(out.clone().narrow(3, ACTION_DIM, 1));
            if first_step.is_none() {
                first_step = Some(out);
            }
            x = x - v * f64::from(t_now - t_next);
        }
        let (Some(first_step), Some(logits)) = (first_step, logits) else {
            unreachable!("the policy config guarantees at least one denoising step")
        };
        let xyz = read(self.denormalize(x.clone().narrow(3, 0, 3)))?;
        let rot = read(x.narrow(3, 3, 6))?;
        let open = read(sigmoid(logits))?;
        let mut values = Vec::with_capacity(b * t * h * 8);
        for i in 0..b * t * h {
            let mut r6 = [0.0f32; 6];
            r6.copy_from_slice(&rot[i * 6..i * 6 + 6]);
            let q = rot6d_to_quat_xyzw(r6).map_err(|e| ModelError::Rotation {
                step: (i / h) % t,
                hand: i % h,
                reason: e.to_string(),
            })?;
            values.extend_from_slice(&xyz[i * 3..i * 3 + 3]);
            values.extend_from_slice(&q);
            values.push(open[i]);
        }
        Ok(Trajectory { values, shape: [b, t, h, 8], first_step })
    }
}

/// A tensor's values on the host.
pub(crate) fn read<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>, ModelError> {
    t.into_data().try_into_vec::<f32>().map_err(|e| ModelError::Readback(format!("{e:?}")))
}
