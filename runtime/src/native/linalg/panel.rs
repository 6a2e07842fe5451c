//! The panel layout the products read: which panel heights and widths each kernel kind uses,
//! how a product's depth is cut into blocks, and everything that writes operands in that layout
//! (constant weights packed once at load, [`Packed`]; activations packed per task, [`pack`]; a
//! convolution's im2col columns unfolded straight into panels, [`im2col_block`]; a cursor for
//! writers elsewhere, such as the Winograd input transform, [`PanelRow`]).
//!
//! What it is for: one definition of the layout, so the product and every writer agree on it.
//! What it must never do: allocate outside [`Packed`]'s construction at load, or write past the
//! panels its caller sized.

use half::f16;
use half::slice::HalfFloatSliceExt;

use super::aligned::Aligned;
use super::isa::{KernelKind, multiversion};

/// How the plan stores its packed weights (the constant operands of products and
/// convolutions). Activations, accumulation and every other constant stay f32 either way.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum WeightPrecision {
    /// Full precision: the plan's parity with tract and the training framework (1e-4).
    #[default]
    F32,
    /// Half the bytes: each weight rounded to the nearest f16 at load and widened back to f32,
    /// one panel at a time, as a product reads it. Less memory traffic where weights stream from
    /// memory, one conversion per panel read; on the AVX2 EPYC of docs/BENCHMARKS.md the step
    /// time did not move consistently either way.
    F16,
    /// The 1x1 convolutions in 8-bit integers (the bulk of a ResNet trunk's products): weights
    /// quantized per output channel at load, the image per pixel at every step, summed exactly
    /// ([`super::int8`]); every other product keeps f32 weights. A quarter of those weights'
    /// bytes and about twice the multiply-adds per instruction on AVX2, for an error
    /// docs/BENCHMARKS.md measures on the official cases.
    Int8,
    /// [`Self::Int8`], and the 16 products of each Winograd 3x3 convolution in int8 too (each
    /// tile position's weights quantized per output channel, its transformed input per tile):
    /// the trunk's two largest kinds of product both in integers, for more trajectory error
    /// than [`Self::Int8`] (docs/BENCHMARKS.md measures both).
    Int8Winograd,
}

impl WeightPrecision {
    /// The name `FromStr` reads.
    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::F16 => "f16",
            Self::Int8 => "int8",
            Self::Int8Winograd => "int8-winograd",
        }
    }

    /// Whether some products run in 8-bit integers (which only some kernel kinds have).
    pub fn is_int8(self) -> bool {
        matches!(self, Self::Int8 | Self::Int8Winograd)
    }
}

impl std::fmt::Display for WeightPrecision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A weight precision that is none of `f32`, `f16`, `int8`, `int8-winograd`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown weight precision `{0}` (expected f32, f16, int8 or int8-winograd)")]
pub struct UnknownPrecision(String);

impl std::str::FromStr for WeightPrecision {
    type Err = UnknownPrecision;
    fn from_str(s: &str) -> Result<Self, UnknownPrecision> {
        [Self::F32, Self::F16, Self::Int8, Self::Int8Winograd]
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| UnknownPrecision(s.to_owned()))
    }
}

/// Depth of one packed block: a `KC x NR` panel of B and an `MR x KC` panel of A stay in L1.
pub(crate) const KC: usize = 256;
/// Up to this depth a product is one block: a remainder block (32 of the stem's 288) would cost a
/// second pass over C for an eighth of the work, and the A panel (12 x 384) still stays in L1.
pub(crate) const KC_ONE: usize = 384;

/// The depth block `(k0, kc)` holding depth row `kk` of a product of depth `k`: what packing,
/// panel writers and the product agree on.
#[inline]
pub(crate) fn depth_block(k: usize, kk: usize) -> (usize, usize) {
    if k <= KC_ONE {
        (0, k)
    } else {
        let k0 = kk / KC * KC;
        (k0, KC.min(k - k0))
    }
}

/// Depth blocks of a product of depth `k` (one for `k == 0`).
#[inline]
pub(crate) fn depth_blocks(k: usize) -> usize {
    if k <= KC_ONE { 1 } else { k.div_ceil(KC) }
}

impl KernelKind {
    /// Rows of this kind's register tile (MR): the panel height of a left operand.
    pub(crate) fn mr(self) -> usize {
        match self {
            Self::Avx512 => 12,
            Self::Avx2 => 6,
            Self::Neon => 8,
            Self::Portable => 4,
        }
    }

    /// Columns of this kind's register tile (NR): the panel width of a right operand.
    pub(crate) fn nr(self) -> usize {
        match self {
            Self::Avx512 => 32,
            Self::Avx2 => 16,
            Self::Neon => 8,
            Self::Portable => 8,
        }
    }

    /// The panel height for a product whose left operand has `m` rows and is packed per call: a
    /// shorter tile when `m` is below the kernel's (adaLN's modulation and the prediction heads
    /// multiply one or two rows, which in a 12-row tile wasted 11 of 12 multiply-adds).
    pub(crate) fn rows_for(self, m: usize) -> usize {
        match (self, m) {
            (Self::Avx512 | Self::Avx2, 1) => 1,
            (Self::Avx512 | Self::Avx2, 2) => 2,
            (Self::Avx512, 3 | 4) => 4,
            _ => self.mr(),
        }
    }

    /// The panel height for constant weights of `m` rows, packed once: 8 instead of 12 for a few
    /// rows that 8 divides and 12 does not (the CLIP stem's and layer1's 32 and 64 output
    /// channels, which 12-row panels cover at 89%). Taller weights keep 12: their padding is a
    /// few percent, and 8-row panels would read B's panels half as often again.
    pub(crate) fn panel_rows(self, m: usize) -> usize {
        match self {
            Self::Avx512 if m <= 64 && !m.is_multiple_of(12) && m.is_multiple_of(8) => 8,
            _ => self.mr(),
        }
    }
}

/// Packs `count` rows (along the output dimension) of depth `k0..k0 + kc` into panels of `r` rows,
/// zero-padding the last panel: `dst[(panel * kc + kk) * r + i]`. `outer` is the stride between
/// rows, `depth` the stride along k.
///
/// # Safety
/// `src` must be readable at every `row * outer + kk * depth` used, `dst` writable for
/// `ceil(count / r) * r * kc` values.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(crate) unsafe fn pack(
    dst: *mut f32,
    src: *const f32,
    outer: isize,
    depth: isize,
    count: usize,
    r: usize,
    k0: usize,
    kc: usize,
) {
    let panels = count.div_ceil(r);
    for p in 0..panels {
        let rows = r.min(count - p * r);
        for kk in 0..kc {
            // SAFETY: within the ranges the caller guarantees.
            unsafe {
                let d = dst.add((p * kc + kk) * r);
                let s = src.offset((k0 + kk) as isize * depth + (p * r) as isize * outer);
                if outer == 1 && rows == 32 {
                    // The AVX-512 panel: a fixed-size copy the compiler keeps inline (a
                    // `memmove` call per 32 floats cost more than the copy).
                    (d as *mut [f32; 32]).write_unaligned((s as *const [f32; 32]).read_unaligned());
                } else if outer == 1 {
                    std::ptr::copy_nonoverlapping(s, d, rows);
                } else {
                    for i in 0..rows {
                        *d.add(i) = *s.offset(i as isize * outer);
                    }
                }
                for i in rows..r {
                    *d.add(i) = 0.0;
                }
            }
        }
    }
}

/// How a [`Packed`] operand holds its panels (the same layout either way).
#[derive(Debug)]
enum Panels {
    F32(Aligned),
    F16(Vec<f16>),
}

/// A constant operand packed once for one kernel: A as `MR` panels or B as `NR` panels, per
/// `KC` block; in f32, or in f16 after [`Self::store_f16`] (half the bytes).
#[derive(Debug)]
pub(crate) struct Packed {
    panels: Panels,
    rows: usize,
    k: usize,
    /// Rows per panel (the product's MR when on the left, NR on the right).
    pub(crate) r: usize,
}

impl Packed {
    /// Packs row-major `a (m x k)` as the left operand.
    pub(crate) fn lhs(kind: KernelKind, a: &[f32], m: usize, k: usize) -> Self {
        Self::new(a, m, k, kind.panel_rows(m), k as isize, 1)
    }

    /// Packs row-major `b (k x n)` as the right operand.
    pub(crate) fn rhs(kind: KernelKind, b: &[f32], k: usize, n: usize) -> Self {
        Self::new(b, n, k, kind.nr(), 1, n as isize)
    }

    fn new(src: &[f32], rows: usize, k: usize, r: usize, outer: isize, depth: isize) -> Self {
        assert_eq!(src.len(), rows * k, "packed operand size");
        let pad = rows.div_ceil(r) * r;
        let mut data = Aligned::zeroed(pad * k);
        let base = data.as_mut_ptr();
        for kb in 0..depth_blocks(k) {
            let (k0, kc) = depth_block(k, kb * KC);
            // SAFETY: block kb starts at k0 * pad and holds pad * kc values; src is rows x k.
            unsafe { pack(base.add(k0 * pad), src.as_ptr(), outer, depth, rows, r, k0, kc) };
        }
        Self { panels: Panels::F32(data), rows, k, r }
    }

    /// Stores the panels in f16 (each value rounded to nearest), freeing the f32 copy. At load.
    pub(crate) fn store_f16(&mut self) {
        if let Panels::F32(data) = &self.panels {
            let mut half = vec![f16::ZERO; data.as_slice().len()];
            half.convert_from_f32_slice(data.as_slice());
            self.panels = Panels::F16(half);
        }
    }

    pub(crate) fn is_f16(&self) -> bool {
        matches!(self.panels, Panels::F16(_))
    }

    /// Bytes the panels take.
    pub(crate) fn bytes(&self) -> usize {
        match &self.panels {
            Panels::F32(d) => 4 * d.as_slice().len(),
            Panels::F16(h) => 2 * h.len(),
        }
    }

    #[cfg(test)]
    pub(crate) fn data_for_test(&self) -> &[f32] {
        match &self.panels {
            Panels::F32(d) => d.as_slice(),
            Panels::F16(_) => &[],
        }
    }

    fn offset(&self, kb: usize, row: usize) -> usize {
        let pad = self.rows.div_ceil(self.r) * self.r;
        let (k0, kc) = depth_block(self.k, kb * KC);
        k0 * pad + row * kc
    }

    /// The panels of block `kb` starting at row `row` (a multiple of `r`), where they lie in
    /// f32; `None` for f16 panels, which [`Self::widen`] gives.
    pub(crate) fn block(&self, kb: usize, row: usize) -> Option<*const f32> {
        match &self.panels {
            Panels::F32(d) => Some(d.as_slice()[self.offset(kb, row)..].as_ptr()),
            Panels::F16(_) => None,
        }
    }

    /// Widens `len` values of block `kb` from row `row` on (whole panels of it) into `dst`, with
    /// `kind`'s instructions: the f16 form's [`Self::block`]. Nothing for f32 panels.
    ///
    /// # Safety
    /// `dst` writable over `len` floats; the panels lie inside the block; `kind` runs here.
    #[inline]
    pub(crate) unsafe fn widen(&self, kind: KernelKind, kb: usize, row: usize, len: usize, dst: *mut f32) {
        if let Panels::F16(h) = &self.panels {
            let src = &h[self.offset(kb, row)..][..len];
            // SAFETY: the caller's.
            unsafe { widen_f16(kind, src.as_ptr(), dst, len) }
        }
    }
}

multiversion! {
    /// `dst[i] = src[i]` as f32 for i < len: on x86 eight values per F16C instruction, inline
    /// (half's slice conversion calls a function per eight values, which cost more than the
    /// products it fed), elsewhere by half's conversion.
    ///
    /// # Safety
    /// `src` readable and `dst` writable over `len` values.
    unsafe fn widen_f16(src: *const f16, dst: *mut f32, len: usize) {
        avx512 => widen_x86,
        avx2 => widen_x86,
        other => widen_portable,
    }
}

#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn widen_x86(src: *const f16, dst: *mut f32, len: usize) {
    use std::arch::x86_64::*;
    let whole = len / 8 * 8;
    // SAFETY: inside the caller's `len`; only compiled into the copies with F16C enabled
    // (AVX2's explicitly, AVX-512's by implication).
    unsafe {
        for i in (0..whole).step_by(8) {
            let h = _mm_loadu_si128(src.add(i) as *const __m128i);
            _mm256_storeu_ps(dst.add(i), _mm256_cvtph_ps(h));
        }
        for i in whole..len {
            *dst.add(i) = (*src.add(i)).to_f32();
        }
    }
}

#[inline(always)]
unsafe fn widen_portable(src: *const f16, dst: *mut f32, len: usize) {
    // SAFETY: the caller's.
    let (src, dst) = unsafe { (std::slice::from_raw_parts(src, len), std::slice::from_raw_parts_mut(dst, len)) };
    src.convert_to_f32_slice(dst);
}

/// Convolution geometry (2-D, one group, no dilation).
#[derive(Debug, Clone, Copy)]
pub(crate) struct ConvShape {
    pub(crate) cin: usize,
    pub(crate) h: usize,
    pub(crate) w: usize,
    pub(crate) k: [usize; 2],
    pub(crate) stride: [usize; 2],
    /// top, left
    pub(crate) pad: [usize; 2],
    pub(crate) ho: usize,
    pub(crate) wo: usize,
}

/// Unfolds input channels `channels` of one image `(cin, h, w)` into their rows of the columns
/// `(cin * kh * kw, ho * wo)`, zeros for padding.
///
/// # Safety
/// `x` holds `cin * h * w`, `col` `cin * kh * kw * ho * wo` elements.
#[cfg(test)]
pub(crate) unsafe fn im2col(x: *const f32, col: *mut f32, c: &ConvShape, channels: std::ops::Range<usize>) {
    let n = c.ho * c.wo;
    for ci in channels {
        for ky in 0..c.k[0] {
            for kx in 0..c.k[1] {
                let row = (ci * c.k[0] + ky) * c.k[1] + kx;
                // SAFETY: caller.
                let dst = unsafe { std::slice::from_raw_parts_mut(col.add(row * n), n) };
                for oy in 0..c.ho {
                    let y = (oy * c.stride[0] + ky) as isize - c.pad[0] as isize;
                    let line = &mut dst[oy * c.wo..(oy + 1) * c.wo];
                    if y < 0 || y >= c.h as isize {
                        line.fill(0.0);
                        continue;
                    }
                    // SAFETY: row y of plane ci exists.
                    let src = unsafe { std::slice::from_raw_parts(x.add((ci * c.h + y as usize) * c.w), c.w) };
                    for (ox, d) in line.iter_mut().enumerate() {
                        let xx = (ox * c.stride[1] + kx) as isize - c.pad[1] as isize;
                        *d = if xx < 0 || xx >= c.w as isize { 0.0 } else { src[xx as usize] };
                    }
                }
            }
        }
    }
}

/// Depth rows `k0..k0 + kc` and columns `j0..j0 + nl` of the im2col matrix of `x` for `c`,
/// written as one packed block of B (panels of `nr` columns, `dst[(panel * kc + kk) * nr +
/// lane]`, the last panel zero-padded): what [`super::gemm::gemm`] packs for a task, without the
/// whole matrix ever existing.
///
/// # Safety
/// `x` holds the convolution's input image, `dst` `ceil(nl / nr) * nr * kc` values.
#[allow(clippy::too_many_arguments)]
#[inline(always)] // into each target-feature copy of a product's task (`gemm::run_task`)
pub(crate) unsafe fn im2col_block(
    x: *const f32,
    c: &ConvShape,
    dst: *mut f32,
    k0: usize,
    kc: usize,
    j0: usize,
    nl: usize,
    nr: usize,
) {
    let (kh, kw) = (c.k[0], c.k[1]);
    let padded = nl.div_ceil(nr) * nr;
    for kk in 0..kc {
        let row = k0 + kk;
        let (ci, ky, kx) = (row / (kh * kw), row / kw % kh, row % kw);
        // SAFETY: row kk of the block's panels lies inside `dst` (caller).
        let mut out = PanelRow { at: unsafe { dst.add(kk * nr) }, lane: 0, nr, jump: kc * nr };
        // Output columns whose input column is inside the image .
        let lo = c.pad[1].saturating_sub(kx).div_ceil(c.stride[1]).min(c.wo);
        let hi = (c.w + c.pad[1]).saturating_sub(kx).div_ceil(c.stride[1]).clamp(lo, c.wo);
        let (mut oy, mut ox) = (j0 / c.wo, j0 % c.wo);
        let mut left = nl;
        while left > 0 {
            let end = c.wo.min(ox + left);
            let y = (oy * c.stride[0] + ky) as isize - c.pad[0] as isize;
            if y < 0 || y >= c.h as isize {
                out.zeros(end - ox);
            } else {
                // SAFETY: row y of plane ci exists.
                let src = unsafe { std::slice::from_raw_parts(x.add((ci * c.h + y as usize) * c.w), c.w) };
                let (a, b) = (lo.clamp(ox, end), hi.clamp(ox, end));
                out.zeros(a - ox);
                if b > a {
                    let first = a * c.stride[1] + kx - c.pad[1];
                    if c.stride[1] == 1 {
                        out.copy(&src[first..first + (b - a)]);
                    } else {
                        (a..b).for_each(|o| out.put(src[o * c.stride[1] + kx - c.pad[1]]));
                    }
                }
                out.zeros(end - b);
            }
            left -= end - ox;
            ox = 0;
            oy += 1;
        }
        out.zeros(padded - nl);
    }
}

/// A write cursor along one depth row of a right operand in the product's panel layout (the
/// depth blocks of [`depth_block`], panels of `nr` columns): `nr` lanes per panel, panels `jump` apart.
pub(crate) struct PanelRow {
    at: *mut f32,
    lane: usize,
    nr: usize,
    jump: usize,
}

impl PanelRow {
    /// The cursor at column 0 of depth row `kk` of panels over `depth` rows and `cols` columns.
    ///
    /// # Safety
    /// `panels` holds `depth * ceil(cols / nr) * nr` values; the cursor then writes at most
    /// `ceil(cols / nr) * nr` lanes.
    pub(crate) unsafe fn new(panels: *mut f32, kk: usize, depth: usize, cols: usize, nr: usize) -> Self {
        let (k0, kcl) = depth_block(depth, kk);
        let pad = cols.div_ceil(nr) * nr;
        // SAFETY: row kk of block k0 lies inside the panels (caller).
        Self { at: unsafe { panels.add(k0 * pad + (kk - k0) * nr) }, lane: 0, nr, jump: kcl * nr }
    }

    #[inline(always)]
    pub(crate) fn put(&mut self, v: f32) {
        // SAFETY: the cursor stays inside the row it was created for (see `im2col_panels`).
        unsafe {
            *self.at.add(self.lane) = v;
            self.lane += 1;
            if self.lane == self.nr {
                self.lane = 0;
                self.at = self.at.add(self.jump);
            }
        }
    }

    #[inline(always)]
    pub(crate) fn copy(&mut self, mut src: &[f32]) {
        while !src.is_empty() {
            let take = (self.nr - self.lane).min(src.len());
            // SAFETY: as in `put`; `take` lanes fit in the current panel.
            unsafe { std::ptr::copy_nonoverlapping(src.as_ptr(), self.at.add(self.lane), take) };
            src = &src[take..];
            self.lane += take;
            if self.lane == self.nr {
                self.lane = 0;
                // SAFETY: as in `put`.
                self.at = unsafe { self.at.add(self.jump) };
            }
        }
    }

    #[inline(always)]
    pub(crate) fn zeros(&mut self, mut count: usize) {
        while count > 0 {
            let take = (self.nr - self.lane).min(count);
            // SAFETY: as in `copy`.
            unsafe { std::ptr::write_bytes(self.at.add(self.lane), 0, take) };
            count -= take;
            self.lane += take;
            if self.lane == self.nr {
                self.lane = 0;
                // SAFETY: as in `put`.
                self.at = unsafe { self.at.add(self.jump) };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::native::linalg::isa::kernel_tests;

    kernel_tests!(im2col_blocks_equal_blocks_of_the_packed_im2col_matrix);

    fn im2col_blocks_equal_blocks_of_the_packed_im2col_matrix(kind: KernelKind) {
        // 306 rows of depth (one block) and 450 (two), a partial last panel; stride 1 and 2,
        // padding wider than the kernel's reach, and a 7x7 stem.
        let shapes = [
            ConvShape { cin: 34, h: 9, w: 7, k: [3, 3], stride: [2, 1], pad: [1, 1], ho: 5, wo: 7 },
            ConvShape { cin: 50, h: 6, w: 7, k: [3, 3], stride: [1, 1], pad: [1, 1], ho: 6, wo: 7 },
            ConvShape { cin: 5, h: 11, w: 13, k: [3, 3], stride: [1, 1], pad: [1, 1], ho: 11, wo: 13 },
            ConvShape { cin: 3, h: 12, w: 10, k: [3, 3], stride: [2, 2], pad: [1, 1], ho: 6, wo: 5 },
            ConvShape { cin: 2, h: 16, w: 15, k: [7, 7], stride: [2, 2], pad: [3, 3], ho: 8, wo: 8 },
            ConvShape { cin: 4, h: 5, w: 5, k: [3, 3], stride: [1, 1], pad: [3, 2], ho: 9, wo: 7 },
        ];
        for c in &shapes {
            let x: Vec<f32> = (0..c.cin * c.h * c.w).map(|i| i as f32 * 0.5 - 3.0).collect();
            let (rows, n) = (c.cin * c.k[0] * c.k[1], c.ho * c.wo);
            let mut plain = vec![0.0f32; rows * n];
            // SAFETY: sizes as documented.
            unsafe { im2col(x.as_ptr(), plain.as_mut_ptr(), c, 0..c.cin) };
            let packed = Packed::rhs(kind, &plain, rows, n);
            let nr = kind.nr();
            let pad = n.div_ceil(nr) * nr;
            for kb in 0..depth_blocks(rows) {
                let (k0, kc) = depth_block(rows, kb * KC);
                // Blocks starting at every panel, running to the end of the columns.
                for j0 in (0..n).step_by(nr) {
                    let nl = n - j0;
                    let mut block = vec![f32::NAN; nl.div_ceil(nr) * nr * kc];
                    // SAFETY: sizes as documented.
                    unsafe { im2col_block(x.as_ptr(), c, block.as_mut_ptr(), k0, kc, j0, nl, nr) };
                    let want = &packed.data_for_test()[k0 * pad + j0 * kc..k0 * pad + pad * kc];
                    assert_eq!(&block[..], want, "{kind:?} {c:?} rows {k0}+{kc} columns {j0}+{nl}");
                }
            }
        }
    }
}
