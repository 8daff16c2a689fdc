"""Previews (stages.common.preview): view directions, framing and colours on analytic boxes."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from stages.common.preview import GREY, render_views, view_camera


def _box(extents, center=(0.0, 0.0, 0.0)):
    m = trimesh.creation.box(extents=extents)
    return np.asarray(m.vertices) + np.asarray(center), np.asarray(m.faces)


def _covered(img):
    """(H, W) bool: pixels that are not the white background."""
    return np.any(img < 250, axis=-1)


def test_each_view_sees_the_box_across_the_right_axes():
    """A 0.4 x 1.0 x 0.2 box (x, y, z): the front and back views show 0.4 across, the side views
    0.2; the height fills 1 / 1.1 of the picture in every view (the tallest extent here)."""
    V, F = _box((0.4, 1.0, 0.2))
    W, H = 100, 220
    img = render_views(V, F, views=("front", "side", "back", "left"), size=(W, H))
    assert img.shape == (H, 4 * W, 3) and img.dtype == np.uint8
    for i, across in enumerate((0.4, 0.2, 0.4, 0.2)):
        cov = _covered(img[:, i * W:(i + 1) * W])
        rows, cols = np.flatnonzero(cov.any(axis=1)), np.flatnonzero(cov.any(axis=0))
        px = 1.1 / H                                  # metres per pixel (height-limited)
        assert abs(len(rows) * px - 1.0) <= 2 * px
        assert abs(len(cols) * px - across) <= 2 * px
        assert abs(rows.mean() - (H - 1) / 2) <= 1 and abs(cols.mean() - (W - 1) / 2) <= 1   # centred


def test_view_directions_put_a_marker_where_the_eye_sees_it():
    """A small box at +x of a big one: in the front view it is on the right, in the back view on
    the left, in the side view (eye on +x) it covers the middle and is nearest the eye; from the
    top (eye on +y, up = -z) +x is still to the right."""
    Vb, Fb = _box((0.4, 0.4, 0.4))
    Vm, Fm = _box((0.1, 0.1, 0.1), center=(0.35, 0.0, 0.0))
    V, F = np.vstack([Vb, Vm]), np.vstack([Fb, Fm + len(Vb)])
    col = np.vstack([np.full((len(Vb), 3), 200), np.tile([[255, 0, 0]], (len(Vm), 1))]).astype(np.uint8)
    W = H = 120
    img = render_views(V, F, col, views=("front", "back", "side", "top"), size=(W, H))

    def red_cols(i):
        tile = img[:, i * W:(i + 1) * W].astype(int)
        red = (tile[..., 0] > 2 * tile[..., 1] + 20)
        return np.flatnonzero(red.any(axis=0))

    assert red_cols(0).min() > W / 2          # front: right half
    assert red_cols(1).max() < W / 2          # back: left half
    assert abs(red_cols(2).mean() - (W - 1) / 2) <= 2   # side: in the middle, in front
    assert red_cols(3).min() > W / 2          # top: right half


def test_grey_without_colours_and_shading_by_the_face():
    """Without colours every covered pixel is a shade of the grey; faces turned differently to
    the light get different shades (flat shading)."""
    V, F = _box((0.5, 0.5, 0.5))
    cam = view_camera("front", V, (64, 64))
    assert cam.projection == "orthographic"
    # a box turned 30 degrees about y shows two faces from the front
    a = np.radians(30)
    Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    img = render_views(V @ Ry.T, F, views=("front",), size=(64, 64))
    px = img[_covered(img)]
    assert np.all(px[:, 0] == px[:, 1]) and np.all(px[:, 1] == px[:, 2]) and px.max() <= GREY
    assert len(np.unique(px[:, 0])) >= 2


def test_bad_arguments_are_refused():
    V, F = _box((1, 1, 1))
    with pytest.raises(ValueError, match="views must be among"):
        render_views(V, F, views=("under",))
    with pytest.raises(ValueError, match="colors must be"):
        render_views(V, F, colors=np.zeros((3, 3), np.uint8))
    with pytest.raises(ValueError, match="F must be"):
        render_views(V, F[:0])


def test_fast_rays_match_the_renderers_first_hits():
    """render_views' own ray grid (only the box's projection, cast from in front of the box, world
    normals against the light turned into the world) gives the picture of the renderer's general
    first_hits path, grey and coloured, on a closed person-like body seen from every view: at
    most a few silhouette pixels differ (float32 ray origins one ulp apart)."""
    from stages.common.preview import render_views_reference
    from stages.complete.synthetic import person_like

    case = person_like(128)
    V, F = case.V, case.F
    rng = np.random.default_rng(0)
    col = rng.integers(0, 255, (len(V), 3)).astype(np.uint8)
    views = ("front", "side", "back", "left", "top")
    for c in (None, col):
        a = render_views(V, F, c, views=views, size=(96, 128)).astype(int)
        b = render_views_reference(V, F, c, views=views, size=(96, 128)).astype(int)
        assert a.shape == b.shape == (128, 96 * 5, 3)
        differ = np.abs(a - b).max(axis=2) > 1
        assert differ.sum() <= 0.002 * differ.size, differ.sum()
        assert (a != 255).any(axis=2).sum() > 0.1 * differ.size      # a picture (18 % of it), not a blank
