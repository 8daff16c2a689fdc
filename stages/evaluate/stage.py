"""Stage ``evaluate``: every reconstruction variant against the ground-truth scan (DESIGN §4).

::

    prepare/gt.ply           (scan, world frame, metres)  ----------------------+
    prepare/camera.json      world_to_camera                                    |
    complete/<v>/complete.ply (camera frame) --Camera.to_world--> world frame --+--> metrics
                                              [--ICP--> only if registration: icp, and labelled]

    metrics.json    per variant: chamfer_cm, p2s_cm, s2p_cm, normal (+ the protocol: seed,
                    sample count, image size, views, registration), ``normals``: which normal
                    maps the numbers rest on (normals/normals.json: source, label, checkpoint
                    and its sha256), ``views`` (``rendered`` by prepare or ``icon``: the
                    benchmark's own renders and cameras), ``warnings`` (e.g. an open ground-truth scan) and the time
                    and peak memory of every upstream stage (their meta.json)
    p2s_<v>.npy     (n_gt,) float32 cm: each scan vertex -> the variant's surface
    rec2gt_<v>.npy  (n_v,) float32 cm: each variant vertex -> the scan's surface
                    (both through the k nearest vertices' fans, distance.ring_distance: an
                    upper bound of the exact distance, equal to it almost everywhere; for the
                    pictures only, the metrics use the exact kernel). With ``dense``: exact,
                    and metrics.json also holds chamfer_dense_cm, p2s_dense_cm, s2p_dense_cm,
                    their area-weighted means (metrics.DenseDistances: the integral the 1000
                    samples estimate, without their noise; beside the protocol, not in it)
    views.png       normal images (the ones the Normal metric compares): rows ground truth and
                    the variants, columns front / right / back / left
    error.png       the variants coloured by their distance to the scan, and the scan coloured
                    by its distance (P2S) to each variant, front and back (ray-cast, stages.evaluate.pictures)

Samples without a scan (``images:`` datasets) get a ``metrics.json`` with no variants and the
stage times only.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.camera import Camera
from pipeline.errors import InputError
from pipeline.io import load_mesh, read_json, read_ply, write_json, write_png
from pipeline.stage import Inputs, stage
from stages.common.provenance import read_provenance

from . import metrics as M

VARIANTS = ("ours", "linear", "direct", "poisson")
UPSTREAM = ("prepare", "body", "normals", "depth", "stitch", "interpolate", "complete")


@dataclass(frozen=True)
class EvaluateParams:
    """The ``evaluate:`` section of params.yaml."""

    n_samples: int = 1000                                # area-uniform samples per mesh (protocol: 1000)
    seed: int = 0                                        # seed of those samples (reported)
    image_size: int = 512                                # normal images, per view (protocol: 512)
    variants: tuple[str, ...] = VARIANTS                 # complete/<variant>/complete.ply to evaluate
    registration: Literal["none", "icp"] = "none"        # icp: rigid ICP onto the scan first (labelled)
    icp_iterations: int = 30
    pictures: bool = True                                # views.png and error.png
    error_max_cm: float = 5.0                            # top of the colour scale of error.png
    dense: bool = False                                  # also the every-vertex Chamfer / P2S (exact; ~0.3 s a variant)

    def __post_init__(self) -> None:
        bad = [v for v in self.variants if v not in VARIANTS]
        if bad or not self.variants:
            raise ValueError(f"evaluate.variants must be a non-empty list of {', '.join(VARIANTS)}, got "
                             f"{list(self.variants)}" + (f" (unknown: {', '.join(map(str, bad))})" if bad else ""))
        if not isinstance(self.n_samples, int) or self.n_samples < 1:
            raise ValueError(f"evaluate.n_samples must be an integer >= 1, got {self.n_samples!r}")
        if not isinstance(self.image_size, int) or self.image_size < 8:
            raise ValueError(f"evaluate.image_size must be an integer >= 8, got {self.image_size!r}")
        if not self.error_max_cm > 0:
            raise ValueError(f"evaluate.error_max_cm must be > 0, got {self.error_max_cm!r}")


def _sample_info(prep: Path) -> dict:
    """prepare's ``sample.json`` (or {} for artifacts without one)."""
    p = Path(prep) / "sample.json"
    d = read_json(p) if p.is_file() else {}
    return d if isinstance(d, dict) else {}


def _view_yaw(prep: Path, default: float) -> float:
    """prepare's ``sample.json`` ``view_yaw_deg`` (a given camera's yaw), else ``default``."""
    return float(_sample_info(prep).get("view_yaw_deg", default))


def ground_truth_warnings(prep: Path) -> tuple[dict, list[str]]:
    """(prepare's ``sample.json`` ``gt`` record or {}, warnings to print beside the numbers)."""
    p = Path(prep) / "sample.json"
    if not p.is_file():
        return {}, []
    d = read_json(p)
    gt = d.get("gt", {}) if isinstance(d, dict) else {}
    warnings = []
    if gt and gt.get("watertight") is False:
        warnings.append(f"ground truth is not watertight ({gt.get('boundary_edges', '?')} boundary edges, "
                        f"{gt.get('components', '?')} components): distances are measured to an open surface")
    return gt, warnings


def _read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    if not path.is_file():
        raise InputError(path, "mesh file not found")
    if path.suffix.lower() == ".ply":
        m = read_ply(path)
    else:
        m = load_mesh(path)
    if len(m.F) == 0:
        raise InputError(path, f"mesh has no triangles ({len(m.V)} vertices)")
    return m.V, m.F


def stage_times(dirs: dict[str, Path]) -> dict[str, dict[str, float]]:
    """``{stage: {"wall_s", "peak_mb"}}`` from the ``meta.json`` of every input folder that has one."""
    out: dict[str, dict[str, float]] = {}
    for name, d in dirs.items():
        meta = Path(d) / "meta.json"
        if meta.is_file():
            m = read_json(meta)
            if isinstance(m, dict):
                out[name] = {k: float(m[k]) for k in ("wall_s", "peak_mb") if isinstance(m.get(k), (int, float))}
    return out


def _preload(params: EvaluateParams) -> tuple[str, ...]:
    """Libraries the runner may import while earlier tasks run (the pictures' codec and the ray caster)."""
    return ("cv2", "embreex")


@stage(name="evaluate", after=UPSTREAM, params=EvaluateParams, outputs=("metrics.json",),
       preload=_preload)
def run(inputs: Inputs, params: EvaluateParams, out: Path) -> None:
    """Chamfer, P2S and normal error of every variant against the scan, with pictures."""
    t0 = time.perf_counter()
    sample = inputs.sample
    prep = Path(inputs["prepare"])
    complete = Path(inputs["complete"])
    result: dict = {"sample": sample.name, "dataset": sample.dataset,
                    "protocol": {"n_samples": params.n_samples, "seed": params.seed, "image_size": params.image_size,
                                 "views": list(M.VIEW_NAMES), "registration": params.registration, "units": "cm",
                                 "normal": "mean over pixels of 4 views of sum_c (I_rec - I_gt)^2, I = (n+1)/2"},
                    "normals": read_provenance(inputs.dirs.get("normals")),
                    "variants": {}, "missing_variants": [], "warnings": [],
                    "stage_times": stage_times({k: Path(v) for k, v in inputs.dirs.items()})}
    gt_check, result["warnings"] = ground_truth_warnings(prep)
    if gt_check:
        result["ground_truth_check"] = gt_check
    result["views"] = _sample_info(prep).get("views", "rendered" if (prep / "gt.ply").is_file() else "given")
    for w in result["warnings"]:
        print(f"warning: {w}", flush=True)
    gt_path = prep / "gt.ply"
    if not gt_path.is_file():
        result["ground_truth"] = False
        result["evaluate_s"] = time.perf_counter() - t0
        write_json(out / "metrics.json", result)
        return
    result["ground_truth"] = True
    cam = Camera.load(prep / "camera.json")
    Vg, Fg = _read_mesh(gt_path)
    extra = dict(sample.extra)
    # the 4 views turn with the input camera: a given (ICON) camera's own yaw when prepare found one
    yaw = _view_yaw(prep, float(extra.get("yaw_deg", 0.0)))
    cams = M.view_cameras(Vg.min(0), Vg.max(0), size=params.image_size, up=extra.get("up", "z"),
                          front=extra.get("front", "-y"), yaw_deg=yaw)
    img_gt = M.normal_images(Vg, Fg, cams)
    try:                                     # the scan's search, built once for every variant and query
        bvh_gt = M.TriangleBVH(Vg, Fg)
    except RuntimeError:                     # no C compiler: each query chooses its own (numpy) search
        bvh_gt = None
    rows = [("ground truth", img_gt)]
    err_meshes = []
    for v in params.variants:
        path = complete / v / "complete.ply"
        if not path.is_file():
            result["missing_variants"].append(v)
            continue
        Vc, Fr = _read_mesh(path)
        Vr = cam.to_world(Vc)
        entry: dict = {}
        if params.registration == "icp":
            T = M.icp_rigid(Vr, Vg, Fg, iterations=params.icp_iterations, seed=params.seed)
            Vr = Vr @ T[:3, :3].T + T[:3, 3]
            entry["icp_transform"] = T.tolist()
        d = M.surface_distances(Vg, Fg, Vr, Fr, n_samples=params.n_samples, seed=params.seed, bvh_gt=bvh_gt)
        img = M.normal_images(Vr, Fr, cams)
        # per-vertex maps for the pictures: the fast fan search (an upper bound, nearly always
        # exact); the metrics above use the exact kernel
        if params.dense:            # exact distances of every vertex: the maps and the dense metrics
            p2s_v = M.point_mesh_distance(Vg, Vr, Fr).distance * 100.0
            rec_v = M.point_mesh_distance(Vr, Vg, Fg, bvh=bvh_gt).distance * 100.0
            dd = M.dense_distances(Vg, Fg, p2s_v, Vr, Fr, rec_v)
            entry.update(chamfer_dense_cm=dd.chamfer, p2s_dense_cm=dd.p2s, s2p_dense_cm=dd.s2p)
        else:
            p2s_v = M.ring_distance(Vg, Vr, Fr) * 100.0
            rec_v = M.ring_distance(Vr, Vg, Fg) * 100.0
        np.save(out / f"p2s_{v}.npy", p2s_v.astype(np.float32))
        np.save(out / f"rec2gt_{v}.npy", rec_v.astype(np.float32))
        entry = {"chamfer_cm": 100.0 * d.chamfer, "p2s_cm": 100.0 * d.p2s, "s2p_cm": 100.0 * d.s2p,
                 "normal": M.normal_image_error(img, img_gt), "vertices": int(len(Vr)), "faces": int(len(Fr)),
                 "registration": params.registration, **entry}
        result["variants"][v] = entry
        rows.append((v, img))
        err_meshes.append((v, Vr, Fr, rec_v, p2s_v))
    if not result["variants"]:
        raise InputError(complete, f"no variant to evaluate: expected <variant>/complete.ply for one of "
                                   f"{list(params.variants)}, found none")
    if params.pictures:
        from . import pictures

        label = " (ICP-registered)" if params.registration == "icp" else ""
        write_png(out / "views.png", pictures.views_grid(rows, M.VIEW_NAMES, title=f"{sample.name}{label}"))
        write_png(out / "error.png", pictures.error_maps(Vg, Fg, err_meshes, (cams[0], cams[2]),
                                                         clim_cm=params.error_max_cm, title_suffix=label))
    result["evaluate_s"] = time.perf_counter() - t0
    write_json(out / "metrics.json", result)
