"""Close the holed body: strips between the front and back boundaries (paper §3.3, Fig. 6a).

Pairing, made robust by building it from the pixel grid, not from the two meshes' boundaries
(which differ wherever stitch dropped a discontinuity or a back point)::

    P  = pixels with a vertex on either surface of holed.ply
    T  = grid_faces(P)  (one triangulation of the silhouette, the same for both sides), minus
         components smaller than min_faces
    front = T wound +z, back = T wound -z, over the same vertices (pixel copies)
    strip = for each boundary vertex a column from its front to its back point, bulging out
            towards the silhouette rim; neighbouring columns zipped (:mod:`.strip`)

so every boundary pixel is a boundary vertex of *both* surfaces by construction, and the
result is the boundary of a thickened planar region: closed, orientable, with one handle per
hole of T (an arm-torso gap closed by a fused hand) and one closed component per piece. Holes
of T closed only by an occlusion (a hand in front of the hip: torn triangles) are cut open and
tiny holes of the mask filled first (:mod:`.handles`), as the scans are not joined there::

      a_f ---- b_f          front boundary edge (a -> b as in its front triangle)
       |  \\     |
      a_1 ---- b_1          column a: n_a points, column b: n_b (each from its own gap)
       |     \\  |
      a_b ---- b_b          back boundary edge

Free of self-intersections by construction (orthographic or perspective): front and back are
two height fields over the one triangulation T (a point of a pixel lies on that pixel's ray),
kept apart by a positive gap at *every* pixel (``min_gap``, :func:`soft_thickness`), and the
strip stands on T's boundary, bulging outwards only into free space.

* The number of points of a column follows its own gap: ``n = ceil(ratio * gap / h) - 1`` (at
  least 1), ``h`` the median edge length of the front surface (the paper: one count for every
  column, from the widest gap).
* A pixel of P missing on one side (a back point stitch discarded, a dropped shard) gets a
  harmonic fill of its height from the pixels present (Laplace equation on T's edge graph);
  such vertices are flagged. Then every pixel's gap gets the smooth floor.
* A triangle of T missing on one side of holed.ply (a discontinuity stitch cut) is put back;
  its cut edges longer than ``tear * h`` get ``ceil(ratio * length / h) - 1`` evenly spaced
  points (flagged) and the triangle is re-triangulated over them (a fan from its centroid,
  lifted a little outwards, :func:`_subdivide`), which keeps every edge shared by exactly two
  triangles.
* A pinch vertex of T (two triangle fans meeting at one pixel, e.g. a one-pixel diagonal neck)
  gets one copy per fan, so the surface is vertex-manifold too, and the copies are moved a
  little apart (:func:`separate_pinches`); one-pixel-wide lines carry no triangle and vanish.

The set p of the paper (``interpolated``) = strip points + tear points + filled vertices.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.stitch.grid_mesh import grid_faces, small_component_faces

from stages.common.keysets import member, unique_inverse, unique_keys
from .handles import cut_false_handles, fill_small_holes
from .strip import build_strip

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
    rows : int                    most points inserted into one column (each column has its own)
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
    region = unique_keys(T)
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
    sk = np.sort(key)
    dup = sk[1:] == sk[:-1]
    repeated = int((dup & np.r_[True, ~dup[:-1]]).sum()) if len(sk) > 1 else 0   # keys seen twice or more
    rk = dst * n + src
    if not repeated and np.array_equal(sk, np.sort(rk)):
        return {"unpaired": 0, "repeated": 0}      # the reversed edges are the same set: all paired
    return {"unpaired": int((~member(rk, sk)).sum()), "repeated": repeated}


def _subdivide(face, pts, tears_pos, new_vertex, lift: float = 0.0):
    """Triangles of one face (a, b, c), counter-clockwise, whose edges carry extra points.

    ``pts[e]`` lists the points of edge e (0: a->b, 1: b->c, 2: c->a) in traversal order. The
    face becomes a fan from a new apex g at its centroid, lifted by ``lift`` along the face's
    normal (right-handed in the order a, b, c), over the polygon of its corners and edge
    points, so that every sub-triangle shares g with every other one::

            c                 a torn triangle spans a depth discontinuity: it is steep, and
           /|\\                its neighbour across the cut edge is nearly coplanar with it.
          / g \\               Coplanar or nearly coplanar triangles that share no vertex are
         /  |  \\              where triangle-triangle tests (pymeshlab's) misfire, so the apex
        a-*-*-*-b             is lifted a little out of the plane (a tent).
    """
    a, b, c = face
    poly = [a] + pts[0] + [b] + pts[1] + [c] + pts[2]
    pa, pb, pc = tears_pos(a), tears_pos(b), tears_pos(c)
    g = (pa + pb + pc) / 3.0
    if lift:
        (ux, uy, uz), (vx, vy, vz) = (pb - pa).tolist(), (pc - pa).tolist()
        n = np.array([uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx])   # np.cross, without its overhead
        nn = float(np.sqrt(n @ n))
        if nn > 0:
            g = g + lift * n / nn
    gi = new_vertex(g)
    return [(gi, poly[j], poly[(j + 1) % len(poly)]) for j in range(len(poly))]


# --------------------------------------------------------------------------- the kernel
def soft_thickness(gap: np.ndarray, g_min: float) -> np.ndarray:
    """A smooth floor under the front-back gap: ``g_min (1 + softplus((g - g_min) / g_min))``.

    Strictly increasing (so distinct gaps stay distinct), always above ``g_min`` (so the two
    surfaces never touch or cross), and equal to ``g`` up to ``g_min exp(-(g - g_min) / g_min)``
    where the gap is large: a gap of 6 g_min moves by 0.7 % of g_min. Used on every pixel of the
    silhouette, not only on the boundary: front and back are height fields over one
    triangulation (module docstring), so a positive gap at every pixel is what keeps them apart.

    Parameters
    ----------
    gap : (...) float    z_f - z_b, may be negative (a back point in front of the front)
    g_min : float > 0

    Returns
    -------
    (...) float64
    """
    x = (np.asarray(gap, np.float64) - g_min) / g_min
    return g_min * (1.0 + np.logaddexp(0.0, x))


def separate_pinches(P: np.ndarray, Tc: np.ndarray, copy_of: np.ndarray, shift: float) -> np.ndarray:
    """Move the copies of a pinch pixel apart, each towards the centroid of its own fan.

    Copies of one pixel (:func:`split_pinches`) sit at one point: two sheets that touch there,
    which a closed surface must not do. Each copy moves by ``shift`` times the way to the mean
    of its fan's other corners, in x and y only (its depth and its ray are kept to first order).

    Parameters
    ----------
    P : (c, 3) float     positions of the copies
    Tc : (m, 3) int      triangles over the copies
    copy_of : (c,) int   pixel of each copy
    shift : float        fraction of the way, in [0, 0.5)

    Returns
    -------
    (c, 3) float64, a new array
    """
    P = np.array(P, np.float64, copy=True)
    c = len(copy_of)
    cnt = np.bincount(copy_of, minlength=int(copy_of.max()) + 1)
    moved = np.nonzero(cnt[copy_of] > 1)[0]
    if len(moved) == 0 or shift <= 0:
        return P
    acc = np.zeros((c, 2))
    num = np.zeros(c)
    for i in range(3):
        for j in (1, 2):
            np.add.at(acc, Tc[:, i], P[Tc[:, (i + j) % 3], :2])
            np.add.at(num, Tc[:, i], 1.0)
    cen = acc[moved] / num[moved, None]
    P[moved, :2] += shift * (cen - P[moved, :2])
    return P


def close_holed(height_front: np.ndarray, height_back: np.ndarray, faces_front: np.ndarray, faces_back: np.ndarray,
                camera, ratio: float = 1.0, max_rows: int = 256, tear: float = 2.0, min_faces: int = 20,
                min_gap: float = 0.05, rim: float = 0.45, pinch_shift: float = 0.2, tent: float = 0.2,
                fill_holes: int = 4, cut_handles: bool = True) -> Closed:
    """Close a holed body into a 2-manifold (module docstring; paper §3.3, Figure 6(a)).

    Parameters
    ----------
    height_front, height_back : (H, W) float
        Camera-frame z of the two surfaces at the pixels holed.ply has a vertex for, NaN elsewhere.
    faces_front, faces_back : (m, 3) int
        The triangles of each surface of holed.ply as flat pixel indices (winding ignored).
    camera : pipeline.camera.Camera
        Of the pixel grid (backprojects the filled heights).
    ratio : float   strip points per edge length of each column's own gap (and of a torn edge)
    max_rows : int  safety cap on the interior points of one column (counted when it binds)
    tear : float    cut edges longer than ``tear`` edge lengths get points
    min_faces : int silhouette pieces with fewer grid triangles are dropped
    min_gap : float floor under the front-back gap at every pixel, in edge lengths (:func:`soft_thickness`)
    rim : float     outward bulge of the strip, pixels per unit of max(|n_x|, |n_y|) of the
                    contour normal (:mod:`stages.interpolate.strip`); 0 = straight columns
    pinch_shift : float  how far pinch copies move apart (:func:`separate_pinches`)
    tent : float    a torn triangle's fan apex leaves the triangle's plane by this many edge
                    lengths, outwards (:func:`_subdivide`)
    fill_holes : int     holes of the pixel mask with at most this many pixels are filled
                    (:func:`stages.interpolate.handles.fill_small_holes`)
    cut_handles : bool   remove the holes closed only through torn triangles
                    (:func:`stages.interpolate.handles.cut_false_handles`)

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
    if min_gap <= 0 or rim < 0 or not 0 <= pinch_shift < 0.5:
        raise ValueError(f"min_gap must be > 0, rim >= 0 and pinch_shift in [0, 0.5), "
                         f"got {min_gap}, {rim} and {pinch_shift}")
    H, W = hf.shape
    pf, pb = np.isfinite(hf), np.isfinite(hb)
    P, n_hole_fill = fill_small_holes(pf | pb, fill_holes)
    T = grid_faces(P)
    T = T[~small_component_faces(T, min_faces)] if len(T) else T
    if len(T) == 0:
        raise ValueError(f"no piece of the silhouette has {min_faces} grid triangles or more "
                         f"({int((pf | pb).sum())} pixels)")
    tk = _tri_keys(T, W)
    kf = member(tk, _tri_keys(np.asarray(faces_front, np.int64), W))
    kb = member(tk, _tri_keys(np.asarray(faces_back, np.int64), W))
    handle_stats = {"holes": None, "cut": 0, "kept": None, "removed_faces": 0}
    split = None
    if cut_handles:
        keep, handle_stats, split = cut_false_handles(T, ~(kf & kb))
        T, kf, kb = T[keep], kf[keep], kb[keep]
    handle_stats["filled_hole_pixels"] = n_hole_fill
    region = np.zeros(H * W, bool)
    region[T.ravel()] = True
    region = region.reshape(H, W)
    filled_f, filled_b = region & ~pf, region & ~pb
    hf2 = harmonic_fill(hf, pf, T, np.where(pb, hb, 0.0))
    hb2 = harmonic_fill(hb, pb, T, hf2)

    def points(h):
        d = h if camera.projection == "orthographic" else -h
        return camera.backproject(np.where(region, d, 1.0)).reshape(-1, 3)

    Tk = T[kf] if kf.any() else T
    s, d = _face_edges(Tk)
    Pf = points(hf2)
    h = float(np.median(np.linalg.norm(Pf[s] - Pf[d], axis=1)))
    if not np.isfinite(h) or h <= 0:
        raise ValueError(f"the front surface has a median edge length of {h}; expected a positive size")

    # a positive gap at every pixel, front and back moved symmetrically about their middle
    g_min = min_gap * h
    mid, gap = (hf2 + hb2) / 2, hf2 - hb2
    gap2 = np.where(region, soft_thickness(np.where(region, gap, 0.0), g_min), gap)
    thickened = int((region & (gap2 - gap > 1e-3 * g_min)).sum())
    hf2, hb2 = np.where(region, mid + gap2 / 2, hf2), np.where(region, mid - gap2 / 2, hb2)

    Tc, copy_pix = split if split is not None else split_pinches(T)
    nc = len(copy_pix)
    Vf = separate_pinches(points(hf2)[copy_pix], Tc, copy_pix, pinch_shift)
    Vb = separate_pinches(points(hb2)[copy_pix], Tc, copy_pix, pinch_shift)

    # boundary of T (directed as in the front triangles) and the strip over it
    src, dst = _face_edges(Tc)
    key = src * nc + dst
    bnd = ~member(dst * nc + src, key)
    bs, bd = src[bnd], dst[bnd]
    pixel = (np.full(nc, float(camera.pixel_size)) if camera.projection == "orthographic"
             else np.abs(Vf[:, 2]) / float(camera.Kmat[0, 0]))
    base = 2 * nc
    st = build_strip(Vf, Vb, bs, bd, pixel, h, ratio, max_rows, rim, base, nc)
    bcopies = unique_keys(bs)
    nb = len(bcopies)
    dist = np.linalg.norm(Vf[bcopies] - Vb[bcopies], axis=1)
    dmax = float(dist.max())
    rows = int(st.rows.max())

    V_parts = [Vf, Vb, st.V]
    side_parts = [np.full(nc, FRONT, np.uint8), np.full(nc, BACK, np.uint8), np.full(len(st.V), STRIP, np.uint8)]
    pix_parts = [copy_pix, copy_pix, copy_pix[st.column]]
    interp_parts = [filled_f.ravel()[copy_pix], filled_b.ravel()[copy_pix], np.ones(len(st.V), bool)]
    strip = st.F
    nV = base + len(st.V)

    # triangles of each side, with the cut edges of re-added triangles subdivided
    bkeys = set(_edge_keys(copy_pix[bs], copy_pix[bd], W).tolist())
    new_V, new_pix = [], []
    face_parts = []
    tear_stats = {}
    for sd, (Pside, kept, given, off) in enumerate(((Vf, kf, faces_front, 0), (Vb, kb, faces_back, nc))):
        gs, gd = _face_edges(np.asarray(given, np.int64).reshape(-1, 3))
        present = set(unique_keys(_edge_keys(gs, gd, W)).tolist())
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

            out.append(np.asarray(_subdivide([int(x) for x in fc], pts, pos, new_vertex,
                                             lift=(tent if sd == 0 else -tent) * h),
                                  np.int64).reshape(-1, 3))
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
    stats = {"rows": rows, "rows_mean": float(st.rows.mean()), "rows_capped": int((st.rows >= max_rows).sum()),
             "dmax": dmax, "edge_length": h, "boundary_loops": loops, "boundary_vertices": int(nb),
             "grid_faces": int(len(T)), "pinch_copies": int(nc - len(unique_keys(T))),
             "filled_front": int(filled_f.sum()), "filled_back": int(filled_b.sum()),
             "min_gap": g_min, "thickened_pixels": thickened, "rim_bulge_mean": float(st.bulge.mean()),
             "strip_vertices": int(len(st.V)), "tear_vertices": int(n_tear),
             "tears": tear_stats, "handles": handle_stats, "vertices": int(len(V)), "faces": int(len(F))}
    return Closed(V=V, F=F, interpolated=np.concatenate(interp_parts), side=np.concatenate(side_parts),
                  pix=np.concatenate(pix_parts), rows=rows, stats=stats)


def _count_loops(bs: np.ndarray, bd: np.ndarray, n: int) -> int:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    verts, inv = unique_inverse(np.concatenate([bs, bd]))
    k = len(bs)
    g = coo_matrix((np.ones(k), (inv[:k], inv[k:])), shape=(len(verts), len(verts)))
    return int(connected_components(g, directed=False)[0])

