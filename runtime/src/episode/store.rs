//! Thin helpers over zarrs for zarr v2 stores on the filesystem, shared by the episode store and
//! the readers of other layouts (3DFA rows in `flowactor-export`).
//!
//! Arrays are always created with v2 metadata (`.zarray`, numcodecs-style Blosc config), so
//! Python zarr 2.x reads what we write. Nothing here knows a layout; it must not grow one.

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use zarrs::array::{Array, ArrayMetadata, ElementOwned};
use zarrs::filesystem::FilesystemStore;
use zarrs::group::{Group, GroupMetadata};
use zarrs::storage::{AtomicRenameStorageTraits, StoreKey, WritableStorageTraits};

use super::EpisodeError;

/// The storage handle every array of a store shares.
pub type Storage = Arc<FilesystemStore>;

/// Element types used by flowactor's stores.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DType {
    U8,
    F16,
    F32,
    I64,
}

impl DType {
    fn v2(self) -> &'static str {
        match self {
            DType::U8 => "|u1",
            DType::F16 => "<f2",
            DType::F32 => "<f4",
            DType::I64 => "<i8",
        }
    }
}

pub(crate) fn zarr_err(path: &Path, e: impl std::fmt::Display) -> EpisodeError {
    EpisodeError::Zarr { path: path.to_path_buf(), message: e.to_string() }
}

/// Opens (or creates the folder of) a filesystem store.
pub fn storage(path: &Path) -> Result<Storage, EpisodeError> {
    FilesystemStore::new(path).map(Arc::new).map_err(|e| zarr_err(path, e))
}

/// Whether `path` holds a zarr v2 group (a `.zgroup` file).
pub fn is_v2_group(path: &Path) -> bool {
    path.join(".zgroup").is_file()
}

/// Writes a v2 group with `attributes` at `node` (`/`, `/data`...).
pub fn create_group(
    storage: &Storage,
    root: &Path,
    node: &str,
    attributes: serde_json::Map<String, serde_json::Value>,
) -> Result<Group<FilesystemStore>, EpisodeError> {
    let mut md = zarrs::metadata::v2::GroupMetadataV2::new();
    md.attributes = attributes;
    let group =
        Group::new_with_metadata(storage.clone(), node, GroupMetadata::V2(md)).map_err(|e| zarr_err(root, e))?;
    group.store_metadata().map_err(|e| zarr_err(root, e))?;
    Ok(group)
}

/// Creates a v2 array at `node` with Blosc lz4 (clevel 1, byte shuffle, as 3DFA's writers) or
/// no compressor, and writes its `.zarray`.
pub fn create_array(
    storage: &Storage,
    root: &Path,
    node: &str,
    shape: &[u64],
    chunks: &[u64],
    dtype: DType,
    compress: bool,
) -> Result<Array<FilesystemStore>, EpisodeError> {
    let compressor = if compress {
        serde_json::json!({"id": "blosc", "cname": "lz4", "clevel": 1, "shuffle": 1, "blocksize": 0})
    } else {
        serde_json::Value::Null
    };
    let json = serde_json::json!({
        "zarr_format": 2,
        "shape": shape,
        "chunks": chunks,
        "dtype": dtype.v2(),
        "compressor": compressor,
        "fill_value": 0,
        "order": "C",
        "filters": null,
        "dimension_separator": ".",
    });
    let md: zarrs::metadata::v2::ArrayMetadataV2 = serde_json::from_value(json).map_err(|e| zarr_err(root, e))?;
    let array =
        Array::new_with_metadata(storage.clone(), node, ArrayMetadata::V2(md)).map_err(|e| zarr_err(root, e))?;
    array.store_metadata().map_err(|e| zarr_err(root, e))?;
    Ok(array)
}

/// Replaces the JSON document at `key` (relative to the store root, e.g. `data/rgb/.zarray`) by
/// writing a temporary key and renaming it over the old one. The filesystem store truncates and
/// rewrites in place, so a process killed mid-write would leave an empty `.zarray` that no reader
/// can open; a rename is atomic, so a reader sees the old document or the new one.
pub fn replace_json(storage: &Storage, root: &Path, key: &str, value: &serde_json::Value) -> Result<(), EpisodeError> {
    let json = serde_json::to_vec_pretty(value).map_err(|e| zarr_err(root, e))?;
    let tmp = StoreKey::new(format!("{key}.tmp")).map_err(|e| zarr_err(root, e))?;
    let dst = StoreKey::new(key).map_err(|e| zarr_err(root, e))?;
    storage.set(&tmp, json.into()).map_err(|e| zarr_err(root, e))?;
    storage.rename(&tmp, &dst).map_err(|e| zarr_err(root, e))
}

/// Makes a rename in `key`'s folder durable: a rename lives in the directory, and without the
/// directory's fsync a power cut can bring the old name back (a killed process cannot: the
/// kernel has the rename). What closing an episode calls for the documents that count it.
pub fn sync_dir_of(root: &Path, key: &str) -> Result<(), EpisodeError> {
    let file = root.join(key);
    let dir = file.parent().unwrap_or(root);
    std::fs::File::open(dir).and_then(|d| d.sync_all()).map_err(|e| zarr_err(dir, format!("fsync of the folder: {e}")))
}

/// Stores `array`'s `.zarray` (v2) atomically with [`replace_json`]: what an append calls after
/// growing the shape. Attributes are not touched (they were written at creation and never change).
pub fn store_array_shape(storage: &Storage, root: &Path, array: &Array<FilesystemStore>) -> Result<(), EpisodeError> {
    let ArrayMetadata::V2(md) = array.metadata() else {
        return Err(zarr_err(root, format!("array `{}` is not zarr v2", array.path())));
    };
    let mut md = md.clone();
    md.attributes = serde_json::Map::new();
    let value = serde_json::to_value(&md).map_err(|e| zarr_err(root, e))?;
    let node = array.path().as_str().trim_start_matches('/');
    replace_json(storage, root, &format!("{node}/.zarray"), &value)
}

/// Opens the array at `node`, checking its rank and trailing shape (`None` = any size).
pub fn open_array(
    storage: &Storage,
    root: &Path,
    node: &str,
    trailing: &[Option<u64>],
) -> Result<Array<FilesystemStore>, EpisodeError> {
    let array = Array::open(storage.clone(), node).map_err(|e| EpisodeError::Format {
        path: root.to_path_buf(),
        reason: format!("array `{node}` cannot be opened: {e}"),
    })?;
    let shape = array.shape();
    let ok =
        shape.len() == trailing.len() + 1 && shape[1..].iter().zip(trailing).all(|(s, t)| t.is_none_or(|t| t == *s));
    if !ok {
        let want: Vec<String> = trailing.iter().map(|t| t.map_or("*".to_string(), |v| v.to_string())).collect();
        return Err(EpisodeError::Format {
            path: root.to_path_buf(),
            reason: format!("array `{node}` has shape {shape:?}, expected (N, {})", want.join(", ")),
        });
    }
    Ok(array)
}

/// Reads rows `rows` (first axis) of `array`, all of every other axis, as a flat vector.
pub fn read_rows<T: ElementOwned>(
    array: &Array<FilesystemStore>,
    root: &Path,
    rows: Range<u64>,
) -> Result<Vec<T>, EpisodeError> {
    let mut subset: Vec<Range<u64>> = vec![rows];
    subset.extend(array.shape()[1..].iter().map(|&s| 0..s));
    require_chunks(array, root, &subset)?;
    array.retrieve_array_subset::<Vec<T>>(&subset).map_err(|e| zarr_err(root, format!("array `{}`: {e}", array.path())))
}

/// Fails, naming the array and the chunk, when a chunk `subset` touches has no file: zarr reads
/// a missing chunk as the fill value, and zeros must not pass for data (a training batch of black
/// images, a replay of zero joints).
fn require_chunks(array: &Array<FilesystemStore>, root: &Path, subset: &Vec<Range<u64>>) -> Result<(), EpisodeError> {
    let chunks = array.chunks_in_array_subset(subset).map_err(|e| zarr_err(root, e))?;
    let Some(chunks) = chunks else { return Ok(()) };
    for index in &chunks.indices() {
        let key = array.chunk_key(&index);
        if !root.join(key.as_str()).is_file() {
            return Err(EpisodeError::MissingChunk {
                path: root.to_path_buf(),
                array: array.path().as_str().trim_start_matches('/').to_owned(),
                chunk: key.as_str().to_owned(),
            });
        }
    }
    Ok(())
}

/// Reads a whole array.
pub fn read_all<T: ElementOwned>(array: &Array<FilesystemStore>, root: &Path) -> Result<Vec<T>, EpisodeError> {
    let n = array.shape().first().copied().unwrap_or(0);
    read_rows(array, root, 0..n)
}

/// `path` with a readable error when it does not exist.
pub fn existing(path: &Path) -> Result<PathBuf, EpisodeError> {
    if is_v2_group(path) { Ok(path.to_path_buf()) } else { Err(EpisodeError::Missing { path: path.to_path_buf() }) }
}
