#![allow(clippy::unwrap_used)]
//! Instruction features from the artifact: an artifact exported with the training's instruction
//! table carries it, `run --instruction` picks an entry by name and refuses an unknown one with
//! the table's names, a user's feature file takes precedence, and an artifact whose encoder takes
//! a token count the fallback features cannot fill says what to give.

mod support;

use std::path::Path;
use std::process::Command;

use burn::tensor::Device;
use flowactor_bridge::control::{AdapterOptions, ArtifactPolicy};
use flowactor_export::model::FlowMatchActor;
use flowactor_export::onnx::{export, export_with};
use flowactor_runtime::artifact::{Artifact, ExecutionSpec};
use flowactor_runtime::config::{PolicyConfig, load};
use flowactor_runtime::language::InstructionBank;
use flowactor_runtime::policy::Engine;
use support::{root, sim_robot, temp};

const TOKENS: usize = 4;

fn bank(dim: usize, names: &[&str]) -> InstructionBank {
    InstructionBank::from_entries(
        dim,
        names.iter().enumerate().map(|(i, n)| (n.to_string(), TOKENS, vec![i as f32 * 0.5 - 0.25; TOKENS * dim])),
    )
}

fn options() -> AdapterOptions {
    AdapterOptions {
        engine: Engine::Tract,
        threads: 1,
        seed: 0,
        chunk_step: 100_000_000,
        pin_workers: false,
        kernel: None,
        weights: flowactor_runtime::WeightPrecision::F32,
    }
}

#[test]
fn the_artifact_carries_its_instruction_table_and_run_picks_from_it_by_name() {
    let dir = temp("instructions");
    let cfg: PolicyConfig = load(root().join("configs/policy/compact.toml")).unwrap();
    let device = Device::flex();
    device.seed(11);
    let model = FlowMatchActor::random(&cfg, ([-0.5, 0.0, 0.0], [0.5, 1.0, 0.6]), &device);
    let table = bank(cfg.text_dim, &["Transfer the  cube", "insert the peg"]);
    let with_table = dir.join("with-table");
    export_with(&model, &cfg, TOKENS, ExecutionSpec::default(), Some(&table), &with_table).unwrap();

    // The artifact verifies its table like its graphs.
    let a = Artifact::open(&with_table).unwrap();
    assert_eq!(a.manifest.instructions.as_ref().unwrap().names, ["insert the peg", "transfer the cube"]);
    assert_eq!(a.instructions.as_ref(), Some(&table));

    let robot = sim_robot();
    assert!(ArtifactPolicy::open(&with_table, &robot, "transfer the cube", options()).is_ok());
    let unknown = ArtifactPolicy::open(&with_table, &robot, "open the drawer", options()).unwrap_err().to_string();
    assert!(unknown.contains("open the drawer") && unknown.contains("insert the peg; transfer the cube"), "{unknown}");
    // The same refusal from the command line, before anything connects: one line.
    let out = Command::new(env!("CARGO_BIN_EXE_flowactor"))
        .current_dir(root())
        .args(["run", "--robot", "configs/aloha-sim.toml", "--instruction", "open the drawer", "--seconds", "1"])
        .arg("--model")
        .arg(&with_table)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("insert the peg; transfer the cube"), "{stderr}");
    assert_eq!(stderr.trim_end().lines().count(), 1, "{stderr}");

    // A user's feature file takes precedence over the artifact's table.
    let file = dir.join("features.safetensors");
    std::fs::write(&file, bank(cfg.text_dim, &["open the drawer"]).to_bytes().unwrap()).unwrap();
    assert!(ArtifactPolicy::open_with_features(&with_table, &robot, "open the drawer", Some(&file), options()).is_ok());

    // A 4-token encoder without a table: the fallback's 8 tokens do not fit, and the error says what to give.
    let bare = dir.join("bare");
    export(&model, &cfg, TOKENS, &bare).unwrap();
    let e = ArtifactPolicy::open(&bare, &robot, "transfer the cube", options()).unwrap_err().to_string();
    assert!(e.contains("--instruction-features") && e.contains("4 instruction tokens"), "{e}");
    assert!(ArtifactPolicy::open_with_features(&bare, &robot, "open the drawer", Some(&file), options()).is_ok());

    // A table file changed after export is refused by its checksum.
    let f = with_table.join("instructions.safetensors");
    let mut bytes = std::fs::read(&f).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0x40;
    std::fs::write(&f, bytes).unwrap();
    let e = Artifact::open(&with_table).unwrap_err().to_string();
    assert!(e.contains("instructions.safetensors") && e.contains("sha256"), "{e}");

    // Export refuses a table whose entries do not have the encoder's token count.
    let e = export_with(&model, &cfg, 8, ExecutionSpec::default(), Some(&table), &dir.join("mismatch"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("4 tokens") && e.contains("8"), "{e}");
    assert!(!Path::new(&dir.join("mismatch/manifest.toml")).exists());
    std::fs::remove_dir_all(&dir).ok();
}
