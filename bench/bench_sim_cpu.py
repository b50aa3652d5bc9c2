"""Simulator CPU per board: ``solenoid-sim`` as a process, as the bilateral row runs it.

One ``solenoid-sim`` process on a udp_multicast bus (hop limit 0) with 1 or 2 boards at 10 and
20 kS/s, ground truth on, published to a Zenoh peer in this process (``tcp/127.0.0.1``,
scouting off), which subscribes to it as the bench's hub does. The boards are those of the
bilateral row: node 1 ``hand_sine`` (the operator's hand on the master), node 2 ``wall`` (the
slave's environment), the scenarios' current drive (0.08 A, 3 V / 1 kHz excitation), streaming
from boot, watchdog off; no host sends commands. Nothing else listens on the bus, so the frames
the simulator receives are its own (multicast loopback) -- as on the bench, where they also reach
the service.

For each case the simulator is started, given ``--warmup-s`` after its first truth of every
board (numba load, Zenoh session), then its CPU is read from ``/proc/PID/stat`` (user + system,
all threads) over ``--seconds`` of wall time. On SIGTERM it logs its tick statistics, which give
the lateness: ticks that ended more than 20 ms behind the wall clock, the largest lag and the 99th
percentile. The truth received here checks that the simulator delivered what it should
(samples per second per board against the stream rate).

Must run in the private network namespace (udp_multicast), from the repository root::

    tools/in-netns .venv/bin/python bench/bench_sim_cpu.py               # 4 cases x ~25 s
    tools/in-netns .venv/bin/python bench/bench_sim_cpu.py --cases 2x10000 --seconds 10

Writes ``bench/results/sim_cpu.json`` (``--out``); prints one line per case. The machine's load
average goes with the figures: on a shared box they are "loaded".
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
GROUP = "239.74.165.1"  # apart from the tests' 239.74.163.x and the bench rig's 239.74.164.x
UDP_PORT = 43500
ZENOH_PORT = 18790
SCENARIOS = {1: "hand_sine", 2: "wall"}
_STOP_RE = re.compile(
    r"stopped at board time (?P<board_s>[\d.]+) s after (?P<wall_s>[\d.]+) s wall .*?: "
    r"(?P<sent>\d+) frames sent, (?P<dropped>\d+) dropped, max lag (?P<lag_max_ms>[\d.]+) ms"
    r"(?:, lag p99 (?P<lag_p99_ms>[\d.]+) ms)?, (?P<late>\d+) late ticks"
)


def _git_rev() -> str:
    try:
        from solenoid_bench.meta import git_revision

        return git_revision()
    except Exception:  # a figure without its revision is still a figure
        return "unknown"


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (all its threads) from /proc/PID/stat."""
    with open(f"/proc/{pid}/stat") as fh:
        rest = fh.read().rpartition(")")[2].split()
    # after the command name: state is field 3, utime 14 and stime 15 (1-based, man 5 proc)
    return (int(rest[11]) + int(rest[12])) / os.sysconf("SC_CLK_TCK")


class TruthCounter:
    """A Zenoh peer listening on loopback that counts the truth samples per board."""

    def __init__(self, port: int):
        import zenoh

        from solenoid_protocol.zenoh_config import loopback_config

        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.session = zenoh.open(loopback_config(listen=[self.endpoint], connect=[]))
        self._lock = threading.Lock()
        self.samples: dict[str, int] = {}
        self.blocks: dict[str, int] = {}
        self._sub = self.session.declare_subscriber("solenoid-truth/*/truth", self._on)

    def _on(self, s) -> None:
        board = str(s.key_expr).split("/")[1]
        data = s.payload.to_bytes()
        n = int.from_bytes(data[2:4], "little")  # TRUTH v1 header: u16 n at offset 2
        with self._lock:
            self.samples[board] = self.samples.get(board, 0) + n
            self.blocks[board] = self.blocks.get(board, 0) + 1

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.samples)

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def run_case(
    n_boards: int,
    rate_sps: int,
    seconds: float,
    warmup_s: float,
    hub: TruthCounter,
    logdir: Path,
    extra: tuple[str, ...] = (),
) -> dict:
    nodes = list(range(1, n_boards + 1))
    args = [
        str(BIN / "solenoid-sim"),
        "-i",
        "udp_multicast",
        "-c",
        GROUP,
        "--bus-option",
        "hop_limit=0",
        "--bus-option",
        f"port={UDP_PORT}",
        "--nodes",
        ",".join(map(str, nodes)),
        "--zenoh-connect",
        hub.endpoint,
        "--stream-rate",
        str(rate_sps),
        "--scenario-drive",
        "--autostream",
        "--watchdog-ms",
        "0",
        "--log-level",
        "INFO",
    ]
    for n in nodes:
        args += ["--node-scenario", f"{n}={SCENARIOS[n]}"]
    args += list(extra)
    log_path = logdir / f"sim_{n_boards}x{rate_sps}.log"
    with open(log_path, "w") as fh:
        p = subprocess.Popen(args, stdout=fh, stderr=subprocess.STDOUT)
    boards = [f"sn{100000 + n}" for n in nodes]
    try:
        t_start = time.monotonic()
        truth_on = "--no-truth" not in extra

        def ready() -> bool:  # without truth: once the simulator says its boards run
            if truth_on:
                return all(b in hub.snapshot() for b in boards)
            return " board(s) " in log_path.read_text()

        while not ready():
            if p.poll() is not None:
                raise RuntimeError(f"solenoid-sim exited with {p.returncode}: {log_path.read_text()[-2000:]}")
            if time.monotonic() - t_start > 240:
                raise RuntimeError(
                    f"no truth from every board within 240 s (got {hub.snapshot()}): {log_path.read_text()[-2000:]}"
                )
            time.sleep(0.1)
        time.sleep(warmup_s)
        load0 = os.getloadavg()
        c0, w0, s0 = _cpu_s(p.pid), time.monotonic(), hub.snapshot()
        time.sleep(seconds)
        c1, w1, s1 = _cpu_s(p.pid), time.monotonic(), hub.snapshot()
        load1 = os.getloadavg()
    finally:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
    text = log_path.read_text()
    m = _STOP_RE.search(text)
    wall = w1 - w0
    cores = (c1 - c0) / wall
    got = [s1.get(b, 0) - s0.get(b, 0) for b in boards]
    sim_s = min(got) / rate_sps if truth_on else wall
    row: dict = {
        "boards": n_boards,
        "stream_rate_sps": rate_sps,
        "window_s": round(wall, 2),
        "cpu_cores": round(cores, 3),
        "cpu_cores_per_board": round(cores / n_boards, 3),
        "truth_rate_sps": {b: round((s1.get(b, 0) - s0.get(b, 0)) / wall) for b in boards},
        # CPU per second of board time (from the truth received): on a loaded box a starved
        # simulator falls behind and uses fewer cores than it needs, which this does not hide.
        "cpu_s_per_board_s": round((c1 - c0) / sim_s, 3) if sim_s > 0 else None,
        "loadavg_1min": [round(load0[0], 2), round(load1[0], 2)],
        "exit_code": p.returncode,
    }
    if m:
        row.update(
            late_ticks=int(m["late"]),
            lag_max_ms=float(m["lag_max_ms"]),
            lag_p99_ms=float(m["lag_p99_ms"]) if m["lag_p99_ms"] else None,
            frames_sent=int(m["sent"]),
            frames_dropped=int(m["dropped"]),
            run_wall_s=float(m["wall_s"]),
        )
    else:
        row["log_tail"] = text[-1000:]
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--cases",
        default="1x10000,2x10000,1x20000,2x20000",
        help="comma-separated BOARDSxRATE cases (default: 1 and 2 boards at 10 and 20 kS/s)",
    )
    ap.add_argument("--seconds", type=float, default=20.0, help="measurement window per case, s (default 20)")
    ap.add_argument("--warmup-s", type=float, default=3.0, help="wait after the first truth, s (default 3)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "sim_cpu.json")
    ap.add_argument(
        "--sim-arg",
        dest="sim_args",
        action="append",
        default=[],
        metavar="ARG",
        help="extra solenoid-sim argument (repeatable), e.g. --sim-arg=--no-truth",
    )
    ap.add_argument("--label", default="", help="free text stored with the results (e.g. before/after)")
    a = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT / "bench" / "src"))
    from solenoid_bench.rig import require_private_netns

    require_private_netns()
    cases = []
    for c in a.cases.split(","):
        nb, _, rate = c.strip().partition("x")
        if int(nb) not in SCENARIOS:
            raise SystemExit(f"--cases: 1 or 2 boards, got {c!r}")
        cases.append((int(nb), int(rate)))
    hub = TruthCounter(ZENOH_PORT)
    rows = []
    try:
        with tempfile.TemporaryDirectory(prefix="bench-simcpu-") as tmp:
            for nb, rate in cases:
                row = run_case(nb, rate, a.seconds, a.warmup_s, hub, Path(tmp), tuple(a.sim_args))
                rows.append(row)
                print(
                    f"{nb} board(s) at {rate} S/s: {row['cpu_cores']:.3f} cores "
                    f"({row['cpu_cores_per_board']:.3f}/board; {row['cpu_s_per_board_s']} cpu-s per board-time s), "
                    f"late ticks {row.get('late_ticks')}, "
                    f"lag p99 {row.get('lag_p99_ms')} ms max {row.get('lag_max_ms')} ms, "
                    f"truth {row['truth_rate_sps']} S/s, load {row['loadavg_1min']}",
                    flush=True,
                )
    finally:
        hub.close()
    out = {
        "bench": "sim_cpu",
        "label": a.label,
        "git_rev": _git_rev(),
        "host": platform.node(),
        "cpus": os.cpu_count(),
        "window_s": a.seconds,
        "sim_args": a.sim_args,
        "rows": rows,
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
