"""The ``stitch`` stage: two depth maps -> one "holed" body (paper §3.2, Figure 5).

::

    depth/depth_front.exr --grid mesh--> front surface (faces +z) --+
    depth/depth_back.exr  --align back--> discard z_b > z_f --grid--> back surface (faces -z)
                                                                    +--> holed.ply, stitch.json

``holed.ply`` holds both surfaces in the camera frame, front vertices first. Vertex properties:
``side`` (uchar, 0 front / 1 back), ``pix_v`` and ``pix_u`` (int, the pixel each vertex came from),
which ``interpolate`` uses to pair the two surfaces along the silhouette.
"""
from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.camera import Camera
from pipeline.errors import InputError
from pipeline.io import read_exr, read_exr_channel, write_json, write_ply, write_png
from pipeline.stage import Inputs, stage

from .align import align_back, back_in_front
from .grid_mesh import compact, discontinuous_faces, grid_faces, small_component_faces


@dataclass(frozen=True)
class StitchParams:
    """The ``stitch:`` section of params.yaml.

    align : "contour" (default; front and back meet along the silhouette) or "top" (the paper).
    anchor : "body" (default): when the sample has a body prior, each connected piece of the
        aligned pair is moved along z so that its mid-surface (z_f + z_b) / 2 matches the body's
        (median over the pixels both cover). Normals fix depth only up to a constant per piece;
        clothing thickens a body about as much in front as behind, so the mid-surfaces agree
        where the surfaces themselves do not. "none": keep the depth stage's offsets (the
        paper's rule sets the top point to zero, so its absolute depth is arbitrary).
    discontinuity : "jump", "weights" or "both" (see :mod:`stages.stitch.grid_mesh`).
    jump : depth jump, in pixel sizes, above which a grid edge is cut.
    weight_tau : BiNI weight below which a side counts as not differentiable.
    min_faces : connected components with fewer triangles are dropped (per surface).
    preview : write ``holed.png``.
    """

    align: Literal["contour", "top"] = "contour"
    anchor: Literal["body", "none"] = "body"
    discontinuity: Literal["jump", "weights", "both"] = "jump"
    jump: float = 10.0
    weight_tau: float = 0.1
    min_faces: int = 20
    preview: bool = True


@dataclass(frozen=True)
class Holed:
    """Both surfaces of the holed body, camera frame.

    Attributes
    ----------
    V : (n, 3) float64
    F : (m, 3) int64          outward winding (front faces +z, back faces -z)
    side : (n,) uint8         0 front, 1 back
    pix : (n,) int64          flat pixel index v * W + u
    stats : dict              counts and offsets for ``stitch.json``
    """

    V: np.ndarray
    F: np.ndarray
    side: np.ndarray
    pix: np.ndarray
    stats: dict


def heights_from_depth(depth: np.ndarray, camera: Camera) -> np.ndarray:
    """Depth map (Camera conventions) -> camera-frame z (orthographic: itself; perspective: -d)."""
    d = np.asarray(depth, np.float64)
    return d if camera.projection == "orthographic" else -d


def depth_from_heights(height: np.ndarray, camera: Camera) -> np.ndarray:
    h = np.asarray(height, np.float64)
    return h if camera.projection == "orthographic" else -h


def pixel_footprint(height: np.ndarray, camera: Camera) -> np.ndarray | float:
    """Size of a pixel at each pixel's surface point (orthographic: ``pixel_size``)."""
    if camera.projection == "orthographic":
        return float(camera.pixel_size)
    return np.abs(height) / float(camera.Kmat[0, 0])


def _surface(height: np.ndarray, camera: Camera, params: StitchParams, weights, flip: bool):
    valid = np.isfinite(height)
    F = grid_faces(valid)
    cut = discontinuous_faces(F, np.where(valid, height, 0.0), pixel_footprint(np.where(valid, height, 1.0), camera),
                              jump=params.jump, rule=params.discontinuity, weights=weights, tau=params.weight_tau)
    F = F[~cut]
    small = small_component_faces(F, params.min_faces)
    F = F[~small]
    pix, Fv = compact(F)
    P = camera.backproject(depth_from_heights(height, camera)).reshape(-1, 3)[pix]
    if flip:
        Fv = Fv[:, ::-1]
    return P, Fv, pix, {"pixels": int(valid.sum()), "faces": int(len(Fv)), "cut_faces": int(cut.sum()),
                        "small_component_faces": int(small.sum()), "vertices": int(len(pix))}


def anchor_to_body(hf: np.ndarray, hb: np.ndarray, prior_front: np.ndarray, prior_back: np.ndarray,
                   min_pixels: int = 20) -> tuple[np.ndarray, np.ndarray, dict]:
    """Shift each 4-connected piece of the front map (with its back) along z so that its
    mid-surface matches the body prior's: median over the shared pixels of
    ``(pf + pb) / 2 - (hf + hb) / 2``. Pieces with fewer than ``min_pixels`` shared pixels take
    the median shift of all shared pixels.

    Parameters
    ----------
    hf, hb : (H, W) float   aligned front and back heights (camera-frame z), NaN outside
    prior_front, prior_back : (H, W) float   the body prior's heights, NaN off the body

    Returns
    -------
    hf, hb shifted; stats {"rule", "shift", "pieces": [{"pixels", "shared", "shift"}]}
    """
    from scipy import ndimage

    both = np.isfinite(hf) & np.isfinite(hb) & np.isfinite(prior_front) & np.isfinite(prior_back)
    if not both.any():
        return hf, hb, {"rule": "body", "shift": 0.0, "pieces": [], "note": "no pixel shared with the body prior"}
    diff = (prior_front + prior_back) / 2 - (hf + hb) / 2
    global_shift = float(np.median(diff[both]))
    labels, n = ndimage.label(np.isfinite(hf))
    shift = np.zeros_like(hf)
    pieces = []
    for lab in range(1, n + 1):
        sel = labels == lab
        shared = sel & both
        sh = float(np.median(diff[shared])) if shared.sum() >= min_pixels else global_shift
        shift[sel] = sh
        pieces.append({"pixels": int(sel.sum()), "shared": int(shared.sum()), "shift": sh})
    return hf + shift, hb + shift, {"rule": "body", "shift": global_shift, "pieces": pieces}


def stitch(height_front: np.ndarray, height_back: np.ndarray, camera: Camera, params: StitchParams = StitchParams(),
           weights_front=None, weights_back=None, prior_front=None, prior_back=None) -> Holed:
    """Align, clean and triangulate the front and back maps (paper §3.2).

    Parameters
    ----------
    height_front, height_back : (H, W) float
        Camera-frame z of the surfaces (see :func:`heights_from_depth`), NaN outside the masks,
        each with its own free offset.
    camera : Camera
        Of the maps' pixel grid.
    weights_front, weights_back : (wu, wv) pairs of (H, W) float or None
    prior_front, prior_back : (H, W) float or None
        The body prior's heights, for ``params.anchor == "body"`` (:func:`anchor_to_body`).

    Returns
    -------
    Holed
    """
    hf = np.asarray(height_front, np.float64)
    hb = np.asarray(height_back, np.float64)
    if hf.shape != (camera.height, camera.width) or hb.shape != hf.shape:
        raise ValueError(f"depth maps must be ({camera.height}, {camera.width}) like the camera, "
                         f"got {hf.shape} and {hb.shape}")
    al = align_back(hf, hb, params.align)
    hb2 = al.height_back
    bad = back_in_front(hf, hb2)
    hb2 = np.where(bad, np.nan, hb2)
    anchor = {"rule": "none"}
    if params.anchor == "body" and prior_front is not None and prior_back is not None:
        hf, hb2, anchor = anchor_to_body(hf, hb2, np.asarray(prior_front, np.float64), np.asarray(prior_back, np.float64))
    Pf, Ff, pf, sf = _surface(hf, camera, params, weights_front, flip=False)
    Pb, Fb, pb, sb = _surface(hb2, camera, params, weights_back, flip=True)
    V = np.concatenate([Pf, Pb])
    F = np.concatenate([Ff, Fb + len(Pf)])
    side = np.concatenate([np.zeros(len(Pf), np.uint8), np.ones(len(Pb), np.uint8)])
    pix = np.concatenate([pf, pb])
    offs = [c["offset"] for c in al.components]
    stats = {"align": params.align, "discontinuity": params.discontinuity, "jump": params.jump,
             "offset_median": float(np.median(offs)) if offs else 0.0, "components": al.components,
             "discarded_back": int(bad.sum()), "anchor": anchor, "front": sf, "back": sb,
             "vertices": int(len(V)), "faces": int(len(F))}
    return Holed(V=V, F=F, side=side, pix=pix, stats=stats)


def _read_weights(path: Path):
    ch = read_exr(path)
    if "wu" not in ch or "wv" not in ch:
        raise InputError(path, f"expected EXR channels 'wu' and 'wv', got {sorted(ch)}")
    return ch["wu"], ch["wv"]


@stage(name="stitch", after=("normals", "depth"), params=StitchParams,
       outputs=("holed.ply", "stitch.json", "camera.json"))
def run(inputs: Inputs, params: StitchParams, out: Path) -> None:
    """Front and back depth maps -> the aligned, holed body ``holed.ply``."""
    d = inputs["depth"]
    camera = Camera.load(d / "camera.json")
    maps = {}
    for s in ("front", "back"):
        p = d / f"depth_{s}.exr"
        z = read_exr_channel(p, "Z")
        if z.shape != (camera.height, camera.width):
            raise InputError(p, f"depth map must be ({camera.height}, {camera.width}) as camera.json says, got {z.shape}")
        if not np.isfinite(z).any():
            raise InputError(p, "depth map has no finite pixel (expected NaN outside the mask only)")
        maps[s] = heights_from_depth(z, camera)
    weights = {"front": None, "back": None}
    if params.discontinuity != "jump":
        weights = {s: _read_weights(d / f"weights_{s}.exr") for s in ("front", "back")}
    priors = {"front": None, "back": None}
    n = inputs.dirs.get("normals")
    if params.anchor == "body" and n is not None and (n / "prior_front.exr").is_file() \
            and (n / "prior_back.exr").is_file():
        for s in ("front", "back"):
            z = read_exr_channel(n / f"prior_{s}.exr", "Z")
            if z.shape != (camera.height, camera.width):
                raise InputError(n / f"prior_{s}.exr", f"prior depth must be ({camera.height}, {camera.width}), "
                                                       f"got {z.shape}")
            priors[s] = heights_from_depth(z, camera)
    holed = stitch(maps["front"], maps["back"], camera, params, weights["front"], weights["back"],
                   priors["front"], priors["back"])
    W = camera.width
    write_ply(out / "holed.ply", holed.V, holed.F,
              vertex={"side": holed.side, "pix_v": (holed.pix // W).astype(np.int32),
                      "pix_u": (holed.pix % W).astype(np.int32)})
    shutil.copyfile(d / "camera.json", out / "camera.json")
    write_json(out / "stitch.json", {**holed.stats, "width": camera.width, "height": camera.height})
    if params.preview:
        from stages.common.preview import render_views

        cols = np.where(holed.side[:, None] == 0, [[200, 200, 200]], [[120, 160, 230]]).astype(np.uint8)
        write_png(out / "holed.png", render_views(holed.V, holed.F, cols))
