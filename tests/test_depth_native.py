"""Tests of the compiled Jacobi-PCG kernel (``cg-jacobi-c``) against the Python loop it replaces."""
from __future__ import annotations

import ctypes
import multiprocessing as mp
import warnings

import numpy as np
import pytest
import scipy.sparse as sp

from stages.depth import bilateral_integration, make_solver, native
from stages.depth.grid import pixel_graph
from stages.depth.solvers import CGJacobi, pcg
from stages.depth.system import IRLSSystem
from tests.test_depth import ramp_scene, sphere_ortho


@pytest.fixture(scope="module")
def kernel():
    fn = native.load()
    if fn is None:   # no C compiler here: the fallback is tested below; these need the kernel
        pytest.skip("no C compiler: the compiled kernel cannot be built")
    return fn


def random_system(seed: int, H: int = 23, W: int = 31):
    """An IRLS system on a random mask (holes, several components) with random weights."""
    rng = np.random.default_rng(seed)
    mask = rng.random((H, W)) < 0.8
    mask[:, W // 2] = False                      # two halves at least
    g = pixel_graph(mask)
    c_u, c_v = rng.uniform(0.5, 2.0, g.n), rng.uniform(0.5, 2.0, g.n)
    g_u, g_v = rng.normal(size=g.n), rng.normal(size=g.n)
    gamma = np.where(rng.random(g.n) < 0.1, 1e-3, 0.0)   # a prior on some pixels
    system = IRLSSystem(g, c_u, c_v, g_u, g_v, gamma, rng.normal(size=g.n))
    L, rhs = system.assemble(rng.random(2 * g.n))
    return L, rhs, rng.normal(size=g.n)


def jacobi(L):
    d = 1.0 / np.maximum(L.diagonal(), 1e-5)
    return lambda r: d * r


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("threads", [1, 2, 3])
def test_kernel_follows_the_python_loop(kernel, seed, threads):
    L, rhs, x0 = random_system(seed)
    for rtol, maxiter in ((1e-3, 5000), (1e-10, 7), (1e-10, 5000)):
        x_py, it_py = pcg(L, rhs, x0, jacobi(L), rtol, maxiter)
        solver = make_solver("cg-jacobi-c", rtol=rtol, maxiter=maxiter, threads=threads, min_rows_per_thread=1)
        x_c, it_c = solver.solve(L, rhs, x0)
        assert solver.kernel == "c"
        assert it_c == it_py, (rtol, maxiter)
        assert np.max(np.abs(x_c - x_py)) <= 1e-9 * np.max(np.abs(x_py))
    # a start that already meets the tolerance (the last, converged solve): no iteration, the start returned
    x_c, it_c = make_solver("cg-jacobi-c", rtol=1e-3, threads=threads).solve(L, rhs, x_py)
    assert it_c == 0 and np.array_equal(x_c, x_py)


def hole_system(seed: int, H: int = 14, W: int = 19):
    """An IRLS system on a small mask with holes, ragged rows and two components (many segments)."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W]
    mask = (u - W / 2) ** 2 / (W / 2) ** 2 + (v - H / 2) ** 2 / (H / 2) ** 2 < 1.1
    mask &= rng.random((H, W)) < 0.9                      # holes
    mask[:, W // 3] = False                               # two components
    g = pixel_graph(mask)
    system = IRLSSystem(g, rng.uniform(0.5, 2.0, g.n), rng.uniform(0.5, 2.0, g.n), rng.normal(size=g.n),
                        rng.normal(size=g.n), np.where(rng.random(g.n) < 0.05, 1e-3, 0.0), rng.normal(size=g.n))
    L, rhs = system.assemble(rng.random(2 * g.n))
    return L, rhs, rng.normal(size=g.n)


@pytest.mark.parametrize("threads", [1, 2, 3, 5, 40])
def test_fused_pass_at_chunk_boundaries(kernel, threads):
    # the p update runs R rows ahead of the product, and each thread updates the R rows at both
    # ends of its chunk first: chunks longer than 2 R (1-3 threads), shorter (5), shorter than R (40)
    for seed in range(3):
        L, rhs, x0 = hole_system(seed)
        st = native.Stencil5(L)
        assert st.ok and len(st.seg) > 20 and L.shape[0] // 40 < st.reach < L.shape[0] // 2
        for rtol, maxiter in ((1e-3, 5000), (1e-10, 5), (1e-10, 5000)):
            x_py, it_py = pcg(L, rhs, x0, jacobi(L), rtol, maxiter)
            x_c, it_c = native.jacobi_pcg5(native.load(), st, L.data, rhs, x0, rtol, maxiter, threads)
            assert it_c == it_py, (seed, rtol, maxiter)
            assert np.max(np.abs(x_c - x_py)) <= 1e-9 * np.max(np.abs(x_py))


def test_segments_give_the_neighbours(kernel):
    L, _, _ = hole_system(0)
    st = native.Stencil5(L)
    n = L.shape[0]
    ends = np.r_[st.seg[1:, 0], n]
    assert st.seg[0, 0] == 0 and np.all(np.diff(st.seg[:, 0]) > 0)
    rows = np.arange(n)
    k = np.repeat(np.arange(len(st.seg)), ends - st.seg[:, 0])
    assert np.array_equal(rows - st.seg[k, 1], st.up) and np.array_equal(rows + st.seg[k, 2], st.dn)
    assert st.reach == max(1, int((rows - st.up).max()), int((st.dn - rows).max()))
    # the slots are the CSR entries of each class
    dense = L.toarray()
    for k_, cols in enumerate((rows, rows + 1, st.dn, rows - 1, st.up)):
        has = st.slot[k_] >= 0
        assert np.array_equal(L.data[st.slot[k_][has]], dense[rows[has], cols[has]])


def test_vector_widths_agree_to_the_bit(kernel, tmp_path):
    # the vector width (SSE2 2, AVX2 4, AVX-512 8 doubles) changes no result: elementwise
    # operations and sums by fixed lanes
    have = native.cpu_flags()
    builds = [native.FLAGS] + [native.FLAGS + (f"-m{isa}",) for isa in ("avx2", "avx512f") if isa in have]
    if len(builds) < 2 or native.isa_flags() == ():
        pytest.skip("no AVX2 here")
    fns = []
    for flags in builds:
        lib = ctypes.CDLL(str(native.build(tmp_path, flags)))
        fn = lib.jacobi_pcg5
        fn.argtypes, fn.restype = native.load().argtypes, ctypes.c_int
        fns.append(fn)
    for seed in range(2):
        L, rhs, x0 = hole_system(seed, 40, 53)
        st = native.Stencil5(L)
        for threads in (1, 3):
            first, *others = (native.jacobi_pcg5(fn, st, L.data, rhs, x0, 1e-8, 5000, threads) for fn in fns)
            for other in others:
                assert other[1] == first[1] and np.array_equal(other[0], first[0])


def test_matrix_not_symmetric_in_its_up_entries_uses_the_python_loop(kernel):
    L, rhs, x0 = hole_system(1)
    st = native.Stencil5(L)
    L = L.copy()
    row = int(st.r_up[len(st.r_up) // 2])
    L.data[st.slot[4, row]] *= 1.5                       # (row, up[row]) no longer (up[row], row)
    assert native.jacobi_pcg5(native.load(), st, L.data, rhs, x0, 1e-6, 100, 1) is None
    solver = make_solver("cg-jacobi-c", rtol=1e-6)
    x, it = solver.solve(L, rhs, x0)
    assert solver.kernel == "python"
    assert np.array_equal(x, CGJacobi(rtol=1e-6).solve(L, rhs, x0)[0])


def test_whole_integration_is_the_baselines(kernel):
    n, mask, _, _ = ramp_scene(40, 40)
    base = bilateral_integration(n, mask, k=2.0, max_iter=20, solver="cg-jacobi")
    fast = bilateral_integration(n, mask, k=2.0, max_iter=20, solver="cg-jacobi-c")
    assert fast.solver == "cg-jacobi-c"
    assert fast.iterations == base.iterations
    assert np.array_equal(fast.linear_iterations, base.linear_iterations)
    ok = base.valid
    assert np.max(np.abs(fast.depth[ok] - base.depth[ok])) <= 1e-8 * np.max(np.abs(base.depth[ok]))


def test_up_neighbour_next_in_order_is_read_as_the_left_entry(kernel):
    # row 1 = pixel (1, 0): its up neighbour (0, 0) is row 0 = row - 1 in the compact order
    mask = np.array([[1, 0, 0], [1, 1, 1], [0, 1, 1]], bool)
    g = pixel_graph(mask)
    rng = np.random.default_rng(3)
    system = IRLSSystem(g, *(rng.uniform(0.5, 2, g.n) for _ in range(2)), *(rng.normal(size=g.n) for _ in range(2)),
                        np.full(g.n, 1e-2), rng.normal(size=g.n))
    L, rhs = system.assemble(rng.random(2 * g.n))
    st = native.Stencil5(L)
    assert st.ok and 1 in st.r_left and 1 not in st.r_up
    x_py, it_py = pcg(L, rhs, np.zeros(g.n), jacobi(L), 1e-12, 100)
    x_c, it_c = make_solver("cg-jacobi-c", rtol=1e-12, maxiter=100).solve(L, rhs, np.zeros(g.n))
    assert it_c == it_py and np.allclose(x_c, x_py, rtol=0, atol=1e-12)


def test_matrices_without_the_five_point_form_use_the_python_loop(kernel):
    rng = np.random.default_rng(1)
    A = rng.normal(size=(12, 12))
    dense = sp.csr_matrix(A @ A.T + 12 * np.eye(12))
    b = rng.normal(size=12)
    solver = make_solver("cg-jacobi-c", rtol=1e-10)
    x, it = solver.solve(dense, b, np.zeros(12))
    assert solver.kernel == "python" and not native.Stencil5(dense).ok
    assert np.array_equal(x, CGJacobi(rtol=1e-10).solve(dense, b, np.zeros(12))[0])
    # the 5-point pattern in single precision
    L, rhs, x0 = random_system(0)
    solver = make_solver("cg-jacobi-c", rtol=1e-4)
    solver.solve(L.astype(np.float32), rhs, x0)
    assert solver.kernel == "python"
    # the 5-point pattern but not symmetric in its left/right entries
    L, rhs, x0 = random_system(0)
    L = L.copy()
    row = 5
    L.data[L.indptr[row]:L.indptr[row + 1]][np.flatnonzero(L.indices[L.indptr[row]:L.indptr[row + 1]] == row + 1)] *= 2
    solver = make_solver("cg-jacobi-c", rtol=1e-6)
    solver.solve(L, rhs, x0)
    assert solver.kernel == "python"


def test_no_compiler_falls_back_with_a_warning(tmp_path, monkeypatch):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setenv("SPECTRAL_HUMAN_NATIVE_DIR", str(tmp_path / "native"))
    monkeypatch.setattr(native, "_state", {})
    with pytest.warns(RuntimeWarning, match="no-such-cc"):
        assert native.load() is None
    L, rhs, x0 = random_system(2)
    solver = make_solver("cg-jacobi-c")
    x, it = solver.solve(L, rhs, x0)
    assert solver.kernel == "python"
    x_b, it_b = CGJacobi().solve(L, rhs, x0)
    assert it == it_b and np.array_equal(x, x_b)


def test_build_is_cached_and_leaves_no_partial_file(kernel, tmp_path):
    lib = native.build(tmp_path)
    assert lib.parent == tmp_path and lib.is_file()
    mtime = lib.stat().st_mtime_ns
    assert native.build(tmp_path) == lib and lib.stat().st_mtime_ns == mtime
    assert [p.name for p in tmp_path.iterdir()] == [lib.name]


def test_a_failed_build_names_the_compiler_error(tmp_path, monkeypatch):
    bad = tmp_path / "bad.c"
    bad.write_text("this is not C\n")
    monkeypatch.setattr(native, "SOURCE", bad)
    with pytest.raises(RuntimeError, match="bad.c"):
        native.build(tmp_path / "out")
    assert list((tmp_path / "out").iterdir()) == []


def _solve_in_child(queue):
    n, mask, _, s = sphere_ortho(160, 160)
    res = bilateral_integration(n, mask, pixel_size=s, max_iter=2, solver=make_solver("cg-jacobi-c", threads=2))
    queue.put(res.linear_iterations.tolist())


def test_threads_survive_a_fork(kernel):
    # the pipeline forks one process per task: no thread pool may outlive a call
    n, mask, _, s = sphere_ortho(160, 160)
    parent = bilateral_integration(n, mask, pixel_size=s, max_iter=2, solver=make_solver("cg-jacobi-c", threads=2))
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)   # fork with threads: ours are joined
        child = ctx.Process(target=_solve_in_child, args=(queue,))
        child.start()
    child.join(60)
    alive = child.is_alive()
    if alive:
        child.kill()
    assert not alive, "the child hung in the kernel"
    assert queue.get(timeout=5) == parent.linear_iterations.tolist()


def test_thread_counts_agree(kernel):
    n, mask, _, s = sphere_ortho(120, 120)
    runs = [bilateral_integration(n, mask, pixel_size=s, k=2.0, max_iter=8, tol=0,
                                  solver=make_solver("cg-jacobi-c", threads=t, min_rows_per_thread=1))
            for t in (1, 2, 4)]
    for r in runs[1:]:
        ok = runs[0].valid
        assert np.max(np.abs(r.depth[ok] - runs[0].depth[ok])) <= 1e-8 * np.max(np.abs(runs[0].depth[ok]))


def test_task_threads_reads_the_runner_and_caps_at_the_cores(monkeypatch):
    """One rule for every compiled kernel's threads: the runner's OMP_NUM_THREADS when it is a
    positive integer, else the caller's default (depth: every core; the intersection scan: 1),
    never more than the usable cores."""
    from stages.common import intersect
    from stages.common.native import task_threads, usable_cores
    from stages.depth import native

    cores = usable_cores()
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert task_threads() == cores == native.default_threads()
    assert task_threads(unset=1) == 1 == intersect.default_threads()
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert native.default_threads() == 1 and intersect.default_threads() == 1
    monkeypatch.setenv("OMP_NUM_THREADS", str(cores + 7))
    assert task_threads() == cores and intersect.default_threads() == cores
    for bad in ("", "0", "-2", "two"):
        monkeypatch.setenv("OMP_NUM_THREADS", bad)
        assert task_threads() == cores and task_threads(unset=1) == 1
