"""Previews of a mesh from the front, side and back, ray-cast with the project's renderer.

Meshes are in the camera frame (x right, y up, z towards the viewer)::

        front: eye on +z, looking -z        y
        side : eye on +x, looking -x        ^
        back : eye on -z, looking +z        +--> x     (z towards you)

Parallel projection, up = +y (``top``: eye on +y, up = -z), each view fitted to the mesh's
bounding box (the box's extent plus 10 %). Every pixel is the first hit of an orthographic ray
(:class:`stages.common.render.Renderer`, Embree: one BVH for all the views), flat-shaded by its
face normal under a light from the viewer's upper left, in the vertex colours interpolated at
the hit (light grey without them), on white.

(They were rendered with pyvista / VTK off-screen before: ~7 s of the ``complete`` stage's
previews on a 127 k-vertex person, most of it importing pyvista and matplotlib and VTK's
first render; these take ~0.1 s a picture. No number depends on them.)
"""
from __future__ import annotations

import numpy as np

from pipeline.camera import Camera
from stages.common import meshcheck

# rows of the rotation world -> view: (right, up, towards the eye) of each view
_VIEWS = {
    "front": ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    "side": ((0, 0, -1), (0, 1, 0), (1, 0, 0)),
    "back": ((-1, 0, 0), (0, 1, 0), (0, 0, -1)),
    "left": ((0, 0, 1), (0, 1, 0), (-1, 0, 0)),
    "top": ((1, 0, 0), (0, 0, -1), (0, 1, 0)),
}
GREY = 209            # the mesh colour without vertex colours (0.82 of white)
LIGHT = (-0.35, 0.45, 1.0)  # towards the light, in the view's frame
AMBIENT = 0.3


def view_camera(name: str, V: np.ndarray, size: tuple[int, int],
                bounds: tuple[np.ndarray, np.ndarray] | None = None) -> Camera:
    """The orthographic camera of one preview view of the points ``V`` (n, 3) (``bounds``: their
    :func:`stages.common.meshcheck.bounds`, when the caller has it).

    The view's rotation maps the box centre to the origin; the pixel size makes the box's
    vertical extent (or its horizontal one, when that is the larger at this aspect) fill 1/1.1
    of the picture."""
    if name not in _VIEWS:
        raise ValueError(f"views must be among {sorted(_VIEWS)}, got {name!r}")
    R = np.asarray(_VIEWS[name], np.float64)
    w, h = int(size[0]), int(size[1])
    lo, hi = meshcheck.bounds(V) if bounds is None else bounds
    center = 0.5 * (lo + hi)
    ext = np.abs(R) @ (hi - lo)                        # the box's extent along (right, up, depth)
    span = 1.1 * max(float(ext[1]), float(ext[0]) * h / max(w, 1), 1e-9)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ center
    return Camera(width=w, height=h, projection="orthographic", pixel_size=span / h, center=(0.0, 0.0),
                  world_to_camera=tuple(map(tuple, T.tolist())))


def _check(V, F, colors, views):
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
    used = np.zeros(len(V), bool)
    used[F.ravel()] = True
    return V, F, colors, (V if used.all() else V[used])  # the framing ignores unreferenced vertices


def _shade(normal_dot_light: np.ndarray, albedo, pixels: np.ndarray, cam: Camera) -> np.ndarray:
    shade = AMBIENT + (1.0 - AMBIENT) * np.abs(normal_dot_light)  # two-sided: an open mesh's inside shows
    img = np.full((cam.height * cam.width, 3), 255, np.uint8)
    img[pixels] = np.clip(albedo * shade[:, None] + 0.5, 0, 255).astype(np.uint8)
    return img.reshape(cam.height, cam.width, 3)


def _view_rays(cam: Camera, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pixels (k,), world origins (k, 3), world direction (3,)) of the orthographic rays of
    ``cam`` whose pixel lies on the projection of the box [lo, hi] (every other ray misses):
    the pixels of :func:`stages.common.render.ortho_pixels`, started in front of the box."""
    from stages.common.render import ortho_pixels

    T = cam.T
    A, b = T[:3, :3], T[:3, 3]
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    cc = corners @ A.T + b
    ext = float(np.linalg.norm(hi - lo)) + 1e-9
    pix, xs, ys = ortho_pixels(cam, cc.min(axis=0), cc.max(axis=0), ext)
    Ainv = np.linalg.inv(A)
    z0 = float(cc[:, 2].max()) + 0.1 * ext
    o = (xs[None, :, None] * Ainv[:, 0] + ys[:, None, None] * Ainv[:, 1]
         + (z0 * Ainv[:, 2] - Ainv @ b)).reshape(-1, 3)
    return pix, o, -Ainv[:, 2]


def render_views(V: np.ndarray, F: np.ndarray, colors: np.ndarray | None = None,
                 views: tuple[str, ...] = ("front", "side", "back"), size: tuple[int, int] = (400, 600)) -> np.ndarray:
    """Render ``(V, F)`` from several directions side by side.

    Each view casts only the rays of its pixels on the mesh box's projection, from the box's
    front, and shades a hit by its face's normal (the world normal against the light turned
    into the world); :func:`render_views_reference` takes the renderer's general
    :meth:`~stages.common.render.Renderer.first_hits` path (the same pictures, ~2x slower: it
    transforms every vertex per view and derives every ray's frames).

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
    from stages.common.render import Renderer

    V, F, colors, Vu = _check(V, F, colors, views)
    lo, hi = meshcheck.bounds(Vu)
    renderer = Renderer(V, F)
    light = np.asarray(LIGHT) / np.linalg.norm(LIGHT)
    col = None if colors is None else colors.astype(np.float64)
    images = []
    for name in views:
        cam = view_camera(name, Vu, size, (lo, hi))
        pix, o, d = _view_rays(cam, lo, hi)
        face, w = renderer.cast(o, np.broadcast_to(d, o.shape))
        k = np.flatnonzero(face >= 0)
        fk = face[k]
        light_w = cam.T[:3, :3].T @ light                # the view's light in the world (a rotation)
        ndl = renderer.face_normals[fk] @ light_w
        albedo = float(GREY) if col is None else np.einsum("kc,kcj->kj", w[k], col[F[fk]])
        images.append(_shade(ndl, albedo, pix[k], cam))
    return np.concatenate(images, axis=1)


def render_views_reference(V: np.ndarray, F: np.ndarray, colors: np.ndarray | None = None,
                           views: tuple[str, ...] = ("front", "side", "back"),
                           size: tuple[int, int] = (400, 600)) -> np.ndarray:
    """:func:`render_views` through :meth:`Renderer.first_hits` (camera-frame normals), for tests."""
    from stages.common.render import Renderer

    V, F, colors, Vu = _check(V, F, colors, views)
    renderer = Renderer(V, F)
    light = np.asarray(LIGHT) / np.linalg.norm(LIGHT)
    col = None if colors is None else colors.astype(np.float64)
    images = []
    for name in views:
        cam = view_camera(name, Vu, size)
        h = renderer.first_hits(cam)
        albedo = float(GREY) if col is None else np.einsum("kc,kcj->kj", h.bary, col[F[h.face]])
        images.append(_shade(h.normal @ light, albedo, h.pixels, cam))
    return np.concatenate(images, axis=1)
