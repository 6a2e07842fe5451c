//! The attention heads' kernel: `out[h] = softmax(scale q[h] k[h]^T) v[h]` for one head
//! ([`run_head`]), compiled per instruction set, on operands laid out as [`View`]s say.
//!
//! Why fused: 3DFA's heads are 15 wide (120 / 8). As separate products, `q k^T` has a depth of 15
//! and `w v` 15 columns, so half of every AVX-512 tile is padding, both operands are repacked per
//! head, the (L x L) scores go through memory twice, and the head split and merge are copies. Here
//! one head's keys and values are packed once into the thread's scratch, a block of query rows
//! keeps its scores in L1, and the output is written straight into the layout its view gives.
//! The structure of a head is written once ([`head_body`]); its tiles per instruction set are
//! [`Tiles`]' implementations (portable here, AVX-512 and AVX2 in `x86`).
//!
//! It must never allocate, nor read or write outside the views and the scratch its caller sized
//! ([`Shape::scratch_per_thread`]).

// The tiles index accumulators, rows and lanes by the same counters; iterator forms would hide the
// register tile's shape.
#![allow(clippy::needless_range_loop)]

use super::isa::multiversion;
use super::kernels::exp;

#[cfg(target_arch = "x86_64")]
mod x86;

/// Widest head the fused step takes (the scratch and the query block are sized by it).
pub(crate) const MAX_HEAD_DIM: usize = 64;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::native::linalg::isa::{KernelKind, kernel_tests};
    use crate::native::linalg::test_values::values;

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
