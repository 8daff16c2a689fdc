"""Sparse factorisations of the completion's SPD systems, with repeated solves for (n, k).

The fast k-band filter (:func:`stages.complete.harmonics.band_limit_shift_invert`) factors
``A = L + c M`` once and solves with it 32-63 times for the (n, 3) coordinates, so both the
factorisation and the solves matter. Two back-ends:

``cholmod``  CHOLMOD's supernodal Cholesky ``P A P^T = R^T R`` through the ``cholespy`` wheel
             (its own fill-reducing ordering; dense supernode blocks make the solves fast). On
             p00_skirt (127 k vertices): factor ~1.0 s, a solve for 3 columns ~12 ms. For SPD
             matrices only (A's symmetric part; a matrix that is not positive definite is a
             ValueError, which ``backend="auto"`` answers with SuperLU).
``superlu``  scipy's ``splu`` in symmetric mode (MMD ordering of ``A^T + A``, diagonal pivots:
             ``Pr A Pc = L U``), the reference. SuperLU's own ``solve`` treats the columns one
             after the other; ``lu_solve.c`` streams each factor once for all of them::

                 x = Pc U^-1 L^-1 Pr b   (two column sweeps over the off-diagonal entries)

             On p00_skirt: factor 1.1-1.4 s, L / U extraction ~0.2 s, a 3-column solve 26 ms.
             Without a compiler, or with ``native=False``, :meth:`Factor.solve` is SuperLU's
             ``solve`` itself, the reference the tests compare the kernel with (same numbers to
             rounding: the sums are taken in another order).

Both give the same solution to rounding (~1e-14 relative); the tests compare them.
"""
from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from stages.common.native import bind

SOURCE = Path(__file__).with_name("lu_solve.c")
BACKENDS = ("auto", "cholmod", "superlu")


def _cholespy():
    """The ``cholespy`` module (CHOLMOD), or None when it is not installed."""
    try:
        import cholespy
    except ImportError:
        return None
    return cholespy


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
    """A factorisation of a square sparse matrix, and solves for (n,) or (n, k).

    Parameters
    ----------
    A : (n, n) sparse float64, non-singular (the callers pass SPD matrices)
    symmetric : True: A is symmetric (CHOLMOD may factor it; SuperLU runs in its symmetric mode
        with diagonal pivots and the MMD ordering of ``A^T + A``: the fill of an SPD matrix)
    native : SuperLU's solves: None = the compiled kernel where it builds, False = SuperLU's
        solve, True = the kernel or RuntimeError
    backend : "auto" (CHOLMOD for a symmetric A when ``cholespy`` is installed and A is
        positive definite, else SuperLU), "cholmod" (CHOLMOD or an error) or "superlu"

    Attributes
    ----------
    backend : "cholmod" or "superlu", the one used
    """

    def __init__(self, A, symmetric: bool = True, native: bool | None = None, backend: str = "auto"):
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        A = sp.csc_matrix(A, dtype=np.float64)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"A must be square, got {A.shape}")
        self.n = A.shape[0]
        self._chol = None
        self._fn = None
        if backend != "superlu" and symmetric:
            self._chol = self._cholmod(A, required=backend == "cholmod")
        elif backend == "cholmod":
            raise ValueError("backend 'cholmod' needs symmetric=True (a Cholesky factorisation)")
        self.backend = "cholmod" if self._chol is not None else "superlu"
        if self._chol is not None:
            return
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

    @staticmethod
    def _cholmod(A, required: bool):
        mod = _cholespy()
        if mod is None:
            if required:
                raise RuntimeError("backend 'cholmod' needs the cholespy package: pip install cholespy")
            return None
        A = A.copy()
        A.sort_indices()
        if A.nnz >= 2 ** 31:
            if required:
                raise ValueError(f"backend 'cholmod' takes at most 2^31 - 1 entries, got {A.nnz}")
            return None
        try:
            return mod.CholeskySolverD(A.shape[0], np.ascontiguousarray(A.indptr, np.int32),
                                       np.ascontiguousarray(A.indices, np.int32),
                                       np.ascontiguousarray(A.data, np.float64), mod.MatrixType.CSC)
        except ValueError as e:                   # "Matrix is not positive definite!"
            if required:
                raise ValueError(f"backend 'cholmod' needs a positive definite matrix: {e}") from e
            return None

    @property
    def native(self) -> bool:
        """Whether the SuperLU back-end's solves run the compiled kernel (False for CHOLMOD)."""
        return self._fn is not None

    def solve(self, B: np.ndarray) -> np.ndarray:
        """``A^-1 B`` for B (n,) or (n, k) float; a new array of B's shape."""
        B = np.asarray(B, dtype=np.float64)
        if B.shape[:1] != (self.n,) or B.ndim > 2:
            raise ValueError(f"B must be ({self.n},) or ({self.n}, k), got {B.shape}")
        if self._chol is not None:
            B2 = np.ascontiguousarray(B.reshape(self.n, -1))
            X = np.empty_like(B2)
            self._chol.solve(B2, X)
            return X.reshape(B.shape)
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
