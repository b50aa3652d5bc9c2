"""Cross-host STATE latency against same-host, for both multi-host layouts (issue 16, row ``multihost``).

Run inside the private network namespace, from the repository root:

    tools/in-netns .venv/bin/python bench/bench_multihost.py [--seconds 10]

The rig of tests/multihost (network namespaces as hosts on one bridge; hosts A and B each with
solenoid-sim, 4 boards, and solenoid-service; routers as router-mode sessions of the Zenoh Python
binding), for each layout (a router per host; one site router): a controller on host C and one
on host A record every STATE's arrival (``time.time_ns()``) over the same window. The latency is
arrival minus the record's ``t_ns`` (the service's estimate of when the board sampled it; every
namespace shares the machine's CLOCK_REALTIME), per board, then the median over boards of the
p50 and p99: A's boards on A (same host), A's boards on C and B's on C (across the bridge). The
hop alone: each of A's records as it arrived on C minus as it arrived on A (paired by board and
``t_ns``), p50/p99. Writes bench/results/multihost.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from tests.multihost.test_multihost import (  # noqa: E402
    ALL_BOARDS,
    BOARDS,
    CARRIER_HZ,
    STREAM_RATE_SPS,
    Rig,
    latency_ms,
    streams_at,
)


def measure(topology: str, seconds: float) -> dict:
    rig = Rig(topology, Path(tempfile.mkdtemp(prefix=f"bench-multihost-{topology}-")))
    try:
        rig.start()
        local = rig.controller("a")
        for agent in (rig.agent, local):
            got = agent.ask(op="boards", n=8, timeout_s=30)
            assert got["ok"], got
        streams_at(local, 100)  # both controllers receive before the window opens
        streams_at(rig.agent, 100)
        t0 = time.time_ns()
        time.sleep(seconds)  # the measurement window itself
        t1 = time.time_ns()
        at_a, at_c = local.stats(t0, t1), rig.agent.stats(t0, t1)
        counts = {n: at_c[n]["count"] for n in ALL_BOARDS}
        # The hop itself: the same record (same board, same t_ns) on C minus on A.
        extra_ms = []
        for n in BOARDS["a"]:
            ra = local.ask(op="arrivals", board=n, since_ns=t0, until_ns=t1)
            rc = rig.agent.ask(op="arrivals", board=n, since_ns=t0 - 10**9, until_ns=t1 + 10**9)
            on_a = dict(zip(ra["t_ns"], ra["arrival_ns"]))
            extra_ms += [(c - on_a[t]) / 1e6 for t, c in zip(rc["t_ns"], rc["arrival_ns"]) if t in on_a]
        extra = np.asarray(extra_ms)
        p50_a, p99_a = latency_ms(at_a, BOARDS["a"])
        p50_ca, p99_ca = latency_ms(at_c, BOARDS["a"])
        p50_cb, p99_cb = latency_ms(at_c, BOARDS["b"])
        return {
            "same_host_A_on_A": {"p50_ms": p50_a, "p99_ms": p99_a},
            "cross_host_A_on_C": {"p50_ms": p50_ca, "p99_ms": p99_ca},
            "cross_host_B_on_C": {"p50_ms": p50_cb, "p99_ms": p99_cb},
            "hop_A_to_C_same_record": {
                "records": int(extra.size),
                "p50_ms": round(float(np.percentile(extra, 50)), 2),
                "p99_ms": round(float(np.percentile(extra, 99)), 2),
            },
            "state_per_s_on_C": {n: round(c / seconds, 1) for n, c in counts.items()},
        }
    finally:
        rig.close()


def main(seconds: float = 10.0, out: Path = REPO / "bench" / "results" / "multihost.json") -> dict:
    result: dict = {
        "window_s": seconds,
        "stream_rate_sps": STREAM_RATE_SPS,
        "carrier_hz": CARRIER_HZ,
        "boards": len(ALL_BOARDS),
        "router": "router-mode session of the Zenoh Python binding (tests/security/zenoh_router.py)",
    }
    for topology in ("per-host", "site"):
        result[topology] = measure(topology, seconds)
    result["load_average_1min"] = os.getloadavg()[0]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="measurement window, s (default 10)")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "multihost.json")
    a = ap.parse_args()
    print(json.dumps(main(a.seconds, a.out), indent=2))
