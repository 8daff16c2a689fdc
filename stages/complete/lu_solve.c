/* Solves with the factors of a SuperLU factorisation, for several right-hand sides at once.
 *
 * scipy's splu gives Pr A Pc = L U with L unit lower and U upper triangular, both CSC with
 * the diagonal among each column's entries. lu_split() swaps each column's diagonal to the
 * front of the column, in place, and keeps its inverse (D); the sweeps read the entries after
 * it (P, I, X: column pointers, row indices, values; no copy of the factor: on p00_skirt two
 * 64 MB copies took 0.2-0.5 s). Then for b (n, k), row-major, lu_solve() does
 *
 *     w[perm_r[i]] = b[i]          (Pr b)
 *     w <- L^-1 w                  columns left to right:  w_j *= Ld_j;  w_i -= L_ij w_j (i > j)
 *     w <- U^-1 w                  columns right to left:  w_j *= Ud_j;  w_i -= U_ij w_j (i < j)
 *     x[i] = w[perm_c[i]]          (Pc w)
 *
 * Each sweep reads every factor entry once and updates the k values of one row, so the k
 * columns of b cost little more than one (SuperLU's own solve takes them one by one).
 */
#include <stdint.h>
#include <string.h>

/* Swap the diagonal entry of each column j of a CSC matrix (n columns) to position P[j], in
 * place, and write 1 / diagonal into D. The order of a column's other entries does not change
 * a sweep's result (each updates another row). Returns 0, or -2 - j for a column j without a
 * non-zero diagonal entry. */
int64_t lu_split(int64_t n, const int64_t *P, int32_t *I, double *X, double *D)
{
    for (int64_t j = 0; j < n; ++j) {
        int64_t q = -1;
        for (int64_t p = P[j]; p < P[j + 1]; ++p)
            if ((int64_t)I[p] == j) { q = p; break; }
        if (q < 0 || X[q] == 0.0)
            return -2 - j;
        int64_t f = P[j];
        int32_t ti = I[f]; I[f] = I[q]; I[q] = ti;
        double tx = X[f]; X[f] = X[q]; X[q] = tx;
        D[j] = 1.0 / X[f];
    }
    return 0;
}

static void sweep3(int64_t n, int forward, const int64_t *P, const int32_t *I, const double *X,
                   const double *D, double *w)
{
    for (int64_t s = 0; s < n; ++s) {
        int64_t j = forward ? s : n - 1 - s;
        double *wj = w + 3 * j;
        double a = wj[0] * D[j], b = wj[1] * D[j], c = wj[2] * D[j];
        wj[0] = a;
        wj[1] = b;
        wj[2] = c;
        for (int64_t p = P[j] + 1; p < P[j + 1]; ++p) {
            double v = X[p];
            double *wi = w + 3 * (int64_t)I[p];
            wi[0] -= v * a;
            wi[1] -= v * b;
            wi[2] -= v * c;
        }
    }
}

static void sweep(int64_t n, int64_t k, int forward, const int64_t *P, const int32_t *I, const double *X,
                  const double *D, double *w)
{
    for (int64_t s = 0; s < n; ++s) {
        int64_t j = forward ? s : n - 1 - s;
        double *wj = w + k * j;
        for (int64_t c = 0; c < k; ++c)
            wj[c] *= D[j];
        for (int64_t p = P[j] + 1; p < P[j + 1]; ++p) {
            double v = X[p];
            double *wi = w + k * (int64_t)I[p];
            for (int64_t c = 0; c < k; ++c)
                wi[c] -= v * wj[c];
        }
    }
}

/* Returns 0, or -1 for k < 1. */
int64_t lu_solve(int64_t n, int64_t k,
                 const int64_t *Lp, const int32_t *Li, const double *Lx, const double *Ld,
                 const int64_t *Up, const int32_t *Ui, const double *Ux, const double *Ud,
                 const int32_t *perm_r, const int32_t *perm_c,
                 const double *b, double *x, double *w)
{
    if (k < 1)
        return -1;
    for (int64_t i = 0; i < n; ++i)
        memcpy(w + k * (int64_t)perm_r[i], b + k * i, (size_t)k * sizeof(double));
    if (k == 3) {
        sweep3(n, 1, Lp, Li, Lx, Ld, w);
        sweep3(n, 0, Up, Ui, Ux, Ud, w);
    } else {
        sweep(n, k, 1, Lp, Li, Lx, Ld, w);
        sweep(n, k, 0, Up, Ui, Ux, Ud, w);
    }
    for (int64_t i = 0; i < n; ++i)
        memcpy(x + k * i, w + k * (int64_t)perm_c[i], (size_t)k * sizeof(double));
    return 0;
}
