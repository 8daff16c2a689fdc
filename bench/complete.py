"""Benchmark of the ``complete`` stage: exact manifold harmonics against the fast filters.

Case: a 512^2 synthetic person-like closed mesh built like the pipeline builds it (front and
back depth maps of a union of ellipsoids, eroded mask, side band refilled by linear rows;
``stages.complete.synthetic.person_like``) -- the renderer / depth / stitch / interpolate
chain was not in the tree when this was written. Each method runs the whole ``ours``
completion (k-band reconstruction + Laplacian editing + bulge test) in a fresh process, so
``peak_mb`` is that process's peak resident memory.

Columns: seconds (completion), peak_mb, chamfer_to_exact_cm (symmetric vertex Chamfer of the
``ours`` result against ``exact`` at the same k, x100), max_move_cm (largest vertex difference
to exact, same connectivity), truth_cm (mean distance of the filled vertices to the true
ellipsoid surface; ``linear`` is the interpolated input).

    .venv/bin/python -m bench.complete [--k 100 300] [--exact-k-max 300] [--sweep]
    .venv/bin/python -m bench.complete --size 256 --k 1000 --exact-k-max 1000 --append
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import multiprocessing as mp
import resource
import time

import numpy as np

from bench.common import print_table, write_results


SIZE = [512]


def _case(size=None):
    from stages.complete.synthetic import person_like

    return person_like(size=size or SIZE[0])


def _truth_distance(X):
    from stages.complete.synthetic import _PERSON

    ds = []
    for cc, aa in _PERSON:
        cc, aa = np.asarray(cc), np.asarray(aa)
        q = (((X - cc) / aa) ** 2).sum(1)
        g = np.linalg.norm(2 * (X - cc) / aa ** 2, axis=1)
        ds.append((q - 1) / g)
    return np.abs(np.min(ds, axis=0))


def _job(method: str, k: int, rel_width: float, band: int, size: int | None = None):
    from stages.complete.editing import complete_region
    from stages.complete.laplacian import cotan_laplacian, mean_edge_length, surface_area
    from stages.complete.stage import band_limit

    c = _case(size)
    t0 = time.perf_counter()
    L, M = cotan_laplacian(c.V, c.F)
    spec = band_limit(c.V, L, M, k, method, surface_area(c.V, c.F), band=band, rel_width=rel_width)
    r = complete_region(c.V, c.F, L, c.interpolated, spec.Xk, 0.5 * mean_edge_length(c.V, c.F))
    secs = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    Yd = c.V.copy()
    Yd[c.interpolated] = spec.Xk[c.interpolated]
    return dict(seconds=secs, spectral_seconds=spec.seconds, peak_mb=peak, V=r.V, direct=Yd, reset=len(r.reset),
                info={k2: v for k2, v in spec.info.items() if k2 != "damping"},
                lam_k=float(spec.eigenvalues[-1]) if len(spec.eigenvalues) else None)


def _run(method, k, rel_width=0.03, band=200):
    with cf.ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as ex:
        return ex.submit(_job, method, k, rel_width, band, SIZE[0]).result()


def _chamfer_cm(A, B):
    from scipy.spatial import cKDTree

    return 100.0 * 0.5 * (cKDTree(B).query(A)[0].mean() + cKDTree(A).query(B)[0].mean())


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--k", type=int, nargs="+", default=[100, 300])
    ap.add_argument("--exact-k-max", type=int, default=300, help="skip exact above this k (time)")
    ap.add_argument("--sweep", action="store_true", help="also sweep k with the fast mode (truth error)")
    ap.add_argument("--size", type=int, default=512, help="image size of the synthetic person")
    ap.add_argument("--append", action="store_true", help="add to bench/results/complete.json")
    a = ap.parse_args(argv)
    SIZE[0] = a.size
    c = _case()
    p = c.interpolated
    n = len(c.V)
    case = f"person_like_{a.size} ({n} v, {int(p.sum())} filled)"
    recs = [dict(case=case, method="linear", k=None, vertices=n, seconds=0.0, peak_mb=None,
                 chamfer_to_exact_cm=None, max_move_cm=None, truth_cm=100 * _truth_distance(c.V[p]).mean())]
    for k in a.k:
        ref = _run("exact", k) if k <= a.exact_k_max else None
        rows = [("exact", ref, None)] if ref else []
        for m, rw in (("fast", 0.03), ("fast", 0.1), ("fast_plain", 0.1)):
            rows.append((m, _run(m, k, rw), rw))
        for m, r, rw in rows:
            rec = dict(case=case, method=m if rw is None else f"{m} rw={rw}", k=k, vertices=n,
                       seconds=r["seconds"], peak_mb=r["peak_mb"],
                       chamfer_to_exact_cm=_chamfer_cm(r["V"], ref["V"]) if ref else None,
                       max_move_cm=100 * np.linalg.norm(r["V"] - ref["V"], axis=1).max() if ref else None,
                       truth_cm=100 * _truth_distance(r["V"][p]).mean(),
                       direct_truth_cm=100 * _truth_distance(r["direct"][p]).mean(),
                       reset=r["reset"], lambda_k=r["lam_k"], **r["info"])
            recs.append(rec)
            print({k2: v for k2, v in rec.items() if k2 != "case"}, flush=True)
    if a.sweep:
        for k in (25, 50, 100, 200, 400, 1000):
            r = _run("fast", k, 0.1)
            recs.append(dict(case=case + " k-sweep", method="fast rw=0.1", k=k, vertices=n, seconds=r["seconds"],
                             peak_mb=r["peak_mb"], chamfer_to_exact_cm=None, max_move_cm=None,
                             truth_cm=100 * _truth_distance(r["V"][p]).mean(),
                             direct_truth_cm=100 * _truth_distance(r["direct"][p]).mean(), reset=r["reset"]))
            print(recs[-1], flush=True)
    print_table(recs, ["case", "method", "k", "vertices", "seconds", "peak_mb", "chamfer_to_exact_cm",
                       "max_move_cm", "truth_cm", "direct_truth_cm", "reset"], title="complete: ours, exact vs fast")
    if a.append:
        import json

        from bench.common import RESULTS

        old = RESULTS / "complete.json"
        if old.is_file():
            recs = json.loads(old.read_text())["records"] + recs
    write_results("complete", recs)


if __name__ == "__main__":
    main()
