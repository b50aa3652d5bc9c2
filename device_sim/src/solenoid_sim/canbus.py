"""The simulator's one hardware seam: building a python-can bus and framing protocol v1 on it.

Only this module knows python-can backends. :func:`open_bus` hands the options the user gave
explicitly to ``can.Bus(...)``, which fills the rest from ``CAN_INTERFACE``/``CAN_CHANNEL``/
``CAN_BITRATE``... and the python-can config files (``can.util.load_config``). The rest of the
simulator sees a ``can.BusABC``: :func:`to_message` / :class:`FrameSender` turn the board's
``(arbitration_id, payload)`` pairs into CAN FD frames with bit-rate switching, and
:func:`install_command_filters` keeps the receive path to the protocol's command identifiers
where the backend can filter natively.
"""

from __future__ import annotations

import argparse
import copy
import ctypes
import logging
import socket
import struct
import sys
import time
from collections.abc import Iterable
from typing import Any

import can

from solenoid_protocol.codec import MessageType

log = logging.getLogger(__name__)

__all__ = [
    "open_bus",
    "add_bus_arguments",
    "bus_options_from_args",
    "to_message",
    "FrameSender",
    "COMMAND_FILTERS",
    "install_command_filters",
    "parse_bus_option",
]

#: One filter per command message type: base id, all 32 node ids (mask keeps the upper 6 bits).
COMMAND_FILTERS = [
    {"can_id": int(t), "can_mask": 0x7E0, "extended": False} for t in MessageType if t.name.startswith("CMD_")
]


def open_bus(
    interface: str | None = None,
    channel: Any = None,
    *,
    fd: bool | None = True,
    bitrate: int | None = None,
    data_bitrate: int | None = None,
    config_context: str | None = None,
    can_filters: list | None = None,
    **options: Any,
) -> can.BusABC:
    """A ``can.BusABC`` for the given options (``None`` = let python-can's configuration decide).

    Parameters
    ----------
    interface, channel : optional
        python-can backend and channel (``"socketcan"``/``"can0"``, ``"virtual"``,
        ``"udp_multicast"``/``"239.74.163.2"``...). Unset: ``CAN_INTERFACE``/``CAN_CHANNEL`` or a
        config file.
    fd : bool, optional
        CAN FD (default ``True``: protocol v1 frames are FD with BRS).
    bitrate, data_bitrate : int, optional
        Nominal and data-phase bit rates (socketcan ignores them: set them with ``ip link``).
    config_context : str, optional
        Section of the python-can config file to use.
    **options
        Further backend keyword arguments (e.g. ``hop_limit=0`` for ``udp_multicast``).
    """
    kwargs: dict[str, Any] = {
        k: v
        for k, v in dict(
            interface=interface,
            channel=channel,
            fd=fd,
            bitrate=bitrate,
            data_bitrate=data_bitrate,
            config_context=config_context,
            can_filters=can_filters,
        ).items()
        if v is not None
    }
    kwargs.update(options)
    try:
        return can.Bus(**kwargs)
    except (can.CanError, ValueError, OSError, ImportError, NotImplementedError) as err:
        raise can.CanInitializationError(f"cannot open CAN bus with {kwargs}: {err}") from err


#: Backends whose filters run in the kernel or the adapter: frames that do not match never reach
#: ``recv``. With the others python-can filters in software, and ``recv(timeout=0)`` returns
#: ``None`` on the first frame that does not match, which would starve a draining loop.
_NATIVE_FILTER_BACKENDS = ("SocketcanBus", "KvaserBus", "PcanBus", "VectorBus", "IXXATBus", "NicanBus")


def install_command_filters(bus: can.BusABC) -> bool:
    """Keep only protocol v1 command frames if the backend filters natively; report whether it did.

    ``udp_multicast`` filters in software only, after decoding every datagram into a
    ``can.Message``, and multicast loopback hands the simulator each frame it sends: most of
    what it receives is its own SAMPLES. On Linux a socket filter drops those in the kernel
    (:func:`udp_command_filter`).
    """
    if type(bus).__name__ == "UdpMulticastBus":
        return attach_udp_command_filter(bus)
    if type(bus).__name__ not in _NATIVE_FILTER_BACKENDS:
        return False
    try:
        bus.set_filters(COMMAND_FILTERS)
    except (can.CanError, NotImplementedError, OSError) as err:  # pragma: no cover - adapter specific
        log.debug("command filters not installed: %s", err)
        return False
    return True


#: Identifier range of the protocol's commands (CMD_SET_DRIVE .. CMD_CAL_COMMIT, every node id).
_CMD_BASES = sorted(int(t) for t in MessageType if t.name.startswith("CMD_"))
COMMAND_ID_RANGE = (_CMD_BASES[0], _CMD_BASES[-1] | 0x1F)
assert _CMD_BASES == list(range(_CMD_BASES[0], _CMD_BASES[-1] + 1, 0x20)), "command bases must be contiguous"

# Classic BPF (linux/filter.h): opcodes used below.
_BPF_LDB, _BPF_LDH, _BPF_LDW = 0x30, 0x28, 0x20  # ld{b,h,w} [k], absolute
_BPF_JEQ, _BPF_JGE, _BPF_JGT = 0x15, 0x35, 0x25  # if A ==/>=/> k goto jt else jf
_BPF_RET = 0x06
_SO_ATTACH_FILTER = 26
_UDP_HEADER = 8  # a UDP socket's filter sees the datagram from its UDP header on


def udp_command_filter(id_range: tuple[int, int] = COMMAND_ID_RANGE) -> list[tuple[int, int, int, int]]:
    """A classic BPF program (``(code, jt, jf, k)`` rows) that drops a python-can
    ``udp_multicast`` datagram whose frame identifier lies outside ``id_range``.

    python-can packs a frame as a msgpack map whose first two entries are ``timestamp`` (a
    float64) and ``arbitration_id``, so the identifier sits at a fixed offset. The program checks
    that layout byte for byte and drops only a datagram that has it and an identifier outside
    the range; anything else (another layout, another python-can version) is accepted and left to
    the software check in :meth:`SimRunner._dispatch <solenoid_sim.runner.SimRunner>`. So the
    filter can only take away frames the simulator would ignore.
    """
    lo, hi = id_range
    layout = [  # (load, payload offset, value): b"\x8b\xa9timestamp\xcb" <8 bytes> b"\xaearbitration_id"
        (_BPF_LDB, 0, 0x8B),
        (_BPF_LDW, 1, 0xA974696D),
        (_BPF_LDW, 5, 0x65737461),
        (_BPF_LDH, 9, 0x6D70),
        (_BPF_LDB, 11, 0xCB),
        (_BPF_LDW, 20, 0xAE617262),
        (_BPF_LDW, 24, 0x69747261),
        (_BPF_LDW, 28, 0x74696F6E),
        (_BPF_LDH, 32, 0x5F69),
        (_BPF_LDB, 34, 0x64),
    ]
    code: list[tuple[int, str | None, str | None, int]] = []  # jump targets by label; None: next
    labels: dict[str, int] = {}

    def load(op: int, offset: int) -> None:
        code.append((op, None, None, _UDP_HEADER + offset))

    for op, offset, value in layout:
        load(op, offset)
        code.append((_BPF_JEQ, None, "accept", value))
    load(_BPF_LDB, 35)  # the identifier: a positive fixint, or uint8 (0xcc) / uint16 (0xcd) + value
    code.append((_BPF_JGE, None, "range", 0x80))
    code.append((_BPF_JEQ, None, "uint16", 0xCC))
    load(_BPF_LDB, 36)
    code.append((_BPF_JGE, "range", "range", 0))  # always true: on to the range test
    labels["uint16"] = len(code)
    code.append((_BPF_JEQ, None, "accept", 0xCD))
    load(_BPF_LDH, 36)
    labels["range"] = len(code)
    code.append((_BPF_JGE, None, "drop", lo))
    code.append((_BPF_JGT, "drop", "accept", hi))
    labels["accept"] = len(code)
    code.append((_BPF_RET, None, None, 0xFFFFFFFF))  # the whole datagram
    labels["drop"] = len(code)
    code.append((_BPF_RET, None, None, 0))

    def rel(i: int, target: str | None) -> int:
        return 0 if target is None else labels[target] - i - 1

    return [(op, rel(i, jt), rel(i, jf), k) for i, (op, jt, jf, k) in enumerate(code)]


def attach_udp_command_filter(bus: can.BusABC) -> bool:
    """Attach :func:`udp_command_filter` to a ``udp_multicast`` bus's socket (Linux); report
    whether it was. The socket stays python-can's: only a duplicate of its descriptor is used."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        fd = bus.fileno()
    except (AttributeError, NotImplementedError, OSError):
        return False
    if fd < 0:
        return False
    rows = udp_command_filter()
    prog = ctypes.create_string_buffer(b"".join(struct.pack("HBBI", *r) for r in rows))
    fprog = struct.pack("HL", len(rows), ctypes.addressof(prog))
    try:
        sock = socket.socket(fileno=socket.dup(fd))
        try:
            sock.setsockopt(socket.SOL_SOCKET, _SO_ATTACH_FILTER, fprog)
        finally:
            sock.close()
    except OSError as err:  # an old or unusual kernel: the software check still runs
        log.debug("udp_multicast command filter not attached: %s", err)
        return False
    return True


def parse_bus_option(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` -> ``(key, value)``; the value is an int, float or bool when it reads as one."""
    key, sep, raw = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    value: Any = raw
    low = raw.lower()
    if low in ("true", "false"):
        value = low == "true"
    else:
        for conv in (int, float):
            try:
                value = conv(raw)
                break
            except ValueError:
                pass
    return key.strip(), value


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The python-can options of a command line (unset ones fall back to env/config files)."""
    g = parser.add_argument_group("CAN bus (python-can; unset options come from CAN_* env / config files)")
    g.add_argument("-i", "--interface", help="python-can interface, e.g. socketcan, virtual, udp_multicast")
    g.add_argument("-c", "--channel", help="channel, e.g. can0, vcan0, 239.74.163.2")
    g.add_argument("--fd", dest="fd", action="store_true", default=True, help="CAN FD (default)")
    g.add_argument("--no-fd", dest="fd", action="store_false", help="classic CAN (SAMPLES need FD)")
    g.add_argument("--bitrate", type=int, help="nominal bit rate, bit/s")
    g.add_argument("--data-bitrate", type=int, help="CAN FD data-phase bit rate, bit/s")
    g.add_argument("--can-config-context", dest="config_context", help="section of the python-can config file")
    g.add_argument(
        "--bus-option",
        dest="bus_options",
        action="append",
        default=[],
        type=parse_bus_option,
        metavar="KEY=VALUE",
        help="extra backend argument, e.g. hop_limit=0 (repeatable)",
    )


def bus_options_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """Keyword arguments for :func:`open_bus` from :func:`add_bus_arguments`' options."""
    opts: dict[str, Any] = dict(
        interface=args.interface,
        channel=args.channel,
        fd=args.fd,
        bitrate=args.bitrate,
        data_bitrate=args.data_bitrate,
        config_context=args.config_context,
    )
    opts.update(dict(args.bus_options))
    return opts


def to_message(arbitration_id: int, data: bytes, fd: bool = True) -> can.Message:
    """A protocol v1 frame: 11-bit id, CAN FD with bit-rate switching."""
    return can.Message(
        arbitration_id=arbitration_id, data=data, is_extended_id=False, is_fd=fd, bitrate_switch=fd, check=False
    )


class FrameSender:
    """Sends frames without ever blocking the simulation; a full transmit queue drops the frame.

    ``send`` returns ``False`` when the frame was dropped (``can.CanOperationError``: buffer full
    or a recipient's queue full); other bus errors are logged, rate-limited, and count as drops.
    """

    def __init__(self, bus: can.BusABC, fd: bool = True, timeout_s: float = 0.0):
        self.bus = bus
        self.fd = fd
        self.timeout_s = timeout_s
        self.dropped = 0
        self.errors = 0
        self._last_log = 0.0

    def send(self, arbitration_id: int, data: bytes) -> bool:
        try:
            self.bus.send(to_message(arbitration_id, data, self.fd), timeout=self.timeout_s)
            return True
        except can.CanOperationError:
            self.dropped += 1
            return False
        except can.CanError as err:
            self.errors += 1
            now = time.monotonic()
            if now - self._last_log > 5.0:
                self._last_log = now
                log.warning("CAN send failed (%d errors so far): %s", self.errors, err)
            return False

    def send_all(self, frames: Iterable[tuple[int, bytes]]) -> list[bool]:
        return [self.send(a, d) for a, d in frames]

    def send_rows(self, arbitration_id: int, rows: Any) -> int:
        """Send each row of a ``(n, 64)`` payload array with one identifier; return how many were
        dropped. The hot path: one Message per frame and nothing else."""
        send, msg_cls, fd, timeout = self.bus.send, can.Message, self.fd, self.timeout_s
        dropped = 0
        for row in rows:
            try:
                send(
                    msg_cls(
                        arbitration_id=arbitration_id,
                        data=bytearray(row),
                        is_extended_id=False,
                        is_fd=fd,
                        bitrate_switch=fd,
                        check=False,
                    ),
                    timeout=timeout,
                )
            except can.CanOperationError:
                dropped += 1
            except can.CanError as err:
                dropped += 1
                self.errors += 1
                now = time.monotonic()
                if now - self._last_log > 5.0:
                    self._last_log = now
                    log.warning("CAN send failed (%d errors so far): %s", self.errors, err)
        self.dropped += dropped
        return dropped


class RecordingBus(can.BusABC):
    """A bus that writes every frame it sends and receives to a python-can ``Logger``.

    ``--record FILE``: any format :class:`can.Logger` picks by suffix (``.blf``, ``.asc``,
    candump ``.log``, ``.csv`` ...). The wrapped bus does the filtering and the I/O; this
    class only copies frames to the log, so the simulation sees the bus exactly as before.
    """

    def __init__(self, inner: can.BusABC, path: str):
        import threading

        self.inner = inner
        self._log = can.Logger(path)
        self._log_lock = threading.Lock()
        super().__init__(channel=inner.channel_info)
        self.channel_info = f"{inner.channel_info} (recording to {path})"

    @property
    def protocol(self):  # type: ignore[override]
        return self.inner.protocol

    def _record(self, msg: can.Message) -> None:
        with self._log_lock:
            self._log.on_message_received(msg)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.inner.send(msg, timeout)
        rec = copy.copy(msg)
        rec.timestamp = time.time()
        self._record(rec)

    def _recv_internal(self, timeout: float | None):
        msg = self.inner.recv(timeout)
        if msg is not None:
            self._record(msg)
        return msg, True  # the inner bus has already applied the filters

    def set_filters(self, filters=None) -> None:
        self.inner.set_filters(filters)

    def shutdown(self) -> None:
        try:
            self.inner.shutdown()
        finally:
            with self._log_lock:
                self._log.stop()
            super().shutdown()
