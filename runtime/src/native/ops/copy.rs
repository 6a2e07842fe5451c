//! Transpose, Slice and Expand: each one strided copy ([`StridedCopy`]) over dimensions
//! coalesced at load (a slice is an offset and the source's strides, an expansion zero strides).
//!
//! It must never allocate; the outermost dimension is split across the pool.

use super::Loc;
use super::fuse::Fusion;
use super::lowering::{Builder, Node, PlanError, axis, broadcast_shape, broadcast_strides};
use super::{Ctx, Op, OutOfRange, Step};
use crate::native::linalg::kernels::{MAX_RANK, coalesce, contiguous, for_outer, outer_part};
use crate::native::linalg::pool::SharedPtrs;

/// A strided copy: transpose, slice, expand and each part of a concatenation are all this.
#[derive(Debug, Clone, Copy)]
pub(crate) struct StridedCopy {
    pub(crate) shape: [usize; MAX_RANK],
    pub(crate) rank: usize,
    pub(crate) src: [isize; MAX_RANK],
    pub(crate) dst: [isize; MAX_RANK],
}

/// One copy step: `dst` (contiguous) from `src + src_offset` through the loop nest's strides.
#[derive(Debug)]
pub(crate) struct CopyStep {
    k: StridedCopy,
    src: Loc,
    src_offset: isize,
    dst: Loc,
}

pub(crate) fn lower(b: &mut Builder, fusion: &mut Fusion<'_>, n: &Node<'_>) -> Result<(), PlanError> {
    match n.op() {
        "Transpose" => {
            n.need(1)?;
            let sh = n.shape(b, 0);
            let perm: Vec<usize> = match n.attr_ints("perm") {
                Some(p) => p
                    .iter()
                    .map(|&a| axis(a, sh.len()).ok_or_else(|| n.err(format!("bad perm {p:?}"))))
                    .collect::<Result<_, _>>()?,
                None => (0..sh.len()).rev().collect(),
            };
            if perm.len() != sh.len() || sh.len() > MAX_RANK {
                return Err(n.err(format!("perm {perm:?} does not fit shape {sh:?}")));
            }
            let out: Vec<usize> = perm.iter().map(|&p| sh[p]).collect();
            let own = contiguous(&sh);
            let mut src = [0isize; MAX_RANK];
            for (i, &p) in perm.iter().enumerate() {
                src[i] = own[p];
            }
            copy_step(b, fusion, n, 0, &out, src)
        }
        "Slice" => {
            n.need(3)?;
            let sh = n.shape(b, 0);
            let (starts, ends) = (n.ints(b, 1)?, n.ints(b, 2)?);
            let axes = if n.ins.len() > 3 { n.ints(b, 3)? } else { (0..starts.len() as i64).collect() };
            if n.ins.len() > 4 && n.ints(b, 4)?.iter().any(|&s| s != 1) {
                return Err(n.err("only unit steps are planned".into()));
            }
            let own = contiguous(&sh);
            let mut out = sh.clone();
            let mut offset = 0isize;
            for ((&s, &e), &a) in starts.iter().zip(&ends).zip(&axes) {
                let a = axis(a, sh.len()).ok_or_else(|| n.err(format!("axis {a} out of range")))?;
                let d = sh[a] as i64;
                let clamp = |v: i64| if v < 0 { (v + d).max(0) } else { v.min(d) };
                let (s, e) = (clamp(s), clamp(e));
                out[a] = (e - s).max(0) as usize;
                offset += s as isize * own[a];
            }
            copy_step(b, fusion, n, offset, &out, own)
        }
        _ => {
            n.need(2)?;
            let sh = n.shape(b, 0);
            let target: Vec<usize> = n.ints(b, 1)?.iter().map(|&d| d.max(0) as usize).collect();
            let out =
                broadcast_shape(&sh, &target).ok_or_else(|| n.err(format!("{sh:?} does not expand to {target:?}")))?;
            let src = broadcast_strides(&sh, &out);
            copy_step(b, fusion, n, 0, &out, src)
        }
    }
}

/// Drafts the copy of `n`'s first input, from `offset` through `src_strides`, into a new
/// contiguous value of shape `out` (the node's first output).
fn copy_step(
    b: &mut Builder,
    fusion: &mut Fusion<'_>,
    n: &Node<'_>,
    offset: isize,
    out: &[usize],
    src_strides: [isize; MAX_RANK],
) -> Result<(), PlanError> {
    let (name, src) = (n.name(), n.ins[0]);
    if out.len() > MAX_RANK {
        return Err(PlanError::Node {
            node: name.into(),
            op: "copy".into(),
            reason: format!("rank {} above {MAX_RANK}", out.len()),
        });
    }
    let mut sh = [1usize; MAX_RANK];
    sh[..out.len()].copy_from_slice(out);
    let (mut s, mut d) = (src_strides, contiguous(out));
    let rank = coalesce(&mut sh, out.len().max(1), &mut [&mut s, &mut d]);
    let k = StridedCopy { shape: sh, rank, src: s, dst: d };
    let int = b.values[src].int;
    let id = b.add(&n.out0, out.to_vec(), int);
    if int {
        return Err(PlanError::Node {
            node: name.into(),
            op: "copy".into(),
            reason: "i64 copies are not planned".into(),
        });
    }
    b.push(
        fusion,
        name,
        vec![src],
        vec![id],
        vec![],
        Step::Copy(CopyStep { k, src: Loc::Value(src), src_offset: offset, dst: Loc::Value(id) }),
    );
    Ok(())
}

impl Op for CopyStep {
    const KIND: &'static str = "copy";

    fn locs(&mut self, f: &mut dyn FnMut(&mut Loc)) {
        let Self { k: _, src, src_offset: _, dst } = self;
        [src, dst].into_iter().for_each(f);
    }

    unsafe fn run(&self, cx: &Ctx<'_>) -> Result<(), OutOfRange> {
        let Self { k, src, src_offset, dst } = self;
        // SAFETY: the offset was planned inside the source.
        let bases = SharedPtrs([unsafe { cx.r(*src).offset(*src_offset) }, cx.r(*dst)]);
        cx.spread(k.len(), &|p, parts| {
            let [s, d] = bases.get();
            if let Some((k, off)) = k.part(p, parts) {
                // SAFETY: parts write disjoint outer slices of the planned destination (the caller's).
                unsafe { k.run(s.offset(off[0]), (d as *mut f32).offset(off[1])) };
            }
        });
        Ok(())
    }
}

impl StridedCopy {
    /// Elements copied.
    pub(crate) fn len(&self) -> usize {
        self.shape[..self.rank].iter().product()
    }

    /// Part `p` of `parts` (split along the outermost dimension) with the element offsets of its
    /// source and destination; `None` when the part is empty.
    pub(crate) fn part(&self, p: usize, parts: usize) -> Option<(Self, [isize; 2])> {
        let (n, lo) = outer_part(self.shape[0], p, parts);
        let mut k = *self;
        k.shape[0] = n;
        (n > 0).then_some((k, [lo as isize * self.src[0], lo as isize * self.dst[0]]))
    }

    /// # Safety
    /// `src` and `dst` must cover every offset the strides reach.
    #[inline(always)]
    pub(crate) unsafe fn run(&self, src: *const f32, dst: *mut f32) {
        let r = self.rank;
        let (n, ss, ds) = (self.shape[r - 1], self.src[r - 1], self.dst[r - 1]);
        for_outer(&self.shape, r, [&self.src, &self.dst], |[so, doff]| {
            // SAFETY: offsets inside both buffers (caller).
            unsafe {
                let (s, d) = (src.offset(so), dst.offset(doff));
                if ss == 1 && ds == 1 {
                    std::ptr::copy_nonoverlapping(s, d, n);
                } else {
                    for i in 0..n as isize {
                        *d.offset(i * ds) = *s.offset(i * ss);
                    }
                }
            }
        });
    }
}
