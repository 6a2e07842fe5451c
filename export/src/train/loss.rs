//! The rectified-flow training loss of 3DFA (spec section 4): t = 0 is data, t = 1 is noise.
//!
//! x_t = (1 - t) x_0 + t eps, target velocity eps - x_0, and the loss is
//! `w_pos mean|v_pos - v*_pos| + w_rot mean|v_rot - v*_rot| + w_open BCEWithLogits(logit, open)`.
//! The noise and times come from the run's host generator (see `rng`), never from the device, so
//! a step is reproducible.

use burn::tensor::{Device, Tensor, TensorData};
use flowactor_runtime::config::train::LossConfig;

use crate::model::{ACTION_DIM, EncoderOutput, FlowMatchActor};
use crate::train::rng::Rng;

/// The loss and its parts (scalars, on the model's device).
#[derive(Debug, Clone)]
pub struct Loss {
    pub total: Tensor<1>,
    pub position: Tensor<1>,
    pub rotation: Tensor<1>,
    pub openness: Tensor<1>,
}

/// Draws eps (B, T, nhand, 9) ~ N(0, I) and t (B,) ~ logit-normal(std).
pub fn draw_noise(rng: &mut Rng, dims: [usize; 4], std: f64, device: &Device) -> (Tensor<4>, Tensor<1>) {
    let n: usize = dims.iter().product();
    let eps: Vec<f32> = (0..n).map(|_| rng.normal() as f32).collect();
    let t: Vec<f32> = (0..dims[0]).map(|_| rng.logit_normal(std) as f32).collect();
    (Tensor::from_data(TensorData::new(eps, dims), device), Tensor::from_data(TensorData::new(t, [dims[0]]), device))
}

/// The flow-matching loss of `model` on encoder output `enc` for targets `x0` (B, T, nhand, 9)
/// and `open` (B, T, nhand, 1), with noise `eps` and times `t`.
pub fn flow_loss(
    model: &FlowMatchActor,
    enc: &EncoderOutput,
    x0: Tensor<4>,
    open: Tensor<4>,
    eps: Tensor<4>,
    t: Tensor<1>,
    w: &LossConfig,
) -> Loss {
    let [b, _, _, _] = x0.dims();
    let tb = t.clone().reshape([b, 1, 1, 1]);
    let x_t = x0.clone() * (tb.clone().neg() + 1.0) + eps.clone() * tb;
    let target = eps - x0;
    let out = model.denoise(x_t, t, enc);
    let position = (out.clone().narrow(3, 0, 3) - target.clone().narrow(3, 0, 3)).abs().mean();
    let rotation = (out.clone().narrow(3, 3, 6) - target.narrow(3, 3, 6)).abs().mean();
    let logit = out.narrow(3, ACTION_DIM, 1);
    // Stable BCE with logits: max(x, 0) - x y + ln(1 + exp(-|x|)).
    let openness = (logit.clone().clamp_min(0.0) - logit.clone() * open + (logit.abs().neg().exp() + 1.0).log()).mean();
    let total = position.clone() * w.position + rotation.clone() * w.rotation + openness.clone() * w.openness;
    Loss { total, position, rotation, openness }
}
