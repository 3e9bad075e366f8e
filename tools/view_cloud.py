#!/usr/bin/env python3
"""Render a PLY point cloud (as written by r2rgen) to a PNG from three views.

Developer helper, not used by tests or CI: `pip install numpy matplotlib`, then
`python3 tools/view_cloud.py cloud.ply out.png`.
"""
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def read_ply(path):
    with open(path, "rb") as f:
        data = f.read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode().splitlines()
    n = next(int(l.split()[2]) for l in header if l.startswith("element vertex"))
    props = [l.split()[-1] for l in header if l.startswith("property")]
    fmt = next(l.split()[1] for l in header if l.startswith("format"))
    coloured = "red" in props
    if fmt == "ascii":
        arr = np.loadtxt(data[end:].decode().splitlines(), ndmin=2)
        xyz, rgb = arr[:, :3], (arr[:, 3:6] / 255.0 if coloured else None)
    else:
        dt = [("x", "f4"), ("y", "f4"), ("z", "f4")] + ([("r", "u1"), ("g", "u1"), ("b", "u1")] if coloured else [])
        dt = np.dtype(dt).newbyteorder("<" if "little" in fmt else ">")
        rec = np.frombuffer(data[end:], dtype=dt, count=n)
        xyz = np.stack([rec["x"], rec["y"], rec["z"]], 1)
        rgb = np.stack([rec["r"], rec["g"], rec["b"]], 1) / 255.0 if coloured else None
    return xyz, rgb


def main():
    xyz, rgb = read_ply(sys.argv[1])
    fig = plt.figure(figsize=(15, 5))
    for i, (elev, azim, title) in enumerate([(20, -60, "perspective"), (0, -90, "front (x-z)"), (90, -90, "top (x-y)")]):
        ax = fig.add_subplot(1, 3, i + 1, projection="3d")
        ax.scatter(xyz[:, 0], xyz[:, 1], xyz[:, 2], s=0.3, c=rgb if rgb is not None else xyz[:, 2])
        ax.view_init(elev=elev, azim=azim)
        lo, hi = xyz.min(0), xyz.max(0)
        c, r = (lo + hi) / 2, (hi - lo).max() / 2
        ax.set_xlim(c[0] - r, c[0] + r)
        ax.set_ylim(c[1] - r, c[1] + r)
        ax.set_zlim(c[2] - r, c[2] + r)
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_zlabel("z")
        ax.set_title(f"{title}: {len(xyz)} points")
    fig.tight_layout()
    fig.savefig(sys.argv[2], dpi=90)


if __name__ == "__main__":
    main()
