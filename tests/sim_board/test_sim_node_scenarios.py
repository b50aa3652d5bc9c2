"""``solenoid-sim --node-scenario``: one scenario per board in one process on one bus (a bilateral
pair: the operator's hand on node 1, an environment on node 2)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

ENV = {k: v for k, v in {**os.environ, "PYTHONUNBUFFERED": "1"}.items() if not k.startswith("CAN_")}


def run_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "solenoid_sim", *args], capture_output=True, text=True, timeout=timeout, env=ENV
    )


@pytest.mark.slow
def test_each_node_runs_its_own_scenario(tmp_path):
    path = tmp_path / "truth.npz"
    r = run_cli(
        "-i",
        "virtual",
        "-c",
        "node-scen",
        "--fast",
        "--duration",
        "0.4",
        "--no-truth",
        "--truth-file",
        str(path),
        "--nodes",
        "1,2",
        "--node-scenario",
        "1=hand_press",
        "--node-scenario",
        "2=free",
        "--log-level",
        "WARNING",
    )
    assert r.returncode == 0, r.stderr
    from solenoid_sim.truth import load_truth_file

    data = load_truth_file(path)
    hand, free = data["sn100001"]["force_ext_n"][-2000:], data["sn100002"]["force_ext_n"][-2000:]
    # Drive off, before the press (start_s = 1 s) the hand rests at x_d = 2.5 mm against the 50 N/m
    # spring (rest gap 3 mm): x = (100*2.5 + 50*3)/150 = 2.667 mm and F = 100 N/m * 0.167 mm = 16.7 mN
    # (a few mN less where the excitation's mean magnetic pull lowers the mover).
    assert 0.010 < hand.mean() < 0.020
    assert abs(free).max() < 1e-9


@pytest.mark.slow
def test_node_scenario_for_an_unknown_node_is_refused():
    r = run_cli("-i", "virtual", "--nodes", "1,2", "--node-scenario", "3=wall")
    assert r.returncode == 2 and "--node-scenario" in r.stderr and len(r.stderr.strip().splitlines()) == 1
