//! Reading a store written by [`super::EpisodeWriter`] (or by anything that writes the same layout).

use std::ops::Range;
use std::path::{Path, PathBuf};

use half::f16;
use zarrs::array::Array;
use zarrs::filesystem::FilesystemStore;
use zarrs::group::Group;

use super::store::{self, zarr_err};
use super::writer::frame_shapes;
use super::{EpisodeError, EpisodeLayout, FORMAT_VERSION};

/// An opened episode store. Poses and calibration of finished episodes are read into memory at
/// open (a few hundred bytes a frame); images and depth stay on disk until asked for.
#[derive(Debug)]
pub struct EpisodeStore {
    root: PathBuf,
    layout: EpisodeLayout,
    rgb: Array<FilesystemStore>,
    depth: Array<FilesystemStore>,
    intrinsics: Vec<f32>,
    extrinsics: Vec<f32>,
    joints: Vec<f32>,
    ee_pose: Vec<f32>,
    gripper_command: Vec<f32>,
    ee_command: Vec<f32>,
    episodes: Vec<Range<usize>>,
    instructions: Vec<String>,
    unfinished: usize,
}

impl EpisodeStore {
    /// Opens the store at `path`.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, EpisodeError> {
        let root = store::existing(path.as_ref())?;
        let format = |reason: String| EpisodeError::Format { path: root.clone(), reason };
        let storage = store::storage(&root)?;
        let group = Group::open(storage.clone(), "/").map_err(|e| zarr_err(&root, e))?;
        let attrs = group.attributes();
        match attrs.get("flowactor_episodes").and_then(|v| v.as_u64()) {
            Some(FORMAT_VERSION) => {}
            Some(v) => return Err(format(format!("episode format {v}, this build reads {FORMAT_VERSION}"))),
            None => return Err(format("no `flowactor_episodes` attribute: not a flowactor episode store".into())),
        }
        let layout: EpisodeLayout = attrs
            .get("layout")
            .cloned()
            .ok_or_else(|| format("no `layout` attribute".into()))
            .and_then(|v| serde_json::from_value(v).map_err(|e| format(format!("attribute `layout`: {e}"))))?;
        layout.check()?;

        let mut arrays = Vec::new();
        for (name, per_frame, _) in frame_shapes(&layout) {
            // Stores written before `gripper_command` or `ee_command` existed lack them: read as
            // unknown (NaN).
            let optional = matches!(name, "gripper_command" | "ee_command");
            if optional && !root.join(format!("data/{name}/.zarray")).exists() {
                arrays.push(None);
                continue;
            }
            let trailing: Vec<Option<u64>> = per_frame.iter().map(|&s| Some(s)).collect();
            arrays.push(Some(store::open_array(&storage, &root, &format!("/data/{name}"), &trailing)?));
        }
        // A crash can leave arrays one frame apart: only frames present everywhere count.
        let frames = arrays.iter().flatten().map(|a| a.shape()[0]).min().unwrap_or(0) as usize;
        let ends_array = store::open_array(&storage, &root, "/meta/episode_ends", &[])?;
        let ends: Vec<i64> = store::read_all(&ends_array, &root)?;
        let mut episodes = Vec::with_capacity(ends.len());
        let mut start = 0usize;
        for (e, &end) in ends.iter().enumerate() {
            let end =
                usize::try_from(end).map_err(|_| format(format!("meta/episode_ends[{e}] = {end} is negative")))?;
            if end <= start || end > frames {
                return Err(format(format!(
                    "meta/episode_ends[{e}] = {end} must lie in ({start}, {frames}] (episodes are non-empty and in order)"
                )));
            }
            episodes.push(start..end);
            start = end;
        }
        let meta = Group::open(storage.clone(), "/meta").map_err(|e| zarr_err(&root, e))?;
        let instructions: Vec<String> = meta
            .attributes()
            .get("instructions")
            .and_then(|v| v.as_array())
            .map(|a| a.iter().filter_map(|s| s.as_str().map(str::to_string)).collect())
            .unwrap_or_default();
        if instructions.len() < episodes.len() {
            return Err(format(format!(
                "meta attribute `instructions` has {} entries for {} episodes",
                instructions.len(),
                episodes.len()
            )));
        }
        let finished = start as u64;
        let mut arrays = arrays.into_iter();
        let mut next = || arrays.next().flatten().ok_or_else(|| format("internal: array list".into()));
        let rgb = next()?;
        let depth = next()?;
        let intrinsics = store::read_rows(&next()?, &root, 0..finished)?;
        let extrinsics = store::read_rows(&next()?, &root, 0..finished)?;
        let joints = store::read_rows(&next()?, &root, 0..finished)?;
        let ee_pose = store::read_rows(&next()?, &root, 0..finished)?;
        let mut optional = |per_frame: usize| -> Result<Vec<f32>, EpisodeError> {
            match arrays.next().flatten() {
                Some(a) => store::read_rows(&a, &root, 0..finished),
                None => Ok(vec![f32::NAN; start * per_frame]),
            }
        };
        let gripper_command = optional(layout.nhand)?;
        let ee_command = optional(layout.nhand * 8)?;
        Ok(Self {
            unfinished: frames - start,
            root,
            layout,
            rgb,
            depth,
            intrinsics,
            extrinsics,
            joints,
            ee_pose,
            gripper_command,
            ee_command,
            episodes,
            instructions,
        })
    }

    /// Where the store is.
    pub fn path(&self) -> &Path {
        &self.root
    }

    pub fn layout(&self) -> &EpisodeLayout {
        &self.layout
    }

    /// Frame ranges of the finished episodes.
    pub fn episodes(&self) -> &[Range<usize>] {
        &self.episodes
    }

    /// The instruction of episode `e`.
    pub fn instruction(&self, e: usize) -> &str {
        self.instructions.get(e).map_or("", String::as_str)
    }

    /// Frames after the last finished episode (an episode cut off by a crash or still recording).
    pub fn unfinished_frames(&self) -> usize {
        self.unfinished
    }

    fn check_frame(&self, t: usize) -> Result<(), EpisodeError> {
        let frames = self.episodes.last().map_or(0, |r| r.end);
        if t < frames {
            Ok(())
        } else {
            Err(EpisodeError::State {
                what: "frame",
                reason: format!("frame {t} is not in a finished episode ({frames} frames)"),
            })
        }
    }

    /// RGB of frame `t`, (ncam, 3, H, W) uint8.
    pub fn rgb(&self, t: usize) -> Result<Vec<u8>, EpisodeError> {
        self.check_frame(t)?;
        store::read_rows(&self.rgb, &self.root, t as u64..t as u64 + 1)
    }

    /// Depth of frame `t`, (ncam, H, W) metres.
    pub fn depth(&self, t: usize) -> Result<Vec<f16>, EpisodeError> {
        self.check_frame(t)?;
        store::read_rows(&self.depth, &self.root, t as u64..t as u64 + 1)
    }

    fn row(v: &[f32], t: usize, n: usize) -> &[f32] {
        v.get(t * n..(t + 1) * n).unwrap_or(&[])
    }

    /// Intrinsics of frame `t`, (ncam, 3, 3); empty outside finished episodes.
    pub fn intrinsics(&self, t: usize) -> &[f32] {
        Self::row(&self.intrinsics, t, self.layout.cameras.len() * 9)
    }

    /// Camera-to-world extrinsics of frame `t`, (ncam, 4, 4).
    pub fn extrinsics(&self, t: usize) -> &[f32] {
        Self::row(&self.extrinsics, t, self.layout.cameras.len() * 16)
    }

    /// Joint positions of frame `t`, (nhand, J).
    pub fn joints(&self, t: usize) -> &[f32] {
        Self::row(&self.joints, t, self.layout.nhand * self.layout.joints_per_arm)
    }

    /// End-effector poses of frame `t`, (nhand, 8).
    pub fn ee_pose(&self, t: usize) -> &[f32] {
        Self::row(&self.ee_pose, t, self.layout.nhand * 8)
    }

    /// Commanded gripper openness of frame `t`, (nhand,); NaN where unknown.
    pub fn gripper_command(&self, t: usize) -> &[f32] {
        Self::row(&self.gripper_command, t, self.layout.nhand)
    }

    /// Commanded tool poses of frame `t`, (nhand, 8) like [`EpisodeStore::ee_pose`]; NaN where
    /// unknown.
    pub fn ee_command(&self, t: usize) -> &[f32] {
        Self::row(&self.ee_command, t, self.layout.nhand * 8)
    }
}
