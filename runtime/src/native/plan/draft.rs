//! Drafting: an ONNX graph lowered node by node into steps over value ids ([`draft`]): its
//! initializers read as constants, the fused chains the ops declare claimed and lowered where
//! their last node stands, projection groups as one product, every other node by its op.
//!
//! What it is for: the planner's walk over the graph, in the graph's order. What it must never
//! do: lower a node itself (its op does) or place values (placement does, from the draft).

use std::collections::{HashMap, HashSet};

use tract_onnx::pb::{ModelProto, NodeProto, TensorProto};

use super::{Plan, PlanError};
use crate::native::linalg::isa::KernelKind;
use crate::native::linalg::panel::WeightPrecision;
use crate::native::ops::fuse::Fusion;
use crate::native::ops::lowering::{Builder, Node};
use crate::native::ops::{self, Loc, matmul, view};

/// A graph lowered into steps over value ids, before placement: what lowering and fusion
/// decided, which [`Draft::allocate`] turns into a [`Plan`].
#[derive(Debug)]
pub(crate) struct Draft {
    pub(super) b: Builder,
    inputs: Vec<usize>,
    /// The inputs that change between runs (see [`super::compile`]).
    varying: Vec<usize>,
    outputs: Vec<(String, usize)>,
}

impl Draft {
    /// Places every value: see [`super::place::allocate`].
    pub(crate) fn allocate(self) -> Result<Plan, PlanError> {
        super::place::allocate(self.b, &self.inputs, &self.varying, &self.outputs)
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
    let mut b = Builder::new(kind, threads, weights);
    for t in &graph.initializer {
        let shape = t.dims.iter().map(|&d| usize::try_from(d)).collect::<Result<Vec<usize>, _>>().map_err(|_| {
            PlanError::Graph(format!("initializer `{}` has a negative dimension in {:?}", t.name, t.dims))
        })?;
        let id = b.add(&t.name, shape, t.data_type == 7);
        if let Some(why) = b.oversized.take() {
            return Err(PlanError::Graph(format!("initializer `{}`: {why}", t.name)));
        }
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
        if let Some(why) = b.oversized.take() {
            return Err(PlanError::Graph(format!("input `{name}`: {why}")));
        }
        inputs.push(id);
    }
    let mut fusion = Fusion::new(graph);
    // Fused chains (the ones the ops declare, [`ops::chains`]) run as one step where their last
    // node stands; their other nodes are held back, and planned one by one there if the chain's
    // shapes do not fit the fused kernel.
    let chains = ops::chains(graph);
    let mut held: HashMap<usize, usize> = HashMap::new();
    let mut at_last: HashMap<usize, usize> = HashMap::new();
    for (c, chain) in chains.iter().enumerate() {
        let nodes = chain.nodes();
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
    let mut group_held: HashSet<usize> = HashSet::new();
    for (gi, g) in groups.iter().enumerate() {
        group_at.insert(g[0].0, gi);
        group_held.extend(g.iter().flat_map(|&(mm, add)| [mm, add]).filter(|&n| n != g[0].0));
    }
    for (i, node) in graph.node.iter().enumerate() {
        if held.contains_key(&i) || group_held.contains(&i) {
            continue;
        }
        if let Some(&gi) = group_at.get(&i) {
            let grouped = matmul::lower_projections(&mut b, &mut fusion, &groups[gi], graph)?;
            refuse_oversized(&mut b, node)?;
            if grouped {
                continue;
            }
            // Shapes the grouped product does not take: each node where it stands.
            for &(mm, add) in &groups[gi] {
                group_held.remove(&mm);
                group_held.remove(&add);
            }
        }
        if let Some(&c) = at_last.get(&i) {
            let chain = &chains[c];
            let fused = chain.lower(&mut b, &mut fusion, node)?;
            refuse_oversized(&mut b, node)?;
            if !fused {
                let mut nodes = chain.nodes().to_vec();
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

/// Lowers one node by its operator type (see [`ops::lowering`]); views (Identity, Reshape) are
/// no step and are lowered by [`view::lower`].
fn plan_node(b: &mut Builder, fusion: &mut Fusion<'_>, node: &NodeProto) -> Result<(), PlanError> {
    let n = Node::new(b, node)?;
    let lowered = match node.op_type.as_str() {
        "Identity" | "Reshape" => view::lower(b, fusion, &n),
        op => match ops::lowering(op) {
            Some(lower) => lower(b, fusion, &n),
            None => Err(PlanError::Unsupported { node: node.name.clone(), op: node.op_type.clone() }),
        },
    };
    refuse_oversized(b, node)?;
    lowered
}

/// A shape that overflows is refused with the node that made it, before anything is allocated
/// or any kernel runs.
fn refuse_oversized(b: &mut Builder, node: &NodeProto) -> Result<(), PlanError> {
    match b.oversized.take() {
        Some(why) => Err(PlanError::Graph(format!("node `{}` ({}): {why}", node.name, node.op_type))),
        None => Ok(()),
    }
}
