"""Command bodies out, service replies in: pure functions, no session.

The service answers a command query on ``<prefix>/<board>/cmd/<verb>`` with ``{"ok": true,
"board": ..., "command": ..., "sent": [...]}`` or with an error reply ``{"ok": false, "error":
"..."}``, and an info query on ``<prefix>/<board>/info`` with the board's record (PROTOCOL.md,
section 6; the service's ``commands.py`` documents each verb's body). Building a body and reading
a reply are kept apart from sending, so every rule here is testable without Zenoh.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from solenoid_protocol import DecodeError
from solenoid_protocol.payloads import COMMAND_VERBS, decode_json, encode_json

from .errors import CommandRejected, InvalidArgument, UnknownBoardError

# The one refusal a caller wants to tell apart from the others gets its own exception. The service
# names it by its reason code; a service from before reason codes only in these words (its _info
# reply still has no code).
UNKNOWN_BOARD_CODE = "unknown_board"
UNKNOWN_BOARD_PREFIX = "unknown board"


def command_body(verb: str, fields: Mapping[str, Any] | None = None) -> bytes:
    """The JSON body of one command; :class:`InvalidArgument` for an unknown verb or a non-finite number.

    Range checks are the service's (its ``[limits]``), so that a refusal carries the service's reason.
    """
    if verb not in COMMAND_VERBS:
        raise InvalidArgument(f"unknown command verb {verb!r}; expected one of {', '.join(COMMAND_VERBS)}")
    body = dict(fields or {})
    for key, value in body.items():
        if isinstance(value, bool) or not isinstance(value, (int, float, str)):
            raise InvalidArgument(f"{verb}.{key}: expected a number, got {type(value).__name__}")
        if isinstance(value, float) and not math.isfinite(value):
            raise InvalidArgument(f"{verb}.{key}: must be finite, got {value}")
    return encode_json(body)


@dataclass(frozen=True)
class CommandReply:
    """The service's acceptance of one command."""

    board: str
    command: str
    sent: tuple[str, ...]  # the protocol v1 messages the service sent the board, by name
    raw: Mapping[str, Any] = field(repr=False)


def _object(payload: bytes, what: str) -> dict:
    obj = decode_json(payload)
    if not isinstance(obj, dict):
        raise DecodeError(f"{what}: expected a JSON object, got {type(obj).__name__}")
    return obj


def is_unknown_board(payload: bytes) -> bool:
    """Whether an error reply says "unknown board" (reason code, or the words of an older service).

    With services on several hosts every one answers a board's key, and those without the board
    say so: that is the verdict only when no service has it (the client's query keeps waiting)."""
    try:
        obj = decode_json(payload)
    except DecodeError:
        return False
    if not isinstance(obj, dict):
        return False
    code, reason = obj.get("reason"), obj.get("error")
    if isinstance(code, str):
        return code == UNKNOWN_BOARD_CODE
    return isinstance(reason, str) and reason.startswith(UNKNOWN_BOARD_PREFIX)


def rejection(board: str, verb: str, obj: Mapping[str, Any]) -> CommandRejected:
    """The exception for a refusal ``obj`` (the service's error reply)."""
    reason = obj.get("error")
    if not isinstance(reason, str) or not reason:
        reason = f"rejected without a reason: {dict(obj)}"
    code = obj.get("reason")
    unknown = code == UNKNOWN_BOARD_CODE if isinstance(code, str) else reason.startswith(UNKNOWN_BOARD_PREFIX)
    cls = UnknownBoardError if unknown else CommandRejected
    return cls(board, verb, reason, dict(obj))


def parse_command_reply(board: str, verb: str, ok: bool, payload: bytes) -> CommandReply:
    """Read one reply to a command query; raises what the reply says went wrong.

    Parameters
    ----------
    ok : bool
        True for a Zenoh ok reply, False for an error reply.
    payload : bytes
        The reply's body.
    """
    obj = _object(payload, f"reply to {board}/cmd/{verb}")
    if not ok or obj.get("ok") is not True:
        raise rejection(board, verb, obj)
    sent = obj.get("sent", [])
    if not isinstance(sent, list) or not all(isinstance(s, str) for s in sent):
        raise DecodeError(f"reply to {board}/cmd/{verb}: 'sent' must be a list of message names, got {sent!r}")
    return CommandReply(
        board=str(obj.get("board", board)), command=str(obj.get("command", verb)), sent=tuple(sent), raw=obj
    )


@dataclass(frozen=True)
class BoardInfo:
    """A board as the service knows it: its INFO record, the calibration in use, the service's config."""

    board: str  # "sn<serial>"
    node: int  # CAN node id
    channel: str  # the service's label for the CAN channel
    identity: Mapping[str, Any]  # INFO page 0 (serial_number, rates, excitation...)
    scaling: Mapping[str, Any]  # INFO page 1 (ADC scaling and limits)
    stored_calibration: Mapping[str, Any]  # INFO page 2: what the board stores
    calibration: Mapping[str, Any] | None  # what the service estimates with (None: no pipeline yet)
    config: Mapping[str, Any]  # the service's estimation, limits, stream, keepalive
    health: Mapping[str, Any]  # the board's health record at the time of the query
    raw: Mapping[str, Any] = field(repr=False)

    @property
    def serial_number(self) -> int:
        return int(self.identity["serial_number"])


def _take(obj: Mapping[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if key not in obj:
        raise DecodeError(f"{where}: missing field {key!r}")
    v = obj[key]
    if not isinstance(v, kind) or isinstance(v, bool) and kind is int:
        raise DecodeError(f"{where}.{key}: expected {getattr(kind, '__name__', kind)}, got {type(v).__name__}")
    return v


def parse_info_reply(board: str, ok: bool, payload: bytes) -> BoardInfo:
    """Read the reply to an info query: a :class:`BoardInfo`, or :class:`UnknownBoardError`."""
    where = f"info of {board}"
    obj = _object(payload, where)
    if not ok:
        raise rejection(board, "info", obj)
    info = _take(obj, "info", dict, where)
    identity = _take(info, "identity", dict, where + ".info")
    _take(identity, "serial_number", int, where + ".info.identity")
    cal = obj.get("calibration")
    if cal is not None and not isinstance(cal, dict):
        raise DecodeError(f"{where}.calibration: expected an object or null, got {type(cal).__name__}")
    return BoardInfo(
        board=_take(obj, "board", str, where),
        node=_take(obj, "node", int, where),
        channel=_take(obj, "channel", str, where),
        identity=identity,
        scaling=_take(info, "scaling", dict, where + ".info"),
        stored_calibration=_take(info, "calibration", dict, where + ".info"),
        calibration=cal,
        config=_take(obj, "config", dict, where),
        health=_take(obj, "health", dict, where),
        raw=obj,
    )
