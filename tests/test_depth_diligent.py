"""Bilateral integration on a real DiLiGenT object (skipped where ../shared/data is absent)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
CANDIDATES = [ROOT.parent / "shared/data/diligent", Path("/work/shared/data/diligent")]
DATA = next((p for p in CANDIDATES if p.is_dir()), None)


@pytest.mark.skipif(DATA is None, reason="DiLiGenT data not found at ../shared/data/diligent")
def test_pot2_made_near_published():
    from bench.integration import load_diligent, made_scaled
    from stages.depth import bilateral_integration
    n, m, K, gt = load_diligent(DATA / "pot2")
    r = bilateral_integration(n, m, K=K, k=2.0, max_iter=100, tol=1e-4)
    made = made_scaled(r.depth, gt, m)
    assert made < 0.220 * 1.03, made          # published 0.220 mm (k=2, 100 iterations, tol 1e-4)
    assert r.converged and np.all(np.isfinite(r.depth[m]))


@pytest.mark.skipif(DATA is None, reason="DiLiGenT data not found at ../shared/data/diligent")
def test_bear_cg_jacobi_reproduces_published():
    """The baseline follows the reference implementation's path: bear is the object whose IRLS path
    is most sensitive (with the exact perspective cross terms, or any faster preconditioner, it
    lands at ~0.39-0.48 mm instead of the published 0.334 mm)."""
    from bench.integration import load_diligent, made_scaled
    from stages.depth import bilateral_integration
    n, m, K, gt = load_diligent(DATA / "bear")
    r = bilateral_integration(n, m, K=K, k=2.0, max_iter=100, tol=1e-4, solver="cg-jacobi", nonpositive="clamp")
    made = made_scaled(r.depth, gt, m)
    assert abs(made - 0.334) < 0.03 * 0.334, made
    exact = bilateral_integration(n, m, K=K, k=2.0, max_iter=100, tol=1e-4, solver="cg-jacobi",
                                  nonpositive="clamp", perspective="exact")
    assert made_scaled(exact.depth, gt, m) > 1.1 * made


@pytest.mark.skipif(DATA is None, reason="DiLiGenT data not found at ../shared/data/diligent")
def test_bear_compiled_kernel_follows_the_baselines_path():
    """``cg-jacobi-c`` is the baseline's iteration compiled: on bear, the most sensitive path, it
    takes the same IRLS and CG iteration counts and lands on the same MADE."""
    from bench.integration import load_diligent, made_scaled
    from stages.depth import bilateral_integration, make_solver
    n, m, K, gt = load_diligent(DATA / "bear")
    kw = dict(K=K, k=2.0, max_iter=100, tol=1e-4, nonpositive="clamp")
    base = bilateral_integration(n, m, solver="cg-jacobi", **kw)
    fast = make_solver("cg-jacobi-c", threads=2)
    r = bilateral_integration(n, m, solver=fast, **kw)
    if fast.kernel != "c":
        pytest.skip("no C compiler: the compiled kernel cannot be built")
    assert np.array_equal(r.linear_iterations, base.linear_iterations)
    assert abs(made_scaled(r.depth, gt, m) - made_scaled(base.depth, gt, m)) < 1e-4
