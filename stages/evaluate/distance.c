/* Point-to-triangle-mesh distances, compiled (see stages/evaluate/distance.py).
 *
 * closest_d2() is closest_points_on_triangles() of distance.py for one (point, triangle) pair,
 * operation for operation: the same Voronoi-region tests of Ericson (Real-Time Collision
 * Detection, 5.1.5) in the same priority order, the same divisions guarded by "den != 0", the
 * same zero-area test and the same three-segment fallback; compiled with -ffp-contract=off (no
 * fused multiply-adds), so each squared distance is the one numpy computes, bit for bit.
 *
 * ring_min_d2(): the fan search of distance.ring_distance (the triangles incident to each point's
 * k nearest vertices, given), the smallest squared distance per point.
 *
 * A bounding-volume hierarchy for the exact search of distance.point_mesh_distance:
 *
 *   bvh_build()    nodes over the triangles: the triangles sorted along the Morton curve of
 *                  their centroids and halved recursively (a linear BVH: a sort, no split
 *                  search), leaves of at most LEAF triangles; node i has a box
 *                  (lo, hi) and either two children (left = i + 1, right = child[i]) or a
 *                  range [start, start + count) of the permutation `order`;
 *   bvh_nearest()  per point: depth-first, nearer child first, a subtree skipped when the
 *                  squared distance to its box exceeds the best squared distance so far (the
 *                  box bound shrunk by a relative 1e-12 so that rounding never skips the true
 *                  nearest triangle); ties go to the smallest triangle index, so the answer
 *                  does not depend on the traversal order.
 *
 * grid_cells(), grid_knn(): the k nearest vertices of each point by a uniform grid (for the fan
 * search; distance.nearest_vertices checks ties against the k-d tree).
 *
 * Every function is pure: arrays in, arrays out, no allocation that outlives the call.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#define LEAF 4
#define STACK 128

/* the dot products of closest_points_on_triangles: numpy's einsum("ij,ij->i") on contiguous
 * (k, 3) arrays sums (x0 y0 + x2 y2) + x1 y1 (numpy 2.4 here; measured); matching its order keeps
 * the closest points bitwise equal, which the tests check to rounding only */
static inline double dot3(const double *a, const double *b) {
    return (a[0] * b[0] + a[2] * b[2]) + a[1] * b[1];
}

static inline double sdiv(double num, double den) { return den != 0.0 ? num / den : 0.0; }

/* closest point of segment a b to p (a point when a == b), as _closest_on_segments */
static inline void seg_closest(const double *p, const double *a, const double *b, double *q) {
    double ab[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]};
    double ap[3] = {p[0] - a[0], p[1] - a[1], p[2] - a[2]};
    double L = dot3(ab, ab);
    double t = L > 0.0 ? dot3(ap, ab) / L : 0.0;
    t = t < 0.0 ? 0.0 : (t > 1.0 ? 1.0 : t);
    q[0] = a[0] + ab[0] * t;
    q[1] = a[1] + ab[1] * t;
    q[2] = a[2] + ab[2] * t;
}

/* squared distance summed in order, as numpy's ((p - q) ** 2).sum(-1) */
static inline double d2of(const double *p, const double *q) {
    double e0 = p[0] - q[0], e1 = p[1] - q[1], e2 = p[2] - q[2];
    return (e0 * e0 + e1 * e1) + e2 * e2;
}

/* squared distance from p to triangle (a, b, c); the closest point in q */
static double closest_d2(const double *p, const double *a, const double *b, const double *c, double *q) {
    double ab[3], ac[3], ap[3], bp[3], cp[3];
    for (int j = 0; j < 3; j++) {
        ab[j] = b[j] - a[j];
        ac[j] = c[j] - a[j];
        ap[j] = p[j] - a[j];
        bp[j] = p[j] - b[j];
        cp[j] = p[j] - c[j];
    }
    /* zero-area triangles first (the region tests divide 0 by 0 there): nearest of 3 edges */
    double n[3] = {ab[1] * ac[2] - ab[2] * ac[1], ab[2] * ac[0] - ab[0] * ac[2], ab[0] * ac[1] - ab[1] * ac[0]};
    double sab = dot3(ab, ab), sac = dot3(ac, ac);
    double scale = sab > sac ? sab : sac;
    if (isnan(sab) || isnan(sac)) scale = NAN;
    if (dot3(n, n) <= 1e-24 * scale * scale) {
        double q1[3], q2[3], q3[3];
        seg_closest(p, a, b, q1);
        seg_closest(p, b, c, q2);
        seg_closest(p, c, a, q3);
        double e1 = d2of(p, q1), e2 = d2of(p, q2), e3 = d2of(p, q3);
        const double *best = q1;
        double eb = e1;
        if (e2 < eb) { best = q2; eb = e2; }
        if (e3 < eb) { best = q3; }
        q[0] = best[0]; q[1] = best[1]; q[2] = best[2];
        return d2of(p, q);
    }
    double d1 = dot3(ab, ap), d2 = dot3(ac, ap);
    double d3 = dot3(ab, bp), d4 = dot3(ac, bp);
    double d5 = dot3(ab, cp), d6 = dot3(ac, cp);
    double va = d3 * d6 - d5 * d4;
    double vb = d5 * d2 - d1 * d6;
    double vc = d1 * d4 - d3 * d2;
    if (d1 <= 0.0 && d2 <= 0.0) {                               /* vertex A */
        q[0] = a[0]; q[1] = a[1]; q[2] = a[2];
    } else if (d3 >= 0.0 && d4 <= d3) {                         /* vertex B */
        q[0] = b[0]; q[1] = b[1]; q[2] = b[2];
    } else if (vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0) {           /* edge AB */
        double t = sdiv(d1, d1 - d3);
        for (int j = 0; j < 3; j++) q[j] = a[j] + ab[j] * t;
    } else if (d6 >= 0.0 && d5 <= d6) {                         /* vertex C */
        q[0] = c[0]; q[1] = c[1]; q[2] = c[2];
    } else if (vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0) {           /* edge AC */
        double t = sdiv(d2, d2 - d6);
        for (int j = 0; j < 3; j++) q[j] = a[j] + ac[j] * t;
    } else if (va <= 0.0 && d4 - d3 >= 0.0 && d5 - d6 >= 0.0) { /* edge BC */
        double t = sdiv(d4 - d3, (d4 - d3) + (d5 - d6));
        for (int j = 0; j < 3; j++) q[j] = b[j] + (c[j] - b[j]) * t;
    } else {                                                    /* face */
        double s = va + vb + vc;
        double v = sdiv(vb, s), w = sdiv(vc, s);
        for (int j = 0; j < 3; j++) q[j] = a[j] + ab[j] * v + ac[j] * w;
    }
    return d2of(p, q);
}

/* (k, 3) points P[i] against triangles (A[i], B[i], C[i]): closest points Q and squared distances */
void closest_pairs(int64_t k, const double *P, const double *A, const double *B, const double *C,
                   double *Q, double *D2) {
    for (int64_t i = 0; i < k; i++)
        D2[i] = closest_d2(P + 3 * i, A + 3 * i, B + 3 * i, C + 3 * i, Q + 3 * i);
}

/* ring search: for point i, the triangles fan_idx[fan_ptr[v] .. fan_ptr[v + 1]) of each of its k
 * nearest vertices v = nn[i * k + j], each triangle once (stamp: (m,) work space, any content on
 * entry, point indices on exit); out[i] = the smallest squared distance (inf when none) */
void ring_min_d2(int64_t n, const double *P, const double *V, const int64_t *F, int64_t k,
                 const int64_t *nn, const int64_t *fan_ptr, const int64_t *fan_idx, int64_t *stamp, int64_t m,
                 double *out) {
    for (int64_t f = 0; f < m; f++) stamp[f] = -1;
    for (int64_t i = 0; i < n; i++) {
        const double *p = P + 3 * i;
        double best = INFINITY, q[3];
        for (int64_t j = 0; j < k; j++) {
            int64_t v = nn[i * k + j];
            for (int64_t s = fan_ptr[v]; s < fan_ptr[v + 1]; s++) {
                int64_t fi = fan_idx[s];
                if (stamp[fi] == i) continue;
                stamp[fi] = i;
                const int64_t *f = F + 3 * fi;
                double d = closest_d2(p, V + 3 * f[0], V + 3 * f[1], V + 3 * f[2], q);
                if (d < best) best = d;
            }
        }
        out[i] = best;
    }
}

/* ------------------------------------------------------------------ BVH */
typedef struct {
    const double *T;
    int64_t *order;
    double *lo, *hi;
    int64_t *child, *start, *count;
    int64_t used;
} build_t;

/* node over [s, e) of the permutation: halves of the Morton order (no split search), boxes
 * bottom-up (a leaf's from its triangles' corners, a parent's the union of its children's) */
static int64_t build_node(build_t *B, int64_t s, int64_t e) {
    int64_t id = B->used++;
    double *lo = B->lo + 3 * id, *hi = B->hi + 3 * id;
    if (e - s <= LEAF) {
        for (int j = 0; j < 3; j++) { lo[j] = INFINITY; hi[j] = -INFINITY; }
        for (int64_t i = s; i < e; i++) {
            const double *t = B->T + 9 * B->order[i];
            for (int c = 0; c < 3; c++)
                for (int j = 0; j < 3; j++) {
                    double x = t[3 * c + j];
                    if (x < lo[j]) lo[j] = x;
                    if (x > hi[j]) hi[j] = x;
                }
        }
        B->child[id] = -1;
        B->start[id] = s;
        B->count[id] = e - s;
        return id;
    }
    int64_t mid = s + (e - s) / 2;
    B->start[id] = s;
    B->count[id] = 0;
    int64_t l = build_node(B, s, mid);     /* = id + 1 */
    int64_t r = build_node(B, mid, e);
    B->child[id] = r;
    for (int j = 0; j < 3; j++) {
        lo[j] = B->lo[3 * l + j] < B->lo[3 * r + j] ? B->lo[3 * l + j] : B->lo[3 * r + j];
        hi[j] = B->hi[3 * l + j] > B->hi[3 * r + j] ? B->hi[3 * l + j] : B->hi[3 * r + j];
    }
    return id;
}

/* the low 21 bits of x spread to every third bit */
static inline uint64_t spread3(uint64_t x) {
    x &= 0x1FFFFF;
    x = (x | x << 32) & 0x1F00000000FFFFULL;
    x = (x | x << 16) & 0x1F0000FF0000FFULL;
    x = (x | x << 8) & 0x100F00F00F00F00FULL;
    x = (x | x << 4) & 0x10C30C30C30C30C3ULL;
    x = (x | x << 2) & 0x1249249249249249ULL;
    return x;
}

/* m triangles T (m, 3, 3) -> nodes (at most max(1, m)): lo, hi (N, 3), child, start, count (N,),
 * order (m,). The triangles are put in the Morton (Z-order) order of their centroids (63-bit
 * codes over the centroids' box; stable LSD radix sort, so ties stay in index order:
 * deterministic), then halved recursively (leaves of 2..LEAF triangles, hence at most m nodes).
 * Returns the number of nodes, -1 when out of memory. Recursion depth ~ log2(m / LEAF). */
int64_t bvh_build(int64_t m, const double *T, int64_t *order, double *lo, double *hi, int64_t *child,
                  int64_t *start, int64_t *count) {
    if (m == 0) return 0;
    double blo[3] = {INFINITY, INFINITY, INFINITY}, bhi[3] = {-INFINITY, -INFINITY, -INFINITY};
    for (int64_t t = 0; t < m; t++)
        for (int j = 0; j < 3; j++) {
            double ce = (T[9 * t + j] + T[9 * t + 3 + j] + T[9 * t + 6 + j]) / 3.0;
            if (ce < blo[j]) blo[j] = ce;
            if (ce > bhi[j]) bhi[j] = ce;
        }
    uint64_t *key = (uint64_t *)malloc(2 * (size_t)m * sizeof(uint64_t));
    int64_t *tmp = (int64_t *)malloc((size_t)m * sizeof(int64_t));
    if (!key || !tmp) {
        free(key);
        free(tmp);
        return -1;
    }
    uint64_t *key2 = key + m;
    for (int64_t t = 0; t < m; t++) {
        uint64_t code = 0;
        for (int j = 0; j < 3; j++) {
            double ext = bhi[j] - blo[j];
            double ce = (T[9 * t + j] + T[9 * t + 3 + j] + T[9 * t + 6 + j]) / 3.0;
            double f = ext > 0 ? (ce - blo[j]) / ext : 0.0;
            code |= spread3((uint64_t)(f * 2097151.0)) << j;
        }
        key[t] = code;
        order[t] = t;
    }
    size_t cnt[256];
    for (int pass = 0; pass < 8; pass++) {
        int sh = 8 * pass;
        for (int b = 0; b < 256; b++) cnt[b] = 0;
        for (int64_t t = 0; t < m; t++) cnt[(key[t] >> sh) & 255]++;
        if (cnt[key[0] >> sh & 255] == (size_t)m) continue;      /* every key has this byte: nothing moves */
        size_t sum = 0;
        for (int b = 0; b < 256; b++) {
            size_t c = cnt[b];
            cnt[b] = sum;
            sum += c;
        }
        for (int64_t t = 0; t < m; t++) {
            size_t d = cnt[(key[t] >> sh) & 255]++;
            key2[d] = key[t];
            tmp[d] = order[t];
        }
        for (int64_t t = 0; t < m; t++) {
            key[t] = key2[t];
            order[t] = tmp[t];
        }
    }
    free(key);
    free(tmp);
    build_t B = {T, order, lo, hi, child, start, count, 0};
    build_node(&B, 0, m);
    return B.used;
}

static inline double box_d2(const double *p, const double *lo, const double *hi) {
    double s = 0.0;
    for (int j = 0; j < 3; j++) {
        double d = p[j] < lo[j] ? lo[j] - p[j] : (p[j] > hi[j] ? p[j] - hi[j] : 0.0);
        s += d * d;
    }
    return s * (1.0 - 1e-12);
}

/* nearest triangle of each of n points: face[i], d2[i] (squared distance); returns 0, or -1 when
 * the traversal stack overflowed (never for a tree built by bvh_build on < 2^100 triangles) */
int bvh_nearest(int64_t n, const double *P, const double *T, const double *lo, const double *hi,
                const int64_t *child, const int64_t *start, const int64_t *count, const int64_t *order,
                int64_t *face, double *d2) {
    int status = 0;
    for (int64_t i = 0; i < n; i++) {
        const double *p = P + 3 * i;
        double best = INFINITY, q[3];
        int64_t bf = -1;
        int64_t stack[STACK];
        double sd[STACK];
        int top = 0;
        stack[top] = 0;
        sd[top++] = box_d2(p, lo, hi);
        while (top > 0) {
            top--;
            int64_t nd = stack[top];
            if (sd[top] > best) continue;
            if (child[nd] < 0) {
                for (int64_t s = start[nd]; s < start[nd] + count[nd]; s++) {
                    int64_t t = order[s];
                    const double *tr = T + 9 * t;
                    double d = closest_d2(p, tr, tr + 3, tr + 6, q);
                    if (d < best || (d == best && t < bf)) {
                        best = d;
                        bf = t;
                    }
                }
                continue;
            }
            int64_t l = nd + 1, r = child[nd];
            double dl = box_d2(p, lo + 3 * l, hi + 3 * l), dr = box_d2(p, lo + 3 * r, hi + 3 * r);
            if (top + 2 > STACK) { status = -1; continue; }
            /* push the farther first, so the nearer is visited next */
            if (dl <= dr) {
                if (dr <= best) { stack[top] = r; sd[top++] = dr; }
                if (dl <= best) { stack[top] = l; sd[top++] = dl; }
            } else {
                if (dl <= best) { stack[top] = l; sd[top++] = dl; }
                if (dr <= best) { stack[top] = r; sd[top++] = dr; }
            }
        }
        face[i] = bf;
        d2[i] = best;
    }
    return status;
}

/* ------------------------------------------------------------------ k nearest vertices */
/* A uniform grid over the n points V: cells of side h over their box (at most ~2 points per cell
 * on average), points bucketed by cell (cell_start (ncell + 1,), cell_pts (n,)). grid_knn finds,
 * for each query, its k + 1 nearest points by rings of cells around the query's cell (a ring at
 * Chebyshev distance r is only reached while the (k + 1)-th best squared distance exceeds the
 * squared distance (r - 1) h to it), keeping the k + 1 best in order (ties: the smaller index
 * first). Squared distances are summed in order, (dx^2 + dy^2) + dz^2. */
int64_t grid_cells(int64_t n, const double *V, double h, const double *lo, const int64_t *dims,
                   int64_t *cell_start, int64_t *cell_pts) {
    int64_t nx = dims[0], ny = dims[1], nz = dims[2], ncell = nx * ny * nz;
    int64_t *cell = (int64_t *)malloc((size_t)(n > 0 ? n : 1) * sizeof(int64_t));
    if (!cell) return -1;
    for (int64_t c = 0; c <= ncell; c++) cell_start[c] = 0;
    for (int64_t i = 0; i < n; i++) {
        int64_t ix = (int64_t)((V[3 * i] - lo[0]) / h), iy = (int64_t)((V[3 * i + 1] - lo[1]) / h),
                iz = (int64_t)((V[3 * i + 2] - lo[2]) / h);
        ix = ix < 0 ? 0 : (ix >= nx ? nx - 1 : ix);
        iy = iy < 0 ? 0 : (iy >= ny ? ny - 1 : iy);
        iz = iz < 0 ? 0 : (iz >= nz ? nz - 1 : iz);
        cell[i] = (iz * ny + iy) * nx + ix;
        cell_start[cell[i] + 1]++;
    }
    for (int64_t c = 0; c < ncell; c++) cell_start[c + 1] += cell_start[c];
    int64_t *fill = (int64_t *)malloc((size_t)(ncell > 0 ? ncell : 1) * sizeof(int64_t));
    if (!fill) { free(cell); return -1; }
    for (int64_t c = 0; c < ncell; c++) fill[c] = cell_start[c];
    for (int64_t i = 0; i < n; i++) cell_pts[fill[cell[i]]++] = i;     /* increasing index per cell */
    free(fill);
    free(cell);
    return 0;
}

static inline void keep_best(int64_t kk, double *bd, int64_t *bi, double d, int64_t i) {
    /* insert (d, i) into the sorted best list (bd ascending, ties by index) if it belongs there */
    if (d > bd[kk - 1] || (d == bd[kk - 1] && i > bi[kk - 1])) return;
    int64_t j = kk - 1;
    while (j > 0 && (bd[j - 1] > d || (bd[j - 1] == d && bi[j - 1] > i))) {
        bd[j] = bd[j - 1];
        bi[j] = bi[j - 1];
        j--;
    }
    bd[j] = d;
    bi[j] = i;
}

/* m queries Q; out_i (m, kk), out_d (m, kk) squared distances, kk <= 64 and <= n */
int grid_knn(int64_t m, const double *Q, int64_t n, const double *V, double h, const double *lo,
             const int64_t *dims, const int64_t *cell_start, const int64_t *cell_pts, int64_t kk,
             int64_t *out_i, double *out_d) {
    if (kk > 64 || kk > n || kk < 1) return -1;
    int64_t nx = dims[0], ny = dims[1], nz = dims[2];
    int64_t rmax = nx > ny ? nx : ny;
    rmax = rmax > nz ? rmax : nz;
    for (int64_t q = 0; q < m; q++) {
        const double *p = Q + 3 * q;
        double bd[64];
        int64_t bi[64];
        for (int64_t j = 0; j < kk; j++) { bd[j] = INFINITY; bi[j] = INT64_MAX; }
        double fx = (p[0] - lo[0]) / h, fy = (p[1] - lo[1]) / h, fz = (p[2] - lo[2]) / h;
        int64_t cx = (int64_t)floor(fx), cy = (int64_t)floor(fy), cz = (int64_t)floor(fz);
        /* distance from the query to the grid box (0 inside): rings are counted from the nearest cell */
        int64_t ox = cx < 0 ? 0 : (cx >= nx ? nx - 1 : cx), oy = cy < 0 ? 0 : (cy >= ny ? ny - 1 : cy),
                oz = cz < 0 ? 0 : (cz >= nz ? nz - 1 : cz);
        for (int64_t r = 0; r <= rmax; r++) {
            /* every point in ring r lies at least (r - 1) h from the query, minus the query's offset
             * from its (clamped) cell, which is at most one cell: use (r - 1) h as the bound */
            if (r >= 2) {
                double bound = (double)(r - 1) * h;
                if (bound * bound > bd[kk - 1]) break;
            }
            for (int64_t iz = oz - r; iz <= oz + r; iz++) {
                if (iz < 0 || iz >= nz) continue;
                for (int64_t iy = oy - r; iy <= oy + r; iy++) {
                    if (iy < 0 || iy >= ny) continue;
                    int edge = (iz == oz - r || iz == oz + r || iy == oy - r || iy == oy + r);
                    for (int64_t ix = ox - r; ix <= ox + r; ix += (edge ? 1 : 2 * r > 0 ? 2 * r : 1)) {
                        if (ix < 0 || ix >= nx) continue;
                        int64_t c = (iz * ny + iy) * nx + ix;
                        for (int64_t s = cell_start[c]; s < cell_start[c + 1]; s++) {
                            int64_t i = cell_pts[s];
                            double e0 = p[0] - V[3 * i], e1 = p[1] - V[3 * i + 1], e2 = p[2] - V[3 * i + 2];
                            keep_best(kk, bd, bi, (e0 * e0 + e1 * e1) + e2 * e2, i);
                        }
                        if (r == 0) break;
                    }
                }
            }
        }
        for (int64_t j = 0; j < kk; j++) {
            out_i[q * kk + j] = bi[j];
            out_d[q * kk + j] = bd[j];
        }
    }
    return 0;
}
