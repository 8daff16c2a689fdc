"""The compact body model (stages.body.model) and the fit (stages.body.fit): no anny, no mediapipe."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.camera import Camera
from pipeline.errors import InputError
from stages.body.fit import ANNY_TO_CAMERA, BodyFitParams, fit_body
from stages.body.model import BLAZEPOSE, BONES, TorchBody, load_model, pose, pose_reference, rotation_matrix

torch = pytest.importorskip("torch")

# the keypoints here are the model's own (nothing to calibrate) and the views bend a leg in depth
# (the depth prior would hold it back: its own test turns it on)
FAST = BodyFitParams(iters_global=40, iters_pose=80, iters_shape=30, silhouette_vertices=600,
                     calibrate=0.0, w_depth=0.0)


@pytest.fixture(scope="module")
def model():
    return load_model()


def _pose(model, beta, bend):
    R = np.tile(np.eye(3), (len(BONES), 1, 1))
    R[0] = rotation_matrix(ANNY_TO_CAMERA)
    for b, aa in bend.items():
        R[BONES.index(b)] = rotation_matrix(np.asarray(aa, float))
    return pose_reference(model, beta, R)


BEND = {"upperarm.L": [0.2, 0.5, 0.0], "lowerarm.L": [-0.4, 0.0, 0.0], "upperleg.R": [-0.35, 0.0, 0.0],
        "lowerleg.R": [0.45, 0.0, 0.0]}


@pytest.fixture(scope="module")
def view(model):
    """A posed compact body seen by an orthographic camera: its keypoints, mask and camera."""
    from stages.common.render import Renderer

    beta = np.zeros(model.n_shape)
    beta[:3] = [0.5, -0.5, 0.3]
    V, kp, _ = _pose(model, beta, BEND)
    cam = Camera.look_from_front(160, 160, V.min(0), V.max(0), up="y", front="z")
    Vc, kpc = cam.to_camera(V), cam.to_camera(kp)
    s = cam.pixel_size
    uv = np.stack([(kpc[:, 0] - cam.center[0]) / s + 79.5, -(kpc[:, 1] - cam.center[1]) / s + 79.5], 1)
    uv[~model.kp_valid] = 0.0
    vis = model.kp_valid.astype(float)
    mask = Renderer(V, model.faces).render(cam).mask     # the renderer takes world points
    return uv, vis, mask, cam, kpc, Vc


# --------------------------------------------------------------------------- model
def test_model_loads_and_is_consistent(model):
    n = len(model.template)
    assert model.weights.shape == (n, len(BONES))
    assert np.allclose(model.weights.sum(1), 1, atol=1e-3)
    assert model.kp_valid.sum() == 33
    assert np.allclose(model.regressor.sum(1), 1, atol=1e-3)


def test_rest_height_is_a_person(model):
    h = model.template[:, 2].max() - model.template[:, 2].min()
    assert 1.4 < h < 1.9                                    # anny's mean over uniform phenotypes
    kp = model.regressor @ model.template
    nose, ankle = kp[BLAZEPOSE.index("nose"), 2], kp[BLAZEPOSE.index("left_ankle"), 2]
    assert nose > kp[BLAZEPOSE.index("left_hip"), 2] > kp[BLAZEPOSE.index("left_knee"), 2] > ankle
    assert kp[BLAZEPOSE.index("left_shoulder"), 0] > 0 > kp[BLAZEPOSE.index("right_shoulder"), 0]   # left at +X


def test_torch_lbs_equals_numpy_reference(model):
    rng = np.random.default_rng(3)
    beta = rng.normal(size=model.n_shape)
    aa = rng.normal(scale=0.4, size=(len(BONES), 3))
    V0, kp0, J0 = pose_reference(model, beta, rotation_matrix(aa), transl=(0.1, -0.2, 0.3), scale=1.3)
    body = TorchBody(model, None, dtype=torch.float64)
    V, kp, J = pose(body, torch.tensor(beta[None]), torch.tensor(aa[None]), torch.tensor([[0.1, -0.2, 0.3]], dtype=torch.float64),
                    torch.tensor([1.3], dtype=torch.float64))
    assert np.abs(V[0].numpy() - V0).max() < 1e-9
    assert np.abs(J[0].numpy() - J0).max() < 1e-9
    ok = model.kp_valid
    assert np.abs(kp[0].numpy()[ok] - kp0[ok]).max() < 1e-9
    sub = TorchBody(model, np.arange(0, len(model.template), 7), dtype=torch.float64)   # subset keeps keypoints
    _, kps, _ = pose(sub, torch.tensor(beta[None]), torch.tensor(aa[None]), torch.tensor([[0.1, -0.2, 0.3]], dtype=torch.float64),
                     torch.tensor([1.3], dtype=torch.float64))
    assert np.abs(kps[0].numpy()[ok] - kp0[ok]).max() < 1e-9


def test_rotation_changes_only_the_subtree(model):
    V0, _, _ = _pose(model, np.zeros(model.n_shape), {})
    V1, _, _ = _pose(model, np.zeros(model.n_shape), {"lowerleg.L": [0.8, 0, 0]})
    moved = np.linalg.norm(V1 - V0, axis=1) > 1e-6
    leg = model.weights[:, [BONES.index("lowerleg.L"), BONES.index("foot.L")]].sum(1) > 0
    assert moved.any() and not (moved & ~leg).any()


def test_bad_model_file(tmp_path):
    with pytest.raises(InputError, match="missing"):
        load_model(tmp_path / "none.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(InputError, match="bad.npz"):
        load_model(bad)
    np.savez(tmp_path / "part.npz", template=np.zeros((3, 3)))
    with pytest.raises(InputError, match="lacks"):
        load_model(tmp_path / "part.npz")


# --------------------------------------------------------------------------- fit
def _aligned_error(A, B):
    """Mean distance after a similarity (Procrustes) alignment of A onto B."""
    a, b = A - A.mean(0), B - B.mean(0)
    U, S, Vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.diag([1, 1, d])
    R = U @ D @ Vt
    s = (S * np.diag(D)).sum() / (a ** 2).sum()
    return np.linalg.norm(s * a @ R - b, axis=1).mean()


def test_fit_recovers_joints(model, view):
    uv, vis, mask, cam, kpc, _ = view
    hip = 0.5 * (kpc[BLAZEPOSE.index("left_hip")] + kpc[BLAZEPOSE.index("right_hip")])
    world = np.where(model.kp_valid[:, None], (kpc - hip) * [1.0, -1.0, -1.0], np.nan)  # mediapipe's axes
    f = fit_body(uv, vis, mask, cam, world=world, params=FAST, model=model)
    ok = model.kp_valid
    height = kpc[:, 1].max() - kpc[:, 1].min()
    err = _aligned_error(f.joints[ok], kpc[ok]) / height
    rest = _pose(model, np.zeros(model.n_shape), {})[1]
    err_rest = _aligned_error(rest[ok], kpc[ok]) / height
    assert err < 0.02 and err < 0.5 * err_rest              # ~3 cm on a 1.6 m person
    assert f.info["keypoint_reprojection_px"] < 3.0
    assert f.V.shape == (len(model.template), 3) and f.F.shape == model.faces.shape
    assert abs(0.5 * (f.V[:, 2].min() + f.V[:, 2].max())) < 1e-9     # depth: centred on z = 0
    assert np.isnan(f.joints[~ok]).all()


def _outside_fraction(V, cam, mask, tol=1.0):
    """Fraction of the vertices projected more than ``tol`` px outside ``mask``."""
    from scipy.ndimage import distance_transform_edt
    s = cam.pixel_size
    u = np.clip(np.round((V[:, 0] - cam.center[0]) / s + (cam.width - 1) / 2).astype(int), 0, cam.width - 1)
    v = np.clip(np.round(-(V[:, 1] - cam.center[1]) / s + (cam.height - 1) / 2).astype(int), 0, cam.height - 1)
    return float((distance_transform_edt(~mask)[v, u] > tol).mean())


def test_inside_term_keeps_body_in_mask(model, view):
    uv, vis, mask, cam, _, Vc = view
    # the mask of a thinner person (eroded by 2 px): the keypoints alone would let the body
    # spill over it; the inside term must pull the vertices in
    from scipy.ndimage import binary_erosion
    thin = binary_erosion(mask, iterations=2)
    with_term = fit_body(uv, vis, thin, cam, params=FAST, model=model)
    without = fit_body(uv, vis, thin, cam, model=model,
                       params=BodyFitParams(**{**FAST.__dict__, "w_inside": 0.0}))
    out_with, out_without = _outside_fraction(with_term.V, cam, thin), _outside_fraction(without.V, cam, thin)
    assert out_with < 0.85 * out_without


def test_bad_inputs(model, view):
    uv, vis, mask, cam, _, _ = view
    with pytest.raises(InputError, match=r"\(33, 2\)"):
        fit_body(uv[:17], vis, mask, cam, model=model, source="kp.json")
    with pytest.raises(InputError, match="visibility"):
        fit_body(uv, vis[:5], mask, cam, model=model)
    with pytest.raises(InputError, match="empty"):
        fit_body(uv, vis, np.zeros_like(mask), cam, model=model)
    with pytest.raises(InputError, match="mask must be"):
        fit_body(uv, vis, mask[:10], cam, model=model)
    with pytest.raises(InputError, match="visible enough"):
        fit_body(uv, np.zeros(33), mask, cam, model=model)
    with pytest.raises(InputError, match="kp.json"):
        fit_body(uv[:, :1], vis, mask, cam, model=model, source="kp.json")
    with pytest.raises(ValueError, match="iters_pose"):
        BodyFitParams(iters_pose=-1)


def test_perspective_fit_finds_depth(model):
    """A pinhole camera: scale fixed at 1, the depth of the body comes from its size in pixels."""
    from stages.common.render import Renderer
    from stages.prepare.stage import perspective_from_front

    V, kp, _ = pose_reference(model, np.zeros(model.n_shape), np.tile(np.eye(3), (len(BONES), 1, 1)))
    cam = perspective_from_front(120, 120, V.min(0), V.max(0), up="z", front="-y")
    kc, K = cam.to_camera(kp), cam.Kmat
    uv = np.stack([K[0, 2] + K[0, 0] * kc[:, 0] / -kc[:, 2], K[1, 2] - K[1, 1] * kc[:, 1] / -kc[:, 2]], 1)
    mask = Renderer(V, model.faces).render(cam).mask
    f = fit_body(uv, np.ones(33), mask, cam, model=model,
                 params=BodyFitParams(iters_global=30, iters_pose=40, iters_shape=10, silhouette_vertices=400,
                                       calibrate=0.0))
    true_z = cam.to_camera(V)[:, 2].mean()
    assert abs(f.V[:, 2].mean() - true_z) < 0.05 * abs(true_z)
    assert f.info["keypoint_reprojection_px"] < 2.0


# --------------------------------------------------------------------------- landmark calibration
def _people(n, rng):
    """n random 2D skeletons: the model's rest landmarks turned, scaled and jittered (pixels)."""
    m = load_model()
    base = (m.regressor @ m.template)[:, [0, 2]] * [1.0, -1.0]          # x right, v down
    out = []
    for _ in range(n):
        a = rng.uniform(-0.4, 0.4)
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        out.append(300 * (base + rng.normal(0, 0.03, base.shape)) @ R.T + rng.uniform(100, 200, 2))
    return np.array(out)


def test_local_frames_are_orthonormal_and_mirror_with_the_person():
    from stages.body.calibration import local_frames

    kp = _people(1, np.random.default_rng(0))[0]
    E = local_frames(kp)
    assert np.allclose(np.linalg.norm(E, axis=-1), 1) and np.allclose((E[:, 0] * E[:, 1]).sum(-1), 0)
    # e2 points to the body's own left: the left shoulder lies on the e2 side of the right one
    ls, rs = kp[BLAZEPOSE.index("left_shoulder")], kp[BLAZEPOSE.index("right_shoulder")]
    assert (E[BLAZEPOSE.index("left_shoulder"), 1] @ (ls - rs)) > 0
    # a mirrored image (u -> -u) of the person mirrors both axes' u components: e1 mirrors, e2 too
    Em = local_frames(kp * [-1.0, 1.0])
    assert np.allclose(Em[..., 0], -E[..., 0]) and np.allclose(Em[..., 1], E[..., 1])


def test_learn_recovers_a_known_offset_and_trusts_the_precise_landmarks_more():
    from stages.body.calibration import learn, local_frames

    rng = np.random.default_rng(1)
    kp = _people(60, rng)
    h = np.full(60, 300.0)
    off = rng.normal(0, 0.02, (33, 2))                                  # units of the height
    noise = np.full(33, 0.002)
    noisy = BLAZEPOSE.index("left_knee")
    noise[noisy] = 0.02
    truth = kp + h[:, None, None] * np.einsum("jc,njcd->njd", off, local_frames(kp)) \
        + rng.normal(0, 1, kp.shape) * (h[:, None, None] * noise[None, :, None])
    cal = learn(kp, truth, h)
    assert np.abs(cal.offset - off).max() < 0.004
    fixed = np.array([cal.apply(k, 300.0) for k in kp])
    assert np.linalg.norm(fixed - truth, axis=-1).mean() < 0.3 * np.linalg.norm(kp - truth, axis=-1).mean()
    assert cal.trust[noisy] < 0.2 and cal.trust[BLAZEPOSE.index("left_ankle")] == 1.0
    with pytest.raises(ValueError, match="at least 3"):
        learn(kp[:2], truth[:2], h[:2])


def test_calibration_file_round_trip_and_errors(tmp_path):
    from stages.body.calibration import CALIBRATION, load, save

    cal = load(CALIBRATION)                                            # the committed file
    assert cal.offset.shape == (33, 2) and np.all((cal.trust > 0) & (cal.trust <= 1))
    # learnt on generated people and scored on held-out ones: the correction helps there
    assert np.mean(cal.info["held_out_px_after"]) < np.mean(cal.info["held_out_px_before"])
    save(cal, tmp_path / "c.json")
    again = load(tmp_path / "c.json")
    assert np.allclose(again.offset, cal.offset, atol=1e-6) and np.allclose(again.trust, cal.trust, atol=1e-4)
    (tmp_path / "bad.json").write_text('{"landmarks": ["nose"]}')
    with pytest.raises(InputError, match="bad.json"):
        load(tmp_path / "bad.json")
    with pytest.raises(InputError, match="cannot read"):
        load(tmp_path / "none.json")


def test_fit_undoes_the_calibrated_offset(model, view):
    """Keypoints displaced by the inverse of the calibration fit as well as the exact ones."""
    from stages.body.calibration import load

    uv, vis, mask, cam, kpc, _ = view
    cal = load()
    h = float(np.ptp(np.nonzero(mask)[0]) + 1)
    det = uv.copy()
    for _ in range(10):                          # det such that cal.apply(det) == uv (fixed point)
        det = uv - (cal.apply(det, h) - det)
    assert np.abs(cal.apply(det, h) - uv).max() < 0.05
    ok = model.kp_valid
    height = kpc[:, 1].max() - kpc[:, 1].min()
    on = fit_body(det, vis, mask, cam, params=BodyFitParams(**{**FAST.__dict__, "calibrate": 1.0}), model=model)
    off = fit_body(det, vis, mask, cam, params=FAST, model=model)
    e_on = _aligned_error(on.joints[ok], kpc[ok]) / height
    e_off = _aligned_error(off.joints[ok], kpc[ok]) / height
    assert e_on < 0.02 and e_on < e_off


def test_leg_starts_keep_the_lowest_loss(model, view):
    from stages.body.fit import _starts

    S = _starts(0.3)
    L, R = BONES.index("upperleg.L"), BONES.index("upperleg.R")
    assert S.shape == (3, len(BONES), 3) and np.allclose(S[1, [L, R], 0], [-0.3, 0.3])
    assert np.allclose(S[2], -S[1]) and not S[0].any() and len(_starts(0.0)) == 1
    uv, vis, mask, cam, _, _ = view
    f = fit_body(uv, vis, mask, cam, params=BodyFitParams(**{**FAST.__dict__, "leg_starts": 0.3}), model=model)
    assert f.info["starts"] == 3 and len(f.info["start_losses"]) == 3
    assert f.info["start_losses"][f.info["start_kept"]] == min(f.info["start_losses"])
    one = fit_body(uv, vis, mask, cam, params=BodyFitParams(**{**FAST.__dict__, "leg_starts": 0.0}), model=model)
    assert one.info["starts"] == 1 and one.info["start_kept"] == 0


def test_depth_prior_keeps_the_limbs_in_the_image_plane(model, view):
    from stages.body.fit import WORLD_BONES

    uv, vis, mask, cam, _, _ = view
    ia = [BLAZEPOSE.index(a) for a, _ in WORLD_BONES[:8]]
    ib = [BLAZEPOSE.index(b) for _, b in WORLD_BONES[:8]]

    def depth(f):
        d = f.joints[ib] - f.joints[ia]
        return np.abs(d[:, 2] / np.linalg.norm(d, axis=1)).mean()

    # the view's right leg swings forward: exact keypoints show it as foreshortening only
    free = fit_body(uv, vis, mask, cam, params=FAST, model=model)
    held = fit_body(uv, vis, mask, cam, params=BodyFitParams(**{**FAST.__dict__, "w_depth": 1.0}), model=model)
    assert depth(held) < 0.7 * depth(free)
    assert held.info["losses"]["depth"] >= 0 and "depth" not in free.info["losses"]


# --------------------------------------------------------------------------- skin
def _skin_reference(image, mask, kp, vis, radius, tolerance, min_brightness, min_visibility):
    """Pixel loop of stages.body.skin.skin_mask (the slow reference)."""
    H, W = mask.shape
    rows = [v for v in range(H) if mask[v].any()]
    h = rows[-1] - rows[0] + 1
    r = max(radius * h, 1.0)
    face = []
    for v in range(H):
        for u in range(W):
            b = float(image[v, u].astype(float).sum())
            if not mask[v, u] or b < min_brightness:
                continue
            if any(vis[j] >= min_visibility and (u - kp[j, 0]) ** 2 + (v - kp[j, 1]) ** 2 <= r * r for j in range(11)):
                face.append(image[v, u, :2].astype(float) / b)
    ref = np.median(np.array(face), axis=0)
    out = np.zeros((H, W), bool)
    for v in range(H):
        for u in range(W):
            b = float(image[v, u].astype(float).sum())
            if mask[v, u] and b >= min_brightness:
                out[v, u] = np.linalg.norm(image[v, u, :2].astype(float) / b - ref) <= tolerance
    return out


def _skin_scene():
    """A 40x30 person: a face and an arm of one skin colour (the arm in shade), a grey garment."""
    H, W = 40, 30
    image = np.zeros((H, W, 3), np.uint8)
    mask = np.zeros((H, W), bool)
    skin = np.zeros((H, W), bool)
    mask[2:38, 8:22] = True
    image[mask] = (90, 90, 95)                        # garment: grey
    skin[2:10, 10:20] = True                          # face
    skin[12:30, 8:10] = True                          # an arm, darker: same chromaticity
    image[2:10, 10:20] = (200, 150, 120)
    image[12:30, 8:10] = (100, 75, 60)
    image[20, 9] = (10, 8, 6)                         # too dark to tell
    skin[20, 9] = False
    kp = np.full((33, 2), 15.0)
    kp[:11] = [[15.0, 5.0]] * 11
    vis = np.ones(33)
    return image, mask, kp, vis, skin


def test_skin_mask_finds_the_face_colour_in_the_shade_and_nothing_else():
    from stages.body.skin import skin_mask

    image, mask, kp, vis, truth = _skin_scene()
    skin, info = skin_mask(image, mask, kp, vis, radius=0.1)          # a 36 px person: a 3.6 px disc
    assert np.array_equal(skin, truth)
    assert info["reference"] == pytest.approx([200 / 470, 150 / 470], abs=1e-3) and info["face_pixels"] >= 20
    ref = _skin_reference(image, mask, kp, vis, 0.1, 0.03, 60.0, 0.5)
    assert np.array_equal(skin, ref)
    # the face's landmarks unseen, or too few face pixels: no reference colour, no skin
    none, info = skin_mask(image, mask, kp, np.where(np.arange(33) < 11, 0.1, 1.0), radius=0.1)
    assert not none.any() and info["reference"] is None
    assert skin_mask(image, mask, kp, vis, radius=0.02)[1]["reference"] is None
    # a skin-coloured pixel outside the mask is never skin
    image[0, 0] = (200, 150, 120)
    assert not skin_mask(image, mask, kp, vis, radius=0.1)[0][0, 0]
    with pytest.raises(ValueError, match="like the mask"):
        skin_mask(image[:10], mask, kp, vis)
    with pytest.raises(ValueError, match=r"\(33, 2\)"):
        skin_mask(image, mask, kp[:5], vis)


def test_skin_mask_matches_the_pixel_loop_on_a_random_scene():
    from stages.body.skin import skin_mask

    rng = np.random.default_rng(5)
    H, W = 24, 20
    image = rng.integers(0, 256, (H, W, 3)).astype(np.uint8)
    image[2:8, 6:14] = rng.normal([180, 130, 100], 6, (6, 8, 3)).clip(0, 255).astype(np.uint8)
    mask = rng.random((H, W)) < 0.8
    mask[2:8, 6:14] = True
    mask[[0, -1]] = False
    kp = np.tile([10.0, 5.0], (33, 1)) + rng.normal(0, 1, (33, 2))
    vis = rng.uniform(0.3, 1.0, 33)
    vis[0] = 1.0
    for radius, tol in ((0.1, 0.03), (0.2, 0.1)):
        skin, _ = skin_mask(image, mask, kp, vis, radius=radius, tolerance=tol)
        assert np.array_equal(skin, _skin_reference(image, mask, kp, vis, radius, tol, 60.0, 0.5))


def test_skin_term_pulls_an_unlocated_foot_onto_its_bare_skin(model):
    """A leg swung out sideways whose knee, ankle and foot landmarks are missing (a garment hides
    them from the detector): only its bare foot's outline in the mask tells where it is.

    Without the skin term the leg stays where the pose prior holds it (hanging down); with it
    the foot's landmarks come near the truth. The inside term is off in both fits, so the pull
    is the skin term's alone, and its truncation is wide enough to reach the displaced foot.
    """
    from stages.common.render import Renderer

    V, kp, _ = _pose(model, np.zeros(model.n_shape), {"upperleg.R": [0.0, 0.4, 0.0]})
    cam = Camera.look_from_front(120, 120, V.min(0), V.max(0), up="y", front="z")
    kpc = cam.to_camera(kp)
    s = cam.pixel_size
    uv = np.stack([(kpc[:, 0] - cam.center[0]) / s + 59.5, -(kpc[:, 1] - cam.center[1]) / s + 59.5], 1)
    uv[~model.kp_valid] = 0.0
    mask = Renderer(V, model.faces).render(cam).mask
    hidden = [BLAZEPOSE.index(n) for n in ("right_knee", "right_ankle", "right_heel", "right_foot_index")]
    vis = model.kp_valid.astype(float)
    vis[hidden] = 0.0
    ankle = uv[BLAZEPOSE.index("right_ankle")]
    skin = mask.copy()                                          # the right foot: below and around its ankle
    yy, xx = np.mgrid[:120, :120]
    skin &= (yy > ankle[1] - 2) & (np.abs(xx - ankle[0]) < 12)
    assert skin.sum() > 10
    base = BodyFitParams(**{**FAST.__dict__, "w_inside": 0.0, "coverage_trunc": 0.25, "w_skin": 0.0})
    on = fit_body(uv, vis, mask, cam, params=BodyFitParams(**{**base.__dict__, "w_skin": 0.1}), model=model,
                  skin=skin)
    off = fit_body(uv, vis, mask, cam, params=base, model=model, skin=skin)

    def foot_px(f):
        P = f.joints[hidden[1:]]
        p = np.stack([(P[:, 0] - cam.center[0]) / s + 59.5, -(P[:, 1] - cam.center[1]) / s + 59.5], 1)
        return np.linalg.norm(p - uv[hidden[1:]], axis=1).mean()

    assert on.info["skin_outline_pixels"] > 0 and "skin" in on.info["losses"] and "skin" not in off.info["losses"]
    assert foot_px(off) > 5.0 and foot_px(on) < 0.5 * foot_px(off)
    with pytest.raises(InputError, match="skin must be"):
        fit_body(uv, vis, mask, cam, params=FAST, model=model, skin=skin[:5])


def test_skin_term_with_several_starts_keeps_one(model, view):
    """The nearest-vertex cache of the coverage terms follows the batch from three starts down to one."""
    uv, vis, mask, cam, _, _ = view
    p = BodyFitParams(**{**FAST.__dict__, "leg_starts": 0.3, "w_skin": 0.1, "w_coverage": 0.05,
                         "iters_pose": 15, "iters_shape": 15})
    f = fit_body(uv, vis, mask, cam, params=p, model=model, skin=mask)
    assert f.info["starts"] == 3 and {"skin", "coverage"} <= set(f.info["losses"])
    assert np.isfinite(f.V).all()
