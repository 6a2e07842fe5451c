//! A 3x3 stride-1 convolution by Winograd's algorithm as a step of the plan ([`WinogradConv`]):
//! per image, the input transform, one product per tile position, the output transform with the
//! bias, shortcut and ReLU folded in, spread over the pool by blocks of tiles or by channels and
//! positions. The transforms and the sizes are [`crate::native::linalg::winograd`]'s; Conv's
//! lowering (`super::conv`) plans this step for the convolutions it pays off on.
//!
//! It must never allocate or read outside the buffers the planner sized
//! ([`Winograd::transformed_len`], [`Winograd::products_len`]).

use super::{Ctx, Folded, Loc, Op, OutOfRange};
use crate::native::linalg::gemm::{Epilogue, Operand, gemm};
use crate::native::linalg::int8::{self, QuantizedWeights};
use crate::native::linalg::panel::Packed;
use crate::native::linalg::pool::SharedPtrs;
use crate::native::linalg::winograd::{PositionWeights, Winograd};

/// A 3x3 stride-1 convolution with padding 1 by Winograd F(2x2, 3x3) (see [`Winograd`]); planned
/// by Conv's lowering (`super::conv`) for the convolutions it pays off on.
#[derive(Debug)]
pub(crate) struct WinogradConv {
    pub(crate) conv: Winograd,
    pub(crate) batch: usize,
    /// Its bias, and the shortcut and ReLU later nodes folded in.
    pub(crate) fold: Folded,
    pub(crate) x: Loc,
    pub(crate) out: Loc,
    /// The transformed input and the products (one per tile position).
    pub(crate) transformed: Loc,
    pub(crate) products: Loc,
}

impl Op for WinogradConv {
    const KIND: &'static str = "conv_winograd";

    fn kind(&self) -> &'static str {
        match (&self.conv.weights, self.conv.out_tile) {
            (PositionWeights::F32(_), 4) => "conv_winograd-f4",
            (PositionWeights::F32(_), _) => Self::KIND,
            (PositionWeights::Int8(_), _) => "conv_winograd-int8",
        }
    }

    /// The convolution's multiply-adds, not the fewer it does.
    fn macs(&self) -> u64 {
        let Self { conv, batch, .. } = self;
        (batch * conv.cout * conv.cin * 9 * conv.h * conv.w) as u64
    }

    unsafe fn run(&self, cx: &Ctx<'_>) -> Result<(), OutOfRange> {
        let Self { conv, batch, fold: Folded { bias, relu, residual }, x, out, transformed, products } = self;
        let (th, batch, relu) = (cx.th, *batch, *relu);
        let (bias, residual) = (bias.map(|l| cx.r(l)), residual.map(|l| cx.r(l)));
        let (x, out, transformed, products) = (cx.r(*x), cx.w(*out), cx.w(*transformed), cx.w(*products));
        let nr = conv.nr;
        let (plane_in, plane_out) = (conv.cin * conv.h * conv.w, conv.cout * conv.h * conv.w);
        let (stride, pstride) = (conv.transformed_stride(nr), conv.products_stride());
        let parts = th.pool.threads();
        let layout = conv.layout();
        // Position p's product of one block (tiles `n` wide), on thread `t`.
        let product = |v: *const f32, m: *mut f32, n: usize, p: usize, t: usize| {
            // SAFETY: position p's matrices inside the block's buffers (the caller's SAFETY); an
            // int8 product runs on thread t's int8 buffer, which no f32 product of this step uses
            // (the lowering checked that it holds `cin` channels).
            unsafe {
                match &conv.weights {
                    PositionWeights::F32(w) => gemm(
                        th.kind,
                        conv.cout,
                        n,
                        conv.cin,
                        Operand::Packed(&w[p]),
                        Operand::Panels { ptr: v.add(p * stride), rows: n, k: conv.cin, nr },
                        m.add(p * pstride),
                        n,
                        &Epilogue::default(),
                        &th.pool,
                        &th.scratch,
                        Some(t),
                    ),
                    PositionWeights::Int8(w) => int8::conv1x1_on_thread(
                        th.kind,
                        &w[p],
                        v.add(p * stride),
                        n,
                        m.add(p * pstride),
                        &int8::Epilogue::NONE,
                        th.scratch.int8_block(t),
                    ),
                }
            }
        };
        for i in 0..batch {
            // SAFETY: image i of the planned batch; tasks write disjoint rows, products, planes or
            // per-thread buffers (the comments at each pool run).
            unsafe {
                let xi = x.add(i * plane_in);
                let bases = SharedPtrs([xi, transformed as *const f32, products as *const f32]);
                let outs = SharedPtrs([
                    out.add(i * plane_out) as *const f32,
                    residual.map_or(std::ptr::null(), |r| r.add(i * plane_out)),
                    bias.unwrap_or(std::ptr::null()),
                ]);
                if conv.blocked() {
                    // Block b on thread t, in thread t's buffers.
                    th.pool.run(conv.blocks(), &|b, t| {
                        let [x, v, m] = bases.get();
                        let [o, res, bias] = outs.get();
                        let (v, m) = (
                            (v as *mut f32).add(t * conv.transformed_len(nr)),
                            (m as *mut f32).add(t * conv.products_len()),
                        );
                        let tiles = conv.block_tiles(b);
                        conv.transform_input(x, v, 0..conv.cin, tiles.clone(), layout);
                        (0..conv.positions()).for_each(|p| product(v, m, tiles.len(), p, t));
                        conv.transform_output(
                            m,
                            o as *mut f32,
                            0..conv.cout,
                            tiles,
                            (!bias.is_null()).then_some(bias),
                            (!res.is_null()).then_some(res),
                            relu,
                        );
                    });
                    continue;
                }
                let tiles = conv.block_tiles(0);
                let per = conv.cin.div_ceil(parts);
                // Disjoint input channels per task.
                th.pool.run(parts, &|p, _| {
                    let [x, v, _] = bases.get();
                    conv.transform_input(
                        x,
                        v as *mut f32,
                        p * per..((p + 1) * per).min(conv.cin),
                        tiles.clone(),
                        layout,
                    );
                });
                // One product per task, on the task's own thread and packing slot; the products write
                // disjoint position matrices.
                th.pool.run(conv.positions(), &|p, t| {
                    let [_, v, m] = bases.get();
                    product(v, m as *mut f32, tiles.len(), p, t);
                });
                let per = conv.cout.div_ceil(parts);
                // Disjoint output planes per task.
                th.pool.run(parts, &|p, _| {
                    let [o, res, bias] = outs.get();
                    let [_, _, m] = bases.get();
                    conv.transform_output(
                        m,
                        o as *mut f32,
                        p * per..((p + 1) * per).min(conv.cout),
                        tiles.clone(),
                        (!bias.is_null()).then_some(bias),
                        (!res.is_null()).then_some(res),
                        relu,
                    );
                });
            }
        }
        Ok(())
    }

    fn locs(&mut self, f: &mut dyn FnMut(&mut Loc)) {
        let Self { conv: _, batch: _, fold, x, out, transformed, products } = self;
        for l in [x, out, transformed, products] {
            f(l);
        }
        fold.locs(f);
    }

    fn folded(&self) -> Option<&Folded> {
        Some(&self.fold)
    }

    fn folded_mut(&mut self) -> Option<&mut Folded> {
        Some(&mut self.fold)
    }

    fn weights(&mut self, f: &mut dyn FnMut(&mut Packed)) {
        if let PositionWeights::F32(w) = &mut self.conv.weights {
            w.iter_mut().for_each(f);
        }
    }

    fn int8_bytes(&self) -> usize {
        match &self.conv.weights {
            PositionWeights::F32(_) => 0,
            PositionWeights::Int8(w) => w.iter().map(QuantizedWeights::bytes).sum(),
        }
    }
}
