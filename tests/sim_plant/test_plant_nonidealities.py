"""Each non-ideality switch changes what it should, and only that."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from solenoid_sim import ExternalInput, Hardware, Nonidealities
from solenoid_sim.plant import measure_impedance

from .plant_helpers import run

W1K = 2 * np.pi * 1000.0
X_POINTS = [0.0, 2.5e-3, 5e-3]
OFF = Nonidealities.all_off()


def _held_at(x_m: float):
    """ext_fn clamping the gap at x_m (prescribed motion)."""
    return lambda t: ExternalInput(np.zeros(t.shape[0]), x_prescribed_m=np.full(t.shape[0], x_m))


@pytest.mark.parametrize("x_m", X_POINTS)
def test_eddy_off_lcr_reads_the_dc_inductance(profile, x_m):
    z = measure_impedance(profile, x_m, nonideal=OFF)
    assert z.imag / W1K == pytest.approx(float(profile.inductance_h(x_m)), rel=1e-6)
    assert z.real == pytest.approx(profile.electrical.resistance_ohm, rel=1e-6)


@pytest.mark.parametrize("x_m", X_POINTS)
def test_eddy_on_lcr_reads_the_branch_impedance(profile, x_m):
    z = measure_impedance(profile, x_m, nonideal=OFF.replace(eddy_currents=True))
    za = complex(profile.impedance_ohm(x_m, 1000.0))
    assert z.imag / W1K == pytest.approx(za.imag / W1K, rel=1e-6)
    assert z.real == pytest.approx(za.real, rel=1e-6)
    assert z.imag / W1K < 0.99 * float(profile.inductance_h(x_m))  # L_eff a few % below DC L
    assert z.real > profile.electrical.resistance_ohm + 1.0  # R_eff a few ohm above DC R


def test_lcr_with_all_nonidealities_is_near_the_analytic_small_signal_value(profile):
    """The full board (DAC staircase, filter, ADC noise irrelevant: truth is read) at 3 V: the
    residual is the tiny saturation of the 24 mA test current (~1e-4)."""
    z = measure_impedance(profile, 1e-3)
    za = complex(profile.impedance_ohm(1e-3, 1000.0))
    assert z.imag / W1K == pytest.approx(za.imag / W1K, rel=5e-4)
    assert z.real == pytest.approx(za.real, rel=5e-4)


def _incremental_l(profile, ni, current_a, x_m=2.5e-3):
    hw = Hardware(profile, ni, x_init_m=x_m)
    tr = run(hw, np.full(int(round(0.02 / hw.dac_period_s)), current_a * 20.0), _held_at(x_m))
    return tr["inductance_h"][-1], tr["current_a"][-1]


def test_saturation_off_incremental_inductance_is_independent_of_current(profile):
    l1, _ = _incremental_l(profile, OFF, 0.05)
    l2, _ = _incremental_l(profile, OFF, 0.3)
    assert l1 == l2 == pytest.approx(float(profile.inductance_h(2.5e-3)), rel=1e-12)


def test_saturation_on_incremental_inductance_falls_with_current(profile):
    ni = OFF.replace(saturation=True)
    l_small, _ = _incremental_l(profile, ni, 0.001)
    l_02, i = _incremental_l(profile, ni, 0.2)
    assert i == pytest.approx(0.2, rel=1e-6)
    assert l_small == pytest.approx(float(profile.inductance_h(2.5e-3)), rel=1e-6)
    drop = 1.0 - l_02 / float(profile.inductance_h(2.5e-3))
    # cubic curve: L_inc = L / (1 + 3 (lam/I_s)^2), lam ~ 0.198 A at 0.2 A -> 2.9 % ("a few %")
    assert 0.02 < drop < 0.04
    lam = 0.2
    for _ in range(50):
        lam = 0.2 / (1 + (lam / 2.0) ** 2)
    assert drop == pytest.approx(1 - 1 / (1 + 3 * (lam / 2.0) ** 2), rel=1e-6)


@pytest.mark.slow
def test_self_heating_follows_the_thermal_rc(profile):
    """4 V DC on the coil for 8 s: T(t) solves C dT/dt = V^2/R(T) - (T - T_amb)/R_th, R rises with it."""
    ni = OFF.replace(self_heating=True)
    hw = Hardware(profile, ni)
    v = 4.0
    tr = run(hw, np.full(int(round(8.0 / hw.dac_period_s)), v), _held_at(3e-3), block_dac=5000)
    el, th = profile.electrical, profile.thermal

    def rhs(t, y):
        return [
            (v * v / el.resistance_at(y[0]) - (y[0] - th.ambient_c) / th.thermal_resistance_k_per_w)
            / th.thermal_capacitance_j_per_k
        ]

    t_check = np.array([2.0, 4.0, 7.99])
    ref = solve_ivp(rhs, (0, 8.0), [th.ambient_c], t_eval=t_check, rtol=1e-10, atol=1e-10).y[0]
    k = np.round(t_check * hw.adc_rate_hz).astype(int)
    # the electrical transient (1 ms) is all that differs from the lumped V^2/R(T)
    np.testing.assert_allclose(tr["temperature_c"][k], ref, atol=2e-3)
    assert tr["temperature_c"][-1] > th.ambient_c + 5.0  # 0.8 W into 40 K/W, 8 s of a 30 s RC
    np.testing.assert_allclose(tr["resistance_ohm"], [el.resistance_at(t) for t in tr["temperature_c"]], rtol=1e-12)
    # i = V/R(T) but for the L/R lag of the current behind the rising R: dR/dt * L/R / R ~ 3e-6
    np.testing.assert_allclose(tr["current_a"][k], v / tr["resistance_ohm"][k], rtol=1e-5)


def test_self_heating_off_keeps_r_constant_and_hot_start(profile):
    hw = Hardware(profile, OFF, temperature_c=60.0)
    tr = run(hw, np.full(int(round(0.5 / hw.dac_period_s)), 4.0), _held_at(3e-3))
    assert np.all(tr["temperature_c"] == 60.0)
    # R(60 C) = 20 (1 + 0.00393 * 40) = 23.144 ohm
    np.testing.assert_allclose(tr["resistance_ohm"], 23.144, rtol=1e-12)
    hot = Hardware(profile, OFF.replace(self_heating=True), temperature_c=60.0)
    tr = run(hot, np.zeros(int(round(0.5 / hot.dac_period_s))))
    assert tr["temperature_c"][-1] < 60.0  # cools toward ambient with no current


def _analog_codes(values, lsb):
    return np.clip(np.floor(values / lsb + 0.5) + 2048, 0, 4095)


def test_adc_noise_and_quantisation_off_codes_are_exact_rounding(profile):
    hw = Hardware(profile, OFF.replace(output_filter=True, dac_staircase=True, eddy_currents=True))
    t = np.arange(2000) * hw.dac_period_s
    tr = run(hw, 1.6 + 3 * np.sin(2 * np.pi * 1000 * t))
    sc = hw.scaling
    np.testing.assert_array_equal(tr["v_codes"], _analog_codes(tr["voltage_v"], sc.voltage_scale_v_per_lsb))
    np.testing.assert_array_equal(tr["i_codes"], _analog_codes(tr["current_a"], sc.current_scale_a_per_lsb))
    np.testing.assert_allclose(tr["v_adc_v"], tr["voltage_v"], rtol=1e-12)  # unrounded reading
    np.testing.assert_allclose(tr["i_adc_a"], tr["current_a"], rtol=1e-12)
    assert tr["v_codes"].dtype == np.uint16


def test_adc_quantisation_on_reading_is_the_code(profile):
    hw = Hardware(profile, OFF.replace(adc_quantisation=True))
    tr = run(hw, np.full(500, 1.0))
    sc = hw.scaling
    np.testing.assert_array_equal(tr["v_adc_v"], (tr["v_codes"].astype(float) - 2048) * sc.voltage_scale_v_per_lsb)
    np.testing.assert_array_equal(tr["i_adc_a"], (tr["i_codes"].astype(float) - 2048) * sc.current_scale_a_per_lsb)


def test_adc_noise_is_white_one_lsb_and_seeded(profile):
    ni = OFF.replace(adc_noise=True, adc_quantisation=True)
    blocks = {}
    for seed in (1, 1, 2):
        hw = Hardware(profile, ni, seed=seed)
        tr = run(hw, np.full(10000, 1.3))
        blocks.setdefault(seed, []).append(tr)
    tr = blocks[1][0]
    lsb = profile.board.voltage_lsb_v
    err = tr["v_codes"].astype(float) - 2048 - tr["voltage_v"] / lsb
    # noise (1 LSB) plus rounding (1/sqrt(12) LSB): std sqrt(1 + 1/12) = 1.041 LSB
    assert err.std() == pytest.approx(math.sqrt(1 + 1 / 12), rel=0.03)
    assert abs(err.mean()) < 0.02
    e = err - err.mean()
    assert abs(np.dot(e[1:], e[:-1]) / np.dot(e, e)) < 0.02  # white
    ierr = tr["i_codes"].astype(float) - 2048 - tr["current_a"] / profile.board.current_lsb_a
    assert ierr.std() == pytest.approx(math.sqrt(1 + 1 / 12), rel=0.03)
    assert abs(np.corrcoef(e, ierr)[0, 1]) < 0.02  # independent channels
    np.testing.assert_array_equal(blocks[1][0]["v_codes"], blocks[1][1]["v_codes"])  # same seed, same codes
    assert np.any(blocks[1][0]["v_codes"] != blocks[2][0]["v_codes"])


def test_dac_staircase_is_12_bit_and_held(profile):
    hw = Hardware(profile, OFF.replace(dac_staircase=True))
    t = np.arange(200) * hw.dac_period_s
    tr = run(hw, 3 * np.sin(2 * np.pi * 1000 * t))
    v = tr["voltage_v"].reshape(-1, 4)
    assert np.all(v == v[:, :1])  # held for 20 us = 4 ADC ticks
    lsb = profile.board.dac_lsb_v  # 24 V / 4096
    np.testing.assert_allclose(v[:, 0] / lsb, np.round(v[:, 0] / lsb), atol=1e-9)
    np.testing.assert_allclose(v[:, 0], np.round(3 * np.sin(2 * np.pi * 1000 * t) / lsb) * lsb, atol=1e-12)


def test_output_filter_step_response_is_the_analytic_butterworth(profile):
    ni = OFF.replace(output_filter=True, dac_staircase=True)
    hw = Hardware(profile, ni)
    tr = run(hw, np.full(50, 1.0))
    step = round(1.0 / profile.board.dac_lsb_v) * profile.board.dac_lsb_v  # code 171: 1.00195 V
    wn = 2 * np.pi * profile.board.output_filter_cutoff_hz
    z = 1 / (2 * profile.board.output_filter_q)
    wd = wn * math.sqrt(1 - z * z)
    t = tr["t_s"]
    expect = step * (1.0 - np.exp(-z * wn * t) * (np.cos(wd * t) + z / math.sqrt(1 - z * z) * np.sin(wd * t)))
    np.testing.assert_allclose(tr["voltage_v"], expect, atol=1e-12)
    # the filter's delay is visible: no step at t = 0 (unlike the bare staircase)
    assert tr["voltage_v"][0] == 0.0 and tr["voltage_v"][1] < 0.1


def test_output_filter_attenuates_the_dac_images(profile):
    """A 1 kHz sine through the 50 kHz staircase: the image ripple at 50 kHz drops by >= 15 dB."""
    t = np.arange(5000) * 20e-6
    v_in = 3 * np.sin(2 * np.pi * 1000 * t)
    rip = {}
    for lpf in (False, True):
        hw = Hardware(profile, OFF.replace(dac_staircase=True, output_filter=lpf))
        tr = run(hw, v_in)
        vv = tr["voltage_v"][2000:]
        tt = tr["t_s"][2000:]
        fit = np.linalg.lstsq(
            np.column_stack([np.sin(2 * np.pi * 1000 * tt), np.cos(2 * np.pi * 1000 * tt)]), vv, rcond=None
        )[0]
        rip[lpf] = np.std(vv - np.column_stack([np.sin(2 * np.pi * 1000 * tt), np.cos(2 * np.pi * 1000 * tt)]) @ fit)
    assert 20 * np.log10(rip[False] / rip[True]) > 15


@pytest.mark.parametrize("limit", [True, False])
def test_supply_limit(profile, limit):
    hw = Hardware(profile, OFF.replace(supply_limit=limit, dac_staircase=True))
    blk = hw.step(np.full(200, 12.0))
    v = blk.truth["voltage_v"]
    if limit:
        assert v.max() == pytest.approx(11.7)  # supply 12 V less 0.3 V headroom
        assert blk.supply_limited and blk.n_supply_limited == blk.n
    else:
        assert v.max() == pytest.approx(2047 * profile.board.dac_lsb_v)  # the DAC's top code
        assert not blk.supply_limited
    assert hw.scaling.voltage_limit_v == 11.7


def test_adc_current_saturation_is_counted(profile):
    """11.7 V into 20 ohm = 0.585 A: beyond the 0.5 A current range once the coil has charged."""
    hw = Hardware(profile, OFF.replace(supply_limit=True))
    tr = run(hw, np.full(2000, 12.0), _held_at(3e-3))
    assert tr["i_codes"].max() == 4095
    assert tr["n_adc_saturated_i"] > 0 and tr["n_adc_saturated_v"] == 0
    assert tr["current_a"][-1] == pytest.approx(11.7 / 20.0, rel=1e-3)


def test_all_defaults_on():
    ni = Nonidealities()
    assert all(getattr(ni, f) for f in ni.__dataclass_fields__)
    off = Nonidealities.all_off()
    assert not any(getattr(off, f) for f in off.__dataclass_fields__)
    conv = ni.without_converters()
    assert conv.saturation and conv.eddy_currents and not conv.adc_noise and not conv.output_filter
