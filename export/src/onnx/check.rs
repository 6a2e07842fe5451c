//! `flowactor-export check`: open an artifact (manifest, sha256, declared shapes), run it with
//! tract on deterministic random inputs, and optionally compare every stage with the Burn model.

use std::path::Path;
use std::time::Instant;

use burn::tensor::{Device, Tensor, TensorData};
use flowactor_runtime::artifact::tract::{Rollout, TractPolicy};
use flowactor_runtime::artifact::{Artifact, ArtifactError, Manifest};
use flowactor_runtime::rng::Rng;

use crate::model::{EncoderOutput, FlowMatchActor, ModelError, ObservationBatch, read};

/// Inputs of one observation, host side.
#[derive(Debug, Clone)]
pub struct Inputs {
    pub rgb: Vec<f32>,
    pub scene_xyz: Vec<f32>,
    pub text: Vec<f32>,
    pub proprio: Vec<f32>,
    pub noise: Vec<f32>,
}

/// The workspace's generator as reproducible inputs: uniform in [0, 1) and normal, in f32.
struct Uniform(Rng);

impl Uniform {
    fn next(&mut self) -> f32 {
        self.0.unit_f32()
    }

    fn normal(&mut self) -> f32 {
        let (u1, u2) = (self.next().max(1e-7), self.next());
        (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
    }
}

impl Inputs {
    /// Deterministic random inputs for `m`: images in [0, 1], positions inside the workspace.
    pub fn random(m: &Manifest, seed: u64) -> Self {
        let mut u = Uniform(Rng::new(seed));
        let [h, w] = m.image_size;
        let ws = m.workspace;
        let inside = |u: &mut Uniform, count: usize, stride: usize| -> Vec<f32> {
            (0..count * stride)
                .map(|i| {
                    let a = i % stride;
                    if a < 3 { ws.min[a] + u.next() * (ws.max[a] - ws.min[a]) } else { u.next() }
                })
                .collect()
        };
        let n = m.policy.scene_tokens();
        Self {
            rgb: (0..m.cameras.len() * 3 * h * w).map(|_| u.next()).collect(),
            scene_xyz: inside(&mut u, n, 3),
            text: (0..m.text_tokens * m.policy.text_dim).map(|_| u.normal()).collect(),
            proprio: inside(&mut u, m.nhist * m.nhand, 8),
            noise: (0..m.horizon * m.nhand * 9).map(|_| u.normal()).collect(),
        }
    }

    fn observation(&self, m: &Manifest, device: &Device) -> ObservationBatch {
        let [h, w] = m.image_size;
        let t = |v: &Vec<f32>, shape: Vec<usize>| TensorData::new(v.clone(), shape);
        ObservationBatch {
            rgb: Tensor::from_data(t(&self.rgb, vec![1, m.cameras.len(), 3, h, w]), device),
            scene_xyz: Tensor::from_data(t(&self.scene_xyz, vec![1, m.policy.scene_tokens(), 3]), device),
            text: Tensor::from_data(t(&self.text, vec![1, m.text_tokens, m.policy.text_dim]), device),
            proprio: Tensor::from_data(t(&self.proprio, vec![1, m.nhist, m.nhand, 8]), device),
            trunk: None,
            dropout: None,
        }
    }
}

/// Relative L2 error |a - b| / |b|.
pub fn rel_l2(a: &[f32], b: &[f32]) -> f64 {
    let num: f64 = a.iter().zip(b).map(|(x, y)| f64::from(x - y).powi(2)).sum();
    let den: f64 = b.iter().map(|y| f64::from(*y).powi(2)).sum::<f64>().max(f64::MIN_POSITIVE);
    (num / den).sqrt()
}

/// Two float32 implementations' density-biased samples differ only in near-ties when every
/// token one of them holds alone has an exact score within this relative distance of the
/// selection boundary. The scores are means of float32 distances in the matrix-product form
/// (||x||^2 + ||y||^2 - 2 x.y, as `torch.cdist` and the native plan compute them), whose rounding
/// near a token's own distance of 0 is of the order of sqrt(eps) ||x||: up to about a percent of
/// a score. A selection bug (ranking the wrong way, a wrong neighbour count, a wrong gather)
/// picks tokens whose scores lie tens of percent from the boundary.
pub const NEAR_TIE: f64 = 0.02;

/// How two density-biased samples of one scene agree.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SampleAgreement {
    /// M, the sample's length.
    pub samples: usize,
    /// Tokens both samples hold.
    pub shared: usize,
    /// The largest relative distance from the selection boundary of the exact (float64) scores
    /// among the tokens only one sample holds; 0 when the samples are the same set.
    pub worst_gap: f64,
}

impl SampleAgreement {
    /// Whether every token that differs is a near-tie ([`NEAR_TIE`]) and at most `max_differing`
    /// tokens of each sample differ.
    pub fn only_near_ties(&self, max_differing: usize) -> bool {
        self.samples - self.shared <= max_differing && self.worst_gap < NEAR_TIE
    }
}

impl std::fmt::Display for SampleAgreement {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} of {} tokens shared; the differing ones at most {:.2e} (relative) from the selection boundary",
            self.shared, self.samples, self.worst_gap
        )
    }
}

/// Compares two samples (`a_xyz`, `b_xyz`: M positions each) of the scene tokens `scene_xyz`
/// (N positions) whose features are `scene_feats` (N rows): which tokens both hold, and how
/// near the selection boundary of the exact scores the others lie. Tokens are identified by
/// position (a sample gathers the scene's positions bit for bit); a position the scene does not
/// hold counts as a token at infinite distance from the boundary.
pub fn sample_agreement(scene_xyz: &[f32], scene_feats: &[f32], a_xyz: &[f32], b_xyz: &[f32]) -> SampleAgreement {
    let n = scene_xyz.len() / 3;
    let m = a_xyz.len() / 3;
    if n == 0 || m == 0 || !scene_feats.len().is_multiple_of(n) {
        return SampleAgreement { samples: m, shared: 0, worst_gap: f64::INFINITY };
    }
    let index = |p: &[f32]| scene_xyz.chunks(3).position(|q| q == p);
    let a: Vec<Option<usize>> = a_xyz.chunks(3).map(index).collect();
    let b: Vec<Option<usize>> = b_xyz.chunks(3).map(index).collect();
    let shared = a.iter().filter(|i| i.is_some() && b.contains(i)).count();
    let scores = exact_density_scores(scene_feats, n);
    let mut ranked = scores.clone();
    ranked.sort_by(|x, y| y.total_cmp(x));
    let boundary = ranked[m.min(n) - 1];
    let gap = |i: &Option<usize>| match i {
        Some(i) => (scores[*i] - boundary).abs() / boundary.abs().max(f64::MIN_POSITIVE),
        None => f64::INFINITY,
    };
    let worst_gap =
        a.iter().filter(|i| !b.contains(i)).chain(b.iter().filter(|i| !a.contains(i))).map(gap).fold(0.0, f64::max);
    SampleAgreement { samples: m, shared, worst_gap }
}

/// Density scores in float64 with exact distances (a token's own at 0): the mean of each token's
/// k = 8 smallest distances, the ranking without rounding noise.
fn exact_density_scores(feats: &[f32], n: usize) -> Vec<f64> {
    let w = feats.len() / n;
    let k = crate::model::dbs::NEIGHBOURS.min(n);
    let mut d = vec![0.0f64; n];
    (0..n)
        .map(|i| {
            let x = &feats[i * w..(i + 1) * w];
            for (j, dj) in d.iter_mut().enumerate() {
                let y = &feats[j * w..(j + 1) * w];
                *dj = x.iter().zip(y).map(|(a, b)| (f64::from(*a) - f64::from(*b)).powi(2)).sum::<f64>().sqrt();
            }
            d.select_nth_unstable_by(k - 1, f64::total_cmp);
            d[..k].iter().sum::<f64>() / k as f64
        })
        .collect()
}

/// A comparison of the tract run with the Burn model.
#[derive(Debug, Clone, Default)]
pub struct Comparison {
    /// (what, relative L2 error).
    pub errors: Vec<(String, f64)>,
    /// Sampled tokens both chose, of M.
    pub shared_samples: usize,
    pub samples: usize,
    /// The two samples compared token by token ([`sample_agreement`]).
    pub sample: SampleAgreement,
    /// The Burn model's values compared: `scene_feats`, `instr_feats`, `proprio_feats`,
    /// `first_velocity` and `first_open_logit` (on the ONNX run's sample), `trajectory`.
    pub burn: Vec<(String, Vec<f32>)>,
}

impl Comparison {
    /// The largest error.
    pub fn worst(&self) -> f64 {
        self.errors.iter().map(|(_, e)| *e).fold(0.0, f64::max)
    }
}

/// What a check found.
#[derive(Debug, Clone)]
pub struct CheckReport {
    pub manifest: Manifest,
    pub rollout: Rollout,
    /// Wall time of the tract encoder + all denoising steps (one run, after loading).
    pub tract_ms: f64,
    pub comparison: Option<Comparison>,
}

/// Why a check failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CheckError {
    #[error(transparent)]
    Artifact(#[from] ArtifactError),
    #[error("tract run failed: {0}")]
    Run(String),
    #[error("the tract run produced a non-finite value in `{0}`")]
    NonFinite(String),
    #[error(transparent)]
    Model(#[from] ModelError),
}

/// Opens `dir`, runs it with tract on `inputs` (random ones if `None`), compares with `burn` if given.
pub fn check(dir: &Path, inputs: Option<&Inputs>, burn: Option<&FlowMatchActor>) -> Result<CheckReport, CheckError> {
    let artifact = Artifact::open(dir)?;
    let policy = TractPolicy::new(&artifact)?;
    let m = artifact.manifest.clone();
    let owned;
    let inputs = match inputs {
        Some(i) => i,
        None => {
            owned = Inputs::random(&m, 7);
            &owned
        }
    };
    let start = Instant::now();
    let rollout = policy
        .rollout(&inputs.rgb, &inputs.scene_xyz, &inputs.text, &inputs.proprio, &inputs.noise)
        .map_err(CheckError::Run)?;
    let tract_ms = start.elapsed().as_secs_f64() * 1e3;
    for (name, v) in rollout.cache.iter().chain([("trajectory".to_string(), rollout.trajectory.clone())].iter()) {
        if v.iter().any(|x| !x.is_finite()) {
            return Err(CheckError::NonFinite(name.clone()));
        }
    }
    let comparison = match burn {
        Some(model) => Some(compare(model, &m, inputs, &rollout)?),
        None => None,
    };
    Ok(CheckReport { manifest: m, rollout, tract_ms, comparison })
}

/// Compares every stage of `rollout` with the Burn model on the same inputs. The density-biased
/// sample can differ in near-ties between two float32 implementations (docs/MODEL.md), so the
/// denoiser and the trajectory are computed on the ONNX run's sample, and the two samples are
/// compared token by token ([`Comparison::sample`]).
pub fn compare(
    model: &FlowMatchActor,
    m: &Manifest,
    inputs: &Inputs,
    rollout: &Rollout,
) -> Result<Comparison, CheckError> {
    let device = model.workspace_normalizer.val().device();
    let obs = inputs.observation(m, &device);
    let enc = model.encode(&obs)?;
    let get = |n: &str| rollout.cache.iter().find(|(name, _)| name == n).map(|(_, v)| v.clone()).unwrap_or_default();
    let mut c = Comparison::default();
    for (name, ours) in [
        ("scene_feats", read(enc.scene_feats.clone())?),
        ("instr_feats", read(enc.instr_feats.clone())?),
        ("proprio_feats", read(enc.proprio_feats.clone())?),
    ] {
        c.errors.push((name.to_string(), rel_l2(&get(name), &ours)));
        c.burn.push((name.to_string(), ours));
    }
    // Sample overlap, by position (scene positions are distinct random points).
    let ours_xyz = read(enc.sampled_xyz.clone())?;
    let onnx_xyz = get("sampled_xyz");
    c.sample = sample_agreement(&inputs.scene_xyz, &get("scene_feats"), &onnx_xyz, &ours_xyz);
    c.samples = c.sample.samples;
    c.shared_samples = c.sample.shared;

    let [_, mk, dim] = enc.sampled_feats.dims();
    let on_onnx_sample = EncoderOutput {
        sampled_feats: Tensor::from_data(TensorData::new(get("sampled_feats"), [1, mk, dim]), &device),
        sampled_xyz: Tensor::from_data(TensorData::new(onnx_xyz, [1, mk, 3]), &device),
        ..enc
    };
    let shape = [1, m.horizon, m.nhand, 9];
    let noise = Tensor::from_data(TensorData::new(inputs.noise.clone(), shape), &device);
    let first = read(model.denoise(noise, Tensor::<1>::ones([1], &device), &on_onnx_sample))?;
    let velocity: Vec<f32> = first.chunks(10).flat_map(|r| r[..9].to_vec()).collect();
    let logit: Vec<f32> = first.chunks(10).map(|r| r[9]).collect();
    c.errors.push(("denoiser velocity (t = 1)".into(), rel_l2(&rollout.first_velocity, &velocity)));
    c.errors.push(("denoiser open logit (t = 1)".into(), rel_l2(&rollout.first_open_logit, &logit)));
    c.burn.push(("first_velocity".into(), velocity));
    c.burn.push(("first_open_logit".into(), logit));
    // On the ONNX run's sample too: two samples that differ in near-ties start the Euler loop
    // from other keys and values, and their trajectories say nothing about the denoiser.
    let noise = Tensor::from_data(TensorData::new(inputs.noise.clone(), shape), &device);
    let traj = model.sample_from(&on_onnx_sample, noise)?;
    let mut ours = traj.values.clone();
    for (o, r) in ours.chunks_mut(8).zip(rollout.trajectory.chunks(8)) {
        let dot: f32 = o[3..7].iter().zip(&r[3..7]).map(|(a, b)| a * b).sum();
        if dot < 0.0 {
            o[3..7].iter_mut().for_each(|x| *x = -*x);
        }
    }
    c.errors.push(("trajectory".into(), rel_l2(&rollout.trajectory, &ours)));
    c.burn.push(("trajectory".into(), ours));
    Ok(c)
}
