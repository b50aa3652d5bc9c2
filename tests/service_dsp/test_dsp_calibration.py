"""calibration: position models, force law, TOML files and fitting helpers.

The quadratic uses the paper's Table 1 in SI units: x[mm] = 0.0335 L[mH]^2 - 1.56 L[mH] + 17.8
becomes x[m] = 33.5 L^2 - 1.56 L + 0.0178 (0.0335 mm/mH^2 = 0.0335e-3 m / 1e-6 H^2 = 33.5 m/H^2;
mm/mH = m/H). The saturating table is generated from the same parabola with
L(x, I) = L_q(x) / (1 + (I / I_sat)^2).
"""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from solenoid_protocol.codec import InfoCalibration
from solenoid_service.errors import CalibrationError, ServiceError
from solenoid_service.estimate.calfile import dumps_calibration, load_calibration, loads_calibration, save_calibration
from solenoid_service.estimate.fit import fit_alpha, fit_quadratic, fit_table
from solenoid_service.estimate.models import Calibration, QuadraticCalibration, TableCalibration

A, B, C = 33.5, -1.56, 0.0178
L_MIN, L_MAX = 0.0107, 0.0199
I_SAT = 0.5


def paper_quadratic() -> QuadraticCalibration:
    return QuadraticCalibration(A, B, C, L_MIN, L_MAX)


def paper_calibration(position=None) -> Calibration:
    return Calibration(
        position or paper_quadratic(),
        alpha=4.55,
        spring_k_n_per_m=50.0,
        mass_kg=0.0048,
        x0_m=0.004,
        r_nominal_ohm=20.0,
        r_reference_c=25.0,
        stroke_min_m=0.0,
        stroke_max_m=0.005,
        cal_frequency_hz=1000.0,
        description="paper Table 1",
    )


def l_q(x):
    """Inverse of the parabola on its falling branch: L = (-b - sqrt(b^2 - 4a(c - x))) / (2a)."""
    return (-B - np.sqrt(B * B - 4 * A * (C - x))) / (2 * A)


def x_true(lh, i):
    """Saturating coil: L = L_q(x) / (1 + u), u = (I/I_sat)^2, so x = q(L (1 + u))."""
    lq = lh * (1 + (i / I_SAT) ** 2)
    return A * lq * lq + B * lq + C


def dldx_true(x, i):
    """dL/dx = (dL_q/dx) / (1 + u), dL_q/dx = 1 / (2 a L_q + b)."""
    return 1.0 / ((2 * A * l_q(x) + B) * (1 + (i / I_SAT) ** 2))


# ----------------------------------------------------------------------------- quadratic
def test_quadratic_paper_values():
    q = paper_quadratic()
    # L = 15 mH: 0.0335 * 225 - 1.56 * 15 + 17.8 = 1.9375 mm
    assert q.position_m(0.015) == pytest.approx(1.9375e-3, rel=1e-12)
    # Eq. 21 at x = 2 mm: -1/sqrt(1.56^2 - 4 * 0.0335 * 15.8) = -1/sqrt(0.3164) = -1.77780 mH/mm (= H/m)
    assert q.dl_dx_h_per_m(0.002) == pytest.approx(-1 / math.sqrt(0.3164), rel=1e-9)
    # consistent with 1 / (2 a L + b) at L(x) and with the inverse
    lh = q.inductance_h_at(0.002)
    assert q.position_m(lh) == pytest.approx(0.002, rel=1e-12)
    assert q.dl_dx_at_inductance_h_per_m(lh) == pytest.approx(q.dl_dx_h_per_m(0.002), rel=1e-12)
    h = 1e-7  # numerical derivative of L(x)
    num = (q.inductance_h_at(0.002 + h) - q.inductance_h_at(0.002 - h)) / (2 * h)
    assert num == pytest.approx(q.dl_dx_h_per_m(0.002), rel=1e-6)
    lo, hi = q.position_range_m()
    assert lo == pytest.approx(q.position_m(L_MAX)) and hi == pytest.approx(q.position_m(L_MIN))


def test_quadratic_out_of_range_is_flagged_not_clipped():
    q = paper_quadratic()
    lh = np.array([0.009, L_MIN, 0.015, L_MAX, 0.021, np.nan])
    x = q.position_m(lh)
    assert q.in_range(lh).tolist() == [False, True, True, True, False, False]
    assert np.isnan(x[[0, 4, 5]]).all() and np.isfinite(x[1:4]).all()
    ev = q.evaluate(lh)
    assert ev.in_range.tolist() == q.in_range(lh).tolist() and np.isnan(ev.dl_dx_h_per_m[[0, 4]]).all()
    # extrapolation only on request
    assert q.position_m(0.021, extrapolate=True) == pytest.approx(A * 0.021**2 + B * 0.021 + C)
    assert np.isnan(q.dl_dx_h_per_m([-0.001, 0.006])).all()


def test_quadratic_rejects_non_monotonic_range():
    # vertex at L = 1.56 / 67 = 23.3 mH: a range across it is not invertible
    with pytest.raises(CalibrationError, match="not monotonic") as info:
        QuadraticCalibration(A, B, C, 0.020, 0.026)
    assert isinstance(info.value, ValueError) and isinstance(info.value, ServiceError)
    with pytest.raises(CalibrationError, match="l_min_h"):
        QuadraticCalibration(A, B, C, 0.02, 0.01)
    with pytest.raises(CalibrationError, match="finite"):
        QuadraticCalibration(A, B, float("nan"), 0.01, 0.02)
    # a linear model is fine: dL/dx = 1/b
    lin = QuadraticCalibration(0.0, -0.5, 0.01, 0.001, 0.019)
    assert lin.dl_dx_h_per_m(0.005) == pytest.approx(-2.0) and lin.inductance_h_at(0.005) == pytest.approx(0.01)


# ----------------------------------------------------------------------------- force law
def test_force_law():
    cal = paper_calibration()
    # F_mag = (alpha/2) |dL/dx| I^2 at x = 2 mm, I = 0.2 A: 2.275 * 1.77780 * 0.04 = 0.161779 N
    assert cal.force_mag_n(0.002, 0.2) == pytest.approx(2.275 / math.sqrt(0.3164) * 0.04, rel=1e-9)
    assert cal.force_spring_n(0.003) == pytest.approx(50.0 * 0.001)
    f, g = cal.force_mag_and_stiffness(0.002, 0.2)
    assert f == pytest.approx(cal.force_mag_n(0.002, 0.2), rel=1e-12)
    # dF/dx = -alpha a I^2 D^-1.5 = -4.55 * 33.5 * 0.04 / 0.3164^1.5 (D in SI: 0.3164e-6) ...
    d = B * B - 4 * A * (C - 0.002)
    assert g == pytest.approx(-4.55 * A * 0.04 / d**1.5, rel=1e-9)
    assert g == pytest.approx(cal.magnetic_stiffness_n_per_m(0.002, 0.2), rel=1e-6)
    # beyond the calibrated range the law is held at the edge (a model extrapolation)
    hi = cal.position.position_range_m()[1]
    assert cal.force_mag_n(hi + 0.001, 0.2) == pytest.approx(cal.force_mag_n(hi, 0.2))
    assert cal.force_mag_and_stiffness(hi + 0.001, 0.2)[1] == 0.0
    assert cal.temperature_c(20.0 * (1 + 0.00393 * 10)) == pytest.approx(35.0)


def test_calibration_validation_names_the_field():
    with pytest.raises(CalibrationError, match="spring_k_n_per_m"):
        Calibration(paper_quadratic(), 4.55, -1.0, 0.0048, 0.004, 20.0, 25.0, 0.0, 0.005, 1000.0)
    with pytest.raises(CalibrationError, match="stroke_min_m"):
        Calibration(paper_quadratic(), 4.55, 50.0, 0.0048, 0.004, 20.0, 25.0, 0.005, 0.0, 1000.0)


def _info(**over) -> InfoCalibration:
    base = dict(
        cal_model=1,
        cal_a_m_per_h2=A,
        cal_b_m_per_h=B,
        cal_c_m=C,
        alpha=4.55,
        spring_k_n_per_m=50.0,
        mass_kg=0.0048,
        x0_m=0.004,
        r_nominal_ohm=20.0,
        r_reference_c=25.0,
        stroke_min_m=0.0,
        stroke_max_m=0.005,
        l_min_h=L_MIN,
        l_max_h=L_MAX,
        cal_frequency_hz=1000.0,
    )
    base.update(over)
    return InfoCalibration(**base)


def test_from_info():
    cal = Calibration.from_info(_info())
    assert cal.position == paper_quadratic()
    assert (cal.alpha, cal.spring_k_n_per_m, cal.mass_kg, cal.x0_m) == (4.55, 50.0, 0.0048, 0.004)
    assert cal.cal_frequency_hz == 1000.0 and cal.r_reference_c == 25.0
    with pytest.raises(CalibrationError, match="cal_model"):
        Calibration.from_info(_info(cal_model=2))
    with pytest.raises(CalibrationError, match="InfoCalibration.l_min_h"):
        Calibration.from_info(_info(l_min_h=0.03))
    with pytest.raises(CalibrationError, match="InfoCalibration.alpha"):
        Calibration.from_info(_info(alpha=0.0))


# ----------------------------------------------------------------------------- table
TABLE_CURRENTS_A = tuple(np.linspace(0.0, 0.3, 13))


def saturating_table(n_l=41, currents=TABLE_CURRENTS_A) -> TableCalibration:
    lg = np.linspace(0.007, 0.020, n_l)
    ig = np.array(currents)
    pos = x_true(lg[None, :], ig[:, None])
    # Cells outside the physical stroke (0..5 mm), or past the parabola's vertex
    # (L (1 + u) > -b / 2a = 23.3 mH, the other branch), are not calibrated.
    lq = lg[None, :] * (1 + (ig[:, None] / I_SAT) ** 2)
    pos = np.where((pos >= 0) & (pos <= 0.005) & (lq < -B / (2 * A)), pos, np.nan)
    return TableCalibration(lg, ig, pos)


def test_table_interpolation_and_derivative():
    t = saturating_table()
    # exact on grid nodes
    assert t.position_m(t.inductance_h[20], 0.1) == pytest.approx(t.position_m_table[4, 20], rel=1e-12)
    # Between nodes, linear interpolation errs by <= (1/8) |d2x/ds2| ds^2 along each axis s.
    # Along L: d2x/dL2 = 2a(1+u)^2 <= 67 * 1.36^2 = 124 m/H^2, dL = 0.325 mH -> 1.6 um.
    # Along I: d2x/dI2 ~ (dx/dL_q) L 2/I_sat^2 ~ 0.5 * 0.015 * 8 = 0.06 m/A^2, dI = 25 mA
    # -> 4.7 um. (With a 0.1 A current grid that term alone would be 75 um: the current
    # grid of a saturating coil must be fine.) Allow 10 um in total.
    rng = np.random.default_rng(1)
    i = rng.uniform(0.0, 0.3, 200)
    x = rng.uniform(0.0005, 0.0045, 200)
    lh = l_q(x) / (1 + (i / I_SAT) ** 2)
    got = t.position_m(lh, i)
    ok = np.isfinite(got)
    assert ok.mean() > 0.9
    assert np.max(np.abs(got[ok] - x[ok])) < 10e-6
    # sign of the current does not matter
    np.testing.assert_allclose(t.position_m(lh, -i), got, equal_nan=True)
    # dL/dx within 2 % of the analytic value
    dl = t.dl_dx_h_per_m(x, i)
    okd = np.isfinite(dl)
    np.testing.assert_allclose(dl[okd], dldx_true(x[okd], i[okd]), rtol=0.02)
    # inverse is exact w.r.t. the table's own interpolation
    lh_back = t.inductance_h_at(got[ok], i[ok])
    np.testing.assert_allclose(t.position_m(lh_back, i[ok]), got[ok], rtol=1e-9)
    ev = t.evaluate(lh, i)
    np.testing.assert_allclose(ev.position_m, got, equal_nan=True)
    assert ev.in_range.tolist() == ok.tolist()


def test_table_out_of_range():
    t = saturating_table()
    assert not t.in_range(0.005, 0.1)  # below the L grid
    assert not t.in_range(0.015, 0.35)  # above the current grid
    assert np.isnan(t.position_m(0.0199, 0.3))  # a NaN cell (beyond the stroke at 0.3 A)
    assert np.isnan(t.dl_dx_h_per_m(0.0049, 0.5))
    lo, hi = t.position_range_m(0.0)
    assert 0.0 <= lo < 0.0005 and 0.0045 < hi <= 0.005


def test_table_validation():
    lg, ig = np.array([0.01, 0.02, 0.03]), np.array([0.0, 0.2])
    good = np.array([[3e-3, 2e-3, 1e-3], [2.5e-3, 1.5e-3, 0.5e-3]])
    TableCalibration(lg, ig, good)
    with pytest.raises(CalibrationError, match="strictly increasing"):
        TableCalibration(lg[::-1], ig, good)
    with pytest.raises(CalibrationError, match="shape"):
        TableCalibration(lg, ig, good[:, :2])
    with pytest.raises(CalibrationError, match="monotonic"):
        TableCalibration(lg, ig, np.array([[3e-3, 2e-3, 1e-3], [0.5e-3, 1.5e-3, 2.5e-3]]))
    with pytest.raises(CalibrationError, match="contiguous"):
        TableCalibration(lg, ig, np.array([[3e-3, np.nan, 1e-3], [2.5e-3, 1.5e-3, 0.5e-3]]))


# ----------------------------------------------------------------------------- TOML
def test_toml_round_trip_quadratic(tmp_path):
    cal = paper_calibration()
    path = tmp_path / "cal.toml"
    save_calibration(cal, path)
    assert load_calibration(path) == cal
    doc = tomllib.loads(path.read_text())
    assert doc["model"] == "quadratic" and doc["quadratic"]["a_m_per_h2"] == 33.5
    assert doc["spring_k_n_per_m"] == 50.0 and doc["x0_m"] == 0.004


def test_toml_damping_is_optional_and_round_trips():
    import dataclasses

    cal = paper_calibration()
    text = dumps_calibration(cal)
    assert "damping" not in text  # a calibration that did not identify it says nothing
    assert loads_calibration(text).damping_n_s_per_m == 0.0
    damped = dataclasses.replace(cal, damping_n_s_per_m=0.049)
    back = loads_calibration(dumps_calibration(damped))
    assert back == damped and back.damping_n_s_per_m == 0.049
    # c / (2 m): the free mover's decay rate zeta omega, 0.049 / 0.0096 = 5.104 1/s
    assert back.damping_rate_per_s == pytest.approx(0.049 / (2 * 0.0048), rel=1e-15)
    with pytest.raises(CalibrationError, match="damping_n_s_per_m"):
        dataclasses.replace(cal, damping_n_s_per_m=-1e-3)


def test_toml_round_trip_table(tmp_path):
    cal = paper_calibration(saturating_table())
    path = tmp_path / "table.toml"
    save_calibration(cal, path)
    back = load_calibration(path)
    assert back == cal  # NaN cells survive as TOML nan
    assert np.isnan(back.position.position_m_table).any()
    doc = tomllib.loads(path.read_text())
    assert len(doc["table"]["position_m"]) == 13 and len(doc["table"]["position_m"][0]) == 41


def test_toml_string_escaping_round_trip():
    cal = paper_calibration()
    cal = Calibration(
        **{**{f: getattr(cal, f) for f in cal.__dataclass_fields__}, "description": 'bench "A" \\ naïve\n\x7f'}
    )
    assert loads_calibration(dumps_calibration(cal)).description == cal.description


@pytest.mark.parametrize(
    "edit,key",
    [
        (lambda t: t.replace("spring_k_n_per_m = 50.0\n", ""), "spring_k_n_per_m"),
        (lambda t: t.replace("mass_kg = 0.0048", 'mass_kg = "light"'), "mass_kg"),
        (lambda t: t.replace("mass_kg = 0.0048", "mass_kg = true"), "mass_kg"),
        (lambda t: t.replace("mass_kg = 0.0048", "mass_g = 4.8"), "mass_g"),
        (lambda t: t.replace("c_m = 0.0178", "c_m = nan"), "c_m"),
        (lambda t: t.replace("l_max_h = 0.0199", "l_max_h = 0.026"), "l_min_h"),
        (lambda t: t.replace('model = "quadratic"', 'model = "spline"'), "model"),
        (lambda t: t.replace('model = "quadratic"', 'model = "table"'), "table"),
        (lambda t: t.replace("version = 1", "version = 2"), "version"),
        (lambda t: t.replace("alpha = 4.55", "alpha = -4.55"), "alpha"),
        (lambda t: t.replace("alpha = 4.55", "alpha = 4.55\ndamping_n_s_per_m = -0.05"), "damping_n_s_per_m"),
        (lambda t: t.replace("alpha = 4.55", 'alpha = 4.55\ndamping_n_s_per_m = "some"'), "damping_n_s_per_m"),
    ],
)
def test_toml_errors_name_the_key(edit, key):
    text = edit(dumps_calibration(paper_calibration()))
    with pytest.raises(CalibrationError, match=key) as info:
        loads_calibration(text, source="cal.toml")
    assert "cal.toml" in str(info.value)


def test_toml_unreadable_and_invalid(tmp_path):
    with pytest.raises(CalibrationError, match="cannot read"):
        load_calibration(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("alpha = = 1\n")
    with pytest.raises(CalibrationError, match="not valid TOML"):
        load_calibration(bad)


def test_toml_bad_table_row(tmp_path):
    text = dumps_calibration(paper_calibration(saturating_table()))
    doc_rows = text.split("position_m = [\n")[1]
    first_row = doc_rows.splitlines()[0]
    text = text.replace(first_row, "    [1.0, 2.0],")
    with pytest.raises(CalibrationError, match="position_m"):
        loads_calibration(text)


# ----------------------------------------------------------------------------- fitting
def test_fit_quadratic_recovers_paper_coefficients():
    lh = np.linspace(0.011, 0.0199, 25)
    x = A * lh**2 + B * lh + C
    q = fit_quadratic(lh, x)
    assert (q.a_m_per_h2, q.b_m_per_h, q.c_m) == pytest.approx((A, B, C), rel=1e-7)
    assert (q.l_min_h, q.l_max_h) == (lh.min(), lh.max())
    # with 5 um position noise on 25 points, positions are reproduced to a few um
    rng = np.random.default_rng(0)
    qn = fit_quadratic(lh, x + 5e-6 * rng.standard_normal(lh.size))
    assert np.max(np.abs(qn.position_m(lh) - x)) < 5e-6


def test_fit_table_recovers_saturating_coil():
    # sweep: positions 0..5 mm at 4 current levels, exact data. x(L, I) = q(L (1 + u)) is
    # of degree 2 in L and 2 in u = I^2/I_sat^2, so degrees (2, 2) represent it exactly.
    xs = np.linspace(0.0, 0.005, 21)
    levels = np.array([0.0, 0.1, 0.2, 0.3])
    xg, ig = np.meshgrid(xs, levels)
    lh = l_q(xg) / (1 + (ig / I_SAT) ** 2)
    t = fit_table(lh.ravel(), ig.ravel(), xg.ravel(), degree_inductance=2, degree_current_sq=2)
    np.testing.assert_array_equal(t.current_a, levels)
    fin = np.isfinite(t.position_m_table)
    assert fin.sum() > 0.5 * fin.size  # the data's hull covers most of the grid
    expected = x_true(t.inductance_h[None, :], t.current_a[:, None])
    np.testing.assert_allclose(t.position_m_table[fin], expected[fin], rtol=1e-9, atol=1e-12)
    # cells far outside the hull are NaN: at 0.3 A the data stop at L_q(0)/1.36 = 14.7 mH
    assert np.isnan(t.position_m(0.0195, 0.3))


def test_fit_alpha_static_balance():
    # Static points: k (x0 - x) = (alpha/2) |dL/dx(x)| I^2  ->  I = sqrt(2 k (x0 - x) / (alpha |dL/dx|))
    q = paper_quadratic()
    x = np.linspace(0.0015, 0.0038, 12)
    i = np.sqrt(2 * 50.0 * (0.004 - x) / (4.55 * np.abs(q.dl_dx_h_per_m(x))))
    fit = fit_alpha(i, x, q, 50.0, 0.004)
    assert fit.alpha == pytest.approx(4.55, rel=1e-9) and fit.residual_rms_n < 1e-12
    fit2 = fit_alpha(i, x, paper_calibration(), 50.0, 0.0041, fit_x0=True)  # wrong start for x0
    assert fit2.alpha == pytest.approx(4.55, rel=1e-6) and fit2.x0_m == pytest.approx(0.004, rel=1e-6)
    with pytest.raises(CalibrationError, match="fit_alpha"):
        fit_alpha([0.0, 0.0], [0.003, 0.003], q, 50.0, 0.004)


# ----------------------------------------------------------------------------- surface
def _surface_points(rng, n_per_level=400, levels=(0.0, 0.05, 0.1, 0.15, 0.2, 0.25), noise_h=0.0):
    """A positioner calibration of the saturating coil: x swept at each held current."""
    x = np.concatenate([rng.uniform(0.0002, 0.0048, n_per_level) for _ in levels])
    i = np.repeat(levels, n_per_level)
    lh = l_q(x) / (1 + (i / I_SAT) ** 2) + rng.normal(0.0, noise_h, x.size)
    return lh, i, x


@pytest.mark.slow
def test_fit_surface_recovers_saturating_coil_over_the_stroke():
    from solenoid_service.estimate.fit import fit_surface

    rng = np.random.default_rng(5)
    lh, i, x = _surface_points(rng, noise_h=2e-6)  # ~1 um of noise per point
    lh[::97] += 5e-4  # transients: a few points 250 um off, rejected by the fit
    fit = fit_surface(lh, i, x)
    assert fit.n_rejected >= lh[::97].size
    m = fit.model
    xg, ig = np.meshgrid(np.linspace(0.0005, 0.0045, 21), np.linspace(0.0, 0.25, 6))
    lg = l_q(xg) / (1 + (ig / I_SAT) ** 2)
    err = m.position_m(lg, ig) - xg
    assert np.sqrt(np.mean(err**2)) < 1.0e-6
    est = m.evaluate(lg, ig)  # the compiled path equals the array methods
    np.testing.assert_allclose(est.position_m, m.position_m(lg, ig), rtol=0, atol=1e-15)
    np.testing.assert_allclose(est.dl_dx_h_per_m, m.dl_dx_h_per_m(est.position_m, ig), rtol=1e-12)
    np.testing.assert_allclose(m.dl_dx_h_per_m(xg, ig), dldx_true(xg, ig), rtol=1e-2)
    # the same points through the paper's quadratic at I = 0 are off by tens of um at 0.25 A
    assert np.nanmax(np.abs(paper_quadratic().position_m(lg[-1], extrapolate=True) - xg[-1])) > 50e-6


def test_surface_is_nan_outside_its_box_and_round_trips_through_toml(tmp_path):
    from solenoid_service.estimate.fit import fit_surface
    from solenoid_service.estimate.models import SurfaceCalibration

    lh, i, x = _surface_points(np.random.default_rng(6))
    m = fit_surface(lh, i, x).model
    assert isinstance(m, SurfaceCalibration)
    est = m.evaluate([l_q(0.0025), l_q(0.0025), l_q(0.0001)], [0.1, 0.4, 0.0])
    assert est.in_range.tolist() == [True, False, False]  # current beyond the box; x beyond it
    assert np.isfinite(est.position_m[0]) and np.isnan(est.position_m[1:]).all()
    cal = paper_calibration(m)
    path = tmp_path / "surface.toml"
    save_calibration(cal, path)
    back = load_calibration(path)
    assert back.position == m and back == cal
    assert tomllib.loads(path.read_text())["model"] == "surface"


def test_surface_refuses_a_pair_that_is_not_mutually_inverse():
    from solenoid_service.estimate.fit import fit_surface
    from solenoid_service.estimate.models import SurfaceCalibration

    lh, i, x = _surface_points(np.random.default_rng(7))
    m = fit_surface(lh, i, x).model
    kw = {k: getattr(m, k) for k in SurfaceCalibration._SCALARS}
    bad = np.array(m.position_coef)
    bad[0, 0] += 100e-6  # the forward polynomial shifted by 100 um
    with pytest.raises(CalibrationError, match="not inverse"):
        SurfaceCalibration(**kw, position_coef=bad, inductance_coef=m.inductance_coef)
    flat = np.zeros_like(m.inductance_coef)
    flat[0, 0] = 0.015
    with pytest.raises(CalibrationError, match="monotonic"):
        SurfaceCalibration(**kw, position_coef=m.position_coef, inductance_coef=flat)
    with pytest.raises(CalibrationError, match="current level"):
        fit_surface(lh[i == 0.1], i[i == 0.1], x[i == 0.1])


@pytest.mark.slow
def test_warm_up_compiles_the_specialisations_live_calls_use():
    """In a fresh interpreter (other tests here have compiled the live types already)."""
    import subprocess
    import sys

    code = """
import numpy as np
from solenoid_service.estimate import _surface_kernel as sk, models as c
from solenoid_service.estimate.fit import fit_surface
sk.warm_up()
before = {f: len(getattr(sk, f).signatures) for f in ("poly2_flat", "surface_evaluate")}
rng = np.random.default_rng(8)
x = np.tile(np.linspace(0.0002, 0.0048, 200), 3)
i = np.repeat([0.0, 0.1, 0.2], 200)
lh = 0.02 - 1.9 * x - 1e-3 * (i / 0.2) ** 2  # a falling L(x) that saturates with I
m = fit_surface(lh, i, x).model
m.evaluate(lh[:3], i[:3]); m.evaluate(float(lh[0]), 0.1); m.position_m(lh[:3], i[:3])
m.dl_dx_h_per_m(0.002, np.array([0.1, 0.2]))
after = {f: len(getattr(sk, f).signatures) for f in before}
assert before == after and all(before.values()), (before, after)
# the Kalman kernel too, with a surface calibration
from solenoid_service.estimate import _kf_kernel as K
from solenoid_service.estimate.observer import KalmanEstimator, update_batch
K.warm_up()
n_kf = len(K.kf_batch.signatures)
cal = c.Calibration(m, alpha=4.55, spring_k_n_per_m=50.0, mass_kg=0.0048, x0_m=0.003, r_nominal_ohm=20.0,
                    r_reference_c=20.0, stroke_min_m=0.0, stroke_max_m=0.005, cal_frequency_hz=1000.0)
t = np.arange(1, 5) * 1e-3
update_batch(KalmanEstimator(cal), t, np.full(4, 0.002), np.full(4, 0.1), np.ones(4, bool), t + 1e-3)
assert len(K.kf_batch.signatures) == n_kf, (n_kf, len(K.kf_batch.signatures))
"""
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
