//! Trains the tiny policy on a small generated episode store (written with the bridge's episode
//! writer) and checks that it learns: the loss falls by a stated factor and trajectories
//! sampled for training observations land near their targets. Runs in well under a minute on
//! two cores in the dev profile.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

mod train_support;

use burn::tensor::Device;
use flowactor_export::data::{Batcher, Dataset};
use flowactor_export::model::FlowMatchActor;
use flowactor_export::train::{TrainOptions, train, validate};
use flowactor_runtime::config::train::TrainingSetup;
use flowactor_runtime::geometry::Workspace;
use train_support::*;

const STEPS: usize = 500;
/// Mean loss of the last 20 steps against the first 20.
const LOSS_DROP: f32 = 1.5;
/// Mean distance of sampled positions to the targets on training observations (metres), and
/// the largest fraction of the untrained model's error it may keep. (The workspace is about
/// 0.6 x 0.4 x 0.3 m; 500 steps of a 30k-parameter policy fit the coarse motion, not to 1 cm.)
const MAX_MEAN_ERROR: f32 = 0.2;
const MAX_ERROR_RATIO: f32 = 0.5;

#[test]
fn tiny_policy_learns_the_generated_episodes() {
    let started = std::time::Instant::now();
    let config = tiny_setup("train_tiny", 4, &tiny_train_file(STEPS, STEPS, STEPS, 2e-3));
    let opts = TrainOptions { device: Device::flex(), progress: false, resume: false, stop_at: None };
    let report = train(&config, &opts).unwrap();
    assert_eq!(report.step, STEPS);
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
    let first = mean(&report.losses[..20]);
    let last = mean(&report.losses[STEPS - 20..]);
    println!("loss {first:.3} -> {last:.3} ({:.1}x), {:.1} samples/s", first / last, report.samples_per_s);
    assert!(first / last > LOSS_DROP, "loss fell only from {first} to {last}");

    // The saved model, as a user would load it, on the training observations.
    let setup = TrainingSetup::load(&config).unwrap();
    let device = Device::flex();
    let model = FlowMatchActor::load(&setup.policy, report.checkpoint.unwrap().join("model.bpk"), &device).unwrap();
    let ds = Dataset::open(&setup, &config).unwrap();
    let (min, max) = model.workspace().unwrap();
    assert_eq!((min, max), ds.workspace(setup.train.workspace_buffer), "workspace bounds travel with the model");
    let batcher = Batcher::new(&setup.policy, Workspace::new(min, max).unwrap(), None, None);
    let v = validate(&model, &ds, &batcher, &setup, &ds.train, &device, None).unwrap();
    println!(
        "training observations: mean position error {:.1} mm, {:.0}% within 1 cm; took {:?}",
        1000.0 * v.mean_pos_error,
        100.0 * v.pos_acc_1cm,
        started.elapsed()
    );
    device.seed(11);
    let untrained = FlowMatchActor::random(&setup.policy, (min, max), &device);
    let before = validate(&untrained, &ds, &batcher, &setup, &ds.train, &device, None).unwrap();
    println!("untrained: mean position error {:.1} mm", 1000.0 * before.mean_pos_error);
    assert!(
        v.mean_pos_error < MAX_ERROR_RATIO * before.mean_pos_error,
        "training did not bring samples closer: {} m vs {} m untrained",
        v.mean_pos_error,
        before.mean_pos_error
    );
    assert!(
        v.mean_pos_error < MAX_MEAN_ERROR,
        "sampled positions are {} m from the targets on average",
        v.mean_pos_error
    );
    // The run left its log and curve next to the checkpoints.
    let out = config.parent().unwrap().join("run");
    let csv = std::fs::read_to_string(out.join("log.csv")).unwrap();
    assert_eq!(csv.lines().count(), STEPS + 1);
    assert!(std::fs::metadata(out.join("loss.png")).unwrap().len() > 1000);
}
