"""External inputs: a weight (force and riding mass), the contact object, prescribed motion."""

from __future__ import annotations

import math

import numpy as np
import pytest

from solenoid_sim import Contact, ExternalInput, Hardware, Nonidealities

from .plant_helpers import lockin, run, with_mechanics

OFF = Nonidealities.all_off()
WEIGHT_N = 4.00e-3 * 9.80665  # 39.2 mN


def test_weight_shifts_the_rest_gap_by_f_over_k(profile):
    prof = with_mechanics(profile, viscous_damping_n_s_per_m=0.5)
    hw = Hardware(prof, OFF.replace(viscous_damping=True))
    ext = lambda t: ExternalInput(np.full(t.shape[0], WEIGHT_N), added_mass_kg=np.full(t.shape[0], 4e-3))  # noqa: E731
    tr = run(hw, np.zeros(int(round(0.5 / hw.dac_period_s))), ext)
    # k dx = F: dx = 0.0392 / 50 = 0.784 mm
    assert tr["position_m"][-1] == pytest.approx(3e-3 - WEIGHT_N / 50.0, abs=1e-9)
    # at rest the weight presses with m g; while moving, with m (g + a)
    assert tr["force_ext_n"][-1] == pytest.approx(WEIGHT_N, rel=1e-6)
    np.testing.assert_allclose(tr["force_ext_n"], WEIGHT_N + 4e-3 * tr["acceleration_m_s2"], rtol=1e-9)


def test_riding_mass_lowers_the_natural_frequency(profile):
    """sqrt(k/(m + m_w))/2pi = sqrt(50/0.0088)/2pi = 12.0 Hz instead of 16.2 Hz."""
    hw = Hardware(profile, OFF, x_init_m=3e-3 - WEIGHT_N / 50 + 0.5e-3)
    ext = lambda t: ExternalInput(np.full(t.shape[0], WEIGHT_N), added_mass_kg=np.full(t.shape[0], 4e-3))  # noqa: E731
    tr = run(hw, np.zeros(int(round(0.5 / hw.dac_period_s))), ext)
    x = tr["position_m"] - (3e-3 - WEIGHT_N / 50)
    up = np.flatnonzero((x[:-1] < 0) & (x[1:] >= 0))
    f = (len(up) - 1) / (tr["t_s"][up[-1]] - tr["t_s"][up[0]])
    assert f == pytest.approx(math.sqrt(50 / 8.8e-3) / (2 * math.pi), rel=1e-3)


def test_contact_equilibrium_and_unilateral_push(profile):
    """Pulled down onto the object at 2 mm by 0.14 A: k(x0 - x) + K_e(x_e - x) = F_mag at rest."""
    prof = with_mechanics(profile, viscous_damping_n_s_per_m=0.5)
    hw = Hardware(prof, OFF.replace(viscous_damping=True))
    c = Contact(1000.0, 0.1, 2.0e-3)
    tr = run(
        hw,
        np.full(int(round(0.4 / hw.dac_period_s)), 0.14 * 20.0),
        lambda t: ExternalInput(np.zeros(t.shape[0]), contact=c),
    )
    x = tr["position_m"][-1]
    assert x < 2.0e-3  # pressed into the object
    assert tr["force_ext_n"][-1] == pytest.approx(-1000.0 * (2.0e-3 - x), rel=1e-6)
    assert 50.0 * (3e-3 - x) + 1000.0 * (2.0e-3 - x) == pytest.approx(tr["force_mag_n"][-1], rel=1e-6)
    assert tr["force_ext_n"].max() <= 0.0  # it only ever pushes
    above = tr["position_m"] >= 2.0e-3
    assert np.all(tr["force_ext_n"][above] == 0.0)


def test_contact_never_pulls_a_fast_leaving_mover(profile):
    """Released compressed 0.5 mm into the object: it throws the mover up; while leaving, the
    damper's -D_e v would pull, but the unilateral contact clamps the force at 0."""
    hw = Hardware(profile, OFF, x_init_m=1.5e-3)
    c = Contact(1000.0, 0.1, 2.0e-3)
    tr = run(hw, np.zeros(500), lambda t: ExternalInput(np.zeros(t.shape[0]), contact=c))
    f = tr["force_ext_n"]
    assert f.max() <= 0.0
    x, v = tr["position_m"], tr["velocity_m_s"]
    inside = x < 2.0e-3
    raw = -(1000.0 * (2.0e-3 - x) - 0.1 * v)
    assert np.any(inside & (raw > 0))  # the clamp mattered
    np.testing.assert_allclose(f, c.force_ext_n(x, v), atol=1e-12)


def test_prescribed_motion_and_the_force_it_takes(profile):
    """x = 2.5 mm + 0.5 mm sin(2 pi 5 t), no current: the shaker pushes with
    F_ext = k(x0 - x) - c v - m a (positive toward x = 0)."""
    hw = Hardware(profile, OFF.replace(viscous_damping=True), x_init_m=2.5e-3)
    w = 2 * np.pi * 5.0
    ext = lambda t: ExternalInput(np.zeros(t.shape[0]), x_prescribed_m=2.5e-3 + 0.5e-3 * np.sin(w * t))  # noqa: E731
    tr = run(hw, np.zeros(int(round(0.4 / hw.dac_period_s))), ext, block_dac=250)
    t = tr["t_s"]
    np.testing.assert_allclose(tr["position_m"], 2.5e-3 + 0.5e-3 * np.sin(w * t), atol=1e-15)
    v = 0.5e-3 * w * np.cos(w * t)
    a = -0.5e-3 * w * w * np.sin(w * t)
    # central differences, across block boundaries too; the last sample of a block (the next one is
    # not known yet) uses backward differences: acceleration off by h*jerk = 5e-6*15.5 = 8e-5 m/s^2
    np.testing.assert_allclose(tr["velocity_m_s"], v, rtol=1e-6, atol=1e-9)
    expect = 50.0 * (3e-3 - tr["position_m"]) - 0.05 * v - 4.8e-3 * a
    np.testing.assert_allclose(tr["force_ext_n"], expect, rtol=0, atol=4.8e-3 * 1e-4)


def test_motional_emf_is_in_the_current(profile):
    """Shaken by 0.1 mm at 5 Hz under a constant voltage, the current ripples by the motional EMF:
    L di/dt + (dL/dx) xdot I + R di = 0, so |di| = |dL/dx| I A w / |R + j w L|."""
    x_c, amp, f = 2.5e-3, 0.1e-3, 5.0
    hw = Hardware(profile, OFF, x_init_m=x_c)
    w = 2 * np.pi * f
    ext = lambda t: ExternalInput(np.zeros(t.shape[0]), x_prescribed_m=x_c + amp * np.sin(w * t))  # noqa: E731
    tr = run(hw, np.full(int(round(1.0 / hw.dac_period_s)), 1.6), ext)
    k0 = int(0.4 * hw.adc_rate_hz)  # after the L/R and start transients, 3 whole cycles
    i1 = lockin(tr["current_a"][k0:], tr["t_s"][k0:], f)
    big_i = 1.6 / 20.0
    ll, dl = float(profile.inductance_h(x_c)), abs(float(profile.dinductance_dx_h_per_m(x_c)))
    expect = dl * big_i * amp * w / abs(20.0 + 1j * w * ll)  # ~ 2 uA
    assert abs(i1) == pytest.approx(expect, rel=0.01)


def test_external_input_length_must_match(profile):
    hw = Hardware(profile)
    with pytest.raises(ValueError, match="f_ext_n.*shape"):
        hw.step(np.zeros(10), ExternalInput(np.zeros(39)))
    with pytest.raises(ValueError, match="x_prescribed_m.*stroke"):
        hw.step(np.zeros(10), ExternalInput(np.zeros(40), x_prescribed_m=np.full(40, 6e-3)))
    with pytest.raises(ValueError, match="added_mass_kg"):
        hw.step(np.zeros(10), ExternalInput(np.zeros(40), added_mass_kg=np.full(40, -1.0)))
    with pytest.raises(ValueError, match="k_n_per_m"):
        Contact(-1.0, 0.1, 2e-3)
