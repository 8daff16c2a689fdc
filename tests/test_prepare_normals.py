"""Stages ``prepare`` and ``normals`` on tiny meshes and images, and their bad-input errors."""
from __future__ import annotations

import json
import shutil
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import trimesh

from data.adapters import open_dataset
from pipeline.camera import Camera
from pipeline.errors import InputError
from pipeline.io import (read_json, normals_to_png, read_exr, read_exr_channel, read_mask, read_ply, read_png, write_exr,
                         write_json, write_mask, write_ply, write_png)
from pipeline.stage import Inputs, Sample
from stages.common.render import render
from stages.normals.stage import NormalsParams, rescale_camera, resample_normals
from stages.normals.stage import run as run_normals
from stages.prepare.stage import PrepareParams, perspective_from_front
from stages.prepare.stage import run as run_prepare


def _prepare(sample, out, **kw):
    out.mkdir(parents=True, exist_ok=True)
    run_prepare(Inputs(sample, {}), PrepareParams(**kw), out)
    return out


def _normals(prep, out, **kw):
    out.mkdir(parents=True, exist_ok=True)
    run_normals(Inputs(Sample("t", "s"), {"prepare": prep}), NormalsParams(**kw), out)
    return out


def _person(folder, name="p", colors=None, body=True):
    """A 'person': a tall capsule standing along +Z (anny frame), with a smaller body inside."""
    m = trimesh.creation.capsule(height=1.2, radius=0.3, count=[24, 24])
    m.apply_translation([0, 0, 0.9])
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    write_ply(folder / f"{name}.ply", V, F, colors=colors(V) if colors else None)
    if body:
        write_ply(folder / f"{name}_body.ply", (V - [0, 0, 0.9]) * 0.8 + [0, 0, 0.9], F)
    return V, F


@pytest.fixture(scope="module")
def mesh_prep(tmp_path_factory):
    root = tmp_path_factory.mktemp("meshes")
    V, F = _person(root)
    (s,) = open_dataset(f"meshes:{root}").samples()
    return s, _prepare(s, root / "prep", resolution=96), V, F


# --------------------------------------------------------------------------- prepare, meshes
def test_prepare_mesh_artifacts(mesh_prep):
    s, out, V, F = mesh_prep
    for name in ("image.png", "mask.png", "camera.json", "gt.ply", "body.ply"):
        assert (out / name).is_file(), name
    cam = Camera.load(out / "camera.json")
    assert (cam.width, cam.height, cam.projection) == (96, 96, "orthographic")
    gt = read_ply(out / "gt.ply")
    assert np.allclose(gt.V, V, atol=1e-6) and np.array_equal(gt.F, F)
    mask = read_mask(out / "mask.png")
    assert np.array_equal(mask, render(gt.V, gt.F, cam).mask)
    img = read_png(out / "image.png")
    assert img.shape == (96, 96, 3) and img.dtype == np.uint8
    assert not img[~mask].any() and (img[mask].max(axis=1) > 0).all()
    # the capsule stands along +Z, so it is tall in the image, framed with the margin
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    assert np.ptp(rows) > 2 * np.ptp(cols)
    assert rows.min() >= 3 and rows.max() <= 92 and np.ptp(rows) > 80


def test_prepare_mesh_vertex_colours_and_scale(tmp_path):
    (tmp_path / "dataset.json").write_text(json.dumps({"scale": 0.5}))
    red = lambda V: np.tile([200, 0, 0], (len(V), 1)).astype(np.uint8)  # noqa: E731
    V, _ = _person(tmp_path, colors=red)
    (s,) = open_dataset(f"meshes:{tmp_path}").samples()
    out = _prepare(s, tmp_path / "prep", resolution=64)
    img = read_png(out / "image.png")
    mask = read_mask(out / "mask.png")
    assert img[mask][:, 0].min() > 0 and not img[..., 1:].any()
    gt = read_ply(out / "gt.ply")
    assert gt.colors is not None and np.allclose(gt.V, 0.5 * V, atol=1e-6)
    assert np.allclose(read_ply(out / "body.ply").V.max(0)[2], 0.5 * (0.9 + 0.8 * 0.9), atol=1e-3)


def test_prepare_y_up_frame(tmp_path):
    (tmp_path / "dataset.json").write_text(json.dumps({"up": "y", "front": "+z"}))
    m = trimesh.creation.box(extents=(0.4, 1.6, 0.3))  # tall along +Y
    m.export(tmp_path / "b.obj")
    (s,) = open_dataset(f"meshes:{tmp_path}").samples()
    mask = read_mask(_prepare(s, tmp_path / "prep", resolution=64) / "mask.png")
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    assert np.ptp(rows) > 3 * np.ptp(cols)


def test_prepare_perspective_frames_the_person(tmp_path):
    _person(tmp_path, body=False)
    (s,) = open_dataset(f"meshes:{tmp_path}").samples()
    out = _prepare(s, tmp_path / "prep", resolution=80, projection="perspective", fov_deg=25.0)
    cam = Camera.load(out / "camera.json")
    assert cam.projection == "perspective" and not (out / "body.ply").exists()
    assert np.isclose(2 * np.degrees(np.arctan(40 / cam.Kmat[1, 1])), 25.0)
    mask = read_mask(out / "mask.png")
    rows = np.flatnonzero(mask.any(1))
    assert rows.min() >= 4 and rows.max() <= 75 and np.ptp(rows) > 50  # inside the margin, not tiny
    # the eye is in front of the person: every point has positive depth
    gt = read_ply(out / "gt.ply")
    assert (cam.to_camera(gt.V)[:, 2] < 0).all()


def test_perspective_from_front_rejects_bad_fov():
    with pytest.raises(ValueError, match="fov_deg"):
        perspective_from_front(8, 8, np.zeros(3), np.ones(3), fov_deg=0.0)


# --------------------------------------------------------------------------- normals, render
def test_normals_render_rescales_camera(mesh_prep, tmp_path):
    _, prep, V, F = mesh_prep
    out = _normals(prep, tmp_path / "n", source="render", resolution=64)
    cam0 = Camera.load(prep / "camera.json")
    cam = Camera.load(out / "camera.json")
    assert (cam.width, cam.height) == (64, 64) and np.isclose(cam.pixel_size, cam0.pixel_size * 96 / 64)
    nf = read_exr_channel(out / "normal_front.exr", "RGB")
    nb = read_exr_channel(out / "normal_back.exr", "RGB")
    mf, mb = read_mask(out / "mask_front.png"), read_mask(out / "mask_back.png")
    assert nf.shape == (64, 64, 3) and nf.dtype == np.float32 and np.array_equal(mf, mb)
    assert np.allclose(np.linalg.norm(nf[mf], axis=1), 1, atol=1e-5) and not nf[~mf].any() and not nb[~mb].any()
    assert (nf[mf][:, 2] > 0).mean() > 0.95 and (nb[mb][:, 2] < 0).mean() > 0.95
    ref = render(V, F, cam)
    assert np.array_equal(ref.mask, mf) and np.allclose(ref.normal_back, nb, atol=1e-5)
    for side, n, m in (("front", nf, mf), ("back", nb, mb)):
        assert np.array_equal(read_png(out / f"normal_{side}.png"), normals_to_png(n, m))
    assert read_png(out / "preview.png").shape == (64, 2 * 64 + 4, 3)


def test_normals_writes_the_body_prior_depth(mesh_prep, tmp_path):
    """prior_*.exr: the body's depth through the normals camera, between the scan's surfaces."""
    s, prep, V, F = mesh_prep
    out = _normals(prep, tmp_path / "n", source="render", resolution=64)
    zf = read_exr_channel(out / "prior_front.exr", "Z")
    zb = read_exr_channel(out / "prior_back.exr", "Z")
    cam = Camera.load(out / "camera.json")
    scan = render(V, F, Camera.from_json(cam.to_json()))
    body = np.isfinite(zf)
    assert body.any() and np.array_equal(body, np.isfinite(zb))
    assert body.sum() < scan.mask.sum() and not np.any(body & ~scan.mask)  # the body is inside
    assert np.all(zf[body] < scan.depth_front[body]) and np.all(zb[body] > scan.depth_back[body])
    assert np.all(zf[body] > zb[body])
    # prior_gap.exr: the largest empty stretch between two parts of the body; the body here is
    # one convex capsule, so no ray finds one (two bodies: tests/test_render.py's layer tests)
    g = read_exr(out / "prior_gap.exr")
    assert sorted(g) == ["far", "far_0", "far_1", "far_2", "near", "near_0", "near_1", "near_2"]
    assert all(c.shape == zf.shape and not np.isfinite(c).any() for c in g.values())


def test_normals_face_normals_option(mesh_prep, tmp_path):
    _, prep, _, _ = mesh_prep
    a = read_exr_channel(_normals(prep, tmp_path / "a", source="render", resolution=48) / "normal_front.exr", "RGB")
    b = read_exr_channel(_normals(prep, tmp_path / "b", source="render", resolution=48, smooth_normals=False) / "normal_front.exr",
                         "RGB")
    m = np.linalg.norm(a, axis=2) > 0
    assert 0 < np.abs(a - b)[m].max() < 0.5  # faceted differs from smooth, but not wildly


def test_rescale_camera_keeps_field_of_view():
    cam = perspective_from_front(90, 60, np.array([-0.3, -0.2, 0.0]), np.array([0.3, 0.2, 1.7]))
    c2 = rescale_camera(cam, 120)
    assert (c2.width, c2.height) == (180, 120)
    # the ray through the image's top-left corner is unchanged: (-0.5, -0.5) is the pixel edge
    for c in (cam, c2):
        K = c.Kmat
        assert np.isclose((-0.5 - K[0, 2]) / K[0, 0], (-0.5 - cam.Kmat[0, 2]) / cam.Kmat[0, 0])
        assert np.isclose((-0.5 - K[1, 2]) / K[1, 1], (-0.5 - cam.Kmat[1, 2]) / cam.Kmat[1, 1])
    o = Camera(40, 20, pixel_size=0.1, center=(0.3, 0.0))
    o2 = rescale_camera(o, 50)
    assert (o2.width, o2.height) == (100, 50) and np.isclose(o2.pixel_size * 50, o.pixel_size * 20)
    assert o2.center == o.center


# --------------------------------------------------------------------------- images + files
def _sphere_normals(H, W, r=0.8):
    v, u = np.mgrid[0:H, 0:W]
    x = (u - (W - 1) / 2) / (H / 2)
    y = -(v - (H - 1) / 2) / (H / 2)
    rho2 = (x ** 2 + y ** 2) / r ** 2
    mask = rho2 < 1
    z = np.sqrt(np.clip(1 - rho2, 0, None))
    nf = np.where(mask[..., None], np.stack([x / r, y / r, z], -1), 0).astype(np.float32)
    nb = np.where(mask[..., None], np.stack([x / r, y / r, -z], -1), 0).astype(np.float32)
    return nf, nb, mask


@pytest.fixture
def image_folder(tmp_path):
    H, W = 40, 32
    nf, nb, mask = _sphere_normals(H, W)
    img = np.zeros((H, W, 3), np.uint8)
    img[mask] = (90, 120, 150)
    write_png(tmp_path / "me.png", img)
    write_mask(tmp_path / "me_mask.png", mask)
    write_png(tmp_path / "me_normal_front.png", normals_to_png(nf, mask))  # ICON RGBA, 8-bit
    write_exr(tmp_path / "me_normal_back.exr", {"RGB": nb})
    return tmp_path, nf, nb, mask


def test_prepare_image_and_normals_from_files(image_folder):
    folder, nf, nb, mask = image_folder
    (s,) = open_dataset(f"images:{folder}").samples()
    prep = _prepare(s, folder / "prep")
    cam = Camera.load(prep / "camera.json")
    assert (cam.width, cam.height) == (32, 40) and np.isclose(cam.pixel_size * 40, 2.0)
    assert np.allclose(cam.T, np.eye(4)) and not (prep / "gt.ply").exists()
    assert np.array_equal(read_mask(prep / "mask.png"), mask)
    assert read_png(prep / "image.png").shape == (40, 32, 3)
    n_in = read_exr_channel(prep / "normal_front_in.exr", "RGB")
    assert np.allclose(np.linalg.norm(n_in[mask], axis=1), 1, atol=1e-6)
    assert np.degrees(np.arccos(np.clip((n_in * nf).sum(-1)[mask], -1, 1))).max() < 1.0  # 8-bit PNG
    # same resolution: copied through
    out = _normals(prep, folder / "n40", source="files", resolution=40)
    assert np.allclose(read_exr_channel(out / "normal_back.exr", "RGB"), nb, atol=1e-6)
    # resampled: unit normals, nearest masks, close to the closed form
    out = _normals(prep, folder / "n80", source="files", resolution=80)
    n2 = read_exr_channel(out / "normal_back.exr", "RGB")
    m2 = read_mask(out / "mask_back.png")
    assert n2.shape == (80, 64, 3) and m2.shape == (80, 64)
    assert np.allclose(np.linalg.norm(n2[m2], axis=1), 1, atol=1e-5) and not n2[~m2].any()
    ref, _, ref_m = _sphere_normals(80, 64)[1], None, _sphere_normals(80, 64)[2]
    inner = m2 & ref_m & (np.abs(ref[..., 2]) > 0.4)
    assert abs(int(m2.sum()) - int(ref_m.sum())) < 0.05 * ref_m.sum()
    assert np.degrees(np.arccos(np.clip((n2 * ref).sum(-1)[inner], -1, 1))).mean() < 2.0


def test_image_mask_from_alpha(tmp_path):
    nf, _, mask = _sphere_normals(20, 20)
    rgba = np.zeros((20, 20, 4), np.uint8)
    rgba[..., 3] = mask * 255
    write_png(tmp_path / "a.png", rgba)
    (s,) = open_dataset(f"images:{tmp_path}").samples()
    prep = _prepare(s, tmp_path / "prep")
    assert np.array_equal(read_mask(prep / "mask.png"), mask)
    assert read_png(prep / "image.png").shape == (20, 20, 3)


def test_normals_render_needs_ground_truth(image_folder):
    folder = image_folder[0]
    (s,) = open_dataset(f"images:{folder}").samples()
    prep = _prepare(s, folder / "prep")
    with pytest.raises(InputError, match="gt.ply"):
        _normals(prep, folder / "n", source="render", resolution=32)


def test_normals_files_needs_maps(mesh_prep, tmp_path):
    with pytest.raises(InputError, match="normal_front_in.exr"):
        _normals(mesh_prep[1], tmp_path / "n", source="files", resolution=32)


# --------------------------------------------------------------------------- network
def _fake_infer(predict_normals):
    """stages.normals.infer with the network replaced (the checkpoint choice kept)."""
    from stages.normals import infer

    fake = types.ModuleType("stages.normals.infer")
    fake.predict_normals = predict_normals
    fake.checkpoint_for = infer.checkpoint_for
    fake.checkpoint_info = lambda ck, expect_size=0: {"checkpoint": Path(ck).name, "checkpoint_sha256": "0" * 64,
                                                      "network_size": 32, "checkpoint_step": 1}
    return fake


def test_checkpoint_for_a_fitted_body():
    from stages.normals.infer import DEFAULT_CHECKPOINT, FITTED_CHECKPOINT, checkpoint_for

    assert FITTED_CHECKPOINT.is_file() and DEFAULT_CHECKPOINT.is_file()      # both ship
    assert checkpoint_for("", "", "given") == ""
    assert checkpoint_for("", "", "fitted") == str(FITTED_CHECKPOINT)
    assert checkpoint_for(str(DEFAULT_CHECKPOINT), "", "fitted") == str(FITTED_CHECKPOINT)
    assert checkpoint_for("mine.pt", "", "fitted") == "mine.pt"             # one's own network throughout
    assert checkpoint_for("mine.pt", "fit.pt", "fitted") == "fit.pt"
    assert checkpoint_for("mine.pt", "fit.pt", "given") == "mine.pt"
    assert checkpoint_for("", "same", "fitted") == ""


def test_normals_network_takes_the_fitted_checkpoint_for_a_fitted_body(mesh_prep, tmp_path, monkeypatch):
    _, prep, _, _ = mesh_prep
    from stages.normals.infer import FITTED_CHECKPOINT

    seen = []

    def predict_normals(image, mask, body_front, body_back, checkpoint, expect_size=0, mirror=False):
        seen.append(checkpoint)
        return body_front, body_back

    monkeypatch.setitem(sys.modules, "stages.normals.infer", _fake_infer(predict_normals))
    body = tmp_path / "body"
    body.mkdir()
    shutil.copyfile(prep / "body.ply", body / "body.ply")
    write_json(body / "body.json", {"source": "fitted", "mask": "given"})
    for kw, want in (({}, str(FITTED_CHECKPOINT)), ({"fitted_checkpoint": "same"}, ""),
                     ({"checkpoint": "w.pt"}, "w.pt")):
        out = tmp_path / f"n{len(seen)}"
        out.mkdir()
        run_normals(Inputs(Sample("t", "s"), {"prepare": prep, "body": body}),
                    NormalsParams(source="network", resolution=32, **kw), out)
        prov = read_json(out / "normals.json")
        assert seen[-1] == want and prov["prior_source"] == "fitted"
        assert prov["checkpoint"] == (Path(want).name if want else "")


def test_normals_network_gets_body_normals(mesh_prep, tmp_path, monkeypatch):
    _, prep, _, _ = mesh_prep
    seen = {}

    def predict_normals(image, mask, body_front, body_back, checkpoint, expect_size=0, mirror=False):
        seen.update(image=image, mask=mask, bf=body_front, bb=body_back, ck=checkpoint, mirror=mirror)
        return body_front * 2.0, body_back  # not unit: the stage renormalises

    monkeypatch.setitem(sys.modules, "stages.normals.infer", _fake_infer(predict_normals))
    out = _normals(prep, tmp_path / "n", source="network", resolution=48, checkpoint="w.pt")
    prov = read_json(out / "normals.json")
    assert prov["source"] == "network" and prov["checkpoint"] == "w.pt" and "w.pt 000000000000" in prov["label"]
    assert prov["prior_source"] == "given"                       # prepare's own body.ply, no body stage
    assert seen["image"].shape == (48, 48, 3) and seen["image"].dtype == np.uint8
    assert seen["mask"].shape == (48, 48) and seen["mask"].dtype == bool and seen["ck"] == "w.pt"
    assert seen["mirror"] is True and prov["mirror"] is True and "mirror-averaged" in prov["label"]
    assert seen["bf"].shape == (48, 48, 3) and seen["bf"].dtype == np.float32
    body = read_ply(prep / "body.ply")
    ref = render(body.V, body.F, Camera.load(out / "camera.json"))
    assert np.allclose(seen["bb"], ref.normal_back, atol=1e-5)
    nf = read_exr_channel(out / "normal_front.exr", "RGB")
    m = read_mask(out / "mask_front.png")
    assert np.array_equal(m, seen["mask"])
    both = m & ref.mask
    assert np.allclose(nf[both], ref.normal_front[both], atol=1e-5) and not nf[~m].any()


def test_normals_network_needs_body(tmp_path):
    _person(tmp_path, body=False)
    (s,) = open_dataset(f"meshes:{tmp_path}").samples()
    prep = _prepare(s, tmp_path / "prep", resolution=32)
    with pytest.raises(InputError, match="body.ply") as e:
        _normals(prep, tmp_path / "n", source="network", resolution=32)
    msg = str(e.value)   # says how to give a body and names the alternatives
    assert "NAME_body" in msg and "normals.source=files" in msg and "normals.source=render" in msg


# --------------------------------------------------------------------------- bad input (issue 2 §8)
def _scan_sample(path):
    return Sample("meshes:x", "s", {"scan": str(path)}, {})


def test_missing_mesh(tmp_path):
    with pytest.raises(InputError, match="not found") as e:
        _prepare(_scan_sample(tmp_path / "ghost.obj"), tmp_path / "o")
    assert "ghost.obj" in str(e.value)


@pytest.mark.parametrize("name, data", [("junk.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 3\n"
                                                     b"property float x\nend_header\n\x00"),
                                        ("junk.off", b"OFF\nthis is not\na mesh\n"),
                                        ("junk.obj", b"\x00\xff\x10 garbage")])
def test_unreadable_mesh(tmp_path, name, data):
    (tmp_path / name).write_bytes(data)
    with pytest.raises(InputError) as e:
        _prepare(_scan_sample(tmp_path / name), tmp_path / "o")
    assert name in str(e.value)
    assert any(w in str(e.value) for w in ("not a readable mesh", "no triangles", "malformed"))


def test_empty_mesh(tmp_path):
    (tmp_path / "zero.ply").write_bytes(b"")
    with pytest.raises(InputError, match=r"empty \(0 bytes\)") as e:
        _prepare(_scan_sample(tmp_path / "zero.ply"), tmp_path / "o")
    assert "zero.ply" in str(e.value)
    write_ply(tmp_path / "nofaces.ply", np.random.rand(5, 3), np.zeros((0, 3), int))
    with pytest.raises(InputError, match="no triangles") as e:
        _prepare(_scan_sample(tmp_path / "nofaces.ply"), tmp_path / "o2")
    assert "nofaces.ply" in str(e.value)


def test_empty_body_mesh_is_named(tmp_path):
    _person(tmp_path, body=False)
    (tmp_path / "p_body.obj").write_bytes(b"")
    (s,) = open_dataset(f"meshes:{tmp_path}").samples()
    with pytest.raises(InputError, match="p_body.obj"):
        _prepare(s, tmp_path / "o", resolution=16)


def test_image_with_empty_mask(image_folder):
    folder = image_folder[0]
    write_mask(folder / "me_mask.png", np.zeros((40, 32), bool))
    (s,) = open_dataset(f"images:{folder}").samples()
    with pytest.raises(InputError, match="empty") as e:
        _prepare(s, folder / "o")
    assert "me_mask.png" in str(e.value)


def test_image_without_any_mask(tmp_path):
    """A plain photo (issue 16): prepare writes no mask.png, the body stage segments the person."""
    write_png(tmp_path / "x.png", np.zeros((8, 8, 3), np.uint8))
    (s,) = open_dataset(f"images:{tmp_path}").samples()
    prep = _prepare(s, tmp_path / "o")
    assert (prep / "image.png").exists() and (prep / "camera.json").exists()
    assert not (prep / "mask.png").exists()


def test_mask_of_wrong_shape(image_folder):
    folder = image_folder[0]
    write_mask(folder / "me_mask.png", np.ones((10, 10), bool))
    (s,) = open_dataset(f"images:{folder}").samples()
    with pytest.raises(InputError, match="40x32") as e:
        _prepare(s, folder / "o")
    assert "me_mask.png" in str(e.value)


def _bad_normals(folder, n):
    (folder / "me_normal_back.exr").unlink()
    write_exr(folder / "me_normal_back.exr", {"RGB": n})
    (s,) = open_dataset(f"images:{folder}").samples()
    with pytest.raises(InputError) as e:
        _prepare(s, folder / "o")
    assert "me_normal_back.exr" in str(e.value)
    return str(e.value)


def test_normal_map_wrong_shape(image_folder):
    folder, _, nb, _ = image_folder
    msg = _bad_normals(folder, nb[:-4])
    assert "must be 40x32x3" in msg and "(36, 32, 3)" in msg


def test_normal_map_with_nans(image_folder):
    folder, _, nb, mask = image_folder
    nb = nb.copy()
    nb[np.argwhere(mask)[0][0], np.argwhere(mask)[0][1]] = np.nan
    assert "1 NaN" in _bad_normals(folder, nb)


def test_normal_map_not_unit(image_folder):
    folder, _, nb, _ = image_folder
    assert "unit length" in _bad_normals(folder, nb * 0.9)


def test_normal_png_of_wrong_shape(image_folder):
    folder, nf, _, mask = image_folder
    write_png(folder / "me_normal_front.png", normals_to_png(nf, mask)[:, :30])
    (s,) = open_dataset(f"images:{folder}").samples()
    with pytest.raises(InputError, match="me_normal_front.png"):
        _prepare(s, folder / "o")


def test_resample_normals_validates():
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        resample_normals(np.zeros((4, 4)), np.zeros((4, 4), bool), 2, 2)


def test_prior_source_reads_the_body_stage(tmp_path):
    """normals.json's prior_source is the body stage's body.json source: "fitted" for a body fitted
    to the photo (stitch then centres the z range itself), "given" otherwise or without body.json."""
    from stages.normals.stage import _prior_source

    assert _prior_source(tmp_path) == "given"
    write_json(tmp_path / "body.json", {"source": "fitted"})
    assert _prior_source(tmp_path) == "fitted"
    write_json(tmp_path / "body.json", {"source": "given"})
    assert _prior_source(tmp_path) == "given"
    write_json(tmp_path / "body.json", {"pose": "no source"})
    assert _prior_source(tmp_path) == "given"
    for text, what in (("{not json", "not valid JSON"), ("[]", "expected a JSON object"),
                       ('{"source": "guessed"}', "expected 'source' to be 'given' or 'fitted', got 'guessed'")):
        (tmp_path / "body.json").write_text(text)
        with pytest.raises(InputError, match="body.json") as e:
            _prior_source(tmp_path)
        assert what in str(e.value)


def test_read_provenance_contract(tmp_path):
    """normals.json has one reader (depth, stitch, evaluate): no folder or no file is the
    "unknown" record; a file that is not an object with a source is an error naming it."""
    from stages.common.provenance import UNKNOWN, read_provenance

    assert read_provenance(None) == UNKNOWN
    assert read_provenance(tmp_path) == UNKNOWN
    rec = read_provenance(tmp_path)
    rec["source"] = "changed"                          # a copy: the constant stays
    assert UNKNOWN["source"] == "unknown"
    write_json(tmp_path / "normals.json", {"source": "network", "prior_source": "fitted"})
    assert read_provenance(tmp_path) == {"source": "network", "prior_source": "fitted"}
    for text, what in (("{not json", "not valid JSON"), ("[1, 2]", "expected a JSON object, got list"),
                       ('{"label": "x"}', "expected a non-empty string 'source', got None"),
                       ('{"source": ""}', "expected a non-empty string 'source', got ''")):
        (tmp_path / "normals.json").write_text(text)
        with pytest.raises(InputError, match="normals.json") as e:
            read_provenance(tmp_path)
        assert what in str(e.value)
