"""The rendered views of the ICON / ECON benchmarks: ``<dataset>_<N>views/<subject>/...``.

ICON renders every benchmark subject (CAPE, THuman2.0) at N yaws and stores, per view NNN
(the yaw in degrees, zero-padded)::

    <root>/<dataset>_<N>views/<subject>/render/NNN.png   RGB(A) image, 512 x 512
                                        mask/NNN.png     the person's silhouette
                                        calib/NNN.txt    8 x 4 numbers: a 4 x 4 extrinsic E
                                                         above a 4 x 4 intrinsic K

ICON's dataset code reads the calib as ``K @ E`` and applies it to the scan's vertices after
multiplying them by the dataset's scale factor (100 in ICON's configurations: the renders were
made in centimetres): ``p = (K @ E) @ [scale * X, 1]``. The result is in normalised image
coordinates, x right and y **down** in [-1, 1] across the image, z towards the viewer::

    p_x = -1 ............ +1           pixel column u = (p_x + 1) / 2 * W - 1/2
    p_y = -1 (top row)                 pixel row    v = (p_y + 1) / 2 * H - 1/2
          +1 (bottom row)              (pixel centres at integers, DESIGN §2)

:func:`camera_from_calib` turns such a calib into the project's orthographic
:class:`~pipeline.camera.Camera` of the scan's own metric frame: the scale factor and the
calib's isotropic zoom become the pixel size, the rest must be a rotation plus a translation
(ICON's orthographic renders); anything else (a perspective calib, a shear) is refused.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.camera import Camera
from pipeline.errors import InputError

# ICON's configurations scale CAPE and THuman2.0 scans by 100 before its calibs apply.
ICON_SCALE = 100.0


def read_calib(path: str | Path) -> np.ndarray:
    """(4, 4) ``K @ E`` of an ICON calib file (8 rows of 4 numbers: E above K)."""
    path = Path(path)
    try:
        a = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as exc:
        raise InputError(path, f"cannot read the calib ({exc}); expected 8 rows of 4 numbers") from None
    if a.shape != (8, 4) or not np.isfinite(a).all():
        raise InputError(path, f"calib must be 8 x 4 finite numbers (extrinsic over intrinsic), got shape {a.shape}")
    return a[4:8] @ a[0:4]


def camera_from_calib(calib: np.ndarray, width: int, height: int, scale: float = ICON_SCALE,
                      path: str | Path = "calib") -> Camera:
    """The orthographic camera of an ICON calib, for points of the scan's frame *before* ``scale``.

    Parameters
    ----------
    calib : (4, 4) float -- ``K @ E`` (:func:`read_calib`)
    width, height : int -- the render's size in pixels
    scale : float -- the dataset's scale factor applied to the scan before the calib
    path : the calib's file, for messages

    Returns
    -------
    Camera with a rigid ``world_to_camera`` (metres of the scan's frame) and ``pixel_size``.

    Raises
    ------
    InputError
        When the calib is not orthographic (last row not (0, 0, 0, 1)) or its 3 x 3 part is not
        a rotation times one isotropic zoom (within 1e-4 relative) once y is flipped.
    """
    C = np.asarray(calib, np.float64)
    if C.shape != (4, 4):
        raise InputError(path, f"calib must be 4 x 4 (K @ E), got {C.shape}")
    if not np.allclose(C[3], (0.0, 0.0, 0.0, 1.0), atol=1e-9):
        raise InputError(path, f"calib is not orthographic: its last row is {C[3].tolist()}, expected [0, 0, 0, 1]")
    if width != height:
        raise InputError(path, f"ICON renders are square; got {width} x {height}")
    # pixel units: u + 1/2 = (p_x + 1) W / 2, so camera x = s (u - (W-1)/2) = s W/2 p_x, y = -s H/2 p_y
    A = C[:3, :3] * scale
    norms = np.linalg.norm(A, axis=1)
    zoom = float(norms.mean())
    if zoom <= 0 or np.abs(norms - zoom).max() > 1e-4 * zoom:
        raise InputError(path, f"calib rows have unequal lengths {norms.tolist()}: not an isotropic orthographic camera")
    R = np.diag([1.0, -1.0, 1.0]) @ (A / zoom)
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or np.linalg.det(R) <= 0:
        raise InputError(path, "calib's 3 x 3 part is not a rotation times one zoom (after flipping y to point up)")
    t = np.diag([1.0, -1.0, 1.0]) @ C[:3, 3] / zoom
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    pixel = 2.0 / (zoom * width)          # metres of the scan per pixel
    return Camera(width=int(width), height=int(height), projection="orthographic", pixel_size=pixel,
                  center=(0.0, 0.0), world_to_camera=tuple(map(tuple, T.tolist())))


def calib_from_camera(cam: Camera, scale: float = ICON_SCALE) -> np.ndarray:
    """(8, 4) ICON calib (E above K) that :func:`camera_from_calib` reads back as ``cam``.

    The inverse of :func:`camera_from_calib`, used to write test folders in ICON's layout.
    """
    if cam.projection != "orthographic" or cam.width != cam.height:
        raise ValueError("only square orthographic cameras have an ICON calib")
    zoom = 2.0 / (cam.pixel_size * cam.width)
    T = cam.T.copy()
    T[:3, 3] -= np.array([cam.center[0], cam.center[1], 0.0])
    E = np.eye(4)
    E[:3, :3] = T[:3, :3] / scale
    E[:3, 3] = T[:3, 3]
    K = np.diag([zoom, -zoom, zoom, 1.0])
    return np.vstack([E, K])


def views_folder(root: Path, dataset: str, subject: str) -> Path | None:
    """``<dataset>_<N>views/<subject>`` beside or inside ``root`` (N any), or None."""
    for base in (Path(root), Path(root).parent):
        for d in sorted(base.glob(f"{dataset}_*views")):
            if (d / subject / "calib").is_dir():
                return d / subject
    return None


def view_files(folder: Path, yaw: int) -> dict[str, str] | None:
    """``{"image", "mask", "calib"}`` of view ``yaw`` in an ICON subject folder, or None if incomplete."""
    n = f"{int(yaw):03d}"
    files = {"image": folder / "render" / f"{n}.png", "mask": folder / "mask" / f"{n}.png",
             "calib": folder / "calib" / f"{n}.txt"}
    if not files["image"].is_file() or not files["calib"].is_file():
        return None
    return {k: str(v.resolve()) for k, v in files.items() if v.is_file()}
