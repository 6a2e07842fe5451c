"""Times one flowactor control step (encoder once, then the denoiser per denoising step) on
onnxruntime's CPU provider, for `flowactor-bench-runtime` to print next to the native plan.

Usage: python3 ort_step.py ARTIFACT_DIR --threads N --steps S --warmup W
Prints one JSON object: per-step milliseconds (total, encoder, denoise) for each timed step.
"""
import argparse
import json
import sys
import time
import tomllib

import numpy as np
import onnxruntime as ort


def main():
    p = argparse.ArgumentParser()
    p.add_argument("artifact")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    a = p.parse_args()
    with open(f"{a.artifact}/manifest.toml", "rb") as f:
        m = tomllib.load(f)
    so = ort.SessionOptions()
    so.intra_op_num_threads = a.threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    enc = ort.InferenceSession(f"{a.artifact}/encoder.onnx", so, providers=["CPUExecutionProvider"])
    den = ort.InferenceSession(f"{a.artifact}/denoiser.onnx", so, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    feeds = {}
    for t in m["graphs"]["encoder"]["inputs"]:
        feeds[t["name"]] = rng.uniform(0.05, 0.95, size=t["shape"]).astype(np.float32)
    enc_names = [t["name"] for t in m["graphs"]["encoder"]["outputs"]]
    den_inputs = [t["name"] for t in m["graphs"]["denoiser"]["inputs"]]
    steps = m["denoising_steps"]
    x_shape = next(t["shape"] for t in m["graphs"]["denoiser"]["inputs"] if t["name"] == "x_t")

    def step():
        t0 = time.perf_counter()
        outs = dict(zip(enc_names, enc.run(None, feeds)))
        t1 = time.perf_counter()
        x = rng.standard_normal(size=x_shape).astype(np.float32)
        for k in range(steps):
            t_now, t_next = (steps - k) / steps, (steps - k - 1) / steps
            d = {n: outs[n] for n in den_inputs if n in outs}
            d["x_t"] = x
            d["t"] = np.array([t_now], dtype=np.float32)
            v, _ = den.run(None, d)
            x = x - (t_now - t_next) * v
        t2 = time.perf_counter()
        return (t2 - t0) * 1e3, (t1 - t0) * 1e3, (t2 - t1) * 1e3

    for _ in range(a.warmup):
        step()
    rows = [step() for _ in range(a.steps)]
    json.dump({"version": ort.__version__, "total": [r[0] for r in rows], "encoder": [r[1] for r in rows],
               "denoise": [r[2] for r in rows]}, sys.stdout)


if __name__ == "__main__":
    main()
