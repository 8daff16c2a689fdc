"""Speed of the joint front + back depth integration (:func:`stages.depth.joint.integrate_pair`)
against a base commit's code, in one run (issue 15).

For each person: the network normal maps of a pipeline cache's ``normals`` stage, integrated as the
depth stage integrates them (params.yaml's depth section: rim term and clothing band, or ``--no-band``)
by the base commit's ``stages/depth`` package (extracted with ``git archive`` into a temporary
folder and imported under another name) and by the working tree's, alternating, best of
``--repeat`` wall times (and the worst: the base's time depends on whether BLAS's second thread
finds a free core). Printed per person: both times and their ratio, the IRLS and CG iteration
counts, the largest difference of the two results' depth (the unknown's units: metres here,
orthographic) and each result's mean |error| against the scan's true depth after removing its
median offset (cm, "shape", as ``bench/depth_priors.py``). Writes ``bench/results/<name>.json``.

    .venv/bin/python -m bench.joint_speed [--cache /tmp/e12/cache] [--samples p00_skirt,p01_dress,p04_hips]
        [--base a628734] [--repeat 2] [--no-band] [--name joint_speed]
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import print_table, write_results

ROOT = Path(__file__).resolve().parents[1]


def base_package(commit: str, tmp: Path):
    """The base commit's ``stages/depth`` package, importable as ``depth_base``."""
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", commit, "stages/depth"], check=True,
                         capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tmp)], input=tar, check=True)
    os.rename(tmp / "stages" / "depth", tmp / "depth_base")
    sys.path.insert(0, str(tmp))
    return importlib.import_module("depth_base.joint")


def load_person(cache: Path, sample: str, band: bool) -> dict:
    """The inputs of the depth stage's ``integrate_pair`` call for one person, and the true depth."""
    from pipeline import io
    from pipeline.camera import Camera
    from stages.depth.stage import DepthParams, _band_bounds

    dirs = sorted(p for p in (cache / "normals").iterdir()
                  if (p / "meta.json").is_file() and json.loads((p / "meta.json").read_text()).get("sample") == sample)
    if not dirs:
        raise SystemExit(f"expected a normals entry of {sample!r} in {cache / 'normals'}, got none")
    d = dirs[0]
    cam = Camera.load(d / "camera.json")
    params = DepthParams()
    maps, bounds = {}, {}
    for side in ("front", "back"):
        maps[side] = io.read_normal_map(d / f"normal_{side}.exr")[0], io.read_mask(d / f"mask_{side}.png")
        bounds[side] = None
        if band:
            prior = io.read_exr_channel(d / f"prior_{side}.exr", "Z")
            bounds[side] = _band_bounds(prior, maps[side][1], side, cam, params)[0]
    kw = dict(pixel_size=cam.pixel_size, K=cam.Kmat if cam.projection == "perspective" else None,
              rim_weight=params.rim_weight, rim_nz=params.rim_nz, rim_huber=params.rim_huber,
              bounds_front=bounds["front"], bounds_back=bounds["back"],
              k=params.k, max_iter=params.max_iter, tol=params.tol, solver=params.solver, rtol=params.rtol,
              prior_weight=params.band_weight if band else 0.0, nonpositive=params.nonpositive,
              clamp_nz=params.clamp_nz, perspective=params.perspective, rim_tol=params.rim_tol)
    return {"dir": d, "cam": cam, "maps": maps, "kw": kw}


def true_depth(cache: Path, person: dict):
    from pipeline.io import read_ply
    from stages.common.render import Renderer

    pk = json.loads((person["dir"] / "meta.json").read_text())["key_parts"]["inputs"]["prepare"]
    gt = read_ply(cache / "prepare" / pk / "gt.ply")
    r = Renderer(np.asarray(gt.V, float), np.asarray(gt.F)).render(person["cam"])
    return r.depth_front, r.depth_back, r.mask


def shape_cm(depth: np.ndarray, true: np.ndarray, mask: np.ndarray) -> float:
    ok = np.isfinite(depth) & mask
    e = depth[ok] - true[ok]
    return 100 * float(np.abs(e - np.median(e)).mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", default="/tmp/e12/cache")
    ap.add_argument("--samples", default="p00_skirt,p01_dress,p04_hips")
    ap.add_argument("--base", default="a628734", help="commit of the code before the speed-up")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--no-band", action="store_true")
    ap.add_argument("--name", default="joint_speed")
    args = ap.parse_args()
    from stages.depth.joint import integrate_pair as new_pair

    cache = Path(args.cache)
    records = []
    with tempfile.TemporaryDirectory() as tmp:
        base_pair = base_package(args.base, Path(tmp)).integrate_pair
        for sample in args.samples.split(","):
            person = load_person(cache, sample, not args.no_band)
            (nf, mf), (nb, mb) = person["maps"]["front"], person["maps"]["back"]
            times, out = {"base": [], "new": []}, {}
            for _ in range(args.repeat):
                for which, fn in (("base", base_pair), ("new", new_pair)):
                    t0 = time.perf_counter()
                    out[which] = fn(nf, nb, mf, mb, **person["kw"])
                    times[which].append(time.perf_counter() - t0)
            tf, tb, tmask = true_depth(cache, person)
            best = {k: min(v) for k, v in times.items()}
            rec = {"sample": sample, "load": os.getloadavg()[0], "base_s": best["base"], "new_s": best["new"],
                   "speedup": best["base"] / best["new"], "base_max_s": max(times["base"]),
                   "new_max_s": max(times["new"]), "base_all_s": times["base"], "new_all_s": times["new"]}
            for which in ("base", "new"):
                rf, rb, info = out[which]
                rec[f"{which}_irls"] = info["iterations"]
                rec[f"{which}_cg"] = int(np.sum(rf.linear_iterations))
                rec[f"{which}_front_cm"] = shape_cm(rf.depth, tf, tmask)
                rec[f"{which}_back_cm"] = shape_cm(rb.depth, tb, tmask)
            diff = 0.0
            for i in (0, 1):
                a, b = out["base"][i].depth, out["new"][i].depth
                ok = np.isfinite(a) & np.isfinite(b)
                if not np.array_equal(np.isfinite(a), np.isfinite(b)):
                    raise SystemExit(f"{sample}: the two results' valid pixels differ")
                diff = max(diff, float(np.abs(a[ok] - b[ok]).max()))
            rec["max_depth_diff"] = diff
            records.append(rec)
            print(json.dumps(rec), flush=True)
    cols = ["sample", "load", "base_s", "new_s", "speedup", "base_max_s", "new_max_s", "base_irls", "new_irls", "base_cg", "new_cg",
            "max_depth_diff", "base_front_cm", "new_front_cm", "base_back_cm", "new_back_cm"]
    blas = os.environ.get("OPENBLAS_NUM_THREADS", "unset")
    print_table(records, cols, title=f"integrate_pair: {args.base} (base) vs working tree (new), best (and worst) of "
                                     f"{args.repeat}{', no band' if args.no_band else ', rim + band'}, "
                                     f"OPENBLAS_NUM_THREADS={blas}")
    write_results(args.name, records, {"base": args.base, "repeat": args.repeat, "band": not args.no_band,
                                       "openblas_num_threads": blas})


if __name__ == "__main__":
    main()
