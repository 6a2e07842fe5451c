"""Checks a flowactor model artifact with the ONNX reference tools.

Usage: python3 onnx_onnxruntime.py ARTIFACT_DIR

ARTIFACT_DIR holds manifest.toml, encoder.onnx, denoiser.onnx and check.safetensors, written by
export/tests/onnx_onnxruntime.rs: the inputs (input/*), tract's encoder outputs (tract/*), the
Burn model's values (burn/*) and the expected trajectory (expect/trajectory).

1. onnx.checker.check_model(full_check=True) on both graphs.
2. onnxruntime's encoder outputs against Burn's.
3. onnxruntime's denoiser at t = 1 on tract's cache against Burn on the same sample.
4. The Euler loop over onnxruntime's graphs against the expected trajectory.
Every relative L2 error must be below 1e-4; exits 1 otherwise, 2 if a package is missing.
"""
import sys
import tomllib

try:
    import numpy as np
    import onnx
    import onnxruntime as ort
    from safetensors.numpy import load_file
except ImportError as e:
    print(f"missing Python package {e.name!r}: pip install onnx onnxruntime safetensors numpy", file=sys.stderr)
    sys.exit(2)


def rel(a, b):
    a = np.asarray(a, np.float64).ravel()
    b = np.asarray(b, np.float64).ravel()
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-300))


def matrix_to_quat_xyzw(r):
    """The best-conditioned of the four standard candidates (as the runtime does)."""
    four = [1 + r[0, 0] + r[1, 1] + r[2, 2], 1 + r[0, 0] - r[1, 1] - r[2, 2],
            1 - r[0, 0] + r[1, 1] - r[2, 2], 1 - r[0, 0] - r[1, 1] + r[2, 2]]
    k = int(np.argmax(four))
    s = 2.0 * np.sqrt(max(four[k], 0.0))
    if k == 0:
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4]
    elif k == 1:
        q = [s / 4, (r[1, 0] + r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
    elif k == 2:
        q = [(r[1, 0] + r[0, 1]) / s, s / 4, (r[2, 1] + r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s]
    else:
        q = [(r[0, 2] + r[2, 0]) / s, (r[2, 1] + r[1, 2]) / s, s / 4, (r[1, 0] - r[0, 1]) / s]
    q = np.array(q)
    return q / np.linalg.norm(q)


def main(d):
    m = tomllib.load(open(f"{d}/manifest.toml", "rb"))
    for g in ("encoder", "denoiser"):
        onnx.checker.check_model(onnx.load(f"{d}/{m['graphs'][g]['file']}"), full_check=True)
    print("onnx.checker: both graphs pass (full_check)")
    data = load_file(f"{d}/check.safetensors")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2
    enc = ort.InferenceSession(f"{d}/{m['graphs']['encoder']['file']}", opts, providers=["CPUExecutionProvider"])
    den = ort.InferenceSession(f"{d}/{m['graphs']['denoiser']['file']}", opts, providers=["CPUExecutionProvider"])
    feeds = {i.name: data[f"input/{i.name}"] for i in enc.get_inputs()}
    cache = dict(zip([o.name for o in enc.get_outputs()], enc.run(None, feeds)))
    errors = {}
    for name in ("scene_feats", "instr_feats", "proprio_feats"):
        errors[f"encoder {name}"] = rel(cache[name], data[f"burn/{name}"])
    noise = data["input/noise"]
    feeds = {i.name: data[f"tract/{i.name}"] for i in den.get_inputs() if i.name not in ("x_t", "t")}
    feeds["x_t"] = noise
    feeds["t"] = np.ones(1, np.float32)
    v, logit = den.run(None, feeds)
    errors["denoiser velocity (t = 1)"] = rel(v, data["burn/first_velocity"])
    errors["denoiser open logit (t = 1)"] = rel(logit, data["burn/first_open_logit"])

    # The Euler loop over onnxruntime's own graphs.
    steps = m["denoising_steps"]
    x = noise.copy()
    for k in range(steps):
        t_now = np.float32(steps - k) / np.float32(steps)
        t_next = np.float32(steps - k - 1) / np.float32(steps)
        feeds = {i.name: cache[i.name] for i in den.get_inputs() if i.name not in ("x_t", "t")}
        feeds["x_t"] = x
        feeds["t"] = np.array([t_now], np.float32)
        v, logit = den.run(None, feeds)
        x = x - (t_now - t_next) * v
    lo = np.array(m["workspace"]["min"], np.float32)
    hi = np.array(m["workspace"]["max"], np.float32)
    xyz = (x[..., :3] + 1.0) * 0.5 * (hi - lo) + lo
    c1, c2 = x[..., 3:6], x[..., 6:9]
    e1 = c1 / np.maximum(np.linalg.norm(c1, axis=-1, keepdims=True), 1e-8)
    e3 = np.cross(e1, c2)
    e3 = e3 / np.maximum(np.linalg.norm(e3, axis=-1, keepdims=True), 1e-8)
    e2 = np.cross(e3, e1)
    r = np.stack([e1, e2, e3], axis=-1)
    quat = np.stack([matrix_to_quat_xyzw(m_) for m_ in r.reshape(-1, 3, 3)]).reshape(r.shape[:-2] + (4,))
    expect = data["expect/trajectory"].reshape(xyz.shape[:-1] + (8,))
    sign = np.sign(np.sum(quat * expect[..., 3:7], axis=-1, keepdims=True))
    traj = np.concatenate([xyz, quat * sign, 1.0 / (1.0 + np.exp(-logit))], axis=-1)
    errors["trajectory (Euler loop on onnxruntime)"] = rel(traj, expect)
    ours = cache["sampled_xyz"].reshape(-1, 3)
    theirs = data["tract/sampled_xyz"].reshape(-1, 3)
    shared = sum(bool((np.abs(theirs - p).max(axis=1) == 0).any()) for p in ours)
    print(f"density-biased sample: {shared} of {len(ours)} tokens shared with tract")
    for k, e in errors.items():
        print(f"onnxruntime {ort.__version__}: {k:<40} relative L2 error {e:.2e}")
    bad = {k: e for k, e in errors.items() if not e < 1e-4}
    if bad:
        print(f"FAILED: {bad}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main(sys.argv[1])
