"""Carving the space between two limbs (stages/complete/carve.py): the slab, the cut, the pixels,
and the stage with ``complete.carve``."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pipeline.camera import Camera
from pipeline.io import read_json, read_ply, write_exr, write_json, write_ply
from pipeline.stage import Inputs, Sample
from stages.complete.carve import carve_mesh, carve_pixels, gap_slab, union
from stages.complete.laplacian import is_watertight_manifold
from stages.complete.stage import CompleteParams, Variant, _carve_inputs, carve_variant, run


def _volume(V, F):
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def test_gap_slab_is_a_closed_outward_slab_of_the_pixels():
    cam = Camera(width=20, height=16, pixel_size=0.5)
    G = np.zeros((16, 20), bool)
    G[3:11, 4:15] = True                        # 8 x 11 pixels: 7 x 10 blocks of 0.5 x 0.5
    top, bottom = np.where(G, 2.0, np.nan), np.where(G, -1.0, np.nan)
    V, F = gap_slab(G, top, bottom, cam)
    assert is_watertight_manifold(F, len(V))
    assert _volume(V, F) == pytest.approx(7 * 10 * 0.25 * 3.0)      # positive: outward normals
    assert np.allclose(sorted(set(V[:, 2])), [-1.0, 2.0])
    empty = gap_slab(np.eye(16, 20, dtype=bool), top, bottom, cam)   # no 2 x 2 block
    assert len(empty[1]) == 0


def test_carve_mesh_cuts_a_slot_and_keeps_the_rest_exactly():
    box = trimesh.creation.box((2.0, 2.0, 2.0))
    box = box.subdivide().subdivide()
    cut = trimesh.creation.box((2.5, 1.0, 1.0))
    cut.apply_translation((0.75, 0.0, 0.0))    # x in [-0.5, 2]: a slot into the +x face
    c = carve_mesh(np.asarray(box.vertices), np.asarray(box.faces), np.asarray(cut.vertices), np.asarray(cut.faces))
    assert _volume(c.V, c.F) == pytest.approx(8.0 - 1.5, rel=1e-5)
    assert c.stats["genus"] == 0 and c.stats["shells"] == 1 and is_watertight_manifold(c.F, len(c.V))
    far = np.asarray(box.vertices)[:, 0] < -0.6    # untouched by the slot: come back bit for bit
    src = c.source[c.source >= 0]
    assert far[src].any() and np.array_equal(c.V[c.source >= 0], np.asarray(box.vertices)[src])
    # a cut wholly inside leaves a hollow shell, which is dropped: the box comes back whole
    inner = trimesh.creation.box((0.5, 0.5, 0.5))
    h = carve_mesh(np.asarray(box.vertices), np.asarray(box.faces), np.asarray(inner.vertices), np.asarray(inner.faces))
    assert h.stats["dropped_shells"] == 1 and _volume(h.V, h.F) == pytest.approx(8.0, rel=1e-5)
    with pytest.raises(ValueError, match="gap slab is not a closed manifold"):
        carve_mesh(np.asarray(box.vertices), np.asarray(box.faces), np.asarray(cut.vertices), np.asarray(cut.faces)[1:])
    half = inner.copy()
    half.apply_translation((-0.5, 0.0, 0.0))   # x in [-0.75, -0.25]: half of it inside the cut
    V, F = union([(np.asarray(cut.vertices), np.asarray(cut.faces)), (np.asarray(half.vertices), np.asarray(half.faces))])
    assert _volume(V, F) == pytest.approx(2.5 + 0.125 / 2, rel=1e-6)


def two_limbs(n=64, R=8.0, apart=20.0, skirt=0.0):
    """Pixel size 1: two horizontal cylinders one behind the other (a near and a far leg seen
    from the side); the mesh's maps are the limbs' own (``skirt`` > 0: a garment that far in
    front of and behind them)."""
    cam = Camera(width=n, height=n, pixel_size=1.0)
    x, y = cam.pixel_xy()
    a = np.sqrt(np.clip(R ** 2 - y ** 2, 0, None))
    on = (np.abs(y) < R) & (np.abs(x) < 25)
    nan = lambda z: np.where(on, z, np.nan)
    return cam, on, nan(apart + a + skirt), nan(-apart - a - skirt), nan(apart + a), nan(-apart - a), \
        nan(apart - a), nan(-apart + a)


def test_carve_pixels_cover_the_gap_reach_past_the_outline_and_spare_a_skirt():
    cam, on, zf, zb, first, last, near, far = two_limbs()
    G, top, bottom = carve_pixels(on, zf, zb, near, far, first, last, 1.0, margin=1.0, min_width=1.0,
                                  cloth=3.0, tight=2.0, ring=4.0, band=2.0)
    inner = on & (near - far - 2.0 >= 1.0)
    core = inner.copy()
    core[:, :] &= np.roll(inner, 1, 0) & np.roll(inner, -1, 0) & np.roll(inner, 1, 1) & np.roll(inner, -1, 1)
    assert G[core].all() and (G & ~on).any()                     # and past the outline, by the ring
    assert np.allclose(top[core], (near - 1.0)[core]) and np.allclose(bottom[core], (far + 1.0)[core])
    x, y = cam.pixel_xy()
    assert not G[np.abs(x) > 25 + 4 + 1].any()                   # never farther than the ring
    # the same limbs under a garment 6 units out: the space is the garment's, nothing is carved
    cam, on, zf, zb, first, last, near, far = two_limbs(skirt=6.0)
    G2, _, _ = carve_pixels(on, zf, zb, near, far, first, last, 1.0, margin=1.0, min_width=1.0, cloth=3.0,
                            ring=4.0, band=2.0)
    assert not G2.any()


def _two_limb_folders(tmp_path, gap_x):
    """interpolate / stitch / normals folders for a closed slab spanning two limbs (what
    interpolate makes of them: 0.50 x 0.16 x 0.56 m, 1 cm pixels), the body's gap (z from
    -0.12 to 0.12) over the pixels with x < ``gap_x``."""
    n, s = 64, 0.01
    cam = Camera(width=n, height=n, pixel_size=s)
    slab = trimesh.creation.box((0.50, 0.16, 0.56)).subdivide().subdivide()   # z in [-0.28, 0.28]
    V, F = np.asarray(slab.vertices), np.asarray(slab.faces)
    flags = (np.abs(V[:, 2]) < 0.279).astype(np.uint8)            # the side walls: "interpolated"
    di, ds, dn = tmp_path / "interpolate", tmp_path / "stitch", tmp_path / "normals"
    for d in (di, ds, dn):
        d.mkdir(exist_ok=True)
    write_ply(di / "interpolated.ply", V, F, vertex={"interpolated": flags, "side": np.where(flags > 0, 2, 0).astype(np.uint8)})
    write_json(di / "camera.json", cam.to_json())
    x, y = cam.pixel_xy()
    on = (np.abs(x) < 0.25) & (np.abs(y) < 0.08)
    gap = on & (x < gap_x)
    write_exr(dn / "prior_front.exr", {"Z": np.where(on, 0.28, np.nan).astype(np.float32)})
    write_exr(dn / "prior_back.exr", {"Z": np.where(on, -0.28, np.nan).astype(np.float32)})
    chans = {"near": np.where(gap, 0.12, np.nan), "far": np.where(gap, -0.12, np.nan)}
    for k in range(3):
        chans[f"near_{k}"] = chans["near"] if k == 0 else np.full((n, n), np.nan)
        chans[f"far_{k}"] = chans["far"] if k == 0 else np.full((n, n), np.nan)
    write_exr(dn / "prior_gap.exr", {c: a.astype(np.float32) for c, a in chans.items()})
    write_json(dn / "normals.json", {"source": "render"})
    return Inputs(Sample("t", "s"), {"interpolate": di, "stitch": ds, "normals": dn})


def _run_linear(inputs, out, **kw):
    out.mkdir()
    run(inputs, CompleteParams(variants=("linear",), carve_margin=0.01, preview=False, **kw), out)
    return read_ply(out / "linear" / "complete.ply"), read_json(out / "complete.json")["variants"]["linear"]


def test_stage_carves_the_slab_between_two_limbs(tmp_path):
    """The stage with ``carve``: a closed slab spanning two limbs joined at one end (x > 0.15,
    the torso) loses the space the body's gap shows; without the option it stays whole."""
    inputs = _two_limb_folders(tmp_path, gap_x=0.15)
    whole = 0.50 * 0.16 * 0.56
    m0, e0 = _run_linear(inputs, tmp_path / "plain")
    assert _volume(m0.V, m0.F) == pytest.approx(whole, rel=1e-6) and "carve" not in e0
    m, entry = _run_linear(inputs, tmp_path / "carved", carve=True)
    # the gap 0.12 - 0.01 .. -0.12 + 0.01 (0.22 deep) over most of the limbs' 0.40 x 0.16
    assert entry["carve"]["carved"] and entry["surface"]["watertight"] and entry["surface"]["components"] == 1
    assert entry["surface"]["genus"] == 0 and entry["surface"]["self_intersecting_faces"] == 0
    assert _volume(m.V, m.F) < whole - 0.8 * 0.22 * 0.16 * 0.35
    assert np.asarray(m.vertex["interpolated"]).any()
    # what the earlier steps did (the untangling, the silhouette clamp) stays with the carved mesh
    src = read_ply(tmp_path / "interpolate" / "interpolated.ply")
    var = Variant(src.V, src.F, src.vertex["interpolated"] > 0, np.zeros(0, np.int64), 1.0,
                  untangled={"rounds": 2}, clamped={"moved": 3})
    cut, info = carve_variant(var, _carve_inputs(inputs, tmp_path / "interpolate" / "camera.json"),
                              CompleteParams(carve_margin=0.01))
    assert info["carved"] and cut.untangled == {"rounds": 2} and cut.clamped == {"moved": 3}
    assert len(cut.V) != len(var.V) and cut.seconds >= 1.0


def test_stage_does_not_cut_a_limb_off(tmp_path):
    """A gap over the whole slab would cut it in two (the limbs joined by nothing but the
    strip): with carve_topology "keep" (default) the mesh stays uncarved and the log says why;
    with "any" the cut is made and the larger piece kept."""
    inputs = _two_limb_folders(tmp_path, gap_x=1.0)
    m, entry = _run_linear(inputs, tmp_path / "keep", carve=True)
    assert not entry["carve"]["carved"] and "cut a piece off" in entry["carve"]["reason"]
    assert _volume(m.V, m.F) == pytest.approx(0.50 * 0.16 * 0.56, rel=1e-6)
    m2, e2 = _run_linear(inputs, tmp_path / "any", carve=True, carve_topology="any")
    assert e2["carve"]["carved"] and e2["carve"]["dropped_m3"] > 0.01
    assert _volume(m2.V, m2.F) < 0.5 * 0.50 * 0.16 * 0.56
