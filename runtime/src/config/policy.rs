//! The policy file: the 3DFA hyperparameters that fix the network's shapes.
//!
//! Names follow the official code where the paper has no name of its own. `configs/policy/`
//! holds the official PerAct2 configuration (for imported checkpoints) and a compact one trained
//! from scratch on a CPU.

use serde::{Deserialize, Serialize};

use super::{Invalid, Validate, at_least, fraction, positive, unique_names};

/// Every backbone emits stride-8 features: one scene token per 8x8 pixel patch.
pub const TOKEN_STRIDE: usize = 8;

/// Which image backbone turns a camera image into stride-8, C-dim features.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Backbone {
    /// CLIP ResNet-50 trunk (frozen) and a truncated feature pyramid: official checkpoints.
    ClipRn50,
    /// flowactor's small convolutional backbone for training from scratch (no pretrained weights).
    Compact,
}

/// Channel widths of the compact backbone's three stages (strides 2, 4 and 8).
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct CompactBackbone {
    pub widths: [usize; 3],
}

/// Official quirks that change numbers; `true` replicates the official code.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Quirks {
    /// Tile the trajectory-index embedding across hands instead of interleaving it (matters only
    /// for two hands and horizon > 1).
    pub tiled_time_index: bool,
    /// Give the proprio queries only their positions, as the official 3D model does: the
    /// current orientation and openness of each gripper are then not inputs. `false` adds a
    /// learned projection of both to each query, so the model can tell
    /// a closed gripper from an open one at the same place.
    #[serde(default = "official")]
    pub ignore_gripper_state: bool,
}

fn official() -> bool {
    true
}

/// The 3DFA network configuration.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// A name for artifacts and logs.
    pub name: String,
    pub backbone: Backbone,
    /// Required when `backbone = "compact"`.
    pub compact_backbone: Option<CompactBackbone>,
    /// C, the width of every token.
    pub embedding_dim: usize,
    pub num_attn_heads: usize,
    /// Camera names, in the order the encoder takes them.
    pub cameras: Vec<String>,
    /// Height and width the images are resized to (multiples of 8).
    pub image_size: [usize; 2],
    /// Arms (1 or 2), in the robot file's order.
    pub nhand: usize,
    /// Proprioception history length.
    pub nhist: usize,
    /// Poses per prediction (T): 1 for keyposes, more for a trajectory.
    pub horizon: usize,
    /// Width of the instruction features (CLIP text: 512).
    pub text_dim: usize,
    /// Vision-language cross-attention layers.
    pub num_vis_instr_attn_layers: usize,
    /// Shared self-attention layers of the denoiser.
    pub num_shared_attn_layers: usize,
    /// Density-biased sampling keeps N / subsampling_factor scene tokens.
    pub subsampling_factor: usize,
    /// Euler steps of the rectified-flow sampler at inference.
    pub denoising_steps: usize,
    /// Multiplies every 3D rotary frequency. At 1 (the official encoding, and the default) the
    /// highest frequency is 1 radian per metre, so two points 4 cm apart differ by 0.04 rad: a
    /// tabletop scene's cube and gripper are nearly indistinguishable by position. A larger
    /// scale makes centimetres visible to attention; official checkpoints need 1.
    #[serde(default = "official_rotary_scale")]
    pub rotary_scale: f64,
    /// Add one learned projection of world xyz to every scene token's features and every proprio
    /// query. The official model (false, the default) has positions only in the rotary encoding
    /// of queries and keys, so attention can choose tokens by where they are but its values never
    /// say where they were: the model cannot read the cube's or its own gripper's position.
    #[serde(default)]
    pub positions_in_features: bool,
    /// Dropout in training (0.1 in the official code).
    pub dropout: f64,
    pub quirks: Quirks,
}

fn official_rotary_scale() -> f64 {
    1.0
}

impl PolicyConfig {
    /// Scene tokens per camera.
    pub fn tokens_per_camera(&self) -> usize {
        (self.image_size[0] / TOKEN_STRIDE) * (self.image_size[1] / TOKEN_STRIDE)
    }

    /// N: scene tokens over all cameras.
    pub fn scene_tokens(&self) -> usize {
        self.cameras.len() * self.tokens_per_camera()
    }

    /// M: tokens kept by density-biased sampling.
    pub fn sampled_tokens(&self) -> usize {
        self.scene_tokens() / self.subsampling_factor
    }

    /// Widths of the 3D rotary encoding per axis (x, y, z), as the official code splits C.
    pub fn rotary_split(&self) -> [usize; 3] {
        let c = self.embedding_dim;
        let mut d = c / 3;
        if d % 2 == 1 {
            d -= 1;
        }
        [d, d, c - 2 * d]
    }
}

impl Validate for PolicyConfig {
    fn validate(&self) -> Result<(), Invalid> {
        at_least("embedding_dim", self.embedding_dim, 6)?;
        if !self.embedding_dim.is_multiple_of(2) {
            return Err(Invalid::new(
                "embedding_dim",
                format!("must be even (sinusoid and rotary pairs), got {}", self.embedding_dim),
            ));
        }
        at_least("num_attn_heads", self.num_attn_heads, 1)?;
        if !self.embedding_dim.is_multiple_of(self.num_attn_heads) {
            return Err(Invalid::new(
                "num_attn_heads",
                format!("{} heads do not divide embedding_dim {}", self.num_attn_heads, self.embedding_dim),
            ));
        }
        match (self.backbone, &self.compact_backbone) {
            (Backbone::Compact, None) => {
                return Err(Invalid::new("compact_backbone", "required when backbone = \"compact\""));
            }
            (Backbone::ClipRn50, Some(_)) => {
                return Err(Invalid::new("compact_backbone", "only allowed when backbone = \"compact\""));
            }
            (Backbone::Compact, Some(c)) => {
                for (i, w) in c.widths.iter().enumerate() {
                    at_least(&format!("compact_backbone.widths[{i}]"), *w, 1)?;
                }
            }
            (Backbone::ClipRn50, None) => {}
        }
        if self.cameras.is_empty() {
            return Err(Invalid::new("cameras", "at least one camera is needed"));
        }
        unique_names("cameras", self.cameras.iter().map(String::as_str))?;
        for (i, s) in self.image_size.iter().enumerate() {
            if *s == 0 || s % TOKEN_STRIDE != 0 {
                return Err(Invalid::new(
                    format!("image_size[{i}]"),
                    format!("must be a positive multiple of {TOKEN_STRIDE}, got {s}"),
                ));
            }
        }
        if !(1..=2).contains(&self.nhand) {
            return Err(Invalid::new("nhand", format!("must be 1 or 2, got {}", self.nhand)));
        }
        at_least("nhist", self.nhist, 1)?;
        at_least("horizon", self.horizon, 1)?;
        at_least("text_dim", self.text_dim, 1)?;
        at_least("num_vis_instr_attn_layers", self.num_vis_instr_attn_layers, 1)?;
        at_least("num_shared_attn_layers", self.num_shared_attn_layers, 1)?;
        at_least("subsampling_factor", self.subsampling_factor, 1)?;
        if self.sampled_tokens() == 0 {
            return Err(Invalid::new(
                "subsampling_factor",
                format!("{} keeps no token of {}", self.subsampling_factor, self.scene_tokens()),
            ));
        }
        at_least("denoising_steps", self.denoising_steps, 1)?;
        if !(self.rotary_scale.is_finite() && self.rotary_scale > 0.0) {
            return Err(Invalid::new(
                "rotary_scale",
                format!("must be a positive finite number, got {}", self.rotary_scale),
            ));
        }
        fraction("dropout", self.dropout, false)?;
        positive("embedding_dim", self.embedding_dim as f64)
    }
}
