"""Frames from the text that can-utils' ``candump`` prints (pure parsing, no bus).

``solenoid-protocol decode`` reads these lines on stdin, so ``candump can0 | solenoid-protocol
decode`` works with either of candump's two line formats (can-utils ``lib.c``,
``sprint_canframe`` and ``sprint_long_canframe``):

- log format, ``candump -L`` (and the files of ``candump -l``, ``cansend``'s argument)::

      (1700000000.123456) can0 081##10200000088130000      CAN FD: ID##<flags nibble><data>
      (1700000000.123456) can0 081#0200000088130000        classical: ID#<data>
      (1700000000.123456) can0 081#R                       remote request

  optionally followed by `` R``/`` T`` (received/sent, newer candump); the timestamp and
  the interface may be missing (``can0 081#...``, and ``cansend``'s bare ``081##1...``);

- default format, ``candump can0`` (optionally ``-t a|d|z|A``, ``-a``, ``-x``)::

        can0  081   [8]  02 00 00 00 88 13 00 00          classical: length [N]
        can0  201  [64]  07 56 34 12 ...                   CAN FD: length [NN], two digits
      (1700000000.123456)  can0  081   [8]  02 00 ...      with a timestamp
        can0  RX B -  081  [08]  02 00 ...                 with -x (direction, BRS, ESI)

Identifiers of 3 hex digits are 11-bit, of 8 digits 29-bit. The flags nibble of the
log format's FD frames holds BRS (0x1) and ESI (0x2). Nothing here knows the
protocol's messages; :func:`solenoid_protocol.codec.decode` does that.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from .errors import CandumpFormatError

__all__ = ["CandumpFrame", "parse_candump_line", "CANFD_BRS", "CANFD_ESI"]

CANFD_BRS = 0x01  # linux/can.h
CANFD_ESI = 0x02
_CAN_ERR_FLAG = 0x20000000  # an 8-digit id with this bit is an error frame

_TS = r"\((?P<ts>[^)]*)\)"
_LOG = re.compile(
    rf"^\s*(?:{_TS}\s+)?(?:(?P<iface>\S+)\s+)?"
    r"(?P<id>[0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#(?:(?P<fd>#)(?P<flags>[0-9A-Fa-f]))?"
    r"(?P<data>(?:[0-9A-Fa-f]{2}|\.)*|[Rr][0-9A-Fa-f]?)(?:\s+[RT])?\s*$"
)
_DEFAULT = re.compile(
    rf"^\s*(?:{_TS}\s+)?(?P<iface>\S+)\s+(?:(?P<dir>TX|RX)\s+(?P<brs>[B-])\s+(?P<esi>[E-])\s+)?"
    r"(?P<id>[0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})\s+\[(?P<len>\d{1,2})\]"
    r"(?P<rest>.*)$"
)
_HEX_BYTES = re.compile(r"^((?:\s+[0-9A-Fa-f]{2})*)(?:\s+(?:'.*'|ERRORFRAME.*))?\s*$")


@dataclass(frozen=True)
class CandumpFrame:
    """One frame as candump printed it. ``timestamp`` is the text between the parentheses."""

    arbitration_id: int
    data: bytes
    is_fd: bool
    is_extended_id: bool = False
    bitrate_switch: bool | None = None  # None when the line does not say
    is_remote_frame: bool = False
    is_error_frame: bool = False
    channel: str | None = None
    timestamp: str | None = None


def parse_candump_line(line: str) -> CandumpFrame | None:
    """The frame on one line of candump output; ``None`` for a blank line.

    Raises :class:`~solenoid_protocol.errors.CandumpFormatError` naming what is wrong
    with a line in neither format.
    """
    text = line.rstrip("\r\n")
    if not text.strip():
        return None
    m = _LOG.match(text)
    if m is not None:
        return _from_log(m)
    m = _DEFAULT.match(text)
    if m is not None:
        return _from_default(m, text)
    raise CandumpFormatError(f"not a candump line (neither 'ID#DATA' nor 'iface ID [len] DATA'): {text.strip()!r}")


def _id(text: str) -> tuple[int, bool, bool]:
    """(identifier, 29-bit?, error frame?) of candump's 3- or 8-digit hex id."""
    value = int(text, 16)
    if len(text) == 3:
        return value, False, False
    return value & 0x1FFFFFFF, True, bool(value & _CAN_ERR_FLAG)


def _from_log(m: re.Match) -> CandumpFrame:
    arb_id, extended, error = _id(m["id"])
    data_text = m["data"]
    remote = data_text[:1] in ("R", "r")
    fd = m["fd"] is not None
    if remote and fd:
        raise CandumpFormatError(f"a CAN FD frame cannot be a remote request: {m.string.strip()!r}")
    data = b"" if remote else bytes.fromhex(data_text.replace(".", ""))
    if fd and len(data) > 64 or not fd and len(data) > 8:
        raise CandumpFormatError(f"{len(data)} data bytes do not fit a {'CAN FD' if fd else 'classical'} frame")
    flags = int(m["flags"], 16) if fd else 0
    return CandumpFrame(
        arbitration_id=arb_id,
        data=data,
        is_fd=fd,
        is_extended_id=extended,
        bitrate_switch=bool(flags & CANFD_BRS) if fd else False,
        is_remote_frame=remote,
        is_error_frame=error,
        channel=m["iface"],
        timestamp=m["ts"],
    )


def _from_default(m: re.Match, text: str) -> CandumpFrame:
    arb_id, extended, error = _id(m["id"])
    length_text, rest = m["len"], m["rest"]
    length = int(length_text)
    # candump prints a classical frame's length as [%d] and a CAN FD frame's as [%02d].
    fd = len(length_text) == 2
    if rest.strip() == "remote request":
        return CandumpFrame(
            arbitration_id=arb_id,
            data=b"",
            is_fd=False,
            is_extended_id=extended,
            is_remote_frame=True,
            channel=m["iface"],
            timestamp=m["ts"],
        )
    hexes = _HEX_BYTES.match(rest)
    if hexes is None:
        raise CandumpFormatError(f"unreadable data bytes after [{length_text}]: {text.strip()!r}")
    data = bytes.fromhex(hexes.group(1).replace(" ", "").replace("\t", ""))
    if len(data) != length:
        raise CandumpFormatError(f"[{length_text}] announces {length} data bytes, the line has {len(data)}")
    if fd and length > 64 or not fd and length > 8:
        raise CandumpFormatError(f"{length} data bytes do not fit a {'CAN FD' if fd else 'classical'} frame")
    brs = None if m["brs"] is None else m["brs"] == "B"
    return CandumpFrame(
        arbitration_id=arb_id,
        data=data,
        is_fd=fd,
        is_extended_id=extended,
        bitrate_switch=brs,
        is_error_frame=error,
        channel=m["iface"],
        timestamp=m["ts"],
    )
