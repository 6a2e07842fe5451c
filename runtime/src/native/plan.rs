//! Compiling one ONNX graph of an artifact into a static plan: concrete shapes for every value,
//! one arena with offsets planned by lifetime, weights packed for the kernels, and a list of
//! steps that run without allocating.
//!
//! The planner reads the same `ModelProto` tract checked (see `artifact::tract`); it accepts the
//! operator set the exporter writes and refuses anything else at load with the node's name and op,
//! never at run time.

use std::collections::HashMap;

use tract_onnx::pb::{self, ModelProto, NodeProto, TensorProto};

use super::attention;
use super::gemm::{KernelKind, Operand, Packed};
use super::kernels::{Binary, BinaryOp, ConvShape, Copy, MAX_RANK, UnaryOp, coalesce, contiguous};
use super::nearest;
use super::rotary;
use super::winograd::Winograd;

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

/// Where a value lives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Loc {
    /// Offset into the f32 arena.
    Arena(usize),
    /// Index into the constants.
    Const(usize),
    /// Offset into the i64 arena.
    Index(usize),
}

#[derive(Debug, Clone)]
struct Value {
    shape: Vec<usize>,
    int: bool,
    /// Filled by planning (aliases share their root's location).
    loc: Option<Loc>,
    /// Set for values that are a view of another value (reshape, identity).
    alias_of: Option<usize>,
    /// Constant i64 contents (shape and index operands).
    ints: Option<Vec<i64>>,
}

impl Value {
    fn len(&self) -> usize {
        self.shape.iter().product()
    }
}

/// One operand of a matrix product in a step.
#[derive(Debug)]
pub(crate) enum MatOperand {
    Packed(Packed),
    Strided { loc: Loc, outer: isize, depth: isize },
}

/// One step of the plan.
#[derive(Debug)]
pub(crate) enum Step {
    MatMul {
        m: usize,
        n: usize,
        k: usize,
        a: MatOperand,
        b: MatOperand,
        c: Loc,
        /// Batch extents and element offsets per batch step of A, B and C.
        batch: [usize; 4],
        strides: [[isize; 4]; 3],
        col_bias: Option<Loc>,
        /// A value of C's shape added after the bias (only when the batch is one product).
        residual: Option<Loc>,
        relu: bool,
        /// C's columns as groups (width, real columns, one output each): see
        /// `gemm::Epilogue::groups`; `c` is then unused.
        groups: Option<(usize, usize, Vec<Loc>)>,
    },
    Conv {
        shape: ConvShape,
        batch: usize,
        cout: usize,
        weights: Packed,
        bias: Option<Loc>,
        relu: bool,
        x: Loc,
        out: Loc,
        /// A 1x1 stride-1 unpadded convolution: the image is the product's right operand as is.
        direct: bool,
        /// A same-shape value added before the ReLU (the ResNet block's shortcut).
        residual: Option<Loc>,
    },
    Binary {
        k: Binary,
        a: Loc,
        b: Loc,
        out: Loc,
    },
    Unary {
        op: UnaryOp,
        x: Loc,
        out: Loc,
        len: usize,
    },
    Softmax {
        x: Loc,
        out: Loc,
        rows: usize,
        cols: usize,
    },
    LayerNorm {
        x: Loc,
        out: Loc,
        rows: usize,
        cols: usize,
        scale: Loc,
        bias: Loc,
        eps: f32,
    },
    Copy {
        k: Copy,
        src: Loc,
        src_offset: isize,
        dst: Loc,
    },
    Concat {
        parts: Vec<(Copy, Loc, isize)>,
        dst: Loc,
    },
    ReduceSum {
        x: Loc,
        out: Loc,
        outer: usize,
        axis: usize,
        inner: usize,
    },
    TopK {
        x: Loc,
        values: Loc,
        indices: Loc,
        rows: usize,
        len: usize,
        k: usize,
        largest: bool,
    },
    Gather {
        data: Loc,
        indices: Loc,
        out: Loc,
        outer: usize,
        axis: usize,
        count: usize,
        inner: usize,
    },
    /// A 3x3 stride-1 convolution with padding 1 by Winograd F(2x2, 3x3) (see [`Winograd`]).
    Winograd {
        conv: Winograd,
        batch: usize,
        bias: Option<Loc>,
        relu: bool,
        x: Loc,
        out: Loc,
        /// The transformed input and the 16 products.
        transformed: Loc,
        products: Loc,
        residual: Option<Loc>,
    },
    /// Density-biased sampling's k nearest distances per token, fused (see [`nearest`]).
    Nearest {
        shape: nearest::Shape,
        feats: Loc,
        norms: Loc,
        out: Loc,
        /// The tokens transposed into the product's panels, each thread's block of rows, and
        /// each thread's k indices (discarded).
        panels: Loc,
        rows: Loc,
        index: Loc,
    },
    /// Scaled-dot-product attention over all heads, fused (see [`attention`]).
    Attention {
        shape: attention::Shape,
        q: Loc,
        k: Loc,
        v: Loc,
        out: Loc,
        /// One block of [`attention::Shape::scratch_per_thread`] floats per pool thread.
        scratch: Loc,
    },
    /// The rotary position encoding `x cos + rot(x) sin`, fused (see [`rotary`]).
    Rotary {
        x: Loc,
        cos: Loc,
        sin: Loc,
        out: Loc,
        pairs: usize,
    },
    AveragePool {
        x: Loc,
        out: Loc,
        planes: usize,
        h: usize,
        w: usize,
        k: [usize; 2],
        s: [usize; 2],
        ho: usize,
        wo: usize,
    },
}

/// A compiled graph: steps, where inputs and outputs live, the arena sizes and the constants.
#[derive(Debug)]
pub(crate) struct Plan {
    pub(crate) steps: Vec<(String, Step)>,
    /// Per step: it reads none of the inputs named varying at compile, so a run after the first
    /// (with only those inputs changed) may skip it; its outputs are kept for the later runs.
    pub(crate) invariant: Vec<bool>,
    pub(crate) inputs: Vec<(String, Loc, usize)>,
    pub(crate) outputs: Vec<(String, Loc, usize)>,
    pub(crate) arena_len: usize,
    pub(crate) index_len: usize,
    pub(crate) consts: Vec<Vec<f32>>,
}

impl Plan {
    /// Multiply-adds of one run in the model's count, for GFLOP/s.
    pub(crate) fn macs(&self) -> u64 {
        self.steps.iter().map(|(_, s)| s.macs()).sum()
    }
}

fn attr<'a>(node: &'a NodeProto, name: &str) -> Option<&'a pb::AttributeProto> {
    node.attribute.iter().find(|a| a.name == name)
}

fn attr_i(node: &NodeProto, name: &str, default: i64) -> i64 {
    attr(node, name).map(|a| a.i).unwrap_or(default)
}

fn attr_ints(node: &NodeProto, name: &str) -> Option<Vec<i64>> {
    attr(node, name).map(|a| a.ints.clone())
}

fn tensor_f32(t: &TensorProto) -> Result<Vec<f32>, String> {
    if !t.float_data.is_empty() {
        return Ok(t.float_data.clone());
    }
    if !t.raw_data.len().is_multiple_of(4) {
        return Err(format!("initializer `{}`: raw data is not a whole number of f32", t.name));
    }
    Ok(t.raw_data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
}

fn tensor_i64(t: &TensorProto) -> Result<Vec<i64>, String> {
    if !t.int64_data.is_empty() {
        return Ok(t.int64_data.clone());
    }
    if !t.raw_data.len().is_multiple_of(8) {
        return Err(format!("initializer `{}`: raw data is not a whole number of i64", t.name));
    }
    Ok(t.raw_data
        .chunks_exact(8)
        .map(|b| i64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]))
        .collect())
}

/// Right-aligned broadcast strides of `shape` against an output of `rank` dimensions.
fn broadcast_strides(shape: &[usize], out: &[usize]) -> [isize; MAX_RANK] {
    let own = contiguous(shape);
    let mut s = [0isize; MAX_RANK];
    let lead = out.len() - shape.len();
    for (i, &d) in shape.iter().enumerate() {
        s[lead + i] = if d == 1 && out[lead + i] != 1 { 0 } else { own[i] };
    }
    s
}

fn broadcast_shape(a: &[usize], b: &[usize]) -> Option<Vec<usize>> {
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

fn axis(a: i64, rank: usize) -> Option<usize> {
    let a = if a < 0 { a + rank as i64 } else { a };
    (0..rank as i64).contains(&a).then_some(a as usize)
}

type Build = Box<dyn FnOnce(&dyn Fn(usize) -> Loc) -> Step>;

/// A step before locations are known: it is built from value ids once they are placed.
struct Draft {
    name: String,
    build: Build,
    ins: Vec<usize>,
    outs: Vec<usize>,
    temps: Vec<usize>,
}

struct Builder {
    values: Vec<Value>,
    names: HashMap<String, usize>,
    consts: Vec<Vec<f32>>,
    steps: Vec<Draft>,
    kind: KernelKind,
    /// Pool threads the plan runs on (per-thread scratch is sized by it).
    threads: usize,
}

impl Builder {
    fn add(&mut self, name: &str, shape: Vec<usize>, int: bool) -> usize {
        let id = self.values.len();
        self.values.push(Value { shape, int, loc: None, alias_of: None, ints: None });
        self.names.insert(name.to_string(), id);
        id
    }

    fn temp(&mut self, len: usize) -> usize {
        self.temp_of(len, false)
    }

    /// A temporary in the i64 arena (indices).
    fn temp_index(&mut self, len: usize) -> usize {
        self.temp_of(len, true)
    }

    fn temp_of(&mut self, len: usize, int: bool) -> usize {
        let id = self.values.len();
        self.values.push(Value { shape: vec![len], int, loc: None, alias_of: None, ints: None });
        id
    }

    fn const_f32(&self, id: usize) -> Option<&[f32]> {
        match self.values[root(&self.values, id)].loc {
            Some(Loc::Const(c)) => Some(&self.consts[c]),
            _ => None,
        }
    }
}

/// Plans `model` for the given input shapes, to run on `threads` pool threads.
/// Plans `model` for `input_shapes`. The inputs named in `varying` are the only ones that change
/// between some runs (the denoiser's noisy trajectory and time across the Euler loop): steps that
/// read none of them, directly or through other steps, are marked [`Plan::invariant`]. With no
/// name given, no step is.
pub(crate) fn compile(
    model: &ModelProto,
    input_shapes: &[(String, Vec<usize>)],
    varying: &[&str],
    kind: KernelKind,
    threads: usize,
) -> Result<Plan, PlanError> {
    let graph = model.graph.as_ref().ok_or_else(|| PlanError::Graph("ONNX model has no graph".into()))?;
    let mut b = Builder {
        values: Vec::new(),
        names: HashMap::new(),
        consts: Vec::new(),
        steps: Vec::new(),
        kind,
        threads: threads.max(1),
    };
    for t in &graph.initializer {
        let shape: Vec<usize> = t.dims.iter().map(|&d| d as usize).collect();
        let id = b.add(&t.name, shape, t.data_type == 7);
        match t.data_type {
            1 => {
                let v = tensor_f32(t).map_err(PlanError::Graph)?;
                if v.len() != b.values[id].len() {
                    return Err(PlanError::Graph(format!(
                        "initializer `{}` has {} values for shape {:?}",
                        t.name,
                        v.len(),
                        t.dims
                    )));
                }
                b.values[id].loc = Some(Loc::Const(b.consts.len()));
                b.consts.push(v);
            }
            7 => b.values[id].ints = Some(tensor_i64(t).map_err(PlanError::Graph)?),
            other => {
                return Err(PlanError::Graph(format!(
                    "initializer `{}` has data type {other}; only f32 and i64 are planned",
                    t.name
                )));
            }
        }
    }
    let mut inputs = Vec::new();
    for (name, shape) in input_shapes {
        let id = b.add(name, shape.clone(), false);
        inputs.push(id);
    }
    let mut fusion = count_readers(graph);
    // Fused chains (attention, neighbour distances) run as one step where their last node stands;
    // their other nodes are held back, and planned one by one there if the chain's shapes do not
    // fit the fused kernel.
    let mut chains: Vec<(Vec<usize>, Chain)> = Vec::new();
    chains.extend(attention::find(graph).into_iter().map(|p| (p.nodes.clone(), Chain::Attention(p))));
    chains.extend(nearest::find(graph).into_iter().map(|p| (p.nodes.clone(), Chain::Nearest(p))));
    chains.extend(rotary::find(graph).into_iter().map(|p| (p.nodes.clone(), Chain::Rotary(p))));
    let mut held: HashMap<usize, usize> = HashMap::new();
    let mut at_last: HashMap<usize, usize> = HashMap::new();
    for (c, (nodes, _)) in chains.iter().enumerate() {
        let last = nodes.iter().copied().max().unwrap_or(0);
        // A node claimed by two chains stays unfused in both.
        if nodes.iter().any(|n| held.contains_key(n) || at_last.contains_key(n)) {
            continue;
        }
        for &n in nodes {
            if n != last {
                held.insert(n, c);
            }
        }
        at_last.insert(last, c);
    }
    // Products of one input by constant weights, each followed by its bias (the q, k and v
    // projections): one product, planned where the first stands (later nodes read its outputs).
    let groups: Vec<Vec<(usize, usize)>> = projection_groups(graph)
        .into_iter()
        .filter(|g| g.iter().all(|&(mm, add)| !held.contains_key(&mm) && !held.contains_key(&add)))
        .filter(|g| g.iter().all(|&(mm, add)| !at_last.contains_key(&mm) && !at_last.contains_key(&add)))
        .collect();
    let mut group_at: HashMap<usize, usize> = HashMap::new();
    let mut group_held: std::collections::HashSet<usize> = std::collections::HashSet::new();
    for (gi, g) in groups.iter().enumerate() {
        group_at.insert(g[0].0, gi);
        group_held.extend(g.iter().flat_map(|&(mm, add)| [mm, add]).filter(|&n| n != g[0].0));
    }
    for (i, node) in graph.node.iter().enumerate() {
        if held.contains_key(&i) || group_held.contains(&i) {
            continue;
        }
        if let Some(&gi) = group_at.get(&i) {
            if plan_projections(&mut b, &mut fusion, &groups[gi], graph)? {
                continue;
            }
            // Shapes the grouped product does not take: each node where it stands.
            for &(mm, add) in &groups[gi] {
                group_held.remove(&mm);
                group_held.remove(&add);
            }
        }
        if let Some(&c) = at_last.get(&i) {
            let (nodes, chain) = &chains[c];
            let fused = match chain {
                Chain::Attention(p) => plan_attention(&mut b, &mut fusion, p, node)?,
                Chain::Nearest(p) => plan_nearest(&mut b, &mut fusion, p, node)?,
                Chain::Rotary(p) => plan_rotary(&mut b, &mut fusion, p, node)?,
            };
            if !fused {
                let mut nodes = nodes.clone();
                nodes.sort_unstable();
                for n in nodes {
                    plan_node(&mut b, &mut fusion, &graph.node[n])?;
                }
            }
            continue;
        }
        plan_node(&mut b, &mut fusion, node)?;
    }
    let outputs: Vec<(String, usize)> = graph
        .output
        .iter()
        .map(|o| {
            b.names
                .get(&o.name)
                .map(|&id| (o.name.clone(), id))
                .ok_or_else(|| PlanError::Graph(format!("graph output `{}` is never produced", o.name)))
        })
        .collect::<Result<_, _>>()?;
    let varying: Vec<usize> = input_shapes
        .iter()
        .zip(&inputs)
        .filter(|((n, _), _)| varying.contains(&n.as_str()))
        .map(|(_, &id)| id)
        .collect();
    allocate(b, &inputs, &varying, &outputs)
}

fn root(values: &[Value], mut id: usize) -> usize {
    while let Some(r) = values[id].alias_of {
        id = r;
    }
    id
}

/// Lifetimes and offsets: a value lives from the step that writes it to the last step that reads
/// it (or any alias of it); graph inputs and outputs live for the whole run. First fit over a
/// sorted free list, 16-float aligned.
fn allocate(
    mut b: Builder,
    inputs: &[usize],
    varying: &[usize],
    outputs: &[(String, usize)],
) -> Result<Plan, PlanError> {
    let n = b.values.len();
    let forever = usize::MAX;
    let mut last_use = vec![0usize; n];
    for (s, d) in b.steps.iter().enumerate() {
        for &v in d.ins.iter().chain(&d.temps) {
            let r = root(&b.values, v);
            last_use[r] = last_use[r].max(s);
        }
    }
    // Steps that read no varying input; what they produce for a varying step must survive the
    // runs that skip them: it is placed before the first step and never released, so no step,
    // not even one before its producer, writes over it.
    let mut kept = Vec::new();
    let mut varies = vec![false; n];
    for &v in varying {
        varies[root(&b.values, v)] = true;
    }
    let mut invariant = vec![false; b.steps.len()];
    if !varying.is_empty() {
        let mut made_by_invariant = vec![false; n];
        for (s, d) in b.steps.iter().enumerate() {
            let reads_varying = d.ins.iter().any(|&v| varies[root(&b.values, v)]);
            invariant[s] = !reads_varying;
            for &o in &d.outs {
                let r = root(&b.values, o);
                varies[r] |= reads_varying;
                made_by_invariant[r] |= !reads_varying;
            }
            if reads_varying {
                for &v in &d.ins {
                    let r = root(&b.values, v);
                    if made_by_invariant[r] && !kept.contains(&r) {
                        kept.push(r);
                    }
                }
            }
        }
        // A graph output made by skipped steps must survive as well.
        for (_, v) in outputs {
            let r = root(&b.values, *v);
            if made_by_invariant[r] && !varies[r] && !kept.contains(&r) {
                kept.push(r);
            }
        }
        for &r in &kept {
            last_use[r] = forever;
        }
    }
    for &v in inputs {
        last_use[v] = forever;
    }
    for (_, v) in outputs {
        last_use[root(&b.values, *v)] = forever;
    }
    let align = |x: usize| x.div_ceil(16) * 16;
    let mut free: Vec<(usize, usize)> = Vec::new();
    let mut top = 0usize;
    let mut index_top = 0usize;
    let place = |len: usize, free: &mut Vec<(usize, usize)>, top: &mut usize| -> usize {
        let len = align(len.max(1));
        if let Some(i) = free.iter().position(|&(_, l)| l >= len) {
            let (off, l) = free[i];
            if l == len {
                free.remove(i);
            } else {
                free[i] = (off + len, l - len);
            }
            off
        } else {
            let off = *top;
            *top += len;
            off
        }
    };
    let release = |off: usize, len: usize, free: &mut Vec<(usize, usize)>| {
        let len = align(len.max(1));
        let at = free.partition_point(|&(o, _)| o < off);
        free.insert(at, (off, len));
        // Merge with neighbours.
        if at + 1 < free.len() && free[at].0 + free[at].1 == free[at + 1].0 {
            free[at].1 += free[at + 1].1;
            free.remove(at + 1);
        }
        if at > 0 && free[at - 1].0 + free[at - 1].1 == free[at].0 {
            free[at - 1].1 += free[at].1;
            free.remove(at);
        }
    };
    for &v in inputs {
        let off = place(b.values[v].len(), &mut free, &mut top);
        b.values[v].loc = Some(Loc::Arena(off));
    }
    for &v in &kept {
        let len = b.values[v].len();
        b.values[v].loc = Some(if b.values[v].int {
            index_top += len;
            Loc::Index(index_top - len)
        } else {
            Loc::Arena(place(len, &mut free, &mut top))
        });
    }
    for s in 0..b.steps.len() {
        let temps = b.steps[s].temps.clone();
        let outs = b.steps[s].outs.clone();
        for &v in outs.iter().chain(&temps) {
            if b.values[v].alias_of.is_some() || b.values[v].loc.is_some() {
                continue;
            }
            let len = b.values[v].len();
            if b.values[v].int {
                b.values[v].loc = Some(Loc::Index(index_top));
                index_top += len;
            } else {
                let off = place(len, &mut free, &mut top);
                b.values[v].loc = Some(Loc::Arena(off));
            }
        }
        // Free what dies here (never before this step's outputs are placed: no step writes
        // over its own inputs).
        let ins = b.steps[s].ins.clone();
        let mut dying: Vec<usize> =
            ins.iter().chain(&temps).map(|&v| root(&b.values, v)).filter(|&r| last_use[r] == s).collect();
        dying.sort_unstable();
        dying.dedup();
        for r in dying {
            if let Some(Loc::Arena(off)) = b.values[r].loc {
                release(off, b.values[r].len(), &mut free);
            }
        }
    }
    // Values never read (outputs of a node nobody uses) were placed and released like others.
    let loc_of = |values: &[Value], v: usize| -> Loc {
        let r = root(values, v);
        values[r].loc.unwrap_or(Loc::Arena(0))
    };
    let values = b.values.clone();
    let resolve = |v: usize| loc_of(&values, v);
    let steps: Vec<(String, Step)> = b.steps.into_iter().map(|d| (d.name, (d.build)(&resolve))).collect();
    let io = |v: usize| (loc_of(&values, v), values[v].len());
    Ok(Plan {
        invariant,
        steps,
        inputs: inputs
            .iter()
            .map(|&v| {
                let name = b.names.iter().find(|&(_, &id)| id == v).map(|(n, _)| n.clone()).unwrap_or_default();
                let (l, len) = io(v);
                (name, l, len)
            })
            .collect(),
        outputs: outputs
            .iter()
            .map(|(name, v)| {
                let (l, len) = io(*v);
                (name.clone(), l, len)
            })
            .collect(),
        arena_len: top,
        index_len: index_top.max(1),
        consts: b.consts,
    })
}

/// What a later node may fold into a convolution or product that was just planned.
#[derive(Debug, Default)]
struct Fuse {
    relu: bool,
    /// A constant per output column (matmul) or row (conv).
    bias: Option<usize>,
    /// A value added element-wise: a ResNet shortcut, a transformer layer's residual.
    residual: Option<usize>,
    /// Whether the step can take `residual` (a batched product of strided operands cannot).
    takes_residual: bool,
}

type FuseCell = std::rc::Rc<std::cell::RefCell<Fuse>>;

/// Per-builder bookkeeping for fusion: which step produced a value, how many readers each name has.
#[derive(Default)]
struct Fusion {
    produced_at: HashMap<usize, usize>,
    readers: HashMap<String, usize>,
    /// Output value of a fusable conv/matmul -> (step, flags, is_conv, relu already fused).
    open: HashMap<usize, (usize, FuseCell, bool)>,
}

fn count_readers(graph: &pb::GraphProto) -> Fusion {
    let mut f = Fusion::default();
    for n in &graph.node {
        for i in &n.input {
            *f.readers.entry(i.clone()).or_default() += 1;
        }
    }
    for o in &graph.output {
        // A graph output is read by the caller: never fuse it away.
        *f.readers.entry(o.name.clone()).or_default() += 2;
    }
    f
}

impl Builder {
    fn alias(&mut self, of: usize, name: &str, shape: Vec<usize>) -> usize {
        let int = self.values[of].int;
        let ints = self.values[of].ints.clone();
        let id = self.add(name, shape, int);
        self.values[id].alias_of = Some(of);
        self.values[id].ints = ints;
        id
    }

    fn push(
        &mut self,
        fusion: &mut Fusion,
        name: &str,
        ins: Vec<usize>,
        outs: Vec<usize>,
        temps: Vec<usize>,
        build: Build,
    ) -> usize {
        let s = self.steps.len();
        for &o in &outs {
            fusion.produced_at.insert(o, s);
        }
        self.steps.push(Draft { name: name.to_string(), build, ins, outs, temps });
        s
    }
}

fn plan_node(b: &mut Builder, fusion: &mut Fusion, node: &NodeProto) -> Result<(), PlanError> {
    let op = node.op_type.as_str();
    let err = |reason: String| PlanError::Node { node: node.name.clone(), op: node.op_type.clone(), reason };
    let ins: Vec<usize> = node
        .input
        .iter()
        .filter(|n| !n.is_empty())
        .map(|n| b.names.get(n).copied().ok_or_else(|| err(format!("input `{n}` is not produced before this node"))))
        .collect::<Result<_, _>>()?;
    let need = |count: usize| {
        if ins.len() < count { Err(err(format!("needs {count} inputs, has {}", ins.len()))) } else { Ok(()) }
    };
    let out0 = node.output.first().cloned().ok_or_else(|| err("has no output".into()))?;
    let shape = |b: &Builder, i: usize| b.values[ins[i]].shape.clone();
    let ints = |b: &Builder, i: usize| -> Result<Vec<i64>, PlanError> {
        b.values[ins[i]].ints.clone().ok_or_else(|| err(format!("input {i} must be a constant i64 tensor")))
    };
    let f32_in = |b: &Builder, i: usize| {
        if b.values[ins[i]].int { Err(err(format!("input {i} is i64, expected f32"))) } else { Ok(()) }
    };
    let name = node.name.clone();
    match op {
        "Identity" => {
            need(1)?;
            b.alias(ins[0], &out0, shape(b, 0));
        }
        "Reshape" => {
            need(2)?;
            let src = shape(b, 0);
            let target = ints(b, 1)?;
            let total: usize = src.iter().product();
            let mut out: Vec<usize> = Vec::with_capacity(target.len());
            let mut infer = None;
            for (i, &d) in target.iter().enumerate() {
                match d {
                    0 => out.push(*src.get(i).ok_or_else(|| err("0 in shape beyond the input's rank".into()))?),
                    -1 => {
                        infer = Some(i);
                        out.push(1);
                    }
                    d if d > 0 => out.push(d as usize),
                    d => return Err(err(format!("invalid extent {d} in shape"))),
                }
            }
            if let Some(i) = infer {
                let known: usize = out.iter().product();
                if known == 0 || !total.is_multiple_of(known) {
                    return Err(err(format!("cannot infer -1 reshaping {src:?} to {target:?}")));
                }
                out[i] = total / known;
            }
            if out.iter().product::<usize>() != total {
                return Err(err(format!("cannot reshape {src:?} ({total} values) to {out:?}")));
            }
            b.alias(ins[0], &out0, out);
        }
        "Add" | "Sub" | "Mul" | "Div" | "Max" => {
            need(2)?;
            f32_in(b, 0)?;
            f32_in(b, 1)?;
            let (sa, sb) = (shape(b, 0), shape(b, 1));
            let out =
                broadcast_shape(&sa, &sb).ok_or_else(|| err(format!("shapes {sa:?} and {sb:?} do not broadcast")))?;
            if op == "Add" && try_fuse_add(b, fusion, &ins, &out, &out0)? {
                return Ok(());
            }
            let mut sh = [1usize; MAX_RANK];
            if out.len() > MAX_RANK {
                return Err(err(format!("rank {} is above {MAX_RANK}", out.len())));
            }
            sh[..out.len()].copy_from_slice(&out);
            let (mut a, mut bs, mut o) = (broadcast_strides(&sa, &out), broadcast_strides(&sb, &out), contiguous(&out));
            let rank = coalesce(&mut sh, out.len().max(1), &mut [&mut a, &mut bs, &mut o]);
            let bop = match op {
                "Add" => BinaryOp::Add,
                "Sub" => BinaryOp::Sub,
                "Mul" => BinaryOp::Mul,
                "Div" => BinaryOp::Div,
                _ => BinaryOp::Max,
            };
            let k = Binary { op: bop, shape: sh, rank, a, b: bs, out: o };
            let id = b.add(&out0, out, false);
            let (x, y) = (ins[0], ins[1]);
            b.push(
                fusion,
                &name,
                vec![x, y],
                vec![id],
                vec![],
                Box::new(move |l| Step::Binary { k, a: l(x), b: l(y), out: l(id) }),
            );
        }
        "Relu" | "Neg" | "Sqrt" | "Sin" | "Cos" | "Sigmoid" => {
            need(1)?;
            f32_in(b, 0)?;
            if op == "Relu"
                && let Some((_, cell, _)) = single_reader_open(b, fusion, node, ins[0])
            {
                cell.borrow_mut().relu = true;
                let sh = shape(b, 0);
                b.alias(ins[0], &out0, sh);
                // A later Add must not fold into a product whose ReLU ran before it.
                fusion.open.remove(&ins[0]);
                return Ok(());
            }
            let uop = match op {
                "Relu" => UnaryOp::Relu,
                "Neg" => UnaryOp::Neg,
                "Sqrt" => UnaryOp::Sqrt,
                "Sin" => UnaryOp::Sin,
                "Cos" => UnaryOp::Cos,
                _ => UnaryOp::Sigmoid,
            };
            let sh = shape(b, 0);
            let len = sh.iter().product();
            let id = b.add(&out0, sh, false);
            let x = ins[0];
            b.push(
                fusion,
                &name,
                vec![x],
                vec![id],
                vec![],
                Box::new(move |l| Step::Unary { op: uop, x: l(x), out: l(id), len }),
            );
        }
        "Softmax" | "LayerNormalization" => {
            need(if op == "Softmax" { 1 } else { 2 })?;
            f32_in(b, 0)?;
            let sh = shape(b, 0);
            let rank = sh.len();
            if axis(attr_i(node, "axis", -1), rank) != Some(rank.saturating_sub(1)) {
                return Err(err("only the last axis is planned".into()));
            }
            let cols = *sh.last().ok_or_else(|| err("rank 0 input".into()))?;
            let rows = sh.iter().product::<usize>() / cols.max(1);
            let id = b.add(&out0, sh, false);
            let x = ins[0];
            if op == "Softmax" {
                b.push(
                    fusion,
                    &name,
                    vec![x],
                    vec![id],
                    vec![],
                    Box::new(move |l| Step::Softmax { x: l(x), out: l(id), rows, cols }),
                );
            } else {
                let eps = attr(node, "epsilon").map(|a| a.f).unwrap_or(1e-5);
                let scale = ins[1];
                let bias = match ins.get(2) {
                    Some(&v) => v,
                    None => {
                        let c = b.consts.len();
                        b.consts.push(vec![0.0; cols]);
                        let v = b.temp(cols);
                        b.values[v].loc = Some(Loc::Const(c));
                        v
                    }
                };
                for v in [scale, bias] {
                    if b.values[v].len() != cols {
                        return Err(err(format!("scale and bias must have {cols} values")));
                    }
                }
                b.push(
                    fusion,
                    &name,
                    vec![x, scale, bias],
                    vec![id],
                    vec![],
                    Box::new(move |l| Step::LayerNorm {
                        x: l(x),
                        out: l(id),
                        rows,
                        cols,
                        scale: l(scale),
                        bias: l(bias),
                        eps,
                    }),
                );
            }
        }
        "Transpose" => {
            need(1)?;
            let sh = shape(b, 0);
            let perm: Vec<usize> = match attr_ints(node, "perm") {
                Some(p) => p
                    .iter()
                    .map(|&a| axis(a, sh.len()).ok_or_else(|| err(format!("bad perm {p:?}"))))
                    .collect::<Result<_, _>>()?,
                None => (0..sh.len()).rev().collect(),
            };
            if perm.len() != sh.len() || sh.len() > MAX_RANK {
                return Err(err(format!("perm {perm:?} does not fit shape {sh:?}")));
            }
            let out: Vec<usize> = perm.iter().map(|&p| sh[p]).collect();
            let own = contiguous(&sh);
            let mut src = [0isize; MAX_RANK];
            for (i, &p) in perm.iter().enumerate() {
                src[i] = own[p];
            }
            copy_step(b, fusion, &name, ins[0], 0, &out, src, &out0)?;
        }
        "Slice" => {
            need(3)?;
            let sh = shape(b, 0);
            let (starts, ends) = (ints(b, 1)?, ints(b, 2)?);
            let axes = if ins.len() > 3 { ints(b, 3)? } else { (0..starts.len() as i64).collect() };
            if ins.len() > 4 && ints(b, 4)?.iter().any(|&s| s != 1) {
                return Err(err("only unit steps are planned".into()));
            }
            let own = contiguous(&sh);
            let mut out = sh.clone();
            let mut offset = 0isize;
            for ((&s, &e), &a) in starts.iter().zip(&ends).zip(&axes) {
                let a = axis(a, sh.len()).ok_or_else(|| err(format!("axis {a} out of range")))?;
                let d = sh[a] as i64;
                let clamp = |v: i64| if v < 0 { (v + d).max(0) } else { v.min(d) };
                let (s, e) = (clamp(s), clamp(e));
                out[a] = (e - s).max(0) as usize;
                offset += s as isize * own[a];
            }
            copy_step(b, fusion, &name, ins[0], offset, &out, own, &out0)?;
        }
        "Expand" => {
            need(2)?;
            let sh = shape(b, 0);
            let target: Vec<usize> = ints(b, 1)?.iter().map(|&d| d.max(0) as usize).collect();
            let out =
                broadcast_shape(&sh, &target).ok_or_else(|| err(format!("{sh:?} does not expand to {target:?}")))?;
            let src = broadcast_strides(&sh, &out);
            copy_step(b, fusion, &name, ins[0], 0, &out, src, &out0)?;
        }
        "Concat" => {
            need(1)?;
            let first = shape(b, 0);
            let a = axis(attr_i(node, "axis", 0), first.len()).ok_or_else(|| err("axis out of range".into()))?;
            let mut out = first.clone();
            out[a] = 0;
            for i in 0..ins.len() {
                let s = shape(b, i);
                if s.len() != first.len() || s.iter().enumerate().any(|(d, &x)| d != a && x != first[d]) {
                    return Err(err(format!("input {i} has shape {s:?}, input 0 {first:?}")));
                }
                out[a] += s[a];
            }
            let dst_strides = contiguous(&out);
            let mut parts = Vec::new();
            let mut at = 0usize;
            for (i, &v) in ins.iter().enumerate() {
                let s = shape(b, i);
                let mut sh = [1usize; MAX_RANK];
                sh[..s.len()].copy_from_slice(&s);
                let (mut src, mut dst) = (contiguous(&s), dst_strides);
                let rank = coalesce(&mut sh, s.len().max(1), &mut [&mut src, &mut dst]);
                parts.push((Copy { shape: sh, rank, src, dst }, v, at as isize * dst_strides[a]));
                at += s[a];
            }
            let id = b.add(&out0, out, false);
            let srcs = ins.clone();
            b.push(
                fusion,
                &name,
                srcs,
                vec![id],
                vec![],
                Box::new(move |l| Step::Concat {
                    parts: parts.into_iter().map(|(c, v, o)| (c, l(v), o)).collect(),
                    dst: l(id),
                }),
            );
        }
        "ReduceSum" => {
            need(1)?;
            let sh = shape(b, 0);
            let axes = if ins.len() > 1 { ints(b, 1)? } else { attr_ints(node, "axes").unwrap_or_default() };
            if axes.len() != 1 {
                return Err(err(format!("only one reduction axis is planned, got {axes:?}")));
            }
            let a = axis(axes[0], sh.len()).ok_or_else(|| err("axis out of range".into()))?;
            let (outer, inner) = (sh[..a].iter().product(), sh[a + 1..].iter().product());
            let mut out = sh.clone();
            if attr_i(node, "keepdims", 1) == 1 {
                out[a] = 1;
            } else {
                out.remove(a);
            }
            let len = sh[a];
            let id = b.add(&out0, out, false);
            let x = ins[0];
            b.push(
                fusion,
                &name,
                vec![x],
                vec![id],
                vec![],
                Box::new(move |l| Step::ReduceSum { x: l(x), out: l(id), outer, axis: len, inner }),
            );
        }
        "TopK" => {
            need(2)?;
            let sh = shape(b, 0);
            let k = *ints(b, 1)?.first().ok_or_else(|| err("k is empty".into()))? as usize;
            let rank = sh.len();
            if axis(attr_i(node, "axis", -1), rank) != Some(rank.saturating_sub(1)) {
                return Err(err("only the last axis is planned".into()));
            }
            let len = *sh.last().ok_or_else(|| err("rank 0 input".into()))?;
            if k == 0 || k > len {
                return Err(err(format!("k = {k} for an axis of {len}")));
            }
            let rows = sh.iter().product::<usize>() / len;
            let mut out = sh.clone();
            out[rank - 1] = k;
            let largest = attr_i(node, "largest", 1) == 1;
            let vname = out0.clone();
            let iname = node.output.get(1).cloned().ok_or_else(|| err("needs two outputs".into()))?;
            let v = b.add(&vname, out.clone(), false);
            let i = b.add(&iname, out, true);
            let x = ins[0];
            b.push(
                fusion,
                &name,
                vec![x],
                vec![v, i],
                vec![],
                Box::new(move |l| Step::TopK { x: l(x), values: l(v), indices: l(i), rows, len, k, largest }),
            );
        }
        "Gather" => {
            need(2)?;
            let sh = shape(b, 0);
            let a = axis(attr_i(node, "axis", 0), sh.len()).ok_or_else(|| err("axis out of range".into()))?;
            if !b.values[ins[1]].int {
                return Err(err("indices must be i64".into()));
            }
            let ish = shape(b, 1);
            let mut out: Vec<usize> = sh[..a].to_vec();
            out.extend_from_slice(&ish);
            out.extend_from_slice(&sh[a + 1..]);
            let (outer, inner, len, count) =
                (sh[..a].iter().product(), sh[a + 1..].iter().product(), sh[a], ish.iter().product());
            let id = b.add(&out0, out, false);
            let (d, i) = (ins[0], ins[1]);
            if b.values[root(&b.values, i)].ints.is_some() {
                return Err(err("constant indices are not planned".into()));
            }
            b.push(
                fusion,
                &name,
                vec![d, i],
                vec![id],
                vec![],
                Box::new(move |l| Step::Gather {
                    data: l(d),
                    indices: l(i),
                    out: l(id),
                    outer,
                    axis: len,
                    count,
                    inner,
                }),
            );
        }
        "AveragePool" => {
            need(1)?;
            let sh = shape(b, 0);
            if sh.len() != 4 {
                return Err(err(format!("expects NCHW, got {sh:?}")));
            }
            let k = attr_ints(node, "kernel_shape").ok_or_else(|| err("kernel_shape missing".into()))?;
            let s = attr_ints(node, "strides").unwrap_or(vec![1, 1]);
            if attr_ints(node, "pads").is_some_and(|p| p.iter().any(|&x| x != 0)) || attr_i(node, "ceil_mode", 0) != 0 {
                return Err(err("padding and ceil_mode are not planned".into()));
            }
            if k.len() != 2 || s.len() != 2 {
                return Err(err("2-D pooling only".into()));
            }
            let (k, st) = ([k[0] as usize, k[1] as usize], [s[0] as usize, s[1] as usize]);
            if k[0] > sh[2] || k[1] > sh[3] || st.contains(&0) {
                return Err(err(format!("kernel {k:?} stride {st:?} for input {sh:?}")));
            }
            let (ho, wo) = ((sh[2] - k[0]) / st[0] + 1, (sh[3] - k[1]) / st[1] + 1);
            let (planes, h, w) = (sh[0] * sh[1], sh[2], sh[3]);
            let id = b.add(&out0, vec![sh[0], sh[1], ho, wo], false);
            let x = ins[0];
            b.push(
                fusion,
                &name,
                vec![x],
                vec![id],
                vec![],
                Box::new(move |l| Step::AveragePool { x: l(x), out: l(id), planes, h, w, k, s: st, ho, wo }),
            );
        }
        "Conv" => plan_conv(b, fusion, node, &ins, &out0).map_err(err)?,
        "MatMul" => plan_matmul(b, fusion, node, &ins, &out0).map_err(err)?,
        _ => return Err(PlanError::Unsupported { node: node.name.clone(), op: node.op_type.clone() }),
    }
    Ok(())
}

/// The open fusable product whose output `v` is, when `node` is its only reader.
/// A chain of nodes the plan runs as one fused step.
/// Groups of two to four `MatMul`s of one input by constant weights, each read only by an `Add`
/// of a constant: (MatMul, Add) node indices, in graph order.
fn projection_groups(graph: &pb::GraphProto) -> Vec<Vec<(usize, usize)>> {
    let ix = super::chains::GraphIndex::new(graph);
    let mut by_input: Vec<(String, Vec<(usize, usize)>)> = Vec::new();
    for (i, n) in graph.node.iter().enumerate() {
        if n.op_type != "MatMul" || n.input.len() != 2 || !ix.is_initializer(&n.input[1]) {
            continue;
        }
        let Some(add) = ix.only_reader(&n.output[0], "Add") else { continue };
        let a = ix.node(add);
        let bias = if a.input[0] == n.output[0] { a.input.get(1) } else { a.input.first() };
        if !bias.is_some_and(|b| ix.is_initializer(b)) {
            continue;
        }
        match by_input.iter_mut().find(|(x, _)| *x == n.input[0]) {
            Some((_, g)) => g.push((i, add)),
            None => by_input.push((n.input[0].clone(), vec![(i, add)])),
        }
    }
    by_input.into_iter().map(|(_, g)| g).filter(|g| (2..=super::gemm::MAX_GROUPS).contains(&g.len())).collect()
}

/// Plans a projection group as one product whose column groups are its members' outputs;
/// `false` (nothing planned) when the shapes differ or are not a plain (rows, k) x (k, n).
fn plan_projections(
    b: &mut Builder,
    fusion: &mut Fusion,
    group: &[(usize, usize)],
    graph: &pb::GraphProto,
) -> Result<bool, PlanError> {
    let node = |i: usize| &graph.node[i];
    let id = |b: &Builder, n: &str| b.names.get(n).copied();
    let Some(x) = id(b, &node(group[0].0).input[0]) else { return Ok(false) };
    let sa = b.values[x].shape.clone();
    let Some(&k) = sa.last() else { return Ok(false) };
    if b.values[x].int || sa.len() < 2 {
        return Ok(false);
    }
    let rows = sa[..sa.len() - 1].iter().product::<usize>();
    let mut parts: Vec<(Vec<f32>, Vec<f32>, String)> = Vec::new();
    for &(mm, add) in group {
        let Some(w) = id(b, &node(mm).input[1]) else { return Ok(false) };
        let a = node(add);
        let bias_name = if a.input[0] == node(mm).output[0] { &a.input[1] } else { &a.input[0] };
        let Some(bias) = id(b, bias_name) else { return Ok(false) };
        let (Some(wv), Some(bv)) = (b.const_f32(w), b.const_f32(bias)) else { return Ok(false) };
        let ws = &b.values[w].shape;
        if ws.len() != 2
            || ws[0] != k
            || bv.len() != ws[1]
            || b.values[bias].shape.iter().rev().skip(1).any(|&d| d != 1)
        {
            return Ok(false);
        }
        parts.push((wv.to_vec(), bv.to_vec(), a.output[0].clone()));
    }
    let n = parts[0].1.len();
    if parts.iter().any(|p| p.1.len() != n) || n == 0 {
        return Ok(false);
    }
    // Groups of whole panels for every kernel (NR divides 32).
    let width = n.div_ceil(32) * 32;
    let all = parts.len() * width;
    let mut weights = vec![0.0f32; k * all];
    let mut bias = vec![0.0f32; all];
    for (g, (wv, bv, _)) in parts.iter().enumerate() {
        for r in 0..k {
            weights[r * all + g * width..r * all + g * width + n].copy_from_slice(&wv[r * n..(r + 1) * n]);
        }
        bias[g * width..g * width + n].copy_from_slice(bv);
    }
    let packed = Packed::rhs(b.kind, &weights, k, all);
    let bias_id = b.add(&format!("{}/grouped_bias", node(group[0].0).name), vec![all], false);
    b.values[bias_id].loc = Some(Loc::Const(b.consts.len()));
    b.consts.push(bias);
    let mut out_shape = sa[..sa.len() - 1].to_vec();
    out_shape.push(n);
    let outs: Vec<usize> = parts.iter().map(|(_, _, name)| b.add(name, out_shape.clone(), false)).collect();
    let outs_c = outs.clone();
    b.push(
        fusion,
        &node(group[0].0).name,
        vec![x, bias_id],
        outs,
        vec![],
        Box::new(move |l| Step::MatMul {
            m: rows,
            n: all,
            k,
            a: MatOperand::Strided { loc: l(x), outer: k as isize, depth: 1 },
            b: MatOperand::Packed(packed),
            c: l(outs_c[0]),
            batch: [1; 4],
            strides: [[0; 4]; 3],
            col_bias: Some(l(bias_id)),
            residual: None,
            relu: false,
            groups: Some((width, n, outs_c.iter().map(|&o| l(o)).collect())),
        }),
    );
    Ok(true)
}

enum Chain {
    Attention(attention::Pattern),
    Nearest(nearest::Pattern),
    Rotary(rotary::Pattern),
}

/// Plans a found rotary chain as one [`Step::Rotary`]; `false` (nothing planned) when its shapes,
/// reshapes or slices are not the pairs the fused kernel takes.
fn plan_rotary(b: &mut Builder, fusion: &mut Fusion, p: &rotary::Pattern, last: &NodeProto) -> Result<bool, PlanError> {
    let id_of = |n: &str| b.names.get(n).copied();
    let (Some(x), Some(cos), Some(sin)) = (id_of(&p.x), id_of(&p.cos), id_of(&p.sin)) else { return Ok(false) };
    let ints = |n: &str| id_of(n).and_then(|id| b.values[id].ints.clone());
    let sh = b.values[x].shape.clone();
    let Some(&c) = sh.last() else { return Ok(false) };
    let rank = sh.len() as i64;
    let mut pairs_shape: Vec<i64> = sh[..sh.len() - 1].iter().map(|&d| d as i64).collect();
    pairs_shape.extend([c as i64 / 2, 2]);
    let slice_ok = |s: &[String; 3], start: i64| {
        let [st, en, ax] = [ints(&s[0]), ints(&s[1]), ints(&s[2])];
        st.as_deref() == Some(&[start])
            && en.as_deref() == Some(&[start + 1])
            && matches!(ax.as_deref(), Some(&[a]) if a == rank || a == -1)
    };
    let fits = c % 2 == 0
        && [x, cos, sin].iter().all(|&v| b.values[v].shape == sh && !b.values[v].int)
        && ints(&p.pairs_shape).as_deref() == Some(pairs_shape.as_slice())
        && ints(&p.back_shape).is_some_and(|s| s.iter().map(|&d| d as usize).eq(sh.iter().copied()))
        && slice_ok(&p.even, 0)
        && slice_ok(&p.odd, 1);
    if !fits {
        return Ok(false);
    }
    let pairs = sh.iter().product::<usize>() / 2;
    let out = b.add(&p.out, sh, false);
    b.push(
        fusion,
        &last.name,
        vec![x, cos, sin],
        vec![out],
        vec![],
        Box::new(move |l| Step::Rotary { x: l(x), cos: l(cos), sin: l(sin), out: l(out), pairs }),
    );
    Ok(true)
}

/// Plans a found neighbour-distance chain as one [`Step::Nearest`]; `false` (nothing planned)
/// when its shapes are not the ones the fused kernel takes.
fn plan_nearest(
    b: &mut Builder,
    fusion: &mut Fusion,
    p: &nearest::Pattern,
    last: &NodeProto,
) -> Result<bool, PlanError> {
    let id_of = |b: &Builder, n: &str| b.names.get(n).copied();
    let (Some(f), Some(norms), Some(two), Some(floor), Some(k)) =
        (id_of(b, &p.feats), id_of(b, &p.norms), id_of(b, &p.two), id_of(b, &p.floor), id_of(b, &p.k))
    else {
        return Ok(false);
    };
    let (Some(&[two]), Some(&[floor])) = (b.const_f32(two), b.const_f32(floor)) else { return Ok(false) };
    let Some(&[k]) = b.values[k].ints.as_deref() else { return Ok(false) };
    let (n, c) = match b.values[f].shape.as_slice() {
        &[1, n, c] => (n, c),
        _ => return Ok(false),
    };
    if b.values[norms].shape != [1, n, 1] || k < 1 || k as usize > n || b.values[f].int || b.values[norms].int {
        return Ok(false);
    }
    let shape = nearest::Shape { n, c, k: k as usize, two, floor };
    let out = b.add(&p.out, vec![1, n, k as usize], false);
    let panels = b.temp(shape.panels_len(b.kind.nr()));
    let rows = b.temp(b.threads * shape.rows_len());
    let index = b.temp_index(b.threads * k as usize);
    b.push(
        fusion,
        &last.name,
        vec![f, norms],
        vec![out],
        vec![panels, rows, index],
        Box::new(move |l| Step::Nearest {
            shape,
            feats: l(f),
            norms: l(norms),
            out: l(out),
            panels: l(panels),
            rows: l(rows),
            index: l(index),
        }),
    );
    Ok(true)
}

/// Plans a found attention chain as one [`Step::Attention`]; `false` (nothing planned) when its
/// shapes are not the ones the fused kernel takes.
fn plan_attention(
    b: &mut Builder,
    fusion: &mut Fusion,
    p: &attention::Pattern,
    last: &NodeProto,
) -> Result<bool, PlanError> {
    let id_of = |b: &Builder, n: &str| b.names.get(n).copied();
    let (Some(q), Some(scale_id), Some(split)) = (id_of(b, &p.q), id_of(b, &p.scale), id_of(b, &p.head_shape)) else {
        return Ok(false);
    };
    let Some(&[1, lq, heads, hd]) = b.values[split].ints.as_deref() else { return Ok(false) };
    let (lq, heads, hd) = (lq as usize, heads as usize, hd as usize);
    let c = heads * hd;
    let Some(&[scale]) = b.const_f32(scale_id) else { return Ok(false) };
    if b.values[q].shape != [1, lq, c] || hd == 0 || hd > attention::MAX_HEAD_DIM || b.values[q].int {
        return Ok(false);
    }
    let tokens = attention::View::tokens(heads, hd);
    let source = |b: &Builder, s: &attention::Source, keys: bool| -> Option<(usize, usize, attention::View)> {
        match s {
            attention::Source::Tokens(n) => {
                let id = id_of(b, n)?;
                match b.values[id].shape.as_slice() {
                    &[1, l, cc] if cc == c => Some((id, l, tokens)),
                    _ => None,
                }
            }
            attention::Source::Heads(n) => {
                let id = id_of(b, n)?;
                let sh = b.values[id].shape.as_slice();
                match (keys, sh) {
                    (true, &[1, hh, d, l]) if hh == heads && d == hd => {
                        Some((id, l, attention::View { head: (hd * l) as isize, token: 1, dim: l as isize }))
                    }
                    (false, &[1, hh, l, d]) if hh == heads && d == hd => {
                        Some((id, l, attention::View { head: (l * hd) as isize, token: hd as isize, dim: 1 }))
                    }
                    _ => None,
                }
            }
        }
    };
    let (Some((k, lk, kv)), Some((v, lv, vv))) = (source(b, &p.k, true), source(b, &p.v, false)) else {
        return Ok(false);
    };
    if lk != lv || lk == 0 || b.values[k].int || b.values[v].int {
        return Ok(false);
    }
    let shape = attention::Shape { heads, lq, lk, hd, scale, q: tokens, k: kv, v: vv, out: tokens };
    let out = b.add(&p.out, vec![1, lq, c], false);
    let scratch = b.temp(shape.scratch_per_thread() * b.threads);
    b.push(
        fusion,
        &last.name,
        vec![q, k, v],
        vec![out],
        vec![scratch],
        Box::new(move |l| Step::Attention { shape, q: l(q), k: l(k), v: l(v), out: l(out), scratch: l(scratch) }),
    );
    Ok(true)
}

fn single_reader_open(b: &Builder, fusion: &Fusion, node: &NodeProto, v: usize) -> Option<(usize, FuseCell, bool)> {
    let input = node.input.iter().find(|n| b.names.get(*n) == Some(&v))?;
    if fusion.readers.get(input).copied() != Some(1) {
        return None;
    }
    fusion.open.get(&v).map(|(s, c, conv)| (*s, c.clone(), *conv))
}

/// Folds `Add(product, bias)` or `Add(conv, residual)` into the product's epilogue.
fn try_fuse_add(
    b: &mut Builder,
    fusion: &mut Fusion,
    ins: &[usize],
    out: &[usize],
    out0: &str,
) -> Result<bool, PlanError> {
    for (p, other) in [(ins[0], ins[1]), (ins[1], ins[0])] {
        let Some((step, cell, conv)) = fusion.open.get(&p).map(|(s, c, k)| (*s, c.clone(), *k)) else { continue };
        let name = b.names.iter().find(|(_, id)| **id == p).map(|(n, _)| n.clone());
        if name.and_then(|n| fusion.readers.get(&n).copied()) != Some(1) {
            continue;
        }
        if b.values[p].shape != out || cell.borrow().relu {
            continue;
        }
        let oshape = &b.values[other].shape;
        let fused = if conv {
            // Residual: same shape, already computed when the convolution runs.
            let ready = fusion.produced_at.get(&root(&b.values, other)).is_none_or(|&s| s < step);
            if oshape == out && ready && cell.borrow().residual.is_none() {
                cell.borrow_mut().residual = Some(other);
                b.steps[step].ins.push(other);
                true
            } else {
                false
            }
        } else {
            // Bias: a constant over the last axis; then a residual of the output's shape, already
            // computed when the product runs (added after the bias, as the graph does).
            let n = *out.last().unwrap_or(&0);
            let is_bias = b.const_f32(other).is_some_and(|c| c.len() == n) && oshape.last() == Some(&n);
            let ready = fusion.produced_at.get(&root(&b.values, other)).is_none_or(|&s| s < step);
            let takes = {
                let f = cell.borrow();
                f.takes_residual && f.residual.is_none() && !b.values[other].int
            };
            if is_bias && cell.borrow().bias.is_none() && cell.borrow().residual.is_none() {
                cell.borrow_mut().bias = Some(other);
                b.steps[step].ins.push(other);
                true
            } else if !is_bias && oshape == out && ready && takes {
                cell.borrow_mut().residual = Some(other);
                b.steps[step].ins.push(other);
                true
            } else {
                false
            }
        };
        if fused {
            let id = b.alias(p, out0, out.to_vec());
            fusion.open.remove(&p);
            fusion.open.insert(id, (step, cell, conv));
            return Ok(true);
        }
    }
    Ok(false)
}

#[allow(clippy::too_many_arguments)]
fn copy_step(
    b: &mut Builder,
    fusion: &mut Fusion,
    name: &str,
    src: usize,
    offset: isize,
    out: &[usize],
    src_strides: [isize; MAX_RANK],
    out0: &str,
) -> Result<(), PlanError> {
    if out.len() > MAX_RANK {
        return Err(PlanError::Node {
            node: name.into(),
            op: "copy".into(),
            reason: format!("rank {} above {MAX_RANK}", out.len()),
        });
    }
    let mut sh = [1usize; MAX_RANK];
    sh[..out.len()].copy_from_slice(out);
    let (mut s, mut d) = (src_strides, contiguous(out));
    let rank = coalesce(&mut sh, out.len().max(1), &mut [&mut s, &mut d]);
    let k = Copy { shape: sh, rank, src: s, dst: d };
    let int = b.values[src].int;
    let id = b.add(out0, out.to_vec(), int);
    if int {
        return Err(PlanError::Node {
            node: name.into(),
            op: "copy".into(),
            reason: "i64 copies are not planned".into(),
        });
    }
    b.push(
        fusion,
        name,
        vec![src],
        vec![id],
        vec![],
        Box::new(move |l| Step::Copy { k, src: l(src), src_offset: offset, dst: l(id) }),
    );
    Ok(())
}

/// Below this many input channels a 3x3 convolution stays on im2col: the 16 Winograd products
/// are then too shallow (depth = channels) to pay for writing and reading them (measured on the
/// CLIP stem: 32 -> 64 channels at 128x128 took 10.3 ms by Winograd, 5.4 ms by im2col).
const WINOGRAD_MIN_CHANNELS: usize = 64;

fn plan_conv(b: &mut Builder, fusion: &mut Fusion, node: &NodeProto, ins: &[usize], out0: &str) -> Result<(), String> {
    if ins.len() < 2 {
        return Err("needs input and weights".into());
    }
    let xs = b.values[ins[0]].shape.clone();
    let ws = b.values[ins[1]].shape.clone();
    if xs.len() != 4 || ws.len() != 4 {
        return Err(format!("2-D convolution only, input {xs:?} weights {ws:?}"));
    }
    if attr_i(node, "group", 1) != 1 {
        return Err("grouped convolution is not planned".into());
    }
    if attr_ints(node, "dilations").is_some_and(|d| d.iter().any(|&x| x != 1)) {
        return Err("dilated convolution is not planned".into());
    }
    if attr(node, "auto_pad").is_some_and(|a| !a.s.is_empty() && a.s != b"NOTSET") {
        return Err("auto_pad is not planned: export explicit pads".into());
    }
    let weights = b.const_f32(ins[1]).ok_or("weights must be a constant")?.to_vec();
    let (cout, cin, kh, kw) = (ws[0], ws[1], ws[2], ws[3]);
    if xs[1] != cin {
        return Err(format!("input has {} channels, weights expect {cin}", xs[1]));
    }
    let st = attr_ints(node, "strides").unwrap_or(vec![1, 1]);
    let pads = attr_ints(node, "pads").unwrap_or(vec![0, 0, 0, 0]);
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
        let mut conv = Winograd::new(b.kind, &weights, cout, cin, h, w);
        conv.narrow_for(b.kind);
        conv.plan_blocks(b.threads, conv.nr);
        // Blocked, every pool thread works in its own block of the buffers.
        let copies = if conv.blocked() { b.threads } else { 1 };
        let id = b.add(out0, vec![batch, cout, ho, wo], false);
        let transformed = b.temp(copies * conv.transformed_len(conv.nr));
        let products = b.temp(copies * conv.products_len());
        let x = ins[0];
        push_conv(b, fusion, &node.name, x, bias, id, vec![transformed, products], move |f, l| Step::Winograd {
            conv,
            batch,
            bias: bias.map(l),
            relu: f.relu,
            x: l(x),
            out: l(id),
            transformed: l(transformed),
            products: l(products),
            residual: f.residual.map(l),
        });
        return Ok(());
    }
    let packed = Packed::lhs(b.kind, &weights, cout, cin * kh * kw);
    let direct = kh == 1 && kw == 1 && shape.stride == [1, 1] && pads.iter().all(|&p| p == 0);
    let id = b.add(out0, vec![batch, cout, ho, wo], false);
    let x = ins[0];
    push_conv(b, fusion, &node.name, x, bias, id, vec![], move |f, l| Step::Conv {
        shape,
        batch,
        cout,
        weights: packed,
        bias: bias.map(l),
        relu: f.relu,
        x: l(x),
        out: l(id),
        direct,
        residual: f.residual.map(l),
    });
    Ok(())
}

/// Pushes a convolution step (input `x`, optional `bias`, output `out`) that a later ReLU or
/// shortcut Add may fold into: `make` builds it with what was folded.
#[allow(clippy::too_many_arguments)]
fn push_conv(
    b: &mut Builder,
    fusion: &mut Fusion,
    name: &str,
    x: usize,
    bias: Option<usize>,
    out: usize,
    temps: Vec<usize>,
    make: impl FnOnce(&Fuse, &dyn Fn(usize) -> Loc) -> Step + 'static,
) {
    let cell = FuseCell::default();
    let flags = cell.clone();
    let mut step_ins = vec![x];
    step_ins.extend(bias);
    let step = b.push(fusion, name, step_ins, vec![out], temps, Box::new(move |l| make(&flags.borrow(), l)));
    fusion.open.insert(out, (step, cell, true));
}

fn plan_matmul(
    b: &mut Builder,
    fusion: &mut Fusion,
    node: &NodeProto,
    ins: &[usize],
    out0: &str,
) -> Result<(), String> {
    if ins.len() < 2 {
        return Err("needs two inputs".into());
    }
    let (sa, sb) = (b.values[ins[0]].shape.clone(), b.values[ins[1]].shape.clone());
    if sa.len() < 2 || sb.len() < 2 {
        return Err(format!("rank-1 operands are not planned ({sa:?} x {sb:?})"));
    }
    let (m, k) = (sa[sa.len() - 2], sa[sa.len() - 1]);
    let (k2, n) = (sb[sb.len() - 2], sb[sb.len() - 1]);
    if k != k2 {
        return Err(format!("inner dimensions differ: {sa:?} x {sb:?}"));
    }
    let (ba, bb) = (&sa[..sa.len() - 2], &sb[..sb.len() - 2]);
    let batch = broadcast_shape(ba, bb).ok_or(format!("batch dimensions do not broadcast: {sa:?} x {sb:?}"))?;
    if batch.len() > 4 {
        return Err("more than 4 batch dimensions".into());
    }
    let mut out = batch.clone();
    out.extend([m, n]);
    let batches: usize = batch.iter().product();
    let b_const_2d = bb.iter().all(|&d| d == 1) && b.const_f32(ins[1]).is_some();
    let (x, y) = (ins[0], ins[1]);
    let id = b.add(out0, out.clone(), false);
    let cell = FuseCell::default();
    let flags = cell.clone();
    let kind = b.kind;
    let folded = b_const_2d && ba.iter().product::<usize>() == batches;
    cell.borrow_mut().takes_residual = folded;
    let step = if folded {
        // Weights on the right: fold the batch into the rows, pack once.
        let packed = Packed::rhs(kind, b.const_f32(y).ok_or("weights vanished")?, k, n);
        let rows = batches * m;
        b.push(
            fusion,
            &node.name,
            vec![x],
            vec![id],
            vec![],
            Box::new(move |l| {
                let f = flags.borrow();
                Step::MatMul {
                    m: rows,
                    n,
                    k,
                    a: MatOperand::Strided { loc: l(x), outer: k as isize, depth: 1 },
                    b: MatOperand::Packed(packed),
                    c: l(id),
                    batch: [1; 4],
                    strides: [[0; 4]; 3],
                    col_bias: f.bias.map(l),
                    residual: f.residual.map(l),
                    relu: f.relu,
                    groups: None,
                }
            }),
        )
    } else {
        let pad = |s: &[usize]| {
            let mut p = vec![1usize; batch.len() - s.len()];
            p.extend_from_slice(s);
            p
        };
        let (pa, pb) = (pad(ba), pad(bb));
        let (ca, cb, cc) = (contiguous(&pa), contiguous(&pb), contiguous(&batch));
        let mut dims = [1usize; 4];
        let mut strides = [[0isize; 4]; 3];
        let lead = 4 - batch.len();
        for i in 0..batch.len() {
            dims[lead + i] = batch[i];
            strides[0][lead + i] = if pa[i] == 1 && batch[i] != 1 { 0 } else { ca[i] * (m * k) as isize };
            strides[1][lead + i] = if pb[i] == 1 && batch[i] != 1 { 0 } else { cb[i] * (k * n) as isize };
            strides[2][lead + i] = cc[i] * (m * n) as isize;
        }
        b.push(
            fusion,
            &node.name,
            vec![x, y],
            vec![id],
            vec![],
            Box::new(move |l| {
                let f = flags.borrow();
                Step::MatMul {
                    m,
                    n,
                    k,
                    a: MatOperand::Strided { loc: l(x), outer: k as isize, depth: 1 },
                    b: MatOperand::Strided { loc: l(y), outer: 1, depth: n as isize },
                    c: l(id),
                    batch: dims,
                    strides,
                    col_bias: f.bias.map(l),
                    residual: None,
                    relu: f.relu,
                    groups: None,
                }
            }),
        )
    };
    fusion.open.insert(id, (step, cell, false));
    Ok(())
}

impl Step {
    /// Multiply-adds of one run of this step in the model's count (a Winograd convolution counts
    /// the convolution's, not the fewer it does), for GFLOP/s in profiles.
    pub(crate) fn macs(&self) -> u64 {
        match self {
            // A grouped product's padding columns are not the model's.
            Step::MatMul { m, k, groups: Some((_, cols, outs)), .. } => (m * cols * outs.len() * k) as u64,
            Step::MatMul { m, n, k, batch, .. } => (m * n * k * batch.iter().product::<usize>()) as u64,
            Step::Conv { shape, batch, cout, .. } => {
                (batch * cout * shape.cin * shape.k[0] * shape.k[1] * shape.ho * shape.wo) as u64
            }
            Step::Winograd { conv, batch, .. } => (batch * conv.cout * conv.cin * 9 * conv.h * conv.w) as u64,
            Step::Attention { shape, .. } => shape.macs(),
            Step::Nearest { shape, .. } => (shape.n * shape.n * shape.c) as u64,
            _ => 0,
        }
    }

    /// A short name of the kernel, for profiles.
    pub(crate) fn kind(&self) -> &'static str {
        match self {
            Step::MatMul { .. } => "matmul",
            Step::Conv { .. } => "conv",
            Step::Winograd { .. } => "conv_winograd",
            Step::Binary { .. } => "binary",
            Step::Unary { .. } => "unary",
            Step::Softmax { .. } => "softmax",
            Step::LayerNorm { .. } => "layer_norm",
            Step::Copy { .. } => "copy",
            Step::Concat { .. } => "concat",
            Step::ReduceSum { .. } => "reduce_sum",
            Step::TopK { .. } => "top_k",
            Step::Gather { .. } => "gather",
            Step::AveragePool { .. } => "average_pool",
            Step::Attention { .. } => "attention",
            Step::Nearest { .. } => "nearest",
            Step::Rotary { .. } => "rotary",
        }
    }
}

impl MatOperand {
    /// Where a strided operand lives (a packed one has no location: `Arena(0)`).
    pub(crate) fn loc(&self) -> Loc {
        match self {
            MatOperand::Strided { loc, .. } => *loc,
            MatOperand::Packed(_) => Loc::Arena(0),
        }
    }
}

/// The operand of one product in a batch: `base` is the resolved location of a strided operand.
pub(crate) fn operand(op: &MatOperand, base: *const f32, offset: isize) -> Operand<'_> {
    match op {
        MatOperand::Packed(p) => Operand::Packed(p),
        MatOperand::Strided { outer, depth, .. } => {
            // SAFETY: offsets were computed from the planned shapes of this operand.
            Operand::Strided { ptr: unsafe { base.offset(offset) }, outer: *outer, depth: *depth }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::pb::{GraphProto, NodeProto, ValueInfoProto};

    fn model(op: &str, attrs: Vec<pb::AttributeProto>) -> ModelProto {
        let node = NodeProto {
            name: "block/odd_node".into(),
            op_type: op.into(),
            input: vec!["x".into()],
            output: vec!["y".into()],
            attribute: attrs,
            ..Default::default()
        };
        let graph = GraphProto {
            node: vec![node],
            output: vec![ValueInfoProto { name: "y".into(), ..Default::default() }],
            ..Default::default()
        };
        ModelProto { graph: Some(graph), ..Default::default() }
    }

    #[test]
    fn an_operator_without_kernel_is_a_load_error_naming_node_and_op() {
        let err =
            compile(&model("Erf", vec![]), &[("x".into(), vec![1, 4])], &[], KernelKind::Portable, 1).unwrap_err();
        assert_eq!(err, PlanError::Unsupported { node: "block/odd_node".into(), op: "Erf".into() });
        let msg = err.to_string();
        assert!(msg.contains("block/odd_node") && msg.contains("Erf"), "{msg}");
    }

    #[test]
    fn an_attribute_without_kernel_is_a_load_error_naming_it() {
        let axis = pb::AttributeProto { name: "axis".into(), i: 0, ..Default::default() };
        let err = compile(&model("Softmax", vec![axis]), &[("x".into(), vec![2, 4])], &[], KernelKind::Portable, 1)
            .unwrap_err();
        assert!(
            matches!(&err, PlanError::Node { node, reason, .. } if node == "block/odd_node" && reason.contains("last axis")),
            "{err}"
        );
    }

    #[test]
    fn steps_reading_no_varying_input_are_skipped_and_their_outputs_kept() {
        // x -> neg -> e -> sin -> f (varying); c -> cos -> s2 (invariant); f + s2 -> neg -> sin
        // -> neg -> y (varying). s2 must be placed apart from everything: by lifetime alone it
        // takes e's space (e dies once f is made), and a second run, which skips cos but writes e
        // again, would then read e as s2.
        let n = |op: &str, i: &[&str], o: &str| NodeProto {
            name: o.into(),
            op_type: op.into(),
            input: i.iter().map(|s| s.to_string()).collect(),
            output: vec![o.into()],
            ..Default::default()
        };
        let graph = GraphProto {
            node: vec![
                n("Neg", &["x"], "e"),
                n("Sin", &["e"], "f"),
                n("Cos", &["c"], "s2"),
                n("Add", &["f", "s2"], "a"),
                n("Neg", &["a"], "b"),
                n("Sin", &["b"], "d"),
                n("Neg", &["d"], "y"),
            ],
            output: vec![ValueInfoProto { name: "y".into(), ..Default::default() }],
            ..Default::default()
        };
        let m = ModelProto { graph: Some(graph), ..Default::default() };
        let inputs = [("x".to_string(), vec![500]), ("c".to_string(), vec![500])];
        let plan = compile(&m, &inputs, &["x"], KernelKind::Portable, 1).unwrap();
        assert_eq!(plan.invariant, [false, false, true, false, false, false, false]);
        assert!(compile(&m, &inputs, &[], KernelKind::Portable, 1).unwrap().invariant.iter().all(|&i| !i));
        let threads = crate::native::Threads::new(1, false, KernelKind::Portable).unwrap();
        let mut g = crate::native::NativeGraph::new(&m, &inputs, &["x"], threads).unwrap();
        let c: Vec<f32> = (0..500).map(|i| i as f32 * 0.01).collect();
        let want =
            |x: &[f32]| -> Vec<f32> { x.iter().zip(&c).map(|(x, c)| -(-((-x).sin() + c.cos())).sin()).collect() };
        g.input_mut(1).copy_from_slice(&c);
        for (round, shift) in [0.0f32, 0.5, -2.0].into_iter().enumerate() {
            let x: Vec<f32> = (0..500).map(|i| i as f32 * 0.003 + shift).collect();
            g.input_mut(0).copy_from_slice(&x);
            if round == 0 { g.run() } else { g.run_again() }.unwrap();
            assert_eq!(g.output(0), &want(&x)[..], "round {round}");
        }
    }

    #[test]
    fn values_that_die_share_arena_space() {
        // x -> relu -> neg -> relu -> y: four values of 1000, but only two are ever alive at once
        // besides the graph input and output.
        let n = |name: &str, op: &str, i: &str, o: &str| NodeProto {
            name: name.into(),
            op_type: op.into(),
            input: vec![i.into()],
            output: vec![o.into()],
            ..Default::default()
        };
        let graph = GraphProto {
            node: vec![
                n("a", "Neg", "x", "t1"),
                n("b", "Sin", "t1", "t2"),
                n("c", "Cos", "t2", "t3"),
                n("d", "Neg", "t3", "y"),
            ],
            output: vec![ValueInfoProto { name: "y".into(), ..Default::default() }],
            ..Default::default()
        };
        let m = ModelProto { graph: Some(graph), ..Default::default() };
        let plan = compile(&m, &[("x".into(), vec![1000])], &[], KernelKind::Portable, 1).unwrap();
        assert_eq!(plan.steps.len(), 4);
        // input + output + two temporaries alternating, 16-float aligned
        assert!(plan.arena_len <= 4 * 1008, "arena {} floats", plan.arena_len);
    }
}
