"""Does a trained iDP3 checkpoint read the point cloud? (PyTorch)

    ~/idp3env/bin/python tools/idp3_cloud_probe.py --idp3 ~/Improved-3D-Diffusion-Policy \\
        --checkpoint MODEL.train/checkpoints/best.ckpt --dataset DATA.zarr [--frame 1]

At frame `--frame` of each episode (frame 1: the arm still at home, so the
state is the same in every episode and only the cloud says where to go),
the official `predict_action` (EMA weights) predicts Ta rows; the last one's
TCP x, y is compared with the recorded action of that row, across episodes:
the correlation and the spread of the predictions against the truth's. On
its own generated data a model that reads the cloud correlates near 1; on
live frames (`r2rgen dataset from-bundles` of expert recordings at random
layouts) a low correlation or a collapsed spread means the model does not
read live clouds the way it reads generated ones (a generated-vs-live gap),
which no error on its training data shows. `--move-colour R,G,B` moves one
flat-coloured object's points and reports how far the prediction follows
(0: the encoder does not look at that object).
"""
import argparse
import pathlib
import sys


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--idp3", type=pathlib.Path, required=True, help="the official iDP3 checkout it was trained with")
    ap.add_argument("--checkpoint", type=pathlib.Path, required=True, help="a tools/train_idp3.py checkpoint")
    ap.add_argument("--dataset", type=pathlib.Path, required=True, help="an r2rgen dataset (.zarr)")
    ap.add_argument("--frame", type=int, default=1, help="the window's last frame, from each episode's start")
    ap.add_argument("--episodes", type=int, default=30, help="at most this many, evenly spaced")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--move-colour", help="R,G,B: also move the points of this colour (within 40, e.g. the sim's "
                    "flat-coloured bottle 40,110,200) by --move-m along the camera's x and report how far the "
                    "prediction follows: 0 means the model does not look at that object")
    ap.add_argument("--move-m", type=float, default=0.05)
    args = ap.parse_args()
    if args.frame < 1:
        sys.exit("--frame: at least 1 (the window is frames t-1 and t)")
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
    from idp3_fit_check import load_checkpoint

    cfg, policy = load_checkpoint(args.idp3, args.checkpoint)
    import numpy as np
    import torch
    import zarr
    try:
        z = zarr.open(str(args.dataset), "r")
        states, actions, clouds = z["data/state"], z["data/action"], z["data/point_cloud"]
        ends = z["meta/episode_ends"][:]
    except (KeyError, ValueError) as e:
        sys.exit(f"{args.dataset}: not an r2rgen dataset ({e})")
    starts = np.r_[0, ends[:-1]]
    n = cfg.policy.pointcloud_encoder_cfg.num_points
    pick = np.unique(np.linspace(0, len(ends) - 1, min(args.episodes, len(ends))).astype(int))
    colour = None
    if args.move_colour:
        try:
            colour = np.array([float(v) for v in args.move_colour.split(",")], np.float32)
            assert colour.shape == (3,)
        except (ValueError, AssertionError):
            sys.exit(f"--move-colour {args.move_colour}: expected R,G,B")

    def predict(window, move):
        sub = np.random.default_rng(args.seed)
        torch.manual_seed(args.seed)
        pcs = []
        for i in window:
            pc = clouds[i].copy()
            if move:
                pc[np.linalg.norm(pc[:, 3:6] - colour, axis=1) < 40, 0] += args.move_m
            pcs.append(pc[sub.choice(len(pc), n, replace=False)])
        obs = {
            "point_cloud": torch.from_numpy(np.stack(pcs)[None].astype(np.float32)),
            "agent_pos": torch.from_numpy(np.stack([states[i] for i in window])[None].astype(np.float32)),
        }
        with torch.no_grad():
            return policy.predict_action(obs)["action"][0].numpy()

    truth, pred, follow = [], [], []
    for e in pick:
        t = starts[e] + args.frame
        if t >= ends[e]:
            continue
        window = [t - 1, t]
        rows = predict(window, False)
        if colour is not None:
            follow.append(np.linalg.norm(predict(window, True)[-1, :2] - rows[-1, :2]))
        rec = actions[t : min(t + rows.shape[0], ends[e])]
        truth.append(rec[-1, :2])
        pred.append(rows[len(rec) - 1, :2])
    if len(truth) < 3:
        sys.exit(f"{args.dataset}: {len(truth)} episodes reach frame {args.frame}; need 3")
    truth, pred = np.array(truth), np.array(pred)
    err = 1000 * np.linalg.norm(truth - pred, axis=1)
    print(f"{args.dataset}: {len(truth)} episodes at frame {args.frame}: TCP xy error {err.mean():.1f} mm "
          f"(predicting the mean: {1000 * np.linalg.norm(truth - truth.mean(0), axis=1).mean():.1f} mm)")
    for j, name in enumerate("xy"):
        c = np.corrcoef(pred[:, j], truth[:, j])[0, 1]
        print(f"  {name}: correlation {c:.3f}, spread {1000 * pred[:, j].std():.1f} mm predicted, "
              f"{1000 * truth[:, j].std():.1f} mm recorded")
    if follow:
        print(f"  points of colour {args.move_colour} moved {1000 * args.move_m:.0f} mm: the prediction moves "
              f"{1000 * np.mean(follow):.1f} mm on average (max {1000 * np.max(follow):.1f})")


if __name__ == "__main__":
    main()
