//! Parity with the official 3DFA implementation on every case in shared/fixtures/3dfa-reference
//! (a folder with `case.safetensors`, `checkpoint.pth` and `meta.json`; a case dropped there is
//! tested without new code): the checkpoint goes through the importer, the case's inputs and noise
//! through the model; every encoder output, the first denoising step and the trajectory on the
//! official sample must agree within relative L2 error 1e-4 (the trajectory on our own sample
//! within 5e-4, see `OWN_SAMPLE`). The stage errors of every case are printed before the test
//! fails, so one case's failure does not hide another's.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::path::{Path, PathBuf};

use burn::tensor::{Device, Tensor, TensorData};
use flowactor_export::import::Checkpoint;
use flowactor_export::model::{FlowMatchActor, ObservationBatch};
use flowactor_runtime::config::{PolicyConfig, load};
use flowactor_runtime::geometry::lift_point_map;

fn cases_dir() -> PathBuf {
    let dir = flowactor_runtime::reference_cases::dir_of_crate(env!("CARGO_MANIFEST_DIR"));
    assert!(dir.exists(), "{} is missing: set FLOWACTOR_SHARED to the shared/ folder", dir.display());
    dir
}

/// Every case folder, sorted by name.
fn case_dirs() -> Vec<PathBuf> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(cases_dir())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.join("case.safetensors").exists() && p.join("checkpoint.pth").exists())
        .collect();
    dirs.sort();
    assert!(dirs.len() >= 2, "expected at least cam1-keypose and uni1-keypose in {}", cases_dir().display());
    dirs
}

/// The PerAct2 policy file with a case's `meta.json` configuration applied.
fn case_config(dir: &Path) -> PolicyConfig {
    let mut cfg: PolicyConfig =
        load(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs/policy/peract2.toml")).unwrap();
    let meta: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("meta.json")).unwrap()).unwrap();
    let c = &meta["config"];
    let int = |k: &str| c[k].as_u64().unwrap_or_else(|| panic!("meta.json config has no {k}")) as usize;
    cfg.embedding_dim = int("embedding_dim");
    cfg.num_attn_heads = int("num_attn_heads");
    cfg.nhist = int("nhist");
    cfg.nhand = int("nhand");
    cfg.horizon = int("traj_len");
    cfg.num_vis_instr_attn_layers = int("num_vis_instr_attn_layers");
    cfg.num_shared_attn_layers = int("num_shared_attn_layers");
    cfg.subsampling_factor = int("fps_subsampling_factor");
    cfg.denoising_steps = int("denoise_timesteps");
    cfg.image_size = [c["image_size"][0].as_u64().unwrap() as usize, c["image_size"][1].as_u64().unwrap() as usize];
    let ncam = int("ncam");
    cfg.cameras = ["front", "wrist_left", "wrist_right", "overhead"].iter().take(ncam).map(|s| s.to_string()).collect();
    assert_eq!(cfg.cameras.len(), ncam, "cases with more than 4 cameras need more names here");
    cfg
}

struct Case {
    tensors: std::collections::HashMap<String, (Vec<f32>, Vec<usize>)>,
}

impl Case {
    fn load(dir: &Path) -> Self {
        let bytes = std::fs::read(dir.join("case.safetensors")).unwrap();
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

/// One case's relative L2 errors per stage, in pipeline order, and the trajectory, with the
/// case's checkpoint or another copy of it.
fn run_case(dir: &Path, checkpoint: Checkpoint) -> (Vec<(String, f64)>, Vec<f32>) {
    let device = Device::flex();
    let cfg = case_config(dir);
    let model = FlowMatchActor::from_checkpoint(&cfg, checkpoint, &device).unwrap();
    let case = Case::load(dir);
    let c = cfg.embedding_dim;

    // Token positions through the runtime geometry core, as at deployment, camera after camera.
    let (pcd, _) = case.get("input.pcd");
    let [h, w] = cfg.image_size;
    let per_camera = cfg.tokens_per_camera();
    let ncam = cfg.cameras.len();
    let mut xyz = vec![0.0f32; ncam * per_camera * 3];
    for (points, out) in pcd.chunks_exact(3 * h * w).zip(xyz.chunks_exact_mut(per_camera * 3)) {
        lift_point_map(points, h, w, 8, out).unwrap();
    }
    let obs = ObservationBatch {
        rgb: case.tensor("input.rgb", &device),
        scene_xyz: Tensor::from_data(TensorData::new(xyz, [1, ncam * per_camera, 3]), &device),
        text: case.tensor("input.text_features", &device),
        proprio: case.tensor("input.proprio", &device),
        trunk: None,
        dropout: None,
    };

    let enc = model.encode(&obs).unwrap();
    let mut report: Vec<(String, f64)> = Vec::new();
    for (name, ours) in [
        ("encoder.scene_feats", read(enc.scene_feats.clone())),
        ("encoder.scene_xyz", read(enc.scene_xyz.clone())),
        ("encoder.instr_feats", read(enc.instr_feats.clone())),
        ("encoder.proprio_feats", read(enc.proprio_feats.clone())),
    ] {
        report.push((name.to_string(), rel_l2(&ours, &case.get(name).0)));
    }
    // Density-biased sampling keeps the N / 4 highest scores, whose near-boundary gaps (~1e-4)
    // are below the f32 rounding noise of the cdist self-distance (~4e-4 at |x| = 11), so the
    // official selection itself is decided by rounding near the boundary. Check that the sets
    // agree but for such near-ties, then check the denoiser on the official set.
    let (ref_feats, _) = case.get("encoder.sampled_feats");
    let kept = cfg.sampled_tokens();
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
    let ref_idx = nearest_rows(&scene, ref_feats, c);
    let scores = exact_scores(&scene, c);
    let mut ranked = scores.clone();
    ranked.sort_by(|a, b| b.total_cmp(a));
    let boundary = ranked[kept - 1];
    let ours_set: std::collections::HashSet<usize> = ours_idx.iter().copied().collect();
    let ref_set: std::collections::HashSet<usize> = ref_idx.iter().copied().collect();
    let differing: Vec<usize> = ours_set.symmetric_difference(&ref_set).copied().collect();
    // The same selection from exact distances (f64, self at 0), for comparison: how much of the
    // agreement the cdist form (|a|^2 + |b|^2 - 2 a.b in f32) buys.
    let mut by_score: Vec<usize> = (0..scores.len()).collect();
    by_score.sort_by(|a, b| scores[*b].total_cmp(&scores[*a]));
    let exact_set: std::collections::HashSet<usize> = by_score[..kept].iter().copied().collect();
    println!(
        "sampled set: {} of {kept} tokens shared with the official set (cdist form, as the official code); \
         {} of {kept} if ranked by exact distances; differing tokens {differing:?}",
        ours_set.intersection(&ref_set).count(),
        exact_set.intersection(&ref_set).count()
    );
    assert_eq!(ref_set.len(), kept, "the official sample maps to {kept} distinct scene tokens");
    assert!(differing.len() <= 8, "{} tokens differ from the official sample", differing.len());
    for i in &differing {
        let gap = (scores[*i] - boundary).abs() / boundary;
        assert!(
            gap < 0.02,
            "token {i} differs from the official sample but its score is {gap:.3} (relative) from the boundary"
        );
    }
    let shared_feats: Vec<f32> =
        ref_idx.iter().filter(|i| ours_set.contains(i)).flat_map(|i| scene[i * c..(i + 1) * c].to_vec()).collect();
    let ref_shared: Vec<f32> = ref_idx
        .iter()
        .zip(ref_feats.chunks(c))
        .filter(|(i, _)| ours_set.contains(i))
        .flat_map(|(_, f)| f.to_vec())
        .collect();
    report.push(("encoder.sampled_feats (shared tokens)".to_string(), rel_l2(&shared_feats, &ref_shared)));

    // The denoiser on the official encoder outputs, sampled set included.
    let official = flowactor_export::model::EncoderOutput {
        sampled_feats: case.tensor("encoder.sampled_feats", &device),
        sampled_xyz: case.tensor("encoder.sampled_xyz", &device),
        ..enc.clone()
    };
    let first = model.denoise(case.tensor("input.noise", &device), Tensor::<1>::ones([1], &device), &official);
    report.push((
        "denoiser.first_step (official sample)".to_string(),
        rel_l2(&read(first), &case.get("denoiser.first_step").0),
    ));

    // The whole rollout on the official sample: what the model computes, free of near-ties.
    let on_official = model.sample_from(&official, case.tensor("input.noise", &device)).unwrap();
    let (ref_traj, _) = case.get("output.trajectory");
    report.push((
        "output.trajectory (official sample)".to_string(),
        rel_l2(&aligned(&on_official.values, ref_traj), ref_traj),
    ));

    let traj = model.sample(&obs, case.tensor("input.noise", &device)).unwrap();
    let first_ours = rel_l2(&read(traj.first_step.clone()), &case.get("denoiser.first_step").0);
    println!("denoiser.first_step with our own sample: relative L2 error {first_ours:.2e} (informative)");
    let ours = aligned(&traj.values, ref_traj);
    report.push((OWN_SAMPLE.to_string(), rel_l2(&ours, ref_traj)));
    (report, ours)
}

/// The trajectory with our own density-biased sample. Its tokens near the selection boundary
/// are decided by f32 rounding (see `run_case`), and each differing token moves the rollout a
/// little: on uni1-keypose three of 256 differ and the trajectory lands at 1.4e-4 (every other
/// stage, and the rollout on the official sample, within 1e-6..1e-5). Bounded at 5e-4.
const OWN_SAMPLE: &str = "output.trajectory (own sample)";

/// `traj` with each quaternion flipped to the reference's hemisphere (q and -q are one rotation).
fn aligned(traj: &[f32], reference: &[f32]) -> Vec<f32> {
    let mut ours = traj.to_vec();
    for (o, r) in ours.chunks_mut(8).zip(reference.chunks(8)) {
        let dot: f32 = o[3..7].iter().zip(&r[3..7]).map(|(a, b)| a * b).sum();
        if dot < 0.0 {
            o[3..7].iter_mut().for_each(|x| *x = -*x);
        }
    }
    ours
}

#[test]
fn imported_checkpoints_reproduce_the_official_outputs() {
    flowactor_runtime::needs_reference_cases!();
    let mut failures = Vec::new();
    for dir in case_dirs() {
        let case = dir.file_name().unwrap().to_string_lossy().to_string();
        println!("case {case}");
        let (report, _) = run_case(&dir, Checkpoint::from_pth(dir.join("checkpoint.pth")).unwrap());
        for (name, err) in &report {
            println!("  {name:<38} relative L2 error {err:.2e}");
            let bound = if name == OWN_SAMPLE { 5e-4 } else { 1e-4 };
            if *err >= bound {
                failures.push(format!("{case} {name}: relative L2 error {err:.3e} exceeds {bound:e}"));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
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

/// Storage dtypes a copy of a checkpoint can be written in.
#[derive(Clone, Copy, Debug)]
enum Stored {
    F32,
    Bf16,
}

/// Writes `checkpoint` as PyTorch writes a released 3DFA checkpoint (a zip holding `data.pkl` and
/// one storage per tensor, `{"weight": {"module.<key>": tensor}, "iter": 0}`), floating tensors
/// in `dtype`, integer ones as int64 zeros.
fn write_pth(checkpoint: &Checkpoint, dtype: Stored, path: &Path) {
    use std::io::Write;
    fn text(p: &mut Vec<u8>, s: &str) {
        p.push(b'X');
        p.extend_from_slice(&(s.len() as u32).to_le_bytes());
        p.extend_from_slice(s.as_bytes());
    }
    fn int(p: &mut Vec<u8>, v: usize) {
        p.push(b'J');
        p.extend_from_slice(&(v as i32).to_le_bytes());
    }
    fn tuple(p: &mut Vec<u8>, values: &[usize]) {
        p.push(b'(');
        values.iter().for_each(|&v| int(p, v));
        p.push(b't');
    }
    let mut keys: Vec<&String> = checkpoint.keys().collect();
    keys.sort();
    let mut pickle = vec![0x80, 2, b'}', b'('];
    text(&mut pickle, "weight");
    pickle.extend_from_slice(b"}(");
    let mut storages = Vec::new();
    for (i, key) in keys.iter().enumerate() {
        let shape = checkpoint.shape(key).unwrap().to_vec();
        let numel: usize = shape.iter().product();
        let (storage, bytes): (&str, Vec<u8>) = match (checkpoint.values(key), dtype) {
            (Some(v), Stored::F32) => ("FloatStorage", v.iter().flat_map(|x| x.to_le_bytes()).collect()),
            (Some(v), Stored::Bf16) => {
                ("BFloat16Storage", v.iter().flat_map(|x| half::bf16::from_f32(*x).to_le_bytes()).collect())
            }
            (None, _) => ("LongStorage", vec![0; 8 * numel]),
        };
        let mut strides = vec![1usize; shape.len()];
        for d in (0..shape.len().saturating_sub(1)).rev() {
            strides[d] = strides[d + 1] * shape[d + 1];
        }
        text(&mut pickle, &format!("module.{key}"));
        pickle.extend_from_slice(b"ctorch._utils\n_rebuild_tensor_v2\n(");
        pickle.push(b'(');
        text(&mut pickle, "storage");
        pickle.extend_from_slice(format!("ctorch\n{storage}\n").as_bytes());
        text(&mut pickle, &i.to_string());
        text(&mut pickle, "cpu");
        int(&mut pickle, numel);
        pickle.extend_from_slice(b"tQ");
        int(&mut pickle, 0);
        tuple(&mut pickle, &shape);
        tuple(&mut pickle, &strides);
        pickle.extend_from_slice(b"\x89ccollections\nOrderedDict\n)RtR");
        storages.push(bytes);
    }
    pickle.push(b'u');
    text(&mut pickle, "iter");
    int(&mut pickle, 0);
    pickle.extend_from_slice(b"u.");

    let mut zip = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    let stored = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    zip.start_file("archive/data.pkl", stored).unwrap();
    zip.write_all(&pickle).unwrap();
    zip.start_file("archive/byteorder", stored).unwrap();
    zip.write_all(b"little").unwrap();
    for (i, bytes) in storages.iter().enumerate() {
        zip.start_file(format!("archive/data/{i}"), stored).unwrap();
        zip.write_all(bytes).unwrap();
    }
    zip.start_file("archive/version", stored).unwrap();
    zip.write_all(b"3\n").unwrap();
    zip.finish().unwrap();
}

/// Released checkpoints come in float16 (the fixtures), float32 and bfloat16. Copies of
/// `cam1-keypose`'s checkpoint in float32 and bfloat16 import: the float32 copy holds the same
/// values and gives the same trajectory bit for bit; the bfloat16 copy holds the float16 values
/// rounded to bfloat16 (8 bits of mantissa instead of 11), and its trajectory is compared with
/// the official one in millimetres and degrees.
#[test]
fn float32_and_bfloat16_copies_of_a_checkpoint_import_and_agree() {
    flowactor_runtime::needs_reference_cases!();
    let dir = case_dirs().into_iter().find(|d| d.ends_with("cam1-keypose")).unwrap();
    let original = Checkpoint::from_pth(dir.join("checkpoint.pth")).unwrap();
    let (_, traj16) = run_case(&dir, original.clone());
    let tmp = std::env::temp_dir().join(format!("flowactor-dtypes-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let ref_traj = Case::load(&dir).get("output.trajectory").0.clone();
    for dtype in [Stored::F32, Stored::Bf16] {
        let path = tmp.join(format!("{dtype:?}.pth"));
        write_pth(&original, dtype, &path);
        let copy = Checkpoint::from_pth(&path).unwrap();
        assert_eq!(copy.len(), original.len(), "{dtype:?}: every tensor is read back");
        for key in original.keys() {
            assert_eq!(copy.shape(key), original.shape(key), "{dtype:?} {key}");
            if let (Some(a), Some(b)) = (original.values(key), copy.values(key)) {
                let expected: Vec<f32> = match dtype {
                    Stored::F32 => a.to_vec(),
                    Stored::Bf16 => a.iter().map(|x| half::bf16::from_f32(*x).to_f32()).collect(),
                };
                assert!(
                    expected.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()),
                    "{dtype:?} {key}: values are not what was written"
                );
            }
        }
        let (_, traj) = run_case(&dir, copy);
        // Per pose: xyz (m), quaternion xyzw (up to sign, already aligned), openness.
        let (mut mm, mut deg) = (0.0f64, 0.0f64);
        for (o, r) in traj.chunks(8).zip(ref_traj.chunks(8)) {
            let d: f64 = (0..3).map(|i| f64::from(o[i] - r[i]).powi(2)).sum::<f64>().sqrt();
            let dot: f64 = (3..7).map(|i| f64::from(o[i]) * f64::from(r[i])).sum::<f64>().abs().min(1.0);
            mm = mm.max(1000.0 * d);
            deg = deg.max(2.0 * dot.acos().to_degrees());
        }
        println!(
            "{dtype:?} copy: trajectory relative L2 error {:.2e} against the official output, worst pose {mm:.3} mm, {deg:.3} degrees",
            rel_l2(&traj, &ref_traj)
        );
        match dtype {
            Stored::F32 => assert!(
                traj.iter().zip(&traj16).all(|(a, b)| a.to_bits() == b.to_bits()),
                "the float32 copy holds the float16 values exactly, so its trajectory must be identical"
            ),
            Stored::Bf16 => assert!(
                mm < 15.0 && deg < 1.0,
                "bfloat16 weights moved the trajectory by {mm:.2} mm / {deg:.2} degrees"
            ),
        }
    }
    std::fs::remove_dir_all(&tmp).ok();
}
