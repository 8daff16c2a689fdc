"""Every surface a camera ray crosses, and the empty space between two limbs (issue 14, side views).

The front and back maps see the first and the last surface along each ray. Where a ray passes
through two limbs (a leg behind a leg seen from the side, an arm held away from the body), the
space between them is hidden from both maps. The body prior knows it is empty:
:func:`ray_layers` casts each ray on through the prior, hit after hit, and :func:`largest_gap`
finds per pixel the longest stretch of the ray outside the body between its first entry and
its last exit. ``stitch`` uses it to keep the two limbs' maps apart, ``complete`` to carve the
space out of the closed mesh (:mod:`stages.complete.carve`).

Depths follow :mod:`pipeline.camera`: orthographic maps hold the camera-frame z (larger =
nearer), perspective ones the distance along the optical axis (smaller = nearer).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from pipeline.camera import Camera

if TYPE_CHECKING:                   # only a type here: stitch imports this module, not the renderer
    from .render import Renderer


@dataclass(frozen=True)
class Layers:
    """The hits of every ray of a camera, nearest first.

    Attributes
    ----------
    depth : (L, H, W) float64   depth of the k-th hit (camera conventions), NaN after the last
    entering : (L, H, W) int8   +1 where the k-th hit enters the mesh (its outward normal faces
                                the camera), -1 where it leaves, 0 after the last hit
    """

    depth: np.ndarray
    entering: np.ndarray


def ray_layers(renderer: Renderer, camera: Camera, max_layers: int = 8) -> Layers:
    """All hits of each pixel's ray with the renderer's mesh, up to ``max_layers``, nearest first.

    Each ray is cast from in front of the mesh, then again from just beyond its last hit
    (a micrometre along the ray), ``max_layers`` times at most; rays that miss drop out.
    """
    if max_layers < 1:
        raise ValueError(f"max_layers must be >= 1, got {max_layers}")
    H, W = camera.height, camera.width
    R = renderer._rays(camera)
    o = np.array(R["ow_f"], np.float64)
    d = np.ascontiguousarray(R["dw"], np.float64)
    oc, dc = np.asarray(R["oc_f"], np.float64), np.broadcast_to(R["dc"], o.shape)
    step = 1e-6 / max(float(np.linalg.norm(d[0])), 1e-12) if len(d) else 0.0
    depth = np.full((max_layers, H * W), np.nan)
    ent = np.zeros((max_layers, H * W), np.int8)
    alive = np.arange(len(o))
    tsum = np.zeros(len(o))
    for k in range(max_layers):
        if len(alive) == 0:
            break
        face, t, _ = renderer._cast(np.ascontiguousarray(o[alive]), np.ascontiguousarray(d[alive]))
        hit = face >= 0
        alive, face, t = alive[hit], face[hit], t[hit]
        tsum[alive] += t
        zc = oc[alive, 2] + tsum[alive] * dc[alive, 2]
        depth[k, R["pix"][alive]] = zc if camera.projection == "orthographic" else -zc
        nc = renderer.face_normals[face] @ R["Ainv"]          # n_c = A^-T n_w, as rows
        into = np.einsum("ij,ij->i", nc, dc[alive]) < 0
        ent[k, R["pix"][alive]] = np.where(into, 1, -1)
        o[alive] += (t + step)[:, None] * d[alive]
        tsum[alive] += step
    return Layers(depth.reshape(max_layers, H, W), ent.reshape(max_layers, H, W))


def largest_gap(layers: Layers, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel the longest empty stretch of the ray between two stretches inside the mesh
    (the longest of :func:`gaps_in_order`; the nearest of equally long ones).

    Inside is counted by winding (entries minus exits along the ray), so a body whose limbs
    overlap a little (a self-intersecting prior) still counts as one stretch there.

    Returns
    -------
    near, far : (H, W) float64
        Depth where the gap begins (the nearer limb's exit) and ends (the farther limb's
        entry), camera conventions; NaN where the ray has no gap.
    """
    near, far = gaps_in_order(layers, camera, max(len(layers.depth) // 2, 1))   # L hits: < L / 2 gaps
    sign = 1.0 if camera.projection == "orthographic" else -1.0   # nearer = larger z / smaller distance
    length = np.where(np.isfinite(near), sign * (near - far), -np.inf)
    k = np.argmax(length, axis=0)[None]
    some = np.take_along_axis(length, k, 0)[0] > 0
    return (np.where(some, np.take_along_axis(near, k, 0)[0], np.nan),
            np.where(some, np.take_along_axis(far, k, 0)[0], np.nan))


def tight_pixels(mask: np.ndarray, body_mask: np.ndarray, pixel: float, tight: float) -> np.ndarray:
    """(H, W) bool: pixels no more than ``tight`` (metres) deeper inside the person's silhouette
    ``mask`` than inside the body prior's ``body_mask``: bare or tightly clothed limbs, where the
    maps follow the body's parts (a skirt over two legs is one garment, its pixels are not tight)."""
    from scipy import ndimage as ndi

    return (ndi.distance_transform_edt(mask) - ndi.distance_transform_edt(body_mask)) * pixel <= tight


def gaps_in_order(layers: Layers, camera: Camera, count: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """The first ``count`` empty stretches of each ray between two stretches inside the mesh,
    nearest first (winding as in :func:`largest_gap`): an arm held out beside the torso, seen
    from the side, has two (near arm to torso, torso to far arm).

    Returns
    -------
    near, far : (count, H, W) float64
        Where the k-th gap begins and ends (camera conventions); NaN where the ray has fewer.
    """
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    z, e = layers.depth, layers.entering.astype(np.int64)
    L, H, W = z.shape
    near = np.full((count, H, W), np.nan)
    far = np.full((count, H, W), np.nan)
    inside = np.zeros((H, W), np.int64)
    seen = np.zeros((H, W), np.int64)
    for k in range(L - 1):
        inside = inside + e[k]
        ok = (inside == 0) & (e[k] == -1) & (e[k + 1] == 1)
        for j in range(count):
            sel = ok & (seen == j)
            near[j][sel], far[j][sel] = z[k][sel], z[k + 1][sel]
        seen = seen + ok
    return near, far
