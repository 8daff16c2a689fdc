"""pymeshlab's self-intersecting faces, checked only where a face can intersect.

pymeshlab (:func:`self_intersecting_faces`, MeshLab's
``compute_selection_by_self_intersections_per_face``) stays the judge of which faces
intersect. On a 230 k-face person it takes ~0.4 s per call, almost all of it on pairs that are
millimetres apart. A compiled prefilter (``intersect.c``) finds the faces of every pair that
pymeshlab *could* call intersecting, and pymeshlab then runs on those faces alone::

    pairs whose boxes overlap (uniform grid)                         ~ 15 per face
      -> candidates: within eps of each other (separating axes)     a few, where surfaces meet
         (one shared vertex: a mid-segment within eps of the other face, pymeshlab's own test;
          a shared edge: never; three: always)
      -> pymeshlab on the sub-mesh of the candidates' faces          the same selection

The selection of a face depends only on the pairs it is in, and the sub-mesh keeps every shared
vertex (faces are renumbered, not split), so the result is the whole-mesh selection whenever
every pair pymeshlab finds is a candidate: its test is exact up to rounding, and ``eps`` (1e-7
of the mesh's diagonal, 0.2 um on a 1.8 m person) is far above that. With ``active`` given only
pairs with an active face are looked at: the caller's statement that the others are clean (an
edit that moved only the active faces of a clean mesh).

Without a C compiler the selection is pymeshlab's on the whole mesh (the slow reference, the
same answer). :func:`candidate_faces_reference` is the numpy version of the prefilter for tests.
"""
from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

from stages.common.meshcheck import bounds
from stages.common.native import bind, task_threads

SOURCE = Path(__file__).with_name("intersect.c")
# tolerance of the candidate test, relative to the mesh's box diagonal: far above the rounding
# of pymeshlab's exact-up-to-rounding test (double precision), far below any face
EPS_REL = 1e-7


def _kernel():
    """The ctypes function ``candidate_faces``, or None (one warning) when it cannot be built."""
    fns = bind(SOURCE, "self-intersection prefilter", {"candidate_faces": (
        [ctypes.c_int64, ctypes.c_void_p, ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double,
         ctypes.c_int64, ctypes.c_void_p], ctypes.c_int64)})
    return fns[0] if fns else None


def self_intersecting_faces(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Faces that intersect another face they share no edge with (pymeshlab's test).

    Parameters
    ----------
    V : (n, 3) float
    F : (m, 3) int

    Returns
    -------
    (m,) bool
    """
    import pymeshlab

    V = np.asarray(V, np.float64)
    F = np.asarray(F)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise ValueError(f"expected V (n, 3) and F (m, 3), got {V.shape} and {F.shape}")
    if len(F) == 0:
        return np.zeros(0, bool)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=V, face_matrix=F.astype(np.int32)))
    ms.compute_selection_by_self_intersections_per_face()
    return np.asarray(ms.current_mesh().face_selection_array(), bool)


def native_available() -> bool:
    """Whether the compiled prefilter builds here."""
    return _kernel() is not None


def _check(V, F, active):
    V = np.ascontiguousarray(V, np.float64)
    F = np.ascontiguousarray(F, np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise ValueError(f"expected V (n, 3) and F (m, 3), got {V.shape} and {F.shape}")
    if len(F) and (F.min() < 0 or F.max() >= len(V)):
        raise ValueError(f"expected F to index vertices 0..{len(V) - 1}, got {F.min()}..{F.max()}")
    if active is not None:
        active = np.asarray(active)
        if active.shape != (len(F),) or active.dtype != bool:
            raise ValueError(f"expected active ({len(F)},) bool, got {active.shape} {active.dtype}")
        active = np.ascontiguousarray(active, np.uint8)
    return V, F, active


def tolerance(V: np.ndarray) -> float:
    """The candidate test's eps for a mesh: ``EPS_REL`` times its box diagonal (+ 1e-300)."""
    V = np.asarray(V, np.float64)
    if not len(V):
        return 1e-300
    lo, hi = bounds(V)
    return EPS_REL * float(np.linalg.norm(hi - lo)) + 1e-300


def default_threads() -> int:
    """Threads of the scan: ``OMP_NUM_THREADS`` (what the runner gives a task: cores // jobs),
    else 1, at most the usable cores (:func:`stages.common.native.task_threads`)."""
    return task_threads(unset=1)


def candidate_faces(V: np.ndarray, F: np.ndarray, active: np.ndarray | None = None,
                    eps: float | None = None, threads: int | None = None) -> tuple[np.ndarray, int]:
    """Faces of the candidate pairs (module docstring), by the compiled kernel.

    Parameters
    ----------
    V : (n, 3) float, F : (m, 3) int
    active : (m,) bool or None   only pairs with an active face (None: all pairs)
    eps : float or None          the tolerance, a length (None: :func:`tolerance`)
    threads : int or None        threads of the scan (None: :func:`default_threads`); the same
                                 result for any number

    Returns
    -------
    ((m,) bool, number of candidate pairs); RuntimeError where the kernel does not build.
    """
    V, F, act = _check(V, F, active)
    fn = _kernel()
    if fn is None:
        raise RuntimeError("the compiled self-intersection prefilter is unavailable (see the warning)")
    eps = tolerance(V) if eps is None else float(eps)
    flag = np.zeros(len(F), np.uint8)
    threads = default_threads() if threads is None else int(threads)
    count = fn(len(V), V.ctypes.data, len(F), F.ctypes.data, None if act is None else act.ctypes.data, eps,
               threads, flag.ctypes.data)
    if count < 0:
        raise MemoryError("candidate_faces: out of memory for the face grid")
    return flag.astype(bool), int(count)


def _close_sets(A: np.ndarray, B: np.ndarray, eps: float) -> np.ndarray:
    """(P,) bool: no separating axis puts the point sets A (P, na, 3) and B (P, nb, 3) more than
    eps apart (na, nb = 2: a segment, 3: a triangle)."""
    def edges(X):
        return [X[:, 1] - X[:, 0]] if X.shape[1] == 2 else [X[:, (i + 1) % 3] - X[:, i] for i in range(3)]

    ea, eb = edges(A), edges(B)
    normals = []
    if A.shape[1] == 3:
        normals.append(np.cross(ea[0], ea[1]))
    if B.shape[1] == 3:
        normals.append(np.cross(eb[0], eb[1]))
    axes = list(normals) + [np.cross(a, b) for a in ea for b in eb]
    axes += [np.cross(nrm, e) for nrm in normals for e in ea + eb]
    close = np.ones(len(A), bool)
    for ax in axes:
        ln = np.linalg.norm(ax, axis=1)
        pa, pb = np.einsum("pkc,pc->pk", A, ax), np.einsum("pkc,pc->pk", B, ax)
        sep = (pb.min(1) - pa.max(1) > eps * ln) | (pa.min(1) - pb.max(1) > eps * ln)
        close &= ~(sep & (ln > 0))
    return close


def candidate_pairs_reference(V: np.ndarray, F: np.ndarray, active: np.ndarray | None = None,
                              eps: float | None = None) -> np.ndarray:
    """Slow reference of the prefilter: every pair of faces (brute force, m <= 5000), the same
    test in numpy. Returns (P, 2) int64 candidate pairs (i < j), sorted."""
    V, F, act = _check(V, F, active)
    if len(F) > 5000:
        raise ValueError(f"expected at most 5000 faces for the brute-force reference, got {len(F)}")
    eps = tolerance(V) if eps is None else float(eps)
    T = V[F]
    lo, hi = T.min(axis=1) - eps, T.max(axis=1) + eps
    over = np.all((lo[:, None] <= hi[None]) & (lo[None] <= hi[:, None]), axis=2)
    if act is not None:
        over &= (act[:, None] > 0) | (act[None] > 0)
    i, j = np.nonzero(np.triu(over, 1))
    same = F[i][:, :, None] == F[j][:, None, :]                  # (P, 3 of i, 3 of j)
    sv = same.sum(axis=(1, 2))
    keep = sv == 3
    z = np.flatnonzero(sv == 0)
    keep[z] = _close_sets(T[i[z]], T[j[z]], eps)
    o = np.flatnonzero(sv == 1)
    if len(o):
        ia, ib = same[o].any(axis=2).argmax(axis=1), same[o].any(axis=1).argmax(axis=1)

        def mid_segment(Tq, c):
            r = np.arange(len(c))
            P = Tq[r, c]
            return 0.5 * np.stack([P + Tq[r, (c + 1) % 3], P + Tq[r, (c + 2) % 3]], axis=1)

        Ti, Tj = T[i[o]], T[j[o]]
        keep[o] = _close_sets(mid_segment(Ti, ia), Tj, eps) | _close_sets(mid_segment(Tj, ib), Ti, eps)
    return np.stack([i[keep], j[keep]], axis=1).astype(np.int64)


def selection_on(V: np.ndarray, F: np.ndarray, faces: np.ndarray | None) -> np.ndarray:
    """pymeshlab's intersecting faces of the whole mesh, or of the sub-mesh ``faces`` (m,) bool
    (vertices renumbered; faces that share a vertex still share it), as a (m,) bool of the whole."""
    if faces is None:
        return self_intersecting_faces(V, F)
    out = np.zeros(len(F), bool)
    sub = np.flatnonzero(faces)
    if len(sub) < 2:
        return out
    Fs = F[sub]
    used = np.zeros(len(V), bool)
    used[Fs.ravel()] = True
    remap = np.cumsum(used) - 1                   # vertex order kept: the same as np.unique's
    out[sub] = self_intersecting_faces(V[used], remap[Fs])
    return out


def self_intersections(V: np.ndarray, F: np.ndarray, active: np.ndarray | None = None,
                       native: bool | None = None) -> np.ndarray:
    """pymeshlab's self-intersecting faces, (m,) bool, run on the prefilter's candidates only.

    Parameters
    ----------
    V : (n, 3) float, F : (m, 3) int
    active : (m,) bool or None   faces that may intersect (every intersecting pair has one);
                                 None: any face may
    native : None = the prefilter where it builds, else pymeshlab on the whole mesh;
             False = the whole mesh (the reference); True = the prefilter or RuntimeError
    """
    V, F, _ = _check(V, F, active)
    if native is False or (native is None and not native_available()):
        return self_intersecting_faces(V, F)
    cand, count = candidate_faces(V, F, active)
    if count == 0:
        return np.zeros(len(F), bool)
    return selection_on(V, F, cand)
