/* The intrinsic-Delaunay cotangent Laplacian of a closed, oriented, edge-manifold triangle mesh.
 *
 * What robust_laplacian.mesh_laplacian (Sharp & Crane 2020) computes, for the manifold case:
 *
 *   1. edge lengths l_e = |x_a - x_b|;
 *   2. mollification: eps = factor * mean(l_e) and, over every corner of every face with
 *      opposite edge c and the other two a, b,
 *          delta = max(0, max(l_c - l_a - l_b + eps));    l_e <- l_e + delta  (all edges)
 *      so that every triangle satisfies the triangle inequality by at least eps;
 *   3. intrinsic Delaunay flips: a FIFO queue holding every edge once; an edge whose weight
 *          w_e = (cot alpha + cot beta) / 2              (alpha, beta: the angles opposite e)
 *      is below -tol is flipped in its two triangles unfolded into the plane, and the four
 *      outer edges of the quad go to the back of the queue (if not in it already);
 *   4. the weak Laplacian of the intrinsic triangulation and its lumped mass
 *          L_ij = -sum of w_e over the edges e between i and j   (i != j; repeated edges add)
 *          L_ii = sum of w_e over the edges at i
 *          M_ii = sum of area(t) / 3 over the intrinsic triangles t at i.
 *
 * With edge lengths a = l_ij, b = l_jk, c = l_ki of triangle (i, j, k) the area is Heron's
 *     s = (a + b + c) / 2,  area = sqrt(max(0, s (s - a) (s - b) (s - c)))
 * and the cotangent of the angle at k (opposite the edge ij):
 *     cot = (b^2 + c^2 - a^2) / (4 area).
 *
 * robust_laplacian builds the "tufted cover" first (two copies of every face, front and back,
 * glued around each edge) and halves the cover's matrices; on a closed oriented manifold the
 * cover is two copies of the mesh (the back one reversed), which it flips in two different
 * orders. Both are done here, in robust_laplacian's orders and with its arithmetic (Heron's
 * formula from each face's first half-edge, the flipped length by laying out the quad, the
 * angular sort of the cover), so that L and M agree with it to rounding (~1e-16 of max |L|).
 *
 * The mesh is held as half-edges in face slots: half-edge h = 3 f + c runs from org[h] to
 * org[next(h)], next(h) = 3 f + (c + 1) % 3, tw[h] is the opposite half-edge, ed[h] its edge.
 * A flip rewrites the six slots of its two faces in place.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* Indices of half-edges, edges and vertices: 32 bits (the caller checks 3 m < 2^31), half
 * the memory traffic of 64. */
typedef int32_t ix;

#define NEXT(h) (3 * ((h) / 3) + ((h) % 3 + 1) % 3)
#define PREV(h) (3 * ((h) / 3) + ((h) % 3 + 2) % 3)

/* Heron's formula, clamped at zero for a (numerically) degenerate triangle. */
static double tri_area(double a, double b, double c)
{
    double s = 0.5 * (a + b + c);
    double q = s * (s - a) * (s - b) * (s - c);
    return sqrt(q > 0.0 ? q : 0.0);
}

/* The lengths of the three edges of the face of half-edge h, starting with h's own. */
static void face_lengths(const ix *ed, const double *len, int64_t h, double *a, double *b, double *c)
{
    *a = len[ed[h]];
    *b = len[ed[NEXT(h)]];
    *c = len[ed[PREV(h)]];
}

/* The area of the face of half-edge h, Heron's formula taken from the face's own first
 * half-edge fhe[f] (so the rounding does not depend on which half-edge asks). */
static double face_area(const ix *ed, const ix *fhe, const double *len, int64_t h)
{
    double a, b, c;
    face_lengths(ed, len, fhe[h / 3], &a, &b, &c);
    return tri_area(a, b, c);
}

/* Half the cotangent of the angle opposite half-edge h in its face (area: the faces' areas):
 *     (l_jk^2 + l_ki^2 - l_ij^2) / (4 area) / 2   for h = i -> j. */
static double half_cot(const ix *ed, const double *area, const double *len, int64_t h)
{
    double a, b, c;
    face_lengths(ed, len, h, &a, &b, &c);
    return (-a * a + b * b + c * c) / (4.0 * area[h / 3]) / 2.0;
}

/* w_e of the edge of half-edge h: the half cotangents of the angles opposite it in its two faces. */
static double edge_weight(const ix *ed, const ix *tw, const double *area, const double *len, int64_t h)
{
    return half_cot(ed, area, len, h) + half_cot(ed, area, len, tw[h]);
}

/* The third vertex C of a triangle laid out in the plane from A, B and the lengths |BC|, |CA|,
 * on the left of A -> B: with u the unit vector along A -> B and u' = u turned by +90 degrees,
 *     C = A + x u + y u',   x = (|AB|^2 - |BC|^2 + |CA|^2) / (2 |AB|),   y = 2 area / |AB|. */
static void layout_vertex(const double *A, const double *B, double lbc, double lca, double *C)
{
    double dx = B[0] - A[0], dy = B[1] - A[1];
    double lab = sqrt(dx * dx + dy * dy);
    double y = 2.0 * tri_area(lab, lbc, lca) / lab;
    double x = (lab * lab - lbc * lbc + lca * lca) / (2.0 * lab);
    double r = 1.0 / lab, ux = dx * r, uy = dy * r;
    C[0] = A[0] + x * ux + y * -uy;
    C[1] = A[1] + x * uy + y * ux;
}

/* Length of the other diagonal of the quad formed by the faces of h and of its twin t: the two
 * triangles unfolded into the plane (t's face first, its last side on the x axis), the distance
 * between the two vertices opposite the edge. The steps (and so the rounding) are those of
 * geometry-central's flipToDelaunay, so a flip gives robust_laplacian's length to the bit. */
static double flipped_length(const ix *ed, const ix *tw, const double *len, int64_t h)
{
    int64_t t = tw[h];
    double l02 = len[ed[h]], l01 = len[ed[NEXT(h)]], l12 = len[ed[PREV(h)]];
    double l23 = len[ed[NEXT(t)]], l30 = len[ed[PREV(t)]];
    double p3[2] = {0.0, 0.0}, p0[2] = {l30, 0.0}, p2[2], p1[2];
    layout_vertex(p3, p0, l02, l23, p2);
    layout_vertex(p2, p0, l01, l12, p1);
    return sqrt(p1[0] * p1[0] + p1[1] * p1[1]);
}

/* Flip the edge of half-edge h (faces A = (i, j, k) with h = i -> j, B = (j, i, l) with
 * t = tw[h] = j -> i) into k-l: A becomes (l, k, i) in the slots (h, hn, hp) and B (k, l, j)
 * in (t, tn, tp); the outer half-edges move  hp -> hn, tn -> hp, tp -> tn, hn -> tp.
 * ehe[e] names the half-edge that represents each edge e (which of the two sets the order in
 * which a flip queues its neighbours); an outer half-edge keeps that role where it moves, and
 * the flipped edge is represented by t (k -> l), the half-edge h turned by the flip; each face
 * is then read from its half-edge of the flipped edge (fhe: where Heron's formula starts).
 * i or j may have degree 2 (then k = l and the new edge is a loop at k); a vertex of degree 1
 * (h and t in the same face) is the caller's to refuse. */
static void flip(ix *org, ix *tw, ix *ed, ix *ehe, ix *fhe, int64_t h)
{
    int64_t t = tw[h];
    int64_t hn = NEXT(h), hp = PREV(h), tn = NEXT(t), tp = PREV(t);
    int64_t i = org[h], j = org[t], k = org[hp], l = org[tp];
    int64_t from[4] = {hp, tn, tp, hn}, to[4] = {hn, hp, tn, tp};
    int64_t otw[4], oed[4];
    int rep[4];
    for (int s = 0; s < 4; ++s) {
        otw[s] = tw[from[s]];
        oed[s] = ed[from[s]];
        rep[s] = ehe[oed[s]] == from[s];
    }
    org[h] = l; org[hn] = k; org[hp] = i;
    org[t] = k; org[tn] = l; org[tp] = j;
    tw[h] = t;
    tw[t] = h;
    for (int s = 0; s < 4; ++s) {
        int64_t x = otw[s];
        for (int r = 0; r < 4; ++r)      /* a twin among the moved half-edges moves too */
            if (x == from[r]) { x = to[r]; break; }
        tw[to[s]] = x;
        tw[x] = to[s];
        ed[to[s]] = oed[s];
        if (rep[s]) ehe[oed[s]] = to[s];
    }
    ehe[ed[h]] = t;
    fhe[h / 3] = h;
    fhe[t / 3] = t;
}

/* One sheet of the tufted cover: its half-edges in face slots, the edge each lies on and the
 * half-edge that represents each edge, the face slots' first half-edges, lengths, areas and
 * the flip queue (a ring of capacity ne; an edge is in it at most once). */
struct sheet {
    ix *org, *tw, *ed, *ehe, *fhe, *queue;
    double *len, *area;
    char *inq;
};

static int sheet_alloc(struct sheet *s, int64_t m, int64_t E)
{
    int64_t H = 3 * m;
    s->org = malloc(sizeof(ix) * H);
    s->tw = malloc(sizeof(ix) * H);
    s->ed = malloc(sizeof(ix) * H);
    s->ehe = malloc(sizeof(ix) * (E + 1));
    s->fhe = malloc(sizeof(ix) * (m + 1));
    s->queue = malloc(sizeof(ix) * (E + 1));
    s->len = malloc(sizeof(double) * (E + 1));
    s->area = malloc(sizeof(double) * (m + 1));
    s->inq = malloc(E + 1);
    return s->org && s->tw && s->ed && s->ehe && s->fhe && s->queue && s->len && s->area && s->inq;
}

static void sheet_free(struct sheet *s)
{
    free(s->org); free(s->tw); free(s->ed); free(s->ehe); free(s->fhe); free(s->queue);
    free(s->len); free(s->area); free(s->inq);
}

/* Flip the sheet to intrinsic Delaunay: pop an edge, flip it if w_e < -tol, queue the four
 * sides of the quad. Returns the number of flips; *refused counts the flips not done. */
static int64_t flip_to_delaunay(struct sheet *s, int64_t m, int64_t ne, double tol, int64_t *refused)
{
    int64_t head = 0, count = ne, flips = 0;
    for (int64_t f = 0; f < m; ++f) s->area[f] = face_area(s->ed, s->fhe, s->len, 3 * f);
    for (int64_t e = 0; e < ne; ++e) s->inq[e] = 1;
    while (count > 0) {
        int64_t e = s->queue[head];
        head = head + 1 == ne ? 0 : head + 1;
        count--;
        s->inq[e] = 0;
        int64_t h = s->ehe[e];
        if (!(edge_weight(s->ed, s->tw, s->area, s->len, h) < -tol)) continue;
        int64_t t = s->tw[h];
        /* a vertex of degree 1 (both half-edges in one face): no quad to flip in */
        if (s->tw[h] == NEXT(h) || s->tw[t] == NEXT(t)) { (*refused)++; continue; }
        double lnew = flipped_length(s->ed, s->tw, s->len, h);
        if (!isfinite(lnew)) { (*refused)++; continue; }
        flip(s->org, s->tw, s->ed, s->ehe, s->fhe, h);
        s->len[e] = lnew;
        s->area[h / 3] = face_area(s->ed, s->fhe, s->len, h);
        s->area[t / 3] = face_area(s->ed, s->fhe, s->len, t);
        flips++;
        /* the quad's sides, those of the represented half-edge's face first (ehe[e] = t) */
        int64_t around[4] = {s->ed[NEXT(t)], s->ed[PREV(t)], s->ed[NEXT(h)], s->ed[PREV(h)]};
        for (int q = 0; q < 4; ++q) {
            int64_t x = around[q];
            if (!s->inq[x]) {
                int64_t tail = head + count;
                s->queue[tail < ne ? tail : tail - ne] = (ix)x;
                count++;
                s->inq[x] = 1;
            }
        }
    }
    return flips;
}

/* x * (1 / |x|), the rounding of geometry-central's Vector3::normalize. */
static void normalize3(double *x)
{
    double r = 1.0 / sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2]);
    x[0] *= r; x[1] *= r; x[2] *= r;
}

static void cross3(const double *a, const double *b, double *c)
{
    c[0] = a[1] * b[2] - a[2] * b[1];
    c[1] = a[2] * b[0] - a[0] * b[2];
    c[2] = a[0] * b[1] - a[1] * b[0];
}

static double dot3(const double *a, const double *b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }

/* atan2(yl, xl) > atan2(yk, xk) for points within the unit disc. Clear of the x axis (where
 * atan2 jumps from pi to -pi) the half-planes decide, and within one half-plane the sign of
 * sin(angle_l - angle_k) = xk yl - yk xl; atan2 itself (its rounding: the reference's) decides
 * only where these are within 1e-9 of zero. */
static int angle_greater(double yl, double xl, double yk, double xk)
{
    const double tiny = 1e-9;
    if (fabs(yl) > tiny && fabs(yk) > tiny) {
        if ((yl > 0.0) != (yk > 0.0)) return yl > 0.0;
        double c = xk * yl - yk * xl;
        if (fabs(c) > tiny) return c > 0.0;
    }
    return atan2(yl, xl) > atan2(yk, xk);
}

/* How robust_laplacian's tufted cover orders the two faces at the edge i -> j (vertex k
 * opposite it in the face of that half-edge, l in the other face): by the angle of
 * (x_k - x_i) and (x_l - x_i) about the edge, in the basis u = (x_j - x_i) / |.|,
 * bx = (t x u) / |.|, by = (u x bx) / |.| with t = e_x, or e_y where |u_x| > 0.9, the larger
 * angle first. Returns 1 when l's face comes first. */
static int other_face_first(const double *V, int64_t i, int64_t j, int64_t k, int64_t l)
{
    const double *pi = V + 3 * i;
    double u[3], t[3] = {1.0, 0.0, 0.0}, bx[3], by[3], ok[3], ol[3];
    for (int c = 0; c < 3; ++c) {
        u[c] = V[3 * j + c] - pi[c];
        ok[c] = V[3 * k + c] - pi[c];
        ol[c] = V[3 * l + c] - pi[c];
    }
    normalize3(u);
    normalize3(ok);
    normalize3(ol);
    if (fabs(dot3(t, u)) > 0.9) { t[0] = 0.0; t[1] = 1.0; }
    cross3(t, u, bx);
    normalize3(bx);
    cross3(u, bx, by);
    normalize3(by);
    return angle_greater(dot3(by, ol), dot3(bx, ol), dot3(by, ok), dot3(bx, ok));
}

/* Add a sheet's weights into the rows of L (pos[v]: the next free entry of row v, whose first
 * entry, at start[v], is the diagonal). */
static void scatter(const struct sheet *s, int64_t ne, const ix *start, ix *pos, int32_t *col, double *val)
{
    for (int64_t e = 0; e < ne; ++e) {
        int64_t h = s->ehe[e], a = s->org[h], b = s->org[s->tw[h]];
        if (a == b) continue;                           /* a loop i-i: its terms cancel */
        double w = edge_weight(s->ed, s->tw, s->area, s->len, h);
        col[pos[a]] = (int32_t)b; val[pos[a]++] = -w;
        col[pos[b]] = (int32_t)a; val[pos[b]++] = -w;
        val[start[a]] += w;
        val[start[b]] += w;
    }
}

static void count_ends(const struct sheet *s, int64_t ne, ix *start)
{
    for (int64_t e = 0; e < ne; ++e) {
        int64_t a = s->org[s->ehe[e]], b = s->org[s->tw[s->ehe[e]]];
        if (a == b) continue;
        start[a + 1]++;
        start[b + 1]++;
    }
}

/* The intrinsic Delaunay Laplacian.
 *
 * The tufted cover of a closed oriented manifold is two sheets: the front (the faces as given)
 * and the back (each face reversed, (v1, v0, v2), read from v1). Both start from the same
 * lengths and are flipped alike, but in different orders: robust_laplacian numbers each edge's
 * two cover edges by the angular sort of its two faces (other_face_first), which puts the edge
 * in the first or the second half of each sheet's queue and picks the half-edge that
 * represents it. At a near-tie (|w_e| < tol) the two orders can keep different diagonals, and
 * in long flip chains they round differently (8.6e-9 of max |L| apart on a 127 k-vertex
 * person), so both sheets are flipped and, like robust_laplacian, L and M are their mean.
 *
 * In:  n vertices V (n x 3, row-major), m faces F (m x 3), the mollification factor (relative
 *      to the mean edge length) and the Delaunay tolerance tol on w_e.
 * Out: the CSR pattern of L (indptr n + 1, indices and data of capacity n + 6 m, columns sorted
 *      in each row, the diagonal included), mass (n), info[0] = nnz, info[1] = flips (both
 *      sheets), info[2] = edges, info[3] = flips refused (an edge at a vertex of degree 1, or a
 *      non-finite new length), and *delta = the mollification shift.
 * Returns 0; -1 when the mesh is not a closed, oriented, edge-manifold mesh without degenerate
 * faces (a directed edge used twice, or one without its reverse, or a repeated vertex in a
 * face); -2 when memory runs out. */
int64_t idt_laplacian(int64_t n, int64_t m, const double *V, const int64_t *F, double factor, double tol,
                      int32_t *indptr, int32_t *indices, double *data, double *mass, int64_t *info,
                      double *delta_out)
{
    int64_t H = 3 * m, E = H / 2, rc = 0;
    struct sheet fr = {0}, bk = {0};
    ix *start = calloc(n + 1, sizeof(ix)), *pos = calloc(n + 1, sizeof(ix));
    ix *out = malloc(sizeof(ix) * (H + 1)), *dst = malloc(sizeof(ix) * (H + 1));
    char *second = malloc(E + 1);
    if (!sheet_alloc(&fr, m, E) || !sheet_alloc(&bk, m, E) || !start || !pos || !out || !dst || !second) {
        rc = -2;
        goto done;
    }
    if (H % 2 != 0 || H >= INT32_MAX || n >= INT32_MAX) { rc = -1; goto done; }
    ix *org = fr.org, *tw = fr.tw, *ed = fr.ed;

    /* half-edges by origin vertex (counting sort), each with its head in dst[]; a repeated
     * head among a vertex's half-edges is a directed edge used twice (non-manifold or flipped
     * faces); then each half-edge's twin is the half-edge of its head pointing back */
    for (int64_t f = 0; f < m; ++f) {
        fr.fhe[f] = bk.fhe[f] = (ix)(3 * f);
        if (F[3 * f] == F[3 * f + 1] || F[3 * f + 1] == F[3 * f + 2] || F[3 * f + 2] == F[3 * f]) { rc = -1; goto done; }
    }
    for (int64_t h = 0; h < H; ++h) {
        org[h] = (ix)F[h];
        tw[h] = -1;
        start[org[h] + 1]++;
    }
    for (int64_t v = 0; v < n; ++v) start[v + 1] += start[v];
    memcpy(pos, start, sizeof(ix) * (n + 1));
    for (int64_t h = 0; h < H; ++h) {
        int64_t p = pos[org[h]]++;
        out[p] = (ix)h;
        dst[p] = (ix)F[NEXT(h)];
    }
    for (int64_t v = 0; v < n; ++v)
        for (int64_t p = start[v]; p < start[v + 1]; ++p)
            for (int64_t q = p + 1; q < start[v + 1]; ++q)
                if (dst[p] == dst[q]) { rc = -1; goto done; }
    for (int64_t h = 0; h < H; ++h) {
        if (tw[h] >= 0) continue;
        int64_t a = org[h], b = F[NEXT(h)];
        for (int64_t p = start[b]; p < start[b + 1]; ++p)
            if (dst[p] == a) { tw[h] = out[p]; tw[out[p]] = (ix)h; break; }
        if (tw[h] < 0) { rc = -1; goto done; }   /* a boundary edge */
    }

    /* edges numbered by first appearance (face by face, corner by corner): the half-edge seen
     * first represents the edge; lengths, and their sum for the mean */
    int64_t ne = 0;
    double sum = 0.0;
    for (int64_t h = 0; h < H; ++h) ed[h] = -1;
    for (int64_t h = 0; h < H; ++h) {
        if (ed[h] >= 0) continue;
        if (ne >= E) { rc = -1; goto done; }
        ed[h] = ed[tw[h]] = (ix)ne;
        fr.ehe[ne] = (ix)h;
        const double *p = V + 3 * org[h], *q = V + 3 * org[tw[h]];
        double dx = p[0] - q[0], dy = p[1] - q[1], dz = p[2] - q[2];
        fr.len[ne] = sqrt(dx * dx + dy * dy + dz * dz);
        sum += fr.len[ne];
        ne++;
    }

    /* mollification: the shift that gives every corner's triangle inequality a margin eps */
    double eps = factor * (sum / (double)ne), delta = 0.0;
    for (int64_t h = 0; h < H; ++h) {
        double a, b, c;
        face_lengths(ed, fr.len, h, &a, &b, &c);
        double d = c - a - b + eps;
        if (d > delta) delta = d;
    }
    if (delta > 0.0)
        for (int64_t e = 0; e < ne; ++e) fr.len[e] += delta;
    *delta_out = delta;

    /* the back sheet: front slot 3 f + c holds back slot 3 f + back[c], reversed (its tail is
     * the front half-edge's head); twins and edges carry over */
    static const int back[3] = {0, 2, 1};
    for (int64_t h = 0; h < H; ++h) {
        int64_t hb = 3 * (h / 3) + back[h % 3], tb = 3 * (tw[h] / 3) + back[tw[h] % 3];
        bk.org[hb] = org[NEXT(h)];
        bk.tw[hb] = (ix)tb;
        bk.ed[hb] = ed[h];
    }
    memcpy(bk.len, fr.len, sizeof(double) * ne);

    /* each sheet's queue: the edges whose faces sort first-face-first, then the others (the
     * back sheet the other way round); the front is represented by the half-edge of the face
     * sorted first, the back by the copy of the half-edge seen first */
    int64_t nfirst = 0;
    for (int64_t e = 0; e < ne; ++e) {
        int64_t a = fr.ehe[e], b = tw[a];
        second[e] = (char)other_face_first(V, org[a], org[b], org[PREV(a)], org[PREV(b)]);
        nfirst += !second[e];
        bk.ehe[e] = (ix)(3 * (a / 3) + back[a % 3]);
        if (second[e]) fr.ehe[e] = (ix)b;
    }
    for (int64_t e = 0, i = 0, j = nfirst, ib = 0, jb = ne - nfirst; e < ne; ++e) {
        if (!second[e]) { fr.queue[i++] = (ix)e; bk.queue[jb++] = (ix)e; }
        else { fr.queue[j++] = (ix)e; bk.queue[ib++] = (ix)e; }
    }

    int64_t refused = 0;
    int64_t flips = flip_to_delaunay(&fr, m, ne, tol, &refused);
    flips += flip_to_delaunay(&bk, m, ne, tol, &refused);

    /* lumped mass: a third of each intrinsic triangle's area to each of its corners, the mean
     * of the two sheets */
    for (int64_t v = 0; v < n; ++v) mass[v] = 0.0;
    for (int sh = 0; sh < 2; ++sh) {
        const struct sheet *s = sh ? &bk : &fr;
        for (int64_t f = 0; f < m; ++f) {
            double A3 = s->area[f] / 3.0;
            mass[s->org[3 * f]] += A3;
            mass[s->org[3 * f + 1]] += A3;
            mass[s->org[3 * f + 2]] += A3;
        }
    }
    for (int64_t v = 0; v < n; ++v) mass[v] *= 0.5;

    /* L in CSR: each row holds its diagonal and one entry per edge end of either sheet, then
     * each row is sorted by column, repeated columns are summed, and the whole halved */
    for (int64_t v = 0; v <= n; ++v) start[v] = 0;
    count_ends(&fr, ne, start);
    count_ends(&bk, ne, start);
    for (int64_t v = 0; v < n; ++v) start[v + 1] += start[v] + 1;
    for (int64_t v = 0; v < n; ++v) {
        pos[v] = start[v] + 1;
        indices[start[v]] = (int32_t)v;
        data[start[v]] = 0.0;
    }
    scatter(&fr, ne, start, pos, indices, data);
    scatter(&bk, ne, start, pos, indices, data);
    int64_t nnz = 0;
    indptr[0] = 0;
    for (int64_t v = 0; v < n; ++v) {
        int64_t s0 = start[v], s1 = start[v + 1];
        for (int64_t p = s0 + 1; p < s1; ++p) {          /* insertion sort: rows hold ~13 entries */
            int32_t ci = indices[p];
            double cv = data[p];
            int64_t q = p - 1;
            while (q >= s0 && indices[q] > ci) { indices[q + 1] = indices[q]; data[q + 1] = data[q]; q--; }
            indices[q + 1] = ci;
            data[q + 1] = cv;
        }
        for (int64_t p = s0; p < s1; ++p) {             /* compact in place, summing repeats */
            if (nnz > indptr[v] && indices[nnz - 1] == indices[p]) data[nnz - 1] += data[p];
            else { indices[nnz] = indices[p]; data[nnz] = data[p]; nnz++; }
        }
        indptr[v + 1] = (int32_t)nnz;
    }
    for (int64_t p = 0; p < nnz; ++p) data[p] *= 0.5;
    info[0] = nnz;
    info[1] = flips;
    info[2] = ne;
    info[3] = refused;

done:
    sheet_free(&fr);
    sheet_free(&bk);
    free(start); free(pos); free(out); free(dst); free(second);
    return rc;
}
