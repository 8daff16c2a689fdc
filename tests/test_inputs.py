"""Inputs that used to go through silently (issue 13, item 2): dataset identities that
collide, sample names that lose their letters, ``--only`` that refuses the name as written."""
from __future__ import annotations

import os
import re
import subprocess
import sys
import unicodedata
from pathlib import Path

import pytest

from data.adapters import ROOT, open_dataset, unique_names
from data.cape import CapeAdapter
from pipeline.errors import InputError

CUBE = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"
HASHED = re.compile(r"^(?P<slug>.+)-[0-9a-f]{8}$")


# --------------------------------------------------------------------------- identity (item 2)
def test_specs_that_slug_alike_get_different_names(tmp_path, monkeypatch):
    for d in ("x y", "x-y"):
        (tmp_path / d).mkdir()
        (tmp_path / d / "a.obj").write_text(CUBE)
    a, b = open_dataset(f"meshes:{tmp_path / 'x y'}"), open_dataset(f"meshes:{tmp_path / 'x-y'}")
    assert a.name != b.name
    for ad in (a, b):
        m = HASHED.match(ad.name)
        assert m and m.group("slug").startswith("meshes-") and m.group("slug").endswith("x-y"), ad.name
        assert "/" not in ad.name and ":" not in ad.name and " " not in ad.name
    # the identity is the resolved folder: another spelling of the same folder is the same dataset
    monkeypatch.chdir(tmp_path)
    assert open_dataset("meshes:x y/").name == a.name
    assert open_dataset(f"images:{tmp_path / 'x y'}").name != a.name


def test_builtin_names_stay_readable(tmp_path):
    assert open_dataset("synthetic").name == "synthetic"
    assert open_dataset("cape").name == "cape"
    assert CapeAdapter(ROOT / "data" / "cape").name == "cape"
    assert CapeAdapter(ROOT / "data" / "cape", subset="all").name != "cape"
    other = open_dataset(f"cape:{tmp_path}")
    assert HASHED.match(other.name) and other.name.startswith("cape-")
    # a folder named like a built-in is still hashed, so it cannot take the built-in's name
    assert open_dataset(f"meshes:{tmp_path / 'synthetic'}").name != "synthetic"


def test_long_paths_keep_the_kind_and_the_end(tmp_path):
    deep = tmp_path / ("very-long-folder-name-" * 6) / "people"
    name = open_dataset(f"meshes:{deep}").name
    assert len(name) <= 48 + 9 and name.startswith("meshes-") and HASHED.match(name).group("slug").endswith("people")


def test_sample_names_keep_unicode_letters(tmp_path):
    for n in ("my scan é.obj", "人.obj", unicodedata.normalize("NFD", "café.obj"), "!!!.obj"):
        (tmp_path / n).write_text(CUBE)
    names = sorted(s.name for s in open_dataset(f"meshes:{tmp_path}").samples())
    assert names == sorted(["my-scan-é", "人", "café", "sample"])  # NFD file names come out NFC


def test_clashing_names_get_deterministic_suffixes(tmp_path):
    for n in ("a.ply", "a.obj", "a b.obj", "a-b.obj", "Bob.obj", "bob.obj", "a-2.obj"):
        (tmp_path / n).write_text(CUBE if n.endswith(".obj") else "")
    by_file = {Path(s.files["scan"]).name: s.name for s in open_dataset(f"meshes:{tmp_path}").samples()}
    # a stem that already is its slug keeps it; a real file's name is never taken by a suffix
    assert by_file == {"a.obj": "a", "a.ply": "a-3", "a-2.obj": "a-2", "a-b.obj": "a-b", "a b.obj": "a-b-2",
                       "Bob.obj": "Bob", "bob.obj": "bob-2"}
    assert unique_names(["x", "x", "x"]) == ["x", "x-2", "x-3"]
    assert unique_names(["b", "a"]) == ["b", "a"]


def test_select_takes_names_and_stems_as_written(tmp_path):
    for n in ("my scan é.obj", "人.obj", "bob.obj"):
        (tmp_path / n).write_text(CUBE)
    ad = open_dataset(f"meshes:{tmp_path}")
    assert [s.name for s in ad.select(["my scan é"])] == ["my-scan-é"]
    assert [s.name for s in ad.select(["my-scan-é", "人.obj"])] == ["my-scan-é", "人"]
    assert [s.name for s in ad.select([unicodedata.normalize("NFD", "my scan é")])] == ["my-scan-é"]
    with pytest.raises(InputError, match=r"unknown sample\(s\) \['carol'\]") as e:
        ad.select(["carol", "bob"])
    assert "bob" in str(e.value) and "my-scan-é (my scan é.obj)" in str(e.value)


def test_select_by_cape_subject_picks_its_three_views(tmp_path):
    (tmp_path / "scans").mkdir()
    (tmp_path / "smpl").mkdir()
    for s in ("s1", "s2"):
        for d in ("scans", "smpl"):
            (tmp_path / d / f"{s}.obj").write_text(CUBE)
    (tmp_path / "pose.txt").write_text("s1\ns2\n")
    picked = CapeAdapter(tmp_path).select(["s2", "s1_120"])
    assert [s.name for s in picked] == ["s1_120", "s2_000", "s2_120", "s2_240"]


def test_cli_only_by_stem_and_separate_refs(tmp_path):
    """Through the command line (toy stages): --only with the stem as written, and two specs
    that used to share one identity keep two refs files."""
    for d, files in (("x y", ("my scan é.obj", "bob.obj")), ("x-y", ("carol.obj",))):
        (tmp_path / d).mkdir()
        for f in files:
            (tmp_path / d / f).write_text(CUBE)
    env = dict(os.environ, SPECTRAL_STAGES="tests.toy_stages.stage_a,tests.toy_stages.stage_b,tests.toy_stages.stage_c",
               SPECTRAL_CACHE=str(tmp_path / "cache"), SPECTRAL_REPORTS=str(tmp_path / "reports"))

    (tmp_path / "none.yaml").write_text("{}\n")

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "pipeline", *args, "--params", str(tmp_path / "none.yaml")],
                              cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)

    r = cli("run", f"meshes:{tmp_path / 'x y'}", "--only", "my scan é")
    assert r.returncode == 0, r.stderr
    assert "a/my-scan-é" in r.stdout and "bob" not in r.stdout
    r = cli("run", f"meshes:{tmp_path / 'x-y'}")
    assert r.returncode == 0, r.stderr
    refs = sorted(p.name for p in (tmp_path / "cache" / "refs").glob("*.json"))
    assert len(refs) == 2, refs
    r = cli("status", f"meshes:{tmp_path / 'x y'}", "--only", "nobody")
    assert r.returncode == 2 and "unknown sample(s) ['nobody']" in r.stderr
