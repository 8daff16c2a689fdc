"""Cotangent stiffness and mass matrices, and the small mesh helpers the completion needs.

The paper (§3.3, eqs. 4-5) discretises the Laplace-Beltrami operator with the standard
finite-element cotangent weights. We take them from ``robust_laplacian`` (Sharp & Crane 2020),
which on a manifold mesh with good triangles equals the cotangent Laplacian and stays valid
(non-negative intrinsic-Delaunay weights) on the stretched triangles of the interpolated strip::

    L[i, j] = -(cot a_ij + cot b_ij) / 2        (i, j) an edge          L : (n, n) PSD, rows sum to 0
    L[i, i] = -sum_j L[i, j]                                            M : (n, n) diagonal, > 0
    generalised eigenproblem  L phi = lambda M phi,  lambda >= 0
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from stages.common.keysets import unique_keys
from stages.common.render import vertex_normals  # noqa: F401  (one implementation, shared)


def check_mesh(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validate a triangle mesh; return ``V`` as float64 and ``F`` as int64.

    Raises
    ------
    ValueError
        On a wrong shape or dtype, non-finite coordinates, out-of-range indices or
        unreferenced vertices (which make the mass matrix singular, DESIGN §7).
    """
    V = np.asarray(V)
    F = np.asarray(F)
    if V.ndim != 2 or V.shape[1] != 3 or not np.issubdtype(V.dtype, np.floating):
        raise ValueError(f"V must be (n, 3) float, got {V.shape} {V.dtype}")
    if F.ndim != 2 or F.shape[1] != 3 or not np.issubdtype(F.dtype, np.integer):
        raise ValueError(f"F must be (m, 3) int, got {F.shape} {F.dtype}")
    if len(F) == 0:
        raise ValueError("F must hold at least one triangle, got 0")
    if not np.all(np.isfinite(V)):
        raise ValueError("V must be finite, got NaN or inf coordinates")
    if F.min() < 0 or F.max() >= len(V):
        raise ValueError(f"F indices must lie in [0, {len(V)}), got [{F.min()}, {F.max()}]")
    used = np.bincount(F.ravel(), minlength=len(V))
    if np.any(used == 0):
        raise ValueError(f"every vertex must be referenced by a face, got {(used == 0).sum()} unreferenced")
    return V.astype(np.float64, copy=False), F.astype(np.int64, copy=False)


def cotan_laplacian(V: np.ndarray, F: np.ndarray) -> tuple[sp.csr_matrix, sp.dia_matrix]:
    """Cotangent stiffness ``L`` and lumped mass ``M`` of a triangle mesh (paper eqs. 4-5).

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64

    Returns
    -------
    L : (n, n) scipy.sparse.csr_matrix, float64
        Symmetric positive semi-definite, rows summing to zero (the "weak" Laplacian).
    M : (n, n) scipy.sparse.dia_matrix, float64
        Diagonal lumped (Voronoi-like) vertex areas, all > 0.
    """
    import robust_laplacian

    V, F = check_mesh(V, F)
    L, M = robust_laplacian.mesh_laplacian(np.ascontiguousarray(V), np.ascontiguousarray(F))
    L = sp.csr_matrix(L)
    L = ((L + L.T) * 0.5).tocsr()  # exact symmetry (it already is, to rounding)
    m = np.asarray(M.diagonal(), dtype=np.float64)
    return L, sp.dia_matrix((m[None, :], [0]), shape=(len(m), len(m)))


def vertex_adjacency(F: np.ndarray, n: int) -> sp.csr_matrix:
    """Symmetric 0/1 vertex adjacency (1-rings) of a triangle mesh: (n, n) csr, int8."""
    F = np.asarray(F, dtype=np.int64)
    i = np.concatenate([F[:, 0], F[:, 1], F[:, 2], F[:, 1], F[:, 2], F[:, 0]])
    j = np.concatenate([F[:, 1], F[:, 2], F[:, 0], F[:, 0], F[:, 1], F[:, 2]])
    A = sp.csr_matrix((np.ones(len(i), np.int8), (i, j)), shape=(n, n))
    A.data[:] = 1
    return A


def mean_edge_length(V: np.ndarray, F: np.ndarray) -> float:
    """Mean length of the (unique) edges of a triangle mesh.

    The edges are found as sorted int64 keys ``a * n + b`` (a < b), the order of
    ``np.unique(axis=0)`` on the vertex pairs, by one sort of the keys (np.unique takes 40x
    longer on 700 k keys with numpy 2.4's hashing path)."""
    F = np.asarray(F, dtype=np.int64)
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    n = int(max(len(V), int(F.max()) + 1 if len(F) else 0))
    key = unique_keys(E[:, 0] * n + E[:, 1])
    a, b = key // n, key % n
    return float(np.linalg.norm(V[a] - V[b], axis=1).mean())


def surface_area(V: np.ndarray, F: np.ndarray) -> float:
    """Total triangle area of a mesh."""
    return float(0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1).sum())


def is_watertight_manifold(F: np.ndarray, n: int | None = None) -> bool:
    """True when every edge has exactly two faces, used once in each direction (closed,
    edge-manifold, consistently oriented), and every vertex's faces form a single fan."""
    F = np.asarray(F, dtype=np.int64)
    if len(F) == 0:
        return False
    n = int(F.max()) + 1 if n is None else n
    he = F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)  # half-edge 3 f + c: F[f, c] -> F[f, c + 1]
    key = he[:, 0] * n + he[:, 1]
    order = np.argsort(key)                        # one sort serves the three tests below
    sk = key[order]
    if np.any(sk[1:] == sk[:-1]):  # a directed edge used twice: non-manifold or flipped
        return False
    rev = he[:, 1] * n + he[:, 0]
    pos = np.minimum(np.searchsorted(sk, rev), len(sk) - 1)
    if not np.all(sk[pos] == rev):  # a boundary edge
        return False
    # vertex-manifold: the corners around each vertex form one fan. Corner h (origin of the
    # half-edge h = 3 f + c) is linked to the corner at the same vertex across the twin edge;
    # the vertex is manifold iff its corners form one connected component.
    from scipy.sparse.csgraph import connected_components

    twin = order[pos]
    nxt = 3 * (twin // 3) + (twin % 3 + 1) % 3
    G = sp.csr_matrix((np.ones(len(he)), (np.arange(len(he)), nxt)), shape=(len(he), len(he)))
    ncomp = connected_components(G, directed=False)[0]
    return ncomp == int(np.count_nonzero(np.bincount(F.ravel())))
