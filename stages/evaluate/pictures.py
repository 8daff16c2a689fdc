"""Pictures of an evaluated sample: the normal images side by side, and error colour maps.

``views_grid`` tiles the very normal images the Normal metric compares (numpy + OpenCV text)::

                 front    right    back     left
    ground truth [img]    [img]    [img]    [img]
    ours         [img]    [img]    [img]    [img]
    linear       ...

``error_maps`` ray-casts each mesh (:class:`stages.common.render.Renderer`, embree) through the
front and back evaluation cameras (orthographic, same box), colours every pixel by the
per-vertex error interpolated at its hit (viridis, 0 .. ``clim_cm``), shades it by the normal
(a light at the camera: ambient 0.35 + diffuse 0.65 |n_z|) on white, one column per variant::

    row 1, 2: the variant, front / back, coloured by each vertex's distance to the scan (cm)
    row 3, 4: the scan,    front / back, coloured by each vertex's distance to the variant
              (the per-vertex P2S: where the reconstruction misses the scan)

(It used pyvista / VTK off-screen until the evaluation was made faster: on 4 variants of a
147k-vertex person that took ~7 s of the stage's ~14, this ~1 s; the pictures look alike and no
number depends on them.)
"""
from __future__ import annotations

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


def tile_camera(cam: Camera, width: int, height: int) -> Camera:
    """An orthographic camera like ``cam`` (same pose and centre) whose ``height`` pixels span the
    vertical extent of ``cam``'s image; the horizontal extent follows from ``width``."""
    if cam.projection != "orthographic":
        raise ValueError(f"error maps need orthographic cameras, got {cam.projection!r}")
    return Camera(width=int(width), height=int(height), projection="orthographic",
                  pixel_size=cam.pixel_size * cam.height / int(height), center=cam.center,
                  world_to_camera=cam.world_to_camera)


def colour_error(values_cm: np.ndarray, normal_z: np.ndarray, clim_cm: float) -> np.ndarray:
    """(k,) errors and (k,) camera-frame n_z -> (k, 3) uint8: viridis over [0, clim_cm], shaded
    by ``0.35 + 0.65 |n_z|`` (a light at the camera)."""
    lut = _viridis() / 255.0
    t = np.clip(np.nan_to_num(np.asarray(values_cm, np.float64) / float(clim_cm), nan=0.0), 0.0, 1.0)
    rgb = lut[np.rint(t * 255).astype(np.int64)]
    shade = 0.35 + 0.65 * np.abs(np.asarray(normal_z, np.float64))
    return np.clip(rgb * shade[:, None] * 255.0 + 0.5, 0, 255).astype(np.uint8)


TITLE_BAND = 24      # pixels above each error panel for its title (cv2 scale 0.55: ~12 px letters)


def _title(panel: np.ndarray, text: str, width: int) -> None:
    """The panel's title in its top band, shrunk (down to 0.4) rather than cut when it is long."""
    import cv2

    scale = 0.55
    while scale > 0.4 and cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] > width - 8:
        scale -= 0.05
    _text(panel, text, (4, 17), scale, (0, 0, 0))


def _viridis() -> np.ndarray:
    """(256, 3) uint8 RGB viridis (OpenCV's table: matplotlib's viridis rounded to 8 bits, the same
    numbers; cv2 is loaded anyway and matplotlib would add ~0.25 s of imports)."""
    import cv2

    return cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_VIRIDIS)[:, 0, ::-1].copy()


def _colour_bar(img: np.ndarray, clim_cm: float) -> None:
    """A horizontal colour bar with 3 labels along the bottom of ``img`` (in place)."""
    h, w = img.shape[:2]
    x0, x1 = int(0.1 * w), int(0.9 * w)
    y0, y1 = h - 34, h - 24
    lut = _viridis()[np.linspace(0, 255, max(2, x1 - x0)).round().astype(np.int64)]
    img[y0:y1, x0:x1] = lut[None]
    for k, frac in enumerate((0.0, 0.5, 1.0)):
        x = int(x0 + frac * (x1 - x0)) - 12
        _text(img, f"{frac * clim_cm:.1f}", (max(0, x), h - 6), 0.5, (0, 0, 0))
    _text(img, "cm", (x1 + 4, y1), 0.5, (0, 0, 0))


def error_maps(V_gt: np.ndarray, F_gt: np.ndarray,
               meshes: Sequence[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
               cameras: tuple[Camera, Camera], clim_cm: float = 5.0, title_suffix: str = "",
               tile: tuple[int, int] = (260, 380), renderers: Sequence | None = None,
               gt_renderer=None) -> np.ndarray:
    """Error colour maps of every variant (see the module docstring for the layout).

    Parameters
    ----------
    V_gt, F_gt : (n, 3) float64, (m, 3) int64   the scan, world frame
    meshes : sequence of (label, V (k, 3) world frame, F, rec2gt (k,) cm, p2s (n,) cm)
    cameras : (front, back) orthographic cameras
    clim_cm : top of the colour scale (errors above it saturate)
    title_suffix : appended to every subplot title (e.g. " (ICP-registered)")
    tile : (width, height) of each subplot in pixels
    renderers : one :class:`~stages.common.render.Renderer` per mesh, already built (e.g. for the
                normal images), or None to build them here; ``gt_renderer`` the same for the scan

    Returns
    -------
    (4 * (height + TITLE_BAND), len(meshes) * width, 3) uint8 RGB: each panel's title sits in a
    white band above its render (readable at 100 %, never over the mesh)
    """
    from stages.common.render import Renderer

    if not meshes:
        raise ValueError("error_maps needs at least one mesh")
    tw, th = int(tile[0]), int(tile[1])
    cams = [tile_camera(c, tw, th) for c in cameras]
    if renderers is not None and len(renderers) != len(meshes):
        raise ValueError(f"renderers must hold one renderer per mesh ({len(meshes)}), got {len(renderers)}")
    gt_hits = None
    ph = th + TITLE_BAND
    out = np.full((4 * ph, len(meshes) * tw, 3), 255, np.uint8)
    for j, (label, V, F, rec2gt, p2s) in enumerate(meshes):
        r = renderers[j] if renderers is not None else Renderer(V, F)
        rec_hits = [r.front_hits(c) for c in cams]
        if gt_hits is None:
            r = gt_renderer if gt_renderer is not None else Renderer(V_gt, F_gt)
            gt_hits = [r.front_hits(c) for c in cams]
        panels = [(rec_hits[0], F, rec2gt, "to scan, front"), (rec_hits[1], F, rec2gt, "to scan, back"),
                  (gt_hits[0], F_gt, p2s, "scan P2S, front"), (gt_hits[1], F_gt, p2s, "scan P2S, back")]
        for i, (h, Fm, values, what) in enumerate(panels):
            panel = np.full((th * tw, 3), 255, np.uint8)
            vals = np.einsum("ij,ij->i", h.bary, np.asarray(values, np.float64)[np.asarray(Fm)[h.face]])
            panel[h.pixels] = colour_error(vals, h.normal[:, 2], clim_cm)
            panel = np.concatenate([np.full((TITLE_BAND, tw, 3), 255, np.uint8), panel.reshape(th, tw, 3)])
            _title(panel, f"{label}: {what}{title_suffix}", tw)
            if i == 0:
                _colour_bar(panel, clim_cm)
            out[i * ph:(i + 1) * ph, j * tw:(j + 1) * tw] = panel
    return out
