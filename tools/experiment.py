#!/usr/bin/env python3
"""Run an experiment definition (configs/experiments/*.toml) end to end.

    python3 tools/experiment.py configs/experiments/table1.toml \\
        --idp3 ~/Improved-3D-Diffusion-Policy --train-python ~/idp3env/bin/python \\
        [--rows 'place_bottle/*'] [--work experiments/table1] [--results-md docs/results.md]

For every row: the data (the source demonstration recorded in the sim,
then its recordings as they are, a generated dataset, or N expert
demonstrations at their own layouts), the training (tools/train_idp3.py,
the official iDP3 code), the closed-loop evaluation (`r2rgen eval policy`
with the file's protocol). Each step's output is kept under WORK, and a
step whose output exists is not run again, so an interrupted run resumes
where it stopped. Every row that has a result is written to
WORK/results/ROW.json (the commands, the dataset, the training summary,
every evaluated condition) and summarised in the results table.

Needs Python 3.11 (tomllib) and the r2rgen binary (--r2rgen, default
target/release/r2rgen); the training runs in --train-python.
"""
import argparse
import fnmatch
import json
import os
import pathlib
import shlex
import subprocess
import sys
import time
import tomllib

ROOT = pathlib.Path(__file__).resolve().parent.parent


def fail(msg):
    print(f"experiment: {msg}", file=sys.stderr)
    sys.exit(2)


def run(cmd, log, stdout=None):
    """Runs cmd (a list), appending it to the row's command log; exits on failure."""
    log.append(shlex.join(str(c) for c in cmd))
    print("$ " + log[-1], file=sys.stderr, flush=True)
    r = subprocess.run([str(c) for c in cmd], stdout=stdout)
    if r.returncode != 0:
        fail(f"exit {r.returncode}: {log[-1]}")


def slug(name):
    return name.replace("/", "__")


def source_bundle(exp, task, work, bin_, log):
    s = exp.get("source", {})
    out = work / "sources" / f"{task}_seed{s.get('seed', 0)}"
    cmd = [bin_, "sim", "record", "--task", task, "--seed", s.get("seed", 0), "--replays", s.get("replays", 3),
           "--out", out]
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        run(cmd, log)
    else:
        log.append(shlex.join(str(c) for c in cmd) + "   # kept from an earlier run")
    return out


def data_step(exp, row, work, bin_, log):
    out = work / "data" / f"{slug(row['name'])}.zarr"
    kind = row.get("data")
    src = source_bundle(exp, row["task"], work, bin_, log)
    if kind == "source":
        cmd = [bin_, "dataset", "from-bundles", out, src]
    elif kind == "generate":
        cmd = [bin_, "generate", "--source", src, "--layouts", row.get("layouts", 20), "--seed",
               row.get("generate_seed", 0), "--out", out]
        for flag in ("ablate", "fill", "camera"):
            if row.get(flag):
                cmd += [f"--{flag}", row[flag]]
    elif kind == "experts":
        bundles = []
        for k in range(int(row["n"])):
            seed = int(row.get("expert_seed", 100)) + k
            b = work / "experts" / f"{row['task']}_seed{seed}"
            rcmd = [bin_, "sim", "record", "--task", row["task"], "--seed", seed, "--replays", 1, "--out", b]
            if not b.exists():
                b.parent.mkdir(parents=True, exist_ok=True)
                run(rcmd, log, stdout=subprocess.DEVNULL)
            else:
                log.append(shlex.join(str(c) for c in rcmd) + "   # kept from an earlier run")
            bundles.append(b)
        cmd = [bin_, "dataset", "from-bundles", out, *bundles]
    else:
        fail(f"row {row['name']}: data = {kind!r}, expected source, generate or experts")
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        run(cmd, log, stdout=subprocess.DEVNULL)
    else:
        log.append(shlex.join(str(c) for c in cmd) + "   # kept from an earlier run")
    return out


def train_step(exp, row, data, work, args, log):
    out = work / "models" / slug(row["name"])
    t = exp.get("training", {})
    cmd = [args.train_python, ROOT / "tools" / "train_idp3.py", "--idp3", args.idp3, "--dataset", data, "--out", out,
           "--preset", t.get("preset", "cpu"), "--seed", t.get("seed", 0)]
    for k in ("max_steps", "threads"):
        if t.get(k) is not None:
            cmd += [f"--{k.replace('_', '-')}", t[k]]
    if not (out / "policy.json").exists():
        if args.idp3 is None:
            fail(f"row {row['name']}: needs training; pass --idp3 (a checkout of the official iDP3 code)")
        out.parent.mkdir(parents=True, exist_ok=True)
        run(cmd, log)
    else:
        log.append(shlex.join(str(c) for c in cmd) + "   # kept from an earlier run")
    return out


def eval_step(exp, row, model, work, bin_, log):
    out = work / "evals" / f"{slug(row['name'])}.json"
    p = exp.get("protocol", {})
    cmd = [bin_, "eval", "policy", "--task", row["task"], "--policy", model, "--grid", p.get("grid", 3),
           "--rotations", p.get("rotations", 2), "--bases", p.get("bases", 3), "--base-shift",
           p.get("base_shift_m", 0.05), "--seed", p.get("seed", 1000)]
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_suffix(".partial")
        with open(tmp, "w") as f:
            run(cmd, log, stdout=f)
        tmp.rename(out)
    else:
        log.append(shlex.join(str(c) for c in cmd) + "   # kept from an earlier run")
    return json.loads(out.read_text())


def summarise(results, exp, path):
    """The results table in the paper's shape (a task per column)."""
    tasks = sorted({r["task"] for r in results})
    kinds = []
    for r in results:
        k = r["name"].split("/", 1)[1]
        if k not in kinds:
            kinds.append(k)
    lines = ["| data | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
    for k in kinds:
        cells = []
        for t in tasks:
            r = next((r for r in results if r["name"] == f"{t}/{k}"), None)
            if r is None:
                cells.append("not run")
            else:
                e = r["eval"]
                cells.append(f"{100 * e['successes'] / max(e['episodes'], 1):.1f} % ({e['successes']}/{e['episodes']})")
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    path.write_text("\n".join(lines) + "\n")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("experiment", type=pathlib.Path)
    ap.add_argument("--work", type=pathlib.Path, help="outputs (default experiments/NAME)")
    ap.add_argument("--r2rgen", type=pathlib.Path, default=ROOT / "target" / "release" / "r2rgen")
    ap.add_argument("--idp3", type=pathlib.Path, help="a checkout of the official iDP3 code (training)")
    ap.add_argument("--train-python", default=sys.executable, help="the Python with tools/requirements-train.txt")
    ap.add_argument("--rows", default="*", help="rows to run (a glob over their names)")
    args = ap.parse_args()
    try:
        exp = tomllib.loads(args.experiment.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        fail(f"{args.experiment}: {e}")
    if not args.r2rgen.is_file():
        fail(f"{args.r2rgen}: no r2rgen binary (cargo build --release, or --r2rgen)")
    work = args.work or pathlib.Path("experiments") / args.experiment.stem
    rows = [r for r in exp.get("row", []) if fnmatch.fnmatch(r.get("name", ""), args.rows)]
    if not rows:
        fail(f"{args.experiment}: no row matches {args.rows!r}")
    results = []
    for row in rows:
        for k in ("name", "task", "data"):
            if k not in row:
                fail(f"{args.experiment}: a row lacks {k}")
        log = []
        t0 = time.time()
        data = data_step(exp, row, work, args.r2rgen, log)
        model = train_step(exp, row, data, work, args, log)
        ev = eval_step(exp, row, model, work, args.r2rgen, log)
        report = json.loads((data / "report.json").read_text())
        spec = json.loads((model / "policy.json").read_text())
        result = {
            "name": row["name"],
            "task": row["task"],
            "row": row,
            "protocol": exp.get("protocol", {}),
            "dataset": {"path": str(data), "episodes": report.get("written"), "frames": report.get("frames"),
                        "rejected": report.get("rejected")},
            "training": spec.get("training"),
            "eval": {"successes": ev["successes"], "episodes": ev["episodes"],
                     "skipped_overlapping": ev.get("skipped_overlapping"), "conditions": ev["conditions"]},
            "commands": log,
            "seconds_this_run": time.time() - t0,
        }
        (work / "results").mkdir(parents=True, exist_ok=True)
        (work / "results" / f"{slug(row['name'])}.json").write_text(json.dumps(result, indent=1) + "\n")
        results.append(result)
        print(f"experiment: {row['name']}: {ev['successes']}/{ev['episodes']} successes", file=sys.stderr)
    print(summarise(results, exp, work / "results.md"))


if __name__ == "__main__":
    main()
