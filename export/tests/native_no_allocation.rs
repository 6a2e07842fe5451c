//! Zero heap allocations in `Policy::step` after load, on the native plan, counted over every
//! thread that works for the step (the caller and the plan's pool, which carries the counting
//! flag to its workers) by the counting global allocator.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

mod onnx_support;

use burn::tensor::Device;
use flowactor_export::onnx::export;
use flowactor_runtime::alloc_counter::{CountingAllocator, count};
use flowactor_runtime::{ActionChunk, Observation, Policy, RuntimeOptions};
use onnx_support::{Scene, config, seeded_model};

#[global_allocator]
static ALLOC: CountingAllocator = CountingAllocator;

fn steps_without_allocation(name: &str, cameras: usize, steps: usize) {
    let dir = std::env::temp_dir().join(format!("flowactor-noalloc-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let mut cfg = config(name);
    cfg.cameras.truncate(cameras);
    let model = seeded_model(&cfg, 2, &Device::flex());
    export(&model, &cfg, 8, &dir).unwrap();
    let mut policy = Policy::load(&dir, RuntimeOptions { threads: 2, ..Default::default() }).unwrap();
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
    // The first step may touch lazily created thread-locals; everything after it must be flat.
    policy.step(&obs, &mut chunk).unwrap();
    let (ok, allocations) = count(|| (0..steps).all(|_| policy.step(&obs, &mut chunk).is_ok()));
    println!("{name} ({cameras} camera): {allocations} allocations in {steps} steps on {} threads", policy.threads());
    assert!(ok, "a step failed");
    assert_eq!(allocations, 0, "{name}: {allocations} allocations in {steps} steps");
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
    steps_without_allocation("compact", 1, 200);
    steps_without_allocation("peract2", 1, 20);
}
