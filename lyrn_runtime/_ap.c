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
 * The GIL is released while the loop runs.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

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

static PyMethodDef methods[] = {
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
