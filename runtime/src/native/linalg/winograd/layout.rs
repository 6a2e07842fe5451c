//! What a planned Winograd convolution is ([`Winograd`]) and how its buffers are laid out: tiles,
//! positions, blocks of tiles, the strides and lengths of the transformed input and the products,
//! and the gather of input tiles both transforms start from ([`gather`]).
//!
//! What it is for: one definition of the sizes the planner allocates and the transforms index.
//! What it must never do: transform anything (the transforms are in `f2`, `f4` and `x86`, the
//! construction and the dispatch between them in the parent), or gather outside the image.

use crate::native::linalg::int8::QuantizedWeights;
use crate::native::linalg::isa::KernelKind;
use crate::native::linalg::panel::{Packed, WeightPrecision};

/// F(4x4) pays off from this many 4x4 tiles (a 32x32 image) on: below, its weights outweigh it.
const F4_MIN_TILES: usize = 64;
/// The widest panel of any kernel (AVX-512's 32 columns).
pub(crate) const MAX_LANES: usize = 32;
/// One cache line, in floats.
const SKEW: usize = 16;

/// One planned Winograd convolution (padding 1 on every side, so the output is `h x w`).
#[derive(Debug)]
pub(crate) struct Winograd {
    pub(crate) cin: usize,
    pub(crate) cout: usize,
    pub(crate) h: usize,
    pub(crate) w: usize,
    /// Outputs per tile side: 2 for F(2x2, 3x3), 4 for F(4x4, 3x3).
    pub(crate) out_tile: usize,
    /// `G g G^T` for each tile position, (cout x cin).
    pub(crate) weights: PositionWeights,
    /// Tiles per block: every tile at once (three passes over the image, each on the whole
    /// pool), or blocks small enough that one block's transformed input and products stay in L2,
    /// each block done start to end by one thread (see [`Self::plan_blocks`]).
    pub(crate) block: usize,
    /// Width of the panels the input transform writes and the products read: the kernel's NR,
    /// or 16 on AVX-512 for images of at most 16 tiles ([`Self::narrow_for`]).
    pub(crate) nr: usize,
    /// The instruction set the transforms are compiled for (they are vectorised over lanes).
    pub(super) kind: KernelKind,
}

/// The transformed weight matrices (one per tile position), as the products read them.
#[derive(Debug)]
pub(crate) enum PositionWeights {
    /// Packed as the f32 product's left operand.
    F32(Vec<Packed>),
    /// Quantized per output channel; the transformed input is then written as rows
    /// ([`Layout::Rows`]) and quantized per tile by each product.
    Int8(Vec<QuantizedWeights>),
}

/// How the input transform lays out each position's matrix of channels x tiles.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Layout {
    /// The f32 product's panels of this many tiles.
    Panels(usize),
    /// One row of the block's tiles per input channel (what an int8 product quantizes).
    Rows,
}

impl Winograd {
    /// The output tile for an `h x w` image at `precision`: 4 where F(4x4) pays off and its
    /// products are f32, else 2.
    pub(crate) fn out_tile_for(precision: WeightPrecision, h: usize, w: usize) -> usize {
        let f32_products = matches!(precision, WeightPrecision::F32 | WeightPrecision::F16 | WeightPrecision::Int8);
        if f32_products && h.div_ceil(4) * w.div_ceil(4) >= F4_MIN_TILES { 4 } else { 2 }
    }

    /// Chooses blocks of tiles for `threads`: when the image has enough tiles for at least two
    /// blocks per thread, blocks of about 512 KB of transformed input (whole panels of `nr`), so
    /// that input, products and the weights of a position stay in a 2 MB L2 together (1 MB
    /// blocks left layer1 and layer2.0 of the CLIP trunk 25% slower);
    /// otherwise one block of all tiles (a small image: the products then split across the pool
    /// by position instead).
    pub(crate) fn plan_blocks(&mut self, threads: usize, nr: usize) {
        let tiles = self.tiles();
        let budget = (1 << 17) / (self.positions() * self.cin.max(self.cout));
        let block = (budget / nr).max(1) * nr;
        self.block = if threads > 1 && tiles >= 2 * threads * block { block } else { tiles };
    }

    /// Products on 16-wide panels when the whole image is at most 16 tiles and the kernel has
    /// them: ResNet's last 8x8 images have 16, which left half of every 32-wide panel padding.
    pub(crate) fn narrow_for(&mut self, kind: KernelKind) {
        if kind == KernelKind::Avx512 && self.tiles() <= 16 {
            self.nr = 16;
        }
    }

    pub(crate) fn tiles(&self) -> usize {
        self.h.div_ceil(self.out_tile) * self.w.div_ceil(self.out_tile)
    }

    /// Tile positions: 16 for F(2x2), 36 for F(4x4).
    pub(crate) fn positions(&self) -> usize {
        (self.out_tile + 2) * (self.out_tile + 2)
    }

    /// Blocks of [`Self::block`] tiles.
    pub(crate) fn blocks(&self) -> usize {
        self.tiles().div_ceil(self.block)
    }

    /// Whether each block runs on one thread (more than one block).
    pub(crate) fn blocked(&self) -> bool {
        self.blocks() > 1
    }

    /// Floats from one position's transformed input to the next (panels of `nr` tiles of one
    /// block). The positions are read and written side by side; one cache line of skew keeps
    /// them out of the same cache sets when a matrix's size is a power of two (128 x 1024 here,
    /// which cost layer2.0's convolution 2x).
    pub(crate) fn transformed_stride(&self, nr: usize) -> usize {
        self.cin * self.block.div_ceil(nr) * nr + SKEW
    }

    /// Floats from one position's product to the next (cout x block tiles, skewed likewise).
    pub(crate) fn products_stride(&self) -> usize {
        self.cout * self.block + SKEW
    }

    /// Floats of one block's transformed input (16 panel matrices of channels x tiles).
    pub(crate) fn transformed_len(&self, nr: usize) -> usize {
        self.positions() * self.transformed_stride(nr)
    }

    /// Floats of one block's products (cout x tiles each, one per position).
    pub(crate) fn products_len(&self) -> usize {
        self.positions() * self.products_stride()
    }

    /// The tiles of block `b`.
    pub(crate) fn block_tiles(&self, b: usize) -> std::ops::Range<usize> {
        let t0 = b * self.block;
        t0..(t0 + self.block).min(self.tiles())
    }

    /// The layout the products read: panels of [`Self::nr`] tiles, or rows for int8 products.
    pub(crate) fn layout(&self) -> Layout {
        match self.weights {
            PositionWeights::F32(_) => Layout::Panels(self.nr),
            PositionWeights::Int8(_) => Layout::Rows,
        }
    }
}

/// The `T x T` input tiles of `count` consecutive tiles from tile `(ty, tx)` on (tiles `T - 2`
/// apart: F(2x2)'s 4x4, F(4x4)'s 6x6), lane by lane into `d[row][column][lane]` (zero outside the
/// image), advancing `(ty, tx)` past them.
#[inline(always)]
pub(crate) fn gather<const T: usize>(
    plane: &[f32],
    h: usize,
    w: usize,
    tw: usize,
    (ty, tx): (&mut usize, &mut usize),
    count: usize,
    d: &mut [[[f32; MAX_LANES]; T]; T],
) {
    let step = (T - 2) as isize;
    for l in 0..count {
        let (y0, x0) = (step * *ty as isize - 1, step * *tx as isize - 1);
        for (r, dr) in d.iter_mut().enumerate() {
            let y = y0 + r as isize;
            if y < 0 || y >= h as isize {
                continue;
            }
            let line = &plane[y as usize * w..(y as usize + 1) * w];
            if x0 >= 0 && x0 + T as isize <= w as isize {
                let s = &line[x0 as usize..x0 as usize + T];
                for c in 0..T {
                    dr[c][l] = s[c];
                }
            } else {
                for (c, e) in dr.iter_mut().enumerate() {
                    let xx = x0 + c as isize;
                    e[l] = if xx < 0 || xx >= w as isize { 0.0 } else { line[xx as usize] };
                }
            }
        }
        *tx += 1;
        if *tx == tw {
            *tx = 0;
            *ty += 1;
        }
    }
}
