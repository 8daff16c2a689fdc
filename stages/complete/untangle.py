"""A bounded, local repair of self-intersections that an edit of the set p introduced.

The interpolated mesh M_L leaves ``interpolate`` free of self-intersections (by construction,
:mod:`stages.interpolate.bridge`). An edit that moves only the points of p (eq. 7, the bulge
fix, the direct replacement) can fold them through a surface nearby. Every point of p that
lies on an intersecting face, with its neighbours in p within r edges, is blended back
towards its place in M_L, halving its share of the edit each round::

    x_i = x_L,i + a_i (x_edit,i - x_L,i),    a_i in {1, 1/2, 1/4, 1/8, 1/16, 0}

until pymeshlab finds no intersecting face. r starts at ``rings`` and grows by one every two
rounds after the sixth (a half-reverted point next to a kept one can make a new, smaller fold;
the growing ring takes the neighbourhood back with it). It ends: if a fold is still left after
``max_rounds``, every point of p goes back (``fallback``), and M_L has none. Vertices outside p
never move, and a point far from every fold keeps its full edit. What it did (rounds, points
touched, how far they went back) is returned for complete.json.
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
    fallback : bool          the whole edit was taken back (a fold outlived ``max_rounds``)
    """

    V: np.ndarray
    share: np.ndarray
    rounds: int
    before: int
    after: int
    fallback: bool = False

    def stats(self) -> dict:
        moved = self.share < 1
        return {"self_intersecting_before": self.before, "self_intersecting_after": self.after,
                "rounds": self.rounds, "vertices_blended": int(moved.sum()),
                "vertices_reverted": int((self.share == 0).sum()), "fallback": self.fallback}


def untangle(V_edit: np.ndarray, V_base: np.ndarray, F: np.ndarray, region: np.ndarray, rings: int = 1,
             max_rounds: int = 24) -> Untangled:
    """Blend the edited points of ``region`` back towards ``V_base`` where faces intersect.

    Parameters
    ----------
    V_edit : (n, 3) float    the edited mesh
    V_base : (n, 3) float    the mesh before the edit (free of self-intersections)
    F : (m, 3) int           faces of both
    region : (n,) bool       the points the edit could move (the only ones that move back)
    rings : int              neighbours in ``region`` within this many edges are blended too
                             (at first; module docstring)
    max_rounds : int         checks at most before the fallback (all of ``region`` back to
                             ``V_base``), so the result is clean whenever ``V_base`` is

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
    fallback = False
    while sel.any():
        hit = np.zeros(len(V), bool)
        hit[F[sel].ravel()] = True
        r = rings + max(0, rounds - 5) // 2
        for _ in range(r):
            hit |= np.asarray(A[hit].sum(axis=0)).ravel() > 0
        hit &= region & (share > 0)
        if rounds >= max_rounds or not hit.any():
            if fallback or not (region & (share > 0)).any():
                break
            hit, fallback = region.copy(), True            # the whole edit back: V_base itself
            share[hit] = 0.0
        else:
            share[hit] = np.where(share[hit] > 1 / 16, share[hit] / 2, 0.0)
        V = Vb + share[:, None] * (Ve - Vb)
        sel = self_intersecting_faces(V, F)
        rounds += 1
    return Untangled(V=V, share=share, rounds=rounds, before=before, after=int(sel.sum()), fallback=fallback)
