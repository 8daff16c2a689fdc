"""Stage ``body`` (issue 16): pass-through of a given body, person detection, its bad-input
paths (no person, several people, cut off, tiny), the optional mediapipe extra, the files it
writes, and the normals stage reading the body stage's output.

The detector is faked where the stage's own logic is under test; a real mediapipe detection
on a render of a bundled person runs when mediapipe is importable.
"""
from __future__ import annotations

import re
import shlex
import sys
import tomllib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh

from pipeline.camera import Camera
from pipeline.errors import InputError
from pipeline.io import read_exr_channel, read_json, read_mask, read_ply, read_png, write_json, write_mask, write_ply, \
    write_png
from pipeline.stage import Inputs, Sample, load_stages
from stages.body import detect as D
from stages.body import stage as B
from stages.common.render import Renderer, shade

ROOT = Path(__file__).resolve().parents[1]
PERSON = ROOT / "data" / "synthetic" / "meshes" / "p02_trousers.ply"


# --------------------------------------------------------------------------- fixtures
def plain_photo(path: Path, size: int = 256, person: Path = PERSON) -> tuple[np.ndarray, np.ndarray]:
    """Render a bundled person from the front and save it as a plain RGB PNG (no alpha, no mask).

    Returns the image (H, W, 3) uint8 and the true silhouette (H, W) bool.
    """
    from stages.prepare.stage import load_scan

    V, F, C = load_scan(person)
    cam = Camera.look_from_front(size, size, V.min(0), V.max(0), up="z", front="-y", margin=0.05)
    r = Renderer(V, F, C).render(cam)
    img = shade(r)
    img[~r.mask] = (235, 235, 230)   # a light backdrop, as a photo has
    write_png(path, img)
    return img, r.mask


def _prep_folder(folder: Path, image: np.ndarray, mask: np.ndarray | None = None, body: bool = False,
                 mask_record: str | None = None) -> Path:
    """A prepare artifact of an image sample: image.png, camera.json, [mask.png], [body.ply], sample.json."""
    folder.mkdir(parents=True, exist_ok=True)
    H, W = image.shape[:2]
    write_png(folder / "image.png", image)
    write_json(folder / "camera.json", Camera(width=W, height=H, pixel_size=2.0 / H).to_json())
    if mask is not None:
        write_mask(folder / "mask.png", mask)
    if body:
        m = trimesh.creation.icosphere(subdivisions=2, radius=0.4)
        write_ply(folder / "body.ply", np.asarray(m.vertices), np.asarray(m.faces))
    write_json(folder / "sample.json", {"mask": mask_record or ("given" if mask is not None else "none")})
    return folder


def _run_body(prep: Path, out: Path, params=None) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    B.run(Inputs(Sample("images:t", "s", files={"image": str(prep / "image.png")}), {"prepare": prep}),
          params or B.BodyParams(), out)
    return out


def _standing(H: int = 200, W: int = 120, top: int = 20, bottom: int = 180) -> np.ndarray:
    """(33, 2) landmarks of a person standing in [top, bottom] rows, centred."""
    cu = W / 2
    h = bottom - top
    kp = np.zeros((33, 2))
    kp[:, 0] = cu
    kp[:11, 1] = top + 0.06 * h                      # face
    for i, (du, fv) in {11: (-15, 0.2), 12: (15, 0.2), 13: (-20, 0.35), 14: (20, 0.35), 15: (-22, 0.5),
                        16: (22, 0.5), 23: (-9, 0.52), 24: (9, 0.52), 25: (-9, 0.75), 26: (9, 0.75),
                        27: (-9, 0.95), 28: (9, 0.95)}.items():
        kp[i] = (cu + du, top + fv * h)
    for a, b in ((17, 15), (19, 15), (21, 15), (18, 16), (20, 16), (22, 16), (29, 27), (31, 27), (30, 28),
                 (32, 28)):
        kp[a] = kp[b]
    return kp


def _person_mask(H: int = 200, W: int = 120, top: int = 20, bottom: int = 180) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[top:bottom + 1, W // 2 - 25:W // 2 + 25] = True
    return m


class _FakeFit:
    """Stands in for stages.body.fit.fit_body: a box over the mask's bounding box, and records its call."""

    def __init__(self):
        self.calls = []

    def __call__(self, keypoints, visibility, mask, camera, world=None, params=None, source="", skin=None):
        self.calls.append(dict(keypoints=keypoints, visibility=visibility, mask=mask, world=world, skin=skin))
        rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
        s = camera.pixel_size
        x0, x1 = (cols[0] - (camera.width - 1) / 2) * s, (cols[-1] - (camera.width - 1) / 2) * s
        y1, y0 = -(rows[0] - (camera.height - 1) / 2) * s, -(rows[-1] - (camera.height - 1) / 2) * s
        box = trimesh.creation.box(bounds=[[x0, y0, -0.1], [x1, y1, 0.1]])
        return SimpleNamespace(V=np.asarray(box.vertices), F=np.asarray(box.faces, np.int64),
                               joints=np.zeros((19, 3)), info={"fake": True, "loss": 0.0, "warnings": ["fake fit"]})


def _fake_detector(monkeypatch, det):
    monkeypatch.setattr(B, "detect_person", lambda image, min_confidence=0.5: det)
    fake = _FakeFit()
    monkeypatch.setattr(B, "fit_body", fake)
    return fake


def _detection(kp, H=200, W=120, prob=None, vis=None):
    return D.Detection(keypoints=kp, visibility=np.full(33, 0.99) if vis is None else vis,
                       world=np.zeros((33, 3)), probability=prob)


# --------------------------------------------------------------------------- registry
def test_body_stage_sits_between_prepare_and_normals():
    stages = load_stages()
    names = list(stages)
    assert names.index("prepare") < names.index("body") < names.index("normals")
    assert stages["body"].after == ("prepare",)
    assert "body" in stages["normals"].after


# --------------------------------------------------------------------------- pass-through
def test_given_body_is_passed_through(tmp_path, monkeypatch):
    img = np.full((64, 48, 3), 100, np.uint8)
    prep = _prep_folder(tmp_path / "prep", img, mask=np.ones((64, 48), bool), body=True)

    def boom(*a, **k):
        raise AssertionError("a given body must not be detected or fitted")

    monkeypatch.setattr(B, "detect_person", boom)
    out = _run_body(prep, tmp_path / "out")
    assert (out / "body.ply").read_bytes() == (prep / "body.ply").read_bytes()
    assert read_json(out / "body.json")["source"] == "given"
    assert not (out / "mask.png").exists() and not (out / "keypoints.json").exists()
    ov = read_png(out / "overlay.png")      # a photo with its body: the body drawn over it
    assert ov.shape == img.shape and (ov[32, 24] != img[32, 24]).any() and (ov[3, 3] == img[3, 3]).all()


def test_given_body_without_a_mask_gets_the_detectors_mask(tmp_path, monkeypatch):
    """ICON's crop (no alpha) with its _smpl.obj: the body is theirs, the mask the detector's."""
    H, W = 200, 120
    prob = _person_mask(H, W).astype(np.float32)
    fake = _fake_detector(monkeypatch, _detection(_standing(H, W), prob=prob))
    prep = _prep_folder(tmp_path / "prep", np.full((H, W, 3), 100, np.uint8), body=True)
    out = _run_body(prep, tmp_path / "out")
    info = read_json(out / "body.json")
    assert info["source"] == "given" and info["mask"] == "detected" and not fake.calls
    assert np.array_equal(read_mask(out / "mask.png"), _person_mask(H, W))
    assert (out / "body.ply").read_bytes() == (prep / "body.ply").read_bytes()
    assert (out / "overlay.png").is_file()
    monkeypatch.setitem(sys.modules, "mediapipe", None)      # no detector: the error says what to give
    monkeypatch.setattr(B, "detect_person", D.detect_person)
    with pytest.raises(InputError, match="came with a body but no mask") as e:
        _run_body(prep, tmp_path / "out2")
    assert "make body-extra" in str(e.value)


def test_missing_none_goes_on_without_a_body(tmp_path, monkeypatch):
    """body.missing=none: the no-prior ablation; a masked sample is not detected at all, a plain
    photo gets the detector's mask and still no body."""
    H, W = 200, 120
    params = B.BodyParams(missing="none")
    prep = _prep_folder(tmp_path / "prep", np.full((H, W, 3), 100, np.uint8), mask=_person_mask(H, W))
    monkeypatch.setattr(B, "detect_person", lambda *a, **k: pytest.fail("a given mask needs no detection"))
    out = _run_body(prep, tmp_path / "out", params)
    assert read_json(out / "body.json")["source"] == "none" and not (out / "body.ply").exists()
    fake = _fake_detector(monkeypatch, _detection(_standing(H, W), prob=_person_mask(H, W).astype(np.float32)))
    prep2 = _prep_folder(tmp_path / "prep2", np.full((H, W, 3), 100, np.uint8))
    out2 = _run_body(prep2, tmp_path / "out2", params)
    assert read_json(out2 / "body.json")["source"] == "none" and not (out2 / "body.ply").exists()
    assert np.array_equal(read_mask(out2 / "mask.png"), _person_mask(H, W)) and not fake.calls
    with pytest.raises(ValueError, match="body.missing"):
        B.BodyParams(missing="maybe")


# --------------------------------------------------------------------------- mediapipe missing
def test_without_mediapipe_a_plain_photo_names_the_install_command(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "mediapipe", None)     # `import mediapipe` raises ImportError
    with pytest.raises(D.DetectorMissing, match="make body-extra"):
        D.import_mediapipe()
    prep = _prep_folder(tmp_path / "prep", np.full((64, 48, 3), 100, np.uint8))
    with pytest.raises(InputError, match=re.escape(D.INSTALL_COMMAND)) as e:
        _run_body(prep, tmp_path / "out")
    assert "image.png" in str(e.value) and "--no-deps mediapipe==0.10.21" in str(e.value)


def test_without_mediapipe_a_masked_sample_goes_on_without_a_body(tmp_path, monkeypatch):
    from stages.normals.stage import NormalsParams
    from stages.normals.stage import run as run_normals

    monkeypatch.setitem(sys.modules, "mediapipe", None)
    prep = _prep_folder(tmp_path / "prep", np.full((64, 48, 3), 100, np.uint8), mask=np.ones((64, 48), bool))
    out = _run_body(prep, tmp_path / "out")
    info = read_json(out / "body.json")
    assert info["source"] == "none" and info["install"] == "make body-extra"
    assert not (out / "body.ply").exists()
    (tmp_path / "n").mkdir()
    with pytest.raises(InputError, match="make body-extra"):   # the network normals say what is missing
        run_normals(Inputs(Sample("t", "s"), {"prepare": prep, "body": out}), NormalsParams(resolution=32),
                    tmp_path / "n")


def test_the_install_command_is_the_makefile_target_and_the_extra():
    make = (ROOT / "Makefile").read_text()
    target = re.search(r"^body-extra:.*\n((?:\t.*\n)+)", make, re.M)
    assert target, "Makefile has no body-extra target"
    def pkgs(text):
        return sorted(shlex.split(text.split("--no-deps", 1)[1].splitlines()[0]))

    assert pkgs(target.group(1)) == pkgs(D.PIP_COMMAND)
    extra = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]["body"]
    want = [p for p in pkgs(D.PIP_COMMAND) if not p.startswith("mediapipe")]
    assert sorted(extra) == want   # the extra holds all but mediapipe itself (its metadata pins numpy<2)


# --------------------------------------------------------------------------- bad input (faked detector)
def test_no_person_is_a_clear_error(tmp_path, monkeypatch):
    _fake_detector(monkeypatch, None)
    prep = _prep_folder(tmp_path / "prep", np.full((200, 120, 3), 90, np.uint8))
    with pytest.raises(InputError, match="no person found") as e:
        _run_body(prep, tmp_path / "out")
    assert "image.png" in str(e.value)


def test_tiny_person_error_names_the_size_and_the_minimum(tmp_path, monkeypatch):
    kp = _standing(top=90, bottom=130)
    prob = _person_mask(top=90, bottom=130).astype(np.float32)
    _fake_detector(monkeypatch, _detection(kp, prob=prob))
    prep = _prep_folder(tmp_path / "prep", np.full((200, 120, 3), 90, np.uint8))
    with pytest.raises(InputError, match=r"41 px tall in the image, expected at least 64 px"):
        _run_body(prep, tmp_path / "out")


def test_torso_out_of_the_frame_is_an_error(tmp_path, monkeypatch):
    kp = _standing()
    vis = np.full(33, 0.99)
    vis[[23, 24]] = 0.1                       # both hips unseen
    _fake_detector(monkeypatch, _detection(kp, prob=_person_mask().astype(np.float32), vis=vis))
    prep = _prep_folder(tmp_path / "prep", np.full((200, 120, 3), 90, np.uint8))
    with pytest.raises(InputError, match="too little of the person is visible.*left_hip, right_hip"):
        _run_body(prep, tmp_path / "out")


def test_cut_off_person_warns_and_still_fits(tmp_path, monkeypatch, capsys):
    kp = _standing(bottom=240)                # ankles fall below the 200-row image
    prob = _person_mask(bottom=199).astype(np.float32)
    fake = _fake_detector(monkeypatch, _detection(kp, prob=prob))
    prep = _prep_folder(tmp_path / "prep", np.full((200, 120, 3), 90, np.uint8))
    out = _run_body(prep, tmp_path / "out")
    info = read_json(out / "body.json")
    text = " ".join(info["warnings"])
    assert "left_ankle, right_ankle not seen" in text and "cut off by the frame" in text and "bottom edge" in text
    assert "warning: " in capsys.readouterr().out
    assert len(fake.calls) == 1 and info["source"] == "fitted"


def test_several_people_keep_the_one_with_the_landmarks(tmp_path, monkeypatch):
    kp = _standing(W=240)                       # the person in the middle
    prob = np.zeros((200, 240), np.float32)
    prob[20:181, 95:146] = 0.9                  # our person
    prob[10:200, 0:60] = 0.9                    # a larger second person at the left
    prob[5:7, 200:202] = 0.9                    # a speck
    fake = _fake_detector(monkeypatch, _detection(kp, W=240, prob=prob))
    prep = _prep_folder(tmp_path / "prep", np.full((200, 240, 3), 90, np.uint8))
    out = _run_body(prep, tmp_path / "out")
    m = read_mask(out / "mask.png")
    assert m[100, 120] and not m[100, 30] and not m[5, 200]
    assert np.array_equal(fake.calls[0]["mask"], m)
    text = " ".join(read_json(out / "body.json")["warnings"])
    assert "2 separate regions (several people?)" in text and f"dropped {60 * 190 + 4} px" in text


def _blob_detector(image, min_confidence=0.5):
    """A fake pose model: the first connected white (255) region of the image is 'the person'."""
    import cv2

    white = (image == 255).all(axis=2)
    n, labels = cv2.connectedComponents(white.astype(np.uint8))
    if n < 2:
        return None
    person = labels == 1
    rows, cols = np.flatnonzero(person.any(1)), np.flatnonzero(person.any(0))
    kp = _standing(H=image.shape[0], W=2 * int(cols.mean()), top=rows[0], bottom=rows[-1])
    return _detection(kp, prob=person.astype(np.float32))


def test_several_people_fit_the_largest_and_say_so(tmp_path, monkeypatch):
    img = np.full((200, 300, 3), 90, np.uint8)
    img[60:181, 30:70] = 255                     # a smaller person at the left
    img[20:181, 180:240] = 255                   # the larger one
    fake = _FakeFit()
    monkeypatch.setattr(B, "detect_person", _blob_detector)
    monkeypatch.setattr(B, "fit_body", fake)
    found = D.detect_people(img, detector=_blob_detector)
    assert sorted(int(c.mask.sum()) for _, c in found) == [121 * 40, 161 * 60]   # both, one per pass
    prep = _prep_folder(tmp_path / "prep", img)
    out = _run_body(prep, tmp_path / "out")
    m = read_mask(out / "mask.png")
    assert m[100, 200] and not m[100, 50] and np.array_equal(fake.calls[0]["mask"], m)
    assert f"2 people found (mask areas {161 * 60}, {121 * 40} px): fitted the largest" in \
        " ".join(read_json(out / "body.json")["warnings"])


def test_paint_out_fills_the_grown_mask_with_the_background():
    img = np.full((20, 20, 3), 10, np.uint8)
    img[5:10, 5:10] = 250
    m = (img == 250).all(axis=2)
    out, grown = D.paint_out(img, m, pad_px=1)
    assert grown.sum() == 7 * 7 and (out[grown] == 10).all() and (out[~grown] == img[~grown]).all()


def test_a_given_mask_wins_over_the_detector(tmp_path, monkeypatch):
    kp = _standing()
    given = _person_mask()
    given[:, :50] = False                       # differs from the detector's mask
    fake = _fake_detector(monkeypatch, _detection(kp, prob=np.ones((200, 120), np.float32)))
    prep = _prep_folder(tmp_path / "prep", np.full((200, 120, 3), 90, np.uint8), mask=given)
    out = _run_body(prep, tmp_path / "out")
    assert np.array_equal(fake.calls[0]["mask"], given)
    assert not (out / "mask.png").exists() and read_json(out / "body.json")["mask"] == "given"


def test_fitted_sample_writes_keypoints_overlay_mask_and_body(tmp_path, monkeypatch):
    kp = _standing()
    img = np.full((200, 120, 3), 90, np.uint8)
    _fake_detector(monkeypatch, _detection(kp, prob=_person_mask().astype(np.float32)))
    prep = _prep_folder(tmp_path / "prep", img)
    out = _run_body(prep, tmp_path / "out")
    k = read_json(out / "keypoints.json")
    assert [p["name"] for p in k["landmarks"]] == list(D.LANDMARK_NAMES) and k["image_size"] == [120, 200]
    assert np.allclose([[p["u"], p["v"]] for p in k["landmarks"]], kp, atol=1e-3)
    ov = read_png(out / "overlay.png")
    assert ov.shape == (200, 120, 3) and (ov != img).any(axis=2).sum() > 1000   # the body is drawn over the photo
    assert (ov[5, 5] == img[5, 5]).all()                                         # and nothing far from it
    assert np.array_equal(read_mask(out / "mask.png"), _person_mask())
    b = read_ply(out / "body.ply")
    info = read_json(out / "body.json")
    assert len(b.F) == 12 and info["body_mask_iou"] > 0.9
    assert info["warnings"] == ["body fit: fake fit"] and info["fit"]["fake"] is True


def test_the_fit_gets_the_skin_of_the_face_colour(tmp_path, monkeypatch):
    """The stage hands fit_body the mask's pixels of the face's colour, and body.json says what it found."""
    kp = _standing()
    img = np.full((200, 120, 3), 90, np.uint8)          # a grey garment over the whole person
    img[20:40, 45:75] = (200, 150, 120)                 # the face (its landmarks at row 29.6)
    img[150:181, 35:45] = (100, 75, 60)                 # a bare leg in the shade
    fake = _fake_detector(monkeypatch, _detection(kp, prob=_person_mask().astype(np.float32)))
    out = _run_body(_prep_folder(tmp_path / "prep", img), tmp_path / "out")
    skin = fake.calls[0]["skin"]
    want = np.zeros((200, 120), bool)
    want[20:40, 45:75] = want[150:181, 35:45] = True
    assert skin.shape == (200, 120) and np.array_equal(skin, want)
    info = read_json(out / "body.json")["skin"]
    assert info["reference"] == pytest.approx([200 / 470, 150 / 470], abs=1e-3) and info["fraction"] > 0


def test_the_fit_in_the_camera_frame_is_written_in_the_cameras_world(tmp_path, monkeypatch):
    kp = _standing()
    fake = _fake_detector(monkeypatch, _detection(kp, prob=_person_mask().astype(np.float32)))
    prep = _prep_folder(tmp_path / "prep", np.full((200, 120, 3), 90, np.uint8))
    cam = Camera.look_from_front(120, 200, np.array([-0.5, -0.3, 0.0]), np.array([0.5, 0.3, 1.8]), up="z",
                                 front="-y")            # a mesh sample's camera: world = anny's frame
    write_json(prep / "camera.json", cam.to_json())
    out = _run_body(prep, tmp_path / "out")
    V_cam = fake(kp, None, _person_mask(), cam).V      # what the fit gave, in the camera frame
    assert np.allclose(read_ply(out / "body.ply").V, cam.to_world(V_cam), atol=1e-5)
    assert read_json(out / "body.json")["body_mask_iou"] > 0.9   # and it projects onto the person


# --------------------------------------------------------------------------- pure kernels
def test_person_mask_prefers_landmarks_over_size():
    prob = np.zeros((50, 80), np.float32)
    prob[10:40, 5:15] = 0.8                      # small, holds the landmarks
    prob[5:45, 40:75] = 0.8                      # large
    kp = np.tile([[10.0, 25.0]], (33, 1))
    c = D.person_mask(prob, kp, np.ones(33, bool))
    assert c.mask[25, 10] and not c.mask[25, 50] and c.regions == 2 and c.dropped_px == 40 * 35
    c = D.person_mask(prob, kp, np.zeros(33, bool))         # no landmark seen: the largest
    assert c.mask[25, 50] and not c.mask[25, 10]
    assert not D.person_mask(prob * 0.5, kp, np.ones(33, bool)).mask.any()   # below the threshold


def test_framing_rules():
    kp, m = _standing(), _person_mask()
    ok = D.framing(kp, np.full(33, 0.9), m)
    assert ok.error is None and ok.warnings == [] and ok.height_px == 161 and ok.edges == []
    vis = np.full(33, 0.9)
    vis[[25, 26, 27, 28]] = 0.2
    f = D.framing(kp, vis, m)
    assert f.error is None and set(f.missing) == {"knees", "ankles"}
    vis[[11, 12]] = 0.2
    assert "left_shoulder, right_shoulder" in D.framing(kp, vis, m).error
    vis = np.full(33, 0.9)
    vis[11] = 0.2                                # one shoulder is enough
    assert D.framing(kp, vis, m).error is None
    assert "expected at least 200 px" in D.framing(kp, np.full(33, 0.9), m, min_height_px=200).error


def test_overlay_leaves_the_photo_outside_the_drawing():
    img = np.random.default_rng(0).integers(0, 255, (100, 80, 3), dtype=np.uint8)
    body = np.zeros((100, 80), bool)
    body[30:60, 30:50] = True
    ov = B.draw_overlay(img, body, body, None, np.full((33, 2), 40.0), np.ones(33, bool))
    assert ov.shape == img.shape and ov.dtype == np.uint8
    assert (ov[:20] == img[:20]).all() and (ov[45, 35] != img[45, 35]).any()


def test_detection_validates_shapes():
    with pytest.raises(ValueError, match=r"keypoints must be \(33, 2\)"):
        D.Detection(keypoints=np.zeros((17, 2)), visibility=np.zeros(33))


def test_params_validate():
    with pytest.raises(ValueError, match="body.min_height_px"):
        B.BodyParams(min_height_px=0)
    with pytest.raises(ValueError, match="body.mask_threshold"):
        B.BodyParams(mask_threshold=1.5)


# --------------------------------------------------------------------------- normals reads the body stage
def test_normals_reads_the_body_stages_body(tmp_path):
    from stages.normals.stage import NormalsParams
    from stages.normals.stage import run as run_normals

    # prepare: a large sphere as the "scan", no body; the body stage: a smaller one
    prep = tmp_path / "prep"
    prep.mkdir()
    big = trimesh.creation.icosphere(subdivisions=3, radius=0.8)
    write_ply(prep / "gt.ply", np.asarray(big.vertices), np.asarray(big.faces))
    write_json(prep / "camera.json", Camera(width=48, height=48, pixel_size=2.0 / 48).to_json())
    write_mask(prep / "mask.png", np.ones((48, 48), bool))
    write_png(prep / "image.png", np.zeros((48, 48, 3), np.uint8))
    body = tmp_path / "body"
    body.mkdir()
    small = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
    write_ply(body / "body.ply", np.asarray(small.vertices), np.asarray(small.faces))
    out = tmp_path / "n"
    out.mkdir()
    run_normals(Inputs(Sample("t", "s"), {"prepare": prep, "body": body}),
                NormalsParams(source="render", resolution=48), out)
    z = read_exr_channel(out / "prior_front.exr", "Z")
    assert np.nanmax(z) == pytest.approx(0.4, abs=0.02)      # the body stage's sphere, not the scan
    assert np.isfinite(z).sum() < 0.3 * 48 * 48


def test_normals_uses_the_body_stages_mask(tmp_path):
    from stages.normals.stage import sample_mask_path

    (tmp_path / "prep").mkdir()
    (tmp_path / "body").mkdir()
    assert sample_mask_path(tmp_path / "prep", tmp_path / "body") == tmp_path / "prep" / "mask.png"
    write_mask(tmp_path / "body" / "mask.png", np.ones((4, 4), bool))
    assert sample_mask_path(tmp_path / "prep", tmp_path / "body") == tmp_path / "body" / "mask.png"


# --------------------------------------------------------------------------- real mediapipe
def test_plain_photo_fixture_has_no_alpha(tmp_path):
    img, sil = plain_photo(tmp_path / "me.png", size=64)
    got = read_png(tmp_path / "me.png")
    assert got.shape == (64, 64, 3) and np.array_equal(got, img) and 0.1 < sil.mean() < 0.5


def test_mediapipe_finds_the_rendered_person(tmp_path):
    pytest.importorskip("mediapipe")
    img, sil = plain_photo(tmp_path / "p.png", size=256)
    det = D.detect_person(img)
    assert det is not None
    ok = D.seen(det.keypoints, det.visibility, sil.shape, 0.5)
    import cv2

    near = cv2.dilate(sil.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0   # within 3 px of the silhouette
    uv = np.round(det.keypoints[ok]).astype(int)
    inside = near[np.clip(uv[:, 1], 0, 255), np.clip(uv[:, 0], 0, 255)]
    assert ok.sum() >= 25 and inside.mean() >= 0.9
    m = D.person_mask(det.probability, det.keypoints, ok).mask
    assert (m & sil).sum() / (m | sil).sum() > 0.85
    # world landmarks in mediapipe's axes (y down), metres: the head 0.3 m or more above the hips
    assert det.world[23:25, 1].mean() - det.world[0, 1] > 0.3
    # and nothing in an empty picture
    assert D.detect_person(np.full((128, 128, 3), 200, np.uint8)) is None


def test_mediapipe_finds_both_of_two_people(tmp_path):
    pytest.importorskip("mediapipe")
    a, sa = plain_photo(tmp_path / "a.png", size=256)
    b, sb = plain_photo(tmp_path / "b.png", size=256, person=PERSON.with_name("p05_walk_skirt.ply"))
    img, z = np.concatenate([a, b], axis=1), np.zeros_like(sa)
    found = D.detect_people(img)
    assert len(found) == 2
    sils = [np.concatenate([sa, z], axis=1), np.concatenate([z, sb], axis=1)]
    for _, c in found:   # each pass found one of them, whole
        assert max((c.mask & s).sum() / (c.mask | s).sum() for s in sils) > 0.85
    assert D.detect_people(a) and len(D.detect_people(a)) == 1


# --------------------------------------------------------------------------- the report
def test_report_of_photos_shows_the_overlay_the_body_warnings_and_the_failures(tmp_path):
    from stages.evaluate.report import build_report

    entries = []
    for name in ("me", "you"):
        d = {k: tmp_path / name / k for k in ("prepare", "body", "normals", "complete", "evaluate")}
        for p in d.values():
            p.mkdir(parents=True)
        write_png(d["prepare"] / "image.png", np.full((16, 8, 3), 120, np.uint8))
        write_png(d["body"] / "overlay.png", np.full((16, 8, 3), 60, np.uint8))
        write_json(d["body"] / "body.json", {"source": "fitted", "warnings": [f"{name}: ankles not seen"]})
        write_png(d["normals"] / "preview.png", np.full((16, 20, 3), 200, np.uint8))
        box = trimesh.creation.box(extents=(0.5, 1.5, 0.3))
        (d["complete"] / "ours").mkdir()
        write_ply(d["complete"] / "ours" / "complete.ply", np.asarray(box.vertices), np.asarray(box.faces))
        write_json(d["evaluate"] / "metrics.json", {"sample": name, "ground_truth": False, "variants": {},
                                                     "warnings": []})
        entries.append({"sample": name, "dirs": d})
    entries.append({"sample": "empty", "dirs": {}, "error": "body: /x/empty.png: no person found"})
    out = tmp_path / "report"
    text = build_report("images:photos", entries, out)
    page = (out / "index.html").read_text()
    for name in ("me", "you"):
        for f in ("image.png", "overlay.png", "normals.png"):
            assert (out / "samples" / name / f).is_file() and f"samples/{name}/{f}" in page
        assert f"{name}: ankles not seen" in page
    assert page.index("image.png") < page.index("overlay.png") < page.index("normals.png") < page.index("/mesh-")
    assert "no person found" in page and "no person found" in (out / "summary.md").read_text()
    assert "failed: empty: body: /x/empty.png: no person found" in text


# --------------------------------------------------------------------------- one command for a photo
@pytest.mark.slow
def test_a_folder_of_plain_photos_reconstructs_with_one_command(tmp_path):
    """images:DIR with a plain photo and an empty one: the photo reconstructs (mask, body, network
    normals, the rest), the empty one fails with its message, and the report shows both."""
    import os
    import subprocess

    pytest.importorskip("mediapipe")
    pytest.importorskip("stages.body.fit")
    photos = tmp_path / "photos"
    photos.mkdir()
    plain_photo(photos / "person.png", size=192)
    write_png(photos / "empty.jpg", np.full((192, 192, 3), 200, np.uint8))
    env = {k: v for k, v in os.environ.items() if k != "SPECTRAL_STAGES"}
    env.update(SPECTRAL_CACHE=str(tmp_path / "cache"), SPECTRAL_REPORTS=str(tmp_path / "reports"))
    # small and short: this test checks the chain, bench/body.py the fit's quality
    quick = ["--set", "normals.resolution=192", "--set", "complete.variants=ours", "--set", "evaluate.variants=ours",
             "--set", "complete.preview=false", "--set", "evaluate.pictures=false", "--set", "body.iters_global=20",
             "--set", "body.iters_pose=30", "--set", "body.iters_shape=0"]
    r = subprocess.run([sys.executable, "-m", "pipeline", "run", f"images:{photos}", *quick], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 1, r.stdout + r.stderr            # the empty photo failed, the other went on
    assert "no person found" in r.stderr or "no person found" in r.stdout
    cache = tmp_path / "cache"
    arts = {f"{p.parent.parent.name}/{p.name}": str(p) for p in cache.glob("body/*/*")}
    arts.update({"complete/ours/complete.ply": str(p) for p in cache.glob("complete/*/ours/complete.ply")})
    for a in ("body/body.ply", "body/mask.png", "body/overlay.png", "body/keypoints.json", "complete/ours/complete.ply"):
        assert a in arts, f"{a} missing: {sorted(arts)}"
    assert read_json(arts["body/body.json"])["source"] == "fitted"
    m = read_ply(arts["complete/ours/complete.ply"])
    assert trimesh.Trimesh(m.V, m.F, process=False).is_watertight
    (report,) = (tmp_path / "reports").iterdir()
    page = (report / "index.html").read_text()
    assert "samples/person/overlay.png" in page and "samples/person/image.png" in page and "/mesh-" in page
    assert "no person found" in page


def test_mediapipe_on_a_photo_cut_at_the_thighs_names_the_missing_parts(tmp_path):
    pytest.importorskip("mediapipe")
    img, _ = plain_photo(tmp_path / "p.png", size=256)
    top = np.ascontiguousarray(img[:150])                 # the legs below mid-thigh are out of the frame
    (det, choice), = D.detect_people(top)
    f = D.framing(det.keypoints, det.visibility, choice.mask)
    assert f.error is None and f.edges == ["bottom"]
    assert set(f.missing) == {"knees", "ankles"} and any("cut off by the frame" in w for w in f.warnings)
