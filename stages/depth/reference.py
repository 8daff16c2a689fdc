"""A slow, obviously-correct bilateral normal integration (paper eq. 3), for tests on tiny inputs.

Builds the stacked one-sided system of Cao et al. 2022 literally, one row per pixel and
direction, with Python loops::

    A = [A_u^+; A_u^-; A_v^+; A_v^-]   (4N x N, a zero row where the neighbour is missing)
    b = [g_u; g_u; g_v; g_v],          W = diag(w_u, 1 - w_u, w_v, 1 - w_v)

and solves each IRLS step ``min (A z - b)^T W (A z - b)`` densely, with one extra row per
component pinning its mean to zero. Orthographic only, no prior; runs exactly ``iterations``
IRLS steps (no energy stop).
"""
from __future__ import annotations

import numpy as np


def bini_reference(normals: np.ndarray, mask: np.ndarray, pixel_size: float = 1.0, k: float = 2.0,
                   iterations: int = 10) -> np.ndarray:
    """(H, W, 3) unit normals (n_z > 0), (H, W) bool mask -> (H, W) float64 depth (NaN outside).

    Every component is shifted to zero mean (the rule of :mod:`stages.depth.bini`).
    """
    from scipy import ndimage

    H, W = mask.shape
    idx = -np.ones((H, W), int)
    pix = [(v, u) for v in range(H) for u in range(W) if mask[v, u]]
    for i, (v, u) in enumerate(pix):
        idx[v, u] = i
    N = len(pix)
    A = np.zeros((4 * N, N))
    b = np.zeros(4 * N)
    for i, (v, u) in enumerate(pix):
        nx, ny, nz = normals[v, u]
        c = nz / pixel_size
        b[[i, N + i]] = -nx
        b[[2 * N + i, 3 * N + i]] = ny
        if u + 1 < W and mask[v, u + 1]:                 # forward u
            A[i, idx[v, u + 1]] += c
            A[i, i] -= c
        if u - 1 >= 0 and mask[v, u - 1]:                # backward u
            A[N + i, i] += c
            A[N + i, idx[v, u - 1]] -= c
        if v + 1 < H and mask[v + 1, u]:                 # forward v (row below)
            A[2 * N + i, idx[v + 1, u]] += c
            A[2 * N + i, i] -= c
        if v - 1 >= 0 and mask[v - 1, u]:                # backward v
            A[3 * N + i, i] += c
            A[3 * N + i, idx[v - 1, u]] -= c
    present = np.abs(A).sum(axis=1) > 0
    lab, nc = ndimage.label(mask, structure=[[0, 1, 0], [1, 1, 1], [0, 1, 0]])
    comp = np.array([lab[v, u] - 1 for v, u in pix])
    C = np.zeros((nc, N))
    C[comp, np.arange(N)] = 1.0
    w = np.full(4 * N, 0.5)
    z = np.zeros(N)
    for _ in range(iterations):
        sw = np.sqrt(w * present)
        M = np.vstack([sw[:, None] * A, C])
        rhs = np.concatenate([sw * b, np.zeros(nc)])
        z = np.linalg.lstsq(M, rhs, rcond=None)[0]
        Az = A @ z
        wu = 1.0 / (1.0 + np.exp(-k * (Az[N:2 * N] ** 2 - Az[:N] ** 2)))
        wv = 1.0 / (1.0 + np.exp(-k * (Az[3 * N:] ** 2 - Az[2 * N:3 * N] ** 2)))
        w = np.concatenate([wu, 1 - wu, wv, 1 - wv])
    out = np.full((H, W), np.nan)
    for i, (v, u) in enumerate(pix):
        out[v, u] = z[i]
    return out
