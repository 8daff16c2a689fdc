"""The clothing band: where a clothed surface may lie relative to the body prior.

Clothing lies on the body or outside it, never inside, and it stands off the body by no more than
the garment allows. Along a camera ray through a pixel where the body prior is seen, the front
clothed surface is therefore between the body's front and the body's front plus a thickness, and
the back surface between the body's back minus a thickness and the body's back::

    front map:   z_body  - tol   <=  z  <=  z_body + m(p)        (orthographic z, nearer = larger)
    back map:    z_body  - m(p)  <=  z  <=  z_body + tol

The integration (:mod:`stages.depth.bini`, ``prior_bounds``) penalises only the distance of the
depth to this interval, so inside the band the shape is BiNI's alone; the band repairs what the
normals cannot fix, a low-frequency drift of the integrated surface into the body or far out of
it, without pulling loose clothing onto the body (the two-sided prior's failure on dresses).

The thickness ``m(p)`` is read from the image: a garment that stands off the body sideways (the
clothed silhouette reaching beyond the body's silhouette) stands off it by a similar amount
towards the camera, so ::

    m(p) = base + loose * max { e(q) : |q - p| <= radius }

with ``e(q)`` the distance from a clothed pixel q outside the body's silhouette to that silhouette
(0 on the body). Tight clothing gives m ~ base; a skirt gives the flare of the skirt near it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BandParams:
    """Shape of the band (lengths in the depth units of the camera: metres for the bundled data).

    base : thickness every garment may have
    loose : factor on the local sideways stand-off of the clothed silhouette
    radius : neighbourhood in which the sideways stand-off counts
    tol : how far inside the body the clothed surface may go (the body prior's error, skin under
          tight clothes)

    The defaults were chosen on 40 generated people (``cache/train_people2``, every 10th; not the
    bundled benchmark people), rendered as ``prepare`` renders: the true clothed surface is
    inside the body by more than 1 cm nowhere, and beyond the band on 0.26 % of the body's pixels
    (90th percentile over the maps 0.45 %; 12 % with base 3 cm, loose 1, radius 15 cm). Loose
    garments stand off far towards the camera, so the upper edge is generous (median 23 cm) and
    the lower edge, no clothing inside the body, carries most of the information.
    """

    base: float = 0.05
    loose: float = 3.0
    radius: float = 0.3
    tol: float = 0.01

    def __post_init__(self) -> None:
        for k in ("base", "loose", "radius", "tol"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (np.isfinite(v) and v >= 0):
                raise ValueError(f"band {k} must be a finite number >= 0, got {v!r}")


def standoff(mask: np.ndarray, body: np.ndarray, pixel_size: float) -> np.ndarray:
    """(H, W) distance from each clothed pixel off the body's silhouette to that silhouette.

    Parameters
    ----------
    mask : (H, W) bool   the clothed silhouette
    body : (H, W) bool   the body prior's silhouette (where the prior is finite)
    pixel_size : float   depth units per pixel (> 0)

    Returns
    -------
    (H, W) float64, 0 on the body and outside ``mask``; all zeros when ``body`` is empty.
    """
    from scipy import ndimage

    mask, body = np.asarray(mask, bool), np.asarray(body, bool)
    if mask.shape != body.shape:
        raise ValueError(f"mask and body silhouettes must have one shape, got {mask.shape} and {body.shape}")
    if not (np.isfinite(pixel_size) and pixel_size > 0):
        raise ValueError(f"pixel_size must be > 0, got {pixel_size!r}")
    e = np.zeros(mask.shape)
    if not body.any():
        return e
    d = ndimage.distance_transform_edt(~body)
    off = mask & ~body
    e[off] = d[off] * pixel_size
    return e


def thickness(mask: np.ndarray, body: np.ndarray, pixel_size: float, params: BandParams) -> np.ndarray:
    """(H, W) band thickness ``m(p)`` (module docstring), defined everywhere (use it where the prior is)."""
    from scipy import ndimage

    e = standoff(mask, body, pixel_size)
    r = int(round(params.radius / pixel_size))
    if r > 0 and e.any():
        # a square window of side 2r+1 (separable, fast); the disc it contains is the contract's
        # neighbourhood, the corners add at most a factor sqrt(2) of reach
        e = ndimage.maximum_filter(e, size=2 * r + 1, mode="constant", cval=0.0)
    return params.base + params.loose * e


def bounds(prior: np.ndarray, m: np.ndarray, side: str, params: BandParams,
           perspective: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of the clothed depth at each pixel, in the depth map's own convention.

    Parameters
    ----------
    prior : (H, W) float      the body's depth in the map's convention (orthographic camera-frame z;
                              perspective: distance along the axis); NaN off the body
    m : (H, W) float          band thickness (:func:`thickness`)
    side : "front" or "back"  which surface the map holds (the front is nearer the camera)
    perspective : bool        the depth is a distance along the axis (nearer = smaller)

    Returns
    -------
    lo, hi : (H, W) float64, lo <= hi, NaN where the prior is NaN.
    """
    if side not in ("front", "back"):
        raise ValueError(f"side must be 'front' or 'back', got {side!r}")
    p = np.asarray(prior, np.float64)
    m = np.broadcast_to(np.asarray(m, np.float64), p.shape)
    out_, in_ = m, np.full(p.shape, params.tol)
    # +1: outwards is +z (orthographic front) ; the back and a perspective distance run the other way
    sign = (1.0 if side == "front" else -1.0) * (-1.0 if perspective else 1.0)
    a, b = p - sign * in_, p + sign * out_
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    if perspective:
        lo = np.maximum(lo, 1e-3 * np.where(np.isfinite(p), p, 1.0))   # a distance stays > 0
    return lo, hi
