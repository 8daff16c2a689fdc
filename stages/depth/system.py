"""The linear system of one IRLS iteration of bilateral normal integration, on a fixed pattern.

See :mod:`stages.depth.bini` for the energy (paper eq. 3) and the meaning of the coefficients
``c`` and right-hand sides ``g`` of the one-sided differences.
"""
from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from stages.common.native import bind

from .grid import PixelGraph

ASSEMBLE_SOURCE = Path(__file__).with_name("assemble.c")


def _kernels():
    """The compiled ``(irls_assemble, irls_one_sided)`` of ``assemble.c``, or None (one warning)
    where they cannot be built."""
    return bind(ASSEMBLE_SOURCE, "IRLS assembly",
                {"irls_assemble": ([ctypes.c_int64, ctypes.c_int64] + [ctypes.c_void_p] * 17, ctypes.c_int64),
                 "irls_one_sided": ([ctypes.c_int64] + [ctypes.c_void_p] * 11, ctypes.c_int64)})


def _kernel(native: bool | None, i: int):
    """Function ``i`` of :func:`_kernels` for a ``native`` choice (None: where it builds, False:
    none, True: it or RuntimeError), or None for the numpy path."""
    fns = _kernels() if native is not False else None
    if native is True and fns is None:
        raise RuntimeError("the compiled IRLS kernels are unavailable (see the warning)")
    return None if fns is None else fns[i]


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
        self.set_prior(gamma, zp)
        self.n = n
        self._scratch = None
        self._nb = None

    def set_prior(self, gamma: np.ndarray, zp: np.ndarray) -> None:
        """Replace the prior diagonal and its targets (both (N,)): the band's active set changes them."""
        self.gamma, self.zp = gamma, zp
        self.gzp = gamma * zp

    def assemble(self, w: np.ndarray, native: bool | None = None) -> tuple[sp.csr_matrix, np.ndarray]:
        """(2N,) weights ``[w_u; w_v]`` -> the system matrix (updated in place, same object) and rhs.

        ``native``: None = the compiled kernel (``assemble.c``) where it builds, False = numpy, True
        = the kernel or RuntimeError; both give the same numbers bit for bit (tested)."""
        fn = _kernel(native, 0)
        if fn is not None:
            return self._assemble_native(fn, w)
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

    def _assemble_native(self, fn, w: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
        w = np.ascontiguousarray(w, np.float64)
        if w.shape != (2 * self.n,):
            raise ValueError(f"w must be ({2 * self.n},), got {w.shape}")
        if self._scratch is None:               # the index arrays as the kernel reads them, once
            i64 = [np.ascontiguousarray(a, np.int64) for a in (self.wp, self.wq, self.off, self.diag, self.ends)]
            f64 = [np.ascontiguousarray(a, np.float64) for a in (self.cp2, self.cq2, self.cpg, self.cqg)]
            self._scratch = (i64, f64, np.empty(2 * len(self.wp)), np.empty(self.n), np.empty(self.n))
        (wp, wq, off, diag, ends), (cp2, cq2, cpg, cqg), ab, acc, r = self._scratch
        gamma = np.ascontiguousarray(np.broadcast_to(self.gamma, (self.n,)), np.float64)
        gzp = np.ascontiguousarray(np.broadcast_to(self.gzp, (self.n,)), np.float64)
        data = self.L.data
        rhs = np.empty(self.n)
        ptr = [a.ctypes.data for a in (w, wp, wq, cp2, cq2, cpg, cqg, off, diag, ends, gamma, gzp, data, rhs, ab, acc, r)]
        fn(self.n, len(self.wp), *ptr)
        return self.L, rhs

    def one_sided(self, z: np.ndarray, native: bool | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``A_u^+ z, A_u^- z, A_v^+ z, A_v^- z`` (each (N,), zero where the neighbour is missing);
        ``native`` as for :meth:`assemble` (the same numbers bit for bit)."""
        fn = _kernel(native, 1)
        if fn is not None:
            z = np.ascontiguousarray(z, np.float64)
            if z.shape != (self.n,):
                raise ValueError(f"z must be ({self.n},), got {z.shape}")
            if self._nb is None:
                self._nb = ([np.ascontiguousarray(a, np.float64) for a in (self.c_u, self.c_v)]
                            + [np.ascontiguousarray(a, np.int64) for a in (self.right, self.left, self.down, self.up)])
            out = [np.empty(self.n) for _ in range(4)]
            fn(self.n, z.ctypes.data, *(a.ctypes.data for a in self._nb), *(o.ctypes.data for o in out))
            return tuple(out)
        return (self.c_u * (z[self.right] - z), self.c_u * (z - z[self.left]),
                self.c_v * (z[self.down] - z), self.c_v * (z - z[self.up]))

    def energy(self, Az, wu: np.ndarray, wv: np.ndarray, z: np.ndarray) -> tuple[float, float]:
        """(E, E_stacked): E of eq. 3 over the present terms plus the prior term, and the energy of
        the stacked system ``(A z - b)^T W (A z - b)`` of the reference implementation, whose zero
        rows (a missing neighbour) still contribute ``w b^2`` (they depend on w, not on z)."""
        a, b, c, d = Az
        ru, rv = self.g_u, self.g_v
        t = (wu * (a - ru) ** 2, (1.0 - wu) * (b - ru) ** 2, wv * (c - rv) ** 2, (1.0 - wv) * (d - rv) ** 2)
        # (inner products by einsum, not BLAS: see stages.depth.solvers.loop_dot)
        e = sum(float(np.einsum("i,i->", h, x)) for h, x in zip(self.has, t))
        stacked = sum(float(x.sum()) for x in t)
        if self.gamma.any():
            ep = float(np.einsum("i,i->", self.gamma, (z - self.zp) ** 2))
            e += ep
            stacked += ep
        return e, stacked


class BlockCoupledPattern:
    """Square CSR blocks on the diagonal plus symmetric pair couplings, on one fixed CSR pattern.

    The joint front + back system (:mod:`stages.depth.joint`) is ``block_diag(L_1, L_2, ...) + C``
    with ``C`` the graph Laplacian of coupling edges ``(i_e, j_e)`` (global indices) of weights
    ``w_e``: ``C[i, i] += w``, ``C[j, j] += w``, ``C[i, j] = C[j, i] -= w``. The blocks keep their
    patterns (each :class:`IRLSSystem` fills its own in place) and the edges stay, only the weights
    change, so the slot of every block entry and edge term in the joint matrix is computed once
    and an assembly is one ``bincount`` into the joint matrix's data, in place (p00_skirt at 512^2,
    85k unknowns, 424k entries: 1.5-1.9 ms against 5.7-6.3 ms for ``sp.block_diag`` + ``+`` +
    ``tocsr`` + ``sort_indices``, the same matrix; the pattern is built in 31 ms). Entries that fall on one slot are summed in the order
    block, then edges, so where each unknown is in at most one edge (the rim's: one per contour
    pixel) the values are those of scipy's sum bit for bit; otherwise up to rounding.

    Parameters
    ----------
    blocks : sequence of (n_k, n_k) CSR matrices     their patterns (the values are not read)
    i, j : (m,) int     the coupled unknowns (global: block k's unknowns follow blocks 0..k-1), i != j
    """

    def __init__(self, blocks, i: np.ndarray, j: np.ndarray):
        i, j = np.asarray(i, np.int64), np.asarray(j, np.int64)
        if i.shape != j.shape or i.ndim != 1:
            raise ValueError(f"expected two (m,) index arrays, got {i.shape} and {j.shape}")
        sizes = [b.shape[0] for b in blocks]
        for b in blocks:
            if b.shape[0] != b.shape[1] or b.format != "csr":
                raise ValueError(f"expected square CSR blocks, got {b.format} {b.shape}")
        n = int(sum(sizes))
        if len(i) and (min(i.min(), j.min()) < 0 or max(i.max(), j.max()) >= n or np.any(i == j)):
            raise ValueError(f"expected coupled pairs of distinct unknowns in [0, {n}), got out of range or i == j")
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        rows, cols = [], []
        for b, off in zip(blocks, offsets):
            rows.append(off + np.repeat(np.arange(b.shape[0], dtype=np.int64), np.diff(b.indptr)))
            cols.append(off + b.indices.astype(np.int64))
        rows += [i, j, i, j]
        cols += [i, j, j, i]
        key = np.concatenate(rows) * n + np.concatenate(cols)
        uniq, self.slot = np.unique(key, return_inverse=True)     # sorted by row, then column
        urow = uniq // n
        indptr = np.zeros(n + 1, np.int64)
        np.cumsum(np.bincount(urow, minlength=n), out=indptr[1:])
        idx_dtype = np.int32 if max(n, len(uniq)) < 2 ** 31 else np.int64
        self.matrix = sp.csr_matrix((np.zeros(len(uniq)), (uniq % n).astype(idx_dtype), indptr.astype(idx_dtype)),
                                    shape=(n, n))
        self.matrix.has_sorted_indices = True
        self.nnz_blocks = [b.nnz for b in blocks]
        self.n, self.m = n, len(i)

    def assemble(self, block_data, w: np.ndarray) -> sp.csr_matrix:
        """The blocks' data arrays (each (nnz_k,), in their CSR order) and (m,) edge weights -> the
        joint matrix (updated in place, same object)."""
        block_data = [np.asarray(d, np.float64) for d in block_data]
        if [len(d) for d in block_data] != self.nnz_blocks or np.shape(w) != (self.m,):
            raise ValueError(f"expected block data of {self.nnz_blocks} entries and ({self.m},) weights, got "
                             f"{[len(d) for d in block_data]} and {np.shape(w)}")
        w = np.asarray(w, np.float64)
        vals = np.concatenate(block_data + [w, w, -w, -w])
        self.matrix.data[:] = np.bincount(self.slot, vals, minlength=len(self.matrix.data))
        return self.matrix
