"""observer: direct (Eq. 19) and Kalman estimators against analytic motions.

Truth comes from the model's own equation, m x'' = k (x0 - x) - F_mag(x, I) - F_ext,
solved backwards: prescribe x(t) and I(t) analytically, then
F_ext(t) = k (x0 - x) - F_mag(x, I) - m x''(t). Measurements are x at the window centre t_c
(plus white noise where stated); they become available at t_c + delay, delay = (W - 1) / (2 fs)
= 39 / 40000 = 0.975 ms for the default 2-cycle window at 20 kS/s.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from solenoid_service.errors import ConfigError
from solenoid_service.estimate.models import Calibration, QuadraticCalibration
from solenoid_service.estimate.observer import (
    DirectEstimator,
    KalmanEstimator,
    _damped_oscillator_functions,
    _oscillator_functions,
    _spring_mass_discretize,
    direct_delay_noise,
    discretize,
    kalman_delay_noise,
    make_estimator,
)

CAL = Calibration(
    QuadraticCalibration(33.5, -1.56, 0.0178, 0.0107, 0.0199),
    alpha=4.55,
    spring_k_n_per_m=50.0,
    mass_kg=0.0048,
    x0_m=0.004,
    r_nominal_ohm=20.0,
    r_reference_c=25.0,
    stroke_min_m=0.0,
    stroke_max_m=0.005,
    cal_frequency_hz=1000.0,
)
DT = 1e-3  # one estimate per 1 kHz carrier cycle
DELAY = 39 / 2 / 20_000  # 0.975 ms
SIGMA = 10e-6  # per-cycle position noise


def f_ext_truth(x, xdd, i):
    return CAL.force_spring_n(x) - CAL.force_mag_n(x, i) - CAL.mass_kg * xdd


def fit_sine(t, y, w):
    """Amplitude and phase of y ~ A sin(w t + phase) + c (least squares)."""
    m = np.column_stack([np.sin(w * t), np.cos(w * t), np.ones_like(t)])
    c, *_ = np.linalg.lstsq(m, y, rcond=None)
    return math.hypot(c[0], c[1]), math.atan2(c[1], c[0])


def run_sine(est, f_hz, n=3000, sigma=SIGMA, seed=0, report_delay=DELAY):
    """Prescribed x = 2.5 mm + 0.5 mm sin(w t), I = 0.15 + 0.02 sin(w t + 1) A."""
    rng = np.random.default_rng(seed)
    w = 2 * np.pi * f_hz
    t_c = 0.5 + DT * np.arange(n)
    x = 2.5e-3 + 0.5e-3 * np.sin(w * t_c)
    i = 0.15 + 0.02 * np.sin(w * t_c + 1.0)
    z = x + sigma * rng.standard_normal(n)
    out = [est.update(t, zz, ii, True, t_report_s=t + report_delay) for t, zz, ii in zip(t_c, z, i)]
    return out, w


# ----------------------------------------------------------------------------- discretisation
def test_discretize_free_mass_analytic():
    # lam = 0 (no spring): x'' = -F/m. Phi = [[1, dt, -dt^2/(2m)], [0, 1, -dt/m], [0, 0, 1]];
    # Q from q_F on the F column c_F(s) = [-s^2/(2m), -s/m, 1]: Q_xx = q dt^5/(20 m^2),
    # Q_xF = -q dt^3/(6m), Q_vF = -q dt^2/(2m), Q_FF = q dt, Q_vv = q dt^3/(3 m^2), Q_xv = q dt^4/(8 m^2).
    m, q, dt = 0.0048, 0.09, 1e-3
    expected_phi = np.array([[1, dt, -dt * dt / (2 * m)], [0, 1, -dt / m], [0, 0, 1]])
    expected_q = q * np.array(
        [
            [dt**5 / (20 * m * m), dt**4 / (8 * m * m), -(dt**3) / (6 * m)],
            [dt**4 / (8 * m * m), dt**3 / (3 * m * m), -(dt**2) / (2 * m)],
            [-(dt**3) / (6 * m), -(dt**2) / (2 * m), dt],
        ]
    )
    a = np.array([[0, 1, 0], [0, 0, -1 / m], [0, 0, 0.0]])
    for phi, gamma, qq in (
        discretize(a, np.array([0, 2.0, 0]), np.diag([0, 0, q]), dt),
        _spring_mass_discretize(0.0, 1 / m, 2.0, 0.0, q, dt),
    ):
        np.testing.assert_allclose(phi, expected_phi, rtol=1e-12, atol=1e-18)
        np.testing.assert_allclose(gamma, [2.0 * dt * dt / 2, 2.0 * dt, 0], rtol=1e-12)  # constant accel 2 m/s^2
        np.testing.assert_allclose(qq, expected_q, rtol=1e-9, atol=1e-30)


@pytest.mark.parametrize("lam", [1e4, -1.5e4, 3e2, 9e5])
@pytest.mark.parametrize("dt", [1e-3, 0.975e-3, 2e-4])
def test_fast_discretization_equals_van_loan(lam, dt):
    m = 0.0048
    a = np.array([[0, 1, 0], [-lam, 0, -1 / m], [0, 0, 0.0]])
    ref = discretize(a, np.array([0, 3.0, 0]), np.diag([0, 0.01, 0.09]), dt)
    fast = _spring_mass_discretize(lam, 1 / m, 3.0, 0.01, 0.09, dt)
    for r, f in zip(ref, fast):
        np.testing.assert_allclose(f, r, rtol=1e-9, atol=1e-12 * np.max(np.abs(r)))


@pytest.mark.parametrize("beta", [5.2, 0.3, 400.0])
@pytest.mark.parametrize("lam", [1e4, -1.5e4, 3e2, 9e5, 0.0, 1e-9])
@pytest.mark.parametrize("dt", [1e-3, 2e-4])
def test_damped_discretization_equals_van_loan(lam, beta, dt):
    # A = [[0, 1, 0], [-lam, -2 beta, -1/m], [0, 0, 0]]: the viscous damping c = 2 beta m of a
    # calibration (beta = 5.2 1/s is the DS-05A's zeta omega); lam = 0 and ~0 is a magnetic
    # stiffness that cancels the spring's, where (1 - P00) / lam would cancel to nothing.
    m = 0.0048
    if max(math.sqrt(abs(lam)), 2 * beta) * dt > 1:
        pytest.skip("beyond the series' reach: the general method's case")
    a = np.array([[0, 1, 0], [-lam, -2 * beta, -1 / m], [0, 0, 0.0]])
    ref = discretize(a, np.array([0, 3.0, 0]), np.diag([0, 0.01, 0.09]), dt)
    fast = _spring_mass_discretize(lam, 1 / m, 3.0, 0.01, 0.09, dt, beta=beta)
    for r, f in zip(ref, fast):
        np.testing.assert_allclose(f, r, rtol=1e-9, atol=1e-12 * np.max(np.abs(r)))


@pytest.mark.parametrize("lam", [1e4, -1.5e4, 3e2, 0.0])
def test_damped_functions_without_damping_are_the_oscillators(lam):
    for t in (1e-4, 1e-3, 0.9 / math.sqrt(max(abs(lam), 1.0))):
        np.testing.assert_allclose(_damped_oscillator_functions(lam, 0.0, t), _oscillator_functions(lam, t), rtol=1e-13)


def test_damped_functions_match_the_closed_form():
    # underdamped: x = e^{-beta t} (cos(w_d t) + beta sin(w_d t) / w_d), w_d^2 = lam - beta^2
    lam, beta, t = 1.04e4, 5.2, 0.8e-3
    wd = math.sqrt(lam - beta**2)
    e = math.exp(-beta * t)
    p00 = e * (math.cos(wd * t) + beta * math.sin(wd * t) / wd)
    p01 = e * math.sin(wd * t) / wd
    np.testing.assert_allclose(_damped_oscillator_functions(lam, beta, t), [p00, p01, (1 - p00) / lam], rtol=1e-12)


def test_kalman_with_the_calibrations_damping_follows_a_damped_ring_down():
    # A free ring-down of a damped mover (zeta 0.051, the DS-05A's): with the calibration's
    # damping the filter sees no external force; without it, the damping force c v shows as F_ext.
    import dataclasses

    c = 0.05
    cal = dataclasses.replace(CAL, damping_n_s_per_m=c)
    w0 = math.sqrt(CAL.spring_k_n_per_m / CAL.mass_kg)
    beta = c / (2 * CAL.mass_kg)
    wd = math.sqrt(w0**2 - beta**2)
    t = 0.5 + DT * np.arange(400)
    tr = t - t[0]
    x = CAL.x0_m + 1e-3 * np.exp(-beta * tr) * np.cos(wd * tr)  # no current: x0 is the rest point
    v = 1e-3 * np.exp(-beta * tr) * (-beta * np.cos(wd * tr) - wd * np.sin(wd * tr))
    for calib, expect_zero in ((cal, True), (CAL, False)):
        est = KalmanEstimator(calib, force_rate_noise_n_per_sqrt_s=0.15)
        est.update(t[0] - DT, x[0], 0.0, True)
        f = np.array([est.update(tt, xx, 0.0, True).force_ext_n for tt, xx in zip(t, x)])
        tail = slice(150, None)  # after the filter's start-up
        if expect_zero:
            assert np.max(np.abs(f[tail])) < 0.2e-3
        else:  # it reads the damping force, c v (a 1e-3 m * 102 rad/s * 0.05 N s/m ~ 5 mN amplitude)
            assert np.max(np.abs(f[tail] - c * v[tail])) < 1.0e-3 < np.max(np.abs(f[tail]))


def test_direct_subtracts_the_calibrations_damping():
    import dataclasses

    cal = dataclasses.replace(CAL, damping_n_s_per_m=0.05)
    a, b = DirectEstimator(CAL), DirectEstimator(cal)
    t = 0.5 + DT * np.arange(300)
    x = 2.5e-3 + 0.5e-3 * np.sin(2 * np.pi * 5 * t)
    for tt, xx in zip(t, x):
        ea, eb = a.update(tt, xx, 0.1, True), b.update(tt, xx, 0.1, True)
        assert eb.force_ext_n == pytest.approx(ea.force_ext_n - 0.05 * ea.velocity_m_s, abs=1e-15)
    assert abs(ea.velocity_m_s) > 1e-3


# ----------------------------------------------------------------------------- static
@pytest.mark.parametrize("name", ["direct", "kalman"])
def test_static_force_converges(name):
    est = make_estimator(name, CAL)
    # Start at rest at 3 mm with 0.1 A, then hold 2.5 mm and 0.15 A (noise-free):
    # F_ext -> k (x0 - x) - F_mag = 50 * 1.5e-3 - F_mag(2.5 mm, 0.15 A).
    # F_mag = 2.275 |dL/dx| 0.0225 with |dL/dx| = 1/sqrt(1.56^2 - 0.134 * 15.3) = 1.6150 H/m -> 82.67 mN,
    # so F_ext = 75 - 82.67 = -7.67 mN (the magnet pulls harder than the spring: an object holds it up).
    expected = 50.0 * 1.5e-3 - CAL.force_mag_n(2.5e-3, 0.15)
    assert expected == pytest.approx(0.075 - 2.275 * 0.0225 / math.sqrt(1.56**2 - 0.134 * 15.3), rel=1e-9)
    t = 0.0
    est.update(t, 3e-3, 0.1, True)
    for _ in range(600):
        t += DT
        e = est.update(t, 2.5e-3, 0.15, True)
    assert e.force_ext_n == pytest.approx(expected, abs=1e-7)
    assert e.position_m == pytest.approx(2.5e-3, abs=1e-9) and abs(e.velocity_m_s) < 1e-6
    assert e.force_mag_n == pytest.approx(CAL.force_mag_n(2.5e-3, 0.15), rel=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["direct", "kalman"])
def test_static_force_with_noise(name):
    est = make_estimator(name, CAL)
    rng = np.random.default_rng(11)
    expected = 50.0 * 1.5e-3 - CAL.force_mag_n(2.5e-3, 0.15)
    f = []
    for n in range(3000):
        f.append(est.update(n * DT, 2.5e-3 + SIGMA * rng.standard_normal(), 0.15, True).force_ext_n)
    f = np.array(f[500:])
    # unbiased: the mean of 2500 correlated estimates is within 0.3 mN; the spread is the
    # steady-state figure of the default setting (observer "Delay against noise") on the
    # linearised plant: k' = k + dF_mag/dx at 2.5 mm, 0.15 A (direct ~2 mN, Kalman ~4 mN).
    # (It was a fixed 3.5 mN bound for the Kalman filter; the default q_F rose from 0.1 to 0.15.)
    stiffness = 50.0 + CAL.force_mag_and_stiffness(2.5e-3, 0.15)[1]
    if name == "kalman":
        figure = kalman_delay_noise(CAL.mass_kg, stiffness, SIGMA, math.sqrt(est._q_f), lookahead_s=0.0)
    else:
        figure = direct_delay_noise(CAL.mass_kg, stiffness, SIGMA, est.cutoff_hz)
    assert abs(np.mean(f) - expected) < 0.3e-3
    assert np.std(f) == pytest.approx(figure.force_noise_n, rel=0.12)


def test_kalman_step_response_at_zero_current():
    # I = 0 -> F_mag = 0 and the model is linear: a 39.2 mN weight placed at t = 0 on the mover
    # resting at x0 gives x(t) = x0 - (F/k)(1 - cos(wn t)), wn = sqrt(k/m) = 102.1 rad/s (undamped).
    est = KalmanEstimator(CAL, lookahead_s=DELAY)
    rng = np.random.default_rng(2)
    f, wn = 0.0392, math.sqrt(50.0 / 0.0048)
    times, out = [], []
    for n in range(-200, 400):
        t = n * DT
        x = 0.004 - (f / 50.0 * (1 - math.cos(wn * t)) if t > 0 else 0.0)
        out.append(est.update(t, x + SIGMA * rng.standard_normal(), 0.0, True).force_ext_n)
        times.append(t)
    times, out = np.array(times), np.array(out)
    t90 = times[np.argmax((times > 0) & (out > 0.9 * f))]
    assert 0.002 < t90 < 0.015  # measured ~8 ms at the default q_F (docstring table)
    assert abs(np.mean(out[times > 0.1]) - f) < 1e-3


# ----------------------------------------------------------------------------- sinusoid
def test_direct_without_inertia_is_biased_by_exactly_m_xdd():
    est = DirectEstimator(CAL, include_inertia=False)
    out, w = run_sine(est, 5.0, n=400, sigma=0.0)
    t = np.array([e.t_s for e in out])  # the direct estimate describes the window centre
    x = 2.5e-3 + 0.5e-3 * np.sin(w * t)
    xdd = -0.5e-3 * w * w * np.sin(w * t)
    i = 0.15 + 0.02 * np.sin(w * t + 1.0)
    got = np.array([e.force_ext_n for e in out])
    # Eq. 19 with m x'' := 0 returns F_ext + m x'' (peak 0.0048 * 987 * 0.5e-3 = 2.4 mN at 5 Hz).
    np.testing.assert_allclose(got, f_ext_truth(x, xdd, i) + CAL.mass_kg * xdd, rtol=1e-9, atol=1e-12)


@pytest.mark.slow
def test_kalman_tracks_sinusoidal_force_and_compensates_delay():
    f_hz = 5.0
    kf, w = run_sine(KalmanEstimator(CAL), f_hz)
    kf0, _ = run_sine(KalmanEstimator(CAL), f_hz, report_delay=0.0)  # report at the window centre
    direct, _ = run_sine(DirectEstimator(CAL), f_hz)
    sl = slice(1000, None)  # after 1 s of warm-up: 2 s = 10 whole periods

    def series(out, attr):
        return np.array([getattr(e, attr) for e in out])[sl]

    # Phase lags are measured against the truth at the instant the estimate becomes
    # available, t_c + DELAY (what a consumer reading the estimate sees).
    t_avail = series(kf, "t_s")
    np.testing.assert_allclose(t_avail, series(direct, "t_s") + DELAY)
    x_true = 2.5e-3 + 0.5e-3 * np.sin(w * t_avail)
    xdd = -0.5e-3 * w * w * np.sin(w * t_avail)
    f_true = f_ext_truth(x_true, xdd, 0.15 + 0.02 * np.sin(w * (t_avail - DELAY) + 1.0))
    a_x, p_x = fit_sine(t_avail, x_true, w)

    def lag_deg(y, p_ref):
        return math.degrees(p_ref - fit_sine(t_avail, y, w)[1])

    lag_kf = lag_deg(series(kf, "position_m"), p_x)
    lag_kf0 = lag_deg(series(kf0, "position_m"), p_x)
    lag_direct = lag_deg(series(direct, "position_m"), p_x)
    # The direct position is the measurement: it lags by w DELAY = 2 pi 5 0.975e-3 rad = 1.755 deg.
    assert lag_direct == pytest.approx(math.degrees(w * DELAY), abs=0.1)
    # Without the prediction the KF lags like the measurement, plus its own filtering (~0.3 deg).
    assert math.degrees(w * DELAY) - 0.1 < lag_kf0 < math.degrees(w * DELAY) + 0.5
    # The prediction to the newest sample removes most of the delay. What remains
    # (measured 0.56 deg = 0.3 ms) comes from the lagging F_ext estimate feeding the model
    # (noise-free and at constant current it is 0.25 deg).
    assert abs(lag_kf) < 0.7
    assert abs(lag_kf) < lag_direct / 2.5
    a_kx, _ = fit_sine(t_avail, series(kf, "position_m"), w)
    assert a_kx == pytest.approx(a_x, rel=0.01)

    # Force: amplitude right, phase lag from the random-walk model (docstring: 9 deg at 5 Hz).
    a_f, p_f = fit_sine(t_avail, f_true, w)
    a_kf, _ = fit_sine(t_avail, series(kf, "force_ext_n"), w)
    assert a_kf == pytest.approx(a_f, rel=0.03)
    assert 3.0 < lag_deg(series(kf, "force_ext_n"), p_f) < 12.0
    # Magnetic force reported at the same instant, from the predicted position.
    np.testing.assert_allclose(
        series(kf, "force_mag_n"),
        CAL.force_mag_n(series(kf, "position_m"), 0.15 + 0.02 * np.sin(w * (t_avail - DELAY) + 1.0)),
        rtol=1e-9,
    )


def test_direct_force_at_low_frequency():
    out, w = run_sine(DirectEstimator(CAL), 2.0)
    t = np.array([e.t_s for e in out])[1000:]
    x = 2.5e-3 + 0.5e-3 * np.sin(w * t)
    xdd = -0.5e-3 * w * w * np.sin(w * t)
    f_true = f_ext_truth(x, xdd, 0.15 + 0.02 * np.sin(w * t + 1.0))
    a_t, p_t = fit_sine(t, f_true, w)
    a_e, p_e = fit_sine(t, np.array([e.force_ext_n for e in out])[1000:], w)
    # At 2 Hz the 2 x 30 Hz filter delays m x'' by ~2 tau = 10.6 ms, i.e. 7.6 deg of a term
    # that is only 0.4 mN of a ~13 mN force: overall within 2 % and 1 deg.
    assert a_e == pytest.approx(a_t, rel=0.02)
    assert abs(math.degrees(p_e - p_t)) < 1.0


# ----------------------------------------------------------------------------- invalid input
def test_invalid_measurements_predict_only():
    kf = KalmanEstimator(CAL, lookahead_s=DELAY)
    direct = DirectEstimator(CAL)
    w = 2 * np.pi * 3.0
    worst = 0.0
    for n in range(1500):
        t = n * DT
        x = 2.5e-3 + 0.3e-3 * math.sin(w * t)
        valid = not (1000 <= n < 1010)  # a 10 ms dropout
        e = kf.update(t, x if valid else float("nan"), 0.15, valid)
        d = direct.update(t, x, 0.15, valid)
        assert e.measurement_used == valid and d.measurement_used == valid
        if not valid:
            assert math.isnan(d.position_m) and math.isnan(d.force_ext_n)
            worst = max(worst, abs(e.position_m - (2.5e-3 + 0.3e-3 * math.sin(w * (t + DELAY)))))
            assert math.isfinite(e.force_ext_n)
    # The model carries the motion through the dropout. Its error grows like the force
    # error: F_ext lags ~5 deg at 3 Hz, i.e. ~2.4 mN of a ~25 mN swing, and
    # dF tau^2 / (2 m) = 2.4e-3 * 1e-4 / 0.0096 = 25 um after tau = 10 ms. (Holding the last
    # measurement would be off by up to v tau = 0.3e-3 * 2 pi 3 * 0.01 = 57 um.)
    assert worst < 40e-6
    # Reported std at the newest sample (prediction 0.975 ms ahead): about the measurement
    # noise (the KF trades no smoothing for no lag at this q_F); the empirical error matches.
    assert SIGMA / 2 < e.position_std_m < 2 * SIGMA and e.force_ext_std_n < 10e-3


def test_kalman_before_first_valid_and_reset():
    kf = KalmanEstimator(CAL)
    e = kf.update(0.0, float("nan"), 0.1, False)
    assert not e.measurement_used and math.isnan(e.position_m)
    kf.update(0.001, 2e-3, 0.1, True)
    kf.reset()
    e = kf.update(0.0, 3e-3, 0.1, True)  # time may restart after reset
    assert e.position_m == pytest.approx(3e-3)


def test_long_gap_uses_general_discretization():
    kf = KalmanEstimator(CAL)
    kf.update(0.0, 2.5e-3, 0.15, True)
    e = kf.update(0.5, 2.5e-3, 0.15, True)  # 0.5 s step: sqrt(k/m) dt = 51 > 1
    assert math.isfinite(e.force_ext_n) and math.isfinite(e.position_std_m)


def test_a_prior_that_knows_less_than_the_stroke_restarts_the_filter():
    """Near the closed end the magnetic stiffness outweighs the spring (lam < 0): a 150 ms gap grows
    the prediction's variance as cosh(sqrt(-lam) dt)**2 past the stroke's square, to a covariance
    singular to double precision. The next measurement restarts the filter as the first one did
    (state at rest on the measurement, the initial covariance); a stable gap does not."""
    kf = KalmanEstimator(CAL)
    x, i = 0.3e-3, 0.15
    assert CAL.spring_k_n_per_m + CAL.force_mag_and_stiffness(x, i)[1] < 0  # the premise: unstable
    for n in range(20):
        kf.update(n * DT, x + 1e-6 * n, i, True)
    p_pred = kf._predict(kf.state, kf.covariance, 0.15, i)[1]
    assert p_pred[0, 0] > 0.005**2  # beyond the stroke
    e = kf.update(19 * DT + 0.15, 0.25e-3, i, True)
    f0 = float(CAL.force_spring_n(0.25e-3)) - CAL.force_mag_and_stiffness(0.25e-3, i)[0]
    np.testing.assert_array_equal(kf.state, [0.25e-3, 0.0, f0])
    np.testing.assert_array_equal(kf.covariance, np.diag([kf.r, kf._p0_v, kf._p0_f]))
    assert e.measurement_used and abs(e.position_m - 0.25e-3) < 1e-6
    # invalid windows across the same gap predict only; the restart waits for a measurement
    kf2 = KalmanEstimator(CAL)
    kf2.update(0.0, x, i, True)
    e2 = kf2.update(0.15, float("nan"), i, False)
    assert not e2.measurement_used and kf2.covariance[0, 0] > 0.005**2
    # a stable gap of 0.5 s at mid-stroke: the prior still carries information, no restart
    kf3 = KalmanEstimator(CAL)
    kf3.update(0.0, 2.5e-3, 0.15, True)
    kf3.update(0.001, 2.51e-3, 0.15, True)
    kf3.update(0.5, 2.5e-3, 0.15, True)
    assert kf3.covariance[1, 1] != kf3._p0_v and kf3.state[1] != 0.0


def test_time_and_option_checks():
    for est in (KalmanEstimator(CAL), DirectEstimator(CAL)):
        est.update(1.0, 2e-3, 0.1, True)
        with pytest.raises(ValueError, match="increase"):
            est.update(1.0, 2e-3, 0.1, True)
    with pytest.raises(ValueError, match="t_report_s"):
        KalmanEstimator(CAL).update(1.0, 2e-3, 0.1, True, t_report_s=0.5)
    with pytest.raises(ConfigError, match="unknown estimator"):
        make_estimator("luenberger", CAL)
    with pytest.raises(ConfigError, match="position_noise_m"):
        make_estimator("kalman", CAL, position_noise_m=0.0)
    with pytest.raises(ConfigError, match="kalman"):
        make_estimator("kalman", CAL, cutoff_hz=3.0)
    assert isinstance(make_estimator("direct", CAL, include_inertia=False), DirectEstimator)


def test_kalman_with_table_survives_current_beyond_the_grid():
    # A table calibrated up to 0.3 A knows no force law at 0.5 A: the filter keeps the last
    # usable magnetic force instead of turning its state into NaN.
    from solenoid_service.estimate.models import TableCalibration

    lg = np.linspace(0.0107, 0.0199, 30)
    q = CAL.position
    row = q.position_m(lg)
    table = TableCalibration(lg, [0.0, 0.3], np.stack([row, row]))
    cal = Calibration(
        table,
        alpha=4.55,
        spring_k_n_per_m=50.0,
        mass_kg=0.0048,
        x0_m=0.004,
        r_nominal_ohm=20.0,
        r_reference_c=25.0,
        stroke_min_m=0.0,
        stroke_max_m=0.005,
        cal_frequency_hz=1000.0,
    )
    kf = KalmanEstimator(cal)
    for n in range(50):
        e = kf.update(n * DT, 2.5e-3, 0.15 if n < 25 else 0.5, True)
    assert math.isfinite(e.position_m) and math.isfinite(e.force_ext_n)
    assert e.position_m == pytest.approx(2.5e-3, abs=5e-6)
