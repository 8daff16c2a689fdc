"""Sweep of one parameter (default: the completion's band limit k) over a whole dataset,
through the real pipeline.

``bench/complete.py`` measures one person in depth (exact against fast, memory, the bulge test);
this one asks which ``complete.k`` (or any ``--param STAGE.KEY``) is best on *every* sample, by
the evaluation protocol itself (DESIGN §4: Chamfer, P2S, normal-image error). For each value it
runs ``python -m pipeline run DATASET --set complete.k=VALUE`` with the ``ours`` and ``linear``
variants only and no previews or pictures (the stages upstream of the parameter come from the
cache and are shared by all values; for k, ``linear`` does not depend on the value and is the
reference), into a separate report folder, and reads that report's ``summary.csv``.

    .venv/bin/python -m bench.k_sweep [--dataset synthetic] [--values 200 400 1000] [-j 2]
    .venv/bin/python -m bench.k_sweep --param depth.prior_weight --values 0 1e-6 3e-6 --name prior_sweep

Prints a table (value, mean and median of each metric over the samples, the number of samples
for which this value gives the lowest Chamfer, wall seconds of the run) and writes
``bench/results/<name>.json`` (one record per value and variant, with the per-sample values).
The runs leave their entries in the cache; ``python -m pipeline gc`` after the next default run
drops them.
"""
from __future__ import annotations

import argparse
import csv
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import print_table, write_results

ROOT = Path(__file__).resolve().parents[1]
METRICS = ("chamfer_cm", "p2s_cm", "normal")


def run_one(dataset: str, value: str, jobs: int, reports: Path, param: str = "complete.k") -> tuple[dict[str, dict[str, dict[str, float]]], float]:
    """One pipeline run at ``param = value``; -> ({variant: {sample: {metric: value}}}, seconds)."""
    cmd = [sys.executable, "-m", "pipeline", "run", dataset, "-j", str(jobs), "--reports", str(reports),
           "--set", f"{param}={value}", "--set", "complete.variants=ours,linear",
           "--set", "evaluate.variants=ours,linear", "--set", "complete.preview=false",
           "--set", "evaluate.pictures=false"]
    t = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    seconds = time.perf_counter() - t
    if proc.returncode != 0:
        raise SystemExit(f"pipeline run at {param}={value} failed (exit {proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    out: dict[str, dict[str, dict[str, float]]] = {}
    with open(reports / dataset / "summary.csv", newline="") as fh:
        for row in csv.DictReader(fh):
            out.setdefault(row["variant"], {})[row["sample"]] = {m: float(row[m]) for m in METRICS}
    return out, seconds


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", default="synthetic")
    ap.add_argument("--param", default="complete.k", help="the swept parameter, STAGE.KEY")
    ap.add_argument("--values", "--k", dest="values", nargs="+", default=["200", "400", "1000"],
                    help="its values, passed to --set as written (the parameter's type parses them)")
    ap.add_argument("-j", "--jobs", type=int, default=2)
    ap.add_argument("--name", default="k_sweep")
    args = ap.parse_args()
    runs = {}
    with tempfile.TemporaryDirectory(prefix="k_sweep_") as tmp:
        for i, v in enumerate(args.values):
            runs[v] = run_one(args.dataset, v, args.jobs, Path(tmp) / f"run{i}", args.param)
            print(f"{args.param} = {v}: {runs[v][1]:.0f} s", flush=True)
    samples = sorted(runs[args.values[0]][0]["ours"])
    chamfer = np.array([[runs[v][0]["ours"][s]["chamfer_cm"] for s in samples] for v in args.values])
    wins = np.bincount(np.argmin(chamfer, axis=0), minlength=len(args.values))
    rec = []
    for i, v in enumerate(args.values):
        for variant in ("ours", "linear"):
            per = runs[v][0][variant]
            r = dict(case=args.dataset, method=variant, param=args.param, value=v, seconds=runs[v][1] if variant == "ours" else None,
                     samples=len(per), best_chamfer_samples=int(wins[i]) if variant == "ours" else None,
                     per_sample={s: per[s] for s in samples})
            for m in METRICS:
                vals = np.array([per[s][m] for s in samples])
                r[f"{m}_mean"], r[f"{m}_median"] = float(vals.mean()), float(np.median(vals))
            rec.append(r)
    cols = ("method", "value", "samples", "chamfer_cm_mean", "chamfer_cm_median", "p2s_cm_mean", "p2s_cm_median",
            "normal_mean", "normal_median", "best_chamfer_samples", "seconds")
    print_table(rec, cols, title=f"{args.param} sweep on {args.dataset} (DESIGN §4 metrics)")
    write_results(args.name, rec, extra={"param": args.param, "values": args.values})


if __name__ == "__main__":
    main()
