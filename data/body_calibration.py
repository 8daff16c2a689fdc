"""Learn the landmark calibration of the body fit from the generated people's cached detections.

Reads the records :mod:`data.body_landmarks` wrote (default ``cache/body_landmarks/gen_*.npz``:
mediapipe's landmarks on renders of generated people, and the compact model's true landmarks),
learns :class:`stages.body.calibration.Calibration` on the people with an even seed, scores it on
those with an odd seed (held out: the 2D distance to the true landmarks before / after, per
landmark, in pixels at the render's resolution) and writes
``stages/body/weights/landmark_calibration.json`` (a few kB) with those scores in its ``info``.
The 8 bundled people (the benchmark of ``bench/body.py``) are never read.

Run (seconds): ``.venv/bin/python -m data.body_calibration [--records DIR] [--out FILE]``
"""
from __future__ import annotations

import argparse
import glob
import os

import numpy as np

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


def read_records(folder: str) -> dict:
    """Stack the records of one folder: seeds (N,), kp / truth (N, 33, 2), height (N,), world / true_kp (N, 33, 3)."""
    rows = []
    for f in sorted(glob.glob(os.path.join(folder, "gen_*.npz"))):
        with np.load(f) as z:
            if not bool(z["found"]):
                continue
            H, W = z["shape"]
            mask = np.unpackbits(z["mask_bits"])[:H * W].reshape(H, W).astype(bool)
            r = np.flatnonzero(mask.any(1))
            rows.append({"seed": int(os.path.basename(f)[4:-4]), "kp": z["keypoints"], "truth": z["true_uv"],
                         "height": float(r[-1] - r[0] + 1), "world": z["world"], "true_kp": z["true_kp"]})
    if not rows:
        raise SystemExit(f"no records in {folder}: run `python -m data.body_landmarks` first")
    return {k: np.array([row[k] for row in rows]) for k in rows[0]}


def bone_depths(world: np.ndarray, true_kp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, bones) depth (camera z) components of mediapipe's and of the true unit bone directions."""
    from stages.body.fit import WORLD_BONES
    from stages.body.model import BLAZEPOSE

    ia = [BLAZEPOSE.index(a) for a, _ in WORLD_BONES]
    ib = [BLAZEPOSE.index(b) for _, b in WORLD_BONES]
    wc = world * np.array([1.0, -1.0, -1.0])
    d = wc[:, ib] - wc[:, ia]
    t = true_kp[:, ib] - true_kp[:, ia]
    return (d[..., 2] / np.maximum(np.linalg.norm(d, axis=-1), 1e-9),
            t[..., 2] / np.maximum(np.linalg.norm(t, axis=-1), 1e-9))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--records", default=os.path.join(ROOT, "cache", "body_landmarks"))
    ap.add_argument("--out", default=None, help="default: stages/body/weights/landmark_calibration.json")
    args = ap.parse_args()
    from stages.body import calibration as C
    from stages.body.model import BLAZEPOSE

    d = read_records(args.records)
    train, test = d["seed"] % 2 == 0, d["seed"] % 2 == 1
    cal = C.learn(d["kp"][train], d["truth"][train], d["height"][train],
                  *bone_depths(d["world"][train], d["true_kp"][train]))
    before = np.linalg.norm(d["kp"][test] - d["truth"][test], axis=-1)
    fixed = np.array([cal.apply(k, h) for k, h in zip(d["kp"][test], d["height"][test])])
    after = np.linalg.norm(fixed - d["truth"][test], axis=-1)
    print(f"{'landmark':18s} {'before px':>9s} {'after px':>8s} {'trust':>6s}   (held out: {int(test.sum())} people)")
    for j, n in enumerate(BLAZEPOSE):
        print(f"{n:18s} {before[:, j].mean():9.2f} {after[:, j].mean():8.2f} {cal.trust[j]:6.2f}")
    print(f"{'MEAN':18s} {before.mean():9.2f} {after.mean():8.2f}")
    info = dict(cal.info, source="generated people (cache/train_people2), even seeds; odd seeds held out",
                held_out_people=int(test.sum()),
                held_out_px_before=before.mean(0).round(3).tolist(), held_out_px_after=after.mean(0).round(3).tolist(),
                render="512^2 orthographic front view as bench/body.py, detector stages.body.detect.detect_person")
    out = args.out or str(C.CALIBRATION)
    C.save(C.Calibration(cal.offset, cal.sigma, cal.trust, cal.world_trust, info), out)
    print("world bone trust:", np.round(cal.world_trust, 2).tolist())
    print("wrote", out)


if __name__ == "__main__":
    main()
