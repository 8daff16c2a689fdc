"""Stage ``normals``: front and back normal maps on one pixel grid (DESIGN §2).

Sources (``normals.source``)::

    network  (default: the paper's system) stages.normals.infer.predict_normals(image, mask,
             body_front, body_back, checkpoint), with the body prior's normals rendered from
             the body stage's body.ply through the same camera; needs a body prior
    files    the maps that came with the sample (prepare's normal_front_in.exr /
             normal_back_in.exr), resampled to the resolution: normals bilinear (area when
             shrinking) and renormalised, masks nearest
    render   ground-truth normals ray-cast from the scan gt.ply: an ablation, the upper bound of
             the geometric stages (needs a mesh sample); every number made from it says so

``normals.json`` records where the maps came from (``source``, a human ``label``, and for the
network the checkpoint's file name, sha256 and training size), so every later number can say
which normals it rests on.

The body prior is the ``body`` stage's ``body.ply`` (given with the sample, or fitted to the
photo); the mask is that stage's ``mask.png`` when it made one (a plain photo), else prepare's.

Every map is written at ``resolution`` rows; the camera is prepare's camera rescaled to it
(same field of view, pixel size / focal length scaled), written as camera.json. Outputs::

    normal_front.exr, normal_back.exr   float32 "RGB", camera frame, zeros outside the mask
    normal_front.png, normal_back.png   previews in the ICON RGBA form, RGB = (n + 1) / 2
    mask_front.png, mask_back.png
    camera.json
    preview.png                          front | back side by side
    normals.json                         provenance: source, label, checkpoint (name, sha256, size)
    prior_front.exr, prior_back.exr      when the sample has a body prior (body.ply): its depth
                                         through the same camera (channel "Z", NaN off the body),
                                         read by the depth stage when depth.prior_weight > 0
    prior_gap.exr                        with them: channels "near" and "far", the depth where the
                                         longest empty stretch of each ray between two parts of
                                         the body begins and ends (NaN: no gap), for stitch;
                                         "near_k" / "far_k" (k = 0, 1, 2) the same of the first
                                         three such stretches in ray order, for complete.carve
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.camera import Camera
from pipeline.errors import ConfigError, InputError
from pipeline.io import (normals_to_png, read_exr_channel, read_json, read_mask, read_ply, read_png, write_exr,
                         write_json, write_mask, write_png)
from pipeline.stage import Inputs, stage
from stages.common.layers import gaps_in_order, largest_gap, ray_layers
from stages.common.render import Renderer


SOURCES = ("network", "files", "render")
# Below 32 rows a standing person is a few pixels wide: the depth maps then have no interior
# and stitch fails deep inside with an array-shape message, so the stage refuses it up front.
MIN_RESOLUTION = 32


@dataclass(frozen=True)
class NormalsParams:
    """The ``normals:`` section of params.yaml.

    ``source`` defaults to ``network``: the system reconstructs from the image. ``render``
    (ground-truth normals) is the upper-bound ablation, ``files`` another tool's maps.
    """

    source: Literal["network", "files", "render"] = "network"
    resolution: int = 512          # rows of the maps; columns follow the image's aspect ratio
    checkpoint: str = ""           # network weights (source=network); '' = the shipped checkpoint
    # the weights for a body the body stage fitted to the photo: '' = the shipped fine-tuned
    # normals_512_fitted.pt while `checkpoint` is the shipped one (else `checkpoint`), "same" =
    # `checkpoint`, or a path (infer.checkpoint_for). From the photo alone (`ours` Chamfer mean)
    # it took the 16 held-out generated people from 2.210 to 2.003 cm (better on 11), the 8
    # bundled from 2.602 to 2.493 (6); a given body keeps `checkpoint` (README)
    fitted_checkpoint: str = ""
    network_size: int = 0          # > 0: the checkpoint must be trained at this size (0 = its own)
    smooth_normals: bool = True    # interpolated vertex normals (else face normals) when rendering
    # source=network: average with the mirrored picture's prediction (infer.run_network_mirrored):
    # ~0.5 degrees less held-out error for a second network pass (~0.1 s)
    mirror: bool = True

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"normals.source must be one of {', '.join(SOURCES)}, got {self.source!r}")
        if not isinstance(self.resolution, int) or self.resolution < MIN_RESOLUTION:
            raise ValueError(f"normals.resolution must be an integer >= {MIN_RESOLUTION}, got {self.resolution!r}")
        if not isinstance(self.network_size, int) or self.network_size < 0:
            raise ValueError(f"normals.network_size must be an integer >= 0, got {self.network_size!r}")


def provenance(params: NormalsParams, checkpoint: str | None = None) -> dict:
    """What ``normals.json`` records about the source of the maps (see the module docstring);
    ``checkpoint``: the one that predicted them (None: ``params.checkpoint``)."""
    if params.source == "render":
        return {"source": "render", "label": "ground-truth normals (rendered from the scan; upper bound)"}
    if params.source == "files":
        return {"source": "files", "label": "normal maps given with the sample"}
    from stages.normals.infer import checkpoint_info

    info = checkpoint_info(params.checkpoint if checkpoint is None else checkpoint, params.network_size)
    return {"source": "network",
            "label": f"network normals from the image ({info['checkpoint']} {info['checkpoint_sha256'][:12]}"
                     f"{', mirror-averaged' if params.mirror else ''})",
            **info, "mirror": params.mirror}


def _body_info(body_dir: Path) -> dict:
    """The body stage's ``body.json`` in ``body_dir``, {} where there is none (a body in prepare's
    folder, no body stage); an InputError naming the file when it is not a JSON object."""
    info = body_dir / "body.json"
    if not info.is_file():
        return {}
    d = read_json(info)
    if not isinstance(d, dict):
        raise InputError(info, f"expected a JSON object, got {type(d).__name__}")
    return d


def _prior_source(body_dir: Path) -> str:
    """Where the body prior behind ``prior_*.exr`` came from: the body stage's ``body.json``
    ``source`` ("given" or "fitted"); "given" for a body in prepare's folder (no body stage).
    A damaged ``body.json`` is an InputError naming it: read as "given", a fitted body's guessed
    depth would be taken as the truth by ``stitch``."""
    src = _body_info(body_dir).get("source") or "given"
    if src not in ("given", "fitted"):
        raise InputError(body_dir / "body.json", f"expected 'source' to be 'given' or 'fitted', got {src!r}")
    return str(src)


def rescale_camera(cam: Camera, height: int) -> Camera:
    """``cam`` resampled to ``height`` rows (width by the aspect ratio), same field of view.

    Pixel centres sit at integer coordinates, so a principal point c maps to
    ``(c + 0.5) * s - 0.5``; an orthographic pixel size is divided by the scale s.
    """
    if height < 1:
        raise ValueError(f"height must be positive, got {height}")
    W2 = max(1, int(round(cam.width * height / cam.height)))
    sx, sy = W2 / cam.width, height / cam.height
    if cam.projection == "orthographic":
        return Camera(width=W2, height=height, projection="orthographic", pixel_size=cam.pixel_size / sy,
                      center=cam.center, world_to_camera=cam.world_to_camera)
    K = cam.Kmat
    K2 = ((K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] + 0.5) * sx - 0.5),
          (0.0, K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5), (0.0, 0.0, 1.0))
    return Camera(width=W2, height=height, projection="perspective", K=K2, world_to_camera=cam.world_to_camera)


def resample_normals(n: np.ndarray, mask: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Resample a normal map and its mask to (height, width).

    Parameters
    ----------
    n : (H, W, 3) float32, zeros outside ``mask``
    mask : (H, W) bool

    Returns
    -------
    normals : (height, width, 3) float32, unit inside the mask, zeros outside
    mask : (height, width) bool (nearest; pixels whose resampled normal vanishes are dropped)
    """
    import cv2

    if n.ndim != 3 or n.shape[2] != 3 or mask.shape != n.shape[:2]:
        raise ValueError(f"normals must be (H, W, 3) with an (H, W) mask, got {n.shape} and {mask.shape}")
    if n.shape[:2] == (height, width):
        m2, n2 = mask.copy(), n.astype(np.float32).copy()
    else:
        shrink = width < n.shape[1] or height < n.shape[0]
        interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
        n0 = np.where(mask[..., None], n, 0.0).astype(np.float32)
        n2 = cv2.resize(n0, (width, height), interpolation=interp)
        m2 = cv2.resize(mask.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST) > 0
    length = np.linalg.norm(n2, axis=2)
    m2 &= length > 1e-3
    out = np.zeros((height, width, 3), np.float32)
    out[m2] = n2[m2] / length[m2][:, None]
    return out, m2


def _resize_image(img: np.ndarray, width: int, height: int) -> np.ndarray:
    import cv2

    if img.shape[:2] == (height, width):
        return img
    interp = cv2.INTER_AREA if width < img.shape[1] else cv2.INTER_LINEAR
    return cv2.resize(img, (width, height), interpolation=interp)


def _from_render(prep: Path, cam: Camera, params: NormalsParams):
    gt = prep / "gt.ply"
    if not gt.is_file():
        raise InputError(gt, "normals.source=render needs the ground-truth scan gt.ply, which this sample has not "
                             "(an images: sample?); use normals.source=files or network")
    mesh = read_ply(gt)
    r = Renderer(mesh.V, mesh.F).render(cam, smooth=params.smooth_normals)
    return r.normal_front, r.normal_back, r.mask, r.mask


def _from_files(prep: Path, cam: Camera):
    maps, masks = [], []
    for side in ("front", "back"):
        p = prep / f"normal_{side}_in.exr"
        if not p.is_file():
            raise InputError(p, f"normals.source=files needs the sample's {side} normal map (NAME_normal_{side}.png "
                                f"or .exr beside the image); none came with it")
        n = read_exr_channel(p, "RGB")
        m = np.linalg.norm(n, axis=2) > 0.5
        n2, m2 = resample_normals(n, m, cam.width, cam.height)
        maps.append(n2)
        masks.append(m2)
    return maps[0], maps[1], masks[0], masks[1]


def sample_mask_path(prep: Path, body: Path) -> Path:
    """The sample's mask: the body stage's mask.png when it made one (a plain photo), else prepare's."""
    made = Path(body) / "mask.png"
    return made if made.is_file() else Path(prep) / "mask.png"


def _render_body(body_dir: Path, cam: Camera, params: NormalsParams):
    """The body prior (the body stage's body.ply) rendered through ``cam`` and its gaps along
    each ray (((near, far) of :func:`stages.common.layers.largest_gap`), (near, far) of the first
    three, :func:`stages.common.layers.gaps_in_order`), or (None, None) when the sample has none."""
    body = body_dir / "body.ply"
    if not body.is_file():
        return None, None
    b = read_ply(body)
    renderer = Renderer(b.V, b.F)
    layers = ray_layers(renderer, cam)
    return renderer.render(cam, smooth=params.smooth_normals), (largest_gap(layers, cam), gaps_in_order(layers, cam, 3))


def network_checkpoint(params: NormalsParams, body_dir: Path) -> str:
    """The checkpoint that predicts this sample (:func:`stages.normals.infer.checkpoint_for`)."""
    from stages.normals.infer import checkpoint_for

    return checkpoint_for(params.checkpoint, params.fitted_checkpoint, _prior_source(body_dir))


def _from_network(prep: Path, body_dir: Path, cam: Camera, params: NormalsParams, rb):
    """(front, back, mask, mask, the checkpoint that predicted them) from the network."""
    import cv2

    if rb is None:
        reason = _body_info(body_dir).get("reason")
        why = f" (the body stage fitted none: {reason})" if reason else ""
        raise InputError(body_dir / "body.ply",
                         f"normals.source=network (the default) needs a body prior, which this sample has not{why}: "
                         "install the person detector with `make body-extra` so that the body stage fits one, or "
                         "put the body-model fit beside the scan or image as NAME_body.ply/.obj (in the sample's "
                         "frame), or use --set normals.source=files (normal maps given as "
                         "NAME_normal_front/back.png) or --set normals.source=render (ground-truth normals from "
                         "the scan: the upper-bound ablation)")
    from stages.normals.infer import predict_normals

    H, W = cam.height, cam.width
    image = _resize_image(read_png(prep / "image.png")[..., :3], W, H)
    mask = cv2.resize(read_mask(sample_mask_path(prep, body_dir)).astype(np.uint8), (W, H),
                      interpolation=cv2.INTER_NEAREST) > 0
    checkpoint = network_checkpoint(params, body_dir)
    nf, nb = predict_normals(image, mask, rb.normal_front, rb.normal_back, checkpoint,
                             expect_size=params.network_size, mirror=params.mirror)
    out = []
    for name, n in (("front", nf), ("back", nb)):
        n = np.asarray(n, np.float32)
        if n.shape != (H, W, 3):
            raise ValueError(f"predict_normals {name} must be ({H}, {W}, 3) float, got {n.shape} {n.dtype}")
        n = np.nan_to_num(n)
        length = np.linalg.norm(n, axis=2, keepdims=True)
        n = np.divide(n, length, out=np.zeros_like(n), where=length > 1e-6)
        n[~mask] = 0.0
        out.append(n)
    return out[0], out[1], mask, mask, checkpoint


def preview_pair(front: np.ndarray, back: np.ndarray, mask_front: np.ndarray, mask_back: np.ndarray) -> np.ndarray:
    """(H, 2W + 4, 3) uint8 preview: front | back, RGB = (n + 1) / 2, black background, grey divider."""
    a = normals_to_png(front, mask_front)[..., :3]
    b = normals_to_png(back, mask_back)[..., :3]
    sep = np.full((a.shape[0], 4, 3), 128, np.uint8)
    return np.concatenate([a, sep, b], axis=1)


def _preload(params: NormalsParams) -> tuple[str, ...]:
    """Libraries the runner may import while earlier tasks run: the network's (~1 s a task) when
    the normals come from it, the image and EXR codecs always."""
    return (("torch",) if params.source == "network" else ()) + ("cv2", "OpenEXR")


@stage(name="normals", after=("prepare", "body"), params=NormalsParams,
       outputs=("normal_front.exr", "normal_back.exr", "mask_front.png", "mask_back.png", "normal_front.png",
                "normal_back.png", "camera.json", "preview.png", "normals.json", "prior_front.exr?",
                "prior_back.exr?", "prior_gap.exr?"),
       preload=_preload)
def run(inputs: Inputs, params: NormalsParams, out: Path) -> None:
    """Front and back normal maps from the oracle render, the sample's files, or a network."""
    prep = inputs["prepare"]
    # the runner always passes the body stage; a direct call without it (a test, a tool that
    # predates the stage) reads prepare's folder, where a body given with the sample lies
    body_dir = inputs.dirs.get("body", prep)
    cam = rescale_camera(Camera.load(prep / "camera.json"), params.resolution)
    rb, gap = _render_body(body_dir, cam, params)  # once: the network's input and the depth prior
    used = None                                    # the network's checkpoint for this sample
    if params.source == "render":
        nf, nb, mf, mb = _from_render(prep, cam, params)
    elif params.source == "files":
        nf, nb, mf, mb = _from_files(prep, cam)
    elif params.source == "network":
        nf, nb, mf, mb, used = _from_network(prep, body_dir, cam, params, rb)
    else:
        raise ConfigError(f"normals.source must be render, files or network, got {params.source!r}")
    if not mf.any() or not mb.any():
        raise InputError(prep, f"normals.source={params.source} gives an empty mask at {cam.width}x{cam.height}")
    for side, n, m in (("front", nf, mf), ("back", nb, mb)):
        n = np.where(m[..., None], n, 0.0).astype(np.float32)
        write_exr(out / f"normal_{side}.exr", {"RGB": n})
        write_png(out / f"normal_{side}.png", normals_to_png(n, m))
        write_mask(out / f"mask_{side}.png", m)
    write_json(out / "camera.json", cam.to_json())
    prior = {"prior_source": _prior_source(body_dir)} if rb is not None else {}
    write_json(out / "normals.json", {**provenance(params, used), **prior})
    write_png(out / "preview.png", preview_pair(nf, nb, mf, mb))
    if rb is not None:  # the body prior's depth, for depth.prior_weight > 0 (ECON's d-BiNI)
        for side, z in (("front", rb.depth_front), ("back", rb.depth_back)):
            write_exr(out / f"prior_{side}.exr", {"Z": np.where(rb.mask, z, np.nan).astype(np.float32)})
        # the empty space between two limbs along each ray (stitch keeps their maps apart there)
        # and the first three gaps in ray order (complete.carve cuts them all out)
        (gn, gf), (kn, kf) = gap
        chans = {"near": gn, "far": gf}
        for k in range(len(kn)):
            chans[f"near_{k}"], chans[f"far_{k}"] = kn[k], kf[k]
        write_exr(out / "prior_gap.exr", {c: a.astype(np.float32) for c, a in chans.items()})
