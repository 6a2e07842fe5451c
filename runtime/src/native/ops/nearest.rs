//! Density-biased sampling's neighbour distances, fused: the exporter's chain (the pairwise
//! distances of the N scene tokens written as torch.cdist computes them,
//! `sqrt(max(|a|^2 + |b|^2 - 2 a.b, floor))`, then the k smallest per token through `TopK(-d)`)
//! run a block of rows at a time, so the N x N matrix never exists.
//!
//! Why: unfused, the chain is six passes over an N x N matrix (9.4 M values, 38 MB for three
//! cameras) plus a top-k scan; fused, one block of rows stays in L2 from the product to the top-k.
//! Each element goes through the same f32 operations in the same order as the unfused steps, so
//! the result is the same to the bit.
//!
//! It must never allocate; a chain of any other shape is planned node by node.
use tract_onnx::pb::{GraphProto, NodeProto};

use super::Loc;
use super::fuse::Fusion;
use super::graph_index::GraphIndex;
use super::lowering::{Builder, PlanError};
use super::{Chain, Ctx, Op, OutOfRange, Step};
use crate::native::linalg::gemm::{Epilogue, Operand, gemm};
use crate::native::linalg::isa::{KernelKind, multiversion};
use crate::native::linalg::kernels::outer_part;
use crate::native::linalg::panel::PanelRow;
use crate::native::linalg::pool::SharedPtrs;

/// Rows of the distance matrix per task.
pub(crate) const ROWS: usize = 24;

/// One found chain.
#[derive(Debug, Clone)]
pub(crate) struct Pattern {
    /// Graph nodes replaced; the TopK (the last) is where the fused step runs.
    pub(crate) nodes: Vec<usize>,
    /// The tokens (1, N, C).
    pub(crate) feats: String,
    /// Their squared norms (1, N, 1), computed before the chain.
    pub(crate) norms: String,
    /// The constant the product is multiplied by (2) and the floor under the squared distance.
    pub(crate) two: String,
    pub(crate) floor: String,
    /// TopK's k (an i64 initializer) and its values output (1, N, k).
    pub(crate) k: String,
    pub(crate) out: String,
}

/// Every neighbour-distance chain of `graph` whose intermediates have no other reader.
pub(crate) fn find(graph: &GraphProto) -> Vec<Pattern> {
    let ix = GraphIndex::new(graph);
    let (init, perm) = (|n: &str| ix.is_initializer(n), |i: usize| ix.perm(i));
    let mut found = Vec::new();
    for (ti, top) in graph.node.iter().enumerate() {
        if top.op_type != "TopK" || top.input.len() != 2 || top.output.len() != 2 {
            continue;
        }
        let chain = || -> Option<Pattern> {
            // Values only: nobody may read the indices, and the k largest of -d.
            (ix.reads(&top.output[1]) == 0 && ix.attr_i(ti, "largest", 1) == 1 && ix.attr_i(ti, "axis", -1) == 2)
                .then_some(())?;
            (init(&top.input[1])).then_some(())?;
            let neg = ix.private(&top.input[0], "Neg")?;
            let sqrt = ix.private(&graph.node[neg].input[0], "Sqrt")?;
            let max = ix.private(&graph.node[sqrt].input[0], "Max")?;
            let [d2, floor] = [&graph.node[max].input[0], graph.node[max].input.get(1)?];
            init(floor).then_some(())?;
            let sub = ix.private(d2, "Sub")?;
            let [sum, gram2] = [&graph.node[sub].input[0], graph.node[sub].input.get(1)?];
            let add = ix.private(sum, "Add")?;
            let mul = ix.private(gram2, "Mul")?;
            let [gram, two] = [&graph.node[mul].input[0], graph.node[mul].input.get(1)?];
            init(two).then_some(())?;
            let mm = ix.private(gram, "MatMul")?;
            let [feats, ft] = [&graph.node[mm].input[0], graph.node[mm].input.get(1)?];
            let t_feats = ix.private(ft, "Transpose")?;
            (graph.node[t_feats].input[0] == *feats && perm(t_feats)? == [0, 2, 1]).then_some(())?;
            let [norms, nt] = [&graph.node[add].input[0], graph.node[add].input.get(1)?];
            let t_norms = ix.private(nt, "Transpose")?;
            (graph.node[t_norms].input[0] == *norms && perm(t_norms)? == [0, 2, 1]).then_some(())?;
            Some(Pattern {
                nodes: vec![t_feats, mm, mul, t_norms, add, sub, max, sqrt, neg, ti],
                feats: feats.clone(),
                norms: norms.clone(),
                two: two.clone(),
                floor: floor.clone(),
                k: top.input[1].clone(),
                out: top.output[0].clone(),
            })
        };
        if let Some(p) = chain() {
            found.push(p);
        }
    }
    found
}

/// One planned chain: `n` tokens of `c` channels, the `k` nearest kept.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Shape {
    pub(crate) n: usize,
    pub(crate) c: usize,
    pub(crate) k: usize,
    pub(crate) two: f32,
    pub(crate) floor: f32,
}

impl Shape {
    /// Floats of the transposed tokens in the product's panel layout (`nr` columns per panel).
    pub(crate) fn panels_len(&self, nr: usize) -> usize {
        self.c * self.n.div_ceil(nr) * nr
    }

    /// Floats of one thread's block of distance rows.
    pub(crate) fn rows_len(&self) -> usize {
        ROWS * self.n
    }

    pub(crate) fn blocks(&self) -> usize {
        self.n.div_ceil(ROWS)
    }

    /// Writes channels `channels` of the tokens `f (n, c)` as depth rows of the product's right
    /// operand (c x n) in panels.
    ///
    /// # Safety
    /// `f` holds `n * c` values, `panels` [`Self::panels_len`].
    pub(crate) unsafe fn pack(&self, f: *const f32, panels: *mut f32, channels: std::ops::Range<usize>, nr: usize) {
        for ch in channels {
            // SAFETY: row ch of the panels (caller); the cursor writes n padded to a panel.
            let mut row = unsafe { PanelRow::new(panels, ch, self.c, self.n, nr) };
            for j in 0..self.n {
                // SAFETY: token j, channel ch (caller).
                row.put(unsafe { *f.add(j * self.c + ch) });
            }
            row.zeros(self.n.div_ceil(nr) * nr - self.n);
        }
    }

    /// Turns the products `g` of rows `rows` (one per row, `n` wide, in place) into `-distance`
    /// exactly as the unfused steps do, and keeps each row's k largest in `out (n, k)`.
    ///
    /// # Safety
    /// `g` holds `rows.len() * n`, `norms` `n`, `out` `n * k` values, `index` `k`; `kind`'s
    /// target features are present.
    pub(crate) unsafe fn select(
        &self,
        kind: KernelKind,
        g: *mut f32,
        norms: *const f32,
        rows: std::ops::Range<usize>,
        out: *mut f32,
        index: *mut i64,
    ) {
        // SAFETY: forwarded.
        unsafe { select_in(kind, self, g, norms, rows, out, index) }
    }
}

multiversion! {
    /// [`select_rows`] compiled for `kind`: the distance pass and top-k's 16-wide skip test then
    /// run in the kind's lanes (16 on AVX-512) instead of SSE's 4.
    ///
    /// # Safety
    /// As [`Shape::select`].
    unsafe fn select_in(
        sh: &Shape,
        g: *mut f32,
        norms: *const f32,
        rows: std::ops::Range<usize>,
        out: *mut f32,
        index: *mut i64,
    ) {
        avx512 => select_rows,
        avx2 => select_rows,
        other => select_rows,
    }
}

/// See [`Shape::select`].
///
/// # Safety
/// As [`Shape::select`].
#[inline(always)]
unsafe fn select_rows(
    sh: &Shape,
    g: *mut f32,
    norms: *const f32,
    rows: std::ops::Range<usize>,
    out: *mut f32,
    index: *mut i64,
) {
    // SAFETY: the caller's sizes.
    let norms = unsafe { std::slice::from_raw_parts(norms, sh.n) };
    for (r, i) in rows.enumerate() {
        // SAFETY: row r of the block (caller).
        let row = unsafe { std::slice::from_raw_parts_mut(g.add(r * sh.n), sh.n) };
        let ni = norms[i];
        for (d, &nj) in row.iter_mut().zip(norms) {
            // Add(norms, norms^T), Sub(., Mul(gram, two)), Max(., floor), Sqrt, Neg.
            *d = -((ni + nj) - *d * sh.two).max(sh.floor).sqrt();
        }
        // SAFETY: row i of the output, k indices (caller).
        unsafe { super::top_k::top_k_row(row, out.add(i * sh.k), index, sh.k, true) };
    }
}

/// The fused step: every token's `k` nearest distances.
#[derive(Debug)]
pub(crate) struct Nearest {
    shape: Shape,
    feats: Loc,
    norms: Loc,
    out: Loc,
    /// The tokens transposed into the product's panels, each thread's block of rows, and
    /// each thread's k indices (discarded).
    panels: Loc,
    rows: Loc,
    index: Loc,
}

/// Plans a found neighbour-distance chain as one [`Nearest`] step; `false` (nothing planned)
/// when its shapes are not the ones the fused kernel takes.
pub(crate) fn lower_chain(
    b: &mut Builder,
    fusion: &mut Fusion<'_>,
    p: &Pattern,
    last: &NodeProto,
) -> Result<bool, PlanError> {
    let id_of = |b: &Builder, n: &str| b.names.get(n).copied();
    let (Some(f), Some(norms), Some(two), Some(floor), Some(k)) =
        (id_of(b, &p.feats), id_of(b, &p.norms), id_of(b, &p.two), id_of(b, &p.floor), id_of(b, &p.k))
    else {
        return Ok(false);
    };
    let (Some(&[two]), Some(&[floor])) = (b.const_f32(two), b.const_f32(floor)) else { return Ok(false) };
    let Some(&[k]) = b.values[k].ints.as_deref() else { return Ok(false) };
    let (n, c) = match b.values[f].shape.as_slice() {
        &[1, n, c] => (n, c),
        _ => return Ok(false),
    };
    if b.values[norms].shape != [1, n, 1] || k < 1 || k as usize > n || b.values[f].int || b.values[norms].int {
        return Ok(false);
    }
    let shape = Shape { n, c, k: k as usize, two, floor };
    let out = b.add(&p.out, vec![1, n, k as usize], false);
    let panels = b.temp(shape.panels_len(b.kind.nr()));
    let rows = b.temp(b.threads * shape.rows_len());
    let index = b.temp_index(b.threads * k as usize);
    b.push(
        fusion,
        &last.name,
        vec![f, norms],
        vec![out],
        vec![panels, rows, index],
        Step::Nearest(Nearest {
            shape,
            feats: Loc::Value(f),
            norms: Loc::Value(norms),
            out: Loc::Value(out),
            panels: Loc::Value(panels),
            rows: Loc::Value(rows),
            index: Loc::Value(index),
        }),
    );
    Ok(true)
}

impl Op for Nearest {
    const KIND: &'static str = "nearest";

    fn locs(&mut self, f: &mut dyn FnMut(&mut Loc)) {
        let Self { shape: _, feats, norms, out, panels, rows, index } = self;
        [feats, norms, out, panels, rows, index].into_iter().for_each(f);
    }

    fn macs(&self) -> u64 {
        let Self { shape, .. } = self;
        (shape.n * shape.n * shape.c) as u64
    }

    unsafe fn run(&self, cx: &Ctx<'_>) -> Result<(), OutOfRange> {
        let Self { shape, feats, norms, out, panels, rows, index } = self;
        let th = cx.th;
        let nr = th.kind.nr();
        let bases = SharedPtrs([cx.r(*feats), cx.r(*panels), cx.r(*norms)]);
        let outs = SharedPtrs((cx.w(*rows), cx.w(*out), cx.ix(*index)));
        // Disjoint channels (depth rows of the panels) per part.
        cx.spread(shape.n * shape.c, &|p, parts| {
            let [f, panels, _] = bases.get();
            let (n, lo) = outer_part(shape.c, p, parts);
            // SAFETY: the planned tokens and panels (the caller's); parts write disjoint rows.
            unsafe { shape.pack(f, panels as *mut f32, lo..lo + n, nr) };
        });
        // Block b of rows on thread t, in thread t's rows and indices.
        th.pool.run(shape.blocks(), &|blk, t| {
            let [f, panels, norms] = bases.get();
            let (g, out, index) = outs.get();
            let i0 = blk * ROWS;
            let rows = i0..(i0 + ROWS).min(shape.n);
            // SAFETY: thread t's block of rows and indices; blocks write disjoint rows of `out`;
            // the operands as planned (the caller's).
            unsafe {
                let g = g.add(t * shape.rows_len());
                gemm(
                    th.kind,
                    rows.len(),
                    shape.n,
                    shape.c,
                    Operand::Strided { ptr: f.add(i0 * shape.c), outer: shape.c as isize, depth: 1 },
                    Operand::Panels { ptr: panels, rows: shape.n, k: shape.c, nr },
                    g,
                    shape.n,
                    &Epilogue::default(),
                    &th.pool,
                    &th.scratch,
                    Some(t),
                );
                shape.select(th.kind, g, norms, rows, out, index.add(t * shape.k));
            }
        });
        Ok(())
    }
}

impl Chain for Pattern {
    fn nodes(&self) -> &[usize] {
        &self.nodes
    }

    fn lower(&self, b: &mut Builder, fusion: &mut Fusion<'_>, last: &NodeProto) -> Result<bool, PlanError> {
        lower_chain(b, fusion, self, last)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::native::linalg::gemm::Scratch;
    use crate::native::linalg::isa::kernel_tests;
    use crate::native::linalg::pool::Pool;
    use crate::native::linalg::test_values::values;

    kernel_tests!(fused_rows_match_the_unfused_chain);

    /// The unfused steps, one operation at a time as the plan ran them: the product, then
    /// `(|a|^2 + |b|^2) - 2 g`, `max(., floor)`, `sqrt`, `neg`, and top-k by a stable sort.
    fn unfused(f: &[f32], n: usize, c: usize, k: usize, floor: f32) -> Vec<f32> {
        let norms: Vec<f32> = (0..n).map(|i| (0..c).map(|d| f[i * c + d] * f[i * c + d]).sum()).collect();
        let mut out = Vec::new();
        for i in 0..n {
            let mut row: Vec<f32> = (0..n)
                .map(|j| {
                    let g: f32 = (0..c).map(|d| f[i * c + d] * f[j * c + d]).sum();
                    -((norms[i] + norms[j]) - g * 2.0).max(floor).sqrt()
                })
                .collect();
            row.sort_by(|a, b| b.partial_cmp(a).unwrap());
            out.extend_from_slice(&row[..k]);
        }
        out
    }

    fn fused_rows_match_the_unfused_chain(kind: KernelKind) {
        let pool = Pool::new(1, false).unwrap();
        let scratch = Scratch::new(1);
        // Partial row blocks and panels; duplicated tokens give exact ties (distance 0 twice).
        for &(n, c, k) in &[(37, 5, 8), (70, 16, 3), (16, 1, 16)] {
            let mut f = values(n * c, 9);
            f.copy_within(0..c, c);
            let shape = Shape { n, c, k, two: 2.0, floor: 1e-30 };
            let nr = kind.nr();
            let mut panels = vec![f32::NAN; shape.panels_len(nr)];
            let mut g = vec![f32::NAN; shape.rows_len()];
            let mut out = vec![f32::NAN; n * k];
            let mut index = vec![0i64; k];
            let norms: Vec<f32> = (0..n).map(|i| (0..c).map(|d| f[i * c + d] * f[i * c + d]).sum()).collect();
            // SAFETY: buffers sized by the shape's methods.
            unsafe {
                shape.pack(f.as_ptr(), panels.as_mut_ptr(), 0..c, nr);
                for b in 0..shape.blocks() {
                    let rows = b * ROWS..((b + 1) * ROWS).min(n);
                    gemm(
                        kind,
                        rows.len(),
                        n,
                        c,
                        Operand::Strided { ptr: f.as_ptr().add(rows.start * c), outer: c as isize, depth: 1 },
                        Operand::Panels { ptr: panels.as_ptr(), rows: n, k: c, nr },
                        g.as_mut_ptr(),
                        n,
                        &Epilogue::default(),
                        &pool,
                        &scratch,
                        None,
                    );
                    shape.select(kind, g.as_mut_ptr(), norms.as_ptr(), rows, out.as_mut_ptr(), index.as_mut_ptr());
                }
            }
            let want = unfused(&f, n, c, k, 1e-30);
            // Compared as squared distances: |a|^2 + |b|^2 - 2 a.b cancels, so near zero (the
            // self distance, the duplicated token) the product's summation order (FMA or not)
            // moves the square root by up to sqrt(eps |a|^2), as in torch.cdist itself.
            let tol = 1e-5 * (1.0 + 2.0 * norms.iter().copied().fold(0.0f32, f32::max));
            for (i, (a, b)) in out.iter().zip(&want).enumerate() {
                assert!(*a <= 0.0, "{kind:?}: value {i} is {a}, not a negated distance");
                assert!((a * a - b * b).abs() <= tol, "{kind:?} n {n} c {c}: value {i}: {a} vs {b}");
            }
            // Every row keeps its own token (distance ~0) first.
            for i in 0..n {
                assert!(out[i * k].abs() < 1e-2, "{kind:?}: row {i} starts with {}", out[i * k]);
            }
        }
    }
}
