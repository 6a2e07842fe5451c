//! The episode store's layout for a robot file, and the bridge's inputs converted into its rows
//! (docs/DATASET.md).
//!
//! What it is for: one definition of what a recorded timestep holds, shared by whatever writes or
//! reads episodes against a robot file (recording, replay, the simulator's demonstrations): the
//! layout (cameras, image size, joints per arm, depth range), tool poses as stored rows and rgb8
//! rows as planes (depth as f16 metres: [`crate::observation::DepthPixels::to_f16_metres`]).
//!
//! What it must never do: write anything, or accept a robot file whose cameras the store cannot
//! hold together (one image size for all of them).

use flowactor_runtime::config::robot::RobotConfig;
use flowactor_runtime::episode::EpisodeLayout;
use flowactor_runtime::geometry::matrix_to_quat_xyzw;
use nalgebra::{Matrix3, Matrix4};

use crate::kinematics::JOINT_COUNT;

/// Joint values stored per arm: the six arm joints and the gripper motor angle.
pub const JOINTS_PER_ARM: usize = JOINT_COUNT + 1;

/// A robot file the episode store cannot hold, naming its key.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("robot file: {field}: {reason}")]
pub struct LayoutError {
    pub field: String,
    pub reason: String,
}

/// The store layout for `robot` recorded at `fps`.
pub fn layout(robot: &RobotConfig, fps: f64) -> Result<EpisodeLayout, LayoutError> {
    let first = robot.cameras.first().ok_or_else(|| LayoutError {
        field: "cameras".into(),
        reason: "at least one camera is needed to record".into(),
    })?;
    for c in &robot.cameras {
        if (c.width, c.height) != (first.width, first.height) {
            return Err(LayoutError {
                field: format!("cameras.{}", c.name),
                reason: format!(
                    "{}x{} differs from `{}`'s {}x{}: the store holds one image size",
                    c.width, c.height, first.name, first.width, first.height
                ),
            });
        }
    }
    // The store holds one accepted depth range: the widest of the cameras'.
    let near = robot.cameras.iter().map(|c| c.depth.near).fold(f64::INFINITY, f64::min);
    let far = robot.cameras.iter().map(|c| c.depth.far).fold(0.0, f64::max);
    Ok(EpisodeLayout {
        cameras: robot.cameras.iter().map(|c| c.name.clone()).collect(),
        image_size: [first.height as usize, first.width as usize],
        nhand: robot.arms.len(),
        joints_per_arm: JOINTS_PER_ARM,
        fps,
        depth_range: [near as f32, far as f32],
    })
}

/// One arm's tool pose as stored: xyz, quaternion xyzw, openness.
pub fn ee_row(pose: &Matrix4<f64>, openness: f64, out: &mut Vec<f32>) -> Result<(), LayoutError> {
    let r: Matrix3<f32> = pose.fixed_view::<3, 3>(0, 0).into_owned().cast::<f32>();
    let q = matrix_to_quat_xyzw(&r).map_err(|e| LayoutError {
        field: "arms".into(),
        reason: format!("forward kinematics gave a non-rotation: {e}"),
    })?;
    out.extend([pose[(0, 3)] as f32, pose[(1, 3)] as f32, pose[(2, 3)] as f32]);
    out.extend(q);
    out.push(openness as f32);
    Ok(())
}

/// rgb8 rows (H, W, 3) to planes (3, H, W); `out` has the plane size.
pub fn hwc_to_chw(hwc: &[u8], out: &mut [u8]) {
    let pixels = out.len() / 3;
    for (p, px) in hwc.chunks_exact(3).take(pixels).enumerate() {
        out[p] = px[0];
        out[pixels + p] = px[1];
        out[2 * pixels + p] = px[2];
    }
}
