//! The feature pyramid truncated at res3 (`3dfa/modeling/encoder/vision/fpn.py`, torchvision's
//! `FeaturePyramidNetwork`): `lat5 = inner5(res5)`, `lat4 = inner4(res4) + up(lat5)`,
//! `lat3 = inner3(res3) + up(lat4)`, output `layer3(lat3)` at stride 8. Inner blocks are 1x1
//! convolutions with bias, layer blocks 3x3 with bias, no norm or activation; `up` is an exact x2
//! nearest-neighbour repeat. The res1/res2 blocks and the discarded out4/out5 layer blocks are
//! not built (their checkpoint keys are accepted and ignored).

use burn::module::{Module, Param};
use burn::tensor::Tensor;
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;

use super::vars::{Init, Vars};
use crate::import::ImportError;

/// A convolution with bias (trainable).
#[derive(Module, Debug)]
pub struct Conv {
    pub(crate) weight: Param<Tensor<4>>,
    pub(crate) bias: Param<Tensor<1>>,
    pub(crate) stride: usize,
    pub(crate) padding: usize,
}

impl Conv {
    /// `nn.Conv2d(c_in, c_out, k, stride, padding = k / 2)` with PyTorch's default init.
    pub(crate) fn new(vars: &Vars, c_in: usize, c_out: usize, k: usize, stride: usize) -> Result<Self, ImportError> {
        let bound = (1.0 / (c_in * k * k) as f64).sqrt();
        Ok(Self {
            weight: vars.param("weight", [c_out, c_in, k, k], Init::Uniform(bound))?,
            bias: vars.param("bias", [c_out], Init::Uniform(bound))?,
            stride,
            padding: k / 2,
        })
    }

    pub(crate) fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let opts = ConvOptions::new([self.stride; 2], [self.padding; 2], [1, 1], 1);
        conv2d(x, self.weight.val(), Some(self.bias.val()), opts)
    }
}

/// Exact x2 nearest-neighbour upsampling.
fn up2(x: Tensor<4>) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    x.reshape([b, c, h, 1, w, 1]).expand([b, c, h, 2, w, 2]).reshape([b, c, 2 * h, 2 * w])
}

#[derive(Module, Debug)]
pub struct FeaturePyramid {
    pub(crate) inner3: Conv,
    pub(crate) inner4: Conv,
    pub(crate) inner5: Conv,
    pub(crate) layer3: Conv,
}

impl FeaturePyramid {
    /// At `vars` (`encoder.feature_pyramid`), from res3/res4/res5 channels to `dim`.
    pub(crate) fn new(vars: &Vars, channels: [usize; 3], dim: usize) -> Result<Self, ImportError> {
        Ok(Self {
            inner3: Conv::new(&vars.pp("inner_blocks.2.0"), channels[0], dim, 1, 1)?,
            inner4: Conv::new(&vars.pp("inner_blocks.3.0"), channels[1], dim, 1, 1)?,
            inner5: Conv::new(&vars.pp("inner_blocks.4.0"), channels[2], dim, 1, 1)?,
            layer3: Conv::new(&vars.pp("layer_blocks.2.0"), dim, dim, 3, 1)?,
        })
    }

    pub(crate) fn forward(&self, [res3, res4, res5]: [Tensor<4>; 3]) -> Tensor<4> {
        let lat5 = self.inner5.forward(res5);
        let lat4 = self.inner4.forward(res4) + up2(lat5);
        let lat3 = self.inner3.forward(res3) + up2(lat4);
        self.layer3.forward(lat3)
    }
}
