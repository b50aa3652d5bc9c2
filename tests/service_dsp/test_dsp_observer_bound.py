"""The delay-noise analysis of the observers (observer docstring, "Delay against noise").

Checked three ways: the delay measure against a pure delay (analytic), the Riccati-based
frontier against the closed form of its inertia limit (the third-order Butterworth), and the
published figures of each estimator against Monte Carlo runs of the estimator itself.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from solenoid_service.estimate.models import Calibration, QuadraticCalibration
from solenoid_service.estimate.observer import (
    DirectEstimator,
    KalmanEstimator,
    _figures,
    delay_noise_frontier,
    direct_delay_noise,
    estimator_figures,
    inertia_noise_bound,
    kalman_delay_noise,
    update_batch,
)

M_KG = 4.8e-3
CAL = Calibration(
    QuadraticCalibration(33.5, -1.56, 0.0178, 0.0107, 0.0199),
    alpha=4.55,
    spring_k_n_per_m=50.0,
    mass_kg=M_KG,
    x0_m=0.004,
    r_nominal_ohm=20.0,
    r_reference_c=25.0,
    stroke_min_m=0.0,
    stroke_max_m=0.005,
    cal_frequency_hz=1000.0,
)
DT = 1e-3
DELAY = 39 / 2 / 20_000  # window centre to newest sample, 2-cycle window at 20 kS/s
SIGMA = 10e-6


@pytest.mark.slow
def test_random_walk_delay_of_a_pure_delay_is_that_delay():
    # S = exp(-jwd): Delta = int 4 sin^2(wd/2) / w^2 dw / 2pi = d, and the best fit is d too.
    dt, d = 1e-5, 2e-3
    w = np.linspace(math.pi / dt / 200000, math.pi / dt, 200000)
    ones = np.ones_like(w, dtype=complex)
    _, delta, best, _, _ = _figures(w, np.exp(-1j * w * d), ones, ones, 1e-6, dt, 0.0, 0.2)
    # the beyond-Nyquist tail is taken as |1 - S| = 1 (its mean square is 2 for a delay): <= dt/pi^2
    assert delta == pytest.approx(d, abs=dt / math.pi**2 + 2e-6)
    assert best == pytest.approx(d, abs=1e-6)


def test_inertia_limit_is_the_third_order_butterworth():
    # No spring, no window, no report latency, estimates at 10 kHz: the continuous triple integrator.
    # w_c = (q / (m^2 r))^(1/6), Delta = 5 / (3 w_c), N^2 = m^2 r w_c^5 / 3 (docstring).
    dt, sigma, w_c = 1e-4, 10e-6, 400.0
    r = sigma**2 * dt
    q = w_c**6 * M_KG**2 * r
    f = kalman_delay_noise(
        M_KG, 0.0, sigma, math.sqrt(q), dt_s=dt, lookahead_s=0.0, window_s=0.0, damping_ratio=0.0, n_freq=32768
    )
    assert f.delay_s == pytest.approx(5 / (3 * w_c), rel=0.03)
    assert f.force_noise_n == pytest.approx(math.sqrt(M_KG**2 * r * w_c**5 / 3), rel=0.03)
    assert f.force_noise_n == pytest.approx(float(inertia_noise_bound(f.delay_s, M_KG, r)), rel=0.06)


@pytest.mark.slow
def test_frontier_is_a_lower_envelope():
    # Estimators outside the family (a white acceleration noise in the model; the direct method)
    # must not beat the frontier at their own random-walk delay. A small plant damping keeps the
    # direct method's resonance error finite; the frontier's filters are then optimal to ~1 %.
    kw = dict(dt_s=DT, lookahead_s=DELAY, window_s=2e-3, damping_ratio=0.01)
    q_grid = np.geomspace(1e-5, 30.0, 48)
    front = delay_noise_frontier(M_KG, 45.0, SIGMA, q_grid, **kw)
    assert np.all(np.diff(front.delay_s) < 0) and np.all(np.diff(front.force_noise_n) > 0)

    def bound_at(delta):
        return math.exp(np.interp(math.log(delta), np.log(front.delay_s[::-1]), np.log(front.force_noise_n[::-1])))

    others = [
        kalman_delay_noise(M_KG, 45.0, SIGMA, q_f, accel_noise_m_per_s2_per_sqrt_s=q_a, **kw)
        for q_f, q_a in ((0.1, 0.05), (0.3, 0.2), (0.03, 0.01))
    ]
    others += [
        direct_delay_noise(M_KG, 45.0, SIGMA, fc, dt_s=DT, window_s=2e-3, damping_ratio=0.01)
        for fc in (15.0, 30.0, 60.0, 120.0)
    ]
    inside = [o for o in others if front.delay_s[-1] < o.delay_s < front.delay_s[0]]
    # (the direct method at a low cutoff is slower than the whole frontier: its resonance error)
    assert len(inside) >= 6
    for o in inside:
        assert o.force_noise_n >= 0.98 * bound_at(o.delay_s), o


def _run(est, t, z):
    """``est.update(t, z, 0 A, valid, t_report_s=t + DELAY)`` for each sample, as ``update_batch``
    does it: the Kalman filter's compiled loop, which gives the results of ``update`` called in a
    loop (tests/service_dsp/test_dsp_kf_compiled.py holds it to that) at a fraction of the time."""
    return update_batch(est, t, z, np.zeros(t.size), np.ones(t.size, dtype=bool), t + DELAY).force_ext_n


def _rest_noise(est, n=20000, seed=1):
    rng = np.random.default_rng(seed)
    x_rest = CAL.x0_m  # no current: the spring's rest gap
    t = 0.5 + DT * np.arange(n)
    z = x_rest + SIGMA * rng.standard_normal(n)
    f = _run(est, t, z)
    return float(np.std(f[500:]))


@pytest.mark.slow
@pytest.mark.parametrize("q_f", [0.05, 0.3])
def test_published_kalman_noise_is_the_estimators(q_f):
    est = KalmanEstimator(CAL, position_noise_m=SIGMA, force_rate_noise_n_per_sqrt_s=q_f, lookahead_s=DELAY)
    figures = estimator_figures(est, position_noise_m=SIGMA, dt_s=DT, lookahead_s=DELAY)
    # 19500 samples of a process correlated over ~10 ms: the std is good to ~3 %
    assert _rest_noise(est) == pytest.approx(figures["force_noise_n"], rel=0.06)
    assert figures["force_delay_s"] > figures["position_delay_s"] >= 0.0


@pytest.mark.parametrize("cutoff_hz", [20.0, 60.0])
def test_published_direct_noise_is_the_estimators(cutoff_hz):
    est = DirectEstimator(CAL, cutoff_hz=cutoff_hz)
    figures = estimator_figures(est, position_noise_m=SIGMA, dt_s=DT)
    assert _rest_noise(est) == pytest.approx(figures["force_noise_n"], rel=0.06)
    assert figures["position_noise_m"] == pytest.approx(SIGMA)  # the measurement itself


def _ou_run(est, cal, *, duration_s=40.0, sigma_f=0.03, tau_s=0.2, seed=5, fine_s=1e-4):
    """A linear plant ``m x'' = k (x0 - x) - c x' - F`` (the calibration's m, k, c; no current) under
    an OU force, seen as the pipeline sees it: each estimate the 2 ms window's mean position plus
    white noise SIGMA, stamped at the window centre, reported DELAY later. Returns the report
    instants, the estimates and the true force on the fine grid."""
    from scipy.signal import cont2discrete, lfilter

    rng = np.random.default_rng(seed)
    n = int(duration_s / fine_s)
    a = math.exp(-fine_s / tau_s)
    w = rng.standard_normal(n) * sigma_f * math.sqrt(1 - a * a)
    w[0] = 0.0  # f[0] = 0, then f[j] = a f[j-1] + w[j]: the same values as that loop in Python
    f = lfilter([1.0], [1.0, -a], w)
    t = fine_s * np.arange(n)
    m, k, c = cal.mass_kg, cal.spring_k_n_per_m, cal.damping_n_s_per_m
    # deviation from x0: m y'' + c y' + k y = -F, the force linear between the fine steps: what
    # lsim(..., interp=True) integrates, in closed form (its first-order hold), as a filter; the
    # same path to ~1e-12 of its size (lsim steps it in a Python loop, seconds on 400,000 points)
    num, den, _ = cont2discrete(([-1.0], [m, c, k]), fine_s, method="foh")
    y = lfilter(np.ravel(num), den, f)
    x = cal.x0_m + y
    per = int(round(DT / fine_s))
    half = per  # 2 ms window = 2 cycles
    centres = np.arange(half, n - half, per)
    csum = np.concatenate([[0.0], np.cumsum(x)])
    z = (csum[centres + half] - csum[centres - half]) / (2 * half) + SIGMA * rng.standard_normal(centres.size)
    tc = t[centres] - 0.5 * fine_s  # the window [c - half, c + half) is centred half a step early
    fh = _run(est, tc, z)
    return tc + DELAY, fh, t, f


def _best_fit_delay(t_rep, fh, t, f, skip_s=1.0):
    sel = t_rep > skip_s
    ds = np.arange(-0.002, 0.015, 5e-5)
    cost = [np.mean((fh[sel] - np.interp(t_rep[sel] - d, t, f)) ** 2) for d in ds]
    j = int(np.argmin(cost))
    c0, c1, c2 = cost[j - 1 : j + 2]
    return float(ds[j] + 0.5 * (c0 - c2) / (c0 - 2 * c1 + c2) * (ds[1] - ds[0]))


@pytest.mark.slow
# 40 s of simulated plant each; the damped case runs in `make test`, the undamped one is `long`
# (make test-long): the same filter and figures code on a plant without the damping term.
@pytest.mark.parametrize("damping", [pytest.param(0.0, marks=pytest.mark.long), 0.05])
def test_published_delay_is_the_estimators_on_a_simulated_plant(damping):
    # The info's force_delay_s is the steady-state analysis of the filter on its own model; a
    # filter run on that plant (an OU force, window averaging, white noise, prediction to the
    # newest sample) must show it. With damping 0 the figures' plant is lightly damped (zeta 0.05)
    # while this one is not: the Kalman filter's delay does not depend on it to the tolerance.
    import dataclasses

    cal = dataclasses.replace(CAL, damping_n_s_per_m=damping)
    est = KalmanEstimator(cal, position_noise_m=SIGMA, force_rate_noise_n_per_sqrt_s=0.15, lookahead_s=DELAY)
    figures = estimator_figures(est, position_noise_m=SIGMA, dt_s=DT, lookahead_s=DELAY)
    t_rep, fh, t, f = _ou_run(est, cal)
    # a 40 s OU path (200 time constants) fixes the best fit to ~0.1 ms
    assert _best_fit_delay(t_rep, fh, t, f) == pytest.approx(figures["force_delay_s"], abs=0.3e-3)


def test_faster_settings_are_fresher_and_noisier():
    slow, fast = (
        estimator_figures(KalmanEstimator(CAL, force_rate_noise_n_per_sqrt_s=q), position_noise_m=SIGMA)
        for q in (0.1, 0.3)
    )
    assert fast["force_delay_s"] < slow["force_delay_s"] and fast["force_noise_n"] > slow["force_noise_n"]
    slow, fast = (estimator_figures(DirectEstimator(CAL, cutoff_hz=fc), position_noise_m=SIGMA) for fc in (30.0, 60.0))
    assert fast["force_noise_n"] > slow["force_noise_n"]
