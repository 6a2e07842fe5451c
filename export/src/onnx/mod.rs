//! Tracing the Burn model to ONNX: the model artifact (docs/ARTIFACT.md).
//!
//! Burn imports ONNX but cannot export it, so each component emits its own nodes ([`emit`]) into a
//! graph builder over `tract_onnx::pb` ([`graph`]). Two graphs, static shapes for a given camera
//! count and instruction length, opset 17:
//!
//! - `encoder.onnx`, once per observation: `rgb`, `scene_xyz`, `text`, `proprio` -> the scene
//!   tokens, instruction and proprioception features, the density-biased sample (TopK inside the
//!   graph), and what every denoising step reuses: the rotated keys and values of the scene tokens
//!   for both cross-attention layers, those of the instruction, and the proprioception half of the
//!   AdaLN signal (`cache/...` outputs);
//! - `denoiser.onnx`, one denoising step: `x_t`, `t` and the cache -> `velocity`, `open_logit`.
//!
//! The Euler loop, the noise, un-normalisation and 6D -> quaternion stay in the runtime. The
//! workspace bounds are baked into the denoiser (it needs world positions for the rotary encoding)
//! and written to the manifest.

pub mod check;
pub(crate) mod emit;
pub(crate) mod graph;
pub mod weights;

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use flowactor_runtime::artifact::{
    DType, ExecutionSpec, FORMAT_VERSION, GraphSpec, Graphs, InstructionsSpec, MANIFEST, Manifest, TensorSpec,
    WorkspaceBounds, sha256_hex,
};
use flowactor_runtime::config::PolicyConfig;
use flowactor_runtime::language::InstructionBank;
use prost::Message;
use tract_onnx::pb;

use crate::model::encoder::GRIPPER_STATE;
use crate::model::position::sinusoid_frequencies;
use crate::model::{FlowMatchActor, ModelError, read};
use emit::{Ctx, Rope, attention_module, keys_values, linear, mlp, values};
use graph::Graph;

/// The denoiser graph's outer scope: it prefixes every name there and is no module of the model.
pub(crate) const DENOISER_SCOPE: &str = "denoiser";

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ExportError {
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    Import(#[from] crate::import::ImportError),
    #[error("{}: {source}", .path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("manifest: {0}")]
    Manifest(String),
    #[error("instruction table: {0}")]
    Instructions(String),
    #[error("internal error while tracing {0}")]
    Internal(&'static str),
}

/// The frozen CLIP trunk alone (training runs it on the native plan, see `train::trunk`): one
/// image `images` (1, 3, H, W) in [0, 1] -> `res3` (1, 512, H/8, W/8), `res4` (1, 1024, H/16,
/// W/16), `res5` (1, 2048, H/32, W/32), CLIP's normalisation included. `None` for the compact
/// backbone, which is trained.
pub(crate) fn trunk_model(model: &FlowMatchActor, h: usize, w: usize) -> Result<Option<pb::ModelProto>, ExportError> {
    let enc = &model.encoder;
    let Some(trunk) = &enc.backbone else { return Ok(None) };
    let mut g = Graph::new("flowactor_clip_trunk");
    let x = g.input("images", &[1, 3, h, w]);
    let res = g.scoped("encoder", |g| -> Result<_, ExportError> {
        let mean = g.weight("normalize.mean", values(&enc.normalize_mean)?, &[1, 3, 1, 1]);
        let std = g.weight("normalize.std", values(&enc.normalize_std)?, &[1, 3, 1, 1]);
        let x = g.sub(&x, &mean);
        let x = g.div(&x, &std);
        emit::clip_rn50(g, trunk, &x)
    })?;
    for ((name, value), (c, s)) in ["res3", "res4", "res5"].iter().zip(&res).zip([(512, 8), (1024, 16), (2048, 32)]) {
        g.output(name, value, &[1, c, h / s, w / s]);
    }
    Ok(Some(g.into_model()))
}

fn spec(name: &str, shape: &[usize]) -> TensorSpec {
    TensorSpec { name: name.into(), dtype: DType::F32, shape: shape.to_vec() }
}

struct Traced {
    graph: Graph,
    inputs: Vec<TensorSpec>,
    outputs: Vec<TensorSpec>,
}

impl Traced {
    fn input(&mut self, name: &str, shape: &[usize]) -> String {
        self.inputs.push(spec(name, shape));
        self.graph.input(name, shape)
    }

    fn output(&mut self, name: &str, value: &str, shape: &[usize]) {
        self.outputs.push(spec(name, shape));
        self.graph.output(name, value, shape);
    }
}

fn trace_encoder(model: &FlowMatchActor, cfg: &PolicyConfig, text_tokens: usize) -> Result<Traced, ExportError> {
    let enc = &model.encoder;
    let head = &model.prediction_head;
    let c = cfg.embedding_dim;
    let [h, w] = cfg.image_size;
    let ncam = cfg.cameras.len();
    let n = cfg.scene_tokens();
    let m_keep = cfg.sampled_tokens();
    let slots = cfg.nhist * cfg.nhand;
    let lt = text_tokens;
    let (heads, hd) = (cfg.num_attn_heads, c / cfg.num_attn_heads);
    let mut t = Traced { graph: Graph::new("flowactor_encoder"), inputs: Vec::new(), outputs: Vec::new() };
    let rgb = t.input("rgb", &[1, ncam, 3, h, w]);
    let scene_xyz = t.input("scene_xyz", &[1, n, 3]);
    let text = t.input("text", &[1, lt, cfg.text_dim]);
    let proprio = t.input("proprio", &[1, cfg.nhist, cfg.nhand, 8]);
    let g = &mut t.graph;

    let (scene_feats, instr, proprio_feats, sampled_feats, sampled_xyz, scene_rope) =
        g.scoped("encoder", |g| -> Result<_, ExportError> {
            let images = g.reshape(&rgb, &[ncam, 3, h, w]);
            let mean = g.weight("normalize.mean", values(&enc.normalize_mean)?, &[1, 3, 1, 1]);
            let std = g.weight("normalize.std", values(&enc.normalize_std)?, &[1, 3, 1, 1]);
            let x = g.sub(&images, &mean);
            let x = g.div(&x, &std);
            let feats = match (&enc.backbone, &enc.feature_pyramid, &enc.compact_backbone) {
                (Some(trunk), Some(fpn), _) => {
                    let res = emit::clip_rn50(g, trunk, &x)?;
                    emit::fpn(g, fpn, &res, ncam, (h, w))?
                }
                (_, _, Some(compact)) => emit::compact(g, compact, &x)?,
                _ => return Err(ExportError::Internal("backbone")),
            };
            let per = n / ncam;
            let tokens = g.reshape(&feats, &[1, ncam, c, per]);
            let tokens = g.transpose(&tokens, &[0, 1, 3, 2]);
            let scene = g.reshape(&tokens, &[1, n, c]);
            let scene = match &enc.position_encoder {
                Some(encoder) => {
                    let e = linear(g, "position_encoder", encoder, &scene_xyz)?;
                    g.add(&scene, &e)
                }
                None => scene,
            };
            let instr = linear(g, "instruction_encoder", &enc.instruction_encoder, &text)?;
            let scene_feats = attention_module(
                g,
                "vl_attention",
                &enc.vl_attention,
                &scene,
                n,
                None,
                None,
                Ctx::Tokens { x: &instr, len: lt, rope: None },
                None,
            )?;
            let scene_rope = Rope::new(g, "scene_rope", &scene_xyz, c, enc.rotary_scale);
            let pxyz = g.slice(&proprio, 3, 0, 3);
            let pxyz = g.reshape(&pxyz, &[1, slots, 3]);
            let proprio_rope = Rope::new(g, "proprio_rope", &pxyz, c, enc.rotary_scale);
            let queries = g.weight("curr_gripper_embed.weight", values(&enc.curr_gripper_embed)?, &[1, slots, c]);
            let queries = match &enc.position_encoder {
                Some(encoder) => {
                    let e = linear(g, "position_encoder", encoder, &pxyz)?;
                    g.add(&queries, &e)
                }
                None => queries,
            };
            let queries = match &enc.gripper_state_encoder {
                Some(encoder) => {
                    let state = g.slice(&proprio, 3, 3, GRIPPER_STATE);
                    let state = g.reshape(&state, &[1, slots, GRIPPER_STATE]);
                    let e = linear(g, "gripper_state_encoder", encoder, &state)?;
                    g.add(&queries, &e)
                }
                None => queries,
            };
            let proprio_feats = attention_module(
                g,
                "gripper_context_head",
                &enc.gripper_context_head,
                &queries,
                slots,
                Some(&proprio_rope),
                None,
                Ctx::Tokens { x: &scene_feats, len: n, rope: Some(&scene_rope) },
                None,
            )?;
            // Density-biased sampling, as torch.cdist computes it for large sets.
            let (sampled_feats, sampled_xyz) = g.scoped("density_biased_sampling", |g| {
                let sq = g.mul(&scene_feats, &scene_feats);
                let axes = g.ints(&[2]);
                let sq = g.op("ReduceSum", &[&sq, &axes], vec![graph::attr_int("keepdims", 1)]);
                let sq_t = g.transpose(&sq, &[0, 2, 1]);
                let st = g.transpose(&scene_feats, &[0, 2, 1]);
                let gram = g.matmul(&scene_feats, &st);
                let two = g.scalar(2.0);
                let gram2 = g.mul(&gram, &two);
                let d2 = g.add(&sq, &sq_t);
                let d2 = g.sub(&d2, &gram2);
                let floor = g.scalar(1e-30);
                let d2 = g.op("Max", &[&d2, &floor], vec![]);
                let dist = g.op("Sqrt", &[&d2], vec![]);
                let neg = g.neg(&dist);
                let k = crate::model::dbs::NEIGHBOURS.min(n);
                let kk = g.ints(&[k as i64]);
                let near =
                    g.op_n("TopK", &[&neg, &kk], vec![graph::attr_int("axis", 2), graph::attr_int("largest", 1)], 2);
                let sum = g.op("ReduceSum", &[&near[0], &axes], vec![graph::attr_int("keepdims", 0)]);
                let scale = g.scalar(-1.0 / k as f32);
                let score = g.mul(&sum, &scale);
                let mm = g.ints(&[m_keep as i64]);
                let top = g.op_n(
                    "TopK",
                    &[&score, &mm],
                    vec![graph::attr_int("axis", 1), graph::attr_int("largest", 1), graph::attr_int("sorted", 1)],
                    2,
                );
                let idx = g.reshape(&top[1], &[m_keep]);
                let f = g.op("Gather", &[&scene_feats, &idx], vec![graph::attr_int("axis", 1)]);
                let x = g.op("Gather", &[&scene_xyz, &idx], vec![graph::attr_int("axis", 1)]);
                (f, x)
            });
            Ok((scene_feats, instr, proprio_feats, sampled_feats, sampled_xyz, scene_rope))
        })?;

    // What the denoiser reuses at every step.
    let cache = g.scoped("prediction_head", |g| -> Result<_, ExportError> {
        let mut kv = Vec::new();
        let (k, v) = g.scoped("traj_lang_attention/attn_layers.0", |g| {
            keys_values(g, &head.traj_lang_attention.attn_layers[0].attention, &instr, lt, None)
        })?;
        kv.push(("cache/lang_keys".to_string(), k, vec![1, heads, hd, lt]));
        kv.push(("cache/lang_values".to_string(), v, vec![1, heads, lt, hd]));
        for (i, layer) in head.cross_attn.attn_layers.iter().enumerate() {
            let (k, v) = g.scoped(format!("cross_attn/attn_layers.{i}"), |g| {
                keys_values(g, &layer.attention, &scene_feats, n, Some(&scene_rope))
            })?;
            kv.push((format!("cache/cross_attn.{i}.keys"), k, vec![1, heads, hd, n]));
            kv.push((format!("cache/cross_attn.{i}.values"), v, vec![1, heads, n, hd]));
        }
        let flat = g.reshape(&proprio_feats, &[1, slots * c]);
        let p = mlp(g, "curr_gripper_emb", ("0", "2"), &head.curr_gripper_emb, &flat)?;
        kv.push(("cache/proprio_condition".to_string(), p, vec![1, c]));
        Ok(kv)
    })?;

    t.output("scene_feats", &scene_feats, &[1, n, c]);
    t.output("instr_feats", &instr, &[1, lt, c]);
    t.output("proprio_feats", &proprio_feats, &[1, slots, c]);
    t.output("sampled_feats", &sampled_feats, &[1, m_keep, c]);
    t.output("sampled_xyz", &sampled_xyz, &[1, m_keep, 3]);
    for (name, value, shape) in &cache {
        t.output(name, value, shape);
    }
    Ok(t)
}

fn trace_denoiser(model: &FlowMatchActor, cfg: &PolicyConfig, text_tokens: usize) -> Result<Traced, ExportError> {
    let head = &model.prediction_head;
    let c = cfg.embedding_dim;
    let n = cfg.scene_tokens();
    let m_keep = cfg.sampled_tokens();
    let (horizon, nhand) = (cfg.horizon, cfg.nhand);
    let l = horizon * nhand;
    let s_len = l + m_keep;
    let (heads, hd) = (cfg.num_attn_heads, c / cfg.num_attn_heads);
    let lt = text_tokens;
    let (min, max) = model.workspace()?;
    let mut t = Traced { graph: Graph::new("flowactor_denoiser"), inputs: Vec::new(), outputs: Vec::new() };
    let x_t = t.input("x_t", &[1, horizon, nhand, 9]);
    let time = t.input("t", &[1]);
    let sampled_feats = t.input("sampled_feats", &[1, m_keep, c]);
    let sampled_xyz = t.input("sampled_xyz", &[1, m_keep, 3]);
    let lang = (t.input("cache/lang_keys", &[1, heads, hd, lt]), t.input("cache/lang_values", &[1, heads, lt, hd]));
    let mut cross = Vec::new();
    for i in 0..head.cross_attn.attn_layers.len() {
        cross.push((
            t.input(&format!("cache/cross_attn.{i}.keys"), &[1, heads, hd, n]),
            t.input(&format!("cache/cross_attn.{i}.values"), &[1, heads, n, hd]),
        ));
    }
    let proprio_cond = t.input("cache/proprio_condition", &[1, c]);
    let device: Device = model.workspace_normalizer.val().device();
    let index_embedding = read(head.time_index_embedding(&device))?;
    let g = &mut t.graph;

    let (velocity, open) = g.scoped(DENOISER_SCOPE, |g| -> Result<_, ExportError> {
        // World positions of the trajectory, for the rotary encoding.
        let xyz = g.slice(&x_t, 3, 0, 3);
        let one = g.scalar(1.0);
        let half_span = g.weight("workspace_half_span", (0..3).map(|a| 0.5 * (max[a] - min[a])).collect(), &[3]);
        let lo = g.weight("workspace_min", min.to_vec(), &[3]);
        let world = g.add(&xyz, &one);
        let world = g.mul(&world, &half_span);
        let world = g.add(&world, &lo);
        let world = g.reshape(&world, &[1, l, 3]);

        let traj = linear(g, "traj_encoder", &model.traj_encoder, &x_t)?;
        let traj = match &head.hand_embed {
            Some(e) => {
                let e = g.weight("prediction_head/hand_embed.weight", values(e)?, &[1, 1, nhand, c]);
                g.add(&traj, &e)
            }
            None => traj,
        };
        let traj = g.reshape(&traj, &[1, l, c]);
        g.scoped("prediction_head", |g| -> Result<_, ExportError> {
            let e = g.weight("time_index_embedding", index_embedding.clone(), &[1, l, c]);
            let lang_kv = [lang.clone()];
            let traj = attention_module(
                g,
                "traj_lang_attention",
                &head.traj_lang_attention,
                &traj,
                l,
                None,
                Some(&e),
                Ctx::Cached { kv: &lang_kv },
                None,
            )?;
            let traj = g.add(&traj, &e);
            // AdaLN signal: MLP(sinusoid(t)) + the cached proprioception part.
            let cond = g.scoped("time_emb", |g| -> Result<String, ExportError> {
                let f = g.weight("frequencies", sinusoid_frequencies(c), &[1, c / 2]);
                let tt = g.reshape(&time, &[1, 1]);
                let ang = g.mul(&tt, &f);
                let sin = g.op("Sin", &[&ang], vec![]);
                let cos = g.op("Cos", &[&ang], vec![]);
                let emb = g.concat(&[&sin, &cos], 1);
                let a = linear(g, "1", &head.time_emb.fc1, &emb)?;
                let a = g.relu(&a);
                linear(g, "3", &head.time_emb.fc2, &a)
            })?;
            let cond = g.add(&cond, &proprio_cond);
            let traj_rope = Rope::new(g, "trajectory_rope", &world, c, head.rotary_scale);
            let traj = attention_module(
                g,
                "cross_attn",
                &head.cross_attn,
                &traj,
                l,
                Some(&traj_rope),
                None,
                Ctx::Cached { kv: &cross },
                Some(&cond),
            )?;
            let sampled_rope = Rope::new(g, "sampled_rope", &sampled_xyz, c, head.rotary_scale);
            let rope = Rope::cat(g, &traj_rope, &sampled_rope);
            let seq = g.concat(&[&traj, &sampled_feats], 1);
            let seq = attention_module(
                g,
                "self_attn",
                &head.self_attn,
                &seq,
                s_len,
                Some(&rope),
                None,
                Ctx::SelfAttention,
                Some(&cond),
            )?;
            let rot = attention_module(
                g,
                "rotation_self_attn",
                &head.rotation_self_attn,
                &seq,
                s_len,
                Some(&rope),
                None,
                Ctx::SelfAttention,
                Some(&cond),
            )?;
            let rot = g.slice(&rot, 1, 0, l);
            let rot = linear(g, "rotation_proj", &head.rotation_proj, &rot)?;
            let rot = mlp(g, "rotation_predictor", ("0", "2"), &head.rotation_predictor, &rot)?;
            let pos = attention_module(
                g,
                "position_self_attn",
                &head.position_self_attn,
                &seq,
                s_len,
                Some(&rope),
                None,
                Ctx::SelfAttention,
                Some(&cond),
            )?;
            let pos = g.slice(&pos, 1, 0, l);
            let p = linear(g, "position_proj", &head.position_proj, &pos)?;
            let pos = mlp(g, "position_predictor", ("0", "2"), &head.position_predictor, &p)?;
            let open = mlp(g, "openess_predictor", ("0", "2"), &head.openess_predictor, &p)?;
            let v = g.concat(&[&pos, &rot], 2);
            let v = g.reshape(&v, &[1, horizon, nhand, 9]);
            let open = g.reshape(&open, &[1, horizon, nhand, 1]);
            Ok((v, open))
        })
    })?;
    t.output("velocity", &velocity, &[1, horizon, nhand, 9]);
    t.output("open_logit", &open, &[1, horizon, nhand, 1]);
    Ok(t)
}

/// Traces `model` (configured by `cfg`) for `text_tokens` instruction tokens into `out_dir`:
/// `encoder.onnx`, `denoiser.onnx` and `manifest.toml`, with the default execution. Returns the
/// manifest.
pub fn export(
    model: &FlowMatchActor,
    cfg: &PolicyConfig,
    text_tokens: usize,
    out_dir: &Path,
) -> Result<Manifest, ExportError> {
    export_with(model, cfg, text_tokens, ExecutionSpec::default(), None, out_dir)
}

/// The artifact's instruction table file.
pub const INSTRUCTIONS_FILE: &str = "instructions.safetensors";

/// [`export`] with the manifest's `execution` as given and, when the policy was trained with
/// precomputed instruction features, their table (each entry must have `text_tokens` tokens).
pub fn export_with(
    model: &FlowMatchActor,
    cfg: &PolicyConfig,
    text_tokens: usize,
    execution: ExecutionSpec,
    instructions: Option<&InstructionBank>,
    out_dir: &Path,
) -> Result<Manifest, ExportError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| ExportError::Io { path, source }
    };
    std::fs::create_dir_all(out_dir).map_err(io(out_dir))?;
    let write = |file: &str, traced: Traced| -> Result<GraphSpec, ExportError> {
        let bytes = traced.graph.into_model().encode_to_vec();
        let path = out_dir.join(file);
        std::fs::write(&path, &bytes).map_err(io(&path))?;
        Ok(GraphSpec { file: file.into(), sha256: sha256_hex(&bytes), inputs: traced.inputs, outputs: traced.outputs })
    };
    if let Some(bank) = instructions {
        if bank.dim() != cfg.text_dim {
            return Err(ExportError::Instructions(format!(
                "features are {} wide, the policy's text_dim is {}",
                bank.dim(),
                cfg.text_dim
            )));
        }
        if let Some(lt) = bank.token_counts().into_iter().find(|&lt| lt != text_tokens) {
            return Err(ExportError::Instructions(format!(
                "an instruction has {lt} tokens; the encoder is traced for {text_tokens} (--text-tokens)"
            )));
        }
    }
    let encoder = write("encoder.onnx", trace_encoder(model, cfg, text_tokens)?)?;
    let denoiser = write("denoiser.onnx", trace_denoiser(model, cfg, text_tokens)?)?;
    let (min, max) = model.workspace()?;
    let mut manifest = Manifest {
        format_version: FORMAT_VERSION,
        cameras: cfg.cameras.clone(),
        image_size: cfg.image_size,
        text_tokens,
        nhist: cfg.nhist,
        nhand: cfg.nhand,
        horizon: cfg.horizon,
        denoising_steps: cfg.denoising_steps,
        workspace: WorkspaceBounds { min, max },
        rotation_format: "quat_xyzw".into(),
        graphs: Graphs { encoder, denoiser },
        policy: cfg.clone(),
        execution,
        instructions: None,
    };
    if let Some(bank) = instructions {
        let bytes = bank.to_bytes().map_err(|e| ExportError::Instructions(e.to_string()))?;
        let path = out_dir.join(INSTRUCTIONS_FILE);
        std::fs::write(&path, &bytes).map_err(io(&path))?;
        manifest.instructions = Some(InstructionsSpec {
            file: INSTRUCTIONS_FILE.into(),
            sha256: sha256_hex(&bytes),
            names: bank.names().map(String::from).collect(),
        });
    }
    let text = toml::to_string(&manifest).map_err(|e| ExportError::Manifest(e.to_string()))?;
    let path = out_dir.join(MANIFEST);
    std::fs::write(&path, text).map_err(io(&path))?;
    Ok(manifest)
}
