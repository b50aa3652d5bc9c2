"""The service's safe stop, through its public API: commands are refused from the first moment,
and drive-off is the last frame the board receives, even with a controller flooding drive
commands and keep-alives due every 20 ms while ``stop()`` runs. In-process, virtual CAN."""

import threading

import can

from solenoid_protocol import DriveMode, KeepAlive, SetDrive
from solenoid_service.config import parse_config
from solenoid_service.errors import CommandRejected
from solenoid_service.runtime.service import Service

from .fakeboard import FakeBoard
from .test_service_fakeboard import wait_for

BOARD = "sn4242"


def test_stop_refuses_commands_and_sends_drive_off_last():
    chan = "stop-order"
    board_bus = can.Bus(interface="virtual", channel=chan, receive_own_messages=False)
    svc_bus = can.Bus(interface="virtual", channel=chan, receive_own_messages=False)
    cfg = parse_config(
        {
            "can": [{"interface": "virtual", "channel": chan}],
            "zenoh": {"listen": ["tcp/127.0.0.1:17521"]},
            "keepalive": {"mode": "always", "period_s": 0.02},
        }
    )
    board = FakeBoard(board_bus)
    svc = Service(cfg, buses=[svc_bus])
    svc.start()
    replies: list = []
    done = threading.Event()

    def flood():  # a controller that never stops asking
        k = 0
        while not done.is_set():
            k += 1
            try:
                svc.command(BOARD, "current", {"current_a": 0.001 * (k % 50)})
                replies.append("ok")
            except CommandRejected as err:
                replies.append(err.reason)

    t = threading.Thread(target=flood, daemon=True)
    try:

        def pump():
            board.status()
            board.frames(2)
            board.poll()

        assert wait_for(lambda: (b := svc.board(BOARD)) is not None and b.ready, timeout=60, step=pump)
        t.start()
        # the flood reaches the board, and keep-alives flow (both must stop at drive-off)
        assert wait_for(
            lambda: (
                any(isinstance(c, SetDrive) and c.drive_mode == DriveMode.CURRENT for c in board.commands)
                and any(isinstance(c, KeepAlive) for c in board.commands)
            ),
            timeout=30,
            step=pump,
        )
        svc.stop()
        n = len(replies)
        assert wait_for(lambda: len(replies) > n + 5, timeout=30)
        after = replies[n + 1 :]  # replies[n] may have been decided before stop() began
    finally:
        done.set()
        t.join(30)
        svc.stop()
    board.poll()
    received = board.commands
    last = received[-1]
    assert isinstance(last, SetDrive) and last.drive_mode == DriveMode.OFF, received[-5:]
    assert set(after) == {"stopping"}, sorted(set(after))
    # Nothing follows the drive-off: the keep-alive period is 20 ms and the housekeeping thread has
    # been joined, so a frame sent after stop() would be on the bus already; wait 10 periods anyway.
    assert board_bus.recv(0.2) is None
    board_bus.shutdown()
    svc_bus.shutdown()
