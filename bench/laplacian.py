"""Benchmark of the cotangent Laplacian of ``complete``: robust_laplacian against the compiled kernel.

On the interpolated person mesh (default: p00_skirt, image path, as issue 15 times it), in this
process, one thread, alternating, best of ``--repeat``:

    robust_laplacian      robust_laplacian.mesh_laplacian(V, F) alone (the reference)
    cotan(native=False)   stages.complete.laplacian.cotan_laplacian with it (+ checks, symmetrised)
    cotan(native=None)    the same function with the kernel (idt.c; + check_mesh), what the stage runs
    kernel                stages.complete.laplacian.idt_laplacian's kernel call alone

Accuracy columns compare each L, M with robust_laplacian's: ``dL_rel`` = max |dL| / max |L|,
``dL_gt_1e-9`` = entries differing by more than 1e-9 max |L|, ``dM_rel`` = max |dM| / max M.
The row ``robust, faces reversed`` is robust_laplacian on the same mesh with its faces listed in
reverse order: how far the reference moves from itself under another flip order (the floor of
any comparison). ``speedup`` is robust_laplacian's best time over the row's.

    .venv/bin/python -m bench.laplacian                          # builds /tmp/lapcache if needed
    .venv/bin/python -m bench.laplacian --mesh path/to/interpolated.ply --repeat 5

Writes ``bench/results/laplacian.json`` (the machine, its load averages before and after).
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import glob  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402

from bench.common import print_table, write_results  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
CACHE = Path("/tmp/lapcache")


def find_mesh(sample: str, build: bool) -> Path:
    """The interpolated mesh of ``sample`` in :data:`CACHE` (image path), built there if missing."""
    hits = sorted(glob.glob(str(CACHE / "interpolate" / "*" / "interpolated.ply")))
    if not hits and build:
        subprocess.run([sys.executable, "-m", "pipeline", "run", "synthetic", "--only", sample, "--until",
                        "interpolate", "--set", "normals.source=network", "--cache", str(CACHE),
                        "--reports", "/tmp/laprep"], cwd=ROOT, check=True)
        hits = sorted(glob.glob(str(CACHE / "interpolate" / "*" / "interpolated.ply")))
    if len(hits) != 1:
        raise SystemExit(f"expected one interpolated.ply under {CACHE}/interpolate, got {len(hits)}: pass --mesh")
    return Path(hits[0])


def compare(L, m, L0, m0) -> dict:
    """Accuracy of (L, m) against the reference (L0, m0)."""
    D = sp.csr_matrix(L - L0)
    s = float(abs(L0).max())
    d = np.abs(D.data)
    return {"dL_rel": float(d.max() / s) if len(d) else 0.0, "dL_gt_1e-9": int((d > 1e-9 * s).sum()),
            "dM_rel": float(np.abs(m - m0).max() / m0.max())}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mesh", type=Path, help="an interpolated.ply (default: p00_skirt's in /tmp/lapcache)")
    ap.add_argument("--sample", default="p00_skirt")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--no-build", action="store_true", help="do not run the pipeline when the mesh is missing")
    args = ap.parse_args(argv)

    import robust_laplacian

    from pipeline.io import read_ply
    from stages.complete import laplacian as lap

    path = args.mesh or find_mesh(args.sample, not args.no_build)
    mesh = read_ply(path)
    V = np.ascontiguousarray(mesh.V, np.float64)
    F = np.ascontiguousarray(mesh.F, np.int64)
    if lap._kernel() is None:
        raise SystemExit("the compiled kernel did not build (see the warning)")
    load_before = os.getloadavg()

    methods = {
        "robust_laplacian": lambda: robust_laplacian.mesh_laplacian(V, F),
        "cotan(native=False)": lambda: lap.cotan_laplacian(V, F, native=False),
        "cotan(native=None)": lambda: lap.cotan_laplacian(V, F),
        "kernel": lambda: lap._idt(V, F),
    }
    best = {k: float("inf") for k in methods}
    out = {}
    for _ in range(args.repeat):  # alternating, so a change of load hits every method alike
        for name, fn in methods.items():
            t0 = time.perf_counter()
            out[name] = fn()
            best[name] = min(best[name], time.perf_counter() - t0)
    t0 = time.perf_counter()
    Lr, Mr = lap.cotan_laplacian(V, np.ascontiguousarray(F[::-1]), native=False)
    rev_s = time.perf_counter() - t0
    load_after = os.getloadavg()

    L0, M0 = out["cotan(native=False)"]
    m0 = M0.diagonal()
    Lraw, Mraw = out["robust_laplacian"]
    Lk, mk, info = out["kernel"]
    Ln, Mn = out["cotan(native=None)"]
    acc = {
        "robust_laplacian": compare(sp.csr_matrix(Lraw), Mraw.diagonal(), L0, m0),
        "cotan(native=False)": compare(L0, m0, L0, m0),
        "cotan(native=None)": compare(Ln, Mn.diagonal(), L0, m0),
        "kernel": compare(Lk, mk, L0, m0),
    }
    records = []
    for name in methods:
        records.append({"case": args.sample, "method": name, "seconds": best[name],
                        "speedup": best["robust_laplacian"] / best[name], **acc[name]})
    records.append({"case": args.sample, "method": "robust, faces reversed", "seconds": rev_s,
                    "speedup": best["robust_laplacian"] / rev_s, **compare(Lr, Mr.diagonal(), L0, m0)})
    title = (f"{path}: {len(V)} vertices, {len(F)} faces; kernel: {info['flips']} flips, "
             f"{info['refused']} refused, mollify delta {info['mollify_delta']:.3g}; best of {args.repeat}, "
             f"1 thread; load {load_before[0]:.2f} -> {load_after[0]:.2f}")
    print_table(records, ["method", "seconds", "speedup", "dL_rel", "dL_gt_1e-9", "dM_rel"], title)
    write_results("laplacian", records, {"mesh": str(path), "vertices": len(V), "faces": len(F),
                                         "kernel_info": info, "repeat": args.repeat,
                                         "loadavg_before": list(load_before), "loadavg_after": list(load_after)})


if __name__ == "__main__":
    main()
