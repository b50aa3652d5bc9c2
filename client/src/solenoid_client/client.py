"""The client: one Zenoh session, board discovery by liveliness, and a handle per board.

:class:`Client` opens (or borrows) a Zenoh session, follows ``<prefix>/*/alive`` liveliness
tokens to know which boards are online, and hands out one :class:`Board` per name. A
:class:`Board` subscribes to its STATE key once and fans it out (:mod:`.stream`), queries its
info, and sends commands as Zenoh queries whose replies (:mod:`.replies`) become a
:class:`~solenoid_client.replies.CommandReply` or a specific exception. Holding a drive is
:mod:`.drive`. Key expressions come from :mod:`solenoid_protocol.payloads`; nothing here knows
the service's internals, only what PROTOCOL.md promises.

Zenoh calls callbacks on its own threads: a STATE or board callback should return quickly (a
1 kHz controller computes and calls :meth:`Drive.set <solenoid_client.drive.Drive.set>` or a
command with ``reply=False``, which do not wait for the network).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Self

import zenoh

from solenoid_protocol import payloads as pl
from solenoid_protocol.payloads import State, encode_json

from .config import zenoh_config
from .drive import Drive
from .errors import (
    BoardOffline,
    ClientClosed,
    ClientConfigError,
    ClientTimeoutError,
    InvalidArgument,
    ServiceUnavailable,
)
from .replies import (
    UNKNOWN_BOARD_CODE,
    BoardInfo,
    CommandReply,
    command_body,
    is_unknown_board,
    parse_command_reply,
    parse_info_reply,
)
from .stream import ErrorCallback, StateCallback, StateFanout, StateStream, Subscription

log = logging.getLogger(__name__)

DEFAULT_QUERY_TIMEOUT_S = 2.0
# Longest wait for the liveliness check that tells "unknown board" from "no service" when no
# service answered a board's key (it ends as soon as every router and service has answered).
SILENCE_CHECK_S = 1.0
BoardCallback = Callable[[str, bool], None]


class PendingCommand:
    """A command query in flight; :meth:`result` waits for the service's reply."""

    def __init__(
        self,
        board: str,
        verb: str,
        key: str,
        replies: Any,
        timeout_s: float,
        on_silence: Callable[[], bytes | None] | None = None,
    ) -> None:
        self.board, self.verb, self.key = board, verb, key
        self._replies = replies
        self._timeout_s = timeout_s
        self._on_silence = on_silence

    def result(self) -> CommandReply:
        ok, payload = _first_reply(self._replies, self.key, self._timeout_s, self._on_silence)
        return parse_command_reply(self.board, self.verb, ok, payload)


def _first_reply(
    replies: Any, key: str, timeout_s: float, on_silence: Callable[[], bytes | None] | None = None
) -> tuple[bool, bytes]:
    # The first reply that decides: an ok, or a refusal other than "unknown board". A service
    # answers only for its own boards (PROTOCOL.md 6, "Several services"), so a query for a board
    # nobody has ends with no reply at all: ``on_silence`` then says whether that means "unknown
    # board" (the refusal it returns) or nothing is there (None). Services from before that
    # answered "unknown board" for every board not theirs: such a reply stands only if no other
    # service answers before the query ends (is_unknown_board).
    unknown: bytes | None = None
    for r in replies:
        if r.ok is not None:
            return True, r.ok.payload.to_bytes()
        body = r.err.payload.to_bytes()
        if not body.lstrip().startswith(b"{"):
            if unknown is not None:  # Zenoh's timeout after every service that answered disowned it
                return False, unknown
            # Not the service's JSON refusal but Zenoh's own error (a query timeout, for one).
            raise ServiceUnavailable(f"{key}: {body.decode('utf-8', 'replace')}")
        if is_unknown_board(body):
            unknown = unknown or body
            continue
        return False, body
    if unknown is not None:
        return False, unknown
    if on_silence is not None and (refusal := on_silence()) is not None:
        return False, refusal
    raise ServiceUnavailable(
        f"no service answered {key} within {timeout_s:g} s: is solenoid-service running "
        f"with this prefix, and reachable from this client?"
    )


class Board:
    """One board, by name (``sn<serial>``), as the service publishes it. Get it from :class:`Client`.

    A handle is cheap and costs one Zenoh subscriber (its STATE key); it exists whether or not the
    board is online (:attr:`online`). Commands go to the service, which decides: a refusal raises
    :class:`~solenoid_client.errors.CommandRejected` with the service's reason (or its subclass
    :class:`~solenoid_client.errors.UnknownBoardError`), no answer raises
    :class:`~solenoid_client.errors.ServiceUnavailable`.
    """

    def __init__(self, client: Client, name: str) -> None:
        self.name = name
        self.prefix = client.prefix
        self._client = client
        self._session = client.session
        self._fanout = StateFanout(name)
        key = pl.state_key(name, self.prefix)
        self._sub = self._session.declare_subscriber(key, lambda s: self._fanout.deliver(s.payload.to_bytes(), key))

    def __repr__(self) -> str:
        return f"<Board {self.name} {'online' if self.online else 'offline'}>"

    # ------------------------------------------------------------ state
    @property
    def online(self) -> bool:
        """True while the board's liveliness token is present."""
        return self._client._is_online(self.name)

    @property
    def latest(self) -> State | None:
        """The newest decoded STATE (None before the first); check ``.valid`` before using it."""
        return self._fanout.latest

    @property
    def latest_received_ns(self) -> int:
        """Host ``time.time_ns()`` at which :attr:`latest` arrived (0: nothing yet)."""
        return self._fanout.latest_received_ns

    @property
    def decode_errors(self) -> int:
        """STATE payloads received for this board that could not be decoded."""
        return self._fanout.decode_errors

    def states(self, timeout_s: float | None = 1.0, maxlen: int = 1000) -> StateStream:
        """A stream of this board's STATE from now on (see :class:`~solenoid_client.stream.StateStream`).

        Raises :class:`~solenoid_client.errors.BoardOffline` at once if the board is not online.
        """
        self._require_online()
        s = self._fanout.open_stream(timeout_s, maxlen)
        if not self.online:  # withdrawn between the check and the registration: do not wait in vain
            s._finish(BoardOffline(self.name, self._offline_message()))
        return s

    def on_state(self, callback: StateCallback, on_error: ErrorCallback | None = None) -> Subscription:
        """Call ``callback(state)`` for each STATE (on a Zenoh thread) until the subscription is closed.

        ``on_error(exc)`` hears the protocol's ``DecodeError`` for a malformed payload and
        :class:`~solenoid_client.errors.BoardOffline` when the token goes; the subscription stays, so
        states flow again if the board comes back.
        """
        return self._fanout.add_callback(callback, on_error)

    # ------------------------------------------------------------ info
    def info(self, timeout_s: float | None = None) -> BoardInfo:
        """The service's record of this board (INFO, calibration in use, config, health)."""
        key = pl.info_key(self.name, self.prefix)
        t = self._client.query_timeout_s if timeout_s is None else timeout_s
        try:
            replies = self._session.get(key, timeout=t)
        except zenoh.ZError as err:
            raise ClientClosed(f"{self.name}: info not asked: {err}") from err
        ok, payload = _first_reply(replies, key, t, self._silence)
        return parse_info_reply(self.name, ok, payload)

    # ------------------------------------------------------------ commands
    def command(
        self, verb: str, fields: Mapping[str, Any] | None = None, *, reply: bool = True, timeout_s: float | None = None
    ) -> CommandReply | None:
        """Send any verb of PROTOCOL.md (``excitation``, ``stream``...) with its JSON fields.

        ``reply=True`` (default) waits for the service's verdict and raises on refusal;
        ``reply=False`` is a fire-and-forget put (a refusal is only logged by the service).
        """
        if reply:
            return self.start_command(verb, fields, timeout_s).result()
        body = command_body(verb, fields)
        try:
            self._session.put(pl.cmd_key(self.name, verb, self.prefix), body)
        except zenoh.ZError as err:  # the only failure of a put: the session is closed
            raise ClientClosed(f"{self.name}: {verb} not sent: {err}") from err
        return None

    def start_command(
        self, verb: str, fields: Mapping[str, Any] | None = None, timeout_s: float | None = None
    ) -> PendingCommand:
        """Send a command query now; the returned :class:`PendingCommand` waits for its reply."""
        body = command_body(verb, fields)
        key = pl.cmd_key(self.name, verb, self.prefix)
        t = self._client.query_timeout_s if timeout_s is None else timeout_s
        try:
            replies = self._session.get(key, payload=body, timeout=t)
        except zenoh.ZError as err:
            raise ClientClosed(f"{self.name}: {verb} not sent: {err}") from err
        return PendingCommand(self.name, verb, key, replies, t, self._silence)

    def set_current(self, current_a: float, *, reply: bool = True) -> CommandReply | None:
        """DC current mode, setpoint ``current_a`` (A)."""
        return self.command("current", {"current_a": current_a}, reply=reply)

    def set_force(self, force_n: float, *, reply: bool = True) -> CommandReply | None:
        """Magnetic force setpoint ``force_n`` (N), converted by the service at the present position."""
        return self.command("force", {"force_n": force_n}, reply=reply)

    def set_voltage(self, voltage_v: float, *, reply: bool = True) -> CommandReply | None:
        """DC voltage mode, ``voltage_v`` (V)."""
        return self.command("voltage", {"voltage_v": voltage_v}, reply=reply)

    def off(self, *, reply: bool = True) -> CommandReply | None:
        """DC drive off (the excitation and the stream go on: sensing continues)."""
        return self.command("off", None, reply=reply)

    def clear_faults(self, mask: int | None = None, *, reply: bool = True) -> CommandReply | None:
        """Clear the board's latched faults (``mask`` of fault bits; default all)."""
        return self.command("clear_faults", None if mask is None else {"mask": mask}, reply=reply)

    # ------------------------------------------------------------ held drives
    def hold_current(self, current_a: float, *, period_s: float = Drive.DEFAULT_PERIOD_S) -> Drive:
        """``with board.hold_current(0.1) as drive:`` keeps the current commanded; off on exit."""
        return Drive(self, "current", "current_a", current_a, period_s)

    def hold_force(self, force_n: float, *, period_s: float = Drive.DEFAULT_PERIOD_S) -> Drive:
        """As :meth:`hold_current`, with a magnetic force setpoint in N."""
        return Drive(self, "force", "force_n", force_n, period_s)

    def hold_voltage(self, voltage_v: float, *, period_s: float = Drive.DEFAULT_PERIOD_S) -> Drive:
        """As :meth:`hold_current`, in DC voltage mode."""
        return Drive(self, "voltage", "voltage_v", voltage_v, period_s)

    # ------------------------------------------------------------ internals (for Client)
    def _silence(self) -> bytes | None:
        """No service answered this board's key: "unknown board" if other boards are online (their
        services would have answered for it), None (service unavailable) if nothing is."""
        online = self._client._alive_now()
        if not online or self.name in online:
            return None
        return encode_json(
            {"ok": False, "board": self.name, "reason": UNKNOWN_BOARD_CODE, "error": f"unknown board {self.name!r}"}
        )

    def _require_online(self) -> None:
        if not self.online:
            raise BoardOffline(self.name, self._offline_message())

    def _offline_message(self) -> str:
        online = ", ".join(self._client.boards) or "none"
        return (
            f"board {self.name} is not online: no liveliness token on {pl.alive_key(self.name, self.prefix)} "
            f"(the service stopped, lost the board, or the link dropped; online now: {online})"
        )

    def _went_offline(self) -> None:
        self._fanout.offline(self._offline_message())

    def _close(self) -> None:
        self._fanout.close()
        try:
            self._sub.undeclare()
        except zenoh.ZError:  # session already closing
            pass


class Client:
    """A connection to the boards a solenoid-service publishes on Zenoh.

    Parameters
    ----------
    endpoint : str or sequence of str, optional
        Zenoh endpoint(s) to connect to (default ``tcp/127.0.0.1:7447``, the service's default).
    config : zenoh.Config, str or path, optional
        A Zenoh configuration instead: a ``zenoh.Config``, JSON5 text, or a JSON5 file
        (:func:`solenoid_client.config.zenoh_config` says how each is read). ``endpoint`` given too
        replaces its ``connect/endpoints``.
    prefix : str
        The service's key prefix (its ``[service] prefix``).
    session : zenoh.Session, optional
        Use this open session instead of opening one (it is not closed by :meth:`close`).
    query_timeout_s : float
        How long a command or info query waits for the service.

    Use it as a context manager, or call :meth:`close`.
    """

    def __init__(
        self,
        endpoint: str | Sequence[str] | None = None,
        *,
        config: zenoh.Config | str | os.PathLike | None = None,
        prefix: str = pl.DEFAULT_PREFIX,
        session: zenoh.Session | None = None,
        query_timeout_s: float = DEFAULT_QUERY_TIMEOUT_S,
    ) -> None:
        if not prefix or any(c in prefix for c in "*$?#") or prefix.startswith("/") or prefix.endswith("/"):
            raise InvalidArgument(f"prefix: must be a plain key expression such as 'solenoid', got {prefix!r}")
        if not query_timeout_s > 0:
            raise InvalidArgument(f"query_timeout_s: must be positive, got {query_timeout_s}")
        self.prefix = prefix
        self.query_timeout_s = float(query_timeout_s)
        self._owns = session is None
        if session is None:
            conf = zenoh_config(endpoint, config)
            try:
                session = zenoh.open(conf)
            except zenoh.ZError as err:
                raise ClientConfigError(f"cannot open a Zenoh session: {err}") from err
        elif endpoint is not None or config is not None:
            raise InvalidArgument("give either session or endpoint/config, not both")
        self.session = session
        self._lock = threading.Lock()
        self._online: set[str] = set()
        self._heard: set[str] = set()  # boards the liveliness subscriber has spoken about
        self._boards: dict[str, Board] = {}
        self._listeners: list[BoardCallback] = []
        self._changed = threading.Condition(self._lock)
        self._closed = False
        alive = f"{prefix}/*/alive"
        self._live_sub = session.liveliness().declare_subscriber(alive, self._on_alive, history=True)
        # The subscriber's history arrives asynchronously; one liveliness query makes `boards` right
        # as soon as the constructor returns (a token the subscriber already reported stays as it said).
        try:
            for r in session.liveliness().get(alive, timeout=self.query_timeout_s):
                if r.ok is not None:
                    name = self._board_of(str(r.ok.key_expr))
                    if name is not None:
                        self._apply(name, True, from_query=True)
        except zenoh.ZError as err:  # no route yet: the subscriber will catch up
            log.debug("initial liveliness query failed: %s", err)

    # ------------------------------------------------------------ discovery
    @property
    def boards(self) -> tuple[str, ...]:
        """Names of the boards online now, sorted."""
        with self._lock:
            return tuple(sorted(self._online))

    def board(self, name: str) -> Board:
        """The handle of board ``name`` (``"sn<serial>"``), online or not; one per name."""
        if not isinstance(name, str) or not name or any(c in name for c in "/*$?#"):
            raise InvalidArgument(f"board: expected a board name such as 'sn4242', got {name!r}")
        with self._lock:
            if self._closed:
                raise InvalidArgument("client is closed")
            b = self._boards.get(name)
            if b is None:
                b = self._boards[name] = Board(self, name)
            return b

    def wait_for_board(self, name: str | None = None, timeout_s: float = 5.0) -> Board:
        """Wait until board ``name`` (or, with None, any board) is online; its handle.

        Raises :class:`~solenoid_client.errors.ClientTimeoutError` naming what is online instead.
        """
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while True:
                found = (
                    (name if name in self._online else None)
                    if name is not None
                    else (min(self._online) if self._online else None)
                )
                if found is not None:
                    break
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    online = ", ".join(sorted(self._online)) or "none"
                    raise ClientTimeoutError(
                        f"board {name or '(any)'} not online within {timeout_s:g} s on prefix "
                        f"{self.prefix!r} (online: {online})"
                    )
                self._changed.wait(remaining)
        return self.board(found)

    def on_board(self, callback: BoardCallback) -> Subscription:
        """Call ``callback(name, online)`` as boards come and go (first for each board online now)."""
        with self._lock:
            self._listeners.append(callback)
            now = sorted(self._online)
        for n in now:
            self._notify(callback, n, True)

        def remove() -> None:
            with self._lock:
                if callback in self._listeners:
                    self._listeners.remove(callback)

        return Subscription(remove)

    def _alive_now(self) -> set[str]:
        """The boards with a liveliness token now, by a liveliness query bounded by
        :data:`SILENCE_CHECK_S` (it ends sooner, once every router and service has answered);
        on a Zenoh error, what the liveliness subscriber has seen."""
        names: set[str] = set()
        try:
            t = min(self.query_timeout_s, SILENCE_CHECK_S)
            for r in self.session.liveliness().get(f"{self.prefix}/*/alive", timeout=t):
                if r.ok is not None and (name := self._board_of(str(r.ok.key_expr))) is not None:
                    names.add(name)
        except zenoh.ZError as err:
            log.debug("liveliness query failed: %s", err)
        with self._lock:
            return names | self._online

    def _is_online(self, name: str) -> bool:
        with self._lock:
            return name in self._online

    def _board_of(self, key: str) -> str | None:
        head, tail = self.prefix + "/", "/alive"
        if not (key.startswith(head) and key.endswith(tail)):
            return None
        name = key[len(head) : -len(tail)]
        return name if name and "/" not in name else None

    def _on_alive(self, sample: zenoh.Sample) -> None:
        name = self._board_of(str(sample.key_expr))
        if name is not None:
            self._apply(name, sample.kind == zenoh.SampleKind.PUT, from_query=False)

    def _apply(self, name: str, online: bool, from_query: bool) -> None:
        with self._lock:
            if from_query and name in self._heard:
                return
            if not from_query:
                self._heard.add(name)
            if (name in self._online) == online:
                return
            (self._online.add if online else self._online.discard)(name)
            self._changed.notify_all()
            board = self._boards.get(name)
            listeners = list(self._listeners)
        log.info("board %s %s", name, "online" if online else "offline")
        if not online and board is not None:
            board._went_offline()
        for cb in listeners:
            self._notify(cb, name, online)

    @staticmethod
    def _notify(cb: BoardCallback, name: str, online: bool) -> None:
        try:
            cb(name, online)
        except Exception:  # a listener's bug must not stop discovery
            log.exception("board listener %r raised", cb)

    # ------------------------------------------------------------ lifetime
    def close(self) -> None:
        """End every stream (iteration stops), undeclare, close the session if it is ours. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            boards = list(self._boards.values())
        for b in boards:
            b._close()
        try:
            self._live_sub.undeclare()
        except zenoh.ZError:
            pass
        if self._owns:
            self.session.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def connect(endpoint: str | Sequence[str] | None = None, **kwargs: Any) -> Client:
    """``Client(endpoint, **kwargs)``: ``with solenoid_client.connect("tcp/127.0.0.1:7447") as c: ...``."""
    return Client(endpoint, **kwargs)
