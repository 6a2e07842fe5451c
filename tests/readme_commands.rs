//! End-to-end: the `flowactor` command as the README tells a newcomer to run it.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::path::Path;
use std::process::Command;

fn flowactor() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_flowactor"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

#[test]
fn demo_runs_every_check_and_reports_parity() {
    let out = flowactor().arg("demo").output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "demo failed:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("configs/aloha-sim.toml"), "{stdout}");
    assert!(stdout.contains("scene-token positions"), "{stdout}");
    // CI lays shared/ beside the checkout, so the reference case must be found and pass; without
    // it (outside CI) that part of the demo is reported as not run.
    let workspace = flowactor_runtime::reference_cases::workspace_of(Path::new(env!("CARGO_MANIFEST_DIR")));
    if flowactor_runtime::reference_cases::for_test(&workspace, concat!(file!(), ":", line!())).is_some() {
        assert!(stdout.contains("unprojection rel. L2 error"), "reference parity did not run:\n{stdout}");
    }
    // The committed policy drove the bridge on recorded frames, and (CI has the simulator's
    // venv) ran one closed-loop episode per task.
    assert!(stdout.contains("policy `assets/sim/compact-128` on the native plan"), "{stdout}");
    assert!(stdout.contains("transfer_cube: ") && stdout.contains("insertion: "), "{stdout}");
    assert!(stdout.contains("all checks passed"), "{stdout}");
}

#[test]
fn demo_library_report_is_consistent() {
    let report = flowactor_sim::demo::run(Path::new(env!("CARGO_MANIFEST_DIR"))).unwrap();
    // Every configuration file in configs/ (robot, policy and training files) was validated.
    fn tomls(dir: &Path) -> usize {
        std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .map(|p| if p.is_dir() { tomls(&p) } else { usize::from(p.extension().is_some_and(|x| x == "toml")) })
            .sum()
    }
    let configs = tomls(&Path::new(env!("CARGO_MANIFEST_DIR")).join("configs"));
    assert!(configs >= 7, "configs/ holds {configs} files");
    assert_eq!(report.configs_checked, configs);
    assert_eq!(report.tokens, 1024);
    assert!(report.cube_tokens >= 1);
    assert!(report.synthetic_invalid_pixels >= 256, "the dead column alone is 256 invalid pixels");
    assert!(report.synthetic_max_error_m < 1e-4);
    let workspace = flowactor_runtime::reference_cases::workspace_of(Path::new(env!("CARGO_MANIFEST_DIR")));
    if flowactor_runtime::reference_cases::for_test(&workspace, concat!(file!(), ":", line!())).is_some() {
        let (pcd, xyz) = report.reference.expect("reference case present");
        assert!(pcd < 1e-5 && xyz < 1e-5);
    }
    let l = report.closed_loop.expect("the loop ran");
    // 401 frames at 50 Hz: the replay published all of them, the policy ran at up to 10 Hz.
    assert_eq!(l.frames_replayed, 401);
    assert!(l.run.policy_steps >= 20 && l.run.policy_errors == 0, "{:?}", l.run);
    assert!(l.run.commands >= 2 * 300, "{:?}", l.run);
    // The run's own histograms saw every step and every tick.
    assert_eq!(l.run.policy_step.count, l.run.policy_steps, "{:?}", l.run);
    assert_eq!(l.run.tick_lateness.count, l.run.ticks, "{:?}", l.run);
    assert!(l.run.policy_step.p50_ms > 0.0 && l.run.policy_step.p99_ms <= l.run.policy_step.max_ms, "{:?}", l.run);
    let sim = l.closed_loop.expect("CI has the simulator");
    assert_eq!(sim.len(), 2);
    for t in &sim {
        assert_eq!((t.episodes, t.policy_errors, t.chunks_refused), (1, 0, 0), "{}", t.summary());
        assert!(t.step_ms.len() >= 10, "{}", t.summary());
    }
}

#[test]
fn check_names_the_file_and_key_of_a_broken_config() {
    let dir = std::env::temp_dir().join(format!("flowactor-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/policy/peract2.toml")).unwrap();
    let bad = dir.join("bad-policy.toml");
    std::fs::write(&bad, text.replace("num_attn_heads = 8", "num_attn_heads = 7")).unwrap();
    let out = flowactor().arg("check").arg(&bad).output().unwrap();
    std::fs::remove_dir_all(&dir).ok();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("bad-policy.toml") && stderr.contains("num_attn_heads"), "{stderr}");
}

#[test]
fn check_accepts_the_shipped_configs() {
    let out = flowactor()
        .args(["check", "configs/aloha-sim.toml", "configs/mobile-aloha.toml", "configs/policy/peract2.toml"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(String::from_utf8_lossy(&out.stdout).lines().count(), 3);
}

#[test]
fn a_broken_artifact_is_one_error_line_naming_the_file_once() {
    let dir = std::env::temp_dir().join(format!("flowactor-broken-artifact-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    std::fs::create_dir_all(&dir).unwrap();
    let run = |model: &Path| {
        let out = flowactor()
            .args(["run", "--robot", "configs/aloha-sim.toml", "--instruction", "x", "--seconds", "1", "--model"])
            .arg(model)
            .output()
            .unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let missing = run(&dir);
    assert_eq!(missing.matches("manifest.toml").count(), 1, "{missing}");
    assert!(missing.contains("No such file"), "{missing}");
    // A graph whose bytes changed after export.
    let copy = dir.join("copy");
    std::fs::create_dir_all(&copy).unwrap();
    for f in ["manifest.toml", "encoder.onnx", "denoiser.onnx"] {
        std::fs::copy(Path::new("assets/sim/compact-128").join(f), copy.join(f)).unwrap();
    }
    let mut bytes = std::fs::read(copy.join("encoder.onnx")).unwrap();
    bytes.push(0);
    std::fs::write(copy.join("encoder.onnx"), bytes).unwrap();
    let corrupt = run(&copy);
    assert_eq!(corrupt.matches("sha256").count(), 1, "{corrupt}");
    assert!(corrupt.contains("encoder.onnx") && corrupt.contains("corrupted"), "{corrupt}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn an_execution_flag_out_of_range_is_refused_by_name_before_anything_runs() {
    for (flag, value) in
        [("--execution", "ensemble:0"), ("--execution", "mean"), ("--gripper", "half"), ("--chunk-step-ms", "0")]
    {
        let out = flowactor()
            .args(["run", "--robot", "configs/aloha-sim.toml", "--instruction", "x", "--seconds", "1"])
            .args(["--model", "assets/sim/compact-128", flag, value])
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{flag} {value} was accepted");
        // One error line naming the flag (clap adds its `--help` hint after the values it parses).
        let errors: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error")).collect();
        assert!(errors.len() == 1 && errors[0].contains(flag), "{flag} {value}: {stderr}");
    }
}

#[test]
fn check_takes_shared_memory_frames_sized_from_the_robot_file_up_to_their_limit() {
    let dir = std::env::temp_dir().join(format!("flowactor-cli-shm-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/mobile-aloha.toml")).unwrap();
    assert!(text.contains("shared_memory_frames = false"));
    let bad = dir.join("shm-robot.toml");
    std::fs::write(&bad, text.replace("shared_memory_frames = false", "shared_memory_frames = true")).unwrap();
    let out = flowactor().arg("check").arg(&bad).output().unwrap();
    assert!(out.status.success(), "640x480 frames fit: {}", String::from_utf8_lossy(&out.stderr));
    let shm = text.replace("shared_memory_frames = false", "shared_memory_frames = true");
    std::fs::write(&bad, shm.replacen("width = 640", "width = 9000", 1)).unwrap();
    let out = flowactor().arg("check").arg(&bad).output().unwrap();
    std::fs::remove_dir_all(&dir).ok();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("shm-robot.toml")
            && stderr.contains("transport.shared_memory_frames")
            && stderr.contains("9000x480"),
        "{stderr}"
    );
}
