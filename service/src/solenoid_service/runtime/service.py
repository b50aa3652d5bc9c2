"""The service: CAN channels in, estimates out on Zenoh, as a systemd-style daemon.

:class:`Service` owns the parts and wires them; each part is its own module:

- :mod:`.canbus` :class:`~.canbus.Buses`: opens, reads, writes and closes the buses, and records;
- :mod:`.frames` :class:`~.frames.FrameProcessor`: the board sessions, frames in, estimates out;
- :mod:`.ingest` :class:`~.ingest.Ingest`: the threads that read the channels and hand batches on;
- :mod:`.housekeeping` :class:`~.housekeeping.Housekeeping`: INFO retry, keep-alive, liveliness,
  health, the systemd watchdog and status;
- :mod:`.admission` :class:`~.admission.CommandAdmission`: controller commands, checked and queued;
- :mod:`.zenoh_io` :class:`~.zenoh_io.ZenohIO`: every Zenoh key the service declares, and
  :class:`~.zenoh_io.SessionOpener`: the session, which a client may have to wait for (its
  router down at start: the service runs, ingests and keeps boards safe, and declares its keys
  once the router is up);
- :mod:`.tuning` :class:`~.tuning.ProcessTuning`: BLAS threads and the GIL switch interval.

Threads: the ingest thread and one per channel (:mod:`.ingest`), the housekeeping
thread, the command queue's sender; Zenoh callbacks (commands, info queries) run on
Zenoh's threads. One lock (``Service._lock``) guards the board sessions. The public API
below the lifecycle is what a program embedding the service (the calibration tool, the
demo, tests) uses; it returns snapshots, never a session that ingest is changing.
``store_calibration`` writes a table to a board's calibration record (PROTOCOL.md 4.8): local
only, deliberately not reachable from Zenoh.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from solenoid_protocol import CalMethod, CalRecordStatus, CalStage, CalStatus, Status
from solenoid_protocol.calrecord import CAL_RECORD_MAX_N_CURVE, CalRecord
from solenoid_protocol.payloads import encode_state

from .. import __version__
from ..config import ServiceConfig
from ..errors import BoardNotFound, CommandRejected
from ..estimate import chain as estimate_chain
from . import kernels
from .admission import CommandAdmission, find_board
from .canbus import Buses
from .exposure import warn_if_exposed
from .frames import FrameProcessor
from .housekeeping import Housekeeping, Throughput
from .ingest import Ingest
from .sdnotify import SystemdNotifier
from .session import BoardSession
from .tuning import ProcessTuning

if TYPE_CHECKING:
    import can

log = logging.getLogger("solenoid_service")


@dataclass(frozen=True)
class BoardView:
    """A snapshot of one board session, for :meth:`Service.boards` and :meth:`Service.board`."""

    name: str
    channel: int
    node: int
    online: bool
    ready: bool  # INFO complete and the estimation pipeline built
    info_pending: bool
    status: Status | None
    status_ns: int
    stream_rate_sps: float | None
    excitation_frequency_hz: float | None

    @classmethod
    def of(cls, sess: BoardSession) -> BoardView:
        return cls(
            name=sess.name,
            channel=sess.channel,
            node=sess.node,
            online=bool(sess.online),
            ready=bool(sess.online and sess.pipeline is not None),
            info_pending=sess.info is None,
            status=sess.status,
            status_ns=int(sess.status_ns),
            stream_rate_sps=sess.stream_rate_sps,
            excitation_frequency_hz=sess.excitation_frequency_hz,
        )


class Service:
    """The running service.

    Parameters
    ----------
    cfg : ServiceConfig
    buses : list of can.BusABC, optional
        Already-open buses, one per ``cfg.can`` entry (tests and the demo pass
        in-process ``virtual`` buses). Buses given here are not closed by the service.
    zenoh_session : zenoh.Session, optional
        An open session to use instead of opening one from ``cfg.zenoh``.
    notifier : SystemdNotifier, optional
        systemd notify; default reads ``NOTIFY_SOCKET`` from the environment.
    pipeline_factory : callable(BoardSession) -> pipeline, optional
        Builds a board's estimation pipeline (default: :func:`pipeline.make_pipeline`).
    on_states : callable(BoardSession, list of State), optional
        Called on the ingest thread with every board's new estimates, after they are published.
    """

    def __init__(
        self,
        cfg: ServiceConfig,
        *,
        buses: list[can.BusABC] | None = None,
        zenoh_session=None,
        notifier: SystemdNotifier | None = None,
        pipeline_factory: Callable | None = None,
        on_states: Callable | None = None,
    ) -> None:
        self.cfg = cfg
        self._zenoh_session = zenoh_session
        self.notifier = notifier or SystemdNotifier()
        if pipeline_factory is None:
            from .pipeline import make_pipeline as pipeline_factory
        pipeline_factory = _starting_kernels_for_python_chains(pipeline_factory, cfg)
        self._on_states = on_states
        self._lock = threading.RLock()  # the board sessions: ingest, housekeeping, commands, this API
        self._stop = threading.Event()
        self.ready = threading.Event()  # set with the first estimate (published, or no router yet)
        self.zio = None  # ZenohIO, once the Zenoh session is open (start(), or later for a waiting client)
        self._opener = None  # SessionOpener, when the service opens its own session
        self.unpublished_estimates = 0  # computed while there was no Zenoh session to publish them
        # The frame processor sends through the buses and reports boards coming online to
        # housekeeping (liveliness); both are made just below, and neither call comes before start().
        self.proc = FrameProcessor(
            cfg,
            lambda idx, node, msg: self.buses.send(idx, node, msg),
            pipeline_factory,
            on_online=lambda sess: self.housekeeping.board_online(sess),
        )
        self.sessions = self.proc.sessions
        self.channel_stats = self.proc.channel_stats
        self.buses = Buses(cfg.can, self.channel_stats, given=buses)
        self.throughput = Throughput()
        self.ingest = Ingest(self.buses, self.proc, self._lock, self._publish_states, self._stop)
        self.housekeeping = Housekeeping(
            cfg,
            self.proc,
            self._lock,
            self.notifier,
            self.throughput,
            self.ready,
            self._stop,
            progress=self.ingest.progress,
            zenoh_status=self._zenoh_status,
        )
        self.admission = CommandAdmission(cfg, self.sessions, self._lock)
        self._tuning = ProcessTuning()
        self._threads: list[threading.Thread] = []

    # ================================================================ lifecycle
    def start(self) -> None:
        from .zenoh_io import SessionOpener

        # No compile on the critical path: estimates come from the Python reference code until the
        # kernels (the observer's, the surface model's) are compiled or loaded in the background;
        # then every board switches to them. A cold compile takes ~12 s idle, a minute on a busy
        # host; a read-only file system may leave no place to cache them at all (see _jit).
        # With the compiled chain (estimate/_chain.c) no board needs numba: nothing is compiled
        # unless a board falls back to the Python chain (see _starting_kernels_for_python_chains).
        if self.cfg.estimation.chain == "python" or not estimate_chain.available():
            kernels.start_background(kalman=self.cfg.estimation.force_estimator == "kalman")
        else:
            kernels.defer_until_needed()
        self.housekeeping.mark_cpu()
        waiting = False
        if self._zenoh_session is not None:
            self._attach_zenoh(self._zenoh_session, owns=False)
        else:
            warn_if_exposed(self.cfg.zenoh.to_zenoh())  # once, at start
            self._opener = SessionOpener(
                self.cfg.zenoh.to_zenoh, lambda s: self._attach_zenoh(s, owns=True), self._stop
            )
            session = self._opener.open_now()
            if session is not None:
                self._attach_zenoh(session, owns=True)
            waiting = session is None
        if self.cfg.record:
            self.buses.record_to(self.cfg.record)
        self._tuning.apply()
        self._threads = self.ingest.start()
        self._threads.append(self.housekeeping.start())
        if waiting:
            self._threads.append(self._opener.start_background())
            self.notifier.status(self.housekeeping.status_text())
        log.info(
            "solenoid-service %s started: %d CAN channel(s) [%s], prefix %r",
            __version__,
            len(self.cfg.can),
            ", ".join(c.label for c in self.cfg.can),
            self.cfg.prefix,
        )

    def _attach_zenoh(self, session, owns: bool) -> None:
        """Declare the service's keys on an open session; boards already online get liveliness."""
        from .zenoh_io import ZenohIO

        zio = ZenohIO(
            session,
            self.cfg.prefix,
            self.cfg.name,
            self.admission.handle,
            self.info,
            owns_session=owns,
            on_coalesced=self.admission.coalesced,
            owns=self._owns_board,
            service_id=f"{self.cfg.name}@{self.cfg.host}",
            # drain puts once per send period: the queue forwards no faster (zenoh_io docstring)
            put_poll_s=1.0 / self.cfg.limits.max_command_rate_hz,
        )
        with self._lock:
            if self._stop.is_set():  # the router came up while the service was stopping
                zio.close()
                return
            self.zio = zio
            self.housekeeping.attach(zio)

    def _zenoh_status(self) -> dict:
        st = self._opener.status() if self._opener is not None else {"connected": self.zio is not None}
        st["unpublished_estimates"] = self.unpublished_estimates
        return st

    def stop(self, timeout_s: float = 0.8) -> None:
        """Stop taking commands, drive every board to zero, withdraw liveliness, close. Idempotent.

        The order is the point: first the command keys go (and a callback already running is
        refused), then the drive-off goes out under the command sender's lock, and from then on
        the service sends nothing, so drive-off is the last frame every board receives.
        """
        if self._stop.is_set():
            return
        self.notifier.stopping()
        self.admission.refuse_new()
        if self.zio is not None:
            self.zio.close_commands()

        def drive_off_last() -> None:
            with self._lock:
                for s in self.sessions.values():
                    s.drive_off()
                self.buses.close_tx()

        self.admission.close(drive_off_last)
        self._stop.set()
        self.ingest.release()
        deadline = time.monotonic() + timeout_s
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
        if not any(t.is_alive() for t in self._threads):  # else leave them: never write to a reused fd
            self.ingest.close()
        self._tuning.restore()
        with self._lock:
            zio = self.zio  # a session opened from now on is closed by _attach_zenoh (stop is set)
        if zio is not None:
            zio.close()
        self.buses.close()
        self.notifier.close()
        log.info("solenoid-service stopped")

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()

    def _owns_board(self, name: str) -> bool:
        """Whether ``name`` is one of this service's boards (INFO complete): it answers for it."""
        with self._lock:
            return find_board(self.sessions, name) is not None

    def _publish_states(self, published: list[tuple[BoardSession, list]]) -> None:
        """The ingest thread's new estimates: onto Zenoh, counted for health; the first makes us ready.

        Without a session yet (a client waiting for its router) they are counted, not kept: a
        late estimate is worth less than the next one."""
        zio = self.zio
        for sess, states in published:
            if zio is None:
                self.unpublished_estimates += len(states)
            else:
                ch = zio.board(sess.name)
                put = ch.publish_state
                states = ch.mark(states)  # another service claims the same board key: never VALID
                for s in states:
                    put(encode_state(s))
            self.throughput.note(len(states), time.time_ns() - states[-1].t_ns)
            if self._on_states is not None:
                self._on_states(sess, states)
        if not self.ready.is_set():
            self.ready.set()
            self.notifier.ready(self.housekeeping.status_text())
            log.info("first estimates %s; ready", "published" if zio is not None else "computed (no Zenoh session yet)")

    # ================================================================ public API
    # What a program embedding the service (the calibration tool, the demo, tests) may use. Each
    # call takes the service's lock for a snapshot and returns plain values, so a caller never
    # holds a session object that ingest is changing.
    def boards(self) -> list[BoardView]:
        """A snapshot of every board session the service knows (INFO complete or not)."""
        with self._lock:
            return [BoardView.of(s) for s in self.sessions.values()]

    def board(self, name: str) -> BoardView | None:
        """The board named ``name`` (INFO complete), or None."""
        with self._lock:
            sess = find_board(self.sessions, name)
            return None if sess is None else BoardView.of(sess)

    def wait_for_board(self, name: str, timeout_s: float, *, poll_s: float = 0.05) -> BoardView:
        """Block until board ``name`` is online with its pipeline built; :class:`BoardNotFound` after
        ``timeout_s``, naming the boards seen and the buses' last errors."""
        deadline = time.monotonic() + timeout_s
        while True:
            view = self.board(name)
            if view is not None and view.ready:
                return view
            if time.monotonic() >= deadline:
                seen = ", ".join(sorted(b.name for b in self.boards())) or "none"
                errs = "; ".join(self.bus_errors())
                raise BoardNotFound(
                    f"no board {name} online within {timeout_s:.0f} s (boards seen: {seen})"
                    + (f"; CAN: {errs}" if errs else "")
                )
            self._stop.wait(poll_s)

    def bus_errors(self) -> list[str]:
        """The last error of each CAN channel that has one."""
        return [st.last_error for st in self.channel_stats if st.last_error]

    def command(self, board: str, verb: str, payload: dict | bytes | None = None) -> dict:
        """Send one command exactly as a controller's ``cmd/<verb>`` query would: the same parsing,
        limits, board-rule checks and queue. Returns the reply body; raises
        :class:`~..errors.CommandRejected` (with the reply's ``reason``) when refused."""
        raw = payload if isinstance(payload, (bytes, type(None))) else json.dumps(payload).encode()
        ok, body = self.admission.handle(board, verb, raw)
        if not ok:
            raise CommandRejected(
                f"command {verb} for {board} refused: {body.get('error')}", reason=str(body.get("reason", "rejected"))
            )
        return body

    def store_calibration(
        self,
        board: str,
        table,
        *,
        method: int = CalMethod.SELF_CALIBRATION,
        date_unix_s: int | None = None,
        stroke_min_m: float | None = None,
        stroke_max_m: float | None = None,
        frequency_hz: float | None = None,
        timeout_s: float = 5.0,
    ) -> dict:
        """Write a table ``x(L, I)`` to ``board``'s calibration record (PROTOCOL.md 4.8) and wait
        for the board to store it; then ask for INFO again, so the service runs on it.

        ``table`` is a :class:`~..estimate.models.TableCalibration` (a table record), a
        :class:`~..estimate.models.DesaturatedCurve` (a curve record) or a
        :class:`~..estimate.models.Calibration` holding one (its curve when it has one; its stroke
        and frequency are then the defaults). Stroke and frequency default to the board's INFO
        page 2. The values go to the board as f32. A local, privileged operation: it is not
        offered on Zenoh (a controller's ``cmd/**`` cannot reach it); ``solenoid-calibrate
        store`` is its command line.

        Returns ``{"crc32", "n_words", "date_unix_s", "method"}``. Raises
        :class:`~..errors.BoardNotFound` (no such board with INFO), ``ValueError`` (a table the
        protocol cannot carry: NaN cells, too many points), :class:`~..errors.CommandRejected`
        with ``reason`` the board's ``cal_record_status`` name (``crc_mismatch``,
        ``not_monotone``, ``out_of_range``, ``bad_length``, ``busy``, ...) or ``timeout`` (no
        answer to a step within ``timeout_s``).
        """
        from ..estimate.models import Calibration, DesaturatedCurve, TableCalibration

        with self._lock:
            sess = find_board(self.sessions, board)
            info = None if sess is None else sess.info
        if sess is None or info is None:
            raise BoardNotFound(f"no board {board} with INFO")
        c = info.calibration
        if isinstance(table, Calibration):
            stroke_min_m = table.stroke_min_m if stroke_min_m is None else stroke_min_m
            stroke_max_m = table.stroke_max_m if stroke_max_m is None else stroke_max_m
            frequency_hz = table.cal_frequency_hz if frequency_hz is None else frequency_hz
            table = table.position if table.desaturated is None else table.desaturated
        box = {
            "stroke_min_m": c.stroke_min_m if stroke_min_m is None else stroke_min_m,
            "stroke_max_m": c.stroke_max_m if stroke_max_m is None else stroke_max_m,
            "frequency_hz": c.cal_frequency_hz if frequency_hz is None else frequency_hz,
            "method": int(method),
            "date_unix_s": int(time.time()) if date_unix_s is None else int(date_unix_s),
        }
        if isinstance(table, DesaturatedCurve):  # a curve record (PROTOCOL.md 4.8)
            if len(table.inductance_h) > CAL_RECORD_MAX_N_CURVE:
                raise ValueError(
                    f"a curve record holds at most {CAL_RECORD_MAX_N_CURVE} knots, the curve has "
                    f"{len(table.inductance_h)} (tools.calibrate.store.board_calibration picks them)"
                )
            record = CalRecord.curve(
                table.inductance_h, table.position_m, table.saturation_per_a2, i_max_a=table.current_max_a, **box
            )
        elif isinstance(table, TableCalibration):
            import numpy as np

            if not np.all(np.isfinite(table.position_m_table)):
                raise ValueError("a board stores finite tables only: the table has NaN cells (uncalibrated region)")
            record = CalRecord.table(table.inductance_h, table.current_a, table.position_m_table, **box)
        else:
            raise ValueError(f"a board stores a TableCalibration or a DesaturatedCurve, got {type(table).__name__}")
        self._write_record(sess, record, timeout_s)
        with self._lock:
            sess.want_info()  # the new table is the board's now: run on it
        return {
            "crc32": f"{record.crc32():08x}",
            "n_words": record.n_words,
            "date_unix_s": record.date_unix_s,
            "method": CalMethod(record.method).name.lower(),
        }

    def _write_record(self, sess: BoardSession, record: CalRecord, timeout_s: float) -> None:
        """BEGIN, DATA..., COMMIT, each sent only once the board answered the one before (so a
        write never queues more than one frame on the bus: it is paced by the board)."""
        steps: list[tuple[object, CalStage]] = [(record.begin(), CalStage.BEGIN)]
        steps += [(f, CalStage.DATA) for f in record.data_frames()]
        steps.append((record.commit(), CalStage.COMMIT))
        for msg, stage in steps:
            with self._lock:
                sess.cal_replies.clear()
                sent = sess.send_command(msg)
            if not sent:
                raise CommandRejected(f"calibration record for {sess.name}: cannot send {type(msg).__name__}", "bus")
            reply = self._await_cal_reply(sess, stage, timeout_s)
            if reply is None:
                raise CommandRejected(
                    f"calibration record for {sess.name}: no CAL_STATUS answer to {type(msg).__name__} "
                    f"within {timeout_s:g} s (a board of the first release does not know the record)",
                    "timeout",
                )
            status = (
                CalRecordStatus(reply.cal_record_status)
                if reply.cal_record_status in {int(s) for s in CalRecordStatus}
                else None
            )
            if status is not CalRecordStatus.OK:
                name = status.name.lower() if status is not None else f"status_{reply.cal_record_status}"
                raise CommandRejected(
                    f"calibration record for {sess.name} refused by the board at {stage.name.lower()}: {name}", name
                )

    def _await_cal_reply(self, sess: BoardSession, stage: CalStage, timeout_s: float) -> CalStatus | None:
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                # The replies were cleared when the step was sent and one board answers in order,
                # so the first answer of this stage is this step's.
                for r in sess.cal_replies:
                    if r.cal_stage == stage:
                        return r
            if time.monotonic() >= deadline or self._stop.is_set():
                return None
            self._stop.wait(0.002)

    def keep_alive(self, board: str) -> None:
        """Count as a live controller of ``board`` (the service then keeps its watchdog fed), as any
        accepted command does."""
        with self._lock:
            sess = find_board(self.sessions, board)
            if sess is not None:
                sess.controller_ns = time.time_ns()

    def info(self, board: str) -> dict | None:
        """The board's info record, as published on ``solenoid/<board>/info`` (None: no such board)."""
        with self._lock:
            sess = find_board(self.sessions, board)
            if sess is None:
                return None
            pipe = sess.pipeline
            status = sess.calibration_status() if pipe is None else None
        # Outside the lock: the pipeline's calibration record (its estimator figures are a few
        # hundred ms of scipy's import and a Riccati solve the first time) must not hold up ingest,
        # which takes the same lock for every frame (it did: a 0.3-0.5 s stall when the first
        # controller asked, issue 13). They are not computed ahead: the compiled chain's start
        # loads no scipy (tests/architecture/test_lazy_imports.py). A pipeline replaced meanwhile
        # is still a consistent record of the one this query found.
        calibration = pipe.calibration_dict() if pipe is not None else status
        with self._lock:
            return {
                "board": sess.name,
                "channel": self.cfg.can[sess.channel].label,
                "node": sess.node,
                "info": sess.info.to_dict(),
                # usable or not, with the reason (CAL_UNUSABLE); the build error if there is no pipeline
                "calibration": calibration,
                "config": {
                    "estimation": self.cfg.estimation.__dict__,
                    "limits": self.cfg.limits.__dict__,
                    "stream": self.cfg.stream.__dict__,
                    "keepalive": self.cfg.keepalive.__dict__,
                    "prefix": self.cfg.prefix,
                },
                "health": sess.health(),
            }


def _starting_kernels_for_python_chains(factory: Callable, cfg) -> Callable:
    """``factory``, which also starts the background kernel compile the first time a board's
    pipeline runs the Python chain (a configuration the compiled one does not support): its
    numba kernels then come off the critical path as before; with the compiled chain none is needed."""

    def build(session):
        pipeline = factory(session)
        if getattr(pipeline, "chain", "c") != "c":
            kernels.start_background(kalman=cfg.estimation.force_estimator == "kalman")
        return pipeline

    return build
