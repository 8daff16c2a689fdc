"""Tests of the depth stage kernels: bilateral normal integration (paper eq. 3)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage as ndi

from stages.depth import (BilateralIntegrator, bilateral_integration, integrate_back, make_solver)
from stages.depth.reference import bini_reference
from stages.depth.solvers import pcg


# --------------------------------------------------------------------------- analytic inputs
def sphere_ortho(H=64, W=64, R=1.0, cap=0.85, back=False):
    """Orthographic sphere of radius R centred at the origin, pixel size 2.2 R / W; a cap of the disc."""
    s = 2.2 * R / W
    v, u = np.mgrid[0:H, 0:W].astype(float)
    x = (u - (W - 1) / 2) * s
    y = -(v - (H - 1) / 2) * s
    r2 = x ** 2 + y ** 2
    mask = r2 < (cap * R) ** 2
    z = np.sqrt(np.clip(R ** 2 - r2, 0, None)) * (-1 if back else 1)
    n = np.dstack([x, y, z]) / R
    n[~mask] = 0
    return n, mask, np.where(mask, z, np.nan), s


def sphere_persp(H=64, W=64, R=1.0, D=3.0, f=60.0, cap=0.85):
    """Perspective sphere centred at (0, 0, -D); returns normals, mask, distance along axis, K."""
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    v, u = np.mgrid[0:H, 0:W].astype(float)
    r = np.dstack([(u - K[0, 2]) / f, -(v - K[1, 2]) / f, -np.ones_like(u)])
    c = np.array([0, 0, -D])
    a = (r * r).sum(-1)
    bq = -2 * (r @ c)
    cq = c @ c - R ** 2
    disc = bq ** 2 - 4 * a * cq
    hit = disc > 0
    t = np.where(hit, (-bq - np.sqrt(np.clip(disc, 0, None))) / (2 * a), np.nan)
    P = t[..., None] * r
    n = (P - c) / R
    # the cap: points whose normal is within acos(...) of facing the eye
    facing = -(n * r / np.linalg.norm(r, axis=-1, keepdims=True)).sum(-1)
    mask = hit & (facing > np.sqrt(1 - cap ** 2))
    n = np.where(mask[..., None], n, 0)
    return n, mask, np.where(mask, t, np.nan), K


def plane_normals(H, W, a, b):
    """Normals of z = a x + b y (x right, y up): n ~ (-a, -b, 1)."""
    n = np.array([-a, -b, 1.0]) / np.sqrt(a * a + b * b + 1)
    return np.broadcast_to(n, (H, W, 3)).copy()


def aligned_error(est, gt, mask):
    """Mean |est - gt| after removing the mean offset, over the mask."""
    d = est[mask] - gt[mask]
    return np.mean(np.abs(d - d.mean()))


# --------------------------------------------------------------------------- accuracy
@pytest.mark.parametrize("solver", ["amg", "cg-jacobi"])
def test_sphere_cap_orthographic(solver):
    n, mask, z, s = sphere_ortho()
    res = bilateral_integration(n, mask, pixel_size=s, solver=solver, rtol=1e-8)
    err = aligned_error(res.depth, z, mask) / np.ptp(z[mask])
    assert err < 5e-3
    assert np.all(np.isfinite(res.depth[mask])) and np.all(np.isnan(res.depth[~mask]))
    assert res.iterations >= 1 and len(res.energies) == res.iterations + 1
    assert abs(np.mean(res.depth[mask])) < 1e-9  # offset rule: zero mean per component


@pytest.mark.parametrize("solver", ["amg", "cg-jacobi"])
def test_sphere_cap_perspective(solver):
    n, mask, d, K = sphere_persp()
    res = bilateral_integration(n, mask, K=K, solver=solver, rtol=1e-8)
    s = np.median(d[mask] / res.depth[mask])
    rel = np.abs(s * res.depth[mask] - d[mask]) / d[mask]
    assert rel.mean() < 5e-3
    # also relative to the depth variation of the cap, which is ~0.7 R here
    assert np.mean(np.abs(s * res.depth[mask] - d[mask])) / np.ptp(d[mask]) < 2e-2
    # the orthographic model on the same normals is clearly worse: the perspective terms matter
    ortho = bilateral_integration(n, mask, pixel_size=3.0 / K[0, 0], solver=solver, rtol=1e-8)
    zo = -ortho.depth
    so = np.median(d[mask] - zo[mask])
    assert np.mean(np.abs(zo[mask] + so - d[mask])) > 3 * np.mean(np.abs(s * res.depth[mask] - d[mask]))


@pytest.mark.parametrize("solver", ["amg", "cg-jacobi", "direct"])
def test_tilted_plane_exact(solver):
    H, W, a, b = 20, 30, 0.4, -0.25
    n = plane_normals(H, W, a, b)
    mask = np.ones((H, W), bool)
    mask[5:9, 10:14] = False  # a hole
    res = bilateral_integration(n, mask, pixel_size=0.1, solver=solver, rtol=1e-12)
    v, u = np.mgrid[0:H, 0:W]
    gt = a * u * 0.1 + b * (-v * 0.1)
    assert aligned_error(res.depth, gt, mask) < 1e-8 * np.ptp(gt)
    assert res.energies[-1] < 1e-12


def ramp_scene(H=48, W=48, slope=0.8):
    """A base plane z = 0 with a ramp z = slope * (u - u0) (pixel units) raised from it."""
    mask = np.ones((H, W), bool)
    v, u = np.mgrid[0:H, 0:W]
    ramp = (v >= H // 4) & (v < 3 * H // 4) & (u >= W // 4) & (u < 3 * W // 4)
    z = np.where(ramp, slope * (u - W // 4), 0.0)
    n = np.where(ramp[..., None], plane_normals(H, W, slope, 0.0), plane_normals(H, W, 0.0, 0.0))
    return n, mask, z, ramp


def test_k0_is_plain_least_squares():
    n, mask, z, ramp = ramp_scene()
    smooth = bilateral_integration(n, mask, k=0.0, solver="direct", max_iter=100)
    # k = 0: w = 1/2 everywhere; the second solve repeats the first, so the energy stops at once
    assert np.allclose(smooth.w_u[mask], 0.5) and np.allclose(smooth.w_v[mask], 0.5)
    assert smooth.iterations == 2 and smooth.converged
    sharp = bilateral_integration(n, mask, k=2.0, solver="direct", max_iter=100)
    assert not np.allclose(sharp.w_u[mask], 0.5)


def test_matches_slow_reference():
    n, mask, _, s = sphere_ortho(H=14, W=14, cap=0.9)
    # add a crease so the weights move away from 1/2
    n2, _, _ = ramp_scene(14, 14, 0.5)[:3]
    n = np.where(mask[..., None] & (np.arange(14)[None, :, None] > 7), n2, n)
    ref = bini_reference(n, mask, pixel_size=s, k=2.0, iterations=6)
    for solver in ("direct", "amg", "cg-jacobi", "amg-jacobi"):
        res = bilateral_integration(n, mask, pixel_size=s, k=2.0, max_iter=6, tol=0.0, solver=solver, rtol=1e-12)
        assert res.iterations == 6
        assert np.nanmax(np.abs(res.depth - ref)) < 1e-6 * np.nanmax(np.abs(ref)), solver


def test_fast_solver_matches_direct_solve_on_one_system():
    n, mask, z, ramp = ramp_scene(40, 40)
    integ = BilateralIntegrator(mask)
    res_d = integ.integrate(n, solver="direct", max_iter=3, tol=0)
    res_a = integ.integrate(n, solver="amg", max_iter=3, tol=0, rtol=1e-10)
    assert np.nanmax(np.abs(res_d.depth - res_a.depth)) < 1e-6 * np.nanmax(np.abs(res_d.depth))
    # and the PCG itself on a singular graph Laplacian with a consistent right-hand side
    import scipy.sparse as sp
    m = 30
    D = sp.diags([np.ones(m - 1), -np.ones(m)], [1, 0], shape=(m - 1, m))
    L = (D.T @ D).tocsr()
    b = L @ np.random.default_rng(0).normal(size=m)
    x, it = pcg(L, b, np.zeros(m), None, 1e-12, 1000)
    assert np.linalg.norm(L @ x - b) < 1e-10 * np.linalg.norm(b) and it <= m


def test_amg_reuses_its_setup():
    n, mask, _, s = sphere_ortho(96, 96)
    solver = make_solver("amg")
    res = bilateral_integration(n, mask, pixel_size=s, solver="amg", max_iter=10, tol=0)
    assert res.setups < res.iterations
    assert solver.name == "amg"


def test_two_components_each_integrated_with_zero_mean():
    n, mask, z, s = sphere_ortho(40, 80, cap=0.3)
    n2 = n.copy()
    mask2 = mask.copy()
    mask2[:, :40] = False
    n_left, m_left, z_left, _ = sphere_ortho(40, 40, cap=0.9, R=0.5)
    mask2[:, :40] = m_left
    n2[:, :40] = n_left
    res = bilateral_integration(n2, mask2, pixel_size=s)
    assert res.n_components == 2
    for m in (mask2 & (np.arange(80) < 40), mask2 & (np.arange(80) >= 40)):
        assert abs(np.mean(res.depth[m])) < 1e-9


def test_prior_fixes_offsets_and_isolated_pixels():
    n, mask, z, s = sphere_ortho(40, 40)
    mask = mask.copy()
    mask[0, 0] = True          # an isolated pixel
    n = n.copy()
    n[0, 0] = [0, 0, 1]
    prior = np.where(mask, z + 5.0, np.nan)
    prior[0, 0] = 7.0
    res = bilateral_integration(n, mask, pixel_size=s, prior=prior, prior_weight=1e-3, solver="direct")
    inside = mask.copy()
    inside[0, 0] = False
    assert abs(np.mean(res.depth[inside] - (z[inside] + 5.0))) < 1e-2
    assert res.depth[0, 0] == pytest.approx(7.0) and res.n_isolated == 0
    # without the prior the isolated pixel has no depth information: NaN, counted, not valid
    res0 = bilateral_integration(n, mask, pixel_size=s)
    assert np.isnan(res0.depth[0, 0]) and res0.n_isolated == 1 and not res0.valid[0, 0]
    assert np.all(np.isfinite(res0.depth[inside]))


# --------------------------------------------------------------------------- back map
def test_back_map_in_front_frame():
    nb, mask, zb, s = sphere_ortho(48, 40, back=True)
    nf, _, zf, _ = sphere_ortho(48, 40)
    assert np.all(nb[mask][:, 2] < 0)
    res = integrate_back(nb, mask, pixel_size=s, rtol=1e-8)
    assert aligned_error(res.depth, zb, mask) / np.ptp(zb[mask]) < 5e-3
    front = bilateral_integration(nf, mask, pixel_size=s, rtol=1e-8)
    # the back surface comes out as the mirror image of the front one: z_back = -z_front
    assert np.nanmax(np.abs(res.depth + front.depth)) < 1e-3 * np.ptp(zf[mask])
    # identical to integrating the negated normals directly in the front frame (energy unchanged)
    neg = bilateral_integration(-nb, mask, pixel_size=s, solver="direct")
    back_d = integrate_back(nb, mask, pixel_size=s, solver="direct")
    assert np.nanmax(np.abs(neg.depth - back_d.depth)) < 1e-8
    assert np.nanmax(np.abs(neg.w_u - back_d.w_u)) < 1e-8 and np.nanmax(np.abs(neg.w_v - back_d.w_v)) < 1e-8


# --------------------------------------------------------------------------- bad input
def test_nonpositive_nz_raises_or_is_clamped():
    n, mask, z, s = sphere_ortho(32, 32)
    n = n.copy()
    n[16, 16] = [0.6, 0.0, -0.8]
    with pytest.raises(ValueError, match="n_z <= 0"):
        bilateral_integration(n, mask, pixel_size=s)
    res = bilateral_integration(n, mask, pixel_size=s, nonpositive="clamp")
    assert res.n_clamped == 1 and np.all(np.isfinite(res.depth[mask]))


def test_non_unit_normals_are_renormalised():
    n, mask, z, s = sphere_ortho(32, 32)
    a = bilateral_integration(n, mask, pixel_size=s, solver="direct")
    b = bilateral_integration(n * 3.0, mask, pixel_size=s, solver="direct")
    assert b.n_renormalised == mask.sum() and a.n_renormalised == 0
    assert np.nanmax(np.abs(a.depth - b.depth)) < 1e-9


def test_bad_arrays_raise():
    n, mask, z, s = sphere_ortho(16, 16)
    with pytest.raises(ValueError, match="empty mask"):
        bilateral_integration(n, np.zeros_like(mask))
    with pytest.raises(ValueError, match=r"normal_map must be \(16, 16, 3\) float, got \(16, 16\) uint8"):
        bilateral_integration(np.zeros((16, 16), np.uint8), mask)
    bad = n.copy()
    bad[8, 8] = np.nan
    with pytest.raises(ValueError, match="finite"):
        bilateral_integration(bad, mask)
    bad[8, 8] = 0
    with pytest.raises(ValueError, match="non-zero"):
        bilateral_integration(bad, mask)
    only_isolated = np.zeros((16, 16), bool)
    only_isolated[2, 2] = only_isolated[5, 5] = True
    with pytest.raises(ValueError, match="isolated"):
        bilateral_integration(plane_normals(16, 16, 0, 0), only_isolated)
    with pytest.raises(ValueError, match="solver must be one of"):
        bilateral_integration(n, mask, solver="nope")
    with pytest.raises(ValueError, match="pixel_size"):
        bilateral_integration(n, mask, pixel_size=0.0)
    with pytest.raises(ValueError, match="K must be"):
        bilateral_integration(n, mask, K=np.eye(2))


# --------------------------------------------------------------------------- discontinuities
def two_planes(H=24, W=48, step=8.0):
    """Two fronto-parallel planes side by side: z = 0 for u < W/2, z = step for u >= W/2 (pixel units)."""
    mask = np.ones((H, W), bool)
    z = np.where(np.arange(W)[None, :] >= W // 2, step, 0.0) * np.ones((H, 1))
    return plane_normals(H, W, 0.0, 0.0), mask, z


@pytest.mark.parametrize("solver", ["amg", "direct"])
def test_two_planes_keep_their_step_with_k2_and_merge_with_k0(solver):
    """A depth step between two parallel planes, which normals alone cannot show.

    Every normal is (0, 0, 1), so the normals say "flat" everywhere; a weak depth prior (the
    kernel's ECON-style term, weight 3e-2) tells each plane its depth. With k = 0 (w = 1/2, plain
    least squares) the smoothness term and the prior compromise: the step of 8 pixel units is
    spread over ~18 pixels into one smooth surface. With k = 2 the first (least-squares) slope is
    steepest at the step, the bilateral weights turn down the one difference that crosses it
    (w_u -> 0 for the forward difference on its left, 1 - w_u -> 0 for the backward one on its
    right), and IRLS cuts the surface there: the step lies in one pixel column and both planes
    are flat at their own depths. (With a weaker prior, 1e-2, the least-squares slope at the step
    stays below ~0.2 per pixel, the sigmoid barely moves off 1/2 and k = 2 also gives one smooth
    surface: the cut needs slopes of order 1.)
    """
    n, mask, z = two_planes()
    H, W = mask.shape
    h = float(np.ptp(z))
    kw = dict(pixel_size=1.0, prior=z, prior_weight=3e-2, solver=solver, rtol=1e-10, max_iter=100, tol=1e-8)
    smooth = bilateral_integration(n, mask, k=0.0, **kw)
    sharp = bilateral_integration(n, mask, k=2.0, **kw)
    row_s, row_b = smooth.depth[H // 2], sharp.depth[H // 2]
    jumps_s, jumps_b = np.diff(row_s), np.diff(row_b)
    # k = 0: no single pixel step carries a sixth of the jump; 10%-90% of it takes >= 10 pixels
    assert jumps_s.max() < h / 6
    rise = np.nonzero((row_s > 0.1 * h) & (row_s < 0.9 * h))[0]
    assert rise.size >= 10
    # k = 2: one pixel step carries > 95 % of the jump, at the true place, both planes flat
    assert jumps_b.max() > 0.95 * h and int(np.argmax(jumps_b)) == W // 2 - 1
    assert np.max(np.abs(sharp.depth - z)) < 0.05 * h
    # the weights that did it
    assert np.all(sharp.w_u[:, W // 2 - 1] < 0.05) and np.all(sharp.w_u[:, W // 2] > 0.95)
    assert np.allclose(smooth.w_u[mask], 0.5)
    # ... and the whole k = 0 surface is far from the two planes
    assert np.max(np.abs(smooth.depth - z)) > 0.3 * h
    # the same prior with k = 2 but a weaker weight: slopes too gentle for the sigmoid, no cut
    weak = bilateral_integration(n, mask, k=2.0, **{**kw, "prior_weight": 1e-2})
    assert np.diff(weak.depth[H // 2]).max() < 0.1 * h


def test_perspective_models_differ_only_when_fx_ne_fy():
    """The reference implementation's perspective coefficients drop the fx / fy factor of the
    cross terms ("bini"); "exact" keeps it. With fx = fy they coincide; with fx != fy the exact
    form recovers the sphere better."""
    n, mask, d, K = sphere_persp(48, 48, f=60.0)
    a = bilateral_integration(n, mask, K=K, solver="direct", perspective="bini")
    b = bilateral_integration(n, mask, K=K, solver="direct", perspective="exact")
    assert np.nanmax(np.abs(a.depth - b.depth)) < 1e-12
    # stretch the image vertically: fy = 0.6 fx (a non-square pixel)
    H, W, fx, fy, D, R = 40, 48, 60.0, 36.0, 3.0, 1.0
    K2 = np.array([[fx, 0, (W - 1) / 2], [0, fy, (H - 1) / 2], [0, 0, 1.0]])
    v, u = np.mgrid[0:H, 0:W].astype(float)
    r = np.dstack([(u - K2[0, 2]) / fx, -(v - K2[1, 2]) / fy, -np.ones_like(u)])
    c = np.array([0, 0, -D])
    a2 = (r * r).sum(-1)
    bq = -2 * (r @ c)
    disc = bq ** 2 - 4 * a2 * (c @ c - R ** 2)
    hit = disc > 0
    t = np.where(hit, (-bq - np.sqrt(np.clip(disc, 0, None))) / (2 * a2), np.nan)
    nn = (t[..., None] * r - c) / R
    m2 = hit & (-(nn * r / np.linalg.norm(r, axis=-1, keepdims=True)).sum(-1) > 0.5)
    nn = np.where(m2[..., None], nn, 0)
    errs = []
    for model in ("bini", "exact"):
        res = bilateral_integration(nn, m2, K=K2, solver="direct", perspective=model, k=0.0)
        s = np.median(t[m2] / res.depth[m2])
        errs.append(np.mean(np.abs(s * res.depth[m2] - t[m2])) / np.ptp(t[m2]))
    assert errs[1] < 0.5 * errs[0] and errs[1] < 1e-2, errs
    with pytest.raises(ValueError, match="perspective must be"):
        bilateral_integration(n, mask, K=K, perspective="nope")


def test_amg_refreshes_its_coarse_levels_when_cg_stalls():
    """A kept hierarchy is only a preconditioner: when the weights change a lot and CG stalls, the
    coarse operators are refreshed and the solve still reaches its tolerance."""
    import scipy.sparse as sp
    from stages.depth.system import IRLSSystem
    from stages.depth.grid import pixel_graph
    rng = np.random.default_rng(1)
    mask = np.ones((40, 40), bool)
    g = pixel_graph(mask)
    c = np.ones(g.n)
    sysm = IRLSSystem(g, c, c, rng.normal(size=g.n), rng.normal(size=g.n), np.zeros(g.n), np.zeros(g.n))
    solver = make_solver("amg", rtol=1e-8, rebuild_after=100)
    L, rhs = sysm.assemble(np.full(2 * g.n, 0.5))
    solver.solve(L, rhs, np.zeros(g.n))
    assert solver.setups == 1 and solver.refreshes == 1
    solver.rebuild_after = 3
    w = np.where(rng.random(2 * g.n) < 0.5, 0.999, 0.001)       # very different weights, same pattern
    L, rhs = sysm.assemble(w)
    x, its = solver.solve(L, rhs, np.zeros(g.n))
    assert solver.refreshes >= 2
    assert np.linalg.norm(L @ x - rhs) <= 1e-8 * np.linalg.norm(rhs) * 1.0001
    # the assembled matrix is the Laplacian of alpha_e = w[p] c^2 + (1 - w[q]) c^2
    p, q = g.edges_u[:, 0], g.edges_u[:, 1]
    alpha = w[p] + 1 - w[q]
    assert np.allclose(L[p, q].A1, -alpha)
    assert np.allclose(np.asarray(L.sum(axis=1)).ravel(), 0.0, atol=1e-12)
    assert sp.isspmatrix_csr(L) and L.has_sorted_indices


def test_amg_runs_are_reproducible():
    """pyamg's set-up draws random vectors; the solver seeds it, so two runs agree bit for bit and
    the caller's global random state is left as it was."""
    n, mask, z, ramp = ramp_scene(48, 48)
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    a = bilateral_integration(n, mask, solver="amg")
    assert np.array_equal(np.random.get_state()[1], before)
    b = bilateral_integration(n, mask, solver="amg")
    assert a.iterations == b.iterations and np.array_equal(a.depth, b.depth, equal_nan=True)


def test_back_views_agree_and_the_front_integrator_is_reused():
    nb, mask, zb, s = sphere_ortho(48, 40, back=True)
    nf, _, zf, _ = sphere_ortho(48, 40)
    neg = integrate_back(nb, mask, pixel_size=s, solver="direct", view="negate")
    mir = integrate_back(nb, mask, pixel_size=s, solver="direct", view="mirror")
    assert np.nanmax(np.abs(neg.depth - mir.depth)) < 1e-8 and np.nanmax(np.abs(neg.w_u - mir.w_u)) < 1e-8
    integ = BilateralIntegrator(mask, pixel_size=s)
    front = integ.integrate(nf, solver="amg", rtol=1e-8)
    back = integrate_back(nb, mask, pixel_size=s, integrator=integ, solver="amg", rtol=1e-8)
    assert front.setups == 1 and back.setups == 1 and front.n_components == back.n_components
    assert aligned_error(back.depth, zb, mask) / np.ptp(zb[mask]) < 5e-3
    with pytest.raises(ValueError, match="view must be"):
        integrate_back(nb, mask, pixel_size=s, view="sideways")


def test_amg_jacobi_is_amg_first_then_the_baseline():
    """``amg-jacobi``: its first system is solved exactly as ``amg`` does, every later one as
    ``cg-jacobi`` does (by the compiled kernel: the same iterations, equal to rounding); on a small
    problem its depth is the baseline's to 1e-3 of the range."""
    from stages.depth.solvers import AMGCG, CGJacobi
    from stages.depth.system import IRLSSystem
    from stages.depth.grid import pixel_graph
    rng = np.random.default_rng(2)
    g = pixel_graph(np.ones((30, 30), bool))
    c = np.ones(g.n)
    sysm = IRLSSystem(g, c, c, rng.normal(size=g.n), rng.normal(size=g.n), np.zeros(g.n), np.zeros(g.n))
    hyb = make_solver("amg-jacobi")
    L1, rhs1 = sysm.assemble(np.full(2 * g.n, 0.5))
    x1, _ = hyb.solve(L1.copy(), rhs1, np.zeros(g.n))
    assert np.array_equal(x1, AMGCG().solve(L1.copy(), rhs1, np.zeros(g.n))[0])
    L2, rhs2 = sysm.assemble(rng.uniform(0.05, 0.95, 2 * g.n))
    x2, it2 = hyb.solve(L2, rhs2, x1)
    xj, itj = CGJacobi().solve(L2, rhs2, x1)
    assert it2 == itj and hyb.setups == 1 and hyb.name == "amg-jacobi"
    assert np.max(np.abs(x2 - xj)) <= 1e-9 * np.max(np.abs(xj))
    n, mask, z, ramp = ramp_scene(48, 48)
    a = bilateral_integration(n, mask, solver="cg-jacobi")
    b = bilateral_integration(n, mask, solver="amg-jacobi")
    assert a.iterations == b.iterations
    assert np.nanmax(np.abs(a.depth - b.depth)) < 1e-3 * np.ptp(a.depth[mask])


def test_integration_path_bench_scores_the_same_iterates_the_stopping_rule_keeps():
    """bench/integration_path.py runs without the stopping rule and scores every iterate: the
    iterate where it says the rule stops must be the result of a run with the rule."""
    from bench.integration import made_scaled
    from bench.integration_path import run_path
    n, mask, dist, K = sphere_persp(H=40, W=40)
    n2 = plane_normals(40, 40, 0.4, -0.2)
    n = np.where(mask[..., None] & (np.arange(40)[None, :, None] > 22), n2, n)   # a crease
    gt = np.where(mask, dist, np.nan)
    for method in ("cg-jacobi", "amg"):
        p = run_path(n, mask, K, gt, method, 25)
        ruled = bilateral_integration(n, mask, K=K, k=2.0, max_iter=25, tol=1e-4, solver=method, nonpositive="clamp")
        assert p["stop"] == ruled.iterations
        assert abs(p["made_stop"] - made_scaled(ruled.depth, gt, mask)) < 1e-9 * max(1.0, p["made_stop"])
        assert len(p["made_path"]) == len(p["cg_path"]) == 25 and len(p["energy_path"]) == 26
        assert p["best"] <= p["made_stop"] + 1e-12 and p["frozen_from"] in (None, *range(2, 26))
    damped = run_path(n, mask, K, gt, "amg+damp=0.0001", 5)
    assert damped["cg_path"][0] == run_path(n, mask, K, gt, "amg", 5)["cg_path"][0]   # first system undamped


def test_a_solver_object_is_used_as_given():
    n, mask, _, s = sphere_ortho(H=20, W=20)
    by_name = bilateral_integration(n, mask, pixel_size=s, solver="direct", max_iter=4)
    obj = make_solver("direct")
    by_object = bilateral_integration(n, mask, pixel_size=s, solver=obj, max_iter=4)
    assert obj.setups == by_object.iterations and by_object.solver == "direct"
    assert np.array_equal(by_name.depth[mask], by_object.depth[mask])


# --------------------------------------------------------------------------- anti-aliased rim (ICON maps)
def icon_sphere(H=48, W=48, cap=0.85, bits=8):
    """An ICON-style map of the sphere cap: 2x supersampled, (n + 1) / 2 on black averaged over each
    pixel, quantised to ``bits``, decoded without renormalising; mask = any coverage."""
    n2, m2, _, s2 = sphere_ortho(2 * H, 2 * W, cap=cap)
    img = np.where(m2[..., None], (n2 + 1) * 0.5, 0.0).reshape(H, 2, W, 2, 3).mean((1, 3))
    cov = m2.reshape(H, 2, W, 2).mean((1, 3))
    q = np.round(img * (2 ** bits - 1)) / (2 ** bits - 1)
    return q * 2 - 1, cov > 0, cov, 2 * s2


def test_rim_is_the_partly_covered_boundary_and_matches_the_reference():
    from stages.depth.rim import antialiased_rim, antialiased_rim_reference

    n, mask, cov, _ = icon_sphere()
    rim = antialiased_rim(n, mask)
    assert np.array_equal(rim, antialiased_rim_reference(n, mask))
    assert rim.any() and not (rim & (cov == 1)).any()                    # only blended pixels
    boundary = mask & ~ndi.binary_erosion(mask, border_value=0)
    # most of them: a blend whose length happens to be ~1 (n . (1, 1, 1) ~ 0 at c = 1/2) is not seen
    assert (rim & boundary).sum() >= 0.8 * (boundary & (cov < 0.9)).sum()
    # unit normals, a map scaled as a whole, quantisation alone: no rim
    nf, mf, _, _ = sphere_ortho(48, 48)
    assert not antialiased_rim(nf, mf).any() and not antialiased_rim(3.0 * nf, mf).any()
    nq = np.round((nf + 1) * 0.5 * 255) / 255 * 2 - 1
    assert not antialiased_rim(np.where(mf[..., None], nq, 0), mf).any()


@pytest.mark.parametrize("seed", range(3))
def test_rim_peels_rounds_like_the_reference(seed):
    from stages.depth.rim import antialiased_rim, antialiased_rim_reference

    rng = np.random.default_rng(seed)
    mask = rng.random((17, 23)) < 0.85
    n = rng.normal(size=(17, 23, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    n *= np.where(rng.random((17, 23, 1)) < 0.5, 1.0, rng.uniform(0.3, 1.5, (17, 23, 1)))
    for rounds in (0, 1, 2, 5):
        assert np.array_equal(antialiased_rim(n, mask, 0.05, rounds), antialiased_rim_reference(n, mask, 0.05, rounds))


def test_integration_leaves_the_rim_out_and_keeps_unit_maps_as_they_were():
    n, mask, cov, s = icon_sphere()
    res = bilateral_integration(n, mask, pixel_size=s, nonpositive="clamp")
    off = bilateral_integration(n, mask, pixel_size=s, nonpositive="clamp", rim_tol=0)
    assert res.n_rim > 0 and off.n_rim == 0
    from stages.depth.rim import antialiased_rim

    assert not (res.valid & antialiased_rim(n, mask)).any() and res.n_rim == antialiased_rim(n, mask).sum()
    assert res.valid.sum() == mask.sum() - res.n_rim - res.n_isolated
    assert np.all(np.isnan(res.depth[mask & ~res.valid]))
    nf, mf, _, sf = sphere_ortho(40, 40)
    a = bilateral_integration(nf, mf, pixel_size=sf, solver="direct")
    b = bilateral_integration(nf, mf, pixel_size=sf, solver="direct", rim_tol=0)
    assert a.n_rim == 0 and np.array_equal(a.depth, b.depth, equal_nan=True)
    with pytest.raises(ValueError, match="rim_tol"):
        bilateral_integration(nf, mf, pixel_size=sf, rim_tol=-1)


def test_compiled_assembly_is_numpys_bit_for_bit():
    """IRLSSystem.assemble through assemble.c gives numpy's matrix and right-hand side exactly (and
    one_sided its differences),
    on a mask with holes and ragged borders, random weights and coefficients, with and without a
    prior diagonal; a wrong weight vector is an error naming the expected shape."""
    from stages.depth.grid import pixel_graph
    from stages.depth.system import IRLSSystem

    rng = np.random.default_rng(7)
    mask = rng.random((37, 41)) < 0.8
    mask[10:15, 12:30] = False
    g = pixel_graph(mask)
    for gamma in (np.zeros(g.n), rng.uniform(0, 1e-3, g.n)):
        sysm = IRLSSystem(g, rng.uniform(0.5, 2, g.n), rng.uniform(0.5, 2, g.n), rng.normal(size=g.n),
                          rng.normal(size=g.n), gamma, rng.normal(size=g.n))
        for _ in range(3):
            w = rng.random(2 * g.n)
            L0, r0 = sysm.assemble(w, native=False)
            d0 = L0.data.copy()
            L1, r1 = sysm.assemble(w, native=True)
            assert L1 is L0 and np.array_equal(L1.data, d0) and np.array_equal(r1, r0)
            z = rng.normal(size=g.n)
            for a, b in zip(sysm.one_sided(z, native=False), sysm.one_sided(z, native=True)):
                assert np.array_equal(a, b)
    with pytest.raises(ValueError, match=rf"w must be \({2 * g.n},\)"):
        sysm.assemble(np.zeros(3), native=True)


def test_facing_of_the_mask_pixels_is_the_full_images():
    """The perspective facing directions computed for the mask's pixels only are those of the
    whole-image reference at those pixels, bit for bit."""
    from stages.depth.bini import _facing, _facing_masked

    rng = np.random.default_rng(0)
    mask = rng.random((61, 53)) < 0.6
    K = np.array([[500.0, 0, 30.2], [0, 510.0, 27.9], [0, 0, 1]])
    f = _facing_masked(mask, K)
    assert f.shape == (int(mask.sum()), 3) and np.array_equal(f, _facing(mask, K)[mask])
    assert np.allclose(np.linalg.norm(f, axis=1), 1.0)
