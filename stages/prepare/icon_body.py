"""ICON's and ECON's body meshes in the image camera frame: pure kernels, no I/O.

What they save (read from ICON's ``apps/infer.py`` and ``lib/common/render.py``, ECON's
``apps/infer.py``; the numbers are theirs, the code here is this project's)::

    fit      P = (SMPL(-X)(pose, shape) + trans) * scale       the HPS frame: y down, z away
    render   R = P * (1, -1, -1)                               what their renderer draws
    saved    ECON  <name>_smpl_00.obj (one per person, 00, 01, ...) = R
             ICON  <name>_smpl.obj = R in its later infer.py; in earlier ones (e.g. commit
                   f757b98) R * (1, -1, 1): y negated once more, R's faces kept, so a
                   mirror image, inside out

Their renderer (``Render.load_simple_mesh`` + ``get_camera``): a PyTorch3D
``FoVOrthographicCameras`` at (0, 0, 100) looking at the origin with y up, bounds +-100 and
``scale_xyz`` 100, so the normalised device coordinates of R are (x, y): the 512 x 512 crop
they process spans [-1, 1] in x and y, x to the right (PyTorch3D's NDC +x points left, the
look-at from +z turns it), y up, z towards the camera, and pixel (v, u) has its centre at
``x = -1 + (2u + 1) / S``, ``y = 1 - (2v + 1) / S``. That is the project's image camera
(:mod:`pipeline.camera`: orthographic, identity, pixel size 2 / H, centred) on an S x S image::

         R (ICON / ECON render frame)  ==  camera frame of an images: sample on their crop
                      +y                       (same x, same y, same z; no scale, no shift)
                       |
            -1 ------- + ------- +1  x         z towards the viewer
                       |

So a body saved as R needs no change; a body from an earlier ICON needs y negated (its
faces are R's, so the file is inside out until then). The image it matches is the crop they fed
the network (ECON saves it as the left third of ``png/<name>_crop.png``, beside its two normal
maps; ICON does not save it alone), not the photo.

Which of the two frames a file is in cannot be told from its name (both write ``_smpl.obj``):
:func:`choose_frame` renders the silhouette of each and keeps the one that lies on the
sample's mask.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: saved frame -> the diagonal that takes it to the camera frame (see the module docstring)
FRAMES: dict[str, tuple[float, float, float]] = {
    "crop": (1.0, 1.0, 1.0),          # ECON, ICON: the render frame R itself
    "crop_y_down": (1.0, -1.0, 1.0),  # earlier ICON infer.py: R * (1, -1, 1)
}
DEFAULT_FRAME = "crop"
# The mirrored frame replaces the documented one only when its silhouette fits the mask this
# much better (IoU), so a body that fits both about as well (a symmetric blob) keeps the default.
SWITCH_MARGIN = 0.05
# A body fit lies inside its clothed silhouette: below this fraction of its pixels inside the
# mask the body belongs to another image, crop or frame (ICON's fits leave ~5 % out at the hands).
MIN_INSIDE = 0.6
# ... and covers a good part of it (a loose dress leaves ~40 % of the mask outside the body);
# below this the body is far too small for the image (another scale, a crop of the crop).
MIN_COVER = 0.3


def to_camera_frame(V: np.ndarray, F: np.ndarray, frame: str) -> tuple[np.ndarray, np.ndarray]:
    """A saved ICON / ECON body in the image camera frame.

    Parameters
    ----------
    V : (n, 3) float, the vertices as saved
    F : (m, 3) int, the faces as saved
    frame : a key of :data:`FRAMES`

    Returns
    -------
    V : (n, 3) float64, camera frame (x right, y up, z towards the viewer, image 2 units high)
    F : (m, 3) int64, as saved: a mirrored frame kept the faces of the render frame (its file
        is inside out), so undoing the mirror on the vertices alone turns the body back outward
    """
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {sorted(FRAMES)}, got {frame!r}")
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise ValueError(f"to_camera_frame needs V (n, 3) and F (m, 3), got {V.shape} and {F.shape}")
    d = np.asarray(FRAMES[frame])
    return V * d, F.copy()


@dataclass(frozen=True)
class Agreement:
    """How a body's silhouette lies on the sample's mask.

    Attributes
    ----------
    iou : float
        |body & mask| / |body | mask|.
    inside : float
        |body & mask| / |body|: the share of the body inside the clothed silhouette.
    cover : float
        |body & mask| / |mask|: the share of the silhouette the body covers.
    """

    iou: float
    inside: float
    cover: float


def agreement(body: np.ndarray, mask: np.ndarray) -> Agreement:
    """:class:`Agreement` of two (H, W) bool silhouettes (0 for an empty one)."""
    body, mask = np.asarray(body, bool), np.asarray(mask, bool)
    if body.shape != mask.shape:
        raise ValueError(f"silhouettes must have the same shape, got {body.shape} and {mask.shape}")
    both = float((body & mask).sum())
    return Agreement(iou=both / max(float((body | mask).sum()), 1.0), inside=both / max(float(body.sum()), 1.0),
                     cover=both / max(float(mask.sum()), 1.0))


def choose_frame(V: np.ndarray, F: np.ndarray, mask: np.ndarray, silhouette) -> tuple[str, Agreement]:
    """The frame of :data:`FRAMES` in which a saved body lies on ``mask``.

    Parameters
    ----------
    V, F : the body as saved
    mask : (H, W) bool, the sample's silhouette
    silhouette : callable (V, F) -> (H, W) bool, the body's silhouette through the sample's camera

    Returns
    -------
    (frame, its Agreement). :data:`DEFAULT_FRAME` unless another frame's IoU is better by
    :data:`SWITCH_MARGIN`; the caller judges the agreement (:data:`MIN_INSIDE`, :data:`MIN_COVER`).
    """
    fits = {f: agreement(silhouette(*to_camera_frame(V, F, f)), mask) for f in FRAMES}
    best = max(fits, key=lambda f: fits[f].iou)
    if fits[best].iou < fits[DEFAULT_FRAME].iou + SWITCH_MARGIN:
        best = DEFAULT_FRAME
    return best, fits[best]
