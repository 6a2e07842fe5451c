//! Matrix products: MatMul of two values (batched, with broadcasting over up to four batch
//! dimensions) or of a value by constant weights (packed once at load, the batch folded into the
//! rows), with the bias Add, a residual Add and a ReLU folded into the product's epilogue; and
//! two to four products of one input by constant weights (the q, k and v projections) run as
//! one product whose column groups go to their own outputs.
//!
//! It must never allocate; see [`gemm`] for the product itself.

use tract_onnx::pb::{GraphProto, NodeProto};

use super::Loc;
use super::fuse::{Fusion, Open};
use super::graph_index::GraphIndex;
use super::lowering::{Builder, Node, PlanError, broadcast_shape};
use super::{Ctx, Folded, Op, OutOfRange, Step};
use crate::native::linalg::gemm::{Epilogue, Groups, MAX_GROUPS, Operand, gemm};
use crate::native::linalg::kernels::contiguous;
use crate::native::linalg::panel::Packed;
use crate::native::linalg::pool::SharedPtrs;

/// One operand of a matrix product in a step.
#[derive(Debug)]
pub(crate) enum MatOperand {
    Packed(Packed),
    Strided { loc: Loc, outer: isize, depth: isize },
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

/// `C = A B` (+ bias, residual, ReLU), per batch element.
#[derive(Debug)]
pub(crate) struct MatMul {
    m: usize,
    n: usize,
    k: usize,
    a: MatOperand,
    b: MatOperand,
    c: Loc,
    /// Batch extents and element offsets per batch step of A, B and C.
    batch: [usize; 4],
    strides: [[isize; 4]; 3],
    /// A bias per column, a value of C's shape added after it (only when the batch is one
    /// product), a ReLU.
    fold: Folded,
    /// C's columns as groups (width, real columns, one output each): see
    /// `gemm::Epilogue::groups`; `c` is then unused.
    groups: Option<(usize, usize, Vec<Loc>)>,
}

pub(crate) fn lower(b: &mut Builder, fusion: &mut Fusion<'_>, n: &Node<'_>) -> Result<(), PlanError> {
    lower_product(b, fusion, n.node, &n.ins, &n.out0).map_err(|e| n.err(e))
}

fn lower_product(
    b: &mut Builder,
    fusion: &mut Fusion<'_>,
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
    let kind = b.kind;
    let folded = b_const_2d && ba.iter().product::<usize>() == batches;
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
            Step::MatMul(MatMul {
                m: rows,
                n,
                k,
                a: MatOperand::Strided { loc: Loc::Value(x), outer: k as isize, depth: 1 },
                b: MatOperand::Packed(packed),
                c: Loc::Value(id),
                batch: [1; 4],
                strides: [[0; 4]; 3],
                fold: Folded::default(),
                groups: None,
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
            Step::MatMul(MatMul {
                m,
                n,
                k,
                a: MatOperand::Strided { loc: Loc::Value(x), outer: k as isize, depth: 1 },
                b: MatOperand::Strided { loc: Loc::Value(y), outer: 1, depth: n as isize },
                c: Loc::Value(id),
                batch: dims,
                strides,
                fold: Folded::default(),
                groups: None,
            }),
        )
    };
    fusion.open.insert(id, Open { step, conv: false, takes_residual: folded });
    Ok(())
}

/// Groups of two to four `MatMul`s of one input by constant weights, each read only by an `Add`
/// of a constant: (MatMul, Add) node indices, in graph order.
pub(crate) fn projection_groups(graph: &GraphProto) -> Vec<Vec<(usize, usize)>> {
    let ix = GraphIndex::new(graph);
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
    by_input.into_iter().map(|(_, g)| g).filter(|g| (2..=MAX_GROUPS).contains(&g.len())).collect()
}

/// Plans a projection group as one product whose column groups are its members' outputs;
/// `false` (nothing planned) when the shapes differ or are not a plain (rows, k) x (k, n).
pub(crate) fn lower_projections(
    b: &mut Builder,
    fusion: &mut Fusion<'_>,
    group: &[(usize, usize)],
    graph: &GraphProto,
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
    let step = Step::MatMul(MatMul {
        m: rows,
        n: all,
        k,
        a: MatOperand::Strided { loc: Loc::Value(x), outer: k as isize, depth: 1 },
        b: MatOperand::Packed(packed),
        c: Loc::Value(outs[0]),
        batch: [1; 4],
        strides: [[0; 4]; 3],
        fold: Folded { bias: Some(Loc::Value(bias_id)), ..Folded::default() },
        groups: Some((width, n, outs.iter().map(|&o| Loc::Value(o)).collect())),
    });
    b.push(fusion, &node(group[0].0).name, vec![x, bias_id], outs, vec![], step);
    Ok(true)
}

impl Op for MatMul {
    const KIND: &'static str = "matmul";

    fn macs(&self) -> u64 {
        match self {
            // A grouped product's padding columns are not the model's.
            Self { m, k, groups: Some((_, cols, outs)), .. } => (m * cols * outs.len() * k) as u64,
            Self { m, n, k, batch, .. } => (m * n * k * batch.iter().product::<usize>()) as u64,
        }
    }

    unsafe fn run(&self, cx: &Ctx<'_>) -> Result<(), OutOfRange> {
        let Self { m, n, k, a, b, c, batch, strides, fold: Folded { bias: col_bias, residual, relu }, groups } = self;
        let th = cx.th;
        let ep = Epilogue {
            col_bias: col_bias.map(|l| cx.r(l)),
            residual: residual.map(|l| (cx.r(l), *n)),
            relu: *relu,
            groups: groups.as_ref().map(|(width, cols, outs)| {
                let mut dsts = [std::ptr::null_mut(); MAX_GROUPS];
                for (d, &o) in dsts.iter_mut().zip(outs) {
                    *d = cx.w(o);
                }
                Groups { width: *width, cols: *cols, dsts }
            }),
            ..Default::default()
        };
        let count = batch.iter().product::<usize>();
        let bases = SharedPtrs([
            matches!(a, MatOperand::Strided { .. }).then(|| cx.r(a.loc())).unwrap_or(std::ptr::null()),
            matches!(b, MatOperand::Strided { .. }).then(|| cx.r(b.loc())).unwrap_or(std::ptr::null()),
            cx.r(*c),
        ]);
        let one = |bi: usize, on: Option<usize>| {
            let idx = [
                bi / (batch[1] * batch[2] * batch[3]),
                bi / (batch[2] * batch[3]) % batch[1],
                bi / batch[3] % batch[2],
                bi % batch[3],
            ];
            let at = |s: &[isize; 4]| (0..4).map(|d| idx[d] as isize * s[d]).sum::<isize>();
            let base = bases.get();
            // SAFETY: batch offsets from the planned strides of each operand; the batch's products
            // write disjoint slices of C (the caller's).
            unsafe {
                gemm(
                    th.kind,
                    *m,
                    *n,
                    *k,
                    operand(a, base[0], at(&strides[0])),
                    operand(b, base[1], at(&strides[1])),
                    (base[2] as *mut f32).offset(at(&strides[2])),
                    *n,
                    &ep,
                    &th.pool,
                    &th.scratch,
                    on,
                )
            }
        };
        if count >= th.pool.threads() && th.pool.threads() > 1 {
            // Attention heads: one product per task, each on one thread.
            let one = &one;
            th.pool.run(count, &move |bi, t| one(bi, Some(t)));
        } else {
            (0..count).for_each(|bi| one(bi, None));
        }
        Ok(())
    }

    fn locs(&mut self, f: &mut dyn FnMut(&mut Loc)) {
        let Self { m: _, n: _, k: _, a, b, c, batch: _, strides: _, fold, groups } = self;
        for op in [a, b] {
            match op {
                MatOperand::Strided { loc, outer: _, depth: _ } => f(loc),
                MatOperand::Packed(_) => {}
            }
        }
        f(c);
        fold.locs(f);
        if let Some((_, _, outs)) = groups {
            outs.iter_mut().for_each(f);
        }
    }

    fn folded(&self) -> Option<&Folded> {
        Some(&self.fold)
    }

    fn folded_mut(&mut self) -> Option<&mut Folded> {
        Some(&mut self.fold)
    }

    fn weights(&mut self, f: &mut dyn FnMut(&mut Packed)) {
        for op in [&mut self.a, &mut self.b] {
            if let MatOperand::Packed(p) = op {
                f(p);
            }
        }
    }
}
