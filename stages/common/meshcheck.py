"""Validation of point sets and triangle meshes passed to kernels (DESIGN §5.3).

One implementation for the renderer, the evaluation distances and anything else that takes
``V (n, 3) float, F (m, 3) int``; messages say what was expected and what came.
"""
from __future__ import annotations

import numpy as np


def bounds(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi), each (3,) float64, of the points ``P`` (n, 3), n > 0, taken column by column:
    ``P.min(axis=0)`` on a C-ordered (n, 3) array is ~6x slower (2.7 against 0.46 ms for 127 k
    points), and previews, the renderer and the intersection tolerance take it on every mesh."""
    P = np.asarray(P, np.float64)
    return (np.array([P[:, j].min() for j in range(3)]), np.array([P[:, j].max() for j in range(3)]))


def check_points(P: np.ndarray, name: str = "P") -> np.ndarray:
    """``P`` as (n, 3) float64; ValueError on a wrong shape or dtype or non-finite values."""
    P = np.asarray(P)
    if P.ndim != 2 or P.shape[1] != 3 or not np.issubdtype(P.dtype, np.number):
        raise ValueError(f"{name} must be (n, 3) float, got {P.shape} {P.dtype}")
    if not np.all(np.isfinite(P)):
        raise ValueError(f"{name} must be finite")
    return P.astype(np.float64)


def check_mesh(V: np.ndarray, F: np.ndarray, name: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """``V`` (n, 3) float64 and ``F`` (m, 3) int64 of a non-empty mesh with valid indices."""
    V = check_points(V, f"{name} V")
    F = np.asarray(F)
    if F.ndim != 2 or F.shape[1] != 3 or not np.issubdtype(F.dtype, np.integer):
        raise ValueError(f"{name} F must be (m, 3) int, got {F.shape} {F.dtype}")
    if len(V) == 0 or len(F) == 0:
        raise ValueError(f"{name} must have vertices and faces, got {len(V)} vertices, {len(F)} faces")
    if F.min() < 0 or F.max() >= len(V):
        raise ValueError(f"{name} F indexes vertices 0..{len(V) - 1}, got indices {F.min()}..{F.max()}")
    return V, F.astype(np.int64)
