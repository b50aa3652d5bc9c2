"""``solenoid-bilateral``: a 4-channel bilateral controller between two boards of a solenoid-service.

The master's external force (the operator's hand) and the slave's (its environment) are made
opposite and equal, and the slave follows the master's position (the law, its bounds and its
deadlines: solenoid_client.bilateral.core). Telemetry is published on
``<prefix>/bilateral/<name>/telemetry`` (PROTOCOL.md section 6). SIGUSR1 re-arms the controller
after a trip; SIGTERM/SIGINT switch both drives off and exit.

Examples::

    solenoid-bilateral --master sn100001 --slave sn100002
    solenoid-bilateral --master sn100001 --slave sn100002 --gains gains.toml --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from collections.abc import Sequence
from typing import NoReturn

from .. import __version__
from ..errors import ClientError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, exit 2
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        sys.exit(2)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="solenoid-bilateral",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n\n".join(__doc__.split("\n\n")[1:]),
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    p.add_argument("--master", required=True, metavar="BOARD", help="the operator's board, e.g. sn100001")
    p.add_argument("--slave", required=True, metavar="BOARD", help="the environment's board, e.g. sn100002")
    p.add_argument("--gains", metavar="FILE", help="TOML with [gains] and [safety] tables (core.Gains, SafetyConfig)")
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint of the service (default tcp/127.0.0.1:7447; repeatable)",
    )
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config file instead")
    p.add_argument("--prefix", default="solenoid", help="the service's key prefix (default solenoid)")
    p.add_argument("--name", default="default", help="the controller's name in its telemetry key")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--wait", type=float, default=10.0, help="how long to wait for the boards, s (default 10)")
    p.add_argument(
        "--inject-delay-ms",
        type=float,
        default=0.0,
        metavar="MS",
        help="extra one-way delay on every command, ms (a delay-margin test; default 0)",
    )
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


def main(argv: Sequence[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    from ..client import Client
    from .core import Gains, SafetyConfig, load_gains_file
    from .runtime import BilateralRuntime

    if args.master == args.slave:
        p.error(f"--master and --slave must be two boards, got {args.master} twice")
    if args.duration is not None and not args.duration > 0:
        p.error(f"--duration must be > 0, got {args.duration}")
    if not (0.0 <= args.inject_delay_ms <= 1000.0):
        p.error(f"--inject-delay-ms must be in 0..1000, got {args.inject_delay_ms}")
    for opt in ("master", "slave"):
        v = getattr(args, opt)
        if not v or any(c in v for c in "/*$?# "):
            p.error(f"--{opt}: expected a board name such as sn100001, got {v!r}")
    try:
        gains, safety = load_gains_file(args.gains) if args.gains else (Gains(), SafetyConfig())
    except ClientError as err:
        p.error(str(err))
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        client = Client(args.connect, config=args.zenoh_config, prefix=args.prefix)
    except ClientError as err:
        p.error(str(err))
    with client:
        rt = BilateralRuntime(
            client, args.master, args.slave, gains, safety, name=args.name, inject_delay_s=args.inject_delay_ms / 1000.0
        )
        try:
            rt.connect(timeout_s=args.wait)
        except ClientError as err:
            sys.stderr.write(f"solenoid-bilateral: error: {err}\n")
            return 1
        signal.signal(signal.SIGTERM, lambda *_: rt.stop())
        signal.signal(signal.SIGINT, lambda *_: rt.stop())
        signal.signal(signal.SIGUSR1, lambda *_: rt.rearm())
        logging.getLogger("solenoid_bilateral").info(
            "bilateral %s -> %s running; telemetry on %s", args.master, args.slave, rt.telemetry_key
        )
        rt.run(args.duration)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
