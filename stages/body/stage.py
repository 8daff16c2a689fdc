"""Stage ``body``: the body prior of a sample, given or fitted to the photo (issue 16).

::

    prepare/body.ply given  --copy-->  body.ply, body.json {"source": "given"}
                            (+ overlay.png for a photo: the given body drawn over it; a photo
                            with a body but no mask, e.g. ICON's crop and its _smpl.obj, gets
                            the detector's mask.png)
    body.missing=none       a sample without a body goes on without one (body.json
                            {"source": "none"}; a plain photo still gets the detector's mask):
                            the no-body-prior ablation

    otherwise:
    prepare/image.png --detect_person (mediapipe)--> 33 landmarks, world landmarks, mask probability
    mask: prepare/mask.png when the sample came with one (NAME_mask.png, an alpha channel, a
          normal map's alpha: a given mask always wins), else the detector's mask cut to the
          region that holds the landmarks; several people (detect.detect_people: one per pass,
          each painted out before the next): the largest is fitted, and the log says so
    framing checks (detect.framing): too small / too little visible -> an error naming why;
          parts cut off by the frame -> warnings
    skin: stages.body.skin.skin_mask(image, mask, keypoints): the mask's pixels of the face's colour
    stages.body.fit.fit_body(keypoints, visibility, mask, camera, world, skin) --> camera frame
          --Camera.to_world--> body.ply, in the frame of a given body (the same for an images: sample,
          whose camera is the identity)

Outputs: ``body.ply``, ``body.json`` (source, where the mask came from, warnings, times and the
fit's info), ``keypoints.json`` (the 33 landmarks, pixel and metric), ``mask.png`` (only when
the sample had none), ``overlay.png`` (the photo with the person's outline, the fitted body
and the skeleton drawn over it).

mediapipe is optional (``make body-extra``). Without it a sample that needs detection (a plain
photo: no mask, no body) fails with the install command; one that has a mask but no body gets
``body.json {"source": "none"}`` and no body.ply, so the stages that do not need a body (normal
maps given as files) still run, and the network normals say what is missing.

Every problem is a clear line in the task's log (``warning: ...``) and in ``body.json``'s
``warnings``, which the report shows; an error fails this sample only.
"""
from __future__ import annotations

import dataclasses
import shutil
import time
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.camera import Camera
from pipeline.errors import InputError
from pipeline.io import read_json, read_mask, read_ply, read_png, write_json, write_mask, write_png, write_ply
from pipeline.stage import Inputs, stage

from .detect import (INSTALL_COMMAND, LANDMARK_NAMES, SKELETON, DetectorMissing, detect_people, detect_person,
                     framing, seen)
from .skin import skin_mask

try:  # engineer A's fit; the stage still loads (and says so when it must fit) while it is missing
    from .fit import BodyFitParams, fit_body
except ModuleNotFoundError as _exc:  # pragma: no cover - only while stages/body/fit.py is not in the tree
    if _exc.name != f"{__package__}.fit":
        raise
    BodyFitParams, fit_body = None, None


@dataclass(frozen=True)
class DetectParams:
    """The detection part of the ``body:`` section (the fit's parameters follow, flat)."""

    min_height_px: int = 64        # a shorter person is refused (detect.framing explains the 64)
    seen_visibility: float = 0.5   # a landmark counts as seen (framing checks, overlay) at mediapipe's drawing threshold
    mask_threshold: float = 0.5    # person where the mask probability is above even odds
    detect_confidence: float = 0.5  # mediapipe's min_detection_confidence, its default
    max_people: int = 3            # detection passes (detect.detect_people): enough to tell one person from several
    # A sample that came without a body: "fit" one (the system), or "none": go on without a body
    # prior (the no-prior ablation of bench/fidelity.py; the network normals then refuse it).
    missing: Literal["fit", "none"] = "fit"

    def __post_init__(self) -> None:
        if self.missing not in ("fit", "none"):
            raise ValueError(f"body.missing must be 'fit' or 'none', got {self.missing!r}")
        for name in ("min_height_px", "max_people"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"body.{name} must be a positive integer, got {v!r}")
        for name in ("seen_visibility", "mask_threshold", "detect_confidence"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"body.{name} must be in [0, 1], got {v!r}")


def _combine(own: type, fit: type | None) -> type:
    """One frozen dataclass with the fields of ``own`` then ``fit`` (the flat ``body:`` section).

    Its ``__post_init__`` runs both validations; ``.detect`` and ``.fit`` give the two parts back.
    """
    if fit is None:
        return own
    own_hints, fit_hints = typing.get_type_hints(own), typing.get_type_hints(fit)
    clash = set(own_hints) & set(fit_hints)
    if clash:
        raise TypeError(f"body params: the fit's fields {sorted(clash)} clash with the detection's")
    fields = [(f.name, own_hints[f.name], dataclasses.field(default=f.default)) for f in dataclasses.fields(own)]
    fields += [(f.name, fit_hints[f.name],
                dataclasses.field(default=f.default) if f.default is not dataclasses.MISSING
                else dataclasses.field(default_factory=f.default_factory)) for f in dataclasses.fields(fit)]
    own_names = [f.name for f in dataclasses.fields(own)]
    fit_names = [f.name for f in dataclasses.fields(fit)]

    def part_detect(self):
        return own(**{n: getattr(self, n) for n in own_names})

    def part_fit(self):
        return fit(**{n: getattr(self, n) for n in fit_names})

    def post_init(self) -> None:
        part_detect(self)
        part_fit(self)

    cls = dataclasses.make_dataclass(
        "BodyParams", fields, frozen=True,
        namespace={"__post_init__": post_init, "detect": property(part_detect), "fit": property(part_fit),
                   "__doc__": "The ``body:`` section of params.yaml: detection (DetectParams) and fit "
                              "(stages.body.fit.BodyFitParams) fields, flat."})
    cls.__module__ = __name__
    return cls


BodyParams = _combine(DetectParams, BodyFitParams)


# --------------------------------------------------------------------------- pure kernels
def draw_overlay(image: np.ndarray, person: np.ndarray | None, body: np.ndarray | None,
                 body_shade: np.ndarray | None, keypoints: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """The photo with the person's outline, the body and the skeleton drawn over it.

    Parameters
    ----------
    image : (H, W, 3) uint8 RGB
    person : (H, W) bool or None      the person mask: its outline in green
    body : (H, W) bool or None        pixels the fitted body covers: blended in blue
    body_shade : (H, W) float or None  shading in [0, 1] of those pixels (e.g. n_z)
    keypoints : (33, 2) float, pixel (u, v), or None (a given body: no skeleton)
    visible : (33,) bool or None       seen landmarks are filled dots, the others hollow

    Returns
    -------
    (H, W, 3) uint8 RGB, a new array
    """
    import cv2

    img = np.asarray(image, np.uint8)
    H, W = img.shape[:2]
    out = img.astype(np.float32)
    if body is not None and body.any():
        s = np.ones((H, W), np.float32) if body_shade is None else np.clip(body_shade, 0.0, 1.0).astype(np.float32)
        colour = np.stack([60 + 80 * s, 110 + 90 * s, 200 + 55 * s], axis=-1)
        out[body] = 0.45 * out[body] + 0.55 * colour[body]
    out = np.clip(out + 0.5, 0, 255).astype(np.uint8)
    scale = max(1, int(round(max(H, W) / 512)))
    if person is not None and person.any():
        cs, _ = cv2.findContours(person.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, cs, -1, (40, 220, 60), scale)
    if keypoints is None:
        return out
    kp = np.asarray(keypoints, float)
    vis = np.asarray(visible, bool)
    for a, b in SKELETON:
        if vis[a] and vis[b]:
            cv2.line(out, tuple(int(round(x)) for x in kp[a]), tuple(int(round(x)) for x in kp[b]), (255, 200, 0),
                     scale, cv2.LINE_AA)
    for (u, v), ok in zip(kp, vis):
        cv2.circle(out, (int(round(u)), int(round(v))), 2 * scale + 1, (255, 60, 30), -1 if ok else scale,
                   cv2.LINE_AA)
    return out


# --------------------------------------------------------------------------- stage I/O
def mask_given(prep: Path) -> bool:
    """Whether prepare's mask.png came with the sample (and was not left for this stage to make)."""
    if not (prep / "mask.png").is_file():
        return False
    info = read_json(prep / "sample.json") if (prep / "sample.json").is_file() else {}
    return not (isinstance(info, dict) and info.get("mask") == "none")


def _log(msg: str, warnings: list[str]) -> None:
    warnings.append(msg)
    print(f"warning: {msg}", flush=True)


def _keypoints_json(det, ok: np.ndarray, shape: tuple[int, int], min_visibility: float) -> dict:
    H, W = shape
    return {"format": "mediapipe BlazePose 33 landmarks", "image_size": [W, H],
            "pixel_convention": "u right, v down, pixel centres at integers",
            "world_convention": "mediapipe's: metres, origin between the hips, x right, y down, z away from the camera",
            "seen_visibility": min_visibility,
            "landmarks": [{"name": n, "u": round(float(u), 3), "v": round(float(v), 3),
                           "visibility": round(float(vis), 4), "seen": bool(s),
                           **({"world": [round(float(x), 5) for x in det.world[i]]} if det.world is not None else {})}
                          for i, (n, (u, v), vis, s) in enumerate(zip(LANDMARK_NAMES, det.keypoints, det.visibility,
                                                                      ok))]}


def _given_overlay(prep: Path, out: Path, image: np.ndarray, mask: np.ndarray) -> None:
    """overlay.png of an image sample that came with its body (an ICON / ECON fit): body over photo."""
    from stages.common.render import Renderer

    cam = Camera.load(prep / "camera.json")
    body = read_ply(out / "body.ply")
    r = Renderer(body.V, body.F).render(cam)
    write_png(out / "overlay.png", draw_overlay(image, mask, r.mask, r.normal_front[..., 2], None, None))


def _detect(image: np.ndarray, given: np.ndarray | None, dp, source_image: Path, warnings: list[str]):
    """(detection, mask, where the mask came from) for the stage: one pass under a given mask,
    else :func:`detect.detect_people` and the largest person (several: a warning each)."""
    H, W = image.shape[:2]
    if given is not None:   # the given mask says who the person is: one pass
        det, people = detect_person(image, min_confidence=dp.detect_confidence), []
    else:
        people = detect_people(image, max_people=dp.max_people, min_confidence=dp.detect_confidence,
                               threshold=dp.mask_threshold, min_visibility=dp.seen_visibility,
                               detector=detect_person)
        people.sort(key=lambda p: -int(p[1].mask.sum()))          # the largest first
        det = people[0][0] if people else None
    if det is None:
        raise InputError(source_image, f"no person found: mediapipe's pose model sees no one in this {W}x{H} image "
                                       f"(expected one person, whole or mostly in the frame, at least "
                                       f"{dp.min_height_px} px tall)")
    if given is not None:
        return det, given, "given"
    if det.probability is None:
        raise InputError(source_image, "mediapipe returned no segmentation mask (expected one with "
                                       "enable_segmentation=True)")
    choice = people[0][1]
    if not choice.mask.any():
        raise InputError(source_image, f"the person mask is empty: no pixel has a probability above "
                                       f"body.mask_threshold={dp.mask_threshold}")
    if choice.regions > 1:
        _log(f"the person mask has {choice.regions} separate regions (several people?): kept the one with "
             f"the landmarks ({int(choice.mask.sum())} px), dropped {choice.dropped_px} px; mediapipe's pose model "
             f"follows one person", warnings)
    if len(people) > 1:
        areas = ", ".join(str(int(c.mask.sum())) for _, c in people)
        _log(f"{len(people)} people found (mask areas {areas} px): fitted the largest; the others are left "
             f"out of the mask and the reconstruction", warnings)
    return det, choice.mask, "detected"


@stage(name="body", after=("prepare",), params=BodyParams,
       outputs=("body.json", "body.ply?", "keypoints.json?", "mask.png?", "overlay.png?"))
def run(inputs: Inputs, params, out: Path) -> None:
    """The body prior: prepare's body.ply passed through, or a body-model fit to the detected person."""
    prep = inputs["prepare"]
    dp = params.detect if hasattr(params, "detect") else params
    source_image = Path(inputs.sample.files.get("image", prep / "image.png"))
    has_mask = mask_given(prep)
    photo = not (prep / "gt.ply").is_file()
    warnings: list[str] = []
    if (prep / "body.ply").is_file():
        shutil.copyfile(prep / "body.ply", out / "body.ply")
        info = {"source": "given", "warnings": warnings}
        if photo:   # show how the given body lies on the photo
            image = read_png(prep / "image.png")[..., :3]
            if has_mask:
                mask = read_mask(prep / "mask.png")
            else:   # e.g. ICON's crop (no alpha) with its _smpl.obj: the detector gives the mask
                try:
                    _, mask, info["mask"] = _detect(image, None, dp, source_image, warnings)
                except DetectorMissing as exc:
                    raise InputError(source_image, f"this photo came with a body but no mask (no NAME_mask.png, "
                                                   f"no alpha): give one, or install person detection: {exc}") from None
                write_mask(out / "mask.png", mask)
            _given_overlay(prep, out, image, mask)
        write_json(out / "body.json", info)
        return
    image = read_png(prep / "image.png")[..., :3]
    H, W = image.shape[:2]
    cam = Camera.load(prep / "camera.json")
    given = read_mask(prep / "mask.png") if has_mask else None
    if dp.missing == "none" and given is not None:
        write_json(out / "body.json", {"source": "none", "mask": "given", "reason": "body.missing=none",
                                       "warnings": warnings})
        return
    t0 = time.perf_counter()
    try:
        det, mask, mask_from = _detect(image, given, dp, source_image, warnings)
    except DetectorMissing as exc:
        if given is None:
            raise InputError(source_image, f"a plain photo (no mask, no body) needs person detection: {exc}") from None
        _log(f"no body fitted: {exc}", warnings)
        write_json(out / "body.json", {"source": "none", "mask": "given", "reason": str(exc),
                                       "install": INSTALL_COMMAND, "warnings": warnings})
        return
    detect_s = time.perf_counter() - t0
    if dp.missing == "none":   # a plain photo under body.missing=none: the mask only
        write_mask(out / "mask.png", mask)
        write_json(out / "body.json", {"source": "none", "mask": mask_from, "reason": "body.missing=none",
                                       "warnings": warnings})
        return
    ok = seen(det.keypoints, det.visibility, (H, W), dp.seen_visibility)
    fr = framing(det.keypoints, det.visibility, mask, min_height_px=dp.min_height_px,
                 min_visibility=dp.seen_visibility)
    if fr.error:
        raise InputError(source_image, fr.error)
    for w in fr.warnings:
        _log(w, warnings)
    if fit_body is None:
        raise InputError(Path(__file__).with_name("fit.py"), "the body fit (stages/body/fit.py) is not in this tree")
    t1 = time.perf_counter()
    skin, skin_info = skin_mask(image, mask, det.keypoints, det.visibility)
    fit = fit_body(det.keypoints, det.visibility, mask, cam, world=det.world, params=getattr(params, "fit", None),
                   source=str(source_image), skin=skin)
    fit_s = time.perf_counter() - t1
    V, F = np.asarray(fit.V, np.float64), np.asarray(fit.F, np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or not len(F) or not np.isfinite(V).all():
        raise ValueError(f"fit_body must return finite (n, 3) vertices and faces, got V {V.shape}, F {F.shape}")
    V = cam.to_world(V)   # the fit is in the camera frame; body.ply, like gt.ply, in the camera's world
    for w in (fit.info.get("warnings") or []) if isinstance(fit.info, dict) else []:
        _log(f"body fit: {w}", warnings)
    print(f"detected {int(ok.sum())}/33 landmarks seen, mask {mask_from} ({int(mask.sum())} px, "
          f"{fr.height_px} px tall) in {detect_s:.2f} s; body fitted in {fit_s:.1f} s", flush=True)

    write_ply(out / "body.ply", V, F)
    write_json(out / "keypoints.json", _keypoints_json(det, ok, (H, W), dp.seen_visibility))
    if given is None:
        write_mask(out / "mask.png", mask)
    from stages.common.render import Renderer

    r = Renderer(V, F).render(cam)
    write_png(out / "overlay.png", draw_overlay(image, mask, r.mask, r.normal_front[..., 2], det.keypoints, ok))
    body_iou = float((r.mask & mask).sum() / max((r.mask | mask).sum(), 1))
    write_json(out / "body.json", {"source": "fitted", "mask": mask_from, "warnings": warnings,
                                   "landmarks_seen": int(ok.sum()), "height_px": fr.height_px,
                                   "detect_s": round(detect_s, 4), "fit_s": round(fit_s, 3),
                                   "body_mask_iou": round(body_iou, 4), "skin": skin_info, "fit": fit.info})

