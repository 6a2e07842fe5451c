//! Training throughput: full steps (encoder, loss, backward, global clip, AdamW) of a policy on
//! random inputs, timed per phase. It reads no dataset, so it measures the model and the
//! optimiser, not the loader. It must never be used to judge accuracy.

use std::time::Instant;

use burn::module::Module;
use burn::tensor::{Device, Distribution, Tensor};
use flowactor_runtime::config::PolicyConfig;
use flowactor_runtime::config::train::{LossConfig, OptimizerConfig, Schedule};

use super::TrainError;
use super::loss::{draw_noise, flow_loss};
use super::optim::AdamW;
use super::rng::Rng;
use crate::language::FALLBACK_TOKENS;
use crate::model::layers::Dropout;
use crate::model::{ACTION_DIM, FlowMatchActor, ObservationBatch};

/// Step times of one benchmark, seconds.
#[derive(Debug, Clone)]
pub struct BenchResult {
    pub batch: usize,
    pub steps: Vec<f64>,
    pub forward: Vec<f64>,
    pub backward: Vec<f64>,
    pub optimizer: Vec<f64>,
}

pub use flowactor_runtime::stats::quantile;

impl BenchResult {
    /// Samples per second at the median step.
    pub fn samples_per_s(&self) -> f64 {
        self.batch as f64 / quantile(&self.steps, 0.5)
    }

    pub fn summary(&self, name: &str) -> String {
        let ms = |v: &[f64], q| 1000.0 * quantile(v, q);
        format!(
            "{name}: batch {}, {} steps: step median {:.1} ms, p99 {:.1} ms ({:.2} samples/s); forward {:.1} ms, backward {:.1} ms, optimizer {:.1} ms (medians)",
            self.batch,
            self.steps.len(),
            ms(&self.steps, 0.5),
            ms(&self.steps, 0.99),
            self.batch as f64 / quantile(&self.steps, 0.5),
            ms(&self.forward, 0.5),
            ms(&self.backward, 0.5),
            ms(&self.optimizer, 0.5),
        )
    }
}

/// Threads for the native trunk: every core (Burn's backend is idle while it runs).
pub(crate) fn threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Times `steps` training steps (after `warmup` untimed ones) of `cfg` at batch `batch`.
pub fn bench(
    cfg: &PolicyConfig,
    batch: usize,
    warmup: usize,
    steps: usize,
    device: &Device,
    native_trunk: bool,
) -> Result<BenchResult, TrainError> {
    device.seed(0);
    let mut model = FlowMatchActor::random(cfg, ([-1.0; 3], [1.0; 3]), device).train();
    let ad = device.clone().autodiff();
    let [h, w] = cfg.image_size;
    let obs = ObservationBatch {
        rgb: Tensor::random([batch, cfg.cameras.len(), 3, h, w], Distribution::Uniform(0.0, 1.0), &ad),
        scene_xyz: Tensor::random([batch, cfg.scene_tokens(), 3], Distribution::Uniform(-1.0, 1.0), &ad),
        text: Tensor::random([batch, FALLBACK_TOKENS, cfg.text_dim], Distribution::Normal(0.0, 1.0), &ad),
        proprio: Tensor::random([batch, cfg.nhist, cfg.nhand, 8], Distribution::Uniform(-1.0, 1.0), &ad),
        trunk: None,
        dropout: None,
    };
    let dims = [batch, cfg.horizon, cfg.nhand, ACTION_DIM];
    let x0 = Tensor::random(dims, Distribution::Uniform(-1.0, 1.0), &ad);
    let open = Tensor::random([batch, cfg.horizon, cfg.nhand, 1], Distribution::Uniform(0.0, 1.0), &ad).round();
    let optim_cfg = OptimizerConfig {
        learning_rate: 1e-4,
        betas: [0.9, 0.95],
        weight_decay: 1e-10,
        schedule: Schedule::Constant,
        warmup_steps: 0,
        grad_clip_norm: 10.0,
    };
    let weights = LossConfig { position: 30.0, rotation: 10.0, openness: 1.0 };
    let mut optim = AdamW::new(&optim_cfg);
    let mut rng = Rng::new(0);
    let mut r = BenchResult { batch, steps: vec![], forward: vec![], backward: vec![], optimizer: vec![] };
    // What training does (`super::trunk`), or Burn's own trunk inside the forward pass.
    let mut trunk = if native_trunk { super::trunk::NativeTrunk::new(&model, h, w, threads())? } else { None };
    let rgb = obs.rgb.clone().into_data().try_to_vec::<f32>().map_err(|e| TrainError::Internal(format!("{e:?}")))?;
    let mut obs = obs;
    for i in 0..warmup + steps {
        let t0 = Instant::now();
        let (eps, t) = draw_noise(&mut rng, dims, 1.5, &ad);
        if let Some(trunk) = trunk.as_mut() {
            obs.trunk = Some(trunk.features(&rgb, &ad)?);
        }
        // Dropout as training applies it (masks drawn on the host).
        if cfg.dropout > 0.0 {
            obs.dropout = Some(std::sync::Arc::new(Dropout::new(cfg.dropout, rng.next_u64())));
        }
        let enc = model.encode(&obs)?;
        let l = flow_loss(&model, &enc, x0.clone(), open.clone(), eps, t, &weights);
        // Reading the loss forces the forward pass to finish (the device may be asynchronous).
        let _ = super::scalar(l.total.clone().inner())?;
        let t1 = Instant::now();
        let grads = l.total.backward();
        let t2 = Instant::now();
        let (next, _) = optim.step(model, &grads, 1e-4)?;
        model = next;
        device.sync().map_err(|e| TrainError::Internal(format!("{e:?}")))?;
        let t3 = Instant::now();
        if i >= warmup {
            r.forward.push((t1 - t0).as_secs_f64());
            r.backward.push((t2 - t1).as_secs_f64());
            r.optimizer.push((t3 - t2).as_secs_f64());
            r.steps.push((t3 - t0).as_secs_f64());
        }
    }
    // Keep the model alive to the end so no phase is optimised away.
    let _ = model.num_params();
    Ok(r)
}
