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
w = 1/2 (or at the weights of a coarse-to-fine start, below) and stops when the relative change of
the *stacked-system energy* falls under ``tol`` or after ``max_iter``. That energy is the one the
BiNI reference implementation watches: ``(A z - b)^T W (A z - b)`` of the stacked one-sided system,
whose zero rows (a missing neighbour) still contribute ``w b^2``; they do not depend on z but do on
w, so it stops earlier than E itself would (DiLiGenT bear: 13 instead of 23 iterations, the same
MADE). ``IntegrationResult.energies`` holds E, ``stop_energies`` the stacked one.

Cameras (conventions of :mod:`pipeline.camera`; normals in the camera frame, x right, y up, z
towards the viewer; image row v down, column u right)::

    orthographic, pixel size s:   unknown z = camera-frame z (larger = nearer the viewer)
        z_u = -s n_x / n_z,  z_v = +s n_y / n_z    ->  c_u = c_v = n_z / s,  g_u = -n_x,  g_v = n_y
    perspective, K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]: depth d > 0 along the optical axis,
        unknown z = -log d (larger = nearer, as above), g_u = -n_x,  g_v = n_y, and
        perspective="exact":  a = -n_x (u - cx) + n_y (v - cy) fx / fy,
                              c_u = fx n_z + a,   c_v = (fy / fx) c_u
        perspective="bini" (default, the reference implementation's coefficients):
                              a = -n_x (u - cx) + n_y (v - cy),
                              c_u = fx n_z + a,   c_v = fy n_z + a

"exact" follows from n . dP/du = 0 for P(u, v) = d (K^-1 [u, v, 1]) in the camera frame; "bini"
drops the fx / fy factor of the cross terms, which changes nothing when fx = fy and is a small
error otherwise (DiLiGenT: fx / fy = 1.0035). It is the default because the published DiLiGenT
figures come from it: the IRLS path of Jacobi-preconditioned CG at rtol 1e-3 is so sensitive that
this 0.35 % change of the cross terms moves bear from 0.334 mm to 0.391 mm (the other objects move
by < 1 %). (The reference's code names its axes differently — x up, y right — and pairs
``K[0, 2]`` with the row axis; its own K.txt files were written in that order. With the standard
K.txt of ``../shared/data/diligent`` the standard pairing used here is the right one.)

so ``c * D z = g`` holds exactly on a smooth surface and every residual is a slope (unit free).
The prior residual is measured in pixels: ``sigma = 1 / s`` (orthographic, prior in the depth
units) or ``sigma = sqrt(fx fy)`` (perspective, on -log of the prior depth).

Band prior (``prior_bounds = (lo, hi)`` instead of ``prior``; :mod:`stages.depth.band`): the prior
term becomes ``prior_weight * sum_p sigma^2 dist(z[p], [lo[p], hi[p]])^2``, zero inside the band.
It is convex and piecewise quadratic; each IRLS iteration solves it on the active set of the
previous iterate (the pixels outside the band, pulled to the edge they crossed), a semi-smooth
Newton step that shares the loop with the weight updates. The first solve pulls every pixel to
the middle of its band (a start with the right offset); a component with band pixels keeps the
offset the band gives it.

Each IRLS system is the weighted graph Laplacian ``sum_e alpha_e (z_q - z_p)^2`` of the pixel
edges (see :mod:`stages.depth.grid`), ``alpha_e = w[p] c[p]^2 + (1 - w[q]) c[q]^2``, assembled on a
fixed CSR pattern by vectorised gathers (:class:`stages.depth.system.IRLSSystem`) and solved by a solver of
:mod:`stages.depth.solvers`, warm started from the previous iterate.

Coarse-to-fine (``coarse_to_fine = L > 0``): the problem is first integrated at half resolution
(recursively, L levels, while the coarse mask keeps >= MIN_COARSE_PIXELS pixels); its unknown and
its weights, upsampled, are the start (z0 and the first weights) of the fine IRLS. Off by default:
on the synthetic person it lowers the depth error (512^2: 12.7 -> 9.3 mm) but does not save fine
iterations, and on DiLiGenT it reaches worse minima for bear and cat.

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

from dataclasses import dataclass, field

import numpy as np

from .grid import PixelGraph, pixel_graph
from .rim import antialiased_rim
from .system import IRLSSystem
from .solvers import DEFAULT_SOLVER, make_solver

MIN_COARSE_PIXELS = 2000   # coarse-to-fine stops above this many coarse pixels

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
    valid : (H, W) bool         pixels that received a depth (the mask less the anti-aliased rim and
                                the isolated pixels, both left out)
    energies : (iterations + 1,) float64   E before the first solve (z = 0 or z0, w = 1/2), then after
                                each iteration (eq. 3 over the present terms, plus the prior term)
    stop_energies : (iterations + 1,) float64   the energy the stopping rule watches: that of the
                                reference implementation's stacked system, which keeps the zero rows
                                of missing neighbours (their ``w b^2`` depends on w only)
    iterations : int            IRLS iterations run
    converged : bool            stopped on the relative energy change (not on ``max_iter``)
    solver : str
    linear_iterations : (iterations,) int64   inner (CG) iterations of each system
    setups : int                preconditioner set-ups (AMG hierarchies, factorisations)
    n_components : int          4-connected components integrated
    offset_rule : str
    n_renormalised, n_clamped, n_isolated : int   counts of the bad-input treatments
    n_rim : int                 pixels of an anti-aliased rim left out (:mod:`stages.depth.rim`)
    """

    depth: np.ndarray
    w_u: np.ndarray
    w_v: np.ndarray
    valid: np.ndarray
    energies: np.ndarray
    stop_energies: np.ndarray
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
    n_rim: int = 0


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


def _facing_masked(mask: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``_facing(mask, K)[mask]``, (k, 3), computed for the mask's pixels only (the same numbers:
    each pixel's direction is its own; 0.017 -> ~0.004 s on a 612 x 512 DiLiGenT image)."""
    v, u = np.nonzero(mask)
    f = np.empty((len(v), 3))
    f[:, 0] = -(u.astype(np.float64) - K[0, 2]) / K[0, 0]
    f[:, 1] = (v.astype(np.float64) - K[1, 2]) / K[1, 1]
    f[:, 2] = 1.0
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
    length = np.sqrt(np.einsum("ij,ij->i", m, m))
    if np.any(length < 1e-6):
        raise ValueError(f"normal_map must be non-zero inside the mask, got {int((length < 1e-6).sum())} "
                         f"zero-length normals")
    n_ren = int((np.abs(length - 1.0) > unit_tol).sum())
    m = m / length[:, None]
    if K is None:
        f = np.broadcast_to(np.array([0.0, 0.0, 1.0]), m.shape)
        fz = m[:, 2].copy()
    else:
        f = _facing_masked(mask, K)
        fz = np.einsum("ij,ij->i", m, f)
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


@dataclass
class _Problem:
    """The state of one map's IRLS (shared by :meth:`BilateralIntegrator._integrate` and the joint
    front + back iteration of :mod:`stages.depth.joint`): fixed pattern, current unknown and weights."""

    g: PixelGraph
    valid: np.ndarray
    system: IRLSSystem
    gamma: np.ndarray                 # full prior diagonal (the band's active set takes a part of it)
    k: float
    z: np.ndarray
    wu: np.ndarray
    wv: np.ndarray
    band: tuple | None                # (lo, hi) of the unknown per pixel, or None
    counts: tuple                     # renormalised, clamped, isolated, rim pixels
    energies: list = field(default_factory=list)
    stop_energies: list = field(default_factory=list)
    lin_its: list = field(default_factory=list)
    converged: bool = False

    def weights(self) -> np.ndarray:
        return np.concatenate([self.wu, self.wv])

    def update(self, z: np.ndarray) -> None:
        """Take a solved unknown: the band's active set, the bilateral weights, the energies."""
        self.z = z
        system = self.system
        if self.band is not None:     # the active set of the band: pixels outside it, pulled to its edge
            lo, hi = self.band
            below, above = z < lo, z > hi
            system.set_prior(np.where(below | above, self.gamma, 0.0), np.where(below, lo, hi))
        Az = system.one_sided(z)
        self.wu = sigmoid(Az[1] ** 2 - Az[0] ** 2, self.k)
        self.wv = sigmoid(Az[3] ** 2 - Az[2] ** 2, self.k)
        e_new, s_new = system.energy(Az, self.wu, self.wv, z)
        self.energies.append(e_new)
        self.stop_energies.append(s_new)

    def hold_to_inside(self, idx: np.ndarray) -> None:
        """At the unknowns ``idx`` (contour pixels), give the one-sided difference that exists the
        full weight: BiNI's sigmoid compares it with the zero difference of the missing neighbour
        and so, wherever a rim term pulls the pixel, cuts it loose from the inside (a jump)."""
        s = self.system
        r_miss, l_miss = s.right[idx] == idx, s.left[idx] == idx
        d_miss, u_miss = s.down[idx] == idx, s.up[idx] == idx
        self.wu[idx] = np.where(r_miss & ~l_miss, 0.0, np.where(l_miss & ~r_miss, 1.0, self.wu[idx]))
        self.wv[idx] = np.where(d_miss & ~u_miss, 0.0, np.where(u_miss & ~d_miss, 1.0, self.wv[idx]))

    def stopped(self, tol: float) -> bool:
        return energy_settled(self.stop_energies[-1], self.stop_energies[-2], tol)


def energy_settled(s_new: float, s_old: float, tol: float) -> bool:
    """The stopping rule (module docstring): the watched energy is 0 or changed by less than tol, relatively."""
    return s_new == 0.0 or abs(s_new - s_old) / max(s_old, 1e-300) < tol



class BilateralIntegrator:
    """Bilateral normal integration on a fixed mask and camera; reusable for several normal maps.

    Parameters
    ----------
    mask : (H, W) bool
    pixel_size : float         orthographic pixel size (depth units per pixel); ignored with K
    K : (3, 3) float or None   perspective intrinsics

    See the module docstring for the energy, the conventions and the offset rule. Several
    normal maps integrated by the same object (the front and the negated back map of a person:
    :func:`stages.depth.views.integrate_back` with ``integrator=``) share the pixel graph. (Each
    integration builds its own multigrid set-up: starting the back map from the front map's
    hierarchy was measured to cost more CG iterations than the set-up it saves.)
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
                  z0: np.ndarray | None = None, perspective: str = "bini",
                  coarse_to_fine: int = 0, rim_tol: float = 0.05,
                  prior_bounds: tuple[np.ndarray, np.ndarray] | None = None) -> IntegrationResult:
        """Integrate one normal map (see :func:`bilateral_integration` for the parameters)."""
        return self._integrate(normals, k=k, max_iter=max_iter, tol=tol, solver=solver, rtol=rtol, prior=prior,
                               prior_weight=prior_weight, nonpositive=nonpositive, clamp_nz=clamp_nz, z0=z0,
                               perspective=perspective, coarse_to_fine=coarse_to_fine, rim_tol=rim_tol,
                               prior_bounds=prior_bounds)[0]

    def _integrate(self, normals, *, k, max_iter, tol, solver, rtol, prior, prior_weight, nonpositive, clamp_nz,
                   z0, perspective, coarse_to_fine, rim_tol=0.0, w0=None, prior_bounds=None, setup_only=False):
        """:meth:`integrate`, also returning the raw unknown (H, W) before the offset rule (or, with
        ``setup_only``, the problem before its first solve and the linear solver)."""
        H, W = self.mask.shape
        if perspective not in ("bini", "exact"):
            raise ValueError(f"perspective must be 'bini' or 'exact', got {perspective!r}")
        normals = np.asarray(normals)
        if normals.shape != (H, W, 3) or not np.issubdtype(normals.dtype, np.floating):
            raise ValueError(f"normal_map must be ({H}, {W}, 3) float, got {normals.shape} {normals.dtype}")
        if not (np.isfinite(k) and k >= 0):
            raise ValueError(f"k must be a number >= 0, got {k!r}")
        if max_iter < 1 or not (tol >= 0):
            raise ValueError(f"max_iter must be >= 1 and tol >= 0, got {max_iter!r}, {tol!r}")
        if not (np.isfinite(rim_tol) and rim_tol >= 0):
            raise ValueError(f"rim_tol must be a number >= 0 (0: off), got {rim_tol!r}")
        # the anti-aliased rim of an image-format map, found before the normals are renormalised
        rim = antialiased_rim(normals, self.mask, rim_tol) if rim_tol > 0 else np.zeros((H, W), bool)
        n, n_ren, n_clamp = prepare_normals(normals, self.mask, self.K, nonpositive, clamp_nz)
        if coarse_to_fine > 0 and z0 is None and self.mask.sum() >= 4 * MIN_COARSE_PIXELS:
            z0, w0 = self._coarse_start(n, prior, k=k, max_iter=max_iter, tol=tol, solver=solver, rtol=rtol,
                                        prior_weight=prior_weight, perspective=perspective,
                                        coarse_to_fine=coarse_to_fine - 1, prior_bounds=prior_bounds)

        # active prior
        gamma_img = np.zeros((H, W))
        zp_img = np.zeros((H, W))
        band = None
        if prior_bounds is not None and prior_weight > 0:
            if prior is not None:
                raise ValueError("give a prior depth or prior bounds, not both")
            band = self._band(prior_bounds, gamma_img, zp_img, prior_weight)
        elif prior is not None and prior_weight > 0:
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

        # leave out the rim, then the isolated pixels the prior does not hold
        valid = self.mask & ~rim
        g = self.graph if not rim.any() else pixel_graph(valid)
        drop = (self.isolated if not rim.any() else g.degree() == 0) & (gamma_img[valid] == 0)
        if drop.any():
            valid[valid] = ~drop
        if not valid.any():
            raise ValueError(f"mask must contain pixels with a 4-neighbour in the mask, got only "
                             f"{int(self.mask.sum())} isolated pixels")
        if drop.any():
            g = pixel_graph(valid)

        c_u, c_v, g_u, g_v = self._coefficients(n, g, perspective)
        gamma = gamma_img[valid]
        zp = zp_img[valid]
        system = IRLSSystem(g, c_u, c_v, g_u, g_v, gamma, zp)
        lin = make_solver(solver, rtol=rtol) if isinstance(solver, str) else solver
        z = np.zeros(g.n) if z0 is None else np.asarray(z0, dtype=np.float64)[valid]
        wu = np.full(g.n, 0.5) if w0 is None else w0[0][valid]
        wv = np.full(g.n, 0.5) if w0 is None else w0[1][valid]
        prob = _Problem(g=g, valid=valid, system=system, gamma=gamma, k=k, z=z, wu=wu, wv=wv,
                        band=None if band is None else (band[0][valid], band[1][valid]),
                        counts=(n_ren, n_clamp, int(drop.sum()), int(rim.sum())))
        e0, s0 = system.energy(system.one_sided(z), wu, wv, z)
        prob.energies, prob.stop_energies = [e0], [s0]
        if setup_only:
            return prob, lin
        for _ in range(max_iter):
            L, rhs = system.assemble(prob.weights())
            z, its = lin.solve(L, rhs, prob.z)
            prob.lin_its.append(int(its))
            prob.update(z)
            if prob.stopped(tol):
                prob.converged = True
                break
        return self._finish(prob, lin.name, int(lin.setups))

    def _finish(self, prob: "_Problem", solver_name: str, setups: int,
                shift: np.ndarray | None = None) -> tuple[IntegrationResult, np.ndarray]:
        """The result of a finished iteration and the raw unknown (H, W); the offset rule applied, or
        the given per-unknown ``shift`` subtracted instead (the joint integration's rule)."""
        g = prob.g
        z_raw = g.scatter(prob.z)
        z = self._fix_offsets(prob.z, g, prob.gamma) if shift is None else prob.z - shift
        depth = np.exp(-z) if self.K is not None else z
        n_ren, n_clamp, n_iso, n_rim = prob.counts
        return IntegrationResult(
            depth=g.scatter(depth), w_u=g.scatter(prob.wu), w_v=g.scatter(prob.wv), valid=prob.valid,
            energies=np.asarray(prob.energies), stop_energies=np.asarray(prob.stop_energies),
            iterations=len(prob.lin_its), converged=prob.converged, solver=solver_name,
            linear_iterations=np.asarray(prob.lin_its, dtype=np.int64), setups=setups,
            n_components=g.n_components, offset_rule=OFFSET_RULE, n_renormalised=n_ren,
            n_clamped=n_clamp, n_isolated=n_iso, n_rim=n_rim), z_raw

    # ------------------------------------------------------------------ helpers
    def _band(self, prior_bounds, gamma_img, zp_img, prior_weight):
        """Fill gamma / target images for the first solve (the band's middle) -> (lo, hi) of the unknown."""
        H, W = self.mask.shape
        lo, hi = (np.asarray(b, dtype=np.float64) for b in prior_bounds)
        if lo.shape != (H, W) or hi.shape != (H, W):
            raise ValueError(f"prior bounds must be two ({H}, {W}) float arrays, got {lo.shape} and {hi.shape}")
        ok = np.isfinite(lo) & np.isfinite(hi) & self.mask
        if np.any(lo[ok] > hi[ok]):
            raise ValueError(f"prior bounds need lo <= hi, got lo > hi at {int((lo[ok] > hi[ok]).sum())} pixels")
        u_lo, u_hi = np.zeros((H, W)), np.zeros((H, W))
        if self.K is not None:
            if np.any(lo[ok] <= 0):
                raise ValueError("perspective prior bounds are distances and must be > 0")
            u_lo[ok], u_hi[ok] = -np.log(hi[ok]), -np.log(lo[ok])     # -log d runs the other way
            sigma2 = self.K[0, 0] * self.K[1, 1]
        else:
            u_lo[ok], u_hi[ok] = lo[ok], hi[ok]
            sigma2 = 1.0 / self.pixel_size ** 2
        gamma_img[ok] = prior_weight * sigma2
        zp_img[ok] = 0.5 * (u_lo[ok] + u_hi[ok])
        return u_lo, u_hi

    def _coefficients(self, n: np.ndarray, g: PixelGraph, perspective: str = "bini"):
        nx, ny, nz = (n[g.v, g.u, i] for i in range(3))
        if self.K is None:
            c = nz / self.pixel_size
            return c, c, -nx, ny
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        if perspective == "exact":
            c_u = fx * nz - nx * (g.u - cx) + ny * (g.v - cy) * fx / fy
            return c_u, c_u * fy / fx, -nx, ny
        cross = ny * (g.v - cy) - nx * (g.u - cx)
        return fx * nz + cross, fy * nz + cross, -nx, ny

    def _coarse_start(self, n: np.ndarray, prior, *, prior_weight, coarse_to_fine, prior_bounds=None, **kw):
        """Integrate the problem at half resolution; its unknown and weights, upsampled, start this one.

        A coarse pixel is in the coarse mask when its 4 fine pixels are; its normal is their mean
        (renormalised), its prior their mean; orthographic pixel size doubles, perspective K halves
        (principal point ``(c - 0.5) / 2``). Fine pixels take the values of their coarse parent, or
        of the nearest coarse pixel in the mask (weights: 1/2 there).
        """
        from scipy import ndimage

        H, W = self.mask.shape
        h, w = H // 2, W // 2
        blk = lambda a: a[:2 * h, :2 * w].reshape(h, 2, w, 2, *a.shape[2:])
        cmask = blk(self.mask).all(axis=(1, 3))
        cn = blk(n).sum(axis=(1, 3))
        ln = np.linalg.norm(cn, axis=-1)
        cmask &= ln > 1e-6
        cn = np.where(cmask[..., None], cn / np.maximum(ln, 1e-12)[..., None], 0.0)
        cprior = None
        if prior is not None and prior_weight > 0:
            cprior = blk(np.asarray(prior, dtype=np.float64)).mean(axis=(1, 3))
        cbounds = None
        if prior_bounds is not None and prior_weight > 0:
            cbounds = tuple(blk(np.asarray(b, dtype=np.float64)).mean(axis=(1, 3)) for b in prior_bounds)
        if self.K is None:
            sub = BilateralIntegrator(cmask, pixel_size=2.0 * self.pixel_size)
        else:
            Kc = self.K.copy()
            Kc[:2] *= 0.5
            Kc[0, 2] = (self.K[0, 2] - 0.5) / 2.0
            Kc[1, 2] = (self.K[1, 2] - 0.5) / 2.0
            sub = BilateralIntegrator(cmask, K=Kc)
        res, zc = sub._integrate(cn, prior=cprior, prior_weight=prior_weight, nonpositive="clamp", clamp_nz=0.1,
                                 z0=None, coarse_to_fine=coarse_to_fine, prior_bounds=cbounds, **kw)
        ok = res.valid          # the unknown (z or -log d) means the same at both resolutions
        _, (iv, iu) = ndimage.distance_transform_edt(~ok, return_indices=True)
        vv = np.minimum(np.arange(H) // 2, h - 1)
        uu = np.minimum(np.arange(W) // 2, w - 1)
        pv, pu = iv[vv][:, uu], iu[vv][:, uu]
        own = ok[vv][:, uu]
        z0 = zc[pv, pu]
        wu = np.where(own, res.w_u[pv, pu], 0.5)
        wv = np.where(own, res.w_v[pv, pu], 0.5)
        return z0, (wu, wv)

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
                          z0: np.ndarray | None = None, perspective: str = "bini",
                          coarse_to_fine: int = 0, rim_tol: float = 0.05,
                          prior_bounds: tuple[np.ndarray, np.ndarray] | None = None) -> IntegrationResult:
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
    tol : float                      stop when |S_i - S_{i-1}| / S_{i-1} < tol, S the stacked-system
                                     energy (module docstring)
    solver : str or solver object    "amg" (default), "cg-jacobi" (published baseline), "cg-jacobi-c"
                                     (the same, compiled), "amg-jacobi" (amg first solve, then
                                     cg-jacobi; see solvers) or "direct"; or an
                                     object with ``solve(L, rhs, x0) -> (x, iterations)``, ``name`` and
                                     ``setups`` (as :func:`stages.depth.solvers.make_solver` returns),
                                     used as it is for every system of this integration (and of its
                                     coarse-to-fine levels)
    rtol : float                     relative residual of each CG solve
    prior : (H, W) float or None     prior depth in the output convention (NaN = none)
    prior_weight : float >= 0        weight of the prior term (0: no prior)
    prior_bounds : (lo, hi) or None  instead of ``prior``: two (H, W) float arrays in the output
                                     convention (NaN = none), the band the depth should lie in
                                     (:mod:`stages.depth.band`); the prior term then penalises
                                     the distance to the band only (module docstring)
    nonpositive : "raise" or "clamp" treatment of normals facing away from the camera
    clamp_nz : float                 facing component given to a clamped normal
    z0 : (H, W) float or None        starting unknown (z, or -log d) instead of zero
    perspective : "bini" or "exact"  perspective coefficients (see the module docstring); ignored
                                     for orthographic cameras
    coarse_to_fine : int >= 0        levels of half-resolution starts (0: none; see module docstring)
    rim_tol : float >= 0             leave out the pixels of an anti-aliased rim: on the mask's
                                     boundary with | |n| - 1 | > rim_tol in the map as given
                                     (:mod:`stages.depth.rim`; 0: off; maps of unit normals have none)

    Returns
    -------
    IntegrationResult
    """
    return BilateralIntegrator(mask, pixel_size=pixel_size, K=K).integrate(
        normal_map, k=k, max_iter=max_iter, tol=tol, solver=solver, rtol=rtol, prior=prior,
        prior_weight=prior_weight, nonpositive=nonpositive, clamp_nz=clamp_nz, z0=z0, perspective=perspective,
        coarse_to_fine=coarse_to_fine, rim_tol=rim_tol, prior_bounds=prior_bounds)
