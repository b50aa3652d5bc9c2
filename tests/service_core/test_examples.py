"""The README's examples run for real against a service (and a fake board) on loopback."""

import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from solenoid_service.config import parse_config
from solenoid_service.runtime.service import Service

from .fakeboard import FakeBoard
from .test_service_fakeboard import wait_for

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


@pytest.mark.slow
def test_subscribe_and_command_examples():
    chan = "examples"
    board_bus = can.Bus(interface="virtual", channel=chan)
    svc_bus = can.Bus(interface="virtual", channel=chan)
    cfg = parse_config(
        {"can": [{"interface": "virtual", "channel": chan}], "zenoh": {"listen": ["tcp/127.0.0.1:17497"]}}
    )
    with Service(cfg, buses=[svc_bus]) as svc:
        board = FakeBoard(board_bus)
        board.status()
        assert wait_for(lambda: svc.sessions and next(iter(svc.sessions.values())).ready, step=board.poll)
        sub = subprocess.Popen(
            [sys.executable, str(EXAMPLES / "subscribe_state.py"), "--connect", "tcp/127.0.0.1:17497", "--count", "5"],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            deadline = time.monotonic() + 30
            while sub.poll() is None and time.monotonic() < deadline:
                board.status()
                board.frames(5)
                board.poll()
                time.sleep(0.02)  # paces the fake board's stream (a real board is paced by its clock)
            out = sub.communicate(timeout=60)[0]  # it exits by itself after --count estimates
        finally:
            if sub.poll() is None:
                sub.kill()
        assert sub.returncode == 0, out
        assert "solenoid/sn4242/state" in out and "x=3.00" in out

        def run_pumping(args: list[str]) -> subprocess.CompletedProcess:
            """Run an example while the fake board keeps streaming (a real board never stops; a silent
            one goes offline after 1 s, and a controller waits for it to be online)."""
            p = subprocess.Popen([sys.executable, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            try:
                deadline = time.monotonic() + 60
                while p.poll() is None and time.monotonic() < deadline:
                    board.status()
                    board.frames(5)
                    board.poll()
                    time.sleep(0.02)
                out, err = p.communicate(timeout=60)
            finally:
                if p.poll() is None:
                    p.kill()
            return subprocess.CompletedProcess(p.args, p.returncode, out, err)

        ok = run_pumping([str(EXAMPLES / "command_current.py"), "sn4242", "0.05", "--connect", "tcp/127.0.0.1:17497"])
        assert ok.returncode == 0 and "accepted" in ok.stdout, ok.stdout + ok.stderr
        bad = run_pumping([str(EXAMPLES / "command_current.py"), "sn4242", "3.0", "--connect", "tcp/127.0.0.1:17497"])
        assert bad.returncode == 2 and "rejected" in bad.stdout and "outside" in bad.stdout
        held = run_pumping(
            [
                str(EXAMPLES / "command_current.py"),
                "sn4242",
                "0.05",
                "--hold",
                "0.5",
                "--connect",
                "tcp/127.0.0.1:17497",
            ]
        )
        assert held.returncode == 0 and "accepted" in held.stdout, held.stdout + held.stderr
        drives = [c for c in board.commands if type(c).__name__ == "SetDrive"]
        assert drives and drives[-1].drive_mode == 0, drives[-3:]  # --hold ends with the drive off
    board_bus.shutdown()
    svc_bus.shutdown()
