"""Linear solvers for the IRLS systems of bilateral normal integration.

Each IRLS iteration of :mod:`stages.depth.bini` solves ``L z = rhs`` where ``L`` is a weighted
graph Laplacian of the pixel grid (plus a diagonal for the depth prior): symmetric positive
semi-definite, one constant null vector per mask component without a prior, and the *same
sparsity pattern* at every iteration; only the edge weights change. A solver object is created
once per integration and sees the systems in order, so it may keep state between them.

Solvers (``make_solver(name)``):

``cg-jacobi``
    The published behaviour (Cao et al. 2022): Jacobi-preconditioned conjugate gradients, warm
    started from the previous IRLS iterate, ``rtol = 1e-3``, at most 5000 iterations. The
    baseline.
``cg-jacobi-c``
    The same iteration as ``cg-jacobi``, operation for operation, run by a compiled kernel
    (``jacobi_pcg.c``, built on first use by :mod:`stages.depth.native`; without a C compiler it
    falls back to the Python loop, with a warning): the matrix is read as five coefficients per
    row (the pattern is the 5-point stencil), an iteration is two passes over memory instead of
    about ten (three before issue 15's rework: ``jacobi_pcg.c``'s header), and it may use several threads (``threads``, default ``OMP_NUM_THREADS`` or the
    usable cores; POSIX threads started and joined by each call, so forked tasks are safe). Only
    the dot products are summed in another order, so it lands on the baseline's numbers: DiLiGenT
    bear 0.3339, cat 0.0742, buddha 1.0971, pot2 0.2198 mm with the same IRLS and CG iteration
    counts, person 512^2 12.92 mm. Its speed is bounded by memory traffic, not arithmetic: on the
    2-core development machine, before that rework, ~175 us per CG iteration on a 40k-row system
    with one thread (now 1.8-2.0 ns per row and iteration, ~80 us; the
    Python loop ~360-430 us: one scipy CSR product ~150 us plus eight numpy passes), ~105 us with
    two, i.e. 1.9-2.2x faster than the baseline end to end on one thread and 2.6-4.6x on two
    (``bench/integration.py``), not more.
    Measured again for issue 15 (one bear system, 428 CG iterations, one thread, loaded machine):
    the kernel takes 2.2 ns per row and iteration while its arrays fit in the 2 MB L2 cache (1-5k
    rows), 3.0 at 20k, 3.6-4.5 at 40-46k (DiLiGenT) and 6.2 at 128k rows: bound by the memory
    behind L2. Tried and not kept: 8 independent partial sums per dot product with vectorisable
    passes (4.1-5.4 ns, no gain: the single running sums were not the limit); an AVX-512 build
    (-march=native, 3.8 against 3.7); float32 matrix coefficients (3.9 against 3.6, and the
    iterate moves by 1e-5 relative); the p update fused into the matrix product (a look-ahead
    along the rows, neighbours of other threads recomputed: 7-9 ns). The kernel is 69 % of the
    4 DiLiGenT objects' time (4.45 of 6.41 s, cProfile), so even a free rest would give 1.44x.
``amg``  (the default)
    Conjugate gradients preconditioned by one symmetric V-cycle of smoothed-aggregation
    algebraic multigrid (pyamg; symmetric Gauss-Seidel smoothing, so the preconditioner is
    symmetric and CG applies). The hierarchy (aggregates, prolongators, coarse operators) is
    built once, on the first system, and kept: the finest level smooths with the current
    matrix, the coarse levels keep the operators of the last refresh. Only when a solve stalls
    (``rebuild_after`` CG iterations without reaching the tolerance) are the Galerkin coarse
    operators ``P^T L P`` recomputed through the kept prolongators, and CG goes on; a second
    stall rebuilds the hierarchy. Warm started from the previous iterate, same ``rtol``
    semantics as the baseline (``||r|| <= rtol ||rhs||``). The set-up's spectral-radius
    estimate is pyamg's, computed faster (:func:`arnoldi_spectral_radius`), and the inner
    products avoid BLAS's threads (:func:`loop_dot`); both move results by rounding only.

    Accuracy: a solve to the same tolerance with a different preconditioner leaves a different
    error, and BiNI's IRLS is sensitive to it. On the synthetic person (orthographic) amg lands
    2 % *below* the baseline's error; on DiLiGenT (perspective) it is better on buddha and pot2
    and worse on bear and cat (see ``bench/integration.py``), as the BiNI authors' own
    experiments found for SSOR and IC(0) preconditioners (bear 0.38 instead of 0.334 mm).
``amg-jacobi``
    The first IRLS system (from the zero start, uniform weights: the ordinary least-squares
    integration) is solved by ``amg``; every later system by exactly the ``cg-jacobi`` solve
    (Jacobi-PCG, warm started, ``rtol``). Why: the published DiLiGenT figures are those of an IRLS
    that does *not* converge. The loose warm-started Jacobi-CG solves reduce the residual to
    ``rtol ||rhs||`` without correcting the smooth part of the error (its residual is tiny), so the
    global shape stays near the previous iterate and the outer iteration stops on the energy rule
    before it drifts. An accurate solver lets it drift to the true IRLS minimiser, which is worse
    against the ground truth on bear (0.496 mm, converged) and cat (0.104 mm) than the stalled
    baseline (0.334, 0.074). Only the later loose Jacobi solves matter: "Jacobi first, then amg"
    lands where amg does, "amg first, then Jacobi" where the baseline does (bear 0.283, cat 0.0743,
    buddha 1.096, pot2 0.2196, person 512^2 12.92 mm). It saves the first, longest Jacobi solve
    only (~10-35 % of the CG iterations); the later ones run on ``cg-jacobi-c``'s compiled
    kernel, and the AMG set-up costs about what it saves. Cheaper "smoothing-only" later solves
    were measured and rejected (``bench/integration.py`` notes): fixed Gauss-Seidel / Chebyshev
    sweeps and capped CG (20, 50 its) make the IRLS wander (bear 0.68-1.19 mm); truncated
    V-cycles and an AMG solve with its coarse-space part removed land anywhere from 0.11 to
    0.42 mm on bear depending on details.
    Where the paths end (``bench/integration_path.py``: the stopping rule off, every iterate
    scored): on bear the baseline's MADE passes 0.082 mm at iteration 3 and settles at 0.334 by
    iteration 7; from iteration 26 on its warm start meets ``rtol`` and CG does not iterate at
    all, so the iterate is frozen for good. The published figures are that frozen state, at a
    *higher* energy of eq. 3 than ``amg`` reaches (bear 146.1 against 145.1). A Marquardt-damped
    IRLS, ``(L + mu diag L) dz = rhs - L z_prev`` solved by ``amg``, holds back the smooth part of
    each correction as the loose Jacobi solves do: mu = 1e-4 meets all four published figures
    (0.338 / 1.008 / 0.0654 / 0.212 mm) but mu = 1.2e-4 gives cat 0.443 (the rule stops at a pause
    of the energy) and mu = 5e-5 bear 0.434, and it takes 2-3x more IRLS iterations; a setting
    tuned to four numbers inside a window of 1.2x is not a solver, so it is not offered.
``direct``
    Sparse LU (scipy ``spsolve``) of ``L + eps I`` with ``eps = 1e-12 * mean(diag L)`` (the
    shift only fixes the free constants). Slow; the reference for tests on small problems.
"""
from __future__ import annotations

import contextlib
import threading
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

SOLVERS = ("amg", "cg-jacobi", "cg-jacobi-c", "amg-jacobi", "direct")
DEFAULT_SOLVER = "amg"


def loop_dot(a: np.ndarray, b: np.ndarray) -> float:
    """``a . b`` of two (n,) arrays summed by numpy's own loop (einsum), not by BLAS.

    Why: OpenBLAS splits a level-1 call over all cores, and on the loaded 2-core machine the
    half given to a busy core waits: a 200k-element dot took 0.08-8 ms (0.13 ms on one
    thread, einsum 0.13-0.26 ms), and the joint front + back integration of p00_skirt 2.8-3.3 s
    against 0.9 s with ``OPENBLAS_NUM_THREADS=1``. The sum's order differs from BLAS's: the
    result moves by rounding only.
    """
    return float(np.einsum("i,i->", a, b))


def _blas_dot(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b)


def pcg(A: sp.csr_matrix, b: np.ndarray, x0: np.ndarray, precond, rtol: float, maxiter: int,
        dot=None) -> tuple[np.ndarray, int]:
    """Preconditioned conjugate gradients, stopped at ``||b - A x|| <= rtol ||b||``.

    Parameters
    ----------
    A : (n, n) sparse, symmetric positive semi-definite
    b : (n,) float64, in the range of ``A``
    x0 : (n,) float64 start
    precond : callable ``r -> M r`` (symmetric positive definite) or None
    rtol : float
    maxiter : int
    dot : callable ``(a, b) -> float`` or None
        the inner product; None: BLAS (``a @ b``, norms by ``np.linalg.norm``), the published
        baseline's arithmetic; :func:`loop_dot` avoids BLAS's threads (its docstring)

    Returns
    -------
    x : (n,) float64
    iterations : int
    """
    if dot is None:
        dot, norm = _blas_dot, (lambda v: float(np.linalg.norm(v)))
    else:
        norm = (lambda v: float(np.sqrt(dot(v, v))))
    x = np.array(x0, dtype=np.float64, copy=True)
    r = b - A @ x
    thr = rtol * norm(b)
    if norm(r) <= thr:
        return x, 0
    z = precond(r) if precond is not None else r.copy()
    p = z.copy()
    rz = dot(r, z)
    it = 0
    for it in range(1, maxiter + 1):
        Ap = A @ p
        pAp = dot(p, Ap)
        if pAp <= 0.0:
            break
        alpha = rz / pAp
        x += alpha * p
        r -= alpha * Ap
        if norm(r) <= thr:
            break
        z = precond(r) if precond is not None else r
        rz_new = dot(r, z)
        if rz_new <= 0.0:        # a preconditioner that is no longer positive definite: stop here
            break
        p *= rz_new / rz
        p += z
        rz = rz_new
    return x, it


def jacobi_inverse(diag: np.ndarray) -> np.ndarray:
    """(n,) the Jacobi preconditioner ``1 / max(diag, 1e-5)`` of ``cg-jacobi`` (and its compiled kernel)."""
    return 1.0 / np.maximum(diag, 1e-5)


@dataclass
class CGJacobi:
    """Jacobi-preconditioned CG per system; see the module docstring."""

    rtol: float = 1e-3
    maxiter: int = 5000
    name: str = "cg-jacobi"
    setups: int = 0

    def solve(self, L: sp.csr_matrix, rhs: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, int]:
        d = jacobi_inverse(L.diagonal())
        return pcg(L, rhs, x0, lambda r: d * r, self.rtol, self.maxiter)


@dataclass
class CGJacobiC:
    """``cg-jacobi``'s iteration run by the compiled kernel (:mod:`stages.depth.native`); see the module docstring.

    ``threads`` defaults to :func:`stages.depth.native.default_threads` at each solve; systems
    under ``min_rows_per_thread`` rows per thread use fewer threads. ``kernel`` says what ran the
    last solve: ``"c"``, or ``"python"`` (no compiler, or a matrix that is not a float64
    symmetric 5-point one).
    """

    rtol: float = 1e-3
    maxiter: int = 5000
    threads: int | None = None
    min_rows_per_thread: int = 10000
    name: str = "cg-jacobi-c"
    setups: int = 0
    kernel: str = ""
    _st: object = field(default=None, repr=False)

    def solve(self, L: sp.csr_matrix, rhs: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, int]:
        from . import native

        fn = native.load()
        if fn is not None and L.dtype == np.float64:
            L = _int32(L)
            if self._st is None or self._st.indices is not L.indices:
                self._st = native.Stencil5(L)
            if self._st.ok:
                threads = self.threads or native.default_threads()
                threads = max(1, min(threads, L.shape[0] // self.min_rows_per_thread))
                out = native.jacobi_pcg5(fn, self._st, L.data, rhs, x0, self.rtol, self.maxiter, threads)
                if out is not None:
                    self.kernel = "c"
                    return out
        self.kernel = "python"
        return CGJacobi(rtol=self.rtol, maxiter=self.maxiter).solve(L, rhs, x0)


@dataclass
class AMGThenJacobi:
    """``amg`` for the first system, ``cg-jacobi`` for every later one; see the module docstring."""

    rtol: float = 1e-3
    maxiter: int = 5000
    threads: int | None = None
    name: str = "amg-jacobi"
    setups: int = 0
    calls: int = 0
    _amg: object = field(default=None, repr=False)
    _jacobi: object = field(default=None, repr=False)

    def solve(self, L: sp.csr_matrix, rhs: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, int]:
        self.calls += 1
        if self.calls == 1:
            self._amg = AMGCG(rtol=self.rtol)
            x, it = self._amg.solve(L, rhs, x0)
            self.setups = self._amg.setups
            return x, it
        if self._jacobi is None:
            self._jacobi = CGJacobiC(rtol=self.rtol, maxiter=self.maxiter, threads=self.threads)
        return self._jacobi.solve(L, rhs, x0)


@dataclass
class Direct:
    """Sparse LU of the shifted system; see the module docstring."""

    name: str = "direct"
    setups: int = 0

    def solve(self, L: sp.csr_matrix, rhs: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, int]:
        from scipy.sparse.linalg import spsolve

        eps = 1e-12 * float(np.mean(L.diagonal()))
        self.setups += 1
        return np.asarray(spsolve((L + eps * sp.identity(L.shape[0], format="csr")).tocsc(), rhs)), 1


@dataclass
class AMGCG:
    """Smoothed-aggregation-AMG-preconditioned CG with set-up reuse; see the module docstring.

    The preconditioner is one V-cycle with a forward Gauss-Seidel sweep before and a backward
    one after each coarse correction (``sweeps=2``: a symmetric pair on each side), so it is
    symmetric and CG applies; the coarsest level (at most ``max_coarse`` unknowns) is solved
    with a dense pseudo-inverse (the coarse operator is singular where a component has no prior).
    The finest level always smooths with the current matrix; the coarse operators are those of
    the last refresh.

    Parameters
    ----------
    rtol : float             CG stop, ``||r|| <= rtol ||rhs||`` (the baseline's semantics)
    maxiter : int            CG iteration limit per system
    refresh : "stall", "galerkin" or "rebuild"
        When the coarse operators are recomputed: only when a solve stalls (default: kept
        otherwise, a stale but valid preconditioner), before every solve through the kept
        prolongators, or a new set-up before every solve.
    rebuild_after : int      CG iterations after which a solve counts as stalled: the coarse
                             operators are refreshed (Galerkin, through the kept prolongators)
                             and CG continues from where it stopped; a second stall in the same
                             solve rebuilds the whole hierarchy
    max_coarse : int         size of the coarsest level
    sweeps : 1 or 2          Gauss-Seidel sweeps before and after each coarse correction
    damping : "arnoldi", "arnoldi-pyamg" or "gershgorin"
        How the prolongation smoother ``P = (I - omega / rho D^-1 L) T`` (``omega = 4/3``) gets
        the spectral radius ``rho`` of ``D^-1 L``. ``"arnoldi"`` (default): pyamg's restarted
        Arnoldi estimate, computed by :func:`arnoldi_spectral_radius` (the same estimate to
        rounding, ~3x faster: pyamg's loop was ~60 % of the joint front + back integration's
        time on p00_skirt at 512^2). ``"arnoldi-pyamg"``: pyamg's own loop (the reference, and
        the numbers the single-map benchmarks were first measured with). ``"gershgorin"``: each
        row's Gershgorin bound ``sum_j |L_ij| / L_ii`` (pyamg's ``weighting='local'``, no
        eigen-iteration; 2 for a graph Laplacian, where Arnoldi gives 1.996 at level 0 but
        1.74 / 1.58 on the coarse levels of p00_skirt). Not the default: it moves the joint
        integration's result by 4 / 14 / 5 cm on p00_skirt / p01_dress / p04_hips (shape error
        against the true depth 0.431 -> 0.434 and 0.809 -> 0.825 cm on p00_skirt, better on the
        other two); the IRLS answers the estimate's relative change e with ~0.3 m * e.
    """

    rtol: float = 1e-3
    maxiter: int = 500
    refresh: str = "stall"
    rebuild_after: int = 12
    max_coarse: int = 100
    sweeps: int = 2
    damping: str = "arnoldi"
    name: str = "amg"
    setups: int = 0
    refreshes: int = 0
    _A: list = field(default_factory=list, repr=False)
    _P: list = field(default_factory=list, repr=False)
    _R: list = field(default_factory=list, repr=False)
    _coarse_inv: object = field(default=None, repr=False)

    def _setup(self, L: sp.csr_matrix) -> None:
        import pyamg

        if self.damping not in ("arnoldi", "arnoldi-pyamg", "gershgorin"):
            raise ValueError(f"damping must be 'arnoldi', 'arnoldi-pyamg' or 'gershgorin', got {self.damping!r}")
        weighting = "local" if self.damping == "gershgorin" else "diagonal"
        fast = _fast_pyamg_radius() if self.damping == "arnoldi" else contextlib.nullcontext()
        # pyamg estimates spectral radii from random vectors (numpy's global generator): seed it
        # for the set-up, so that a run is reproducible, and give the caller its state back
        state = np.random.get_state()
        np.random.seed(0)
        try:
            with fast:
                ml = pyamg.smoothed_aggregation_solver(
                    L, B=np.ones((L.shape[0], 1)), symmetry="hermitian", strength="symmetric",
                    max_coarse=self.max_coarse, coarse_solver="pinv", keep=False,
                    smooth=("jacobi", {"omega": 4.0 / 3.0, "weighting": weighting}))
        finally:
            np.random.set_state(state)
        self._P = [sp.csr_matrix(lvl.P) for lvl in ml.levels[:-1]]
        self._R = [sp.csr_matrix(lvl.R) for lvl in ml.levels[:-1]]
        self._galerkin(L)
        self.setups += 1

    def _galerkin(self, L: sp.csr_matrix) -> None:
        A = [L]
        for P, R in zip(self._P, self._R):
            a = (R @ A[-1] @ P).tocsr()
            a.sort_indices()
            A.append(a)
        self._A = A
        self._coarse_inv = np.linalg.pinv(A[-1].toarray(), hermitian=True)
        self.refreshes += 1

    def _vcycle(self, b: np.ndarray, lvl: int = 0) -> np.ndarray:
        from pyamg import amg_core

        A = self._A[lvl]
        if lvl == len(self._A) - 1:
            return self._coarse_inv @ b
        n = A.shape[0]
        x = np.zeros(n)
        amg_core.gauss_seidel(A.indptr, A.indices, A.data, x, b, 0, n, 1)
        if self.sweeps == 2:
            amg_core.gauss_seidel(A.indptr, A.indices, A.data, x, b, n - 1, -1, -1)
        r = b - A @ x
        x += self._P[lvl] @ self._vcycle(self._R[lvl] @ r, lvl + 1)
        if self.sweeps == 2:
            amg_core.gauss_seidel(A.indptr, A.indices, A.data, x, b, 0, n, 1)
        amg_core.gauss_seidel(A.indptr, A.indices, A.data, x, b, n - 1, -1, -1)
        return x

    def solve(self, L: sp.csr_matrix, rhs: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, int]:
        L = _int32(L)
        if not self._A or self.refresh == "rebuild" or self._A[0].shape != L.shape:
            self._setup(L)
        elif self.refresh == "galerkin":
            self._galerkin(L)
        else:
            self._A[0] = L
        x, it = pcg(L, rhs, x0, self._vcycle, self.rtol, min(self.rebuild_after, self.maxiter), dot=loop_dot)
        total = it
        stalls = 0
        while it >= self.rebuild_after and total < self.maxiter and not _done(L, rhs, x, self.rtol, loop_dot):
            stalls += 1
            if stalls == 1:
                self._galerkin(L)
            else:
                self._setup(L)
            x, it = pcg(L, rhs, x, self._vcycle, self.rtol, min(self.maxiter - total, 4 * self.rebuild_after),
                        dot=loop_dot)
            total += it
        return x, total


def arnoldi_spectral_radius(A, v0: np.ndarray, maxiter: int = 15, restart: int = 5, tol: float = 0.01) -> float:
    """The spectral radius estimate of pyamg's ``approximate_spectral_radius`` (its defaults), faster.

    Restarted Arnoldi in the Euclidean inner product: ``maxiter`` steps from ``v0``, the Ritz value
    of largest modulus of the Hessenberg matrix, restarted from its Ritz vector at most ``restart``
    times until the residual estimate ``|H[m, m-1] y_m| / |theta| < tol``. The Krylov spaces and so
    the Ritz values are pyamg's; only the Gram-Schmidt is done as two classical passes over the
    stored basis (two matrix-vector products with a (j, n) array per step) instead of the modified
    one vector by vector, so the estimate agrees to rounding (1e-15 relative at 200k rows, 2e-10 on a
    34-row coarse level where 15 steps lose orthogonality: tested). Why: pyamg's
    loop (a copy and two temporaries per basis vector and step) was ~60 % of the joint front + back
    integration's time at 512^2 (:mod:`stages.depth.joint`), and the IRLS result moves by about
    0.3 m times the relative change of the estimate, so a cheaper, different bound is not the same
    integration.

    Parameters
    ----------
    A : (n, n) sparse or dense, real
    v0 : (n,) start vector (pyamg draws ``np.random.rand(n, 1)``)
    maxiter, restart, tol : pyamg's parameters, its defaults

    Returns
    -------
    rho : float
    """
    from scipy.linalg import eig

    n = A.shape[0]
    if A.shape != (n, n):
        raise ValueError(f"expected a square matrix, got {A.shape}")
    if np.shape(v0) not in ((n,), (n, 1)):
        raise ValueError(f"expected a ({n},) start vector, got {np.shape(v0)}")
    m = min(n, maxiter)
    breakdown_tol = 1e6 * np.finfo(np.float64).eps       # pyamg's (set_tol) for float64
    v = np.asarray(v0).ravel()
    for _ in range(restart + 1):
        v = v / np.linalg.norm(v)                        # (each start normalised, as pyamg's)
        V = np.zeros((m + 1, n), dtype=np.result_type(v.dtype, A.dtype))
        H = np.zeros((m + 1, m), dtype=V.dtype)
        V[0] = v
        broke = False
        k = 0
        for k in range(m):
            w = A @ V[k]                           # (einsum, not BLAS: see loop_dot)
            Vk = V[:k + 1]
            Vc = Vk.conj() if np.iscomplexobj(Vk) else Vk
            h = np.einsum("ij,j->i", Vc, w)
            w -= np.einsum("i,ij->j", h, Vk)
            h2 = np.einsum("ij,j->i", Vc, w)       # the second pass: orthogonal to rounding
            w -= np.einsum("i,ij->j", h2, Vk)
            H[:k + 1, k] = h + h2
            beta = float(np.sqrt(np.einsum("i,i->", w.conj(), w).real))
            H[k + 1, k] = beta
            if beta < breakdown_tol:
                broke = True
                V[k + 1] = w / beta if beta != 0.0 else w
                break
            V[k + 1] = w / beta
        ev, vec = eig(H[:k + 1, :k + 1], left=False, right=True)
        nv = len(ev)
        top = int(np.abs(ev).argmax())
        error = H[nv, nv - 1] * vec[-1, top]
        v = vec[:, top] @ V[:nv]
        if np.abs(error) / np.abs(ev[top]) < tol or broke:
            break
    return float(np.abs(ev[top]))


_PATCH_LOCK = threading.Lock()


class _fast_pyamg_radius:
    """Within it, pyamg's Jacobi prolongation smoother bounds the spectral radius with
    :func:`arnoldi_spectral_radius` (the same estimate, drawing the same random start). pyamg has
    no option to pass the estimate in, so its module's name is rebound for the set-up and put back
    after (a lock keeps set-ups in several threads from restoring each other's binding)."""

    def __enter__(self):
        import pyamg.aggregation.smooth as smooth

        _PATCH_LOCK.acquire()

        self._mod, self._orig = smooth, getattr(smooth, "approximate_spectral_radius", None)

        def radius(A, *args, **kwargs):
            if args or kwargs:            # a call this module does not know: pyamg's own
                return self._orig(A, *args, **kwargs)
            return arnoldi_spectral_radius(A, np.random.rand(A.shape[1], 1))

        if self._orig is not None:
            smooth.approximate_spectral_radius = radius
        return self

    def __exit__(self, *exc):
        try:
            if self._orig is not None:
                self._mod.approximate_spectral_radius = self._orig
        finally:
            _PATCH_LOCK.release()
        return False


def _int32(L: sp.csr_matrix) -> sp.csr_matrix:
    if L.indptr.dtype != np.int32 or L.indices.dtype != np.int32:
        L = sp.csr_matrix((L.data, L.indices.astype(np.int32), L.indptr.astype(np.int32)), shape=L.shape)
    return L


def _done(A: sp.csr_matrix, b: np.ndarray, x: np.ndarray, rtol: float, dot=None) -> bool:
    if dot is None:
        return float(np.linalg.norm(b - A @ x)) <= rtol * float(np.linalg.norm(b))
    r = b - A @ x
    return dot(r, r) <= rtol * rtol * dot(b, b)


def make_solver(name: str, rtol: float = 1e-3, **options):
    """A fresh solver object by name (one of :data:`SOLVERS`); ``options`` go to its constructor."""
    if name == "cg-jacobi":
        return CGJacobi(rtol=rtol, **options)
    if name == "amg":
        return AMGCG(rtol=rtol, **options)
    if name == "cg-jacobi-c":
        return CGJacobiC(rtol=rtol, **options)
    if name == "amg-jacobi":
        return AMGThenJacobi(rtol=rtol, **options)
    if name == "direct":
        return Direct(**options)
    raise ValueError(f"solver must be one of {SOLVERS}, got {name!r}")
