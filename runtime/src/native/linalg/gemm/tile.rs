//! The product's micro-kernels: one register tile `out[mr x nr] = a_panel^T b_panel` per
//! instruction set (AVX-512 on 32- and 16-wide panels and on rows of A read in place, AVX2+FMA,
//! NEON, portable), picked by the kernel kind and the tile's shape ([`KernelKind::tile`]).
//!
//! What it is for: the innermost loop of [`super::gemm`], apart from the blocking around it.
//! What it must never do: read past the panels its caller packed or write past one tile.

use crate::native::linalg::isa::KernelKind;

impl KernelKind {
    /// `out[mr x nr] = a_panel(kc x mr)^T b_panel(kc x nr)`, `mr` this kernel's MR or one of
    /// [`Self::rows_for`]'s or [`Self::panel_rows`]', `nr` its NR (or 16 on AVX-512).
    #[inline]
    pub(super) fn tile(self, mr: usize, nr: usize, kc: usize, a: *const f32, b: *const f32, out: &mut [f32; MAX_TILE]) {
        // SAFETY: the callers pass panels of `kc * mr` and `kc * nr` packed values (see `pack`),
        // and `out` holds MAX_TILE >= mr * nr values; the target features were detected at load.
        unsafe {
            let out = out.as_mut_ptr();
            match (self, nr, mr) {
                // 16-wide panels come only with packed weights (8 or 12 rows).
                #[cfg(target_arch = "x86_64")]
                (Self::Avx512, 16, 8) => tile_avx512_16::<8>(kc, a, b, out),
                #[cfg(target_arch = "x86_64")]
                (Self::Avx512, 16, _) => tile_avx512_16::<12>(kc, a, b, out),
                #[cfg(target_arch = "x86_64")]
                (Self::Avx512, _, 1) => tile_avx512::<1>(kc, a, b, out),
                #[cfg(target_arch = "x86_64")]
                (Self::Avx512, _, 2) => tile_avx512::<2>(kc, a, b, out),
                #[cfg(target_arch = "x86_64")]
                (Self::Avx512, _, 4) => tile_avx512::<4>(kc, a, b, out),
                #[cfg(target_arch = "x86_64")]
                (Self::Avx512, _, 8) => tile_avx512::<8>(kc, a, b, out),
                #[cfg(target_arch = "x86_64")]
                (Self::Avx512, _, _) => tile_avx512::<12>(kc, a, b, out),
                #[cfg(target_arch = "x86_64")]
                (Self::Avx2, _, 1) => tile_avx2::<1>(kc, a, b, out),
                #[cfg(target_arch = "x86_64")]
                (Self::Avx2, _, 2) => tile_avx2::<2>(kc, a, b, out),
                #[cfg(target_arch = "x86_64")]
                (Self::Avx2, _, _) => tile_avx2::<6>(kc, a, b, out),
                #[cfg(target_arch = "aarch64")]
                (Self::Neon, _, _) => body::<8, 8, true>(kc, a, b, out),
                _ => body::<4, 8, false>(kc, a, b, out),
            }
        }
    }
}

impl KernelKind {
    /// Whether [`Self::tile_rows`] reads A in place for `mr`-row tiles on `nr`-wide panels.
    pub(super) fn reads_rows(self, mr: usize, nr: usize) -> bool {
        cfg!(target_arch = "x86_64") && self == Self::Avx512 && nr == 32 && matches!(mr, 1 | 2 | 4 | 8 | 12)
    }

    /// [`Self::tile`] with A's `rows` rows at stride `lda` (see [`tile_avx512_rows`]).
    #[inline]
    #[allow(clippy::too_many_arguments)]
    pub(super) fn tile_rows(
        self,
        mr: usize,
        kc: usize,
        a: *const f32,
        lda: usize,
        rows: usize,
        b: *const f32,
        out: &mut [f32; MAX_TILE],
    ) {
        debug_assert!(self.reads_rows(mr, 32) && rows >= 1);
        // SAFETY: see `tile_avx512_rows`; only called when `reads_rows` held.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            let out = out.as_mut_ptr();
            match mr {
                1 => tile_avx512_rows::<1>(kc, a, lda, rows, b, out),
                2 => tile_avx512_rows::<2>(kc, a, lda, rows, b, out),
                4 => tile_avx512_rows::<4>(kc, a, lda, rows, b, out),
                8 => tile_avx512_rows::<8>(kc, a, lda, rows, b, out),
                _ => tile_avx512_rows::<12>(kc, a, lda, rows, b, out),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (mr, kc, a, lda, rows, b, out);
    }
}

pub(super) const MAX_TILE: usize = MAX_MR * 32;
/// The tallest panel of any kind (AVX-512's 12 rows).
pub(super) const MAX_MR: usize = 12;

/// The micro-kernel, written once: the compiler keeps `c` in vector registers when MR and NR fit
/// the register file of the target features it is compiled for.
#[inline(always)]
unsafe fn body<const MR: usize, const NR: usize, const FMA: bool>(
    kc: usize,
    a: *const f32,
    b: *const f32,
    out: *mut f32,
) {
    let mut c = [[0.0f32; NR]; MR];
    for p in 0..kc {
        // SAFETY: p < kc, panels hold kc rows of MR (resp. NR) values.
        let (ap, bp) = unsafe { (&*(a.add(p * MR) as *const [f32; MR]), &*(b.add(p * NR) as *const [f32; NR])) };
        for i in 0..MR {
            for j in 0..NR {
                c[i][j] = if FMA { ap[i].mul_add(bp[j], c[i][j]) } else { c[i][j] + ap[i] * bp[j] };
            }
        }
    }
    for (i, row) in c.iter().enumerate() {
        // SAFETY: out holds at least MR * NR values.
        unsafe { std::ptr::copy_nonoverlapping(row.as_ptr(), out.add(i * NR), NR) };
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn tile_avx512<const MR: usize>(kc: usize, a: *const f32, b: *const f32, out: *mut f32) {
    use std::arch::x86_64::*;
    // Written with intrinsics rather than through `body`: for some MR (8) the compiler vectorised
    // the generic loops across rows, with gathers, ten times slower. Same multiply-adds in the
    // same order as `body`, so the same bits.
    // SAFETY: forwarded from `tile`: kc rows of MR (A) and 32 (B) values, MR x 32 outputs.
    unsafe {
        let mut c0 = [_mm512_setzero_ps(); MR];
        let mut c1 = [_mm512_setzero_ps(); MR];
        for p in 0..kc {
            let b0 = _mm512_loadu_ps(b.add(p * 32));
            let b1 = _mm512_loadu_ps(b.add(p * 32 + 16));
            for i in 0..MR {
                let x = _mm512_set1_ps(*a.add(p * MR + i));
                c0[i] = _mm512_fmadd_ps(x, b0, c0[i]);
                c1[i] = _mm512_fmadd_ps(x, b1, c1[i]);
            }
        }
        for i in 0..MR {
            _mm512_storeu_ps(out.add(i * 32), c0[i]);
            _mm512_storeu_ps(out.add(i * 32 + 16), c1[i]);
        }
    }
}

/// [`tile_avx512`] with A read where it lies, row `i` at `a + i * lda` (depth contiguous), instead
/// of from a packed panel: a row-major activation (a linear layer's input) then needs no packing,
/// whose strided gathers cost a tenth of the denoiser's products. Rows past `rows` repeat the last
/// (their results are never stored), so nothing outside A is read. Same multiply-adds in the same
/// order, so the same bits as the packed form. A twin of [`tile_avx512`] on purpose: one generic
/// tile over both ways of reading A measured 3-10% slower on the products that read in place.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn tile_avx512_rows<const MR: usize>(
    kc: usize,
    a: *const f32,
    lda: usize,
    rows: usize,
    b: *const f32,
    out: *mut f32,
) {
    use std::arch::x86_64::*;
    // SAFETY: forwarded from `Job::task_body`: `rows` rows of kc values at stride lda (A), kc rows
    // of 32 (B), MR x 32 outputs.
    unsafe {
        let row: [*const f32; MR] = std::array::from_fn(|i| a.add(i.min(rows - 1) * lda));
        let mut c0 = [_mm512_setzero_ps(); MR];
        let mut c1 = [_mm512_setzero_ps(); MR];
        for p in 0..kc {
            let b0 = _mm512_loadu_ps(b.add(p * 32));
            let b1 = _mm512_loadu_ps(b.add(p * 32 + 16));
            for i in 0..MR {
                let x = _mm512_set1_ps(*row[i].add(p));
                c0[i] = _mm512_fmadd_ps(x, b0, c0[i]);
                c1[i] = _mm512_fmadd_ps(x, b1, c1[i]);
            }
        }
        for i in 0..MR {
            _mm512_storeu_ps(out.add(i * 32), c0[i]);
            _mm512_storeu_ps(out.add(i * 32 + 16), c1[i]);
        }
    }
}

/// [`tile_avx512`] on 16-wide panels: one register per row, for products of 16 columns (the
/// Winograd tiles of an 8x8 image), which half-fill a 32-wide panel.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
#[allow(clippy::needless_range_loop)] // the register tile's rows, indexed as in `tile_avx512`
unsafe fn tile_avx512_16<const MR: usize>(kc: usize, a: *const f32, b: *const f32, out: *mut f32) {
    use std::arch::x86_64::*;
    // SAFETY: forwarded from `tile`: kc rows of MR (A) and 16 (B) values, MR x 16 outputs.
    unsafe {
        let mut c = [_mm512_setzero_ps(); MR];
        for p in 0..kc {
            let b0 = _mm512_loadu_ps(b.add(p * 16));
            for i in 0..MR {
                c[i] = _mm512_fmadd_ps(_mm512_set1_ps(*a.add(p * MR + i)), b0, c[i]);
            }
        }
        for i in 0..MR {
            _mm512_storeu_ps(out.add(i * 16), c[i]);
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_avx2<const MR: usize>(kc: usize, a: *const f32, b: *const f32, out: *mut f32) {
    // SAFETY: forwarded from `tile`.
    unsafe { body::<MR, 16, true>(kc, a, b, out) }
}
