"""Every bundled person, from oracle normals through BiNI, stitching and interpolation, closes
into a watertight, edge-manifold, consistently oriented mesh (issue 4)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from data.adapters import open_dataset
from pipeline.config import load_config
from pipeline.io import read_ply
from pipeline.stage import Inputs, load_stages

CHAIN = ("prepare", "body", "normals", "depth", "stitch", "interpolate")
PEOPLE = open_dataset("synthetic").samples()


@pytest.mark.slow
@pytest.mark.parametrize("sample", PEOPLE, ids=[s.name for s in PEOPLE])
def test_person_from_oracle_normals_closes(sample, tmp_path):
    import trimesh

    stages = load_stages()
    params = load_config(stages, None, ["prepare.resolution=256", "normals.resolution=256", "normals.source=render"])
    dirs: dict[str, Path] = {}
    for name in CHAIN:
        out = tmp_path / name
        out.mkdir()
        st = stages[name]
        st.run(Inputs(sample, {a: dirs[a] for a in st.after}), params[name], out)
        dirs[name] = out
    m = read_ply(dirs["interpolate"] / "interpolated.ply")
    tm = trimesh.Trimesh(m.V, m.F, process=False)
    assert tm.is_watertight, "not watertight"
    assert tm.is_winding_consistent, "not consistently oriented"
    edges = np.sort(m.F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2), "not edge-manifold"
    assert tm.volume > 0, "normals point inwards"
    flag = m.vertex["interpolated"].astype(bool)
    assert 0 < flag.sum() < len(flag)
