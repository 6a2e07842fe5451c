//! Fusion while a graph is lowered: the products and convolutions a later node may still fold
//! into ([`Open`]), who produced and who reads each value ([`Fusion`]), and the folds themselves
//! (a ReLU, a bias or a residual Add into the epilogue of the step before).
//!
//! What it is for: the edits every op's lowering may ask for, in one place. What it must never do:
//! fold a node whose output has another reader, or a residual not computed before the step runs.

use std::collections::HashMap;

use tract_onnx::pb::{self, NodeProto};

use super::Loc;
use super::graph_index::GraphIndex;
use super::lowering::{Builder, PlanError, root};

/// A product or convolution a later node may still fold into: its step, and what it can take
/// (its epilogue, [`Folded`](super::Folded), is in the step itself).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Open {
    pub(crate) step: usize,
    /// A convolution (a later Add folds in as a residual only), else a product.
    pub(crate) conv: bool,
    /// Whether the step can take a residual (a batched product of strided operands cannot).
    pub(crate) takes_residual: bool,
}

/// Per-builder bookkeeping for fusion: which step produced a value, who reads each value of the
/// graph, and the products and convolutions a later node may still fold into.
pub(crate) struct Fusion<'g> {
    pub(super) produced_at: HashMap<usize, usize>,
    readers: GraphIndex<'g>,
    /// Output value of a fusable product or convolution -> its step.
    pub(crate) open: HashMap<usize, Open>,
}

impl<'g> Fusion<'g> {
    pub(crate) fn new(graph: &'g pb::GraphProto) -> Self {
        Self { produced_at: HashMap::new(), readers: GraphIndex::new(graph), open: HashMap::new() }
    }
}

/// The open fusable product whose output `v` is, when `node` is its only reader.
pub(crate) fn single_reader_open(b: &Builder, fusion: &Fusion<'_>, node: &NodeProto, v: usize) -> Option<Open> {
    let input = node.input.iter().find(|n| b.names.get(*n) == Some(&v))?;
    if fusion.readers.reads(input) != 1 {
        return None;
    }
    fusion.open.get(&v).copied()
}

/// Folds a ReLU of `v`, the output of open step `open`, into that step: its output then
/// becomes `name`, a view of `v`.
pub(crate) fn fold_relu(b: &mut Builder, fusion: &mut Fusion<'_>, open: Open, v: usize, name: &str) {
    if let Some(f) = b.folded(open.step) {
        f.relu = true;
    }
    let sh = b.values[v].shape.clone();
    b.alias(v, name, sh);
    // A later Add must not fold into a product whose ReLU ran before it.
    fusion.open.remove(&v);
}

/// Folds `Add(product, bias)` or `Add(conv, residual)` into the product's epilogue.
pub(crate) fn try_fuse_add(
    b: &mut Builder,
    fusion: &mut Fusion<'_>,
    ins: &[usize],
    out: &[usize],
    out0: &str,
) -> Result<bool, PlanError> {
    for (p, other) in [(ins[0], ins[1]), (ins[1], ins[0])] {
        let Some(open) = fusion.open.get(&p).copied() else { continue };
        let name = b.names.iter().find(|(_, id)| **id == p).map(|(n, _)| n.clone());
        if name.map(|n| fusion.readers.reads(&n)) != Some(1) {
            continue;
        }
        let Some(folded) = b.folded(open.step).copied() else { continue };
        if b.values[p].shape != out || folded.relu {
            continue;
        }
        let oshape = &b.values[other].shape;
        // A residual must be computed when the step runs.
        let ready = fusion.produced_at.get(&root(&b.values, other)).is_none_or(|&s| s < open.step);
        let fold = if open.conv {
            // Residual: same shape.
            (oshape == out && ready && folded.residual.is_none()).then_some(Fold::Residual)
        } else {
            // Bias: a constant over the last axis; then a residual of the output's shape (added
            // after the bias, as the graph does).
            let n = *out.last().unwrap_or(&0);
            let is_bias = b.const_f32(other).is_some_and(|c| c.len() == n) && oshape.last() == Some(&n);
            let takes = open.takes_residual && folded.residual.is_none() && !b.values[other].int;
            if is_bias && folded.bias.is_none() && folded.residual.is_none() {
                Some(Fold::Bias)
            } else if !is_bias && oshape == out && ready && takes {
                Some(Fold::Residual)
            } else {
                None
            }
        };
        let Some(fold) = fold else { continue };
        if let Some(f) = b.folded(open.step) {
            match fold {
                Fold::Bias => f.bias = Some(Loc::Value(other)),
                Fold::Residual => f.residual = Some(Loc::Value(other)),
            }
        }
        b.steps[open.step].ins.push(other);
        let id = b.alias(p, out0, out.to_vec());
        fusion.open.remove(&p);
        fusion.open.insert(id, open);
        return Ok(true);
    }
    Ok(false)
}

/// What an Add folds into a product or convolution.
enum Fold {
    Bias,
    Residual,
}
