//! A small ONNX graph builder over `tract_onnx::pb` (the prost messages of `onnx.proto`).
//!
//! Nodes are named by a scope path that follows the model's module tree
//! (`encoder/vl_attention/attn_layers.0/attention/...`), so a person opening the graph in Netron
//! recognises the paper's blocks. Weights become initializers under the same names. Every helper
//! returns the name of the value it produced.

use tract_onnx::pb::{
    self, AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, TensorProto, TypeProto, ValueInfoProto,
};

/// The ONNX opset the exporter targets (LayerNormalization needs 17).
pub const OPSET: i64 = 17;
const IR_VERSION: i64 = 8;

pub(crate) const FLOAT: i32 = pb::tensor_proto::DataType::Float as i32;
const INT64: i32 = pb::tensor_proto::DataType::Int64 as i32;

/// A graph under construction.
#[derive(Debug, Default)]
pub(crate) struct Graph {
    name: String,
    nodes: Vec<NodeProto>,
    initializers: Vec<TensorProto>,
    inputs: Vec<ValueInfoProto>,
    outputs: Vec<ValueInfoProto>,
    scope: Vec<String>,
    counter: usize,
    /// Initializer names already emitted: a module used twice (AdaLN on queries and keys) shares
    /// its weights instead of duplicating them under the same name.
    names: std::collections::HashSet<String>,
}

fn value_info(name: &str, elem: i32, dims: &[usize]) -> ValueInfoProto {
    use pb::tensor_shape_proto::{Dimension, dimension::Value};
    let shape = pb::TensorShapeProto {
        dim: dims.iter().map(|d| Dimension { value: Some(Value::DimValue(*d as i64)), ..Default::default() }).collect(),
    };
    let tensor = pb::type_proto::Tensor { elem_type: elem, shape: Some(shape) };
    ValueInfoProto {
        name: name.to_string(),
        r#type: Some(TypeProto { value: Some(pb::type_proto::Value::TensorType(tensor)), ..Default::default() }),
        ..Default::default()
    }
}

pub(crate) fn attr_int(name: &str, v: i64) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Int as i32,
        i: v,
        ..Default::default()
    }
}

pub(crate) fn attr_float(name: &str, v: f32) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Float as i32,
        f: v,
        ..Default::default()
    }
}

pub(crate) fn attr_ints(name: &str, v: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Ints as i32,
        ints: v.to_vec(),
        ..Default::default()
    }
}

impl Graph {
    pub(crate) fn new(name: &str) -> Self {
        Self { name: name.to_string(), ..Default::default() }
    }

    fn path(&self, leaf: &str) -> String {
        let mut p = self.scope.join("/");
        if !p.is_empty() {
            p.push('/');
        }
        p.push_str(leaf);
        p
    }

    /// Runs `f` inside the scope `name`.
    pub(crate) fn scoped<R>(&mut self, name: impl Into<String>, f: impl FnOnce(&mut Self) -> R) -> R {
        self.scope.push(name.into());
        let r = f(self);
        self.scope.pop();
        r
    }

    /// A float graph input.
    pub(crate) fn input(&mut self, name: &str, dims: &[usize]) -> String {
        self.inputs.push(value_info(name, FLOAT, dims));
        name.to_string()
    }

    /// Declares `value` as the graph output `name` (float, `dims`).
    pub(crate) fn output(&mut self, name: &str, value: &str, dims: &[usize]) {
        self.node("Identity", &[value], &[name], vec![], name);
        self.outputs.push(value_info(name, FLOAT, dims));
    }

    /// A float initializer named after the current scope.
    pub(crate) fn weight(&mut self, leaf: &str, values: Vec<f32>, dims: &[usize]) -> String {
        debug_assert_eq!(values.len(), dims.iter().product::<usize>(), "{leaf}");
        let name = self.path(leaf);
        if !self.names.insert(name.clone()) {
            return name;
        }
        let raw = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.initializers.push(TensorProto {
            name: name.clone(),
            dims: dims.iter().map(|d| *d as i64).collect(),
            data_type: FLOAT,
            raw_data: raw,
            ..Default::default()
        });
        name
    }

    /// An int64 constant (shapes, axes, indices).
    pub(crate) fn ints(&mut self, values: &[i64]) -> String {
        self.counter += 1;
        let name = self.path(&format!("const_{}", self.counter));
        self.initializers.push(TensorProto {
            name: name.clone(),
            dims: vec![values.len() as i64],
            data_type: INT64,
            int64_data: values.to_vec(),
            ..Default::default()
        });
        name
    }

    /// A float scalar constant (shape `[1]`, broadcasting).
    pub(crate) fn scalar(&mut self, v: f32) -> String {
        self.counter += 1;
        let leaf = format!("scalar_{}", self.counter);
        self.weight(&leaf, vec![v], &[1])
    }

    fn node(&mut self, op: &str, inputs: &[&str], outputs: &[&str], attrs: Vec<AttributeProto>, name: &str) {
        self.nodes.push(NodeProto {
            op_type: op.to_string(),
            name: name.to_string(),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: outputs.iter().map(|s| s.to_string()).collect(),
            attribute: attrs,
            ..Default::default()
        });
    }

    /// One node with one output, named `<scope>/<op>_<n>`.
    pub(crate) fn op(&mut self, op: &str, inputs: &[&str], attrs: Vec<AttributeProto>) -> String {
        self.counter += 1;
        let name = self.path(&format!("{op}_{}", self.counter));
        self.node(op, inputs, &[&name], attrs, &name.clone());
        name
    }

    /// One node with several outputs.
    pub(crate) fn op_n(&mut self, op: &str, inputs: &[&str], attrs: Vec<AttributeProto>, n: usize) -> Vec<String> {
        self.counter += 1;
        let base = self.path(&format!("{op}_{}", self.counter));
        let outs: Vec<String> = (0..n).map(|i| format!("{base}:{i}")).collect();
        let refs: Vec<&str> = outs.iter().map(String::as_str).collect();
        self.node(op, inputs, &refs, attrs, &base);
        outs
    }

    // Shorthands for the operators the model uses.

    pub(crate) fn add(&mut self, a: &str, b: &str) -> String {
        self.op("Add", &[a, b], vec![])
    }
    pub(crate) fn sub(&mut self, a: &str, b: &str) -> String {
        self.op("Sub", &[a, b], vec![])
    }
    pub(crate) fn mul(&mut self, a: &str, b: &str) -> String {
        self.op("Mul", &[a, b], vec![])
    }
    pub(crate) fn div(&mut self, a: &str, b: &str) -> String {
        self.op("Div", &[a, b], vec![])
    }
    pub(crate) fn matmul(&mut self, a: &str, b: &str) -> String {
        self.op("MatMul", &[a, b], vec![])
    }
    pub(crate) fn relu(&mut self, x: &str) -> String {
        self.op("Relu", &[x], vec![])
    }
    pub(crate) fn neg(&mut self, x: &str) -> String {
        self.op("Neg", &[x], vec![])
    }
    pub(crate) fn silu(&mut self, x: &str) -> String {
        let s = self.op("Sigmoid", &[x], vec![]);
        self.mul(x, &s)
    }
    pub(crate) fn reshape(&mut self, x: &str, shape: &[usize]) -> String {
        let s = self.ints(&shape.iter().map(|d| *d as i64).collect::<Vec<_>>());
        self.op("Reshape", &[x, &s], vec![])
    }
    pub(crate) fn transpose(&mut self, x: &str, perm: &[i64]) -> String {
        self.op("Transpose", &[x], vec![attr_ints("perm", perm)])
    }
    pub(crate) fn concat(&mut self, xs: &[&str], axis: i64) -> String {
        self.op("Concat", xs, vec![attr_int("axis", axis)])
    }
    /// `x[..., start..start+len, ...]` along `axis`.
    pub(crate) fn slice(&mut self, x: &str, axis: i64, start: usize, len: usize) -> String {
        let starts = self.ints(&[start as i64]);
        let ends = self.ints(&[(start + len) as i64]);
        let axes = self.ints(&[axis]);
        self.op("Slice", &[x, &starts, &ends, &axes], vec![])
    }
    pub(crate) fn softmax(&mut self, x: &str, axis: i64) -> String {
        self.op("Softmax", &[x], vec![attr_int("axis", axis)])
    }
    pub(crate) fn expand(&mut self, x: &str, shape: &[usize]) -> String {
        let s = self.ints(&shape.iter().map(|d| *d as i64).collect::<Vec<_>>());
        self.op("Expand", &[x, &s], vec![])
    }

    /// The finished model.
    pub(crate) fn into_model(self) -> ModelProto {
        ModelProto {
            ir_version: IR_VERSION,
            opset_import: vec![OperatorSetIdProto { domain: String::new(), version: OPSET }],
            producer_name: "flowactor-export".into(),
            producer_version: env!("CARGO_PKG_VERSION").into(),
            graph: Some(GraphProto {
                name: self.name,
                node: self.nodes,
                initializer: self.initializers,
                input: self.inputs,
                output: self.outputs,
                ..Default::default()
            }),
            ..Default::default()
        }
    }
}
