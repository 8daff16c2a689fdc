"""ICON's benchmark layout (cape/ + cape_3views/, thuman2/ + thuman2_<N>views/): calib -> camera,
the adapters, and prepare using the given images, masks and cameras."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from data import icon
from data.adapters import open_dataset
from pipeline.camera import Camera
from pipeline.errors import InputError
from pipeline.io import read_json, read_mask, write_mask, write_png
from pipeline.stage import Inputs
from stages.common.render import Renderer, shade
from stages.prepare.stage import PrepareParams
from stages.prepare.stage import run as run_prepare


def _person() -> trimesh.Trimesh:
    """A 1.6 m capsule standing along +Y (the SMPL frame), a bump on its front (+Z)."""
    m = trimesh.creation.capsule(height=1.2, radius=0.2, count=[16, 16])   # along z
    m.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))   # z -> y
    bump = trimesh.creation.icosphere(subdivisions=2, radius=0.08)
    bump.apply_translation([0.05, 0.2, 0.2])
    m = trimesh.util.concatenate([m, bump])
    m.apply_translation([0.1, 0.9, -0.05])
    return m


def _icon_folder(root: Path, scale: float = 100.0, subjects=("s1",), dataset="cape", yaws=(0, 120, 240),
                 size: int = 96, nested: bool = False) -> dict:
    """A miniature ICON folder; returns {(subject, yaw): camera} of the calibs it wrote."""
    d = root / dataset
    (d / "scans").mkdir(parents=True)
    (d / "smpl").mkdir()
    (d / "all.txt").write_text("".join(f"{dataset}/{s}\n" for s in subjects))
    cams = {}
    for s in subjects:
        m = _person()
        scan = d / "scans" / (f"{s}/{s}.obj" if nested else f"{s}.obj")
        scan.parent.mkdir(parents=True, exist_ok=True)
        m.export(scan)
        body = m.copy()
        body.vertices = (body.vertices - body.centroid) * 0.9 + body.centroid
        body.export(d / "smpl" / f"{s}.obj")
        for yaw in yaws:
            cam = Camera.look_from_front(size, size, m.vertices.min(0), m.vertices.max(0), yaw_deg=yaw, up="y",
                                         front="+z", margin=0.1)
            cam = Camera(**{**cam.__dict__, "center": (0.01, -0.02)})   # an off-centre crop, as ICON's have
            v = root / f"{dataset}_{len(yaws)}views" / s
            for sub in ("render", "mask", "calib"):
                (v / sub).mkdir(parents=True, exist_ok=True)
            r = Renderer(m.vertices, m.faces).render(cam)
            write_png(v / "render" / f"{yaw:03d}.png", shade(r))
            write_mask(v / "mask" / f"{yaw:03d}.png", r.mask)
            np.savetxt(v / "calib" / f"{yaw:03d}.txt", icon.calib_from_camera(cam, scale))
            cams[(s, yaw)] = cam
    return cams


def test_calib_round_trip_projects_like_icon():
    """camera_from_calib inverts calib_from_camera, and pixels follow ICON's (p + 1) / 2 * W - 1/2."""
    m = _person()
    cam = Camera.look_from_front(64, 64, m.vertices.min(0), m.vertices.max(0), yaw_deg=120, up="y", front="+z")
    cam = Camera(**{**cam.__dict__, "center": (0.03, 0.01)})
    E_K = icon.calib_from_camera(cam, 100.0)
    C = E_K[4:] @ E_K[:4]
    back = icon.camera_from_calib(C, 64, 64, 100.0)
    X = m.vertices[:50]
    p = (np.c_[100.0 * X, np.ones(len(X))] @ C.T)[:, :3]           # ICON: calib on the scaled scan
    u_icon, v_icon = (p[:, 0] + 1) / 2 * 64 - 0.5, (p[:, 1] + 1) / 2 * 64 - 0.5
    Pc = back.to_camera(X)
    u = (Pc[:, 0] - back.center[0]) / back.pixel_size + 31.5
    v = -(Pc[:, 1] - back.center[1]) / back.pixel_size + 31.5
    assert np.allclose(u, u_icon, atol=1e-9) and np.allclose(v, v_icon, atol=1e-9)
    Pc0 = cam.to_camera(X)   # and the same pixels as the camera the calib was made from
    assert np.allclose((Pc0[:, 0] - cam.center[0]) / cam.pixel_size + 31.5, u, atol=1e-9)
    assert np.allclose(back.to_world(back.to_camera(X)), X, atol=1e-12)     # rigid: evaluation can invert it


def test_non_orthographic_or_sheared_calib_is_refused(tmp_path):
    C = np.eye(4)
    C[3, 2] = -1.0
    with pytest.raises(InputError, match="not orthographic"):
        icon.camera_from_calib(C, 32, 32, 1.0)
    C = np.diag([1.0, 2.0, 1.0, 1.0])
    with pytest.raises(InputError, match="unequal"):
        icon.camera_from_calib(C, 32, 32, 1.0)
    bad = tmp_path / "c.txt"
    bad.write_text("1 2 3\n")
    with pytest.raises(InputError, match="8 x 4"):
        icon.read_calib(bad)


def test_cape_adapter_uses_icon_views_and_prepare_projects_the_scan_onto_the_mask(tmp_path):
    cams = _icon_folder(tmp_path)
    samples = open_dataset(f"cape:{tmp_path / 'cape'}").samples()   # all.txt lines 'cape/s1'
    assert [s.name for s in samples] == ["s1_000", "s1_120", "s1_240"]
    for s in samples:
        assert {"scan", "body", "image", "mask", "calib"} <= set(s.files)
        out = tmp_path / "prep" / s.name
        out.mkdir(parents=True)
        run_prepare(Inputs(s, {}), PrepareParams(resolution=64), out)
        cam = Camera.load(out / "camera.json")
        given = read_mask(Path(s.files["mask"]))
        assert (cam.width, cam.height) == given.shape[::-1] == (96, 96)      # ICON's image size, not 64
        assert np.array_equal(read_mask(out / "mask.png"), given)
        # the scan's vertices, projected through the camera prepare made from the calib, land on the mask
        V = trimesh.load(s.files["scan"], process=False).vertices
        Pc = cam.to_camera(V)
        u = np.round((Pc[:, 0] - cam.center[0]) / cam.pixel_size + (cam.width - 1) / 2).astype(int)
        v = np.round(-(Pc[:, 1] - cam.center[1]) / cam.pixel_size + (cam.height - 1) / 2).astype(int)
        from scipy.ndimage import binary_dilation

        near = binary_dilation(given, iterations=1)     # silhouette vertices sit on the mask's rim
        assert near[np.clip(v, 0, 95), np.clip(u, 0, 95)].all()
        ref = cams[("s1", int(s.name[-3:]))]
        assert np.allclose(cam.to_camera(V)[:, :2] - np.array(cam.center),
                           ref.to_camera(V)[:, :2] - np.array(ref.center), atol=1e-9)
        info = read_json(out / "sample.json")
        assert info["views"] == "icon" and info["calib_scale"] == 100.0 and info["mask_iou"] > 0.9
        assert abs((info["view_yaw_deg"] - int(s.name[-3:]) + 180) % 360 - 180) <= 0.5


def test_cape_scale_is_found_or_named(tmp_path):
    _icon_folder(tmp_path, scale=1.0, yaws=(0,))
    (s,) = [x for x in open_dataset(f"cape:{tmp_path / 'cape'}").samples() if x.name == "s1_000"]
    out = tmp_path / "p"
    out.mkdir()
    run_prepare(Inputs(s, {}), PrepareParams(), out)            # 100 does not fit, 1 does: taken and said
    assert read_json(out / "sample.json")["calib_scale"] == 1.0
    (tmp_path / "cape" / "dataset.json").write_text(json.dumps({"scale": 100.0}))   # a wrong explicit scale
    (s,) = [x for x in open_dataset(f"cape:{tmp_path / 'cape'}").samples() if x.name == "s1_000"]
    out2 = tmp_path / "p2"
    out2.mkdir()
    with pytest.raises(InputError, match="IoU") as e:
        run_prepare(Inputs(s, {}), PrepareParams(), out2)
    assert "000.txt" in str(e.value) and "scale" in str(e.value)


def test_cape_without_views_renders_its_own(tmp_path):
    _icon_folder(tmp_path, yaws=(0,))
    import shutil

    shutil.rmtree(tmp_path / "cape_1views")
    (s, *_) = open_dataset(f"cape:{tmp_path / 'cape'}").samples()
    assert "calib" not in s.files
    out = tmp_path / "p"
    out.mkdir()
    run_prepare(Inputs(s, {}), PrepareParams(resolution=48), out)
    assert read_json(out / "sample.json")["views"] == "rendered"
    assert Camera.load(out / "camera.json").height == 48


def test_thuman2_adapter_reads_nested_scans_and_every_view(tmp_path):
    _icon_folder(tmp_path, dataset="thuman2", subjects=("0001", "0002"), yaws=(0, 90, 180, 270), nested=True)
    samples = open_dataset(f"thuman2:{tmp_path / 'thuman2'}").samples()
    assert [s.name for s in samples] == [f"{n}_{y:03d}" for n in ("0001", "0002") for y in (0, 90, 180, 270)]
    assert all(s.files["scan"].endswith(f"scans/{s.name[:4]}/{s.name[:4]}.obj") for s in samples)
    out = tmp_path / "p"
    out.mkdir()
    run_prepare(Inputs(samples[1], {}), PrepareParams(), out)
    assert read_json(out / "sample.json")["views"] == "icon"
