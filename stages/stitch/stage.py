"""The ``stitch`` stage: two depth maps -> one "holed" body (paper §3.2, Figure 5).

::

    depth/depth_front.exr --regions--+                                  +--grid--> front surface (faces +z)
                                     +--offsets--> discard z_b > z_f --+                        +--> holed.ply,
    depth/depth_back.exr  --regions--+  (per region: silhouette,       +--grid--> back surface  |    stitch.json
    normals/prior_*.exr (body) ------+   body prior, contacts)                    (faces -z) ---+

(``anchor: body`` / ``none``: the earlier rules, one offset per 4-connected piece: ``align``
the back map to the front, then the mid-surface to the body's or nothing.)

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
from stages.common.layers import tight_pixels
from stages.common.provenance import read_provenance

from .align import align_back, back_in_front, rim_samples
from .offsets import fit_offsets
from .regions import depth_regions
from .grid_mesh import compact, discontinuous_faces, grid_faces, small_component_faces


@dataclass(frozen=True)
class StitchParams:
    """The ``stitch:`` section of params.yaml.

    anchor : how the free depth offsets are fixed.
        "fit" (default): one offset per region of each map, a region being a piece that depth
        discontinuities cut off, smeared ones included (:mod:`stages.stitch.regions`); all
        offsets fitted at once, robustly (L1), to the silhouette (front and back meet at the
        rim), to the body prior's mid-surface where the sample has one, and to the regions'
        contacts (:mod:`stages.stitch.offsets`); without a prior the common constant comes from
        the camera (the subject's box centred on z = 0). Triangles across two regions are
        dropped (interpolate puts them back as torn triangles).
        "body": the earlier rule: ``align`` first, then each 4-connected piece of the aligned
        pair moved along z so that its mid-surface (z_f + z_b) / 2 matches the body's (median).
        "none": ``align`` only, the depth stage's offsets otherwise (the paper's rule sets the
        top point to zero, so its absolute depth is arbitrary).
    align : for anchor "body" and "none": "contour" (front and back meet along the silhouette)
        or "top" (the paper).
    region_slope : a pixel with an edge steeper than this (pixels of depth per pixel) is steep
        (anchor "fit"; regions are the calm cores grown over the steep pixels).
    region_min_pixels : smaller calm cores are grown over like steep pixels.
    fit_prior, fit_contact : weight of one prior residual and of one contact residual against
        one silhouette residual (anchor "fit"). Mean |depth error| over the 8 bundled people
        (GT renders), front / back mm: contact 0.01: 3.1 / 4.4 with the prior, 23.2 / 22.6
        without; 0.3: 3.1 / 4.3 and 18.7 / 17.1; 1.0 (default): 3.3 / 4.2 and 13.0 / 11.6; 3.0:
        4.1 / 4.7 and 8.6 / 10.1 (before this stage fitted regions: 8.1 / 15.6 and 81 / 89). The
        silhouette coupling alone pulls a region whose contour is mostly a wall seen along its
        length (the side of a foot: toes and heel 25 cm apart) onto the other map; the contacts
        keep it where integration put it.
    fit_contact_noprior : the contact weight when the sample has no body prior. There the
        silhouette and the contacts alone set the offsets, and the contacts are the steadier:
        ``ours`` Chamfer mean with ground-truth normals and no prior, 1.0 / 3.0 (default) /
        10.0: 0.715 / 0.546 / 0.784 cm on the 8 bundled people, and on 16 held-out generated
        people (``data.synthetic.generate --count 16 --seed 900``, chosen there) 1.099 / 0.951 cm
        (median 0.790 / 0.609; better on 11 of the 16). With a prior the prior's pixels
        outweigh both and ``fit_contact`` stays 1.0 (3.0 made the depth error worse, above).
    fitted_prior_depth : a body prior fitted to the photo (the normals stage's ``prior_source``
        "fitted") fixes the regions' offsets relative to each other; its absolute depth is the
        fit's guess (an orthographic view has none: the fit centres the body's z range on 0).
        Two guesses of the common constant: the fitted body's ("prior") and the box centre's
        ("box": the z range of the reconstruction centred on 0, as ``prepare`` frames the
        subject, as without a prior); "mean" (default) averages them. From the photo alone
        (mediapipe, the fit, network normals), ``ours`` Chamfer mean / median on 16 held-out
        generated people, where it was chosen: prior 3.072 / 3.085, box 3.048 / 2.404, mean
        2.678 / 1.873 cm; on the 8 bundled renders in the README ("From the photo alone").
        "none": stitch does not use a fitted body at all (the offsets as without a prior:
        silhouette, contacts at ``fit_contact_noprior``, box centre). It is the better rule when
        the normals do not come from a network that saw the fitted body: with ground-truth
        normals, 16 held-out people, ``ours`` 0.987 cm against 1.341 with "mean" (the 8 bundled:
        0.546 against 1.292; a fitted walker's legs stride a quarter as deep as the true ones,
        and their regions follow); with the network's normals "mean" stays ahead, 2.208 against
        2.626 held out (2.620 against 2.619 on the bundled 8): the network bends the maps towards
        the body it is given, and the regions then fit that body best.
    fit_center : without a body prior, "box" (the z range centred on 0, as prepare frames the
        subject for an orthographic camera) or "none" (the largest front region keeps the depth
        stage's offset; always so for a perspective camera, whose origin is the eye).
    fit_layered_gap : where the body prior's ray passes through two parts of the body with at
        least this much empty space between them (metres; 0 = off), the front map's region
        follows the nearer part's depth and the back map's the farther one's, instead of both
        the mid-surface, and the contour there does not couple them (:mod:`.offsets`,
        "layered"). 0.05: a shorter gap may be filled by the two limbs' clothing (not swept);
        on the 8 bundled people (with ``fit_layered_cloth`` 0.01 and ``fit_layered_tight`` 0.04)
        it took ``ours`` from 0.246 to 0.233 cm Chamfer mean with ground-truth normals (the
        network's: 0.700 to 0.698) and from 2.598 to 1.684 seen from the side (README, "Seen
        from the side").
    fit_layered_rim : contour pixels within this distance (metres) of such a pixel are not
        coupled (the clothed outline lies outside the body's).
    fit_layered_cloth : on those pixels the front map lies this far (metres) in front of the
        body and the back map as far behind it (the clothing's thickness; the mid-surface rule
        needs none, as it cancels). Chosen on the 16 held-out generated people seen from the
        front (ground-truth normals, ``ours`` Chamfer mean): 0.4261 / 0.4169 / 0.4157 / 0.4178
        cm at 0 / 0.005 / 0.01 / 0.02, against 0.4164 without the layered pixels.
    fit_layered_tight : only where the clothing is tight: a pixel is layered only if it is at
        most this much farther (metres) from the outline of the person than from the outline of
        the body prior (bare or tight limbs; a skirt over two legs is not two limbs, its maps
        are the garment's). Chosen on the 16 held-out generated people seen from the side
        (ground-truth normals, ``ours`` Chamfer mean): 2.074 / 1.910 / 1.957 / 2.103 cm at 0.02 /
        0.04 / 0.06 / 0.1, 2.183 without the test (2.600 without layered pixels); from the
        front 0.4157 at 0.02 and 0.04, 0.4160 without.
    fitted_layered : also take layered pixels from a body fitted to the photo (off: only a given
        body's gaps count). A fitted body's depth layout is the fit's guess (a walker's fitted
        stride is a quarter as deep as the truth), and the legs' regions followed it: off took
        the bundled people's photo-alone run from 2.642 to 2.620 cm Chamfer mean, with
        ground-truth normals and the fitted bodies from 1.477 to 1.292, and left the 16 held-out
        generated people's photo-alone run where it was (2.212 / 2.210).
    fit_rim_slope : a contour pixel couples front and back only where one of the surfaces falls
        towards it faster than this (pixels per pixel): a rim; where both still face the camera
        it is a wall (a sole, a hem seen edge-on), where front and back do not meet.
    discontinuity : "jump", "weights" or "both" (see :mod:`stages.stitch.grid_mesh`).
    jump : depth jump, in pixel sizes, above which a grid edge is cut.
    weight_tau : BiNI weight below which a side counts as not differentiable.
    min_faces : connected components with fewer triangles are dropped (per surface).
    preview : write ``holed.png``.
    """

    align: Literal["contour", "top"] = "contour"
    anchor: Literal["fit", "body", "none"] = "fit"
    region_slope: float = 2.0
    region_min_pixels: int = 50
    fit_prior: float = 0.1
    fit_contact: float = 1.0
    fit_contact_noprior: float = 3.0
    fit_center: Literal["box", "none"] = "box"
    fitted_prior_depth: Literal["none", "box", "mean", "prior"] = "mean"
    fit_layered_gap: float = 0.05
    fit_layered_rim: float = 0.03
    fit_layered_tight: float = 0.04
    fitted_layered: bool = False
    fit_layered_cloth: float = 0.01
    fit_rim_slope: float = 0.5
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


def _surface(height: np.ndarray, camera: Camera, params: StitchParams, weights, flip: bool, labels=None):
    valid = np.isfinite(height)
    F = grid_faces(valid)
    cut = discontinuous_faces(F, np.where(valid, height, 0.0), pixel_footprint(np.where(valid, height, 1.0), camera),
                              jump=params.jump, rule=params.discontinuity, weights=weights, tau=params.weight_tau)
    if labels is not None:
        lab = np.asarray(labels).ravel()[F]
        cut |= (lab[:, 0] != lab[:, 1]) | (lab[:, 0] != lab[:, 2])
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


# ``fitted_prior_depth`` -> the fitted body's share of the common depth (offsets.fit_offsets' prior_share;
# with "none" the fitted body is dropped before the fit, as if there were no prior)
FITTED_PRIOR_SHARE = {"box": 0.0, "mean": 0.5, "prior": 1.0}


def tight_gap(gap, mask: np.ndarray, body_mask: np.ndarray, pixel: float, tight: float):
    """``gap`` (near, far) with NaN where the clothing is not tight: where a pixel lies more than
    ``tight`` (metres) farther inside the person's silhouette ``mask`` than inside the body's
    ``body_mask`` (``stitch.fit_layered_tight``)."""
    loose = ~tight_pixels(mask, body_mask, pixel, tight)
    return tuple(np.where(loose, np.nan, np.asarray(g, np.float64)) for g in gap)


def fit_regions(hf: np.ndarray, hb: np.ndarray, camera: Camera, params: StitchParams, prior_front=None,
                prior_back=None, prior_share: float = 1.0, gap=None):
    """anchor "fit": regions of both maps, their offsets fitted (:mod:`.offsets`) and applied.

    Returns (hf, hb) moved, (labels_front, labels_back) (H, W) int64, the anchor stats and the
    per-region list for ``stitch.json``.
    """
    pix = float(np.median(pixel_footprint(np.where(np.isfinite(hf), hf, 1.0), camera)))
    rf = depth_regions(hf, pix, jump=params.jump, slope=params.region_slope, min_pixels=params.region_min_pixels)
    rb = depth_regions(hb, pix, jump=params.jump, slope=params.region_slope, min_pixels=params.region_min_pixels)
    mask = np.isfinite(hf) & np.isfinite(hb)
    if not mask.any():
        raise ValueError("the front and back depth maps share no valid pixel")
    rim = rim_samples(np.where(mask, hf, np.nan), np.where(mask, hb, np.nan), mask)
    turns = np.maximum(rim.slope_f, rim.slope_b) >= params.fit_rim_slope * pix    # a rim, not a wall
    have = prior_front is not None and prior_back is not None
    w_contact = params.fit_contact if have else params.fit_contact_noprior
    if have and gap is not None:
        gap = tight_gap(gap, mask, np.isfinite(np.asarray(prior_front, np.float64)), pix, params.fit_layered_tight)
    fit = fit_offsets(hf, hb, rf.labels, rb.labels, rim.pix[turns], rim.rim_f[turns], rim.rim_b[turns], pix,
                      np.asarray(prior_front, np.float64) if have else None,
                      np.asarray(prior_back, np.float64) if have else None,
                      w_prior=params.fit_prior, w_contact=w_contact,
                      center=params.fit_center if camera.projection == "orthographic" else "none",
                      prior_share=prior_share,
                      gap_near=None if gap is None or not have else np.asarray(gap[0], np.float64),
                      gap_far=None if gap is None or not have else np.asarray(gap[1], np.float64),
                      layered_gap=params.fit_layered_gap,
                      layered_rim=int(round(params.fit_layered_rim / pix)),
                      layered_cloth=params.fit_layered_cloth)
    hf2 = hf + np.where(rf.labels >= 0, fit.front[np.maximum(rf.labels, 0)], np.nan)
    hb2 = hb + np.where(rb.labels >= 0, fit.back[np.maximum(rb.labels, 0)], np.nan)
    comps = ([{"side": "front", "label": i, "pixels": int(n), "offset": float(o)}
              for i, (n, o) in enumerate(zip(rf.sizes, fit.front))]
             + [{"side": "back", "label": i, "pixels": int(n), "offset": float(o)}
                for i, (n, o) in enumerate(zip(rb.sizes, fit.back))])
    centre = params.fit_center if camera.projection == "orthographic" else "none"
    anchor = {"rule": "fit", "prior": bool(have),
              "center": centre if not have else "prior" if prior_share == 1.0 or centre == "none"
              else f"{prior_share:g} prior + {1 - prior_share:g} {centre}",
              "regions_front": int(len(rf.sizes)), "regions_back": int(len(rb.sizes)),
              "steep_front": int(rf.steep.sum()), "steep_back": int(rb.steep.sum()),
              "rim_pixels": int(turns.sum()), "wall_pixels": int((~turns).sum()),
              "contact_weight": w_contact,
              "iterations": fit.iterations, "terms": fit.terms}
    return hf2, hb2, (rf.labels, rb.labels), anchor, comps


def stitch(height_front: np.ndarray, height_back: np.ndarray, camera: Camera, params: StitchParams = StitchParams(),
           weights_front=None, weights_back=None, prior_front=None, prior_back=None,
           prior_fitted: bool = False, prior_gap=None) -> Holed:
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
        The body prior's heights, for ``params.anchor`` "fit" (:func:`fit_regions`) and "body"
        (:func:`anchor_to_body`).
    prior_gap : (near, far) pair of (H, W) float or None
        Heights where the prior's largest gap along each ray begins and ends (NaN: none), for
        ``params.fit_layered_gap``; not used for a fitted prior unless ``params.fitted_layered``.
    prior_fitted : the prior is a body fitted to the photo (``params.fitted_prior_depth``; with
        "none" it is not used here, and the offsets are fitted as without a prior)

    Returns
    -------
    Holed
    """
    hf = np.asarray(height_front, np.float64)
    hb = np.asarray(height_back, np.float64)
    if hf.shape != (camera.height, camera.width) or hb.shape != hf.shape:
        raise ValueError(f"depth maps must be ({camera.height}, {camera.width}) like the camera, "
                         f"got {hf.shape} and {hb.shape}")
    labels = (None, None)
    dropped = prior_fitted and params.fitted_prior_depth == "none" and prior_front is not None
    if dropped:                     # as if the sample had no prior
        prior_front = prior_back = None
        prior_fitted = False
    skip_gap = prior_fitted and not params.fitted_layered      # a fitted body's gaps are the fit's guess
    if params.anchor == "fit":
        hf, hb2, labels, anchor, comps = fit_regions(
            hf, hb, camera, params, prior_front, prior_back,
            prior_share=FITTED_PRIOR_SHARE[params.fitted_prior_depth] if prior_fitted else 1.0,
            gap=None if dropped or skip_gap else prior_gap)
        if prior_gap is not None and not dropped:
            anchor["layered_from"] = "not used: the prior is fitted (stitch.fitted_layered)" if skip_gap \
                else "the body prior's gaps"
        bad = back_in_front(hf, hb2)
        hb2 = np.where(bad, np.nan, hb2)
        offs = [0.0]
    else:
        al = align_back(hf, hb, params.align)
        hb2 = al.height_back
        bad = back_in_front(hf, hb2)
        hb2 = np.where(bad, np.nan, hb2)
        anchor = {"rule": "none"}
        if params.anchor == "body" and prior_front is not None and prior_back is not None:
            hf, hb2, anchor = anchor_to_body(hf, hb2, np.asarray(prior_front, np.float64),
                                             np.asarray(prior_back, np.float64))
        comps = al.components
        offs = [c["offset"] for c in al.components]
    Pf, Ff, pf, sf = _surface(hf, camera, params, weights_front, flip=False, labels=labels[0])
    Pb, Fb, pb, sb = _surface(hb2, camera, params, weights_back, flip=True, labels=labels[1])
    V = np.concatenate([Pf, Pb])
    F = np.concatenate([Ff, Fb + len(Pf)])
    side = np.concatenate([np.zeros(len(Pf), np.uint8), np.ones(len(Pb), np.uint8)])
    pix = np.concatenate([pf, pb])
    stats = {"align": params.align if params.anchor != "fit" else None, "discontinuity": params.discontinuity,
             "jump": params.jump, "offset_median": float(np.median(offs)) if offs else 0.0, "components": comps,
             "discarded_back": int(bad.sum()),
             "anchor": {**anchor, "fitted_prior": "not used (stitch.fitted_prior_depth: none)"} if dropped else anchor,
             "front": sf, "back": sb,
             "vertices": int(len(V)), "faces": int(len(F))}
    return Holed(V=V, F=F, side=side, pix=pix, stats=stats)


def _read_weights(path: Path):
    ch = read_exr(path)
    if "wu" not in ch or "wv" not in ch:
        raise InputError(path, f"expected EXR channels 'wu' and 'wv', got {sorted(ch)}")
    return ch["wu"], ch["wv"]


def _preload(params: StitchParams) -> tuple[str, ...]:
    """Libraries the runner may import while earlier tasks run (the contour's image filters and the EXR reader)."""
    return ("scipy.ndimage", "OpenEXR")


@stage(name="stitch", after=("normals", "depth"), params=StitchParams,
       outputs=("holed.ply", "stitch.json", "camera.json"),
       preload=_preload)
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
    if params.anchor in ("body", "fit") and n is not None and (n / "prior_front.exr").is_file() \
            and (n / "prior_back.exr").is_file():
        for s in ("front", "back"):
            z = read_exr_channel(n / f"prior_{s}.exr", "Z")
            if z.shape != (camera.height, camera.width):
                raise InputError(n / f"prior_{s}.exr", f"prior depth must be ({camera.height}, {camera.width}), "
                                                       f"got {z.shape}")
            priors[s] = heights_from_depth(z, camera)
    gap = None
    if priors["front"] is not None and (n / "prior_gap.exr").is_file():
        g = read_exr(n / "prior_gap.exr")
        if "near" not in g or "far" not in g or g["near"].shape != (camera.height, camera.width):
            raise InputError(n / "prior_gap.exr", f"expected channels 'near' and 'far' of ({camera.height}, "
                                                  f"{camera.width}), got {sorted(g)}")
        gap = (heights_from_depth(g["near"], camera), heights_from_depth(g["far"], camera))
    fitted = priors["front"] is not None and read_provenance(n).get("prior_source") == "fitted"
    holed = stitch(maps["front"], maps["back"], camera, params, weights["front"], weights["back"],
                   priors["front"], priors["back"], prior_fitted=fitted, prior_gap=gap)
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
