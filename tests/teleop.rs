#![allow(clippy::unwrap_used)]
//! The owner's path, in the simulator: `flowactor teleop` (a simulated operator on the leader
//! arms, the followers mirroring them through ALOHA's teleoperation, the simulator in real time)
//! records with the bridge's recorder; every frame of the store has the leaders' command
//! (`ee_command`, `gripper_command` finite, the command ahead of the measured pose it leads);
//! and the replay oracle executing those commands through the bridge's controller
//! (`flowactor eval --oracle replay --recording`) does the task on the same seed.
//!
//! Needs the simulator's Python environment (`sim/setup.sh`; `.ci/run` creates it): without it
//! the test fails and says so.

mod support;

use std::process::Command;

use flowactor_runtime::episode::EpisodeStore;
use support::{root, sim_python, temp};

fn flowactor(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_flowactor")).args(args).current_dir(root()).output().unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    (out.status.success(), text)
}

#[test]
fn a_teleoperated_recording_stores_the_leaders_commands_and_replays_to_success() {
    sim_python();
    let dir = temp("teleop");
    let store = dir.join("teleop.zarr");
    let s = store.to_str().unwrap();
    let (ok, out) = flowactor(&[
        "teleop",
        "--tasks",
        "transfer_cube,insertion",
        "--episodes",
        "1",
        "--first-seed",
        "2000",
        "--camera-size",
        "64",
        "--out",
        s,
    ]);
    assert!(ok, "flowactor teleop failed:\n{out}");
    assert!(out.contains("transfer_cube: 1 of 1 teleoperated episodes succeeded"), "{out}");
    assert!(out.contains("insertion: 1 of 1 teleoperated episodes succeeded"), "{out}");
    let listed = flowactor_sim::teleop::read_episode_list(&store).unwrap();
    assert_eq!(listed.len(), 2);

    let st = EpisodeStore::open(&store).unwrap();
    assert_eq!(st.episodes().len(), 2, "one episode per task, appended");
    for (e, frames) in st.episodes().iter().enumerate() {
        // 8 s at 10 Hz, give or take the recorder's start.
        assert!((70..=95).contains(&frames.len()), "episode {e}: {} frames", frames.len());
        assert_eq!(listed[e].frames as usize, frames.len());
        let mut lead = 0f32;
        for t in frames.clone() {
            let (c, m, g) = (st.ee_command(t), st.ee_pose(t), st.gripper_command(t));
            assert!(c.iter().chain(g).all(|x| x.is_finite()), "episode {e} frame {t}: {c:?} {g:?}");
            for a in 0..2 {
                assert!((-0.05..=1.05).contains(&g[a]) && g[a] == c[a * 8 + 7], "episode {e} frame {t}: {g:?}");
                let d = (0..3).map(|i| (c[a * 8 + i] - m[a * 8 + i]).powi(2)).sum::<f32>().sqrt();
                // The followers track the command within a few ticks of motion.
                assert!(d < 0.05, "episode {e} frame {t} arm {a}: command {d} m from the measured pose");
                lead = lead.max(d);
            }
        }
        // The command is not the measurement under another name: it leads while the arms move.
        assert!(lead > 0.002, "episode {e}: the command never led the measured pose ({lead} m)");
    }

    let (ok, out) = flowactor(&["eval", "--oracle", "replay", "--recording", s, "--threads", "1"]);
    assert!(ok, "the replay of the teleoperated store failed:\n{out}");
    assert!(out.contains("transfer_cube: 1/1 successes"), "{out}");
    assert!(out.contains("insertion: 1/1 successes"), "{out}");
    std::fs::remove_dir_all(&dir).ok();
}
