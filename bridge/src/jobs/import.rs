//! Importing a rosbag2 bag of the drivers' topics into the episode store (docs/DATASET.md).
//!
//! What it is for: what `flowactor import --from rosbag2` calls. A bag recorded with `ros2 bag
//! record` on the robot (MCAP storage, the default since Iron) holds the same messages `record`
//! subscribes to; the import plays them through the recorder's own sampler
//! ([`crate::timestep::Sampler`]) on the bag's clock: each message arrives at its log time, and a
//! timestep is taken every `1 / rate` seconds from the first message on, exactly as `record` takes
//! one every period of the wall clock. So the bag becomes the episode `record` would have stored
//! from the same stream: the same pairing of colour and depth, the same frame conversion, the
//! leaders' commands when the robot file names leaders. One bag is one episode, appended to the
//! store when it exists.
//!
//! What it must never do: write a partial episode (a bag that fails part way leaves the store as
//! it was: the episode is not closed, so no reader counts it), or guess a topic: every topic the
//! robot file names for the episode must be in the bag, and one that is not is refused by name.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use flowactor_runtime::config::robot::RobotConfig;
use flowactor_runtime::episode::{EpisodeError, EpisodeWriter};

use crate::clock::Nanos;
use crate::codecs::{CameraInfo, CodecError, Image, JointState, RosMessage};
use crate::store_layout::{LayoutError, layout};
use crate::timestep::{SampleError, Sampler, StepWriter};

/// What to import.
#[derive(Debug, Clone, PartialEq)]
pub struct ImportSettings {
    /// A rosbag2 folder (its `*.mcap` files, in name order) or one `.mcap` file.
    pub bag: PathBuf,
    /// The store to create, or to append the episode to.
    pub out: PathBuf,
    pub instruction: String,
    /// Timesteps per second (the layout's `fps`).
    pub rate_hz: f64,
    /// Take the leaders' commands when the robot file names leader arms (their topics must then
    /// be in the bag).
    pub leaders: bool,
}

/// What an import took.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ImportReport {
    /// Frames stored.
    pub frames: u64,
    /// Timesteps skipped because an input was missing or stale at that time of the bag.
    pub waiting: u64,
    /// The input the last of them waited for.
    pub last_waited_for: Option<String>,
    /// Camera frames skipped as not matching the robot file, and why the last was.
    pub bad_frames: u64,
    pub last_bad_frame: Option<String>,
    /// Messages read per topic the robot file names (in the robot file's order).
    pub messages: Vec<(String, u64)>,
    /// Messages that did not decode as their topic's type, and the last reason.
    pub undecodable: u64,
    pub last_undecodable: Option<String>,
    /// The bag's topics the robot file does not name (not imported).
    pub other_topics: Vec<String>,
    /// The leaders' commands were stored.
    pub commands: bool,
    /// The bag's time span (seconds).
    pub seconds: f64,
}

/// A bag that could not be imported.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ImportError {
    #[error("{}: {reason}", .path.display())]
    Bag { path: PathBuf, reason: String },
    #[error("{}: the bag has no topic `{topic}` ({what}); recorded topics: {present}", .path.display())]
    MissingTopic { path: PathBuf, topic: String, what: String, present: String },
    #[error("importing into {}: {source}", .out.display())]
    Episode {
        out: PathBuf,
        #[source]
        source: EpisodeError,
    },
    #[error(transparent)]
    Sample(#[from] SampleError),
    #[error(transparent)]
    Layout(#[from] LayoutError),
    #[error("import settings: `{field}`: {reason}")]
    Settings { field: &'static str, reason: String },
    #[error("{}: the bag has no message on the robot file's topics", .path.display())]
    Empty { path: PathBuf },
}

/// Which input of the robot file a topic is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Input {
    Arm(usize),
    Leader(usize),
    Color(usize),
    Depth(usize),
    Info(usize),
}

/// The bag's MCAP files: `bag` itself, or a folder's `*.mcap` in name order. A sqlite3 bag is
/// refused with the conversion that makes it MCAP.
fn mcap_files(bag: &Path) -> Result<Vec<PathBuf>, ImportError> {
    let bad = |reason: String| ImportError::Bag { path: bag.to_path_buf(), reason };
    if bag.is_file() {
        return match bag.extension().and_then(|e| e.to_str()) {
            Some("mcap") => Ok(vec![bag.to_path_buf()]),
            Some("db3") => Err(bad(sqlite_reason())),
            _ => Err(bad("not a rosbag2 folder or an .mcap file".into())),
        };
    }
    let entries = std::fs::read_dir(bag).map_err(|e| bad(format!("cannot read it: {e}")))?;
    let mut files: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
    files.sort();
    let mcap: Vec<PathBuf> = files.iter().filter(|f| f.extension().is_some_and(|e| e == "mcap")).cloned().collect();
    if mcap.is_empty() {
        if files.iter().any(|f| f.extension().is_some_and(|e| e == "db3")) {
            return Err(bad(sqlite_reason()));
        }
        return Err(bad("no .mcap file in it (a rosbag2 folder holds metadata.yaml and its storage files)".into()));
    }
    Ok(mcap)
}

fn sqlite_reason() -> String {
    "a sqlite3 bag: this build reads MCAP storage (the default since Iron); convert it with `ros2 bag convert -i \
     <bag> -o out.yaml` (output storage_id: mcap)"
        .into()
}

/// The robot file's topics and which input each is, with what it is for (for a refusal).
fn wanted(robot: &RobotConfig, leaders: bool) -> Vec<(String, Input, String, bool)> {
    let mut w = Vec::new();
    for (i, a) in robot.arms.iter().enumerate() {
        w.push((a.topics.joint_states.clone(), Input::Arm(i), format!("arm `{}`'s joint states", a.name), true));
        if let Some(l) = a.leader.as_ref().filter(|_| leaders) {
            w.push((
                l.joint_states.clone(),
                Input::Leader(i),
                format!("arm `{}`'s leader; --no-leaders imports without the commands", a.name),
                true,
            ));
        }
    }
    for (i, c) in robot.cameras.iter().enumerate() {
        w.push((c.topics.color.clone(), Input::Color(i), format!("camera `{}`'s colour", c.name), true));
        w.push((
            c.topics.depth.clone(),
            Input::Depth(i),
            format!("camera `{}`'s depth, aligned to its colour", c.name),
            true,
        ));
        // Without it the robot file's intrinsics serve, as in `record`.
        w.push((c.topics.info.clone(), Input::Info(i), format!("camera `{}`'s camera info", c.name), false));
    }
    w
}

/// Imports `settings.bag` as one episode of `robot`'s layout; `progress` gets (messages read,
/// messages in the bag).
pub fn import_rosbag2(
    robot: &RobotConfig,
    settings: &ImportSettings,
    progress: &mut dyn FnMut(u64, u64),
) -> Result<ImportReport, ImportError> {
    if !(settings.rate_hz.is_finite() && settings.rate_hz > 0.0) {
        return Err(ImportError::Settings {
            field: "rate",
            reason: format!("must be positive, got {}", settings.rate_hz),
        });
    }
    let files = mcap_files(&settings.bag)?;
    let maps = files
        .iter()
        .map(|f| {
            let file =
                std::fs::File::open(f).map_err(|e| ImportError::Bag { path: f.clone(), reason: e.to_string() })?;
            // SAFETY: the bag is read only, and a bag being rewritten while it is imported is
            // the user's to avoid (as with any reader of a file another process writes).
            unsafe { memmap2::Mmap::map(&file) }
                .map_err(|e| ImportError::Bag { path: f.clone(), reason: e.to_string() })
        })
        .collect::<Result<Vec<_>, _>>()?;
    let bag_err =
        |path: &Path, e: mcap::McapError| ImportError::Bag { path: path.to_path_buf(), reason: e.to_string() };

    // The bag's topics, from every file's summary (or a pass over its records).
    let mut present: HashMap<String, String> = HashMap::new();
    let mut total = 0u64;
    for (f, m) in files.iter().zip(&maps) {
        match mcap::Summary::read(m).map_err(|e| bag_err(f, e))? {
            Some(s) => {
                for c in s.channels.values() {
                    present.insert(c.topic.clone(), c.message_encoding.clone());
                }
                total += s.stats.as_ref().map_or(0, |st| st.message_count);
            }
            None => {
                for msg in mcap::MessageStream::new(m).map_err(|e| bag_err(f, e))? {
                    let msg = msg.map_err(|e| bag_err(f, e))?;
                    present.insert(msg.channel.topic.clone(), msg.channel.message_encoding.clone());
                    total += 1;
                }
            }
        }
    }
    let teleoperated = crate::teleop::teleoperated(robot, settings.leaders);
    let wanted = wanted(robot, teleoperated);
    let mut listed: Vec<&String> = present.keys().collect();
    listed.sort();
    let present_text = listed.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", ");
    for (topic, _, what, required) in &wanted {
        match present.get(topic) {
            None if *required => {
                return Err(ImportError::MissingTopic {
                    path: settings.bag.clone(),
                    topic: topic.clone(),
                    what: what.clone(),
                    present: present_text,
                });
            }
            Some(enc) if enc != "cdr" => {
                return Err(ImportError::Bag {
                    path: settings.bag.clone(),
                    reason: format!("topic `{topic}` is stored as `{enc}`, not CDR"),
                });
            }
            _ => {}
        }
    }
    let inputs: HashMap<&str, Input> = wanted.iter().map(|(t, i, _, _)| (t.as_str(), *i)).collect();
    let mut counts: HashMap<&str, u64> = HashMap::new();

    let layout = layout(robot, settings.rate_hz)?;
    let mut writer = EpisodeWriter::create_or_append(&settings.out, layout)
        .map_err(|source| ImportError::Episode { out: settings.out.clone(), source })?;
    let episode_err = |source| ImportError::Episode { out: settings.out.clone(), source };
    writer.begin_episode(&settings.instruction).map_err(episode_err)?;
    let mut rows = StepWriter::new(&writer);
    let mut sampler = Sampler::new(robot, teleoperated)?;
    let period = (1e9 / settings.rate_hz).round() as Nanos;
    let mut report = ImportReport { commands: teleoperated, ..ImportReport::default() };
    let (mut first, mut last, mut next): (Option<Nanos>, Nanos, Nanos) = (None, 0, 0);
    let mut read = 0u64;
    let mut tick = |sampler: &Sampler, at: Nanos, writer: &mut EpisodeWriter, report: &mut ImportReport| {
        match sampler.take(at)? {
            Ok(step) => {
                rows.write(writer, &step).map_err(episode_err)?;
                report.frames += 1;
            }
            Err(w) => {
                report.waiting += 1;
                report.last_waited_for = Some(w.describe(robot));
            }
        }
        Ok::<(), ImportError>(())
    };
    for (f, m) in files.iter().zip(&maps) {
        for msg in mcap::MessageStream::new(m).map_err(|e| bag_err(f, e))? {
            let msg = msg.map_err(|e| bag_err(f, e))?;
            read += 1;
            if read.is_multiple_of(256) {
                progress(read, total);
            }
            let Some((&topic, &input)) = inputs.get_key_value(msg.channel.topic.as_str()) else { continue };
            let t = msg.log_time as Nanos;
            // Ticks due before this message arrived see the bag as it was then.
            let start = *first.get_or_insert(t);
            if next == 0 {
                next = start;
            }
            while t > next {
                tick(&sampler, next, &mut writer, &mut report)?;
                next += period;
            }
            last = last.max(t);
            *counts.entry(topic).or_default() += 1;
            let decoded: Result<(), CodecError> = (|| {
                match input {
                    Input::Arm(i) => sampler.joint_state(i, &JointState::decode(&msg.data)?, t),
                    Input::Leader(i) => sampler.leader_state(i, &JointState::decode(&msg.data)?, t),
                    Input::Color(i) => sampler.color(i, Image::decode(&msg.data)?, t),
                    Input::Depth(i) => sampler.depth(i, Image::decode(&msg.data)?, t),
                    Input::Info(i) => sampler.info(i, &CameraInfo::decode(&msg.data)?),
                }
                Ok(())
            })();
            if let Err(e) = decoded {
                report.undecodable += 1;
                report.last_undecodable = Some(format!("`{}`: {e}", msg.channel.topic));
            }
        }
    }
    progress(read, total.max(read));
    let Some(start) = first else {
        return Err(ImportError::Empty { path: settings.bag.clone() });
    };
    // The last message's tick too.
    if next <= last {
        tick(&sampler, next, &mut writer, &mut report)?;
    }
    report.seconds = last.saturating_sub(start) as f64 * 1e-9;
    report.bad_frames = sampler.bad_frames();
    report.last_bad_frame = sampler.last_bad_frame();
    report.messages = wanted.iter().map(|(t, ..)| (t.clone(), counts.get(t.as_str()).copied().unwrap_or(0))).collect();
    report.other_topics = listed.iter().filter(|t| !inputs.contains_key(t.as_str())).map(|t| (*t).clone()).collect();
    if report.frames > 0 {
        writer.end_episode().map_err(episode_err)?;
    }
    Ok(report)
}
