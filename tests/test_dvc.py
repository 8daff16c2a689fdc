"""dvc.yaml: generated from the registry, and driven end to end by real ``dvc``.

The end-to-end test makes a small git + DVC project in a temporary folder: a copy of
``pipeline/`` and of the toy stages (a -> b -> a toy ``evaluate``), ``.venv`` a link to this
project's, and a ``meshes:`` dataset of two tiny scans. DVC runs with a ``PATH`` whose ``python``
is not the project's (it fails loudly), as when DVC lives in another environment; the stage
commands use the ``python`` var (``.venv/bin/python``). Then: ``dvc repro``, a commit, a params
change, ``dvc repro`` again, ``dvc params diff``, ``dvc metrics diff`` and the plots' data.
Skipped with the reason when ``dvc`` is not installed (it is not in the test extra).
"""
from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from pipeline.dvc import dvc_yaml, export_metrics
from pipeline.stage import load_stages

ROOT = Path(__file__).resolve().parent.parent
DVC = Path(sys.executable).with_name("dvc")
TOY = "tests.toy_stages.stage_a,tests.toy_stages.stage_b,tests.toy_stages.stage_eval"
CUBE = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"


def test_dvc_yaml_matches_the_registry():
    committed = (ROOT / "dvc.yaml").read_text()
    assert committed == dvc_yaml(load_stages()), "dvc.yaml drifted: run `.venv/bin/python -m pipeline dvc > dvc.yaml`"
    doc = yaml.safe_load(committed)
    assert list(doc["stages"]) == list(load_stages())
    assert doc["vars"] == [{"dataset": "synthetic", "python": ".venv/bin/python"}]
    for name, st in doc["stages"].items():
        assert st["cmd"].startswith("${python} -m pipeline run "), name
        assert all(Path(ROOT, d).exists() for d in st["deps"] if not d.startswith("dvc/")), name
    assert doc["stages"]["prepare"]["always_changed"] is True          # data of any dataset: via the keys
    assert doc["stages"]["evaluate"]["metrics"] == [{"metrics/metrics.json": {"cache": False}}]
    (chamfer,) = [p for p in doc["plots"] if "metrics/chamfer_cm.csv" in p]
    assert chamfer["metrics/chamfer_cm.csv"]["y"] == ["ours", "linear", "direct", "poisson"]


def test_export_writes_flat_metrics_and_a_column_per_variant(tmp_path):
    rep = tmp_path / "reports" / "meshes-x-0123abcd"
    rep.mkdir(parents=True)
    (rep / "metrics.json").write_text(json.dumps({"samples": 2, "ours_chamfer_cm_mean": 1.5}))
    (rep / "summary.csv").write_text("sample,variant,chamfer_cm,p2s_cm,s2p_cm,normal\n"
                                     "a,ours,1,2,0,0.1\na,poisson,3,4,2,0.3\nb,ours,2,3,1,0.2\n")
    written = export_metrics(rep, tmp_path / "metrics", "meshes-x-0123abcd", ("ours", "linear"))
    assert [p.name for p in written] == ["metrics.json", "chamfer_cm.csv", "p2s_cm.csv", "normal.csv"]
    flat = json.loads((tmp_path / "metrics" / "metrics.json").read_text())
    assert flat == {"dataset": "meshes-x-0123abcd", "samples": 2, "ours_chamfer_cm_mean": 1.5}
    rows = list(csv.DictReader(open(tmp_path / "metrics" / "chamfer_cm.csv")))
    assert list(rows[0]) == ["index", "sample", "ours", "linear", "poisson"]
    assert rows == [{"index": "1", "sample": "a", "ours": "1", "linear": "", "poisson": "3"},
                    {"index": "2", "sample": "b", "ours": "2", "linear": "", "poisson": ""}]
    from pipeline.errors import InputError
    with pytest.raises(InputError, match="report is not built"):
        export_metrics(tmp_path / "nowhere", tmp_path / "m", "x")


# ----------------------------------------------------------------------------- real dvc
def _project(tmp: Path) -> tuple[Path, dict[str, str]]:
    """A git + DVC project with the pipeline's code, the toy stages and two scans."""
    repo = tmp / "proj"
    shutil.copytree(ROOT / "pipeline", repo / "pipeline", ignore=shutil.ignore_patterns("__pycache__"))
    (repo / "tests").mkdir()
    (repo / "tests" / "__init__.py").write_text("")
    shutil.copytree(ROOT / "tests" / "toy_stages", repo / "tests" / "toy_stages",
                    ignore=shutil.ignore_patterns("__pycache__"))
    (repo / ".venv").symlink_to(ROOT / ".venv")
    (repo / "scans").mkdir()
    for n in ("alice", "bob"):
        (repo / "scans" / f"{n}.obj").write_text(CUBE)
    (repo / ".gitignore").write_text(".venv\ncache/\nreports/\n__pycache__/\n")
    fake = tmp / "bin"
    fake.mkdir()
    (fake / "python").write_text("#!/bin/sh\necho 'not the project python' >&2\nexit 97\n")
    (fake / "python").chmod(0o755)
    (fake / "python3").symlink_to(fake / "python")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("VIRTUAL_ENV", "PYTHON", "SPECTRAL_"))}
    env.update(PATH=f"{fake}:/usr/local/bin:/usr/bin:/bin", SPECTRAL_STAGES=TOY, HOME=str(tmp),
               GIT_AUTHOR_NAME="t", GIT_AUTHOR_EMAIL="t@t", GIT_COMMITTER_NAME="t", GIT_COMMITTER_EMAIL="t@t",
               DVC_NO_ANALYTICS="1")
    return repo, env


def _sh(repo: Path, env: dict[str, str], *argv: str) -> subprocess.CompletedProcess:
    r = subprocess.run(list(argv), cwd=repo, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"{' '.join(argv)} -> {r.returncode}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r


@pytest.mark.slow
@pytest.mark.skipif(not DVC.is_file() and shutil.which("dvc") is None,
                    reason="dvc is not installed (`.venv/bin/pip install dvc`; not part of the test extra)")
def test_dvc_repro_params_change_and_metrics_diff(tmp_path):
    dvc = str(DVC if DVC.is_file() else shutil.which("dvc"))
    repo, env = _project(tmp_path)
    py = str(repo / ".venv" / "bin" / "python")
    assert subprocess.run(["python", "-c", "1"], env=env, capture_output=True).returncode == 97  # not ours
    _sh(repo, env, "git", "init", "-q")
    _sh(repo, env, dvc, "init", "-q")
    params = _sh(repo, env, py, "-m", "pipeline", "params").stdout
    (repo / "params.yaml").write_text(params)
    (repo / "dvc.yaml").write_text(_sh(repo, env, py, "-m", "pipeline", "dvc", "--dataset", "meshes:scans").stdout)

    _sh(repo, env, dvc, "repro", "-q")
    flat = json.loads((repo / "metrics" / "metrics.json").read_text())
    assert flat["samples"] == 2 and flat["dataset"].startswith("meshes-") and flat["ours_chamfer_cm_mean"] > 0
    before = flat["ours_chamfer_cm_mean"]
    rows = list(csv.DictReader(open(repo / "metrics" / "chamfer_cm.csv")))
    assert [r["sample"] for r in rows] == ["alice", "bob"] and all(r["ours"] and r["linear"] for r in rows)
    _sh(repo, env, "git", "add", "-A")
    _sh(repo, env, "git", "commit", "-q", "-m", "first run")
    assert "metrics/metrics.json" in _sh(repo, env, "git", "ls-files", "metrics").stdout  # git tracks them

    again = _sh(repo, env, dvc, "repro")
    assert "Stage 'b' didn't change, skipping" in again.stdout         # nothing changed: no rerun

    (repo / "params.yaml").write_text(params.replace("times: 2", "times: 3"))
    diff = json.loads(_sh(repo, env, dvc, "params", "diff", "--json").stdout)
    assert diff["params.yaml"]["b.times"]["old"] == 2 and diff["params.yaml"]["b.times"]["new"] == 3
    out = _sh(repo, env, dvc, "repro").stdout
    assert "Running stage 'b'" in out and "Running stage 'evaluate'" in out
    metrics = json.loads(_sh(repo, env, dvc, "metrics", "diff", "--json").stdout)
    change = metrics["metrics/metrics.json"]["ours_chamfer_cm_mean"]
    assert change["old"] == pytest.approx(before) and change["new"] > before

    shown = json.loads(_sh(repo, env, dvc, "plots", "show", "--json").stdout)
    text = json.dumps(shown)
    assert "metrics/chamfer_cm.csv" in text and '"ours"' in text and '"linear"' in text
