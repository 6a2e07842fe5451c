//! Exact resume: N steps straight give the same weights, optimiser moments and run state as
//! N/2 steps, a stop, and N/2 more from the checkpoint (bit for bit: every random number of a
//! step comes from the checkpointed host generator, and CPU kernels are deterministic). And
//! fine-tuning: a run whose `init` names a checkpoint starts from its weights and workspace.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

mod train_support;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor};
use flowactor_export::model::FlowMatchActor;
use flowactor_export::train::{TrainOptions, train};
use flowactor_runtime::config::train::TrainingSetup;
use train_support::*;

const N: usize = 6;

/// Burn's one random stream per process: runs that seed it take turns.
static BURN_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

struct Values(Vec<(usize, Vec<f32>)>);

impl ModuleVisitor for Values {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push((D, param.val().into_data().try_to_vec::<f32>().unwrap()));
    }
}

fn weights(model: &FlowMatchActor) -> Vec<(usize, Vec<f32>)> {
    let mut v = Values(Vec::new());
    model.visit(&mut v);
    v.0
}

/// Weights (rank, values), optimiser file, state file, logged losses.
type Outcome = (Vec<(usize, Vec<f32>)>, Vec<u8>, Vec<u8>, Vec<f32>);

fn run(name: &str, split: bool, dropout: &str) -> Outcome {
    let config = tiny_setup(name, 3, &tiny_train_file(N, N / 2, N, 1e-3));
    let policy = config.parent().unwrap().join("tiny-policy.toml");
    let text = std::fs::read_to_string(&policy).unwrap();
    assert!(text.contains("dropout = 0.0"));
    std::fs::write(&policy, text.replace("dropout = 0.0", &format!("dropout = {dropout}"))).unwrap();
    let opts = |stop_at, resume| TrainOptions { device: Device::flex(), progress: false, resume, stop_at };
    let _turn = BURN_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let report = if split {
        let first = train(&config, &opts(Some(N / 2), false)).unwrap();
        assert_eq!(first.step, N / 2);
        let second = train(&config, &opts(None, true)).unwrap();
        assert_eq!(second.losses.len(), N / 2, "the resumed run starts at step N/2");
        second
    } else {
        train(&config, &opts(None, false)).unwrap()
    };
    let ckpt = report.checkpoint.unwrap();
    let setup = TrainingSetup::load(&config).unwrap();
    let model = FlowMatchActor::load(&setup.policy, ckpt.join("model.bpk"), &Device::flex()).unwrap();
    let csv = std::fs::read_to_string(config.parent().unwrap().join("run/log.csv")).unwrap();
    let losses: Vec<f32> = csv.lines().skip(1).map(|l| l.split(',').nth(1).unwrap().parse().unwrap()).collect();
    (
        weights(&model),
        std::fs::read(ckpt.join("optimizer.safetensors")).unwrap(),
        std::fs::read(ckpt.join("state.json")).unwrap(),
        losses,
    )
}

#[test]
fn resumed_run_is_bit_identical_to_a_straight_run() {
    // With dropout on: its masks must come back the same after a resume too.
    let (w_straight, opt_straight, state_straight, loss_straight) = run("train_resume_straight", false, "0.1");
    let (w_split, opt_split, state_split, loss_split) = run("train_resume_split", true, "0.1");
    let (_, _, _, loss_no_dropout) = run("train_resume_no_dropout", false, "0.0");
    assert_ne!(loss_straight, loss_no_dropout, "dropout changed nothing: it is not applied");
    assert_eq!(loss_straight.len(), N);
    assert_eq!(loss_straight, loss_split, "per-step losses (log.csv) differ");
    assert_eq!(w_straight.len(), w_split.len());
    for (i, (a, b)) in w_straight.iter().zip(&w_split).enumerate() {
        assert_eq!(a.0, b.0);
        let same = a.1.iter().zip(&b.1).all(|(x, y)| x.to_bits() == y.to_bits());
        assert!(same, "parameter {i} (rank {}) differs", a.0);
    }
    assert!(opt_straight == opt_split, "optimiser moments differ");
    assert_eq!(String::from_utf8(state_straight).unwrap(), String::from_utf8(state_split).unwrap());
}

/// The workspace bounds a checkpoint's state.json holds.
fn workspace(ckpt: &std::path::Path) -> serde_json::Value {
    let state: serde_json::Value = serde_json::from_slice(&std::fs::read(ckpt.join("state.json")).unwrap()).unwrap();
    state["workspace"].clone()
}

fn max_difference(a: &[(usize, Vec<f32>)], b: &[(usize, Vec<f32>)]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).flat_map(|(x, y)| x.1.iter().zip(&y.1).map(|(p, q)| (p - q).abs())).fold(0.0, f32::max)
}

#[test]
fn a_run_initialised_from_a_checkpoint_starts_from_its_weights_and_workspace() {
    let opts = TrainOptions { device: Device::flex(), progress: false, resume: false, stop_at: None };
    let _turn = BURN_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let source = tiny_setup("train_init_source", 3, &tiny_train_file(N, N, N, 1e-3));
    let source_ckpt = train(&source, &opts).unwrap().checkpoint.unwrap();
    // Another dataset (4 episodes, other bounds) and a learning rate too small to move a weight.
    let tiny_lr = tiny_train_file(2, 2, 2, 1e-12);
    let fresh = tiny_setup("train_init_fresh", 4, &tiny_lr);
    let tuned =
        tiny_setup("train_init_tuned", 4, &format!("init = {:?}\n{tiny_lr}", source_ckpt.display().to_string()));
    let fresh_ckpt = train(&fresh, &opts).unwrap().checkpoint.unwrap();
    let tuned_report = train(&tuned, &opts).unwrap();
    assert_eq!(tuned_report.step, 2, "a fine-tuning run counts its own steps from 0");
    let tuned_ckpt = tuned_report.checkpoint.unwrap();

    let policy = TrainingSetup::load(&tuned).unwrap().policy;
    let load =
        |c: &std::path::Path| weights(&FlowMatchActor::load(&policy, c.join("model.bpk"), &Device::flex()).unwrap());
    let (w_source, w_fresh, w_tuned) = (load(&source_ckpt), load(&fresh_ckpt), load(&tuned_ckpt));
    let from_source = max_difference(&w_tuned, &w_source);
    let fresh_from_source = max_difference(&w_fresh, &w_source);
    assert!(from_source < 1e-6, "the fine-tuned weights moved {from_source} from the checkpoint's");
    assert!(
        fresh_from_source > 1e-3,
        "a fresh run lands on the checkpoint's weights ({fresh_from_source}): init is not what differs"
    );
    assert_eq!(workspace(&tuned_ckpt), workspace(&source_ckpt), "the checkpoint's workspace is kept");
    assert_ne!(
        workspace(&fresh_ckpt),
        workspace(&source_ckpt),
        "the datasets' bounds do not differ: the test shows nothing"
    );
}

#[test]
fn an_init_checkpoint_that_is_missing_is_named() {
    let missing = std::env::temp_dir().join("flowactor-no-such-checkpoint");
    let config = tiny_setup(
        "train_init_missing",
        3,
        &format!("init = {:?}\n{}", missing.display().to_string(), tiny_train_file(2, 2, 2, 1e-3)),
    );
    let opts = TrainOptions { device: Device::flex(), progress: false, resume: false, stop_at: None };
    let _turn = BURN_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let e = train(&config, &opts).unwrap_err().to_string();
    assert!(e.contains("flowactor-no-such-checkpoint"), "{e}");
}
