"""``solenoid-calibrate --self`` end to end against the simulated DS-05A and TAU0730, loopback only,
no reference.

The tool runs with no reference sensor (the rig's truth channel is only read by the checks here).
The check holds positions that were no calibration point, never with the positioner's prescribed
position: the free mover at its DC equilibria at currents between and above the release currents,
and the mover held on the closed stop by currents the tool never used. The errors are against the
simulator's truth, through the service running with the written file (``static_errors``).
"""

import re
import time
from pathlib import Path

import numpy as np
import pytest

from solenoid_service.estimate.calfile import load_calibration
from solenoid_service.estimate.models import TableCalibration
from solenoid_service.tools.calibrate.selfcal import RELEASE_FACTORS

from .test_calibrate_sim import Rig, rms, static_errors

# Each profile: ~10 s of drive, the fit (10 s at load ~16), the static check (~10 s) and the
# simulator catching up. The module took 117 s at load ~16 and 94 s at load ~10 on the 2-core
# box, over the ~90 s a test may take in `make test`, so it is a `long` test (tests/conftest.py):
# `make test-long` runs it, and so does its own older switch alone:
# SOLENOID_SELFCAL_SIM_TESTS=1 make test PYTEST_ARGS=tests/service_calibrate/test_selfcal_sim.py
pytestmark = [
    pytest.mark.long(env="SOLENOID_SELFCAL_SIM_TESTS"),
    pytest.mark.slow,
    pytest.mark.timeout(900),
]

#: Free equilibria as fractions of the pull-in current INFO predicts (the releases were at
#: 0.15-0.3 of it); the closed stop is held by currents midway between the tool's first two and
#: last two contact currents (the first pulls the mover in again, the second keeps it there).
FREE = (0.21, 0.36, 0.54, 0.68, 0.82)


@pytest.fixture(scope="module", params=["ds05a", "tau0730"])
def self_run(request, tmp_path_factory):
    tmp: Path = tmp_path_factory.mktemp(f"selfcal-{request.param}")
    rig = Rig(tmp, profile=request.param)
    try:
        cfg = rig.service_config("self1")
        out, plot = tmp / "self.toml", tmp / "self.png"
        rc, stdout, stderr = rig.calibrate(
            "--config", str(cfg), "--self", "--online-timeout-s", "300", "--out", str(out), "--plot", str(plot)
        )
        yield {
            "rig": rig,
            "rc": rc,
            "stdout": stdout,
            "stderr": stderr,
            "out": out,
            "plot": plot,
            "profile": request.param,
        }
    finally:
        rig.close()


def test_self_calibration_writes_a_table_over_the_stroke(self_run):
    assert self_run["rc"] == 0, self_run["stderr"] + self_run["stdout"]
    cal = load_calibration(self_run["out"])
    assert isinstance(cal.position, TableCalibration)
    lo, hi = cal.position.position_range_m(0.0)
    assert lo <= 0.0 and hi >= cal.stroke_max_m  # the whole stroke, which a DC sweep cannot reach
    assert "self-calibration (no reference)" in cal.description
    out = self_run["stdout"]
    assert re.search(r"step  1/[45] closed stop", out) and "release" in out and "residual" in out
    assert self_run["plot"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    fit_s = float(re.search(r"fitted in ([0-9.]+) s", out).group(1))
    print(f"\n--self on {self_run['profile']}: fit {fit_s:.1f} s")
    assert fit_s < 120.0  # "well under a minute" on a quiet box; this bound holds on a loaded one


def test_static_positions_that_were_no_calibration_points(self_run):
    assert self_run["rc"] == 0, self_run["stderr"] + self_run["stdout"]
    releases = re.search(r"releases to ([0-9, ]+) mA", self_run["stdout"]).group(1)
    i_pull = max(float(v) for v in releases.split(",")) * 1e-3 / RELEASE_FACTORS[-1]
    stops = re.search(r"closed stop at ([0-9, ]+) mA", self_run["stdout"]).group(1)
    c = [float(v) * 1e-3 for v in stops.split(",")]
    free = [f * i_pull for f in FREE]
    held = [0.5 * (c[0] + c[1]), 0.5 * (c[-2] + c[-1])]
    assert not set(held) & set(c)  # currents the calibration never used
    # The fit ran in this process and held the GIL: the wall-clock-paced simulator may be behind.
    rig = self_run["rig"]
    assert rig.runner.wait_until(lambda r: r.t0_ns + r.t_s * 1e9 >= time.time_ns() - 0.2e9, 300)
    res = static_errors(rig, self_run["out"], free + held)
    err, info = res["file_m"], res["info_m"]
    x_true = np.array([r["x_true_m"] for r in res["rows"]])
    print(
        f"\n--self static error on {self_run['profile']} [um] (x_true mm): "
        + ", ".join(
            f"{r['current_a'] * 1e3:.0f} mA ({x * 1e3:.3f}): {e * 1e6:+.1f} (INFO {i * 1e6:+.0f})"
            for r, x, e, i in zip(res["rows"], x_true, err, info)
        )
        + f"; RMS free {rms(err[: len(free)]) * 1e6:.1f}, held {rms(err[len(free) :]) * 1e6:.1f}, "
        f"INFO {rms(info) * 1e6:.1f}"
    )
    assert all(r["n"] > 100 for r in res["rows"])
    assert np.all(x_true[: len(free)] > 0.3e-3)  # free: off the closed stop
    assert np.all(x_true[len(free) :] < 1e-6)  # on the closed stop
    assert rms(err[: len(free)]) <= 20e-6  # the bar
    assert rms(err[len(free) :]) <= 30e-6  # currents the calibration never used
    assert rms(err) * 2 < rms(info)
