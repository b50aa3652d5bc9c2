"""Scenarios: built-ins and their TOML files, overrides, the time functions, and one end to end."""

from __future__ import annotations

import numpy as np
import pytest

from solenoid_sim import Contact, Hardware, Nonidealities, ScenarioError, available_scenarios, load_scenario
from solenoid_sim.scenarios import KINDS

from .plant_helpers import run

BUILTINS = ("free", "weight", "stop", "contact", "modulated", "shaker", "push", "hand", "ou")
G = 9.80665


def test_every_builtin_has_a_toml_and_loads():
    assert set(BUILTINS) <= set(available_scenarios())
    assert set(KINDS) == set(BUILTINS)
    for name in BUILTINS:
        sc = load_scenario(name)
        assert sc.name == name and sc.kind == name and sc.duration_s > 0
        assert sc.drive.mode in ("off", "voltage", "current")
        ext = sc.external(np.linspace(0, 1, 40))
        assert ext.f_ext_n.shape == (40,)


def test_weight_window():
    sc = load_scenario("weight")
    prm = sc.parameters
    assert (prm["mass_kg"], prm["on_s"], prm["off_s"], prm["ramp_s"], prm["start_s"]) == (4e-3, 2.0, 2.0, 0.01, 1.0)
    t = np.array([0.5, 1.0, 1.005, 1.01, 2.0, 3.0, 3.005, 3.01, 4.0, 5.5, 7.05])
    ext = sc.external(t)
    w = 4e-3 * G  # 39.2 mN
    np.testing.assert_allclose(ext.f_ext_n, [0, 0, w / 2, w, w, w, w / 2, 0, 0, w, 0], atol=1e-12)
    np.testing.assert_allclose(ext.added_mass_kg, ext.f_ext_n / G)
    assert load_scenario("weight", inertial=False).external(t).added_mass_kg is None


def test_modulated_drive_offset_and_overrides():
    sc = load_scenario("modulated", frequency_hz=10, amplitude_a=0.03)
    t = np.linspace(0, 0.2, 101)
    np.testing.assert_allclose(sc.drive_offset(t, "current"), 0.03 * np.sin(2 * np.pi * 10 * t))
    np.testing.assert_allclose(sc.drive_offset(t, "voltage"), 0.4 * np.sin(2 * np.pi * 10 * t))
    np.testing.assert_allclose(sc.drive_offset(t, 2), sc.drive_offset(t, "CURRENT"))  # DBC drive_mode 2
    np.testing.assert_array_equal(sc.drive_offset(t, 0), np.zeros_like(t))
    np.testing.assert_array_equal(load_scenario("free").drive_offset(t, "current"), np.zeros_like(t))
    assert sc.parameters["frequency_hz"] == 10.0 and isinstance(sc.parameters["frequency_hz"], float)
    with pytest.raises(ScenarioError, match="drive mode"):
        sc.drive_offset(t, "torque")


def test_contact_and_shaker_inputs():
    ext = load_scenario("contact", x_e_m=1.5e-3).external(np.zeros(8))
    assert ext.contact == Contact(1000.0, 0.1, 1.5e-3)
    sh = load_scenario("shaker", frequency_hz=2.0, amplitude_m=0.2e-3)
    t = np.linspace(0, 1, 9)
    np.testing.assert_allclose(sh.external(t).x_prescribed_m, 2.5e-3 + 0.2e-3 * np.sin(2 * np.pi * 2 * t))
    assert sh.x_init_m == 2.5e-3  # starts where the shaker holds it


def test_push_is_seeded_smooth_and_independent_of_the_call_pattern():
    t = np.arange(0, 20.0, 1e-3)
    whole = load_scenario("push", seed=3).external(t).f_ext_n
    sc = load_scenario("push", seed=3)
    pieces = np.concatenate([sc.external(t[a : a + 777]).f_ext_n for a in range(0, len(t), 777)])
    np.testing.assert_array_equal(whole, pieces)
    assert not np.array_equal(whole, load_scenario("push", seed=4).external(t).f_ext_n)
    assert whole.min() >= 0.0 and 0.010 <= whole.max() <= 0.040 + 1e-12
    assert np.abs(np.diff(whole)).max() < 1e-3  # smooth: < 1 mN per ms
    starts = np.flatnonzero((whole[1:] > 0) & (whole[:-1] == 0))
    assert len(starts) >= 8  # tens of pushes in 20 s


def test_ou_is_seeded_has_its_sigma_and_tau_and_is_independent_of_the_call_pattern():
    t = np.arange(0, 60.0, 1e-3)
    whole = load_scenario("ou", seed=5, start_s=1.0).external(t).f_ext_n
    sc = load_scenario("ou", seed=5, start_s=1.0)
    pieces = np.concatenate([sc.external(t[a : a + 777]).f_ext_n for a in range(0, len(t), 777)])
    np.testing.assert_allclose(whole, pieces, rtol=0, atol=1e-15)
    assert not np.array_equal(whole, load_scenario("ou", seed=6, start_s=1.0).external(t).f_ext_n)
    assert np.all(whole[t < 1.0] == 0.0)
    f = whole[t > 3.0]  # past the ramp-in (10 tau)
    # 57 s of a 0.2 s process: ~140 correlation times, so the sample std is within ~15 % of sigma
    assert 0.025 < np.std(f) < 0.035
    # lag-tau autocorrelation exp(-1) = 0.37 for an OU process (a white or a frozen force fails this)
    lag = 200
    rho = np.corrcoef(f[:-lag], f[lag:])[0, 1]
    assert 0.2 < rho < 0.55
    # continuous (interpolated, not held): at 10 us the steps are a tenth of the 0.1 ms grid's ~1 mN
    fine = load_scenario("ou", seed=5, start_s=1.0).external(np.arange(2.0, 4.0, 1e-5)).f_ext_n
    assert np.abs(np.diff(fine)).max() < 1e-3


@pytest.mark.parametrize(
    "name, kw, words",
    [
        ("modulated", {"frequencyhz": 1.0}, ["frequencyhz", "allowed", "frequency_hz"]),
        ("modulated", {"frequency_hz": -1.0}, ["frequency_hz", "> 0", "-1.0"]),
        ("weight", {"inertial": 1}, ["inertial", "true/false"]),
        ("push", {"seed": 1.5}, ["seed", "integer"]),
        ("weight", {"ramp_s": 3.0}, ["ramp_s"]),
        ("free", {"duration_s": 0}, ["duration_s"]),
        ("free", {"mode": "fast"}, ["drive mode"]),
    ],
)
def test_bad_overrides_are_named(name, kw, words):
    with pytest.raises(ScenarioError) as err:
        load_scenario(name, **kw)
    for w in words:
        assert w in str(err.value)


def test_scenario_file_by_path(tmp_path):
    path = tmp_path / "slow_weight.toml"
    path.write_text(
        'kind = "weight"\nduration_s = 30.0\nx_init_m = 2.0e-3\n'
        '[parameters]\non_s = 5.0\n[drive]\nmode = "voltage"\nvoltage_setpoint_v = 1.5\n'
    )
    sc = load_scenario(path, off_s=3.0)
    assert (sc.name, sc.kind, sc.duration_s, sc.x_init_m) == ("slow_weight", "weight", 30.0, 2.0e-3)
    assert (sc.parameters["on_s"], sc.parameters["off_s"]) == (5.0, 3.0)
    assert sc.drive.mode == "voltage" and sc.drive.voltage_setpoint_v == 1.5
    bad = tmp_path / "bad.toml"
    bad.write_text('kind = "weight"\ncolour = "red"\n')
    with pytest.raises(ScenarioError, match="colour"):
        load_scenario(bad)
    bad.write_text("[parameters]\non_s = 5.0\n")
    with pytest.raises(ScenarioError, match="kind"):
        load_scenario(bad)
    with pytest.raises(ScenarioError, match="available"):
        load_scenario("no_such_scenario")


def test_weight_scenario_end_to_end(profile):
    """The mover under 1.6 V (80 mA): placing the 4 g weight lowers it; at rest the truth force
    is the weight, 39.2 mN; removing it brings the mover back."""
    sc = load_scenario("weight", start_s=0.3, on_s=0.7, off_s=0.7)
    hw = Hardware(profile, Nonidealities().replace(coulomb_friction=False))
    tr = run(hw, np.full(int(round(1.7 / hw.dac_period_s)), 1.6), sc.external)
    t, x, f = tr["t_s"], tr["position_m"], tr["force_ext_n"]
    before = x[(t > 0.25) & (t < 0.3)].mean()
    on = (t > 0.9) & (t < 1.0)
    after = x[(t > 1.65)].mean()
    assert before - x[on].mean() > 0.7e-3  # > F/k = 0.78 mm less the magnetic stiffness
    assert f[on].mean() == pytest.approx(4e-3 * G, rel=0.02)  # m (g + a), a ~ 0 once settled
    assert abs(after - before) < 0.1e-3
