"""The figure script runs (as the documented command does) and the plant is fast enough."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from solenoid_sim import Hardware, load_profile, load_scenario

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_bench_script_draws_fig4_and_fig5(tmp_path):
    out = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "bench_plant.py"), "--figures", "--no-bench", "--out-dir", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    for name in ("fig4_inductance.png", "fig5_magnetic_force.png"):
        png = tmp_path / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert png.stat().st_size > 20_000  # axes, two curves, legend: not an empty canvas
    data = json.loads((tmp_path / "fig_data.json").read_text())
    # Fig. 4: the simulated LCR meter within 3 % of the paper's quadratic, not identical to it
    assert 0.003 < data["fig4"]["max_abs_deviation"] <= 0.03
    # Fig. 5: equilibria without friction on the paper's curve within 3 % above 0.05 A
    paper = data["fig5"]["paper"]
    sim = data["fig5"]["no_friction"]
    i = np.array(sim["current_a"])
    f_paper = np.interp(i, paper["current_a"], paper["elastic_force_n"])
    big = i > 0.05
    np.testing.assert_allclose(np.array(sim["elastic_force_n"])[big], f_paper[big], rtol=0.03)
    assert "fig4 max" in out.stdout


@pytest.mark.slow
def test_one_hardware_runs_well_above_real_time():
    """The issue needs >= 20x real time for a board with its firmware; the plant alone, with every
    non-ideality on, in 10 ms blocks: best of three 0.5 s runs (CPU time, so other load on the
    machine does not fail it)."""
    prof = load_profile()
    sc = load_scenario("free")
    hw = Hardware(prof, seed=1)
    n_dac = 500
    v = 1.6 + 3.0 * np.sin(2 * np.pi * 1000.0 * np.arange(n_dac) * hw.dac_period_s)
    hw.step(v)
    best = float("inf")
    for _ in range(3):
        t0 = time.process_time()
        for _ in range(50):  # 50 x 10 ms
            hw.step(v, sc.external(hw.sample_times_s(4 * n_dac)))
        best = min(best, time.process_time() - t0)
    assert 0.5 / best > 20.0
