"""The CAPE adapter on a miniature CAPE folder (ICON / ECON layout) built from primitives,
and the evaluation run on its samples."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from data.adapters import open_dataset
from data.cape import YAWS, CapeAdapter
from pipeline.camera import Camera
from pipeline.errors import InputError
from pipeline.io import read_json, write_ply
from pipeline.stage import Inputs
from stages.evaluate import metrics as M
from stages.evaluate.stage import EvaluateParams, run as evaluate


def person_y_up(width: float = 0.4) -> trimesh.Trimesh:
    """A blocky person in the CAPE / SMPL frame: +Y up, facing +Z (the nose points at +Z)."""
    torso = trimesh.creation.box(extents=(width, 1.4, 0.22))
    torso.apply_translation((0, 0.7, 0))
    head = trimesh.creation.icosphere(2, radius=0.12)
    head.apply_translation((0, 1.55, 0))
    nose = trimesh.creation.box(extents=(0.04, 0.05, 0.06))
    nose.apply_translation((0, 1.55, 0.14))
    return trimesh.util.concatenate([torso, head, nose])


def make_cape(root, subjects=("00032-shortlong-hips", "00096-jerseyshort-tilt"), lists=("pose.txt",)):
    (root / "scans").mkdir(parents=True)
    (root / "smpl").mkdir()
    for k, s in enumerate(subjects):
        person_y_up(0.4 + 0.05 * k).export(root / "scans" / f"{s}.obj")
        person_y_up(0.35 + 0.05 * k).export(root / "smpl" / f"{s}.obj")
    for name in lists:
        (root / name).write_text("# CAPE test subjects\n" + "\n".join(subjects) + "\n\n")
    return root


def test_adapter_gives_three_views_per_subject(tmp_path):
    root = make_cape(tmp_path / "cape")
    samples = CapeAdapter(root).samples()
    assert [s.name for s in samples] == [f"{s}_{y:03d}" for s in ("00032-shortlong-hips", "00096-jerseyshort-tilt")
                                         for y in (0, 120, 240)]
    assert YAWS == (0, 120, 240)
    s = samples[4]
    assert s.extra == {"yaw_deg": 120.0, "up": "y", "front": "+z"}
    assert s.files["scan"].endswith("scans/00096-jerseyshort-tilt.obj")
    assert s.files["body"].endswith("smpl/00096-jerseyshort-tilt.obj")
    assert s.dataset == f"cape:{root}"


def test_open_dataset_reads_cape_folders(tmp_path):
    root = make_cape(tmp_path / "cape", subjects=("s1",), lists=("all.txt",))
    ad = open_dataset(f"cape:{root}")
    assert isinstance(ad, CapeAdapter)
    assert [s.name for s in ad.samples()] == ["s1_000", "s1_120", "s1_240"]


def test_pose_list_wins_and_subset_picks(tmp_path):
    root = make_cape(tmp_path / "cape", subjects=("s1", "s2"), lists=("all.txt",))
    (root / "pose.txt").write_text("s2\n")
    assert {s.name[:2] for s in CapeAdapter(root).samples()} == {"s2"}
    assert {s.name[:2] for s in CapeAdapter(root, subset="all").samples()} == {"s1", "s2"}


def test_clear_errors(tmp_path):
    root = make_cape(tmp_path / "cape", subjects=("s1", "s2"), lists=())
    with pytest.raises(InputError, match="subject list not found") as ei:
        CapeAdapter(root).samples()
    assert ei.value.path == str(root / "pose.txt")
    (root / "pose.txt").write_text("s1\nmissing\n")
    with pytest.raises(InputError, match="scan of CAPE subject 'missing' not found") as ei:
        CapeAdapter(root).samples()
    assert ei.value.path == str(root / "scans" / "missing.obj")
    (root / "pose.txt").write_text("# nothing\n\n")
    with pytest.raises(InputError, match="empty"):
        CapeAdapter(root).samples()
    (root / "pose.txt").write_text("s1\n")
    (root / "smpl" / "s1.obj").unlink()
    with pytest.raises(InputError, match="SMPL body fit") as ei:
        CapeAdapter(root).samples()
    assert ei.value.path == str(root / "smpl" / "s1.obj")
    with pytest.raises(InputError, match="CAPE folder not found"):
        CapeAdapter(tmp_path / "nope").samples()


def test_evaluation_on_mini_cape(tmp_path):
    """prepare's frame rules (yaw about +Y, facing +Z) and evaluate's agree on a 120-degree sample:
    a reconstruction that is the scan in the camera frame scores 0, and a 1 cm push scores ~1 cm."""
    from stages.prepare.stage import PrepareParams, run as prepare

    root = make_cape(tmp_path / "cape", subjects=("s1",))
    sample = CapeAdapter(root).samples()[1]
    assert sample.extra["yaw_deg"] == 120.0
    prep = tmp_path / "prepare"
    prep.mkdir()
    prepare(Inputs(sample, {}), PrepareParams(resolution=64), prep)
    cam = Camera.load(prep / "camera.json")
    from pipeline.io import read_ply

    gt = read_ply(prep / "gt.ply")
    V, F = gt.V, gt.F
    np.testing.assert_allclose(cam.T[1, :3], [0, 1, 0], atol=1e-12)   # +Y up is the image's up
    # view 0 of the evaluation looks at the sample as its input image does
    views = M.view_cameras(V.min(0), V.max(0), size=48, up="y", front="+z", yaw_deg=120.0)
    np.testing.assert_allclose(views[0].T[:3, :3], cam.T[:3, :3], atol=1e-12)
    comp = tmp_path / "complete"
    toward_camera = cam.T[2, :3]                                        # camera z in the world frame
    for v, shift in (("ours", 0.0), ("linear", 0.01)):
        (comp / v).mkdir(parents=True)
        write_ply(comp / v / "complete.ply", cam.to_camera(V + shift * toward_camera), F, float64=True)
    out = tmp_path / "evaluate"
    out.mkdir()
    evaluate(Inputs(sample, {"prepare": prep, "complete": comp}),
             EvaluateParams(image_size=48, n_samples=400, pictures=False), out)
    m = read_json(out / "metrics.json")
    assert m["sample"] == "s1_120"
    assert m["variants"]["ours"]["chamfer_cm"] < 1e-4 and m["variants"]["ours"]["normal"] < 1e-9
    assert 0.2 < m["variants"]["linear"]["p2s_cm"] <= 1.0 + 1e-6
    assert m["variants"]["linear"]["normal"] > 0
