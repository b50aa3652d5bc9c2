"""Compiled inner loop of :class:`~.observer.KalmanEstimator` for a batch of windows.

The same equations as the Python methods ``KalmanEstimator._predict`` /
``update`` / ``_report`` (closed-form spring-mass discretisation, 6-point
Gauss-Legendre process noise, Joseph-form scalar update, prediction to the
report instant), for the position models whose force law has a closed form: the
quadratic, ``F = (alpha/2) I^2 D^-1/2``, ``dF/dx = -alpha a I^2 D^-3/2`` with
``D = b^2 - 4 a (c - x)``, and the surface, whose ``L(x, I)`` polynomial gives ``dL/dx``
and ``d2L/dx2`` directly. It exists because a Python step costs ~35 µs and a
service handles thousands of windows per second per core; the Python
implementation stays the reference (tests compare the two to rounding).

A step the closed form does not cover (``sqrt(|lam|) dt > 1``: a long gap; with damping
``beta = c / (2 m)``, also ``2 beta dt > 1``) is
not taken: the kernel returns its index and the caller runs that one step in
Python, then resumes.
"""

from __future__ import annotations

import math

import numpy as np

from ._jit import njit

_GL_X, _GL_W = np.polynomial.legendre.leggauss(6)
GL_NODES = 0.5 * (_GL_X + 1.0)
GL_WEIGHTS = 0.5 * _GL_W

# params layout (P_A, P_B, P_C: quadratic model; P_XC, P_XS, P_IS, P_IMAX: surface model, whose
# L(x, I) coefficients come as the separate 2-D array ``cl``)
(
    P_M,
    P_K,
    P_X0,
    P_ALPHA,
    P_A,
    P_B,
    P_C,
    P_LO,
    P_HI,
    P_QA,
    P_QF,
    P_R,
    P_P0V,
    P_P0F,
    P_MAGSTIFF,
    P_MODEL,
    P_XC,
    P_XS,
    P_IS,
    P_IMAX,
    P_BETA,
    P_RESTART,
) = range(22)
N_PARAMS = 22
#: observer.DAMPED_SERIES_TERMS (a test holds them equal; no import: the kernel loads alone)
DAMPED_SERIES_TERMS = 24
MODEL_QUADRATIC, MODEL_SURFACE = 0.0, 1.0
# meta layout: t_last, i_last, initialised
M_T, M_I, M_INIT = range(3)


@njit(cache=True)
def _osc(lam, t):
    z = -lam * t * t
    if abs(z) < 1e-2:
        c = 1.0 + z * (0.5 + z * (1 / 24 + z * (1 / 720 + z / 40320)))
        s1 = t * (1.0 + z * (1 / 6 + z * (1 / 120 + z * (1 / 5040 + z / 362880))))
        s2 = t * t * (0.5 + z * (1 / 24 + z * (1 / 720 + z * (1 / 40320 + z / 3628800))))
        return c, s1, s2
    if lam > 0:
        w = math.sqrt(lam)
        c = math.cos(w * t)
        return c, math.sin(w * t) / w, (1.0 - c) / lam
    w = math.sqrt(-lam)
    c = math.cosh(w * t)
    return c, math.sinh(w * t) / w, (1.0 - c) / lam


@njit(cache=True)
def _damped_osc(lam, beta, t):
    """``observer._damped_oscillator_functions``: ``P00, P01, S2`` by their power series."""
    bt = 2.0 * beta * t
    lt = lam * t * t
    p0, p1 = 1.0, 0.0
    q0, q1 = 0.0, t
    r0, r1 = 0.0, 0.5 * t * t
    sp, sq, sr = 1.0, t, r1
    for n in range(DAMPED_SERIES_TERMS):
        d = 1.0 / ((n + 2) * (n + 1))
        p0, p1 = p1, -(bt * (n + 1) * p1 + lt * p0) * d
        q0, q1 = q1, -(bt * (n + 1) * q1 + lt * q0) * d
        dr = 1.0 / ((n + 3) * (n + 2))
        r0, r1 = r1, -(bt * (n + 2) * r1 + lt * r0) * dr
        sp += p1
        sq += q1
        sr += r1
    return sp, sq, sr


@njit(cache=True)
def _surface_slopes(cl, s, u):
    """``dL/ds`` and ``d2L/ds2`` of ``L = sum cl[p, q] s**p u**q``."""
    d1 = 0.0
    d2 = 0.0
    for p in range(cl.shape[0] - 1, 0, -1):
        col = 0.0
        for q in range(cl.shape[1] - 1, -1, -1):
            col = col * u + cl[p, q]
        d1 = d1 * s + p * col
        if p >= 2:
            d2 = d2 * s + p * (p - 1) * col
    return d1, d2


@njit(cache=True)
def _force(p, cl, x, i):
    lo, hi = p[P_LO], p[P_HI]
    inside = lo <= x <= hi
    xc = min(max(x, lo), hi)
    if p[P_MODEL] == MODEL_SURFACE:
        # F = (alpha/2) |dL/dx| I^2, dF/dx = (alpha/2) sign(dL/dx) d2L/dx2 I^2 (held at the box's edge)
        ic = min(abs(i), p[P_IMAX])
        u = (ic / p[P_IS]) ** 2
        xs = p[P_XS]
        d1, d2 = _surface_slopes(cl, (xc - p[P_XC]) / xs, u)
        d1 /= xs
        d2 /= xs * xs
        f = 0.5 * p[P_ALPHA] * abs(d1) * i * i
        g = 0.5 * p[P_ALPHA] * math.copysign(1.0, d1) * d2 * i * i if inside else 0.0
        return f, g
    d = p[P_B] ** 2 - 4.0 * p[P_A] * (p[P_C] - xc)
    if not d > 0:
        return math.nan, math.nan
    f = 0.5 * p[P_ALPHA] * i * i / math.sqrt(d)
    g = -p[P_ALPHA] * p[P_A] * i * i / (d * math.sqrt(d)) if inside else 0.0
    return f, g


@njit(cache=True)
def _abat(a, b, out):
    """``out = a @ b @ a.T`` for 3x3 arrays."""
    t = np.empty((3, 3))
    for r in range(3):
        for c in range(3):
            t[r, c] = a[r, 0] * b[0, c] + a[r, 1] * b[1, c] + a[r, 2] * b[2, c]
    for r in range(3):
        for c in range(3):
            out[r, c] = t[r, 0] * a[c, 0] + t[r, 1] * a[c, 1] + t[r, 2] * a[c, 2]


@njit(cache=True)
def _predict(p, cl, s, P, dt, i, nodes, weights, s_out, P_out, with_noise):
    """Returns False when the closed form does not apply (caller falls back)."""
    if dt <= 0:
        s_out[:] = s
        P_out[:, :] = P
        return True
    m, k = p[P_M], p[P_K]
    x_hat = s[0]
    f_mag, g = _force(p, cl, x_hat, i)
    if p[P_MAGSTIFF] == 0.0:
        g = 0.0
    lam = (k + g) / m
    beta = p[P_BETA]
    if not max(math.sqrt(abs(lam)), 2.0 * abs(beta)) * dt <= 1.0:
        return False
    c_in = (k * p[P_X0] - f_mag + g * x_hat) / m
    inv_m = 1.0 / m
    if beta == 0.0:
        c, s1, s2 = _osc(lam, dt)
        c11 = c
    else:
        c, s1, s2 = _damped_osc(lam, beta, dt)
        c11 = c - 2.0 * beta * s1
    phi = np.empty((3, 3))
    phi[0, 0] = c
    phi[0, 1] = s1
    phi[0, 2] = -s2 * inv_m
    phi[1, 0] = -lam * s1
    phi[1, 1] = c11
    phi[1, 2] = -s1 * inv_m
    phi[2, 0] = 0.0
    phi[2, 1] = 0.0
    phi[2, 2] = 1.0
    gam0 = s2 * c_in
    gam1 = s1 * c_in
    for r in range(3):
        s_out[r] = phi[r, 0] * s[0] + phi[r, 1] * s[1] + phi[r, 2] * s[2]
    s_out[0] += gam0
    s_out[1] += gam1
    # P' = phi P phi^T + Q (3x3 by hand: numba's matmul pulls in BLAS and slows compilation)
    _abat(phi, P, P_out)
    if with_noise:
        q_a, q_f = p[P_QA], p[P_QF]
        q00 = q01 = q02 = q11 = q12 = q22 = 0.0
        for n in range(nodes.shape[0]):
            if beta == 0.0:
                cc, a1, a2 = _osc(lam, nodes[n] * dt)
            else:
                c0, a1, a2 = _damped_osc(lam, beta, nodes[n] * dt)
                cc = c0 - 2.0 * beta * a1
            fw = weights[n] * dt
            fx = -a2 * inv_m
            fv = -a1 * inv_m
            q00 += fw * (q_a * a1 * a1 + q_f * fx * fx)
            q01 += fw * (q_a * a1 * cc + q_f * fx * fv)
            q02 += fw * q_f * fx
            q11 += fw * (q_a * cc * cc + q_f * fv * fv)
            q12 += fw * q_f * fv
            q22 += fw * q_f
        P_out[0, 0] += q00
        P_out[0, 1] += q01
        P_out[1, 0] += q01
        P_out[0, 2] += q02
        P_out[2, 0] += q02
        P_out[1, 1] += q11
        P_out[1, 2] += q12
        P_out[2, 1] += q12
        P_out[2, 2] += q22
    return True


@njit(cache=True)
def kf_batch(params, cl, state, P, meta, t, x, i, valid, t_rep, out, nodes, weights):
    """Run windows ``0..n-1``; returns the number done (``< n``: step ``n_done`` needs Python).

    ``out`` columns: position, velocity, force_ext, force_mag, force_spring, measurement_used,
    position_std, force_ext_std. ``state``, ``P`` and ``meta`` are updated in place.
    """
    n = t.shape[0]
    s_pred = np.empty(3)
    P_pred = np.empty((3, 3))
    s_rep = np.empty(3)
    P_rep = np.empty((3, 3))
    P_tmp = np.empty((3, 3))
    r = params[P_R]
    for j in range(n):
        xj = x[j]
        ij = i[j]
        use = valid[j] and math.isfinite(xj) and math.isfinite(ij)
        if not math.isfinite(ij):
            ij = meta[M_I]
        restart = False
        if meta[M_INIT] != 0.0:
            if not _predict(params, cl, state, P, t[j] - meta[M_T], ij, nodes, weights, s_pred, P_pred, True):
                return j
            # an uninformative prior (KalmanEstimator.__init__): start again from the measurement
            restart = use and P_pred[0, 0] > params[P_RESTART]
        if meta[M_INIT] == 0.0 or restart:
            if not use:
                for q in range(8):
                    out[j, q] = math.nan
                out[j, 5] = 0.0
                continue
            f0 = params[P_K] * (params[P_X0] - xj) - _force(params, cl, xj, ij)[0]
            state[0] = xj
            state[1] = 0.0
            state[2] = f0
            P[:, :] = 0.0
            P[0, 0] = r
            P[1, 1] = params[P_P0V]
            P[2, 2] = params[P_P0F]
            meta[M_T] = t[j]
            meta[M_I] = ij
            meta[M_INIT] = 1.0
        else:
            if use:
                innov = xj - s_pred[0]
                s_var = P_pred[0, 0] + r
                g0 = P_pred[0, 0] / s_var
                g1 = P_pred[1, 0] / s_var
                g2 = P_pred[2, 0] / s_var
                s_pred[0] += g0 * innov
                s_pred[1] += g1 * innov
                s_pred[2] += g2 * innov
                ikh = np.zeros((3, 3))
                ikh[0, 0] = 1.0 - g0
                ikh[1, 0] = -g1
                ikh[2, 0] = -g2
                ikh[1, 1] = 1.0
                ikh[2, 2] = 1.0
                _abat(ikh, P_pred, P_tmp)
                gain = (g0, g1, g2)
                for a in range(3):
                    for b in range(3):
                        P_pred[a, b] = P_tmp[a, b] + r * gain[a] * gain[b]
            ok = True
            for a in range(3):
                if not math.isfinite(s_pred[a]):
                    ok = False
                for b in range(3):
                    if not math.isfinite(P_pred[a, b]):
                        ok = False
            if not ok:
                meta[M_INIT] = 0.0
                for q in range(8):
                    out[j, q] = math.nan
                out[j, 5] = 0.0
                continue
            state[:] = s_pred
            P[:, :] = P_pred
            meta[M_T] = t[j]
            meta[M_I] = ij
        # report: a copy predicted to t_rep
        if not _predict(params, cl, state, P, t_rep[j] - meta[M_T], ij, nodes, weights, s_rep, P_rep, True):
            # A report horizon beyond the closed form's reach (not for a window's half length):
            # the step itself is done, only this report is unavailable.
            for q in range(8):
                out[j, q] = math.nan
            out[j, 5] = 1.0 if use else 0.0
            continue
        xr = s_rep[0]
        out[j, 0] = xr
        out[j, 1] = s_rep[1]
        out[j, 2] = s_rep[2]
        out[j, 3] = _force(params, cl, xr, ij)[0]
        out[j, 4] = params[P_K] * (params[P_X0] - xr)
        out[j, 5] = 1.0 if use else 0.0
        out[j, 6] = math.sqrt(max(P_rep[0, 0], 0.0))
        out[j, 7] = math.sqrt(max(P_rep[2, 2], 0.0))
    return n


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernel now rather than on the first live batch."""
    out = np.empty((1, 8))
    kf_batch(
        np.ones(N_PARAMS),
        np.zeros((2, 1)),
        np.zeros(3),
        np.zeros((3, 3)),
        np.zeros(3),
        np.zeros(1),
        np.zeros(1),
        np.zeros(1),
        np.zeros(1, np.bool_),
        np.zeros(1),
        out,
        GL_NODES,
        GL_WEIGHTS,
    )
