//! A model trained by `train` exports and round-trips like an imported one: the traced artifact
//! on tract matches the trained Burn model stage by stage.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

mod train_support;

use burn::tensor::Device;
use flowactor_export::language::FALLBACK_TOKENS;
use flowactor_export::model::FlowMatchActor;
use flowactor_export::onnx::check::check;
use flowactor_export::onnx::export;
use flowactor_export::train::{TrainOptions, train};
use flowactor_runtime::config::train::TrainingSetup;
use train_support::*;

#[test]
fn trained_model_exports_and_matches_on_tract() {
    let config = tiny_setup("train_export", 2, &tiny_train_file(30, 30, 30, 2e-3));
    let opts = TrainOptions { device: Device::flex(), progress: false, resume: false, stop_at: None };
    let report = train(&config, &opts).unwrap();
    let setup = TrainingSetup::load(&config).unwrap();
    let device = Device::flex();
    let record = report.checkpoint.unwrap().join("model.bpk");
    let model = FlowMatchActor::load(&setup.policy, &record, &device).unwrap();
    let dir = scratch("train_export_artifact");
    let manifest = export(&model, &setup.policy, FALLBACK_TOKENS, &dir).unwrap();
    assert_eq!((manifest.workspace.min, manifest.workspace.max), model.workspace().unwrap());
    let c = check(&dir, None, Some(&model)).unwrap().comparison.unwrap();
    std::fs::remove_dir_all(&dir).ok();
    for (what, err) in &c.errors {
        println!("{what:<30} {err:.2e}");
    }
    println!("sample vs Burn: {}", c.sample);
    assert!(c.sample.only_near_ties(c.samples / 10), "sample vs Burn: {}", c.sample);
    for (what, err) in &c.errors {
        assert!(*err < 1e-4, "{what}: {err:.3e}");
    }
}
