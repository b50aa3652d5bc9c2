"""solenoid-sim --record FILE writes the raw CAN traffic, and the service replays it."""

import subprocess
import sys

import can
import pytest

from solenoid_protocol import MessageType, split_arbitration_id


@pytest.mark.slow
# python-can picks the writer by suffix; the binary .blf runs in `make test`, the text .log is
# `long` (make test-long): the same simulator run, a cold subprocess each.
@pytest.mark.parametrize("suffix", [pytest.param(".log", marks=pytest.mark.long), ".blf"])
def test_sim_records_its_traffic(tmp_path, suffix):
    rec = tmp_path / f"sim{suffix}"
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "solenoid_sim",
            "-i",
            "virtual",
            "-c",
            "rec",
            "--fast",
            "--duration",
            "0.5",
            "--autostream",
            "--drive",
            "current:0.05",
            "--no-truth",
            "--record",
            str(rec),
        ],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert p.returncode == 0, p.stdout + p.stderr
    kinds = {}
    for m in can.LogReader(str(rec)):
        t, _ = split_arbitration_id(m.arbitration_id)
        kinds[t] = kinds.get(t, 0) + 1
    # 0.5 s at 20 kS/s = 500 SAMPLES frames (minus boot), a heartbeat every 100 ms
    assert kinds.get(MessageType.SAMPLES, 0) > 400 and kinds.get(MessageType.STATUS, 0) >= 4
