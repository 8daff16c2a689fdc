"""Front and back integrated together, tied along the silhouette (as ECON's d-BiNI couples them).

Integrated one at a time (:mod:`stages.depth.bini`), each map is right up to a free offset and a
shape error that grows towards the silhouette, where the normals turn away from the camera and
a small error of the predicted normal is a large error of the slope. Yet both surfaces must meet
there. This module minimises the two maps' energies (paper eq. 3, with their priors) plus a rim
term, in one linear system per IRLS iteration::

    E = E_front(z_f) + E_back(z_b) + rim_weight * sum_p sigma^2 rho(z_f(p) - z_b(p) - t_f(p) - t_b(p))

over the contour pixels p of the common mask, rho a Huber loss (``rim_huber``; IRLS weights
updated with the bilateral ones). A contour pixel lies a distance d_p (pixels) inside
the rim, where the surface turns vertical; near it the height behaves like ``z0 +- c sqrt(d)``
(:mod:`stages.stitch.align`), so the surface at p stands ``t = 2 d_p * slope(p)`` off the rim, and
the slope towards the rim is known from the *given* normal at p (o the outward contour normal in
the image, (u right, v down); s the pixel size)::

    t(p) = 2 d_p s max(n_x o_u - n_y o_v, 0) / |n_z|

The targets are constants, so the rim term only adds front-back edges to the graph Laplacian of
the two maps: the joint matrix stays one and the AMG preconditioner works as for one map. (A
first version extrapolated from the unknowns, ``(1 + k) z(p) - k z(q)``, as stitch does: its
``-k`` entries made the AMG stall, 10 iterations took 277 s on p00_skirt; lagging that
extrapolation by one iteration instead was unstable at rim weights >= 1.)

The unknowns are those of the single-map integration (orthographic camera-frame z; perspective
-log of the distance), the back map integrated by negation on the front grid
(:func:`stages.depth.views.integrate_back`, view "negate"), so both live on the same rays and
meet where they are equal. A contour pixel where either given normal still faces the camera
(``|n_z| > rim_nz``: a sole, a hem seen edge-on, a wall) is no rim and is not coupled.

Speed (issue 15): the joint matrix is filled on a pattern built once
(:class:`stages.depth.system.BlockCoupledPattern`), and the AMG set-up and CG use the faster
spectral-radius estimate and non-BLAS inner products of :mod:`stages.depth.solvers`: with the
stage's rim term and band, against a628734 (``bench/joint_speed.py``, best of 2, load 3.6-4.0),
p00_skirt 3.27 -> 1.00 s, p01_dress 17.6 -> 4.1 s, p04_hips 13.9 -> 3.7 s, the same IRLS and CG
iteration counts and depth maps within 2e-12 m. Most of that is BLAS's second thread waiting for a
busy core: with ``OPENBLAS_NUM_THREADS=1`` (or an idle second core) the old code takes 0.63 / 3.35
/ 3.32 s and the new 0.58 / 3.16 / 2.97 s (1.06-1.12x, load 1.6-1.9); the old code's times spread
over 3.2-19 s on p01_dress within one run, the new 2.9-3.9 s.

Free offsets: front and back of a coupled piece move together; each connected piece of the
joint graph (front components, back components, the rim terms between them) with no active
prior is shifted to zero mean of its unknowns (both maps' pixels).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .bini import BilateralIntegrator, IntegrationResult, _Problem, energy_settled
from .solvers import make_solver
from .system import BlockCoupledPattern


def rim_coupling(valid_f: np.ndarray, valid_b: np.ndarray, normals_f: np.ndarray, normals_b: np.ndarray,
                 rim_nz: float = 0.5, pixel: float = 1.0,
                 clamp_nz: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rim terms of two maps on one grid (module docstring).

    Parameters
    ----------
    valid_f, valid_b : (H, W) bool     pixels with an unknown in each map (unknowns in row-major order)
    normals_f, normals_b : (H, W, 3)   the given normals (front: n_z > 0, back: n_z < 0)
    rim_nz : float                     a contour pixel whose |n_z| exceeds this in either map is a wall
    pixel : float                      the unknown's change per unit of slope and pixel (orthographic:
                                       the pixel size; perspective, on -log d: 1 / fx)
    clamp_nz : float                   |n_z| below this counts as this (a grazing normal's slope is unbounded)

    Returns
    -------
    fp, bp : (m,) int64    unknown indices of the coupled pixels in the front and in the back map
    gap : (m,) float64     the target ``z_f(p) - z_b(p) = t_f(p) + t_b(p)`` (>= 0)
    """
    from stages.stitch.align import rim_geometry

    valid_f, valid_b = np.asarray(valid_f, bool), np.asarray(valid_b, bool)
    common = valid_f & valid_b
    idx_f = np.full(common.size, -1, np.int64)
    idx_f[valid_f.ravel()] = np.arange(int(valid_f.sum()))
    idx_b = np.full(common.size, -1, np.int64)
    idx_b[valid_b.ravel()] = np.arange(int(valid_b.sum()))
    r = rim_geometry(common)
    o_v, o_u = -r.inward[:, 0], -r.inward[:, 1]
    t, rim = np.zeros(len(r.pix)), np.ones(len(r.pix), bool)
    for nm in (normals_f, normals_b):
        n = np.asarray(nm, np.float64).reshape(-1, 3)[r.pix]
        nz = np.abs(n[:, 2])
        rim &= nz <= rim_nz
        t += 2 * r.dist * pixel * np.maximum(n[:, 0] * o_u - n[:, 1] * o_v, 0.0) / np.maximum(nz, clamp_nz)
    p = r.pix[rim]
    return idx_f[p], idx_b[p], t[rim]


def _coupling_matrix(fp, bp, nf: int, nb: int, w: np.ndarray) -> sp.csr_matrix:
    """``A^T diag(w) A`` for the residuals ``z_f(p) - z_b(p)`` (x = [z_f; z_b]): front-back edges of
    a graph Laplacian."""
    i, j = fp, nf + bp
    rows = np.concatenate([i, j, i, j])
    cols = np.concatenate([i, j, j, i])
    vals = np.concatenate([w, w, -w, -w])
    return sp.csr_matrix((vals, (rows, cols)), shape=(nf + nb, nf + nb))


def _joint_shift(prob_f: _Problem, prob_b: _Problem, fp, bp) -> tuple[np.ndarray, np.ndarray]:
    """Per-unknown shifts that put every unheld joint piece at zero mean (module docstring)."""
    from scipy.sparse.csgraph import connected_components

    lf, lb = prob_f.g.labels, prob_b.g.labels
    cf, cb = prob_f.g.n_components, prob_b.g.n_components
    links = sp.coo_matrix((np.ones(len(fp)), (lf[fp], cf + lb[bp])), shape=(cf + cb, cf + cb))
    _, piece = connected_components(links, directed=False)
    pf, pb = piece[lf], piece[cf + lb]
    n_piece = int(piece.max()) + 1
    allp = np.concatenate([pf, pb])
    z = np.concatenate([prob_f.z, prob_b.z])
    held = np.bincount(allp, np.concatenate([prob_f.gamma, prob_b.gamma]) > 0, n_piece) > 0
    mean = np.bincount(allp, z, n_piece) / np.maximum(np.bincount(allp, minlength=n_piece), 1)
    shift = np.where(held, 0.0, mean)
    return shift[pf], shift[pb]


def integrate_pair(normals_front: np.ndarray, normals_back: np.ndarray, mask_front: np.ndarray,
                   mask_back: np.ndarray, *, pixel_size: float = 1.0, K: np.ndarray | None = None,
                   rim_weight: float = 1.0, rim_nz: float = 0.5, rim_huber: float = 3.0, prior_front=None,
                   prior_back=None, bounds_front=None, bounds_back=None, prior_weight: float = 0.0, k: float = 2.0,
                   max_iter: int = 100, tol: float = 1e-4, solver: str = "amg", rtol: float = 1e-3,
                   nonpositive: str = "raise", clamp_nz: float = 0.1, perspective: str = "bini",
                   rim_tol: float = 0.05) -> tuple[IntegrationResult, IntegrationResult, dict]:
    """Integrate a front and a back normal map jointly, tied at the silhouette (module docstring).

    Parameters
    ----------
    normals_front, normals_back : (H, W, 3) float   camera-frame normals (the back map's n_z < 0)
    mask_front, mask_back : (H, W) bool
    rim_weight : float >= 0     weight of the rim term (residual in pixels, as the prior's); 0 gives
                                the two single-map integrations
    rim_nz : float              contour pixels with |n_z| above this in either map are walls, uncoupled
    rim_huber : float >= 0      the rim term is a Huber loss, quadratic up to this many pixel sizes of
                                residual and linear beyond (0: quadratic): the gap model is right in
                                the median but 5-10 % of contour pixels (soles, hems, occlusions) have
                                true gaps of 15-50 cm, which a quadratic term would close
    prior_front, prior_back, bounds_front, bounds_back, prior_weight :
                                the prior of each map, as ``prior`` / ``prior_bounds`` of
                                :func:`stages.depth.bini.bilateral_integration` (front camera convention)
    other parameters            as :func:`stages.depth.bini.bilateral_integration`

    Returns
    -------
    front, back : IntegrationResult   the back's depth in the front camera frame
    info : dict                       rim pixels coupled, median |rim_f - rim_b| at the end (unknown's units),
                                      iterations
    """
    if not (np.isfinite(rim_weight) and rim_weight >= 0):
        raise ValueError(f"rim_weight must be a number >= 0, got {rim_weight!r}")
    mf, mb = np.asarray(mask_front, bool), np.asarray(mask_back, bool)
    if mf.shape != mb.shape:
        raise ValueError(f"front and back masks must have one shape, got {mf.shape} and {mb.shape}")
    lin = make_solver(solver, rtol=rtol) if isinstance(solver, str) else solver
    kw = dict(k=k, max_iter=max_iter, tol=tol, solver=lin, rtol=rtol, prior_weight=prior_weight,
              nonpositive=nonpositive, clamp_nz=clamp_nz, z0=None, perspective=perspective, coarse_to_fine=0,
              rim_tol=rim_tol, setup_only=True)
    integ_f = BilateralIntegrator(mf, pixel_size=pixel_size, K=K)
    integ_b = integ_f if np.array_equal(mf, mb) else BilateralIntegrator(mb, pixel_size=pixel_size, K=K)
    nf_map, nb_map = np.asarray(normals_front), np.asarray(normals_back)
    pf, _ = integ_f._integrate(nf_map, prior=prior_front, prior_bounds=bounds_front, **kw)
    pb, _ = integ_b._integrate(-np.asarray(nb_map, dtype=np.float64), prior=prior_back, prior_bounds=bounds_back, **kw)
    nf, nb = pf.g.n, pb.g.n
    if K is not None:
        sigma2, pixel = K[0, 0] * K[1, 1], 1.0 / np.sqrt(K[0, 0] * K[1, 1])
    else:
        sigma2, pixel = 1.0 / pixel_size ** 2, pixel_size
    fp, bp, gap = rim_coupling(pf.valid, pb.valid, nf_map, nb_map, rim_nz, pixel=pixel, clamp_nz=clamp_nz)
    scale = rim_weight * sigma2
    coupled = rim_weight > 0 and len(fp) > 0
    delta = rim_huber * pixel

    def rim_residual(zf, zb):
        return zf[fp] - zb[bp] - gap

    def rim_gap(zf, zb):
        r = rim_residual(zf, zb)
        return float(np.median(np.abs(r))) if len(r) else 0.0

    def huber(r):
        """(IRLS weights, energy) of the Huber loss with scale delta (quadratic inside, linear outside)."""
        a = np.abs(r)
        w = np.where(a <= delta, 1.0, delta / np.maximum(a, 1e-300)) if delta > 0 else np.ones_like(a)
        e = np.where(a <= delta, r * r, 2 * delta * a - delta * delta) if delta > 0 else r * r
        return scale * w, float(scale * e.sum())

    # the rim edges of the system (none when uncoupled: the two maps' blocks side by side)
    ef, eb, eg = (fp, bp, gap) if coupled else (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))

    def rim_terms(zf, zb):
        """(IRLS weights of the next solve, energy) of the rim term at the current unknowns."""
        return huber(rim_residual(zf, zb)) if coupled else (np.zeros(0), 0.0)

    w_rim = np.full(len(ef), scale)           # the first solve: plain least squares on the rim
    # one CSR pattern for every iteration: the two maps' blocks and the rim edges (BlockCoupledPattern)
    pattern = BlockCoupledPattern((pf.system.L, pb.system.L), ef, nf + eb)
    s_prev = pf.stop_energies[-1] + pb.stop_energies[-1] + rim_terms(pf.z, pb.z)[1]
    converged = False
    for it in range(max_iter):
        Lf, rf = pf.system.assemble(pf.weights())
        Lb, rb = pb.system.assemble(pb.weights())
        J = pattern.assemble((Lf.data, Lb.data), w_rim)
        rhs = np.concatenate([rf, rb])
        np.add.at(rhs, ef, w_rim * eg)
        np.add.at(rhs, nf + eb, -w_rim * eg)
        x, its = lin.solve(J, rhs, np.concatenate([pf.z, pb.z]))
        pf.lin_its.append(int(its))
        pb.lin_its.append(int(its))
        pf.update(x[:nf])
        pb.update(x[nf:])
        w_rim, e_rim = rim_terms(pf.z, pb.z)
        if coupled and k > 0:     # (k = 0: plain least squares, no jumps to guard against)
            pf.hold_to_inside(fp)
            pb.hold_to_inside(bp)
        s_new = pf.stop_energies[-1] + pb.stop_energies[-1] + e_rim
        if energy_settled(s_new, s_prev, tol):
            converged = True
            break
        s_prev = s_new
    pf.converged = pb.converged = converged
    sf, sb = _joint_shift(pf, pb, fp, bp)
    res_f, _ = integ_f._finish(pf, lin.name, int(lin.setups), shift=sf)
    res_b, _ = integ_b._finish(pb, lin.name, int(lin.setups), shift=sb)
    info = {"rim_huber": rim_huber, "rim_pixels": int(len(fp)),
            "rim_gap_target_median": float(np.median(gap)) if len(gap) else 0.0, "rim_weight": rim_weight,
            "rim_nz": rim_nz, "rim_gap_median": rim_gap(pf.z, pb.z), "iterations": it + 1, "converged": converged}
    return res_f, res_b, info
