"""Inputs that used to go through silently (issue 13, items 2 and 4): dataset identities that
collide, sample names that lose their letters, swapped or non-unit normal maps, a scan in the
wrong units, an open ground truth, an ignored mask, a resolution too small to mean anything."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import unicodedata
from pathlib import Path

import numpy as np
import pytest
import trimesh

from data.adapters import ROOT, open_dataset, unique_names
from data.cape import CapeAdapter
from pipeline.config import load_config
from pipeline.errors import ConfigError, InputError
from pipeline.io import read_exr_channel, read_json, read_mask, write_exr, write_mask, write_ply, write_png
from pipeline.stage import Inputs, Sample, load_stages
from stages.prepare.checks import clean_normal_map, facing_problem, mesh_stats
from stages.prepare.stage import PrepareParams
from stages.prepare.stage import run as run_prepare

CUBE = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"
HASHED = re.compile(r"^(?P<slug>.+)-[0-9a-f]{8}$")


def _prepare(sample: Sample, out: Path, **kw) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    run_prepare(Inputs(sample, {}), PrepareParams(**kw), out)
    return out


def _capsule(scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A 1.8 m 'person' standing along +Z (closed, one piece)."""
    m = trimesh.creation.capsule(height=1.2, radius=0.3, count=[12, 12])
    m.apply_translation([0, 0, 0.9])
    return np.asarray(m.vertices) * scale, np.asarray(m.faces)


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
    r = cli("show", f"meshes:{tmp_path / 'x y'}", "my scan é")      # show takes the stem as written too
    assert r.returncode == 0 and "a/meta.json" in r.stdout and "# a: not built" not in r.stderr, r.stdout + r.stderr
    r = cli("run", f"meshes:{tmp_path / 'x-y'}")
    assert r.returncode == 0, r.stderr
    refs = sorted(p.name for p in (tmp_path / "cache" / "refs").glob("*.json"))
    assert len(refs) == 2, refs
    r = cli("status", f"meshes:{tmp_path / 'x y'}", "--only", "nobody")
    assert r.returncode == 2 and "unknown sample(s) ['nobody']" in r.stderr


# --------------------------------------------------------------------------- body size (item 4)
def test_scan_in_millimetres_is_an_error_that_names_the_scale(tmp_path):
    V, F = _capsule(1000.0)
    write_ply(tmp_path / "p.ply", V, F)
    (s,) = open_dataset(f"meshes:{tmp_path}").samples()
    with pytest.raises(InputError) as e:
        _prepare(s, tmp_path / "o", resolution=32)
    msg = str(e.value)
    assert "p.ply is 1800 m tall" in msg and "dataset.json" in msg and '"scale": 0.001' in msg
    assert "millimetres" in msg and "0.3-3 m" in msg


def test_tiny_scale_in_dataset_json_is_an_error(tmp_path):
    V, F = _capsule()
    write_ply(tmp_path / "p.ply", V, F)
    (tmp_path / "dataset.json").write_text(json.dumps({"scale": 1e-9}))
    (s,) = open_dataset(f"meshes:{tmp_path}").samples()
    with pytest.raises(InputError) as e:
        _prepare(s, tmp_path / "o", resolution=32)
    assert e.value.path == str(tmp_path / "dataset.json")
    assert "after dataset.json's scale 1e-09" in str(e.value) and '"scale": 1 ' in str(e.value)


def test_body_in_other_units_is_named(tmp_path):
    V, F = _capsule()
    write_ply(tmp_path / "p.ply", V, F)
    write_ply(tmp_path / "p_body.ply", V * 100.0, F)
    (s,) = open_dataset(f"meshes:{tmp_path}").samples()
    with pytest.raises(InputError, match="p_body.ply is 180 m tall"):
        _prepare(s, tmp_path / "o", resolution=32)


def test_scan_without_dataset_json_frame_must_be_metres(tmp_path):
    V, F = _capsule(0.01)
    write_ply(tmp_path / "s.ply", V, F)
    sample = Sample("cape", "s_000", {"scan": str(tmp_path / "s.ply")}, {"up": "z", "front": "-y", "yaw_deg": 0.0})
    with pytest.raises(InputError, match="must be in metres") as e:
        _prepare(sample, tmp_path / "o", resolution=32)
    assert "dataset.json" not in str(e.value)


# --------------------------------------------------------------------------- ground truth topology
def test_watertight_scan_is_recorded(tmp_path, capsys):
    V, F = _capsule()
    soup = V[F].reshape(-1, 3)  # every triangle on its own vertices, as an OBJ with seams is read
    write_ply(tmp_path / "p.ply", soup, np.arange(len(soup)).reshape(-1, 3))
    (s,) = open_dataset(f"meshes:{tmp_path}").samples()
    gt = read_json(_prepare(s, tmp_path / "o", resolution=32) / "sample.json")["gt"]
    assert gt["watertight"] is True and gt["components"] == 1 and abs(gt["height_m"] - 1.8) < 1e-6
    assert "warning" not in capsys.readouterr().out


def test_open_scan_is_recorded_and_warned(tmp_path, capsys):
    V, F = _capsule()
    F = F[V[F].mean(axis=1)[:, 2] < 1.6]  # cut the top off: an open ground truth
    write_ply(tmp_path / "p.ply", V, F)
    (s,) = open_dataset(f"meshes:{tmp_path}").samples()
    gt = read_json(_prepare(s, tmp_path / "o", resolution=32) / "sample.json")["gt"]
    assert gt["watertight"] is False and gt["boundary_edges"] > 0 and gt["components"] == 1
    out = capsys.readouterr().out
    assert "warning" in out and "not watertight" in out and "p.ply" in out


def test_mesh_stats_counts_components_and_fins():
    V, F = _capsule()
    two = mesh_stats(np.vstack([V, V + [2, 0, 0]]), np.vstack([F, F + len(V)]))
    assert two.watertight and two.components == 2
    fin = mesh_stats(np.vstack([V, [[5, 5, 5]]]), np.vstack([F, [[F[0, 0], F[0, 1], len(V)]]]))
    assert not fin.watertight and fin.nonmanifold_edges == 1


def test_prepare_declares_sample_json():
    assert "sample.json?" in load_stages()["prepare"].outputs


# --------------------------------------------------------------------------- normal maps (item 4)
H, W = 40, 32


def _sphere(h: int, w: int, r: float = 0.8, ss: int = 1):
    """Unit sphere normals of radius r (in half-heights) at pixel centres, front and back, and
    the coverage mask; ``ss`` > 1 supersamples and returns block means (anti-aliasing)."""
    v, u = np.mgrid[0:h * ss, 0:w * ss]
    x = ((u + 0.5) / ss - w / 2) / (h / 2)
    y = -((v + 0.5) / ss - h / 2) / (h / 2)
    rho2 = (x ** 2 + y ** 2) / r ** 2
    inside = rho2 < 1
    z = np.sqrt(np.clip(1 - rho2, 0, None))
    nf = np.where(inside[..., None], np.stack([x / r, y / r, z], -1), 0.0)
    nb = nf * [1, 1, -1]
    if ss == 1:
        return nf.astype(np.float32), nb.astype(np.float32), inside
    block = lambda a: a.reshape(h, ss, w, ss, *a.shape[2:]).mean(axis=(1, 3))  # noqa: E731
    return block(nf), block(nb), block(inside.astype(float))


def _icon_png(n: np.ndarray, coverage: np.ndarray, shrink: float = 1.0) -> np.ndarray:
    """ICON-style RGBA uint8: RGB = (shrink * n + 1) / 2 blended with black by coverage, A = coverage."""
    full = coverage > 0
    rgb = np.zeros(n.shape)
    rgb[full] = (shrink * n[full] / np.maximum(coverage[full, None], 1e-9) + 1) / 2 * coverage[full, None]
    return np.dstack([np.round(rgb * 255), np.round(coverage * 255)]).clip(0, 255).astype(np.uint8)


def _image_folder(folder: Path, front=None, back=None, mask=None, alpha=None) -> Sample:
    img = np.full((H, W, 3), 90, np.uint8)
    write_png(folder / "me.png", img if alpha is None else np.dstack([img, alpha.astype(np.uint8) * 255]))
    if mask is not None:
        write_mask(folder / "me_mask.png", mask)
    for side, m in (("front", front), ("back", back)):
        if m is not None:
            if m.dtype == np.uint8:
                write_png(folder / f"me_normal_{side}.png", m)
            else:
                write_exr(folder / f"me_normal_{side}.exr", {"RGB": np.ascontiguousarray(m, np.float32)})
    (s,) = open_dataset(f"images:{folder}").samples()
    return s


def test_swapped_maps_are_named_as_such(tmp_path):
    nf, nb, mask = _sphere(H, W)
    s = _image_folder(tmp_path, front=nb, back=nf, mask=mask)
    with pytest.raises(InputError, match="look swapped") as e:
        _prepare(s, tmp_path / "o")
    assert "me_normal_front.exr" in str(e.value) and "me_normal_back.exr" in str(e.value)
    assert "expected > 0" in str(e.value) and "expected < 0" in str(e.value)


def test_back_map_facing_the_viewer_is_an_error(tmp_path):
    nf, _, mask = _sphere(H, W)
    s = _image_folder(tmp_path, front=nf, back=nf, mask=mask)
    with pytest.raises(InputError, match="back normal map faces the viewer") as e:
        _prepare(s, tmp_path / "o")
    assert e.value.path.endswith("me_normal_back.exr") and "expected < 0" in str(e.value)


def test_front_map_facing_away_is_an_error(tmp_path):
    _, nb, mask = _sphere(H, W)
    s = _image_folder(tmp_path, front=nb, mask=mask)
    with pytest.raises(InputError, match="front normal map faces away") as e:
        _prepare(s, tmp_path / "o")
    assert e.value.path.endswith("me_normal_front.exr")
    assert facing_problem(0.5, -0.5) is None and facing_problem(None, 0.1) == "back"


def test_icon_png_with_antialiased_rim_is_renormalised(tmp_path):
    """ICON's PNGs: interior |n| ~0.95 (interpolated normals, never renormalised) and an
    anti-aliased rim blended with black (|n| 0.1-1.7): read, renormalised, the rim filled."""
    nf_aa, nb_aa, cov = _sphere(H, W, ss=4)
    png_f, png_b = _icon_png(nf_aa, cov, 0.95), _icon_png(nb_aa, cov, 0.95)
    length = np.linalg.norm(png_f[..., :3] / 255 * 2 - 1, axis=2)[png_f[..., 3] > 0]
    assert length.min() < 0.5 and (np.abs(length - 1) > 0.01).mean() > 0.5  # the files are as bad as ICON's
    s = _image_folder(tmp_path, front=png_f, back=png_b, mask=png_f[..., 3] > 0)
    prep = _prepare(s, tmp_path / "o")
    mask = read_mask(prep / "mask.png")
    nf, nb, _ = _sphere(H, W)
    from scipy.ndimage import distance_transform_edt
    interior = distance_transform_edt(np.pad(mask, 1))[1:-1, 1:-1] > 3
    for side, ref in (("front", nf), ("back", nb)):
        n = read_exr_channel(prep / f"normal_{side}_in.exr", "RGB")
        assert np.allclose(np.linalg.norm(n[mask], axis=1), 1, atol=1e-5) and not n[~mask].any()
        err = np.degrees(np.arccos(np.clip((n * ref).sum(-1)[interior], -1, 1)))
        assert err.max() < 2.0, err.max()


def test_png_pixel_that_cannot_be_a_normal_inside_is_an_error(tmp_path):
    nf, nb, mask = _sphere(H, W)
    png = _icon_png(nf, mask.astype(float))
    png[H // 2, W // 2, :3] = 128  # decodes to ~0: no direction
    s = _image_folder(tmp_path, front=png, back=nb, mask=mask)
    with pytest.raises(InputError, match=r"\|n\| < 0.1") as e:
        _prepare(s, tmp_path / "o")
    assert e.value.path.endswith("me_normal_front.png") and f"row {H // 2}, column {W // 2}" in str(e.value)


def test_exr_holding_half_encoded_normals_gets_a_hint(tmp_path):
    nf, nb, mask = _sphere(H, W)
    enc = np.where(mask[..., None], (nf + 1) / 2, 0).astype(np.float32)
    s = _image_folder(tmp_path, front=enc, back=nb, mask=mask)
    with pytest.raises(InputError, match=r"as if \(n \+ 1\) / 2 were stored"):
        _prepare(s, tmp_path / "o")


# --------------------------------------------------------------------------- mask precedence
def test_explicit_mask_wins_over_the_maps_alpha(tmp_path):
    nf, nb, big = _sphere(H, W, r=0.8)
    small = _sphere(H, W, r=0.7)[2]
    s = _image_folder(tmp_path, front=_icon_png(nf, big.astype(float)), back=_icon_png(nb, big.astype(float)),
                      mask=small)
    prep = _prepare(s, tmp_path / "o")
    assert np.array_equal(read_mask(prep / "mask.png"), small)
    for side in ("front", "back"):
        n = read_exr_channel(prep / f"normal_{side}_in.exr", "RGB")
        assert np.array_equal(np.linalg.norm(n, axis=2) > 0.5, small), side


def test_mask_larger_than_a_maps_alpha_is_an_error(tmp_path):
    nf, nb, small = _sphere(H, W, r=0.5)
    big = _sphere(H, W, r=0.8)[2]
    s = _image_folder(tmp_path, front=_icon_png(nf, small.astype(float)), back=nb, mask=big)
    with pytest.raises(InputError, match="hold no normal") as e:
        _prepare(s, tmp_path / "o")
    assert e.value.path.endswith("me_normal_front.png") and "alpha 0" in str(e.value)


def test_mask_from_the_maps_alpha_when_nothing_else(tmp_path):
    nf, nb, mask = _sphere(H, W)
    s = _image_folder(tmp_path, front=_icon_png(nf, mask.astype(float)), back=nb,
                      alpha=np.ones((H, W), bool))  # a fully opaque alpha outlines nothing
    prep = _prepare(s, tmp_path / "o")
    assert np.array_equal(read_mask(prep / "mask.png"), mask)


def test_fully_opaque_alpha_alone_is_no_mask(tmp_path):
    """A plain photo (issue 16): no mask.png, the body stage segments the person."""
    s = _image_folder(tmp_path, alpha=np.ones((H, W), bool))
    prep = _prepare(s, tmp_path / "o")
    assert not (prep / "mask.png").exists() and read_json(prep / "sample.json")["mask"] == "none"


def test_clean_normal_map_validates_its_arguments():
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        clean_normal_map(np.zeros((4, 4)), None, np.ones((4, 4), bool), "png")
    with pytest.raises(ValueError, match="encoding"):
        clean_normal_map(np.zeros((4, 4, 3)), None, np.ones((4, 4), bool), "tiff")


# --------------------------------------------------------------------------- resolution up front
def test_prepare_params_check_their_ranges():
    with pytest.raises(ValueError, match=r"prepare.resolution must be an integer >= 16.*got 10"):
        PrepareParams(resolution=10)
    with pytest.raises(ValueError, match=r"prepare.margin must be in \[0, 0.5\), got 0.6"):
        PrepareParams(margin=0.6)
    with pytest.raises(ValueError, match="prepare.fov_deg"):
        PrepareParams(projection="perspective", fov_deg=180.0)
    assert PrepareParams(resolution=16).resolution == 16


def test_small_resolution_is_a_config_error_before_any_task():
    with pytest.raises(ConfigError, match=r"prepare.resolution must be an integer >= 16.*got 8"):
        load_config(load_stages(), None, ["prepare.resolution=8"])
