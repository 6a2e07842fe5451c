//! The episode store: what the writer appends reads back exactly, a process that dies
//! mid-episode leaves the finished episodes readable, and misuse is an error naming the field.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use flowactor_runtime::episode::{EpisodeError, EpisodeFrame, EpisodeLayout, EpisodeStore, EpisodeWriter};
use half::f16;

const H: usize = 8;
const W: usize = 16;

fn layout() -> EpisodeLayout {
    EpisodeLayout {
        cameras: vec!["top".into(), "wrist_left".into()],
        image_size: [H, W],
        nhand: 2,
        joints_per_arm: 7,
        fps: 50.0,
        depth_range: [0.05, 2.0],
    }
}

struct Owned {
    rgb: Vec<u8>,
    depth: Vec<f16>,
    intrinsics: Vec<f32>,
    extrinsics: Vec<f32>,
    joints: Vec<f32>,
    ee_pose: Vec<f32>,
    gripper_command: Vec<f32>,
    ee_command: Vec<f32>,
}

fn frame(t: usize) -> Owned {
    Owned {
        rgb: (0..2 * 3 * H * W).map(|i| ((i * 7 + t * 13) % 256) as u8).collect(),
        depth: (0..2 * H * W).map(|i| f16::from_f32(0.5 + (i + t) as f32 * 1e-3)).collect(),
        intrinsics: (0..18).map(|i| i as f32 + t as f32).collect(),
        extrinsics: (0..32).map(|i| i as f32 * 0.5 - t as f32).collect(),
        joints: (0..14).map(|i| i as f32 * 0.01 * t as f32).collect(),
        ee_pose: (0..16).map(|i| i as f32 + 100.0 * t as f32).collect(),
        gripper_command: vec![t as f32 * 0.1, 1.0 - t as f32 * 0.1],
        ee_command: (0..16).map(|i| i as f32 - 100.0 * t as f32).collect(),
    }
}

fn push(w: &mut EpisodeWriter, t: usize) {
    let f = frame(t);
    w.push(&EpisodeFrame {
        rgb: &f.rgb,
        depth: &f.depth,
        intrinsics: &f.intrinsics,
        extrinsics: &f.extrinsics,
        joints: &f.joints,
        ee_pose: &f.ee_pose,
        gripper_command: &f.gripper_command,
        ee_command: &f.ee_command,
    })
    .unwrap();
}

fn scratch(name: &str) -> std::path::PathBuf {
    let dir = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[test]
fn episodes_read_back_exactly_and_a_cut_off_episode_is_not_counted() {
    let path = scratch("episode_store_roundtrip");
    let mut w = EpisodeWriter::create(&path, layout()).unwrap();
    w.begin_episode("open the drawer").unwrap();
    for t in 0..5 {
        push(&mut w, t);
    }
    assert_eq!(w.end_episode().unwrap(), 5);
    w.begin_episode("close the drawer").unwrap();
    for t in 5..8 {
        push(&mut w, t);
    }
    w.end_episode().unwrap();
    // A third episode the process never finishes: dropping the writer is what a crash leaves.
    w.begin_episode("cut off").unwrap();
    push(&mut w, 8);
    push(&mut w, 9);
    drop(w);

    let s = EpisodeStore::open(&path).unwrap();
    assert_eq!(s.layout(), &layout());
    assert_eq!(s.episodes(), &[0..5, 5..8]);
    assert_eq!((s.instruction(0), s.instruction(1)), ("open the drawer", "close the drawer"));
    assert_eq!(s.unfinished_frames(), 2);
    for t in 0..8 {
        let f = frame(t);
        assert_eq!(s.rgb(t).unwrap(), f.rgb, "rgb {t}");
        let bits = |v: &[f16]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&s.depth(t).unwrap()), bits(&f.depth), "depth {t}");
        assert_eq!(s.intrinsics(t), f.intrinsics.as_slice());
        assert_eq!(s.extrinsics(t), f.extrinsics.as_slice());
        assert_eq!(s.joints(t), f.joints.as_slice());
        assert_eq!(s.ee_pose(t), f.ee_pose.as_slice());
        assert_eq!(s.gripper_command(t), f.gripper_command.as_slice());
        assert_eq!(s.ee_command(t), f.ee_command.as_slice());
    }
    assert!(s.rgb(8).is_err(), "frames of the unfinished episode are not served");
    // A store from before `gripper_command` existed: the command reads as unknown.
    std::fs::remove_dir_all(path.join("data/gripper_command")).unwrap();
    let old = EpisodeStore::open(&path).unwrap();
    assert_eq!(old.episodes(), &[0..5, 5..8]);
    assert!(old.gripper_command(3).len() == 2 && old.gripper_command(3).iter().all(|x| x.is_nan()));
    // And from before `ee_command`: the commanded poses read as unknown too.
    std::fs::remove_dir_all(path.join("data/ee_command")).unwrap();
    let older = EpisodeStore::open(&path).unwrap();
    assert!(older.ee_command(3).len() == 16 && older.ee_command(3).iter().all(|x| x.is_nan()));
    assert_eq!(older.ee_pose(3), frame(3).ee_pose.as_slice());
    assert_eq!(old.ee_pose(3), frame(3).ee_pose.as_slice());
    // What Diffusion Policy's replay buffer reads: time-major arrays and the episode ends.
    let zarray = std::fs::read_to_string(path.join("data/rgb/.zarray")).unwrap();
    assert!(zarray.contains("\"zarr_format\":2") || zarray.contains("\"zarr_format\": 2"), "{zarray}");
    assert!(zarray.contains("blosc"), "{zarray}");
}

#[test]
fn misuse_and_bad_stores_are_errors_naming_the_problem() {
    let path = scratch("episode_store_errors");
    let mut bad = layout();
    bad.nhand = 3;
    let e = EpisodeWriter::create(&path, bad).unwrap_err();
    assert!(matches!(e, EpisodeError::Layout { field: "nhand", .. }), "{e}");

    let mut w = EpisodeWriter::create(&path, layout()).unwrap();
    assert!(matches!(w.end_episode(), Err(EpisodeError::State { what: "end_episode", .. })));
    w.begin_episode("x").unwrap();
    let f = frame(0);
    let e = w
        .push(&EpisodeFrame {
            rgb: &f.rgb[1..],
            depth: &f.depth,
            intrinsics: &f.intrinsics,
            extrinsics: &f.extrinsics,
            joints: &f.joints,
            ee_pose: &f.ee_pose,
            gripper_command: &f.gripper_command,
            ee_command: &f.ee_command,
        })
        .unwrap_err();
    assert!(matches!(e, EpisodeError::FrameSize { field: "rgb", .. }), "{e}");
    drop(w);
    assert!(EpisodeWriter::create(&path, layout()).is_err(), "an existing store is never overwritten");

    let missing = scratch("episode_store_missing");
    let e = EpisodeStore::open(&missing).unwrap_err();
    assert!(e.to_string().contains("episode_store_missing"), "{e}");
}

#[test]
fn a_deleted_or_corrupt_chunk_is_an_error_naming_the_array_and_chunk_never_zeros() {
    let path = scratch("episode_store_damaged");
    let mut w = EpisodeWriter::create(&path, layout()).unwrap();
    w.begin_episode("pick").unwrap();
    for t in 0..4 {
        push(&mut w, t);
    }
    // A frame of zeros is still written as a chunk: only damage leaves one out.
    w.push(&EpisodeFrame {
        rgb: &[0; 2 * 3 * H * W],
        depth: &[f16::ZERO; 2 * H * W],
        intrinsics: &[0.0; 18],
        extrinsics: &[0.0; 32],
        joints: &[0.0; 14],
        ee_pose: &[0.0; 16],
        gripper_command: &[0.0; 2],
        ee_command: &[0.0; 16],
    })
    .unwrap();
    w.end_episode().unwrap();
    drop(w);
    let s = EpisodeStore::open(&path).unwrap();
    assert!(s.rgb(4).unwrap().iter().all(|&x| x == 0), "a frame of zeros reads back");

    // An image chunk deleted: the frame's read names the array and the chunk.
    std::fs::remove_file(path.join("data/rgb/2.0.0.0.0")).unwrap();
    let s = EpisodeStore::open(&path).unwrap();
    let e = s.rgb(2).unwrap_err();
    assert!(
        matches!(&e, EpisodeError::MissingChunk { array, chunk, .. } if array == "data/rgb" && chunk.contains("2.0.0.0.0")),
        "{e}"
    );
    assert!(e.to_string().contains("data/rgb") && e.to_string().contains("2.0.0.0.0"), "{e}");
    assert!(s.rgb(1).is_ok(), "the other frames still read");
    // A joints chunk deleted: the store does not open (joints are read whole).
    std::fs::remove_file(path.join("data/joints/3.0.0")).unwrap();
    let e = EpisodeStore::open(&path).unwrap_err();
    assert!(e.to_string().contains("data/joints") && e.to_string().contains("3.0.0"), "{e}");
    std::fs::write(path.join("data/joints/3.0.0"), vec![0u8; 14 * 4]).unwrap();
    // A corrupt (truncated, compressed) depth chunk: an error naming the array.
    let chunk = path.join("data/depth/1.0.0.0");
    let bytes = std::fs::read(&chunk).unwrap();
    std::fs::write(&chunk, &bytes[..bytes.len() / 2]).unwrap();
    let s = EpisodeStore::open(&path).unwrap();
    let e = s.depth(1).unwrap_err();
    assert!(e.to_string().contains("data/depth"), "{e}");
}

#[test]
fn a_second_recording_appends_its_episode_and_a_store_of_another_layout_or_a_cut_off_episode_is_refused() {
    let path = scratch("episode_store_append");
    let mut w = EpisodeWriter::create_or_append(&path, layout()).unwrap();
    w.begin_episode("first").unwrap();
    for t in 0..3 {
        push(&mut w, t);
    }
    w.end_episode().unwrap();
    drop(w);
    // A second recording into the same folder: its episode comes after the first, nothing moved.
    let mut w = EpisodeWriter::create_or_append(&path, layout()).unwrap();
    assert_eq!(w.frames(), 3);
    w.begin_episode("second").unwrap();
    for t in 3..5 {
        push(&mut w, t);
    }
    w.end_episode().unwrap();
    drop(w);
    let s = EpisodeStore::open(&path).unwrap();
    assert_eq!(s.episodes(), &[0..3, 3..5]);
    assert_eq!((s.instruction(0), s.instruction(1)), ("first", "second"));
    for t in 0..5 {
        assert_eq!(s.rgb(t).unwrap(), frame(t).rgb, "frame {t}");
        assert_eq!(s.joints(t), &frame(t).joints[..], "frame {t}");
    }

    let mut other = layout();
    other.fps = 5.0;
    let e = EpisodeWriter::create_or_append(&path, other).unwrap_err();
    assert!(e.to_string().contains("another layout") && e.to_string().contains("new store"), "{e}");

    // A recording stopped hard leaves frames past the last episode: never written over.
    let mut w = EpisodeWriter::create_or_append(&path, layout()).unwrap();
    w.begin_episode("cut off").unwrap();
    push(&mut w, 5);
    drop(w);
    let e = EpisodeWriter::create_or_append(&path, layout()).unwrap_err();
    assert!(e.to_string().contains("1 frames of an unfinished episode"), "{e}");
    assert_eq!(EpisodeStore::open(&path).unwrap().unfinished_frames(), 1);
}
