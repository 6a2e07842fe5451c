//! The denoiser ("prediction head", `3dfa/modeling/policy/base_denoise_actor.py`,
//! `TransformerHead`): one denoising step, run K times per observation.
//!
//! trajectory tokens (from the trajectory encoder, plus the hand embedding) -> cross-attention to
//! the instruction (the time-index embedding added to the queries, then to the tokens) ->
//! AdaLN-conditioned cross-attention to all N scene tokens (3D rotary) -> AdaLN self-attention
//! over [trajectory tokens ; M sampled tokens] -> a rotation branch and a position branch (two
//! more self-attention layers each, a projection and an MLP) -> openness from the position
//! branch's features. The AdaLN signal is MLP_t(sinusoid(t)) + MLP_p(proprioception features).

use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::tensor::activation::relu;
use burn::tensor::{Tensor, TensorData};

use super::encoder::EncoderOutput;
use super::layers::{AttentionModule, AttentionModuleConfig, Context, Inputs};
use super::position::{Rotary3d, sinusoid};
use super::vars::{Init, Vars};
use crate::import::ImportError;
use flowactor_runtime::config::PolicyConfig;

/// Self-attention layers of each output branch (official value).
const BRANCH_LAYERS: usize = 2;

/// Linear -> ReLU -> Linear (keys `.0` and `.2`).
#[derive(Module, Debug)]
pub struct Mlp {
    pub(crate) fc1: Linear,
    pub(crate) fc2: Linear,
}

impl Mlp {
    fn new(
        vars: &Vars,
        first: &str,
        second: &str,
        d_in: usize,
        d_hidden: usize,
        d_out: usize,
    ) -> Result<Self, ImportError> {
        Ok(Self { fc1: vars.pp(first).linear(d_in, d_hidden)?, fc2: vars.pp(second).linear(d_hidden, d_out)? })
    }

    fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        self.fc2.forward(relu(self.fc1.forward(x)))
    }
}

#[derive(Module, Debug)]
pub struct PredictionHead {
    pub(crate) time_emb: Mlp,
    pub(crate) curr_gripper_emb: Mlp,
    pub(crate) hand_embed: Option<Param<Tensor<2>>>,
    pub(crate) traj_lang_attention: AttentionModule,
    pub(crate) cross_attn: AttentionModule,
    pub(crate) self_attn: AttentionModule,
    pub(crate) rotation_self_attn: AttentionModule,
    pub(crate) rotation_proj: Linear,
    pub(crate) rotation_predictor: Mlp,
    pub(crate) position_self_attn: AttentionModule,
    pub(crate) position_proj: Linear,
    pub(crate) position_predictor: Mlp,
    pub(crate) openess_predictor: Mlp,
    pub(crate) dim: usize,
    pub(crate) rotary_scale: f32,
    pub(crate) horizon: usize,
    pub(crate) nhand: usize,
    pub(crate) tiled_time_index: bool,
}

impl PredictionHead {
    /// At `vars` (`prediction_head`).
    pub(crate) fn new(vars: &Vars, cfg: &PolicyConfig) -> Result<Self, ImportError> {
        let c = cfg.embedding_dim;
        let module = |layers, ffn, adaln| AttentionModuleConfig {
            layers,
            dim: c,
            heads: cfg.num_attn_heads,
            ffn_dim: ffn,
            adaln,
        };
        let slots = cfg.nhist * cfg.nhand;
        Ok(Self {
            time_emb: Mlp::new(&vars.pp("time_emb"), "1", "3", c, c, c)?,
            curr_gripper_emb: Mlp::new(&vars.pp("curr_gripper_emb"), "0", "2", slots * c, c, c)?,
            hand_embed: if cfg.nhand > 1 {
                Some(vars.pp("hand_embed").param("weight", [cfg.nhand, c], Init::Normal(1.0))?)
            } else {
                None
            },
            traj_lang_attention: AttentionModule::new(&vars.pp("traj_lang_attention"), module(1, 4 * c, false))?,
            cross_attn: AttentionModule::new(&vars.pp("cross_attn"), module(2, c, true))?,
            self_attn: AttentionModule::new(&vars.pp("self_attn"), module(cfg.num_shared_attn_layers, c, true))?,
            rotation_self_attn: AttentionModule::new(&vars.pp("rotation_self_attn"), module(BRANCH_LAYERS, c, true))?,
            rotation_proj: vars.pp("rotation_proj").linear(c, c)?,
            rotation_predictor: Mlp::new(&vars.pp("rotation_predictor"), "0", "2", c, c, 6)?,
            position_self_attn: AttentionModule::new(&vars.pp("position_self_attn"), module(BRANCH_LAYERS, c, true))?,
            position_proj: vars.pp("position_proj").linear(c, c)?,
            position_predictor: Mlp::new(&vars.pp("position_predictor"), "0", "2", c, c, 3)?,
            openess_predictor: Mlp::new(&vars.pp("openess_predictor"), "0", "2", c, c, 1)?,
            dim: c,
            rotary_scale: cfg.rotary_scale as f32,
            horizon: cfg.horizon,
            nhand: cfg.nhand,
            tiled_time_index: cfg.quirks.tiled_time_index,
        })
    }

    /// Adds the hand embedding to encoded trajectory tokens (B, T, nhand, C) and flattens them
    /// to (B, T * nhand, C) in (t, hand) order.
    pub(crate) fn embed_hands(&self, traj: Tensor<4>) -> Tensor<3> {
        let [b, t, h, c] = traj.dims();
        let traj = match &self.hand_embed {
            Some(e) => traj + e.val().reshape([1, 1, h, c]),
            None => traj,
        };
        traj.reshape([b, t * h, c])
    }

    /// Sinusoidal embedding of the trajectory index for every token, (1, T * nhand, C).
    pub(crate) fn time_index_embedding(&self, device: &burn::tensor::Device) -> Tensor<3> {
        let (t, h) = (self.horizon, self.nhand);
        // Tokens are in (t, hand) order, token k = t * nhand + hand. The official code tiles the
        // sequence [e_0 .. e_{T-1}] nhand times, so token k gets e_{k mod T} (misaligned for two
        // hands and T > 1); the fixed form gives token k its own step, e_{k / nhand}.
        let index: Vec<f32> =
            (0..t * h).map(|k| if self.tiled_time_index { (k % t) as f32 } else { (k / h) as f32 }).collect();
        let x = Tensor::<1>::from_data(TensorData::new(index, [t * h]), device);
        sinusoid(x, self.dim).unsqueeze_dim(0)
    }

    /// One denoising step: trajectory tokens (B, T * nhand, C) at world positions (B, T * nhand, 3),
    /// time `t` (B,) -> (B, T * nhand, 10) = [position velocity 3, rotation velocity 6, openness logit].
    pub(crate) fn forward(&self, traj: Tensor<3>, traj_xyz: Tensor<3>, t: Tensor<1>, enc: &EncoderOutput) -> Tensor<3> {
        let [b, l, c] = traj.dims();
        let device = traj.device();
        let e = self.time_index_embedding(&device).expand([b, l, c]);
        let traj = self.traj_lang_attention.forward(
            traj,
            &Inputs {
                query_embed: Some(&e),
                context: Some(Context { tokens: &enc.instr_feats, rope: None }),
                dropout: enc.dropout.as_deref(),
                ..Default::default()
            },
        ) + e;

        let [_, slots, _] = enc.proprio_feats.dims();
        let cond = self.time_emb.forward(sinusoid(t, c))
            + self.curr_gripper_emb.forward(enc.proprio_feats.clone().reshape([b, slots * c]));

        let traj_rope = Rotary3d::new(traj_xyz, c, self.rotary_scale);
        let scene_rope = Rotary3d::new(enc.scene_xyz.clone(), c, self.rotary_scale);
        let traj = self.cross_attn.forward(
            traj,
            &Inputs {
                rope: Some(&traj_rope),
                context: Some(Context { tokens: &enc.scene_feats, rope: Some(&scene_rope) }),
                cond: Some(&cond),
                dropout: enc.dropout.as_deref(),
                ..Default::default()
            },
        );

        let sampled_rope = Rotary3d::new(enc.sampled_xyz.clone(), c, self.rotary_scale);
        let rope = Rotary3d::cat(&traj_rope, &sampled_rope);
        let seq = Tensor::cat(vec![traj, enc.sampled_feats.clone()], 1);
        let inputs =
            Inputs { rope: Some(&rope), cond: Some(&cond), dropout: enc.dropout.as_deref(), ..Default::default() };
        let seq = self.self_attn.forward(seq, &inputs);

        let rot = self.rotation_self_attn.forward(seq.clone(), &inputs).narrow(1, 0, l);
        let rot = self.rotation_predictor.forward(self.rotation_proj.forward(rot));
        let pos_feats = self.position_proj.forward(self.position_self_attn.forward(seq, &inputs).narrow(1, 0, l));
        let pos = self.position_predictor.forward(pos_feats.clone());
        let open = self.openess_predictor.forward(pos_feats);
        Tensor::cat(vec![pos, rot, open], 2)
    }
}
