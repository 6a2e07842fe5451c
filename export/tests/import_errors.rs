//! Import errors name what was wrong: a truncated file, a wrong key, a wrong shape, a wrong dtype,
//! a key the model does not have.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::path::PathBuf;

use burn::tensor::Device;
use flowactor_export::import::{Checkpoint, ImportError};
use flowactor_export::model::FlowMatchActor;
use flowactor_runtime::config::{PolicyConfig, load};

fn fixture() -> PathBuf {
    flowactor_runtime::reference_cases::dir_of_crate(env!("CARGO_MANIFEST_DIR")).join("cam1-keypose/checkpoint.pth")
}

fn cfg() -> PolicyConfig {
    let mut cfg: PolicyConfig =
        load(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs/policy/peract2.toml")).unwrap();
    cfg.cameras = vec!["front".into()];
    cfg
}

fn import(ckpt: Checkpoint) -> ImportError {
    FlowMatchActor::from_checkpoint(&cfg(), ckpt, &Device::flex()).unwrap_err()
}

#[test]
fn truncated_file_is_a_read_error_naming_the_file() {
    flowactor_runtime::needs_reference_cases!();
    let bytes = std::fs::read(fixture()).unwrap();
    let path = std::env::temp_dir().join(format!("flowactor-truncated-{}.pth", std::process::id()));
    std::fs::write(&path, &bytes[..bytes.len() * 3 / 5]).unwrap();
    let err = Checkpoint::from_pth(&path).unwrap_err();
    std::fs::remove_file(&path).ok();
    assert!(matches!(err, ImportError::Read { .. }), "{err}");
    assert!(err.to_string().contains("flowactor-truncated"), "{err}");
}

#[test]
fn the_official_checkpoint_reads_as_630_tensors_with_the_prefix_stripped() {
    flowactor_runtime::needs_reference_cases!();
    let ckpt = Checkpoint::from_pth(fixture()).unwrap();
    assert_eq!(ckpt.len(), 630);
    assert_eq!(ckpt.shape("traj_encoder.weight"), Some(&[120, 9][..]));
    assert!(ckpt.keys().all(|k| !k.starts_with("module.")));
}

#[test]
fn wrong_key_is_a_missing_key_error_naming_it() {
    flowactor_runtime::needs_reference_cases!();
    let mut ckpt = Checkpoint::from_pth(fixture()).unwrap();
    assert!(ckpt.rename(
        "prediction_head.cross_attn.attn_layers.1.norm_q.weight",
        "prediction_head.cross_attn.attn_layers.1.norm.weight"
    ));
    let err = import(ckpt);
    assert!(matches!(err, ImportError::MissingKey { .. }), "{err}");
    let msg = err.to_string();
    assert!(msg.contains("prediction_head.cross_attn.attn_layers.1.norm_q.weight") && msg.contains("[120]"), "{msg}");
}

#[test]
fn wrong_shape_names_the_key_and_both_shapes() {
    flowactor_runtime::needs_reference_cases!();
    let mut ckpt = Checkpoint::from_pth(fixture()).unwrap();
    ckpt.insert_f32("traj_encoder.weight", vec![120, 10], vec![0.0; 1200]);
    let msg = import(ckpt).to_string();
    assert!(msg.contains("traj_encoder.weight") && msg.contains("[120, 10]") && msg.contains("[120, 9]"), "{msg}");
}

#[test]
fn wrong_dtype_names_the_key_and_the_dtype() {
    flowactor_runtime::needs_reference_cases!();
    let mut ckpt = Checkpoint::from_pth(fixture()).unwrap();
    ckpt.insert_i64("encoder.instruction_encoder.bias", vec![120]);
    let msg = import(ckpt).to_string();
    assert!(msg.contains("encoder.instruction_encoder.bias") && msg.contains("I64"), "{msg}");
}

#[test]
fn non_finite_weight_is_rejected() {
    flowactor_runtime::needs_reference_cases!();
    let mut ckpt = Checkpoint::from_pth(fixture()).unwrap();
    let mut w = ckpt.values("traj_encoder.bias").unwrap().to_vec();
    w[3] = f32::NAN;
    ckpt.insert_f32("traj_encoder.bias", vec![120], w);
    assert!(import(ckpt).to_string().contains("traj_encoder.bias"));
}

#[test]
fn unknown_key_is_rejected_but_never_run_official_keys_are_ignored() {
    flowactor_runtime::needs_reference_cases!();
    let mut ckpt = Checkpoint::from_pth(fixture()).unwrap();
    // A released checkpoint carries the attention pool; it is accepted and ignored.
    ckpt.insert_f32("encoder.backbone.attnpool.c_proj.weight", vec![2], vec![0.0; 2]);
    assert!(FlowMatchActor::from_checkpoint(&cfg(), ckpt.clone(), &Device::flex()).is_ok());
    // A fourth vision-language layer means another model: rejected, named.
    ckpt.insert_f32("encoder.vl_attention.attn_layers.3.norm_q.weight", vec![120], vec![1.0; 120]);
    let msg = import(ckpt).to_string();
    assert!(msg.contains("encoder.vl_attention.attn_layers.3.norm_q.weight"), "{msg}");
}

#[test]
fn import_command_writes_a_record_that_loads() {
    flowactor_runtime::needs_reference_cases!();
    let out = std::env::temp_dir().join(format!("flowactor-import-{}.bpk", std::process::id()));
    let config = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs/policy/peract2.toml");
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_flowactor-export"))
        .args(["import", "--checkpoint"])
        .arg(fixture())
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&status.stdout);
    assert!(status.status.success(), "{stdout}{}", String::from_utf8_lossy(&status.stderr));
    assert!(stdout.contains("3244810 trainable parameters"), "{stdout}");
    let cfg: PolicyConfig = load(&config).unwrap();
    let model = FlowMatchActor::load(&cfg, &out, &Device::flex()).unwrap();
    std::fs::remove_file(&out).ok();
    // The checkpoint's workspace bounds travel with the record (meta.json of the case).
    let (min, max) = model.workspace().unwrap();
    assert!((min[0] + 0.45).abs() < 1e-3 && (max[2] - 1.45).abs() < 1e-3, "{min:?} {max:?}");
}

#[test]
fn import_command_reports_a_mismatched_config() {
    flowactor_runtime::needs_reference_cases!();
    let dir = std::env::temp_dir().join(format!("flowactor-import-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text =
        std::fs::read_to_string(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs/policy/peract2.toml"))
            .unwrap();
    std::fs::write(dir.join("p.toml"), text.replace("num_vis_instr_attn_layers = 3", "num_vis_instr_attn_layers = 2"))
        .unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_flowactor-export"))
        .args(["import", "--checkpoint"])
        .arg(fixture())
        .arg("--config")
        .arg(dir.join("p.toml"))
        .arg("--out")
        .arg(dir.join("x.bpk"))
        .output()
        .unwrap();
    std::fs::remove_dir_all(&dir).ok();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("encoder.vl_attention.attn_layers.2"), "{stderr}");
}
