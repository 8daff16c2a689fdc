"""Keep the completed side strip inside the person's silhouette (the visual hull's constraint).

Every point of the person projects inside the mask, and the front and back surfaces end at its
outline. The k-band shape ``X_k`` (eq. 6) is round where the closed mesh turns from front to
back, so the Laplacian edit (eq. 7) bows the strip outwards, and part of it then projects past
the outline: on the 8 bundled people (ground-truth normals) 2.5-26 % of ``ours``' strip points
lie more than half a pixel outside the mask, up to 2.1 px, where ``linear`` has none (its rows
run between two rims on the outline) and the scan itself at most 0.05 % (up to 0.72 px).
:func:`clamp_to_silhouette` moves such points back to the outline (within a margin) in the image plane,
each at its own depth: where the strip meets the outline the surface runs along the viewing
ray, so the move takes out the part of the bow that the mask rules out and leaves the depth,
which the mask does not see, to the edit.

Distances are in pixels, from :func:`signed_distance`: negative inside, positive outside, 0 on
the mask's pixel edges, with slope 1 across them under bilinear interpolation.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.camera import Camera

# how far past the grid a point may project and still be pulled back along a true gradient
PAD = 8


@dataclass(frozen=True)
class SignedDistance:
    """A mask's signed distance (pixels) on its grid padded by :data:`PAD` on every side.

    Attributes
    ----------
    values : (H + 2 PAD, W + 2 PAD) float64   < 0 inside, > 0 outside, 0 at the pixel edges of the outline
    grad_v, grad_u : same shape, float64      its gradient along rows and columns
    """

    values: np.ndarray
    grad_v: np.ndarray
    grad_u: np.ndarray

    def sample(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bilinear values and unit gradients at (n, 2) pixel coordinates (u, v) of the
        unpadded grid: ((n,) float64, (n, 2) float64 as (du, dv)); coordinates past the padded
        grid read its border."""
        from scipy import ndimage as ndi

        c = [np.asarray(uv[:, 1], np.float64) + PAD, np.asarray(uv[:, 0], np.float64) + PAD]
        d = ndi.map_coordinates(self.values, c, order=1, mode="nearest")
        g = np.stack([ndi.map_coordinates(self.grad_u, c, order=1, mode="nearest"),
                      ndi.map_coordinates(self.grad_v, c, order=1, mode="nearest")], axis=1)
        return d, g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)


def signed_distance(mask: np.ndarray) -> SignedDistance:
    """The signed distance of a (H, W) bool mask (module docstring), padded by :data:`PAD`.

    Raises ValueError on a mask that is not 2-D or has no pixel set.
    """
    from scipy import ndimage as ndi

    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask must be (H, W), got shape {m.shape}")
    m = m.astype(bool)
    if not m.any():
        raise ValueError("mask has no pixel set")
    m = np.pad(m, PAD)
    # a pixel centre lies half a pixel inside its edges: -0.5 at the last pixel inside, +0.5 at
    # the first outside (centre-to-centre distances less that half pixel), so that the values
    # run with slope 1 across the outline and a step by the excess lands on it
    sd = np.where(m, 0.5 - ndi.distance_transform_edt(m), ndi.distance_transform_edt(~m) - 0.5)
    gv, gu = np.gradient(sd)
    return SignedDistance(sd, gv, gu)


@dataclass(frozen=True)
class Clamp:
    """The result of :func:`clamp_to_silhouette`.

    Attributes
    ----------
    V : (n, 3) float64      the points, those of ``region`` that projected past the outline moved
    moved : (n,) bool       which points moved
    outside_before : int    points of ``region`` more than ``margin`` outside, before
    outside_after : int     and after
    max_excess_px : float   the largest distance past ``margin`` before the clamp (pixels)
    """

    V: np.ndarray
    moved: np.ndarray
    outside_before: int
    outside_after: int
    max_excess_px: float

    def stats(self) -> dict:
        return {"moved": int(self.moved.sum()), "outside_before": self.outside_before,
                "outside_after": self.outside_after, "max_excess_px": self.max_excess_px}


def clamp_to_silhouette(V: np.ndarray, region: np.ndarray, mask: np.ndarray, camera: Camera,
                        margin: float = 0.5, sdf: SignedDistance | None = None, steps: int = 24) -> Clamp:
    """Move the points of ``region`` that project more than ``margin`` pixels outside ``mask``
    back to ``margin`` from its outline, in the image plane, at their own depth.

    Each such point moves against the distance's gradient at its pixel, as far as the distance
    falls to ``margin`` along that line (bisection): one step by the excess would do for a
    straight outline, but the bilinear gradient of a pixelated curve is off by a few degrees.
    The move is at most a pixel longer than the excess; a point whose line does not reach the
    margin within that (between two outlines, where the gradient has no direction) stays.

    Parameters
    ----------
    V : (n, 3) float            camera-frame points (``camera``'s frame, as ``interpolated.ply``)
    region : (n,) bool          the points that may move (the completed strip)
    mask : (H, W) bool          the person's silhouette on ``camera``'s pixel grid
    camera : Camera
    margin : float              how far past the outline (pixels) a point may stay (the stage's
                                default: ``CompleteParams.silhouette_margin``)
    sdf : SignedDistance or None   :func:`signed_distance` of ``mask`` when the caller has it
    steps : int                 bisection steps (24: a move of a few pixels to 1e-6 px)

    Returns
    -------
    Clamp
    """
    P = np.asarray(V, np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"V must be (n, 3), got {P.shape}")
    reg = np.asarray(region, bool)
    if reg.shape != (len(P),):
        raise ValueError(f"region must be ({len(P)},) bool, got {reg.shape}")
    if np.shape(mask) != (camera.height, camera.width):
        raise ValueError(f"mask must be ({camera.height}, {camera.width}) like the camera, got {np.shape(mask)}")
    if margin < 0 or steps < 1:
        raise ValueError(f"margin must be >= 0 and steps >= 1, got {margin} and {steps}")
    if camera.projection == "perspective" and np.any(P[reg, 2] >= 0):
        raise ValueError("every point of region must lie in front of the perspective camera (z < 0)")
    sdf = signed_distance(mask) if sdf is None else sdf
    out = P.copy()
    idx = np.nonzero(reg)[0]
    d, g = sdf.sample(camera.project(out[idx])[0])
    far = d > margin
    excess = float(np.max(d - margin, initial=0.0))
    live, d, g = idx[far], d[far], g[far]
    moved = np.zeros(len(P), bool)
    if len(live):
        uv, depth = camera.project(out[live])
        t0 = d - margin
        # where the distance runs with slope 1 (a straight stretch of outline) the step by the
        # excess lands on the margin exactly; elsewhere bisect within one pixel more than it
        d0, _ = sdf.sample(uv - t0[:, None] * g)
        exact = np.abs(d0 - margin) <= 1e-9
        lo, hi = np.zeros(len(live)), t0 + 1.0
        dh, _ = sdf.sample(uv - hi[:, None] * g)
        # a point whose line does not come back inside within that (between two limbs' outlines,
        # where the gradient has no direction) stays where the edit put it
        ok = exact | (dh <= margin)
        for _ in range(steps):
            mid = 0.5 * (lo + hi)
            dm, _ = sdf.sample(uv - mid[:, None] * g)
            lo, hi = np.where(dm > margin, mid, lo), np.where(dm > margin, hi, mid)
        hi = np.where(exact, t0, hi)
        live, uv, depth, g, hi = live[ok], uv[ok], depth[ok], g[ok], hi[ok]
        out[live] = camera.unproject(uv - hi[:, None] * g, depth)
        moved[live] = True
    d, _ = sdf.sample(camera.project(out[idx])[0])
    return Clamp(out, moved, int(far.sum()), int((d > margin + 1e-6).sum()), excess)
