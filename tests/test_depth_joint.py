"""Front and back integrated together, tied at the silhouette (stages.depth.joint)."""
import numpy as np
import pytest

from stages.depth.bini import bilateral_integration
from stages.depth.joint import integrate_pair, rim_coupling
from stages.depth.views import integrate_back


def ellipsoid(H, a, b, c, s):
    """Orthographic front / back normals, mask and front height of x²/a² + y²/b² + z²/c² = 1."""
    v, u = np.mgrid[0:H, 0:H]
    x, y = (u - (H - 1) / 2) * s, -(v - (H - 1) / 2) * s
    q = 1 - (x / a) ** 2 - (y / b) ** 2
    mask = q > 0
    z = c * np.sqrt(np.maximum(q, 0))
    nf = np.stack([x / a ** 2, y / b ** 2, z / c ** 2], -1)
    nb = np.stack([x / a ** 2, y / b ** 2, -z / c ** 2], -1)
    nf /= np.linalg.norm(nf, axis=-1, keepdims=True)
    nb /= np.linalg.norm(nb, axis=-1, keepdims=True)
    nf[~mask], nb[~mask] = (0, 0, 1), (0, 0, -1)
    return nf, nb, mask, z


def test_coupled_maps_meet_and_recover_the_thickness():
    s = 0.01
    nf, nb, mask, z = ellipsoid(64, 0.28, 0.3, 0.15, s)
    rf, rb, info = integrate_pair(nf, nb, mask, mask, pixel_size=s, rim_weight=1.0, nonpositive="clamp",
                                  solver="direct")
    c = (32, 32)
    assert info["rim_pixels"] > 100
    assert rf.depth[c] - rb.depth[c] == pytest.approx(2 * z[c], rel=0.03)   # separately: arbitrary
    ok = rf.valid & rb.valid
    assert np.abs(rf.depth[ok] - z[ok]).mean() < 0.1 * z.max()              # no free offset left
    assert np.abs(rb.depth[ok] + z[ok]).mean() < 0.1 * z.max()
    assert info["rim_gap_median"] < 0.2 * s


def test_zero_weight_is_two_separate_integrations():
    s = 0.01
    nf, nb, mask, _ = ellipsoid(40, 0.18, 0.19, 0.1, s)
    kw = dict(pixel_size=s, nonpositive="clamp", solver="direct", tol=1e-8)
    rf, rb, info = integrate_pair(nf, nb, mask, mask, rim_weight=0.0, **kw)
    sf = bilateral_integration(nf, mask, **kw)
    sb = integrate_back(nb, mask, **kw)
    ok = rf.valid
    for a, b in ((rf.depth, sf.depth), (rb.depth, sb.depth)):
        assert np.abs((a[ok] - a[ok].mean()) - (b[ok] - b[ok].mean())).max() < 1e-6


def test_rim_coupling_skips_walls():
    """A flat plate seen face on: its contour normals face the camera, so nothing is a rim."""
    H = 20
    mask = np.zeros((H, H), bool)
    mask[4:16, 3:17] = True
    nf = np.zeros((H, H, 3))
    nf[..., 2] = 1.0
    nb = -nf
    fp, bp, gap = rim_coupling(mask, mask, nf, nb, rim_nz=0.5)
    assert len(gap) == 0
    fp, bp, gap = rim_coupling(mask, mask, nf * 0 + [0.9, 0, 0.1], nb * 0 + [0.9, 0, -0.1], rim_nz=0.5)
    assert len(gap) == 12 * 14 - 10 * 12            # grazing normals: every contour pixel is a rim
    assert np.all(gap >= 0) and fp.max() < mask.sum() and bp.max() < mask.sum()
    # normals leaning right: only the right-hand contour falls towards its rim (a gap > 0 there)
    v, u = np.nonzero(mask)
    right = u[fp] == 16
    assert np.all(gap[right] > 0) and np.all(gap[u[fp] == 3] == 0)


def test_rim_gap_of_a_cylinder_edge():
    """A horizontal cylinder of radius R seen side on: the gap the normals give at the contour pixel is
    the true one (2 sqrt(2 R d) - ..., within the sqrt model's accuracy)."""
    s, R, H, W = 0.01, 0.2, 60, 10
    v = np.arange(H)
    y = -(v - (H - 1) / 2) * s
    inside = np.abs(y) < R
    zc = np.sqrt(np.maximum(R ** 2 - y ** 2, 0))
    nf = np.zeros((H, W, 3))
    nf[..., 1] = (y / R)[:, None]
    nf[..., 2] = (zc / R)[:, None]
    nb = nf.copy()
    nb[..., 2] *= -1
    mask = np.repeat(inside[:, None], W, 1)
    fp, bp, gap = rim_coupling(mask, mask, nf, nb, rim_nz=0.9, pixel=s)
    vv, uu = np.nonzero(mask)
    top = vv[fp] == vv.min()
    mid = top & (uu[fp] > 1) & (uu[fp] < W - 2)
    true_gap = 2 * zc[vv.min()]
    assert np.allclose(gap[mid], true_gap, rtol=0.25)


def test_k0_matches_stacked_least_squares():
    """k = 0 (w = 1/2): one linear least-squares problem, solved here from its stacked rows."""
    rng = np.random.default_rng(1)
    s = 0.02
    nf, nb, mask, _ = ellipsoid(14, 0.12, 0.13, 0.08, s)
    nf = nf + 0.03 * rng.standard_normal(nf.shape)
    nb = nb + 0.03 * rng.standard_normal(nb.shape)
    nf[..., 2] = np.abs(nf[..., 2])
    nb[..., 2] = -np.abs(nb[..., 2])
    nf /= np.linalg.norm(nf, axis=-1, keepdims=True)
    nb /= np.linalg.norm(nb, axis=-1, keepdims=True)
    lam = 0.5
    rf, rb, _ = integrate_pair(nf, nb, mask, mask, pixel_size=s, rim_weight=lam, rim_huber=0.0, k=0.0,
                               nonpositive="clamp",
                               clamp_nz=0.05, solver="direct", tol=1e-14, max_iter=3, rim_tol=0.0)
    n = int(mask.sum())
    idx = -np.ones(mask.shape, int)
    idx[mask] = np.arange(n)
    rows, rhs = [], []

    def slope_rows(nm, off):
        c = nm[..., 2] / s
        for (dv, du, g) in ((0, 1, -nm[..., 0]), (1, 0, nm[..., 1])):
            for v, u in zip(*np.nonzero(mask)):
                for sg in (1, -1):
                    v2, u2 = v + sg * dv, u + sg * du
                    if 0 <= v2 < mask.shape[0] and 0 <= u2 < mask.shape[1] and mask[v2, u2]:
                        r = np.zeros(2 * n)
                        r[off + idx[v2, u2]] += sg * c[v, u] * np.sqrt(0.5)
                        r[off + idx[v, u]] -= sg * c[v, u] * np.sqrt(0.5)
                        rows.append(r)
                        rhs.append(g[v, u] * np.sqrt(0.5))

    nfc = nf.copy()
    slope_rows(nfc, 0)
    slope_rows(-nb, n)
    fp, bp, gap = rim_coupling(mask, mask, nf, nb, pixel=s, clamp_nz=0.05)
    w = np.sqrt(lam) / s
    for i in range(len(gap)):
        r = np.zeros(2 * n)
        r[fp[i]] += w
        r[n + bp[i]] -= w
        rows.append(r)
        rhs.append(w * gap[i])
    A, b = np.array(rows), np.array(rhs)
    x = np.linalg.lstsq(A, b, rcond=None)[0]
    x -= x.mean()                                   # one joint piece, no prior: zero mean of both maps
    got = np.concatenate([rf.depth[mask], rb.depth[mask]])
    assert np.abs(got - x).max() < 1e-6 * max(1.0, np.abs(x).max())


def test_bad_input():
    nf, nb, mask, _ = ellipsoid(12, 0.1, 0.1, 0.05, 0.02)
    with pytest.raises(ValueError, match="rim_weight"):
        integrate_pair(nf, nb, mask, mask, rim_weight=-1.0)
    with pytest.raises(ValueError, match="one shape"):
        integrate_pair(nf, nb, mask, mask[:-1], rim_weight=1.0)


def _laplacian_blocks(rng, sizes):
    """Random symmetric 5-point-like CSR blocks (a path graph plus a few random edges each)."""
    import scipy.sparse as sp

    blocks = []
    for n in sizes:
        i = np.concatenate([np.arange(n - 1), rng.integers(0, n, 3)])
        j = np.concatenate([np.arange(1, n), rng.integers(0, n, 3)])
        keep = i != j
        w = rng.uniform(0.1, 1.0, keep.sum())
        A = sp.coo_matrix((w, (i[keep], j[keep])), shape=(n, n)).tocsr()
        A = A + A.T
        L = (sp.diags(np.asarray(A.sum(1)).ravel() + rng.uniform(0, 0.1, n)) - A).tocsr()
        L.sort_indices()
        blocks.append(L)
    return blocks


def test_block_coupled_pattern_equals_block_diag_plus_coupling():
    """The fixed-pattern assembly is block_diag + the coupling Laplacian, value for value, with new
    data and weights written into the same object (and the old path's _coupling_matrix as reference)."""
    import scipy.sparse as sp

    from stages.depth.system import BlockCoupledPattern

    rng = np.random.default_rng(3)
    Lf, Lb = _laplacian_blocks(rng, (9, 7))
    for fp, bp, exact in ((np.array([0, 3, 8, 5]), np.array([6, 0, 2, 1]), True),    # one edge per unknown (the rim's)
                          (np.array([0, 3, 8, 5]), np.array([6, 0, 2, 2]), False)):  # back unknown 2 twice
        _check_pattern(rng, Lf, Lb, fp, bp, exact)
    # no edges: the block diagonal itself
    J = BlockCoupledPattern((Lf, Lb), np.zeros(0, int), np.zeros(0, int)).assemble((Lf.data, Lb.data), np.zeros(0))
    assert np.array_equal(J.toarray(), sp.block_diag((Lf, Lb)).toarray())


def _check_pattern(rng, Lf, Lb, fp, bp, exact):
    import scipy.sparse as sp

    from stages.depth.joint import _coupling_matrix
    from stages.depth.system import BlockCoupledPattern

    pat = BlockCoupledPattern((Lf, Lb), fp, 9 + bp)
    J0 = None
    for _ in range(3):
        Lf.data[:] = rng.uniform(-1, 1, Lf.nnz)
        Lb.data[:] = rng.uniform(-1, 1, Lb.nnz)
        w = rng.uniform(0, 2, len(fp))
        J = pat.assemble((Lf.data, Lb.data), w)
        ref = (sp.block_diag((Lf, Lb), format="csr") + _coupling_matrix(fp, bp, 9, 7, w)).tocsr()
        assert J0 is None or J is J0
        J0 = J
        assert J.has_sorted_indices and np.all(np.diff(J.indices[J.indptr[0]:J.indptr[1]]) > 0)
        if exact:     # each slot sums at most one block entry and one edge term: the same rounding
            assert np.array_equal(J.toarray(), ref.toarray())
        else:         # an unknown in two edges: summed in another order
            assert np.allclose(J.toarray(), ref.toarray(), rtol=1e-14, atol=1e-14)
            assert np.abs(J.toarray() - ref.toarray()).max() < 1e-14


def test_block_coupled_pattern_bad_input():
    from stages.depth.system import BlockCoupledPattern

    Lf, Lb = _laplacian_blocks(np.random.default_rng(0), (5, 4))
    with pytest.raises(ValueError, match="distinct unknowns"):
        BlockCoupledPattern((Lf, Lb), np.array([0]), np.array([9]))
    with pytest.raises(ValueError, match="distinct unknowns"):
        BlockCoupledPattern((Lf, Lb), np.array([2]), np.array([2]))
    pat = BlockCoupledPattern((Lf, Lb), np.array([0]), np.array([6]))
    with pytest.raises(ValueError, match="weights"):
        pat.assemble((Lf.data, Lb.data), np.ones(2))


def test_amg_damping_options_solve_and_validate():
    """Both prolongation dampings give a preconditioner with which CG reaches the tolerance."""
    import scipy.sparse as sp

    from stages.depth.solvers import AMGCG

    n = 30
    L1 = sp.diags([-np.ones(n - 1), 2 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1])
    L = (sp.kronsum(L1, L1) + 1e-3 * sp.identity(n * n)).tocsr()
    b = np.random.default_rng(0).standard_normal(n * n)
    for damping in ("arnoldi", "gershgorin"):
        x, its = AMGCG(rtol=1e-8, maxiter=200, damping=damping).solve(L, b, np.zeros(n * n))
        assert np.linalg.norm(L @ x - b) <= 1e-8 * np.linalg.norm(b) and its < 60
    with pytest.raises(ValueError, match="damping"):
        AMGCG(damping="none").solve(L, b, np.zeros(n * n))


def test_arnoldi_radius_is_pyamgs_estimate():
    """The faster Arnoldi gives pyamg's approximate_spectral_radius (its reference) to rounding, from
    the same start, on a nonsymmetric D^-1 L with a prior diagonal (and on a 3 x 3 breakdown case)."""
    import scipy.sparse as sp
    from pyamg.util.linalg import approximate_spectral_radius

    from stages.depth.solvers import arnoldi_spectral_radius

    rng = np.random.default_rng(2)
    n = 25
    L1 = sp.diags([-np.ones(n - 1), 2 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1])
    L = (sp.kronsum(L1, L1) + sp.diags(rng.uniform(0, 0.5, n * n))).tocsr()
    S = sp.diags(1.0 / L.diagonal()) @ L
    for A in (S.tocsr(), np.diag([3.0, 1.0, 2.0])):
        v0 = rng.random((A.shape[0], 1))
        ref = approximate_spectral_radius(A, initial_guess=v0.copy())
        got = arnoldi_spectral_radius(A, v0.copy())
        assert got == pytest.approx(ref, rel=1e-12)
    assert arnoldi_spectral_radius(np.diag([3.0, 1.0, 2.0]), np.ones(3)) == pytest.approx(3.0, rel=1e-2)


def test_amg_setup_with_the_fast_radius_is_pyamgs():
    """The hierarchy built with the fast estimate is the one pyamg's own loop builds (same
    prolongators to rounding), and pyamg's function is put back afterwards."""
    import pyamg.aggregation.smooth as smooth
    import scipy.sparse as sp

    from stages.depth.solvers import AMGCG

    n = 40
    L1 = sp.diags([-np.ones(n - 1), 2 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1])
    L = (sp.kronsum(L1, L1) + 1e-4 * sp.identity(n * n)).tocsr()
    orig = smooth.approximate_spectral_radius
    fast, ref = AMGCG(damping="arnoldi", max_coarse=20), AMGCG(damping="arnoldi-pyamg", max_coarse=20)
    fast._setup(L)
    ref._setup(L)
    assert smooth.approximate_spectral_radius is orig
    assert len(fast._P) == len(ref._P) >= 2
    for a, b in zip(fast._P, ref._P):
        # (to 2e-10 on the 34-row coarse level, where 15 Arnoldi steps lose orthogonality differently)
        assert a.shape == b.shape and abs(a - b).max() < 1e-9 * abs(b).max()


def test_pcg_with_loop_dot_is_the_blas_iteration():
    """CG with the einsum inner product takes the BLAS one's steps (same count, same x to rounding)."""
    import scipy.sparse as sp

    from stages.depth.solvers import loop_dot, pcg

    n = 20
    L1 = sp.diags([-np.ones(n - 1), 2 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1])
    L = (sp.kronsum(L1, L1) + 1e-2 * sp.identity(n * n)).tocsr()
    b = np.random.default_rng(4).standard_normal(n * n)
    d = 1.0 / L.diagonal()
    x1, i1 = pcg(L, b, np.zeros(n * n), lambda r: d * r, 1e-6, 500)
    x2, i2 = pcg(L, b, np.zeros(n * n), lambda r: d * r, 1e-6, 500, dot=loop_dot)
    assert i1 == i2 > 10 and np.abs(x1 - x2).max() < 1e-9 * np.abs(x1).max()
    assert np.linalg.norm(L @ x2 - b) <= 1e-6 * np.linalg.norm(b)
    assert loop_dot(np.arange(4.0), np.ones(4)) == 6.0
