//! Winograd's F(2x2, 3x3): each 2x2 block of outputs from a 4x4 input tile, 16 products per
//! (output, input) channel pair instead of 36. Its matrices:
//!
//! ```text
//! B^T = [1  0 -1  0]   G = [  1    0    0 ]   A^T = [1  1  1  0]
//!       [0  1  1  0]       [ 1/2  1/2  1/2]         [0  1 -1 -1]
//!       [0 -1  1  0]       [ 1/2 -1/2  1/2]
//!       [0  1  0 -1]       [  0    0    1 ]
//! ```
//!
//! It must never allocate or read outside the image and buffers [`Winograd`] sized.

// The transforms index tile rows, columns and lanes by the same counters; iterator forms would hide
// the 4x4 structure of B^T d B.
#![allow(clippy::needless_range_loop)]

use super::layout::{Layout, MAX_LANES, Winograd, gather};
#[cfg(target_arch = "x86_64")]
use super::x86::{gather_avx512, output_avx512};
use crate::native::linalg::isa::KernelKind;
use crate::native::linalg::panel::PanelRow;

/// Tile positions: a 4x4 input tile.
pub(crate) const POSITIONS: usize = 16;

/// `G g G^T` of one 3x3 kernel `g` (row-major), in f64: position `r * 4 + c` of the 4x4 result.
pub(crate) fn transform_weights(g: &[f32]) -> [f64; POSITIONS] {
    let g = |r: usize, c: usize| f64::from(g[r * 3 + c]);
    // G g: 4 x 3.
    let mut gg = [[0.0f64; 3]; 4];
    for c in 0..3 {
        gg[0][c] = g(0, c);
        gg[1][c] = 0.5 * (g(0, c) + g(1, c) + g(2, c));
        gg[2][c] = 0.5 * (g(0, c) - g(1, c) + g(2, c));
        gg[3][c] = g(2, c);
    }
    let mut u = [0.0; POSITIONS];
    for (r, row) in gg.iter().enumerate() {
        let t = [row[0], 0.5 * (row[0] + row[1] + row[2]), 0.5 * (row[0] - row[1] + row[2]), row[2]];
        u[r * 4..r * 4 + 4].copy_from_slice(&t);
    }
    u
}

/// [`Winograd::transform_input`] for F(2x2): `B^T d B` of tiles `tiles` of input channels
/// `channels` of `x (cin, h, w)` into `v`, laid out as `layout` says.
///
/// # Safety
/// As [`Winograd::transform_input`].
#[inline(always)]
pub(crate) unsafe fn transform_input(
    conv: &Winograd,
    x: *const f32,
    v: *mut f32,
    channels: std::ops::Range<usize>,
    tiles: std::ops::Range<usize>,
    layout: Layout,
) {
    let (h, w) = (conv.h, conv.w);
    let tw = w.div_ceil(2);
    let first = tiles.start;
    let tiles = tiles.len();
    // Panels are written whole (their padding lanes are zero); rows in runs of MAX_LANES.
    let (lanes, stride) = match layout {
        Layout::Panels(nr) => (nr.min(MAX_LANES), conv.transformed_stride(nr)),
        Layout::Rows => (MAX_LANES, conv.transformed_stride(conv.nr)),
    };
    let panels = tiles.div_ceil(lanes);
    for ci in channels {
        // SAFETY: plane ci of the image (caller).
        let plane = unsafe { std::slice::from_raw_parts(x.add(ci * h * w), h * w) };
        // SAFETY: row ci of each position's panels lies inside `v` (caller); each cursor
        // writes `panels * nr` lanes.
        let mut rows: Option<[PanelRow; POSITIONS]> = match layout {
            Layout::Panels(nr) => {
                Some(std::array::from_fn(|p| unsafe { PanelRow::new(v.add(p * stride), ci, conv.cin, tiles, nr) }))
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
            if conv.kind == KernelKind::Avx512 {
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

/// [`Winograd::transform_output`] for F(2x2): `A^T m A` of tiles `tiles` of output channels
/// `channels` from the block's products `m`, plus the bias and the shortcut, then ReLU.
///
/// # Safety
/// As [`Winograd::transform_output`].
#[allow(clippy::too_many_arguments)]
#[inline(always)]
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
    let tw = w.div_ceil(2);
    let per = conv.products_stride();
    for co in channels {
        // SAFETY (block): plane co of out / residual, row co of each product (caller).
        unsafe {
            let b = bias.map_or(0.0, |b| *b.add(co));
            let o = out.add(co * h * w);
            let res = residual.map(|r| r.add(co * h * w));
            let src = m.add(co * tiles.len());
            #[cfg(target_arch = "x86_64")]
            if conv.kind == KernelKind::Avx512 {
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
