"""The ``complete`` stage: the interpolated body -> completed bodies, one per variant (paper §3.3).

::

    interpolate/interpolated.ply (closed, vertex flag `interpolated` = the set p)
        |-- L, M (cotangent, eqs. 4-5)  --  k-band reconstruction X_k (eq. 6, exact | fast)
        |       |-- ours    : delta_p <- (L X_k)_p, anchors = not p, least squares (eq. 7), bulge fix
        |       '-- direct  : x_p <- X_k[p]                       (paper Fig. 8a-b)
        |           (both then kept inside the person's outline, :mod:`.silhouette`, and
        |            untangled: points of p on a self-intersecting face blended back
        |            towards M_L until none is left, :mod:`.untangle`; p = the strip and the filled
        |            points, the torn walls stay as interpolated unless ``edit_tears``)
        |-- linear  : the interpolated mesh as it is
    stitch/holed.ply -- poisson : screened Poisson of the front + back points with normals

    writes <variant>/complete.ply, <variant>/preview.png, spectral.npz, complete.json (per variant:
    self-intersecting faces, watertight, components, genus; what the repair did)

Defaults. ``k`` = 1000, from ``bench/k_sweep.py``: the whole pipeline on the 8 bundled people
at 512^2, fast mode, scored by the evaluation protocol (DESIGN §4). Chamfer mean / median of
``ours`` in cm: 0.702 / 0.630 at k = 200, 0.664 / 0.599 at 400, 0.664 / 0.594 at 700, **0.652 /
0.573 at 1000**, 0.653 / 0.590 at 1500, 0.656 / 0.586 at 2500 (``linear``: 0.663 / 0.610); the
normal error falls slowly with k (0.0178 at 200, 0.0171 at 1000, 0.0170 at 2500), and fast mode
takes the same time at every k. (On ``p00_skirt`` alone, ``bench/complete.py`` found the
interpolated vertices nearest the scan at k = 400: 0.606 cm against 0.618 at 1000; one person
was the reason for the earlier default of 400. With ``mode = "exact"``, k = 1000 takes ~10 min
and 2.7 GB on that person.)
``bulge_threshold`` = 0.5 mean edge lengths -- the edited strip's largest point-to-plane
distance was 0.19-0.31 edge lengths for every k, the integrated front/back surface's own
99.9th percentile 0.50, so the test only fires on real spikes;
``mode`` = "fast" with ``fast_rel_width`` = 0.25 -- on p00_skirt 0.009 / 0.002 / 0.002 cm
Chamfer from "exact" at k = 200 / 500 / 1000 in 12-17 s (at 0.1), where exact takes 126 / 356
/ 598 s; the width and the degree it sets are in the ``fast_damping`` paragraph;
``poisson_depth`` = 9 -- octree cells of ~5 mm at the 512^2 people's 1.8 m, about the input's
4.2 mm vertex spacing: 111 k vertices on p00_skirt for 116 k input points (depth 10 made 212 k,
twice the screened-Poisson time and twice the cost of every check, preview and evaluation of
the baseline after it); its Chamfer to the scan 0.248 cm at depth 9 against 0.241 at depth 10
(10 000 samples: 0.260 / 0.257), the baseline's own resolution limit, not a change of method;
``fast_damping`` = "lanczos" -- the same transition width at half the degree (63 shift-invert
solves instead of Jackson's 126 at width 0.1; ~1 % overshoot next to the cutoff). On p00_skirt
(issue 15, 116 k vertices) ``ours`` is 0.0014 cm Chamfer from exact k = 1000 (over the
interpolated vertices 0.0075), against 0.0012 (0.0065) with Jackson at 126 and 0.0017 (0.0094)
with Jackson at 63 (``fast_rel_width`` 0.2); Lanczos at 32 terms 0.0020 (0.0108). The width
was widened for issue 15's time targets, 0.1 -> 0.2 (32 solves) -> 0.25 (26 solves), each step
measured on the whole stage (bulge fix and untangling included) against the exact k = 1000
``ours``:

    width  degree  Chamfer to exact  (interpolated)  to width 0.1   max move   stage CPU
    0.10     63       0.0014 cm        0.0052 cm          -           0.40 cm    3.98 s
    0.15     42       0.0017           0.0064           0.0004        0.25       3.50
    0.20     32       0.0020           0.0074           0.0007        0.60       3.11
    0.25     26       0.0022           0.0082           0.0010        0.60       2.99

(CPU of :func:`complete_variants` for ``ours``, load 7-8; 7 untangling rounds in every row; at
0.2 and 0.25 the stage's mesh has 0 self-intersecting faces, watertight, one component). 0.25
stays 4.5x inside issue 15's 0.01 cm bound (measured again at 1a49837: 0.00219 cm against
0.00198 at 0.2 and 0.00244 at 0.3) and moves no evaluated mean beyond the protocol's sampling
noise (the 8 bundled people against 0.2, ``ours``: network normals Chamfer +0.0002 cm, P2S
-0.00001, Normal -0.000001; ground-truth normals +0.0002 / -0.00007 / -0.00001; per person up
to 0.007 cm, the sampled points moving with the mesh); at 0.3 the network normals' Chamfer
mean rose by 0.0017 cm. Before, 0.1 against 0.2 on all 8 bundled people (the whole run, the
same upstream artifacts): every variant 0 self-intersecting faces, watertight, one piece;
``ours`` 0.0009 cm mean (max 0.0015) vertex-to-surface Chamfer from the 0.1 mesh, ``direct``
0.0017 (0.0022); the evaluation's Chamfer to the scan (1000 samples) moves by up to 0.0053 cm per person for
``ours`` (mean over the 8: 0.2459 -> 0.2461 cm) and 0.0095 for ``direct`` (0.2444 -> 0.2464);
the largest vertex move per person 0.08-0.9 cm (``ours``);
``rows`` = "p" -- the square system; the paper's over-determined "ring" rows keep the linear
crease of the anchors' delta coordinates and were worse than ``linear`` on the band-cut sphere.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal, Optional

import numpy as np

from pipeline.errors import InputError
from pipeline.io import read_json, read_ply, write_json, write_ply, write_png
from pipeline.stage import Inputs, stage
from stages.common.intersect import self_intersections
from stages.interpolate.quality import surface_report

from . import harmonics as H
from .editing import complete_region
from .laplacian import check_mesh, cotan_laplacian, is_watertight_manifold, mean_edge_length, surface_area, vertex_normals
from .poisson import oriented_points, screened_poisson
from .silhouette import clamp_to_silhouette, signed_distance
from .untangle import untangle

VARIANTS = ("ours", "linear", "direct", "poisson")


@dataclass(frozen=True)
class CompleteParams:
    """The ``complete:`` section of params.yaml.

    variants : which of ours / linear / direct / poisson to write.
    k : number of manifold harmonics of the band-limited reconstruction (eq. 6).
    mode : "exact" (band-by-band shift-invert eigenvectors), "fast" (Chebyshev filter of the
        shift-inverted operator) or "fast_plain" (Chebyshev filter of M^-1 L, no factorisation).
    band : eigenpairs per shift-invert call in exact mode.
    fast_rel_width : transition width of the fast filter, relative to the cutoff eigenvalue.
    fast_damping : "jackson" or "lanczos" damping of the fast filter.
    factor : the fast filter's sparse factorisation (:mod:`stages.complete.factor`): "auto"
        (CHOLMOD through cholespy where installed, a dependency of the project: factor ~1.0 s
        and 12 ms a solve on p00_skirt against SuperLU's 1.3 s + 0.2 s of set-up and 26 ms;
        the same mesh to ~1e-14), "cholmod" or "superlu" (the reference).
    rows : "p" (square system) or "ring" (the paper's over-determined least squares).
    bulge_threshold : point-to-plane threshold of the bulge test in mean edge lengths (0 = off).
    bulge_fix : "plane" (a bulge moves along its normal onto its 1-ring plane, by at most
        ``bulge_cap`` mean edge lengths) or "average" (the paper: reset to the 1-ring average).
    bulge_cap : the largest move of the "plane" fix, in mean edge lengths.
    poisson_depth, poisson_trim, poisson_scale : screened Poisson octree depth, density-quantile
        trim (0 keeps it closed) and box scale.
    edit_tears : also edit the points of torn triangles (interpolated.ply's side 3: the walls
        interpolate builds across a depth discontinuity inside one map). Off: they keep their
        interpolated place and only the side strip and the filled points are completed. The
        k-band shape blurs an arm into the torso behind it, so editing those walls folds them
        through the surfaces (p03_across, arms across the body: Chamfer 0.285 cm edited, 0.197
        kept, 0.206 for linear; 6 527 self-intersecting faces edited, 84 kept).
    untangle : where an edit of p (``ours``, ``direct``) made faces intersect, blend the points
        of p there back towards the interpolated mesh until none do
        (:mod:`stages.complete.untangle`; what it did goes into complete.json).
    silhouette_clamp : move the points of ``ours`` and ``direct``'s completed strip that project
        past the person's outline (the union of the normal maps' masks) back onto it, in the
        image plane at their own depth (:mod:`.silhouette`), before the untangling. The edit
        bows the strip outwards (the k-band shape is round there): on the 8 bundled people
        2.5-26 % of its points land more than half a pixel outside the mask (up to 2.1 px),
        ``linear``'s none, the scans' own at most 0.05 %. ~0.05 s a variant.
    silhouette_margin : how far past the outline (pixels) a point may stay. 0 (the mask's pixel
        edge), chosen on the 16 held-out generated people (ground-truth normals, front view;
        ``ours`` Chamfer mean / every-vertex Chamfer mean, cm): 0.4128 / 0.4383 at 0, 0.4132 /
        0.4394 at 0.25, 0.4128 / 0.4415 at 0.5, 0.4157 / 0.4438 unclamped (``linear`` 0.4152 /
        0.4379). The scans' own points reach up to 0.72 px past their masks, 3-4 % of them past 0.
    carve : carve the empty space the body prior shows between two limbs out of ``ours``,
        ``linear`` and ``direct`` (:mod:`stages.complete.carve`; needs the normals stage's
        prior_gap.exr, an orthographic camera), guarded by ``carve_topology``. Seen from the
        side it takes ``ours`` on the 8 bundled people from 1.684 to 1.445 cm Chamfer mean
        (``poisson`` 1.485), every mesh genus 0 and free of self-intersections. Off by default:
        from the front it moves the means by less than the protocol's noise (ground-truth
        normals 0.2331 -> 0.2307, the network's 0.6975 -> 0.6966) for 1-2.4 s more per carved
        variant, which the one-person time of issue 15 (8.9 s of 10) cannot take (README,
        "Seen from the side").
    carve_margin : how far (metres) into the gap each limb's clothing may reach.
    carve_topology : "keep": a cut that raises the genus, makes faces intersect or cuts a piece
        off is tried once more, farther from the torn walls, and else not made; "any": the
        first cut stays (its largest shell).
    self_intersections : count each variant's self-intersecting faces (pymeshlab) into complete.json.
    preview : write previews.
    """

    variants: tuple[str, ...] = VARIANTS
    k: int = 1000
    mode: Literal["exact", "fast", "fast_plain"] = "fast"
    band: int = 200
    fast_rel_width: float = 0.25
    fast_damping: Literal["jackson", "lanczos"] = "lanczos"
    factor: Literal["auto", "cholmod", "superlu"] = "auto"
    rows: Literal["p", "ring"] = "p"
    bulge_threshold: float = 0.5
    bulge_fix: Literal["plane", "average"] = "plane"
    bulge_cap: float = 1.0
    poisson_depth: int = 9
    poisson_trim: float = 0.0
    poisson_scale: float = 1.5
    edit_tears: bool = False
    untangle: bool = True
    silhouette_clamp: bool = True
    silhouette_margin: float = 0.0
    carve: bool = False
    carve_margin: float = 0.015
    carve_topology: Literal["keep", "any"] = "keep"
    self_intersections: bool = True
    preview: bool = True


@dataclass(frozen=True)
class Spectral:
    """The band-limited reconstruction shared by ``ours`` and ``direct``.

    Xk : (n, 3) float64; eigenvalues : (k,) (exact; empty in fast mode); coefficients : (k, 3)
    spectral coefficients (exact) or (d + 1,) Chebyshev coefficients (fast); info : dict.
    """

    Xk: np.ndarray
    eigenvalues: np.ndarray
    coefficients: np.ndarray
    seconds: float
    info: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Variant:
    """One completed mesh: V (n, 3), F (m, 3), region (n,) bool or None, reset (r,) int64, seconds,
    untangled (the repair's stats, None when it did not run), clamped (the silhouette clamp's
    stats, None when it did not run)."""

    V: np.ndarray
    F: np.ndarray
    region: Optional[np.ndarray]
    reset: np.ndarray
    seconds: float
    untangled: Optional[dict] = None
    clamped: Optional[dict] = None


def band_limit(V, L, M, k: int, mode: str, area: float, band: int = 200, rel_width: float = 0.1,
               damping: str = "jackson", factor: str = "auto") -> Spectral:
    """k-band reconstruction of the coordinates ``V`` (n, 3) in the given mode (eq. 6);
    ``factor``: the fast mode's factorisation back-end."""
    t0 = time.perf_counter()
    if mode == "exact":
        h = H.manifold_harmonics(L, M, k, band=band)
        C = H.project(h.basis, M, V)
        Xk = H.reconstruct(h.basis, C)
        return Spectral(Xk, h.eigenvalues, C, time.perf_counter() - t0, {"bands": h.bands})
    if mode in ("fast", "fast_plain"):
        if mode == "fast":
            f = H.band_limit_shift_invert(L, M, V, k, area, rel_width=rel_width, damping=damping, factor=factor)
        else:
            f = H.band_limit_fast(L, M, V, k, area, rel_width=rel_width, damping=damping)
        info = {"cutoff": f.cutoff, "lambda_max": f.lambda_max, "degree": f.degree, "damping": damping}
        if f.factor:
            info["factor"] = f.factor
        return Spectral(f.X, np.zeros(0), f.coefficients, time.perf_counter() - t0, info)
    raise ValueError(f"mode must be 'exact', 'fast' or 'fast_plain', got {mode!r}")


def _untangle(Y: np.ndarray, V: np.ndarray, F: np.ndarray, region: np.ndarray, params: CompleteParams,
              base_clean: bool | None):
    if not params.untangle:
        return Y, None
    u = untangle(Y, V, F, region, base_clean=base_clean)
    return u.V, dict(u.stats(), max_revert=float(np.linalg.norm((1 - u.share)[:, None] * (Y - V), axis=1).max()))


def _clamp(Y: np.ndarray, region: np.ndarray, silhouette, params: CompleteParams, sdf):
    if silhouette is None or not params.silhouette_clamp:
        return Y, None
    mask, camera = silhouette
    c = clamp_to_silhouette(Y, region, mask, camera, margin=params.silhouette_margin, sdf=sdf)
    return c.V, c.stats()


def complete_variants(V: np.ndarray, F: np.ndarray, region: np.ndarray, params: CompleteParams,
                      holed: tuple[np.ndarray, np.ndarray] | None = None,
                      base_clean: bool | None = None,
                      mean_edge: float | None = None,
                      silhouette: tuple[np.ndarray, object] | None = None) -> tuple[dict[str, Variant], Spectral | None]:
    """Every requested variant from one interpolated mesh (no I/O).

    Parameters
    ----------
    V : (n, 3) float64, F : (m, 3) int64   closed interpolated mesh
    region : (n,) bool                      the set p
    holed : (V, F) of the front + back surfaces for ``poisson``; None takes the non-p vertices
        of the closed mesh with its normals
    base_clean : whether (V, F) has no self-intersecting face, when the caller knows (the
        stage counts them once for ``linear``); None lets the repair check it
    mean_edge : the mean edge length of (V, F) when the caller has it (None: computed here)
    silhouette : ((H, W) bool mask, Camera) of the person's outline, for
        ``params.silhouette_clamp`` (None: no clamp)
    """
    V, F = check_mesh(V, F)
    region = np.asarray(region, dtype=bool)
    bad = [v for v in params.variants if v not in VARIANTS]
    if bad or not params.variants:
        raise ValueError(f"variants must be a non-empty subset of {VARIANTS}, got {params.variants}")
    out: dict[str, Variant] = {}
    spec = None
    sdf = signed_distance(silhouette[0]) if silhouette is not None and params.silhouette_clamp \
        and {"ours", "direct"} & set(params.variants) else None
    if {"ours", "direct"} & set(params.variants):
        L, M = cotan_laplacian(V, F)
        spec = band_limit(V, L, M, params.k, params.mode, surface_area(V, F), params.band,
                          params.fast_rel_width, params.fast_damping, params.factor)
    for name in params.variants:
        t0 = time.perf_counter()
        if name == "linear":
            out[name] = Variant(V.copy(), F, region, np.zeros(0, np.int64), 0.0)
        elif name == "direct":
            Y = V.copy()
            Y[region] = spec.Xk[region]
            Y, clamped = _clamp(Y, region, silhouette, params, sdf)
            Y, info = _untangle(Y, V, F, region, params, base_clean)
            out[name] = Variant(Y, F, region, np.zeros(0, np.int64), time.perf_counter() - t0 + spec.seconds, info,
                                clamped)
        elif name == "ours":
            h = mean_edge_length(V, F) if mean_edge is None else float(mean_edge)
            thr = params.bulge_threshold * h if params.bulge_threshold > 0 else None
            r = complete_region(V, F, L, region, spec.Xk, thr, params.rows, params.bulge_fix, params.bulge_cap * h)
            Y, clamped = _clamp(r.V, region, silhouette, params, sdf)
            Y, info = _untangle(Y, V, F, region, params, base_clean)
            out[name] = Variant(Y, F, region, r.reset, time.perf_counter() - t0 + spec.seconds, info, clamped)
        elif name == "poisson":
            if holed is not None:
                P, N = oriented_points(*holed)
            else:
                P, N = V[~region], vertex_normals(V, F)[~region]
            res = screened_poisson(P, N, depth=params.poisson_depth, trim_quantile=params.poisson_trim,
                                   scale=params.poisson_scale)
            out[name] = Variant(res.V, res.F, None, np.zeros(0, np.int64), time.perf_counter() - t0)
    return out, spec


def _same_faces(var: Variant, mesh) -> bool:
    return len(var.V) == len(mesh.V) and (var.F is mesh.F or np.array_equal(var.F, mesh.F))


def _watertight(var: Variant, mesh) -> bool:
    """The input passed the test; a variant with its faces passes it too (the test reads only F)."""
    return True if _same_faces(var, mesh) else bool(is_watertight_manifold(var.F, len(var.V)))


def _surface(var: Variant, mesh, shared: dict, base_sel: int | None, params: CompleteParams) -> dict:
    """complete.json's surface report of one variant, counted once per mesh.

    Watertightness, components, Euler characteristic and genus read only F: those of the input
    for ``linear``, ``ours`` and ``direct``. Self-intersections: ``linear`` is the input; the
    repair's last check of ``ours`` / ``direct`` is the count of the mesh it returned (on the
    faces near what moved, which holds every intersection when the input has none,
    :mod:`.untangle`); anything else is checked here."""
    if not _same_faces(var, mesh):
        rep = surface_report(var.V, var.F, intersections=False)
        if params.self_intersections:
            rep["self_intersecting_faces"] = int(self_intersections(var.V, var.F).sum())
        return rep
    out = dict(shared)
    if not params.self_intersections:
        out["self_intersecting_faces"] = None
    elif var.region is not None and np.array_equal(var.V, mesh.V) and base_sel is not None:
        out["self_intersecting_faces"] = base_sel
    elif var.untangled is not None:
        out["self_intersecting_faces"] = int(var.untangled["self_intersecting_after"])
    else:
        # a clean input: only pairs with a moved face can intersect
        active = np.any(var.V != mesh.V, axis=1)[var.F].any(axis=1) if base_sel == 0 else None
        out["self_intersecting_faces"] = int(self_intersections(var.V, var.F, active).sum())
    return out


def _colors(var: Variant, ref_points: np.ndarray, spacing: float) -> np.ndarray:
    """Grey, with the completed region orange (for poisson: vertices far from every input point)."""
    if var.region is not None:
        done = var.region.copy()
    else:
        from scipy.spatial import cKDTree

        done = cKDTree(ref_points).query(var.V)[0] > 2.0 * spacing
    c = np.full((len(var.V), 3), 200, np.uint8)
    c[done] = (235, 140, 40)
    if len(var.reset):
        c[var.reset] = (200, 30, 30)
    return c


def _input_surface(path: Path, mesh) -> tuple[dict | None, int | None]:
    """(topology counts without ``self_intersecting_faces``, that count) of the interpolated mesh
    from ``interpolate.json`` when it reports them for a mesh of this size; (None, None) (or a
    None count) when it does not, and the caller counts them."""
    if not path.is_file():
        return None, None
    try:
        info = read_json(path)
        surf = info["surface"]
        if (int(info["vertices"]), int(info["faces"])) != (len(mesh.V), len(mesh.F)):
            return None, None
        shared = {"self_intersecting_faces": None, **{k: surf[k] for k in ("watertight", "components", "euler", "genus")}}
        n = surf.get("self_intersecting_faces")
        return shared, (int(n) if n is not None else None)
    except (InputError, OSError, ValueError, KeyError, TypeError):
        return None, None


def _silhouette(inputs: Inputs, camera_path: Path):
    """(mask, camera) of the person's outline for ``params.silhouette_clamp``: the union of the
    normals stage's ``mask_front.png`` and ``mask_back.png``; None when they or the camera are
    missing."""
    from pipeline.camera import Camera
    from pipeline.io import read_mask

    n = inputs.dirs.get("normals")
    if n is None or not camera_path.is_file():
        return None
    paths = [n / "mask_front.png", n / "mask_back.png"]
    if not all(p.is_file() for p in paths):
        return None
    cam = Camera.load(camera_path)
    mask = np.zeros((cam.height, cam.width), bool)
    for p in paths:
        m = read_mask(p)
        if m.shape != mask.shape:
            raise InputError(p, f"mask must be ({cam.height}, {cam.width}) like {camera_path}, got {m.shape}")
        mask |= m
    if not mask.any():
        raise InputError(paths[0], "the masks have no pixel set (expected the person's silhouette)")
    return mask, cam


def _carve_inputs(inputs: Inputs, camera_path: Path):
    """(camera, gaps near (k, H, W), gaps far, body first, body last) for ``params.carve``,
    heights of the orthographic camera frame; None when the sample has no body gap map or the
    camera is not orthographic."""
    from pipeline.camera import Camera
    from pipeline.io import read_exr, read_exr_channel

    n = inputs.dirs.get("normals")
    if n is None or not (n / "prior_gap.exr").is_file() or not camera_path.is_file():
        return None
    cam = Camera.load(camera_path)
    if cam.projection != "orthographic":
        return None
    g = read_exr(n / "prior_gap.exr")
    k = sorted(int(c[5:]) for c in g if c.startswith("near_") and c[5:].isdigit())
    if not k or any(f"far_{j}" not in g for j in k):
        raise InputError(n / "prior_gap.exr", f"expected channels near_k and far_k (the gaps in ray order), "
                                              f"got {sorted(g)}")
    near = np.stack([g[f"near_{j}"] for j in k]).astype(np.float64)
    far = np.stack([g[f"far_{j}"] for j in k]).astype(np.float64)
    first = read_exr_channel(n / "prior_front.exr", "Z").astype(np.float64)
    last = read_exr_channel(n / "prior_back.exr", "Z").astype(np.float64)
    return cam, near, far, first, last


# keep_off of the tries of carve_variant: the slab's distance from the mask's pixels it does not
# carve (the torn walls there); a wider one cuts less and leaves fewer slivers of wall to pierce
CARVE_TRIES = (0.012, 0.03)


def carve_variant(var: Variant, carve_in, params: CompleteParams) -> tuple[Variant, dict]:
    """The variant with the body's gaps carved out (:mod:`.carve`) and what the cut did; the
    carved vertices (new ones, of the cut) join the completed region.

    With ``params.carve_topology`` "keep" a cut that raises the genus, makes faces intersect or
    cuts a piece of the body off is tried again farther from the torn walls
    (:data:`CARVE_TRIES`), and the variant stays uncarved when every try does (the log says
    so); "any" takes the first cut."""
    from pipeline.camera import Camera
    from stages.common.render import Renderer

    from .carve import carve_mesh, carve_pixels, gap_slab, union

    t0 = time.perf_counter()
    cam, near, far, first, last = carve_in
    here = Camera(width=cam.width, height=cam.height, pixel_size=cam.pixel_size, center=cam.center)
    r = Renderer(var.V, var.F).render(here, smooth=False)
    zf, zb = r.depth_front.astype(np.float64), r.depth_back.astype(np.float64)
    genus_in = surface_report(var.V, var.F, intersections=False)["genus"]
    tries = []
    for keep_off in CARVE_TRIES if params.carve_topology == "keep" else CARVE_TRIES[:1]:
        slabs, pixels = [], 0
        for k in range(len(near)):               # every gap along the ray, each its own slab
            G, top, bottom = carve_pixels(r.mask, zf, zb, near[k], far[k], first, last, cam.pixel_size,
                                          margin=params.carve_margin, keep_off=keep_off)
            slabs.append(gap_slab(G, top, bottom, cam))
            pixels += int(G.sum())
        CV, CF = union(slabs)
        if len(CF) == 0:
            return var, {"carved": False, "pixels": pixels, "reason": "no gap to carve"}
        c = carve_mesh(var.V, var.F, CV, CF)
        near_cut = (c.source < 0)[c.F].any(axis=1)
        si = int(self_intersections(c.V, c.F, near_cut).sum()) if near_cut.any() else 0
        tries.append({"keep_off": keep_off, "genus": c.stats["genus"], "self_intersecting_faces": si,
                      "dropped_m3": c.stats["dropped_m3"]})
        whole = c.stats["dropped_m3"] <= 0.01 * c.stats["kept_m3"]       # nothing cut off
        if params.carve_topology == "any" or (c.stats["genus"] <= genus_in and si == 0 and whole):
            region = c.source < 0
            if var.region is not None:
                region |= np.where(c.source >= 0, var.region[np.maximum(c.source, 0)], False)
            out = replace(var, V=c.V, F=c.F, region=region, reset=np.zeros(0, np.int64),
                          seconds=var.seconds + time.perf_counter() - t0)
            return out, {"carved": True, "pixels": pixels, **c.stats, "keep_off": keep_off, "tries": tries,
                         "seconds": time.perf_counter() - t0}
    return var, {"carved": False, "tries": tries, "genus_before": genus_in, "seconds": time.perf_counter() - t0,
                 "reason": f"every cut raised the genus above {genus_in}, made faces intersect or cut a piece off"}


def _preload(params: CompleteParams) -> tuple[str, ...]:
    """Libraries the runner may import while earlier tasks run (the self-intersection check and
    the Poisson baseline; CHOLMOD for the fast filter)."""
    return ("pymeshlab", "cholespy") if params.mode == "fast" and params.factor != "superlu" else ("pymeshlab",)


@stage(name="complete", after=("normals", "stitch", "interpolate"), params=CompleteParams,
       outputs=("spectral.npz", "complete.json"),
       preload=_preload)
def run(inputs: Inputs, params: CompleteParams, out: Path) -> None:
    """Manifold-harmonic completion of the interpolated body, and its baselines."""
    path = inputs["interpolate"] / "interpolated.ply"
    mesh = read_ply(path)
    if "interpolated" not in mesh.vertex:
        raise InputError(path, f"expected a vertex property 'interpolated', got {sorted(mesh.vertex)}")
    region = np.asarray(mesh.vertex["interpolated"]) > 0
    if not region.any() or region.all():
        raise InputError(path, f"'interpolated' must flag some but not all vertices, got {int(region.sum())} of {len(region)}")
    try:
        check_mesh(mesh.V, mesh.F)
    except ValueError as exc:
        raise InputError(path, str(exc)) from None
    if not is_watertight_manifold(mesh.F, len(mesh.V)):
        raise InputError(path, "expected a closed, consistently oriented 2-manifold, got boundary or non-manifold edges")
    holed = None
    if "poisson" in params.variants:
        hp = inputs["stitch"] / "holed.ply"
        hm = read_ply(hp)
        if len(hm.F) == 0:
            raise InputError(hp, f"expected front + back triangles, got {len(hm.V)} vertices and no faces")
        holed = (hm.V, hm.F)
    edit = region
    if not params.edit_tears and "side" in mesh.vertex:
        edit = region & (np.asarray(mesh.vertex["side"]) != 3)
        if not edit.any():
            edit = region
    # the surface counts every variant needs: the topology of the shared faces once, the
    # self-intersections of the interpolated mesh once (linear's, and the repair's premise);
    # interpolate.json holds both for exactly this mesh (counted on the float32 coordinates
    # the PLY stores), so they are read, not recounted, when it has them
    shared, base_sel = _input_surface(inputs["interpolate"] / "interpolate.json", mesh)
    if shared is None:
        shared = surface_report(mesh.V, mesh.F, intersections=False)
    if base_sel is None and (params.self_intersections or (params.untangle and {"ours", "direct"} & set(params.variants))):
        base_sel = int(self_intersections(mesh.V, mesh.F).sum())
    spacing = mean_edge_length(mesh.V, mesh.F, closed=True)     # checked watertight above
    silhouette = _silhouette(inputs, inputs["interpolate"] / "camera.json") \
        if params.silhouette_clamp and {"ours", "direct"} & set(params.variants) else None
    variants, spec = complete_variants(mesh.V, mesh.F, edit, params, holed,
                                       base_clean=None if base_sel is None else base_sel == 0, mean_edge=spacing,
                                       silhouette=silhouette)
    carved = {}
    carve_in = _carve_inputs(inputs, inputs["interpolate"] / "camera.json") if params.carve else None
    if carve_in is not None:
        for name in ("ours", "linear", "direct"):
            if name in variants:
                try:
                    variants[name], carved[name] = carve_variant(variants[name], carve_in, params)
                except ValueError as exc:       # the mesh as completed stays; the log says why
                    carved[name] = {"carved": False, "error": str(exc)}
    log = {"k": params.k, "mode": params.mode, "rows": params.rows, "mean_edge": spacing,
           "edited": int(edit.sum()),
           "bulge_threshold_rel": params.bulge_threshold,
           "bulge_threshold": params.bulge_threshold * spacing if params.bulge_threshold > 0 else None,
           "vertices": int(len(mesh.V)), "interpolated": int(region.sum()), "variants": {}}
    if spec is not None:
        log["spectral_seconds"] = spec.seconds
        log["spectral"] = spec.info
        np.savez_compressed(out / "spectral.npz", k=params.k, mode=params.mode, eigenvalues=spec.eigenvalues,
                            coefficients=spec.coefficients, **{k: v for k, v in spec.info.items() if k != "damping"})
    else:
        np.savez_compressed(out / "spectral.npz", k=params.k, mode="none", eigenvalues=np.zeros(0),
                            coefficients=np.zeros((0, 3)))
    diag = float(np.linalg.norm(mesh.V.max(0) - mesh.V.min(0)))
    render = None
    if params.preview:
        from stages.common.preview import render_views as render
    for name, var in variants.items():
        d = out / name
        d.mkdir()
        # a carved variant has its own flags (the cut's vertices are completed ones)
        flags = var.region if var.region is not None and len(var.region) != len(region) else region
        vert = {"interpolated": flags.astype(np.uint8)} if var.region is not None else None
        write_ply(d / "complete.ply", var.V, var.F, vertex=vert, float64=True)
        entry = {"variant": name, "k": params.k if name in ("ours", "direct") else None,
                 "seconds": var.seconds, "vertices": int(len(var.V)), "faces": int(len(var.F)),
                 "watertight_manifold": _watertight(var, mesh), "surface": _surface(var, mesh, shared, base_sel, params),
                 "untangled": var.untangled}
        if name in ("ours", "direct") and params.silhouette_clamp:
            entry["silhouette"] = var.clamped if var.clamped is not None else \
                {"moved": 0, "reason": "no masks in the normals folder or no camera.json in interpolate's"}
        if name in carved:
            entry["carve"] = carved[name]
        if name == "ours" and len(var.V) == len(mesh.V):
            entry.update(threshold=log["bulge_threshold"], reset=int(len(var.reset)), reset_vertices=var.reset.tolist(),
                         max_anchor_move_rel=float(np.abs(var.V[~region] - mesh.V[~region]).max() / diag))
        log["variants"][name] = entry
        if render is not None:
            write_png(d / "preview.png", render(var.V, var.F, _colors(var, mesh.V[~region], spacing)))
    write_json(out / "complete.json", log)
