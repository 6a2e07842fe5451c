//! Compiling one ONNX graph of an artifact into a static plan: concrete shapes for every value,
//! each node lowered into steps by its op ([`crate::native::ops`]) while the graph is drafted
//! ([`draft`]), then one arena with offsets assigned by lifetime ([`place`]).
//!
//! The planner reads the same `ModelProto` tract checked (see `artifact::tract`); it accepts the
//! operator set the exporter writes and refuses anything else at load with the node's name and op,
//! never at run time. It builds on the ops; no op reaches back into it.

mod draft;
mod place;

use tract_onnx::pb::ModelProto;

use draft::draft;

use crate::native::linalg::isa::KernelKind;
use crate::native::linalg::panel::WeightPrecision;
pub use crate::native::ops::lowering::PlanError;
use crate::native::ops::lowering::{Value, root};
use crate::native::ops::{Loc, Step};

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

/// The values a step reads, writes and uses while it runs, by id (kept in the plan to print it
/// as drafted).
#[derive(Debug, Clone)]
pub(crate) struct Operands {
    pub(crate) ins: Vec<usize>,
    pub(crate) outs: Vec<usize>,
    pub(crate) temps: Vec<usize>,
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::native::ops::Folded;
    use tract_onnx::pb::{self, GraphProto, NodeProto, TensorProto, ValueInfoProto};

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
    fn overflowing_or_negative_dimensions_are_refused_naming_the_tensor_before_anything_runs() {
        let big = |dims: Vec<i64>| {
            let w = TensorProto { name: "weights/huge".into(), dims, data_type: 1, ..Default::default() };
            let mut m = model("Neg", vec![]);
            if let Some(g) = m.graph.as_mut() {
                g.initializer.push(w);
            }
            compile(&m, &[("x".into(), vec![1, 4])], &[], KernelKind::Portable, 1, WeightPrecision::F32).unwrap_err()
        };
        // 2^40 x 2^40 overflows 64 bits; 2^32 fits but is beyond any tensor; -1 is no size.
        for dims in [vec![1 << 40, 1 << 40], vec![1 << 32], vec![4, -1]] {
            let msg = big(dims.clone()).to_string();
            assert!(msg.contains("weights/huge"), "{dims:?}: {msg}");
        }
        // An input whose shape overflows (the caller's): named too.
        let err = compile(
            &model("Neg", vec![]),
            &[("x".into(), vec![1 << 40, 1 << 40])],
            &[],
            KernelKind::Portable,
            1,
            WeightPrecision::F32,
        )
        .unwrap_err();
        assert!(err.to_string().contains("input `x`"), "{err}");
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
