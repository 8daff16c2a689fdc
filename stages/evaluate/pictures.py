"""Pictures of an evaluated sample: the normal images side by side, and error colour maps.

``views_grid`` tiles the very normal images the Normal metric compares (numpy + OpenCV text)::

                 front    right    back     left
    ground truth [img]    [img]    [img]    [img]
    ours         [img]    [img]    [img]    [img]
    linear       ...

``error_maps`` renders with pyvista off-screen (VTK / Mesa EGL) through the evaluation cameras
(parallel projection, same box), one column per variant::

    row 1, 2: the variant, front / back, coloured by each vertex's distance to the scan (cm)
    row 3, 4: the scan,    front / back, coloured by each vertex's distance to the variant
              (the per-vertex P2S: where the reconstruction misses the scan)
"""
from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from pipeline.camera import Camera


def _text(img: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.6, color=(255, 255, 255)) -> None:
    import cv2

    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, color, 1, cv2.LINE_AA)


def views_grid(rows: Sequence[tuple[str, np.ndarray]], view_names: Sequence[str], title: str = "",
               tile: int = 256) -> np.ndarray:
    """Tile normal images into one labelled picture.

    Parameters
    ----------
    rows : sequence of (label, (views, H, W, 3) float in [0, 1])
    view_names : one name per view (column headers)
    title : drawn in the top-left corner
    tile : side of each tile in pixels (images are resized with area averaging)

    Returns
    -------
    (h, w, 3) uint8 RGB
    """
    import cv2

    if not rows:
        raise ValueError("views_grid needs at least one row")
    nv = len(view_names)
    for label, imgs in rows:
        a = np.asarray(imgs)
        if a.ndim != 4 or a.shape[0] != nv or a.shape[-1] != 3:
            raise ValueError(f"row {label!r} must be ({nv}, H, W, 3) images, got {a.shape}")
    left, top = 130, 34
    out = np.zeros((top + tile * len(rows), left + tile * nv, 3), np.uint8)
    out[:] = 40
    _text(out, title[:40], (6, 22), 0.55)
    for j, name in enumerate(view_names):
        _text(out, name, (left + j * tile + tile // 2 - 22, top - 10), 0.55)
    for i, (label, imgs) in enumerate(rows):
        y0 = top + i * tile
        _text(out, label[:14], (6, y0 + tile // 2), 0.6)
        for j in range(nv):
            im = np.clip(np.asarray(imgs[j], np.float32), 0.0, 1.0)
            im = cv2.resize(im, (tile, tile), interpolation=cv2.INTER_AREA)
            out[y0:y0 + tile, left + j * tile:left + (j + 1) * tile] = (im * 255.0 + 0.5).astype(np.uint8)
    return out


def _set_camera(plotter, cam: Camera) -> None:
    """Point a pyvista renderer through an orthographic :class:`Camera` (world frame)."""
    T = cam.T
    R = T[:3, :3]
    focal = cam.to_world(np.array([[cam.center[0], cam.center[1], 0.0]]))[0]
    extent = cam.pixel_size * cam.height
    plotter.camera.focal_point = tuple(focal)
    plotter.camera.position = tuple(focal + R[2] * 10.0 * extent)  # camera z points at the viewer
    plotter.camera.up = tuple(R[1])
    plotter.enable_parallel_projection()
    plotter.camera.parallel_scale = extent / 2.0
    plotter.camera.clipping_range = (1e-3 * extent, 100.0 * extent)


def error_maps(V_gt: np.ndarray, F_gt: np.ndarray,
               meshes: Sequence[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
               cameras: tuple[Camera, Camera], clim_cm: float = 5.0, title_suffix: str = "",
               tile: tuple[int, int] = (260, 380)) -> np.ndarray:
    """Error colour maps of every variant (see the module docstring for the layout).

    Parameters
    ----------
    V_gt, F_gt : (n, 3) float64, (m, 3) int64   the scan, world frame
    meshes : sequence of (label, V (k, 3) world frame, F, rec2gt (k,) cm, p2s (n,) cm)
    cameras : (front, back) orthographic cameras
    clim_cm : top of the colour scale (errors above it saturate)
    title_suffix : appended to every subplot title (e.g. " (ICP-registered)")
    tile : (width, height) of each subplot in pixels

    Returns
    -------
    (h, w, 3) uint8 RGB
    """
    if not meshes:
        raise ValueError("error_maps needs at least one mesh")
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    os.environ.setdefault("MESA_SHADER_CACHE_DISABLE", "true")
    import pyvista as pv

    pv.OFF_SCREEN = True

    def polydata(V: np.ndarray, F: np.ndarray, scalars: np.ndarray):
        faces = np.hstack([np.full((len(F), 1), 3, np.int64), np.asarray(F, np.int64)]).ravel()
        pd = pv.PolyData(np.asarray(V, np.float64), faces)
        pd.point_data["error_cm"] = np.asarray(scalars, np.float32)
        return pd

    ncol = len(meshes)
    pl = pv.Plotter(off_screen=True, shape=(4, ncol), window_size=(tile[0] * ncol, tile[1] * 4),
                    border=False)
    pl.set_background("white")
    bar = {"title": "cm", "n_labels": 3, "fmt": "%.1f", "color": "black", "vertical": False,
           "width": 0.8, "position_x": 0.1, "position_y": 0.02, "height": 0.05}
    for j, (label, V, F, rec2gt, p2s) in enumerate(meshes):
        rec = polydata(V, F, rec2gt)
        gt = polydata(V_gt, F_gt, p2s)
        for i, (mesh, cam, what) in enumerate(((rec, cameras[0], "to scan, front"), (rec, cameras[1], "to scan, back"),
                                               (gt, cameras[0], "scan P2S, front"), (gt, cameras[1], "scan P2S, back"))):
            pl.subplot(i, j)
            pl.add_mesh(mesh, scalars="error_cm", cmap="viridis", clim=(0.0, float(clim_cm)),
                        smooth_shading=True, ambient=0.35, diffuse=0.65, show_scalar_bar=(i == 0), scalar_bar_args=dict(bar))
            pl.add_text(f"{label}: {what}{title_suffix}", font_size=7, color="black")
            _set_camera(pl, cam)
    img = pl.screenshot(return_img=True)
    pl.close()
    return np.ascontiguousarray(np.asarray(img)[..., :3], dtype=np.uint8)
