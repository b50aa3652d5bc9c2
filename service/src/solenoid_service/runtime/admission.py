"""Controller commands in: checked against the board they are for, then queued for the bus.

:class:`CommandAdmission` is what a ``cmd/<verb>`` query (on Zenoh's threads) and
:meth:`Service.command <.service.Service.command>` (in-process) both reach: the payload
is parsed (:func:`~.commands.parse_payload`), the board looked up, its node-id conflict
state checked, the codec messages built against what the service knows of the board
(:func:`~.commands.build_commands`) and submitted to the :class:`~.command_queue.CommandQueue`,
whose one sender thread puts them on the bus through the board's session. Every input,
however broken, gets a reply; nothing here waits for the bus. :meth:`CommandAdmission.close`
is the first half of the service's safe stop.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from solenoid_protocol import SetDrive

from ..config import ServiceConfig
from ..errors import CommandRejected
from .command_queue import CONFIG, DRIVE, CommandQueue
from .commands import CommandContext, build_commands, parse_payload
from .session import BoardSession

log = logging.getLogger("solenoid_service")


def find_board(sessions: dict[tuple[int, int], BoardSession], name: str) -> BoardSession | None:
    """The session of the board named ``name`` once its INFO is complete, or None."""
    for s in sessions.values():
        if s.name == name and s.info is not None:
            return s
    return None


class CommandAdmission:
    """Validates controller commands and queues the accepted ones (see the module docstring).

    Parameters
    ----------
    cfg : ServiceConfig
        The limits (payload size, command rate and values) come from ``cfg.limits``.
    sessions : dict
        The frame processor's board sessions, read under ``lock``.
    lock : threading.RLock
        The service's lock over the sessions; held for lookups and pure checks only.
    """

    def __init__(
        self, cfg: ServiceConfig, sessions: dict[tuple[int, int], BoardSession], lock: threading.RLock
    ) -> None:
        self.cfg = cfg
        self.sessions = sessions
        self._lock = lock
        # Validated on the callers' threads, sent by the queue's own thread.
        self._queue = CommandQueue(self._send, cfg.limits.max_command_rate_hz)
        self._open = True

    def handle(self, board: str, verb: str, payload: bytes | None) -> tuple[bool, dict]:
        """Validate one controller command and queue it; the reply (ok, body) for the caller.

        Runs on Zenoh's threads and never raises: every input, however broken, gets a reply.
        Never waits for the bus: the command queue's sender puts commands there.
        """
        try:
            return self._handle_checked(board, verb, payload)
        except Exception as err:  # the boundary: a bug here must cost one command, not the reply
            log.exception("internal error handling command %s for board %r", verb[:40], board[:40])
            return False, {
                "ok": False,
                "board": board,
                "command": verb,
                "reason": "internal",
                "error": f"internal error: {type(err).__name__}",
            }

    def _handle_checked(self, board: str, verb: str, payload: bytes | None) -> tuple[bool, dict]:
        def refused(reason: str, error: str) -> tuple[bool, dict]:
            return False, {"ok": False, "board": board, "command": verb, "reason": reason, "error": error}

        if not self._open:
            return refused("stopping", "the service is stopping; commands are no longer accepted")
        bad: tuple[str, str] | None = None  # not the exception itself: its traceback would pin frames
        try:
            obj = parse_payload(payload, self.cfg.limits.max_command_bytes)
        except CommandRejected as err:
            obj, bad = None, (err.reason, str(err))
        with self._lock:  # held for a dictionary lookup and pure checks only: ingest takes it too
            sess = find_board(self.sessions, board)
            if sess is None:
                return refused("unknown_board", f"unknown board {board!r}")
            if sess.conflict_active(time.time_ns()):
                # Two boards would obey it: refuse until the conflict is gone (health says why).
                sess.counters.commands_rejected += 1
                return refused("node_conflict", f"node id conflict on node {sess.node}: command refused")
            key = (sess.channel, sess.node)
            self._queue.attach(key, sess.command_stats)
            if bad is not None:
                sess.counters.commands_rejected += 1
                self._queue.refused(key, bad[0])
                return refused(*bad)
            try:
                streaming, rate = sess.expected_stream()
                scaling = sess.info.scaling
                ctx = CommandContext(
                    stream_rate_sps=rate,
                    excitation_frequency_hz=sess.expected_excitation_hz(),
                    force_to_current=getattr(sess.pipeline, "force_to_current", None),
                    adc_rate_sps=int(sess.info.identity.adc_rate_sps) or None,
                    voltage_limit_v=float(scaling.voltage_limit_v),
                    current_limit_a=float(scaling.current_limit_a),
                    board_state=None if sess.status is None else int(sess.status.state),
                    streaming=streaming,
                )
                msgs = build_commands(verb, obj, self.cfg.limits, ctx)
            except CommandRejected as err:
                sess.counters.commands_rejected += 1
                self._queue.refused(key, err.reason)
                return refused(err.reason, str(err))
            kind = DRIVE if all(isinstance(m, SetDrive) for m in msgs) else CONFIG
            why = self._queue.submit(key, kind, msgs)
            if why is not None:
                sess.counters.commands_rejected += 1
                return refused(
                    why,
                    "the service is stopping"
                    if why == "stopping"
                    else "too many configuration commands are waiting for the bus; retry later",
                )
            now_ns = time.time_ns()
            sess.controller_ns = now_ns
            sess.note_accepted(msgs, now_ns)
        return True, {"ok": True, "board": board, "command": verb, "sent": [type(m).__name__ for m in msgs]}

    def coalesced(self, board: str, n: int) -> None:
        """``n`` drive puts for ``board`` were superseded before they were parsed."""
        with self._lock:
            sess = find_board(self.sessions, board)
            key = None if sess is None else (sess.channel, sess.node)
        if key is not None:
            self._queue.coalesced(key, n)

    def _send(self, key: tuple[int, int], msgs: list) -> None:
        """The command queue's sender: one accepted command onto the board's bus."""
        sess = self.sessions.get(key)
        if sess is not None:
            sess.send_commands(msgs)

    def refuse_new(self) -> None:
        """From now on every command is refused with reason ``stopping``."""
        self._open = False

    def close(self, final: Callable[[], None]) -> None:
        """Drop what is still queued and run ``final`` (the drive-off) under the sender's lock, so
        that no queued command can reach a board after it (:meth:`CommandQueue.close`)."""
        self._queue.close(final)
