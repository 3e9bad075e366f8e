#!/usr/bin/env python3
"""Train the official iDP3 code on an r2rgen dataset and export the model.

    python3 tools/train_idp3.py --idp3 ~/Improved-3D-Diffusion-Policy \\
        --dataset generated/place_bottle_seed0.zarr --preset cpu --out models/my_task

The network, its loss, the dataset class (sequence sampler, padding, the
random point subsampling), the normalizer, EMA and the learning-rate
schedule are the official code's, imported from the checkout `--idp3`
points at (tested at commit PINNED_COMMIT below; another commit is used with
a warning). Nothing of it is copied here. This file only

  1. writes the task config from the dataset's own metadata (the shape_meta
     `r2rgen inspect` prints: point_cloud [N, 6], agent_pos and action the
     row width of the dataset's state/action, rotation from report.json),
  2. takes the training hyperparameters from a preset (`paper`: the R2RGen
     paper's To = 2, Tp = 16, Ta = 8, batch 64, Adam 1e-4, weight decay
     1e-6, iDP3's default network; `cpu`: what trains on 2 cores in well
     under an hour, see PRESETS),
  3. runs the training loop with a held-out validation split of whole
     episodes (the official workspace validates on the training batches
     and needs wandb; the paper picks the checkpoint with the lowest
     validation loss), saving the best and the last checkpoint in the
     official workspace's checkpoint format,
  4. exports the best checkpoint with tools/idp3_export.py into a model
     directory `r2rgen deploy --policy` and `r2rgen eval policy` take, and
     records the training's provenance in its policy.json (`training`).

The validation loss is the official `compute_loss` (the diffusion loss) of
the EMA model on the held-out episodes, with the noise and timesteps drawn
from one fixed seed at every evaluation, so two evaluations differ only by
the weights. It is resumable: rerunning the same command continues from
WORK/checkpoints/latest.ckpt.

Install (Python 3.8, as the official code pins; CPU is enough):

    python3.8 -m venv ~/idp3env
    ~/idp3env/bin/pip install -r tools/requirements-train.txt
    git clone https://github.com/YanjieZe/Improved-3D-Diffusion-Policy ~/Improved-3D-Diffusion-Policy
    git -C ~/Improved-3D-Diffusion-Policy checkout PINNED_COMMIT
"""
import argparse
import copy
import json
import math
import os
import pathlib
import random
import shutil
import subprocess
import sys
import time

PINNED_COMMIT = "f5b27faabbb8952672dd3d6a21d0ba762d5dfabb"

# Every preset sets the same keys; a flag given on the command line wins.
PRESETS = {
    # The R2RGen paper's training (Table 1's setting): iDP3's default
    # network (68.5 M parameters, 4096 points), To 2, Tp 16, Ta 8, batch 64,
    # AdamW lr 1e-4 weight decay 1e-6, 6,000 epochs, one GPU.
    "paper": {
        "num_points": 4096,
        "down_dims": [256, 512, 1024],
        "diffusion_step_embed_dim": 128,
        "batch_size": 64,
        "epochs": 6000,
        "max_steps": None,
        "lr": 1.0e-4,
        "weight_decay": 1.0e-6,
        "lr_warmup_steps": 500,
        "val_every_steps": 2000,
        "device": "cuda:0",
    },
    # Trainable on 2 CPU cores: the official PointNet (its width is fixed
    # in the official code) on 512 of the frame's points (the official
    # encoder's own uniform subsampling, as at deployment), a 5.5 M-parameter
    # UNet, batch 32, 3,000 steps (0.76 s a step measured here; see
    # docs/results.md).
    "cpu": {
        "num_points": 512,
        "down_dims": [64, 128, 256],
        "diffusion_step_embed_dim": 64,
        "batch_size": 32,
        "epochs": 100000,
        "max_steps": 1200,
        "lr": 3.0e-4,
        "weight_decay": 1.0e-6,
        "lr_warmup_steps": 200,
        "val_every_steps": 250,
        "device": "cpu",
    },
}


def fail(msg):
    """One line on stderr, exit 2 (a user error: a path, a flag, a dataset)."""
    print(f"train_idp3: {msg}", file=sys.stderr)
    sys.exit(2)


def find_package(idp3):
    """The directory holding `diffusion_policy_3d` inside a checkout (its
    top, or its Improved-3D-Diffusion-Policy/ folder)."""
    for d in (idp3 / "Improved-3D-Diffusion-Policy", idp3):
        if (d / "diffusion_policy_3d" / "policy" / "diffusion_pointcloud_policy.py").is_file():
            return d
    fail(f"{idp3}: not a checkout of the official iDP3 code (no diffusion_policy_3d/ in it or in "
         "its Improved-3D-Diffusion-Policy/)")


def checkout_commit(idp3):
    try:
        r = subprocess.run(["git", "-C", str(idp3), "rev-parse", "HEAD"], capture_output=True, text=True)
        return r.stdout.strip() or None if r.returncode == 0 else None
    except OSError:
        return None


def dataset_meta(path):
    """shape_meta, rotation and the report of an r2rgen dataset (what
    `r2rgen inspect` prints), read from the zarr's own metadata."""
    if not path.is_dir():
        fail(f"{path}: no such dataset directory")
    arrays = {}
    for name in ("data/point_cloud", "data/state", "data/action", "meta/episode_ends"):
        f = path / name / ".zarray"
        try:
            arrays[name] = json.loads(f.read_text())
        except (OSError, ValueError) as e:
            fail(f"{f}: not a readable zarr v2 array ({e})")
    pc, st, ac = (arrays[k]["shape"] for k in ("data/point_cloud", "data/state", "data/action"))
    if len(pc) != 3 or pc[2] != 6:
        fail(f"{path}/data/point_cloud: shape {pc}, expected (T, N, 6)")
    if len(st) != 2 or len(ac) != 2 or st[0] != pc[0] or ac[0] != pc[0]:
        fail(f"{path}: state {st} / action {ac} do not match the point clouds' {pc[0]} frames")
    report = None
    try:
        report = json.loads((path / "report.json").read_text())
    except (OSError, ValueError):
        pass
    episodes = arrays["meta/episode_ends"]["shape"][0]
    return {
        "shape_meta": {
            "obs": {
                "point_cloud": {"shape": [pc[1], 6], "type": "point_cloud"},
                "agent_pos": {"shape": [st[1]], "type": "low_dim"},
            },
            "action": {"shape": [ac[1]]},
        },
        "frames": pc[0],
        "episodes": episodes,
        "report": report,
    }


def build_cfg(OmegaConf, pkg, meta, args, p):
    """The official idp3.yaml with our task and the preset's values."""
    base = OmegaConf.load(pkg / "diffusion_policy_3d" / "config" / "idp3.yaml")
    for k in ("defaults", "hydra", "multi_run"):
        base.pop(k, None)
    task = {
        "name": args.name,
        "shape_meta": meta["shape_meta"],
        "dataset": {
            "_target_": "diffusion_policy_3d.dataset.gr1_dex_dataset_3d.GR1DexDataset3D",
            "zarr_path": str(args.dataset.resolve()),
            "horizon": "${horizon}",
            "pad_before": "${eval:'${n_obs_steps}-1'}",
            "pad_after": "${eval:'${n_action_steps}-1'}",
            "seed": args.seed,
            "val_ratio": args.val_ratio,
            "max_train_episodes": None,
            "num_points": "${policy.pointcloud_encoder_cfg.num_points}",
        },
    }
    over = {
        "task": task,
        "task_name": args.name,
        "shape_meta": meta["shape_meta"],
        "exp_name": args.name,
        "n_obs_steps": 2,
        "horizon": 16,
        "n_action_steps": 8,
        "policy": {
            "down_dims": p["down_dims"],
            "diffusion_step_embed_dim": p["diffusion_step_embed_dim"],
            "pointcloud_encoder_cfg": {"num_points": p["num_points"]},
        },
        "dataloader": {"batch_size": p["batch_size"], "num_workers": args.workers, "pin_memory": False,
                       "persistent_workers": False, "shuffle": True},
        "val_dataloader": {"batch_size": p["batch_size"], "num_workers": args.workers, "pin_memory": False,
                           "persistent_workers": False, "shuffle": False},
        "optimizer": {"lr": p["lr"], "weight_decay": p["weight_decay"]},
        "training": {"device": p["device"], "seed": args.seed, "num_epochs": p["epochs"],
                     "max_train_steps": None, "lr_warmup_steps": p["lr_warmup_steps"], "resume": True},
        "logging": {"mode": "disabled"},
        "checkpoint": {"save_ckpt": True},
    }
    cfg = OmegaConf.merge(base, OmegaConf.create(over))
    OmegaConf.resolve(cfg)
    return cfg


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--idp3", type=pathlib.Path, required=True, help="a checkout of the official iDP3 code")
    ap.add_argument("--dataset", type=pathlib.Path, required=True, help="an r2rgen dataset (.zarr)")
    ap.add_argument("--out", type=pathlib.Path, required=True, help="the model directory to write (refused if it exists)")
    ap.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    ap.add_argument("--work", type=pathlib.Path, help="checkpoints and the training log (default OUT.train/)")
    ap.add_argument("--name", default=None, help="task name in the config (default: the dataset's task)")
    ap.add_argument("--seed", type=int, default=0, help="the training seed (weights, batches, noise)")
    ap.add_argument("--val-ratio", type=float, default=0.1, help="share of episodes held out (at least one)")
    ap.add_argument("--workers", type=int, default=0, help="data loader processes (0: in the training process)")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: all cores)")
    ap.add_argument("--max-steps", type=int, help="stop after this many optimizer steps (preset's)")
    ap.add_argument("--epochs", type=int, help="epochs (preset's); training ends at whichever comes first")
    ap.add_argument("--batch-size", type=int)
    ap.add_argument("--num-points", type=int)
    ap.add_argument("--device", help="torch device (preset's: cpu or cuda:0)")
    ap.add_argument("--val-every-steps", type=int)
    ap.add_argument("--force", action="store_true", help="replace an existing OUT")
    ap.add_argument("--no-export", action="store_true", help="train only (the checkpoints stay in WORK)")
    args = ap.parse_args()

    p = dict(PRESETS[args.preset])
    for k in ("max_steps", "epochs", "batch_size", "num_points", "device", "val_every_steps"):
        v = getattr(args, k)
        if v is not None:
            p[k] = v
    if not 0.0 < args.val_ratio < 1.0:
        fail(f"--val-ratio {args.val_ratio}: need 0 < r < 1 (the best checkpoint is chosen on held-out episodes)")
    if args.out.exists() and not args.force and not args.no_export:
        fail(f"{args.out}: exists (--force replaces it)")
    meta = dataset_meta(args.dataset)
    report = meta["report"] or {}
    if args.name is None:
        args.name = report.get("task") or args.dataset.stem
    if meta["episodes"] < 2:
        fail(f"{args.dataset}: {meta['episodes']} episode(s); training holds one out for validation, so it needs 2 or more")
    work = args.work or args.out.with_name(args.out.name + ".train")
    (work / "checkpoints").mkdir(parents=True, exist_ok=True)

    pkg = find_package(args.idp3.expanduser())
    commit = checkout_commit(args.idp3.expanduser())
    if commit != PINNED_COMMIT:
        print(f"train_idp3: warning: {args.idp3} is at {commit or 'an unknown commit'}, tested at {PINNED_COMMIT}",
              file=sys.stderr)
    sys.path.insert(0, str(pkg))

    import numpy as np
    import torch
    import hydra
    from omegaconf import OmegaConf
    from torch.utils.data import DataLoader

    OmegaConf.register_new_resolver("eval", eval, replace=True)
    from diffusion_policy_3d.workspace.base_workspace import BaseWorkspace
    from diffusion_policy_3d.common.pytorch_util import dict_apply, optimizer_to
    from diffusion_policy_3d.model.common.lr_scheduler import get_scheduler

    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = build_cfg(OmegaConf, pkg, meta, args, p)
    OmegaConf.save(cfg, work / "config.yaml")

    class Run(BaseWorkspace):
        """The official workspace's checkpoint format (cfg, state_dicts of
        model, ema_model and optimizer; global_step and epoch pickled)."""
        include_keys = ("global_step", "epoch", "best_val", "best_step", "history", "train_seconds")

    seed = args.seed
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)
    run = Run(cfg, output_dir=str(work))
    run.model = hydra.utils.instantiate(cfg.policy)
    run.ema_model = copy.deepcopy(run.model)
    run.optimizer = hydra.utils.instantiate(cfg.optimizer, params=run.model.parameters())
    run.global_step, run.epoch = 0, 0
    run.best_val, run.best_step, run.history, run.train_seconds = math.inf, None, [], 0.0
    latest = work / "checkpoints" / "latest.ckpt"
    if latest.is_file():
        print(f"train_idp3: resuming from {latest}", file=sys.stderr)
        run.load_checkpoint(path=latest)

    dataset = hydra.utils.instantiate(cfg.task.dataset)
    val_dataset = dataset.get_validation_dataset()
    if len(dataset) == 0 or len(val_dataset) == 0:
        fail(f"{args.dataset}: {len(dataset)} training and {len(val_dataset)} validation samples")
    train_loader = DataLoader(dataset, **cfg.dataloader)
    val_loader = DataLoader(val_dataset, **cfg.val_dataloader)
    normalizer = dataset.get_normalizer()
    run.model.set_normalizer(normalizer)
    run.ema_model.set_normalizer(normalizer)
    steps_total = min(p["max_steps"] or math.inf, len(train_loader) * p["epochs"])
    lr_scheduler = get_scheduler(
        cfg.training.lr_scheduler, optimizer=run.optimizer, num_warmup_steps=cfg.training.lr_warmup_steps,
        num_training_steps=int(steps_total), last_epoch=run.global_step - 1,
    )
    ema = hydra.utils.instantiate(cfg.ema, model=run.ema_model)
    ema.optimization_step = run.global_step
    device = torch.device(p["device"])
    run.model.to(device)
    run.ema_model.to(device)
    optimizer_to(run.optimizer, device)
    n_params = sum(x.numel() for x in run.model.parameters())
    val_eps = int((~dataset.train_mask).sum())
    print(f"train_idp3: {args.name}: {meta['episodes']} episodes ({val_eps} held out), {len(dataset)} training "
          f"samples, {n_params / 1e6:.2f} M parameters, preset {args.preset}, {int(steps_total)} steps of "
          f"batch {p['batch_size']} on {device}", file=sys.stderr)

    def validate():
        """The EMA model's diffusion loss on the held-out episodes, noise and
        timesteps from one fixed seed (the same draws at every evaluation)."""
        state = torch.get_rng_state()
        np_state = np.random.get_state()
        torch.manual_seed(10_000 + seed)
        np.random.seed(10_000 + seed)
        total, n = 0.0, 0
        run.ema_model.eval()
        with torch.no_grad():
            for batch in val_loader:
                batch = dict_apply(batch, lambda x: x.to(device))
                loss, _ = run.ema_model.compute_loss(batch)
                b = batch["action"].shape[0]
                total += loss.item() * b
                n += b
        torch.set_rng_state(state)
        np.random.set_state(np_state)
        return total / max(n, 1)

    log = open(work / "train_log.jsonl", "a")
    t0 = time.time()
    base_s = run.train_seconds  # the seconds of the runs this one resumes
    done = run.global_step >= steps_total
    losses = []
    every = p["val_every_steps"]
    while not done:
        run.model.train()
        for batch in train_loader:
            batch = dict_apply(batch, lambda x: x.to(device, non_blocking=True))
            loss, _ = run.model.compute_loss(batch)
            loss.backward()
            run.optimizer.step()
            run.optimizer.zero_grad()
            lr_scheduler.step()
            ema.step(run.model)
            losses.append(loss.item())
            run.global_step += 1
            last = run.global_step >= steps_total
            if run.global_step % every == 0 or last:
                val = validate()
                run.train_seconds = base_s + time.time() - t0
                row = {"step": run.global_step, "epoch": run.epoch, "train_loss": float(np.mean(losses)),
                       "val_loss": val, "lr": lr_scheduler.get_last_lr()[0], "seconds": run.train_seconds}
                losses = []
                run.history.append(row)
                log.write(json.dumps(row) + "\n")
                log.flush()
                better = val < run.best_val
                if better:
                    run.best_val, run.best_step = val, run.global_step
                    run.save_checkpoint(path=work / "checkpoints" / "best.ckpt")
                run.save_checkpoint(path=latest)
                print(f"step {run.global_step}/{int(steps_total)}  train {row['train_loss']:.5f}  val {val:.5f}"
                      f"{'  (best)' if better else ''}  {row['seconds']:.0f} s", file=sys.stderr, flush=True)
            if last:
                done = True
                break
        run.epoch += 1
        if run.epoch >= p["epochs"]:
            done = True
    log.close()
    train_s = time.time() - t0
    summary = {
        "preset": args.preset,
        "hyperparameters": p,
        "steps": run.global_step,
        "best_step": run.best_step,
        "best_val_loss": run.best_val,
        "val_episodes": val_eps,
        # summed over resumed runs (None: a checkpoint from before they were kept)
        "train_seconds": run.train_seconds or None,
        "train_seconds_this_run": train_s,
        "threads": torch.get_num_threads(),
        "seed": seed,
        "idp3_commit": commit,
        "torch": torch.__version__,
        "dataset": str(args.dataset),
        "dataset_episodes": meta["episodes"],
        "dataset_frames": meta["frames"],
        "dataset_points": meta["shape_meta"]["obs"]["point_cloud"]["shape"][0],
        "dataset_sample_digest": report.get("sample_digest"),
        "dataset_ablation": report.get("ablation"),
        "parameters": n_params,
    }
    (work / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(f"train_idp3: best validation loss {run.best_val:.5f} at step {run.best_step}", file=sys.stderr)
    if args.no_export:
        return
    export(args, work, report, summary, pkg)


def export(args, work, report, summary, pkg):
    """tools/idp3_export.py on the best checkpoint into a temporary directory,
    the provenance added to its policy.json, then renamed into place."""
    tool = pathlib.Path(__file__).with_name("idp3_export.py")
    tmp = args.out.with_name(f".{args.out.name}.partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    cmd = [sys.executable, str(tool), "--checkpoint", str(work / "checkpoints" / "best.ckpt"), "--out", str(tmp),
           "--num-points", str(summary["hyperparameters"]["num_points"]),
           "--preprocess-points", str(summary["dataset_points"])]
    if report.get("rotation"):
        cmd += ["--dataset", str(args.dataset)]
    proc = report.get("processing")
    if isinstance(proc, dict) and "near_m" in proc:
        cmd += ["--near", str(proc["near_m"]), "--far", str(proc["far_m"])]
    else:
        print("train_idp3: warning: report.json has no processing (an older dataset): the export's near/far "
              "defaults (the exterior Femto Bolt's 0.5-2.0 m) are written", file=sys.stderr)
    r = subprocess.run(cmd)
    if r.returncode != 0:
        shutil.rmtree(tmp, ignore_errors=True)
        print("train_idp3: the export failed; the checkpoints stay in " + str(work), file=sys.stderr)
        sys.exit(1)
    spec = json.loads((tmp / "policy.json").read_text())
    spec["training"] = summary
    (tmp / "policy.json").write_text(json.dumps(spec, indent=1) + "\n")
    if args.out.exists():
        shutil.rmtree(args.out)
    tmp.rename(args.out)
    print(f"train_idp3: wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
