//! Views: Identity and Reshape are no step; their output is another name (and shape) for their
//! input's values, at the same arena location.
//!
//! It must never copy; a reshape that changes the number of values is refused at load.

use super::fuse::Fusion;
use super::lowering::{Builder, Node, PlanError};

/// Lowers an Identity or a Reshape into an alias of its input.
pub(crate) fn lower(b: &mut Builder, _fusion: &mut Fusion<'_>, n: &Node<'_>) -> Result<(), PlanError> {
    if n.op() == "Identity" {
        n.need(1)?;
        b.alias(n.ins[0], &n.out0, n.shape(b, 0));
        return Ok(());
    }
    n.need(2)?;
    let src = n.shape(b, 0);
    let target = n.ints(b, 1)?;
    let total: usize = src.iter().product();
    let mut out: Vec<usize> = Vec::with_capacity(target.len());
    let mut infer = None;
    for (i, &d) in target.iter().enumerate() {
        match d {
            0 => out.push(*src.get(i).ok_or_else(|| n.err("0 in shape beyond the input's rank".into()))?),
            -1 => {
                infer = Some(i);
                out.push(1);
            }
            d if d > 0 => out.push(d as usize),
            d => return Err(n.err(format!("invalid extent {d} in shape"))),
        }
    }
    if let Some(i) = infer {
        let known: usize = out.iter().product();
        if known == 0 || !total.is_multiple_of(known) {
            return Err(n.err(format!("cannot infer -1 reshaping {src:?} to {target:?}")));
        }
        out[i] = total / known;
    }
    if out.iter().product::<usize>() != total {
        return Err(n.err(format!("cannot reshape {src:?} ({total} values) to {out:?}")));
    }
    b.alias(n.ins[0], &n.out0, out);
    Ok(())
}
