//! The attention tiles in AVX-512 and AVX2 ([`Avx512`], [`Avx2`]): the score and value tiles,
//! the key and value packing and the interleaved softmax, each a `#[target_feature]` function that
//! [`super::Tiles`] forwards to ([`forward_tiles!`]).
//!
//! What it is for: the attention heads' inner loops in the wide instruction sets, apart from the
//! head's structure they run in ([`super::head_body`]). What it must never do: run on a CPU without
//! the kind's features (only `run_head`'s copy for the kind, chosen after detection, reaches them),
//! or read outside the ranges [`super::Tiles`] documents.

// The tiles index accumulators, rows and lanes by the same counters; iterator forms would hide the
// register tile's shape.
#![allow(clippy::needless_range_loop)]

use super::{MAX_ROWS, Tiles, pack_keys_scalar, pack_values_scalar};
use std::arch::x86_64::*;

/// `impl Tiles for $kind` by forwarding every method named to the function of this module compiled
/// for the kind's instructions, with the same arguments (`method<N>` for a const-generic one). The
/// methods are `#[inline(always)]`, so they are compiled into `run_head`'s copy for the kind, the
/// only code that reaches them, after the kind's features were detected at load.
macro_rules! forward_tiles {
    (
        $kind:ident { $(const $c:ident: $ct:ty = $cv:expr;)* }
        $($method:ident $(<$n:ident>)? ($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? => $target:ident;)*
    ) => {
        impl Tiles for $kind {
            $(const $c: $ct = $cv;)*
            $(
                #[inline(always)]
                #[allow(clippy::too_many_arguments)]
                unsafe fn $method $(<const $n: usize>)? ($($arg: $ty),*) $(-> $ret)? {
                    // SAFETY: forwarded; only reached from `run_head`'s copy for this kind, after
                    // its features were detected.
                    unsafe { $target $(::<$n>)? ($($arg),*) }
                }
            )*
        }
    };
}

/// 2^f = e^(f ln 2) for f in [-1/2, 1/2]: Taylor coefficients ln2^k / k!, k = 0..6 (error
/// below 2e-7), the polynomial of both vector exps.
const EXP2_TAYLOR: [f32; 7] =
    [1.0, std::f32::consts::LN_2, 0.240_226_5, 0.055_504_11, 0.009_618_129, 0.001_333_355_8, 0.000_154_035_3];

/// 8 rows x 32 keys in 16 zmm accumulators; 8 rows x 16 dims in 8.
pub(super) struct Avx512;

/// The mask of the first `n` of 16 lanes (all 16 from 16 on).
#[inline(always)]
fn first_lanes(n: usize) -> __mmask16 {
    if n >= 16 { u16::MAX } else { ((1u32 << n) - 1) as u16 }
}

/// [`Tiles::pack_keys`] by gathers: sixteen keys of one dimension per instruction instead of
/// sixteen scalar moves (the scalar transpose was a tenth of the denoiser's heads). Falls back
/// to the scalar loop when the strides do not fit the gather's 32-bit indices.
#[target_feature(enable = "avx512f,fma")]
#[inline]
unsafe fn pack_keys_512(k: *const f32, token: isize, dim: isize, lk: usize, hd: usize, kt: *mut f32, ks: usize) {
    let fits = |x: isize| i32::try_from(x).is_ok();
    if !fits(token * 16) || !fits(dim * hd as isize) {
        // SAFETY: forwarded.
        return unsafe { pack_keys_scalar(k, token, dim, lk, hd, kt, ks) };
    }
    let t = token as i32;
    let idx = _mm512_setr_epi32(
        0,
        t,
        2 * t,
        3 * t,
        4 * t,
        5 * t,
        6 * t,
        7 * t,
        8 * t,
        9 * t,
        10 * t,
        11 * t,
        12 * t,
        13 * t,
        14 * t,
        15 * t,
    );
    for j0 in (0..lk).step_by(16) {
        let m = first_lanes(lk - j0);
        for d in 0..hd {
            // SAFETY: lanes of the mask are keys j0.. below lk (the caller's ranges); masked
            // lanes are not read.
            unsafe {
                let base = k.offset(j0 as isize * token + d as isize * dim);
                let g = _mm512_mask_i32gather_ps::<4>(_mm512_setzero_ps(), m, idx, base);
                _mm512_mask_storeu_ps(kt.add(d * ks + j0), m, g);
            }
        }
    }
}

#[target_feature(enable = "avx512f,fma")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn scores_512<const R: usize>(
    qa: *const f32,
    kt: *const f32,
    ks: usize,
    lkp: usize,
    j0: usize,
    valid: usize,
    hd: usize,
    sc: *mut f32,
    max: *mut f32,
) {
    let (m0, m1) = (first_lanes(valid), first_lanes(valid.saturating_sub(16)));
    // SAFETY: the caller's ranges (see `Tiles`); masked-off lanes are not read.
    unsafe {
        let mut a0 = [_mm512_setzero_ps(); R];
        let mut a1 = [_mm512_setzero_ps(); R];
        for d in 0..hd {
            let k0 = _mm512_maskz_loadu_ps(m0, kt.add(d * ks + j0));
            let k1 = _mm512_maskz_loadu_ps(m1, kt.add(d * ks + j0 + 16));
            for r in 0..R {
                let x = _mm512_set1_ps(*qa.add(d * MAX_ROWS + r));
                a0[r] = _mm512_fmadd_ps(x, k0, a0[r]);
                a1[r] = _mm512_fmadd_ps(x, k1, a1[r]);
            }
        }
        for r in 0..R {
            _mm512_storeu_ps(sc.add(r * lkp + j0), a0[r]);
            _mm512_storeu_ps(sc.add(r * lkp + j0 + 16), a1[r]);
            // Padding keys (lanes past `valid`) must not raise the maximum.
            let mx = _mm512_mask_max_ps(_mm512_loadu_ps(max.add(r * 16)), m0, _mm512_loadu_ps(max.add(r * 16)), a0[r]);
            _mm512_storeu_ps(max.add(r * 16), _mm512_mask_max_ps(mx, m1, mx, a1[r]));
        }
    }
}

#[target_feature(enable = "avx512f,fma")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn values_512<const R: usize>(
    sc: *const f32,
    lkp: usize,
    vp: *const f32,
    dvp: usize,
    d0: usize,
    lk: usize,
    dims: usize,
    acc: *mut f32,
) {
    let m = first_lanes(dims);
    // SAFETY: the caller's ranges (see `Tiles`); masked-off lanes are not read.
    unsafe {
        let mut a = [_mm512_setzero_ps(); R];
        for j in 0..lk {
            let v = _mm512_maskz_loadu_ps(m, vp.add(j * dvp + d0));
            for r in 0..R {
                a[r] = _mm512_fmadd_ps(_mm512_set1_ps(*sc.add(r * lkp + j)), v, a[r]);
            }
        }
        for r in 0..R {
            _mm512_storeu_ps(acc.add(r * 16), a[r]);
        }
    }
}

/// `exp` of 16 lanes (all <= 0 here): 2^(x log2 e) as 2^n 2^f with f in [-1/2, 1/2], 2^f by
/// a degree-6 polynomial (error below 2e-7) and 2^n applied by `vscalefps`, which also
/// flushes very negative x to 0: ten instructions where the portable `exp` takes eighteen.
#[target_feature(enable = "avx512f,fma")]
#[inline]
fn exp_512(x: __m512) -> __m512 {
    let t = _mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E));
    let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(t);
    let f = _mm512_fmsub_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E), n);
    let c = EXP2_TAYLOR;
    let mut p = _mm512_set1_ps(c[6]);
    for &ck in c[..6].iter().rev() {
        p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(ck));
    }
    _mm512_scalef_ps(p, n)
}

/// `row <- exp(row - max)` of `N` rows of `n` at once, returning their sums: interleaved,
/// since each row's exp chains are long and its sums wait on reductions (one row at a time
/// left the cores half idle). Two sums per row, so consecutive vectors do not wait on one
/// addition chain. Each row gets the same operations in the same order whatever `N`.
#[target_feature(enable = "avx512f,fma")]
#[inline]
unsafe fn softmax_rows_512<const N: usize>(rows: [*mut f32; N], n: usize, max: [&[f32; 16]; N]) -> [f32; N] {
    let full = n / 16 * 16;
    let tail = first_lanes(n - full);
    // SAFETY: full vectors below `full`, the masked tail inside each row (caller: n values).
    unsafe {
        let m: [__m512; N] =
            std::array::from_fn(|r| _mm512_set1_ps(_mm512_reduce_max_ps(_mm512_loadu_ps(max[r].as_ptr()))));
        let mut s0 = [_mm512_setzero_ps(); N];
        let mut s1 = [_mm512_setzero_ps(); N];
        let mut i = 0;
        while i + 32 <= full {
            for r in 0..N {
                let p = rows[r];
                let e0 = exp_512(_mm512_sub_ps(_mm512_loadu_ps(p.add(i)), m[r]));
                let e1 = exp_512(_mm512_sub_ps(_mm512_loadu_ps(p.add(i + 16)), m[r]));
                _mm512_storeu_ps(p.add(i), e0);
                _mm512_storeu_ps(p.add(i + 16), e1);
                s0[r] = _mm512_add_ps(s0[r], e0);
                s1[r] = _mm512_add_ps(s1[r], e1);
            }
            i += 32;
        }
        for r in 0..N {
            let p = rows[r];
            if i < full {
                let e = exp_512(_mm512_sub_ps(_mm512_loadu_ps(p.add(i)), m[r]));
                _mm512_storeu_ps(p.add(i), e);
                s0[r] = _mm512_add_ps(s0[r], e);
            }
            if tail != 0 {
                let e = exp_512(_mm512_sub_ps(_mm512_maskz_loadu_ps(tail, p.add(full)), m[r]));
                _mm512_mask_storeu_ps(p.add(full), tail, e);
                s1[r] = _mm512_mask_add_ps(s1[r], tail, s1[r], e);
            }
        }
        std::array::from_fn(|r| _mm512_reduce_add_ps(_mm512_add_ps(s0[r], s1[r])))
    }
}

#[target_feature(enable = "avx512f,fma")]
#[inline]
unsafe fn softmax_512(row: &mut [f32], max: &[f32; 16]) -> f32 {
    // SAFETY: one row of its own length.
    unsafe { softmax_rows_512::<1>([row.as_mut_ptr()], row.len(), [max])[0] }
}

/// [`Tiles::pack_values`]: contiguous dims by one masked load per 16 of a row (its zeros are the
/// padding), other layouts by the scalar loop.
#[target_feature(enable = "avx512f,fma")]
#[inline]
unsafe fn pack_values_512(v: *const f32, token: isize, dim: isize, lk: usize, hd: usize, vp: *mut f32, dvp: usize) {
    // SAFETY: the caller's ranges (see `Tiles::pack_values`).
    unsafe {
        if dim == 1 {
            for j in 0..lk {
                let (src, row) = (v.offset(j as isize * token), vp.add(j * dvp));
                for d0 in (0..dvp).step_by(16) {
                    let m = first_lanes(hd.saturating_sub(d0));
                    _mm512_storeu_ps(row.add(d0), _mm512_maskz_loadu_ps(m, src.add(d0)));
                }
            }
        } else {
            pack_values_scalar(v, token, dim, lk, hd, vp, dvp);
        }
    }
}

forward_tiles! {
    Avx512 { const J: usize = 32; const DIRECT: bool = true; }
    pack_keys(k: *const f32, token: isize, dim: isize, lk: usize, hd: usize, kt: *mut f32, ks: usize) => pack_keys_512;
    pack_values(v: *const f32, token: isize, dim: isize, lk: usize, hd: usize, vp: *mut f32, dvp: usize) => pack_values_512;
    softmax(row: &mut [f32], max: &[f32; 16]) -> f32 => softmax_512;
    softmax_rows<N>(rows: [*mut f32; N], n: usize, max: [&[f32; 16]; N]) -> [f32; N] => softmax_rows_512;
    scores<R>(
        qa: *const f32, kt: *const f32, ks: usize, lkp: usize, j0: usize, valid: usize, hd: usize, sc: *mut f32,
        max: *mut f32,
    ) => scores_512;
    values<R>(
        sc: *const f32, lkp: usize, vp: *const f32, dvp: usize, d0: usize, lk: usize, dims: usize, acc: *mut f32,
    ) => values_512;
}

/// 6 rows x 16 keys in 12 ymm accumulators; 6 rows x 16 dims in 12.
pub(super) struct Avx2;

/// [`Tiles::pack_keys`] for AVX2. Keys whose dims are contiguous (a projection's rows, the
/// usual layout) go eight keys by eight dims at a time through an in-register transpose: on
/// the EPYC, a gather of eight floats cost about as much as the 24 shuffles of a whole 8x8
/// block. Other layouts are gathered, eight keys of one dimension per instruction. The last
/// keys short of eight go through the scalar loop, and so does everything when the strides
/// do not fit the gather's 32-bit indices.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn pack_keys_256(k: *const f32, token: isize, dim: isize, lk: usize, hd: usize, kt: *mut f32, ks: usize) {
    let whole = lk / 8 * 8;
    if dim == 1 {
        for j0 in (0..whole).step_by(8) {
            for d0 in (0..hd).step_by(8) {
                let dims = (hd - d0).min(8);
                let m = _mm256_castps_si256(first_lanes_256(dims));
                // SAFETY: keys j0..j0 + 8 lie below lk, the masked loads stay below hd dims
                // and the stores write rows d0..d0 + dims of kt (the caller's ranges).
                unsafe {
                    let row = |j: usize| _mm256_maskload_ps(k.offset((j0 + j) as isize * token + d0 as isize), m);
                    let t = transpose_8x8([row(0), row(1), row(2), row(3), row(4), row(5), row(6), row(7)]);
                    for (d, v) in t.iter().enumerate().take(dims) {
                        _mm256_storeu_ps(kt.add((d0 + d) * ks + j0), *v);
                    }
                }
            }
        }
    } else {
        let fits = |x: isize| i32::try_from(x).is_ok();
        if !fits(token * 8) || !fits(dim * hd as isize) {
            // SAFETY: forwarded.
            return unsafe { pack_keys_scalar(k, token, dim, lk, hd, kt, ks) };
        }
        let t = token as i32;
        let idx = _mm256_setr_epi32(0, t, 2 * t, 3 * t, 4 * t, 5 * t, 6 * t, 7 * t);
        for j0 in (0..whole).step_by(8) {
            for d in 0..hd {
                // SAFETY: keys j0..j0 + 8 lie below lk and dims below hd (the caller's ranges).
                unsafe {
                    let base = k.offset(j0 as isize * token + d as isize * dim);
                    _mm256_storeu_ps(kt.add(d * ks + j0), _mm256_i32gather_ps::<4>(base, idx));
                }
            }
        }
    }
    // SAFETY: the keys from `whole` on, inside the caller's ranges, packed at their columns.
    unsafe { pack_keys_scalar(k.offset(whole as isize * token), token, dim, lk - whole, hd, kt.add(whole), ks) }
}

/// Rows of an 8x8 block as its columns.
#[target_feature(enable = "avx2,fma")]
#[inline]
fn transpose_8x8(r: [__m256; 8]) -> [__m256; 8] {
    let t0 = _mm256_unpacklo_ps(r[0], r[1]);
    let t1 = _mm256_unpackhi_ps(r[0], r[1]);
    let t2 = _mm256_unpacklo_ps(r[2], r[3]);
    let t3 = _mm256_unpackhi_ps(r[2], r[3]);
    let t4 = _mm256_unpacklo_ps(r[4], r[5]);
    let t5 = _mm256_unpackhi_ps(r[4], r[5]);
    let t6 = _mm256_unpacklo_ps(r[6], r[7]);
    let t7 = _mm256_unpackhi_ps(r[6], r[7]);
    let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
    let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
    let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
    let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
    let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
    let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
    let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
    let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
    [
        _mm256_permute2f128_ps::<0x20>(u0, u4),
        _mm256_permute2f128_ps::<0x20>(u1, u5),
        _mm256_permute2f128_ps::<0x20>(u2, u6),
        _mm256_permute2f128_ps::<0x20>(u3, u7),
        _mm256_permute2f128_ps::<0x31>(u0, u4),
        _mm256_permute2f128_ps::<0x31>(u1, u5),
        _mm256_permute2f128_ps::<0x31>(u2, u6),
        _mm256_permute2f128_ps::<0x31>(u3, u7),
    ]
}

/// All bits set in the first `n` of 8 lanes.
#[target_feature(enable = "avx2,fma")]
#[inline]
fn first_lanes_256(n: usize) -> __m256 {
    let below = _mm256_cmpgt_epi32(_mm256_set1_epi32(n.min(8) as i32), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
    _mm256_castsi256_ps(below)
}

#[target_feature(enable = "avx2,fma")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn scores_256<const R: usize>(
    qa: *const f32,
    kt: *const f32,
    ks: usize,
    lkp: usize,
    j0: usize,
    valid: usize,
    hd: usize,
    sc: *mut f32,
    max: *mut f32,
) {
    // SAFETY: the caller's ranges (see `Tiles`).
    unsafe {
        let mut a0 = [_mm256_setzero_ps(); R];
        let mut a1 = [_mm256_setzero_ps(); R];
        for d in 0..hd {
            let k0 = _mm256_loadu_ps(kt.add(d * ks + j0));
            let k1 = _mm256_loadu_ps(kt.add(d * ks + j0 + 8));
            for r in 0..R {
                let x = _mm256_set1_ps(*qa.add(d * MAX_ROWS + r));
                a0[r] = _mm256_fmadd_ps(x, k0, a0[r]);
                a1[r] = _mm256_fmadd_ps(x, k1, a1[r]);
            }
        }
        // Padding keys (lanes past `valid`, whose packed keys are zeros) must not raise the
        // maximum: they enter it as -inf.
        let (m0, m1) = (first_lanes_256(valid), first_lanes_256(valid.saturating_sub(8)));
        let low = _mm256_set1_ps(f32::NEG_INFINITY);
        for r in 0..R {
            _mm256_storeu_ps(sc.add(r * lkp + j0), a0[r]);
            _mm256_storeu_ps(sc.add(r * lkp + j0 + 8), a1[r]);
            let (x0, x1) = (_mm256_blendv_ps(low, a0[r], m0), _mm256_blendv_ps(low, a1[r], m1));
            let mx = max.add(r * 16);
            _mm256_storeu_ps(mx, _mm256_max_ps(_mm256_loadu_ps(mx), x0));
            _mm256_storeu_ps(mx.add(8), _mm256_max_ps(_mm256_loadu_ps(mx.add(8)), x1));
        }
    }
}

/// `exp` of 8 lanes, all <= 0 (a softmax's `x - max`): 2^(x log2 e) as 2^n 2^f with f in
/// [-1/2, 1/2], 2^f by the AVX-512 kind's degree-6 polynomial in fused multiply-adds, 2^n put
/// into the exponent bits; inputs below -87.3 give the smallest normal, as the portable `exp`.
/// Thirteen instructions where the portable `exp`, compiled for AVX2, takes about thirty.
#[target_feature(enable = "avx2,fma")]
#[inline]
fn exp_256(x: __m256) -> __m256 {
    let x = _mm256_max_ps(x, _mm256_set1_ps(-87.3));
    let t = _mm256_mul_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E));
    let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(t);
    let f = _mm256_fmsub_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E), n);
    let c = EXP2_TAYLOR;
    let mut p = _mm256_set1_ps(c[6]);
    for &ck in c[..6].iter().rev() {
        p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(ck));
    }
    // n >= -126 after the clamp, so n + 127 is a normal exponent.
    let two_n = _mm256_slli_epi32::<23>(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)));
    _mm256_mul_ps(p, _mm256_castsi256_ps(two_n))
}

/// The largest of 8 lanes.
#[target_feature(enable = "avx2,fma")]
#[inline]
fn max_of_256(v: __m256) -> f32 {
    let m = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let m = _mm_max_ps(m, _mm_movehl_ps(m, m));
    _mm_cvtss_f32(_mm_max_ss(m, _mm_shuffle_ps::<1>(m, m)))
}

/// The sum of 8 lanes.
#[target_feature(enable = "avx2,fma")]
#[inline]
fn sum_of_256(v: __m256) -> f32 {
    let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    _mm_cvtss_f32(_mm_add_ss(s, _mm_shuffle_ps::<1>(s, s)))
}

/// `row <- exp(row - max)` of `N` rows of `n` at once, returning their sums, the maximum
/// taken from the 16 lanes [`scores_256`] kept (no pass of its own): rows interleaved so that
/// their exp chains overlap. Each row gets the same operations in the same order whatever `N`.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn softmax_rows_256<const N: usize>(rows: [*mut f32; N], n: usize, max: [&[f32; 16]; N]) -> [f32; N] {
    let full = n / 8 * 8;
    // SAFETY: whole vectors below `full`, the masked tail inside each row (caller: n values).
    unsafe {
        let mut m = [_mm256_setzero_ps(); N];
        for r in 0..N {
            let lanes = _mm256_max_ps(_mm256_loadu_ps(max[r].as_ptr()), _mm256_loadu_ps(max[r].as_ptr().add(8)));
            m[r] = _mm256_set1_ps(max_of_256(lanes));
        }
        let mut s = [_mm256_setzero_ps(); N];
        let mut i = 0;
        while i + 16 <= full {
            for r in 0..N {
                let p = rows[r];
                let e0 = exp_256(_mm256_sub_ps(_mm256_loadu_ps(p.add(i)), m[r]));
                let e1 = exp_256(_mm256_sub_ps(_mm256_loadu_ps(p.add(i + 8)), m[r]));
                _mm256_storeu_ps(p.add(i), e0);
                _mm256_storeu_ps(p.add(i + 8), e1);
                s[r] = _mm256_add_ps(s[r], _mm256_add_ps(e0, e1));
            }
            i += 16;
        }
        let tail = _mm256_castps_si256(first_lanes_256(n - full));
        for r in 0..N {
            let p = rows[r];
            if i < full {
                let e = exp_256(_mm256_sub_ps(_mm256_loadu_ps(p.add(i)), m[r]));
                _mm256_storeu_ps(p.add(i), e);
                s[r] = _mm256_add_ps(s[r], e);
            }
            if full < n {
                let e = exp_256(_mm256_sub_ps(_mm256_maskload_ps(p.add(full), tail), m[r]));
                _mm256_maskstore_ps(p.add(full), tail, e);
                s[r] = _mm256_add_ps(s[r], _mm256_and_ps(e, _mm256_castsi256_ps(tail)));
            }
        }
        let mut sums = [0.0f32; N];
        for r in 0..N {
            sums[r] = sum_of_256(s[r]);
        }
        sums
    }
}

#[target_feature(enable = "avx2,fma")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn values_256<const R: usize>(
    sc: *const f32,
    lkp: usize,
    vp: *const f32,
    dvp: usize,
    d0: usize,
    lk: usize,
    _dims: usize,
    acc: *mut f32,
) {
    // SAFETY: the caller's ranges (see `Tiles`).
    unsafe {
        let mut a0 = [_mm256_setzero_ps(); R];
        let mut a1 = [_mm256_setzero_ps(); R];
        for j in 0..lk {
            let v0 = _mm256_loadu_ps(vp.add(j * dvp + d0));
            let v1 = _mm256_loadu_ps(vp.add(j * dvp + d0 + 8));
            for r in 0..R {
                let p = _mm256_set1_ps(*sc.add(r * lkp + j));
                a0[r] = _mm256_fmadd_ps(p, v0, a0[r]);
                a1[r] = _mm256_fmadd_ps(p, v1, a1[r]);
            }
        }
        for r in 0..R {
            _mm256_storeu_ps(acc.add(r * 16), a0[r]);
            _mm256_storeu_ps(acc.add(r * 16 + 8), a1[r]);
        }
    }
}

#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn softmax_256(row: &mut [f32], max: &[f32; 16]) -> f32 {
    // SAFETY: one row of its own length.
    unsafe { softmax_rows_256::<1>([row.as_mut_ptr()], row.len(), [max])[0] }
}

forward_tiles! {
    Avx2 { const J: usize = 16; }
    pack_keys(k: *const f32, token: isize, dim: isize, lk: usize, hd: usize, kt: *mut f32, ks: usize) => pack_keys_256;
    softmax(row: &mut [f32], max: &[f32; 16]) -> f32 => softmax_256;
    softmax_rows<N>(rows: [*mut f32; N], n: usize, max: [&[f32; 16]; N]) -> [f32; N] => softmax_rows_256;
    scores<R>(
        qa: *const f32, kt: *const f32, ks: usize, lkp: usize, j0: usize, valid: usize, hd: usize, sc: *mut f32,
        max: *mut f32,
    ) => scores_256;
    values<R>(
        sc: *const f32, lkp: usize, vp: *const f32, dvp: usize, d0: usize, lk: usize, dims: usize, acc: *mut f32,
    ) => values_256;
}
