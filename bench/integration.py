"""Benchmark of bilateral normal integration: solvers ``cg-jacobi`` (baseline), ``amg`` (default),
``cg-jacobi-c`` (the baseline's iteration, compiled) and ``amg-jacobi`` (amg first solve, then the
baseline's, compiled; see :mod:`stages.depth.solvers`), in one run. ``NAME@2`` is that solver with
two threads (the compiled kernel's; everything else keeps one).

Cases: the DiLiGenT objects of ``--data`` (default ``../shared/data/diligent``; perspective, K.txt;
MADE as the data README computes it: median-ratio scaling, then mean |error| in mm) and the
front + back normal maps of a synthetic person rendered with ``stages.common.render`` from
``data/synthetic/meshes/p00_skirt.ply`` at 256^2, 512^2, 1024^2 (orthographic; the depth error is
offset-aligned per map: est + median(gt - est), in mm), integrated as the depth stage does (one
integrator for the front map and the negated back map). On the person the default solver is also
run with ``coarse_to_fine=2`` (method ``amg+c2f``, for information).

Timing: every case is run ``--repeat`` times per solver, interleaved (baseline, default, baseline,
...), and the best time is kept (other work shares this machine; the load average before and
after is recorded). BLAS/OpenMP threads default to 1 (``OMP_NUM_THREADS`` etc. set before numpy is
imported, unless already set: run with ``OMP_NUM_THREADS=2 OPENBLAS_NUM_THREADS=2`` to measure the
other way; the JSON records the setting). Prints a table, writes ``bench/results/integration.json``
(records: case, method, pixels, iterations, linear_iterations, seconds, seconds_all, made_mm) and
fits time ~ pixels^p per solver on the person.

    .venv/bin/python -m bench.integration [--data DIR] [--sizes 256,512,1024] [--repeat 3]
                                          [--skip-person] [--skip-diligent] [--name integration]
    .venv/bin/python -m bench.integration --icon [--icon-solvers amg,cg-jacobi-c] [--name integration_icon]

``--base REV`` (default ``8b98569``, the base of issue 15's second ``cg-jacobi-c`` target; ``--base
none``: off): after the DiLiGenT cases above, ``cg-jacobi-c`` and ``cg-jacobi-c@2`` of revision
REV against those of the working tree, on the same DiLiGenT objects. REV's code is checked out
with ``git worktree add --detach`` into a temporary folder (removed at the end); each side runs in
a worker process of its own (``python -m bench.integration --worker TREE``: this file, with TREE's
``stages`` imported, so the two kernels and their Python modules never meet), warmed up first, and
the runs alternate base, new, base, ... ``--repeat`` times per case (best kept). Prints base s,
new s, ratio, the time inside the solver's ``solve`` in those runs (base, new, ratio), MADE base /
new (mm, 6 digits) and IRLS / CG iterations base / new per object and thread count, with the
totals over the objects; the rows go into the JSON under
``base_comparison``. ``--base-only``: only this comparison (no other solver, no person).

    .venv/bin/python -m bench.integration --base-only [--base 8b98569] [--repeat 5]

``--icon`` (instead of the above): the front + back maps of the 8 bundled people at 512^2 as an
image-format tool writes them (ICON / ECON ``normal_F`` / ``normal_B``): rendered at 2x,
``(n + 1) / 2`` on black averaged over each pixel's 2 x 2 footprint (the anti-aliased rim),
quantised to 8 bits, decoded as ``v / 255 * 2 - 1`` and **not** renormalised, mask = any
coverage; against the float maps of the 512^2 render. Methods: ``float``; ``8bit`` (the default
``rim_tol``: the rim left out); ``8bit-rim`` (``rim_tol=0``: the rim integrated, as before);
``quantised`` (the float maps quantised to 8 bits, no blend, float mask: quantisation alone).
Depth error: offset-aligned MADE against the 512^2 render's depth, in pixels, over the pixels
both the render and the method cover. Integrated as the depth stage does (front map, negated back
map, one integrator). Records per (person, method, solver): seconds (best of ``--repeat``,
methods interleaved), IRLS iterations, CG iterations, pixels left out as rim, MADE; prints the
totals and the 8-bit / float time ratio per solver.
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import print_table, write_results

ROOT = Path(__file__).resolve().parents[1]
SOLVERS = ("cg-jacobi", "amg", "cg-jacobi-c", "cg-jacobi-c@2", "amg-jacobi", "amg-jacobi@2")
PUBLISHED = {"bear": 0.334, "buddha": 1.098, "cat": 0.074, "pot2": 0.220}   # ../shared/data/README.md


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


PEOPLE = ("p00_skirt", "p01_dress", "p02_trousers", "p03_across", "p04_hips", "p05_walk_skirt", "p06_dress_top",
          "p07_random")


def icon_maps(name: str, size: int = 512):
    """Float and ICON-style 8-bit maps of a bundled person (see the module docstring, ``--icon``).

    Returns (render at size, camera, {"8bit": (front, back, mask), "quantised": (...)}).
    """
    from pipeline.camera import Camera
    from pipeline.io import load_mesh
    from stages.common.render import Renderer

    mesh = load_mesh(ROOT / f"data/synthetic/meshes/{name}.ply")
    r = Renderer(mesh.V, mesh.F)
    cam = Camera.look_from_front(size, size, mesh.V.min(0), mesh.V.max(0))
    R = r.render(cam)
    R2 = r.render(Camera.look_from_front(2 * size, 2 * size, mesh.V.min(0), mesh.V.max(0)))

    def image_format(n2, m2):
        img = np.where(m2[..., None], (n2 + 1.0) * 0.5, 0.0).reshape(size, 2, size, 2, 3).mean(axis=(1, 3))
        q = np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)
        return q.astype(np.float32) / 255.0 * 2.0 - 1.0

    cover = R2.mask.reshape(size, 2, size, 2).any(axis=(1, 3))
    quant = lambda n: np.where(R.mask[..., None], np.round((n + 1.0) * 0.5 * 255.0) / 255.0 * 2.0 - 1.0, 0.0)  # noqa: E731
    maps = {"8bit": (image_format(R2.normal_front, R2.mask), image_format(R2.normal_back, R2.mask), cover),
            "quantised": (quant(R.normal_front), quant(R.normal_back), R.mask)}
    return R, cam, maps


def icon_bench(solvers: list[str], repeat: int, people=PEOPLE) -> list[dict]:
    """The ``--icon`` records (see the module docstring)."""
    from stages.depth import BilateralIntegrator, integrate_back

    rec = []
    for name in people:
        R, cam, maps = icon_maps(name)
        cases = {"float": (R.normal_front, R.normal_back, R.mask, None), "8bit": maps["8bit"] + (None,),
                 "8bit-rim": maps["8bit"] + (0.0,), "quantised": maps["quantised"] + (None,)}
        for solver in solvers:
            def both(method):
                nf, nb, mask, rim_tol = cases[method]
                kw = dict(k=2.0, max_iter=100, tol=1e-4, nonpositive="clamp")
                if rim_tol is not None:
                    kw["rim_tol"] = rim_tol
                integ = BilateralIntegrator(mask, pixel_size=cam.pixel_size)
                return (integ.integrate(nf, solver=solver_for(solver), **kw),
                        integrate_back(nb, mask, integrator=integ, pixel_size=cam.pixel_size,
                                       solver=solver_for(solver), **kw))
            runs = _timed(both, list(cases), repeat)
            for method, (best, allt, (rf, rb)) in runs.items():
                made = 0.5 * (made_offset(rf.depth, R.depth_front, R.mask) + made_offset(rb.depth, R.depth_back, R.mask))
                rec.append(dict(case=name, method=method, solver=solver, pixels=2 * int(cases[method][2].sum()),
                                iterations=rf.iterations + rb.iterations,
                                linear_iterations=int(rf.linear_iterations.sum() + rb.linear_iterations.sum()),
                                rim=rf.n_rim + rb.n_rim, clamped=rf.n_clamped + rb.n_clamped, seconds=best,
                                seconds_all=allt, made_px=made / cam.pixel_size))
                print(rec[-1], flush=True)
    return rec


def solver_for(method: str):
    """A fresh solver for a method name: a solver of ``stages.depth``, ``NAME@T`` for T threads."""
    from stages.depth import make_solver
    name, _, threads = method.partition("@")
    return make_solver(name, threads=int(threads)) if threads else make_solver(name)


def _loadavg() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


def _timed(fn, methods, repeat):
    """Run fn(method) ``repeat`` times per method, interleaved; -> {method: (best seconds, all, result)}."""
    out = {}
    for _ in range(repeat):
        for m in methods:
            t = time.perf_counter()
            r = fn(m)
            sec = time.perf_counter() - t
            best, allt, _ = out.get(m, (np.inf, [], None))
            out[m] = (min(best, sec), allt + [round(sec, 4)], r)
    return out


BASE = "8b98569"
BASE_SOLVERS = ("cg-jacobi-c", "cg-jacobi-c@2")
PYTHON = str(ROOT / ".venv" / "bin" / "python") if (ROOT / ".venv" / "bin" / "python").is_file() else sys.executable


def worker(tree: str) -> None:
    """``--worker TREE``: integrate DiLiGenT objects with TREE's ``stages.depth``, one request a line.

    Reads JSON lines ``{"obj": path, "solver": name}`` from stdin, answers each with one JSON line
    ``{"seconds", "made_mm", "iterations", "linear_iterations", "pixels"}``; the first request
    and every object's first use also warm up (data loaded and one untimed run per solver).
    """
    sys.path.insert(0, tree)
    for name in [m for m in sys.modules if m == "stages" or m.startswith("stages.")]:
        del sys.modules[name]
    from stages.depth import bilateral_integration, make_solver

    def solver(method):
        name, _, threads = method.partition("@")
        return make_solver(name, threads=int(threads)) if threads else make_solver(name)

    cache: dict = {}
    for line in sys.stdin:
        req = json.loads(line)
        if req["obj"] not in cache:
            cache[req["obj"]] = load_diligent(Path(req["obj"]))
        n, m, K, gt = cache[req["obj"]]
        kw = dict(K=K, k=2.0, max_iter=100, tol=1e-4, nonpositive="clamp")
        if req.get("warm"):
            bilateral_integration(n, m, solver=solver(req["solver"]), **kw)
        sv, inside = solver(req["solver"]), [0.0]
        solve = sv.solve

        def timed_solve(*a, **k):
            t0 = time.perf_counter()
            try:
                return solve(*a, **k)
            finally:
                inside[0] += time.perf_counter() - t0

        sv.solve = timed_solve
        t = time.perf_counter()
        r = bilateral_integration(n, m, solver=sv, **kw)
        sec = time.perf_counter() - t
        print(json.dumps(dict(seconds=sec, solve_seconds=inside[0], made_mm=made_scaled(r.depth, gt, m),
                              iterations=int(r.iterations), linear_iterations=int(r.linear_iterations.sum()),
                              pixels=int(m.sum()))), flush=True)


class _Worker:
    """A ``--worker`` process on one tree (see :func:`worker`)."""

    def __init__(self, tree: Path):
        env = dict(os.environ)
        env["PYTHONPATH"] = str(ROOT)
        self.proc = subprocess.Popen(["nice", "-n", "10", PYTHON, "-m", "bench.integration", "--worker", str(tree)],
                                     cwd=ROOT, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def run(self, obj: Path, solver: str, warm: bool = False) -> dict:
        self.proc.stdin.write(json.dumps({"obj": str(obj), "solver": solver, "warm": warm}) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"worker {self.proc.args} ended (rc {self.proc.poll()})")
        return json.loads(line)

    def close(self) -> None:
        if self.proc.stdin:
            self.proc.stdin.close()
        try:
            self.proc.wait(60)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def base_comparison(rev: str, data: Path, repeat: int, solvers=BASE_SOLVERS) -> list[dict]:
    """``--base REV``: the rows of the base / new comparison (see the module docstring)."""
    objs = sorted(p for p in data.iterdir() if (p / "normal_map.png").is_file())
    with tempfile.TemporaryDirectory(prefix="bench-integration-") as tmp:
        where = Path(tmp) / "base"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "--force", str(where), rev],
                       check=True, capture_output=True, text=True)
        sides = {}
        try:
            sides = {"base": _Worker(where), "new": _Worker(ROOT)}
            runs: dict = {}
            for obj in objs:
                for s in solvers:
                    for side, w in sides.items():
                        runs[(obj.name, s, side)] = [w.run(obj, s, warm=True)]
            for _ in range(repeat - 1):
                for obj in objs:
                    for s in solvers:
                        for side, w in sides.items():
                            runs[(obj.name, s, side)].append(w.run(obj, s))
        finally:
            for w in sides.values():
                w.close()
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(where)], capture_output=True)
    rows = []
    for s in solvers:
        tot = {"base": 0.0, "new": 0.0, "base_solve": 0.0, "new_solve": 0.0}
        for obj in objs:
            row = dict(case=obj.name, method=s, base_rev=rev)
            for side in ("base", "new"):
                rr = runs[(obj.name, s, side)]
                best = min(rr, key=lambda r: r["seconds"])
                tot[side] += best["seconds"]
                tot[f"{side}_solve"] += best["solve_seconds"]
                row[f"{side}_s"] = best["seconds"]
                row[f"{side}_solve_s"] = best["solve_seconds"]
                row[f"{side}_all"] = [round(r["seconds"], 4) for r in rr]
                row[f"made_{side}"] = f"{rr[-1]['made_mm']:.6f}"
                row[f"irls_{side}"] = rr[-1]["iterations"]
                row[f"cg_{side}"] = rr[-1]["linear_iterations"]
            row["ratio"] = row["base_s"] / row["new_s"]
            row["solve_ratio"] = row["base_solve_s"] / row["new_solve_s"]
            row["same"] = (row["made_base"] == row["made_new"] and row["irls_base"] == row["irls_new"]
                           and row["cg_base"] == row["cg_new"])
            rows.append(row)
        rows.append(dict(case="total", method=s, base_rev=rev, base_s=tot["base"], new_s=tot["new"],
                         ratio=tot["base"] / tot["new"], base_solve_s=tot["base_solve"], new_solve_s=tot["new_solve"],
                         solve_ratio=tot["base_solve"] / tot["new_solve"],
                         same=all(r["same"] for r in rows if r["method"] == s and r["case"] != "total")))
    return rows


def _print_base(rows: list[dict], rev: str, repeat: int, load: tuple) -> None:
    table = [dict(r, made=f"{r['made_base']} / {r['made_new']}" if "made_base" in r else "",
                  irls=f"{r['irls_base']} / {r['irls_new']}" if "irls_base" in r else "",
                  cg=f"{r['cg_base']} / {r['cg_new']}" if "cg_base" in r else "") for r in rows]
    print_table(table, ("case", "method", "base_s", "new_s", "ratio", "base_solve_s", "new_solve_s", "solve_ratio",
                        "made", "irls", "cg", "same"),
                title=f"cg-jacobi-c: base {rev} against the working tree (best of {repeat}, alternating; *_solve_s: "
                      f"the time inside the solver's solve in that run; MADE mm base / new; IRLS and CG iterations "
                      f"base / new; load {load[0]} -> {load[1]})")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(ROOT.parent / "shared/data/diligent"))
    ap.add_argument("--sizes", default="256,512,1024")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--skip-person", action="store_true")
    ap.add_argument("--skip-diligent", action="store_true")
    ap.add_argument("--name", default=None, help="results file bench/results/<name>.json (default integration, "
                                                 "integration_icon with --icon)")
    ap.add_argument("--icon", action="store_true", help="the 8-bit image-format maps of the bundled people instead")
    ap.add_argument("--icon-solvers", default="amg,cg-jacobi-c")
    ap.add_argument("--base", default=BASE, help="revision whose cg-jacobi-c is compared with the working tree's on "
                                                 f"DiLiGenT (default {BASE}; 'none': no comparison)")
    ap.add_argument("--base-only", action="store_true", help="only the --base comparison")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args.worker)
        return
    from stages.depth import BilateralIntegrator, bilateral_integration, integrate_back
    if args.base_only:
        if args.base == "none":
            ap.error("--base-only needs a --base revision")
        load_before = _loadavg()
        rows = base_comparison(args.base, Path(args.data), args.repeat)
        load_after = _loadavg()
        _print_base(rows, args.base, args.repeat, (load_before, load_after))
        write_results(args.name or "integration", [], extra={"base_comparison": rows, "load_before": load_before,
                                                             "load_after": load_after,
                                                             "omp_num_threads": os.environ.get("OMP_NUM_THREADS")})
        return
    if args.icon:
        load_before = _loadavg()
        solvers = args.icon_solvers.split(",")
        for s in solvers:     # warm-up outside the timings
            warm = np.zeros((32, 32, 3))
            warm[..., 2] = 1.0
            bilateral_integration(warm, np.ones((32, 32), bool), solver=solver_for(s))
        rec = icon_bench(solvers, args.repeat)
        load_after = _loadavg()
        print_table(rec, ("case", "method", "solver", "iterations", "linear_iterations", "rim", "seconds", "made_px"),
                    title=f"8-bit image-format maps against float maps, 512^2 (best of {args.repeat}; load "
                          f"{load_before} -> {load_after})")
        totals = {}
        for r in rec:
            t = totals.setdefault((r["solver"], r["method"]), {"seconds": 0.0, "iterations": 0, "linear_iterations": 0,
                                                               "made_px": 0.0, "n": 0})
            for k in ("seconds", "iterations", "linear_iterations", "made_px"):
                t[k] += r[k]
            t["n"] += 1
        summary = []
        for (solver, method), t in totals.items():
            base = totals[(solver, "float")]["seconds"]
            summary.append(dict(solver=solver, method=method, seconds=t["seconds"], ratio_to_float=t["seconds"] / base,
                                iterations=t["iterations"], linear_iterations=t["linear_iterations"],
                                mean_made_px=t["made_px"] / t["n"]))
        print_table(summary, ("solver", "method", "seconds", "ratio_to_float", "iterations", "linear_iterations",
                              "mean_made_px"), title="totals over the people")
        write_results(args.name or "integration_icon", rec, extra={"summary": summary, "load_before": load_before,
                                                                  "load_after": load_after,
                                                                  "omp_num_threads": os.environ.get("OMP_NUM_THREADS")})
        return
    args.name = args.name or "integration"
    threads = os.environ.get("OMP_NUM_THREADS")
    load_before = _loadavg()
    rec = []
    # warm-up (imports of scipy/pyamg parts, first-call costs) outside the timings
    warm = np.zeros((32, 32, 3))
    warm[..., 2] = 1.0
    for s in SOLVERS:
        bilateral_integration(warm, np.ones((32, 32), bool), solver=solver_for(s))
    data = Path(args.data)
    if data.is_dir() and not args.skip_diligent:
        for obj in sorted(p for p in data.iterdir() if (p / "normal_map.png").is_file()):
            n, m, K, gt = load_diligent(obj)
            runs = _timed(lambda s: bilateral_integration(n, m, K=K, k=2.0, max_iter=100, tol=1e-4,
                                                          solver=solver_for(s), nonpositive="clamp"),
                          SOLVERS, max(1, args.repeat - 1))
            for s, (best, allt, r) in runs.items():
                rec.append(dict(case=obj.name, method=s, pixels=int(m.sum()), iterations=r.iterations,
                                linear_iterations=int(r.linear_iterations.sum()), seconds=best, seconds_all=allt,
                                made_mm=made_scaled(r.depth, gt, m), published_mm=PUBLISHED.get(obj.name)))
                print(rec[-1], flush=True)
    elif not args.skip_diligent:
        print(f"no DiLiGenT folder at {data}: skipped")
    base_rows = []
    if data.is_dir() and not args.skip_diligent and args.base != "none":
        load0 = _loadavg()
        base_rows = base_comparison(args.base, data, args.repeat)
        _print_base(base_rows, args.base, args.repeat, (load0, _loadavg()))
    if not args.skip_person:
        for size in map(int, args.sizes.split(",")):
            R, cam = person(size)
            methods = SOLVERS + ("amg+c2f",)

            def both(method):
                name, c2f = method.split("+")[0], (2 if method.endswith("c2f") else 0)
                kw = dict(k=2.0, max_iter=100, tol=1e-4, nonpositive="clamp", coarse_to_fine=c2f)
                integ = BilateralIntegrator(R.mask, pixel_size=cam.pixel_size)   # as the depth stage does
                # a fresh solver per map, as the stage's solver name gives (solvers keep state)
                return (integ.integrate(R.normal_front, solver=solver_for(name), **kw),
                        integrate_back(R.normal_back, R.mask, integrator=integ, solver=solver_for(name), **kw))

            runs = _timed(both, methods, args.repeat if size <= 512 else 1)
            for s, (best, allt, (rf, rb)) in runs.items():
                made = 1000 * 0.5 * (made_offset(rf.depth, R.depth_front, R.mask) + made_offset(rb.depth, R.depth_back, R.mask))
                rec.append(dict(case=f"person{size}", method=s, pixels=2 * int(R.mask.sum()),
                                iterations=f"{rf.iterations}+{rb.iterations}",
                                linear_iterations=int(rf.linear_iterations.sum() + rb.linear_iterations.sum()),
                                seconds=best, seconds_all=allt, made_mm=made))
                print(rec[-1], flush=True)
    load_after = _loadavg()
    cols = ("case", "method", "pixels", "iterations", "linear_iterations", "seconds", "made_mm", "published_mm")
    print_table(rec, cols, title=f"bilateral normal integration (k=2, max_iter=100, tol=1e-4; best of "
                                 f"{args.repeat}; OMP_NUM_THREADS={threads}; load {load_before} -> {load_after})")
    fits = {}
    for solver in SOLVERS + ("amg+c2f",):
        pr = [r for r in rec if r["case"].startswith("person") and r["method"] == solver]
        if len(pr) >= 2:
            p = np.polyfit(np.log([r["pixels"] for r in pr]), np.log([r["seconds"] for r in pr]), 1)[0]
            fits[solver] = float(p)
            print(f"{solver}: time ~ pixels^{p:.2f}")
    speed = {}
    for case in sorted({r["case"] for r in rec}):
        by = {r["method"]: r for r in rec if r["case"] == case}
        if "cg-jacobi" not in by:
            continue
        c = by["cg-jacobi"]
        for m, a in by.items():
            if m == "cg-jacobi":
                continue
            speed[f"{case}/{m}"] = c["seconds"] / a["seconds"]
            print(f"{case}: {m} {speed[f'{case}/{m}']:.1f}x faster than cg-jacobi, MADE {a['made_mm']:.4f} vs "
                  f"{c['made_mm']:.4f} ({100 * (a['made_mm'] / c['made_mm'] - 1):+.1f} %)")
    if base_rows:
        _print_base(base_rows, args.base, args.repeat, (load_before, load_after))
    write_results(args.name, rec, extra={"time_exponent": fits, "speedup": speed, "omp_num_threads": threads,
                                             "load_before": load_before, "load_after": load_after,
                                             "base_comparison": base_rows})


if __name__ == "__main__":
    main()
