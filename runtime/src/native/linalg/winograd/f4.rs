//! The transforms of Winograd's F(4x4, 3x3), for the convolutions of [`super`] whose
//! images are large enough: each 4x4 block of outputs from a 6x6 input tile, 36 products per
//! (output, input) channel pair instead of 144, 4x fewer multiply-adds than im2col (F(2x2): 2.25x).
//! The interpolation points are 0, 1, -1, 2, -2 and infinity (Lavin and Gray's matrices):
//!
//! ```text
//! B^T = [4  0 -5  0  1  0]   G = [ 1/4     0    0 ]   A^T = [1  1  1  1  1  0]
//!       [0 -4 -4  1  1  0]       [-1/6  -1/6 -1/6 ]         [0  1 -1  2 -2  0]
//!       [0  4 -4 -1  1  0]       [-1/6   1/6 -1/6 ]         [0  1  1  4  4  0]
//!       [0 -2 -1  2  1  0]       [1/24  1/12  1/6 ]         [0  1 -1  8 -8  1]
//!       [0  2 -1 -2  1  0]       [1/24 -1/12  1/6 ]
//!       [0  4  0 -5  0  1]       [   0     0    1 ]
//! ```
//!
//! Their f32 rounding error is about six times F(2x2)'s (relative 3e-6 against 4e-7 per layer on
//! ReLU inputs), which the plan's 1e-4 parity through the CLIP trunk still holds; its wider range
//! rules it out for int8 products, which stay on F(2x2).
//!
//! It must never allocate or read outside the image and buffers [`Winograd`]
//! sized.

// The transforms index tile rows, columns and lanes by the same counters, as in F(2x2).
#![allow(clippy::needless_range_loop)]

use super::layout::{MAX_LANES, Winograd, gather};
use crate::native::linalg::panel::PanelRow;

/// Tile positions: a 6x6 input tile.
pub(crate) const POSITIONS: usize = 36;

/// `G g G^T` of one 3x3 kernel `g` (row-major), in f64: position `r * 6 + c` of the 6x6 result.
pub(crate) fn transform_weights(g: &[f32]) -> [f64; POSITIONS] {
    let g = |r: usize, c: usize| f64::from(g[r * 3 + c]);
    let spread = |v: [f64; 3]| {
        [
            v[0] / 4.0,
            -(v[0] + v[1] + v[2]) / 6.0,
            -(v[0] - v[1] + v[2]) / 6.0,
            v[0] / 24.0 + v[1] / 12.0 + v[2] / 6.0,
            v[0] / 24.0 - v[1] / 12.0 + v[2] / 6.0,
            v[2],
        ]
    };
    // G g: 6 x 3, one column at a time; then each row of it times G^T.
    let cols: [[f64; 6]; 3] = std::array::from_fn(|c| spread([g(0, c), g(1, c), g(2, c)]));
    let mut u = [0.0; POSITIONS];
    for r in 0..6 {
        let row = spread([cols[0][r], cols[1][r], cols[2][r]]);
        u[r * 6..r * 6 + 6].copy_from_slice(&row);
    }
    u
}

/// `B^T d` of one column of six values (and, applied to rows, `(.) B`).
#[inline(always)]
fn input_1d(d: [f32; 6]) -> [f32; 6] {
    let [d0, d1, d2, d3, d4, d5] = d;
    [
        4.0 * d0 - 5.0 * d2 + d4,
        (d3 + d4) - 4.0 * (d1 + d2),
        (d4 - d3) + 4.0 * (d1 - d2),
        (d4 - d2) + 2.0 * (d3 - d1),
        (d4 - d2) - 2.0 * (d3 - d1),
        4.0 * d1 - 5.0 * d3 + d5,
    ]
}

/// `A^T m` of one column of six values (and, applied to rows, `(.) A`).
#[inline(always)]
fn output_1d(m: [f32; 6]) -> [f32; 4] {
    let [m0, m1, m2, m3, m4, m5] = m;
    let (sum12, diff12, sum34, diff34) = (m1 + m2, m1 - m2, m3 + m4, m3 - m4);
    [m0 + sum12 + sum34, diff12 + 2.0 * diff34, sum12 + 4.0 * sum34, diff12 + 8.0 * diff34 + m5]
}

/// [`Winograd::transform_input`] for F(4x4): `B^T d B` of tiles `tiles` of input channels
/// `channels` of `x (cin, h, w)` into the products' panels of `nr` tiles in `v`.
///
/// # Safety
/// As [`Winograd::transform_input`] with `Layout::Panels(nr)`.
#[inline(always)]
pub(crate) unsafe fn transform_input(
    conv: &Winograd,
    x: *const f32,
    v: *mut f32,
    channels: std::ops::Range<usize>,
    tiles: std::ops::Range<usize>,
    nr: usize,
) {
    let (h, w) = (conv.h, conv.w);
    let tw = w.div_ceil(4);
    let first = tiles.start;
    let tiles = tiles.len();
    let stride = conv.transformed_stride(nr);
    let lanes = nr.min(MAX_LANES);
    let panels = tiles.div_ceil(lanes);
    for ci in channels {
        // SAFETY: plane ci of the image (caller).
        let plane = unsafe { std::slice::from_raw_parts(x.add(ci * h * w), h * w) };
        // SAFETY: row ci of each position's panels lies inside `v` (caller); each cursor writes
        // `panels * nr` lanes.
        let mut rows: [PanelRow; POSITIONS] =
            std::array::from_fn(|p| unsafe { PanelRow::new(v.add(p * stride), ci, conv.cin, tiles, nr) });
        let (mut ty, mut tx) = (first / tw, first % tw);
        for pi in 0..panels {
            let count = lanes.min(tiles - pi * lanes);
            let mut d = [[[0.0f32; MAX_LANES]; 6]; 6];
            gather(plane, h, w, tw, (&mut ty, &mut tx), count, &mut d);
            // B^T d, column by column, then (.) B row by row, every lane at once.
            for c in 0..6 {
                for l in 0..MAX_LANES {
                    let t = input_1d(std::array::from_fn(|r| d[r][c][l]));
                    for r in 0..6 {
                        d[r][c][l] = t[r];
                    }
                }
            }
            let mut o = [[0.0f32; MAX_LANES]; POSITIONS];
            for r in 0..6 {
                for l in 0..MAX_LANES {
                    let t = input_1d(std::array::from_fn(|c| d[r][c][l]));
                    for c in 0..6 {
                        o[r * 6 + c][l] = t[c];
                    }
                }
            }
            for (row, o) in rows.iter_mut().zip(&o) {
                row.copy(&o[..lanes]);
            }
        }
    }
}

/// [`Winograd::transform_output`] for F(4x4): `A^T m A` of tiles `tiles` of output channels
/// `channels` from the block's products `m`, plus the bias and the shortcut, then ReLU.
///
/// # Safety
/// As [`Winograd::transform_output`].
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn transform_output(
    conv: &Winograd,
    m: *const f32,
    out: *mut f32,
    channels: std::ops::Range<usize>,
    tiles: std::ops::Range<usize>,
    bias: Option<*const f32>,
    residual: Option<*const f32>,
    relu: bool,
) {
    let (h, w) = (conv.h, conv.w);
    let tw = w.div_ceil(4);
    let per = conv.products_stride();
    for co in channels {
        // SAFETY (block): plane co of out / residual, row co of each product (caller).
        unsafe {
            let b = bias.map_or(0.0, |b| *b.add(co));
            let o = out.add(co * h * w);
            let res = residual.map(|r| r.add(co * h * w));
            let src = m.add(co * tiles.len());
            for (i, t) in tiles.clone().enumerate() {
                let (ty, tx) = (t / tw, t % tw);
                let g = |p: usize| *src.add(p * per + i);
                // A^T m: 4 x 6, column by column; then each row times A.
                let mut s = [[0.0f32; 6]; 4];
                for c in 0..6 {
                    let col = output_1d([g(c), g(6 + c), g(12 + c), g(18 + c), g(24 + c), g(30 + c)]);
                    for r in 0..4 {
                        s[r][c] = col[r];
                    }
                }
                for (dy, row) in s.iter().enumerate() {
                    let yy = 4 * ty + dy;
                    if yy >= h {
                        break;
                    }
                    for (dx, &val) in output_1d(*row).iter().enumerate() {
                        let xx = 4 * tx + dx;
                        if xx >= w {
                            break;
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
