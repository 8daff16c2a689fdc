"""Person detection for the ``body`` stage: 33 BlazePose landmarks and a person mask.

The detector is mediapipe 0.10.21's legacy ``solutions.pose`` (Apache-2.0), an OPTIONAL extra:
its wheel is the last one that carries its models (``pose_landmark_full.tflite``, so
``model_complexity=1``; the heavy model of complexity 2 and every later release download their
models at run time, which an offline machine cannot). Its metadata pins ``numpy<2``, so it is
installed without its dependencies by :data:`INSTALL_COMMAND` (see the Makefile's
``body-extra``)::

    image (H, W, 3) uint8 RGB --mediapipe Pose--> landmarks (33, 2) px, visibility (33,),
                                                  world landmarks (33, 3) m, mask probability (H, W)

Everything after the detector is a pure function of arrays, tested without mediapipe:

- :func:`person_mask`: the thresholded probability, cut to the connected region that holds
  the landmarks (the pose model sees one person; its mask may also cover a second one);
- :func:`detect_people`: the pose model follows one person per call, so each person found is
  painted out (:func:`paint_out`) and the model asked again, until it finds no one new; the
  stage fits the largest;
- :func:`framing`: what the frame and the visibilities say about the person (too small, cut
  off by the frame, too little of the torso visible to fit a body).

Conventions: pixel coordinates ``(u, v)`` with u right, v down and pixel centres at integers
(DESIGN §2); world landmarks as mediapipe gives them (the fit's contract): metres, origin between
the hips, x right, y down, z away from the camera (smaller is nearer).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np

INSTALL_COMMAND = "make body-extra"
# The same, spelled out for a machine without make (a test keeps it equal to the Makefile's and to
# pyproject's [body] extra). What `import mediapipe` and its pose solution need beyond the
# project's own dependencies: protobuf 4, absl-py, attrs, flatbuffers (none has dependencies of
# its own); matplotlib and OpenCV, which it also imports, come with pyvista and the project.
# Its jax, sentencepiece and sounddevice are for other solutions and are left out.
PIP_COMMAND = ('.venv/bin/python -m pip install --no-deps mediapipe==0.10.21 "protobuf>=4.25.3,<5" absl-py '
               '"attrs>=19.1" "flatbuffers>=2.0"')

# BlazePose's 33 landmarks, in mediapipe's order.
LANDMARK_NAMES = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye", "right_eye_outer",
    "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder", "right_shoulder", "left_elbow",
    "right_elbow", "left_wrist", "right_wrist", "left_pinky", "right_pinky", "left_index", "right_index",
    "left_thumb", "right_thumb", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle",
    "right_ankle", "left_heel", "right_heel", "left_foot_index", "right_foot_index",
)
N_LANDMARKS = len(LANDMARK_NAMES)
SKELETON = ((11, 12), (11, 13), (13, 15), (12, 14), (14, 16), (11, 23), (12, 24), (23, 24), (23, 25), (25, 27),
            (27, 29), (29, 31), (27, 31), (24, 26), (26, 28), (28, 30), (30, 32), (28, 32), (0, 11), (0, 12))
# the landmarks whose absence matters to a body fit, by part
PARTS = {"head": (0,), "shoulders": (11, 12), "hips": (23, 24), "knees": (25, 26), "ankles": (27, 28)}


class DetectorMissing(ImportError):
    """mediapipe is not installed (or not importable); the message names the install command."""


@dataclass(frozen=True)
class Detection:
    """What :func:`detect_person` finds in one image.

    Attributes
    ----------
    keypoints : (33, 2) float64
        Pixel coordinates (u right, v down) of :data:`LANDMARK_NAMES`; may lie outside the
        image (the model extrapolates cut-off limbs, with low visibility).
    visibility : (33,) float64
        mediapipe's visibility in [0, 1] (likelihood that the landmark is seen, not occluded).
    world : (33, 3) float64 or None
        Metric 3D landmarks as mediapipe gives them: origin between the hips, x right, y down,
        z away from the camera.
    probability : (H, W) float32 or None
        Person-mask probability in [0, 1] on the image's grid.
    """

    keypoints: np.ndarray
    visibility: np.ndarray
    world: np.ndarray | None = None
    probability: np.ndarray | None = None

    def __post_init__(self) -> None:
        if np.shape(self.keypoints) != (N_LANDMARKS, 2):
            raise ValueError(f"keypoints must be ({N_LANDMARKS}, 2), got {np.shape(self.keypoints)}")
        if np.shape(self.visibility) != (N_LANDMARKS,):
            raise ValueError(f"visibility must be ({N_LANDMARKS},), got {np.shape(self.visibility)}")
        if self.world is not None and np.shape(self.world) != (N_LANDMARKS, 3):
            raise ValueError(f"world landmarks must be ({N_LANDMARKS}, 3), got {np.shape(self.world)}")


def import_mediapipe() -> Any:
    """The ``mediapipe`` module, or :class:`DetectorMissing` naming the install command."""
    try:
        import mediapipe  # noqa: PLC0415 (optional extra)
        pose = mediapipe.solutions.pose
    except (ImportError, AttributeError) as exc:
        raise DetectorMissing(
            f"person detection needs the optional mediapipe extra ({type(exc).__name__}: {exc}); install it "
            f"with `{INSTALL_COMMAND}` (or: {PIP_COMMAND})") from None
    return pose


@lru_cache(maxsize=2)
def _pose_model(min_confidence: float) -> Any:
    """One mediapipe Pose graph per process and confidence, kept: building it costs more than a
    detection (0.37 s for the first image against 0.11 s for the next ones, 512^2)."""
    pose = import_mediapipe()
    # static_image_mode: every image is detected afresh (no tracking from the previous one);
    # model_complexity=1: the full landmark model, the one the 0.10.21 wheel ships
    return pose.Pose(static_image_mode=True, model_complexity=1, enable_segmentation=True,
                     min_detection_confidence=min_confidence)


def detect_person(image: np.ndarray, min_confidence: float = 0.5) -> Detection | None:
    """Run mediapipe's pose model on one RGB image.

    Parameters
    ----------
    image : (H, W, 3) uint8
        RGB, row v down.
    min_confidence : float
        mediapipe's ``min_detection_confidence``; 0.5, its own default, keeps its tuned
        trade-off between missed people and false detections.

    Returns
    -------
    Detection or None
        None when the model finds no person.

    Raises
    ------
    DetectorMissing
        mediapipe is not installed.
    ValueError
        ``image`` is not (H, W, 3) uint8.
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
    import_mediapipe()   # says how to install it, also when a model was built before it went away
    res = _pose_model(float(min_confidence)).process(np.ascontiguousarray(image))
    if res.pose_landmarks is None:
        return None
    H, W = image.shape[:2]
    lm = res.pose_landmarks.landmark
    kp = np.array([[p.x * W - 0.5, p.y * H - 0.5] for p in lm], np.float64)   # normalised edges -> centres
    vis = np.clip(np.array([p.visibility for p in lm], np.float64), 0.0, 1.0)
    world = None
    if res.pose_world_landmarks is not None:
        world = np.array([[p.x, p.y, p.z] for p in res.pose_world_landmarks.landmark], np.float64)
    prob = None if res.segmentation_mask is None else np.clip(np.asarray(res.segmentation_mask, np.float32), 0, 1)
    return Detection(keypoints=kp, visibility=vis, world=world, probability=prob)


def detect_people(image: np.ndarray, max_people: int = 3, min_confidence: float = 0.5, threshold: float = 0.5,
                  min_visibility: float = 0.5, detector: Any = None) -> list[tuple[Detection, "MaskChoice"]]:
    """Every person the pose model finds, one per pass, each painted out before the next pass.

    A pass whose person lies mostly (over half its mask) where earlier ones were painted out is
    the remnant of one of them and ends the search, as does a pass that finds no one.

    Parameters
    ----------
    image : (H, W, 3) uint8 RGB
    max_people : int
        Passes at most; 3: each costs a detection (~0.1-0.4 s), and a photo for this pipeline
        holds one person, the extra passes only tell whether others are there.
    min_confidence, threshold, min_visibility : float
        As in :func:`detect_person`, :func:`person_mask` and :func:`seen`.
    detector : callable or None
        ``detector(image, min_confidence) -> Detection | None``; default :func:`detect_person`
        (a test passes a fake).

    Returns
    -------
    list of (Detection, MaskChoice), in the order found (empty: no person); a detection
    without a segmentation mask ends the list after itself, with an empty MaskChoice.
    """
    detector = detector or detect_person
    work = np.array(image, np.uint8, copy=True)
    H, W = work.shape[:2]
    painted = np.zeros((H, W), bool)
    found: list[tuple[Detection, MaskChoice]] = []
    for _ in range(max(1, int(max_people))):
        det = detector(work, min_confidence=min_confidence)
        if det is None:
            break
        if det.probability is None:
            found.append((det, MaskChoice(mask=np.zeros((H, W), bool), regions=0, dropped_px=0)))
            break
        ok = seen(det.keypoints, det.visibility, (H, W), min_visibility)
        choice = person_mask(det.probability, det.keypoints, ok, threshold=threshold)
        area = int(choice.mask.sum())
        if found and (area == 0 or (choice.mask & painted).sum() > 0.5 * area):
            break
        found.append((det, choice))
        if area == 0:
            break
        work, grown = paint_out(work, choice.mask, pad_px=max(3, int(round(0.015 * H))), keep=~painted)
        painted |= grown
    return found


# --------------------------------------------------------------------------- pure kernels
def paint_out(image: np.ndarray, mask: np.ndarray, pad_px: int, keep: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """``image`` with ``mask`` grown by ``pad_px`` filled with the median colour of the rest.

    Parameters
    ----------
    image : (H, W, 3) uint8
    mask : (H, W) bool
    pad_px : int
        Growth (a square of side 2 pad + 1): the mask's anti-aliased rim goes too, so no outline
        of the person is left for the detector to find.
    keep : (H, W) bool or None
        Where the background colour is taken from (default: everything outside the grown mask).

    Returns
    -------
    painted : (H, W, 3) uint8, a new array
    grown : (H, W) bool, the pixels filled
    """
    import cv2

    k = 2 * int(pad_px) + 1
    grown = cv2.dilate(np.asarray(mask, np.uint8), np.ones((k, k), np.uint8)) > 0
    src = ~grown if keep is None else (~grown & keep)
    colour = np.median(image[src], axis=0) if src.any() else np.full(3, 128.0)
    out = np.array(image, np.uint8, copy=True)
    out[grown] = np.round(colour).astype(np.uint8)
    return out, grown

def seen(keypoints: np.ndarray, visibility: np.ndarray, shape: tuple[int, int], min_visibility: float) -> np.ndarray:
    """(33,) bool: landmark inside the image (pixel centres -0.5..W-0.5) with visibility >= ``min_visibility``."""
    H, W = shape
    u, v = keypoints[:, 0], keypoints[:, 1]
    inside = (u >= -0.5) & (u <= W - 0.5) & (v >= -0.5) & (v <= H - 0.5)
    return inside & (np.asarray(visibility) >= min_visibility)


@dataclass(frozen=True)
class MaskChoice:
    """What :func:`person_mask` returns.

    Attributes
    ----------
    mask : (H, W) bool           the kept region (empty when nothing passes the threshold)
    regions : int                 separate regions of at least ``min_fraction`` of the kept one
    dropped_px : int              pixels of the thresholded mask outside the kept region
    """

    mask: np.ndarray
    regions: int
    dropped_px: int


def person_mask(probability: np.ndarray, keypoints: np.ndarray, visible: np.ndarray, threshold: float = 0.5,
                min_fraction: float = 0.01) -> MaskChoice:
    """The connected region of ``probability > threshold`` that holds the person's landmarks.

    The region holding the most visible landmarks wins (ties: the larger one); without a visible
    landmark inside any region, the largest region.

    Parameters
    ----------
    probability : (H, W) float in [0, 1]
    keypoints : (33, 2) float, pixel (u, v)
    visible : (33,) bool, the landmarks to count (e.g. :func:`seen`)
    threshold : float
        0.5, even odds: the probability is a calibrated per-pixel likelihood.
    min_fraction : float
        Other regions smaller than this fraction of the kept one are specks, not people, and
        are not counted in ``regions``; 1 % of a person is a hand's size.

    Returns
    -------
    MaskChoice
    """
    import cv2

    prob = np.asarray(probability, np.float32)
    if prob.ndim != 2:
        raise ValueError(f"probability must be (H, W), got {prob.shape}")
    m = prob > threshold
    H, W = m.shape
    if not m.any():
        return MaskChoice(mask=m, regions=0, dropped_px=0)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m.astype(np.uint8), connectivity=8)
    area = stats[1:, cv2.CC_STAT_AREA].astype(np.int64)          # regions 1..n-1
    votes = np.zeros(n - 1, np.int64)
    kp = np.asarray(keypoints, float)
    for (u, v), ok in zip(kp, np.asarray(visible, bool)):
        iu, iv = int(round(u)), int(round(v))
        if ok and 0 <= iu < W and 0 <= iv < H and labels[iv, iu] > 0:
            votes[labels[iv, iu] - 1] += 1
    best = int(np.lexsort((area, votes))[-1])                     # most votes, then the largest
    keep = labels == best + 1
    others = np.delete(area, best)
    regions = 1 + int((others >= min_fraction * area[best]).sum())
    return MaskChoice(mask=keep, regions=regions, dropped_px=int(others.sum()))


@dataclass(frozen=True)
class Framing:
    """What :func:`framing` finds; ``error`` is None when a body can be fitted.

    Attributes
    ----------
    height_px : int              rows the person spans (mask, else the seen landmarks)
    missing : dict[str, list[str]]   part -> names of its landmarks not seen
    edges : list[str]            image edges the mask touches ("top", "bottom", "left", "right")
    warnings : list[str]         one sentence each, for the log and the report
    error : str or None          why no body can be fitted from this image
    """

    height_px: int
    missing: dict = field(default_factory=dict)
    edges: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    error: str | None = None


def framing(keypoints: np.ndarray, visibility: np.ndarray, mask: np.ndarray | None, min_height_px: int = 64,
            min_visibility: float = 0.5) -> Framing:
    """Check that the person is large enough and enough of it is in the frame.

    Rules: the person must span at least ``min_height_px`` rows (the mask's rows, else the seen
    landmarks'); at least one shoulder and one hip must be seen (the torso anchors the fit),
    else an error; every other part of :data:`PARTS` not seen, and every image edge the mask
    touches, is a warning (the fit then places those parts by its prior).

    Parameters
    ----------
    keypoints : (33, 2) float, pixel (u, v)
    visibility : (33,) float
    mask : (H, W) bool or None
        The person's mask; its shape is the image's. None: only the landmarks are used and the
        image is taken to be their bounding box (no edge test).
    min_height_px : int
        64 rows: mediapipe's landmark model sees the person through a 256 px crop, and below
        about a quarter of it the joints are a few pixels apart.
    min_visibility : float
        0.5: mediapipe's own threshold for drawing a landmark as seen.

    Returns
    -------
    Framing
    """
    kp = np.asarray(keypoints, float)
    vis = np.asarray(visibility, float)
    if mask is not None:
        mask = np.asarray(mask, bool)
        shape = mask.shape
    else:
        shape = (int(np.ceil(kp[:, 1].max())) + 1, int(np.ceil(kp[:, 0].max())) + 1)
    ok = seen(kp, vis, shape, min_visibility)
    if mask is not None and mask.any():
        rows = np.flatnonzero(mask.any(axis=1))
        height = int(rows[-1] - rows[0] + 1)
    elif ok.any():
        height = int(np.ceil(kp[ok, 1].max() - kp[ok, 1].min())) + 1
    else:
        height = 0
    missing = {part: [LANDMARK_NAMES[i] for i in idx if not ok[i]] for part, idx in PARTS.items()}
    missing = {k: v for k, v in missing.items() if v}
    edges = []
    if mask is not None and mask.any():
        for name, line in (("top", mask[0]), ("bottom", mask[-1]), ("left", mask[:, 0]), ("right", mask[:, -1])):
            if line.any():
                edges.append(name)
    warnings: list[str] = []
    error = None
    if height < min_height_px:
        error = (f"the person is {height} px tall in the image, expected at least {min_height_px} px "
                 f"(body.min_height_px): crop the photo around the person or use a larger one")
    elif len(missing.get("shoulders", ())) == 2 or len(missing.get("hips", ())) == 2:
        gone = missing.get("shoulders", []) + missing.get("hips", [])
        error = (f"too little of the person is visible to fit a body: {', '.join(gone)} not seen (outside the "
                 f"image or visibility < {min_visibility}); expected at least one shoulder and one hip")
    else:
        for part, names in missing.items():
            warnings.append(f"{', '.join(names)} not seen (outside the image or visibility < {min_visibility}): "
                            f"the fit places the {part} by its prior")
        if edges:
            warnings.append(f"the person is cut off by the frame (the mask touches the {', '.join(edges)} edge"
                            f"{'s' if len(edges) > 1 else ''}): the reconstruction ends there")
    return Framing(height_px=height, missing=missing, edges=edges, warnings=warnings, error=error)
