//! Exact resume: N steps straight give the same weights, optimiser moments and run state as
//! N/2 steps, a stop, and N/2 more from the checkpoint (bit for bit: every random number of a
//! step comes from the checkpointed host generator, and CPU kernels are deterministic).

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

mod train_support;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor};
use flowactor_export::model::FlowMatchActor;
use flowactor_export::train::{TrainOptions, train};
use flowactor_runtime::config::train::TrainingSetup;
use train_support::*;

const N: usize = 6;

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
