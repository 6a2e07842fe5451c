//! Embedding the runtime: load a model artifact once, then turn observations into action chunks.
//!
//! ```sh
//! cargo run --release --example embed_policy                  # the committed sim policy
//! cargo run --release --example embed_policy -- artifacts/my-policy "transfer the cube"
//! ```
//!
//! The observation here is synthetic (a grey table 0.7 m below a camera looking straight down, the
//! hands at rest in the middle of the workspace); on a robot each field comes from a sensor. Every
//! buffer is allocated before the loop: `Policy::step` allocates nothing on the native engine.

use std::time::Instant;

use flowactor_runtime::language::fallback_features;
use flowactor_runtime::{ActionChunk, CameraFrame, Depth, Observation, Policy, RuntimeOptions};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let dir = args.next().unwrap_or_else(|| concat!(env!("CARGO_MANIFEST_DIR"), "/assets/sim/compact-128").into());
    let instruction = args.next().unwrap_or_else(|| "transfer_cube".into());

    let mut policy = Policy::load(&dir, RuntimeOptions { threads: 2, ..RuntimeOptions::default() })?;
    let m = policy.manifest().clone();
    let [h, w] = m.image_size;
    println!("{dir}: {} camera(s) at {w}x{h}, {} hand(s), horizon {}", m.cameras.len(), m.nhand, m.horizon);

    // The artifact's own instruction features when it carries a table, else the fallback the
    // policy was trained with for unknown text.
    let text = match policy.instructions() {
        Some(bank) => bank.get(&instruction)?.1.to_vec(),
        None => fallback_features(&instruction, 512),
    };

    // One frame per artifact camera, in its order: rgb8, depth in metres, K, camera-to-world.
    let rgb = vec![128u8; h * w * 3];
    let depth = vec![0.7f32; h * w];
    let f = w as f32;
    let intrinsics = [[f, 0.0, w as f32 / 2.0], [0.0, f, h as f32 / 2.0], [0.0, 0.0, 1.0]];
    let centre: Vec<f32> = (0..3).map(|i| (m.workspace.min[i] + m.workspace.max[i]) / 2.0).collect();
    // Looking down (-z) from 0.7 m above the table's centre; image rows run along -y.
    let camera_to_world =
        [[1.0, 0.0, 0.0, centre[0]], [0.0, -1.0, 0.0, centre[1]], [0.0, 0.0, -1.0, 0.7], [0.0, 0.0, 0.0, 1.0]];
    let frames: Vec<CameraFrame<'_>> = m
        .cameras
        .iter()
        .map(|name| CameraFrame {
            name,
            width: w,
            height: h,
            rgb: &rgb,
            depth: Depth::F32Metres(&depth),
            intrinsics,
            camera_to_world,
        })
        .collect();
    // nhist * nhand poses, oldest first: xyz, quaternion xyzw, openness.
    let pose = [centre[0], centre[1], centre[2], 0.0, 0.0, 0.0, 1.0, 1.0];
    let proprioception: Vec<f32> = pose.iter().copied().cycle().take(m.nhist * m.nhand * 8).collect();
    let observation = Observation { cameras: &frames, proprioception: &proprioception, instruction: &text };

    let mut chunk = ActionChunk::for_policy(&policy);
    for step in 0..5 {
        let start = Instant::now();
        policy.step(&observation, &mut chunk)?;
        let p = chunk.pose(0, 0);
        println!(
            "step {step}: {:.1} ms; hand 0 first pose xyz ({:.3}, {:.3}, {:.3}) m, openness {:.2}",
            start.elapsed().as_secs_f64() * 1e3,
            p[0],
            p[1],
            p[2],
            p[7]
        );
    }
    Ok(())
}
