//! Products in 8-bit integers, for the 1x1 convolutions of a plan loaded with
//! [`WeightPrecision::Int8`](super::panel::WeightPrecision::Int8): `out = W x` with the weights
//! quantized once at load (per output channel, to -127..=127) and the image quantized at every
//! step, per pixel (all of a pixel's channels share one scale and one offset, 0..=127), summed
//! exactly in i32 and scaled back to f32 in the epilogue (bias, residual, ReLU as in f32).
//!
//! Why per pixel: a pixel's scale and offset factor out of the sum over its channels, so they
//! cost two multiplies per output in the epilogue, and one pixel's range is narrower than a
//! whole image's. The offset is the pixel's minimum or zero, whichever is lower: after a ReLU it
//! is zero, and zero stays exactly zero. Why 7-bit activations: AVX2's `vpmaddubsw` adds two
//! u8 x i8 products in i16 with saturation, and 2 x 127 x 127 never saturates, so every kernel
//! kind computes the same integers and, with the same scalar epilogue, the same outputs bit for
//! bit.
//!
//! It must never allocate in [`conv1x1`] and never read outside the image, weights and scratch
//! it is given; the layout ([`NR`] pixels by 4 channels per 32-bit lane) is this module's alone.

use super::isa::{KernelKind, multiversion};
use super::pool::{Pool, SharedPtrs};
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Pixels per register tile: two 8-lane AVX2 vectors of i32.
pub(crate) const NR: usize = 16;
/// Output channels per register tile (8 accumulators, 2 operands, a broadcast and temporaries in
/// 16 ymm registers).
pub(crate) const MR: usize = 4;
/// Pixels per task: one task quantizes this many pixels of every channel into its scratch (a
/// 256-channel block is 16 KB) and multiplies them by every weight panel.
pub(crate) const NB: usize = 64;
/// The largest quantized value of an activation (7 bits; see the module's docs).
const QX: f32 = 127.0;
/// The largest magnitude of a quantized weight.
const QW: f32 = 127.0;
/// Adding and subtracting 1.5 * 2^23 rounds an f32 below 2^22 to the nearest integer, ties to
/// even, in every instruction set: the same quantized values on every kind.
const ROUND: f32 = 12_582_912.0;

/// The weights of one 1x1 convolution in 8 bits, packed in panels of [`MR`] output channels:
/// panel p holds, per group of 4 input channels, `MR` rows of 4 bytes.
#[derive(Debug)]
pub(crate) struct QuantizedWeights {
    rows: usize,
    depth: usize,
    /// Groups of 4 input channels (the last zero-padded).
    quads: usize,
    panels: Vec<i8>,
    /// Per output channel (padded to whole panels): its scale, and the sum of its quantized
    /// weights (what a pixel's offset multiplies).
    scale: Vec<f32>,
    sums: Vec<i32>,
}

impl QuantizedWeights {
    /// Quantizes `w` (`rows x depth`, row-major) per row.
    pub(crate) fn new(w: &[f32], rows: usize, depth: usize) -> Self {
        assert_eq!(w.len(), rows * depth, "weights of {rows} x {depth}");
        let quads = depth.div_ceil(4);
        let padded = rows.div_ceil(MR) * MR;
        let mut panels = vec![0i8; padded * quads * 4];
        let (mut scale, mut sums) = (vec![0.0f32; padded], vec![0i32; padded]);
        for r in 0..rows {
            let row = &w[r * depth..(r + 1) * depth];
            let max = row.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let s = max / QW;
            scale[r] = s;
            let (panel, rr) = (r / MR, r % MR);
            for (k, &v) in row.iter().enumerate() {
                let q = if s > 0.0 { (v / s).round_ties_even().clamp(-QW, QW) as i8 } else { 0 };
                sums[r] += i32::from(q);
                panels[((panel * quads + k / 4) * MR + rr) * 4 + k % 4] = q;
            }
        }
        Self { rows, depth, quads, panels, scale, sums }
    }

    pub(crate) fn bytes(&self) -> usize {
        self.panels.len() + 4 * (self.scale.len() + self.sums.len())
    }

    pub(crate) fn rows(&self) -> usize {
        self.rows
    }

    pub(crate) fn depth(&self) -> usize {
        self.depth
    }

    /// f32 values of one thread's scratch for a product of `depth` input channels: [`NB`]
    /// pixels of every channel in bytes, then each pixel's offset and scale.
    pub(crate) fn scratch_len(depth: usize) -> usize {
        depth.div_ceil(4) * NB + 2 * NB
    }
}

/// The epilogue of [`conv1x1`], in this order: a bias per output channel, a residual of the
/// output's layout, a ReLU.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Epilogue {
    pub(crate) bias: Option<*const f32>,
    pub(crate) residual: Option<*const f32>,
    pub(crate) relu: bool,
}

impl Epilogue {
    /// The products alone.
    pub(crate) const NONE: Self = Self { bias: None, residual: None, relu: false };
}

/// [`conv1x1`] entirely on the calling thread, in its buffer `scratch` (a small product inside
/// an outer pool task: one of a Winograd convolution's 16).
///
/// # Safety
/// As [`conv1x1`], with `scratch` this thread's buffer.
pub(crate) unsafe fn conv1x1_on_thread(
    kind: KernelKind,
    w: &QuantizedWeights,
    x: *const f32,
    hw: usize,
    out: *mut f32,
    ep: &Epilogue,
    scratch: *mut f32,
) {
    let tile = Tile::of(kind);
    for blk in 0..hw.div_ceil(NB) {
        // SAFETY: block `blk` of the image and output, in the caller's buffer.
        unsafe { block(kind, w, x, hw, out, ep, blk * NB, scratch, tile) };
    }
}

/// `out (rows x hw) = W x (depth x hw)`, then `ep`, spread over `pool` by blocks of [`NB`]
/// pixels; `scratch(t)` is thread t's buffer of [`QuantizedWeights::scratch_len`] values.
///
/// # Safety
/// `x` readable over `depth x hw`, `out` (and `ep`'s residual) over `rows x hw`, `ep`'s bias over
/// `rows`; `scratch` gives each pool thread index a distinct buffer of at least
/// `scratch_len(depth)` 64-byte aligned f32 values; `kind` runs on this CPU.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn conv1x1(
    kind: KernelKind,
    w: &QuantizedWeights,
    x: *const f32,
    hw: usize,
    out: *mut f32,
    ep: &Epilogue,
    pool: &Pool,
    scratch: &(dyn Fn(usize) -> *mut f32 + Sync),
) {
    // SAFETY: the caller's contract; `Tile::of` picks a tile this CPU runs.
    unsafe { conv1x1_with(kind, Tile::of(kind), w, x, hw, out, ep, pool, scratch) }
}

/// [`conv1x1`] with the given tile kernels.
///
/// # Safety
/// As [`conv1x1`]; `tile` one that [`Tile::supported`] accepts for `kind`.
#[allow(clippy::too_many_arguments)]
unsafe fn conv1x1_with(
    kind: KernelKind,
    tile: Tile,
    w: &QuantizedWeights,
    x: *const f32,
    hw: usize,
    out: *mut f32,
    ep: &Epilogue,
    pool: &Pool,
    scratch: &(dyn Fn(usize) -> *mut f32 + Sync),
) {
    debug_assert!(tile.supported(kind));
    let blocks = hw.div_ceil(NB);
    let ptrs = SharedPtrs((x, out, *ep));
    let task = |blk: usize, th: usize| {
        let (x, out, ep) = ptrs.get();
        // SAFETY: block `blk` of the image and output; this thread's scratch (caller's contract).
        unsafe { block(kind, w, x, hw, out, &ep, blk * NB, scratch(th), tile) };
    };
    if blocks > 1 && pool.threads() > 1 {
        pool.run(blocks, &task);
    } else {
        (0..blocks).for_each(|b| task(b, 0));
    }
}

multiversion! {
    /// Quantizes pixels `p0..p0 + NB` (fewer at the image's end) into `sc`, then multiplies
    /// them by every panel of `w` and writes their outputs.
    unsafe fn block(
        w: &QuantizedWeights,
        x: *const f32,
        hw: usize,
        out: *mut f32,
        ep: &Epilogue,
        p0: usize,
        sc: *mut f32,
        tile: Tile,
    ) {
        avx512 => block_body::<true>,
        avx2 => block_body::<true>,
        other => block_body::<false>,
    }
}

/// The integer tile kernels, by what the CPU has beyond its kernel kind's features.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Tile {
    Portable,
    /// `vpmaddubsw`, `vpmaddwd`, `vpaddd` on 8 lanes.
    Avx2,
    /// AVX-VNNI's `vpdpbusd` on 8 lanes (Alder Lake, Zen 4 and later).
    AvxVnni,
    /// AVX-512BW's `vpmaddubsw`, `vpmaddwd`, `vpaddd` on 16 lanes, a whole block at once
    /// (Skylake-SP and other AVX-512 CPUs without VNNI).
    Avx512Bw,
    /// AVX-512 VNNI's `vpdpbusd` on 16 lanes, a whole block of pixels at once.
    Avx512Vnni,
}

impl Tile {
    fn of(kind: KernelKind) -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            match kind {
                KernelKind::Avx512 if has!("avx512vnni") => return Self::Avx512Vnni,
                KernelKind::Avx512 if has!("avx512bw") => return Self::Avx512Bw,
                KernelKind::Avx512 | KernelKind::Avx2 if has!("avxvnni") => return Self::AvxVnni,
                KernelKind::Avx512 | KernelKind::Avx2 => return Self::Avx2,
                _ => {}
            }
        }
        let _ = kind;
        Self::Portable
    }

    /// Whether code of `kind` may run this tile on this CPU.
    fn supported(self, kind: KernelKind) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            let simd = matches!(kind, KernelKind::Avx512 | KernelKind::Avx2);
            match self {
                Self::Portable => true,
                Self::Avx2 => simd,
                Self::AvxVnni => simd && has!("avxvnni"),
                Self::Avx512Bw => kind == KernelKind::Avx512 && has!("avx512bw"),
                Self::Avx512Vnni => kind == KernelKind::Avx512 && has!("avx512vnni"),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = kind;
            self == Self::Portable
        }
    }
}

/// See [`block`]; `SIMD`: compiled for AVX2 or AVX-512 (their tiles), else portable.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn block_body<const SIMD: bool>(
    w: &QuantizedWeights,
    x: *const f32,
    hw: usize,
    out: *mut f32,
    ep: &Epilogue,
    p0: usize,
    sc: *mut f32,
    tile: Tile,
) {
    let nb = NB.min(hw - p0);
    let quads = w.quads;
    let tile = if SIMD { tile } else { Tile::Portable };
    // SAFETY (whole body): `sc` holds `quads * NB` values of bytes then `2 * NB` of offsets and
    // scales (`scratch_len`); every pixel index stays below `p0 + nb <= hw`, every channel below
    // `depth` (or `rows` for outputs); `tile`'s features were detected.
    unsafe {
        let bytes = sc as *mut u32;
        let lo = &mut *(sc.add(quads * NB) as *mut [f32; NB]);
        let scale = &mut *(sc.add(quads * NB + NB) as *mut [f32; NB]);
        quantize(x, hw, w.depth, p0, nb, bytes, lo, scale);
        let mut acc = [0i32; MR * NB];
        for panel in 0..w.rows.div_ceil(MR) {
            let a = w.panels.as_ptr().add(panel * quads * MR * 4);
            let r0 = panel * MR;
            let c = acc.as_mut_ptr();
            match tile {
                #[cfg(target_arch = "x86_64")]
                Tile::Avx512Vnni => tiles_avx512_vnni(quads, a, bytes as *const u8, c),
                #[cfg(target_arch = "x86_64")]
                Tile::Avx512Bw => tiles_avx512_bw(quads, a, bytes as *const u8, c),
                _ => {
                    for t in 0..nb.div_ceil(NR) {
                        let b = bytes.add(t * quads * NR) as *const u8;
                        let c = c.add(t * NR);
                        match tile {
                            #[cfg(target_arch = "x86_64")]
                            Tile::Avx2 => tile_avx2(quads, a, b, c),
                            #[cfg(target_arch = "x86_64")]
                            Tile::AvxVnni => tile_avx_vnni(quads, a, b, c),
                            _ => tile_portable(quads, a, b, c),
                        }
                    }
                }
            }
            store(w, ep, &acc, r0, MR.min(w.rows - r0), p0, nb, hw, out, lo, scale);
        }
    }
}

/// Each pixel's offset and scale, then its quantized channels, 4 to a 32-bit lane, tile by tile:
/// lane `(tile * quads + q) * NR + j` holds channels `4q..4q + 4` of pixel `tile * NR + j`.
/// Pixels past `nb` (and channels past `depth`) are written as zeros.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn quantize(
    x: *const f32,
    hw: usize,
    depth: usize,
    p0: usize,
    nb: usize,
    bytes: *mut u32,
    lo: &mut [f32; NB],
    scale: &mut [f32; NB],
) {
    let mut hi = [0.0f32; NB];
    lo.fill(0.0);
    // SAFETY (whole body): rows of `x` are read over pixels `p0..p0 + nb`; `bytes` holds
    // `quads * NB` lanes (caller's contract).
    unsafe {
        for k in 0..depth {
            let row = std::slice::from_raw_parts(x.add(k * hw + p0), nb);
            for j in 0..nb {
                let v = row[j];
                lo[j] = if v < lo[j] { v } else { lo[j] };
                hi[j] = if v > hi[j] { v } else { hi[j] };
            }
        }
        let mut inv = [0.0f32; NB];
        for j in 0..NB {
            let range = hi[j] - lo[j];
            // A pixel whose channels are all one value (zero, after a ReLU) quantizes to zeros.
            (scale[j], inv[j]) = if range > 0.0 { (range / QX, QX / range) } else { (0.0, 0.0) };
        }
        let quads = depth.div_ceil(4);
        let full = depth / 4;
        for q in 0..quads {
            let rows: [*const f32; 4] = std::array::from_fn(|t| {
                let k = (4 * q + t).min(depth - 1);
                x.add(k * hw + p0)
            });
            let present = if q < full { 4 } else { depth - 4 * full };
            if nb == NB && present == 4 {
                for tile in 0..NB / NR {
                    let dst = std::slice::from_raw_parts_mut(bytes.add((tile * quads + q) * NR), NR);
                    for (jj, d) in dst.iter_mut().enumerate() {
                        let j = tile * NR + jj;
                        let mut lane = 0u32;
                        for (t, row) in rows.iter().enumerate() {
                            lane |= level(*row.add(j), lo[j], inv[j]) << (8 * t);
                        }
                        *d = lane;
                    }
                }
            } else {
                for j in 0..NB {
                    let mut lane = 0u32;
                    if j < nb {
                        for (t, row) in rows.iter().enumerate().take(present) {
                            lane |= level(*row.add(j), lo[j], inv[j]) << (8 * t);
                        }
                    }
                    *bytes.add(((j / NR) * quads + q) * NR + j % NR) = lane;
                }
            }
        }
    }
}

/// `v` quantized with offset `lo` and inverse scale `inv`: 0..=127.
#[inline(always)]
fn level(v: f32, lo: f32, inv: f32) -> u32 {
    let q = ((v - lo) * inv + ROUND) - ROUND;
    let q = if q > QX {
        QX
    } else if q > 0.0 {
        q
    } else {
        0.0
    };
    // SAFETY: q is an integer in 0..=127 (a NaN became 0 above).
    unsafe { q.to_int_unchecked::<i32>() as u32 }
}

/// Writes `rows x cols` outputs of a tile: `scale_w * (scale_x * acc + lo_x * sum_w)`, then the
/// epilogue. The same scalar arithmetic on every kind (no fused multiply-add).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn store(
    w: &QuantizedWeights,
    ep: &Epilogue,
    acc: &[i32; MR * NB],
    r0: usize,
    rows: usize,
    p: usize,
    cols: usize,
    hw: usize,
    out: *mut f32,
    lo: &[f32; NB],
    scale: &[f32; NB],
) {
    for r in 0..rows {
        let co = r0 + r;
        let (sw, sum) = (w.scale[co], w.sums[co] as f32);
        // SAFETY: output channel `co < rows` and pixels `p..p + cols <= hw` (caller's contract).
        unsafe {
            let bias = ep.bias.map_or(0.0, |b| *b.add(co));
            let dst = std::slice::from_raw_parts_mut(out.add(co * hw + p), cols);
            let res = ep.residual.map(|q| std::slice::from_raw_parts(q.add(co * hw + p), cols));
            for j in 0..cols {
                let mut y = sw * (scale[j] * acc[r * NB + j] as f32 + lo[j] * sum) + bias;
                if let Some(res) = res {
                    y += res[j];
                }
                if ep.relu {
                    y = if y > 0.0 { y } else { 0.0 };
                }
                dst[j] = y;
            }
        }
    }
}

/// The portable tile: `c[r][j] = sum over quads q and t of a[q][r][t] * b[q][j][t]`, for `MR`
/// rows of `c` at stride [`NB`].
#[inline(always)]
unsafe fn tile_portable(quads: usize, a: *const i8, b: *const u8, c: *mut i32) {
    let mut acc = [0i32; MR * NR];
    for q in 0..quads {
        // SAFETY: panels of `quads` groups of MR x 4 weights and NR x 4 activations.
        let (aq, bq) = unsafe {
            (
                std::slice::from_raw_parts(a.add(q * MR * 4), MR * 4),
                std::slice::from_raw_parts(b.add(q * NR * 4), NR * 4),
            )
        };
        for r in 0..MR {
            for j in 0..NR {
                let mut s = 0i32;
                for t in 0..4 {
                    s += i32::from(aq[r * 4 + t]) * i32::from(bq[j * 4 + t]);
                }
                acc[r * NR + j] += s;
            }
        }
    }
    for r in 0..MR {
        // SAFETY: row r of the caller's MR x NB accumulators, NR columns from `c`.
        unsafe { std::ptr::copy_nonoverlapping(acc.as_ptr().add(r * NR), c.add(r * NB), NR) };
    }
}

/// Defines a tile kernel of [`MR`] rows by one tile of [`NR`] pixels in two 8-lane registers,
/// arguments as [`tile_portable`] (the activations 64-byte aligned), with `$dot(acc, b, a)`
/// adding the 4-channel dot products of `b`'s u8 lanes and `a`'s i8 lanes to `acc`'s i32 lanes.
macro_rules! tile_256 {
    ($(#[$meta:meta])* $name:ident, $features:literal, |$acc:ident, $b:ident, $a:ident| $dot:expr) => {
        $(#[$meta])*
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        unsafe fn $name(quads: usize, a: *const i8, b: *const u8, c: *mut i32) {
            let mut acc = [[_mm256_setzero_si256(); 2]; MR];
            for q in 0..quads {
                // SAFETY: panels of `quads` groups of MR x 4 weights and NR x 4 activations, each
                // group of activations 64 aligned bytes.
                unsafe {
                    let g = b.add(q * NR * 4);
                    let bq = [_mm256_load_si256(g as *const __m256i), _mm256_load_si256(g.add(32) as *const __m256i)];
                    for (r, cr) in acc.iter_mut().enumerate() {
                        let $a = _mm256_set1_epi32((a.add((q * MR + r) * 4) as *const i32).read_unaligned());
                        for (h, $b) in bq.into_iter().enumerate() {
                            let $acc = cr[h];
                            cr[h] = $dot;
                        }
                    }
                }
            }
            for (r, cr) in acc.iter().enumerate() {
                for (h, v) in cr.iter().enumerate() {
                    // SAFETY: row r of the caller's MR x NB accumulators, NR columns from `c`.
                    unsafe { _mm256_storeu_si256(c.add(r * NB + 8 * h) as *mut __m256i, *v) };
                }
            }
        }
    };
}

/// [`tile_256`] over the whole block: [`NB`] pixels, 4 tiles of 16 in one 16-lane register each,
/// 16 accumulators; `b` is the block's first tile.
macro_rules! tiles_512 {
    ($(#[$meta:meta])* $name:ident, $features:literal, |$acc:ident, $b:ident, $a:ident| $dot:expr) => {
        $(#[$meta])*
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        unsafe fn $name(quads: usize, a: *const i8, b: *const u8, c: *mut i32) {
            const TILES: usize = NB / NR;
            const _: () = assert!(TILES == 4, "the loads below are written for 4 tiles");
            let mut acc = [[_mm512_setzero_si512(); TILES]; MR];
            let tile = quads * NR * 4;
            for q in 0..quads {
                // SAFETY: as in `tile_256`, for the block's TILES tiles of `quads` groups each.
                unsafe {
                    let g = b.add(q * NR * 4);
                    let bt: [__m512i; TILES] = [
                        _mm512_load_si512(g as *const __m512i),
                        _mm512_load_si512(g.add(tile) as *const __m512i),
                        _mm512_load_si512(g.add(2 * tile) as *const __m512i),
                        _mm512_load_si512(g.add(3 * tile) as *const __m512i),
                    ];
                    for (r, cr) in acc.iter_mut().enumerate() {
                        let $a = _mm512_set1_epi32((a.add((q * MR + r) * 4) as *const i32).read_unaligned());
                        for (t, &$b) in bt.iter().enumerate() {
                            let $acc = cr[t];
                            cr[t] = $dot;
                        }
                    }
                }
            }
            for (r, cr) in acc.iter().enumerate() {
                for (t, v) in cr.iter().enumerate() {
                    // SAFETY: row r of the caller's MR x NB accumulators.
                    unsafe { _mm512_storeu_si512(c.add(r * NB + t * NR) as *mut __m512i, *v) };
                }
            }
        }
    };
}

tile_256!(
    /// AVX2: `vpmaddubsw` (u8 x i8 pairs to i16, never saturating here), `vpmaddwd` by ones
    /// (pairs to i32), `vpaddd`.
    tile_avx2, "avx2",
    |acc, b, a| _mm256_add_epi32(acc, _mm256_madd_epi16(_mm256_maddubs_epi16(b, a), _mm256_set1_epi16(1)))
);

tile_256!(
    /// AVX-VNNI: one `vpdpbusd`.
    tile_avx_vnni, "avx2,avxvnni",
    |acc, b, a| _mm256_dpbusd_avx_epi32(acc, b, a)
);

tiles_512!(
    /// AVX-512BW: the AVX2 tile's three instructions on 16 lanes (AVX-512 CPUs without VNNI).
    tiles_avx512_bw, "avx512f,avx512bw",
    |acc, b, a| _mm512_add_epi32(acc, _mm512_madd_epi16(_mm512_maddubs_epi16(b, a), _mm512_set1_epi16(1)))
);

tiles_512!(
    /// AVX-512 VNNI: one `vpdpbusd` on 16 lanes.
    tiles_avx512_vnni, "avx512f,avx512vnni",
    |acc, b, a| _mm512_dpbusd_epi32(acc, b, a)
);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::native::linalg::aligned::Aligned;
    use crate::native::linalg::isa::kernel_tests;
    use crate::native::linalg::test_values::values;

    /// The product by the quantized values in f64: what the integer path must give exactly (up to
    /// the f32 epilogue's rounding).
    fn reference(w: &QuantizedWeights, x: &[f32], hw: usize) -> Vec<f32> {
        let (rows, depth) = (w.rows, w.depth);
        let mut out = vec![0.0f32; rows * hw];
        for p in 0..hw {
            let lo = (0..depth).map(|k| x[k * hw + p]).fold(0.0f32, f32::min);
            let hi = (0..depth).map(|k| x[k * hw + p]).fold(0.0f32, f32::max);
            let range = hi - lo;
            let (s, inv) = if range > 0.0 { (range / QX, QX / range) } else { (0.0, 0.0) };
            for r in 0..rows {
                let mut acc = 0i64;
                for k in 0..depth {
                    let qx = i64::from(level(x[k * hw + p], lo, inv) as u8);
                    let qw = i64::from(w.panels[(((r / MR) * w.quads + k / 4) * MR + r % MR) * 4 + k % 4]);
                    acc += qx * qw;
                }
                out[r * hw + p] = w.scale[r] * (s * acc as f32 + lo * w.sums[r] as f32);
            }
        }
        out
    }

    const TILES: [Tile; 5] = [Tile::Portable, Tile::Avx2, Tile::AvxVnni, Tile::Avx512Bw, Tile::Avx512Vnni];

    /// The outputs of every tile `kind` runs here, with the tile's name; the portable tile on a
    /// SIMD kind only when it is all the kind runs.
    fn run(
        kind: KernelKind,
        w: &QuantizedWeights,
        x: &[f32],
        hw: usize,
        ep: &Epilogue,
        threads: usize,
    ) -> Vec<(Tile, Vec<f32>)> {
        let tiles: Vec<Tile> = TILES.into_iter().filter(|t| t.supported(kind)).collect();
        let skip_portable = tiles.len() > 1;
        tiles
            .into_iter()
            .filter(|&t| !(skip_portable && t == Tile::Portable))
            .map(|t| (t, run_tile(kind, t, w, x, hw, ep, threads)))
            .collect()
    }

    #[allow(clippy::too_many_arguments)]
    fn run_tile(
        kind: KernelKind,
        tile: Tile,
        w: &QuantizedWeights,
        x: &[f32],
        hw: usize,
        ep: &Epilogue,
        threads: usize,
    ) -> Vec<f32> {
        let pool = Pool::new(threads, false).unwrap();
        let len = QuantizedWeights::scratch_len(w.depth);
        let mut bufs: Vec<Aligned> = (0..threads).map(|_| Aligned::zeroed(len)).collect();
        let ptrs: Vec<SharedPtrs<*mut f32>> = bufs.iter_mut().map(|b| SharedPtrs(b.as_mut_ptr())).collect();
        let mut out = vec![f32::NAN; w.rows * hw];
        // SAFETY: operands of the sizes `conv1x1` reads; one buffer per pool thread.
        unsafe { conv1x1_with(kind, tile, w, x.as_ptr(), hw, out.as_mut_ptr(), ep, &pool, &|t| ptrs[t].get()) };
        out
    }

    fn integer_products_match_the_reference(kind: KernelKind) {
        let none = Epilogue { bias: None, residual: None, relu: false };
        // Depths with and without a partial group of 4, pixels with and without a partial block
        // and tile, rows with a partial panel.
        for &(rows, depth, hw) in &[(1, 1, 1), (5, 7, 3), (8, 64, 64), (13, 130, 100), (64, 256, 1024), (3, 5, 129)] {
            let w = QuantizedWeights::new(&values(rows * depth, 1), rows, depth);
            let x = values(depth * hw, 2);
            let want = reference(&w, &x, hw);
            for (tile, got) in run(kind, &w, &x, hw, &none, 2) {
                assert_eq!(got, want, "{kind} {tile:?}: {rows} x {depth} by {depth} x {hw}");
            }
        }
    }

    fn kinds_agree_bit_for_bit_with_the_epilogue(kind: KernelKind) {
        let (rows, depth, hw) = (37, 96, 200);
        let w = QuantizedWeights::new(&values(rows * depth, 3), rows, depth);
        // After a ReLU: non-negative, many zeros.
        let x: Vec<f32> = values(depth * hw, 4).iter().map(|v| v.max(0.0)).collect();
        let (bias, residual) = (values(rows, 5), values(rows * hw, 6));
        let ep = Epilogue { bias: Some(bias.as_ptr()), residual: Some(residual.as_ptr()), relu: true };
        let want = run_tile(KernelKind::Portable, Tile::Portable, &w, &x, hw, &ep, 1);
        let plain = reference(&w, &x, hw);
        for (tile, got) in run(kind, &w, &x, hw, &ep, 2) {
            assert_eq!(got, want, "{kind} {tile:?} against portable on one thread");
            for (i, (&g, &p)) in got.iter().zip(&plain).enumerate() {
                let (r, j) = (i / hw, i % hw);
                let y = (p + bias[r] + residual[i]).max(0.0);
                assert!((g - y).abs() <= 1e-5 * (1.0 + y.abs()), "{kind} {tile:?}: output {r},{j} is {g}, want {y}");
            }
        }
    }

    fn quantization_error_is_a_fraction_of_a_level(kind: KernelKind) {
        let (rows, depth, hw) = (16, 256, 64);
        let wf = values(rows * depth, 7);
        let w = QuantizedWeights::new(&wf, rows, depth);
        let x = values(depth * hw, 8);
        let none = Epilogue { bias: None, residual: None, relu: false };
        let (_, got) = run(kind, &w, &x, hw, &none, 1).remove(0);
        let (mut err, mut norm) = (0.0f64, 0.0f64);
        for r in 0..rows {
            for p in 0..hw {
                let exact: f64 = (0..depth).map(|k| f64::from(wf[r * depth + k]) * f64::from(x[k * hw + p])).sum();
                err += (f64::from(got[r * hw + p]) - exact).powi(2);
                norm += exact * exact;
            }
        }
        let rel = (err / norm).sqrt();
        // Uniform values over 127 and 254 levels: about 1% relative L2.
        assert!(rel < 0.03, "{kind}: relative L2 error {rel}");
        assert!(rel > 1e-4, "{kind}: {rel} is too small for 8 bits: not quantized?");
    }

    kernel_tests!(
        integer_products_match_the_reference,
        kinds_agree_bit_for_bit_with_the_epilogue,
        quantization_error_is_a_fraction_of_a_level
    );
}
