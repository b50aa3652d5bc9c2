"""Mover mechanics: energy conservation, end stops, friction, and the static force balance."""

from __future__ import annotations

import numpy as np
import pytest

from solenoid_sim import Hardware, Nonidealities

from .plant_helpers import constant_force, mechanical_energy, run, with_mechanics

FREE = Nonidealities.all_off()  # no damping, no friction, ideal converters


def test_free_oscillation_conserves_energy(profile):
    """Drive off, damping and friction off, amplitude 1.5 mm (no stop hit): energy constant
    within 0.1 % per period (what RK4 at 20 us achieves is ~1e-10)."""
    hw = Hardware(profile, FREE, x_init_m=1.5e-3)
    period_s = 1.0 / profile.mechanics.natural_frequency_hz  # 61.6 ms
    tr = run(hw, np.zeros(int(round(5 * period_s / hw.dac_period_s))))
    e = mechanical_energy(tr, profile)
    assert e[0] == pytest.approx(0.5 * 50.0 * 1.5e-3**2)  # 1/2 k A^2 = 56.25 uJ
    per_period = int(round(period_s * hw.adc_rate_hz))
    drift = np.abs(e[per_period::per_period] - e[:-per_period:per_period]) / e[0]
    assert drift.max() < 1e-3
    assert np.abs(e - e[0]).max() / e[0] < 1e-8
    # the oscillation is the analytic one: x0 - A cos(w t)
    w = 2 * np.pi * profile.mechanics.natural_frequency_hz
    np.testing.assert_allclose(tr["position_m"], 3e-3 - 1.5e-3 * np.cos(w * tr["t_s"]), atol=1e-9)
    assert tr["n_end_stop_impacts"] == 0


def test_viscous_damping_decays_at_c_over_2m(profile):
    ni = FREE.replace(viscous_damping=True)
    hw = Hardware(profile, ni, x_init_m=2.0e-3)
    tr = run(hw, np.zeros(int(round(0.5 / hw.dac_period_s))))
    e = mechanical_energy(tr, profile)
    # energy decays as exp(-c t / m) on average: c/m = 0.05/0.0048 = 10.4 /s
    rate = profile.mechanics.viscous_damping_n_s_per_m / profile.mechanics.mass_kg
    k = int(0.4 * hw.adc_rate_hz)
    assert e[k] / e[0] == pytest.approx(np.exp(-rate * 0.4), rel=0.03)


def test_end_stop_no_penetration_and_energy_never_increases(profile):
    """Released at 1 mm and pushed by 0.2 N toward x = 0: it bounces on the stop with e = 0.3 and
    comes to rest there; position never below 0; energy only drops (at the impacts)."""
    f = 0.2
    hw = Hardware(profile, FREE, x_init_m=1.0e-3)
    tr = run(hw, np.zeros(int(round(0.05 / hw.dac_period_s))), constant_force(f))
    assert tr["position_m"].min() >= 0.0
    assert tr["n_end_stop_impacts"] >= 2
    e = mechanical_energy(tr, profile, f_ext_n=f)
    de = np.diff(e)
    assert de.max() <= 1e-9 * e[0]  # never gains energy (float rounding aside)
    drops = de < -1e-6 * e[0]
    assert drops.sum() >= 2  # the impacts
    # first impact: kinetic energy after = e^2 * before, i.e. a loss of (1 - e^2) of it
    j = np.argmax(drops)
    ke_before = (
        e[j] - mechanical_energy({"position_m": np.array([0.0]), "velocity_m_s": np.array([0.0])}, profile, f)[0]
    )
    assert -de[j] == pytest.approx((1 - 0.3**2) * ke_before, rel=0.02)
    # at rest on the stop at the end, held there
    assert np.all(tr["position_m"][-1000:] == 0.0) and np.all(tr["velocity_m_s"][-1000:] == 0.0)


def test_upper_stop(profile):
    """Released at 0.5 mm with nothing else, the spring throws it to 5.5 mm: the upper stop at 5 mm."""
    hw = Hardware(profile, FREE, x_init_m=0.5e-3)
    tr = run(hw, np.zeros(int(round(0.1 / hw.dac_period_s))))
    assert tr["position_m"].max() <= 5e-3
    assert np.any(tr["position_m"] == 5e-3)
    assert tr["n_end_stop_impacts"] >= 1
    e = mechanical_energy(tr, profile)
    assert np.diff(e).max() <= 1e-9 * e[0]


def test_coulomb_friction_decay_is_linear(profile):
    """With Coulomb friction F_c only, each half swing loses 2 F_c/k of amplitude (80 um here)."""
    ni = FREE.replace(coulomb_friction=True)
    hw = Hardware(profile, ni, x_init_m=1.5e-3)
    tr = run(hw, np.zeros(int(round(0.2 / hw.dac_period_s))))
    x = tr["position_m"] - 3e-3
    ext = (
        np.flatnonzero(
            (np.abs(x[1:-1]) >= np.abs(x[:-2])) & (np.abs(x[1:-1]) >= np.abs(x[2:])) & (np.abs(x[1:-1]) > 1e-4)
        )
        + 1
    )
    amps = []
    for k in ext:  # one extremum per half swing
        if not amps or k - amps[-1][0] > 100:
            amps.append((k, abs(x[k])))
    a = np.array([a for _, a in amps])
    step = 2 * profile.mechanics.coulomb_friction_n / profile.mechanics.spring_k_n_per_m  # 80 um
    expect = 1.5e-3 - step * np.arange(1, len(a) + 1)  # the release point itself is not in the list
    assert len(a) >= 5
    np.testing.assert_allclose(a, expect, atol=2e-6)


@pytest.mark.parametrize("f_n, moves", [(2.5e-3, False), (3.5e-3, True)])
def test_static_friction_holds_below_breakaway(profile, f_n, moves):
    """At rest at x0, an external force below the 3 mN breakaway force does not move the mover."""
    hw = Hardware(profile, FREE.replace(coulomb_friction=True))
    tr = run(hw, np.zeros(int(round(0.05 / hw.dac_period_s))), constant_force(f_n))
    moved = np.abs(tr["position_m"] - 3e-3).max()
    if moves:
        assert moved > 1e-5
    else:
        assert moved == 0.0
        # the truth reports the static friction that holds it (F_ext = friction here)
        np.testing.assert_allclose(tr["force_friction_n"], -f_n, rtol=1e-12)


@pytest.mark.parametrize("saturation", [False, True])
def test_static_force_balance(profile, saturation):
    """At a DC current I, the equilibrium satisfies k (x0 - x) = F_mag = (alpha/2)|dL/dx| I^2
    (saturation: coenergy force alpha |dL/dx| (lam^2/2 + 3 lam^4/(4 I_s^2)), lam from i = lam (1 + lam^2/I_s^2))."""
    prof = with_mechanics(profile, viscous_damping_n_s_per_m=0.5)  # settle fast (zeta ~ 0.5)
    ni = Nonidealities.all_off().replace(viscous_damping=True, saturation=saturation, eddy_currents=True)
    hw = Hardware(prof, ni)
    tr = run(hw, np.full(int(round(0.5 / hw.dac_period_s)), 2.0))
    i, x = tr["current_a"][-1], tr["position_m"][-1]
    assert abs(tr["velocity_m_s"][-1]) < 1e-7
    assert i == pytest.approx(2.0 / 20.0, rel=1e-6)  # V/R at DC
    me = prof.mechanics
    f_spring = me.spring_k_n_per_m * (me.x0_m - x)
    dl = abs(float(prof.dinductance_dx_h_per_m(x)))
    if saturation:
        i_s = prof.magnetics.saturation_current_a
        lam = i
        for _ in range(50):  # solve i = lam (1 + lam^2 / I_s^2)
            lam = i / (1 + (lam / i_s) ** 2)
        f_mag = me.alpha * dl * (lam**2 / 2 + 3 * lam**4 / (4 * i_s**2))
        assert f_mag < 0.5 * me.alpha * dl * i**2  # saturation lowers the force at a given current
    else:
        f_mag = 0.5 * me.alpha * dl * i**2
    assert f_spring == pytest.approx(f_mag, rel=1e-6)
    assert tr["force_mag_n"][-1] == pytest.approx(f_spring, rel=1e-6)
    assert 2.0e-3 < x < 2.5e-3  # ~0.76 mm below the rest gap for 0.1 A
