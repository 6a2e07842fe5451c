//! Forming a batch: raw samples (uint8 images, f16 depth) to the model's inputs and the loss's
//! targets. Depth goes to world points with `runtime::geometry::unproject` and points to token
//! positions with `lift_point_map`, the code the robot runs; trajectories are normalised with the
//! model's workspace bounds and rotations turned to 6D with the runtime's conversion.

use burn::tensor::{Device, Tensor, TensorData};
use flowactor_runtime::config::PolicyConfig;
use flowactor_runtime::config::policy::TOKEN_STRIDE;
use flowactor_runtime::config::train::AugmentationConfig;
use flowactor_runtime::geometry::{PinholeCamera, Workspace, lift_point_map, quat_xyzw_to_rot6d, unproject};
use half::f16;
use nalgebra::{Matrix3, Matrix4};

use super::augment::zoom;
use super::{DataError, Dataset, RawSample};
use crate::language::{InstructionBank, fallback_features};
use crate::model::{ACTION_DIM, ObservationBatch};
use crate::train::rng::Rng;

/// A batch on the host, in the model's layouts.
#[derive(Debug, Clone)]
pub struct Batch {
    pub size: usize,
    /// (B, ncam, 3, H, W) in [0, 1].
    pub rgb: Vec<f32>,
    /// (B, N, 3) token positions, world metres.
    pub xyz: Vec<f32>,
    /// (B, Lt, text_dim).
    pub text: Vec<f32>,
    pub text_len: usize,
    /// (B, nhist, nhand, 8).
    pub proprio: Vec<f32>,
    /// (B, T, nhand, 9): normalised xyz and 6D rotation, x_0 of the flow.
    pub x0: Vec<f32>,
    /// (B, T, nhand, 1) in {0, 1}.
    pub open: Vec<f32>,
    /// (B, T, nhand, 3) target positions in metres, for accuracy.
    pub target_xyz: Vec<f32>,
    /// Invalid depth pixels over the batch.
    pub invalid_pixels: usize,
}

/// Builds batches for one policy and workspace.
#[derive(Debug)]
pub struct Batcher {
    cfg: PolicyConfig,
    workspace: Workspace,
    augmentation: Option<AugmentationConfig>,
    language: Option<InstructionBank>,
}

impl Batcher {
    pub fn new(
        cfg: &PolicyConfig,
        workspace: Workspace,
        augmentation: Option<AugmentationConfig>,
        language: Option<InstructionBank>,
    ) -> Self {
        Self { cfg: cfg.clone(), workspace, augmentation: augmentation.filter(|a| a.enabled), language }
    }

    /// Instruction features (Lt, text_dim).
    fn text(&self, instruction: &str) -> Result<(usize, Vec<f32>), DataError> {
        match &self.language {
            Some(bank) => {
                let (lt, f) = bank.get(instruction)?;
                Ok((lt, f.to_vec()))
            }
            None => {
                let f = fallback_features(instruction, self.cfg.text_dim);
                Ok((f.len() / self.cfg.text_dim, f))
            }
        }
    }

    /// Forms a batch; `rng` draws the augmentation (None: no augmentation, as at validation).
    pub fn make(&self, ds: &Dataset, samples: &[RawSample], mut rng: Option<&mut Rng>) -> Result<Batch, DataError> {
        let cfg = &self.cfg;
        let [h, w] = cfg.image_size;
        let px = h * w;
        let ncam = cfg.cameras.len();
        let tokens = cfg.tokens_per_camera();
        let b = samples.len();
        let mut out = Batch {
            size: b,
            rgb: Vec::with_capacity(b * ncam * 3 * px),
            xyz: vec![0.0; b * ncam * tokens * 3],
            text: Vec::new(),
            text_len: 0,
            proprio: Vec::with_capacity(b * cfg.nhist * cfg.nhand * 8),
            x0: Vec::with_capacity(b * cfg.horizon * cfg.nhand * ACTION_DIM),
            open: Vec::with_capacity(b * cfg.horizon * cfg.nhand),
            target_xyz: Vec::with_capacity(b * cfg.horizon * cfg.nhand * 3),
            invalid_pixels: 0,
        };
        let mut points = vec![0.0f32; 3 * px];
        let mut image = vec![0.0f32; 3 * px];
        let mut scratch = Vec::new();
        for (s, sample) in samples.iter().enumerate() {
            let bad = |reason: String| DataError::Sample { index: s, reason };
            for c in 0..ncam {
                let k = &sample.intrinsics[c * 9..(c + 1) * 9];
                let e = &sample.extrinsics[c * 16..(c + 1) * 16];
                let camera = PinholeCamera::new(w, h, &Matrix3::from_row_slice(k), &Matrix4::from_row_slice(e))
                    .map_err(|err| bad(format!("camera {}: {err}", cfg.cameras[c])))?;
                let depth: &[f16] = &sample.depth[c * px..(c + 1) * px];
                let stats = unproject(
                    &camera,
                    flowactor_runtime::geometry::DepthImage::F16Metres(depth),
                    ds.depth_range,
                    ds.invalid,
                    &mut points,
                )
                .map_err(|err| bad(err.to_string()))?;
                out.invalid_pixels += stats.invalid;
                for (dst, &src) in image.iter_mut().zip(&sample.rgb[c * 3 * px..(c + 1) * 3 * px]) {
                    *dst = f32::from(src) / 255.0;
                }
                if let (Some(aug), Some(rng)) = (&self.augmentation, rng.as_deref_mut()) {
                    // Draw both numbers always, so the stream does not depend on the outcome.
                    let (coin, u) = (rng.uniform(), rng.uniform());
                    if coin < aug.probability {
                        let scale = (aug.scale[0] + u * (aug.scale[1] - aug.scale[0])) as f32;
                        let (ix, rest) = image.split_at_mut(px);
                        let (iy, iz) = rest.split_at_mut(px);
                        let (px_, rest) = points.split_at_mut(px);
                        let (py, pz) = rest.split_at_mut(px);
                        zoom(&mut [ix, iy, iz, px_, py, pz], h, w, scale, &mut scratch);
                    }
                }
                out.rgb.extend_from_slice(&image);
                let at = (s * ncam + c) * tokens * 3;
                lift_point_map(&points, h, w, TOKEN_STRIDE, &mut out.xyz[at..at + tokens * 3])
                    .map_err(|err| bad(err.to_string()))?;
            }
            let (lt, text) = self.text(&sample.instruction)?;
            if s == 0 {
                out.text_len = lt;
            } else if lt != out.text_len {
                return Err(bad(format!(
                    "instruction `{}` has {lt} feature tokens, the batch {}: use features of one length",
                    sample.instruction, out.text_len
                )));
            }
            out.text.extend_from_slice(&text);
            out.proprio.extend_from_slice(&sample.proprio);
            for pose in sample.targets.chunks_exact(8) {
                let mut xyz = [pose[0], pose[1], pose[2]];
                out.target_xyz.extend_from_slice(&xyz);
                self.workspace.normalize_in_place(&mut xyz).map_err(|err| bad(err.to_string()))?;
                let r6 =
                    quat_xyzw_to_rot6d([pose[3], pose[4], pose[5], pose[6]]).map_err(|err| bad(err.to_string()))?;
                out.x0.extend_from_slice(&xyz);
                out.x0.extend_from_slice(&r6);
                out.open.push(if pose[7] > 0.5 { 1.0 } else { 0.0 });
            }
        }
        Ok(out)
    }
}

impl Batch {
    /// The model's inputs on `device`.
    pub fn observation(&self, cfg: &PolicyConfig, device: &Device) -> ObservationBatch {
        let b = self.size;
        let [h, w] = cfg.image_size;
        let ncam = cfg.cameras.len();
        let t = |v: &[f32], shape: Vec<usize>| TensorData::new(v.to_vec(), shape);
        ObservationBatch {
            rgb: Tensor::from_data(t(&self.rgb, vec![b, ncam, 3, h, w]), device),
            scene_xyz: Tensor::from_data(t(&self.xyz, vec![b, cfg.scene_tokens(), 3]), device),
            text: Tensor::from_data(t(&self.text, vec![b, self.text_len, cfg.text_dim]), device),
            proprio: Tensor::from_data(t(&self.proprio, vec![b, cfg.nhist, cfg.nhand, 8]), device),
            trunk: None,
            dropout: None,
        }
    }

    /// x_0 (B, T, nhand, 9) and openness (B, T, nhand, 1) on `device`.
    pub fn targets(&self, cfg: &PolicyConfig, device: &Device) -> (Tensor<4>, Tensor<4>) {
        let (b, t, n) = (self.size, cfg.horizon, cfg.nhand);
        (
            Tensor::from_data(TensorData::new(self.x0.clone(), [b, t, n, ACTION_DIM]), device),
            Tensor::from_data(TensorData::new(self.open.clone(), [b, t, n, 1]), device),
        )
    }
}
