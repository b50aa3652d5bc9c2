"""solenoid-client in one page: find a board, read its state, hold a current, let go.

    python examples/client_quickstart.py [--connect tcp/127.0.0.1:7447] [--board sn100001]
                                         [--count 20] [--current 0.05] [--hold 0.5] [--wait 10]

Connects to the service, waits for a board (the first online one unless --board names one), prints
its INFO identity and ``--count`` estimates, then holds ``--current`` A for ``--hold`` seconds (the
client re-sends it every 0.1 s and turns the drive off on leaving the block, even on Ctrl-C).
Exit status: 0 done, 1 no board or no service, 2 the service refused the command.
"""

from __future__ import annotations

import argparse
import time

import solenoid_client as sc


def main(
    connect: list[str], board_name: str | None, count: int, current_a: float, hold_s: float, wait_s: float = 10.0
) -> int:
    with sc.connect(connect) as client:
        try:
            board = client.wait_for_board(board_name, timeout_s=wait_s)
            info = board.info()
        except (sc.ClientTimeoutError, sc.ServiceUnavailable) as err:
            print("no board:", err)
            return 1
        ident = info.identity
        print(
            f"{board.name}: serial {info.serial_number}, node {info.node} on {info.channel}, "
            f"stream {ident['info_stream_rate_sps']} S/s, calibration from {(info.calibration or {}).get('source')}"
        )
        with board.states(timeout_s=2.0) as stream:
            for _, s in zip(range(count), stream):
                print(
                    f"  seq={s.seq}  x={s.position_m * 1e3:.4f} mm  F_ext={s.force_ext_n * 1e3:.2f} mN  "
                    f"L={s.inductance_h * 1e3:.4f} mH  "
                    f"{'valid' if s.valid else 'INVALID ' + repr(sc.StateFlags(s.flags))}"
                )
        try:
            with board.hold_current(current_a) as drive:
                end = time.monotonic() + hold_s
                with board.states(timeout_s=2.0) as stream:
                    for s in stream:  # noqa: B007 - the loop a controller runs, one step per estimate; s is read below
                        if time.monotonic() >= end:
                            break
                print(
                    f"held {current_a} A for {hold_s:g} s: {drive.resends} re-sends accepted, "
                    f"I_dc now {s.current_dc_a:.4f} A"
                )
        except sc.CommandRejected as err:
            print("rejected:", err.reason)
            return 2
        print("drive off")
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", action="append", default=None, help=f"Zenoh endpoint (default {sc.DEFAULT_ENDPOINT})")
    ap.add_argument("--board", default=None, help="board name, e.g. sn100001 (default: the first online)")
    ap.add_argument("--count", type=int, default=20, help="estimates to print")
    ap.add_argument("--current", type=float, default=0.05, help="DC current to hold, A")
    ap.add_argument("--hold", type=float, default=0.5, help="how long to hold it, s")
    ap.add_argument("--wait", type=float, default=10.0, help="how long to wait for the board, s")
    a = ap.parse_args()
    raise SystemExit(main(a.connect or [sc.DEFAULT_ENDPOINT], a.board, a.count, a.current, a.hold, a.wait))
