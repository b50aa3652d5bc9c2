"""``solenoid-service --record`` holds exactly the frames an independent logger on the same bus sees.

The service runs as its own process on a ``udp_multicast`` bus (inside the test netns, hop limit
0); a fake board and a python-can ``BufferedReader`` sit on two more sockets of the same group. The
``udp_multicast`` bus hands the service its own sends back, which is how every sent frame used to
be written twice (once on send, once as read).
"""

from __future__ import annotations

import collections
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from solenoid_protocol import MessageType, StreamControl, split_arbitration_id
from solenoid_service.runtime.frames import COMMAND_TYPES

from .fakeboard import FakeBoard

BIN = Path(sys.executable).parent
GROUP = "239.74.165.7"
PORT = 17583
EXIT_BOUND_S = 60.0  # a loaded 2-core box: exit is waited for, never assumed


def host_sent(m: can.Message) -> bool:
    return split_arbitration_id(m.arbitration_id)[0] in COMMAND_TYPES


def multisets(msgs) -> tuple[collections.Counter, collections.Counter]:
    host, board = collections.Counter(), collections.Counter()
    for m in msgs:
        (host if host_sent(m) else board)[(m.arbitration_id, bytes(m.data))] += 1
    return host, board


def wait_until(pred, timeout_s: float, step=None) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if step is not None:
            step()
        if pred():
            return True
        time.sleep(0.01)
    return pred()


@pytest.mark.slow
@pytest.mark.parametrize("suffix", [".blf", ".log"])
def test_recording_equals_independent_logger(tmp_path, suffix):
    rec = tmp_path / f"rec{suffix}"
    cfg = tmp_path / "svc.toml"
    cfg.write_text(
        f'[service]\nname = "rec"\n[[can]]\ninterface = "udp_multicast"\nchannel = "{GROUP}"\n'
        f'[can.options]\nhop_limit = 0\n[zenoh]\nlisten = ["tcp/127.0.0.1:{PORT}"]\n'
        f'[keepalive]\nmode = "always"\nperiod_s = 0.05\n'
    )
    log_bus = can.Bus(interface="udp_multicast", channel=GROUP, fd=True, hop_limit=0)
    reader = can.BufferedReader()
    notifier = can.Notifier(log_bus, [reader], timeout=0.05)
    seen: list[can.Message] = []

    def logged():
        while (m := reader.get_message(0.0)) is not None:
            seen.append(m)
        return seen

    board_bus = can.Bus(interface="udp_multicast", channel=GROUP, fd=True, hop_limit=0)
    out = open(tmp_path / "service.log", "w")
    proc = subprocess.Popen(
        [str(BIN / "solenoid-service"), "--config", str(cfg), "--record", str(rec), "--log-level", "info"],
        stdout=out,
        stderr=subprocess.STDOUT,
    )
    try:
        # The board speaks only once the service's socket has joined the group, so the logger and
        # the recording cover the same traffic from the first frame on.
        assert wait_until(
            lambda: (
                "CAN channel" in (tmp_path / "service.log").read_text()
                and " open" in (tmp_path / "service.log").read_text()
            ),
            EXIT_BOUND_S,
        ), (tmp_path / "service.log").read_text()
        board = FakeBoard(board_bus, x_m=0.002)

        def pump():
            board.status()
            board.frames(5)
            board.poll()

        assert wait_until(lambda: any(isinstance(c, StreamControl) for c in board.commands), EXIT_BOUND_S, step=pump), (
            tmp_path / "service.log"
        ).read_text()
        for _ in range(20):
            pump()
        # keep-alives are the frames that were doubled: have a good number of them on the bus
        assert wait_until(
            lambda: (
                sum(
                    1
                    for m in logged()
                    if host_sent(m) and split_arbitration_id(m.arbitration_id)[0] is MessageType.CMD_KEEPALIVE
                )
                >= 20
            ),
            EXIT_BOUND_S,
            step=pump,
        )  # (a silent board gets no keep-alives)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(EXIT_BOUND_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
        out.close()
    try:
        assert proc.returncode == 0, (tmp_path / "service.log").read_text()
        recorded = list(can.LogReader(str(rec)))
        rec_host, rec_board = multisets(recorded)
        # The service has exited: every frame it sent is already queued on the logger's socket.
        # (Waited for with a bound; if it never matches, the assertions below say how.)
        wait_until(lambda: multisets(logged()) == (rec_host, rec_board), 30.0)
        log_host, log_board = multisets(logged())
    finally:
        notifier.stop()
        log_bus.shutdown()
        board_bus.shutdown()
    assert sum(rec_host.values()) > 20
    assert rec_host == log_host
    assert rec_board == log_board
    assert sum(rec_board.values()) > 100
    if suffix == ".blf":  # BLF keeps the direction: the host's frames are its transmissions
        assert all(not m.is_rx for m in recorded if host_sent(m))
        assert all(m.is_rx for m in recorded if not host_sent(m))
