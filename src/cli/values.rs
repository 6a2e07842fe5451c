//! The command line's flags with fixed values, as clap `ValueEnum`s so `--help` lists them; each
//! converts into the crates' own type.
//!
//! What it is for: spelling the values the way the crates document them (`int8-winograd`,
//! `previous-command`, ...) in one place. What it must never do: hold a value the crate's type
//! cannot take, or give one of the crates' types a second name outside this module.

use clap::ValueEnum;
use flowactor_bridge::codecs::TypeHashMode;
use flowactor_bridge::control::IkSeed;
use flowactor_bridge::safety::VelocityLimit;
use flowactor_runtime::artifact::GripperSpec;
use flowactor_runtime::policy::Engine;
use flowactor_runtime::{KernelKind, WeightPrecision};
use flowactor_sim::oracle::{OracleKind, Targets};

/// `--ros`: the drivers' ROS 2 distribution (type hashes in keys).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RosFlag {
    Humble,
    Jazzy,
}

impl From<RosFlag> for TypeHashMode {
    fn from(v: RosFlag) -> Self {
        match v {
            RosFlag::Humble => TypeHashMode::Humble,
            RosFlag::Jazzy => TypeHashMode::Jazzy,
        }
    }
}

/// `import --from`: the format of the data imported.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ImportFormat {
    /// A rosbag2 bag of the drivers' topics (MCAP storage).
    Rosbag2,
}

/// `--engine`: which executor runs the artifact's graphs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum EngineFlag {
    /// The runtime's allocation-free static plan.
    Native,
    /// tract, the reference executor.
    Tract,
    /// tract-cuda on an NVIDIA GPU (the runtime built with its `cuda` feature).
    Cuda,
}

impl From<EngineFlag> for Engine {
    fn from(v: EngineFlag) -> Self {
        match v {
            EngineFlag::Native => Engine::Native,
            EngineFlag::Tract => Engine::Tract,
            EngineFlag::Cuda => Engine::Cuda,
        }
    }
}

/// `--kernel`: the native plan's kernels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum KernelFlag {
    Avx512,
    Avx2,
    Neon,
    Portable,
}

impl From<KernelFlag> for KernelKind {
    fn from(v: KernelFlag) -> Self {
        match v {
            KernelFlag::Avx512 => KernelKind::Avx512,
            KernelFlag::Avx2 => KernelKind::Avx2,
            KernelFlag::Neon => KernelKind::Neon,
            KernelFlag::Portable => KernelKind::Portable,
        }
    }
}

/// `--weights`: how the native plan stores its weights.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum WeightsFlag {
    F32,
    F16,
    Int8,
    #[value(name = "int8-winograd")]
    Int8Winograd,
}

impl From<WeightsFlag> for WeightPrecision {
    fn from(v: WeightsFlag) -> Self {
        match v {
            WeightsFlag::F32 => WeightPrecision::F32,
            WeightsFlag::F16 => WeightPrecision::F16,
            WeightsFlag::Int8 => WeightPrecision::Int8,
            WeightsFlag::Int8Winograd => WeightPrecision::Int8Winograd,
        }
    }
}

/// `--ik-seed`: where the IK starts from on each tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum IkSeedFlag {
    PreviousCommand,
    PreviousSolution,
}

impl From<IkSeedFlag> for IkSeed {
    fn from(v: IkSeedFlag) -> Self {
        match v {
            IkSeedFlag::PreviousCommand => IkSeed::PreviousCommand,
            IkSeedFlag::PreviousSolution => IkSeed::PreviousSolution,
        }
    }
}

/// `--velocity-limit`: how a step too fast for a joint is shortened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum VelocityLimitFlag {
    /// The whole step, keeping its direction.
    Uniform,
    /// Each joint on its own.
    PerJoint,
}

impl From<VelocityLimitFlag> for VelocityLimit {
    fn from(v: VelocityLimitFlag) -> Self {
        match v {
            VelocityLimitFlag::Uniform => VelocityLimit::Uniform,
            VelocityLimitFlag::PerJoint => VelocityLimit::PerJoint,
        }
    }
}

/// `--gripper`: how the gripper command is taken from the policy's openness.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum GripperFlag {
    /// Open or closed, with hysteresis (0.4 / 0.6).
    Threshold,
    /// The openness as predicted.
    Continuous,
}

impl From<GripperFlag> for GripperSpec {
    fn from(v: GripperFlag) -> Self {
        match v {
            GripperFlag::Threshold => GripperSpec::THRESHOLD,
            GripperFlag::Continuous => GripperSpec::Continuous,
        }
    }
}

/// `--oracle`: what drives the arms instead of a model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum OracleFlag {
    /// The expert's episode of the seed, by time.
    Replay,
    /// The expert's tick nearest the observed state.
    Nearest,
    /// Nearest, with 5 mm / 3 degree noise per chunk.
    NoisyNearest,
}

impl From<OracleFlag> for OracleKind {
    fn from(v: OracleFlag) -> Self {
        match v {
            OracleFlag::Replay => OracleKind::Replay,
            OracleFlag::Nearest => OracleKind::Nearest,
            OracleFlag::NoisyNearest => OracleKind::NoisyNearest,
        }
    }
}

/// `--oracle-targets`: what the oracle's targets are.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum TargetsFlag {
    /// The expert's commands.
    Commanded,
    /// The poses the arm reached, as the episode store records them.
    Measured,
}

impl From<TargetsFlag> for Targets {
    fn from(v: TargetsFlag) -> Self {
        match v {
            TargetsFlag::Commanded => Targets::Commanded,
            TargetsFlag::Measured => Targets::Measured,
        }
    }
}

/// `--tasks`: the simulated ALOHA's tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum TaskFlag {
    #[value(name = "transfer_cube")]
    TransferCube,
    Insertion,
}

impl TaskFlag {
    /// The task's name as the simulator takes it.
    pub fn name(self) -> &'static str {
        match self {
            TaskFlag::TransferCube => "transfer_cube",
            TaskFlag::Insertion => "insertion",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spelled<T: ValueEnum>(v: &T) -> String {
        v.to_possible_value().map(|p| p.get_name().to_owned()).unwrap_or_default()
    }

    /// Every flag's spelling is the one the crates' own parsers read.
    #[test]
    fn each_value_is_spelled_as_the_crates_parse_it() {
        for v in KernelFlag::value_variants() {
            assert_eq!(spelled(v).parse::<KernelKind>().ok(), Some(KernelKind::from(*v)));
        }
        for v in WeightsFlag::value_variants() {
            assert_eq!(spelled(v).parse::<WeightPrecision>().ok(), Some(WeightPrecision::from(*v)));
        }
        for v in EngineFlag::value_variants() {
            assert_eq!(spelled(v).parse::<Engine>().ok(), Some(Engine::from(*v)));
        }
        for v in GripperFlag::value_variants() {
            assert_eq!(spelled(v).parse::<GripperSpec>().ok(), Some(GripperSpec::from(*v)));
        }
        for v in OracleFlag::value_variants() {
            assert_eq!(spelled(v).parse::<OracleKind>().ok(), Some(OracleKind::from(*v)));
        }
        for v in TargetsFlag::value_variants() {
            assert_eq!(spelled(v).parse::<Targets>().ok(), Some(Targets::from(*v)));
        }
        for v in TaskFlag::value_variants() {
            assert_eq!(spelled(v), v.name());
            assert!(flowactor_sim::instruction(v.name()).is_ok());
        }
    }
}
