"""``solenoid-sim``: run simulated solenoid drive boards on a CAN bus.

One process, one bus, several boards (``--nodes 1,2,3`` or ``--boards N``), paced to the wall clock
(default) or as fast as possible (``--fast``). The CAN options are python-can's: anything not given
on the command line comes from ``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_BITRATE``... or the python-can
config files. Ground truth is published on Zenoh (``solenoid-truth/sn<serial>/truth``, TRUTH v1); by
default the simulator *listens* on ``tcp/127.0.0.1:7448`` with multicast scouting off, so a test or
benchmark subscriber connects to that endpoint and nothing leaves the host. ``--zenoh-config`` takes
a standard Zenoh JSON5 file instead. Each board's command watchdog defaults to 500 ms, armed by the
first command it receives (``--watchdog-ms 0``: off until a host sends CMD_WATCHDOG). SIGTERM/SIGINT
switch every drive off, flush the truth file and shut the bus down.

Examples::

    solenoid-sim -i socketcan -c vcan0 --nodes 1,2 --scenario weight
    solenoid-sim -i virtual --nodes 1,2 --node-scenario 1=hand_press --node-scenario 2=wall
    solenoid-sim -i udp_multicast -c 239.74.163.2 --bus-option hop_limit=0 --autostream --drive current:0.08
    solenoid-sim -i virtual --fast --duration 10 --no-truth --truth-file truth.npz
    solenoid-sim -i virtual --profile tau0730 --scenario stop --set x_stop_m=0.8e-3 --drive current:0.2
    solenoid-sim -i virtual --family 20 --unit-spread 7          # 20 units of one lot, sn100001..100020
    solenoid-sim -i virtual --unit-spread 7 --unit 13 --hot-start 40   # unit 13 alone (sn100013), 40 K hot

Profiles (``--profile``): ``ds05a`` (CKD DS-05A, the paper's), ``tau0730`` (Chaocheng TAU0730TM-14 /
Adafruit #412), or a TOML path. ``--unit-spread SEED`` turns every board into a unit of the lot
SEED of that profile (``solenoid_sim.profile.family``: turns, gap, spring, friction, resistance,
mass, rest gap drawn with 1-5 % spread), board with node id i being unit i, or unit K with
``--unit K`` (one board, serial base + K); every unit reports the profile's nominal INFO calibration.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

from solenoid_protocol import payloads

from . import canbus
from .spec import DEFAULT_SERIAL_BASE, FIRMWARE_VERSION

log = logging.getLogger("solenoid_sim")

__all__ = ["main", "build_parser"]

_NONIDEALITIES = (
    "saturation",
    "eddy_currents",
    "self_heating",
    "adc_quantisation",
    "adc_noise",
    "dac_staircase",
    "output_filter",
    "supply_limit",
    "viscous_damping",
    "coulomb_friction",
)


class _Parser(argparse.ArgumentParser):
    """Bad arguments: exit 2 with one line naming the problem (``--help`` shows the usage)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def _version() -> str:
    from . import __version__ as pkg

    fw = ".".join(map(str, FIRMWARE_VERSION))
    return f"solenoid-sim {pkg} (firmware {fw}, protocol 1)"


def _nodes(text: str) -> list[int]:
    try:
        nodes = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected node ids like 1,2,3, got {text!r}") from None
    if not nodes or any(not 0 <= n <= 31 for n in nodes):
        raise argparse.ArgumentTypeError(f"node ids must be in 0..31, got {text!r}")
    if len(set(nodes)) != len(nodes):
        raise argparse.ArgumentTypeError(f"duplicate node ids in {text!r}")
    return nodes


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return v


def _drive(text: str) -> tuple[Any, float]:
    from .runner import parse_drive

    try:
        return parse_drive(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="solenoid-sim",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n\n".join(__doc__.split("\n\n")[1:]),
    )
    p.add_argument("--version", action="version", version=_version())
    canbus.add_bus_arguments(p)

    g = p.add_argument_group("boards")
    x = g.add_mutually_exclusive_group()
    x.add_argument("--nodes", type=_nodes, help="node ids, e.g. 1,2,3 (default 1)")
    x.add_argument("--boards", type=int, metavar="N", help="N boards with node ids 1..N")
    x.add_argument(
        "--family",
        type=int,
        metavar="N",
        help="N boards with node ids 1..N that are units 1..N of one lot (--unit-spread SEED, default 0)",
    )
    g.add_argument(
        "--serial-base",
        type=int,
        default=DEFAULT_SERIAL_BASE,
        help=f"serial number = base + node id (default {DEFAULT_SERIAL_BASE})",
    )
    g.add_argument("--profile", default="ds05a", help="profile name (ds05a, tau0730) or TOML path (default ds05a)")
    g.add_argument(
        "--unit-spread",
        type=int,
        default=None,
        metavar="SEED",
        help="each board is a unit of the lot SEED of the profile (manufacturing spread; board i = unit i)",
    )
    g.add_argument(
        "--unit",
        type=int,
        default=None,
        metavar="K",
        help="with --unit-spread and one board: the board is unit K of the lot (serial = serial base + K)",
    )
    g.add_argument(
        "--hot-start",
        type=float,
        default=None,
        metavar="K",
        help="ambient, and so the coil's start temperature, K kelvin above the profile's (e.g. 40)",
    )
    g.add_argument(
        "--coil-temperature",
        type=float,
        default=None,
        metavar="DEGC",
        help="coil temperature at power-on (default ambient); it then relaxes toward ambient",
    )
    g.add_argument(
        "--nvram",
        metavar="PATH",
        help="JSON file holding the boards' stored calibration records across runs (PROTOCOL.md 4.8); "
        "default: memory only",
    )
    g.add_argument(
        "--scenario",
        default=None,
        help="scenario name (free, weight, stop, contact, modulated, shaker, push, hand, ou) or TOML path "
        "(default: no external input)",
    )
    g.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        type=canbus.parse_bus_option,
        metavar="KEY=VALUE",
        help="scenario parameter override (repeatable), e.g. --set on_s=5",
    )
    g.add_argument(
        "--node-scenario",
        dest="node_scenarios",
        action="append",
        default=[],
        type=canbus.parse_bus_option,
        metavar="NODE=SCENARIO",
        help="scenario of one board (repeatable), e.g. --node-scenario 1=hand_sine --node-scenario "
        "2=wall; replaces --scenario (and its --set overrides) for that node",
    )
    g.add_argument(
        "--scenario-drive", action="store_true", help="apply the scenario's suggested drive and excitation at boot"
    )
    g.add_argument("--seed", type=int, default=0, help="noise seed; board i uses seed + node id (default 0)")
    for name in _NONIDEALITIES:
        g.add_argument(
            f"--no-{name.replace('_', '-')}",
            dest=f"no_{name}",
            action="store_true",
            help=f"switch the {name.replace('_', ' ')} non-ideality off",
        )
    g.add_argument("--ideal", action="store_true", help="switch every non-ideality off")

    g = p.add_argument_group("firmware power-on settings")
    g.add_argument("--stream-rate", type=int, default=20000, help="SAMPLES rate, S/s (default 20000)")
    g.add_argument("--exc-amplitude", type=float, default=3.0, help="AC excitation amplitude, V peak (default 3)")
    g.add_argument("--exc-frequency", type=int, default=1000, help="AC excitation frequency, Hz (default 1000)")
    g.add_argument(
        "--watchdog-ms", type=int, default=500, help="command watchdog timeout, ms; 0 disables (default 500)"
    )
    g.add_argument("--autostream", action="store_true", help="start streaming at boot (demo without a host)")
    g.add_argument(
        "--boot-id",
        type=int,
        choices=range(256),
        default=None,
        metavar="0..255",
        help="STATUS boot_id of this boot (default random, as a board's): a host must also see a reboot"
        " that drew the same one (1 in 256)",
    )
    g.add_argument(
        "--drive",
        type=_drive,
        default=None,
        metavar="MODE[:VALUE]",
        help="drive applied at boot: off, voltage:<V> or current:<A>, e.g. current:0.08",
    )

    g = p.add_argument_group("timing")
    x = g.add_mutually_exclusive_group()
    x.add_argument(
        "--realtime",
        dest="realtime",
        action="store_true",
        default=True,
        help="pace the sample clock to the wall clock (default)",
    )
    x.add_argument("--fast", dest="realtime", action="store_false", help="run as fast as possible (needs --duration)")
    g.add_argument("--duration", type=_positive_float, default=None, help="stop after this much board time, s")
    g.add_argument(
        "--tick-ms",
        type=_positive_float,
        default=None,
        help="tick length, ms (default: 1 ms for a few boards, longer for many)",
    )

    g = p.add_argument_group("ground truth (never on the CAN bus)")
    g.add_argument("--truth", dest="truth", action="store_true", default=True, help="publish truth on Zenoh (default)")
    g.add_argument("--no-truth", dest="truth", action="store_false", help="do not publish truth on Zenoh")
    g.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config file (replaces the endpoints below)")
    g.add_argument(
        "--zenoh-listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="loopback endpoint to listen on (repeatable; default tcp/127.0.0.1:7448)",
    )
    g.add_argument(
        "--zenoh-connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="loopback endpoint to connect to (repeatable; with only --zenoh-connect nothing is listened on)",
    )
    g.add_argument(
        "--truth-prefix",
        default=payloads.DEFAULT_TRUTH_PREFIX,
        help=f"key prefix (default {payloads.DEFAULT_TRUTH_PREFIX})",
    )
    g.add_argument("--truth-file", metavar="PATH", help="also record truth to this .npz file (written at exit)")
    g.add_argument(
        "--record",
        metavar="FILE",
        help="write the raw CAN traffic (sent and received) to FILE; format by suffix: .blf, .asc, "
        "candump .log, .csv ...",
    )

    p.add_argument(
        "--log-level",
        default="INFO",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="logging level (default INFO)",
    )
    return p


def _check_args(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    from .stream import check_stream_rate

    if args.boards is not None and not 1 <= args.boards <= 32:
        p.error(f"--boards must be in 1..32, got {args.boards}")
    if args.family is not None and not 1 <= args.family <= 31:
        p.error(f"--family must be in 1..31, got {args.family}")
    if args.family is not None and args.unit_spread is None:
        args.unit_spread = 0
    if args.unit_spread is not None and args.unit_spread < 0:
        p.error(f"--unit-spread must be >= 0, got {args.unit_spread}")
    if args.unit is not None:
        if args.unit_spread is None:
            p.error("--unit needs --unit-spread SEED")
        if args.unit < 0:
            p.error(f"--unit must be >= 0, got {args.unit}")
        if args.family is not None or (args.boards or 1) != 1 or (args.nodes is not None and len(args.nodes) != 1):
            p.error("--unit names the unit of a single board; use --family N for several units")
    if args.hot_start is not None and not -100.0 <= args.hot_start <= 150.0:
        p.error(f"--hot-start must be in -100..150 K, got {args.hot_start}")
    if args.coil_temperature is not None and not -50.0 <= args.coil_temperature <= 200.0:
        p.error(f"--coil-temperature must be in -50..200 degC, got {args.coil_temperature}")
    if not args.realtime and args.duration is None:
        p.error("--fast needs --duration (it would run flat out forever)")
    if args.exc_frequency <= 0 or 200000 % args.exc_frequency:
        p.error(f"--exc-frequency must divide 200000 Hz, got {args.exc_frequency}")
    reason = check_stream_rate(args.stream_rate, 200000, args.exc_frequency)
    if reason:
        p.error(f"--stream-rate: {reason}")
    if not 0 <= args.watchdog_ms <= 60000:
        p.error(f"--watchdog-ms must be in 0..60000, got {args.watchdog_ms}")
    if args.overrides and args.scenario is None:
        p.error("--set needs --scenario")
    nodes = _node_ids(args)
    for key, _ in args.node_scenarios:
        if not (key.isdigit() and int(key) in nodes):
            p.error(f"--node-scenario: node {key!r} is not one of the boards {nodes}")
    if args.zenoh_config and (args.zenoh_listen or args.zenoh_connect):
        p.error("--zenoh-config replaces --zenoh-listen/--zenoh-connect; give one or the other")
    from solenoid_protocol.zenoh_config import check_endpoints

    for what, eps in (("listen", args.zenoh_listen), ("connect", args.zenoh_connect)):
        try:
            check_endpoints(eps or (), what)
        except ValueError as err:  # truth stays on this host unless a config file says otherwise
            p.error(f"--zenoh-{what}: {err} (a session beyond loopback needs --zenoh-config)")


def _node_ids(args: argparse.Namespace) -> list[int]:
    n = args.boards or args.family
    return args.nodes or (list(range(1, n + 1)) if n else [1])


def _profiles(args: argparse.Namespace, nodes: list[int]) -> dict[int, tuple[Any, int]]:
    """Each node's profile and serial number: the named profile, warmer by --hot-start, one unit
    of the lot --unit-spread per board (node id i is unit i, or --unit K)."""
    from .profile import load_profile, unit_profile, with_temperature_offset

    base = load_profile(args.profile)
    if args.hot_start is not None:
        base = with_temperature_offset(base, args.hot_start)
    out = {}
    for n in nodes:
        index = args.unit if args.unit is not None else n
        prof = unit_profile(base, args.unit_spread, index) if args.unit_spread is not None else base
        out[n] = (prof, args.serial_base + index)
    return out


def _board_configs(args: argparse.Namespace) -> list:
    from .plant import Nonidealities
    from .runner import BoardConfig

    nodes = _node_ids(args)
    profiles = _profiles(args, nodes)
    if args.ideal:
        nonideal = Nonidealities.all_off()
    else:
        nonideal = Nonidealities(
            **{
                n: not getattr(args, f"no_{n}")
                for n in _NONIDEALITIES
                if n in {f.name for f in dataclasses.fields(Nonidealities)}
            }
        )
    per_node = {int(k): str(v) for k, v in args.node_scenarios}
    from .nvram import Nvram

    nvram = Nvram(args.nvram) if args.nvram else None  # one file, one entry per board serial
    return [
        BoardConfig(
            node_id=n,
            profile=profiles[n][0],
            scenario=per_node.get(n, args.scenario),
            scenario_overrides={} if n in per_node else dict(args.overrides),
            nonideal=nonideal,
            seed=args.seed + n,
            serial_number=profiles[n][1],
            temperature_c=args.coil_temperature,
            stream_rate_sps=args.stream_rate,
            exc_amplitude_v=args.exc_amplitude,
            exc_frequency_hz=args.exc_frequency,
            watchdog_timeout_ms=args.watchdog_ms,
            autostream=args.autostream,
            boot_id=args.boot_id,
            initial_drive=args.drive,
            scenario_drive=args.scenario_drive,
            nvram=nvram,
        )
        for n in nodes
    ]


def _truth_sink(args: argparse.Namespace):
    from .truth import NpzTruthRecorder, TeeTruthSink, ZenohTruthPublisher, zenoh_config

    sinks = []
    if args.truth:
        if args.zenoh_config:
            conf = zenoh_config(config_file=args.zenoh_config)
        else:
            listen = (
                args.zenoh_listen
                if args.zenoh_listen is not None
                else ([] if args.zenoh_connect else ["tcp/127.0.0.1:7448"])
            )
            conf = zenoh_config(listen=listen, connect=args.zenoh_connect or [])
        sinks.append(ZenohTruthPublisher(conf, prefix=args.truth_prefix))
    if args.truth_file:
        sinks.append(NpzTruthRecorder(args.truth_file))
    if not sinks:
        return None
    return sinks[0] if len(sinks) == 1 else TeeTruthSink(sinks)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _check_args(parser, args)
    logging.basicConfig(
        level=getattr(logging, args.log_level), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    prog = parser.prog

    from .runner import SimRunner

    try:
        configs = _board_configs(args)
        from .runner import build_board

        boards = [build_board(c) for c in configs]
    except (ValueError, OSError) as err:  # profile/scenario errors are ValueErrors
        print(f"{prog}: error: {err}", file=sys.stderr)
        return 2
    try:
        bus = canbus.open_bus(**canbus.bus_options_from_args(args))
        if args.record:
            bus = canbus.RecordingBus(bus, args.record)
    except Exception as err:  # python-can raises several kinds; one line for the user
        print(f"{prog}: error: {err}", file=sys.stderr)
        return 1
    truth = None
    stop = threading.Event()
    try:
        try:
            truth = _truth_sink(args)
        except Exception as err:
            print(f"{prog}: error: cannot open Zenoh session: {err}", file=sys.stderr)
            return 1
        runner = SimRunner(
            bus,
            boards,
            realtime=args.realtime,
            truth=truth,
            tick_s=args.tick_ms / 1e3 if args.tick_ms else None,
            fd=args.fd,
            freeze_gc=args.realtime,
        )

        def on_signal(signum: int, _frame: Any) -> None:
            log.info("signal %d: stopping", signum)
            stop.set()

        old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        log.info(
            "%d board(s) %s on %s (%s), %s, tick %.1f ms",
            len(boards),
            ", ".join(f"node {b.node_id} sn{b.serial_number} ({c.profile.name})" for b, c in zip(boards, configs)),
            bus.channel_info,
            "CAN FD" if args.fd else "classic CAN",
            "real time" if args.realtime else "fast",
            runner.tick_s * 1e3,
        )
        t_wall = time.monotonic()
        runner.start(args.duration)
        try:
            while not stop.wait(0.1):
                if not runner.running:  # the duration is over, or the loop died
                    break
        finally:
            runner.stop()
            for s, h in old.items():
                signal.signal(s, h)
        st = runner.stats
        wall = time.monotonic() - t_wall
        lags = sorted(st.lag_history)
        log.info(
            "stopped at board time %.3f s after %.3f s wall (x%.1f): %d frames sent, %d dropped, "
            "max lag %.1f ms, lag p99 %.1f ms, %d late ticks",
            runner.t_s,
            wall,
            runner.t_s / wall if wall > 0 else 0,
            st.frames_sent,
            st.frames_dropped,
            st.lag_max_s * 1e3,
            (lags[min(len(lags) - 1, int(0.99 * len(lags)))] if lags else 0.0) * 1e3,
            st.late_ticks,
        )
        return 1 if runner.errors else 0
    finally:
        if truth is not None:
            truth.close()
        bus.shutdown()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
