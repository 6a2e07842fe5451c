//! The traced artifact checked by the ONNX reference tools: `onnx.checker` and onnxruntime
//! (Python, from PyPI; `.ci/run` installs them). Fails, never skips, when they are missing.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

mod onnx_support;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use burn::tensor::Device;
use flowactor_export::model::FlowMatchActor;
use flowactor_export::onnx::check::{Inputs, check};
use flowactor_export::onnx::export;
use onnx_support::{ReferenceCase, config, seeded_model};

/// Runs tract and Burn on `inputs`, writes everything the Python check needs, runs it.
fn python_check(dir: &Path, model: &FlowMatchActor, inputs: &Inputs, expected_trajectory: Option<Vec<f32>>) {
    let report = check(dir, Some(inputs), Some(model)).unwrap();
    let c = report.comparison.unwrap();
    let mut tensors: HashMap<String, (Vec<f32>, Vec<usize>)> = HashMap::new();
    let m = &report.manifest;
    let shapes: HashMap<String, Vec<usize>> = m
        .graphs
        .encoder
        .inputs
        .iter()
        .chain(&m.graphs.encoder.outputs)
        .map(|t| (t.name.clone(), t.shape.clone()))
        .collect();
    for (name, v) in
        [("rgb", &inputs.rgb), ("scene_xyz", &inputs.scene_xyz), ("text", &inputs.text), ("proprio", &inputs.proprio)]
    {
        tensors.insert(format!("input/{name}"), (v.clone(), shapes[name].clone()));
    }
    tensors.insert("input/noise".into(), (inputs.noise.clone(), vec![1, m.horizon, m.nhand, 9]));
    for (name, v) in &report.rollout.cache {
        tensors.insert(format!("tract/{name}"), (v.clone(), shapes[name].clone()));
    }
    for (name, v) in &c.burn {
        let len = v.len();
        tensors.insert(format!("burn/{name}"), (v.clone(), vec![len]));
    }
    let expect =
        expected_trajectory.unwrap_or_else(|| c.burn.iter().find(|(n, _)| n == "trajectory").unwrap().1.clone());
    let len = expect.len();
    tensors.insert("expect/trajectory".into(), (expect, vec![len]));
    let bytes: HashMap<String, Vec<u8>> =
        tensors.iter().map(|(k, (v, _))| (k.clone(), v.iter().flat_map(|x| x.to_le_bytes()).collect())).collect();
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = tensors
        .iter()
        .map(|(k, (_, shape))| {
            (
                k.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), &bytes[k]).unwrap(),
            )
        })
        .collect();
    safetensors::serialize_to_file(views, None, &dir.join("check.safetensors")).unwrap();

    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/onnx_onnxruntime.py");
    let out = std::process::Command::new("python3").arg(&script).arg(dir).output();
    let out = out
        .unwrap_or_else(|e| panic!("cannot run python3 ({e}): install Python 3 with onnx, onnxruntime, safetensors"));
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    println!("{text}");
    assert!(out.status.success(), "the onnx/onnxruntime check failed:\n{text}");
    assert!(text.contains("onnx.checker: both graphs pass"), "{text}");
}

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("flowactor-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    d
}

#[test]
fn onnxruntime_matches_burn_on_a_random_compact_model() {
    let cfg = config("compact");
    let model = seeded_model(&cfg, 5, &Device::flex());
    let dir = temp("ort-compact");
    let m = export(&model, &cfg, 8, &dir).unwrap();
    python_check(&dir, &model, &Inputs::random(&m, 11), None);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn onnxruntime_reproduces_the_official_reference_case() {
    flowactor_runtime::needs_reference_cases!();
    let case = ReferenceCase::load("cam1-keypose", &Device::flex());
    let dir = temp("ort-reference");
    export(&case.model, &case.cfg, 12, &dir).unwrap();
    let inputs = case.inputs();
    python_check(&dir, &case.model, &inputs, Some(case.get("output.trajectory")));
    std::fs::remove_dir_all(&dir).ok();
}
