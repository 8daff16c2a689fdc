"""Bilateral normal integration (Cao et al. 2022, ECCV; the paper's eq. 3).

The depth ``z`` of the pixels of a mask minimises (eq. 3, discretised)::

    E(z) = sum_p  w_u[p]     (c_u[p] D_u^+ z - g_u[p])^2  +  (1 - w_u[p]) (c_u[p] D_u^- z - g_u[p])^2
                + w_v[p]     (c_v[p] D_v^+ z - g_v[p])^2  +  (1 - w_v[p]) (c_v[p] D_v^- z - g_v[p])^2
         + prior_weight * sum_p sigma^2 (z[p] - z_prior[p])^2                    (ECON-style prior)

with one-sided differences ``D^+`` (forward) and ``D^-`` (backward) on the pixel grid (a term
whose neighbour is outside the mask is absent) and the weights of the semi-smooth surface
assumption, re-estimated from the current depth (IRLS)::

    w_u = sigmoid_k((c_u D_u^- z)^2 - (c_u D_u^+ z)^2),    sigmoid_k(x) = 1 / (1 + exp(-k x))

(k = 0 gives w = 1/2 everywhere: the ordinary least-squares integration). The iteration starts at
w = 1/2 and stops when the relative change of E falls under ``tol`` or after ``max_iter``.

Cameras (conventions of :mod:`pipeline.camera`; normals in the camera frame, x right, y up, z
towards the viewer; image row v down, column u right)::

    orthographic, pixel size s:   unknown z = camera-frame z (larger = nearer the viewer)
        z_u = -s n_x / n_z,  z_v = +s n_y / n_z    ->  c_u = c_v = n_z / s,  g_u = -n_x,  g_v = n_y
    perspective, K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]: depth d > 0 along the optical axis,
        unknown z = -log d (larger = nearer, as above); with a = -n_x (u - cx) + n_y (v - cy) fx / fy
        c_u = fx n_z + a,   c_v = (fy / fx) c_u,   g_u = -n_x,  g_v = n_y

so ``c * D z = g`` holds exactly on a smooth surface and every residual is a slope (unit free).
The prior residual is measured in pixels: ``sigma = 1 / s`` (orthographic, prior in the depth
units) or ``sigma = sqrt(fx fy)`` (perspective, on -log of the prior depth).

Each IRLS system is the weighted graph Laplacian ``sum_e alpha_e (z_q - z_p)^2`` of the pixel
edges (see :mod:`stages.depth.grid`), ``alpha_e = w[p] c[p]^2 + (1 - w[q]) c[q]^2``, solved by a
solver of :mod:`stages.depth.solvers`.

Free offsets: every 4-connected component of the mask is integrated; a component in which the
prior is active (``prior_weight > 0`` and a finite prior value) has its offset fixed by the prior;
any other component is shifted to **zero mean of the unknown** (orthographic: mean depth 0;
perspective: geometric mean of the depth 1). :data:`OFFSET_RULE` says this in words.

Bad input (see :func:`prepare_normals`): a non-finite or zero normal inside the mask raises
``ValueError``; non-unit normals are normalised (counted); a normal facing away from its camera
ray (n_z <= 0 orthographic) raises or, with ``nonpositive="clamp"``, is turned towards the ray
until its facing component is ``clamp_nz`` (counted); a pixel with no 4-neighbour in the mask
carries no depth information: without an active prior it gets NaN (counted, left out of
``valid``); an empty mask raises ``ValueError``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .grid import PixelGraph, pixel_graph
from .solvers import DEFAULT_SOLVER, make_solver

OFFSET_RULE = ("each 4-connected mask component is integrated separately; its free offset is fixed by "
               "the depth prior where the prior is active on it, else the component is shifted to zero mean "
               "of the unknown (orthographic: mean camera-frame z = 0; perspective: mean log depth = 0)")


@dataclass(frozen=True)
class IntegrationResult:
    """Result of :func:`bilateral_integration`.

    Attributes
    ----------
    depth : (H, W) float64      camera-frame z (orthographic) or distance along the axis
                                (perspective); NaN outside ``valid``
    w_u, w_v : (H, W) float64   final weights of the forward u / v differences, NaN outside ``valid``
    valid : (H, W) bool         pixels that received a depth (the mask less dropped isolated pixels)
    energies : (iterations + 1,) float64   E before the first solve (z = 0 or z0, w = 1/2), then after
                                each iteration
    iterations : int            IRLS iterations run
    converged : bool            stopped on the relative energy change (not on ``max_iter``)
    solver : str
    linear_iterations : (iterations,) int64   inner (CG) iterations of each system
    setups : int                preconditioner set-ups (AMG hierarchies, factorisations)
    n_components : int          4-connected components integrated
    offset_rule : str
    n_renormalised, n_clamped, n_isolated : int   counts of the bad-input treatments
    """

    depth: np.ndarray
    w_u: np.ndarray
    w_v: np.ndarray
    valid: np.ndarray
    energies: np.ndarray
    iterations: int
    converged: bool
    solver: str
    linear_iterations: np.ndarray
    setups: int
    n_components: int
    offset_rule: str
    n_renormalised: int
    n_clamped: int
    n_isolated: int


def sigmoid(x: np.ndarray, k: float) -> np.ndarray:
    """``1 / (1 + exp(-k x))``, overflow-safe."""
    return 0.5 * (1.0 + np.tanh(0.5 * k * np.asarray(x, dtype=np.float64)))


def _facing(mask: np.ndarray, K: np.ndarray | None) -> np.ndarray:
    """(H, W, 3) unit direction from each pixel's surface point back towards its camera."""
    H, W = mask.shape
    f = np.zeros((H, W, 3))
    if K is None:
        f[..., 2] = 1.0
        return f
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    f[..., 0] = -(u - K[0, 2]) / K[0, 0]
    f[..., 1] = (v - K[1, 2]) / K[1, 1]
    f[..., 2] = 1.0
    return f / np.linalg.norm(f, axis=-1, keepdims=True)


def prepare_normals(normals: np.ndarray, mask: np.ndarray, K: np.ndarray | None = None,
                    nonpositive: str = "raise", clamp_nz: float = 0.1,
                    unit_tol: float = 1e-3) -> tuple[np.ndarray, int, int]:
    """Validate and repair the normals inside the mask.

    Parameters
    ----------
    normals : (H, W, 3) float
    mask : (H, W) bool
    K : (3, 3) float or None     perspective intrinsics (the facing test uses the pixel's ray)
    nonpositive : "raise" or "clamp"
    clamp_nz : float in (0, 1)   facing component given to a clamped normal
    unit_tol : float             | |n| - 1 | above this counts as renormalised

    Returns
    -------
    normals : (H, W, 3) float64  unit, facing the camera, zeros outside the mask
    n_renormalised : int
    n_clamped : int
    """
    n = np.where(mask[..., None], np.asarray(normals, dtype=np.float64), 0.0)
    m = n[mask]
    if not np.all(np.isfinite(m)):
        bad = int((~np.isfinite(m).all(axis=1)).sum())
        raise ValueError(f"normal_map must be finite inside the mask, got {bad} pixels with NaN/inf")
    length = np.linalg.norm(m, axis=1)
    if np.any(length < 1e-6):
        raise ValueError(f"normal_map must be non-zero inside the mask, got {int((length < 1e-6).sum())} "
                         f"zero-length normals")
    n_ren = int((np.abs(length - 1.0) > unit_tol).sum())
    m = m / length[:, None]
    f = _facing(mask, K)[mask]
    fz = (m * f).sum(axis=1)
    bad = fz <= 0.0
    n_clamp = int(bad.sum())
    if n_clamp:
        if nonpositive == "raise":
            vv, uu = np.nonzero(mask)
            i = int(np.argmax(bad))
            raise ValueError(f"normals must face the camera (n_z > 0) inside the mask, got {n_clamp} pixels "
                             f"with n_z <= 0 (first at v={vv[i]}, u={uu[i]}: n={m[i].round(4).tolist()}); "
                             f"use nonpositive='clamp' to repair them")
        if nonpositive != "clamp":
            raise ValueError(f"nonpositive must be 'raise' or 'clamp', got {nonpositive!r}")
        t = m[bad] - fz[bad, None] * f[bad]
        tl = np.linalg.norm(t, axis=1)
        t = np.where(tl[:, None] > 1e-9, t / np.maximum(tl, 1e-12)[:, None], 0.0)
        c = float(clamp_nz)
        m[bad] = np.sqrt(1.0 - c * c) * t + c * f[bad]
        m[bad] /= np.linalg.norm(m[bad], axis=1, keepdims=True)
    n[mask] = m
    return n, n_ren, n_clamp


class _Laplacian:
    """Fixed-pattern assembly of ``sum_e alpha_e (z_q - z_p)^2 + sum_p gamma_p z_p^2`` (its matrix)."""

    def __init__(self, g: PixelGraph):
        n = g.n
        E = np.concatenate([g.edges_u, g.edges_v])
        ne = len(E)
        p, q = E[:, 0], E[:, 1]
        e = np.arange(ne)
        rows = np.concatenate([p, q, p, q, np.arange(n)])
        cols = np.concatenate([p, q, q, p, np.arange(n)])
        src = np.concatenate([e, e, e, e, ne + np.arange(n)])
        sgn = np.concatenate([np.ones(2 * ne), -np.ones(2 * ne), np.ones(n)])
        key = rows * n + cols
        uniq, pos = np.unique(key, return_inverse=True)
        self.T = sp.csr_matrix((sgn, (pos, src)), shape=(len(uniq), ne + n))
        r, c = uniq // n, uniq % n
        self.indptr = np.searchsorted(r, np.arange(n + 1)).astype(np.int32)
        self.indices = c.astype(np.int32)
        self.n = n

    def matrix(self, alpha: np.ndarray, gamma: np.ndarray) -> sp.csr_matrix:
        data = self.T @ np.concatenate([alpha, gamma])
        return sp.csr_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))


class BilateralIntegrator:
    """Bilateral normal integration on a fixed mask and camera; reusable for several normal maps.

    Parameters
    ----------
    mask : (H, W) bool
    pixel_size : float         orthographic pixel size (depth units per pixel); ignored with K
    K : (3, 3) float or None   perspective intrinsics

    See the module docstring for the energy, the conventions and the offset rule.
    """

    def __init__(self, mask: np.ndarray, pixel_size: float = 1.0, K: np.ndarray | None = None):
        mask = np.asarray(mask)
        if mask.ndim != 2:
            raise ValueError(f"mask must be (H, W) bool, got {mask.shape} {mask.dtype}")
        mask = mask.astype(bool)
        if not mask.any():
            raise ValueError("mask must contain at least one pixel, got an empty mask")
        if K is None and not (np.isfinite(pixel_size) and pixel_size > 0):
            raise ValueError(f"pixel_size must be a positive number, got {pixel_size!r}")
        if K is not None:
            K = np.asarray(K, dtype=np.float64)
            if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
                raise ValueError(f"K must be (3, 3) finite intrinsics with fx, fy > 0, got {K.tolist()}")
        self.mask = mask
        self.pixel_size = float(pixel_size)
        self.K = K
        self.graph = pixel_graph(mask)
        self.isolated = self.graph.degree() == 0

    # ------------------------------------------------------------------ the integration
    def integrate(self, normals: np.ndarray, *, k: float = 2.0, max_iter: int = 100, tol: float = 1e-4,
                  solver: str = DEFAULT_SOLVER, rtol: float = 1e-3, prior: np.ndarray | None = None,
                  prior_weight: float = 0.0, nonpositive: str = "raise", clamp_nz: float = 0.1,
                  z0: np.ndarray | None = None) -> IntegrationResult:
        """Integrate one normal map (see :func:`bilateral_integration` for the parameters)."""
        H, W = self.mask.shape
        normals = np.asarray(normals)
        if normals.shape != (H, W, 3) or not np.issubdtype(normals.dtype, np.floating):
            raise ValueError(f"normal_map must be ({H}, {W}, 3) float, got {normals.shape} {normals.dtype}")
        if not (np.isfinite(k) and k >= 0):
            raise ValueError(f"k must be a number >= 0, got {k!r}")
        if max_iter < 1 or not (tol >= 0):
            raise ValueError(f"max_iter must be >= 1 and tol >= 0, got {max_iter!r}, {tol!r}")
        n, n_ren, n_clamp = prepare_normals(normals, self.mask, self.K, nonpositive, clamp_nz)

        # active prior
        gamma_img = np.zeros((H, W))
        zp_img = np.zeros((H, W))
        if prior is not None and prior_weight > 0:
            prior = np.asarray(prior, dtype=np.float64)
            if prior.shape != (H, W):
                raise ValueError(f"prior must be ({H}, {W}) float, got {prior.shape}")
            ok = np.isfinite(prior) & self.mask
            if self.K is not None:
                ok &= prior > 0
                zp_img[ok] = -np.log(prior[ok])
                sigma2 = self.K[0, 0] * self.K[1, 1]
            else:
                zp_img[ok] = prior[ok]
                sigma2 = 1.0 / self.pixel_size ** 2
            gamma_img[ok] = prior_weight * sigma2
        elif prior_weight < 0:
            raise ValueError(f"prior_weight must be >= 0, got {prior_weight!r}")

        # drop isolated pixels the prior does not hold
        drop = self.isolated & (gamma_img[self.mask] == 0)
        valid = self.mask.copy()
        if drop.any():
            valid[self.mask] = ~drop
        if not valid.any():
            raise ValueError(f"mask must contain pixels with a 4-neighbour in the mask, got only "
                             f"{int(self.mask.sum())} isolated pixels")
        g = self.graph if not drop.any() else pixel_graph(valid)

        c_u, c_v, g_u, g_v = self._coefficients(n, g)
        gamma = gamma_img[valid]
        zp = zp_img[valid]
        lap = _Laplacian(g)
        lin = make_solver(solver, rtol=rtol)

        pu, qu = g.edges_u[:, 0], g.edges_u[:, 1]
        pv, qv = g.edges_v[:, 0], g.edges_v[:, 1]
        has = [g.fwd_u >= 0, g.bwd_u >= 0, g.fwd_v >= 0, g.bwd_v >= 0]

        def one_sided(z: np.ndarray) -> list[np.ndarray]:
            du = z[qu] - z[pu]
            dv = z[qv] - z[pv]
            out = []
            for d, e, c in ((du, g.fwd_u, c_u), (du, g.bwd_u, c_u), (dv, g.fwd_v, c_v), (dv, g.bwd_v, c_v)):
                a = np.zeros(g.n)
                m = e >= 0
                a[m] = c[m] * d[e[m]]
                out.append(a)
            return out  # A_u^+ z, A_u^- z, A_v^+ z, A_v^- z

        def energy(Az: list[np.ndarray], wu: np.ndarray, wv: np.ndarray, z: np.ndarray) -> float:
            ws = (wu, 1.0 - wu, wv, 1.0 - wv)
            gs = (g_u, g_u, g_v, g_v)
            e = sum(float(np.sum((w * (a - b) ** 2)[h])) for a, w, b, h in zip(Az, ws, gs, has))
            return e + float(np.sum(gamma * (z - zp) ** 2))

        z = np.zeros(g.n) if z0 is None else np.asarray(z0, dtype=np.float64)[valid]
        wu = np.full(g.n, 0.5)
        wv = np.full(g.n, 0.5)
        energies = [energy(one_sided(z), wu, wv, z)]
        lin_its: list[int] = []
        converged = False
        for _ in range(max_iter):
            alpha_u = wu[pu] * c_u[pu] ** 2 + (1.0 - wu[qu]) * c_u[qu] ** 2
            beta_u = wu[pu] * c_u[pu] * g_u[pu] + (1.0 - wu[qu]) * c_u[qu] * g_u[qu]
            alpha_v = wv[pv] * c_v[pv] ** 2 + (1.0 - wv[qv]) * c_v[qv] ** 2
            beta_v = wv[pv] * c_v[pv] * g_v[pv] + (1.0 - wv[qv]) * c_v[qv] * g_v[qv]
            rhs = gamma * zp
            rhs = rhs + np.bincount(qu, beta_u, g.n) - np.bincount(pu, beta_u, g.n)
            rhs = rhs + np.bincount(qv, beta_v, g.n) - np.bincount(pv, beta_v, g.n)
            L = lap.matrix(np.concatenate([alpha_u, alpha_v]), gamma)
            z, its = lin.solve(L, rhs, z)
            lin_its.append(int(its))
            Az = one_sided(z)
            wu = sigmoid(Az[1] ** 2 - Az[0] ** 2, k)
            wv = sigmoid(Az[3] ** 2 - Az[2] ** 2, k)
            e_new = energy(Az, wu, wv, z)
            e_old = energies[-1]
            energies.append(e_new)
            if e_new == 0.0 or abs(e_new - e_old) / max(e_old, 1e-300) < tol:
                converged = True
                break

        z = self._fix_offsets(z, g, gamma)
        depth = np.exp(-z) if self.K is not None else z
        return IntegrationResult(
            depth=g.scatter(depth), w_u=g.scatter(wu), w_v=g.scatter(wv), valid=valid,
            energies=np.asarray(energies), iterations=len(lin_its), converged=converged,
            solver=lin.name, linear_iterations=np.asarray(lin_its, dtype=np.int64), setups=int(lin.setups),
            n_components=g.n_components, offset_rule=OFFSET_RULE, n_renormalised=n_ren,
            n_clamped=n_clamp, n_isolated=int(drop.sum()))

    # ------------------------------------------------------------------ helpers
    def _coefficients(self, n: np.ndarray, g: PixelGraph):
        nx, ny, nz = (n[g.v, g.u, i] for i in range(3))
        if self.K is None:
            c = nz / self.pixel_size
            return c, c, -nx, ny
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        c_u = fx * nz - nx * (g.u - cx) + ny * (g.v - cy) * fx / fy
        return c_u, c_u * fy / fx, -nx, ny

    @staticmethod
    def _fix_offsets(z: np.ndarray, g: PixelGraph, gamma: np.ndarray) -> np.ndarray:
        held = np.bincount(g.labels, gamma > 0, g.n_components) > 0
        mean = np.bincount(g.labels, z, g.n_components) / np.bincount(g.labels, minlength=g.n_components)
        shift = np.where(held, 0.0, mean)
        return z - shift[g.labels]


def bilateral_integration(normal_map: np.ndarray, mask: np.ndarray, *, pixel_size: float = 1.0,
                          K: np.ndarray | None = None, k: float = 2.0, max_iter: int = 100, tol: float = 1e-4,
                          solver: str = DEFAULT_SOLVER, rtol: float = 1e-3, prior: np.ndarray | None = None,
                          prior_weight: float = 0.0, nonpositive: str = "raise", clamp_nz: float = 0.1,
                          z0: np.ndarray | None = None) -> IntegrationResult:
    """Bilateral normal integration of one normal map (paper eq. 3; Cao et al. 2022).

    Parameters
    ----------
    normal_map : (H, W, 3) float     camera-frame unit normals (x right, y up, z towards the viewer)
    mask : (H, W) bool               pixels to integrate
    pixel_size : float               orthographic: depth units per pixel (ignored when K is given)
    K : (3, 3) float or None         perspective intrinsics; the depth is then the distance along the
                                     optical axis, determined up to one scale per component
    k : float >= 0                   sigmoid sharpness (0: plain least squares, w = 1/2)
    max_iter : int                   IRLS iteration limit
    tol : float                      stop when |E_i - E_{i-1}| / E_{i-1} < tol
    solver : str                     "amg" (default), "cg-jacobi" (published baseline) or "direct"
    rtol : float                     relative residual of each CG solve
    prior : (H, W) float or None     prior depth in the output convention (NaN = none)
    prior_weight : float >= 0        weight of the prior term (0: no prior)
    nonpositive : "raise" or "clamp" treatment of normals facing away from the camera
    clamp_nz : float                 facing component given to a clamped normal
    z0 : (H, W) float or None        starting unknown (z, or -log d) instead of zero

    Returns
    -------
    IntegrationResult
    """
    return BilateralIntegrator(mask, pixel_size=pixel_size, K=K).integrate(
        normal_map, k=k, max_iter=max_iter, tol=tol, solver=solver, rtol=rtol, prior=prior,
        prior_weight=prior_weight, nonpositive=nonpositive, clamp_nz=clamp_nz, z0=z0)
