#!/usr/bin/env python3
"""Export an iDP3 policy into an r2rgen model directory.

    python3 tools/idp3_export.py --checkpoint latest.ckpt --out models/my_task
    python3 tools/idp3_export.py --tiny ur5e --out models/tiny_ur5e
    python3 tools/idp3_export.py --tiny dual_piper --out models/tiny_dual_piper
    python3 tools/idp3_export.py --random-default --out /tmp/idp3_default

Needs PyTorch, onnx and onnxruntime (pip install torch onnx onnxruntime;
diffusers too if you want the reference computed with diffusers' own DDIM
scheduler). Neither CI nor deployment needs this tool: r2rgen only reads what
it writes.

A model directory holds
  policy.json     horizons, dims, DDIM schedule, normalizers, preprocessing
  encoder.onnx    one frame: point_cloud [1, N, 3], agent_pos [1, D_state]
                  (both already normalized) -> features [1, F] (F = 128 + 64)
  unet.onnx       sample [1, Tp, D_action], timestep int64 [1],
                  global_cond [1, To * F] -> x0 [1, Tp, D_action]
  reference.json  PyTorch's full prediction for stored inputs and initial
                  noise (raw point clouds and states of To frames, the
                  per-frame features, the sample after each DDIM step, the
                  unnormalized prediction and the returned chunk)

The network is written here from the published iDP3 architecture (the
multi-stage PointNet, the state MLP and the FiLM-conditioned 1-D UNet) with
parameter names that follow the official checkpoints' state dict
(`obs_encoder.extractor.*`, `obs_encoder.state_mlp.*`, `model.*`,
`normalizer.params_dict.*`), so `--checkpoint` loads a trained policy's
`state_dicts.ema_model` directly. Dims come from the weights' shapes; the
horizons and the scheduler from the checkpoint's `cfg` when it holds one,
else from the flags below. The encoder's concat->conv (local features ++
broadcast global max) is exported split, W_local * y + W_global * max(y) + b,
the form tract optimizes; it is the same function.
"""
import argparse
import json
import math
import pathlib
import sys
import tempfile

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

FORMAT = "r2rgen-idp3"
VERSION = 1

# the TorchScript-based exporter: torch >= 2.5 needs `dynamo=False` to pick it,
# torch 2.1 (the official iDP3 code's pin) has no such argument and uses it anyway
import inspect  # noqa: E402

LEGACY_EXPORTER = {"dynamo": False} if "dynamo" in inspect.signature(torch.onnx.export).parameters else {}


# ---------------------------------------------------------------- network


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish (parameters `block.0`, `block.1`)."""

    def __init__(self, cin, cout, k, groups=8):
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(cin, cout, k, padding=k // 2), nn.GroupNorm(groups, cout), nn.Mish()
        )

    def forward(self, x):
        return self.block(x)


class LastAxis(nn.Module):
    """[B, C] -> [B, C, 1] (no parameters; keeps `cond_encoder.1` the Linear)."""

    def forward(self, x):
        return x.unsqueeze(-1)


class ResBlock(nn.Module):
    """Residual block with FiLM: scale * conv(x) + bias, scale and bias from the condition."""

    def __init__(self, cin, cout, cond_dim, k, groups):
        super().__init__()
        self.blocks = nn.ModuleList([Conv1dBlock(cin, cout, k, groups), Conv1dBlock(cout, cout, k, groups)])
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout), LastAxis())
        self.residual_conv = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()
        self.cout = cout

    def forward(self, x, cond):
        out = self.blocks[0](x)
        film = self.cond_encoder(cond)
        out = film[:, : self.cout] * out + film[:, self.cout :]
        out = self.blocks[1](out)
        return out + self.residual_conv(x)


class Down(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.conv = nn.Conv1d(dim, dim, 3, 2, 1)

    def forward(self, x):
        return self.conv(x)


class Up(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.conv = nn.ConvTranspose1d(dim, dim, 4, 2, 1)

    def forward(self, x):
        return self.conv(x)


class StepEmbedding(nn.Module):
    """Sinusoidal embedding of the diffusion timestep: sin and cos halves."""

    def __init__(self, dim):
        super().__init__()
        self.dim = dim

    def forward(self, t):
        half = self.dim // 2
        freq = torch.exp(torch.arange(half, dtype=torch.float32) * -(math.log(10000.0) / (half - 1)))
        arg = t.to(torch.float32)[:, None] * freq[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class Unet(nn.Module):
    """iDP3's conditional 1-D UNet (FiLM in every block, down/mid/up conditioned)."""

    def __init__(self, action_dim, global_cond_dim, dsed, down_dims, k, groups):
        super().__init__()
        dims = [action_dim] + list(down_dims)
        in_out = list(zip(dims[:-1], dims[1:]))
        cond = dsed + global_cond_dim
        self.diffusion_step_encoder = nn.Sequential(
            StepEmbedding(dsed), nn.Linear(dsed, 4 * dsed), nn.Mish(), nn.Linear(4 * dsed, dsed)
        )
        mid = dims[-1]
        self.mid_modules = nn.ModuleList([ResBlock(mid, mid, cond, k, groups), ResBlock(mid, mid, cond, k, groups)])
        self.down_modules = nn.ModuleList()
        for i, (a, b) in enumerate(in_out):
            last = i >= len(in_out) - 1
            self.down_modules.append(
                nn.ModuleList(
                    [ResBlock(a, b, cond, k, groups), ResBlock(b, b, cond, k, groups), nn.Identity() if last else Down(b)]
                )
            )
        # as in the official code, every up stage upsamples (16 -> 8 -> 4 -> 8 -> 16)
        self.up_modules = nn.ModuleList()
        for a, b in reversed(in_out[1:]):
            self.up_modules.append(
                nn.ModuleList([ResBlock(2 * b, a, cond, k, groups), ResBlock(a, a, cond, k, groups), Up(a)])
            )
        self.final_conv = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], k), nn.Conv1d(down_dims[0], action_dim, 1))

    def forward(self, sample, timestep, global_cond):
        x = sample.transpose(1, 2)
        feature = torch.cat([self.diffusion_step_encoder(timestep), global_cond], dim=-1)
        skips = []
        for block, block2, down in self.down_modules:
            x = block2(block(x, feature), feature)
            skips.append(x)
            x = down(x)
        for block in self.mid_modules:
            x = block(x, feature)
        for block, block2, up in self.up_modules:
            x = torch.cat([x, skips.pop()], dim=1)
            x = up(block2(block(x, feature), feature))
        return self.final_conv(x).transpose(1, 2)


class PointNet(nn.Module):
    """The multi-stage PointNet: stages of local conv, global max, conv on local ++ global."""

    def __init__(self, h=128, out=128, stages=4):
        super().__init__()
        self.act = nn.ReLU()
        self.conv_in = nn.Conv1d(3, h, 1)
        self.layers = nn.ModuleList([nn.Conv1d(h, h, 1) for _ in range(stages)])
        self.global_layers = nn.ModuleList([nn.Conv1d(2 * h, h, 1) for _ in range(stages)])
        self.conv_out = nn.Conv1d(h * stages, out, 1)
        self.h = h

    def forward(self, points):
        y = self.act(self.conv_in(points.transpose(1, 2)))
        feats = []
        for local, glob in zip(self.layers, self.global_layers):
            y = self.act(local(y))
            y = self.act(glob(torch.cat([y, y.amax(-1, keepdim=True).expand_as(y)], dim=1)))
            feats.append(y)
        return self.conv_out(torch.cat(feats, dim=1)).amax(-1)

    def forward_split(self, points):
        """The same function with the concat->conv split (what is exported)."""
        h = self.h
        y = self.act(self.conv_in(points.transpose(1, 2)))
        feats = []
        for local, glob in zip(self.layers, self.global_layers):
            y = self.act(local(y))
            w = glob.weight
            y = self.act(F.conv1d(y, w[:, :h]) + F.conv1d(y.amax(-1, keepdim=True), w[:, h:], glob.bias))
            feats.append(y)
        return self.conv_out(torch.cat(feats, dim=1)).amax(-1)


class ObsEncoder(nn.Module):
    def __init__(self, state_dim, h=128, out=128, stages=4, state_hidden=64, state_out=64):
        super().__init__()
        self.extractor = PointNet(h, out, stages)
        self.state_mlp = nn.Sequential(nn.Linear(state_dim, state_hidden), nn.ReLU(), nn.Linear(state_hidden, state_out))

    def forward(self, points, state):
        return torch.cat([self.extractor(points), self.state_mlp(state)], dim=-1)


class EncoderGraph(nn.Module):
    def __init__(self, enc):
        super().__init__()
        self.enc = enc

    def forward(self, point_cloud, agent_pos):
        return torch.cat([self.enc.extractor.forward_split(point_cloud), self.enc.state_mlp(agent_pos)], dim=-1)


class Policy(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.obs_encoder = ObsEncoder(cfg["state_dim"], cfg["pointnet_hidden"], cfg["pointnet_out"], cfg["pointnet_stages"])
        self.model = Unet(
            cfg["action_dim"],
            cfg["n_obs_steps"] * cfg["feature_dim"],
            cfg["diffusion_step_embed_dim"],
            cfg["down_dims"],
            cfg["kernel_size"],
            cfg["n_groups"],
        )


# ---------------------------------------------------------------- schedule


def squaredcos_cap_v2(n):
    def bar(t):
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = np.array([min(1 - bar((i + 1) / n) / bar(i / n), 0.999) for i in range(n)], dtype=np.float64)
    return np.cumprod(1.0 - betas)


def installed_diffusers_direction():
    """The `sample` step's noise direction of the installed diffusers:
    `model_output` up to 0.11.x (it used the model output itself), `epsilon`
    from 0.12 (eps derived from the unclipped x0); None when not installed."""
    try:
        import diffusers
    except ImportError:
        return None
    major, minor = (int(v) for v in diffusers.__version__.split(".")[:2])
    return "model_output" if (major, minor) < (0, 12) else "epsilon"


def ddim_reference(unet, noise, cond, sch):
    """The sampling loop, with diffusers' DDIMScheduler when installed and of
    the recorded direction (`sch["sample_direction"]`), else by hand."""
    try:
        if installed_diffusers_direction() != sch["sample_direction"]:
            raise ImportError
        from diffusers import DDIMScheduler

        s = DDIMScheduler(
            num_train_timesteps=sch["num_train_timesteps"],
            beta_schedule="squaredcos_cap_v2",
            clip_sample=sch["clip_sample"],
            set_alpha_to_one=True,
            steps_offset=0,
            prediction_type=sch["prediction_type"],
        )
        s.set_timesteps(sch["num_inference_steps"])
        timesteps = [int(t) for t in s.timesteps]
        x = noise.clone()
        trace = []
        for t in timesteps:
            out = unet(x, torch.tensor([t], dtype=torch.int64), cond)
            x = s.step(out, t, x, eta=0.0).prev_sample
            trace.append(x.reshape(-1).tolist())
        import diffusers

        return x, trace, f"diffusers {diffusers.__version__} DDIMScheduler", timesteps
    except ImportError:
        pass
    acp = np.array(sch["alphas_cumprod"])
    ratio = sch["num_train_timesteps"] // sch["num_inference_steps"]
    x = noise.clone().double()
    trace = []
    for t in sch["timesteps"]:
        out = unet(x.float(), torch.tensor([t], dtype=torch.int64), cond).double()
        a, ap = acp[t], (acp[t - ratio] if t - ratio >= 0 else 1.0)
        x0 = out if sch["prediction_type"] == "sample" else (x - math.sqrt(1 - a) * out) / math.sqrt(a)
        if sch["prediction_type"] != "sample":
            eps = out
        elif sch["sample_direction"] == "model_output":
            eps = out  # diffusers <= 0.11.1
        else:
            eps = (x - math.sqrt(a) * x0) / math.sqrt(1 - a)
        if sch["clip_sample"]:
            x0 = x0.clamp(-1, 1)
        x = (math.sqrt(ap) * x0 + math.sqrt(1 - ap) * eps).float()
        trace.append(x.reshape(-1).tolist())
    return x, trace, f"tools/idp3_export.py DDIM ({sch['sample_direction']} direction)", sch["timesteps"]


# ---------------------------------------------------------------- checkpoints


def load_checkpoint(path):
    """The EMA policy state dict and the config (a dict, or None) of an iDP3 checkpoint."""
    try:
        import dill  # the official workspace pickles with dill

        payload = torch.load(path, map_location="cpu", pickle_module=dill, weights_only=False)
    except ImportError:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    dicts = payload.get("state_dicts", {})
    sd = dicts.get("ema_model") or dicts.get("model")
    if sd is None:
        sys.exit(f"{path}: no state_dicts.ema_model (or .model): not an iDP3 workspace checkpoint")
    cfg = payload.get("cfg")
    if cfg is not None and not isinstance(cfg, dict):
        try:
            from omegaconf import OmegaConf

            cfg = OmegaConf.to_container(cfg, resolve=True)
        except Exception:  # noqa: BLE001 - a config we cannot read falls back to the flags
            cfg = None
    return sd, cfg


def config_from_state_dict(sd, cfg, args):
    """Dims from weight shapes, horizons and scheduler from cfg.policy or the flags."""

    def need(key):
        if key not in sd:
            sys.exit(f"checkpoint: missing parameter {key}")
        return sd[key]

    pol = (cfg or {}).get("policy", {}) if isinstance(cfg, dict) else {}
    nsch = pol.get("noise_scheduler", {}) or {}
    down, i = [], 0
    while f"model.down_modules.{i}.0.blocks.0.block.0.weight" in sd:
        down.append(int(sd[f"model.down_modules.{i}.0.blocks.0.block.0.weight"].shape[0]))
        i += 1
    if not down:
        sys.exit("checkpoint: no model.down_modules.*: not an iDP3 ConditionalUnet1D")
    dsed = int(need("model.diffusion_step_encoder.3.weight").shape[0])
    cond_in = int(need("model.mid_modules.0.cond_encoder.1.weight").shape[1])
    out = int(need("obs_encoder.extractor.conv_out.weight").shape[0])
    state_out = int(need("obs_encoder.state_mlp.2.weight").shape[0])
    feature = out + state_out
    if (cond_in - dsed) % feature:
        sys.exit(f"checkpoint: global condition {cond_in - dsed} is not a multiple of the per-frame features {feature}")
    stages = 0
    while f"obs_encoder.extractor.layers.{stages}.weight" in sd:
        stages += 1
    c = {
        "state_dim": int(need("obs_encoder.state_mlp.0.weight").shape[1]),
        "action_dim": int(need("model.final_conv.1.weight").shape[0]),
        "pointnet_hidden": int(need("obs_encoder.extractor.conv_in.weight").shape[0]),
        "pointnet_out": out,
        "pointnet_stages": stages,
        "feature_dim": feature,
        "n_obs_steps": (cond_in - dsed) // feature,
        "diffusion_step_embed_dim": dsed,
        "down_dims": down,
        "kernel_size": int(need("model.final_conv.0.block.0.weight").shape[2]),
        "n_groups": int(pol.get("n_groups", args.n_groups)),
        "horizon": int(pol.get("horizon", args.horizon)),
        "n_action_steps": int(pol.get("n_action_steps", args.n_action_steps)),
        "num_points": int((pol.get("pointcloud_encoder_cfg") or {}).get("num_points", args.num_points)),
        "scheduler": {
            "num_train_timesteps": int(nsch.get("num_train_timesteps", args.train_steps)),
            "num_inference_steps": int(pol.get("num_inference_steps", args.inference_steps)),
            "prediction_type": str(nsch.get("prediction_type", "sample")),
            "clip_sample": bool(nsch.get("clip_sample", True)),
            "beta_schedule": str(nsch.get("beta_schedule", "squaredcos_cap_v2")),
        },
    }
    if c["scheduler"]["beta_schedule"] != "squaredcos_cap_v2":
        sys.exit(f"checkpoint: beta schedule {c['scheduler']['beta_schedule']}: only squaredcos_cap_v2 is exported")
    return c


def normalizer_of(sd, key, dim):
    s = sd.get(f"normalizer.params_dict.{key}.scale")
    o = sd.get(f"normalizer.params_dict.{key}.offset")
    if s is None or o is None:
        return {"scale": [1.0] * dim, "offset": [0.0] * dim}
    s, o = s.reshape(-1), o.reshape(-1)
    # the official workspace's identity normalizers have shape (1,): broadcast as PyTorch does
    if s.numel() == 1 and o.numel() == 1:
        s, o = s.expand(dim), o.expand(dim)
    # the point-cloud normalizer is fitted on the dataset's (N, 6) rows
    # (xyz + rgb); the encoder reads xyz only (use_pc_color false), so the
    # first three entries are the ones that apply
    if key == "point_cloud" and s.numel() == o.numel() == 6 and dim == 3:
        s, o = s[:3], o[:3]
    if s.numel() != dim or o.numel() != dim:
        sys.exit(f"normalizer {key}: {s.numel()} scales / {o.numel()} offsets for dimension {dim}")
    return {"scale": [float(v) for v in s], "offset": [float(v) for v in o]}


def limits(lo, hi):
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    rng = hi - lo
    scale = np.where(rng < 1e-4, 1.0, 2.0 / np.maximum(rng, 1e-12))
    offset = np.where(rng < 1e-4, -lo, -1.0 - scale * lo)
    return scale.astype(np.float32), offset.astype(np.float32)


# ---------------------------------------------------------------- tiny / default


TINY = {
    # state/action: per arm x, y, z (m), rotation vector about the home TCP
    # orientation (rad), gripper width (m): r2rgen's generation layout
    "ur5e": {"arms": 1, "width": 0.11},
    "dual_piper": {"arms": 2, "width": 0.08},
}


def synthetic_checkpoint(args, rig):
    """A random-init policy in the official state-dict layout with a limits normalizer."""
    arms = TINY[rig]["arms"] if rig else 1
    dim = 7 * arms
    cfg = {
        "state_dim": dim,
        "action_dim": dim,
        "pointnet_hidden": 128,
        "pointnet_out": 128,
        "pointnet_stages": 4,
        "feature_dim": 192,
        "n_obs_steps": 2,
        "diffusion_step_embed_dim": 64 if rig else 128,
        "down_dims": [16, 32, 64] if rig else [256, 512, 1024],
        "kernel_size": 5,
        "n_groups": 8,
    }
    torch.manual_seed(args.seed)
    policy = Policy(cfg)
    sd = {k: v.detach().clone() for k, v in policy.state_dict().items()}
    lo = np.tile([0.2, -0.4, 0.0, -1.2, -1.2, -1.2, 0.0], arms)
    hi = np.tile([0.8, 0.4, 0.5, 1.2, 1.2, 1.2, TINY[rig]["width"] if rig else 0.11], arms)
    for key in ("action", "agent_pos"):
        s, o = limits(lo, hi)
        sd[f"normalizer.params_dict.{key}.scale"] = torch.from_numpy(s)
        sd[f"normalizer.params_dict.{key}.offset"] = torch.from_numpy(o)
    sd["normalizer.params_dict.point_cloud.scale"] = torch.ones(6)
    sd["normalizer.params_dict.point_cloud.offset"] = torch.zeros(6)
    return sd


# ---------------------------------------------------------------- export


def export(sd, c, out, args, label):
    out.mkdir(parents=True, exist_ok=True)
    policy = Policy(c)
    missing, unexpected = policy.load_state_dict(
        {k: v for k, v in sd.items() if not k.startswith("normalizer.")}, strict=False
    )
    if missing:
        sys.exit(f"checkpoint: parameters missing: {missing[:5]}")
    extra = [k for k in unexpected if not k.startswith("mask_generator")]
    if extra:
        print(f"warning: parameters not used: {extra[:5]}", file=sys.stderr)
    policy.eval()
    n, d_s, d_a = c["num_points"], c["state_dim"], c["action_dim"]
    to, tp, ta = c["n_obs_steps"], c["horizon"], c["n_action_steps"]
    sch = dict(c["scheduler"])
    acp = squaredcos_cap_v2(sch["num_train_timesteps"])
    ratio = sch["num_train_timesteps"] // sch["num_inference_steps"]
    sch["alphas_cumprod"] = acp.tolist()
    sch["timesteps"] = [k * ratio for k in reversed(range(sch["num_inference_steps"]))]
    sch["final_alpha_cumprod"] = 1.0
    sch["clip_sample_range"] = 1.0
    sch["eta"] = 0.0
    if args.sample_direction == "auto":
        sch["sample_direction"] = installed_diffusers_direction() or "epsilon"
    else:
        sch["sample_direction"] = args.sample_direction
    norm = {
        "action": normalizer_of(sd, "action", d_a),
        "agent_pos": normalizer_of(sd, "agent_pos", d_s),
        "point_cloud": normalizer_of(sd, "point_cloud", 3),
    }
    enc_graph = EncoderGraph(policy.obs_encoder).eval()
    with torch.no_grad():
        pc = torch.zeros(1, n, 3)
        st = torch.zeros(1, d_s)
        torch.onnx.export(
            enc_graph, (pc, st), str(out / "encoder.onnx"), opset_version=17,
            input_names=["point_cloud", "agent_pos"], output_names=["features"], **LEGACY_EXPORTER,
        )
        sample = torch.zeros(1, tp, d_a)
        step = torch.zeros(1, dtype=torch.int64)
        cond = torch.zeros(1, to * c["feature_dim"])
        torch.onnx.export(
            policy.model, (sample, step, cond), str(out / "unet.onnx"), opset_version=17,
            input_names=["sample", "timestep", "global_cond"], output_names=["x0"], **LEGACY_EXPORTER,
        )
    params = sum(p.numel() for p in policy.parameters())
    spec = {
        "format": FORMAT,
        "version": VERSION,
        "source": label,
        "parameters": params,
        "n_obs_steps": to,
        "horizon": tp,
        "n_action_steps": ta,
        "state_dim": d_s,
        "action_dim": d_a,
        "num_points": n,
        "point_dim": 3,
        "feature_dim": c["feature_dim"],
        "encoder": "encoder.onnx",
        "unet": "unet.onnx",
        "scheduler": sch,
        "normalizer": norm,
        "preprocess": {"near_m": args.near, "far_m": args.far, "voxel_m": 0.005,
                       "num_points": args.preprocess_points or n},
    }
    if args.rotation:
        spec["rotation"] = args.rotation
    # reference: raw inputs through PyTorch eager (unsplit encoder), DDIM, unnormalize
    g = torch.Generator().manual_seed(args.seed + 1)
    lo = np.array(norm["agent_pos"]["offset"])
    sc = np.array(norm["agent_pos"]["scale"])
    # raw states inside the normalizer's range: normalized uniform in [-0.9, 0.9]
    nstate = torch.rand(to, d_s, generator=g) * 1.8 - 0.9
    state = ((nstate.double().numpy() - lo) / sc).astype(np.float32)
    xy = torch.rand(to, n, 2, generator=g) * 0.8 - 0.4
    z = torch.rand(to, n, 1, generator=g) * 1.0 + 0.55
    points = torch.cat([xy, z], dim=-1)
    noise = torch.randn(1, tp, d_a, generator=g)
    with torch.no_grad():
        pcn = points * torch.tensor(norm["point_cloud"]["scale"]) + torch.tensor(norm["point_cloud"]["offset"])
        stn = torch.from_numpy(state) * torch.tensor(norm["agent_pos"]["scale"]) + torch.tensor(norm["agent_pos"]["offset"])
        feats = policy.obs_encoder(pcn, stn)  # [To, F]
        split = enc_graph(pcn, stn)
        cond = feats.reshape(1, -1)
        x, trace, sampler, ts = ddim_reference(policy.model, noise, cond, sch)
        if ts != sch["timesteps"]:
            sys.exit(f"sampler timesteps {ts} differ from the exported {sch['timesteps']}")
        pred = (x[0] - torch.tensor(norm["action"]["offset"])) / torch.tensor(norm["action"]["scale"])
    ref = {
        "sampler": sampler,
        "torch": torch.__version__,
        "points": points.reshape(-1).tolist(),
        "state": state.reshape(-1).tolist(),
        "noise": noise.reshape(-1).tolist(),
        "features": feats.reshape(-1).tolist(),
        "after_each_step": trace,
        "action_pred": pred.reshape(-1).tolist(),
        "action": pred[to - 1 : to - 1 + ta].reshape(-1).tolist(),
    }
    (out / "reference.json").write_text(json.dumps(ref) + "\n")
    print(f"{label}: {params / 1e6:.3f} M parameters; split vs unsplit encoder max |diff| "
          f"{(split - feats).abs().max().item():.2e}; sampler: {sampler}")
    err = check_with_onnxruntime(out, spec, ref, feats, spec["unet"])
    (out / "policy.json").write_text(json.dumps(spec, indent=1) + "\n")
    if err is not None and err > 1e-3:
        sys.exit(f"the exported graphs differ from PyTorch by {err:.2e} (more than 1e-3): the export is not usable")
    if args.int8:
        # weight-only 8-bit blocks (float32 activations: the same answer on every CPU)
        import subprocess

        tool = pathlib.Path(__file__).with_name("weight_quantize.py")
        r = subprocess.run([sys.executable, str(tool), str(out), "--bits", "8"])
        if r.returncode != 0:
            sys.exit("weight_quantize.py failed: no int8 UNet")


def check_with_onnxruntime(out, spec, ref, feats, unet_file):
    """The full prediction through onnxruntime; returns its max |error| against PyTorch."""
    try:
        import onnxruntime as ort
    except ImportError:
        print("onnxruntime not installed: graphs not checked", file=sys.stderr)
        return None
    enc = ort.InferenceSession(str(out / "encoder.onnx"), providers=["CPUExecutionProvider"])
    unet = ort.InferenceSession(str(out / unet_file), providers=["CPUExecutionProvider"])
    to, n, ds = spec["n_obs_steps"], spec["num_points"], spec["state_dim"]
    pts = np.array(ref["points"], np.float32).reshape(to, n, 3)
    st = np.array(ref["state"], np.float32).reshape(to, ds)
    nm = spec["normalizer"]
    f = []
    for k in range(to):
        p = pts[k : k + 1] * np.array(nm["point_cloud"]["scale"], np.float32) + np.array(nm["point_cloud"]["offset"], np.float32)
        s = st[k : k + 1] * np.array(nm["agent_pos"]["scale"], np.float32) + np.array(nm["agent_pos"]["offset"], np.float32)
        f.append(enc.run(None, {"point_cloud": p, "agent_pos": s})[0])
    cond = np.concatenate(f, axis=-1)
    sch = spec["scheduler"]
    acp, ratio = sch["alphas_cumprod"], sch["num_train_timesteps"] // sch["num_inference_steps"]
    x = np.array(ref["noise"], np.float32).reshape(1, spec["horizon"], spec["action_dim"])
    for t in sch["timesteps"]:
        o = unet.run(None, {"sample": x, "timestep": np.array([t], np.int64), "global_cond": cond})[0].astype(np.float64)
        a, ap = acp[t], (acp[t - ratio] if t >= ratio else 1.0)
        eps = o if sch.get("sample_direction") == "model_output" else (x - math.sqrt(a) * o) / math.sqrt(1 - a)
        x = (math.sqrt(ap) * np.clip(o, -1, 1) + math.sqrt(1 - ap) * eps).astype(np.float32)
    pred = (x[0] - np.array(nm["action"]["offset"])) / np.array(nm["action"]["scale"])
    d_f = np.abs(cond.reshape(-1) - feats.numpy().reshape(-1)).max()
    d_a = np.abs(pred.reshape(-1) - np.array(ref["action_pred"])).max()
    print(f"onnxruntime {ort.__version__}, {unet_file}: features max |diff| {d_f:.2e}, "
          f"full prediction max |diff| {d_a:.2e}")
    return float(d_a)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", type=pathlib.Path, help="an iDP3 workspace checkpoint (.ckpt)")
    src.add_argument("--tiny", choices=sorted(TINY), help="small random-init iDP3 (down dims 16/32/64, step embedding 64) for a rig")
    src.add_argument("--random-default", action="store_true", help="random-init default config (68.5 M parameters)")
    ap.add_argument("--out", type=pathlib.Path, required=True, help="model directory to write")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--int8", action="store_true",
                    help="also write unet_int8.onnx (weight-only 8-bit blocks, tools/weight_quantize.py; "
                    "r2rgen policy --precision int8)")
    ap.add_argument("--sample-direction", choices=["auto", "epsilon", "model_output"], default="auto",
                    help="DDIM noise direction for prediction_type sample: epsilon (diffusers >= 0.12) or "
                    "model_output (diffusers <= 0.11.1, as the official iDP3 README pins); auto: the installed "
                    "diffusers' (epsilon without diffusers)")
    ap.add_argument("--horizon", type=int, default=16, help="prediction horizon Tp when the checkpoint has no cfg")
    ap.add_argument("--n-action-steps", type=int, default=8, help="Ta when the checkpoint has no cfg")
    ap.add_argument("--num-points", type=int, default=4096, help="points the encoder takes (the checkpoint's cfg wins)")
    ap.add_argument("--preprocess-points", type=int,
                    help="points per frame the live path delivers (the camera profile's [processing] points, the "
                    "dataset's N); more than the encoder's: r2rgen takes a uniform random subset, as iDP3's encoder "
                    "does (default: the encoder's)")
    ap.add_argument("--n-groups", type=int, default=8)
    ap.add_argument("--train-steps", type=int, default=50)
    ap.add_argument("--inference-steps", type=int, default=10)
    ap.add_argument("--rotation", choices=["rotvec_home", "rot6d", "quat"],
                    help="the rotation representation of the rows it was trained on (the dataset's report.json "
                    "rotation); written to policy.json, where deploy reads it (unset: deploy infers it from the row width)")
    ap.add_argument("--dataset", type=pathlib.Path,
                    help="the training dataset (.zarr) whose report.json gives --rotation")
    ap.add_argument("--near", type=float, default=0.5, help="live preprocessing near crop (m); femto_bolt_nfov: 0.5")
    ap.add_argument("--far", type=float, default=2.0, help="live preprocessing far crop (m); femto_bolt_nfov: 2.0")
    args = ap.parse_args()
    if args.dataset:
        try:
            rot = json.loads((args.dataset / "report.json").read_text())["rotation"]
        except (OSError, KeyError, ValueError) as e:
            sys.exit(f"{args.dataset}/report.json: no rotation ({e})")
        if args.rotation and args.rotation != rot:
            sys.exit(f"--rotation {args.rotation}, but {args.dataset} was written with {rot}")
        args.rotation = rot
    if args.checkpoint:
        sd, cfg = load_checkpoint(args.checkpoint)
        label = f"checkpoint {args.checkpoint.name}"
    else:
        rig = args.tiny
        sd = synthetic_checkpoint(args, rig)
        label = f"tiny random-init iDP3 for {rig} (seed {args.seed})" if rig else f"random-init default iDP3 (seed {args.seed})"
        # go through the checkpoint loader, as a trained policy would
        with tempfile.TemporaryDirectory() as tmp:
            path = pathlib.Path(tmp) / "synthetic.ckpt"
            torch.save({"state_dicts": {"ema_model": sd}, "cfg": None}, path)
            sd, cfg = load_checkpoint(path)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    export(sd, config_from_state_dict(sd, cfg, args), args.out, args, label)


if __name__ == "__main__":
    main()
