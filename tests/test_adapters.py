"""Dataset adapters: specs, sample discovery, frames, and errors."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from data.adapters import ADAPTERS, ROOT, Adapter, open_dataset, slug
from pipeline.errors import ConfigError, InputError
from pipeline.stage import Sample


def _mesh(path, kind="sphere"):
    m = trimesh.creation.icosphere(subdivisions=1) if kind == "sphere" else trimesh.creation.box()
    m.export(path)


def test_meshes_folder_pairs_bodies(tmp_path):
    _mesh(tmp_path / "alice.ply")
    _mesh(tmp_path / "alice_body.ply", "box")
    _mesh(tmp_path / "bob.obj")
    _mesh(tmp_path / "carol two.off")
    (tmp_path / "notes.txt").write_text("not a mesh")
    ad = open_dataset(f"meshes:{tmp_path}")
    assert isinstance(ad, Adapter) and ad.spec == f"meshes:{tmp_path}"
    assert "/" not in ad.name and ":" not in ad.name and ad.name.startswith("meshes-")
    samples = ad.samples()
    assert all(isinstance(s, Sample) for s in samples)
    by = {s.name: s for s in samples}
    assert sorted(by) == ["alice", "bob", "carol-two"]  # bodies are not samples; names are slugs
    assert by["alice"].files == {"scan": str((tmp_path / "alice.ply").resolve()),
                                 "body": str((tmp_path / "alice_body.ply").resolve())}
    assert "body" not in by["bob"].files
    assert by["bob"].extra == {"yaw_deg": 0.0, "up": "z", "front": "-y", "scale": 1.0}
    assert all(s.dataset == ad.spec for s in samples)
    json.dumps([dict(s.extra) for s in samples])  # JSON-serialisable (part of the cache key)


def test_dataset_json_sets_the_frame(tmp_path):
    _mesh(tmp_path / "a.ply")
    (tmp_path / "dataset.json").write_text(json.dumps({"up": "y", "front": "+z", "scale": 0.01}))
    (s,) = open_dataset(f"meshes:{tmp_path}").samples()
    assert s.extra == {"yaw_deg": 0.0, "up": "y", "front": "+z", "scale": 0.01}


@pytest.mark.parametrize("content, match", [
    ({"upp": "y"}, "unknown keys"),
    ({"up": "w"}, "'up' must be"),
    ({"front": "+q"}, "'front' must be"),
    ({"up": "y", "front": "-y"}, "must differ"),
    ({"scale": -1}, "'scale' must be positive"),
    ({"scale": "big"}, "wrong type"),
])
def test_bad_dataset_json(tmp_path, content, match):
    _mesh(tmp_path / "a.ply")
    (tmp_path / "dataset.json").write_text(json.dumps(content))
    with pytest.raises(InputError, match=match) as e:
        open_dataset(f"meshes:{tmp_path}").samples()
    assert "dataset.json" in str(e.value)


def test_images_folder(tmp_path):
    import cv2
    img = np.zeros((8, 6, 3), np.uint8)
    for n in ("p1.png", "p1_mask.png", "p1_normal_front.png", "p2.png", "p2_normal_back.png"):
        cv2.imwrite(str(tmp_path / n), img)
    _mesh(tmp_path / "p2_body.obj")
    (tmp_path / "p2_normal_front.exr").write_bytes(b"")  # found by name; validated by prepare
    (tmp_path / "p1_normal_front.exr").write_bytes(b"")
    samples = {s.name: s for s in open_dataset(f"images:{tmp_path}").samples()}
    assert sorted(samples) == ["p1", "p2"]
    assert set(samples["p1"].files) == {"image", "mask", "normal_front"}
    assert set(samples["p2"].files) == {"image", "normal_front", "normal_back", "body"}
    assert samples["p1"].files["normal_front"].endswith("p1_normal_front.exr")  # EXR preferred over PNG
    assert samples["p2"].files["normal_back"].endswith("p2_normal_back.png")


def test_unknown_dataset_lists_known_ones():
    with pytest.raises(ConfigError, match="unknown dataset 'nope:x'") as e:
        open_dataset("nope:x")
    for k in ADAPTERS:
        assert k in str(e.value)


@pytest.mark.parametrize("spec, match", [("meshes", "needs a folder"), ("images:", "needs a folder"),
                                         ("", "non-empty"), ("synthetic:x", "takes no argument")])
def test_bad_specs(spec, match):
    with pytest.raises(ConfigError, match=match):
        open_dataset(spec)


def test_missing_and_empty_folders(tmp_path):
    with pytest.raises(InputError, match="not found") as e:
        open_dataset(f"meshes:{tmp_path / 'nowhere'}").samples()
    assert "nowhere" in str(e.value)
    with pytest.raises(InputError, match="no scans"):
        open_dataset(f"meshes:{tmp_path}").samples()
    with pytest.raises(InputError, match="no images"):
        open_dataset(f"images:{tmp_path}").samples()


def test_duplicate_sample_names_get_a_suffix(tmp_path):
    _mesh(tmp_path / "a.ply")
    _mesh(tmp_path / "a.obj")
    names = {s.name: s.files["scan"] for s in open_dataset(f"meshes:{tmp_path}").samples()}
    assert names == {"a": str((tmp_path / "a.obj").resolve()), "a-2": str((tmp_path / "a.ply").resolve())}


def test_synthetic_points_at_bundled_folder():
    ad = open_dataset("synthetic")
    assert ad.name == "synthetic"
    assert ad.folder == ROOT / "data" / "synthetic" / "meshes"
    if ad.folder.is_dir() and any(ad.folder.glob("*_body.ply")):
        samples = ad.samples()
        assert samples and all("body" in s.files for s in samples)
        assert not any(s.name.endswith("_body") for s in samples)


def test_cape_without_module_is_a_config_error(tmp_path, monkeypatch):
    import data.adapters
    monkeypatch.setattr(data.adapters, "ROOT", tmp_path)  # a tree without data/cape.py
    with pytest.raises(ConfigError, match="data/cape.py does not exist"):
        open_dataset("cape")


def test_slug():
    assert slug("meshes:/a b/c") == "meshes-a-b-c"
    assert slug("synthetic") == "synthetic"
    assert slug("::") == "dataset"
    assert slug("my scan é") == "my-scan-é" and slug("人") == "人" and slug("!!", "sample") == "sample"
