//! The ops of the native plan, one file each: its step's payload (what the planner decided, with
//! the arena locations of its operands), its lowering from the ONNX node, how it runs, its
//! multiply-add count, and its tests.
//!
//! What it is for: the one place an op is read or changed. [`ops!`] below lists every op once;
//! that line makes it a variant of [`Step`], runs it from [`Step::run`], counts it in
//! [`Step::macs`], names it in profiles, routes the ONNX operator types it names to its `lower`,
//! and, marked `fused`, registers the chains its `find` finds ([`Chain`], [`chains`]). What it
//! must never do: allocate, lock or panic in a step's run; everything a run relies on was checked
//! by its lowering.
//!
//! Beside the ops, what their lowerings share with the planner: the values and the node being
//! lowered ([`lowering`]), fusion into the step before ([`fuse`]), and who reads each value of the
//! graph ([`graph_index`]). The ops build on the kernels of `linalg`; they never use the planner,
//! which builds on them.

pub(crate) mod attention;
pub(crate) mod average_pool;
pub(crate) mod binary;
pub(crate) mod concat;
pub(crate) mod conv;
pub(crate) mod conv_int8;
pub(crate) mod copy;
pub(crate) mod gather;
pub(crate) mod layer_norm;
pub(crate) mod matmul;
pub(crate) mod nearest;
pub(crate) mod reduce_sum;
pub(crate) mod rotary;
pub(crate) mod softmax;
pub(crate) mod top_k;
pub(crate) mod unary;
pub(crate) mod view;
pub(crate) mod winograd;

pub(crate) mod fuse;
pub(crate) mod graph_index;
pub(crate) mod lowering;

use tract_onnx::pb::{GraphProto, NodeProto};

use super::Threads;
use super::linalg::isa::KernelKind;
use super::linalg::panel::Packed;
use fuse::Fusion;
use lowering::{Builder, Node, PlanError};

/// Where a value lives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Loc {
    /// Offset into the f32 arena.
    Arena(usize),
    /// Index into the constants.
    Const(usize),
    /// Offset into the i64 arena.
    Index(usize),
    /// A value of the draft plan, by id, not placed yet: only in a draft, never in a plan
    /// (placement replaces every one).
    Value(usize),
}

/// A chain of graph nodes one op runs as a single fused step: what its `find` returns for each
/// chain in the graph. The planner holds the chain's nodes back and lowers it where its last node
/// stands.
pub(crate) trait Chain {
    /// The chain's nodes, by index in the graph.
    fn nodes(&self) -> &[usize];

    /// Lowers the chain as one step at `last`, its last node; `Ok(false)`, with nothing drafted,
    /// when its shapes are not the ones the fused kernel takes (its nodes are then lowered one by
    /// one).
    fn lower(&self, b: &mut Builder, fusion: &mut Fusion<'_>, last: &NodeProto) -> Result<bool, PlanError>;
}

/// What a step is: its name in profiles, its multiply-adds, how it runs.
pub(crate) trait Op {
    /// The kernel's short name, for profiles.
    const KIND: &'static str;

    /// This step's name in profiles: [`Self::KIND`], or a variant of it where one op runs at
    /// another precision.
    fn kind(&self) -> &'static str {
        Self::KIND
    }

    /// Multiply-adds of one run in the model's count, for GFLOP/s in profiles (0 for the ops
    /// that are not products).
    fn macs(&self) -> u64 {
        0
    }

    /// Runs the step on `cx`'s arena and pool.
    ///
    /// # Safety
    /// `cx` holds the arena, index arena and constants of the plan the step belongs to, sized as
    /// that plan says; no other step runs at the same time.
    unsafe fn run(&self, cx: &Ctx<'_>) -> Result<(), OutOfRange>;

    /// Calls `f` on every location the step reads or writes, each once: in a draft they name
    /// values (`Loc::Value`), which the arena pass replaces by places. A payload destructures
    /// itself without `..` here, so an operand added to it cannot be left unplaced.
    fn locs(&mut self, f: &mut dyn FnMut(&mut Loc));

    /// What later nodes folded into this step (products and convolutions have an epilogue).
    fn folded(&self) -> Option<&Folded> {
        None
    }

    /// The epilogue, for fusion to fold a later node into.
    fn folded_mut(&mut self) -> Option<&mut Folded> {
        None
    }

    /// Calls `f` on each packed weight operand of the step, for the plan to change how weights
    /// are stored at load.
    fn weights(&mut self, _f: &mut dyn FnMut(&mut Packed)) {}

    /// Bytes of the step's int8 weights (those are not [`Packed`]).
    fn int8_bytes(&self) -> usize {
        0
    }
}

/// What later nodes folded into a product or convolution, run in its epilogue: a bias, a
/// residual (a ResNet shortcut, a transformer layer's residual), then a ReLU.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Folded {
    pub(crate) relu: bool,
    /// A constant per output column (product) or row (convolution).
    pub(crate) bias: Option<Loc>,
    /// A value of the output's shape added element-wise.
    pub(crate) residual: Option<Loc>,
}

impl Folded {
    /// Calls `f` on the bias and residual locations there are.
    pub(crate) fn locs(&mut self, f: &mut dyn FnMut(&mut Loc)) {
        let Self { relu: _, bias, residual } = self;
        bias.iter_mut().chain(residual.iter_mut()).for_each(f);
    }
}

/// An index read from the data outside the axis it indexes (only Gather reads indices so).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct OutOfRange {
    pub(crate) index: i64,
    pub(crate) len: usize,
}

/// How one ONNX node is lowered into steps.
pub(crate) type Lower = fn(&mut Builder, &mut Fusion<'_>, &Node<'_>) -> Result<(), PlanError>;

/// Every op, once: `Variant(module::Payload) <- "OnnxType" | ..;`. The ONNX operator types are
/// lowered by `module::lower`; an op without them is only planned by another op's lowering (a
/// Winograd convolution by Conv's) or, marked `fused`, as the chains `module::find` finds
/// (attention, neighbour distances, rotary encoding), in the order listed.
macro_rules! ops {
    (@fused fused) => {};
    ($($variant:ident($module:ident::$payload:ident) $(<- $($onnx:literal)|+)? $($fused:ident)?;)*) => {
        /// One step of the plan.
        #[derive(Debug)]
        pub(crate) enum Step {
            $($variant($module::$payload),)*
        }

        impl Step {
            /// A short name of the kernel, for profiles.
            pub(crate) fn kind(&self) -> &'static str {
                match self {
                    $(Self::$variant(s) => s.kind(),)*
                }
            }

            /// Multiply-adds of one run of this step in the model's count.
            pub(crate) fn macs(&self) -> u64 {
                match self {
                    $(Self::$variant(s) => s.macs(),)*
                }
            }

            /// Calls `f` on every location of the step (see [`Op::locs`]).
            pub(crate) fn locs(&mut self, f: &mut dyn FnMut(&mut Loc)) {
                match self {
                    $(Self::$variant(s) => s.locs(f),)*
                }
            }

            /// What later nodes folded into the step, when it has an epilogue.
            pub(crate) fn folded(&self) -> Option<&Folded> {
                match self {
                    $(Self::$variant(s) => s.folded(),)*
                }
            }

            /// The step's epilogue, for fusion to fold a later node into.
            pub(crate) fn folded_mut(&mut self) -> Option<&mut Folded> {
                match self {
                    $(Self::$variant(s) => s.folded_mut(),)*
                }
            }

            /// The step's packed weights (see [`Op::weights`]).
            pub(crate) fn weights(&mut self, f: &mut dyn FnMut(&mut Packed)) {
                match self {
                    $(Self::$variant(s) => s.weights(f),)*
                }
            }

            /// Bytes of the step's int8 weights (see [`Op::int8_bytes`]).
            pub(crate) fn int8_bytes(&self) -> usize {
                match self {
                    $(Self::$variant(s) => s.int8_bytes(),)*
                }
            }

            /// Runs the step.
            ///
            /// # Safety
            /// As [`Op::run`].
            pub(crate) unsafe fn run(&self, cx: &Ctx<'_>) -> Result<(), OutOfRange> {
                match self {
                    // SAFETY: the caller's contract.
                    $(Self::$variant(s) => unsafe { s.run(cx) },)*
                }
            }
        }

        /// The lowering of ONNX operator type `op`, when an op takes it.
        pub(crate) fn lowering(op: &str) -> Option<Lower> {
            match op {
                $($($($onnx)|+ => Some($module::lower as Lower),)?)*
                _ => None,
            }
        }

        /// Every chain of `graph` a fused op runs as one step, op by op in the order listed.
        pub(crate) fn chains(graph: &GraphProto) -> Vec<Box<dyn Chain>> {
            let mut all: Vec<Box<dyn Chain>> = Vec::new();
            $($(
                ops!(@fused $fused);
                all.extend($module::find(graph).into_iter().map(|p| Box::new(p) as Box<dyn Chain>));
            )?)*
            all
        }
    };
}

ops! {
    MatMul(matmul::MatMul) <- "MatMul";
    Conv(conv::Conv) <- "Conv";
    ConvInt8(conv_int8::ConvInt8);
    Winograd(winograd::WinogradConv);
    Binary(binary::Binary) <- "Add" | "Sub" | "Mul" | "Div" | "Max";
    Unary(unary::Unary) <- "Relu" | "Neg" | "Sqrt" | "Sin" | "Cos" | "Sigmoid";
    Softmax(softmax::Softmax) <- "Softmax";
    LayerNorm(layer_norm::LayerNorm) <- "LayerNormalization";
    Copy(copy::CopyStep) <- "Transpose" | "Slice" | "Expand";
    Concat(concat::Concat) <- "Concat";
    ReduceSum(reduce_sum::ReduceSum) <- "ReduceSum";
    TopK(top_k::TopK) <- "TopK";
    Gather(gather::Gather) <- "Gather";
    AveragePool(average_pool::AveragePool) <- "AveragePool";
    Attention(attention::Attention) fused;
    Nearest(nearest::Nearest) fused;
    Rotary(rotary::Rotary) fused;
}

/// What a step runs on: the arena, the index arena and the constants of its plan, and the pool.
pub(crate) struct Ctx<'a> {
    arena: *mut f32,
    index: *mut i64,
    consts: &'a [Vec<f32>],
    pub(crate) th: &'a Threads,
}

// SAFETY: a `Ctx` only turns planned locations into addresses; the tasks that share one (through
// a step's pool job) write disjoint parts of the arena, as each step's run documents.
unsafe impl Sync for Ctx<'_> {}

impl std::fmt::Debug for Ctx<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ctx").field("kind", &self.th.kind).finish_non_exhaustive()
    }
}

impl<'a> Ctx<'a> {
    pub(crate) fn new(arena: *mut f32, index: *mut i64, consts: &'a [Vec<f32>], th: &'a Threads) -> Self {
        Self { arena, index, consts, th }
    }

    /// Where `l` is, to read (null for an index location).
    pub(crate) fn r(&self, l: Loc) -> *const f32 {
        match l {
            // SAFETY: offsets were planned inside the arena.
            Loc::Arena(o) => unsafe { self.arena.add(o) as *const f32 },
            Loc::Const(c) => self.consts[c].as_ptr(),
            // Placement replaced every value (the planner checks it).
            Loc::Index(_) | Loc::Value(_) => std::ptr::null(),
        }
    }

    /// Where `l` is, to write.
    pub(crate) fn w(&self, l: Loc) -> *mut f32 {
        self.r(l) as *mut f32
    }

    /// Where index location `l` is (null for any other location).
    pub(crate) fn ix(&self, l: Loc) -> *mut i64 {
        match l {
            // SAFETY: planned inside the index arena.
            Loc::Index(o) => unsafe { self.index.add(o) },
            _ => std::ptr::null_mut(),
        }
    }

    pub(crate) fn kind(&self) -> KernelKind {
        self.th.kind
    }

    /// Runs `f(part, parts)` for every part, on the pool when `elements` is large enough.
    pub(crate) fn spread(&self, elements: usize, f: &(dyn Fn(usize, usize) + Sync)) {
        let parts = self.th.pool.threads();
        if parts > 1 && elements >= SPREAD_MIN {
            self.th.pool.run(parts, &|p, _| f(p, parts));
        } else {
            f(0, 1);
        }
    }
}

/// Below this many elements a memory-bound step runs on the calling thread: waking the pool
/// costs more than it saves.
const SPREAD_MIN: usize = 1 << 14;
