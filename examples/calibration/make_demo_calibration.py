"""Regenerate ``demo-board.toml``: the demo board's calibration, made by ``solenoid-calibrate``.

The demo (``examples/demo.py``) simulates one DS-05A board: profile ``ds05a``, node 1, serial
100001 (``sn100001``). This script calibrates that same board the way a user with a calibration
stage would (the bench's ``tool`` procedure, ``bench/src/solenoid_bench/calib.py``), with the
project's own tool run through its ``main`` exactly as the console script runs it:

1. ``solenoid-calibrate --positioner``: the simulator's slow full-stroke ``shaker`` scenario is
   the stage and its ground truth (TRUTH v1 on a loopback Zenoh port) the laser sensor; the tool
   holds currents 0 .. 0.25 A and fits a surface ``x(L, I_dc)`` over the whole stroke. A DC sweep
   alone would only visit the DC equilibria, where position and current change together, and the
   demo's weight holds the mover at a gap the free mover only reaches at a higher current.
2. ``solenoid-calibrate --position-model`` that surface, on the free mover (no scenario): the DC
   sweep that fits the force law's ``alpha`` and ``x0`` (a bias ``dx0`` is a force bias ``k dx0``).

Everything runs in this process: the simulated board and the tool share a python-can ``virtual``
bus (no packet leaves the process), and Zenoh uses explicit 127.0.0.1 endpoints with multicast
scouting off. Takes 2-3 minutes; it needs the simulator paced to the wall clock, so run it on an
idle machine. Usage::

    .venv/bin/python examples/calibration/make_demo_calibration.py [--out examples/calibration/demo-board.toml]
"""

from __future__ import annotations

import argparse
import socket
import sys
import tempfile
import uuid
from pathlib import Path

HERE = Path(__file__).resolve().parent
#: The demo board (keep equal to ``examples/demo.py``'s ``BoardConfig``).
NODE = 1
PROFILE = "ds05a"
BOARD = "sn100001"
INDUCTANCE_METHOD = "impedance"
#: The stage: centred in the 0-5 mm stroke, 0.2 mm short of each end, one period per held current.
STAGE = {"center_m": 2.5e-3, "amplitude_m": 2.3e-3, "frequency_hz": 0.2}
POSITIONER_ARGS = ["--positioner", "--steps", "5", "--max-current-a", "0.25", "--dwell-s", "5", "--settle-s", "0.3"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tool_config(path: Path, channel: str) -> Path:
    """The tool's service configuration: the virtual channel, loopback Zenoh, tolerant timing.

    ``protocol = "CAN_FD"``: python-can's virtual bus reports CAN 2.0 unless told otherwise and
    the service refuses a channel that cannot carry FD frames. The tolerant staleness and board
    watchdog let a briefly stalled process (a busy machine) cost a re-measured level, not the run.
    """
    path.write_text(
        "\n".join(
            [
                "[service]",
                'name = "demo-calibration"',
                'log_level = "warning"',
                "[[can]]",
                'interface = "virtual"',
                f'channel = "{channel}"',
                'options = { protocol = "CAN_FD" }',
                "[zenoh]",
                f'listen = ["tcp/127.0.0.1:{free_port()}"]',
                "connect = []",
                "multicast_scouting = false",
                "[estimation]",
                f'inductance_method = "{INDUCTANCE_METHOD}"',
                "stale_after_s = 3.0",
                "[keepalive]",
                "board_watchdog_ms = 5000",
            ]
        )
        + "\n"
    )
    return path


def run_tool(work: Path, scenario: str | None, overrides: dict, args: list[str]) -> int:
    """One tool run against a fresh (cold) simulated demo board; the tool's exit status."""
    import can

    from solenoid_service.tools import calibrate
    from solenoid_sim.runner import BoardConfig, SimRunner
    from solenoid_sim.truth import ZenohTruthPublisher, zenoh_config

    channel = f"demo-calibration-{uuid.uuid4().hex[:8]}"
    port = free_port()
    bus = can.Bus(interface="virtual", channel=channel)
    publisher = ZenohTruthPublisher(zenoh_config(listen=[f"tcp/127.0.0.1:{port}"]))
    board = BoardConfig(node_id=NODE, profile=PROFILE, scenario=scenario, scenario_overrides=overrides, seed=1)
    runner = SimRunner(bus, [board], realtime=True, truth=publisher)
    cfg = tool_config(work / f"calibrate-{uuid.uuid4().hex[:6]}.toml", channel)
    runner.start()
    try:
        return calibrate.main(
            [
                "--config",
                str(cfg),
                "--board",
                BOARD,
                "--reference-connect",
                f"tcp/127.0.0.1:{port}",
                "--online-timeout-s",
                "30",
                *args,
            ]
        )
    finally:
        runner.stop()
        publisher.close()
        bus.shutdown()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=HERE / "demo-board.toml", help="calibration file (default %(default)s)")
    ap.add_argument(
        "--plot-dir",
        type=Path,
        default=None,
        help="where the tool's PNGs go (default: a temporary directory, discarded)",
    )
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="demo-calibration-") as tmp:
        work = Path(tmp)
        plots = args.plot_dir or work
        plots.mkdir(parents=True, exist_ok=True)
        surface = work / "demo-board-surface.toml"
        stage = [a for key, val in STAGE.items() for a in ("--set", f"{key}={val}")]
        print(f"1/2 solenoid-calibrate {' '.join(POSITIONER_ARGS)} on the shaker stage ({' '.join(stage)})", flush=True)
        rc = run_tool(
            work,
            "shaker",
            STAGE,
            [*POSITIONER_ARGS, "--out", str(surface), "--plot", str(plots / "demo-board-surface.png")],
        )
        if rc != 0:
            print(f"make_demo_calibration: the positioner run failed (exit {rc})", file=sys.stderr)
            return rc
        print("2/2 solenoid-calibrate --position-model <surface> on the free mover", flush=True)
        rc = run_tool(
            work,
            None,
            {},
            ["--position-model", str(surface), "--out", str(args.out), "--plot", str(plots / "demo-board.png")],
        )
        if rc != 0:
            print(f"make_demo_calibration: the force-law sweep failed (exit {rc})", file=sys.stderr)
            return rc
    print(f"calibration written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
