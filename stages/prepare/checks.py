"""Plausibility checks of a sample's inputs: pure kernels, no I/O (the stage names the files).

Body size::

    scan V (n, 3) * scale --> extent along the 'up' axis = height in metres
    0.3 m <= height <= 3 m, else the units are wrong (a scan in millimetres is ~1700 "m" tall)

Ground truth: a closed surface is what P2S / Chamfer assume (DESIGN §4, §6). :func:`mesh_stats`
merges coincident vertices (the seams of an OBJ with texture coordinates) and counts the edges
that do not have exactly two faces, and the connected components.

Normal maps (DESIGN §2, ICON / ECON form), on the sample's pixel grid::

      front map: nearest surface, n_z > 0          back map: farthest surface, n_z < 0
         +y                                            (same camera frame, same grid)
          |
          +-- +x     z towards the viewer

An 8-bit PNG stores (n + 1) / 2: quantisation leaves |n| off 1 by up to ~1 %, and the
anti-aliased silhouette of a renderer blends n with the background, so rim pixels range
|n| 0.1-1.7. :func:`clean_normal_map` renormalises every pixel with |n| >= 0.5 and treats the
rim pixels, those that are blends rather than normals:

    partly covered   0 < alpha < full: the file says the pixel is c n + (1 - c) background
                     (c = alpha / full), its direction biased towards the background's whatever
                     |n| is. When the pixels just outside the alpha share one colour (the
                     background the renderer blended with) the blend is undone; otherwise, or
                     when the result is no unit vector, the pixel is filled from its nearest
                     good fully covered pixel
    near the edge    within ``RIM_PX`` of the mask's edge and |n| < 0.5 or alpha 0: filled

On a person rendered at 4x and averaged (ICON's rim), the median error of the rim pixels
against the mean normal of their covered area is 0.3 degrees unblended, 19 filled, 26 kept
as blended with black (tests/test_dropins.py). Further inside a fully covered pixel may still
have |n| < 0.5 where it straddles a fold (its averaged normals nearly cancel: 8-13 pixels on
each bundled person rendered at 4x and averaged to 512 x 512); down to |n| = 0.1 it keeps a
direction and is renormalised, as long as such pixels stay rare (1 % of the mask). A pixel that
cannot be a normal (|n| < 0.1, alpha 0) further inside is an error that gives the count and
the first one. An EXR holds n itself, so it must be unit length within ``UNIT_TOL`` wherever
it is not zero.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

MIN_HEIGHT_M, MAX_HEIGHT_M = 0.3, 3.0
UNIT_TOL = 1e-2      # EXR: |n| within 1 +- UNIT_TOL
MIN_NORM = 0.5       # below this a decoded vector is no normal (a blend with the background)
MIN_DIRECTION = 0.1  # ... except inside, across a fold, down to this: 8-bit rounding (+-1/255 a channel)
                     # moves such a vector by <= 4 degrees; below it there is no direction (grey 128 is ~0)
MAX_FOLD_SHARE = 0.01  # folds are rare: 8-13 pixels of ~60k on each bundled person at 512 x 512 (0.02 %)
RIM_PX = 2.0         # anti-aliasing reaches this far (pixels) into the mask
BG_RING_PX = 2       # the background is read this far (pixels) outside the alpha
BG_TOL = 3 / 127.5   # ... and must be one colour within 3 of 255 levels (8-bit rounding is 1)
UNBLEND_TOL = 0.1    # an unblended rim pixel is a normal when |n| is this close to 1 (ICON's are ~3 % short;
                     # a wrong background or a tiny coverage lands far off)
UNBLEND_MIN_SHARE = 0.5  # ... and so must most rim pixels be, else the background is another (measured on a
                         # person: 80-90 % with the right one, the rest 8-bit noise at low cover; 15 % with a wrong one)
_UNITS = ((1e-3, "millimetres"), (1e-2, "centimetres"), (0.0254, "inches"), (1.0, "metres"))


class NormalMapError(ValueError):
    """A normal map that breaks the convention; the stage adds the file's name."""


# --------------------------------------------------------------------------- meshes
def mesh_height(V: np.ndarray, up: str) -> float:
    """Extent of ``V`` (n, 3) float along the axis ``up`` (``"x"``, ``"y"`` or ``"z"``)."""
    if up not in ("x", "y", "z"):
        raise ValueError(f"up must be x, y or z, got {up!r}")
    c = np.asarray(V, np.float64)[:, "xyz".index(up)]
    return float(c.max() - c.min()) if len(c) else 0.0


def suggest_scale(height_raw: float) -> tuple[float, str] | None:
    """The unit (scale to metres, its name) that makes ``height_raw`` a person's 0.3-3 m, the
    one nearest 1.7 m when several do, or None."""
    fits = [(s, n) for s, n in _UNITS if MIN_HEIGHT_M <= height_raw * s <= MAX_HEIGHT_M]
    if not fits or not np.isfinite(height_raw) or height_raw <= 0:
        return None
    return min(fits, key=lambda sn: abs(np.log(height_raw * sn[0] / 1.7)))


@dataclass(frozen=True)
class MeshStats:
    """Topology of a mesh after merging coincident vertices.

    Attributes
    ----------
    watertight : bool
        Every edge has exactly two faces (a closed surface, no boundary, no fin).
    components : int
        Connected pieces (through shared vertices).
    boundary_edges : int
        Edges with one face (the rims of holes).
    nonmanifold_edges : int
        Edges with three or more faces.
    """

    watertight: bool
    components: int
    boundary_edges: int
    nonmanifold_edges: int


def mesh_stats(V: np.ndarray, F: np.ndarray) -> MeshStats:
    """Watertightness and components of a triangle mesh.

    Parameters
    ----------
    V : (n, 3) float
    F : (m, 3) int, indices into V

    Returns
    -------
    MeshStats. Coincident vertices are merged first; faces that collapse are ignored.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise ValueError(f"mesh_stats needs V (n, 3) and F (m, 3), got {V.shape} and {F.shape}")
    _, inv = np.unique(V, axis=0, return_inverse=True)
    Fm = inv.reshape(-1)[F]
    Fm = Fm[(Fm[:, 0] != Fm[:, 1]) & (Fm[:, 1] != Fm[:, 2]) & (Fm[:, 2] != Fm[:, 0])]
    if len(Fm) == 0:
        return MeshStats(False, 0, 0, 0)
    E = np.sort(Fm[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(E, axis=0, return_counts=True)
    used, local = np.unique(Fm, return_inverse=True)
    local = local.reshape(-1, 3)
    rows = np.concatenate([local[:, 0], local[:, 1]])
    cols = np.concatenate([local[:, 1], local[:, 2]])
    g = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(used), len(used)))
    ncomp = int(connected_components(g, directed=False)[0])
    boundary, fins = int((counts == 1).sum()), int((counts > 2).sum())
    return MeshStats(boundary == 0 and fins == 0, ncomp, boundary, fins)


# --------------------------------------------------------------------------- normal maps
@dataclass(frozen=True)
class CleanMap:
    """A normal map made to the convention.

    Attributes
    ----------
    normals : (H, W, 3) float32
        Unit inside the mask, zeros outside.
    renormalised : int
        Pixels whose |n| was off 1 by more than ``UNIT_TOL`` (PNG only).
    unblended : int
        Partly covered rim pixels whose blend with the file's background was undone.
    filled : int
        Rim pixels left without a normal (a blend that could not be undone, or no normal near
        the edge), filled from their nearest good pixel.
    folds : int
        Fully covered inner pixels with ``MIN_DIRECTION`` <= |n| < ``MIN_NORM`` (PNG): pixels
        across a fold, whose averaged normals nearly cancel; renormalised (counted in
        ``renormalised`` too).
    """

    normals: np.ndarray
    renormalised: int
    filled: int
    unblended: int = 0
    folds: int = 0


def background_of(n: np.ndarray, has_data: np.ndarray) -> np.ndarray | None:
    """The decoded colour (3,) of the pixels just outside ``has_data`` when they all share it
    (within ``BG_TOL``): the background a renderer blended the rim with; None otherwise.

    Parameters
    ----------
    n : (H, W, 3) float, the decoded map ((rgb * 2 - 1), background pixels included)
    has_data : (H, W) bool, alpha > 0
    """
    from scipy.ndimage import binary_dilation

    has_data = np.asarray(has_data, bool)
    ring = binary_dilation(has_data, iterations=BG_RING_PX) & ~has_data
    if ring.sum() < 8:
        return None
    vals = np.asarray(n, np.float64)[ring]
    if not np.isfinite(vals).all():
        return None
    bg = np.median(vals, axis=0)
    return bg if np.abs(vals - bg).max() <= BG_TOL else None


def unblend(n: np.ndarray, coverage: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Undo ``blend = c n + (1 - c) background`` (decoded units, so it holds for the stored
    (n + 1) / 2 as well): (H, W, 3) -> (H, W, 3), NaN where the coverage c is 0."""
    c = np.asarray(coverage, np.float64)[..., None]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(c > 0, (np.asarray(n, np.float64) - (1.0 - c) * np.asarray(background)) / c, np.nan)


def clean_normal_map(n: np.ndarray, has_data: np.ndarray | None, mask: np.ndarray,
                     encoding: Literal["png", "exr"], coverage: np.ndarray | None = None) -> CleanMap:
    """Validate and normalise a decoded normal map inside the sample's mask.

    Parameters
    ----------
    n : (H, W, 3) float
        The decoded map (for a PNG already (rgb * 2 - 1)), the pixels outside included.
    has_data : (H, W) bool or None
        Where the file says it holds a normal (a PNG's alpha > 0); None: everywhere.
    mask : (H, W) bool
        The sample's silhouette; the map is read inside it only.
    encoding : "png" or "exr"
        PNG maps are renormalised; EXR maps must be unit (see the module docstring).
    coverage : (H, W) float in [0, 1] or None
        A PNG's alpha / full scale. Partly covered pixels (0 < c < 1) are blends: unblended with
        the background of the file (:func:`background_of`) when it has one and the result is a
        normal (|n| within ``UNBLEND_TOL`` of 1, and so for at least ``UNBLEND_MIN_SHARE`` of
        them, else that background is not theirs), else filled from the nearest good fully
        covered pixel; read like the rest when no pixel is fully covered.

    Returns
    -------
    CleanMap

    Raises
    ------
    NormalMapError
        NaN / inf inside the mask; an EXR pixel off unit length; a fully covered pixel that
        cannot be a normal (|n| < 0.5 for an EXR, < 0.1 for a PNG, or alpha 0) more than
        ``RIM_PX`` inside the mask's edge; more than ``MAX_FOLD_SHARE`` of the mask in folds;
        no good pixel.
    """
    from scipy.ndimage import distance_transform_edt

    n = np.asarray(n, np.float64)
    mask = np.asarray(mask, bool)
    if n.ndim != 3 or n.shape[2] != 3 or mask.shape != n.shape[:2]:
        raise ValueError(f"clean_normal_map needs n (H, W, 3) and mask (H, W), got {n.shape} and {mask.shape}")
    if encoding not in ("png", "exr"):
        raise ValueError(f"encoding must be 'png' or 'exr', got {encoding!r}")
    finite = np.isfinite(n).all(axis=2)
    bad = mask & ~finite
    if bad.any():
        raise NormalMapError(f"normal map has {int(bad.sum())} NaN/inf pixels inside the mask; expected none")
    n = np.where(finite[..., None], n, 0.0)
    length = np.linalg.norm(n, axis=2)
    data = mask if has_data is None else mask & np.asarray(has_data, bool)
    good = data & (length >= MIN_NORM)
    soft = np.zeros_like(mask)
    unblended = 0
    if coverage is not None:
        c = np.asarray(coverage, np.float64)
        if c.shape != mask.shape:
            raise ValueError(f"coverage must be (H, W) like the mask, got {c.shape} and {mask.shape}")
        partial = (c > 0) & (c < 1)
        if (good & ~partial).any():
            soft = mask & partial
            good &= ~soft
            bg = background_of(n, c > 0)
            if bg is not None and soft.any():
                un = unblend(n, c, bg)
                ul = np.linalg.norm(np.where(np.isfinite(un), un, 0.0), axis=2)
                ok = soft & (np.abs(ul - 1.0) <= UNBLEND_TOL)
                if ok.sum() < UNBLEND_MIN_SHARE * soft.sum():
                    ok[:] = False  # most blends do not undo to normals: not the background they were made with
                n[ok], length[ok] = un[ok], ul[ok]
                good |= ok
                unblended = int(ok.sum())
    renorm = 0
    if encoding == "exr":
        off = good & (np.abs(length - 1.0) > UNIT_TOL)
        if off.any():
            inside = n[good]
            hint = ("; the values lie in [0, 1], as if (n + 1) / 2 were stored: an EXR holds n itself"
                    if inside.min() >= 0.0 and inside.max() <= 1.0 else "")
            raise NormalMapError(f"normals must be unit length within {UNIT_TOL} inside the mask; {int(off.sum())} "
                                 f"of {int(good.sum())} pixels are not (|n| from {length[good].min():.3g} to "
                                 f"{length[good].max():.3g}){hint}")
    else:
        renorm = int((good & (np.abs(length - 1.0) > UNIT_TOL)).sum())
    missing = mask & ~good
    depth = distance_transform_edt(np.pad(mask, 1))[1:-1, 1:-1]  # 1 on the outermost pixels, frame included
    deep = missing & ~soft & (depth > RIM_PX)
    folds = np.zeros_like(mask)
    floor = MIN_NORM
    if encoding == "png":
        folds = deep & data & (length >= MIN_DIRECTION)
        if folds.sum() > MAX_FOLD_SHARE * mask.sum():
            v, u = np.argwhere(folds)[0]
            raise NormalMapError(f"{int(folds.sum())} of {int(mask.sum())} pixels inside the mask have "
                                 f"{MIN_DIRECTION:g} <= |n| < {MIN_NORM} (first at row {v}, column {u}); expected "
                                 f"at most {MAX_FOLD_SHARE:.0%} (the folds of the surface, where a pixel averages "
                                 f"normals facing apart): is the map (n + 1) / 2 throughout?")
        deep &= ~folds
        good |= folds
        missing &= ~folds
        renorm += int(folds.sum())
        floor = MIN_DIRECTION
    if not good.any():
        raise NormalMapError(f"no pixel inside the mask holds a normal (|n| >= {MIN_NORM}"
                             + ("" if has_data is None else " and alpha > 0") + f"); got {int(mask.sum())} mask pixels")
    if deep.any():
        v, u = np.argwhere(deep)[0]
        why = (f"|n| < {floor:g}" if has_data is None else f"|n| < {floor:g} or alpha 0")
        raise NormalMapError(f"{int(deep.sum())} pixels more than {RIM_PX:g} px inside the mask hold no normal "
                             f"({why}), first at row {v}, column {u}; expected a normal at every mask pixel "
                             f"(only the anti-aliased rim may lack one)")
    out = np.zeros(n.shape, np.float32)
    out[good] = n[good] / length[good][:, None]
    if missing.any():
        _, (iv, iu) = distance_transform_edt(~good, return_indices=True)
        out[missing] = out[iv[missing], iu[missing]]
    return CleanMap(out, renorm, int(missing.sum()), unblended, int(folds.sum()))


def mean_nz(n: np.ndarray, mask: np.ndarray) -> float:
    """Mean n_z of ``n`` (H, W, 3) inside ``mask`` (H, W) bool: > 0 faces the viewer."""
    return float(np.asarray(n, np.float64)[np.asarray(mask, bool), 2].mean())


def facing_problem(z_front: float | None, z_back: float | None) -> Literal["swapped", "front", "back"] | None:
    """Which map breaks the front / back convention, from their mean n_z (None: map absent).

    ``"swapped"`` when the front faces away and the back faces the viewer, ``"front"`` or
    ``"back"`` when only that map is wrong, None when both follow DESIGN §2.
    """
    front_bad = z_front is not None and not z_front > 0
    back_bad = z_back is not None and not z_back < 0
    if front_bad and back_bad:
        return "swapped"
    return "front" if front_bad else "back" if back_bad else None
