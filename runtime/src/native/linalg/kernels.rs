//! What several ops' kernels share: strided loop nests over dimensions coalesced at load
//! ([`MAX_RANK`], [`coalesce`], [`for_outer`], [`outer_part`]), a vectorisable `exp`, and sums in
//! interleaved lanes. Each works on raw pointers into the arena or the constants, with shapes fixed
//! at load; none allocates.

/// The highest rank a planned tensor may have (our graphs reach 6).
pub(crate) const MAX_RANK: usize = 8;

/// Contiguous row-major strides of `shape`.
pub(crate) fn contiguous(shape: &[usize]) -> [isize; MAX_RANK] {
    let mut s = [0isize; MAX_RANK];
    let mut acc = 1isize;
    for i in (0..shape.len()).rev() {
        s[i] = acc;
        acc *= shape[i] as isize;
    }
    s
}

/// Merges adjacent dimensions wherever every operand's strides allow it, drops extent-1
/// dimensions: fewer, longer loops. Returns the new rank.
pub(crate) fn coalesce(shape: &mut [usize; MAX_RANK], rank: usize, strides: &mut [&mut [isize; MAX_RANK]]) -> usize {
    let mut out = 0;
    for i in 0..rank {
        if shape[i] == 1 {
            continue;
        }
        if out > 0 && strides.iter().all(|s| s[out - 1] == s[i] * shape[i] as isize) {
            shape[out - 1] *= shape[i];
            for s in strides.iter_mut() {
                s[out - 1] = s[i];
            }
            continue;
        }
        shape[out] = shape[i];
        for s in strides.iter_mut() {
            s[out] = s[i];
        }
        out += 1;
    }
    if out == 0 {
        shape[0] = 1;
        for s in strides.iter_mut() {
            s[0] = 1;
        }
        out = 1;
    }
    out
}

/// Calls `f(offsets)` for every index of the outer `rank - 1` dimensions, with the element
/// offset of that index in each of the `N` operands.
#[inline(always)]
pub(crate) fn for_outer<const N: usize>(
    shape: &[usize; MAX_RANK],
    rank: usize,
    strides: [&[isize; MAX_RANK]; N],
    mut f: impl FnMut([isize; N]),
) {
    let outer = rank - 1;
    let mut idx = [0usize; MAX_RANK];
    let mut off = [0isize; N];
    loop {
        f(off);
        let mut d = outer;
        loop {
            if d == 0 {
                return;
            }
            d -= 1;
            idx[d] += 1;
            for (o, s) in off.iter_mut().zip(&strides) {
                *o += s[d];
            }
            if idx[d] < shape[d] {
                break;
            }
            for (o, s) in off.iter_mut().zip(&strides) {
                *o -= s[d] * shape[d] as isize;
            }
            idx[d] = 0;
        }
    }
}

/// Part `p` of `parts` of a strided loop nest split along its outermost dimension: the part's
/// extent there and its first index (empty parts have extent 0).
pub(crate) fn outer_part(extent: usize, p: usize, parts: usize) -> (usize, usize) {
    let per = extent.div_ceil(parts.max(1));
    let lo = (p * per).min(extent);
    (((p + 1) * per).min(extent) - lo, lo)
}

/// `e^x` to about 2 ulp, branch-free so loops over it vectorise (libm's `expf` does not): 2^(x
/// log2 e) split into an integer power, put into the exponent bits, and a fraction through a
/// degree-6 polynomial. Inputs below -87 give 0 (or the smallest normal), large ones the largest
/// finite value; softmax and sigmoid never need more.
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.3, 88.7);
    let t = x * std::f32::consts::LOG2_E;
    // Round to nearest by adding 1.5 * 2^23: the integer lands in the low mantissa bits, so both
    // n as a float and as an integer come without a conversion instruction (which would stop
    // the loop from vectorising; `f32::round` is even a libm call on baseline x86-64).
    let m = t + 12_582_912.0;
    let n = m - 12_582_912.0;
    let i = m.to_bits().wrapping_sub(0x4B40_0000) as i32;
    // x - n ln 2 in two parts (Cody-Waite) for accuracy.
    let r = (x - n * 0.693_145_75) - n * 1.428_606_8e-6;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (0.166_666_67 + r * (0.041_666_46 + r * (0.008_333_53 + r * (0.001_393_23 + r * 0.000_198_5))))));
    // 2^(n-1) * 2p: stays finite up to n = 128 (x near 88.7).
    f32::from_bits((i.wrapping_add(126) as u32) << 23) * (2.0 * p)
}

/// `f(x)` summed in 16 interleaved partial sums, then those in order: vector code (one running
/// sum is a chain of dependent additions, 4 cycles each), and the same order on every run.
#[inline(always)]
pub(crate) fn lane_sum(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    const LANES: usize = 16;
    let mut acc = [0.0f32; LANES];
    let chunks = x.chunks_exact(LANES);
    let rest = chunks.remainder();
    for c in chunks {
        for l in 0..LANES {
            acc[l] += f(c[l]);
        }
    }
    for (a, &v) in acc.iter_mut().zip(rest) {
        *a += f(v);
    }
    acc.iter().sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_exp_matches_libm() {
        let mut worst = 0.0f64;
        for i in -8600..8870 {
            let x = i as f32 / 100.0;
            let (a, b) = (exp(x) as f64, (x as f64).exp());
            worst = worst.max(((a - b) / b).abs());
        }
        assert!(worst < 1e-6, "relative error {worst:.2e}");
        assert_eq!(exp(-1000.0), 0.0);
        assert!(exp(100.0).is_finite());
    }

    #[test]
    fn coalescing_merges_contiguous_dimensions_only() {
        let mut shape = [2, 3, 4, 1, 1, 1, 1, 1];
        let mut a = contiguous(&[2, 3, 4]);
        let mut b = [0, 4, 1, 0, 0, 0, 0, 0];
        let r = coalesce(&mut shape, 3, &mut [&mut a, &mut b]);
        assert_eq!(r, 2);
        assert_eq!(&shape[..2], &[2, 12]);
        assert_eq!((a[0], a[1], b[0], b[1]), (12, 1, 0, 1));
    }
}
