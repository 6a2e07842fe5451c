//! The numerical kernels of the native plan, knowing nothing of graphs, ops or plans: what a step
//! runs once the planner has fixed every shape and pointer.
//!
//! Inside: the blocked product and its micro-kernels ([`gemm`]) on operands in [`panel`]'s layout,
//! 8-bit integer products ([`int8`]), the attention heads ([`attention`]), the Winograd transforms
//! ([`winograd`]), the loops several ops share ([`kernels`]), each compiled per instruction set
//! ([`isa`]), the persistent thread pool they split work on ([`pool`]), and the aligned buffers
//! they read and write ([`aligned`]).
//!
//! What it is for: every per-instruction-set kernel in one place. What it must never do:
//! allocate after load, or import from `ops` or `plan` (they build on it, not the reverse).

pub(crate) mod aligned;
pub(crate) mod attention;
pub(crate) mod gemm;
pub(crate) mod int8;
pub(crate) mod isa;
pub(crate) mod kernels;
pub(crate) mod panel;
pub(crate) mod pool;
#[cfg(test)]
pub(crate) mod test_values;
pub(crate) mod winograd;
