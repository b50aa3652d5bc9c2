"""``solenoid-protocol``: small command-line helpers around the protocol v1 codec.

    solenoid-protocol dbc-path              # where the shipped DBC is (for cantools, firmware builds)
    solenoid-protocol dbc-path --all-nodes  # the DBC with every node's identifiers (cantools decode/monitor)
    solenoid-protocol busload               # the bus-load table of PROTOCOL.md
    solenoid-protocol decode 203 0107...    # decode one frame (id and payload in hex, as candump prints them)
    candump -L can0 | solenoid-protocol decode   # decode candump lines (-L or default format) from stdin

Pure front end: parsing arguments and printing; the work is done by :mod:`.codec`,
:mod:`.candump` and :mod:`.busload`. Bad arguments exit with status 2 and a one-line
reason, an undecodable frame with status 1. Reading stdin, a line that cannot be
decoded is reported on stderr (with its line number) and the rest are still decoded;
the exit status is then 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Iterable, Sequence
from typing import NoReturn

import numpy as np

from . import __version__, busload, codec
from .candump import CandumpFrame, parse_candump_line
from .errors import DecodeError

PROG = "solenoid-protocol"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        # One line, so scripts and humans see the reason without the usage block.
        self.exit(2, f"{self.prog}: error: {message}\n")


def _hex_int(text: str) -> int:
    try:
        return int(text, 16)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a hexadecimal identifier: {text!r}") from None


def _hex_bytes(text: str) -> bytes:
    cleaned = text.replace(" ", "").replace(".", "").replace(":", "")
    try:
        return bytes.fromhex(cleaned)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a hexadecimal payload: {text!r}") from None


def _fraction(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0 < v <= 1:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], got {text}")
    return v


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return v


def _message_dict(msg: codec.Message) -> dict:
    out = {}
    for f in dataclasses.fields(msg):
        v = getattr(msg, f.name)
        out[f.name] = v.tolist() if isinstance(v, np.ndarray) else v
    return out


def _units(msg: codec.Message) -> dict[str, str]:
    dbc_msg = codec.load_dbc().get_message_by_name(msg.DBC_NAME)
    return {s.name: s.unit for s in dbc_msg.signals if s.unit}


def _print_text(node: int, msg: codec.Message, prefix: str = "") -> None:
    values = _message_dict(msg)
    page = getattr(msg, "PAGE", None)
    title = msg.DBC_NAME + ("" if page is None else f" page {int(page)}")
    print(f"{prefix}{title} from/to node {node} ({type(msg).__name__})")
    units = _units(msg)
    width = max(len(k) for k in values)
    for k, v in values.items():
        unit = f" {units[k]}" if k in units and units[k] not in ("", "LSB") else ""
        print(f"  {k:<{width}} = {v}{unit}")


def _json_object(node: int, msg: codec.Message) -> dict:
    page = getattr(msg, "PAGE", None)
    return {
        "message": msg.DBC_NAME,
        "page": None if page is None else int(page),
        "node_id": node,
        "fields": _message_dict(msg),
    }


def cmd_decode(args: argparse.Namespace) -> int:
    if args.arbitration_id is None and args.payload is None:
        return _decode_stream(sys.stdin, args.json)
    if args.payload is None:
        args.parser.error("give both ID and HEX, or neither to read candump lines from stdin")
    try:
        node, msg = codec.decode(args.arbitration_id, args.payload)
    except DecodeError as err:
        print(f"{PROG}: cannot decode 0x{args.arbitration_id:03X}: {err}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(_json_object(node, msg)))
    else:
        _print_text(node, msg)
    return 0


def _decode_line(line: str) -> tuple[CandumpFrame, int, codec.Message] | None:
    """(candump frame, node, message) of one line; ``None`` for a blank one; DecodeError otherwise."""
    frame = parse_candump_line(line)
    if frame is None:
        return None
    where = f"{frame.channel + ' ' if frame.channel else ''}{frame.arbitration_id:0{8 if frame.is_extended_id else 3}X}"
    # The protocol has 11-bit data frames only; say which rule a frame breaks rather than "unknown id".
    if frame.is_error_frame:
        raise DecodeError(f"{where}: error frame (bus error report, not a protocol frame)")
    if frame.is_remote_frame:
        raise DecodeError(f"{where}: remote request, not used by protocol v1")
    if frame.is_extended_id:
        raise DecodeError(f"{where}: 29-bit identifier, not part of protocol v1")
    try:
        node, msg = codec.decode(frame.arbitration_id, frame.data)
    except DecodeError as err:
        raise DecodeError(f"cannot decode {where}: {err}") from err
    return frame, node, msg


def _decode_stream(stream: Iterable[str], as_json: bool) -> int:
    """Decode candump lines until end of input; every bad line is reported and skipped."""
    bad = 0
    try:
        for line_no, line in enumerate(stream, start=1):
            try:
                got = _decode_line(line)
            except DecodeError as err:
                bad += 1
                print(f"{PROG}: line {line_no}: {err}", file=sys.stderr, flush=True)
                continue
            if got is None:
                continue
            frame, node, msg = got
            if as_json:
                obj = _json_object(node, msg)
                obj.update(arbitration_id=frame.arbitration_id, channel=frame.channel, timestamp=frame.timestamp)
                print(json.dumps(obj))
            else:
                stamp = f"({frame.timestamp}) " if frame.timestamp is not None else ""
                chan = f"{frame.channel} " if frame.channel else ""
                _print_text(node, msg, f"{stamp}{chan}{frame.arbitration_id:03X}: ")
            # Flushed per frame: a live candump pipe should show each frame as it arrives.
            sys.stdout.flush()
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # The reader went away (`... | head`); nothing more to say, and no traceback.
        sys.stderr.close()
        return 1
    return 1 if bad else 0


def cmd_busload(args: argparse.Namespace) -> int:
    print(busload.load_table_markdown(args.stream_rate, args.max_load), end="")
    return 0


def cmd_dbc_path(args: argparse.Namespace) -> int:
    print(codec.all_nodes_dbc_path() if args.all_nodes else codec.dbc_path())
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="Helpers for the solenoid CAN FD protocol v1.")
    parser.add_argument(
        "--version", action="version", version=f"{PROG} {__version__} (protocol v{codec.PROTOCOL_VERSION})"
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    p = sub.add_parser("dbc-path", help="print the path of the shipped DBC")
    p.add_argument(
        "--all-nodes",
        action="store_true",
        help="the derived DBC with each message at every node's identifier (MESSAGE_N<node>), "
        "for tools that match identifiers exactly: cantools decode, cantools monitor",
    )
    p.set_defaults(func=cmd_dbc_path)
    p = sub.add_parser("busload", help="print the worst-case bus-load table")
    p.add_argument(
        "--stream-rate",
        type=_positive,
        default=20_000.0,
        metavar="SPS",
        help="stream rate in sample pairs per second (default 20000)",
    )
    p.add_argument(
        "--max-load",
        type=_fraction,
        default=0.70,
        metavar="FRACTION",
        help="bus load allowed when counting boards (default 0.70)",
    )
    p.set_defaults(func=cmd_busload)
    p = sub.add_parser(
        "decode",
        help="decode one frame, or candump lines from stdin",
        description="Decode one frame given as ID HEX, or, without them, the candump lines on "
        "stdin (candump -L / -l log format or candump's default format).",
    )
    p.add_argument("arbitration_id", type=_hex_int, metavar="ID", nargs="?", help="arbitration id in hex, e.g. 403")
    p.add_argument("payload", type=_hex_bytes, metavar="HEX", nargs="?", help="payload bytes in hex")
    p.add_argument("--json", action="store_true", help="print one JSON object (per frame)")
    p.set_defaults(func=cmd_decode, parser=p)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
