/* The kinematic cLf rollout of lyrn datagen (lyrn_train.scene_sampler.rollout), in C.
 *
 * A sample's start pose is driven towards its goal by q <- q + dt * clip(gain * u(q), -qd_max, qd_max)
 * for up to 240 steps, u the cLf control of lyrn_runtime.lyapunov.clf_control. In numpy a step is about
 * 40 small-array calls (250-330 us); the rollouts were 71 % of a datagen worker's time. This file does
 * the same mathematics on plain arrays, for the mug's symmetry (continuous about the goal z axis, no
 * discrete flips):
 *   - forward kinematics of the standard DH chain, the space Jacobian and the body Jacobian of the tcp
 *     (lyrn_runtime.kinematics.fk_and_body_jacobian);
 *   - the symmetric goal, the weighted cLf value and gradient, vee(proj_se3(.)) (lyapunov.py);
 *   - u = -J^-1 g away from singularities, the Q-weighted damped inverse below sigma_threshold, the
 *     infinity-norm clamp (ClfConfig).
 * Two numerical steps differ from numpy's LAPACK calls, to rounding: the smallest singular value of J
 * comes from a one-sided Jacobi SVD and the 6x6 systems from Gaussian elimination with partial pivoting.
 * lyrn_train.scene_sampler keeps the numpy rollout as the reference and the fallback; the tests check
 * both against each other (steps and whole rollouts, the damped and clamped branches included).
 *
 * control(q, T_goal, dh, tcp, clf, u_out) -> V
 *   q: 6 float64; T_goal: 16 float64 (4x4, C order); dh: 18 float64 (d, a, alpha of the 6 links);
 *   tcp: 16 float64 (T_flange_tcp); clf: 5 float64 (sigma_threshold, damping_max, u_max, w_lateral,
 *   w_axial); u_out: writable 6 float64 receives u (rad/s). Returns V.
 * rollout(q, T_goal, dh, tcp, clf, qd_max, n_steps, dt, gain)
 *   q: writable 6 float64, the start pose on entry and the end pose on return; qd_max: 6 float64.
 *
 * Build with -ffp-contract=off (no fused multiply-add), as numpy's element-wise arithmetic.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <string.h>

typedef struct {
    double sigma_threshold, damping_max, u_max, w_lateral, w_axial;
} clf_params;

/* C = A B for 4x4 row-major matrices. */
static void
matmul4(const double *A, const double *B, double *C)
{
    for (int i = 0; i < 4; i++) {
        for (int j = 0; j < 4; j++) {
            double s = 0.0;
            for (int k = 0; k < 4; k++) {
                s += A[4 * i + k] * B[4 * k + j];
            }
            C[4 * i + j] = s;
        }
    }
}

/* T_base_tcp (4x4) and the body Jacobian Jb (6x6 row-major, rows (omega; v)) at q. */
static void
fk_and_body_jacobian(const double *q, const double *dh, const double *tcp, double *T, double *Jb)
{
    double F[7][16];
    double Js[36];
    memset(F[0], 0, sizeof(F[0]));
    F[0][0] = F[0][5] = F[0][10] = F[0][15] = 1.0;
    for (int i = 0; i < 6; i++) {
        const double ct = cos(q[i]), st = sin(q[i]);
        const double ca = cos(dh[12 + i]), sa = sin(dh[12 + i]);
        const double d = dh[i], a = dh[6 + i];
        const double L[16] = {ct, -st * ca, st * sa, a * ct, st, ct * ca, -ct * sa, a * st,
                              0.0, sa, ca, d, 0.0, 0.0, 0.0, 1.0};
        matmul4(F[i], L, F[i + 1]);
    }
    matmul4(F[6], tcp, T);
    for (int i = 0; i < 6; i++) { /* joint i+1 turns about z of frame i */
        const double *f = F[i];
        const double z[3] = {f[2], f[6], f[10]}, p[3] = {f[3], f[7], f[11]};
        Js[0 * 6 + i] = z[0];
        Js[1 * 6 + i] = z[1];
        Js[2 * 6 + i] = z[2];
        Js[3 * 6 + i] = p[1] * z[2] - p[2] * z[1];
        Js[4 * 6 + i] = p[2] * z[0] - p[0] * z[2];
        Js[5 * 6 + i] = p[0] * z[1] - p[1] * z[0];
    }
    /* Jb = [[R^T, 0], [-R^T [p]x, R^T]] Js */
    const double p[3] = {T[3], T[7], T[11]};
    const double S[9] = {0.0, -p[2], p[1], p[2], 0.0, -p[0], -p[1], p[0], 0.0};
    for (int c = 0; c < 6; c++) {
        double w[3], v[3];
        for (int r = 0; r < 3; r++) {
            w[r] = Js[r * 6 + c];
            v[r] = Js[(3 + r) * 6 + c] - (S[3 * r] * Js[c] + S[3 * r + 1] * Js[6 + c] + S[3 * r + 2] * Js[12 + c]);
        }
        for (int r = 0; r < 3; r++) { /* R^T row r = column r of R */
            Jb[r * 6 + c] = T[r] * w[0] + T[4 + r] * w[1] + T[8 + r] * w[2];
            Jb[(3 + r) * 6 + c] = T[r] * v[0] + T[4 + r] * v[1] + T[8 + r] * v[2];
        }
    }
}

/* Smallest singular value of a 6x6 matrix (one-sided Jacobi: rotate column pairs until orthogonal). */
static double
smallest_singular_value(const double *J)
{
    double U[36];
    memcpy(U, J, sizeof(U));
    for (int sweep = 0; sweep < 60; sweep++) {
        int rotated = 0;
        for (int i = 0; i < 5; i++) {
            for (int j = i + 1; j < 6; j++) {
                double alpha = 0.0, beta = 0.0, gamma = 0.0;
                for (int r = 0; r < 6; r++) {
                    alpha += U[r * 6 + i] * U[r * 6 + i];
                    beta += U[r * 6 + j] * U[r * 6 + j];
                    gamma += U[r * 6 + i] * U[r * 6 + j];
                }
                if (gamma == 0.0 || fabs(gamma) <= 1e-15 * sqrt(alpha * beta)) {
                    continue;
                }
                rotated = 1;
                const double zeta = (beta - alpha) / (2.0 * gamma);
                const double t = (zeta >= 0.0 ? 1.0 : -1.0) / (fabs(zeta) + sqrt(1.0 + zeta * zeta));
                const double c = 1.0 / sqrt(1.0 + t * t), s = c * t;
                for (int r = 0; r < 6; r++) {
                    const double ui = U[r * 6 + i], uj = U[r * 6 + j];
                    U[r * 6 + i] = c * ui - s * uj;
                    U[r * 6 + j] = s * ui + c * uj;
                }
            }
        }
        if (!rotated) {
            break;
        }
    }
    double s_min = INFINITY;
    for (int c = 0; c < 6; c++) {
        double n2 = 0.0;
        for (int r = 0; r < 6; r++) {
            n2 += U[r * 6 + c] * U[r * 6 + c];
        }
        s_min = fmin(s_min, sqrt(n2));
    }
    return s_min;
}

/* x = A^-1 b for a 6x6 A (Gaussian elimination, partial pivoting; A and b are overwritten).
 * Returns -1 for an exactly singular A (x is then left at 0). */
static int
solve6(double *A, double *b, double *x)
{
    for (int k = 0; k < 6; k++) {
        int piv = k;
        for (int r = k + 1; r < 6; r++) {
            if (fabs(A[r * 6 + k]) > fabs(A[piv * 6 + k])) {
                piv = r;
            }
        }
        if (A[piv * 6 + k] == 0.0) {
            memset(x, 0, 6 * sizeof(double));
            return -1;
        }
        if (piv != k) {
            for (int c = 0; c < 6; c++) {
                const double t = A[k * 6 + c];
                A[k * 6 + c] = A[piv * 6 + c];
                A[piv * 6 + c] = t;
            }
            const double t = b[k];
            b[k] = b[piv];
            b[piv] = t;
        }
        for (int r = k + 1; r < 6; r++) {
            const double f = A[r * 6 + k] / A[k * 6 + k];
            for (int c = k; c < 6; c++) {
                A[r * 6 + c] -= f * A[k * 6 + c];
            }
            b[r] -= f * b[k];
        }
    }
    for (int k = 5; k >= 0; k--) {
        double s = b[k];
        for (int c = k + 1; c < 6; c++) {
            s -= A[k * 6 + c] * x[c];
        }
        x[k] = s / A[k * 6 + k];
    }
    return 0;
}

/* V and u (6,) at q: lyrn_runtime.lyapunov.clf_control for the mug's symmetry. */
static double
clf_control(const double *q, const double *G, const double *dh, const double *tcp, const clf_params *cfg,
            double *u)
{
    double T[16], J[36];
    fk_and_body_jacobian(q, dh, tcp, T, J);
    /* symmetric goal: R_G = R_goal Rz(a), a = atan2(M10 - M01, M00 + M11), M = R_goal^T R_H */
    double M[9];
    for (int i = 0; i < 3; i++) {
        for (int j = 0; j < 3; j++) {
            M[3 * i + j] = G[i] * T[j] + G[4 + i] * T[4 + j] + G[8 + i] * T[8 + j];
        }
    }
    const double ang = atan2(M[3] - M[1], M[0] + M[4]);
    const double ca = cos(ang), sa = sin(ang);
    double RG[9];
    for (int i = 0; i < 3; i++) { /* R_goal @ [[c, -s, 0], [s, c, 0], [0, 0, 1]] */
        RG[3 * i + 0] = G[4 * i] * ca + G[4 * i + 1] * sa;
        RG[3 * i + 1] = G[4 * i] * (-sa) + G[4 * i + 1] * ca;
        RG[3 * i + 2] = G[4 * i + 2];
    }
    const double RH[9] = {T[0], T[1], T[2], T[4], T[5], T[6], T[8], T[9], T[10]};
    const double dp[3] = {T[3] - G[3], T[7] - G[7], T[11] - G[11]};
    const double W[3] = {cfg->w_lateral, cfg->w_lateral, cfg->w_axial};
    double e[3], we[3], Rwe[3];
    for (int i = 0; i < 3; i++) { /* e = R_G^T (p_H - p_G) */
        e[i] = RG[i] * dp[0] + RG[3 + i] * dp[1] + RG[6 + i] * dp[2];
        we[i] = W[i] * e[i];
    }
    double V_rot = 0.0, V_pos = 0.0;
    for (int i = 0; i < 9; i++) {
        V_rot += (RH[i] - RG[i]) * (RH[i] - RG[i]);
    }
    for (int i = 0; i < 3; i++) {
        V_pos += e[i] * we[i];
        Rwe[i] = RG[3 * i] * we[0] + RG[3 * i + 1] * we[1] + RG[3 * i + 2] * we[2];
    }
    /* gradient: skew part of R_H^T (R_H - R_G), and R_H^T R_G W e */
    double A[9];
    for (int i = 0; i < 3; i++) {
        for (int j = 0; j < 3; j++) {
            A[3 * i + j] = RH[i] * (RH[j] - RG[j]) + RH[3 + i] * (RH[3 + j] - RG[3 + j]) +
                           RH[6 + i] * (RH[6 + j] - RG[6 + j]);
        }
    }
    double g[6];
    g[0] = 0.5 * (A[7] - A[5]);
    g[1] = 0.5 * (A[2] - A[6]);
    g[2] = 0.5 * (A[3] - A[1]);
    for (int i = 0; i < 3; i++) {
        g[3 + i] = RH[i] * Rwe[0] + RH[3 + i] * Rwe[1] + RH[6 + i] * Rwe[2];
    }
    /* u = -J^-1 g, or the Q-weighted damped inverse near a singularity */
    const double s_min = smallest_singular_value(J);
    double Asys[36], b[6], x[6];
    if (s_min >= cfg->sigma_threshold) {
        memcpy(Asys, J, sizeof(Asys));
        memcpy(b, g, sizeof(b));
    } else {
        const double r = s_min / cfg->sigma_threshold;
        const double lam2 = cfg->damping_max * (1.0 - r * r);
        static const double Q[6] = {2.0, 2.0, 2.0, 1.0, 1.0, 1.0};
        for (int i = 0; i < 6; i++) {
            for (int j = 0; j < 6; j++) {
                double s = 0.0;
                for (int k = 0; k < 6; k++) {
                    s += J[k * 6 + i] * Q[k] * J[k * 6 + j];
                }
                Asys[i * 6 + j] = s + (i == j ? lam2 : 0.0);
            }
            double s = 0.0;
            for (int k = 0; k < 6; k++) {
                s += J[k * 6 + i] * Q[k] * g[k];
            }
            b[i] = s;
        }
    }
    solve6(Asys, b, x);
    double m = 0.0;
    for (int i = 0; i < 6; i++) {
        u[i] = -x[i];
        m = fmax(m, fabs(u[i]));
    }
    if (m > cfg->u_max) {
        const double f = cfg->u_max / m;
        for (int i = 0; i < 6; i++) {
            u[i] *= f;
        }
    }
    return 0.5 * (V_rot + V_pos);
}

static int
get_buffer(PyObject *obj, Py_buffer *view, Py_ssize_t n, int writable, const char *name)
{
    if (PyObject_GetBuffer(obj, view, writable ? PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS : PyBUF_C_CONTIGUOUS) < 0) {
        return -1;
    }
    if (view->len != n * (Py_ssize_t)sizeof(double)) {
        PyErr_Format(PyExc_ValueError, "%s must hold %zd float64 values, got %zd bytes", name, n, view->len);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

/* The six buffers of both calls: q, T_goal, dh, tcp, clf and a last (6,) one (u_out or qd_max), each
   released again when a later one is refused. */
static int
parse_common(PyObject *const *objs, Py_buffer *bufs, int q_writable, const char *last_name,
             int last_writable)
{
    static const char *names[] = {"q", "T_goal", "dh", "tcp", "clf", NULL};
    static const Py_ssize_t sizes[] = {6, 16, 18, 16, 5, 6};
    for (int i = 0; i < 6; i++) {
        const int writable = i == 0 ? q_writable : (i == 5 ? last_writable : 0);
        if (get_buffer(objs[i], &bufs[i], sizes[i], writable, i == 5 ? last_name : names[i]) < 0) {
            for (int j = 0; j < i; j++) {
                PyBuffer_Release(&bufs[j]);
            }
            return -1;
        }
    }
    return 0;
}

static clf_params
params_of(const double *c)
{
    clf_params p = {c[0], c[1], c[2], c[3], c[4]};
    return p;
}

static PyObject *
py_control(PyObject *self, PyObject *args)
{
    PyObject *objs[6];
    Py_buffer bufs[6];
    if (!PyArg_ParseTuple(args, "OOOOOO", &objs[0], &objs[1], &objs[2], &objs[3], &objs[4], &objs[5])) {
        return NULL;
    }
    if (parse_common(objs, bufs, 0, "u_out", 1) < 0) {
        return NULL;
    }
    const clf_params cfg = params_of((const double *)bufs[4].buf);
    const double V = clf_control((const double *)bufs[0].buf, (const double *)bufs[1].buf,
                                 (const double *)bufs[2].buf, (const double *)bufs[3].buf, &cfg,
                                 (double *)bufs[5].buf);
    for (int i = 0; i < 6; i++) {
        PyBuffer_Release(&bufs[i]);
    }
    return PyFloat_FromDouble(V);
}

static PyObject *
py_rollout(PyObject *self, PyObject *args)
{
    PyObject *objs[6];
    Py_buffer bufs[6];
    Py_ssize_t n_steps;
    double dt, gain;
    if (!PyArg_ParseTuple(args, "OOOOOOndd", &objs[0], &objs[1], &objs[2], &objs[3], &objs[4], &objs[5],
                          &n_steps, &dt, &gain)) {
        return NULL;
    }
    if (parse_common(objs, bufs, 1, "qd_max", 0) < 0) {
        return NULL;
    }
    double *q = (double *)bufs[0].buf;
    const double *G = (const double *)bufs[1].buf, *dh = (const double *)bufs[2].buf;
    const double *tcp = (const double *)bufs[3].buf, *qd_max = (const double *)bufs[5].buf;
    const clf_params cfg = params_of((const double *)bufs[4].buf);
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t step = 0; step < n_steps; step++) {
        double u[6];
        clf_control(q, G, dh, tcp, &cfg, u);
        for (int i = 0; i < 6; i++) { /* np.clip(gain * u, -qd_max, qd_max) */
            double qd = gain * u[i];
            qd = qd < -qd_max[i] ? -qd_max[i] : (qd > qd_max[i] ? qd_max[i] : qd);
            q[i] = q[i] + dt * qd;
        }
    }
    Py_END_ALLOW_THREADS
    for (int i = 0; i < 6; i++) {
        PyBuffer_Release(&bufs[i]);
    }
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"control", py_control, METH_VARARGS,
     "control(q, T_goal, dh, tcp, clf, u_out) -> V: the cLf value and control (u_out) at q; see the file's "
     "header."},
    {"rollout", py_rollout, METH_VARARGS,
     "rollout(q, T_goal, dh, tcp, clf, qd_max, n_steps, dt, gain): n_steps Euler steps of the clipped cLf "
     "control, q updated in place."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_rollout", "The kinematic cLf rollout of lyrn datagen, in C.",
    -1, methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC
PyInit__rollout(void)
{
    return PyModule_Create(&module);
}
