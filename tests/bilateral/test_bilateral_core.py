"""The bilateral controller's pure core, with synthetic states (no bus, no Zenoh).

Stability of the default gains on a linearised two-mass model (linear_model.py), the actuator
bounds from a DS-05A calibration, saturation reported, and each safe-state rule tripping within
its stated bound; recovery only when told or after the settle period.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from solenoid_client.bilateral.core import (
    ActuatorModel,
    BilateralCore,
    Gains,
    SafetyConfig,
    load_gains_file,
    modal_accelerations,
)
from solenoid_client.errors import ClientConfigError
from solenoid_protocol.payloads import State, StateFlags

from .linear_model import Loop, simulate, spectral_radius, state_size

# The DS-05A's INFO page 2 (paper Table 1 in SI, as the simulated board stores it).
DS05A = dict(
    mass_kg=4.8e-3,
    spring_k_n_per_m=50.0,
    x0_m=3.0e-3,
    alpha=4.55,
    cal_a_m_per_h2=33.5,
    cal_b_m_per_h=-1.56,
    cal_c_m=0.0178,
    stroke_min_m=0.0,
    stroke_max_m=5e-3,
    current_max_a=0.4,
    force_max_n=0.3,
)
VALID = int(StateFlags.VALID)


def act(**changes) -> ActuatorModel:
    return ActuatorModel(**{**DS05A, **changes})


def state(x_m=2.5e-3, v=0.0, f=0.0, flags=VALID, t_ns=0, seq=0) -> State:
    return State(flags, seq, t_ns, seq, x_m, v, f, 0.0, 0.015, 20.0, 20.0, 0.08, 1.6)


# ------------------------------------------------------------------------------ the law
#: the gains before issue 13's tuning: beta = 0.5 on both modes, 8 Hz, no command low-pass
OLD_GAINS = Gains(
    kp_1_s2=(2 * math.pi * 8.0) ** 2,
    kv_1_s=2 * 0.8 * 2 * math.pi * 8.0,
    kf=1.0,
    dc_1_s=20.0,
    dob=0.5,
    dob_diff=0.5,
    command_lp_hz=0.0,
)


@pytest.mark.parametrize("env", [(0.0, 0.0), (200.0, 0.05), (2000.0, 0.1)], ids=["free", "soft", "wall"])
def test_default_gains_are_stable_on_the_two_mass_model(env):
    """1-10 ms from state to command, the F_ext estimate lagging 2 or 5 ms, the magnet +-10 % off."""
    for delay, lag_s, force_gain in itertools.product((1, 2, 3, 5, 7, 10), (0.002, 0.005), (0.9, 1.0, 1.1)):
        loop = Loop(
            env_k_n_per_m=env[0],
            env_d_n_s_per_m=env[1],
            delay_samples=delay,
            force_lag_s=lag_s,
            force_gain=force_gain,
        )
        assert spectral_radius(loop) < 0.999, (env, delay, lag_s, force_gain)
    # and a tracking error really decays: 100 um between the movers, 1 s later < 1 um
    loop = Loop(env_k_n_per_m=env[0], env_d_n_s_per_m=env[1])
    z0 = np.zeros(state_size(loop))
    z0[0] = 100e-6
    z = simulate(loop, z0, 1000)
    assert abs(z[-1, 0] - z[-1, 2]) < 1e-6 and np.abs(z[:, 0] - z[:, 2]).max() < 200e-6


def test_without_the_command_low_pass_the_wall_is_unstable_for_some_delays():
    """Why Eq. 6: the wall's 103 Hz contact resonance, fed back through 5 ms of delay."""
    wall = dict(env_k_n_per_m=2000.0, env_d_n_s_per_m=0.1, delay_samples=5, force_lag_s=0.005)
    assert spectral_radius(Loop(gains=Gains(command_lp_hz=0.0), **wall)) > 1.0
    assert spectral_radius(Loop(**wall)) < 0.999


def _free_motion_rms_m(gains: Gains, delay: int) -> float:
    """RMS x_m - x_s on the model, hand intent 1 mm at 1 Hz (after 1 s of start-up)."""
    loop = Loop(gains=gains, delay_samples=delay, force_lag_s=0.005)
    w = 2 * math.pi
    z = simulate(
        loop, np.zeros(state_size(loop)), 3000, lambda t: 1e-3 * math.sin(w * t), lambda t: 1e-3 * w * math.cos(w * t)
    )
    e = (z[:, 0] - z[:, 2])[1000:]
    return float(np.sqrt(np.mean(e**2)))


def _contact_on_the_wall(gains: Gains, delay: int) -> tuple[float, float, float]:
    """Hand intent 0.3 mm into the 2000 N/m wall (the model's origin is the wall's surface):
    after it settles, (F_m + F_s, x_m - x_s, F_m)."""
    loop = Loop(gains=gains, env_k_n_per_m=2000.0, env_d_n_s_per_m=0.1, delay_samples=delay, force_lag_s=0.005)
    z = simulate(loop, np.zeros(state_size(loop)), 3000, lambda t: -0.3e-3 * min(1.0, t / 0.2))
    x_m, v_m, x_s = z[-1, 0], z[-1, 1], z[-1, 2]
    f_m = loop.hand_k_n_per_m * (x_m + 0.3e-3) + loop.hand_d_n_s_per_m * v_m
    return f_m + 2000.0 * x_s, x_m - x_s, f_m


def test_tuned_gains_track_where_the_old_ones_could_not():
    """The issue's goals on the model (5 ms state-to-command, 5 ms force lag): free motion <= 20 um,
    contact x_m - x_s <= 30 um with ~28 mN transmitted; the old beta = 0.5 missed both."""
    assert _free_motion_rms_m(Gains(), 5) < 15e-6
    assert _free_motion_rms_m(OLD_GAINS, 5) > 50e-6
    f_sum, x_err, f_m = _contact_on_the_wall(Gains(), 5)
    assert abs(f_sum) < 0.3e-3 and abs(x_err) < 10e-6 and f_m > 25e-3
    # the old law: the uncancelled half of the force bent the soft position loop instead
    _, x_err_old, f_m_old = _contact_on_the_wall(OLD_GAINS, 3)
    assert abs(x_err_old) > 200e-6 and f_m_old < 5e-3


def test_modal_law_signs():
    g = Gains()
    # master 10 um above the slave: the differential mode pulls the master down, the slave up
    a_m, a_s, a_diff, a_com = modal_accelerations(g, 4.8e-3, 2.51e-3, 0.0, 0.0, 2.50e-3, 0.0, 0.0)
    assert a_diff == pytest.approx(-g.kp_1_s2 * 10e-6) and a_com == 0.0
    assert a_m < 0 < a_s and a_m == pytest.approx(-a_s)
    # the operator presses (F_m > 0, toward x = 0) on a free slave: both move toward x = 0 together
    a_m, a_s, a_diff, a_com = modal_accelerations(g, 4.8e-3, 2.5e-3, 0.0, 0.02, 2.5e-3, 0.0, 0.0)
    assert a_diff == 0.0 and a_m == a_s == pytest.approx(-0.5 * g.kf * 0.02 / 4.8e-3)
    # action = reaction (F_m = -F_s): no common-mode acceleration
    assert modal_accelerations(g, 4.8e-3, 2e-3, 0.0, 0.03, 2e-3, 0.0, -0.03)[3] == 0.0


# ------------------------------------------------------------------------------ bounds
def test_actuator_bound_from_the_calibration():
    a = act(force_max_n=10.0)
    # x(L) = 33.5 L^2 - 1.56 L + 0.0178: at x = 2 mm, dx/dL = -sqrt(1.56^2 - 4*33.5*(0.0178 - 0.002))
    # = -sqrt(0.3164) = -0.5625 m/H; F_max = 4.55/2 * (1/0.5625) * 0.4^2 = 0.6471 N
    assert a.force_mag_max_n(2e-3) == pytest.approx(4.55 / 2 / math.sqrt(0.3164) * 0.16, rel=1e-9)
    assert a.force_mag_max_n(4e-3) < a.force_mag_max_n(1e-3)  # weaker at a wide gap
    assert act().force_mag_max_n(0.5e-3) == 0.3  # the service's force limit caps it
    assert a.spring_n(2e-3) == pytest.approx(0.05)
    with pytest.raises(ClientConfigError, match="mass_kg"):
        act(mass_kg=0.0)


def _active(core: BilateralCore, t0: float = 0.0) -> float:
    """Drive the core through its settle period with good pairs; the time reached."""
    t = t0
    for k in range(int(core.safety.settle_s / 1e-3) + 5):
        t = t0 + k * 1e-3
        for role in ("master", "slave"):
            core.on_state(role, state(t_ns=int(t * 1e9)), t, int(t * 1e9))
    # The slave's last state is still unused: the master's next one completes that pair.
    core.on_state("master", state(t_ns=int(t * 1e9)), t, int(t * 1e9))
    assert core.mode == "active" and not any(c.fresh for c in core.ch.values())
    return t


def test_saturation_is_clipped_and_reported():
    # without Eq. 6's low-pass and the current's step limit, so that one step shows the whole jump
    core = BilateralCore(act(), act(), Gains(command_lp_hz=0.0, current_step_a=0.0))
    t = _active(core)
    steps, sat = core.steps, core.ch["slave"].saturated
    # the master dives at 1.5 m/s while the slave rises at 0.5 m/s (Gains(): K_v = 88/s, D_c = 10/s):
    # a_diff = 88 * 2.0 = 176, a_com = 10 * 1.0 = 10 m/s^2; a_m = 93 asks F_mag = 25 mN - 4.8 g * 93
    # < 0 (impossible: a solenoid cannot push), a_s = -83 asks 25 + 398 mN > the 0.3 N limit
    t += 1e-3
    core.on_state("master", state(v=-1.5, t_ns=int(t * 1e9)), t, int(t * 1e9))
    res = core.on_state("slave", state(v=0.5, t_ns=int(t * 1e9)), t, int(t * 1e9))
    assert core.steps == steps + 1 and res.mode == "active"
    assert res.commands["master"].force_n == 0.0 and core.ch["master"].requested_n < 0
    assert res.commands["slave"].force_n == pytest.approx(core.act["slave"].force_mag_max_n(2.5e-3)) == 0.3
    assert core.ch["slave"].requested_n > res.commands["slave"].force_n
    assert core.ch["slave"].saturated == sat + 1 and core.snapshot()["boards"]["slave"]["saturated"] == sat + 1
    assert core.ch["master"].saturated == 1 and res.mode == "active"  # saturation never trips the loop


def test_current_step_limit_from_off_and_after_a_trip():
    # The live loop (issue 13): started from off, the law asked ~85 mA at once; the board's DC
    # drive stepped, the windows holding the step were LOW_CARRIER, and 3 of them tripped it.
    # Each command may now move the coil current (Eq. 21 inverted at the state's gap) by at most
    # current_step_a from the previous command's: from 0 after off, up to the law's request.
    gains = Gains(command_lp_hz=0.0)
    core = BilateralCore(act(), act(), gains, SafetyConfig(settle_s=0.05))
    a = core.act["slave"]
    t = _active(core)
    x = 2.0e-3  # 1 mm below the spring's rest: the slave's spring alone asks k (x0 - x) = 50 mN
    want_a = a.current_for_force_a(a.spring_n(x), x)
    assert want_a > 20 * gains.current_step_a  # a jump the limit must spread over many commands
    currents = [core.ch["slave"].current_a]
    for _ in range(int(want_a / gains.current_step_a) + 5):
        t += 1e-3
        core.on_state("master", state(x_m=x, t_ns=int(t * 1e9)), t, int(t * 1e9))
        res = core.on_state("slave", state(x_m=x, t_ns=int(t * 1e9)), t, int(t * 1e9))
        assert res.mode == "active"
        currents.append(a.current_for_force_a(res.commands["slave"].force_n, x))
    steps = np.diff(currents)
    assert steps.max() <= gains.current_step_a * (1 + 1e-9) and steps.min() >= 0
    assert currents[-1] == pytest.approx(want_a)  # and it gets there: the limit only spreads it
    assert core.snapshot()["boards"]["slave"]["step_limited"] >= int(want_a / gains.current_step_a) - 1
    # a trip drops the drive: the next start steps up from zero again
    core.on_state("slave", state(flags=0, t_ns=int(t * 1e9)), t, int(t * 1e9))
    for _ in range(2):
        core.on_state("slave", state(flags=0, t_ns=int(t * 1e9)), t, int(t * 1e9))
    assert core.mode == "safe"
    for _ in range(200):
        t += 1e-3
        # after re-arming the first pair completes on the master's state, then on the slave's
        res = core.on_state("master", state(x_m=x, t_ns=int(t * 1e9)), t, int(t * 1e9))
        if "slave" not in res.commands:
            res = core.on_state("slave", state(x_m=x, t_ns=int(t * 1e9)), t, int(t * 1e9))
        if "slave" in res.commands and res.commands["slave"].verb == "force":
            break
    assert core.mode == "active" and res.commands["slave"].verb == "force", core.reason
    assert a.current_for_force_a(res.commands["slave"].force_n, x) == pytest.approx(gains.current_step_a)


def test_command_low_pass_smooths_a_jump_and_restarts_on_recovery():
    """Eq. 6: a step of the law's demand reaches the command over a few periods, not at once; the
    filter starts from the first demand after going active (no transient from an old state)."""
    core = BilateralCore(act(), act(), Gains(current_step_a=0.0))  # Eq. 6 alone
    t = _active(core)
    first = core.ch["master"].sent.force_n  # the first step: the demand itself (equilibrium)
    assert first == pytest.approx(core.act["master"].spring_n(2.5e-3))
    sent = []
    for _ in range(30):  # the master 50 um below the slave from now on: a_diff = +K_p 50 um
        t += 1e-3
        core.on_state("master", state(x_m=2.45e-3, t_ns=int(t * 1e9)), t, int(t * 1e9))
        res = core.on_state("slave", state(t_ns=int(t * 1e9)), t, int(t * 1e9))
        sent.append(res.commands["master"].force_n)
    target = core.act["master"].spring_n(2.45e-3) - 4.8e-3 * 0.5 * core.gains.kp_1_s2 * 50e-6
    assert sent[0] - target > 0.8 * (first - target)  # the first period moves it little
    assert sent[-1] == pytest.approx(target, abs=0.02 * abs(first - target))  # 30 ms: settled
    assert all(b <= a + 1e-12 for a, b in zip(sent, sent[1:]))  # two real poles: no overshoot


def test_a_step_needs_a_new_state_from_both_boards():
    core = BilateralCore(act(), act(), Gains(current_step_a=0.0))  # the law's command, not its ramp
    t = _active(core) + 1e-3
    steps = core.steps
    assert core.on_state("master", state(t_ns=int(t * 1e9)), t, int(t * 1e9)).commands == {}
    assert core.on_state("master", state(t_ns=int(t * 1e9)), t, int(t * 1e9)).commands == {}
    res = core.on_state("slave", state(t_ns=int(t * 1e9)), t, int(t * 1e9))
    assert set(res.commands) == {"master", "slave"} and core.steps == steps + 1
    # in equilibrium (equal positions, no force) the command is the spring's force: k (x0 - x)
    assert res.commands["master"].force_n == pytest.approx(50.0 * 0.5e-3)


# ------------------------------------------------------------------------------ safe state
def test_starting_until_settled():
    core = BilateralCore(act(), act(), safety=SafetyConfig(settle_s=0.2))
    for k in range(150):
        t = k * 1e-3
        for role in ("master", "slave"):
            res = core.on_state(role, state(t_ns=int(t * 1e9)), t, int(t * 1e9))
        assert res.commands == {} and core.mode == "starting"
    _active(core, 0.15)


def test_missing_state_trips_within_its_bound():
    cfg = SafetyConfig()
    core = BilateralCore(act(), act(), safety=cfg)
    t_last = _active(core)
    # the master goes on, the slave falls silent after t_last; poll every poll_period_s
    t = t_last
    while core.mode == "active":
        t += cfg.poll_period_s
        core.on_state("master", state(t_ns=int(t * 1e9)), t, int(t * 1e9))
        res = core.poll(t)
        assert t - t_last <= cfg.trip_bound_s + 1e-9
    assert core.mode == "safe" and "slave" in core.reason and "no state" in core.reason
    assert t - t_last > cfg.max_gap_s - 1e-9
    assert {c.verb for c in core._off().values()} == {"off"}
    assert res.commands == {} or {c.verb for c in res.commands.values()} == {"off"}


def test_trip_sends_off_to_both_and_repeats_it():
    cfg = SafetyConfig()
    core = BilateralCore(act(), act(), safety=cfg)
    t = _active(core)
    res = core.set_online("master", False, t)
    assert res.mode == "safe" and {r: c.verb for r, c in res.commands.items()} == {"master": "off", "slave": "off"}
    assert "offline" in res.reason and core.trips == 1
    assert core.poll(t + 0.05).commands == {}
    assert {c.verb for c in core.poll(t + cfg.off_period_s + 1e-3).commands.values()} == {"off"}


def test_invalid_states_trip_after_max_invalid():
    cfg = SafetyConfig()
    core = BilateralCore(act(), act(), safety=cfg)
    t = _active(core)
    for k in range(1, cfg.max_invalid + 1):
        t += 1e-3
        core.on_state("master", state(t_ns=int(t * 1e9)), t, int(t * 1e9))
        bad = state(flags=int(StateFlags.WARMUP), t_ns=int(t * 1e9)) if k % 2 else state(f=math.nan, t_ns=int(t * 1e9))
        res = core.on_state("slave", bad, t, int(t * 1e9))
        if k < cfg.max_invalid:
            assert core.mode == "active" and all(
                c.verb != "force" or math.isfinite(c.force_n) for c in res.commands.values()
            )
    assert core.mode == "safe" and "invalid" in core.reason and "slave" in core.reason


def test_the_reason_is_the_cause_kept_while_safe(caplog):
    """What follows a trip (the drives' ramp to zero makes LOW_CARRIER windows) restarts the
    settle period but does not replace the cause in the telemetry; the trip is logged once."""
    cfg = SafetyConfig()
    core = BilateralCore(act(), act(), safety=cfg)
    t = _active(core)
    with caplog.at_level("WARNING", logger="solenoid_bilateral"):
        core.set_online("slave", False, t)
        core.set_online("slave", True, t)
        for _ in range(cfg.max_invalid + 2):
            t += 1e-3
            core.on_state("master", state(t_ns=int(t * 1e9)), t, int(t * 1e9))
            core.on_state("slave", state(flags=int(StateFlags.WARMUP), t_ns=int(t * 1e9)), t, int(t * 1e9))
            core.poll(t)
    assert core.mode == "safe" and core.reason == "slave: board offline" and core.trips == 1
    assert [r.getMessage() for r in caplog.records] == ["bilateral loop to safe: slave: board offline"]
    # the invalid states restarted the settle period: good states for settle_s are needed again
    t_good = t
    while core.mode == "safe":
        t += 1e-3
        for role in ("master", "slave"):
            core.on_state(role, state(t_ns=int(t * 1e9)), t, int(t * 1e9))
        core.poll(t)
    assert t - t_good >= cfg.settle_s - 2e-3 and core.reason == "settled"


def test_late_state_trips_on_arrival():
    cfg = SafetyConfig()
    core = BilateralCore(act(), act(), safety=cfg)
    t = _active(core) + 1e-3
    wall = int(t * 1e9)
    core.on_state("master", state(t_ns=wall - int(0.5 * cfg.max_age_s * 1e9)), t, wall)
    assert core.mode == "active"
    res = core.on_state("slave", state(t_ns=wall - int(1.5 * cfg.max_age_s * 1e9)), t, wall)
    assert res.mode == "safe" and "old on arrival" in res.reason


def test_service_gone_is_both_offline_or_silence():
    core = BilateralCore(act(), act())
    t = _active(core)
    core.set_online("master", False, t)
    core.set_online("slave", False, t)
    assert core.mode == "safe" and core.trips == 1
    # tokens back and states flowing again: recovers only after settle_s of good states
    for role in ("master", "slave"):
        core.set_online(role, True, t)
    t_back = t
    while core.mode == "safe":
        t += 1e-3
        for role in ("master", "slave"):
            core.on_state(role, state(t_ns=int(t * 1e9)), t, int(t * 1e9))
        assert t - t_back < core.safety.settle_s + 0.01
    assert t - t_back >= core.safety.settle_s - 1e-3 and core.reason == "settled"


def test_recovery_only_when_told_with_settle_zero():
    core = BilateralCore(act(), act(), safety=SafetyConfig(settle_s=0.0))
    for k in range(3000):
        t = k * 1e-3
        for role in ("master", "slave"):
            core.on_state(role, state(t_ns=int(t * 1e9)), t, int(t * 1e9))
    assert core.mode == "starting"
    core.rearm()
    t += 1e-3
    core.on_state("master", state(t_ns=int(t * 1e9)), t, int(t * 1e9))
    assert core.mode == "active" and core.reason == "told to recover"


def test_gains_file(tmp_path):
    p = tmp_path / "g.toml"
    p.write_text("[gains]\nkf = 0.5\n[safety]\nmax_gap_s = 0.02\n")
    g, s = load_gains_file(p)
    assert g.kf == 0.5 and g.kp_1_s2 == Gains().kp_1_s2 and s.max_gap_s == 0.02
    p.write_text("[gains]\nkq = 1\n")
    with pytest.raises(ClientConfigError, match="kq"):
        load_gains_file(p)
    p.write_text("[gains]\nkf = -1\n")
    with pytest.raises(ClientConfigError, match="kf"):
        load_gains_file(p)
