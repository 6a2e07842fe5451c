//! Softmax over the last axis: `out = exp(x - max) / sum`, row by row, the rows split across the
//! pool.
//!
//! It must never allocate; a softmax over any other axis is refused at load.

use super::Loc;
use super::fuse::Fusion;
use super::lowering::{Builder, Node, PlanError, axis};
use super::{Ctx, Op, OutOfRange, Step};
use crate::native::linalg::isa::multiversion;
use crate::native::linalg::kernels::{exp, outer_part};
use crate::native::linalg::pool::SharedPtrs;

/// A softmax over contiguous rows of `cols`.
#[derive(Debug)]
pub(crate) struct Softmax {
    x: Loc,
    out: Loc,
    rows: usize,
    cols: usize,
}

pub(crate) fn lower(b: &mut Builder, fusion: &mut Fusion<'_>, n: &Node<'_>) -> Result<(), PlanError> {
    n.need(1)?;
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
    b.push(
        fusion,
        n.name(),
        vec![x],
        vec![id],
        vec![],
        Step::Softmax(Softmax { x: Loc::Value(x), out: Loc::Value(id), rows, cols }),
    );
    Ok(())
}

impl Op for Softmax {
    const KIND: &'static str = "softmax";

    fn locs(&mut self, f: &mut dyn FnMut(&mut Loc)) {
        let Self { x, out, rows: _, cols: _ } = self;
        [x, out].into_iter().for_each(f);
    }

    unsafe fn run(&self, cx: &Ctx<'_>) -> Result<(), OutOfRange> {
        let Self { x, out, rows, cols } = self;
        let kind = cx.kind();
        let bases = SharedPtrs([cx.r(*x), cx.r(*out)]);
        cx.spread(rows * cols, &|p, parts| {
            let [x, o] = bases.get();
            let (n, lo) = outer_part(*rows, p, parts);
            // SAFETY: parts softmax disjoint rows inside the planned operands (the caller's).
            unsafe { softmax(kind, x.add(lo * cols), (o as *mut f32).add(lo * cols), n, *cols) };
        });
        Ok(())
    }
}

multiversion! {
    /// Softmax over contiguous rows of `cols`.
    ///
    /// # Safety
    /// `x` and `out` hold `rows * cols` elements.
    pub(crate) unsafe fn softmax(x: *const f32, out: *mut f32, rows: usize, cols: usize) {
        avx512 => softmax_rows,
        avx2 => softmax_rows,
        other => softmax_rows,
    }
}

/// Written in 16 independent lanes (max, exp, sum) so it vectorises for whatever target features
/// the caller was compiled with.
///
/// # Safety
/// As [`softmax`].
#[inline(always)]
unsafe fn softmax_rows(x: *const f32, out: *mut f32, rows: usize, cols: usize) {
    const L: usize = 16;
    for r in 0..rows {
        // SAFETY: caller.
        let (x, o) = unsafe {
            (std::slice::from_raw_parts(x.add(r * cols), cols), std::slice::from_raw_parts_mut(out.add(r * cols), cols))
        };
        let mut lanes = [f32::NEG_INFINITY; L];
        let chunks = x.chunks_exact(L);
        let tail = chunks.remainder();
        for c in chunks {
            for k in 0..L {
                lanes[k] = if c[k] > lanes[k] { c[k] } else { lanes[k] };
            }
        }
        let mut max = tail.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        max = lanes.iter().copied().fold(max, f32::max);
        let mut sums = [0.0f32; L];
        let mut oc = o.chunks_exact_mut(L);
        for (c, d) in x.chunks_exact(L).zip(&mut oc) {
            for k in 0..L {
                d[k] = exp(c[k] - max);
                sums[k] += d[k];
            }
        }
        let mut sum = 0.0f32;
        for (d, &v) in oc.into_remainder().iter_mut().zip(tail) {
            *d = exp(v - max);
            sum += *d;
        }
        sum += sums.iter().sum::<f32>();
        let inv = 1.0 / sum;
        o.iter_mut().for_each(|v| *v *= inv);
    }
}
