"""Benchmark of the body fit (:func:`stages.body.fit.fit_body`, issue 16) on the 8 bundled people.

Per person of ``data/synthetic/meshes``: the scan rendered as ``prepare`` renders it (512²,
orthographic ``Camera.look_from_front``, margin 0.05, shaded), keypoints, visibility and world
landmarks from mediapipe's pose model on that render (``--keypoints truth``, or when mediapipe
is not importable: the compact model's regressor applied to the true body mesh, projected; said
so in the table and the JSON), the render's mask, then the fit. Scores:

* ``joint_cm``: mean distance over the 21 landmarks with an anny COCO counterpart between the
  fitted body's landmarks and the same regressor applied to the true body (``<name>_body.ply``
  has the model's topology), after a similarity (Procrustes) alignment;
* ``front_iou``: silhouette IoU of the fitted body and the true body through the front camera;
* ``side_iou``: the same through a camera turned 90 degrees about the up axis, after moving
  the fitted body in depth so its z range is centred on the true body's (an orthographic view
  has no depth: the fit centres the body on z = 0); ``side_iou_raw`` without that move;
* ``coverage``: fraction of the true body's front silhouette that the fitted body covers
  (the "visible skin" of issue 16), and ``inside``: fraction of the fitted silhouette inside the
  clothed mask;
* ``detector_px``: mean distance in pixels between the given keypoints and the true body's
  landmarks projected (the 21 joints; 0 with ``--keypoints truth``): the detector's share;
* ``fit_s``: wall seconds of ``fit_body`` (load shown in the header).

The fit gets the skin pixels of the render (:func:`stages.body.skin.skin_mask`, from the
detected face's colour), as the body stage gives them. The baselines in the same run are the
fit's initialisation (zero iterations: the rest pose scaled and placed on the keypoints), the
fit as it was before the landmark calibration (``before``: ``calibrate=0``, mediapipe's
landmarks as they come with hand-set trusts, ``w_world=0.5``, ``w_depth=0``, no skin term) and
the fit as it was before the skin term (``noskin``: the given settings with ``w_skin=0``).
With ``--keypoints truth`` the fit runs with ``calibrate=0`` (the landmarks are the model's own;
the calibration maps mediapipe's onto them). ``--pictures DIR`` writes each person's front and side silhouettes (true body grey, fit in red). Targets (issue 16): joint <= 3 cm, front IoU >= 0.9, side
IoU >= 0.7, <= 10 s.

Run: ``.venv/bin/python -m bench.body [--keypoints mediapipe|truth] [--people p00_skirt,...]
[--set w_world=0.2 ...] [--name body]``
"""
from __future__ import annotations

import argparse
import dataclasses
import glob
import os
import time

import numpy as np

from bench.common import print_table, write_results
from pipeline.camera import Camera

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
EYE = tuple(map(tuple, np.eye(4).tolist()))


def mediapipe_landmarks(image: np.ndarray):
    """(keypoints (33, 2) px, visibility (33,), world (33, 3) m) from the body stage's detector, or None."""
    from stages.body.detect import detect_person

    det = detect_person(np.ascontiguousarray(image[..., :3]))
    if det is None:
        return None
    return det.keypoints, det.visibility, det.world


def truth_landmarks(model, Vb_cam: np.ndarray, cam: Camera):
    """Keypoints from the true body through the compact model's regressor (the fallback)."""
    kp3 = model.regressor @ Vb_cam
    uv = cam.project(kp3)[0]
    hip = 0.5 * (kp3[23] + kp3[24])
    return uv, model.kp_valid.astype(float), (kp3 - hip) * np.array([1.0, -1.0, -1.0])


def aligned_errors(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(k,) distances between A and B (k, 3) after the similarity transform that best maps A onto B."""
    a, b = A - A.mean(0), B - B.mean(0)
    U, S, Vt = np.linalg.svd(a.T @ b)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = (S * np.diag(D)).sum() / (a ** 2).sum()
    return np.linalg.norm(s * a @ R - b, axis=1)


def procrustes_error(A: np.ndarray, B: np.ndarray) -> float:
    """Mean distance between A and B (k, 3) after the similarity transform that best maps A onto B."""
    return float(aligned_errors(A, B).mean())


def side_picture(path: str, true_side: np.ndarray, fit_side: np.ndarray, true_front: np.ndarray,
                 fit_front: np.ndarray) -> None:
    """Front and side silhouettes side by side: true body grey, fitted body's outline red (PNG)."""
    from scipy.ndimage import binary_erosion

    from pipeline.io import write_png

    tiles = []
    for t, f in ((true_front, fit_front), (true_side, fit_side)):
        img = np.full(t.shape + (3,), 255, np.uint8)
        img[t] = 150
        img[f & ~binary_erosion(f, iterations=2)] = (220, 30, 30)
        tiles.append(img)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    write_png(path, np.concatenate(tiles, 1))


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--keypoints", choices=("mediapipe", "truth"), default="mediapipe")
    ap.add_argument("--people", default="", help="comma-separated names (default: all 8)")
    ap.add_argument("--resolution", type=int, default=512)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a BodyFitParams field for the 'fit' setting (repeatable)")
    ap.add_argument("--name", default="body", help="results file bench/results/<name>.json")
    ap.add_argument("--pictures", default="", help="folder for a side-view picture per person (true body "
                                                   "grey, fitted red outline)")
    args = ap.parse_args()

    from data.export_body_model import COCO_TO_BLAZEPOSE
    from stages.body.fit import BodyFitParams, fit_body
    from stages.body.model import BLAZEPOSE, load_model
    from stages.body.skin import skin_mask
    from stages.common.render import Renderer, shade
    from stages.prepare.stage import load_scan

    source = args.keypoints
    if source == "mediapipe":
        try:
            import mediapipe  # noqa: F401
        except ImportError:
            print("mediapipe is not importable: falling back to keypoints from the true body mesh "
                  "(the compact model's regressor, projected); install mediapipe for the real benchmark")
            source = "truth"
    model = load_model()
    over = {}
    for kv in args.set:
        k, v = kv.split("=", 1)
        over[k] = type(getattr(BodyFitParams(), k))(v)
    if source == "truth" and "calibrate" not in over:
        over["calibrate"] = 0.0      # the true landmarks are the model's own: nothing to move
    fit_params = BodyFitParams(**over)
    joints = np.array(sorted(BLAZEPOSE.index(b) for b in COCO_TO_BLAZEPOSE.values()))
    paths = sorted(p for p in glob.glob(os.path.join(ROOT, "data", "synthetic", "meshes", "*.ply"))
                   if not p.endswith("_body.ply"))
    if args.people:
        keep = set(args.people.split(","))
        paths = [p for p in paths if os.path.basename(p)[:-4] in keep]
    res = args.resolution
    records = []
    warm = Camera(64, 64, pixel_size=0.03)          # torch's first-call set-up is not the fit's time
    wm = np.zeros((64, 64), bool)
    wm[5:60, 25:40] = True
    fit_body(np.tile([32.0, 32.0], (33, 1)), np.ones(33), wm, warm, model=model,
             params=BodyFitParams(iters_global=2, iters_pose=2, iters_shape=2))
    for path in paths:
        name = os.path.basename(path)[:-4]
        V, F, colors = load_scan(path)
        Vb, Fb, _ = load_scan(path[:-4] + "_body.ply")
        cam = Camera.look_from_front(res, res, V.min(0), V.max(0), up="z", front="-y", margin=0.05)
        r = Renderer(V, F, colors).render(cam)
        image, mask = shade(r), r.mask
        Vb_cam = cam.to_camera(Vb)
        truth_front = Renderer(Vb, Fb).render(cam).mask
        got = mediapipe_landmarks(image) if source == "mediapipe" else truth_landmarks(model, Vb_cam, cam)
        if got is None:
            records.append({"person": name, "keypoints": source, "error": "mediapipe found no person"})
            continue
        kp, vis, world = got
        skin, skin_info = skin_mask(image[..., :3], mask, kp, vis)
        true_kp = model.regressor @ Vb_cam
        true_uv = truth_landmarks(model, Vb_cam, cam)[0]
        detector_px = float(np.linalg.norm(kp[joints] - true_uv[joints], axis=1).mean())
        own = dataclasses.replace(cam, world_to_camera=EYE)
        for setting, params in (("init", BodyFitParams(iters_global=0, iters_pose=0, iters_shape=0)),
                                ("before", dataclasses.replace(fit_params, calibrate=0.0, w_world=0.5, w_depth=0.0,
                                                               w_skin=0.0)),
                                ("noskin", dataclasses.replace(fit_params, w_skin=0.0)),
                                ("fit", fit_params)):
            t = time.perf_counter()
            f = fit_body(kp, vis, mask, cam, world=world, params=params, model=model, skin=skin)
            secs = time.perf_counter() - t
            front = Renderer(f.V, f.F).render(own).mask
            Vf = f.V.copy()
            Vf[:, 2] += 0.5 * (Vb_cam[:, 2].min() + Vb_cam[:, 2].max()) - 0.5 * (Vf[:, 2].min() + Vf[:, 2].max())
            both = np.concatenate([Vb_cam, Vf, f.V])
            side_cam = Camera.look_from_front(res, res, both.min(0), both.max(0), yaw_deg=90.0, up="y", front="z",
                                              margin=0.05)
            true_side = Renderer(Vb_cam, Fb).render(side_cam).mask
            rec = {"person": name, "setting": setting, "keypoints": source,
                   "joint_cm": 100 * procrustes_error(f.joints[joints], true_kp[joints]),
                   "front_iou": iou(front, truth_front),
                   "side_iou": iou(Renderer(Vf, f.F).render(side_cam).mask, true_side),
                   "side_iou_raw": iou(Renderer(f.V, f.F).render(side_cam).mask, true_side),
                   "coverage": float((front & truth_front).sum() / max(truth_front.sum(), 1)),
                   "inside": float((front & mask).sum() / max(front.sum(), 1)),
                   "reproj_px": f.info["keypoint_reprojection_px"], "fit_s": secs,
                   "mean_visibility": float(vis.mean()), "detector_px": detector_px,
                   "person_px": float(np.ptp(np.nonzero(mask)[0]) + 1), "skin_fraction": skin_info["fraction"]}
            records.append(rec)
            if setting == "fit":
                rec["per_joint_cm"] = {BLAZEPOSE[j]: round(float(e), 2) for j, e in
                                       zip(joints, 100 * aligned_errors(f.joints[joints], true_kp[joints]))}
                if args.pictures:
                    side_picture(os.path.join(args.pictures, f"{name}_side.png"), true_side,
                                 Renderer(Vf, f.F).render(side_cam).mask, truth_front, front)
            print(f"{name} {setting}: joint {rec['joint_cm']:.2f} cm, front IoU {rec['front_iou']:.3f}, side IoU "
                  f"{rec['side_iou']:.3f} (raw {rec['side_iou_raw']:.3f}), {secs:.2f} s", flush=True)
    cols = ["person", "setting", "joint_cm", "front_iou", "side_iou", "side_iou_raw", "coverage", "inside",
            "reproj_px", "detector_px", "fit_s"]
    ok = [r for r in records if "error" not in r]
    summary = []
    for setting in ("init", "before", "noskin", "fit"):
        rs = [r for r in ok if r["setting"] == setting]
        if rs:
            summary.append({"person": "MEAN", "setting": setting,
                            **{c: float(np.mean([r[c] for r in rs])) for c in cols[2:]},
                            "max_fit_s": float(max(r["fit_s"] for r in rs))})
    print_table(ok + summary, cols, title=f"body fit, keypoints from {source}, load {os.getloadavg()[0]:.1f} "
                                          f"(2 cores); targets joint <= 3 cm, front IoU >= 0.9, side IoU >= 0.7, "
                                          f"<= 10 s")
    fit = next((s for s in summary if s["setting"] == "fit"), None)
    targets = None
    if fit:
        targets = {"joint_cm<=3": fit["joint_cm"] <= 3, "front_iou>=0.9": fit["front_iou"] >= 0.9,
                   "side_iou>=0.7": fit["side_iou"] >= 0.7, "max_fit_s<=10": fit["max_fit_s"] <= 10}
        print("targets met (means over the people):", targets)
    write_results(args.name, records, {"summary": summary, "targets": targets, "keypoints": source,
                                       "load_avg": os.getloadavg(), "params": dataclasses.asdict(fit_params)})


if __name__ == "__main__":
    main()
