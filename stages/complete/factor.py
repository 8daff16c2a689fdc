"""A sparse LU factorisation (SuperLU) whose repeated solves run in a compiled kernel.

The fast k-band filter (:func:`stages.complete.harmonics.band_limit_shift_invert`) applies
``(L + c M)^-1`` about 126 times to the (n, 3) coordinates. SuperLU's own ``solve`` treats the
three columns one after the other (43-50 ms of CPU on p00_skirt: 116 k vertices, 10.7 M factor
entries); ``lu_solve.c`` streams each factor once for all of them (26 ms)::

    Pr A Pc = L U           (splu; L unit lower, U upper, CSC)
    x = Pc U^-1 L^-1 Pr b   (two column sweeps over the off-diagonal entries, k values per row)

The kernel is built on first use (:mod:`stages.common.native`); without a compiler, or with
``native=False``, :meth:`Factor.solve` is SuperLU's ``solve`` itself, the reference the tests
compare the kernel with (same numbers to rounding: the sums are taken in another order).
"""
from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from stages.common.native import bind

SOURCE = Path(__file__).with_name("lu_solve.c")


def _kernel():
    """The ctypes functions (``lu_split``, ``lu_solve``), or None (one warning) when they cannot be built."""
    return bind(SOURCE, "sparse triangular solve", {
        "lu_split": ([ctypes.c_int64] + [ctypes.c_void_p] * 4, ctypes.c_int64),
        "lu_solve": ([ctypes.c_int64, ctypes.c_int64] + [ctypes.c_void_p] * 13, ctypes.c_int64)})


def _split(split, T) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(indptr int64, indices int32, data float64) of a CSC triangle with each column's
    diagonal swapped to its front (in place where T's arrays already have those types) and the
    inverse of the diagonal (the kernel's ``lu_split``); ValueError on a zero pivot."""
    n = T.shape[1]
    P = np.ascontiguousarray(T.indptr, np.int64)
    I = np.ascontiguousarray(T.indices, np.int32)
    X = np.ascontiguousarray(T.data, np.float64)
    D = np.empty(n)
    rc = split(n, *(a.ctypes.data for a in (P, I, X, D)))
    if rc != 0:
        raise ValueError(f"the factorisation has a zero pivot in column {-2 - rc}")
    return P, I, X, D


class Factor:
    """``splu`` of a square sparse matrix with the stage's options, and solves for (n,) or (n, k).

    Parameters
    ----------
    A : (n, n) sparse float64, non-singular (the callers pass SPD matrices)
    symmetric : True: SuperLU's symmetric mode with diagonal pivots and the MMD ordering of
        ``A^T + A`` (the fill of an SPD matrix; what the stage always used)
    native : None = the compiled kernel where it builds, False = SuperLU's solve, True = the
        kernel or RuntimeError
    """

    def __init__(self, A, symmetric: bool = True, native: bool | None = None):
        A = sp.csc_matrix(A, dtype=np.float64)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"A must be square, got {A.shape}")
        self.n = A.shape[0]
        opts = dict(permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}) \
            if symmetric else {}
        self.lu = sla.splu(A, **opts)
        fn = _kernel() if native is not False else None
        if native is True and fn is None:
            raise RuntimeError("the compiled sparse triangular solve is unavailable (see the warning)")
        self._fn = fn
        if fn is not None:
            self._L = _split(fn[0], self.lu.L)
            self._U = _split(fn[0], self.lu.U)
            self._pr = np.ascontiguousarray(self.lu.perm_r, np.int32)
            self._pc = np.ascontiguousarray(self.lu.perm_c, np.int32)

    @property
    def native(self) -> bool:
        """Whether :meth:`solve` runs the compiled kernel."""
        return self._fn is not None

    def solve(self, B: np.ndarray) -> np.ndarray:
        """``A^-1 B`` for B (n,) or (n, k) float; a new array of B's shape."""
        B = np.asarray(B, dtype=np.float64)
        if B.shape[:1] != (self.n,) or B.ndim > 2:
            raise ValueError(f"B must be ({self.n},) or ({self.n}, k), got {B.shape}")
        if self._fn is None:
            return self.lu.solve(np.ascontiguousarray(B))
        B2 = np.ascontiguousarray(B.reshape(self.n, -1))
        k = B2.shape[1]
        X = np.empty_like(B2)
        W = np.empty_like(B2)
        arrs = (*self._L, *self._U, self._pr, self._pc, B2, X, W)
        rc = self._fn[1](self.n, k, *(a.ctypes.data for a in arrs))
        if rc != 0:
            raise RuntimeError(f"lu_solve returned {rc}")
        return X.reshape(B.shape)
