"""Everything the service does on Zenoh, behind a small object.

One session per service. Per board: a STATE publisher (express, congestion
control DROP, priority REAL_TIME: a late estimate is worth less than the next
one), a health publisher, and a liveliness token while the board is online.
Once per service: a subscriber and a queryable on ``<prefix>/*/cmd/*`` (a put
is fire-and-forget; a query gets a reply saying whether the command was
accepted and why not), a queryable on ``<prefix>/*/info``, and the service's
own health. Key expressions and payload layouts come from
:mod:`solenoid_protocol.payloads`.

Several services share one Zenoh network (one per host, issue 16), and every one
of them hears every board's keys. A service answers only for the boards it owns
(``owns``: INFO complete on one of its buses) and stays silent otherwise: it
finishes the query without a reply, so the querier's ``get`` ends as soon as
every service has looked, with the owner's reply only, and a board nobody owns
ends with no reply at all (the client turns that into "unknown board",
PROTOCOL.md section 6). One queryable per service and not per board: a board
the service knows but has lost (offline) is still answered for, and nothing is
declared or undeclared on the network as boards come and go.

While a board is online the service also holds an owner token
``<prefix>/<board>/owner/<name>@<host>`` and follows everyone's: a second owner of
the same board key (the same serial on two buses, or one name given twice) is a
``duplicate_board`` fault on both services, and while it lasts both publish the
board's STATE with ``ID_CONFLICT`` and without ``VALID`` and refuse its commands
but ``off`` (which board would obey is not known; zero drive is safe for both).

The command handlers are the service's boundary with any client. Puts land in
a Zenoh ring buffer (:data:`PUT_RING`, the newest kept), which costs Python
nothing per put: one thread waits on it (without the GIL), takes everything there,
drops a drive setpoint a later one in the same pass supersedes (counted through
``on_coalesced``), hands the rest to ``on_command`` (which validates and queues,
never waits for the bus), and then lets the ring fill for ``put_poll_s``: one send period of
``[limits] max_command_rate_hz``, at most :data:`PUT_POLL_S`. So a client flooding puts cannot take the
interpreter away from ingest, and a controller's stream at the rate the service forwards is not
coalesced into the drain's own period: at 1 kHz a 5 ms drain made the board apply every fifth
setpoint, a DC step five times as large every 5 ms, and the windows holding those steps were
LOW_CARRIER (issue 13, PROTOCOL.md section 5). Each query is handled in its callback and answered
exactly once whatever happens. Refused puts are logged at a limited rate (a
flooding client must not flood the log as well). :meth:`ZenohIO.close_commands`
withdraws the command keys first on shutdown.

:class:`SessionOpener` opens the session. A Zenoh client whose router is not up cannot open
one (zenoh 1.x tries a client's ``connect`` endpoints once and fails, whatever
``connect/exit_on_failure`` says; a ``connect/timeout_ms`` of -1 would block the caller until
the router comes). So the service tries once at start and, for a client, keeps trying on its own
thread with back-off while ingest runs; the service declares its keys when the session opens.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
import time
from collections.abc import Callable

import zenoh

from solenoid_protocol import payloads as pl

from ..errors import ConfigError

log = logging.getLogger(__name__)

STATE_ENCODING = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(pl.STATE_SCHEMA)
JSON = zenoh.Encoding.APPLICATION_JSON
CMD_LOG_PERIOD_S = 1.0  # at most one log line per this long about refused puts
PUT_RING = 1024  # command puts buffered between drains; under a flood the oldest go
PUT_POLL_S = 0.005  # after a pass, the put thread lets the ring fill at most this long (a flood coalesces)
DRIVE_VERBS = frozenset({"current", "force", "voltage", "off"})  # one setpoint: the newest wins
_VALID = int(pl.StateFlags.VALID)
_ID_CONFLICT = int(pl.StateFlags.ID_CONFLICT)
ROUTER_RETRY_S = 0.25  # first retry of a client whose router is not up; it doubles ...
ROUTER_RETRY_MAX_S = 5.0  # ... up to this
ROUTER_LOG_PERIOD_S = 10.0  # "waiting for router" at most this often in the log


def _config_value(config: zenoh.Config, key: str):
    try:
        return json.loads(config.get_json(key))
    except Exception:  # a key this Zenoh release does not have: unset
        return None


class SessionOpener:
    """Opens the service's Zenoh session; a client whose router is absent waits for it.

    Parameters
    ----------
    make_config : callable() -> zenoh.Config
        A fresh configuration for each attempt.
    on_open : callable(zenoh.Session)
        Called once with the open session (on the opener's thread when it had to wait).
    stop : threading.Event
        The service's: the waiting ends when it is set.
    """

    def __init__(
        self, make_config: Callable[[], zenoh.Config], on_open: Callable[[zenoh.Session], None], stop: threading.Event
    ) -> None:
        self._make_config = make_config
        self._on_open = on_open
        self._stop = stop
        conf = make_config()
        self.mode = _config_value(conf, "mode") or "peer"
        eps = _config_value(conf, "connect/endpoints")
        if isinstance(eps, dict):  # per-mode endpoints: {"client": [...], ...}
            eps = eps.get(self.mode, [])
        self.endpoints = [str(e) for e in eps] if isinstance(eps, list) else []
        self.connected = False
        self.attempts = 0
        self.last_error = ""
        self._t0 = time.monotonic()
        self.waited_s: float | None = None  # how long the router was waited for, once connected

    def open_now(self) -> zenoh.Session | None:
        """One attempt on the caller's thread: the session, or None when a client's router is not
        up (then :meth:`start_background`). Any other failure is a :class:`ConfigError`."""
        session = self._attempt()
        if session is None and self.mode != "client":
            raise ConfigError(f"zenoh: cannot open the session ({self.mode} mode): {self.last_error}")
        if session is None:
            log.warning(
                "waiting for router %s: %s; retrying in the background (CAN ingest goes on)",
                ", ".join(self.endpoints) or "-",
                self.last_error,
            )
        return session

    def start_background(self) -> threading.Thread:
        t = threading.Thread(target=self._wait, name="zenoh-router-wait", daemon=True)
        t.start()
        return t

    def status(self) -> dict:
        """What health and the status line say of the session (PROTOCOL.md §6, ``zenoh``)."""
        return {
            "connected": self.connected,
            "mode": self.mode,
            "waiting_for": [] if self.connected else list(self.endpoints),
            "connect_attempts": self.attempts,
            "router_wait_s": self.waited_s if self.connected else time.monotonic() - self._t0,
            "last_error": None if self.connected else self.last_error,
        }

    def _attempt(self) -> zenoh.Session | None:
        self.attempts += 1
        try:
            session = zenoh.open(self._make_config())
        except zenoh.ZError as err:
            self.last_error = str(err).split(" at ", 1)[0].strip()  # Zenoh appends the Rust source line
            return None
        self.connected = True
        self.waited_s = time.monotonic() - self._t0
        return session

    def _wait(self) -> None:
        backoff = ROUTER_RETRY_S
        next_log = time.monotonic() + ROUTER_LOG_PERIOD_S
        while not self._stop.wait(backoff):
            session = self._attempt()
            if session is not None:
                log.info(
                    "connected to router %s after %.1f s (%d attempts)",
                    ", ".join(self.endpoints) or "-",
                    self.waited_s,
                    self.attempts,
                )
                try:
                    self._on_open(session)
                except Exception:  # the declarations failed: nothing is published, say so loudly
                    log.exception("cannot declare the service's Zenoh keys")
                return
            backoff = min(2.0 * backoff, ROUTER_RETRY_MAX_S)
            if time.monotonic() >= next_log:
                next_log = time.monotonic() + ROUTER_LOG_PERIOD_S
                log.warning(
                    "still waiting for router %s (%.0f s, %d attempts): %s",
                    ", ".join(self.endpoints) or "-",
                    time.monotonic() - self._t0,
                    self.attempts,
                    self.last_error,
                )


class BoardChannel:
    """The Zenoh side of one board.

    ``owner_key`` is this service's owner token for the board, held while it is online;
    ``others`` says which other services hold one for the same board now.
    """

    def __init__(
        self,
        session: zenoh.Session,
        prefix: str,
        board: str,
        owner_key: str | None = None,
        others: Callable[[], list[str]] | None = None,
    ) -> None:
        self.board = board
        self._session = session
        self._owner_key = owner_key
        self._others = others or (lambda: [])
        self._owner: zenoh.LivelinessToken | None = None
        self._dup_since_ns: int | None = None
        self._dup_lock = threading.Lock()
        self.duplicate_events = 0  # times another owner appeared while this board was online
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

    # ------------------------------------------------------------ duplicate board key
    def duplicates(self) -> list[str]:
        """The other services (``<name>@<host>``) that have this board online while we do."""
        return self._others() if self._token is not None else []

    def note_duplicates(self) -> None:
        """Track when a duplicate began, count and log its onsets and ends (owners or online changed)."""
        with self._dup_lock:  # the owner subscriber's thread and housekeeping's both call this
            self._note_duplicates()

    def _note_duplicates(self) -> None:
        others = self.duplicates()
        if others and self._dup_since_ns is None:
            self._dup_since_ns = time.time_ns()
            self.duplicate_events += 1
            log.error(
                "board %s is also claimed by service %s: duplicate board key (the same serial on two "
                "buses, or one name given twice); its estimates are not VALID and commands to it "
                "other than off are refused until one of them goes",
                self.board,
                ", ".join(others),
            )
        elif not others and self._dup_since_ns is not None:
            self._dup_since_ns = None
            log.warning("board %s: duplicate board key gone", self.board)

    def mark(self, states: list) -> list:
        """``states`` as they may go out: never VALID while another service claims the board."""
        if not self.duplicates():
            return states
        return [dataclasses.replace(s, flags=(s.flags & ~_VALID) | _ID_CONFLICT) for s in states]

    def duplicate_health(self) -> dict:
        others = self.duplicates()
        return {
            "active": bool(others),
            "others": [dict(zip(("service", "host"), _split_service_id(o)), service_id=o) for o in others],
            "since_ns": self._dup_since_ns if others else None,
            "events": self.duplicate_events,
        }

    def publish_health(self, obj: dict) -> None:
        dup = self.duplicate_health()
        obj = dict(obj, duplicate_board=dup)
        if dup["active"]:
            obj["faults"] = [*obj.get("faults", []), "duplicate_board"]
        self._health.put(pl.encode_json(obj))

    def set_online(self, online: bool) -> None:
        if online and self._token is None:
            self._token = self._session.liveliness().declare_token(self._alive_key)
            if self._owner_key is not None:
                self._owner = self._session.liveliness().declare_token(self._owner_key)
            self.note_duplicates()
        elif not online and self._token is not None:
            self._token.undeclare()
            self._token = None
            if self._owner is not None:
                self._owner.undeclare()
                self._owner = None
            self.note_duplicates()

    def close(self) -> None:
        try:
            self.set_online(False)
        except (zenoh.ZError, RuntimeError):  # see below
            self._token = None
        for p in (self._state, self._health):
            try:
                p.undeclare()
            except (zenoh.ZError, RuntimeError):
                # ZError: the session is already closing. RuntimeError ("Already borrowed"): the
                # binding refuses an undeclare while another thread is inside put() on the same
                # publisher, which an ingest thread that outlived stop()'s join may be; closing
                # the session below withdraws the declaration anyway, and stop() must go on.
                pass


def _split_service_id(service_id: str) -> tuple[str, str | None]:
    """``"<name>@<host>"`` -> (name, host); a service id without ``@`` has no host."""
    name, at, host = service_id.rpartition("@")
    return (name, host) if at else (service_id, None)


class ZenohIO:
    """The service's Zenoh session and service-wide declarations.

    ``owns(board)`` says whether this service answers for ``board`` (commands and info); a
    service answers for every key when it is not given. ``service_id`` (``<name>@<host>``)
    names the service's owner tokens; without it none are declared or followed.
    """

    def __init__(
        self,
        session: zenoh.Session,
        prefix: str,
        service_name: str,
        on_command: Callable[[str, str, bytes | None], tuple[bool, dict]],
        on_info: Callable[[str], dict | None],
        owns_session: bool,
        on_coalesced: Callable[[str, int], None] | None = None,
        owns: Callable[[str], bool] | None = None,
        service_id: str | None = None,
        put_poll_s: float = PUT_POLL_S,
    ) -> None:
        self.session = session
        # waiting longer than one send period of the command queue only delays and coalesces
        self._put_poll_s = min(max(float(put_poll_s), 0.0), PUT_POLL_S)
        self.prefix = prefix
        self.service_id = service_id
        self._owns = owns_session
        self._owns_board = owns or (lambda board: True)
        self._on_command = on_command
        self._on_info = on_info
        self._on_coalesced = on_coalesced
        self._lock = threading.Lock()
        self._boards: dict[str, BoardChannel] = {}
        self._owners: dict[str, set[str]] = {}  # board -> other services holding its owner token
        self._owner_sub = None
        if service_id is not None:
            self._owner_sub = session.liveliness().declare_subscriber(
                f"{prefix}/*/owner/*", self._on_owner, history=True
            )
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
        # Once per published batch: a board already declared is found without the lock (a dict
        # read is atomic, and an entry only goes in close()).
        ch = self._boards.get(name)
        if ch is not None:
            return ch
        with self._lock:
            ch = self._boards.get(name)
            if ch is None:
                owner = None if self.service_id is None else pl.owner_key(name, self.service_id, self.prefix)
                ch = self._boards[name] = BoardChannel(
                    self.session, self.prefix, name, owner, lambda: self.other_owners(name)
                )
            return ch

    # -------------------------------------------------------------- owners
    def other_owners(self, board: str) -> list[str]:
        """The other services whose owner token for ``board`` is present now, sorted."""
        if not self._owners.get(board):  # the usual answer, per published batch: no lock needed
            return []
        with self._lock:
            return sorted(self._owners.get(board, ()))

    def _on_owner(self, sample: zenoh.Sample) -> None:
        head = self.prefix + "/"
        parts = str(sample.key_expr)[len(head) :].split("/")
        if len(parts) != 3 or parts[1] != "owner" or parts[2] == self.service_id:
            return
        board, other = parts[0], parts[2]
        present = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            owners = self._owners.setdefault(board, set())
            if present == (other in owners):
                return
            (owners.add if present else owners.discard)(other)
            ch = self._boards.get(board)
        if ch is not None:
            ch.note_duplicates()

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

    def _handle(self, key: str, payload: bytes | None) -> tuple[bool, dict] | None:
        """The reply to one command (put or query), or None: not this service's board, no reply."""
        if not self._cmd_open:  # a callback already under way when the keys were withdrawn
            return False, {"ok": False, "reason": "stopping", "error": "the service is stopping"}
        target = self._split(key)
        if target is None:
            return False, {"ok": False, "reason": "unknown_command", "error": f"not a command key: {key[:200]}"}
        try:
            if not self._owns_board(target[0]):
                return None  # another service's board (or nobody's): its owner answers
            ch = self._boards.get(target[0])
            # off is let through: both boards going to zero drive is safe whichever obeys.
            if ch is not None and target[1] != "off" and (others := ch.duplicates()):
                return False, {
                    "ok": False,
                    "board": target[0],
                    "command": target[1],
                    "reason": "duplicate_board",
                    "error": f"board {target[0]!r} is also claimed by {', '.join(others)}: command refused",
                }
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
        # The handler, not the subscriber: its recv() waits without the GIL (no wake-ups while no
        # command comes, where polling woke this thread 200 times a second) and ends with a
        # ZError once close_commands() undeclares the subscriber (which a recv() on the
        # subscriber object itself would refuse: "Already borrowed").
        ring = self._cmd_sub.handler
        while self._cmd_open:
            try:
                first = ring.recv()
            except zenoh.ZError:  # the subscriber is gone: stopping
                return
            try:
                batch = [first]
                while len(batch) < PUT_RING and (smp := ring.try_recv()) is not None:
                    batch.append(smp)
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
                    answer = self._handle(key, smp.payload.to_bytes())
                    if answer is not None and not answer[0]:
                        self._log_refused(key, answer[1])
                time.sleep(self._put_poll_s)  # let the ring fill: a flood is then coalesced, not parsed
            except Exception:
                log.exception("internal error handling a command put")
                time.sleep(self._put_poll_s)

    def _cmd_query(self, query: zenoh.Query) -> None:
        answer: tuple[bool, dict] | None
        try:
            key = str(query.key_expr)
            payload = query.payload.to_bytes() if query.payload is not None else None
            answer = self._handle(key, payload)
        except Exception as err:
            log.exception("internal error handling a command query")
            answer = False, {"ok": False, "reason": "internal", "error": f"internal error: {type(err).__name__}"}
        try:
            if answer is None:
                pass  # not ours: finished below without a reply
            elif answer[0]:
                ok, reply = answer
                query.reply(query.key_expr, pl.encode_json(reply), encoding=JSON)
            else:
                query.reply_err(pl.encode_json(answer[1]), encoding=JSON)
        except zenoh.ZError as err:  # the querier gave up, or the session is closing
            log.debug("command reply not delivered: %s", err)
        finally:
            # Finish the query now: Zenoh ends it when the object is released, and a reference
            # kept alive a little longer (a traceback in a reference cycle) would leave the
            # querier waiting for its timeout and then add a second, "Timeout", reply.
            query.drop()

    def _info_query(self, query: zenoh.Query) -> None:
        try:
            key = str(query.key_expr)
            # A wildcard query (solenoid/*/info) is answered once per online board; a board this
            # service does not have is left to its owner (no reply).
            with self._lock:
                names = list(self._boards) if "*" in key else [key[len(self.prefix) + 1 :].split("/")[0]]
            for name in names:
                info = self._on_info(name)
                if info is not None:
                    query.reply(pl.info_key(name, self.prefix), pl.encode_json(info), encoding=JSON)
        except zenoh.ZError as err:  # the querier gave up, or the session is closing
            log.debug("info reply not delivered: %s", err)
        except Exception:
            log.exception("internal error handling an info query")
        finally:
            query.drop()  # finished now, not when the object happens to be released (see _cmd_query)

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
        for d in (self._info_q, self._svc_health, self._owner_sub):
            if d is None:
                continue
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
        if self._owns:
            self.session.close()
