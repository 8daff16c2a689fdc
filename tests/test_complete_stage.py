"""The ``complete`` stage: variants, guarantees on the band-cut sphere, the stage wrapper."""
from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.io import read_ply, write_ply
from pipeline.stage import Inputs, Sample
from stages.complete.laplacian import is_watertight_manifold
from stages.complete.stage import CompleteParams, complete_variants, run
from stages.complete.synthetic import band_sphere


def _sphere_error(Y, p):
    return np.abs(np.linalg.norm(Y[p], axis=1) - 1).mean()


@pytest.mark.parametrize("mode", ["exact", "fast", "fast_plain"])
def test_ours_beats_linear_and_direct_on_band_sphere(mode):
    c = band_sphere(64, 32, 0.4)
    out, spec = complete_variants(c.V, c.F, c.interpolated,
                                  CompleteParams(variants=("ours", "linear", "direct"), k=25, mode=mode))
    e = {n: _sphere_error(v.V, c.interpolated) for n, v in out.items()}
    assert e["ours"] < 0.8 * e["linear"] and e["ours"] < 0.8 * e["direct"], e
    diag = np.linalg.norm(c.V.max(0) - c.V.min(0))
    assert np.abs(out["ours"].V[~c.interpolated] - c.V[~c.interpolated]).max() <= 1e-9 * diag
    for v in out.values():
        assert is_watertight_manifold(v.F, len(v.V))
    assert (len(spec.eigenvalues) == 25) == (mode == "exact")


@pytest.mark.parametrize("k, rel_width", [(16, None), (25, 0.1)])
def test_exact_and_fast_variants_agree(k, rel_width):
    """Fast mode gives exact mode's mesh where the sphere's spectrum has a gap wider than the
    filter's transition around the cutoff: the default width 0.2 at k = 16 (l = 3 | 4:
    eigenvalues 12 | 20 around the cutoff 16, +-25 %), the narrower 0.1 at k = 25 (20 | 30
    around 25, +-20 %; at 0.2 the transition reaches both and the meshes differ by 9 %)."""
    c = band_sphere(64, 32, 0.4)
    pe = CompleteParams(variants=("ours",), k=k, mode="exact")
    ve = complete_variants(c.V, c.F, c.interpolated, pe)[0]["ours"].V
    pf = CompleteParams(variants=("ours",), k=k) if rel_width is None else \
        CompleteParams(variants=("ours",), k=k, fast_rel_width=rel_width)
    vf = complete_variants(c.V, c.F, c.interpolated, pf)[0]["ours"].V
    move = np.linalg.norm(ve - c.V, axis=1).max()
    assert np.linalg.norm(ve - vf, axis=1).max() < 0.02 * move


def test_variants_validation():
    c = band_sphere(16, 8, 0.4)
    with pytest.raises(ValueError, match="variants must be"):
        complete_variants(c.V, c.F, c.interpolated, CompleteParams(variants=("ours", "magic")))
    with pytest.raises(ValueError, match="mode must be"):
        complete_variants(c.V, c.F, c.interpolated, CompleteParams(variants=("direct",), k=5, mode="slow"))


def _inputs(tmp_path, c, vertex=None, F=None):
    di, ds = tmp_path / "interpolate", tmp_path / "stitch"
    di.mkdir()
    ds.mkdir()
    write_ply(di / "interpolated.ply", c.V, c.F if F is None else F,
              vertex={"interpolated": c.interpolated.astype(np.uint8)} if vertex is None else vertex)
    write_ply(ds / "holed.ply", c.holed_V, c.holed_F)
    out = tmp_path / "out"
    out.mkdir()
    return Inputs(Sample("test", "sphere"), {"interpolate": di, "stitch": ds}), out


def test_stage_writes_every_variant(tmp_path):
    c = band_sphere(48, 24, 0.4)
    inputs, out = _inputs(tmp_path, c)
    run(inputs, CompleteParams(k=25, poisson_depth=6, preview=True), out)
    log = json.loads((out / "complete.json").read_text())
    src = read_ply(tmp_path / "interpolate" / "interpolated.ply")
    diag = np.linalg.norm(src.V.max(0) - src.V.min(0))
    for name in ("ours", "linear", "direct", "poisson"):
        m = read_ply(out / name / "complete.ply")
        assert (out / name / "preview.png").stat().st_size > 1000
        assert log["variants"][name]["watertight_manifold"] is True
        assert log["variants"][name]["seconds"] >= 0
        if name != "poisson":
            assert np.array_equal(m.vertex["interpolated"] > 0, c.interpolated)
    ours = read_ply(out / "ours" / "complete.ply")
    p = c.interpolated
    assert np.abs(ours.V[~p] - src.V[~p]).max() <= 1e-9 * diag     # read back from disk
    assert _sphere_error(ours.V, p) < _sphere_error(src.V, p)
    assert log["variants"]["ours"]["reset"] == len(log["variants"]["ours"]["reset_vertices"])
    assert log["k"] == 25 and log["bulge_threshold"] > 0
    spec = np.load(out / "spectral.npz")
    assert int(spec["k"]) == 25 and spec["coefficients"].ndim == 1  # fast mode: Chebyshev coefficients


def test_stage_exact_mode_writes_eigenvalues(tmp_path):
    c = band_sphere(32, 16, 0.4)
    inputs, out = _inputs(tmp_path, c)
    run(inputs, CompleteParams(variants=("ours", "direct"), k=20, mode="exact", preview=False), out)
    spec = np.load(out / "spectral.npz")
    assert spec["eigenvalues"].shape == (20,) and spec["coefficients"].shape == (20, 3)
    assert np.all(np.diff(spec["eigenvalues"]) >= -1e-9)


def test_stage_rejects_bad_inputs(tmp_path):
    c = band_sphere(16, 8, 0.4)
    inputs, out = _inputs(tmp_path / "a", c, vertex={"other": c.interpolated.astype(np.uint8)}) \
        if (tmp_path / "a").mkdir() is None else None
    with pytest.raises(InputError, match="interpolated"):
        run(inputs, CompleteParams(preview=False), out)
    (tmp_path / "b").mkdir()
    inputs, out = _inputs(tmp_path / "b", c, F=c.F[1:])
    with pytest.raises(InputError, match="closed"):
        run(inputs, CompleteParams(preview=False), out)
    (tmp_path / "c").mkdir()
    inputs, out = _inputs(tmp_path / "c", c, vertex={"interpolated": np.zeros(len(c.V), np.uint8)})
    with pytest.raises(InputError, match="some but not all"):
        run(inputs, CompleteParams(preview=False), out)


def test_stage_surface_counts_equal_a_fresh_check(tmp_path):
    """complete.json's surface report is counted once per mesh (shared topology, the repair's
    last check): it must equal a whole-mesh check of every written mesh."""
    from stages.interpolate.quality import surface_report

    c = band_sphere(48, 24, 0.4)
    inputs, out = _inputs(tmp_path, c)
    run(inputs, CompleteParams(k=25, poisson_depth=6, preview=False), out)
    log = json.loads((out / "complete.json").read_text())
    for name in ("ours", "linear", "direct", "poisson"):
        m = read_ply(out / name / "complete.ply")
        assert log["variants"][name]["surface"] == surface_report(m.V, m.F, True), name
        assert log["variants"][name]["watertight_manifold"] == is_watertight_manifold(m.F, len(m.V))


def test_stage_reads_the_input_surface_from_interpolate_json(tmp_path):
    """interpolate.json's surface of the very mesh (same vertex and face counts) is taken as
    linear's report, not recounted (a planted count shows it); one of another size is ignored."""
    from stages.interpolate.quality import surface_report

    c = band_sphere(48, 24, 0.4)
    for case, (nv, planted) in {"same": (len(c.V), 7), "other": (len(c.V) + 1, 7)}.items():
        inputs, out = _inputs(tmp_path / case if (tmp_path / case).mkdir() is None else None, c)
        surf = dict(surface_report(c.V.astype(np.float32), c.F, True), self_intersecting_faces=planted)
        (inputs["interpolate"] / "interpolate.json").write_text(
            json.dumps({"vertices": nv, "faces": len(c.F), "surface": surf}))
        run(inputs, CompleteParams(variants=("linear",), preview=False), out)
        got = json.loads((out / "complete.json").read_text())["variants"]["linear"]["surface"]
        assert got["self_intersecting_faces"] == (planted if case == "same" else 0), case
        assert {k: got[k] for k in ("watertight", "components", "euler", "genus")} == \
            {k: surf[k] for k in ("watertight", "components", "euler", "genus")}
