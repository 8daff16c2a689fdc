"""Carving the empty space between two limbs out of a completed body (issue 14, side views).

Where a camera ray passes through two limbs (a leg behind a leg seen from the side, an arm held
forward), the front map sees the nearer limb and the back map the farther one; the closed mesh
joins them along the outline with the side strip, a slab filling the space between the limbs.
The body prior knows that space is empty (:func:`stages.common.layers.largest_gap`). Over the
pixels where it is, the stretch of the ray between the nearer limb's exit and the farther
limb's entry, each moved ``margin`` into the gap for the clothing, is a closed slab ``C``
(:func:`gap_slab`); the body leaves as the boolean difference ``mesh - C`` (manifold3d), so
the nearer limb is closed by ``C``'s upper face and the farther one by its lower face::

      front map (near limb) ----------------------------  z_f
                     ......... C: (gap_near - margin) ...
        strip  ->    :  empty between the limbs        :  <- C reaches past the outline and
                     ......... C: (gap_far + margin) ....     cuts the strip there
      back map (far limb)  -----------------------------  z_b

A pixel is carved (:func:`carve_pixels`) where the mesh's own front and back lie within
``cloth`` of the body's first entry and last exit there and the person's outline is as near as
the body's (tight clothing: a skirt over two legs is not two limbs, the space inside it is the
garment's), and ``C`` reaches ``ring`` metres beyond those
pixels, outside the mask and into its outer ``band`` (where the strip is), never into the
mask's inner pixels that are not carved (the torso the arm hangs from), and keeps ``keep_off``
away from them: a torn wall of the mesh runs between such a pixel and a carved one, and a slab
whose side grazes it perforates it into handles. Each gap along the ray
(an arm beside the torso seen from the side has two) is a slab of its own; their union is cut. Parts of ``C`` that cut
nothing out of the mesh's outline leave a closed hollow, which is dropped with every other
shell but the largest.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.camera import Camera


@dataclass(frozen=True)
class Carved:
    """The result of :func:`carve_mesh`: V (n, 3) float64, F (m, 3) int64, source (n,) int64 (the
    input vertex each one is, unmoved; -1 for a vertex of the cut), stats (dict for complete.json)."""

    V: np.ndarray
    F: np.ndarray
    source: np.ndarray
    stats: dict


def carve_pixels(mask: np.ndarray, zf: np.ndarray, zb: np.ndarray, gap_near: np.ndarray, gap_far: np.ndarray,
                 first: np.ndarray, last: np.ndarray, pixel: float, margin: float = 0.015,
                 min_width: float = 0.01, cloth: float = 0.03, tight: float = 0.02, ring: float = 0.064,
                 band: float = 0.048, close: int = 2, keep_off: float = 0.012) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pixels of the slab ``C`` and its heights (orthographic camera-frame z).

    Parameters
    ----------
    mask : (H, W) bool                 the mesh's silhouette
    zf, zb : (H, W) float              the mesh's nearest and farthest surface along each ray
    gap_near, gap_far : (H, W) float   the body's largest gap along each ray (NaN: none)
    first, last : (H, W) float         the body's first entry and last exit (NaN off the body)
    pixel : float                      metres per pixel
    margin : float                     how far into the gap each limb's clothing may reach
    min_width : float                  thinner slabs (after the margins) are not carved
    cloth : float                      the mesh's front (back) may lie at most this far in
                                       front of (behind) the body's for a pixel to be carved
    tight : float                      a carved pixel lies at most this much farther inside the
                                       mask than inside the body's silhouette (tight clothing;
                                       as ``stitch.fit_layered_tight``)
    ring : float                       how far (metres) beyond the carved pixels ``C`` reaches
    band : float                       the mask's outer band (metres) that the ring may enter
    close : int                        morphological closing of the carved pixels (iterations),
                                       so that no sliver of the strip is left between them
    keep_off : float                   distance (metres) kept from the mask's inner pixels that
                                       are not carved: on p01_dress seen from the side, genus
                                       50 at 0, 5 at 0.012, 3 at 0.03 (Chamfer 0.81 / 0.92 / 0.93)

    Returns
    -------
    G : (H, W) bool                    pixels of ``C``
    top, bottom : (H, W) float         its upper and lower heights there (NaN off G)
    """
    from scipy import ndimage as ndi

    from stages.common.layers import tight_pixels

    top = gap_near - margin
    bottom = gap_far + margin
    with np.errstate(invalid="ignore"):
        R = mask & np.isfinite(top) & np.isfinite(bottom) & (top - bottom >= min_width)
        R &= (zf - first <= cloth) & (last - zb <= cloth)
    R &= tight_pixels(mask, np.isfinite(first), pixel, tight)
    R0 = ndi.binary_opening(R, iterations=1)          # single pixels carve nothing useful
    if not R0.any():
        nan = np.full(mask.shape, np.nan)
        return np.zeros(mask.shape, bool), nan, nan.copy()
    R = R0
    if close > 0:                                     # no slivers of the mesh left between carved pixels
        R = ndi.binary_fill_holes(ndi.binary_closing(R0, iterations=close)) & mask | R0
    _, (iv, iu) = ndi.distance_transform_edt(~R0, return_indices=True)
    top, bottom = top[iv, iu], bottom[iv, iu]          # the nearest carved pixel's slab
    dist = ndi.distance_transform_edt(~R) * pixel
    outer = ndi.distance_transform_edt(mask) * pixel <= band
    G = R | ((dist <= ring) & (~mask | outer))
    if keep_off > 0:        # away from the mask's inner pixels it does not carve (a tear wall there)
        inner = mask & ~G & ~outer
        G &= ndi.distance_transform_edt(~inner) * pixel > keep_off
    return G, np.where(G, top, np.nan), np.where(G, bottom, np.nan)


def gap_slab(G: np.ndarray, top: np.ndarray, bottom: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """The closed slab over the pixels ``G`` (orthographic camera frame): an upper and a lower
    sheet on the pixel centres (two triangles per 2 x 2 block of pixels of G) joined by a wall
    along their boundary. Outward normals: up (+z) on top, down below, out of the walls.

    Returns V (n, 3) float64, F (m, 3) int64 (empty when G holds no 2 x 2 block).
    """
    H, W = G.shape
    q = G[:-1, :-1] & G[1:, :-1] & G[:-1, 1:] & G[1:, 1:]
    vq, uq = np.nonzero(q)
    if len(vq) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    used = np.zeros((H, W), bool)
    for dv in (0, 1):
        for du in (0, 1):
            used[vq + dv, uq + du] = True
    idx = -np.ones((H, W), np.int64)
    vs, us = np.nonzero(used)
    n = len(vs)
    idx[vs, us] = np.arange(n)
    cx, cy = camera.center
    s = camera.pixel_size
    x = cx + (us - (W - 1) / 2) * s
    y = cy - (vs - (H - 1) / 2) * s
    V = np.concatenate([np.stack([x, y, top[vs, us]], 1), np.stack([x, y, bottom[vs, us]], 1)])
    a, b, c, d = idx[vq, uq], idx[vq, uq + 1], idx[vq + 1, uq + 1], idx[vq + 1, uq]
    # (u, v) -> (x, y) flips v: a -> d -> c -> b runs counter-clockwise seen from +z
    T = np.concatenate([np.stack([a, d, c], 1), np.stack([a, c, b], 1)])
    E = np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]])
    key = np.minimum(E[:, 0], E[:, 1]) * (n + 1) + np.maximum(E[:, 0], E[:, 1])
    _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    e0, e1 = E[cnt[inv] == 1].T                          # boundary edges, as the top sheet runs them
    walls = np.concatenate([np.stack([e1, e0, e0 + n], 1), np.stack([e1, e0 + n, e1 + n], 1)])
    F = np.concatenate([T, T[:, ::-1] + n, walls])
    return V, F.astype(np.int64)


def _manifold(V: np.ndarray, F: np.ndarray, what: str):
    import manifold3d as m3d

    # manifold3d < 4 returns a Manifold whose status() names the problem; 4.0 raises
    # ManifoldError from the constructor instead; both become a ValueError
    raised = (m3d.ManifoldError,) if hasattr(m3d, "ManifoldError") else ()
    try:
        M = m3d.Manifold(m3d.Mesh(vert_properties=np.ascontiguousarray(V, np.float32),
                                  tri_verts=np.ascontiguousarray(F, np.uint32)))
    except raised as exc:
        raise ValueError(f"the {what} is not a closed manifold for manifold3d: {exc}") from None
    if M.status() != m3d.Error.NoError:
        raise ValueError(f"the {what} is not a closed manifold for manifold3d: {M.status()}")
    return M


def union(slabs: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """The boolean union of closed meshes (the slabs of several gaps), as one (V, F)."""
    import manifold3d as m3d

    solids = [_manifold(V, F, "gap slab") for V, F in slabs if len(F)]
    if not solids:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    m = m3d.Manifold.batch_boolean(solids, m3d.OpType.Add).to_mesh()
    return np.asarray(m.vert_properties, np.float64)[:, :3], np.asarray(m.tri_verts, np.int64)


def carve_mesh(V: np.ndarray, F: np.ndarray, CV: np.ndarray, CF: np.ndarray) -> Carved:
    """``(V, F) - (CV, CF)`` (both closed, consistently oriented), keeping the largest shell.

    The input's vertices away from the cut come back unchanged (manifold3d keeps float32
    positions; those matching an input vertex exactly get its float64 position back):
    ``source`` names them.
    """
    from scipy.spatial import cKDTree

    from stages.interpolate.quality import component_labels, surface_report

    A = _manifold(V, F, "mesh")
    C = _manifold(CV, CF, "gap slab")
    m = (A - C).to_mesh()
    V2 = np.asarray(m.vert_properties, np.float64)[:, :3]
    F2 = np.asarray(m.tri_verts, np.int64)
    if len(F2) == 0:
        raise ValueError("carving left nothing of the mesh")
    # shells: connected pieces of the surface; a hollow (a part of C that cut nothing out of
    # the outline) is a shell of negative volume; only the largest shell is kept
    n_lab, vlab = component_labels(F2, len(V2))
    lab = vlab[F2[:, 0]]
    shells = int(len(np.unique(lab)))
    a_, b_, c_ = V2[F2[:, 0]], V2[F2[:, 1]], V2[F2[:, 2]]
    vol = np.bincount(lab, np.einsum("ij,ij->i", a_, np.cross(b_, c_)) / 6.0, n_lab)
    best = int(np.argmax(vol))
    F2 = F2[lab == best]
    used = np.unique(F2)
    remap = -np.ones(len(V2), np.int64)
    remap[used] = np.arange(len(used))
    V2, F2 = V2[used], remap[F2]
    genus = surface_report(V2, F2, intersections=False)["genus"]
    d, j = cKDTree(np.asarray(V, np.float32).astype(np.float64)).query(V2)
    kept = d == 0.0
    stats = {"slab_faces": int(len(CF)), "slab_volume_m3": float(C.volume()),
             "removed_m3": float(A.volume() - vol[best]), "shells": shells,
             "dropped_shells": shells - 1, "genus": int(genus),
             # pieces of the body the cut cut off (hollows have negative volume)
             "dropped_m3": float(np.clip(np.delete(vol, best), 0, None).sum()), "kept_m3": float(vol[best])}
    V2[kept] = np.asarray(V, np.float64)[j[kept]]     # the input's own float64 positions
    return Carved(V=V2, F=F2, source=np.where(kept, j, -1).astype(np.int64), stats=stats)
