"""The anti-aliased rim of a normal map stored as an image (ICON / ECON ``normal_F`` PNGs).

Such a map stores ``(n + 1) / 2`` on a black background and is anti-aliased: a pixel on the
silhouette that the surface covers only partly holds the blend
``c (n + 1) / 2 + (1 - c) 0``, so it decodes to ``n' = c (n + 1) - 1``, pulled towards
``(-1, -1, -1)``: a wrong normal whose length is not 1 (c = 1/2, n = (0, 0, 1): n' =
(-1/2, -1/2, 0), length 0.71; n = (-1, 0, 0): n' = (-1, -1/2, -1/2), 1.22)::

        outside (black)   rim (blend, |n'| != 1)   inside (|n'| = 1 up to quantisation)
             .  .  .  .  .  o  o  o  o  #  #  #  #  #  #  #  #
             .  .  .  .  o  #  #  #  #  #  #  #  #  #  #  #  #

Integrated as they are, these pixels put a false cliff along the whole silhouette; on the
bundled people at 512^2 (8-bit maps made from their renders: 2x supersampled, averaged,
quantised) the IRLS then takes twice as many iterations (564 against 286 for the float maps,
``bench/integration.py --icon``), while quantisation alone costs nothing (the same maps
quantised without the blend: 282). 8-bit quantisation moves a unit normal's length by at most
``sqrt(3) / 255 = 0.007``, so a pixel on the mask's boundary whose length is off by more than
``tol`` (default 0.05, relative to the median length over the mask, so that a map scaled as a
whole is no rim) is a blend with the background; :func:`antialiased_rim` finds it, then
the pixels that this uncovers, for a few ``rounds`` (a wider filter leaves a wider rim). Maps
of unit normals (float EXR, a network's output, renders) have no such pixel: nothing changes for
them. (A map renormalised before it gets here has lost this evidence.)
"""
from __future__ import annotations

import numpy as np


def _boundary(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels of the mask with a 4-neighbour outside it (the image border is outside)."""
    p = np.pad(mask, 1, constant_values=False)
    inner = p[:-2, 1:-1] & p[2:, 1:-1] & p[1:-1, :-2] & p[1:-1, 2:]
    return mask & ~inner


def antialiased_rim(normals: np.ndarray, mask: np.ndarray, tol: float = 0.05, rounds: int = 4) -> np.ndarray:
    """Pixels of the anti-aliased rim: on the mask's boundary, with ``| |n| / l - 1 | > tol``
    (``l`` the median length over the mask).

    Peeled ``rounds`` times: after the first ring is removed, the new boundary is tested again.

    Parameters
    ----------
    normals : (H, W, 3) float   the map as decoded, **not** renormalised
    mask : (H, W) bool
    tol : float > 0             largest deviation of the length from 1 that is not a blend
    rounds : int >= 0

    Returns
    -------
    (H, W) bool, a subset of ``mask``
    """
    normals = np.asarray(normals, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    if normals.shape != mask.shape + (3,):
        raise ValueError(f"normals must be {mask.shape + (3,)} like the mask, got {normals.shape}")
    if not tol > 0:
        raise ValueError(f"tol must be > 0, got {tol!r}")
    length = np.sqrt(np.einsum("...i,...i->...", normals, normals))
    if not mask.any():
        return np.zeros_like(mask)
    ref = float(np.median(length[mask]))
    off = ~(np.abs(length / max(ref, 1e-300) - 1.0) <= tol)      # NaN counts as off
    rim = np.zeros_like(mask)
    left = mask.copy()
    for _ in range(int(rounds)):
        new = _boundary(left) & off
        if not new.any():
            break
        rim |= new
        left &= ~new
    return rim


def antialiased_rim_reference(normals: np.ndarray, mask: np.ndarray, tol: float = 0.05, rounds: int = 4) -> np.ndarray:
    """Slow reference of :func:`antialiased_rim`: pixel by pixel, a round at a time."""
    H, W = mask.shape
    left = np.array(mask, dtype=bool)
    ref = float(np.median([np.linalg.norm(normals[v, u]) for v, u in zip(*np.nonzero(left))])) if left.any() else 1.0
    rim = np.zeros((H, W), bool)
    for _ in range(rounds):
        new = []
        for v in range(H):
            for u in range(W):
                if not left[v, u]:
                    continue
                edge = any(not (0 <= v + dv < H and 0 <= u + du < W and left[v + dv, u + du])
                           for dv, du in ((-1, 0), (1, 0), (0, -1), (0, 1)))
                if edge and not abs(float(np.linalg.norm(normals[v, u])) / ref - 1.0) <= tol:
                    new.append((v, u))
        if not new:
            break
        for v, u in new:
            rim[v, u] = True
            left[v, u] = False
    return rim
