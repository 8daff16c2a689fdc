"""The compiled intrinsic-Delaunay Laplacian (stages/complete/idt.c) against robust_laplacian.

robust_laplacian (``cotan_laplacian(..., native=False)``) is the reference: on closed oriented
manifolds the kernel must give the same L and M to rounding (1e-12 of the largest entry; it
follows robust_laplacian's flip orders and arithmetic, and agrees to ~1e-16 on these meshes and
on a 127 k-vertex person), in the cases that exercise each step: no flips (icosphere), many
flips (a stretched, jittered sphere), flips through vertices of degree 2 (spikes),
mollification (a degenerate triangle) and co-circular ties (spikes on a symmetric sphere, a cube
gridded into right triangles).
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import trimesh

import stages.complete.laplacian as lap
from stages.complete.laplacian import NotManifold, cotan_laplacian, idt_laplacian, surface_area

REL = 1e-12

needs_kernel = pytest.mark.skipif(lap._kernel() is None, reason="no C compiler: the kernel is not built")


def _sphere(sub: int = 2) -> tuple[np.ndarray, np.ndarray]:
    s = trimesh.creation.icosphere(subdivisions=sub)
    return np.array(s.vertices, np.float64), np.array(s.faces, np.int64)


def _stretched(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """An icosphere stretched 4:1:0.4 and jittered: long thin triangles, hundreds of flips."""
    V, F = _sphere(3)
    rng = np.random.default_rng(seed)
    return V * [4.0, 1.0, 0.4] + rng.normal(0.0, 0.03, V.shape), F


def _spiky(seed: int = 0, jitter: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """An icosphere with three vertices pulled out 2-8x: the flips around a spike leave it with
    degree 2 and then flip on through it (robust_laplacian does; refusing those flips changes L by
    20-60 % on the seeds below). Without ``jitter`` the symmetric sphere gives co-circular ties."""
    V, F = _sphere(2)
    rng = np.random.default_rng(seed)
    k = rng.choice(len(V), 3, replace=False)
    V[k] *= rng.uniform(2.0, 8.0, (3, 1))
    return V * [1.5, 0.7, 1.0] + rng.normal(0.0, jitter, V.shape), F


def _degenerate() -> tuple[np.ndarray, np.ndarray]:
    """An icosphere with one vertex moved onto the midpoint of its face's opposite edge: a face of
    zero area, which the mollification must lift (every edge grows by eps = 1e-5 mean edge)."""
    V, F = _sphere(2)
    a, b, c = F[0]
    V[c] = 0.5 * (V[a] + V[b])
    return V, F


def _cube_grid(s: int = 3, alternate: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The surface of [-1, 1]^3 gridded into s x s squares per side, each split along one diagonal
    (``alternate`` picks the other one): every square is a co-circular quad, and across the
    cube's edges the unfolded quads are rectangles too, so both diagonals are Delaunay."""
    index: dict[tuple[int, int, int], int] = {}
    faces = []

    def vid(p):
        return index.setdefault(tuple(int(x) for x in p), len(index))

    for axis in range(3):
        u, v = (axis + 1) % 3, (axis + 2) % 3  # e_u x e_v = e_axis
        for side in (0, s):
            for a in range(s):
                for b in range(s):
                    def corner(da, db):
                        p = [0, 0, 0]
                        p[axis], p[u], p[v] = side, a + da, b + db
                        return vid(p)

                    q = [corner(0, 0), corner(1, 0), corner(1, 1), corner(0, 1)]  # CCW about +axis
                    if side == 0:
                        q = q[::-1]
                    tris = ([q[0], q[1], q[2]], [q[0], q[2], q[3]]) if not alternate else \
                        ([q[0], q[1], q[3]], [q[1], q[2], q[3]])
                    faces.extend(tris)
    V = np.zeros((len(index), 3))
    for p, i in index.items():
        V[i] = np.array(p, float) * (2.0 / s) - 1.0
    return V, np.array(faces, np.int64)


def _extrinsic_cotan(V: np.ndarray, F: np.ndarray) -> sp.csr_matrix:
    """The plain cotangent Laplacian of the input triangles (no flips)."""
    n = len(V)
    rows, cols, vals = [], [], []
    for c in range(3):
        i, j, k = F[:, c], F[:, (c + 1) % 3], F[:, (c + 2) % 3]
        e1, e2 = V[i] - V[k], V[j] - V[k]
        cot = np.einsum("ij,ij->i", e1, e2) / np.linalg.norm(np.cross(e1, e2), axis=1)
        rows += [i, j]
        cols += [j, i]
        vals += [-0.5 * cot, -0.5 * cot]
    A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    return (A - sp.diags(np.asarray(A.sum(axis=1)).ravel())).tocsr()


def _rel(A, B) -> float:
    return float(abs(A - B).max() / abs(B).max())


def _assert_like_reference(V, F):
    """L and M as robust_laplacian's, to REL of their largest entries, on the same intrinsic edges."""
    L0, M0 = cotan_laplacian(V, F, native=False)
    L1, m1, info = idt_laplacian(V, F)
    assert L1.shape == L0.shape
    assert _rel(L1, L0) < REL
    nz = L1.copy()
    nz.eliminate_zeros()  # the reference drops exact zeros (the diagonals of co-circular squares)
    assert nz.nnz == L0.nnz
    m0 = M0.diagonal()
    assert np.max(np.abs(m1 - m0)) < REL * m0.max()
    return L1, m1, info


def _assert_properties(L, m, area=None):
    assert abs(L - L.T).max() == 0.0                       # symmetric by construction
    d = L.diagonal()
    assert np.all(np.abs(np.asarray(L.sum(axis=1)).ravel()) <= 1e-12 * d.max())
    off = L - sp.diags(d)
    assert off.max() <= lap.DELAUNAY_TOL                   # weights >= -tol: intrinsic Delaunay
    assert np.all(m > 0)
    if area is not None:
        assert abs(m.sum() - area) <= 1e-12 * area         # flips keep the area of each quad


@needs_kernel
def test_icosphere_no_flips_equals_reference_and_extrinsic():
    V, F = _sphere(2)
    L, m, info = _assert_like_reference(V, F)
    assert info["flips"] == 0 and info["mollify_delta"] == 0.0
    assert _rel(L, _extrinsic_cotan(V, F)) < 1e-12
    _assert_properties(L, m, surface_area(V, F))


@needs_kernel
def test_stretched_sphere_many_flips():
    V, F = _stretched()
    L, m, info = _assert_like_reference(V, F)
    assert info["flips"] > 100
    _assert_properties(L, m, surface_area(V, F))
    # the flips matter: the input triangles have negative weights and another L
    E = _extrinsic_cotan(V, F)
    assert (E - sp.diags(E.diagonal())).max() > 0.1
    assert _rel(L, E) > 0.01


@pytest.mark.parametrize("seed", [0, 1, 4])
@needs_kernel
def test_spikes_flip_through_degree_two_vertices(seed):
    V, F = _spiky(seed)
    L, m, info = _assert_like_reference(V, F)
    assert info["flips"] > 0 and info["refused"] == 0
    _assert_properties(L, m, surface_area(V, F))


@pytest.mark.parametrize("seed", [0, 8])
@needs_kernel
def test_symmetric_spikes_cocircular_ties(seed):
    """On the unjittered sphere some flipped quads are co-circular (w ~ 1e-15 on both diagonals,
    within the tolerance), so which diagonal stays depends on the flip order: robust_laplacian
    itself, given the same faces in reverse order, returns the same L (to 1e-9) but moves M
    between the corners of those quads (a third of each triangle goes to its corners). The
    kernel follows robust_laplacian's order for the faces it is given, so it matches both."""
    V, F = _spiky(seed, jitter=0.0)
    Fr = np.ascontiguousarray(F[::-1])
    L, m, _ = _assert_like_reference(V, F)
    Lr, mr, _ = _assert_like_reference(V, Fr)
    _assert_properties(L, m, surface_area(V, F))
    assert _rel(Lr, L) < 1e-9
    assert np.max(np.abs(mr - m)) > 1e-3 * m.max()
    assert mr.sum() == pytest.approx(m.sum(), rel=1e-12)


@needs_kernel
def test_degenerate_face_is_mollified_like_the_reference():
    V, F = _degenerate()
    L, m, info = _assert_like_reference(V, F)
    h = lap.mean_edge_length(V, F)
    # the zero-area face needs exactly eps: l_c - l_a - l_b = 0 there (to rounding)
    assert info["mollify_delta"] == pytest.approx(lap.MOLLIFY_FACTOR * h, rel=1e-6)
    _assert_properties(L, m)
    assert m.sum() > surface_area(V, F)                     # every edge grew by delta


@needs_kernel
def test_cocircular_ties_L_unique_M_follows_the_diagonals():
    """Every square of the gridded cube is co-circular (w = 0 on its diagonal, within the
    tolerance, so neither implementation flips it). L is the same for either diagonal (a flip of a
    co-circular quad leaves every cotan weight unchanged); M is not: a third of each triangle goes
    to its corners, so the ends of the chosen diagonals get more. Both match the reference."""
    Va, Fa = _cube_grid(3, alternate=False)
    Vb, Fb = _cube_grid(3, alternate=True)
    La, ma, ia = _assert_like_reference(Va, Fa)
    Lb, mb, ib = _assert_like_reference(Vb, Fb)
    assert ia["flips"] == ib["flips"] == 0
    _assert_properties(La, ma, 24.0)
    _assert_properties(Lb, mb, 24.0)
    assert np.array_equal(Va, Vb)
    assert abs(La - Lb).max() < 1e-12 * abs(La).max()
    assert np.max(np.abs(ma - mb)) > 0.1 * ma.max()
    assert ma.sum() == pytest.approx(mb.sum(), rel=1e-14)


@needs_kernel
def test_cotan_laplacian_uses_the_kernel_and_keeps_its_contract():
    V, F = _stretched(1)
    L, M = cotan_laplacian(V, F)
    L1, m1, _ = idt_laplacian(V, F)
    assert isinstance(L, sp.csr_matrix) and isinstance(M, sp.dia_matrix)
    assert L.dtype == np.float64 and M.shape == (len(V), len(V))
    assert (L != L1).nnz == 0 and np.array_equal(M.diagonal(), m1)


def _open(V, F):
    return V, F[1:]                            # one face removed: a boundary loop


def _misoriented(V, F):
    F = F.copy()
    F[0] = F[0, ::-1]
    return V, F


def _nonmanifold(V, F):
    a, b, _ = F[0]                             # a third face on the edge a-b, to a new vertex
    V = np.vstack([V, V[[a, b]].mean(axis=0) * 1.5])
    return V, np.vstack([F, [[b, a, len(V) - 1]]])


@pytest.mark.parametrize("broken", [_open, _misoriented, _nonmanifold])
@needs_kernel
def test_not_a_closed_oriented_manifold_falls_back_to_the_reference(broken):
    V, F = broken(*_sphere(1))
    with pytest.raises(NotManifold, match="closed, oriented, edge-manifold"):
        idt_laplacian(V, F)
    with pytest.raises(NotManifold):
        cotan_laplacian(V, F, native=True)
    L, M = cotan_laplacian(V, F)
    L0, M0 = cotan_laplacian(V, F, native=False)
    assert abs(L - L0).max() == 0.0 and np.array_equal(M.diagonal(), M0.diagonal())


def test_without_the_kernel_robust_laplacian_answers(monkeypatch):
    monkeypatch.setattr(lap, "_kernel", lambda: None)      # as where no compiler builds it
    V, F = _stretched()
    L, M = cotan_laplacian(V, F)
    L0, M0 = cotan_laplacian(V, F, native=False)
    assert abs(L - L0).max() == 0.0 and np.array_equal(M.diagonal(), M0.diagonal())
    with pytest.raises(RuntimeError, match="unavailable"):
        cotan_laplacian(V, F, native=True)


def test_bad_input_is_rejected_before_the_kernel():
    V, F = _sphere(1)
    with pytest.raises(ValueError, match="F indices must lie in"):
        idt_laplacian(V, F + 1)
    with pytest.raises(ValueError, match="V must be"):
        idt_laplacian(V[:, :2], F)
