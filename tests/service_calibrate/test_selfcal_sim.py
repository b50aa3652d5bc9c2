"""``solenoid-calibrate --self`` end to end against the simulated DS-05A and TAU0730, loopback only,
no reference.

The tool runs with no reference sensor (the rig's truth channel is only read by the checks here).
The check holds positions that were no calibration point, never with the positioner's prescribed
position: the free mover at its DC equilibria at currents between and above the release currents,
and the mover held on the closed stop by currents the tool never used. The errors are against the
simulator's truth, through the service running with the written file (``static_errors``).
"""

import os
import re
from pathlib import Path

import numpy as np
import pytest

from solenoid_service.estimate.calfile import load_calibration
from solenoid_service.estimate.models import TableCalibration
from solenoid_service.tools.calibrate.selfcal import RELEASE_FACTORS

from .test_calibrate_sim import Rig, rms, static_errors

# Each profile: ~10 s of drive, the fit, and the static check (~10 s). The whole module takes
# about TIME on a quiet 2-core box; it runs in `make test` only when asked:
# SOLENOID_SELFCAL_SIM_TESTS=1 make test PYTEST_ARGS=tests/service_calibrate/test_selfcal_sim.py
pytestmark = [
    pytest.mark.skipif(
        os.environ.get("SOLENOID_SELFCAL_SIM_TESTS") != "1",
        reason="--self on the simulator (two profiles, ~TIME); SOLENOID_SELFCAL_SIM_TESTS=1 runs it",
    ),
    pytest.mark.slow,
    pytest.mark.timeout(900),
]

#: Free equilibria as fractions of the pull-in current INFO predicts (the releases were at
#: 0.15-0.3 of it), and the closed stop held by currents between the tool's contact currents
#: (1.15-2.0 of it).
FREE = (0.21, 0.36, 0.54, 0.68, 0.82)
HELD = (1.37, 1.62)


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
    assert "step  1/5 closed stop" in out and "release" in out and "residual" in out
    assert self_run["plot"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    fit_s = float(re.search(r"fitted in ([0-9.]+) s", out).group(1))
    print(f"\n--self on {self_run['profile']}: fit {fit_s:.1f} s")
    assert fit_s < 120.0  # "well under a minute" on a quiet box; this bound holds on a loaded one


def test_static_positions_that_were_no_calibration_points(self_run):
    assert self_run["rc"] == 0, self_run["stderr"] + self_run["stdout"]
    releases = re.search(r"releases to ([0-9, ]+) mA", self_run["stdout"]).group(1)
    i_pull = max(float(v) for v in releases.split(",")) * 1e-3 / RELEASE_FACTORS[-1]
    free = [f * i_pull for f in FREE]
    held = [f * i_pull for f in HELD]
    res = static_errors(self_run["rig"], self_run["out"], free + held)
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
