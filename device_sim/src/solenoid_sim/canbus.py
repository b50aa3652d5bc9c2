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
import logging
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
    """Keep only protocol v1 command frames if the backend filters natively; report whether it did."""
    if type(bus).__name__ not in _NATIVE_FILTER_BACKENDS:
        return False
    try:
        bus.set_filters(COMMAND_FILTERS)
    except (can.CanError, NotImplementedError, OSError) as err:  # pragma: no cover - adapter specific
        log.debug("command filters not installed: %s", err)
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
