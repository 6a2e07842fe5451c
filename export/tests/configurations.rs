//! The same official weights in other configurations (three cameras, trajectory mode), a
//! one-hand model, the compact backbone, and saving and loading a record: shapes and finiteness.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::path::PathBuf;

use burn::tensor::{Device, Distribution, Tensor};
use flowactor_export::import::Checkpoint;
use flowactor_export::model::{FlowMatchActor, ObservationBatch, flops};
use flowactor_runtime::config::{PolicyConfig, load};

/// Burn's random stream is one per process, and every test here draws from it (weights, inputs):
/// run concurrently, their draws interleave, and a test that seeds the stream twice to compare two
/// runs (`saved_record_loads_to_the_same_outputs`) gets different numbers each time. One at a time.
static RANDOM_STREAM: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    RANDOM_STREAM.lock().unwrap_or_else(|e| e.into_inner())
}

fn config(name: &str) -> PolicyConfig {
    load(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(format!("../configs/policy/{name}.toml"))).unwrap()
}

fn checkpoint() -> Checkpoint {
    let cases = flowactor_runtime::reference_cases::dir_of_crate(env!("CARGO_MANIFEST_DIR"));
    Checkpoint::from_pth(cases.join("cam1-keypose/checkpoint.pth")).unwrap()
}

/// A random observation for `cfg`, scene positions inside a 1 m box.
fn observation(cfg: &PolicyConfig, device: &Device) -> ObservationBatch {
    let [h, w] = cfg.image_size;
    let ncam = cfg.cameras.len();
    ObservationBatch {
        rgb: Tensor::random([1, ncam, 3, h, w], Distribution::Uniform(0.0, 1.0), device),
        scene_xyz: Tensor::random([1, cfg.scene_tokens(), 3], Distribution::Uniform(-0.5, 0.5), device),
        text: Tensor::random([1, 7, cfg.text_dim], Distribution::Normal(0.0, 1.0), device),
        proprio: Tensor::random([1, cfg.nhist, cfg.nhand, 8], Distribution::Uniform(-0.3, 0.3), device),
        trunk: None,
        dropout: None,
    }
}

fn run(model: &FlowMatchActor, cfg: &PolicyConfig, device: &Device) -> Vec<f32> {
    let obs = observation(cfg, device);
    let enc = model.encode(&obs).unwrap();
    assert_eq!(enc.scene_feats.dims(), [1, cfg.scene_tokens(), cfg.embedding_dim]);
    assert_eq!(enc.sampled_feats.dims(), [1, cfg.sampled_tokens(), cfg.embedding_dim]);
    assert_eq!(enc.proprio_feats.dims(), [1, cfg.nhist * cfg.nhand, cfg.embedding_dim]);
    let noise = Tensor::random([1, cfg.horizon, cfg.nhand, 9], Distribution::Normal(0.0, 1.0), device);
    let traj = model.sample(&obs, noise).unwrap();
    assert_eq!(traj.shape, [1, cfg.horizon, cfg.nhand, 8]);
    assert_eq!(traj.first_step.dims(), [1, cfg.horizon, cfg.nhand, 10]);
    assert!(traj.values.iter().all(|v| v.is_finite()), "non-finite output");
    for pose in traj.values.chunks(8) {
        let norm: f32 = pose[3..7].iter().map(|q| q * q).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-4, "quaternion norm {norm}");
        assert!((0.0..=1.0).contains(&pose[7]), "openness {}", pose[7]);
    }
    traj.values
}

#[test]
fn official_weights_run_with_three_cameras_and_a_trajectory_horizon() {
    flowactor_runtime::needs_reference_cases!();
    let _one = one_at_a_time();
    let device = Device::flex();
    let mut cfg = config("peract2");
    assert_eq!(cfg.cameras.len(), 3);
    cfg.horizon = 4;
    let model = FlowMatchActor::from_checkpoint(&cfg, checkpoint(), &device).unwrap();
    run(&model, &cfg, &device);
}

#[test]
fn one_hand_configuration_builds_and_runs() {
    flowactor_runtime::needs_reference_cases!();
    let _one = one_at_a_time();
    let device = Device::flex();
    let mut cfg = config("peract2");
    cfg.nhand = 1;
    cfg.cameras = vec!["front".into()];
    let model = FlowMatchActor::random(&cfg, ([-0.5; 3], [0.5; 3]), &device);
    run(&model, &cfg, &device);
    // The two-hand checkpoint does not fit a one-hand model; the error names the key.
    let err = FlowMatchActor::from_checkpoint(&cfg, checkpoint(), &device).unwrap_err().to_string();
    assert!(err.contains("encoder.curr_gripper_embed.weight") && err.contains("[3, 120]"), "{err}");
}

#[test]
fn compact_configuration_runs_and_its_size_is_documented() {
    let _one = one_at_a_time();
    let device = Device::flex();
    let cfg = config("compact");
    let model = FlowMatchActor::random(&cfg, ([-0.5; 3], [0.5; 3]), &device);
    run(&model, &cfg, &device);
    // docs/MODEL.md quotes these.
    assert_eq!(model.trainable_parameters(), 608_670);
    let f = flops::estimate(&cfg, 8);
    assert!((f.backbone / 1e9 - 0.324).abs() < 0.001, "compact backbone {} GFLOP", f.backbone / 1e9);
}

#[test]
fn flop_count_of_the_one_camera_peract2_model_matches_the_reference_figure() {
    let _one = one_at_a_time();
    // The official model's 1-camera step is quoted at 19.4 GFLOP (profiled in PyTorch).
    let mut cfg = config("peract2");
    cfg.cameras = vec!["front".into()];
    let total = flops::estimate(&cfg, 12).per_observation(cfg.denoising_steps) / 1e9;
    assert!((total - 19.4).abs() < 0.5, "{total} GFLOP");
}

#[test]
fn saved_record_loads_to_the_same_outputs() {
    let _one = one_at_a_time();
    let device = Device::flex();
    let cfg = config("compact");
    device.seed(7);
    let model = FlowMatchActor::random(&cfg, ([-0.4, 0.0, 0.0], [0.4, 1.0, 0.5]), &device);
    let path = std::env::temp_dir().join(format!("flowactor-record-{}.bpk", std::process::id()));
    model.save(&path).unwrap();
    let loaded = FlowMatchActor::load(&cfg, &path, &device).unwrap();
    std::fs::remove_file(&path).ok();
    assert_eq!(loaded.workspace().unwrap(), model.workspace().unwrap());
    device.seed(11);
    let a = run(&model, &cfg, &device);
    device.seed(11);
    let b = run(&loaded, &cfg, &device);
    assert_eq!(a, b, "a reloaded record must give bit-identical outputs");
}
