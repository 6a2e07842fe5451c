//! The model artifact: a directory with `manifest.toml` and the ONNX graphs it names
//! (`encoder.onnx`, run once per observation; `denoiser.onnx`, one denoising step) and, when the
//! policy was trained with precomputed instruction features, the table of them
//! (`instructions.safetensors`). See docs/ARTIFACT.md for the contract.
//!
//! [`Artifact::open`] refuses an artifact whose manifest and graphs disagree, with an error naming
//! the field or file: wrong format version, a missing or corrupted graph (sha256), inputs or
//! outputs whose names or shapes differ from the graph's. [`tract`] runs the graphs with tract, the
//! reference executor (it allocates per run; the robot's hot path is the runtime's own plan).

pub mod tract;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::config::{PolicyConfig, Validate};
use crate::language::InstructionBank;

/// The manifest format this runtime reads and the exporter writes.
pub const FORMAT_VERSION: u32 = 1;
/// Name of the manifest inside an artifact directory.
pub const MANIFEST: &str = "manifest.toml";

/// Element types of graph inputs and outputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DType {
    F32,
    I64,
}

/// One named tensor of a graph.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TensorSpec {
    pub name: String,
    pub dtype: DType,
    pub shape: Vec<usize>,
}

impl TensorSpec {
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether the tensor has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// One ONNX graph of the artifact.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraphSpec {
    /// File name inside the artifact directory.
    pub file: String,
    /// Hex sha256 of the file.
    pub sha256: String,
    pub inputs: Vec<TensorSpec>,
    pub outputs: Vec<TensorSpec>,
}

/// The two graphs.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Graphs {
    /// Once per observation: images, token positions, instruction, proprioception -> the cache.
    pub encoder: GraphSpec,
    /// One denoising step: `x_t`, `t` and every other input an encoder output of the same name.
    pub denoiser: GraphSpec,
}

/// Workspace bounds the positions are normalised with (world metres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorkspaceBounds {
    pub min: [f32; 3],
    pub max: [f32; 3],
}

impl WorkspaceBounds {
    /// One denoised pose state (xyz normalised to [-1, 1], 6D rotation) and its openness logit as
    /// the chunk carries it: xyz in metres, quaternion xyzw, openness in [0, 1]. Every executor's
    /// post-processing goes through here.
    pub fn pose(&self, state: &[f32], open_logit: f32) -> Result<[f32; 8], crate::geometry::GeometryError> {
        let mut out = [0.0f32; 8];
        for a in 0..3 {
            out[a] = (state[a] + 1.0) * 0.5 * (self.max[a] - self.min[a]) + self.min[a];
        }
        let r6 = [state[3], state[4], state[5], state[6], state[7], state[8]];
        out[3..7].copy_from_slice(&crate::geometry::rot6d_to_quat_xyzw(r6)?);
        out[7] = 1.0 / (1.0 + (-open_logit).exp());
        Ok(out)
    }
}

/// The instruction features an artifact carries.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InstructionsSpec {
    /// File name inside the artifact directory (an [`InstructionBank`] file).
    pub file: String,
    /// Hex sha256 of the file.
    pub sha256: String,
    /// The instructions it has, normalised (what `run --instruction` may name).
    pub names: Vec<String>,
}

/// `manifest.toml`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format_version: u32,
    /// Camera names in the order the encoder takes them.
    pub cameras: Vec<String>,
    /// Height, width of every image.
    pub image_size: [usize; 2],
    /// Instruction tokens the encoder takes (static shape).
    pub text_tokens: usize,
    pub nhist: usize,
    pub nhand: usize,
    pub horizon: usize,
    pub denoising_steps: usize,
    pub workspace: WorkspaceBounds,
    /// Quaternion order of proprioception and actions.
    pub rotation_format: String,
    pub graphs: Graphs,
    /// The policy configuration the graphs were traced from.
    pub policy: PolicyConfig,
    /// How `run` and `eval` execute the chunks (a manifest without it reads the defaults).
    #[serde(default)]
    pub execution: ExecutionSpec,
    /// The instruction features the policy was trained with, each (text_tokens, text_dim); none:
    /// the policy takes the fallback features (or a file the user gives).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub instructions: Option<InstructionsSpec>,
}

/// How the policy's chunks are meant to be executed: what training meant by a trajectory step,
/// and the execution measured best with it. `flowactor run` and `flowactor eval` both read it, so
/// they cannot disagree; their flags override it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExecutionSpec {
    /// Time between the trajectory's poses (milliseconds): training's trajectory_interval / fps.
    pub chunk_step_ms: f64,
    /// How long a new chunk takes to blend into the plan in flight (milliseconds).
    pub blend_ms: f64,
    /// Chunks averaged per scheduled pose (temporal ensembling); 1: the newest chunk alone.
    pub ensemble: usize,
    pub gripper: GripperSpec,
    /// The controller's IK continuity: the weight of the joint distance from the warm start
    /// against the pose error (0: the exact solution; manifests without it read 0).
    #[serde(default)]
    pub ik_continuity: f64,
    /// How many times faster than training's step the chunk's poses are scheduled: each step is
    /// `chunk_step_ms / pace` apart (1: as trained; manifests without it read 1). A policy that
    /// imitates a time-limited task with its small lags and corrections finishes later than the
    /// expert it learned from; played a little faster it finishes in time.
    #[serde(default = "unit_pace")]
    pub pace: f64,
}

/// As trained.
fn unit_pace() -> f64 {
    1.0
}

/// The `pace` range: beyond it the schedule no longer resembles the motion the policy learned.
pub const PACE_RANGE: std::ops::RangeInclusive<f64> = 0.5..=2.0;

/// What the gripper is commanded from the predicted openness.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "rule", rename_all = "snake_case", deny_unknown_fields)]
pub enum GripperSpec {
    /// The openness as predicted.
    Continuous,
    /// Closed below `close_below`, open above `open_above`, unchanged between (hysteresis).
    Threshold { close_below: f64, open_above: f64 },
}

impl GripperSpec {
    /// Closes below 0.4, opens above 0.6.
    pub const THRESHOLD: Self = Self::Threshold { close_below: 0.4, open_above: 0.6 };
}

impl std::str::FromStr for GripperSpec {
    type Err = String;

    /// `continuous` or `threshold` (the 0.4 / 0.6 hysteresis): the command-line spelling.
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "continuous" => Ok(Self::Continuous),
            "threshold" => Ok(Self::THRESHOLD),
            o => Err(format!("`{o}`: expected threshold or continuous")),
        }
    }
}

impl Default for ExecutionSpec {
    /// The recorded demonstrations' 10 Hz step, with the execution the simulator's oracle ladder
    /// measured best (docs/BENCHMARKS.md): the mean of the newest four chunks, blended in over one
    /// step, and the gripper commanded as predicted (the demonstrations' openness is continuous;
    /// a threshold cost the nearest-frame oracle 14 of 50 transfer-cube episodes).
    fn default() -> Self {
        Self {
            chunk_step_ms: 100.0,
            blend_ms: 100.0,
            ensemble: 4,
            gripper: GripperSpec::Continuous,
            ik_continuity: 0.0,
            pace: 1.0,
        }
    }
}

impl ExecutionSpec {
    /// The key that is out of range, and why.
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        if !(self.chunk_step_ms.is_finite() && self.chunk_step_ms > 0.0) {
            return Err(("chunk_step_ms", format!("{} is not a positive time", self.chunk_step_ms)));
        }
        if !(self.blend_ms.is_finite() && self.blend_ms >= 0.0) {
            return Err(("blend_ms", format!("{} is not a time of zero or more", self.blend_ms)));
        }
        if !(self.ik_continuity.is_finite() && self.ik_continuity >= 0.0) {
            return Err(("ik_continuity", format!("{} is not a weight of zero or more", self.ik_continuity)));
        }
        if !(self.pace.is_finite() && PACE_RANGE.contains(&self.pace)) {
            return Err((
                "pace",
                format!("{} is not a speed-up in {}..={}", self.pace, PACE_RANGE.start(), PACE_RANGE.end()),
            ));
        }
        if !(1..=MAX_ENSEMBLE).contains(&self.ensemble) {
            return Err(("ensemble", format!("{} is not 1..={MAX_ENSEMBLE}", self.ensemble)));
        }
        if let GripperSpec::Threshold { close_below, open_above } = self.gripper
            && !(0.0 <= close_below && close_below <= open_above && open_above <= 1.0)
        {
            return Err((
                "gripper",
                format!("thresholds {close_below} and {open_above} are not 0 <= close_below <= open_above <= 1"),
            ));
        }
        Ok(())
    }
}

/// Most chunks an execution may average.
pub const MAX_ENSEMBLE: usize = 16;

/// Why an artifact cannot be used.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ArtifactError {
    #[error("{}: cannot read: {source}", .path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {message}", .path.display())]
    Manifest { path: PathBuf, message: String },
    #[error("{}: `{field}`: {reason}", .path.display())]
    Field { path: PathBuf, field: String, reason: String },
    #[error("{}: sha256 {found} does not match the manifest's {expected} (file corrupted or replaced)", .path.display())]
    Checksum { path: PathBuf, expected: String, found: String },
    #[error("{}: {reason}", .path.display())]
    Graph { path: PathBuf, reason: String },
}

/// An opened, verified artifact.
#[derive(Debug, Clone)]
pub struct Artifact {
    pub dir: PathBuf,
    pub manifest: Manifest,
    /// Bytes of encoder.onnx and denoiser.onnx, verified against their sha256.
    pub encoder: Vec<u8>,
    pub denoiser: Vec<u8>,
    /// The instruction table, verified against its sha256, names and shapes.
    pub instructions: Option<InstructionBank>,
}

/// Hex sha256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

impl Artifact {
    /// Reads `dir/manifest.toml`, checks it, reads and verifies both graphs.
    pub fn open(dir: impl AsRef<Path>) -> Result<Self, ArtifactError> {
        let dir = dir.as_ref().to_path_buf();
        let path = dir.join(MANIFEST);
        let text = std::fs::read_to_string(&path).map_err(|source| ArtifactError::Io { path: path.clone(), source })?;
        let manifest: Manifest = toml::from_str(&text).map_err(|e| ArtifactError::Manifest {
            path: path.clone(),
            message: e.to_string().trim_end().to_string(),
        })?;
        manifest.check(&path)?;
        let read_graph = |spec: &GraphSpec| -> Result<Vec<u8>, ArtifactError> {
            let p = dir.join(&spec.file);
            let bytes = std::fs::read(&p).map_err(|source| ArtifactError::Io { path: p.clone(), source })?;
            let found = sha256_hex(&bytes);
            if found != spec.sha256 {
                return Err(ArtifactError::Checksum { path: p, expected: spec.sha256.clone(), found });
            }
            tract::check_declared(&p, &bytes, spec)?;
            Ok(bytes)
        };
        let encoder = read_graph(&manifest.graphs.encoder)?;
        let denoiser = read_graph(&manifest.graphs.denoiser)?;
        let instructions = match &manifest.instructions {
            Some(spec) => Some(read_instructions(&dir, &manifest, spec)?),
            None => None,
        };
        Ok(Self { dir, manifest, encoder, denoiser, instructions })
    }
}

/// Reads and verifies the instruction table `spec` names: its sha256, that it has exactly the
/// manifest's names, and that every entry is (text_tokens, text_dim).
fn read_instructions(dir: &Path, m: &Manifest, spec: &InstructionsSpec) -> Result<InstructionBank, ArtifactError> {
    let p = dir.join(&spec.file);
    let bytes = std::fs::read(&p).map_err(|source| ArtifactError::Io { path: p.clone(), source })?;
    let found = sha256_hex(&bytes);
    if found != spec.sha256 {
        return Err(ArtifactError::Checksum { path: p, expected: spec.sha256.clone(), found });
    }
    let bank = InstructionBank::from_bytes(&bytes, m.policy.text_dim, &p)
        .map_err(|e| ArtifactError::Graph { path: p.clone(), reason: e.to_string() })?;
    let names: Vec<&str> = bank.names().collect();
    if names != spec.names.iter().map(String::as_str).collect::<Vec<_>>() {
        return Err(ArtifactError::Graph {
            path: p,
            reason: format!("holds instructions {names:?}, the manifest names {:?}", spec.names),
        });
    }
    if let Some(lt) = bank.token_counts().into_iter().find(|&lt| lt != m.text_tokens) {
        return Err(ArtifactError::Graph {
            path: p,
            reason: format!("has an instruction of {lt} tokens; the encoder takes {}", m.text_tokens),
        });
    }
    Ok(bank)
}

impl Manifest {
    /// Consistency of the manifest with itself and its policy configuration.
    pub fn check(&self, path: &Path) -> Result<(), ArtifactError> {
        let field = |field: &str, reason: String| ArtifactError::Field {
            path: path.to_path_buf(),
            field: field.into(),
            reason,
        };
        if self.format_version != FORMAT_VERSION {
            return Err(field(
                "format_version",
                format!("{} is not the format this runtime reads ({FORMAT_VERSION})", self.format_version),
            ));
        }
        // Each file the manifest names lies in the artifact's own folder: a name with a folder in
        // it (`../x.onnx`, `/etc/x`) would read, and verify, a file from anywhere.
        let mut files = vec![
            ("graphs.encoder.file", &self.graphs.encoder.file),
            ("graphs.denoiser.file", &self.graphs.denoiser.file),
        ];
        if let Some(i) = &self.instructions {
            files.push(("instructions.file", &i.file));
        }
        for (key, name) in files {
            let mut parts = Path::new(name).components();
            let single = matches!((parts.next(), parts.next()), (Some(std::path::Component::Normal(_)), None));
            if !single {
                return Err(field(
                    key,
                    format!("`{name}` is not a file name in the artifact's folder (no folders, no `..`)"),
                ));
            }
        }
        self.policy.validate().map_err(|e| field(&format!("policy.{}", e.key), e.reason))?;
        let p = &self.policy;
        let agree = [
            ("cameras", self.cameras == p.cameras),
            ("image_size", self.image_size == p.image_size),
            ("nhist", self.nhist == p.nhist),
            ("nhand", self.nhand == p.nhand),
            ("horizon", self.horizon == p.horizon),
            ("denoising_steps", self.denoising_steps == p.denoising_steps),
        ];
        for (name, ok) in agree {
            if !ok {
                return Err(field(name, "disagrees with the policy configuration in the same manifest".into()));
            }
        }
        self.execution.validate().map_err(|(key, reason)| field(&format!("execution.{key}"), reason))?;
        if self.rotation_format != "quat_xyzw" {
            return Err(field("rotation_format", format!("`{}` is not `quat_xyzw`", self.rotation_format)));
        }
        let ws = &self.workspace;
        if (0..3).any(|a| !(ws.min[a].is_finite() && ws.max[a].is_finite() && ws.min[a] < ws.max[a])) {
            return Err(field(
                "workspace",
                format!("bounds {:?} .. {:?} are not finite with min < max", ws.min, ws.max),
            ));
        }
        let [h, w] = self.image_size;
        let ncam = self.cameras.len();
        let n = p.scene_tokens();
        let expect = |g: &str, list: &[TensorSpec], name: &str, shape: Vec<usize>| -> Result<(), ArtifactError> {
            match list.iter().find(|t| t.name == name) {
                Some(t) if t.shape == shape => Ok(()),
                Some(t) => Err(field(
                    &format!("graphs.{g}.inputs[{name}].shape"),
                    format!("{:?} disagrees with the configuration, which implies {shape:?}", t.shape),
                )),
                None => Err(field(&format!("graphs.{g}.inputs"), format!("no input `{name}`"))),
            }
        };
        let enc = &self.graphs.encoder.inputs;
        expect("encoder", enc, "rgb", vec![1, ncam, 3, h, w])?;
        expect("encoder", enc, "scene_xyz", vec![1, n, 3])?;
        expect("encoder", enc, "text", vec![1, self.text_tokens, p.text_dim])?;
        expect("encoder", enc, "proprio", vec![1, self.nhist, self.nhand, 8])?;
        let den = &self.graphs.denoiser.inputs;
        expect("denoiser", den, "x_t", vec![1, self.horizon, self.nhand, 9])?;
        expect("denoiser", den, "t", vec![1])?;
        for input in den.iter().filter(|t| t.name != "x_t" && t.name != "t") {
            match self.graphs.encoder.outputs.iter().find(|o| o.name == input.name) {
                Some(o) if o.shape == input.shape => {}
                _ => {
                    return Err(field(
                        &format!("graphs.denoiser.inputs[{}]", input.name),
                        "is not an encoder output of the same name and shape".into(),
                    ));
                }
            }
        }
        Ok(())
    }
}
