"""A held drive: re-send a setpoint while the ``with`` block runs, turn the drive off when it ends.

The service feeds a board's command watchdog only while a controller has commanded it within
``[keepalive] controller_timeout_s`` (0.5 s by default, PROTOCOL.md section 4.6 and the service's
README): a controller that stops talking has its drive dropped by the board. :class:`Drive` is
the controller that keeps talking: a background thread re-sends the present setpoint every
``period_s`` (0.1 s, the service's own keep-alive period) as a query, so a refusal or a vanished
service is noticed within one period, not silently ignored; :meth:`Drive.set` changes the
setpoint at once with a fire-and-forget put (it does not wait for the network, so a 1 kHz loop
can call it from a STATE callback). On leaving the block, normally or by an exception, the drive
is turned ``off``.
"""

from __future__ import annotations

import logging
import math
import threading
from types import TracebackType
from typing import TYPE_CHECKING, Self

from .errors import BoardOffline, ClientError, InvalidArgument
from .replies import CommandReply

if TYPE_CHECKING:  # pragma: no cover
    from .client import Board

log = logging.getLogger(__name__)


class Drive:
    """Keeps one board's DC drive commanded while held. Made by ``Board.hold_current`` and siblings.

    Attributes
    ----------
    reply : CommandReply or None
        The service's reply to the latest re-send (or to the first command).
    resends : int
        Keep-alive re-sends the service accepted.
    error : ClientError or None
        Why the keep-alive stopped (a refusal, no service, the board offline). Once set, the drive
        has been turned off, :meth:`set` raises it, and so does leaving the block.
    """

    DEFAULT_PERIOD_S = 0.1

    def __init__(self, board: Board, verb: str, field: str, value: float, period_s: float) -> None:
        if not (isinstance(period_s, (int, float)) and math.isfinite(period_s) and period_s > 0):
            raise InvalidArgument(f"period_s: must be a positive number of seconds, got {period_s!r}")
        self.board = board
        self.verb, self.field = verb, field
        self.period_s = float(period_s)
        self._value = value
        self._lock = threading.Lock()  # orders setpoint sends: a re-send never overtakes a newer set()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.reply: CommandReply | None = None
        self.resends = 0
        self.error: ClientError | None = None

    @property
    def value(self) -> float:
        """The setpoint being held (A, N or V, by the verb)."""
        return self._value

    def __enter__(self) -> Self:
        # The first command waits for its verdict, so a refused setpoint raises here, before the block.
        self._check_period()
        self.reply = self.board.start_command(self.verb, {self.field: self._value}).result()
        self._thread = threading.Thread(target=self._run, name=f"drive-{self.board.name}", daemon=True)
        self._thread.start()
        return self

    def _check_period(self) -> None:
        # The service says in its info how soon it gives up on a silent controller; a period that
        # could let it give up between two re-sends would make the drive flicker off and on.
        keep = self.board.info().config.get("keepalive", {})
        timeout_s = keep.get("controller_timeout_s") if isinstance(keep, dict) else None
        if keep.get("mode") == "controller" and isinstance(timeout_s, (int, float)) and self.period_s > timeout_s / 2:
            raise InvalidArgument(
                f"period_s: {self.period_s:g} s is more than half the service's "
                f"keepalive.controller_timeout_s ({timeout_s:g} s); the drive would drop"
            )

    def set(self, value: float, *, reply: bool = False) -> CommandReply | None:
        """Hold ``value`` from now on; sent at once (``reply=True``: and wait for the service's verdict)."""
        if self.error is not None:
            raise self.error
        if self._thread is None or self._stop.is_set():
            raise InvalidArgument("Drive.set outside its with block")
        if reply:
            with self._lock:
                self._value = value
                pending = self.board.start_command(self.verb, {self.field: value})
            self.reply = pending.result()
            return self.reply
        with self._lock:
            self._value = value
            self.board.command(self.verb, {self.field: value}, reply=False)
        return None

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                if not self.board.online:
                    raise BoardOffline(self.board.name, self.board._offline_message())
                with self._lock:
                    pending = self.board.start_command(self.verb, {self.field: self._value})
                self.reply = pending.result()
                self.resends += 1
            except ClientError as err:
                self.error = err
                log.error("%s: holding %s stopped: %s", self.board.name, self.verb, err)
                try:  # best effort; the board's watchdog drops the drive anyway once re-sends stop
                    self.board.off(reply=False)
                except Exception:
                    log.debug("off after a failed re-send failed too", exc_info=True)
                return

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        try:
            self.board.off()
        except ClientError as err:
            if exc_type is None and self.error is None:
                raise
            # Another exception says what went wrong first; this one is only logged beside it.
            log.error("%s: off on leaving a held drive failed: %s", self.board.name, err)
        if self.error is not None and exc_type is None:
            raise self.error
