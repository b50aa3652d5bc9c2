"""The ``bilateral`` row's bookkeeping on synthetic runs (no processes): figures from known truth,
invalid runs reported as not measurable with their reason, and the row giving up on a machine
that does not run the loop in real time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from solenoid_bench import bilateral as bl

T0 = 10**18  # a CLOCK_REALTIME-like origin, ns


def _truth(x, f, fs_hz=1000.0):
    t = T0 + (np.arange(x.size) * 1e9 / fs_hz).astype(np.int64)
    return {"t_ns": t, "position_m": x, "force_ext_n": f, "current_a": np.zeros(x.size)}


def _states(tr):
    return {"t_ns": tr["t_ns"][::5], "position_m": tr["position_m"][::5], "force_ext_n": tr["force_ext_n"][::5]}


TELEMETRY = [
    {
        "mode": "active",
        "rx_ns": T0,
        "window": {
            "steps": 20,
            "state_age_s": {"p50": 0.004, "p99": 0.007, "max": 0.009},
            "loop_s": {"p50": 0.001, "p99": 0.002, "max": 0.003},
        },
    }
]


class FakeRuns:
    """Stands in for run_case: truth built so each figure has a known answer."""

    def __init__(self, valid=True):
        self.valid = valid
        self.calls = []

    def __call__(self, workdir, name, master, slave, duration, port, bus, controller_args=(), timing=False, **_):
        self.calls.append(name)
        if not self.valid:
            return bl.RunResult(name, {}, {}, [], 0, valid=False, invalid_reason="simulator late: 900 ms")
        n = int(duration * 1000)
        t = np.arange(n) / 1000.0
        x_m = 2.5e-3 + 1e-3 * np.sin(2 * np.pi * t)
        f_m = np.zeros(n)
        f_s = np.zeros(n)
        x_s = x_m - 10e-6 * np.sin(2 * np.pi * t)  # RMS 7.07 um
        if name.startswith("contact"):
            f_m = np.full(n, 0.028)
            f_s = -0.028 + 2e-3 * np.sin(2 * np.pi * 3 * t)  # RMS of the sum 1.41 mN
        if name.startswith("delay_10"):
            x_s = x_s + 20e-6 * np.sin(2 * np.pi * 50 * t)  # a 50 Hz oscillation, RMS 14 um
        if name.startswith("soft_"):
            f = float(name.split("_")[1])
            f_m = 0.02 + 0.01 * np.sin(2 * np.pi * f * t)
            f_s = -(0.02 + 0.008 * np.sin(2 * np.pi * f * t - math.radians(30)))
        truth = {"master": _truth(x_m, f_m), "slave": _truth(x_s, f_s)}
        stages = {"command_to_can": np.full(50, 1.5), "can_to_current": np.full(8, 0.4)}
        r = bl.RunResult(name, truth, {k: _states(v) for k, v in truth.items()}, TELEMETRY, T0, stages_ms=stages)
        r.lateness_s = {"p50": 0.0, "p99": 0.001, "max": 0.002}
        return r


def test_row_figures_from_known_truth(tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    fake = FakeRuns()
    monkeypatch.setattr(bl, "run_case", fake)
    res = bl.row(tmp_path, tmp_path / "work", short=True, log=lambda *_: None)
    goals = {g["row"]: g for g in res.goals}
    free = goals["free motion: RMS true x_m - x_s"]
    assert free["measured"] == pytest.approx(10 / math.sqrt(2), rel=0.02) and free["met"] is True
    con = goals["contact (2000 N/m wall): RMS true F_m + F_s"]
    assert con["measured"] == pytest.approx(2 / math.sqrt(2), rel=0.02) and con["met"] is True
    stab = goals["stability with 0/2/5/10 ms injected one-way delay"]
    assert stab["measured"] == 10 and stab["met"] is False
    soft = [f for f in res.figures if f["name"] == "soft_force_transfer"]
    assert [f["frequency_hz"] for f in soft] == [1.0, 5.0]
    for f in soft:
        assert f["value"]["ratio"] == pytest.approx(0.8, rel=0.02)
        assert f["value"]["phase_deg"] == pytest.approx(-30.0, abs=1.0)
    timing = {f["name"]: f["value"] for f in res.figures if f["name"].startswith("timing_")}
    assert timing["timing_command_to_can"]["p50"] == pytest.approx(1.5e-3)
    assert timing["timing_state_age_s"]["max"] == pytest.approx(0.009)
    for png in ("fig_bilateral_free.png", "fig_bilateral_contact.png", "fig_bilateral_soft.png"):
        assert (tmp_path / png).stat().st_size > 1000
    assert res.settings["stream_rate_sps"] == bl.STREAM_RATE_SPS


def test_invalid_runs_are_not_measurable_and_the_row_gives_up(tmp_path, monkeypatch):
    fake = FakeRuns(valid=False)
    monkeypatch.setattr(bl, "run_case", fake)
    res = bl.row(tmp_path, tmp_path / "work", short=True, log=lambda *_: None)
    for g in res.goals:
        assert g["met"] is None and g["measured"] is None, g
        assert "invalid" in g["limited_by"] or "measured only" in g["limited_by"], g
    # free is tried twice, contact once: then the row stops starting processes
    assert len(fake.calls) == bl.GIVE_UP_AFTER
    skipped = [f for f in res.figures if f["name"] == "run" and f["attempt"] == 0]
    assert skipped and all("not run" in f["invalid_reason"] for f in skipped)
    assert not res.pngs


def test_the_window_waits_for_a_steady_active_streak_and_counts_the_trips_before_it():
    modes = ["starting", "active", "active", "safe", "safe", "active", "safe", "active", "active", "active"]
    tel = [{"mode": m, "rx_ns": T0 + k * 10**7, "reason": f"r{k}"} for k, m in enumerate(modes)]
    assert bl.active_streak_start(tel) == T0 + 7 * 10**7  # the current run of active records
    assert bl.active_streak_start(tel[:7]) is None  # the newest is not active
    assert bl.startup_trips(tel) == ["r3", "r6"]  # each trip once, not each safe record
    assert bl.startup_trips(tel[:3]) == [] and bl.active_streak_start([]) is None


def test_estimate_split_tells_the_estimates_error_from_the_controls():
    n = 4000
    t = np.arange(n) / 1000.0
    x = 2.0e-3 + 1e-3 * np.sin(2 * np.pi * t)
    truth = {"master": _truth(x, np.zeros(n)), "slave": _truth(x - 5e-6, np.zeros(n))}
    states = {k: _states(v) for k, v in truth.items()}
    states["master"]["position_m"] = states["master"]["position_m"] + 30e-6  # a biased estimate
    states["slave"]["position_m"] = states["slave"]["position_m"] + 5e-6 + 30e-6  # tracks it exactly
    r = bl.RunResult("free", truth, states, TELEMETRY, T0)
    g = bl.on_grid(r, ["position_m", "force_ext_n"])
    sp = bl.estimate_split(r, g)
    # the controller's own error is nil; the true 5 um error and the 30 um biases are the estimates'
    assert sp["estimated_error"] < 1e-6
    assert sp["master_estimate_error"] == pytest.approx(30e-6, rel=0.05)
    assert sp["slave_estimate_error"] == pytest.approx(35e-6, rel=0.05)
    assert "estimated x_m - x_s" in bl._split_text(sp, 1e6, "um")
