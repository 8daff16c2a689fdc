"""Kernels of the ``complete`` stage: Laplacian, manifold harmonics, editing, bulge test, Poisson."""
from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import scipy.sparse as sp
import trimesh

from stages.complete import harmonics as H
from stages.complete.editing import (LaplacianEditor, bulge_reset, complete_region, edit_dense_reference,
                                     plane_distance)
from stages.complete.laplacian import (check_mesh, cotan_laplacian, is_watertight_manifold, mean_edge_length,
                                       surface_area, vertex_normals)
from stages.complete.synthetic import band_sphere, person_like


def _ico(sub=4):
    m = trimesh.creation.icosphere(sub)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def _bumpy(sub=3):
    V, F = _ico(sub)
    return V * (1 + 0.1 * np.sin(5 * V[:, [0]]) * np.cos(4 * V[:, [1]])), F


# ----------------------------------------------------------------------------- Laplacian
@pytest.mark.parametrize("mesh", ["ico", "band"])
def test_laplacian_symmetric_zero_rows_mass_positive(mesh):
    if mesh == "ico":
        V, F = _ico(2)
    else:
        c = band_sphere(32, 16, 0.4)
        V, F = c.V, c.F
    L, M = cotan_laplacian(V, F)
    assert abs(L - L.T).max() == 0
    assert np.abs(np.asarray(L.sum(axis=1))).max() < 1e-10 * abs(L).max()
    m = M.diagonal()
    assert np.all(m > 0) and sp.csr_matrix(M - sp.diags(m)).count_nonzero() == 0
    assert np.isclose(m.sum(), surface_area(V, F))
    assert np.all(L.diagonal() > 0)
    # PSD: x^T L x >= 0 for random x
    x = np.random.default_rng(0).standard_normal((len(V), 5))
    assert np.all(np.einsum("ij,ij->j", x, L @ x) > 0)


def test_check_mesh_rejects_bad_input():
    V, F = _ico(1)
    with pytest.raises(ValueError, match=r"V must be \(n, 3\) float"):
        check_mesh(V[:, :2], F)
    with pytest.raises(ValueError, match="F must be"):
        check_mesh(V, F.astype(float))
    with pytest.raises(ValueError, match="F indices"):
        check_mesh(V, F + 1)
    with pytest.raises(ValueError, match="unreferenced"):
        check_mesh(np.vstack([V, [[5.0, 5, 5]]]), F)
    with pytest.raises(ValueError, match="finite"):
        check_mesh(np.where(np.arange(len(V))[:, None] == 0, np.nan, V), F)


def test_watertight_manifold_check():
    c = band_sphere(32, 16, 0.4)
    assert is_watertight_manifold(c.F)
    assert not is_watertight_manifold(c.F[1:])                    # a hole
    assert not is_watertight_manifold(np.vstack([c.F[:1, ::-1], c.F[1:]]))  # a flipped face
    n = len(c.V)
    glued = np.concatenate([c.F, c.F + n])
    glued[glued == 2 * n - 1] = 0                                  # two spheres sharing one vertex
    assert not is_watertight_manifold(glued)


def test_person_like_is_closed_manifold():
    c = person_like(size=96, erode=2)
    assert is_watertight_manifold(c.F, len(c.V))
    assert 0 < c.interpolated.sum() < len(c.V)
    assert trimesh.Trimesh(c.V, c.F, process=False).volume > 0     # outward orientation


# ----------------------------------------------------------------------------- harmonics
def test_sphere_eigenvalues_and_multiplicities():
    V, F = _ico(4)
    L, M = cotan_laplacian(V, F)
    h = H.manifold_harmonics(L, M, 25)
    ex = np.concatenate([[l * (l + 1)] * (2 * l + 1) for l in range(5)])
    assert abs(h.eigenvalues[0]) < 1e-6
    assert np.all(np.abs(h.eigenvalues[1:] - ex[1:]) / ex[1:] < 0.01)
    # multiplicity 2l + 1: the eigenvalues group by their nearest l(l + 1)
    l_of = np.rint((-1 + np.sqrt(1 + 4 * np.maximum(h.eigenvalues, 0))) / 2).astype(int)
    assert np.array_equal(np.bincount(l_of), 2 * np.arange(5) + 1)


@pytest.mark.parametrize("band", [400, 40])
def test_harmonics_m_orthonormal(band):
    V, F = _bumpy(3)
    L, M = cotan_laplacian(V, F)
    h = H.manifold_harmonics(L, M, 120, band=band)
    G = h.basis.T @ (M.diagonal()[:, None] * h.basis)
    assert np.abs(G - np.eye(120)).max() < 1e-8
    assert np.all(np.diff(h.eigenvalues) >= -1e-9)
    res = L @ h.basis - (M.diagonal()[:, None] * h.basis) * h.eigenvalues
    assert np.abs(res).max() < 1e-6 * h.eigenvalues[-1]
    assert (h.bands > 1) == (band < 120)


def test_band_by_band_equals_single_call():
    V, F = _ico(3)  # a sphere: clusters of 2l+1 nearly equal eigenvalues must not be split
    L, M = cotan_laplacian(V, F)
    a = H.manifold_harmonics(L, M, 150, band=400)
    b = H.manifold_harmonics(L, M, 150, band=30)
    assert b.bands > 4
    assert np.abs(a.eigenvalues - b.eigenvalues).max() < 1e-8 * a.eigenvalues[-1]
    # same spanned space: projector difference
    m = M.diagonal()[:, None]
    Pa, Pb = a.basis @ (a.basis.T * m.T), b.basis @ (b.basis.T * m.T)
    idx = a.eigenvalues < a.eigenvalues[-1] - 1e-6  # a cluster at the very end may differ in its split
    assert np.abs(a.basis[:, idx] - Pb @ a.basis[:, idx]).max() < 1e-6
    assert Pa.shape == Pb.shape


def test_project_reconstruct_eq6():
    V, F = _bumpy(3)
    L, M = cotan_laplacian(V, F)
    h = H.manifold_harmonics(L, M, 60)
    C = np.random.default_rng(1).standard_normal((60, 3))
    X = H.reconstruct(h.basis, C)                       # a band-limited signal
    assert np.allclose(H.project(h.basis, M, X), C, atol=1e-9)
    Xk = H.reconstruct(h.basis, H.project(h.basis, M, V))
    assert np.allclose(H.reconstruct(h.basis, H.project(h.basis, M, Xk)), Xk, atol=1e-9)  # idempotent
    with pytest.raises(ValueError, match="basis must be"):
        H.project(h.basis, M, V[:-1])
    with pytest.raises(ValueError, match="C must be"):
        H.reconstruct(h.basis, C[:5])


@pytest.mark.parametrize("fn", [H.band_limit_fast, H.band_limit_shift_invert])
def test_fast_matches_exact(fn):
    V, F = _bumpy(4)
    L, M = cotan_laplacian(V, F)
    k = 100
    h = H.manifold_harmonics(L, M, k, band=60)
    Xe = H.reconstruct(h.basis, H.project(h.basis, M, V))
    f = fn(L, M, V, k, surface_area(V, F), rel_width=0.03)
    assert h.eigenvalues[-1] < f.cutoff < 1.25 * h.eigenvalues[-1]   # Weyl cutoff just above lambda_k
    err = np.linalg.norm(f.X - Xe, axis=1).mean()
    effect = np.linalg.norm(V - Xe, axis=1).mean()
    assert err < 0.02 * effect
    coarse = fn(L, M, V, k, surface_area(V, F), rel_width=0.3)
    assert np.linalg.norm(coarse.X - Xe, axis=1).mean() > err    # the width controls the error


def test_filter_response_is_a_step():
    coef = H.step_coefficients(100.0, 2000.0, 400)
    lam = np.array([0.0, 20.0, 60.0, 150.0, 400.0, 2000.0])
    r = H.filter_response(coef, lam, 2000.0)
    assert np.all(np.abs(r[:3] - 1) < 0.02) and np.all(np.abs(r[3:]) < 0.02)
    above = H.step_coefficients(100.0, 2000.0, 400, keep="above")
    assert np.allclose(H.filter_response(above, lam, 2000.0) + r, 1.0)


def test_harmonics_argument_errors():
    V, F = _ico(1)
    L, M = cotan_laplacian(V, F)
    with pytest.raises(ValueError, match="k must be an int"):
        H.manifold_harmonics(L, M, len(V))
    with pytest.raises(ValueError, match="M must be positive"):
        H.manifold_harmonics(L, np.zeros(len(V)), 5)
    with pytest.raises(ValueError, match="M must be diagonal"):
        H.manifold_harmonics(L, np.ones(3), 5)
    with pytest.raises(ValueError, match="L must be a square"):
        H.manifold_harmonics(L.toarray(), M, 5)
    with pytest.raises(ValueError, match="damping"):
        H.step_coefficients(1.0, 10.0, 10, damping="gauss")
    with pytest.raises(ValueError, match="area"):
        H.weyl_cutoff(0.0, 10)


# ----------------------------------------------------------------------------- editing
@pytest.mark.parametrize("rows", ["p", "ring"])
def test_editor_matches_dense_reference(rows):
    c = band_sphere(24, 12, 0.4)
    L, M = cotan_laplacian(c.V, c.F)
    delta = L @ c.V + np.random.default_rng(2).normal(0, 1e-3, c.V.shape)
    fast = LaplacianEditor(L, c.interpolated, rows).solve(delta, c.V)
    slow = edit_dense_reference(L, c.interpolated, delta, c.V, rows)
    assert np.abs(fast - slow).max() < 1e-9
    assert np.array_equal(fast[~c.interpolated], c.V[~c.interpolated])


def test_editing_with_own_deltas_is_identity():
    c = band_sphere(32, 16, 0.4)
    L, _ = cotan_laplacian(c.V, c.F)
    r = complete_region(c.V, c.F, L, c.interpolated, c.V, None)     # X_k = X: nothing to change
    assert np.abs(r.V - c.V).max() < 1e-10


def test_complete_region_keeps_anchors_exactly():
    c = band_sphere(32, 16, 0.4)
    L, M = cotan_laplacian(c.V, c.F)
    Xk = H.band_limit_fast(L, M, c.V, 25, surface_area(c.V, c.F)).X
    r = complete_region(c.V, c.F, L, c.interpolated, Xk, 0.5 * mean_edge_length(c.V, c.F))
    assert np.array_equal(r.V[~c.interpolated], c.V[~c.interpolated])
    assert np.abs(r.V[c.interpolated] - c.V[c.interpolated]).max() > 1e-3
    with pytest.raises(ValueError, match="Xk must be"):
        complete_region(c.V, c.F, L, c.interpolated, Xk[:-1], None)
    with pytest.raises(ValueError, match="at least one vertex"):
        complete_region(c.V, c.F, L, np.zeros(len(c.V), bool), Xk, None)
    with pytest.raises(ValueError, match="anchor"):
        complete_region(c.V, c.F, L, np.ones(len(c.V), bool), Xk, None)
    with pytest.raises(ValueError, match="region must be"):
        complete_region(c.V, c.F, L, c.interpolated[:-1], Xk, None)


def test_bulge_test_resets_spikes_only():
    c = band_sphere(32, 16, 0.4)
    e = mean_edge_length(c.V, c.F)
    p = np.flatnonzero(c.interpolated)
    V = c.V.copy()
    N = vertex_normals(V, c.F)
    spike, small = p[10], p[40]
    V[spike] += 3 * e * N[spike]
    V[small] += 0.05 * e * N[small]
    out, reset, d = bulge_reset(V, c.F, c.interpolated, 0.5 * e, fix="average")       # the paper
    assert spike in reset and small not in reset
    nb = np.unique(c.F[(c.F == spike).any(axis=1)])
    nb = nb[nb != spike]
    assert np.allclose(out[spike], V[nb].mean(axis=0))
    untouched = np.setdiff1d(np.arange(len(V)), reset)
    assert np.array_equal(out[untouched], V[untouched])
    assert np.isclose(d[list(p).index(spike)], plane_distance(V, c.F, np.array([spike]))[0])
    # the default: along the normal onto the 1-ring plane, by at most cap
    from stages.complete.editing import signed_plane_distance

    s0, N0 = signed_plane_distance(V, c.F, np.array([spike]))
    out2, reset2, _ = bulge_reset(V, c.F, c.interpolated, 0.5 * e)
    assert list(reset2) == list(reset)
    assert np.allclose(out2[spike], V[spike] - s0[0] * N0[0])                    # onto the plane
    assert np.allclose(out2[untouched], V[untouched])
    out3, _, _ = bulge_reset(V, c.F, c.interpolated, 0.5 * e, cap=e)
    assert np.isclose(np.linalg.norm(out3[spike] - V[spike]), e)                 # bounded move
    with pytest.raises(ValueError, match="fix must be"):
        bulge_reset(V, c.F, c.interpolated, 0.5 * e, fix="median")
    # a vertex outside the region is never reset, however far it sticks out
    a = np.flatnonzero(~c.interpolated)[50]
    V[a] += 5 * e * N[a]
    _, reset4, _ = bulge_reset(V, c.F, c.interpolated, 0.5 * e)
    assert a not in reset4


# ----------------------------------------------------------------------------- Poisson
def test_screened_poisson_closes_the_band_sphere():
    from stages.complete.poisson import oriented_points, screened_poisson

    c = band_sphere(48, 24, 0.4)
    P, N = oriented_points(c.holed_V, c.holed_F[:, ::-1])        # wrong global orientation is fixed
    assert np.mean(np.einsum("ij,ij->i", N, P)) > 0.9
    r = screened_poisson(P, N, depth=6)
    assert is_watertight_manifold(r.F, len(r.V))
    assert np.abs(np.linalg.norm(r.V, axis=1) - 1).mean() < 0.05
    with pytest.raises(ValueError, match="P and N"):
        screened_poisson(P, N[:-1])
    with pytest.raises(ValueError, match="trim_quantile"):
        screened_poisson(P, N, trim_quantile=1.0)


# ----------------------------------------------------------------------------- untangle
def test_untangle_blends_back_only_what_folds():
    """A sphere whose cap (the set p) is pushed through the far side: the repair leaves no
    intersecting face, never moves a vertex outside p, and keeps the edit of cap points far
    from the fold; an edit that folds nothing is returned untouched."""
    from stages.complete.untangle import untangle
    from stages.interpolate.quality import self_intersecting_faces

    V, F = _ico(3)
    cap = V[:, 2] > 0.6
    edit = V.copy()
    edit[cap, 2] -= 2.4 * (V[cap, 2] - 0.6) / 0.4          # the top of the cap dives through the bottom
    assert self_intersecting_faces(edit, F).sum() > 0
    u = untangle(edit, V, F, cap)
    assert u.after == 0 and u.before > 0 and u.rounds > 1
    assert np.array_equal(u.V[~cap], V[~cap])
    assert not self_intersecting_faces(u.V, F).any()
    rim = cap & (V[:, 2] < 0.65)                            # barely moved by the edit: kept whole
    assert (u.share[rim] == 1).mean() > 0.5
    ok = V.copy()
    ok[cap] *= 1.05                                         # a bulge that folds nothing
    u2 = untangle(ok, V, F, cap)
    assert u2.rounds == 1 and u2.before == 0 and np.array_equal(u2.V, ok)
    with pytest.raises(ValueError, match="V_edit, V_base and region"):
        untangle(ok, V[:-1], F, cap)


def test_screened_poisson_keeps_its_largest_piece():
    from stages.complete.poisson import oriented_points, screened_poisson
    from stages.interpolate.quality import surface_report

    c = band_sphere(48, 24, 0.4)
    P, N = oriented_points(c.holed_V, c.holed_F)
    far = P[:60] * 0.1 + [3.0, 0.0, 0.0]                       # a small cluster far away: its own blob
    r = screened_poisson(np.vstack([P, far]), np.vstack([N, N[:60]]), depth=6)
    assert surface_report(r.V, r.F, intersections=False)["components"] == 1
    assert np.linalg.norm(r.V, axis=1).max() < 1.5


# ----------------------------------------------------------------------------- compiled solve, fast mesh helpers
def test_factor_kernel_matches_superlu():
    """The compiled triangular sweeps give SuperLU's own solution (to rounding) for 1, 3 and 5
    right-hand sides, and for a vector; a wrong shape is an error naming the expected one."""
    from stages.complete.factor import Factor

    V, F = _bumpy(3)
    L, M = cotan_laplacian(V, F)
    A = (L + sp.diags(3.0 * M.diagonal())).tocsc()
    ref = Factor(A, native=False, backend="superlu")
    fast = Factor(A, native=True, backend="superlu")
    assert fast.native and not ref.native and fast.backend == ref.backend == "superlu"
    rng = np.random.default_rng(1)
    for B in (rng.standard_normal(len(V)), rng.standard_normal((len(V), 3)), rng.standard_normal((len(V), 5))):
        x = fast.solve(B)
        assert x.shape == B.shape
        assert np.allclose(x, ref.solve(B), rtol=0, atol=1e-12 * np.abs(x).max())
        assert np.abs(A @ x - B).max() < 1e-10 * np.abs(B).max()
    with pytest.raises(ValueError, match=r"B must be \(642,\)"):
        fast.solve(np.zeros((3, 3)))


def test_factor_cholmod_matches_superlu():
    """CHOLMOD (cholespy) solves the SPD system as SuperLU does, to rounding, for a vector and for
    3 columns; "auto" takes it; an indefinite matrix is an error with backend="cholmod" and falls
    back to SuperLU's LU with "auto"."""
    pytest.importorskip("cholespy")
    from stages.complete.factor import Factor

    V, F = _bumpy(3)
    L, M = cotan_laplacian(V, F)
    A = (L + sp.diags(3.0 * M.diagonal())).tocsc()
    chol = Factor(A, backend="cholmod")
    assert chol.backend == "cholmod" and Factor(A).backend == "cholmod"
    ref = Factor(A, native=False, backend="superlu")
    rng = np.random.default_rng(2)
    for B in (rng.standard_normal(len(V)), rng.standard_normal((len(V), 3))):
        x = chol.solve(B)
        assert x.shape == B.shape
        assert np.allclose(x, ref.solve(B), rtol=0, atol=1e-12 * np.abs(x).max())
    indefinite = (L - sp.diags(50.0 * M.diagonal())).tocsc()
    with pytest.raises(ValueError, match="positive definite"):
        Factor(indefinite, backend="cholmod")
    lu = Factor(indefinite)
    assert lu.backend == "superlu"
    b = rng.standard_normal(len(V))
    assert np.abs(indefinite @ lu.solve(b) - b).max() < 1e-8 * np.abs(b).max()
    with pytest.raises(ValueError, match="backend must be one of"):
        Factor(A, backend="pardiso")


def test_shift_invert_filter_keeps_the_constant():
    """The fast filter commutes with a translation and gives a constant signal back whole
    (lambda = 0 is in every k-band; the damped step alone would scale it by ~1 +- 4e-4)."""
    V, F = _bumpy(3)
    L, M = cotan_laplacian(V, F)
    area = surface_area(V, F)
    shift = np.array([40.0, -25.0, 300.0])
    assert np.allclose(H.band_limit_shift_invert(L, M, V + shift, 30, area).X - shift,
                       H.band_limit_shift_invert(L, M, V, 30, area).X, rtol=0, atol=1e-9)
    const = np.tile([2.0, -1.0, 0.5], (len(V), 1))
    assert np.abs(H.band_limit_shift_invert(L, M, const, 30, area).X - const).max() < 1e-12


def test_factor_without_cholespy_falls_back_to_superlu(monkeypatch):
    """Without the cholespy package "auto" factors with SuperLU (the same solution) and
    "cholmod" is an error saying what to install."""
    from stages.complete import factor as FA

    V, F = _bumpy(2)
    L, M = cotan_laplacian(V, F)
    A = (L + sp.diags(3.0 * M.diagonal())).tocsc()
    monkeypatch.setattr(FA, "_cholespy", lambda: None)
    f = FA.Factor(A)
    assert f.backend == "superlu"
    b = np.random.default_rng(0).standard_normal((len(V), 3))
    assert np.abs(A @ f.solve(b) - b).max() < 1e-10 * np.abs(b).max()
    with pytest.raises(RuntimeError, match="pip install cholespy"):
        FA.Factor(A, backend="cholmod")


def test_shift_invert_filter_same_with_and_without_kernel():
    V, F = _bumpy(3)
    L, M = cotan_laplacian(V, F)
    area = surface_area(V, F)
    a = H.band_limit_shift_invert(L, M, V, 30, area, native=True, factor="superlu")
    b = H.band_limit_shift_invert(L, M, V, 30, area, native=False, factor="superlu")
    assert a.factor == b.factor == "superlu"
    assert np.abs(a.X - b.X).max() < 1e-12
    if importlib.util.find_spec("cholespy") is not None:
        c = H.band_limit_shift_invert(L, M, V, 30, area)
        assert c.factor == "cholmod"
        assert np.abs(c.X - b.X).max() < 1e-11 * np.abs(b.X).max()


def _mean_edge_reference(V, F):
    E = np.unique(np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1), axis=0)
    return float(np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1).mean())


def test_mean_edge_length_matches_row_unique_reference():
    V, F = _bumpy(2)
    assert mean_edge_length(V, F) == _mean_edge_reference(V, F)
    Fo = F[: len(F) // 2]                                      # open, with unused vertices
    assert mean_edge_length(V, Fo) == _mean_edge_reference(V, Fo)
    assert mean_edge_length(V, np.array([[0, 1, 2]])) == pytest.approx(
        np.mean([np.linalg.norm(V[0] - V[1]), np.linalg.norm(V[1] - V[2]), np.linalg.norm(V[2] - V[0])]))
    assert is_watertight_manifold(F, len(V))                    # closed: each edge once as a < b, no sort
    assert mean_edge_length(V, F, closed=True) == pytest.approx(_mean_edge_reference(V, F), rel=1e-13)


def test_untangle_local_check_equals_whole_mesh_check():
    """The check restricted to the swept neighbourhood takes the same rounds to the same mesh as
    the whole-mesh check; the neighbourhood holds every face of every new intersecting pair."""
    from stages.complete.untangle import swept_neighbourhood, untangle
    from stages.interpolate.quality import self_intersecting_faces

    V, F = _ico(3)
    cap = V[:, 2] > 0.6
    edit = V.copy()
    edit[cap, 2] -= 2.4 * (V[cap, 2] - 0.6) / 0.4
    S = swept_neighbourhood(edit, V, F)
    assert 0 < S.sum() < len(F)                                  # the far side of the cap's path is left out
    assert S[self_intersecting_faces(edit, F)].all()
    half = V + 0.5 * (edit - V)
    assert S[self_intersecting_faces(half, F)].all()
    a = untangle(edit, V, F, cap, local=True)
    b = untangle(edit, V, F, cap, local=False)
    assert np.array_equal(a.V, b.V) and a.stats() == b.stats()
    assert not swept_neighbourhood(V, V, F).any()


# ----------------------------------------------------------------------------- self-intersection prefilter
def _tangled(blend=1.0):
    """The icosphere whose cap dives through its bottom (the untangle tests' fold), blended."""
    V, F = _ico(3)
    cap = V[:, 2] > 0.6
    E = V.copy()
    E[cap, 2] -= 2.4 * (V[cap, 2] - 0.6) / 0.4
    return V, V + blend * (E - V), F


def _pair_faces(pairs, m):
    out = np.zeros(m, bool)
    out[pairs.ravel()] = True
    return out


def test_candidate_pairs_on_analytic_triangles():
    """Crossing triangles are candidates, triangles 1e-3 apart are not, touching ones (within
    eps) are; a shared edge never is, a shared vertex only when a face folds through the other."""
    from stages.common.intersect import candidate_faces, candidate_pairs_reference

    T = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    F = np.array([[0, 1, 2], [3, 4, 5]])
    cases = {
        "crossing": (np.array([[0.2, 0.2, -0.5], [0.2, 0.2, 0.5], [2, 2, 0]]), True),
        "above": (T + [0.0, 0.0, 1e-3], False),
        "touching": (np.array([[0.2, 0.2, 0.0], [0.2, 0.3, 1], [0.3, 0.2, 1]]), True),
        "coplanar overlap": (T + [0.3, 0.3, 0.0], True),
        "coplanar apart": (T + [1.2, 0.0, 0.0], False),
    }
    for name, (U, want) in cases.items():
        V = np.vstack([T, U])
        flag, count = candidate_faces(V, F, eps=1e-9)
        assert (count == 1) == want and flag.all() == want, name
        assert len(candidate_pairs_reference(V, F, eps=1e-9)) == int(want), name
    # sharing vertex 0: folded through the first face, or standing up off it
    fold = np.vstack([T, [[0.6, 0.6, 0.5], [0.6, 0.6, -0.5]]])
    up = np.vstack([T, [[0.0, 0.0, 1.0], [-1.0, 0.0, 1.0]]])
    Fv = np.array([[0, 1, 2], [0, 3, 4]])
    assert candidate_faces(fold, Fv, eps=1e-9)[1] == 1 and candidate_faces(up, Fv, eps=1e-9)[1] == 0
    # sharing the edge 0-1, folded flat onto the first face: never a candidate (pymeshlab skips it)
    edge = np.vstack([T, [[0.5, 0.5, 0.0]]])
    assert candidate_faces(edge, np.array([[0, 1, 2], [1, 0, 3]]), eps=1e-9)[1] == 0
    # a duplicate face always is
    assert candidate_faces(T, np.array([[0, 1, 2], [2, 1, 0]]), eps=1e-9)[1] == 1


@pytest.mark.parametrize("blend", [1.0, 0.9, 0.8])
def test_candidate_kernel_matches_numpy_reference(blend):
    """The compiled grid + separating-axis prefilter flags the faces of the numpy brute force's
    pairs and counts as many, on the whole mesh and with only the moved faces active."""
    from stages.common.intersect import candidate_faces, candidate_pairs_reference

    V0, V, F = _tangled(blend)
    moved = np.any(V != V0, axis=1)[F].any(axis=1)
    c = V[F].mean(axis=1)
    corner = moved & (c[:, 0] < np.median(c[moved, 0]))          # a grid spanning part of the fold
    for active in (None, moved, corner, np.zeros(len(F), bool)):
        ref = candidate_pairs_reference(V, F, active)
        for threads in (1, 3):                                      # chunks of 1024 faces: 2 of them busy
            flag, count = candidate_faces(V, F, active, threads=threads)
            assert count == len(ref)
            assert count > 0 or blend < 0.9 or (active is not None and not active.any())  # the fold: blend >= 0.9
            assert np.array_equal(flag, _pair_faces(ref, len(F)))


def test_self_intersections_equal_pymeshlab_whole_mesh():
    """The prefiltered check (pymeshlab on the candidates' faces) selects exactly pymeshlab's
    whole-mesh faces: on the fold at several blends, with and without the moved faces as the
    active set, on a clean sphere (no candidate at all) and on a noisy one."""
    from stages.common.intersect import candidate_faces, self_intersections
    from stages.interpolate.quality import self_intersecting_faces

    for blend in (1.0, 0.95, 0.9, 0.8):
        V0, V, F = _tangled(blend)
        ref = self_intersecting_faces(V, F)
        moved = np.any(V != V0, axis=1)[F].any(axis=1)
        assert np.array_equal(self_intersections(V, F), ref)
        assert np.array_equal(self_intersections(V, F, moved), ref)
    V0, _, F = _tangled()
    assert candidate_faces(V0, F)[1] == 0 and not self_intersections(V0, F).any()
    W = V0 + np.random.default_rng(3).standard_normal(V0.shape) * 0.08
    ref = self_intersecting_faces(W, F)
    assert ref.any() and np.array_equal(self_intersections(W, F), ref)
    assert np.array_equal(self_intersections(W, F, native=False), ref)
    with pytest.raises(ValueError, match=r"expected active \(1280,\) bool"):
        self_intersections(W, F, np.ones(3, bool))


def test_untangle_without_the_compiled_prefilter_takes_the_same_steps(monkeypatch):
    """Where the prefilter does not build, untangle checks pymeshlab on the swept neighbourhood:
    the same rounds to the same mesh as with the prefilter and as the whole-mesh check."""
    import stages.complete.untangle as U

    V0, E, F = _tangled()
    cap = V0[:, 2] > 0.6
    grid = U.untangle(E, V0, F, cap)
    monkeypatch.setattr(U, "native_available", lambda: False)
    swept = U.untangle(E, V0, F, cap)
    whole = U.untangle(E, V0, F, cap, local=False)
    assert grid.rounds > 1 and grid.after == 0
    for u in (swept, whole):
        assert np.array_equal(u.V, grid.V) and u.stats() == grid.stats()
