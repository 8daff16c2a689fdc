"""Tests of the interpolate stage: closed, manifold, consistently oriented, right genus."""
from __future__ import annotations

import glob
import os

import numpy as np
import pytest

from pipeline.camera import Camera
from pipeline.errors import InputError
from pipeline.io import read_json, read_ply, write_json, write_ply
from pipeline.stage import Inputs, Sample
from stages.interpolate.bridge import closed_manifold_report, close_holed, harmonic_fill, split_pinches
from stages.interpolate.stage import InterpolateParams, holed_to_maps, run as run_interpolate
from stages.stitch.grid_mesh import grid_faces
from stages.stitch.stage import StitchParams, run as run_stitch, stitch
from tests.test_stitch import blobs_maps, sphere_maps, torus_maps, write_depth_folder


def close(cam, zf, zb, sp=StitchParams(), **kw):
    h = stitch(zf, zb, cam, sp)
    m = holed_to_maps(h.V, h.F, h.side, h.pix // cam.width, h.pix % cam.width, (cam.height, cam.width))
    return close_holed(m.height_front, m.height_back, m.faces_front, m.faces_back, cam, **kw)


def topology(V, F):
    """(closed & oriented, vertex-manifold, components, list of per-component genus, volume)."""
    import trimesh
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    rep = closed_manifold_report(F)
    ok = rep["unpaired"] == 0 and rep["repeated"] == 0
    tm = trimesh.Trimesh(V, F, process=False)
    ok = ok and tm.is_watertight and tm.is_winding_consistent
    n = len(V)
    g = coo_matrix((np.ones(3 * len(F)), (F.ravel(), F[:, [1, 2, 0]].ravel())), shape=(n, n))
    nc, lab = connected_components(g, directed=False)
    genus = []
    for c in range(nc):
        fc = F[lab[F[:, 0]] == c]
        nv = len(np.unique(fc))
        ne = len(fc) * 3 // 2
        genus.append((2 - (nv - ne + len(fc))) // 2)
    # vertex-manifold: around each vertex its faces form one fan (faces = incident edges count)
    e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    ue = np.unique(e, axis=0)
    deg_e = np.bincount(ue.ravel(), minlength=n)
    deg_f = np.bincount(F.ravel(), minlength=n)
    vman = bool(np.all(deg_e == deg_f))                 # closed fan: as many edges as faces (one cycle)
    return ok, vman, nc, genus, float(tm.volume)


def test_sphere_closed_within_two_percent_hausdorff():
    import trimesh

    R = 80.0
    cam, zf, zb = sphere_maps(180, R)
    c = close(cam, zf + 4.0, zb - 9.0)               # free offsets on both maps
    ok, vman, nc, genus, vol = topology(c.V, c.F)
    assert ok and vman and nc == 1 and genus == [0] and vol > 0
    # stitch's default fit puts the back against the front at the silhouette and, with no body
    # prior, centres the z range on 0: the sphere comes back where it was
    V = c.V
    d_mesh = np.abs(np.linalg.norm(V, axis=1) - R).max()
    rng = np.random.default_rng(0)
    S = rng.normal(size=(1500, 3))
    S = R * S / np.linalg.norm(S, axis=1, keepdims=True)
    _, d_s, _ = trimesh.proximity.closest_point(trimesh.Trimesh(V, c.F, process=False), S)
    assert max(d_mesh, d_s.max()) < 0.02 * R
    # the set p: strip rows are flagged, the surfaces are not (nothing was filled here)
    assert c.interpolated[c.side == 2].all() and not c.interpolated[c.side == 0].any()
    assert c.stats["boundary_loops"] == 1 and c.rows >= 1


def test_torus_has_genus_one():
    cam, zf, zb = torus_maps()
    c = close(cam, zf, zb + 2.0)
    ok, vman, nc, genus, vol = topology(c.V, c.F)
    assert ok and vman and nc == 1 and genus == [1] and vol > 0
    assert c.stats["boundary_loops"] == 2


def test_two_blobs_give_two_closed_components():
    cam, zf, zb = blobs_maps()
    x, _ = cam.pixel_xy()
    c = close(cam, zf, zb + np.where(x < 0, 3.0, -5.0))
    ok, vman, nc, genus, vol = topology(c.V, c.F)
    assert ok and vman and nc == 2 and genus == [0, 0] and vol > 0


def slab(mask, thick=6.0):
    zf = np.where(mask, thick / 2, np.nan)
    return zf, -zf


def test_one_pixel_necks_and_pinches():
    n = 40
    cam = Camera(width=n, height=n)
    m = np.zeros((n, n), bool)
    m[5:15, 5:15] = True
    m[5:15, 25:35] = True
    m[10, 15:25] = True                 # a one-pixel-wide neck: no area, it vanishes
    m[20:31, 5:15] = True               # two blocks whose only common point is the pixel (30, 15):
    m[30:38, 16:24] = True              # its triangles form two fans (a pinch vertex)
    m[30, 15] = True
    zf, zb = slab(m)
    c = close(cam, zf, zb, StitchParams(min_faces=5), min_faces=5)
    ok, vman, nc, genus, vol = topology(c.V, c.F)
    assert ok and vman and all(g == 0 for g in genus) and vol > 0
    assert nc == 4                     # the neck carries no triangle; the pinch is split
    assert c.stats["pinch_copies"] >= 1


def test_concave_contour_and_inner_hole_with_a_step():
    n = 60
    cam = Camera(width=n, height=n)
    m = np.zeros((n, n), bool)
    m[5:55, 5:55] = True
    m[20:40, 30:55] = False             # a deep concave notch (a "C")
    m[10:16, 10:16] = False             # an inner hole: genus 1
    zf, zb = slab(m, 10.0)
    zf[25:35, 5:20] += 30.0             # an "arm" in front of the body: a depth step, cut by stitch
    c = close(cam, zf, zb)
    ok, vman, nc, genus, vol = topology(c.V, c.F)
    assert ok and vman and nc == 1 and genus == [1] and vol > 0
    assert c.stats["tear_vertices"] > 0 and c.interpolated[c.side == 3].all()


def test_discarded_back_points_are_filled_and_flagged():
    cam, zf, zb = sphere_maps(100, 40.0)
    zb = zb.copy()
    zb[45:55, 45:55] = zf[45:55, 45:55] + 5.0        # back in front of front: discarded by stitch
    c = close(cam, zf, zb, StitchParams(align="top"))
    ok, vman, nc, genus, vol = topology(c.V, c.F)
    assert ok and vman and genus == [0]
    assert c.stats["filled_back"] >= 100
    filled = c.interpolated & (c.side == 1)
    assert filled.sum() == c.stats["filled_back"]
    front_z = np.full(100 * 100, np.nan)
    front_z[c.pix[c.side == 0]] = c.V[c.side == 0, 2]
    assert np.all(c.V[filled, 2] <= front_z[c.pix[filled]] + 1e-9)   # filled back stays behind the front


def test_harmonic_fill_reproduces_linear_functions():
    n = 20
    mask = np.ones((n, n), bool)
    T = grid_faces(mask)
    v, u = np.mgrid[0:n, 0:n]
    lin = 2.0 * u - 0.5 * v + 3.0
    known = np.ones((n, n), bool)
    known[5:12, 6:15] = False
    out = harmonic_fill(np.where(known, lin, np.nan), known, T, np.zeros((n, n)))
    assert np.allclose(out, lin, atol=1e-8)


def test_split_pinches_counts_copies():
    m = np.zeros((12, 12), bool)
    m[1:6, 1:5] = True                   # rows 1..5, columns 1..4
    m[5:10, 6:10] = True                 # rows 5..9, columns 6..9
    m[5, 5] = True                       # the one pixel both blocks' triangles use: two fans
    T = grid_faces(m)
    Tc, copy_of = split_pinches(T)
    assert len(copy_of) == len(np.unique(T)) + 1
    assert np.array_equal(copy_of[Tc], T)


def test_failures_are_clear():
    cam = Camera(width=10, height=10)
    z = np.full((10, 10), np.nan)
    z[2:4, 2:4] = 1.0
    with pytest.raises(ValueError, match="no piece of the silhouette"):
        close_holed(z, z - 1, np.zeros((0, 3), int), np.zeros((0, 3), int), cam)
    with pytest.raises(ValueError, match=r"must be \(10, 10\) like the camera"):
        close_holed(z[:5], z[:5], np.zeros((0, 3), int), np.zeros((0, 3), int), cam)
    with pytest.raises(ValueError, match="join a front and a back vertex"):
        holed_to_maps(np.zeros((3, 3)), np.array([[0, 1, 2]]), np.array([0, 0, 1]), np.array([0, 0, 1]),
                      np.array([0, 1, 0]), (4, 4))


def test_stage_pipeline_and_bad_holed(tmp_path):
    cam, zf, zb = torus_maps(80, 24.0, 10.0)
    d = write_depth_folder(tmp_path / "depth", cam, zf, zb)
    s_out, i_out = tmp_path / "stitch", tmp_path / "interp"
    s_out.mkdir()
    i_out.mkdir()
    sample = Sample("t", "s")
    run_stitch(Inputs(sample, {"depth": d}), StitchParams(), s_out)
    run_interpolate(Inputs(sample, {"stitch": s_out}), InterpolateParams(), i_out)
    m = read_ply(i_out / "interpolated.ply")
    assert m.vertex["interpolated"].dtype == np.uint8 and m.vertex["interpolated"].any()
    ok, vman, nc, genus, vol = topology(m.V, m.F)
    assert ok and genus == [1]
    js = read_json(i_out / "interpolate.json")
    assert js["boundary_loops"] == 2 and js["vertices"] == len(m.V) and js["rows"] >= 1
    assert (s_out / "holed.png").stat().st_size > 0 and (i_out / "interpolated.png").stat().st_size > 0
    # a holed.ply without the pixel properties
    bad = tmp_path / "bad"
    bad.mkdir()
    write_ply(bad / "holed.ply", m.V, m.F)
    write_json(bad / "camera.json", cam.to_json())
    with pytest.raises(InputError, match=r"holed.ply.*pix_v"):
        run_interpolate(Inputs(sample, {"stitch": bad}), InterpolateParams(preview=False), tmp_path / "x")


MESHES = sorted(p for p in glob.glob(os.path.join(os.path.dirname(__file__), "..", "data", "synthetic", "meshes",
                                                  "*.ply")) if not p.endswith("_body.ply"))


@pytest.mark.slow
@pytest.mark.skipif(not MESHES, reason="no synthetic meshes")
@pytest.mark.parametrize("path", MESHES, ids=[os.path.basename(p) for p in MESHES])
def test_every_synthetic_person_closes(path):
    from pipeline.io import load_mesh
    from stages.common.render import Renderer

    m = load_mesh(path)
    cam = Camera.look_from_front(256, 256, m.V.min(0), m.V.max(0))
    r = Renderer(m.V, m.F).render(cam)
    c = close(cam, r.depth_front.astype(float) + 0.1, r.depth_back.astype(float) - 0.3)
    ok, vman, nc, genus, vol = topology(c.V, c.F)
    assert ok and vman and vol > 0
    assert nc >= 1 and sum(genus) == c.stats["boundary_loops"] - nc


def test_zipper_matches_its_reference():
    from stages.interpolate.strip import zipper, zipper_reference

    rng = np.random.default_rng(0)
    na, nb = rng.integers(1, 12, 60), rng.integers(1, 12, 60)
    na[:3], nb[:3] = (1, 4, 7), (1, 4, 2)                   # equal counts give the regular grid
    pair, ia, ib, adv = zipper(na, nb)
    for e in range(60):
        got = [("A" if a else "B", int(i), int(j)) for a, i, j in zip(adv[pair == e], ia[pair == e], ib[pair == e])]
        assert got == zipper_reference(int(na[e]), int(nb[e]))
        assert len(got) == na[e] + nb[e] + 2
    assert zipper_reference(1, 1) == [("A", 0, 0), ("B", 1, 0), ("A", 1, 1), ("B", 2, 1)]


def test_soft_thickness_is_a_smooth_increasing_floor():
    from stages.interpolate.bridge import soft_thickness

    g = np.linspace(-3.0, 10.0, 2001)
    t = soft_thickness(g, 0.5)
    assert np.all(t > 0.5) and np.all(np.diff(t) > 0)            # above the floor, strictly increasing
    assert np.allclose(t[g > 6], g[g > 6], atol=0.5 * np.exp(-10))  # the gap itself where it is large


def test_outward_normals_of_a_square_and_pinch_separation():
    from stages.interpolate.bridge import separate_pinches, split_pinches
    from stages.interpolate.strip import outward_normals

    m = np.zeros((6, 6), bool)
    m[1:5, 1:5] = True
    T = grid_faces(m)
    cam = Camera(width=6, height=6)
    x, y = cam.pixel_xy()
    P = np.stack([x.ravel(), y.ravel(), np.zeros(36)], 1)
    src, dst = T.ravel(), T[:, [1, 2, 0]].ravel()
    key = src * 36 + dst
    bnd = ~np.isin(dst * 36 + src, key)
    bs, bd = src[bnd], dst[bnd]
    c = np.unique(bs)
    n = outward_normals(P, bs, bd, c)
    assert np.allclose(np.linalg.norm(n, axis=1), 1) and np.all(np.einsum("ij,ij->i", n, P[c, :2]) > 0)
    # a pinch: two squares meeting at one pixel; its two copies move apart, nothing else moves
    m = np.zeros((12, 12), bool)
    m[1:6, 1:5] = True
    m[5:10, 6:10] = True
    m[5, 5] = True                       # the one pixel both blocks' triangles use
    Tc, copy_of = split_pinches(grid_faces(m))
    cam = Camera(width=12, height=12)
    x, y = cam.pixel_xy()
    P = np.stack([x.ravel(), y.ravel(), np.zeros(144)], 1)[copy_of]
    Q = separate_pinches(P, Tc, copy_of, 0.2)
    moved = np.nonzero(np.linalg.norm(Q - P, axis=1) > 0)[0]
    assert len(moved) == 2 and np.all(copy_of[moved] == 5 * 12 + 5)
    assert np.linalg.norm(Q[moved[0]] - Q[moved[1]]) > 0.1


# --------------------------------------------------------------------------- false handles (issue 14)
def arm_loop_maps(hand_in_front: bool):
    """A torso slab and an arm beside it, joined at the shoulder by a smooth ramp; the hand at
    the bottom reaches over the torso. The silhouette has a hole (between arm and torso). With
    ``hand_in_front`` the arm and hand lie 15 px in front of the torso (a depth step where the
    hand overlaps it: the loop is closed only by an occlusion, genus 0 in 3D); otherwise the hand
    is fused to the torso at its depth (a real handle, genus 1)."""
    n = 80
    cam = Camera(width=n, height=n, pixel_size=1.0)
    zf, zb = np.full((n, n), np.nan), np.full((n, n), np.nan)
    zf[10:70, 40:70], zb[10:70, 40:70] = 5.0, -5.0                    # torso
    arm_f, arm_b = (20.0, 12.0) if hand_in_front else (5.0, -5.0)
    zf[10:70, 20:30], zb[10:70, 20:30] = arm_f, arm_b                 # arm
    t = (np.arange(30, 40) - 29.5) / 10.0                             # shoulder ramp, arm -> torso
    zf[10:20, 30:40] = arm_f + t * (5.0 - arm_f)
    zb[10:20, 30:40] = arm_b + t * (-5.0 - arm_b)
    zf[60:70, 30:45] = arm_f                                          # hand, over the torso's edge
    zb[60:70, 30:40] = arm_b
    return cam, zf, zb


def test_a_hole_closed_by_an_occlusion_is_cut_and_a_fused_one_kept():
    from stages.interpolate.quality import surface_report

    cam, zf, zb = arm_loop_maps(hand_in_front=True)
    c = close(cam, zf, zb)
    ok, vman, nc, genus, vol = topology(c.V, c.F)
    assert ok and vman and nc == 1 and genus == [0] and vol > 0
    assert c.stats["handles"]["holes"] == 1 and c.stats["handles"]["cut"] == 1
    assert surface_report(c.V, c.F)["self_intersecting_faces"] == 0
    c0 = close(cam, zf, zb, cut_handles=False)                       # the earlier behaviour: a handle
    assert topology(c0.V, c0.F)[3] == [1]
    cam, zf, zb = arm_loop_maps(hand_in_front=False)
    c = close(cam, zf, zb)
    ok, vman, nc, genus, vol = topology(c.V, c.F)
    assert ok and vman and nc == 1 and genus == [1]
    assert c.stats["handles"] == {"holes": 1, "cut": 0, "kept": 1, "removed_faces": 0, "filled_hole_pixels": 0}


def test_fill_small_holes_and_boundary_loops():
    from stages.interpolate.handles import boundary_loops, fill_small_holes

    m = np.zeros((20, 20), bool)
    m[2:18, 2:18] = True
    m[5, 5] = False                                   # 1 pixel: filled
    m[10:14, 10:14] = False                           # 16 pixels: kept
    out, n = fill_small_holes(m, 4)
    assert n == 1 and out[5, 5] and not out[10:14, 10:14].any() and not out[0].any()
    assert fill_small_holes(m, 0)[1] == 0
    Tc, copy_of = split_pinches(grid_faces(out))
    loop, is_hole, piece = boundary_loops(Tc, len(copy_of))
    assert len(is_hole) == 2 and is_hole.sum() == 1
    outer = loop[np.nonzero(copy_of == 2 * 20 + 2)[0][0]]
    assert not is_hole[outer]


def test_cut_false_handles_only_through_torn_triangles():
    from stages.interpolate.handles import cut_false_handles

    m = np.zeros((20, 20), bool)
    m[2:18, 2:18] = True
    m[8:12, 8:12] = False                             # an annulus: one hole
    T = grid_faces(m)
    vv, uu = np.divmod(T, 20)
    v, u = vv.mean(axis=1), uu.mean(axis=1)           # triangle centroids, pixel rows and columns
    radial = (np.abs(v - 9.5) < 1.0) & (u > 11)       # a band of torn triangles from hole to outside
    keep, st, _ = cut_false_handles(T, radial, widen=False)
    assert st["holes"] == 1 and st["cut"] == 1 and st["kept"] == 0
    assert 0 < (~keep).sum() <= radial.sum() and not (~keep & ~radial).any()
    wide, st, _ = cut_false_handles(T, radial)        # plus every triangle on a corner of the chain
    assert st["cut"] == 1 and st["removed_faces"] == (~wide).sum() > (~keep).sum() and not (wide & ~keep).any()
    cut_pix = np.unique(T[~keep])
    assert not np.isin(T[wide], cut_pix).any()        # the two sides share no pixel
    ring = (np.abs(v - 9.5) > 5.5) | (np.abs(u - 9.5) > 5.5)   # torn triangles only near the outside
    keep, st, _ = cut_false_handles(T, ring & ~((np.abs(v - 9.5) > 6.5) | (np.abs(u - 9.5) > 6.5)))
    assert st == {"holes": 1, "cut": 0, "kept": 1, "removed_faces": 0} and keep.all()


def test_closed_manifold_report_counts_open_and_repeated_edges():
    tet = np.array([[0, 1, 2], [0, 3, 1], [1, 3, 2], [0, 2, 3]])
    assert closed_manifold_report(tet) == {"unpaired": 0, "repeated": 0}
    assert closed_manifold_report(tet[:3]) == {"unpaired": 3, "repeated": 0}
    flipped = tet.copy()
    flipped[0] = flipped[0, ::-1]
    rep = closed_manifold_report(flipped)
    assert rep["unpaired"] == 6 and rep["repeated"] == 3


def test_first_clean_tries_tents_until_no_self_intersection():
    from stages.interpolate.stage import first_clean

    counts = {0.2: 14, 0.1: 0, 0.0: 0}
    calls = []

    def close(tent):
        calls.append(tent)
        return f"mesh@{tent}", {"self_intersecting_faces": counts[tent]}

    (mesh, rep), tried = first_clean(close, (0.2, 0.1, 0.0))
    assert mesh == "mesh@0.1" and rep["self_intersecting_faces"] == 0 and calls == [0.2, 0.1]
    assert tried == [{"tent": 0.2, "self_intersecting_faces": 14}, {"tent": 0.1, "self_intersecting_faces": 0}]
    # none clean: the fewest faces (the first on ties) is kept, every try recorded
    counts.update({0.2: 5, 0.1: 3, 0.0: 3})
    calls.clear()
    (mesh, rep), tried = first_clean(close, (0.2, 0.1, 0.0))
    assert mesh == "mesh@0.1" and len(tried) == 3 and calls == [0.2, 0.1, 0.0]
    # a clean first try closes once
    counts[0.2] = 0
    calls.clear()
    (mesh, _), tried = first_clean(close, (0.2, 0.1, 0.0))
    assert mesh == "mesh@0.2" and calls == [0.2]
