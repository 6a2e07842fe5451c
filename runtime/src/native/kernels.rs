//! The non-matmul kernels of the native plan. Each works on raw pointers into the arena or the
//! constants, with shapes fixed at load; none allocates.
//!
//! Shapes are carried as [`Dims`]: up to [`MAX_RANK`] extents with element strides, already
//! coalesced by the planner so the innermost loop is as long as the layout allows.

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
fn for_outer<const N: usize>(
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

/// A strided copy: transpose, slice, expand and concatenation are all this.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Copy {
    pub(crate) shape: [usize; MAX_RANK],
    pub(crate) rank: usize,
    pub(crate) src: [isize; MAX_RANK],
    pub(crate) dst: [isize; MAX_RANK],
}

/// Part `p` of `parts` of a strided loop nest split along its outermost dimension: the part's
/// extent there and its first index (empty parts have extent 0).
pub(crate) fn outer_part(extent: usize, p: usize, parts: usize) -> (usize, usize) {
    let per = extent.div_ceil(parts.max(1));
    let lo = (p * per).min(extent);
    (((p + 1) * per).min(extent) - lo, lo)
}

impl Copy {
    /// Elements copied.
    pub(crate) fn len(&self) -> usize {
        self.shape[..self.rank].iter().product()
    }

    /// Part `p` of `parts` (split along the outermost dimension) with the element offsets of its
    /// source and destination; `None` when the part is empty.
    pub(crate) fn part(&self, p: usize, parts: usize) -> Option<(Self, [isize; 2])> {
        let (n, lo) = outer_part(self.shape[0], p, parts);
        let mut k = *self;
        k.shape[0] = n;
        (n > 0).then_some((k, [lo as isize * self.src[0], lo as isize * self.dst[0]]))
    }

    /// # Safety
    /// `src` and `dst` must cover every offset the strides reach.
    #[inline(always)]
    pub(crate) unsafe fn run(&self, src: *const f32, dst: *mut f32) {
        let r = self.rank;
        let (n, ss, ds) = (self.shape[r - 1], self.src[r - 1], self.dst[r - 1]);
        for_outer(&self.shape, r, [&self.src, &self.dst], |[so, doff]| {
            // SAFETY: offsets inside both buffers (caller).
            unsafe {
                let (s, d) = (src.offset(so), dst.offset(doff));
                if ss == 1 && ds == 1 {
                    std::ptr::copy_nonoverlapping(s, d, n);
                } else {
                    for i in 0..n as isize {
                        *d.offset(i * ds) = *s.offset(i * ss);
                    }
                }
            }
        });
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum BinaryOp {
    Add,
    Sub,
    Mul,
    Div,
    Max,
}

/// `out = a op b` with broadcasting expressed as zero strides; `out` is contiguous.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Binary {
    pub(crate) op: BinaryOp,
    pub(crate) shape: [usize; MAX_RANK],
    pub(crate) rank: usize,
    pub(crate) a: [isize; MAX_RANK],
    pub(crate) b: [isize; MAX_RANK],
    pub(crate) out: [isize; MAX_RANK],
}

#[inline(always)]
fn apply(op: BinaryOp, x: f32, y: f32) -> f32 {
    match op {
        BinaryOp::Add => x + y,
        BinaryOp::Sub => x - y,
        BinaryOp::Mul => x * y,
        BinaryOp::Div => x / y,
        BinaryOp::Max => x.max(y),
    }
}

#[inline(always)]
unsafe fn binary_row<const OP: u8>(a: *const f32, sa: isize, b: *const f32, sb: isize, out: *mut f32, n: usize) {
    let op = match OP {
        0 => BinaryOp::Add,
        1 => BinaryOp::Sub,
        2 => BinaryOp::Mul,
        3 => BinaryOp::Div,
        _ => BinaryOp::Max,
    };
    // SAFETY: the caller guarantees n elements at the given strides.
    unsafe {
        if sa == 1 && sb == 1 {
            let (a, b, o) = (
                std::slice::from_raw_parts(a, n),
                std::slice::from_raw_parts(b, n),
                std::slice::from_raw_parts_mut(out, n),
            );
            for i in 0..n {
                o[i] = apply(op, a[i], b[i]);
            }
        } else if sa == 1 && sb == 0 {
            let (a, y, o) = (std::slice::from_raw_parts(a, n), *b, std::slice::from_raw_parts_mut(out, n));
            for i in 0..n {
                o[i] = apply(op, a[i], y);
            }
        } else if sa == 0 && sb == 1 {
            let (x, b, o) = (*a, std::slice::from_raw_parts(b, n), std::slice::from_raw_parts_mut(out, n));
            for i in 0..n {
                o[i] = apply(op, x, b[i]);
            }
        } else {
            for i in 0..n as isize {
                *out.offset(i) = apply(op, *a.offset(i * sa), *b.offset(i * sb));
            }
        }
    }
}

impl Binary {
    /// Elements written.
    pub(crate) fn len(&self) -> usize {
        self.shape[..self.rank].iter().product()
    }

    /// Part `p` of `parts` (split along the outermost dimension) with the element offsets of
    /// `a`, `b` and `out`; `None` when the part is empty.
    pub(crate) fn part(&self, p: usize, parts: usize) -> Option<(Self, [isize; 3])> {
        let (n, lo) = outer_part(self.shape[0], p, parts);
        let mut k = *self;
        k.shape[0] = n;
        let lo = lo as isize;
        (n > 0).then_some((k, [lo * self.a[0], lo * self.b[0], lo * self.out[0]]))
    }

    /// # Safety
    /// Operands must cover every offset their strides reach; `out` may alias `a` or `b` only
    /// where the element read and written are the same.
    #[inline(always)]
    pub(crate) unsafe fn run(&self, a: *const f32, b: *const f32, out: *mut f32) {
        let r = self.rank;
        let (n, sa, sb) = (self.shape[r - 1], self.a[r - 1], self.b[r - 1]);
        let row = match self.op {
            BinaryOp::Add => binary_row::<0>,
            BinaryOp::Sub => binary_row::<1>,
            BinaryOp::Mul => binary_row::<2>,
            BinaryOp::Div => binary_row::<3>,
            BinaryOp::Max => binary_row::<4>,
        };
        for_outer(&self.shape, r, [&self.a, &self.b, &self.out], |[oa, ob, oo]| {
            // SAFETY: offsets inside the operands (caller); out rows are contiguous.
            unsafe { row(a.offset(oa), sa, b.offset(ob), sb, out.offset(oo), n) };
        });
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum UnaryOp {
    Relu,
    Neg,
    Sqrt,
    Sin,
    Cos,
    Sigmoid,
}

/// # Safety
/// `x` and `out` hold `n` elements (they may be the same buffer).
pub(crate) unsafe fn unary(op: UnaryOp, x: *const f32, out: *mut f32, n: usize) {
    // SAFETY: caller.
    unsafe {
        for i in 0..n {
            let v = *x.add(i);
            *out.add(i) = match op {
                UnaryOp::Relu => v.max(0.0),
                UnaryOp::Neg => -v,
                UnaryOp::Sqrt => v.sqrt(),
                UnaryOp::Sin => v.sin(),
                UnaryOp::Cos => v.cos(),
                UnaryOp::Sigmoid => 1.0 / (1.0 + exp(-v)),
            };
        }
    }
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

/// Softmax over contiguous rows of `cols`.
///
/// # Safety
/// `x` and `out` hold `rows * cols` elements.
pub(crate) unsafe fn softmax(kind: super::KernelKind, x: *const f32, out: *mut f32, rows: usize, cols: usize) {
    // The instruction set was detected once at load (`KernelKind::detect`).
    // SAFETY: the kind's target features are present; the rest is the caller's contract.
    unsafe {
        match kind {
            #[cfg(target_arch = "x86_64")]
            super::KernelKind::Avx512 => softmax_avx512(x, out, rows, cols),
            #[cfg(target_arch = "x86_64")]
            super::KernelKind::Avx2 => softmax_avx2(x, out, rows, cols),
            _ => softmax_rows(x, out, rows, cols),
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn softmax_avx512(x: *const f32, out: *mut f32, rows: usize, cols: usize) {
    // SAFETY: forwarded.
    unsafe { softmax_rows(x, out, rows, cols) }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn softmax_avx2(x: *const f32, out: *mut f32, rows: usize, cols: usize) {
    // SAFETY: forwarded.
    unsafe { softmax_rows(x, out, rows, cols) }
}

/// Written in 16 independent lanes (max, exp, sum) so it vectorises for whatever target features
/// the caller was compiled with.
#[inline(always)]
unsafe fn softmax_rows(x: *const f32, out: *mut f32, rows: usize, cols: usize) {
    const L: usize = 16;
    for r in 0..rows {
        // SAFETY: caller.
        let (x, o) = unsafe {
            (std::slice::from_raw_parts(x.add(r * cols), cols), std::slice::from_raw_parts_mut(out.add(r * cols), cols))
        };
        let mut lanes = [f32::NEG_INFINITY; L];
        let chunks = x.chunks_exact(L);
        let tail = chunks.remainder();
        for c in chunks {
            for k in 0..L {
                lanes[k] = if c[k] > lanes[k] { c[k] } else { lanes[k] };
            }
        }
        let mut max = tail.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        max = lanes.iter().copied().fold(max, f32::max);
        let mut sums = [0.0f32; L];
        let mut oc = o.chunks_exact_mut(L);
        for (c, d) in x.chunks_exact(L).zip(&mut oc) {
            for k in 0..L {
                d[k] = exp(c[k] - max);
                sums[k] += d[k];
            }
        }
        let mut sum = 0.0f32;
        for (d, &v) in oc.into_remainder().iter_mut().zip(tail) {
            *d = exp(v - max);
            sum += *d;
        }
        sum += sums.iter().sum::<f32>();
        let inv = 1.0 / sum;
        o.iter_mut().for_each(|v| *v *= inv);
    }
}

/// Layer normalisation over contiguous rows of `cols`, then `* scale + bias`.
///
/// # Safety
/// `x` and `out` hold `rows * cols` elements, `scale` and `bias` `cols`.
pub(crate) unsafe fn layer_norm(
    x: *const f32,
    out: *mut f32,
    rows: usize,
    cols: usize,
    scale: *const f32,
    bias: *const f32,
    eps: f32,
) {
    // SAFETY: caller.
    let (scale, bias) = unsafe { (std::slice::from_raw_parts(scale, cols), std::slice::from_raw_parts(bias, cols)) };
    for r in 0..rows {
        // SAFETY: caller.
        let (x, o) = unsafe {
            (std::slice::from_raw_parts(x.add(r * cols), cols), std::slice::from_raw_parts_mut(out.add(r * cols), cols))
        };
        let mean = lane_sum(x, |v| v) / cols as f32;
        let var = lane_sum(x, |v| (v - mean) * (v - mean)) / cols as f32;
        let inv = 1.0 / (var + eps).sqrt();
        for i in 0..cols {
            o[i] = (x[i] - mean) * inv * scale[i] + bias[i];
        }
    }
}

/// `f(x)` summed in 16 interleaved partial sums, then those in order: vector code (one running
/// sum is a chain of dependent additions, 4 cycles each), and the same order on every run.
#[inline(always)]
fn lane_sum(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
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

/// Sum over the middle axis of `(outer, axis, inner)`.
///
/// # Safety
/// `x` holds `outer * axis * inner`, `out` `outer * inner` elements.
pub(crate) unsafe fn reduce_sum(x: *const f32, out: *mut f32, outer: usize, axis: usize, inner: usize) {
    if inner == 1 {
        // Over the last axis (density-biased sampling's squared norms): one sum per row, in lanes.
        for o in 0..outer {
            // SAFETY: caller.
            unsafe { *out.add(o) = lane_sum(std::slice::from_raw_parts(x.add(o * axis), axis), |v| v) };
        }
        return;
    }
    for o in 0..outer {
        // SAFETY: caller.
        unsafe {
            let dst = std::slice::from_raw_parts_mut(out.add(o * inner), inner);
            dst.fill(0.0);
            for a in 0..axis {
                let src = std::slice::from_raw_parts(x.add((o * axis + a) * inner), inner);
                dst.iter_mut().zip(src).for_each(|(d, s)| *d += s);
            }
        }
    }
}

/// The `k` largest (or smallest) of each contiguous row of `len`, in order, ties to the lower
/// index (as onnxruntime and tract order them).
///
/// # Safety
/// `x` holds `rows * len`, `values` and `indices` `rows * k` elements; `k <= len`.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn top_k(
    x: *const f32,
    values: *mut f32,
    indices: *mut i64,
    rows: usize,
    len: usize,
    k: usize,
    largest: bool,
) {
    if k == 0 {
        return;
    }
    for r in 0..rows {
        // SAFETY: caller.
        unsafe {
            top_k_row(
                std::slice::from_raw_parts(x.add(r * len), len),
                values.add(r * k),
                indices.add(r * k),
                k,
                largest,
            )
        };
    }
}

/// [`top_k`] of one row, into `values` and `indices` (k each).
///
/// # Safety
/// `values` and `indices` hold `k >= 1` elements.
#[inline(always)]
pub(crate) unsafe fn top_k_row(x: &[f32], values: *mut f32, indices: *mut i64, k: usize, largest: bool) {
    let len = x.len();
    {
        // SAFETY: caller.
        let (vals, idx) =
            unsafe { (std::slice::from_raw_parts_mut(values, k), std::slice::from_raw_parts_mut(indices, k)) };
        let better = |a: f32, b: f32| if largest { a > b } else { a < b };
        let mut count = 0usize;
        const L: usize = 16;
        let mut i = 0usize;
        // The lanes of 16 values that beat `worst`, as bits (branch-free, so it vectorises).
        let winners = |c: &[f32], worst: f32| {
            c.iter().enumerate().fold(0u32, |m, (l, &y)| m | (u32::from(better(y, worst)) << l))
        };
        while i < len {
            if count == k && i.is_multiple_of(L) && i + L <= len {
                // Once k are kept most values lose: test 16 against the k-th at once, then visit
                // only the winners, in index order; each one kept raises the k-th, so the rest
                // are tested again (a value that lost to a lower k-th loses to this one too).
                let c = &x[i..i + L];
                let mut m = winners(c, vals[k - 1]);
                while m != 0 {
                    let l = m.trailing_zeros() as usize;
                    keep(vals, idx, &mut count, c[l], i + l, largest);
                    m &= m - 1;
                    m &= winners(c, vals[k - 1]);
                }
                i += L;
                continue;
            }
            let v = x[i];
            i += 1;
            if count == k && !better(v, vals[k - 1]) {
                continue;
            }
            keep(vals, idx, &mut count, v, i - 1, largest);
        }
    }
}

/// Inserts `v` (index `i`) among the `count` kept, after every kept value at least as good (ties
/// keep the lower index: values arrive in index order), dropping the last when all k are kept.
/// The caller has checked that `v` beats the last when they are.
#[inline(always)]
fn keep(vals: &mut [f32], idx: &mut [i64], count: &mut usize, v: f32, i: usize, largest: bool) {
    let k = vals.len();
    let better = |a: f32, b: f32| if largest { a > b } else { a < b };
    let mut at = (*count).min(k - 1);
    while at > 0 && better(v, vals[at - 1]) {
        at -= 1;
    }
    let mut j = (*count).min(k - 1);
    while j > at {
        vals[j] = vals[j - 1];
        idx[j] = idx[j - 1];
        j -= 1;
    }
    vals[at] = v;
    idx[at] = i as i64;
    *count = (*count + 1).min(k);
}

/// 2-D average pooling without padding over `planes` planes of `h x w`.
///
/// # Safety
/// `x` holds `planes * h * w`, `out` `planes * ho * wo` elements.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn average_pool(
    x: *const f32,
    out: *mut f32,
    planes: usize,
    h: usize,
    w: usize,
    k: [usize; 2],
    s: [usize; 2],
    ho: usize,
    wo: usize,
) {
    let inv = 1.0 / (k[0] * k[1]) as f32;
    if k == [2, 2] && s == [2, 2] {
        // ResNet-D's downsampling: two input rows per output row, summed pair by pair in the
        // general loop's order (so the same bits), in a form the compiler vectorises.
        for p in 0..planes {
            for oy in 0..ho {
                // SAFETY: rows 2 oy and 2 oy + 1 and 2 wo <= w columns are inside the plane (the
                // output size), the output row inside `out` (caller).
                let (r0, r1, o) = unsafe {
                    let r0 = x.add(p * h * w + 2 * oy * w);
                    (
                        std::slice::from_raw_parts(r0, 2 * wo),
                        std::slice::from_raw_parts(r0.add(w), 2 * wo),
                        std::slice::from_raw_parts_mut(out.add((p * ho + oy) * wo), wo),
                    )
                };
                for ((o, a), b) in o.iter_mut().zip(r0.chunks_exact(2)).zip(r1.chunks_exact(2)) {
                    *o = (0.0 + a[0] + a[1] + b[0] + b[1]) * inv;
                }
            }
        }
        return;
    }
    for p in 0..planes {
        for oy in 0..ho {
            for ox in 0..wo {
                let mut sum = 0.0f32;
                for ky in 0..k[0] {
                    for kx in 0..k[1] {
                        // SAFETY: (oy * s + ky, ox * s + kx) is inside the plane by the output size.
                        sum += unsafe { *x.add(p * h * w + (oy * s[0] + ky) * w + ox * s[1] + kx) };
                    }
                }
                // SAFETY: caller.
                unsafe { *out.add((p * ho + oy) * wo + ox) = sum * inv };
            }
        }
    }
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
#[inline(always)] // into each target-feature copy of the product (`gemm::gemm_avx512`)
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
/// depth blocks of `gemm::depth_block`, panels of `nr` columns): `nr` lanes per panel, panels `jump` apart.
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
        let (k0, kcl) = super::gemm::depth_block(depth, kk);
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
    fn im2col_blocks_equal_blocks_of_the_packed_im2col_matrix() {
        use crate::native::gemm::{KC, KernelKind, Packed, depth_block, depth_blocks};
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
        for (c, kind) in shapes.iter().flat_map(|c| KernelKind::runnable().map(move |k| (c, k))) {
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

    #[test]
    fn top_k_orders_values_and_breaks_ties_by_index() {
        let x = [1.0f32, 5.0, 3.0, 5.0, -1.0, 4.0];
        let (mut v, mut i) = ([0.0f32; 3], [0i64; 3]);
        // SAFETY: sizes match.
        unsafe { top_k(x.as_ptr(), v.as_mut_ptr(), i.as_mut_ptr(), 1, 6, 3, true) };
        assert_eq!(v, [5.0, 5.0, 4.0]);
        assert_eq!(i, [1, 3, 5]);
        // SAFETY: sizes match.
        unsafe { top_k(x.as_ptr(), v.as_mut_ptr(), i.as_mut_ptr(), 1, 6, 3, false) };
        assert_eq!(v, [-1.0, 1.0, 3.0]);
        assert_eq!(i, [4, 0, 2]);
    }

    #[test]
    fn top_k_of_long_rows_matches_a_stable_sort() {
        // Long rows with many ties (values on a coarse grid), both directions, k below and at
        // the 16-wide skip.
        let (rows, len) = (3, 1003);
        let x: Vec<f32> = (0..rows * len).map(|i| ((i * 7919 + 13) % 97) as f32 * 0.25).collect();
        for (k, largest) in [(8, false), (8, true), (16, false), (1, true), (40, false)] {
            let (mut v, mut ix) = (vec![0.0f32; rows * k], vec![0i64; rows * k]);
            // SAFETY: sizes match.
            unsafe { top_k(x.as_ptr(), v.as_mut_ptr(), ix.as_mut_ptr(), rows, len, k, largest) };
            for r in 0..rows {
                let mut order: Vec<usize> = (0..len).collect();
                let row = &x[r * len..(r + 1) * len];
                order.sort_by(|&a, &b| {
                    let o = row[a].partial_cmp(&row[b]).unwrap();
                    if largest { o.reverse() } else { o }
                });
                let want: Vec<i64> = order[..k].iter().map(|&i| i as i64).collect();
                assert_eq!(&ix[r * k..(r + 1) * k], &want[..], "k {k} largest {largest} row {r}");
            }
        }
    }

    #[test]
    fn average_pool_2x2_equals_the_general_loop_to_the_bit() {
        // Odd sizes: the last row and column of the input are not covered.
        let (planes, h, w) = (3, 9, 11);
        let (ho, wo) = (4, 5);
        let x = crate::native::test_values::values(planes * h * w, 5);
        let mut want = vec![0.0f32; planes * ho * wo];
        for p in 0..planes {
            for oy in 0..ho {
                for ox in 0..wo {
                    let mut sum = 0.0f32;
                    for ky in 0..2 {
                        for kx in 0..2 {
                            sum += x[p * h * w + (2 * oy + ky) * w + 2 * ox + kx];
                        }
                    }
                    want[(p * ho + oy) * wo + ox] = sum * 0.25;
                }
            }
        }
        let mut got = vec![f32::NAN; planes * ho * wo];
        // SAFETY: sizes as documented.
        unsafe { average_pool(x.as_ptr(), got.as_mut_ptr(), planes, h, w, [2, 2], [2, 2], ho, wo) };
        assert_eq!(
            got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            want.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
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
