//! ReduceSum over one axis: over the last axis one sum per row in 16 interleaved partial sums,
//! over any other the rows added in order.
//!
//! It must never allocate; more than one reduction axis is refused at load.

use super::Loc;
use super::fuse::Fusion;
use super::lowering::{Builder, Node, PlanError, axis};
use super::{Ctx, Op, OutOfRange, Step};
use crate::native::linalg::kernels::lane_sum;

/// A sum over the middle axis of `(outer, axis, inner)`.
#[derive(Debug)]
pub(crate) struct ReduceSum {
    x: Loc,
    out: Loc,
    outer: usize,
    axis: usize,
    inner: usize,
}

pub(crate) fn lower(b: &mut Builder, fusion: &mut Fusion<'_>, n: &Node<'_>) -> Result<(), PlanError> {
    n.need(1)?;
    let sh = n.shape(b, 0);
    let axes = if n.ins.len() > 1 { n.ints(b, 1)? } else { n.attr_ints("axes").unwrap_or_default() };
    if axes.len() != 1 {
        return Err(n.err(format!("only one reduction axis is planned, got {axes:?}")));
    }
    let a = axis(axes[0], sh.len()).ok_or_else(|| n.err("axis out of range".into()))?;
    let (outer, inner) = (sh[..a].iter().product(), sh[a + 1..].iter().product());
    let mut out = sh.clone();
    if n.attr_i("keepdims", 1) == 1 {
        out[a] = 1;
    } else {
        out.remove(a);
    }
    let len = sh[a];
    let id = b.add(&n.out0, out, false);
    let x = n.ins[0];
    b.push(
        fusion,
        n.name(),
        vec![x],
        vec![id],
        vec![],
        Step::ReduceSum(ReduceSum { x: Loc::Value(x), out: Loc::Value(id), outer, axis: len, inner }),
    );
    Ok(())
}

impl Op for ReduceSum {
    const KIND: &'static str = "reduce_sum";

    fn locs(&mut self, f: &mut dyn FnMut(&mut Loc)) {
        let Self { x, out, outer: _, axis: _, inner: _ } = self;
        [x, out].into_iter().for_each(f);
    }

    unsafe fn run(&self, cx: &Ctx<'_>) -> Result<(), OutOfRange> {
        let Self { x, out, outer, axis, inner } = self;
        // SAFETY: the planned operands (the caller's).
        unsafe { reduce_sum(cx.r(*x), cx.w(*out), *outer, *axis, *inner) };
        Ok(())
    }
}

/// Sum over the middle axis of `(outer, axis, inner)`.
///
/// # Safety
/// `x` holds `outer * axis * inner`, `out` `outer * inner` elements.
pub(crate) unsafe fn reduce_sum(x: *const f32, out: *mut f32, outer: usize, axis: usize, inner: usize) {
    if inner == 1 {
        // Over the last axis (density-biased sampling's squared norms): one sum per row, in lanes.
        for o in 0..outer {
            // SAFETY: caller.
            unsafe { *out.add(o) = lane_sum(std::slice::from_raw_parts(x.add(o * axis), axis), |v| v) };
        }
        return;
    }
    for o in 0..outer {
        // SAFETY: caller.
        unsafe {
            let dst = std::slice::from_raw_parts_mut(out.add(o * inner), inner);
            dst.fill(0.0);
            for a in 0..axis {
                let src = std::slice::from_raw_parts(x.add((o * axis + a) * inner), inner);
                dst.iter_mut().zip(src).for_each(|(d, s)| *d += s);
            }
        }
    }
}
