//! Element-wise Add, Sub, Mul, Div and Max of two inputs with broadcasting (zero strides), over
//! dimensions coalesced at load. An Add of a product's or convolution's output that it alone
//! reads (a bias, a residual, a ResNet shortcut) is no step: it is folded into that step's
//! epilogue.
//!
//! It must never allocate; the outermost dimension is split across the pool.

use super::Loc;
use super::fuse::{Fusion, try_fuse_add};
use super::lowering::{Builder, Node, PlanError, broadcast_shape, broadcast_strides};
use super::{Ctx, Op, OutOfRange, Step};
use crate::native::linalg::kernels::{MAX_RANK, coalesce, contiguous, for_outer, outer_part};
use crate::native::linalg::pool::SharedPtrs;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum BinaryOp {
    Add,
    Sub,
    Mul,
    Div,
    Max,
}

/// `out = a op b` with broadcasting expressed as zero strides; `out` is contiguous.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Broadcast {
    pub(crate) op: BinaryOp,
    pub(crate) shape: [usize; MAX_RANK],
    pub(crate) rank: usize,
    pub(crate) a: [isize; MAX_RANK],
    pub(crate) b: [isize; MAX_RANK],
    pub(crate) out: [isize; MAX_RANK],
}

/// One binary step: the loop nest and its operands' locations.
#[derive(Debug)]
pub(crate) struct Binary {
    k: Broadcast,
    a: Loc,
    b: Loc,
    out: Loc,
}

pub(crate) fn lower(b: &mut Builder, fusion: &mut Fusion<'_>, n: &Node<'_>) -> Result<(), PlanError> {
    n.need(2)?;
    n.f32_in(b, 0)?;
    n.f32_in(b, 1)?;
    let (sa, sb) = (n.shape(b, 0), n.shape(b, 1));
    let out = broadcast_shape(&sa, &sb).ok_or_else(|| n.err(format!("shapes {sa:?} and {sb:?} do not broadcast")))?;
    if n.op() == "Add" && try_fuse_add(b, fusion, &n.ins, &out, &n.out0)? {
        return Ok(());
    }
    let mut sh = [1usize; MAX_RANK];
    if out.len() > MAX_RANK {
        return Err(n.err(format!("rank {} is above {MAX_RANK}", out.len())));
    }
    sh[..out.len()].copy_from_slice(&out);
    let (mut a, mut bs, mut o) = (broadcast_strides(&sa, &out), broadcast_strides(&sb, &out), contiguous(&out));
    let rank = coalesce(&mut sh, out.len().max(1), &mut [&mut a, &mut bs, &mut o]);
    let bop = match n.op() {
        "Add" => BinaryOp::Add,
        "Sub" => BinaryOp::Sub,
        "Mul" => BinaryOp::Mul,
        "Div" => BinaryOp::Div,
        _ => BinaryOp::Max,
    };
    let k = Broadcast { op: bop, shape: sh, rank, a, b: bs, out: o };
    let id = b.add(&n.out0, out, false);
    let (x, y) = (n.ins[0], n.ins[1]);
    b.push(
        fusion,
        n.name(),
        vec![x, y],
        vec![id],
        vec![],
        Step::Binary(Binary { k, a: Loc::Value(x), b: Loc::Value(y), out: Loc::Value(id) }),
    );
    Ok(())
}

impl Op for Binary {
    const KIND: &'static str = "binary";

    fn locs(&mut self, f: &mut dyn FnMut(&mut Loc)) {
        let Self { k: _, a, b, out } = self;
        [a, b, out].into_iter().for_each(f);
    }

    unsafe fn run(&self, cx: &Ctx<'_>) -> Result<(), OutOfRange> {
        let Self { k, a, b, out } = self;
        let bases = SharedPtrs([cx.r(*a), cx.r(*b), cx.r(*out)]);
        cx.spread(k.len(), &|p, parts| {
            let [a, b, o] = bases.get();
            if let Some((k, off)) = k.part(p, parts) {
                // SAFETY: parts write disjoint outer slices of the planned output (the caller's).
                unsafe { k.run(a.offset(off[0]), b.offset(off[1]), (o as *mut f32).offset(off[2])) };
            }
        });
        Ok(())
    }
}

#[inline(always)]
fn apply(op: BinaryOp, x: f32, y: f32) -> f32 {
    match op {
        BinaryOp::Add => x + y,
        BinaryOp::Sub => x - y,
        BinaryOp::Mul => x * y,
        BinaryOp::Div => x / y,
        BinaryOp::Max => x.max(y),
    }
}

#[inline(always)]
unsafe fn binary_row<const OP: u8>(a: *const f32, sa: isize, b: *const f32, sb: isize, out: *mut f32, n: usize) {
    let op = match OP {
        0 => BinaryOp::Add,
        1 => BinaryOp::Sub,
        2 => BinaryOp::Mul,
        3 => BinaryOp::Div,
        _ => BinaryOp::Max,
    };
    // SAFETY: the caller guarantees n elements at the given strides.
    unsafe {
        if sa == 1 && sb == 1 {
            let (a, b, o) = (
                std::slice::from_raw_parts(a, n),
                std::slice::from_raw_parts(b, n),
                std::slice::from_raw_parts_mut(out, n),
            );
            for i in 0..n {
                o[i] = apply(op, a[i], b[i]);
            }
        } else if sa == 1 && sb == 0 {
            let (a, y, o) = (std::slice::from_raw_parts(a, n), *b, std::slice::from_raw_parts_mut(out, n));
            for i in 0..n {
                o[i] = apply(op, a[i], y);
            }
        } else if sa == 0 && sb == 1 {
            let (x, b, o) = (*a, std::slice::from_raw_parts(b, n), std::slice::from_raw_parts_mut(out, n));
            for i in 0..n {
                o[i] = apply(op, x, b[i]);
            }
        } else {
            for i in 0..n as isize {
                *out.offset(i) = apply(op, *a.offset(i * sa), *b.offset(i * sb));
            }
        }
    }
}

impl Broadcast {
    /// Elements written.
    pub(crate) fn len(&self) -> usize {
        self.shape[..self.rank].iter().product()
    }

    /// Part `p` of `parts` (split along the outermost dimension) with the element offsets of
    /// `a`, `b` and `out`; `None` when the part is empty.
    pub(crate) fn part(&self, p: usize, parts: usize) -> Option<(Self, [isize; 3])> {
        let (n, lo) = outer_part(self.shape[0], p, parts);
        let mut k = *self;
        k.shape[0] = n;
        let lo = lo as isize;
        (n > 0).then_some((k, [lo * self.a[0], lo * self.b[0], lo * self.out[0]]))
    }

    /// # Safety
    /// Operands must cover every offset their strides reach; `out` may alias `a` or `b` only
    /// where the element read and written are the same.
    #[inline(always)]
    pub(crate) unsafe fn run(&self, a: *const f32, b: *const f32, out: *mut f32) {
        let r = self.rank;
        let (n, sa, sb) = (self.shape[r - 1], self.a[r - 1], self.b[r - 1]);
        let row = match self.op {
            BinaryOp::Add => binary_row::<0>,
            BinaryOp::Sub => binary_row::<1>,
            BinaryOp::Mul => binary_row::<2>,
            BinaryOp::Div => binary_row::<3>,
            BinaryOp::Max => binary_row::<4>,
        };
        for_outer(&self.shape, r, [&self.a, &self.b, &self.out], |[oa, ob, oo]| {
            // SAFETY: offsets inside the operands (caller); out rows are contiguous.
            unsafe { row(a.offset(oa), sa, b.offset(ob), sb, out.offset(oo), n) };
        });
    }
}
