"""Front/back alignment of two integrated depth maps (paper §3.2, Figure 5).

Normal integration fixes each depth map up to a free constant, so the back map must be moved
along z before the two surfaces form one body. Both rules below move the **back** map only;
the front keeps the frame the depth stage gave it. Heights are camera-frame z (front above
back, DESIGN §2).

``top`` (the paper): the highest point of the mask (its topmost row; the median over the
pixels of that row) gets the same depth on both maps. Errors of the integration then grow
towards the feet.

``contour`` (default): front and back meet along the silhouette. At a contour pixel p (a mask
pixel with a 4-neighbour outside) a smooth closed surface is not yet closed: its rim is half
a pixel further out, where the surface turns vertical. Near such a rim the depth behaves like
``z0 +- c sqrt(d)`` (d = distance to the rim), so each map's rim height is extrapolated from p
and its inward neighbour q (the 8-neighbour best aligned with the inward contour normal n, the
gradient of the Gaussian-smoothed mask)::

        front   z_f(q)  z_f(p)
                 *------*.
                          '.  rim  z0_f = z_f(p) - k (z_f(q) - z_f(p)),   k = sqrt(d_p) / (sqrt(d_q) - sqrt(d_p))
        back              .'       z0_b = z_b(p) + k (z_b(p) - z_b(q))
                 *------*'
                 q      p  | silhouette; d_p = max(|n_v|, |n_u|) / 2 (the middle of the range a
                                 contour pixel's distance to the rim can take), d_q = d_p + (q - p).n

(the slope terms are clamped at 0, so a flat or noisy rim falls back to the raw depth). The
offset of each connected component of the mask (4-connected: what normal integration sees as
one piece) is the median of ``z0_f - z0_b`` over its contour pixels: an L1 (robust
least-squares) fit, in which walls and occlusions along a minority of the contour do not count.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_FOUR = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], bool)


@dataclass(frozen=True)
class Alignment:
    """The result of :func:`align_back`.

    Attributes
    ----------
    height_back : (H, W) float64
        The back heights moved by their component's offset (NaN where the input was NaN).
    offset : (H, W) float64
        The offset added to each back pixel (NaN outside the common mask's components).
    labels : (H, W) int32
        Component of each pixel of the common mask (1..n), 0 elsewhere.
    components : list of dict
        Per component: ``label``, ``pixels``, ``contour_pixels``, ``offset``.
    method : str
    """

    height_back: np.ndarray
    offset: np.ndarray
    labels: np.ndarray
    components: list
    method: str


def contour_mask(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels of ``mask`` with a 4-neighbour outside it (the image border counts as outside)."""
    from scipy.ndimage import binary_erosion

    return mask & ~binary_erosion(mask, structure=_FOUR, border_value=0)


def rim_heights(hf: np.ndarray, hb: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rim heights of the front and back maps at the contour pixels (module docstring).

    Parameters
    ----------
    hf, hb : (H, W) float
        Front and back heights, finite on ``mask``.
    mask : (H, W) bool

    Returns
    -------
    pix : (k,) int64      flat indices of the contour pixels
    rim_f, rim_b : (k,) float64
    """
    r = rim_samples(hf, hb, mask)
    return r.pix, r.rim_f, r.rim_b


@dataclass(frozen=True)
class RimSamples:
    """Per contour pixel (:func:`rim_samples`): ``pix`` (k,) int64 flat index; ``rim_f``,
    ``rim_b`` (k,) float64 rim heights; ``slope_f``, ``slope_b`` (k,) float64, how fast each
    surface falls towards the rim (height units per pixel, >= 0; 0 where no inward neighbour)."""

    pix: np.ndarray
    rim_f: np.ndarray
    rim_b: np.ndarray
    slope_f: np.ndarray
    slope_b: np.ndarray


@dataclass(frozen=True)
class RimGeometry:
    """Per contour pixel of a mask (:func:`rim_geometry`): ``pix`` (k,) int64 flat index; ``inner``
    (k,) int64 flat index of its inward neighbour q (``pix`` itself where there is none);
    ``k`` (k,) float64 the extrapolation factor of the module docstring (0 where there is no
    inward neighbour); ``step`` (k,) float64 the inward progress of the step p -> q (pixels);
    ``inward`` (k, 2) float64 the unit inward contour normal (v, u); ``dist`` (k,) float64 the
    distance d_p from p to the rim (pixels)."""

    pix: np.ndarray
    inner: np.ndarray
    k: np.ndarray
    step: np.ndarray
    inward: np.ndarray
    dist: np.ndarray


def rim_geometry(mask: np.ndarray) -> RimGeometry:
    """The contour pixels of ``mask``, their inward neighbours and extrapolation factors (module
    docstring): the rim height of a surface z is ``z(p) - k (z(q) - z(p))``, linear in z."""
    from scipy.ndimage import gaussian_filter

    H, W = mask.shape
    smooth = gaussian_filter(np.pad(mask, 2).astype(np.float64), 1.0)[2:-2, 2:-2]
    gv, gu = np.gradient(smooth)
    cont = contour_mask(mask)
    vs, us = np.nonzero(cont)
    nv, nu = gv[vs, us], gu[vs, us]
    nn = np.hypot(nv, nu)
    ok_n = nn > 1e-9
    nv = np.where(ok_n, nv / np.maximum(nn, 1e-12), 0.0)
    nu = np.where(ok_n, nu / np.maximum(nn, 1e-12), 1.0)
    best = np.full(len(vs), -np.inf)
    step = np.zeros(len(vs))
    bv, bu = vs.copy(), us.copy()
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            if dv == du == 0:
                continue
            v2, u2 = vs + dv, us + du
            ok = (v2 >= 0) & (v2 < H) & (u2 >= 0) & (u2 < W)
            ok[ok] &= mask[v2[ok], u2[ok]]
            proj = dv * nv + du * nu                      # inward progress of the step
            score = np.where(ok, proj / np.hypot(dv, du), -np.inf)
            take = score > best
            best[take] = score[take]
            step[take] = proj[take]
            bv[take], bu[take] = v2[take], u2[take]
    # a contour pixel lies within max(|n_v|, |n_u|) of the rim; take the middle of that range
    d_p = 0.5 * np.maximum(np.abs(nv), np.abs(nu))
    d_q = d_p + step
    inward = (step > 0.2) & np.isfinite(best)
    k = np.where(inward, np.sqrt(d_p) / np.maximum(np.sqrt(np.maximum(d_q, 0)) - np.sqrt(d_p), 1e-9), 0.0)
    pix = vs * W + us
    return RimGeometry(pix=pix, inner=np.where(inward, bv * W + bu, pix), k=k,
                       step=np.where(inward, np.maximum(step, 1e-9), 0.0), inward=np.stack([nv, nu], 1), dist=d_p)


def rim_samples(hf: np.ndarray, hb: np.ndarray, mask: np.ndarray) -> RimSamples:
    """:func:`rim_heights` with the slopes of both surfaces towards the rim. A true rim has both
    surfaces turning vertical there (large slopes); a contour pixel where a surface still faces
    the camera (a sole, a hem seen edge-on) is a wall, where front and back do not meet."""
    r = rim_geometry(mask)
    inward = r.step > 0
    f, b = np.asarray(hf).ravel(), np.asarray(hb).ravel()
    zf_p, zb_p = f[r.pix].astype(np.float64), b[r.pix].astype(np.float64)
    zf_q, zb_q = f[r.inner].astype(np.float64), b[r.inner].astype(np.float64)
    rim_f = zf_p - r.k * np.maximum(zf_q - zf_p, 0.0)
    rim_b = zb_p + r.k * np.maximum(zb_p - zb_q, 0.0)
    length = np.where(inward, r.step, 1.0)
    return RimSamples(pix=r.pix, rim_f=rim_f, rim_b=rim_b,
                      slope_f=np.where(inward, np.maximum(zf_q - zf_p, 0.0) / length, 0.0),
                      slope_b=np.where(inward, np.maximum(zb_p - zb_q, 0.0) / length, 0.0))


def _check_pair(hf: np.ndarray, hb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    hf = np.asarray(hf)
    hb = np.asarray(hb)
    if hf.ndim != 2 or not np.issubdtype(hf.dtype, np.floating):
        raise ValueError(f"height_front must be (H, W) float, got {hf.shape} {hf.dtype}")
    if hb.shape != hf.shape or not np.issubdtype(hb.dtype, np.floating):
        raise ValueError(f"height_back must be {hf.shape} float like height_front, got {hb.shape} {hb.dtype}")
    return hf.astype(np.float64), hb.astype(np.float64)


def align_back(height_front: np.ndarray, height_back: np.ndarray, method: str = "contour") -> Alignment:
    """Move the back map along z so that it fits the front one.

    Parameters
    ----------
    height_front, height_back : (H, W) float
        Camera-frame z of the front and back surfaces, NaN outside their masks.
    method : "contour" or "top"
        See the module docstring.

    Returns
    -------
    Alignment
    """
    from scipy.ndimage import label

    hf, hb = _check_pair(height_front, height_back)
    if method not in ("contour", "top"):
        raise ValueError(f"method must be 'contour' or 'top', got {method!r}")
    mask = np.isfinite(hf) & np.isfinite(hb)
    if not mask.any():
        raise ValueError("the front and back depth maps share no valid pixel")
    labels, n = label(mask, structure=_FOUR)
    offset = np.full(hf.shape, np.nan)
    comps = []
    if method == "top":
        rows = np.nonzero(mask.any(axis=1))[0]
        top = rows[0]
        cols = np.nonzero(mask[top])[0]
        off = float(np.median(hf[top, cols] - hb[top, cols]))
        offset[labels > 0] = off
        for c in range(1, n + 1):
            comps.append({"label": c, "pixels": int((labels == c).sum()), "contour_pixels": 0, "offset": off})
    else:
        pix, rf, rb = rim_heights(hf, hb, mask)
        lab_c = labels.ravel()[pix]
        diff = rf - rb
        for c in range(1, n + 1):
            sel = lab_c == c
            off = float(np.median(diff[sel])) if sel.any() else 0.0
            offset[labels == c] = off
            comps.append({"label": c, "pixels": int((labels == c).sum()), "contour_pixels": int(sel.sum()),
                          "offset": off})
    # back pixels outside the common mask: nearest component's offset is unknown -> median of all
    out_b = np.isfinite(hb) & ~mask
    if out_b.any():
        offset[out_b] = float(np.median([c["offset"] for c in comps]))
    return Alignment(height_back=hb + np.nan_to_num(offset), offset=offset, labels=labels.astype(np.int32),
                     components=comps, method=method)


def back_in_front(height_front: np.ndarray, height_back: np.ndarray) -> np.ndarray:
    """(H, W) bool: back points that lie in front of the front surface (``z_b > z_f``), which the
    paper discards (§3.2, Figure 5(e, f))."""
    hf, hb = _check_pair(height_front, height_back)
    with np.errstate(invalid="ignore"):
        return np.isfinite(hf) & np.isfinite(hb) & (hb > hf)
