//! Parity with the official 3DFA implementation on `cam1-keypose`
//! (shared/fixtures/3dfa-reference): the checkpoint goes through the importer, the case's inputs
//! and noise through the model; every encoder output, the first denoising step and the final
//! trajectory must agree within relative L2 error 1e-4.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::path::PathBuf;

use burn::tensor::{Device, Tensor, TensorData};
use flowactor_export::import::Checkpoint;
use flowactor_export::model::{FlowMatchActor, Observation};
use flowactor_runtime::config::{PolicyConfig, load};
use flowactor_runtime::geometry::lift_point_map;

fn case_dir() -> PathBuf {
    let shared = std::env::var_os("FLOWACTOR_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared"));
    let dir = shared.join("fixtures/3dfa-reference/cam1-keypose");
    assert!(dir.exists(), "{} is missing: set FLOWACTOR_SHARED to the shared/ folder", dir.display());
    dir
}

fn peract2_one_camera() -> PolicyConfig {
    let mut cfg: PolicyConfig =
        load(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs/policy/peract2.toml")).unwrap();
    cfg.cameras = vec!["front".into()];
    cfg
}

struct Case {
    tensors: std::collections::HashMap<String, (Vec<f32>, Vec<usize>)>,
}

impl Case {
    fn load() -> Self {
        let bytes = std::fs::read(case_dir().join("case.safetensors")).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let tensors = st
            .tensors()
            .into_iter()
            .map(|(name, v)| {
                let data = v.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
                (name, (data, v.shape().to_vec()))
            })
            .collect();
        Self { tensors }
    }

    fn get(&self, name: &str) -> &(Vec<f32>, Vec<usize>) {
        self.tensors.get(name).unwrap_or_else(|| panic!("case has no {name}"))
    }

    fn tensor<const D: usize>(&self, name: &str, device: &Device) -> Tensor<D> {
        let (data, shape) = self.get(name);
        let shape: [usize; D] = shape.clone().try_into().unwrap();
        Tensor::from_data(TensorData::new(data.clone(), shape), device)
    }
}

fn read<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap()
}

fn rel_l2(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    let num: f64 = a.iter().zip(b).map(|(x, y)| f64::from(x - y).powi(2)).sum();
    let den: f64 = b.iter().map(|y| f64::from(*y).powi(2)).sum();
    (num / den).sqrt()
}

/// For each row of `rows` (width `w`), the index of the nearest row of `table`.
fn nearest_rows(table: &[f32], rows: &[f32], w: usize) -> Vec<usize> {
    rows.chunks(w)
        .map(|r| {
            let d = |i: usize| table[i * w..(i + 1) * w].iter().zip(r).map(|(a, b)| (a - b).powi(2)).sum::<f32>();
            (0..table.len() / w).min_by(|a, b| d(*a).total_cmp(&d(*b))).unwrap()
        })
        .collect()
}

/// Density scores in f64 with exact distances (self at 0): the ranking without rounding noise.
fn exact_scores(feats: &[f32], w: usize) -> Vec<f64> {
    let n = feats.len() / w;
    (0..n)
        .map(|i| {
            let mut d: Vec<f64> = (0..n)
                .map(|j| (0..w).map(|k| f64::from(feats[i * w + k] - feats[j * w + k]).powi(2)).sum::<f64>().sqrt())
                .collect();
            d.sort_by(f64::total_cmp);
            d[..8].iter().sum::<f64>() / 8.0
        })
        .collect()
}

#[test]
fn imported_checkpoint_reproduces_the_official_outputs() {
    let device = Device::flex();
    let cfg = peract2_one_camera();
    let checkpoint = Checkpoint::from_pth(case_dir().join("checkpoint.pth")).unwrap();
    let model = FlowMatchActor::from_checkpoint(&cfg, checkpoint, &device).unwrap();
    let case = Case::load();

    // Token positions through the runtime geometry core, as at deployment.
    let (pcd, _) = case.get("input.pcd");
    let mut xyz = vec![0.0f32; 1024 * 3];
    lift_point_map(pcd, 256, 256, 8, &mut xyz).unwrap();
    let obs = Observation {
        rgb: case.tensor("input.rgb", &device),
        scene_xyz: Tensor::from_data(TensorData::new(xyz, [1, 1024, 3]), &device),
        text: case.tensor("input.text_features", &device),
        proprio: case.tensor("input.proprio", &device),
        trunk: None,
        dropout: None,
    };

    let enc = model.encode(&obs).unwrap();
    let mut report = Vec::new();
    for (name, ours) in [
        ("encoder.scene_feats", read(enc.scene_feats.clone())),
        ("encoder.scene_xyz", read(enc.scene_xyz.clone())),
        ("encoder.instr_feats", read(enc.instr_feats.clone())),
        ("encoder.proprio_feats", read(enc.proprio_feats.clone())),
    ] {
        report.push((name, rel_l2(&ours, &case.get(name).0)));
    }
    // Density-biased sampling keeps the 256 highest of 1024 scores whose near-boundary gaps
    // (~1e-4) are below the f32 rounding noise of the cdist self-distance (~4e-4 at |x| = 11),
    // so the official selection itself is decided by rounding near the boundary. Check that the
    // sets agree but for such near-ties, then check the denoiser on the official set.
    let (ref_feats, _) = case.get("encoder.sampled_feats");
    let scene = read(enc.scene_feats.clone());
    let ours_idx: Vec<usize> = enc
        .sampled_indices
        .clone()
        .into_data()
        .convert::<i64>()
        .try_into_vec::<i64>()
        .unwrap()
        .iter()
        .map(|i| *i as usize)
        .collect();
    let ref_idx = nearest_rows(&scene, ref_feats, 120);
    let scores = exact_scores(&scene, 120);
    let mut ranked = scores.clone();
    ranked.sort_by(|a, b| b.total_cmp(a));
    let boundary = ranked[255];
    let ours_set: std::collections::HashSet<usize> = ours_idx.iter().copied().collect();
    let ref_set: std::collections::HashSet<usize> = ref_idx.iter().copied().collect();
    let differing: Vec<usize> = ours_set.symmetric_difference(&ref_set).copied().collect();
    println!(
        "sampled set: {} of 256 tokens shared with the official set; differing tokens {differing:?}",
        ours_set.intersection(&ref_set).count()
    );
    assert_eq!(ref_set.len(), 256, "the official sample maps to 256 distinct scene tokens");
    assert!(differing.len() <= 8, "{} tokens differ from the official sample", differing.len());
    for i in &differing {
        let gap = (scores[*i] - boundary).abs() / boundary;
        assert!(
            gap < 0.02,
            "token {i} differs from the official sample but its score is {gap:.3} (relative) from the boundary"
        );
    }
    let shared_feats: Vec<f32> =
        ref_idx.iter().filter(|i| ours_set.contains(i)).flat_map(|i| scene[i * 120..(i + 1) * 120].to_vec()).collect();
    let ref_shared: Vec<f32> = ref_idx
        .iter()
        .zip(ref_feats.chunks(120))
        .filter(|(i, _)| ours_set.contains(i))
        .flat_map(|(_, f)| f.to_vec())
        .collect();
    report.push(("encoder.sampled_feats (shared tokens)", rel_l2(&shared_feats, &ref_shared)));

    // The denoiser on the official encoder outputs, sampled set included.
    let official = flowactor_export::model::EncoderOutput {
        sampled_feats: case.tensor("encoder.sampled_feats", &device),
        sampled_xyz: case.tensor("encoder.sampled_xyz", &device),
        ..enc.clone()
    };
    let first = model.denoise(case.tensor("input.noise", &device), Tensor::<1>::ones([1], &device), &official);
    report.push(("denoiser.first_step (official sample)", rel_l2(&read(first), &case.get("denoiser.first_step").0)));

    let traj = model.sample(&obs, case.tensor("input.noise", &device)).unwrap();
    let first_ours = rel_l2(&read(traj.first_step.clone()), &case.get("denoiser.first_step").0);
    println!("denoiser.first_step with our own sample: relative L2 error {first_ours:.2e} (informative)");
    // Quaternions up to sign: flip ours to the reference's hemisphere per pose.
    let (ref_traj, _) = case.get("output.trajectory");
    let mut ours = traj.values.clone();
    for (o, r) in ours.chunks_mut(8).zip(ref_traj.chunks(8)) {
        let dot: f32 = o[3..7].iter().zip(&r[3..7]).map(|(a, b)| a * b).sum();
        if dot < 0.0 {
            o[3..7].iter_mut().for_each(|x| *x = -*x);
        }
    }
    report.push(("output.trajectory", rel_l2(&ours, ref_traj)));

    for (name, err) in &report {
        println!("{name:<36} relative L2 error {err:.2e}");
    }
    for (name, err) in &report {
        assert!(*err < 1e-4, "{name}: relative L2 error {err:.3e} exceeds 1e-4");
    }
}

#[test]
fn peract2_trainable_parameter_count_matches_the_official_code() {
    let cfg: PolicyConfig =
        load(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs/policy/peract2.toml")).unwrap();
    let device = Device::flex();
    let model = FlowMatchActor::random(&cfg, ([-1.0; 3], [1.0; 3]), &device);
    let ours = model.trainable_parameters();
    // The official count also holds modules it builds but never runs, which flowactor does not
    // build: rgb2d_proj (1024*C + C), camera_ids (2*C), the FPN res1/res2 blocks (inner 64->C and
    // 256->C 1x1, two 3x3 C->C) and the out4/out5 3x3 blocks whose outputs are discarded.
    let c = cfg.embedding_dim;
    let conv3 = 9 * c * c + c;
    let unused = (1024 * c + c) + 2 * c + (64 * c + c) + (256 * c + c) + 2 * conv3 + 2 * conv3;
    assert_eq!(ours + unused, 3_925_570, "ours {ours} + never-run {unused}");
    assert_eq!(ours, 3_244_810);
}
