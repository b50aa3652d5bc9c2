"""The calibration tool's pure parts against analytic answers: plan, pull-in, end stop, fits.

Synthetic plant used below (SI): the paper's Table 1 quadratic as the *de-saturated* curve,
``x = a Lu**2 + b Lu + c`` with a = 33.5 m/H**2, b = -1.56 m/H, c = 0.0178 m, and an incremental
inductance ``L = Lu / (1 + kappa I**2)``, kappa = 0.75 1/A**2 (cubic magnetisation with
I_s = 2 A: kappa = 3 / I_s**2). Rest positions follow the static balance
``k (x0 - x) = (alpha/2) |dL/dx| I**2`` with k = 50 N/m, alpha = 4.55, x0 = 3 mm.
"""

import math

import numpy as np
import pytest

from solenoid_service.errors import CalibrationError
from solenoid_service.estimate.fit import fit_quadratic_saturating, fit_saturation, saturation_table
from solenoid_service.estimate.models import Calibration, QuadraticCalibration
from solenoid_service.tools.calibrate import (
    BoardConstants,
    CalPoint,
    detect_end_stop,
    equilibrium_curve,
    fit_points,
    predicted_pull_in,
    residual_grows_with_current,
    sweep_plan,
)

A, B, C = 33.5, -1.56, 0.0178
K, ALPHA, X0 = 50.0, 4.55, 3.0e-3
KAPPA = 0.75
PAPER = QuadraticCalibration(A, B, C, 10.633064e-3, 20.0e-3)
CONSTANTS = BoardConstants(
    spring_k_n_per_m=K,
    mass_kg=4.8e-3,
    x0_m=X0,
    alpha=ALPHA,
    r_nominal_ohm=20.0,
    r_reference_c=20.0,
    stroke_min_m=0.0,
    stroke_max_m=5e-3,
)


def paper_calibration() -> Calibration:
    return Calibration(
        position=PAPER,
        alpha=ALPHA,
        spring_k_n_per_m=K,
        mass_kg=4.8e-3,
        x0_m=X0,
        r_nominal_ohm=20.0,
        r_reference_c=20.0,
        stroke_min_m=0.0,
        stroke_max_m=5e-3,
        cal_frequency_hz=1000.0,
    )


def rest_current_a(x):
    """I at which the mover rests at x: I**2 = k (x0 - x) / ((alpha/2) |dL/dx|)."""
    return np.sqrt(K * (X0 - x) / (0.5 * ALPHA * np.abs(PAPER.dl_dx_h_per_m(x))))


def synthetic_points(x_m, kappa=KAPPA, noise_l_h=0.0, seed=0, stop_currents_a=()):
    """CalPoints of the synthetic plant at rest positions x_m (sweep up), plus points on the stop."""
    rng = np.random.default_rng(seed)
    x_m = np.asarray(x_m, dtype=float)
    i = rest_current_a(x_m)
    lu = PAPER.inductance_h_at(x_m)
    lh = lu / (1 + kappa * i * i) + rng.normal(0, noise_l_h, x_m.size)
    pts = [
        CalPoint(
            k,
            "up",
            float(i[k]),
            float(lh[k]),
            10e-6,
            float(i[k]),
            float(20 * i[k]),
            float(x_m[k]),
            0.2e-6,
            500,
            5000,
            0,
            1,
        )
        for k in range(x_m.size)
    ]
    l_stop = PAPER.inductance_h_at(0.0)
    for ic in stop_currents_a:
        pts.append(
            CalPoint(
                len(pts),
                "up",
                ic,
                float(l_stop / (1 + kappa * ic * ic)),
                10e-6,
                ic,
                20 * ic,
                0.0,
                0.2e-6,
                500,
                5000,
                0,
                1,
            )
        )
    return pts


def test_sweep_plan_goes_up_and_back_down():
    p = sweep_plan("current", 0.12, 4, settle_s=0.5, average_s=0.3, ramp_s=0.1)
    assert p.setpoints == pytest.approx((0, 0.03, 0.06, 0.09, 0.12, 0.09, 0.06, 0.03, 0))  # 2N + 1 levels
    assert p.directions == ("up",) * 5 + ("down",) * 4
    assert p.unit == "A"
    with pytest.raises(ValueError, match="steps"):
        sweep_plan("current", 0.1, 0, settle_s=0, average_s=1, ramp_s=0)
    with pytest.raises(ValueError, match="mode"):
        sweep_plan("force", 0.1, 3, settle_s=0, average_s=1, ramp_s=0)


def test_predicted_pull_in_matches_the_analytic_point():
    # I**2 ~ (x0 - x) sqrt(D), D = b**2 - 4a(c - x); d/dx = 0 where D = 2a (x0 - x), i.e.
    # x* = (2a x0 - b**2 + 4ac) / (6a) = (0.201 - 2.4336 + 2.3852) / 201 = 0.7592 mm, and
    # I*  = sqrt((2k/alpha) (x0 - x*) sqrt(2a (x0 - x*))) = 0.13815 A.
    x_star = (2 * A * X0 - B * B + 4 * A * C) / (6 * A)
    i_star = math.sqrt(2 * K / ALPHA * (X0 - x_star) * math.sqrt(2 * A * (X0 - x_star)))
    i_pull, x_pull = predicted_pull_in(paper_calibration())
    assert x_pull == pytest.approx(x_star, abs=5e-6)
    assert i_pull == pytest.approx(i_star, rel=1e-4)
    assert i_pull == pytest.approx(0.13815, abs=1e-4)


def test_equilibrium_curve_is_the_static_balance_up_to_pull_in():
    i, f = equilibrium_curve(PAPER, ALPHA, K, X0)
    assert np.all(np.diff(i) > 0)
    assert i[-1] == pytest.approx(predicted_pull_in(paper_calibration())[0], rel=1e-3)
    x = X0 - f / K
    # Each point satisfies k (x0 - x) = (alpha/2) |dL/dx| I**2.
    np.testing.assert_allclose(f, 0.5 * ALPHA * np.abs(PAPER.dl_dx_h_per_m(x)) * i * i, rtol=1e-9)


def test_end_stop_detected_by_position_and_by_standstill():
    x = np.array([3.0, 2.95, 2.7, 2.2, 1.4, 0.0, 0.0, 1.4, 2.2, 2.7, 2.95, 2.96]) * 1e-3
    i = np.array([0, 20, 60, 100, 130, 150, 140, 130, 100, 60, 20, 0]) * 1e-3
    assert detect_end_stop(i, x, 0.0).tolist() == [False] * 5 + [True, True] + [False] * 5
    # A reference whose zero is not the closed position: the stop is found by the standstill of
    # x while I changes (the points at 150 and 140 mA read the same 0.3 mm).
    shifted = detect_end_stop(i, x + 0.3e-3, 0.0)
    assert shifted.tolist() == [False] * 5 + [True, True] + [False] * 5
    # Static friction at rest (x unchanged from 0 to 20 mA) is not a stop: it is at the rest position.
    x_f = np.array([3.0, 3.0, 2.9, 2.7, 2.9, 3.0, 3.0]) * 1e-3 + 1e-3
    i_f = np.array([0, 10, 40, 60, 40, 10, 0]) * 1e-3
    assert not detect_end_stop(i_f, x_f, 0.0).any()


def test_residual_growth_criterion():
    i = np.linspace(0, 0.12, 12)
    rng = np.random.default_rng(3)
    noise = rng.normal(0, 1e-6, i.size)
    assert not residual_grows_with_current(i, noise, noise_m=1e-6)
    # A residual ~ I**4 (saturation left in a quadratic): 30 um at the top, tiny at the bottom.
    grows = 30e-6 * (i / i.max()) ** 4 * np.where(np.arange(i.size) % 2, 1, -1)
    assert residual_grows_with_current(i, grows + noise, noise_m=1e-6)
    assert not residual_grows_with_current(i[:4], grows[:4], noise_m=1e-6)  # too few points to say
    # With the current-dependent model's residual: a real residual that it removes (10 -> 1 um)
    # counts, one that it leaves (10 -> 8 um: the shape of L(x), not the current) does not.
    bow = 10e-6 * np.cos(np.linspace(0, 2 * np.pi, i.size))
    assert residual_grows_with_current(i, bow, 1e-6, table_residual_m=0.1 * bow)
    assert not residual_grows_with_current(i, bow, 1e-6, table_residual_m=0.8 * bow)
    assert not residual_grows_with_current(i, 0.2 * bow, 1e-6, table_residual_m=0.0 * bow)  # 1.4 um < 3 um
    # When the table fitted kappa to the same points, the halving must also be significant:
    # F = ((SSR_q - SSR_t)/1) / (SSR_t/(n - 4)) = (1 - 0.49**2) / (0.49**2/(n - 4)): 12 points give
    # F = 25.3 > F(0.99; 1, 8) = 11.3; 7 points give F = 9.5 < F(0.99; 1, 3) = 34.1.
    assert residual_grows_with_current(i, bow, 1e-6, table_residual_m=0.49 * bow, table_extra_params=1)
    assert not residual_grows_with_current(i[:7], bow[:7], 1e-6, table_residual_m=0.49 * bow[:7], table_extra_params=1)


def test_fit_saturation_recovers_kappa_at_the_stop():
    i = np.array([0.13, 0.14, 0.15, 0.16])
    lh = 20e-3 / (1 + KAPPA * i * i)
    s = fit_saturation(i, lh, source="stop")
    assert s.saturation_per_a2 == pytest.approx(KAPPA, rel=1e-6)
    # Incremental L at 0.2 A is 1 - 1/(1 + 0.75 * 0.04) = 2.91 % lower.
    assert s.drop_at(0.2) == pytest.approx(0.03 / 1.03, rel=1e-9)
    with pytest.raises(CalibrationError, match="two or more currents"):
        fit_saturation([0.1, 0.1], [20e-3, 20e-3])


def test_saturation_table_inverts_the_model():
    x = np.linspace(1.2e-3, 3.0e-3, 10)
    i = rest_current_a(x)
    lu = PAPER.inductance_h_at(x)
    quad, sat = fit_quadratic_saturating(lu / (1 + KAPPA * i * i), i, x, saturation_per_a2=KAPPA, l_margin_h=20e-6)
    assert (quad.a_m_per_h2, quad.b_m_per_h, quad.c_m) == pytest.approx((A, B, C), rel=1e-6)
    t = saturation_table(quad, KAPPA, 1.05 * i.max())
    # Off the sweep path too: at x = 2.5 mm with 0.12 A (a load would hold it there).
    l_off = PAPER.inductance_h_at(2.5e-3) / (1 + KAPPA * 0.12**2)
    assert float(t.position_m(l_off, 0.12)) == pytest.approx(2.5e-3, abs=0.5e-6)  # bilinear error < 0.5 um
    assert np.isnan(t.position_m(l_off, 0.2))  # beyond the calibrated current


def test_fit_points_recovers_the_synthetic_plant():
    x = np.linspace(1.3e-3, 3.0e-3, 11)
    pts = synthetic_points(x, noise_l_h=0.2e-6, stop_currents_a=(0.15, 0.16))
    rep = fit_points(pts, CONSTANTS, info=paper_calibration(), f_carrier_hz=1000.0, min_current_span_a=5e-3)
    assert rep.at_stop.tolist() == [False] * 11 + [True, True]
    assert rep.saturation is not None and rep.saturation.source.startswith("end stop")
    assert rep.saturation.saturation_per_a2 == pytest.approx(KAPPA, rel=1e-3)
    # The quadratic absorbs the saturation along the path (a few um of residual at most), the table
    # models it: both fit the path, the table better.
    assert rep.quadratic_rms_m < 3e-6
    assert rep.table_rms_m < 0.5e-6
    assert rep.model_kind == "quadratic"
    # The static balance holds with the fitted constants: alpha * |dL/dx| is what the data fix. With
    # the quadratic in the *measured* (saturated) L, |dL/dx| along the path is a little smaller
    # than the plant's (L rises less as the gap closes because I rises too), so alpha comes out
    # a few per cent larger than 4.55; with the table it is the plant's times (1 + kappa I**2).
    # The force law through the quadratic's dL/dx is then off by < 1 mN (of 70 mN at the top).
    assert rep.alpha.residual_rms_n < 1e-3
    assert rep.alpha.alpha == pytest.approx(ALPHA, rel=0.05)
    assert rep.alpha.x0_m == pytest.approx(X0, abs=25e-6)
    assert rep.r_nominal_ohm == pytest.approx(20.0)
    assert rep.calibration.cal_frequency_hz == 1000.0

    forced = fit_points(pts, CONSTANTS, info=None, f_carrier_hz=1000.0, force_table=True, min_current_span_a=5e-3)
    assert forced.model_kind == "table"
    assert forced.alpha.alpha == pytest.approx(ALPHA * (1 + KAPPA * 0.1**2), rel=0.01)
    assert forced.alpha.residual_rms_n < 0.2e-3
    assert forced.alpha.x0_m == pytest.approx(X0, abs=5e-6)


def test_fit_points_picks_the_table_when_the_quadratic_residual_grows():
    # Strong saturation (kappa = 4 1/A**2: 6 % at 0.12 A) leaves ~9 um in the best quadratic, which
    # the table removes; with the stop measuring kappa, the table is chosen automatically.
    x = np.linspace(1.3e-3, 3.0e-3, 12)
    pts = synthetic_points(x, kappa=4.0, stop_currents_a=(0.15, 0.16))
    rep = fit_points(pts, CONSTANTS, info=None, f_carrier_hz=1000.0, min_current_span_a=5e-3)
    assert rep.residual_grows
    assert rep.model_kind == "table"
    assert rep.quadratic_rms_m > 5e-6
    assert rep.table_rms_m < rep.quadratic_rms_m / 4


def test_fit_points_refuses_a_sweep_that_did_not_move_the_mover():
    x = np.full(7, 3.0e-3)
    pts = [
        CalPoint(k, "up", 0.001 * k, 13.3e-3, 10e-6, 0.001 * k, 0.02 * k, float(x[k]), 0.1e-6, 100, 100, 0, 1)
        for k in range(7)
    ]
    with pytest.raises(CalibrationError, match="hardly moved"):
        fit_points(pts, CONSTANTS, info=None, f_carrier_hz=1000.0)


def test_first_drive_starts_eq18_above_its_current_threshold():
    from solenoid_service.config import parse_config
    from solenoid_service.tools.calibrate import first_drive

    imp = parse_config({"estimation": {"inductance_method": "impedance"}})
    eq18 = parse_config({"estimation": {"inductance_method": "eq18", "min_idc_a": 0.015}})
    assert first_drive(imp, "current", 20.0) == 0.0
    assert first_drive(eq18, "current", 20.0) == pytest.approx(0.03)  # twice min_idc_a
    assert first_drive(eq18, "voltage", 20.0) == pytest.approx(0.6)  # the same current through R


def test_positioner_fit_finds_the_clock_lag_and_the_surface():
    """Synthetic positioner data: a stage sine, estimates stamped 1.7 ms late, three held currents."""
    from solenoid_service.tools.calibrate import PositionerLevel, fit_positioner

    a, b, c = 33.5, -1.56, 0.0178

    def l_of(x, i):  # the paper's curve, falling 4 % at 0.2 A
        return (-b - np.sqrt(b * b - 4 * a * (c - x))) / (2 * a) * (1 - 0.04 * (i / 0.2) ** 2)

    rng = np.random.default_rng(2)
    levels = []
    for k, i_a in enumerate((0.0, 0.1, 0.2)):
        t_ref = (np.arange(4000) * 0.5e-3 + 2.0 * k) * 1e9  # reference at 2 kS/s, 2 s per level
        x_ref = 2.5e-3 + 2.2e-3 * np.sin(2 * np.pi * 0.5 * t_ref / 1e9)
        t_est = t_ref[10:-10:2]  # estimates at 1 kS/s, within the reference's span
        x_true = np.interp(t_est - 1.7e6, t_ref, x_ref)  # an estimate stamped t describes t - 1.7 ms
        lh = l_of(x_true, i_a) + rng.normal(0, 2e-6, t_est.size)
        levels.append(
            PositionerLevel(i_a, t_est.astype(np.int64), lh, np.full(t_est.size, i_a), t_ref.astype(np.int64), x_ref)
        )
    const = BoardConstants(50.0, 4.8e-3, 3e-3, 4.55, 20.0, 20.0, 0.0, 5e-3)
    rep = fit_positioner(levels, const, f_carrier_hz=1000.0)
    assert rep.lag_s == pytest.approx(-1.7e-3, abs=0.05e-3)
    xs = np.linspace(0.5e-3, 4.5e-3, 9)
    for i_a in (0.05, 0.15):  # currents between the held levels
        err = rep.model.position_m(l_of(xs, i_a), i_a) - xs
        assert np.max(np.abs(err)) < 3e-6
    assert rep.calibration.alpha == 4.55 and rep.force_law_source == "INFO"
