//! The Winograd transforms' AVX-512 pieces: F(2x2)'s input gather ([`gather_avx512`]) and output
//! transform ([`output_avx512`]), each the same operations in the same order as the lane-by-lane
//! code in `f2`, so the same bits.
//!
//! What it must never do: run without AVX-512F (callers check the plan's kernel kind, detected at
//! load) or read outside the masked lanes of the image and the products.

use super::f2::POSITIONS;
use super::layout::MAX_LANES;

/// [`super::Winograd::transform_output`] of one output channel in AVX-512, 16 tiles of a tile row at a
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
pub(crate) unsafe fn output_avx512(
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
pub(crate) unsafe fn gather_avx512(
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
