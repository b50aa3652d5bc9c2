"""A minimal controller: set a board's DC current (or force) and read the service's verdict.

    .venv/bin/python examples/command_current.py sn100001 0.08 [--connect tcp/127.0.0.1:7447] [--force]
                                                 [--hold SECONDS]

Built on ``solenoid_client``: a command is a Zenoh query on ``<prefix>/<board>/cmd/<verb>`` with a
JSON body (PROTOCOL.md section 6 lists every verb); a refusal raises ``CommandRejected`` with the
service's reason. Without ``--hold`` the command is sent once: the service keeps the board alive
for ``[keepalive] controller_timeout_s`` and the board's watchdog then drops the drive. With
``--hold`` the client re-sends the setpoint every 0.1 s for that long and turns the drive off at
the end (also on Ctrl-C). Exit status: 0 accepted, 1 no service or no board, 2 refused.
"""

from __future__ import annotations

import argparse
import time

import solenoid_client as sc


def main(board: str, value: float, force: bool, connect: list[str], hold_s: float, wait_s: float = 10.0) -> int:
    with sc.connect(connect) as client:
        try:
            # Liveliness can take a moment to arrive after connecting; a controller waits for it.
            b = client.wait_for_board(board, timeout_s=wait_s)
            if hold_s > 0:
                hold = b.hold_force if force else b.hold_current
                with hold(value) as drive:
                    time.sleep(hold_s)
                    reply = drive.reply
            else:
                reply = b.set_force(value) if force else b.set_current(value)
        except sc.CommandRejected as err:  # includes UnknownBoardError
            print("rejected:", err.reason)
            return 2
        except sc.ClientError as err:  # no service answered, the board went offline, ...
            print("no reply:", err)
            return 1
        print("accepted:", dict(reply.raw) if reply is not None else {})
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("board", help="board name, e.g. sn100001")
    ap.add_argument("value", type=float, help="current in A (or force in N with --force)")
    ap.add_argument("--force", action="store_true", help="value is a magnetic force setpoint in N")
    ap.add_argument("--connect", action="append", default=None)
    ap.add_argument("--hold", type=float, default=0.0, help="keep commanding for this many seconds, then off")
    ap.add_argument("--wait", type=float, default=10.0, help="how long to wait for the board to be online, s")
    a = ap.parse_args()
    raise SystemExit(main(a.board, a.value, a.force, a.connect or [sc.DEFAULT_ENDPOINT], a.hold, a.wait))
