//! The CLIP ResNet-50 trunk ("ModifiedResNet", `3dfa/modeling/encoder/vision/clip.py`), frozen.
//!
//! Stem: three 3x3 convolutions (3->32 stride 2, 32->32, 32->64), each with BatchNorm and ReLU,
//! then AvgPool(2). Bottleneck layers (3, 4, 6, 3) of widths 64/128/256/512 (x4 expansion);
//! strided blocks average-pool before conv3 and in the downsample path. No convolution has a
//! bias. The attention-pool head is never run and not built.
//!
//! Every tensor is frozen (`requires_grad = false`), and BatchNorm always uses its running
//! statistics. (The official training runs this BatchNorm in train mode, a quirk that drifts the
//! statistics; checkpoints are loaded with the drifted values, which is what inference needs.)
//! Outputs: res3 (512, H/8), res4 (1024, H/16), res5 (2048, H/32).

use burn::module::{Module, Param};
use burn::tensor::Tensor;
use burn::tensor::activation::relu;
use burn::tensor::module::{avg_pool2d, conv2d};
use burn::tensor::ops::{AvgPoolOptions, ConvOptions};

use super::vars::{Init, Vars};
use crate::import::ImportError;

pub(crate) const BN_EPS: f64 = 1e-5;

/// A bias-free convolution with frozen weights.
#[derive(Module, Debug)]
pub struct FrozenConv {
    pub(crate) weight: Param<Tensor<4>>,
    pub(crate) stride: usize,
    pub(crate) padding: usize,
}

impl FrozenConv {
    fn new(vars: &Vars, c_in: usize, c_out: usize, k: usize, stride: usize) -> Result<Self, ImportError> {
        let bound = (1.0 / (c_in * k * k) as f64).sqrt();
        Ok(Self { weight: vars.frozen("weight", [c_out, c_in, k, k], Init::Uniform(bound))?, stride, padding: k / 2 })
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let opts = ConvOptions::new([self.stride; 2], [self.padding; 2], [1, 1], 1);
        conv2d(x, self.weight.val(), None, opts)
    }
}

/// BatchNorm with running statistics, frozen.
#[derive(Module, Debug)]
pub struct FrozenBatchNorm {
    pub(crate) weight: Param<Tensor<1>>,
    pub(crate) bias: Param<Tensor<1>>,
    pub(crate) running_mean: Param<Tensor<1>>,
    pub(crate) running_var: Param<Tensor<1>>,
}

impl FrozenBatchNorm {
    fn new(vars: &Vars, c: usize) -> Result<Self, ImportError> {
        Ok(Self {
            weight: vars.frozen("weight", [c], Init::Ones)?,
            bias: vars.frozen("bias", [c], Init::Zeros)?,
            running_mean: vars.frozen("running_mean", [c], Init::Zeros)?,
            running_var: vars.frozen("running_var", [c], Init::Ones)?,
        })
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [c] = self.weight.dims();
        let shape = [1, c, 1, 1];
        let inv_std = (self.running_var.val() + BN_EPS).sqrt().recip();
        let scale = (self.weight.val() * inv_std).reshape(shape);
        let mean = self.running_mean.val().reshape(shape);
        (x - mean) * scale + self.bias.val().reshape(shape)
    }
}

fn avg_pool(x: Tensor<4>, k: usize) -> Tensor<4> {
    if k == 1 { x } else { avg_pool2d(x, AvgPoolOptions::new([k, k])) }
}

#[derive(Module, Debug)]
pub struct Downsample {
    pub(crate) conv: FrozenConv,
    pub(crate) bn: FrozenBatchNorm,
    pub(crate) stride: usize,
}

#[derive(Module, Debug)]
pub struct Bottleneck {
    pub(crate) conv1: FrozenConv,
    pub(crate) bn1: FrozenBatchNorm,
    pub(crate) conv2: FrozenConv,
    pub(crate) bn2: FrozenBatchNorm,
    pub(crate) conv3: FrozenConv,
    pub(crate) bn3: FrozenBatchNorm,
    pub(crate) downsample: Option<Downsample>,
    pub(crate) stride: usize,
}

impl Bottleneck {
    fn new(vars: &Vars, inplanes: usize, planes: usize, stride: usize) -> Result<Self, ImportError> {
        let out = planes * 4;
        let downsample = if stride > 1 || inplanes != out {
            Some(Downsample {
                conv: FrozenConv::new(&vars.pp("downsample.0"), inplanes, out, 1, 1)?,
                bn: FrozenBatchNorm::new(&vars.pp("downsample.1"), out)?,
                stride,
            })
        } else {
            None
        };
        Ok(Self {
            conv1: FrozenConv::new(&vars.pp("conv1"), inplanes, planes, 1, 1)?,
            bn1: FrozenBatchNorm::new(&vars.pp("bn1"), planes)?,
            conv2: FrozenConv::new(&vars.pp("conv2"), planes, planes, 3, 1)?,
            bn2: FrozenBatchNorm::new(&vars.pp("bn2"), planes)?,
            conv3: FrozenConv::new(&vars.pp("conv3"), planes, out, 1, 1)?,
            bn3: FrozenBatchNorm::new(&vars.pp("bn3"), out)?,
            downsample,
            stride,
        })
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = relu(self.bn1.forward(self.conv1.forward(x.clone())));
        let y = relu(self.bn2.forward(self.conv2.forward(y)));
        let y = self.bn3.forward(self.conv3.forward(avg_pool(y, self.stride)));
        let identity = match &self.downsample {
            Some(d) => d.bn.forward(d.conv.forward(avg_pool(x, d.stride))),
            None => x,
        };
        relu(y + identity)
    }
}

/// The trunk up to layer4.
#[derive(Module, Debug)]
pub struct ModifiedResNet {
    pub(crate) conv1: FrozenConv,
    pub(crate) bn1: FrozenBatchNorm,
    pub(crate) conv2: FrozenConv,
    pub(crate) bn2: FrozenBatchNorm,
    pub(crate) conv3: FrozenConv,
    pub(crate) bn3: FrozenBatchNorm,
    pub(crate) layer1: Vec<Bottleneck>,
    pub(crate) layer2: Vec<Bottleneck>,
    pub(crate) layer3: Vec<Bottleneck>,
    pub(crate) layer4: Vec<Bottleneck>,
}

/// Channels of res3, res4, res5.
pub(crate) const RES_CHANNELS: [usize; 3] = [512, 1024, 2048];

impl ModifiedResNet {
    /// The RN50 trunk at `vars` (`encoder.backbone`).
    pub(crate) fn new(vars: &Vars) -> Result<Self, ImportError> {
        let width = 64;
        let mut inplanes = width;
        let mut layer =
            |name: &str, planes: usize, blocks: usize, stride: usize| -> Result<Vec<Bottleneck>, ImportError> {
                let v = vars.pp(name);
                let mut out = Vec::with_capacity(blocks);
                for i in 0..blocks {
                    out.push(Bottleneck::new(&v.pp(i), inplanes, planes, if i == 0 { stride } else { 1 })?);
                    inplanes = planes * 4;
                }
                Ok(out)
            };
        let layer1 = layer("layer1", width, 3, 1)?;
        let layer2 = layer("layer2", width * 2, 4, 2)?;
        let layer3 = layer("layer3", width * 4, 6, 2)?;
        let layer4 = layer("layer4", width * 8, 3, 2)?;
        Ok(Self {
            conv1: FrozenConv::new(&vars.pp("conv1"), 3, width / 2, 3, 2)?,
            bn1: FrozenBatchNorm::new(&vars.pp("bn1"), width / 2)?,
            conv2: FrozenConv::new(&vars.pp("conv2"), width / 2, width / 2, 3, 1)?,
            bn2: FrozenBatchNorm::new(&vars.pp("bn2"), width / 2)?,
            conv3: FrozenConv::new(&vars.pp("conv3"), width / 2, width, 3, 1)?,
            bn3: FrozenBatchNorm::new(&vars.pp("bn3"), width)?,
            layer1,
            layer2,
            layer3,
            layer4,
        })
    }

    /// Normalised images (B, 3, H, W) -> [res3, res4, res5].
    pub(crate) fn forward(&self, x: Tensor<4>) -> [Tensor<4>; 3] {
        let x = relu(self.bn1.forward(self.conv1.forward(x)));
        let x = relu(self.bn2.forward(self.conv2.forward(x)));
        let x = relu(self.bn3.forward(self.conv3.forward(x)));
        let mut x = avg_pool(x, 2);
        for b in &self.layer1 {
            x = b.forward(x);
        }
        for b in &self.layer2 {
            x = b.forward(x);
        }
        let res3 = x.clone();
        for b in &self.layer3 {
            x = b.forward(x);
        }
        let res4 = x.clone();
        for b in &self.layer4 {
            x = b.forward(x);
        }
        [res3, res4, x]
    }
}
