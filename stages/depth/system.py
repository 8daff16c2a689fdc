"""The linear system of one IRLS iteration of bilateral normal integration, on a fixed pattern.

See :mod:`stages.depth.bini` for the energy (paper eq. 3) and the meaning of the coefficients
``c`` and right-hand sides ``g`` of the one-sided differences.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .grid import PixelGraph


class IRLSSystem:
    """The IRLS system of one integration on a fixed CSR pattern (built once, no sparse products).

    The matrix is the weighted graph Laplacian of the pixel edges plus the prior diagonal; with
    row-major unknowns each row holds, in increasing column order, the pixel above, the one on
    the left, the pixel itself, the one on the right and the one below (those in the mask). The
    slot of every entry is computed once, so an assembly is a few vectorised gathers::

        alpha_e = w[p] c[p]^2 + (1 - w[q]) c[q]^2            (edge e = (p, q), q after p)
        L[p, q] = L[q, p] = -alpha_e,   L[p, p] = sum of alpha over p's edges + gamma_p
        rhs = sum_e beta_e (e_q - e_p) + gamma zp,   beta_e = w[p] c[p] g[p] + (1 - w[q]) c[q] g[q]

    The one-sided differences use neighbour index arrays (a missing neighbour points at the
    pixel itself, which gives a zero difference).
    """

    def __init__(self, g: PixelGraph, c_u, c_v, g_u, g_v, gamma, zp):
        n = g.n
        ar = np.arange(n)
        nb = []
        for fwd, bwd, edges in ((g.fwd_u, g.bwd_u, g.edges_u), (g.fwd_v, g.bwd_v, g.edges_v)):
            nb.append(np.where(fwd >= 0, edges[np.maximum(fwd, 0), 1], ar))
            nb.append(np.where(bwd >= 0, edges[np.maximum(bwd, 0), 0], ar))
        self.right, self.left, self.down, self.up = nb
        has_r, has_l, has_d, has_u = (g.fwd_u >= 0), (g.bwd_u >= 0), (g.fwd_v >= 0), (g.bwd_v >= 0)
        count = 1 + has_r.astype(np.int64) + has_l + has_d + has_u
        indptr = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(count, out=indptr[1:])
        s_up = indptr[:-1]
        s_left = s_up + has_u
        s_diag = s_left + has_l
        s_right = s_diag + 1
        s_down = s_right + has_r
        indices = np.empty(indptr[-1], dtype=np.int32)
        indices[s_diag] = ar
        indices[s_up[has_u]] = self.up[has_u]
        indices[s_left[has_l]] = self.left[has_l]
        indices[s_right[has_r]] = self.right[has_r]
        indices[s_down[has_d]] = self.down[has_d]
        self.pu, self.qu = g.edges_u[:, 0], g.edges_u[:, 1]
        self.pv, self.qv = g.edges_v[:, 0], g.edges_v[:, 1]
        # slots of the off-diagonal entries of each edge: (p, q) and (q, p)
        self.off = np.concatenate([s_right[self.pu], s_down[self.pv], s_left[self.qu], s_up[self.qv]])
        self.diag = s_diag
        self.ends = np.concatenate([self.pu, self.pv, self.qu, self.qv])
        # per edge: w index and coefficients of its first (p) and second (q) pixel
        self.wp = np.concatenate([self.pu, n + self.pv])
        self.wq = np.concatenate([self.qu, n + self.qv])
        self.cp2 = np.concatenate([c_u[self.pu] ** 2, c_v[self.pv] ** 2])
        self.cq2 = np.concatenate([c_u[self.qu] ** 2, c_v[self.qv] ** 2])
        self.cpg = np.concatenate([c_u[self.pu] * g_u[self.pu], c_v[self.pv] * g_v[self.pv]])
        self.cqg = np.concatenate([c_u[self.qu] * g_u[self.qu], c_v[self.qv] * g_v[self.qv]])
        self.L = sp.csr_matrix((np.zeros(indptr[-1]), indices, indptr.astype(np.int32)), shape=(n, n))
        self.L.has_sorted_indices = True
        self.has = [x.astype(np.float64) for x in (has_r, has_l, has_d, has_u)]
        self.c_u, self.c_v, self.g_u, self.g_v = c_u, c_v, g_u, g_v
        self.gamma, self.zp = gamma, zp
        self.gzp = gamma * zp
        self.n = n

    def set_prior(self, gamma: np.ndarray, zp: np.ndarray) -> None:
        """Replace the prior diagonal and its targets (both (N,)): the band's active set changes them."""
        self.gamma, self.zp = gamma, zp
        self.gzp = gamma * zp

    def assemble(self, w: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
        """(2N,) weights ``[w_u; w_v]`` -> the system matrix (updated in place, same object) and rhs."""
        n = self.n
        wp, wq1 = w[self.wp], 1.0 - w[self.wq]
        alpha = wp * self.cp2 + wq1 * self.cq2
        beta = wp * self.cpg + wq1 * self.cqg
        a2 = np.concatenate([alpha, alpha])
        data = self.L.data
        data[self.off] = -a2
        data[self.diag] = np.bincount(self.ends, a2, n) + self.gamma
        rhs = np.bincount(self.ends, np.concatenate([-beta, beta]), n) + self.gzp
        return self.L, rhs

    def one_sided(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``A_u^+ z, A_u^- z, A_v^+ z, A_v^- z`` (each (N,), zero where the neighbour is missing)."""
        return (self.c_u * (z[self.right] - z), self.c_u * (z - z[self.left]),
                self.c_v * (z[self.down] - z), self.c_v * (z - z[self.up]))

    def energy(self, Az, wu: np.ndarray, wv: np.ndarray, z: np.ndarray) -> tuple[float, float]:
        """(E, E_stacked): E of eq. 3 over the present terms plus the prior term, and the energy of
        the stacked system ``(A z - b)^T W (A z - b)`` of the reference implementation, whose zero
        rows (a missing neighbour) still contribute ``w b^2`` (they depend on w, not on z)."""
        a, b, c, d = Az
        ru, rv = self.g_u, self.g_v
        t = (wu * (a - ru) ** 2, (1.0 - wu) * (b - ru) ** 2, wv * (c - rv) ** 2, (1.0 - wv) * (d - rv) ** 2)
        e = sum(float(h @ x) for h, x in zip(self.has, t))
        stacked = sum(float(x.sum()) for x in t)
        if self.gamma.any():
            ep = float(self.gamma @ (z - self.zp) ** 2)
            e += ep
            stacked += ep
        return e, stacked
