"""Evaluation kernels (DESIGN §4) and the ``evaluate`` stage wrapper."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pipeline.camera import Camera
from pipeline.errors import InputError
from pipeline.io import read_json, read_png, write_json, write_ply
from pipeline.stage import Inputs, Sample
from stages.evaluate import metrics as M
from stages.evaluate.stage import EvaluateParams, run


def plate(n: int = 8, size: float = 2.0):
    """A flat square grid in the plane z = 0 (open mesh)."""
    g = np.linspace(-size / 2, size / 2, n + 1)
    X, Y = np.meshgrid(g, g)
    V = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], axis=1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    F = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return V, F


def person_box():
    """A box 0.4 x 0.2 x 1.7 m standing on z = 0 (anny frame: +Z up, facing -Y)."""
    m = trimesh.creation.box(extents=(0.4, 0.2, 1.7))
    V = np.asarray(m.vertices, float) + [0.0, 0.0, 0.85]
    return V, np.asarray(m.faces)


# --------------------------------------------------------------------------- closest points
def test_closest_points_match_reference_including_degenerate_triangles():
    rng = np.random.default_rng(3)
    k = 300
    A, B, C = rng.normal(size=(3, k, 3))
    B[:20] = A[:20]                       # an edge collapsed
    C[20:40] = A[20:40] + 2 * (B[20:40] - A[20:40])  # collinear
    B[40:50] = A[40:50]; C[40:50] = A[40:50]         # a point
    P = rng.normal(size=(k, 3)) * 2
    Q = M.closest_points_on_triangles(P, A, B, C)
    R = np.array([M.closest_point_on_triangle_reference(P[i], A[i], B[i], C[i]) for i in range(k)])
    dq, dr = np.linalg.norm(P - Q, axis=1), np.linalg.norm(P - R, axis=1)
    np.testing.assert_allclose(dq, dr, atol=1e-12)


@pytest.mark.parametrize("subdiv, n_points", [(1, 50), (2, 1000)])  # brute-force path, k-d tree path
def test_point_mesh_distance_equals_brute_force(subdiv, n_points):
    m = trimesh.creation.icosphere(subdiv)
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    # add a long sliver and a far-away triangle so the radius buckets are exercised
    V = np.vstack([V, [[-3, 0, 1.5], [3, 0.01, 1.5], [0, 0, 1.6], [5, 5, 5], [5.1, 5, 5], [5, 5.1, 5]]])
    F = np.vstack([F, [[len(V) - 6, len(V) - 5, len(V) - 4], [len(V) - 3, len(V) - 2, len(V) - 1]]])
    rng = np.random.default_rng(0)
    P = rng.normal(size=(n_points, 3)) * 1.5
    assert (n_points * len(F) > (1 << 15)) == (subdiv == 2)
    cp = M.point_mesh_distance(P, V, F)
    sub = np.arange(0, n_points, max(1, n_points // 25))
    ref = M.point_mesh_distance_reference(P[sub], V, F)
    np.testing.assert_allclose(cp.distance[sub], ref, atol=1e-12)
    # the closest point lies on the reported face at the reported distance
    np.testing.assert_allclose(np.linalg.norm(P - cp.point, axis=1), cp.distance, atol=1e-12)
    for i in sub[:10]:
        q = M.closest_point_on_triangle_reference(P[i], *V[F[cp.face[i]]])
        assert np.linalg.norm(q - cp.point[i]) < 1e-9


def test_point_mesh_distance_to_a_plane_is_the_height():
    V, F = plate(4)
    P = np.array([[0.1, 0.2, 0.3], [0.0, 0.0, -0.05], [2.0, 0.0, 0.0]])
    d = M.point_mesh_distance(P, V, F).distance
    np.testing.assert_allclose(d, [0.3, 0.05, 1.0], atol=1e-12)


# --------------------------------------------------------------------------- sampling
def test_sample_surface_is_seeded_on_the_surface_and_area_uniform():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [3, 0, 0], [3, 3, 0]], float)
    F = np.array([[0, 1, 2], [1, 3, 4]])  # areas 0.5 and 3 -> probabilities 1/7, 6/7
    P1, f1 = M.sample_surface(V, F, 20000, seed=5)
    P2, f2 = M.sample_surface(V, F, 20000, seed=5)
    np.testing.assert_array_equal(P1, P2)
    assert not np.array_equal(P1, M.sample_surface(V, F, 20000, seed=6)[0])
    assert abs(np.mean(f1 == 0) - 1 / 7) < 0.01
    assert M.point_mesh_distance(P1[:500], V, F).distance.max() < 1e-12
    # uniform inside a triangle: the mean of the samples on face 0 is its centroid
    np.testing.assert_allclose(P1[f1 == 0].mean(0), V[F[0]].mean(0), atol=0.01)


# --------------------------------------------------------------------------- Chamfer / P2S
def test_identical_meshes_give_zero():
    V, F = person_box()
    d = M.surface_distances(V, F, V, F, n_samples=1000, seed=0)
    assert d.p2s < 1e-12 and d.s2p < 1e-12 and d.chamfer < 1e-12
    assert (d.n_samples, d.seed) == (1000, 0)


def test_plate_shifted_by_1cm_gives_1cm():
    V, F = plate(8)
    d = M.surface_distances(V, F, V + [0, 0, 0.01], F, n_samples=1000, seed=1)
    assert abs(d.p2s * 100 - 1.0) < 1e-9
    assert abs(d.chamfer * 100 - 1.0) < 1e-9


def test_sphere_grown_by_1cm_gives_about_1cm():
    m = trimesh.creation.icosphere(5, radius=0.3)
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    V2 = V * (0.31 / 0.3)
    d = M.surface_distances(V, F, V2, F, n_samples=1000, seed=0)
    assert 0.97 < d.p2s * 100 < 1.03
    assert 0.97 < d.chamfer * 100 < 1.03


def test_vertex_areas_sum_to_the_surface():
    V, F = person_box()
    a = M.vertex_areas(V, F)
    assert a.shape == (len(V),) and (a > 0).all()
    assert abs(a.sum() - 2 * (0.4 * 0.2 + 0.4 * 1.7 + 0.2 * 1.7)) < 1e-12


def test_dense_distances_of_a_shifted_plate_are_the_shift():
    """Every vertex of a plate 1 cm above another is 1 cm from it, both ways; a non-uniform
    distance is weighted by the vertices' areas, not counted per vertex."""
    V, F = plate(8)
    d1 = np.full(len(V), 0.01)
    dd = M.dense_distances(V, F, d1, V + [0, 0, 0.01], F, d1)
    assert abs(dd.p2s - 0.01) < 1e-15 and abs(dd.s2p - 0.01) < 1e-15 and abs(dd.chamfer - 0.01) < 1e-15
    # the (0, 0) corner is in both triangles of its cell (the diagonal starts there): a third of the
    # cell's area, of the plate's 4; the weights, not 1 / n
    d = np.zeros(len(V))
    d[0] = 1.0
    cell = (2.0 / 8) ** 2
    a0 = cell / 3
    assert abs(M.dense_distances(V, F, d, V, F, d).p2s - a0 / 4.0) < 1e-12
    with pytest.raises(ValueError, match=r"distances must be \(81,\) and \(81,\), got \(3,\)"):
        M.dense_distances(V, F, np.zeros(3), V, F, d)


def test_kernels_reject_bad_arrays():
    V, F = person_box()
    with pytest.raises(ValueError, match=r"must be \(n, 3\) float, got \(8, 2\)"):
        M.surface_distances(V[:, :2], F, V, F)
    with pytest.raises(ValueError, match="indexes vertices"):
        M.point_mesh_distance(V, V, F + 100)
    with pytest.raises(ValueError, match="positive number of samples"):
        M.sample_surface(V, F, 0)
    with pytest.raises(ValueError, match="one shape"):
        M.normal_image_error(np.zeros((4, 8, 8, 3)), np.zeros((4, 8, 9, 3)))
    with pytest.raises(ValueError, match=r"\(views, H, W, 3\) or \(H, W, 3\) float, got \(8, 8\) uint8"):
        M.normal_image_error(np.zeros((8, 8), np.uint8), np.zeros((8, 8), np.uint8))


# --------------------------------------------------------------------------- normal error
def test_view_cameras_share_the_box_and_turn_by_90_degrees():
    V, F = person_box()
    cams = M.view_cameras(V.min(0), V.max(0), size=64)
    assert len(cams) == 4 and all(c.width == c.height == 64 and c.projection == "orthographic" for c in cams)
    z = [c.T[2, :3] for c in cams]           # camera z (towards the viewer) in world coordinates
    np.testing.assert_allclose(z[0], [0, -1, 0], atol=1e-12)   # the person faces -Y
    for a, b in zip(z, z[1:]):
        assert abs(a @ b) < 1e-12
    np.testing.assert_allclose(z[2], -z[0], atol=1e-12)


def test_normal_error_is_zero_for_itself_and_large_for_a_rotated_copy():
    V, F = person_box()
    cams = M.view_cameras(V.min(0), V.max(0), size=64)
    gt = M.normal_images(V, F, cams)
    assert gt.shape == (4, 64, 64, 3) and gt.min() >= 0 and gt.max() <= 1
    assert M.normal_image_error(gt, gt) == 0.0
    c = V.mean(0)
    Rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], float)   # 90 degrees about the vertical
    rot = M.normal_images((V - c) @ Rz.T + c, F, cams)
    e = M.normal_image_error(rot, gt)
    small = M.normal_image_error(M.normal_images(V + [0.002, 0, 0], F, cams), gt)
    assert e > 0.05 and e > 20 * small


# --------------------------------------------------------------------------- ICP
def test_icp_recovers_a_small_rigid_motion():
    m = trimesh.creation.capsule(height=1.2, radius=0.2, count=[16, 16])
    V = np.asarray(m.vertices) * [1.0, 0.6, 1.0]
    F = np.asarray(m.faces)
    a = np.deg2rad(4.0)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    Vm = V @ R.T + [0.02, -0.01, 0.015]
    T = M.icp_rigid(Vm, V, F, iterations=40, n_points=400, seed=0)
    Va = Vm @ T[:3, :3].T + T[:3, 3]
    before = M.surface_distances(V, F, Vm, F, 500, 0).chamfer
    after = M.surface_distances(V, F, Va, F, 500, 0).chamfer
    assert after < 0.05 * before


# --------------------------------------------------------------------------- stage
def _artifacts(tmp_path, variants=("ours", "linear", "direct"), shift=0.01):
    V, F = person_box()
    prep = tmp_path / "prepare"
    comp = tmp_path / "complete"
    prep.mkdir()
    cam = Camera.look_from_front(64, 64, V.min(0), V.max(0))
    write_ply(prep / "gt.ply", V, F, float64=True)
    write_json(prep / "camera.json", cam.to_json())
    write_json(prep / "meta.json", {"stage": "prepare", "wall_s": 1.25, "peak_mb": 321.0})
    for k, v in enumerate(variants):
        (comp / v).mkdir(parents=True)
        # variant k: the scan pushed k * shift towards the viewer (-Y), written in the camera frame
        write_ply(comp / v / "complete.ply", cam.to_camera(V + [0, -k * shift, 0]), F, float64=True)
    return V, F, {"prepare": prep, "complete": comp}


def test_stage_measures_variants_in_the_scan_frame(tmp_path):
    V, F, dirs = _artifacts(tmp_path)
    out = tmp_path / "evaluate"
    out.mkdir()
    run(Inputs(Sample("synthetic", "box"), dirs), EvaluateParams(image_size=64, n_samples=500), out)
    m = read_json(out / "metrics.json")
    assert m["ground_truth"] is True
    assert m["protocol"]["n_samples"] == 500 and m["protocol"]["seed"] == 0
    assert m["protocol"]["registration"] == "none"
    assert set(m["variants"]) == {"ours", "linear", "direct"} and m["missing_variants"] == ["poisson"]
    ours, lin, direct = (m["variants"][v] for v in ("ours", "linear", "direct"))
    assert ours["chamfer_cm"] < 1e-4 and ours["p2s_cm"] < 1e-4 and ours["normal"] < 1e-9
    assert 0.1 < lin["p2s_cm"] <= 1.0 + 1e-6 and lin["normal"] > 0
    assert direct["chamfer_cm"] > lin["chamfer_cm"]
    assert m["stage_times"]["prepare"] == {"wall_s": 1.25, "peak_mb": 321.0}
    p2s = np.load(out / "p2s_linear.npy")
    assert p2s.shape == (len(V),) and p2s.dtype == np.float32
    np.testing.assert_allclose(np.load(out / "p2s_ours.npy"), 0, atol=1e-4)
    assert read_png(out / "views.png").shape[2] == 3
    assert read_png(out / "error.png").ndim == 3
    assert "chamfer_dense_cm" not in lin                    # off by default


def test_stage_dense_metrics_are_the_exact_vertex_means(tmp_path):
    """evaluate.dense: the per-vertex maps are exact and their area-weighted means are in
    metrics.json beside the protocol's numbers (a 1 cm shift of a box: 1 cm up to its edges)."""
    V, F, dirs = _artifacts(tmp_path, variants=("ours", "linear"))
    out = tmp_path / "evaluate"
    out.mkdir()
    run(Inputs(Sample("synthetic", "box"), dirs), EvaluateParams(image_size=32, n_samples=300, pictures=False,
                                                                 dense=True), out)
    m = read_json(out / "metrics.json")
    ours, lin = m["variants"]["ours"], m["variants"]["linear"]
    assert ours["chamfer_dense_cm"] < 1e-6 and ours["p2s_dense_cm"] < 1e-6
    p2s = np.load(out / "p2s_linear.npy").astype(np.float64)
    np.testing.assert_allclose(p2s, M.point_mesh_distance(V, V + [0, -0.01, 0], F).distance * 100, atol=1e-5)
    assert abs(lin["p2s_dense_cm"] - np.dot(M.vertex_areas(V, F), p2s) / M.vertex_areas(V, F).sum()) < 1e-5
    assert 0.1 < lin["chamfer_dense_cm"] <= 1.0 + 1e-6
    assert {"chamfer_cm", "p2s_cm", "s2p_cm", "normal"} <= set(lin)


def test_stage_without_the_compiled_search_gives_the_same_numbers(tmp_path, monkeypatch):
    """The scan's search is built once per sample; where that fails (no C compiler) the stage goes
    on and every query chooses its own search, with the same metrics, dense ones included."""
    _, _, dirs = _artifacts(tmp_path, variants=("ours", "linear"))
    params = EvaluateParams(image_size=32, n_samples=300, pictures=False, dense=True)
    out = tmp_path / "evaluate"
    out.mkdir()
    run(Inputs(Sample("synthetic", "box"), dirs), params, out)
    built = read_json(out / "metrics.json")["variants"]

    def no_compiler(*a, **k):
        raise RuntimeError("no C compiler")

    monkeypatch.setattr(M, "TriangleBVH", no_compiler)
    out2 = tmp_path / "evaluate2"
    out2.mkdir()
    run(Inputs(Sample("synthetic", "box"), dirs), params, out2)
    again = read_json(out2 / "metrics.json")["variants"]
    for v in ("ours", "linear"):
        for k in ("chamfer_cm", "p2s_cm", "s2p_cm", "chamfer_dense_cm", "p2s_dense_cm"):
            assert abs(built[v][k] - again[v][k]) < 1e-9, (v, k)


def test_stage_with_icp_labels_its_numbers(tmp_path):
    _, _, dirs = _artifacts(tmp_path, variants=("ours", "linear"), shift=0.02)
    out = tmp_path / "evaluate"
    out.mkdir()
    run(Inputs(Sample("synthetic", "box"), dirs),
        EvaluateParams(image_size=32, n_samples=300, registration="icp", pictures=False), out)
    m = read_json(out / "metrics.json")
    assert m["protocol"]["registration"] == "icp"
    assert all(e["registration"] == "icp" and "icp_transform" in e for e in m["variants"].values())
    assert m["variants"]["linear"]["p2s_cm"] < 0.5   # a rigid shift is registered away
    assert not (out / "views.png").exists()


def test_stage_without_scan_or_variants(tmp_path):
    prep, comp = tmp_path / "prepare", tmp_path / "complete"
    prep.mkdir(), comp.mkdir()
    write_json(prep / "camera.json", Camera(8, 8).to_json())
    out = tmp_path / "e1"
    out.mkdir()
    run(Inputs(Sample("images:x", "img"), {"prepare": prep, "complete": comp}), EvaluateParams(), out)
    m = read_json(out / "metrics.json")
    assert m["ground_truth"] is False and m["variants"] == {}
    V, F = person_box()
    write_ply(prep / "gt.ply", V, F)
    out2 = tmp_path / "e2"
    out2.mkdir()
    with pytest.raises(InputError, match="no variant to evaluate") as ei:
        run(Inputs(Sample("synthetic", "box"), {"prepare": prep, "complete": comp}),
            EvaluateParams(image_size=16, pictures=False), out2)
    assert ei.value.path == str(comp)


def test_split_long_triangles_covers_the_parent():
    T = np.array([[[0, 0, 0], [4, 0, 0], [0, 0.1, 0]], [[0, 0, 1], [0.1, 0, 1], [0, 0.1, 1]]], float)
    pieces, parent = M.split_long_triangles(T, 0.2)
    _, r = M._radius(pieces)
    assert r.max() <= 0.2 and np.all(parent[pieces[:, 0, 2] == 1] == 1) and (parent == 0).sum() > 8
    area = lambda X: 0.5 * np.linalg.norm(np.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0]), axis=1)  # noqa: E731
    np.testing.assert_allclose(np.bincount(parent, weights=area(pieces)), area(T), rtol=1e-12)


def test_ring_distance_is_an_upper_bound_equal_to_exact_almost_everywhere():
    import trimesh

    from stages.evaluate.distance import point_mesh_distance, ring_distance

    rng = np.random.default_rng(3)
    m = trimesh.creation.icosphere(subdivisions=3)
    V = m.vertices * (1.0 + 0.05 * rng.standard_normal((len(m.vertices), 1)))
    P = rng.standard_normal((3000, 3))
    P *= (rng.uniform(0.7, 1.3, len(P)) / np.linalg.norm(P, axis=1))[:, None]
    exact = point_mesh_distance(P, V, m.faces).distance
    fast = ring_distance(P, V, m.faces)
    assert np.all(fast >= exact - 1e-12)
    assert np.mean(np.abs(fast - exact) < 1e-9) > 0.98
    assert np.max(fast - exact) < 0.05


# --------------------------------------------------------------------------- compiled distance kernel
@pytest.fixture(scope="module")
def distance_kernel():
    from stages.evaluate import distance as D

    if D.load() is None:   # no C compiler: the numpy paths are what runs, and what the tests above check
        pytest.skip("no C compiler: the compiled distance kernel cannot be built")
    return D


def _bumpy_sphere_with_slivers(seed: int = 0, subdivisions: int = 2):
    rng = np.random.default_rng(seed)
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    V = m.vertices * (1.0 + 0.05 * rng.standard_normal((len(m.vertices), 1)))
    F = np.asarray(m.faces)
    # a long sliver, a zero-area triangle, a far-away one and a duplicated vertex
    n = len(V)
    V = np.vstack([V, [[-3, 0, 1.5], [3, 0.01, 1.5], [0, 0, 1.6], [2, 2, 2], [2, 2, 2], [2.5, 2, 2], [5, 5, 5],
                       [5.1, 5, 5], [5, 5.1, 5]], V[:1]])
    F = np.vstack([F, [[n, n + 1, n + 2], [n + 3, n + 4, n + 5], [n + 6, n + 7, n + 8], [n + 9, F[0, 1], F[0, 2]]]])
    return V, F


def test_compiled_closest_points_are_numpys_bit_for_bit(distance_kernel):
    D = distance_kernel
    rng = np.random.default_rng(5)
    k = 5000
    A, B, C = rng.normal(size=(3, k, 3))
    B[:200] = A[:200]
    C[200:400] = A[200:400] + 0.5 * (B[200:400] - A[200:400])
    P = rng.normal(size=(k, 3)) * 2
    Q = np.empty((k, 3))
    d2 = np.empty(k)
    D.load().closest_pairs(k, *[D._ptr(np.ascontiguousarray(x)) for x in (P, A, B, C)], D._ptr(Q), D._ptr(d2))
    Q_np = M.closest_points_on_triangles(P, A, B, C)
    # the same operations in the same order: equal to rounding (bit for bit with numpy 2.4's einsum)
    np.testing.assert_allclose(Q, Q_np, rtol=0, atol=1e-14)
    np.testing.assert_allclose(d2, ((P - Q_np) ** 2).sum(1), rtol=1e-14, atol=0)


@pytest.mark.parametrize("seed", range(3))
def test_bvh_search_equals_numpy_search_and_brute_force(distance_kernel, seed):
    D = distance_kernel
    V, F = _bumpy_sphere_with_slivers(seed)
    rng = np.random.default_rng(seed)
    # points near the surface, inside, far outside, and exactly on vertices
    P = np.vstack([rng.standard_normal((600, 3)) * rng.uniform(0.2, 3.0, (600, 1)), V[rng.choice(len(V), 50)]])
    fast = D.point_mesh_distance(P, V, F, kernel="c")
    slow = D.point_mesh_distance(P, V, F, kernel="numpy")
    np.testing.assert_allclose(fast.distance, slow.distance, rtol=0, atol=1e-15)
    sub = np.arange(0, len(P), 13)
    np.testing.assert_allclose(fast.distance[sub], D.point_mesh_distance_reference(P[sub], V, F), atol=1e-12)
    # a prebuilt hierarchy gives the same answer; ties go to the smallest face index
    bvh = D.TriangleBVH(V, F)
    again = D.point_mesh_distance(P, V, F, bvh=bvh)
    assert np.array_equal(again.face, fast.face) and np.array_equal(again.distance, fast.distance)
    face, d2 = bvh.nearest(P)
    pi, fi = np.repeat(np.arange(len(P)), len(F)), np.tile(np.arange(len(F)), len(P))   # every pair
    T = V[F[fi]]
    all_d2 = ((P[pi] - M.closest_points_on_triangles(P[pi], T[:, 0], T[:, 1], T[:, 2])) ** 2).sum(1)
    np.testing.assert_allclose(d2, all_d2.reshape(len(P), len(F)).min(1), rtol=1e-12, atol=1e-300)


def test_bvh_handles_a_single_triangle_and_no_points(distance_kernel):
    D = distance_kernel
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    F = np.array([[0, 1, 2]])
    cp = D.point_mesh_distance(np.array([[0.2, 0.2, 3.0], [-1.0, -1.0, 0.0]]), V, F, kernel="c")
    np.testing.assert_allclose(cp.distance, [3.0, np.sqrt(2.0)])
    assert D.point_mesh_distance(np.zeros((0, 3)), V, F, kernel="c").distance.shape == (0,)


@pytest.mark.parametrize("k", [1, 4])
def test_compiled_ring_distance_is_the_numpy_one(distance_kernel, k):
    D = distance_kernel
    V, F = _bumpy_sphere_with_slivers(1)
    rng = np.random.default_rng(2)
    P = np.vstack([rng.standard_normal((2000, 3)) * rng.uniform(0.5, 2.0, (2000, 1)), V])
    assert np.array_equal(D.ring_distance(P, V, F, k=k, kernel="c"), D.ring_distance(P, V, F, k=k, kernel="numpy"))


def test_distance_kernel_choice_is_validated(monkeypatch):
    from stages.evaluate import distance as D

    V, F = plate(2)
    with pytest.raises(ValueError, match="kernel must be one of"):
        D.point_mesh_distance(np.zeros((1, 3)), V, F, kernel="fortran")
    monkeypatch.setattr(D, "_state", {"lib": None})       # as if no compiler were found
    with pytest.raises(RuntimeError, match="could not be built"):
        D.point_mesh_distance(np.zeros((1, 3)), V, F, kernel="c")
    # "auto" falls back to numpy and gives the exact numbers
    np.testing.assert_allclose(D.point_mesh_distance(np.array([[0.1, 0.2, 0.5]]), V, F).distance, [0.5])
    np.testing.assert_allclose(D.ring_distance(np.array([[0.1, 0.2, 0.5]]), V, F), [0.5])


def test_no_compiler_warns_once_and_falls_back(tmp_path, monkeypatch):
    from stages.evaluate import distance as D

    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setenv("SPECTRAL_HUMAN_NATIVE_DIR", str(tmp_path / "native"))
    monkeypatch.setattr(D, "_state", {})
    with pytest.warns(RuntimeWarning, match="no-such-cc"):
        assert D.load() is None
    V, F = plate(4)
    np.testing.assert_allclose(D.point_mesh_distance(np.array([[0.1, 0.2, -0.25]]), V, F).distance, [0.25])


def test_error_maps_colour_each_variant_by_its_error():
    from stages.evaluate import pictures

    V, F = person_box()
    cams = M.view_cameras(V.min(0), V.max(0), size=64)
    zero, big = np.zeros(len(V)), np.full(len(V), 50.0)
    img = pictures.error_maps(V, F, [("a", V, F, zero, big), ("b", V, F, big, zero)], (cams[0], cams[2]),
                              clim_cm=5.0, tile=(40, 60))
    ph = 60 + pictures.TITLE_BAND                                        # each panel: title band + render
    assert img.shape == (4 * ph, 2 * 40, 3) and img.dtype == np.uint8
    centre = lambda i, j: img[i * ph + pictures.TITLE_BAND + 20, j * 40 + 20].astype(int)  # noqa: E731
    assert np.all(img[0, 0] == 255)                                     # white background
    for i, j, low in ((0, 0, True), (1, 0, True), (2, 0, False), (3, 0, False), (0, 1, False), (2, 1, True)):
        c = centre(i, j)
        # viridis: 0 is dark purple (blue > green), the top of the scale yellow (red, green > blue)
        assert (c[2] > c[1]) if low else (c[0] > c[2] and c[1] > c[2]), (i, j, c)
    band = img[:pictures.TITLE_BAND, :40]
    assert (band < 128).any() and (img[pictures.TITLE_BAND:ph, :40] == 255).any()   # a title, above the render
    with pytest.raises(ValueError, match="at least one mesh"):
        pictures.error_maps(V, F, [], (cams[0], cams[2]))


def test_prebuilt_structures_give_the_same_numbers():
    from stages.common.render import Renderer
    from stages.evaluate import pictures
    from scipy.spatial import cKDTree

    V, F = person_box()
    rng = np.random.default_rng(0)
    Vr = V + rng.normal(scale=0.01, size=V.shape)
    cams = M.view_cameras(V.min(0), V.max(0), size=32)
    a = M.surface_distances(V, F, Vr, F, n_samples=200)
    from stages.evaluate import distance as D

    b = M.surface_distances(V, F, Vr, F, n_samples=200, bvh_gt=D.TriangleBVH(V, F)) if D.load() is not None else a
    assert a == b
    r = Renderer(Vr, F)
    assert np.array_equal(M.normal_images(Vr, F, cams), M.normal_images(Vr, F, cams, renderer=r))
    assert np.array_equal(M.ring_distance(V, Vr, F), M.ring_distance(V, Vr, F, tree=cKDTree(Vr)))
    with pytest.raises(ValueError, match="k-d tree of V"):
        M.ring_distance(V, Vr, F, tree=cKDTree(Vr[:5]))
    err = [("x", Vr, F, np.zeros(len(Vr)), np.zeros(len(V)))]
    img = pictures.error_maps(V, F, err, (cams[0], cams[2]), tile=(20, 30))
    assert np.array_equal(img, pictures.error_maps(V, F, err, (cams[0], cams[2]), tile=(20, 30), renderers=[r],
                                                   gt_renderer=Renderer(V, F)))
    with pytest.raises(ValueError, match="one renderer per mesh"):
        pictures.error_maps(V, F, err, (cams[0], cams[2]), renderers=[r, r])


@pytest.mark.parametrize("case", ["random", "lattice", "duplicates", "far"])
def test_grid_neighbours_are_the_kd_trees(distance_kernel, case):
    from scipy.spatial import cKDTree

    D = distance_kernel
    rng = np.random.default_rng(7)
    if case == "lattice":     # exact ties everywhere: the k-d tree's answer is taken there
        g = np.arange(12, dtype=float)
        V = np.stack(np.meshgrid(g, g, g[:3]), -1).reshape(-1, 3)
        P = V[rng.choice(len(V), 300)] + rng.choice([0.0, 0.5], size=(300, 3))
    else:
        V = rng.normal(size=(3000, 3)) * [1.0, 0.5, 0.05]       # a flattened cloud
        if case == "duplicates":
            V = np.vstack([V, V[:500]])
        P = rng.normal(size=(2000, 3)) * (8.0 if case == "far" else 1.0)
    for k in (1, 4, 7):
        got = D.nearest_vertices(P, V, k, lib=D.load())
        d_kd, i_kd = cKDTree(V).query(P, k=k)
        i_kd = np.asarray(i_kd).reshape(len(P), k)
        assert np.array_equal(np.sort(got, 1), np.sort(i_kd, 1)), (case, k)
