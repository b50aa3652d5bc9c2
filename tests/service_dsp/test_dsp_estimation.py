"""estimation: inductance methods (a) Eq. 18 and (b) impedance on analytic R-L circuits.

The circuit: a series R-L with DC resistance R_dc and, at the carrier, AC resistance
R_ac = R_dc + R_eddy. With i = I_dc + Re(I e^{jwt}) the steady-state voltage is
v = R_dc I_dc + Re((R_ac + j w L) I e^{jwt}). Everything expected below follows from it.
"""

from __future__ import annotations

import numpy as np
import pytest

from solenoid_service.estimate.dsp import demodulate
from solenoid_service.estimate.inductance import (
    estimate_inductance,
    inductance_eq18,
    inductance_impedance,
    resistance_dc,
    temperature_from_resistance,
)

FS, FC = 20_000.0, 1_000.0
OMEGA = 2 * np.pi * FC
I_PH = 0.03 * np.exp(0.4j)


def rl_signals(l_h, r_dc, r_ac, i_dc, n=800, di_dt=0.0):
    """Samples of the series R-L above (optionally with a DC current ramp di_dt, A/s)."""
    k = np.arange(n)
    t = k / FS
    e = np.exp(2j * np.pi * (k % 20) / 20)
    i_dc_t = i_dc + di_dt * t
    i = i_dc_t + np.real(I_PH * e)
    # DC: v = R i_dc(t) + L di_dc/dt (the ramp's inductive drop)
    v = r_dc * i_dc_t + l_h * di_dt + np.real((r_ac + 1j * OMEGA * l_h) * I_PH * e)
    return v, i


@pytest.mark.parametrize("l_h", [0.010, 0.015, 0.020])
def test_impedance_method_exact(l_h):
    v, i = rl_signals(l_h, r_dc=20.0, r_ac=23.5, i_dc=0.2)
    est = estimate_inductance(demodulate(v, i, FS, FC))
    np.testing.assert_allclose(est.inductance_h, l_h, rtol=1e-9)
    np.testing.assert_allclose(est.resistance_ac_ohm, 23.5, rtol=1e-9)  # includes eddy loss
    np.testing.assert_allclose(est.resistance_dc_ohm, 20.0, rtol=1e-9)  # copper only
    np.testing.assert_allclose(est.resistance_ohm, 20.0, rtol=1e-9)
    assert est.valid.all() and not est.idc_too_small.any() and not est.resistance_carried.any()


def test_eq18_exact_when_ac_and_dc_resistance_agree():
    v, i = rl_signals(0.015, r_dc=20.0, r_ac=20.0, i_dc=0.2)
    est = estimate_inductance(demodulate(v, i, FS, FC), method="eq18")
    np.testing.assert_allclose(est.inductance_h, 0.015, rtol=1e-9)
    np.testing.assert_allclose(est.resistance_ohm, 20.0, rtol=1e-9)
    assert np.isnan(est.resistance_ac_ohm).all()


def test_eq18_bias_from_eddy_resistance():
    l_h, r_dc, r_ac = 0.015, 20.0, 23.0
    v, i = rl_signals(l_h, r_dc, r_ac, i_dc=0.2)
    d = demodulate(v, i, FS, FC)
    l_a = estimate_inductance(d, method="eq18").inductance_h
    l_b = estimate_inductance(d, method="impedance").inductance_h
    # |Z|^2 = R_ac^2 + (wL)^2, Eq. 18 subtracts R_dc^2:
    # L_a = L sqrt(1 + (R_ac^2 - R_dc^2) / (wL)^2); wL = 2 pi 1000 0.015 = 94.25 ohm,
    # (529 - 400) / 8883 = 0.01452 -> L_a / L = 1.007235.
    wl = OMEGA * l_h
    exact = l_h * np.sqrt(1 + (r_ac**2 - r_dc**2) / wl**2)
    np.testing.assert_allclose(l_a, exact, rtol=1e-9)
    assert l_a[0] / l_h - 1 == pytest.approx((r_ac**2 - r_dc**2) / (2 * wl**2), rel=0.01)  # first order
    assert l_a[0] / l_h - 1 > 0.007
    np.testing.assert_allclose(l_b, l_h, rtol=1e-9)  # (b) is unaffected


def test_method_b_works_at_zero_dc_current_where_a_is_flagged():
    v, i = rl_signals(0.012, r_dc=20.0, r_ac=21.0, i_dc=0.0)
    d = demodulate(v, i, FS, FC)
    b = estimate_inductance(d, r_dc_initial_ohm=19.5)
    a = estimate_inductance(d, method="eq18")
    np.testing.assert_allclose(b.inductance_h, 0.012, rtol=1e-9)
    assert b.valid.all() and b.idc_too_small.all()
    np.testing.assert_allclose(b.resistance_ohm, 19.5)  # carried from the initial value
    assert b.resistance_carried.all() and np.isnan(b.resistance_dc_ohm).all()
    assert np.isnan(a.inductance_h).all() and not a.valid.any() and a.idc_too_small.all()


@pytest.mark.parametrize("r", [5.0, 20.0, 40.0])
def test_method_b_independent_of_resistance(r):
    v, i = rl_signals(0.017, r_dc=r, r_ac=r + 3.0, i_dc=0.1)
    est = estimate_inductance(demodulate(v, i, FS, FC))
    np.testing.assert_allclose(est.inductance_h, 0.017, rtol=1e-9)


def test_resistance_carried_forward_between_good_windows():
    v1, i1 = rl_signals(0.015, 21.0, 23.0, i_dc=0.2, n=200)
    v0, i0 = rl_signals(0.015, 21.0, 23.0, i_dc=0.0, n=200)
    v = np.concatenate([v1, v0, v1])
    i = np.concatenate([i1, i0, i1])
    est = estimate_inductance(demodulate(v, i, FS, FC, hop=40, n_cycles=2))  # windows never straddle
    np.testing.assert_allclose(est.resistance_ohm, 21.0, rtol=1e-9)
    # windows 0-4 at 0.2 A, 5-9 at 0 A (carried), 10-14 at 0.2 A
    assert est.resistance_carried.tolist() == [False] * 5 + [True] * 5 + [False] * 5
    assert est.last_resistance_ohm == pytest.approx(21.0, rel=1e-9)


def test_dc_ramp_resistance_with_and_without_inductive_correction():
    l_h, r = 0.015, 20.0
    v, i = rl_signals(l_h, r, r, i_dc=0.1, di_dt=20.0)  # 20 A/s ramp: L di/dt = 0.3 V
    d = demodulate(v, i, FS, FC)
    corrected = estimate_inductance(d)
    raw = estimate_inductance(d, ramp_correction=False)
    np.testing.assert_allclose(corrected.resistance_dc_ohm, r, rtol=1e-9)
    np.testing.assert_allclose(corrected.inductance_h, l_h, rtol=1e-9)  # the ramp does not leak either
    # Without the correction V_dc/I_dc = R + L (dI/dt) / I_dc(t_centre).
    np.testing.assert_allclose(raw.resistance_dc_ohm, r + l_h * 20.0 / d.i_dc_a, rtol=1e-9)


def test_inductance_eq18_masks():
    # radicand < 0: |Z| = 10 ohm but V_dc / I_dc = 20 ohm
    lh, ok = inductance_eq18([1.0, 1.0, 1.0], [0.1, 0.1, 0.0], [4.0, 4.0, 4.0], [0.2, 0.001, 0.2], OMEGA)
    assert np.isnan(lh).all() and not ok.any()
    lh, ok = inductance_eq18(3.0, 0.03, 4.0, 0.2, OMEGA)  # |Z| = 100, R = 20 -> L = sqrt(9600) / w
    assert ok and lh == pytest.approx(np.sqrt(100**2 - 20**2) / OMEGA, rel=1e-12)


def test_inductance_impedance_and_resistance_dc_direct():
    z = 20.0 + 1j * OMEGA * 0.01
    lh, r_ac = inductance_impedance(z * I_PH, I_PH, OMEGA)
    assert lh == pytest.approx(0.01, rel=1e-12) and r_ac == pytest.approx(20.0, rel=1e-12)
    lh, _ = inductance_impedance(1.0, 0.0, OMEGA)
    assert np.isnan(lh)
    r, ok = resistance_dc([4.0, 4.0, 4.0], [0.2, -0.2, 0.005])
    assert r[:2].tolist() == pytest.approx([20.0, -20.0]) and np.isnan(r[2]) and ok.tolist() == [True, True, False]
    with pytest.raises(ValueError, match="omega_rad_s"):
        inductance_impedance(1.0, 1.0, 0.0)
    with pytest.raises(ValueError, match="method"):
        estimate_inductance(demodulate(*rl_signals(0.01, 20, 20, 0.1), FS, FC), method="magic")


def test_temperature_from_resistance():
    # R = R_ref (1 + alpha (T - T_ref)): 20 ohm at 25 C, alpha 0.00393 -> at 75 C, 23.93 ohm.
    r = 20.0 * (1 + 0.00393 * 50.0)
    assert temperature_from_resistance(r, 20.0, 25.0) == pytest.approx(75.0, rel=1e-12)
    np.testing.assert_allclose(
        temperature_from_resistance([20.0, 18.0], 20.0, 25.0, alpha_per_k=0.004), [25.0, 25.0 + (0.9 - 1) / 0.004]
    )
    with pytest.raises(ValueError, match="r_ref_ohm"):
        temperature_from_resistance(20.0, 0.0, 25.0)


def test_noise_level_of_inductance_matches_design_numbers():
    # The hardware's per-sample noise: 0.4 LSB of 24/4096 V and of 1/4096 A. With the
    # default two-cycle window (W = 40) the relative phasor noise is about
    # sigma sqrt(2/W) / amplitude: 2.34e-3 * 0.224 / 3 = 1.7e-4 (v) and
    # 9.8e-5 * 0.224 / 0.03 = 7.3e-4 (i); L = Im(V/I)/w inherits roughly the current's,
    # times |Z|/(wL) ~ 1.02 -> ~8e-4 relative. Check within a factor 1.5.
    rng = np.random.default_rng(5)
    l_h = 0.015
    v, i = rl_signals(l_h, 20.0, 22.0, i_dc=0.2, n=40 * 2000)
    v = v + 0.4 * 24 / 4096 * rng.standard_normal(v.size)
    i = i + 0.4 / 4096 * rng.standard_normal(i.size)
    est = estimate_inductance(demodulate(v, i, FS, FC, hop=40))
    rel = np.std(est.inductance_h) / l_h
    assert 8e-4 / 1.5 < rel < 8e-4 * 1.5
