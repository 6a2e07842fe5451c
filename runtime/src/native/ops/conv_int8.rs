//! 1x1 stride-1 convolutions in 8-bit integers ([`crate::native::linalg::int8`]): what Conv's lowering
//! plans instead of a float product when the plan is loaded with
//! [`WeightPrecision::Int8`](crate::native::WeightPrecision::Int8). A bias, the ResNet shortcut
//! Add and a ReLU that follow are folded into the step, as in f32.
//!
//! It must never allocate: the quantized image lives in the pool threads' packing buffers.

use super::Loc;
use super::{Ctx, Folded, Op, OutOfRange};
use crate::native::linalg::int8::{Epilogue, QuantizedWeights, conv1x1};

/// A 1x1 convolution by int8 weights over `batch` images of `hw` pixels.
#[derive(Debug)]
pub(crate) struct ConvInt8 {
    pub(crate) batch: usize,
    pub(crate) hw: usize,
    pub(crate) weights: QuantizedWeights,
    pub(crate) fold: Folded,
    pub(crate) x: Loc,
    pub(crate) out: Loc,
}

impl Op for ConvInt8 {
    const KIND: &'static str = "conv-int8";

    fn macs(&self) -> u64 {
        (self.batch * self.weights.rows() * self.weights.depth() * self.hw) as u64
    }

    unsafe fn run(&self, cx: &Ctx<'_>) -> Result<(), OutOfRange> {
        let Self { batch, hw, weights, fold: Folded { bias, relu, residual }, x, out } = self;
        let (th, hw) = (cx.th, *hw);
        let (bias, residual) = (bias.map(|l| cx.r(l)), residual.map(|l| cx.r(l)));
        let (x, out) = (cx.r(*x), cx.w(*out));
        let (cin, cout) = (weights.depth(), weights.rows());
        for i in 0..*batch {
            // SAFETY: image i of the planned batch; the lowering checked that the block fits the
            // threads' int8 buffers, and each pool task uses its own thread's.
            unsafe {
                let ep = Epilogue { bias, residual: residual.map(|p| p.add(i * cout * hw)), relu: *relu };
                conv1x1(th.kind, weights, x.add(i * cin * hw), hw, out.add(i * cout * hw), &ep, &th.pool, &|t| {
                    th.scratch.int8_block(t)
                });
            }
        }
        Ok(())
    }

    fn locs(&mut self, f: &mut dyn FnMut(&mut Loc)) {
        let Self { batch: _, hw: _, weights: _, fold, x, out } = self;
        f(x);
        f(out);
        fold.locs(f);
    }

    fn folded(&self) -> Option<&Folded> {
        Some(&self.fold)
    }

    fn folded_mut(&mut self) -> Option<&mut Folded> {
        Some(&mut self.fold)
    }

    fn int8_bytes(&self) -> usize {
        self.weights.bytes()
    }
}
