"""The real service under a fake systemd: NOTIFY_SOCKET owned by the test, WATCHDOG_USEC set.

Expected sequence: READY=1 only after the first estimates are published;
WATCHDOG=1 at least twice per watchdog period while data flows; no pings once
the CAN stream stalls (so systemd would restart the service); STOPPING=1 on SIGTERM.
"""

import signal
import socket
import time

import pytest

from .test_e2e_estimation import BOARD

WATCHDOG_S = 1.0


@pytest.mark.slow
def test_notify_sequence(rig, tmp_path):
    path = str(tmp_path / "notify.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(path)
    srv.settimeout(0.2)
    msgs: list[tuple[float, str]] = []

    def drain(until_s: float, stop=None):
        end = time.monotonic() + until_s
        while time.monotonic() < end:
            try:
                data = srv.recv(4096).decode()
            except TimeoutError:
                continue
            msgs.append((time.monotonic(), data))
            if stop is not None and stop(data):
                return True
        return False

    cfg = rig.service_config(keepalive={"mode": "always"})
    svc = rig.start_service(cfg, env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": str(int(WATCHDOG_S * 1e6))})
    # No board yet: the service must not claim readiness, nor ping (no data moves).
    drain(2.0)
    assert not any("READY=1" in m for _, m in msgs), msgs
    assert not any("WATCHDOG=1" in m for _, m in msgs), msgs
    sim = rig.start_sim("--nodes", "1", "--scenario", "free")
    assert drain(60, stop=lambda m: "READY=1" in m), rig.logs()
    col = rig.collector()
    t_ready = msgs[-1][0]
    assert col.wait(lambda c: len(c.states) > 0, 10)  # READY came with estimates flowing
    drain(3 * WATCHDOG_S)
    pings = [t for t, m in msgs if "WATCHDOG=1" in m and t > t_ready]
    assert len(pings) >= 5, msgs  # >= 2 per period over 3 periods (minus start-up slack)
    assert max(b - a for a, b in zip(pings, pings[1:])) <= WATCHDOG_S / 2 + 0.15
    assert any(m.startswith("STATUS=") and BOARD in m for _, m in msgs), msgs
    # The stream stalls: pings must stop, so systemd's watchdog would fire.
    sim.stop()
    t_stall = time.monotonic()
    drain(3 * WATCHDOG_S)
    late = [t for t, m in msgs if "WATCHDOG=1" in m and t > t_stall + WATCHDOG_S / 2 + 0.2]
    assert not late, f"{len(late)} pings after the stream stalled"
    svc.signal(signal.SIGTERM)
    # generous bounds: each returns as soon as its condition holds (a loaded 2-core box)
    assert drain(30, stop=lambda m: "STOPPING=1" in m), msgs
    assert svc.wait(60) == 0
    srv.close()
