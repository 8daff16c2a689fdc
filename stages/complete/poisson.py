"""The screened-Poisson baseline (Kazhdan & Hoppe 2013) through pymeshlab.

The usual way to close a front + back reconstruction: an implicit surface fitted to the
oriented points of both surfaces. The paper (§3.3, Fig. 6c-d) argues it bulges and loses
detail; this module gives the comparison on identical inputs.

    front + back points, vertex normals  ->  octree of depth `depth`  ->  closed surface
    optional trim: drop faces whose vertices all have a sampling density below a quantile
    then only its largest connected piece is kept (the solver leaves small closed blobs where
    the indicator function ripples, e.g. in the gap between the legs: 2 pieces on p01_dress
    and p04_hips)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .laplacian import vertex_normals


@dataclass(frozen=True)
class PoissonResult:
    """Attributes: V (n, 3) float64, F (m, 3) int64, density (n,) float64 (octree sample density)."""

    V: np.ndarray
    F: np.ndarray
    density: np.ndarray


def oriented_points(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points and outward unit normals of the (open) front + back mesh.

    Normals come from the faces; their global sign is chosen so that they point away from the
    centroid on average (front and back of a stitched person face away from each other).
    Vertices with no face are dropped. Returns (P (r, 3), N (r, 3)).
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    N = vertex_normals(V, F)
    ok = np.linalg.norm(N, axis=1) > 0
    P, N = V[ok], N[ok]
    if np.mean(np.einsum("ij,ij->i", N, P - P.mean(axis=0))) < 0:
        N = -N
    return P, N


def screened_poisson(P: np.ndarray, N: np.ndarray, depth: int = 10, trim_quantile: float = 0.0,
                     point_weight: float = 4.0, scale: float = 1.5,
                     threads: int = 1, largest_only: bool = True) -> PoissonResult:
    """Screened Poisson surface of oriented points.

    Parameters
    ----------
    P : (r, 3) float64 points, N : (r, 3) float64 unit normals
    depth : octree depth (pymeshlab ``depth``)
    trim_quantile : in [0, 1); faces whose three vertices have density below this quantile of
        the vertex densities are removed (0 = keep the closed surface)
    point_weight : screening weight (pymeshlab ``pointweight``)
    scale : octree box / bounding box (pymeshlab ``scale``). With the side band missing the
        indicator leaks through the gap and at pymeshlab's default 1.1 the surface runs into
        the box and comes back open; 1.5 closes it (measured on the band-cut sphere)
    threads : worker threads of the reconstruction
    largest_only : keep only the connected piece with the most faces

    Returns
    -------
    PoissonResult
    """
    import pymeshlab

    P = np.asarray(P, dtype=np.float64)
    N = np.asarray(N, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or N.shape != P.shape:
        raise ValueError(f"P and N must both be (r, 3), got {P.shape} and {N.shape}")
    if len(P) < 10:
        raise ValueError(f"need at least 10 oriented points, got {len(P)}")
    if not 1 <= depth <= 14:
        raise ValueError(f"depth must be in [1, 14], got {depth}")
    if not 0.0 <= trim_quantile < 1.0:
        raise ValueError(f"trim_quantile must be in [0, 1), got {trim_quantile}")
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=P, v_normals_matrix=N))
    ms.generate_surface_reconstruction_screened_poisson(depth=int(depth), pointweight=float(point_weight),
                                                        scale=float(scale), threads=int(threads),
                                                        preclean=True)
    m = ms.current_mesh()
    V = np.asarray(m.vertex_matrix(), dtype=np.float64)
    F = np.asarray(m.face_matrix(), dtype=np.int64)
    try:
        dens = np.asarray(m.vertex_scalar_array(), dtype=np.float64)
    except Exception:  # no quality attribute
        dens = np.ones(len(V))
    if trim_quantile > 0:
        thr = np.quantile(dens, trim_quantile)
        F = F[~(dens[F] < thr).all(axis=1)]
    if largest_only and len(F):
        from stages.interpolate.quality import component_labels

        _, lab = component_labels(F, len(V))
        fl = lab[F[:, 0]]
        F = F[fl == np.bincount(fl).argmax()]
    used = np.zeros(len(V), bool)
    used[F.ravel()] = True
    remap = np.cumsum(used) - 1
    return PoissonResult(V[used], remap[F], dens[used])
