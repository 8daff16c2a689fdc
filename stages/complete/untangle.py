"""A bounded, local repair of self-intersections that an edit of the set p introduced.

The interpolated mesh M_L leaves ``interpolate`` free of self-intersections (by construction,
:mod:`stages.interpolate.bridge`). An edit that moves only the points of p (eq. 7, the bulge
fix, the direct replacement) can fold them through a surface nearby. Every point of p that
lies on an intersecting face, with its neighbours in p within ``rings`` edges, is blended back
towards its place in M_L, halving its share of the edit each round::

    x_i = x_L,i + a_i (x_edit,i - x_L,i),    a_i in {1, 1/2, 1/4, 1/8, 0}

until pymeshlab finds no intersecting face. It ends: at ``a = 0`` everywhere the mesh is M_L
itself. Vertices outside p never move, and a point far from every fold keeps its full edit.
What it did (rounds, points touched, how far they went back) is returned for complete.json.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.interpolate.quality import self_intersecting_faces


@dataclass(frozen=True)
class Untangled:
    """Result of :func:`untangle`.

    Attributes
    ----------
    V : (n, 3) float64       repaired positions
    share : (n,) float64     the part of the edit each vertex kept (1 = all of it)
    rounds : int             intersection checks made (1 = the edit was clean)
    before, after : int      intersecting faces before and after
    """

    V: np.ndarray
    share: np.ndarray
    rounds: int
    before: int
    after: int

    def stats(self) -> dict:
        moved = self.share < 1
        return {"self_intersecting_before": self.before, "self_intersecting_after": self.after,
                "rounds": self.rounds, "vertices_blended": int(moved.sum()),
                "vertices_reverted": int((self.share == 0).sum())}


def untangle(V_edit: np.ndarray, V_base: np.ndarray, F: np.ndarray, region: np.ndarray, rings: int = 1,
             max_rounds: int = 12) -> Untangled:
    """Blend the edited points of ``region`` back towards ``V_base`` where faces intersect.

    Parameters
    ----------
    V_edit : (n, 3) float    the edited mesh
    V_base : (n, 3) float    the mesh before the edit (free of self-intersections)
    F : (m, 3) int           faces of both
    region : (n,) bool       the points the edit could move (the only ones that move back)
    rings : int              neighbours in ``region`` within this many edges are blended too
    max_rounds : int         checks at most; the last one is preceded by a full revert of
                             every point still involved, so the result is clean whenever
                             ``V_base`` is

    Returns
    -------
    Untangled
    """
    from stages.complete.laplacian import vertex_adjacency

    Ve = np.asarray(V_edit, np.float64)
    Vb = np.asarray(V_base, np.float64)
    F = np.asarray(F, np.int64)
    region = np.asarray(region, bool)
    if Ve.shape != Vb.shape or region.shape != (len(Ve),):
        raise ValueError(f"V_edit, V_base and region must be (n, 3), (n, 3), (n,), got {Ve.shape}, {Vb.shape}, "
                         f"{region.shape}")
    A = vertex_adjacency(F, len(Ve)).astype(bool)
    share = np.ones(len(Ve))
    V = Ve.copy()
    sel = self_intersecting_faces(V, F)
    before = int(sel.sum())
    rounds = 1
    while sel.any() and rounds < max_rounds:
        hit = np.zeros(len(V), bool)
        hit[F[sel].ravel()] = True
        for _ in range(rings):
            hit |= np.asarray(A[hit].sum(axis=0)).ravel() > 0
        hit &= region
        if not hit.any():
            break
        last = rounds == max_rounds - 1
        share[hit] = 0.0 if last else np.where(share[hit] > 1 / 16, share[hit] / 2, 0.0)
        V = Vb + share[:, None] * (Ve - Vb)
        sel = self_intersecting_faces(V, F)
        rounds += 1
    return Untangled(V=V, share=share, rounds=rounds, before=before, after=int(sel.sum()))
