//! Analytic FLOP counts of the policy (a multiply-add counts as 2), from the policy config:
//! what `docs/MODEL.md` quotes and the runtime benchmark divides by.

use flowactor_runtime::config::PolicyConfig;
use flowactor_runtime::config::policy::{Backbone, TOKEN_STRIDE};

/// FLOPs of one observation, by stage.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlopCount {
    /// Image backbone and feature pyramid, all cameras.
    pub backbone: f64,
    /// Language projection, vision-language attention, proprioception head, sampling.
    pub encoder_rest: f64,
    /// One denoising step.
    pub denoising_step: f64,
}

impl FlopCount {
    /// Encoder once plus every denoising step.
    pub fn per_observation(&self, steps: usize) -> f64 {
        self.backbone + self.encoder_rest + steps as f64 * self.denoising_step
    }
}

fn conv(c_in: usize, c_out: usize, k: usize, out_h: usize, out_w: usize) -> f64 {
    2.0 * (c_in * c_out * k * k * out_h * out_w) as f64
}

fn linear(rows: usize, d_in: usize, d_out: usize) -> f64 {
    2.0 * (rows * d_in * d_out) as f64
}

/// One attention + feed-forward layer: `lq` queries over `lk` keys (self-attention: `lk = lq`).
fn attention_layer(lq: usize, lk: usize, c: usize, ffn: usize, adaln: bool) -> f64 {
    let proj = linear(lq, c, c) + 2.0 * linear(lk, c, c) + linear(lq, c, c);
    let attn = 2.0 * 2.0 * (lq * lk * c) as f64;
    let ff = linear(lq, c, ffn) + linear(lq, ffn, c);
    let ada = if adaln { 2.0 * linear(1, c, 2 * c) } else { 0.0 };
    proj + attn + ff + ada
}

fn clip_rn50(h: usize, w: usize) -> f64 {
    let (mut h, mut w) = (h / 2, w / 2);
    let mut f = conv(3, 32, 3, h, w) + conv(32, 32, 3, h, w) + conv(32, 64, 3, h, w);
    h /= 2;
    w /= 2;
    let mut inplanes = 64;
    for (planes, blocks, stride) in [(64, 3, 1), (128, 4, 2), (256, 6, 2), (512, 3, 2)] {
        for i in 0..blocks {
            let s = if i == 0 { stride } else { 1 };
            f += conv(inplanes, planes, 1, h, w) + conv(planes, planes, 3, h, w);
            let (oh, ow) = (h / s, w / s);
            f += conv(planes, planes * 4, 1, oh, ow);
            if i == 0 {
                f += conv(inplanes, planes * 4, 1, oh, ow);
            }
            h = oh;
            w = ow;
            inplanes = planes * 4;
        }
    }
    f
}

/// The FLOP count of `cfg` with `text_len` instruction tokens.
pub fn estimate(cfg: &PolicyConfig, text_len: usize) -> FlopCount {
    let c = cfg.embedding_dim;
    let [h, w] = cfg.image_size;
    let (gh, gw) = (h / TOKEN_STRIDE, w / TOKEN_STRIDE);
    let per_camera = match cfg.backbone {
        Backbone::ClipRn50 => {
            clip_rn50(h, w)
                + conv(512, c, 1, gh, gw)
                + conv(1024, c, 1, gh / 2, gw / 2)
                + conv(2048, c, 1, gh / 4, gw / 4)
                + conv(c, c, 3, gh, gw)
        }
        Backbone::Compact => {
            let widths = cfg.compact_backbone.as_ref().map_or([16, 32, 64], |b| b.widths);
            let (mut f, mut c_in, mut sh, mut sw) = (0.0, 3, h, w);
            for wd in widths {
                sh /= 2;
                sw /= 2;
                f += conv(c_in, wd, 3, sh, sw) + conv(wd, wd, 3, sh, sw);
                c_in = wd;
            }
            f + conv(c_in, c, 1, sh, sw)
        }
    };
    let n = cfg.scene_tokens();
    let m = cfg.sampled_tokens();
    let slots = cfg.nhist * cfg.nhand;
    let encoder_rest = linear(text_len, cfg.text_dim, c)
        + cfg.num_vis_instr_attn_layers as f64 * attention_layer(n, text_len, c, 4 * c, false)
        + 3.0 * attention_layer(slots, n, c, c, false)
        + 2.0 * (n * n * c) as f64;
    let l = cfg.horizon * cfg.nhand;
    let s = l + m;
    let denoising_step = linear(l, 9, c)
        + attention_layer(l, text_len, c, 4 * c, false)
        + linear(1, c, c) * 2.0
        + linear(1, slots * c, c)
        + linear(1, c, c)
        + 2.0 * attention_layer(l, n, c, c, true)
        + (cfg.num_shared_attn_layers + 4) as f64 * attention_layer(s, s, c, c, true)
        + 2.0 * linear(l, c, c)
        + 3.0 * (linear(l, c, c) * 2.0);
    FlopCount { backbone: cfg.cameras.len() as f64 * per_camera, encoder_rest, denoising_step }
}
