"""Where the IRLS of bilateral normal integration goes, solver by solver, on DiLiGenT.

Why this exists: issue 3 asks for a default solver that is 5x faster than ``cg-jacobi`` *and*
lands on the published MADE. This benchmark shows what the published figures are. Every solver
is run with the stopping rule switched off (``tol = 0``, ``--iterations`` IRLS iterations) and the
depth after *each* iteration is scored, so one run shows:

- ``stop``: the iteration at which the issue's rule (relative change of the stopped energy
  below 1e-4) would have stopped, and the MADE there (the figure ``bench/integration.py`` reports);
- ``best`` / ``best_at``: the lowest MADE anywhere on the path;
- ``last``: the MADE after the last iteration, and ``energy_stop`` / ``energy_last``, eq. 3's
  energy at both points (lower = nearer a minimiser of the paper's objective);
- ``frozen_from``: the first iteration after which the solver did no more CG iterations at all
  (its warm start already met ``rtol``: the iterate can never move again).

Methods: ``cg-jacobi`` and ``amg`` of :mod:`stages.depth.solvers`, and with ``--damping MU,...``
a Marquardt-damped IRLS for each ``MU`` (``amg+damp=MU``): the first system (uniform weights, the
least-squares integration) is solved as it is, every later one as
``(L + MU diag L) dz = rhs - L z_prev`` by ``amg``, so components of the correction with a Jacobi
-scaled eigenvalue below ~MU are held back, as the loose Jacobi-CG solves hold them back. (Its
fixed points are those of the undamped IRLS.)

    .venv/bin/python -m bench.integration_path [--data DIR] [--iterations 100] [--damping 5e-5,1e-4,2e-4]

Prints a table and writes ``bench/results/integration_path.json`` (records with the per-iteration
``made_path``, ``cg_path`` and ``energy_path``).
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from bench.common import print_table, write_results
from bench.integration import PUBLISHED, ROOT, load_diligent, made_scaled

TOL = 1e-4      # the stopping rule


class Damped:
    """Marquardt-damped IRLS steps solved by ``amg`` (module docstring)."""

    def __init__(self, mu: float, rtol: float = 1e-3):
        from stages.depth.solvers import AMGCG
        self.mu, self.inner, self.calls = mu, AMGCG(rtol=rtol), 0
        self.name = f"amg+damp={mu:g}"

    @property
    def setups(self) -> int:
        return self.inner.setups

    def solve(self, L, rhs, x0):
        self.calls += 1
        if self.calls == 1:
            return self.inner.solve(L, rhs, x0)
        A = (L + sp.diags(self.mu * L.diagonal())).tocsr()
        A.sort_indices()
        dz, its = self.inner.solve(A, rhs - L @ x0, np.zeros_like(x0))
        return x0 + dz, its


class Recorder:
    """Wraps a solver; keeps every iterate (the unknown on the valid pixels)."""

    def __init__(self, inner):
        self.inner, self.name, self.iterates = inner, inner.name, []

    @property
    def setups(self) -> int:
        return self.inner.setups

    def solve(self, L, rhs, x0):
        x, its = self.inner.solve(L, rhs, x0)
        self.iterates.append(x.copy())
        return x, its


def run_path(n, m, K, gt, method: str, iterations: int) -> dict:
    """One IRLS run without the stopping rule, scored after every iteration."""
    from stages.depth.bini import BilateralIntegrator
    from stages.depth.grid import pixel_graph
    from stages.depth.solvers import make_solver

    inner = Damped(float(method.split("=")[1])) if "+damp=" in method else make_solver(method)
    rec = Recorder(inner)
    integ = BilateralIntegrator(m, K=K)
    t = time.perf_counter()
    res = integ.integrate(n, k=2.0, max_iter=iterations, tol=0.0, solver=rec, nonpositive="clamp")
    seconds = time.perf_counter() - t
    g = pixel_graph(res.valid)
    zero = np.zeros(g.n)
    made = [made_scaled(g.scatter(np.exp(-integ._fix_offsets(x, g, zero))), gt, m) for x in rec.iterates]
    s = res.stop_energies
    change = np.abs(np.diff(s)) / np.maximum(s[:-1], 1e-300)
    below = np.nonzero(change < TOL)[0]
    stop = int(below[0]) + 1 if len(below) else iterations
    cg = res.linear_iterations
    moving = np.nonzero(cg > 0)[0]
    frozen = int(moving[-1]) + 2 if len(moving) and moving[-1] + 1 < len(cg) else None
    best = int(np.argmin(made))
    return dict(method=method, stop=stop, made_stop=made[stop - 1], best=made[best], best_at=best + 1,
                last=made[-1], energy_stop=float(res.energies[stop]), energy_last=float(res.energies[-1]),
                frozen_from=frozen, seconds=seconds, made_path=[round(v, 5) for v in made],
                cg_path=cg.tolist(), energy_path=res.energies.tolist())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(ROOT.parent / "shared/data/diligent"))
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--damping", default="", help="comma-separated MU values of amg+damp=MU")
    ap.add_argument("--name", default="integration_path")
    args = ap.parse_args()
    data = Path(args.data)
    if not data.is_dir():
        print(f"no DiLiGenT folder at {data}: skipped")
        return
    methods = ["cg-jacobi", "amg"] + [f"amg+damp={float(v):g}" for v in args.damping.split(",") if v]
    rec = []
    for obj in sorted(p for p in data.iterdir() if (p / "normal_map.png").is_file()):
        n, m, K, gt = load_diligent(obj)
        for method in methods:
            r = dict(case=obj.name, published_mm=PUBLISHED.get(obj.name), **run_path(n, m, K, gt, method, args.iterations))
            rec.append(r)
            print({k: v for k, v in r.items() if not k.endswith("_path")}, flush=True)
    cols = ("case", "method", "published_mm", "stop", "made_stop", "best", "best_at", "last", "energy_stop",
            "energy_last", "frozen_from")
    print_table(rec, cols, title=f"IRLS paths on DiLiGenT (k=2, tol=0, {args.iterations} iterations; MADE in mm; "
                                 f"stop = where the rule tol={TOL:g} stops)")
    write_results(args.name, rec, extra={"iterations": args.iterations, "tol_rule": TOL})


if __name__ == "__main__":
    main()
