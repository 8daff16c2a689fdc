"""The landmark calibration: mediapipe's 33 landmarks moved onto the body model's own convention.

mediapipe's BlazePose landmarks and the compact model's regressor (anny's COCO keypoints) do not
mark the same points: BlazePose's hips sit higher and wider than anny's, its eyes are the eye
centres where the model's rows are picks near the eyeballs, and so on. These offsets are
systematic, so they are learnt once on generated people (:mod:`data.body_calibration`, which
never sees the 8 bundled benchmark people) and shipped as ``weights/landmark_calibration.json``.

Model, per landmark ``j``::

    e1_j = unit(P[b_j] - P[a_j])        the direction of a neighbouring bone (FRAMES), from the
                                        detected landmarks themselves
    e2_j = e1_j turned 90 degrees, signed towards the person's own left (so a mirrored or
           turned-round person gets the mirrored offset)
    corrected_j = detected_j + h * (o1_j e1_j + o2_j e2_j)

with ``h`` the person's height in pixels (the mask's row span). ``o`` is the median over the
training people of the residual (true - detected) in that frame; ``sigma_j`` is the robust
spread (1.4826 MAD, in units of h, of the distance left after the correction) and
``trust_j = clip((s_ref / sigma_j)^2, trust_min, 1)`` (inverse variance relative to the
reference spread ``s_ref``, the median of the joints' spreads) weighs the landmark in the fit.

World landmarks: the world term of the fit is its only depth cue (the 2D keypoints fix the
rest), so for each bone of :data:`stages.body.fit.WORLD_BONES` the file carries ``world_trust``,
the share of the true bone directions' depth component that mediapipe's explains on the training
people: ``corr(mediapipe z, true z)^2`` (0 for a negative correlation). On the generated people
that is ~0.2-0.5 for the arms and ~0-0.1 for the legs, hips and torso: mediapipe's leg depth
is close to noise (a walking stride's sign among it), and a depth it does not know is better
left to the pose prior (legs straight down) than fitted to it.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import InputError

from .model import BLAZEPOSE

CALIBRATION = Path(__file__).resolve().parent / "weights" / "landmark_calibration.json"

_FACE = ("mid_shoulder", "nose")
_TORSO = ("mid_hip", "mid_shoulder")
# landmark -> (a, b): its local frame's first axis is unit(P[b] - P[a])
FRAMES = {
    **{n: _FACE for n in BLAZEPOSE[:11]},
    "left_shoulder": _TORSO, "right_shoulder": _TORSO, "left_hip": _TORSO, "right_hip": _TORSO,
    "left_elbow": ("left_shoulder", "left_elbow"), "right_elbow": ("right_shoulder", "right_elbow"),
    **{f"left_{n}": ("left_elbow", "left_wrist") for n in ("wrist", "pinky", "index", "thumb")},
    **{f"right_{n}": ("right_elbow", "right_wrist") for n in ("wrist", "pinky", "index", "thumb")},
    "left_knee": ("left_hip", "left_knee"), "right_knee": ("right_hip", "right_knee"),
    **{f"left_{n}": ("left_knee", "left_ankle") for n in ("ankle", "heel", "foot_index")},
    **{f"right_{n}": ("right_knee", "right_ankle") for n in ("ankle", "heel", "foot_index")},
}
_IDX = {n: i for i, n in enumerate(BLAZEPOSE)}


def _points(kp: np.ndarray) -> dict:
    """Named 2D points of (..., 33, 2) landmarks, plus the shoulders' and hips' midpoints."""
    P = {n: kp[..., i, :] for n, i in _IDX.items()}
    P["mid_shoulder"] = 0.5 * (P["left_shoulder"] + P["right_shoulder"])
    P["mid_hip"] = 0.5 * (P["left_hip"] + P["right_hip"])
    return P


def local_frames(kp: np.ndarray) -> np.ndarray:
    """Each landmark's local 2D frame (see the module docstring).

    Parameters
    ----------
    kp : (..., 33, 2) float, pixel (u right, v down)

    Returns
    -------
    (..., 33, 2, 2) float: ``[..., j, 0]`` is e1_j, ``[..., j, 1]`` is e2_j (unit vectors); a
    degenerate bone (zero length) gives e1 = image up (0, -1).
    """
    kp = np.asarray(kp, np.float64)
    P = _points(kp)
    left = P["left_shoulder"] - P["right_shoulder"] + P["left_hip"] - P["right_hip"]   # towards the body's left
    out = np.zeros(kp.shape[:-1] + (2, 2))
    for j, n in enumerate(BLAZEPOSE):
        a, b = FRAMES[n]
        d = P[b] - P[a]
        ln = np.linalg.norm(d, axis=-1, keepdims=True)
        e1 = np.where(ln > 1e-9, d / np.maximum(ln, 1e-9), np.array([0.0, -1.0]))
        e2 = np.stack([-e1[..., 1], e1[..., 0]], -1)
        sign = np.where((e2 * left).sum(-1, keepdims=True) < 0, -1.0, 1.0)
        out[..., j, 0, :], out[..., j, 1, :] = e1, sign * e2
    return out


@dataclass(frozen=True)
class Calibration:
    """Learnt landmark corrections (see the module docstring).

    offset : (33, 2) float   (o1, o2) per landmark in units of the person's height
    sigma : (33,) float      spread of the corrected landmark, units of the height
    trust : (33,) float      weight of the landmark in the fit, in [trust_min, 1]
    world_trust : (len(WORLD_BONES),) float   weight of each world bone direction, in [trust_min, 1]
    info : dict              provenance and held-out scores (JSON)
    """

    offset: np.ndarray
    sigma: np.ndarray
    trust: np.ndarray
    world_trust: np.ndarray
    info: dict

    def apply(self, kp: np.ndarray, height_px: float) -> np.ndarray:
        """(33, 2) detected pixel landmarks -> (33, 2) corrected ones for a person ``height_px`` tall."""
        E = local_frames(kp)
        return np.asarray(kp, np.float64) + height_px * np.einsum("jc,jcd->jd", self.offset, E)


def residual_in_frames(kp: np.ndarray, truth: np.ndarray, height_px: np.ndarray) -> np.ndarray:
    """(N, 33, 2) residuals ``truth - kp`` in each landmark's local frame, in units of the height.

    kp, truth : (N, 33, 2) pixels;  height_px : (N,)
    """
    E = local_frames(kp)
    r = (np.asarray(truth, np.float64) - kp) / np.asarray(height_px, np.float64)[:, None, None]
    return np.einsum("njd,njcd->njc", r, E)


def learn(kp: np.ndarray, truth: np.ndarray, height_px: np.ndarray, world_z: np.ndarray | None = None,
          true_z: np.ndarray | None = None, trust_min: float = 0.05) -> Calibration:
    """Learn the offsets, spreads and trusts from N detected people (a pure kernel).

    Parameters
    ----------
    kp, truth : (N, 33, 2) detected and true pixel landmarks (rows with NaN are left out)
    height_px : (N,) the people's heights in pixels
    world_z, true_z : (N, len(WORLD_BONES)) or None
        Depth components (camera z) of mediapipe's and of the true unit bone directions.
    trust_min : float
        Floor of the trust: 0.05 keeps even the worst landmark as a weak hint (it is still the
        only one saying where, e.g., a hand is).

    Returns
    -------
    Calibration (``info`` holds n and the spreads before the correction)
    """
    from .fit import WORLD_BONES

    kp, truth, height_px = np.asarray(kp, float), np.asarray(truth, float), np.asarray(height_px, float)
    if kp.ndim != 3 or kp.shape[1:] != (33, 2) or truth.shape != kp.shape or height_px.shape != kp.shape[:1]:
        raise ValueError(f"expected kp and truth (N, 33, 2) and height_px (N,), got {kp.shape}, {truth.shape}, "
                         f"{height_px.shape}")
    ok = np.all(np.isfinite(kp), axis=(1, 2)) & np.all(np.isfinite(truth), axis=(1, 2)) & (height_px > 0)
    if ok.sum() < 3:
        raise ValueError(f"expected at least 3 usable people to learn from, got {int(ok.sum())}")
    kp, truth, height_px = kp[ok], truth[ok], height_px[ok]
    r = residual_in_frames(kp, truth, height_px)                     # (N, 33, 2)
    offset = np.median(r, axis=0)
    before = 1.4826 * np.median(np.linalg.norm(r, axis=-1), axis=0)
    left = np.linalg.norm(r - offset, axis=-1)                       # (N, 33)
    sigma = np.maximum(1.4826 * np.median(left, axis=0), 1e-6)
    s_ref = float(np.median(sigma[[_IDX[n] for n in ("left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
                                                    "left_wrist", "right_wrist", "left_hip", "right_hip",
                                                    "left_knee", "right_knee", "left_ankle", "right_ankle")]]))
    trust = np.clip((s_ref / sigma) ** 2, trust_min, 1.0)
    wt = np.ones(len(WORLD_BONES))
    if world_z is not None and true_z is not None:
        wz, tz = np.asarray(world_z, float)[ok], np.asarray(true_z, float)[ok]
        if wz.shape != (len(kp), len(WORLD_BONES)) or tz.shape != wz.shape:
            raise ValueError(f"expected world_z and true_z ({len(kp)}, {len(WORLD_BONES)}), got {wz.shape}, {tz.shape}")
        a, b = wz - wz.mean(0), tz - tz.mean(0)
        corr = (a * b).sum(0) / np.maximum(np.sqrt((a * a).sum(0) * (b * b).sum(0)), 1e-12)
        wt = np.where(corr > 0, corr, 0.0) ** 2
    info = {"people": int(len(kp)), "s_ref": s_ref, "spread_before": before.round(5).tolist()}
    return Calibration(offset=offset, sigma=sigma, trust=trust, world_trust=wt, info=info)


def save(cal: Calibration, path: str | Path) -> None:
    """Write ``cal`` as JSON (to a temporary name, then renamed)."""
    path = Path(path)
    doc = {"landmarks": list(BLAZEPOSE),
           "offset": np.round(cal.offset, 6).tolist(), "sigma": np.round(cal.sigma, 6).tolist(),
           "trust": np.round(cal.trust, 4).tolist(), "world_trust": np.round(cal.world_trust, 4).tolist(),
           "info": cal.info}
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    tmp.replace(path)


def load(path: str | Path = CALIBRATION) -> Calibration:
    """Read a calibration file.

    Raises
    ------
    InputError
        Unreadable file, other landmark names or arrays of the wrong shape.
    """
    from .fit import WORLD_BONES

    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(path, f"cannot read the landmark calibration ({exc})") from None
    if not isinstance(doc, dict) or doc.get("landmarks") != list(BLAZEPOSE):
        raise InputError(path, "expected the 33 BlazePose landmark names under 'landmarks'")
    try:
        arr = {k: np.asarray(doc[k], np.float64) for k in ("offset", "sigma", "trust", "world_trust")}
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(path, f"the calibration lacks or garbles an array ({exc})") from None
    want = {"offset": (33, 2), "sigma": (33,), "trust": (33,), "world_trust": (len(WORLD_BONES),)}
    for k, shape in want.items():
        if arr[k].shape != shape or not np.all(np.isfinite(arr[k])):
            raise InputError(path, f"{k!r} must be finite with shape {shape}, got {arr[k].shape}")
    return Calibration(info=doc.get("info", {}), **arr)
