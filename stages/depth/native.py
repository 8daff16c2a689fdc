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
import platform
import warnings
from pathlib import Path

import numpy as np

from stages.common.native import FLAGS, build_library, task_threads

SOURCE = Path(__file__).with_name("jacobi_pcg.c")
_state: dict = {}


def cpu_flags() -> set[str]:
    """The processor's feature flags (``/proc/cpuinfo``; empty where there is none)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def isa_flags() -> tuple[str, ...]:
    """``("-mavx512f",)`` or ``("-mavx2",)`` on an x86-64 processor that has it, else ()."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return ()
    have = cpu_flags()
    return ("-mavx512f",) if "avx512f" in have else ("-mavx2",) if "avx2" in have else ()


def flags() -> tuple[str, ...]:
    """The build flags: the shared ones, plus :func:`isa_flags`.

    The kernel's vectors are then 8 or 4 doubles wide instead of 2; its operations are elementwise
    IEEE ones and its sums have a fixed order (``jacobi_pcg.c``), so every build gives the same
    numbers to the bit. The flags are part of the cached library's name: a processor without the
    instructions never loads such a build from a shared cache.
    """
    return FLAGS + isa_flags()


def build(directory: Path | None = None, build_flags: tuple[str, ...] | None = None) -> Path:
    """Compile the kernel (if not cached) and return the library's path; raises RuntimeError.

    The build itself is :func:`stages.common.native.build_library` (shared with the evaluation's
    kernels): same compiler, content-hashed name and atomic rename; ``build_flags`` default
    :func:`flags`.
    """
    return build_library(SOURCE, flags() if build_flags is None else tuple(build_flags), directory)


def load():
    """The kernel's ctypes function ``jacobi_pcg5``, or None (with one warning) when it cannot be built."""
    if "fn" in _state:
        return _state["fn"]
    fn = None
    try:
        lib = ctypes.CDLL(str(build()))
        fn = lib.jacobi_pcg5
        P, I = ctypes.c_void_p, ctypes.c_int
        fn.argtypes = [I, P, P, P, I, I, P, P, ctypes.c_double, I, P, I]
        fn.restype = ctypes.c_int
    except (RuntimeError, OSError) as e:
        warnings.warn(f"compiled Jacobi-PCG kernel unavailable, using the Python loop: {e}", RuntimeWarning,
                      stacklevel=2)
        fn = None
    _state["fn"] = fn
    return fn


def default_threads() -> int:
    """``OMP_NUM_THREADS`` when set (the pipeline sets it per parallel task), else the usable cores
    (:func:`stages.common.native.task_threads`)."""
    return task_threads()


class Stencil5:
    """The kernel's form of a CSR matrix with a fixed 5-point pattern (see ``jacobi_pcg.c``).

    Built once per pattern: the slot in ``L.data`` of each row's entry, classified by column
    (``< i - 1`` up, ``i - 1`` left, ``i`` diagonal, ``i + 1`` right, ``> i + 1`` down), and the
    segments of rows with the same up / down offsets; the kernel reads the values from ``L.data``
    through the slots. ``ok`` is False for a matrix that does not have this form (a row with two
    entries in one class, or no diagonal).

    Attributes (when ``ok``)
    ------------------------
    up, dn : (n,) int32
        each row's up / down neighbour (the row itself where none)
    slot : (5, n) int32
        the slots in ``L.data`` of each row's diagonal, (i, i + 1), (i, dn[i]), (i, i - 1) and
        (i, up[i]) entries, -1 where absent
    seg : (nseg, 3) int32
        rows ``seg[k, 0] <= i < seg[k + 1, 0]`` have ``up = i - seg[k, 1]`` and ``dn = i + seg[k, 2]``
        (0: none)
    reach : int
        the largest offset (at least 1)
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
        self.slot = np.full((5, n), -1, dtype=np.int32)
        self.slot[0] = diag
        for k, (r, sl) in enumerate(((self.r_right, right), (self.r_down, down), (self.r_left, left),
                                     (self.r_up, up)), start=1):
            self.slot[k, r] = sl
        uoff = np.arange(n) - self.up
        doff = self.dn - np.arange(n)
        change = np.flatnonzero((np.diff(uoff) != 0) | (np.diff(doff) != 0)) + 1
        start = np.r_[0, change] if n else np.zeros(0, int)
        self.seg = np.ascontiguousarray(np.stack([start, uoff[start], doff[start]], axis=1), dtype=np.int32)
        self.reach = int(max(1, uoff.max(initial=0), doff.max(initial=0)))


def jacobi_pcg5(fn, st: Stencil5, data: np.ndarray, b: np.ndarray, x0: np.ndarray, rtol: float, maxiter: int,
                threads: int) -> tuple[np.ndarray, int] | None:
    """Run the compiled kernel on one system; same contract as :func:`stages.depth.solvers.pcg`
    with the Jacobi preconditioner ``1 / max(diag, 1e-5)``.

    Parameters
    ----------
    fn : the kernel (:func:`load`)
    st : Stencil5 of the matrix's pattern (``st.ok``)
    data : (nnz,) float64, the matrix's CSR values (in the pattern's order)
    b, x0 : (n,) float64, right-hand side and start
    rtol, maxiter, threads : the tolerance, the iteration limit, the number of threads

    Returns
    -------
    (x (n,) float64, iterations), or None when the matrix is not symmetric in the entries the
    kernel reads ((i, i - 1) as (i - 1, i), (i, up[i]) as (up[i], i)): the caller falls back.
    """
    n = st.n
    data = np.ascontiguousarray(data, dtype=np.float64)
    xp = np.zeros(n + 2)
    xp[1:n + 1] = x0
    b = np.ascontiguousarray(b, dtype=np.float64)
    work = np.empty(7 * n + 3)
    it = fn(n, data.ctypes.data, st.slot.ctypes.data, st.seg.ctypes.data, len(st.seg), st.reach, b.ctypes.data,
            xp.ctypes.data, float(rtol), int(maxiter), work.ctypes.data, int(threads))
    if it < 0:
        return None
    return xp[1:n + 1], int(it)
