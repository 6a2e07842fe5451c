//! The native engine: each ONNX graph of an artifact compiled into a static plan (see [`plan`])
//! and run over one arena allocated at load, on a persistent thread pool.
//!
//! What it is for: the control step on the robot, deterministic and without heap allocation.
//! What it must never do: allocate, lock or panic in [`NativeGraph::run`]; every shape, offset
//! and operator was checked when the plan was built.

pub(crate) mod attention;
pub(crate) mod chains;
pub(crate) mod gemm;
pub(crate) mod kernels;
pub(crate) mod nearest;
pub(crate) mod plan;
pub(crate) mod pool;
pub(crate) mod rotary;
#[cfg(test)]
pub(crate) mod test_values;
pub(crate) mod winograd;

use std::sync::Arc;

pub use gemm::{KERNEL_ENV, KernelError, KernelKind};
pub use plan::PlanError;

use gemm::{Aligned, Epilogue, Scratch, SendPtr, gemm};
use plan::{Loc, Plan, Step, operand};
use pool::Pool;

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
        let threads = Threads::new(threads, false, kind).map_err(|e| PlanError::Graph(format!("thread pool: {e}")))?;
        Ok(Self { graph: NativeGraph::new(model, inputs, &[], threads)? })
    }

    /// Input `i`, to fill before [`Self::run`].
    pub fn input_mut(&mut self, i: usize) -> &mut [f32] {
        self.graph.input_mut(i)
    }

    /// Runs the graph; allocates nothing.
    pub fn run(&mut self) -> Result<(), RunError> {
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
}

impl Threads {
    /// `kind` must be one this CPU runs ([`KernelKind::resolve`] checks it): its code is compiled
    /// for instructions the CPU may not have.
    pub(crate) fn new(threads: usize, pin_workers: bool, kind: KernelKind) -> std::io::Result<Arc<Self>> {
        debug_assert!(kind.supported(), "kernel kind {kind} on a CPU without its features");
        let pool = Pool::new(threads, pin_workers)?;
        let scratch = Scratch::new(pool.threads());
        Ok(Arc::new(Self { pool, scratch, kind }))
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
pub struct RunError {
    pub node: String,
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
        let plan = plan::compile(model, inputs, varying, threads.kind(), threads.count())?;
        let arena = Aligned::zeroed(plan.arena_len);
        let index = vec![0i64; plan.index_len];
        Ok(Self { plan, arena, index, threads, profile: None })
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
            Loc::Index(_) => &[],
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
            .map(|((name, step), (&ns, &runs))| (name.clone(), step.kind(), ns, step.macs() * runs))
            .collect()
    }

    /// Runs every step. Allocates nothing.
    pub(crate) fn run(&mut self) -> Result<(), RunError> {
        self.run_steps(false)
    }

    /// Runs again after only the `varying` inputs changed: the steps that read none of them
    /// kept their outputs from the last [`Self::run`] and are skipped (the denoiser's rotary
    /// encoding of the sampled scene tokens across the Euler loop). Allocates nothing.
    pub(crate) fn run_again(&mut self) -> Result<(), RunError> {
        self.run_steps(true)
    }

    fn run_steps(&mut self, skip_invariant: bool) -> Result<(), RunError> {
        let arena = self.arena.as_mut_ptr();
        let index = self.index.as_mut_ptr();
        let consts = &self.plan.consts;
        let th = &*self.threads;
        let r = |l: Loc| -> *const f32 {
            match l {
                // SAFETY: offsets were planned inside the arena.
                Loc::Arena(o) => unsafe { arena.add(o) as *const f32 },
                Loc::Const(c) => consts[c].as_ptr(),
                Loc::Index(_) => std::ptr::null(),
            }
        };
        let w = |l: Loc| r(l) as *mut f32;
        let ix = |l: Loc| -> *mut i64 {
            match l {
                // SAFETY: planned inside the index arena.
                Loc::Index(o) => unsafe { index.add(o) },
                _ => std::ptr::null_mut(),
            }
        };
        let mut clock = self.profile.as_ref().map(|_| std::time::Instant::now());
        for (i, (name, step)) in self.plan.steps.iter().enumerate() {
            if skip_invariant && self.plan.invariant[i] {
                continue;
            }
            // SAFETY (whole match): every location, extent and stride below was computed by the
            // planner from the graph's checked shapes, and no step's output overlaps its inputs.
            unsafe {
                match step {
                    Step::MatMul { m, n, k, a, b, c, batch, strides, col_bias, residual, relu, groups } => {
                        let ep = Epilogue {
                            col_bias: col_bias.map(r),
                            residual: residual.map(|l| (r(l), *n)),
                            relu: *relu,
                            groups: groups.as_ref().map(|(width, cols, outs)| {
                                let mut dsts = [std::ptr::null_mut(); gemm::MAX_GROUPS];
                                for (d, &o) in dsts.iter_mut().zip(outs) {
                                    *d = w(o);
                                }
                                gemm::Groups { width: *width, cols: *cols, dsts }
                            }),
                            ..Default::default()
                        };
                        let count = batch.iter().product::<usize>();
                        let bases = Bases([
                            matches!(a, plan::MatOperand::Strided { .. })
                                .then(|| r(a.loc()))
                                .unwrap_or(std::ptr::null()),
                            matches!(b, plan::MatOperand::Strided { .. })
                                .then(|| r(b.loc()))
                                .unwrap_or(std::ptr::null()),
                            r(*c),
                        ]);
                        let one = |bi: usize, on: Option<usize>| {
                            let idx = [
                                bi / (batch[1] * batch[2] * batch[3]),
                                bi / (batch[2] * batch[3]) % batch[1],
                                bi / batch[3] % batch[2],
                                bi % batch[3],
                            ];
                            let at = |s: &[isize; 4]| (0..4).map(|d| idx[d] as isize * s[d]).sum::<isize>();
                            let base = bases.get();
                            // Batch offsets from the planned strides of each operand (the outer SAFETY).
                            gemm(
                                th.kind,
                                *m,
                                *n,
                                *k,
                                operand(a, base[0], at(&strides[0])),
                                operand(b, base[1], at(&strides[1])),
                                (base[2] as *mut f32).offset(at(&strides[2])),
                                *n,
                                &ep,
                                &th.pool,
                                &th.scratch,
                                on,
                            )
                        };
                        if count >= th.pool.threads() && th.pool.threads() > 1 {
                            // Attention heads: one product per task, each on one thread.
                            let one = &one;
                            th.pool.run(count, &move |bi, t| one(bi, Some(t)));
                        } else {
                            (0..count).for_each(|bi| one(bi, None));
                        }
                    }
                    Step::Conv { shape, batch, cout, weights, bias, relu, x, out, direct, residual } => {
                        let residual = residual.map(r);
                        conv(th, shape, *batch, *cout, weights, *bias, residual, *relu, r(*x), w(*out), *direct, &r);
                    }
                    Step::Winograd { conv, batch, bias, relu, x, out, transformed, products, residual } => {
                        winograd(
                            th,
                            conv,
                            *batch,
                            bias.map(r),
                            residual.map(r),
                            *relu,
                            r(*x),
                            w(*out),
                            w(*transformed),
                            w(*products),
                        );
                    }
                    Step::Binary { k, a, b, out } => {
                        let bases = Bases([r(*a), r(*b), r(*out)]);
                        spread(th, k.len(), &|p, parts| {
                            let [a, b, o] = bases.get();
                            if let Some((k, off)) = k.part(p, parts) {
                                // Parts write disjoint outer slices (the outer SAFETY).
                                k.run(a.offset(off[0]), b.offset(off[1]), (o as *mut f32).offset(off[2]));
                            }
                        });
                    }
                    Step::Unary { op, x, out, len } => {
                        let bases = Bases([r(*x), r(*out), std::ptr::null()]);
                        spread(th, *len, &|p, parts| {
                            let [x, o, _] = bases.get();
                            let (n, lo) = kernels::outer_part(*len, p, parts);
                            // Disjoint element ranges (the outer SAFETY).
                            kernels::unary(*op, x.add(lo), (o as *mut f32).add(lo), n);
                        });
                    }
                    Step::Softmax { x, out, rows, cols } => {
                        let bases = Bases([r(*x), r(*out), std::ptr::null()]);
                        spread(th, rows * cols, &|p, parts| {
                            let [x, o, _] = bases.get();
                            let (n, lo) = kernels::outer_part(*rows, p, parts);
                            // Disjoint rows (the outer SAFETY).
                            kernels::softmax(th.kind, x.add(lo * cols), (o as *mut f32).add(lo * cols), n, *cols);
                        });
                    }
                    Step::LayerNorm { x, out, rows, cols, scale, bias, eps } => {
                        let bases = Bases([r(*x), r(*out), std::ptr::null()]);
                        let (scale, bias) = (Bases([r(*scale), r(*bias), std::ptr::null()]), *eps);
                        spread(th, rows * cols, &|p, parts| {
                            let ([x, o, _], [s, b, _]) = (bases.get(), scale.get());
                            let (n, lo) = kernels::outer_part(*rows, p, parts);
                            // Disjoint rows (the outer SAFETY).
                            kernels::layer_norm(x.add(lo * cols), (o as *mut f32).add(lo * cols), n, *cols, s, b, bias);
                        });
                    }
                    Step::Copy { k, src, src_offset, dst } => {
                        let bases = Bases([r(*src).offset(*src_offset), r(*dst), std::ptr::null()]);
                        spread(th, k.len(), &|p, parts| {
                            let [s, d, _] = bases.get();
                            if let Some((k, off)) = k.part(p, parts) {
                                // Disjoint outer slices of the destination (the outer SAFETY).
                                k.run(s.offset(off[0]), (d as *mut f32).offset(off[1]));
                            }
                        });
                    }
                    Step::Concat { parts: pieces, dst } => {
                        for (k, src, off) in pieces {
                            let bases = Bases([r(*src), r(*dst).offset(*off), std::ptr::null()]);
                            spread(th, k.len(), &|p, parts| {
                                let [s, d, _] = bases.get();
                                if let Some((k, off)) = k.part(p, parts) {
                                    // Disjoint outer slices of this piece (the outer SAFETY).
                                    k.run(s.offset(off[0]), (d as *mut f32).offset(off[1]));
                                }
                            });
                        }
                    }
                    Step::ReduceSum { x, out, outer, axis, inner } => {
                        kernels::reduce_sum(r(*x), w(*out), *outer, *axis, *inner)
                    }
                    Step::TopK { x, values, indices, rows, len, k, largest } => {
                        let bases = Bases([r(*x), r(*values), ix(*indices) as *const f32]);
                        spread(th, rows * len, &|p, parts| {
                            let [x, v, i] = bases.get();
                            let (n, lo) = kernels::outer_part(*rows, p, parts);
                            // Disjoint rows (the outer SAFETY).
                            kernels::top_k(
                                x.add(lo * len),
                                (v as *mut f32).add(lo * k),
                                (i as *mut i64).add(lo * k),
                                n,
                                *len,
                                *k,
                                *largest,
                            );
                        });
                    }
                    Step::Gather { data, indices, out, outer, axis, count, inner } => {
                        let idx = std::slice::from_raw_parts(ix(*indices), *count);
                        for &i in idx {
                            if i < -(*axis as i64) || i >= *axis as i64 {
                                return Err(RunError { node: name.clone(), index: i, len: *axis });
                            }
                        }
                        let (d, o) = (r(*data), w(*out));
                        for oi in 0..*outer {
                            for (j, &i) in idx.iter().enumerate() {
                                let i = if i < 0 { i + *axis as i64 } else { i } as usize;
                                std::ptr::copy_nonoverlapping(
                                    d.add((oi * axis + i) * inner),
                                    o.add((oi * count + j) * inner),
                                    *inner,
                                );
                            }
                        }
                    }
                    Step::Nearest { shape, feats, norms, out, panels, rows, index } => {
                        let nr = th.kind.nr();
                        let bases = Bases([r(*feats), r(*panels), r(*norms)]);
                        let outs = Bases([r(*rows), r(*out), ix(*index) as *const f32]);
                        // Disjoint channels (depth rows of the panels) per part.
                        spread(th, shape.n * shape.c, &|p, parts| {
                            let [f, panels, _] = bases.get();
                            let (n, lo) = kernels::outer_part(shape.c, p, parts);
                            shape.pack(f, panels as *mut f32, lo..lo + n, nr);
                        });
                        // Block b of rows on thread t, in thread t's rows and indices.
                        th.pool.run(shape.blocks(), &|blk, t| {
                            let [f, panels, norms] = bases.get();
                            let [g, out, index] = outs.get();
                            let g = (g as *mut f32).add(t * shape.rows_len());
                            let i0 = blk * nearest::ROWS;
                            let rows = i0..(i0 + nearest::ROWS).min(shape.n);
                            gemm(
                                th.kind,
                                rows.len(),
                                shape.n,
                                shape.c,
                                gemm::Operand::Strided { ptr: f.add(i0 * shape.c), outer: shape.c as isize, depth: 1 },
                                gemm::Operand::Panels { ptr: panels, rows: shape.n, k: shape.c, nr },
                                g,
                                shape.n,
                                &Epilogue::default(),
                                &th.pool,
                                &th.scratch,
                                Some(t),
                            );
                            shape.select(
                                th.kind,
                                g,
                                norms,
                                rows,
                                out as *mut f32,
                                (index as *mut i64).add(t * shape.k),
                            );
                        });
                    }
                    Step::Attention { shape, q, k, v, out, scratch } => {
                        let bases = Bases([r(*q), r(*k), r(*v)]);
                        let (out, scratch) = (SendPtr(w(*out)), SendPtr(w(*scratch)));
                        let per = shape.scratch_per_thread();
                        let kind = th.kind;
                        let head = move |h: usize, t: usize| {
                            let [q, k, v] = bases.get();
                            // Heads write disjoint columns of `out`; thread t owns scratch block t
                            // (the outer SAFETY).
                            attention::run_head(kind, shape, h, q, k, v, out.get(), scratch.get().add(t * per));
                        };
                        if shape.macs() < attention::PARALLEL_MIN {
                            (0..shape.heads).for_each(|h| head(h, 0));
                        } else {
                            th.pool.run(shape.heads, &head);
                        }
                    }
                    Step::Rotary { x, cos, sin, out, pairs } => {
                        let bases = Bases([r(*x), r(*cos), r(*sin)]);
                        let out = SendPtr(w(*out));
                        spread(th, 2 * pairs, &|p, parts| {
                            let [x, c, s] = bases.get();
                            let (n, lo) = kernels::outer_part(*pairs, p, parts);
                            // Disjoint pairs (the outer SAFETY).
                            rotary::run(x, c, s, out.get(), lo..lo + n);
                        });
                    }
                    Step::AveragePool { x, out, planes, h, w: width, k, s, ho, wo } => {
                        let bases = Bases([r(*x), r(*out), std::ptr::null()]);
                        spread(th, planes * h * width, &|p, parts| {
                            let [x, o, _] = bases.get();
                            let (n, lo) = kernels::outer_part(*planes, p, parts);
                            // Disjoint planes (the outer SAFETY).
                            kernels::average_pool(
                                x.add(lo * h * width),
                                (o as *mut f32).add(lo * ho * wo),
                                n,
                                *h,
                                *width,
                                *k,
                                *s,
                                *ho,
                                *wo,
                            );
                        });
                    }
                }
            }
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

/// Below this many elements a memory-bound step runs on the calling thread: waking the pool
/// costs more than it saves.
const SPREAD_MIN: usize = 1 << 14;

/// Runs `f(part, parts)` for every part, on the pool when `elements` is large enough.
fn spread(th: &Threads, elements: usize, f: &(dyn Fn(usize, usize) + Sync)) {
    let parts = th.pool.threads();
    if parts > 1 && elements >= SPREAD_MIN {
        th.pool.run(parts, &|p, _| f(p, parts));
    } else {
        f(0, 1);
    }
}

/// Resolved base pointers of one product's operands, shared by the tasks of a batched product.
#[derive(Clone, Copy)]
struct Bases([*const f32; 3]);

impl Bases {
    /// Through a method, so closures capture the `Sync` wrapper and not the raw array.
    fn get(&self) -> [*const f32; 3] {
        self.0
    }
}

// SAFETY: the tasks sharing one `Bases` only read the first two pointers and write disjoint parts
// of the third (batch slices of C) or of the second (row ranges of im2col columns).
unsafe impl Sync for Bases {}

/// One Winograd convolution per image. Blocked (a large image): each block of tiles goes
/// through the input transform, its 16 products and the output transform on one thread, in that
/// thread's part of the buffers. Otherwise three passes on the whole pool: the input transform
/// by input channel, the 16 products one per task, the output transform by output channel.
///
/// # Safety
/// Pointers as planned for this step (the buffers hold one block per pool thread when blocked).
#[allow(clippy::too_many_arguments)]
unsafe fn winograd(
    th: &Threads,
    conv: &winograd::Winograd,
    batch: usize,
    bias: Option<*const f32>,
    residual: Option<*const f32>,
    relu: bool,
    x: *const f32,
    out: *mut f32,
    transformed: *mut f32,
    products: *mut f32,
) {
    let nr = conv.nr;
    let (plane_in, plane_out) = (conv.cin * conv.h * conv.w, conv.cout * conv.h * conv.w);
    let (stride, pstride) = (conv.transformed_stride(nr), conv.products_stride());
    let parts = th.pool.threads();
    // Position p's product of one block (tiles `n` wide), on thread `t`.
    let product = |v: *const f32, m: *mut f32, n: usize, p: usize, t: usize| {
        // SAFETY: position p's matrices inside the block's buffers (the caller's SAFETY).
        unsafe {
            gemm(
                th.kind,
                conv.cout,
                n,
                conv.cin,
                gemm::Operand::Packed(&conv.weights[p]),
                gemm::Operand::Panels { ptr: v.add(p * stride), rows: n, k: conv.cin, nr },
                m.add(p * pstride),
                n,
                &Epilogue::default(),
                &th.pool,
                &th.scratch,
                Some(t),
            )
        }
    };
    for i in 0..batch {
        // SAFETY: image i of the planned batch; tasks write disjoint rows, products, planes or
        // per-thread buffers (the comments at each pool run).
        unsafe {
            let xi = x.add(i * plane_in);
            let bases = Bases([xi, transformed as *const f32, products as *const f32]);
            let outs = Bases([
                out.add(i * plane_out) as *const f32,
                residual.map_or(std::ptr::null(), |r| r.add(i * plane_out)),
                bias.unwrap_or(std::ptr::null()),
            ]);
            if conv.blocked() {
                // Block b on thread t, in thread t's buffers.
                th.pool.run(conv.blocks(), &|b, t| {
                    let [x, v, m] = bases.get();
                    let [o, res, bias] = outs.get();
                    let (v, m) = (
                        (v as *mut f32).add(t * conv.transformed_len(nr)),
                        (m as *mut f32).add(t * conv.products_len()),
                    );
                    let tiles = conv.block_tiles(b);
                    conv.transform_input(x, v, 0..conv.cin, tiles.clone(), nr);
                    (0..winograd::POSITIONS).for_each(|p| product(v, m, tiles.len(), p, t));
                    conv.transform_output(
                        m,
                        o as *mut f32,
                        0..conv.cout,
                        tiles,
                        (!bias.is_null()).then_some(bias),
                        (!res.is_null()).then_some(res),
                        relu,
                    );
                });
                continue;
            }
            let tiles = conv.block_tiles(0);
            let per = conv.cin.div_ceil(parts);
            // Disjoint input channels per task.
            th.pool.run(parts, &|p, _| {
                let [x, v, _] = bases.get();
                conv.transform_input(x, v as *mut f32, p * per..((p + 1) * per).min(conv.cin), tiles.clone(), nr);
            });
            // One product per task, on the task's own thread and packing slot; the products write
            // disjoint position matrices.
            th.pool.run(winograd::POSITIONS, &|p, t| {
                let [_, v, m] = bases.get();
                product(v, m as *mut f32, tiles.len(), p, t);
            });
            let per = conv.cout.div_ceil(parts);
            // Disjoint output planes per task.
            th.pool.run(parts, &|p, _| {
                let [o, res, bias] = outs.get();
                let [_, _, m] = bases.get();
                conv.transform_output(
                    m,
                    o as *mut f32,
                    p * per..((p + 1) * per).min(conv.cout),
                    tiles.clone(),
                    (!bias.is_null()).then_some(bias),
                    (!res.is_null()).then_some(res),
                    relu,
                );
            });
        }
    }
}

/// One convolution per image: the packed-weights product over the image itself (1x1) or over
/// its im2col columns, unfolded block by block inside the product.
///
/// # Safety
/// Pointers as planned for this step.
#[allow(clippy::too_many_arguments)]
unsafe fn conv(
    th: &Threads,
    shape: &kernels::ConvShape,
    batch: usize,
    cout: usize,
    weights: &gemm::Packed,
    bias: Option<Loc>,
    residual: Option<*const f32>,
    relu: bool,
    x: *const f32,
    out: *mut f32,
    direct: bool,
    r: &dyn Fn(Loc) -> *const f32,
) {
    let hw = shape.h * shape.w;
    let howo = shape.ho * shape.wo;
    let k = shape.cin * shape.k[0] * shape.k[1];
    for i in 0..batch {
        // SAFETY: image i of the planned batch.
        unsafe {
            let xi = x.add(i * shape.cin * hw);
            let ep = Epilogue {
                row_bias: bias.map(r),
                residual: residual.map(|p| (p.add(i * cout * howo), howo)),
                relu,
                ..Default::default()
            };
            gemm(
                th.kind,
                cout,
                howo,
                k,
                gemm::Operand::Packed(weights),
                if direct {
                    gemm::Operand::Strided { ptr: xi, outer: 1, depth: howo as isize }
                } else {
                    gemm::Operand::Im2col { x: xi, shape }
                },
                out.add(i * cout * howo),
                howo,
                &ep,
                &th.pool,
                &th.scratch,
                None,
            );
        }
    }
}
