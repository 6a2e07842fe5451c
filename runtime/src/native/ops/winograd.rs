//! 3x3 stride-1 convolutions by Winograd's F(2x2, 3x3): each 2x2 block of outputs from a 4x4
//! input tile with 16 products per (output, input) channel pair instead of 36, i.e. 2.25x fewer
//! multiply-adds than im2col; or, for images of at least 64 tiles of 4x4 in a plan whose products
//! here are f32, by F(4x4, 3x3) (`super::winograd_f4`: 36 products for 16 outputs, 4x fewer).
//! The image is transformed into one matrix per tile position (channels x tiles, written in the
//! product's panel layout), multiplied by the transformed weight matrices packed at load, and
//! transformed back with bias, shortcut and ReLU. In a plan loaded with
//! [`WeightPrecision::Int8Winograd`] the 16 products are int8 ones ([`crate::native::int8`]):
//! each position's weights quantized per output channel, its transformed input per tile.
//!
//! Why not F(4x4) everywhere: its 36 transformed weight matrices are 2.25x F(2x2)'s 16, which on
//! a small image (ResNet's 16x16 and 8x8 stages, 512 channels) are streamed for a few tiles each
//! and cost more than the products they save; its transforms round about six times more (still
//! within the plan's 1e-4); and its range is too wide for int8 products.
//!
//! It must never allocate or read outside the buffers the planner sized
//! ([`Winograd::transformed_len`], [`Winograd::products_len`]).

// The transforms index tile rows, columns and lanes by the same counters; iterator forms would hide
// the 4x4 structure of B^T d B.
#![allow(clippy::needless_range_loop)]

use super::winograd_f4;
use super::{Ctx, Folded, Op, OutOfRange};
use crate::native::arena::Loc;
use crate::native::gemm::{Epilogue, Operand, gemm};
use crate::native::int8::{self, QuantizedWeights};
use crate::native::isa::{KernelKind, multiversion};
use crate::native::panel::{Packed, PanelRow, WeightPrecision};
use crate::native::pool::SharedPtrs;

/// Tile positions of F(2x2): a 4x4 input tile.
pub(crate) const POSITIONS: usize = 16;
/// F(4x4) pays off from this many 4x4 tiles (a 32x32 image) on: below, its weights outweigh it.
const F4_MIN_TILES: usize = 64;
/// The widest panel of any kernel (AVX-512's 32 columns).
pub(crate) const MAX_LANES: usize = 32;
/// One cache line, in floats.
const SKEW: usize = 16;

/// One planned Winograd convolution (padding 1 on every side, so the output is `h x w`).
#[derive(Debug)]
pub(crate) struct Winograd {
    pub(crate) cin: usize,
    pub(crate) cout: usize,
    pub(crate) h: usize,
    pub(crate) w: usize,
    /// Outputs per tile side: 2 for F(2x2, 3x3), 4 for F(4x4, 3x3).
    pub(crate) out_tile: usize,
    /// `G g G^T` for each tile position, (cout x cin).
    pub(crate) weights: PositionWeights,
    /// Tiles per block: every tile at once (three passes over the image, each on the whole
    /// pool), or blocks small enough that one block's transformed input and products stay in L2,
    /// each block done start to end by one thread (see [`Self::plan_blocks`]).
    pub(crate) block: usize,
    /// Width of the panels the input transform writes and the products read: the kernel's NR,
    /// or 16 on AVX-512 for images of at most 16 tiles ([`Self::narrow_for`]).
    pub(crate) nr: usize,
    /// The instruction set the transforms are compiled for (they are vectorised over lanes).
    kind: KernelKind,
}

/// The transformed weight matrices (one per tile position), as the products read them.
#[derive(Debug)]
pub(crate) enum PositionWeights {
    /// Packed as the f32 product's left operand.
    F32(Vec<Packed>),
    /// Quantized per output channel; the transformed input is then written as rows
    /// ([`Layout::Rows`]) and quantized per tile by each product.
    Int8(Vec<QuantizedWeights>),
}

/// How the input transform lays out each position's matrix of channels x tiles.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Layout {
    /// The f32 product's panels of this many tiles.
    Panels(usize),
    /// One row of the block's tiles per input channel (what an int8 product quantizes).
    Rows,
}

impl Winograd {
    /// The output tile for an `h x w` image at `precision`: 4 where F(4x4) pays off and its
    /// products are f32, else 2.
    pub(crate) fn out_tile_for(precision: WeightPrecision, h: usize, w: usize) -> usize {
        let f32_products = matches!(precision, WeightPrecision::F32 | WeightPrecision::F16 | WeightPrecision::Int8);
        if f32_products && h.div_ceil(4) * w.div_ceil(4) >= F4_MIN_TILES { 4 } else { 2 }
    }

    /// Transforms `weights` (cout, cin, 3, 3) for inputs of `h x w` by F(`out_tile` x
    /// `out_tile`, 3x3); f64 inside, so the transformed weights carry no more than f32 rounding.
    /// `precision` Int8Winograd quantizes them (F(2x2) only; F16 is applied later, to every
    /// packed weight of the plan alike).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        kind: KernelKind,
        precision: WeightPrecision,
        out_tile: usize,
        weights: &[f32],
        cout: usize,
        cin: usize,
        h: usize,
        w: usize,
    ) -> Self {
        assert!(
            out_tile == 2 || (out_tile == 4 && precision != WeightPrecision::Int8Winograd),
            "F({out_tile}) at {precision}"
        );
        let positions = (out_tile + 2) * (out_tile + 2);
        let mut u = vec![vec![0.0f32; cout * cin]; positions];
        for o in 0..cout {
            for i in 0..cin {
                let g = &weights[(o * cin + i) * 9..(o * cin + i) * 9 + 9];
                if out_tile == 4 {
                    for (p, v) in winograd_f4::transform_weights(g).into_iter().enumerate() {
                        u[p][o * cin + i] = v as f32;
                    }
                    continue;
                }
                let g = |r: usize, c: usize| f64::from(g[r * 3 + c]);
                // G g: 4 x 3.
                let mut gg = [[0.0f64; 3]; 4];
                for c in 0..3 {
                    gg[0][c] = g(0, c);
                    gg[1][c] = 0.5 * (g(0, c) + g(1, c) + g(2, c));
                    gg[2][c] = 0.5 * (g(0, c) - g(1, c) + g(2, c));
                    gg[3][c] = g(2, c);
                }
                for (r, row) in gg.iter().enumerate() {
                    let t = [row[0], 0.5 * (row[0] + row[1] + row[2]), 0.5 * (row[0] - row[1] + row[2]), row[2]];
                    for (c, v) in t.iter().enumerate() {
                        u[r * 4 + c][o * cin + i] = *v as f32;
                    }
                }
            }
        }
        let weights = match precision {
            WeightPrecision::Int8Winograd => {
                PositionWeights::Int8(u.iter().map(|m| QuantizedWeights::new(m, cout, cin)).collect())
            }
            WeightPrecision::F32 | WeightPrecision::F16 | WeightPrecision::Int8 => {
                PositionWeights::F32(u.iter().map(|m| Packed::lhs(kind, m, cout, cin)).collect())
            }
        };
        let mut conv = Self { cin, cout, h, w, out_tile, weights, block: 0, nr: kind.nr(), kind };
        conv.block = conv.tiles();
        conv
    }

    /// Chooses blocks of tiles for `threads`: when the image has enough tiles for at least two
    /// blocks per thread, blocks of about 512 KB of transformed input (whole panels of `nr`), so
    /// that input, products and the weights of a position stay in a 2 MB L2 together (1 MB
    /// blocks left layer1 and layer2.0 of the CLIP trunk 25% slower);
    /// otherwise one block of all tiles (a small image: the products then split across the pool
    /// by position instead).
    pub(crate) fn plan_blocks(&mut self, threads: usize, nr: usize) {
        let tiles = self.tiles();
        let budget = (1 << 17) / (self.positions() * self.cin.max(self.cout));
        let block = (budget / nr).max(1) * nr;
        self.block = if threads > 1 && tiles >= 2 * threads * block { block } else { tiles };
    }

    /// Products on 16-wide panels when the whole image is at most 16 tiles and the kernel has
    /// them: ResNet's last 8x8 images have 16, which left half of every 32-wide panel padding.
    pub(crate) fn narrow_for(&mut self, kind: KernelKind) {
        if kind == KernelKind::Avx512 && self.tiles() <= 16 {
            self.nr = 16;
        }
    }

    pub(crate) fn tiles(&self) -> usize {
        self.h.div_ceil(self.out_tile) * self.w.div_ceil(self.out_tile)
    }

    /// Tile positions: 16 for F(2x2), 36 for F(4x4).
    pub(crate) fn positions(&self) -> usize {
        (self.out_tile + 2) * (self.out_tile + 2)
    }

    /// Blocks of [`Self::block`] tiles.
    pub(crate) fn blocks(&self) -> usize {
        self.tiles().div_ceil(self.block)
    }

    /// Whether each block runs on one thread (more than one block).
    pub(crate) fn blocked(&self) -> bool {
        self.blocks() > 1
    }

    /// Floats from one position's transformed input to the next (panels of `nr` tiles of one
    /// block). The positions are read and written side by side; one cache line of skew keeps
    /// them out of the same cache sets when a matrix's size is a power of two (128 x 1024 here,
    /// which cost layer2.0's convolution 2x).
    pub(crate) fn transformed_stride(&self, nr: usize) -> usize {
        self.cin * self.block.div_ceil(nr) * nr + SKEW
    }

    /// Floats from one position's product to the next (cout x block tiles, skewed likewise).
    pub(crate) fn products_stride(&self) -> usize {
        self.cout * self.block + SKEW
    }

    /// Floats of one block's transformed input (16 panel matrices of channels x tiles).
    pub(crate) fn transformed_len(&self, nr: usize) -> usize {
        self.positions() * self.transformed_stride(nr)
    }

    /// Floats of one block's products (cout x tiles each, one per position).
    pub(crate) fn products_len(&self) -> usize {
        self.positions() * self.products_stride()
    }

    /// The tiles of block `b`.
    pub(crate) fn block_tiles(&self, b: usize) -> std::ops::Range<usize> {
        let t0 = b * self.block;
        t0..(t0 + self.block).min(self.tiles())
    }

    /// The layout the products read: panels of [`Self::nr`] tiles, or rows for int8 products.
    pub(crate) fn layout(&self) -> Layout {
        match self.weights {
            PositionWeights::F32(_) => Layout::Panels(self.nr),
            PositionWeights::Int8(_) => Layout::Rows,
        }
    }

    /// `B^T d B` of tiles `tiles` (within one block) of input channels `channels` of one image
    /// `x (cin, h, w)`, into `v`: position p's matrix at `p * transformed_stride(nr)`, with the
    /// block's tiles as columns, laid out as `layout` says (rows at the stride of [`Self::nr`]).
    ///
    /// # Safety
    /// `x` holds `cin * h * w` values, `v` [`Self::transformed_len`] (of `layout`'s `nr`, or of
    /// [`Self::nr`] for rows); tasks on disjoint channel ranges write disjoint rows.
    pub(crate) unsafe fn transform_input(
        &self,
        x: *const f32,
        v: *mut f32,
        channels: std::ops::Range<usize>,
        tiles: std::ops::Range<usize>,
        layout: Layout,
    ) {
        // SAFETY: forwarded.
        unsafe { input_transform(self.kind, self, x, v, channels, tiles, layout) }
    }

    /// See [`Self::transform_input`].
    #[inline(always)]
    unsafe fn transform_input_body(
        &self,
        x: *const f32,
        v: *mut f32,
        channels: std::ops::Range<usize>,
        tiles: std::ops::Range<usize>,
        layout: Layout,
    ) {
        if self.out_tile == 4 {
            // Only f32 products take F(4x4) (`new`), and they read panels.
            if let Layout::Panels(nr) = layout {
                // SAFETY: forwarded.
                unsafe { winograd_f4::transform_input(self, x, v, channels, tiles, nr) };
            }
            return;
        }
        let (h, w) = (self.h, self.w);
        let tw = w.div_ceil(2);
        let first = tiles.start;
        let tiles = tiles.len();
        // Panels are written whole (their padding lanes are zero); rows in runs of MAX_LANES.
        let (lanes, stride) = match layout {
            Layout::Panels(nr) => (nr.min(MAX_LANES), self.transformed_stride(nr)),
            Layout::Rows => (MAX_LANES, self.transformed_stride(self.nr)),
        };
        let panels = tiles.div_ceil(lanes);
        for ci in channels {
            // SAFETY: plane ci of the image (caller).
            let plane = unsafe { std::slice::from_raw_parts(x.add(ci * h * w), h * w) };
            // SAFETY: row ci of each position's panels lies inside `v` (caller); each cursor
            // writes `panels * nr` lanes.
            let mut rows: Option<[PanelRow; POSITIONS]> = match layout {
                Layout::Panels(nr) => {
                    Some(std::array::from_fn(|p| unsafe { PanelRow::new(v.add(p * stride), ci, self.cin, tiles, nr) }))
                }
                Layout::Rows => None,
            };
            let (mut ty, mut tx) = (first / tw, first % tw);
            // One panel of tiles at a time: gather the 4x4 inputs lane by lane, transform all lanes
            // at once (the compiler vectorises over them), then write each position's lanes.
            for pi in 0..panels {
                let mut d = [[[0.0f32; MAX_LANES]; 4]; 4];
                let count = lanes.min(tiles - pi * lanes);
                #[cfg(target_arch = "x86_64")]
                if self.kind == KernelKind::Avx512 {
                    // SAFETY: AVX-512 was detected at load; the plane holds h x w values.
                    unsafe { gather_avx512(plane, h, w, tw, (ty, tx), count, &mut d) };
                    let t = ty * tw + tx + count;
                    (ty, tx) = (t / tw, t % tw);
                } else {
                    gather(plane, h, w, tw, (&mut ty, &mut tx), count, &mut d);
                }
                #[cfg(not(target_arch = "x86_64"))]
                gather(plane, h, w, tw, (&mut ty, &mut tx), count, &mut d);
                // B^T d, then (.) B, per lane.
                let mut o = [[0.0f32; MAX_LANES]; POSITIONS];
                for c in 0..4 {
                    for l in 0..MAX_LANES {
                        let (a, b, e, f) = (d[0][c][l], d[1][c][l], d[2][c][l], d[3][c][l]);
                        d[0][c][l] = a - e;
                        d[1][c][l] = b + e;
                        d[2][c][l] = e - b;
                        d[3][c][l] = b - f;
                    }
                }
                for (r, t) in d.iter().enumerate() {
                    for l in 0..MAX_LANES {
                        o[r * 4][l] = t[0][l] - t[2][l];
                        o[r * 4 + 1][l] = t[1][l] + t[2][l];
                        o[r * 4 + 2][l] = t[2][l] - t[1][l];
                        o[r * 4 + 3][l] = t[1][l] - t[3][l];
                    }
                }
                match &mut rows {
                    Some(rows) => rows.iter_mut().zip(&o).for_each(|(row, o)| row.copy(&o[..lanes])),
                    None => {
                        for (p, o) in o.iter().enumerate() {
                            // SAFETY: lanes pi * lanes .. + count of row ci of position p lie
                            // inside `v` (cin rows of `tiles` fit in a stride; the caller).
                            unsafe {
                                std::ptr::copy_nonoverlapping(
                                    o.as_ptr(),
                                    v.add(p * stride + ci * tiles + pi * lanes),
                                    count,
                                )
                            };
                        }
                    }
                }
            }
        }
    }

    /// `A^T m A` of tiles `tiles` (within one block) of output channels `channels` from the
    /// block's products `m`, plus the bias and the shortcut, then ReLU, into `out (cout, h, w)`.
    ///
    /// # Safety
    /// `m` holds [`Self::products_len`] values, `out` and `residual` `cout * h * w`, `bias`
    /// `cout`; tasks on disjoint channel ranges write disjoint planes.
    #[allow(clippy::too_many_arguments)]
    pub(crate) unsafe fn transform_output(
        &self,
        m: *const f32,
        out: *mut f32,
        channels: std::ops::Range<usize>,
        tiles: std::ops::Range<usize>,
        bias: Option<*const f32>,
        residual: Option<*const f32>,
        relu: bool,
    ) {
        // SAFETY: forwarded.
        unsafe { output_transform(self.kind, self, m, out, channels, tiles, bias, residual, relu) }
    }

    /// See [`Self::transform_output`].
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    unsafe fn transform_output_body(
        &self,
        m: *const f32,
        out: *mut f32,
        channels: std::ops::Range<usize>,
        tiles: std::ops::Range<usize>,
        bias: Option<*const f32>,
        residual: Option<*const f32>,
        relu: bool,
    ) {
        if self.out_tile == 4 {
            // SAFETY: forwarded.
            unsafe { winograd_f4::transform_output(self, m, out, channels, tiles, bias, residual, relu) };
            return;
        }
        let (h, w) = (self.h, self.w);
        let tw = w.div_ceil(2);
        let per = self.products_stride();
        for co in channels {
            // SAFETY (block): plane co of out / residual, row co of each product (caller).
            unsafe {
                let b = bias.map_or(0.0, |b| *b.add(co));
                let o = out.add(co * h * w);
                let res = residual.map(|r| r.add(co * h * w));
                let src = m.add(co * tiles.len());
                #[cfg(target_arch = "x86_64")]
                if self.kind == KernelKind::Avx512 {
                    output_avx512(src, per, o, res, b, relu, (h, w), tiles.clone());
                    continue;
                }
                for (i, t) in tiles.clone().enumerate() {
                    let (ty, tx) = (t / tw, t % tw);
                    {
                        let g = |p: usize| *src.add(p * per + i);
                        // A^T m, then (.) A.
                        // Written out, not `array::from_fn`: its closure is compiled apart, without
                        // this kernel copy's target features.
                        let s0 = [g(0) + g(4) + g(8), g(1) + g(5) + g(9), g(2) + g(6) + g(10), g(3) + g(7) + g(11)];
                        let s1 = [g(4) - g(8) - g(12), g(5) - g(9) - g(13), g(6) - g(10) - g(14), g(7) - g(11) - g(15)];
                        let y = [
                            [s0[0] + s0[1] + s0[2], s0[1] - s0[2] - s0[3]],
                            [s1[0] + s1[1] + s1[2], s1[1] - s1[2] - s1[3]],
                        ];
                        for (dy, row) in y.iter().enumerate() {
                            let yy = 2 * ty + dy;
                            if yy >= h {
                                continue;
                            }
                            for (dx, &val) in row.iter().enumerate() {
                                let xx = 2 * tx + dx;
                                if xx >= w {
                                    continue;
                                }
                                let i = yy * w + xx;
                                let mut val = val + b;
                                if let Some(r) = res {
                                    val += *r.add(i);
                                }
                                *o.add(i) = if relu { val.max(0.0) } else { val };
                            }
                        }
                    }
                }
            }
        }
    }
}

multiversion! {
    /// [`Winograd::transform_input_body`] compiled for `kind`'s lanes: same operations, same bits.
    ///
    /// # Safety
    /// As [`Winograd::transform_input`].
    unsafe fn input_transform(
        conv: &Winograd,
        x: *const f32,
        v: *mut f32,
        channels: std::ops::Range<usize>,
        tiles: std::ops::Range<usize>,
        layout: Layout,
    ) {
        avx512 => Winograd::transform_input_body,
        avx2 => Winograd::transform_input_body,
        other => Winograd::transform_input_body,
    }
}

multiversion! {
    /// [`Winograd::transform_output_body`] compiled for `kind`'s lanes: same operations, same bits.
    ///
    /// # Safety
    /// As [`Winograd::transform_output`].
    unsafe fn output_transform(
        conv: &Winograd,
        m: *const f32,
        out: *mut f32,
        channels: std::ops::Range<usize>,
        tiles: std::ops::Range<usize>,
        bias: Option<*const f32>,
        residual: Option<*const f32>,
        relu: bool,
    ) {
        avx512 => Winograd::transform_output_body,
        avx2 => Winograd::transform_output_body,
        other => Winograd::transform_output_body,
    }
}

/// [`Winograd::transform_output`] of one output channel in AVX-512, 16 tiles of a tile row at a
/// time: the 16 positions' products of consecutive tiles lie side by side, and each output row's
/// pairs of columns are interleaved by permutes. The same operations in the same order as the
/// lane-by-lane loop, so the same bits.
///
/// # Safety
/// AVX-512F must be available; `src` is row `co` of the block's products (position p at
/// `p * per`), `o` and `res` plane `co` of `(h, w)`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn output_avx512(
    src: *const f32,
    per: usize,
    o: *mut f32,
    res: Option<*const f32>,
    b: f32,
    relu: bool,
    (h, w): (usize, usize),
    tiles: std::ops::Range<usize>,
) {
    use std::arch::x86_64::*;
    let first = |n: usize| -> __mmask16 { ((1u32 << n.min(16)) - 1) as __mmask16 };
    let lo = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
    let hi = _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
    let (bv, zero) = (_mm512_set1_ps(b), _mm512_setzero_ps());
    let tw = w.div_ceil(2);
    let (mut i, mut t) = (0, tiles.start);
    while t < tiles.end {
        let (ty, tx) = (t / tw, t % tw);
        let run = (tiles.end - t).min(tw - tx).min(16);
        // SAFETY: lanes i .. i + run of each position's row (caller).
        let g: [__m512; POSITIONS] =
            std::array::from_fn(|p| unsafe { _mm512_maskz_loadu_ps(first(run), src.add(p * per + i)) });
        let (add, sub) = (|a, b| _mm512_add_ps(a, b), |a, b| _mm512_sub_ps(a, b));
        // A^T m, then (.) A.
        let s0: [__m512; 4] = std::array::from_fn(|c| add(add(g[c], g[4 + c]), g[8 + c]));
        let s1: [__m512; 4] = std::array::from_fn(|c| sub(sub(g[4 + c], g[8 + c]), g[12 + c]));
        let y = [
            (add(add(s0[0], s0[1]), s0[2]), sub(sub(s0[1], s0[2]), s0[3])),
            (add(add(s1[0], s1[1]), s1[2]), sub(sub(s1[1], s1[2]), s1[3])),
        ];
        // Output columns 2 tx .. in this row: two per tile, the last cut by an odd width.
        let cols = (2 * run).min(w - 2 * tx);
        for (dy, (left, right)) in y.into_iter().enumerate() {
            let yy = 2 * ty + dy;
            if yy >= h {
                continue;
            }
            let at = yy * w + 2 * tx;
            for (k, idx) in [lo, hi].into_iter().enumerate() {
                if cols <= 16 * k {
                    break;
                }
                let mask = first(cols - 16 * k);
                let mut v = _mm512_add_ps(_mm512_permutex2var_ps(left, idx, right), bv);
                // SAFETY: the masked columns lie inside row yy of the planes (caller).
                unsafe {
                    if let Some(r) = res {
                        v = _mm512_add_ps(v, _mm512_maskz_loadu_ps(mask, r.add(at + 16 * k)));
                    }
                    if relu {
                        v = _mm512_max_ps(v, zero);
                    }
                    _mm512_mask_storeu_ps(o.add(at + 16 * k), mask, v);
                }
            }
        }
        i += run;
        t += run;
    }
}

/// The `T x T` input tiles of `count` consecutive tiles from tile `(ty, tx)` on (tiles `T - 2`
/// apart: F(2x2)'s 4x4, F(4x4)'s 6x6), lane by lane into `d[row][column][lane]` (zero outside the
/// image), advancing `(ty, tx)` past them.
#[inline(always)]
pub(crate) fn gather<const T: usize>(
    plane: &[f32],
    h: usize,
    w: usize,
    tw: usize,
    (ty, tx): (&mut usize, &mut usize),
    count: usize,
    d: &mut [[[f32; MAX_LANES]; T]; T],
) {
    let step = (T - 2) as isize;
    for l in 0..count {
        let (y0, x0) = (step * *ty as isize - 1, step * *tx as isize - 1);
        for (r, dr) in d.iter_mut().enumerate() {
            let y = y0 + r as isize;
            if y < 0 || y >= h as isize {
                continue;
            }
            let line = &plane[y as usize * w..(y as usize + 1) * w];
            if x0 >= 0 && x0 + T as isize <= w as isize {
                let s = &line[x0 as usize..x0 as usize + T];
                for c in 0..T {
                    dr[c][l] = s[c];
                }
            } else {
                for (c, e) in dr.iter_mut().enumerate() {
                    let xx = x0 + c as isize;
                    e[l] = if xx < 0 || xx >= w as isize { 0.0 } else { line[xx as usize] };
                }
            }
        }
        *tx += 1;
        if *tx == tw {
            *tx = 0;
            *ty += 1;
        }
    }
}

/// [`gather`] in AVX-512: the tiles of one tile row overlap by two columns, so column `c` of
/// their lanes is every other value of the image row from `2 tx - 1 + c` on. Each run of tiles
/// within a tile row loads the row once (masked to the image, so nothing outside it is read and
/// the padding is zero) and splits even and odd values by permutes: 16 loads and 16 permutes per
/// tile row of 32 lanes instead of 512 scalar moves. The same values, so the same bits.
///
/// # Safety
/// AVX-512F must be available; `count <= MAX_LANES`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn gather_avx512(
    plane: &[f32],
    h: usize,
    w: usize,
    tw: usize,
    (mut ty, mut tx): (usize, usize),
    count: usize,
    d: &mut [[[f32; MAX_LANES]; 4]; 4],
) {
    use std::arch::x86_64::*;
    // Lanes [lo, hi) of a 16-lane mask.
    let bits = |lo: isize, hi: isize| -> __mmask16 {
        let (lo, hi) = (lo.clamp(0, 16), hi.clamp(0, 16));
        if hi <= lo { 0 } else { (((1u32 << hi) - 1) & !((1u32 << lo) - 1)) as __mmask16 }
    };
    let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
    let odd = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
    let mut l = 0;
    while l < count {
        let run = (count - l).min(tw - tx);
        let x0 = 2 * tx as isize - 1;
        // Window values i = 0 .. 2 run + 2 (columns x0 + i), inside the row [0, w).
        let (lo, hi) = ((-x0).max(0), (2 * run as isize + 2).min(w as isize - x0));
        let halves = if run > 16 { 2 } else { 1 };
        for r in 0..4 {
            let y = 2 * ty as isize - 1 + r as isize;
            if y < 0 || y >= h as isize {
                continue; // d is zero there already
            }
            let line = plane.as_ptr().wrapping_add(y as usize * w).wrapping_offset(x0);
            for half in 0..halves {
                // Window values 32 half .. 32 half + 32 (and the same from 2 on, for columns 2, 3).
                let at = 32 * half as isize;
                // SAFETY: masked lanes lie inside row y of the plane; the others are not accessed.
                let (a0, a1, b0, b1) = unsafe {
                    (
                        _mm512_maskz_loadu_ps(bits(lo - at, hi - at), line.wrapping_offset(at)),
                        _mm512_maskz_loadu_ps(bits(lo - at - 16, hi - at - 16), line.wrapping_offset(at + 16)),
                        _mm512_maskz_loadu_ps(bits(lo - at - 2, hi - at - 2), line.wrapping_offset(at + 2)),
                        _mm512_maskz_loadu_ps(bits(lo - at - 18, hi - at - 18), line.wrapping_offset(at + 18)),
                    )
                };
                let lane = l + 16 * half;
                let keep = bits(0, run as isize - 16 * half as isize);
                let cols = [
                    _mm512_permutex2var_ps(a0, even, a1),
                    _mm512_permutex2var_ps(a0, odd, a1),
                    _mm512_permutex2var_ps(b0, even, b1),
                    _mm512_permutex2var_ps(b0, odd, b1),
                ];
                for (c, v) in cols.into_iter().enumerate() {
                    // SAFETY: lanes lane .. lane + 16 masked to the run, inside d's MAX_LANES.
                    unsafe { _mm512_mask_storeu_ps(d[r][c].as_mut_ptr().add(lane), keep, v) };
                }
            }
        }
        l += run;
        tx += run;
        if tx == tw {
            tx = 0;
            ty += 1;
        }
    }
}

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::native::gemm::Scratch;
    use crate::native::isa::{kernel_tests, run_or_report};
    use crate::native::pool::Pool;
    use crate::native::test_values::values;

    kernel_tests!(matches_a_direct_convolution_with_bias_shortcut_and_relu);

    fn matches_a_direct_convolution_with_bias_shortcut_and_relu(kind: KernelKind) {
        let pool = Pool::new(1, false).unwrap();
        let scratch = Scratch::new(1);
        // Odd and even sizes (partial tiles), depth in one block and over two (`panel::KC_ONE`),
        // channels not a panel multiple; each as one block and in blocks of one panel of tiles
        // (the last partial); by F(2x2) and F(4x4).
        let sizes = [(8, 5, 7, 9), (300, 13, 4, 4), (420, 7, 3, 5), (16, 40, 11, 6), (9, 3, 1, 1), (4, 6, 23, 30)];
        for (&(cin, cout, h, w), out_tile) in sizes.iter().flat_map(|s| [(s, 2), (s, 4)]) {
            for blocked in [false, true] {
                let (x, wt, bias, res) =
                    (values(cin * h * w, 1), values(cout * cin * 9, 2), values(cout, 3), values(cout * h * w, 4));
                let mut conv = Winograd::new(kind, WeightPrecision::F32, out_tile, &wt, cout, cin, h, w);
                conv.narrow_for(kind);
                let nr = conv.nr;
                if blocked {
                    conv.block = nr;
                }
                let mut v = vec![f32::NAN; conv.transformed_len(nr)];
                let mut m = vec![f32::NAN; conv.products_len()];
                let mut out = vec![f32::NAN; cout * h * w];
                for b in 0..conv.blocks() {
                    let tiles = conv.block_tiles(b);
                    // SAFETY: buffers sized by the methods above.
                    unsafe {
                        conv.transform_input(x.as_ptr(), v.as_mut_ptr(), 0..cin / 2, tiles.clone(), Layout::Panels(nr));
                        conv.transform_input(
                            x.as_ptr(),
                            v.as_mut_ptr(),
                            cin / 2..cin,
                            tiles.clone(),
                            Layout::Panels(nr),
                        );
                        let PositionWeights::F32(weights) = &conv.weights else { unreachable!("f32 weights") };
                        for p in 0..conv.positions() {
                            gemm(
                                kind,
                                cout,
                                tiles.len(),
                                cin,
                                Operand::Packed(&weights[p]),
                                Operand::Panels {
                                    ptr: v.as_ptr().add(p * conv.transformed_stride(nr)),
                                    rows: tiles.len(),
                                    k: cin,
                                    nr,
                                },
                                m.as_mut_ptr().add(p * conv.products_stride()),
                                tiles.len(),
                                &Epilogue::default(),
                                &pool,
                                &scratch,
                                None,
                            );
                        }
                        conv.transform_output(
                            m.as_ptr(),
                            out.as_mut_ptr(),
                            0..cout,
                            tiles,
                            Some(bias.as_ptr()),
                            Some(res.as_ptr()),
                            true,
                        );
                    }
                }
                let want = direct(&x, &wt, &bias, &res, cin, cout, h, w);
                for (i, (&got, &want)) in out.iter().zip(&want).enumerate() {
                    let (want, got) = (want.max(0.0), f64::from(got));
                    assert!(
                        (got - want).abs() <= 2e-5 * (1.0 + want.abs()) * (cin as f64).sqrt(),
                        "{kind:?} F({out_tile}) blocked {blocked} cin {cin} cout {cout} {h}x{w}: output {i} {got} vs {want}"
                    );
                }
            }
        }
    }

    kernel_tests!(int8_products_stay_within_the_quantization_error_and_agree_across_kinds);

    /// The int8 plan's Winograd convolution: the transformed input quantized per tile and
    /// position, the transformed weights per output channel and position. Its error against the
    /// exact convolution is the quantization's (a few per cent of the outputs' spread for these
    /// uniform values, whose transformed range is wide against their spread), and since the
    /// transforms and the integer sums are the same on every kind, so are its bits.
    fn int8_products_stay_within_the_quantization_error_and_agree_across_kinds(kind: KernelKind) {
        let scratch = Scratch::new(1);
        for &(cin, cout, h, w) in &[(8, 5, 7, 9), (300, 13, 4, 4), (16, 40, 11, 6), (64, 6, 23, 30)] {
            for blocked in [false, true] {
                let (x, wt, bias, res) =
                    (values(cin * h * w, 1), values(cout * cin * 9, 2), values(cout, 3), values(cout * h * w, 4));
                let run = |kind: KernelKind| {
                    let mut conv = Winograd::new(kind, WeightPrecision::Int8Winograd, 2, &wt, cout, cin, h, w);
                    assert_eq!(conv.layout(), Layout::Rows);
                    if blocked {
                        conv.block = 32;
                    }
                    let PositionWeights::Int8(weights) = &conv.weights else { unreachable!("int8 weights") };
                    let mut v = vec![f32::NAN; conv.transformed_len(conv.nr)];
                    let mut m = vec![f32::NAN; conv.products_len()];
                    let mut out = vec![f32::NAN; cout * h * w];
                    for b in 0..conv.blocks() {
                        let tiles = conv.block_tiles(b);
                        // SAFETY: buffers sized by the methods above; the scratch holds an int8
                        // block of `cin` channels.
                        unsafe {
                            conv.transform_input(x.as_ptr(), v.as_mut_ptr(), 0..cin / 2, tiles.clone(), Layout::Rows);
                            conv.transform_input(x.as_ptr(), v.as_mut_ptr(), cin / 2..cin, tiles.clone(), Layout::Rows);
                            for (p, wp) in weights.iter().enumerate() {
                                int8::conv1x1_on_thread(
                                    kind,
                                    wp,
                                    v.as_ptr().add(p * conv.transformed_stride(conv.nr)),
                                    tiles.len(),
                                    m.as_mut_ptr().add(p * conv.products_stride()),
                                    &int8::Epilogue::NONE,
                                    scratch.int8_block(0),
                                );
                            }
                            conv.transform_output(
                                m.as_ptr(),
                                out.as_mut_ptr(),
                                0..cout,
                                tiles,
                                Some(bias.as_ptr()),
                                Some(res.as_ptr()),
                                false,
                            );
                        }
                    }
                    out
                };
                let got = run(kind);
                let want = direct(&x, &wt, &bias, &res, cin, cout, h, w);
                let rms = |v: &mut dyn Iterator<Item = f64>| {
                    let (s, n) = v.fold((0.0, 0.0), |(s, n), e| (s + e * e, n + 1.0));
                    (s / n).sqrt()
                };
                let spread = rms(&mut want.iter().copied());
                let err = rms(&mut got.iter().zip(&want).map(|(&g, &w)| f64::from(g) - w));
                let worst = got.iter().zip(&want).map(|(&g, &w)| (f64::from(g) - w).abs()).fold(0.0, f64::max);
                let what = format!("{kind:?} blocked {blocked} cin {cin} cout {cout} {h}x{w}");
                assert!(err <= 0.04 * spread, "{what}: rms error {err} against rms {spread}");
                assert!(worst <= 0.15 * spread, "{what}: worst error {worst} against rms {spread}");
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&got), bits(&run(KernelKind::Portable)), "{what}: bits differ from portable");
            }
        }
    }

    /// The convolution of `x (cin, h, w)` by `wt (cout, cin, 3, 3)`, padding 1, plus `bias` and
    /// the shortcut `res`, in f64.
    #[allow(clippy::too_many_arguments)]
    fn direct(
        x: &[f32],
        wt: &[f32],
        bias: &[f32],
        res: &[f32],
        cin: usize,
        cout: usize,
        h: usize,
        w: usize,
    ) -> Vec<f64> {
        let mut out = vec![0.0; cout * h * w];
        for o in 0..cout {
            for y in 0..h {
                for xx in 0..w {
                    let mut want = f64::from(bias[o]) + f64::from(res[(o * h + y) * w + xx]);
                    for i in 0..cin {
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (sy, sx) = (y as isize + ky as isize - 1, xx as isize + kx as isize - 1);
                                if sy < 0 || sx < 0 || sy >= h as isize || sx >= w as isize {
                                    continue;
                                }
                                want += f64::from(wt[((o * cin + i) * 3 + ky) * 3 + kx])
                                    * f64::from(x[(i * h + sy as usize) * w + sx as usize]);
                            }
                        }
                    }
                    out[(o * h + y) * w + xx] = want;
                }
            }
        }
        out
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx512_gather_moves_the_same_values_as_the_lane_by_lane_one() {
        run_or_report(KernelKind::Avx512, |_| {
            // Images narrower and wider than a panel, odd sizes (a partial last tile column), runs
            // that start mid tile row and wrap onto the next ones, up to the last tile.
            for &(h, w) in &[(1, 1), (3, 5), (8, 8), (7, 9), (16, 16), (23, 30), (64, 64), (5, 70)] {
                let plane = values(h * w, 7);
                let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
                let tiles = th * tw;
                for first in [0, 1, tw.saturating_sub(1), tw, tiles / 2, tiles - 1] {
                    for count in [1, 2, 15, 16, 17, 31, 32] {
                        let count = count.min(tiles - first);
                        let (mut want, mut got) = ([[[f32::NAN; MAX_LANES]; 4]; 4], [[[f32::NAN; MAX_LANES]; 4]; 4]);
                        for d in [&mut want, &mut got] {
                            d.iter_mut().flatten().flatten().for_each(|v| *v = 0.0);
                        }
                        let (mut ty, mut tx) = (first / tw, first % tw);
                        gather(&plane, h, w, tw, (&mut ty, &mut tx), count, &mut want);
                        // SAFETY: `run_or_report` runs this only where AVX-512 was detected; count <= MAX_LANES.
                        unsafe { gather_avx512(&plane, h, w, tw, (first / tw, first % tw), count, &mut got) };
                        let bits = |d: &[[[f32; MAX_LANES]; 4]; 4]| {
                            d.iter().flatten().flatten().map(|v| v.to_bits()).collect::<Vec<_>>()
                        };
                        assert_eq!(bits(&want), bits(&got), "{h}x{w} from tile {first}, {count} tiles");
                    }
                }
            }
        });
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx512_output_transform_gives_the_same_bits_as_the_lane_by_lane_one() {
        run_or_report(KernelKind::Avx512, |_| {
            for &(cout, h, w) in &[(3, 1, 1), (2, 7, 9), (4, 8, 8), (2, 23, 30), (1, 64, 64), (2, 5, 70)] {
                let fast =
                    Winograd::new(KernelKind::Avx512, WeightPrecision::F32, 2, &values(cout * 9, 1), cout, 1, h, w);
                let mut slow =
                    Winograd::new(KernelKind::Avx512, WeightPrecision::F32, 2, &values(cout * 9, 1), cout, 1, h, w);
                slow.kind = KernelKind::Portable;
                let (bias, res) = (values(cout, 2), values(cout * h * w, 3));
                let tiles = fast.tiles();
                // One block of all tiles (and an empty one), or blocks that split a tile row.
                for blocks in [vec![0..tiles, tiles..tiles], vec![0..tiles / 3, tiles / 3..tiles]] {
                    for (residual, relu) in [(None, false), (Some(res.as_ptr()), true)] {
                        let (mut want, mut got) = (vec![f32::NAN; cout * h * w], vec![f32::NAN; cout * h * w]);
                        // Products laid out for blocks of all tiles (the stride); each block reads the
                        // first rows of them, as a block of the plan reads its own.
                        let m = values(POSITIONS * fast.products_stride(), 4);
                        for block in &blocks {
                            // SAFETY: m holds a block's products, the planes cout x h x w.
                            unsafe {
                                slow.transform_output_body(
                                    m.as_ptr(),
                                    want.as_mut_ptr(),
                                    0..cout,
                                    block.clone(),
                                    Some(bias.as_ptr()),
                                    residual,
                                    relu,
                                );
                                fast.transform_output_body(
                                    m.as_ptr(),
                                    got.as_mut_ptr(),
                                    0..cout,
                                    block.clone(),
                                    Some(bias.as_ptr()),
                                    residual,
                                    relu,
                                );
                            }
                        }
                        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                        assert_eq!(bits(&want), bits(&got), "{cout} x {h}x{w}, blocks {blocks:?}");
                    }
                }
            }
        });
    }
}
