"""Procedural loose garments fitted to a posed body, joined with it into one solid.

A garment is a *solid*: a stack of closed cross-section rings, one every ``dz`` metres, each
ring the convex hull of the body's cross-section (only the body parts the garment covers)
widened by a margin, closed at both ends by flat caps. Its union with the body (manifold3d)
is one closed volume whose surface is what a scanner would see: legs inside a skirt are not
kept as separate inner surfaces, the skirt is closed at its hem (DESIGN §6).

::

        z (up)
        ^      top ring pulled inside the body (waistband / neckline)
        |     ______
        |    /      \\      ring k: hull(body slab k) + margin(k), flared towards the hem
        |   /        \\
        |  /__________\\    bottom cap: flat hem, closed
        +-------------> x (the body's left)          the body faces -Y

All functions are pure: arrays in, arrays out. Frame: anny's, metres, +Z up, facing -Y.
"""

from __future__ import annotations

import numpy as np

# Number of vertices per ring.
N_THETA = 96


def _hull_radius(P: np.ndarray, c: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Radius, seen from ``c``, of the convex hull of 2-D points ``P`` in the directions ``theta``.

    P : (k, 2) float64, c : (2,) float64 (inside the hull), theta : (t,) float64 -> (t,) float64.
    """
    from scipy.spatial import ConvexHull

    Q = P - c
    if len(Q) < 3:
        return np.full(len(theta), max(float(np.linalg.norm(Q, axis=1).max(initial=0.0)), 1e-3))
    try:
        hull = ConvexHull(Q)
    except Exception:  # degenerate (collinear) slab
        return np.full(len(theta), max(float(np.linalg.norm(Q, axis=1).max()), 1e-3))
    # Each hull facet: n . x = off with n unit outward; the ray d(theta) hits it at off / (n . d).
    nrm = hull.equations[:, :2]
    off = -hull.equations[:, 2]
    d = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    nd = d @ nrm.T                                   # (t, facets)
    with np.errstate(divide="ignore"):
        t = np.where(nd > 1e-9, off[None, :] / nd, np.inf)
    return np.maximum(t.min(axis=1), 1e-3)


def _smooth_circular(r: np.ndarray, width: int) -> np.ndarray:
    """Moving average of each row of ``r`` (levels, theta) over a circular window of 2*width+1."""
    if width <= 0:
        return r
    acc = np.zeros_like(r)
    for s in range(-width, width + 1):
        acc += np.roll(r, s, axis=1)
    return acc / (2 * width + 1)


def _smooth_levels(a: np.ndarray, width: int) -> np.ndarray:
    """Moving average along axis 0 (clamped at the ends)."""
    if width <= 0 or len(a) < 3:
        return a
    pad = np.concatenate([np.repeat(a[:1], width, 0), a, np.repeat(a[-1:], width, 0)])
    acc = np.zeros_like(a)
    for s in range(2 * width + 1):
        acc += pad[s:s + len(a)]
    return acc / (2 * width + 1)


def ring_profile(V: np.ndarray, z_top: float, z_bottom: float, dz: float = 0.01,
                 slab: float = 0.012, centers_xy: np.ndarray | None = None,
                 n_theta: int = N_THETA) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hull radii of the cross-sections of the points ``V`` between ``z_top`` and ``z_bottom``.

    Parameters
    ----------
    V : (n, 3) float64 -- the body vertices the garment covers (other parts removed).
    z_top, z_bottom : float -- the garment's extent, z_top > z_bottom.
    dz : float -- spacing of the rings.
    slab : float -- half thickness of the slab of points that defines each ring.
    centers_xy : (levels, 2) float64 or None -- ring centres; the smoothed slab centroids if None.

    Returns
    -------
    z : (levels,) float64, top to bottom
    c : (levels, 2) float64, ring centres
    r : (levels, n_theta) float64, radii of the hulls (no margin yet); rows of an empty slab
        copy their neighbour.
    """
    n = max(int(np.ceil((z_top - z_bottom) / dz)) + 1, 2)
    z = np.linspace(z_top, z_bottom, n)
    theta = np.linspace(0.0, 2 * np.pi, n_theta, endpoint=False)
    slabs = [V[np.abs(V[:, 2] - zi) <= slab, :2] for zi in z]
    have = np.array([len(s) >= 3 for s in slabs])
    if not have.any():
        raise ValueError(f"no body points between z={z_bottom:.3f} and z={z_top:.3f}")
    if centers_xy is None:
        cen = np.array([(s.min(0) + s.max(0)) / 2 if len(s) >= 3 else (np.nan, np.nan) for s in slabs])
        idx = np.arange(n)
        for k in range(2):
            cen[:, k] = np.interp(idx, idx[have], cen[have, k])
        cen = _smooth_levels(cen, 3)
    else:
        cen = np.asarray(centers_xy, dtype=float)
    r = np.zeros((n, n_theta))
    for i, s in enumerate(slabs):
        if len(s) >= 3:
            ri = _hull_radius(s, cen[i], theta)
            # A centre outside a thin slab's hull sees rays that miss it: clamp to the slab's extent.
            ri = np.minimum(ri, np.linalg.norm(s - cen[i], axis=1).max())
            r[i] = ri
    idx = np.arange(n)
    for j in range(n_theta):
        r[~have, j] = np.interp(idx[~have], idx[have], r[have, j])
    return z, cen, r


def rings_to_solid(z: np.ndarray, c: np.ndarray, r: np.ndarray,
                   x_range: tuple[float, float] = (-np.inf, np.inf)) -> tuple[np.ndarray, np.ndarray]:
    """Close a stack of star-shaped rings into a watertight solid (outward normals).

    z : (L,) top to bottom, c : (L, 2), r : (L, T); ``x_range`` clips the rings' x (keeps a
    trouser leg on its side of the body). Returns V (L*T + 2, 3) float64, F (k, 3) int64.
    """
    L, T = r.shape
    theta = np.linspace(0.0, 2 * np.pi, T, endpoint=False)
    X = np.clip(c[:, None, 0] + r * np.cos(theta)[None, :], *x_range)
    Y = c[:, None, 1] + r * np.sin(theta)[None, :]
    Z = np.repeat(z[:, None], T, axis=1)
    V = np.stack([X, Y, Z], axis=-1).reshape(-1, 3)
    V = np.vstack([V, [[c[0, 0], c[0, 1], z[0]], [c[-1, 0], c[-1, 1], z[-1]]]])
    top, bot = L * T, L * T + 1
    F = []
    j = np.arange(T)
    jn = (j + 1) % T
    for i in range(L - 1):
        a, b = i * T + j, i * T + jn           # ring i (upper)
        a2, b2 = (i + 1) * T + j, (i + 1) * T + jn
        # theta grows counter-clockwise seen from +Z; ring i is above ring i+1.
        F.append(np.stack([a, a2, b2], 1))
        F.append(np.stack([a, b2, b], 1))
    F.append(np.stack([np.full(T, top), j, jn], 1))                         # top cap, normal +Z
    F.append(np.stack([np.full(T, bot), (L - 1) * T + jn, (L - 1) * T + j], 1))  # bottom cap, -Z
    return V, np.vstack(F).astype(np.int64)


def fitted_solid(V: np.ndarray, z_top: float, z_bottom: float, margin: np.ndarray | float,
                 flare: float = 0.0, monotone_below: float | None = None, hang: bool = True,
                 tuck: float = 0.85, dz: float = 0.01, smooth: int = 3,
                 x_range: tuple[float, float] = (-np.inf, np.inf)) -> tuple[np.ndarray, np.ndarray]:
    """A loose garment solid around the points ``V`` between two heights.

    Parameters
    ----------
    V : (n, 3) float64 -- body vertices the garment covers.
    z_top, z_bottom : float -- top (pulled inside the body by ``tuck``) and hem heights.
    margin : float or (L,) float -- clearance added to the hull radius at each ring (metres).
    flare : float -- extra radius at the hem, growing quadratically from the top (metres).
    monotone_below : float or None -- below this height the radius never shrinks going down
        (a skirt or dress drapes over the legs instead of following them).
    hang : bool -- with ``monotone_below``, also keep the ring centres fixed below that height
        (a skirt hangs straight down; trouser legs follow the leg instead).
    tuck : float -- the top ring's radius as a fraction of the body hull (< 1: inside the body).
    smooth : int -- half width (rings) of the smoothing along the height.
    x_range : (lo, hi) -- clip the garment's x to this range.

    Returns
    -------
    V : (m, 3) float64, F : (k, 3) int64 -- a closed, outward-oriented solid.
    """
    z, c, r = ring_profile(V, z_top, z_bottom, dz=dz)
    L = len(z)
    s = (z_top - z) / max(z_top - z_bottom, 1e-9)           # 0 at the top, 1 at the hem
    if monotone_below is not None and (z <= monotone_below).any():
        i0 = int(np.argmax(z <= monotone_below))
        if hang:
            c[i0:] = c[i0]                                   # the skirt hangs straight down
            z, c, r = ring_profile(V, z_top, z_bottom, dz=dz, centers_xy=c)
        r[i0:] = np.maximum.accumulate(r[i0:], axis=0)       # and never shrinks going down
    m = np.broadcast_to(np.asarray(margin, dtype=float), (L,)).copy()
    r_fit = r + m[:, None] + flare * s[:, None] ** 2
    r_s = _smooth_circular(_smooth_levels(r_fit, smooth), 3)
    r_out = np.maximum(r_s, r + 0.6 * m[:, None])           # keep clearance after smoothing
    r_out = np.maximum(_smooth_levels(r_out, smooth), r + 0.3 * m[:, None])
    r_out[0] = tuck * r[0]                                  # the top goes inside the body
    return rings_to_solid(z, c, r_out, x_range)


def union(meshes: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boolean union of closed meshes with manifold3d.

    meshes : list of (V (n, 3) float, F (m, 3) int).
    Returns V (p, 3) float64, F (q, 3) int64 and source (q,) int64: the input each face comes from.
    """
    import manifold3d as m3d

    # manifold3d < 4 returns a Manifold whose status() names the problem; 4.0 raises
    # ManifoldError from the constructor instead. Both become the same ValueError.
    raised = (m3d.ManifoldError,) if hasattr(m3d, "ManifoldError") else ()
    solids = []
    for i, (V, F) in enumerate(meshes):
        mesh = m3d.Mesh(vert_properties=np.ascontiguousarray(V, dtype=np.float32),
                        tri_verts=np.ascontiguousarray(F, dtype=np.uint32))
        try:
            s = m3d.Manifold(mesh).as_original()
        except raised as e:
            raise ValueError(f"mesh {i} of the union is not a manifold solid: {e}") from e
        if s.status() != m3d.Error.NoError:
            raise ValueError(f"mesh {i} of the union is not a manifold solid: {s.status()}")
        solids.append(s)
    out = m3d.Manifold.batch_boolean(solids, m3d.OpType.Add)
    mesh = out.to_mesh()
    Vo = np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3]
    Fo = np.asarray(mesh.tri_verts, dtype=np.int64)
    # Which input each output triangle comes from (manifold3d keeps the provenance per run).
    ids = {s.original_id(): i for i, s in enumerate(solids)}
    source = np.zeros(len(Fo), dtype=np.int64)
    run = np.asarray(mesh.run_index, dtype=np.int64) // 3
    for k, oid in enumerate(np.asarray(mesh.run_original_id)):
        source[run[k]:run[k + 1]] = ids.get(int(oid), 0)
    return Vo, Fo, source
