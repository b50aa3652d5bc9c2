"""Scenarios of a bilateral pair: the operator's hand on the master, the slave's environments.

Analytic checks of each element's force law (the hand's impedance around its intent x_d(t), the
soft object and the wall), then plant runs: the hand carries a free mover along its intent, and the
wall holds a mover that the same drive closes without it.
"""

from __future__ import annotations

import numpy as np
import pytest

from solenoid_sim import Hardware, Nonidealities, ScenarioError, load_scenario
from solenoid_sim.scenarios import hand_target

from .plant_helpers import run


def _ext_force(ext, x_m, v_m_s):
    """The F_ext the plant applies for an ExternalInput at state (x, v), excluding the rider's m*a."""
    f = np.asarray(ext.f_ext_n, dtype=float)
    if ext.contact is not None:
        f = f + ext.contact.force_ext_n(x_m, v_m_s)
    return f


@pytest.mark.parametrize("name", ["hand_sine", "hand_step", "hand_press"])
def test_hand_force_is_its_impedance_around_the_intent(name):
    """F = K_h (x - x_d) + D_h (v - v_d) anywhere in the stroke at any plausible speed (the hand
    pulls as well as pushes), with the hand's mass riding on the mover."""
    sc = load_scenario(name)
    prm = sc.parameters
    rng = np.random.default_rng(1)
    t = np.sort(rng.uniform(0, 8, 400))
    x = rng.uniform(0.0, 5e-3, t.size)
    v = rng.uniform(-2.0, 2.0, t.size)  # 2 m/s: faster than the mover slams onto a stop here
    ext = sc.external(t)
    x_d, v_d = hand_target(prm, t)
    want = prm["k_n_per_m"] * (x - x_d) + prm["d_n_s_per_m"] * (v - v_d)
    np.testing.assert_allclose(_ext_force(ext, x, v), want, rtol=0, atol=1e-12)
    assert (want > 0).any() and (want < 0).any()  # both directions were exercised
    np.testing.assert_array_equal(ext.added_mass_kg, np.full(t.size, 5e-3))
    assert sc.x_init_m == prm["center_m"]


def test_hand_trajectories_analytic():
    t = np.array([0.0, 0.125, 0.25, 0.5, 0.75])
    sine = load_scenario("hand_sine").parameters
    x, v = hand_target(sine, t)
    # 2.5 mm + 1 mm sin(2 pi t): 2.5, 2.5 + 0.707, 3.5, 2.5, 1.5 mm; rate 2 pi mm/s cos(2 pi t)
    np.testing.assert_allclose(x, [2.5e-3, 2.5e-3 + 1e-3 / np.sqrt(2), 3.5e-3, 2.5e-3, 1.5e-3], atol=1e-15)
    np.testing.assert_allclose(v[[0, 2]], [2 * np.pi * 1e-3, 0.0], atol=1e-15)

    step = load_scenario("hand_step").parameters  # 0.5 Hz: level 3.0 mm on [0, 1) s, 2.0 mm on [1, 2) s
    t = np.array([0.0, 0.5, 0.999, 1.01, 1.02, 1.5, 2.01, 2.5, 3.5])
    x, v = hand_target(step, t)
    np.testing.assert_allclose(x, [3e-3, 3e-3, 3e-3, 2.5e-3, 2e-3, 2e-3, 2.5e-3, 3e-3, 2e-3], atol=1e-12)
    # mid-edge rate of a raised cosine over 20 ms: pi/2 * (1 mm) / 20 ms = 78.5 mm/s, down then up
    np.testing.assert_allclose(v[[3, 6]], [-np.pi / 2 * 1e-3 / 0.02, np.pi / 2 * 1e-3 / 0.02], rtol=1e-9)

    press = load_scenario("hand_press").parameters  # start 1 s, ramp 0.2 s, hold 3 s, release 2 s
    t = np.array([0.5, 1.0, 1.1, 1.2, 3.0, 4.1, 4.2, 5.0, 6.2])
    x, _ = hand_target(press, t)
    np.testing.assert_allclose(x, [2.5e-3, 2.5e-3, 2.1e-3, 1.7e-3, 1.7e-3, 2.1e-3, 2.5e-3, 2.5e-3, 1.7e-3], atol=1e-12)


@pytest.mark.parametrize("name", ["hand_sine", "hand_step", "hand_press"])
def test_hand_rate_is_the_derivative_of_the_intent(name):
    prm = load_scenario(name).parameters
    t = np.arange(0.0, 6.0, 1e-5)
    x, v = hand_target(prm, t)
    mid = 0.5 * (v[1:] + v[:-1])
    np.testing.assert_allclose(np.diff(x) / 1e-5, mid, atol=1e-3 * np.abs(v).max())


@pytest.mark.parametrize("name, k, d", [("soft", 200.0, 0.05), ("wall", 2000.0, 0.1)])
def test_environment_force_laws(name, k, d):
    sc = load_scenario(name)
    assert sc.kind == "contact"
    ext = sc.external(np.linspace(0, 1, 5))
    x_e = sc.parameters["x_e_m"]
    assert 0.0 < x_e < 5e-3  # inside the stroke
    # 0.1 mm into the object at rest: it pushes up (negative F_ext) with k * 0.1 mm; above it, nothing
    np.testing.assert_allclose(_ext_force(ext, x_e - 1e-4, 0.0), -k * 1e-4, rtol=1e-12)
    np.testing.assert_allclose(_ext_force(ext, x_e - 1e-4, -0.01), -(k * 1e-4 + d * 0.01), rtol=1e-12)
    np.testing.assert_array_equal(_ext_force(ext, x_e + 1e-4, 0.0), 0.0)
    np.testing.assert_array_equal(sc.drive_offset(np.linspace(0, 1, 5), "current"), 0.0)  # the controller drives
    assert np.all(_ext_force(load_scenario("free").external(np.zeros(3)), 1e-3, 0.0) == 0.0)


def test_bad_hand_parameters_are_named():
    with pytest.raises(ScenarioError, match="trajectory"):
        load_scenario("hand_sine", trajectory="zigzag")
    with pytest.raises(ScenarioError, match="ramp_s"):
        load_scenario("hand_step", ramp_s=2.0)
    with pytest.raises(ScenarioError, match="k_n_per_m"):
        load_scenario("hand", k_n_per_m=-1.0)


@pytest.mark.slow
def test_plant_hand_carries_a_free_mover(profile):
    """No drive: the mover sits between the hand's intent and the spring's rest gap, quasi-statically
    at 1 Hz (resonance of hand + mover ~20 Hz): x = (K_h x_d + k x0) / (K_h + k). The truth F_ext is
    the hand's force K_h (x - x_d) + D_h (v - v_d) + m_h a."""
    sc = load_scenario("hand_sine")
    prm = sc.parameters
    hw = Hardware(profile, Nonidealities().replace(coulomb_friction=False), x_init_m=sc.x_init_m)
    tr = run(hw, np.zeros(int(round(2.0 / hw.dac_period_s))), sc.external)
    t, x = tr["t_s"], tr["position_m"]
    late = t > 1.0
    x_d, v_d = hand_target(prm, t)
    k, x0, kh = profile.mechanics.spring_k_n_per_m, profile.mechanics.x0_m, prm["k_n_per_m"]
    x_qs = (kh * x_d + k * x0) / (kh + k)
    assert np.abs(x - x_qs)[late].max() < 0.05e-3  # 1 Hz is far below the ~20 Hz resonance
    assert np.ptp(x[late]) > 1.2e-3  # it really moved: 2 * 1 mm * 100/150 = 1.33 mm peak to peak
    f_hand = kh * (x - x_d) + prm["d_n_s_per_m"] * (tr["velocity_m_s"] - v_d)
    np.testing.assert_allclose(tr["force_ext_n"][late], f_hand[late], atol=2e-4)  # m_h a <= 5 g * 40 mm/s^2


def test_plant_wall_holds_the_mover(profile):
    """6 V (~0.3 A) closes the free mover onto x = 0; with the 2000 N/m wall at 2.0 mm the mover
    stops on the wall, pressed into it by F_mag - k(x0 - x), and the truth force is the wall's law."""
    drive = np.full(int(round(0.6 / 20e-6)), 6.0)
    nonideal = Nonidealities().replace(coulomb_friction=False)
    free = run(Hardware(profile, nonideal, x_init_m=2.5e-3), drive, load_scenario("free").external)
    assert free["position_m"][-1000:].max() < 0.1e-3
    wall = load_scenario("wall")
    tr = run(Hardware(profile, nonideal, x_init_m=2.5e-3), drive, wall.external)
    x, f = tr["position_m"][-1000:], tr["force_ext_n"][-1000:]
    x_e = wall.parameters["x_e_m"]
    assert x.min() > x_e - 0.3e-3 and x.max() < x_e  # on the wall, compressing it a little
    np.testing.assert_allclose(f, -2000.0 * (x_e - x), rtol=0.02)  # at rest: K_e (x_e - x)
    # at rest the wall balances the magnet against the spring: F_mag - k (x0 - x) = K_e (x_e - x)
    k, x0 = profile.mechanics.spring_k_n_per_m, profile.mechanics.x0_m
    fm = tr["force_mag_n"][-1000:]
    np.testing.assert_allclose((fm - k * (x0 - x)).mean(), -f.mean(), rtol=0.02)
