"""Derive the compact body model from anny (a tool run once by hand; needs the ``anny`` package).

    .venv/bin/python -m data.export_body_model            # writes stages/body/weights/body_model.npz
                                                             # and prints the verification table

What it does:

0. the rest pose is anny's neutral posture (its output with no pose parameters: identity
   "local-ref" deltas, root at the origin), not its ``rest_vertices`` (which differ by the
   reference bone orientations); the verification reads each compact bone's rotation from
   anny's posed bone (its group's first) relative to that posture;
1. the main shell of anny's mesh (the largest connected piece: eyes and mouth pieces dropped,
   as ``data.synthetic.generate.pose_body`` does, so the bundled ``*_body.ply`` share its
   vertex order);
2. anny's 104 bones merged into the 19 of :data:`stages.body.model.BONES` (the skinning
   weights of a group summed; the joint is the head of the group's first bone);
3. a shape basis: ``N_SAMPLES`` phenotypes drawn uniformly in [0, 1]^6, posed at rest, PCA of
   the stacked vertices and joints, the first ``N_SHAPE`` components scaled to unit variance;
4. a keypoint regressor to BlazePose's 33 landmarks: anny's COCO regressor (21 of its 23
   keypoints have a BlazePose counterpart), and vertex picks for the fingers (the vertex nearest
   each finger's tip), the eye corners and the mouth corners;
5. verification against anny itself at rest and in three of the dataset's poses (vertex error in
   mm), written with the licence to ``weights/README.md``.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from stages.body.model import BLAZEPOSE, BONES, PARENTS, load_model, pose_reference

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "stages" / "body" / "weights"
N_SAMPLES = 400      # phenotype samples for the PCA; the error curve is flat beyond ~300
N_SHAPE = 10         # shape coefficients; 10 keep the PCA residual near 1 mm (see the card)
SEED = 16
N_REGRESS = 24    # vertices per keypoint after sparsifying the COCO regressor (fit speed)

COCO_TO_BLAZEPOSE = {"nose": "nose", "left_eye": "left_eye", "right_eye": "right_eye", "left_ear": "left_ear",
                     "right_ear": "right_ear", "left_shoulder": "left_shoulder", "right_shoulder": "right_shoulder",
                     "left_elbow": "left_elbow", "right_elbow": "right_elbow", "left_wrist": "left_wrist",
                     "right_wrist": "right_wrist", "left_hip": "left_hip", "right_hip": "right_hip",
                     "left_knee": "left_knee", "right_knee": "right_knee", "left_ankle": "left_ankle",
                     "right_ankle": "right_ankle", "left_heel": "left_heel", "right_heel": "right_heel",
                     "left_big_toe": "left_foot_index", "right_big_toe": "right_foot_index"}
FINGER_TIPS = {"left_thumb": "finger1-3.L", "left_index": "finger2-3.L", "left_pinky": "finger5-3.L",
               "right_thumb": "finger1-3.R", "right_index": "finger2-3.R", "right_pinky": "finger5-3.R"}


def group_of(label: str) -> str:
    """The compact bone that an anny bone is merged into."""
    side = label[-2:] if label.endswith((".L", ".R")) else ""
    base = label[:-2] if side else label
    if base in ("root", "pelvis"):
        return "root"
    if base in ("spine05", "spine04", "spine03"):
        return "spine"
    if base in ("spine02", "spine01"):
        return "chest"
    if base.startswith("neck"):
        return "neck"
    if base in ("head", "eye"):
        return "head"
    for prefix, name in (("clavicle", "clavicle"), ("shoulder", "clavicle"), ("upperarm", "upperarm"),
                         ("lowerarm", "lowerarm"), ("wrist", "hand"), ("finger", "hand"), ("metacarpal", "hand"),
                         ("upperleg", "upperleg"), ("lowerleg", "lowerleg"), ("foot", "foot"), ("toe", "foot")):
        if base.startswith(prefix):
            return name + side
    raise ValueError(f"no compact bone for anny bone {label!r}")


HEAD_BONE = {"root": "root", "spine": "spine05", "chest": "spine02", "neck": "neck01", "head": "head",
             "clavicle.L": "clavicle.L", "upperarm.L": "upperarm01.L", "lowerarm.L": "lowerarm01.L",
             "hand.L": "wrist.L", "clavicle.R": "clavicle.R", "upperarm.R": "upperarm01.R",
             "lowerarm.R": "lowerarm01.R", "hand.R": "wrist.R", "upperleg.L": "upperleg01.L",
             "lowerleg.L": "lowerleg01.L", "foot.L": "foot.L", "upperleg.R": "upperleg01.R",
             "lowerleg.R": "lowerleg01.R", "foot.R": "foot.R"}


def main_shell(F: np.ndarray, n: int) -> np.ndarray:
    """Sorted vertex indices of the largest connected piece of faces ``F``."""
    import trimesh

    comps = trimesh.graph.connected_components(trimesh.Trimesh(np.zeros((n, 3)), F, process=False).face_adjacency,
                                               nodes=np.arange(len(F)))
    return np.unique(F[max(comps, key=len)])


def run_anny(model, pheno: dict, pose_params=None):
    import torch

    with torch.no_grad():
        out = model(pose_parameters=pose_params, phenotype_kwargs={k: torch.as_tensor(v, dtype=model.dtype)
                                                                   for k, v in pheno.items()})
    return {k: v.cpu().numpy().astype(np.float64) for k, v in out.items() if hasattr(v, "cpu")}


def local_rotations(bone_poses: np.ndarray, rest_poses: np.ndarray, labels: list[str]) -> np.ndarray:
    """(J, 3, 3) compact local rotations that reproduce anny's posed bones (group heads only).

    ``rest_poses`` are anny's bone poses in its neutral posture (no pose parameters), which is
    the compact model's rest pose.
    """
    G = np.zeros((len(BONES), 3, 3))
    for j, b in enumerate(BONES):
        i = labels.index(HEAD_BONE[b])
        G[j] = (bone_poses[i] @ np.linalg.inv(rest_poses[i]))[:3, :3]
    R = np.zeros_like(G)
    for j, p in enumerate(PARENTS):
        R[j] = G[j] if p < 0 else G[p].T @ G[j]
    return R


def main() -> None:
    import torch

    sys.path.insert(0, str(ROOT))
    from data.synthetic.generate import POSES, _rot, build_model
    from anny.keypoints import KeypointsRegressor

    t0 = time.time()
    m = build_model()
    labels = list(m.bone_labels)
    Fall = m.get_triangular_faces().cpu().numpy().astype(np.int64)
    nall = len(m.template_vertices)
    keep = main_shell(Fall, nall)
    remap = -np.ones(nall, np.int64)
    remap[keep] = np.arange(len(keep))
    F = remap[Fall[np.all(remap[Fall] >= 0, axis=1)]]
    n = len(keep)

    # skinning weights merged into the compact bones
    w = m.vertex_bone_weights.cpu().numpy().astype(np.float64)
    ix = m.vertex_bone_indices.cpu().numpy()
    gid = np.array([BONES.index(group_of(b)) for b in labels])
    W = np.zeros((nall, len(BONES)))
    np.add.at(W, (np.repeat(np.arange(nall), ix.shape[1]), gid[ix].ravel()), w.ravel())
    W = W[keep]
    W /= W.sum(1, keepdims=True)
    head_ix = [labels.index(HEAD_BONE[b]) for b in BONES]

    # shape basis
    plabels = list(m.phenotype_labels)
    rng = np.random.default_rng(SEED)
    P = rng.uniform(0, 1, (N_SAMPLES, len(plabels)))
    Vs, Js = [], []
    for chunk in np.array_split(np.arange(N_SAMPLES), max(N_SAMPLES // 50, 1)):
        out = run_anny(m, {k: P[chunk, i] for i, k in enumerate(plabels)})
        Vs.append(out["vertices"][:, keep])                   # anny's neutral posture (identity deltas)
        Js.append(out["bone_poses"][:, head_ix][..., :3, 3])
    Vs, Js = np.concatenate(Vs), np.concatenate(Js)
    X = np.concatenate([Vs.reshape(N_SAMPLES, -1), Js.reshape(N_SAMPLES, -1)], 1)
    mean = X.mean(0)
    n_train = int(0.8 * N_SAMPLES)
    U, S, Vt = np.linalg.svd(X[:n_train] - mean, full_matrices=False)
    sd = S[:N_SHAPE] / np.sqrt(n_train)
    dirs = Vt[:N_SHAPE] * sd[:, None]
    beta = (X - mean) @ Vt[:N_SHAPE].T / sd             # (N, K) unit-variance coefficients
    rec = mean + beta @ dirs
    err = np.linalg.norm((rec - X)[:, :3 * n].reshape(N_SAMPLES, n, 3), axis=-1) * 1e3
    jerr = np.linalg.norm((rec - X)[:, 3 * n:].reshape(N_SAMPLES, -1, 3), axis=-1) * 1e3
    test = slice(n_train, None)
    pca = {"components": N_SHAPE, "samples_train": n_train, "samples_test": N_SAMPLES - n_train,
           "test_vertex_mean_mm": float(err[test].mean()), "test_vertex_max_mm": float(err[test].max()),
           "test_joint_mean_mm": float(jerr[test].mean()), "test_joint_max_mm": float(jerr[test].max()),
           "explained_variance": float((S[:N_SHAPE] ** 2).sum() / (S ** 2).sum())}
    A = np.concatenate([beta, np.ones((N_SAMPLES, 1))], 1)
    pheno_from_beta = np.linalg.lstsq(A[:n_train], P[:n_train], rcond=None)[0]
    pca["phenotype_from_beta_rms"] = float(np.sqrt(((A[test] @ pheno_from_beta - P[test]) ** 2).mean()))
    template = mean[:3 * n].reshape(n, 3)
    joints = mean[3 * n:].reshape(-1, 3)
    shapedirs = dirs[:, :3 * n].reshape(N_SHAPE, n, 3)
    jointdirs = dirs[:, 3 * n:].reshape(N_SHAPE, -1, 3)

    # keypoint regressor
    coco = KeypointsRegressor.coco(m)
    Rc = coco.regression_weights.cpu().numpy().astype(np.float64)
    reg = np.zeros((len(BLAZEPOSE), n))
    valid = np.zeros(len(BLAZEPOSE), bool)
    lost = {}
    for c, b in COCO_TO_BLAZEPOSE.items():
        row = Rc[list(coco.labels).index(c)]
        lost[b] = float(np.abs(row).sum() - np.abs(row[keep]).sum())
        r = row[keep]
        if abs(r.sum()) < 0.5:                          # regressed from the dropped pieces (eyeballs)
            p = row @ m.template_vertices.cpu().numpy()
            r = np.zeros(n)
            r[np.argmin(np.linalg.norm(template - p, axis=1))] = 1.0
        reg[BLAZEPOSE.index(b)] = r / r.sum()
        valid[BLAZEPOSE.index(b)] = True
    # sparsify: a few COCO rows spread over thousands of vertices (the ears over 4097), which
    # would make the fit pose most of the mesh; keep each row's largest weights, refit them by
    # least squares on the sampled shapes, and report the error
    X_v = Vs[:n_train]
    sparse_err = {}
    for r_i in np.flatnonzero(valid):
        row = reg[r_i]
        if np.count_nonzero(row) <= N_REGRESS:
            continue
        sup = np.argsort(-np.abs(row))[:N_REGRESS]
        target = np.einsum("v,svd->sd", row, X_v)                                 # (S, 3) dense keypoints
        A_ = np.concatenate([X_v[:, sup].transpose(0, 2, 1).reshape(-1, N_REGRESS), 10 * np.ones((1, N_REGRESS))])
        b_ = np.concatenate([target.ravel(), [10.0]])                              # weights sum to ~1
        wls = np.linalg.lstsq(A_, b_, rcond=None)[0]
        new = np.zeros(n)
        new[sup] = wls / wls.sum()
        test_t = np.einsum("v,svd->sd", row, Vs[n_train:])
        sparse_err[BLAZEPOSE[r_i]] = float(np.linalg.norm(np.einsum("v,svd->sd", new, Vs[n_train:]) - test_t,
                                                          axis=1).max() * 1e3)
        reg[r_i] = new
    mean_out = run_anny(m, {k: 0.5 for k in plabels}, None)
    picks = {}
    rest_heads = mean_out["rest_bone_poses"][0, :, :3, 3]
    for name, bone in FINGER_TIPS.items():
        i = labels.index(bone)
        tip = rest_heads[i] + 1.5 * (rest_heads[i] - rest_heads[labels.index(bone.replace("-3", "-2"))])
        picks[name] = tip
    kp_rest = reg @ template
    for side, s in (("left", 1.0), ("right", -1.0)):
        eye = kp_rest[BLAZEPOSE.index(f"{side}_eye")]
        picks[f"{side}_eye_inner"] = eye + np.array([-s * 0.015, -0.01, 0.0])
        picks[f"{side}_eye_outer"] = eye + np.array([s * 0.015, -0.005, 0.0])
    nose = kp_rest[BLAZEPOSE.index("nose")]
    picks["mouth_left"] = nose + np.array([0.022, 0.015, -0.04])
    picks["mouth_right"] = nose + np.array([-0.022, 0.015, -0.04])
    front = template[:, 1] < np.median(template[:, 1])   # faces -Y: picks on the front half
    for name, p in picks.items():
        d = np.linalg.norm(template - p, axis=1)
        if "eye" in name or "mouth" in name:
            d = np.where(front, d, np.inf)
        reg[BLAZEPOSE.index(name), np.argmin(d)] = 1.0
        valid[BLAZEPOSE.index(name)] = True

    OUT.mkdir(parents=True, exist_ok=True)
    tmp = OUT / "body_model.tmp.npz"
    np.savez_compressed(tmp, template=template.astype(np.float32), faces=F.astype(np.int32),
                        weights=W.astype(np.float32), joints=joints.astype(np.float32),
                        shapedirs=shapedirs.astype(np.float32), jointdirs=jointdirs.astype(np.float32),
                        parents=PARENTS.astype(np.int32), regressor=reg.astype(np.float32), kp_valid=valid,
                        pheno_from_beta=pheno_from_beta.astype(np.float32),
                        phenotype_labels=np.array(plabels))
    os.replace(tmp, OUT / "body_model.npz")

    # verification against anny
    cm = load_model(OUT / "body_model.npz")
    people = json.loads((ROOT / "data" / "synthetic" / "seeds.json").read_text())["people"]
    rows = []
    for person, pose_name in ((people[0], "a_pose"), (people[2], "walk"), (people[3], "arm_across"),
                              (people[4], "hands_hips")):
        ph = person["spec"]["phenotype"]
        params = {b: torch.tensor(_rot(s)[None], dtype=m.dtype) for b, s in POSES[pose_name].items()} or None
        out, neutral = run_anny(m, ph, params), run_anny(m, ph, None)
        Vt_, Jt = out["vertices"][0, keep], neutral["bone_poses"][0][head_ix][:, :3, 3]
        x = np.concatenate([neutral["vertices"][0, keep].ravel(), Jt.ravel()])
        b = (x - mean) @ Vt[:N_SHAPE].T / sd
        R = local_rotations(out["bone_poses"][0], neutral["bone_poses"][0], labels)
        V, _, _ = pose_reference(cm, b, R)
        e = np.linalg.norm(V - Vt_, axis=1) * 1e3
        rows.append({"person": person["name"], "pose": pose_name, "vertex_mean_mm": float(e.mean()),
                     "vertex_p99_mm": float(np.percentile(e, 99)), "vertex_max_mm": float(e.max())})
    size = (OUT / "body_model.npz").stat().st_size
    report = {"vertices": n, "faces": len(F), "bones": len(BONES), "anny_vertices": nall, "pca": pca,
              "verification": rows, "file_bytes": size, "keypoint_mass_on_dropped_pieces": lost,
              "sparse_regressor_max_error_mm": sparse_err,
              "seconds": time.time() - t0}
    print(json.dumps(report, indent=1))
    write_card(report)


def write_card(r: dict) -> None:
    p = r["pca"]
    lines = [
        "# body_model.npz: a compact linear-blend-skinning body derived from anny",
        "",
        "Made by `python -m data.export_body_model` (needs the `anny` package, 0.6.2, and its cache);",
        "loaded by `stages.body.model.load_model`. Everything is in anny's frame: metres, +Z up, facing -Y,",
        "the body's left at +X, origin at the pelvis.",
        "",
        "## Licence",
        "",
        "anny 0.6.2: its code is Copyright (c) 2025 NAVER Corp., Apache License 2.0 (LICENSE in the package's",
        "dist-info); its body data (`anny/data/mpfb2`: MakeHuman assets adapted from MPFB2: mesh, skinning",
        "weights, phenotype targets) is CC0 1.0 Universal (`anny/data/mpfb2/LICENSE.md`), as its README's",
        "License section says. The COCO keypoint regressor is shipped with anny's code (`anny/data/keypoints`).",
        "This file is derived from those (a PCA of anny's outputs, merged weights, the regressor sparsified) and",
        "is redistributed under Apache-2.0 with this notice; the non-commercial SMPL-X topology of anny is not used.",
        "",
        "## Contents",
        "",
        f"- `template` ({r['vertices']}, 3) float32: the main shell at the mean of the sampled shapes (anny has "
        f"{r['anny_vertices']} vertices; eyes and mouth pieces dropped, same order as the dataset's `*_body.ply`)",
        f"- `faces` ({r['faces']}, 3) int32",
        f"- `weights` (n, {r['bones']}) float32: skinning weights of anny's 104 bones summed into 19 "
        "(root, spine, chest, neck, head, clavicle/upperarm/lowerarm/hand and upperleg/lowerleg/foot per side)",
        "- `joints` (19, 3), `parents` (19,): rest joints (head of each group's first anny bone)",
        f"- `shapedirs` ({p['components']}, n, 3), `jointdirs` ({p['components']}, 19, 3): PCA of "
        f"{p['samples_train']} phenotypes drawn uniformly in [0, 1]^6 (gender, age, muscle, weight, height, "
        "proportions), in anny's neutral posture (no pose parameters); unit-variance coefficients",
        "- `pheno_from_beta` (K + 1, 6): least-squares map back to anny's phenotype values (for reporting; "
        f"RMS error {p['phenotype_from_beta_rms']:.3f} on held-out samples)",
        "- `regressor` (33, n), `kp_valid` (33,): BlazePose's 33 landmarks. 21 from anny's COCO regressor "
        "(nose, eyes, ears, shoulders, elbows, wrists, hips, knees, ankles, heels; big toe -> foot_index), "
        "finger tips (thumb, index, pinky) as the vertex nearest an extrapolated finger-tip point, eye corners "
        "and mouth corners as vertex picks near the eye and nose keypoints (approximate: weigh them low)",
        f"- the COCO rows are sparsified to at most {N_REGRESS} vertices each (largest weights, refitted by "
        "least squares on the sampled shapes); held-out max keypoint error vs the dense rows in mm: "
        + ", ".join(f"{k} {v:.1f}" for k, v in r["sparse_regressor_max_error_mm"].items()),
        f"- file size {r['file_bytes'] / 1e6:.2f} MB",
        "",
        "## Accuracy of the linear approximation",
        "",
        f"Shape basis, {p['components']} components ({100 * p['explained_variance']:.2f} % of the variance), on "
        f"{p['samples_test']} held-out phenotypes in the neutral posture: vertex error mean {p['test_vertex_mean_mm']:.2f} mm, "
        f"max {p['test_vertex_max_mm']:.2f} mm; joints mean {p['test_joint_mean_mm']:.2f} mm, max "
        f"{p['test_joint_max_mm']:.2f} mm.",
        "",
        "Compact model vs anny itself (the dataset's phenotypes, shape coefficients projected from anny's rest "
        "shape, bone rotations read from anny's posed bones):",
        "",
        "| person | pose | vertex mean mm | p99 mm | max mm |",
        "|---|---|---|---|---|",
    ]
    for row in r["verification"]:
        lines.append(f"| {row['person']} | {row['pose']} | {row['vertex_mean_mm']:.2f} | {row['vertex_p99_mm']:.2f} "
                     f"| {row['vertex_max_mm']:.2f} |")
    lines += ["", "The posed error adds nothing to the rest error where only whole groups rotate (the "
              "dataset's poses rotate the first bone of a group); poses that bend inside a group "
              "(e.g. a twisted spine, curled fingers) cannot be expressed by the 19 bones.", ""]
    (OUT / "README.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
