"""The compiled Jacobi-PCG kernel (``jacobi_pcg.c``): built on first use, cached, loaded by ctypes.

The C source ships with the package. On first use it is compiled with the system C compiler
(``$CC``, else ``cc``) into
``$SPECTRAL_HUMAN_NATIVE_DIR`` (default ``$XDG_CACHE_HOME/spectral-human/native``, i.e.
``~/.cache/...``), under a name that hashes the source, the flags and the compiler's version, so an
edit or another compiler builds anew. The library is written to a temporary file and renamed into
place, so parallel processes never load a half-written one. Without a working compiler
:func:`load` returns None, says why once (``warnings``), and the solver that asked falls back to
the identical Python loop.
"""
from __future__ import annotations

import ctypes
import os
import warnings
from pathlib import Path

import numpy as np

from stages.common.native import FLAGS, build_library

SOURCE = Path(__file__).with_name("jacobi_pcg.c")
_state: dict = {}


def build(directory: Path | None = None) -> Path:
    """Compile the kernel (if not cached) and return the library's path; raises RuntimeError.

    The build itself is :func:`stages.common.native.build_library` (shared with the evaluation's
    kernels): same compiler, flags, content-hashed name and atomic rename.
    """
    return build_library(SOURCE, FLAGS, directory)


def load():
    """The kernel's ctypes function ``jacobi_pcg5``, or None (with one warning) when it cannot be built."""
    if "fn" in _state:
        return _state["fn"]
    fn = None
    try:
        lib = ctypes.CDLL(str(build()))
        fn = lib.jacobi_pcg5
        P = ctypes.c_void_p
        fn.argtypes = [ctypes.c_int] + [P] * 9 + [ctypes.c_double, ctypes.c_int, P, ctypes.c_int]
        fn.restype = ctypes.c_int
    except (RuntimeError, OSError) as e:
        warnings.warn(f"compiled Jacobi-PCG kernel unavailable, using the Python loop: {e}", RuntimeWarning,
                      stacklevel=2)
        fn = None
    _state["fn"] = fn
    return fn


def default_threads() -> int:
    """``OMP_NUM_THREADS`` when set (the pipeline sets it per parallel task), else the usable cores."""
    env = os.environ.get("OMP_NUM_THREADS", "").strip()
    if env.isdigit() and int(env) > 0:
        return int(env)
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


class Stencil5:
    """The five-coefficient form of a CSR matrix with a fixed 5-point pattern (see ``jacobi_pcg.c``).

    Built once per pattern: the slot in ``L.data`` of each row's entry, classified by column
    (``< i - 1`` up, ``i - 1`` left, ``i`` diagonal, ``i + 1`` right, ``> i + 1`` down); then
    :meth:`coefficients` is a few gathers per system. ``ok`` is False for a matrix that does not
    have this form (a row with two entries in one class, or no diagonal).
    """

    def __init__(self, L):
        n = L.shape[0]
        ip, cols = L.indptr, L.indices
        rows = np.repeat(np.arange(n), np.diff(ip))
        self.n = n
        classes = [cols < rows - 1, cols == rows - 1, cols == rows, cols == rows + 1, cols > rows + 1]
        counts = [np.bincount(rows[c], minlength=n) for c in classes]
        self.ok = bool(all(c.max(initial=0) <= 1 for c in counts) and counts[2].min(initial=1) == 1)
        if not self.ok:
            return
        up, left, diag, right, down = (np.flatnonzero(c) for c in classes)
        self.r_up, self.s_up = rows[up], up
        self.r_left, self.s_left = rows[left], left
        self.s_diag = diag
        self.r_right, self.s_right = rows[right], right
        self.r_down, self.s_down = rows[down], down
        self.up = np.arange(n, dtype=np.int32)
        self.up[self.r_up] = cols[up]
        self.dn = np.arange(n, dtype=np.int32)
        self.dn[self.r_down] = cols[down]
        self.indices = L.indices

    def coefficients(self, L):
        """-> (dg, rt, dw, uc) for the kernel, or None when ``L`` is not symmetric in its left/right entries."""
        n, a = self.n, L.data
        dg = np.ascontiguousarray(a[self.s_diag])
        rt = np.zeros(n)
        rt[self.r_right] = a[self.s_right]
        lc = np.zeros(n)
        lc[self.r_left] = a[self.s_left]
        if not np.array_equal(lc[1:], rt[:-1]):
            return None
        dw = np.zeros(n)
        dw[self.r_down] = a[self.s_down]
        uc = np.zeros(n)
        uc[self.r_up] = a[self.s_up]
        return dg, rt, dw, uc


def jacobi_pcg5(fn, st: Stencil5, coeffs, inv: np.ndarray, b: np.ndarray, x0: np.ndarray, rtol: float,
                maxiter: int, threads: int) -> tuple[np.ndarray, int]:
    """Run the compiled kernel on one system (``inv``: the (n,) Jacobi preconditioner, float64);
    same contract as :func:`stages.depth.solvers.pcg`."""
    dg, rt, dw, uc = coeffs
    inv = np.ascontiguousarray(inv, dtype=np.float64)
    x = np.array(x0, dtype=np.float64, copy=True)
    b = np.ascontiguousarray(b, dtype=np.float64)
    work = np.empty(3 * st.n + 2)
    ptr = [v.ctypes.data for v in (dg, rt, dw, uc, st.up, st.dn, inv, b, x, work)]
    it = fn(st.n, *ptr[:9], float(rtol), int(maxiter), ptr[9], int(threads))
    return x, int(it)
