"""Benchmark of the ``complete`` stage: exact manifold harmonics against the fast filter.

Main case (default ``--case real``): one bundled person of the ``synthetic`` dataset run
through the real pipeline at 512^2 (prepare -> normals -> depth -> stitch -> interpolate); the
benchmark reads its ``interpolate/interpolated.ply`` (found with ``python -m pipeline show``,
built with ``python -m pipeline run synthetic --until interpolate --only NAME`` if missing) and
measures against the scan ``prepare/gt.ply`` (world frame; the mesh is moved there with
``Camera.load(interpolate/camera.json).to_world``). ``--case person_like`` is the analytic
stand-in of ``stages.complete.synthetic.person_like`` (truth = the ellipsoid union).

Every completion (L, M + k-band reconstruction + Laplacian editing + bulge test, i.e. the
``ours`` variant) runs in a fresh spawned process with one BLAS thread and a hard timeout, so
``seconds`` and ``peak_mb`` (peak resident memory of that process, mesh loading included) are
its own. ``exact`` is tried for increasing k (``--exact-k``); a k whose time, extrapolated
linearly from the last finished one, exceeds twice the timeout is recorded as skipped.

Columns
-------
seconds               completion time (mesh loading excluded; ``load_s`` holds it)
chamfer_to_exact_cm   symmetric vertex-to-surface Chamfer of ``ours`` against ``exact`` ours at
                      the same k over the whole mesh, x100: 0.5 (mean_i d(a_i, B) + mean_j
                      d(b_j, A)), exact point-to-triangle distances
                      (``stages.evaluate.distance.point_mesh_distance``); non-interpolated
                      vertices are identical in both, so they add zeros
chamfer_region_cm     the same means taken over the interpolated vertices only (stricter)
max_move_cm           largest vertex displacement between the two (same connectivity)
scan_cm / direct_scan_cm   mean distance of the interpolated vertices of ``ours`` / ``direct``
                      to the scan surface after the anchor ICP of :class:`Truth` (real case)
                      or to the true surface (person_like); ``scan_raw_cm`` without the ICP
scan_chamfer_cm       whole-surface Chamfer of ``ours`` to the aligned scan (10 000 samples)
normal_err, side_normal_err   DESIGN §4 normal-image error of ``ours`` (aligned) against the scan:
                      all 4 views / the right + left views, where the completed region shows
direct_side_normal_err  the same for ``direct``
scan_p90_cm           90th percentile of the same for ``ours``
reset                 vertices reset by the bulge test

    .venv/bin/python -m bench.complete                      # real p00_skirt, all parts
    .venv/bin/python -m bench.complete --exact-k 200 --no-sweep
    .venv/bin/python -m bench.complete --case person_like --exact-k 100 300
    .venv/bin/python -m bench.complete --reuse --interpolate-dir cache/interpolate/<key>   # re-analyse a pinned build
    .venv/bin/python -m bench.complete --append --exact-k 200    # add the current build's case to the results
    .venv/bin/python -m bench.complete --intersections --interpolate-dir cache/interpolate/<key>

``--intersections`` times the self-intersection check alone (issue 15) on that interpolated
mesh, in this process: pymeshlab on the whole mesh (the reference) against the compiled
prefilter + pymeshlab on its candidates (:mod:`stages.common.intersect`, 1 and 2 threads),
on the clean mesh and on the ``ours`` edit before the repair (moved faces active), and the
whole repair (:func:`stages.complete.untangle.untangle`) with each check; best of
``--repeat``, the selections / repaired meshes compared (``same``). Writes
``bench/results/complete_intersect.json``.

Finished completions are kept in /tmp/bench_complete/<dataset>_<sample>_<interpolate key>_* so
``--reuse`` never mixes meshes; ``runs`` in the JSON holds each case's load averages
(``timing_loadavg``: under which the completions were timed), inputs and anchor ICP.
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"  # before numpy; spawned children inherit it

import argparse  # noqa: E402
import json  # noqa: E402
import multiprocessing as mp  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from bench.common import print_table, write_results  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
RUNS = Path("/tmp/bench_complete")


# --------------------------------------------------------------------------- cases
def artifacts(dataset: str, sample: str, build: bool = True) -> dict[str, Path]:
    """``stage/artifact -> path`` of one sample, building it up to ``interpolate`` if needed."""
    def show():
        r = subprocess.run([sys.executable, "-m", "pipeline", "show", dataset, sample], cwd=ROOT,
                           capture_output=True, text=True, check=True)
        return dict(line.split("\t", 1) for line in r.stdout.splitlines() if "\t" in line)
    paths = show()
    if "interpolate/interpolated.ply" not in paths and build:
        subprocess.run([sys.executable, "-m", "pipeline", "run", dataset, "--until", "interpolate",
                        "--only", sample], cwd=ROOT, check=True)
        paths = show()
    if "interpolate/interpolated.ply" not in paths:
        raise SystemExit(f"{dataset}/{sample}: interpolate/interpolated.ply not built")
    return {k: Path(v) for k, v in paths.items()}


def load_case(spec: dict):
    """(V, F, region) of the case ``spec`` ({"kind": "real", "ply": ...} or person_like)."""
    if spec["kind"] == "real":
        from pipeline.io import read_ply

        m = read_ply(spec["ply"])
        return np.asarray(m.V, np.float64), np.asarray(m.F, np.int64), np.asarray(m.vertex["interpolated"]) > 0
    from stages.complete.synthetic import person_like

    c = person_like(size=spec["size"])
    return c.V, c.F, c.interpolated


def _truth_distance(X):
    from stages.complete.synthetic import _PERSON

    ds = []
    for cc, aa in _PERSON:
        cc, aa = np.asarray(cc), np.asarray(aa)
        q = (((X - cc) / aa) ** 2).sum(1)
        g = np.linalg.norm(2 * (X - cc) / aa ** 2, axis=1)
        ds.append((q - 1) / g)
    return np.abs(np.min(ds, axis=0))


class Truth:
    """Distance of camera-frame points to the true surface (scan or analytic), in metres.

    Real case: the depth maps of ``depth`` carry a free offset per side (zero-mean z, no prior),
    so the front and back sit ~5 cm off the scan; ``aligned`` applies first the rigid ICP
    (``stages.evaluate.metrics.icp_rigid``) that fits the *anchors* (the non-interpolated front
    and back vertices, identical in every variant) to the scan, so one transform serves all.
    """

    def __init__(self, spec: dict, paths: dict[str, Path] | None, anchors: np.ndarray | None = None):
        self.spec = spec
        self.T = np.eye(4)
        if spec["kind"] == "real":
            from pipeline.camera import Camera
            from pipeline.io import read_ply
            from stages.evaluate.metrics import icp_rigid

            self.cam = Camera.load(paths["interpolate/camera.json"])
            g = read_ply(paths["prepare/gt.ply"])
            self.gV, self.gF = np.asarray(g.V, np.float64), np.asarray(g.F, np.int64)
            if anchors is not None:
                self.T = icp_rigid(self.cam.to_world(anchors), self.gV, self.gF, iterations=50, n_points=5000)

    def world(self, X, aligned=True):
        W = self.cam.to_world(X)
        return W @ self.T[:3, :3].T + self.T[:3, 3] if aligned else W

    def __call__(self, X: np.ndarray, aligned: bool = True) -> np.ndarray:
        if self.spec["kind"] != "real":
            return _truth_distance(X)
        from stages.evaluate.distance import point_mesh_distance

        return point_mesh_distance(self.world(X, aligned), self.gV, self.gF).distance

    def normal_error(self, V, F) -> tuple[float, float] | tuple[None, None]:
        """DESIGN §4 normal-image error against the scan: 4 views, and the right + left views only."""
        if self.spec["kind"] != "real":
            return None, None
        from stages.evaluate import metrics as M

        if not hasattr(self, "_img_gt"):
            self._cams = M.view_cameras(self.gV.min(0), self.gV.max(0), size=512)
            self._img_gt = M.normal_images(self.gV, self.gF, self._cams)
        img = M.normal_images(self.world(V), F, self._cams)
        return M.normal_image_error(img, self._img_gt), M.normal_image_error(img[[1, 3]], self._img_gt[[1, 3]])

    def chamfer_cm(self, V, F, n=10000) -> float | None:
        """Whole-surface Chamfer to the aligned scan (evaluate's kernel, ``n`` samples, seed 0), cm."""
        if self.spec["kind"] != "real":
            return None
        from stages.evaluate.metrics import surface_distances

        return 100 * surface_distances(self.gV, self.gF, self.world(V), F, n_samples=n).chamfer


# --------------------------------------------------------------------------- one completion per process
def _job(spec: dict, method: str, k: int, rel_width: float, band: int, thr_rel: float, out: str) -> None:
    from stages.complete.editing import bulge_reset, complete_region
    from stages.complete.laplacian import cotan_laplacian, mean_edge_length, surface_area
    from stages.complete.stage import band_limit

    t0 = time.perf_counter()
    la0 = os.getloadavg()
    V, F, region = load_case(spec)
    t1 = time.perf_counter()
    L, M = cotan_laplacian(V, F)
    t2 = time.perf_counter()
    s = band_limit(V, L, M, k, method, surface_area(V, F), band=band, rel_width=rel_width)
    t3 = time.perf_counter()
    Y = complete_region(V, F, L, region, s.Xk, None).V            # eq. 7, before the bulge test
    h = mean_edge_length(V, F)
    ours, reset, plane = bulge_reset(Y, F, region, thr_rel * h)
    t4 = time.perf_counter()
    info = dict(load_s=t1 - t0, laplacian_s=t2 - t1, spectral_s=t3 - t2, editing_s=t4 - t3, seconds=t4 - t1,
                peak_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, reset=int(len(reset)),
                mean_edge=h, loadavg_start=la0, loadavg_end=os.getloadavg(), lambda_k=float(s.eigenvalues[-1]) if len(s.eigenvalues) else None,
                **{a: b for a, b in s.info.items() if a != "damping"})
    np.savez(out + ".npz", Xk=s.Xk, Y=Y, ours=ours, plane=plane, eigenvalues=s.eigenvalues)
    Path(out + ".json").write_text(json.dumps(info, default=float))


def run_one(spec, tag, method, k, timeout, rel_width=0.1, band=200, thr_rel=0.5, reuse=False) -> dict:
    """Run :func:`_job` in a fresh process; returns its info (+ arrays) or a status record."""
    RUNS.mkdir(exist_ok=True)
    out = str(RUNS / f"{tag}_{method}_rw{rel_width}_k{k}")
    if not (reuse and Path(out + ".json").is_file()):
        for ext in (".npz", ".json"):
            Path(out + ext).unlink(missing_ok=True)
        p = mp.get_context("spawn").Process(target=_job, args=(spec, method, k, rel_width, band, thr_rel, out))
        t0 = time.perf_counter()
        p.start()
        p.join(timeout)
        if p.is_alive():
            p.terminate()
            p.join(10)
            if p.is_alive():
                p.kill()
                p.join()
            print(f"  {method} k={k}: killed after {time.perf_counter() - t0:.0f} s (timeout {timeout} s)", flush=True)
            return {"status": f"timeout {timeout:.0f} s", "seconds": None}
        if p.exitcode != 0:
            return {"status": f"failed (exit {p.exitcode})", "seconds": None}
    info = json.loads(Path(out + ".json").read_text())
    with np.load(out + ".npz") as z:
        info.update({a: z[a] for a in z.files})
    info["status"] = "ok"
    print(f"  {method} k={k}: {info['seconds']:.1f} s, {info['peak_mb']:.0f} MB", flush=True)
    return info


# --------------------------------------------------------------------------- comparisons
def versus(A, B, F, region) -> dict:
    """Chamfer (whole mesh and interpolated vertices) and max move between two same-topology meshes, cm."""
    from stages.evaluate.distance import point_mesh_distance

    dA = point_mesh_distance(A[region], B, F).distance
    dB = point_mesh_distance(B[region], A, F).distance
    n = len(A)
    return dict(chamfer_to_exact_cm=100 * 0.5 * (dA.sum() + dB.sum()) / n,
                chamfer_region_cm=100 * 0.5 * (dA.mean() + dB.mean()),
                max_move_cm=100 * float(np.linalg.norm(A - B, axis=1).max()))


def old_run(old: dict) -> dict:
    """The run description of a results file written before ``runs`` existed."""
    return {"case": old["records"][0]["case"], "loadavg_start": old.get("loadavg_start"),
            "loadavg_end": old.get("loadavg_end"), "inputs": old.get("inputs"), "icp_to_scan": old.get("icp_to_scan")}



# --------------------------------------------------------------------------- self-intersection check
def _best(fn, repeat: int):
    """(best wall seconds, last result) of ``repeat`` calls of ``fn``."""
    best, out = np.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def bench_intersections(ply: Path, repeat: int) -> list[dict]:
    """Rows of ``--intersections`` (module docstring) for the interpolated mesh ``ply``."""
    from dataclasses import replace

    from pipeline.io import read_ply
    from stages.complete.editing import complete_region
    from stages.common.intersect import self_intersections
    from stages.complete.laplacian import cotan_laplacian, mean_edge_length, surface_area
    from stages.complete.stage import CompleteParams, band_limit
    from stages.complete.untangle import untangle

    m = read_ply(ply)
    V, F = np.asarray(m.V, np.float64), np.asarray(m.F, np.int64)
    edit = np.asarray(m.vertex["interpolated"]) > 0
    if "side" in m.vertex:
        edit &= np.asarray(m.vertex["side"]) != 3                     # the stage's default edit set
    p = replace(CompleteParams(), variants=("ours",))
    L, M = cotan_laplacian(V, F)
    Xk = band_limit(V, L, M, p.k, p.mode, surface_area(V, F), p.band, p.fast_rel_width, p.fast_damping).Xk
    h = mean_edge_length(V, F)
    Y = complete_region(V, F, L, edit, Xk, p.bulge_threshold * h, p.rows, p.bulge_fix, p.bulge_cap * h).V
    moved = np.any(Y != V, axis=1)[F].any(axis=1)
    rows = []
    for name, X, active in (("clean interpolated mesh", V, None), ("ours before the repair", Y, moved)):
        t_ref, ref = _best(lambda: self_intersections(X, F, native=False), repeat)
        for threads in (1, 2):
            os.environ["OMP_NUM_THREADS"] = str(threads)
            t_new, new = _best(lambda: self_intersections(X, F, active), repeat)
            rows.append(dict(case=name, faces=len(F), active=None if active is None else int(active.sum()),
                             threads=threads, intersecting=int(ref.sum()), reference_s=t_ref, prefilter_s=t_new,
                             ratio=t_ref / t_new, same=bool(np.array_equal(ref, new))))
    os.environ["OMP_NUM_THREADS"] = "1"
    t_ref, a = _best(lambda: untangle(Y, V, F, edit, local=False), 1)
    t_new, b = _best(lambda: untangle(Y, V, F, edit), repeat)
    rows.append(dict(case="untangle (whole-mesh checks vs prefilter)", faces=len(F), active=int(moved.sum()),
                     threads=1, intersecting=a.before, rounds=a.rounds, reference_s=t_ref, prefilter_s=t_new,
                     ratio=t_ref / t_new, same=bool(np.array_equal(a.V, b.V) and a.stats() == b.stats())))
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", choices=("real", "person_like"), default="real")
    ap.add_argument("--dataset", default="synthetic")
    ap.add_argument("--sample", default="p00_skirt")
    ap.add_argument("--size", type=int, default=512, help="person_like image size")
    ap.add_argument("--exact-k", type=int, nargs="*", default=[200, 500, 1000], help="exact k, tried in this order")
    ap.add_argument("--timeout", type=float, default=600.0, help="hard limit per exact process, s")
    ap.add_argument("--fast-k", type=int, nargs="*", default=[50, 100, 200, 400, 1000], help="fast-mode k sweep")
    ap.add_argument("--thresholds", type=float, nargs="*", default=[0.0, 0.25, 0.5, 1.0, 2.0],
                    help="bulge thresholds (mean edge lengths; 0 = off) tried on fast k=200")
    ap.add_argument("--reuse", action="store_true", help=f"reuse finished runs in {RUNS}")
    ap.add_argument("--interpolate-dir", default="", help="use this interpolate artifact folder instead of the current one")
    ap.add_argument("--append", action="store_true", help="keep the records of other cases already in the results file")
    ap.add_argument("--out", default="complete", help="results name (bench/results/<out>.json)")
    ap.add_argument("--intersections", action="store_true", help="time the self-intersection check alone (docstring)")
    ap.add_argument("--repeat", type=int, default=3, help="best of this many runs (--intersections)")
    a = ap.parse_args(argv)
    if a.intersections:
        ply = Path(a.interpolate_dir) / "interpolated.ply" if a.interpolate_dir else \
            artifacts(a.dataset, a.sample)["interpolate/interpolated.ply"]
        load0 = os.getloadavg()
        rows = bench_intersections(ply, a.repeat)
        load1 = os.getloadavg()
        print_table(rows, ["case", "faces", "active", "threads", "intersecting", "rounds", "reference_s", "prefilter_s",
                           "ratio", "same"],
                    title=f"self-intersection check, {a.sample}; best of {a.repeat}; load {load0} -> {load1}")
        write_results("complete_intersect", rows, extra={"ply": str(ply), "loadavg": [load0, load1]})
        return

    load0 = os.getloadavg()
    paths = None
    if a.case == "real":
        paths = artifacts(a.dataset, a.sample)
        if a.interpolate_dir:  # pin an earlier build (cache folder of the interpolate stage)
            d = Path(a.interpolate_dir)
            paths.update({"interpolate/interpolated.ply": d / "interpolated.ply", "interpolate/camera.json": d / "camera.json"})
            paths.pop("stitch/holed.ply", None)
        spec = {"kind": "real", "ply": str(paths["interpolate/interpolated.ply"])}
        key = paths["interpolate/interpolated.ply"].parent.name[:8]   # cache key: reused runs match their mesh
        tag = f"{a.dataset}_{a.sample}_{key}"
    else:
        spec = {"kind": "person_like", "size": a.size}
        tag = f"person_like_{a.size}"
    V, F, region = load_case(spec)
    n, npts = len(V), int(region.sum())
    truth = Truth(spec, paths, V[~region])
    case = (f"{a.sample} 512^2 pipeline {tag.rsplit('_', 1)[1]}" if a.case == "real" else f"person_like_{a.size}") + f" ({n} v, {npts} interp.)"
    print(f"case {case}; load average {load0}", flush=True)

    from stages.complete.editing import bulge_reset, plane_distance
    from stages.complete.laplacian import mean_edge_length

    h = mean_edge_length(V, F)
    dl = truth(V[region])
    sub = V[~region][:: max(1, (n - npts) // 20000)]
    anchors_cm, anchors_raw_cm = 100 * float(truth(sub).mean()), 100 * float(truth(sub, False).mean())
    print(f"anchors to scan: {anchors_raw_cm:.3f} cm raw, {anchors_cm:.3f} cm after ICP on the anchors", flush=True)
    base = dict(case=case, vertices=n, interpolated=npts)
    recs = [dict(base, method="linear", k=None, seconds=0.0, peak_mb=None, chamfer_to_exact_cm=None,
                 scan_cm=100 * dl.mean(), scan_p90_cm=100 * np.percentile(dl, 90), anchors_scan_cm=anchors_cm,
                 scan_raw_cm=100 * truth(V[region], False).mean(), anchors_scan_raw_cm=anchors_raw_cm,
                 scan_chamfer_cm=truth.chamfer_cm(V, F), status="ok")]
    recs[-1]["normal_err"], recs[-1]["side_normal_err"] = truth.normal_error(V, F)
    print(recs[-1], flush=True)

    def record(method, k, r, ref=None, extra=None):
        rec = dict(base, method=method, k=k, seconds=r.get("seconds"), peak_mb=r.get("peak_mb"),
                   chamfer_to_exact_cm=None, status=r["status"])
        if r["status"] == "ok":
            d, dd = truth(r["ours"][region]), truth(r["Xk"][region])
            rec.update(scan_cm=100 * d.mean(), scan_p90_cm=100 * np.percentile(d, 90), direct_scan_cm=100 * dd.mean(),
                       scan_raw_cm=100 * truth(r["ours"][region], False).mean(),
                       scan_chamfer_cm=truth.chamfer_cm(r["ours"], F), reset=r["reset"],
                       **dict(zip(("normal_err", "side_normal_err"), truth.normal_error(r["ours"], F))),
                       direct_side_normal_err=truth.normal_error(r["Xk"] * region[:, None] + V * ~region[:, None], F)[1],
                       **{c: r.get(c) for c in ("load_s", "laplacian_s", "spectral_s", "editing_s", "loadavg_start",
                                               "loadavg_end", "lambda_k",
                                               "bands", "cutoff", "degree")})
            if ref is not None and ref["status"] == "ok":
                rec.update(versus(r["ours"], ref["ours"], F, region))
                rec["direct_chamfer_region_cm"] = versus(r["Xk"], ref["Xk"], F, region)["chamfer_region_cm"]
        rec.update(extra or {})
        recs.append(rec)
        print({c: v for c, v in rec.items() if c != "case"}, flush=True)
        return rec

    # fast sweep first (cheap), then exact for increasing k, then every fast row against exact at its k
    fast = {k: run_one(spec, tag, "fast", k, a.timeout, reuse=a.reuse) for k in a.fast_k}
    exact, last = {}, None
    for k in a.exact_k:
        if last is not None and last[1] * k / last[0] > 2 * a.timeout:
            recs.append(dict(base, method="exact", k=k, seconds=None, peak_mb=None, chamfer_to_exact_cm=None,
                             status=f"skipped (predicted {last[1] * k / last[0]:.0f} s)"))
            print(recs[-1], flush=True)
            continue
        exact[k] = run_one(spec, tag, "exact", k, a.timeout, reuse=a.reuse)
        ok = exact[k]["status"] == "ok"
        record("exact", k, exact[k], extra={"chamfer_to_exact_cm": 0.0} if ok else None)
        last = (k, exact[k]["seconds"] if ok else a.timeout)
        if ok and k not in fast:
            fast[k] = run_one(spec, tag, "fast", k, a.timeout, reuse=a.reuse)
    for k in sorted(fast):
        record("fast", k, fast[k], ref=exact.get(k))

    # bulge threshold on the stage's default k, from the same pre-test edit
    if 200 in fast and fast[200]["status"] == "ok":
        Y = fast[200]["Y"]
        pd = fast[200]["plane"] / h
        anc = plane_distance(V, F, np.flatnonzero(~region)) / h
        print(f"plane distance / mean edge ({h * 100:.3f} cm): edited strip p50 {np.percentile(pd, 50):.3f} "
              f"p99 {np.percentile(pd, 99):.3f} p99.9 {np.percentile(pd, 99.9):.3f} max {pd.max():.3f}; "
              f"front/back p99 {np.percentile(anc, 99):.3f} p99.9 {np.percentile(anc, 99.9):.3f} max {anc.max():.3f}",
              flush=True)
        for t in a.thresholds:
            Z, hit, _ = bulge_reset(Y, F, region, t * h) if t > 0 else (Y, np.zeros(0), None)
            d = truth(Z[region])
            recs.append(dict(base, case=case + " threshold", method=f"fast thr={t}", k=200, seconds=None, peak_mb=None,
                             chamfer_to_exact_cm=None, status="ok", reset=int(len(hit)), scan_cm=100 * d.mean(),
                             scan_p90_cm=100 * np.percentile(d, 90), scan_max_cm=100 * d.max(),
                             side_normal_err=truth.normal_error(Z, F)[1],
                             plane_p99_rel=float(np.percentile(pd, 99)), plane_max_rel=float(pd.max()),
                             anchor_plane_p999_rel=float(np.percentile(anc, 99.9))))
            print({c: v for c, v in recs[-1].items() if c != "case"}, flush=True)

    load1 = os.getloadavg()
    timing_load = None
    prev = ROOT / "bench" / "results" / f"{a.out}.json"
    if a.reuse and prev.is_file():   # the loads under which the reused runs were timed
        old = json.loads(prev.read_text())
        timing_load = old.get("timing_loadavg") or [old.get("loadavg_start"), old.get("loadavg_end")]
    for r in recs:
        for c, v in list(r.items()):
            if isinstance(v, np.generic):
                r[c] = v.item()
    print_table(recs, ["case", "method", "k", "status", "seconds", "peak_mb", "chamfer_to_exact_cm", "chamfer_region_cm",
                       "max_move_cm", "scan_cm", "scan_p90_cm", "direct_scan_cm", "scan_chamfer_cm", "side_normal_err",
                       "direct_side_normal_err", "reset"],
                title=f"complete ({case}): ours, exact vs fast; load average {load0} -> {load1}")
    extra_runs = []
    if a.append and prev.is_file():
        old = json.loads(prev.read_text())
        keep = [r for r in old["records"] if not r["case"].startswith(case.split(" (")[0])]
        extra_runs = [x for x in old.get("runs", [old_run(old)]) if not x["case"].startswith(case.split(" (")[0])]
        recs = keep + recs
    this_run = {"case": case, "loadavg_start": load0, "loadavg_end": load1, "timing_loadavg": timing_load or [load0, load1],
                "inputs": {c: str(p) for c, p in (paths or {}).items()
                           if c in ("interpolate/interpolated.ply", "stitch/holed.ply", "prepare/gt.ply",
                                    "interpolate/camera.json")}, "icp_to_scan": truth.T.tolist()}
    write_results(a.out, recs, extra={"runs": extra_runs + [this_run], "blas_threads": 1, "timeout_s": a.timeout,
                                      "loadavg_start": load0, "loadavg_end": load1})


if __name__ == "__main__":
    main()
