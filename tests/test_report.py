"""The per-dataset report: tables, flat metrics, pictures and a valid index.html."""
from __future__ import annotations

import csv
import json
from html.parser import HTMLParser

import numpy as np
import pytest

from pipeline.io import write_json, write_png
from stages.evaluate.report import build_report

NUMBERS = {  # sample -> variant -> (chamfer, p2s, normal)
    "a": {"ours": (1.0, 2.0, 0.01), "poisson": (3.0, 4.0, 0.05)},
    "b": {"ours": (2.0, 3.0, 0.02), "poisson": (5.0, 5.0, 0.07)},
    "c": {"ours": (6.0, 7.0, 0.06), "poisson": (4.0, 6.0, 0.03)},
}


class _Links(HTMLParser):
    def __init__(self):
        super().__init__()
        self.stack, self.links, self.errors = [], [], []

    VOID = {"meta", "img", "br", "hr", "link", "input"}

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.links.append(a.get("src"))
            if not a.get("alt"):
                self.errors.append("img without alt")
        if tag == "a":
            self.links.append(a.get("href"))
        if tag not in self.VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"unbalanced </{tag}> (open: {self.stack[-3:]})")
        else:
            self.stack.pop()


def _entries(tmp_path, registration="none"):
    entries = []
    for name, variants in NUMBERS.items():
        d = tmp_path / "cache" / name / "evaluate"
        d.mkdir(parents=True)
        write_json(d / "metrics.json", {
            "sample": name, "dataset": "synthetic", "ground_truth": True,
            "protocol": {"n_samples": 1000, "seed": 0, "image_size": 512, "registration": registration},
            "variants": {v: {"chamfer_cm": c, "p2s_cm": p, "s2p_cm": 2 * c - p, "normal": n, "vertices": 10,
                             "registration": registration} for v, (c, p, n) in variants.items()},
            "stage_times": {"prepare": {"wall_s": 1.0, "peak_mb": 100.0}, "depth": {"wall_s": 3.0, "peak_mb": 500.0}}})
        write_json(d / "meta.json", {"stage": "evaluate", "wall_s": 2.0, "peak_mb": 50.0})
        write_png(d / "views.png", np.full((8, 8, 3), 128, np.uint8))
        write_png(d / "error.png", np.full((8, 8, 3), 64, np.uint8))
        entries.append({"sample": name, "dirs": {"evaluate": d}})
    entries.append({"sample": "failed", "dirs": {"prepare": tmp_path / "nowhere"}})
    return entries


def test_report_tables_and_flat_metrics(tmp_path):
    out = tmp_path / "report"
    text = build_report("synthetic", _entries(tmp_path), out)
    for f in ("summary.csv", "summary.md", "metrics.json", "bars.png", "index.html"):
        assert (out / f).is_file(), f
    rows = list(csv.DictReader(open(out / "summary.csv")))
    assert len(rows) == 6 and {r["variant"] for r in rows} == {"ours", "poisson"}
    flat = json.loads((out / "metrics.json").read_text())
    assert all(not isinstance(v, (dict, list)) for v in flat.values())
    assert flat["samples"] == 3 and flat["registration"] == "none"
    assert flat["ours_chamfer_cm_mean"] == pytest.approx(3.0)
    assert flat["ours_chamfer_cm_median"] == pytest.approx(2.0)
    assert flat["poisson_p2s_cm_median"] == pytest.approx(5.0)
    assert flat["poisson_normal_mean"] == pytest.approx(0.05)
    # Table 1 shape: rows Chamfer / P2S / Normal, the variants as columns, mean and median side by side
    lines = [ln for ln in text.splitlines() if ln.startswith("|")]
    assert lines[0].split("|")[2:6] == [" ours mean ", " ours median ", " poisson mean ", " poisson median "]
    assert [ln.split("|")[1].strip() for ln in lines[2:]] == ["Chamfer (cm)", "P2S (cm)", "Normal"]
    assert "3.000" in lines[2] and "2.000" in lines[2]
    md = (out / "summary.md").read_text()
    assert "no registration" in md and "failed" in md and "| depth | 3.00 | 500 | 3 |" in md
    assert "| evaluate | 2.00 | 50 | 3 |" in md


def test_index_html_is_valid_and_every_link_exists(tmp_path):
    out = tmp_path / "report"
    build_report("synthetic", _entries(tmp_path), out)
    p = _Links()
    p.feed((out / "index.html").read_text())
    p.close()
    assert p.errors == [] and p.stack == []
    imgs = [x for x in p.links if x.endswith(".png")]
    assert "bars.png" in imgs and len(imgs) == 1 + 2 * 3
    for link in p.links:
        assert (out / link).is_file(), link


def test_icp_runs_are_labelled(tmp_path):
    out = tmp_path / "report"
    text = build_report("cape", _entries(tmp_path, registration="icp"), out)
    assert "ICP-registered" in text
    assert "ICP-registered" in (out / "summary.md").read_text()
    assert "ICP-registered" in (out / "index.html").read_text()
    assert json.loads((out / "metrics.json").read_text())["registration"] == "icp"


# --------------------------------------------------------------------------- which normals (issue 12)
def _with_normals(tmp_path, source, scale=1.0, warn=False):
    entries = _entries(tmp_path)
    label = {"network": "network normals from the image (w.pt 0123456789ab)",
             "render": "ground-truth normals (rendered from the scan; upper bound)"}[source]
    for e in entries:
        if "evaluate" not in e["dirs"]:
            continue
        p = e["dirs"]["evaluate"] / "metrics.json"
        m = json.loads(p.read_text())
        m["normals"] = {"source": source, "label": label}
        if source == "network":
            m["normals"]["checkpoint_sha256"] = "0123456789ab" + "0" * 52
        for v in m["variants"].values():
            v["chamfer_cm"] *= scale
        if warn:
            m["warnings"] = ["ground truth is not watertight (4 boundary edges, 1 components)"]
        p.write_text(json.dumps(m))
    return entries


def test_report_says_which_normals_every_number_rests_on(tmp_path):
    out = tmp_path / "r"
    text = build_report("synthetic", _with_normals(tmp_path, "network", warn=True), out)
    assert "network normals from the image (w.pt 0123456789ab)" in text
    assert "network normals from the image" in (out / "summary.md").read_text()
    assert "From the image" in (out / "index.html").read_text()
    rows = list(csv.DictReader(open(out / "summary.csv")))
    assert {r["normals"] for r in rows} == {"network"} and rows[0]["checkpoint_sha256"].startswith("0123456789ab")
    flat = json.loads((out / "metrics.json").read_text())
    assert flat["normals_source"] == "network" and flat["checkpoint_sha256"].startswith("0123456789ab")
    assert "not watertight" in text and "not watertight" in (out / "index.html").read_text()
    assert len(json.loads((out / "sources.json").read_text())["sources"]) == 1


def test_report_puts_the_image_run_beside_the_oracle_run(tmp_path):
    first = tmp_path / "r1"
    build_report("synthetic", _with_normals(tmp_path / "a", "network", scale=3.0), first)
    carried = json.loads((first / "sources.json").read_text())["sources"]
    out = tmp_path / "r2"
    text = build_report("synthetic", _with_normals(tmp_path / "b", "render"), out, carried=carried)
    md = (out / "summary.md").read_text()
    assert md.index("From the image") < md.index("Ground-truth normals (upper bound)")
    assert "From the image" in text and "Ground-truth normals (upper bound)" in text
    flat = json.loads((out / "metrics.json").read_text())
    assert flat["normals_source"] == "render"
    assert flat["network_ours_chamfer_cm_mean"] == pytest.approx(3.0 * flat["render_ours_chamfer_cm_mean"])
    assert all(not isinstance(v, (dict, list)) for v in flat.values())
    page = (out / "index.html").read_text()
    assert page.count('<div><h3>') == 2
    p = _Links()
    p.feed(page)
    assert not p.errors
    # a rerun of the same source replaces its own summary, never duplicates it
    again = tmp_path / "r3"
    build_report("synthetic", _with_normals(tmp_path / "c", "render"), again,
                 carried=json.loads((out / "sources.json").read_text())["sources"])
    assert [d["source"] for d in json.loads((again / "sources.json").read_text())["sources"]] == ["network", "render"]


def test_report_covers_every_fresh_sample_whatever_only_selected(tmp_path):
    """``--only`` runs a subset; the dataset's report still shows all samples whose evaluation is
    fresh under the same parameters (issue 13 item 3)."""
    from data.adapters import open_dataset
    from pipeline.cache import Cache
    from pipeline.cli import _report
    from pipeline.config import load_config
    from pipeline.runner import make_plan
    from pipeline.stage import load_stages

    stages = load_stages()
    params = load_config(stages, None, [])
    adapter = open_dataset("synthetic")
    samples = adapter.samples()[:3]
    cache = Cache(tmp_path / "cache")
    plan = make_plan(stages, params, samples, cache, adapter.name)
    for t in plan.tasks.values():           # pretend all three samples were built and evaluated
        d = cache.artifact(t.stage, t.key)
        d.mkdir(parents=True)
        write_json(d / "meta.json", {"stage": t.stage, "wall_s": 1.0, "peak_mb": 10.0})
        if t.stage == "evaluate":
            write_json(d / "metrics.json", {"sample": t.sample.name, "protocol": {"registration": "none"},
                                            "normals": {"source": "network", "label": "network normals"},
                                            "variants": {"ours": {"chamfer_cm": 1.0, "p2s_cm": 1.0, "normal": 0.01}}})
    only = make_plan(stages, params, samples[:1], cache, adapter.name)   # as after --only <first>
    adapter.samples = lambda: samples                                     # the dataset: these three
    _report(only, cache, adapter, tmp_path / "reports", stages, params)
    rows = list(csv.DictReader(open(tmp_path / "reports" / adapter.name / "summary.csv")))
    assert sorted({r["sample"] for r in rows}) == sorted(s.name for s in samples)


def test_report_says_whose_views_the_numbers_come_from(tmp_path):
    entries = _with_normals(tmp_path, "network")
    for e in entries:
        if "evaluate" in e["dirs"]:
            p = e["dirs"]["evaluate"] / "metrics.json"
            m = json.loads(p.read_text())
            m["views"] = "icon"
            p.write_text(json.dumps(m))
    text = build_report("cape", entries, tmp_path / "r")
    assert "the benchmark's own renders and cameras" in text
    assert "rendered by prepare" in build_report("synthetic", _with_normals(tmp_path / "x", "network"), tmp_path / "s")


# --------------------------------------------------------------------------- the reconstruction (issue 17 item 6)
def _box_ply(folder, extents=(0.4, 1.6, 0.2)):
    import trimesh

    from pipeline.io import write_ply

    box = trimesh.creation.box(extents=extents)
    (folder / "ours").mkdir(parents=True)
    write_ply(folder / "ours" / "complete.ply", box.vertices, box.faces)


def _with_meshes(tmp_path, truth=True):
    """Entries whose samples also have complete/ours/complete.ply (a box, camera frame), and
    without ground truth: metrics without variants plus prepare's image and normals' preview."""
    entries = [e for e in _entries(tmp_path) if "evaluate" in e["dirs"]]
    for k, e in enumerate(entries):
        d = tmp_path / "cache" / e["sample"] / f"complete{k:02d}"
        _box_ply(d)
        e["dirs"]["complete"] = d
        if not truth:
            p = e["dirs"]["evaluate"] / "metrics.json"
            m = json.loads(p.read_text())
            m.update(variants={}, ground_truth=False, protocol={})
            p.write_text(json.dumps(m))
            for f in ("views.png", "error.png"):
                (e["dirs"]["evaluate"] / f).unlink()
            for stage, name in (("prepare", "image.png"), ("normals", "preview.png")):
                sd = tmp_path / "cache" / e["sample"] / stage
                sd.mkdir()
                write_png(sd / name, np.full((8, 8, 3), 200, np.uint8))
                e["dirs"][stage] = sd
    return entries


def test_report_shows_every_samples_reconstruction_front_and_side(tmp_path):
    out = tmp_path / "report"
    build_report("synthetic", _with_meshes(tmp_path), out)
    from pipeline.io import read_png

    page = (out / "index.html").read_text()
    p = _Links()
    p.feed(page)
    assert p.errors == [] and p.stack == []
    meshes = sorted(x for x in p.links if "/mesh-" in x)
    assert [m.split("/")[1] for m in meshes] == ["a", "b", "c"] and all(m.endswith("-ours.png") for m in meshes)
    assert "reconstruction (ours): front | side" in page
    img = read_png(out / meshes[0])
    assert img.shape == (256, 2 * 256 + 4, 3)
    front, side = img[:, :256], img[:, 260:]
    width = lambda t: int((t < 250).any(axis=(0, 2)).sum())      # columns the box covers
    assert width(front) > 1.5 * width(side) > 0                      # 0.4 wide, 0.2 deep
    for link in p.links:
        assert (out / link).is_file(), link


def test_renders_are_reused_while_the_complete_key_is_the_same(tmp_path, monkeypatch):
    import stages.evaluate.report as R

    entries = _with_meshes(tmp_path)
    first = tmp_path / "r1"
    build_report("synthetic", entries, first)

    def no_drawing(*a, **k):
        raise AssertionError("drawn again although the reconstruction did not change")

    monkeypatch.setattr(R, "mesh_views", no_drawing)
    second = tmp_path / "r2"
    build_report("synthetic", entries, second, previous=first)
    got = sorted(p.relative_to(second) for p in second.rglob("mesh-*.png"))
    assert got == sorted(p.relative_to(first) for p in first.rglob("mesh-*.png")) and len(got) == 3
    assert all((second / g).read_bytes() == (first / g).read_bytes() for g in got)


def test_a_dataset_without_ground_truth_gets_a_page_of_reconstructions(tmp_path):
    out = tmp_path / "report"
    text = build_report("images:/photos", _with_meshes(tmp_path, truth=False), out)
    assert "3 samples reconstructed, no ground truth" in text
    assert "0 samples" not in text and "seed ?" not in text and "|" not in text
    page = (out / "index.html").read_text()
    assert "Mean and median" not in page and "0 samples" not in page and "seed ?" not in page
    p = _Links()
    p.feed(page)
    assert p.errors == [] and p.stack == []
    for name in ("a", "b", "c"):
        got = {x.split("/")[-1].split("-")[0] for x in p.links if x.startswith(f"samples/{name}/")}
        assert got == {"image.png", "normals.png", "mesh"}, (name, got)
    for link in p.links:
        assert (out / link).is_file(), link
    md = (out / "summary.md").read_text()
    assert "no ground truth" in md and "| Chamfer" not in md
