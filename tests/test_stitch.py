"""Tests of the stitch stage: grid triangulation, discontinuities, components, alignment, the wrapper."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.camera import Camera
from pipeline.errors import InputError
from pipeline.io import read_json, read_ply, write_exr, write_json
from pipeline.stage import Inputs, Sample
from stages.stitch.align import align_back, back_in_front, contour_mask
from stages.stitch.grid_mesh import (discontinuous_faces, grid_faces, grid_faces_reference, small_component_faces,
                                     weight_breaks)
from stages.stitch.stage import StitchParams, run, stitch


# --------------------------------------------------------------------------- analytic inputs
def sphere_maps(n: int = 120, R: float = 50.0, center=(0.0, 0.0)):
    """Orthographic front/back heights of a sphere (pixel size 1), NaN outside."""
    cam = Camera(width=n, height=n, pixel_size=1.0)
    x, y = cam.pixel_xy()
    r2 = (x - center[0]) ** 2 + (y - center[1]) ** 2
    inside = r2 < R ** 2
    zf = np.where(inside, np.sqrt(np.maximum(R ** 2 - r2, 0.0)), np.nan)
    return cam, zf, -zf


def blobs_maps(n: int = 120, R: float = 22.0):
    """Two separate spheres side by side."""
    cam = Camera(width=n, height=n, pixel_size=1.0)
    x, y = cam.pixel_xy()
    zf = np.full((n, n), np.nan)
    for cx in (-28.0, 28.0):
        r2 = (x - cx) ** 2 + y ** 2
        z = np.sqrt(np.maximum(R ** 2 - r2, 0.0))
        zf = np.where(r2 < R ** 2, z, zf)
    return cam, zf, -zf


def torus_maps(n: int = 120, Rc: float = 35.0, r: float = 15.0):
    """A torus lying in the image plane (its hole faces the camera)."""
    cam = Camera(width=n, height=n, pixel_size=1.0)
    x, y = cam.pixel_xy()
    rho = np.hypot(x, y)
    q = r ** 2 - (rho - Rc) ** 2
    zf = np.where(q > 0, np.sqrt(np.maximum(q, 0.0)), np.nan)
    return cam, zf, -zf


# --------------------------------------------------------------------------- grid triangulation
def test_full_rectangle_triangle_count_and_orientation():
    H, W = 7, 11
    F = grid_faces(np.ones((H, W), bool))
    assert F.shape == (2 * (H - 1) * (W - 1), 3)
    cam = Camera(width=W, height=H, pixel_size=0.5)
    x, y = cam.pixel_xy()
    P = np.stack([x.ravel(), y.ravel(), np.zeros(H * W)], 1)
    n = np.cross(P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]])
    assert np.all(n[:, 2] > 0)                       # front winding faces the viewer (+z)
    # every interior edge in exactly two triangles, once in each direction
    e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    _, cnt = np.unique(e, axis=0, return_counts=True)
    assert cnt.max() == 2


def test_grid_faces_matches_reference_on_random_masks():
    rng = np.random.default_rng(0)
    for _ in range(5):
        mask = rng.random((9, 13)) < 0.7
        a = grid_faces(mask)
        b = grid_faces_reference(mask)
        assert len(a) == len(b)
        assert set(map(tuple, a.tolist())) == set(map(tuple, b.tolist()))   # same winding too
        assert np.all(mask.ravel()[a])


def test_grid_faces_bad_input():
    with pytest.raises(ValueError, match=r"mask must be \(H, W\) bool"):
        grid_faces(np.ones((4, 4), np.uint8))


def test_jump_rule_cuts_a_step_and_keeps_a_slope():
    H, W = 6, 10
    mask = np.ones((H, W), bool)
    F = grid_faces(mask)
    u = np.arange(W)[None, :].repeat(H, 0).astype(float)
    step = np.where(u >= 5, 20.0, 0.0)
    cut = discontinuous_faces(F, step, 1.0, jump=10.0)
    crosses = (F % W >= 5).any(1) & (F % W < 5).any(1)
    assert np.array_equal(cut, crosses)
    slope = 3.0 * u                                   # 3 pixels of depth per pixel: a steep but smooth surface
    assert not discontinuous_faces(F, slope, 1.0, jump=10.0).any()


def test_weight_rule_and_both():
    H, W = 5, 8
    F = grid_faces(np.ones((H, W), bool))
    wu = np.full((H, W), 0.5)
    wv = np.full((H, W), 0.5)
    wu[:, 3] = 0.0        # column 3 not differentiable to the right
    wu[:, 4] = 1.0        # column 4 not differentiable to the left
    cut_h, cut_v = weight_breaks(wu, wv)
    assert cut_h[:, 3].all() and cut_h.sum() == H and not cut_v.any()
    cut = discontinuous_faces(F, np.zeros((H, W)), 1.0, rule="weights", weights=(wu, wv))
    crosses = (F % W >= 4).any(1) & (F % W <= 3).any(1)
    assert np.array_equal(cut, crosses)
    # "both" also needs a depth jump: none here
    assert not discontinuous_faces(F, np.zeros((H, W)), 1.0, rule="both", weights=(wu, wv)).any()
    with pytest.raises(ValueError, match="needs the weights"):
        discontinuous_faces(F, np.zeros((H, W)), 1.0, rule="weights")


def test_small_components_match_pymeshlab():
    import pymeshlab

    mask = np.zeros((30, 30), bool)
    mask[2:20, 2:20] = True          # big
    mask[24:27, 3:6] = True          # 8 triangles
    mask[24:26, 20:29] = True        # 16 triangles
    F = grid_faces(mask)
    small = small_component_faces(F, 10)
    assert small.sum() == 8
    cam = Camera(width=30, height=30)
    x, y = cam.pixel_xy()
    V = np.stack([x.ravel(), y.ravel(), np.zeros(900)], 1)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(V, F.astype(np.int32)))
    ms.meshing_remove_connected_component_by_face_number(mincomponentsize=10)
    assert ms.current_mesh().face_number() == (~small).sum()


# --------------------------------------------------------------------------- alignment
def test_contour_alignment_recovers_offset_better_than_top():
    cam, zf, zb = sphere_maps(160, 70.0)
    zb = zb + 7.0                                     # the free constant of the back map
    c = align_back(zf, zb, "contour")
    t = align_back(zf, zb, "top")
    err_c = abs(c.components[0]["offset"] + 7.0)
    err_t = abs(t.components[0]["offset"] + 7.0)
    assert err_c < 0.01 * 70.0
    assert err_c < err_t


def test_contour_alignment_per_component():
    cam, zf, zb = blobs_maps()
    x, _ = cam.pixel_xy()
    zb = zb + np.where(x < 0, 3.0, -5.0)
    al = align_back(zf, zb, "contour")
    offs = sorted(c["offset"] for c in al.components)
    assert len(offs) == 2
    assert abs(offs[0] + 3.0) < 1.0 and abs(offs[1] - 5.0) < 1.0   # within a pixel each


def test_contour_mask_and_validation():
    m = np.zeros((5, 5), bool)
    m[1:4, 1:4] = True
    c = contour_mask(m)
    assert c.sum() == 8 and not c[2, 2]
    with pytest.raises(ValueError, match=r"height_back must be \(5, 5\) float"):
        align_back(np.zeros((5, 5)), np.zeros((4, 4)))
    with pytest.raises(ValueError, match="method must be"):
        align_back(np.zeros((5, 5)), np.zeros((5, 5)), "median")


def test_back_in_front_is_discarded_and_counted():
    cam, zf, zb = sphere_maps(100, 40.0)
    zb2 = zb.copy()
    zb2[50, 40:45] = zf[50, 40:45] + 10.0             # a few back points poke through the front
    assert back_in_front(zf, zb2).sum() == 5
    h = stitch(zf, zb2, cam, StitchParams(align="top"))
    assert h.stats["discarded_back"] >= 5
    assert h.stats["back"]["pixels"] == np.isfinite(zb).sum() - h.stats["discarded_back"]


def test_stitch_orientation_and_properties():
    cam, zf, zb = sphere_maps(100, 40.0)
    h = stitch(zf, zb - 3.0, cam, StitchParams(anchor="none"))     # the front keeps its frame
    n = np.cross(h.V[h.F[:, 1]] - h.V[h.F[:, 0]], h.V[h.F[:, 2]] - h.V[h.F[:, 0]])
    fs = h.side[h.F[:, 0]]
    c = h.V[h.F].mean(1)
    # outward: front faces point +z, back faces -z (on the whole, both point away from the centre)
    assert (n[fs == 0, 2] > 0).all() and (n[fs == 1, 2] < 0).all()
    assert (np.einsum("ij,ij->i", n, c) > 0).mean() > 0.99
    assert set(np.unique(h.side)) == {0, 1}
    v, u = np.divmod(h.pix, 100)
    assert np.allclose(h.V[h.side == 0, 2], zf[v[h.side == 0], u[h.side == 0]])


# --------------------------------------------------------------------------- the stage wrapper
def write_depth_folder(d, cam, zf, zb, weights=True):
    d.mkdir(parents=True, exist_ok=True)
    write_exr(d / "depth_front.exr", {"Z": zf})
    write_exr(d / "depth_back.exr", {"Z": zb})
    if weights:
        for s in ("front", "back"):
            w = np.full(zf.shape, 0.5, np.float32)
            write_exr(d / f"weights_{s}.exr", {"wu": w, "wv": w})
    write_json(d / "camera.json", cam.to_json())
    write_json(d / "log.json", {})
    return d


def test_stage_run_writes_holed(tmp_path):
    cam, zf, zb = sphere_maps(80, 30.0)
    d = write_depth_folder(tmp_path / "depth", cam, zf + 1.0, zb - 2.0)
    out = tmp_path / "out"
    out.mkdir()
    run(Inputs(Sample("t", "s"), {"depth": d}), StitchParams(discontinuity="both", preview=False), out)
    m = read_ply(out / "holed.ply")
    assert {"side", "pix_v", "pix_u"} <= set(m.vertex)
    js = read_json(out / "stitch.json")
    assert js["vertices"] == len(m.V) and js["anchor"]["rule"] == "fit" and not js["anchor"]["prior"]
    off = {c["side"]: c["offset"] for c in js["components"]}
    assert abs((off["back"] - off["front"]) - 3.0) < 0.5          # the back moved up by 3 against the front
    assert abs(np.max(m.V[:, 2]) + np.min(m.V[:, 2])) < 0.5       # no prior: the z range centred on 0
    assert (out / "camera.json").is_file()


def test_stage_run_bad_inputs(tmp_path):
    cam, zf, zb = sphere_maps(40, 15.0)
    d = write_depth_folder(tmp_path / "depth", cam, zf, zb, weights=False)
    (d / "depth_back.exr").unlink()
    with pytest.raises(InputError, match="depth_back.exr"):
        run(Inputs(Sample("t", "s"), {"depth": d}), StitchParams(preview=False), tmp_path)
    write_exr(d / "depth_back.exr", {"Z": zb[:-1]})
    with pytest.raises(InputError, match=r"depth_back.exr.*must be \(40, 40\)"):
        run(Inputs(Sample("t", "s"), {"depth": d}), StitchParams(preview=False), tmp_path)
    write_exr(d / "depth_back.exr", {"Z": zb})
    with pytest.raises(InputError, match="weights_front.exr"):
        run(Inputs(Sample("t", "s"), {"depth": d}), StitchParams(discontinuity="weights", preview=False), tmp_path)


def test_anchor_to_body_recovers_the_free_offset_per_piece():
    """Two blobs, each with its own wrong offset; a thinner body prior inside each fixes both,
    because clothing thickens front and back alike (the mid-surfaces agree)."""
    from stages.stitch.stage import anchor_to_body

    H, W = 60, 120
    v, u = np.mgrid[0:H, 0:W].astype(float)
    hf = np.full((H, W), np.nan)
    hb = np.full((H, W), np.nan)
    pf = np.full((H, W), np.nan)
    pb = np.full((H, W), np.nan)
    for cu, true_mid, wrong in ((30, 0.5, 0.2), (90, -0.3, -0.7)):
        r2 = ((u - cu) ** 2 + (v - 30) ** 2) / 25.0 ** 2
        inside, body = r2 < 1, r2 < 0.6
        t = np.sqrt(np.clip(1 - r2, 0, None))
        hf[inside] = true_mid + wrong + t[inside]          # both surfaces shifted by `wrong`
        hb[inside] = true_mid + wrong - t[inside]
        tb = np.sqrt(np.clip(0.6 - r2, 0, None))
        pf[body] = true_mid + 0.8 * tb[body]               # a thinner body at the true depth
        pb[body] = true_mid - 0.8 * tb[body]
    hf2, hb2, st = anchor_to_body(hf, hb, pf, pb)
    assert [round(p["shift"], 6) for p in st["pieces"]] == [-0.2, 0.7]
    ok = np.isfinite(hf)
    assert np.allclose(hf2[ok] - hf[ok], np.where(u[ok] < 60, -0.2, 0.7))
    assert np.allclose((hf2 - hb2)[ok], (hf - hb)[ok])     # thickness untouched
    # no prior overlap: nothing moves, and it says so
    hf3, _, st3 = anchor_to_body(hf, hb, np.full((H, W), np.nan), np.full((H, W), np.nan))
    assert np.array_equal(hf3[ok], hf[ok]) and st3["pieces"] == []


# --------------------------------------------------------------------------- key sets (issue 15)
def test_keysets_match_numpy():
    from stages.common.keysets import member, unique_inverse, unique_keys

    rng = np.random.default_rng(3)
    for n, hi in ((0, 5), (1, 5), (1000, 50), (5000, 10 ** 12)):
        a = rng.integers(0, hi, n)
        b = rng.integers(0, hi, max(n // 2, 1))
        assert np.array_equal(unique_keys(a), np.unique(a))
        u, inv = unique_inverse(a)
        u0, inv0 = np.unique(a, return_inverse=True)
        assert np.array_equal(u, u0) and np.array_equal(inv, inv0.ravel())
        assert np.array_equal(member(a, b), np.isin(a, b))
    a2 = rng.integers(0, 30, (40, 3))
    assert np.array_equal(member(a2, [1, 2, 3]), np.isin(a2, [1, 2, 3]))
    assert not member(a2, []).any()


def test_stage_run_centres_a_fitted_prior_like_no_prior(tmp_path):
    """A body prior that the body stage fitted (normals.json prior_source "fitted") fixes the
    offsets only relative to each other: with fitted_prior_depth="box" the z range comes out
    centred on 0 as without a prior, with "mean" halfway between that and the prior's depth, with
    "prior" at the prior's; a given prior keeps its own depth (here 6 units off)."""
    cam, zf, zb = sphere_maps(80, 30.0)
    d = write_depth_folder(tmp_path / "depth", cam, zf + 1.0, zb - 2.0)
    centres = {}
    for source, depth_mode in (("fitted", "box"), ("given", "box"), ("fitted", "prior"), ("fitted", "mean"),
                               ("fitted", "none")):
        n = tmp_path / f"normals_{source}_{depth_mode}"
        n.mkdir()
        write_exr(n / "prior_front.exr", {"Z": (zf + 6.0).astype(np.float32)})
        write_exr(n / "prior_back.exr", {"Z": (zb + 6.0).astype(np.float32)})
        write_json(n / "normals.json", {"source": "network", "prior_source": source})
        out = tmp_path / f"out_{source}_{depth_mode}"
        out.mkdir()
        run(Inputs(Sample("t", "s"), {"depth": d, "normals": n}),
            StitchParams(preview=False, fitted_prior_depth=depth_mode), out)
        js = read_json(out / "stitch.json")
        assert js["anchor"]["prior"] == (depth_mode != "none" or source == "given")
        assert ("fitted_prior" in js["anchor"]) == (depth_mode == "none")
        m = read_ply(out / "holed.ply")
        centres[(source, depth_mode)] = (float(np.max(m.V[:, 2]) + np.min(m.V[:, 2])) / 2, js["anchor"]["center"])
    assert abs(centres[("fitted", "box")][0]) < 0.25 and centres[("fitted", "box")][1] == "0 prior + 1 box"
    assert abs(abs(centres[("given", "box")][0]) - 6.0) < 0.5 and centres[("given", "box")][1] == "prior"
    assert abs(centres[("fitted", "prior")][0] - centres[("given", "box")][0]) < 1e-6
    assert abs(centres[("fitted", "mean")][0] - centres[("given", "box")][0] / 2) < 0.25   # halfway
    assert abs(centres[("fitted", "none")][0]) < 0.25 and centres[("fitted", "none")][1] == "box"   # as no prior


def test_stage_run_reads_the_prior_gap_and_names_a_bad_one(tmp_path):
    """prior_gap.exr beside the prior makes the gap's pixels layered (stitch.json's terms);
    one without the 'near' / 'far' channels is an error naming the file."""
    cam, zf, zb = sphere_maps(80, 30.0)
    d = write_depth_folder(tmp_path / "depth", cam, zf + 1.0, zb - 2.0)
    n = tmp_path / "normals"
    n.mkdir()
    write_exr(n / "prior_front.exr", {"Z": (zf - 1.0).astype(np.float32)})
    write_exr(n / "prior_back.exr", {"Z": (zb + 1.0).astype(np.float32)})
    write_json(n / "normals.json", {"source": "render"})
    params = StitchParams(preview=False, fit_layered_gap=5.0, fit_layered_tight=1e9)
    out = tmp_path / "plain"
    out.mkdir()
    run(Inputs(Sample("t", "s"), {"depth": d, "normals": n}), params, out)
    assert "layered" not in read_json(out / "stitch.json")["anchor"]["terms"]
    # a (made-up) gap of 20 units along every ray of the sphere's middle
    core = np.isfinite(zf) & (np.abs(zf) > 25.0)
    write_exr(n / "prior_gap.exr", {"near": np.where(core, 10.0, np.nan).astype(np.float32),
                                    "far": np.where(core, -10.0, np.nan).astype(np.float32)})
    out = tmp_path / "gap"
    out.mkdir()
    run(Inputs(Sample("t", "s"), {"depth": d, "normals": n}), params, out)
    anchor = read_json(out / "stitch.json")["anchor"]
    assert anchor["terms"]["layered"]["count"] == 2 * int(core.sum())
    assert anchor["layered_from"] == "the body prior's gaps"
    # a body fitted to the photo: its gaps are the fit's guess, not used unless fitted_layered
    write_json(n / "normals.json", {"source": "network", "prior_source": "fitted"})
    for fitted_layered in (False, True):
        out = tmp_path / f"fitted_{fitted_layered}"
        out.mkdir()
        run(Inputs(Sample("t", "s"), {"depth": d, "normals": n}),
            StitchParams(preview=False, fit_layered_gap=5.0, fit_layered_tight=1e9, fitted_layered=fitted_layered), out)
        anchor = read_json(out / "stitch.json")["anchor"]
        assert ("layered" in anchor["terms"]) == fitted_layered and anchor["prior"] is True
        assert anchor["layered_from"].startswith("not used") != fitted_layered
    write_json(n / "normals.json", {"source": "render"})
    write_exr(n / "prior_gap.exr", {"Z": np.zeros((80, 80), np.float32)})
    out = tmp_path / "bad"
    out.mkdir()
    with pytest.raises(InputError, match="prior_gap.exr.*'near' and 'far'"):
        run(Inputs(Sample("t", "s"), {"depth": d, "normals": n}), params, out)
