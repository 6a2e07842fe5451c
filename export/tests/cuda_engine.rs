//! The `cuda` engine (tract-cuda) against the native plan, on an NVIDIA GPU: same seed, same
//! observation, the chunks agree within 1e-4; then 100 steps of each, median and p99 printed for
//! docs/BENCHMARKS.md. Built only with `--features cuda-engine` (CI has no GPU):
//! `cargo test --release -p flowactor-export --features cuda-engine --test cuda_engine -- --nocapture`.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

mod onnx_support;

use std::time::Instant;

use burn::tensor::Device;
use flowactor_export::onnx::check::rel_l2;
use flowactor_export::onnx::export;
use flowactor_runtime::{ActionChunk, Engine, Observation, Policy, RuntimeOptions};
use onnx_support::{Scene, config, seeded_model};

fn median_p99(v: Vec<f64>) -> (f64, f64) {
    use flowactor_runtime::stats::quantile;
    (quantile(&v, 0.5), quantile(&v, 0.99))
}

/// Without a GPU the engine must refuse to load with an error, not crash.
#[test]
fn cuda_engine_loads_or_says_why() {
    let dir = std::env::temp_dir().join(format!("flowactor-cuda-probe-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let cfg = config("compact");
    let model = seeded_model(&cfg, 3, &Device::flex());
    export(&model, &cfg, 8, &dir).unwrap();
    match Policy::load(&dir, RuntimeOptions { engine: Engine::Cuda, ..Default::default() }) {
        Ok(p) => assert_eq!(p.engines(), ["cuda", "cuda"]),
        Err(e) => {
            let msg = e.to_string();
            println!("no GPU here: {msg}");
            assert!(msg.contains("tract-cuda"), "{msg}");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn cuda_engine_matches_the_native_plan() {
    for name in ["compact", "peract2"] {
        let dir = std::env::temp_dir().join(format!("flowactor-cuda-{name}-{}", std::process::id()));
        std::fs::remove_dir_all(&dir).ok();
        let mut cfg = config(name);
        cfg.cameras.truncate(1);
        let model = seeded_model(&cfg, 5, &Device::flex());
        export(&model, &cfg, 8, &dir).unwrap();

        let mut native = Policy::load(&dir, RuntimeOptions { seed: 11, ..Default::default() }).unwrap();
        let mut cuda =
            Policy::load(&dir, RuntimeOptions { engine: Engine::Cuda, seed: 11, ..Default::default() }).unwrap();
        assert_eq!(cuda.engines(), ["cuda", "cuda"]);
        let m = native.manifest().clone();
        let scene = Scene::new(&m);
        let frames = scene.frames(&m);
        let obs = Observation { cameras: &frames, proprioception: &scene.proprio, instruction: &scene.text };
        let (mut a, mut b) = (ActionChunk::for_policy(&native), ActionChunk::for_policy(&cuda));
        native.step(&obs, &mut a).unwrap();
        cuda.step(&obs, &mut b).unwrap();
        let e = rel_l2(b.as_slice(), a.as_slice());
        println!("{name}: cuda vs native, full step: relative L2 error {e:.2e}");
        assert!(e < 1e-4, "{name}: {e:.3e}");

        for (engine, policy, chunk) in [("native", &mut native, &mut a), ("cuda", &mut cuda, &mut b)] {
            let mut times = Vec::new();
            for i in 0..110 {
                let t = Instant::now();
                policy.step(&obs, chunk).unwrap();
                if i >= 10 {
                    times.push(t.elapsed().as_secs_f64() * 1e3);
                }
            }
            let (p50, p99) = median_p99(times);
            println!("{name}: {engine} step p50 {p50:.2} ms, p99 {p99:.2} ms (100 steps after 10)");
        }
        std::fs::remove_dir_all(&dir).ok();
    }
}
