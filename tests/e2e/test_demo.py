"""`make demo` runs examples/demo.py: keep it working and keep its figures honest.

The demo runs as a subprocess, exactly as ``make demo`` runs it. The test waits for its
readiness line (first valid estimate) with a generous bound, then for the measurement of a few
seconds of *board* time, so a busy CI machine makes it slower but not wrong. The checks are
on what a user reads: the side-by-side table (the shipped calibration clearly beats the INFO
one on position; the weight reads 39.2 mN against the window-averaged truth), the counts, and
the PNG's series (time never runs backwards).
"""

import os
import re
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "examples" / "demo.py"
WEIGHT_MN = 4.00 * 9.80665  # 4.00 g -> 39.23 mN


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Lines:
    """Collects a process's stdout lines in a thread, so waiting for one never blocks on a pipe."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self._t = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._t.start()

    def _read(self, proc) -> None:
        for line in proc.stdout:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()

    def wait_for(self, prefix: str, timeout_s: float) -> str | None:
        with self._cond:
            self._cond.wait_for(lambda: any(ln.startswith(prefix) for ln in self.lines), timeout_s)
            return next((ln for ln in self.lines if ln.startswith(prefix)), None)

    def text(self) -> str:
        self._t.join(5.0)
        with self._cond:
            return "\n".join(self.lines)


def row(text: str, label: str) -> list[float]:
    """The numbers of one table row (both columns), e.g. ``position RMS error  11.3 um  33.0 um``."""
    line = next(ln for ln in text.splitlines() if ln.startswith(label))
    return [float(v) for v in re.findall(r"-?\d+(?:\.\d+)?", line[len(label) :])]


@pytest.mark.slow
def test_demo_short_run(tmp_path):
    png = tmp_path / "demo.png"
    cmd = [sys.executable, str(DEMO), "--duration", "6", "--plain", "--out", str(png), "--port", str(free_port())]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    try:
        out = Lines(proc)
        # readiness, not a fixed time: the first run compiles numba kernels, a busy host is slower
        ready = out.wait_for("ready:", 240.0)
        assert ready is not None, out.text()
        proc.wait(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    text = out.text()
    assert proc.returncode == 0, text
    # the simulator's timing is always reported, kept up or not
    assert re.search(r"^simulator (kept up|FELL BEHIND)", text, re.M), text

    measured_s = float(re.search(r"^(\d+\.\d) s of board time from the first valid estimate", text, re.M).group(1))
    assert measured_s >= 5.9, text
    expected_live, received_live, expected_info, received_info = row(text, "estimates expected / received")
    # one estimate per carrier cycle (1 kHz) over the measured board time
    assert abs(expected_live - 1000 * measured_s) < 0.02 * expected_live
    assert expected_info == expected_live
    assert received_info >= 0.95 * expected_info, text  # the replay sees every recorded frame
    assert 0.5 * expected_live <= received_live <= expected_live, text  # Zenoh may drop some, never invent
    valid_cal, valid_info = row(text, "VALID share")
    assert valid_cal > 50 and valid_info > 50, text

    x_cal, x_info = row(text, "position RMS error")
    assert x_cal < 0.6 * x_info, text  # the shipped calibration beats the plug-and-play INFO one
    assert x_cal < 25, text  # µm, the paper's figure is ~30 µm with its own calibration
    f_on_cal, f_on_true, f_on_info, _ = row(text, "force, weight on (true)")
    # the truth averaged over each estimate's window is the weight: the carrier's ripple, sampled
    # at one phase, read ~33 mN
    assert abs(f_on_true - WEIGHT_MN) < 1.0, text
    assert abs(f_on_cal - f_on_true) < 3.0, text
    f_off_cal, f_off_true, _, _ = row(text, "force, weight off (true)")
    assert abs(f_off_true) < 1.0 and abs(f_off_cal - f_off_true) < 3.0, text
    f_plateau_cal, _ = row(text, "force RMS error, plateaus")
    assert f_plateau_cal < 5.0, text

    assert png.stat().st_size > 20_000
    with np.load(png.with_suffix(".npz")) as z:
        for key in ("truth_t_s", "calibrated_t_s", "info_t_s"):
            t = z[key]
            assert t.size > 1000, key
            assert np.all(np.diff(t) > 0), f"{key}: time runs backwards or repeats"


def test_demo_calibration_is_the_demo_boards():
    """The shipped file is the tool's output for the demo's board (serial 100001), loadable as is."""
    from solenoid_service.estimate.calfile import load_calibration

    sys.path.insert(0, str(ROOT / "examples"))
    try:
        import demo
    finally:
        sys.path.pop(0)
    cal_file = ROOT / "examples" / "calibration" / "demo-board.toml"
    assert demo.CALIBRATION == cal_file
    text = cal_file.read_text()
    assert f"board sn{demo.SERIAL}" in text and "solenoid-calibrate" in text
    cal = load_calibration(cal_file)
    assert cal.position.kind == "surface"


@pytest.mark.skipif(
    os.environ.get("SOLENOID_REALTIME_TESTS") != "1",
    reason="the bilateral loop needs ~1.2 idle cores in real time: SOLENOID_REALTIME_TESTS=1",
)
def test_demo_bilateral_short_run(tmp_path):
    """``make demo DEMO_ARGS=--bilateral``: two boards, the service and the controller in one process."""
    png = tmp_path / "bilateral.png"
    cmd = [
        sys.executable,
        str(DEMO),
        "--bilateral",
        "--duration",
        "6",
        "--plain",
        "--out",
        str(png),
        "--port",
        str(free_port()),
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    try:
        out = Lines(proc)
        assert out.wait_for("ready:", 240.0) is not None, out.text()
        proc.wait(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    text = out.text()
    assert proc.returncode == 0, text
    assert re.search(r"^simulator (kept up|FELL BEHIND)", text, re.M), text
    m = re.search(r"^controller: mode (\w+), (\d+) steps, (\d+) trips", text, re.M)
    assert m, text
    # 6 s at the 1 kHz estimate rate, less the 1 s settle: thousands of steps, never a trip
    assert int(m.group(2)) > 2000 and int(m.group(3)) == 0, text
    free_pct, x_free, contact_pct, f_sum, x_contact = (
        float(v)
        for v in re.search(
            r"free air \((\d+) %.*RMS x_m - x_s (\S+) um; contact \((\d+) %\): RMS F_m \+ F_s (\S+) mN, "
            r"RMS x_m - x_s (\S+) um",
            text,
        ).groups()
    )
    assert free_pct > 10 and contact_pct > 10, text  # the 1 mm sine crosses the object's surface
    # loose (3x the goals, as the cross-process e2e test): the bench holds the tight figures
    assert x_free < 60 and f_sum < 9 and x_contact < 90, text
    assert png.stat().st_size > 20_000
    with np.load(png.with_suffix(".npz")) as z:
        assert np.all(np.diff(z["t_s"]) > 0)
