//! The shipped configurations load; every class of impossible value is rejected with a message
//! that names the file and the key.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::path::{Path, PathBuf};

use flowactor_runtime::config::train::TrainingSetup;
use flowactor_runtime::config::{ConfigError, PolicyConfig, RobotConfig, TrainConfig, load, parse};

fn configs() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs")
}

fn text(rel: &str) -> String {
    std::fs::read_to_string(configs().join(rel)).unwrap()
}

/// Applies `edit` (a literal substring replacement that must match) to a shipped file and parses
/// the result as `T`, expecting an error.
fn broken<T>(rel: &str, from: &str, to: &str) -> String
where
    T: serde::de::DeserializeOwned + flowactor_runtime::config::Validate + std::fmt::Debug,
{
    let original = text(rel);
    assert!(original.contains(from), "{rel} does not contain `{from}`");
    let edited = original.replacen(from, to, 1);
    let path = Path::new("configs").join(rel);
    let err = parse::<T>(&path, &edited).expect_err("the edited file must be rejected");
    let msg = err.to_string();
    assert!(msg.starts_with(&path.display().to_string()), "message does not name the file: {msg}");
    msg
}

#[test]
fn shipped_configurations_load() {
    let sim: RobotConfig = load(configs().join("aloha-sim.toml")).unwrap();
    assert_eq!(sim.arms.len(), 2);
    assert_eq!(sim.cameras[0].name, "top");
    let real: RobotConfig = load(configs().join("mobile-aloha.toml")).unwrap();
    assert_eq!(real.cameras.len(), 3);
    let peract2: PolicyConfig = load(configs().join("policy/peract2.toml")).unwrap();
    assert_eq!((peract2.scene_tokens(), peract2.sampled_tokens()), (3072, 768));
    assert_eq!(peract2.rotary_split(), [40, 40, 40]);
    assert_eq!(peract2.rotary_scale, 1.0, "official checkpoints need the official rotary frequencies");
    let _: PolicyConfig = load(configs().join("policy/compact.toml")).unwrap();
    let setup = TrainingSetup::load(configs().join("train/compact-sim.toml")).unwrap();
    assert_eq!((setup.policy.name.as_str(), setup.policy.image_size), ("compact-128", [128, 128]));
}

#[test]
fn unknown_key_is_named() {
    let msg = broken::<RobotConfig>("aloha-sim.toml", "fx = 309.019336", "fx = 309.019336, fz = 1.0");
    assert!(msg.contains("fz"), "{msg}");
    let msg = broken::<TrainConfig>("train/compact-sim.toml", "batch_size = 16", "batch_sise = 16");
    assert!(msg.contains("batch_sise"), "{msg}");
}

#[test]
fn missing_key_is_named() {
    let msg = broken::<PolicyConfig>("policy/peract2.toml", "nhist = 3\n", "");
    assert!(msg.contains("nhist"), "{msg}");
}

#[test]
fn wrong_type_is_named() {
    let msg = broken::<PolicyConfig>("policy/peract2.toml", "nhand = 2", "nhand = \"two\"");
    assert!(msg.contains("nhand"), "{msg}");
}

#[test]
fn non_positive_focal_length_is_named() {
    let msg = broken::<RobotConfig>("aloha-sim.toml", "fx = 309.019336", "fx = -158.0");
    assert!(msg.contains("cameras[top].intrinsics.fx") && msg.contains("positive"), "{msg}");
}

#[test]
fn principal_point_outside_the_image_is_named() {
    let msg = broken::<RobotConfig>("aloha-sim.toml", "cx = 127.5", "cx = 300.0");
    assert!(msg.contains("cameras[top].intrinsics.cx"), "{msg}");
}

#[test]
fn non_orthonormal_rotation_is_named() {
    let msg = broken::<RobotConfig>(
        "aloha-sim.toml",
        "[0.0, -1.0, 0.0], [0.0, 0.0, -1.0]",
        "[0.0, -0.9, 0.0], [0.0, 0.0, -1.0]",
    );
    assert!(msg.contains("cameras[top].camera_to_mount.rotation") && msg.contains("orthonormal"), "{msg}");
}

#[test]
fn reflection_is_not_a_rotation() {
    let msg = broken::<RobotConfig>(
        "aloha-sim.toml",
        "[0.0, -1.0, 0.0], [0.0, 0.0, -1.0]",
        "[0.0, 1.0, 0.0], [0.0, 0.0, -1.0]",
    );
    assert!(msg.contains("determinant"), "{msg}");
}

#[test]
fn joint_limits_min_above_max_are_named() {
    let msg = broken::<RobotConfig>(
        "aloha-sim.toml",
        "lower = -1.85005, upper = 1.25664",
        "lower = 1.85005, upper = 1.25664",
    );
    assert!(msg.contains("arms[left].joints[shoulder].lower"), "{msg}");
}

#[test]
fn wrong_joint_count_is_named() {
    let msg = broken::<RobotConfig>(
        "aloha-sim.toml",
        "  { name = \"wrist_rotate\", lower = -3.14158, upper = 3.14158, max_velocity = 3.14159 },\n",
        "",
    );
    assert!(msg.contains("arms[left].joints") && msg.contains("6 joints"), "{msg}");
}

#[test]
fn unknown_camera_mount_is_named() {
    let msg = broken::<RobotConfig>("aloha-sim.toml", "mount = \"world\"", "mount = \"middle\"");
    assert!(msg.contains("cameras[top].mount"), "{msg}");
}

#[test]
fn empty_depth_range_is_named() {
    let msg = broken::<RobotConfig>("aloha-sim.toml", "near = 0.0, far = 2.0", "near = 3.0, far = 2.0");
    assert!(msg.contains("cameras[top].depth"), "{msg}");
}

#[test]
fn bad_topic_is_named() {
    let msg = broken::<RobotConfig>(
        "aloha-sim.toml",
        "joint_states = \"/follower_left/joint_states\"",
        "joint_states = \"follower_left joint_states\"",
    );
    assert!(msg.contains("arms[left].topics.joint_states"), "{msg}");
}

#[test]
fn policy_rate_above_control_rate_is_named() {
    let msg = broken::<RobotConfig>("aloha-sim.toml", "policy_hz = 10.0", "policy_hz = 100.0");
    assert!(msg.contains("rates.policy_hz"), "{msg}");
}

#[test]
fn impossible_safety_threshold_is_named() {
    let msg = broken::<RobotConfig>("aloha-sim.toml", "velocity_scale = 0.5", "velocity_scale = 1.5");
    assert!(msg.contains("safety.velocity_scale"), "{msg}");
    let msg = broken::<RobotConfig>("aloha-sim.toml", "stale_joint_state_ms = 100.0", "stale_joint_state_ms = 0.0");
    assert!(msg.contains("safety.stale_joint_state_ms"), "{msg}");
}

#[test]
fn heads_that_do_not_divide_the_embedding_are_named() {
    let msg = broken::<PolicyConfig>("policy/peract2.toml", "num_attn_heads = 8", "num_attn_heads = 7");
    assert!(msg.contains("num_attn_heads"), "{msg}");
}

#[test]
fn a_rotary_scale_that_is_not_positive_is_named() {
    for bad in ["0.0", "-2.0", "nan"] {
        let msg = broken::<PolicyConfig>(
            "policy/peract2.toml",
            "denoising_steps = 5",
            &format!("denoising_steps = 5\nrotary_scale = {bad}"),
        );
        assert!(msg.contains("rotary_scale") && msg.contains("positive"), "{bad}: {msg}");
    }
}

#[test]
fn image_size_off_the_token_stride_is_named() {
    let msg = broken::<PolicyConfig>("policy/peract2.toml", "image_size = [256, 256]", "image_size = [250, 256]");
    assert!(msg.contains("image_size[0]") && msg.contains("multiple of 8"), "{msg}");
}

#[test]
fn compact_backbone_without_widths_is_named() {
    let msg = broken::<PolicyConfig>("policy/compact.toml", "[compact_backbone]\nwidths = [16, 32, 64]", "");
    assert!(msg.contains("compact_backbone"), "{msg}");
}

#[test]
fn duplicate_camera_is_named() {
    let msg = broken::<PolicyConfig>(
        "policy/peract2.toml",
        "\"wrist_left\", \"wrist_right\"",
        "\"wrist_left\", \"wrist_left\"",
    );
    assert!(msg.contains("cameras") && msg.contains("wrist_left"), "{msg}");
}

#[test]
fn impossible_training_values_are_named() {
    let msg = broken::<TrainConfig>("train/compact-sim.toml", "learning_rate = 3e-4", "learning_rate = 0.0");
    assert!(msg.contains("optimizer.learning_rate"), "{msg}");
    let msg = broken::<TrainConfig>("train/compact-sim.toml", "batch_size = 16", "batch_size = 0");
    assert!(msg.contains("batch_size"), "{msg}");
    let msg = broken::<TrainConfig>("train/compact-sim.toml", "scale = [0.75, 1.25]", "scale = [1.25, 0.75]");
    assert!(msg.contains("augmentation.scale"), "{msg}");
}

#[test]
fn keypose_targets_with_a_trajectory_policy_are_rejected() {
    let dir = std::env::temp_dir().join(format!("flowactor-config-test-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("train")).unwrap();
    std::fs::create_dir_all(dir.join("policy")).unwrap();
    std::fs::write(dir.join("policy/compact-128.toml"), text("policy/compact-128.toml")).unwrap();
    let train = text("train/compact-sim.toml").replace("targets = \"trajectory\"", "targets = \"keypose\"");
    std::fs::write(dir.join("train/t.toml"), train).unwrap();
    let err = TrainingSetup::load(dir.join("train/t.toml")).unwrap_err();
    std::fs::remove_dir_all(&dir).ok();
    assert!(matches!(err, ConfigError::Invalid { ref key, .. } if key == "dataset.targets"), "{err}");
    assert!(err.to_string().contains("horizon"), "{err}");
}

#[test]
fn missing_file_is_named() {
    let err = load::<RobotConfig>("configs/does-not-exist.toml").unwrap_err();
    assert!(matches!(err, ConfigError::Io { .. }));
    assert!(err.to_string().contains("does-not-exist.toml"), "{err}");
}

#[test]
fn a_heartbeat_shorter_than_a_policy_step_is_refused() {
    let msg = broken::<RobotConfig>("aloha-sim.toml", "heartbeat_timeout_ms = 500.0", "heartbeat_timeout_ms = 80.0");
    assert!(msg.contains("safety.heartbeat_timeout_ms") && msg.contains("policy step"), "{msg}");
}

#[test]
fn safety_values_past_their_bounds_are_named_with_file_key_and_reason() {
    // A dead-man switch that never lets go, a tracking hold that never comes, a rate that would
    // overflow the loop's period: each refused at load, naming the key and why.
    for (from, to, key, why) in [
        ("stale_joint_state_ms = 100.0", "stale_joint_state_ms = 1e9", "safety.stale_joint_state_ms", "a second old"),
        ("policy_hz = 10.0", "policy_hz = 1e-300", "rates.policy_hz", "below 0.1"),
        ("control_hz = 50.0", "control_hz = 1e-300", "rates.control_hz", "below 1 Hz"),
        (
            "heartbeat_timeout_ms = 500.0",
            "heartbeat_timeout_ms = 1e12",
            "safety.heartbeat_timeout_ms",
            "stalled policy",
        ),
        ("max_tool_speed = 0.5", "max_tool_speed = 50.0", "safety.max_tool_speed", "metres per second"),
    ] {
        let msg = broken::<RobotConfig>("aloha-sim.toml", from, to);
        assert!(msg.contains(key) && msg.contains(why) && msg.contains("aloha-sim.toml"), "{msg}");
    }
    // Keys with defaults, added to the file.
    for (line, key) in [
        ("enable_timeout_ms = 1e9", "safety.enable_timeout_ms"),
        ("max_tracking_error = 100.0", "safety.max_tracking_error"),
        ("max_publish_stall_ms = 1e9", "safety.max_publish_stall_ms"),
    ] {
        let msg = broken::<RobotConfig>("aloha-sim.toml", "[safety]\n", &format!("[safety]\n{line}\n"));
        assert!(msg.contains(key) && msg.contains("is above"), "{msg}");
    }
}
