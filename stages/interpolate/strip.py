"""The side strip: one column of points per boundary pixel, zipped into triangles (paper §3.3, Fig. 6a).

Each boundary vertex c of the silhouette triangulation has a front point F_c and a back point
B_c on one camera ray. Its column runs from F_c to B_c through ``n_c`` interior points. Unlike
the paper's linear rows, the column bulges outwards, because the silhouette rim (where the
surface turns away from the camera) lies outside the centre of a contour pixel: a pixel is in
the mask when its centre ray hits the body, so the rim is 0 to max(|n_x|, |n_y|) pixels further
out along the outward contour normal n. Near a smooth rim of curvature radius R the surface is
a circle, x = d - z^2 / (2 R) to first order, so the column is the parabola through F, the rim
and B (t in [0, 1] along the column)::

          F_c  t = 0                         P(t) = F + t (B - F) + 4 b t (1 - t) n
           |'.                               b = min(rim * max(|n_x|, |n_y|) * pixel, |B - F| s / 4)
    inside |  '.  <- b -> outside            n_c = clip(ceil(ratio * |B - F| / h) - 1, 1, max_rows)
           |  .'                               interior points: rows about h / ratio apart,
           |.'                                 at least one (so that every strip quad bends)
          B_c  t = 1

Two more caps keep the bulge in the free space: 0.4 times the distance to the nearest other
boundary point ahead of the column (within 60 degrees of n: the other side of a one-pixel gap
between the legs, or the other copy of a pinch pixel), and ``|B - F| s / 4`` (s: the smallest
sine between the column and the boundary edges it joins), which matters only where the gap is
below a pixel or two: a quad between two short columns on a steep stretch of the contour is a
thin, slanted sliver, which a larger bend would twist through itself.

The number of points follows each column's own gap (the paper uses one count for every column,
set by the widest gap). Two neighbouring columns A (n_a points) and B (n_b) are joined by a
zipper: walking down both, the next triangle advances the column whose next point comes first
in t, with A first on ties, so equal counts give the regular grid (A_k, A_k+1, B_k) and
(A_k+1, B_k+1, B_k)::

    A_0 ---- B_0         boundary edge a -> b as in the front triangles (interior on the left
     | \\  .   |          seen from +z), so these triangles face outwards
    A_1 ---- B_1
     |   \\    |
    A_2 ---- B_2

Every strip quad thus bends out of its vertical plane: exactly coplanar neighbours are where
triangle-triangle intersection tests (pymeshlab's included) are least reliable.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.common.keysets import unique_keys


@dataclass(frozen=True)
class Strip:
    """The strip of :func:`build_strip`.

    Attributes
    ----------
    V : (s, 3) float64           interior column points, column after column (front to back)
    F : (f, 3) int64             strip triangles over the caller's vertex ids (front copy ids,
                                 back copy ids = ``back_offset + copy``, interior = ``base + i``)
    column : (s,) int64          the boundary copy each interior point belongs to
    rows : (b,) int64            interior points of each boundary copy's column
    bulge : (b,) float64         outward bulge b of each column, in the units of the points
    normal : (b, 2) float64      outward unit contour normal (camera-frame x, y) of each column
    """

    V: np.ndarray
    F: np.ndarray
    column: np.ndarray
    rows: np.ndarray
    bulge: np.ndarray
    normal: np.ndarray


def outward_normals(P: np.ndarray, bs: np.ndarray, bd: np.ndarray, copies: np.ndarray) -> np.ndarray:
    """Outward unit normals (x, y) of a triangulation's boundary at its boundary vertices.

    Parameters
    ----------
    P : (n, 3) float      vertex positions (x, y used)
    bs, bd : (e,) int     directed boundary edges bs -> bd, interior on the left seen from +z
                          (counter-clockwise triangles), each boundary vertex once in each array
    copies : (b,) int     the boundary vertices wanted

    Returns
    -------
    (b, 2) float64: the right-hand perpendicular of the mean of the incoming and outgoing edge
    directions; at a spike (the two edges opposite) the incoming direction itself.
    """
    P = np.asarray(P, np.float64)
    n = len(P)
    t_out = np.zeros((n, 2))
    t_in = np.zeros((n, 2))
    d = P[bd, :2] - P[bs, :2]
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    t_out[bs] = d
    t_in[bd] = d
    t = t_in[copies] + t_out[copies]
    out = np.stack([t[:, 1], -t[:, 0]], axis=1)
    nn = np.linalg.norm(out, axis=1)
    spike = nn < 1e-6
    out[spike] = t_in[copies][spike]
    nn[spike] = np.linalg.norm(out[spike], axis=1)
    return out / np.maximum(nn, 1e-300)[:, None]


def _free_space(xy: np.ndarray, nrm: np.ndarray, radius: float) -> np.ndarray:
    """(b,) float64: distance from each boundary point to the nearest other one ahead of it,
    within 60 degrees of its outward normal (``radius`` where there is none that close)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(xy)
    d, j = tree.query(xy, k=min(12, len(xy)), distance_upper_bound=radius)
    out = np.full(len(xy), radius)
    for c in range(1, d.shape[1]):
        ok = np.isfinite(d[:, c])
        q = np.where(ok, j[:, c], 0)
        v = xy[q] - xy
        ahead = ok & (np.einsum("ij,ij->i", v, nrm) >= 0.5 * d[:, c])
        out = np.where(ahead, np.minimum(out, d[:, c]), out)
    return out


def _slant(Vf, Vb, bs, bd, loc, b) -> np.ndarray:
    """(b,) float64: per column, the smallest sine between the column and the front or back
    boundary edges it joins (1 for a column square to its edges, 0 for one along them)."""
    out = np.ones(b)
    for a, c in ((bs, bd), (bd, bs)):
        col = Vb[a] - Vf[a]
        col /= np.maximum(np.linalg.norm(col, axis=1, keepdims=True), 1e-300)
        for P in (Vf, Vb):
            e = P[c] - P[a]
            e /= np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-300)
            np.minimum.at(out, loc[a], np.linalg.norm(np.cross(col, e), axis=1))
    return out


def column_rows(length: np.ndarray, h: float, ratio: float, max_rows: int) -> np.ndarray:
    """Interior points per column, ``clip(ceil(ratio * length / h) - 1, 1, max_rows)`` ((b,) int64)."""
    n = np.ceil(ratio * np.asarray(length, np.float64) / h) - 1
    return np.clip(n, 1, max_rows).astype(np.int64)


def zipper(na: np.ndarray, nb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Triangles joining pairs of point columns of ``na + 2`` and ``nb + 2`` points (module docstring).

    Parameters
    ----------
    na, nb : (e,) int    interior points of the first (A) and second (B) column of each pair

    Returns
    -------
    pair : (f,) int64            the pair each triangle belongs to (``na + nb + 2`` per pair)
    ia, ib : (f,) int64          level (0 = front ... n + 1 = back) on A and on B where the
                                 triangle starts
    advance_a : (f,) bool        True: triangle (A_ia, A_ia+1, B_ib); False: (A_ia, B_ib+1, B_ib)
    """
    na = np.asarray(na, np.int64)
    nb = np.asarray(nb, np.int64)
    e = len(na)
    ka, kb = na + 1, nb + 1
    pair = np.concatenate([np.repeat(np.arange(e), ka), np.repeat(np.arange(e), kb)])
    # step j of a column with k steps happens at t = j / k; compare t exactly as integers
    ja = np.concatenate([np.arange(k) + 1 for k in ka]) if e else np.zeros(0, np.int64)
    jb = np.concatenate([np.arange(k) + 1 for k in kb]) if e else np.zeros(0, np.int64)
    j = np.concatenate([ja, jb])
    k = np.concatenate([np.repeat(ka, ka), np.repeat(kb, kb)])
    is_b = np.concatenate([np.zeros(len(ja), bool), np.ones(len(jb), bool)])
    # j / k of equal rationals are equal doubles and distinct ones (k <= a few hundred) differ
    # by far more than rounding, so the float key orders exactly; ties put A first
    order = np.lexsort((is_b, j / k, pair))
    pair, is_b = pair[order], is_b[order]
    start = np.concatenate([[0], np.cumsum(ka + kb)[:-1]])
    ca = np.cumsum(~is_b)                     # A steps up to and including each event
    cb = np.cumsum(is_b)
    ia = ca - (~is_b) - np.concatenate([[0], ca])[start][pair]
    ib = cb - is_b - np.concatenate([[0], cb])[start][pair]
    return pair, ia.astype(np.int64), ib.astype(np.int64), ~is_b


def zipper_reference(na: int, nb: int) -> list[tuple[str, int, int]]:
    """Slow, obviously-correct loop version of :func:`zipper` for one pair: a list of
    ("A" or "B", ia, ib) in the order of the walk."""
    i = j = 0
    out = []
    while i < na + 1 or j < nb + 1:
        # A's next point at (i + 1) / (na + 1), B's at (j + 1) / (nb + 1), compared without division
        if i < na + 1 and (j == nb + 1 or (i + 1) * (nb + 1) <= (j + 1) * (na + 1)):
            out.append(("A", i, j))
            i += 1
        else:
            out.append(("B", i, j))
            j += 1
    return out


def build_strip(Vf: np.ndarray, Vb: np.ndarray, bs: np.ndarray, bd: np.ndarray, pixel: np.ndarray,
                h: float, ratio: float, max_rows: int, rim: float, base: int, back_offset: int) -> Strip:
    """Columns and zipper triangles of the side strip (module docstring).

    Parameters
    ----------
    Vf, Vb : (n, 3) float        front and back points of every vertex copy (camera frame)
    bs, bd : (e,) int            directed boundary edges of the front triangulation over the copies
    pixel : (n,) float           footprint of a pixel at each copy
    h : float                    edge length of the surfaces (row spacing is ``h / ratio``)
    ratio, max_rows : float, int see :func:`column_rows`
    rim : float                  bulge in pixels per unit of max(|n_x|, |n_y|) (0: straight columns)
    base : int                   vertex id of the first interior point
    back_offset : int            vertex id of copy c's back point is ``back_offset + c``

    Returns
    -------
    Strip
    """
    bs = np.asarray(bs, np.int64)
    bd = np.asarray(bd, np.int64)
    copies = unique_keys(bs)
    b = len(copies)
    loc = np.full(len(Vf), -1, np.int64)
    loc[copies] = np.arange(b)
    nrm = outward_normals(Vf, bs, bd, copies)
    F0, B0 = Vf[copies], Vb[copies]
    length = np.linalg.norm(B0 - F0, axis=1)
    rows = column_rows(length, h, ratio, max_rows)
    bulge = np.minimum.reduce([rim * np.abs(nrm).max(axis=1) * np.asarray(pixel, np.float64)[copies],
                               0.25 * length * _slant(Vf, Vb, bs, bd, loc, b),
                               0.4 * _free_space(Vf[copies, :2], nrm, 2.5 * np.asarray(pixel)[copies].max())])
    off = np.concatenate([[0], np.cumsum(rows)])
    col = np.repeat(np.arange(b), rows)
    lev = np.arange(len(col)) - off[col] + 1
    t = (lev / (rows[col] + 1))[:, None]
    n3 = np.concatenate([nrm, np.zeros((b, 1))], axis=1)
    V = F0[col] + t * (B0[col] - F0[col]) + (4.0 * bulge[col])[:, None] * t * (1 - t) * n3[col]

    def vid(c, level):          # c: column (0..b-1), level 0..rows+1
        inner = base + off[c] + level - 1
        return np.where(level == 0, copies[c], np.where(level == rows[c] + 1, back_offset + copies[c], inner))

    ca, cb = loc[bs], loc[bd]
    pair, ia, ib, adv = zipper(rows[ca], rows[cb])
    A, B = ca[pair], cb[pair]
    F = np.where(adv[:, None],
                 np.stack([vid(A, ia), vid(A, ia + 1), vid(B, ib)], axis=1),
                 np.stack([vid(A, ia), vid(B, ib + 1), vid(B, ib)], axis=1))
    return Strip(V=V, F=F.astype(np.int64), column=copies[col], rows=rows, bulge=bulge, normal=nrm)
