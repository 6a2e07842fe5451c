//! Convolutions (2-D, one group, no dilation): as a product of the weights packed at load by the
//! image's im2col columns, each task unfolding its own block into its packing buffer (implicit
//! GEMM; no im2col matrix exists); 1x1 stride-1 convolutions straight from the image; 3x3
//! stride-1 convolutions of enough channels by Winograd (`super::winograd`, its products in int8
//! when the plan's weights are int8-winograd); 1x1 ones in int8 when the plan's weights are either
//! int8 precision (`super::conv_int8`). A bias, the ResNet shortcut Add and a ReLU that follow are
//! folded into the step.
//!
//! It must never allocate; grouped, dilated and auto-padded convolutions are refused at load.

use super::Loc;
use super::conv_int8::ConvInt8;
use super::fuse::{Fusion, Open};
use super::lowering::{Builder, Node, PlanError};
use super::winograd::WinogradConv;
use super::{Ctx, Folded, Op, OutOfRange, Step};
use crate::native::linalg::gemm::{Epilogue, Operand, Scratch, gemm};
use crate::native::linalg::int8::QuantizedWeights;
use crate::native::linalg::panel::{ConvShape, Packed, WeightPrecision};
use crate::native::linalg::winograd::Winograd;

/// A convolution by packed weights over `batch` images.
#[derive(Debug)]
pub(crate) struct Conv {
    shape: ConvShape,
    batch: usize,
    cout: usize,
    weights: Packed,
    /// Its bias, and what later nodes folded in: the ResNet block's shortcut (a same-shape value
    /// added before the ReLU), the ReLU.
    fold: Folded,
    x: Loc,
    out: Loc,
    /// A 1x1 stride-1 unpadded convolution: the image is the product's right operand as is.
    direct: bool,
}

pub(crate) fn lower(b: &mut Builder, fusion: &mut Fusion<'_>, n: &Node<'_>) -> Result<(), PlanError> {
    lower_conv(b, fusion, n).map_err(|e| n.err(e))
}

/// Below this many input channels a 3x3 convolution stays on im2col: the 16 Winograd products
/// are then too shallow (depth = channels) to pay for writing and reading them (measured on the
/// CLIP stem: 32 -> 64 channels at 128x128 took 10.3 ms by Winograd, 5.4 ms by im2col).
const WINOGRAD_MIN_CHANNELS: usize = 64;

fn lower_conv(b: &mut Builder, fusion: &mut Fusion<'_>, node: &Node<'_>) -> Result<(), String> {
    let (ins, out0) = (&node.ins[..], node.out0.as_str());
    if ins.len() < 2 {
        return Err("needs input and weights".into());
    }
    let xs = b.values[ins[0]].shape.clone();
    let ws = b.values[ins[1]].shape.clone();
    if xs.len() != 4 || ws.len() != 4 {
        return Err(format!("2-D convolution only, input {xs:?} weights {ws:?}"));
    }
    if node.attr_i("group", 1) != 1 {
        return Err("grouped convolution is not planned".into());
    }
    if node.attr_ints("dilations").is_some_and(|d| d.iter().any(|&x| x != 1)) {
        return Err("dilated convolution is not planned".into());
    }
    if node.attr("auto_pad").is_some_and(|a| !a.s.is_empty() && a.s != b"NOTSET") {
        return Err("auto_pad is not planned: export explicit pads".into());
    }
    let weights = b.const_f32(ins[1]).ok_or("weights must be a constant")?.to_vec();
    let (cout, cin, kh, kw) = (ws[0], ws[1], ws[2], ws[3]);
    if xs[1] != cin {
        return Err(format!("input has {} channels, weights expect {cin}", xs[1]));
    }
    let st = node.attr_ints("strides").unwrap_or(vec![1, 1]);
    let pads = node.attr_ints("pads").unwrap_or(vec![0, 0, 0, 0]);
    if st.len() != 2 || pads.len() != 4 || st.iter().any(|&s| s < 1) || pads.iter().any(|&p| p < 0) {
        return Err(format!("strides {st:?} pads {pads:?}"));
    }
    let (h, w) = (xs[2], xs[3]);
    let (ph, pw) = (h + pads[0] as usize + pads[2] as usize, w + pads[1] as usize + pads[3] as usize);
    if ph < kh || pw < kw {
        return Err(format!("kernel {kh}x{kw} larger than the padded input {ph}x{pw}"));
    }
    let (ho, wo) = ((ph - kh) / st[0] as usize + 1, (pw - kw) / st[1] as usize + 1);
    let shape = ConvShape {
        cin,
        h,
        w,
        k: [kh, kw],
        stride: [st[0] as usize, st[1] as usize],
        pad: [pads[0] as usize, pads[1] as usize],
        ho,
        wo,
    };
    let bias = match ins.get(2) {
        Some(&v) if b.const_f32(v).is_some_and(|c| c.len() == cout) => Some(v),
        Some(_) => return Err("bias must be a constant of one value per output channel".into()),
        None => None,
    };
    let batch = xs[0];
    if kh == 3 && kw == 3 && shape.stride == [1, 1] && pads.iter().all(|&p| p == 1) && cin >= WINOGRAD_MIN_CHANNELS {
        // Int8 products quantize a block of the transformed input into the threads' int8 buffers.
        let precision = match b.weights {
            WeightPrecision::Int8Winograd if QuantizedWeights::scratch_len(cin) > Scratch::INT8_LEN => {
                WeightPrecision::F32
            }
            p => p,
        };
        let out_tile = Winograd::out_tile_for(precision, h, w);
        let mut conv = Winograd::new(b.kind, precision, out_tile, &weights, cout, cin, h, w);
        conv.narrow_for(b.kind);
        conv.plan_blocks(b.threads, conv.nr);
        // Blocked, every pool thread works in its own block of the buffers.
        let copies = if conv.blocked() { b.threads } else { 1 };
        let id = b.add(out0, vec![batch, cout, ho, wo], false);
        let transformed = b.temp(copies * conv.transformed_len(conv.nr));
        let products = b.temp(copies * conv.products_len());
        let x = ins[0];
        let step = Step::Winograd(WinogradConv {
            conv,
            batch,
            fold: Folded { bias: bias.map(Loc::Value), ..Folded::default() },
            x: Loc::Value(x),
            out: Loc::Value(id),
            transformed: Loc::Value(transformed),
            products: Loc::Value(products),
        });
        let ins = [x].into_iter().chain(bias).collect();
        let s = b.push(fusion, node.name(), ins, vec![id], vec![transformed, products], step);
        fusion.open.insert(id, Open { step: s, conv: true, takes_residual: true });
        return Ok(());
    }
    let direct = kh == 1 && kw == 1 && shape.stride == [1, 1] && pads.iter().all(|&p| p == 0);
    let id = b.add(out0, vec![batch, cout, ho, wo], false);
    let x = ins[0];
    if direct && b.weights.is_int8() && QuantizedWeights::scratch_len(cin) <= Scratch::INT8_LEN {
        let step = Step::ConvInt8(ConvInt8 {
            batch,
            hw: h * w,
            weights: QuantizedWeights::new(&weights, cout, cin),
            fold: Folded { bias: bias.map(Loc::Value), ..Folded::default() },
            x: Loc::Value(x),
            out: Loc::Value(id),
        });
        let ins = [x].into_iter().chain(bias).collect();
        let s = b.push(fusion, node.name(), ins, vec![id], vec![], step);
        fusion.open.insert(id, Open { step: s, conv: true, takes_residual: true });
        return Ok(());
    }
    let packed = Packed::lhs(b.kind, &weights, cout, cin * kh * kw);
    let step = Step::Conv(Conv {
        shape,
        batch,
        cout,
        weights: packed,
        fold: Folded { bias: bias.map(Loc::Value), ..Folded::default() },
        x: Loc::Value(x),
        out: Loc::Value(id),
        direct,
    });
    let ins = [x].into_iter().chain(bias).collect();
    let s = b.push(fusion, node.name(), ins, vec![id], vec![], step);
    fusion.open.insert(id, Open { step: s, conv: true, takes_residual: true });
    Ok(())
}

impl Op for Conv {
    const KIND: &'static str = "conv";

    fn macs(&self) -> u64 {
        let Self { shape, batch, cout, .. } = self;
        (batch * cout * shape.cin * shape.k[0] * shape.k[1] * shape.ho * shape.wo) as u64
    }

    unsafe fn run(&self, cx: &Ctx<'_>) -> Result<(), OutOfRange> {
        let Self { shape, batch, cout, weights, fold: Folded { bias, relu, residual }, x, out, direct } = self;
        let (th, batch, cout, relu, direct) = (cx.th, *batch, *cout, *relu, *direct);
        let (bias, residual) = (bias.map(|l| cx.r(l)), residual.map(|l| cx.r(l)));
        let (x, out) = (cx.r(*x), cx.w(*out));
        let hw = shape.h * shape.w;
        let howo = shape.ho * shape.wo;
        let k = shape.cin * shape.k[0] * shape.k[1];
        for i in 0..batch {
            // SAFETY: image i of the planned batch.
            unsafe {
                let xi = x.add(i * shape.cin * hw);
                let ep = Epilogue {
                    row_bias: bias,
                    residual: residual.map(|p| (p.add(i * cout * howo), howo)),
                    relu,
                    ..Default::default()
                };
                gemm(
                    th.kind,
                    cout,
                    howo,
                    k,
                    Operand::Packed(weights),
                    if direct {
                        Operand::Strided { ptr: xi, outer: 1, depth: howo as isize }
                    } else {
                        Operand::Im2col { x: xi, shape }
                    },
                    out.add(i * cout * howo),
                    howo,
                    &ep,
                    &th.pool,
                    &th.scratch,
                    None,
                );
            }
        }
        Ok(())
    }

    fn locs(&mut self, f: &mut dyn FnMut(&mut Loc)) {
        let Self { shape: _, batch: _, cout: _, weights: _, fold, x, out, direct: _ } = self;
        f(x);
        f(out);
        fold.locs(f);
    }

    fn folded(&self) -> Option<&Folded> {
        Some(&self.fold)
    }

    fn folded_mut(&mut self) -> Option<&mut Folded> {
        Some(&mut self.fold)
    }

    fn weights(&mut self, f: &mut dyn FnMut(&mut Packed)) {
        f(&mut self.weights);
    }
}
