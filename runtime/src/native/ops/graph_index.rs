//! Who produces and who reads each value of an ONNX graph: what the fused-chain finders
//! (`ops::attention::find`, `ops::nearest::find`, `ops::rotary::find`) walk to check that a
//! chain's intermediates are its own, and what the planner's fusion asks before it folds a node
//! into the step before it (a value with one reader). A graph output counts as read once more
//! (by the caller), so it is never fused away.
//!
//! It reads the graph only; it never decides what is fused.

use std::collections::HashMap;

use tract_onnx::pb::{GraphProto, NodeProto};

/// Producers and readers of a graph's values, by name.
pub(crate) struct GraphIndex<'a> {
    graph: &'a GraphProto,
    producer: HashMap<&'a str, usize>,
    readers: HashMap<&'a str, Vec<usize>>,
    outputs: Vec<&'a str>,
}

impl<'a> GraphIndex<'a> {
    pub(crate) fn new(graph: &'a GraphProto) -> Self {
        let mut producer = HashMap::new();
        let mut readers: HashMap<&str, Vec<usize>> = HashMap::new();
        for (i, n) in graph.node.iter().enumerate() {
            for o in &n.output {
                producer.insert(o.as_str(), i);
            }
            for x in &n.input {
                readers.entry(x.as_str()).or_default().push(i);
            }
        }
        Self { graph, producer, readers, outputs: graph.output.iter().map(|o| o.name.as_str()).collect() }
    }

    pub(crate) fn node(&self, i: usize) -> &'a NodeProto {
        &self.graph.node[i]
    }

    /// Nodes that read `v`; a graph output also counts as read (by the caller).
    pub(crate) fn reads(&self, v: &str) -> usize {
        self.readers.get(v).map_or(0, Vec::len) + usize::from(self.outputs.contains(&v))
    }

    /// The `op` node producing `v`, however many read it.
    pub(crate) fn producer(&self, v: &str, op: &str) -> Option<usize> {
        let p = self.producer.get(v).copied()?;
        (self.node(p).op_type == op).then_some(p)
    }

    /// The `op` node producing `v`, when that node's output `v` has no reader but one.
    pub(crate) fn private(&self, v: &str, op: &str) -> Option<usize> {
        let p = self.producer.get(v).copied()?;
        (self.reads(v) == 1 && self.node(p).op_type == op).then_some(p)
    }

    /// The one `op` node reading `v`, when nothing else (and no graph output) reads it.
    pub(crate) fn only_reader(&self, v: &str, op: &str) -> Option<usize> {
        match self.readers.get(v).map(Vec::as_slice) {
            Some(&[r]) if !self.outputs.contains(&v) && self.node(r).op_type == op => Some(r),
            _ => None,
        }
    }

    pub(crate) fn is_initializer(&self, name: &str) -> bool {
        self.graph.initializer.iter().any(|t| t.name == name)
    }

    /// Integer attribute `name` of node `i`, or `default`.
    pub(crate) fn attr_i(&self, i: usize, name: &str, default: i64) -> i64 {
        self.node(i).attribute.iter().find(|a| a.name == name).map_or(default, |a| a.i)
    }

    /// A Transpose's permutation.
    pub(crate) fn perm(&self, i: usize) -> Option<Vec<i64>> {
        self.node(i).attribute.iter().find(|a| a.name == "perm").map(|a| a.ints.clone())
    }
}
