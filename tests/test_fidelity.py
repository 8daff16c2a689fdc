"""Issue 14 on tiny analytic cases: regions cut off by (smeared) discontinuities, offsets fitted
to known values (two planes at a known offset, a cylinder in front of a plane), the side strip
of a known width, and closed outputs free of self-intersections."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.camera import Camera
from stages.interpolate.quality import self_intersecting_faces, surface_report
from stages.stitch.align import rim_samples
from stages.stitch.offsets import fit_offsets, region_contacts
from stages.stitch.regions import depth_regions
from stages.stitch.stage import StitchParams, stitch


# --------------------------------------------------------------------------- analytic scenes
def step_planes(n=60, step=20.0, ramp=3):
    """A plane whose lower half is ``step`` pixels lower, the step smeared over ``ramp`` steep
    pixels (how BiNI integrates a hem over the legs); pixel size 1."""
    v = np.arange(n, dtype=float)[:, None].repeat(n, 1)
    z = np.where(v < n // 2, 0.0, -step)
    for k in range(ramp):                       # the smeared part: `ramp` steps of step / (ramp + 1)
        z[n // 2 + k] = -step * (k + 1) / (ramp + 1)
    return z


def cylinder_scene(n=96, R=10.0, T=20.0, zc=14.0):
    """Orthographic maps (pixel size 1) of a slab (the torso: |x| < 30, |y| < 40, z in [-T, 0],
    its sides rounded) with a horizontal cylinder (an arm: axis along x at y = 0, z = zc, radius
    R, from x = -44 to 44) in front of it; the arm sticks out of both sides of the slab.

    Returns camera, true front and back heights, the region of each front pixel (0 slab, 1 arm).
    """
    cam = Camera(width=n, height=n, pixel_size=1.0)
    x, y = cam.pixel_xy()
    slab = (np.abs(x) < 30) & (np.abs(y) < 40)
    # slab with rounded sides: front z = -T/2 + (T/2) sqrt(1 - (x/30)^2)^(1/4)-ish: use an ellipse in x
    e = np.clip(1 - (x / 30.0) ** 2, 0, None)
    sf = np.where(slab, -T / 2 + (T / 2) * np.sqrt(e), np.nan)
    sb = np.where(slab, -T / 2 - (T / 2) * np.sqrt(e), np.nan)
    arm = (np.abs(y) < R) & (np.abs(x) < 44)
    a = np.sqrt(np.clip(R ** 2 - y ** 2, 0, None))
    af, ab = zc + a, zc - a
    front = np.where(arm, af, sf)
    back = np.where(slab, sb, np.where(arm, ab, np.nan))
    return cam, front, back, np.where(arm, 1, np.where(slab, 0, -1))


# --------------------------------------------------------------------------- regions
def test_a_smeared_step_cuts_the_map_in_two():
    z = step_planes()
    r = depth_regions(z, 1.0, jump=10.0, slope=2.0, min_pixels=20)
    assert len(r.sizes) == 2
    top, bottom = r.labels[10, 30], r.labels[50, 30]
    assert top != bottom and (r.labels[:30] == top).all() and (r.labels[34:] == bottom).all()
    # the same total step as a gentle slope (one pixel of depth per pixel) stays one region
    gentle = -np.arange(60, dtype=float)[:, None].repeat(60, 1)
    assert len(depth_regions(gentle, 1.0).sizes) == 1


def test_a_sphere_with_its_steep_rim_is_one_region():
    cam = Camera(width=80, height=80, pixel_size=1.0)
    x, y = cam.pixel_xy()
    r2 = x ** 2 + y ** 2
    z = np.where(r2 < 35 ** 2, np.sqrt(np.clip(35 ** 2 - r2, 0, None)), np.nan)
    r = depth_regions(z, 1.0)
    assert len(r.sizes) == 1 and r.steep.any()             # the rim is steep, and it stays attached
    with pytest.raises(ValueError, match=r"height must be \(H, W\) float"):
        depth_regions(np.zeros((4, 4), int), 1.0)


def test_region_contacts_counts_touching_edges():
    lab = np.array([[0, 0, 1], [0, 2, 1], [-1, 2, 2]])
    a, b = region_contacts(lab)
    pairs = sorted(zip(a.tolist(), b.tolist()))
    assert pairs == [(0, 1), (0, 2), (0, 2), (1, 2), (1, 2)]


# --------------------------------------------------------------------------- offsets
def test_two_planes_at_a_known_offset_come_back_from_the_prior():
    """The front is two planes 20 px apart, but integration lost the step (both at 0). A body
    prior with the right step (inside the clothes by 3 px front and back) gives it back;
    without the prior the contacts keep the step as integration left it."""
    n = 60
    true_f = step_planes(n, 20.0, ramp=0)                      # a clean step (the jump rule)
    true_b = np.full((n, n), -40.0)
    lost = np.where(np.arange(n)[:, None] < n // 2, 0.0, -20.0 + 13.0) * np.ones((1, n))  # step off by 13
    hf = true_f - (true_f - lost)                               # = lost
    hb = true_b + 5.0                                           # back off by 5
    rf = depth_regions(hf + np.where(np.arange(n)[:, None] < n // 2, 0, -0.0), 1.0, jump=5.0, min_pixels=20)
    assert len(rf.sizes) == 2
    rb = depth_regions(hb, 1.0)
    pf, pb = true_f - 3.0, true_b + 3.0                          # the body, inside by 3 px
    empty = np.zeros(0, np.int64)
    fit = fit_offsets(hf, hb, rf.labels, rb.labels, empty, np.zeros(0), np.zeros(0), 1.0, pf, pb)
    top, bottom = rf.labels[5, 5], rf.labels[55, 5]
    step = (hf[55, 5] + fit.front[bottom]) - (hf[5, 5] + fit.front[top])
    assert abs(step - (-20.0)) < 0.25                           # the known offset, recovered
    mid = (hf + fit.front[rf.labels] + hb + fit.back[rb.labels]) / 2
    assert np.allclose(mid, (true_f + true_b) / 2, atol=0.25)   # the mid-surface is the body's
    nop = fit_offsets(hf, hb, rf.labels, rb.labels, empty, np.zeros(0), np.zeros(0), 1.0)
    assert abs(nop.front[bottom] - nop.front[top]) < 1e-6       # no prior: the step stays as given
    # a fitted prior (prior_share=0): the same relative offsets, the constant from the box
    rel = fit_offsets(hf, hb, rf.labels, rb.labels, empty, np.zeros(0), np.zeros(0), 1.0, pf + 7.0, pb + 7.0,
                      prior_share=0.0)
    assert np.allclose(np.diff(rel.front), np.diff(fit.front), atol=1e-6)   # the step, from the prior
    Hf, Hb = hf + rel.front[rf.labels], hb + rel.back[rb.labels]
    assert abs(np.nanmax(Hf) + np.nanmin(Hb)) < 1e-9            # z range centred on 0, not the prior's +7
    glob = fit_offsets(hf, hb, rf.labels, rb.labels, empty, np.zeros(0), np.zeros(0), 1.0, pf + 7.0, pb + 7.0)
    mid_shift = (glob.front[:, None] + glob.back[None]) / 2 - (fit.front[:, None] + fit.back[None]) / 2
    assert np.allclose(mid_shift, 7.0, atol=0.25)               # a given prior moves the mid-surface by its +7


def test_cylinder_in_front_of_a_plane_with_and_without_a_prior():
    cam, tf, tb, _ = cylinder_scene()
    rng = np.random.default_rng(3)
    rf = depth_regions(tf, 1.0)
    rb = depth_regions(tb, 1.0)
    assert len(rf.sizes) >= 2                                   # the arm is cut off the slab
    # integration's free offsets: every region of both maps shifted at random
    sf = rng.uniform(-15, 15, len(rf.sizes))
    sb = rng.uniform(-15, 15, len(rb.sizes))
    hf = tf + sf[np.maximum(rf.labels, 0)]
    hb = tb + sb[np.maximum(rb.labels, 0)]
    mask = np.isfinite(hf) & np.isfinite(hb)
    rim = rim_samples(np.where(mask, hf, np.nan), np.where(mask, hb, np.nan), mask)
    turns = np.maximum(rim.slope_f, rim.slope_b) >= 0.5
    pf = np.where(np.isfinite(tf), tf - 2.0, np.nan)            # the body, 2 px inside front and back
    pb = np.where(np.isfinite(tb), tb + 2.0, np.nan)
    fit = fit_offsets(hf, hb, rf.labels, rb.labels, rim.pix[turns], rim.rim_f[turns], rim.rim_b[turns], 1.0, pf, pb)
    ef = hf + fit.front[rf.labels] - tf
    eb = hb + fit.back[rb.labels] - tb
    ok_f, ok_b = np.isfinite(ef), np.isfinite(eb)
    assert np.median(np.abs(ef[ok_f])) < 0.5 and np.median(np.abs(eb[ok_b])) < 0.5     # within half a pixel
    # without the prior: the silhouette and the contacts alone. Integration keeps the steps
    # inside a map (the contacts hold) but each map has its own constant: the fit puts the back
    # against the front (the arm's and the slab's thickness come back) and centres the z range
    hf2, hb2 = tf + 6.5, tb - 11.0
    rim2 = rim_samples(np.where(mask, hf2, np.nan), np.where(mask, hb2, np.nan), mask)
    t2 = np.maximum(rim2.slope_f, rim2.slope_b) >= 0.5
    nop = fit_offsets(hf2, hb2, rf.labels, rb.labels, rim2.pix[t2], rim2.rim_f[t2], rim2.rim_b[t2], 1.0)
    Hf, Hb = hf2 + nop.front[rf.labels], hb2 + nop.back[rb.labels]
    assert abs(np.nanmax(Hf) + np.nanmin(Hb)) < 1e-9
    both = np.isfinite(tf) & np.isfinite(tb)
    assert np.median(np.abs((Hf - Hb - (tf - tb))[both])) < 0.5
    assert np.median(np.abs((Hf - tf)[np.isfinite(tf)] - np.median((Hf - tf)[np.isfinite(tf)]))) < 0.5


def test_fit_offsets_validates():
    z = np.zeros((4, 4))
    lab = np.zeros((4, 4), np.int64)
    e = np.zeros(0)
    with pytest.raises(ValueError, match=r"labels_back must be \(4, 4\)"):
        fit_offsets(z, z, lab, lab[:3], e.astype(int), e, e, 1.0)
    with pytest.raises(ValueError, match="center must be"):
        fit_offsets(z, z, lab, lab, e.astype(int), e, e, 1.0, center="mean")


def test_stitch_fit_recovers_the_arm_from_the_body_prior():
    """The stage kernel end to end: the regions, the fit and the moved maps."""
    cam, tf, tb, _ = cylinder_scene()
    rf = depth_regions(tf, 1.0)
    lost = np.where(rf.labels == rf.labels[48, 48], -9.0, 0.0)  # the arm's region lost 9 px
    h = stitch(tf + lost, tb + 4.0, cam, StitchParams(), prior_front=tf - 2.0, prior_back=tb + 2.0)
    assert h.stats["anchor"]["rule"] == "fit" and h.stats["anchor"]["prior"]
    v, u = np.divmod(h.pix, cam.width)
    front = h.side == 0
    err = h.V[front, 2] - tf[v[front], u[front]]
    assert np.median(np.abs(err)) < 0.5


def test_the_contact_weight_without_a_prior_is_its_own():
    """stitch's fit weighs the contacts by ``fit_contact_noprior`` when there is no body prior
    (recorded in the anchor stats) and by ``fit_contact`` when there is one: the no-prior result
    is the one of a fit with that contact weight, the prior result does not see it."""
    cam, tf, tb, _ = cylinder_scene()
    rf = depth_regions(tf, 1.0)
    lost = np.where(rf.labels == rf.labels[48, 48], -9.0, 0.0)
    hf, hb = tf + lost, tb + 4.0
    a = stitch(hf, hb, cam, StitchParams(fit_contact=1.0, fit_contact_noprior=3.0))
    b = stitch(hf, hb, cam, StitchParams(fit_contact=3.0, fit_contact_noprior=3.0))
    assert a.stats["anchor"]["contact_weight"] == 3.0 and not a.stats["anchor"]["prior"]
    assert np.array_equal(a.V, b.V)
    e = stitch(hf, hb, cam, StitchParams(fit_contact=1.0, fit_contact_noprior=1.0))
    assert not (a.V.shape == e.V.shape and np.array_equal(a.V, e.V))   # the weight matters here
    pf, pb = tf - 2.0, tb + 2.0
    c = stitch(hf, hb, cam, StitchParams(fit_contact_noprior=50.0), prior_front=pf, prior_back=pb)
    d = stitch(hf, hb, cam, StitchParams(), prior_front=pf, prior_back=pb)
    assert c.stats["anchor"]["contact_weight"] == 1.0 and np.array_equal(c.V, d.V)


# --------------------------------------------------------------------------- strip and surfaces
def test_strip_of_a_known_width_has_rows_from_its_own_gap():
    """A box 40 px wide whose front and back are flat (a wall all round): every column of the
    strip is as long as the box is thick, and gets ceil(thickness / h) - 1 points (ratio 1)."""
    from stages.interpolate.bridge import close_holed
    from stages.stitch.grid_mesh import grid_faces

    n = 50
    cam = Camera(width=n, height=n)
    m = np.zeros((n, n), bool)
    m[5:45, 5:45] = True
    thick = 7.3 * cam.pixel_size
    zf, zb = np.where(m, thick / 2, np.nan), np.where(m, -thick / 2, np.nan)
    T = grid_faces(m)
    c = close_holed(zf, zb, T, T, cam, ratio=1.0)
    edge = c.stats["edge_length"]
    expect = int(np.ceil(thick / edge)) - 1
    strip = c.side == 2
    assert c.rows == expect and c.stats["rows_capped"] == 0
    assert strip.sum() == c.stats["boundary_vertices"] * expect
    assert surface_report(c.V, c.F)["self_intersecting_faces"] == 0


def test_the_strip_bulges_to_the_rim_of_a_sphere():
    """Columns bulge out towards the rim: the strip of a sphere lies nearer the sphere than
    straight columns would (rim = 0), and nothing intersects. (Straight columns make every
    strip quad planar, and pymeshlab reports some coplanar neighbours as intersecting.)"""
    from stages.interpolate.bridge import close_holed
    from stages.interpolate.stage import holed_to_maps
    from tests.test_stitch import sphere_maps

    cam, zf, zb = sphere_maps(120, 50.0)
    h = stitch(zf, zb, cam, StitchParams(anchor="none"))
    mp = holed_to_maps(h.V, h.F, h.side, h.pix // 120, h.pix % 120, (120, 120))
    err = {}
    for rim in (0.0, 0.45):
        c = close_holed(mp.height_front, mp.height_back, mp.faces_front, mp.faces_back, cam, rim=rim)
        s = c.side == 2
        err[rim] = np.abs(np.linalg.norm(c.V[s], axis=1) - 50.0).mean()
    assert not self_intersecting_faces(c.V, c.F).any()
    assert err[0.45] < 0.8 * err[0.0]


def test_closed_outputs_have_no_self_intersections(tmp_path):
    """interpolate and every complete variant, on a small person-like case, leave watertight,
    in one piece and free of self-intersecting faces; the counts are in the stages' JSON."""
    from pipeline.io import read_json
    from pipeline.stage import Inputs, Sample
    from stages.complete.stage import CompleteParams, run as run_complete
    from stages.interpolate.stage import InterpolateParams, run as run_interpolate
    from stages.stitch.stage import run as run_stitch
    from tests.test_stitch import write_depth_folder

    cam, tf, tb, _ = cylinder_scene(80, R=8.0, T=16.0, zc=11.0)
    d = write_depth_folder(tmp_path / "depth", cam, tf.astype(np.float32), tb.astype(np.float32))
    outs = {k: tmp_path / k for k in ("stitch", "interpolate", "complete")}
    for o in outs.values():
        o.mkdir()
    sample = Sample("t", "s")
    run_stitch(Inputs(sample, {"depth": d}), StitchParams(preview=False), outs["stitch"])
    run_interpolate(Inputs(sample, {"stitch": outs["stitch"]}), InterpolateParams(preview=False), outs["interpolate"])
    run_complete(Inputs(sample, {"stitch": outs["stitch"], "interpolate": outs["interpolate"]}),
                 CompleteParams(k=60, poisson_depth=6, preview=False), outs["complete"])
    ij = read_json(outs["interpolate"] / "interpolate.json")
    assert ij["surface"] == {**ij["surface"], "self_intersecting_faces": 0, "watertight": True, "components": 1}
    cj = read_json(outs["complete"] / "complete.json")
    for name in ("ours", "linear", "direct", "poisson"):
        s = cj["variants"][name]["surface"]
        assert s["self_intersecting_faces"] == 0 and s["watertight"] and s["components"] == 1, (name, s)


def test_perspective_sphere_stays_where_it_is_and_closes_cleanly():
    """A perspective camera's origin is the eye: without a prior the fit keeps the front's depth
    (no box centring), puts the back against it, and the closed surface is clean."""
    from stages.interpolate.bridge import close_holed
    from stages.interpolate.stage import holed_to_maps

    n = 96
    cam = Camera(width=n, height=n, projection="perspective", K=((100.0, 0, 47.5), (0, 100.0, 47.5), (0, 0, 1)))
    v, u = np.mgrid[0:n, 0:n].astype(float)
    d = np.stack([(u - 47.5) / 100, -(v - 47.5) / 100, -np.ones_like(u)])
    c = np.array([0.0, 0.0, -3.0])[:, None, None]
    dd, b = (d ** 2).sum(0), (d * c).sum(0)
    disc = b ** 2 - dd * ((c ** 2).sum() - 0.8 ** 2)
    root = np.sqrt(np.where(disc > 0, disc, np.nan))
    near, far = (b - root) / dd, (b + root) / dd                # distances along the axis (d_z = -1)
    h = stitch(-near, -far + 0.3, cam, StitchParams())          # heights = -depth; the back off by 0.3
    assert h.stats["anchor"]["center"] == "none"
    mp = holed_to_maps(h.V, h.F, h.side, h.pix // n, h.pix % n, (n, n))
    cl = close_holed(mp.height_front, mp.height_back, mp.faces_front, mp.faces_back, cam)
    assert surface_report(cl.V, cl.F)["self_intersecting_faces"] == 0
    assert np.abs(np.linalg.norm(cl.V - [0.0, 0.0, -3.0], axis=1) - 0.8).max() < 0.03 * 0.8


# --------------------------------------------------------------------------- the benchmark's tables
def test_fidelity_bench_reads_the_run_listing_and_pairs_front_and_side():
    from bench.fidelity import frontal_and_side, listed_samples

    out = "ran 3 task(s)\n\noutputs (evaluate of each sample; ...):\n  p00\t/c/evaluate/a\n  p 01\t/c/evaluate/b\n"
    assert listed_samples(out) == {"p00": "/c/evaluate/a", "p 01": "/c/evaluate/b"} and listed_samples("nothing ran") == {}
    rows = [{"case": c, "sample": s, "ours_chamfer_cm": v, "poisson_chamfer_cm": v + d, "genus": 0}
            for c, s, v, d in (("render", "a", 1.0, 0.5), ("render", "b", 2.0, 0.5), ("side", "a", 3.0, -1.0),
                               ("side", "b", 5.0, 1.0), ("noprior", "a", 9.0, 0.0))]
    t = frontal_and_side(rows)
    mean = {r["view"]: r for r in t if r["sample"] == "mean"}
    assert mean["front"]["ours"] == 1.5 and mean["side"]["ours"] == 4.0 and mean["side"]["poisson"] == 4.0
    assert len(t) == 6 and frontal_and_side([r for r in rows if r["case"] != "side"]) == []


def test_pair_normal_equations_match_the_sparse_reference():
    from stages.stitch.offsets import pair_normal_equations, pair_normal_equations_reference

    rng = np.random.default_rng(5)
    n, m = 7, 500
    c1, c2 = rng.integers(0, n, m), rng.integers(0, n, m)
    c2[:20] = c1[:20]                                  # both terms on one unknown
    v1, v2, b, w = rng.normal(size=m), rng.normal(size=m), rng.normal(size=m), rng.uniform(0.1, 2, m)
    N, y = pair_normal_equations(c1, c2, v1, v2, b, w, n)
    N0, y0 = pair_normal_equations_reference(c1, c2, v1, v2, b, w, n)
    assert np.allclose(N, N0, rtol=1e-12, atol=1e-12) and np.allclose(y, y0, rtol=1e-12, atol=1e-12)
    assert np.allclose(N, N.T)


def two_limbs_scene(n=64, R=8.0, apart=20.0):
    """Orthographic maps (pixel size 1) of two horizontal cylinders one behind the other (legs
    seen from the side: axis along x, |x| < 25, y = 0, radius R, at z = +apart and -apart): the
    front map sees the near one, the back map the far one, the body's gap lies between them.

    Returns camera, true front and back heights, the body's first entry / last exit (the
    cylinders themselves) and its gap (near limb's exit, far limb's entry)."""
    cam = Camera(width=n, height=n, pixel_size=1.0)
    x, y = cam.pixel_xy()
    a = np.sqrt(np.clip(R ** 2 - y ** 2, 0, None))
    on = (np.abs(y) < R) & (np.abs(x) < 25)
    nan = lambda z: np.where(on, z, np.nan)
    return cam, nan(apart + a), nan(-apart - a), nan(apart + a), nan(-apart - a), (nan(apart - a), nan(-apart + a))


def test_two_limbs_one_behind_the_other_keep_their_depths_when_layered():
    """Front and back meet at the rim for one limb; for two limbs the body's gap says they do
    not: the layered fit puts each map on its own limb, the mid-surface fit collapses them."""
    cam, tf, tb, pf, pb, gap = two_limbs_scene()
    rf, rb = depth_regions(tf, 1.0), depth_regions(tb, 1.0)
    hf, hb = tf - 13.0, tb + 21.0                              # integration's free offsets
    mask = np.isfinite(hf) & np.isfinite(hb)
    rim = rim_samples(np.where(mask, hf, np.nan), np.where(mask, hb, np.nan), mask)
    args = (hf, hb, rf.labels, rb.labels, rim.pix, rim.rim_f, rim.rim_b, 1.0, pf - 1.0, pb + 1.0)
    lay = fit_offsets(*args, gap_near=gap[0], gap_far=gap[1], layered_gap=5.0, layered_rim=3)
    ef = hf + lay.front[rf.labels] - tf
    eb = hb + lay.back[rb.labels] - tb
    assert np.nanmedian(np.abs(ef)) < 1.5 and np.nanmedian(np.abs(eb)) < 1.5   # the body's 1 px, not 40
    assert lay.terms["layered"]["count"] == 2 * int(mask.sum()) and "silhouette" not in lay.terms
    # told the clothing's thickness (the body lies 1 px inside each map), the fit is exact
    worn = fit_offsets(*args, gap_near=gap[0], gap_far=gap[1], layered_gap=5.0, layered_rim=3, layered_cloth=1.0)
    assert np.nanmax(np.abs(hf + worn.front[rf.labels] - tf)) < 1e-6
    assert np.nanmax(np.abs(hb + worn.back[rb.labels] - tb)) < 1e-6
    mid = fit_offsets(*args)                                    # without the gap: collapsed at the rim
    assert np.nanmedian(np.abs(hf + mid.front[rf.labels] - tf)) > 10.0
    # a gap shorter than layered_gap changes nothing
    short = fit_offsets(*args, gap_near=gap[0], gap_far=gap[1], layered_gap=100.0, layered_rim=3)
    assert np.allclose(short.front, mid.front) and np.allclose(short.back, mid.back)


def test_tight_gap_drops_the_layers_under_loose_clothing():
    from stages.stitch.stage import tight_gap

    mask = np.zeros((40, 40), bool)
    mask[5:35, 5:35] = True                                     # a wide skirt
    body = np.zeros_like(mask)
    body[10:30, 8:14] = body[10:30, 26:32] = True               # two legs inside it, and one leg
    mask[5:35, 24:35] = False
    mask[10:30, 26:32] = True                                   # that the garment does not cover
    body_mask = body
    g = (np.where(body, 5.0, np.nan), np.where(body, -5.0, np.nan))
    near, far = tight_gap(g, mask, body_mask, 1.0, 2.0)
    assert np.isfinite(near[10:30, 26:32]).all()                # bare: kept
    assert np.isnan(near[12:28, 9:13]).all()                    # deep inside the skirt: dropped
