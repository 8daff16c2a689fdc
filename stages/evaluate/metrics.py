"""Evaluation kernels: the CAPE protocol of ICON / ECON (DESIGN §4).

* **Samples** -- ``n`` points drawn area-uniformly on a mesh with a fixed seed.
* **P2S** -- mean distance from the ground-truth samples to the *reconstructed surface*
  (exact point-to-triangle distance, not to its vertices).
* **Chamfer** -- ``0.5 * (P2S + mean distance from reconstructed samples to the ground-truth
  surface)``.
* **Normal** -- normal images of both meshes (512 x 512, orthographic, front / right / back /
  left, ``(n + 1) / 2`` with a black background), the per-pixel squared L2 difference summed
  over the 3 channels and averaged over every pixel of the 4 views::

      E_normal = 1 / (4 H W) * sum_views sum_pixels || I_rec(v, u) - I_gt(v, u) ||^2

The paper (Table 1) reports Chamfer and P2S in cm; the kernels here work in the units of their
inputs (metres in this project) and the stage multiplies by 100.

The distances are those of :mod:`stages.evaluate.distance`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from pipeline.camera import Camera

from stages.common.meshcheck import check_mesh, check_points

from .distance import (ClosestPoints, TriangleBVH, _dot, _radius,  # noqa: F401
                       closest_point_on_triangle_reference, closest_points_on_triangles, point_mesh_distance, ring_distance,
                       point_mesh_distance_reference, split_long_triangles)

VIEW_NAMES = ("front", "right", "back", "left")


# --------------------------------------------------------------------------- sampling
def sample_surface(V: np.ndarray, F: np.ndarray, n: int, seed: int | np.random.Generator = 0
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Draw ``n`` points uniformly by area on a triangle mesh.

    A face is picked with probability proportional to its area, then a point uniformly inside
    it: ``P = (1 - sqrt(r1)) A + sqrt(r1) (1 - r2) B + sqrt(r1) r2 C`` (Osada et al. 2002, eq. 1).

    Parameters
    ----------
    V : (nv, 3) float64
    F : (m, 3) int64
    n : int
        Number of samples (the protocol uses 1000).
    seed : int or numpy Generator
        The seed (reported with the metrics), or a Generator to continue a stream.

    Returns
    -------
    points : (n, 3) float64
    faces : (n,) int64, the face each point lies on
    """
    V, F = check_mesh(V, F)
    if int(n) < 1:
        raise ValueError(f"n must be a positive number of samples, got {n}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(int(seed))
    A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(B - A, C - A), axis=1)
    total = area.sum()
    if not total > 0:
        raise ValueError("mesh has zero surface area")
    cdf = np.cumsum(area) / total
    faces = np.minimum(np.searchsorted(cdf, rng.random(int(n)), side="right"), len(F) - 1)
    r1 = np.sqrt(rng.random(int(n)))[:, None]
    r2 = rng.random(int(n))[:, None]
    P = (1.0 - r1) * A[faces] + r1 * (1.0 - r2) * B[faces] + r1 * r2 * C[faces]
    return P, faces.astype(np.int64)


# --------------------------------------------------------------------------- Chamfer / P2S
@dataclass(frozen=True)
class SurfaceDistances:
    """Chamfer and P2S of a reconstruction against the ground truth (units of the inputs).

    Attributes
    ----------
    p2s : float       mean distance, ground-truth samples -> reconstructed surface
    s2p : float       mean distance, reconstructed samples -> ground-truth surface
    chamfer : float   0.5 * (p2s + s2p)
    n_samples : int
    seed : int
    """

    p2s: float
    s2p: float
    chamfer: float
    n_samples: int
    seed: int


def surface_distances(V_gt: np.ndarray, F_gt: np.ndarray, V_rec: np.ndarray, F_rec: np.ndarray,
                      n_samples: int = 1000, seed: int = 0, bvh_gt=None) -> SurfaceDistances:
    """Chamfer and P2S of DESIGN §4 (as ICON / ECON compute them for CAPE).

    One generator seeded with ``seed`` draws the ground-truth samples first, then the
    reconstruction's, so the numbers are reproducible from (seed, n_samples).

    Parameters
    ----------
    V_gt, F_gt : (n, 3) float64, (m, 3) int64   the scan
    V_rec, F_rec : (n', 3) float64, (m', 3) int64   the reconstruction, in the scan's frame
    n_samples : int
    seed : int
    bvh_gt : TriangleBVH or None   the scan's search structure, built once for several
                                   reconstructions (:class:`~stages.evaluate.distance.TriangleBVH`)

    Returns
    -------
    SurfaceDistances
    """
    V_gt, F_gt = check_mesh(V_gt, F_gt, "ground-truth mesh")
    V_rec, F_rec = check_mesh(V_rec, F_rec, "reconstructed mesh")
    rng = np.random.default_rng(int(seed))
    S_gt, _ = sample_surface(V_gt, F_gt, n_samples, rng)
    S_rec, _ = sample_surface(V_rec, F_rec, n_samples, rng)
    p2s = float(point_mesh_distance(S_gt, V_rec, F_rec).distance.mean())
    s2p = float(point_mesh_distance(S_rec, V_gt, F_gt, bvh=bvh_gt).distance.mean())
    return SurfaceDistances(p2s=p2s, s2p=s2p, chamfer=0.5 * (p2s + s2p), n_samples=int(n_samples), seed=int(seed))


def vertex_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(n,) float64: a third of the area of every face at each vertex (barycentric cells; they sum
    to the surface's area)."""
    V, F = check_mesh(V, F)
    A = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    return np.bincount(F.ravel(), weights=np.repeat(A / 3.0, 3), minlength=len(V))


@dataclass(frozen=True)
class DenseDistances:
    """Chamfer and P2S integrated over every vertex instead of 1000 samples (units of the inputs).

    Each direction is the mean of the exact distances of a mesh's vertices to the other surface,
    weighted by the vertices' barycentric areas: the surface integral that the protocol's 1000
    samples estimate, without their sampling noise (on a person ``ours`` and ``linear`` differ by
    less than that noise). Not part of the protocol; reported beside it.

    Attributes
    ----------
    p2s : float       ground-truth vertices -> reconstructed surface
    s2p : float       reconstructed vertices -> ground-truth surface
    chamfer : float   0.5 * (p2s + s2p)
    """

    p2s: float
    s2p: float
    chamfer: float


def dense_distances(V_gt: np.ndarray, F_gt: np.ndarray, d_gt: np.ndarray, V_rec: np.ndarray, F_rec: np.ndarray,
                    d_rec: np.ndarray) -> DenseDistances:
    """Area-weighted means of per-vertex distances (:class:`DenseDistances`).

    Parameters
    ----------
    V_gt, F_gt : the scan;  d_gt : (n_gt,) float, each scan vertex's distance to the reconstruction
    V_rec, F_rec : the reconstruction;  d_rec : (n_rec,) float, each of its vertices' distance to the scan
    """
    d_gt, d_rec = np.asarray(d_gt, np.float64), np.asarray(d_rec, np.float64)
    if d_gt.shape != (len(V_gt),) or d_rec.shape != (len(V_rec),):
        raise ValueError(f"distances must be ({len(V_gt)},) and ({len(V_rec)},), got {d_gt.shape} and {d_rec.shape}")
    a_gt, a_rec = vertex_areas(V_gt, F_gt), vertex_areas(V_rec, F_rec)
    if not (a_gt.sum() > 0 and a_rec.sum() > 0):
        raise ValueError("both meshes need a positive surface area")
    p2s = float(np.dot(a_gt, d_gt) / a_gt.sum())
    s2p = float(np.dot(a_rec, d_rec) / a_rec.sum())
    return DenseDistances(p2s=p2s, s2p=s2p, chamfer=0.5 * (p2s + s2p))


# --------------------------------------------------------------------------- normal images
def view_cameras(bounds_min: np.ndarray, bounds_max: np.ndarray, size: int = 512, up: str = "z",
                 front: str = "-y", yaw_deg: float = 0.0) -> list[Camera]:
    """The 4 orthographic evaluation cameras (front, right, back, left), all framing one box.

    Pass the ground truth's box for both meshes, so both are seen through the same cameras.
    ``yaw_deg`` is the sample's own turn (CAPE: 0, 120, 240): view k looks at the person turned
    by ``yaw_deg + 90 k`` about ``up``.
    """
    return [Camera.look_from_front(int(size), int(size), np.asarray(bounds_min, float), np.asarray(bounds_max, float),
                                   yaw_deg=float(yaw_deg) + 90.0 * k, up=up, front=front)
            for k in range(len(VIEW_NAMES))]


def normal_images(V: np.ndarray, F: np.ndarray, cameras: Sequence[Camera],
                  render: Callable[[np.ndarray, np.ndarray, Camera], np.ndarray] | None = None,
                  renderer=None) -> np.ndarray:
    """Normal images of a mesh through each camera: (len(cameras), H, W, 3) float32 in [0, 1].

    ``render(V, F, camera)`` defaults to the evaluation normal image of
    :mod:`stages.common.render` (:func:`~stages.common.render.normal_image`), with the ray-casting
    structure built once for all the cameras, or taken from ``renderer`` (a
    :class:`~stages.common.render.Renderer` of (V, F) built by the caller, to reuse for pictures).
    """
    V, F = check_mesh(V, F)
    if render is None:
        from stages.common.render import Renderer

        r = renderer if renderer is not None else Renderer(V, F)
        return np.stack([r.normal_image(cam) for cam in cameras])
    return np.stack([np.asarray(render(V, F, cam), np.float32) for cam in cameras])


def normal_image_error(images_rec: np.ndarray, images_gt: np.ndarray) -> float:
    """The normal error of DESIGN §4: mean over all pixels of all views of sum_c (a - b)^2.

    Parameters
    ----------
    images_rec, images_gt : (views, H, W, 3) or (H, W, 3) float in [0, 1], background 0

    Returns
    -------
    float (0 for identical images; at most 3)
    """
    a, b = np.asarray(images_rec), np.asarray(images_gt)
    for name, x in (("images_rec", a), ("images_gt", b)):
        if x.ndim not in (3, 4) or x.shape[-1] != 3 or not np.issubdtype(x.dtype, np.floating):
            raise ValueError(f"{name} must be (views, H, W, 3) or (H, W, 3) float, got {x.shape} {x.dtype}")
    if a.shape != b.shape:
        raise ValueError(f"images_rec and images_gt must have one shape, got {a.shape} and {b.shape}")
    d = a.astype(np.float64) - b.astype(np.float64)
    return float((d * d).sum(axis=-1).mean())


# --------------------------------------------------------------------------- ICP (optional)
def icp_rigid(P: np.ndarray, V_gt: np.ndarray, F_gt: np.ndarray, iterations: int = 30, n_points: int = 2000,
              seed: int = 0, tol: float = 1e-7) -> np.ndarray:
    """Rigid point-to-surface ICP: the (4, 4) transform that moves points ``P`` onto the mesh.

    Optional, off by default: the protocol puts reconstructions in the scan's frame through the
    sample's camera. Each iteration finds the closest surface points of a fixed random subset
    of ``P`` (:func:`point_mesh_distance`) and solves the best rotation by SVD (Kabsch /
    Besl & McKay 1992), stopping when the mean distance improves by less than ``tol``.

    Parameters
    ----------
    P : (n, 3) float64   reconstruction vertices (any points of it)
    V_gt, F_gt : the target surface
    iterations, n_points, seed, tol : loop settings

    Returns
    -------
    (4, 4) float64, to apply as ``P @ T[:3, :3].T + T[:3, 3]``
    """
    P = check_points(P)
    V_gt, F_gt = check_mesh(V_gt, F_gt)
    rng = np.random.default_rng(int(seed))
    X = P[rng.choice(len(P), size=min(int(n_points), len(P)), replace=False)]
    T = np.eye(4)
    prev = np.inf
    for _ in range(int(iterations)):
        Y = X @ T[:3, :3].T + T[:3, 3]
        cp = point_mesh_distance(Y, V_gt, F_gt)
        err = float(cp.distance.mean())
        if prev - err < tol:
            break
        prev = err
        mx, my = Y.mean(0), cp.point.mean(0)
        U, _, Wt = np.linalg.svd((Y - mx).T @ (cp.point - my))
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Wt.T @ U.T))])
        R = Wt.T @ D @ U.T
        step = np.eye(4)
        step[:3, :3] = R
        step[:3, 3] = my - R @ mx
        T = step @ T
    return T
