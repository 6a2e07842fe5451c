//! Compiling one ONNX graph of an artifact into a static plan: concrete shapes for every value,
//! each node lowered into steps by its op (`super::ops`), fusion of a node into the step before
//! it, and one arena with offsets assigned by lifetime (`allocate`).
//!
//! The planner reads the same `ModelProto` tract checked (see `artifact::tract`); it accepts the
//! operator set the exporter writes and refuses anything else at load with the node's name and op,
//! never at run time.

use std::collections::HashMap;

use tract_onnx::pb::{self, ModelProto, NodeProto, TensorProto};

use super::arena::{FreeList, Loc};
use super::chains::GraphIndex;
use super::isa::KernelKind;
use super::kernels::{MAX_RANK, contiguous};
use super::ops::{self, Folded, Step, attention, matmul, nearest, rotary, view};
use super::panel::WeightPrecision;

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

/// A compiled graph: steps, where inputs and outputs live, the arena sizes and the constants.
#[derive(Debug)]
pub(crate) struct Plan {
    /// Each step with its node's name (shared, so a run-time error can name it without allocating).
    pub(crate) steps: Vec<(std::sync::Arc<str>, Step)>,
    /// Per step: it reads none of the inputs named varying at compile, so a run after the first
    /// (with only those inputs changed) may skip it; its outputs are kept for the later runs.
    pub(crate) invariant: Vec<bool>,
    pub(crate) inputs: Vec<(String, Loc, usize)>,
    pub(crate) outputs: Vec<(String, Loc, usize)>,
    pub(crate) arena_len: usize,
    pub(crate) index_len: usize,
    pub(crate) consts: Vec<Vec<f32>>,
    /// The draft it was placed from: every value, and each step's operands by value id.
    values: Vec<Value>,
    operands: Vec<Operands>,
    input_ids: Vec<usize>,
    output_ids: Vec<(String, usize)>,
}

impl Plan {
    /// The plan as it was drafted, before placement: its size, its inputs and outputs as values,
    /// then one line per step in run order (index, kernel, multiply-adds, what it writes and
    /// reads, what its epilogue runs, the temporaries it uses, the ONNX node), each value as `v<id>[shape]`
    /// (`v<id>=v<root>` for a view).
    pub(crate) fn describe_draft(&self) -> String {
        let steps: Vec<(&str, &Step, &Operands)> =
            self.steps.iter().zip(&self.operands).map(|((n, s), o)| (&**n, s, o)).collect();
        draft_text(&self.values, &self.input_ids, &self.output_ids, &steps)
    }

    /// Multiply-adds of one run in the model's count, for GFLOP/s.
    pub(crate) fn macs(&self) -> u64 {
        self.steps.iter().map(|(_, s)| s.macs()).sum()
    }

    /// The plan as text: its size, where each input and output lives, then one line per step in
    /// run order (index, kernel, multiply-adds, `skip` when a run again reuses its outputs, the
    /// ONNX node it runs, the last of a fused chain).
    pub(crate) fn describe(&self) -> String {
        use std::fmt::Write as _;
        let loc = |l: Loc, len: usize| match l {
            Loc::Arena(o) => format!("arena[{o}..{}]", o + len),
            Loc::Const(c) => format!("constant {c} ({len} values)"),
            Loc::Index(o) => format!("index[{o}..{}]", o + len),
            Loc::Value(v) => format!("unplaced value {v}"),
        };
        let mut out = String::new();
        let skipped = self.invariant.iter().filter(|&&i| i).count();
        let const_values: usize = self.consts.iter().map(Vec::len).sum();
        // Writing to a String cannot fail.
        let _ = writeln!(
            out,
            "{} steps ({skipped} skipped on a run again), {} multiply-adds; arena {} f32 + {} i64, {} constants ({const_values} f32)",
            self.steps.len(),
            self.macs(),
            self.arena_len,
            self.index_len,
            self.consts.len()
        );
        for (name, l, len) in &self.inputs {
            let _ = writeln!(out, "input  {name}: {}", loc(*l, *len));
        }
        for (name, l, len) in &self.outputs {
            let _ = writeln!(out, "output {name}: {}", loc(*l, *len));
        }
        for (i, ((name, step), &inv)) in self.steps.iter().zip(&self.invariant).enumerate() {
            let _ = writeln!(
                out,
                "{i:>4} {:<16} {:>12} {:<4} {name}",
                step.kind(),
                step.macs(),
                if inv { "skip" } else { "" }
            );
        }
        out
    }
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

/// The values a step reads, writes and uses while it runs, by id (kept in the plan to print it
/// as drafted).
#[derive(Debug, Clone)]
pub(crate) struct Operands {
    pub(crate) ins: Vec<usize>,
    pub(crate) outs: Vec<usize>,
    pub(crate) temps: Vec<usize>,
}

/// A graph lowered into steps over value ids, before placement: what lowering and fusion
/// decided, which [`Draft::allocate`] turns into a [`Plan`].
#[derive(Debug)]
pub(crate) struct Draft {
    b: Builder,
    inputs: Vec<usize>,
    /// The inputs that change between runs (see [`compile`]).
    varying: Vec<usize>,
    outputs: Vec<(String, usize)>,
}

impl Draft {
    /// Places every value: see [`allocate`].
    pub(crate) fn allocate(self) -> Result<Plan, PlanError> {
        allocate(self.b, &self.inputs, &self.varying, &self.outputs)
    }
}

/// The text of a draft (see [`Plan::describe_draft`]).
fn draft_text(
    values: &[Value],
    inputs: &[usize],
    outputs: &[(String, usize)],
    steps: &[(&str, &Step, &Operands)],
) -> String {
    use std::fmt::Write as _;
    let value = |v: usize| {
        let r = root(values, v);
        let dims: Vec<String> = values[v].shape.iter().map(usize::to_string).collect();
        let kind = if values[v].int { " i64" } else { "" };
        if r == v { format!("v{v}[{}{kind}]", dims.join("x")) } else { format!("v{v}=v{r}[{}{kind}]", dims.join("x")) }
    };
    let list = |vs: &[usize]| vs.iter().map(|&v| value(v)).collect::<Vec<_>>().join(", ");
    let macs: u64 = steps.iter().map(|(_, s, _)| s.macs()).sum();
    let mut out = String::new();
    // Writing to a String cannot fail.
    let _ = writeln!(out, "{} steps, {macs} multiply-adds, {} values", steps.len(), values.len());
    let ins: Vec<usize> = inputs.to_vec();
    let _ = writeln!(out, "inputs  {}", list(&ins));
    let outs: Vec<usize> = outputs.iter().map(|(_, v)| *v).collect();
    let _ = writeln!(out, "outputs {}", list(&outs));
    for (i, (name, step, ops)) in steps.iter().enumerate() {
        let temps = if ops.temps.is_empty() { String::new() } else { format!(" temps {}", list(&ops.temps)) };
        // What the epilogue runs, in its order (its bias and residual are among the inputs).
        let fold = step.folded().map_or(String::new(), |f| {
            let parts: Vec<&str> = [(f.bias.is_some(), "bias"), (f.residual.is_some(), "residual"), (f.relu, "relu")]
                .into_iter()
                .filter_map(|(on, what)| on.then_some(what))
                .collect();
            if parts.is_empty() { String::new() } else { format!(" + {}", parts.join(" + ")) }
        });
        let _ = writeln!(
            out,
            "{i:>4} {:<16} {:>12} {} <- {}{fold}{temps}  {name}",
            step.kind(),
            step.macs(),
            list(&ops.outs),
            list(&ops.ins)
        );
    }
    out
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
    /// How products store their weights: int8 plans 1x1 convolutions as [`ConvInt8`](super::ops::conv_int8::ConvInt8).
    pub(crate) weights: WeightPrecision,
}

impl Builder {
    pub(crate) fn add(&mut self, name: &str, shape: Vec<usize>, int: bool) -> usize {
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

/// Plans `model` for `input_shapes`, to run on `threads` pool threads with `kind`'s kernels. The
/// inputs named in `varying` are the only ones that change between some runs (the denoiser's
/// noisy trajectory and time across the Euler loop): steps that read none of them, directly or
/// through other steps, are marked [`Plan::invariant`]. With no name given, no step is.
pub(crate) fn compile(
    model: &ModelProto,
    input_shapes: &[(String, Vec<usize>)],
    varying: &[&str],
    kind: KernelKind,
    threads: usize,
    weights: WeightPrecision,
) -> Result<Plan, PlanError> {
    draft(model, input_shapes, varying, kind, threads, weights)?.allocate()
}

/// Lowers `model` into a [`Draft`]: every node into steps by its op, fused chains and
/// projection groups as one step, later nodes folded into products and convolutions. Arguments
/// as [`compile`].
pub(crate) fn draft(
    model: &ModelProto,
    input_shapes: &[(String, Vec<usize>)],
    varying: &[&str],
    kind: KernelKind,
    threads: usize,
    weights: WeightPrecision,
) -> Result<Draft, PlanError> {
    let graph = model.graph.as_ref().ok_or_else(|| PlanError::Graph("ONNX model has no graph".into()))?;
    let mut b = Builder {
        values: Vec::new(),
        names: HashMap::new(),
        consts: Vec::new(),
        steps: Vec::new(),
        kind,
        threads: threads.max(1),
        weights,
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
    let mut fusion = Fusion::new(graph);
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
    let groups: Vec<Vec<(usize, usize)>> = matmul::projection_groups(graph)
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
            if matmul::lower_projections(&mut b, &mut fusion, &groups[gi], graph)? {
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
                Chain::Attention(p) => attention::lower_chain(&mut b, &mut fusion, p, node)?,
                Chain::Nearest(p) => nearest::lower_chain(&mut b, &mut fusion, p, node)?,
                Chain::Rotary(p) => rotary::lower_chain(&mut b, &mut fusion, p, node)?,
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
    Ok(Draft { b, inputs, varying, outputs })
}

/// The value `id` is a view of (itself when it is none).
pub(crate) fn root(values: &[Value], mut id: usize) -> usize {
    while let Some(r) = values[id].alias_of {
        id = r;
    }
    id
}

/// Lifetimes and offsets: a value lives from the step that writes it to the last step that reads
/// it (or any alias of it); graph inputs and outputs live for the whole run. Offsets by first fit
/// ([`FreeList`]), 16-float aligned.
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
    let mut arena = FreeList::default();
    let mut index_top = 0usize;
    for &v in inputs {
        let off = arena.place(b.values[v].len());
        b.values[v].loc = Some(Loc::Arena(off));
    }
    for &v in &kept {
        let len = b.values[v].len();
        b.values[v].loc = Some(if b.values[v].int {
            index_top += len;
            Loc::Index(index_top - len)
        } else {
            Loc::Arena(arena.place(len))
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
                let off = arena.place(len);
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
                arena.release(off, b.values[r].len());
            }
        }
    }
    // Values never read (outputs of a node nobody uses) were placed and released like others.
    let loc_of = |values: &[Value], v: usize| -> Loc {
        let r = root(values, v);
        values[r].loc.unwrap_or(Loc::Arena(0))
    };
    let mut steps = Vec::with_capacity(b.steps.len());
    let mut operands = Vec::with_capacity(b.steps.len());
    for d in b.steps {
        let DraftStep { name, mut step, ins, outs, temps } = d;
        step.locs(&mut |l| {
            if let Loc::Value(v) = *l {
                *l = loc_of(&b.values, v);
            }
        });
        steps.push((std::sync::Arc::from(name), step));
        operands.push(Operands { ins, outs, temps });
    }
    let io = |v: usize| (loc_of(&b.values, v), b.values[v].len());
    let name_of = |v: usize| b.names.iter().find(|&(_, &id)| id == v).map(|(n, _)| n.clone()).unwrap_or_default();
    Ok(Plan {
        invariant,
        steps,
        inputs: inputs
            .iter()
            .map(|&v| {
                let (l, len) = io(v);
                (name_of(v), l, len)
            })
            .collect(),
        outputs: outputs
            .iter()
            .map(|(name, v)| {
                let (l, len) = io(*v);
                (name.clone(), l, len)
            })
            .collect(),
        arena_len: arena.end(),
        index_len: index_top.max(1),
        consts: b.consts,
        values: b.values,
        operands,
        input_ids: inputs.to_vec(),
        output_ids: outputs.to_vec(),
    })
}

/// A product or convolution a later node may still fold into: its step, and what it can take
/// (its epilogue, [`Folded`], is in the step itself).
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
    produced_at: HashMap<usize, usize>,
    readers: GraphIndex<'g>,
    /// Output value of a fusable product or convolution -> its step.
    pub(crate) open: HashMap<usize, Open>,
}

impl<'g> Fusion<'g> {
    fn new(graph: &'g pb::GraphProto) -> Self {
        Self { produced_at: HashMap::new(), readers: GraphIndex::new(graph), open: HashMap::new() }
    }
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
    fn folded(&mut self, s: usize) -> Option<&mut Folded> {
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
    fn new(b: &Builder, node: &'a NodeProto) -> Result<Self, PlanError> {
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

/// Lowers one node by its operator type (see [`ops::lowering`]); views (Identity, Reshape) are
/// no step and are lowered by [`view::lower`].
fn plan_node(b: &mut Builder, fusion: &mut Fusion<'_>, node: &NodeProto) -> Result<(), PlanError> {
    let n = Node::new(b, node)?;
    match node.op_type.as_str() {
        "Identity" | "Reshape" => view::lower(b, fusion, &n),
        op => match ops::lowering(op) {
            Some(lower) => lower(b, fusion, &n),
            None => Err(PlanError::Unsupported { node: node.name.clone(), op: node.op_type.clone() }),
        },
    }
}

/// A chain of nodes the plan runs as one fused step.
enum Chain {
    Attention(attention::Pattern),
    Nearest(nearest::Pattern),
    Rotary(rotary::Pattern),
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
        let err = compile(
            &model("Erf", vec![]),
            &[("x".into(), vec![1, 4])],
            &[],
            KernelKind::Portable,
            1,
            WeightPrecision::F32,
        )
        .unwrap_err();
        assert_eq!(err, PlanError::Unsupported { node: "block/odd_node".into(), op: "Erf".into() });
        let msg = err.to_string();
        assert!(msg.contains("block/odd_node") && msg.contains("Erf"), "{msg}");
    }

    #[test]
    fn an_attribute_without_kernel_is_a_load_error_naming_it() {
        let axis = pb::AttributeProto { name: "axis".into(), i: 0, ..Default::default() };
        let err = compile(
            &model("Softmax", vec![axis]),
            &[("x".into(), vec![2, 4])],
            &[],
            KernelKind::Portable,
            1,
            WeightPrecision::F32,
        )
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
        let plan = compile(&m, &inputs, &["x"], KernelKind::Portable, 1, WeightPrecision::F32).unwrap();
        assert_eq!(plan.invariant, [false, false, true, false, false, false, false]);
        let text = plan.describe();
        assert!(text.starts_with("7 steps (1 skipped on a run again)"), "{text}");
        let skipped: Vec<&str> = text.lines().filter(|l| l.split_whitespace().nth(3) == Some("skip")).collect();
        assert!(skipped.len() == 1 && skipped[0].ends_with(" s2"), "the Cos step, by its node: {text}");
        assert!(
            compile(&m, &inputs, &[], KernelKind::Portable, 1, WeightPrecision::F32)
                .unwrap()
                .invariant
                .iter()
                .all(|&i| !i)
        );
        let threads =
            crate::native::Threads::new(1, false, KernelKind::Portable, crate::native::WeightPrecision::F32).unwrap();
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
    fn a_draft_shows_the_fused_product_over_value_ids_and_placement_keeps_it() {
        // y = relu(x W + c): the Add and the ReLU fold into the product's epilogue, one step.
        let init = |name: &str, dims: Vec<i64>, v: Vec<f32>| TensorProto {
            name: name.into(),
            dims,
            data_type: 1,
            float_data: v,
            ..Default::default()
        };
        let n = |name: &str, op: &str, i: [&str; 2], o: &str| NodeProto {
            name: name.into(),
            op_type: op.into(),
            input: i.iter().filter(|s| !s.is_empty()).map(|s| s.to_string()).collect(),
            output: vec![o.into()],
            ..Default::default()
        };
        let graph = GraphProto {
            initializer: vec![
                init("w", vec![4, 3], (0..12).map(|i| i as f32).collect()),
                init("c", vec![3], vec![1.0; 3]),
            ],
            node: vec![
                n("mm", "MatMul", ["x", "w"], "p"),
                n("bias", "Add", ["p", "c"], "q"),
                n("act", "Relu", ["q", ""], "y"),
            ],
            output: vec![ValueInfoProto { name: "y".into(), ..Default::default() }],
            ..Default::default()
        };
        let m = ModelProto { graph: Some(graph), ..Default::default() };
        let inputs = [("x".to_string(), vec![2, 4])];
        let d = draft(&m, &inputs, &[], KernelKind::Portable, 1, WeightPrecision::F32).unwrap();
        assert_eq!(d.b.steps.len(), 1, "{:?}", d.b.steps);
        let folded = *d.b.steps[0].step.folded().unwrap();
        assert_eq!(folded, Folded { relu: true, bias: Some(Loc::Value(1)), residual: None });
        let mut plan = d.allocate().unwrap();
        // Values: w 0, c 1, x 2, p 3, q 4 (a view of p), y 5 (a view of q).
        assert_eq!(
            plan.describe_draft(),
            "1 steps, 24 multiply-adds, 6 values\n\
             inputs  v2[2x4]\n\
             outputs v5=v3[2x3]\n   \
             0 matmul                     24 v3[2x3] <- v2[2x4], v1[3] + bias + relu  mm\n"
        );
        let (_, step) = &mut plan.steps[0];
        assert_eq!(*step.folded().unwrap(), Folded { relu: true, bias: Some(Loc::Const(1)), residual: None });
        let mut placed = Vec::new();
        step.locs(&mut |l| placed.push(*l));
        assert!(placed.iter().all(|l| !matches!(l, Loc::Value(_))), "{placed:?}");
        let threads =
            crate::native::Threads::new(1, false, KernelKind::Portable, crate::native::WeightPrecision::F32).unwrap();
        let mut g = crate::native::NativeGraph::new(&m, &inputs, &[], threads).unwrap();
        g.input_mut(0).copy_from_slice(&[1.0, -1.0, 0.5, -2.0, 0.0, 0.0, 0.0, 0.0]);
        g.run().unwrap();
        // Row 0: x W = [1*0-1*3+0.5*6-2*9, ..] = [-18, -19.5, -21] + 1 -> 0 after the ReLU.
        assert_eq!(g.output(0), &[0.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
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
        let plan =
            compile(&m, &[("x".into(), vec![1000])], &[], KernelKind::Portable, 1, WeightPrecision::F32).unwrap();
        assert_eq!(plan.steps.len(), 4);
        // input + output + two temporaries alternating, 16-float aligned
        assert!(plan.arena_len <= 4 * 1008, "arena {} floats", plan.arena_len);
        let text = plan.describe();
        let lines: Vec<&str> = text.lines().collect();
        assert!(lines[0].starts_with("4 steps (0 skipped on a run again)"), "{text}");
        assert!(lines[1].starts_with("input  x: arena[0..1000]"), "{text}");
        assert!(lines[2].starts_with("output y: arena["), "{text}");
        let steps: Vec<(&str, &str)> = lines[3..]
            .iter()
            .map(|l| {
                let w: Vec<&str> = l.split_whitespace().collect();
                (w[1], *w.last().unwrap())
            })
            .collect();
        assert_eq!(steps.len(), 4, "{text}");
        assert_eq!(steps.iter().map(|s| s.1).collect::<Vec<_>>(), ["a", "b", "c", "d"], "run order, by node: {text}");
    }
}
