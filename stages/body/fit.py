"""Fit the compact body model (:mod:`stages.body.model`) to one image's keypoints and mask.

Unknowns (torch leaves, fitted with Adam in three stages)::

    global  root rotation (axis-angle; it includes the turn anny frame -> camera frame),
            log scale, translation (x, y; z too for a perspective camera)
    pose    + the 18 other bones' local rotations (axis-angle)
    shape   + the K shape coefficients

Terms (every length is measured in units of the person's height in pixels, so the weights do
not depend on the resolution)::

    keypoints   visibility-weighted pseudo-Huber of the 2D reprojection residuals, against
                mediapipe's landmarks moved onto the model's convention by the landmark
                calibration (:mod:`stages.body.calibration`, learnt on generated people) and
                weighted by its per-landmark trusts
    world       (off by default) 1 - cos between the model's bone directions and mediapipe's world landmarks
                (hip-centred metres, y down, z away from the camera) when given
    inside      pseudo-Huber of the distance outside the mask (an exact distance transform,
                sampled at the projected vertices with bilinear grid_sample): the body stays
                inside the clothed silhouette
    coverage    truncated squared distance from the mask's outline pixels to the nearest
                projected vertex, weighted low: it pulls the body's outline onto the tight parts
                (arms, legs in trousers) while the outline of loose clothing, farther than the
                truncation, pulls nothing (off by default)
    skin        the same on the mask's outline pixels that are bare skin (:mod:`stages.body.skin`,
                given as ``skin``): there the person's outline is the body's own, so the feet,
                forearms and head are pulled onto it; the feet's outline (short when the toes
                point at the camera, long when a heel is raised behind) shows a little of a
                stride's depth that the keypoints miss (held out: the fitted stride grew from a
                tenth to a quarter of the true one). No face seen (no skin colour): no term
    depth       the limbs' bone directions stay in the image plane (weak): the foreshortening
                of noisy 2D landmarks otherwise invents depth
    upright     the body's up axis does not lean towards or away from the camera (a front
                view cannot see that lean; the world landmarks' depth is unreliable)
    pose prior  small rotations (stronger on the spine, neck, clavicles, hands and feet),
                knees bend one way about their hinge, elbows bend less than ~150 degrees and
                do not twist about the forearm
    shape prior sum of squared unit-variance shape coefficients

Depth: an orthographic camera sees no depth, so the fitted body is placed with the middle of
its z range at z = 0 of the camera frame (for the pipeline's cameras: the centre of the box
that ``look_from_front`` framed, or the image plane of an ``images:`` sample). A perspective
camera fits the depth of the translation with the scale fixed at 1 (camera units = metres).
"""
from __future__ import annotations

import time
from functools import lru_cache
from dataclasses import asdict, dataclass

import numpy as np

from pipeline.camera import Camera
from pipeline.errors import InputError

from .calibration import Calibration
from .calibration import load as load_calibration
from .model import BLAZEPOSE, BONES, BodyModel, TorchBody, load_model, pose, rodrigues, rotation_matrix

# The turn that takes anny's frame (Z up, facing -Y) to a camera frame with the person facing the
# viewer (y up, z towards the viewer): a rotation of -90 degrees about x.
ANNY_TO_CAMERA = np.array([-np.pi / 2, 0.0, 0.0])

# Per-landmark trust on top of mediapipe's visibility: the face corners and finger tips are vertex
# picks on the model (approximate), so they count less than the joints.
_LOW = {"left_eye_inner": 0.2, "left_eye_outer": 0.2, "right_eye_inner": 0.2, "right_eye_outer": 0.2,
        "mouth_left": 0.2, "mouth_right": 0.2, "left_eye": 0.4, "right_eye": 0.4, "left_ear": 0.4,
        "right_ear": 0.4, "nose": 0.5, "left_pinky": 0.3, "right_pinky": 0.3, "left_index": 0.3,
        "right_index": 0.3, "left_thumb": 0.3, "right_thumb": 0.3}
KP_TRUST = np.array([_LOW.get(n, 1.0) for n in BLAZEPOSE])

# Bones (pairs of landmarks) whose 3D direction the world term compares.
WORLD_BONES = [("left_shoulder", "left_elbow"), ("left_elbow", "left_wrist"), ("right_shoulder", "right_elbow"),
               ("right_elbow", "right_wrist"), ("left_hip", "left_knee"), ("left_knee", "left_ankle"),
               ("right_hip", "right_knee"), ("right_knee", "right_ankle"), ("left_ankle", "left_foot_index"),
               ("right_ankle", "right_foot_index"), ("right_shoulder", "left_shoulder"), ("right_hip", "left_hip"),
               ("left_hip", "left_shoulder"), ("right_hip", "right_shoulder")]

# Rotation prior weight per bone: the torso chain, clavicles, hands and feet move little in
# everyday poses; limbs move freely.
_PRIOR = {"root": 0.0, "spine": 2.0, "chest": 2.0, "neck": 1.0, "head": 0.5, "clavicle.L": 4.0, "clavicle.R": 4.0,
          "hand.L": 1.0, "hand.R": 1.0, "foot.L": 1.0, "foot.R": 1.0}
POSE_PRIOR = np.array([_PRIOR.get(b, 0.1) for b in BONES])


@dataclass(frozen=True)
class BodyFitParams:
    """The ``body:`` section of params.yaml (the fit's knobs; all plain scalars)."""

    iters_global: int = 60        # root, scale, translation: converges in ~50 steps from the init
    iters_pose: int = 140         # + bone rotations: the bulk of the fit
    iters_shape: int = 80         # + shape: refines once the pose is right
    lr: float = 0.03              # Adam step on radians / log-scale / unit shape coefficients
    w_keypoints: float = 1.0
    w_world: float = 0.0          # 3D bone directions from mediapipe's world landmarks: off, since on
                                  # 54 held-out generated people their depth misled more than it told
                                  # (joint 5.7 cm off vs 6.4 at 0.5 with the calibration's trusts)
    w_inside: float = 1.0
    w_coverage: float = 0.0       # off: it pulls the body out into loose clothing (front IoU 0.93 -> 0.90
                                  # with exact keypoints on the 8 renders; +0.01 with mediapipe's)
    w_pose_prior: float = 0.05
    w_joint_limits: float = 5.0
    w_shape_prior: float = 0.02   # ~N(0, 1) coefficients; weak so the silhouette can move them
    w_depth: float = 0.05         # limbs' depth (camera z of the 8 limb bones' directions) pulled to 0:
                                  # weak, so a clear foreshortening still bends a limb (0.1: worse)
    w_upright: float = 1.0        # lean towards / away from the camera: invisible in a front view
    robust_sigma: float = 0.01    # pseudo-Huber scale, fraction of the person's height (~1.7 cm)
    w_skin: float = 0.1           # coverage of the skin's part of the outline (fit_body's skin=): on 60
                                  # held-out generated people joint 6.21 -> 5.56 cm, front IoU 0.836 ->
                                  # 0.863 (0.05: 5.72, 0.15: 5.75 cm)
    coverage_trunc: float = 0.03  # mask pixels farther than this from the body pull nothing
    min_visibility: float = 0.3   # landmarks below this are ignored (mediapipe guesses them)
    silhouette_vertices: int = 1500   # vertex subsample of the silhouette terms (speed)
    coverage_pixels: int = 800        # mask pixel subsample of the coverage term
    calibrate: float = 1.0            # fraction of the learnt landmark offsets applied (0: raw
                                      # mediapipe landmarks with the hand-set trusts KP_TRUST); 1
                                      # because the offsets are medians over ~200 generated people
    leg_starts: float = 0.0           # hip swing (radians) of two extra stride starts (the start of
                                      # lowest loss is kept); off: the starts end in the same basin
                                      # or one no better (p02 / p05 walking; at 0.35 on 54 held-out
                                      # generated people joint 5.68 cm against 5.69), at 3x the time

    def __post_init__(self) -> None:
        for k in ("iters_global", "iters_pose", "iters_shape", "silhouette_vertices", "coverage_pixels"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"body.{k} must be a non-negative integer, got {v!r}")
        for k, v in asdict(self).items():
            if isinstance(v, float) and not (np.isfinite(v) and v >= 0):
                raise ValueError(f"body.{k} must be a finite number >= 0, got {v!r}")
        if self.lr <= 0 or self.robust_sigma <= 0 or self.coverage_trunc <= 0:
            raise ValueError("body.lr, body.robust_sigma and body.coverage_trunc must be > 0")


@dataclass(frozen=True)
class BodyFit:
    """The fitted body (see :func:`fit_body`).

    V : (n, 3) float64 posed vertices in the camera frame;  F : (m, 3) int64
    joints : (33, 3) float64 the model's BlazePose landmarks (NaN where it has no counterpart)
    info : dict (JSON-serialisable) iterations, seconds, losses, reprojection error, IoU, phenotype, warnings
    """

    V: np.ndarray
    F: np.ndarray
    joints: np.ndarray
    info: dict


# --------------------------------------------------------------------------- validation
def _validate(keypoints, visibility, mask, camera, world, source) -> tuple:
    kp = np.asarray(keypoints, np.float64)
    if kp.shape != (33, 2):
        raise InputError(source, f"keypoints must be (33, 2) pixel coordinates (BlazePose), got {kp.shape}")
    vis = np.asarray(visibility, np.float64)
    if vis.shape != (33,):
        raise InputError(source, f"visibility must be (33,), got {vis.shape}")
    if not np.all(np.isfinite(vis)) or vis.min() < 0 or vis.max() > 1:
        raise InputError(source, "visibility must be finite values in [0, 1]")
    m = np.asarray(mask)
    if m.shape != (camera.height, camera.width):
        raise InputError(source, f"mask must be ({camera.height}, {camera.width}) like the camera, got {m.shape}")
    m = m.astype(bool)
    if not m.any():
        raise InputError(source, "the person mask is empty: nothing to fit")
    bad = ~np.all(np.isfinite(kp), axis=1)
    vis = np.where(bad, 0.0, vis)
    kp = np.where(bad[:, None], 0.0, kp)
    if world is not None:
        world = np.asarray(world, np.float64)
        if world.shape != (33, 3):
            raise InputError(source, f"world landmarks must be (33, 3) metres, got {world.shape}")
        if not np.all(np.isfinite(world)):
            world = None
    return kp, vis, m, world


# --------------------------------------------------------------------------- camera
def _projector(camera: Camera):
    """A torch function (B, N, 3) camera-frame points -> (B, N, 2) pixel (u, v)."""
    import torch

    W, H = camera.width, camera.height
    if camera.projection == "orthographic":
        s, (cx, cy) = camera.pixel_size, camera.center

        def project(P):
            return torch.stack([(P[..., 0] - cx) / s + (W - 1) / 2, -(P[..., 1] - cy) / s + (H - 1) / 2], -1)
    else:
        K = camera.Kmat

        def project(P):
            d = (-P[..., 2]).clamp_min(1e-6)
            return torch.stack([K[0, 2] + K[0, 0] * P[..., 0] / d, K[1, 2] - K[1, 1] * P[..., 1] / d], -1)
    return project


def _unproject_xy(camera: Camera, uv: np.ndarray, depth: float) -> np.ndarray:
    """(2,) pixel -> (3,) camera point (orthographic: at z = depth; perspective: at distance depth)."""
    u, v = uv
    if camera.projection == "orthographic":
        s, (cx, cy) = camera.pixel_size, camera.center
        return np.array([cx + (u - (camera.width - 1) / 2) * s, cy - (v - (camera.height - 1) / 2) * s, depth])
    K = camera.Kmat
    return np.array([depth * (u - K[0, 2]) / K[0, 0], -depth * (v - K[1, 2]) / K[1, 1], -depth])


def _silhouette_iou(V: np.ndarray, F: np.ndarray, camera: Camera, mask: np.ndarray) -> float:
    """IoU of the silhouette of camera-frame vertices ``V`` with ``mask`` (the camera's own frame)."""
    import dataclasses

    from stages.common.render import Renderer

    own = dataclasses.replace(camera, world_to_camera=tuple(map(tuple, np.eye(4).tolist())))
    sil = Renderer(V, F).render(own).mask
    return float((sil & mask).sum() / max((sil | mask).sum(), 1))


# --------------------------------------------------------------------------- fit
def _pseudo_huber(r, sigma):
    return sigma * sigma * ((1 + (r / sigma) ** 2).sqrt() - 1)


def fit_body(keypoints: np.ndarray, visibility: np.ndarray, mask: np.ndarray, camera: Camera,
             world: np.ndarray | None = None, params: BodyFitParams | None = None, *,
             model: BodyModel | None = None, source: str = "keypoints", seed: int = 0,
             calibration: Calibration | None = None, skin: np.ndarray | None = None) -> BodyFit:
    """Fit shape, pose, scale and placement of the body model to one view.

    Parameters
    ----------
    keypoints : (33, 2) float
        BlazePose landmarks in pixels (x right, y down: mediapipe's image landmarks * (W, H)).
    visibility : (33,) float in [0, 1]
        Landmarks below ``params.min_visibility`` (or non-finite) are ignored.
    mask : (H, W) bool
        The clothed person's mask on the camera's pixel grid.
    camera : Camera
        The sample's camera; the result is in its frame and units.
    world : (33, 3) float or None
        mediapipe's world landmarks (metres, hip-centred, y down); adds the 3D bone-direction term.
    params : BodyFitParams or None (defaults)
    model : BodyModel or None
        The compact model (default: the committed one).
    source : str
        What to name in an InputError (the keypoints file of the sample).
    seed : int
        Seed of the coverage term's pixel subsample (the fit is otherwise deterministic).
    calibration : Calibration or None
        The landmark calibration (default: the committed one, when ``params.calibrate > 0``):
        the keypoints are moved by ``params.calibrate`` times its offsets, and its trusts weigh
        the keypoints and the world bones.
    skin : (H, W) bool or None
        The person's bare-skin pixels (:func:`stages.body.skin.skin_mask`); the skin term
        (``params.w_skin``) pulls the body onto their part of the mask's outline. None: no
        skin term.

    Returns
    -------
    BodyFit
        Vertices, faces, the 33 landmarks in the camera frame and an ``info`` record.

    Raises
    ------
    InputError
        Wrong shapes, an empty mask, or fewer than 4 usable landmarks.
    """
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)      # tiny tensors: one thread is faster, and ~4x faster on a loaded machine
    try:
        return _fit(keypoints, visibility, mask, camera, world, params, model, source, seed, calibration, skin)
    finally:
        torch.set_num_threads(threads)


def _fit(keypoints, visibility, mask, camera, world, params, model, source, seed, calibration, skin) -> BodyFit:
    import torch
    from scipy.ndimage import distance_transform_edt

    t0 = time.perf_counter()
    params = params or BodyFitParams()
    kp, vis, mask, world = _validate(keypoints, visibility, mask, camera, world, source)
    if skin is not None:
        skin = np.asarray(skin)
        if skin.shape != mask.shape:
            raise InputError(source, f"skin must be {mask.shape} like the mask, got {skin.shape}")
        skin = skin.astype(bool) & mask
    model = model or load_model()
    use = (vis >= params.min_visibility) & model.kp_valid
    if use.sum() < 4:
        raise InputError(source, f"only {int(use.sum())} landmarks are visible enough "
                                 f"(>= {params.min_visibility}), expected at least 4 to fit a body")
    warnings: list[str] = []
    ortho = camera.projection == "orthographic"
    rows = np.flatnonzero(mask.any(1))
    h_px = float(rows[-1] - rows[0] + 1)                         # the person's height in pixels
    n = len(model.template)
    step = max(n // max(params.silhouette_vertices, 1), 1)
    sil_idx = np.arange(0, n, step)
    body = TorchBody(model, sil_idx)
    sil_rows = torch.as_tensor(np.searchsorted(body.index, sil_idx))
    dt = torch.float32
    project = _projector(camera)

    # ---- targets
    trust, world_trust = KP_TRUST, np.ones(len(WORLD_BONES))
    if params.calibrate > 0:
        calibration = calibration or _default_calibration()
        kp = np.where(use[:, None], kp + params.calibrate * (calibration.apply(kp, h_px) - kp), kp)
        trust, world_trust = calibration.trust, calibration.world_trust
    kp_t = torch.as_tensor(kp, dtype=dt)
    w_kp = torch.as_tensor(np.where(use, vis * trust, 0.0), dtype=dt)
    # distance outside the mask less one pixel: a vertex on the outline falls up to a pixel
    # beyond the last mask pixel's centre and must not be pushed in (it shrank the body)
    outside = np.maximum(distance_transform_edt(~mask) - 1.0, 0.0) / h_px
    field = torch.as_tensor(outside, dtype=dt)[None, None]
    ys, xs = np.nonzero(mask)
    ring = mask & (distance_transform_edt(mask) <= 1.5)          # the mask's outline pixels
    cy_, cx_ = np.nonzero(ring)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(cx_), size=min(params.coverage_pixels, len(cx_)), replace=False)
    targets = {}                                                 # coverage terms: name -> (weight, pixels)
    if params.w_coverage > 0:
        targets["coverage"] = (params.w_coverage, torch.as_tensor(np.stack([cx_[pick], cy_[pick]], 1), dtype=dt))
    skin_px = 0
    if skin is not None and params.w_skin > 0:
        on = skin[cy_, cx_]                  # the mask's outline where it is bare skin
        skin_px = int(on.sum())
        if skin_px:
            sx, sy = cx_[on], cy_[on]
            pick = rng.choice(skin_px, size=min(params.coverage_pixels, skin_px), replace=False)
            targets["skin"] = (params.w_skin, torch.as_tensor(np.stack([sx[pick], sy[pick]], 1), dtype=dt))
    wpairs = None
    if world is not None:
        wc = world * np.array([1.0, -1.0, -1.0])                  # mediapipe world -> camera axes
        ia = np.array([BLAZEPOSE.index(a) for a, _ in WORLD_BONES])
        ib = np.array([BLAZEPOSE.index(b) for _, b in WORLD_BONES])
        d = wc[ib] - wc[ia]
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
        ww = np.minimum(vis[ia], vis[ib]) * (use[ia] & use[ib]) * world_trust
        wpairs = (torch.as_tensor(ia), torch.as_tensor(ib), torch.as_tensor(d, dtype=dt), torch.as_tensor(ww, dtype=dt))

    # ---- initialisation: rest pose facing the camera, scaled to the keypoints' height
    kp_rest = model.regressor @ model.template
    i = {b: BLAZEPOSE.index(b) for b in ("left_shoulder", "right_shoulder", "left_hip", "right_hip",
                                         "left_ankle", "right_ankle")}
    root_aa = ANNY_TO_CAMERA.copy()
    if use[i["left_shoulder"]] and use[i["right_shoulder"]] and kp[i["left_shoulder"], 0] < kp[i["right_shoulder"], 0]:
        root_aa = (rotation_matrix(np.array([0.0, np.pi, 0.0])) @ rotation_matrix(ANNY_TO_CAMERA))
        root_aa = _matrix_to_aa(root_aa)
        warnings.append("the person seems to face away from the camera (left shoulder on the image's left)")
    sh = 0.5 * (kp_rest[i["left_shoulder"]] + kp_rest[i["right_shoulder"]])
    an = 0.5 * (kp_rest[i["left_ankle"]] + kp_rest[i["right_ankle"]])
    hip_model = 0.5 * (kp_rest[i["left_hip"]] + kp_rest[i["right_hip"]])
    if use[[i["left_shoulder"], i["right_shoulder"], i["left_ankle"], i["right_ankle"]]].all():
        px = abs(0.5 * (kp[i["left_ankle"], 1] + kp[i["right_ankle"], 1])
                 - 0.5 * (kp[i["left_shoulder"], 1] + kp[i["right_shoulder"], 1]))
        model_h = sh[2] - an[2]
    else:
        px, model_h = h_px, float(model.template[:, 2].max() - model.template[:, 2].min())
    hip_uv = (0.5 * (kp[i["left_hip"]] + kp[i["right_hip"]]) if use[[i["left_hip"], i["right_hip"]]].all()
              else np.array([xs.mean(), ys.mean()]))
    R0 = rotation_matrix(root_aa)
    if ortho:
        scale0 = px * camera.pixel_size / model_h
        p = _unproject_xy(camera, hip_uv, 0.0)
        transl0 = p - scale0 * (R0 @ hip_model)
        transl0[2] = 0.0
    else:
        scale0 = 1.0
        depth = camera.Kmat[1, 1] * model_h / max(px, 1.0)
        p = _unproject_xy(camera, hip_uv, depth)
        transl0 = p - R0 @ hip_model

    J, K = model.n_bones, model.n_shape
    starts = _starts(params.leg_starts)
    B = len(starts)
    rot = torch.as_tensor(starts, dtype=dt).clone()
    rot[:, 0] = torch.as_tensor(root_aa, dtype=dt)
    rot.requires_grad_(True)
    log_s = torch.full((B,), float(np.log(scale0)), dtype=dt, requires_grad=ortho)
    # the translation is fitted as an offset in units of the person's height, so one Adam step
    # (~lr) moves the body by a fraction of its size whatever the camera's units
    unit = h_px * camera.pixel_size if ortho else float(model_h) * max(px, 1.0) / max(h_px, 1.0)
    transl_0 = torch.as_tensor(transl0[None], dtype=dt)
    dtransl = torch.zeros(B, 3, dtype=dt, requires_grad=True)
    beta = torch.zeros(B, K, dtype=dt, requires_grad=True)
    tmask = torch.ones(1, 3, dtype=dt) if not ortho else torch.tensor([[1.0, 1.0, 0.0]], dtype=dt)

    # ---- prior constants
    prior_w = torch.as_tensor(POSE_PRIOR, dtype=dt)
    knees = [BONES.index("lowerleg.L"), BONES.index("lowerleg.R")]
    elbows = [BONES.index("lowerarm.L"), BONES.index("lowerarm.R")]
    hands = [BONES.index("hand.L"), BONES.index("hand.R")]
    fore = model.joints[hands] - model.joints[elbows]
    fore_dir = torch.as_tensor(fore / np.linalg.norm(fore, axis=1, keepdims=True), dtype=dt)
    sig = params.robust_sigma
    limb_a = torch.as_tensor([BLAZEPOSE.index(a) for a, _ in WORLD_BONES[:8]])
    limb_b = torch.as_tensor([BLAZEPOSE.index(b) for _, b in WORLD_BONES[:8]])

    cache = {"step": 0}

    def losses(stage: str) -> dict:
        """Each term as a (B,) tensor: one value per start (the starts do not interact)."""
        R = rot if stage != "global" else torch.cat([rot[:, :1], rot[:, 1:].detach()], 1)
        transl = transl_0 + unit * dtransl * tmask
        V, kp3, _ = pose(body, beta if stage == "shape" else beta.detach(), R, transl, log_s.exp())
        uv = project(kp3)
        r = torch.linalg.norm(uv - kp_t, dim=-1) / h_px
        out = {"keypoints": params.w_keypoints * (w_kp * _pseudo_huber(r, sig)).sum(-1) / w_kp.sum() / sig}
        if wpairs is not None and params.w_world > 0:
            ia, ib, d, ww = wpairs
            md = kp3[:, ib] - kp3[:, ia]
            md = md / torch.linalg.norm(md, dim=-1, keepdim=True).clamp_min(1e-9)
            out["world"] = params.w_world * (ww * (1 - (md * d).sum(-1))).sum(-1) / ww.sum().clamp_min(1e-9)
        if stage != "global":
            uvs = project(V[:, sil_rows])
            g = torch.stack([2 * uvs[..., 0] / (camera.width - 1) - 1, 2 * uvs[..., 1] / (camera.height - 1) - 1], -1)
            dist = torch.nn.functional.grid_sample(field.expand(B, -1, -1, -1), g[:, None], mode="bilinear",
                                                   padding_mode="border", align_corners=True)[:, 0, 0]
            out["inside"] = params.w_inside * _pseudo_huber(dist, sig).mean(-1) / sig
            refresh = cache["step"] % 10 == 0 or cache.get("B") != B
            cache["step"], cache["B"] = cache["step"] + 1, B
            for name, (w, px) in targets.items():
                if refresh:                                      # nearest vertex of each outline pixel,
                    with torch.no_grad():                        # refreshed every 10 steps (it moves slowly)
                        cache[name] = torch.cdist(px[None].expand(B, -1, -1), uvs).argmin(-1)
                near = cache[name]
                d2 = ((px[None] - torch.gather(uvs, 1, near[..., None].expand(-1, -1, 2))) ** 2).sum(-1)
                dmin = torch.sqrt(d2 + 1e-6) / h_px                 # eps: no NaN gradient at 0
                c = params.coverage_trunc
                out[name] = w * (dmin.clamp(max=c) ** 2).mean(-1) / (c * c)
            aa = rot
            out["pose_prior"] = params.w_pose_prior * (prior_w * (aa ** 2).sum(-1)).sum(-1)
            if params.w_depth > 0:       # a depth the image shows only as foreshortening, noisily
                md = kp3[:, limb_b] - kp3[:, limb_a]
                dz = md[..., 2] / torch.linalg.norm(md, dim=-1).clamp_min(1e-9)
                out["depth"] = params.w_depth * (dz ** 2).mean(-1)
            if params.w_upright > 0:     # the body's up axis (model +Z) should not tilt in camera z
                up = rodrigues(aa[:, 0])[:, :, 2]
                out["upright"] = params.w_upright * up[:, 2] ** 2
            kx = aa[:, knees]
            lim = torch.relu(-kx[..., 0]) ** 2 + kx[..., 1] ** 2 + kx[..., 2] ** 2
            ea = aa[:, elbows]
            ang = torch.sqrt((ea ** 2).sum(-1) + 1e-9)
            lim = lim.sum(-1) + (torch.relu(ang - 2.6) ** 2).sum(-1) + (((ea * fore_dir).sum(-1)) ** 2).sum(-1)
            out["joint_limits"] = params.w_joint_limits * lim
        if stage == "shape":
            out["shape_prior"] = params.w_shape_prior * (beta ** 2).sum(-1)
        return out

    history = {}
    start_loss = None

    def keep_best():
        """Keep the start of lowest total loss (the pose stage's terms): rebinds the leaves."""
        nonlocal rot, log_s, dtransl, beta, B, start_loss
        with torch.no_grad():
            tot = sum(losses("pose").values())
        k = int(torch.argmin(tot))
        start_loss = [round(float(x), 6) for x in tot]
        rot, log_s, dtransl, beta = (x.detach()[k:k + 1].clone().requires_grad_(x.requires_grad)
                                     for x in (rot, log_s, dtransl, beta))
        B = 1
        return k

    best = 0
    for stage, iters in (("global", params.iters_global), ("pose", params.iters_pose),
                         ("shape", params.iters_shape)):
        if iters == 0:
            continue
        if stage == "shape" and B > 1:
            best = keep_best()
        leaves = [rot, log_s, dtransl] + ([beta] if stage == "shape" else [])
        opt = torch.optim.Adam([x for x in leaves if x.requires_grad], lr=params.lr)
        for _ in range(iters):
            opt.zero_grad()
            terms = losses(stage)
            total = sum(terms.values())
            total.sum().backward()
            opt.step()
        history[stage] = {k: round(float(v.detach()[0]), 6) for k, v in terms.items()} if B == 1 else \
            {k: [round(float(x), 6) for x in v.detach()] for k, v in terms.items()}
    if B > 1:
        best = keep_best()

    # ---- the full body at the solution
    with torch.no_grad():
        full = TorchBody(model, None, dtype=torch.float64)
        V, kp3, _ = pose(full, beta.double(), rot.double(), (transl_0 + unit * dtransl * tmask).double(), log_s.exp().double())
        uv = project(kp3[0]).numpy()
    V = V[0].numpy()
    kp3 = kp3[0].numpy()
    if ortho:
        shift = 0.5 * (V[:, 2].min() + V[:, 2].max())
        V[:, 2] -= shift
        kp3[:, 2] -= shift
    kp3[~model.kp_valid] = np.nan
    err = np.linalg.norm(uv - kp, axis=1)
    reproj = float((err * use).sum() / use.sum())
    iou = _silhouette_iou(V, model.faces, camera, mask)
    if reproj > 0.05 * h_px:
        warnings.append(f"mean keypoint reprojection error {reproj:.1f} px is over 5 % of the person's height")
    b = beta.detach().numpy()[0].astype(np.float64)
    info = {"iterations": {"global": params.iters_global, "pose": params.iters_pose, "shape": params.iters_shape},
            "seconds": round(time.perf_counter() - t0, 3),
            "losses": history.get("shape") or history.get("pose") or history.get("global") or {},
            "losses_per_stage": history,
            "keypoint_reprojection_px": round(reproj, 3), "keypoints_used": int(use.sum()),
            "silhouette_iou": round(iou, 4), "scale": float(np.exp(log_s.item())),
            "shape_coefficients": [round(float(x), 4) for x in b], "phenotype": model.phenotype(b),
            "world_landmarks": world is not None, "skin_outline_pixels": skin_px, "starts": len(starts),
            "start_kept": best,
            "start_losses": start_loss, "person_height_px": h_px,
            "depth": "body z range centred on z = 0 (orthographic: no depth cue)" if ortho else "fitted",
            "warnings": warnings}
    return BodyFit(V=V, F=model.faces.copy(), joints=kp3, info=info)


@lru_cache(maxsize=1)
def _default_calibration() -> Calibration:
    """The committed landmark calibration, read once per process."""
    return load_calibration()


def _starts(swing: float) -> np.ndarray:
    """(S, J, 3) initial bone rotations (axis-angle, the root's row is set by the caller).

    Start 0 is the rest pose; with ``swing > 0`` two more swing the legs in opposite directions
    about the hips' x axis (model frame: -x rotation moves the foot forward, to -Y), one start
    per stride, because an orthographic front view shows the two the same way.
    """
    S = 1 if swing <= 0 else 3
    out = np.zeros((S, len(BONES), 3))
    if S == 3:
        L, R = BONES.index("upperleg.L"), BONES.index("upperleg.R")
        out[1, L, 0], out[1, R, 0] = -swing, swing       # left leg forward
        out[2, L, 0], out[2, R, 0] = swing, -swing       # right leg forward
    return out


def _matrix_to_aa(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (3,) axis-angle (numpy; handles angles near pi)."""
    c = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    th = np.arccos(c)
    if th < 1e-8:
        return np.zeros(3)
    if np.pi - th < 1e-4:
        w, V = np.linalg.eigh((R + R.T) / 2)
        return V[:, np.argmax(w)] * th
    k = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * np.sin(th))
    return k * th
