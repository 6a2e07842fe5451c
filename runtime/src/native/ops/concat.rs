//! Concatenation along one axis: one strided copy ([`StridedCopy`]) per input into its slice of
//! the output.
//!
//! It must never allocate; each input's copy is split across the pool.

use super::Loc;
use super::copy::StridedCopy;
use super::fuse::Fusion;
use super::lowering::{Builder, Node, PlanError, axis};
use super::{Ctx, Op, OutOfRange, Step};
use crate::native::linalg::kernels::{MAX_RANK, coalesce, contiguous};
use crate::native::linalg::pool::SharedPtrs;

/// The inputs' copies (loop nest, source, element offset of its slice in `dst`).
#[derive(Debug)]
pub(crate) struct Concat {
    parts: Vec<(StridedCopy, Loc, isize)>,
    dst: Loc,
}

pub(crate) fn lower(b: &mut Builder, fusion: &mut Fusion<'_>, n: &Node<'_>) -> Result<(), PlanError> {
    n.need(1)?;
    let first = n.shape(b, 0);
    let a = axis(n.attr_i("axis", 0), first.len()).ok_or_else(|| n.err("axis out of range".into()))?;
    let mut out = first.clone();
    out[a] = 0;
    for i in 0..n.ins.len() {
        let s = n.shape(b, i);
        if s.len() != first.len() || s.iter().enumerate().any(|(d, &x)| d != a && x != first[d]) {
            return Err(n.err(format!("input {i} has shape {s:?}, input 0 {first:?}")));
        }
        out[a] += s[a];
    }
    let dst_strides = contiguous(&out);
    let mut parts = Vec::new();
    let mut at = 0usize;
    for (i, &v) in n.ins.iter().enumerate() {
        let s = n.shape(b, i);
        let mut sh = [1usize; MAX_RANK];
        sh[..s.len()].copy_from_slice(&s);
        let (mut src, mut dst) = (contiguous(&s), dst_strides);
        let rank = coalesce(&mut sh, s.len().max(1), &mut [&mut src, &mut dst]);
        parts.push((StridedCopy { shape: sh, rank, src, dst }, v, at as isize * dst_strides[a]));
        at += s[a];
    }
    let id = b.add(&n.out0, out, false);
    let srcs = n.ins.clone();
    b.push(
        fusion,
        n.name(),
        srcs,
        vec![id],
        vec![],
        Step::Concat(Concat {
            parts: parts.into_iter().map(|(c, v, o)| (c, Loc::Value(v), o)).collect(),
            dst: Loc::Value(id),
        }),
    );
    Ok(())
}

impl Op for Concat {
    const KIND: &'static str = "concat";

    fn locs(&mut self, f: &mut dyn FnMut(&mut Loc)) {
        let Self { parts, dst } = self;
        parts.iter_mut().for_each(|(_, src, _)| f(src));
        f(dst);
    }

    unsafe fn run(&self, cx: &Ctx<'_>) -> Result<(), OutOfRange> {
        for (k, src, off) in &self.parts {
            // SAFETY: the piece's offset was planned inside the destination.
            let bases = SharedPtrs([cx.r(*src), unsafe { cx.r(self.dst).offset(*off) }]);
            cx.spread(k.len(), &|p, parts| {
                let [s, d] = bases.get();
                if let Some((k, off)) = k.part(p, parts) {
                    // SAFETY: parts write disjoint outer slices of this piece (the caller's).
                    unsafe { k.run(s.offset(off[0]), (d as *mut f32).offset(off[1])) };
                }
            });
        }
        Ok(())
    }
}
