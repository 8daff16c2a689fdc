"""Stage ``depth``: front and back normal maps -> depth maps by bilateral normal integration.

Reads from the ``normals`` folder: ``normal_front.exr``, ``normal_back.exr`` (channel "RGB",
camera frame), ``mask_front.png``, ``mask_back.png``, ``camera.json``; with ``prior_weight > 0``
also ``prior_front.exr`` / ``prior_back.exr`` (channel "Z", the body-model depth in the depth
conventions, NaN where there is none).

Writes ``depth_front.exr``, ``depth_back.exr`` (channel "Z", NaN outside the valid pixels;
orthographic: camera-frame z, the back surface's z is in the front camera frame too, see
:mod:`stages.depth.views`; perspective: distance along the axis), ``weights_front.exr``,
``weights_back.exr`` (channels "wu", "wv"), a PNG preview of each EXR, ``camera.json`` (copied
through) and ``log.json`` (iterations, energies, solver, seconds, the offset rule and the
counts of repaired input).

Offsets: each map is integrated on its own, so each has a free offset per mask component; the
rule that fixes it (:data:`stages.depth.bini.OFFSET_RULE`) is written in ``log.json``. The
stitch stage aligns front and back.
"""
from __future__ import annotations

import dataclasses
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline import io
from pipeline.camera import Camera
from pipeline.errors import InputError
from pipeline.stage import Inputs, stage
from stages.common.provenance import read_provenance

from .band import BandParams
from .band import bounds as band_bounds
from .band import thickness as band_thickness
from .bini import OFFSET_RULE, BilateralIntegrator
from .solvers import DEFAULT_SOLVER
from .joint import integrate_pair
from .views import integrate_back


@dataclass(frozen=True)
class DepthParams:
    """The ``depth:`` section of params.yaml.

    k : sigmoid sharpness of the bilateral weights (0 = plain least squares)
    max_iter, tol : IRLS limit and relative-energy stop
    solver : "amg" (fast default), "cg-jacobi" (published baseline), "cg-jacobi-c" (the baseline's
             iteration in compiled C: the same numbers, ~2x faster on one thread, 2.6-4.6x on
             two), "amg-jacobi" (amg first solve, then the baseline's, compiled: the published
             DiLiGenT figures or better) or "direct" (small inputs)
    rtol : relative residual of each linear solve
    prior_weight : weight of the prior depth term (reads prior_*.exr when > 0). Off by default. The
                   bundled prior is the *naked* body (~2.3 cm inside the clothes of p00_skirt), and
                   ``bench/k_sweep.py --param depth.prior_weight`` on the 8 people at 512^2 gives
                   ``ours`` Chamfer mean / median 0.652 / 0.573 cm at 0, 0.624 / 0.586 at 1e-6,
                   0.622 / 0.579 at 2e-6, 0.530 / 0.570 at 3e-6, 0.569 / 0.582 at 5e-6, 0.690 /
                   0.646 at 1e-5 and 2.4-2.8 cm at 1e-3..1e-1. A tiny weight repairs
                   BiNI's offsets across occlusions (p05_walk_skirt 1.67 -> 0.78 cm at 3e-6) but
                   pulls well-integrated people onto the body (p01_dress 0.21 -> 0.39 cm), the
                   curve is not monotone, and the medians barely move, so it is not a default
    band_weight : > 0 (and a body prior): the prior term, at this weight, penalises only a depth
                 outside the clothing band (:mod:`stages.depth.band`: on or outside the body, at
                 most ``band_base + band_loose * (local sideways stand-off of the clothed
                 silhouette)`` off it, at most ``band_tol`` inside it) instead of any distance to
                 the naked body; it replaces ``prior_weight``'s two-sided prior. 1e-3: with network
                 normals and the rim term the stitched mesh is 1.08 cm from the scan at 1e-3 and
                 1.33 at 1e-2 (the narrower band first tried; ``bench/depth_priors.py``)
    band_base, band_loose, band_radius, band_tol : the band's shape (:class:`stages.depth.band.BandParams`)
    rim_weight : > 0 integrates front and back together, tied along the silhouette with this weight
                 (:mod:`stages.depth.joint`, ECON's d-BiNI coupling); 0 integrates them one at a time
                 (coarse_to_fine applies to that case only). 1 (a rim residual of one pixel costs
                 what a unit slope error does) was the first value measured and is not swept
    rim_nz : contour pixels whose normal faces the camera more than this (|n_z|) are walls, not rims
    rim_huber : the rim term is quadratic up to this many pixel sizes of residual, linear beyond
    trust_rendered : normals rendered from the scan (``normals.source: render``, the ablation) are
                 integrated one map at a time without the band (the rim term and the band are
                 priors against the errors of predicted normals; on exact normals they only bend
                 the surface)
    nonpositive : "clamp" normals that face away from the camera (counted in log.json) or "raise"
    clamp_nz : the facing component a clamped normal gets
    perspective : perspective coefficients, "bini" (the reference implementation's) or "exact"
    coarse_to_fine : levels of half-resolution starts (0 = none)
    rim_tol : pixels on the mask's boundary whose normal, as read, is off unit length by more than
              this are an anti-aliased rim (an image-format map blended with its black background,
              ICON's normal_F / normal_B) and are left out (:mod:`stages.depth.rim`; 0 = off). Unit
              normals (EXR, renders, the network) have none; on 8-bit maps of the bundled people it
              halves the IRLS iterations (``bench/integration.py --icon``)
    """

    k: float = 2.0
    max_iter: int = 100
    tol: float = 1e-4
    solver: Literal["amg", "cg-jacobi", "cg-jacobi-c", "amg-jacobi", "direct"] = DEFAULT_SOLVER
    rtol: float = 1e-3
    prior_weight: float = 0.0
    band_weight: float = 1e-3
    band_base: float = BandParams.base        # the band's shape: one set of defaults, BandParams'
    band_loose: float = BandParams.loose
    band_radius: float = BandParams.radius
    band_tol: float = BandParams.tol
    rim_weight: float = 1.0
    rim_nz: float = 0.5
    rim_huber: float = 3.0
    trust_rendered: bool = True
    nonpositive: Literal["clamp", "raise"] = "clamp"
    clamp_nz: float = 0.1
    perspective: Literal["bini", "exact"] = "bini"
    coarse_to_fine: int = 0
    rim_tol: float = 0.05


def _read_side(d: Path, side: str, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    npath, mpath = d / f"normal_{side}.exr", d / f"mask_{side}.png"
    normals, _ = io.read_normal_map(npath)
    mask = io.read_mask(mpath)
    shape = (cam.height, cam.width)
    if normals.shape != shape + (3,):
        raise InputError(npath, f"normal map must be {shape + (3,)} like camera.json, got {normals.shape}")
    if mask.shape != shape:
        raise InputError(mpath, f"mask must be {shape} like camera.json, got {mask.shape}")
    if not mask.any():
        raise InputError(mpath, "mask must contain at least one pixel, got an empty mask")
    inside = normals[mask]
    if not np.all(np.isfinite(inside)) or np.any(np.linalg.norm(inside, axis=1) < 1e-6):
        raise InputError(npath, "normals must be finite and non-zero inside the mask, got NaN/inf or zero vectors")
    return normals, mask


def _band_bounds(prior: np.ndarray, mask: np.ndarray, side: str, cam: Camera, params: DepthParams):
    """The clothing band of one map (:mod:`stages.depth.band`) -> ((lo, hi), what the log says)."""
    bp = BandParams(base=params.band_base, loose=params.band_loose, radius=params.band_radius, tol=params.band_tol)
    body = np.isfinite(prior)
    persp = cam.projection == "perspective"
    # lengths on the image: a perspective pixel spans (distance / fx) at the body's distance
    px = float(np.median(prior[body]) / cam.Kmat[0, 0]) if persp and body.any() else cam.pixel_size
    m = band_thickness(mask, body, px, bp)
    lo, hi = band_bounds(prior, m, side, bp, perspective=persp)
    on = body & mask
    info = {"pixels": int(on.sum()), "thickness_median": float(np.median(m[on])) if on.any() else None,
            "thickness_max": float(m[on].max()) if on.any() else None, "params": dataclasses.asdict(bp)}
    return (lo, hi), info


def _preview_depth(depth: np.ndarray) -> np.ndarray:
    ok = np.isfinite(depth)
    img = np.zeros(depth.shape, np.uint8)
    if ok.any():
        lo, hi = np.percentile(depth[ok], [1, 99])
        img[ok] = np.clip(40 + 215 * (depth[ok] - lo) / max(hi - lo, 1e-12), 0, 255).astype(np.uint8)
    return img


def _preview_weights(wu: np.ndarray, wv: np.ndarray) -> np.ndarray:
    ok = np.isfinite(wu)
    img = np.zeros(wu.shape + (3,), np.uint8)
    img[ok, 0] = (255 * wu[ok]).astype(np.uint8)
    img[ok, 1] = (255 * wv[ok]).astype(np.uint8)
    img[ok, 2] = 128
    return img


def _preload(params: DepthParams) -> tuple[str, ...]:
    """Libraries the runner may import while earlier tasks run (the image codecs, the band's distance transforms and the multigrid solver)."""
    return ("cv2", "scipy.ndimage", "pyamg", "OpenEXR")


@stage(name="depth", after=("normals",), params=DepthParams,
       outputs=("depth_front.exr", "depth_back.exr", "weights_front.exr", "weights_back.exr",
                "depth_front.png", "depth_back.png", "weights_front.png", "weights_back.png",
                "camera.json", "log.json"),
       preload=_preload)
def run(inputs: Inputs, params: DepthParams, out: Path) -> None:
    """Integrate the front and back normal maps into depth maps (bilateral normal integration)."""
    d = inputs["normals"]
    cam = Camera.load(d / "camera.json")
    K = cam.Kmat if cam.projection == "perspective" else None
    log = {"solver": params.solver, "k": params.k, "max_iter": params.max_iter, "tol": params.tol,
           "rtol": params.rtol, "projection": cam.projection, "offset_rule": OFFSET_RULE,
           "back_map": "negated normals integrated on the front camera's grid (same rays, far surface; the "
                       "front map's pixel graph is reused when the masks agree)",
           "perspective": params.perspective, "coarse_to_fine": params.coarse_to_fine, "rim_tol": params.rim_tol,
           "stop_rule": "relative change of the stacked-system energy < tol (BiNI reference); 'energies' is eq. 3",
           "sides": {}}
    total = time.perf_counter()
    # normals rendered from the scan are exact up to rasterisation: the rim term and the band (priors
    # against the errors of predicted normals) only bend them (module docstring of DepthParams)
    source = read_provenance(d)["source"]
    exact = params.trust_rendered and source == "render"
    rim_weight = 0.0 if exact else params.rim_weight
    band = params.band_weight > 0 and not exact and all((d / f"prior_{s}.exr").is_file() for s in ("front", "back"))
    weight = params.band_weight if band else params.prior_weight
    log.update({"normals_source": source, "rim_weight": rim_weight, "band_weight": params.band_weight if band else 0.0,
                "prior_weight": 0.0 if band else params.prior_weight})
    maps, priors = {}, {}
    for side in ("front", "back"):
        maps[side] = _read_side(d, side, cam)
        prior = bounds = None
        if weight > 0:
            prior = io.read_exr_channel(d / f"prior_{side}.exr", "Z")
            if prior.shape != maps[side][1].shape:
                raise InputError(d / f"prior_{side}.exr",
                                 f"prior must be {maps[side][1].shape} like the mask, got {prior.shape}")
            if band:
                bounds, log_band = _band_bounds(prior, maps[side][1], side, cam, params)
                log.setdefault("band", {})[side] = log_band
                prior = None
        priors[side] = (prior, bounds)
    kw = dict(k=params.k, max_iter=params.max_iter, tol=params.tol, solver=params.solver, rtol=params.rtol,
              prior_weight=weight, nonpositive=params.nonpositive, clamp_nz=params.clamp_nz,
              perspective=params.perspective, rim_tol=params.rim_tol)
    results, seconds = {}, {}
    if rim_weight > 0:
        t0 = time.perf_counter()
        try:
            results["front"], results["back"], log["joint"] = integrate_pair(
                maps["front"][0], maps["back"][0], maps["front"][1], maps["back"][1], pixel_size=cam.pixel_size,
                K=K, rim_weight=rim_weight, rim_nz=params.rim_nz, rim_huber=params.rim_huber,
                prior_front=priors["front"][0], prior_back=priors["back"][0], bounds_front=priors["front"][1],
                bounds_back=priors["back"][1], **kw)
        except ValueError as exc:
            raise InputError(d / "normal_front.exr", f"front + back integration: {exc}") from None
        seconds["front"] = seconds["back"] = time.perf_counter() - t0
    else:
        integ = None
        for side in ("front", "back"):
            normals, mask = maps[side]
            side_kw = dict(kw, prior=priors[side][0], prior_bounds=priors[side][1],
                           coarse_to_fine=params.coarse_to_fine)
            t0 = time.perf_counter()
            try:
                if side == "front":
                    integ = BilateralIntegrator(mask, pixel_size=cam.pixel_size, K=K)
                    results[side] = integ.integrate(normals, **side_kw)
                else:   # reuses the front's pixel graph where the masks agree
                    results[side] = integrate_back(normals, mask, pixel_size=cam.pixel_size, K=K, integrator=integ,
                                                   **side_kw)
            except ValueError as exc:
                raise InputError(d / f"normal_{side}.exr", str(exc)) from None
            seconds[side] = time.perf_counter() - t0
    for side in ("front", "back"):
        res, mask = results[side], maps[side][1]
        io.write_exr(out / f"depth_{side}.exr", {"Z": res.depth.astype(np.float32)})
        io.write_exr(out / f"weights_{side}.exr", {"wu": res.w_u.astype(np.float32), "wv": res.w_v.astype(np.float32)})
        io.write_png(out / f"depth_{side}.png", _preview_depth(res.depth))
        io.write_png(out / f"weights_{side}.png", _preview_weights(res.w_u, res.w_v))
        log["sides"][side] = {
            "pixels": int(mask.sum()), "valid_pixels": int(res.valid.sum()), "iterations": res.iterations,
            "converged": res.converged, "energies": res.energies.tolist(),
            "stop_energies": res.stop_energies.tolist(),
            "linear_iterations": res.linear_iterations.tolist(), "setups": res.setups, "seconds": seconds[side],
            "components": res.n_components, "renormalised_normals": res.n_renormalised,
            "clamped_normals": res.n_clamped, "isolated_pixels_dropped": res.n_isolated,
            "rim_pixels_dropped": res.n_rim}
    log["seconds"] = time.perf_counter() - total
    shutil.copyfile(d / "camera.json", out / "camera.json")
    io.write_json(out / "log.json", log)
