//! Fused scaled-dot-product attention for the plan: the exporter's chain
//! `Reshape -> Transpose -> Mul(scale) -> MatMul(q, k) -> Softmax -> MatMul(w, v) -> Transpose ->
//! Reshape` found in the graph ([`find`]) and run as one step: every head by [`run_head`].
//!
//! Why fused: a head 15 wide leaves half of every product tile padding and sends the scores
//! through memory twice ([`crate::native::linalg::attention`] says how the fused kernel avoids
//! it). This file holds what the plan needs of it: the pattern, its lowering and the step.
//!
//! It must never allocate or read outside the views the planner checked; a chain that does not fit
//! (other shapes, a reader outside the chain) is planned node by node as before.

use tract_onnx::pb::{GraphProto, NodeProto};

use super::fuse::Fusion;
use super::graph_index::GraphIndex;
use super::lowering::{Builder, PlanError};
use super::{Chain, Ctx, Loc, Op, OutOfRange, Step};
use crate::native::linalg::attention::{MAX_HEAD_DIM, Shape, View, run_head};
use crate::native::linalg::pool::SharedPtrs;

/// Below this many multiply-adds the heads run on the calling thread: the trajectory's attention
/// to eight instruction tokens is a few microseconds of work, less than waking the pool.
pub(crate) const PARALLEL_MIN: u64 = 1 << 16;

/// Where the keys or values of a found chain come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum Source {
    /// A (1, L, C) value, split into heads by the chain's own Reshape and Transpose.
    Tokens(String),
    /// A value already split into heads: keys (1, H, hd, L), values (1, H, L, hd).
    Heads(String),
}

/// One attention chain of the graph.
#[derive(Debug, Clone)]
pub(crate) struct Pattern {
    /// Indices of the graph nodes the fused step replaces; the last one is where it runs.
    pub(crate) nodes: Vec<usize>,
    /// The (1, Lq, C) queries, before their Reshape.
    pub(crate) q: String,
    /// The one-value constant the queries are multiplied by.
    pub(crate) scale: String,
    pub(crate) k: Source,
    pub(crate) v: Source,
    /// The chain's output (1, Lq, C).
    pub(crate) out: String,
    /// The query Reshape's target, naming the head count and width.
    pub(crate) head_shape: String,
}

/// Every attention chain of `graph` whose intermediate values have no reader outside the chain.
pub(crate) fn find(graph: &GraphProto) -> Vec<Pattern> {
    let ix = GraphIndex::new(graph);
    let node = |i: usize| ix.node(i);
    let mut found = Vec::new();
    for (si, sm) in graph.node.iter().enumerate() {
        if sm.op_type != "Softmax" || sm.input.len() != 1 || sm.output.len() != 1 {
            continue;
        }
        let chain = || -> Option<Pattern> {
            let qk = ix.private(&sm.input[0], "MatMul")?;
            let pv = ix.only_reader(&sm.output[0], "MatMul").filter(|&i| node(i).input[0] == sm.output[0])?;
            let merge = ix.only_reader(&node(pv).output[0], "Transpose")?;
            (ix.perm(merge)? == [0, 2, 1, 3]).then_some(())?;
            let out = ix.only_reader(&node(merge).output[0], "Reshape")?;
            let [qs, kh] = [&node(qk).input[0], &node(qk).input[1]];
            let mul = ix.private(qs, "Mul")?;
            // The scale is whichever input of the Mul is an initializer.
            let init = |n: &str| ix.is_initializer(n);
            let (qt, scale) = match node(mul).input.as_slice() {
                [a, b] if init(b) => (a, b),
                [a, b] if init(a) => (b, a),
                _ => return None,
            };
            let split = ix.private(qt, "Transpose")?;
            (ix.perm(split)? == [0, 2, 1, 3]).then_some(())?;
            let reshape = ix.private(&node(split).input[0], "Reshape")?;
            let mut nodes = vec![reshape, split, mul, qk, si, pv, merge, out];
            let source = |v: &str, p: [i64; 4], nodes: &mut Vec<usize>| -> Source {
                let heads = ix.private(v, "Transpose").filter(|&i| ix.perm(i).as_deref() == Some(&p));
                if let Some(t) = heads
                    && let Some(r) = ix.private(&node(t).input[0], "Reshape")
                {
                    nodes.extend([t, r]);
                    return Source::Tokens(node(r).input[0].clone());
                }
                Source::Heads(v.to_string())
            };
            let k = source(kh, [0, 2, 3, 1], &mut nodes);
            let v = source(&node(pv).input[1], [0, 2, 1, 3], &mut nodes);
            Some(Pattern {
                nodes,
                q: node(reshape).input[0].clone(),
                scale: scale.clone(),
                k,
                v,
                out: node(out).output[0].clone(),
                head_shape: node(reshape).input.get(1)?.clone(),
            })
        };
        if let Some(p) = chain() {
            found.push(p);
        }
    }
    found
}

/// The fused step: all heads of one attention chain.
#[derive(Debug)]
pub(crate) struct Attention {
    shape: Shape,
    q: Loc,
    k: Loc,
    v: Loc,
    out: Loc,
    /// One block of [`Shape::scratch_per_thread`] floats per pool thread.
    scratch: Loc,
}

/// Plans a found attention chain as one [`Attention`] step; `false` (nothing planned) when its
/// shapes are not the ones the fused kernel takes.
pub(crate) fn lower_chain(
    b: &mut Builder,
    fusion: &mut Fusion<'_>,
    p: &Pattern,
    last: &NodeProto,
) -> Result<bool, PlanError> {
    let id_of = |b: &Builder, n: &str| b.names.get(n).copied();
    let (Some(q), Some(scale_id), Some(split)) = (id_of(b, &p.q), id_of(b, &p.scale), id_of(b, &p.head_shape)) else {
        return Ok(false);
    };
    let Some(&[1, lq, heads, hd]) = b.values[split].ints.as_deref() else { return Ok(false) };
    let (lq, heads, hd) = (lq as usize, heads as usize, hd as usize);
    let c = heads * hd;
    let Some(&[scale]) = b.const_f32(scale_id) else { return Ok(false) };
    if b.values[q].shape != [1, lq, c] || hd == 0 || hd > MAX_HEAD_DIM || b.values[q].int {
        return Ok(false);
    }
    let tokens = View::tokens(heads, hd);
    let source = |b: &Builder, s: &Source, keys: bool| -> Option<(usize, usize, View)> {
        match s {
            Source::Tokens(n) => {
                let id = id_of(b, n)?;
                match b.values[id].shape.as_slice() {
                    &[1, l, cc] if cc == c => Some((id, l, tokens)),
                    _ => None,
                }
            }
            Source::Heads(n) => {
                let id = id_of(b, n)?;
                let sh = b.values[id].shape.as_slice();
                match (keys, sh) {
                    (true, &[1, hh, d, l]) if hh == heads && d == hd => {
                        Some((id, l, View { head: (hd * l) as isize, token: 1, dim: l as isize }))
                    }
                    (false, &[1, hh, l, d]) if hh == heads && d == hd => {
                        Some((id, l, View { head: (l * hd) as isize, token: hd as isize, dim: 1 }))
                    }
                    _ => None,
                }
            }
        }
    };
    let (Some((k, lk, kv)), Some((v, lv, vv))) = (source(b, &p.k, true), source(b, &p.v, false)) else {
        return Ok(false);
    };
    if lk != lv || lk == 0 || b.values[k].int || b.values[v].int {
        return Ok(false);
    }
    let shape = Shape { heads, lq, lk, hd, scale, q: tokens, k: kv, v: vv, out: tokens };
    let out = b.add(&p.out, vec![1, lq, c], false);
    let scratch = b.temp(shape.scratch_per_thread() * b.threads);
    b.push(
        fusion,
        &last.name,
        vec![q, k, v],
        vec![out],
        vec![scratch],
        Step::Attention(Attention {
            shape,
            q: Loc::Value(q),
            k: Loc::Value(k),
            v: Loc::Value(v),
            out: Loc::Value(out),
            scratch: Loc::Value(scratch),
        }),
    );
    Ok(true)
}

impl Op for Attention {
    const KIND: &'static str = "attention";

    fn locs(&mut self, f: &mut dyn FnMut(&mut Loc)) {
        let Self { shape: _, q, k, v, out, scratch } = self;
        [q, k, v, out, scratch].into_iter().for_each(f);
    }

    fn macs(&self) -> u64 {
        self.shape.macs()
    }

    unsafe fn run(&self, cx: &Ctx<'_>) -> Result<(), OutOfRange> {
        let Self { shape, q, k, v, out, scratch } = self;
        let th = cx.th;
        let bases = SharedPtrs([cx.r(*q), cx.r(*k), cx.r(*v)]);
        let (out, scratch) = (SharedPtrs(cx.w(*out)), SharedPtrs(cx.w(*scratch)));
        let per = shape.scratch_per_thread();
        let kind = th.kind;
        let head = move |h: usize, t: usize| {
            let [q, k, v] = bases.get();
            // SAFETY: heads write disjoint columns of `out`; thread t owns scratch block t; the
            // views were checked against the operands when planned (the caller's).
            unsafe { run_head(kind, shape, h, q, k, v, out.get(), scratch.get().add(t * per)) };
        };
        if shape.macs() < PARALLEL_MIN {
            (0..shape.heads).for_each(|h| head(h, 0));
        } else {
            th.pool.run(shape.heads, &head);
        }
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
