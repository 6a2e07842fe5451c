//! The 3D rotary position encoding, fused: the exporter's chain for `x cos + rot(x) sin` (x
//! reshaped into pairs, both halves sliced out, the odd one negated, concatenated back in swapped
//! order, reshaped, then two products and a sum) run as one pass over x.
//!
//! Why: unfused, the chain is seven steps per query or key of every attention layer, each a trip
//! through memory and the pool for a few thousand values; in the PerAct2-size denoiser they were
//! 14 of the 40 steps of each attention layer. Each element goes through the same f32 operations
//! as the unfused steps (the negation is exact), so the result is the same to the bit.
//!
//! It must never allocate; a chain of any other shape is planned node by node.

use tract_onnx::pb::{GraphProto, NodeProto};

use super::Loc;
use super::fuse::Fusion;
use super::graph_index::GraphIndex;
use super::lowering::{Builder, PlanError};
use super::{Chain, Ctx, Op, OutOfRange, Step};
use crate::native::linalg::kernels::outer_part;
use crate::native::linalg::pool::SharedPtrs;

/// One found chain.
#[derive(Debug, Clone)]
pub(crate) struct Pattern {
    /// Graph nodes replaced; the Add (the last) is where the fused step runs.
    pub(crate) nodes: Vec<usize>,
    pub(crate) x: String,
    pub(crate) cos: String,
    pub(crate) sin: String,
    pub(crate) out: String,
    /// The shapes x is reshaped to (pairs) and back, and the two slices' starts, ends and axes
    /// (checked against x's shape when planned).
    pub(crate) pairs_shape: String,
    pub(crate) back_shape: String,
    pub(crate) even: [String; 3],
    pub(crate) odd: [String; 3],
}

/// Every rotary chain of `graph` whose intermediates have no other reader.
pub(crate) fn find(graph: &GraphProto) -> Vec<Pattern> {
    let ix = GraphIndex::new(graph);
    let mut found = Vec::new();
    for (ai, add) in graph.node.iter().enumerate() {
        if add.op_type != "Add" || add.input.len() != 2 {
            continue;
        }
        let chain = || -> Option<Pattern> {
            let direct = ix.private(&add.input[0], "Mul")?;
            let rotated = ix.private(&add.input[1], "Mul")?;
            let [x, cos] = [&graph.node[direct].input[0], graph.node[direct].input.get(1)?];
            let [rot, sin] = [&graph.node[rotated].input[0], graph.node[rotated].input.get(1)?];
            let back = ix.private(rot, "Reshape")?;
            let cat = ix.private(&graph.node[back].input[0], "Concat")?;
            let c = &graph.node[cat];
            (c.input.len() == 2 && matches!(ix.attr_i(cat, "axis", 0), 3 | -1)).then_some(())?;
            let neg = ix.private(&c.input[0], "Neg")?;
            let odd = ix.private(&graph.node[neg].input[0], "Slice")?;
            let even = ix.private(&c.input[1], "Slice")?;
            let (odd_n, even_n) = (&graph.node[odd], &graph.node[even]);
            // Starts, ends and axes; no steps input (or the planner's check of unit steps would be
            // skipped).
            (odd_n.input.len() == 4 && even_n.input.len() == 4).then_some(())?;
            let pairs = &odd_n.input[0];
            (even_n.input[0] == *pairs && ix.reads(pairs) == 2).then_some(())?;
            let split = ix.producer(pairs, "Reshape")?;
            (graph.node[split].input[0] == *x).then_some(())?;
            let three = |n: &tract_onnx::pb::NodeProto| [n.input[1].clone(), n.input[2].clone(), n.input[3].clone()];
            Some(Pattern {
                nodes: vec![split, even, odd, neg, cat, back, direct, rotated, ai],
                x: x.clone(),
                cos: cos.clone(),
                sin: sin.clone(),
                out: add.output.first()?.clone(),
                pairs_shape: graph.node[split].input.get(1)?.clone(),
                back_shape: graph.node[back].input.get(1)?.clone(),
                even: three(even_n),
                odd: three(odd_n),
            })
        };
        if let Some(p) = chain() {
            found.push(p);
        }
    }
    found
}

/// `out = x cos + rot(x) sin` over the pairs `pairs` of `x`, where
/// `rot(x)[2i] = -x[2i + 1]` and `rot(x)[2i + 1] = x[2i]`.
///
/// # Safety
/// `x`, `cos`, `sin` and `out` hold the pairs' elements; `out` overlaps none of the others.
pub(crate) unsafe fn rotate(
    x: *const f32,
    cos: *const f32,
    sin: *const f32,
    out: *mut f32,
    pairs: std::ops::Range<usize>,
) {
    let (lo, n) = (2 * pairs.start, 2 * pairs.len());
    // SAFETY: the caller's.
    let (x, cos, sin, out) = unsafe {
        (
            std::slice::from_raw_parts(x.add(lo), n),
            std::slice::from_raw_parts(cos.add(lo), n),
            std::slice::from_raw_parts(sin.add(lo), n),
            std::slice::from_raw_parts_mut(out.add(lo), n),
        )
    };
    for (((o, x), c), s) in
        out.chunks_exact_mut(2).zip(x.chunks_exact(2)).zip(cos.chunks_exact(2)).zip(sin.chunks_exact(2))
    {
        // The unfused order: the product with cos, the product with sin, then their sum.
        o[0] = x[0] * c[0] + -x[1] * s[0];
        o[1] = x[1] * c[1] + x[0] * s[1];
    }
}

/// The fused step: `out = x cos + rot(x) sin` over `pairs` pairs.
#[derive(Debug)]
pub(crate) struct Rotary {
    x: Loc,
    cos: Loc,
    sin: Loc,
    out: Loc,
    pairs: usize,
}

/// Plans a found rotary chain as one [`Rotary`] step; `false` (nothing planned) when its shapes,
/// reshapes or slices are not the pairs the fused kernel takes.
pub(crate) fn lower_chain(
    b: &mut Builder,
    fusion: &mut Fusion<'_>,
    p: &Pattern,
    last: &NodeProto,
) -> Result<bool, PlanError> {
    let id_of = |n: &str| b.names.get(n).copied();
    let (Some(x), Some(cos), Some(sin)) = (id_of(&p.x), id_of(&p.cos), id_of(&p.sin)) else { return Ok(false) };
    let ints = |n: &str| id_of(n).and_then(|id| b.values[id].ints.clone());
    let sh = b.values[x].shape.clone();
    let Some(&c) = sh.last() else { return Ok(false) };
    let rank = sh.len() as i64;
    let mut pairs_shape: Vec<i64> = sh[..sh.len() - 1].iter().map(|&d| d as i64).collect();
    pairs_shape.extend([c as i64 / 2, 2]);
    let slice_ok = |s: &[String; 3], start: i64| {
        let [st, en, ax] = [ints(&s[0]), ints(&s[1]), ints(&s[2])];
        st.as_deref() == Some(&[start])
            && en.as_deref() == Some(&[start + 1])
            && matches!(ax.as_deref(), Some(&[a]) if a == rank || a == -1)
    };
    let fits = c % 2 == 0
        && [x, cos, sin].iter().all(|&v| b.values[v].shape == sh && !b.values[v].int)
        && ints(&p.pairs_shape).as_deref() == Some(pairs_shape.as_slice())
        && ints(&p.back_shape).is_some_and(|s| s.iter().map(|&d| d as usize).eq(sh.iter().copied()))
        && slice_ok(&p.even, 0)
        && slice_ok(&p.odd, 1);
    if !fits {
        return Ok(false);
    }
    let pairs = sh.iter().product::<usize>() / 2;
    let out = b.add(&p.out, sh, false);
    b.push(
        fusion,
        &last.name,
        vec![x, cos, sin],
        vec![out],
        vec![],
        Step::Rotary(Rotary {
            x: Loc::Value(x),
            cos: Loc::Value(cos),
            sin: Loc::Value(sin),
            out: Loc::Value(out),
            pairs,
        }),
    );
    Ok(true)
}

impl Op for Rotary {
    const KIND: &'static str = "rotary";

    fn locs(&mut self, f: &mut dyn FnMut(&mut Loc)) {
        let Self { x, cos, sin, out, pairs: _ } = self;
        [x, cos, sin, out].into_iter().for_each(f);
    }

    unsafe fn run(&self, cx: &Ctx<'_>) -> Result<(), OutOfRange> {
        let Self { x, cos, sin, out, pairs } = self;
        let bases = SharedPtrs([cx.r(*x), cx.r(*cos), cx.r(*sin)]);
        let out = SharedPtrs(cx.w(*out));
        cx.spread(2 * pairs, &|p, parts| {
            let [x, c, s] = bases.get();
            let (n, lo) = outer_part(*pairs, p, parts);
            // SAFETY: parts write disjoint pairs of the planned operands (the caller's).
            unsafe { rotate(x, c, s, out.get(), lo..lo + n) };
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
    use crate::native::linalg::test_values::values;

    #[test]
    fn equals_the_unfused_chain_to_the_bit() {
        let n = 2 * 37;
        let (x, cos, sin) = (values(n, 1), values(n, 2), values(n, 3));
        let rot: Vec<f32> = (0..n).map(|i| if i % 2 == 0 { -x[i + 1] } else { x[i - 1] }).collect();
        let want: Vec<f32> = (0..n).map(|i| x[i] * cos[i] + rot[i] * sin[i]).collect();
        let mut out = vec![f32::NAN; n];
        // SAFETY: every buffer holds n values; two calls over disjoint pair ranges.
        unsafe {
            rotate(x.as_ptr(), cos.as_ptr(), sin.as_ptr(), out.as_mut_ptr(), 0..10);
            rotate(x.as_ptr(), cos.as_ptr(), sin.as_ptr(), out.as_mut_ptr(), 10..37);
        }
        assert_eq!(
            out.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            want.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
    }
}
