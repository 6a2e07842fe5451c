//! An artifact's weights read back (`onnx::weights`): they build the model the artifact was
//! exported from, so exporting that model again gives the same graphs byte for byte; and a
//! training policy that describes other tensors is refused by the tensor's name.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

mod onnx_support;

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use flowactor_export::onnx::export_with;
use flowactor_export::onnx::weights::{checkpoint_from_artifact, model_from_artifact, policy_differences};
use flowactor_runtime::artifact::Artifact;
use onnx_support::{ReferenceCase, config, seeded_model};

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("flowactor-weights-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    d
}

/// Reads `dir`'s weights back, exports them again and asserts both graphs are the same bytes.
fn reexports_the_same_graphs(dir: &Path, name: &str) {
    let artifact = Artifact::open(dir).unwrap();
    let m = &artifact.manifest;
    let model = model_from_artifact(&artifact, &m.policy, &Device::flex()).unwrap();
    let out = temp(&format!("{name}-again"));
    let again =
        export_with(&model, &m.policy, m.text_tokens, m.execution, artifact.instructions.as_ref(), &out).unwrap();
    std::fs::remove_dir_all(&out).ok();
    assert_eq!(again.graphs.encoder.sha256, m.graphs.encoder.sha256, "{name}: encoder.onnx");
    assert_eq!(again.graphs.denoiser.sha256, m.graphs.denoiser.sha256, "{name}: denoiser.onnx");
    assert_eq!(again.workspace.min, m.workspace.min, "{name}: workspace");
    assert_eq!(again.workspace.max, m.workspace.max, "{name}: workspace");
}

#[test]
fn a_compact_artifact_reads_back_into_the_model_it_was_exported_from() {
    for (name, rotary_scale, positions, gripper_state) in
        [("default", 1.0, false, false), ("rotary-30", 30.0, false, false), ("features", 30.0, true, true)]
    {
        let mut cfg = config("compact");
        cfg.rotary_scale = rotary_scale;
        cfg.positions_in_features = positions;
        cfg.quirks.ignore_gripper_state = !gripper_state;
        let dir = temp(name);
        let model = seeded_model(&cfg, 5, &Device::flex());
        export_with(&model, &cfg, 8, Default::default(), None, &dir).unwrap();
        reexports_the_same_graphs(&dir, name);
        std::fs::remove_dir_all(&dir).ok();
    }
}

#[test]
fn the_committed_simulation_policy_reads_back_exactly() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/sim/compact-128");
    reexports_the_same_graphs(&dir, "assets/sim/compact-128");
}

#[test]
fn the_official_reference_case_with_its_folded_clip_trunk_reads_back_exactly() {
    flowactor_runtime::needs_reference_cases!();
    // The CLIP trunk's BatchNorms are folded into its convolutions in the graph; reading back
    // gives identity BatchNorms that fold to the same weights.
    let case = ReferenceCase::load("cam1-keypose", &Device::flex());
    let dir = temp("cam1-keypose");
    export_with(&case.model, &case.cfg, 12, Default::default(), None, &dir).unwrap();
    reexports_the_same_graphs(&dir, "cam1-keypose");
    let checkpoint = checkpoint_from_artifact(&Artifact::open(&dir).unwrap()).unwrap();
    std::fs::remove_dir_all(&dir).ok();
    assert!(checkpoint.shape("encoder.backbone.bn1.running_var").is_some(), "the trunk's BatchNorm is rebuilt");
    assert_eq!(
        checkpoint.shape("encoder.vl_attention.attn_layers.0.attention.in_proj_weight"),
        Some(&[3 * case.cfg.embedding_dim, case.cfg.embedding_dim][..]),
        "q, k and v are packed again in PyTorch's layout"
    );
}

#[test]
fn a_policy_that_describes_other_tensors_is_refused_by_name() {
    let cfg = config("compact");
    let dir = temp("other-policy");
    let model = seeded_model(&cfg, 5, &Device::flex());
    export_with(&model, &cfg, 8, Default::default(), None, &dir).unwrap();
    let artifact = Artifact::open(&dir).unwrap();
    let mut other = cfg.clone();
    other.embedding_dim *= 2;
    let err = model_from_artifact(&artifact, &other, &Device::flex()).unwrap_err().to_string();
    std::fs::remove_dir_all(&dir).ok();
    assert!(err.contains("shape"), "names the shape: {err}");
    assert!(err.contains('`'), "names the tensor: {err}");
}

#[test]
fn a_fine_tune_may_change_regularisation_and_sampling_but_not_what_the_weights_mean() {
    let cfg = config("compact");
    let mut free = cfg.clone();
    free.dropout = 0.1;
    free.denoising_steps += 5;
    free.name = "renamed".into();
    assert_eq!(policy_differences(&cfg, &free), Vec::<String>::new());
    let mut other = cfg.clone();
    other.rotary_scale = 30.0;
    other.quirks.ignore_gripper_state = !cfg.quirks.ignore_gripper_state;
    let differ = policy_differences(&cfg, &other);
    assert_eq!(differ.len(), 2, "{differ:?}");
    assert!(differ[0].starts_with("quirks.ignore_gripper_state"), "{differ:?}");
    assert!(differ[1].starts_with("rotary_scale (1"), "{differ:?}");
}
