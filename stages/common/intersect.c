/* Candidate face pairs of the self-intersection check (see intersect.py).
 *
 * A pair of faces is a candidate when pymeshlab's face-face test could call it intersecting:
 *
 *     shared vertices 3 : always (a duplicate face)
 *                     2 : never (pymeshlab skips faces that share an edge)
 *                     1 : either face's mid-segment (the segment between the midpoints of its
 *                         two edges at the shared vertex) comes within eps of the other face
 *                     0 : the two triangles come within eps of each other
 *
 * "Within eps" is a separating-axis test: two convex point sets (3 points: a triangle, 2: a
 * segment) are at least eps apart exactly when some axis among the face normals, the cross
 * products of their edges and the in-plane edge normals separates their projections by more
 * than eps; no axis doing so means they may touch. Every pair pymeshlab finds is therefore a
 * candidate (its test is exact up to rounding, far below eps); a candidate need not intersect.
 *
 * The pairs come from a uniform grid over the faces' boxes (cell = the mean largest box
 * extent): each active face (every face when ``active`` is NULL) is listed in every cell its
 * box (grown by eps) covers, every face looks up the cells of its own box, and a pair is looked
 * at only in the first cell both boxes cover, so once. Pairs of two inactive faces are never
 * looked at (the caller knows they are clean), and the grid holds only the few active faces:
 * it spans their boxes alone (a face's cell range is clamped to it, which keeps the first
 * common cell of an active and an inactive face the same), and a face whose box misses that
 * span is passed over (on a person with 500 active faces of 231 k: 18 -> ~10 ms a call).
 */
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>

static inline void sub3(const double *a, const double *b, double *o)
{
    o[0] = a[0] - b[0]; o[1] = a[1] - b[1]; o[2] = a[2] - b[2];
}

static inline void cross3(const double *a, const double *b, double *o)
{
    o[0] = a[1] * b[2] - a[2] * b[1];
    o[1] = a[2] * b[0] - a[0] * b[2];
    o[2] = a[0] * b[1] - a[1] * b[0];
}

static inline double dot3(const double *a, const double *b)
{
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

/* 0 when the axis a separates the na points A from the nb points B by more than eps. */
static int overlaps_on(const double *a, const double (*A)[3], int na, const double (*B)[3], int nb,
                       double eps)
{
    double len = sqrt(dot3(a, a));
    if (!(len > 0.0)) return 1;                       /* a degenerate axis proves nothing */
    double lo_a = INFINITY, hi_a = -INFINITY, lo_b = INFINITY, hi_b = -INFINITY;
    for (int i = 0; i < na; ++i) {
        double t = dot3(a, A[i]);
        if (t < lo_a) lo_a = t;
        if (t > hi_a) hi_a = t;
    }
    for (int i = 0; i < nb; ++i) {
        double t = dot3(a, B[i]);
        if (t < lo_b) lo_b = t;
        if (t > hi_b) hi_b = t;
    }
    double gap = eps * len;
    return !(lo_b - hi_a > gap || lo_a - hi_b > gap);
}

/* 1 when no axis separates A (na = 2 or 3 points) and B (nb = 2 or 3) by more than eps. */
static int close_sets(const double (*A)[3], int na, const double (*B)[3], int nb, double eps)
{
    double ea[3][3], eb[3][3], nA[3], nB[3], ax[3];
    int kea = na == 3 ? 3 : 1, keb = nb == 3 ? 3 : 1;
    for (int i = 0; i < kea; ++i) sub3(A[(i + 1) % na], A[i], ea[i]);
    for (int i = 0; i < keb; ++i) sub3(B[(i + 1) % nb], B[i], eb[i]);
    if (na == 3) {
        cross3(ea[0], ea[1], nA);
        if (!overlaps_on(nA, A, na, B, nb, eps)) return 0;
    }
    if (nb == 3) {
        cross3(eb[0], eb[1], nB);
        if (!overlaps_on(nB, A, na, B, nb, eps)) return 0;
    }
    /* in-plane normals of every edge in the plane of either face (coplanar pairs; first, as
     * they part the neighbours on a smooth surface) */
    for (int s = 0; s < 2; ++s) {
        const double *nrm = s == 0 ? nA : nB;
        if ((s == 0 && na != 3) || (s == 1 && nb != 3)) continue;
        for (int i = 0; i < kea; ++i) {
            cross3(nrm, ea[i], ax);
            if (!overlaps_on(ax, A, na, B, nb, eps)) return 0;
        }
        for (int j = 0; j < keb; ++j) {
            cross3(nrm, eb[j], ax);
            if (!overlaps_on(ax, A, na, B, nb, eps)) return 0;
        }
    }
    /* the cross products of the edges (the pairs that cross at an angle) */
    for (int i = 0; i < kea; ++i)
        for (int j = 0; j < keb; ++j) {
            cross3(ea[i], eb[j], ax);
            if (!overlaps_on(ax, A, na, B, nb, eps)) return 0;
        }
    return 1;
}

/* The candidate test of one pair of faces f, g (module comment). */
static int candidate_pair(const double *V, const int64_t *F, int64_t f, int64_t g, double eps)
{
    const int64_t *a = F + 3 * f, *b = F + 3 * g;
    int sv = 0, ia = -1, ib = -1;
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            if (a[i] == b[j]) { ++sv; ia = i; ib = j; }
    if (sv == 3) return 1;
    if (sv == 2) return 0;
    double T[3][3], U[3][3];
    for (int i = 0; i < 3; ++i)
        for (int c = 0; c < 3; ++c) { T[i][c] = V[3 * a[i] + c]; U[i][c] = V[3 * b[i] + c]; }
    if (sv == 0) return close_sets((const double (*)[3])T, 3, (const double (*)[3])U, 3, eps);
    /* one shared vertex: the mid-segment of each face against the other face */
    double S[2][3];
    for (int c = 0; c < 3; ++c) {
        S[0][c] = 0.5 * (T[ia][c] + T[(ia + 1) % 3][c]);
        S[1][c] = 0.5 * (T[ia][c] + T[(ia + 2) % 3][c]);
    }
    if (close_sets((const double (*)[3])S, 2, (const double (*)[3])U, 3, eps)) return 1;
    for (int c = 0; c < 3; ++c) {
        S[0][c] = 0.5 * (U[ib][c] + U[(ib + 1) % 3][c]);
        S[1][c] = 0.5 * (U[ib][c] + U[(ib + 2) % 3][c]);
    }
    return close_sets((const double (*)[3])S, 2, (const double (*)[3])T, 3, eps);
}

#define MAX_THREADS 16
#define CHUNK 1024

struct scan {
    const double *V; const int64_t *F; const uint8_t *active; double eps;
    const double *box; const int32_t *rng; const int64_t *start; const int32_t *list;
    int64_t dim[3]; int64_t m; int nthreads; int part; uint8_t *flag; int64_t count;
    double span[6];                                     /* the box of the listed faces' boxes */
};

/* One thread's share of the scan: the faces g of chunks part, part + nthreads, ... against the
 * listed faces of the cells of g's box; flags into its own array. */
static void *scan_run(void *arg)
{
    struct scan *j = arg;
    const int64_t *dim = j->dim;
    for (int64_t c0 = (int64_t)j->part * CHUNK; c0 < j->m; c0 += (int64_t)j->nthreads * CHUNK) {
        int64_t c1 = c0 + CHUNK < j->m ? c0 + CHUNK : j->m;
        for (int64_t g = c0; g < c1; ++g) {            /* every face against the listed ones */
            const int32_t *s = j->rng + 6 * g;
            const double *bg = j->box + 6 * g;
            int g_listed = !j->active || j->active[g];
            const double *sp = j->span;                 /* off the listed faces' span: no pair */
            if (bg[0] > sp[3] || bg[3] < sp[0] || bg[1] > sp[4] || bg[4] < sp[1] || bg[2] > sp[5] || bg[5] < sp[2])
                continue;
            for (int64_t x = s[0]; x <= s[3]; ++x)
                for (int64_t y = s[1]; y <= s[4]; ++y)
                    for (int64_t z = s[2]; z <= s[5]; ++z) {
                        int64_t cell = (x * dim[1] + y) * dim[2] + z;
                        for (int64_t p = j->start[cell]; p < j->start[cell + 1]; ++p) {
                            int64_t f = j->list[p];
                            if (f == g || (g_listed && f > g)) continue;     /* a listed pair once */
                            const int32_t *r = j->rng + 6 * f;
                            /* the first cell both ranges cover, so that a pair is seen once */
                            if ((s[0] > r[0] ? s[0] : r[0]) != x || (s[1] > r[1] ? s[1] : r[1]) != y ||
                                (s[2] > r[2] ? s[2] : r[2]) != z) continue;
                            const double *bf = j->box + 6 * f;
                            if (bf[0] > bg[3] || bg[0] > bf[3] || bf[1] > bg[4] || bg[1] > bf[4] ||
                                bf[2] > bg[5] || bg[2] > bf[5]) continue;
                            if (candidate_pair(j->V, j->F, f, g, j->eps)) {
                                j->flag[f] = j->flag[g] = 1;
                                ++j->count;
                            }
                        }
                    }
        }
    }
    return NULL;
}

/* Flag (flag[f] = 1) every face of a candidate pair; pairs of two inactive faces are skipped
 * (active NULL: every face is active), the scan split over ``threads`` threads. Returns the
 * number of candidate pairs, -1 when out of memory. */
int64_t candidate_faces(int64_t n, const double *V, int64_t m, const int64_t *F, const uint8_t *active,
                        double eps, int64_t threads, uint8_t *flag)
{
    (void)n;
    int nthreads = threads < 1 ? 1 : threads > MAX_THREADS ? MAX_THREADS : (int)threads;
    for (int64_t f = 0; f < m; ++f) flag[f] = 0;
    if (m < 2) return 0;
    double *box = malloc(sizeof(double) * 6 * (size_t)m);
    int32_t *rng = malloc(sizeof(int32_t) * 6 * (size_t)m);
    if (!box || !rng) { free(box); free(rng); return -1; }
    double gl[3] = {INFINITY, INFINITY, INFINITY}, gh[3] = {-INFINITY, -INFINITY, -INFINITY}, ext = 0.0;
    for (int64_t f = 0; f < m; ++f) {
        double *b = box + 6 * f, e = 0.0;
        for (int c = 0; c < 3; ++c) {
            double lo = INFINITY, hi = -INFINITY;
            for (int i = 0; i < 3; ++i) {
                double x = V[3 * F[3 * f + i] + c];
                if (x < lo) lo = x;
                if (x > hi) hi = x;
            }
            b[c] = lo - eps; b[3 + c] = hi + eps;
            if (!active || active[f]) {                 /* the grid spans the listed faces only */
                if (b[c] < gl[c]) gl[c] = b[c];
                if (b[3 + c] > gh[c]) gh[c] = b[3 + c];
            }
            if (hi - lo > e) e = hi - lo;
        }
        ext += e;
    }
    if (!(gl[0] <= gh[0])) {                            /* no listed face: no pair */
        free(box); free(rng);
        return 0;
    }
    double h = 2.0 * ext / (double)m;
    if (!(h > 0.0)) h = 1.0;
    int64_t dim[3];
    for (;;) {                                          /* at most ~8 M cells */
        for (int c = 0; c < 3; ++c) dim[c] = (int64_t)floor((gh[c] - gl[c]) / h) + 1;
        if (dim[0] * dim[1] * dim[2] <= 8000000) break;
        h *= 1.5;
    }
    int64_t cells = dim[0] * dim[1] * dim[2];
    int64_t *start = calloc((size_t)cells + 1, sizeof(int64_t));
    if (!start) { free(box); free(rng); return -1; }
    for (int64_t f = 0; f < m; ++f) {
        int32_t *r = rng + 6 * f;
        for (int c = 0; c < 3; ++c) {
            int64_t lo = (int64_t)floor((box[6 * f + c] - gl[c]) / h), hi = (int64_t)floor((box[6 * f + 3 + c] - gl[c]) / h);
            r[c] = (int32_t)(lo < 0 ? 0 : lo > dim[c] - 1 ? dim[c] - 1 : lo);
            r[3 + c] = (int32_t)(hi < 0 ? 0 : hi > dim[c] - 1 ? dim[c] - 1 : hi);
        }
        if (active && !active[f]) continue;
        for (int64_t x = r[0]; x <= r[3]; ++x)
            for (int64_t y = r[1]; y <= r[4]; ++y)
                for (int64_t z = r[2]; z <= r[5]; ++z) ++start[(x * dim[1] + y) * dim[2] + z + 1];
    }
    for (int64_t c = 0; c < cells; ++c) start[c + 1] += start[c];
    int32_t *list = malloc(sizeof(int32_t) * (size_t)(start[cells] > 0 ? start[cells] : 1));
    int64_t *fill = malloc(sizeof(int64_t) * (size_t)cells);
    if (!list || !fill) { free(box); free(rng); free(start); free(list); free(fill); return -1; }
    for (int64_t c = 0; c < cells; ++c) fill[c] = start[c];
    for (int64_t f = 0; f < m; ++f) {
        const int32_t *r = rng + 6 * f;
        if (active && !active[f]) continue;
        for (int64_t x = r[0]; x <= r[3]; ++x)
            for (int64_t y = r[1]; y <= r[4]; ++y)
                for (int64_t z = r[2]; z <= r[5]; ++z) list[fill[(x * dim[1] + y) * dim[2] + z]++] = (int32_t)f;
    }
    free(fill);
    struct scan job = {V, F, active, eps, box, rng, start, list, {dim[0], dim[1], dim[2]}, m, nthreads, 0, NULL, 0,
                       {gl[0], gl[1], gl[2], gh[0], gh[1], gh[2]}};
    struct scan jobs[MAX_THREADS];
    pthread_t tid[MAX_THREADS];
    int started[MAX_THREADS] = {0};
    int64_t count = 0, failed = 0;
    for (int t = 0; t < nthreads; ++t) {
        jobs[t] = job;
        jobs[t].part = t;
        jobs[t].flag = t == 0 ? flag : calloc((size_t)m, 1);
        if (!jobs[t].flag) { failed = 1; continue; }
        if (t > 0 && pthread_create(&tid[t], NULL, scan_run, &jobs[t]) == 0) started[t] = 1;
    }
    if (jobs[0].flag) scan_run(&jobs[0]);
    for (int t = 1; t < nthreads; ++t) {
        if (!jobs[t].flag) continue;
        if (started[t]) pthread_join(tid[t], NULL);
        else scan_run(&jobs[t]);                     /* no thread: its share here */
        for (int64_t f = 0; f < m; ++f) flag[f] |= jobs[t].flag[f];
        free(jobs[t].flag);
    }
    for (int t = 0; t < nthreads; ++t) count += jobs[t].count;
    free(box); free(rng); free(start); free(list);
    return failed ? -1 : count;
}
