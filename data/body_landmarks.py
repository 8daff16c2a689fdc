"""Detect the generated people with mediapipe and cache what the landmark calibration learns from.

For every ``gen_*.ply`` (clothed, vertex colours) with its ``gen_*_body.ply`` (the compact body
model's topology) in ``--people`` (default ``cache/train_people2``, ~437 people that are *not*
the 8 bundled benchmark people), this renders the clothed person exactly as ``bench/body.py``
renders the bundled ones (512², orthographic ``Camera.look_from_front`` up=z front=-y margin
0.05, ``shade``), runs the body stage's detector (:func:`stages.body.detect.detect_person`) and
writes ``<out>/<name>.npz`` with

    keypoints (33, 2) px, visibility (33,), world (33, 3) m (NaN when mediapipe gave none)
    true_uv (33, 2) px       the model's regressor applied to the true body, projected
    true_kp (33, 3)          the same in the camera frame (metres)
    mask (H, W) bool packed  (``np.unpackbits(mask_bits)[:H*W]``), pixel_size, center (2,)

People mediapipe finds nothing in get ``found = False``. Existing files are skipped, so an
interrupted run resumes; the calibration (:mod:`data.body_calibration`) then reads the folder
in seconds.

Run: ``nice -n 5 .venv/bin/python -m data.body_landmarks [--people DIR] [--out cache/body_landmarks]
[--limit N]`` (about 0.5 s per person on one core).
"""
from __future__ import annotations

import argparse
import glob
import os
import time

import numpy as np

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


def render_person(V, F, colors, resolution: int = 512):
    """The bench's view of one clothed person: (camera, shaded RGB image (H, W, 3) uint8, mask (H, W) bool)."""
    from pipeline.camera import Camera
    from stages.common.render import Renderer, shade

    cam = Camera.look_from_front(resolution, resolution, V.min(0), V.max(0), up="z", front="-y", margin=0.05)
    r = Renderer(V, F, colors).render(cam)
    return cam, shade(r), r.mask


def one(path: str, out_path: str, model) -> bool:
    """Render, detect and write one person's record; True when mediapipe found the person."""
    from stages.body.detect import detect_person
    from stages.prepare.stage import load_scan

    V, F, colors = load_scan(path)
    Vb, _, _ = load_scan(path[:-4] + "_body.ply")
    if len(Vb) != len(model.template):
        raise ValueError(f"{path[:-4]}_body.ply: expected {len(model.template)} vertices (the model's "
                         f"topology), got {len(Vb)}")
    cam, image, mask = render_person(V, F, colors)
    true_kp = model.regressor @ cam.to_camera(Vb)
    det = detect_person(np.ascontiguousarray(image[..., :3]))
    nan = np.full((33, 2), np.nan)
    rec = {"found": det is not None,
           "keypoints": nan if det is None else det.keypoints,
           "visibility": np.zeros(33) if det is None else det.visibility,
           "world": np.full((33, 3), np.nan) if det is None or det.world is None else det.world,
           "true_uv": cam.project(true_kp)[0], "true_kp": true_kp,
           "mask_bits": np.packbits(mask.ravel()), "shape": np.array(mask.shape),
           "pixel_size": np.float64(cam.pixel_size), "center": np.asarray(cam.center[:2], np.float64)}
    tmp = out_path + ".tmp.npz"
    np.savez_compressed(tmp, **rec)
    os.replace(tmp, out_path)
    return det is not None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--people", default=os.path.join(ROOT, "cache", "train_people2"))
    ap.add_argument("--out", default=os.path.join(ROOT, "cache", "body_landmarks"))
    ap.add_argument("--limit", type=int, default=0, help="at most this many people (0: all)")
    args = ap.parse_args()
    from stages.body.model import load_model

    model = load_model()
    os.makedirs(args.out, exist_ok=True)
    paths = sorted(p for p in glob.glob(os.path.join(args.people, "gen_*.ply")) if not p.endswith("_body.ply")
                   and os.path.exists(p[:-4] + "_body.ply"))
    if args.limit:
        paths = paths[:args.limit]
    t0, found, done = time.time(), 0, 0
    for k, p in enumerate(paths):
        name = os.path.basename(p)[:-4]
        dst = os.path.join(args.out, name + ".npz")
        if os.path.exists(dst):
            continue
        found += one(p, dst, model)
        done += 1
        if done % 10 == 0:
            print(f"{k + 1}/{len(paths)} {name}: {done} done, {found} found, {time.time() - t0:.0f} s", flush=True)
    print(f"finished: {done} new records ({found} with a person) in {time.time() - t0:.0f} s -> {args.out}")


if __name__ == "__main__":
    main()
