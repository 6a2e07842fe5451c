//! Shared by the training tests: a tiny policy and training file, and a small synthetic episode
//! store written through the episode writer the bridge records with.

#![allow(dead_code)]

use std::path::{Path, PathBuf};

use flowactor_runtime::episode::{EpisodeFrame, EpisodeLayout, EpisodeWriter};
use half::f16;

pub const H: usize = 64;
pub const W: usize = 64;
/// Frames per episode.
pub const FRAMES: usize = 12;

/// A tiny policy: compact backbone, C = 24, one 64x64 camera, two arms, horizon 2.
pub const TINY_POLICY: &str = r#"
name = "tiny"
backbone = "compact"
embedding_dim = 24
num_attn_heads = 2
cameras = ["top"]
image_size = [64, 64]
nhand = 2
nhist = 2
horizon = 2
text_dim = 32
num_vis_instr_attn_layers = 1
num_shared_attn_layers = 1
subsampling_factor = 4
denoising_steps = 5
dropout = 0.0

[compact_backbone]
widths = [8, 16, 16]

[quirks]
tiled_time_index = false
"#;

/// A training file for the tiny policy on `store`, writing to `out`.
pub fn tiny_train_file(steps: usize, checkpoint_every: usize, validate_every: usize, lr: f64) -> String {
    format!(
        r#"
policy = "tiny-policy.toml"
batch_size = 8
steps = {steps}
seed = 3
logit_normal_std = 1.5
workspace_buffer = 0.04
checkpoint_every = {checkpoint_every}
validate_every = {validate_every}
output_dir = "run"

[dataset]
path = "episodes.zarr"
layout = "flowactor"
targets = "trajectory"
trajectory_interval = 1
validation_fraction = 0.25

[optimizer]
learning_rate = {lr}
betas = [0.9, 0.95]
weight_decay = 1e-10
schedule = "constant"
warmup_steps = 0
grad_clip_norm = 10.0

[loss]
position = 30.0
rotation = 10.0
openness = 1.0

[augmentation]
enabled = false
scale = [0.75, 1.25]
probability = 0.8
"#
    )
}

/// A fresh folder under the target directory.
pub fn scratch(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    if dir.exists() {
        std::fs::remove_dir_all(&dir).unwrap();
    }
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Where the cube of episode `e` sits (x, y), metres.
pub fn cube_xy(e: usize) -> [f32; 2] {
    let a = e as f32 * 2.1;
    [0.15 * a.cos(), 0.15 * a.sin()]
}

/// End-effector pose of `arm` at frame `f` of episode `e`: from its start pose straight to
/// above the cube, gripper open for the first half; identity orientation.
pub fn ee_pose(e: usize, arm: usize, f: usize) -> [f32; 8] {
    let [cx, cy] = cube_xy(e);
    let start = if arm == 0 { [-0.25, 0.0, 0.30] } else { [0.25, 0.0, 0.30] };
    let goal = [cx + if arm == 0 { -0.05 } else { 0.05 }, cy, 0.12];
    let s = f as f32 / (FRAMES - 1) as f32;
    let p: Vec<f32> = (0..3).map(|a| start[a] + (goal[a] - start[a]) * s).collect();
    let open = if f < FRAMES / 2 { 1.0 } else { 0.0 };
    [p[0], p[1], p[2], 0.0, 0.0, 0.0, 1.0, open]
}

/// The measured openness of a gripper holding the cube (its command is 0).
pub const HELD_OPENNESS: f32 = 0.6;

/// Writes `episodes` episodes of a table seen from above with one cube per episode.
pub fn write_episodes(path: &Path, episodes: usize) {
    write_episodes_with(path, episodes, 1, None);
}

/// As [`write_episodes`], with every image `scale` times larger (each pixel repeated) and the
/// intrinsics of the larger image (the same scene, recorded at another resolution), and, with
/// `command_offset`, commanded tool poses (`ee_command`) that are the measured ones moved by it
/// (without, the commands are unknown).
pub fn write_episodes_with(path: &Path, episodes: usize, scale: usize, command_offset: Option<[f32; 3]>) {
    let layout = EpisodeLayout {
        cameras: vec!["top".into()],
        image_size: [H * scale, W * scale],
        nhand: 2,
        joints_per_arm: 7,
        fps: 10.0,
        depth_range: [0.05, 3.0],
    };
    let mut w = EpisodeWriter::create(path, layout).unwrap();
    // Camera 1 m above the table looking down: camera x = world x, camera y = -world y.
    let (f, c) = (60.0f32, (W as f32 - 1.0) / 2.0);
    let sf = scale as f32;
    // Pixel centres: u' + 0.5 = s (u + 0.5).
    let (fs, cs) = (f * sf, c * sf + 0.5 * (sf - 1.0));
    let intrinsics = [fs, 0.0, cs, 0.0, fs, cs, 0.0, 0.0, 1.0];
    let extrinsics = [1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    for e in 0..episodes {
        w.begin_episode("pick up the cube").unwrap();
        let [cx, cy] = cube_xy(e);
        for t in 0..FRAMES {
            let mut rgb = vec![0u8; 3 * H * W];
            let mut depth = vec![f16::from_f32(1.0); H * W];
            for v in 0..H {
                for u in 0..W {
                    let (x, y) = ((u as f32 - c) / f, -(v as f32 - c) / f);
                    let on_cube = (x - cx).abs() < 0.06 && (y - cy).abs() < 0.06;
                    let i = v * W + u;
                    if on_cube {
                        depth[i] = f16::from_f32(0.9);
                        rgb[i] = 220;
                        rgb[H * W + i] = 30;
                        rgb[2 * H * W + i] = 30;
                    } else {
                        rgb[i] = 120;
                        rgb[H * W + i] = 120;
                        rgb[2 * H * W + i] = 110;
                    }
                }
            }
            let (rgb, depth) = if scale == 1 {
                (rgb, depth)
            } else {
                let (sh, sw) = (H * scale, W * scale);
                let at = |v: usize, u: usize| (v / scale) * W + u / scale;
                let rgb: Vec<u8> = (0..3)
                    .flat_map(|ch| (0..sh * sw).map(move |i| (ch, i)))
                    .map(|(ch, i)| rgb[ch * H * W + at(i / sw, i % sw)])
                    .collect();
                let depth: Vec<f16> = (0..sh * sw).map(|i| depth[at(i / sw, i % sw)]).collect();
                (rgb, depth)
            };
            let mut ee: Vec<f32> = (0..2).flat_map(|arm| ee_pose(e, arm, t)).collect();
            // The commanded openness is the plan's; the measured one reads the cube's width while
            // a gripper holds it, as on the robot (training targets must use the command).
            let command = [ee[7], ee[15]];
            let ee_command: Vec<f32> = match command_offset {
                Some(d) => ee
                    .chunks_exact(8)
                    .flat_map(|p| [p[0] + d[0], p[1] + d[1], p[2] + d[2], p[3], p[4], p[5], p[6], p[7]])
                    .collect(),
                None => vec![f32::NAN; 16],
            };
            for arm in 0..2 {
                if ee[arm * 8 + 7] == 0.0 {
                    ee[arm * 8 + 7] = HELD_OPENNESS;
                }
            }
            let joints: Vec<f32> = (0..14).map(|j| (j as f32 * 0.1) + t as f32 * 0.05).collect();
            w.push(&EpisodeFrame {
                rgb: &rgb,
                depth: &depth,
                intrinsics: &intrinsics,
                extrinsics: &extrinsics,
                joints: &joints,
                ee_pose: &ee,
                gripper_command: &command,
                ee_command: &ee_command,
            })
            .unwrap();
        }
        w.end_episode().unwrap();
    }
}

/// A folder with the tiny policy, a training file and `episodes` episodes; returns the
/// training file's path.
pub fn tiny_setup(name: &str, episodes: usize, train_file: &str) -> PathBuf {
    let dir = scratch(name);
    std::fs::write(dir.join("tiny-policy.toml"), TINY_POLICY).unwrap();
    std::fs::write(dir.join("train.toml"), train_file).unwrap();
    write_episodes(&dir.join("episodes.zarr"), episodes);
    dir.join("train.toml")
}
