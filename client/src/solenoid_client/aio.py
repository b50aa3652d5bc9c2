"""The asyncio flavour: the same client, awaitable. A thin layer over the synchronous one.

``AsyncClient`` wraps :class:`~solenoid_client.Client`; what waits on the network (opening,
discovery, info, commands with a reply, entering and leaving a held drive) runs in a worker thread
(``asyncio.to_thread``), and a STATE stream is fed into the event loop from Zenoh's thread with
``call_soon_threadsafe``, so ``async for state in board.states()`` costs no thread per state.
Exceptions, bounds and semantics are those of the synchronous API.

    async with AsyncClient("tcp/127.0.0.1:7447") as client:
        board = await client.wait_for_board("sn4242")
        async with board.hold_current(0.05) as drive:
            async for state in board.states(timeout_s=1.0):
                drive.set(0.05 + 2.0 * (0.003 - state.position_m))
"""

from __future__ import annotations

import asyncio
import collections
from collections.abc import Mapping
from types import TracebackType
from typing import Any, Self

from solenoid_protocol import DecodeError
from solenoid_protocol.payloads import State

from .client import Board, Client
from .drive import Drive
from .errors import BoardOffline, ClientError, InvalidArgument, StateTimeout, StreamClosed
from .replies import BoardInfo, CommandReply

__all__ = ["AsyncBoard", "AsyncClient", "AsyncDrive", "AsyncStateStream"]


class AsyncStateStream:
    """``async for`` over one board's STATE; :meth:`get` waits at most ``timeout_s``.

    Made by :meth:`AsyncBoard.states` inside a running loop. Bounded like
    :class:`~solenoid_client.stream.StateStream` (oldest dropped, counted in :attr:`dropped`).
    """

    def __init__(self, board: Board, timeout_s: float | None, maxlen: int) -> None:
        if timeout_s is not None and not timeout_s > 0:
            raise InvalidArgument(f"timeout_s: must be positive or None, got {timeout_s}")
        if maxlen < 1:
            raise InvalidArgument(f"maxlen: must be at least 1, got {maxlen}")
        self.board = board.name
        self.timeout_s = timeout_s
        self.dropped = 0
        self._fanout = board._fanout
        self._loop = asyncio.get_running_loop()
        self._items: collections.deque[State | DecodeError] = collections.deque()
        self._maxlen = maxlen
        self._wake = asyncio.Event()
        self._end: ClientError | None = None
        self._closed = False
        board._require_online()
        self._fanout.attach(self)
        if not board.online:
            self._finish(BoardOffline(board.name, board._offline_message()))

    # ------------------------------------------------------------ fed from Zenoh's thread
    def _push(self, item: State | DecodeError) -> None:
        self._loop.call_soon_threadsafe(self._put, item)

    def _finish(self, end: ClientError | None) -> None:
        self._loop.call_soon_threadsafe(self._set_end, end)

    # ------------------------------------------------------------ in the loop
    def _put(self, item: State | DecodeError) -> None:
        if self._closed or self._end is not None:
            return
        if len(self._items) >= self._maxlen:
            self._items.popleft()
            self.dropped += 1
        self._items.append(item)
        self._wake.set()

    def _set_end(self, end: ClientError | None) -> None:
        if end is None:
            self._closed = True
            self._items.clear()
        elif self._end is None:
            self._end = end
        self._wake.set()

    async def get(self, timeout_s: float | None = ...) -> State:  # type: ignore[assignment]
        t = self.timeout_s if timeout_s is ... else timeout_s
        deadline = None if t is None else self._loop.time() + t
        while True:
            if self._items:
                item = self._items.popleft()
                if isinstance(item, DecodeError):
                    raise item
                return item
            if self._closed:
                raise StreamClosed(f"{self.board}: STATE stream closed")
            if self._end is not None:
                raise self._end.with_traceback(None)
            self._wake.clear()
            remaining = None if deadline is None else deadline - self._loop.time()
            if remaining is not None and remaining <= 0:
                raise StateTimeout(self.board, t)  # type: ignore[arg-type]
            try:
                await asyncio.wait_for(self._wake.wait(), remaining)
            except TimeoutError:
                pass  # loop round: the deadline check above raises StateTimeout

    def __aiter__(self) -> AsyncStateStream:
        return self

    async def __anext__(self) -> State:
        try:
            return await self.get()
        except StreamClosed:
            raise StopAsyncIteration from None

    def close(self) -> None:
        self._fanout.detach(self)
        self._set_end(None)

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()


class AsyncDrive:
    """``async with board.hold_current(...) as drive``: a :class:`~solenoid_client.Drive`, entered off-loop."""

    def __init__(self, drive: Drive) -> None:
        self.drive = drive

    async def __aenter__(self) -> Drive:
        await asyncio.to_thread(self.drive.__enter__)
        return self.drive  # Drive.set does not wait for the network: call it directly

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await asyncio.to_thread(self.drive.__exit__, exc_type, exc, tb)


class AsyncBoard:
    """A :class:`~solenoid_client.Board` with awaitable queries. :attr:`sync` is the board itself."""

    def __init__(self, board: Board) -> None:
        self.sync = board
        self.name = board.name

    @property
    def online(self) -> bool:
        return self.sync.online

    @property
    def latest(self) -> State | None:
        return self.sync.latest

    def states(self, timeout_s: float | None = 1.0, maxlen: int = 1000) -> AsyncStateStream:
        return AsyncStateStream(self.sync, timeout_s, maxlen)

    async def info(self, timeout_s: float | None = None) -> BoardInfo:
        return await asyncio.to_thread(self.sync.info, timeout_s)

    async def command(self, verb: str, fields: Mapping[str, Any] | None = None) -> CommandReply:
        reply = await asyncio.to_thread(self.sync.command, verb, fields)
        assert reply is not None  # reply=True always returns one (or raises)
        return reply

    async def set_current(self, current_a: float) -> CommandReply:
        return await self.command("current", {"current_a": current_a})

    async def set_force(self, force_n: float) -> CommandReply:
        return await self.command("force", {"force_n": force_n})

    async def set_voltage(self, voltage_v: float) -> CommandReply:
        return await self.command("voltage", {"voltage_v": voltage_v})

    async def off(self) -> CommandReply:
        return await self.command("off")

    async def clear_faults(self, mask: int | None = None) -> CommandReply:
        return await self.command("clear_faults", None if mask is None else {"mask": mask})

    def hold_current(self, current_a: float, *, period_s: float = Drive.DEFAULT_PERIOD_S) -> AsyncDrive:
        return AsyncDrive(self.sync.hold_current(current_a, period_s=period_s))

    def hold_force(self, force_n: float, *, period_s: float = Drive.DEFAULT_PERIOD_S) -> AsyncDrive:
        return AsyncDrive(self.sync.hold_force(force_n, period_s=period_s))

    def hold_voltage(self, voltage_v: float, *, period_s: float = Drive.DEFAULT_PERIOD_S) -> AsyncDrive:
        return AsyncDrive(self.sync.hold_voltage(voltage_v, period_s=period_s))


class AsyncClient:
    """``async with AsyncClient(endpoint, **kwargs)``: the arguments of :class:`~solenoid_client.Client`."""

    def __init__(self, endpoint: Any = None, **kwargs: Any) -> None:
        self._args = (endpoint, kwargs)
        self.sync: Client | None = None

    async def __aenter__(self) -> Self:
        endpoint, kwargs = self._args
        self.sync = await asyncio.to_thread(Client, endpoint, **kwargs)
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        if self.sync is not None:
            await asyncio.to_thread(self.sync.close)

    def _client(self) -> Client:
        if self.sync is None:
            raise InvalidArgument("AsyncClient used outside its async with block")
        return self.sync

    @property
    def boards(self) -> tuple[str, ...]:
        return self._client().boards

    def board(self, name: str) -> AsyncBoard:
        return AsyncBoard(self._client().board(name))

    async def wait_for_board(self, name: str | None = None, timeout_s: float = 5.0) -> AsyncBoard:
        return AsyncBoard(await asyncio.to_thread(self._client().wait_for_board, name, timeout_s))
