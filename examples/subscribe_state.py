"""Subscribe to every board's estimates: the whole glue a downstream program needs.

    .venv/bin/python examples/subscribe_state.py --connect tcp/127.0.0.1:7447 [--count 10]

Built on ``solenoid_client``: boards are found through their liveliness tokens as they come and go,
and each one's STATE v1 stream arrives decoded. A program in another language reads the same
64-byte little-endian payload with the offsets in protocol/PROTOCOL.md (section 6).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

import solenoid_client as sc
from solenoid_protocol import payloads as pl


def main(connect: list[str], prefix: str, count: int) -> int:
    done = threading.Event()
    lock = threading.Lock()
    seen = [0]
    last = [0.0]  # monotonic time of the last estimate (0: none yet)
    subscribed: set[str] = set()

    with sc.connect(connect, prefix=prefix) as client:

        def show(name: str, s: sc.State) -> None:
            with lock:
                last[0] = time.monotonic()
                seen[0] += 1
                if count and seen[0] > count:
                    return
                if count and seen[0] >= count:
                    done.set()
            print(
                f"{pl.state_key(name, prefix)}  t={s.t_ns}  x={s.position_m * 1e3:.4f} mm  "
                f"F_ext={s.force_ext_n * 1e3:.2f} mN  L={s.inductance_h * 1e3:.4f} mH  "
                f"{'valid' if s.valid else 'INVALID'}",
                flush=True,
            )

        def on_board(name: str, online: bool) -> None:
            print(f"{pl.alive_key(name, prefix)}: {'online' if online else 'offline'}", flush=True)
            with lock:
                new = online and name not in subscribed
                subscribed.add(name)
            if new:  # one subscription per board: it keeps delivering when the board comes back
                client.board(name).on_state(lambda s, n=name: show(n, s))

        client.on_board(on_board)
        # Say what we wait for, at start and after every silence of 3 s: a silent wait looks like a hang.
        waiting = f"waiting for {prefix}/*/state on {', '.join(connect)}\u2026"
        said = False
        deadline = None if not count else time.monotonic() + 30.0
        while not done.is_set() and (deadline is None or time.monotonic() < deadline):
            if time.monotonic() - last[0] >= 3.0:
                if not said:
                    print(waiting, file=sys.stderr, flush=True)
                    said = True
            else:
                said = False
            done.wait(0.2)
    return 0 if (not count or seen[0] >= count) else 1


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", action="append", default=None, help=f"Zenoh endpoint (default {sc.DEFAULT_ENDPOINT})")
    ap.add_argument("--prefix", default=pl.DEFAULT_PREFIX)
    ap.add_argument("--count", type=int, default=0, help="exit after this many estimates (0: run until Ctrl-C)")
    a = ap.parse_args()
    raise SystemExit(main(a.connect or [sc.DEFAULT_ENDPOINT], a.prefix, a.count))
