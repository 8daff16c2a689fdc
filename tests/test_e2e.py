"""End to end: the real stage registry on one bundled person, through the command line."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.keys import ROOT, code_files
from pipeline.stage import load_stages

SAMPLE = "p05_walk_skirt"
SMALL = ["--set", "prepare.resolution=128", "--set", "normals.resolution=128"]


def _cli(cache: Path, *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "SPECTRAL_STAGES"}
    env["SPECTRAL_CACHE"] = str(cache)
    env["SPECTRAL_REPORTS"] = str(cache / "reports")
    return subprocess.run([sys.executable, "-m", "pipeline", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=900)


def test_stage_code_sets_follow_imports():
    """Editing a stage's package makes that stage and its dependants stale, not the others."""
    stages = load_stages()
    rel = {n: {str(f.relative_to(ROOT)) for f in code_files(s) if f.is_relative_to(ROOT)} for n, s in stages.items()}
    assert "stages/prepare/stage.py" in rel["prepare"]
    assert "stages/common/render.py" in rel["prepare"]  # imported kernels count
    assert not any(f.startswith("stages/normals/") for f in rel["prepare"])
    if "depth" in rel:
        assert not any(f.startswith("stages/normals/") for f in rel["depth"])
        assert not any(f.startswith("stages/depth/") for f in rel["normals"])


@pytest.mark.slow
def test_pipeline_end_to_end_on_one_person(tmp_path):
    stages = list(load_stages())
    r = r_first = _cli(tmp_path, "run", "synthetic", "--only", SAMPLE, *SMALL)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"ran {len(stages)} task(s)" in r.stdout
    r = _cli(tmp_path, "show", "synthetic", SAMPLE, *SMALL)
    arts = dict(line.split("\t") for line in r.stdout.splitlines())
    for st in stages:
        assert f"{st}/meta.json" in arts, f"{st} produced no artifact"
    assert {"normals/normal_front.exr", "normals/normal_back.exr", "prepare/image.png"} <= set(arts)
    if "depth" in stages:
        assert "depth/depth_front.exr" in arts
    if "interpolate" in stages:
        from pipeline.io import read_ply
        import trimesh
        m = read_ply(arts["interpolate/interpolated.ply"])
        tm = trimesh.Trimesh(m.V, m.F, process=False)
        assert tm.is_watertight and tm.is_winding_consistent
        assert m.vertex["interpolated"].any() and not m.vertex["interpolated"].all()
    if "evaluate" in stages:
        metrics = json.loads(Path(arts["evaluate/metrics.json"]).read_text())
        assert set(metrics["variants"]) == {"ours", "linear", "direct", "poisson"}
        assert all(0 <= v["chamfer_cm"] < 50 for v in metrics["variants"].values())
        report = tmp_path / "reports" / "synthetic"
        assert (report / "index.html").is_file() and (report / "summary.md").is_file()
        assert "Chamfer" in r_first.stdout and str(report / "index.html") in r_first.stdout
        # the default run is the system: network normals from the image, and every output says so
        assert metrics["normals"]["source"] == "network" and len(metrics["normals"]["checkpoint_sha256"]) == 64
        assert "network normals from the image" in r_first.stdout
        assert "network normals from the image" in (report / "summary.md").read_text()
        assert "network" in (report / "summary.csv").read_text().splitlines()[1]
        # the oracle ablation beside it: the report then holds both tables
        r = _cli(tmp_path, "run", "synthetic", "--only", SAMPLE, *SMALL, "--set", "normals.source=render",
                 "--until", "evaluate", "--set", "complete.variants=ours,linear",
                 "--set", "evaluate.variants=ours,linear", "--set", "evaluate.pictures=false")
        assert r.returncode == 0, r.stdout + r.stderr
        md = (report / "summary.md").read_text()
        assert "From the image" in md and "Ground-truth normals (upper bound)" in md
        flat = json.loads((report / "metrics.json").read_text())
        assert flat["normals_source"] == "render"
        assert "network_ours_chamfer_cm_mean" in flat and "render_ours_chamfer_cm_mean" in flat
        assert "From the image" in (report / "index.html").read_text()
    # a second run does nothing; a normals parameter reruns normals onwards, not prepare
    r = _cli(tmp_path, "run", "synthetic", "--only", SAMPLE, *SMALL)
    assert "all fresh: nothing to run" in r.stdout
    r = _cli(tmp_path, "run", "synthetic", "--only", SAMPLE, "--dry-run", "--set", "prepare.resolution=128",
             "--set", "normals.resolution=96")
    would = [ln.split()[2] for ln in r.stdout.splitlines() if ln.startswith("would run")]
    assert would and not any(w.startswith("prepare/") for w in would)
    assert [w.split("/")[0] for w in would] == stages[stages.index("normals"):]   # not prepare, not body
