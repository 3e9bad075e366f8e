#!/usr/bin/env python3
"""How well a trained iDP3 checkpoint predicts a dataset's actions (PyTorch).

    ~/idp3env/bin/python tools/idp3_fit_check.py --idp3 ~/Improved-3D-Diffusion-Policy \\
        --checkpoint MODEL.train/checkpoints/best.ckpt [--dataset OTHER.zarr] [--samples 24]

The official policy's own `predict_action` (the EMA weights, its DDIM
sampler) on evenly spaced samples of the dataset it was trained on, or of
`--dataset` (e.g. the source's recordings through the live path, for a
model trained on generated data): the mean |error| per action column of the
Ta returned rows against the recorded ones, and the mean TCP position error
in millimetres. A large error on the training data itself is underfitting
(train longer); a small one there and a large one on live frames is a gap
between generated and live clouds. It separates both from a deployment bug,
which `r2rgen deploy --replay BUNDLE --policy MODEL` would show on top.
"""
import argparse
import pathlib
import sys


def load_checkpoint(idp3, checkpoint):
    """The config and EMA policy (eval mode) of a tools/train_idp3.py
    checkpoint, with the official code of the checkout `idp3` importable."""
    for d in (idp3 / "Improved-3D-Diffusion-Policy", idp3):
        if (d / "diffusion_policy_3d").is_dir():
            sys.path.insert(0, str(d))
            break
    else:
        sys.exit(f"{idp3}: not a checkout of the official iDP3 code")
    import dill
    import hydra
    import torch
    from omegaconf import OmegaConf

    OmegaConf.register_new_resolver("eval", eval, replace=True)
    try:
        payload = torch.load(checkpoint, map_location="cpu", pickle_module=dill)
    except (OSError, RuntimeError) as e:
        sys.exit(f"{checkpoint}: {e}")
    cfg = payload["cfg"]
    policy = hydra.utils.instantiate(cfg.policy)
    policy.load_state_dict(payload["state_dicts"]["ema_model"])
    policy.eval()
    return cfg, policy


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--idp3", type=pathlib.Path, required=True, help="the official iDP3 checkout it was trained with")
    ap.add_argument("--checkpoint", type=pathlib.Path, required=True, help="a tools/train_idp3.py checkpoint")
    ap.add_argument("--dataset", type=pathlib.Path, help="another dataset of the same shapes (default: its own)")
    ap.add_argument("--samples", type=int, default=24)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--draws", type=int, default=1,
                    help="predictions per sample; the error is the nearest draw's (a multimodal target, e.g. an "
                    "unobservable grasp yaw, makes one draw's error large even for a model that fits)")
    args = ap.parse_args()
    cfg, policy = load_checkpoint(args.idp3, args.checkpoint)
    import hydra
    import numpy as np
    import torch
    from omegaconf import OmegaConf
    dcfg = cfg.task.dataset
    if args.dataset:
        OmegaConf.set_struct(dcfg, False)
        dcfg.zarr_path = str(args.dataset.resolve())
        dcfg.val_ratio = 0.0
    ds = hydra.utils.instantiate(dcfg)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    to, ta = cfg.n_obs_steps, cfg.n_action_steps
    errs = []
    with torch.no_grad():
        for i in np.linspace(0, len(ds) - 1, args.samples).astype(int):
            b = ds[int(i)]
            k = max(args.draws, 1)
            obs = {n: v[None, :to].expand(k, *v[:to].shape) for n, v in b["obs"].items()}
            pred = policy.predict_action(obs)["action"]  # [k, Ta, D]
            err = (pred - b["action"][None, to - 1 : to - 1 + ta]).abs()
            nearest = int(torch.linalg.norm(err[..., :3], dim=-1).mean(dim=-1).argmin())
            errs.append(err[nearest].numpy())
    e = np.stack(errs)
    cols = " ".join(f"{v:.4f}" for v in e.mean(axis=(0, 1)))
    pos = 1000 * np.linalg.norm(e[..., :3], axis=-1).mean()
    print(f"{dcfg.zarr_path}: {args.samples} samples (the nearest of {max(args.draws, 1)} draws each), "
          f"mean |error| per action column [{cols}], "
          f"TCP position {pos:.1f} mm (first arm)")


if __name__ == "__main__":
    main()
