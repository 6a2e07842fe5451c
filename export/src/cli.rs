//! The command-line spellings of the enumerated options of the export binaries
//! (`flowactor-export`, `flowactor-bench-runtime`), as clap `ValueEnum`s so that `--help` lists
//! them.
//!
//! What it is for: the edge between a flag and the runtime's own types. Each enum here mirrors
//! one of the runtime's and converts both ways with an exhaustive match, so a kind the runtime
//! adds does not compile until it has a spelling here. It must never hold behaviour: a value is
//! converted and the runtime (or [`crate::device`]) decides what it means.

use clap::ValueEnum;
use flowactor_runtime::artifact::GripperSpec;
use flowactor_runtime::{KernelKind, WeightPrecision};

/// `--device`: where Burn computes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Device {
    /// Burn's flex CPU backend.
    #[value(alias = "flex")]
    Cpu,
    /// The first CUDA GPU (builds with the `cuda` feature).
    Cuda,
    /// The default wgpu adapter (builds with the `wgpu` feature).
    Wgpu,
}

impl Device {
    /// The Burn device, or why this build has none of that kind.
    pub fn open(self) -> Result<burn::tensor::Device, String> {
        crate::device(match self {
            Self::Cpu => "cpu",
            Self::Cuda => "cuda",
            Self::Wgpu => "wgpu",
        })
    }
}

/// `--kernel`: the native plan's micro-kernels ([`KernelKind`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Kernel {
    Avx512,
    Avx2,
    Neon,
    Portable,
}

impl From<Kernel> for KernelKind {
    fn from(k: Kernel) -> Self {
        match k {
            Kernel::Avx512 => Self::Avx512,
            Kernel::Avx2 => Self::Avx2,
            Kernel::Neon => Self::Neon,
            Kernel::Portable => Self::Portable,
        }
    }
}

impl From<KernelKind> for Kernel {
    fn from(k: KernelKind) -> Self {
        match k {
            KernelKind::Avx512 => Self::Avx512,
            KernelKind::Avx2 => Self::Avx2,
            KernelKind::Neon => Self::Neon,
            KernelKind::Portable => Self::Portable,
        }
    }
}

/// `--weights`: how the native plan stores its weights ([`WeightPrecision`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Weights {
    F32,
    F16,
    /// The 1x1 convolutions in 8-bit integers.
    Int8,
    /// The Winograd 3x3 products in 8-bit integers too.
    #[value(name = "int8-winograd")]
    Int8Winograd,
}

impl From<Weights> for WeightPrecision {
    fn from(w: Weights) -> Self {
        match w {
            Weights::F32 => Self::F32,
            Weights::F16 => Self::F16,
            Weights::Int8 => Self::Int8,
            Weights::Int8Winograd => Self::Int8Winograd,
        }
    }
}

impl From<WeightPrecision> for Weights {
    fn from(w: WeightPrecision) -> Self {
        match w {
            WeightPrecision::F32 => Self::F32,
            WeightPrecision::F16 => Self::F16,
            WeightPrecision::Int8 => Self::Int8,
            WeightPrecision::Int8Winograd => Self::Int8Winograd,
        }
    }
}

/// `--gripper`: the gripper command rule ([`GripperSpec`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Gripper {
    /// The openness as predicted.
    Continuous,
    /// Closed below 0.4, open above 0.6, unchanged between (hysteresis).
    Threshold,
}

impl From<Gripper> for GripperSpec {
    fn from(g: Gripper) -> Self {
        match g {
            Gripper::Continuous => Self::Continuous,
            Gripper::Threshold => Self::THRESHOLD,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spelling(v: &impl ValueEnum) -> String {
        v.to_possible_value().map(|p| p.get_name().to_owned()).unwrap_or_default()
    }

    /// Each spelling is the one the runtime's `FromStr` reads (and its error messages list).
    #[test]
    fn spellings_are_the_runtimes() {
        for &k in Kernel::value_variants() {
            assert_eq!(spelling(&k), KernelKind::from(k).name());
        }
        for &w in Weights::value_variants() {
            assert_eq!(spelling(&w), WeightPrecision::from(w).name());
        }
        for &g in Gripper::value_variants() {
            assert_eq!(spelling(&g).parse::<GripperSpec>(), Ok(GripperSpec::from(g)));
        }
        for &d in Device::value_variants() {
            // A device this build lacks is refused by name, never as an unknown word.
            if let Err(e) = d.open() {
                assert!(e.contains("not available"), "{e}");
            }
        }
    }
}
