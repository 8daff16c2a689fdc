"""Close the holed body: regular strips between the front and back boundaries (paper §3.3, Fig. 6a).

Pairing, made robust by building it from the pixel grid, not from the two meshes' boundaries
(which differ wherever stitch dropped a discontinuity or a back point)::

    P  = pixels with a vertex on either surface of holed.ply
    T  = grid_faces(P)  (one triangulation of the silhouette, the same for both sides), minus
         components smaller than min_faces
    front = T wound +z, back = T wound -z, over the same vertices (pixel copies)
    strip = for each boundary edge a->b of T, the quad (a_f, b_f, b_b, a_b) cut into n+1 rows

so every boundary pixel is a boundary vertex of *both* surfaces by construction, and the
result is the boundary of a thickened planar region: closed, orientable, with one handle per
hole of the silhouette (arm-torso gap, between the legs) and one closed component per piece::

      a_f ---- b_f          front boundary edge (a -> b as in its front triangle)
       |  \\     |
      a_1 ---- b_1          rows k = 1..n:  a_k = a_f + k/(n+1) (a_b - a_f)
       |  \\     |          triangles (a_k, a_k+1, b_k+1), (a_k, b_k+1, b_k)
      a_b ---- b_b          back boundary edge

* The number of rows is the same for every pair (the paper): ``n = ceil(ratio * dmax / h) - 1``
  (at least 1, at most ``max_rows``), ``dmax`` the largest front-back distance over the
  boundary pixels and ``h`` the median edge length of the front surface, so ``ratio = 1``
  spaces the rows of the widest gap about one edge length apart (default 0.5: two).
* A pixel of P missing on one side (a back point stitch discarded, a dropped shard) gets a
  harmonic fill of its height from the pixels present (Laplace equation on T's edge graph,
  clamped to stay behind the front / in front of the back); such vertices are flagged.
* A triangle of T missing on one side of holed.ply (a discontinuity stitch cut) is put back;
  its cut edges longer than ``tear * h`` get ``ceil(ratio * length / h) - 1`` evenly spaced
  points (flagged) and the triangle is re-triangulated over them (fan, zipper strip, or a
  centre fan), which keeps every edge shared by exactly two triangles.
* A pinch vertex of T (two triangle fans meeting at one pixel, e.g. a one-pixel diagonal neck)
  gets one copy per fan, so the surface is vertex-manifold too; one-pixel-wide lines carry no
  triangle and vanish.
* Boundary pixels whose gap is below ``min_gap * h`` have their back vertex moved back to
  that gap, so no strip triangle is degenerate.

The set p of the paper (``interpolated``) = strip rows + tear points + filled vertices.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.stitch.grid_mesh import grid_faces, small_component_faces

FRONT, BACK, STRIP, TEAR = 0, 1, 2, 3


@dataclass(frozen=True)
class Closed:
    """A closed mesh from :func:`close_holed`.

    Attributes
    ----------
    V : (n, 3) float64            camera frame
    F : (m, 3) int64              outward winding
    interpolated : (n,) bool      the set p (new or filled vertices)
    side : (n,) uint8             0 front, 1 back, 2 strip row, 3 tear point
    pix : (n,) int64              flat pixel index (strip rows: their column's pixel), -1 for tear points
    rows : int                    points inserted between each front/back pair
    stats : dict                  counts for ``interpolate.json``
    """

    V: np.ndarray
    F: np.ndarray
    interpolated: np.ndarray
    side: np.ndarray
    pix: np.ndarray
    rows: int
    stats: dict


# --------------------------------------------------------------------------- helpers
def _tri_keys(F: np.ndarray, W: int) -> np.ndarray:
    """Order-free keys of grid triangles (flat pixel indices)."""
    s = np.sort(np.asarray(F, np.int64), axis=1)
    o1, o2 = s[:, 1] - s[:, 0], s[:, 2] - s[:, 0]
    if len(s) and (o2.max() > W + 1 or o1.min() < 1):
        raise ValueError(f"faces must be pixel-grid triangles (corners at most W+1={W + 1} apart), "
                         f"got corner offsets up to {int(o2.max())}")
    return (s[:, 0] * (W + 2) + o1) * (W + 2) + o2


def _edge_keys(p: np.ndarray, q: np.ndarray, W: int) -> np.ndarray:
    a, b = np.minimum(p, q), np.maximum(p, q)
    return a * (W + 2) + (b - a)


def _face_edges(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return F.ravel(), F[:, [1, 2, 0]].ravel()


def harmonic_fill(height: np.ndarray, known: np.ndarray, T: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Fill the pixels of ``T`` where ``known`` is False with the harmonic interpolant.

    Parameters
    ----------
    height : (H, W) float       values at the known pixels
    known : (H, W) bool
    T : (m, 3) int              grid triangles (flat pixel indices); their edges are the graph
    fallback : (H, W) float     used for unknown pieces that touch no known pixel

    Returns
    -------
    (H, W) float64, ``height`` with the unknown pixels of T filled
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.sparse.linalg import spsolve

    out = np.asarray(height, np.float64).copy()
    flat = out.ravel()
    kn = known.ravel()
    region = np.unique(T)
    unk = region[~kn[region]]
    if len(unk) == 0:
        return out
    s, d = _face_edges(T)
    loc = np.full(flat.size, -1, np.int64)
    loc[region] = np.arange(len(region))
    n = len(region)
    A = coo_matrix((np.ones(len(s)), (loc[s], loc[d])), shape=(n, n)).tocsr()
    A = ((A + A.T) > 0).astype(np.float64)
    isu = ~kn[region]
    ui = np.nonzero(isu)[0]
    ki = np.nonzero(~isu)[0]
    Auu = A[ui][:, ui]
    Auk = A[ui][:, ki]
    touches = np.asarray(Auk.sum(axis=1)).ravel() > 0
    ncomp, lab = connected_components(Auu, directed=False)
    comp_touch = np.bincount(lab, weights=touches, minlength=ncomp) > 0
    solve = comp_touch[lab]
    vals = np.empty(len(ui))
    vals[~solve] = fallback.ravel()[region[ui[~solve]]]
    if solve.any():
        si = np.nonzero(solve)[0]
        Ass = Auu[si][:, si]
        deg = np.asarray(A[ui[si]].sum(axis=1)).ravel()
        from scipy.sparse import diags
        L = diags(deg) - Ass
        rhs = Auk[si] @ flat[region[ki]]
        vals[si] = spsolve(L.tocsc(), rhs)
    flat[region[ui]] = vals
    return out


def split_pinches(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Give each triangle fan around a vertex its own vertex copy.

    Parameters
    ----------
    T : (m, 3) int   an edge-manifold, consistently wound triangle set

    Returns
    -------
    Tc : (m, 3) int64       the triangles over the copies
    copy_of : (c,) int64    the original vertex of each copy
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    T = np.asarray(T, np.int64)
    m = len(T)
    nv = int(T.max()) + 1
    src, dst = _face_edges(T)
    f = np.repeat(np.arange(m), 3)
    i = np.tile(np.arange(3), m)
    c_src = 3 * f + i
    c_dst = 3 * f + (i + 1) % 3
    key = src * nv + dst
    order = np.argsort(key)
    rk = dst * nv + src
    pos = np.clip(np.searchsorted(key[order], rk), 0, len(key) - 1)
    has = key[order][pos] == rk
    tw = order[pos]
    e = np.nonzero(has)[0]
    r = np.concatenate([c_src[e], c_dst[e]])
    c = np.concatenate([c_dst[tw[e]], c_src[tw[e]]])
    g = coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(3 * m, 3 * m))
    _, lab = connected_components(g, directed=False)
    copy_of = np.zeros(lab.max() + 1, np.int64)
    copy_of[lab] = T.ravel()
    return lab.reshape(m, 3).astype(np.int64), copy_of


def closed_manifold_report(F: np.ndarray) -> dict:
    """Counts of directed edges without a reversed twin and of repeated directed edges (0 and 0 for a
    closed, consistently oriented, edge-manifold mesh)."""
    F = np.asarray(F, np.int64)
    src, dst = _face_edges(F)
    n = int(F.max()) + 1
    key = src * n + dst
    uk, cnt = np.unique(key, return_counts=True)
    rk = dst * n + src
    return {"unpaired": int((~np.isin(rk, uk)).sum()), "repeated": int((cnt > 1).sum())}


def _subdivide(face, pts, tears_pos, new_vertex):
    """Triangles of one face (a, b, c), counter-clockwise, whose edges carry extra points.

    ``pts[e]`` lists the points of edge e (0: a->b, 1: b->c, 2: c->a) in traversal order.
    """
    split = [len(p) > 0 for p in pts]
    k = sum(split)
    a, b, c = face
    if k == 3:
        poly = [a] + pts[0] + [b] + pts[1] + [c] + pts[2]
        g = new_vertex((tears_pos(a) + tears_pos(b) + tears_pos(c)) / 3.0)
        return [(g, poly[j], poly[(j + 1) % len(poly)]) for j in range(len(poly))]
    # rotate: k == 1 -> split edge first; k == 2 -> unsplit edge in the middle (b -> c)
    for r in range(3):
        rs = split[r:] + split[:r]
        if (k == 1 and rs[0]) or (k == 2 and rs == [True, False, True]):
            break
    vs = [face[(r + j) % 3] for j in range(3)]
    ps = [pts[(r + j) % 3] for j in range(3)]
    a, b, c = vs
    if k == 1:
        seq = [a] + ps[0] + [b]
        return [(c, seq[j], seq[j + 1]) for j in range(len(seq) - 1)]
    P = [a] + ps[0] + [b]
    Q = [a] + ps[2][::-1] + [c]
    tris = [(a, P[1], Q[1])]
    i = j = 1
    nP, nQ = len(P) - 1, len(Q) - 1
    while i < nP or j < nQ:
        if j == nQ or (i < nP and i / nP <= j / nQ):
            tris.append((P[i], P[i + 1], Q[j]))
            i += 1
        else:
            tris.append((P[i], Q[j + 1], Q[j]))
            j += 1
    return tris


# --------------------------------------------------------------------------- the kernel
def close_holed(height_front: np.ndarray, height_back: np.ndarray, faces_front: np.ndarray, faces_back: np.ndarray,
                camera, ratio: float = 0.5, max_rows: int = 32, tear: float = 2.0, min_faces: int = 20,
                min_gap: float = 0.05) -> Closed:
    """Close a holed body into a 2-manifold (module docstring; paper §3.3, Figure 6(a)).

    Parameters
    ----------
    height_front, height_back : (H, W) float
        Camera-frame z of the two surfaces at the pixels holed.ply has a vertex for, NaN elsewhere.
    faces_front, faces_back : (m, 3) int
        The triangles of each surface of holed.ply as flat pixel indices (winding ignored).
    camera : pipeline.camera.Camera
        Of the pixel grid (backprojects the filled heights).
    ratio : float   rows per mean edge length of the widest gap
    max_rows : int  cap on the rows
    tear : float    cut edges longer than ``tear`` edge lengths get points
    min_faces : int silhouette pieces with fewer grid triangles are dropped
    min_gap : float minimum front-back gap at the boundary, in edge lengths

    Returns
    -------
    Closed

    Raises
    ------
    ValueError
        On arrays of the wrong shape, when no piece is left, or when the result would not be a
        closed, consistently oriented manifold.
    """
    hf = np.asarray(height_front, np.float64)
    hb = np.asarray(height_back, np.float64)
    if hf.ndim != 2 or hb.shape != hf.shape:
        raise ValueError(f"height maps must be two (H, W) float arrays of one shape, got {hf.shape} and {hb.shape}")
    if hf.shape != (camera.height, camera.width):
        raise ValueError(f"height maps must be ({camera.height}, {camera.width}) like the camera, got {hf.shape}")
    if ratio <= 0 or max_rows < 1:
        raise ValueError(f"ratio must be > 0 and max_rows >= 1, got {ratio} and {max_rows}")
    H, W = hf.shape
    pf, pb = np.isfinite(hf), np.isfinite(hb)
    T = grid_faces(pf | pb)
    T = T[~small_component_faces(T, min_faces)] if len(T) else T
    if len(T) == 0:
        raise ValueError(f"no piece of the silhouette has {min_faces} grid triangles or more "
                         f"({int((pf | pb).sum())} pixels)")
    region = np.zeros(H * W, bool)
    region[T.ravel()] = True
    region = region.reshape(H, W)
    filled_f, filled_b = region & ~pf, region & ~pb
    hf2 = harmonic_fill(hf, pf, T, np.where(pb, hb, 0.0))
    hb2 = harmonic_fill(hb, pb, T, hf2)
    hb2 = np.where(filled_b, np.minimum(hb2, hf2), hb2)
    hf2 = np.where(filled_f, np.maximum(hf2, hb2), hf2)

    Tc, copy_pix = split_pinches(T)
    nc = len(copy_pix)

    def points(h):
        d = h if camera.projection == "orthographic" else -h
        return camera.backproject(np.where(region, d, 1.0)).reshape(-1, 3)

    Pf = points(hf2)
    kf = np.isin(_tri_keys(T, W), _tri_keys(np.asarray(faces_front, np.int64), W))
    kb = np.isin(_tri_keys(T, W), _tri_keys(np.asarray(faces_back, np.int64), W))
    Tk = T[kf] if kf.any() else T
    s, d = _face_edges(Tk)
    h = float(np.median(np.linalg.norm(Pf[s] - Pf[d], axis=1)))
    if not np.isfinite(h) or h <= 0:
        raise ValueError(f"the front surface has a median edge length of {h}; expected a positive size")

    # boundary of T (directed as in the front triangles) and the gap there
    src, dst = _face_edges(Tc)
    key = src * nc + dst
    bnd = ~np.isin(dst * nc + src, key)
    bs, bd = src[bnd], dst[bnd]
    bcopies = np.unique(bs)
    bpix = copy_pix[bcopies]
    hb_flat = hb2.ravel().copy()
    gap = hf2.ravel()[bpix] - hb_flat[bpix]
    narrow = gap < min_gap * h
    hb_flat[bpix[narrow]] = hf2.ravel()[bpix[narrow]] - min_gap * h
    hb2 = hb_flat.reshape(H, W)
    Pb = points(hb2)

    Vf, Vb = Pf[copy_pix], Pb[copy_pix]
    dist = np.linalg.norm(Vf[bcopies] - Vb[bcopies], axis=1)
    dmax = float(dist.max())
    rows = int(np.clip(np.ceil(ratio * dmax / h) - 1, 1, max_rows))

    V_parts = [Vf, Vb]
    side_parts = [np.full(nc, FRONT, np.uint8), np.full(nc, BACK, np.uint8)]
    pix_parts = [copy_pix, copy_pix]
    interp_parts = [filled_f.ravel()[copy_pix], filled_b.ravel()[copy_pix]]
    nb = len(bcopies)
    base = 2 * nc
    t = (np.arange(1, rows + 1) / (rows + 1))[None, :, None]
    col_pos = Vf[bcopies][:, None, :] + t * (Vb[bcopies] - Vf[bcopies])[:, None, :]
    V_parts.append(col_pos.reshape(-1, 3))
    side_parts.append(np.full(nb * rows, STRIP, np.uint8))
    pix_parts.append(np.repeat(bpix, rows))
    interp_parts.append(np.ones(nb * rows, bool))
    C = np.empty((nb, rows + 2), np.int64)
    C[:, 0] = bcopies
    C[:, 1:-1] = base + np.arange(nb * rows).reshape(nb, rows)
    C[:, -1] = nc + bcopies
    loc = np.full(nc, -1, np.int64)
    loc[bcopies] = np.arange(nb)
    A, B = C[loc[bs]], C[loc[bd]]
    strip = np.concatenate([np.stack([A[:, :-1], A[:, 1:], B[:, 1:]], -1),
                            np.stack([A[:, :-1], B[:, 1:], B[:, :-1]], -1)], axis=1).reshape(-1, 3)
    nV = base + nb * rows

    # triangles of each side, with the cut edges of re-added triangles subdivided
    bkeys = set(_edge_keys(copy_pix[bs], copy_pix[bd], W).tolist())
    new_V, new_pix = [], []
    face_parts = []
    tear_stats = {}
    for sd, (Pside, kept, given, off) in enumerate(((Vf, kf, faces_front, 0), (Vb, kb, faces_back, nc))):
        gs, gd = _face_edges(np.asarray(given, np.int64).reshape(-1, 3))
        present = set(np.unique(_edge_keys(gs, gd, W)).tolist())
        gap_faces = np.nonzero(~kept)[0]
        edge_pts: dict = {}
        out = [Tc[kept]]
        plain = []
        n_split = 0
        for fi in gap_faces:
            fc = Tc[fi]
            pts = []
            for e in range(3):
                a, b = int(fc[e]), int(fc[(e + 1) % 3])
                lo, hi = min(a, b), max(a, b)
                if (lo, hi) not in edge_pts:
                    length = float(np.linalg.norm(Pside[a] - Pside[b]))
                    ids = []
                    pa, pb_ = int(copy_pix[a]), int(copy_pix[b])
                    ek = min(pa, pb_) * (W + 2) + abs(pa - pb_)
                    if length > tear * h and ek not in bkeys and ek not in present:
                        nsplit = max(1, int(np.ceil(ratio * length / h)) - 1)
                        for j in range(1, nsplit + 1):
                            new_V.append(Pside[lo] + j / (nsplit + 1) * (Pside[hi] - Pside[lo]))
                            new_pix.append(-1)
                            ids.append(nV - off)
                            nV += 1
                        n_split += 1
                    edge_pts[(lo, hi)] = ids
                ids = edge_pts[(lo, hi)]
                pts.append(list(ids) if a == lo else list(ids[::-1]))
            if not any(pts):
                plain.append(fc)
                continue

            def new_vertex(p):
                nonlocal nV
                new_V.append(p)
                new_pix.append(-1)
                nV += 1
                return nV - 1 - off

            def pos(v):
                return Pside[v]

            out.append(np.asarray(_subdivide([int(x) for x in fc], pts, pos, new_vertex), np.int64).reshape(-1, 3))
        if plain:
            out.append(np.asarray(plain, np.int64))
        Fs = np.concatenate(out) + off
        # tear ids were stored minus `off` so that adding `off` restores them
        if sd == 1:
            Fs = Fs[:, ::-1]
        face_parts.append(Fs)
        tear_stats["front" if sd == 0 else "back"] = {"readded_faces": int(len(gap_faces)), "split_edges": n_split}
    n_tear = len(new_V)
    if n_tear:
        V_parts.append(np.asarray(new_V))
        side_parts.append(np.full(n_tear, TEAR, np.uint8))
        pix_parts.append(np.asarray(new_pix, np.int64))
        interp_parts.append(np.ones(n_tear, bool))
    V = np.concatenate(V_parts)
    F = np.concatenate(face_parts + [strip])
    rep = closed_manifold_report(F)
    if rep["unpaired"] or rep["repeated"]:
        raise ValueError(f"closing the holed body did not give a closed, consistently oriented manifold "
                         f"({rep['unpaired']} edges without a twin, {rep['repeated']} repeated); this is a bug")
    loops = _count_loops(bs, bd, nc)
    stats = {"rows": rows, "dmax": dmax, "edge_length": h, "boundary_loops": loops, "boundary_vertices": int(nb),
             "grid_faces": int(len(T)), "pinch_copies": int(nc - len(np.unique(T))),
             "filled_front": int(filled_f.sum()), "filled_back": int(filled_b.sum()),
             "widened_gaps": int(narrow.sum()), "strip_vertices": int(nb * rows), "tear_vertices": int(n_tear),
             "tears": tear_stats, "vertices": int(len(V)), "faces": int(len(F))}
    return Closed(V=V, F=F, interpolated=np.concatenate(interp_parts), side=np.concatenate(side_parts),
                  pix=np.concatenate(pix_parts), rows=rows, stats=stats)


def _count_loops(bs: np.ndarray, bd: np.ndarray, n: int) -> int:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    verts, inv = np.unique(np.concatenate([bs, bd]), return_inverse=True)
    k = len(bs)
    g = coo_matrix((np.ones(k), (inv[:k], inv[k:])), shape=(len(verts), len(verts)))
    return int(connected_components(g, directed=False)[0])

