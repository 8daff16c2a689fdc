"""Exact point-to-triangle-mesh distances, vectorised, with a slow reference (DESIGN §5.8).

Point-to-triangle distance (Ericson, *Real-Time Collision Detection*, 5.1.5): the closest point
of a triangle ABC to P lies in one of 7 Voronoi regions -- a vertex, an edge, or the face::

                C
               / \\        region of C | of edge CA | of edge BC
              /   \\
             / face\\
            A-------B     region of A | of edge AB | of B

:func:`closest_points_on_triangles` evaluates it for many (point, triangle) pairs at once;
:func:`point_mesh_distance` finds the nearest triangle of each point exactly -- by a bounding-volume
hierarchy in compiled C (:class:`TriangleBVH`, ``distance.c``), or, where no C compiler is found,
by a k-d tree of triangle centroids in numpy (see its notes) -- and then computes the distance to
that triangle with :func:`closest_points_on_triangles`, so both searches give the same numbers;
:func:`ring_distance` is the fast upper bound used for the per-vertex error pictures (its compiled
loop does numpy's arithmetic, operation for operation);
:func:`point_mesh_distance_reference` is the slow, obviously-correct version for tests.

The compiled kernel is built on first use (:mod:`stages.common.native`); ``kernel="numpy"``
forces the numpy paths, which the tests compare with it. Measured on the evaluation of one
person (4 variants, 147k-vertex reconstructions, a 20k-vertex scan; 2 loaded cores): the exact
searches 16 s -> ~1 s, the per-vertex fans 53 s -> ~2 s, the same numbers.
"""
from __future__ import annotations

import ctypes
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stages.common.meshcheck import check_mesh, check_points

SOURCE = Path(__file__).with_name("distance.c")
KERNELS = ("auto", "c", "numpy")
_state: dict = {}


# --------------------------------------------------------------------------- the compiled kernel
def load():
    """The compiled kernel (``distance.c``, built on first use; :mod:`stages.common.native`), or None
    (with one warning) where it cannot be built."""
    if "lib" in _state:
        return _state["lib"]
    from stages.common import native

    lib = native.load_library(SOURCE, "point-triangle distance kernel")
    if lib is not None:
        P, i64 = ctypes.c_void_p, ctypes.c_int64
        lib.closest_pairs.argtypes = [i64] + [P] * 6
        lib.closest_pairs.restype = None
        lib.ring_min_d2.argtypes = [i64, P, P, P, i64, P, P, P, P, i64, P]
        lib.ring_min_d2.restype = None
        lib.bvh_build.argtypes = [i64] + [P] * 7
        lib.bvh_build.restype = i64
        lib.bvh_nearest.argtypes = [i64] + [P] * 10
        lib.bvh_nearest.restype = ctypes.c_int
        lib.grid_cells.argtypes = [i64, P, ctypes.c_double, P, P, P, P]
        lib.grid_cells.restype = i64
        lib.grid_knn.argtypes = [i64, P, i64, P, ctypes.c_double, P, P, P, P, i64, P, P]
        lib.grid_knn.restype = ctypes.c_int
    _state["lib"] = lib
    return lib


def _kernel(kernel: str):
    """The library for ``kernel`` ("auto": the compiled one when it builds, "c": it or an error,
    "numpy": None)."""
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    if kernel == "numpy":
        return None
    lib = load()
    if lib is None and kernel == "c":
        raise RuntimeError("kernel='c' asked for, but the compiled distance kernel could not be built")
    return lib


def _ptr(a: np.ndarray) -> int:
    return a.ctypes.data


# --------------------------------------------------------------------------- point-triangle
def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


def closest_points_on_triangles(P: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Closest point of triangle (A[i], B[i], C[i]) to P[i], for every i at once.

    Ericson's Voronoi-region test (see the module docstring), vectorised: every region's
    answer is computed and the first region (in Ericson's order) that contains P wins.
    Degenerate triangles (zero area) are handled apart: the nearest point of their 3 edges.

    Parameters
    ----------
    P, A, B, C : (k, 3) float64

    Returns
    -------
    (k, 3) float64
    """
    ab, ac, ap = B - A, C - A, P - A
    bp, cp = P - B, P - C
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2

    def safe_div(num: np.ndarray, den: np.ndarray) -> np.ndarray:
        return np.divide(num, den, out=np.zeros_like(num), where=den != 0)

    # face interior (the fallback when no other region holds P)
    s = va + vb + vc
    v = safe_div(vb, s)
    w = safe_div(vc, s)
    Q = A + ab * v[:, None] + ac * w[:, None]
    # regions from the last to the first, so that the earliest matching region is written last
    bc_edge = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    t = safe_div(d4 - d3, (d4 - d3) + (d5 - d6))
    Q = np.where(bc_edge[:, None], B + (C - B) * t[:, None], Q)
    ac_edge = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    t = safe_div(d2, d2 - d6)
    Q = np.where(ac_edge[:, None], A + ac * t[:, None], Q)
    c_vert = (d6 >= 0) & (d5 <= d6)
    Q = np.where(c_vert[:, None], C, Q)
    ab_edge = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    t = safe_div(d1, d1 - d3)
    Q = np.where(ab_edge[:, None], A + ab * t[:, None], Q)
    b_vert = (d3 >= 0) & (d4 <= d3)
    Q = np.where(b_vert[:, None], B, Q)
    a_vert = (d1 <= 0) & (d2 <= 0)
    Q = np.where(a_vert[:, None], A, Q)
    # zero-area triangles (a collapsed edge, collinear corners): the nearest of the 3 edges,
    # since the region tests above divide 0 by 0 there
    n = np.cross(ab, ac)
    scale = np.maximum(_dot(ab, ab), _dot(ac, ac))
    flat = _dot(n, n) <= 1e-24 * scale * scale
    if flat.any():
        p, a, b, c = P[flat], A[flat], B[flat], C[flat]
        cands = np.stack([_closest_on_segments(p, a, b), _closest_on_segments(p, b, c),
                          _closest_on_segments(p, c, a)])                    # (3, k, 3)
        best = np.argmin(((cands - p[None]) ** 2).sum(-1), axis=0)
        Q[flat] = cands[best, np.arange(len(p))]
    return Q


def _closest_on_segments(P: np.ndarray, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(k, 3) closest points of segments A[i]B[i] to P[i] (a point when A[i] == B[i])."""
    ab = B - A
    L = _dot(ab, ab)
    t = np.clip(np.divide(_dot(P - A, ab), L, out=np.zeros_like(L), where=L > 0), 0.0, 1.0)
    return A + ab * t[:, None]


@dataclass(frozen=True)
class ClosestPoints:
    """Nearest surface points of a set of query points.

    Attributes
    ----------
    distance : (n,) float64   Euclidean distance to the surface
    point : (n, 3) float64    closest point on the surface
    face : (n,) int64         the triangle it lies on
    """

    distance: np.ndarray
    point: np.ndarray
    face: np.ndarray


def _pair_update(P: np.ndarray, T: np.ndarray, pi: np.ndarray, fi: np.ndarray,
                 best_d2: np.ndarray, best_f: np.ndarray, chunk: int = 1 << 19) -> None:
    """Lower ``best_d2`` / ``best_f`` in place with the pairs (point pi[j], triangle fi[j]).

    ``T`` is (m, 3, 3): the corners of every triangle. ``pi`` must be non-decreasing (pairs
    grouped by point), so that each chunk reduces its groups with ``reduceat``, not a sort.
    """
    for s in range(0, len(pi), chunk):
        p, f = pi[s:s + chunk], fi[s:s + chunk]
        Pp, Tf = P[p], T[f]
        Q = closest_points_on_triangles(Pp, Tf[:, 0], Tf[:, 1], Tf[:, 2])
        d2 = _dot(Pp - Q, Pp - Q)
        starts = np.flatnonzero(np.r_[True, p[1:] != p[:-1]])
        mins = np.minimum.reduceat(d2, starts)
        seg_len = np.diff(np.r_[starts, len(p)])
        pos = np.where(d2 == np.repeat(mins, seg_len), np.arange(len(p)), len(p))
        first = np.minimum.reduceat(pos, starts)
        pp = p[starts]
        better = mins < best_d2[pp]
        best_d2[pp[better]] = mins[better]
        best_f[pp[better]] = f[first[better]]


def _radius(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroids (m, 3) and radii (m,) -- largest centroid-corner distance -- of triangles (m, 3, 3)."""
    c = T.mean(axis=1)
    return c, np.sqrt(((T - c[:, None, :]) ** 2).sum(-1).max(axis=1))


def split_long_triangles(T: np.ndarray, r_max: float, max_rounds: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Bisect triangles at the midpoint of their longest edge until every radius is <= r_max.

    The pieces cover exactly the same points as their parent, so the distance to a parent is
    the smallest distance to its pieces; used only to make the candidate search tight.

    Parameters
    ----------
    T : (m, 3, 3) float64 triangle corners
    r_max : float

    Returns
    -------
    pieces : (m', 3, 3) float64
    parent : (m',) int64, the index in T each piece came from
    """
    out_T, out_p = [], []
    cur, par = T, np.arange(len(T))
    for _ in range(int(max_rounds)):
        _, r = _radius(cur)
        ok = r <= r_max
        out_T.append(cur[ok])
        out_p.append(par[ok])
        cur, par = cur[~ok], par[~ok]
        if not len(cur):
            break
        # rotate the corners so that the longest edge is (0, 1), then cut it at its midpoint
        e = np.stack([((cur[:, 1] - cur[:, 0]) ** 2).sum(-1), ((cur[:, 2] - cur[:, 1]) ** 2).sum(-1),
                      ((cur[:, 0] - cur[:, 2]) ** 2).sum(-1)], axis=1)
        k = np.argmax(e, axis=1)
        order = (np.arange(3)[None, :] + k[:, None]) % 3
        R = np.take_along_axis(cur, order[:, :, None], axis=1)
        mid = 0.5 * (R[:, 0] + R[:, 1])
        cur = np.concatenate([np.stack([R[:, 0], mid, R[:, 2]], 1), np.stack([mid, R[:, 1], R[:, 2]], 1)])
        par = np.concatenate([par, par])
    else:  # pieces still too big after max_rounds: keep them, the search stays exact (see below)
        out_T.append(cur)
        out_p.append(par)
    return np.concatenate(out_T), np.concatenate(out_p)


class TriangleBVH:
    """A bounding-volume hierarchy over the triangles of a mesh, for exact nearest-triangle queries.

    Built by the compiled kernel (``distance.c``: the triangles sorted along the Morton curve of
    their centroids and halved recursively, leaves of 2 to 4 triangles, at most ``m`` nodes;
    a sort and one pass, ~5x faster to build than median splits along the longest axis, for
    queries about as fast); :meth:`nearest` is a depth-first branch and bound on the squared
    distance to each node's box. Build it once to
    query a mesh many times (ICP); :func:`point_mesh_distance` builds one per call otherwise.

    Parameters
    ----------
    V : (nv, 3) float64
    F : (m, 3) int64

    Raises
    ------
    RuntimeError
        When the compiled kernel cannot be built (use ``point_mesh_distance(kernel="numpy")``).
    """

    def __init__(self, V: np.ndarray, F: np.ndarray):
        V, F = check_mesh(V, F)
        lib = _kernel("c")
        m = len(F)
        self.T = np.ascontiguousarray(V[F])                       # (m, 3, 3)
        self.order = np.empty(m, np.int64)
        N = max(1, m)
        self.lo, self.hi = np.empty((N, 3)), np.empty((N, 3))
        self.child, self.start, self.count = (np.empty(N, np.int64) for _ in range(3))
        used = lib.bvh_build(m, _ptr(self.T), _ptr(self.order), _ptr(self.lo), _ptr(self.hi), _ptr(self.child),
                             _ptr(self.start), _ptr(self.count))
        if used < 0:
            raise MemoryError(f"no memory for the hierarchy of {m} triangles")
        self.nodes = int(used)
        self._lib = lib

    def nearest(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest triangle of each point: ``face (n,) int64`` and its squared distance ``(n,) float64``
        (ties: the smallest face index)."""
        P = np.ascontiguousarray(check_points(P))
        face, d2 = np.empty(len(P), np.int64), np.empty(len(P))
        status = self._lib.bvh_nearest(len(P), _ptr(P), _ptr(self.T), _ptr(self.lo), _ptr(self.hi), _ptr(self.child),
                                       _ptr(self.start), _ptr(self.count), _ptr(self.order), _ptr(face), _ptr(d2))
        if status != 0:
            raise RuntimeError("BVH traversal stack overflow (a tree deeper than 128 levels)")
        return face, d2


def point_mesh_distance(P: np.ndarray, V: np.ndarray, F: np.ndarray, k_start: int = 16,
                        block: int = 8192, kernel: str = "auto", bvh: TriangleBVH | None = None) -> ClosestPoints:
    """Exact distance from each point to a triangle mesh (the nearest triangle, not vertex).

    Two searches give the same nearest triangles (up to ties between triangles at the same
    distance): the compiled one (:class:`TriangleBVH`), and the numpy one described below (the
    fallback where no C compiler is found, ``kernel="numpy"``). Either way the closest point and
    the distance are then computed by :func:`closest_points_on_triangles` on the triangle found,
    so the distances of both searches are the same numbers.

    Notes
    -----
    The numpy search: long triangles are first cut into pieces of radius <= ``r`` (:func:`split_long_triangles`,
    ``r`` = twice the median radius), and the pieces put in buckets of radius (r, r/2, ...,
    r/16). In a bucket whose largest radius is ``R``, the ``k`` pieces with the nearest
    centroids to a point p first give an upper bound ``u`` of its distance; a piece f that can
    be nearest has its centroid within ``d* + r_f <= u + R`` of p, so once the k-th nearest
    centroid is farther than ``u + R`` every candidate of the bucket has been seen; otherwise
    k grows fourfold for that point. The k-d tree
    queries are vectorised (no per-point Python lists) and the number of candidates grows only
    like ``(u + r)^2 - u^2`` over the area of a piece, small even for points far from the
    surface. The result equals the brute force of :func:`point_mesh_distance_reference`.

    Parameters
    ----------
    P : (n, 3) float64   query points
    V : (nv, 3) float64
    F : (m, 3) int64
    k_start : int        numpy search: first number of neighbours queried
    block : int          numpy search: points per block (bounds the memory)
    kernel : "auto", "c" or "numpy"
        "auto": the compiled search when it builds, else numpy; "c": the compiled one or
        RuntimeError; "numpy": the numpy search.
    bvh : TriangleBVH or None   one already built for (V, F) (compiled search only)

    Returns
    -------
    ClosestPoints
    """
    P = check_points(P)
    V, F = check_mesh(V, F)
    lib = _kernel(kernel) if bvh is None else bvh._lib
    if lib is None:
        face = _nearest_faces_numpy(P, V, F, k_start, block)
    elif len(P) == 0:
        face = np.zeros(0, np.int64)
    else:
        face, _ = (bvh if bvh is not None else TriangleBVH(V, F)).nearest(P)
    T = V[F]
    Q = closest_points_on_triangles(P, T[face, 0], T[face, 1], T[face, 2])
    return ClosestPoints(np.linalg.norm(P - Q, axis=1), Q, face)


def _nearest_faces_numpy(P: np.ndarray, V: np.ndarray, F: np.ndarray, k_start: int, block: int) -> np.ndarray:
    """(n,) int64 nearest triangle of each point by the numpy search (see :func:`point_mesh_distance`)."""
    from scipy.spatial import cKDTree

    n, m = len(P), len(F)
    T = V[F]
    best_d2 = np.full(n, np.inf)
    best_f = np.zeros(n, np.int64)
    if n == 0:
        return np.zeros(0, np.int64)
    if n * m <= 1 << 15:  # small problem: every pair
        _pair_update(P, T, np.repeat(np.arange(n), m), np.tile(np.arange(m), n), best_d2, best_f)
        parent = np.arange(m)
    else:
        _, rad = _radius(T)
        r = max(2.0 * float(np.median(rad)), 1e-12)
        pieces, parent = split_long_triangles(T, r)
        while len(pieces) > 8 * m + 100_000:  # keep the pieces few: coarser cut
            r *= 2.0
            pieces, parent = split_long_triangles(T, r)
        cen, prad = _radius(pieces)
        # buckets of piece radius (r, r/2, ..., <= r/16): each bound is u + its own largest radius
        level = np.clip(np.floor(np.log2(np.maximum(prad, 1e-300) / r)), -4, 0).astype(np.int64)
        for lv in np.unique(level):
            ids = np.flatnonzero(level == lv)
            rb = float(prad[ids].max())
            tree = cKDTree(cen[ids])
            mb = len(ids)
            for s in range(0, n, block):
                todo = np.arange(s, min(n, s + block))
                k = min(int(k_start), mb)
                while len(todo):
                    dist, idx = tree.query(P[todo], k=k)
                    dist, idx = dist.reshape(len(todo), k), ids[idx.reshape(len(todo), k)]
                    first = ~np.isfinite(best_d2[todo])
                    if first.any():  # no bound yet: every neighbour of those points
                        t0 = todo[first]
                        _pair_update(P, pieces, np.repeat(t0, k), idx[first].ravel(), best_d2, best_f)
                    keep = dist <= (np.sqrt(best_d2[todo]) + rb)[:, None]
                    rows = np.nonzero(keep)[0]
                    if len(rows):
                        _pair_update(P, pieces, todo[rows], idx[keep], best_d2, best_f)
                    if k >= mb:
                        break
                    todo = todo[dist[:, -1] <= np.sqrt(best_d2[todo]) + rb]
                    k = min(4 * k, mb)
    return parent[best_f]


def _closest_on_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    L = float(ab @ ab)
    t = 0.0 if L == 0 else min(1.0, max(0.0, float((p - a) @ ab) / L))
    return a + t * ab


def closest_point_on_triangle_reference(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Slow reference for one triangle: the projection onto its plane if it falls inside,
    else the nearest of the closest points on its three edges."""
    n = np.cross(b - a, c - a)
    nn = float(n @ n)
    cands = [_closest_on_segment(p, a, b), _closest_on_segment(p, b, c), _closest_on_segment(p, c, a)]
    if nn > 0:
        q = p - (float((p - a) @ n) / nn) * n
        inside = all(float(np.cross(e1 - e0, q - e0) @ n) >= 0 for e0, e1 in ((a, b), (b, c), (c, a)))
        if inside:
            cands.append(q)
    return min(cands, key=lambda q: float((p - q) @ (p - q)))


def point_mesh_distance_reference(P: np.ndarray, V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Brute force, one (point, triangle) pair at a time in Python: (n,) float64 distances."""
    P = check_points(P)
    V, F = check_mesh(V, F)
    out = np.empty(len(P))
    for i, p in enumerate(P):
        out[i] = min(float(np.linalg.norm(p - closest_point_on_triangle_reference(p, *V[f]))) for f in F)
    return out


def ring_distance(P: np.ndarray, V: np.ndarray, F: np.ndarray, k: int = 4, kernel: str = "auto",
                  tree=None) -> np.ndarray:
    """Fast distance from each point to a mesh through the fans of its ``k`` nearest vertices.

    Only the triangles incident to the ``k`` nearest vertices are tried, so the result is an
    upper bound of the exact :func:`point_mesh_distance`, equal to it whenever the nearest
    triangle touches one of those vertices (almost always on a fine mesh; the test measures it).
    Used for the per-vertex error *pictures* (hundreds of thousands of points); the metrics
    themselves always use the exact kernel. The compiled fan search (``distance.c``) does the
    same arithmetic as the numpy one (the fallback, ``kernel="numpy"``), so both give the same
    numbers.

    Parameters
    ----------
    P : (n, 3) float64
    V : (nv, 3) float64
    F : (m, 3) int64
    k : int   nearest vertices whose fans are searched
    kernel : "auto", "c" or "numpy"   as in :func:`point_mesh_distance`
    tree : scipy.spatial.cKDTree of V or None   built once for several queries of one mesh

    Returns
    -------
    (n,) float64
    """
    from scipy.spatial import cKDTree

    P = check_points(P)
    V, F = check_mesh(V, F)
    lib = _kernel(kernel)
    k = int(max(1, min(k, len(V))))
    # vertex -> incident faces: faces fan_idx[fan_ptr[v]:fan_ptr[v + 1]] touch vertex v
    order = np.argsort(F.ravel(), kind="stable")
    fan_idx = order // 3
    counts = np.bincount(F.ravel(), minlength=len(V))
    if tree is not None and tree.n != len(V):
        raise ValueError(f"tree must be the k-d tree of V ({len(V)} points), got one of {tree.n}")
    if lib is None:
        return _ring_distance_numpy(P, V, F, k, cKDTree(V) if tree is None else tree, fan_idx, counts)
    fan_ptr = np.zeros(len(V) + 1, np.int64)
    np.cumsum(counts, out=fan_ptr[1:])
    Fc = np.ascontiguousarray(F)
    stamp = np.empty(len(F), np.int64)
    P = np.ascontiguousarray(P)
    nn = np.ascontiguousarray(nearest_vertices(P, V, k, tree, lib))
    d2 = np.empty(len(P))
    lib.ring_min_d2(len(P), _ptr(P), _ptr(V), _ptr(Fc), k, _ptr(nn), _ptr(fan_ptr), _ptr(fan_idx), _ptr(stamp),
                    len(F), _ptr(d2))
    return np.sqrt(d2)


def nearest_vertices(P: np.ndarray, V: np.ndarray, k: int, tree=None, lib=None) -> np.ndarray:
    """(n, k) int64: the k nearest points of V to each point of P, as ``cKDTree(V).query(P, k)``.

    With the compiled kernel: a uniform grid search (``distance.c``, ``grid_knn``) for the k + 1
    nearest; where the k-th and the (k+1)-th are closer than a relative 1e-9 (a tie, or too near
    one to tell), that point's neighbours come from the k-d tree instead, so the *set* of k
    neighbours is always the k-d tree's (their order may differ; the fan search does not depend
    on it). Without it: the k-d tree (``tree``, or one built here).
    """
    from scipy.spatial import cKDTree

    n = len(V)
    if lib is None or k + 1 > n or k + 1 > 64 or len(P) == 0:
        tree = cKDTree(V) if tree is None else tree
        return np.asarray(tree.query(P, k=k)[1], np.int64).reshape(len(P), k)
    V = np.ascontiguousarray(V)
    P = np.ascontiguousarray(P)
    lo = V.min(0)
    ext = np.maximum(V.max(0) - lo, 1e-12)
    h = float(max(np.prod(ext) / n, 1e-300) ** (1.0 / 3.0)) / 3.0   # points on a surface: ~1-5 per cell
    h = max(h, float(ext.max()) / 1024.0)          # at most 1024 cells along the longest side
    dims = np.maximum(1, np.ceil(ext / h).astype(np.int64))
    while int(np.prod(dims)) > 8 * n + 1024:       # flat or thin point sets: coarser cells
        h *= 2.0
        dims = np.maximum(1, np.ceil(ext / h).astype(np.int64))
    cell_start = np.empty(int(np.prod(dims)) + 1, np.int64)
    cell_pts = np.empty(n, np.int64)
    if lib.grid_cells(n, _ptr(V), h, _ptr(lo), _ptr(dims), _ptr(cell_start), _ptr(cell_pts)) != 0:
        raise MemoryError("no memory for the vertex grid")
    kk = k + 1
    idx = np.empty((len(P), kk), np.int64)
    d2 = np.empty((len(P), kk))
    if lib.grid_knn(len(P), _ptr(P), n, _ptr(V), h, _ptr(lo), _ptr(dims), _ptr(cell_start), _ptr(cell_pts), kk,
                    _ptr(idx), _ptr(d2)) != 0:
        raise ValueError(f"grid_knn refused k={k} for {n} points")
    nn = idx[:, :k].copy()
    near = ~(d2[:, k] - d2[:, k - 1] > 1e-9 * d2[:, k])
    if near.any():
        tree = cKDTree(V) if tree is None else tree
        nn[near] = np.asarray(tree.query(P[near], k=k)[1], np.int64).reshape(-1, k)
    return nn


def _ring_distance_numpy(P, V, F, k, tree, fan_idx, counts) -> np.ndarray:
    """:func:`ring_distance` in numpy: the fans padded to the largest valence, blocks of points."""
    fv = np.repeat(np.arange(len(V)), counts)
    starts = np.zeros(len(V), np.int64)
    np.cumsum(counts[:-1], out=starts[1:])
    deg = int(counts.max())
    fan = np.full((len(V), deg), -1, np.int64)
    fan[fv, np.arange(len(fv)) - starts[fv]] = fan_idx
    out = np.full(len(P), np.inf)
    block = max(1, 400_000 // max(1, k * deg))
    for s in range(0, len(P), block):
        Pb = P[s:s + block]
        _, nn = tree.query(Pb, k=k)
        nn = nn.reshape(len(Pb), k)
        cand = fan[nn].reshape(len(Pb), -1)  # (b, k * deg)
        pi, ci = np.nonzero(cand >= 0)
        fi = cand[pi, ci]
        T = V[F[fi]]
        q = closest_points_on_triangles(Pb[pi], T[:, 0], T[:, 1], T[:, 2])
        d2 = ((Pb[pi] - q) ** 2).sum(1)
        best = np.full(len(Pb), np.inf)
        np.minimum.at(best, pi, d2)
        out[s:s + block] = np.sqrt(best)
    return out
