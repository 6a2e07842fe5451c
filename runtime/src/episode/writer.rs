//! Appending episodes to a store, one chunk per array per frame (see the module docs for the
//! layout and what survives a crash).

use std::path::{Path, PathBuf};

use half::f16;
use zarrs::array::Array;
use zarrs::filesystem::FilesystemStore;
use zarrs::group::Group;

use super::store::{self, DType, Storage, zarr_err};
use super::{EpisodeError, EpisodeLayout, FORMAT_VERSION};

/// One recorded timestep, borrowed from the recorder's buffers.
#[derive(Debug, Clone, Copy)]
pub struct EpisodeFrame<'a> {
    /// (ncam, 3, H, W) uint8.
    pub rgb: &'a [u8],
    /// (ncam, H, W) metres.
    pub depth: &'a [f16],
    /// (ncam, 3, 3) row-major pinhole K.
    pub intrinsics: &'a [f32],
    /// (ncam, 4, 4) row-major camera-to-world.
    pub extrinsics: &'a [f32],
    /// (nhand, J).
    pub joints: &'a [f32],
    /// (nhand, 8): xyz, quaternion xyzw, openness (measured: while an object is held it reads
    /// the object's width).
    pub ee_pose: &'a [f32],
    /// (nhand,): the gripper openness commanded at this frame, what a policy must reproduce to
    /// hold an object; NaN where the recorder does not know the command (training then falls back
    /// to the measured openness).
    pub gripper_command: &'a [f32],
    /// (nhand, 8): the tool pose the arm was commanded to at this frame (forward kinematics of
    /// the joint command) with the commanded openness: what was executed, which the measured pose
    /// trails by a few ticks and sags below under gravity. NaN where the recorder does not know
    /// the command (training then falls back to `ee_pose`).
    pub ee_command: &'a [f32],
}

/// The `data/` arrays in write order, with their per-frame shape.
pub(crate) fn frame_shapes(l: &EpisodeLayout) -> [(&'static str, Vec<u64>, DType); 8] {
    let (c, h, w) = (l.cameras.len() as u64, l.image_size[0] as u64, l.image_size[1] as u64);
    let n = l.nhand as u64;
    [
        ("rgb", vec![c, 3, h, w], DType::U8),
        ("depth", vec![c, h, w], DType::F16),
        ("intrinsics", vec![c, 3, 3], DType::F32),
        ("extrinsics", vec![c, 4, 4], DType::F32),
        ("joints", vec![n, l.joints_per_arm as u64], DType::F32),
        ("ee_pose", vec![n, 8], DType::F32),
        // Added after format 1's first stores: readers treat a missing array as all NaN.
        ("gripper_command", vec![n], DType::F32),
        ("ee_command", vec![n, 8], DType::F32),
    ]
}

/// Writes episodes into a new store, or after the last episode of an existing one.
#[derive(Debug)]
pub struct EpisodeWriter {
    root: PathBuf,
    layout: EpisodeLayout,
    arrays: Vec<Array<FilesystemStore>>,
    episode_ends: Array<FilesystemStore>,
    meta: Group<FilesystemStore>,
    storage: Storage,
    instructions: Vec<String>,
    frames: u64,
    /// Frame where the open episode started, if one is open.
    open: Option<u64>,
}

impl EpisodeWriter {
    /// Creates an empty store at `path` (the folder must not hold a store already).
    pub fn create(path: impl AsRef<Path>, layout: EpisodeLayout) -> Result<Self, EpisodeError> {
        let root = path.as_ref().to_path_buf();
        layout.check()?;
        if store::is_v2_group(&root) {
            return Err(EpisodeError::State {
                what: "create",
                reason: format!("{} already holds a zarr store; refusing to overwrite it", root.display()),
            });
        }
        let storage: Storage = store::storage(&root)?;
        let mut attrs = serde_json::Map::new();
        attrs.insert("flowactor_episodes".into(), FORMAT_VERSION.into());
        attrs.insert("layout".into(), serde_json::to_value(&layout).map_err(|e| zarr_err(&root, e))?);
        store::create_group(&storage, &root, "/", attrs)?;
        store::create_group(&storage, &root, "/data", serde_json::Map::new())?;
        let meta = store::create_group(&storage, &root, "/meta", instructions_attr(&[]))?;
        let mut arrays = Vec::new();
        for (name, per_frame, dtype) in frame_shapes(&layout) {
            let mut shape = vec![0];
            shape.extend(&per_frame);
            let mut chunks = vec![1];
            chunks.extend(&per_frame);
            // Calibration and poses are tiny: compressing them buys nothing.
            let compress = matches!(name, "rgb" | "depth");
            arrays.push(store::create_array(
                &storage,
                &root,
                &format!("/data/{name}"),
                &shape,
                &chunks,
                dtype,
                compress,
            )?);
        }
        let episode_ends = store::create_array(&storage, &root, "/meta/episode_ends", &[0], &[1], DType::I64, false)?;
        Ok(Self { root, layout, arrays, episode_ends, meta, storage, instructions: Vec::new(), frames: 0, open: None })
    }

    /// Opens the store at `path` to add episodes after its last one, or creates it when the
    /// folder holds none. An existing store must have `layout` (same cameras, image size, arms,
    /// rate and depth range) and no unfinished episode (the frames of a killed recording are
    /// kept, not written over: record into a new store, or read them with
    /// [`EpisodeStore::unfinished_frames`](super::EpisodeStore::unfinished_frames)).
    pub fn create_or_append(path: impl AsRef<Path>, layout: EpisodeLayout) -> Result<Self, EpisodeError> {
        let root = path.as_ref().to_path_buf();
        if !store::is_v2_group(&root) {
            return Self::create(root, layout);
        }
        let existing = super::EpisodeStore::open(&root)?;
        let refuse = |reason: String| EpisodeError::State { what: "append", reason };
        if *existing.layout() != layout {
            return Err(refuse(format!(
                "{} holds episodes of another layout ({:?}), this recording's is {:?}: record into a new store",
                root.display(),
                existing.layout(),
                layout
            )));
        }
        if existing.unfinished_frames() > 0 {
            return Err(refuse(format!(
                "{} ends in {} frames of an unfinished episode (a recording that was stopped hard); appending would                  write over them: record into a new store",
                root.display(),
                existing.unfinished_frames()
            )));
        }
        let storage: Storage = store::storage(&root)?;
        let frames = existing.episodes().last().map_or(0, |e| e.end) as u64;
        let mut arrays = Vec::new();
        for (name, per_frame, _) in frame_shapes(&layout) {
            if !root.join(format!("data/{name}/.zarray")).exists() {
                return Err(refuse(format!(
                    "{} has no `data/{name}` (a store of an older recorder): record into a new store",
                    root.display()
                )));
            }
            let trailing: Vec<Option<u64>> = per_frame.iter().map(|&s| Some(s)).collect();
            arrays.push(store::open_array(&storage, &root, &format!("/data/{name}"), &trailing)?);
        }
        let episode_ends = store::open_array(&storage, &root, "/meta/episode_ends", &[])?;
        let meta = Group::open(storage.clone(), "/meta").map_err(|e| zarr_err(&root, e))?;
        let instructions = (0..existing.episodes().len()).map(|e| existing.instruction(e).to_owned()).collect();
        Ok(Self { root, layout, arrays, episode_ends, meta, storage, instructions, frames, open: None })
    }

    /// The layout every frame must follow.
    pub fn layout(&self) -> &EpisodeLayout {
        &self.layout
    }

    /// Frames written so far (all episodes, the open one included).
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Starts an episode of `instruction`.
    pub fn begin_episode(&mut self, instruction: &str) -> Result<(), EpisodeError> {
        if self.open.is_some() {
            return Err(EpisodeError::State { what: "begin_episode", reason: "an episode is already open".into() });
        }
        self.open = Some(self.frames);
        self.instructions.push(instruction.to_string());
        Ok(())
    }

    /// Appends one frame to the open episode: one chunk per array, then that array's new length.
    pub fn push(&mut self, frame: &EpisodeFrame<'_>) -> Result<(), EpisodeError> {
        if self.open.is_none() {
            return Err(EpisodeError::State { what: "push", reason: "no episode is open (call begin_episode)".into() });
        }
        let l = &self.layout;
        let c = l.cameras.len();
        let sizes = [
            ("rgb", c * 3 * l.pixels(), frame.rgb.len()),
            ("depth", c * l.pixels(), frame.depth.len()),
            ("intrinsics", c * 9, frame.intrinsics.len()),
            ("extrinsics", c * 16, frame.extrinsics.len()),
            ("joints", l.nhand * l.joints_per_arm, frame.joints.len()),
            ("ee_pose", l.nhand * 8, frame.ee_pose.len()),
            ("gripper_command", l.nhand, frame.gripper_command.len()),
            ("ee_command", l.nhand * 8, frame.ee_command.len()),
        ];
        for (field, expected, got) in sizes {
            if expected != got {
                return Err(EpisodeError::FrameSize { field, expected, got });
            }
        }
        let t = self.frames;
        let root = self.root.clone();
        let every_chunk = zarrs::array::CodecOptions::default().with_store_empty_chunks(true);
        for (i, array) in self.arrays.iter_mut().enumerate() {
            let mut shape = array.shape().to_vec();
            shape[0] = t + 1;
            array.set_shape(shape.clone()).map_err(|e| zarr_err(&root, e))?;
            let mut index = vec![0u64; shape.len()];
            index[0] = t;
            // Chunk first, length second: a reader never sees a length whose chunk is missing.
            // Every chunk is written, zeros too: readers take a missing chunk for damage, not
            // for the fill value (zarrs skips chunks of fill values unless told).
            let opts = &every_chunk;
            let stored = match i {
                0 => array.store_chunk_opt(&index, frame.rgb, opts),
                1 => array.store_chunk_opt(&index, frame.depth, opts),
                2 => array.store_chunk_opt(&index, frame.intrinsics, opts),
                3 => array.store_chunk_opt(&index, frame.extrinsics, opts),
                4 => array.store_chunk_opt(&index, frame.joints, opts),
                5 => array.store_chunk_opt(&index, frame.ee_pose, opts),
                6 => array.store_chunk_opt(&index, frame.gripper_command, opts),
                _ => array.store_chunk_opt(&index, frame.ee_command, opts),
            };
            stored.map_err(|e| zarr_err(&root, e))?;
            store::store_array_shape(&self.storage, &root, array)?;
        }
        self.frames += 1;
        Ok(())
    }

    /// Closes the open episode; returns its length in frames.
    pub fn end_episode(&mut self) -> Result<u64, EpisodeError> {
        let Some(start) = self.open else {
            return Err(EpisodeError::State { what: "end_episode", reason: "no episode is open".into() });
        };
        if self.frames == start {
            return Err(EpisodeError::State { what: "end_episode", reason: "the episode has no frame".into() });
        }
        // Instruction first, then the end: an episode is counted only once everything about it is on disk.
        *self.meta.attributes_mut() = instructions_attr(&self.instructions);
        let attrs = serde_json::Value::Object(instructions_attr(&self.instructions));
        store::replace_json(&self.storage, &self.root, "meta/.zattrs", &attrs)?;
        let e = self.episode_ends.shape()[0];
        self.episode_ends.set_shape(vec![e + 1]).map_err(|err| zarr_err(&self.root, err))?;
        let every_chunk = zarrs::array::CodecOptions::default().with_store_empty_chunks(true);
        self.episode_ends
            .store_chunk_opt(&[e], &[self.frames as i64], &every_chunk)
            .map_err(|err| zarr_err(&self.root, err))?;
        store::store_array_shape(&self.storage, &self.root, &self.episode_ends)?;
        // The episode counts once its end is on disk: through a power cut too.
        store::sync_dir_of(&self.root, "meta/.zattrs")?;
        store::sync_dir_of(&self.root, "meta/episode_ends/.zarray")?;
        self.open = None;
        Ok(self.frames - start)
    }
}

fn instructions_attr(instructions: &[String]) -> serde_json::Map<String, serde_json::Value> {
    let mut m = serde_json::Map::new();
    m.insert("instructions".into(), instructions.iter().cloned().map(serde_json::Value::String).collect());
    m
}
