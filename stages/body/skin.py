"""Skin pixels of a photo: the parts of the person that no garment covers.

The body fit may pull the body's outline onto the person's outline only where the clothing is
tight, and bare skin is the tightest "clothing" there is: a bare foot, forearm or head shows
the body's own outline. The skin's colour is read from the person's own face, so nothing is
assumed about skin tones::

    face    mask pixels within ``radius * h`` of the visible face landmarks (nose, eyes, ears,
            mouth; h = the person's height in pixels), bright enough to carry a colour
    ref     the median chromaticity (r, g) / (r + g + b) of those pixels: chromaticity does not
            change with the shading's brightness, so a lit forehead and a foot in the shade of
            a skirt give the same value
    skin    mask pixels, bright enough, within ``tolerance`` of ref in chromaticity

A garment of the skin's own colour counts as skin: the fit's coverage term truncates its pull,
so such a mistake pulls the body by a few centimetres at most.
"""
from __future__ import annotations

import numpy as np

# BlazePose's face landmarks: nose, eyes (inner, centre, outer), ears, mouth corners.
FACE_LANDMARKS = tuple(range(11))


def chromaticity(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) uint8 RGB -> (chromaticity (H, W, 2) float (r, g) / (r + g + b), brightness (H, W) r + g + b)."""
    I = np.asarray(image, np.float64)
    s = I.sum(-1)
    return I[..., :2] / np.maximum(s, 1.0)[..., None], s


def skin_mask(image: np.ndarray, mask: np.ndarray, keypoints: np.ndarray, visibility: np.ndarray,
              radius: float = 0.02, tolerance: float = 0.03, min_brightness: float = 60.0,
              min_visibility: float = 0.5, min_face_pixels: int = 20) -> tuple[np.ndarray, dict]:
    """The person's skin pixels, by the colour of their face (see the module docstring).

    Parameters
    ----------
    image : (H, W, 3) uint8 RGB
    mask : (H, W) bool, the clothed person
    keypoints : (33, 2) float, BlazePose landmarks in pixels (u right, v down)
    visibility : (33,) float in [0, 1]
    radius : float
        Disc around each face landmark, in units of the person's height: 0.02 (~3.5 cm on an
        adult) stays on the face's skin around the eyes and nose.
    tolerance : float
        Largest chromaticity distance from the face's: on the bundled renders 99 % of the skin
        pixels lie within 0.017 and the nearest garments (beige tops) 0.046 away, dark grey
        trousers 0.075.
    min_brightness : float
        Darker pixels (r + g + b below this) are never skin: their chromaticity is noise.
    min_visibility : float
        Face landmarks below this visibility are not sampled.
    min_face_pixels : int
        Fewer face pixels than this: no reference colour, no skin.

    Returns
    -------
    skin : (H, W) bool, a subset of ``mask`` (all False without a reference colour)
    info : dict, ``reference`` (the face's chromaticity or None), ``face_pixels``, ``fraction``
        (skin pixels over mask pixels)

    Raises
    ------
    ValueError
        Shapes that do not agree.
    """
    image = np.asarray(image)
    m = np.asarray(mask).astype(bool)
    if image.ndim != 3 or image.shape[2] != 3 or image.shape[:2] != m.shape:
        raise ValueError(f"image must be (H, W, 3) like the mask {m.shape}, got {image.shape}")
    kp = np.asarray(keypoints, np.float64)
    vis = np.asarray(visibility, np.float64)
    if kp.shape != (33, 2) or vis.shape != (33,):
        raise ValueError(f"keypoints must be (33, 2) and visibility (33,), got {kp.shape} and {vis.shape}")
    skin = np.zeros_like(m)
    rows = np.flatnonzero(m.any(1))
    if len(rows) == 0:
        return skin, {"reference": None, "face_pixels": 0, "fraction": 0.0}
    h = float(rows[-1] - rows[0] + 1)
    chroma, bright = chromaticity(image)
    lit = m & (bright >= min_brightness)
    r = max(radius * h, 1.0)
    face = np.zeros_like(m)
    H, W = m.shape
    for j in FACE_LANDMARKS:
        if not (vis[j] >= min_visibility and np.all(np.isfinite(kp[j]))):
            continue
        u, v = kp[j]
        u0, u1 = int(max(np.floor(u - r), 0)), int(min(np.ceil(u + r) + 1, W))
        v0, v1 = int(max(np.floor(v - r), 0)), int(min(np.ceil(v + r) + 1, H))
        if u0 >= u1 or v0 >= v1:
            continue
        yy, xx = np.mgrid[v0:v1, u0:u1]
        face[v0:v1, u0:u1] |= (xx - u) ** 2 + (yy - v) ** 2 <= r * r
    face &= lit
    n_face = int(face.sum())
    if n_face < min_face_pixels:
        return skin, {"reference": None, "face_pixels": n_face, "fraction": 0.0}
    ref = np.median(chroma[face], axis=0)
    skin = lit & (np.linalg.norm(chroma - ref, axis=-1) <= tolerance)
    return skin, {"reference": [round(float(x), 4) for x in ref], "face_pixels": n_face,
                  "fraction": round(float(skin.sum() / m.sum()), 4)}
