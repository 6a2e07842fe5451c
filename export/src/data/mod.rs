//! Training data: the two on-disk layouts (3DFA rows, flowactor episodes) behind one [`Dataset`]
//! of samples, targets built on the fly, and batches formed for the model.
//!
//! - [`threedfa`]: the official zarr rows, one observation per keyframe;
//! - episodes (`flowactor_runtime::episode`): random (episode, frame) samples with keypose
//!   targets (PerAct2's rule, union over arms) or trajectory targets (the next T poses);
//! - [`batch`]: depth to token positions through the runtime geometry core (the same code as
//!   inference), optional zoom augmentation, normalised trajectories for the loss.
//!
//! Images stay uint8 and depth f16 until a batch is formed. Nothing here touches model weights
//! or gradients, and it must never reimplement geometry the runtime owns.

pub mod augment;
pub mod batch;
pub mod threedfa;

use std::path::{Path, PathBuf};

use flowactor_runtime::config::train::{DatasetLayout, Targets, TrainingSetup, resolve};
use flowactor_runtime::episode::{EpisodeError, EpisodeStore};
use flowactor_runtime::geometry::{DepthImage, DepthRange, GeometryError, InvalidDepth, Resample};
use half::f16;

pub use batch::{Batch, Batcher};
pub use threedfa::ThreeDfaRows;

/// Why a dataset cannot be used for a training run. Each variant names the path or field.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DataError {
    #[error("dataset {}: not found (dataset.path in the training file)", .path.display())]
    Missing { path: PathBuf },
    #[error("dataset {}: {reason}", .path.display())]
    Format { path: PathBuf, reason: String },
    #[error("dataset {}: {field} does not match the policy config: {reason}", .path.display())]
    Mismatch { path: PathBuf, field: &'static str, reason: String },
    #[error("dataset {}: the {split} split is empty ({reason})", .path.display())]
    EmptySplit { path: PathBuf, split: &'static str, reason: String },
    #[error("{0}")]
    Store(#[from] EpisodeError),
    #[error("sample {index}: {reason}")]
    Sample { index: usize, reason: String },
    #[error("instruction features: {0}")]
    Language(#[from] crate::language::LanguageError),
}

/// Everything a sample needs besides its images, in memory.
#[derive(Debug, Clone)]
struct Item {
    /// Row (3DFA) or frame (episodes) of the observation.
    frame: usize,
    /// Episode index (episodes) or 0.
    episode: usize,
    /// (nhist, nhand, 8).
    proprio: Vec<f32>,
    /// (T, nhand, 8).
    targets: Vec<f32>,
}

enum Source {
    Rows(ThreeDfaRows),
    Episodes { store: EpisodeStore, cameras: Vec<usize> },
}

impl std::fmt::Debug for Source {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Source::Rows(r) => write!(f, "Rows({})", r.path().display()),
            Source::Episodes { store, .. } => write!(f, "Episodes({})", store.path().display()),
        }
    }
}

/// One observation with its targets, images still compact.
#[derive(Debug, Clone)]
pub struct RawSample {
    /// (ncam, 3, H, W) of the policy's cameras.
    pub rgb: Vec<u8>,
    /// (ncam, H, W) metres.
    pub depth: Vec<f16>,
    /// (ncam, 3, 3).
    pub intrinsics: Vec<f32>,
    /// (ncam, 4, 4) camera-to-world.
    pub extrinsics: Vec<f32>,
    /// (nhist, nhand, 8).
    pub proprio: Vec<f32>,
    /// (T, nhand, 8).
    pub targets: Vec<f32>,
    pub instruction: String,
}

/// A dataset opened for a training run, split into training and validation samples.
#[derive(Debug)]
pub struct Dataset {
    path: PathBuf,
    source: Source,
    items: Vec<Item>,
    /// Sample indices of each split.
    pub train: Vec<usize>,
    pub val: Vec<usize>,
    pub(crate) depth_range: DepthRange,
    pub(crate) invalid: InvalidDepth,
    /// The store's image size.
    pub(crate) image_size: [usize; 2],
    /// From the store's image size to the policy's, when they differ.
    resample: Option<Resample>,
    cameras: usize,
}

impl Dataset {
    /// Opens the dataset a training file names (`config_path` resolves relative paths) and checks
    /// it against the policy: cameras, arms, image size, history and horizon.
    pub fn open(setup: &TrainingSetup, config_path: &Path) -> Result<Self, DataError> {
        let path = resolve(config_path, &setup.train.dataset.path);
        if !path.exists() {
            return Err(DataError::Missing { path });
        }
        let d = &setup.train.dataset;
        let p = &setup.policy;
        let mismatch = |field, reason: String| DataError::Mismatch { path: path.clone(), field, reason };
        let (source, items, groups, image_size, range, invalid) = match d.layout {
            DatasetLayout::ThreeDfa => {
                let rows = ThreeDfaRows::open(&path)?;
                if rows.cameras() != p.cameras.len() {
                    return Err(mismatch(
                        "cameras",
                        format!(
                            "the store has {} cameras per row, the policy names {} ({:?})",
                            rows.cameras(),
                            p.cameras.len(),
                            p.cameras
                        ),
                    ));
                }
                if rows.nhand != p.nhand {
                    return Err(mismatch("nhand", format!("store {}, policy {}", rows.nhand, p.nhand)));
                }
                if rows.nhist < p.nhist {
                    return Err(mismatch("nhist", format!("store keeps {}, policy needs {}", rows.nhist, p.nhist)));
                }
                if d.targets == Targets::Trajectory && rows.action_len != p.horizon {
                    return Err(mismatch(
                        "horizon",
                        format!("store actions have {} poses, policy horizon {}", rows.action_len, p.horizon),
                    ));
                }
                let per = p.nhand * 8;
                let items: Vec<Item> = (0..rows.len())
                    .map(|i| {
                        let prop = rows.proprioception(i);
                        // The most recent nhist entries (the official code takes the first nhist,
                        // which is the same only for nhist = 3).
                        let proprio = prop[(rows.nhist - p.nhist) * per..].to_vec();
                        let act = rows.action(i);
                        let targets = match d.targets {
                            Targets::Keypose => act[(rows.action_len - 1) * per..].to_vec(),
                            Targets::Trajectory => act.to_vec(),
                        };
                        Item { frame: i, episode: 0, proprio, targets }
                    })
                    .collect();
                // No episodes in rows: each row is its own group for the split.
                let groups: Vec<Vec<usize>> = (0..items.len()).map(|i| vec![i]).collect();
                let size = rows.image_size;
                // The official processing puts a zero depth at the camera centre; keep that.
                let range = DepthRange::new(0.0, 100.0).map_err(|e| mismatch("depth", e.to_string()))?;
                (Source::Rows(rows), items, groups, size, range, InvalidDepth::CameraOrigin)
            }
            DatasetLayout::Flowactor => {
                let store = EpisodeStore::open(&path)?;
                let l = store.layout().clone();
                let cameras = p
                    .cameras
                    .iter()
                    .map(|c| {
                        l.cameras.iter().position(|s| s == c).ok_or_else(|| {
                            mismatch("cameras", format!("policy camera `{c}` is not in the store's {:?}", l.cameras))
                        })
                    })
                    .collect::<Result<Vec<_>, _>>()?;
                if l.nhand != p.nhand {
                    return Err(mismatch("nhand", format!("store {}, policy {}", l.nhand, p.nhand)));
                }
                let mut items = Vec::new();
                let mut groups = Vec::new();
                for (e, frames) in store.episodes().iter().enumerate() {
                    let first = items.len();
                    let poses = |t: usize| store.ee_pose(t).to_vec();
                    // Targets are what was commanded where the store knows it: the commanded tool
                    // pose (the measured one trails it and sags) and openness (the measured one
                    // reads an object's width while it is held); docs/DATASET.md.
                    let targets_at = |t: usize| {
                        let mut p = poses(t);
                        for (hand, c) in store.ee_command(t).chunks_exact(8).enumerate() {
                            if c[..7].iter().all(|v| v.is_finite())
                                && let Some(pose) = p.get_mut(hand * 8..hand * 8 + 7)
                            {
                                pose.copy_from_slice(&c[..7]);
                            }
                        }
                        for (hand, &c) in store.gripper_command(t).iter().enumerate() {
                            if c.is_finite()
                                && let Some(o) = p.get_mut(hand * 8 + 7)
                            {
                                *o = c;
                            }
                        }
                        p
                    };
                    match d.targets {
                        Targets::Trajectory => {
                            let k = d.trajectory_interval;
                            for f in frames.start..frames.end.saturating_sub(1) {
                                let proprio = (0..p.nhist)
                                    .flat_map(|j| poses(f.saturating_sub((p.nhist - 1 - j) * k).max(frames.start)))
                                    .collect();
                                let targets =
                                    (1..=p.horizon).flat_map(|j| targets_at((f + j * k).min(frames.end - 1))).collect();
                                items.push(Item { frame: f, episode: e, proprio, targets });
                            }
                        }
                        Targets::Keypose => {
                            let keys = keyposes(&store, frames.clone());
                            // Observations at the start and at every keypose but the last (3DFA's rows).
                            let mut obs = vec![frames.start];
                            obs.extend(keys.iter().take(keys.len().saturating_sub(1)));
                            for (j, &f) in obs.iter().enumerate() {
                                let Some(&next) = keys.iter().find(|&&k| k > f) else { continue };
                                let proprio = (0..p.nhist)
                                    .flat_map(|h| poses(obs[(j + h + 1).saturating_sub(p.nhist)]))
                                    .collect();
                                items.push(Item { frame: f, episode: e, proprio, targets: targets_at(next) });
                            }
                        }
                    }
                    groups.push((first..items.len()).collect());
                }
                let range = DepthRange::new(l.depth_range[0], l.depth_range[1]).map_err(|e| DataError::Format {
                    path: path.clone(),
                    reason: format!("layout.depth_range: {e}"),
                })?;
                (Source::Episodes { store, cameras }, items, groups, l.image_size, range, InvalidDepth::FarPlane)
            }
        };
        // A flowactor store of another size is taken to the policy's as the runtime takes camera
        // frames (the same centred crop and scale); 3DFA rows come preprocessed at their size.
        let resample = match (&source, image_size == p.image_size) {
            (_, true) => None,
            (Source::Episodes { .. }, false) => {
                let ([sh, sw], [dh, dw]) = (image_size, p.image_size);
                Some(Resample::centred([sw, sh], [dw, dh]).map_err(|e| {
                    mismatch("image_size", format!("store {image_size:?} to policy {:?}: {e}", p.image_size))
                })?)
            }
            (Source::Rows(_), false) => {
                return Err(mismatch("image_size", format!("store {image_size:?}, policy {:?}", p.image_size)));
            }
        };
        let (train, val) = split(&groups, d.validation_fraction);
        let what = match d.layout {
            DatasetLayout::ThreeDfa => "rows",
            DatasetLayout::Flowactor => "episodes",
        };
        if train.is_empty() {
            return Err(DataError::EmptySplit {
                path,
                split: "training",
                reason: format!(
                    "{} {what} with samples, validation_fraction = {}",
                    groups.iter().filter(|g| !g.is_empty()).count(),
                    d.validation_fraction
                ),
            });
        }
        if val.is_empty() && d.validation_fraction > 0.0 {
            return Err(DataError::EmptySplit {
                path,
                split: "validation",
                reason: format!(
                    "validation_fraction = {} of {} {what} rounds to none; add data or set it to 0",
                    d.validation_fraction,
                    groups.len()
                ),
            });
        }
        Ok(Self {
            path,
            source,
            items,
            train,
            val,
            depth_range: range,
            invalid,
            image_size,
            resample,
            cameras: p.cameras.len(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Cameras per sample (the policy's).
    pub fn cameras(&self) -> usize {
        self.cameras
    }

    /// Targets (T, nhand, 8) of sample `i`, from memory.
    pub fn targets(&self, i: usize) -> &[f32] {
        &self.items[i].targets
    }

    /// Per-axis bounds of the training targets' positions (both hands, all T), widened by `buffer`.
    pub fn workspace(&self, buffer: f64) -> ([f32; 3], [f32; 3]) {
        let mut min = [f32::INFINITY; 3];
        let mut max = [f32::NEG_INFINITY; 3];
        for &i in &self.train {
            for pose in self.items[i].targets.chunks_exact(8) {
                for a in 0..3 {
                    min[a] = min[a].min(pose[a]);
                    max[a] = max[a].max(pose[a]);
                }
            }
        }
        let b = buffer as f32;
        (min.map(|v| v - b), max.map(|v| v + b))
    }

    /// Sample `i` with its images read from disk.
    pub fn load(&self, i: usize) -> Result<RawSample, DataError> {
        let item = self.items.get(i).ok_or(DataError::Sample { index: i, reason: "out of range".into() })?;
        let (rgb, depth, intrinsics, extrinsics, instruction) = match &self.source {
            Source::Rows(rows) => {
                let (rgb, depth) = rows.images(item.frame)?;
                let (k, e) = rows.calibration(item.frame);
                let instruction = format!("task {} variation {}", rows.task_id(item.frame), rows.variation(item.frame));
                (rgb, depth, k, e, instruction)
            }
            Source::Episodes { store, cameras } => {
                let t = item.frame;
                let all_rgb = store.rgb(t)?;
                let all_depth = store.depth(t)?;
                let px = self.image_size[0] * self.image_size[1];
                let (k, e) = (store.intrinsics(t), store.extrinsics(t));
                let mut rgb = Vec::with_capacity(cameras.len() * 3 * px);
                let mut depth = Vec::with_capacity(cameras.len() * px);
                let mut ks = Vec::with_capacity(cameras.len() * 9);
                let mut es = Vec::with_capacity(cameras.len() * 16);
                for &c in cameras {
                    let (planes, d) = (&all_rgb[c * 3 * px..(c + 1) * 3 * px], &all_depth[c * px..(c + 1) * px]);
                    let k: [f32; 9] = k[c * 9..(c + 1) * 9].try_into().map_err(|_| DataError::Sample {
                        index: i,
                        reason: format!("camera {c}: intrinsics are not 3x3"),
                    })?;
                    match &self.resample {
                        None => {
                            rgb.extend_from_slice(planes);
                            depth.extend_from_slice(d);
                            ks.extend_from_slice(&k);
                        }
                        Some(r) => {
                            let bad = |e: GeometryError| DataError::Sample { index: i, reason: e.to_string() };
                            let [dw, dh] = r.destination();
                            // The store's planes to packed rgb8, resampled, back to planes.
                            let packed: Vec<u8> =
                                (0..px).flat_map(|p| [planes[p], planes[px + p], planes[2 * px + p]]).collect();
                            let mut small = vec![0u8; 3 * dw * dh];
                            r.rgb(&packed, &mut small).map_err(bad)?;
                            for ch in 0..3 {
                                rgb.extend(small.iter().skip(ch).step_by(3));
                            }
                            let mut metres = vec![0.0f32; dw * dh];
                            r.depth(DepthImage::F16Metres(d), &mut metres).map_err(bad)?;
                            depth.extend(metres.iter().map(|&m| f16::from_f32(m)));
                            let k3 =
                                r.intrinsics(std::array::from_fn(|row| std::array::from_fn(|col| k[row * 3 + col])));
                            ks.extend(k3.iter().flatten());
                        }
                    }
                    es.extend_from_slice(&e[c * 16..(c + 1) * 16]);
                }
                (rgb, depth, ks, es, store.instruction(item.episode).to_string())
            }
        };
        Ok(RawSample {
            rgb,
            depth,
            intrinsics,
            extrinsics,
            proprio: item.proprio.clone(),
            targets: item.targets.clone(),
            instruction,
        })
    }
}

/// The last `fraction` of the groups (episodes, or rows) go to validation, the rest to training.
fn split(groups: &[Vec<usize>], fraction: f64) -> (Vec<usize>, Vec<usize>) {
    let n_val = (groups.len() as f64 * fraction).round() as usize;
    let n_val = if fraction > 0.0 && groups.len() >= 2 { n_val.max(1) } else { n_val };
    let cut = groups.len().saturating_sub(n_val);
    let train = groups[..cut].iter().flatten().copied().collect();
    let val = groups[cut..].iter().flatten().copied().collect();
    (train, val)
}

/// Keyposes of one episode by PerAct2's rule: per arm, a frame where the gripper state changes,
/// or where the arm has stopped (all joint speeds below 0.1 rad/s with the gripper steady, at
/// most once per 4 frames), and the last frame; the union over arms, sorted.
pub(crate) fn keyposes(store: &EpisodeStore, frames: std::ops::Range<usize>) -> Vec<usize> {
    const STOP_SPEED: f32 = 0.1;
    let l = store.layout();
    let (nj, fps) = (l.joints_per_arm, l.fps as f32);
    let n = frames.len();
    let mut all: Vec<usize> = Vec::new();
    for arm in 0..l.nhand {
        // The command where the store knows it: a held object keeps the measured openness up.
        let open = |i: usize| {
            let t = frames.start + i;
            match store.gripper_command(t).get(arm) {
                Some(c) if c.is_finite() => *c > 0.5,
                _ => store.ee_pose(t)[arm * 8 + 7] > 0.5,
            }
        };
        let speed_small = |i: usize| {
            if i == 0 {
                return false;
            }
            let (a, b) = (store.joints(frames.start + i - 1), store.joints(frames.start + i));
            // Arm joints only: the gripper's own motion is the state change above.
            (0..nj.saturating_sub(1)).all(|j| ((b[arm * nj + j] - a[arm * nj + j]) * fps).abs() <= STOP_SPEED)
        };
        let mut keys = Vec::new();
        let mut buffer = 0i32;
        for i in 0..n {
            let steady =
                i >= 2 && i + 2 < n && open(i) == open(i + 1) && open(i) == open(i - 1) && open(i - 2) == open(i - 1);
            let stopped = buffer <= 0 && speed_small(i) && i + 2 != n && steady;
            buffer = if stopped { 4 } else { buffer - 1 };
            let last = i + 1 == n;
            if i != 0 && (open(i) != open(i - 1) || last || stopped) {
                keys.push(frames.start + i);
            }
        }
        if keys.len() > 1 && keys[keys.len() - 1] - 1 == keys[keys.len() - 2] {
            keys.remove(keys.len() - 2);
        }
        all.extend(keys);
    }
    all.sort_unstable();
    all.dedup();
    all
}
