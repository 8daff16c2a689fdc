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

Where the check looks. The base mesh is clean, so a face pair can only intersect if one of
its faces moved. The first check therefore looks only at the pairs with a face that is not at its
base place (:func:`stages.common.intersect.self_intersections` with those faces active: a
compiled grid + separating-axis prefilter, then pymeshlab on the few candidate faces), every
later one at the pairs with a face that moved since the last check or that it selected (a pair
of two other faces is the last check's clean pair, unchanged); ~0.1 s for the first and ~20 ms
for a later round on the bundled people instead of ~0.4 s each. Every check finds the same faces
as the whole-mesh check (``local=False`` checks the whole mesh every round: the reference, and what ``local``
falls back to when the base has an intersection of its own). Without a C compiler the check
runs pymeshlab on the moved faces and those whose box overlaps one of their swept boxes
(:func:`swept_neighbourhood`, computed once; a blended vertex stays on the segment from its
base to its edited place; about a third of the mesh)::

    moved face  f: box of f's 3 vertices at both ends (edit, base)  = every place f can take
    near face   g: unmoved, box(g) overlaps a swept box (+ 1e-9 of the mesh size)
    checked       : f's and g's;  a pair of two far unmoved faces is the base's pair: clean
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scipy.spatial import cKDTree

from stages.common.intersect import native_available, selection_on, self_intersections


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


def swept_neighbourhood(V_edit: np.ndarray, V_base: np.ndarray, F: np.ndarray) -> np.ndarray:
    """The faces that can take part in an intersection of any blend of ``V_base`` and ``V_edit``
    that the base mesh does not have: the moved faces and the unmoved ones near them.

    Parameters
    ----------
    V_edit, V_base : (n, 3) float   F : (m, 3) int

    Returns
    -------
    (m,) bool; a superset of the faces of every new intersecting pair (module docstring).
    Candidates come from a k-d tree under the max norm (cubes around the boxes), then the
    boxes themselves are compared axis by axis (``eps`` = 1e-9 of the mesh size: touching counts).
    """
    Ve = np.asarray(V_edit, np.float64)
    Vb = np.asarray(V_base, np.float64)
    F = np.asarray(F, np.int64)
    moved_v = np.any(Ve != Vb, axis=1)
    moved = moved_v[F].any(axis=1)
    keep = moved.copy()
    if not moved.any() or moved.all():
        return keep if moved.any() else np.zeros(len(F), bool)
    ends = np.concatenate([Ve[F[moved]], Vb[F[moved]]], axis=1)            # (k, 6, 3)
    lo, hi = ends.min(axis=1), ends.max(axis=1)
    mc, mh = 0.5 * (lo + hi), 0.5 * (hi - lo)
    mr = mh.max(axis=1)
    still = np.flatnonzero(~moved)
    T = Vb[F[still]]
    tlo, thi = T.min(axis=1), T.max(axis=1)
    tc, th = 0.5 * (tlo + thi), 0.5 * (thi - tlo)
    tr = th.max(axis=1)
    eps = 1e-9 * float(np.linalg.norm(Vb.max(axis=0) - Vb.min(axis=0)) + 1.0)
    # boxes of very different sizes: the few big unmoved ones (long walls) are kept outright,
    # so the search radius stays that of an ordinary face
    big = tr > 4.0 * np.median(tr)
    keep[still[big]] = True
    small = still[~big]
    if len(small):
        tc, th = tc[~big], th[~big]
        tree = cKDTree(tc)
        rs = float(th.max()) + eps
        # candidates by cubes (max norm): most swept boxes are small, one tree-against-tree
        # search at their common radius (vectorised output); the rest one by one at their own
        cut = float(np.quantile(mr, 0.9))
        few = np.flatnonzero(mr > cut)
        lots = np.flatnonzero(mr <= cut)
        pairs = cKDTree(mc[lots]).sparse_distance_matrix(tree, cut + rs, p=np.inf, output_type="ndarray")
        i, j = [lots[pairs["i"]]], [pairs["j"]]
        for q, h in zip(few, tree.query_ball_point(mc[few], mr[few] + rs, p=np.inf)):
            i.append(np.full(len(h), q))
            j.append(np.asarray(h, np.int64))
        i, j = np.concatenate(i).astype(np.int64), np.concatenate(j).astype(np.int64)
        # then the boxes themselves, axis by axis
        ok = np.all(np.abs(mc[i] - tc[j]) <= mh[i] + th[j] + eps, axis=1)
        near = np.zeros(len(small), bool)
        near[j[ok]] = True
        keep[small[near]] = True
    return keep


def untangle(V_edit: np.ndarray, V_base: np.ndarray, F: np.ndarray, region: np.ndarray, rings: int = 1,
             max_rounds: int = 24, local: bool = True, base_clean: bool | None = None) -> Untangled:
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
    local : bool             check only the pairs with a moved face (module docstring); the
                             same faces as the whole-mesh check when ``V_base`` is clean
    base_clean : bool or None  ``V_base`` has no intersecting face (None: checked here, once);
                             False makes every check a whole-mesh one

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
    faces, grid = None, False
    if local:
        if base_clean is None:
            base_clean = not self_intersections(Vb, F).any()
        grid = bool(base_clean) and native_available()
        if base_clean and not grid:
            faces = swept_neighbourhood(Ve, Vb, F)

    last: dict = {}

    def check(X):
        """The selection of X; on the grid, only pairs with an active face: those moved from the
        base at first, then those moved since the last check and those it selected (a pair of two
        faces that did neither was clean then and is the same pair now)."""
        if not grid:
            return selection_on(X, F, faces)
        if last:
            active = np.any(X != last["V"], axis=1)[F].any(axis=1) | last["sel"]
        else:
            active = np.any(X != Vb, axis=1)[F].any(axis=1)
        out = self_intersections(X, F, active, native=True) if active.any() else np.zeros(len(F), bool)
        last.update(V=X, sel=out)
        return out

    sel = check(V)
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
        sel = check(V)
        rounds += 1
    return Untangled(V=V, share=share, rounds=rounds, before=before, after=int(sel.sum()), fallback=fallback)
