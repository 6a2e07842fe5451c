//! Element-wise functions of one input: ReLU, negation, square root, sine, cosine, sigmoid (by
//! the vectorisable `exp`). A ReLU right after a product or convolution whose output it alone
//! reads is no step: it is folded into that step's epilogue.
//!
//! It must never allocate; the element ranges are split across the pool.

use super::Loc;
use super::fuse::{Fusion, fold_relu, single_reader_open};
use super::lowering::{Builder, Node, PlanError};
use super::{Ctx, Op, OutOfRange, Step};
use crate::native::linalg::kernels::{exp, outer_part};
use crate::native::linalg::pool::SharedPtrs;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum UnaryOp {
    Relu,
    Neg,
    Sqrt,
    Sin,
    Cos,
    Sigmoid,
}

/// `out = op(x)` over `len` contiguous elements.
#[derive(Debug)]
pub(crate) struct Unary {
    op: UnaryOp,
    x: Loc,
    out: Loc,
    len: usize,
}

pub(crate) fn lower(b: &mut Builder, fusion: &mut Fusion<'_>, n: &Node<'_>) -> Result<(), PlanError> {
    n.need(1)?;
    n.f32_in(b, 0)?;
    if n.op() == "Relu"
        && let Some(open) = single_reader_open(b, fusion, n.node, n.ins[0])
    {
        fold_relu(b, fusion, open, n.ins[0], &n.out0);
        return Ok(());
    }
    let uop = match n.op() {
        "Relu" => UnaryOp::Relu,
        "Neg" => UnaryOp::Neg,
        "Sqrt" => UnaryOp::Sqrt,
        "Sin" => UnaryOp::Sin,
        "Cos" => UnaryOp::Cos,
        _ => UnaryOp::Sigmoid,
    };
    let sh = n.shape(b, 0);
    let len = sh.iter().product();
    let id = b.add(&n.out0, sh, false);
    let x = n.ins[0];
    b.push(
        fusion,
        n.name(),
        vec![x],
        vec![id],
        vec![],
        Step::Unary(Unary { op: uop, x: Loc::Value(x), out: Loc::Value(id), len }),
    );
    Ok(())
}

impl Op for Unary {
    const KIND: &'static str = "unary";

    fn locs(&mut self, f: &mut dyn FnMut(&mut Loc)) {
        let Self { op: _, x, out, len: _ } = self;
        [x, out].into_iter().for_each(f);
    }

    unsafe fn run(&self, cx: &Ctx<'_>) -> Result<(), OutOfRange> {
        let Self { op, x, out, len } = self;
        let bases = SharedPtrs([cx.r(*x), cx.r(*out)]);
        cx.spread(*len, &|p, parts| {
            let [x, o] = bases.get();
            let (n, lo) = outer_part(*len, p, parts);
            // SAFETY: parts write disjoint element ranges of the planned operands (the caller's).
            unsafe { unary(*op, x.add(lo), (o as *mut f32).add(lo), n) };
        });
        Ok(())
    }
}

/// # Safety
/// `x` and `out` hold `n` elements (they may be the same buffer).
pub(crate) unsafe fn unary(op: UnaryOp, x: *const f32, out: *mut f32, n: usize) {
    // SAFETY: caller.
    unsafe {
        for i in 0..n {
            let v = *x.add(i);
            *out.add(i) = match op {
                UnaryOp::Relu => v.max(0.0),
                UnaryOp::Neg => -v,
                UnaryOp::Sqrt => v.sqrt(),
                UnaryOp::Sin => v.sin(),
                UnaryOp::Cos => v.cos(),
                UnaryOp::Sigmoid => 1.0 / (1.0 + exp(-v)),
            };
        }
    }
}
