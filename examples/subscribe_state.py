"""Subscribe to every board's estimates: the whole glue a downstream program needs.

    .venv/bin/python examples/subscribe_state.py --connect tcp/127.0.0.1:7447 [--count 10]

Each STATE v1 payload is 64 little-endian bytes (layout in protocol/PROTOCOL.md); any
language can decode it with the offsets there. Here the protocol package does it.
"""
from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import zenoh

from solenoid_protocol import payloads as pl


def main(connect: list[str], prefix: str, count: int) -> int:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")  # loopback only, no discovery traffic
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    done = threading.Event()
    seen = [0]
    last = [0.0]  # monotonic time of the last estimate (0: none yet)

    def on_state(sample: zenoh.Sample) -> None:
        last[0] = time.monotonic()
        s = pl.decode_state(sample.payload.to_bytes())
        print(f"{sample.key_expr}  t={s.t_ns}  x={s.position_m * 1e3:.4f} mm  F_ext={s.force_ext_n * 1e3:.2f} mN  "
              f"L={s.inductance_h * 1e3:.4f} mH  {'valid' if s.valid else 'INVALID'}", flush=True)
        seen[0] += 1
        if count and seen[0] >= count:
            done.set()

    with zenoh.open(conf) as session:
        session.liveliness().declare_subscriber(f"{prefix}/*/alive",
                                                lambda s: print(f"{s.key_expr}: {s.kind}", flush=True), history=True)
        session.declare_subscriber(f"{prefix}/*/state", on_state)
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
    ap.add_argument("--connect", action="append", default=None, help="Zenoh endpoint (default tcp/127.0.0.1:7447)")
    ap.add_argument("--prefix", default=pl.DEFAULT_PREFIX)
    ap.add_argument("--count", type=int, default=0, help="exit after this many estimates (0: run until Ctrl-C)")
    a = ap.parse_args()
    raise SystemExit(main(a.connect or ["tcp/127.0.0.1:7447"], a.prefix, a.count))
