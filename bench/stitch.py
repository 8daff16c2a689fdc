"""Benchmark of ``stitch`` and ``interpolate`` on the synthetic people.

1. Alignment accuracy, ``align=contour`` and the stage's default ``anchor=fit`` (one offset per
   region of each map, :mod:`stages.stitch.offsets`, here without a body prior) against the
   paper's ``align=top`` (the baseline), on
   front/back depth maps of every ``data/synthetic/meshes/*.ply`` person with free offsets:
   * ``oracle``: the renderer's depth maps (512²) plus random offsets per map;
   * ``bini``: BiNI (:mod:`stages.depth.bini`, k = 2) integrated from the renderer's oracle
     normals (the back map from the flipped back normals), at ``--bini-res`` (default 256² to
     keep the run short); each 4-connected component has BiNI's own zero-mean offset.
   The error at a pixel is ``|delta_est - delta_true|``, where ``delta_true`` is the shift of the
   back map that puts ``z_b - z_f`` on the ground truth's; reported as the median over the mask
   in millimetres and pixels. ``floor_mm`` is the same error for the best constant offset per
   component: what is left of it is BiNI's drift, which no offset rule removes.
2. Speed: both stages (kernels, no I/O) at 512² on the oracle maps, with vertex counts.
3. ``--against REV`` (issue 15): stitch + interpolate of this tree against another commit's code
   (a ``git worktree`` of REV), each with its own default parameters, on the same inputs (the
   renderer's 512² maps with small offsets, the body prior's depth as the stitch prior), in
   fresh processes that alternate (REV, this tree, REV, ...), best of ``--repeats`` per person;
   the ratio per person and over the sum. ``--speed-only`` skips parts 1 and 2.

Run: ``.venv/bin/python -m bench.stitch [--bini-res 256] [--no-bini] [--against 658ee29 [--speed-only]]``
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

from bench.common import Timer, print_table, write_results
from pipeline.camera import Camera

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


def offset_error(hf_in, hb_in, hf_gt, hb_gt, offset, labels):
    """Median over the common mask of |offset - delta_true| (heights' units), and the same for the
    best constant offset per component (the floor no offset rule can beat: integration drift)."""
    true = (hb_gt - hb_in) - (hf_gt - hf_in)
    ok = np.isfinite(true) & np.isfinite(offset)
    best = np.full(true.shape, np.nan)
    for c in np.unique(labels[ok]):
        sel = ok & (labels == c)
        best[sel] = np.median(true[sel])
    return float(np.median(np.abs(offset[ok] - true[ok]))), float(np.median(np.abs(best[ok] - true[ok])))


def time_kernels(people: list[str], repeats: int, res: int = 512) -> dict:
    """Best-of-``repeats`` seconds of ``stitch`` and ``close_holed`` per person, with the default
    parameters of whichever tree's ``stages`` is imported (only calls that exist at 658ee29)."""
    import time

    from pipeline.io import load_mesh
    from stages.common.render import Renderer
    from stages.interpolate.bridge import close_holed
    from stages.interpolate.stage import holed_to_maps
    from stages.stitch.stage import StitchParams, stitch

    out = {}
    for name in people:
        base = os.path.join(ROOT, "data", "synthetic", "meshes", name)
        m, b = load_mesh(base + ".ply"), load_mesh(base + "_body.ply")
        cam = Camera.look_from_front(res, res, m.V.min(0), m.V.max(0))
        r, rb = Renderer(m.V, m.F).render(cam), Renderer(b.V, b.F).render(cam)
        hf, hb = r.depth_front.astype(np.float64) + 0.01, r.depth_back.astype(np.float64) - 0.02
        pf = np.where(rb.mask, rb.depth_front, np.nan).astype(np.float64)
        pb = np.where(rb.mask, rb.depth_back, np.nan).astype(np.float64)
        best = None
        for _ in range(repeats):
            t0 = time.perf_counter()
            h = stitch(hf, hb, cam, StitchParams(), prior_front=pf, prior_back=pb)
            t1 = time.perf_counter()
            mp = holed_to_maps(h.V, h.F, h.side, h.pix // cam.width, h.pix % cam.width, (cam.height, cam.width))
            t2 = time.perf_counter()
            c = close_holed(mp.height_front, mp.height_back, mp.faces_front, mp.faces_back, cam)
            t3 = time.perf_counter()
            cur = (t1 - t0, t3 - t1, t2 - t1)
            best = cur if best is None or sum(cur[:2]) < sum(best[:2]) else best
        out[name] = {"stitch_s": best[0], "interpolate_s": best[1], "closed_V": int(len(c.V))}
    return out


def _timed_in(tree: str, people: list[str], repeats: int) -> dict:
    """:func:`time_kernels` in a fresh process whose ``stages`` / ``pipeline`` come from ``tree``."""
    code = ("import sys, json, importlib.util as u; sys.path.insert(0, sys.argv[1]); "
            "s = u.spec_from_file_location('bench_stitch_timing', sys.argv[2]); m = u.module_from_spec(s); "
            "s.loader.exec_module(m); print(json.dumps(m.time_kernels(sys.argv[4:], int(sys.argv[3]))))")
    env = dict(os.environ, PYTHONPATH=tree)
    proc = subprocess.run([sys.executable, "-c", code, tree, os.path.abspath(__file__), str(repeats), *people],
                          cwd=tree, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"timing in {tree} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def against(rev: str, people: list[str], rounds: int, repeats: int) -> list[dict]:
    """Part 3 of the module docstring: rows per person and a total, this tree against ``rev``."""
    here = os.path.abspath(ROOT)
    with tempfile.TemporaryDirectory(prefix="bench_stitch_") as tmp:
        old = os.path.join(tmp, "rev")
        subprocess.run(["git", "-C", here, "worktree", "add", "--detach", "-q", old, rev], check=True)
        try:
            best = {"rev": {}, "here": {}}
            for _ in range(rounds):
                for which, tree in (("rev", old), ("here", here)):
                    for p, t in _timed_in(tree, people, repeats).items():
                        cur = best[which].get(p)
                        if cur is None or t["stitch_s"] + t["interpolate_s"] < cur["stitch_s"] + cur["interpolate_s"]:
                            best[which][p] = t
        finally:
            subprocess.run(["git", "-C", here, "worktree", "remove", "--force", old], check=False)
    rows = []
    for p in people + ["sum"]:
        if p == "sum":
            a = {k: sum(best["rev"][q][k] for q in people) for k in ("stitch_s", "interpolate_s")}
            b = {k: sum(best["here"][q][k] for q in people) for k in ("stitch_s", "interpolate_s")}
            va = vb = None
        else:
            a, b = best["rev"][p], best["here"][p]
            va, vb = a["closed_V"], b["closed_V"]
        ta, tb = a["stitch_s"] + a["interpolate_s"], b["stitch_s"] + b["interpolate_s"]
        rows.append({"case": p, "rev": rev, "rev_stitch_s": a["stitch_s"], "rev_interpolate_s": a["interpolate_s"],
                     "rev_s": ta, "stitch_s": b["stitch_s"], "interpolate_s": b["interpolate_s"], "seconds": tb,
                     "speedup": ta / tb, "rev_closed_V": va, "closed_V": vb})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--bini-res", type=int, default=256)
    ap.add_argument("--no-bini", action="store_true")
    ap.add_argument("--against", default=None, help="a commit to time stitch + interpolate against (part 3)")
    ap.add_argument("--speed-only", action="store_true", help="only part 3")
    ap.add_argument("--people", nargs="+", default=None, help="part 3: these people (default: all 8)")
    ap.add_argument("--rounds", type=int, default=2, help="part 3: alternating rounds of fresh processes")
    ap.add_argument("--repeats", type=int, default=2, help="part 3: runs per person in each process")
    args = ap.parse_args()
    if args.against:
        people = args.people or sorted(os.path.basename(p)[:-4] for p in glob.glob(
            os.path.join(ROOT, "data", "synthetic", "meshes", "*.ply")) if not p.endswith("_body.ply"))
        rows = against(args.against, people, args.rounds, args.repeats)
        print_table(rows, ["case", "rev", "rev_stitch_s", "rev_interpolate_s", "rev_s", "stitch_s", "interpolate_s",
                           "seconds", "speedup", "rev_closed_V", "closed_V"],
                    f"stitch + interpolate at {args.res}^2: this tree against {args.against} (each its defaults)")
        write_results("stitch_speed", rows, extra={"against": args.against, "rounds": args.rounds,
                                                   "repeats": args.repeats, "load_after": os.getloadavg()})
        if args.speed_only:
            return

    from pipeline.io import load_mesh
    from stages.common.render import Renderer
    from stages.interpolate.bridge import close_holed
    from stages.interpolate.stage import holed_to_maps
    from stages.stitch.align import align_back
    from stages.stitch.stage import StitchParams, fit_regions, stitch

    paths = sorted(p for p in glob.glob(os.path.join(ROOT, "data", "synthetic", "meshes", "*.ply"))
                   if not p.endswith("_body.ply"))
    if not paths:
        raise SystemExit("no meshes in data/synthetic/meshes")
    rng = np.random.default_rng(0)
    acc, speed = [], []
    for path in paths:
        name = os.path.basename(path)[:-4]
        m = load_mesh(path)
        rend = Renderer(m.V, m.F)
        inputs = {}
        cam = Camera.look_from_front(args.res, args.res, m.V.min(0), m.V.max(0))
        r = rend.render(cam)
        gtf, gtb = r.depth_front.astype(np.float64), r.depth_back.astype(np.float64)
        o = rng.uniform(-0.5, 0.5, 2)
        inputs["oracle"] = (cam, gtf, gtb, gtf + o[0], gtb + o[1])
        if not args.no_bini:
            from stages.depth.bini import bilateral_integration

            cb = Camera.look_from_front(args.bini_res, args.bini_res, m.V.min(0), m.V.max(0))
            rb = rend.render(cb)
            with Timer() as tb:
                zf = bilateral_integration(rb.normal_front, rb.mask, pixel_size=cb.pixel_size, nonpositive="clamp")
                zb = bilateral_integration(-rb.normal_back, rb.mask, pixel_size=cb.pixel_size, nonpositive="clamp")
            inputs["bini"] = (cb, rb.depth_front.astype(np.float64), rb.depth_back.astype(np.float64),
                              zf.depth, zb.depth)
        for kind, (c, gf, gb, hf, hb) in inputs.items():
            for method in ("top", "contour"):
                with Timer() as t:
                    al = align_back(hf, hb, method)
                e, floor = offset_error(hf, hb, gf, gb, al.offset, al.labels)
                acc.append({"case": f"{name}/{kind}{c.width}", "method": method, "seconds": t.seconds,
                            "offset_err_mm": 1000 * e, "offset_err_px": e / c.pixel_size,
                            "floor_mm": 1000 * floor})
            # the stage's default: one offset per region of each map, no body prior here
            with Timer() as t:
                hf2, hb2, _, _, _ = fit_regions(hf, hb, c, StitchParams())
            shift = (hb2 - hb) - (hf2 - hf)                      # what the fit did to z_b - z_f
            e, floor = offset_error(hf, hb, gf, gb, shift, al.labels)
            acc.append({"case": f"{name}/{kind}{c.width}", "method": "fit", "seconds": t.seconds,
                        "offset_err_mm": 1000 * e, "offset_err_px": e / c.pixel_size, "floor_mm": 1000 * floor})
        # speed at full resolution, oracle maps with offsets
        cam, gf, gb, hf, hb = inputs["oracle"]
        for method in ("top", "contour", "fit"):
            sp = StitchParams(anchor="fit") if method == "fit" else StitchParams(anchor="none", align=method)
            with Timer() as ts:
                h = stitch(hf, hb, cam, sp)
            mp = holed_to_maps(h.V, h.F, h.side, h.pix // cam.width, h.pix % cam.width, (cam.height, cam.width))
            with Timer() as ti:
                c = close_holed(mp.height_front, mp.height_back, mp.faces_front, mp.faces_back, cam)
            speed.append({"case": f"{name}/{cam.width}", "method": f"align={method}" if method != "fit" else "anchor=fit", "seconds": ts.seconds + ti.seconds,
                          "stitch_s": ts.seconds, "interpolate_s": ti.seconds, "holed_V": len(h.V),
                          "closed_V": len(c.V), "interp_V": int(c.interpolated.sum()), "rows": c.rows,
                          "loops": c.stats["boundary_loops"], "discarded": h.stats["discarded_back"]})
    print_table(acc, ["case", "method", "offset_err_mm", "offset_err_px", "floor_mm", "seconds"],
                "front-back offset error against the ground truth (median over the mask)")
    summary = []
    for kind in sorted({r["case"].split("/")[1] for r in acc}):
        for method in ("top", "contour", "fit"):
            errs = [r["offset_err_mm"] for r in acc if r["method"] == method and r["case"].endswith("/" + kind)]
            floors = [r["floor_mm"] for r in acc if r["method"] == method and r["case"].endswith("/" + kind)]
            summary.append({"case": f"median over people/{kind}", "method": method, "seconds": 0.0,
                            "offset_err_mm": float(np.median(errs)), "offset_err_px": None,
                            "floor_mm": float(np.median(floors))})
    print_table(summary, ["case", "method", "offset_err_mm", "floor_mm"], "summary (contour should beat top)")
    print_table(speed, ["case", "method", "stitch_s", "interpolate_s", "holed_V", "closed_V", "interp_V", "rows",
                        "loops", "discarded"], "speed and sizes at full resolution")
    write_results("stitch", acc + summary + speed)


if __name__ == "__main__":
    main()
