//! The official reference case as the ONNX tests use it: the imported 1-camera model and the
//! case's inputs with token positions lifted by the runtime geometry core.
#![allow(dead_code, clippy::unwrap_used)]

use std::collections::HashMap;
use std::path::PathBuf;

use burn::tensor::Device;
use flowactor_export::import::Checkpoint;
use flowactor_export::model::FlowMatchActor;
use flowactor_export::onnx::check::Inputs;
use flowactor_runtime::config::{PolicyConfig, load};
use flowactor_runtime::geometry::lift_point_map;

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

pub fn config(name: &str) -> PolicyConfig {
    load(root().join(format!("configs/policy/{name}.toml"))).unwrap()
}

/// Burn's random stream is one per process: tests that seed it and draw weights at the same time
/// interleave their draws, and each then gets a different model on every run (a check against a
/// threshold, such as the density-biased sample's 97% overlap with tract, moves with it). Every
/// draw of a test binary (seeded models and the reference model's initialisation before its
/// weights are loaded) holds this lock.
static DRAWS: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// A random model of `cfg` from `seed`, drawn while no other test draws.
pub fn seeded_model(cfg: &PolicyConfig, seed: u64, device: &Device) -> FlowMatchActor {
    let _one = DRAWS.lock().unwrap_or_else(|e| e.into_inner());
    device.seed(seed);
    FlowMatchActor::random(cfg, ([-0.5, 0.0, 0.0], [0.5, 1.0, 0.6]), device)
}

/// A case of shared/fixtures/3dfa-reference (one camera): the imported PerAct2-size model, its
/// config, and every case tensor.
pub struct ReferenceCase {
    pub name: String,
    pub model: FlowMatchActor,
    pub cfg: PolicyConfig,
    pub tensors: HashMap<String, Vec<f32>>,
}

impl ReferenceCase {
    /// `name`: `cam1-keypose` (two arms) or `uni1-keypose` (one arm).
    pub fn load(name: &str, device: &Device) -> Self {
        let dir = flowactor_runtime::reference_cases::dir(&root()).join(name);
        let mut cfg = config("peract2");
        cfg.cameras = vec!["front".into()];
        let meta: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("meta.json")).unwrap()).unwrap();
        cfg.nhand = meta["config"]["nhand"].as_u64().unwrap() as usize;
        let model = {
            let _one = DRAWS.lock().unwrap_or_else(|e| e.into_inner());
            FlowMatchActor::from_checkpoint(&cfg, Checkpoint::from_pth(dir.join("checkpoint.pth")).unwrap(), device)
                .unwrap()
        };
        let bytes = std::fs::read(dir.join("case.safetensors")).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let tensors = st
            .tensors()
            .into_iter()
            .map(|(n, v)| (n, v.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()))
            .collect();
        Self { name: name.to_string(), model, cfg, tensors }
    }

    pub fn get(&self, name: &str) -> Vec<f32> {
        self.tensors.get(name).unwrap_or_else(|| panic!("case has no {name}")).clone()
    }

    /// Relative L2 error of `trajectory` against the official `output.trajectory`, each quaternion
    /// taken in the reference's hemisphere (q and -q are one rotation).
    pub fn trajectory_error(&self, trajectory: &[f32]) -> f64 {
        let reference = self.get("output.trajectory");
        let mut ours = trajectory.to_vec();
        for (o, r) in ours.chunks_mut(8).zip(reference.chunks(8)) {
            if o[3..7].iter().zip(&r[3..7]).map(|(a, b)| a * b).sum::<f32>() < 0.0 {
                o[3..7].iter_mut().for_each(|x| *x = -*x);
            }
        }
        flowactor_export::onnx::check::rel_l2(&ours, &reference)
    }

    /// The bound on an engine's trajectory on its own density-biased sample. Tokens at the
    /// selection boundary are decided by f32 rounding; on uni1-keypose three of 256 differ from
    /// the official sample, which moves the trajectory to about 1.4e-4 (reference_parity checks
    /// the rollout on the official sample within 1e-4). cam1-keypose holds 1e-4.
    pub fn trajectory_bound(&self) -> f64 {
        if self.name == "cam1-keypose" { 1e-4 } else { 5e-4 }
    }

    /// The case's inputs, token positions lifted from `input.pcd`.
    pub fn inputs(&self) -> Inputs {
        let mut scene_xyz = vec![0.0f32; 1024 * 3];
        lift_point_map(&self.get("input.pcd"), 256, 256, 8, &mut scene_xyz).unwrap();
        Inputs {
            rgb: self.get("input.rgb"),
            scene_xyz,
            text: self.get("input.text_features"),
            proprio: self.get("input.proprio"),
            noise: self.get("input.noise"),
        }
    }
}

/// A plausible observation for any artifact: a flat table 0.75-0.8 m below a downward camera,
/// the same frame for every camera.
pub struct Scene {
    pub rgb: Vec<u8>,
    pub depth: Vec<f32>,
    pub proprio: Vec<f32>,
    pub text: Vec<f32>,
}

impl Scene {
    pub fn new(m: &flowactor_runtime::artifact::Manifest) -> Self {
        let [h, w] = m.image_size;
        Self {
            rgb: (0..h * w * 3).map(|i| (i * 7 % 251) as u8).collect(),
            depth: (0..h * w).map(|i| 0.75 + 0.05 * ((i % w) as f32 / w as f32)).collect(),
            proprio: (0..m.nhist * m.nhand)
                .flat_map(|i| [0.1 * (i % 2) as f32 - 0.05, 0.5, 0.2, 0.0, 0.0, 0.0, 1.0, 1.0])
                .collect(),
            text: (0..m.text_tokens * 512).map(|i| ((i % 13) as f32 - 6.0) / 10.0).collect(),
        }
    }

    /// One frame per artifact camera.
    pub fn frames<'a>(
        &'a self,
        m: &'a flowactor_runtime::artifact::Manifest,
    ) -> Vec<flowactor_runtime::CameraFrame<'a>> {
        let [h, w] = m.image_size;
        m.cameras
            .iter()
            .map(|name| flowactor_runtime::CameraFrame {
                name,
                width: w,
                height: h,
                rgb: &self.rgb,
                depth: flowactor_runtime::Depth::F32Metres(&self.depth),
                intrinsics: [[158.0, 0.0, 127.5], [0.0, 158.0, 127.5], [0.0, 0.0, 1.0]],
                camera_to_world: [
                    [1.0, 0.0, 0.0, 0.0],
                    [0.0, -1.0, 0.0, 0.6],
                    [0.0, 0.0, -1.0, 0.8],
                    [0.0, 0.0, 0.0, 1.0],
                ],
            })
            .collect()
    }
}
