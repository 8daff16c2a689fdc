"""Synthetic inputs for tests and the benchmark, shaped like the output of ``interpolate``.

Two generators, both returning a closed 2-manifold whose side band was cut away and refilled
by evenly spaced rows of linearly interpolated points (the set p), as the paper's §3.3 and the
``interpolate`` stage do:

``band_sphere``  a UV sphere about the camera axis z; the rings with |z| < h are removed and
                 each longitude is bridged from the ring z = +h to the ring z = -h::

                        front cap (z >= h)
                     ------o------o------      ring z = +h (anchor)
                           |      |            rows of p, straight in 3-D (the sphere bulges out)
                     ------o------o------      ring z = -h (anchor)
                        back cap (z <= -h)

``person_like``  front and back depth maps (orthographic, pixel grid) of a union of ellipsoids
                 shaped like a standing person, the mask eroded by a few pixels as depth
                 integration leaves it; each boundary pixel's front vertex is bridged to its
                 back vertex by the same number of rows (count from the largest gap).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SyntheticCase:
    """A synthetic ``interpolate`` output.

    Attributes
    ----------
    V : (n, 3) float64, F : (m, 3) int64      the closed interpolated mesh
    interpolated : (n,) bool                   the set p
    holed_V, holed_F                           front + back surfaces only (the ``stitch`` output)
    """

    V: np.ndarray
    F: np.ndarray
    interpolated: np.ndarray
    holed_V: np.ndarray
    holed_F: np.ndarray


def _holed(V, F, p):
    keep = ~p
    fk = F[keep[F].all(axis=1)]
    remap = -np.ones(len(V), np.int64)
    remap[keep] = np.arange(keep.sum())
    return V[keep], remap[fk]


def band_sphere(n_lon: int = 64, n_lat: int = 32, h: float = 0.4, rows: int | None = None) -> SyntheticCase:
    """Unit UV sphere about z with the band |z| < h cut and linearly refilled (see module doc)."""
    th = np.linspace(0.0, np.pi, n_lat + 1)[1:-1]          # polar angles of the rings, pole +z
    phi = np.linspace(0.0, 2 * np.pi, n_lon, endpoint=False)
    front = th[np.cos(th) >= h]
    back = th[np.cos(th) <= -h]
    ring = lambda t: np.stack([np.sin(t) * np.cos(phi), np.sin(t) * np.sin(phi), np.full_like(phi, np.cos(t))], 1)
    a, b = ring(front[-1]), ring(back[0])
    if rows is None:
        step = np.sin(th[0]) * 0 + np.pi / n_lat
        rows = max(1, int(round(np.linalg.norm(a[0] - b[0]) / step)) - 1)
    rings = [ring(t) for t in front]
    flags = [False] * len(front)
    for r in range(1, rows + 1):
        s = r / (rows + 1)
        rings.append((1 - s) * a + s * b)
        flags.append(True)
    rings += [ring(t) for t in back]
    flags += [False] * len(back)
    R = len(rings)
    V = np.concatenate([[[0, 0, 1.0]]] + rings + [[[0, 0, -1.0]]])
    p = np.concatenate([[False]] + [np.full(n_lon, f) for f in flags] + [[False]])
    idx = lambda i, j: 1 + i * n_lon + (j % n_lon)
    F = []
    j = np.arange(n_lon)
    F.append(np.stack([np.zeros(n_lon, np.int64), idx(0, j), idx(0, j + 1)], 1))
    for i in range(R - 1):
        F.append(np.stack([idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)], 1))
        F.append(np.stack([idx(i, j), idx(i + 1, j + 1), idx(i, j + 1)], 1))
    last = len(V) - 1
    F.append(np.stack([np.full(n_lon, last), idx(R - 1, j + 1), idx(R - 1, j)], 1))
    F = np.concatenate(F).astype(np.int64)
    hv, hf = _holed(V, F, p)
    return SyntheticCase(V, F, p, hv, hf)


# ellipsoids (centre, semi-axes) of a standing person in metres, camera frame (y up, z to viewer)
_PERSON = [
    ((0.0, 1.62, 0.0), (0.085, 0.11, 0.10)),    # head
    ((0.0, 1.47, 0.0), (0.05, 0.06, 0.05)),     # neck
    ((0.0, 1.20, 0.0), (0.19, 0.26, 0.12)),     # chest / belly
    ((0.0, 0.92, 0.0), (0.17, 0.14, 0.11)),     # hips
    ((-0.09, 0.50, 0.0), (0.075, 0.40, 0.08)),  # legs
    ((0.09, 0.50, 0.0), (0.075, 0.40, 0.08)),
    ((0.0, 1.38, 0.0), (0.33, 0.07, 0.08)),     # shoulders
    ((-0.30, 1.12, 0.0), (0.05, 0.30, 0.05)),   # arms, hanging apart from the torso
    ((0.30, 1.12, 0.0), (0.05, 0.30, 0.05)),
]


def _ellipsoid_depths(X, Y):
    zf = np.full(X.shape, -np.inf)
    zb = np.full(X.shape, np.inf)
    for (cx, cy, cz), (a, b, c) in _PERSON:
        q = 1.0 - ((X - cx) / a) ** 2 - ((Y - cy) / b) ** 2
        ok = q > 0
        t = c * np.sqrt(np.where(ok, q, 0.0))
        zf = np.where(ok, np.maximum(zf, cz + t), zf)
        zb = np.where(ok, np.minimum(zb, cz - t), zb)
    return zf, zb


def person_like(size: int = 512, erode: int = 3, ratio: float = 3.0, wrinkles: float = 0.003,
                seed: int = 0) -> SyntheticCase:
    """A person-like closed mesh built like the pipeline builds it (see module doc).

    Parameters
    ----------
    size : image side in pixels (the person spans ~90 % of the height)
    erode : mask erosion in pixels (the hole at the silhouette)
    ratio : row spacing of the fill relative to the pixel size
    wrinkles : amplitude in metres of a cloth-like ripple added to both depth maps
    """
    import cv2

    px = 1.85 / size
    u = (np.arange(size) + 0.5) * px - 0.925
    v = 1.85 - (np.arange(size) + 0.5) * px
    X, Y = np.meshgrid(u, v)
    zf, zb = _ellipsoid_depths(X, Y)
    mask = np.isfinite(zf) & (zf - zb > 1e-4)
    mask = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=erode) > 0
    rng = np.random.default_rng(seed)
    ph = rng.uniform(0, 2 * np.pi, 4)
    rip = wrinkles * (np.sin(X * 90 + ph[0]) * np.sin(Y * 70 + ph[1]) + 0.5 * np.sin(X * 40 + Y * 160 + ph[2]))
    # a vertex per mask pixel; quads whose 4 corners are in; drop pixels that would pinch
    for _ in range(20):
        q = mask[:-1, :-1] & mask[1:, :-1] & mask[:-1, 1:] & mask[1:, 1:]
        used = np.zeros_like(mask)
        used[:-1, :-1] |= q; used[1:, :-1] |= q; used[:-1, 1:] |= q; used[1:, 1:] |= q
        # a diagonal-only contact of two quads makes a non-manifold vertex
        qp = np.pad(q, 1)
        pinch = (qp[:-1, :-1] & qp[1:, 1:] & ~qp[:-1, 1:] & ~qp[1:, :-1]) | \
                (qp[:-1, 1:] & qp[1:, :-1] & ~qp[:-1, :-1] & ~qp[1:, 1:])
        new = used & ~pinch
        if np.array_equal(new, mask):
            break
        mask = new
    idx = -np.ones(mask.shape, np.int64)
    n = int(mask.sum())
    idx[mask] = np.arange(n)
    a, b, c, d = idx[:-1, :-1][q], idx[1:, :-1][q], idx[:-1, 1:][q], idx[1:, 1:][q]
    # camera frame: x right, y up, z to viewer; row v grows downwards, so (a, b, d) is CCW seen from +z
    Ff = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    Pf = np.stack([X[mask], Y[mask], (zf + rip)[mask]], 1)
    Pb = np.stack([X[mask], Y[mask], (zb - rip)[mask]], 1)
    Fb = Ff[:, ::-1] + n
    # boundary edges of the front grid, oriented as in Ff
    E = np.concatenate([Ff[:, [0, 1]], Ff[:, [1, 2]], Ff[:, [2, 0]]])
    key = E[:, 0] * n + E[:, 1]
    bnd = E[~np.isin(E[:, 1] * n + E[:, 0], key)]
    bv = np.unique(bnd)
    gap = Pf[bv, 2] - Pb[bv, 2]
    rows = max(1, int(np.ceil(gap.max() / (ratio * px))) - 1)
    col = -np.ones(n, np.int64)
    col[bv] = np.arange(len(bv))
    s = np.arange(1, rows + 1) / (rows + 1)
    Pm = (1 - s)[None, :, None] * Pf[bv][:, None, :] + s[None, :, None] * Pb[bv][:, None, :]
    Pm = Pm.reshape(-1, 3)
    base = 2 * n
    # chain for each boundary vertex: front, rows..., back
    def chain(vtx, r):                              # r = 0 front, rows + 1 back
        if r == 0:
            return vtx
        if r == rows + 1:
            return vtx + n
        return base + col[vtx] * rows + (r - 1)
    Fs = []
    for r in range(rows + 1):
        i0, j0 = chain(bnd[:, 0], r), chain(bnd[:, 1], r)
        i1, j1 = chain(bnd[:, 0], r + 1), chain(bnd[:, 1], r + 1)
        # front edge (i -> j) is on the boundary with the face on its left; the strip face is on
        # the other side: (j, i, i1) and (j, i1, j1)
        Fs += [np.stack([j0, i0, i1], 1), np.stack([j0, i1, j1], 1)]
    V = np.concatenate([Pf, Pb, Pm])
    F = np.concatenate([Ff, Fb] + Fs).astype(np.int64)
    p = np.zeros(len(V), bool)
    p[base:] = True
    return SyntheticCase(V, F, p, np.concatenate([Pf, Pb]), np.concatenate([Ff, Fb]))
