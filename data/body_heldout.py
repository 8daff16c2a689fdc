"""Score the body fit on held-out generated people: where its defaults were chosen (not on the benchmark).

Reads the detections :mod:`data.body_landmarks` cached (``cache/body_landmarks/gen_*.npz``) of
the generated people with an *odd* seed (the calibration learns from the even ones), fits each
with :func:`stages.body.fit.fit_body` and scores it as ``bench/body.py`` scores the 8 bundled
people: mean joint error after a similarity alignment (cm), front silhouette IoU against the
true body, side IoU after centring the fit's depth on the true body's. The clothed person is
rendered again (as :mod:`data.body_landmarks` rendered it) for the skin pixels of the fit's skin
term (:func:`stages.body.skin.skin_mask`). The 8 bundled people are never read, so the fit's
defaults can be chosen here and only reported there. ``--json FILE`` writes every person's
scores and the means.

Which leg is forward: ``stride_cm`` is the depth of the left ankle less the right one's (camera
z, + towards the camera), true and fitted; where the true stride is over 5 cm the fit's sign is
scored (``stride_ok``), and the summary counts the right signs (half of them is what a coin
gives).

Run: ``nice -n 5 .venv/bin/python -m data.body_heldout [--start 0] [--count 24] [--set KEY=VALUE ...]``
(a few seconds per person; prints one line per person and the means).
"""
from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import os
import time

import numpy as np

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
EYE = tuple(map(tuple, np.eye(4).tolist()))
MIN_STRIDE_CM = 5.0     # a smaller stride's sign is not scored (a standing person's feet differ by ~1-3 cm)


def stride_cm(joints: np.ndarray) -> float:
    """(33, 3) camera-frame landmarks (metres, z towards the camera) -> left ankle's depth less the right's, cm."""
    from stages.body.model import BLAZEPOSE

    return float(100 * (joints[BLAZEPOSE.index("left_ankle"), 2] - joints[BLAZEPOSE.index("right_ankle"), 2]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--records", default=os.path.join(ROOT, "cache", "body_landmarks"))
    ap.add_argument("--people", default=os.path.join(ROOT, "cache", "train_people2"))
    ap.add_argument("--start", type=int, default=0, help="first held-out person (in seed order)")
    ap.add_argument("--count", type=int, default=24)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a BodyFitParams field")
    ap.add_argument("--json", default="", help="write the per-person scores and the means to this file")
    args = ap.parse_args()

    from bench.body import iou, procrustes_error
    from data.body_landmarks import render_person
    from data.export_body_model import COCO_TO_BLAZEPOSE
    from pipeline.camera import Camera
    from stages.body.fit import BodyFitParams, fit_body
    from stages.body.model import BLAZEPOSE, load_model
    from stages.body.skin import skin_mask
    from stages.common.render import Renderer
    from stages.prepare.stage import load_scan

    over = {}
    for kv in args.set:
        k, v = kv.split("=", 1)
        over[k] = type(getattr(BodyFitParams(), k))(v)
    params = BodyFitParams(**over)
    model = load_model()
    joints = np.array(sorted(BLAZEPOSE.index(b) for b in COCO_TO_BLAZEPOSE.values()))
    files = [f for f in sorted(glob.glob(os.path.join(args.records, "gen_*.npz"))) if int(f[-9:-4]) % 2 == 1]
    files = files[args.start:args.start + args.count]
    if not files:
        raise SystemExit(f"no held-out records in {args.records}: run `python -m data.body_landmarks` first")
    rows, secs, people = [], [], []
    for f in files:
        name = os.path.basename(f)[:-4]
        with np.load(f) as z:
            if not bool(z["found"]):
                continue
            H, W = (int(x) for x in z["shape"])
            mask = np.unpackbits(z["mask_bits"])[:H * W].reshape(H, W).astype(bool)
            kp, vis, world, true_kp = z["keypoints"], z["visibility"], z["world"], z["true_kp"]
        V, F, colors = load_scan(os.path.join(args.people, name + ".ply"))
        Vb, Fb, _ = load_scan(os.path.join(args.people, name + "_body.ply"))
        cam, image, _ = render_person(V, F, colors, resolution=W)
        Vb_cam = cam.to_camera(Vb)
        t = time.perf_counter()
        skin = skin_mask(image[..., :3], mask, kp, vis)[0] if np.all(np.isfinite(kp)) else None
        fit = fit_body(kp, vis, mask, cam, world=world, params=params, model=model, skin=skin)
        secs.append(time.perf_counter() - t)
        front = Renderer(fit.V, fit.F).render(dataclasses.replace(cam, world_to_camera=EYE)).mask
        Vf = fit.V.copy()
        Vf[:, 2] += 0.5 * (Vb_cam[:, 2].min() + Vb_cam[:, 2].max()) - 0.5 * (Vf[:, 2].min() + Vf[:, 2].max())
        both = np.concatenate([Vb_cam, Vf])
        side = Camera.look_from_front(W, H, both.min(0), both.max(0), yaw_deg=90.0, up="y", front="z", margin=0.05)
        pose = json.load(open(os.path.join(args.people, name + ".json")))["description"]["spec"]["pose"]
        rows.append((100 * procrustes_error(fit.joints[joints], true_kp[joints]),
                     iou(front, Renderer(Vb, Fb).render(cam).mask),
                     iou(Renderer(Vf, fit.F).render(side).mask, Renderer(Vb_cam, Fb).render(side).mask)))
        st, sf = stride_cm(true_kp), stride_cm(fit.joints)
        people.append({"person": name, "pose": pose, "joint_cm": rows[-1][0], "front_iou": rows[-1][1],
                       "side_iou": rows[-1][2], "fit_s": secs[-1], "stride_cm": [round(st, 2), round(sf, 2)],
                       "stride_ok": None if abs(st) <= MIN_STRIDE_CM else bool(np.sign(st) == np.sign(sf))})
        print(f"{name} {pose:12s} joint {rows[-1][0]:6.2f} cm  front IoU {rows[-1][1]:.3f}  side IoU {rows[-1][2]:.3f}"
              f"  stride {st:6.1f} / {sf:6.1f} cm  {secs[-1]:.1f} s", flush=True)
    m = np.mean(rows, axis=0)
    for pose in sorted({p["pose"] for p in people}):
        ps = [p for p in people if p["pose"] == pose]
        print(f"  {pose:12s} {len(ps):3d} people: joint {np.mean([p['joint_cm'] for p in ps]):6.2f} cm, "
              f"side IoU {np.mean([p['side_iou'] for p in ps]):.3f}")
    scored = [p["stride_ok"] for p in people if p["stride_ok"] is not None]
    print(f"stride sign right for {sum(scored)} of {len(scored)} people with a stride over {MIN_STRIDE_CM:g} cm")
    print(f"MEAN of {len(rows)} held-out people: joint {m[0]:.3f} cm, front IoU {m[1]:.4f}, side IoU {m[2]:.4f}, "
          f"fit {np.mean(secs):.2f} s (max {np.max(secs):.2f}), load {os.getloadavg()[0]:.1f}")
    if args.json:
        with open(args.json + ".tmp", "w") as fh:
            json.dump({"params": dataclasses.asdict(params), "people": people, "mean": m.tolist(),
                       "load": os.getloadavg()[0]}, fh, indent=1)
        os.replace(args.json + ".tmp", args.json)


if __name__ == "__main__":
    main()
