//! TopK over the last axis: the `k` largest (or smallest) of each row in order, ties to the lower
//! index (as onnxruntime and tract order them), by insertion, skipping 16 losing values at a time.
//! The values go to the f32 arena, the indices to the i64 arena.
//!
//! It must never allocate; the rows are split across the pool.

use super::Loc;
use super::fuse::Fusion;
use super::lowering::{Builder, Node, PlanError, axis};
use super::{Ctx, Op, OutOfRange, Step};
use crate::native::linalg::kernels::outer_part;
use crate::native::linalg::pool::SharedPtrs;

/// The `k` best of each of `rows` contiguous rows of `len`.
#[derive(Debug)]
pub(crate) struct TopK {
    x: Loc,
    values: Loc,
    indices: Loc,
    rows: usize,
    len: usize,
    k: usize,
    largest: bool,
}

pub(crate) fn lower(b: &mut Builder, fusion: &mut Fusion<'_>, n: &Node<'_>) -> Result<(), PlanError> {
    n.need(2)?;
    let sh = n.shape(b, 0);
    let k = *n.ints(b, 1)?.first().ok_or_else(|| n.err("k is empty".into()))? as usize;
    let rank = sh.len();
    if axis(n.attr_i("axis", -1), rank) != Some(rank.saturating_sub(1)) {
        return Err(n.err("only the last axis is planned".into()));
    }
    let len = *sh.last().ok_or_else(|| n.err("rank 0 input".into()))?;
    if k == 0 || k > len {
        return Err(n.err(format!("k = {k} for an axis of {len}")));
    }
    let rows = sh.iter().product::<usize>() / len;
    let mut out = sh.clone();
    out[rank - 1] = k;
    let largest = n.attr_i("largest", 1) == 1;
    let vname = n.out0.clone();
    let iname = n.node.output.get(1).cloned().ok_or_else(|| n.err("needs two outputs".into()))?;
    let v = b.add(&vname, out.clone(), false);
    let i = b.add(&iname, out, true);
    let x = n.ins[0];
    b.push(
        fusion,
        n.name(),
        vec![x],
        vec![v, i],
        vec![],
        Step::TopK(TopK { x: Loc::Value(x), values: Loc::Value(v), indices: Loc::Value(i), rows, len, k, largest }),
    );
    Ok(())
}

impl Op for TopK {
    const KIND: &'static str = "top_k";

    fn locs(&mut self, f: &mut dyn FnMut(&mut Loc)) {
        let Self { x, values, indices, rows: _, len: _, k: _, largest: _ } = self;
        [x, values, indices].into_iter().for_each(f);
    }

    unsafe fn run(&self, cx: &Ctx<'_>) -> Result<(), OutOfRange> {
        let Self { x, values, indices, rows, len, k, largest } = self;
        let bases = SharedPtrs((cx.r(*x), cx.w(*values), cx.ix(*indices)));
        cx.spread(rows * len, &|p, parts| {
            let (x, v, i) = bases.get();
            let (n, lo) = outer_part(*rows, p, parts);
            // SAFETY: parts take disjoint rows of the planned operands (the caller's).
            unsafe { top_k(x.add(lo * len), v.add(lo * k), i.add(lo * k), n, *len, *k, *largest) };
        });
        Ok(())
    }
}

/// The `k` largest (or smallest) of each contiguous row of `len`, in order, ties to the lower
/// index (as onnxruntime and tract order them).
///
/// # Safety
/// `x` holds `rows * len`, `values` and `indices` `rows * k` elements; `k <= len`.
pub(crate) unsafe fn top_k(
    x: *const f32,
    values: *mut f32,
    indices: *mut i64,
    rows: usize,
    len: usize,
    k: usize,
    largest: bool,
) {
    if k == 0 {
        return;
    }
    for r in 0..rows {
        // SAFETY: caller.
        unsafe {
            top_k_row(
                std::slice::from_raw_parts(x.add(r * len), len),
                values.add(r * k),
                indices.add(r * k),
                k,
                largest,
            )
        };
    }
}

/// [`top_k`] of one row, into `values` and `indices` (k each).
///
/// # Safety
/// `values` and `indices` hold `k >= 1` elements.
#[inline(always)]
pub(crate) unsafe fn top_k_row(x: &[f32], values: *mut f32, indices: *mut i64, k: usize, largest: bool) {
    let len = x.len();
    {
        // SAFETY: caller.
        let (vals, idx) =
            unsafe { (std::slice::from_raw_parts_mut(values, k), std::slice::from_raw_parts_mut(indices, k)) };
        let better = |a: f32, b: f32| if largest { a > b } else { a < b };
        let mut count = 0usize;
        const L: usize = 16;
        let mut i = 0usize;
        // The lanes of 16 values that beat `worst`, as bits (branch-free, so it vectorises).
        let winners = |c: &[f32], worst: f32| {
            c.iter().enumerate().fold(0u32, |m, (l, &y)| m | (u32::from(better(y, worst)) << l))
        };
        while i < len {
            if count == k && i.is_multiple_of(L) && i + L <= len {
                // Once k are kept most values lose: test 16 against the k-th at once, then visit
                // only the winners, in index order; each one kept raises the k-th, so the rest
                // are tested again (a value that lost to a lower k-th loses to this one too).
                let c = &x[i..i + L];
                let mut m = winners(c, vals[k - 1]);
                while m != 0 {
                    let l = m.trailing_zeros() as usize;
                    keep(vals, idx, &mut count, c[l], i + l, largest);
                    m &= m - 1;
                    m &= winners(c, vals[k - 1]);
                }
                i += L;
                continue;
            }
            let v = x[i];
            i += 1;
            if count == k && !better(v, vals[k - 1]) {
                continue;
            }
            keep(vals, idx, &mut count, v, i - 1, largest);
        }
    }
}

/// Inserts `v` (index `i`) among the `count` kept, after every kept value at least as good (ties
/// keep the lower index: values arrive in index order), dropping the last when all k are kept.
/// The caller has checked that `v` beats the last when they are.
#[inline(always)]
fn keep(vals: &mut [f32], idx: &mut [i64], count: &mut usize, v: f32, i: usize, largest: bool) {
    let k = vals.len();
    let better = |a: f32, b: f32| if largest { a > b } else { a < b };
    let mut at = (*count).min(k - 1);
    while at > 0 && better(v, vals[at - 1]) {
        at -= 1;
    }
    let mut j = (*count).min(k - 1);
    while j > at {
        vals[j] = vals[j - 1];
        idx[j] = idx[j - 1];
        j -= 1;
    }
    vals[at] = v;
    idx[at] = i as i64;
    *count = (*count + 1).min(k);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn top_k_orders_values_and_breaks_ties_by_index() {
        let x = [1.0f32, 5.0, 3.0, 5.0, -1.0, 4.0];
        let (mut v, mut i) = ([0.0f32; 3], [0i64; 3]);
        // SAFETY: sizes match.
        unsafe { top_k(x.as_ptr(), v.as_mut_ptr(), i.as_mut_ptr(), 1, 6, 3, true) };
        assert_eq!(v, [5.0, 5.0, 4.0]);
        assert_eq!(i, [1, 3, 5]);
        // SAFETY: sizes match.
        unsafe { top_k(x.as_ptr(), v.as_mut_ptr(), i.as_mut_ptr(), 1, 6, 3, false) };
        assert_eq!(v, [-1.0, 1.0, 3.0]);
        assert_eq!(i, [4, 0, 2]);
    }

    #[test]
    fn top_k_of_long_rows_matches_a_stable_sort() {
        // Long rows with many ties (values on a coarse grid), both directions, k below and at
        // the 16-wide skip.
        let (rows, len) = (3, 1003);
        let x: Vec<f32> = (0..rows * len).map(|i| ((i * 7919 + 13) % 97) as f32 * 0.25).collect();
        for (k, largest) in [(8, false), (8, true), (16, false), (1, true), (40, false)] {
            let (mut v, mut ix) = (vec![0.0f32; rows * k], vec![0i64; rows * k]);
            // SAFETY: sizes match.
            unsafe { top_k(x.as_ptr(), v.as_mut_ptr(), ix.as_mut_ptr(), rows, len, k, largest) };
            for r in 0..rows {
                let mut order: Vec<usize> = (0..len).collect();
                let row = &x[r * len..(r + 1) * len];
                order.sort_by(|&a, &b| {
                    let o = row[a].partial_cmp(&row[b]).unwrap();
                    if largest { o.reverse() } else { o }
                });
                let want: Vec<i64> = order[..k].iter().map(|&i| i as i64).collect();
                assert_eq!(&ix[r * k..(r + 1) * k], &want[..], "k {k} largest {largest} row {r}");
            }
        }
    }
}
