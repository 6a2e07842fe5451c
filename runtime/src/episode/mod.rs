//! The episode store: what the bridge's recorder writes and training reads ("flowactor layout").
//!
//! A zarr **v2** store (readable by Python zarr 2 and 3, and by Diffusion Policy's replay buffer
//! code), Blosc lz4 compressed, one chunk per timestep:
//!
//! ```text
//! <store>/.zgroup, .zattrs        {"flowactor_episodes": 1, "layout": EpisodeLayout}
//! <store>/data/rgb                (T, ncam, 3, H, W)  uint8
//! <store>/data/depth              (T, ncam, H, W)     float16, metres along the optical axis
//! <store>/data/intrinsics         (T, ncam, 3, 3)     float32, pinhole K for H x W
//! <store>/data/extrinsics         (T, ncam, 4, 4)     float32, camera-to-world
//! <store>/data/joints             (T, nhand, J)       float32, joint positions (rad) + gripper
//! <store>/data/ee_pose            (T, nhand, 8)       float32, xyz (m), quaternion xyzw, openness [0, 1]
//! <store>/data/gripper_command    (T, nhand)          float32, commanded openness [0, 1]; NaN: unknown
//! <store>/data/ee_command         (T, nhand, 8)       float32, commanded tool pose and openness; NaN: unknown
//! <store>/meta/episode_ends       (E,)                int64, exclusive end frame of each episode
//! <store>/meta/.zattrs            {"instructions": [one string per episode]}
//! ```
//!
//! The openness in `ee_pose` is measured (from the finger position): while a gripper holds an
//! object it reads the object's width, not "closed". A policy trained to reproduce it would
//! command the fingers to the object's surface and let go, so training targets take the
//! commanded openness from `gripper_command` where it is known (the simulator's demonstrations;
//! a teleoperation recorder would store the leader's gripper) and the measured one elsewhere.
//! Likewise the arm: the measured pose trails the command by a few ticks and sags under gravity,
//! so a policy that learns measured poses and has them executed as commands moves late and
//! low; training targets take `ee_command` (the forward kinematics of the joints commanded at the
//! frame) where it is known. Stores written before either array existed read it as all NaN.
//!
//! Time is the first axis of every `data/` array; episode `e` spans frames
//! `episode_ends[e-1] .. episode_ends[e]`, as in Diffusion Policy's replay buffer. Calibration
//! is stored per frame (wrist cameras move with the arm), so an episode carries its own.
//!
//! Crash safety: [`EpisodeWriter::push`] writes each array's chunk for the frame (the file store
//! syncs every file it writes) and then that array's `.zarray` with the new length, so a frame is
//! either fully visible in an array or not at all. Metadata documents (`.zarray`, `meta/.zattrs`)
//! are replaced by writing `<key>.tmp` and renaming it over the old one, never rewritten in place:
//! a process killed mid-write leaves the old or the new document, never a truncated one. `meta/episode_ends` grows by one chunk (never
//! rewritten) when an episode ends. A process that dies mid-episode leaves every finished episode
//! readable; the frames of the unfinished one are reported by [`EpisodeStore::unfinished_frames`]
//! and ignored by training.
//!
//! This module never decodes images or unprojects depth: it stores and returns the recorded
//! bytes. It is behind the `episodes` cargo feature, so the robot runtime does not carry zarrs.

mod reader;
pub mod store;
mod writer;

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

pub use reader::EpisodeStore;
pub use writer::{EpisodeFrame, EpisodeWriter};

/// Version written to the root attributes; readers refuse others.
pub const FORMAT_VERSION: u64 = 1;

/// What every frame of a store holds (stored in the root attributes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeLayout {
    /// Camera names, in the order of the `ncam` axis.
    pub cameras: Vec<String>,
    /// Image height and width (pixels).
    pub image_size: [usize; 2],
    /// Arms, in the robot file's order.
    pub nhand: usize,
    /// Joint values per arm (arm joints + gripper).
    pub joints_per_arm: usize,
    /// Recording rate (frames per second), for velocities.
    pub fps: f64,
    /// Depths accepted as measurements, `near < d <= far` (metres).
    pub depth_range: [f32; 2],
}

impl EpisodeLayout {
    fn check(&self) -> Result<(), EpisodeError> {
        let bad = |field: &'static str, reason: String| Err(EpisodeError::Layout { field, reason });
        if self.cameras.is_empty() {
            return bad("cameras", "at least one camera is needed".into());
        }
        if self.image_size.contains(&0) {
            return bad("image_size", format!("{:?} has an empty side", self.image_size));
        }
        if !(1..=2).contains(&self.nhand) {
            return bad("nhand", format!("must be 1 or 2, got {}", self.nhand));
        }
        if self.joints_per_arm == 0 {
            return bad("joints_per_arm", "must be at least 1".into());
        }
        if !(self.fps.is_finite() && self.fps > 0.0) {
            return bad("fps", format!("must be positive, got {}", self.fps));
        }
        let [near, far] = self.depth_range;
        if !(near.is_finite() && far.is_finite() && 0.0 <= near && near < far) {
            return bad("depth_range", format!("need 0 <= near < far, got {:?}", self.depth_range));
        }
        Ok(())
    }

    pub(crate) fn pixels(&self) -> usize {
        self.image_size[0] * self.image_size[1]
    }
}

/// Why an episode store could not be written or read. Every variant names the store or field.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum EpisodeError {
    #[error("{}: no episode store here (no .zgroup)", .path.display())]
    Missing { path: PathBuf },
    #[error("{}: {reason}", .path.display())]
    Format { path: PathBuf, reason: String },
    #[error("episode layout `{field}`: {reason}")]
    Layout { field: &'static str, reason: String },
    #[error("frame `{field}`: expected {expected} values, got {got}")]
    FrameSize { field: &'static str, expected: usize, got: usize },
    #[error("{what}: {reason}")]
    State { what: &'static str, reason: String },
    #[error("{}: zarr: {message}", .path.display())]
    Zarr { path: PathBuf, message: String },
    #[error("{}: array `{array}` has no chunk `{chunk}` (deleted or never written): refusing to read it as zeros", .path.display())]
    MissingChunk { path: PathBuf, array: String, chunk: String },
}
