"""Renderer against closed forms on a sphere and against the slow multiple-hit reference."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pipeline.camera import Camera
from stages.common.render import Renderer, normal_image, render, render_reference, shade, vertex_normals

R = 0.8


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(subdivisions=5, radius=R)
    return np.asarray(m.vertices), np.asarray(m.faces)


def _angle_deg(a, b):
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))


def _perspective(W, H, D, f):
    T = np.eye(4)
    T[2, 3] = -D  # world origin at depth D in front of the eye
    K = ((f, 0.0, (W - 1) / 2), (0.0, f, (H - 1) / 2), (0.0, 0.0, 1.0))
    return Camera(width=W, height=H, projection="perspective", K=K, world_to_camera=tuple(map(tuple, T.tolist())))


def test_sphere_orthographic_closed_form(sphere):
    V, F = sphere
    cam = Camera(256, 256, pixel_size=2.2 * R / 256)
    r = Renderer(V, F).render(cam)
    x, y = cam.pixel_xy()
    rho2 = (x ** 2 + y ** 2) / R ** 2
    # mask: every pixel well inside the disc, none outside it
    assert r.mask[rho2 < 0.98].all() and not r.mask[rho2 > 1.0].any()
    z = R * np.sqrt(np.clip(1 - rho2, 0, None))
    m = r.mask
    nf = np.stack([x, y, z], -1) / R
    nb = np.stack([x, y, -z], -1) / R
    assert _angle_deg(r.normal_front, nf)[m].mean() < 0.5
    assert _angle_deg(r.normal_back, nb)[m].mean() < 0.5
    err_f = np.abs(r.depth_front - z)
    err_b = np.abs(r.depth_back + z)
    assert err_f[m].mean() < 0.005 * R and err_b[m].mean() < 0.005 * R
    inner = m & (rho2 < 0.9)
    assert err_f[inner].max() < 0.005 * R and err_b[inner].max() < 0.005 * R
    # back normals face away from the viewer, front ones towards it
    assert (r.normal_back[inner][:, 2] < 0).all() and (r.normal_front[inner][:, 2] > 0).all()
    assert (r.normal_back[m][:, 2] < 0).mean() > 0.99


def test_sphere_perspective_closed_form(sphere):
    V, F = sphere
    W = H = 256
    D, f = 4.0, 500.0
    cam = _perspective(W, H, D, f)
    r = Renderer(V, F).render(cam)
    _, d = cam.rays()
    c = np.array([0.0, 0.0, -D])
    b = d @ c
    disc = b ** 2 - (c @ c - R ** 2)
    hit = (disc > 0).reshape(H, W)
    sq = np.sqrt(np.clip(disc, 0, None))
    m = r.mask
    assert not m[~hit].any() and m.sum() > 0.98 * hit.sum()
    for t, depth, n in ((b - sq, r.depth_front, r.normal_front), (b + sq, r.depth_back, r.normal_back)):
        P = t[:, None] * d
        depth_true = (-P[:, 2]).reshape(H, W)
        n_true = ((P - c) / R).reshape(H, W, 3)
        assert _angle_deg(n, n_true)[m].mean() < 0.5
        assert np.abs(depth - depth_true)[m].mean() < 0.005 * R
    inner = m & (disc.reshape(H, W) > 0.1 * disc.max())
    assert (r.normal_back[inner][:, 2] < 0).all()
    assert (r.depth_back[m] > r.depth_front[m]).all()  # farther along the axis


@pytest.mark.parametrize("projection", ["orthographic", "perspective"])
def test_masks_coincide_and_match_reference(projection):
    m = trimesh.creation.torus(major_radius=0.6, minor_radius=0.25, major_sections=48, minor_sections=24)
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    # view the torus obliquely, so that rays cross it up to four times
    a = np.deg2rad(60)
    T = np.eye(4)
    T[:3, :3] = [[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]]
    T4 = tuple(map(tuple, T.tolist()))
    if projection == "orthographic":
        cam = Camera(96, 80, pixel_size=2.0 / 80, world_to_camera=T4)
    else:
        T[2, 3] = -3.5
        cam = Camera(96, 80, projection="perspective", K=((90.0, 0, 47.5), (0, 90.0, 39.5), (0, 0, 1)),
                     world_to_camera=tuple(map(tuple, T.tolist())))
    r = render(V, F, cam, smooth=False)
    ref = render_reference(V, F, cam)
    mask = r.mask
    # one mask for both maps: every field is defined exactly on it
    for arr in (r.depth_front, r.depth_back):
        assert np.array_equal(np.isfinite(arr), mask)
    assert np.array_equal(r.face_front >= 0, mask) and np.array_equal(r.face_back >= 0, mask)
    for n in (r.normal_front, r.normal_back):
        assert np.allclose(np.linalg.norm(n[mask], axis=1), 1, atol=1e-5) and not n[~mask].any()
    # the torus has a hole: some rays pass through it
    assert mask.sum() > 500 and (~mask[20:60, 30:66]).any()
    # the fast two-cast renderer finds the nearest and farthest of all hits
    assert (mask != ref.mask).sum() <= 2
    both = mask & ref.mask
    assert (r.face_front[both] == ref.face_front[both]).mean() > 0.99
    assert (r.face_back[both] == ref.face_back[both]).mean() > 0.99
    assert np.abs(r.depth_front - ref.depth_front)[both].max() < 1e-3
    assert np.abs(r.depth_back - ref.depth_back)[both].max() < 1e-3
    assert np.abs(r.normal_back - ref.normal_back)[both].max(axis=-1).mean() < 1e-3
    # front above back (ortho: larger z), or nearer (perspective: smaller distance)
    sign = 1 if projection == "orthographic" else -1
    assert (sign * (r.depth_front - r.depth_back)[mask] >= -1e-9).all()


def test_camera_rotation_equals_rotated_mesh():
    m = trimesh.creation.box(extents=(0.5, 0.8, 0.3))
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    Rz = trimesh.transformations.rotation_matrix(0.4, [0.2, 1, 0.3])
    T = Rz.copy()
    T[:3, 3] = [0.1, -0.05, 0.2]
    cam_rot = Camera(64, 64, pixel_size=1.5 / 64, world_to_camera=tuple(map(tuple, T.tolist())))
    cam_id = Camera(64, 64, pixel_size=1.5 / 64)
    a = render(V, F, cam_rot, smooth=False)
    b = render(V @ T[:3, :3].T + T[:3, 3], F, cam_id, smooth=False)
    assert (a.mask != b.mask).sum() <= 2
    both = a.mask & b.mask
    assert np.allclose(a.depth_front[both], b.depth_front[both], atol=1e-5)
    assert np.allclose(a.normal_back[both], b.normal_back[both], atol=1e-4)


def test_face_normals_box_are_axis_aligned():
    m = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    cam = Camera(64, 64, pixel_size=1.4 / 64)
    r = render(V, F, cam, smooth=False)
    inside = r.mask
    assert np.allclose(r.normal_front[inside], [0, 0, 1], atol=1e-6)
    assert np.allclose(r.normal_back[inside], [0, 0, -1], atol=1e-6)
    assert np.allclose(r.depth_front[inside], 0.5) and np.allclose(r.depth_back[inside], -0.5)


def test_vertex_normals_of_sphere_are_radial(sphere):
    V, F = sphere
    N = vertex_normals(V, F)
    assert np.allclose(np.linalg.norm(N, axis=1), 1.0)
    assert _angle_deg(N, V / R).max() < 0.2


def test_shade_and_vertex_colours(sphere):
    V, F = sphere
    cam = Camera(64, 64, pixel_size=2.2 * R / 64)
    grey = shade(Renderer(V, F).render(cam), light=(0, 0, 1))
    assert grey.dtype == np.uint8 and grey.shape == (64, 64, 3)
    r = Renderer(V, F).render(cam)
    assert not grey[~r.mask].any()
    assert np.all(grey[..., 0] == grey[..., 1])
    # Lambertian: the centre (n = l) is brighter than near the rim
    assert grey[32, 32, 0] > grey[32, 4, 0] > 0
    assert abs(int(grey[32, 32, 0]) - round(0.7 * 255)) <= 2
    red = np.tile(np.array([[255, 0, 0]], np.uint8), (len(V), 1))
    col = shade(Renderer(V, F, colors=red).render(cam))
    assert col[r.mask][:, 0].min() > 0 and not col[..., 1:].any()


def test_normal_image_is_evaluation_form(sphere):
    V, F = sphere
    cam = Camera(64, 64, pixel_size=2.2 * R / 64)
    img = normal_image(V, F, cam)
    r = render(V, F, cam)
    assert img.dtype == np.float32 and img.min() >= 0 and img.max() <= 1
    assert not img[~r.mask].any()
    assert np.allclose(img[r.mask], (r.normal_front[r.mask] + 1) / 2)


def test_bad_arguments():
    with pytest.raises(ValueError, match=r"V must be \(n, 3\)"):
        Renderer(np.zeros((4, 2)), np.zeros((1, 3), int))
    with pytest.raises(ValueError, match=r"F must be \(m, 3\) int"):
        Renderer(np.zeros((4, 3)), np.zeros((1, 3), float))
    with pytest.raises(ValueError, match="indexes vertices"):
        Renderer(np.zeros((3, 3)), np.array([[0, 1, 5]]))
    with pytest.raises(ValueError, match="colors must be"):
        Renderer(np.eye(3), np.array([[0, 1, 2]]), colors=np.zeros((2, 3), np.uint8))


def _slow_smooth_normals(V, F, cam, depth, faces, mask):
    """Per-pixel reference: back-project the depth, barycentric coordinates of that point in its
    hit triangle by solving a small least-squares system, interpolate the vertex normals."""
    N = vertex_normals(V, F)
    P = cam.to_world(cam.backproject(np.where(mask, depth, 0.0)).reshape(-1, 3)).reshape(depth.shape + (3,))
    out = np.zeros(depth.shape + (3,))
    for v, u in zip(*np.nonzero(mask)):
        a, b, c = V[F[faces[v, u]]]
        M = np.stack([b - a, c - a], axis=1)
        (l1, l2), *_ = np.linalg.lstsq(M, P[v, u] - a, rcond=None)
        n = (1 - l1 - l2) * N[F[faces[v, u], 0]] + l1 * N[F[faces[v, u], 1]] + l2 * N[F[faces[v, u], 2]]
        n = cam.T[:3, :3] @ n
        out[v, u] = n / np.linalg.norm(n)
    return out


@pytest.mark.parametrize("projection", ["orthographic", "perspective"])
def test_smooth_normals_match_slow_interpolation(projection):
    m = trimesh.creation.torus(major_radius=0.6, minor_radius=0.25, major_sections=16, minor_sections=8)
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    a = np.deg2rad(50)
    T = np.eye(4)
    T[:3, :3] = [[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]]
    if projection == "orthographic":
        cam = Camera(40, 40, pixel_size=2.0 / 40, world_to_camera=tuple(map(tuple, T.tolist())))
    else:
        T[2, 3] = -3.0
        cam = Camera(40, 40, projection="perspective", K=((40.0, 0, 19.5), (0, 40.0, 19.5), (0, 0, 1)),
                     world_to_camera=tuple(map(tuple, T.tolist())))
    r = render(V, F, cam)
    for depth, faces, n in ((r.depth_front, r.face_front, r.normal_front), (r.depth_back, r.face_back, r.normal_back)):
        ref = _slow_smooth_normals(V, F, cam, depth, faces, r.mask)
        assert np.abs(n - ref)[r.mask].max() < 1e-4


def _every_ray(r: Renderer, cam: Camera):
    """Slow, obviously-complete casting: both casts over every pixel's ray (no culling)."""
    o, d = cam.rays()
    T = cam.T
    A, b = T[:3, :3], T[:3, 3]
    Ainv = np.linalg.inv(A)
    Vc = r.V @ A.T + b
    ext = float(np.linalg.norm(Vc.max(0) - Vc.min(0))) + 1e-9
    if cam.projection == "orthographic":
        of, ob = o.copy(), o.copy()
        of[:, 2] = Vc[:, 2].max() + 0.01 * ext
        ob[:, 2] = Vc[:, 2].min() - 0.01 * ext
    else:
        of, ob = o, o + (float(np.linalg.norm(Vc, axis=1).max()) + 0.01 * ext) * d
    dw = d @ Ainv.T
    ff, _, _ = r._cast((of - b) @ Ainv.T, dw)
    fb, _, _ = r._cast((ob - b) @ Ainv.T, -dw)
    return (ff >= 0) & (fb >= 0), ff, fb


@pytest.mark.parametrize("projection", ["orthographic", "perspective"])
@pytest.mark.parametrize("shift", [0.0, 0.7, 5.0])      # centred, half outside the image, outside it
def test_culled_casting_finds_every_hit(sphere, projection, shift):
    V, F = sphere
    V = V + [shift, 0.3 * shift, 0.0]
    if projection == "orthographic":
        cam = Camera(48, 40, pixel_size=2.4 * R / 40)
    else:
        cam = _perspective(48, 40, 3.0, 40.0)
    r = Renderer(V, F)
    out = r.render(cam)
    mask, ff, fb = _every_ray(r, cam)
    assert np.array_equal(out.mask.ravel(), mask)
    assert np.array_equal(out.face_front.ravel()[mask], ff[mask]) and np.array_equal(out.face_back.ravel()[mask], fb[mask])
    img = r.normal_image(cam)
    assert np.array_equal(img, np.where(out.mask[..., None], (out.normal_front + 1.0) * 0.5, 0.0).astype(np.float32))
    h = r.front_hits(cam)
    assert np.array_equal(h.pixels, np.flatnonzero(mask)) and np.array_equal(h.face, ff[mask])
    assert np.array_equal(h.normal.astype(np.float32), out.normal_front.reshape(-1, 3)[mask])


@pytest.mark.parametrize("projection", ["orthographic", "perspective"])
def test_direct_embree_casts_as_embreex_does(sphere, projection):
    from stages.common import render as R_

    if R_._embree_direct() is None:
        pytest.skip("no C compiler or no Embree library beside embreex: embreex is what runs")
    m = trimesh.creation.torus(major_radius=0.6, minor_radius=0.25, major_sections=24, minor_sections=12)
    cam = Camera(64, 56, pixel_size=1.7 / 56) if projection == "orthographic" else _perspective(64, 56, 3.0, 50.0)
    for V, F in ((np.asarray(m.vertices), np.asarray(m.faces)), sphere):
        a, b = Renderer(V, F, engine="direct"), Renderer(V, F, engine="embreex")
        assert a.engine == "direct" and b.engine == "embreex"
        ra, rb = a.render(cam), b.render(cam)
        for f in ("mask", "face_front", "face_back", "normal_front", "normal_back", "depth_front", "depth_back"):
            assert np.array_equal(getattr(ra, f), getattr(rb, f), equal_nan=True), f
    with pytest.raises(ValueError, match="engine must be"):
        Renderer(*sphere, engine="optix")


def test_without_the_compiled_caller_embreex_renders(sphere, monkeypatch):
    from stages.common import render as R_

    monkeypatch.setattr(R_, "_state", {"lib": None})
    V, F = sphere
    r = Renderer(V, F)
    assert r.engine == "embreex"
    with pytest.raises(RuntimeError, match="could not be built"):
        Renderer(V, F, engine="direct")
    cam = Camera(32, 32, pixel_size=2.2 * R / 32)
    assert r.render(cam).mask.sum() > 0


def test_the_c_caller_digest_is_recorded_in_render_py():
    import hashlib
    from pathlib import Path

    from stages.common import render as R_

    src = Path(R_.__file__).with_name("embree_cast.c").read_bytes()
    assert hashlib.sha256(src).hexdigest()[:16] == R_.EMBREE_CAST_SHA256, \
        "embree_cast.c changed: put its sha256[:16] in render.EMBREE_CAST_SHA256 (cache keys hash render.py)"


def test_first_hits_equal_front_hits_with_one_cast(sphere):
    """One forward cast gives the pixels, faces, weights and flat normals of front_hits (which
    also casts back: the reversed ray of a pixel hits whenever the forward one does), on the
    closed sphere and on its open front half."""
    V, F = sphere
    cam = Camera.look_from_front(64, 64, V.min(0), V.max(0))
    keep = (cam.to_camera(V)[F][:, :, 2] > 0).all(axis=1)    # the half facing the camera
    for faces in (F, F[keep]):
        r = Renderer(V, faces)
        a, b = r.first_hits(cam), r.front_hits(cam, smooth=False)
        assert len(a.pixels) > 1000
        assert np.array_equal(a.pixels, b.pixels) and np.array_equal(a.face, b.face)
        assert np.allclose(a.bary, b.bary) and np.allclose(a.normal, b.normal)


# --------------------------------------------------------------------------- every hit along a ray
def _boxes(*centres_y, size=(0.2, 0.1, 0.2)):
    """Boxes at world y = each centre (the camera of look_from_front looks along +y: z_c = -y)."""
    parts = []
    for c in centres_y:
        b = trimesh.creation.box(size)
        b.apply_translation((0.0, c, 0.0))
        parts.append(b)
    return trimesh.util.concatenate(parts)


@pytest.mark.parametrize("projection", ["orthographic", "perspective"])
def test_ray_layers_and_the_gap_between_two_limbs(projection):
    from stages.common.layers import largest_gap, ray_layers

    m = _boxes(-0.2, 0.2)                       # two slabs 0.1 thick, 0.3 of empty space between
    if projection == "orthographic":
        cam = Camera.look_from_front(48, 48, m.vertices.min(0), m.vertices.max(0))
    else:                                       # the eye looks along -z: the slabs along z, 2 m away
        m.vertices[:] = m.vertices[:, [0, 2, 1]]
        m.faces[:] = m.faces[:, ::-1]           # the axis swap mirrors the mesh: keep it outward
        cam = _perspective(48, 48, 2.0, 60.0)
    r = Renderer(m.vertices, m.faces)
    L = ray_layers(r, cam)
    rr = r.render(cam)
    v, u = 24, 24
    hits = L.depth[:, v, u][np.isfinite(L.depth[:, v, u])]
    assert len(hits) == 4 and list(L.entering[:4, v, u]) == [1, -1, 1, -1]
    assert np.isclose(hits[0], rr.depth_front[v, u], atol=1e-5) and np.isclose(hits[-1], rr.depth_back[v, u], atol=1e-5)
    near, far = largest_gap(L, cam)
    assert np.isclose(near[v, u], hits[1]) and np.isclose(far[v, u], hits[2])
    if projection == "orthographic":
        assert np.allclose(hits, [0.25, 0.15, -0.15, -0.25], atol=1e-6)
        assert np.isfinite(near).sum() == rr.mask.sum()      # every pixel of the pair sees the gap


def test_largest_gap_counts_inside_by_winding():
    """Two boxes that overlap (a self-intersecting body) are one stretch: no gap between them;
    a third one behind leaves the longest gap."""
    from stages.common.layers import largest_gap, ray_layers

    m = _boxes(-0.05, 0.0, 0.3)                 # the first two overlap by half
    cam = Camera.look_from_front(32, 32, m.vertices.min(0), m.vertices.max(0))
    L = ray_layers(Renderer(m.vertices, m.faces), cam)
    near, far = largest_gap(L, cam)
    assert np.nanmax(near - far) == pytest.approx(0.2, abs=1e-6)    # from y = 0.05 to y = 0.25
    ok = np.isfinite(near)
    assert ok.any() and (L.entering[:6][:, ok] == np.array([1, 1, -1, -1, 1, -1])[:, None]).all()
    assert np.array_equal(near[ok], L.depth[3][ok]) and np.array_equal(far[ok], L.depth[4][ok])
    with pytest.raises(ValueError, match="max_layers"):
        ray_layers(Renderer(m.vertices, m.faces), cam, max_layers=0)


def test_gaps_in_order_lists_every_gap_nearest_first():
    from stages.common.layers import gaps_in_order, largest_gap, ray_layers

    m = _boxes(-0.3, 0.0, 0.25)                 # three slabs: gaps of 0.2 and 0.15 along the ray
    cam = Camera.look_from_front(32, 32, m.vertices.min(0), m.vertices.max(0))
    L = ray_layers(Renderer(m.vertices, m.faces), cam)
    near, far = gaps_in_order(L, cam, 3)
    v, u = 16, 16
    assert np.allclose(near[:2, v, u] - far[:2, v, u], [0.2, 0.15], atol=1e-6) and np.isnan(near[2, v, u])
    assert near[0, v, u] > near[1, v, u]                         # nearest first (orthographic: larger z)
    big_near, big_far = largest_gap(L, cam)
    assert big_near[v, u] == near[0, v, u] and big_far[v, u] == far[0, v, u]
    with pytest.raises(ValueError, match="count"):
        gaps_in_order(L, cam, 0)
