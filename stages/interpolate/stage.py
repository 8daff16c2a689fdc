"""The ``interpolate`` stage: holed.ply -> a closed 2-manifold with the new vertices flagged.

::

    stitch/holed.ply (+ camera.json) --holed_to_maps--> front/back on the pixel grid
        --close_holed--> interpolated.ply   vertex properties: interpolated (uchar, the set p of
                                            the paper), side (0 front, 1 back, 2 strip, 3 tear),
                                            pix_v, pix_u (-1 for tear points)
                         interpolate.json   rows inserted, boundary loops, vertex counts, and
                                            "surface": self-intersecting faces (pymeshlab),
                                            watertight, components, genus
                         interpolated.png   front / side / back, interpolated vertices in red

See :mod:`stages.interpolate.bridge` for how front and back are paired (paper §3.3, Fig. 6a).
"""
from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.camera import Camera
from pipeline.errors import InputError
from pipeline.io import read_ply, write_json, write_ply, write_png
from pipeline.stage import Inputs, stage

from .bridge import close_holed
from .quality import surface_report


@dataclass(frozen=True)
class HoledMaps:
    """The two surfaces of a holed.ply on the pixel grid (input of :func:`close_holed`).

    Attributes
    ----------
    height_front, height_back : (H, W) float64   camera-frame z, NaN where a side has no vertex
    faces_front, faces_back : (m, 3) int64       triangles as flat pixel indices
    """

    height_front: np.ndarray
    height_back: np.ndarray
    faces_front: np.ndarray
    faces_back: np.ndarray


def holed_to_maps(V: np.ndarray, F: np.ndarray, side: np.ndarray, pix_v: np.ndarray, pix_u: np.ndarray,
                  shape: tuple[int, int]) -> HoledMaps:
    """Put the vertices of a holed mesh back on their pixels.

    Parameters
    ----------
    V : (n, 3) float      camera frame
    F : (m, 3) int
    side : (n,) int       0 front, 1 back
    pix_v, pix_u : (n,) int
    shape : (H, W)

    Raises
    ------
    ValueError
        When a pixel is outside the grid, a pixel has two vertices on one side, or a triangle
        mixes the two sides.
    """
    H, W = shape
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    side = np.asarray(side).astype(np.int64)
    pv, pu = np.asarray(pix_v, np.int64), np.asarray(pix_u, np.int64)
    n = len(V)
    if side.shape != (n,) or pv.shape != (n,) or pu.shape != (n,):
        raise ValueError(f"side, pix_v and pix_u must be ({n},), got {side.shape}, {pv.shape}, {pu.shape}")
    if n and (pv.min() < 0 or pv.max() >= H or pu.min() < 0 or pu.max() >= W):
        raise ValueError(f"pixels must lie in the {H} x {W} grid, got v in {pv.min()}..{pv.max()}, "
                         f"u in {pu.min()}..{pu.max()}")
    if not np.isin(side, (0, 1)).all():
        raise ValueError(f"side must be 0 (front) or 1 (back), got values {np.unique(side).tolist()}")
    pix = pv * W + pu
    maps = []
    for s in (0, 1):
        sel = side == s
        if len(np.unique(pix[sel])) != sel.sum():
            raise ValueError(f"a pixel has two vertices on the {'front' if s == 0 else 'back'} surface")
        h = np.full(H * W, np.nan)
        h[pix[sel]] = V[sel, 2]
        maps.append(h.reshape(H, W))
    fs = side[F]
    mixed = ~(np.all(fs == 0, axis=1) | np.all(fs == 1, axis=1))
    if mixed.any():
        raise ValueError(f"{int(mixed.sum())} triangles join a front and a back vertex; expected two separate surfaces")
    return HoledMaps(maps[0], maps[1], pix[F[fs[:, 0] == 0]], pix[F[fs[:, 0] == 1]])


@dataclass(frozen=True)
class InterpolateParams:
    """The ``interpolate:`` section of params.yaml.

    ratio : strip points per edge length of each column's own front-back gap
        (n_c = ceil(ratio gap_c / h) - 1, at least 1; :mod:`stages.interpolate.strip`); 1 spaces
        them about one edge length apart. The paper, and this stage before, used one count for
        every column from the widest gap (ratio 0.5, capped at 32): the cap bound on 7 of the 8
        bundled people and 30-45 % of the closed mesh was strip.
    max_rows : safety cap on the points of one column (``rows_capped`` in interpolate.json).
    tear : cut edges longer than this many edge lengths get interpolated points.
    min_faces : silhouette pieces with fewer grid triangles are dropped.
    min_gap : floor under the front-back gap at every pixel, in edge lengths (a smooth floor,
        :func:`stages.interpolate.bridge.soft_thickness`): front and back never touch.
    rim : outward bulge of the strip towards the silhouette rim, in pixels per unit of
        max(|n_x|, |n_y|) of the contour normal (0.5 = the middle of where the rim can be; kept
        just below so that two contours one background pixel apart cannot meet); 0 = straight.
    pinch_shift : pinch copies of a pixel move this fraction of the way to their fan's centroid.
    tent : a torn triangle's fan apex leaves its plane by this many edge lengths, outwards. Where
        the closed mesh then has self-intersecting faces, the stage closes it again with the
        tents of ``TENT_RETRIES`` (0.1, then 0) and keeps the first clean result (all tries in
        interpolate.json's ``tent_tried``).
    fill_holes : holes of the silhouette mask with at most this many pixels (a pixel missing
        on both maps) are filled; each would be a handle of its own. 4 keeps every hole a limb
        can leave (the smallest arm-body gap of the bundled people is 19 pixels at 512^2).
    cut_handles : a hole of the silhouette closed only through torn triangles (a hand in front
        of the hip, a forearm across the torso) is cut open along the shortest chain of them
        (:mod:`stages.interpolate.handles`): the scans are not joined there. Without it
        p02 / p03 / p04 came out at genus 1 / 2 / 1 (the scans: 0).
    self_intersections : count self-intersecting faces (pymeshlab) into interpolate.json.
    preview : write ``interpolated.png``.
    """

    ratio: float = 1.0
    max_rows: int = 256
    tear: float = 2.0
    min_faces: int = 20
    min_gap: float = 0.05
    rim: float = 0.45
    pinch_shift: float = 0.2
    tent: float = 0.2
    fill_holes: int = 4
    cut_handles: bool = True
    self_intersections: bool = True
    preview: bool = True


# Smaller tents tried, in order, when the closed mesh has self-intersecting faces: a torn
# triangle's fan next to a depth jump can fold through its neighbours at the default height
# (photo-alone runs at 8d77edb: 7 faces on p03_across, 14 and 19 on p05_walk_skirt at 0.2 edge
# lengths; 0 on all three at 0.1 and at 0; 3957-4753 at 0.4).
TENT_RETRIES = (0.1, 0.0)


def first_clean(close, tents):
    """Close with each tent in turn until a result has no self-intersecting face.

    Parameters
    ----------
    close : callable tent -> (closed, surface report with "self_intersecting_faces")
    tents : sequence of float, the first the configured one

    Returns
    -------
    ((closed, report) of the first clean try, or of the try with the fewest such faces (the first
    on ties), [{"tent", "self_intersecting_faces"} of every try]).
    """
    best, tried = None, []
    for tent in tents:
        res = close(tent)
        n = res[1]["self_intersecting_faces"]
        tried.append({"tent": tent, "self_intersecting_faces": n})
        if best is None or (n is not None and n < best[1]["self_intersecting_faces"]):
            best = res
        if not n:
            break
    return best, tried


def _preload(params: InterpolateParams) -> tuple[str, ...]:
    """Libraries the runner may import while earlier tasks run (the hole filling's image filters, its k-d trees and the self-intersection check)."""
    return ("scipy.ndimage", "scipy.spatial", "pymeshlab")


@stage(name="interpolate", after=("stitch",), params=InterpolateParams,
       outputs=("interpolated.ply", "interpolate.json", "camera.json"),
       preload=_preload)
def run(inputs: Inputs, params: InterpolateParams, out: Path) -> None:
    """Close the side gap of ``holed.ply`` with regular strips of interpolated vertices."""
    d = inputs["stitch"]
    path = d / "holed.ply"
    camera = Camera.load(d / "camera.json")
    holed = read_ply(path)
    need = [k for k in ("side", "pix_v", "pix_u") if k not in holed.vertex]
    if need:
        raise InputError(path, f"expected vertex properties side, pix_v, pix_u (as stitch writes), "
                               f"missing {need}; have {sorted(holed.vertex)}")
    try:
        maps = holed_to_maps(holed.V, holed.F, holed.vertex["side"], holed.vertex["pix_v"], holed.vertex["pix_u"],
                             (camera.height, camera.width))

        def close(tent):
            c = close_holed(maps.height_front, maps.height_back, maps.faces_front, maps.faces_back, camera,
                            ratio=params.ratio, max_rows=params.max_rows, tear=params.tear,
                            min_faces=params.min_faces, min_gap=params.min_gap, rim=params.rim,
                            pinch_shift=params.pinch_shift, tent=tent,
                            fill_holes=params.fill_holes, cut_handles=params.cut_handles)
            # counted on the float32 positions the file will hold
            return c, surface_report(c.V.astype(np.float32), c.F, params.self_intersections)

        tents = (params.tent,) + tuple(t for t in TENT_RETRIES if t != params.tent) if params.self_intersections \
            else (params.tent,)
        (closed, surface), tried = first_clean(close, tents)
    except ValueError as exc:
        raise InputError(path, f"cannot close the holed body: {exc}") from None
    W = camera.width
    pv = np.where(closed.pix >= 0, closed.pix // W, -1).astype(np.int32)
    pu = np.where(closed.pix >= 0, closed.pix % W, -1).astype(np.int32)
    write_ply(out / "interpolated.ply", closed.V, closed.F,
              vertex={"interpolated": closed.interpolated.astype(np.uint8), "side": closed.side,
                      "pix_v": pv, "pix_u": pu})
    shutil.copyfile(d / "camera.json", out / "camera.json")
    write_json(out / "interpolate.json", {**closed.stats, "holed_vertices": int(len(holed.V)),
                                          "interpolated_vertices": int(closed.interpolated.sum()),
                                          "surface": surface, "tent_tried": tried,
                                          "params": vars(params)})
    if params.preview:
        from stages.common.preview import render_views

        cols = np.where(closed.interpolated[:, None], [[220, 60, 50]], [[200, 200, 200]]).astype(np.uint8)
        write_png(out / "interpolated.png", render_views(closed.V, closed.F, cols))
