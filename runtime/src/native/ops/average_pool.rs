//! 2-D average pooling without padding (ResNet-D's downsampling); the 2x2 stride-2 case in a
//! form the compiler vectorises, with the same bits as the general loop.
//!
//! It must never allocate; padding and ceil mode are refused at load.

use super::Loc;
use super::fuse::Fusion;
use super::lowering::{Builder, Node, PlanError};
use super::{Ctx, Op, OutOfRange, Step};
use crate::native::linalg::kernels::outer_part;
use crate::native::linalg::pool::SharedPtrs;

/// Pooling `planes` planes of `h x w` by windows `k` at strides `s` into `ho x wo`.
#[derive(Debug)]
pub(crate) struct AveragePool {
    x: Loc,
    out: Loc,
    planes: usize,
    h: usize,
    w: usize,
    k: [usize; 2],
    s: [usize; 2],
    ho: usize,
    wo: usize,
}

pub(crate) fn lower(b: &mut Builder, fusion: &mut Fusion<'_>, n: &Node<'_>) -> Result<(), PlanError> {
    n.need(1)?;
    let sh = n.shape(b, 0);
    if sh.len() != 4 {
        return Err(n.err(format!("expects NCHW, got {sh:?}")));
    }
    let k = n.attr_ints("kernel_shape").ok_or_else(|| n.err("kernel_shape missing".into()))?;
    let s = n.attr_ints("strides").unwrap_or(vec![1, 1]);
    if n.attr_ints("pads").is_some_and(|p| p.iter().any(|&x| x != 0)) || n.attr_i("ceil_mode", 0) != 0 {
        return Err(n.err("padding and ceil_mode are not planned".into()));
    }
    if k.len() != 2 || s.len() != 2 {
        return Err(n.err("2-D pooling only".into()));
    }
    let (k, st) = ([k[0] as usize, k[1] as usize], [s[0] as usize, s[1] as usize]);
    if k[0] > sh[2] || k[1] > sh[3] || st.contains(&0) {
        return Err(n.err(format!("kernel {k:?} stride {st:?} for input {sh:?}")));
    }
    let (ho, wo) = ((sh[2] - k[0]) / st[0] + 1, (sh[3] - k[1]) / st[1] + 1);
    let (planes, h, w) = (sh[0] * sh[1], sh[2], sh[3]);
    let id = b.add(&n.out0, vec![sh[0], sh[1], ho, wo], false);
    let x = n.ins[0];
    b.push(
        fusion,
        n.name(),
        vec![x],
        vec![id],
        vec![],
        Step::AveragePool(AveragePool { x: Loc::Value(x), out: Loc::Value(id), planes, h, w, k, s: st, ho, wo }),
    );
    Ok(())
}

impl Op for AveragePool {
    const KIND: &'static str = "average_pool";

    fn locs(&mut self, f: &mut dyn FnMut(&mut Loc)) {
        let Self { x, out, planes: _, h: _, w: _, k: _, s: _, ho: _, wo: _ } = self;
        [x, out].into_iter().for_each(f);
    }

    unsafe fn run(&self, cx: &Ctx<'_>) -> Result<(), OutOfRange> {
        let Self { x, out, planes, h, w, k, s, ho, wo } = self;
        let bases = SharedPtrs([cx.r(*x), cx.r(*out)]);
        cx.spread(planes * h * w, &|p, parts| {
            let [x, o] = bases.get();
            let (n, lo) = outer_part(*planes, p, parts);
            // SAFETY: parts pool disjoint planes of the planned operands (the caller's).
            unsafe { average_pool(x.add(lo * h * w), (o as *mut f32).add(lo * ho * wo), n, *h, *w, *k, *s, *ho, *wo) };
        });
        Ok(())
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn average_pool_2x2_equals_the_general_loop_to_the_bit() {
        // Odd sizes: the last row and column of the input are not covered.
        let (planes, h, w) = (3, 9, 11);
        let (ho, wo) = (4, 5);
        let x = crate::native::linalg::test_values::values(planes * h * w, 5);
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
}
