//! A zarr v2 store in the 3DFA row layout written by Python zarr 2 with numcodecs Blosc (as the
//! official `*_to_zarr.py` scripts do) reads back identically, array by array, bit for bit.
//!
//! Needs `python3` with `zarr==2.18.7` and `numcodecs` (`pip install zarr==2.18.7 numcodecs`);
//! the test fails, naming the install, when they are missing.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::process::Command;

use flowactor_export::data::ThreeDfaRows;
use half::f16;

const WRITER: &str = r#"
import sys, numpy as np, zarr
from numcodecs import Blosc
out = sys.argv[1]
rng = np.random.default_rng(5)
n, ncam, h, w = 5, 2, 16, 24
comp = Blosc(cname="lz4", clevel=1, shuffle=Blosc.SHUFFLE)
root = zarr.open_group(out, mode="w")
arrays = {
    "rgb": rng.integers(0, 256, (n, ncam, 3, h, w), dtype=np.uint8),
    "depth": rng.uniform(0.1, 2.0, (n, ncam, h, w)).astype(np.float16),
    "extrinsics": rng.normal(size=(n, ncam, 4, 4)).astype(np.float16),
    "intrinsics": rng.normal(size=(n, ncam, 3, 3)).astype(np.float16),
    "proprioception": rng.normal(size=(n, 3, 2, 8)).astype(np.float32),
    "action": rng.normal(size=(n, 1, 2, 8)).astype(np.float32),
    "task_id": rng.integers(0, 10, (n,), dtype=np.uint8),
    "variation": rng.integers(0, 5, (n,), dtype=np.uint8),
}
for name, a in arrays.items():
    # One row per chunk as the official writers, two rows for depth as rechunk.py may leave it.
    rows = 2 if name == "depth" else 1
    z = root.create_dataset(name, shape=(0,) + a.shape[1:], chunks=(rows,) + a.shape[1:], dtype=a.dtype, compressor=comp)
    for i in range(n):
        z.append(a[i:i + 1])
    a.tofile(out + "/../" + name + ".bin")
print("ok", zarr.__version__)
"#;

fn raw<T: Copy>(path: &std::path::Path, from: impl Fn(&[u8]) -> T, size: usize) -> Vec<T> {
    std::fs::read(path).unwrap().chunks_exact(size).map(from).collect()
}

#[test]
fn python_zarr2_3dfa_rows_read_back_identically() {
    let dir = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("train_zarr_python");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let store = dir.join("rows.zarr");
    let python = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    let out = Command::new(&python).arg("-c").arg(WRITER).arg(&store).output().unwrap_or_else(|e| {
        panic!("cannot run `{python}` ({e}): this test needs python3 with `pip install zarr==2.18.7 numcodecs`")
    });
    assert!(
        out.status.success(),
        "the Python writer failed (needs `pip install zarr==2.18.7 numcodecs`):\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        String::from_utf8_lossy(&out.stdout).starts_with("ok 2."),
        "zarr 2.x expected: {}",
        String::from_utf8_lossy(&out.stdout)
    );

    let rows = ThreeDfaRows::open(&store).unwrap();
    assert_eq!(rows.len(), 5);
    assert_eq!(rows.cameras(), 2);
    let bin = |name: &str| dir.join(format!("{name}.bin"));
    let u8s = |name: &str| raw(&bin(name), |b| b[0], 1);
    let f16s = |name: &str| raw(&bin(name), |b| f16::from_le_bytes([b[0], b[1]]), 2);
    let f32s = |name: &str| raw(&bin(name), |b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]), 4);
    let (rgb, depth, extr, intr) = (u8s("rgb"), f16s("depth"), f16s("extrinsics"), f16s("intrinsics"));
    let (prop, act, task, var) = (f32s("proprioception"), f32s("action"), u8s("task_id"), u8s("variation"));
    let bits16 = |v: &[f16]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let bits32 = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let row_of = |n: usize, i: usize| i * n..(i + 1) * n;
    for i in 0..5 {
        let r = rows.row(i).unwrap();
        assert_eq!(r.rgb, rgb[row_of(2 * 3 * 16 * 24, i)], "rgb row {i}");
        assert_eq!(bits16(&r.depth), bits16(&depth[row_of(2 * 16 * 24, i)]), "depth row {i}");
        assert_eq!(bits16(&r.extrinsics), bits16(&extr[row_of(32, i)]), "extrinsics row {i}");
        assert_eq!(bits16(&r.intrinsics), bits16(&intr[row_of(18, i)]), "intrinsics row {i}");
        assert_eq!(bits32(&r.proprioception), bits32(&prop[row_of(48, i)]), "proprioception row {i}");
        assert_eq!(bits32(&r.action), bits32(&act[row_of(16, i)]), "action row {i}");
        assert_eq!((r.task_id, r.variation), (task[i], var[i]), "ids row {i}");
    }
}
