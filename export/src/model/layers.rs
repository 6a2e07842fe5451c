//! The attention building blocks of 3DFA (`3dfa/modeling/utils/layers.py`,
//! `multihead_custom_attention.py`), post-norm throughout:
//!
//! - attention layer: `q = x (+ query embedding)`, AdaLN(a) on q if enabled; keys/values are the
//!   context (cross-attention, unmodulated) or AdaLN(x) (self-attention); packed in-projection,
//!   3D rotary on q and k over the full C vector, then heads; `x <- LayerNorm(x + out_proj(...))`
//!   with the un-modulated residual;
//! - feed-forward layer: `y = AdaLN(a)(x)` if enabled, `x <- LayerNorm(y + W2 ReLU(W1 y))` with the
//!   modulated residual;
//! - [`AttentionModule`]: `num_layers` pairs of the two (`attn_layers.i`, `ffw_layers.i`).
//!
//! Dropout (the policy's `dropout`, 0.1 officially) is applied where the official layers apply
//! it, only when the call carries a [`Dropout`] (training): on the attention weights, twice on
//! the attention output (inside the MHA and after it), and twice in the feed-forward layer (after
//! the ReLU and after the second linear). Inference and export pass none.

use burn::module::Module;
use burn::nn::{LayerNorm, Linear};
use std::sync::Mutex;

use burn::tensor::activation::{relu, silu, softmax};
use burn::tensor::{Tensor, TensorData};

use super::position::Rotary3d;
use super::vars::{Init, Vars};
use crate::import::ImportError;
use crate::train::rng::Rng;

/// Training-time dropout. Masks come from a host generator seeded from the run's own (see
/// `train::rng`), never from the device's, so a resumed run draws the same masks.
#[derive(Debug)]
pub struct Dropout {
    p: f64,
    rng: Mutex<Rng>,
}

impl Dropout {
    /// Drops each value with probability `p` (in [0, 1)) and scales the rest by 1 / (1 - p).
    pub fn new(p: f64, seed: u64) -> Self {
        Self { p, rng: Mutex::new(Rng::new(seed)) }
    }

    pub(crate) fn apply<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        if self.p <= 0.0 {
            return x;
        }
        let dims = x.dims();
        let n: usize = dims.iter().product();
        let keep = 1.0 - self.p;
        // Two 32-bit draws per u64; keep when below keep * 2^32.
        let threshold = (keep * 4_294_967_296.0) as u64;
        let scale = (1.0 / keep) as f32;
        let mut mask = Vec::with_capacity(n);
        {
            let mut rng = self.rng.lock().unwrap_or_else(|e| e.into_inner());
            while mask.len() < n {
                let r = rng.next_u64();
                for half in [r >> 32, r & 0xFFFF_FFFF] {
                    if mask.len() < n {
                        mask.push(if half < threshold { scale } else { 0.0 });
                    }
                }
            }
        }
        let mask = Tensor::from_data(TensorData::new(mask, dims), &x.device());
        x * mask
    }
}

/// `x` through `dropout` when training, unchanged otherwise.
fn drop<const D: usize>(dropout: Option<&Dropout>, x: Tensor<D>) -> Tensor<D> {
    match dropout {
        Some(d) => d.apply(x),
        None => x,
    }
}

/// AdaLN: `[scale, shift] = Linear(SiLU(a))`, `x (1 + scale) + shift`, zero-initialised.
#[derive(Module, Debug)]
pub struct AdaLn {
    pub(crate) modulation: Linear,
}

impl AdaLn {
    fn new(vars: &Vars, dim: usize) -> Result<Self, ImportError> {
        Ok(Self { modulation: vars.pp("modulation.1").linear_zeros(dim, 2 * dim)? })
    }

    fn forward(&self, x: Tensor<3>, cond: &Tensor<2>) -> Tensor<3> {
        let [b, c] = cond.dims();
        let m = self.modulation.forward(silu(cond.clone()));
        let scale = m.clone().narrow(1, 0, c).reshape([b, 1, c]);
        let shift = m.narrow(1, c, c).reshape([b, 1, c]);
        x * (scale + 1.0) + shift
    }
}

/// Multi-head attention with a packed in-projection (`in_proj_weight` (3C, C), `in_proj_bias`)
/// and rotary positions applied before the head split.
#[derive(Module, Debug)]
pub struct Attention {
    pub(crate) in_proj: Linear,
    pub(crate) out_proj: Linear,
    pub(crate) heads: usize,
}

impl Attention {
    fn new(vars: &Vars, dim: usize, heads: usize) -> Result<Self, ImportError> {
        let xavier = (6.0 / (4 * dim) as f64).sqrt(); // fan_in C, fan_out 3C
        let in_proj = vars.linear_named(
            "in_proj_weight",
            "in_proj_bias",
            dim,
            3 * dim,
            Some(Init::Uniform(xavier)),
            Some(Init::Zeros),
        )?;
        let out_proj = vars.pp("out_proj").linear_named("weight", "bias", dim, dim, None, Some(Init::Zeros))?;
        Ok(Self { in_proj, out_proj, heads })
    }

    fn project(&self, x: Tensor<3>, part: usize) -> Tensor<3> {
        let [_, c3] = self.in_proj.weight.dims();
        let c = c3 / 3;
        let w = self.in_proj.weight.val().narrow(1, part * c, c);
        let b = self.in_proj.bias.as_ref().map(|b| b.val().narrow(0, part * c, c));
        burn::tensor::module::linear(x, w, b)
    }

    fn forward(
        &self,
        q_in: Tensor<3>,
        kv_in: Tensor<3>,
        rope_q: Option<&Rotary3d>,
        rope_k: Option<&Rotary3d>,
        dropout: Option<&Dropout>,
    ) -> Tensor<3> {
        let [b, lq, c] = q_in.dims();
        let [_, lk, _] = kv_in.dims();
        let mut q = self.project(q_in, 0);
        let mut k = self.project(kv_in.clone(), 1);
        let v = self.project(kv_in, 2);
        if let Some(r) = rope_q {
            q = r.apply(q);
        }
        if let Some(r) = rope_k {
            k = r.apply(k);
        }
        let h = self.heads;
        let hd = c / h;
        let q = q.reshape([b, lq, h, hd]).swap_dims(1, 2) * (1.0 / (hd as f64).sqrt());
        let k = k.reshape([b, lk, h, hd]).swap_dims(1, 2);
        let v = v.reshape([b, lk, h, hd]).swap_dims(1, 2);
        let weights = drop(dropout, softmax(q.matmul(k.swap_dims(2, 3)), 3));
        let out = weights.matmul(v).swap_dims(1, 2).reshape([b, lq, c]);
        // Inside the MHA, then the layer's own: two dropouts, as the official layer has them.
        drop(dropout, drop(dropout, self.out_proj.forward(out)))
    }
}

/// The keys and values a cross-attention layer attends to.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Context<'a> {
    pub tokens: &'a Tensor<3>,
    pub rope: Option<&'a Rotary3d>,
}

/// What one call of an [`AttentionModule`] sees besides its input sequence.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Inputs<'a> {
    /// Rotary encoding of the input sequence.
    pub rope: Option<&'a Rotary3d>,
    /// Added to the queries only (not to the residual).
    pub query_embed: Option<&'a Tensor<3>>,
    /// Cross-attention context; `None` makes the module self-attention.
    pub context: Option<Context<'a>>,
    /// AdaLN signal (B, C), for modules built with AdaLN.
    pub cond: Option<&'a Tensor<2>>,
    /// Training-time dropout; `None` at inference.
    pub dropout: Option<&'a Dropout>,
}

#[derive(Module, Debug)]
pub struct AttentionLayer {
    pub(crate) attention: Attention,
    pub(crate) norm_q: LayerNorm,
    pub(crate) adaln: Option<AdaLn>,
}

impl AttentionLayer {
    fn forward(&self, x: Tensor<3>, inputs: &Inputs<'_>) -> Tensor<3> {
        let mut q = match inputs.query_embed {
            Some(e) => x.clone() + e.clone(),
            None => x.clone(),
        };
        let cond = inputs.cond;
        if let (Some(ada), Some(a)) = (&self.adaln, cond) {
            q = ada.forward(q, a);
        }
        let out = match inputs.context {
            Some(ctx) => self.attention.forward(q, ctx.tokens.clone(), inputs.rope, ctx.rope, inputs.dropout),
            None => {
                let kv = match (&self.adaln, cond) {
                    (Some(ada), Some(a)) => ada.forward(x.clone(), a),
                    _ => x.clone(),
                };
                self.attention.forward(q, kv, inputs.rope, inputs.rope, inputs.dropout)
            }
        };
        self.norm_q.forward(x + out)
    }
}

#[derive(Module, Debug)]
pub struct FeedForwardLayer {
    pub(crate) linear1: Linear,
    pub(crate) linear2: Linear,
    pub(crate) norm: LayerNorm,
    pub(crate) adaln: Option<AdaLn>,
}

impl FeedForwardLayer {
    fn forward(&self, x: Tensor<3>, cond: Option<&Tensor<2>>, dropout: Option<&Dropout>) -> Tensor<3> {
        let y = match (&self.adaln, cond) {
            (Some(ada), Some(a)) => ada.forward(x, a),
            _ => x,
        };
        let h = drop(dropout, self.linear2.forward(drop(dropout, relu(self.linear1.forward(y.clone())))));
        self.norm.forward(y + h)
    }
}

/// Configuration of an [`AttentionModule`].
#[derive(Debug, Clone, Copy)]
pub(crate) struct AttentionModuleConfig {
    pub layers: usize,
    pub dim: usize,
    pub heads: usize,
    pub ffn_dim: usize,
    pub adaln: bool,
}

/// `layers` attention + feed-forward pairs.
#[derive(Module, Debug)]
pub struct AttentionModule {
    pub(crate) attn_layers: Vec<AttentionLayer>,
    pub(crate) ffw_layers: Vec<FeedForwardLayer>,
}

impl AttentionModule {
    pub(crate) fn new(vars: &Vars, cfg: AttentionModuleConfig) -> Result<Self, ImportError> {
        let mut attn_layers = Vec::with_capacity(cfg.layers);
        let mut ffw_layers = Vec::with_capacity(cfg.layers);
        for i in 0..cfg.layers {
            let a = vars.pp("attn_layers").pp(i);
            attn_layers.push(AttentionLayer {
                attention: Attention::new(&a.pp("attention"), cfg.dim, cfg.heads)?,
                norm_q: a.pp("norm_q").layer_norm(cfg.dim)?,
                adaln: if cfg.adaln { Some(AdaLn::new(&a.pp("adaln"), cfg.dim)?) } else { None },
            });
            let f = vars.pp("ffw_layers").pp(i);
            ffw_layers.push(FeedForwardLayer {
                linear1: f.pp("ffn.0").linear_xavier(cfg.dim, cfg.ffn_dim)?,
                linear2: f.pp("ffn.3").linear_xavier(cfg.ffn_dim, cfg.dim)?,
                norm: f.pp("norm").layer_norm(cfg.dim)?,
                adaln: if cfg.adaln { Some(AdaLn::new(&f.pp("adaln"), cfg.dim)?) } else { None },
            });
        }
        Ok(Self { attn_layers, ffw_layers })
    }

    pub(crate) fn forward(&self, mut x: Tensor<3>, inputs: &Inputs<'_>) -> Tensor<3> {
        for (attn, ffw) in self.attn_layers.iter().zip(&self.ffw_layers) {
            x = attn.forward(x, inputs);
            x = ffw.forward(x, inputs.cond, inputs.dropout);
        }
        x
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::Device;

    use super::*;

    #[test]
    fn dropout_drops_the_stated_fraction_scales_the_rest_and_repeats_with_its_seed() {
        let device = Device::default();
        let x: Tensor<2> = Tensor::ones([200, 500], &device);
        let read = |t: Tensor<2>| t.into_data().try_to_vec::<f32>().unwrap();
        let a = read(Dropout::new(0.1, 7).apply(x.clone()));
        let zeros = a.iter().filter(|v| **v == 0.0).count() as f64 / a.len() as f64;
        assert!((zeros - 0.1).abs() < 0.005, "dropped {zeros}");
        assert!(a.iter().all(|v| *v == 0.0 || (*v - 1.0 / 0.9).abs() < 1e-6));
        assert_eq!(a, read(Dropout::new(0.1, 7).apply(x.clone())), "same seed, same mask");
        assert_ne!(a, read(Dropout::new(0.1, 8).apply(x.clone())), "another seed, another mask");
        assert_eq!(read(Dropout::new(0.0, 7).apply(x.clone())), read(x));
    }
}
