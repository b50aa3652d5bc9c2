"""estimate.fit offline: every fit against synthetic data with a known answer (no simulator, no service).

Synthetic coil, SI: the paper's Table 1 quadratic as the *de-saturated* curve,
``x = a Lu**2 + b Lu + c`` with a = 33.5 m/H**2, b = -1.56 m/H, c = 0.0178 m (0.0335 mm/mH**2 =
0.0335e-3 m / 1e-6 H**2), and an incremental inductance ``L = Lu / (1 + kappa I**2)``,
kappa = 0.75 1/A**2. Rest positions follow the static balance ``k (x0 - x) = (alpha/2) |dL/dx| I**2``
with k = 50 N/m, alpha = 4.55, x0 = 3 mm. The existing fit tests in test_dsp_calibration.py and
tests/service_calibrate/test_calibrate_fit.py cover the main recoveries; these cover each fit's
other promises (refusals, ranges, error bars) and the sweep-fit pieces that
:func:`solenoid_service.tools.calibrate.fit_points` is built from.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from solenoid_service.errors import CalibrationError
from solenoid_service.estimate.fit import (
    dc_resistance_ohm,
    fit_alpha,
    fit_quadratic,
    fit_quadratic_saturating,
    fit_saturation,
    fit_surface,
    fit_sweep_saturation,
    fit_table,
    inductance_margin_h,
    position_residual_m,
    saturation_table,
    static_balance_residual_n,
    surface_design,
    sweep_noise_m,
)
from solenoid_service.estimate.models import Calibration, QuadraticCalibration, TableCalibration

A, B, C = 33.5, -1.56, 0.0178
K, ALPHA, X0 = 50.0, 4.55, 3.0e-3
KAPPA = 0.75
PAPER = QuadraticCalibration(A, B, C, 10.633064e-3, 20.0e-3)  # x from 5 mm (L_min) to 0 (L_max)


def l_u(x):
    """De-saturated inductance on the falling branch: Lu = (-b - sqrt(b**2 - 4a(c - x))) / (2a)."""
    return (-B - np.sqrt(B * B - 4 * A * (C - x))) / (2 * A)


def rest_current_a(x):
    """I at which the mover rests at x under the de-saturated curve: I**2 = k (x0 - x) / ((alpha/2)|dL/dx|)."""
    return np.sqrt(K * (X0 - x) / (0.5 * ALPHA * np.abs(PAPER.dl_dx_h_per_m(x))))


def sweep(x, kappa=KAPPA):
    """(L, I, x) of a DC sweep through rest positions x."""
    x = np.asarray(x, dtype=float)
    i = rest_current_a(x)
    return l_u(x) / (1 + kappa * i * i), i, x


# ----------------------------------------------------------------------------- fit_quadratic
def test_fit_quadratic_skips_nan_points_and_keeps_a_given_range():
    lh = np.linspace(0.011, 0.0199, 9)
    x = A * lh**2 + B * lh + C
    lh[3] = np.nan  # a level without estimates
    q = fit_quadratic(lh, x, 0.0105, 0.0201)
    assert (q.a_m_per_h2, q.b_m_per_h, q.c_m) == pytest.approx((A, B, C), rel=1e-7)
    assert (q.l_min_h, q.l_max_h) == (0.0105, 0.0201)


def test_fit_quadratic_refuses_too_few_points():
    with pytest.raises(CalibrationError, match=">= 3 matching"):
        fit_quadratic([0.011, 0.012], [0.003, 0.002])
    with pytest.raises(CalibrationError, match="fewer than 3 finite"):
        fit_quadratic([0.011, np.nan, 0.013], [0.003, 0.002, 0.001])


# ----------------------------------------------------------------------------- fit_table
def test_fit_table_on_given_grids_and_refusals():
    # x(L, I) = q(L (1 + kappa I**2)) is of degree 2 in L and 2 in I**2: degrees (2, 2) are exact.
    xs = np.linspace(0.5e-3, 4.5e-3, 15)
    levels = np.array([0.0, 0.1, 0.2])
    xg, ig = np.meshgrid(xs, levels)
    lh = l_u(xg) / (1 + KAPPA * ig * ig)
    lgrid = np.linspace(0.012, 0.016, 5)
    t = fit_table(
        lh.ravel(),
        ig.ravel(),
        xg.ravel(),
        inductance_grid_h=lgrid,
        current_grid_a=[0.0, 0.2],
        degree_inductance=2,
        degree_current_sq=2,
    )
    np.testing.assert_array_equal(t.inductance_h, lgrid)
    np.testing.assert_array_equal(t.current_a, [0.0, 0.2])
    lu = lgrid[None, :] * (1 + KAPPA * t.current_a[:, None] ** 2)
    np.testing.assert_allclose(t.position_m_table, A * lu**2 + B * lu + C, rtol=1e-9)
    with pytest.raises(CalibrationError, match="at least 18 finite points"):  # 2 (2+1)(2+1)
        fit_table(lh.ravel()[:17], ig.ravel()[:17], xg.ravel()[:17], degree_inductance=2, degree_current_sq=2)
    with pytest.raises(CalibrationError, match="two or more current levels"):
        fit_table(lh[0], ig[0], xg[0], degree_inductance=2, degree_current_sq=0)


# ----------------------------------------------------------------------------- fit_surface
def test_surface_design_columns_are_the_models_monomials():
    s = np.array([0.3, -0.5])
    u = np.array([0.2, 0.7])
    d = surface_design(s, u, 2, 1)
    # column p (deg_u + 1) + q is s**p u**q
    expected = np.stack([s**p * u**q for p in range(3) for q in range(2)], axis=-1)
    np.testing.assert_array_equal(d, expected)
    assert d.shape == (2, 6) and d[0, 3] == pytest.approx(0.3 * 0.2)  # p = 1, q = 1


def test_fit_surface_box_and_refusals():
    rng = np.random.default_rng(11)
    levels = (0.0, 0.1, 0.2, 0.25)
    x = np.concatenate([rng.uniform(0.3e-3, 4.7e-3, 300) for _ in levels])
    i = np.repeat(levels, 300)
    lh = l_u(x) / (1 + KAPPA * i * i)
    fit = fit_surface(lh, i, x, x_range_m=(0.5e-3, 4.5e-3))
    m = fit.model
    assert (m.x_min_m, m.x_max_m) == (0.5e-3, 4.5e-3)
    assert m.i_max_a == pytest.approx(0.25 * 1.02 + 1e-3)  # top level + 2 % + 1 mA of ripple
    # x(L, I) = q(L (1 + kappa I**2)) is a polynomial of degrees (2, 2): the forward fit is exact. The
    # inverse L(x, I) = Lu(x) / (1 + kappa I**2) holds a square root and a reciprocal, which degrees
    # (6, 2) follow to a fraction of a micrometre (0.37 um here).
    assert fit.residual_rms_m < 1e-12 and fit.inverse_residual_rms_m < 1e-6 and fit.n_rejected == 0
    assert float(m.position_m(l_u(2.0e-3) / (1 + KAPPA * 0.15**2), 0.15)) == pytest.approx(2.0e-3, abs=0.5e-6)
    with pytest.raises(CalibrationError, match="finite points"):
        fit_surface(lh[:50], i[:50], x[:50])
    with pytest.raises(CalibrationError, match="same length"):
        fit_surface(lh, i[:-1], x)


# ----------------------------------------------------------------------------- fit_alpha
def test_fit_alpha_needs_points_in_range_and_with_current():
    lh, i, x = sweep(np.linspace(1.3e-3, 2.9e-3, 6), kappa=0.0)
    with pytest.raises(CalibrationError, match="at least 3 points"):
        fit_alpha(i[:2], x[:2], PAPER, K, X0, fit_x0=True)
    with pytest.raises(CalibrationError, match="same length"):
        fit_alpha(i, x[:-1], PAPER, K, X0)
    # x beyond the quadratic's range has no dL/dx: those points are dropped, not clipped
    fit = fit_alpha(np.append(i, 0.1), np.append(x, 6e-3), PAPER, K, X0)
    assert fit.n_points == 6 and fit.alpha == pytest.approx(ALPHA, rel=1e-9)


# ----------------------------------------------------------------------------- saturation fits
def test_fit_saturation_error_bar_covers_the_truth():
    i = np.linspace(0.05, 0.25, 9)
    exact = fit_saturation(i, 20e-3 / (1 + KAPPA * i * i))
    assert exact.saturation_per_a2 == pytest.approx(KAPPA, rel=1e-6) and exact.saturation_sd_per_a2 < 1e-6
    hits = 0
    for seed in range(20):
        rng = np.random.default_rng(seed)
        noisy = fit_saturation(
            np.append(i, np.nan), np.append(20e-3 / (1 + KAPPA * i * i) + rng.normal(0, 2e-6, i.size), 0.02)
        )
        assert noisy.n_points == i.size  # the NaN point is dropped
        assert noisy.saturation_sd_per_a2 > 0
        hits += abs(noisy.saturation_per_a2 - KAPPA) <= 2 * noisy.saturation_sd_per_a2
    assert hits >= 15  # a 2-sigma interval holds the truth ~95 % of the time (20 trials)


def test_fit_quadratic_saturating_joint_fit_on_an_exact_path():
    lh, i, x = sweep(np.linspace(1.0e-3, 3.0e-3, 15))
    quad, sat = fit_quadratic_saturating(lh, i, x, l_margin_h=10e-6)
    assert sat.source.startswith("sweep path")
    # exact data: the true (a, b, c, kappa) has zero residual, so the fit finds it
    assert sat.saturation_per_a2 == pytest.approx(KAPPA, rel=1e-3)
    assert (quad.a_m_per_h2, quad.b_m_per_h, quad.c_m) == pytest.approx((A, B, C), rel=1e-3)
    lu = lh * (1 + sat.saturation_per_a2 * i * i)
    assert quad.l_min_h == pytest.approx(lu.min() - 10e-6) and quad.l_max_h == pytest.approx(lu.max() + 10e-6)
    with pytest.raises(CalibrationError, match=">= 5 points"):
        fit_quadratic_saturating(lh[:4], i[:4], x[:4])


def test_saturation_table_rows_and_refusals():
    q = QuadraticCalibration(A, B, C, 0.0110, 0.0190)
    flat = saturation_table(q, 0.0, 0.2, n_current=3, n_inductance=9)
    # kappa = 0: every row is the quadratic itself on the same columns
    np.testing.assert_allclose(flat.position_m_table, np.tile(q.position_m(flat.inductance_h), (3, 1)))
    t = saturation_table(q, 4.0, 0.2, n_current=5, n_inductance=17)
    lo_q, hi_q = q.position_range_m()
    for ia in t.current_a:  # every row covers the quadratic's position range
        lo, hi = t.position_range_m(float(ia))
        assert lo <= lo_q + 1e-12 and hi >= hi_q - 1e-12
    with pytest.raises(CalibrationError, match="saturation_per_a2"):
        saturation_table(q, -0.1, 0.2)
    with pytest.raises(CalibrationError, match="current_max_a"):
        saturation_table(q, 1.0, 0.0)


# ----------------------------------------------------------------------------- the sweep's pieces
def test_position_residual_extrapolates_only_the_quadratic():
    table = TableCalibration([0.011, 0.019], [0.0, 0.2], [[4e-3, 1e-3], [4.5e-3, 1.5e-3]])
    lh = np.array([0.015, 0.021])  # inside, and beyond both models' inductance range
    x = PAPER.position_m(lh, extrapolate=True) + 1e-6
    np.testing.assert_allclose(position_residual_m(PAPER, lh, None, x), [1e-6, 1e-6], rtol=1e-6)
    r_t = position_residual_m(table, lh, np.zeros(2), np.array([2.5e-3, 0.0]))
    # table at 15 mH, 0 A: halfway from 4 mm to 1 mm = 2.5 mm; beyond the grid: NaN
    assert r_t[0] == pytest.approx(0.0, abs=1e-15) and np.isnan(r_t[1])


def test_inductance_margin_is_n_sd_medians():
    assert inductance_margin_h([1e-6, 3e-6, 2e-6], 4.0) == pytest.approx(8e-6)  # 4 x median 2 uH
    assert inductance_margin_h([1e-6, np.nan, 2e-6], 4.0) == 0.0  # a point without an sd: no margin
    assert inductance_margin_h([np.nan], 4.0) == 0.0


def test_sweep_noise_from_the_quadratics_slope():
    # At L = 15 mH: dx/dL = 2 (33.5)(0.015) - 1.56 = -0.555 m/H; sd_L = 10 uH -> sd_w = 5.55 um.
    # n_e = 100, sd_x = 0.4 um, n_r = 4: se = sqrt(0.555**2 + 0.2**2) um = 0.58994 um.
    noise, window = sweep_noise_m(PAPER, [0.015], [10e-6], [100], [0.4e-6], [4])
    assert window == pytest.approx(5.55e-6, rel=1e-9)
    assert noise == pytest.approx(math.sqrt(0.555**2 + 0.2**2) * 1e-6, rel=1e-9)
    # far below the floor: the floor; n = 0 counts as one sample
    assert sweep_noise_m(PAPER, [0.015], [1e-9], [0], [1e-9], [0])[0] == 0.5e-6


def test_sweep_saturation_from_the_end_stop():
    lh, i, x = sweep(np.linspace(1.3e-3, 3.0e-3, 11))
    i_stop = np.array([0.15, 0.16])
    l_stop = l_u(0.0) / (1 + KAPPA * i_stop**2)  # mover held at x = 0 while the current changes
    at_stop = np.r_[np.zeros(11, bool), True, True]
    st = fit_sweep_saturation(
        np.r_[lh, l_stop], np.r_[i, i_stop], np.r_[x, 0.0, 0.0], at_stop, l_margin_h=10e-6, min_current_span_a=5e-3
    )
    assert st.note == "" and st.saturation.source.startswith("end stop")
    assert st.saturation.saturation_per_a2 == pytest.approx(KAPPA, rel=1e-6)
    assert st.rms_m < 0.2e-6  # the model is exact; what is left is the table's bilinear error
    assert st.table.current_a[-1] == pytest.approx(1.05 * 0.16)  # 5 % beyond the top current
    # the table spans the free points' positions (1.3-3.0 mm), not the stop at 0 mm
    assert np.isfinite(st.residual_m[:11]).all() and np.isnan(st.residual_m[11:]).all()


def test_sweep_saturation_joint_negative_and_failed():
    lh, i, x = sweep(np.linspace(1.3e-3, 3.0e-3, 12))
    st = fit_sweep_saturation(lh, i, x, np.zeros(12, bool), l_margin_h=10e-6, min_current_span_a=5e-3)
    assert st.saturation.source.startswith("sweep path") and st.table is not None
    assert st.saturation.saturation_per_a2 == pytest.approx(KAPPA, rel=1e-3)
    # a coil that *gains* inductance with current is unphysical: kappa is set to 0, and said so
    lh_n, i_n, x_n = sweep(np.linspace(1.3e-3, 3.0e-3, 12), kappa=-1.0)
    neg = fit_sweep_saturation(lh_n, i_n, x_n, np.zeros(12, bool), l_margin_h=10e-6, min_current_span_a=5e-3)
    assert neg.saturation.saturation_per_a2 < 0 and "table built with kappa = 0" in neg.note
    assert neg.table is not None and neg.quadratic.l_max_h == pytest.approx(lh_n.max() + 10e-6)
    # too few free points for the joint fit: no table, and the reason, instead of an exception
    bad = fit_sweep_saturation(lh[:4], i[:4], x[:4], np.zeros(4, bool), l_margin_h=0.0, min_current_span_a=5e-3)
    assert bad.table is None and bad.saturation is None and math.isnan(bad.rms_m)
    assert bad.note.startswith("no table:") and ">= 5 points" in bad.note


def test_static_balance_residual():
    lh, i, x = sweep(np.linspace(1.3e-3, 3.0e-3, 6), kappa=0.0)
    np.testing.assert_allclose(static_balance_residual_n(PAPER, i, x, ALPHA, X0, K), 0.0, atol=1e-12)
    # x0 off by 0.1 mm: every point is off by k dx0 = 50 N/m x 1e-4 m = 5 mN
    cal = Calibration(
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
    np.testing.assert_allclose(static_balance_residual_n(cal, i, x, ALPHA, X0 + 1e-4, K), 5e-3, rtol=1e-9)
    assert np.isnan(static_balance_residual_n(PAPER, [0.1], [6e-3], ALPHA, X0, K)).all()  # no dL/dx there


def test_dc_resistance_at_the_first_level_with_current():
    i = np.array([0.0, 0.005, 0.02, 0.04, 0.06])
    v = np.array([0.0, 0.1, np.nan, 0.84, 1.2])  # the 20 mA level lost its voltage
    valid = np.array([True, True, True, False, True])  # and the 40 mA level its estimates
    assert dc_resistance_ohm(i, v, valid, min_current_a=0.01) == (pytest.approx(20.0), 4)  # 1.2 V / 60 mA
    assert dc_resistance_ohm(-i, -v, np.ones(5, bool), min_current_a=0.01) == (pytest.approx(21.0), 3)
    assert dc_resistance_ohm(i, v, valid, min_current_a=0.1) is None
