/* Affinity propagation's damped message passing (Frey & Dueck 2007): the inner loop of
 * lyrn_runtime.cluster, in C.
 *
 * For the N <= ~50 kept cells of one frame, the numpy loop costs 17 numpy calls per iteration, about
 * 20 us at any N. This loop does the same arithmetic in the same order on plain arrays; an iteration
 * at N = 40 is about 10k flops. It is an optional accelerator: lyrn_runtime.cluster falls back to its
 * numpy loop when this module was not built. The tests check that both give the same exemplars,
 * iteration counts and labels, and scikit-learn's labels.
 *
 * Floating point: every element goes through exactly the operations of the numpy loop (and of
 * scikit-learn's), in the same order. Column sums run over rows 0..n-1, as numpy's axis-0 reduction
 * does. Build with -ffp-contract=off so that no multiply-add is fused.
 *
 * iterate(S, E, n, damping, max_iter, convergence_iter) -> (converged: bool, n_iter: int)
 *   S: bytes-like, n*n float64 in C order, read only: the similarities, with the preference on the
 *      diagonal and the tie-breaking noise already added.
 *   E: writable bytes-like of n bytes: receives the exemplar flags (1/0) of the last iteration.
 *
 * cluster(S, P, labels, exemplars, n, preference, preference_scale, damping, max_iter, convergence_iter)
 *     -> (converged: bool, n_iter: int, M: int)
 *   The whole of lyrn_runtime.cluster.affinity_propagation_result after the similarities, in C: the
 *   median preference, the all-equal case, the tie-breaking noise, the message passing and the final
 *   assignment with its exemplar refinement. At N = 40 the numpy glue around the loop cost more than
 *   the loop (about 20 numpy calls).
 *   S: writable n*n float64, -||x_i - x_j||^2 with a zero diagonal; overwritten.
 *   P: n*n float64 tie-breaking pattern. labels, exemplars: writable n int64 each; labels receives
 *   0..M-1 (all -1 when no exemplar was found), exemplars its first M entries (sorted indices).
 *   preference: NaN for preference_scale * median(S).
 *
 * The GIL is released while the loops run.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <float.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

/* Returns 0, or -1 when out of memory. */
static int
message_passing(const double *S, unsigned char *E, Py_ssize_t n, double keep, int max_iter,
                int convergence_iter, int *converged_out, int *n_iter_out)
{
    const double nw = 1.0 - keep;
    const size_t nn = (size_t)n * (size_t)n;
    double *buf = (double *)calloc(3 * nn + 3 * (size_t)n, sizeof(double));
    unsigned char *E_prev = (unsigned char *)calloc((size_t)n, 1);
    Py_ssize_t *arg = (Py_ssize_t *)malloc((size_t)n * sizeof(Py_ssize_t));
    if (buf == NULL || E_prev == NULL || arg == NULL) {
        free(buf);
        free(E_prev);
        free(arg);
        return -1;
    }
    double *A = buf, *R = buf + nn, *T = buf + 2 * nn;
    double *Y = T + nn, *Y2 = Y + n, *col = Y2 + n;
    int stable = 0, converged = 0, it;
    for (it = 0; it < max_iter; it++) {
        /* responsibilities: r(i,k) = s(i,k) - max_{k' != k} (a(i,k') + s(i,k')) */
        for (Py_ssize_t i = 0; i < n; i++) {
            const double *a = A + i * n, *s = S + i * n;
            double m1 = -INFINITY, m2 = -INFINITY;
            Py_ssize_t k1 = 0;
            int count = 0;
            for (Py_ssize_t k = 0; k < n; k++) {
                const double v = a[k] + s[k];
                if (v > m1) {
                    m2 = m1;
                    m1 = v;
                    k1 = k;
                    count = 1;
                } else if (v == m1) {
                    count++;
                } else if (v > m2) {
                    m2 = v;
                }
            }
            Y[i] = m1;
            Y2[i] = count > 1 ? m1 : m2; /* a tied maximum: the second largest is the maximum itself */
            arg[i] = k1;
        }
        for (Py_ssize_t i = 0; i < n; i++) {
            double *r = R + i * n;
            const double *s = S + i * n;
            const double y = Y[i];
            const Py_ssize_t j = arg[i];
            const double r_j = r[j];
            for (Py_ssize_t k = 0; k < n; k++) { /* branch free, so that it vectorises */
                r[k] = r[k] * keep + (s[k] - y) * nw;
            }
            /* at the row's maximum the largest competitor is the second maximum (with ties Y2 == Y) */
            r[j] = r_j * keep + (s[j] - Y2[i]) * nw;
        }
        /* availabilities: a(i,k) = min(0, r(k,k) + sum_{i' not in {i,k}} max(0, r(i',k))),
         * a(k,k) = sum_{i' != k} max(0, r(i',k)); T holds max(0, r) off the diagonal, r(k,k) on it */
        for (Py_ssize_t i = 0; i < n; i++) {
            const double *r = R + i * n;
            double *t = T + i * n;
            for (Py_ssize_t k = 0; k < n; k++) {
                t[k] = r[k] > 0.0 ? r[k] : 0.0;
            }
            t[i] = r[i];
        }
        memcpy(col, T, (size_t)n * sizeof(double));
        for (Py_ssize_t i = 1; i < n; i++) {
            const double *t = T + i * n;
            for (Py_ssize_t k = 0; k < n; k++) {
                col[k] += t[k];
            }
        }
        for (Py_ssize_t i = 0; i < n; i++) {
            double *a = A + i * n;
            const double *t = T + i * n;
            const double a_i = a[i];
            for (Py_ssize_t k = 0; k < n; k++) {
                const double v = col[k] - t[k];
                a[k] = a[k] * keep + (v > 0.0 ? 0.0 : v) * nw;
            }
            a[i] = a_i * keep + (col[i] - t[i]) * nw; /* the diagonal is not clipped */
        }
        /* exemplars: a(k,k) + r(k,k) > 0, unchanged for convergence_iter iterations */
        int same = 1, any = 0;
        for (Py_ssize_t k = 0; k < n; k++) {
            const unsigned char e = (A[k * n + k] + R[k * n + k]) > 0.0;
            same &= (e == E_prev[k]);
            any |= e;
            E[k] = e;
            E_prev[k] = e;
        }
        stable = (same && it > 0) ? stable + 1 : 0;
        if (it >= convergence_iter && stable >= convergence_iter - 1 && any) {
            converged = 1;
            break;
        }
    }
    *converged_out = converged;
    *n_iter_out = it < max_iter ? it + 1 : max_iter;
    free(buf);
    free(E_prev);
    free(arg);
    return 0;
}

/* The k-th smallest of a[0..n-1] (0-based), reordering a: Hoare's selection. */
static double
select_kth(double *a, Py_ssize_t n, Py_ssize_t k)
{
    Py_ssize_t lo = 0, hi = n - 1;
    while (lo < hi) {
        const double pivot = a[lo + (hi - lo) / 2];
        Py_ssize_t i = lo, j = hi;
        while (i <= j) {
            while (a[i] < pivot) i++;
            while (a[j] > pivot) j--;
            if (i <= j) {
                const double t = a[i];
                a[i] = a[j];
                a[j] = t;
                i++;
                j--;
            }
        }
        if (k <= j) {
            hi = j;
        } else if (k >= i) {
            lo = i;
        } else {
            break;
        }
    }
    return a[k];
}

/* numpy's median of the n*n entries of S: the middle one, or the mean of the two middle ones. */
static int
median(const double *S, size_t nn, double *out)
{
    double *a = (double *)malloc(nn * sizeof(double));
    if (a == NULL) return -1;
    memcpy(a, S, nn * sizeof(double));
    const Py_ssize_t h = (Py_ssize_t)(nn / 2);
    if (nn % 2) {
        *out = select_kth(a, (Py_ssize_t)nn, h);
    } else {
        const double hi = select_kth(a, (Py_ssize_t)nn, h);
        double lo = a[0]; /* after the selection, a[0..h-1] <= a[h]: the largest of them */
        for (Py_ssize_t i = 1; i < h; i++) {
            if (a[i] > lo) lo = a[i];
        }
        *out = (lo + hi) / 2.0;
    }
    free(a);
    return 0;
}

/* argmax_k S[i, I[k]] for row i, the first of equal maxima (numpy's argmax). */
static Py_ssize_t
nearest_exemplar(const double *S, Py_ssize_t n, Py_ssize_t i, const Py_ssize_t *I, Py_ssize_t K)
{
    Py_ssize_t best = 0;
    double v = S[i * n + I[0]];
    for (Py_ssize_t k = 1; k < K; k++) {
        if (S[i * n + I[k]] > v) {
            v = S[i * n + I[k]];
            best = k;
        }
    }
    return best;
}

/* scikit-learn's final step (lyrn_runtime.cluster._assign): E the exemplar flags. Returns M, or -1 when
 * out of memory. */
static Py_ssize_t
assign(const double *S, Py_ssize_t n, const unsigned char *E, long long *labels, long long *exemplars)
{
    Py_ssize_t K = 0;
    for (Py_ssize_t k = 0; k < n; k++) K += E[k] != 0;
    if (K == 0) {
        for (Py_ssize_t i = 0; i < n; i++) labels[i] = -1;
        return 0;
    }
    Py_ssize_t *I = (Py_ssize_t *)malloc((size_t)K * sizeof(Py_ssize_t));
    Py_ssize_t *c = (Py_ssize_t *)malloc((size_t)n * sizeof(Py_ssize_t));
    double *score = (double *)malloc((size_t)n * sizeof(double));
    unsigned char *seen = (unsigned char *)calloc((size_t)n, 1);
    if (I == NULL || c == NULL || score == NULL || seen == NULL) {
        free(I);
        free(c);
        free(score);
        free(seen);
        return -1;
    }
    K = 0;
    for (Py_ssize_t k = 0; k < n; k++) {
        if (E[k]) I[K++] = k;
    }
    for (int pass = 0; pass < 2; pass++) {
        for (Py_ssize_t i = 0; i < n; i++) c[i] = nearest_exemplar(S, n, i, I, K);
        for (Py_ssize_t k = 0; k < K; k++) c[I[k]] = k;
        if (pass == 1) break;
        /* refine: the member j maximising the sum over members i of S[i, j], summed in row order (as
         * scikit-learn's np.sum(axis=0)) */
        for (Py_ssize_t k = 0; k < K; k++) {
            for (Py_ssize_t j = 0; j < n; j++) score[j] = 0.0;
            Py_ssize_t first = -1;
            for (Py_ssize_t i = 0; i < n; i++) {
                if (c[i] != k) continue;
                const double *s = S + i * n;
                if (first < 0) {
                    first = i;
                    for (Py_ssize_t j = 0; j < n; j++) score[j] = s[j];
                } else {
                    for (Py_ssize_t j = 0; j < n; j++) score[j] += s[j];
                }
            }
            Py_ssize_t best = -1;
            double v = -INFINITY;
            for (Py_ssize_t j = 0; j < n; j++) {
                if (c[j] == k && (best < 0 || score[j] > v)) {
                    v = score[j];
                    best = j;
                }
            }
            I[k] = best;
        }
    }
    /* labels: the rank of each point's exemplar I[c[i]] among the sorted distinct exemplars */
    for (Py_ssize_t i = 0; i < n; i++) seen[I[c[i]]] = 1;
    Py_ssize_t M = 0;
    for (Py_ssize_t j = 0; j < n; j++) {
        if (seen[j]) {
            exemplars[M] = (long long)j;
            score[j] = (double)M++; /* score is free now: the rank of exemplar j */
        }
    }
    for (Py_ssize_t i = 0; i < n; i++) labels[i] = (long long)score[I[c[i]]];
    free(score);
    free(seen);
    free(I);
    free(c);
    return M;
}

static PyObject *
iterate(PyObject *self, PyObject *args)
{
    Py_buffer S, E;
    Py_ssize_t n;
    double damping;
    int max_iter, convergence_iter;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*w*ndii", &S, &E, &n, &damping, &max_iter, &convergence_iter)) {
        return NULL;
    }
    PyObject *result = NULL;
    if (n < 1 || S.len != n * n * (Py_ssize_t)sizeof(double) || E.len != n) {
        PyErr_Format(PyExc_ValueError, "need S of %zd x %zd float64 (%zd bytes, got %zd) and E of %zd bytes "
                     "(got %zd)", n, n, n * n * (Py_ssize_t)sizeof(double), S.len, n, E.len);
    } else if (!(damping >= 0.5 && damping < 1.0) || max_iter < 1 || convergence_iter < 1) {
        PyErr_SetString(PyExc_ValueError, "need 0.5 <= damping < 1, max_iter >= 1, convergence_iter >= 1");
    } else {
        int converged = 0, n_iter = 0, rc;
        Py_BEGIN_ALLOW_THREADS
        rc = message_passing((const double *)S.buf, (unsigned char *)E.buf, n, damping, max_iter,
                             convergence_iter, &converged, &n_iter);
        Py_END_ALLOW_THREADS
        if (rc != 0) {
            PyErr_NoMemory();
        } else {
            result = Py_BuildValue("(Oi)", converged ? Py_True : Py_False, n_iter);
        }
    }
    PyBuffer_Release(&S);
    PyBuffer_Release(&E);
    return result;
}

static int
cluster_all(double *S, const double *P, Py_ssize_t n, double preference, double scale, double damping,
            int max_iter, int convergence_iter, long long *labels, long long *exemplars, int *converged,
            int *n_iter, Py_ssize_t *M)
{
    const size_t nn = (size_t)n * (size_t)n;
    double pref = preference;
    if (isnan(preference)) {
        double med;
        if (median(S, nn, &med) != 0) return -1;
        pref = scale * med;
    }
    /* every off-diagonal similarity equal (N = 1 included): scikit-learn's rule, without iterating */
    int equal = 1;
    const double off0 = n > 1 ? S[1] : 0.0;
    for (Py_ssize_t i = 0; i < n && equal; i++) {
        for (Py_ssize_t k = 0; k < n; k++) {
            if (k != i && S[i * n + k] != off0) {
                equal = 0;
                break;
            }
        }
    }
    if (equal) {
        const int own = n > 1 && pref > off0; /* every point its own exemplar */
        for (Py_ssize_t i = 0; i < n; i++) labels[i] = own ? (long long)i : 0;
        for (Py_ssize_t i = 0; i < (own ? n : 1); i++) exemplars[i] = own ? (long long)i : 0;
        *M = own ? n : 1;
        *converged = 1;
        *n_iter = 0;
        return 0;
    }
    for (Py_ssize_t i = 0; i < n; i++) S[i * n + i] = pref;
    const double tiny100 = DBL_MIN * 100.0;
    for (size_t e = 0; e < nn; e++) {
        const double s = S[e];
        S[e] = s + (DBL_EPSILON * s + tiny100) * P[e];
    }
    unsigned char *E = (unsigned char *)calloc((size_t)n, 1);
    if (E == NULL) return -1;
    if (message_passing(S, E, n, damping, max_iter, convergence_iter, converged, n_iter) != 0) {
        free(E);
        return -1;
    }
    *M = assign(S, n, E, labels, exemplars);
    free(E);
    return *M < 0 ? -1 : 0;
}

static PyObject *
cluster(PyObject *self, PyObject *args)
{
    Py_buffer S, P, L, X;
    Py_ssize_t n;
    double preference, scale, damping;
    int max_iter, convergence_iter;
    (void)self;
    if (!PyArg_ParseTuple(args, "w*y*w*w*ndddii", &S, &P, &L, &X, &n, &preference, &scale, &damping,
                          &max_iter, &convergence_iter)) {
        return NULL;
    }
    PyObject *result = NULL;
    const Py_ssize_t nn8 = n * n * (Py_ssize_t)sizeof(double), n8 = n * (Py_ssize_t)sizeof(long long);
    if (n < 1 || S.len != nn8 || P.len != nn8 || L.len != n8 || X.len != n8) {
        PyErr_Format(PyExc_ValueError, "need S and P of %zd x %zd float64 (%zd bytes; got %zd and %zd) and "
                     "labels and exemplars of %zd int64 (got %zd and %zd bytes)", n, n, nn8, S.len, P.len, n,
                     L.len, X.len);
    } else if (!(damping >= 0.5 && damping < 1.0) || max_iter < 1 || convergence_iter < 1) {
        PyErr_SetString(PyExc_ValueError, "need 0.5 <= damping < 1, max_iter >= 1, convergence_iter >= 1");
    } else {
        int converged = 0, n_iter = 0, rc;
        Py_ssize_t M = 0;
        Py_BEGIN_ALLOW_THREADS
        rc = cluster_all((double *)S.buf, (const double *)P.buf, n, preference, scale, damping, max_iter,
                         convergence_iter, (long long *)L.buf, (long long *)X.buf, &converged, &n_iter, &M);
        Py_END_ALLOW_THREADS
        if (rc != 0) {
            PyErr_NoMemory();
        } else {
            result = Py_BuildValue("(Oin)", converged ? Py_True : Py_False, n_iter, M);
        }
    }
    PyBuffer_Release(&S);
    PyBuffer_Release(&P);
    PyBuffer_Release(&L);
    PyBuffer_Release(&X);
    return result;
}

static PyMethodDef methods[] = {
    {"cluster", cluster, METH_VARARGS,
     "cluster(S, P, labels, exemplars, n, preference, preference_scale, damping, max_iter, "
     "convergence_iter) -> (converged, n_iter, M): affinity propagation from the (n, n) similarities S "
     "(overwritten) with tie-breaking pattern P; see the file's header."},
    {"iterate", iterate, METH_VARARGS,
     "iterate(S, E, n, damping, max_iter, convergence_iter) -> (converged, n_iter): affinity "
     "propagation's message passing on the (n, n) float64 similarities S; E (n bytes) receives the "
     "exemplar flags of the last iteration."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_ap", "Affinity propagation's message passing in C (lyrn_runtime.cluster).",
    -1, methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC
PyInit__ap(void)
{
    return PyModule_Create(&module);
}
