//! Zero heap allocations in `Policy::step` after load, from the first step on and in failing
//! steps, on the native plan, counted over every thread that works for the step (the caller and
//! the plan's pool, which carries the counting flag to its workers) by the counting global
//! allocator.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

mod onnx_support;

use burn::tensor::Device;
use flowactor_export::onnx::export;
use flowactor_runtime::alloc_counter::{CountingAllocator, count};
use flowactor_runtime::{
    ActionChunk, CameraFrame, KernelKind, Observation, Policy, RuntimeOptions, StepError, WeightPrecision,
};
use onnx_support::{Scene, config, seeded_model};

#[global_allocator]
static ALLOC: CountingAllocator = CountingAllocator;

fn steps_without_allocation(name: &str, cameras: usize, steps: usize, weights: WeightPrecision) {
    let dir = std::env::temp_dir().join(format!("flowactor-noalloc-{name}-{weights}-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let mut cfg = config(name);
    cfg.cameras.truncate(cameras);
    let model = seeded_model(&cfg, 2, &Device::flex());
    export(&model, &cfg, 8, &dir).unwrap();
    let mut policy = Policy::load(&dir, RuntimeOptions { threads: 2, weights, ..Default::default() }).unwrap();
    std::fs::remove_dir_all(&dir).ok();
    let m = policy.manifest().clone();
    let mut scene = Scene::new(&m);
    // Some invalid pixels (0 and NaN), as real depth has: the replacement path must not allocate either.
    for (i, d) in scene.depth.iter_mut().enumerate() {
        if i % 97 == 0 {
            *d = 0.0;
        } else if i % 89 == 0 {
            *d = f32::NAN;
        }
    }
    let frames = scene.frames(&m);
    let obs = Observation { cameras: &frames, proprioception: &scene.proprio, instruction: &scene.text };
    let mut chunk = ActionChunk::for_policy(&policy);
    // From the very first step: whatever a step needs was made at load.
    let (ok, first) = count(|| policy.step(&obs, &mut chunk).is_ok());
    assert!(ok, "the first step failed");
    let (ok, allocations) = count(|| (0..steps).all(|_| policy.step(&obs, &mut chunk).is_ok()));
    println!(
        "{name} ({cameras} camera): {first} allocations in the first step, {allocations} in {steps} more, on {} threads",
        policy.threads()
    );
    assert!(ok, "a step failed");
    assert_eq!(first, 0, "{name}: {first} allocations in the first step");
    assert_eq!(allocations, 0, "{name}: {allocations} allocations in {steps} steps");
    // Failing steps allocate nothing either (their errors hold no heap data), and the next
    // good step still does not.
    let mut nan_proprio = scene.proprio.clone();
    nan_proprio[3] = f32::NAN;
    let renamed: Vec<CameraFrame<'_>> =
        frames.iter().map(|f| CameraFrame { name: "a camera this policy was never trained with", ..*f }).collect();
    let no_depth = vec![0.0f32; scene.depth.len()];
    let dark: Vec<CameraFrame<'_>> =
        frames.iter().map(|f| CameraFrame { depth: flowactor_runtime::Depth::F32Metres(&no_depth), ..*f }).collect();
    let (failures, allocations) = count(|| {
        [
            policy.step(&Observation { proprioception: &nan_proprio, ..obs }, &mut chunk),
            policy.step(&Observation { cameras: &renamed, ..obs }, &mut chunk),
            policy.step(&Observation { cameras: &dark, ..obs }, &mut chunk),
            policy.step(&Observation { cameras: &[], ..obs }, &mut chunk),
        ]
        .map(|r| r.err())
    });
    println!("{name}: failing steps {failures:?}");
    assert!(matches!(failures[0], Some(StepError::NonFinite { .. })), "{:?}", failures[0]);
    assert!(matches!(failures[1], Some(StepError::CameraOrder { .. })), "{:?}", failures[1]);
    assert!(matches!(failures[2], Some(StepError::NoValidDepth { .. })), "{:?}", failures[2]);
    assert!(matches!(failures[3], Some(StepError::CameraCount { .. })), "{:?}", failures[3]);
    assert_eq!(allocations, 0, "{name}: {allocations} allocations in 4 failing steps");
    let (ok, allocations) = count(|| policy.step(&obs, &mut chunk).is_ok());
    assert!(ok && allocations == 0, "{name}: the step after the failures: ok {ok}, {allocations} allocations");
    assert!(chunk.as_slice().iter().all(|v| v.is_finite()));
    // A frame of another size (4:3, 1.5x wider than the policy's square input) is cropped and
    // resized into buffers made at load: no allocation either.
    let [h, w] = m.image_size;
    let (bw, bh) = (2 * w, 3 * h / 2);
    let rgb: Vec<u8> = (0..3 * bw * bh).map(|i| (i % 253) as u8).collect();
    let depth: Vec<u16> = (0..bw * bh).map(|i| 700 + (i % 300) as u16).collect();
    let mut big = frames.clone();
    for f in &mut big {
        f.width = bw;
        f.height = bh;
        f.rgb = &rgb;
        f.depth = flowactor_runtime::Depth::U16Millimetres(&depth);
    }
    let obs = Observation { cameras: &big, ..obs };
    policy.step(&obs, &mut chunk).unwrap();
    let (ok, allocations) = count(|| (0..10).all(|_| policy.step(&obs, &mut chunk).is_ok()));
    assert!(ok, "a step on {bw}x{bh} frames failed");
    assert_eq!(allocations, 0, "{name}: {allocations} allocations in 10 steps on {bw}x{bh} frames");
}

#[test]
fn control_steps_allocate_nothing_on_the_native_plan() {
    // Every step runs the same plan, so a few hundred steps show a per-step allocation as well
    // as thousands would; CI runs this once per kernel kind.
    steps_without_allocation("compact", 1, 200, WeightPrecision::F32);
    steps_without_allocation("peract2", 1, 20, WeightPrecision::F32);
}

#[test]
fn control_steps_allocate_nothing_with_f16_weights() {
    // The widening buffers were made at load too.
    steps_without_allocation("compact", 1, 100, WeightPrecision::F16);
}

#[test]
fn control_steps_allocate_nothing_with_int8_convolutions() {
    // The PerAct2-size trunk has the 1x1 convolutions (the compact backbone has none) and the
    // Winograd ones; their quantized images live in the threads' packing buffers, made at load
    // (int8-winograd runs both int8 kernels; int8 runs a subset of them). Kinds without integer
    // kernels refuse int8 (`native_runtime` checks the refusal).
    let kind = KernelKind::resolve(None).unwrap();
    if !kind.has_int8() {
        eprintln!("int8 not run: {kind} has no integer kernels");
        return;
    }
    steps_without_allocation("peract2", 1, 10, WeightPrecision::Int8Winograd);
}
