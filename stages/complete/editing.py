"""Laplacian editing of the interpolated set p (paper §3.3, eq. 7) and the bulge test.

The delta coordinates of the linearly interpolated mesh M_L are ``delta = L X`` (eq. 7, with
the cotangent weights of eqs. 4-5). Those of the points p are replaced by the delta
coordinates of the k-band reconstruction M_f (eq. 6): ``delta_p = (L X_k)_p``. Every vertex
outside p is a hard anchor; the positions of p are the least-squares solution::

                 p (unknown)  a (anchors, fixed)
    rows R    [ L_Rp          L_Ra ] [x_p]   ~   delta_R        R = p  ("p": square, exact)
                                     [x_a]                      R = p + 1-ring of p ("ring":
                                                                the paper's over-determined
    min_x_p || L_Rp x_p - (delta_R - L_Ra x_a) ||^2             system, solved through the
                                                                normal equations)

Either way the matrix is sparse, symmetric positive definite and factorised once (SuperLU)
for the three coordinates. Anchors are copied, never solved for, so they do not move at all.

Bulge test: for each point i of p, the signed distance of x_i to the plane through the
centroid c_i of its 1-ring with the vertex normal n_i, ``s_i = n_i . (x_i - c_i)``; past
``threshold`` (a length) the point is a bulge. The paper resets it to its 1-ring average c_i
(``fix="average"``), which also slides it along the surface and, for a point just past the
threshold, moves it by more than the threshold: results jump with the threshold (up to 2 cm on
the bundled people). ``fix="plane"`` (the default) moves it along its normal only, onto its
1-ring plane, and by at most ``cap``::

        x_i  *                      x_i' = x_i - sign(s_i) min(|s_i|, cap) n_i
             |  s_i   n_i ^
     --------+----------------- the 1-ring plane through c_i
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from .laplacian import vertex_adjacency, vertex_normals


@dataclass(frozen=True)
class EditResult:
    """Result of :func:`complete_region`.

    Attributes
    ----------
    V : (n, 3) float64, edited vertices (anchors bit-identical to the input)
    reset : (r,) int64, indices of the points reset by the bulge test
    plane_distance : (|p|,) float64, point-to-plane distance of each point of p before the reset
    """

    V: np.ndarray
    reset: np.ndarray
    plane_distance: np.ndarray


def _check_region(V: np.ndarray, region: np.ndarray) -> np.ndarray:
    region = np.asarray(region)
    if region.shape != (len(V),) or not (region.dtype == bool or np.issubdtype(region.dtype, np.integer)):
        raise ValueError(f"region must be ({len(V)},) bool, got {region.shape} {region.dtype}")
    region = region.astype(bool)
    if not region.any():
        raise ValueError("region must flag at least one vertex, got none")
    if region.all():
        raise ValueError("region must leave at least one anchor vertex, got all vertices flagged")
    return region


class LaplacianEditor:
    """Factorised least-squares solve for the points p with all other vertices anchored.

    Parameters
    ----------
    L : (n, n) sparse float64, cotangent stiffness
    region : (n,) bool, the set p
    rows : 'p' (square system on the rows of p) or 'ring' (rows of p and of its 1-ring anchors,
        the paper's least-squares formulation)
    """

    def __init__(self, L, region: np.ndarray, rows: str = "p"):
        L = sp.csr_matrix(L, dtype=np.float64)
        region = np.asarray(region, dtype=bool)
        if region.shape != (L.shape[0],):
            raise ValueError(f"region must be ({L.shape[0]},) bool, got {region.shape}")
        if rows not in ("p", "ring"):
            raise ValueError(f"rows must be 'p' or 'ring', got {rows!r}")
        self.p = np.flatnonzero(region)
        self.a = np.flatnonzero(~region)
        if rows == "p":
            self.R = self.p
        else:
            touch = np.asarray(abs(L[:, self.p]).sum(axis=1)).ravel() > 0
            self.R = np.flatnonzero(region | touch)
        Lr = L[self.R]
        self.A = Lr[:, self.p].tocsc()
        self.B = Lr[:, self.a].tocsr()
        self.rows = rows
        N = self.A if rows == "p" else (self.A.T @ self.A).tocsc()
        self._lu = sla.splu(N, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                            options={"SymmetricMode": True})

    def solve(self, delta: np.ndarray, X: np.ndarray) -> np.ndarray:
        """Positions with ``delta`` (n, 3) imposed on the rows R and anchors taken from ``X``."""
        rhs = delta[self.R] - self.B @ X[self.a]
        if self.rows == "ring":
            rhs = self.A.T @ rhs
        Y = np.array(X, dtype=np.float64, copy=True)
        Y[self.p] = self._lu.solve(np.ascontiguousarray(rhs))
        return Y


def edit_dense_reference(L, region: np.ndarray, delta: np.ndarray, X: np.ndarray, rows: str = "p") -> np.ndarray:
    """Slow, obviously-correct reference of :class:`LaplacianEditor`: dense ``lstsq``."""
    L = sp.csr_matrix(L).toarray()
    region = np.asarray(region, dtype=bool)
    p, a = np.flatnonzero(region), np.flatnonzero(~region)
    R = p if rows == "p" else np.flatnonzero(region | (np.abs(L[:, p]).sum(axis=1) > 0))
    sol = np.linalg.lstsq(L[np.ix_(R, p)], delta[R] - L[np.ix_(R, a)] @ X[a], rcond=None)[0]
    Y = np.array(X, dtype=np.float64, copy=True)
    Y[p] = sol
    return Y


def plane_distance(V: np.ndarray, F: np.ndarray, idx: np.ndarray, adjacency=None) -> np.ndarray:
    """Point-to-plane distance of the vertices ``idx`` to the plane of their 1-ring.

    The plane passes through the 1-ring centroid with the (area-weighted) vertex normal.
    Returns (len(idx),) float64.
    """
    return np.abs(signed_plane_distance(V, F, idx, adjacency)[0])


def signed_plane_distance(V: np.ndarray, F: np.ndarray, idx: np.ndarray, adjacency=None) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance ``n_i . (x_i - c_i)`` of the vertices ``idx`` to their 1-ring plane, and
    the (area-weighted, unit) vertex normals n_i: ((k,) float64, (k, 3) float64)."""
    A = vertex_adjacency(F, len(V)) if adjacency is None else adjacency
    Ai = A[idx].astype(np.float64)
    cen = (Ai @ V) / np.asarray(Ai.sum(axis=1))
    N = vertex_normals(V, F)[idx]
    return np.einsum("ij,ij->i", N, V[idx] - cen), N


def bulge_reset(V: np.ndarray, F: np.ndarray, region: np.ndarray, threshold: float,
                adjacency=None, fix: str = "plane", cap: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fix the points of ``region`` farther than ``threshold`` from their 1-ring plane.

    Parameters
    ----------
    V : (n, 3) float64, F : (m, 3) int64, region : (n,) bool
    threshold : float        a length
    fix : "plane" or "average"   onto the 1-ring plane along the normal (by at most ``cap``), or
                                 the paper's reset to the 1-ring average (module docstring)
    cap : float or None      largest move of ``fix="plane"`` (None: no bound)

    Returns
    -------
    (V (n, 3) new array, reset (r,) int64 indices, distances (|p|,) float64). One simultaneous
    pass on the positions before any fix, as in the paper.
    """
    if fix not in ("plane", "average"):
        raise ValueError(f"fix must be 'plane' or 'average', got {fix!r}")
    A = vertex_adjacency(F, len(V)) if adjacency is None else adjacency
    p = np.flatnonzero(region)
    s, N = signed_plane_distance(V, F, p, A)
    d = np.abs(s)
    sel = d > threshold
    hit = p[sel]
    out = np.array(V, dtype=np.float64, copy=True)
    if len(hit):
        if fix == "average":
            Ah = A[hit].astype(np.float64)
            out[hit] = (Ah @ V) / np.asarray(Ah.sum(axis=1))
        else:
            move = s[sel] if cap is None else np.clip(s[sel], -cap, cap)
            out[hit] = V[hit] - move[:, None] * N[sel]
    return out, hit.astype(np.int64), d


def complete_region(V: np.ndarray, F: np.ndarray, L, region: np.ndarray, Xk: np.ndarray,
                    threshold: float | None, rows: str = "p", fix: str = "plane",
                    cap: float | None = None) -> EditResult:
    """The paper's completion of the interpolated set p (eq. 7 + bulge test).

    Parameters
    ----------
    V : (n, 3) float64, the linearly interpolated mesh M_L
    F : (m, 3) int64
    L : (n, n) sparse, cotangent stiffness of M_L
    region : (n,) bool, the set p
    Xk : (n, 3) float64, k-band reconstruction M_f of V (eq. 6); only rows of p are used
    threshold : float or None, bulge threshold (a length); None skips the test
    rows : see :class:`LaplacianEditor`
    fix, cap : how a bulge is fixed (:func:`bulge_reset`)

    Returns
    -------
    EditResult
    """
    V = np.asarray(V, dtype=np.float64)
    region = _check_region(V, region)
    Xk = np.asarray(Xk, dtype=np.float64)
    if Xk.shape != V.shape:
        raise ValueError(f"Xk must be {V.shape} like V, got {Xk.shape}")
    delta = L @ V
    delta[region] = (L @ Xk)[region]
    Y = LaplacianEditor(L, region, rows).solve(delta, V)
    if threshold is None:
        return EditResult(Y, np.zeros(0, np.int64), plane_distance(Y, F, np.flatnonzero(region)))
    Y2, hit, d = bulge_reset(Y, F, region, threshold, fix=fix, cap=cap)
    return EditResult(Y2, hit, d)
