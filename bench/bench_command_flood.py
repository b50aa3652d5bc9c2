"""A client flooding cmd/current: estimates/s, STATE latency, SetDrive frames/s, SIGTERM-to-exit.

Run inside the private network namespace, from the repository root:

    tools/in-netns .venv/bin/python bench/bench_command_flood.py [--rate 16000] [--seconds 3]

A real ``solenoid-service`` process on udp_multicast (hop limit 0), the deterministic fake board
(tests/service_core/fakeboard.py) and an independent CAN listener in this process, the flooding
Zenoh client in its own process. Figures are the service's own health (estimates, latency p50/p99)
over a quiet window and a flooded one, the SetDrive frames the listener saw, and the time from
SIGTERM (sent while flooding) to the process's exit. Writes bench/results/command_flood.json.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import zenoh

from solenoid_protocol.zenoh_config import loopback_config

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from tests.e2e.test_e2e_command_flood import FLOOD, SET_DRIVE, Listener, PumpedBoard  # noqa: E402

BOARD = "sn4242"
GROUP = "239.74.163.200"
PORT = 17951


def main(
    rate: float = 16000.0,
    seconds: float = 3.0,
    max_command_rate_hz: float = 200.0,
    out: Path = REPO / "bench" / "results" / "command_flood.json",
) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="bench-flood-"))
    cfg = tmp / "service.toml"
    cfg.write_text(
        "\n".join(
            [
                "[service]",
                'name = "bench"',
                "[[can]]",
                'interface = "udp_multicast"',
                f'channel = "{GROUP}"',
                "[can.options]",
                "hop_limit = 0",
                "[zenoh]",
                f'listen = ["tcp/127.0.0.1:{PORT}"]',
                "[limits]",
                f"max_command_rate_hz = {max_command_rate_hz}",
            ]
        )
        + "\n"
    )
    board = PumpedBoard(GROUP)
    log = open(tmp / "service.log", "w")
    svc = subprocess.Popen(
        [str(Path(sys.executable).parent / "solenoid-service"), "--config", str(cfg)],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    zc = loopback_config(connect=[f"tcp/127.0.0.1:{PORT}"])
    health: list[tuple[float, dict]] = []
    result: dict = {"flood_rate_puts_s": rate, "max_command_rate_hz": max_command_rate_hz}
    lis = None
    try:
        with zenoh.open(zc) as z:
            z.declare_subscriber(
                "solenoid/service/bench/health",
                lambda s: health.append((time.monotonic(), json.loads(s.payload.to_bytes()))),
            )
            deadline = time.monotonic() + 90
            while time.monotonic() < deadline and not any(h["estimate_rate_hz"] > 100 for _, h in health):
                time.sleep(0.1)
            lis = Listener(GROUP)
            t0, f0 = time.monotonic(), board.frames_sent
            time.sleep(seconds + 1.0)
            t1, f1 = time.monotonic(), board.frames_sent
            fl = subprocess.Popen(
                [
                    sys.executable,
                    "-c",
                    FLOOD,
                    f"tcp/127.0.0.1:{PORT}",
                    f"solenoid/{BOARD}/cmd/current",
                    str(int(rate * (seconds + 2))),
                    str(rate),
                ],
                stdout=subprocess.PIPE,
                text=True,
            )
            time.sleep(seconds + 1.0)
            t2, f2 = time.monotonic(), board.frames_sent
            t_term = time.monotonic()
            svc.send_signal(signal.SIGTERM)
            rc = svc.wait(20)
            result["sigterm_to_exit_s"] = round(time.monotonic() - t_term, 3)
            result["exit_code"] = rc
            fl.kill()
            fl.wait(5)

        def window(a, b):
            hs = [h for t, h in health if a + 1.0 <= t <= b]  # skip the report straddling the edge
            if not hs:
                return None
            return {
                "estimates_per_s": round(sum(h["estimate_rate_hz"] for h in hs) / len(hs), 1),
                "latency_p50_ms": round(sorted(h["latency_ms"]["p50"] for h in hs)[len(hs) // 2], 2),
                "latency_p99_ms": round(max(h["latency_ms"]["p99"] for h in hs), 2),
                "reports": len(hs),
            }

        result["quiet"] = window(t0, t1)
        result["flooded"] = window(t1, t2)
        sd = [t for t, a, _ in lis.frames if a == SET_DRIVE and t1 <= t <= t2]
        result["set_drive_frames_per_s_flooded"] = round(len(sd) / (t2 - t1), 1)
        # one estimate per SAMPLES frame: what the board offered in each window
        result["board_frames_per_s"] = {
            "quiet": round((f1 - f0) / (t1 - t0), 1),
            "flooded": round((f2 - f1) / (t2 - t1), 1),
        }
        result["load_average_1min"] = os.getloadavg()[0]
    finally:
        if lis is not None:
            lis.close()
        board.close()
        if svc.poll() is None:
            svc.kill()
            svc.wait(5)
        log.close()
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rate", type=float, default=16000.0, help="flood puts per second")
    p.add_argument("--seconds", type=float, default=3.0, help="length of each measurement window, s")
    p.add_argument("--max-command-rate-hz", type=float, default=200.0)
    a = p.parse_args()
    main(a.rate, a.seconds, a.max_command_rate_hz)
