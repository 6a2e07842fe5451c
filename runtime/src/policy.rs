//! The control step: `Policy::load` an artifact once, then `Policy::step` an observation into an
//! action chunk, with every buffer allocated at load.
//!
//! One step is: preprocessing (RGB to planar floats, depth to world points with the geometry
//! core, lifting to the token grid; the code training used), the encoder graph once, the Euler
//! loop over the denoiser graph from seeded noise, post-processing (un-normalised positions,
//! 6D rotation to quaternion xyzw, openness through the sigmoid).
//!
//! What it must never do: allocate on the successful path of `step` (the native engine), panic,
//! or return a chunk containing a non-finite number. A bad observation is a [`StepError`] naming
//! the camera or field.

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use half::f16;
use nalgebra::{Matrix3, Matrix4};

use crate::artifact::tract::TractGraph;
use crate::artifact::{Artifact, ArtifactError, GraphSpec, Manifest};
use crate::config::policy::TOKEN_STRIDE;
use crate::geometry::{
    DepthImage, DepthRange, GeometryError, InvalidDepth, PinholeCamera, Resample, lift_point_map, unproject,
};
use crate::native::{KernelError, KernelKind, NativeGraph, PlanError, Threads, WeightPrecision};
use crate::rng::Rng;

/// Which executor runs the graphs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Engine {
    /// The static plan (default): no allocation per step.
    #[default]
    Native,
    /// tract, the reference executor (allocates on every run).
    Tract,
    /// tract-cuda on an NVIDIA GPU (cargo feature `cuda`; not built by default).
    Cuda,
}

impl std::str::FromStr for Engine {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "native" => Ok(Self::Native),
            "tract" => Ok(Self::Tract),
            "cuda" => Ok(Self::Cuda),
            other => Err(format!("unknown engine `{other}` (native, tract, cuda)")),
        }
    }
}

/// How to load a policy.
#[derive(Debug, Clone)]
pub struct RuntimeOptions {
    pub engine: Engine,
    /// Threads for the native plan, the caller included.
    pub threads: usize,
    /// Seed of the denoising noise.
    pub seed: u64,
    /// With the native engine: run a graph the plan cannot compile on tract instead of failing.
    pub fallback_to_tract: bool,
    /// Depth accepted as valid; must match what the policy was trained with.
    pub depth_range: DepthRange,
    /// Where invalid depth pixels go; must match training too.
    pub invalid_depth: InvalidDepth,
    /// Pin the native plan's worker threads, one core each, to the process's allowed cores after
    /// the first (worker `i` to the `i`-th allowed core; the calling thread, which runs its share
    /// of every step, is the application's to pin, e.g. to the first). Linux only; elsewhere
    /// loading fails with a message saying so.
    pub pin_workers: bool,
    /// The native plan's kernels: `None` picks [`KernelKind::resolve`]'s default (the
    /// `FLOWACTOR_KERNEL` environment variable when set, else the best this CPU runs). Loading
    /// refuses a kind this CPU cannot run.
    pub kernel: Option<KernelKind>,
    /// How the native plan stores its packed weights: f32 (the default, the 1e-4 parity), f16
    /// (half their memory) or int8 (the 1x1 convolutions in 8-bit integers; refused on kinds
    /// without integer kernels, [`KernelKind::has_int8`]). docs/BENCHMARKS.md gives what each
    /// costs in trajectory error.
    pub weights: WeightPrecision,
}

impl Default for RuntimeOptions {
    fn default() -> Self {
        Self {
            engine: Engine::Native,
            threads: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
            seed: 0,
            fallback_to_tract: false,
            depth_range: DepthRange { near: 0.0, far: 2.0 },
            invalid_depth: InvalidDepth::FarPlane,
            pin_workers: false,
            kernel: None,
            weights: WeightPrecision::F32,
        }
    }
}

/// Depth as a camera delivers it.
#[derive(Debug, Clone, Copy)]
pub enum Depth<'a> {
    F32Metres(&'a [f32]),
    F16Metres(&'a [f16]),
    U16Millimetres(&'a [u16]),
}

/// One calibrated RGB-D frame, borrowed.
#[derive(Debug, Clone, Copy)]
pub struct CameraFrame<'a> {
    /// Must match the artifact's camera at this position.
    pub name: &'a str,
    pub width: usize,
    pub height: usize,
    /// rgb8, row-major, interleaved: `height * width * 3` bytes.
    pub rgb: &'a [u8],
    pub depth: Depth<'a>,
    /// Pinhole `K`, row-major.
    pub intrinsics: [[f32; 3]; 3],
    /// Camera pose in the world (policy) frame, row-major.
    pub camera_to_world: [[f32; 4]; 4],
}

/// What the policy sees at one step, borrowed from the caller.
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    /// One frame per artifact camera, in the artifact's order.
    pub cameras: &'a [CameraFrame<'a>],
    /// Proprioception: `nhist * nhand` poses, oldest first, each `xyz (m), quaternion xyzw,
    /// openness`.
    pub proprioception: &'a [f32],
    /// Instruction features `(text_tokens, 512)`.
    pub instruction: &'a [f32],
}

/// The predicted end-effector trajectory: `(horizon, hands)` poses of `xyz, quaternion xyzw,
/// openness`.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionChunk {
    horizon: usize,
    hands: usize,
    poses: Vec<f32>,
}

impl ActionChunk {
    /// A chunk sized for `policy`.
    pub fn for_policy(policy: &Policy) -> Self {
        let m = &policy.manifest;
        Self { horizon: m.horizon, hands: m.nhand, poses: vec![0.0; m.horizon * m.nhand * 8] }
    }

    pub fn horizon(&self) -> usize {
        self.horizon
    }

    pub fn hands(&self) -> usize {
        self.hands
    }

    /// Pose `t` of hand `hand`: xyz, quaternion xyzw, openness.
    pub fn pose(&self, t: usize, hand: usize) -> &[f32] {
        let i = (t * self.hands + hand) * 8;
        &self.poses[i..i + 8]
    }

    /// All poses, `(horizon, hands, 8)` row-major.
    pub fn as_slice(&self) -> &[f32] {
        &self.poses
    }
}

/// One planned node's share of the native plan's time (see [`Policy::profile`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeTime {
    /// `encoder` or `denoiser`.
    pub graph: &'static str,
    /// The ONNX node the step was planned from (the last node of a fused chain).
    pub node: String,
    /// The kernel that ran it (`conv`, `conv_winograd`, `attention`, `matmul`, ...).
    pub kernel: &'static str,
    /// Time spent in it since profiling was switched on.
    pub nanos: u64,
    /// Multiply-adds of the model it computed in that time (0 for memory-bound kernels).
    pub macs: u64,
}

/// Where one step's time went.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepReport {
    pub preprocess: Duration,
    pub encoder: Duration,
    pub denoise: Duration,
    pub postprocess: Duration,
    pub total: Duration,
    /// Depth pixels replaced as invalid, all cameras.
    pub invalid_depth_pixels: usize,
}

/// A camera's name in a [`StepError`]: shared with the loaded policy, so that building an error
/// on the step path allocates nothing.
pub type CameraName = std::sync::Arc<str>;

/// A name taken from the caller's observation into a [`StepError`]: its first
/// [`FOREIGN_NAME_BYTES`] bytes, held inline (no allocation).
pub type ForeignName = heapless::String<FOREIGN_NAME_BYTES>;

/// How much of a foreign name an error keeps.
pub const FOREIGN_NAME_BYTES: usize = 48;

/// Why a graph failed to run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EngineFailure {
    /// The native plan read an index outside its axis (holds no heap data).
    #[error(transparent)]
    Native(#[from] crate::native::GraphRunError),
    /// tract's error, as text (the tract engine allocates on every run anyway).
    #[error("{0}")]
    Tract(String),
}

/// Why a step produced no chunk. The policy state is unchanged and the next step may succeed.
///
/// On the native engine no variant holds data of its own on the heap: camera names are shared
/// with the policy ([`CameraName`]), names from the observation are kept inline
/// ([`ForeignName`]), and geometry errors carry static text, so a failing step allocates nothing
/// either.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum StepError {
    #[error("observation has {got} cameras, the policy was trained with {expected}")]
    CameraCount { expected: usize, got: usize },
    #[error("camera {index} is `{got}`, the policy expects `{expected}` there (cameras are in the artifact's order)")]
    CameraOrder { index: usize, expected: CameraName, got: ForeignName },
    #[error("camera `{camera}`: a {got_w}x{got_h} image cannot be taken to the policy's {want_w}x{want_h}: {reason}")]
    Resolution { camera: CameraName, want_w: usize, want_h: usize, got_w: usize, got_h: usize, reason: GeometryError },
    #[error("camera `{camera}`: {field} has {got} values, {expected} expected")]
    BufferSize { camera: CameraName, field: &'static str, expected: usize, got: usize },
    #[error("{field} has {got} values, {expected} expected")]
    Buffer { field: &'static str, expected: usize, got: usize },
    #[error("camera `{camera}`: calibration rejected: {reason}")]
    Calibration { camera: CameraName, reason: GeometryError },
    #[error("camera `{camera}`: no valid depth pixel (every pixel outside {near}..{far} m or not finite)")]
    NoValidDepth { camera: CameraName, near: f32, far: f32 },
    #[error("proprioception has {got} values, the policy needs {expected} ({nhist} history steps x {nhand} hands x 8)")]
    Proprioception { expected: usize, got: usize, nhist: usize, nhand: usize },
    #[error("{field} contains a non-finite value at index {index}")]
    NonFinite { field: &'static str, index: usize },
    #[error("instruction has {got} values, the policy needs {expected} (tokens x 512)")]
    Instruction { expected: usize, got: usize },
    #[error("the {graph} graph failed: {reason}")]
    Engine { graph: &'static str, reason: EngineFailure },
    #[error("the policy produced a non-finite {what}")]
    NonFiniteOutput { what: &'static str },
}

/// The first [`FOREIGN_NAME_BYTES`] bytes of `name`, cut at a character boundary.
fn foreign(name: &str) -> ForeignName {
    let mut out = ForeignName::new();
    for ch in name.chars() {
        if out.push(ch).is_err() {
            break;
        }
    }
    out
}

/// Why a policy could not be loaded.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LoadError {
    #[error(transparent)]
    Artifact(#[from] ArtifactError),
    #[error("{graph}: {source}")]
    Plan {
        graph: &'static str,
        #[source]
        source: PlanError,
    },
    #[error("the `cuda` engine needs flowactor-runtime built with the `cuda` cargo feature and an NVIDIA GPU")]
    CudaUnavailable,
    #[error("starting the thread pool: {0}")]
    Threads(#[from] std::io::Error),
    #[error(transparent)]
    Kernel(#[from] KernelError),
    #[error("artifact: {0}")]
    Layout(String),
}

/// One graph on one engine, addressed by input/output position.
#[derive(Debug)]
enum Graph {
    Native(Box<NativeGraph>),
    Tract { graph: Box<TractGraph>, inputs: Vec<Vec<f32>>, outputs: Vec<Vec<f32>>, names: Vec<String> },
}

impl Graph {
    #[allow(clippy::too_many_arguments)]
    fn load(
        graph: &'static str,
        artifact: &Artifact,
        spec: &GraphSpec,
        bytes: &[u8],
        varying: &[&str],
        threads: Option<&Arc<Threads>>,
        fallback: bool,
        cuda: bool,
    ) -> Result<Self, LoadError> {
        let path = artifact.dir.join(&spec.file);
        // tract parses, checks and optimises every graph first, whichever engine runs it (on the
        // GPU for the cuda engine).
        let tract = TractGraph::new_on(&path, bytes, spec, cuda)?;
        if let Some(threads) = threads {
            let proto: tract_onnx::pb::ModelProto = prost::Message::decode(bytes)
                .map_err(|e| LoadError::Layout(format!("{}: not an ONNX model: {e}", path.display())))?;
            let shapes: Vec<(String, Vec<usize>)> =
                spec.inputs.iter().map(|t| (t.name.clone(), t.shape.clone())).collect();
            match NativeGraph::new(&proto, &shapes, varying, threads.clone()) {
                Ok(g) => return Ok(Self::Native(Box::new(g))),
                Err(e) if !fallback => return Err(LoadError::Plan { graph, source: e }),
                Err(_) => {}
            }
        }
        Ok(Self::Tract {
            graph: Box::new(tract),
            inputs: spec.inputs.iter().map(|t| vec![0.0; t.len()]).collect(),
            outputs: spec.outputs.iter().map(|t| vec![0.0; t.len()]).collect(),
            names: spec.inputs.iter().map(|t| t.name.clone()).collect(),
        })
    }

    fn input(&mut self, i: usize) -> &mut [f32] {
        match self {
            Self::Native(g) => g.input_mut(i),
            Self::Tract { inputs, .. } => &mut inputs[i],
        }
    }

    fn output(&self, i: usize) -> &[f32] {
        match self {
            Self::Native(g) => g.output(i),
            Self::Tract { outputs, .. } => &outputs[i],
        }
    }

    /// Runs the graph; with `again`, only its inputs named varying at load changed since the last
    /// run (the native plan then skips what depends on none of them).
    fn run(&mut self, graph: &'static str, again: bool) -> Result<(), StepError> {
        match self {
            Self::Native(g) => {
                let r = if again { g.run_again() } else { g.run() };
                r.map_err(|e| StepError::Engine { graph, reason: EngineFailure::Native(e) })
            }
            Self::Tract { graph: g, inputs, outputs, names } => {
                let named: Vec<(&str, &[f32])> =
                    names.iter().map(|n| n.as_str()).zip(inputs.iter().map(|v| v.as_slice())).collect();
                let out = g
                    .run(&named)
                    .map_err(|reason| StepError::Engine { graph, reason: EngineFailure::Tract(reason) })?;
                for (dst, (_, v)) in outputs.iter_mut().zip(out) {
                    *dst = v;
                }
                Ok(())
            }
        }
    }
}

/// A loaded policy.
#[derive(Debug)]
pub struct Policy {
    manifest: Manifest,
    /// The artifact's instruction table, if it carries one.
    instructions: Option<crate::language::InstructionBank>,
    options: RuntimeOptions,
    encoder: Graph,
    denoiser: Graph,
    threads: Option<Arc<Threads>>,
    /// Encoder output index for each denoiser input past `x_t` and `t`.
    cache: Vec<(usize, usize)>,
    x_t: usize,
    t: usize,
    velocity: usize,
    open_logit: usize,
    enc_inputs: [usize; 4],
    noise: Rng,
    x: Vec<f32>,
    points: Vec<f32>,
    /// Per camera, the frame taken to the policy's image size (rgb8, depth in metres) when it
    /// arrives at another size.
    resampled: Vec<(Vec<u8>, Vec<f32>)>,
    /// The artifact's camera names, shared with the errors that name them.
    camera_names: Vec<CameraName>,
}

impl Policy {
    /// Opens and verifies the artifact in `dir` and prepares it for `options.engine`.
    pub fn load(dir: impl AsRef<Path>, options: RuntimeOptions) -> Result<Self, LoadError> {
        let artifact = Artifact::open(dir.as_ref())?;
        let threads = match options.engine {
            Engine::Native => {
                let kind = KernelKind::resolve(options.kernel)?;
                if options.weights.is_int8() && !kind.has_int8() {
                    return Err(KernelError::NoInt8(kind).into());
                }
                Some(Threads::new(options.threads, options.pin_workers, kind, options.weights)?)
            }
            Engine::Tract => None,
            Engine::Cuda if cfg!(feature = "cuda") => None,
            Engine::Cuda => return Err(LoadError::CudaUnavailable),
        };
        let g = &artifact.manifest.graphs;
        let (fb, gpu) = (options.fallback_to_tract, options.engine == Engine::Cuda);
        let t = threads.as_ref();
        let encoder = Graph::load("encoder", &artifact, &g.encoder, &artifact.encoder, &[], t, fb, gpu)?;
        // Only the trajectory and the time change across the Euler loop (see `denoise`).
        let denoiser = Graph::load("denoiser", &artifact, &g.denoiser, &artifact.denoiser, &["x_t", "t"], t, fb, gpu)?;
        let m = artifact.manifest.clone();
        let find = |list: &[crate::artifact::TensorSpec], name: &str| {
            list.iter().position(|t| t.name == name).ok_or_else(|| LoadError::Layout(format!("graph has no `{name}`")))
        };
        let (ei, eo, di, dout) = (&g.encoder.inputs, &g.encoder.outputs, &g.denoiser.inputs, &g.denoiser.outputs);
        let enc_inputs = [find(ei, "rgb")?, find(ei, "scene_xyz")?, find(ei, "text")?, find(ei, "proprio")?];
        let mut cache = Vec::new();
        for (i, t) in di.iter().enumerate() {
            if t.name != "x_t" && t.name != "t" {
                let o = find(eo, &t.name)?;
                if eo[o].shape != t.shape {
                    return Err(LoadError::Layout(format!(
                        "`{}` differs in shape between encoder and denoiser",
                        t.name
                    )));
                }
                cache.push((i, o));
            }
        }
        let [h, w] = m.image_size;
        Ok(Self {
            x_t: find(di, "x_t")?,
            t: find(di, "t")?,
            velocity: find(dout, "velocity")?,
            open_logit: find(dout, "open_logit")?,
            enc_inputs,
            cache,
            noise: Rng::new(options.seed),
            x: vec![0.0; m.horizon * m.nhand * 9],
            points: vec![0.0; 3 * h * w],
            resampled: vec![(vec![0; 3 * h * w], vec![0.0; h * w]); m.cameras.len()],
            camera_names: m.cameras.iter().map(|c| CameraName::from(c.as_str())).collect(),
            manifest: m,
            instructions: artifact.instructions,
            options,
            encoder,
            denoiser,
            threads,
        })
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The instruction features the artifact carries (what it was trained with), if any.
    pub fn instructions(&self) -> Option<&crate::language::InstructionBank> {
        self.instructions.as_ref()
    }

    /// Restarts the noise stream: the same seed and observation give a bit-identical chunk.
    pub fn reseed(&mut self, seed: u64) {
        self.noise = Rng::new(seed);
        self.options.seed = seed;
    }

    /// Which engine runs each graph (`native`, `tract` or `cuda`, after any fallback).
    pub fn engines(&self) -> [&'static str; 2] {
        // The cuda engine has no fallback: every graph it loads runs on the GPU.
        let on_tract = if self.options.engine == Engine::Cuda { "cuda" } else { "tract" };
        let e = |g: &Graph| if matches!(g, Graph::Native(_)) { "native" } else { on_tract };
        [e(&self.encoder), e(&self.denoiser)]
    }

    /// The native plan's kernel kind (`None` on tract or cuda).
    pub fn kernel(&self) -> Option<KernelKind> {
        self.threads.as_ref().map(|t| t.kind())
    }

    /// Threads of the native plan (0 on tract).
    pub fn threads(&self) -> usize {
        self.threads.as_ref().map(|t| t.count()).unwrap_or(0)
    }

    /// Multiply-adds of one step (encoder once, denoiser per denoising step), native engine only.
    pub fn macs_per_step(&self) -> Option<u64> {
        match (&self.encoder, &self.denoiser) {
            (Graph::Native(e), Graph::Native(d)) => Some(e.macs() + d.macs() * self.manifest.denoising_steps as u64),
            _ => None,
        }
    }

    /// The native plans of (encoder, denoiser) as text: sizes, where inputs and outputs live, and
    /// each step in run order with its kernel and multiply-adds; native engine only.
    pub fn describe(&self) -> Option<[String; 2]> {
        match (&self.encoder, &self.denoiser) {
            (Graph::Native(e), Graph::Native(d)) => Some([e.describe(), d.describe()]),
            _ => None,
        }
    }

    /// The native plans of (encoder, denoiser) as drafted, before arena placement: each step in
    /// run order with its kernel, multiply-adds and the values (ids and shapes) it writes, reads
    /// and uses while it runs; native engine only.
    pub fn describe_draft(&self) -> Option<[String; 2]> {
        match (&self.encoder, &self.denoiser) {
            (Graph::Native(e), Graph::Native(d)) => Some([e.describe_draft(), d.describe_draft()]),
            _ => None,
        }
    }

    /// Arena bytes and planned steps of (encoder, denoiser), native engine only.
    pub fn plan_sizes(&self) -> Option<[(usize, usize); 2]> {
        match (&self.encoder, &self.denoiser) {
            (Graph::Native(e), Graph::Native(d)) => Some([(e.arena_bytes(), e.steps()), (d.arena_bytes(), d.steps())]),
            _ => None,
        }
    }

    /// Bytes of the native plan's weights (encoder, denoiser), as stored: f32, or f16 or int8
    /// with [`RuntimeOptions::weights`].
    pub fn weight_bytes(&self) -> Option<[usize; 2]> {
        match (&self.encoder, &self.denoiser) {
            (Graph::Native(e), Graph::Native(d)) => Some([e.weight_bytes(), d.weight_bytes()]),
            _ => None,
        }
    }

    /// Switches per-kernel timing of the native plan on or off (off by default; it adds two clock
    /// reads per kernel).
    pub fn set_profiling(&mut self, on: bool) {
        for g in [&mut self.encoder, &mut self.denoiser] {
            if let Graph::Native(n) = g {
                n.set_profiling(on);
            }
        }
    }

    /// Where the native plan's time went since profiling was switched on, one row per planned
    /// node, slowest first.
    pub fn profile(&self) -> Vec<NodeTime> {
        let mut rows = Vec::new();
        for (graph, g) in [("encoder", &self.encoder), ("denoiser", &self.denoiser)] {
            if let Graph::Native(n) = g {
                rows.extend(n.profile().into_iter().map(|(node, kernel, nanos, macs)| NodeTime {
                    graph,
                    node,
                    kernel,
                    nanos,
                    macs,
                }));
            }
        }
        rows.sort_by_key(|r| std::cmp::Reverse(r.nanos));
        rows
    }

    /// Runs one control step into `chunk`.
    pub fn step(&mut self, obs: &Observation<'_>, chunk: &mut ActionChunk) -> Result<StepReport, StepError> {
        let start = Instant::now();
        let m = &self.manifest;
        if chunk.poses.len() != m.horizon * m.nhand * 8 {
            return Err(StepError::Buffer {
                field: "action chunk (make it with ActionChunk::for_policy)",
                expected: m.horizon * m.nhand * 8,
                got: chunk.poses.len(),
            });
        }
        let invalid = self.preprocess(obs)?;
        let t_pre = Instant::now();
        self.encode()?;
        let t_enc = Instant::now();
        self.noise.fill_normal(&mut self.x);
        self.denoise(|_, _| {})?;
        let t_den = Instant::now();
        self.write_poses(&mut chunk.poses)?;
        let end = Instant::now();
        Ok(StepReport {
            preprocess: t_pre - start,
            encoder: t_enc - t_pre,
            denoise: t_den - t_enc,
            postprocess: end - t_den,
            total: end - start,
            invalid_depth_pixels: invalid,
        })
    }

    /// The encoder graph, then its cache into the denoiser's inputs (once per control step: the
    /// cache does not change across denoising steps).
    fn encode(&mut self) -> Result<(), StepError> {
        self.encoder.run("encoder", false)?;
        for &(di, eo) in &self.cache {
            self.denoiser.input(di).copy_from_slice(self.encoder.output(eo));
        }
        Ok(())
    }

    /// The Euler loop from the state in `self.x`; `first` sees the first step's velocity and
    /// openness logit.
    fn denoise(&mut self, mut first: impl FnMut(&[f32], &[f32])) -> Result<(), StepError> {
        let steps = self.manifest.denoising_steps;
        for k in 0..steps {
            let t_now = (steps - k) as f32 / steps as f32;
            let t_next = (steps - k - 1) as f32 / steps as f32;
            self.denoiser.input(self.x_t).copy_from_slice(&self.x);
            self.denoiser.input(self.t)[0] = t_now;
            // After the first step only x_t and t have changed (the cache is the encoder's).
            self.denoiser.run("denoiser", k > 0)?;
            let v = self.denoiser.output(self.velocity);
            if k == 0 {
                first(v, self.denoiser.output(self.open_logit));
            }
            let dt = t_now - t_next;
            self.x.iter_mut().zip(v).for_each(|(a, b)| *a -= dt * b);
        }
        Ok(())
    }

    /// Post-processing of the final state into `(horizon, hands, 8)` poses; a non-finite value
    /// is an error, never a pose.
    fn write_poses(&self, out: &mut [f32]) -> Result<(), StepError> {
        let logits = self.denoiser.output(self.open_logit);
        let ws = &self.manifest.workspace;
        for ((state, dst), &logit) in self.x.chunks_exact(9).zip(out.chunks_exact_mut(8)).zip(logits) {
            if state.iter().any(|v| !v.is_finite()) || !logit.is_finite() {
                return Err(StepError::NonFiniteOutput { what: "trajectory" });
            }
            let pose =
                ws.pose(state, logit).map_err(|_| StepError::NonFiniteOutput { what: "rotation (degenerate 6D)" })?;
            dst.copy_from_slice(&pose);
        }
        Ok(())
    }

    fn preprocess(&mut self, obs: &Observation<'_>) -> Result<usize, StepError> {
        let text_len = self.encoder_len(2);
        let m = &self.manifest;
        let [h, w] = m.image_size;
        let px = h * w;
        if obs.cameras.len() != m.cameras.len() {
            return Err(StepError::CameraCount { expected: m.cameras.len(), got: obs.cameras.len() });
        }
        let want = m.nhist * m.nhand * 8;
        if obs.proprioception.len() != want {
            return Err(StepError::Proprioception {
                expected: want,
                got: obs.proprioception.len(),
                nhist: m.nhist,
                nhand: m.nhand,
            });
        }
        if let Some(i) = obs.proprioception.iter().position(|v| !v.is_finite()) {
            return Err(StepError::NonFinite { field: "proprioception", index: i });
        }
        if obs.instruction.len() != text_len {
            return Err(StepError::Instruction { expected: text_len, got: obs.instruction.len() });
        }
        if let Some(i) = obs.instruction.iter().position(|v| !v.is_finite()) {
            return Err(StepError::NonFinite { field: "instruction", index: i });
        }
        // Check every camera before writing anything, so a bad frame leaves the inputs as they were.
        let mut cams = [None; 8];
        for (c, frame) in obs.cameras.iter().enumerate() {
            let named = || self.camera_names[c].clone();
            if frame.name != &*self.camera_names[c] {
                return Err(StepError::CameraOrder { index: c, expected: named(), got: foreign(frame.name) });
            }
            let (fw, fh) = (frame.width, frame.height);
            if frame.rgb.len() != 3 * fw * fh {
                return Err(StepError::BufferSize {
                    camera: named(),
                    field: "rgb",
                    expected: 3 * fw * fh,
                    got: frame.rgb.len(),
                });
            }
            let dlen = match frame.depth {
                Depth::F32Metres(d) => d.len(),
                Depth::F16Metres(d) => d.len(),
                Depth::U16Millimetres(d) => d.len(),
            };
            if dlen != fw * fh {
                return Err(StepError::BufferSize { camera: named(), field: "depth", expected: fw * fh, got: dlen });
            }
            // A frame of another size: the centred crop of the policy's aspect, scaled to its
            // size, with the intrinsics that go with it (what training applied to its frames).
            let resample = Resample::centred([fw, fh], [w, h]).map_err(|err| StepError::Resolution {
                camera: named(),
                want_w: w,
                want_h: h,
                got_w: fw,
                got_h: fh,
                reason: err,
            })?;
            let intrinsics =
                if resample.is_identity() { frame.intrinsics } else { resample.intrinsics(frame.intrinsics) };
            let k = Matrix3::from_fn(|r, col| intrinsics[r][col]);
            let e = Matrix4::from_fn(|r, col| frame.camera_to_world[r][col]);
            let cam = PinholeCamera::new(w, h, &k, &e)
                .map_err(|err| StepError::Calibration { camera: named(), reason: err })?;
            if c < cams.len() {
                cams[c] = Some((cam, (!resample.is_identity()).then_some(resample)));
            }
        }
        let range = self.options.depth_range;
        let mut invalid = 0usize;
        for (c, frame) in obs.cameras.iter().enumerate() {
            let Some((cam, resample)) = cams.get(c).copied().flatten() else {
                return Err(StepError::CameraCount { expected: cams.len(), got: obs.cameras.len() });
            };
            let depth = match frame.depth {
                Depth::F32Metres(d) => DepthImage::F32Metres(d),
                Depth::F16Metres(d) => DepthImage::F16Metres(d),
                Depth::U16Millimetres(d) => DepthImage::U16Millimetres(d),
            };
            let (depth, colour) = match (resample, self.resampled.get_mut(c)) {
                (Some(r), Some((rgb, d))) => {
                    let reason = |err: GeometryError| StepError::Calibration {
                        camera: self.camera_names[c].clone(),
                        reason: err,
                    };
                    r.rgb(frame.rgb, rgb).map_err(reason)?;
                    r.depth(depth, d).map_err(reason)?;
                    (DepthImage::F32Metres(&d[..]), &rgb[..])
                }
                _ => (depth, frame.rgb),
            };
            let stats = unproject(&cam, depth, range, self.options.invalid_depth, &mut self.points)
                .map_err(|err| StepError::Calibration { camera: self.camera_names[c].clone(), reason: err })?;
            if stats.valid == 0 {
                return Err(StepError::NoValidDepth {
                    camera: self.camera_names[c].clone(),
                    near: range.near,
                    far: range.far,
                });
            }
            invalid += stats.invalid;
            let tokens = (h / TOKEN_STRIDE) * (w / TOKEN_STRIDE);
            let xyz = &mut self.encoder.input(self.enc_inputs[1])[c * tokens * 3..(c + 1) * tokens * 3];
            lift_point_map(&self.points, h, w, TOKEN_STRIDE, xyz)
                .map_err(|err| StepError::Calibration { camera: self.camera_names[c].clone(), reason: err })?;
            let rgb = &mut self.encoder.input(self.enc_inputs[0])[c * 3 * px..(c + 1) * 3 * px];
            let (r, rest) = rgb.split_at_mut(px);
            let (g, b) = rest.split_at_mut(px);
            for (i, p) in colour.chunks_exact(3).enumerate() {
                r[i] = f32::from(p[0]) / 255.0;
                g[i] = f32::from(p[1]) / 255.0;
                b[i] = f32::from(p[2]) / 255.0;
            }
        }
        self.encoder.input(self.enc_inputs[2]).copy_from_slice(obs.instruction);
        self.encoder.input(self.enc_inputs[3]).copy_from_slice(obs.proprioception);
        Ok(invalid)
    }

    fn encoder_len(&mut self, which: usize) -> usize {
        self.encoder.input(self.enc_inputs[which]).len()
    }

    /// Runs the encoder and a fixed-noise Euler loop on raw graph inputs (already preprocessed),
    /// as [`crate::artifact::tract::TractPolicy::rollout`] does, for parity checks. Allocates.
    #[doc(hidden)]
    pub fn rollout_raw(
        &mut self,
        rgb: &[f32],
        scene_xyz: &[f32],
        text: &[f32],
        proprio: &[f32],
        noise: &[f32],
    ) -> Result<crate::artifact::tract::Rollout, StepError> {
        for (i, v) in [rgb, scene_xyz, text, proprio].into_iter().enumerate() {
            let dst = self.encoder.input(self.enc_inputs[i]);
            if dst.len() != v.len() {
                return Err(StepError::Buffer { field: "graph input", expected: dst.len(), got: v.len() });
            }
            dst.copy_from_slice(v);
        }
        self.encode()?;
        let cache = self
            .manifest
            .graphs
            .encoder
            .outputs
            .iter()
            .enumerate()
            .map(|(i, t)| (t.name.clone(), self.encoder.output(i).to_vec()))
            .collect();
        if noise.len() != self.x.len() {
            return Err(StepError::Buffer { field: "noise", expected: self.x.len(), got: noise.len() });
        }
        self.x.copy_from_slice(noise);
        let (mut first_velocity, mut first_open_logit) = (Vec::new(), Vec::new());
        self.denoise(|v, l| {
            first_velocity = v.to_vec();
            first_open_logit = l.to_vec();
        })?;
        let mut trajectory = vec![0.0; self.x.len() / 9 * 8];
        self.write_poses(&mut trajectory)?;
        Ok(crate::artifact::tract::Rollout { cache, first_velocity, first_open_logit, trajectory })
    }
}
