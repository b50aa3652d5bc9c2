"""End to end: a client flooding cmd/current. The bus sees at most the configured command rate,
estimates keep their rate, and SIGTERM during the flood ends the service within 1 s with
drive-off as the last frame the board receives (seen by an independent CAN listener).

A real ``solenoid-service`` process on udp_multicast; the board is the deterministic fake board
(tests/service_core/fakeboard.py) driven from this process, which keeps the rig cheap enough that
the flood, not the simulator, is what is measured."""

import json
import signal
import subprocess
import sys
import threading
import time

import can
import pytest

from solenoid_protocol import DriveMode, MessageType, decode
from tests.service_core.fakeboard import FakeBoard

BOARD = "sn4242"

pytestmark = pytest.mark.slow

NODE = 1
SET_DRIVE = int(MessageType.CMD_SET_DRIVE) | NODE
COMMAND_IDS = {int(t) | NODE for t in MessageType if t.name.startswith("CMD_")}
RATE_HZ = 100.0  # [limits] max_command_rate_hz for these tests

# The flooder is its own process, so its puts do not compete with this process's listeners for the GIL.
FLOOD = r"""
import json, sys, time, zenoh
from solenoid_protocol.zenoh_config import loopback_config
endpoint, key, n, rate = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
with zenoh.open(loopback_config(connect=[endpoint])) as s:
    pub = s.declare_publisher(key)
    t0 = time.monotonic()
    for i in range(n):
        pub.put(json.dumps({"current_a": 0.1 if i % 2 else 0.05}))
        if i % 100 == 99:   # pace to the requested rate
            ahead = (i + 1) / rate - (time.monotonic() - t0)
            if ahead > 0:
                time.sleep(ahead)
    print(f"{n} puts in {time.monotonic() - t0:.2f} s", flush=True)
"""


class Listener:
    """An independent CAN node on the test's udp_multicast group: records every frame it sees."""

    def __init__(self, group: str):
        self.bus = can.Bus(interface="udp_multicast", channel=group, fd=True, hop_limit=0)
        self.frames: list[tuple[float, int, bytes]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        while not self._stop.is_set():
            m = self.bus.recv(0.05)
            if m is not None:
                self.frames.append((time.monotonic(), m.arbitration_id, bytes(m.data)))

    def close(self):
        self._stop.set()
        self._t.join(5)
        self.bus.shutdown()


class PumpedBoard:
    """The fake board on its own udp_multicast bus, sending 10 ms of samples every 10 ms."""

    def __init__(self, group: str):
        self.bus = can.Bus(interface="udp_multicast", channel=group, fd=True, hop_limit=0)
        self.board = FakeBoard(self.bus)
        self.frames_sent = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        t0, tick = time.monotonic(), 0
        while not self._stop.is_set():
            if tick % 10 == 0:
                self.board.status()
            self.board.frames(10)
            self.frames_sent += 10
            self.board.poll()
            self.board.commands.clear()
            tick += 1
            self._stop.wait(max(0.0, t0 + tick * 0.01 - time.monotonic()))

    def close(self):
        self._stop.set()
        self._t.join(5)
        self.bus.shutdown()


def start(rig, **sections):
    board = PumpedBoard(rig.group)
    svc = rig.start_service(rig.service_config(**sections))
    col = rig.collector()
    ok = col.wait(lambda c: (f"solenoid/{BOARD}/alive", __import__("zenoh").SampleKind.PUT) in c.alive, 60)
    if not ok:
        board.close()
    assert ok, rig.logs()
    return board, svc, col


def flooder(rig, n: int, rate: float) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-c",
            FLOOD,
            f"tcp/127.0.0.1:{rig.svc_port}",
            f"solenoid/{BOARD}/cmd/current",
            str(n),
            str(rate),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def is_off(data: bytes) -> bool:
    _, msg = decode(SET_DRIVE, data)
    return msg.drive_mode == DriveMode.OFF


def test_sigterm_during_a_flood_leaves_drive_off_last(rig):
    board, svc, col = start(rig, limits={"max_command_rate_hz": RATE_HZ})
    lis = Listener(rig.group)
    fl = flooder(rig, 20000, 16000.0)
    try:
        # wait until the flood's setpoints reach the board, then a little longer, then SIGTERM
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and sum(1 for f in lis.frames if f[1] == SET_DRIVE) < 20:
            time.sleep(0.01)
        assert sum(1 for f in lis.frames if f[1] == SET_DRIVE) >= 20, rig.logs()
        time.sleep(0.3)
        t_term = time.monotonic()
        svc.signal(signal.SIGTERM)
        rc = svc.wait(10)
        exit_s = time.monotonic() - t_term
        time.sleep(0.5)  # frames still in flight reach the listener
    finally:
        fl.kill()
        fl.wait(5)
        lis.close()
        board.close()
    assert rc == 0, rig.logs()
    cmds = [(t, a, d) for t, a, d in lis.frames if a in COMMAND_IDS and t >= t_term]
    offs = [i for i, (t, a, d) in enumerate(cmds) if a == SET_DRIVE and is_off(d)]
    assert offs, f"no drive-off after SIGTERM; command frames after it: {len(cmds)}"
    after = cmds[offs[0] + 1 :]
    assert not after, f"{len(after)} command frame(s) followed the drive-off: {[hex(a) for _, a, _ in after[:10]]}"
    # issue 14: the unit's TimeoutStopSec is 10 s; the service must be gone within 1 s of SIGTERM
    # (measured 0.4 s from the signal's log line to "stopped" on a 2-core box at load 19)
    assert exit_s < 1.0, f"SIGTERM to exit took {exit_s:.2f} s\n{rig.logs()}"


def test_flood_is_rate_limited_and_estimates_keep_their_rate(rig):
    board, svc, col = start(rig, limits={"max_command_rate_hz": RATE_HZ})
    assert col.wait(lambda c: len(c.states) > 500, 30), rig.logs()

    health = []  # (rx ns, estimates so far): the service's own count, 1 Hz

    def on_health(sample):
        h = json.loads(sample.payload.to_bytes())
        health.append((time.time_ns(), h["estimates"]))

    hsub = col.session.declare_subscriber(f"solenoid/{BOARD}/health", on_health)

    def estimates(t0_ns, t1_ns):
        """Estimates the service made between the health reports nearest t0 and t1."""
        a = min(health, key=lambda h: abs(h[0] - t0_ns))
        b = min(health, key=lambda h: abs(h[0] - t1_ns))
        return b[1] - a[1], (b[0] - a[0]) / 1e9

    # Per SAMPLES frame the board sent (one estimate per carrier cycle = one 20-sample frame), so
    # that a starved rig (the fake board shares this 2-core machine with the flood) is not
    # mistaken for a starved service.
    lis = Listener(rig.group)
    try:
        t0, f0 = time.time_ns(), board.frames_sent
        time.sleep(3.0)
        t1, f1 = time.time_ns(), board.frames_sent
        fl = flooder(rig, 48000, 16000.0)  # 3 s at 16 kput/s
        try:
            out, _ = fl.communicate(timeout=60)
        finally:
            if fl.poll() is None:
                fl.kill()
                fl.wait(5)
        t2, f2 = time.time_ns(), board.frames_sent
        time.sleep(1.0)  # the last estimates of the flood window arrive
        set_drive = [t for t, a, _ in lis.frames if a == SET_DRIVE]
    finally:
        lis.close()
        board.close()
    hsub.undeclare()
    (n_quiet, s_quiet), (n_flood, s_flood) = estimates(t0, t1), estimates(t1, t2)
    # frames per second the board sent in each window, against estimates per second made
    quiet = (n_quiet / s_quiet) / ((f1 - f0) / ((t1 - t0) / 1e9))
    flooded = (n_flood / s_flood) / ((f2 - f1) / ((t2 - t1) / 1e9))
    assert quiet > 0.8, f"{quiet:.2f} estimates per frame unflooded: the rig itself is broken"
    # The goal is >= 95 % (met on an idle host: 1002 vs 1008 estimates/s in
    # bench/bench_command_flood.py); with two busy loops on the 2 cores 94.7 % was seen, the flooding
    # client itself taking most of a core. The test guards the regression (it fell to 7 % before
    # coalescing); the bench holds the figure.
    assert flooded >= 0.85 * quiet, f"estimates per frame fell from {quiet:.3f} to {flooded:.3f} under a flood ({out})"
    # SetDrive frames on the bus: at most RATE_HZ per second (+10 %, + a few at the window's edges)
    assert len(set_drive) >= 0.5 * RATE_HZ, "the flood barely reached the bus: it tested nothing"
    span = set_drive[-1] - set_drive[0]
    assert len(set_drive) <= RATE_HZ * span * 1.1 + 5, f"{len(set_drive)} SetDrive frames in {span:.2f} s"
    assert svc.p.poll() is None, rig.logs()
