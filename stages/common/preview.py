"""Off-screen previews of a mesh from the front, side and back (pyvista / VTK, Mesa EGL).

Meshes are in the camera frame (x right, y up, z towards the viewer)::

        front: eye on +z, looking -z        y
        side : eye on +x, looking -x        ^
        back : eye on -z, looking +z        +--> x     (z towards you)

Parallel projection, up = +y, each view fitted to the mesh's bounding box.
"""
from __future__ import annotations

import os

import numpy as np

_VIEWS = {"front": (0.0, 0.0, 1.0), "side": (1.0, 0.0, 0.0), "back": (0.0, 0.0, -1.0),
          "left": (-1.0, 0.0, 0.0), "top": (0.0, 1.0, 0.0)}


def render_views(V: np.ndarray, F: np.ndarray, colors: np.ndarray | None = None,
                 views: tuple[str, ...] = ("front", "side", "back"), size: tuple[int, int] = (400, 600)) -> np.ndarray:
    """Render ``(V, F)`` from several directions side by side.

    Parameters
    ----------
    V : (n, 3) float
        Vertices, camera frame.
    F : (m, 3) int
    colors : (n, 3) uint8 or None
        Per-vertex colours; None gives a uniform light grey.
    views : tuple of "front", "side", "back", "left", "top"
    size : (width, height) of one view in pixels

    Returns
    -------
    image : (height, width * len(views), 3) uint8
    """
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or len(V) == 0:
        raise ValueError(f"V must be (n, 3) float with n > 0, got {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise ValueError(f"F must be (m, 3) int with m > 0, got {F.shape}")
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != (len(V), 3):
            raise ValueError(f"colors must be ({len(V)}, 3) uint8, got {colors.shape} {colors.dtype}")
    bad = [v for v in views if v not in _VIEWS]
    if bad:
        raise ValueError(f"views must be among {sorted(_VIEWS)}, got {bad}")
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    os.environ.setdefault("MESA_SHADER_CACHE_DISABLE", "true")
    import pyvista as pv

    pv.OFF_SCREEN = True
    faces = np.hstack([np.full((len(F), 1), 3, np.int64), F]).ravel()
    mesh = pv.PolyData(V, faces)
    kw = {"smooth_shading": False}
    if colors is not None:
        mesh.point_data["rgb"] = colors.astype(np.uint8)
        kw.update(scalars="rgb", rgb=True)
    else:
        kw.update(color=(0.82, 0.82, 0.82))
    w, h = int(size[0]), int(size[1])
    center = 0.5 * (V.min(0) + V.max(0))
    ext = V.max(0) - V.min(0)
    radius = float(np.linalg.norm(ext)) + 1e-9
    images = []
    pl = pv.Plotter(off_screen=True, window_size=[w, h])
    try:
        pl.set_background("white")
        pl.add_mesh(mesh, **kw)
        pl.enable_parallel_projection()
        pl.show(auto_close=False)            # the first show resets the camera; do it before placing it
        for name in views:
            d = np.asarray(_VIEWS[name])
            up = (0.0, 0.0, -1.0) if name == "top" else (0.0, 1.0, 0.0)
            pl.camera_position = [tuple(center + d * 3.0 * radius), tuple(center), up]
            pl.camera.parallel_projection = True
            # half the visible height; fit the box's extent across the screen as well
            horiz = np.abs(np.cross(d, up))
            across = float(ext @ horiz)
            pl.camera.parallel_scale = 0.55 * max(float(ext[1]) if name != "top" else float(ext[2]),
                                                  across * h / max(w, 1), 1e-9)
            pl.reset_camera_clipping_range()
            pl.render()
            img = pl.screenshot(return_img=True)
            images.append(np.asarray(img)[..., :3].astype(np.uint8))
    finally:
        pl.close()
    return np.concatenate(images, axis=1)
