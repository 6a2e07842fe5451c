#![allow(clippy::unwrap_used)]
//! The robot workflow end to end, over Zenoh on 127.0.0.1, with the built binaries:
//! `flowactor replay` of a short recorded episode (the drivers' stand-in) -> `flowactor run` (the
//! bridge: observation assembly, a real compact model artifact built here with the export crate
//! and run by the runtime's `Policy`, on the native plan and on tract, the control loop,
//! safety) -> the commands it
//! publishes, received here: every one counted and checked against the joint limits (with the
//! safety margin) and the joint velocity limit. Ctrl-C (SIGINT) then stops the run cleanly: the
//! last status says `hold` with `shutdown`, and the process exits with success.

mod support;

use std::io::Read;
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use burn::tensor::Device;
use flowactor_bridge::codecs::{JointGroupCommand, JointSingleCommand, StringMsg, TypeHashMode};
use flowactor_bridge::kinematics::ArmKinematics;
use flowactor_bridge::safety::MAX_DT;
use flowactor_bridge::transport::robot_io::STATUS_TOPIC;
use flowactor_bridge::transport::zenoh_io::Keys;
use flowactor_export::model::FlowMatchActor;
use flowactor_export::onnx::export;
use flowactor_runtime::config::{PolicyConfig, load};
use support::{Operator, collect, field, free_port, root, session, sim_robot, temp, write_episode};

/// (arm, joint-group command) in arrival order.
type Commands = Arc<Mutex<Vec<(usize, Vec<f32>)>>>;

static DRAWS: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn replayed_episode_drives_a_real_artifact_on_the_native_plan_within_limits() {
    scenario("native");
}

#[test]
fn replayed_episode_drives_a_real_artifact_on_tract_within_limits() {
    scenario("tract");
}

fn scenario(engine: &str) {
    let started = Instant::now();
    let dir = temp(&format!("end-to-end-{engine}"));
    let robot = sim_robot();
    let store = dir.join("episode.zarr");
    write_episode(&store, &robot, 50, 50.0);

    // A compact 3DFA with random weights, traced to an artifact: a real model, quickly.
    let artifact = dir.join("compact");
    let device = Device::flex();
    let cfg: PolicyConfig = load(root().join("configs/policy/compact.toml")).unwrap();
    let model = {
        // Burn's random stream is one per process: both engines' tests draw the same model only
        // if they do not draw at the same time.
        let _one = DRAWS.lock().unwrap_or_else(|e| e.into_inner());
        device.seed(7);
        FlowMatchActor::random(&cfg, ([-0.5, 0.0, 0.0], [0.5, 1.0, 0.6]), &device)
    };
    export(&model, &cfg, 8, &artifact).unwrap();
    eprintln!("artifact built in {:.1} s", started.elapsed().as_secs_f64());

    // The bridge listens; the replay and this test (operator and command observer) connect.
    let port = free_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let config = root().join("configs/aloha-sim.toml");
    // The run also records its inputs (flushed and closed on Ctrl-C).
    let recording = dir.join("run.zarr");
    let mut run = Command::new(env!("CARGO_BIN_EXE_flowactor"))
        .args(["run", "--robot"])
        .arg(&config)
        .args(["--listen", &ep, "--model"])
        .arg(&artifact)
        .args(["--instruction", "transfer the cube", "--seconds", "50", "--threads", "1", "--engine", engine])
        .arg("--record")
        .arg(&recording)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let observer = session(None, Some(port));
    let keys = Keys::new(&robot.transport, TypeHashMode::Humble);
    let commands: Commands = Arc::default();
    let grippers = Arc::new(Mutex::new(Vec::<f32>::new()));
    let statuses = Arc::new(Mutex::new(Vec::<String>::new()));
    let mut subs = Vec::new();
    for (i, arm) in robot.arms.iter().enumerate() {
        subs.push(collect(&observer, &keys, &arm.topics.joint_group, &commands, move |m: JointGroupCommand| {
            (i, m.cmd)
        }));
        subs.push(collect(&observer, &keys, &arm.topics.joint_single, &grippers, |m: JointSingleCommand| m.cmd));
    }
    subs.push(collect(&observer, &keys, STATUS_TOPIC, &statuses, |m: StringMsg| m.data));
    let mut operator = Operator::start(&observer, keys);

    // The drivers' stand-in: 50 frames at 50 Hz, played 8 times (8 s): long enough that in a
    // slow phase of a loaded machine, when the portable kernels' policy step takes three times
    // its usual 200 ms, the loop still runs several chunks.
    let replay = Command::new(env!("CARGO_BIN_EXE_flowactor"))
        .args(["replay", "--robot"])
        .arg(&config)
        .args(["--connect", &ep, "--store"])
        .arg(&store)
        .args(["--repeat", "8", "--wait-for-subscribers", "30"])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .output()
        .unwrap();
    let replay_out = String::from_utf8_lossy(&replay.stdout);
    assert!(replay.status.success(), "replay failed: {replay_out}");
    assert!(replay_out.contains("400 frames"), "{replay_out}");
    assert!(!replay_out.contains("not every topic"), "the bridge was subscribed before the first frame: {replay_out}");

    // Ctrl-C: the loop holds, publishes its last status and exits.
    let pid = run.id().to_string();
    assert!(Command::new("kill").args(["-INT", &pid]).status().unwrap().success());
    let deadline = Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(s) = run.try_wait().unwrap() {
            break s;
        }
        assert!(Instant::now() < deadline, "flowactor run did not stop within 20 s of SIGINT");
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut run_out = String::new();
    run.stdout.take().unwrap().read_to_string(&mut run_out).unwrap();
    assert!(status.success(), "flowactor run exited with {status:?}: {run_out}");
    std::thread::sleep(Duration::from_millis(200));
    operator.stop();
    drop(subs);

    let report = run_out.lines().find(|l| l.starts_with("ticks=")).unwrap_or_else(|| panic!("no report: {run_out}"));
    eprintln!("flowactor run ({engine}): {report}");
    assert!(field(report, "policy_steps") >= 1, "the artifact ran: {report}");
    assert_eq!(field(report, "publish_errors"), 0, "{report}");

    let commands = commands.lock().unwrap();
    let statuses = statuses.lock().unwrap();
    let mut checked = [0usize; 2];
    // The replay's joint states do not follow the commands, so a joint can trail its command past
    // the tracking limit: that hold stops at the measured joints at once (a step beyond the
    // velocity limit, to where the arm is measured) and then holds there, latched.
    let tracking_stop = statuses.iter().any(|s| s.contains("tracking_error"));
    for (arm, checked) in checked.iter_mut().enumerate() {
        let seq: Vec<&Vec<f32>> = commands.iter().filter(|(a, _)| *a == arm).map(|(_, c)| c).collect();
        let k = ArmKinematics::new(&robot.arms[arm], &robot.safety).unwrap();
        for (n, cmd) in seq.iter().enumerate() {
            assert_eq!(cmd.len(), 6);
            let held_after = seq.get(n + 1).is_none_or(|next| next == cmd);
            for j in 0..6 {
                let (lo, hi) = (k.lower_limits()[j] as f32, k.upper_limits()[j] as f32);
                assert!(
                    cmd[j].is_finite() && cmd[j] >= lo - 1e-6 && cmd[j] <= hi + 1e-6,
                    "arm {arm} joint {j} = {}",
                    cmd[j]
                );
                if let Some(prev) = n.checked_sub(1).map(|p| seq[p]) {
                    let v = robot.safety.velocity_scale * robot.arms[arm].joints[j].max_velocity;
                    let step = f64::from((cmd[j] - prev[j]).abs());
                    assert!(
                        step <= v * MAX_DT + 1e-5 || (tracking_stop && held_after),
                        "arm {arm} joint {j} moved {step} rad in one command"
                    );
                }
            }
            *checked += 1;
        }
    }
    let g = &robot.arms[0].gripper;
    let (gmin, gmax) = (g.joint_close.min(g.joint_open) as f32, g.joint_close.max(g.joint_open) as f32);
    assert!(
        grippers.lock().unwrap().iter().all(|&x| x >= gmin - 1e-6 && x <= gmax + 1e-6),
        "gripper commands in range"
    );
    let accepted = statuses.iter().map(|s| field(s, "chunks_accepted")).max().unwrap_or(0);
    let ran = statuses.iter().filter(|s| s.contains("state=run")).count();
    eprintln!(
        "{} commands checked (arm 0: {}, arm 1: {}), {} status lines ({ran} running), {accepted} chunks accepted, {:.1} s in all",
        commands.len(),
        checked[0],
        checked[1],
        statuses.len(),
        started.elapsed().as_secs_f64()
    );
    assert!(checked[0] >= 50 && checked[1] >= 50, "commands at the servo rate while the episode played: {checked:?}");
    assert!(accepted >= 1, "the control loop accepted the artifact's chunks");
    // Accepted chunks are not enough: the loop must have been in `run` (commands from the policy,
    // not holds) for a part of the episode.
    let holds: std::collections::BTreeSet<&str> =
        statuses.iter().filter_map(|s| s.split_whitespace().find(|w| w.starts_with("reasons="))).collect();
    assert!(
        ran >= 3,
        "the policy drove the arms: {ran} of {} status lines said state=run (hold reasons: {holds:?})",
        statuses.len()
    );
    let final_status = statuses.last().unwrap();
    assert!(final_status.contains("state=hold") && final_status.contains("shutdown"), "{final_status}");
    let recorded = flowactor_runtime::episode::EpisodeStore::open(&recording).unwrap();
    let frames = recorded.episodes().first().map_or(0, |r| r.len());
    eprintln!("the run recorded {frames} frames");
    // The recorder samples the newest inputs at the control rate while the replay plays (8 s at
    // 50 Hz): about 400 frames, fewer when the machine is loaded (about 240 seen with the portable
    // kernels' policy beside it). What matters here is that the episode was closed with what was
    // sampled.
    assert!(
        recorded.episodes().len() == 1 && frames >= 25,
        "the run's recording was closed on Ctrl-C: {frames} frames"
    );
    assert!(run_out.contains(&format!("recorded {frames} frames")), "{run_out}");
    std::fs::remove_dir_all(&dir).ok();
}
