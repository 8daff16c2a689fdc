"""The bundled ``synthetic`` dataset and its garment kernels (never builds the anny model)."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from pipeline.io import read_ply

ROOT = Path(__file__).resolve().parents[1]
HERE = ROOT / "data" / "synthetic"
MESHES = HERE / "meshes"
PEOPLE = [p["name"] for p in json.loads((HERE / "seeds.json").read_text())["people"]]


def _mesh(path: Path) -> trimesh.Trimesh:
    m = read_ply(path)
    return trimesh.Trimesh(m.V, m.F, process=False)


def test_seeds_list_every_bundled_person():
    clothed = {p.stem for p in MESHES.glob("*.ply") if not p.stem.endswith("_body")}
    assert len(PEOPLE) >= 6
    assert clothed == set(PEOPLE)
    for name in PEOPLE:
        assert (MESHES / f"{name}_body.ply").is_file(), f"{name} has no body prior"
        assert (HERE / "pictures" / f"{name}.png").is_file(), f"{name} has no picture"
    seeds = [p["seed"] for p in json.loads((HERE / "seeds.json").read_text())["people"]]
    assert all(isinstance(s, int) for s in seeds)


def test_total_size_at_most_30_mb():
    total = sum(p.stat().st_size for p in MESHES.iterdir() if p.is_file())
    assert total <= 30e6, f"meshes take {total / 1e6:.1f} MB"


def test_garment_kinds_all_present():
    kinds = set()
    for p in json.loads((MESHES / "summary.json").read_text()):
        kinds |= {g["kind"] for g in p["spec"]["garments"]}
    assert {"skirt", "dress", "trousers", "top"} <= kinds


@pytest.mark.parametrize("name", PEOPLE)
def test_person_is_a_closed_solid_around_its_body(name):
    clothed = _mesh(MESHES / f"{name}.ply")
    body = _mesh(MESHES / f"{name}_body.ply")
    for m in (clothed, body):
        assert m.is_watertight
        assert m.is_winding_consistent
        assert m.volume > 0.01                       # m^3: a person, outward normals
    assert len(trimesh.graph.connected_components(clothed.face_adjacency)) == 1
    # Metres, anny frame: +Z up (the head on top, centred), origin at the pelvis.
    height = np.ptp(clothed.vertices[:, 2])
    assert 1.3 < height < 2.2
    head = body.vertices[body.vertices[:, 2] > body.vertices[:, 2].max() - 0.15]
    assert abs(head[:, 0].mean()) < 0.05 and head[:, 2].min() > 0.4
    assert np.all(np.abs(body.vertices.mean(axis=0)) < 0.3)
    # Garments add volume; the naked body lies inside the clothed solid or on its surface.
    assert clothed.volume > 1.03 * body.volume
    inside = clothed.contains(body.vertices)
    near = cKDTree(clothed.vertices).query(body.vertices)[0] < 0.01
    assert np.mean(inside | near) >= 0.95
    assert (~near).sum() > 0.02 * len(near)        # some body really is covered by cloth


def test_standing_person_faces_minus_y():
    V = read_ply(MESHES / f"{PEOPLE[0]}_body.ply").V          # p00: A-pose, feet together
    soles = V[V[:, 2] < V[:, 2].min() + 0.04]
    assert soles[:, 1].min() < -0.1 and soles[:, 1].max() < 0.1   # the toes point to -Y


def test_summary_reports_genus_of_each_person():
    summary = {p["name"]: p for p in json.loads((MESHES / "summary.json").read_text())}
    assert set(summary) == set(PEOPLE)
    for name in PEOPLE[:2]:
        m = _mesh(MESHES / f"{name}.ply")
        assert summary[name]["clothed"]["genus"] == (2 - m.euler_number) // 2


# --------------------------------------------------------------------------- kernels
def test_generator_imports_without_anny():
    from data.synthetic import generate

    assert "anny" not in sys.modules
    spec = generate.random_spec(3)
    assert spec == generate.random_spec(3)
    assert spec != generate.random_spec(4)
    json.dumps(spec)
    assert {g["kind"] for g in spec["garments"]} <= set(generate.GARMENTS)


def test_rings_to_solid_is_a_cylinder():
    from data.synthetic.garments import rings_to_solid

    z = np.linspace(1.0, 0.0, 21)
    V, F = rings_to_solid(z, np.zeros((21, 2)), np.full((21, 256), 0.2))
    m = trimesh.Trimesh(V, F, process=False)
    assert m.is_watertight and m.is_winding_consistent
    assert m.volume == pytest.approx(np.pi * 0.2 ** 2 * 1.0, rel=1e-3)
    assert m.euler_number == 2


def test_fitted_solid_clears_a_cylinder_of_points():
    from data.synthetic.garments import fitted_solid

    rng = np.random.default_rng(0)
    t = rng.uniform(0, 2 * np.pi, 20000)
    pts = np.stack([0.1 * np.cos(t), 0.15 * np.sin(t), rng.uniform(-0.5, 0.5, t.size)], 1)
    V, F = fitted_solid(pts, 0.3, -0.3, margin=0.02, tuck=0.9)
    m = trimesh.Trimesh(V, F, process=False)
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0
    mid = V[np.abs(V[:, 2]) < 0.2]
    # Elliptical section 0.1 x 0.15 loosened by ~2 cm: every ring point outside the body.
    q = (mid[:, 0] / 0.1) ** 2 + (mid[:, 1] / 0.15) ** 2
    assert q.min() > 1.1
    assert np.abs(mid[:, 0]).max() == pytest.approx(0.12, abs=0.01)
    # The top ring is tucked inside the body (a waistband, no visible ledge).
    top = V[:-2][np.isclose(V[:-2, 2], 0.3)]           # the last two vertices: cap centres
    assert np.all((top[:, 0] / 0.1) ** 2 + (top[:, 1] / 0.15) ** 2 < 1.0)


def test_union_joins_overlapping_solids_into_one():
    from data.synthetic.garments import union

    a = trimesh.creation.box((1, 1, 1))
    b = trimesh.creation.box((1, 1, 1))
    b.apply_translation((0.5, 0.5, 0.5))
    V, F, source = union([(a.vertices, a.faces), (b.vertices, b.faces)])
    m = trimesh.Trimesh(V, F, process=False)
    assert m.is_watertight and m.volume == pytest.approx(2 - 0.125, rel=1e-5)
    assert set(np.unique(source)) == {0, 1}
    with pytest.raises(ValueError, match="manifold"):
        union([(a.vertices, a.faces[:-1])])
