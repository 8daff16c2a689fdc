"""The interpolated flag also as the PLY vertex ``quality`` scalar, which other tools read
(issue 17 item 5): MeshLab / pymeshlab and trimesh, while the project's reader keeps both."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

from pipeline.io import read_ply, with_quality, write_ply


def _mesh():
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=1)
    flag = (m.vertices[:, 2] > 0.3).astype(np.uint8)
    assert 0 < flag.sum() < len(flag)
    return m.vertices, m.faces, flag


def test_quality_is_written_beside_the_flag_and_the_project_reads_both(tmp_path):
    V, F, flag = _mesh()
    write_ply(tmp_path / "m.ply", V, F, vertex={"side": np.zeros(len(V), np.uint8), "interpolated": flag})
    header = (tmp_path / "m.ply").read_bytes().split(b"end_header")[0].decode()
    props = [ln.split()[-1] for ln in header.splitlines() if ln.startswith("property") and "list" not in ln]
    assert props == ["x", "y", "z", "side", "interpolated", "quality"]
    assert "property float quality" in header
    m = read_ply(tmp_path / "m.ply")
    assert np.array_equal(m.vertex["interpolated"], flag) and m.vertex["interpolated"].dtype == np.uint8
    assert m.vertex["quality"].dtype == np.float32 and np.array_equal(m.vertex["quality"], flag.astype(np.float32))


def test_quality_only_for_the_flag_and_never_overrides_a_given_one():
    q = np.array([0.5, 0.25], np.float32)
    assert list(with_quality({"side": np.zeros(2)})) == ["side"]
    assert with_quality(None) == {}
    got = with_quality({"interpolated": np.array([1, 0], np.uint8), "quality": q})
    assert got["quality"] is q


def test_pymeshlab_and_trimesh_read_the_flag_as_quality(tmp_path):
    pymeshlab = pytest.importorskip("pymeshlab")
    import trimesh

    V, F, flag = _mesh()
    write_ply(tmp_path / "m.ply", V, F, vertex={"interpolated": flag})
    ms = pymeshlab.MeshSet()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ms.load_new_mesh(str(tmp_path / "m.ply"))
    cm = ms.current_mesh()
    assert cm.vertex_number() == len(V) and cm.has_vertex_scalar()
    assert np.array_equal(cm.vertex_scalar_array(), flag.astype(np.float64))
    t = trimesh.load(tmp_path / "m.ply", process=False)
    raw = t.metadata["_ply_raw"]["vertex"]["data"]
    assert len(t.vertices) == len(V) and np.array_equal(raw["quality"], flag.astype(np.float32))
