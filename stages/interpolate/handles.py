"""False handles of the silhouette triangulation: where a hole is closed only by an occlusion.

The closed body of :mod:`stages.interpolate.bridge` is the boundary of a thickened planar
region T (the silhouette's triangulation), so every hole of T becomes a handle. A hole whose
rim is continuous surface all round is a real handle (a hand on a hip, fused). A hole that is
closed only where one part passes in front of another (a hand in front of the hip, a forearm
across the torso, seen from the front) is not one: there the depth maps jump, stitch cut the
triangles (``torn`` triangles, which bridge puts back), and the scan is not joined. Two kinds
are repaired here::

    tiny holes of the pixel mask               a hole closed by an occlusion

     # # # #                                    arm ......\\         torso
     # . # #   a pixel missing on both maps      |  hole   \\ #######
     # # # #   (a mask glitch): filled           |          \\x######   x: torn triangles (the
                                                  \\__________x#####       hand in front of the
                                                 hand        x#####       hip); a shortest chain
                                                                         of them from the hole
                                                                         to another boundary is
                                                                         removed from T

Removing a chain of triangles that joins two *different* boundary loops of T (an arc from the
hole to the outer contour or to another hole) never splits a piece, and merges the two loops:
one hole fewer. The chain is a shortest path through torn triangles only (triangles sharing an
edge), from one that touches the hole to the first that touches another loop, so the cut runs
along the discontinuity, where the two sides are at different depths anyway. Loops are taken
after pinch splitting (:func:`stages.interpolate.bridge.split_pinches`), as the closed surface
sees them; a removal that would still split a piece (through a pinch) is undone and the hole
kept.
"""
from __future__ import annotations

from collections import deque

import numpy as np

from stages.common.keysets import member, unique_inverse, unique_keys

from .quality import component_labels


def fill_small_holes(mask: np.ndarray, max_pixels: int) -> tuple[np.ndarray, int]:
    """Fill the 4-connected background pieces of ``mask`` that touch no image border and have
    at most ``max_pixels`` pixels.

    Parameters
    ----------
    mask : (H, W) bool
    max_pixels : int    0 fills nothing

    Returns
    -------
    (H, W) bool, a new array; the number of pixels filled
    """
    from scipy import ndimage

    mask = np.asarray(mask, bool)
    if mask.ndim != 2:
        raise ValueError(f"mask must be (H, W) bool, got {mask.shape}")
    if max_pixels <= 0:
        return mask.copy(), 0
    lab, n = ndimage.label(~mask)
    if n == 0:
        return mask.copy(), 0
    size = np.bincount(lab.ravel(), minlength=n + 1)
    border = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    small = size <= max_pixels
    small[0] = False
    small[border] = False
    fill = small[lab]
    return mask | fill, int(fill.sum())


def boundary_loops(Tc: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boundary loops of an edge-manifold, consistently wound triangle set, and which are holes.

    Parameters
    ----------
    Tc : (m, 3) int    triangles over vertices 0..n-1, each vertex on at most one boundary loop
                       (as after :func:`stages.interpolate.bridge.split_pinches`)
    n : int

    Returns
    -------
    loop : (n,) int64     loop of each vertex, -1 for interior (and unused) vertices
    is_hole : (k,) bool   per loop: True unless it is the outer loop of its piece (the loop of
                          the piece's lowest-numbered boundary vertex: with vertices numbered as
                          pixels, v * W + u, its topmost-leftmost one, which lies outside)
    piece : (n,) int64    the piece (edge-connected component) of each vertex
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    Tc = np.asarray(Tc, np.int64)
    src, dst = Tc.ravel(), Tc[:, [1, 2, 0]].ravel()
    key = src * n + dst
    bnd = ~member(dst * n + src, key)
    bs, bd = src[bnd], dst[bnd]
    g = coo_matrix((np.ones(len(bs)), (bs, bd)), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    on = np.zeros(n, bool)
    on[bs] = True
    on[bd] = True
    loop = np.full(n, -1, np.int64)
    ids, inv = unique_inverse(lab[on])
    loop[on] = inv
    _, piece = component_labels(Tc, n)
    k = len(ids)
    is_hole = np.ones(k, bool)
    verts = np.nonzero(on)[0]                         # ascending
    first = {}
    for v in verts:
        first.setdefault(int(piece[v]), int(v))
    for v in first.values():
        is_hole[loop[v]] = False
    return loop, is_hole, piece.astype(np.int64)


def _shortest_chain(Tc: np.ndarray, torn: np.ndarray, loop: np.ndarray, hole: int) -> list[int] | None:
    """Shortest chain of torn triangles (edge-adjacent) from one touching loop ``hole`` to the
    first touching another loop; None when there is none."""
    cand = np.nonzero(torn)[0]
    if len(cand) == 0:
        return None
    lt = loop[Tc[cand]]                                            # (c, 3)
    starts = cand[(lt == hole).any(axis=1)]
    if len(starts) == 0:
        return None
    ends = set(cand[((lt >= 0) & (lt != hole)).any(axis=1)].tolist())
    edges: dict = {}
    for f in cand.tolist():
        a, b, c = (int(x) for x in Tc[f])
        for p, q in ((a, b), (b, c), (c, a)):
            edges.setdefault((min(p, q), max(p, q)), []).append(f)
    nbr: dict = {}
    for fs in edges.values():
        if len(fs) == 2:
            nbr.setdefault(fs[0], []).append(fs[1])
            nbr.setdefault(fs[1], []).append(fs[0])
    prev = {int(f): -1 for f in starts}
    queue = deque(int(f) for f in starts)
    while queue:
        f = queue.popleft()
        if f in ends:
            chain = [f]
            while prev[chain[-1]] >= 0:
                chain.append(prev[chain[-1]])
            return chain
        for g in nbr.get(f, ()):
            if g not in prev:
                prev[g] = f
                queue.append(g)
    return None


def cut_false_handles(T: np.ndarray, torn: np.ndarray, max_cuts: int = 64, widen: bool = True):
    """Remove, for each hole of ``T`` reachable through torn triangles, the shortest chain of
    them that joins it to another boundary loop (module docstring).

    Parameters
    ----------
    T : (m, 3) int        grid triangles (flat pixel indices), consistently wound
    torn : (m,) bool      triangles missing on the front or the back of holed.ply (a depth
                          discontinuity or a boundary between two regions)
    max_cuts : int        safety bound on the number of chains removed
    widen : bool          also remove the triangles that touch the chain's corners (a cut one
                          triangle wide leaves the two sides on shared, pinch-split pixels,
                          where their long strip columns crossed: 416 faces on p01 seen from
                          the side)

    Returns
    -------
    keep : (m,) bool      the triangles left
    stats : dict          ``holes`` before, ``cut`` (holes removed), ``kept`` (holes left),
                          ``removed_faces``
    split : (Tc, copy_of)  :func:`stages.interpolate.bridge.split_pinches` of ``T[keep]``
                          (computed here anyway; the caller needs it next)
    """
    from .bridge import split_pinches

    T = np.asarray(T, np.int64)
    torn = np.asarray(torn, bool)
    if torn.shape != (len(T),):
        raise ValueError(f"torn must be ({len(T)},) bool like T's rows, got {torn.shape}")
    keep = np.ones(len(T), bool)
    if len(T) == 0:
        return keep, {"holes": 0, "cut": 0, "kept": 0, "removed_faces": 0}, split_pinches(T)

    def state(k):
        Tc, copy_of = split_pinches(T[k])
        loop, is_hole, piece = boundary_loops(Tc, len(copy_of))
        return Tc, copy_of, loop, is_hole, len(unique_keys(piece[Tc[:, 0]]))

    cur = state(keep)
    holes0 = int(cur[3].sum())
    refused: set = set()
    cuts = removed = 0
    while cuts < max_cuts:
        Tc, copy_of, loop, is_hole, npieces = cur
        idx = np.nonzero(keep)[0]
        found = None
        for h in np.nonzero(is_hole)[0]:
            name = int(copy_of[loop == h].min())     # a hole's lowest pixel: stable while others are cut
            if name in refused:
                continue
            chain = _shortest_chain(Tc, torn[idx], loop, int(h))
            if chain is None:
                refused.add(name)
                continue
            found = (name, idx[np.asarray(chain)])
            break
        if found is None:
            break
        name, faces = found
        trial = keep.copy()
        trial[faces] = False
        if widen:
            # and every kept triangle on a corner of the chain: the two sides of the cut then share
            # no vertex, so their strip walls stand a pixel apart, not on one (pinch-split) pixel
            on = np.zeros(int(T.max()) + 1, bool)
            on[T[faces].ravel()] = True
            trial &= ~on[T].any(axis=1)
        nxt = state(trial)
        if nxt[4] > npieces:                          # through a pinch after all: undo
            refused.add(name)
            continue
        removed += int(keep.sum() - trial.sum())
        keep, cur = trial, nxt
        cuts += 1
    left = int(cur[3].sum())
    return keep, {"holes": holes0, "cut": holes0 - left, "kept": left, "removed_faces": removed}, cur[:2]
