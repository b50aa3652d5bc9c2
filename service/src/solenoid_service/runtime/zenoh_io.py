"""Everything the service does on Zenoh, behind a small object.

One session per service. Per board: a STATE publisher (express, congestion
control DROP, priority REAL_TIME: a late estimate is worth less than the next
one), a health publisher, and a liveliness token while the board is online.
Once per service: a subscriber and a queryable on ``<prefix>/*/cmd/*`` (a put
is fire-and-forget; a query gets a reply saying whether the command was
accepted and why not), a queryable on ``<prefix>/*/info``, and the service's
own health. Key expressions and payload layouts come from
:mod:`solenoid_protocol.payloads`.

The command handlers are the service's boundary with any client. Puts land in
a Zenoh ring buffer (:data:`PUT_RING`, the newest kept), which costs Python
nothing per put: one thread drains it every :data:`PUT_POLL_S`, drops a drive
setpoint a later one in the same pass supersedes (counted through
``on_coalesced``), and hands the rest to ``on_command`` (which validates and
queues, never waits for the bus). So a client flooding puts cannot take the
interpreter away from ingest. Each query is handled in its callback and answered
exactly once whatever happens. Refused puts are logged at a limited rate (a
flooding client must not flood the log as well). :meth:`ZenohIO.close_commands`
withdraws the command keys first on shutdown.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import zenoh

from solenoid_protocol import payloads as pl

log = logging.getLogger(__name__)

STATE_ENCODING = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(pl.STATE_SCHEMA)
JSON = zenoh.Encoding.APPLICATION_JSON
CMD_LOG_PERIOD_S = 1.0  # at most one log line per this long about refused puts
PUT_RING = 1024  # command puts buffered between drains; under a flood the oldest go
PUT_POLL_S = 0.005  # how often the put thread drains the ring
DRIVE_VERBS = frozenset({"current", "force", "voltage", "off"})  # one setpoint: the newest wins


class BoardChannel:
    """The Zenoh side of one board."""

    def __init__(self, session: zenoh.Session, prefix: str, board: str) -> None:
        self.board = board
        self._session = session
        self._state = session.declare_publisher(
            pl.state_key(board, prefix),
            encoding=STATE_ENCODING,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        self._health = session.declare_publisher(pl.health_key(board, prefix), encoding=JSON)
        self._alive_key = pl.alive_key(board, prefix)
        self._token: zenoh.LivelinessToken | None = None

    def publish_state(self, payload: bytes) -> None:
        self._state.put(payload)

    def publish_health(self, obj: dict) -> None:
        self._health.put(pl.encode_json(obj))

    def set_online(self, online: bool) -> None:
        if online and self._token is None:
            self._token = self._session.liveliness().declare_token(self._alive_key)
        elif not online and self._token is not None:
            self._token.undeclare()
            self._token = None

    def close(self) -> None:
        self.set_online(False)
        for p in (self._state, self._health):
            try:
                p.undeclare()
            except zenoh.ZError:  # session already closing
                pass


class ZenohIO:
    """The service's Zenoh session and service-wide declarations."""

    def __init__(
        self,
        session: zenoh.Session,
        prefix: str,
        service_name: str,
        on_command: Callable[[str, str, bytes | None], tuple[bool, dict]],
        on_info: Callable[[str], dict | None],
        owns_session: bool,
        on_coalesced: Callable[[str, int], None] | None = None,
    ) -> None:
        self.session = session
        self.prefix = prefix
        self._owns = owns_session
        self._on_command = on_command
        self._on_info = on_info
        self._on_coalesced = on_coalesced
        self._lock = threading.Lock()
        self._boards: dict[str, BoardChannel] = {}
        self._cmd_open = True
        self._cmd_log_next = 0.0
        self._cmd_log_quiet = 0
        cmd_keys = f"{prefix}/*/cmd/*"
        self._cmd_sub = session.declare_subscriber(cmd_keys, zenoh.handlers.RingChannel(PUT_RING))
        self._put_thread = threading.Thread(target=self._drain_puts, name="command-puts", daemon=True)
        self._put_thread.start()
        self._cmd_q = session.declare_queryable(cmd_keys, self._cmd_query)
        self._info_q = session.declare_queryable(f"{prefix}/*/info", self._info_query)
        self._svc_health = session.declare_publisher(pl.service_health_key(service_name, prefix), encoding=JSON)

    # -------------------------------------------------------------- boards
    def board(self, name: str) -> BoardChannel:
        with self._lock:
            ch = self._boards.get(name)
            if ch is None:
                ch = self._boards[name] = BoardChannel(self.session, self.prefix, name)
            return ch

    def publish_service_health(self, obj: dict) -> None:
        self._svc_health.put(pl.encode_json(obj))

    # -------------------------------------------------------------- commands in
    def _split(self, key: str) -> tuple[str, str] | None:
        rest = key[len(self.prefix) + 1 :] if key.startswith(self.prefix + "/") else None
        if rest is None:
            return None
        parts = rest.split("/")
        if len(parts) != 3 or parts[1] != "cmd":
            return None
        return parts[0], parts[2]

    def _handle(self, key: str, payload: bytes | None) -> tuple[bool, dict]:
        if not self._cmd_open:  # a callback already under way when the keys were withdrawn
            return False, {"ok": False, "reason": "stopping", "error": "the service is stopping"}
        target = self._split(key)
        if target is None:
            return False, {"ok": False, "reason": "unknown_command", "error": f"not a command key: {key[:200]}"}
        try:
            return self._on_command(target[0], target[1], payload)
        except Exception as err:  # on_command never raises; if it ever does, the client still gets a reply
            log.exception("internal error in the command handler")
            return False, {"ok": False, "reason": "internal", "error": f"internal error: {type(err).__name__}"}

    def _log_refused(self, key: str, reply: dict) -> None:
        now = time.monotonic()
        if now < self._cmd_log_next:
            self._cmd_log_quiet += 1
            return
        more = f" ({self._cmd_log_quiet} more refused since the last report)" if self._cmd_log_quiet else ""
        self._cmd_log_next, self._cmd_log_quiet = now + CMD_LOG_PERIOD_S, 0
        log.warning(
            "command %s refused (%s): %s%s", key[:200], reply.get("reason"), str(reply.get("error"))[:300], more
        )

    def _drain_puts(self) -> None:
        sub = self._cmd_sub
        while self._cmd_open:
            try:
                batch = []
                while len(batch) < PUT_RING and (smp := sub.try_recv()) is not None:
                    batch.append(smp)
                if not batch:
                    time.sleep(PUT_POLL_S)
                    continue
                # Newest last: keep a drive verb's put only where no later one of the same key follows.
                keep, seen, dropped = [], set(), {}
                for smp in reversed(batch):
                    if smp.kind != zenoh.SampleKind.PUT:
                        continue
                    key = str(smp.key_expr)
                    if key.rsplit("/", 1)[-1] in DRIVE_VERBS:
                        if key in seen:
                            target = self._split(key)
                            if target is not None:
                                dropped[target[0]] = dropped.get(target[0], 0) + 1
                            continue
                        seen.add(key)
                    keep.append((key, smp))
                if dropped and self._on_coalesced is not None:
                    for board, n in dropped.items():
                        self._on_coalesced(board, n)
                for key, smp in reversed(keep):
                    if not self._cmd_open:
                        return
                    ok, reply = self._handle(key, smp.payload.to_bytes())
                    if not ok:
                        self._log_refused(key, reply)
                time.sleep(PUT_POLL_S)  # let the ring fill: a flood is then coalesced, not parsed
            except Exception:
                log.exception("internal error handling a command put")
                time.sleep(PUT_POLL_S)

    def _cmd_query(self, query: zenoh.Query) -> None:
        try:
            key = str(query.key_expr)
            payload = query.payload.to_bytes() if query.payload is not None else None
            ok, reply = self._handle(key, payload)
        except Exception as err:
            log.exception("internal error handling a command query")
            ok, reply = False, {"ok": False, "reason": "internal", "error": f"internal error: {type(err).__name__}"}
        try:
            if ok:
                query.reply(query.key_expr, pl.encode_json(reply), encoding=JSON)
            else:
                query.reply_err(pl.encode_json(reply), encoding=JSON)
        except zenoh.ZError as err:  # the querier gave up, or the session is closing
            log.debug("command reply not delivered: %s", err)
        finally:
            # Finish the query now: Zenoh ends it when the object is released, and a reference
            # kept alive a little longer (a traceback in a reference cycle) would leave the
            # querier waiting for its timeout and then add a second, "Timeout", reply.
            query.drop()

    def _info_query(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        # A wildcard query (solenoid/*/info) is answered once per online board.
        names = [n for n in self._boards] if "*" in key else [key[len(self.prefix) + 1 :].split("/")[0]]
        for name in names:
            info = self._on_info(name)
            if info is not None:
                query.reply(pl.info_key(name, self.prefix), pl.encode_json(info), encoding=JSON)
            elif "*" not in key:
                query.reply_err(pl.encode_json({"ok": False, "error": f"unknown board {name!r}"}), encoding=JSON)

    def close_commands(self) -> None:
        """Withdraw the command subscriber and queryable; a callback still running is refused."""
        self._cmd_open = False
        for d in (self._cmd_sub, self._cmd_q):
            try:
                d.undeclare()
            except zenoh.ZError:  # already undeclared, or the session is closing
                pass
        if self._put_thread is not threading.current_thread():
            self._put_thread.join(0.2)  # a put being handled now is refused (stopping)

    def close(self) -> None:
        self.close_commands()
        with self._lock:
            boards = list(self._boards.values())
            self._boards.clear()
        for b in boards:
            b.close()
        for d in (self._info_q, self._svc_health):
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
        if self._owns:
            self.session.close()
