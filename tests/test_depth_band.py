"""The clothing band prior (stages.depth.band and the band term of stages.depth.bini)."""
import numpy as np
import pytest
from scipy.optimize import minimize

from stages.depth.band import BandParams, bounds, standoff, thickness
from stages.depth.bini import bilateral_integration
from stages.depth.views import integrate_back


def plane_normals(H, W, a, b):
    """Unit normals of the orthographic surface z = a x + b y (x right, y up; pixel size 1)."""
    n = np.empty((H, W, 3))
    n[..., 0], n[..., 1], n[..., 2] = -a, -b, 1.0
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def grid_xy(H, W, s=1.0):
    v, u = np.mgrid[0:H, 0:W]
    return (u - (W - 1) / 2) * s, -(v - (H - 1) / 2) * s


# --------------------------------------------------------------------------- band geometry
def test_standoff_is_distance_to_body_silhouette():
    mask = np.zeros((9, 20), bool)
    mask[2:7, 2:18] = True
    body = np.zeros_like(mask)
    body[2:7, 8:12] = True
    e = standoff(mask, body, 0.5)
    assert np.all(e[body] == 0) and np.all(e[~mask] == 0)
    assert e[4, 7] == pytest.approx(0.5) and e[4, 2] == pytest.approx(3.0) and e[4, 17] == pytest.approx(3.0)
    assert not standoff(mask, np.zeros_like(mask), 1.0).any()


def test_thickness_is_base_on_tight_and_grows_near_loose_clothing():
    mask = np.zeros((40, 40), bool)
    body = np.zeros_like(mask)
    body[5:35, 15:25] = True
    mask |= body
    mask[25:35, 5:35] = True             # a skirt 10 px wider on both sides at the bottom
    p = BandParams(base=0.02, loose=1.0, radius=10.0, tol=0.0)
    m = thickness(mask, body, 1.0, p)
    assert m[8, 20] == pytest.approx(0.02)             # 17 rows above the skirt: tight
    # columns 10..30 are within reach of column 20; the farthest skirt pixel there is column 30, 6 px
    # right of the body's last column (24)
    assert m[30, 20] == pytest.approx(0.02 + 6.0)
    assert np.all(m >= 0.02)


def test_bounds_sides_and_perspective_directions():
    prior = np.array([[1.0, np.nan]])
    p = BandParams(tol=0.1)
    lo, hi = bounds(prior, 0.5, "front", p)
    assert (lo[0, 0], hi[0, 0]) == pytest.approx((0.9, 1.5)) and np.isnan(lo[0, 1])
    lo, hi = bounds(prior, 0.5, "back", p)
    assert (lo[0, 0], hi[0, 0]) == pytest.approx((0.5, 1.1))
    lo, hi = bounds(prior * 3, 0.5, "front", p, perspective=True)     # nearer = smaller distance
    assert (lo[0, 0], hi[0, 0]) == pytest.approx((2.5, 3.1))
    lo, hi = bounds(prior * 3, 0.5, "back", p, perspective=True)
    assert (lo[0, 0], hi[0, 0]) == pytest.approx((2.9, 3.5))
    with pytest.raises(ValueError, match="side"):
        bounds(prior, 0.5, "left", p)
    with pytest.raises(ValueError, match="radius"):
        BandParams(radius=-1.0)


# --------------------------------------------------------------------------- the band term
def test_surface_inside_band_keeps_bini_shape():
    H, W = 16, 20
    x, y = grid_xy(H, W)
    n = plane_normals(H, W, 0.05, -0.02)
    mask = np.ones((H, W), bool)
    plain = bilateral_integration(n, mask, k=0.0, solver="direct", tol=1e-10)
    lo, hi = np.full((H, W), -100.0), np.full((H, W), 100.0)
    res = bilateral_integration(n, mask, k=0.0, solver="direct", tol=1e-10, prior_weight=1.0, prior_bounds=(lo, hi))
    a, b = plain.depth - plain.depth.mean(), res.depth - res.depth.mean()
    assert np.abs(a - b).max() < 1e-6                      # the shape is BiNI's alone
    assert np.all((res.depth >= lo - 1e-9) & (res.depth <= hi + 1e-9))
    assert abs(res.depth.mean()) < 1.0                     # started in the band's middle (0), stays there


def test_band_fixes_the_offset_of_a_plane_with_a_wrong_tilt():
    """Normals of a tilted plane against a flat band [0, 1]: the result keeps inside it, at the cost of the tilt."""
    H, W = 12, 40
    n = plane_normals(H, W, 0.2, 0.0)                     # unconstrained: z spans ~7.8 across the width
    mask = np.ones((H, W), bool)
    lo, hi = np.zeros((H, W)), np.ones((H, W))
    res = bilateral_integration(n, mask, k=0.0, solver="direct", tol=1e-12, max_iter=200, prior_weight=50.0,
                                prior_bounds=(lo, hi))
    z = res.depth
    assert z.min() > -0.1 and z.max() < 1.1              # strong weight: nearly a hard band
    assert np.ptp(z) > 0.9                                 # and still slopes as far as the band allows


def test_band_matches_a_generic_convex_solver():
    """k = 0: the band problem is convex; its minimiser from L-BFGS equals the active-set result."""
    rng = np.random.default_rng(0)
    H, W = 7, 8
    n = plane_normals(H, W, 0.3, 0.1) + 0.05 * rng.standard_normal((H, W, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    mask = np.ones((H, W), bool)
    mask[0, :3] = False
    lo = rng.uniform(-0.5, 0.0, (H, W))
    hi = lo + rng.uniform(0.2, 1.0, (H, W))
    lo[3, 3] = hi[3, 3] = np.nan                           # a pixel without a prior
    wgt = 0.7
    res = bilateral_integration(n, mask, k=0.0, solver="direct", tol=1e-14, max_iter=300, prior_weight=wgt,
                                prior_bounds=(lo, hi))
    # the energy of eq. 3 with w = 1/2 plus the band term, written directly
    idx = -np.ones((H, W), int)
    idx[mask] = np.arange(mask.sum())
    vv, uu = np.nonzero(mask)
    cz = n[..., 2]
    terms = []
    for (dv, du, gx, sgn) in ((0, 1, -n[..., 0], 1.0), (1, 0, n[..., 1], 1.0)):
        for p_v, p_u in zip(vv, uu):
            for side in (+1, -1):
                q_v, q_u = p_v + side * dv, p_u + side * du
                if 0 <= q_v < H and 0 <= q_u < W and mask[q_v, q_u]:
                    terms.append((idx[p_v, p_u], idx[q_v, q_u], side, cz[p_v, p_u], gx[p_v, p_u]))
    terms = np.array(terms)
    P, Q, S, C, G = terms[:, 0].astype(int), terms[:, 1].astype(int), terms[:, 2], terms[:, 3], terms[:, 4]
    blo, bhi = lo[mask], hi[mask]
    has = np.isfinite(blo)

    def f(z):
        # forward difference (side +1): c (z_q - z_p) - g ; backward (side -1): c (z_p - z_q) - g
        r = C * S * (z[Q] - z[P]) - G
        d = np.where(has, np.maximum(np.nan_to_num(blo) - z, 0) + np.maximum(z - np.nan_to_num(bhi), 0), 0)
        return 0.5 * (r ** 2).sum() + wgt * (d ** 2).sum()

    z0 = np.zeros(mask.sum())
    ref = minimize(f, z0, method="L-BFGS-B", options={"maxiter": 20000, "ftol": 1e-15, "gtol": 1e-12})
    got = res.depth[mask]
    assert f(got) <= ref.fun + 1e-7
    assert np.abs(got - ref.x).max() < 1e-3


def test_band_on_the_back_map_both_views_agree():
    H, W = 10, 14
    n = -plane_normals(H, W, 0.1, 0.0)                    # a back surface: n_z < 0
    mask = np.ones((H, W), bool)
    lo, hi = np.full((H, W), -1.0), np.full((H, W), -0.8)
    kw = dict(k=0.0, solver="direct", tol=1e-12, max_iter=200, prior_weight=10.0, prior_bounds=(lo, hi))
    a = integrate_back(n, mask, view="negate", **kw).depth
    b = integrate_back(n, mask, view="mirror", **kw).depth
    assert np.abs(a - b).max() < 1e-6
    assert a.min() > -1.05 and a.max() < -0.75


def test_band_bad_input():
    n = plane_normals(4, 4, 0, 0)
    mask = np.ones((4, 4), bool)
    with pytest.raises(ValueError, match="lo <= hi"):
        bilateral_integration(n, mask, prior_weight=1.0, prior_bounds=(np.ones((4, 4)), np.zeros((4, 4))))
    with pytest.raises(ValueError, match="not both"):
        bilateral_integration(n, mask, prior_weight=1.0, prior=np.zeros((4, 4)),
                              prior_bounds=(np.zeros((4, 4)), np.ones((4, 4))))
    with pytest.raises(ValueError, match=r"\(4, 4\)"):
        bilateral_integration(n, mask, prior_weight=1.0, prior_bounds=(np.zeros((3, 4)), np.ones((4, 4))))
