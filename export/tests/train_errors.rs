//! Training refuses unusable datasets with errors that name the path or the field: a missing
//! store, a camera set that does not match the policy, an empty split. A store recorded at
//! another resolution is not refused: it is resampled as the runtime resamples camera frames.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

mod train_support;

use burn::tensor::Device;
use flowactor_export::data::DataError;
use flowactor_export::train::{TrainError, TrainOptions, train};
use train_support::*;

fn opts() -> TrainOptions {
    TrainOptions { device: Device::flex(), progress: false, resume: false, stop_at: None }
}

#[test]
fn a_missing_dataset_names_its_path() {
    let dir = scratch("train_errors_missing");
    std::fs::write(dir.join("tiny-policy.toml"), TINY_POLICY).unwrap();
    std::fs::write(dir.join("train.toml"), tiny_train_file(2, 1, 1, 1e-3)).unwrap();
    let e = train(&dir.join("train.toml"), &opts()).unwrap_err();
    assert!(matches!(e, TrainError::Data(DataError::Missing { .. })), "{e}");
    assert!(e.to_string().contains("episodes.zarr") && e.to_string().contains("not found"), "{e}");
}

#[test]
fn a_policy_camera_missing_from_the_store_is_named() {
    let config = tiny_setup("train_errors_cameras", 2, &tiny_train_file(2, 1, 1, 1e-3));
    let policy = TINY_POLICY.replace(r#"cameras = ["top"]"#, r#"cameras = ["front"]"#);
    std::fs::write(config.parent().unwrap().join("tiny-policy.toml"), policy).unwrap();
    let e = train(&config, &opts()).unwrap_err();
    assert!(matches!(e, TrainError::Data(DataError::Mismatch { field: "cameras", .. })), "{e}");
    assert!(e.to_string().contains("`front`") && e.to_string().contains("top"), "{e}");
}

#[test]
fn an_empty_validation_split_is_refused() {
    // One episode cannot be split: the validation share rounds to none.
    let config = tiny_setup("train_errors_split", 1, &tiny_train_file(2, 1, 1, 1e-3));
    let e = train(&config, &opts()).unwrap_err();
    assert!(matches!(e, TrainError::Data(DataError::EmptySplit { split: "validation", .. })), "{e}");
    assert!(e.to_string().contains("validation_fraction"), "{e}");
}

#[test]
fn targets_take_the_commanded_openness_and_proprioception_the_measured_one() {
    let config = tiny_setup("train_targets_command", 2, &tiny_train_file(2, 1, 1, 1e-3));
    let setup = flowactor_runtime::config::train::TrainingSetup::load(&config).unwrap();
    let data = flowactor_export::data::Dataset::open(&setup, &config).unwrap();
    let (mut held_targets, mut held_proprio) = (0, 0);
    for i in data.train.iter().chain(&data.val).copied() {
        // Openness is the 8th value of every (hand, pose) row.
        let targets = data.targets(i);
        assert!(targets.chunks_exact(8).all(|p| p[7] == 0.0 || p[7] == 1.0), "target openness {targets:?}");
        held_targets += targets.chunks_exact(8).filter(|p| p[7] == 0.0).count();
        let sample = data.load(i).unwrap();
        held_proprio += sample.proprio.chunks_exact(8).filter(|p| p[7] == HELD_OPENNESS).count();
    }
    assert!(
        held_targets > 0 && held_proprio > 0,
        "{held_targets} held targets, {held_proprio} held proprioception rows"
    );
}

#[test]
fn a_store_recorded_at_another_resolution_trains_on_the_same_pixels_and_rays() {
    let config = tiny_setup("train_resample_native", 2, &tiny_train_file(2, 1, 1, 1e-3));
    let setup = flowactor_runtime::config::train::TrainingSetup::load(&config).unwrap();
    let native = flowactor_export::data::Dataset::open(&setup, &config).unwrap();
    let samples: Vec<_> = native.train.iter().take(3).map(|&i| (i, native.load(i).unwrap())).collect();
    // The same episodes at twice the size, in place of the first store.
    let big = config.parent().unwrap().join("episodes.zarr");
    std::fs::remove_dir_all(&big).unwrap();
    train_support::write_episodes_with(&big, 2, 2, None);
    let scaled = flowactor_export::data::Dataset::open(&setup, &config).unwrap();
    assert_eq!(native.train, scaled.train);
    for (i, a) in samples {
        let b = scaled.load(i).unwrap();
        assert_eq!(a.rgb, b.rgb, "sample {i}: rgb");
        assert_eq!(a.depth, b.depth, "sample {i}: depth");
        assert_eq!(a.intrinsics, b.intrinsics, "sample {i}: intrinsics");
    }
}

#[test]
fn targets_take_the_commanded_tool_pose_where_the_store_knows_it() {
    let config = tiny_setup("train_targets_pose_command", 2, &tiny_train_file(2, 1, 1, 1e-3));
    let store = config.parent().unwrap().join("episodes.zarr");
    std::fs::remove_dir_all(&store).unwrap();
    // Commands 1 m above the measured poses: no measured z comes near.
    write_episodes_with(&store, 2, 1, Some([0.0, 0.0, 1.0]));
    let setup = flowactor_runtime::config::train::TrainingSetup::load(&config).unwrap();
    let data = flowactor_export::data::Dataset::open(&setup, &config).unwrap();
    for i in data.train.iter().chain(&data.val).copied() {
        let targets = data.targets(i);
        assert!(targets.chunks_exact(8).all(|p| p[2] > 0.9), "sample {i}: target z {targets:?}");
        let proprio = data.load(i).unwrap().proprio;
        assert!(proprio.chunks_exact(8).all(|p| p[2] < 0.5), "sample {i}: proprioception is measured: {proprio:?}");
    }
}
