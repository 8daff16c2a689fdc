"""What a closed surface must be before it leaves a stage: free of self-intersections,
watertight, and of a known number of components and genus.

Self-intersections are counted the way the issue tracker and downstream tools count them,
with pymeshlab (MeshLab's ``compute_selection_by_self_intersections_per_face``: every face
that crosses or touches a face it shares no edge with), run on the faces a compiled prefilter
finds near another face (:func:`stages.common.intersect.self_intersections`: the same
selection as the whole-mesh call, ~3x faster on a person). Its triangle-triangle test (Moeller's)
is unreliable for exactly coplanar faces that share no vertex, which is why the strip and the
torn triangles are built without such pairs (:mod:`stages.interpolate.strip`,
:func:`stages.interpolate.bridge._subdivide`).

    genus (closed, orientable) = sum over components of (2 - chi_c) / 2 = (2 c - (V - E + F)) / 2
"""
from __future__ import annotations

import numpy as np

from stages.common.intersect import self_intersecting_faces, self_intersections  # noqa: F401  (one implementation)
from stages.common.keysets import unique_keys


def component_labels(F: np.ndarray, n: int) -> tuple[int, np.ndarray]:
    """Edge-connected components of a triangle mesh: (count, (n,) int labels); unreferenced
    vertices are components of their own."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    F = np.asarray(F, np.int64)
    g = sp.coo_matrix((np.ones(3 * len(F)), (F.ravel(), F[:, [1, 2, 0]].ravel())), shape=(n, n))
    return connected_components(g, directed=False)


def surface_report(V: np.ndarray, F: np.ndarray, intersections: bool = True) -> dict:
    """Counts for a stage's JSON: ``self_intersecting_faces`` (None when not asked for),
    ``watertight`` (every edge in two faces, once in each direction), ``components``,
    ``euler`` and ``genus`` (total over the components; meaningful when watertight)."""
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    he = np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    directed = F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    n = len(V)
    key = directed[:, 0] * n + directed[:, 1]
    rev = directed[:, 1] * n + directed[:, 0]
    ukey = unique_keys(key)
    pos = np.minimum(np.searchsorted(ukey, rev), len(ukey) - 1)
    watertight = bool(len(ukey) == len(key) and np.all(ukey[pos] == rev))
    used = unique_keys(F)
    ne = len(unique_keys(he[:, 0] * n + he[:, 1]))
    euler = int(len(used) - ne + len(F))
    c, lab = component_labels(F, n)
    comps = int(len(unique_keys(lab[used])))
    return {"self_intersecting_faces": int(self_intersections(V, F).sum()) if intersections else None,
            "watertight": watertight, "components": comps, "euler": euler,
            "genus": int((2 * comps - euler) // 2)}
