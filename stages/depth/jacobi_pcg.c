/* Jacobi-preconditioned conjugate gradients on a symmetric 5-point pattern, compiled.
 *
 * The same iteration as stages/depth/solvers.py:pcg with the Jacobi preconditioner (the
 * baseline "cg-jacobi"), operation for operation: the same updates in the same order, the matrix
 * product summed over each row's entries in column order as scipy's CSR product does, no fused
 * multiply-adds (compile with -ffp-contract=off). Only the dot products are summed in another
 * order (per thread, then the threads' partial sums in thread order), so the iterates agree with
 * the Python loop to rounding and a run is deterministic for a given thread count.
 *
 * The matrix (n x n) is given by rows in any order of unknowns, as five coefficients per row:
 *   row i:  uc[i] * x[up[i]] + dg[i] * x[i] + rt[i] * x[i + 1] + dw[i] * x[dn[i]]
 *           + rt[i - 1] * x[i - 1]                   (the entry (i, i-1) is rt[i-1]: symmetry)
 * with up[i] < i - 1 < i + 1 < dn[i] where present; an absent entry has coefficient 0 (and then
 * up[i] = dn[i] = i), rt[n - 1] = 0. inv[i] = 1 / max(dg[i], 1e-5) is the preconditioner.
 *
 * Why compiled: per iteration the baseline does one scipy CSR product and about eight numpy
 * vector operations, each a pass over memory; here an iteration is three passes (p update;
 * product and p.Ap; x, r and the two norms), and with several threads each keeps its share of
 * the vectors in its own cache.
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
    int n, maxiter, T;
    const double *dg, *rt, *dw, *uc, *inv, *b;
    const int32_t *up, *dn;
    double *x, *r, *q, *p, rtol;
    double part[MAX_THREADS][3];
    barrier_t bar;
    atomic_int go;   /* 0: wait, 1: run, -1: return at once (a thread could not be started) */
    int result;
} job_t;

typedef struct {
    job_t *job;
    int t;
} arg_t;

static void *worker(void *argp) {
    arg_t *arg = (arg_t *)argp;
    job_t *J = arg->job;
    int sense = 0, spins = 0, go;
    while ((go = atomic_load(&J->go)) == 0)
        if (++spins > 2000) sched_yield();
    if (go < 0) return NULL;
    const int n = J->n, T = J->T, t = arg->t;
    const double *dg = J->dg, *rt = J->rt, *dw = J->dw, *uc = J->uc, *inv = J->inv, *b = J->b;
    const int32_t *up = J->up, *dn = J->dn;
    double *x = J->x, *r = J->r, *q = J->q, *p = J->p;
    int s = (int)((int64_t)n * t / T), e = (int)((int64_t)n * (t + 1) / T);
    double bb = 0.0, rr = 0.0, rz0 = 0.0;
    for (int i = s; i < e; i++) {
        double xl = i > 0 ? x[i - 1] : 0.0, xr = i + 1 < n ? x[i + 1] : 0.0;
        double lc = i > 0 ? rt[i - 1] : 0.0;
        double v = uc[i] * x[up[i]] + lc * xl + dg[i] * x[i] + rt[i] * xr + dw[i] * x[dn[i]];
        double ri = b[i] - v;
        r[i] = ri;
        p[i] = 0.0;
        bb += b[i] * b[i];
        rr += ri * ri;
        rz0 += ri * (inv[i] * ri);
    }
    J->part[t][0] = bb;
    J->part[t][1] = rr;
    J->part[t][2] = rz0;
    barrier_wait(&J->bar, &sense);
    double sb = 0.0, sr = 0.0, rz = 0.0;
    for (int k = 0; k < T; k++) {
        sb += J->part[k][0];
        sr += J->part[k][1];
        rz += J->part[k][2];
    }
    double thr = J->rtol * sqrt(sb);
    int it = 0, maxiter = J->maxiter;
    double beta = 0.0;
    /* every thread reads the partial sums before any thread writes them again */
    barrier_wait(&J->bar, &sense);
    if (!(sqrt(sr) <= thr)) {
        for (it = 1; it <= maxiter; it++) {
            /* p = z + beta p, z = inv r (p = 0 before the first iteration) */
            for (int i = s; i < e; i++) p[i] = inv[i] * r[i] + beta * p[i];
            barrier_wait(&J->bar, &sense);
            double pq = 0.0, lc = s > 0 ? rt[s - 1] : 0.0;
            for (int i = s; i < e; i++) {
                double v = uc[i] * p[up[i]] + lc * p[i - 1] + dg[i] * p[i] + rt[i] * p[i + 1]
                           + dw[i] * p[dn[i]];
                lc = rt[i];
                q[i] = v;
                pq += p[i] * v;
            }
            J->part[t][0] = pq;
            barrier_wait(&J->bar, &sense);
            pq = 0.0;
            for (int k = 0; k < T; k++) pq += J->part[k][0];
            if (pq <= 0.0) break;
            double alpha = rz / pq, rn = 0.0, rzn = 0.0;
            for (int i = s; i < e; i++) {
                x[i] += alpha * p[i];
                double ri = r[i] - alpha * q[i];
                r[i] = ri;
                rn += ri * ri;
                rzn += ri * (inv[i] * ri);
            }
            J->part[t][1] = rn;
            J->part[t][2] = rzn;
            barrier_wait(&J->bar, &sense);
            rn = 0.0;
            rzn = 0.0;
            for (int k = 0; k < T; k++) {
                rn += J->part[k][1];
                rzn += J->part[k][2];
            }
            /* every thread takes the same decisions: the sums are the same on each */
            if (sqrt(rn) <= thr) break;
            if (rzn <= 0.0) break;
            beta = rzn / rz;
            rz = rzn;
        }
    }
    if (t == 0) J->result = it > maxiter ? maxiter : it;
    return NULL;
}

/* Returns the number of CG iterations (0 when x0 already meets the tolerance), as pcg does.
 * x: (n,) start, overwritten with the result. work: 3 n + 2 doubles. When a thread cannot be
 * started the solve runs on the calling thread alone. */
int jacobi_pcg5(int n, const double *dg, const double *rt, const double *dw, const double *uc,
                const int32_t *up, const int32_t *dn, const double *inv, const double *b,
                double *x, double rtol, int maxiter, double *work, int nthreads) {
    job_t J;
    pthread_t th[MAX_THREADS];
    arg_t args[MAX_THREADS];
    if (nthreads < 1) nthreads = 1;
    if (nthreads > MAX_THREADS) nthreads = MAX_THREADS;
    J.n = n; J.maxiter = maxiter; J.rtol = rtol;
    J.dg = dg; J.rt = rt; J.dw = dw; J.uc = uc; J.inv = inv; J.b = b; J.up = up; J.dn = dn;
    J.x = x; J.r = work; J.q = work + (size_t)n; J.p = work + 2 * (size_t)n + 1;
    J.p[-1] = 0.0;
    J.p[n] = 0.0;
    J.result = 0;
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
    return J.result;
}
