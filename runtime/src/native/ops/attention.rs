//! Fused scaled-dot-product attention for the plan: the exporter's chain
//! `Reshape -> Transpose -> Mul(scale) -> MatMul(q, k) -> Softmax -> MatMul(w, v) -> Transpose ->
//! Reshape` found in the graph ([`find`]) and run as one step per head ([`run_head`]).
//!
//! Why: 3DFA's heads are 15 wide (120 / 8). As separate products, `q k^T` has a depth of 15 and
//! `w v` 15 columns, so half of every AVX-512 tile is padding, both operands are repacked per head,
//! the (L x L) scores go through memory twice, and the head split and merge are copies. Fused, one
//! head's keys and values are packed once into the thread's scratch, a block of query rows keeps its
//! scores in L1, and the output is written straight into the (L, C) layout the next projection reads.
//!
//! It must never allocate or read outside the views the planner checked; a chain that does not fit
//! (other shapes, a reader outside the chain) is planned node by node as before.

// The tiles index accumulators, rows and lanes by the same counters; iterator forms would hide the
// register tile's shape.
#![allow(clippy::needless_range_loop)]

use tract_onnx::pb::{GraphProto, NodeProto};

use super::{Ctx, Op, OutOfRange, Step};
use crate::native::arena::Loc;
use crate::native::chains::GraphIndex;
use crate::native::isa::multiversion;
use crate::native::kernels::exp;
use crate::native::plan::{Builder, Fusion, PlanError};
use crate::native::pool::SharedPtrs;

/// Widest head the fused step takes (the scratch and the query block are sized by it).
pub(crate) const MAX_HEAD_DIM: usize = 64;
/// Below this many multiply-adds the heads run on the calling thread: the trajectory's attention
/// to eight instruction tokens is a few microseconds of work, less than waking the pool.
pub(crate) const PARALLEL_MIN: u64 = 1 << 16;
/// Keys are packed in blocks of this many (the widest score tile).
const KEY_BLOCK: usize = 32;
/// Value dimensions are packed in blocks of this many (one AVX-512 register).
const DIM_BLOCK: usize = 16;
/// Query rows per block (the tallest tile).
const MAX_ROWS: usize = 8;
/// Rows whose softmax runs interleaved.
const SOFTMAX_ROWS: usize = 4;

/// Where element (head, token, dim) of an operand lies, relative to its base.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct View {
    pub(crate) head: isize,
    pub(crate) token: isize,
    pub(crate) dim: isize,
}

impl View {
    /// Heads side by side in the columns of (tokens, heads x hd): what a projection writes.
    pub(crate) fn tokens(heads: usize, hd: usize) -> Self {
        Self { head: hd as isize, token: (heads * hd) as isize, dim: 1 }
    }

    #[inline(always)]
    fn at(&self, h: usize, t: usize, d: usize) -> isize {
        h as isize * self.head + t as isize * self.token + d as isize * self.dim
    }
}

/// One fused attention: `out[h] = softmax(scale q[h] k[h]^T) v[h]` for every head.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Shape {
    pub(crate) heads: usize,
    pub(crate) lq: usize,
    pub(crate) lk: usize,
    pub(crate) hd: usize,
    pub(crate) scale: f32,
    pub(crate) q: View,
    pub(crate) k: View,
    pub(crate) v: View,
    pub(crate) out: View,
}

impl Shape {
    fn keys_padded(&self) -> usize {
        self.lk.div_ceil(KEY_BLOCK) * KEY_BLOCK
    }

    fn dims_padded(&self) -> usize {
        self.hd.div_ceil(DIM_BLOCK) * DIM_BLOCK
    }

    /// Scratch floats one thread needs: packed keys (hd rows of the padded keys and one cache
    /// line), packed values (lk x dims) and one block of scores, each 16-float aligned.
    pub(crate) fn scratch_per_thread(&self) -> usize {
        let a = |x: usize| x.div_ceil(16) * 16;
        a(self.hd * (self.keys_padded() + 16)) + a(self.lk * self.dims_padded()) + a(MAX_ROWS * self.keys_padded())
    }

    /// Multiply-adds of one run (both products, all heads).
    pub(crate) fn macs(&self) -> u64 {
        (2 * self.heads * self.lq * self.lk * self.hd) as u64
    }
}

/// Where the keys or values of a found chain come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum Source {
    /// A (1, L, C) value, split into heads by the chain's own Reshape and Transpose.
    Tokens(String),
    /// A value already split into heads: keys (1, H, hd, L), values (1, H, L, hd).
    Heads(String),
}

/// One attention chain of the graph.
#[derive(Debug, Clone)]
pub(crate) struct Pattern {
    /// Indices of the graph nodes the fused step replaces; the last one is where it runs.
    pub(crate) nodes: Vec<usize>,
    /// The (1, Lq, C) queries, before their Reshape.
    pub(crate) q: String,
    /// The one-value constant the queries are multiplied by.
    pub(crate) scale: String,
    pub(crate) k: Source,
    pub(crate) v: Source,
    /// The chain's output (1, Lq, C).
    pub(crate) out: String,
    /// The query Reshape's target, naming the head count and width.
    pub(crate) head_shape: String,
}

/// Every attention chain of `graph` whose intermediate values have no reader outside the chain.
pub(crate) fn find(graph: &GraphProto) -> Vec<Pattern> {
    let ix = GraphIndex::new(graph);
    let node = |i: usize| ix.node(i);
    let mut found = Vec::new();
    for (si, sm) in graph.node.iter().enumerate() {
        if sm.op_type != "Softmax" || sm.input.len() != 1 || sm.output.len() != 1 {
            continue;
        }
        let chain = || -> Option<Pattern> {
            let qk = ix.private(&sm.input[0], "MatMul")?;
            let pv = ix.only_reader(&sm.output[0], "MatMul").filter(|&i| node(i).input[0] == sm.output[0])?;
            let merge = ix.only_reader(&node(pv).output[0], "Transpose")?;
            (ix.perm(merge)? == [0, 2, 1, 3]).then_some(())?;
            let out = ix.only_reader(&node(merge).output[0], "Reshape")?;
            let [qs, kh] = [&node(qk).input[0], &node(qk).input[1]];
            let mul = ix.private(qs, "Mul")?;
            // The scale is whichever input of the Mul is an initializer.
            let init = |n: &str| ix.is_initializer(n);
            let (qt, scale) = match node(mul).input.as_slice() {
                [a, b] if init(b) => (a, b),
                [a, b] if init(a) => (b, a),
                _ => return None,
            };
            let split = ix.private(qt, "Transpose")?;
            (ix.perm(split)? == [0, 2, 1, 3]).then_some(())?;
            let reshape = ix.private(&node(split).input[0], "Reshape")?;
            let mut nodes = vec![reshape, split, mul, qk, si, pv, merge, out];
            let source = |v: &str, p: [i64; 4], nodes: &mut Vec<usize>| -> Source {
                let heads = ix.private(v, "Transpose").filter(|&i| ix.perm(i).as_deref() == Some(&p));
                if let Some(t) = heads
                    && let Some(r) = ix.private(&node(t).input[0], "Reshape")
                {
                    nodes.extend([t, r]);
                    return Source::Tokens(node(r).input[0].clone());
                }
                Source::Heads(v.to_string())
            };
            let k = source(kh, [0, 2, 3, 1], &mut nodes);
            let v = source(&node(pv).input[1], [0, 2, 1, 3], &mut nodes);
            Some(Pattern {
                nodes,
                q: node(reshape).input[0].clone(),
                scale: scale.clone(),
                k,
                v,
                out: node(out).output[0].clone(),
                head_shape: node(reshape).input.get(1)?.clone(),
            })
        };
        if let Some(p) = chain() {
            found.push(p);
        }
    }
    found
}

multiversion! {
    /// Runs head `h` of `sh`.
    ///
    /// # Safety
    /// `q`, `k`, `v` readable and `out` writable over every (head, token, dim) of their views,
    /// `scratch` writable over [`Shape::scratch_per_thread`] floats and used by no other thread.
    pub(crate) unsafe fn run_head(
        sh: &Shape,
        h: usize,
        q: *const f32,
        k: *const f32,
        v: *const f32,
        out: *mut f32,
        scratch: *mut f32,
    ) {
        avx512 => head_body::<x86::Avx512, 8>,
        avx2 => head_body::<x86::Avx2, 6>,
        other => head_body::<Portable, 1>,
    }
}

/// The two tiles of one instruction set: `R` query rows against a block of keys, and `R` rows of
/// weights against 16 value dimensions.
trait Tiles {
    /// Keys per score tile (divides [`KEY_BLOCK`]).
    const J: usize;

    /// `row <- exp(row - max(row))`, returning the sum. `max` holds the 16 lanes this kind's
    /// [`Self::scores`] kept the row's running maximum in, when it keeps one (then the softmax
    /// needs no pass of its own to find it); kinds that do not ignore it.
    #[inline(always)]
    unsafe fn softmax(row: &mut [f32], _max: &[f32; 16]) -> f32 {
        softmax_unnormalised(row)
    }

    /// `kt[d * ks + j] = k[j * token + d * dim]` for j < lk, d < hd: one head's keys, dim-major.
    ///
    /// # Safety
    /// `k` readable at those offsets, `kt` writable over `hd` rows of `ks >= lk`.
    #[inline(always)]
    unsafe fn pack_keys(k: *const f32, token: isize, dim: isize, lk: usize, hd: usize, kt: *mut f32, ks: usize) {
        // SAFETY: forwarded.
        unsafe { pack_keys_scalar(k, token, dim, lk, hd, kt, ks) }
    }

    /// `vp[j * dvp + d] = v[j * token + d * dim]` for j < lk, d < hd, zeros up to `dvp`: one
    /// head's values, rows padded to whole dim blocks.
    ///
    /// # Safety
    /// `v` readable at those offsets, `vp` writable over `lk` rows of `dvp >= hd`.
    #[inline(always)]
    unsafe fn pack_values(v: *const f32, token: isize, dim: isize, lk: usize, hd: usize, vp: *mut f32, dvp: usize) {
        // SAFETY: forwarded.
        unsafe { pack_values_scalar(v, token, dim, lk, hd, vp, dvp) }
    }

    /// [`Self::softmax`] of `N` rows of `n` (a kind may interleave them).
    ///
    /// # Safety
    /// Every row holds `n` values; no two overlap.
    #[inline(always)]
    unsafe fn softmax_rows<const N: usize>(rows: [*mut f32; N], n: usize, max: [&[f32; 16]; N]) -> [f32; N] {
        // A loop, not `array::from_fn`: a closure is compiled apart, without the target features
        // of the kernel copy it is written in, and this is the softmax's whole loop.
        let mut sums = [0.0f32; N];
        for r in 0..N {
            // SAFETY: the caller's rows.
            sums[r] = unsafe { Self::softmax(std::slice::from_raw_parts_mut(rows[r], n), max[r]) };
        }
        sums
    }

    /// Whether the tiles read keys and values where they lie (masked loads keep them inside
    /// `valid` keys and `dims` dimensions); without it they are only given packed, zero-padded
    /// copies and ignore `valid` and `dims`.
    const DIRECT: bool = false;

    /// `sc[r * lkp + j0 + l] = sum_d qa[d * MAX_ROWS + r] kt[d * ks + j0 + l]` for r < R, l < J
    /// (0 for `l >= valid`); a kind whose softmax uses `max` also sets `max[r * 16..]` to the
    /// lane-wise maximum of itself and row r's first `valid` scores.
    #[allow(clippy::too_many_arguments)]
    unsafe fn scores<const R: usize>(
        qa: *const f32,
        kt: *const f32,
        ks: usize,
        lkp: usize,
        j0: usize,
        valid: usize,
        hd: usize,
        sc: *mut f32,
        max: *mut f32,
    );

    /// `acc[r * 16 + l] = sum_{j < lk} sc[r * lkp + j] vp[j * dvp + d0 + l]` for r < R, l < 16
    /// (lanes from `dims` on are not read).
    #[allow(clippy::too_many_arguments)]
    unsafe fn values<const R: usize>(
        sc: *const f32,
        lkp: usize,
        vp: *const f32,
        dvp: usize,
        d0: usize,
        lk: usize,
        dims: usize,
        acc: *mut f32,
    );
}

/// Plain Rust, one row at a time (what the compiler vectorises for the baseline target).
struct Portable;

impl Tiles for Portable {
    const J: usize = 16;

    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn scores<const R: usize>(
        qa: *const f32,
        kt: *const f32,
        ks: usize,
        lkp: usize,
        j0: usize,
        _valid: usize,
        hd: usize,
        sc: *mut f32,
        _max: *mut f32,
    ) {
        // SAFETY: the caller's ranges (see the trait).
        unsafe {
            for r in 0..R {
                let mut acc = [0.0f32; 16];
                for d in 0..hd {
                    let x = *qa.add(d * MAX_ROWS + r);
                    let kr = &*(kt.add(d * ks + j0) as *const [f32; 16]);
                    for l in 0..16 {
                        acc[l] += x * kr[l];
                    }
                }
                std::ptr::copy_nonoverlapping(acc.as_ptr(), sc.add(r * lkp + j0), 16);
            }
        }
    }

    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn values<const R: usize>(
        sc: *const f32,
        lkp: usize,
        vp: *const f32,
        dvp: usize,
        d0: usize,
        lk: usize,
        _dims: usize,
        acc: *mut f32,
    ) {
        // SAFETY: the caller's ranges (see the trait).
        unsafe {
            for r in 0..R {
                let mut a = [0.0f32; 16];
                for j in 0..lk {
                    let p = *sc.add(r * lkp + j);
                    let vr = &*(vp.add(j * dvp + d0) as *const [f32; 16]);
                    for l in 0..16 {
                        a[l] += p * vr[l];
                    }
                }
                std::ptr::copy_nonoverlapping(a.as_ptr(), acc.add(r * 16), 16);
            }
        }
    }
}

/// [`Tiles::pack_keys`] one value at a time, sixteen keys at a time with dims inner (the source's
/// rows are read once each).
///
/// # Safety
/// As [`Tiles::pack_keys`].
#[inline(always)]
unsafe fn pack_keys_scalar(k: *const f32, token: isize, dim: isize, lk: usize, hd: usize, kt: *mut f32, ks: usize) {
    for j0 in (0..lk).step_by(16) {
        for j in j0..(j0 + 16).min(lk) {
            for d in 0..hd {
                // SAFETY: the caller's ranges.
                unsafe { *kt.add(d * ks + j) = *k.offset(j as isize * token + d as isize * dim) };
            }
        }
    }
}

/// [`Tiles::pack_values`] a row at a time where a value's dims are contiguous (a copy the
/// compiler vectorises), else one value at a time.
///
/// # Safety
/// As [`Tiles::pack_values`].
#[inline(always)]
unsafe fn pack_values_scalar(v: *const f32, token: isize, dim: isize, lk: usize, hd: usize, vp: *mut f32, dvp: usize) {
    for j in 0..lk {
        // SAFETY: the caller's ranges; with dim == 1 a value's hd dims are hd contiguous floats,
        // and the packed row (dvp >= hd) does not overlap the source.
        unsafe {
            let row = vp.add(j * dvp);
            let src = v.offset(j as isize * token);
            if dim == 1 {
                std::ptr::copy_nonoverlapping(src, row, hd);
            } else {
                for d in 0..hd {
                    *row.add(d) = *src.offset(d as isize * dim);
                }
            }
            std::ptr::write_bytes(row.add(hd), 0, dvp - hd);
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{MAX_ROWS, Tiles, pack_keys_scalar, pack_values_scalar};
    use std::arch::x86_64::*;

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
                let mx =
                    _mm512_mask_max_ps(_mm512_loadu_ps(max.add(r * 16)), m0, _mm512_loadu_ps(max.add(r * 16)), a0[r]);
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

    impl Tiles for Avx512 {
        const J: usize = 32;
        const DIRECT: bool = true;

        #[inline(always)]
        unsafe fn pack_keys(k: *const f32, token: isize, dim: isize, lk: usize, hd: usize, kt: *mut f32, ks: usize) {
            // SAFETY: forwarded; only reached from `run_head`'s AVX-512 copy, after detection.
            unsafe { pack_keys_512(k, token, dim, lk, hd, kt, ks) }
        }

        #[inline(always)]
        unsafe fn pack_values(v: *const f32, token: isize, dim: isize, lk: usize, hd: usize, vp: *mut f32, dvp: usize) {
            // SAFETY: forwarded; only reached from `run_head`'s AVX-512 copy, after detection.
            unsafe {
                if dim == 1 {
                    // Contiguous dims: one masked load per 16 of a row (its zeros are the padding).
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

        #[inline(always)]
        unsafe fn softmax(row: &mut [f32], max: &[f32; 16]) -> f32 {
            // SAFETY: only reached from `run_head`'s AVX-512 copy, after detection.
            unsafe { softmax_512(row, max) }
        }

        #[inline(always)]
        unsafe fn softmax_rows<const N: usize>(rows: [*mut f32; N], n: usize, max: [&[f32; 16]; N]) -> [f32; N] {
            // SAFETY: forwarded; only reached from `run_head`'s AVX-512 copy, after detection.
            unsafe { softmax_rows_512::<N>(rows, n, max) }
        }

        #[inline(always)]
        #[allow(clippy::too_many_arguments)]
        unsafe fn scores<const R: usize>(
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
            // SAFETY: forwarded; only reached from `run_head`'s AVX-512 copy, after detection.
            unsafe { scores_512::<R>(qa, kt, ks, lkp, j0, valid, hd, sc, max) }
        }

        #[inline(always)]
        #[allow(clippy::too_many_arguments)]
        unsafe fn values<const R: usize>(
            sc: *const f32,
            lkp: usize,
            vp: *const f32,
            dvp: usize,
            d0: usize,
            lk: usize,
            dims: usize,
            acc: *mut f32,
        ) {
            // SAFETY: forwarded; only reached from `run_head`'s AVX-512 copy, after detection.
            unsafe { values_512::<R>(sc, lkp, vp, dvp, d0, lk, dims, acc) }
        }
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
    unsafe fn values_256<const R: usize>(
        sc: *const f32,
        lkp: usize,
        vp: *const f32,
        dvp: usize,
        d0: usize,
        lk: usize,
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

    impl Tiles for Avx2 {
        const J: usize = 16;

        #[inline(always)]
        unsafe fn pack_keys(k: *const f32, token: isize, dim: isize, lk: usize, hd: usize, kt: *mut f32, ks: usize) {
            // SAFETY: forwarded; only reached from `run_head`'s AVX2 copy, after detection.
            unsafe { pack_keys_256(k, token, dim, lk, hd, kt, ks) }
        }

        #[inline(always)]
        unsafe fn softmax(row: &mut [f32], max: &[f32; 16]) -> f32 {
            // SAFETY: one row of its own length; only reached from `run_head`'s AVX2 copy.
            unsafe { softmax_rows_256::<1>([row.as_mut_ptr()], row.len(), [max])[0] }
        }

        #[inline(always)]
        unsafe fn softmax_rows<const N: usize>(rows: [*mut f32; N], n: usize, max: [&[f32; 16]; N]) -> [f32; N] {
            // SAFETY: forwarded; only reached from `run_head`'s AVX2 copy, after detection.
            unsafe { softmax_rows_256::<N>(rows, n, max) }
        }

        #[inline(always)]
        #[allow(clippy::too_many_arguments)]
        unsafe fn scores<const R: usize>(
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
            // SAFETY: forwarded; only reached from `run_head`'s AVX2 copy, after detection.
            unsafe { scores_256::<R>(qa, kt, ks, lkp, j0, valid, hd, sc, max) }
        }

        #[inline(always)]
        #[allow(clippy::too_many_arguments)]
        unsafe fn values<const R: usize>(
            sc: *const f32,
            lkp: usize,
            vp: *const f32,
            dvp: usize,
            d0: usize,
            lk: usize,
            _dims: usize,
            acc: *mut f32,
        ) {
            // SAFETY: forwarded; only reached from `run_head`'s AVX2 copy, after detection.
            unsafe { values_256::<R>(sc, lkp, vp, dvp, d0, lk, acc) }
        }
    }
}

/// One head: its keys (hd x keys) and values (lk x dims) packed into scratch (or read where they
/// lie, see below), then per block of `R` query rows: the scores, softmax in place, and the
/// weighted sum of values 16 dimensions at a time, written to `out` already divided by the
/// softmax's sum.
#[inline(always)]
unsafe fn head_body<T: Tiles, const R: usize>(
    sh: &Shape,
    h: usize,
    q: *const f32,
    k: *const f32,
    v: *const f32,
    out: *mut f32,
    scratch: *mut f32,
) {
    let (lk, hd) = (sh.lk, sh.hd);
    let lkp = sh.keys_padded();
    let a = |x: usize| x.div_ceil(16) * 16;
    // A single block of queries (cross-attention from the trajectory, the gripper's context) reads
    // each key and value once: packing them would cost more than the attention. Keys already
    // dim-major (cached from the encoder) and values with contiguous dims are then read where they
    // lie, through masked loads. Otherwise the packed keys' rows are one cache line longer than
    // the padded key count, so rows of 1024 keys do not all fall in one L1 set.
    let few = T::DIRECT && sh.lq <= R;
    let direct_k = few && sh.k.token == 1 && sh.k.dim > 0;
    let direct_v = few && sh.v.dim == 1 && sh.v.token > 0;
    // SAFETY (whole body): the three scratch parts lie inside `scratch_per_thread`; every read of
    // q, k, v and write of out is at a (head, token, dim) inside the views (the caller's contract),
    // direct reads stay below `lk` keys and `hd` dims through the tiles' masks; T::J divides
    // KEY_BLOCK and R <= MAX_ROWS, so the tiles stay inside the padded rows.
    unsafe {
        let ks = lkp + 16;
        let kt = scratch;
        let vp = scratch.add(a(hd * ks));
        let sc = vp.add(a(lk * sh.dims_padded()));
        let (kt, ks) = if direct_k {
            (k.offset(sh.k.at(h, 0, 0)), sh.k.dim as usize)
        } else {
            T::pack_keys(k.offset(sh.k.at(h, 0, 0)), sh.k.token, sh.k.dim, lk, hd, kt, ks);
            for d in 0..hd {
                std::ptr::write_bytes(kt.add(d * ks + lk), 0, lkp - lk);
            }
            (kt as *const f32, ks)
        };
        let (vp, dvp) = if direct_v {
            (v.offset(sh.v.at(h, 0, 0)), sh.v.token as usize)
        } else {
            let dvp = sh.dims_padded();
            T::pack_values(v.offset(sh.v.at(h, 0, 0)), sh.v.token, sh.v.dim, lk, hd, vp, dvp);
            (vp as *const f32, dvp)
        };
        let keys = Keys { kt, ks, vp, dvp, sc };
        // One block's queries, transposed; every block writes all it reads (zeros for rows past
        // the end), so it is set up once per head, not per block (zeroing its 2 KB was a
        // `memset` call per block, a tenth of the head).
        let mut qa = [0.0f32; MAX_HEAD_DIM * MAX_ROWS];
        for i0 in (0..sh.lq).step_by(R) {
            // The shortest tile that holds the rows (one or two trajectory queries in
            // cross-attention would otherwise pay for eight).
            match R.min(sh.lq - i0) {
                1 | 2 if R > 2 => block::<T, 2>(sh, h, i0, q, &keys, &mut qa, out),
                3 | 4 if R > 4 => block::<T, 4>(sh, h, i0, q, &keys, &mut qa, out),
                _ => block::<T, R>(sh, h, i0, q, &keys, &mut qa, out),
            }
        }
    }
}

/// One head's keys and values as the tiles read them, and its block of scores.
#[derive(Clone, Copy)]
struct Keys {
    kt: *const f32,
    ks: usize,
    vp: *const f32,
    dvp: usize,
    sc: *mut f32,
}

/// Rows `i0..i0 + R` (fewer at the end) of head `h`: scores, softmax, values, output.
///
/// # Safety
/// As [`head_body`], with `keys` prepared there.
#[inline(always)]
unsafe fn block<T: Tiles, const R: usize>(
    sh: &Shape,
    h: usize,
    i0: usize,
    q: *const f32,
    keys: &Keys,
    qa: &mut [f32; MAX_HEAD_DIM * MAX_ROWS],
    out: *mut f32,
) {
    let (lk, hd, lkp) = (sh.lk, sh.hd, sh.keys_padded());
    let Keys { kt, ks, vp, dvp, sc } = *keys;
    // Queries of one block, transposed (dim-major) so each tile broadcasts from one line: rows
    // 0..R of dims 0..hd are all written below.
    let mut acc = [0.0f32; MAX_ROWS * DIM_BLOCK];
    let mut inv = [0.0f32; MAX_ROWS];
    let rows = R.min(sh.lq - i0);
    // SAFETY: as in `head_body` (the caller's).
    unsafe {
        for d in 0..hd {
            for r in 0..R {
                qa[d * MAX_ROWS + r] = if r < rows { *q.offset(sh.q.at(h, i0 + r, d)) * sh.scale } else { 0.0 };
            }
        }
        let mut max = [[f32::NEG_INFINITY; 16]; MAX_ROWS];
        for j0 in (0..lkp).step_by(T::J) {
            T::scores::<R>(qa.as_ptr(), kt, ks, lkp, j0, lk - j0.min(lk), hd, sc, max.as_mut_ptr() as *mut f32);
        }
        // Softmax over the lk real keys of each real row, left unnormalised.
        // Four rows at a time, then two, then one.
        let mut r = 0;
        while r + SOFTMAX_ROWS <= rows {
            let sums = T::softmax_rows::<SOFTMAX_ROWS>(
                std::array::from_fn(|i| sc.add((r + i) * lkp)),
                lk,
                std::array::from_fn(|i| &max[r + i]),
            );
            for (i, s) in sums.into_iter().enumerate() {
                inv[r + i] = 1.0 / s;
            }
            r += SOFTMAX_ROWS;
        }
        while r < rows {
            inv[r] = 1.0 / T::softmax(std::slice::from_raw_parts_mut(sc.add(r * lkp), lk), &max[r]);
            r += 1;
        }
        for d0 in (0..hd).step_by(DIM_BLOCK) {
            let dims = DIM_BLOCK.min(hd - d0);
            T::values::<R>(sc, lkp, vp, dvp, d0, lk, dims, acc.as_mut_ptr());
            for r in 0..rows {
                for l in 0..dims {
                    *out.offset(sh.out.at(h, i0 + r, d0 + l)) = acc[r * DIM_BLOCK + l] * inv[r];
                }
            }
        }
    }
}

/// `row <- exp(row - max)`, returning the sum; 16 lanes so it vectorises.
#[inline(always)]
fn softmax_unnormalised(row: &mut [f32]) -> f32 {
    const L: usize = 16;
    let mut lanes = [f32::NEG_INFINITY; L];
    let mut chunks = row.chunks_exact(L);
    for c in &mut chunks {
        for k in 0..L {
            lanes[k] = if c[k] > lanes[k] { c[k] } else { lanes[k] };
        }
    }
    let max =
        chunks.remainder().iter().copied().fold(lanes.iter().copied().fold(f32::NEG_INFINITY, f32::max), f32::max);
    let mut sums = [0.0f32; L];
    let mut chunks = row.chunks_exact_mut(L);
    for c in &mut chunks {
        for k in 0..L {
            c[k] = exp(c[k] - max);
            sums[k] += c[k];
        }
    }
    let mut sum = 0.0f32;
    for x in chunks.into_remainder() {
        *x = exp(*x - max);
        sum += *x;
    }
    sum + sums.iter().sum::<f32>()
}

/// The fused step: all heads of one attention chain.
#[derive(Debug)]
pub(crate) struct Attention {
    shape: Shape,
    q: Loc,
    k: Loc,
    v: Loc,
    out: Loc,
    /// One block of [`Shape::scratch_per_thread`] floats per pool thread.
    scratch: Loc,
}

/// Plans a found attention chain as one [`Attention`] step; `false` (nothing planned) when its
/// shapes are not the ones the fused kernel takes.
pub(crate) fn lower_chain(
    b: &mut Builder,
    fusion: &mut Fusion<'_>,
    p: &Pattern,
    last: &NodeProto,
) -> Result<bool, PlanError> {
    let id_of = |b: &Builder, n: &str| b.names.get(n).copied();
    let (Some(q), Some(scale_id), Some(split)) = (id_of(b, &p.q), id_of(b, &p.scale), id_of(b, &p.head_shape)) else {
        return Ok(false);
    };
    let Some(&[1, lq, heads, hd]) = b.values[split].ints.as_deref() else { return Ok(false) };
    let (lq, heads, hd) = (lq as usize, heads as usize, hd as usize);
    let c = heads * hd;
    let Some(&[scale]) = b.const_f32(scale_id) else { return Ok(false) };
    if b.values[q].shape != [1, lq, c] || hd == 0 || hd > MAX_HEAD_DIM || b.values[q].int {
        return Ok(false);
    }
    let tokens = View::tokens(heads, hd);
    let source = |b: &Builder, s: &Source, keys: bool| -> Option<(usize, usize, View)> {
        match s {
            Source::Tokens(n) => {
                let id = id_of(b, n)?;
                match b.values[id].shape.as_slice() {
                    &[1, l, cc] if cc == c => Some((id, l, tokens)),
                    _ => None,
                }
            }
            Source::Heads(n) => {
                let id = id_of(b, n)?;
                let sh = b.values[id].shape.as_slice();
                match (keys, sh) {
                    (true, &[1, hh, d, l]) if hh == heads && d == hd => {
                        Some((id, l, View { head: (hd * l) as isize, token: 1, dim: l as isize }))
                    }
                    (false, &[1, hh, l, d]) if hh == heads && d == hd => {
                        Some((id, l, View { head: (l * hd) as isize, token: hd as isize, dim: 1 }))
                    }
                    _ => None,
                }
            }
        }
    };
    let (Some((k, lk, kv)), Some((v, lv, vv))) = (source(b, &p.k, true), source(b, &p.v, false)) else {
        return Ok(false);
    };
    if lk != lv || lk == 0 || b.values[k].int || b.values[v].int {
        return Ok(false);
    }
    let shape = Shape { heads, lq, lk, hd, scale, q: tokens, k: kv, v: vv, out: tokens };
    let out = b.add(&p.out, vec![1, lq, c], false);
    let scratch = b.temp(shape.scratch_per_thread() * b.threads);
    b.push(
        fusion,
        &last.name,
        vec![q, k, v],
        vec![out],
        vec![scratch],
        Step::Attention(Attention {
            shape,
            q: Loc::Value(q),
            k: Loc::Value(k),
            v: Loc::Value(v),
            out: Loc::Value(out),
            scratch: Loc::Value(scratch),
        }),
    );
    Ok(true)
}

impl Op for Attention {
    const KIND: &'static str = "attention";

    fn locs(&mut self, f: &mut dyn FnMut(&mut Loc)) {
        let Self { shape: _, q, k, v, out, scratch } = self;
        [q, k, v, out, scratch].into_iter().for_each(f);
    }

    fn macs(&self) -> u64 {
        self.shape.macs()
    }

    unsafe fn run(&self, cx: &Ctx<'_>) -> Result<(), OutOfRange> {
        let Self { shape, q, k, v, out, scratch } = self;
        let th = cx.th;
        let bases = SharedPtrs([cx.r(*q), cx.r(*k), cx.r(*v)]);
        let (out, scratch) = (SharedPtrs(cx.w(*out)), SharedPtrs(cx.w(*scratch)));
        let per = shape.scratch_per_thread();
        let kind = th.kind;
        let head = move |h: usize, t: usize| {
            let [q, k, v] = bases.get();
            // SAFETY: heads write disjoint columns of `out`; thread t owns scratch block t; the
            // views were checked against the operands when planned (the caller's).
            unsafe { run_head(kind, shape, h, q, k, v, out.get(), scratch.get().add(t * per)) };
        };
        if shape.macs() < PARALLEL_MIN {
            (0..shape.heads).for_each(|h| head(h, 0));
        } else {
            th.pool.run(shape.heads, &head);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::native::isa::{KernelKind, kernel_tests};
    use crate::native::test_values::values;

    kernel_tests!(every_kernel_and_layout_matches_the_reference);

    fn reference(sh: &Shape, q: &[f32], k: &[f32], v: &[f32]) -> Vec<Vec<Vec<f64>>> {
        (0..sh.heads)
            .map(|h| {
                (0..sh.lq)
                    .map(|i| {
                        let s: Vec<f64> = (0..sh.lk)
                            .map(|j| {
                                (0..sh.hd)
                                    .map(|d| {
                                        f64::from(q[sh.q.at(h, i, d) as usize])
                                            * f64::from(k[sh.k.at(h, j, d) as usize])
                                    })
                                    .sum::<f64>()
                                    * f64::from(sh.scale)
                            })
                            .collect();
                        let m = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                        let e: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
                        let z: f64 = e.iter().sum();
                        (0..sh.hd)
                            .map(|d| {
                                (0..sh.lk).map(|j| e[j] * f64::from(v[sh.v.at(h, j, d) as usize])).sum::<f64>() / z
                            })
                            .collect()
                    })
                    .collect()
            })
            .collect()
    }

    fn every_kernel_and_layout_matches_the_reference(kind: KernelKind) {
        // Odd sizes: partial row blocks, partial key blocks, a head wider than one dim block.
        // One block of queries or fewer (keys and values read where they lie) and more (packed).
        for &(heads, lq, lk, hd) in
            &[(8, 13, 37, 15), (3, 1, 70, 20), (2, 17, 5, 7), (1, 9, 33, 64), (2, 6, 64, 15), (4, 2, 45, 16)]
        {
            let c = heads * hd;
            let tokens = View::tokens(heads, hd);
            // Keys and values either as projections (L, C) or already split (H, hd, L) / (H, L, hd).
            for split in [false, true] {
                let k_view = if split { View { head: (hd * lk) as isize, token: 1, dim: lk as isize } } else { tokens };
                let v_view = if split { View { head: (lk * hd) as isize, token: hd as isize, dim: 1 } } else { tokens };
                let sh = Shape {
                    heads,
                    lq,
                    lk,
                    hd,
                    scale: 1.0 / (hd as f32).sqrt(),
                    q: tokens,
                    k: k_view,
                    v: v_view,
                    out: tokens,
                };
                let (q, k, v) = (values(lq * c, 1), values(lk * c, 2), values(lk * c, 3));
                let want = reference(&sh, &q, &k, &v);
                let mut out = vec![f32::NAN; lq * c];
                let mut scratch = vec![f32::NAN; sh.scratch_per_thread()];
                for h in 0..heads {
                    // SAFETY: buffers sized for the views above; the kind was detected.
                    unsafe {
                        run_head(
                            kind,
                            &sh,
                            h,
                            q.as_ptr(),
                            k.as_ptr(),
                            v.as_ptr(),
                            out.as_mut_ptr(),
                            scratch.as_mut_ptr(),
                        )
                    };
                }
                for h in 0..heads {
                    for i in 0..lq {
                        for d in 0..hd {
                            let got = f64::from(out[sh.out.at(h, i, d) as usize]);
                            let w = want[h][i][d];
                            assert!(
                                (got - w).abs() <= 1e-5 * (1.0 + w.abs()),
                                "{kind:?} {heads}x{lq}x{lk}x{hd} split {split}: head {h} row {i} dim {d}: {got} vs {w}"
                            );
                        }
                    }
                }
            }
        }
    }
}
