"""Generate the bundled ``synthetic`` dataset: clothed people built on the anny body model.

Run from the repository root::

    .venv/bin/python -m data.synthetic.generate                 # the bundled people (seeds.json)
    .venv/bin/python -m data.synthetic.generate --out DIR --count 20 --seed 7   # random people

Each person is ``meshes/<name>.ply`` (body and garments joined into one watertight solid) and
``meshes/<name>_body.ply`` (the naked posed body: the body prior), both in anny's frame
(metres, +Z up, facing -Y, left side +X, origin at the pelvis), and ``pictures/<name>.png``.

For many more people (training data)::

    from data.synthetic.generate import build_model, generate_person
    model = build_model()                       # ~55 s the first time, then cached
    (Vc, Fc), (Vb, Fb), info = generate_person(model, seed=123)   # a random spec from the seed

The anny build is never needed by the tests or the default pipeline run: the meshes are
committed. ``ANNY_CACHE_DIR`` and ``WARP_CACHE_PATH`` default to ``.anny_cache/`` in the project.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

if __package__ in (None, ""):                     # run as a script by path
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from data.synthetic import garments as G  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
SEEDS = HERE / "seeds.json"

ARM = ("upperarm", "lowerarm", "wrist", "finger", "metacarpal")
LEG = ("upperleg", "lowerleg")
FOOT = ("foot", "toe")
SHOULDER = ("clavicle", "shoulder")
HEAD = ("neck", "head", "eye")


# --------------------------------------------------------------------------- model
def build_model():
    """The anny model (built once per process; the first build ever takes ~55 s and ~790 MB)."""
    os.environ.setdefault("ANNY_CACHE_DIR", str(ROOT / ".anny_cache" / "anny"))
    os.environ.setdefault("WARP_CACHE_PATH", str(ROOT / ".anny_cache" / "warp"))
    import anny

    return anny.Anny()


def _rot(steps) -> np.ndarray:
    """4x4 rotation from a list of ``[axis, degrees]`` applied in order (world-aligned axes)."""
    T = np.eye(4)
    for axis, deg in steps:
        a = np.radians(deg)
        c, s = np.cos(a), np.sin(a)
        R = {"x": [[1, 0, 0], [0, c, -s], [0, s, c]],
             "y": [[c, 0, s], [0, 1, 0], [-s, 0, c]],
             "z": [[c, -s, 0], [s, c, 0], [0, 0, 1]]}[axis]
        M = np.eye(4)
        M[:3, :3] = R
        T = M @ T
    return T


# Named poses: bone -> [[axis, degrees], ...] in anny's "local-ref" parameterization
# (world-aligned axes; +x rotation swings a hanging limb backwards, +y lowers the left arm).
POSES: dict[str, dict[str, list]] = {
    "a_pose": {},
    "arms_out": {"upperarm01.L": [["y", -12]], "upperarm01.R": [["y", 12]]},
    "walk": {"upperleg01.L": [["x", -22]], "lowerleg01.L": [["x", 8]],
             "upperleg01.R": [["x", 14]], "lowerleg01.R": [["x", 22]],
             "upperarm01.L": [["y", 28], ["x", 16]], "upperarm01.R": [["y", -28], ["x", -18]],
             "lowerarm01.R": [["x", -15]]},
    "stride": {"upperleg01.L": [["x", -18]], "lowerleg01.L": [["x", 6]],
               "upperleg01.R": [["x", 12]], "lowerleg01.R": [["x", 18]],
               "upperarm01.L": [["y", -8], ["x", 12]], "upperarm01.R": [["y", 8], ["x", -12]]},
    "arm_across": {"upperarm01.R": [["y", -20], ["x", -30]], "lowerarm01.R": [["z", 95], ["x", -15]],
                   "upperarm01.L": [["y", 22]]},
    "hands_hips": {"upperarm01.L": [["y", -5], ["x", 15]], "lowerarm01.L": [["y", 75]],
                   "upperarm01.R": [["y", 5], ["x", 15]], "lowerarm01.R": [["y", -75]]},
}

# Extra poses for training people only (``training_spec``); the bundled people and
# ``random_spec`` never draw them, so the committed dataset regenerates unchanged.
TRAIN_POSES: dict[str, dict[str, list]] = {
    "arms_across": {"upperarm01.R": [["y", -20], ["x", -30]], "lowerarm01.R": [["z", 95], ["x", -15]],
                    "upperarm01.L": [["y", 20], ["x", -30]], "lowerarm01.L": [["z", -95], ["x", -15]]},
    "sit_like": {"upperleg01.L": [["x", -55]], "lowerleg01.L": [["x", 50]],
                 "upperleg01.R": [["x", -50]], "lowerleg01.R": [["x", 45]],
                 "upperarm01.L": [["y", 10], ["x", -20]], "upperarm01.R": [["y", -10], ["x", -20]]},
    "reach": {"upperarm01.L": [["y", 110]], "upperarm01.R": [["y", 10], ["x", -35]],
              "lowerarm01.R": [["x", -25]]},
    "lunge": {"upperleg01.L": [["x", -35]], "lowerleg01.L": [["x", 30]],
              "upperleg01.R": [["x", 20]], "lowerleg01.R": [["x", 25]],
              "upperarm01.L": [["y", 35], ["x", 25]], "upperarm01.R": [["y", -35], ["x", -25]]},
    "hands_front": {"upperarm01.L": [["y", 10], ["x", -45]], "lowerarm01.L": [["x", -50]],
                    "upperarm01.R": [["y", -10], ["x", -45]], "lowerarm01.R": [["x", -50]]},
}


@dataclass(frozen=True)
class PosedBody:
    """The posed body's main shell (eyes and mouth piece dropped).

    V : (n, 3) float64, F : (m, 3) int64
    part : (n,) str -- 'armL', 'armR', 'legL', 'legR', 'footL', 'footR', 'shoulder', 'head' or
        'torso', by the vertex's dominant bone
    heads : bone name -> (3,) float64 posed head position
    """

    V: np.ndarray
    F: np.ndarray
    part: np.ndarray
    heads: dict


def pose_body(model, phenotype: dict, pose: dict) -> PosedBody:
    """Pose anny with a phenotype (``gender``, ``age``, ``weight``, ... in [0, 1]) and a pose
    (bone -> [[axis, degrees], ...]) and keep the body's main shell."""
    import torch
    import trimesh

    params = {b: torch.tensor(_rot(steps)[None], dtype=model.dtype) for b, steps in pose.items()}
    with torch.no_grad():
        out = model(pose_parameters=params or None, phenotype_kwargs=dict(phenotype))
    V = out["vertices"][0].cpu().numpy().astype(np.float64)
    F = model.get_triangular_faces().cpu().numpy().astype(np.int64)
    w = model.vertex_bone_weights.cpu().numpy()
    ix = model.vertex_bone_indices.cpu().numpy()
    dom = ix[np.arange(len(ix)), np.argmax(w, axis=1)]
    labels = np.array(model.bone_labels)[dom]
    part = np.full(len(V), "torso", dtype=object)
    for name, keys in (("arm", ARM), ("leg", LEG), ("foot", FOOT), ("shoulder", SHOULDER), ("head", HEAD)):
        part[[any(lb.startswith(k) for k in keys) for lb in labels]] = name
    side = np.array(["L" if lb.endswith(".L") else "R" if lb.endswith(".R") else "" for lb in labels])
    mesh = trimesh.Trimesh(V, F, process=False)
    comps = trimesh.graph.connected_components(mesh.face_adjacency, nodes=np.arange(len(F)))
    keep = F[max(comps, key=len)]
    used = np.unique(keep)
    remap = -np.ones(len(V), dtype=np.int64)
    remap[used] = np.arange(len(used))
    part = part.astype(str)
    limb = (part == "arm") | (part == "leg") | (part == "foot")
    part = np.where(limb, np.char.add(part, side), part)
    P = out["bone_poses"][0].cpu().numpy()
    heads = {b: P[i, :3, 3].astype(np.float64) for i, b in enumerate(model.bone_labels)}
    return PosedBody(V[used], remap[keep], part[used], heads)


# --------------------------------------------------------------------------- pictures
def picture(views: list[tuple], path: Path, height: int = 400) -> None:
    """Render meshes side by side into one PNG (orthographic, white background).

    views : list of (V (n, 3), F (m, 3), colors (n, 3) uint8 or None[, sides]) where sides is a
        tuple of "front" (seen from -Y) and "side" (seen from the body's left, +X); both if omitted.
    """
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    os.environ.setdefault("MESA_SHADER_CACHE_DISABLE", "true")
    import pyvista as pv

    pv.OFF_SCREEN = True
    cams = {"front": (0, -1, 0), "side": (1, 0, 0)}
    views = [tuple(v) + (("front", "side"),) if len(v) == 3 else tuple(v) for v in views]
    n = sum(len(v[3]) for v in views)
    pl = pv.Plotter(off_screen=True, shape=(1, n), window_size=(int(height * 0.6) * n, height), border=False)
    k = 0
    zmin = min(v[0][:, 2].min() for v in views)
    zmax = max(v[0][:, 2].max() for v in views)
    for V, F, colors, sides in views:
        faces = np.hstack([np.full((len(F), 1), 3), F]).ravel()
        mesh = pv.PolyData(np.asarray(V, dtype=np.float32), faces)
        for side in sides:
            direction = cams[side]
            pl.subplot(0, k)
            if colors is not None:
                mesh.point_data["rgb"] = np.asarray(colors, dtype=np.uint8)
                pl.add_mesh(mesh, scalars="rgb", rgb=True, smooth_shading=True)
            else:
                pl.add_mesh(mesh, color=(0.85, 0.75, 0.68), smooth_shading=True)
            c = (V.min(0) + V.max(0)) / 2
            c[2] = (zmin + zmax) / 2
            pl.camera.focal_point = c
            pl.camera.position = c + 4.0 * np.array(direction)
            pl.camera.up = (0, 0, 1)
            pl.camera.parallel_projection = True
            pl.camera.parallel_scale = 0.53 * (zmax - zmin) + 0.02
            pl.set_background("white")
            k += 1
    path.parent.mkdir(parents=True, exist_ok=True)
    pl.screenshot(str(path))
    pl.close()


# --------------------------------------------------------------------------- garments
GARMENTS = ("skirt", "dress", "trousers", "shorts", "top")
CLOTH = {"skirt": (60, 90, 160), "dress": (150, 50, 70), "trousers": (70, 70, 80), "shorts": (90, 110, 70),
         "top": (220, 200, 120)}
SKIN = (225, 185, 160)


def _levels(body: PosedBody) -> dict[str, float]:
    """Key heights of the posed body (metres)."""
    h = body.heads
    hip = 0.5 * (h["upperleg01.L"][2] + h["upperleg01.R"][2])
    knee = 0.5 * (h["lowerleg01.L"][2] + h["lowerleg01.R"][2])
    ankle = 0.5 * (h["foot.L"][2] + h["foot.R"][2])
    return {"hip": hip, "knee": knee, "ankle": ankle, "root": h["root"][2],
            "waist": 0.5 * (h["root"][2] + h["spine03"][2]) + 0.02,
            "chest": 0.5 * (h["spine01"][2] + h["clavicle.L"][2]) - 0.02,
            "neck": h["neck01"][2] + 0.005, "scale": h["head"][2] - ankle}


def garment_solids(body: PosedBody, kind: str, g: dict) -> list[tuple[np.ndarray, np.ndarray]]:
    """The solids of one garment on ``body``. ``g`` holds its looseness parameters
    (``margin``, ``flare``, ``length`` in [0, 1]); see ``random_spec``."""
    lv = _levels(body)
    part = body.part
    lower = body.V[(part == "torso") | np.char.startswith(part, "leg")]
    torso = body.V[part == "torso"]
    upper = body.V[(part == "torso") | (part == "shoulder")]
    mg, fl, ln = float(g["margin"]), float(g["flare"]), float(g["length"])
    if kind == "skirt":
        hem = lv["hip"] + (lv["knee"] - lv["hip"]) * (0.6 + 0.8 * ln)
        return [G.fitted_solid(lower, lv["waist"], hem, mg, flare=fl, monotone_below=lv["hip"] + 0.02)]
    if kind == "dress":
        hem = lv["knee"] + (lv["ankle"] - lv["knee"]) * (0.3 + 0.55 * ln)
        return [G.fitted_solid(lower, lv["chest"], hem, mg, flare=fl, monotone_below=lv["hip"] + 0.02, tuck=0.9)]
    if kind in ("trousers", "shorts"):
        crotch = lv["hip"] - 0.085 * lv["scale"] / 1.5
        out = [G.fitted_solid(lower, lv["waist"], crotch - 0.02, mg, flare=0.0, smooth=2)]
        if kind == "trousers":
            hem = lv["ankle"] + 0.06 + (lv["knee"] - lv["ankle"]) * 0.6 * (1 - ln)
        else:   # shorts: the hem between 25 % and 85 % of the way from the crotch to the knee
            hem = crotch + (lv["knee"] - crotch) * (0.25 + 0.6 * ln)
        for side in "LR":
            leg = body.V[part == "leg" + side]
            margin = np.linspace(mg, mg + 0.5 * fl, max(int(np.ceil((crotch + 0.05 - hem) / 0.01)) + 1, 2))
            x_range = (0.006, np.inf) if side == "L" else (-np.inf, -0.006)   # legs never touch
            out.append(G.fitted_solid(leg, crotch + 0.05, hem, margin, flare=0.5 * fl, tuck=0.8, smooth=4,
                                      monotone_below=lv["knee"] + 0.08, hang=False, x_range=x_range))
        return out
    if kind == "top":
        hem = lv["root"] - (0.02 + 0.10 * ln)
        n = max(int(np.ceil((lv["neck"] - hem) / 0.01)) + 1, 2)
        ramp = np.clip(np.linspace(0, (lv["neck"] - hem) / 0.12, n), 0.15, 1.0)  # snug at the neck
        return [G.fitted_solid(torso, lv["neck"], hem, mg * ramp, flare=fl, tuck=0.9, smooth=3)]
    raise ValueError(f"garment kind must be one of {GARMENTS}, got {kind!r}")


# --------------------------------------------------------------------------- people
OUTFITS = (("skirt", "top"), ("dress",), ("trousers", "top"), ("trousers",), ("skirt",), ("dress", "top"))


def random_spec(seed: int) -> dict:
    """A random person (phenotype, pose, outfit) drawn from ``seed``; JSON-serialisable."""
    rng = np.random.default_rng(seed)
    u = lambda a, b: round(float(rng.uniform(a, b)), 3)  # noqa: E731
    phen = {"gender": u(0, 1), "age": u(0.45, 0.85), "muscle": u(0.2, 0.8), "weight": u(0.15, 0.85),
            "height": u(0.25, 0.8), "proportions": u(0.3, 0.7)}
    outfit = OUTFITS[int(rng.integers(len(OUTFITS)))]
    gs = []
    for kind in outfit:
        gs.append({"kind": kind, "margin": u(0.015, 0.035), "flare": u(0.03, 0.14), "length": u(0, 1)})
    return {"phenotype": phen, "pose": str(rng.choice(list(POSES))), "pose_jitter": 4.0, "garments": gs}


TRAIN_OUTFITS = OUTFITS + (("shorts", "top"), ("shorts",), ("skirt", "top"), ("trousers", "top"), ("dress",))
SKIN_TONES = ((241, 194, 167), (224, 172, 138), (198, 134, 98), (160, 105, 72), (112, 72, 50), (80, 52, 38))


def training_spec(seed: int) -> dict:
    """A random training person: wider poses, shorts, random garment colours and patterns, skin tones.

    Like :func:`random_spec` (which the bundled ``p07_random`` rests on and which stays as it is),
    drawn from ``seed`` alone and JSON-serialisable.
    """
    rng = np.random.default_rng([seed, 7])
    u = lambda a, b: round(float(rng.uniform(a, b)), 3)  # noqa: E731
    colour = lambda: [int(x) for x in rng.integers(20, 236, 3)]  # noqa: E731
    phen = {"gender": u(0, 1), "age": u(0.4, 0.9), "muscle": u(0.1, 0.9), "weight": u(0.1, 0.9),
            "height": u(0.2, 0.85), "proportions": u(0.25, 0.75)}
    outfit = TRAIN_OUTFITS[int(rng.integers(len(TRAIN_OUTFITS)))]
    gs = []
    for kind in outfit:
        loose = rng.random() < 0.5
        g = {"kind": kind, "margin": u(0.02, 0.045) if loose else u(0.008, 0.02),
             "flare": u(0.06, 0.2) if loose else u(0.0, 0.05), "length": u(0, 1), "color": colour()}
        r = rng.random()
        if r < 0.45:
            g["pattern"] = {"kind": str(rng.choice(["stripes", "checks", "dots"])), "period": u(0.03, 0.12),
                            "color": colour(), "axis": str(rng.choice(["z", "x"]))}
        gs.append(g)
    poses = list(POSES) + list(TRAIN_POSES)
    skin = SKIN_TONES[int(rng.integers(len(SKIN_TONES)))]
    return {"phenotype": phen, "pose": str(rng.choice(poses)), "pose_jitter": 8.0, "garments": gs,
            "skin": [int(c) for c in skin]}


def _jitter(pose: dict, deg: float, rng: np.random.Generator) -> dict:
    """Add small random rotations to the limbs (deterministic from ``rng``)."""
    out = {b: list(v) for b, v in pose.items()}
    for b in ("upperarm01.L", "upperarm01.R", "lowerarm01.L", "lowerarm01.R", "upperleg01.L",
              "upperleg01.R", "spine03", "neck01"):
        extra = [[ax, float(rng.uniform(-deg, deg))] for ax in "xyz"]
        out[b] = out.get(b, []) + extra
    return out


def mesh_stats(V: np.ndarray, F: np.ndarray) -> dict:
    """Closedness figures of a mesh (trimesh): watertight, winding, volume, components, genus."""
    import trimesh

    m = trimesh.Trimesh(V, F, process=False)
    comps = len(trimesh.graph.connected_components(m.face_adjacency, nodes=np.arange(len(F))))
    chi = int(m.euler_number)
    return {"faces": int(len(F)), "vertices": int(len(V)), "watertight": bool(m.is_watertight),
            "winding_consistent": bool(m.is_winding_consistent), "volume_m3": round(float(m.volume), 5),
            "components": comps, "euler": chi, "genus": (2 * comps - chi) // 2}


def _decimate(V: np.ndarray, F: np.ndarray, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadric edge-collapse decimation (pymeshlab) to at most ``max_faces``, topology kept."""
    if len(F) <= max_faces:
        return V, F
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(V, F))
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(max_faces), preservetopology=True,
                                                preservenormal=True, qualitythr=0.5)
    m = ms.current_mesh()
    return m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64)


def generate_person(model, seed: int, spec: dict | None = None, max_faces: int = 80000):
    """One clothed person.

    Parameters
    ----------
    model : the anny model (``build_model()``), built once and reused.
    seed : int -- draws the spec when ``spec`` is None, and the pose jitter.
    spec : dict or None -- ``{"phenotype": {...}, "pose": name or {bone: [[axis, deg], ...]},
        "pose_jitter": deg, "garments": [{"kind", "margin", "flare", "length"}, ...]}``.

    Returns
    -------
    (V, F) : the clothed watertight solid, V (n, 3) float64 metres, F (m, 3) int64
    (Vb, Fb) : the naked posed body (body prior), same frame
    description : dict -- the spec used, mesh statistics, and ``colors`` (n, 3) uint8 per clothed
        vertex (skin or garment colour; not JSON, drop it before dumping).
    """
    spec = random_spec(seed) if spec is None else spec
    rng = np.random.default_rng([seed, 1])
    poses = {**POSES, **TRAIN_POSES}
    pose = poses[spec["pose"]] if isinstance(spec["pose"], str) else spec["pose"]
    if spec.get("pose_jitter", 0):
        pose = _jitter(pose, float(spec["pose_jitter"]), rng)
    body = pose_body(model, spec.get("phenotype", {}), pose)
    solids, colours = [(body.V, body.F)], [tuple(spec.get("skin", SKIN))]
    patterns = [None]
    for g in spec["garments"]:
        for sol in garment_solids(body, g["kind"], g):
            solids.append(sol)
            colours.append(tuple(g.get("color", CLOTH[g["kind"]])))
            patterns.append(g.get("pattern"))
    V, F, source = G.union(solids)
    V, F = _decimate(V, F, max_faces)
    colors = _colour_vertices(V, solids, colours, patterns)
    desc = {"seed": int(seed), "spec": spec, "clothed": mesh_stats(V, F), "body": mesh_stats(body.V, body.F),
            "height_m": round(float(body.V[:, 2].max() - body.V[:, 2].min()), 3), "colors": colors}
    return (V, F), (body.V, body.F), desc


def pattern_colours(V: np.ndarray, colour, pattern: dict | None) -> np.ndarray:
    """Per-vertex colour of a garment: plain, or a procedural pattern in 3-D (so it stays on the cloth).

    V : (n, 3) float64 metres -> (n, 3) uint8. ``pattern``: ``{"kind": "stripes" | "checks" | "dots",
    "period": metres, "color": [r, g, b], "axis": "z" | "x"}`` or None (plain ``colour``).
    """
    base = np.tile(np.asarray(colour, np.uint8), (len(V), 1))
    if not pattern:
        return base
    per = float(pattern["period"])
    second = np.asarray(pattern["color"], np.uint8)
    a = 2 if pattern.get("axis", "z") == "z" else 0
    if pattern["kind"] == "stripes":
        on = np.floor(V[:, a] / (per / 2)) % 2 == 1
    elif pattern["kind"] == "checks":
        on = (np.floor(V[:, 0] / (per / 2)) + np.floor(V[:, 1] / (per / 2)) + np.floor(V[:, 2] / (per / 2))) % 2 == 1
    else:  # dots: a cubic lattice of balls of radius period / 4
        q = V / per - np.round(V / per)
        on = np.linalg.norm(q, axis=1) < 0.25
    base[on] = second
    return base


def _colour_vertices(V, solids, colours, patterns=None) -> np.ndarray:
    """Colour each vertex by the input solid whose vertices lie nearest (skin or a garment)."""
    from scipy.spatial import cKDTree

    patterns = patterns or [None] * len(solids)
    # Later solids (garments) win ties: a vertex on a garment's surface is cloth.
    best = np.full(len(V), np.inf)
    out = np.zeros((len(V), 3), dtype=np.uint8)
    for (Vs, Fs), col, pat in zip(solids, colours, patterns):
        pts = np.vstack([Vs, Vs[Fs].mean(axis=1)])
        d, _ = cKDTree(pts).query(V)
        take = d <= best + 1e-4
        out[take] = pattern_colours(V[take], col, pat)
        best = np.minimum(best, d)
    return out


# --------------------------------------------------------------------------- CLI
def _write_person(out: Path, name: str, clothed, body, desc: dict) -> dict:
    from pipeline.io import write_ply

    (V, F), (Vb, Fb) = clothed, body
    write_ply(out / "meshes" / f"{name}.ply", V, F, colors=desc["colors"])
    write_ply(out / "meshes" / f"{name}_body.ply", Vb, Fb)
    picture([(V, F, desc["colors"]), (Vb, Fb, None, ("front",))], out / "pictures" / f"{name}.png")
    info = {k: v for k, v in desc.items() if k != "colors"}
    info["name"] = name
    info["bytes"] = sum((out / "meshes" / f).stat().st_size for f in (f"{name}.ply", f"{name}_body.ply"))
    return info


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=HERE, help="output folder (meshes/, pictures/ inside)")
    ap.add_argument("--count", type=int, default=None, help="make N random people instead of seeds.json")
    ap.add_argument("--seed", type=int, default=0, help="first seed of the random people")
    ap.add_argument("--only", nargs="*", default=None, help="names from seeds.json to (re)make")
    a = ap.parse_args(argv)
    if a.count is not None:
        people = [{"name": f"r{a.seed + i:05d}", "seed": a.seed + i, "spec": None} for i in range(a.count)]
    else:
        people = json.loads(SEEDS.read_text())["people"]
        if a.only:
            people = [p for p in people if p["name"] in a.only]
    model = build_model()
    summary = []
    for p in people:
        clothed, body, desc = generate_person(model, int(p["seed"]), p.get("spec"))
        info = _write_person(a.out, p["name"], clothed, body, desc)
        c = info["clothed"]
        print(f"{p['name']:<16} faces {c['faces']:>6}  genus {c['genus']}  watertight {c['watertight']}"
              f"  volume {c['volume_m3']:.4f} m3  {info['bytes'] / 1e6:.2f} MB", flush=True)
        summary.append(info)
    if a.count is None and not a.only:
        (a.out / "meshes").mkdir(parents=True, exist_ok=True)
        (a.out / "meshes" / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
