"""Benchmark of bilateral normal integration: solvers ``cg-jacobi`` (baseline) vs ``amg`` (default).

Cases: the DiLiGenT objects of ``--data`` (default ``../shared/data/diligent``; perspective, K.txt;
MADE as the data README computes it: median-ratio scaling, then mean |error| in mm) and the
front + back normal maps of a synthetic person rendered with ``stages.common.render`` from
``data/synthetic/meshes/p00_skirt.ply`` at 256^2, 512^2, 1024^2 (orthographic; the depth error is
offset-aligned per map: est + median(gt - est), in mm). Prints a table, writes
``bench/results/integration.json`` and fits time ~ pixels^p per solver on the person.

    .venv/bin/python -m bench.integration [--data DIR] [--sizes 256,512,1024] [--skip-person]
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import time
from pathlib import Path

import numpy as np

from bench.common import print_table, write_results

ROOT = Path(__file__).resolve().parents[1]
SOLVERS = ("cg-jacobi", "amg")


def load_diligent(obj: Path):
    import cv2
    img = cv2.imread(str(obj / "normal_map.png"), cv2.IMREAD_UNCHANGED)[..., ::-1].astype(np.float64)
    n = img / 65535.0 * 2.0 - 1.0
    m = cv2.imread(str(obj / "mask.png"), cv2.IMREAD_UNCHANGED)
    m = (m.max(axis=2) if m.ndim == 3 else m) > 0
    return n, m, np.loadtxt(obj / "K.txt"), np.load(obj / "depth_gt.npz")["depth_gt"]


def made_scaled(est, gt, mask):
    ok = mask & np.isfinite(gt) & np.isfinite(est)
    s = np.nanmedian(gt[ok] / est[ok])
    return float(np.nanmean(np.abs(s * est[ok] - gt[ok])))


def made_offset(est, gt, mask):
    ok = mask & np.isfinite(gt) & np.isfinite(est)
    return float(np.mean(np.abs(est[ok] + np.median(gt[ok] - est[ok]) - gt[ok])))


def person(size: int):
    from pipeline.camera import Camera
    from pipeline.io import load_mesh
    from stages.common.render import render
    mesh = load_mesh(ROOT / "data/synthetic/meshes/p00_skirt.ply")
    cam = Camera.look_from_front(size, size, mesh.V.min(0), mesh.V.max(0))
    return render(mesh.V, mesh.F, cam), cam


def main() -> None:
    from stages.depth import bilateral_integration, integrate_back
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(ROOT.parent / "shared/data/diligent"))
    ap.add_argument("--sizes", default="256,512,1024")
    ap.add_argument("--skip-person", action="store_true")
    args = ap.parse_args()
    rec = []
    data = Path(args.data)
    if data.is_dir():
        for obj in sorted(p for p in data.iterdir() if (p / "normal_map.png").is_file()):
            n, m, K, gt = load_diligent(obj)
            for solver in SOLVERS:
                t = time.perf_counter()
                r = bilateral_integration(n, m, K=K, k=2.0, max_iter=100, tol=1e-4, solver=solver, nonpositive="clamp")
                rec.append(dict(case=obj.name, method=solver, pixels=int(m.sum()), iterations=r.iterations,
                                seconds=time.perf_counter() - t, made_mm=made_scaled(r.depth, gt, m),
                                linear_iterations=int(r.linear_iterations.sum())))
                print(rec[-1], flush=True)
    else:
        print(f"no DiLiGenT folder at {data}: skipped")
    if not args.skip_person:
        for size in map(int, args.sizes.split(",")):
            R, cam = person(size)
            for solver in SOLVERS:
                kw = dict(pixel_size=cam.pixel_size, k=2.0, max_iter=100, tol=1e-4, solver=solver, nonpositive="clamp")
                t = time.perf_counter()
                rf = bilateral_integration(R.normal_front, R.mask, **kw)
                rb = integrate_back(R.normal_back, R.mask, **kw)
                sec = time.perf_counter() - t
                made = 1000 * 0.5 * (made_offset(rf.depth, R.depth_front, R.mask) + made_offset(rb.depth, R.depth_back, R.mask))
                rec.append(dict(case=f"person{size}", method=solver, pixels=2 * int(R.mask.sum()),
                                iterations=f"{rf.iterations}+{rb.iterations}", seconds=sec, made_mm=made,
                                linear_iterations=int(rf.linear_iterations.sum() + rb.linear_iterations.sum())))
                print(rec[-1], flush=True)
    cols = ("case", "method", "pixels", "iterations", "linear_iterations", "seconds", "made_mm")
    print_table(rec, cols, title="bilateral normal integration (k=2, max_iter=100, tol=1e-4)")
    fits = {}
    for solver in SOLVERS:
        pr = [r for r in rec if r["case"].startswith("person") and r["method"] == solver]
        if len(pr) >= 2:
            p = np.polyfit(np.log([r["pixels"] for r in pr]), np.log([r["seconds"] for r in pr]), 1)[0]
            fits[solver] = float(p)
            print(f"{solver}: time ~ pixels^{p:.2f}")
    speed = {}
    for case in sorted({r["case"] for r in rec}):
        by = {r["method"]: r for r in rec if r["case"] == case}
        if len(by) == 2:
            speed[case] = by["cg-jacobi"]["seconds"] / by["amg"]["seconds"]
            print(f"{case}: amg {speed[case]:.1f}x faster, MADE {by['amg']['made_mm']:.4f} vs {by['cg-jacobi']['made_mm']:.4f}")
    write_results("integration", rec, extra={"time_exponent": fits, "speedup": speed})


if __name__ == "__main__":
    main()
