//! The native engine: each ONNX graph of an artifact compiled into a static plan and run over
//! one arena allocated at load, on a persistent thread pool.
//!
//! What it is for: the control step on the robot, deterministic and without heap allocation.
//! What it must never do: allocate, lock or panic in [`NativeGraph::run`]; every shape, offset
//! and operator was checked when the plan was built.
//!
//! Inside, three rooms whose imports point one way, `plan` -> `ops` -> `linalg`:
//! - [`plan`] drafts the graph (each node lowered by its op, the fused chains the ops declare)
//!   and places its values in one arena;
//! - [`ops`], one file per op: its step, its lowering, how it runs; beside them what lowerings
//!   share with the planner (the values drafted so far, fusion, who reads each graph value);
//! - [`linalg`], the numerical kernels the steps run, knowing nothing of graphs: the products,
//!   their panels and int8 tiles, the attention heads and Winograd transforms, the loops several
//!   ops share, each compiled per instruction set, and the thread pool.

pub(crate) mod linalg;
pub(crate) mod ops;
pub(crate) mod plan;

use std::sync::Arc;

pub use linalg::isa::{KERNEL_ENV, KernelError, KernelKind};
pub use linalg::panel::{UnknownPrecision, WeightPrecision};
pub use plan::PlanError;

use linalg::aligned::Aligned;
use linalg::gemm::Scratch;
use linalg::pool::Pool;
use ops::{Ctx, Loc};
use plan::Plan;

/// One ONNX graph compiled into the native plan on its own, outside a policy artifact: what
/// training uses to run the frozen CLIP trunk (a pure function of the image) at the plan's speed
/// instead of the training framework's.
#[derive(Debug)]
pub struct StaticGraph {
    graph: NativeGraph,
}

impl StaticGraph {
    /// Plans `model` for `inputs` (name and shape, in the graph's input order) on a pool of
    /// `threads` (the caller counts as one).
    pub fn new(
        model: &tract_onnx::pb::ModelProto,
        inputs: &[(String, Vec<usize>)],
        threads: usize,
    ) -> Result<Self, PlanError> {
        let kind = KernelKind::resolve(None).map_err(|e| PlanError::Graph(e.to_string()))?;
        let threads = Threads::new(threads, false, kind, WeightPrecision::F32)
            .map_err(|e| PlanError::Graph(format!("thread pool: {e}")))?;
        Ok(Self { graph: NativeGraph::new(model, inputs, &[], threads)? })
    }

    /// Input `i`, to fill before [`Self::run`].
    pub fn input_mut(&mut self, i: usize) -> &mut [f32] {
        self.graph.input_mut(i)
    }

    /// Runs the graph; allocates nothing.
    pub fn run(&mut self) -> Result<(), GraphRunError> {
        self.graph.run()
    }

    /// Output `i` of the last run.
    pub fn output(&self, i: usize) -> &[f32] {
        self.graph.output(i)
    }
}

/// The pool and packing buffers that every graph of one policy shares.
#[derive(Debug)]
pub(crate) struct Threads {
    pool: Pool,
    scratch: Scratch,
    kind: KernelKind,
    /// How the plans on these threads store their packed weights.
    weights: WeightPrecision,
}

impl Threads {
    /// `kind` must be one this CPU runs ([`KernelKind::resolve`] checks it): its code is compiled
    /// for instructions the CPU may not have.
    pub(crate) fn new(
        threads: usize,
        pin_workers: bool,
        kind: KernelKind,
        weights: WeightPrecision,
    ) -> std::io::Result<Arc<Self>> {
        debug_assert!(kind.supported(), "kernel kind {kind} on a CPU without its features");
        let pool = Pool::new(threads, pin_workers)?;
        let scratch = Scratch::new(pool.threads());
        Ok(Arc::new(Self { pool, scratch, kind, weights }))
    }

    pub(crate) fn kind(&self) -> KernelKind {
        self.kind
    }

    pub(crate) fn count(&self) -> usize {
        self.pool.threads()
    }
}

/// A value read outside its range at run time (only Gather can, with indices from the data).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("node `{node}`: index {index} outside an axis of {len}")]
pub struct GraphRunError {
    /// The node's name, shared with the plan: building the error allocates nothing.
    pub node: std::sync::Arc<str>,
    pub index: i64,
    pub len: usize,
}

/// One compiled graph with its arena.
#[derive(Debug)]
pub(crate) struct NativeGraph {
    plan: Plan,
    arena: Aligned,
    index: Vec<i64>,
    threads: Arc<Threads>,
    /// Accumulated nanoseconds and runs per step, when profiling (allocated when switched on,
    /// never in `run`).
    profile: Option<(Vec<u64>, Vec<u64>)>,
    /// See [`Self::weight_bytes`].
    weight_bytes: usize,
}

impl NativeGraph {
    /// Plans `model` for `inputs` (name, shape) with the kernels of `threads`; `varying` names
    /// the inputs that change between a run and a [`Self::run_again`].
    pub(crate) fn new(
        model: &tract_onnx::pb::ModelProto,
        inputs: &[(String, Vec<usize>)],
        varying: &[&str],
        threads: Arc<Threads>,
    ) -> Result<Self, PlanError> {
        let mut plan = plan::compile(model, inputs, varying, threads.kind(), threads.count(), threads.weights)?;
        let mut weight_bytes = 0;
        for (_, step) in &mut plan.steps {
            step.weights(&mut |w| {
                if threads.weights == WeightPrecision::F16 {
                    w.store_f16();
                }
                weight_bytes += w.bytes();
            });
            weight_bytes += step.int8_bytes();
        }
        let arena = Aligned::zeroed(plan.arena_len);
        let index = vec![0i64; plan.index_len];
        Ok(Self { plan, arena, index, threads, profile: None, weight_bytes })
    }

    /// Bytes of the weights as stored (f32, f16, or int8 for the convolutions an int8 plan runs in
    /// integers).
    pub(crate) fn weight_bytes(&self) -> usize {
        self.weight_bytes
    }

    /// Bytes of the arena (activations and temporaries).
    pub(crate) fn arena_bytes(&self) -> usize {
        self.plan.arena_len * 4 + self.plan.index_len * 8
    }

    pub(crate) fn macs(&self) -> u64 {
        self.plan.macs()
    }

    pub(crate) fn steps(&self) -> usize {
        self.plan.steps.len()
    }

    /// The compiled plan as text ([`plan::Plan::describe`]).
    pub(crate) fn describe(&self) -> String {
        self.plan.describe()
    }

    /// The plan as drafted, over value ids ([`plan::Plan::describe_draft`]).
    pub(crate) fn describe_draft(&self) -> String {
        self.plan.describe_draft()
    }

    /// The arena slice of input `i`, to be filled before [`Self::run`].
    pub(crate) fn input_mut(&mut self, i: usize) -> &mut [f32] {
        let (_, loc, len) = self.plan.inputs[i];
        match loc {
            Loc::Arena(off) => {
                let ptr = self.arena.as_mut_ptr();
                // SAFETY: inputs are placed in the arena with `len` values and live for the run.
                unsafe { std::slice::from_raw_parts_mut(ptr.add(off), len) }
            }
            _ => &mut [],
        }
    }

    /// Output `i` after [`Self::run`].
    pub(crate) fn output(&self, i: usize) -> &[f32] {
        let (_, loc, len) = self.plan.outputs[i];
        match loc {
            Loc::Arena(off) => &self.arena.as_slice()[off..off + len],
            Loc::Const(c) => &self.plan.consts[c][..len],
            Loc::Index(_) | Loc::Value(_) => &[],
        }
    }

    /// Switches per-step timing on (or off, clearing it).
    pub(crate) fn set_profiling(&mut self, on: bool) {
        self.profile = on.then(|| (vec![0; self.plan.steps.len()], vec![0; self.plan.steps.len()]));
    }

    /// Time per planned step so far: (node name, step kind, nanoseconds, multiply-adds done).
    pub(crate) fn profile(&self) -> Vec<(String, &'static str, u64, u64)> {
        let Some((p, runs)) = &self.profile else { return Vec::new() };
        self.plan
            .steps
            .iter()
            .zip(p.iter().zip(runs))
            .map(|((name, step), (&ns, &runs))| (name.to_string(), step.kind(), ns, step.macs() * runs))
            .collect()
    }

    /// Runs every step. Allocates nothing.
    pub(crate) fn run(&mut self) -> Result<(), GraphRunError> {
        self.run_steps(false)
    }

    /// Runs again after only the `varying` inputs changed: the steps that read none of them
    /// kept their outputs from the last [`Self::run`] and are skipped (the denoiser's rotary
    /// encoding of the sampled scene tokens across the Euler loop). Allocates nothing.
    pub(crate) fn run_again(&mut self) -> Result<(), GraphRunError> {
        self.run_steps(true)
    }

    fn run_steps(&mut self, skip_invariant: bool) -> Result<(), GraphRunError> {
        let cx = Ctx::new(self.arena.as_mut_ptr(), self.index.as_mut_ptr(), &self.plan.consts, &self.threads);
        let mut clock = self.profile.as_ref().map(|_| std::time::Instant::now());
        for (i, (name, step)) in self.plan.steps.iter().enumerate() {
            if skip_invariant && self.plan.invariant[i] {
                continue;
            }
            // SAFETY: every location, extent and stride of the step was computed by the planner
            // from the graph's checked shapes for this arena, and no step's output overlaps its
            // inputs; the steps run one after the other.
            unsafe { step.run(&cx) }.map_err(|e| GraphRunError { node: name.clone(), index: e.index, len: e.len })?;
            if let (Some(t), Some((p, runs))) = (clock.as_mut(), self.profile.as_mut()) {
                let now = std::time::Instant::now();
                p[i] += (now - *t).as_nanos() as u64;
                runs[i] += 1;
                *t = now;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    /// Lines of the `.rs` files under `dir` (comments aside) that name a module `forbidden` lists
    /// as a path (`name::`), other than `std::ops` and `core::ops`.
    fn naming(dir: &Path, forbidden: &[&str], found: &mut Vec<String>) {
        let mut entries: Vec<_> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
        entries.sort();
        for path in entries {
            if path.is_dir() {
                naming(&path, forbidden, found);
                continue;
            }
            if path.extension().is_none_or(|e| e != "rs") {
                continue;
            }
            let text = std::fs::read_to_string(&path).unwrap();
            for (i, line) in text.lines().enumerate() {
                if line.trim_start().starts_with("//") {
                    continue;
                }
                for name in forbidden {
                    let pattern = format!("{name}::");
                    let named = line.match_indices(&pattern).any(|(at, _)| {
                        let before = &line[..at];
                        let word = before.chars().next_back().is_some_and(|c| c.is_alphanumeric() || c == '_');
                        !word && !before.ends_with("std::") && !before.ends_with("core::")
                    });
                    if named {
                        found.push(format!("{}:{}: {}", path.display(), i + 1, line.trim()));
                    }
                }
            }
        }
    }

    /// The engine's rooms import one way, plan -> ops -> linalg: the kernels know nothing of ops
    /// or plans, and no op reaches into the planner.
    #[test]
    fn imports_point_from_plan_to_ops_to_linalg_only() {
        let native = Path::new(env!("CARGO_MANIFEST_DIR")).join("src/native");
        let mut found = Vec::new();
        naming(&native.join("linalg"), &["ops", "plan"], &mut found);
        naming(&native.join("ops"), &["plan"], &mut found);
        assert!(found.is_empty(), "imports against the rooms' direction:\n{}", found.join("\n"));
    }
}
