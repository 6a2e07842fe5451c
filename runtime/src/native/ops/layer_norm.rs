//! Layer normalisation over the last axis, then `* scale + bias`: mean and variance in 16
//! interleaved partial sums (vector code, the same order on every run), the rows split across the
//! pool.
//!
//! It must never allocate; a normalisation over any other axis is refused at load.

use super::Loc;
use super::fuse::Fusion;
use super::lowering::{Builder, Node, PlanError, axis};
use super::{Ctx, Op, OutOfRange, Step};
use crate::native::linalg::kernels::{lane_sum, outer_part};
use crate::native::linalg::pool::SharedPtrs;

/// A layer normalisation over contiguous rows of `cols`.
#[derive(Debug)]
pub(crate) struct LayerNorm {
    x: Loc,
    out: Loc,
    rows: usize,
    cols: usize,
    scale: Loc,
    bias: Loc,
    eps: f32,
}

pub(crate) fn lower(b: &mut Builder, fusion: &mut Fusion<'_>, n: &Node<'_>) -> Result<(), PlanError> {
    n.need(2)?;
    n.f32_in(b, 0)?;
    let sh = n.shape(b, 0);
    let rank = sh.len();
    if axis(n.attr_i("axis", -1), rank) != Some(rank.saturating_sub(1)) {
        return Err(n.err("only the last axis is planned".into()));
    }
    let cols = *sh.last().ok_or_else(|| n.err("rank 0 input".into()))?;
    let rows = sh.iter().product::<usize>() / cols.max(1);
    let id = b.add(&n.out0, sh, false);
    let x = n.ins[0];
    let eps = n.attr("epsilon").map(|a| a.f).unwrap_or(1e-5);
    let scale = n.ins[1];
    let bias = match n.ins.get(2) {
        Some(&v) => v,
        None => {
            let c = b.consts.len();
            b.consts.push(vec![0.0; cols]);
            let v = b.temp(cols);
            b.values[v].loc = Some(Loc::Const(c));
            v
        }
    };
    for v in [scale, bias] {
        if b.values[v].len() != cols {
            return Err(n.err(format!("scale and bias must have {cols} values")));
        }
    }
    b.push(
        fusion,
        n.name(),
        vec![x, scale, bias],
        vec![id],
        vec![],
        Step::LayerNorm(LayerNorm {
            x: Loc::Value(x),
            out: Loc::Value(id),
            rows,
            cols,
            scale: Loc::Value(scale),
            bias: Loc::Value(bias),
            eps,
        }),
    );
    Ok(())
}

impl Op for LayerNorm {
    const KIND: &'static str = "layer_norm";

    fn locs(&mut self, f: &mut dyn FnMut(&mut Loc)) {
        let Self { x, out, rows: _, cols: _, scale, bias, eps: _ } = self;
        [x, out, scale, bias].into_iter().for_each(f);
    }

    unsafe fn run(&self, cx: &Ctx<'_>) -> Result<(), OutOfRange> {
        let Self { x, out, rows, cols, scale, bias, eps } = self;
        let bases = SharedPtrs([cx.r(*x), cx.r(*out)]);
        let (scale, eps) = (SharedPtrs([cx.r(*scale), cx.r(*bias)]), *eps);
        cx.spread(rows * cols, &|p, parts| {
            let ([x, o], [s, b]) = (bases.get(), scale.get());
            let (n, lo) = outer_part(*rows, p, parts);
            // SAFETY: parts normalise disjoint rows inside the planned operands (the caller's).
            unsafe { layer_norm(x.add(lo * cols), (o as *mut f32).add(lo * cols), n, *cols, s, b, eps) };
        });
        Ok(())
    }
}

/// Layer normalisation over contiguous rows of `cols`, then `* scale + bias`.
///
/// # Safety
/// `x` and `out` hold `rows * cols` elements, `scale` and `bias` `cols`.
pub(crate) unsafe fn layer_norm(
    x: *const f32,
    out: *mut f32,
    rows: usize,
    cols: usize,
    scale: *const f32,
    bias: *const f32,
    eps: f32,
) {
    // SAFETY: caller.
    let (scale, bias) = unsafe { (std::slice::from_raw_parts(scale, cols), std::slice::from_raw_parts(bias, cols)) };
    for r in 0..rows {
        // SAFETY: caller.
        let (x, o) = unsafe {
            (std::slice::from_raw_parts(x.add(r * cols), cols), std::slice::from_raw_parts_mut(out.add(r * cols), cols))
        };
        let mean = lane_sum(x, |v| v) / cols as f32;
        let var = lane_sum(x, |v| (v - mean) * (v - mean)) / cols as f32;
        let inv = 1.0 / (var + eps).sqrt();
        for i in 0..cols {
            o[i] = (x[i] - mean) * inv * scale[i] + bias[i];
        }
    }
}
