"""Keeping the completed strip inside the silhouette (stages/complete/silhouette.py) and the
``complete`` stage's ``silhouette_clamp``."""
from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.camera import Camera
from pipeline.io import read_ply, write_json, write_png, write_ply
from pipeline.stage import Inputs, Sample
from stages.complete.silhouette import PAD, clamp_to_silhouette, signed_distance
from stages.complete.stage import CompleteParams, complete_variants, run
from stages.complete.synthetic import band_sphere


def _pixels(cam, P):
    return cam.project(P)[0]


def test_camera_project_and_unproject_are_inverse_and_match_the_rays():
    ortho = Camera(width=40, height=30, pixel_size=0.01, center=(0.1, -0.2))
    persp = Camera(width=64, height=48, projection="perspective",
                   K=((90.0, 0.0, 30.0), (0.0, 95.0, 25.0), (0.0, 0.0, 1.0)))
    rng = np.random.default_rng(1)
    for cam in (ortho, persp):
        P = rng.normal(0, 0.2, (50, 3)) + (0.0, 0.0, -2.0)
        uv, depth = cam.project(P)
        assert np.allclose(cam.unproject(uv, depth), P)
        # a pixel centre projects to itself: the backprojected map at every pixel
        D = np.full((cam.height, cam.width), 1.5)
        Q = cam.backproject(D).reshape(-1, 3)
        v, u = np.mgrid[0:cam.height, 0:cam.width]
        got, dq = cam.project(Q)
        assert np.allclose(got, np.stack([u.ravel(), v.ravel()], 1)) and np.allclose(dq, 1.5)


def _signed_distance_reference(mask):
    """Brute force: at a pixel inside, half a pixel less the distance to the nearest pixel centre
    outside; at one outside, the distance to the nearest inside less half a pixel (the padded
    grid, as signed_distance)."""
    m = np.pad(mask, PAD)
    v, u = np.nonzero(np.ones_like(m))
    inside = np.argwhere(m)
    outside = np.argwhere(~m)
    out = np.zeros(m.shape)
    for a, b in zip(v, u):
        other = outside if m[a, b] else inside
        d = np.sqrt(((other - (a, b)) ** 2).sum(1)).min()
        out[a, b] = 0.5 - d if m[a, b] else d - 0.5
    return out


def test_signed_distance_matches_brute_force():
    rng = np.random.default_rng(3)
    mask = np.zeros((9, 11), bool)
    mask[2:7, 3:9] = True
    mask[rng.integers(0, 9, 6), rng.integers(0, 11, 6)] = True
    sdf = signed_distance(mask)
    assert np.allclose(sdf.values, _signed_distance_reference(mask))
    with pytest.raises(ValueError, match="no pixel set"):
        signed_distance(np.zeros((4, 4), bool))
    with pytest.raises(ValueError, match=r"must be \(H, W\)"):
        signed_distance(np.ones((2, 3, 4), bool))


def test_half_plane_points_move_exactly_to_the_margin_in_the_image_plane():
    cam = Camera(width=40, height=30, pixel_size=0.01)
    mask = np.zeros((30, 40), bool)
    mask[:, :20] = True                          # columns 0..19 inside: the outline at u = 19.5
    u = np.array([25.0, 22.3, 20.3, 19.8, 10.0, 30.0])
    V = np.stack([(u - 19.5) * 0.01, np.linspace(-0.1, 0.1, 6), np.array([0.3, -0.2, 0.1, 0.2, 0.0, 0.5])], axis=1)
    region = np.array([True, True, True, True, True, False])
    c = clamp_to_silhouette(V, region, mask, cam, margin=0.5)
    got_u = _pixels(cam, c.V)[:, 0]
    assert np.allclose(got_u[:3], 20.0, atol=1e-9)          # 19.5 + margin
    assert got_u[3] == pytest.approx(19.8)                   # within the margin
    assert got_u[4] == pytest.approx(10.0) and got_u[5] == pytest.approx(30.0)   # inside; not in region
    assert np.array_equal(c.V[3:], V[3:])
    assert np.allclose(c.V[:, 1], V[:, 1], atol=1e-12) and np.array_equal(c.V[:, 2], V[:, 2])   # rows, depths
    assert c.moved.tolist() == [True, True, True, False, False, False]
    assert c.outside_before == 3 and c.outside_after == 0
    assert c.max_excess_px == pytest.approx(5.0)


def test_disc_points_end_on_the_outline_and_inside_points_stay():
    n = 96
    cam = Camera(width=n, height=n, pixel_size=2.0 / n)
    x, y = cam.pixel_xy()
    R = 0.7
    mask = x ** 2 + y ** 2 <= R ** 2
    rng = np.random.default_rng(0)
    t = rng.uniform(0, 2 * np.pi, 400)
    r = rng.uniform(0.2, 0.95, 400)
    V = np.stack([r * np.cos(t), r * np.sin(t), rng.normal(0, 0.2, 400)], axis=1)
    c = clamp_to_silhouette(V, np.ones(400, bool), mask, cam, margin=0.5)
    rad = np.hypot(c.V[:, 0], c.V[:, 1])
    px = cam.pixel_size
    out = r * 1.0 > R + 0.5 * px + px             # clearly outside, with a pixel to spare
    assert out.sum() > 50 and c.moved[out].all()
    # on the outline: the disc's pixel edge lies within half a pixel of the true circle
    assert np.all(np.abs(rad[out] - (R + 0.5 * px)) < px)
    deep = r < R - 2 * px
    assert np.array_equal(c.V[deep], V[deep])
    assert np.array_equal(c.V[:, 2], V[:, 2])
    assert c.outside_after == 0


def test_perspective_points_keep_their_depth():
    K = ((100.0, 0.0, 31.5), (0.0, 100.0, 31.5), (0.0, 0.0, 1.0))
    cam = Camera(width=64, height=64, projection="perspective", K=K)
    mask = np.zeros((64, 64), bool)
    mask[:, :32] = True                          # the outline at u = 31.5: x = 0 at any depth
    V = np.array([[0.2, 0.05, -2.0], [0.05, -0.1, -1.0], [-0.3, 0.0, -3.0]])
    c = clamp_to_silhouette(V, np.ones(3, bool), mask, cam, margin=0.0)
    assert np.allclose(_pixels(cam, c.V)[:2, 0], 31.5, atol=1e-6)
    assert np.allclose(c.V[:2, 0], 0.0, atol=1e-8) and np.array_equal(c.V[:, 2], V[:, 2])
    assert np.allclose(_pixels(cam, c.V)[:2, 1], _pixels(cam, V)[:2, 1])   # along the row
    assert np.array_equal(c.V[2], V[2])
    with pytest.raises(ValueError, match="in front of the perspective camera"):
        clamp_to_silhouette(np.array([[0.0, 0.0, 1.0]]), np.ones(1, bool), mask, cam)


def test_clamp_validation():
    cam = Camera(width=8, height=6, pixel_size=0.1)
    mask = np.ones((6, 8), bool)
    V = np.zeros((3, 3))
    with pytest.raises(ValueError, match=r"V must be \(n, 3\)"):
        clamp_to_silhouette(np.zeros((3, 2)), np.ones(3, bool), mask, cam)
    with pytest.raises(ValueError, match=r"region must be \(3,\)"):
        clamp_to_silhouette(V, np.ones(4, bool), mask, cam)
    with pytest.raises(ValueError, match=r"mask must be \(6, 8\)"):
        clamp_to_silhouette(V, np.ones(3, bool), np.ones((8, 6), bool), cam)
    with pytest.raises(ValueError, match="margin must be"):
        clamp_to_silhouette(V, np.ones(3, bool), mask, cam, margin=-1)


def _band_view(h=0.4, n=64):
    """An orthographic camera along z over the band-cut unit sphere, and the outline of its two
    rims (the disc of radius sqrt(1 - h^2)): as in the pipeline, where the front and back maps
    end on the person's outline and the strip between them must not project past it."""
    cam = Camera(width=n, height=n, pixel_size=2.4 / n)
    x, y = cam.pixel_xy()
    return cam, x ** 2 + y ** 2 <= 1.0 - h ** 2


def test_variants_on_the_band_sphere_stay_inside_the_rims_outline():
    c = band_sphere(64, 32, 0.4)
    cam, mask = _band_view()
    p = CompleteParams(variants=("ours", "direct", "linear"), k=25)
    free = complete_variants(c.V, c.F, c.interpolated, CompleteParams(variants=("ours",), k=25,
                                                                      silhouette_clamp=False))[0]["ours"]
    out = complete_variants(c.V, c.F, c.interpolated, p, silhouette=(mask, cam))[0]
    sdf = signed_distance(mask)
    d_free, _ = sdf.sample(_pixels(cam, free.V[c.interpolated]))
    assert (d_free > 0.5).sum() > 0                # the edit bows past the outline ...
    for name in ("ours", "direct"):
        d, _ = sdf.sample(_pixels(cam, out[name].V[c.interpolated]))
        assert d.max() <= 0.5 + 1e-3, name         # ... and the clamp takes it back
        assert out[name].clamped["outside_after"] == 0
    assert out["linear"].clamped is None
    assert np.array_equal(out["ours"].V[~c.interpolated], c.V[~c.interpolated])
    moved = np.linalg.norm(out["ours"].V - free.V, axis=1)
    assert moved.max() > 0 and np.allclose(out["ours"].V[:, 2], free.V[:, 2])   # in the image plane only


def test_stage_clamps_with_the_normals_masks_and_says_so(tmp_path):
    c = band_sphere(64, 32, 0.4)
    cam, mask = _band_view()
    di, ds, dn = tmp_path / "interpolate", tmp_path / "stitch", tmp_path / "normals"
    for d in (di, ds, dn):
        d.mkdir()
    write_ply(di / "interpolated.ply", c.V, c.F, vertex={"interpolated": c.interpolated.astype(np.uint8)})
    write_json(di / "camera.json", cam.to_json())
    write_ply(ds / "holed.ply", c.holed_V, c.holed_F)
    half = mask.copy()
    half[:, : mask.shape[1] // 2] = False          # the union of the two masks is the silhouette
    write_png(dn / "mask_front.png", (mask & ~half).astype(np.uint8) * 255)
    write_png(dn / "mask_back.png", half.astype(np.uint8) * 255)
    p = CompleteParams(variants=("ours", "linear"), k=25, preview=False)
    out = tmp_path / "out"
    out.mkdir()
    run(Inputs(Sample("t", "sphere"), {"interpolate": di, "stitch": ds, "normals": dn}), p, out)
    log = json.loads((out / "complete.json").read_text())
    s = log["variants"]["ours"]["silhouette"]
    assert s["outside_before"] > 0 and s["outside_after"] == 0 and s["moved"] == s["outside_before"]
    assert "silhouette" not in log["variants"]["linear"]
    sdf = signed_distance(mask)
    d, _ = sdf.sample(_pixels(cam, read_ply(out / "ours" / "complete.ply").V[c.interpolated]))
    assert d.max() <= 0.5 + 1e-3
    # without the normals folder the stage goes on unclamped and says why
    out2 = tmp_path / "out2"
    out2.mkdir()
    run(Inputs(Sample("t", "sphere"), {"interpolate": di, "stitch": ds}), p, out2)
    s2 = json.loads((out2 / "complete.json").read_text())["variants"]["ours"]["silhouette"]
    assert s2["moved"] == 0 and "no masks" in s2["reason"]
    # a mask of another size is an error naming the file
    write_png(dn / "mask_back.png", np.zeros((10, 10), np.uint8))
    out3 = tmp_path / "out3"
    out3.mkdir()
    from pipeline.errors import InputError
    with pytest.raises(InputError, match="mask_back.png"):
        run(Inputs(Sample("t", "sphere"), {"interpolate": di, "stitch": ds, "normals": dn}), p, out3)


def test_a_point_between_two_outlines_stays_and_its_neighbours_move_to_the_nearer():
    cam = Camera(width=30, height=10, pixel_size=1.0)
    mask = np.zeros((10, 30), bool)
    mask[:, :10] = True                          # outline at u = 9.5
    mask[:, 19:] = True                          # and at u = 18.5: a gap of 9 px, its middle at u = 14
    u = np.array([14.0, 11.0, 17.0])
    V = np.stack([u - 14.5, np.zeros(3), np.zeros(3)], axis=1)       # x = u - (W - 1) / 2
    c = clamp_to_silhouette(V, np.ones(3, bool), mask, cam, margin=0.0)
    got = _pixels(cam, c.V)[:, 0]
    assert got[0] == pytest.approx(14.0)         # no direction there: stays
    assert got[1] == pytest.approx(9.5) and got[2] == pytest.approx(18.5)
    assert c.moved.tolist() == [False, True, True] and c.outside_after == 1
