//! What an op's lowering works with: the values drafted so far with their shapes and constants
//! ([`Builder`], [`Value`]), the node being lowered with the checks every lowering uses
//! ([`Node`]), the steps drafted over value ids ([`DraftStep`]), the load error ([`PlanError`]),
//! and the shape arithmetic several ops share (broadcasts, axes).
//!
//! What it is for: the vocabulary the ops and the planner share, kept with the ops so that the
//! planner builds on them and no op reaches into the planner. What it must never do: place values
//! (the planner does, from the finished draft) or refuse a graph at run time: every error here is
//! a load error naming the node.

use std::collections::HashMap;

use tract_onnx::pb::{self, NodeProto};

use super::fuse::Fusion;
use super::{Folded, Loc, Step};
use crate::native::linalg::isa::KernelKind;
use crate::native::linalg::kernels::{MAX_RANK, contiguous};
use crate::native::linalg::panel::WeightPrecision;

/// Why a graph could not be planned.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PlanError {
    #[error("node `{node}` ({op}): no native kernel for this operator")]
    Unsupported { node: String, op: String },
    #[error("node `{node}` ({op}): {reason}")]
    Node { node: String, op: String, reason: String },
    #[error("{0}")]
    Graph(String),
}

/// One value of the graph (or a temporary of a step) while the plan is built.
#[derive(Debug, Clone)]
pub(crate) struct Value {
    pub(crate) shape: Vec<usize>,
    pub(crate) int: bool,
    /// Filled by planning (aliases share their root's location).
    pub(crate) loc: Option<Loc>,
    /// Set for values that are a view of another value (reshape, identity).
    pub(crate) alias_of: Option<usize>,
    /// Constant i64 contents (shape and index operands).
    pub(crate) ints: Option<Vec<i64>>,
}

impl Value {
    pub(crate) fn len(&self) -> usize {
        self.shape.iter().product()
    }
}

/// Right-aligned broadcast strides of `shape` against an output of `rank` dimensions.
pub(crate) fn broadcast_strides(shape: &[usize], out: &[usize]) -> [isize; MAX_RANK] {
    let own = contiguous(shape);
    let mut s = [0isize; MAX_RANK];
    let lead = out.len() - shape.len();
    for (i, &d) in shape.iter().enumerate() {
        s[lead + i] = if d == 1 && out[lead + i] != 1 { 0 } else { own[i] };
    }
    s
}

pub(crate) fn broadcast_shape(a: &[usize], b: &[usize]) -> Option<Vec<usize>> {
    let rank = a.len().max(b.len());
    let mut out = vec![0; rank];
    for i in 0..rank {
        let x = if i + a.len() >= rank { a[i + a.len() - rank] } else { 1 };
        let y = if i + b.len() >= rank { b[i + b.len() - rank] } else { 1 };
        out[i] = match (x, y) {
            (x, y) if x == y => x,
            (1, y) => y,
            (x, 1) => x,
            _ => return None,
        };
    }
    Some(out)
}

/// Axis `a` of a rank-`rank` tensor, negative counting from the end.
pub(crate) fn axis(a: i64, rank: usize) -> Option<usize> {
    let a = if a < 0 { a + rank as i64 } else { a };
    (0..rank as i64).contains(&a).then_some(a as usize)
}

/// One step of a draft: the step with its operands as values (`Loc::Value`), and the values it
/// reads, writes and uses while it runs, by id, for placement.
#[derive(Debug)]
pub(crate) struct DraftStep {
    pub(crate) name: String,
    pub(crate) step: Step,
    pub(crate) ins: Vec<usize>,
    pub(crate) outs: Vec<usize>,
    pub(crate) temps: Vec<usize>,
}

/// The plan while nodes are lowered: every value so far (by id), the constants, the drafted steps.
#[derive(Debug)]
pub(crate) struct Builder {
    pub(crate) values: Vec<Value>,
    pub(crate) names: HashMap<String, usize>,
    pub(crate) consts: Vec<Vec<f32>>,
    pub(crate) steps: Vec<DraftStep>,
    pub(crate) kind: KernelKind,
    /// Pool threads the plan runs on (per-thread scratch is sized by it).
    pub(crate) threads: usize,
    /// How products store their weights: int8 plans 1x1 convolutions as [`ConvInt8`](super::conv_int8::ConvInt8).
    pub(crate) weights: WeightPrecision,
    /// The first value whose shape overflows or exceeds [`MAX_VALUE_ELEMENTS`] (named, with its
    /// shape): the planner refuses the node that made it before anything is allocated.
    pub(crate) oversized: Option<String>,
}

/// The most elements one planned value may have (2^31: 8 GiB of f32, beyond any policy's tensor).
pub(crate) const MAX_VALUE_ELEMENTS: usize = 1 << 31;

impl Builder {
    /// An empty builder for a plan on `threads` pool threads with `kind`'s kernels, its products'
    /// weights stored as `weights` says.
    pub(crate) fn new(kind: KernelKind, threads: usize, weights: WeightPrecision) -> Self {
        Self {
            values: Vec::new(),
            names: HashMap::new(),
            consts: Vec::new(),
            steps: Vec::new(),
            kind,
            threads: threads.max(1),
            weights,
            oversized: None,
        }
    }

    pub(crate) fn add(&mut self, name: &str, shape: Vec<usize>, int: bool) -> usize {
        let elements = shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d));
        if elements.is_none_or(|n| n > MAX_VALUE_ELEMENTS) && self.oversized.is_none() {
            self.oversized =
                Some(format!("value `{name}` of shape {shape:?} has more than {MAX_VALUE_ELEMENTS} elements"));
        }
        let id = self.values.len();
        self.values.push(Value { shape, int, loc: None, alias_of: None, ints: None });
        self.names.insert(name.to_string(), id);
        id
    }

    pub(crate) fn temp(&mut self, len: usize) -> usize {
        self.temp_of(len, false)
    }

    /// A temporary in the i64 arena (indices).
    pub(crate) fn temp_index(&mut self, len: usize) -> usize {
        self.temp_of(len, true)
    }

    fn temp_of(&mut self, len: usize, int: bool) -> usize {
        let id = self.values.len();
        self.values.push(Value { shape: vec![len], int, loc: None, alias_of: None, ints: None });
        id
    }

    pub(crate) fn const_f32(&self, id: usize) -> Option<&[f32]> {
        match self.values[root(&self.values, id)].loc {
            Some(Loc::Const(c)) => Some(&self.consts[c]),
            _ => None,
        }
    }
}

/// The value `id` is a view of (itself when it is none).
pub(crate) fn root(values: &[Value], mut id: usize) -> usize {
    while let Some(r) = values[id].alias_of {
        id = r;
    }
    id
}

impl Builder {
    /// A view `name` of value `of` with `shape` (no step: it shares `of`'s location).
    pub(crate) fn alias(&mut self, of: usize, name: &str, shape: Vec<usize>) -> usize {
        let int = self.values[of].int;
        let ints = self.values[of].ints.clone();
        let id = self.add(name, shape, int);
        self.values[id].alias_of = Some(of);
        self.values[id].ints = ints;
        id
    }

    /// Drafts `step`, which reads `ins`, writes `outs` and uses `temps` while it runs, its
    /// operands named as values (`Loc::Value`). Returns the step's index.
    pub(crate) fn push(
        &mut self,
        fusion: &mut Fusion<'_>,
        name: &str,
        ins: Vec<usize>,
        outs: Vec<usize>,
        temps: Vec<usize>,
        step: Step,
    ) -> usize {
        let s = self.steps.len();
        for &o in &outs {
            fusion.produced_at.insert(o, s);
        }
        self.steps.push(DraftStep { name: name.to_string(), step, ins, outs, temps });
        s
    }

    /// The epilogue of drafted step `s` (products and convolutions have one).
    pub(super) fn folded(&mut self, s: usize) -> Option<&mut Folded> {
        self.steps[s].step.folded_mut()
    }
}

/// The node being lowered, its inputs resolved to value ids, with the checks every lowering uses.
pub(crate) struct Node<'a> {
    pub(crate) node: &'a NodeProto,
    pub(crate) ins: Vec<usize>,
    /// The name of its first output.
    pub(crate) out0: String,
}

impl<'a> Node<'a> {
    pub(crate) fn new(b: &Builder, node: &'a NodeProto) -> Result<Self, PlanError> {
        let err = |reason: String| PlanError::Node { node: node.name.clone(), op: node.op_type.clone(), reason };
        let ins: Vec<usize> = node
            .input
            .iter()
            .filter(|n| !n.is_empty())
            .map(|n| {
                b.names.get(n).copied().ok_or_else(|| err(format!("input `{n}` is not produced before this node")))
            })
            .collect::<Result<_, _>>()?;
        let out0 = node.output.first().cloned().ok_or_else(|| err("has no output".into()))?;
        Ok(Self { node, ins, out0 })
    }

    pub(crate) fn name(&self) -> &str {
        &self.node.name
    }

    pub(crate) fn op(&self) -> &str {
        &self.node.op_type
    }

    /// A load error naming this node, its op and `reason`.
    pub(crate) fn err(&self, reason: String) -> PlanError {
        PlanError::Node { node: self.node.name.clone(), op: self.node.op_type.clone(), reason }
    }

    /// An error unless the node has at least `count` inputs.
    pub(crate) fn need(&self, count: usize) -> Result<(), PlanError> {
        if self.ins.len() < count {
            Err(self.err(format!("needs {count} inputs, has {}", self.ins.len())))
        } else {
            Ok(())
        }
    }

    /// The shape of input `i`.
    pub(crate) fn shape(&self, b: &Builder, i: usize) -> Vec<usize> {
        b.values[self.ins[i]].shape.clone()
    }

    /// The contents of input `i`, which must be a constant i64 tensor.
    pub(crate) fn ints(&self, b: &Builder, i: usize) -> Result<Vec<i64>, PlanError> {
        b.values[self.ins[i]].ints.clone().ok_or_else(|| self.err(format!("input {i} must be a constant i64 tensor")))
    }

    /// An error when input `i` is i64.
    pub(crate) fn f32_in(&self, b: &Builder, i: usize) -> Result<(), PlanError> {
        if b.values[self.ins[i]].int { Err(self.err(format!("input {i} is i64, expected f32"))) } else { Ok(()) }
    }

    pub(crate) fn attr(&self, name: &str) -> Option<&'a pb::AttributeProto> {
        self.node.attribute.iter().find(|a| a.name == name)
    }

    /// Integer attribute `name`, or `default`.
    pub(crate) fn attr_i(&self, name: &str, default: i64) -> i64 {
        self.attr(name).map(|a| a.i).unwrap_or(default)
    }

    pub(crate) fn attr_ints(&self, name: &str) -> Option<Vec<i64>> {
        self.attr(name).map(|a| a.ints.clone())
    }
}
