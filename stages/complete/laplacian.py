"""Cotangent stiffness and mass matrices, and the small mesh helpers the completion needs.

The paper (§3.3, eqs. 4-5) discretises the Laplace-Beltrami operator with the standard
finite-element cotangent weights. We take those of the intrinsic Delaunay triangulation, as
``robust_laplacian`` (Sharp & Crane 2020) does: on a manifold mesh with good triangles they equal
the cotangent Laplacian, and they stay valid (non-negative weights) on the stretched triangles of
the interpolated strip::

    L[i, j] = -(cot a_ij + cot b_ij) / 2        (i, j) an edge          L : (n, n) PSD, rows sum to 0
    L[i, i] = -sum_j L[i, j]                                            M : (n, n) diagonal, > 0
    generalised eigenproblem  L phi = lambda M phi,  lambda >= 0

On a closed, oriented, edge-manifold mesh (what the stage passes) a compiled kernel
(``idt.c``: mollification, intrinsic Delaunay flips of both sheets of the tufted cover in
robust_laplacian's orders, weights and lumped mass) computes them, equal to robust_laplacian's
to rounding (~3e-16 of max |L| on a 127 k-vertex person) in a fraction of its time
(``bench/laplacian.py``). Elsewhere, without a compiler, or with ``native=False``,
``robust_laplacian`` itself does, the reference the tests compare the kernel with.
"""
from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from stages.common.keysets import unique_keys
from stages.common.native import bind
from stages.common.render import vertex_normals  # noqa: F401  (one implementation, shared)

SOURCE = Path(__file__).with_name("idt.c")
# robust_laplacian's defaults: mesh_laplacian's mollify_factor, and geometry-central's
# flipToDelaunay tolerance on (cot a + cot b) / 2 (an edge within it of Delaunay stays)
MOLLIFY_FACTOR = 1e-5
DELAUNAY_TOL = 1e-6


def _kernel():
    """The ctypes function ``idt_laplacian``, or None (one warning) when it cannot be built."""
    fns = bind(SOURCE, "intrinsic Delaunay Laplacian", {"idt_laplacian": (
        [ctypes.c_int64, ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double, ctypes.c_double]
        + [ctypes.c_void_p] * 6, ctypes.c_int64)})
    return fns[0] if fns else None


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


class NotManifold(ValueError):
    """The mesh is not closed, oriented and edge-manifold (or a face repeats a vertex)."""


def idt_laplacian(V: np.ndarray, F: np.ndarray, mollify_factor: float = MOLLIFY_FACTOR,
                  tol: float = DELAUNAY_TOL) -> tuple[sp.csr_matrix, np.ndarray, dict]:
    """The intrinsic Delaunay cotangent Laplacian of a closed oriented manifold, by the compiled kernel.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64, a closed, consistently oriented, edge-manifold triangulation
    mollify_factor : every edge grows by the least delta that gives each triangle inequality a
        margin ``mollify_factor * mean edge length`` (robust_laplacian's default, 1e-5: no change
        on a mesh without near-degenerate triangles)
    tol : an edge is flipped when ``(cot a + cot b) / 2 < -tol`` (geometry-central's 1e-6: no
        flip back and forth on co-circular quads, whose flips leave L unchanged)

    Returns
    -------
    L : (n, n) csr_matrix, float64, sorted indices (int32)
        Symmetric, rows summing to zero (to rounding), off-diagonals <= tol.
    m : (n,) float64
        Lumped mass: a third of the area of each intrinsic triangle at the vertex; sums to the
        intrinsic area (the surface area when nothing is mollified).
    info : dict
        ``flips`` (of both sheets of the cover), ``refused`` (flips not done: a vertex of degree
        1 or a non-finite length), ``edges``, ``mollify_delta``.

    Raises
    ------
    ValueError
        From :func:`check_mesh`; :class:`NotManifold` (a ValueError) when the mesh is not closed,
        oriented and edge-manifold.
    RuntimeError
        When the kernel cannot be built.
    """
    V, F = check_mesh(V, F)
    return _idt(V, F, mollify_factor, tol)


def _idt(V: np.ndarray, F: np.ndarray, mollify_factor: float = MOLLIFY_FACTOR,
         tol: float = DELAUNAY_TOL) -> tuple[sp.csr_matrix, np.ndarray, dict]:
    """:func:`idt_laplacian` on a mesh that passed :func:`check_mesh`."""
    fn = _kernel()
    if fn is None:
        raise RuntimeError("the compiled intrinsic Delaunay Laplacian is unavailable (see the warning)")
    V = np.ascontiguousarray(V, np.float64)
    F = np.ascontiguousarray(F, np.int64)
    n, m = len(V), len(F)
    cap = n + 6 * m  # a diagonal per row, two entries per edge of each of the two sheets
    if cap >= 2 ** 31 - 1:
        raise ValueError(f"the mesh must have n + 6 m < 2^31 - 1 (32-bit indices), got {cap}")
    indptr = np.empty(n + 1, np.int32)
    indices = np.empty(cap, np.int32)
    data = np.empty(cap, np.float64)
    mass = np.empty(n, np.float64)
    info = np.zeros(4, np.int64)
    delta = ctypes.c_double(0.0)
    rc = fn(n, m, V.ctypes.data, F.ctypes.data, float(mollify_factor), float(tol), indptr.ctypes.data,
            indices.ctypes.data, data.ctypes.data, mass.ctypes.data, info.ctypes.data, ctypes.byref(delta))
    if rc == -1:
        raise NotManifold("expected a closed, oriented, edge-manifold mesh without repeated face vertices")
    if rc != 0:
        raise MemoryError(f"idt_laplacian returned {rc}")
    nnz = int(info[0])
    L = sp.csr_matrix((data[:nnz], indices[:nnz], indptr), shape=(n, n), copy=False)
    L.has_sorted_indices = True
    return L, mass, {"flips": int(info[1]), "refused": int(info[3]), "edges": int(info[2]),
                     "mollify_delta": float(delta.value)}


def cotan_laplacian(V: np.ndarray, F: np.ndarray, native: bool | None = None) -> tuple[sp.csr_matrix, sp.dia_matrix]:
    """Cotangent stiffness ``L`` and lumped mass ``M`` of a triangle mesh (paper eqs. 4-5).

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    native : None = the compiled kernel (:func:`idt_laplacian`) where it builds and the mesh is
        a closed oriented manifold, else ``robust_laplacian``; False = ``robust_laplacian`` (the
        reference); True = the kernel, or RuntimeError / :class:`NotManifold`

    Returns
    -------
    L : (n, n) scipy.sparse.csr_matrix, float64
        Symmetric positive semi-definite, rows summing to zero (the "weak" Laplacian).
    M : (n, n) scipy.sparse.dia_matrix, float64
        Diagonal lumped vertex areas (a third of each intrinsic Delaunay triangle), all > 0.
    """
    V, F = check_mesh(V, F)
    if native is not False and (native is True or _kernel() is not None):
        try:
            L, m, _ = _idt(V, F)
            return L, sp.dia_matrix((m[None, :], [0]), shape=(len(m), len(m)))
        except NotManifold:
            if native is True:
                raise
    import robust_laplacian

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


def mean_edge_length(V: np.ndarray, F: np.ndarray, closed: bool = False) -> float:
    """Mean length of the (unique) edges of a triangle mesh.

    The edges are found as sorted int64 keys ``a * n + b`` (a < b), the order of
    ``np.unique(axis=0)`` on the vertex pairs, by one sort of the keys (np.unique takes 40x
    longer on 700 k keys with numpy 2.4's hashing path). ``closed=True``: the caller has checked
    that every edge has two faces using it once in each direction (:func:`is_watertight_manifold`),
    so each edge is exactly the one half-edge with a < b, taken in face order without a sort (the
    same mean to rounding; 0.06 -> 0.01 s on a person)."""
    F = np.asarray(F, dtype=np.int64)
    if closed:
        a = F.ravel()
        b = F[:, [1, 2, 0]].ravel()
        k = a < b
        return float(np.linalg.norm(V[a[k]] - V[b[k]], axis=1).mean())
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
