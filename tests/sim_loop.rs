//! The simulated ALOHA's loop through the `flowactor` library and command: scripted
//! experts through the bridge's IK and safety layer, demonstrations recorded into an episode
//! store, and closed-loop evaluation of the committed artifact. Needs the simulator's Python
//! environment (`sim/setup.sh`, which `.ci/run` calls); without it these tests fail and say so.
//!
//! Expert episodes per task: `FLOWACTOR_SIM_EPISODES` (default 1, seed 2000, to keep CI short),
//! seeds from `FLOWACTOR_SIM_FIRST_SEED`; each task's test fails below 95% successes. Over 50
//! seeds (0..49, and 1000..1049) both tasks succeeded 50/50, about 45 s per task; sim/README.md
//! has the figures and what it took.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

mod support;

use std::process::Command;
use std::time::Instant;

use flowactor_runtime::episode::EpisodeStore;
use flowactor_sim::expert::ScriptedExpert;
use flowactor_sim::{EPISODE_TICKS, SimLink, with_camera_size};
use support::{root, sim_robot, temp};

fn env_u64(name: &str, default: u64) -> u64 {
    std::env::var(name).map_or(default, |v| v.parse().unwrap_or_else(|e| panic!("{name}={v}: {e}")))
}

fn experts(task: &str) {
    let episodes = env_u64("FLOWACTOR_SIM_EPISODES", 1);
    let first = env_u64("FLOWACTOR_SIM_FIRST_SEED", 2000);
    // No frames are needed: a camera tick far past the episode's end keeps rendering out of it.
    let mut link = SimLink::start(&root(), &sim_robot(), task, 1_000_000).unwrap();
    let started = Instant::now();
    let mut successes = 0;
    for seed in first..first + episodes {
        let mut line = link.reset(seed).unwrap();
        let mut expert = ScriptedExpert::new(link.robot(), task, &line).unwrap();
        let mut success = false;
        for t in 1..=EPISODE_TICKS {
            let commands = expert.commands(t, &line).unwrap();
            assert_eq!(commands.len(), 2, "an expert commands both arms every tick");
            line = link.advance(&commands, t, false).unwrap();
            success |= line.success();
        }
        let s = expert.stats();
        println!(
            "{task} seed {seed}: {} (highest reward {}, IK failures {}, ticks with safety interventions {}, kinds {:#06x})",
            if success { "success" } else { "failure" },
            line.highest_reward().unwrap(),
            s.ik_failures,
            s.interventions,
            s.kinds
        );
        successes += u64::from(success);
    }
    println!(
        "{task}: {successes}/{episodes} successes through the bridge's IK and safety layer, seeds {first}..{}, {:.0} s",
        first + episodes - 1,
        started.elapsed().as_secs_f64()
    );
    assert!(successes * 100 >= episodes * 95, "{task}: {successes}/{episodes} successes, below 95%");
}

#[test]
fn transfer_cube_expert_through_the_bridge() {
    experts("transfer_cube");
}

#[test]
fn insertion_expert_through_the_bridge() {
    experts("insertion");
}

/// A noisy expert (DART-style demonstrations) is pushed off its plan during the moves, is back on
/// it for the grasp, and still does the task; its intended joints are the noiseless plan's.
/// Seed 2002's transfer-cube with a 10 mm / 3 degree drift: the right hand's largest distance from
/// its plan while moving to the cube (ticks 1..100) and while grasping it (125..150), and success.
fn noisy_transfer_cube(through_grasps: bool) -> (f64, f64, bool) {
    use flowactor_bridge::kinematics::ArmKinematics;
    use flowactor_sim::expert::ToolNoise;
    let robot = sim_robot();
    let right = ArmKinematics::new(&robot.arms[1], &robot.safety).unwrap();
    let mut link = SimLink::start(&root(), &robot, "transfer_cube", 1_000_000).unwrap();
    let seed = 2002;
    let mut line = link.reset(seed).unwrap();
    let noise = ToolNoise { through_grasps, ..ToolNoise::new(0.010, 3f64.to_radians(), 1.0).unwrap() };
    let mut expert = ScriptedExpert::new(link.robot(), "transfer_cube", &line).unwrap().with_noise(noise, seed);
    let mut success = false;
    let mut off = Vec::new();
    for t in 1..=EPISODE_TICKS {
        let commands = expert.commands(t, &line).unwrap();
        let intended = expert.intended(1).expect("a noisy expert says what it intended");
        let (executed, planned) = (right.forward(&commands[1].command.joints), right.forward(&intended));
        let d = (executed.fixed_view::<3, 1>(0, 3) - planned.fixed_view::<3, 1>(0, 3)).norm();
        off.push(d);
        line = link.advance(&commands, t, false).unwrap();
        success |= line.success();
    }
    let most = |r: std::ops::Range<usize>| off[r].iter().copied().fold(0.0, f64::max);
    // Ticks 1..100: the move above the cube; 125..150: the right hand's grasp (expert.rs).
    let (moving, grasping) = (most(0..100), most(124..150));
    println!(
        "through grasps {through_grasps}: right hand off its plan by at most {:.1} mm moving, {:.2} mm grasping; \
         highest reward {:?}",
        moving * 1e3,
        grasping * 1e3,
        line.highest_reward()
    );
    (moving, grasping, success)
}

#[test]
fn a_noisy_expert_leaves_its_plan_between_grasps_and_still_transfers_the_cube() {
    let (moving, grasping, success) = noisy_transfer_cube(false);
    assert!(moving > 0.004, "the noise never moved the hand off its plan: {moving} m");
    assert!(grasping < 0.001, "the hand is off its plan while grasping: {grasping} m");
    assert!(success, "the noisy expert failed seed 2002");
    use flowactor_sim::expert::ToolNoise;
    assert!(ToolNoise::new(-1.0, 0.0, 1.0).is_err() && ToolNoise::new(0.01, 0.0, 0.0).is_err());
}

/// Through the grasps, the hand closes off the cube's centre (as a policy's does) and the expert's
/// handover, planned from where the cube then is, still transfers it.
#[test]
fn a_noisy_expert_through_the_grasps_closes_off_centre_and_still_transfers_the_cube() {
    let (_, grasping, success) = noisy_transfer_cube(true);
    assert!(grasping > 0.002, "the hand kept to its plan while grasping: {grasping} m");
    assert!(success, "the expert with noise through the grasps failed seed 2002");
}

#[test]
fn recorded_demonstrations_open_as_a_training_store() {
    let dir = temp("sim-demos");
    let out = dir.join("demos.zarr");
    let run = Command::new(env!("CARGO_BIN_EXE_flowactor"))
        .current_dir(root())
        .args(["demos", "--tasks", "transfer_cube", "--episodes", "1", "--first-seed", "2001", "--camera-size", "64"])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(run.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&run.stderr));
    assert!(stdout.contains("transfer_cube: 1 of 1 expert episodes succeeded"), "{stdout}");
    let store = EpisodeStore::open(&out).unwrap();
    let l = store.layout();
    assert_eq!((l.image_size, l.fps, l.cameras.len(), l.nhand), ([64, 64], 10.0, 1, 2));
    // The reset's frame and one per camera tick (every 5 of 400 ticks).
    assert_eq!(store.episodes().len(), 1);
    assert_eq!(store.episodes()[0], 0..81);
    assert_eq!(store.instruction(0), flowactor_sim::instruction("transfer_cube").unwrap());
    // The calibration is the resized camera's: f scales with the image, the centre stays put.
    let robot = with_camera_size(&sim_robot(), Some([64, 64]));
    let k = robot.cameras[0].k();
    assert!((store.intrinsics(0)[0] - k[(0, 0)]).abs() < 1e-4 && (store.intrinsics(0)[2] - 31.5).abs() < 1e-4);
    // The scene is seen: the red cube is in the first frame.
    let rgb = store.rgb(0).unwrap();
    let px = 64 * 64;
    let red = (0..px).filter(|&i| rgb[i] > 150 && rgb[px + i] < 80 && rgb[2 * px + i] < 80).count();
    assert!(red >= 1, "no red pixel of the cube in the first frame");
    // The right gripper was commanded open, then closed on the cube; while it holds the cube its
    // measured openness (from the finger) stays at the cube's width, which is why the store keeps
    // the command too.
    let command: Vec<f32> = (0..81).map(|t| store.gripper_command(t)[1]).collect();
    let measured: Vec<f32> = (0..81).map(|t| store.ee_pose(t)[8 + 7]).collect();
    assert!(command[0].is_nan(), "nothing is commanded before the first tick: {command:?}");
    let opened = command.iter().position(|&c| c > 0.9).expect("the right gripper was never commanded open");
    let closed = (opened..81).find(|&t| command[t] < 0.05).expect("the right gripper was never commanded closed");
    assert!(
        (closed..81).any(|t| command[t] < 0.05 && measured[t] > 0.5),
        "closed on the cube, the measured openness should read its width: command {command:?}, measured {measured:?}"
    );
}

#[test]
fn committed_artifact_runs_closed_loop_episodes_with_a_strip() {
    let dir = temp("sim-eval");
    let run = Command::new(env!("CARGO_BIN_EXE_flowactor"))
        .current_dir(root())
        .args([
            "eval",
            "--model",
            "assets/sim/compact-128",
            "--episodes",
            "1",
            "--first-seed",
            "1000",
            "--threads",
            "1",
        ])
        .arg("--strip")
        .arg(&dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(run.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&run.stderr));
    for task in ["transfer_cube", "insertion"] {
        let line = stdout.lines().find(|l| l.starts_with(&format!("{task}: ")) && l.contains("successes")).unwrap();
        assert!(
            line.contains("/1 successes") && line.contains(" 0 policy errors") && line.contains(" 0 chunks refused"),
            "{line}"
        );
        // Eight 128x128 frames with 4-pixel gaps.
        let png = std::fs::read(dir.join(format!("{task}.png"))).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        let (w, h) =
            (u32::from_be_bytes(png[16..20].try_into().unwrap()), u32::from_be_bytes(png[20..24].try_into().unwrap()));
        assert_eq!((w, h), (8 * 128 + 7 * 4, 128), "{task}.png");
    }
}

/// The oracle ladder's first rung through `flowactor eval`: the expert's own episode of each
/// evaluated seed, replayed as chunks by time through the same observation, chunk, IK and safety
/// path a model's chunks take. If this fails, no policy trained on the expert can succeed.
#[test]
fn the_replay_oracle_does_both_tasks_through_the_policy_path() {
    let run = Command::new(env!("CARGO_BIN_EXE_flowactor"))
        .current_dir(root())
        .args(["eval", "--oracle", "replay", "--episodes", "2", "--first-seed", "1000"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(run.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&run.stderr));
    for task in ["transfer_cube", "insertion"] {
        let line = stdout.lines().find(|l| l.starts_with(&format!("{task}: ")) && l.contains("successes")).unwrap();
        assert!(line.contains(": 2/2 successes") && line.contains(" 0 chunks refused"), "{line}");
        let execution = stdout.lines().find(|l| l.starts_with(&format!("{task}: execution:"))).unwrap();
        assert!(execution.contains("velocity-limited on"), "{execution}");
        assert!(!stdout.contains("the expert itself failed"), "{stdout}");
    }
    // Each insertion ends with the peg at its seat: about 100 mm along the socket's axis from the
    // socket's centre, on the axis within millimetres (the eval's diagnostic of where it ended).
    for line in stdout.lines().filter(|l| l.starts_with("insertion seed ")) {
        let at = line.split("peg in the socket's frame (").nth(1).and_then(|r| r.split(')').next()).unwrap();
        let mm: Vec<f64> = at.trim_end_matches(" mm").split(", ").map(|v| v.parse().unwrap()).collect();
        assert!((90.0..=115.0).contains(&mm[0]) && mm[1].hypot(mm[2]) <= 5.0, "{line}");
    }
}

/// The committed policy beside the replay oracle: on the expert's own path, through the live
/// observation path (simulator frames, the bridge's assembler, the runtime), its chunks are as
/// close to the expert's as on held-out demonstration frames (about 9 mm median, measured over
/// 20 seeds). A broken camera, depth or proprioception path puts them tens of centimetres off.
/// At the grasp they stay within centimetres of the cube (about 15 mm median on seed 1000): a
/// policy that cannot see where the cube is (the official rotary frequencies, 1 rad/m) answers
/// the demonstrations' average there, 8 to 10 cm away.
#[test]
fn the_committed_artifact_beside_the_replay_oracle_predicts_near_the_experts_path() {
    let run = Command::new(env!("CARGO_BIN_EXE_flowactor"))
        .current_dir(root())
        .args(["eval", "--oracle", "replay", "--shadow", "assets/sim/compact-128", "--tasks", "transfer_cube"])
        .args(["--episodes", "1", "--first-seed", "1000", "--threads", "1"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(run.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&run.stderr));
    let line = stdout.lines().find(|l| l.starts_with("transfer_cube: model beside the oracle:")).unwrap();
    // The millimetres printed right after `label` in the summary line.
    let mm_after = |label: &str| -> f64 {
        line.split(label)
            .nth(1)
            .and_then(|r| r.split(" mm").next())
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("no `{label}` in {line}"))
    };
    let median = mm_after("tool position error (inner steps) median ");
    assert!(median > 0.0 && median < 40.0, "{line}");
    let grasp = mm_after("mid-grasp, where the oracle's gripper closes on a still tool: median ");
    assert!(grasp > 0.0 && grasp < 40.0, "the chunks miss the grasp: {line}");
    assert!(line.contains(" 0 model steps failed") && !line.contains(", 0 steps,"), "{line}");
}
