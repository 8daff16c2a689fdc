"""Manifold harmonics (Vallet & Lévy 2008) and band-limited reconstruction (paper §3.3, eq. 6).

The manifold-harmonic basis is the solution of the generalised eigenproblem

    L phi_i = lambda_i M phi_i,     0 = lambda_0 <= lambda_1 <= ...,     Phi^T M Phi = I

(``L`` cotangent stiffness, ``M`` lumped mass, :mod:`.laplacian`). Projection and k-band
reconstruction of a per-vertex signal ``X`` (n, c) -- eq. 6 of the paper::

    C   = Phi_k^T M X                 (k, c)   the spectral coefficients
    X_k = Phi_k C = sum_i C_i phi_i   (n, c)   the k-band reconstruction

Two ways to get ``X_k``:

``exact``  shift-invert Lanczos (ARPACK) on ``L - sigma M``. For k in the hundreds one call;
           beyond ``band`` the spectrum is swept band by band: each shift sigma_b gives the
           eigenpairs nearest to it, which are complete inside (sigma_b - r_b, sigma_b + r_b);
           consecutive windows overlap and each band is cut at a spectral gap, so a cluster of
           (near-)equal eigenvalues is never split::

               band 0   [0 ............ r0)
               band 1          (s1 - r1 ....... s1 + r1)
               accept   [0 ... cut0](cut0 ......... cut1](cut1 ...
               cut_b = midpoint of the widest gap in the upper part of the new window

``fast``   never forms an eigenvector: ``X_k = h(A) X`` with ``h`` the step that keeps the
           eigenvalues below a cutoff ``c``, replaced by a damped Chebyshev polynomial and
           applied with the three-term recurrence. ``c`` comes from Weyl's law for closed
           surfaces, N(lambda) ~ area * lambda / (4 pi) (unit sphere: N(l (l + 1)) = (l + 1)^2
           ~ l (l + 1)), i.e. c = 4 pi k / area. Two operators:
           :func:`band_limit_shift_invert` (the stage's "fast") filters ``(L + c M)^-1 M``, whose
           spectrum puts the cutoff in the middle of its interval: degree ~ 2 kappa pi /
           rel_width whatever the mesh (126 for rel_width 0.1), one sparse factorisation;
           :func:`band_limit_fast` ("fast_plain") filters ``M^-1 L`` on [0, lambda_max]
           (Gershgorin) with sparse products only, but needs ~sqrt(lambda_max / c) times more
           terms. Modes far from ``c`` are kept or removed exactly as in ``exact``; only modes
           within the transition band (width ~ ``rel_width * c``) are weighted in between.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from .factor import Factor


@dataclass(frozen=True)
class Harmonics:
    """The k lowest manifold harmonics.

    Attributes
    ----------
    eigenvalues : (k,) float64, ascending
    basis : (n, k) float64, M-orthonormal columns
    bands : int, number of shift-invert bands used
    """

    eigenvalues: np.ndarray
    basis: np.ndarray
    bands: int = 1


@dataclass(frozen=True)
class ChebyshevProjection:
    """Result of :func:`band_limit_fast`.

    Attributes
    ----------
    X : (n, c) float64, the band-limited signal (approximates eq. 6 with k harmonics)
    cutoff : float, eigenvalue cutoff c (Weyl's law)
    lambda_max : float, upper bound of the spectrum used for the mapping to [-1, 1]
    coefficients : (d + 1,) float64, damped Chebyshev coefficients of the step filter
    factor : the factorisation's back-end ("cholmod", "superlu"; "" when none was needed)
    """

    X: np.ndarray
    cutoff: float
    lambda_max: float
    coefficients: np.ndarray = field(repr=False)
    factor: str = ""

    @property
    def degree(self) -> int:
        return len(self.coefficients) - 1


def _check_LM(L, M) -> tuple[sp.csr_matrix, np.ndarray]:
    if not sp.issparse(L) or L.ndim != 2 or L.shape[0] != L.shape[1]:
        raise ValueError(f"L must be a square scipy.sparse matrix, got {type(L).__name__} {getattr(L, 'shape', None)}")
    m = np.asarray(M.diagonal() if sp.issparse(M) else M, dtype=np.float64).ravel()
    if m.shape != (L.shape[0],):
        raise ValueError(f"M must be diagonal ({L.shape[0]}, {L.shape[0]}) or ({L.shape[0]},), got {np.shape(M)}")
    if sp.issparse(M) and sp.csr_matrix(M - sp.diags(m)).count_nonzero():
        raise ValueError("M must be a diagonal (lumped) mass matrix, got off-diagonal entries")
    if not np.all(m > 0):
        raise ValueError(f"M must be positive, got min {m.min():.3g} (unreferenced vertices?)")
    return sp.csr_matrix(L, dtype=np.float64), m


def _check_k(k: int, n: int) -> int:
    if not isinstance(k, (int, np.integer)) or isinstance(k, bool) or not 1 <= k < n - 1:
        raise ValueError(f"k must be an int in [1, {n - 2}] for a mesh of {n} vertices, got {k!r}")
    return int(k)


def _eig_near(L, Md, sigma: float, nev: int, tol: float, seed: int):
    v0 = np.random.default_rng(seed).standard_normal(L.shape[0])
    w, U = sla.eigsh(L, nev, Md, sigma=sigma, which="LM", tol=tol, v0=v0)
    o = np.argsort(w)
    return w[o], U[:, o]


def manifold_harmonics(L, M, k: int, band: int = 300, tol: float = 0.0, seed: int = 0) -> Harmonics:
    """The k smallest eigenpairs of ``L phi = lambda M phi``, M-orthonormal (exact mode).

    Parameters
    ----------
    L : (n, n) sparse float64, symmetric PSD stiffness
    M : (n, n) sparse diagonal or (n,) float64, lumped mass, > 0
    k : int, number of harmonics, 1 <= k <= n - 2
    band : int, eigenpairs per shift-invert call; k > band sweeps the spectrum band by band
    tol : float, ARPACK relative tolerance (0 = machine precision)
    seed : int, seed of the ARPACK start vectors

    Returns
    -------
    Harmonics
    """
    L, m = _check_LM(L, M)
    n = L.shape[0]
    k = _check_k(k, n)
    if band < 8:
        raise ValueError(f"band must be >= 8, got {band}")
    Md = sp.diags(m).tocsc()
    scale = float(np.median(L.diagonal() / m))
    sigma0 = -1e-6 * scale
    if k <= band:
        w, U = _eig_near(L.tocsc(), Md, sigma0, k, tol, seed)
        return Harmonics(w, U, 1)

    lams: list[np.ndarray] = []
    vecs: list[np.ndarray] = []
    count, cut, sigma, nb = 0, -np.inf, sigma0, 0
    r_prev = None
    while count < k:
        nev = min(band, n - 2)
        w, U = _eig_near(L.tocsc(), Md, sigma, nev, tol, seed + nb)
        nb += 1
        r = float(np.max(np.abs(w - sigma)))
        if np.isfinite(cut) and sigma - r >= cut:  # window does not reach the last cut: move back
            if nb > 4 * (k // band + 4):
                raise RuntimeError("band-by-band eigensolver did not converge (windows never overlap)")
            sigma = cut + 0.25 * (r_prev if r_prev else r)
            continue
        idx = np.flatnonzero((w > cut) & (w < sigma + r))
        inside = w[idx]
        need = k - count
        if len(inside) >= need:
            sel = idx[:need]
            new_cut = float(inside[need - 1])
        else:
            if len(inside) < 2:
                raise RuntimeError(f"band-by-band eigensolver stalled at lambda {cut:.6g} (band {band} too small?)")
            # cut at the widest gap in the upper 40 % of the fresh window, so clusters stay whole
            lo = cut if np.isfinite(cut) else inside[0]
            top = np.flatnonzero(inside >= lo + 0.6 * (inside[-1] - lo))
            if len(top) < 2:
                top = np.arange(max(0, len(inside) - 3), len(inside))
            g = top[0] + int(np.argmax(np.diff(inside[top])))
            new_cut = 0.5 * (inside[g] + inside[g + 1])
            sel = idx[: g + 1]
        lams.append(w[sel])
        vecs.append(U[:, sel])
        count += len(sel)
        # next window: expected half-width from the density seen in this one
        dens = len(w) / (2 * r if np.isfinite(cut) else r)
        r_next = 0.5 * nev / dens
        sigma, cut, r_prev = new_cut + 0.55 * r_next, new_cut, r_next
    w = np.concatenate(lams)[:k]
    U = np.concatenate(vecs, axis=1)[:, :k]
    return Harmonics(w, U, nb)


def project(basis: np.ndarray, M, X: np.ndarray) -> np.ndarray:
    """Spectral coefficients ``C = Phi^T M X`` (paper eq. 6): basis (n, k), X (n,) or (n, c) -> (k, c)."""
    m = np.asarray(M.diagonal() if sp.issparse(M) else M, dtype=np.float64).ravel()
    X = np.asarray(X, dtype=np.float64)
    if basis.ndim != 2 or basis.shape[0] != len(m) or X.shape[0] != len(m):
        raise ValueError(f"basis must be (n, k) and X (n, c) with n = {len(m)}, got {basis.shape} and {X.shape}")
    X2 = X.reshape(len(m), -1)
    return basis.T @ (m[:, None] * X2)


def reconstruct(basis: np.ndarray, C: np.ndarray) -> np.ndarray:
    """k-band reconstruction ``X_k = Phi C = sum_i C_i phi_i`` (paper eq. 6): (n, k), (k, c) -> (n, c)."""
    if basis.ndim != 2 or C.shape[0] != basis.shape[1]:
        raise ValueError(f"C must be (k, c) with k = {basis.shape[1]}, got {C.shape}")
    return basis @ C


def weyl_cutoff(area: float, k: int) -> float:
    """Eigenvalue below which a closed surface of ``area`` has about k harmonics: 4 pi k / area."""
    if not area > 0:
        raise ValueError(f"area must be > 0, got {area}")
    return 4.0 * np.pi * k / area


def step_coefficients(cutoff: float, lambda_max: float, degree: int, damping: str = "jackson",
                      keep: str = "below") -> np.ndarray:
    """Damped Chebyshev coefficients of h(x) = [x <= cutoff] (keep="below") or [x >= cutoff]
    (keep="above") on [0, lambda_max].

    With t = 2 lambda / lambda_max - 1 = cos(theta) and theta_c = arccos(t_c)::

        c_0 = 1 - theta_c / pi,   c_j = -2 sin(j theta_c) / (j pi)   (j >= 1)

    times Jackson (no overshoot) or Lanczos sigma factors (narrower, ~1 % overshoot).
    """
    if degree < 1:
        raise ValueError(f"degree must be >= 1, got {degree}")
    tc = float(np.clip(2.0 * cutoff / lambda_max - 1.0, -1.0, 1.0))
    th = np.arccos(tc)
    j = np.arange(degree + 1, dtype=np.float64)
    c = np.empty(degree + 1)
    c[0] = 1.0 - th / np.pi
    c[1:] = -2.0 * np.sin(j[1:] * th) / (j[1:] * np.pi)
    if keep == "above":
        c = -c
        c[0] += 1.0
    elif keep != "below":
        raise ValueError(f"keep must be 'below' or 'above', got {keep!r}")
    if damping == "jackson":
        a = np.pi / (degree + 2)
        g = ((degree + 2 - j) * np.sin(a) * np.cos(j * a) + np.cos(a) * np.sin(j * a)) / ((degree + 2) * np.sin(a))
    elif damping == "lanczos":
        g = np.sinc(j / (degree + 1))
    elif damping == "none":
        g = np.ones_like(j)
    else:
        raise ValueError(f"damping must be 'jackson', 'lanczos' or 'none', got {damping!r}")
    return c * g


def filter_response(coefficients: np.ndarray, lam: np.ndarray, lambda_max: float) -> np.ndarray:
    """Value of the polynomial filter at eigenvalues ``lam`` (for tests and diagnostics)."""
    t = np.clip(2.0 * np.asarray(lam, dtype=np.float64) / lambda_max - 1.0, -1.0, 1.0)
    return np.polynomial.chebyshev.chebval(t, coefficients)


def gershgorin_bound(L, M) -> float:
    """An upper bound of the spectrum of ``M^-1 L``: max_i sum_j |L_ij| / M_ii."""
    L, m = _check_LM(L, M)
    return float(np.max(np.asarray(abs(L).sum(axis=1)).ravel() / m))


def degree_for(cutoff: float, lambda_max: float, rel_width: float, damping: str = "jackson") -> int:
    """Polynomial degree whose transition band around ``cutoff`` is about ``rel_width * cutoff``.

    A damped expansion of degree d smears the step over ~kappa pi / d in theta (kappa ~ 2 for
    Jackson, ~1 for Lanczos); d lambda = lambda_max sin(theta_c) / 2 d theta.
    """
    kappa = 2.0 if damping == "jackson" else 1.0
    tc = float(np.clip(2.0 * cutoff / lambda_max - 1.0, -1.0, 1.0))
    s = np.sqrt(max(1.0 - tc * tc, 1e-12))
    return int(np.clip(np.ceil(kappa * np.pi * lambda_max * s / (2.0 * rel_width * cutoff)), 8, 200000))


def chebyshev_apply(L, M, X: np.ndarray, coefficients: np.ndarray, lambda_max: float) -> np.ndarray:
    """``sum_j c_j T_j(B) X`` with ``B = 2 M^-1 L / lambda_max - I`` (three-term recurrence)."""
    L, m = _check_LM(L, M)
    X = np.asarray(X, dtype=np.float64)
    X2 = X.reshape(L.shape[0], -1)
    Bs = (sp.diags(2.0 / (lambda_max * m)) @ L).tocsr()

    def B(Y):
        return Bs @ Y - Y

    T0, T1 = X2, B(X2)
    Y = coefficients[0] * T0 + (coefficients[1] * T1 if len(coefficients) > 1 else 0.0)
    for cj in coefficients[2:]:
        T0, T1 = T1, 2.0 * B(T1) - T0
        Y += cj * T1
    return Y.reshape(X.shape)


def band_limit_fast(L, M, X: np.ndarray, k: int, area: float, rel_width: float = 0.1,
                    damping: str = "jackson", degree: int | None = None) -> ChebyshevProjection:
    """Approximate k-band reconstruction (eq. 6) without eigenvectors (fast mode).

    Parameters
    ----------
    L, M : stiffness (n, n) and lumped mass of the mesh
    X : (n,) or (n, c) float64, the signal (vertex coordinates)
    k : int, number of harmonics to keep (cutoff from Weyl's law)
    area : float, surface area of the mesh
    rel_width : float, transition width of the filter relative to the cutoff
    damping : 'jackson' or 'lanczos'
    degree : int, polynomial degree (default from ``rel_width``)

    Returns
    -------
    ChebyshevProjection
    """
    L, m = _check_LM(L, M)
    _check_k(k, L.shape[0])
    if not 0 < rel_width < 10:
        raise ValueError(f"rel_width must be in (0, 10), got {rel_width}")
    c = weyl_cutoff(area, k)
    lmax = gershgorin_bound(L, m)
    d = degree if degree is not None else degree_for(c, lmax, rel_width, damping)
    coef = step_coefficients(c, lmax, d, damping)
    Y = chebyshev_apply(L, m, X, coef, lmax)
    return ChebyshevProjection(Y, c, lmax, coef)


def band_limit_shift_invert(L, M, X: np.ndarray, k: int, area: float, rel_width: float = 0.1,
                            damping: str = "jackson", degree: int | None = None,
                            native: bool | None = None, factor: str = "auto") -> ChebyshevProjection:
    """Fast k-band reconstruction (eq. 6) by a Chebyshev filter of the shift-inverted operator.

    ``S = (L + c M)^-1 M`` has the eigenvalues ``mu = 1 / (lambda + c)`` in (0, 1/c] with the same
    eigenvectors, and ``lambda <= c`` exactly when ``mu >= 1 / (2c)``, the middle of that
    interval. A degree-d damped Chebyshev step in ``mu`` therefore has a transition width
    ``d lambda ~ 2 kappa pi c / d``, independent of the mesh resolution (the plain filter of
    :func:`band_limit_fast` needs d ~ sqrt(lambda_max / c) times more terms)::

        lambda:  0 ........ c ......................... lambda_max
        mu    :  1/c ... 1/(2c) ... 1/(c + lambda_max) ~ 0
        keep  :  [=========]

    One sparse factorisation of ``L + c M`` (SPD), then d pairs of triangular solves
    (:class:`.factor.Factor`: ``factor`` "auto" = CHOLMOD where cholespy is installed, else
    SuperLU; "cholmod" / "superlu" to choose; ``native`` picks SuperLU's compiled solves: None
    where the kernel builds, False SuperLU's own).
    The filter runs on ``X`` minus its mass-weighted mean, added back after: the constant is the
    eigenvector of lambda = 0, which every k-band keeps whole, whereas the damped step's value
    there is 1 + 4e-4 (Lanczos, degree 26; 1 - 3e-4 at 32).
    ``ChebyshevProjection.lambda_max`` holds ``1 / c``, the top of the mu interval.
    """
    L, m = _check_LM(L, M)
    _check_k(k, L.shape[0])
    if not 0 < rel_width < 10:
        raise ValueError(f"rel_width must be in (0, 10), got {rel_width}")
    c = weyl_cutoff(area, k)
    kappa = 2.0 if damping == "jackson" else 1.0
    d = degree if degree is not None else int(np.ceil(2.0 * kappa * np.pi / rel_width))
    coef = step_coefficients(0.5 / c, 1.0 / c, d, damping, keep="above")
    lu = Factor((L + sp.diags(c * m)).tocsc(), native=native, backend=factor)
    X = np.asarray(X, dtype=np.float64)
    X2 = X.reshape(L.shape[0], -1)
    mean = (m @ X2) / m.sum()
    X2 = np.ascontiguousarray(X2 - mean)

    def B(Y):                       # 2 c S - I
        return 2.0 * c * lu.solve(m[:, None] * Y) - Y

    T0, T1 = X2, B(X2)
    Y = coef[0] * T0 + coef[1] * T1
    for cj in coef[2:]:
        T0, T1 = T1, 2.0 * B(T1) - T0
        Y += cj * T1
    Y += mean
    return ChebyshevProjection(Y.reshape(X.shape), c, 1.0 / c, coef, lu.backend)
