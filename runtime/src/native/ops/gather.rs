//! Gather along one axis with indices computed by the graph (i64, from the index arena): the
//! only op whose run can fail, on an index outside the axis, which it reports instead of reading
//! outside the data.
//!
//! It must never allocate; constant indices are refused at load.

use super::Loc;
use super::fuse::Fusion;
use super::lowering::{Builder, Node, PlanError, axis, root};
use super::{Ctx, Op, OutOfRange, Step};

/// `out[o, j, i] = data[o, indices[j], i]` over `(outer, axis, inner)` with `count` indices.
#[derive(Debug)]
pub(crate) struct Gather {
    data: Loc,
    indices: Loc,
    out: Loc,
    outer: usize,
    axis: usize,
    count: usize,
    inner: usize,
}

pub(crate) fn lower(b: &mut Builder, fusion: &mut Fusion<'_>, n: &Node<'_>) -> Result<(), PlanError> {
    n.need(2)?;
    let sh = n.shape(b, 0);
    let a = axis(n.attr_i("axis", 0), sh.len()).ok_or_else(|| n.err("axis out of range".into()))?;
    if !b.values[n.ins[1]].int {
        return Err(n.err("indices must be i64".into()));
    }
    let ish = n.shape(b, 1);
    let mut out: Vec<usize> = sh[..a].to_vec();
    out.extend_from_slice(&ish);
    out.extend_from_slice(&sh[a + 1..]);
    let (outer, inner, len, count) =
        (sh[..a].iter().product(), sh[a + 1..].iter().product(), sh[a], ish.iter().product());
    let id = b.add(&n.out0, out, false);
    let (d, i) = (n.ins[0], n.ins[1]);
    if b.values[root(&b.values, i)].ints.is_some() {
        return Err(n.err("constant indices are not planned".into()));
    }
    b.push(
        fusion,
        n.name(),
        vec![d, i],
        vec![id],
        vec![],
        Step::Gather(Gather {
            data: Loc::Value(d),
            indices: Loc::Value(i),
            out: Loc::Value(id),
            outer,
            axis: len,
            count,
            inner,
        }),
    );
    Ok(())
}

impl Op for Gather {
    const KIND: &'static str = "gather";

    fn locs(&mut self, f: &mut dyn FnMut(&mut Loc)) {
        let Self { data, indices, out, outer: _, axis: _, count: _, inner: _ } = self;
        [data, indices, out].into_iter().for_each(f);
    }

    unsafe fn run(&self, cx: &Ctx<'_>) -> Result<(), OutOfRange> {
        let Self { data, indices, out, outer, axis, count, inner } = self;
        // SAFETY: the planned operands (the caller's): `count` indices, every one checked against
        // the axis below before any is used.
        unsafe {
            let idx = std::slice::from_raw_parts(cx.ix(*indices), *count);
            for &i in idx {
                if i < -(*axis as i64) || i >= *axis as i64 {
                    return Err(OutOfRange { index: i, len: *axis });
                }
            }
            let (d, o) = (cx.r(*data), cx.w(*out));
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
        Ok(())
    }
}
