"""Profile layer: the DS-05A values from the paper, the stored calibration in SI, the true
inductance curve against the paper's quadratic, and strict loading errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from solenoid_sim import ProfileError, SolenoidSimError, load_profile
from solenoid_sim.profile import available_profiles

from .plant_helpers import with_mechanics

X_STROKE = np.linspace(0.0, 5e-3, 501)


def test_paper_values_in_si(profile):
    me, el, cal = profile.mechanics, profile.electrical, profile.stored_calibration
    assert me.mass_kg == 4.80e-3 and me.spring_k_n_per_m == 50.0
    assert el.resistance_ohm == 20.0 and el.resistance_reference_c == 20.0
    assert (me.stroke_min_m, me.stroke_max_m, me.x0_m) == (0.0, 5e-3, 3e-3)
    # Table 1 in SI: a = 0.0335 mm/mH^2 = 0.0335e-3 m / 1e-6 H^2 = 33.5 m/H^2; b = -1.56 mm/mH = -1.56 m/H.
    assert (cal.cal_a_m_per_h2, cal.cal_b_m_per_h, cal.cal_c_m, cal.alpha) == (33.5, -1.56, 0.0178, 4.55)
    assert cal.cal_model == 1 and cal.cal_frequency_hz == 1000.0
    # sqrt(k/m)/2pi = sqrt(50/0.0048)/2pi = 16.24 Hz (paper Sect. 6.1: 16.2 Hz)
    assert me.natural_frequency_hz == pytest.approx(16.24, abs=0.01)


def test_quadratic_lower_branch(profile):
    cal = profile.stored_calibration
    # x = 0: b^2 - 4ac = 2.4336 - 2.3852 = 0.0484, sqrt = 0.22, L = (1.56 - 0.22)/0.067 = 20.0 mH
    assert cal.inductance_h(0.0) == pytest.approx(20.0e-3, rel=1e-12)
    # x = 5 mm: disc = 2.4336 - 0.134*12.8 = 0.7184, L = (1.56 - 0.847585)/0.067 = 10.6331 mH
    assert cal.inductance_h(5e-3) == pytest.approx(10.6331e-3, rel=1e-5)
    np.testing.assert_allclose(cal.position_m(cal.inductance_h(X_STROKE)), X_STROKE, atol=1e-15)
    # Eq. 21 is the derivative of the lower branch
    h = 1e-8
    num = (cal.inductance_h(X_STROKE[1:-1] + h) - cal.inductance_h(X_STROKE[1:-1] - h)) / (2 * h)
    np.testing.assert_allclose(cal.dinductance_dx_h_per_m(X_STROKE[1:-1]), num, rtol=1e-6)


def test_stored_inductance_range_is_the_quadratic_over_the_stroke(profile):
    cal = profile.stored_calibration
    assert cal.l_max_h == pytest.approx(float(cal.inductance_h(cal.stroke_min_m)), rel=1e-6)
    assert cal.l_min_h == pytest.approx(float(cal.inductance_h(cal.stroke_max_m)), rel=1e-6)
    fields = cal.as_info_fields()
    assert set(fields) >= {"cal_a_m_per_h2", "r_nominal_ohm", "l_min_h", "l_max_h", "cal_frequency_hz"}


def test_effective_inductance_follows_the_quadratic_but_not_exactly(profile):
    """L_eff(1 kHz) within 3 % of the paper's quadratic over the stroke, with real residuals (> 0.3 %)."""
    dev = profile.effective_inductance_h(X_STROKE, 1000.0) / profile.stored_calibration.inductance_h(X_STROKE) - 1.0
    assert np.abs(dev).max() <= 0.03
    assert np.abs(dev).max() > 0.003
    # ... and the residual is not a quadratic-in-L artefact a refit would remove: refit and look.
    L = profile.effective_inductance_h(X_STROKE, 1000.0)
    a, b, c = np.polyfit(L, X_STROKE, 2)
    assert np.abs(np.polyval([a, b, c], L) - X_STROKE).max() > 2e-6  # > 2 um left after a best refit


def test_eddy_branch_size_at_1khz(profile):
    """L_eff a few % below DC L and R_eff a few ohm above DC R (analytic branch formula)."""
    x = np.array([0.0, 2.5e-3, 5e-3])
    z = profile.impedance_ohm(x, 1000.0)
    drop = 1.0 - (z.imag / (2 * np.pi * 1000.0)) / profile.inductance_h(x)
    r_add = z.real - profile.electrical.resistance_ohm
    assert np.all((drop > 0.01) & (drop < 0.05))
    assert np.all((r_add > 1.0) & (r_add < 5.0))
    z0 = profile.impedance_ohm(x, 1000.0, eddy=False)
    np.testing.assert_allclose(z0.imag / (2 * np.pi * 1000.0), profile.inductance_h(x), rtol=1e-12)


def test_true_force_reproduces_the_paper_fig5_curve(profile):
    """alpha_true*|dL/dx| within 2 % of the paper's alpha*|dL_quad/dx| over the operating range."""
    x = np.linspace(0.8e-3, 3e-3, 100)
    true = profile.mechanics.alpha * np.abs(profile.dinductance_dx_h_per_m(x))
    cal = profile.stored_calibration
    paper = cal.alpha * np.abs(cal.dinductance_dx_h_per_m(x))
    np.testing.assert_allclose(true, paper, rtol=0.02)


def test_inductance_derivative_is_consistent(profile):
    h = 1e-8
    x = X_STROKE[1:-1]
    num = (profile.inductance_h(x + h) - profile.inductance_h(x - h)) / (2 * h)
    np.testing.assert_allclose(profile.dinductance_dx_h_per_m(x), num, rtol=1e-6)


def test_available_profiles():
    assert "ds05a" in available_profiles()


def _toml_with(tmp_path, old: str, new: str):
    from importlib import resources

    text = (resources.files("solenoid_sim") / "profiles" / "ds05a.toml").read_text()
    assert old in text
    path = tmp_path / "p.toml"
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize(
    "old, new, words",
    [
        ("mass_kg = 4.80e-3 ", "mass_kg = -1.0 ", ["mechanics", "mass_kg", "> 0", "-1.0"]),
        ("restitution = 0.3 ", "restitution = 1.0 ", ["restitution", "< 1", "1.0"]),
        ("mass_kg = 4.80e-3 ", 'mass_kg = "heavy" ', ["mass_kg", "number"]),
        ("adc_bits = 12", "adc_bits = 12.5", ["adc_bits", "integer"]),
        ("supply_v = 12.0 ", "supply_v = 12.0\nsupply_a = 1.0 ", ["unknown", "supply_a", "board"]),
        ("spring_k_n_per_m = 50.0           # paper", "", ["missing", "spring_k_n_per_m"]),
        ("x0_m = 3.0e-3 ", "x0_m = 6.0e-3 ", ["x0_m", "stroke"]),
    ],
)
def test_bad_profiles_name_the_key_bound_and_value(tmp_path, old, new, words):
    with pytest.raises(ProfileError) as err:
        load_profile(_toml_with(tmp_path, old, new))
    for w in words:
        assert w in str(err.value)
    assert isinstance(err.value, SolenoidSimError) and isinstance(err.value, ValueError)


def test_unknown_profile_name_lists_the_available_ones():
    with pytest.raises(ProfileError, match="ds05a"):
        load_profile("no_such_solenoid")


def test_profile_is_frozen(profile):
    with pytest.raises(dataclasses.FrozenInstanceError):
        profile.mechanics.mass_kg = 1.0
    assert with_mechanics(profile, mass_kg=1e-3).mechanics.mass_kg == 1e-3
