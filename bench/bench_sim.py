"""Simulator benchmark: speed of one board unpaced, and how many boards one core keeps in real time.

Both runs are the whole firmware path on a python-can ``virtual`` bus with a drain listener (a
``can.Notifier`` counting every frame on a second bus instance, in the same process): the DS-05A
plant with every non-ideality, the ``free`` scenario, DC current mode at 0.08 A (the loop closed
every 1 ms carrier cycle), 3 V / 1 kHz excitation, streaming at 20 kS/s (1000 SAMPLES frames/s per
board), STATUS at 10 Hz, ground truth off (``--truth`` adds an in-memory truth sink). As in the
CLI's real-time mode, the runner freezes the garbage collector's generations at start.

1. ``speed``: one board, ``realtime=False``, 20 ms ticks (the runner's default in fast mode):
   simulated seconds per wall second (goal >= 20), best of ``--repeat``; also with a bus that
   discards the frames (``_no_bus``: the simulator's own cost).
2. ``capacity``: the process pinned to one CPU (``os.sched_setaffinity``), N boards paced to the wall
   clock for ``--seconds``. The lag of a tick is the wall time after its frames are sent minus the
   instant of its newest sample. N is kept in real time if, in one of ``1 + --retries`` attempts
   (on a shared machine another process may take the CPU), the lag stays bounded: 99th percentile
   below ``--lag-p99-ms`` (30 ms, a few 8 ms ticks), none above ``--lag-max-ms`` (60 ms), and the
   drain listener got >= 99 % of the frames the boards should have sent. N grows by ``--step`` from
   ``--start`` until it fails; ``boards_realtime_one_core`` is the largest N that passed (goal >= 16),
   ``boards_realtime_one_core_strict`` the largest that also kept the 99th percentile below
   ``--strict-p99-ms`` (15 ms).

Results (value, unit, git rev, CPU) go to ``bench/results/sim.json``.

Usage::

    python bench/bench_sim.py                  # both, ~1 min
    python bench/bench_sim.py --only speed
    python bench/bench_sim.py --only capacity --start 12 --step 2 --seconds 4
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import threading
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
try:
    import solenoid_sim  # noqa: F401
except ImportError:  # pragma: no cover - running from a source tree without the package installed
    sys.path.insert(0, str(ROOT / "device_sim" / "src"))

import can  # noqa: E402
import numpy as np  # noqa: E402

from solenoid_bench.meta import cpu_model, git_revision  # noqa: E402  (one definition for every benchmark)
from solenoid_protocol.codec import DriveMode  # noqa: E402
from solenoid_sim.runner import BoardConfig, SimRunner, default_tick_s  # noqa: E402
from solenoid_sim.truth import MemoryTruthSink  # noqa: E402

SPEED_TICK_S = 0.02  # the runner's default in fast mode


class Drain(can.Listener):
    def __init__(self) -> None:
        self.n = 0
        self.lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        self.n += 1


def _configs(n: int) -> list[BoardConfig]:
    return [
        BoardConfig(
            node_id=k + 1,
            profile="ds05a",
            scenario="free",
            seed=k,
            autostream=True,
            initial_drive=(DriveMode.CURRENT, 0.08),
            watchdog_timeout_ms=0,
        )
        for k in range(n)
    ]


def _bus_pair() -> tuple[can.BusABC, can.BusABC]:
    ch = f"bench-{uuid.uuid4().hex[:8]}"
    return can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)


class NullBus(can.BusABC):
    """A bus that takes every frame and delivers nothing: the simulator's own cost only."""

    def __init__(self) -> None:
        super().__init__(channel="null")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass

    def _recv_internal(self, timeout: float | None):
        return None, False


def bench_speed(seconds: float, truth: bool, null_bus: bool = False) -> dict:
    if null_bus:
        sim_bus, rx_bus, notifier = NullBus(), None, None
    else:
        sim_bus, rx_bus = _bus_pair()
        notifier = can.Notifier(rx_bus, [Drain()], timeout=0.05)
    try:
        runner = SimRunner(
            sim_bus, _configs(1), realtime=False, tick_s=SPEED_TICK_S, truth=MemoryTruthSink() if truth else None
        )
        runner.run_for(0.2)  # boot, JIT and caches warm
        t0, c0 = time.perf_counter(), time.process_time()
        runner.run_for(seconds)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        runner.stop()
    finally:
        if notifier is not None:
            notifier.stop()
            rx_bus.shutdown()
        sim_bus.shutdown()
    name = "speed_one_board_unpaced" + ("_no_bus" if null_bus else "")
    return {
        "name": name,
        "value": round(seconds / wall, 2),
        "unit": "simulated s / wall s",
        "goal": 20 if not null_bus else None,
        "bus": "none (frames discarded)" if null_bus else "virtual + drain listener",
        "simulated_s": seconds,
        "wall_s": round(wall, 3),
        "cpu_s": round(cpu, 3),
        "frames_sent": runner.stats.frames_sent,
        "truth": truth,
    }


def run_paced(n: int, seconds: float, truth: bool, tick_s: float | None) -> dict:
    sim_bus, rx_bus = _bus_pair()
    drain = Drain()
    notifier = can.Notifier(rx_bus, [drain], timeout=0.05)
    try:
        runner = SimRunner(
            sim_bus,
            _configs(n),
            realtime=True,
            tick_s=tick_s,
            truth=MemoryTruthSink() if truth else None,
            freeze_gc=True,
        )
        warm = 0.3
        runner.start()
        assert runner.wait_for_board_time(warm, 30), "runner did not start"
        runner.stats.lag_history.clear()
        runner.stats.lag_max_s = 0.0
        runner.stats.late_ticks = 0
        n0, t_start, c0, b0 = drain.n, runner.t_s, time.process_time(), runner.stats.busy_s
        wall0 = time.monotonic()
        runner.wait_for_board_time(warm + seconds, seconds + 30)
        wall = time.monotonic() - wall0
        cpu = time.process_time() - c0
        busy = runner.stats.busy_s - b0
        sim_s = runner.t_s - t_start
        frames = drain.n - n0
        lags = np.array(runner.stats.lag_history)
        runner.stop()
    finally:
        notifier.stop()
        sim_bus.shutdown()
        rx_bus.shutdown()
    expected = n * sim_s * (1000 + 10)  # SAMPLES + STATUS per board-second
    return {
        "boards": n,
        "tick_ms": round(runner.tick_s * 1e3, 2),
        "simulated_s": round(sim_s, 3),
        "wall_s": round(wall, 3),
        "cpu_fraction": round(cpu / wall, 3),
        "busy_fraction": round(busy / wall, 3),
        "lag_p50_ms": round(float(np.percentile(lags, 50)) * 1e3, 2) if lags.size else None,
        "lag_p99_ms": round(float(np.percentile(lags, 99)) * 1e3, 2) if lags.size else None,
        "lag_max_ms": round(float(lags.max()) * 1e3, 2) if lags.size else None,
        "frames_received": frames,
        "frames_expected": int(expected),
        "frame_ratio": round(frames / expected, 4) if expected else 0.0,
    }


def _passes(r: dict, lag_p99_ms: float, lag_max_ms: float) -> bool:
    return bool(
        r["lag_p99_ms"] is not None
        and r["lag_p99_ms"] < lag_p99_ms
        and r["lag_max_ms"] < lag_max_ms
        and r["frame_ratio"] >= 0.99
    )


def bench_capacity(
    seconds: float,
    start: int,
    step: int,
    max_boards: int,
    truth: bool,
    tick_s: float | None,
    lag_p99_ms: float,
    lag_max_ms: float,
    strict_p99_ms: float,
    retries: int,
) -> list[dict]:
    """Largest N kept in real time, by the bounded-lag criterion and by the strict one."""
    runs = []
    best = best_strict = 0
    n = start
    while n <= max_boards:
        ok = False
        for attempt in range(1 + retries):  # a shared machine: another process may take the CPU
            r = run_paced(n, seconds, truth, tick_s)
            r["attempt"] = attempt + 1
            r["passed"] = _passes(r, lag_p99_ms, lag_max_ms)
            r["passed_strict"] = _passes(r, strict_p99_ms, lag_max_ms)
            runs.append(r)
            print(json.dumps(r), flush=True)
            if r["passed_strict"]:
                best_strict = max(best_strict, n)
            if r["passed"]:
                ok = True
                if r["passed_strict"] or best_strict >= n:
                    break
        if not ok:
            break
        best = n
        n += step
    common = {"unit": "boards", "goal": 16, "truth": truth, "seconds": seconds, "attempts_per_n": 1 + retries}
    return [
        {
            "name": "boards_realtime_one_core",
            "value": best,
            **common,
            "criteria": {
                "lag_p99_ms": lag_p99_ms,
                "lag_max_ms": lag_max_ms,
                "frame_ratio": 0.99,
                "meaning": "lag bounded: never more than a few ticks behind, every frame sent",
            },
            "runs": runs,
        },
        {
            "name": "boards_realtime_one_core_strict",
            "value": best_strict,
            **common,
            "criteria": {
                "lag_p99_ms": strict_p99_ms,
                "lag_max_ms": lag_max_ms,
                "frame_ratio": 0.99,
                "meaning": "as above, and 99 % of ticks within 15 ms of the wall clock",
            },
        },
    ]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--only", choices=["speed", "capacity"], help="run one of the two benchmarks")
    p.add_argument("--speed-seconds", type=float, default=10.0, help="simulated seconds for the speed run")
    p.add_argument("--seconds", type=float, default=3.0, help="paced seconds per capacity step")
    p.add_argument("--start", type=int, default=8, help="first board count")
    p.add_argument("--step", type=int, default=2, help="board count increment")
    p.add_argument("--max-boards", type=int, default=32)
    p.add_argument("--tick-ms", type=float, default=None, help="tick (default: the runner's adaptive choice)")
    p.add_argument("--lag-p99-ms", type=float, default=30.0, help="bounded-lag criterion: 99th percentile")
    p.add_argument("--lag-max-ms", type=float, default=60.0, help="largest lag allowed")
    p.add_argument("--strict-p99-ms", type=float, default=15.0, help="the strict figure's 99th percentile")
    p.add_argument("--truth", action="store_true", help="collect ground truth into memory as well")
    p.add_argument("--repeat", type=int, default=3, help="speed runs (the best is kept)")
    p.add_argument("--retries", type=int, default=1, help="extra attempts for a board count that fails")
    p.add_argument("--cpu", type=int, default=None, help="CPU to pin to (default: the last one allowed)")
    p.add_argument("--out", default=str(ROOT / "bench" / "results" / "sim.json"))
    args = p.parse_args(argv)

    load_start = os.getloadavg()[0]
    allowed = sorted(os.sched_getaffinity(0))
    cpu = args.cpu if args.cpu is not None else allowed[-1]
    os.sched_setaffinity(0, {cpu})
    tick_s = args.tick_ms / 1e3 if args.tick_ms else None
    results = []
    if args.only in (None, "speed"):
        for null_bus in (False, True):
            r = max(
                (bench_speed(args.speed_seconds, args.truth, null_bus) for _ in range(args.repeat)),
                key=lambda x: x["value"],
            )
            print(json.dumps(r), flush=True)
            results.append(r)
    if args.only in (None, "capacity"):
        results.extend(
            bench_capacity(
                args.seconds,
                args.start,
                args.step,
                args.max_boards,
                args.truth,
                tick_s,
                args.lag_p99_ms,
                args.lag_max_ms,
                args.strict_p99_ms,
                args.retries,
            )
        )
    doc = {
        "benchmark": "sim",
        "git_rev": git_revision(),
        "cpu_model": cpu_model(),
        "cpu_pinned": cpu,
        "cpus_online": os.cpu_count(),
        "load_avg_1m_start": round(load_start, 2),
        "load_avg_1m_end": round(os.getloadavg()[0], 2),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "python_can": can.__version__,
        "default_tick_ms_16_boards": default_tick_s(16, True) * 1e3,
        "command": "python bench/bench_sim.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "results": results,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1) + "\n")
    summary = {
        r["name"]: f"{r['value']} {r['unit']}" + (f" (goal {r['goal']})" if r.get("goal") else "") for r in results
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
