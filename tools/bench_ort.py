#!/usr/bin/env python3
"""onnxruntime-Python latency of an r2rgen model directory, for comparison
with `r2rgen policy bench` on the same graphs and thread count.

    python3 tools/bench_ort.py MODEL_DIR [--threads 2] [--runs 50]

Times, median and p99 in ms: the encoder on one frame, one UNet step, and
the full prediction with a warm history (one encoder run + every DDIM step,
DDIM in numpy as iDP3 does it: eps from the unclipped x0, then clip).
Needs numpy and onnxruntime (pip install onnxruntime numpy); not run by CI.
"""
import argparse
import json
import math
import pathlib
import time

import numpy as np
import onnxruntime as ort


def timed(runs, f):
    for _ in range(3):
        f()
    t = []
    for _ in range(runs):
        t0 = time.perf_counter()
        f()
        t.append(time.perf_counter() - t0)
    t.sort()
    q = lambda p: t[round((len(t) - 1) * p)] * 1e3  # noqa: E731
    return q(0.5), q(0.99)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("model", type=pathlib.Path)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=50)
    a = ap.parse_args()
    spec = json.loads((a.model / "policy.json").read_text())
    so = ort.SessionOptions()
    so.intra_op_num_threads = a.threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    enc = ort.InferenceSession(str(a.model / spec["encoder"]), so, providers=["CPUExecutionProvider"])
    unet = ort.InferenceSession(str(a.model / spec["unet"]), so, providers=["CPUExecutionProvider"])
    n, ds, da, tp, to = spec["num_points"], spec["state_dim"], spec["action_dim"], spec["horizon"], spec["n_obs_steps"]
    f = np.linspace(0, 1, n, dtype=np.float32)
    pts = np.stack([np.sin(f * 37) * 0.4, np.cos(f * 53) * 0.3, 0.55 + f], -1)[None].astype(np.float32)
    st = np.full((1, ds), 0.2, np.float32)
    sch = spec["scheduler"]
    acp = sch["alphas_cumprod"]
    ratio = sch["num_train_timesteps"] // sch["num_inference_steps"]
    noise = np.random.default_rng(0).standard_normal((1, tp, da)).astype(np.float32)
    history = [enc.run(None, {"point_cloud": pts, "agent_pos": st})[0] for _ in range(to)]

    def encode():
        history.append(enc.run(None, {"point_cloud": pts, "agent_pos": st})[0])
        del history[0]

    cond = np.concatenate(history, -1)

    def step():
        unet.run(None, {"sample": noise, "timestep": np.array([sch["timesteps"][0]], np.int64), "global_cond": cond})

    def full():
        encode()
        c = np.concatenate(history, -1)
        x = noise.copy()
        for t in sch["timesteps"]:
            o = unet.run(None, {"sample": x, "timestep": np.array([t], np.int64), "global_cond": c})[0]
            at, ap_ = acp[t], (acp[t - ratio] if t >= ratio else 1.0)
            eps = (x - math.sqrt(at) * o) / math.sqrt(1 - at)
            x = (math.sqrt(ap_) * np.clip(o, -1, 1) + math.sqrt(1 - ap_) * eps).astype(np.float32)
        return x

    rows = {"encoder": timed(a.runs, encode), "unet_step": timed(a.runs, step), "full_prediction": timed(a.runs, full)}
    print(f"onnxruntime {ort.__version__} (Python), {a.threads} threads, {a.runs} runs, {a.model}")
    for k, (m, p) in rows.items():
        print(f"{k:<20} median {m:8.2f} ms   p99 {p:8.2f} ms")
    print(json.dumps({k: {"median_ms": m, "p99_ms": p} for k, (m, p) in rows.items()}))


if __name__ == "__main__":
    main()
