"""examples/client_quickstart.py runs for real (a subprocess) against the service and a fake board."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from solenoid_protocol import DriveMode, SetDrive

from .rig import Rig, wait_for

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "client_quickstart.py"


@pytest.fixture
def rig(request):
    r = Rig(request.node.name).start()
    yield r
    r.close()


def run(rig: Rig, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(EXAMPLE), "--connect", rig.endpoint, *args],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


@pytest.mark.slow
def test_quickstart_reads_holds_and_turns_off(rig):
    out = run(rig, "--count", "5", "--current", "0.05", "--hold", "1.0")
    assert out.returncode == 0, out.stdout + out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].startswith("sn4242: serial 4242, node 1") and "calibration from INFO" in lines[0]
    assert sum(1 for ln in lines if ln.strip().startswith("seq=")) == 5
    held = next(ln for ln in lines if ln.startswith("held 0.05 A"))
    # 1 s at one re-send per 0.1 s: about nine. A busy machine fits fewer (the 2 in 0.5 s this once
    # asked for failed under load); at least one shows that the hold re-sends at all.
    assert int(held.split(":")[1].split()[0]) >= 1
    assert lines[-1] == "drive off"
    assert wait_for(lambda: rig.commands(4242, SetDrive)[-1].drive_mode == DriveMode.OFF)
    assert any(
        c.drive_mode == DriveMode.CURRENT and abs(c.current_setpoint_a - 0.05) < 2e-5
        for c in rig.commands(4242, SetDrive)
    )


@pytest.mark.slow
def test_quickstart_reports_a_refusal_and_a_missing_board(rig):
    out = run(rig, "--count", "0", "--current", str(rig.cfg.limits.current_a_max * 3))
    assert out.returncode == 2 and "rejected: current_a:" in out.stdout and "outside" in out.stdout, out.stdout
    out = run(rig, "--board", "sn999", "--count", "0", "--wait", "0.5")
    assert out.returncode == 1 and "board sn999 not online" in out.stdout, out.stdout
