"""Benchmark of the depth stage's priors: the rim term (front + back integrated together) and the
clothing band, with network and with ground-truth normals, scored where they act.

For each setting, ``python -m pipeline run DATASET --until stitch`` with the setting's ``--set``
flags (the stages upstream come from the cache), then per person: the mean distance from the
stitched front + back mesh (``holed.ply``, before the side strip and the completion) to the scan,
in cm, and each depth map's mean |error| against the scan's true depth (rendered through the same
camera) after removing its median offset ("shape") and without ("raw"). Prints a table and
writes ``bench/results/<name>.json``.

    .venv/bin/python -m bench.depth_priors [--dataset synthetic] [--settings plain,rim,rim+band,...]
        [--normals network,render] [--name depth_priors]

Settings (each on top of params.yaml; ``depth.trust_rendered=false`` so that the rendered
normals take the same integration as the network's):

    plain      rim_weight 0, band_weight 0: each map alone, as before the rim term
    band       the clothing band only
    rim        the rim term only
    rim+band   both (the defaults for predicted normals)
"""
from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench.common import print_table, write_results

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = {
    "plain": ["depth.rim_weight=0", "depth.band_weight=0"],
    "band": ["depth.rim_weight=0"],
    "rim": ["depth.band_weight=0"],
    "rim+band": [],
}


def score(cache: Path, stitch_dir: Path) -> dict:
    """holed -> scan distance and depth-map errors of one sample (cm)."""
    from pipeline import io
    from pipeline.camera import Camera
    from pipeline.io import read_ply
    from stages.common.render import Renderer
    from stages.evaluate.distance import point_mesh_distance

    def meta(stage, key):
        return json.loads((cache / stage / key / "meta.json").read_text())

    dk = meta("stitch", stitch_dir.name)["key_parts"]["inputs"]["depth"]
    nk = meta("depth", dk)["key_parts"]["inputs"]["normals"]
    pk = meta("normals", nk)["key_parts"]["inputs"]["prepare"]
    gt = read_ply(cache / "prepare" / pk / "gt.ply")
    Vg, Fg = np.asarray(gt.V, float), np.asarray(gt.F)
    cam = Camera.load(stitch_dir / "camera.json")
    holed = read_ply(stitch_dir / "holed.ply")
    dist = point_mesh_distance(cam.to_world(np.asarray(holed.V, float)), Vg, Fg).distance
    r = Renderer(Vg, Fg).render(Camera.load(cache / "depth" / dk / "camera.json"))
    out = {"holed_cm": 100 * float(dist.mean())}
    for side, true in (("front", r.depth_front), ("back", r.depth_back)):
        z = io.read_exr_channel(cache / "depth" / dk / f"depth_{side}.exr", "Z")
        ok = np.isfinite(z) & r.mask
        e = z[ok] - true[ok]
        out[f"{side}_raw_cm"] = 100 * float(np.abs(e).mean())
        out[f"{side}_shape_cm"] = 100 * float(np.abs(e - np.median(e)).mean())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", default="synthetic")
    ap.add_argument("--settings", default="plain,band,rim,rim+band")
    ap.add_argument("--normals", default="network,render")
    ap.add_argument("--cache", default=str(ROOT / "cache"))
    ap.add_argument("--name", default="depth_priors")
    args = ap.parse_args()
    cache = Path(args.cache)
    records = []
    for source in args.normals.split(","):
        for setting in args.settings.split(","):
            sets = [f"normals.source={source}", "depth.trust_rendered=false"] + SETTINGS[setting]
            cmd = [sys.executable, "-m", "pipeline", "run", args.dataset, "-j", "1", "--until", "stitch",
                   "--cache", str(cache)]
            for s in sets:
                cmd += ["--set", s]
            t = time.perf_counter()
            proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
            if proc.returncode != 0:
                raise SystemExit(f"{' '.join(cmd)} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
            rows = re.findall(r"^  (\S+)\t(\S+)$", proc.stdout, re.M)
            for name, d in rows:
                d = Path(d)
                if d.parent.name != "stitch":
                    continue
                rec = {"normals": source, "setting": setting, "person": name, **score(cache, d)}
                records.append(rec)
                print(f"{source:8s} {setting:9s} {name:16s} holed {rec['holed_cm']:.3f} cm", flush=True)
            print(f"{source} {setting}: {time.perf_counter() - t:.0f} s", flush=True)
    cols = ["normals", "setting", "holed_cm", "front_shape_cm", "back_shape_cm", "front_raw_cm", "back_raw_cm"]
    summary = []
    for source in args.normals.split(","):
        for setting in args.settings.split(","):
            rs = [r for r in records if r["normals"] == source and r["setting"] == setting]
            if rs:
                summary.append({"normals": source, "setting": setting, "person": "MEAN",
                                **{c: float(np.mean([r[c] for r in rs])) for c in cols[2:]}})
    print_table(summary, cols, title="depth priors: stitched front + back vs the scan (cm), mean over the people")
    write_results(args.name, records, {"summary": summary})


if __name__ == "__main__":
    main()
