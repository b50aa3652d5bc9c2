"""``solenoid-service``: run the daemon (or replay a recording offline).

Exit codes: 0 clean stop (SIGTERM/SIGINT), 2 bad arguments or configuration
(one line on stderr saying which key and why), 1 unexpected failure.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import logging
import os
import signal
import sys
import threading

from . import __version__
from .config import load_config
from .errors import ServiceError
from .logsetup import setup_logging

log = logging.getLogger("solenoid_service")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="solenoid-service",
        description="Sensorless position/force estimation for solenoid boards: CAN FD in, Eclipse Zenoh out.",
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    p.add_argument("--config", metavar="FILE", help="service configuration (TOML); default: built-in loopback config")
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"), help="overrides service.log_level")
    p.add_argument(
        "--record",
        metavar="FILE",
        help="write the raw CAN traffic to FILE (format by suffix: .blf, .asc, .log, .csv, ...)",
    )
    p.add_argument("--check-config", action="store_true", help="validate the configuration and exit")
    sub = p.add_subparsers(dest="command")
    r = sub.add_parser("replay", help="run the pipeline offline on a CAN recording, as fast as possible")
    r.add_argument("file", help="recording (.blf, .asc, .log, .csv, ... as python-can's LogReader reads)")
    r.add_argument("--out", metavar="FILE", help="write estimates to FILE (.npz or .csv) and a PNG plot beside it")
    r.add_argument("--publish", action="store_true", help="also publish the estimates on Zenoh")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cfg = load_config(args.config)
        if args.log_level:
            cfg = dataclasses.replace(cfg, log_level=args.log_level)
        if args.record:
            cfg = dataclasses.replace(cfg, record=args.record)
    except ServiceError as err:
        print(f"solenoid-service: {err}", file=sys.stderr)
        return 2
    if args.check_config:
        print(f"configuration OK: {len(cfg.can)} CAN channel(s), prefix {cfg.prefix!r}")
        return 0
    setup_logging(cfg.log_level)
    if args.command == "replay":
        from .tools.replay import replay_main

        return replay_main(cfg, args)
    return run(cfg)


def run(cfg) -> int:
    from .runtime.realtime import apply_realtime

    stop = threading.Event()

    def on_signal(signum, _frame):
        log.info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        # Before the service starts its threads: they, python-can's and Zenoh's inherit it (threads
        # that exist already, such as OpenBLAS's pool, are set one by one).
        rt = apply_realtime(cfg.realtime)
        if cfg.realtime != type(cfg.realtime)():
            log.info(
                "realtime: CPUs %s, policy %s priority %d, locked %s KiB",
                rt["cpu_affinity"],
                rt["scheduling_policy"],
                rt["scheduling_priority"],
                rt["locked_memory_kib"],
            )
        from .runtime.service import Service

        svc = Service(cfg)
        svc.start()
        # What start-up made (modules, sessions, the config) lives as long as the process: out of
        # the cyclic collector's sight, its full collections scan only what the running service
        # makes (numba and scipy alone are ~75k objects), and each is that much shorter a pause
        # of ingest and publishing.
        gc.collect()
        gc.freeze()
    except ServiceError as err:
        print(f"solenoid-service: {err}", file=sys.stderr)
        return 2
    try:
        stop.wait()
    finally:
        svc.stop()
    # Everything is closed and flushed; skip the interpreter's module teardown (hundreds of ms
    # with numba, Zenoh and numpy loaded, seconds on a busy host) so SIGTERM ends within 1 s.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


if __name__ == "__main__":
    sys.exit(main())
