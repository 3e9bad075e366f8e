#!/usr/bin/env python3
"""Weight-only block quantization of an r2rgen model directory's UNet.

    python3 tools/weight_quantize.py models/tiny_ur5e            # int8, blocks of 32
    python3 tools/weight_quantize.py MODEL_DIR --bits 4 --block-size 32

Needs onnx, onnx_ir and onnxruntime (pip install onnx onnx_ir onnxruntime),
not PyTorch: it works on the exported float32 `unet.onnx`.

What it does:
  1. rewrites every 1-D Conv with constant weights as the same function in
     MatMul form (pad, K shifted slices, concat, MatMul, bias) and every Gemm
     with a constant weight as MatMul + Add, and checks that the rewritten
     float graph equals the original (max |diff| <= 1e-4 on random inputs);
  2. quantizes those MatMuls with onnxruntime's MatMulNBits (weights in
     blocks of `--block-size` along the input dimension, one float scale per
     block, symmetric, `--bits` 8 or 4). The accuracy level is left unset, so
     onnxruntime dequantizes the weights and multiplies in float32: the
     activations are never quantized, and the result does not depend on
     whether the CPU has VNNI (onnxruntime's u8*s8 integer GEMM saturates on
     AVX2 CPUs without it, which is why per-run activation quantization is
     not offered);
  3. measures the full prediction (encoder, every DDIM step, unnormalize)
     against PyTorch's `reference.json` and, over `--draws` random inputs,
     against the float32 graph, per action dimension;
  4. writes `unet_int{bits}.onnx` and records it in policy.json as
     `reduced.int{bits}` (r2rgen policy --precision int{bits}).
It exits non-zero, writing nothing, when a check fails.
"""
import argparse
import json
import math
import os
import pathlib
import sys
import tempfile

import numpy as np
import onnx
from onnx import helper, numpy_helper, TensorProto


def matmul_form(model):
    """The same graph with const-weight 1-D Convs and Gemms as MatMuls."""
    g = model.graph
    inits = {i.name: i for i in g.initializer}
    consts = {}
    for n in g.node:
        if n.op_type == "Constant":
            for a in n.attribute:
                if a.name == "value":
                    consts[n.output[0]] = a.t

    def const(name):
        if name in inits:
            return numpy_helper.to_array(inits[name])
        if name in consts:
            return numpy_helper.to_array(consts[name])
        return None

    new_nodes, new_inits, rewritten = [], [], 0
    uid = [0]

    def fresh(base):
        uid[0] += 1
        return f"{base}__wq{uid[0]}"

    def add_init(arr, base):
        name = fresh(base)
        new_inits.append(numpy_helper.from_array(np.ascontiguousarray(arr), name))
        return name

    for n in g.node:
        attrs = {a.name: helper.get_attribute_value(a) for a in n.attribute}
        if n.op_type == "Conv":
            w = const(n.input[1])
            if w is None or w.ndim != 3 or attrs.get("group", 1) != 1 or any(d != 1 for d in attrs.get("dilations", [1])):
                new_nodes.append(n)
                continue
            o, c, k = w.shape
            pads_attr = list(attrs.get("pads", [0, 0]))
            if len(pads_attr) != 2:
                new_nodes.append(n)
                continue
            p0, p1 = pads_attr
            s = (attrs.get("strides") or [1])[0]
            if attrs.get("auto_pad", b"NOTSET") not in (b"NOTSET", "NOTSET"):
                new_nodes.append(n)
                continue
            x = n.input[0]
            if p0 or p1:
                pads = add_init(np.array([0, 0, p0, 0, 0, p1], np.int64), "pads")
                xp = fresh("padded")
                new_nodes.append(helper.make_node("Pad", [x, pads], [xp]))
                x = xp
            if k == 1 and s == 1:
                cols = x
            else:
                parts = []
                for j in range(k):
                    tail = k - 1 - j
                    st = add_init(np.array([j], np.int64), "start")
                    en = add_init(np.array([-tail if tail else np.iinfo(np.int64).max], np.int64), "end")
                    ax = add_init(np.array([2], np.int64), "axis")
                    sp = add_init(np.array([s], np.int64), "step")
                    out = fresh("shift")
                    new_nodes.append(helper.make_node("Slice", [x, st, en, ax, sp], [out]))
                    parts.append(out)
                cols = fresh("cols")
                new_nodes.append(helper.make_node("Concat", parts, [cols], axis=1))
            t = fresh("cols_t")
            new_nodes.append(helper.make_node("Transpose", [cols], [t], perm=[0, 2, 1]))
            # w[o, c, j] -> W[j * c + c', o]: the row order of the concatenated shifts
            wm = add_init(w.transpose(2, 1, 0).reshape(k * c, o).astype(np.float32), "w")
            mm = fresh("mm")
            new_nodes.append(helper.make_node("MatMul", [t, wm], [mm]))
            y = mm
            if len(n.input) > 2 and n.input[2]:
                b = const(n.input[2])
                bn = add_init(b.astype(np.float32), "b") if b is not None else n.input[2]
                y = fresh("mm_b")
                new_nodes.append(helper.make_node("Add", [mm, bn], [y]))
            new_nodes.append(helper.make_node("Transpose", [y], [n.output[0]], perm=[0, 2, 1]))
            rewritten += 1
        elif n.op_type == "Gemm":
            w = const(n.input[1])
            if w is None or w.ndim != 2 or attrs.get("transA", 0) or attrs.get("alpha", 1.0) != 1.0 or attrs.get("beta", 1.0) != 1.0:
                new_nodes.append(n)
                continue
            wm = add_init((w.T if attrs.get("transB", 0) else w).astype(np.float32), "w")
            if len(n.input) > 2 and n.input[2]:
                mm = fresh("mm")
                new_nodes.append(helper.make_node("MatMul", [n.input[0], wm], [mm]))
                new_nodes.append(helper.make_node("Add", [mm, n.input[2]], [n.output[0]]))
            else:
                new_nodes.append(helper.make_node("MatMul", [n.input[0], wm], [n.output[0]]))
            rewritten += 1
        else:
            new_nodes.append(n)
    del g.node[:]
    g.node.extend(new_nodes)
    g.initializer.extend(new_inits)
    # drop initializers no node reads any more (the original conv weights)
    used = {i for n in g.node for i in n.input}
    keep = [i for i in g.initializer if i.name in used]
    del g.initializer[:]
    g.initializer.extend(keep)
    return model, rewritten


def session(path, threads=1):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def unet_inputs(spec, rng):
    tp, da, to, f = spec["horizon"], spec["action_dim"], spec["n_obs_steps"], spec["feature_dim"]
    return {
        "sample": rng.standard_normal((1, tp, da)).astype(np.float32),
        "timestep": np.array([int(rng.integers(0, spec["scheduler"]["num_train_timesteps"]))], np.int64),
        "global_cond": rng.standard_normal((1, to * f)).astype(np.float32),
    }


def full_prediction(enc, unet, spec, points, state, noise):
    """Encoder per frame, the DDIM loop of policy.json, unnormalized; float64 bookkeeping as r2rgen."""
    to, ds = spec["n_obs_steps"], spec["state_dim"]
    nm = spec["normalizer"]

    def vec(name, key, d):
        v = np.array(nm[name][key], np.float32)
        return np.broadcast_to(v, (d,)) if v.size == 1 else v

    f = []
    for k in range(to):
        p = points[k : k + 1] * vec("point_cloud", "scale", 3) + vec("point_cloud", "offset", 3)
        s = state[k : k + 1] * vec("agent_pos", "scale", ds) + vec("agent_pos", "offset", ds)
        f.append(enc.run(None, {"point_cloud": p.astype(np.float32), "agent_pos": s.astype(np.float32)})[0])
    cond = np.concatenate(f, axis=-1)
    sch = spec["scheduler"]
    if sch.get("prediction_type", "sample") != "sample":
        sys.exit("weight_quantize: only prediction_type = sample is measured here")
    acp, ratio = sch["alphas_cumprod"], sch["num_train_timesteps"] // sch["num_inference_steps"]
    x = noise.astype(np.float32).reshape(1, spec["horizon"], spec["action_dim"])
    for t in sch["timesteps"]:
        o = unet.run(None, {"sample": x, "timestep": np.array([t], np.int64), "global_cond": cond})[0].astype(np.float64)
        a, ap = acp[t], (acp[t - ratio] if t >= ratio else sch.get("final_alpha_cumprod", 1.0))
        if sch.get("sample_direction", "epsilon") == "model_output":
            eps = o  # diffusers <= 0.11.1
        else:
            eps = (x - math.sqrt(a) * o) / math.sqrt(1 - a)
        x = (math.sqrt(ap) * np.clip(o, -1, 1) + math.sqrt(1 - ap) * eps).astype(np.float32)
    da = spec["action_dim"]
    return (x[0].astype(np.float64) - vec("action", "offset", da)) / vec("action", "scale", da)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model_dir", type=pathlib.Path)
    ap.add_argument("--bits", type=int, choices=[4, 8], default=8)
    ap.add_argument("--block-size", type=int, choices=[16, 32, 64, 128], default=32)
    ap.add_argument("--draws", type=int, default=32, help="random inputs the error is measured over")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    import logging

    import onnxruntime as ort
    from onnxruntime.quantization.matmul_nbits_quantizer import MatMulNBitsQuantizer

    # the quantizer logs every node at INFO
    logging.getLogger("onnxruntime.quantization.matmul_nbits_quantizer").setLevel(logging.WARNING)

    d = args.model_dir
    spec_path = d / "policy.json"
    try:
        spec = json.loads(spec_path.read_text())
    except (OSError, ValueError) as e:
        sys.exit(f"{spec_path}: {e}")
    name = f"int{args.bits}"
    out_file = f"unet_{name}.onnx"
    f32_path = d / spec["unet"]
    model, n = matmul_form(onnx.load(str(f32_path)))
    if n == 0:
        sys.exit(f"{f32_path}: no Conv or Gemm with constant weights to quantize")
    rng = np.random.default_rng(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        mm_path = pathlib.Path(tmp) / "unet_matmul.onnx"
        onnx.save(model, str(mm_path))
        ref_s, mm_s = session(f32_path), session(mm_path)
        worst = 0.0
        for _ in range(8):
            feed = unet_inputs(spec, rng)
            worst = max(worst, float(np.abs(ref_s.run(None, feed)[0] - mm_s.run(None, feed)[0]).max()))
        print(f"{n} Conv/Gemm rewritten as MatMul; float graph vs MatMul form: max |diff| {worst:.2e}")
        if worst > 1e-4:
            sys.exit(f"the MatMul form differs from {f32_path} by {worst:.2e}: not written")
        q = MatMulNBitsQuantizer(model, bits=args.bits, block_size=args.block_size, is_symmetric=True, accuracy_level=None)
        q.process()
        q_tmp = pathlib.Path(tmp) / out_file
        q.model.save_model_to_file(str(q_tmp), use_external_data_format=False)
        qm = onnx.load(str(q_tmp))
        ops = {x.op_type for x in qm.graph.node}
        nq = sum(1 for x in qm.graph.node if x.op_type == "MatMulNBits")
        if "DynamicQuantizeLinear" in ops or "MatMulInteger" in ops or nq == 0:
            sys.exit(f"unexpected quantized graph (ops {sorted(ops)}): not written")
        enc, unet32, unetq = session(d / spec["encoder"]), session(f32_path), session(q_tmp)
        # against PyTorch's stored reference
        err_ref = err_ref32 = None
        ref_path = d / "reference.json"
        if ref_path.is_file():
            r = json.loads(ref_path.read_text())
            to, np_, ds = spec["n_obs_steps"], spec["num_points"], spec["state_dim"]
            pts = np.array(r["points"], np.float32).reshape(to, np_, 3)
            st = np.array(r["state"], np.float32).reshape(to, ds)
            noise = np.array(r["noise"], np.float32)
            want = np.array(r["action_pred"])
            err_ref = float(np.abs(full_prediction(enc, unetq, spec, pts, st, noise).reshape(-1) - want).max())
            err_ref32 = float(np.abs(full_prediction(enc, unet32, spec, pts, st, noise).reshape(-1) - want).max())
            print(f"against PyTorch's reference: {name} {err_ref:.3e}, float32 {err_ref32:.3e}")
        # against the float32 graph over many inputs, per action dimension
        nm = spec["normalizer"]["agent_pos"]
        lo = np.broadcast_to(np.array(nm["offset"], np.float64), (spec["state_dim"],))
        sc = np.broadcast_to(np.array(nm["scale"], np.float64), (spec["state_dim"],))
        per_dim = np.zeros(spec["action_dim"])
        for _ in range(args.draws):
            to, np_, ds = spec["n_obs_steps"], spec["num_points"], spec["state_dim"]
            st = ((rng.uniform(-0.9, 0.9, (to, ds)) - lo) / sc).astype(np.float32)
            xy = rng.uniform(-0.4, 0.4, (to, np_, 2))
            z = rng.uniform(0.55, 1.55, (to, np_, 1))
            pts = np.concatenate([xy, z], -1).astype(np.float32)
            noise = rng.standard_normal(spec["horizon"] * spec["action_dim"]).astype(np.float32)
            a = full_prediction(enc, unetq, spec, pts, st, noise)
            b = full_prediction(enc, unet32, spec, pts, st, noise)
            per_dim = np.maximum(per_dim, np.abs(a - b).max(axis=0))
        print(f"against the float32 graph over {args.draws} random inputs, max |diff| per action dim: "
              + " ".join(f"{v:.2e}" for v in per_dim))
        q_bytes = q_tmp.stat().st_size
        final = d / out_file
        tmp_final = d / (out_file + ".tmp")
        tmp_final.write_bytes(q_tmp.read_bytes())
        os.replace(tmp_final, final)
    spec.setdefault("reduced", {})[name] = {
        "unet": out_file,
        "method": f"weight-only MatMulNBits: {args.bits}-bit symmetric weights in blocks of {args.block_size} "
        f"along the input dimension, one float scale per block; float32 activations and accumulation "
        f"(accuracy level unset); convolutions and Gemms as MatMul (tools/weight_quantize.py, onnxruntime {ort.__version__})",
        "bits": args.bits,
        "block_size": args.block_size,
        "max_abs_error": err_ref,
        "max_abs_error_float32": err_ref32,
        "max_abs_error_vs_float32": [float(v) for v in per_dim],
        "draws": args.draws,
    }
    tmp_spec = spec_path.with_suffix(".json.tmp")
    tmp_spec.write_text(json.dumps(spec, indent=1) + "\n")
    os.replace(tmp_spec, spec_path)
    print(f"wrote {final} ({q_bytes / 1e6:.2f} MB; float32 graph {f32_path.stat().st_size / 1e6:.2f} MB) "
          f"and reduced.{name} in {spec_path}")


if __name__ == "__main__":
    main()
