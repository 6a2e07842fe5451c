//! The native static plan (runtime `Policy`, engine `native`) against tract and Burn: every
//! stage on a random compact artifact, the official reference case through import -> export ->
//! native, bit-identical repeats, and each bad observation as its own `StepError`.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

mod onnx_support;

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use flowactor_export::model::FlowMatchActor;
use flowactor_export::onnx::check::{Inputs, compare, rel_l2, sample_agreement};
use flowactor_export::onnx::export;
use flowactor_runtime::artifact::Artifact;
use flowactor_runtime::artifact::tract::TractPolicy;
use flowactor_runtime::{
    ActionChunk, CameraFrame, Depth, Engine, KERNEL_ENV, KernelKind, Observation, Policy, RuntimeOptions, StepError,
    WeightPrecision,
};
use onnx_support::{ReferenceCase, Scene, config, seeded_model};

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("flowactor-native-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    d
}

fn compact_artifact(dir: &Path) -> FlowMatchActor {
    artifact_of(&config("compact"), dir)
}

fn artifact_of(cfg: &flowactor_runtime::config::PolicyConfig, dir: &Path) -> FlowMatchActor {
    let model = seeded_model(cfg, 5, &Device::flex());
    export(&model, cfg, 8, dir).unwrap();
    model
}

fn native(dir: &Path, threads: usize) -> Policy {
    let policy = Policy::load(dir, RuntimeOptions { threads, ..Default::default() }).unwrap();
    // The whole suite runs again with each kernel kind forced (`.ci/run`): check it took effect.
    let expected = KernelKind::resolve(None).unwrap();
    assert_eq!(policy.kernel(), Some(expected), "the plan loaded other kernels than {KERNEL_ENV} asks for");
    policy
}

#[test]
fn native_plan_matches_tract_and_burn_on_every_stage() {
    let dir = temp("compact");
    let model = compact_artifact(&dir);
    matches_tract_and_burn_on_every_stage(&dir, &model, &[1, 2, 3]);
}

#[test]
fn native_plan_matches_tract_and_burn_with_scaled_rotary_positions_in_features_and_gripper_state() {
    let mut cfg = config("compact");
    cfg.rotary_scale = 30.0;
    cfg.positions_in_features = true;
    cfg.quirks.ignore_gripper_state = false;
    let dir = temp("compact-extended");
    let model = artifact_of(&cfg, &dir);
    matches_tract_and_burn_on_every_stage(&dir, &model, &[1]);
}

fn matches_tract_and_burn_on_every_stage(dir: &Path, model: &FlowMatchActor, seeds: &[u64]) {
    let artifact = Artifact::open(dir).unwrap();
    let m = artifact.manifest.clone();
    let tract = TractPolicy::new(&artifact).unwrap();
    for &seed in seeds {
        let inputs = Inputs::random(&m, seed);
        let reference =
            tract.rollout(&inputs.rgb, &inputs.scene_xyz, &inputs.text, &inputs.proprio, &inputs.noise).unwrap();
        for threads in [1, 2] {
            let mut policy = native(dir, threads);
            assert_eq!(policy.engines(), ["native", "native"]);
            let ours = policy
                .rollout_raw(&inputs.rgb, &inputs.scene_xyz, &inputs.text, &inputs.proprio, &inputs.noise)
                .unwrap();
            // Density-biased sampling may pick a different token where two scores tie to float
            // rounding (docs/MODEL.md), and where depends on the CPU's summation order (AVX-512,
            // AVX2 and the portable kernels each round differently). So the sample is judged by
            // what matters: every token that differs is a near-tie of the exact scores, the rows
            // both chose agree, and the denoiser is compared on one sample (tract's denoiser on
            // ours) whether or not the samples are the same set.
            let get = |r: &flowactor_runtime::artifact::tract::Rollout, n: &str| {
                r.cache.iter().find(|(k, _)| k == n).unwrap().1.clone()
            };
            let (ox, rx) = (get(&ours, "sampled_xyz"), get(&reference, "sampled_xyz"));
            let (of, rf) = (get(&ours, "sampled_feats"), get(&reference, "sampled_feats"));
            let agreement = sample_agreement(&inputs.scene_xyz, &get(&reference, "scene_feats"), &rx, &ox);
            let max_differing = agreement.samples / 10;
            println!("seed {seed} threads {threads}: sample vs tract: {agreement}");
            assert!(
                agreement.only_near_ties(max_differing),
                "sample vs tract ({max_differing} may differ): {agreement}"
            );
            let dim = of.len() / (ox.len() / 3);
            let (mut a_rows, mut b_rows) = (Vec::new(), Vec::new());
            for (i, p) in ox.chunks(3).enumerate() {
                if let Some(j) = rx.chunks(3).position(|q| q == p) {
                    a_rows.extend_from_slice(&of[i * dim..(i + 1) * dim]);
                    b_rows.extend_from_slice(&rf[j * dim..(j + 1) * dim]);
                }
            }
            let same_sample = agreement.shared == agreement.samples;
            let e = rel_l2(&a_rows, &b_rows);
            println!("seed {seed} threads {threads}: native vs tract {:<28} {e:.2e}", "sampled_feats (shared rows)");
            assert!(e < 1e-4, "sampled_feats on shared tokens: {e:.3e}");
            for ((name, a), (_, b)) in ours.cache.iter().zip(&reference.cache) {
                if name.starts_with("sampled") || (!same_sample && name.starts_with("cache/cross_attn")) {
                    continue;
                }
                let e = rel_l2(a, b);
                println!("seed {seed} threads {threads}: native vs tract {name:<28} {e:.2e}");
                assert!(e < 1e-4, "{name}: {e:.3e}");
            }
            // The denoiser on one sample: tract's Euler loop over our encoder outputs.
            let on_ours =
                if same_sample { reference.clone() } else { tract.denoise(ours.cache.clone(), &inputs.noise).unwrap() };
            for (what, a, b) in [
                ("first velocity", &ours.first_velocity, &on_ours.first_velocity),
                ("first open logit", &ours.first_open_logit, &on_ours.first_open_logit),
                ("trajectory", &ours.trajectory, &on_ours.trajectory),
            ] {
                let e = rel_l2(a, b);
                println!("seed {seed} threads {threads}: native vs tract {what:<28} {e:.2e} (one sample)");
                assert!(e < 1e-4, "{what}: {e:.3e}");
            }
            let c = compare(model, &m, &inputs, &ours).unwrap();
            for (what, e) in &c.errors {
                println!("seed {seed} threads {threads}: native vs Burn  {what:<28} {e:.2e} (our sample)");
                assert!(*e < 1e-4, "vs Burn {what}: {e:.3e}");
            }
            println!("seed {seed} threads {threads}: sample vs Burn: {}", c.sample);
            assert!(
                c.sample.only_near_ties(max_differing),
                "sample vs Burn ({max_differing} may differ): {}",
                c.sample
            );
        }
    }
    // The parity above holds whether or not the exporter's chains were found: check they were,
    // so a change to the exporter that breaks a pattern shows here and not only in a benchmark.
    let mut policy = native(dir, 2);
    policy.set_profiling(true);
    let inputs = Inputs::random(&m, 1);
    policy.rollout_raw(&inputs.rgb, &inputs.scene_xyz, &inputs.text, &inputs.proprio, &inputs.noise).unwrap();
    let kernels: std::collections::HashSet<&str> = policy.profile().iter().map(|n| n.kernel).collect();
    for fused in ["attention", "rotary", "nearest"] {
        assert!(kernels.contains(fused), "no `{fused}` step in the compact plan: {kernels:?}");
    }
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn reference_case_survives_import_export_and_the_native_plan() {
    flowactor_runtime::needs_reference_cases!();
    reference_case_on_the_native_plan("cam1-keypose");
}

#[test]
fn single_arm_reference_case_survives_import_export_and_the_native_plan() {
    flowactor_runtime::needs_reference_cases!();
    reference_case_on_the_native_plan("uni1-keypose");
}

/// The official case `name` imported, exported to an artifact and run on the native plan.
fn reference_case_on_the_native_plan(name: &str) {
    let case = ReferenceCase::load(name, &Device::flex());
    let dir = temp(name);
    export(&case.model, &case.cfg, 12, &dir).unwrap();
    let inputs = case.inputs();
    let mut policy = native(&dir, 2);
    let out = policy.rollout_raw(&inputs.rgb, &inputs.scene_xyz, &inputs.text, &inputs.proprio, &inputs.noise).unwrap();
    // The 256x256 images' large stages take F(4x4), the small ones F(2x2), and the parity below
    // holds for both.
    policy.set_profiling(true);
    policy.rollout_raw(&inputs.rgb, &inputs.scene_xyz, &inputs.text, &inputs.proprio, &inputs.noise).unwrap();
    let planned: std::collections::HashSet<&str> = policy.profile().iter().map(|n| n.kernel).collect();
    for kernel in ["conv_winograd-f4", "conv_winograd"] {
        assert!(planned.contains(kernel), "no {kernel} step in the f32 plan: {planned:?}");
    }
    // The same artifact with its weights stored in f16.
    let mut half =
        Policy::load(&dir, RuntimeOptions { threads: 2, weights: WeightPrecision::F16, ..Default::default() }).unwrap();
    let out16 = half.rollout_raw(&inputs.rgb, &inputs.scene_xyz, &inputs.text, &inputs.proprio, &inputs.noise).unwrap();
    // And with its 1x1 convolutions in int8, then its Winograd products too, on a kind with
    // integer kernels (the others refuse).
    let kind = KernelKind::resolve(None).unwrap();
    let int8: Vec<_> = INT8_BOUNDS
        .iter()
        .filter_map(|&(precision, kernels, bound)| {
            let options = RuntimeOptions { threads: 2, weights: precision, ..Default::default() };
            if !kind.has_int8() {
                let err = Policy::load(&dir, options).map(|_| ()).unwrap_err().to_string();
                assert!(err.contains("int8") && err.contains(kind.name()), "{kind}: {precision} refused with `{err}`");
                eprintln!("{name}: {precision} not run, {kind} has no integer kernels (refused: {err})");
                return None;
            }
            let mut int8 = Policy::load(&dir, options).unwrap();
            let out8 =
                int8.rollout_raw(&inputs.rgb, &inputs.scene_xyz, &inputs.text, &inputs.proprio, &inputs.noise).unwrap();
            int8.set_profiling(true);
            int8.rollout_raw(&inputs.rgb, &inputs.scene_xyz, &inputs.text, &inputs.proprio, &inputs.noise).unwrap();
            let planned: std::collections::HashSet<&str> = int8.profile().iter().map(|n| n.kernel).collect();
            for kernel in kernels {
                assert!(planned.contains(kernel), "no {kernel} step in the {precision} plan: {planned:?}");
            }
            Some((precision, bound, int8.weight_bytes().unwrap().iter().sum::<usize>(), out8))
        })
        .collect();
    std::fs::remove_dir_all(&dir).ok();
    let scene = &out.cache.iter().find(|(n, _)| n == "scene_feats").unwrap().1;
    let e_scene = rel_l2(scene, &case.get("encoder.scene_feats"));
    let e_traj = case.trajectory_error(&out.trajectory);
    println!("{name}: native vs official: scene_feats {e_scene:.2e}, output.trajectory {e_traj:.2e}");
    println!("macs per step {:?}, plan sizes {:?}", policy.macs_per_step(), policy.plan_sizes());
    assert!(e_scene < 1e-4, "scene_feats {e_scene:.3e}");
    let bound = case.trajectory_bound();
    assert!(e_traj < bound, "output.trajectory {e_traj:.3e} (bound {bound:e})");
    let [f32_bytes, f16_bytes] = [&policy, &half].map(|p| p.weight_bytes().unwrap().iter().sum::<usize>());
    let (mm, deg) = pose_error(&out16.trajectory, &out.trajectory);
    let (mm_official, deg_official) = pose_error(&out16.trajectory, &case.get("output.trajectory"));
    println!(
        "{name}: f16 weights ({:.1} MB, f32 {:.1} MB): largest error against f32 {mm:.3} mm, {deg:.3} deg; \
         against the official trajectory {mm_official:.3} mm, {deg_official:.3} deg",
        f16_bytes as f64 / 1e6,
        f32_bytes as f64 / 1e6
    );
    assert_eq!(2 * f16_bytes, f32_bytes, "f16 weights take half the bytes");
    assert!(mm < 1.0 && deg < 0.2, "f16 weights moved the trajectory {mm:.3} mm, {deg:.3} deg");
    for (precision, (max_mm, max_deg), int8_bytes, out8) in int8 {
        let (mm, deg) = pose_error(&out8.trajectory, &out.trajectory);
        let (mm_official, deg_official) = pose_error(&out8.trajectory, &case.get("output.trajectory"));
        println!(
            "{name}: {precision} ({:.1} MB): largest error against f32 {mm:.3} mm, {deg:.3} deg; \
             against the official trajectory {mm_official:.3} mm, {deg_official:.3} deg",
            int8_bytes as f64 / 1e6
        );
        assert!(int8_bytes < f32_bytes, "{precision} weights take fewer bytes");
        assert!(mm < max_mm && deg < max_deg, "{precision} moved the trajectory {mm:.3} mm, {deg:.3} deg");
    }
}

/// Each int8 precision, the steps its plan must hold, and what it may move the official cases'
/// trajectories in mm and degrees (docs/BENCHMARKS.md has the measured values).
const INT8_BOUNDS: [(WeightPrecision, &[&str], (f64, f64)); 2] = [
    (WeightPrecision::Int8, &["conv-int8", "conv_winograd-f4"], (5.0, 0.5)),
    (WeightPrecision::Int8Winograd, &["conv-int8", "conv_winograd-int8"], (7.5, 1.5)),
];

/// The largest position error (mm) and rotation error (degrees) between two trajectories of
/// (xyz, quaternion xyzw, openness) waypoints.
fn pose_error(got: &[f32], want: &[f32]) -> (f64, f64) {
    assert_eq!(got.len(), want.len());
    got.chunks(8).zip(want.chunks(8)).fold((0.0f64, 0.0f64), |(mm, deg), (g, w)| {
        let d = (0..3).map(|i| f64::from(g[i] - w[i]).powi(2)).sum::<f64>().sqrt() * 1e3;
        let norm = |q: &[f32]| q.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt();
        let dot = (3..7).map(|i| f64::from(g[i]) * f64::from(w[i])).sum::<f64>() / (norm(&g[3..7]) * norm(&w[3..7]));
        let angle = 2.0 * dot.abs().min(1.0).acos().to_degrees();
        (mm.max(d), deg.max(angle))
    })
}

#[test]
fn same_seed_gives_bit_identical_chunks_and_engines_agree() {
    let dir = temp("repeat");
    compact_artifact(&dir);
    let mut policy = native(&dir, 2);
    let m = policy.manifest().clone();
    let scene = Scene::new(&m);
    let frames = scene.frames(&m);
    let obs = Observation { cameras: &frames, proprioception: &scene.proprio, instruction: &scene.text };
    let mut first = ActionChunk::for_policy(&policy);
    policy.reseed(11);
    let report = policy.step(&obs, &mut first).unwrap();
    println!("{report:?}");
    assert!(first.as_slice().iter().all(|v| v.is_finite()));
    let mut chunk = ActionChunk::for_policy(&policy);
    for i in 0..100 {
        policy.reseed(11);
        policy.step(&obs, &mut chunk).unwrap();
        let same = chunk.as_slice().iter().zip(first.as_slice()).all(|(a, b)| a.to_bits() == b.to_bits());
        assert!(same, "repeat {i} differs");
    }
    // Another seed moves the chunk; a fresh policy with the first seed reproduces it exactly.
    policy.reseed(12);
    policy.step(&obs, &mut chunk).unwrap();
    assert_ne!(chunk.as_slice(), first.as_slice());
    let mut again = Policy::load(&dir, RuntimeOptions { threads: 1, seed: 11, ..Default::default() }).unwrap();
    again.step(&obs, &mut chunk).unwrap();
    assert!(chunk.as_slice().iter().zip(first.as_slice()).all(|(a, b)| a.to_bits() == b.to_bits()), "1 thread vs 2");
    // tract runs the same step to within float rounding.
    let mut tract =
        Policy::load(&dir, RuntimeOptions { engine: Engine::Tract, seed: 11, ..Default::default() }).unwrap();
    assert_eq!(tract.engines(), ["tract", "tract"]);
    tract.step(&obs, &mut chunk).unwrap();
    let e = rel_l2(chunk.as_slice(), first.as_slice());
    println!("native vs tract, full step: {e:.2e}");
    assert!(e < 1e-4, "{e:.3e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `frame` scaled up `f` times by repeating pixels, with the intrinsics of the larger image.
fn upscaled(scene: &Scene, m: &flowactor_runtime::artifact::Manifest, f: usize) -> (Vec<u8>, Vec<f32>, [[f32; 3]; 3]) {
    let [h, w] = m.image_size;
    let (mut rgb, mut depth) = (Vec::new(), Vec::new());
    for y in 0..h * f {
        for x in 0..w * f {
            let i = (y / f) * w + x / f;
            rgb.extend_from_slice(&scene.rgb[3 * i..3 * i + 3]);
            depth.push(scene.depth[i]);
        }
    }
    let mut k = scene.frames(m)[0].intrinsics;
    let s = f as f32;
    // Pixel centres: u' + 0.5 = s (u + 0.5).
    for (r, row) in k.iter_mut().enumerate().take(2) {
        row[r] *= s;
        row[2] = s * row[2] + 0.5 * (s - 1.0);
    }
    (rgb, depth, k)
}

#[test]
fn a_larger_frame_of_the_same_scene_gives_the_same_chunk() {
    let dir = temp("resample");
    compact_artifact(&dir);
    let mut policy = native(&dir, 1);
    let m = policy.manifest().clone();
    let scene = Scene::new(&m);
    let frames = scene.frames(&m);
    let obs = Observation { cameras: &frames, proprioception: &scene.proprio, instruction: &scene.text };
    let mut native_size = ActionChunk::for_policy(&policy);
    policy.reseed(5);
    policy.step(&obs, &mut native_size).unwrap();
    // Twice the size (each pixel repeated 2x2) and a wider frame (a 4:3 source: the centred crop
    // of the policy's square aspect is the same image once padded on both sides).
    let (rgb, depth, k) = upscaled(&scene, &m, 2);
    let [h, w] = m.image_size;
    let big = CameraFrame {
        width: 2 * w,
        height: 2 * h,
        rgb: &rgb,
        depth: Depth::F32Metres(&depth),
        intrinsics: k,
        ..frames[0]
    };
    let mut chunk = ActionChunk::for_policy(&policy);
    policy.reseed(5);
    policy.step(&Observation { cameras: &[big], ..obs }, &mut chunk).unwrap();
    let same = chunk.as_slice().iter().zip(native_size.as_slice()).all(|(a, b)| a.to_bits() == b.to_bits());
    assert!(
        same,
        "a 2x frame of the same scene: chunk differs by {:.3e}",
        rel_l2(chunk.as_slice(), native_size.as_slice())
    );
    let pad = w / 2;
    let (mut wide_rgb, mut wide_depth) = (Vec::new(), Vec::new());
    for y in 0..2 * h {
        for x in 0..2 * w + 2 * pad {
            let inside = x >= pad && x < pad + 2 * w;
            let i = y * 2 * w + x.saturating_sub(pad).min(2 * w - 1);
            wide_rgb.extend_from_slice(if inside { &rgb[3 * i..3 * i + 3] } else { &[0, 0, 0] });
            wide_depth.push(if inside { depth[i] } else { 0.0 });
        }
    }
    let mut wk = k;
    wk[0][2] += pad as f32;
    let wide = CameraFrame {
        width: 2 * w + 2 * pad,
        height: 2 * h,
        rgb: &wide_rgb,
        depth: Depth::F32Metres(&wide_depth),
        intrinsics: wk,
        ..frames[0]
    };
    policy.reseed(5);
    policy.step(&Observation { cameras: &[wide], ..obs }, &mut chunk).unwrap();
    let same = chunk.as_slice().iter().zip(native_size.as_slice()).all(|(a, b)| a.to_bits() == b.to_bits());
    assert!(
        same,
        "a wider frame, centre-cropped: chunk differs by {:.3e}",
        rel_l2(chunk.as_slice(), native_size.as_slice())
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_observations_are_named_errors_and_the_next_step_still_works() {
    let dir = temp("errors");
    compact_artifact(&dir);
    let mut policy = native(&dir, 1);
    let m = policy.manifest().clone();
    let scene = Scene::new(&m);
    let good = scene.frames(&m)[0];
    let mut chunk = ActionChunk::for_policy(&policy);
    let step = |policy: &mut Policy, frames: &[CameraFrame<'_>], proprio: &[f32], chunk: &mut ActionChunk| {
        let obs = Observation { cameras: frames, proprioception: proprio, instruction: &scene.text };
        policy.step(&obs, chunk)
    };
    let err = step(&mut policy, &[], &scene.proprio, &mut chunk).unwrap_err();
    assert!(matches!(err, StepError::CameraCount { expected: 1, got: 0 }), "{err}");
    let err = step(&mut policy, &[CameraFrame { name: "wrist", ..good }], &scene.proprio, &mut chunk).unwrap_err();
    assert!(matches!(err, StepError::CameraOrder { .. }) && err.to_string().contains("wrist"), "{err}");
    // A frame whose size does not match its buffers, and a frame with no pixels.
    let err = step(&mut policy, &[CameraFrame { width: 128, ..good }], &scene.proprio, &mut chunk).unwrap_err();
    assert!(matches!(err, StepError::BufferSize { field: "rgb", .. }), "{err}");
    let empty = CameraFrame { width: 0, height: 0, rgb: &[], depth: Depth::F32Metres(&[]), ..good };
    let err = step(&mut policy, &[empty], &scene.proprio, &mut chunk).unwrap_err();
    assert!(matches!(err, StepError::Resolution { .. }) && err.to_string().contains("0x0"), "{err}");
    let mut k = good.intrinsics;
    k[0][0] = f32::NAN;
    let err = step(&mut policy, &[CameraFrame { intrinsics: k, ..good }], &scene.proprio, &mut chunk).unwrap_err();
    assert!(matches!(err, StepError::Calibration { .. }) && err.to_string().contains("top"), "{err}");
    let nan_depth = vec![f32::NAN; scene.depth.len()];
    let err =
        step(&mut policy, &[CameraFrame { depth: Depth::F32Metres(&nan_depth), ..good }], &scene.proprio, &mut chunk)
            .unwrap_err();
    assert!(matches!(err, StepError::NoValidDepth { .. }), "{err}");
    let short = &scene.proprio[..scene.proprio.len() - 8];
    let err = step(&mut policy, &[good], short, &mut chunk).unwrap_err();
    assert!(matches!(err, StepError::Proprioception { .. }) && err.to_string().contains("history"), "{err}");
    let mut nan_proprio = scene.proprio.clone();
    nan_proprio[3] = f32::INFINITY;
    let err = step(&mut policy, &[good], &nan_proprio, &mut chunk).unwrap_err();
    assert!(matches!(err, StepError::NonFinite { field: "proprioception", index: 3 }), "{err}");
    // Millimetre depth works as well as metres, and a good step follows the errors.
    let mm: Vec<u16> = scene.depth.iter().map(|d| (d * 1000.0) as u16).collect();
    step(&mut policy, &[CameraFrame { depth: Depth::U16Millimetres(&mm), ..good }], &scene.proprio, &mut chunk)
        .unwrap();
    step(&mut policy, &[good], &scene.proprio, &mut chunk).unwrap();
    assert!(chunk.as_slice().iter().all(|v| v.is_finite()));
    std::fs::remove_dir_all(&dir).ok();
}
