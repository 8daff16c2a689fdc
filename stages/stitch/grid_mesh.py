"""Depth map -> triangle mesh: pixel-grid triangulation (paper §3.2, Figure 4).

Each 2 x 2 cell of pixels is split into triangles over the pixels it holds::

        u ->      u+1
    v   a ------- b          4 valid corners: (a, c, d) and (a, d, b)   (diagonal a-d)
        | \\       |          3 valid corners: the one triangle over them
        |   \\     |              missing a: (c, d, b)   missing b: (a, c, d)
        |     \\   |              missing c: (a, d, b)   missing d: (a, c, b)
    v+1 c ------- d          fewer: no triangle

Triangles are wound counter-clockwise as seen from +z of the camera frame (x right, y up, z
towards the viewer; image row v grows downwards), i.e. a front surface made of them faces the
viewer; the back surface uses the reversed winding. Triangles never overlap, so every edge
has at most two triangles. A full H x W rectangle gives 2 (H - 1) (W - 1) triangles.

Vertices are identified by their flat pixel index ``p = v * W + u``.

Discontinuities (:func:`discontinuous_faces`) are decided on the edges of each triangle:

* ``rule="jump"``: an edge is cut when ``|h_p - h_q| > jump * pixel_size`` (the camera-frame
  depth difference of its two pixels, relative to the pixel footprint);
* ``rule="weights"``: BiNI's weights mark it (see :func:`weight_breaks`);
* ``rule="both"``: cut only when the jump rule *and* the weights agree (conservative).

A triangle with a cut edge is dropped.
"""
from __future__ import annotations

import numpy as np

from stages.common.keysets import unique_inverse

# cell corner offsets (dv, du): a, b, c, d
_A, _B, _C, _D = 0, 1, 2, 3


def _check_mask(mask: np.ndarray, name: str = "mask") -> np.ndarray:
    mask = np.asarray(mask)
    if mask.ndim != 2 or mask.dtype != bool:
        raise ValueError(f"{name} must be (H, W) bool, got {mask.shape} {mask.dtype}")
    return mask


def grid_faces(mask: np.ndarray) -> np.ndarray:
    """Triangulate the valid pixels of a grid.

    Parameters
    ----------
    mask : (H, W) bool
        Valid pixels.

    Returns
    -------
    F : (m, 3) int64
        Triangles as flat pixel indices ``v * W + u``, counter-clockwise seen from +z (module
        docstring), grouped by cell case (full cells first).
    """
    mask = _check_mask(mask)
    H, W = mask.shape
    if H < 2 or W < 2:
        return np.zeros((0, 3), np.int64)
    idx = np.arange(H * W, dtype=np.int64).reshape(H, W)
    corners = [idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]]
    ok = [mask[:-1, :-1], mask[:-1, 1:], mask[1:, :-1], mask[1:, 1:]]
    a, b, c, d = ok
    cases = [
        (a & b & c & d, [(_A, _C, _D), (_A, _D, _B)]),
        (~a & b & c & d, [(_C, _D, _B)]),
        (a & ~b & c & d, [(_A, _C, _D)]),
        (a & b & ~c & d, [(_A, _D, _B)]),
        (a & b & c & ~d, [(_A, _C, _B)]),
    ]
    out = []
    for sel, tris in cases:
        if not sel.any():
            continue
        cs = [k[sel] for k in corners]
        for t in tris:
            out.append(np.stack([cs[t[0]], cs[t[1]], cs[t[2]]], axis=1))
    return np.concatenate(out) if out else np.zeros((0, 3), np.int64)


def grid_faces_reference(mask: np.ndarray) -> np.ndarray:
    """Slow, obviously-correct loop version of :func:`grid_faces` (same triangles, cell order)."""
    mask = _check_mask(mask)
    H, W = mask.shape
    out = []
    for v in range(H - 1):
        for u in range(W - 1):
            p = {_A: (v, u), _B: (v, u + 1), _C: (v + 1, u), _D: (v + 1, u + 1)}
            have = {k for k, (vv, uu) in p.items() if mask[vv, uu]}
            if len(have) == 4:
                tris = [(_A, _C, _D), (_A, _D, _B)]
            elif len(have) == 3:
                missing = ({_A, _B, _C, _D} - have).pop()
                tris = [{_A: (_C, _D, _B), _B: (_A, _C, _D), _C: (_A, _D, _B), _D: (_A, _C, _B)}[missing]]
            else:
                tris = []
            for t in tris:
                out.append([p[k][0] * W + p[k][1] for k in t])
    return np.asarray(out, np.int64).reshape(-1, 3)


def weight_breaks(wu: np.ndarray, wv: np.ndarray, tau: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Edges that BiNI's weights mark as discontinuous.

    Convention (paper eq. 3): ``wu`` weights the forward difference towards the right
    neighbour (u+1), ``1 - wu`` the backward one towards u-1; ``wv`` weights the forward
    difference towards the next row (v+1), ``1 - wv`` the one towards v-1::

        (v,u) --- wu(v,u) ---> (v,u+1)         cut if wu(v,u) < tau and 1 - wu(v,u+1) < tau
          |
        wv(v,u)                                cut if wv(v,u) < tau and 1 - wv(v+1,u) < tau
          v
        (v+1,u)

    i.e. both pixels of the edge agree that they are not differentiable towards each other.

    Returns
    -------
    cut_h : (H, W-1) bool   edge (v,u)-(v,u+1) cut
    cut_v : (H-1, W) bool   edge (v,u)-(v+1,u) cut
    """
    wu = np.nan_to_num(np.asarray(wu, np.float64), nan=0.5)
    wv = np.nan_to_num(np.asarray(wv, np.float64), nan=0.5)
    if wu.ndim != 2 or wu.shape != wv.shape:
        raise ValueError(f"wu and wv must be two (H, W) arrays of one shape, got {wu.shape} and {wv.shape}")
    cut_h = (wu[:, :-1] < tau) & (1.0 - wu[:, 1:] < tau)
    cut_v = (wv[:-1, :] < tau) & (1.0 - wv[1:, :] < tau)
    return cut_h, cut_v


def discontinuous_faces(F: np.ndarray, height: np.ndarray, pixel_size: float | np.ndarray,
                        jump: float = 10.0, rule: str = "jump",
                        weights: tuple[np.ndarray, np.ndarray] | None = None, tau: float = 0.1) -> np.ndarray:
    """Which grid triangles cross a depth discontinuity.

    Parameters
    ----------
    F : (m, 3) int
        Triangles from :func:`grid_faces` (flat pixel indices).
    height : (H, W) float
        Camera-frame z of the surface at each pixel (finite at every pixel ``F`` uses).
    pixel_size : float or (H, W) float
        Footprint of a pixel in the units of ``height``.
    jump : float
        Threshold of the jump rule, in pixel sizes.
    rule : "jump", "weights" or "both"
        See the module docstring.
    weights : (wu, wv), each (H, W) float, or None
        BiNI's weights; needed by ``"weights"`` and ``"both"``.

    Returns
    -------
    cut : (m,) bool
        True for triangles to drop.
    """
    F = np.asarray(F, np.int64)
    h = np.asarray(height, np.float64)
    if h.ndim != 2:
        raise ValueError(f"height must be (H, W) float, got {h.shape}")
    if rule not in ("jump", "weights", "both"):
        raise ValueError(f"rule must be 'jump', 'weights' or 'both', got {rule!r}")
    H, W = h.shape
    flat = h.ravel()
    ps = np.broadcast_to(np.asarray(pixel_size, np.float64), (H, W)).ravel()
    edges = [(0, 1), (1, 2), (2, 0)]
    cut_jump = np.zeros(len(F), bool)
    for i, j in edges:
        p, q = F[:, i], F[:, j]
        thr = jump * 0.5 * (ps[p] + ps[q])
        cut_jump |= np.abs(flat[p] - flat[q]) > thr
    if rule == "jump":
        return cut_jump
    if weights is None:
        raise ValueError(f"rule {rule!r} needs the weights (wu, wv)")
    cut_h, cut_v = weight_breaks(*weights, tau=tau)
    cut_w = np.zeros(len(F), bool)
    for i, j in edges:
        p, q = np.minimum(F[:, i], F[:, j]), np.maximum(F[:, i], F[:, j])
        vp, up = np.divmod(p, W)
        d = q - p
        hor = d == 1
        ver = d == W
        cut_w[hor] |= cut_h[vp[hor], up[hor]]
        cut_w[ver] |= cut_v[vp[ver], up[ver]]
    return cut_w if rule == "weights" else (cut_w & cut_jump)


def small_component_faces(F: np.ndarray, min_faces: int) -> np.ndarray:
    """Triangles of the edge-connected components with fewer than ``min_faces`` triangles.

    Components are those of the vertex graph of ``F`` (as MeshLab's
    ``meshing_remove_connected_component_by_face_number`` counts them).

    Parameters
    ----------
    F : (m, 3) int
    min_faces : int

    Returns
    -------
    small : (m,) bool
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    F = np.asarray(F, np.int64)
    if len(F) == 0:
        return np.zeros(0, bool)
    verts, inv = unique_inverse(F)
    Fl = inv.reshape(F.shape)
    n = len(verts)
    r = np.concatenate([Fl[:, 0], Fl[:, 1]])
    c = np.concatenate([Fl[:, 1], Fl[:, 2]])
    g = coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    flab = lab[Fl[:, 0]]
    counts = np.bincount(flab)
    return counts[flab] < min_faces


def compact(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Renumber the pixels ``F`` uses as 0..n-1.

    Returns
    -------
    pix : (n,) int64   the flat pixel index of each vertex, ascending
    Fv : (m, 3) int64  the triangles indexing ``pix``
    """
    F = np.asarray(F, np.int64)
    pix, inv = unique_inverse(F)
    return pix, inv.reshape(F.shape).astype(np.int64)
