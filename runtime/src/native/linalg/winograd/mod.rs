//! 3x3 stride-1 convolutions by Winograd's F(2x2, 3x3): each 2x2 block of outputs from a 4x4
//! input tile with 16 products per (output, input) channel pair instead of 36, i.e. 2.25x fewer
//! multiply-adds than im2col; or, for images of at least 64 tiles of 4x4 in a plan whose products
//! here are f32, by F(4x4, 3x3) (`f4`: 36 products for 16 outputs, 4x fewer).
//! The image is transformed into one matrix per tile position (channels x tiles, written in the
//! product's panel layout), multiplied by the transformed weight matrices packed at load, and
//! transformed back with bias, shortcut and ReLU. In a plan loaded with
//! [`WeightPrecision::Int8Winograd`] the 16 products are int8 ones ([`crate::native::linalg::int8`]):
//! each position's weights quantized per output channel, its transformed input per tile.
//!
//! Why not F(4x4) everywhere: its 36 transformed weight matrices are 2.25x F(2x2)'s 16, which on
//! a small image (ResNet's 16x16 and 8x8 stages, 512 channels) are streamed for a few tiles each
//! and cost more than the products they save; its transforms round about six times more (still
//! within the plan's 1e-4); and its range is too wide for int8 products.
//!
//! It must never allocate or read outside the buffers the planner sized
//! ([`Winograd::transformed_len`], [`Winograd::products_len`]).

// The transforms index tile rows, columns and lanes by the same counters; iterator forms would hide
// the 4x4 structure of B^T d B.
#![allow(clippy::needless_range_loop)]

mod f2;
mod f4;
mod layout;
#[cfg(target_arch = "x86_64")]
mod x86;

pub(crate) use layout::{Layout, PositionWeights, Winograd};

use super::int8::QuantizedWeights;
use super::isa::{KernelKind, multiversion};
use super::panel::{Packed, WeightPrecision};

impl Winograd {
    /// Transforms `weights` (cout, cin, 3, 3) for inputs of `h x w` by F(`out_tile` x
    /// `out_tile`, 3x3); f64 inside, so the transformed weights carry no more than f32 rounding.
    /// `precision` Int8Winograd quantizes them (F(2x2) only; F16 is applied later, to every
    /// packed weight of the plan alike).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        kind: KernelKind,
        precision: WeightPrecision,
        out_tile: usize,
        weights: &[f32],
        cout: usize,
        cin: usize,
        h: usize,
        w: usize,
    ) -> Self {
        assert!(
            out_tile == 2 || (out_tile == 4 && precision != WeightPrecision::Int8Winograd),
            "F({out_tile}) at {precision}"
        );
        let positions = (out_tile + 2) * (out_tile + 2);
        let mut u = vec![vec![0.0f32; cout * cin]; positions];
        for o in 0..cout {
            for i in 0..cin {
                let g = &weights[(o * cin + i) * 9..(o * cin + i) * 9 + 9];
                let mut put = |p: usize, v: f64| u[p][o * cin + i] = v as f32;
                if out_tile == 4 {
                    f4::transform_weights(g).into_iter().enumerate().for_each(|(p, v)| put(p, v));
                } else {
                    f2::transform_weights(g).into_iter().enumerate().for_each(|(p, v)| put(p, v));
                }
            }
        }
        let weights = match precision {
            WeightPrecision::Int8Winograd => {
                PositionWeights::Int8(u.iter().map(|m| QuantizedWeights::new(m, cout, cin)).collect())
            }
            WeightPrecision::F32 | WeightPrecision::F16 | WeightPrecision::Int8 => {
                PositionWeights::F32(u.iter().map(|m| Packed::lhs(kind, m, cout, cin)).collect())
            }
        };
        let mut conv = Self { cin, cout, h, w, out_tile, weights, block: 0, nr: kind.nr(), kind };
        conv.block = conv.tiles();
        conv
    }

    /// `B^T d B` of tiles `tiles` (within one block) of input channels `channels` of one image
    /// `x (cin, h, w)`, into `v`: position p's matrix at `p * transformed_stride(nr)`, with the
    /// block's tiles as columns, laid out as `layout` says (rows at the stride of [`Self::nr`]).
    ///
    /// # Safety
    /// `x` holds `cin * h * w` values, `v` [`Self::transformed_len`] (of `layout`'s `nr`, or of
    /// [`Self::nr`] for rows); tasks on disjoint channel ranges write disjoint rows.
    pub(crate) unsafe fn transform_input(
        &self,
        x: *const f32,
        v: *mut f32,
        channels: std::ops::Range<usize>,
        tiles: std::ops::Range<usize>,
        layout: Layout,
    ) {
        // SAFETY: forwarded.
        unsafe { input_transform(self.kind, self, x, v, channels, tiles, layout) }
    }

    /// See [`Self::transform_input`]: F(4x4) or F(2x2), by the output tile.
    #[inline(always)]
    unsafe fn transform_input_body(
        &self,
        x: *const f32,
        v: *mut f32,
        channels: std::ops::Range<usize>,
        tiles: std::ops::Range<usize>,
        layout: Layout,
    ) {
        if self.out_tile == 4 {
            // Only f32 products take F(4x4) (`new`), and they read panels.
            if let Layout::Panels(nr) = layout {
                // SAFETY: forwarded.
                unsafe { f4::transform_input(self, x, v, channels, tiles, nr) };
            }
            return;
        }
        // SAFETY: forwarded.
        unsafe { f2::transform_input(self, x, v, channels, tiles, layout) }
    }

    /// `A^T m A` of tiles `tiles` (within one block) of output channels `channels` from the
    /// block's products `m`, plus the bias and the shortcut, then ReLU, into `out (cout, h, w)`.
    ///
    /// # Safety
    /// `m` holds [`Self::products_len`] values, `out` and `residual` `cout * h * w`, `bias`
    /// `cout`; tasks on disjoint channel ranges write disjoint planes.
    #[allow(clippy::too_many_arguments)]
    pub(crate) unsafe fn transform_output(
        &self,
        m: *const f32,
        out: *mut f32,
        channels: std::ops::Range<usize>,
        tiles: std::ops::Range<usize>,
        bias: Option<*const f32>,
        residual: Option<*const f32>,
        relu: bool,
    ) {
        // SAFETY: forwarded.
        unsafe { output_transform(self.kind, self, m, out, channels, tiles, bias, residual, relu) }
    }

    /// See [`Self::transform_output`]: F(4x4) or F(2x2), by the output tile.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    unsafe fn transform_output_body(
        &self,
        m: *const f32,
        out: *mut f32,
        channels: std::ops::Range<usize>,
        tiles: std::ops::Range<usize>,
        bias: Option<*const f32>,
        residual: Option<*const f32>,
        relu: bool,
    ) {
        // SAFETY: forwarded.
        unsafe {
            if self.out_tile == 4 {
                f4::transform_output(self, m, out, channels, tiles, bias, residual, relu)
            } else {
                f2::transform_output(self, m, out, channels, tiles, bias, residual, relu)
            }
        }
    }
}

multiversion! {
    /// [`Winograd::transform_input_body`] compiled for `kind`'s lanes: same operations, same bits.
    ///
    /// # Safety
    /// As [`Winograd::transform_input`].
    unsafe fn input_transform(
        conv: &Winograd,
        x: *const f32,
        v: *mut f32,
        channels: std::ops::Range<usize>,
        tiles: std::ops::Range<usize>,
        layout: Layout,
    ) {
        avx512 => Winograd::transform_input_body,
        avx2 => Winograd::transform_input_body,
        other => Winograd::transform_input_body,
    }
}

multiversion! {
    /// [`Winograd::transform_output_body`] compiled for `kind`'s lanes: same operations, same bits.
    ///
    /// # Safety
    /// As [`Winograd::transform_output`].
    unsafe fn output_transform(
        conv: &Winograd,
        m: *const f32,
        out: *mut f32,
        channels: std::ops::Range<usize>,
        tiles: std::ops::Range<usize>,
        bias: Option<*const f32>,
        residual: Option<*const f32>,
        relu: bool,
    ) {
        avx512 => Winograd::transform_output_body,
        avx2 => Winograd::transform_output_body,
        other => Winograd::transform_output_body,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::native::linalg::gemm::{Epilogue, Operand, Scratch, gemm};
    use crate::native::linalg::int8;
    use crate::native::linalg::isa::{kernel_tests, run_or_report};
    use crate::native::linalg::pool::Pool;
    use crate::native::linalg::test_values::values;
    use f2::POSITIONS;
    use layout::{MAX_LANES, gather};
    #[cfg(target_arch = "x86_64")]
    use x86::gather_avx512;

    kernel_tests!(matches_a_direct_convolution_with_bias_shortcut_and_relu);

    fn matches_a_direct_convolution_with_bias_shortcut_and_relu(kind: KernelKind) {
        let pool = Pool::new(1, false).unwrap();
        let scratch = Scratch::new(1);
        // Odd and even sizes (partial tiles), depth in one block and over two (`panel::KC_ONE`),
        // channels not a panel multiple; each as one block and in blocks of one panel of tiles
        // (the last partial); by F(2x2) and F(4x4).
        let sizes = [(8, 5, 7, 9), (300, 13, 4, 4), (420, 7, 3, 5), (16, 40, 11, 6), (9, 3, 1, 1), (4, 6, 23, 30)];
        for (&(cin, cout, h, w), out_tile) in sizes.iter().flat_map(|s| [(s, 2), (s, 4)]) {
            for blocked in [false, true] {
                let (x, wt, bias, res) =
                    (values(cin * h * w, 1), values(cout * cin * 9, 2), values(cout, 3), values(cout * h * w, 4));
                let mut conv = Winograd::new(kind, WeightPrecision::F32, out_tile, &wt, cout, cin, h, w);
                conv.narrow_for(kind);
                let nr = conv.nr;
                if blocked {
                    conv.block = nr;
                }
                let mut v = vec![f32::NAN; conv.transformed_len(nr)];
                let mut m = vec![f32::NAN; conv.products_len()];
                let mut out = vec![f32::NAN; cout * h * w];
                for b in 0..conv.blocks() {
                    let tiles = conv.block_tiles(b);
                    // SAFETY: buffers sized by the methods above.
                    unsafe {
                        conv.transform_input(x.as_ptr(), v.as_mut_ptr(), 0..cin / 2, tiles.clone(), Layout::Panels(nr));
                        conv.transform_input(
                            x.as_ptr(),
                            v.as_mut_ptr(),
                            cin / 2..cin,
                            tiles.clone(),
                            Layout::Panels(nr),
                        );
                        let PositionWeights::F32(weights) = &conv.weights else { unreachable!("f32 weights") };
                        for p in 0..conv.positions() {
                            gemm(
                                kind,
                                cout,
                                tiles.len(),
                                cin,
                                Operand::Packed(&weights[p]),
                                Operand::Panels {
                                    ptr: v.as_ptr().add(p * conv.transformed_stride(nr)),
                                    rows: tiles.len(),
                                    k: cin,
                                    nr,
                                },
                                m.as_mut_ptr().add(p * conv.products_stride()),
                                tiles.len(),
                                &Epilogue::default(),
                                &pool,
                                &scratch,
                                None,
                            );
                        }
                        conv.transform_output(
                            m.as_ptr(),
                            out.as_mut_ptr(),
                            0..cout,
                            tiles,
                            Some(bias.as_ptr()),
                            Some(res.as_ptr()),
                            true,
                        );
                    }
                }
                let want = direct(&x, &wt, &bias, &res, cin, cout, h, w);
                for (i, (&got, &want)) in out.iter().zip(&want).enumerate() {
                    let (want, got) = (want.max(0.0), f64::from(got));
                    assert!(
                        (got - want).abs() <= 2e-5 * (1.0 + want.abs()) * (cin as f64).sqrt(),
                        "{kind:?} F({out_tile}) blocked {blocked} cin {cin} cout {cout} {h}x{w}: output {i} {got} vs {want}"
                    );
                }
            }
        }
    }

    kernel_tests!(int8_products_stay_within_the_quantization_error_and_agree_across_kinds);

    /// The int8 plan's Winograd convolution: the transformed input quantized per tile and
    /// position, the transformed weights per output channel and position. Its error against the
    /// exact convolution is the quantization's (a few per cent of the outputs' spread for these
    /// uniform values, whose transformed range is wide against their spread), and since the
    /// transforms and the integer sums are the same on every kind, so are its bits.
    fn int8_products_stay_within_the_quantization_error_and_agree_across_kinds(kind: KernelKind) {
        let scratch = Scratch::new(1);
        for &(cin, cout, h, w) in &[(8, 5, 7, 9), (300, 13, 4, 4), (16, 40, 11, 6), (64, 6, 23, 30)] {
            for blocked in [false, true] {
                let (x, wt, bias, res) =
                    (values(cin * h * w, 1), values(cout * cin * 9, 2), values(cout, 3), values(cout * h * w, 4));
                let run = |kind: KernelKind| {
                    let mut conv = Winograd::new(kind, WeightPrecision::Int8Winograd, 2, &wt, cout, cin, h, w);
                    assert_eq!(conv.layout(), Layout::Rows);
                    if blocked {
                        conv.block = 32;
                    }
                    let PositionWeights::Int8(weights) = &conv.weights else { unreachable!("int8 weights") };
                    let mut v = vec![f32::NAN; conv.transformed_len(conv.nr)];
                    let mut m = vec![f32::NAN; conv.products_len()];
                    let mut out = vec![f32::NAN; cout * h * w];
                    for b in 0..conv.blocks() {
                        let tiles = conv.block_tiles(b);
                        // SAFETY: buffers sized by the methods above; the scratch holds an int8
                        // block of `cin` channels.
                        unsafe {
                            conv.transform_input(x.as_ptr(), v.as_mut_ptr(), 0..cin / 2, tiles.clone(), Layout::Rows);
                            conv.transform_input(x.as_ptr(), v.as_mut_ptr(), cin / 2..cin, tiles.clone(), Layout::Rows);
                            for (p, wp) in weights.iter().enumerate() {
                                int8::conv1x1_on_thread(
                                    kind,
                                    wp,
                                    v.as_ptr().add(p * conv.transformed_stride(conv.nr)),
                                    tiles.len(),
                                    m.as_mut_ptr().add(p * conv.products_stride()),
                                    &int8::Epilogue::NONE,
                                    scratch.int8_block(0),
                                );
                            }
                            conv.transform_output(
                                m.as_ptr(),
                                out.as_mut_ptr(),
                                0..cout,
                                tiles,
                                Some(bias.as_ptr()),
                                Some(res.as_ptr()),
                                false,
                            );
                        }
                    }
                    out
                };
                let got = run(kind);
                let want = direct(&x, &wt, &bias, &res, cin, cout, h, w);
                let rms = |v: &mut dyn Iterator<Item = f64>| {
                    let (s, n) = v.fold((0.0, 0.0), |(s, n), e| (s + e * e, n + 1.0));
                    (s / n).sqrt()
                };
                let spread = rms(&mut want.iter().copied());
                let err = rms(&mut got.iter().zip(&want).map(|(&g, &w)| f64::from(g) - w));
                let worst = got.iter().zip(&want).map(|(&g, &w)| (f64::from(g) - w).abs()).fold(0.0, f64::max);
                let what = format!("{kind:?} blocked {blocked} cin {cin} cout {cout} {h}x{w}");
                assert!(err <= 0.04 * spread, "{what}: rms error {err} against rms {spread}");
                assert!(worst <= 0.15 * spread, "{what}: worst error {worst} against rms {spread}");
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&got), bits(&run(KernelKind::Portable)), "{what}: bits differ from portable");
            }
        }
    }

    /// The convolution of `x (cin, h, w)` by `wt (cout, cin, 3, 3)`, padding 1, plus `bias` and
    /// the shortcut `res`, in f64.
    #[allow(clippy::too_many_arguments)]
    fn direct(
        x: &[f32],
        wt: &[f32],
        bias: &[f32],
        res: &[f32],
        cin: usize,
        cout: usize,
        h: usize,
        w: usize,
    ) -> Vec<f64> {
        let mut out = vec![0.0; cout * h * w];
        for o in 0..cout {
            for y in 0..h {
                for xx in 0..w {
                    let mut want = f64::from(bias[o]) + f64::from(res[(o * h + y) * w + xx]);
                    for i in 0..cin {
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (sy, sx) = (y as isize + ky as isize - 1, xx as isize + kx as isize - 1);
                                if sy < 0 || sx < 0 || sy >= h as isize || sx >= w as isize {
                                    continue;
                                }
                                want += f64::from(wt[((o * cin + i) * 3 + ky) * 3 + kx])
                                    * f64::from(x[(i * h + sy as usize) * w + sx as usize]);
                            }
                        }
                    }
                    out[(o * h + y) * w + xx] = want;
                }
            }
        }
        out
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx512_gather_moves_the_same_values_as_the_lane_by_lane_one() {
        run_or_report(KernelKind::Avx512, |_| {
            // Images narrower and wider than a panel, odd sizes (a partial last tile column), runs
            // that start mid tile row and wrap onto the next ones, up to the last tile.
            for &(h, w) in &[(1, 1), (3, 5), (8, 8), (7, 9), (16, 16), (23, 30), (64, 64), (5, 70)] {
                let plane = values(h * w, 7);
                let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
                let tiles = th * tw;
                for first in [0, 1, tw.saturating_sub(1), tw, tiles / 2, tiles - 1] {
                    for count in [1, 2, 15, 16, 17, 31, 32] {
                        let count = count.min(tiles - first);
                        let (mut want, mut got) = ([[[f32::NAN; MAX_LANES]; 4]; 4], [[[f32::NAN; MAX_LANES]; 4]; 4]);
                        for d in [&mut want, &mut got] {
                            d.iter_mut().flatten().flatten().for_each(|v| *v = 0.0);
                        }
                        let (mut ty, mut tx) = (first / tw, first % tw);
                        gather(&plane, h, w, tw, (&mut ty, &mut tx), count, &mut want);
                        // SAFETY: `run_or_report` runs this only where AVX-512 was detected; count <= MAX_LANES.
                        unsafe { gather_avx512(&plane, h, w, tw, (first / tw, first % tw), count, &mut got) };
                        let bits = |d: &[[[f32; MAX_LANES]; 4]; 4]| {
                            d.iter().flatten().flatten().map(|v| v.to_bits()).collect::<Vec<_>>()
                        };
                        assert_eq!(bits(&want), bits(&got), "{h}x{w} from tile {first}, {count} tiles");
                    }
                }
            }
        });
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx512_output_transform_gives_the_same_bits_as_the_lane_by_lane_one() {
        run_or_report(KernelKind::Avx512, |_| {
            for &(cout, h, w) in &[(3, 1, 1), (2, 7, 9), (4, 8, 8), (2, 23, 30), (1, 64, 64), (2, 5, 70)] {
                let fast =
                    Winograd::new(KernelKind::Avx512, WeightPrecision::F32, 2, &values(cout * 9, 1), cout, 1, h, w);
                let mut slow =
                    Winograd::new(KernelKind::Avx512, WeightPrecision::F32, 2, &values(cout * 9, 1), cout, 1, h, w);
                slow.kind = KernelKind::Portable;
                let (bias, res) = (values(cout, 2), values(cout * h * w, 3));
                let tiles = fast.tiles();
                // One block of all tiles (and an empty one), or blocks that split a tile row.
                for blocks in [vec![0..tiles, tiles..tiles], vec![0..tiles / 3, tiles / 3..tiles]] {
                    for (residual, relu) in [(None, false), (Some(res.as_ptr()), true)] {
                        let (mut want, mut got) = (vec![f32::NAN; cout * h * w], vec![f32::NAN; cout * h * w]);
                        // Products laid out for blocks of all tiles (the stride); each block reads the
                        // first rows of them, as a block of the plan reads its own.
                        let m = values(POSITIONS * fast.products_stride(), 4);
                        for block in &blocks {
                            // SAFETY: m holds a block's products, the planes cout x h x w.
                            unsafe {
                                slow.transform_output_body(
                                    m.as_ptr(),
                                    want.as_mut_ptr(),
                                    0..cout,
                                    block.clone(),
                                    Some(bias.as_ptr()),
                                    residual,
                                    relu,
                                );
                                fast.transform_output_body(
                                    m.as_ptr(),
                                    got.as_mut_ptr(),
                                    0..cout,
                                    block.clone(),
                                    Some(bias.as_ptr()),
                                    residual,
                                    relu,
                                );
                            }
                        }
                        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                        assert_eq!(bits(&want), bits(&got), "{cout} x {h}x{w}, blocks {blocks:?}");
                    }
                }
            }
        });
    }
}
