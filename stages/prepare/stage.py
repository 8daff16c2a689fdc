"""Stage ``prepare``: a dataset sample -> ``image.png``, ``mask.png``, ``camera.json`` (+ meshes).

Mesh samples (``Sample.files["scan"]``, datasets ``synthetic`` / ``meshes:`` / ``cape``)::

    scan (any units, any frame) --scale--> world frame, metres --> gt.ply
    body prior (optional)       --scale--> world frame, metres --> body.ply
    camera: Camera.look_from_front framing the scan (orthographic), or a pinhole camera
            on the front axis at the distance that fits the person into fov_deg (perspective)
    render of the scan --> mask.png (ray hits), image.png (Lambertian, vertex colours if any)

Image samples (``Sample.files["image"]``, dataset ``images:``), kept at their own resolution::

    NAME.png                    --> image.png (RGB uint8)
    NAME_mask.png or alpha      --> mask.png  (an empty mask is an error)
    camera.json: orthographic, identity world_to_camera, pixel size 2 / H, so the image is
                 2.0 units high and centred on the camera axis (x right, y up, z to the viewer)
    NAME_normal_front/back.*    --> normal_front_in.exr / normal_back_in.exr (float32 "RGB",
                 camera frame, unit inside the map's mask — its alpha, else the image mask —
                 zeros outside); validated: same (H, W) as the image, no NaN inside the mask,
                 unit length within 1e-2 after decoding (8-bit PNG quantisation is ~1/255)
    NAME_body.*                 --> body.ply (must already be in the camera frame above)
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.camera import Camera
from pipeline.errors import ConfigError, InputError
from pipeline.io import (load_mesh, read_mask, read_normal_map, read_ply, read_png, write_exr, write_json,
                         write_mask, write_ply, write_png)
from pipeline.stage import Inputs, stage
from stages.common.render import Renderer, shade

UNIT_TOL = 1e-2


@dataclass(frozen=True)
class PrepareParams:
    """The ``prepare:`` section of params.yaml."""

    resolution: int = 512                                          # rendered image size (mesh samples)
    projection: Literal["orthographic", "perspective"] = "orthographic"
    margin: float = 0.05                                           # fraction of the image left free
    fov_deg: float = 30.0                                          # vertical field of view (perspective)


# --------------------------------------------------------------------------- mesh samples
def load_scan(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Load a scan with its vertex colours when it has any.

    Returns
    -------
    V : (n, 3) float64, F : (m, 3) int64, colors : (n, 3) uint8 or None

    Raises
    ------
    InputError
        Missing, unreadable or empty file, no triangles, non-finite coordinates.
    """
    path = Path(path)
    if path.suffix.lower() == ".ply" and path.is_file() and path.stat().st_size > 0:
        try:
            ply = read_ply(path)  # fast binary reader that keeps colours
        except InputError:
            ply = None  # another PLY layout: trimesh below reads it or names what is wrong
        if ply is not None:
            V, F = ply.V, ply.F
            if len(V) == 0 or len(F) == 0:
                raise InputError(path, f"mesh has no triangles (got {len(V)} vertices, {len(F)} faces)")
            if not np.all(np.isfinite(V)):
                raise InputError(path, "mesh has non-finite vertex coordinates")
            if F.min() < 0 or F.max() >= len(V):
                raise InputError(path, f"faces index vertices {F.min()}..{F.max()} but the mesh has {len(V)}")
            return V, F, ply.colors
    m = load_mesh(path)  # raises InputError naming the file for every bad case
    if m.F.min() < 0 or m.F.max() >= len(m.V):
        raise InputError(path, f"faces index vertices {m.F.min()}..{m.F.max()} but the mesh has {len(m.V)}")
    return m.V, m.F, None


def perspective_from_front(width: int, height: int, bounds_min: np.ndarray, bounds_max: np.ndarray,
                           fov_deg: float = 30.0, yaw_deg: float = 0.0, up: str = "z", front: str = "-y",
                           margin: float = 0.05) -> Camera:
    """A pinhole camera on the front axis of a person, at the distance that frames its box.

    The rotation is that of :meth:`Camera.look_from_front`; the eye looks along -z at the box
    centre, with vertical field of view ``fov_deg``, from the smallest distance D at which the
    box's near face (half extents hx, hy at depth D - hz) fits inside the image less ``margin``::

        D = max(hy / tan(fov/2), hx / tan(fov_x/2)) / (1 - 2 margin) + hz
    """
    if not 0.0 < fov_deg < 180.0:
        raise ValueError(f"fov_deg must be in (0, 180), got {fov_deg}")
    ortho = Camera.look_from_front(width, height, bounds_min, bounds_max, yaw_deg=yaw_deg, up=up, front=front,
                                   margin=margin)
    T = ortho.T
    lo, hi = np.asarray(bounds_min, float), np.asarray(bounds_max, float)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    c = corners @ T[:3, :3].T + T[:3, 3]  # centred at the origin
    hx, hy, hz = np.abs(c).max(axis=0)
    f = (height / 2.0) / np.tan(np.deg2rad(fov_deg) / 2.0)
    D = max(hy * f / (height / 2.0), hx * f / (width / 2.0)) / (1.0 - 2.0 * margin) + hz
    T[2, 3] -= D
    K = ((f, 0.0, (width - 1) / 2.0), (0.0, f, (height - 1) / 2.0), (0.0, 0.0, 1.0))
    return Camera(width=width, height=height, projection="perspective", K=K,
                  world_to_camera=tuple(map(tuple, T.tolist())))


def _prepare_mesh(sample, params: PrepareParams, out: Path) -> None:
    extra = dict(sample.extra)
    scale = float(extra.get("scale", 1.0))
    up, front, yaw = extra.get("up", "z"), extra.get("front", "-y"), float(extra.get("yaw_deg", 0.0))
    scan = Path(sample.files["scan"])
    V, F, colors = load_scan(scan)
    V = V * scale
    res = params.resolution
    if params.projection == "orthographic":
        cam = Camera.look_from_front(res, res, V.min(0), V.max(0), yaw_deg=yaw, up=up, front=front,
                                     margin=params.margin)
    else:
        cam = perspective_from_front(res, res, V.min(0), V.max(0), fov_deg=params.fov_deg, yaw_deg=yaw, up=up,
                                     front=front, margin=params.margin)
    r = Renderer(V, F, colors).render(cam)
    if not r.mask.any():
        raise InputError(scan, f"the scan renders to an empty mask at {res}x{res} (degenerate or flat mesh?)")
    write_ply(out / "gt.ply", V, F, colors=colors)
    if sample.files.get("body"):
        body = Path(sample.files["body"])
        Vb, Fb, _ = load_scan(body)
        write_ply(out / "body.ply", Vb * scale, Fb)
    write_json(out / "camera.json", cam.to_json())
    write_mask(out / "mask.png", r.mask)
    write_png(out / "image.png", shade(r))


# --------------------------------------------------------------------------- image samples
def load_image_rgb(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """(H, W, 3) uint8 RGB image and its alpha channel as a mask (or None)."""
    img = read_png(path)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.dtype != np.uint8:
        raise InputError(path, f"image must be 8 or 16 bit, got {img.dtype}")
    alpha = None
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    elif img.shape[2] == 4:
        alpha = img[..., 3] > 0
        img = img[..., :3]
    elif img.shape[2] == 2:  # grey + alpha
        alpha = img[..., 1] > 0
        img = np.repeat(img[..., :1], 3, axis=2)
    if img.shape[0] < 2 or img.shape[1] < 2:
        raise InputError(path, f"image must be at least 2x2 pixels, got {img.shape[:2]}")
    return np.ascontiguousarray(img), alpha


def load_normal_map(path: Path, shape: tuple[int, int], image_mask: np.ndarray,
                    image: Path) -> np.ndarray:
    """Read and validate a normal map that comes with an image (EXR "RGB" or ICON PNG).

    Parameters
    ----------
    path : Path of the map
    shape : (H, W) of the image it belongs to
    image_mask : (H, W) bool, used as the map's mask when the map has no alpha channel
    image : Path of the image (for messages)

    Returns
    -------
    (H, W, 3) float32, unit inside the map's mask, zeros outside.
    """
    n, alpha = read_normal_map(path)
    if n.ndim != 3 or n.shape[2] != 3 or n.shape[:2] != tuple(shape):
        raise InputError(path, f"normal map must be {shape[0]}x{shape[1]}x3 like the image {image.name}, "
                               f"got shape {n.shape}")
    region = image_mask if alpha is None else alpha
    if not region.any():
        raise InputError(path, "normal map's alpha mask is empty (no pixel inside)")
    inside = n[region].astype(np.float64)
    bad = ~np.isfinite(inside).all(axis=1)
    if bad.any():
        raise InputError(path, f"normal map has {int(bad.sum())} NaN/inf pixels inside the mask; expected none")
    length = np.linalg.norm(inside, axis=1)
    off = np.abs(length - 1.0) > UNIT_TOL
    if off.any():
        raise InputError(path, f"normals must be unit length within {UNIT_TOL} inside the mask; {int(off.sum())} of "
                               f"{len(length)} pixels are not (|n| from {length.min():.3g} to {length.max():.3g})")
    out = np.zeros(n.shape, np.float32)
    out[region] = inside / length[:, None]
    return out


def _prepare_image(sample, out: Path) -> None:
    files = sample.files
    image = Path(files["image"])
    img, alpha = load_image_rgb(image)
    H, W = img.shape[:2]
    if files.get("mask"):
        mpath = Path(files["mask"])
        mask = read_mask(mpath)
        if mask.shape != (H, W):
            raise InputError(mpath, f"mask must be {H}x{W} like the image {image.name}, "
                                    f"got {mask.shape[0]}x{mask.shape[1]}")
    elif alpha is not None:
        mpath, mask = image, alpha
    else:
        raise InputError(image, f"no mask: expected {image.stem}_mask.png beside the image or an alpha channel")
    if not mask.any():
        what = "mask" if mpath != image else "alpha channel (the mask)"
        raise InputError(mpath, f"{what} is empty: no pixel inside, expected the person's silhouette")
    for role in ("normal_front", "normal_back"):
        if files.get(role):
            n = load_normal_map(Path(files[role]), (H, W), mask, image)
            write_exr(out / f"{role}_in.exr", {"RGB": n})
    if files.get("body"):
        Vb, Fb, _ = load_scan(Path(files["body"]))
        write_ply(out / "body.ply", Vb, Fb)
    cam = Camera(width=W, height=H, projection="orthographic", pixel_size=2.0 / H, center=(0.0, 0.0))
    write_json(out / "camera.json", cam.to_json())
    write_mask(out / "mask.png", mask)
    write_png(out / "image.png", img)


# --------------------------------------------------------------------------- stage
@stage(name="prepare", after=(), params=PrepareParams, outputs=("image.png", "mask.png", "camera.json"))
def run(inputs: Inputs, params: PrepareParams, out: Path) -> None:
    """Render or copy a sample into image.png, mask.png, camera.json (+ gt.ply, body.ply, normal maps)."""
    if params.resolution < 8:
        raise ConfigError(f"prepare.resolution must be >= 8, got {params.resolution}")
    if not 0.0 <= params.margin < 0.5:
        raise ConfigError(f"prepare.margin must be in [0, 0.5), got {params.margin}")
    if params.projection == "perspective" and not 0.0 < params.fov_deg < 180.0:
        raise ConfigError(f"prepare.fov_deg must be in (0, 180), got {params.fov_deg}")
    sample = inputs.sample
    if sample.files.get("scan"):
        _prepare_mesh(sample, params, out)
    elif sample.files.get("image"):
        _prepare_image(sample, out)
    else:
        raise InputError(sample.name, f"sample has neither a 'scan' nor an 'image' file, "
                                      f"got roles {sorted(sample.files)}")
