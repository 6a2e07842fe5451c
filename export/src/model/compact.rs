//! flowactor's compact backbone, for training from scratch where no pretrained CLIP weights
//! can be fetched. Same token interface as CLIP + FPN: stride-8 features of width C.
//!
//! Three stages, each a stride-2 3x3 convolution and a 3x3 convolution, ReLU after both
//! (widths w0, w1, w2 at strides 2, 4, 8), then a 1x1 projection to C. No normalisation layer:
//! the network is shallow enough to train without one, and it keeps the traced graph to
//! Conv + Relu. For widths (16, 32, 64) and C = 60: 75,980 parameters and 0.32 GFLOP (a
//! multiply-add counted as 2) per 256x256 image, 1/45 of the RN50 trunk and FPN (14.5 GFLOP).

use burn::module::Module;
use burn::tensor::Tensor;
use burn::tensor::activation::relu;

use super::fpn::Conv;
use super::vars::Vars;
use crate::import::ImportError;

#[derive(Module, Debug)]
pub struct CompactBackbone {
    pub(crate) stages: Vec<Conv>,
    pub(crate) proj: Conv,
}

impl CompactBackbone {
    pub(crate) fn new(vars: &Vars, widths: [usize; 3], dim: usize) -> Result<Self, ImportError> {
        let mut stages = Vec::with_capacity(6);
        let mut c_in = 3;
        for (s, &w) in widths.iter().enumerate() {
            stages.push(Conv::new(&vars.pp(format!("stages.{}", 2 * s)), c_in, w, 3, 2)?);
            stages.push(Conv::new(&vars.pp(format!("stages.{}", 2 * s + 1)), w, w, 3, 1)?);
            c_in = w;
        }
        Ok(Self { stages, proj: Conv::new(&vars.pp("proj"), c_in, dim, 1, 1)? })
    }

    /// Normalised images (B, 3, H, W) -> features (B, C, H/8, W/8).
    pub(crate) fn forward(&self, mut x: Tensor<4>) -> Tensor<4> {
        for conv in &self.stages {
            x = relu(conv.forward(x));
        }
        self.proj.forward(x)
    }
}
