"""The depth stage wrapper on a tiny synthetic normals folder."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline import io
from pipeline.camera import Camera
from pipeline.errors import InputError
from pipeline.stage import Inputs, Sample
from stages.depth.stage import DepthParams, run
from tests.test_depth import sphere_ortho


def write_normals_folder(d, empty_back=False, source="render"):
    """A sphere cut at 95 % of its radius (front and back do not meet: no rim), exact normals."""
    nf, mask, zf, s = sphere_ortho(40, 48, cap=0.95)
    nb, _, zb, _ = sphere_ortho(40, 48, cap=0.95, back=True)
    d.mkdir(parents=True, exist_ok=True)
    if source:
        io.write_json(d / "normals.json", {"source": source})
    io.write_exr(d / "normal_front.exr", {"RGB": nf.astype(np.float32)})
    io.write_exr(d / "normal_back.exr", {"RGB": nb.astype(np.float32)})
    io.write_mask(d / "mask_front.png", mask)
    io.write_mask(d / "mask_back.png", np.zeros_like(mask) if empty_back else mask)
    io.write_json(d / "camera.json", Camera(width=48, height=40, pixel_size=s).to_json())
    return mask, zf, zb


def test_stage_writes_depth_maps(tmp_path):
    mask, zf, zb = write_normals_folder(tmp_path / "normals")
    out = tmp_path / "out"
    out.mkdir()
    run(Inputs(Sample("test", "sphere"), {"normals": tmp_path / "normals"}), DepthParams(), out)
    for f in ("depth_front.exr", "depth_back.exr", "weights_front.exr", "weights_back.exr", "depth_front.png",
              "depth_back.png", "weights_front.png", "weights_back.png", "camera.json", "log.json"):
        assert (out / f).is_file(), f
    df = io.read_exr_channel(out / "depth_front.exr", "Z")
    db = io.read_exr_channel(out / "depth_back.exr", "Z")
    assert np.all(np.isnan(df[~mask])) and np.all(np.isfinite(df[mask]))
    # shapes recovered up to the free offsets (zero mean each): front = sphere top, back = its bottom
    for est, gt in ((df, zf), (db, zb)):
        e = est[mask] - gt[mask]
        assert np.mean(np.abs(e - e.mean())) < 0.01 * np.ptp(gt[mask])
    # once the front is lifted by the true gap of the means, it lies above the back everywhere
    gap = np.mean(zf[mask]) - np.mean(zb[mask])
    assert np.all(df[mask] + gap >= db[mask] - 1e-2)
    w = io.read_exr(out / "weights_front.exr")
    assert set(w) == {"wu", "wv"} and np.nanmax(w["wu"]) <= 1 and np.nanmin(w["wu"]) >= 0
    log = io.read_json(out / "log.json")
    assert log["solver"] == "amg" and "zero mean" in log["offset_rule"]
    for side in ("front", "back"):
        s = log["sides"][side]
        assert s["iterations"] == len(s["energies"]) - 1 and s["pixels"] == int(mask.sum())
    assert io.read_json(out / "camera.json") == io.read_json(tmp_path / "normals" / "camera.json")


def test_predicted_normals_are_integrated_together_and_meet(tmp_path):
    """Normals from a network (normals.json) take the joint front + back integration: the two maps of
    a closed ellipsoid meet at the silhouette, so their thickness comes out (one map at a time it is a
    free offset); rendered normals of the same ellipsoid take the plain path."""
    from tests.test_depth_joint import ellipsoid

    s = 0.01
    nf, nb, mask, z = ellipsoid(64, 0.28, 0.3, 0.15, s)
    for source in ("network", "render"):
        d = tmp_path / source
        d.mkdir()
        io.write_exr(d / "normal_front.exr", {"RGB": nf.astype(np.float32)})
        io.write_exr(d / "normal_back.exr", {"RGB": nb.astype(np.float32)})
        io.write_mask(d / "mask_front.png", mask)
        io.write_mask(d / "mask_back.png", mask)
        io.write_json(d / "camera.json", Camera(width=64, height=64, pixel_size=s).to_json())
        io.write_json(d / "normals.json", {"source": source})
        out = tmp_path / f"out_{source}"
        out.mkdir()
        run(Inputs(Sample("test", "ellipsoid"), {"normals": d}), DepthParams(), out)
        log = io.read_json(out / "log.json")
        df = io.read_exr_channel(out / "depth_front.exr", "Z")
        db = io.read_exr_channel(out / "depth_back.exr", "Z")
        c = (32, 32)
        if source == "network":
            assert log["rim_weight"] > 0 and log["joint"]["rim_pixels"] > 50
            assert df[c] - db[c] == pytest.approx(2 * z[c], rel=0.05)
        else:
            assert log["rim_weight"] == 0 and "joint" not in log
            assert abs((df[c] - db[c]) - 2 * z[c]) > 0.5 * z[c]      # zero mean each: the thickness is lost


def test_stage_reports_bad_input_with_the_file(tmp_path):
    write_normals_folder(tmp_path / "normals", empty_back=True)
    with pytest.raises(InputError, match="mask_back.png.*empty mask"):
        run(Inputs(Sample("test", "sphere"), {"normals": tmp_path / "normals"}), DepthParams(), tmp_path)
    write_normals_folder(tmp_path / "n2")
    with pytest.raises(InputError, match="prior_front.exr"):
        run(Inputs(Sample("test", "sphere"), {"normals": tmp_path / "n2"}), DepthParams(prior_weight=1.0), tmp_path)
