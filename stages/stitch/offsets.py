"""One depth offset per region of each map, fitted to the evidence (offset only: the shape
inside a region stays BiNI's).

Normal integration (paper eq. 3) leaves each region of each map (:mod:`.regions`) with a free
constant. With ``c_f[r]`` for front region r and ``c_b[s]`` for back region s, three kinds of
evidence are written as residuals, all linear in the offsets, and the sum of their absolute
values (weighted) is minimised by iteratively reweighted least squares::

    silhouette  (every contour pixel i, front region r, back region s)
                c_f[r] - c_b[s] + (rim_f(i) - rim_b(i))                  weight w_s
                front and back meet at the rim (rim heights: :func:`.align.rim_heights`), as
                ECON's d-BiNI couples the two maps
    prior       (every pixel with a body prior)
                (c_f[r] + c_b[s]) / 2 + (z_f + z_b) / 2 - (p_f + p_b) / 2    weight w_p
                the mid-surface matches the body's: clothing thickens a body about as much in
                front as behind; an L1 fit is a median, so loose garments on a minority of
                pixels do not count
    layered     (every pixel whose body ray passes through two parts of the body with at least
                ``layered_gap`` of empty space between them: a leg behind a leg seen from the
                side, an arm held away from the body)
                c_f[r] + z_f - (p_f + t)   and   c_b[s] + z_b - (p_b - t)         weight w_p each
                the front map sees the nearer part and the back map the farther one, so each
                follows its own part of the body instead of the mid-surface (which would put
                both halfway; t: the clothing, ``layered_cloth``); the silhouette residuals
                next to such pixels (within
                ``layered_rim`` pixels) are dropped, as the two maps there belong to different
                limbs and do not meet
    contact     (every grid edge between two regions of one map)
                c[r1] - c[r2]                                              weight w_c
                a region keeps the step BiNI gave it unless the other evidence outweighs it

Without a body prior nothing fixes the common constant of all offsets; it comes from the
camera: ``prepare`` frames the subject's box centred on the camera-frame origin
(:meth:`pipeline.camera.Camera.look_from_front`), so the front's highest and the back's lowest
point are put symmetrically about z = 0 (``center="box"``).

Each residual's weight is divided by max(|r|, delta) every iteration, the usual IRLS for an L1
fit, with delta halved from a pixel size down to a hundredth of one; a tiny ridge keeps the
system regular when a region has no evidence.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class OffsetFit:
    """The result of :func:`fit_offsets`.

    Attributes
    ----------
    front, back : (nf,), (nb,) float64   offset of each front / back region
    iterations : int
    terms : dict                          per kind of evidence: count, total weight, median |residual| after
    """

    front: np.ndarray
    back: np.ndarray
    iterations: int
    terms: dict


def _check(name, a, shape, kind):
    a = np.asarray(a)
    if a.shape != shape:
        raise ValueError(f"{name} must be {shape} like the front heights, got {a.shape}")
    if kind == "float" and not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"{name} must be float, got {a.dtype}")
    if kind == "int" and not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{name} must be int, got {a.dtype}")
    return a


def region_contacts(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of regions of one label map that touch, one row per touching grid edge
    (4-neighbours): (r1, r2) with r1 < r2, two (k,) int64 arrays."""
    lab = np.asarray(labels)
    pairs = []
    for a, b in ((lab[:, :-1], lab[:, 1:]), (lab[:-1, :], lab[1:, :])):
        sel = (a >= 0) & (b >= 0) & (a != b)
        pairs.append(np.stack([np.minimum(a[sel], b[sel]), np.maximum(a[sel], b[sel])], axis=1))
    P = np.concatenate(pairs) if pairs else np.zeros((0, 2), np.int64)
    return P[:, 0].astype(np.int64), P[:, 1].astype(np.int64)


def pair_normal_equations(c1: np.ndarray, c2: np.ndarray, v1: np.ndarray, v2: np.ndarray, b: np.ndarray,
                          w: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Weighted normal equations ``(A^T W A, A^T W b)`` of residuals with two terms each,
    ``r_i = v1_i x[c1_i] + v2_i x[c2_i] - b_i``, by accumulation (no sparse matrix products:
    :func:`fit_offsets` forms them once per IRLS iteration over ~10^5 residuals).

    Parameters
    ----------
    c1, c2 : (m,) int in [0, n)      the two unknowns of each residual (may coincide)
    v1, v2 : (m,) float              their coefficients
    b, w : (m,) float                right-hand side and weight of each residual
    n : int                          number of unknowns

    Returns
    -------
    N : (n, n) float64, y : (n,) float64
    """
    c1, c2 = np.asarray(c1, np.int64), np.asarray(c2, np.int64)
    wv1, wv2 = w * v1, w * v2
    N = (np.bincount(c1 * n + c1, wv1 * v1, n * n) + np.bincount(c2 * n + c2, wv2 * v2, n * n)
         + np.bincount(c1 * n + c2, wv1 * v2, n * n) + np.bincount(c2 * n + c1, wv2 * v1, n * n)).reshape(n, n)
    y = np.bincount(c1, wv1 * b, n) + np.bincount(c2, wv2 * b, n)
    return N, y


def pair_normal_equations_reference(c1, c2, v1, v2, b, w, n):
    """:func:`pair_normal_equations` through a scipy sparse matrix (the slow, obvious way)."""
    import scipy.sparse as sp

    m = len(b)
    rows = np.concatenate([np.arange(m), np.arange(m)])
    A = sp.csr_matrix((np.concatenate([v1, v2]), (rows, np.concatenate([c1, c2]))), shape=(m, n))
    AtW = A.T.multiply(w)
    return (AtW @ A).toarray(), np.asarray(AtW @ b).ravel()


def fit_offsets(height_front: np.ndarray, height_back: np.ndarray, labels_front: np.ndarray,
                labels_back: np.ndarray, rim_pixels: np.ndarray, rim_front: np.ndarray, rim_back: np.ndarray,
                pixel: float, prior_front: np.ndarray | None = None, prior_back: np.ndarray | None = None,
                w_silhouette: float = 1.0, w_prior: float = 0.1, w_contact: float = 1.0,
                center: str = "box", iterations: int = 60, prior_share: float = 1.0,
                gap_near: np.ndarray | None = None, gap_far: np.ndarray | None = None,
                layered_gap: float = 0.0, layered_rim: int = 0, layered_cloth: float = 0.0) -> OffsetFit:
    """Robust offsets of every region of both maps (module docstring).

    Parameters
    ----------
    height_front, height_back : (H, W) float   camera-frame z of each map, NaN outside
    labels_front, labels_back : (H, W) int     regions (0..n-1, -1 outside), :func:`.regions.depth_regions`
    rim_pixels : (k,) int                      flat indices of the contour pixels of the common mask
    rim_front, rim_back : (k,) float           the maps' rim heights there (:func:`.align.rim_heights`)
    pixel : float                              pixel footprint (the scale of the IRLS floor)
    prior_front, prior_back : (H, W) float or None   the body prior's heights, NaN off the body
    w_silhouette, w_prior, w_contact : float   weight of one residual of each kind
    center : "box" or "none"                   without a prior: centre the z range on 0, or keep
                                               the largest front region's offset at 0
    iterations : int                           IRLS iterations at most
    prior_share : float in [0, 1]              with a prior and ``center="box"``: the prior's share
                                               of the common constant, the box centre's being the
                                               rest. 1: the prior's (a given body); 0: the box
                                               centre's, the prior fixing the regions' relative
                                               offsets only (a body fitted to a photo, whose depth
                                               is the fit's guess); in between, a blend of the two
    gap_near, gap_far : (H, W) float or None   heights where the body ray's largest gap begins
                                               and ends (:func:`stages.common.layers.largest_gap`),
                                               NaN without one; with the prior only
    layered_gap : float                        a gap at least this long (heights' units) makes a
                                               pixel layered (module docstring); 0: none is
    layered_rim : int                          silhouette residuals within this many pixels of a
                                               layered pixel are dropped
    layered_cloth : float                      a layered pixel's front lies this far in front of
                                               the body's first entry, its back as far behind the
                                               last exit (the clothing; heights' units)

    Returns
    -------
    OffsetFit
    """

    hf = _check("height_front", height_front, np.shape(height_front), "float").astype(np.float64)
    shape = hf.shape
    hb = _check("height_back", height_back, shape, "float").astype(np.float64)
    lf = _check("labels_front", labels_front, shape, "int").astype(np.int64)
    lb = _check("labels_back", labels_back, shape, "int").astype(np.int64)
    if center not in ("box", "none"):
        raise ValueError(f"center must be 'box' or 'none', got {center!r}")
    nf, nb = int(lf.max()) + 1, int(lb.max()) + 1
    if nf < 1 or nb < 1:
        raise ValueError(f"both maps need at least one region, got {nf} front and {nb} back")
    n = nf + nb
    rows_i, rows_j, vals, rhs, wts, kinds = [], [], [], [], [], []

    def add(kind, cols_vals, b, w):
        m = len(b)
        if m == 0:
            return
        start = sum(len(x) for x in rhs)
        for col, val in cols_vals:
            rows_i.append(start + np.arange(m))
            rows_j.append(col)
            vals.append(np.broadcast_to(val, (m,)).astype(np.float64))
        rhs.append(np.asarray(b, np.float64))
        wts.append(np.full(m, w, np.float64))
        kinds.append(np.full(m, kind))

    have_prior = prior_front is not None and prior_back is not None
    layered = np.zeros(shape, bool)
    if have_prior and gap_near is not None and gap_far is not None and layered_gap > 0:
        gn = _check("gap_near", gap_near, shape, "float").astype(np.float64)
        gf = _check("gap_far", gap_far, shape, "float").astype(np.float64)
        with np.errstate(invalid="ignore"):
            layered = np.isfinite(gn) & np.isfinite(gf) & (gn - gf >= layered_gap)
    # silhouette: c_f[r] - c_b[s] = rim_b - rim_f
    pix = np.asarray(rim_pixels, np.int64)
    rf_, rb_ = lf.ravel()[pix], lb.ravel()[pix]
    okr = (rf_ >= 0) & (rb_ >= 0) & np.isfinite(rim_front) & np.isfinite(rim_back)
    if layered.any() and len(pix):
        from scipy import ndimage as ndi

        near = ndi.binary_dilation(layered, iterations=max(int(layered_rim), 0)) if layered_rim > 0 else layered
        okr &= ~near.ravel()[pix]
    add("silhouette", [(rf_[okr], 1.0), (nf + rb_[okr], -1.0)],
        np.asarray(rim_back)[okr] - np.asarray(rim_front)[okr], w_silhouette)
    if have_prior:
        pf = _check("prior_front", prior_front, shape, "float").astype(np.float64)
        pb = _check("prior_back", prior_back, shape, "float").astype(np.float64)
        ok = np.isfinite(pf) & np.isfinite(pb) & np.isfinite(hf) & np.isfinite(hb) & (lf >= 0) & (lb >= 0)
        have_prior = bool(ok.any())
        if have_prior:
            mid, lay = ok & ~layered, ok & layered
            add("prior", [(lf[mid], 0.5), (nf + lb[mid], 0.5)], ((pf + pb) - (hf + hb))[mid] / 2, w_prior)
            # one unknown each: written as two halves of it, as every residual has two terms
            add("layered", [(lf[lay], 0.5), (lf[lay], 0.5)], (pf + layered_cloth - hf)[lay], w_prior)
            add("layered", [(nf + lb[lay], 0.5), (nf + lb[lay], 0.5)], (pb - layered_cloth - hb)[lay], w_prior)
    for lab, off in ((lf, 0), (lb, nf)):
        a, b = region_contacts(lab)
        add("contact", [(off + a, 1.0), (off + b, -1.0)], np.zeros(len(a)), w_contact)
    if not rhs:
        return OffsetFit(np.zeros(nf), np.zeros(nb), 0, {})
    # every residual has exactly two terms: r = v1 x[c1] + v2 x[c2] - b
    b = np.concatenate(rhs)
    c1, c2 = np.concatenate(rows_j[0::2]), np.concatenate(rows_j[1::2])
    v1, v2 = np.concatenate(vals[0::2]), np.concatenate(vals[1::2])
    w0 = np.concatenate(wts)
    kind = np.concatenate(kinds)
    # gauge: a ridge towards 0 on every offset (tiny; with a prior the prior fixes the constant)
    ridge = 1e-6 * max(float(w0.sum()), 1.0) / n
    x = np.zeros(n)
    it = 0
    for it in range(1, iterations + 1):
        # the floor under |r| shrinks from a pixel to a hundredth of one: a Huber fit first,
        # then ever closer to the L1 fit (a fixed floor leaves a bias where one kind of
        # evidence sits inside the floor and another outside it)
        delta = float(pixel) * max(0.5 ** (it - 1), 0.01)
        r = v1 * x[c1] + v2 * x[c2] - b
        w = w0 / np.maximum(np.abs(r), delta)
        N, y = pair_normal_equations(c1, c2, v1, v2, b, w, n)
        x_new = np.linalg.solve(N + ridge * np.eye(n), y)
        done = delta <= 0.01 * pixel and np.max(np.abs(x_new - x)) < 1e-4 * pixel
        x = x_new
        if done:
            break
    cf, cb = x[:nf].copy(), x[nf:].copy()
    if not 0.0 <= prior_share <= 1.0:
        raise ValueError(f"prior_share must be in [0, 1], got {prior_share}")
    if (not have_prior or prior_share < 1.0) and center == "box":
        top = np.nanmax(hf + np.where(lf >= 0, cf[np.maximum(lf, 0)], np.nan))
        bottom = np.nanmin(hb + np.where(lb >= 0, cb[np.maximum(lb, 0)], np.nan))
        s = -(top + bottom) / 2 * ((1.0 - prior_share) if have_prior else 1.0)
        cf, cb = cf + s, cb + s
    elif not have_prior:
        s = -cf[0]
        cf, cb = cf + s, cb + s
    xc = np.concatenate([cf, cb])
    r = v1 * xc[c1] + v2 * xc[c2] - b
    terms = {}
    for k in ("silhouette", "prior", "layered", "contact"):
        sel = kind == k
        if sel.any():
            terms[k] = {"count": int(sel.sum()), "weight": float(w0[sel].sum()),
                        "median_abs_residual": float(np.median(np.abs(r[sel])))}
    return OffsetFit(front=cf, back=cb, iterations=it, terms=terms)
