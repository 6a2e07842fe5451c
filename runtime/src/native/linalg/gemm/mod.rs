//! Matrix multiplication for the native plan: `C = A B` (+ bias, residual, ReLU) in f32, blocked
//! for the caches, with a register-tiled micro-kernel per instruction set (AVX-512, AVX2+FMA,
//! NEON, portable) chosen once at load. The panel layout its operands come in is
//! [`super::panel`]'s.
//!
//! Why our own: the `gemm` and `matrixmultiply` crates allocate their packing buffers on every
//! call, and the plan's contract is no allocation per step. Here constant operands (weights) are
//! packed once at load ([`Packed`]), and the packing buffers for activations are per thread and
//! sized at load ([`Scratch`]).
//!
//! It must never allocate in [`gemm`] and never read outside the operands it was given: every
//! pointer passed in is checked by the plan against the arena at load.

mod tile;

use super::aligned::Aligned;
use super::isa::{KernelKind, multiversion};
use super::panel::{ConvShape, KC, KC_ONE, Packed, depth_block, depth_blocks, im2col_block, pack};
use super::pool::{Pool, SharedPtrs};
use tile::{MAX_MR, MAX_TILE};

/// Rows of A per task block (a multiple of every MR).
pub(crate) const MC: usize = 96;
/// Columns of B per task block (a multiple of every NR).
pub(crate) const NC: usize = 512;
/// From this row length of C on, a block is swept one A panel at a time (a band of C rows)
/// rather than one B panel at a time (a column of tiles): down a column, each tile writes 12 rows
/// 16 KB or more apart, which the prefetchers do not follow. Measured on the CLIP trunk's 64x64
/// and 128x128 images: their 1x1 and stem convolutions 10-50% faster swept; at 32x32 (rows of
/// 1024) slower.
const SWEEP_MIN_ROW: usize = 4096;
/// Below this many multiply-adds a product runs on the calling thread only.
const PARALLEL_MIN: usize = 1 << 18;

/// One operand of a product.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Operand<'a> {
    Packed(&'a Packed),
    /// B already in `Packed`'s panel layout (`rows` columns, depth `k`, panels `nr` wide: this
    /// kernel's NR, or 16 on AVX-512) in a buffer of the arena: what the Winograd input
    /// transform and the neighbour-distance packing write.
    Panels {
        ptr: *const f32,
        rows: usize,
        k: usize,
        nr: usize,
    },
    /// B as the im2col columns of image `x` for convolution `shape`, never materialised: each
    /// task unfolds its own block straight into its packing buffer (implicit GEMM).
    Im2col {
        x: *const f32,
        shape: &'a ConvShape,
    },
    /// Element (row, kk) of A at `ptr + row * outer + kk * depth`; of B (kk, col) at
    /// `ptr + col * outer + kk * depth`.
    Strided {
        ptr: *const f32,
        outer: isize,
        depth: isize,
    },
}

// SAFETY: operands are read-only views the plan checked against the arena; tasks only read them.
unsafe impl Sync for Operand<'_> {}
// SAFETY: as above.
unsafe impl Send for Operand<'_> {}

/// What is applied to each output element after the last block, in this order.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Epilogue {
    /// One value per row of C (a convolution's bias)...
    pub(crate) row_bias: Option<*const f32>,
    /// ... or per column (a linear layer's bias).
    pub(crate) col_bias: Option<*const f32>,
    /// Added element-wise: same layout as C with row stride `.1`.
    pub(crate) residual: Option<(*const f32, usize)>,
    pub(crate) relu: bool,
    /// C's columns in groups of `width` (a multiple of NR), the first `cols` of group g written
    /// to `dsts[g]` with row stride `cols` instead of to C (the rest are padding): one product
    /// for the q, k and v projections of one input, each to its own value.
    pub(crate) groups: Option<Groups>,
}

/// See [`Epilogue::groups`].
#[derive(Debug, Clone, Copy)]
pub(crate) struct Groups {
    pub(crate) width: usize,
    pub(crate) cols: usize,
    pub(crate) dsts: [*mut f32; MAX_GROUPS],
}

/// Most outputs one grouped product writes.
pub(crate) const MAX_GROUPS: usize = 4;

// SAFETY: read-only pointers into constants or the arena, see `Operand`.
unsafe impl Sync for Epilogue {}
// SAFETY: as above.
unsafe impl Send for Epilogue {}

/// Per-thread packing buffers, sized at load for the largest product of a plan.
#[derive(Debug)]
pub(crate) struct Scratch {
    /// Per thread: A packed per task, B packed per task (or f16 weights on the right widened),
    /// one A panel of f16 weights widened.
    slots: Vec<std::cell::UnsafeCell<(Aligned, Aligned, Aligned)>>,
}

// SAFETY: slot `t` is only touched by the pool task running with thread index `t`, and the pool
// never runs two tasks with the same index at once.
unsafe impl Sync for Scratch {}

impl Scratch {
    pub(crate) fn new(threads: usize) -> Self {
        let slots = (0..threads.max(1))
            .map(|_| {
                std::cell::UnsafeCell::new((
                    Aligned::zeroed(4 * MC * KC_ONE),
                    Aligned::zeroed(KC_ONE * NC),
                    Aligned::zeroed(MAX_MR * KC_ONE),
                ))
            })
            .collect();
        Self { slots }
    }

    /// Values in each thread's buffer for an int8 product's quantized block
    /// ([`super::int8::conv1x1`]): its right-operand packing buffer, which that product does not
    /// otherwise use.
    pub(crate) const INT8_LEN: usize = KC_ONE * NC;

    /// Thread `t`'s buffer of [`Self::INT8_LEN`] values for an int8 product.
    ///
    /// # Safety
    /// Only the pool task running with thread index `t` may call it and use the buffer, and not
    /// while a [`gemm`] runs on that thread.
    pub(crate) unsafe fn int8_block(&self, t: usize) -> *mut f32 {
        // SAFETY: slot `t` belongs to the calling task's thread (the caller's contract).
        unsafe { (*self.slots[t].get()).1.as_mut_ptr() }
    }
}

/// `C (m x n, row stride ldc) = A (m x k) B (k x n)`, then `ep`. With `on_thread = Some(t)` it
/// runs entirely on the calling thread, which must be pool thread `t` (a task of an outer
/// `Pool::run`); otherwise it spreads its blocks over the pool.
///
/// # Safety
/// Every strided operand must be readable over `m x k` (resp. `k x n`) with its strides, `c`
/// writable over `m` rows of `n` with stride `ldc`, epilogue pointers readable likewise; packed
/// operands must have been packed with `kind` and match `m`, `n`, `k`.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn gemm(
    kind: KernelKind,
    m: usize,
    n: usize,
    k: usize,
    a: Operand<'_>,
    b: Operand<'_>,
    c: *mut f32,
    ldc: usize,
    ep: &Epilogue,
    pool: &Pool,
    scratch: &Scratch,
    on_thread: Option<usize>,
) {
    if m == 0 || n == 0 {
        return;
    }
    let a_packed = matches!(a, Operand::Packed(_));
    let mr = match a {
        Operand::Packed(p) => p.r,
        _ => kind.rows_for(m),
    };
    let nr = match b {
        Operand::Panels { nr, .. } => nr,
        _ => kind.nr(),
    };
    debug_assert!(nr == kind.nr() || (kind == KernelKind::Avx512 && nr == 16), "panels {nr} wide for {kind:?}");
    // One row block when A is not too tall: B (the larger operand of a convolution) is then packed
    // once per column block instead of once per row block.
    // Packed A (weights) costs nothing to revisit: take all its rows in one block, so B (a
    // convolution's image, packed per task) is packed once per column block, not once per row
    // block. Otherwise one row block when A is not too tall.
    let mut mc = if m <= 4 * MC || a_packed { m.div_ceil(mr) * mr } else { MC };
    let mut nc = NC;
    let threads = pool.threads();
    let parallel = on_thread.is_none() && m * n * k >= PARALLEL_MIN && threads > 1;
    if parallel {
        // Enough blocks for every thread (twice over, for balance), never below one panel. Split
        // the side that is cheap to revisit first: each task packs its own part of a strided
        // operand once per block of the other side, so with B packed (a linear layer's weights)
        // split the rows of A, otherwise the columns of B.
        // With packed A and a narrow B (a convolution on a small image), A is the larger
        // operand to stream: split its rows, each task then reads only its share of the weights.
        let split_rows_first = (matches!(b, Operand::Packed(_)) && !a_packed) || (a_packed && m > n);
        let few = |mc: usize, nc: usize| m.div_ceil(mc) * n.div_ceil(nc) < 2 * threads;
        if split_rows_first {
            while few(mc, nc) && mc > mr {
                mc = (mc / 2).div_ceil(mr) * mr;
            }
        }
        while few(mc, nc) && nc > nr {
            nc = (nc / 2).div_ceil(nr) * nr;
        }
        while few(mc, nc) && mc > mr {
            mc = (mc / 2).div_ceil(mr) * mr;
        }
    }
    let nb = n.div_ceil(nc);
    let tasks = m.div_ceil(mc) * nb;
    let job = Job { kind, m, n, k, a, b, c: SharedPtrs(c), ldc, ep, scratch, on_thread, mc, nc, nb, mr, nr };
    // SAFETY: the caller's contract, for every task of the job.
    let task = |t: usize, th: usize| unsafe { run_task(kind, &job, t, th) };
    if parallel { pool.run(tasks, &task) } else { (0..tasks).for_each(|t| task(t, 0)) }
}

/// One product split into tasks: what every task of [`gemm`] reads.
struct Job<'a> {
    kind: KernelKind,
    m: usize,
    n: usize,
    k: usize,
    a: Operand<'a>,
    b: Operand<'a>,
    c: SharedPtrs<*mut f32>,
    ldc: usize,
    ep: &'a Epilogue,
    scratch: &'a Scratch,
    on_thread: Option<usize>,
    mc: usize,
    nc: usize,
    nb: usize,
    mr: usize,
    nr: usize,
}

multiversion! {
    /// Task `t` (a block of C) of `job` on pool thread `th`, in the copy compiled for the kernel's
    /// instruction set: the tile stores, the epilogue, the packing and the implicit im2col are
    /// then vector code of its width, not SSE2's (same operations in the same order, so the same
    /// bits).
    ///
    /// # Safety
    /// As [`gemm`], for the job's operands.
    unsafe fn run_task(job: &Job<'_>, t: usize, th: usize) {
        avx512 => task_body,
        avx2 => task_body,
        other => task_body,
    }
}

/// See [`run_task`].
///
/// # Safety
/// As [`gemm`], for the job's operands.
#[inline(always)]
unsafe fn task_body(job: &Job<'_>, t: usize, th: usize) {
    let Job { kind, m, n, k, a, b, c, ldc, ep, scratch, on_thread, mc, nc, nb, mr, nr } = *job;
    let (i0, j0) = ((t / nb) * mc, (t % nb) * nc);
    let (ml, nl) = (mc.min(m - i0), nc.min(n - j0));
    // SAFETY: slot `th` belongs to this task's thread (see `Scratch`).
    let slot = unsafe { &mut *scratch.slots[on_thread.unwrap_or(th)].get() };
    let kbs = depth_blocks(k);
    let mut acc = [0.0f32; MAX_TILE];
    // A row-major A (depth contiguous) is read in place by the kernels that can.
    let lda = match a {
        Operand::Strided { outer, depth: 1, .. } if outer > 0 && kind.reads_rows(mr, nr) => Some(outer as usize),
        _ => None,
    };
    let direct_a = lda.is_some();
    // Weights stored in f16 are widened into f32 where the tiles read them: on the left one
    // panel at a time (into the slot's third buffer, which stays in L1), on the right the task's
    // whole block (into the B packing buffer a packed operand does not otherwise use).
    let a16 = match a {
        Operand::Packed(p) if p.is_f16() => Some(p),
        _ => None,
    };
    for kb in 0..kbs {
        let (k0, kc) = depth_block(k, kb * KC);
        let ap = match a {
            Operand::Packed(p) => p.block(kb, i0).unwrap_or(slot.2.as_mut_ptr() as *const f32),
            // Only B comes as arena panels or image columns (the planner never passes A so).
            Operand::Panels { ptr, .. } | Operand::Im2col { x: ptr, .. } => ptr,
            // SAFETY: row i0, depth k0 of A (caller).
            Operand::Strided { ptr, outer, .. } if direct_a => unsafe { ptr.offset(i0 as isize * outer + k0 as isize) },
            Operand::Strided { ptr, outer, depth } => {
                let dst = slot.0.as_mut_ptr();
                // SAFETY: rows i0..i0 + ml of A are readable (caller); the slot holds 4 MC * KC_ONE.
                unsafe { pack(dst, ptr.offset(i0 as isize * outer), outer, depth, ml, mr, k0, kc) };
                dst as *const f32
            }
        };
        let bp = match b {
            Operand::Packed(p) => match p.block(kb, j0) {
                Some(panels) => panels,
                None => {
                    let dst = slot.1.as_mut_ptr();
                    // SAFETY: the task's panels of block kb, nl <= NC columns of depth kc <=
                    // KC_ONE: inside the slot's KC_ONE * NC.
                    unsafe { p.widen(kind, kb, j0, nl.div_ceil(nr) * nr * kc, dst) };
                    dst as *const f32
                }
            },
            Operand::Panels { ptr, rows, k: depth, .. } => {
                let pad = rows.div_ceil(nr) * nr;
                let kcl = depth_block(depth, k0).1;
                // SAFETY: block kb, panel j0 / nr of the caller's panel buffer.
                unsafe { ptr.add(k0 * pad + j0 * kcl) }
            }
            Operand::Im2col { x, shape } => {
                let dst = slot.1.as_mut_ptr();
                // SAFETY: the image holds the convolution's input (caller); the slot holds
                // KC_ONE * NC and the block is kc x nl with nl <= NC.
                unsafe { im2col_block(x, shape, dst, k0, kc, j0, nl, nr) };
                dst as *const f32
            }
            Operand::Strided { ptr, outer, depth } => {
                let dst = slot.1.as_mut_ptr();
                // SAFETY: columns j0..j0 + nl of B are readable (caller); the slot holds KC_ONE * NC.
                unsafe { pack(dst, ptr.offset(j0 as isize * outer), outer, depth, nl, nr, k0, kc) };
                dst as *const f32
            }
        };
        let last = kb + 1 == kbs;
        // A tall block does not stay in L2, and long rows of C are written best along them:
        // then sweep B's block (which stays in L2) under each A panel; otherwise go down each
        // column of tiles. One loop rather than a closure called from two: a closure would be
        // compiled apart from this target-feature copy, for SSE2.
        // f16 weights on the left are swept too, so that each panel is widened once.
        let sweep = a16.is_some() || ml > 4 * MC || ldc >= SWEEP_MIN_ROW;
        let (tile_rows, tile_cols) = (ml.div_ceil(mr), nl.div_ceil(nr));
        let mut widened = usize::MAX;
        for at in 0..tile_rows * tile_cols {
            let (ir, jr) = if sweep {
                (at / tile_cols * mr, at % tile_cols * nr)
            } else {
                (at % tile_rows * mr, at / tile_rows * nr)
            };
            let rows = mr.min(ml - ir);
            if let Some(p) = a16
                && ir != widened
            {
                // SAFETY: one panel (mr <= MAX_MR rows of depth kc <= KC_ONE) into the slot's
                // third buffer.
                unsafe { p.widen(kind, kb, i0 + ir, mr * kc, slot.2.as_mut_ptr()) };
                widened = ir;
            }
            // SAFETY: panel offsets stay inside the packed blocks of ml x kc and kc x nl, or
            // rows ir.. of the block's A (read in place), or the one widened panel.
            let (pa, pb) =
                unsafe { (if a16.is_some() { ap } else { ap.add(ir * lda.unwrap_or(kc)) }, bp.add(jr * kc)) };
            match (kc, lda) {
                (0, _) => acc.fill(0.0),
                (_, Some(lda)) => kind.tile_rows(mr, kc, pa, lda, rows, pb, &mut acc),
                _ => kind.tile(mr, nr, kc, pa, pb, &mut acc),
            }
            let cols = nr.min(nl - jr);
            // SAFETY: the tile lies inside C (caller).
            match &ep.groups {
                // SAFETY: the tile lies inside C (caller).
                None => unsafe { store(&acc, nr, c.get(), ldc, i0 + ir, j0 + jr, rows, cols, kb > 0, last, ep) },
                Some(g) => {
                    // Groups are whole panels wide, so a tile lies in one group.
                    let (group, local) = ((j0 + jr) / g.width, (j0 + jr) % g.width);
                    if local < g.cols {
                        let ep = Epilogue { col_bias: ep.col_bias.map(|b| b.wrapping_add(group * g.width)), ..*ep };
                        let cols = cols.min(g.cols - local);
                        // SAFETY: the tile's real columns lie inside output `group` (caller).
                        unsafe {
                            store(&acc, nr, g.dsts[group], g.cols, i0 + ir, local, rows, cols, kb > 0, last, &ep)
                        };
                    }
                }
            }
        }
    }
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn store(
    acc: &[f32; MAX_TILE],
    nr: usize,
    c: *mut f32,
    ldc: usize,
    i: usize,
    j: usize,
    rows: usize,
    cols: usize,
    accumulate: bool,
    last: bool,
    ep: &Epilogue,
) {
    let plain = !last || (ep.row_bias.is_none() && ep.col_bias.is_none() && ep.residual.is_none() && !ep.relu);
    if cols == 32 && nr == 32 {
        // SAFETY: forwarded.
        unsafe { store_rows::<32>(acc, c, ldc, i, j, rows, accumulate, plain, ep) };
        return;
    }
    if cols == 16 && nr == 16 {
        // SAFETY: forwarded.
        unsafe { store_rows::<16>(acc, c, ldc, i, j, rows, accumulate, plain, ep) };
        return;
    }
    for r in 0..rows {
        // SAFETY: inside C and the epilogue operands (caller).
        unsafe {
            let dst = std::slice::from_raw_parts_mut(c.add((i + r) * ldc + j), cols);
            let src = &acc[r * nr..r * nr + cols];
            match (accumulate, plain) {
                (false, true) => dst.copy_from_slice(src),
                (true, true) => dst.iter_mut().zip(src).for_each(|(d, s)| *d += s),
                _ => {
                    if accumulate {
                        dst.iter_mut().zip(src).for_each(|(d, s)| *d += s);
                    } else {
                        dst.copy_from_slice(src);
                    }
                    if let Some(b) = ep.row_bias {
                        let b = *b.add(i + r);
                        dst.iter_mut().for_each(|d| *d += b);
                    }
                    if let Some(b) = ep.col_bias {
                        let b = std::slice::from_raw_parts(b.add(j), cols);
                        dst.iter_mut().zip(b).for_each(|(d, b)| *d += b);
                    }
                    if let Some((res, ld)) = ep.residual {
                        let res = std::slice::from_raw_parts(res.add((i + r) * ld + j), cols);
                        dst.iter_mut().zip(res).for_each(|(d, x)| *d += x);
                    }
                    if ep.relu {
                        dst.iter_mut().for_each(|d| *d = d.max(0.0));
                    }
                }
            }
        }
    }
}

/// [`store`] for whole tile rows of `N` columns: fixed-size rows, so the copies, sums and the
/// epilogue stay inline vector code (a `memcpy` call per tile row cost more than the row).
///
/// # Safety
/// As [`store`], with `cols == N`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn store_rows<const N: usize>(
    acc: &[f32; MAX_TILE],
    c: *mut f32,
    ldc: usize,
    i: usize,
    j: usize,
    rows: usize,
    accumulate: bool,
    plain: bool,
    ep: &Epilogue,
) {
    for r in 0..rows {
        // SAFETY: inside C and the epilogue operands (caller); `acc` holds rows of N.
        unsafe {
            let dst = &mut *(c.add((i + r) * ldc + j) as *mut [f32; N]);
            let src = &*(acc.as_ptr().add(r * N) as *const [f32; N]);
            let mut row = if accumulate {
                let mut x = *dst;
                for l in 0..N {
                    x[l] += src[l];
                }
                x
            } else {
                *src
            };
            if !plain {
                if let Some(b) = ep.row_bias {
                    let b = *b.add(i + r);
                    row.iter_mut().for_each(|d| *d += b);
                }
                if let Some(b) = ep.col_bias {
                    let b = &*(b.add(j) as *const [f32; N]);
                    for l in 0..N {
                        row[l] += b[l];
                    }
                }
                if let Some((res, ld)) = ep.residual {
                    let x = &*(res.add((i + r) * ld + j) as *const [f32; N]);
                    for l in 0..N {
                        row[l] += x[l];
                    }
                }
                if ep.relu {
                    row.iter_mut().for_each(|d| *d = d.max(0.0));
                }
            }
            *dst = row;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::native::linalg::isa::{KERNEL_ENV, kernel_tests};
    use crate::native::linalg::test_values::values;

    kernel_tests!(
        grouped_columns_land_in_their_own_outputs,
        every_kernel_and_operand_form_matches_the_reference,
        f16_weights_give_the_bits_of_their_rounded_values_in_f32
    );

    /// What CI prints as the machine's kernel kinds (`.ci/run` runs this test with --nocapture).
    #[test]
    fn kernel_kinds_this_cpu_runs() {
        use std::io::Write as _;
        let runnable: Vec<KernelKind> = KernelKind::runnable().collect();
        let env = std::env::var(KERNEL_ENV).unwrap_or_default();
        // Written past the harness's output capture: .ci/run reads this line from the suite's log
        // to rerun the native-plan tests with each other kind.
        let _ = writeln!(
            std::io::stderr(),
            "kernel kinds this CPU runs: {}; detected: {}; {KERNEL_ENV}={env:?}; policies load: {}",
            KernelKind::runnable_names(),
            KernelKind::detect(),
            KernelKind::resolve(None).map_or_else(|e| e.to_string(), |k| k.to_string())
        );
        assert_eq!(runnable.last(), Some(&KernelKind::Portable), "the portable kernels run anywhere");
        assert_eq!(KernelKind::detect(), runnable[0], "detect picks the fastest kind this CPU runs");
        #[cfg(target_arch = "x86_64")]
        {
            assert!(!KernelKind::Neon.supported());
            // AVX-512 code is compiled with avx2, fma and f16c implied: it needs all of them.
            if KernelKind::Avx512.supported() {
                assert!(KernelKind::Avx2.supported() && std::arch::is_x86_feature_detected!("f16c"));
            }
        }
    }

    #[test]
    fn a_kind_the_cpu_cannot_run_is_refused_by_name() {
        for kind in KernelKind::ALL {
            assert_eq!(kind.name().parse::<KernelKind>(), Ok(kind));
            match KernelKind::resolve(Some(kind)) {
                Ok(k) => assert!(k == kind && kind.supported()),
                Err(e) => {
                    assert!(!kind.supported());
                    let msg = e.to_string();
                    assert!(msg.contains(kind.name()) && msg.contains("portable"), "{msg}");
                }
            }
        }
        let e = "avx1024".parse::<KernelKind>().unwrap_err().to_string();
        assert!(e.contains("avx1024") && e.contains("avx2"), "{e}");
    }

    fn reference(a: &[f32], b: &[f32], m: usize, n: usize, k: usize) -> Vec<f32> {
        let mut c = vec![0.0f64; m * n];
        for i in 0..m {
            for p in 0..k {
                for j in 0..n {
                    c[i * n + j] += a[i * k + p] as f64 * b[p * n + j] as f64;
                }
            }
        }
        c.into_iter().map(|x| x as f32).collect()
    }

    fn grouped_columns_land_in_their_own_outputs(kind: KernelKind) {
        // Three groups of 120 real columns padded to 128 (the q, k, v projections), rows split
        // over two threads; each output must equal its own product, plus its own bias.
        let pool = Pool::new(2, false).unwrap();
        let scratch = Scratch::new(2);
        let (m, k, cols, width) = (258, 120, 120, 128);
        let a = values(m * k, 1);
        let w: Vec<Vec<f32>> = (0..3).map(|g| values(k * cols, 10 + g)).collect();
        let bias: Vec<Vec<f32>> = (0..3).map(|g| values(cols, 20 + g)).collect();
        let mut all = vec![0.0f32; k * 3 * width];
        let mut all_bias = vec![0.0f32; 3 * width];
        for g in 0..3 {
            for r in 0..k {
                all[r * 3 * width + g * width..][..cols].copy_from_slice(&w[g][r * cols..(r + 1) * cols]);
            }
            all_bias[g * width..][..cols].copy_from_slice(&bias[g]);
        }
        let packed = Packed::rhs(kind, &all, k, 3 * width);
        let mut outs: Vec<Vec<f32>> = (0..3).map(|_| vec![f32::NAN; m * cols]).collect();
        let mut dsts = [std::ptr::null_mut(); MAX_GROUPS];
        for (d, o) in dsts.iter_mut().zip(outs.iter_mut()) {
            *d = o.as_mut_ptr();
        }
        let ep = Epilogue {
            col_bias: Some(all_bias.as_ptr()),
            groups: Some(Groups { width, cols, dsts }),
            ..Default::default()
        };
        let mut unused = vec![0.0f32; 1];
        // SAFETY: A is m x k, B packed k x 3 width, each output m x cols; C is not written.
        unsafe {
            gemm(
                kind,
                m,
                3 * width,
                k,
                Operand::Strided { ptr: a.as_ptr(), outer: k as isize, depth: 1 },
                Operand::Packed(&packed),
                unused.as_mut_ptr(),
                3 * width,
                &ep,
                &pool,
                &scratch,
                None,
            )
        };
        for g in 0..3 {
            let want: Vec<f32> =
                reference(&a, &w[g], m, cols, k).iter().enumerate().map(|(i, x)| x + bias[g][i % cols]).collect();
            assert!(outs[g].iter().all(|v| v.is_finite()), "{kind:?} group {g}: an output left unwritten");
            let err = outs[g].iter().zip(&want).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
            assert!(err < 1e-4, "{kind:?} group {g}: max error {err}");
        }
    }

    fn every_kernel_and_operand_form_matches_the_reference(kind: KernelKind) {
        let pool = Pool::new(2, false).unwrap();
        let scratch = Scratch::new(2);
        for &(m, n, k) in &[
            (1, 1, 1),
            (5, 7, 3),
            (13, 33, 257),
            // Deeper than one block (KC_ONE): blocks of KC and a remainder.
            (37, 70, 700),
            (100, 600, 300),
            (64, 1024, 27),
            (2, 120, 9),
            // Short tiles for one to four rows of a strided A.
            (1, 240, 120),
            (3, 70, 130),
            (4, 64, 300),
            (272, 15, 272),
            (16, 3072, 15),
            // Taller than four row blocks: packed A is swept in one block, B under it.
            (500, 96, 300),
        ] {
            let a = values(m * k, 1);
            let b = values(k * n, 2);
            let bias = values(n, 3);
            let want: Vec<f32> =
                reference(&a, &b, m, n, k).iter().enumerate().map(|(i, x)| (x + bias[i % n]).max(0.0)).collect();
            let pa = Packed::lhs(kind, &a, m, k);
            let pb = Packed::rhs(kind, &b, k, n);
            // B transposed in memory (n x k), read through strides.
            let bt: Vec<f32> = (0..n * k).map(|i| b[(i % k) * n + i / k]).collect();
            let forms = [
                (Operand::Packed(&pa), Operand::Strided { ptr: b.as_ptr(), outer: 1, depth: n as isize }),
                (Operand::Strided { ptr: a.as_ptr(), outer: k as isize, depth: 1 }, Operand::Packed(&pb)),
                (
                    Operand::Strided { ptr: a.as_ptr(), outer: k as isize, depth: 1 },
                    Operand::Strided { ptr: b.as_ptr(), outer: 1, depth: n as isize },
                ),
                (Operand::Packed(&pa), Operand::Strided { ptr: bt.as_ptr(), outer: k as isize, depth: 1 }),
            ];
            let mut first: Option<Vec<f32>> = None;
            for (form, (fa, fb)) in forms.into_iter().enumerate() {
                let mut c = vec![f32::NAN; m * n];
                let ep = Epilogue { col_bias: Some(bias.as_ptr()), relu: true, ..Default::default() };
                // SAFETY: operands sized m x k and k x n, c is m x n.
                unsafe { gemm(kind, m, n, k, fa, fb, c.as_mut_ptr(), n, &ep, &pool, &scratch, None) };
                let err = c.iter().zip(&want).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
                assert!(err < 1e-4, "{kind:?} {m}x{n}x{k}: max error {err}");
                // Packed, packed per call or read in place (A's rows on AVX-512): the same
                // multiply-adds in the same order, so the same bits.
                match &first {
                    None => first = Some(c),
                    Some(f) => assert!(
                        f.iter().zip(&c).all(|(x, y)| x.to_bits() == y.to_bits()),
                        "{kind:?} {m}x{n}x{k}: operand form {form} differs from form 0"
                    ),
                }
            }
        }
    }

    fn f16_weights_give_the_bits_of_their_rounded_values_in_f32(kind: KernelKind) {
        // Weights stored in f16 are widened exactly, so a product with them must give the bits
        // of the same product with their f16-rounded values stored in f32: on either side, one
        // depth block or several, tiles swept either way, one thread or split over the pool.
        let pool = Pool::new(2, false).unwrap();
        let scratch = Scratch::new(2);
        let round = |v: &[f32]| v.iter().map(|&x| half::f16::from_f32(x).to_f32()).collect::<Vec<f32>>();
        for &(m, n, k) in &[(5, 7, 3), (13, 33, 257), (37, 70, 700), (500, 96, 300), (64, 16, 512), (1, 240, 120)] {
            let (a, b) = (values(m * k, 1), values(k * n, 2));
            let (ar, br) = (round(&a), round(&b));
            let pair = |x: &[f32], y: &[f32], half: bool| {
                let (mut pa, mut pb) = (Packed::lhs(kind, x, m, k), Packed::rhs(kind, y, k, n));
                if half {
                    pa.store_f16();
                    pb.store_f16();
                    assert!(pa.is_f16() && pb.is_f16() && pa.bytes() * 2 == Packed::lhs(kind, x, m, k).bytes());
                }
                (pa, pb)
            };
            let (pa32, pb32) = pair(&ar, &br, false);
            let (pa16, pb16) = pair(&a, &b, true);
            let run = |fa: Operand<'_>, fb: Operand<'_>| {
                let mut c = vec![f32::NAN; m * n];
                let ep = Epilogue { relu: true, ..Default::default() };
                // SAFETY: operands sized m x k and k x n, c is m x n.
                unsafe { gemm(kind, m, n, k, fa, fb, c.as_mut_ptr(), n, &ep, &pool, &scratch, None) };
                c
            };
            let a_strided = Operand::Strided { ptr: ar.as_ptr(), outer: k as isize, depth: 1 };
            let b_strided = Operand::Strided { ptr: br.as_ptr(), outer: 1, depth: n as isize };
            for (side, want, got) in [
                ("left", run(Operand::Packed(&pa32), b_strided), run(Operand::Packed(&pa16), b_strided)),
                ("right", run(a_strided, Operand::Packed(&pb32)), run(a_strided, Operand::Packed(&pb16))),
            ] {
                assert!(got.iter().all(|v| v.is_finite()), "{kind:?} {m}x{n}x{k} {side}: an output left unwritten");
                assert!(
                    want.iter().zip(&got).all(|(x, y)| x.to_bits() == y.to_bits()),
                    "{kind:?} {m}x{n}x{k}: f16 weights on the {side} differ from their rounded values in f32"
                );
            }
        }
    }
}
