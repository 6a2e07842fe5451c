//! Each model component emits its ONNX nodes here, with its weights as initializers, mirroring
//! its Burn `forward` line by line (the parity tests hold the two together). Frozen BatchNorm is
//! folded into the preceding convolution; everything else maps one operator per tensor op.

use burn::module::Param;
use burn::nn::{LayerNorm, Linear};
use burn::tensor::Tensor;

use super::ExportError;
use super::graph::{Graph, attr_float, attr_int, attr_ints};
use crate::model::clip_rn50::{BN_EPS, Bottleneck, FrozenBatchNorm, FrozenConv, ModifiedResNet};
use crate::model::compact::CompactBackbone;
use crate::model::fpn::{Conv, FeaturePyramid};
use crate::model::head::Mlp;
use crate::model::layers::{AdaLn, Attention, AttentionModule};
use crate::model::position::rotary_frequency_matrix;

pub(crate) fn values<const D: usize>(p: &Param<Tensor<D>>) -> Result<Vec<f32>, ExportError> {
    crate::model::read(p.val()).map_err(ExportError::Model)
}

pub(crate) fn linear(g: &mut Graph, name: &str, l: &Linear, x: &str) -> Result<String, ExportError> {
    let [d_in, d_out] = l.weight.dims();
    g.scoped(name, |g| {
        let w = g.weight("weight", values(&l.weight)?, &[d_in, d_out]);
        let y = g.matmul(x, &w);
        Ok(match &l.bias {
            Some(b) => {
                let b = g.weight("bias", values(b)?, &[d_out]);
                g.add(&y, &b)
            }
            None => y,
        })
    })
}

/// `Linear -> ReLU -> Linear` (the head's MLPs), its two layers under `keys` in scope `name`.
pub(crate) fn mlp(g: &mut Graph, name: &str, keys: (&str, &str), m: &Mlp, x: &str) -> Result<String, ExportError> {
    g.scoped(name, |g| {
        let a = linear(g, keys.0, &m.fc1, x)?;
        let a = g.relu(&a);
        linear(g, keys.1, &m.fc2, &a)
    })
}

fn layer_norm(g: &mut Graph, name: &str, ln: &LayerNorm, x: &str) -> Result<String, ExportError> {
    let [d] = ln.gamma.dims();
    g.scoped(name, |g| {
        let scale = g.weight("weight", values(&ln.gamma)?, &[d]);
        let bias = match &ln.beta {
            Some(b) => g.weight("bias", values(b)?, &[d]),
            None => g.weight("bias", vec![0.0; d], &[d]),
        };
        // Burn's LayerNormConfig default epsilon, the same as PyTorch's.
        Ok(g.op("LayerNormalization", &[x, &scale, &bias], vec![attr_int("axis", -1), attr_float("epsilon", 1e-5)]))
    })
}

/// Cosine and sine tensors (1, L, C) of a set of positions.
#[derive(Debug, Clone)]
pub(crate) struct Rope {
    pub cos: String,
    pub sin: String,
}

impl Rope {
    pub(crate) fn new(g: &mut Graph, name: &str, positions: &str, dim: usize, scale: f32) -> Self {
        g.scoped(name, |g| {
            let f = g.weight("frequencies", rotary_frequency_matrix(dim, scale), &[3, dim]);
            let angles = g.matmul(positions, &f);
            Rope { cos: g.op("Cos", &[&angles], vec![]), sin: g.op("Sin", &[&angles], vec![]) }
        })
    }

    pub(crate) fn cat(g: &mut Graph, a: &Rope, b: &Rope) -> Self {
        Rope { cos: g.concat(&[&a.cos, &b.cos], 1), sin: g.concat(&[&a.sin, &b.sin], 1) }
    }

    /// `x cos + rot(x) sin` for x (1, L, C).
    fn apply(&self, g: &mut Graph, x: &str, len: usize, dim: usize) -> String {
        let pairs = g.reshape(x, &[1, len, dim / 2, 2]);
        let even = g.slice(&pairs, 3, 0, 1);
        let odd = g.slice(&pairs, 3, 1, 1);
        let neg = g.neg(&odd);
        let rotated = g.concat(&[&neg, &even], 3);
        let rotated = g.reshape(&rotated, &[1, len, dim]);
        let a = g.mul(x, &self.cos);
        let b = g.mul(&rotated, &self.sin);
        g.add(&a, &b)
    }
}

/// One part (q = 0, k = 1, v = 2) of the packed in-projection.
fn projection(g: &mut Graph, att: &Attention, part: usize, x: &str) -> Result<String, ExportError> {
    let [c, c3] = att.in_proj.weight.dims();
    let w = values(&att.in_proj.weight)?;
    let wp: Vec<f32> = (0..c).flat_map(|r| w[r * c3 + part * c..r * c3 + (part + 1) * c].to_vec()).collect();
    let name = ["q", "k", "v"][part];
    let w = g.weight(&format!("in_proj_{name}_weight"), wp, &[c, c]);
    let y = g.matmul(x, &w);
    Ok(match &att.in_proj.bias {
        Some(b) => {
            let b = values(b)?[part * c..(part + 1) * c].to_vec();
            let b = g.weight(&format!("in_proj_{name}_bias"), b, &[c]);
            g.add(&y, &b)
        }
        None => y,
    })
}

/// Keys (1, H, hd, L) and values (1, H, L, hd) of `x` (1, L, C): what cross-attention can cache.
pub(crate) fn keys_values(
    g: &mut Graph,
    att: &Attention,
    x: &str,
    len: usize,
    rope: Option<&Rope>,
) -> Result<(String, String), ExportError> {
    let [c, _] = att.in_proj.weight.dims();
    let (h, hd) = (att.heads, c / att.heads);
    g.scoped("attention", |g| {
        let mut k = projection(g, att, 1, x)?;
        if let Some(r) = rope {
            k = r.apply(g, &k, len, c);
        }
        let v = projection(g, att, 2, x)?;
        let k = g.reshape(&k, &[1, len, h, hd]);
        let k = g.transpose(&k, &[0, 2, 3, 1]);
        let v = g.reshape(&v, &[1, len, h, hd]);
        let v = g.transpose(&v, &[0, 2, 1, 3]);
        Ok((k, v))
    })
}

fn attend(
    g: &mut Graph,
    att: &Attention,
    q_in: &str,
    lq: usize,
    rope: Option<&Rope>,
    (k, v): (&str, &str),
) -> Result<String, ExportError> {
    let [c, _] = att.in_proj.weight.dims();
    let (h, hd) = (att.heads, c / att.heads);
    g.scoped("attention", |g| {
        let mut q = projection(g, att, 0, q_in)?;
        if let Some(r) = rope {
            q = r.apply(g, &q, lq, c);
        }
        let q = g.reshape(&q, &[1, lq, h, hd]);
        let q = g.transpose(&q, &[0, 2, 1, 3]);
        let scale = g.scalar(1.0 / (hd as f32).sqrt());
        let q = g.mul(&q, &scale);
        let scores = g.matmul(&q, k);
        let weights = g.softmax(&scores, -1);
        let out = g.matmul(&weights, v);
        let out = g.transpose(&out, &[0, 2, 1, 3]);
        let out = g.reshape(&out, &[1, lq, c]);
        linear(g, "out_proj", &att.out_proj, &out)
    })
}

fn adaln(g: &mut Graph, a: &AdaLn, x: &str, cond: &str) -> Result<String, ExportError> {
    g.scoped("adaln", |g| {
        let [c2] = a.modulation.bias.as_ref().map(|b| b.dims()).unwrap_or([0]);
        let c = c2 / 2;
        let s = g.silu(cond);
        let m = linear(g, "modulation.1", &a.modulation, &s)?;
        let scale = g.slice(&m, 1, 0, c);
        let scale = g.reshape(&scale, &[1, 1, c]);
        let shift = g.slice(&m, 1, c, c);
        let shift = g.reshape(&shift, &[1, 1, c]);
        let one = g.scalar(1.0);
        let scale = g.add(&scale, &one);
        let y = g.mul(x, &scale);
        Ok(g.add(&y, &shift))
    })
}

/// What an attention layer attends to.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Ctx<'a> {
    /// Self-attention over the input sequence.
    SelfAttention,
    /// Cross-attention to tokens computed in this graph.
    Tokens { x: &'a str, len: usize, rope: Option<&'a Rope> },
    /// Cross-attention to keys and values cached per layer (from the encoder graph).
    Cached { kv: &'a [(String, String)] },
}

/// An [`AttentionModule`] call: `x` (1, len, C).
#[allow(clippy::too_many_arguments)]
pub(crate) fn attention_module(
    g: &mut Graph,
    name: &str,
    m: &AttentionModule,
    x: &str,
    len: usize,
    rope: Option<&Rope>,
    query_embed: Option<&str>,
    ctx: Ctx<'_>,
    cond: Option<&str>,
) -> Result<String, ExportError> {
    g.scoped(name, |g| {
        let mut x = x.to_string();
        for (i, (attn, ffw)) in m.attn_layers.iter().zip(&m.ffw_layers).enumerate() {
            x = g.scoped(format!("attn_layers.{i}"), |g| -> Result<String, ExportError> {
                let mut q = match query_embed {
                    Some(e) => g.add(&x, e),
                    None => x.clone(),
                };
                if let (Some(a), Some(c)) = (&attn.adaln, cond) {
                    q = adaln(g, a, &q, c)?;
                }
                let out = match ctx {
                    Ctx::SelfAttention => {
                        // Keys and values are AdaLN(x): the queries themselves unless a query
                        // embedding was added.
                        let kv_in = match (&attn.adaln, cond, query_embed) {
                            (_, _, None) => q.clone(),
                            (Some(a), Some(c), Some(_)) => adaln(g, a, &x, c)?,
                            _ => x.clone(),
                        };
                        let (k, v) = keys_values(g, &attn.attention, &kv_in, len, rope)?;
                        attend(g, &attn.attention, &q, len, rope, (&k, &v))?
                    }
                    Ctx::Tokens { x: tokens, len: lk, rope: rope_k } => {
                        let (k, v) = keys_values(g, &attn.attention, tokens, lk, rope_k)?;
                        attend(g, &attn.attention, &q, len, rope, (&k, &v))?
                    }
                    Ctx::Cached { kv } => {
                        let (k, v) = &kv[i];
                        attend(g, &attn.attention, &q, len, rope, (k, v))?
                    }
                };
                let sum = g.add(&x, &out);
                layer_norm(g, "norm_q", &attn.norm_q, &sum)
            })?;
            x = g.scoped(format!("ffw_layers.{i}"), |g| -> Result<String, ExportError> {
                let y = match (&ffw.adaln, cond) {
                    (Some(a), Some(c)) => adaln(g, a, &x, c)?,
                    _ => x.clone(),
                };
                let h = linear(g, "ffn.0", &ffw.linear1, &y)?;
                let h = g.relu(&h);
                let h = linear(g, "ffn.3", &ffw.linear2, &h)?;
                let sum = g.add(&y, &h);
                layer_norm(g, "norm", &ffw.norm, &sum)
            })?;
        }
        Ok(x)
    })
}

fn conv_node(g: &mut Graph, x: &str, w: &str, b: &str, k: usize, stride: usize, padding: usize) -> String {
    let p = padding as i64;
    g.op(
        "Conv",
        &[x, w, b],
        vec![
            attr_ints("kernel_shape", &[k as i64, k as i64]),
            attr_ints("strides", &[stride as i64, stride as i64]),
            attr_ints("pads", &[p, p, p, p]),
        ],
    )
}

/// A frozen convolution with its BatchNorm folded in: `W' = W s`, `b' = beta - mean s`,
/// `s = gamma / sqrt(var + eps)` (computed in f64).
fn conv_bn(g: &mut Graph, name: &str, conv: &FrozenConv, bn: &FrozenBatchNorm, x: &str) -> Result<String, ExportError> {
    let [c_out, c_in, k, _] = conv.weight.dims();
    let w = values(&conv.weight)?;
    let (gamma, beta, mean, var) =
        (values(&bn.weight)?, values(&bn.bias)?, values(&bn.running_mean)?, values(&bn.running_var)?);
    let per = c_in * k * k;
    let mut wf = vec![0.0f32; w.len()];
    let mut bf = vec![0.0f32; c_out];
    for o in 0..c_out {
        let s = f64::from(gamma[o]) / (f64::from(var[o]) + BN_EPS).sqrt();
        for i in 0..per {
            wf[o * per + i] = (f64::from(w[o * per + i]) * s) as f32;
        }
        bf[o] = (f64::from(beta[o]) - f64::from(mean[o]) * s) as f32;
    }
    g.scoped(name, |g| {
        let w = g.weight("weight", wf, &[c_out, c_in, k, k]);
        let b = g.weight("bias", bf, &[c_out]);
        Ok(conv_node(g, x, &w, &b, k, conv.stride, conv.padding))
    })
}

fn conv(g: &mut Graph, name: &str, c: &Conv, x: &str) -> Result<String, ExportError> {
    let [c_out, c_in, k, _] = c.weight.dims();
    g.scoped(name, |g| {
        let w = g.weight("weight", values(&c.weight)?, &[c_out, c_in, k, k]);
        let b = g.weight("bias", values(&c.bias)?, &[c_out]);
        Ok(conv_node(g, x, &w, &b, k, c.stride, c.padding))
    })
}

fn avg_pool(g: &mut Graph, x: &str, k: usize) -> String {
    if k == 1 {
        return x.to_string();
    }
    let k = k as i64;
    g.op("AveragePool", &[x], vec![attr_ints("kernel_shape", &[k, k]), attr_ints("strides", &[k, k])])
}

fn bottleneck(g: &mut Graph, name: &str, b: &Bottleneck, x: &str) -> Result<String, ExportError> {
    g.scoped(name, |g| {
        let y = conv_bn(g, "conv1", &b.conv1, &b.bn1, x)?;
        let y = g.relu(&y);
        let y = conv_bn(g, "conv2", &b.conv2, &b.bn2, &y)?;
        let y = g.relu(&y);
        let y = avg_pool(g, &y, b.stride);
        let y = conv_bn(g, "conv3", &b.conv3, &b.bn3, &y)?;
        let identity = match &b.downsample {
            Some(d) => g.scoped("downsample", |g| {
                let p = avg_pool(g, x, d.stride);
                conv_bn(g, "0", &d.conv, &d.bn, &p)
            })?,
            None => x.to_string(),
        };
        let s = g.add(&y, &identity);
        Ok(g.relu(&s))
    })
}

/// The CLIP trunk: normalised images -> [res3, res4, res5].
pub(crate) fn clip_rn50(g: &mut Graph, m: &ModifiedResNet, x: &str) -> Result<[String; 3], ExportError> {
    g.scoped("backbone", |g| {
        let x = conv_bn(g, "conv1", &m.conv1, &m.bn1, x)?;
        let x = g.relu(&x);
        let x = conv_bn(g, "conv2", &m.conv2, &m.bn2, &x)?;
        let x = g.relu(&x);
        let x = conv_bn(g, "conv3", &m.conv3, &m.bn3, &x)?;
        let x = g.relu(&x);
        let mut x = avg_pool(g, &x, 2);
        let mut outs = Vec::new();
        for (lname, layer) in
            [("layer1", &m.layer1), ("layer2", &m.layer2), ("layer3", &m.layer3), ("layer4", &m.layer4)]
        {
            for (i, b) in layer.iter().enumerate() {
                x = bottleneck(g, &format!("{lname}.{i}"), b, &x)?;
            }
            if lname != "layer1" {
                outs.push(x.clone());
            }
        }
        let [a, b, c]: [String; 3] = outs.try_into().map_err(|_| ExportError::Internal("backbone outputs"))?;
        Ok([a, b, c])
    })
}

/// `x` (B, C, h, w) -> (B, C, 2h, 2w) by exact nearest-neighbour repetition.
fn up2(g: &mut Graph, x: &str, [b, c, h, w]: [usize; 4]) -> String {
    let r = g.reshape(x, &[b, c, h, 1, w, 1]);
    let e = g.expand(&r, &[b, c, h, 2, w, 2]);
    g.reshape(&e, &[b, c, 2 * h, 2 * w])
}

/// The truncated FPN: [res3, res4, res5] of `ncam` images of `h x w` -> (ncam, C, h/8, w/8).
pub(crate) fn fpn(
    g: &mut Graph,
    f: &FeaturePyramid,
    res: &[String; 3],
    ncam: usize,
    (h, w): (usize, usize),
) -> Result<String, ExportError> {
    let [c, _, _, _] = f.layer3.weight.dims();
    g.scoped("feature_pyramid", |g| {
        let lat5 = conv(g, "inner_blocks.4.0", &f.inner5, &res[2])?;
        let up5 = up2(g, &lat5, [ncam, c, h / 32, w / 32]);
        let lat4 = conv(g, "inner_blocks.3.0", &f.inner4, &res[1])?;
        let lat4 = g.add(&lat4, &up5);
        let up4 = up2(g, &lat4, [ncam, c, h / 16, w / 16]);
        let lat3 = conv(g, "inner_blocks.2.0", &f.inner3, &res[0])?;
        let lat3 = g.add(&lat3, &up4);
        conv(g, "layer_blocks.2.0", &f.layer3, &lat3)
    })
}

pub(crate) fn compact(g: &mut Graph, m: &CompactBackbone, x: &str) -> Result<String, ExportError> {
    g.scoped("compact_backbone", |g| {
        let mut x = x.to_string();
        for (i, c) in m.stages.iter().enumerate() {
            x = conv(g, &format!("stages.{i}"), c, &x)?;
            x = g.relu(&x);
        }
        conv(g, "proj", &m.proj, &x)
    })
}
