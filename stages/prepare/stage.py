"""Stage ``prepare``: a dataset sample -> ``image.png``, ``mask.png``, ``camera.json`` (+ meshes).

Mesh samples (``Sample.files["scan"]``, datasets ``synthetic`` / ``meshes:`` / ``cape``)::

    scan (any units, any frame) --scale--> world frame, metres --> gt.ply
    body prior (optional)       --scale--> world frame, metres --> body.ply
    checks: scan and body 0.3-3 m tall along 'up' after the scale (else an error that names
            dataset.json's 'scale'); the scan's topology --> sample.json
            {"gt": {"watertight", "height_m", "components", "boundary_edges", "nonmanifold_edges"}}
            and a warning line in the task log when it is not watertight
    camera: Camera.look_from_front framing the scan (orthographic), or a pinhole camera
            on the front axis at the distance that fits the person into fov_deg (perspective)
    render of the scan --> mask.png (ray hits), image.png (Lambertian, vertex colours if any)

    ICON's views (the sample has ``image``, ``mask`` and ``calib`` files: ``data.icon``): the
    camera comes from the calib (the dataset's scale factor first: the sample's
    ``calib_scale``, else ICON's 100, else 1, whichever projects the scan onto the mask), the
    image and mask are theirs; the scan's silhouette through that camera must cover the mask
    with IoU >= 0.7, else an error naming the calib and the scale. sample.json records
    ``views`` ("icon" with ``calib_scale`` and ``mask_iou``, or "rendered").

Image samples (``Sample.files["image"]``, dataset ``images:``), kept at their own resolution::

    NAME.png                    --> image.png (RGB uint8); ECON's NAME_crop.png (the crop, its
                                    front and back normals side by side, H x 3H): its left third
    mask.png, the first of      1. NAME_mask.png            (an explicit mask always wins)
                                2. the image's alpha        (unless fully opaque: no silhouette)
                                3. the front map's alpha, 4. the back map's alpha
                                (an alpha channel outlines where it is >= 1/2: ALPHA_INSIDE)
                                an empty mask is an error; it is the silhouette of the image
                                and of both maps (a map's own alpha only says where it holds data)
                                none of them and no normal maps (a plain photo): NO mask.png,
                                the ``body`` stage segments the person
    sample.json                 {"mask": "given" | "image_alpha" | "normal_alpha" | "none",
                                 "image": "econ_crop_left_third" (only then),
                                 "normal_maps": {role: {"file", "renormalised", "folds", "unblended",
                                                        "filled"}},
                                 "body": {"file", "frame", "checked", "iou", "inside", "cover"}}
    camera.json: orthographic, identity world_to_camera, pixel size 2 / H, so the image is
                 2.0 units high and centred on the camera axis (x right, y up, z to the viewer)
    NAME_normal_front/back.*    --> normal_front_in.exr / normal_back_in.exr (float32 "RGB",
                 camera frame, unit inside mask.png, zeros outside); validated
                 (:func:`stages.prepare.checks.clean_normal_map`): same (H, W) as the image, no
                 NaN inside the mask; a PNG ((n + 1) / 2, ICON / ECON, as they are) renormalised,
                 its anti-aliased rim (0 < alpha < 255) unblended from the file's background
                 or, failing that, filled from inner pixels like a rim pixel (2 px) with no
                 normal; further in, a pixel with |n| < 0.1 an error, 0.1-0.5 a fold
                 (renormalised; more than 1 % of the mask an error); an EXR
                 unit within 1e-2; mean n_z > 0 on the front and < 0 on the back (swapped maps
                 are named as such)
    NAME_body.* or ICON's NAME_smpl.obj / ECON's NAME_smpl_00.obj
                                --> body.ply in the camera frame above, which is ICON's and
                 ECON's frame on the 512x512 crop they processed (that crop is the image);
                 an earlier ICON's mirrored frame is told by the mask
                 (:mod:`stages.prepare.icon_body`); a body that does not lie on the mask is an
                 error
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.camera import Camera
from pipeline.errors import InputError
from pipeline.io import (load_mesh, read_mask, read_normal_map, read_ply, read_png, write_exr, write_json,
                         write_mask, write_ply, write_png)
from pipeline.stage import Inputs, stage
from stages.common.render import Renderer, shade

from .checks import (MAX_HEIGHT_M, MIN_HEIGHT_M, NormalMapError, clean_normal_map, facing_problem, mean_nz,
                     mesh_height, mesh_stats, suggest_scale)

# The smallest image: a standing person fills ~90 % of the rows and is ~1/5 as wide as tall,
# so at 16 rows the silhouette is ~14 x 3 px, the least that still has inside pixels for the
# mask and the network's input. Everything downstream works at normals.resolution.
MIN_RESOLUTION = 16


@dataclass(frozen=True)
class PrepareParams:
    """The ``prepare:`` section of params.yaml."""

    resolution: int = 512                                          # rendered image size (mesh samples)
    projection: Literal["orthographic", "perspective"] = "orthographic"
    margin: float = 0.05                                           # fraction of the image left free
    fov_deg: float = 30.0                                          # vertical field of view (perspective)

    def __post_init__(self) -> None:
        if isinstance(self.resolution, bool) or not isinstance(self.resolution, int) \
                or self.resolution < MIN_RESOLUTION:
            raise ValueError(f"prepare.resolution must be an integer >= {MIN_RESOLUTION} (a person ~3 px wide), "
                             f"got {self.resolution!r}")
        if self.projection not in ("orthographic", "perspective"):
            raise ValueError(f"prepare.projection must be 'orthographic' or 'perspective', got {self.projection!r}")
        if not 0.0 <= self.margin < 0.5:
            raise ValueError(f"prepare.margin must be in [0, 0.5), got {self.margin!r}")
        if not 0.0 < self.fov_deg < 180.0:
            raise ValueError(f"prepare.fov_deg must be in (0, 180), got {self.fov_deg!r}")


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


def check_height(path: Path, V: np.ndarray, sample) -> float:
    """Height in metres of ``V`` (n, 3), already scaled, along the sample's up axis.

    Raises
    ------
    InputError
        Outside 0.3-3 m; names ``dataset.json`` and its ``scale`` (and the unit that would
        fit) for a ``meshes:`` / ``synthetic`` sample, whose ``extra`` carries the scale.
    """
    extra = dict(sample.extra)
    up, scale = str(extra.get("up", "z")), float(extra.get("scale", 1.0))
    h = mesh_height(V, up)
    if MIN_HEIGHT_M <= h <= MAX_HEIGHT_M:
        return h
    got = f"{path.name} is {h:.4g} m tall along +{up}"
    want = f"expected a person {MIN_HEIGHT_M:g}-{MAX_HEIGHT_M:g} m tall"
    if "scale" not in extra:  # not a folder with a dataset.json (e.g. CAPE, in metres)
        raise InputError(path, f"{got}; {want}: the mesh must be in metres")
    js = path.parent / "dataset.json"
    fit = suggest_scale(h / scale)
    fix = (f'set "scale": {fit[0]:g} in {js} if the meshes are in {fit[1]}' if fit
           else f'set "scale" in {js} to the factor that turns the coordinates into metres (0.001 for millimetres)')
    where = f"after dataset.json's scale {scale:g}" if js.is_file() else "with scale 1 (there is no dataset.json)"
    raise InputError(js if js.is_file() else path, f"{got} {where}; {want}: {fix}")


def _prepare_mesh(sample, params: PrepareParams, out: Path) -> None:
    extra = dict(sample.extra)
    scale = float(extra.get("scale", 1.0))
    up, front, yaw = extra.get("up", "z"), extra.get("front", "-y"), float(extra.get("yaw_deg", 0.0))
    scan = Path(sample.files["scan"])
    V, F, colors = load_scan(scan)
    V = V * scale
    height = check_height(scan, V, sample)
    body = Vb = Fb = None
    if sample.files.get("body"):
        body = Path(sample.files["body"])
        Vb, Fb, _ = load_scan(body)
        Vb = Vb * scale
        check_height(body, Vb, sample)
    res = params.resolution
    views: dict = {"views": "rendered"}
    if sample.files.get("calib"):
        cam, image, mask, views = given_view(sample, V, F)
    else:
        if params.projection == "orthographic":
            cam = Camera.look_from_front(res, res, V.min(0), V.max(0), yaw_deg=yaw, up=up, front=front,
                                         margin=params.margin)
        else:
            cam = perspective_from_front(res, res, V.min(0), V.max(0), fov_deg=params.fov_deg, yaw_deg=yaw, up=up,
                                         front=front, margin=params.margin)
        r = Renderer(V, F, colors).render(cam)
        if not r.mask.any():
            raise InputError(scan, f"the scan renders to an empty mask at {res}x{res} (degenerate or flat mesh?)")
        image, mask = shade(r), r.mask
    stats = mesh_stats(V, F)
    if not stats.watertight:
        print(f"warning: the ground truth {scan} is not watertight ({stats.boundary_edges} boundary edges, "
              f"{stats.nonmanifold_edges} edges with 3+ faces, {stats.components} component(s)): P2S and Chamfer "
              f"against it measure an open surface", flush=True)
    write_json(out / "sample.json", {"gt": {"watertight": stats.watertight, "height_m": round(height, 6),
                                            "components": stats.components, "boundary_edges": stats.boundary_edges,
                                            "nonmanifold_edges": stats.nonmanifold_edges}, **views})
    write_ply(out / "gt.ply", V, F, colors=colors)
    if body is not None:
        write_ply(out / "body.ply", Vb, Fb)
    write_json(out / "camera.json", cam.to_json())
    write_mask(out / "mask.png", mask)
    write_png(out / "image.png", image)


MIN_VIEW_IOU = 0.7   # scan silhouette vs the given mask: below this the calib or its scale is wrong


def given_view(sample, V: np.ndarray, F: np.ndarray) -> tuple[Camera, np.ndarray, np.ndarray, dict]:
    """(camera, image (H, W, 3) uint8, mask (H, W) bool, sample.json record) of an ICON view.

    The calib's scale factor is the sample's ``calib_scale`` when set, else the better of ICON's
    100 and 1 by the IoU of the scan's silhouette with the mask (:data:`MIN_VIEW_IOU` at least).
    """
    from data.icon import ICON_SCALE, camera_from_calib, read_calib

    files, extra = sample.files, dict(sample.extra)
    image_p, calib_p = Path(files["image"]), Path(files["calib"])
    img, alpha = load_image_rgb(image_p)
    H, W = img.shape[:2]
    if files.get("mask"):
        mask = read_mask(files["mask"])
        if mask.shape != (H, W):
            raise InputError(files["mask"], f"mask must be {W}x{H} like {image_p.name}, got {mask.shape[1]}x{mask.shape[0]}")
    elif alpha is not None and not alpha.all():
        mask = alpha
    else:
        raise InputError(image_p, "an ICON view needs its mask (mask/NNN.png) or an alpha channel")
    if not mask.any():
        raise InputError(files.get("mask", image_p), "the mask is empty")
    C = read_calib(calib_p)
    scales = [float(extra["calib_scale"])] if extra.get("calib_scale") else [ICON_SCALE, 1.0]
    best = None
    for sc in scales:
        cam = camera_from_calib(C, W, H, sc, calib_p)
        sil = Renderer(V, F).render(cam).mask
        iou = float((sil & mask).sum() / max((sil | mask).sum(), 1))
        if best is None or iou > best[0]:
            best = (iou, sc, cam)
    iou, sc, cam = best
    if iou < MIN_VIEW_IOU:
        raise InputError(calib_p, f"the scan seen through this calib (scale {sc:g} applied first) covers the mask "
                                  f"with IoU {iou:.2f}, expected >= {MIN_VIEW_IOU}: the calib, the mask or the "
                                  f"scale factor does not fit the scan; set \"scale\" in the dataset's dataset.json "
                                  f"to the factor ICON applied (100 in its configurations)")
    return cam, img, mask, {"views": "icon", "calib_scale": sc, "mask_iou": round(iou, 4),
                            "calib": calib_p.name, "view_yaw_deg": view_yaw(cam, str(extra.get("up", "y")),
                                                                            str(extra.get("front", "+z")))}


def view_yaw(cam: Camera, up: str, front: str) -> float:
    """The yaw (degrees, 0.5 degree steps) of :meth:`Camera.look_from_front` whose rotation is
    nearest ``cam``'s: which way a given camera sees the person, for the evaluation's 4 views."""
    R = cam.T[:3, :3]
    z = np.zeros(3)
    yaws = np.arange(0.0, 360.0, 0.5)
    err = [np.abs(Camera.look_from_front(2, 2, z - 1, z + 1, yaw_deg=y, up=up, front=front).T[:3, :3] - R).sum()
           for y in yaws]
    return float(yaws[int(np.argmin(err))])


# --------------------------------------------------------------------------- image samples
# An alpha channel outlines the person where it is at least half: the silhouette of an
# anti-aliased edge passes through the pixels it half covers. Taking every pixel with alpha > 0
# widens it by ~half a pixel all round, and that rim of blends costs the reconstruction: a bundled
# person from ICON-format maps at 256^2, Chamfer 1.66 cm with alpha > 0, 0.64 with alpha >= 1/2
# (0.61 from exact float maps).
ALPHA_INSIDE = 0.5


def alpha_mask(alpha: np.ndarray) -> np.ndarray:
    """(H, W) bool of an integer alpha channel: alpha >= :data:`ALPHA_INSIDE` of full scale."""
    return np.asarray(alpha) >= ALPHA_INSIDE * np.iinfo(np.asarray(alpha).dtype).max


def load_image_rgb(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """(H, W, 3) uint8 RGB image and its alpha channel as a mask (:func:`alpha_mask`, or None)."""
    img = read_png(path)
    alpha = None
    if img.ndim == 3 and img.shape[2] in (2, 4):
        alpha = alpha_mask(img[..., -1])
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.dtype != np.uint8:
        raise InputError(path, f"image must be 8 or 16 bit, got {img.dtype}")
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    elif img.shape[2] == 4:
        img = img[..., :3]
    elif img.shape[2] == 2:  # grey + alpha
        img = np.repeat(img[..., :1], 3, axis=2)
    if img.shape[0] < 2 or img.shape[1] < 2:
        raise InputError(path, f"image must be at least 2x2 pixels, got {img.shape[:2]}")
    return np.ascontiguousarray(img), alpha


def read_given_normals(path: Path, shape: tuple[int, int], image: Path
                       ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """A normal map that came with an image, decoded, and its alpha (EXR "RGB" or ICON PNG).

    Returns
    -------
    n : (H, W, 3) float32, camera frame, as stored (not yet normalised)
    alpha : (H, W) bool or None when the file carries none (alpha > 0: the map holds data)
    coverage : (H, W) float in [0, 1] or None: a PNG's alpha / full scale (its anti-aliased rim
               is 0 < coverage < 1)

    Raises
    ------
    InputError
        Not (H, W, 3) like the image, or an alpha channel with no pixel inside.
    """
    n, alpha = read_normal_map(path)
    if n.ndim != 3 or n.shape[2] != 3 or n.shape[:2] != tuple(shape):
        raise InputError(path, f"normal map must be {shape[0]}x{shape[1]}x3 like the image {image.name}, "
                               f"got shape {n.shape}")
    if alpha is not None and not alpha.any():
        raise InputError(path, "normal map's alpha mask is empty (no pixel inside)")
    coverage = None
    if alpha is not None:
        a = read_png(path)[..., 3]
        coverage = a.astype(np.float64) / np.iinfo(a.dtype).max
    return n, alpha, coverage


#: where an images: sample's mask came from (sample.json "mask")
MASK_SOURCES = ("given", "image_alpha", "normal_alpha", "none")


def choose_mask(files, image: Path, shape: tuple[int, int], image_alpha: np.ndarray | None,
                map_alpha: dict[str, tuple[Path, np.ndarray | None]]
                ) -> tuple[np.ndarray | None, Path | None, str, str]:
    """The sample's mask by the precedence of the module docstring.

    Returns
    -------
    mask : (H, W) bool, not empty; None for a plain photo (no mask file, no alpha, no maps)
    path : the file it came from (None with no mask)
    what : how it is named in messages ("mask", "alpha channel", ...)
    source : one of :data:`MASK_SOURCES`, for sample.json

    Raises
    ------
    InputError
        A mask of another size than the image; an empty mask; normal maps with no silhouette
        to read them in (no mask file, no usable alpha anywhere).
    """
    H, W = shape
    opaque = image_alpha is not None and bool(image_alpha.all())
    if files.get("mask"):
        path, what, source = Path(files["mask"]), "mask", "given"
        mask = read_mask(path)
        if mask.shape != (H, W):
            raise InputError(path, f"mask must be {H}x{W} like the image {image.name}, "
                                   f"got {mask.shape[0]}x{mask.shape[1]}")
    elif image_alpha is not None and not opaque:
        path, mask, what, source = image, image_alpha, "alpha channel (the mask)", "image_alpha"
    else:
        given = [(p, a) for p, a in map_alpha.values() if a is not None]
        if not given:
            if not map_alpha:  # a plain photo: the body stage finds the person
                return None, None, "no mask", "none"
            why = " (its alpha channel is fully opaque, so it outlines nothing)" if opaque else ""
            raise InputError(image, f"no mask to read the normal maps in: expected {image.stem}_mask.png beside "
                                    f"the image, an alpha channel in it or normal maps with alpha{why}")
        (path, mask), what, source = given[0], "normal map's alpha (the mask)", "normal_alpha"
    if not mask.any():
        raise InputError(path, f"{what} is empty: no pixel inside, expected the person's silhouette")
    return mask, path, what, source


def _facing_error(problem: str, maps: dict[str, Path], z: dict[str, float]) -> InputError:
    rule = "(DESIGN §2: both maps in the front camera frame; the back map holds the farthest surface)"
    if problem == "swapped":
        f, b = maps["normal_front"], maps["normal_back"]
        return InputError(f, f"the front and back normal maps look swapped: mean n_z inside the mask is "
                             f"{z['normal_front']:+.3f} in {f.name} (expected > 0, facing the viewer) and "
                             f"{z['normal_back']:+.3f} in {b.name} (expected < 0) {rule}; exchange the two files")
    if problem == "back":
        b = maps["normal_back"]
        return InputError(b, f"the back normal map faces the viewer: mean n_z inside the mask is "
                             f"{z['normal_back']:+.3f}, expected < 0 {rule}; a map rendered from behind must be "
                             f"mirrored left-right with x and z negated")
    f = maps["normal_front"]
    return InputError(f, f"the front normal map faces away from the viewer: mean n_z inside the mask is "
                         f"{z['normal_front']:+.3f}, expected > 0 {rule}")


def image_body(path: Path, cam: Camera, mask: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, dict]:
    """The body prior of an images: sample in its camera frame, and its sample.json record.

    ``NAME_body.*`` and ICON's / ECON's ``*_smpl*.obj`` are read alike: their frame
    (:mod:`stages.prepare.icon_body`) is the image camera frame on their crop, except the
    mirrored one of earlier ICON versions, which :func:`icon_body.choose_frame` tells by the
    mask. Without a mask the body is taken as saved (the documented frame).

    Raises
    ------
    InputError
        Unreadable mesh; a body that does not lie on the mask (less than
        :data:`icon_body.MIN_INSIDE` of it inside, or covering less than
        :data:`icon_body.MIN_COVER` of it) in either frame.
    """
    from . import icon_body

    V, F, _ = load_scan(path)
    if mask is None:
        Vc, Fc = icon_body.to_camera_frame(V, F, icon_body.DEFAULT_FRAME)
        return Vc, Fc, {"file": path.name, "frame": icon_body.DEFAULT_FRAME, "checked": False}
    renderer = lambda Vx, Fx: Renderer(Vx, Fx).render(cam).mask  # noqa: E731
    frame, fit = icon_body.choose_frame(V, F, mask, renderer)
    if fit.inside < icon_body.MIN_INSIDE or fit.cover < icon_body.MIN_COVER:
        raise InputError(path, f"the body does not lie on the mask: {fit.inside:.0%} of its silhouette is inside "
                               f"the mask (expected >= {icon_body.MIN_INSIDE:.0%}) and it covers {fit.cover:.0%} "
                               f"of the mask (expected >= {icon_body.MIN_COVER:.0%}), IoU {fit.iou:.2f}; the body "
                               f"must be in the image's camera frame (x right, y up, z to the viewer, the image "
                               f"2 units high, centred), as ICON's and ECON's *_smpl*.obj are on the 512x512 crop "
                               f"they processed: give that crop as the image, not the photo")
    Vc, Fc = icon_body.to_camera_frame(V, F, frame)
    return Vc, Fc, {"file": path.name, "frame": frame, "checked": True, "iou": round(fit.iou, 4),
                    "inside": round(fit.inside, 4), "cover": round(fit.cover, 4)}


def econ_crop_panel(stem: str, img: np.ndarray) -> np.ndarray | None:
    """The crop of ECON's ``png/<name>_crop.png`` (H, 3H, 3): the left third, or None.

    ECON writes the crop it processed, its front and its back normal map side by side, each
    H x H; its body mesh (``<name>_smpl_00.obj``) is in the frame of the first.
    """
    H, W = img.shape[:2]
    return img[:, :H] if stem.endswith("_crop") and W == 3 * H else None


def _prepare_image(sample, out: Path) -> None:
    files = sample.files
    image = Path(files["image"])
    img, alpha = load_image_rgb(image)
    record: dict = {}
    panel = econ_crop_panel(image.stem, img)
    if panel is not None:
        img = np.ascontiguousarray(panel)
        alpha = None if alpha is None else np.ascontiguousarray(alpha[:, :img.shape[1]])
        record["image"] = "econ_crop_left_third"
        print(f"{image.name}: ECON's crop | normal_F | normal_B strip, the left {img.shape[1]}x{img.shape[0]} "
              f"square taken as the image", flush=True)
    H, W = img.shape[:2]
    raw: dict[str, tuple[Path, np.ndarray, np.ndarray | None, np.ndarray | None]] = {}
    for role in ("normal_front", "normal_back"):
        if files.get(role):
            p = Path(files[role])
            raw[role] = (p, *read_given_normals(p, (H, W), image))
    map_alpha = {r: (p, a if c is None else c >= ALPHA_INSIDE) for r, (p, _, a, c) in raw.items()}
    mask, _, _, source = choose_mask(files, image, (H, W), alpha, map_alpha)
    maps: dict[str, Path] = {}
    z: dict[str, float] = {}
    cleaned: dict[str, np.ndarray] = {}
    record["mask"] = source
    for role, (p, n, a, cov) in raw.items():
        try:
            cm = clean_normal_map(n, a, mask, "exr" if p.suffix.lower() == ".exr" else "png", coverage=cov)
        except NormalMapError as exc:
            raise InputError(p, str(exc)) from None
        if cm.renormalised or cm.filled or cm.unblended:
            print(f"{p.name}: {cm.renormalised} pixels renormalised ({cm.folds} across folds, |n| < 0.5), "
                  f"{cm.unblended} anti-aliased rim pixels unblended from the background, {cm.filled} rim pixels "
                  f"without a normal filled from their neighbours", flush=True)
        maps[role], z[role], cleaned[role] = p, mean_nz(cm.normals, mask), cm.normals
        record.setdefault("normal_maps", {})[role] = {"file": p.name, "renormalised": cm.renormalised,
                                                      "folds": cm.folds, "unblended": cm.unblended,
                                                      "filled": cm.filled}
    problem = facing_problem(z.get("normal_front"), z.get("normal_back"))
    if problem is not None:
        raise _facing_error(problem, maps, z)
    cam = Camera(width=W, height=H, projection="orthographic", pixel_size=2.0 / H, center=(0.0, 0.0))
    body = None
    if files.get("body"):
        body = image_body(Path(files["body"]), cam, mask)
        record["body"] = body[2]
    for role, n in cleaned.items():
        write_exr(out / f"{role}_in.exr", {"RGB": n})
    if body is not None:
        write_ply(out / "body.ply", body[0], body[1])
    write_json(out / "camera.json", cam.to_json())
    if mask is not None:
        write_mask(out / "mask.png", mask)
    write_png(out / "image.png", img)
    write_json(out / "sample.json", record)


# --------------------------------------------------------------------------- stage
def _preload(params: PrepareParams) -> tuple[str, ...]:
    """Libraries the runner may import while earlier tasks run (the image codec and the ray caster)."""
    return ("cv2", "embreex")


@stage(name="prepare", after=(), params=PrepareParams,
       outputs=("image.png", "mask.png?", "camera.json", "sample.json?", "gt.ply?", "body.ply?",
                "normal_front_in.exr?", "normal_back_in.exr?"),
       preload=_preload)
def run(inputs: Inputs, params: PrepareParams, out: Path) -> None:
    """Render or copy a sample into image.png, mask.png, camera.json (+ gt.ply, body.ply, normal maps)."""
    sample = inputs.sample
    if sample.files.get("scan"):
        _prepare_mesh(sample, params, out)
    elif sample.files.get("image"):
        _prepare_image(sample, out)
    else:
        raise InputError(sample.name, f"sample has neither a 'scan' nor an 'image' file, "
                                      f"got roles {sorted(sample.files)}")
