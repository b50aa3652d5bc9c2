"""The README's vcan-free quick start, run as written (a documented command no test runs is broken).

The shell block under "Without vcan" is taken from README.md itself and run with bash. Two lines
are dropped because the test already stands where they lead: ``make venv`` (the suite runs from
the venv) and ``tools/in-netns bash`` (the suite already runs inside that namespace). Everything
else, sim, service config, service, monitor, controller and the final ``kill``, runs verbatim (only
the monitor's and the controller's dwell times shortened, SHORTENED), from
the repository root, so a README edit that breaks a command breaks this test. The monitor's
dwell is a reader's; the test ends it (SIGINT, which the monitor takes as a clean stop) as soon as
it printed its line for the board, the one thing the test needs from it; its shortened
``--duration`` stays the bound.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import threading
from pathlib import Path

import psutil
import pytest

REPO = Path(__file__).resolve().parents[2]
README = REPO / "README.md"
SKIPPED = ("make venv", "tools/in-netns bash")
SHORTENED = {"--duration 40": "--duration 25", "--hold 10": "--hold 4"}
#: the monitor's --plain line for the board (solenoid_service.tools.monitor COLUMNS: board first)
MONITOR_LINE = re.compile(r"^board=sn100001\s")


def quickstart_block() -> str:
    text = README.read_text()
    head = text.index("### Without vcan")
    m = re.search(r"```sh\n(.*?)```", text[head:], flags=re.S)
    assert m, "README: no sh block under 'Without vcan'"
    return m.group(1)


def test_block_is_what_the_test_expects():
    block = quickstart_block()
    for needle in (
        "solenoid-sim -i udp_multicast",
        "hop_limit",
        "solenoid-service --config",
        "solenoid-monitor",
        "examples/command_current.py",
        "kill ",
    ):
        assert needle in block, f"README quick start lost {needle!r}: update this test with it"


@pytest.mark.slow
def test_vcan_free_quick_start_runs_as_written(tmp_path):
    lines = [ln for ln in quickstart_block().splitlines() if not ln.strip().startswith(SKIPPED)]
    # The block's two dwell times, shortened (each asserted present once, so the README's commands
    # still run as written otherwise): 40 s of monitor and 10 s of holding are for a reader to watch;
    # the assertions need one board line and one accepted command. 25 s keeps room for a cold start.
    text = "\n".join(lines)
    for old, new in SHORTENED.items():
        assert text.count(old) == 1, f"README quick start: expected {old!r} once; update SHORTENED"
        text = text.replace(old, new)
    lines = text.splitlines()
    script = tmp_path / "quickstart.sh"
    # No `set -e`: a failing step must not skip the block's final kill and leave its background jobs
    # running; `wait` then lets the script end only when both jobs have exited.
    script.write_text("\n".join(lines) + "\nwait\n")
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen(
        ["bash", str(script)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
        start_new_session=True,
    )
    lines_out: list[str] = []

    def read() -> None:
        # the monitor's dwell is for a reader: once it printed the board's line, end it (SIGINT is
        # its clean stop, exit 0) and the block goes on as written, to the controller and the kill
        stopped = False
        for ln in p.stdout:
            lines_out.append(ln)
            if not stopped and MONITOR_LINE.match(ln):
                stopped = _interrupt_monitor(p.pid)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        # the block's own durations (as shortened): monitor up to 25 s, controller 4 s; the rest is start-up
        p.wait(timeout=240)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)  # the session is ours alone (start_new_session)
        p.wait()
        reader.join(10)
        pytest.fail("quick start did not finish within 240 s:\n" + "".join(lines_out)[-4000:])
    reader.join(30)
    out = "".join(lines_out)
    assert p.returncode == 0, out[-4000:]
    assert "sn100001" in out, out[-4000:]  # the monitor saw the board
    assert any(MONITOR_LINE.match(ln) for ln in out.splitlines()), out[-4000:]
    # The controller's command went through: accepted and held to the end, or accepted and then
    # stopped because the board went offline (a starved simulator on a loaded 2-core box falls
    # seconds behind and the service reports the silence honestly; the drive then stops, by design).
    held = re.search(r"^accepted:", out, flags=re.M)
    lost = re.search(r"holding current stopped: board sn100001 is not online", out)
    assert held or lost, out[-4000:]
    assert "Traceback" not in out, out[-4000:]


def _interrupt_monitor(script_pid: int) -> bool:
    """SIGINT to the block's solenoid-monitor (a child of the test's own bash, by its PID)."""
    try:
        kids = psutil.Process(script_pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return False
    for k in kids:
        try:
            if any(a.endswith("solenoid-monitor") for a in k.cmdline()):
                k.send_signal(signal.SIGINT)
                return True
        except psutil.NoSuchProcess:
            continue
    return False
