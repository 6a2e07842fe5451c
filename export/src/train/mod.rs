//! Training a 3DFA policy with rectified flow (spec sections 4, 6, 7), on Burn's autodiff over the
//! chosen device.
//!
//! One step: B samples in the run's data order -> batch (runtime geometry, augmentation) ->
//! encoder -> loss at one logit-normal t per sample -> backward -> global-norm clip -> AdamW.
//! Every `validate_every` steps: validation loss and the fraction of positions within 1 cm
//! after sampling (the official checkpoint criterion); every `checkpoint_every` steps and at the
//! end: a checkpoint (weights with workspace bounds, optimiser moments, step, data order and
//! generator state) that [`train`] with `resume` continues from exactly.
//!
//! All randomness of a step comes from [`rng::Rng`] on the host (see there); this module must
//! never draw from the device's generator, or resume would stop being exact.

pub mod bench;
pub mod log;
pub mod loss;
pub mod optim;
pub mod rng;
pub mod trunk;

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use flowactor_runtime::config::ConfigError;
use flowactor_runtime::config::train::{TrainingSetup, resolve};
use flowactor_runtime::geometry::Workspace;
use serde::{Deserialize, Serialize};

use crate::data::{Batch, Batcher, DataError, Dataset};
use crate::language::InstructionBank;
use crate::model::layers::Dropout;
use crate::model::{FlowMatchActor, ModelError};
use log::{Log, Record};
use optim::AdamW;
use rng::Rng;

/// Validation samples at most (evenly spaced over the split): sampling runs K denoiser calls.
const MAX_VALIDATION_SAMPLES: usize = 256;
/// Seed of the validation noise, fixed so that validations of one run are comparable.
const VALIDATION_SEED: u64 = 0x00C0_FFEE;

/// Why training stopped with an error. Each variant names the file or the step.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TrainError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Data(#[from] DataError),
    #[error("model: {0}")]
    Model(#[from] ModelError),
    #[error("checkpoint {}: {reason}", .path.display())]
    Checkpoint { path: PathBuf, reason: String },
    #[error("{}: {source}", .path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("loss curve {}: {reason}", .path.display())]
    Plot { path: PathBuf, reason: String },
    #[error("training diverged at step {step}: {what}")]
    Diverged { step: usize, what: String },
    #[error("workspace bounds from the training set: {0}")]
    Workspace(String),
    #[error("internal: {0}")]
    Internal(String),
}

/// How to run (what the training file does not say).
#[derive(Debug, Clone)]
pub struct TrainOptions {
    /// Compute device (autodiff is enabled on it here).
    pub device: Device,
    /// Show the progress bar.
    pub progress: bool,
    /// Continue from the latest checkpoint in the output folder, if there is one.
    pub resume: bool,
    /// Stop (with a checkpoint) after this many steps in total, before `steps`; for tests and
    /// for splitting a run.
    pub stop_at: Option<usize>,
}

/// Validation numbers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Validation {
    pub loss: f32,
    /// Fraction of predicted positions (all T, both hands) within 1 cm of the target.
    pub pos_acc_1cm: f32,
    /// Mean distance between predicted and target positions (metres).
    pub mean_pos_error: f32,
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct TrainReport {
    /// Steps completed in total (resumed runs count the earlier ones).
    pub step: usize,
    /// Loss of every step this process ran.
    pub losses: Vec<f32>,
    /// (step, numbers) of every validation this process ran.
    pub validations: Vec<(usize, Validation)>,
    pub output_dir: PathBuf,
    /// Median training throughput of this process.
    pub samples_per_s: f64,
    /// The checkpoint written last.
    pub checkpoint: Option<PathBuf>,
}

/// Everything of a run besides weights and moments, saved in `state.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct RunState {
    step: usize,
    rng: Rng,
    /// The current epoch's order of training samples and the position in it.
    order: Vec<usize>,
    cursor: usize,
    workspace: ([f32; 3], [f32; 3]),
}

impl RunState {
    /// The next `b` training samples, reshuffling at the end of each epoch.
    fn next_batch(&mut self, train: &[usize], b: usize) -> Vec<usize> {
        (0..b)
            .map(|_| {
                if self.cursor >= self.order.len() {
                    self.order = self.rng.permutation(train.len()).into_iter().map(|i| train[i]).collect();
                    self.cursor = 0;
                }
                self.cursor += 1;
                self.order[self.cursor - 1]
            })
            .collect()
    }
}

/// The checkpoint folder names under `<output>/checkpoints/`.
fn checkpoint_dir(output: &Path, step: usize) -> PathBuf {
    output.join("checkpoints").join(format!("step-{step:07}"))
}

fn latest_checkpoint(output: &Path) -> Option<PathBuf> {
    let text = std::fs::read_to_string(output.join("checkpoints").join("latest")).ok()?;
    let dir = output.join("checkpoints").join(text.trim());
    dir.join("state.json").exists().then_some(dir)
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io { path: path.to_path_buf(), source }
}

/// Writes a checkpoint into a temporary folder and renames it into place, then points `latest`
/// at it: a crash mid-write leaves the previous checkpoint as the latest.
fn save_checkpoint(
    output: &Path,
    model: &FlowMatchActor,
    optim: &AdamW,
    state: &RunState,
) -> Result<PathBuf, TrainError> {
    let dir = checkpoint_dir(output, state.step);
    let tmp = dir.with_extension("tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    model.valid().save(tmp.join("model.bpk"))?;
    optim.save(&tmp.join("optimizer.safetensors"))?;
    let json = serde_json::to_vec(state).map_err(|e| TrainError::Internal(e.to_string()))?;
    std::fs::write(tmp.join("state.json"), json).map_err(io(&tmp))?;
    if dir.exists() {
        std::fs::remove_dir_all(&dir).map_err(io(&dir))?;
    }
    std::fs::rename(&tmp, &dir).map_err(io(&dir))?;
    let latest = output.join("checkpoints").join("latest");
    let latest_tmp = latest.with_extension("tmp");
    let name = dir.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    std::fs::write(&latest_tmp, name).map_err(io(&latest_tmp))?;
    std::fs::rename(&latest_tmp, &latest).map_err(io(&latest))?;
    Ok(dir)
}

/// Reads a scalar tensor.
fn scalar(t: Tensor<1>) -> Result<f32, TrainError> {
    t.into_data()
        .try_to_vec::<f32>()
        .map_err(|e| TrainError::Internal(format!("{e:?}")))?
        .first()
        .copied()
        .ok_or_else(|| TrainError::Internal("empty scalar".into()))
}

/// A checkpoint's `state.json`.
fn read_state(dir: &Path) -> Result<RunState, TrainError> {
    let text = std::fs::read(dir.join("state.json")).map_err(io(dir))?;
    serde_json::from_slice(&text)
        .map_err(|e| TrainError::Checkpoint { path: dir.to_path_buf(), reason: format!("state.json: {e}") })
}

/// Runs (or continues) the training run described by the training file at `config_path`.
pub fn train(config_path: &Path, opts: &TrainOptions) -> Result<TrainReport, TrainError> {
    let setup = TrainingSetup::load(config_path)?;
    let cfg = &setup.policy;
    let tc = &setup.train;
    let dataset = Dataset::open(&setup, config_path)?;
    let output = resolve(config_path, &tc.output_dir);
    std::fs::create_dir_all(output.join("checkpoints")).map_err(io(&output))?;
    let language = match &tc.dataset.instructions {
        Some(p) => Some(InstructionBank::load(resolve(config_path, p), cfg.text_dim).map_err(DataError::from)?),
        None => None,
    };
    let device = opts.device.clone();
    let train_device = device.clone().autodiff();

    let resume_from = if opts.resume { latest_checkpoint(&output) } else { None };
    let (model, mut optim, mut state) = match &resume_from {
        Some(dir) => {
            let model = FlowMatchActor::load(cfg, dir.join("model.bpk"), &device)?;
            let mut optim = AdamW::new(&tc.optimizer);
            optim.load(&dir.join("optimizer.safetensors"), &device)?;
            (model, optim, read_state(dir)?)
        }
        None => {
            device.seed(tc.seed);
            let (model, workspace) = match &tc.init {
                // The checkpoint's workspace, not this dataset's: the weights were learned in its
                // normalised coordinates.
                Some(init) => {
                    let dir = resolve(config_path, init);
                    let named = |e: &dyn std::fmt::Display| TrainError::Checkpoint {
                        path: dir.clone(),
                        reason: format!("the checkpoint or artifact `init` names: {e}"),
                    };
                    if dir.join(flowactor_runtime::artifact::MANIFEST).is_file() {
                        // A model artifact: its weights read back from the graphs, its workspace
                        // from the manifest.
                        let artifact = flowactor_runtime::artifact::Artifact::open(&dir).map_err(|e| named(&e))?;
                        let differ = crate::onnx::weights::policy_differences(&artifact.manifest.policy, cfg);
                        if !differ.is_empty() {
                            return Err(named(&format!(
                                "its policy differs from the training file's in {}",
                                differ.join(", ")
                            )));
                        }
                        let model = crate::onnx::weights::model_from_artifact(&artifact, cfg, &device)
                            .map_err(|e| named(&e))?;
                        let w = &artifact.manifest.workspace;
                        (model, (w.min, w.max))
                    } else {
                        let state = read_state(&dir).map_err(|e| named(&e))?;
                        let model = FlowMatchActor::load(cfg, dir.join("model.bpk"), &device).map_err(|e| named(&e))?;
                        (model, state.workspace)
                    }
                }
                None => {
                    let workspace = dataset.workspace(tc.workspace_buffer);
                    (FlowMatchActor::random(cfg, workspace, &device), workspace)
                }
            };
            let state = RunState { step: 0, rng: Rng::new(tc.seed), order: Vec::new(), cursor: 0, workspace };
            (model, AdamW::new(&tc.optimizer), state)
        }
    };
    let (wmin, wmax) = state.workspace;
    let workspace =
        Workspace::new(wmin, wmax).map_err(|e| TrainError::Workspace(format!("{wmin:?} .. {wmax:?}: {e}")))?;
    let batcher = Batcher::new(cfg, workspace, Some(tc.augmentation.clone()), language);
    let val_batcher = Batcher::new(cfg, workspace, None, None);
    let val_batcher = match &tc.dataset.instructions {
        Some(p) => Batcher::new(
            cfg,
            workspace,
            None,
            Some(InstructionBank::load(resolve(config_path, p), cfg.text_dim).map_err(DataError::from)?),
        ),
        None => val_batcher,
    };
    // The frozen CLIP trunk runs on the native plan (see `trunk`); built once, its weights never
    // change. None for the compact backbone.
    let [h, w] = cfg.image_size;
    let mut native_trunk = trunk::NativeTrunk::new(&model, h, w, bench::threads())?;
    let mut model = model.train();
    let mut log = Log::open(&output, state.step)?;
    let stop = opts.stop_at.unwrap_or(tc.steps).min(tc.steps);
    let bar =
        if opts.progress { indicatif::ProgressBar::new(tc.steps as u64) } else { indicatif::ProgressBar::hidden() };
    if let Ok(style) =
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} [{elapsed_precise} < {eta_precise}] {msg}")
    {
        bar.set_style(style);
    }
    bar.set_position(state.step as u64);

    let b = tc.batch_size;
    let mut report = TrainReport {
        step: state.step,
        losses: Vec::new(),
        validations: Vec::new(),
        output_dir: output.clone(),
        samples_per_s: 0.0,
        checkpoint: None,
    };
    let mut rates = Vec::new();
    while state.step < stop {
        let started = Instant::now();
        let indices = state.next_batch(&dataset.train, b);
        let samples = indices.iter().map(|&i| dataset.load(i)).collect::<Result<Vec<_>, _>>()?;
        let batch = batcher.make(&dataset, &samples, Some(&mut state.rng))?;
        let data_ms = started.elapsed().as_secs_f64() * 1e3;
        let mut obs = batch.observation(cfg, &train_device);
        if let Some(trunk) = native_trunk.as_mut() {
            obs.trunk = Some(trunk.features(&batch.rgb, &train_device)?);
        }
        let (x0, open) = batch.targets(cfg, &train_device);
        let (eps, t) = loss::draw_noise(&mut state.rng, x0.dims(), tc.logit_normal_std, &train_device);
        // One draw of the run's generator seeds this step's dropout masks.
        if cfg.dropout > 0.0 {
            obs.dropout = Some(std::sync::Arc::new(Dropout::new(cfg.dropout, state.rng.next_u64())));
        }
        let enc = model.encode(&obs)?;
        let l = loss::flow_loss(&model, &enc, x0, open, eps, t, &tc.loss);
        let grads = l.total.backward();
        let parts = Tensor::cat(vec![l.total.inner(), l.position.inner(), l.rotation.inner(), l.openness.inner()], 0);
        let parts = parts.into_data().try_to_vec::<f32>().map_err(|e| TrainError::Internal(format!("{e:?}")))?;
        if !parts[0].is_finite() {
            return Err(TrainError::Diverged { step: state.step, what: format!("loss {}", parts[0]) });
        }
        let lr = optim.lr_at(state.step, tc.steps);
        let (next, info) = optim.step(model, &grads, lr)?;
        model = next;
        state.step += 1;
        let rate = b as f64 / started.elapsed().as_secs_f64();
        rates.push(rate);
        report.losses.push(parts[0]);
        let mut record = Record {
            step: state.step,
            loss: parts[0],
            loss_pos: parts[1],
            loss_rot: parts[2],
            loss_open: parts[3],
            lr,
            grad_norm: info.grad_norm,
            samples_per_s: rate,
            data_ms,
            ..Default::default()
        };
        let last = state.step == stop;
        if !dataset.val.is_empty() && (state.step.is_multiple_of(tc.validate_every) || state.step == tc.steps) {
            let v =
                validate(&model.valid(), &dataset, &val_batcher, &setup, &dataset.val, &device, native_trunk.as_mut())?;
            record.val_loss = Some(v.loss);
            record.val_pos_acc_1cm = Some(v.pos_acc_1cm);
            report.validations.push((state.step, v));
            bar.println(format!(
                "step {}: validation loss {:.4}, positions within 1 cm {:.1}%, mean error {:.1} mm",
                state.step,
                v.loss,
                100.0 * v.pos_acc_1cm,
                1000.0 * v.mean_pos_error
            ));
        }
        log.push(record)?;
        bar.set_position(state.step as u64);
        bar.set_message(format!("loss {:.4} | {rate:.1} samples/s | data {data_ms:.0} ms/step", parts[0]));
        if state.step.is_multiple_of(tc.checkpoint_every) || last {
            report.checkpoint = Some(save_checkpoint(&output, &model, &optim, &state)?);
            log.plot(&output.join("loss.png"))?;
        }
    }
    bar.finish_and_clear();
    report.step = state.step;
    rates.sort_by(f64::total_cmp);
    report.samples_per_s = rates.get(rates.len() / 2).copied().unwrap_or(0.0);
    Ok(report)
}

/// Validation loss and accuracy of `model` (no autodiff) on `indices`, with fixed noise.
pub fn validate(
    model: &FlowMatchActor,
    dataset: &Dataset,
    batcher: &Batcher,
    setup: &TrainingSetup,
    indices: &[usize],
    device: &Device,
    mut native_trunk: Option<&mut trunk::NativeTrunk>,
) -> Result<Validation, TrainError> {
    let cfg = &setup.policy;
    let tc = &setup.train;
    let stride = indices.len().div_ceil(MAX_VALIDATION_SAMPLES).max(1);
    let chosen: Vec<usize> = indices.iter().step_by(stride).copied().collect();
    let mut rng = Rng::new(VALIDATION_SEED);
    let (mut loss_sum, mut within, mut dist_sum, mut positions, mut batches) = (0f64, 0usize, 0f64, 0usize, 0usize);
    for chunk in chosen.chunks(tc.batch_size) {
        let samples = chunk.iter().map(|&i| dataset.load(i)).collect::<Result<Vec<_>, _>>()?;
        let batch: Batch = batcher.make(dataset, &samples, None)?;
        let mut obs = batch.observation(cfg, device);
        if let Some(trunk) = native_trunk.as_mut() {
            obs.trunk = Some(trunk.features(&batch.rgb, device)?);
        }
        let (x0, open) = batch.targets(cfg, device);
        let dims = x0.dims();
        let (eps, t) = loss::draw_noise(&mut rng, dims, tc.logit_normal_std, device);
        let enc = model.encode(&obs)?;
        loss_sum += f64::from(scalar(loss::flow_loss(model, &enc, x0, open, eps, t, &tc.loss).total)?);
        batches += 1;
        let n: usize = dims.iter().product();
        let noise: Vec<f32> = (0..n).map(|_| rng.normal() as f32).collect();
        let traj = model.sample(&obs, Tensor::from_data(TensorData::new(noise, dims), device))?;
        for (k, target) in batch.target_xyz.chunks_exact(3).enumerate() {
            let p = &traj.values[k * 8..k * 8 + 3];
            let d = ((p[0] - target[0]).powi(2) + (p[1] - target[1]).powi(2) + (p[2] - target[2]).powi(2)).sqrt();
            within += usize::from(d < 0.01);
            dist_sum += f64::from(d);
            positions += 1;
        }
    }
    let positions = positions.max(1) as f64;
    Ok(Validation {
        loss: (loss_sum / batches.max(1) as f64) as f32,
        pos_acc_1cm: (within as f64 / positions) as f32,
        mean_pos_error: (dist_sum / positions) as f32,
    })
}
