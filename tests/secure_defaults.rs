//! Fault family "who may reach the arms", through the `flowactor` command: a robot file whose
//! Zenoh session the network can reach is refused by `run`, `record` and `frames-gateway` before
//! any session opens, unless it names an access-control config or `--insecure` is given; `replay`
//! refuses a robot that is not a simulator; an artifact whose manifest names a file outside its
//! folder is refused by `check` and by `run`.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn flowactor(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_flowactor")).current_dir(env!("CARGO_MANIFEST_DIR")).args(args).output().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn a_robot_file_the_network_can_reach_without_access_control_is_refused_before_any_session() {
    let jobs: [&[&str]; 3] = [
        // The model does not exist: the refusal comes first, before the model is read.
        &["run", "--robot", "configs/mobile-aloha.toml", "--model", "no/such/artifact", "--instruction", "x"],
        &["record", "--robot", "configs/mobile-aloha.toml", "--out", "/nonexistent/x.zarr", "--instruction", "x"],
        &["frames-gateway", "--robot", "configs/mobile-aloha.toml", "--frames", "1"],
    ];
    for args in jobs {
        let out = flowactor(args);
        let err = stderr(&out);
        assert!(!out.status.success(), "{args:?} ran:\n{err}");
        assert!(err.contains("can be reached from the network") && err.contains("joins a router"), "{args:?}: {err}");
        assert!(err.contains("--insecure") && err.contains("[transport.zenoh] config"), "the fix is named: {err}");
        assert!(!err.contains("session could not be opened") && !err.contains("no/such/artifact"), "{err}");
    }
}

#[test]
fn insecure_goes_on_with_a_warning_and_the_sim_file_needs_neither() {
    // With --insecure the refusal is gone (what stops it now is the missing model), and it warns.
    let out = flowactor(&[
        "run",
        "--robot",
        "configs/mobile-aloha.toml",
        "--insecure",
        "--model",
        "no/such/artifact",
        "--instruction",
        "x",
    ]);
    let err = stderr(&out);
    assert!(!out.status.success());
    assert!(!err.contains("can be reached from the network") && err.contains("no/such/artifact"), "{err}");
    // The simulator's loopback peer is not refused either.
    let out =
        flowactor(&["run", "--robot", "configs/aloha-sim.toml", "--model", "no/such/artifact", "--instruction", "x"]);
    let err = stderr(&out);
    assert!(!err.contains("can be reached from the network") && err.contains("no/such/artifact"), "{err}");
    // `check` says what run would do.
    let out = flowactor(&["check", "configs/mobile-aloha.toml", "configs/aloha-sim.toml"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(text.contains("reachable without access control") && text.contains("loopback only"), "{text}");
}

#[test]
fn replay_refuses_a_robot_that_is_not_a_simulator() {
    let out = flowactor(&["replay", "--robot", "configs/mobile-aloha.toml", "--store", "assets/sim/episode.zarr"]);
    let err = stderr(&out);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("is not a simulator") && err.contains("--to-real-robot"), "{err}");
}

/// The committed artifact copied to `dir`, with its encoder moved one folder up and the manifest
/// naming it `../<name>` (its sha256 still matching).
fn escaping_artifact(dir: &Path) -> PathBuf {
    let _ = std::fs::remove_dir_all(dir);
    let art = dir.join("artifact");
    std::fs::create_dir_all(&art).unwrap();
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/sim/compact-128");
    for f in ["denoiser.onnx", "manifest.toml"] {
        std::fs::copy(src.join(f), art.join(f)).unwrap();
    }
    std::fs::copy(src.join("encoder.onnx"), dir.join("x.onnx")).unwrap();
    let manifest = std::fs::read_to_string(art.join("manifest.toml")).unwrap();
    assert!(manifest.contains("file = \"encoder.onnx\""));
    std::fs::write(art.join("manifest.toml"), manifest.replace("file = \"encoder.onnx\"", "file = \"../x.onnx\""))
        .unwrap();
    art
}

#[test]
fn an_artifact_naming_a_file_outside_its_folder_is_refused_by_check_and_run() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("escaping-artifact");
    let art = escaping_artifact(&dir);
    let art = art.to_str().unwrap();
    let good = flowactor(&["check", "assets/sim/compact-128"]);
    assert!(good.status.success(), "the committed artifact checks: {}", stderr(&good));
    assert!(String::from_utf8_lossy(&good.stdout).contains("graphs verified"));
    for args in [
        vec!["check", art],
        vec!["run", "--robot", "configs/aloha-sim.toml", "--model", art, "--instruction", "x", "--seconds", "1"],
    ] {
        let out = flowactor(&args);
        let err = stderr(&out);
        assert!(!out.status.success(), "{args:?} accepted it");
        assert!(err.contains("graphs.encoder.file") && err.contains("../x.onnx"), "{args:?}: {err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Copies a zarr store (a folder tree of small files).
fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dst = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_tree(&e.path(), &dst);
        } else {
            std::fs::copy(e.path(), dst).unwrap();
        }
    }
}

#[test]
fn replay_of_a_store_with_a_deleted_chunk_fails_naming_the_array_and_chunk() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("damaged-store");
    let _ = std::fs::remove_dir_all(&dir);
    let store = dir.join("episode.zarr");
    copy_tree(&Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/sim/episode.zarr"), &store);
    std::fs::remove_file(store.join("data/rgb/3.0.0.0.0")).unwrap();
    // The committed episode's images are 128x128: the simulator's robot file at that size.
    let sim = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/aloha-sim.toml")).unwrap();
    assert!(sim.contains("width = 256\nheight = 256"));
    let robot = dir.join("aloha-sim-128.toml");
    std::fs::write(&robot, sim.replace("width = 256\nheight = 256", "width = 128\nheight = 128")).unwrap();
    let out = flowactor(&[
        "replay",
        "--robot",
        robot.to_str().unwrap(),
        "--store",
        store.to_str().unwrap(),
        "--as-fast-as-possible",
        "--wait-for-subscribers",
        "0",
    ]);
    let err = stderr(&out);
    assert!(!out.status.success(), "replayed a damaged store:\n{err}");
    assert!(err.contains("data/rgb") && err.contains("3.0.0.0.0"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
