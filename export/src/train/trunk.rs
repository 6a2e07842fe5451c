//! The frozen CLIP trunk on the runtime's native plan during training.
//!
//! Why: the trunk has no trainable parameter and its BatchNorm uses running statistics, so its
//! output is a pure function of the image. Burn's CPU backend spent about 0.8 s per 256x256 image
//! on it (most of a PerAct2-size training step); the native plan, the one the robot runs, takes
//! about 65 ms. The features enter the model as constants (`ObservationBatch::trunk`), so gradients
//! are the same; the result agrees with Burn's trunk to f32 rounding (tested below).
//!
//! It must never be used for a trunk that trains (the compact backbone), and is built once per
//! run: the trunk's weights never change.

use burn::tensor::{Device, Tensor, TensorData};
use flowactor_runtime::StaticGraph;

use crate::model::FlowMatchActor;
use crate::train::TrainError;

/// The trunk's three outputs: channels and stride.
const LEVELS: [(usize, usize); 3] = [(512, 8), (1024, 16), (2048, 32)];

/// The planned trunk for images of one size.
#[derive(Debug)]
pub struct NativeTrunk {
    graph: StaticGraph,
    h: usize,
    w: usize,
}

impl NativeTrunk {
    /// Plans `model`'s trunk for `h x w` images on `threads` threads; `None` when the model has
    /// no frozen trunk (the compact backbone).
    pub fn new(model: &FlowMatchActor, h: usize, w: usize, threads: usize) -> Result<Option<Self>, TrainError> {
        let internal = |e: String| TrainError::Internal(format!("native trunk: {e}"));
        let Some(proto) = crate::onnx::trunk_model(model, h, w).map_err(|e| internal(e.to_string()))? else {
            return Ok(None);
        };
        let graph = StaticGraph::new(&proto, &[("images".to_string(), vec![1, 3, h, w])], threads)
            .map_err(|e| internal(e.to_string()))?;
        Ok(Some(Self { graph, h, w }))
    }

    /// res3, res4, res5 of `images` ((count, 3, H, W) values in [0, 1], image-major) as tensors on
    /// `device`, shaped as the trunk in the model returns them.
    pub fn features(&mut self, images: &[f32], device: &Device) -> Result<[Tensor<4>; 3], TrainError> {
        let per = 3 * self.h * self.w;
        if per == 0 || !images.len().is_multiple_of(per) {
            return Err(TrainError::Internal(format!("native trunk: {} values are not whole images", images.len())));
        }
        let count = images.len() / per;
        let sizes = LEVELS.map(|(c, s)| c * (self.h / s) * (self.w / s));
        let mut out: [Vec<f32>; 3] = sizes.map(|n| Vec::with_capacity(count * n));
        for image in images.chunks_exact(per) {
            self.graph.input_mut(0).copy_from_slice(image);
            self.graph.run().map_err(|e| TrainError::Internal(format!("native trunk: {e}")))?;
            for (i, o) in out.iter_mut().enumerate() {
                o.extend_from_slice(self.graph.output(i));
            }
        }
        let mut levels = out
            .into_iter()
            .zip(LEVELS)
            .map(|(v, (c, s))| Tensor::from_data(TensorData::new(v, [count, c, self.h / s, self.w / s]), device));
        let mut next = || levels.next().ok_or_else(|| TrainError::Internal("native trunk: level".into()));
        Ok([next()?, next()?, next()?])
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::Distribution;
    use flowactor_runtime::config::PolicyConfig;

    use super::*;

    #[test]
    fn native_trunk_matches_burns_trunk() {
        let device = Device::default();
        device.seed(3);
        let cfg: PolicyConfig = flowactor_runtime::config::load(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/policy/peract2.toml"),
        )
        .unwrap();
        let (h, w) = (64, 96);
        let model = FlowMatchActor::random(&cfg, ([-1.0; 3], [1.0; 3]), &device);
        let mut native = NativeTrunk::new(&model, h, w, 2).unwrap().unwrap();
        let images: Tensor<4> = Tensor::random([2, 3, h, w], Distribution::Uniform(0.0, 1.0), &device);
        let flat = images.clone().into_data().try_to_vec::<f32>().unwrap();
        let ours = native.features(&flat, &device).unwrap();
        let enc = &model.encoder;
        let x = (images - enc.normalize_mean.val()) / enc.normalize_std.val();
        let burn = enc.backbone.as_ref().unwrap().forward(x);
        for (level, (a, b)) in ours.into_iter().zip(burn).enumerate() {
            assert_eq!(a.dims(), b.dims(), "res{}", level + 3);
            let (a, b) = (a.into_data().try_to_vec::<f32>().unwrap(), b.into_data().try_to_vec::<f32>().unwrap());
            let num: f64 = a.iter().zip(&b).map(|(x, y)| f64::from(x - y).powi(2)).sum();
            let den: f64 = b.iter().map(|y| f64::from(*y).powi(2)).sum();
            let rel = (num / den.max(1e-30)).sqrt();
            assert!(rel < 1e-5, "res{}: relative L2 error {rel:.2e}", level + 3);
        }
    }
}
