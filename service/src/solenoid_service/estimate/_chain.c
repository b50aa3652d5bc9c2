/* The per-frame estimation chain of one board, compiled: ADC codes -> STATE numbers and flags.
 *
 * solenoid_service.estimate._chain.Chain holds one board's stream state (the demodulator's
 * partial window, the saturated sample indices, the carried resistance, the WARMUP count, the
 * Kalman or direct estimator's state, the record sequence number) and turns each run of raw
 * codes into the rows of its STATE records in one call. It is the same arithmetic as the
 * Python/numpy reference chain (runtime/pipeline.py BoardPipeline, estimate/dsp.py,
 * estimate/inductance.py, estimate/models.py, estimate/observer.py), operation for operation
 * where rounding could matter; tests/service_dsp/test_chain_equal.py holds the two equal.
 *
 * Why the CPython C API (not ctypes or cffi over a plain C library): a frame is ~1 window, so the
 * call itself is the cost to beat. A method call on an extension type parses a handful of
 * arguments and reads the code arrays through the buffer protocol in well under a microsecond;
 * ctypes needs a pointer conversion per array and a Python-level wrapper per call (several
 * microseconds), and cffi would be a new build and run-time dependency. The extension needs
 * Python.h only (no numpy headers: arrays come in through the buffer protocol and results go
 * out as Python floats), is built by setuptools at install (service/setup.py), and needs no
 * compiler, cache or writable directory at start.
 *
 * Position models: the quadratic, the surface and the table x(L, |I|) (TableCalibration: bilinear,
 * NaN cells out of range; its force law inverts the row interpolated at that current, held at the
 * row's ends, and its stiffness is the reference's 1 um central difference of that force).
 *
 * Everything that depends only on the configuration (the demodulation basis and its
 * pseudo-inverse, the calibration's constants, the estimator's settings, the flag bits) is
 * computed in Python once (estimate/chain.py) and handed to the constructor as a dict.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <string.h>

#define MODEL_QUADRATIC 0
#define MODEL_SURFACE 1
#define MODEL_TABLE 2
#define EST_KALMAN 0
#define EST_DIRECT 1
#define METHOD_IMPEDANCE 0
#define METHOD_EQ18 1

/* 6-point Gauss-Legendre on [0, 1], set from the dict (the same nodes as observer.py). */
#define N_GL 6
#define DAMPED_SERIES_TERMS 24 /* observer.DAMPED_SERIES_TERMS */

typedef struct {
    double *c; /* row-major (np, nq) */
    int np, nq;
} Poly2;

typedef struct {
    PyObject_HEAD
    /* ---- configuration */
    double v_off, v_scale, i_off, i_scale, code_max;
    int N, W, hop, npar, trend;
    double *both; /* (W, 2 npar) row-major: [A^+; Q^T]^T */
    double *rot_re, *rot_im; /* (N) */
    double fs, omega;
    int method;
    double min_idc, k2;
    double r_initial;
    int temp_ok;
    double t_rref, t_tref, t_alpha;
    int has_cal, model;
    double qa, qb, qc, lmin, lmax, xlo, xhi, qsign;
    double s_lc, s_ls, s_xc, s_xs, s_is, s_imax, s_xmin, s_xmax;
    Poly2 pc, dl1, dl2;
    /* TableCalibration: grids, table and its per-row dx/dL (row-major (n_i, n_l)), the rows'
     * direction, and the row interpolated at the last |I| asked (rows and grads scratch). */
    int t_nl, t_ni;
    double *t_lg, *t_ig, *t_pos, *t_grad, t_dir;
    double *t_row, *t_rgrad;
    int t_cached, t_row_ok;
    double t_cur, t_lo, t_hi;
    double mass, spring_k, x0, alpha, damping, beta; /* damping c (N s/m), beta = c / (2 m) */
    double stroke_lo, stroke_hi, min_carrier_a, max_std;
    int nsm_k;       /* the LOW_CARRIER gate's noise average over K windows (inductance.NoiseSmoother) */
    double nsm_clip; /* NOISE_CLIP_RATIO */
    int estimator, predicts;
    double kr, kqa, kqf, kp0v, kp0f, krestart;
    int magstiff;
    double tau;
    int inertia;
    double gl_nodes[N_GL], gl_weights[N_GL];
    long long f_sat, f_gap, f_idc, f_oor, f_pred, f_warm, f_valid, f_noest, f_calbad, f_lowc, f_invalidating;
    long long warmup_n;
    double f32max;
    /* ---- demodulator state */
    double *bv, *bi;
    Py_ssize_t cap, n_buf;
    long long tail_start, next_index;
    int has_next, demod_gap_pending;
    /* ---- pipeline state */
    long long *sat;
    Py_ssize_t sat_n, sat_cap;
    int gap_flag_pending;
    double r_last;
    long long used_total;
    unsigned long seq;
    int has_last_valid;
    double last_valid;
    double *last_std;
    Py_ssize_t last_std_n, last_std_cap;
    double nsm_v, nsm_i; /* averaged residual variances (V^2, A^2) */
    long long nsm_n;     /* windows in the average since it (re)started */
    /* ---- Kalman state */
    int kinit;
    double ks[3], kP[9], kt, ki_last, kfmag_last;
    /* ---- direct state */
    int dhas_t;
    double dt_last, dy1, dy2, dv, da;
    long long dn;
} Chain;

/* ------------------------------------------------------------------------- dict helpers */
static int get_d(PyObject *d, const char *key, double *out) {
    PyObject *v = PyDict_GetItemString(d, key); /* borrowed */
    if (v == NULL) {
        PyErr_Format(PyExc_KeyError, "Chain: missing parameter %s", key);
        return -1;
    }
    *out = PyFloat_AsDouble(v);
    if (*out == -1.0 && PyErr_Occurred()) return -1;
    return 0;
}

static int get_i(PyObject *d, const char *key, long long *out) {
    PyObject *v = PyDict_GetItemString(d, key);
    if (v == NULL) {
        PyErr_Format(PyExc_KeyError, "Chain: missing parameter %s", key);
        return -1;
    }
    *out = PyLong_AsLongLong(v);
    if (*out == -1 && PyErr_Occurred()) return -1;
    return 0;
}

static int get_int(PyObject *d, const char *key, int *out) {
    long long v;
    if (get_i(d, key, &v) < 0) return -1;
    *out = (int)v;
    return 0;
}

/* A float64 C-contiguous buffer of exactly n values, copied into fresh memory. */
static double *get_array(PyObject *d, const char *key, Py_ssize_t n) {
    PyObject *v = PyDict_GetItemString(d, key);
    Py_buffer view;
    double *out;
    if (v == NULL) {
        PyErr_Format(PyExc_KeyError, "Chain: missing parameter %s", key);
        return NULL;
    }
    if (PyObject_GetBuffer(v, &view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return NULL;
    if (view.itemsize != 8 || view.format == NULL || strcmp(view.format, "d") != 0 || view.len != n * 8) {
        PyBuffer_Release(&view);
        PyErr_Format(PyExc_ValueError, "Chain: %s must be %zd contiguous float64 values", key, n);
        return NULL;
    }
    out = PyMem_Malloc(n > 0 ? n * sizeof(double) : sizeof(double));
    if (out == NULL) {
        PyBuffer_Release(&view);
        PyErr_NoMemory();
        return NULL;
    }
    memcpy(out, view.buf, n * sizeof(double));
    PyBuffer_Release(&view);
    return out;
}

static int get_poly(PyObject *d, const char *key, Poly2 *p) {
    char name[64];
    long long np_, nq;
    snprintf(name, sizeof name, "%s_np", key);
    if (get_i(d, name, &np_) < 0) return -1;
    snprintf(name, sizeof name, "%s_nq", key);
    if (get_i(d, name, &nq) < 0) return -1;
    if (np_ < 1 || nq < 1) {
        PyErr_Format(PyExc_ValueError, "Chain: %s needs a non-empty shape", key);
        return -1;
    }
    p->np = (int)np_;
    p->nq = (int)nq;
    p->c = get_array(d, key, (Py_ssize_t)(np_ * nq));
    return p->c == NULL ? -1 : 0;
}

/* ------------------------------------------------------------------------- models */
/* sum_{p, q} c[p, q] s**p u**q, Horner in both variables (models._horner2's order). */
static double horner2(const Poly2 *c, double s, double u) {
    double acc = 0.0;
    for (int p = c->np - 1; p >= 0; p--) {
        double col = 0.0;
        for (int q = c->nq - 1; q >= 0; q--) col = col * u + c->c[p * c->nq + q];
        acc = acc * s + col;
    }
    return acc;
}

/* ---- TableCalibration (models.py), operation for operation */

/* TableCalibration._locate for one query: segment j, fraction in it; returns the inside mask
 * (NaN -> outside). np.searchsorted(side="right") - 1, clipped to [0, n - 2]. */
static int t_locate(const double *g, int n, double q, int *j_out, double *frac) {
    int ok = (q >= g[0]) && (q <= g[n - 1]);
    double qq = ok ? q : g[0];
    int lo = 0, hi = n; /* first index with g[idx] > qq */
    while (lo < hi) {
        int mid = (lo + hi) / 2;
        if (g[mid] <= qq) lo = mid + 1; else hi = mid;
    }
    int j = lo - 1;
    if (j < 0) j = 0;
    if (j > n - 2) j = n - 2;
    *j_out = j;
    *frac = (qq - g[j]) / (g[j + 1] - g[j]);
    return ok;
}

/* TableCalibration._lerp: exactly a at frac == 0 and b at frac == 1, even when the other is NaN. */
static inline double t_lerp(double a, double b, double f) { return f == 0 ? a : (f == 1 ? b : a + f * (b - a)); }

/* TableCalibration.position_range_m from the current row: nanmin, nanmax (NaN when all NaN). */
static void t_range(const double *row, int n, double *lo, double *hi) {
    double mn = NAN, mx = NAN;
    for (int k = 0; k < n; k++) {
        double v = row[k];
        if (isnan(v)) continue;
        if (isnan(mn) || v < mn) mn = v;
        if (isnan(mx) || v > mx) mx = v;
    }
    *lo = mn;
    *hi = mx;
}

/* TableCalibration._rows at |I| = cur: the table's rows (and dx/dL rows) interpolated at that
 * current into t_row, t_rgrad; NaN when the current is off the grid. Returns the inside mask. The
 * last current's row is kept: a window asks for it several times (position, then the force law). */
static int t_rows(Chain *c, double cur) {
    if (c->t_cached && cur == c->t_cur) return c->t_row_ok;
    int j, nl = c->t_nl;
    double f;
    int ok = t_locate(c->t_ig, c->t_ni, cur, &j, &f);
    const double *a = c->t_pos + (Py_ssize_t)j * nl, *b = a + nl;
    const double *ga = c->t_grad + (Py_ssize_t)j * nl, *gb = ga + nl;
    for (int k = 0; k < nl; k++) {
        c->t_row[k] = ok ? t_lerp(a[k], b[k], f) : NAN;
        c->t_rgrad[k] = ok ? t_lerp(ga[k], gb[k], f) : NAN;
    }
    t_range(c->t_row, nl, &c->t_lo, &c->t_hi);
    c->t_row_ok = ok;
    c->t_cached = !isnan(cur);
    c->t_cur = cur;
    return ok;
}

/* TableCalibration._invert's dx/dL at xq on the current row (NaN when xq is in no segment): the
 * first segment x0 <= xq <= x1 of the row made increasing in x (reversed when the rows fall). */
static double t_dxdl(const Chain *c, double xq) {
    int nl = c->t_nl;
    for (int k = 0; k < nl - 1; k++) {
        int ia = c->t_dir < 0 ? nl - 1 - k : k, ib = c->t_dir < 0 ? nl - 2 - k : k + 1;
        double xa = c->t_row[ia], xb = c->t_row[ib];
        if (xa <= xq && xq <= xb) {
            double f = (xq - xa) / (xb - xa);
            return t_lerp(c->t_rgrad[ia], c->t_rgrad[ib], f);
        }
    }
    return NAN;
}

/* np.clip(x, lo, hi) for floats: NPY_MIN(NPY_MAX(x, lo), hi), NaN in x, lo or hi gives NaN. */
static inline double np_clip(double x, double lo, double hi) {
    double t = isnan(x) ? x : (x > lo ? x : lo);
    return isnan(t) ? t : (t < hi ? t : hi);
}

/* Calibration.force_mag_n for a table: dL/dx at x clipped into the row's range at that current. */
static double t_force(Chain *c, double x, double i) {
    t_rows(c, fabs(i));
    double dldx = 1.0 / t_dxdl(c, np_clip(x, c->t_lo, c->t_hi));
    return 0.5 * c->alpha * fabs(dldx) * i * i;
}

/* TableCalibration.evaluate for one window. */
static void t_evaluate(Chain *c, double lh, double cur, double *x, int *ok, double *dldx) {
    int k;
    double f;
    t_rows(c, fabs(cur));
    int in = t_locate(c->t_lg, c->t_nl, lh, &k, &f);
    double xv = in ? t_lerp(c->t_row[k], c->t_row[k + 1], f) : NAN;
    double dxdl = t_lerp(c->t_rgrad[k], c->t_rgrad[k + 1], f);
    int good = isfinite(xv) != 0;
    *ok = good;
    *x = xv;
    *dldx = good ? 1.0 / dxdl : NAN;
}

/* Calibration.position.evaluate for one window: position, in_range, dL/dx. */
static void position_eval(Chain *c, double lh, double cur, double *x, int *ok, double *dldx) {
    if (c->model == MODEL_TABLE) {
        t_evaluate(c, lh, cur, x, ok, dldx);
        return;
    }
    if (c->model == MODEL_QUADRATIC) {
        int in = (lh >= c->lmin) && (lh <= c->lmax);
        *ok = in;
        *x = in ? (c->qa * lh + c->qb) * lh + c->qc : NAN;
        *dldx = in ? 1.0 / (2.0 * c->qa * lh + c->qb) : NAN;
        return;
    }
    double k4 = cur / c->s_is;
    double u = k4 * k4;
    double xv = horner2(&c->pc, (lh - c->s_lc) / c->s_ls, u);
    int in = (c->s_xmin <= xv) && (xv <= c->s_xmax) && (fabs(cur) <= c->s_imax);
    *ok = in;
    *x = in ? xv : NAN;
    *dldx = in ? horner2(&c->dl1, (xv - c->s_xc) / c->s_xs, u) / c->s_xs : NAN;
}

/* Python's min(a, b) and max(a, b): the first argument unless the second compares smaller
 * (larger), so a NaN first argument stays NaN (fmin and fmax would drop it). */
static inline double pmin(double a, double b) { return b < a ? b : a; }
static inline double pmax(double a, double b) { return b > a ? b : a; }

/* Calibration.force_mag_and_stiffness: (F_mag, dF_mag/dx), the law held at the range's edge. */
static void force_law(Chain *c, double x, double i, double *f, double *g) {
    if (c->model == MODEL_TABLE) {
        /* force_mag_n, and magnetic_stiffness_n_per_m's central difference (step 1 um) */
        double step = 1e-6;
        *f = t_force(c, x, i);
        *g = (t_force(c, x + step, i) - t_force(c, x - step, i)) / (2.0 * step);
        return;
    }
    if (c->model == MODEL_QUADRATIC) {
        int inside = (c->xlo <= x) && (x <= c->xhi);
        double xc = pmin(pmax(x, c->xlo), c->xhi);
        double d = c->qb * c->qb - 4.0 * c->qa * (c->qc - xc);
        if (!(d > 0)) {
            *f = NAN;
            *g = NAN;
            return;
        }
        *f = 0.5 * c->alpha * i * i / sqrt(d);
        *g = inside ? -c->alpha * c->qa * i * i / (d * sqrt(d)) : 0.0;
        return;
    }
    int inside = (c->s_xmin <= x) && (x <= c->s_xmax);
    double xc = pmin(pmax(x, c->s_xmin), c->s_xmax);
    double ic = copysign(pmin(fabs(i), c->s_imax), i);
    double k4 = ic / c->s_is;
    double u = k4 * k4;
    double s = (xc - c->s_xc) / c->s_xs;
    double d1 = horner2(&c->dl1, s, u) / c->s_xs;
    *f = 0.5 * c->alpha * fabs(d1) * i * i;
    if (inside) {
        double d2 = horner2(&c->dl2, s, u) / (c->s_xs * c->s_xs);
        *g = 0.5 * c->alpha * copysign(1.0, d1) * d2 * i * i;
    } else {
        *g = 0.0;
    }
}


/* ------------------------------------------------------------------------- Kalman filter */
static void osc(double lam, double t, double *c, double *s1, double *s2) {
    double z = -lam * t * t;
    if (fabs(z) < 1e-2) {
        *c = 1.0 + z * (0.5 + z * (1.0 / 24 + z * (1.0 / 720 + z / 40320)));
        *s1 = t * (1.0 + z * (1.0 / 6 + z * (1.0 / 120 + z * (1.0 / 5040 + z / 362880))));
        *s2 = t * t * (0.5 + z * (1.0 / 24 + z * (1.0 / 720 + z * (1.0 / 40320 + z / 3628800))));
        return;
    }
    if (lam > 0) {
        double w = sqrt(lam);
        *c = cos(w * t);
        *s1 = sin(w * t) / w;
        *s2 = (1.0 - *c) / lam;
        return;
    }
    double w = sqrt(-lam);
    *c = cosh(w * t);
    *s1 = sinh(w * t) / w;
    *s2 = (1.0 - *c) / lam;
}

/* observer._damped_oscillator_functions: P00, P01, S2 of x'' + 2 beta x' + lam x = u by their power
 * series, within its reach (max(sqrt|lam|, 2|beta|) t <= 1). Beyond it (a long gap), by scaling and
 * squaring: the augmented transition E(t) = [[P00, P01, S2], [-lam P01, P11, P01], [0, 0, 1]]
 * (x, v and a unit constant input) obeys E(2h) = E(h)^2, so E at t / 2^s within reach is squared
 * s times; the reference takes the general Van Loan expm there, the same matrix to rounding. */
static void dosc_series(double lam, double beta, double t, double *p00, double *p01, double *s2) {
    double bt = 2.0 * beta * t, lt = lam * t * t;
    double p0 = 1.0, p1 = 0.0, q0 = 0.0, q1 = t, r0 = 0.0, r1 = 0.5 * t * t;
    double sp = 1.0, sq = t, sr = r1;
    for (int n = 0; n < DAMPED_SERIES_TERMS; n++) {
        double d = 1.0 / ((double)(n + 2) * (n + 1)), dr = 1.0 / ((double)(n + 3) * (n + 2)), nx;
        nx = -(bt * (n + 1) * p1 + lt * p0) * d;
        p0 = p1;
        p1 = nx;
        nx = -(bt * (n + 1) * q1 + lt * q0) * d;
        q0 = q1;
        q1 = nx;
        nx = -(bt * (n + 2) * r1 + lt * r0) * dr;
        r0 = r1;
        r1 = nx;
        sp += p1;
        sq += q1;
        sr += r1;
    }
    *p00 = sp;
    *p01 = sq;
    *s2 = sr;
}

static void dosc(double lam, double beta, double t, double *p00, double *p01, double *s2) {
    double reach = fmax(sqrt(fabs(lam)), 2.0 * fabs(beta)) * t;
    if (!(reach > 1.0)) {
        dosc_series(lam, beta, t, p00, p01, s2);
        return;
    }
    int sq = (int)ceil(log2(reach));
    double h = ldexp(t, -sq), a, b, g;
    dosc_series(lam, beta, h, &a, &b, &g);
    /* E = [[e00, e01, e02], [e10, e11, e12], [0, 0, 1]] */
    double e00 = a, e01 = b, e02 = g, e10 = -lam * b, e11 = a - 2.0 * beta * b, e12 = b;
    for (int k = 0; k < sq; k++) {
        double n00 = e00 * e00 + e01 * e10, n01 = e00 * e01 + e01 * e11, n02 = e00 * e02 + e01 * e12 + e02;
        double n10 = e10 * e00 + e11 * e10, n11 = e10 * e01 + e11 * e11, n12 = e10 * e02 + e11 * e12 + e12;
        e00 = n00;
        e01 = n01;
        e02 = n02;
        e10 = n10;
        e11 = n11;
        e12 = n12;
    }
    *p00 = e00;
    *p01 = e01;
    *s2 = e02;
}

/* out = a b a^T (3x3) */
static void abat(const double *a, const double *b, double *out) {
    double t[9];
    for (int r = 0; r < 3; r++)
        for (int col = 0; col < 3; col++)
            t[r * 3 + col] = a[r * 3 + 0] * b[0 * 3 + col] + a[r * 3 + 1] * b[1 * 3 + col] + a[r * 3 + 2] * b[2 * 3 + col];
    for (int r = 0; r < 3; r++)
        for (int col = 0; col < 3; col++)
            out[r * 3 + col] = t[r * 3 + 0] * a[col * 3 + 0] + t[r * 3 + 1] * a[col * 3 + 1] + t[r * 3 + 2] * a[col * 3 + 2];
}

/* KalmanEstimator._predict: s, P over dt at current i (in place into so, Po). The process noise is
 * the 6-point Gauss-Legendre quadrature of Phi(s) Qc Phi(s)^T, over one interval while
 * sqrt(|lam|) dt <= 1 (the Python method's closed form) and over ceil(sqrt(|lam|) dt) equal
 * intervals beyond (where the Python method takes the general Van Loan expm: the same integral,
 * exact to rounding either way). */
static void kf_predict(Chain *c, const double *s, const double *P, double dt, double i, double *so, double *Po,
                       int with_noise) {
    if (dt <= 0) {
        memcpy(so, s, 3 * sizeof(double));
        memcpy(Po, P, 9 * sizeof(double));
        return;
    }
    double m = c->mass, k = c->spring_k, x_hat = s[0], f_mag, g;
    force_law(c, x_hat, i, &f_mag, &g);
    if (!isfinite(f_mag)) {
        f_mag = c->kfmag_last;
        g = 0.0;
    } else {
        c->kfmag_last = f_mag;
    }
    if (!(c->magstiff && isfinite(g))) g = 0.0;
    double lam = (k + g) / m, beta = c->beta;
    double c_in = (k * c->x0 - f_mag + g * x_hat) / m;
    double inv_m = 1.0 / m;
    double cc, s1, s2, c11;
    if (beta == 0.0) {
        osc(lam, dt, &cc, &s1, &s2);
        c11 = cc;
    } else {
        dosc(lam, beta, dt, &cc, &s1, &s2);
        c11 = cc - 2.0 * beta * s1;
    }
    double phi[9] = {cc, s1, -s2 * inv_m, -lam * s1, c11, -s1 * inv_m, 0.0, 0.0, 1.0};
    double gam0 = s2 * c_in, gam1 = s1 * c_in;
    for (int r = 0; r < 3; r++) so[r] = phi[r * 3 + 0] * s[0] + phi[r * 3 + 1] * s[1] + phi[r * 3 + 2] * s[2];
    so[0] += gam0;
    so[1] += gam1;
    abat(phi, P, Po);
    if (!with_noise) return;
    double reach = fmax(sqrt(fabs(lam)), 2.0 * fabs(beta)) * dt;
    int n_int = reach <= 1.0 ? 1 : (int)ceil(reach);
    double h = dt / n_int;
    double q00 = 0, q01 = 0, q02 = 0, q11 = 0, q12 = 0, q22 = 0;
    double q_a = c->kqa, q_f = c->kqf;
    for (int seg = 0; seg < n_int; seg++) {
        for (int n = 0; n < N_GL; n++) {
            double ca, a1, a2, tn = n_int == 1 ? c->gl_nodes[n] * dt : (seg + c->gl_nodes[n]) * h;
            if (beta == 0.0) {
                osc(lam, tn, &ca, &a1, &a2);
            } else {
                dosc(lam, beta, tn, &ca, &a1, &a2);
                ca -= 2.0 * beta * a1; /* P11, the v column's v */
            }
            double fw = c->gl_weights[n] * (n_int == 1 ? dt : h);
            double fx = -a2 * inv_m, fv = -a1 * inv_m;
            q00 += fw * (q_a * a1 * a1 + q_f * fx * fx);
            q01 += fw * (q_a * a1 * ca + q_f * fx * fv);
            q02 += fw * q_f * fx;
            q11 += fw * (q_a * ca * ca + q_f * fv * fv);
            q12 += fw * q_f * fv;
            q22 += fw * q_f;
        }
    }
    Po[0] += q00;
    Po[1] += q01;
    Po[3] += q01;
    Po[2] += q02;
    Po[6] += q02;
    Po[4] += q11;
    Po[5] += q12;
    Po[7] += q12;
    Po[8] += q22;
}

typedef struct {
    double x, v, fe, fm;
    int used;
} Est;

static void nan_est(Est *e) {
    e->x = e->v = e->fe = e->fm = NAN;
    e->used = 0;
}

static void kf_reset(Chain *c) {
    c->kinit = 0;
    c->ki_last = 0.0;
    c->kfmag_last = 0.0;
}

/* KalmanEstimator._report: a copy predicted to t_rep, without process noise. */
static void kf_report(Chain *c, double t_rep, double i, int used, Est *e) {
    double s[3], P[9], f, g;
    kf_predict(c, c->ks, c->kP, t_rep - c->kt, i, s, P, 0);
    force_law(c, s[0], i, &f, &g);
    if (!isfinite(f)) f = c->kfmag_last;
    e->x = s[0];
    e->v = s[1];
    e->fe = s[2];
    e->fm = f;
    e->used = used;
}

/* KalmanEstimator.update */
static int kf_update(Chain *c, double t, double x, double i, int valid, double t_rep, Est *e) {
    if (c->kinit && !(t > c->kt)) {
        PyErr_SetString(PyExc_ValueError, "t_s must increase");
        return -1;
    }
    int use = valid && isfinite(x) && isfinite(i);
    if (!isfinite(i)) i = c->ki_last;
    double s[3], P[9];
    int restart = 0;
    if (c->kinit) {
        kf_predict(c, c->ks, c->kP, t - c->kt, i, s, P, 1);
        restart = use && P[0] > c->krestart; /* an uninformative prior (KalmanEstimator.__init__) */
    }
    if (!c->kinit || restart) {
        if (!use) {
            nan_est(e);
            return 0;
        }
        double f, g;
        force_law(c, x, i, &f, &g);
        double f0 = c->spring_k * (c->x0 - x) - f;
        c->ks[0] = x;
        c->ks[1] = 0.0;
        c->ks[2] = f0;
        memset(c->kP, 0, sizeof c->kP);
        c->kP[0] = c->kr;
        c->kP[4] = c->kp0v;
        c->kP[8] = c->kp0f;
        c->kt = t;
        c->ki_last = i;
        c->kinit = 1;
        kf_report(c, t_rep, i, 1, e);
        return 0;
    }
    if (use) {
        double innov = x - s[0];
        double s_var = P[0] + c->kr;
        double gain[3] = {P[0] / s_var, P[3] / s_var, P[6] / s_var};
        for (int a = 0; a < 3; a++) s[a] = s[a] + gain[a] * innov;
        double ikh[9] = {1.0 - gain[0], 0.0, 0.0, -gain[1], 1.0, 0.0, -gain[2], 0.0, 1.0};
        double tmp[9];
        abat(ikh, P, tmp);
        for (int a = 0; a < 3; a++)
            for (int b = 0; b < 3; b++) P[a * 3 + b] = tmp[a * 3 + b] + c->kr * (gain[a] * gain[b]);
    }
    int ok = 1;
    for (int a = 0; a < 3; a++) ok &= isfinite(s[a]) != 0;
    for (int a = 0; a < 9; a++) ok &= isfinite(P[a]) != 0;
    if (!ok) {
        kf_reset(c);
        nan_est(e);
        return 0;
    }
    memcpy(c->ks, s, sizeof s);
    memcpy(c->kP, P, sizeof P);
    c->kt = t;
    c->ki_last = i;
    kf_report(c, t_rep, i, use, e);
    return 0;
}

/* ------------------------------------------------------------------------- direct estimator */
static void direct_reset(Chain *c) {
    c->dhas_t = 0;
    c->dy1 = c->dy2 = 0.0;
    c->dv = 0.0;
    c->da = 0.0;
    c->dn = 0;
}

static int direct_update(Chain *c, double t, double x, double i, int valid, Est *e) {
    if (c->dhas_t && !(t > c->dt_last)) {
        PyErr_SetString(PyExc_ValueError, "t_s must increase");
        return -1;
    }
    if (!valid || !isfinite(x) || !isfinite(i)) {
        nan_est(e);
        return 0;
    }
    if (!c->dhas_t) {
        c->dy1 = c->dy2 = x;
        c->dv = c->da = 0.0;
    } else {
        double dt = t - c->dt_last;
        double beta = -expm1(-dt / c->tau);
        c->dy1 += beta * (x - c->dy1);
        double y2_new = c->dy2 + beta * (c->dy1 - c->dy2);
        double v_new = (y2_new - c->dy2) / dt;
        c->da = c->dn >= 2 ? (v_new - c->dv) / dt : 0.0;
        c->dv = v_new;
        c->dy2 = y2_new;
    }
    c->dt_last = t;
    c->dhas_t = 1;
    c->dn += 1;
    double f, g;
    force_law(c, x, i, &f, &g);
    double f_spr = c->spring_k * (c->x0 - x);
    double inertia = c->inertia ? c->mass * c->da : 0.0;
    double damping = c->damping * c->dv;
    e->x = x;
    e->v = c->dv;
    e->fe = f_spr - f - inertia - damping;
    e->fm = f;
    e->used = 1;
    return 0;
}

/* ------------------------------------------------------------------------- the type */
static void chain_reset_state(Chain *c) {
    c->n_buf = 0;
    c->tail_start = 0;
    c->next_index = 0;
    c->has_next = 0;
    c->demod_gap_pending = 0;
    c->sat_n = 0;
    c->gap_flag_pending = 0;
    c->r_last = c->r_initial;
    c->used_total = 0;
    c->seq = 0;
    c->has_last_valid = 0;
    c->last_valid = NAN;
    c->last_std_n = 0;
    c->nsm_v = 0.0;
    c->nsm_i = 0.0;
    c->nsm_n = 0;
    kf_reset(c);
    direct_reset(c);
}

/* One window through the gate's noise average: inductance.NoiseSmoother.update, the same
 * operations in the same order. (vres, ires): the window's residual RMS; gv, gi: the variances the
 * gate uses, max(average, own), or the own one while nothing is averaged or where it is not finite. */
static void noise_update(Chain *c, double vres, double ires, int restart, int skip, double *gv, double *gi) {
    double xv = vres * vres, xi = ires * ires;
    if (restart) c->nsm_n = 0;
    if (!skip && isfinite(xv) && isfinite(xi)) {
        if (c->nsm_n == 0) {
            c->nsm_v = xv;
            c->nsm_i = xi;
        } else {
            long long n1 = c->nsm_n + 1;
            double w = 1.0 / (double)(n1 < c->nsm_k ? n1 : c->nsm_k);
            double cv = c->nsm_clip * c->nsm_v, ci = c->nsm_clip * c->nsm_i;
            double ev = c->nsm_v > 0.0 ? (cv < xv ? cv : xv) : xv;
            double ei = c->nsm_i > 0.0 ? (ci < xi ? ci : xi) : xi;
            c->nsm_v = (1.0 - w) * c->nsm_v + w * ev;
            c->nsm_i = (1.0 - w) * c->nsm_i + w * ei;
        }
        c->nsm_n++;
    }
    *gv = c->nsm_n == 0 || !isfinite(xv) ? xv : (xv > c->nsm_v ? xv : c->nsm_v);
    *gi = c->nsm_n == 0 || !isfinite(xi) ? xi : (xi > c->nsm_i ? xi : c->nsm_i);
}

static void Chain_dealloc(Chain *c) {
    PyMem_Free(c->both);
    PyMem_Free(c->rot_re);
    PyMem_Free(c->rot_im);
    PyMem_Free(c->pc.c);
    PyMem_Free(c->dl1.c);
    PyMem_Free(c->dl2.c);
    PyMem_Free(c->t_lg);
    PyMem_Free(c->t_ig);
    PyMem_Free(c->t_pos);
    PyMem_Free(c->t_grad);
    PyMem_Free(c->t_row);
    PyMem_Free(c->t_rgrad);
    PyMem_Free(c->bv);
    PyMem_Free(c->bi);
    PyMem_Free(c->sat);
    PyMem_Free(c->last_std);
    Py_TYPE(c)->tp_free((PyObject *)c);
}

static int Chain_init(Chain *c, PyObject *args, PyObject *kwds) {
    PyObject *d;
    if (kwds != NULL && PyDict_Size(kwds) > 0) {
        PyErr_SetString(PyExc_TypeError, "Chain(params): one dict, no keywords");
        return -1;
    }
    if (!PyArg_ParseTuple(args, "O!", &PyDict_Type, &d)) return -1;
    if (c->both != NULL) {
        PyErr_SetString(PyExc_RuntimeError, "Chain is initialised once");
        return -1;
    }
#define D(key, field) \
    if (get_d(d, key, &c->field) < 0) return -1;
#define I(key, field) \
    if (get_int(d, key, &c->field) < 0) return -1;
#define L(key, field) \
    if (get_i(d, key, &c->field) < 0) return -1;
    D("v_offset", v_off) D("v_scale", v_scale) D("i_offset", i_off) D("i_scale", i_scale) D("code_max", code_max);
    I("n_per_cycle", N) I("window", W) I("hop", hop) I("n_par", npar) I("trend_order", trend);
    if (c->N < 1 || c->W < c->N || c->hop < 1 || c->npar < 3 || c->npar > 32 || c->npar >= c->W || c->trend < 0 ||
        c->trend + 2 >= c->npar) {
        PyErr_SetString(PyExc_ValueError, "Chain: inconsistent demodulation configuration");
        return -1;
    }
    D("fs_hz", fs) D("omega_rad_s", omega) I("method", method) D("min_idc_a", min_idc) D("k2", k2);
    D("r_initial_ohm", r_initial) I("temperature_ok", temp_ok) D("t_r_ref_ohm", t_rref) D("t_ref_c", t_tref);
    D("t_alpha_per_k", t_alpha) I("has_calibration", has_cal) I("model", model);
    D("stroke_lo_m", stroke_lo) D("stroke_hi_m", stroke_hi) D("min_carrier_current_a", min_carrier_a);
    D("max_position_std_m", max_std) I("estimator", estimator) I("predicts", predicts);
    I("noise_smoothing_windows", nsm_k) D("noise_clip_ratio", nsm_clip);
    if (c->nsm_k < 1 || !(c->nsm_clip >= 1.0)) {
        PyErr_SetString(PyExc_ValueError, "Chain: noise_smoothing_windows must be >= 1 and noise_clip_ratio >= 1");
        return -1;
    }
    L("f_sat", f_sat) L("f_gap", f_gap) L("f_idc", f_idc) L("f_oor", f_oor) L("f_pred", f_pred);
    L("f_warm", f_warm) L("f_valid", f_valid) L("f_noest", f_noest) L("f_calbad", f_calbad);
    L("f_lowc", f_lowc) L("f_invalidating", f_invalidating) L("warmup_estimates", warmup_n);
    D("f32_max", f32max);
    if (c->has_cal) {
        D("mass_kg", mass) D("spring_k_n_per_m", spring_k) D("x0_m", x0) D("alpha", alpha);
        D("damping_n_s_per_m", damping) D("damping_rate_per_s", beta);
        if (c->model == MODEL_QUADRATIC) {
            D("q_a", qa) D("q_b", qb) D("q_c", qc) D("q_l_min_h", lmin) D("q_l_max_h", lmax);
            D("q_x_lo_m", xlo) D("q_x_hi_m", xhi);
        } else if (c->model == MODEL_SURFACE) {
            D("s_l_center_h", s_lc) D("s_l_scale_h", s_ls) D("s_x_center_m", s_xc) D("s_x_scale_m", s_xs);
            D("s_i_scale_a", s_is) D("s_i_max_a", s_imax) D("s_x_min_m", s_xmin) D("s_x_max_m", s_xmax);
            if (get_poly(d, "s_position_coef", &c->pc) < 0) return -1;
            if (get_poly(d, "s_dl1", &c->dl1) < 0) return -1;
            if (get_poly(d, "s_dl2", &c->dl2) < 0) return -1;
        } else if (c->model == MODEL_TABLE) {
            I("t_n_l", t_nl) I("t_n_i", t_ni) D("t_direction", t_dir);
            if (c->t_nl < 2 || c->t_ni < 2 || c->t_nl > (1 << 20) || c->t_ni > (1 << 20) || !(c->t_dir == 1.0 || c->t_dir == -1.0)) {
                PyErr_SetString(PyExc_ValueError, "Chain: inconsistent table (grids of at least 2, direction +-1)");
                return -1;
            }
            Py_ssize_t cells = (Py_ssize_t)c->t_nl * c->t_ni;
            if ((c->t_lg = get_array(d, "t_inductance_h", c->t_nl)) == NULL) return -1;
            if ((c->t_ig = get_array(d, "t_current_a", c->t_ni)) == NULL) return -1;
            if ((c->t_pos = get_array(d, "t_position_m", cells)) == NULL) return -1;
            if ((c->t_grad = get_array(d, "t_grad", cells)) == NULL) return -1;
            c->t_row = PyMem_Malloc(c->t_nl * sizeof(double));
            c->t_rgrad = PyMem_Malloc(c->t_nl * sizeof(double));
            if (c->t_row == NULL || c->t_rgrad == NULL) {
                PyErr_NoMemory();
                return -1;
            }
            c->t_cached = 0;
        } else {
            PyErr_SetString(PyExc_ValueError, "Chain: unknown position model");
            return -1;
        }
        if (c->estimator == EST_KALMAN) {
            D("k_r", kr) D("k_q_a", kqa) D("k_q_f", kqf) D("k_p0_v", kp0v) D("k_p0_f", kp0f) D("k_restart_var", krestart);
            I("k_magnetic_stiffness", magstiff);
            double *nodes = get_array(d, "gl_nodes", N_GL), *weights;
            if (nodes == NULL) return -1;
            weights = get_array(d, "gl_weights", N_GL);
            if (weights == NULL) {
                PyMem_Free(nodes);
                return -1;
            }
            memcpy(c->gl_nodes, nodes, sizeof c->gl_nodes);
            memcpy(c->gl_weights, weights, sizeof c->gl_weights);
            PyMem_Free(nodes);
            PyMem_Free(weights);
        } else if (c->estimator == EST_DIRECT) {
            D("d_tau_s", tau) I("d_include_inertia", inertia);
        } else {
            PyErr_SetString(PyExc_ValueError, "Chain: unknown estimator");
            return -1;
        }
    }
#undef D
#undef I
#undef L
    c->both = get_array(d, "both", (Py_ssize_t)c->W * 2 * c->npar);
    if (c->both == NULL) return -1;
    c->rot_re = get_array(d, "rot_re", c->N);
    if (c->rot_re == NULL) return -1;
    c->rot_im = get_array(d, "rot_im", c->N);
    if (c->rot_im == NULL) return -1;
    c->cap = 4 * (c->W + c->hop);
    c->bv = PyMem_Malloc(c->cap * sizeof(double));
    c->bi = PyMem_Malloc(c->cap * sizeof(double));
    if (c->bv == NULL || c->bi == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    chain_reset_state(c);
    return 0;
}

/* Read element k of a code buffer of any plain numeric format as a double. */
static int code_reader_ok(const Py_buffer *b) {
    const char *f = b->format ? b->format : "B";
    if (*f == '<' || *f == '=' || *f == '@') f++;
    if (f[0] == '\0' || f[1] != '\0') return 0;
    return strchr("bBhHiIlLqQfd", f[0]) != NULL;
}

static inline double code_at(const Py_buffer *b, Py_ssize_t k) {
    const char *f = b->format ? b->format : "B";
    const char *p = (const char *)b->buf + k * b->itemsize;
    if (*f == '<' || *f == '=' || *f == '@') f++;
    switch (f[0]) {
    case 'b': return (double)*(const signed char *)p;
    case 'B': return (double)*(const unsigned char *)p;
    case 'h': return (double)*(const short *)p;
    case 'H': return (double)*(const unsigned short *)p;
    case 'i': return (double)*(const int *)p;
    case 'I': return (double)*(const unsigned int *)p;
    case 'l': return (double)*(const long *)p;
    case 'L': return (double)*(const unsigned long *)p;
    case 'q': return (double)*(const long long *)p;
    case 'Q': return (double)*(const unsigned long long *)p;
    case 'f': return (double)*(const float *)p;
    default: return *(const double *)p;
    }
}

static int grow_sat(Chain *c, Py_ssize_t need) {
    if (need <= c->sat_cap) return 0;
    Py_ssize_t cap = c->sat_cap ? c->sat_cap : 64;
    while (cap < need) cap *= 2;
    long long *p = PyMem_Realloc(c->sat, cap * sizeof(long long));
    if (p == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    c->sat = p;
    c->sat_cap = cap;
    return 0;
}

static int grow_std(Chain *c, Py_ssize_t need) {
    if (need <= c->last_std_cap) return 0;
    Py_ssize_t cap = c->last_std_cap ? c->last_std_cap : 16;
    while (cap < need) cap *= 2;
    double *p = PyMem_Realloc(c->last_std, cap * sizeof(double));
    if (p == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    c->last_std = p;
    c->last_std_cap = cap;
    return 0;
}

/* np.searchsorted on the sorted sat indices */
static Py_ssize_t sorted_left(const long long *a, Py_ssize_t n, long long v) {
    Py_ssize_t lo = 0, hi = n;
    while (lo < hi) {
        Py_ssize_t mid = (lo + hi) / 2;
        if (a[mid] < v) lo = mid + 1; else hi = mid;
    }
    return lo;
}

static Py_ssize_t sorted_right(const long long *a, Py_ssize_t n, long long v) {
    Py_ssize_t lo = 0, hi = n;
    while (lo < hi) {
        Py_ssize_t mid = (lo + hi) / 2;
        if (a[mid] <= v) lo = mid + 1; else hi = mid;
    }
    return lo;
}

/* numpy's complex division (Smith's method), so that Z = V/I rounds as the reference's does */
static void cdiv(double ar, double ai, double br, double bi, double *zr, double *zi) {
    double abr = fabs(br), abi = fabs(bi);
    if (abr >= abi) {
        if (abr == 0 && abi == 0) {
            *zr = ar / abr;
            *zi = ai / abi;
            return;
        }
        double rat = bi / br, scl = 1.0 / (br + bi * rat);
        *zr = (ar + ai * rat) * scl;
        *zi = (ai - ar * rat) * scl;
    } else {
        double rat = br / bi, scl = 1.0 / (bi + br * rat);
        *zr = (ar * rat + ai) * scl;
        *zi = (ai * rat - ar) * scl;
    }
}

static double wire(double a, double f32max) { return fabs(a) > f32max ? copysign(INFINITY, a) : a; }

typedef struct {
    double vr, vi, ir, ii, vdc, idc, dvdt, didt, vres, ires;
    long long start;
    int after_gap;
} Win;

/* One window of the demodulator: both signals fitted over W samples at buffer offset off. */
static void demod_window(const Chain *c, Py_ssize_t off, long long start, Win *w) {
    int p2 = 2 * c->npar, P = c->trend;
    double out[2][64];
    double yy[2] = {0.0, 0.0};
    const double *ys[2] = {c->bv + off, c->bi + off};
    for (int sig = 0; sig < 2; sig++) {
        double *o = out[sig];
        for (int q = 0; q < p2; q++) o[q] = 0.0;
        const double *y = ys[sig];
        for (int n = 0; n < c->W; n++) {
            double yn = y[n];
            const double *row = c->both + (Py_ssize_t)n * p2;
            for (int q = 0; q < p2; q++) o[q] += yn * row[q];
            yy[sig] += yn * yn;
        }
    }
    double res[2];
    for (int sig = 0; sig < 2; sig++) {
        double ortho = 0.0;
        for (int q = c->npar; q < p2; q++) ortho += out[sig][q] * out[sig][q];
        double ssr = yy[sig] - ortho;
        double pos = isnan(ssr) ? ssr : (ssr > 0.0 ? ssr : 0.0);
        res[sig] = sqrt(pos * (1.0 / (c->W - c->npar)));
    }
    int m = (int)(start % c->N);
    double rr = c->rot_re[m], ri = c->rot_im[m];
    /* (c1 - j c2) (rr + j ri) */
    double a1 = out[0][P + 1], b1 = -out[0][P + 2];
    w->vr = a1 * rr - b1 * ri;
    w->vi = a1 * ri + b1 * rr;
    a1 = out[1][P + 1];
    b1 = -out[1][P + 2];
    w->ir = a1 * rr - b1 * ri;
    w->ii = a1 * ri + b1 * rr;
    w->vdc = out[0][0];
    w->idc = out[1][0];
    double sc = c->fs / (0.5 * (c->W - 1));
    w->dvdt = P >= 1 ? out[0][1] * sc : 0.0;
    w->didt = P >= 1 ? out[1][1] * sc : 0.0;
    w->vres = res[0];
    w->ires = res[1];
    w->start = start;
    w->after_gap = 0;
}

/* Chain.feed(first_index, v_codes, i_codes, extra_flags, after_gap) -> (rows, last_valid_position_m)
 * rows: [(flags, seq, report_index, sample_index, x, v, F_ext, F_mag, L, R, T, I_dc, V_dc), ...] */
static PyObject *Chain_feed(Chain *c, PyObject *args) {
    long long first;
    Py_buffer bv, bi;
    long long extra;
    int after_gap;
    PyObject *result = NULL, *rows = NULL;
    Win *wins = NULL;
    if (c->both == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "Chain not initialised");
        return NULL;
    }
    PyObject *ov, *oi;
    if (!PyArg_ParseTuple(args, "LOOLp", &first, &ov, &oi, &extra, &after_gap)) return NULL;
    /* with the format: the codes come as numpy arrays of any integer (or float) type */
    if (PyObject_GetBuffer(ov, &bv, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return NULL;
    if (PyObject_GetBuffer(oi, &bi, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        PyBuffer_Release(&bv);
        return NULL;
    }
    Py_ssize_t nv = bv.itemsize ? bv.len / bv.itemsize : 0, ni = bi.itemsize ? bi.len / bi.itemsize : 0;
    if (!code_reader_ok(&bv) || !code_reader_ok(&bi) || bv.ndim > 1 || bi.ndim > 1 || nv != ni) {
        PyErr_SetString(PyExc_ValueError, "feed needs 1-D contiguous numeric v and i codes of equal length");
        goto done;
    }
    /* (the reference's order: saturation and the gap are noted before the demodulator checks the index) */
    Py_ssize_t m = nv;
    {
        Py_ssize_t nsat = 0;
        for (Py_ssize_t k = 0; k < m; k++) {
            double v = code_at(&bv, k), i = code_at(&bi, k);
            if (v == 0 || v == c->code_max || i == 0 || i == c->code_max) nsat++;
        }
        if (nsat) {
            if (grow_sat(c, c->sat_n + nsat) < 0) goto done;
            for (Py_ssize_t k = 0; k < m; k++) {
                double v = code_at(&bv, k), i = code_at(&bi, k);
                if (v == 0 || v == c->code_max || i == 0 || i == c->code_max) c->sat[c->sat_n++] = first + k;
            }
        }
    }
    if (after_gap) c->gap_flag_pending = 1;
    if (first < 0) {
        PyErr_Format(PyExc_ValueError, "first_index must be a non-negative integer, got %lld", first);
        goto done;
    }
    if (c->has_next && first < c->next_index) {
        PyErr_Format(PyExc_ValueError,
                     "sample index %lld repeats or precedes the next expected index %lld (old or duplicated samples)",
                     first, c->next_index);
        goto done;
    }
    rows = PyList_New(0);
    if (rows == NULL) goto done;
    if (m == 0) goto pack;
    if (!c->has_next || first > c->next_index) {
        if (c->has_next) c->demod_gap_pending = 1;
        c->n_buf = 0;
        c->tail_start = first;
    }
    if (c->n_buf + m > c->cap) {
        Py_ssize_t cap = 2 * (c->n_buf + m);
        double *nv_ = PyMem_Realloc(c->bv, cap * sizeof(double));
        if (nv_ == NULL) { PyErr_NoMemory(); goto done; }
        c->bv = nv_;
        double *ni_ = PyMem_Realloc(c->bi, cap * sizeof(double));
        if (ni_ == NULL) { PyErr_NoMemory(); goto done; }
        c->bi = ni_;
        c->cap = cap;
    }
    for (Py_ssize_t k = 0; k < m; k++) {
        c->bv[c->n_buf + k] = (code_at(&bv, k) - c->v_off) * c->v_scale;
        c->bi[c->n_buf + k] = (code_at(&bi, k) - c->i_off) * c->i_scale;
    }
    c->n_buf += m;
    c->next_index = first + m;
    c->has_next = 1;
    long long hop = c->hop, W = c->W;
    long long s0 = ((c->tail_start + hop - 1) / hop) * hop; /* tail_start >= 0 */
    long long end = c->next_index;
    long long n_win = end - s0 >= W ? (end - s0 - W) / hop + 1 : 0;
    long long keep_from;
    if (n_win > 0) {
        wins = PyMem_Malloc(n_win * sizeof(Win));
        if (wins == NULL) { PyErr_NoMemory(); goto done; }
        for (long long j = 0; j < n_win; j++)
            demod_window(c, (Py_ssize_t)(s0 - c->tail_start + j * hop), s0 + j * hop, &wins[j]);
        keep_from = s0 + n_win * hop;
    } else {
        keep_from = s0;
    }
    if (keep_from > end) keep_from = end;
    long long drop = keep_from - c->tail_start;
    if (drop > 0) {
        Py_ssize_t keep = c->n_buf - (Py_ssize_t)drop;
        memmove(c->bv, c->bv + drop, keep * sizeof(double));
        memmove(c->bi, c->bi + drop, keep * sizeof(double));
        c->n_buf = keep;
        c->tail_start = keep_from;
    }
    if (n_win == 0) goto pack;
    if (c->demod_gap_pending) {
        wins[0].after_gap = 1;
        c->demod_gap_pending = 0;
    }
    if (grow_std(c, n_win) < 0) goto done;
    c->last_std_n = n_win;
    {
        /* saturated windows, then prune what no later window can reach (the reference's rule) */
        long long last_end = wins[n_win - 1].start + (W - 1);
        int have_sat = c->sat_n > 0;
        unsigned char *satw = PyMem_Calloc(n_win, 1);
        if (satw == NULL) { PyErr_NoMemory(); goto done; }
        if (have_sat) {
            for (long long j = 0; j < n_win; j++) {
                long long st = wins[j].start, en = st + (W - 1);
                satw[j] = sorted_right(c->sat, c->sat_n, en) > sorted_left(c->sat, c->sat_n, st);
            }
            long long cut = last_end - 2 * W;
            /* element by element, as the reference's mask (the indices are increasing anyway) */
            Py_ssize_t o = 0;
            for (Py_ssize_t k = 0; k < c->sat_n; k++)
                if (c->sat[k] >= cut) c->sat[o++] = c->sat[k];
            c->sat_n = o;
        }
        int pending = c->gap_flag_pending;
        c->gap_flag_pending = 0;
        double r_cur = c->r_last;
        long long run = c->used_total;
        long long ub_last = 0;
        int used_last = 0;
        for (long long j = 0; j < n_win; j++) {
            Win *w = &wins[j];
            long long flags = extra;
            /* ---- inductance and resistance (inductance.estimate_inductance) */
            double va = hypot(w->vr, w->vi), ia = hypot(w->ir, w->ii);
            double lh, r_dc, zmag = va / ia;
            int lvalid, idc_small = !(fabs(w->idc) >= c->min_idc);
            if (c->method == METHOD_IMPEDANCE) {
                double zr, zi;
                if (w->ir == 0 && w->ii == 0) {
                    zr = NAN;
                    zi = NAN;
                } else {
                    cdiv(w->vr, w->vi, w->ir, w->ii, &zr, &zi);
                }
                lh = zi / c->omega;
                lvalid = isfinite(lh) != 0;
                double vdc = w->vdc - (lvalid ? lh : 0.0) * w->didt;
                r_dc = fabs(w->idc) >= c->min_idc ? vdc / w->idc : NAN;
            } else {
                int ok_i = fabs(w->idc) >= c->min_idc;
                double r = ok_i ? w->vdc / w->idc : NAN;
                double rad = zmag * zmag - r * r;
                lvalid = ok_i && ia > 0 && isfinite(rad) && rad >= 0;
                lh = lvalid ? sqrt(rad) / c->omega : NAN;
                r_dc = ok_i ? w->vdc / w->idc : NAN;
            }
            if (isfinite(r_dc)) r_cur = r_dc;
            double r_out = r_cur;
            double temp = c->temp_ok ? c->t_tref + (r_out / c->t_rref - 1.0) / c->t_alpha : NAN;
            /* ---- predicted inductance noise (inductance.inductance_std_h), from the noise average */
            int gap_here = w->after_gap || (j == 0 && pending);
            double gv, gi;
            noise_update(c, w->vres, w->ires, gap_here, satw[j], &gv, &gi);
            double sigma_l;
            if (ia == 0 || va == 0) {
                sigma_l = INFINITY;
            } else {
                double rel2 = gv / (va * va) + gi / (ia * ia);
                sigma_l = zmag / c->omega * sqrt(0.5 * c->k2 * rel2);
                if (c->method == METHOD_EQ18) sigma_l = sigma_l * zmag / (c->omega * lh);
            }
            int low_carrier = !(ia >= c->min_carrier_a);
            long long st = w->start, en = st + (W - 1);
            double center = (double)st + 0.5 * (double)(W - 1);
            if (satw[j]) flags |= c->f_sat;
            if (gap_here) flags |= c->f_gap;
            if (c->method == METHOD_EQ18 && idc_small) flags |= c->f_idc;
            double report_index;
            if (c->predicts) {
                report_index = (double)en;
                flags |= c->f_pred;
            } else {
                report_index = center;
            }
            Est e;
            if (!c->has_cal) {
                nan_est(&e);
                flags |= c->f_calbad;
                c->last_std[j] = NAN;
            } else {
                double xm, dldx;
                int in_range;
                position_eval(c, lh, w->idc, &xm, &in_range, &dldx);
                if (lvalid && !in_range) flags |= c->f_oor;
                double sigma_x = sigma_l / fabs(dldx);
                c->last_std[j] = sigma_x;
                if (in_range && !(sigma_x <= c->max_std)) low_carrier = 1;
                int measured = lvalid && in_range && !satw[j] && isfinite(xm) && !low_carrier;
                double t_meas = center / c->fs;
                int rc;
                if (c->estimator == EST_KALMAN)
                    rc = kf_update(c, t_meas, xm, w->idc, measured, report_index / c->fs, &e);
                else
                    rc = direct_update(c, t_meas, xm, w->idc, measured, &e);
                if (rc < 0) {
                    PyMem_Free(satw);
                    goto done;
                }
                /* WARMUP: measurements used since the estimator last (re)started (pipeline._estimate) */
                long long ub;
                if (c->predicts && !isfinite(e.x)) {
                    ub = 0;
                    run = 0;
                } else {
                    ub = run;
                    run += e.used;
                }
                if (ub < c->warmup_n) flags |= c->f_warm;
                ub_last = ub;
                used_last = e.used;
            }
            if (low_carrier) flags |= c->f_lowc;
            double num[9] = {e.x, e.v, e.fe, e.fm, lh, r_out, temp, w->idc, w->vdc};
            int finite = 1;
            for (int q = 0; q < 9; q++) {
                num[q] = wire(num[q], c->f32max);
                finite &= isfinite(num[q]) != 0;
            }
            if (!finite) flags |= c->f_noest;
            if (c->has_cal && (num[0] < c->stroke_lo || num[0] > c->stroke_hi)) flags |= c->f_oor;
            if ((flags & c->f_invalidating) == 0 && finite && (e.used || c->predicts)) {
                flags |= c->f_valid;
                c->has_last_valid = 1;
                c->last_valid = num[0];
            }
            PyObject *row = Py_BuildValue("(LkdLddddddddd)", flags, (unsigned long)((c->seq + j) & 0xFFFFFFFFul),
                                          report_index, (long long)nearbyint(report_index), num[0], num[1], num[2],
                                          num[3], num[4], num[5], num[6], num[7], num[8]);
            if (row == NULL || PyList_Append(rows, row) < 0) {
                Py_XDECREF(row);
                PyMem_Free(satw);
                goto done;
            }
            Py_DECREF(row);
        }
        if (isfinite(r_cur)) c->r_last = r_cur;
        if (c->has_cal) c->used_total = ub_last + used_last;
        c->seq = (c->seq + (unsigned long)n_win) & 0xFFFFFFFFul;
        PyMem_Free(satw);
    }
pack:
    if (c->has_last_valid)
        result = Py_BuildValue("(Od)", rows, c->last_valid);
    else
        result = Py_BuildValue("(OO)", rows, Py_None);
done:
    Py_XDECREF(rows);
    PyMem_Free(wins);
    PyBuffer_Release(&bv);
    PyBuffer_Release(&bi);
    return result;
}

static PyObject *Chain_reset(Chain *c, PyObject *Py_UNUSED(ignored)) {
    chain_reset_state(c);
    Py_RETURN_NONE;
}

static PyObject *Chain_last_position_std(Chain *c, PyObject *Py_UNUSED(ignored)) {
    PyObject *out = PyList_New(c->last_std_n);
    if (out == NULL) return NULL;
    for (Py_ssize_t k = 0; k < c->last_std_n; k++) {
        PyObject *f = PyFloat_FromDouble(c->last_std[k]);
        if (f == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        PyList_SET_ITEM(out, k, f);
    }
    return out;
}

/* For tests: make the Kalman state non-finite, as a diverged filter's (the reset path). */
static PyObject *Chain_poison(Chain *c, PyObject *Py_UNUSED(ignored)) {
    if (c->kinit)
        for (int a = 0; a < 3; a++) c->ks[a] = NAN;
    Py_RETURN_NONE;
}

static PyMethodDef Chain_methods[] = {
    {"feed", (PyCFunction)Chain_feed, METH_VARARGS,
     "feed(first_index, v_codes, i_codes, extra_flags, after_gap) -> (rows, last_valid_position_m)"},
    {"reset", (PyCFunction)Chain_reset, METH_NOARGS, "Forget all stream state (board reset or restart)."},
    {"last_position_std", (PyCFunction)Chain_last_position_std, METH_NOARGS,
     "Predicted sigma_x (m) of each window of the last batch that had windows."},
    {"_poison", (PyCFunction)Chain_poison, METH_NOARGS, "Tests only: make the Kalman state non-finite."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject ChainType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "solenoid_service.estimate._chain.Chain",
    .tp_doc = "One board's compiled estimation chain: Chain(params: dict) (see estimate/chain.py).",
    .tp_basicsize = sizeof(Chain),
    .tp_itemsize = 0,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Chain_init,
    .tp_dealloc = (destructor)Chain_dealloc,
    .tp_methods = Chain_methods,
};

static struct PyModuleDef chain_module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "solenoid_service.estimate._chain",
    .m_doc = "The compiled per-frame estimation chain (see _chain.c's header and estimate/chain.py).",
    .m_size = -1,
};

PyMODINIT_FUNC PyInit__chain(void) {
    PyObject *m;
    if (PyType_Ready(&ChainType) < 0) return NULL;
    m = PyModule_Create(&chain_module);
    if (m == NULL) return NULL;
    Py_INCREF(&ChainType);
    if (PyModule_AddObject(m, "Chain", (PyObject *)&ChainType) < 0) {
        Py_DECREF(&ChainType);
        Py_DECREF(m);
        return NULL;
    }
    if (PyModule_AddIntConstant(m, "ABI", 1) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
