#!/usr/bin/env python3
"""Reads an r2rgen dataset with Python zarr (2.x or 3.x) and checks the iDP3
replay-buffer layout: keys, shapes, dtypes, chunking, compressor, episode
ends. Exit 1 with a message on any mismatch. Usage: check_zarr.py OUT.zarr"""
import json
import os
import sys

import numpy as np
import zarr


def fail(msg):
    print(f"check_zarr: {msg}", file=sys.stderr)
    sys.exit(1)


def main(path):
    root = zarr.open(path, mode="r")
    pc = root["data/point_cloud"]
    state = root["data/state"]
    action = root["data/action"]
    ends = root["meta/episode_ends"][:]
    t = pc.shape[0]
    if len(pc.shape) != 3 or pc.shape[2] != 6:
        fail(f"data/point_cloud shape {pc.shape}, expected (T, N, 6)")
    if pc.dtype != np.float32 or state.dtype != np.float32 or action.dtype != np.float32:
        fail(f"dtypes {pc.dtype} {state.dtype} {action.dtype}, expected float32")
    if ends.dtype != np.int64:
        fail(f"meta/episode_ends dtype {ends.dtype}, expected int64")
    if state.shape[0] != t or action.shape != state.shape:
        fail(f"state {state.shape} / action {action.shape} do not match T = {t}")
    if pc.chunks[0] != 100 or state.chunks[0] != 100:
        fail(f"chunks {pc.chunks} {state.chunks}, expected 100 frames")
    if len(ends) == 0 or ends[-1] != t or np.any(np.diff(ends) <= 0):
        fail(f"episode_ends {ends} not increasing to T = {t}")
    # the codec report.json names (generate --codec NAME:LEVEL), on every array
    report = json.load(open(os.path.join(path, "report.json")))
    cname, clevel = report.get("codec", "zstd:3").split(":")
    for name in ["data/point_cloud", "data/state", "data/action", "meta/episode_ends"]:
        meta = json.load(open(os.path.join(path, *name.split("/"), ".zarray")))
        c = meta["compressor"]
        if c["id"] != "blosc" or c["cname"] != cname or c["clevel"] != int(clevel) or c["shuffle"] != 1:
            fail(f"{name}: compressor {c}, expected blosc {cname} clevel {clevel} shuffle 1")
    # cloud sources' outputs also carry the state as DemoGen's agent_pos
    if "agent_pos" in root["data"]:
        if not np.array_equal(root["data/agent_pos"][:], state[:]):
            fail("data/agent_pos differs from data/state")
    for name, a in [("data/state", state), ("data/action", action)]:
        rows = a[:]
        if not np.all(np.isfinite(rows)):
            fail(f"{name}: non-finite values")
    if report["frames"] != t or report["written"] != len(ends):
        fail(f"report.json frames {report['frames']} / written {report['written']} vs arrays {t} / {len(ends)}")
    first = pc[0]
    if not np.all(np.isfinite(first)):
        fail("non-finite values in the first frame")
    z = first[:, 2]
    if not np.any(z > 0):
        fail("first frame has no point in front of the camera")
    if first[:, 3:].max() > 255 or first[:, 3:].min() < 0:
        fail("colours outside 0-255")
    print(json.dumps({
        "zarr": zarr.__version__, "frames": int(t), "points": int(pc.shape[1]),
        "state_dims": int(state.shape[1]), "episodes": int(len(ends)),
        "codec": f"{cname}:{clevel}",
    }))


if __name__ == "__main__":
    if len(sys.argv) != 2:
        fail("usage: check_zarr.py OUT.zarr")
    main(sys.argv[1])
