/* Jacobi-preconditioned conjugate gradients on a symmetric 5-point pattern, compiled.
 *
 * The same iteration as stages/depth/solvers.py:pcg with the Jacobi preconditioner (the
 * baseline "cg-jacobi"), operation for operation: the same updates of every element in the same
 * order, the matrix product summed over each row's entries in column order as scipy's CSR product
 * does, no fused multiply-adds (compile with -ffp-contract=off). Only the dot products are summed
 * in another order (see "Dot products" below), so the iterates agree with the Python loop to
 * rounding and a run is deterministic for a given thread count.
 *
 * The matrix (n x n, rows in any order of unknowns) comes as its CSR values and, per row, the
 * slots of its diagonal, (i, i + 1) and (i, dn[i]) entries (dn[i] > i + 1; and of (i, i - 1) and
 * (i, up[i]), up[i] < i - 1, for the checks), plus segments: runs of rows with the same offsets
 * u = i - up[i] and d = dn[i] - i (0 where absent). With dg, rt, dw the diagonal, (i, i + 1) and
 * (i, dn[i]) values (0 where absent, rt[-1] = 0, x[-1] = x[n] = 0), row i of a segment (u, d) is
 *   dw[i - u] * x[i - u] + rt[i - 1] * x[i - 1] + dg[i] * x[i] + rt[i] * x[i + 1] + dw[i] * x[i + d]
 * (u = 0: the first term is 0 * x[i], as an absent entry of coefficient 0 gave). The kernel
 * checks that the matrix has these values at (i, i - 1) and (i, up[i]) (symmetry) and returns
 * -1 otherwise. inv[i] = 1 / max(dg[i], 1e-5) is the preconditioner.
 *
 * Why compiled: per iteration the baseline does one scipy CSR product and about eight numpy
 * vector operations, each a pass over memory; here an iteration is two passes.
 *
 * Changes of issue 15 (the first version read five coefficient arrays and two int32 index
 * arrays prepared by numpy, one running sum per dot product, and made three passes: p update;
 * product and p.Ap; x, r and the two norms), and why each keeps the numbers:
 *  - Segments instead of index arrays: on a pixel grid the offsets u and d are constant along
 *    runs of pixels (bear: 506 segments for 40670 rows), so no index array is streamed and a
 *    segment's rows are read as contiguous, vectorisable slices. The same values are read.
 *  - The up entry (i, up[i]) is read as dw[up[i]] (a row of the image back, in the cache) instead
 *    of an array of its own, the left one as rt[i - 1]: the same values (checked), one stream less.
 *  - The coefficients are gathered from the CSR values and inv computed in the kernel (each
 *    thread its rows, before the first product): the values numpy gave, without numpy's passes.
 *  - The p update is fused into the product pass: a row's product needs p up to R rows ahead
 *    (R = the largest offset), so p is updated block by block R rows ahead of the product and
 *    read back from the cache. Each thread first updates the R rows at both ends of its chunk,
 *    which its neighbours' products read, then waits at the barrier the p pass had anyway.
 *    Every element of p gets the same operations on the same values.
 *  - x += alpha p is deferred to the next iteration's p update (before p is overwritten), or to a
 *    last pass when the loop ends: the same operation on the same values, one read of p less.
 *  - z = inv r is stored over q (dead after the r update) by the r pass, which computes it anyway
 *    for r.z, and the p update reads z instead of inv and r: the same product, one read less.
 *  - Dot products: each thread keeps 8 partial sums in vector registers (for p.Ap row i of a
 *    piece [a, b) of a segment goes to sum (i - a) mod 8, for the others to i mod 8), added in
 *    order 0..7, then the threads' sums in thread order; p.Ap is summed in the product loop. The
 *    first version had one running sum per thread, a chain of dependent additions (4 cycles a
 *    row) that bounded it. The iterate moves by rounding only (the Python loop's BLAS sums in yet
 *    another order), deterministically for a given thread count; the pieces depend on the
 *    pattern and the thread count only.
 *  - Vectors of VW doubles (GCC / Clang vector extension): 8 with AVX-512, 4 with AVX2 (native.py
 *    adds -mavx512f or -mavx2 on such a processor), else 2. Elementwise IEEE operations and sums
 *    by fixed lanes of 8: all builds give the same bits (tested).
 * Measured (bear system, 428 CG iterations, one thread, 2-core development machine, loaded):
 * 2.7-3.1 ns per row and iteration before; after 2.0-2.3 (SSE2), 1.9-2.0 (AVX2), 1.75 (AVX-512);
 * in the cache (5k rows of a rectangle) 2.3 before, 1.5 (AVX2), 1.4 (AVX-512) after.
 * Tried and dropped (bear system, best of 7-15, alternating): the r update swept backwards, so
 * that it starts on the rows the product pass left in the cache (2.01-2.03 against 1.92-2.04
 * ns: no gain); x updated in the r pass instead of the deferred update (1.89 against 1.81 ns
 * with AVX-512; 2.40 against 2.23 with SSE2); larger blocks (1024, 2048 rows: no difference);
 * inv recomputed from dg in the r pass (one array less in the cache, a division more: 2.14
 * against 2.07 ns); a product's last rows by vectors of 4 and 2 instead of one by one (1.73
 * against 1.73 ns); p.Ap in a pass of its own over the block just computed (0.1-0.2 ns slower).
 *
 * Threads: POSIX threads started by each call and joined before it returns (no pool survives
 * the call, so a process may fork afterwards: OpenMP's pool would deadlock a forked child),
 * synchronised by a spinning barrier that yields the processor after a while.
 */
#include <math.h>
#include <pthread.h>
#include <sched.h>
#include <stdatomic.h>
#include <stddef.h>
#include <stdint.h>

#define MAX_THREADS 64
#define LANES 8
#define BLOCK 512   /* rows per block of the fused pass (a multiple of LANES) */

typedef struct {
    atomic_int count;
    atomic_int sense;
    int n;
} barrier_t;

static void barrier_wait(barrier_t *b, int *local) {
    *local = !*local;
    if (atomic_fetch_add(&b->count, 1) == b->n - 1) {
        atomic_store(&b->count, 0);
        atomic_store(&b->sense, *local);
    } else {
        int spins = 0;
        while (atomic_load(&b->sense) != *local)
            if (++spins > 2000) sched_yield();
    }
}

typedef struct {
    int n, maxiter, T, nseg, reach;
    const double *data, *b;
    const int32_t *slot; /* 5 x n: the slots in data of dg, rt, dw, (i, i - 1), (i, up); -1: none */
    double *dg, *rt, *dw, *inv;
    const int32_t *seg; /* nseg x 3: start, uoff, doff */
    double *x, *r, *q, *p, rtol;
    double part[MAX_THREADS][4];
    atomic_int bad;     /* the matrix is not symmetric as the kernel reads it */
    barrier_t bar;
    atomic_int go;   /* 0: wait, 1: run, -1: return at once (a thread could not be started) */
    int result;
} job_t;

typedef struct {
    job_t *job;
    int t;
} arg_t;

/* VW doubles (GCC / Clang vector extension; elementwise IEEE operations, so the width changes no
 * result): 8 where the build targets AVX-512, 4 for AVX2 (stages/depth/native.py adds -mavx512f
 * or -mavx2 on such a processor), else 2 (SSE2, any x86-64) */
#if defined(__AVX512F__)
#define VW 8
#elif defined(__AVX2__)
#define VW 4
#else
#define VW 2
#endif
#define NV (LANES / VW)
typedef double vec __attribute__((vector_size(8 * VW)));

static inline vec vload(const double *a) {
    vec v;
    __builtin_memcpy(&v, a, sizeof v);
    return v;
}

static inline void vstore(double *a, vec v) { __builtin_memcpy(a, &v, sizeof v); }

/* q[i] = (A v)[i] for i in [a, b) (one segment's offsets (u, d)), and acc[(i - a) mod 8] +=
 * v[i] q[i] (the sums kept in registers) */
static void product(const double *restrict dg, const double *restrict rt, const double *restrict dw,
                    const double *restrict v, double *restrict q, int a, int b, int u, int d,
                    double *restrict acc) {
    int i = a;
    if (i + LANES <= b) {
        vec s[NV];
        for (int l = 0; l < NV; l++) s[l] = vload(acc + VW * l);
        if (u)
            for (; i + LANES <= b; i += LANES)
                for (int l = 0; l < NV; l++) {
                    int j = i + VW * l;
                    vec vj = vload(v + j);
                    vec qj = vload(dw + j - u) * vload(v + j - u) + vload(rt + j - 1) * vload(v + j - 1) + vload(dg + j) * vj
                             + vload(rt + j) * vload(v + j + 1) + vload(dw + j) * vload(v + j + d);
                    vstore(q + j, qj);
                    s[l] += vj * qj;
                }
        else
            for (; i + LANES <= b; i += LANES)
                for (int l = 0; l < NV; l++) {
                    int j = i + VW * l;
                    vec vj = vload(v + j);
                    vec qj = 0.0 * vj + vload(rt + j - 1) * vload(v + j - 1) + vload(dg + j) * vj
                             + vload(rt + j) * vload(v + j + 1) + vload(dw + j) * vload(v + j + d);
                    vstore(q + j, qj);
                    s[l] += vj * qj;
                }
        for (int l = 0; l < NV; l++) vstore(acc + VW * l, s[l]);
    }
    /* the rest: by vectors while they fit (lanes (i - a) mod 8 still), then row by row */
    for (; i + VW <= b; i += VW) {
        vec vi = vload(v + i);
        vec qi = (u ? vload(dw + i - u) * vload(v + i - u) : 0.0 * vi) + vload(rt + i - 1) * vload(v + i - 1)
                 + vload(dg + i) * vi + vload(rt + i) * vload(v + i + 1) + vload(dw + i) * vload(v + i + d);
        vstore(q + i, qi);
        double *ai = acc + ((i - a) & (LANES - 1));
        vstore(ai, vload(ai) + vi * qi);
    }
    for (; i < b; i++) {
        double qi = (u ? dw[i - u] * v[i - u] : 0.0 * v[i]) + rt[i - 1] * v[i - 1] + dg[i] * v[i] + rt[i] * v[i + 1]
                    + dw[i] * v[i + d];
        q[i] = qi;
        acc[(i - a) & (LANES - 1)] += v[i] * qi;
    }
}

/* q = A v on rows [a, b), walking the segments from *k (the one containing a), acc as product's;
 * *k is left on the segment containing b - 1 */
static void product_rows(const job_t *J, const double *v, double *q, int a, int b, int *k, double *acc) {
    const int32_t *seg = J->seg;
    int kk = *k;
    while (a < b) {
        int se = kk + 1 < J->nseg ? seg[3 * (kk + 1)] : J->n;
        int hi = se < b ? se : b;
        product(J->dg, J->rt, J->dw, v, q, a, hi, seg[3 * kk + 1], seg[3 * kk + 2], acc);
        a = hi;
        if (hi == se) kk++;
    }
    *k = kk;
}

/* p = z + beta p on [lo, hi) (z = inv r, kept by update_r), x += alpha p first when alpha is pending */
static void update_p(double *restrict x, double *restrict p, const double *restrict z, double alpha, int pending,
                     double beta, int lo, int hi) {
    if (pending)
        for (int i = lo; i < hi; i++) {
            x[i] += alpha * p[i];
            p[i] = z[i] + beta * p[i];
        }
    else
        for (int i = lo; i < hi; i++) p[i] = z[i] + beta * p[i];
}

/* r -= alpha q, then q = z = inv r on [lo, hi); rn[i mod 8] += r^2, rz[i mod 8] += r z */
static void update_r(double *restrict r, double *restrict q, const double *restrict inv, double alpha,
                     int lo, int hi, double *restrict rn, double *restrict rz) {
    int i = lo;
    for (; i < hi && (i & (LANES - 1)); i++) {
        double ri = r[i] - alpha * q[i], zi = inv[i] * ri;
        r[i] = ri;
        q[i] = zi;
        rn[i & (LANES - 1)] += ri * ri;
        rz[i & (LANES - 1)] += ri * zi;
    }
    if (i + LANES <= hi) {
        vec n[NV], z[NV];
        for (int l = 0; l < NV; l++) {
            n[l] = vload(rn + VW * l);
            z[l] = vload(rz + VW * l);
        }
        for (; i + LANES <= hi; i += LANES)
            for (int l = 0; l < NV; l++) {
                vec ri = vload(r + i + VW * l) - alpha * vload(q + i + VW * l), zi = vload(inv + i + VW * l) * ri;
                vstore(r + i + VW * l, ri);
                vstore(q + i + VW * l, zi);
                n[l] += ri * ri;
                z[l] += ri * zi;
            }
        for (int l = 0; l < NV; l++) {
            vstore(rn + VW * l, n[l]);
            vstore(rz + VW * l, z[l]);
        }
    }
    for (; i < hi; i++) {
        double ri = r[i] - alpha * q[i], zi = inv[i] * ri;
        r[i] = ri;
        q[i] = zi;
        rn[i & (LANES - 1)] += ri * ri;
        rz[i & (LANES - 1)] += ri * zi;
    }
}

static double lanes_sum(const double *acc) {
    double s = 0.0;
    for (int l = 0; l < LANES; l++) s += acc[l];
    return s;
}

static void lanes_zero(double *acc) {
    for (int l = 0; l < LANES; l++) acc[l] = 0.0;
}

/* the segment containing row i (segments start at seg[3 k], the first at 0) */
static int find_segment(const job_t *J, int i) {
    int lo = 0, hi = J->nseg - 1;
    while (lo < hi) {
        int mid = (lo + hi + 1) / 2;
        if (J->seg[3 * mid] <= i) lo = mid;
        else hi = mid - 1;
    }
    return lo;
}

static void *worker(void *argp) {
    arg_t *arg = (arg_t *)argp;
    job_t *J = arg->job;
    int sense = 0, spins = 0, go;
    while ((go = atomic_load(&J->go)) == 0)
        if (++spins > 2000) sched_yield();
    if (go < 0) return NULL;
    const int n = J->n, T = J->T, t = arg->t, R = J->reach;
    const double *inv = J->inv, *b = J->b, *data = J->data;
    double *x = J->x, *r = J->r, *q = J->q, *p = J->p;
    int s = (int)((int64_t)n * t / T), e = (int)((int64_t)n * (t + 1) / T);
    int k0 = s < e ? find_segment(J, s) : 0;
    /* the coefficients of this thread's rows from the CSR data, the preconditioner, and the
     * checks: entry (i, i - 1) = rt[i - 1], (i, up[i]) = dw[up[i]] (the values the kernel reads) */
    {
        const int32_t *sdg = J->slot, *srt = sdg + n, *sdw = srt + n, *slc = sdw + n, *suc = slc + n;
        int bad = 0, k = k0;
        for (int i = s; i < e; i++) {
            double d = data[sdg[i]];
            J->dg[i] = d;
            J->inv[i] = 1.0 / (d >= 1e-5 || d != d ? d : 1e-5);   /* 1 / max(d, 1e-5), as numpy */
            J->rt[i] = srt[i] >= 0 ? data[srt[i]] : 0.0;
            J->dw[i] = sdw[i] >= 0 ? data[sdw[i]] : 0.0;
            double lc = slc[i] >= 0 ? data[slc[i]] : 0.0;
            double rl = i > 0 && srt[i - 1] >= 0 ? data[srt[i - 1]] : 0.0;
            bad |= !(lc == rl) || (lc != lc);
            while (k + 1 < J->nseg && J->seg[3 * (k + 1)] <= i) k++;
            int u = J->seg[3 * k + 1];
            if (u) {
                double dwu = sdw[i - u] >= 0 ? data[sdw[i - u]] : 0.0;
                bad |= suc[i] < 0 || !(data[suc[i]] == dwu);
            } else
                bad |= suc[i] >= 0;
        }
        if (bad) atomic_store(&J->bad, 1);
        barrier_wait(&J->bar, &sense);
        if (atomic_load(&J->bad)) return NULL;
    }
    /* the rows whose p the neighbouring chunks read: [s, h) and [tl, e) */
    int h = s + R < e ? s + R : e, tl = e - R > h ? e - R : h;
    double a1[LANES], a2[LANES], a3[LANES];
    lanes_zero(a1);
    {
        int k = k0;
        product_rows(J, x, q, s, e, &k, a1);   /* q = A x (the sums in a1 unused) */
    }
    lanes_zero(a1);
    lanes_zero(a2);
    lanes_zero(a3);
    for (int i = s; i < e; i++) {
        double ri = b[i] - q[i], zi = inv[i] * ri;
        r[i] = ri;
        q[i] = zi;
        p[i] = 0.0;
        a1[i & (LANES - 1)] += b[i] * b[i];
        a2[i & (LANES - 1)] += ri * ri;
        a3[i & (LANES - 1)] += ri * zi;
    }
    J->part[t][0] = lanes_sum(a1);
    J->part[t][1] = lanes_sum(a2);
    J->part[t][2] = lanes_sum(a3);
    barrier_wait(&J->bar, &sense);
    double sb = 0.0, sr = 0.0, rz = 0.0;
    for (int k = 0; k < T; k++) {
        sb += J->part[k][0];
        sr += J->part[k][1];
        rz += J->part[k][2];
    }
    double thr = J->rtol * sqrt(sb);
    int it = 0, maxiter = J->maxiter, pending = 0;
    double beta = 0.0, alpha = 0.0;
    /* every thread reads the partial sums before any thread writes them again */
    barrier_wait(&J->bar, &sense);
    if (!(sqrt(sr) <= thr)) {
        for (it = 1; it <= maxiter; it++) {
            /* p = z + beta p, z = inv r (p = 0 before the first iteration); x += alpha p of the
             * last iteration first. The ends of the chunk now, the rest ahead of the product. */
            update_p(x, p, q, alpha, pending, beta, s, h);
            update_p(x, p, q, alpha, pending, beta, tl, e);
            barrier_wait(&J->bar, &sense);
            lanes_zero(a1);
            int f = h, k = k0;
            for (int lo = s; lo < e;) {
                int hi = (lo & ~(BLOCK - 1)) + BLOCK;
                if (hi > e) hi = e;
                int want = hi + R < tl ? hi + R : tl;
                if (f < want) {
                    update_p(x, p, q, alpha, pending, beta, f, want);
                    f = want;
                }
                product_rows(J, p, q, lo, hi, &k, a1);
                lo = hi;
            }
            pending = 0;
            J->part[t][0] = lanes_sum(a1);
            barrier_wait(&J->bar, &sense);
            double pq = 0.0;
            for (int k2 = 0; k2 < T; k2++) pq += J->part[k2][0];
            if (pq <= 0.0) break;
            alpha = rz / pq;
            pending = 1;
            lanes_zero(a2);
            lanes_zero(a3);
            update_r(r, q, inv, alpha, s, e, a2, a3);
            J->part[t][1] = lanes_sum(a2);
            J->part[t][2] = lanes_sum(a3);
            barrier_wait(&J->bar, &sense);
            double rn = 0.0, rzn = 0.0;
            for (int k2 = 0; k2 < T; k2++) {
                rn += J->part[k2][1];
                rzn += J->part[k2][2];
            }
            /* every thread takes the same decisions: the sums are the same on each */
            if (sqrt(rn) <= thr) break;
            if (rzn <= 0.0) break;
            beta = rzn / rz;
            rz = rzn;
        }
        /* the deferred x += alpha p of the last iteration (rows of this thread only) */
        if (pending)
            for (int i = s; i < e; i++) x[i] += alpha * p[i];
    }
    if (t == 0) J->result = it > maxiter ? maxiter : it;
    return NULL;
}

/* Returns the number of CG iterations (0 when x0 already meets the tolerance), as pcg does, or
 * -1 (x untouched) when the matrix is not symmetric in the entries the kernel reads.
 * data: the CSR values; slot: (5, n) int32, the slots in data of each row's diagonal, (i, i + 1),
 * (i, dn[i]), (i, i - 1) and (i, up[i]) entries, -1 where absent. seg: (nseg, 3) int32 (start,
 * uoff, doff), starts increasing from 0. reach: max(uoff, doff, 1). x: (n + 2,) padded, x[0] =
 * x[n + 1] = 0, the start in x[1 .. n], overwritten with the result. work: 7 n + 3 doubles. When
 * a thread cannot be started the solve runs on the calling thread alone. */
int jacobi_pcg5(int n, const double *data, const int32_t *slot, const int32_t *seg, int nseg, int reach,
                const double *b, double *x, double rtol, int maxiter, double *work, int nthreads) {
    job_t J;
    pthread_t th[MAX_THREADS];
    arg_t args[MAX_THREADS];
    if (nthreads < 1) nthreads = 1;
    if (nthreads > MAX_THREADS) nthreads = MAX_THREADS;
    if (reach < 1) reach = 1;
    J.n = n; J.maxiter = maxiter; J.rtol = rtol; J.nseg = nseg; J.reach = reach;
    J.data = data; J.slot = slot; J.seg = seg; J.b = b;
    J.x = x + 1; J.r = work; J.q = work + (size_t)n; J.p = work + 2 * (size_t)n + 1;
    J.dg = work + 3 * (size_t)n + 2; J.dw = J.dg + n; J.inv = J.dw + n; J.rt = J.inv + n + 1;
    J.p[-1] = 0.0;
    J.p[n] = 0.0;
    J.rt[-1] = 0.0;
    J.result = 0;
    atomic_init(&J.bad, 0);
    atomic_init(&J.go, 0);
    int started = 1;
    for (int t = 1; t < nthreads; t++) {
        args[t].job = &J;
        args[t].t = t;
        if (pthread_create(&th[t], NULL, worker, &args[t]) != 0) break;
        started++;
    }
    if (started < nthreads) {
        atomic_store(&J.go, -1);
        for (int t = 1; t < started; t++) pthread_join(th[t], NULL);
        nthreads = started = 1;
    }
    J.T = nthreads;
    atomic_init(&J.bar.count, 0);
    atomic_init(&J.bar.sense, 0);
    J.bar.n = nthreads;
    args[0].job = &J;
    args[0].t = 0;
    atomic_store(&J.go, 1);
    worker(&args[0]);
    for (int t = 1; t < nthreads; t++) pthread_join(th[t], NULL);
    return atomic_load(&J.bad) ? -1 : J.result;
}
