//! The official 3DFA zarr rows (`3dfa/data_processing/*_to_zarr.py`): one observation per
//! keyframe, a flat zarr v2 group of arrays whose first axis is the row.
//!
//! | array | per row | dtype |
//! |---|---|---|
//! | rgb | (ncam, 3, H, W) | uint8 |
//! | depth | (ncam, H, W) | float16, metres |
//! | extrinsics | (ncam, 4, 4) | float16, camera-to-world |
//! | intrinsics | (ncam, 3, 3) | float16 |
//! | proprioception | (nhist, nhand, 8) | float32 |
//! | action | (T, nhand, 8) | float32 |
//! | task_id, variation | () | uint8 |
//!
//! Any chunking is accepted (the official writers use one row per chunk, `rechunk.py` more).
//! Poses, ids and calibration are read into memory at open; images and depth per row.

use std::path::{Path, PathBuf};

use flowactor_runtime::episode::store::{self, Storage};
use half::f16;
use zarrs::array::Array;
use zarrs::filesystem::FilesystemStore;

use super::DataError;

/// One row exactly as stored.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub rgb: Vec<u8>,
    pub depth: Vec<f16>,
    pub extrinsics: Vec<f16>,
    pub intrinsics: Vec<f16>,
    pub proprioception: Vec<f32>,
    pub action: Vec<f32>,
    pub task_id: u8,
    pub variation: u8,
}

/// An opened 3DFA row store.
#[derive(Debug)]
pub struct ThreeDfaRows {
    root: PathBuf,
    rgb: Array<FilesystemStore>,
    depth: Array<FilesystemStore>,
    extrinsics: Vec<f16>,
    intrinsics: Vec<f16>,
    proprioception: Vec<f32>,
    action: Vec<f32>,
    task_id: Vec<u8>,
    variation: Vec<u8>,
    rows: usize,
    /// (ncam, H, W).
    pub(crate) cameras: usize,
    pub(crate) image_size: [usize; 2],
    /// (nhist, nhand) of proprioception.
    pub(crate) nhist: usize,
    pub(crate) nhand: usize,
    /// T of action.
    pub(crate) action_len: usize,
}

impl ThreeDfaRows {
    /// Opens the store at `path`.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, DataError> {
        let root = store::existing(path.as_ref())?;
        let storage: Storage = store::storage(&root)?;
        let rgb = store::open_array(&storage, &root, "/rgb", &[None, Some(3), None, None])?;
        let s = rgb.shape().to_vec();
        let (rows, ncam, h, w) = (s[0], s[1], s[3], s[4]);
        let depth = store::open_array(&storage, &root, "/depth", &[Some(ncam), Some(h), Some(w)])?;
        let extr = store::open_array(&storage, &root, "/extrinsics", &[Some(ncam), Some(4), Some(4)])?;
        let intr = store::open_array(&storage, &root, "/intrinsics", &[Some(ncam), Some(3), Some(3)])?;
        let prop = store::open_array(&storage, &root, "/proprioception", &[None, None, Some(8)])?;
        let act = store::open_array(&storage, &root, "/action", &[None, Some(prop.shape()[2]), Some(8)])?;
        let task = store::open_array(&storage, &root, "/task_id", &[])?;
        let var = store::open_array(&storage, &root, "/variation", &[])?;
        for (name, a) in [
            ("depth", &depth),
            ("extrinsics", &extr),
            ("intrinsics", &intr),
            ("proprioception", &prop),
            ("action", &act),
            ("task_id", &task),
            ("variation", &var),
        ] {
            if a.shape()[0] != rows {
                return Err(DataError::Format {
                    path: root.clone(),
                    reason: format!("array `{name}` has {} rows, `rgb` has {rows}", a.shape()[0]),
                });
            }
        }
        let (nhist, nhand, action_len) = (prop.shape()[1], prop.shape()[2], act.shape()[1]);
        Ok(Self {
            extrinsics: store::read_all(&extr, &root)?,
            intrinsics: store::read_all(&intr, &root)?,
            proprioception: store::read_all(&prop, &root)?,
            action: store::read_all(&act, &root)?,
            task_id: store::read_all(&task, &root)?,
            variation: store::read_all(&var, &root)?,
            rows: rows as usize,
            cameras: ncam as usize,
            image_size: [h as usize, w as usize],
            nhist: nhist as usize,
            nhand: nhand as usize,
            action_len: action_len as usize,
            root,
            rgb,
            depth,
        })
    }

    pub fn len(&self) -> usize {
        self.rows
    }

    pub fn is_empty(&self) -> bool {
        self.rows == 0
    }

    pub fn path(&self) -> &Path {
        &self.root
    }

    /// Cameras per row.
    pub fn cameras(&self) -> usize {
        self.cameras
    }

    /// The action of row `i` (T, nhand, 8), from memory.
    pub fn action(&self, i: usize) -> &[f32] {
        let n = self.action_len * self.nhand * 8;
        &self.action[i * n..(i + 1) * n]
    }

    /// The proprioception of row `i` (nhist, nhand, 8), from memory.
    pub fn proprioception(&self, i: usize) -> &[f32] {
        let n = self.nhist * self.nhand * 8;
        &self.proprioception[i * n..(i + 1) * n]
    }

    pub fn task_id(&self, i: usize) -> u8 {
        self.task_id[i]
    }

    pub fn variation(&self, i: usize) -> u8 {
        self.variation[i]
    }

    /// Intrinsics (ncam, 3, 3) and extrinsics (ncam, 4, 4) of row `i`, widened to f32.
    pub fn calibration(&self, i: usize) -> (Vec<f32>, Vec<f32>) {
        let (ki, ke) = (self.cameras * 9, self.cameras * 16);
        let k = self.intrinsics[i * ki..(i + 1) * ki].iter().map(|v| v.to_f32()).collect();
        let e = self.extrinsics[i * ke..(i + 1) * ke].iter().map(|v| v.to_f32()).collect();
        (k, e)
    }

    /// RGB (ncam, 3, H, W) and depth (ncam, H, W) of row `i`, read from disk.
    pub fn images(&self, i: usize) -> Result<(Vec<u8>, Vec<f16>), DataError> {
        let r = i as u64..i as u64 + 1;
        Ok((store::read_rows(&self.rgb, &self.root, r.clone())?, store::read_rows(&self.depth, &self.root, r)?))
    }

    /// Row `i` exactly as stored.
    pub fn row(&self, i: usize) -> Result<Row, DataError> {
        if i >= self.rows {
            return Err(DataError::Format { path: self.root.clone(), reason: format!("row {i} of {}", self.rows) });
        }
        let (rgb, depth) = self.images(i)?;
        let (ki, ke) = (self.cameras * 9, self.cameras * 16);
        Ok(Row {
            rgb,
            depth,
            extrinsics: self.extrinsics[i * ke..(i + 1) * ke].to_vec(),
            intrinsics: self.intrinsics[i * ki..(i + 1) * ki].to_vec(),
            proprioception: self.proprioception(i).to_vec(),
            action: self.action(i).to_vec(),
            task_id: self.task_id[i],
            variation: self.variation[i],
        })
    }
}
