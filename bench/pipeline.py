"""Benchmark of the whole pipeline against another commit's code, in one run (issue 15).

Three parts, each optional:

``run``      the whole evaluated run on the ``synthetic`` people (``python -m pipeline run
             synthetic -j 2 --set normals.source=render``: every variant, the evaluation, the
             pictures), once with the code of ``--base`` and once with the code of ``--new``,
             alternating base, new, base, new, ... for ``--repeat`` rounds, each into fresh
             temporary ``--cache`` / ``--reports`` folders. Per stage: the mean over the samples
             of each artifact's ``meta.json`` ``wall_s`` (best round), the run's wall time, the
             ratio base / new; and the accuracy: the largest difference of every metric of
             every sample and variant between the two codes (Chamfer, P2S in cm, Normal).
``person``   one person (``--person``, default p00_skirt) from image to completed mesh at 512^2
             (network normals; ``--person-normals render`` for the oracle path, which the
             numbers of this part before 2026-12-15 11:30 were),
             ``ours`` only, no evaluation, no previews (``--until complete`` with
             ``complete.variants=ours``, previews off), fresh cache: the wall time of the
             command, base and new alternating; and how far the new ``ours`` mesh is from the
             base's (``chamfer_vs_base_cm``: symmetric vertex-to-surface Chamfer, ``max_move_cm``).
             ``--new-set KEY=VALUE`` passes a parameter to the new side only: a default the new
             code changed while params.yaml (which the runs read) still holds the old one.
``complete`` the ``complete`` stage alone on that person's interpolated mesh (built once by the
             new code, ``--until interpolate``), in a fresh process per run with each side's
             code and its *defaults* (the stage's dataclass, not params.yaml, which the lead
             regenerates), variants ``--complete-variants`` (default ``ours``, no previews;
             ``all`` = every variant with previews, the full run's setting): wall and CPU time
             of the process (CPU is what a loaded machine changes least), base and new
             alternating, best of ``--person-repeat``; and the ``ours`` mesh of new against base.
``memory``   the peak memory (``meta.json`` ``peak_mb``: the task process's peak resident size)
             of every stage of that person at 256^2, 512^2 and 1024^2 (``prepare.resolution``
             and ``normals.resolution``), new code only, with the growth fitted as
             ``peak ~ pixels^p`` over the three sizes.

The code of a revision is checked out with ``git worktree add --detach`` into a temporary
folder (removed at the end); ``--new .`` (the default) runs the working tree as it is, ``--new
HEAD`` a clean checkout of it. Commands run under ``nice -n 10``; the load average before and
after each command is recorded. Prints tables and writes ``bench/results/pipeline.json``.

    .venv/bin/python -m bench.pipeline                        # all parts, --base = before issue 15
    .venv/bin/python -m bench.pipeline --parts run --repeat 2
    .venv/bin/python -m bench.pipeline --parts person,memory --new HEAD
    .venv/bin/python -m bench.pipeline --parts complete --complete-variants all --new HEAD
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import print_table, write_results

ROOT = Path(__file__).resolve().parents[1]
# the commit before the first speed-up commit of issue 15 (53750df: evaluate kernels)
DEFAULT_BASE = "53750df~1"
STAGES = ("prepare", "body", "normals", "depth", "stitch", "interpolate", "complete", "evaluate")  # a base without a stage: no row
PYTHON = str(ROOT / ".venv" / "bin" / "python") if (ROOT / ".venv" / "bin" / "python").is_file() else sys.executable


def _loadavg() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


def checkout(rev: str, where: Path) -> Path:
    """A detached worktree of ``rev`` at ``where`` (``rev == "."``: the working tree itself)."""
    if rev == ".":
        return ROOT
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "--force", str(where), rev],
                   check=True, capture_output=True, text=True)
    return where


def remove_checkout(tree: Path) -> None:
    if tree != ROOT:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], capture_output=True)


def revision(tree: Path) -> str:
    out = subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    dirty = subprocess.run(["git", "-C", str(tree), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip()
    return out.stdout.strip() + ("+working-tree" if dirty and tree == ROOT else "")


def pipeline(tree: Path, args: list[str], cache: Path, reports: Path, timeout: float) -> dict:
    """Run ``python -m pipeline run ...`` in ``tree``; -> {"wall_s", "rc", "load", "tail"}."""
    cmd = ["nice", "-n", "10", PYTHON, "-m", "pipeline", "run", *args, "--cache", str(cache), "--reports", str(reports)]
    env = dict(os.environ)
    env.pop("OMP_NUM_THREADS", None)          # the pipeline sets its own per task (cores // jobs)
    env["PYTHONPATH"] = str(tree)
    load0 = _loadavg()
    t = time.perf_counter()
    res = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, timeout=timeout)
    wall = time.perf_counter() - t
    return {"wall_s": wall, "rc": res.returncode, "load": [load0, _loadavg()], "tail": (res.stdout + res.stderr)[-1500:]}


def artifacts(cache: Path) -> dict[tuple[str, str], dict]:
    """{(stage, sample): meta.json} of every finished artifact in a cache folder."""
    out = {}
    for meta in cache.glob("*/*/meta.json"):
        try:
            m = json.loads(meta.read_text())
        except (OSError, ValueError):
            continue
        out[(m.get("stage"), m.get("sample"))] = dict(m, _dir=str(meta.parent))
    return out


def stage_times(arts: dict) -> dict[str, dict[str, float]]:
    """{stage: {"mean_wall_s", "max_peak_mb", "samples"}} over the samples."""
    out = {}
    for st in STAGES:
        rows = [m for (s, _), m in arts.items() if s == st]
        if rows:
            out[st] = {"mean_wall_s": float(np.mean([m["wall_s"] for m in rows])),
                       "max_peak_mb": float(max(m.get("peak_mb", 0.0) for m in rows)), "samples": len(rows)}
    return out


def metrics(arts: dict) -> dict[tuple[str, str], dict]:
    """{(sample, variant): {chamfer_cm, p2s_cm, s2p_cm, normal}} from every evaluate/metrics.json."""
    out = {}
    for (st, sample), m in arts.items():
        if st != "evaluate":
            continue
        js = json.loads((Path(m["_dir"]) / "metrics.json").read_text())
        for v, e in js.get("variants", {}).items():
            out[(sample, v)] = {k: e[k] for k in ("chamfer_cm", "p2s_cm", "s2p_cm", "normal") if k in e}
    return out


def accuracy(a: dict, b: dict) -> dict:
    """Largest |a - b| per metric over the (sample, variant) pairs both have, and where."""
    out = {}
    for key in ("chamfer_cm", "p2s_cm", "s2p_cm", "normal"):
        diffs = [(abs(a[k][key] - b[k][key]), k) for k in a if k in b and key in a[k] and key in b[k]]
        if diffs:
            d, where = max(diffs)
            out[key] = {"max_abs_diff": d, "at": list(where), "pairs": len(diffs)}
    return out


def part_run(trees: dict[str, Path], repeat: int, jobs: int, tmp: Path, timeout: float) -> tuple[list, dict]:
    args = ["synthetic", "-j", str(jobs), "--set", "normals.source=render"]
    best: dict[str, dict] = {}
    runs = []
    for r in range(repeat):
        for side, tree in trees.items():
            cache, reports = tmp / f"run_{side}_{r}" / "cache", tmp / f"run_{side}_{r}" / "reports"
            res = pipeline(tree, args, cache, reports, timeout)
            arts = artifacts(cache)
            times = stage_times(arts)
            runs.append({"side": side, "round": r, "wall_s": res["wall_s"], "rc": res["rc"], "load": res["load"],
                         "stages": times})
            print(f"run {side} round {r}: {res['wall_s']:.1f} s rc={res['rc']} load {res['load']}", flush=True)
            if res["rc"] != 0:
                print(res["tail"], flush=True)
            keep = best.get(side)
            if keep is None or res["wall_s"] < keep["wall_s"]:
                best[side] = {"wall_s": res["wall_s"], "stages": times, "metrics": metrics(arts)}
            for st, t in times.items():       # best of the rounds per stage, too
                b = best[side].setdefault("best_stage", {})
                b[st] = min(b.get(st, np.inf), t["mean_wall_s"])
            shutil.rmtree(cache.parent, ignore_errors=True)
    rec = []
    for st in STAGES + ("total",):
        if st == "total":
            b, n = best["base"]["wall_s"], best["new"]["wall_s"]
            pb = pn = None
        else:
            if st not in best["base"].get("best_stage", {}) or st not in best["new"].get("best_stage", {}):
                continue
            b, n = best["base"]["best_stage"][st], best["new"]["best_stage"][st]
            pb, pn = best["base"]["stages"][st]["max_peak_mb"], best["new"]["stages"][st]["max_peak_mb"]
        rec.append({"case": "run", "stage": st, "base_s": b, "new_s": n, "ratio": b / max(n, 1e-9),
                    "base_peak_mb": pb, "new_peak_mb": pn})
    acc = accuracy(best["base"]["metrics"], best["new"]["metrics"])
    return rec, {"runs": runs, "accuracy": acc}


def part_person(trees: dict[str, Path], person: str, repeat: int, tmp: Path, timeout: float,
                new_set: tuple[str, ...] = (), normals: str = "network") -> list:
    # the image path (issue 15: "image to completed mesh"): each side's own shipped network and
    # integration; --person-normals render times the oracle path instead
    args = ["synthetic", "--only", person, "--until", "complete", "-j", "1", "--set", f"normals.source={normals}",
            "--set", "complete.variants=ours", "--set", "complete.preview=false", "--set", "stitch.preview=false",
            "--set", "interpolate.preview=false"]
    rec = []
    best: dict[str, float] = {}
    loads = {}
    meshes: dict[str, np.ndarray] = {}
    for r in range(repeat):
        for side, tree in trees.items():
            d = tmp / f"person_{side}_{r}"
            extra = [a for kv in new_set for a in ("--set", kv)] if side == "new" else []
            res = pipeline(tree, args + extra, d / "cache", d / "reports", timeout)
            arts = artifacts(d / "cache")
            times = stage_times(arts)
            if side not in meshes:
                meshes[side] = _ours_mesh(arts)
            print(f"person {side} round {r}: {res['wall_s']:.1f} s rc={res['rc']} "
                  + " ".join(f"{k}={v['mean_wall_s']:.2f}" for k, v in times.items()), flush=True)
            if res["rc"] != 0:
                print(res["tail"], flush=True)
            if res["rc"] == 0 and res["wall_s"] < best.get(side, np.inf):
                best[side] = res["wall_s"]
                loads[side] = res["load"]
            if res["rc"] == 0:                 # best of the rounds per stage, as in the whole run
                keep = best.setdefault(side + "_stages", {})
                for k, v in times.items():
                    keep[k] = min(keep.get(k, np.inf), v["mean_wall_s"])
            shutil.rmtree(d, ignore_errors=True)
    if "base" in best and "new" in best:
        acc = mesh_difference(meshes.get("base"), meshes.get("new"))
        rec.append({"case": f"person {person} 512^2 {normals} normals -> ours", "stage": "wall", "base_s": best["base"],
                    "new_s": best["new"], "ratio": best["base"] / best["new"], "load": loads, **acc})
        for st in STAGES[:-1]:
            b, n = best["base_stages"].get(st), best["new_stages"].get(st)
            if b is not None and n is not None:
                rec.append({"case": f"person {person}", "stage": st, "base_s": b, "new_s": n, "ratio": b / max(n, 1e-9),
                            **(acc if st == "complete" else {})})
    return rec


def _ours_mesh(arts: dict):
    """(V, F) of the ``ours`` completed mesh in a cache, or None."""
    from pipeline.io import read_ply

    m = [a for (s, _), a in arts.items() if s == "complete"]
    path = Path(m[0]["_dir"]) / "ours" / "complete.ply" if m else None
    if path is None or not path.is_file():
        return None
    mesh = read_ply(path)
    return np.asarray(mesh.V, np.float64), np.asarray(mesh.F, np.int64)


def mesh_difference(a, b) -> dict:
    """How far the new ``ours`` mesh is from the base one: symmetric vertex-to-surface Chamfer
    (0.5 (mean_i d(a_i, B) + mean_j d(b_j, A)), exact point-to-triangle distances) and the
    largest vertex move where the connectivity is the same, in cm."""
    if a is None or b is None:
        return {"chamfer_vs_base_cm": None, "max_move_cm": None}
    from stages.evaluate.distance import point_mesh_distance

    (Va, Fa), (Vb, Fb) = a, b
    ch = 0.5 * (point_mesh_distance(Va, Vb, Fb).distance.mean() + point_mesh_distance(Vb, Va, Fa).distance.mean())
    same = Va.shape == Vb.shape and np.array_equal(Fa, Fb)
    return {"chamfer_vs_base_cm": 100 * float(ch),
            "max_move_cm": 100 * float(np.linalg.norm(Va - Vb, axis=1).max()) if same else None}


_COMPLETE_JOB = """
import json, resource, sys, time
from pathlib import Path
from stages.complete.stage import CompleteParams, run
variants, preview, interp, stitch, out = sys.argv[1].split(","), sys.argv[2] == "1", *map(Path, sys.argv[3:6])
out.mkdir(parents=True)
t = time.perf_counter()
run({"interpolate": interp, "stitch": stitch}, CompleteParams(variants=tuple(variants), preview=preview), out)
wall = time.perf_counter() - t
ru = resource.getrusage(resource.RUSAGE_SELF)
print(json.dumps({"wall_s": wall, "cpu_s": ru.ru_utime + ru.ru_stime, "peak_mb": ru.ru_maxrss / 1024}))
"""


def part_complete(trees: dict[str, Path], person: str, variants: str, repeat: int, tmp: Path,
                  timeout: float) -> list:
    d = tmp / "complete_inputs"
    args = ["synthetic", "--only", person, "--until", "interpolate", "-j", "1", "--set", "normals.source=render",
            "--set", "stitch.preview=false", "--set", "interpolate.preview=false"]
    res = pipeline(trees["new"], args, d / "cache", d / "reports", timeout)
    arts = artifacts(d / "cache")
    if res["rc"] != 0 or ("interpolate", person) not in arts:
        print(res["tail"], flush=True)
        return []
    interp, stitch = arts[("interpolate", person)]["_dir"], arts[("stitch", person)]["_dir"]
    names = "ours,linear,direct,poisson" if variants == "all" else variants
    preview = "1" if variants == "all" else "0"
    best: dict[str, dict] = {}
    meshes: dict = {}
    for r in range(repeat):
        for side, tree in trees.items():
            out = tmp / f"complete_{side}_{r}"
            env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS="1")
            load0 = _loadavg()
            p = subprocess.run(["nice", "-n", "10", PYTHON, "-c", _COMPLETE_JOB, names, preview, interp, stitch, str(out)],
                               cwd=tree, env=env, capture_output=True, text=True, timeout=timeout)
            if p.returncode != 0:
                print(p.stdout[-800:] + p.stderr[-1500:], flush=True)
                continue
            t = json.loads(p.stdout.strip().splitlines()[-1])
            t["load"] = [load0, _loadavg()]
            print(f"complete {side} round {r}: wall {t['wall_s']:.1f} s cpu {t['cpu_s']:.1f} s load {t['load']}", flush=True)
            if side not in meshes and "ours" in names:
                from pipeline.io import read_ply

                m = read_ply(out / "ours" / "complete.ply")
                meshes[side] = (np.asarray(m.V, np.float64), np.asarray(m.F, np.int64))
            keep = best.setdefault(side, {"wall_s": np.inf, "cpu_s": np.inf})
            keep["wall_s"], keep["cpu_s"] = min(keep["wall_s"], t["wall_s"]), min(keep["cpu_s"], t["cpu_s"])
            keep["peak_mb"] = t["peak_mb"]
            shutil.rmtree(out, ignore_errors=True)
    if "base" not in best or "new" not in best:
        return []
    acc = mesh_difference(meshes.get("base"), meshes.get("new"))
    case = f"complete {person} ({names}{', previews' if preview == '1' else ''}), stage defaults"
    return [{"case": case, "stage": "wall", "base_s": best["base"]["wall_s"], "new_s": best["new"]["wall_s"],
             "ratio": best["base"]["wall_s"] / best["new"]["wall_s"], **acc},
            {"case": case, "stage": "cpu", "base_s": best["base"]["cpu_s"], "new_s": best["new"]["cpu_s"],
             "ratio": best["base"]["cpu_s"] / best["new"]["cpu_s"], "base_peak_mb": best["base"]["peak_mb"],
             "new_peak_mb": best["new"]["peak_mb"], **acc}]


def part_memory(tree: Path, person: str, sizes: list[int], tmp: Path, timeout: float) -> tuple[list, dict]:
    peaks: dict[str, dict[int, float]] = {}
    pixels = {}
    for size in sizes:
        d = tmp / f"memory_{size}"
        args = ["synthetic", "--only", person, "-j", "1", "--set", "normals.source=render",
                "--set", f"prepare.resolution={size}", "--set", f"normals.resolution={size}"]
        res = pipeline(tree, args, d / "cache", d / "reports", timeout)
        arts = artifacts(d / "cache")
        print(f"memory {size}^2: {res['wall_s']:.1f} s rc={res['rc']}", flush=True)
        if res["rc"] != 0:
            print(res["tail"], flush=True)
        norm = [m for (s, _), m in arts.items() if s == "depth"]
        if norm:
            lg = json.loads((Path(norm[0]["_dir"]) / "log.json").read_text())
            pixels[size] = sum(v["pixels"] for v in lg["sides"].values())
        for (st, _), m in arts.items():
            peaks.setdefault(st, {})[size] = float(m.get("peak_mb", np.nan))
        shutil.rmtree(d, ignore_errors=True)
    rec, fits = [], {}
    for st in STAGES:
        if st not in peaks:
            continue
        row = {"case": "memory", "stage": st}
        for size in sizes:
            row[f"peak_mb_{size}"] = peaks[st].get(size)
        ok = [s for s in sizes if peaks[st].get(s) and np.isfinite(peaks[st][s])]
        if len(ok) >= 2:
            p = float(np.polyfit(np.log([s * s for s in ok]), np.log([peaks[st][s] for s in ok]), 1)[0])
            row["exponent"] = p
            fits[st] = p
        rec.append(row)
    return rec, {"exponents": fits, "mask_pixels": pixels}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--base", default=DEFAULT_BASE, help="revision of the baseline code (default: before issue 15)")
    ap.add_argument("--new", default=".", help="revision of the new code ('.' = this working tree)")
    ap.add_argument("--parts", default="run,person,memory")
    ap.add_argument("--repeat", type=int, default=1, help="rounds of the whole run (best kept)")
    ap.add_argument("--person-repeat", type=int, default=2)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--person", default="p00_skirt")
    ap.add_argument("--person-normals", default="network", choices=("network", "render"),
                    help="normals of the person part: the image path (network) or the oracle (render)")
    ap.add_argument("--complete-variants", default="ours", help="the complete part's variants ('all': every one, previews)")
    ap.add_argument("--sizes", default="256,512,1024")
    ap.add_argument("--timeout", type=float, default=3600.0)
    ap.add_argument("--name", default="pipeline")
    ap.add_argument("--new-set", action="append", default=[], metavar="KEY=VALUE",
                    help="person part: a parameter for the new side only (a default changed in the code "
                         "before params.yaml is regenerated), repeatable")
    args = ap.parse_args()
    parts = set(args.parts.split(","))
    tmp = Path(tempfile.mkdtemp(prefix="bench_pipeline_"))
    trees: dict[str, Path] = {}
    extra: dict = {"load_before": _loadavg()}
    try:
        trees["base"] = checkout(args.base, tmp / "base")
        trees["new"] = checkout(args.new, tmp / "new")
        extra["revisions"] = {k: revision(v) for k, v in trees.items()}
        print(f"base {extra['revisions']['base']}  new {extra['revisions']['new']}", flush=True)
        rec: list = []
        if "run" in parts:
            r, info = part_run(trees, args.repeat, args.jobs, tmp, args.timeout)
            rec += r
            extra["run"] = info
            print_table(r, ("stage", "base_s", "new_s", "ratio", "base_peak_mb", "new_peak_mb"),
                        title=f"whole run, synthetic (8 people, 512^2, -j {args.jobs}); seconds = mean per sample "
                              f"(total: the run's wall), best of {args.repeat}")
            print("accuracy (largest |base - new| over samples and variants):", flush=True)
            for k, v in info["accuracy"].items():
                print(f"  {k}: {v['max_abs_diff']:.3g} at {v['at']} ({v['pairs']} pairs)", flush=True)
        if "person" in parts:
            r = part_person(trees, args.person, args.person_repeat, tmp, args.timeout, tuple(args.new_set),
                            args.person_normals)
            rec += r
            print_table(r, ("case", "stage", "base_s", "new_s", "ratio", "chamfer_vs_base_cm", "max_move_cm"),
                        title=f"one person, image -> completed mesh (ours only, no evaluation, no previews), 512^2, "
                              f"best of {args.person_repeat}")
        if "complete" in parts:
            r = part_complete(trees, args.person, args.complete_variants, args.person_repeat, tmp, args.timeout)
            rec += r
            print_table(r, ("case", "stage", "base_s", "new_s", "ratio", "chamfer_vs_base_cm", "max_move_cm",
                            "base_peak_mb", "new_peak_mb"),
                        title=f"the complete stage alone, best of {args.person_repeat}, one BLAS thread")
        if "memory" in parts:
            sizes = [int(s) for s in args.sizes.split(",")]
            r, info = part_memory(trees["new"], args.person, sizes, tmp, args.timeout)
            rec += r
            extra["memory"] = info
            print_table(r, ("stage",) + tuple(f"peak_mb_{s}" for s in sizes) + ("exponent",),
                        title=f"peak memory per stage (MB), {args.person}, new code; exponent p of peak ~ pixels^p")
        extra["load_after"] = _loadavg()
        extra["parts"] = sorted(parts)
        write_results(args.name, rec, extra=extra)
    finally:
        for t in trees.values():
            remove_checkout(t)
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
