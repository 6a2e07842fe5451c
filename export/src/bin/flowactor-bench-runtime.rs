//! `flowactor-bench-runtime`: the control step on the native plan, next to tract and onnxruntime
//! on the same graphs, the same thread count and in the same run.
//!
//! For each artifact (random weights, exported here: PerAct2-size with 1 and 3 cameras, compact):
//! p50/p99 step latency, per-stage medians, GFLOP/s against the plan's multiply-adds, heap
//! allocations per step (the pool's workers counted), then tract and onnxruntime (the PyPI wheel via
//! `export/bench/ort_step.py`) and the ratios. A latency histogram goes to `--plot`.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use clap::{Parser, ValueEnum};
use flowactor_export::cli;
use flowactor_export::model::FlowMatchActor;
use flowactor_export::onnx::export;
use flowactor_export::train::bench::quantile;
use flowactor_runtime::alloc_counter::{CountingAllocator, count};
use flowactor_runtime::artifact::Manifest;
use flowactor_runtime::config::{PolicyConfig, load};
use flowactor_runtime::{ActionChunk, CameraFrame, Depth, Engine, Observation, Policy, RuntimeOptions};
use plotters::prelude::*;

#[global_allocator]
static ALLOC: CountingAllocator = CountingAllocator;

#[derive(Debug, Parser)]
#[command(name = "flowactor-bench-runtime", about = "Control-step latency: native plan vs tract vs onnxruntime")]
struct Cli {
    /// Timed steps on the native plan per artifact (after warm-up).
    #[arg(long, default_value_t = 100)]
    steps: usize,
    /// Timed steps on tract and onnxruntime (they are slower; fewer keep the run short).
    #[arg(long, default_value_t = 20)]
    baseline_steps: usize,
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Which artifacts (comma separated).
    #[arg(long, value_enum, default_value = "peract2-1cam,peract2-3cam,compact", value_delimiter = ',')]
    only: Vec<Bench>,
    /// Skip onnxruntime (no Python).
    #[arg(long)]
    no_ort: bool,
    /// Where artifacts are exported (kept for reuse).
    #[arg(long, default_value = "target/bench-artifacts")]
    work: PathBuf,
    /// Print where the native plan's time goes (per kernel kind and slowest nodes).
    #[arg(long)]
    profile: bool,
    /// Slowest nodes listed by `--profile`.
    #[arg(long, default_value_t = 10)]
    top: usize,
    /// The native plan's kernels, comma separated, each timed in turn against the same tract and
    /// onnxruntime runs (default: FLOWACTOR_KERNEL, else the best this CPU runs).
    #[arg(long, value_enum, value_delimiter = ',')]
    kernel: Vec<cli::Kernel>,
    /// How the native plan stores its weights, comma separated, each timed in turn with every
    /// kernel kind.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "f32")]
    weights: Vec<cli::Weights>,
    /// Then this many rounds of `--baseline-steps` steps on each native policy followed by as many
    /// on onnxruntime, with the ratio of each round: this VM's speed drifts by 20% and more
    /// between phases, and alternating puts both engines in the same phases.
    #[arg(long, default_value_t = 0)]
    alternate: usize,
    /// Latency histogram of the native plan.
    #[arg(long, default_value = "docs/bench/runtime-latency.png")]
    plot: PathBuf,
}

/// The artifacts timed, each exported with random weights from a policy file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Bench {
    /// PerAct2 size (configs/policy/peract2.toml), its first camera.
    #[value(name = "peract2-1cam")]
    Peract2OneCamera,
    /// PerAct2 size, three cameras.
    #[value(name = "peract2-3cam")]
    Peract2ThreeCameras,
    /// configs/policy/compact.toml, one camera.
    Compact,
}

impl Bench {
    /// The name `--only` reads, which also names the export folder and the report's sections.
    fn name(self) -> &'static str {
        match self {
            Self::Peract2OneCamera => "peract2-1cam",
            Self::Peract2ThreeCameras => "peract2-3cam",
            Self::Compact => "compact",
        }
    }

    /// The policy file under configs/policy/ and the cameras kept.
    fn policy(self) -> (&'static str, usize) {
        match self {
            Self::Peract2OneCamera => ("peract2", 1),
            Self::Peract2ThreeCameras => ("peract2", 3),
            Self::Compact => ("compact", 1),
        }
    }
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn artifact(work: &Path, bench: Bench) -> Result<PathBuf> {
    let name = bench.name();
    let dir = work.join(name);
    if dir.join("manifest.toml").exists() {
        return Ok(dir);
    }
    let (file, cams) = bench.policy();
    let mut cfg: PolicyConfig = load(root().join(format!("configs/policy/{file}.toml")))?;
    if cfg.cameras.len() < cams {
        bail!("{file} has {} cameras, {cams} asked", cfg.cameras.len());
    }
    cfg.cameras.truncate(cams);
    eprintln!("exporting {name} (random weights) to {}", dir.display());
    let device = Device::flex();
    device.seed(1);
    let model = FlowMatchActor::random(&cfg, ([-0.5, 0.0, 0.0], [0.5, 1.0, 0.6]), &device);
    export(&model, &cfg, flowactor_export::language::FALLBACK_TOKENS, &dir)?;
    Ok(dir)
}

struct Scene {
    rgb: Vec<u8>,
    depth: Vec<f32>,
    proprio: Vec<f32>,
    text: Vec<f32>,
}

fn scene(m: &Manifest) -> Scene {
    let [h, w] = m.image_size;
    Scene {
        rgb: (0..h * w * 3).map(|i| (i * 7 % 251) as u8).collect(),
        depth: (0..h * w).map(|i| 0.7 + 0.1 * ((i % w) as f32 / w as f32)).collect(),
        proprio: (0..m.nhist * m.nhand)
            .flat_map(|i| [0.1 * (i % 2) as f32, 0.5, 0.2, 0.0, 0.0, 0.0, 1.0, 1.0])
            .collect(),
        text: (0..m.text_tokens * 512).map(|i| ((i % 13) as f32 - 6.0) / 10.0).collect(),
    }
}

fn frames<'a>(m: &'a Manifest, s: &'a Scene) -> Vec<CameraFrame<'a>> {
    let [h, w] = m.image_size;
    m.cameras
        .iter()
        .map(|name| CameraFrame {
            name,
            width: w,
            height: h,
            rgb: &s.rgb,
            depth: Depth::F32Metres(&s.depth),
            intrinsics: [[158.0, 0.0, 127.5], [0.0, 158.0, 127.5], [0.0, 0.0, 1.0]],
            camera_to_world: [[1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.6], [0.0, 0.0, -1.0, 0.8], [0.0, 0.0, 0.0, 1.0]],
        })
        .collect()
}

struct Timed {
    total: Vec<f64>,
    encoder: Vec<f64>,
    denoise: Vec<f64>,
    pre: Vec<f64>,
    allocations: usize,
}

/// Times `steps` steps after three warm-up steps, counting the heap allocations of all of them,
/// from the policy's very first step on, and of one failing step (a NaN in the proprioception)
/// after them.
fn time_policy(policy: &mut Policy, obs: &Observation<'_>, steps: usize) -> Result<Timed> {
    let mut chunk = ActionChunk::for_policy(policy);
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    let mut t = Timed {
        total: Vec::with_capacity(steps),
        encoder: Vec::with_capacity(steps),
        denoise: Vec::with_capacity(steps),
        pre: Vec::with_capacity(steps),
        allocations: 0,
    };
    let mut nan = obs.proprioception.to_vec();
    nan[0] = f32::NAN;
    let failing = Observation { proprioception: &nan, ..*obs };
    let (res, allocations) = count(|| -> Result<()> {
        for _ in 0..3 {
            policy.step(obs, &mut chunk)?;
        }
        for _ in 0..steps {
            let r = policy.step(obs, &mut chunk)?;
            // Capacity was reserved: pushing allocates nothing.
            t.total.push(ms(r.total));
            t.encoder.push(ms(r.encoder));
            t.denoise.push(ms(r.denoise));
            t.pre.push(ms(r.preprocess));
        }
        if policy.step(&failing, &mut chunk).is_ok() {
            bail!("a step with a NaN in its proprioception succeeded");
        }
        Ok(())
    });
    res?;
    t.allocations = allocations;
    Ok(t)
}

struct Ort {
    version: String,
    total: Vec<f64>,
    encoder: Vec<f64>,
    denoise: Vec<f64>,
}

fn ort(dir: &Path, threads: usize, steps: usize) -> Result<Ort> {
    let script = root().join("export/bench/ort_step.py");
    let out = Command::new("python3")
        .arg(&script)
        .arg(dir)
        .args(["--threads", &threads.to_string(), "--steps", &steps.to_string(), "--warmup", "3"])
        .output()
        .with_context(|| format!("running {}", script.display()))?;
    if !out.status.success() {
        bail!("onnxruntime bench failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).context("onnxruntime bench output")?;
    let list = |k: &str| v[k].as_array().map(|a| a.iter().filter_map(|x| x.as_f64()).collect()).unwrap_or_default();
    Ok(Ort {
        version: v["version"].as_str().unwrap_or("?").to_string(),
        total: list("total"),
        encoder: list("encoder"),
        denoise: list("denoise"),
    })
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    println!(
        "machine: {cpu}, {} logical CPUs; kernel {:?}; threads {}",
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
        flowactor_runtime::KernelKind::detect(),
        cli.threads
    );
    let kinds: Vec<Option<flowactor_runtime::KernelKind>> =
        if cli.kernel.is_empty() { vec![None] } else { cli.kernel.iter().map(|&k| Some(k.into())).collect() };
    let weights: Vec<flowactor_runtime::WeightPrecision> = cli.weights.iter().map(|&w| w.into()).collect();
    let mut histograms: Vec<(String, Vec<f64>)> = Vec::new();
    for &bench in &cli.only {
        let name = bench.name();
        let dir = artifact(&cli.work, bench)?;
        let opts = RuntimeOptions { threads: cli.threads, ..Default::default() };
        // The native p50 of each kind, for the ratios against tract and onnxruntime.
        let mut natives: Vec<(String, f64)> = Vec::new();
        // Each kind with each precision it takes (int8 needs integer kernels).
        let variants: Vec<_> = kinds
            .iter()
            .flat_map(|k| weights.iter().map(move |w| (*k, *w)))
            .filter(|&(k, w)| {
                // A kind this CPU cannot run is left for loading to refuse by name.
                match flowactor_runtime::KernelKind::resolve(k) {
                    Ok(kind) if w.is_int8() && !kind.has_int8() => {
                        println!("({kind} {w}: not timed, {kind} has no integer kernels)");
                        false
                    }
                    _ => true,
                }
            })
            .collect();
        for &(kernel, weights) in &variants {
            let mut native = Policy::load(&dir, RuntimeOptions { kernel, weights, ..opts.clone() })?;
            let m = native.manifest().clone();
            let s = scene(&m);
            let f = frames(&m, &s);
            let obs = Observation { cameras: &f, proprioception: &s.proprio, instruction: &s.text };
            let t = time_policy(&mut native, &obs, cli.steps)?;
            let macs = native.macs_per_step().unwrap_or(0);
            let p50 = quantile(&t.total, 0.5);
            let kind_name = format!("{} {weights}", native.kernel().map_or("no native", |k| k.name()));
            let sizes = native.plan_sizes().unwrap_or_default();
            let wb = native.weight_bytes().unwrap_or_default();
            println!(
                "\n== {name}: {} cameras, {:.2} GFLOP per step, arenas {:.1} + {:.1} MB, weights {:.1} + {:.1} MB, {} + {} planned steps, {kind_name}",
                m.cameras.len(),
                2.0 * macs as f64 / 1e9,
                sizes[0].0 as f64 / 1e6,
                sizes[1].0 as f64 / 1e6,
                wb[0] as f64 / 1e6,
                wb[1] as f64 / 1e6,
                sizes[0].1,
                sizes[1].1,
            );
            println!(
                "native {:<13} p50 {:8.2} ms  p99 {:8.2} ms  (preprocess {:.2}, encoder {:.2}, {} denoising steps {:.2})  {:.1} GFLOP/s  {} allocations in {} steps (the first and a failing one included)",
                kind_name,
                p50,
                quantile(&t.total, 0.99),
                quantile(&t.pre, 0.5),
                quantile(&t.encoder, 0.5),
                m.denoising_steps,
                quantile(&t.denoise, 0.5),
                2.0 * macs as f64 / (p50 * 1e-3) / 1e9,
                t.allocations,
                cli.steps + 4
            );
            histograms.push((format!("{name} ({kind_name})"), t.total.clone()));
            natives.push((kind_name, p50));
            if cli.profile {
                native.set_profiling(true);
                let mut chunk = ActionChunk::for_policy(&native);
                for _ in 0..5 {
                    native.step(&obs, &mut chunk)?;
                }
                let rows = native.profile();
                let total: u64 = rows.iter().map(|r| r.nanos).sum();
                let mut by_kind: Vec<(String, u64, u64)> = Vec::new();
                for r in &rows {
                    let key = format!("{} {}", r.graph, r.kernel);
                    match by_kind.iter_mut().find(|(k, _, _)| *k == key) {
                        Some(e) => {
                            e.1 += r.nanos;
                            e.2 += r.macs;
                        }
                        None => by_kind.push((key, r.nanos, r.macs)),
                    }
                }
                by_kind.sort_by_key(|k| std::cmp::Reverse(k.1));
                let gflops = |macs: u64, ns: u64| {
                    if macs == 0 {
                        String::new()
                    } else {
                        format!("{:6.1} GFLOP/s", 2.0 * macs as f64 / ns.max(1) as f64)
                    }
                };
                println!("profile (5 steps): by kernel");
                for (k, ns, macs) in by_kind.iter().take(14) {
                    println!(
                        "  {k:<26} {:7.2} ms/step  {:5.1}%  {}",
                        *ns as f64 / 5e6,
                        100.0 * *ns as f64 / total.max(1) as f64,
                        gflops(*macs, *ns)
                    );
                }
                println!("profile: slowest nodes");
                for r in rows.iter().take(cli.top) {
                    println!(
                        "  {:<8} {:<60} {:<13} {:7.3} ms/step  {}",
                        r.graph,
                        r.node,
                        r.kernel,
                        r.nanos as f64 / 5e6,
                        gflops(r.macs, r.nanos)
                    );
                }
                native.set_profiling(false);
            }
        }
        let mut tract = Policy::load(&dir, RuntimeOptions { engine: Engine::Tract, ..opts })?;
        let m = tract.manifest().clone();
        let s = scene(&m);
        let f = frames(&m, &s);
        let obs = Observation { cameras: &f, proprioception: &s.proprio, instruction: &s.text };
        let tt = time_policy(&mut tract, &obs, cli.baseline_steps)?;
        let tp50 = quantile(&tt.total, 0.5);
        println!(
            "tract                p50 {:8.2} ms  p99 {:8.2} ms  (encoder {:.2}, denoise {:.2})  {:.1} allocations/step  -> native is {}",
            tp50,
            quantile(&tt.total, 0.99),
            quantile(&tt.encoder, 0.5),
            quantile(&tt.denoise, 0.5),
            tt.allocations as f64 / (cli.baseline_steps + 4) as f64,
            ratios(&natives, tp50)
        );
        drop(tract);
        if !cli.no_ort && cli.alternate > 0 {
            alternate(&dir, &opts, &variants, cli.alternate, cli.baseline_steps)?;
        }
        if !cli.no_ort {
            match ort(&dir, cli.threads, cli.baseline_steps) {
                Ok(o) => {
                    let op50 = quantile(&o.total, 0.5);
                    println!(
                        "onnxrt               p50 {:8.2} ms  p99 {:8.2} ms  (encoder {:.2}, denoise {:.2})  onnxruntime {}  -> native is {}",
                        op50,
                        quantile(&o.total, 0.99),
                        quantile(&o.encoder, 0.5),
                        quantile(&o.denoise, 0.5),
                        o.version,
                        ratios(&natives, op50)
                    );
                }
                Err(e) => println!("onnxrt   not measured: {e:#}"),
            }
        }
    }
    plot(&cli.plot, &histograms)?;
    println!("\nlatency histogram: {}", cli.plot.display());
    Ok(())
}

/// `rounds` rounds of `steps` steps on each native variant, then `steps` on onnxruntime: each
/// round's ratios and their median.
fn alternate(
    dir: &Path,
    opts: &RuntimeOptions,
    variants: &[(Option<flowactor_runtime::KernelKind>, flowactor_runtime::WeightPrecision)],
    rounds: usize,
    steps: usize,
) -> Result<()> {
    let mut natives = Vec::new();
    for &(kernel, weights) in variants {
        let p = Policy::load(dir, RuntimeOptions { kernel, weights, ..opts.clone() })?;
        natives.push((format!("{} {weights}", p.kernel().map_or("no native", |k| k.name())), p));
    }
    let m = natives[0].1.manifest().clone();
    let s = scene(&m);
    let f = frames(&m, &s);
    let obs = Observation { cameras: &f, proprioception: &s.proprio, instruction: &s.text };
    let mut ratios: Vec<Vec<f64>> = vec![Vec::new(); natives.len()];
    for round in 0..rounds {
        let mut line = String::new();
        let mut p50s = Vec::new();
        for (label, p) in &mut natives {
            let p50 = quantile(&time_policy(p, &obs, steps)?.total, 0.5);
            line += &format!("native {label} {p50:.2} ms, ");
            p50s.push(p50);
        }
        let op50 = quantile(&ort(dir, opts.threads, steps)?.total, 0.5);
        for (r, p50) in ratios.iter_mut().zip(&p50s) {
            r.push(op50 / p50);
        }
        let each: Vec<String> = p50s.iter().map(|p| format!("{:.2}x", op50 / p)).collect();
        println!("alternated round {}: {line}onnxruntime {op50:.2} ms -> {}", round + 1, each.join(", "));
    }
    for ((label, _), r) in natives.iter().zip(&ratios) {
        println!(
            "alternated: native {label} is {:.2}x faster than onnxruntime (median of {rounds} rounds, {:.2}x to {:.2}x)",
            quantile(r, 0.5),
            quantile(r, 0.0),
            quantile(r, 1.0)
        );
    }
    Ok(())
}

/// "1.51x faster (avx2), 0.40x (portable)": how much faster each native kind is than a baseline's p50.
fn ratios(natives: &[(String, f64)], baseline: f64) -> String {
    natives.iter().map(|(k, p50)| format!("{:.2}x faster ({k})", baseline / p50)).collect::<Vec<_>>().join(", ")
}

fn plot(path: &Path, series: &[(String, Vec<f64>)]) -> Result<()> {
    if !flowactor_export::train::log::font() {
        println!("no DejaVu Sans font found: histogram not drawn");
        return Ok(());
    }
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d)?;
    }
    let root = BitMapBackend::new(path, (900, 300 * series.len().max(1) as u32)).into_drawing_area();
    root.fill(&WHITE)?;
    let areas = root.split_evenly((series.len().max(1), 1));
    for ((name, v), area) in series.iter().zip(areas) {
        let (lo, hi) = (quantile(v, 0.0), quantile(v, 1.0));
        let bins = 40usize;
        let width = ((hi - lo) / bins as f64).max(1e-3);
        let mut counts = vec![0u32; bins];
        for x in v {
            counts[(((x - lo) / width) as usize).min(bins - 1)] += 1;
        }
        let top = counts.iter().copied().max().unwrap_or(1);
        let mut chart = ChartBuilder::on(&area)
            .caption(
                format!(
                    "{name}: native step latency (p50 {:.1} ms, p99 {:.1} ms)",
                    quantile(v, 0.5),
                    quantile(v, 0.99)
                ),
                ("sans-serif", 18),
            )
            .margin(10)
            .x_label_area_size(30)
            .y_label_area_size(40)
            .build_cartesian_2d(lo..lo + width * bins as f64, 0u32..top + 1)?;
        chart.configure_mesh().x_desc("ms").y_desc("steps").draw()?;
        chart.draw_series(counts.iter().enumerate().map(|(i, &c)| {
            let x0 = lo + i as f64 * width;
            Rectangle::new([(x0, 0), (x0 + width, c)], BLUE.mix(0.6).filled())
        }))?;
    }
    root.present()?;
    Ok(())
}
