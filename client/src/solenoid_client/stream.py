"""One board's STATE fan-out: the latest state, bounded queues for iterators, callbacks. No Zenoh here.

:class:`StateFanout` is fed raw STATE v1 payloads (by the board's one Zenoh subscriber in
:mod:`.client`), decodes each once with :func:`solenoid_protocol.payloads.decode_state`, and hands
the typed :class:`~solenoid_protocol.payloads.State` to every open :class:`StateStream` and
callback. What cannot be decoded is counted and handed on as the protocol package's
``DecodeError`` in its place in the stream, so a consumer sees it where it happened and the
``latest`` state never becomes a value nobody sent. When the board's liveliness token goes, every
open stream ends with :class:`~solenoid_client.errors.BoardOffline` after the states it already
holds.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from typing import Protocol, Self, TypeAlias

from solenoid_protocol import DecodeError
from solenoid_protocol.payloads import State, decode_state

from .errors import BoardOffline, ClientError, InvalidArgument, StateTimeout, StreamClosed

log = logging.getLogger(__name__)

StateCallback = Callable[[State], None]
ErrorCallback = Callable[[Exception], None]
_Item: TypeAlias = State | DecodeError


class Sink(Protocol):
    """What :class:`StateFanout` feeds: called from Zenoh's thread, must not block."""

    def _push(self, item: _Item) -> None: ...

    def _finish(self, end: ClientError | None) -> None: ...


class StateStream:
    """STATE of one board, in arrival order, by :meth:`get` or by iteration.

    Obtained from :meth:`solenoid_client.Board.states`. Each :meth:`get` (and each step of a ``for``
    loop) waits at most ``timeout_s`` and raises :class:`~solenoid_client.errors.StateTimeout` if
    nothing came; a malformed payload raises the protocol's ``DecodeError`` at its place (the stream
    stays open: catch it and go on); the board going offline raises
    :class:`~solenoid_client.errors.BoardOffline` once the states received before are consumed, and
    on every later call. Closing the stream (or leaving its ``with`` block, or closing the client)
    ends a ``for`` loop normally; :meth:`get` then raises :class:`~solenoid_client.errors.StreamClosed`.

    The queue holds at most ``maxlen`` states; when a consumer falls behind, the oldest are dropped
    and counted in :attr:`dropped` (a controller wants the newest state, not a backlog).
    """

    def __init__(
        self, board: str, timeout_s: float | None, maxlen: int, on_close: Callable[[StateStream], None]
    ) -> None:
        if timeout_s is not None and not timeout_s > 0:
            raise InvalidArgument(f"timeout_s: must be positive or None, got {timeout_s}")
        if maxlen < 1:
            raise InvalidArgument(f"maxlen: must be at least 1, got {maxlen}")
        self.board = board
        self.timeout_s = timeout_s
        self._items: collections.deque[_Item] = collections.deque()
        self._maxlen = maxlen
        self._cond = threading.Condition()
        self._end: ClientError | None = None
        self._closed = False
        self._on_close = on_close
        self.dropped = 0

    # ------------------------------------------------------------ fed by StateFanout
    def _push(self, item: _Item) -> None:
        with self._cond:
            if self._closed or self._end is not None:
                return
            if len(self._items) >= self._maxlen:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self._cond.notify()

    def _finish(self, end: ClientError | None) -> None:
        """End the stream: with ``end`` raised after the queued states, or (None) closed locally."""
        with self._cond:
            if end is None:
                self._closed = True
                self._items.clear()  # closed means no more states, not the backlog first
            elif self._end is None:
                self._end = end
            self._cond.notify_all()

    # ------------------------------------------------------------ consumer side
    def get(self, timeout_s: float | None = ...) -> State:  # type: ignore[assignment]
        """The next state (waiting at most ``timeout_s``, default the stream's; ``None``: forever)."""
        t = self.timeout_s if timeout_s is ... else timeout_s
        deadline = None if t is None else time.monotonic() + t
        with self._cond:
            while True:
                if self._items:
                    item = self._items.popleft()
                    if isinstance(item, DecodeError):
                        raise item
                    return item
                if self._closed:
                    raise StreamClosed(f"{self.board}: STATE stream closed")
                if self._end is not None:
                    raise self._end.with_traceback(None)  # raised on every call: do not let tracebacks pile up
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    raise StateTimeout(self.board, t)  # type: ignore[arg-type]
                self._cond.wait(remaining)

    def __iter__(self) -> StateStream:
        return self

    def __next__(self) -> State:
        try:
            return self.get()
        except StreamClosed:
            raise StopIteration from None

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Stop receiving; iteration ends. Idempotent."""
        self._finish(None)
        self._on_close(self)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Subscription:
    """A registered callback; :meth:`close` (or leaving its ``with`` block) unregisters it."""

    def __init__(self, on_close: Callable[[], None]) -> None:
        self._on_close: Callable[[], None] | None = on_close

    def close(self) -> None:
        cb, self._on_close = self._on_close, None
        if cb is not None:
            cb()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class StateFanout:
    """Decode once, deliver to many: one per board, fed from one thread (Zenoh's callback)."""

    def __init__(self, board: str) -> None:
        self.board = board
        self._lock = threading.Lock()
        self._streams: set[Sink] = set()
        self._callbacks: list[tuple[StateCallback, ErrorCallback | None]] = []
        self._latest: State | None = None
        self._latest_rx_ns = 0
        self.received = 0
        self.decode_errors = 0
        self.callback_errors = 0

    @property
    def latest(self) -> State | None:
        return self._latest

    @property
    def latest_received_ns(self) -> int:
        """Host ``time.time_ns()`` when :attr:`latest` arrived (0: nothing yet)."""
        return self._latest_rx_ns

    def open_stream(self, timeout_s: float | None, maxlen: int) -> StateStream:
        s = StateStream(self.board, timeout_s, maxlen, self.detach)
        self.attach(s)
        return s

    def attach(self, sink: Sink) -> None:
        """Feed ``sink`` (a :class:`StateStream`, or the asyncio stream of :mod:`.aio`) from now on."""
        with self._lock:
            self._streams.add(sink)

    def detach(self, sink: Sink) -> None:
        with self._lock:
            self._streams.discard(sink)

    def add_callback(self, callback: StateCallback, on_error: ErrorCallback | None) -> Subscription:
        entry = (callback, on_error)
        with self._lock:
            self._callbacks.append(entry)

        def remove() -> None:
            with self._lock:
                if entry in self._callbacks:
                    self._callbacks.remove(entry)

        return Subscription(remove)

    def deliver(self, payload: bytes, key: str) -> None:
        """One STATE payload received on ``key``."""
        try:
            item: _Item = decode_state(payload)
        except DecodeError as err:
            err.add_note(f"received on {key}")
            item = err
        with self._lock:
            if isinstance(item, DecodeError):
                self.decode_errors += 1
                n = self.decode_errors
            else:
                self.received += 1
                self._latest = item
                self._latest_rx_ns = time.time_ns()
            streams = list(self._streams)
            callbacks = list(self._callbacks)
        if isinstance(item, DecodeError) and (n == 1 or n % 1000 == 0):
            log.warning("%s: undecodable STATE payload #%d: %s", self.board, n, item)
        for s in streams:
            s._push(item)
        for cb, on_error in callbacks:
            if isinstance(item, DecodeError):
                if on_error is not None:
                    self._call(on_error, item)
            else:
                self._call(cb, item)

    def _call(self, fn: Callable, arg: object) -> None:
        # A consumer's bug must not stop delivery to the others (or the Zenoh thread): count and log.
        try:
            fn(arg)
        except Exception:
            self.callback_errors += 1
            if self.callback_errors == 1 or self.callback_errors % 1000 == 0:
                log.exception("%s: STATE callback %r raised (%d so far)", self.board, fn, self.callback_errors)

    def offline(self, message: str) -> None:
        """The board's liveliness token went: every open stream ends; callbacks' ``on_error`` hear it."""
        with self._lock:
            streams = list(self._streams)
            self._streams.clear()
            callbacks = list(self._callbacks)
        for s in streams:
            s._finish(BoardOffline(self.board, message))
        for _, on_error in callbacks:
            if on_error is not None:
                self._call(on_error, BoardOffline(self.board, message))

    def close(self) -> None:
        with self._lock:
            streams = list(self._streams)
            self._streams.clear()
            self._callbacks.clear()
        for s in streams:
            s._finish(None)
