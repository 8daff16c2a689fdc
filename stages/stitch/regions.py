"""Regions of a depth map: the pieces that depth discontinuities cut off (each has its own free
offset after normal integration, paper eq. 3).

A discontinuity is not always one large step between two pixels. Where one surface occludes
another (a skirt's hem over the legs, a shirt over trousers, a chin over the neck) the normals
turn away from the camera over a pixel or two before the occluded surface starts, and BiNI
follows them: the step is smeared over a few steep pixel steps, each under the jump rule's
threshold, and its total is underestimated (on p05_walk_skirt 40 mm where the scan has 162 mm).
Cutting one edge per crossing line does not separate the two sides (the cut wanders by a row
from one column to the next and the pieces leak into each other), so the steep pixels are
taken out as a whole::

    steep     = pixels with an edge steeper than ``slope`` (pixels of depth per pixel, along any
                of the grid's four edge directions), or an edge of an ordinary jump
    cores     = connected components of the other pixels (8-neighbours); smaller ones than
                ``min_pixels`` are treated as steep
    regions   = the cores grown back over the steep pixels, each steep pixel joining the
                neighbour it meets across its gentlest edge (rounds until all are taken)

       z  skirt core    steep band   legs core
          ------------.
                       \\                            a hem: the band joins the side its gentlest
                        \\                           edge leads to; the legs become a region
                         `------------------        of their own

At the silhouette the rim is steep too; its pixels join their own interior, so the rims close
the cut around the occluded piece (the legs' sides). A steep band that is no discontinuity (the
top of a foot) also splits: the offset fit then has the prior, the silhouette and the region
contacts to tell that the two pieces still meet. Triangles whose corners lie in different
regions are what the stitch drops (interpolate puts them back as torn triangles).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# line directions (dv, du) of the grid's edges: right, down, down-right, down-left
DIRECTIONS = ((0, 1), (1, 0), (1, 1), (1, -1))


@dataclass(frozen=True)
class Regions:
    """The result of :func:`depth_regions`.

    Attributes
    ----------
    labels : (H, W) int64        region of each valid pixel (0..n-1, largest first), -1 elsewhere
    sizes : (n,) int64           pixels per region
    steep : (H, W) bool          the steep pixels (grown over)
    """

    labels: np.ndarray
    sizes: np.ndarray
    steep: np.ndarray


def _shift(a: np.ndarray, dv: int, du: int, fill) -> np.ndarray:
    """``out[v, u] = a[v + dv, u + du]`` (``fill`` outside)."""
    H, W = a.shape
    out = np.full_like(a, fill)
    vs, ve = max(0, -dv), min(H, H - dv)
    us, ue = max(0, -du), min(W, W - du)
    if vs < ve and us < ue:
        out[vs:ve, us:ue] = a[vs + dv:ve + dv, us + du:ue + du]
    return out


def grid_edges(height: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every edge of the 8-neighbour grid between two finite pixels of ``height``.

    Returns
    -------
    p, q : (e,) int64     flat pixel indices of the two ends
    slope : (e,) float64  |z_q - z_p| per pixel of length (diagonals are sqrt(2) long)
    """
    z = np.asarray(height, np.float64)
    ok = np.isfinite(z)
    H, W = z.shape
    idx = np.arange(H * W).reshape(H, W)
    zz = np.where(ok, z, 0.0)
    P, Q, D = [], [], []
    for dv, du in DIRECTIONS:
        valid = ok & _shift(ok, dv, du, False)
        P.append(idx[valid])
        Q.append(_shift(idx, dv, du, -1)[valid])
        D.append(np.abs(_shift(zz, dv, du, 0.0) - zz)[valid] / np.hypot(dv, du))
    return np.concatenate(P), np.concatenate(Q), np.concatenate(D)


def _components(n: int, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    g = coo_matrix((np.ones(len(p)), (p, q)), shape=(n, n))
    return connected_components(g, directed=False)[1]


def depth_regions(height: np.ndarray, pixel: float, jump: float = 10.0, slope: float = 2.0,
                  min_pixels: int = 50) -> Regions:
    """Regions of a depth map cut off by (smeared) discontinuities (module docstring).

    Parameters
    ----------
    height : (H, W) float    camera-frame z, NaN outside the mask
    pixel : float            pixel footprint in the units of ``height``
    jump : float             the ordinary jump rule's step, in pixels (its edges are steep too)
    slope : float            an edge steeper than this many pixels of depth per pixel is steep
    min_pixels : int         cores with fewer pixels are grown over like steep pixels

    Returns
    -------
    Regions
    """
    z = np.asarray(height)
    if z.ndim != 2 or not np.issubdtype(z.dtype, np.floating):
        raise ValueError(f"height must be (H, W) float, got {z.shape} {z.dtype}")
    if not pixel > 0 or not jump > 0 or not slope > 0:
        raise ValueError(f"pixel, jump and slope must be > 0, got {pixel}, {jump} and {slope}")
    H, W = z.shape
    n = H * W
    ok = np.isfinite(z).ravel()
    p, q, d = grid_edges(z)
    d = d / pixel
    steep = np.zeros(n, bool)
    hot = d > min(slope, jump)
    steep[p[hot]] = True
    steep[q[hot]] = True
    calm = ~steep[p] & ~steep[q]
    lab = _components(n, p[calm], q[calm])
    lab = np.where(ok & ~steep, lab, -1)
    size = np.bincount(lab[lab >= 0], minlength=n)
    lab = np.where((lab >= 0) & (size[np.maximum(lab, 0)] >= min_pixels), lab, -1)
    if not (lab >= 0).any():                       # nothing calm enough: one region per piece
        lab = np.where(ok, _components(n, p, q), -1)
    # grow the cores over the rest: each round, every pixel next to a labelled one takes the
    # label across its gentlest such edge
    order = np.argsort(d, kind="stable")
    p, q = p[order], q[order]
    todo = ok & (lab < 0)
    while todo.any():
        a = todo[p] & (lab[q] >= 0)
        b = todo[q] & (lab[p] >= 0)
        if not (a.any() or b.any()):
            break
        rank = np.concatenate([np.nonzero(a)[0], np.nonzero(b)[0]])
        tgt = np.concatenate([p[a], q[b]])
        src = np.concatenate([q[a], p[b]])
        o = np.argsort(rank, kind="stable")
        tgt_u, first = np.unique(tgt[o], return_index=True)
        lab[tgt_u] = lab[src[o][first]]
        todo[tgt_u] = False
    if todo.any():                                 # pieces no core reaches: regions of their own
        both = todo[p] & todo[q]
        lab[todo] = lab.max() + 1 + _components(n, p[both], q[both])[todo]
    ids, inv, cnt = np.unique(lab[ok], return_inverse=True, return_counts=True)
    rank = np.empty(len(ids), np.int64)
    rank[np.argsort(-cnt, kind="stable")] = np.arange(len(ids))
    out = np.full(n, -1, np.int64)
    out[ok] = rank[inv]
    return Regions(labels=out.reshape(H, W), sizes=np.sort(cnt)[::-1].astype(np.int64),
                   steep=(steep & ok).reshape(H, W))
