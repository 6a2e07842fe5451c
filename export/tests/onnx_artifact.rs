//! The traced model artifact: tract runs it and matches the Burn model, the official reference
//! case survives import -> export -> tract, and `check` rejects broken artifacts by name.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

mod onnx_support;

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::tensor::Device;
use flowactor_export::model::FlowMatchActor;
use flowactor_export::onnx::check::{check, rel_l2};
use flowactor_export::onnx::export;
use flowactor_runtime::config::PolicyConfig;
use onnx_support::{ReferenceCase, config, seeded_model};

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("flowactor-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    d
}

fn compact_artifact(dir: &Path) -> (FlowMatchActor, PolicyConfig) {
    let cfg = config("compact");
    let model = seeded_model(&cfg, 3, &Device::flex());
    export(&model, &cfg, 8, dir).unwrap();
    (model, cfg)
}

#[test]
fn compact_model_matches_burn_on_tract() {
    let dir = temp("artifact-compact");
    let (model, _) = compact_artifact(&dir);
    let report = check(&dir, None, Some(&model)).unwrap();
    std::fs::remove_dir_all(&dir).ok();
    let c = report.comparison.unwrap();
    for (what, err) in &c.errors {
        println!("{what:<30} {err:.2e}");
    }
    println!("sample vs Burn: {}", c.sample);
    assert!(c.sample.only_near_ties(c.samples / 10), "sample vs Burn: {}", c.sample);
    for (what, err) in &c.errors {
        assert!(*err < 1e-4, "{what}: {err:.3e}");
    }
}

/// Exports a seeded compact model of `cfg`, checks it against Burn on tract within 1e-4 and
/// returns its manifest and its trainable parameter count.
fn survives_export(name: &str, cfg: &PolicyConfig) -> (String, usize) {
    let dir = temp(name);
    let model = seeded_model(cfg, 3, &Device::flex());
    export(&model, cfg, 8, &dir).unwrap();
    let manifest = std::fs::read_to_string(dir.join("manifest.toml")).unwrap();
    let report = check(&dir, None, Some(&model)).unwrap();
    std::fs::remove_dir_all(&dir).ok();
    let c = report.comparison.unwrap();
    assert!(c.sample.only_near_ties(c.samples / 10), "sample vs Burn: {}", c.sample);
    for (what, err) in &c.errors {
        assert!(*err < 1e-4, "{what}: {err:.3e}");
    }
    (manifest, model.num_params())
}

#[test]
fn a_scaled_rotary_encoding_reaches_the_graph_and_matches_burn_on_tract() {
    let mut cfg = config("compact");
    cfg.rotary_scale = 30.0;
    // Burn applies the scale from its module; the graph carries it in its frequency weights:
    // a scale that one side ignored would put every stage after the first rotary apart.
    let (manifest, _) = survives_export("artifact-rotary-scale", &cfg);
    assert!(manifest.contains("rotary_scale = 30.0"), "the manifest keeps the scale: {manifest}");
}

#[test]
fn a_policy_that_sees_the_gripper_state_matches_burn_on_tract() {
    let mut cfg = config("compact");
    let (_, official) = survives_export("artifact-gripper-state-ignored", &cfg);
    cfg.quirks.ignore_gripper_state = false;
    let (_, with) = survives_export("artifact-gripper-state", &cfg);
    let c = cfg.embedding_dim;
    assert_eq!(with - official, 5 * c + c, "quaternion and openness -> C");
}

#[test]
fn a_policy_with_positions_in_its_features_matches_burn_on_tract() {
    let mut cfg = config("compact");
    cfg.positions_in_features = true;
    let (manifest, with) = survives_export("artifact-positions-in-features", &cfg);
    assert!(manifest.contains("positions_in_features = true"), "{manifest}");
    cfg.positions_in_features = false;
    let official = seeded_model(&cfg, 3, &Device::flex()).num_params();
    let c = cfg.embedding_dim;
    assert_eq!(with - official, 3 * c + c, "one xyz -> C projection, shared by scene tokens and queries");
}

#[test]
fn reference_case_survives_import_export_and_tract() {
    flowactor_runtime::needs_reference_cases!();
    reference_case_on_tract("cam1-keypose");
}

#[test]
fn single_arm_reference_case_survives_import_export_and_tract() {
    flowactor_runtime::needs_reference_cases!();
    reference_case_on_tract("uni1-keypose");
}

/// The official case `name` imported, exported to an artifact and run on tract.
fn reference_case_on_tract(name: &str) {
    let case = ReferenceCase::load(name, &Device::flex());
    let (model, cfg) = (&case.model, &case.cfg);
    let dir = temp(&format!("artifact-{name}"));
    export(model, cfg, 12, &dir).unwrap();
    let inputs = case.inputs();
    let get = |n: &str| case.get(n);
    let report = check(&dir, Some(&inputs), Some(model)).unwrap();
    std::fs::remove_dir_all(&dir).ok();
    let scene = report.rollout.cache.iter().find(|(n, _)| n == "scene_feats").unwrap();
    let e_scene = rel_l2(&scene.1, &get("encoder.scene_feats"));
    let e_traj = case.trajectory_error(&report.rollout.trajectory);
    println!("{name}: tract vs official: scene_feats {e_scene:.2e}, output.trajectory {e_traj:.2e}");
    for (what, err) in &report.comparison.as_ref().unwrap().errors {
        println!("tract vs Burn: {what:<30} {err:.2e}");
    }
    assert!(e_scene < 1e-4, "scene_feats {e_scene:.3e}");
    let bound = case.trajectory_bound();
    assert!(e_traj < bound, "output.trajectory {e_traj:.3e} (bound {bound:e})");
}

/// Exports a compact artifact, lets `corrupt` damage it, and returns the check's error message.
fn broken(name: &str, corrupt: impl FnOnce(&Path)) -> String {
    let dir = temp(name);
    compact_artifact(&dir);
    corrupt(&dir);
    let err = check(&dir, None, None).unwrap_err().to_string();
    std::fs::remove_dir_all(&dir).ok();
    err
}

#[test]
fn corrupted_graph_is_rejected_by_checksum() {
    let msg = broken("artifact-corrupt", |d| {
        let p = d.join("denoiser.onnx");
        let mut b = std::fs::read(&p).unwrap();
        let i = b.len() / 2;
        b[i] ^= 0xff;
        std::fs::write(&p, b).unwrap();
    });
    assert!(msg.contains("denoiser.onnx") && msg.contains("sha256"), "{msg}");
}

#[test]
fn graph_that_is_not_onnx_is_rejected_even_with_a_matching_checksum() {
    let msg = broken("artifact-garbage", |d| {
        let garbage = vec![0xffu8; 64];
        std::fs::write(d.join("encoder.onnx"), &garbage).unwrap();
        let m = std::fs::read_to_string(d.join("manifest.toml")).unwrap();
        let sha = flowactor_runtime::artifact::sha256_hex(&garbage);
        let start = m.find("[graphs.encoder]").unwrap();
        let line = m[start..].find("sha256 = \"").unwrap() + start + 10;
        let fixed = format!("{}{}{}", &m[..line], sha, &m[line + 64..]);
        std::fs::write(d.join("manifest.toml"), fixed).unwrap();
    });
    assert!(msg.contains("encoder.onnx") && msg.contains("not an ONNX model"), "{msg}");
}

#[test]
fn manifest_shape_that_disagrees_with_the_graph_is_named() {
    let msg = broken("artifact-shape", |d| {
        let m = std::fs::read_to_string(d.join("manifest.toml")).unwrap();
        assert!(m.contains("text_tokens = 8"));
        std::fs::write(d.join("manifest.toml"), m.replace("text_tokens = 8", "text_tokens = 9")).unwrap();
    });
    assert!(msg.contains("graphs.encoder.inputs[text].shape"), "{msg}");
}

#[test]
fn missing_graph_file_is_named() {
    let msg = broken("artifact-missing", |d| std::fs::remove_file(d.join("denoiser.onnx")).unwrap());
    assert!(msg.contains("denoiser.onnx") && msg.contains("cannot read"), "{msg}");
}

#[test]
fn manifest_of_another_format_version_is_refused() {
    let msg = broken("artifact-version", |d| {
        let m = std::fs::read_to_string(d.join("manifest.toml")).unwrap();
        std::fs::write(d.join("manifest.toml"), m.replace("format_version = 1", "format_version = 2")).unwrap();
    });
    assert!(msg.contains("format_version"), "{msg}");
}

#[test]
fn the_manifest_carries_its_execution_and_refuses_one_out_of_range() {
    let dir = temp("artifact-execution");
    compact_artifact(&dir);
    let m = flowactor_runtime::artifact::Artifact::open(&dir).unwrap().manifest;
    assert_eq!(m.execution, flowactor_runtime::artifact::ExecutionSpec::default());
    let text = std::fs::read_to_string(dir.join("manifest.toml")).unwrap();
    assert!(text.contains("[execution]") && text.contains("ensemble = 4"), "{text}");
    // A manifest written before `execution` existed reads the defaults.
    let start = text.find("[execution]").unwrap();
    let rest = &text[start..];
    let end = rest
        .match_indices("\n[")
        .find(|(i, _)| !rest[i + 2..].starts_with("execution"))
        .map_or(text.len(), |(i, _)| start + i);
    let without = format!("{}{}", &text[..start], &text[end..]);
    assert!(!without.contains("ensemble"), "{without}");
    std::fs::write(dir.join("manifest.toml"), &without).unwrap();
    let m = flowactor_runtime::artifact::Artifact::open(&dir).unwrap().manifest;
    assert_eq!(m.execution, flowactor_runtime::artifact::ExecutionSpec::default());
    std::fs::remove_dir_all(&dir).ok();

    let msg = broken("artifact-ensemble", |d| {
        let m = std::fs::read_to_string(d.join("manifest.toml")).unwrap();
        std::fs::write(d.join("manifest.toml"), m.replace("ensemble = 4", "ensemble = 0")).unwrap();
    });
    assert!(msg.contains("execution.ensemble") && msg.contains("1..=16"), "{msg}");
    let msg = broken("artifact-gripper", |d| {
        let m = std::fs::read_to_string(d.join("manifest.toml")).unwrap();
        assert!(m.contains("rule = \"continuous\""), "{m}");
        let bad = m.replace("rule = \"continuous\"", "rule = \"threshold\"\nclose_below = 0.9\nopen_above = 0.6");
        std::fs::write(d.join("manifest.toml"), bad).unwrap();
    });
    assert!(msg.contains("execution.gripper"), "{msg}");
    let msg = broken("artifact-ik-continuity", |d| {
        let m = std::fs::read_to_string(d.join("manifest.toml")).unwrap();
        assert!(m.contains("ik_continuity = 0.0"), "{m}");
        std::fs::write(d.join("manifest.toml"), m.replace("ik_continuity = 0.0", "ik_continuity = -1.0")).unwrap();
    });
    assert!(msg.contains("execution.ik_continuity"), "{msg}");
    let msg = broken("artifact-pace", |d| {
        let m = std::fs::read_to_string(d.join("manifest.toml")).unwrap();
        assert!(m.contains("pace = 1.0"), "{m}");
        std::fs::write(d.join("manifest.toml"), m.replace("pace = 1.0", "pace = 3.0")).unwrap();
    });
    assert!(msg.contains("execution.pace") && msg.contains("0.5..=2"), "{msg}");
    // A manifest from before `pace` plays the chunk as trained.
    let dir = temp("artifact-no-pace");
    compact_artifact(&dir);
    let m = std::fs::read_to_string(dir.join("manifest.toml")).unwrap();
    std::fs::write(dir.join("manifest.toml"), m.replace("pace = 1.0\n", "")).unwrap();
    let m = flowactor_runtime::artifact::Artifact::open(&dir).unwrap().manifest;
    assert_eq!(m.execution.pace, 1.0);
    std::fs::remove_dir_all(&dir).ok();
}
