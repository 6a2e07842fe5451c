//! The 3DFA encoder, run once per observation (`3dfa/modeling/encoder/multimodal/encoder3d.py`).
//!
//! images -> backbone (CLIP RN50 + truncated FPN, or the compact backbone) -> stride-8 scene
//! tokens (B, N, C), camera-major then row-major; instruction features (B, Lt, 512) -> Linear ->
//! (B, Lt, C); scene tokens cross-attend to the instruction (`vl_attention`, no positions);
//! proprioception: one learned query per (history, hand) slot, positioned at that slot's xyz,
//! cross-attends with 3D rotary to all scene tokens (`gripper_context_head`), and where the
//! policy does not ignore the gripper state, that slot's orientation and openness are projected
//! and added to its query; where the policy puts positions in the features, one learned
//! projection of world xyz is added to every scene token (before `vl_attention`) and every
//! proprio query; density-biased
//! sampling keeps N / f scene tokens for the denoiser's self-attention.
//!
//! Token positions come in already lifted (B, N, 3): the runtime geometry core computes them,
//! the same code at training and at deployment.

use std::sync::Arc;

use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::tensor::{Int, Tensor};

use super::clip_rn50::{ModifiedResNet, RES_CHANNELS};
use super::compact::CompactBackbone;
use super::dbs;
use super::fpn::FeaturePyramid;
use super::layers::{AttentionModule, AttentionModuleConfig, Context, Dropout, Inputs};
use super::position::Rotary3d;
use super::vars::{Init, Vars};
use crate::import::ImportError;
use flowactor_runtime::config::PolicyConfig;
use flowactor_runtime::config::policy::{Backbone, TOKEN_STRIDE};

/// CLIP's image normalisation.
const CLIP_MEAN: [f64; 3] = [0.48145466, 0.4578275, 0.40821073];
const CLIP_STD: [f64; 3] = [0.26862954, 0.26130258, 0.27577711];
/// Cross-attention layers of the proprioception head (official value).
const PROPRIO_LAYERS: usize = 3;
/// Proprio channels after the position: the orientation quaternion (xyzw) and the openness.
pub(crate) const GRIPPER_STATE: usize = 5;

/// One observation batch as the network takes it.
#[derive(Debug, Clone)]
pub struct ObservationBatch {
    /// (B, ncam, 3, H, W), values in [0, 1].
    pub rgb: Tensor<5>,
    /// (B, N, 3) token positions in world metres (lifted point maps).
    pub scene_xyz: Tensor<3>,
    /// (B, Lt, text_dim) instruction features.
    pub text: Tensor<3>,
    /// (B, nhist, nhand, 8): xyz, quaternion xyzw, openness (only xyz is used).
    pub proprio: Tensor<4>,
    /// The frozen CLIP trunk's res3, res4, res5 of the B x ncam images, computed outside the
    /// model (training runs the trunk on the native plan, see `train::trunk`); `None` runs it
    /// here. Ignored by the compact backbone.
    pub trunk: Option<[Tensor<4>; 3]>,
    /// Training-time dropout for this batch (encoder and denoiser); `None` at inference.
    pub dropout: Option<Arc<Dropout>>,
}

/// What the denoiser reuses at every step.
#[derive(Debug, Clone)]
pub struct EncoderOutput {
    /// (B, N, C) scene tokens after vision-language attention.
    pub scene_feats: Tensor<3>,
    /// (B, N, 3).
    pub scene_xyz: Tensor<3>,
    /// (B, Lt, C).
    pub instr_feats: Tensor<3>,
    /// (B, nhist * nhand, C).
    pub proprio_feats: Tensor<3>,
    /// (B, M, C) density-biased sample.
    pub sampled_feats: Tensor<3>,
    /// (B, M, 3).
    pub sampled_xyz: Tensor<3>,
    /// (B, M) indices of the sample into the scene tokens.
    pub sampled_indices: Tensor<2, Int>,
    /// The observation's dropout, for the denoiser.
    pub dropout: Option<Arc<Dropout>>,
}

#[derive(Module, Debug)]
pub struct Encoder {
    pub(crate) backbone: Option<ModifiedResNet>,
    pub(crate) feature_pyramid: Option<FeaturePyramid>,
    pub(crate) compact_backbone: Option<CompactBackbone>,
    pub(crate) normalize_mean: Param<Tensor<4>>,
    pub(crate) normalize_std: Param<Tensor<4>>,
    pub(crate) instruction_encoder: Linear,
    pub(crate) vl_attention: AttentionModule,
    pub(crate) curr_gripper_embed: Param<Tensor<2>>,
    /// Orientation (quaternion) and openness of each proprio slot -> C, added to its query;
    /// absent where the policy ignores the gripper state (the official model).
    pub(crate) gripper_state_encoder: Option<Linear>,
    /// World xyz -> C, added to every scene token and proprio query where the policy puts
    /// positions in the features (attention's values then carry where a token is).
    pub(crate) position_encoder: Option<Linear>,
    pub(crate) gripper_context_head: AttentionModule,
    pub(crate) dim: usize,
    pub(crate) rotary_scale: f32,
    pub(crate) keep: usize,
}

impl Encoder {
    /// At `vars` (`encoder`).
    pub(crate) fn new(vars: &Vars, cfg: &PolicyConfig) -> Result<Self, ImportError> {
        let c = cfg.embedding_dim;
        let device = vars.device().clone();
        let (backbone, feature_pyramid, compact_backbone) = match cfg.backbone {
            Backbone::ClipRn50 => (
                Some(ModifiedResNet::new(&vars.pp("backbone"))?),
                Some(FeaturePyramid::new(&vars.pp("feature_pyramid"), RES_CHANNELS, c)?),
                None,
            ),
            Backbone::Compact => {
                let widths = cfg.compact_backbone.as_ref().map(|b| b.widths).unwrap_or([16, 32, 64]);
                (None, None, Some(CompactBackbone::new(&vars.pp("compact_backbone"), widths, c)?))
            }
        };
        // Buffers with fixed values: taken from the checkpoint when importing (they must be
        // there), CLIP's constants otherwise.
        let norm = vars.pp("normalize");
        let (normalize_mean, normalize_std) = if vars.is_checkpoint() {
            (norm.frozen("mean", [1, 3, 1, 1], Init::Zeros)?, norm.frozen("std", [1, 3, 1, 1], Init::Ones)?)
        } else {
            let to = |v: [f64; 3]| Tensor::<1>::from_floats(v.map(|x| x as f32), &device).reshape([1, 3, 1, 1]);
            (
                Param::from_tensor(to(CLIP_MEAN)).set_require_grad(false),
                Param::from_tensor(to(CLIP_STD)).set_require_grad(false),
            )
        };
        let text = |layers, ffn| AttentionModuleConfig {
            layers,
            dim: c,
            heads: cfg.num_attn_heads,
            ffn_dim: ffn,
            adaln: false,
        };
        let slots = cfg.nhist * cfg.nhand;
        Ok(Self {
            backbone,
            feature_pyramid,
            compact_backbone,
            normalize_mean,
            normalize_std,
            instruction_encoder: vars.pp("instruction_encoder").linear(cfg.text_dim, c)?,
            vl_attention: AttentionModule::new(&vars.pp("vl_attention"), text(cfg.num_vis_instr_attn_layers, 4 * c))?,
            curr_gripper_embed: vars.pp("curr_gripper_embed").param("weight", [slots, c], Init::Normal(1.0))?,
            gripper_state_encoder: if cfg.quirks.ignore_gripper_state {
                None
            } else {
                Some(vars.pp("gripper_state_encoder").linear(GRIPPER_STATE, c)?)
            },
            position_encoder: if cfg.positions_in_features {
                Some(vars.pp("position_encoder").linear(3, c)?)
            } else {
                None
            },
            gripper_context_head: AttentionModule::new(&vars.pp("gripper_context_head"), text(PROPRIO_LAYERS, c))?,
            dim: c,
            rotary_scale: cfg.rotary_scale as f32,
            keep: cfg.sampled_tokens(),
        })
    }

    /// Stride-8 features of every camera as scene tokens (B, ncam * h * w, C).
    fn scene_tokens(&self, rgb: Tensor<5>, trunk_out: Option<[Tensor<4>; 3]>) -> Tensor<3> {
        let [b, ncam, _, h, w] = rgb.dims();
        // Normalised images, only for a backbone that runs here (not when the trunk's features
        // came from outside).
        let images =
            || (rgb.clone().reshape([b * ncam, 3, h, w]) - self.normalize_mean.val()) / self.normalize_std.val();
        let feats = match (&self.backbone, &self.feature_pyramid, &self.compact_backbone, trunk_out) {
            (Some(_), Some(fpn), _, Some(res)) => fpn.forward(res),
            (Some(trunk), Some(fpn), _, None) => fpn.forward(trunk.forward(images())),
            (_, _, Some(compact), _) => compact.forward(images()),
            _ => unreachable!("Encoder::new builds exactly one backbone"),
        };
        let [_, c, fh, fw] = feats.dims();
        debug_assert_eq!((fh * TOKEN_STRIDE, fw * TOKEN_STRIDE), (h, w));
        // (B*ncam, C, fh, fw) -> (B, ncam * fh * fw, C), camera-major then row-major.
        feats.reshape([b, ncam, c, fh * fw]).swap_dims(2, 3).reshape([b, ncam * fh * fw, c])
    }

    pub(crate) fn forward(&self, obs: &ObservationBatch) -> EncoderOutput {
        let scene = self.scene_tokens(obs.rgb.clone(), obs.trunk.clone());
        let [b, n, _] = scene.dims();
        let scene = match &self.position_encoder {
            Some(encoder) => scene + encoder.forward(obs.scene_xyz.clone()),
            None => scene,
        };
        let instr_feats = self.instruction_encoder.forward(obs.text.clone());
        let scene_feats = self.vl_attention.forward(
            scene,
            &Inputs {
                context: Some(Context { tokens: &instr_feats, rope: None }),
                dropout: obs.dropout.as_deref(),
                ..Default::default()
            },
        );
        let scene_rope = Rotary3d::new(obs.scene_xyz.clone(), self.dim, self.rotary_scale);

        let [_, nhist, nhand, _] = obs.proprio.dims();
        let slots = nhist * nhand;
        let proprio_xyz = obs.proprio.clone().narrow(3, 0, 3).reshape([b, slots, 3]);
        let proprio_rope = Rotary3d::new(proprio_xyz.clone(), self.dim, self.rotary_scale);
        let queries = self.curr_gripper_embed.val().unsqueeze_dim::<3>(0).expand([b, slots, self.dim]);
        let queries = match &self.position_encoder {
            Some(encoder) => queries + encoder.forward(proprio_xyz),
            None => queries,
        };
        let queries = match &self.gripper_state_encoder {
            Some(encoder) => {
                let state = obs.proprio.clone().narrow(3, 3, GRIPPER_STATE).reshape([b, slots, GRIPPER_STATE]);
                queries + encoder.forward(state)
            }
            None => queries,
        };
        let proprio_feats = self.gripper_context_head.forward(
            queries,
            &Inputs {
                rope: Some(&proprio_rope),
                context: Some(Context { tokens: &scene_feats, rope: Some(&scene_rope) }),
                dropout: obs.dropout.as_deref(),
                ..Default::default()
            },
        );

        debug_assert!(self.keep <= n);
        let idx = dbs::sample_indices(&scene_feats, self.keep);
        EncoderOutput {
            sampled_feats: dbs::gather_tokens(scene_feats.clone(), &idx),
            sampled_xyz: dbs::gather_tokens(obs.scene_xyz.clone(), &idx),
            sampled_indices: idx,
            scene_feats,
            scene_xyz: obs.scene_xyz.clone(),
            instr_feats,
            proprio_feats,
            dropout: obs.dropout.clone(),
        }
    }
}

impl Encoder {
    /// Parameters that training never updates: the CLIP trunk and the normalisation buffers.
    pub(crate) fn frozen_parameters(&self) -> usize {
        self.backbone.as_ref().map_or(0, |b| b.num_params())
            + self.normalize_mean.num_params()
            + self.normalize_std.num_params()
    }
}
