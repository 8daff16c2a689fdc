/* One IRLS assembly of stages/depth/system.py:IRLSSystem, compiled.
 *
 * The same arithmetic as the numpy path, operation for operation (no fused multiply-adds:
 * -ffp-contract=off), and the two bincounts summed in the same order (entry k = 0, 1, ... into
 * a zeroed accumulator), so the matrix and the right-hand side are those of numpy bit for bit:
 *
 *     for edge e < m:   a_e = w[wp_e] cp2_e + (1 - w[wq_e]) cq2_e
 *                       b_e = w[wp_e] cpg_e + (1 - w[wq_e]) cqg_e
 *     for k < 2m:       data[off_k] = -a_{k mod m}
 *                       acc[ends_k] += a_{k mod m}     -> data[diag_i] = acc_i + gamma_i
 *                       r[ends_k]   += (k < m ? -b_k : b_{k - m})  -> rhs_i = r_i + gzp_i
 *
 * Why compiled: numpy makes ~12 passes (gathers, the concatenations, two bincounts) over the
 * 2 m edges; here two. On buddha (43 k unknowns) 2.4 ms -> ~0.4 ms a call, 55 calls a run.
 */
#include <stdint.h>

/* ab: scratch of 2 m doubles (a then b); acc, r: n doubles each. Returns 0. */
int64_t irls_assemble(int64_t n, int64_t m, const double *w, const int64_t *wp, const int64_t *wq,
                      const double *cp2, const double *cq2, const double *cpg, const double *cqg,
                      const int64_t *off, const int64_t *diag, const int64_t *ends, const double *gamma,
                      const double *gzp, double *data, double *rhs, double *ab, double *acc, double *r)
{
    double *a = ab, *b = ab + m;
    for (int64_t e = 0; e < m; ++e) {
        double x = w[wp[e]], y = 1.0 - w[wq[e]];
        a[e] = x * cp2[e] + y * cq2[e];
        b[e] = x * cpg[e] + y * cqg[e];
    }
    for (int64_t i = 0; i < n; ++i) { acc[i] = 0.0; r[i] = 0.0; }
    for (int64_t k = 0; k < 2 * m; ++k) {
        int64_t e = k < m ? k : k - m;
        data[off[k]] = -a[e];
        acc[ends[k]] += a[e];
        r[ends[k]] += k < m ? -b[e] : b[e];
    }
    for (int64_t i = 0; i < n; ++i) {
        data[diag[i]] = acc[i] + gamma[i];
        rhs[i] = r[i] + gzp[i];
    }
    return 0;
}

/* The one-sided differences of IRLSSystem.one_sided for the n unknowns z: with the neighbour
 * index arrays (a missing neighbour is the pixel itself: a zero difference)
 *     ap = cu (z[right] - z),  am = cu (z - z[left]),  bp = cv (z[down] - z),  bm = cv (z - z[up])
 * the same operations as numpy's, element by element. Returns 0. */
int64_t irls_one_sided(int64_t n, const double *z, const double *cu, const double *cv, const int64_t *right,
                       const int64_t *left, const int64_t *down, const int64_t *up, double *ap, double *am,
                       double *bp, double *bm)
{
    for (int64_t i = 0; i < n; ++i) {
        double zi = z[i];
        ap[i] = cu[i] * (z[right[i]] - zi);
        am[i] = cu[i] * (zi - z[left[i]]);
        bp[i] = cv[i] * (z[down[i]] - zi);
        bm[i] = cv[i] * (zi - z[up[i]]);
    }
    return 0;
}
