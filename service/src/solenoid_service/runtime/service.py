"""The service: CAN channels in, estimates out on Zenoh, as a systemd-style daemon.

Threads: one *ingest* thread serves every channel whose bus can be waited on with
``select`` (socketcan, udp_multicast): it waits until any of them has frames,
reads everything queued on every ready channel without waiting any further, and
processes it as one batch per board. Batches therefore stay one frame long when
the service is idle (latency is that of one frame: nothing ever waits for more
frames) and grow by themselves under load, which is what amortises the
pipeline's per-call cost over many frames. Only when the thread is saturated
(frames are waiting the moment a pass ends) does it hold the next pass back a
little (:class:`IngestPacer`), so that it does not burn a whole core on small
batches. One thread per channel opens it (and
re-opens it with back-off after a failure) and, for a bus that cannot be
selected (python-can's ``virtual``), also reads it in the same way. One
housekeeping thread does INFO requests, keep-alives, liveliness, health and
systemd notify. Zenoh callbacks (commands, info queries) run on Zenoh's threads.
One lock guards the board sessions.

A failing channel (bus error, vanished interface, CAN 2.0 where FD is needed)
is reported loudly, closed and re-opened with back-off; it never stops the
other channels or hangs shutdown. Frames that cannot be decoded are counted
and logged at a limited rate.
"""
from __future__ import annotations

import collections
import ctypes
import json
import logging
import os
import resource
import selectors
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import can

from solenoid_protocol import SetDrive, Status, encode
from solenoid_protocol.payloads import encode_state

from .. import __version__
from . import kernels
from .canbus import Drainer, echoes_own_sends, make_drainer, make_message, open_bus, selectable_fd
from .command_queue import CONFIG, DRIVE, CommandQueue
from .commands import CommandContext, build_commands, parse_payload
from ..config import ServiceConfig
from ..errors import BoardNotFound, BusError, CommandRejected
from .exposure import warn_if_exposed
from .frames import FrameProcessor
from .sdnotify import SystemdNotifier
from .session import BoardSession

log = logging.getLogger("solenoid_service")


HOUSEKEEPING_S = 0.05
HEALTH_PERIOD_S = 1.0
MAX_BATCH = 512            # frames read from one channel per pass (the others get their turn)
POLL_S = 0.05              # longest wait in recv/select: how soon a stop or a new channel is seen
SWITCH_INTERVAL_S = 0.001  # GIL hand-over: a thread woken by its socket waits at most this long
BUSY_TARGET = 0.85         # under saturation, keep the ingest thread busy about this fraction of the time
MAX_LINGER_S = 0.005       # ... by waiting at most this long between passes
MAX_PENDING_ECHOES = 4096  # distinct sent frames whose echo the recorder still expects, at most


class IngestPacer:
    """When the ingest thread may start its next pass: at once, unless it is saturated.

    The pipeline costs much more per call than per frame, so a saturated loop (one that finds
    frames waiting the moment it finishes a pass) would spend a whole core on small batches.
    Then, and only then, the next pass is held back until the last one's work is ``busy_target``
    of the time since it started (at most ``max_linger_s`` more): batches grow, the CPU the
    service needs falls, and latency grows by about that linger. A loop that had to wait for
    its frames (idle, or one or a few boards) is never held back: a frame is processed the
    moment it arrives, so a single board's latency is that of one frame.

    Pure logic on times given by the caller (seconds, any monotonic clock).
    """

    def __init__(self, busy_target: float = BUSY_TARGET, max_linger_s: float = MAX_LINGER_S,
                 idle_s: float = 0.0002) -> None:
        if not 0.0 < busy_target <= 1.0:
            raise ValueError(f"busy_target must be in (0, 1], got {busy_target}")
        self.busy_target = float(busy_target)
        self.max_linger_s = float(max_linger_s)
        self.idle_s = float(idle_s)   # a wait shorter than this does not count as idle
        self.not_before = float("-inf")

    def pass_done(self, started: float, waited_s: float, finished: float) -> float:
        """Record a pass that began at ``started`` after waiting ``waited_s`` for frames (not
        counting any linger) and ended at ``finished``; returns the earliest start of the next."""
        busy = max(0.0, finished - started)
        if waited_s > self.idle_s or self.busy_target >= 1.0:
            self.not_before = float("-inf")  # frames had to be waited for: not saturated
        else:
            self.not_before = min(started + busy / self.busy_target, finished + self.max_linger_s)
        return self.not_before

    def linger_s(self, now: float) -> float:
        """How long to wait before the next pass (0: go)."""
        return max(0.0, self.not_before - now)


@dataclass(eq=False)
class _Channel:
    """An open, selectable channel while the ingest thread serves it."""

    idx: int
    bus: can.BusABC
    fd: int
    drainer: Drainer
    done: threading.Event = field(default_factory=threading.Event)
    error: BaseException | None = None


def limit_blas_threads(n: int = 1) -> int:
    """Run every OpenBLAS loaded in this process (numpy's, scipy's) on ``n`` threads.

    The pipeline's matrices are tiny: BLAS threads gain nothing there, but an OpenBLAS worker
    spins for a while after every call it was woken for, which costs the service up to half a
    core at 16 boards. ``OPENBLAS_NUM_THREADS`` set by the user is respected. Returns the number
    of libraries changed (0 where none is loaded or this is not Linux).
    """
    if os.environ.get("OPENBLAS_NUM_THREADS") or not sys.platform.startswith("linux"):
        return 0
    try:
        with open("/proc/self/maps") as fh:
            libs = {ln.split()[-1] for ln in fh if "openblas" in ln.lower() and ln.rstrip().split()[-1].startswith("/")}
    except OSError:
        return 0
    changed = 0
    for path in sorted(libs):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for sym in ("openblas_set_num_threads", "scipy_openblas_set_num_threads", "scipy_openblas_set_num_threads64_",
                    "openblas_set_num_threads64_"):
            fn = getattr(lib, sym, None)
            if fn is not None:
                fn.argtypes = [ctypes.c_int]
                fn.restype = None
                fn(int(n))
                changed += 1
                break
    return changed


@dataclass(frozen=True)
class BoardView:
    """A snapshot of one board session, for :meth:`Service.boards` and :meth:`Service.board`."""

    name: str
    channel: int
    node: int
    online: bool
    ready: bool                  # INFO complete and the estimation pipeline built
    info_pending: bool
    status: Status | None
    status_ns: int
    stream_rate_sps: float | None
    excitation_frequency_hz: float | None

    @classmethod
    def of(cls, sess: BoardSession) -> BoardView:
        return cls(name=sess.name, channel=sess.channel, node=sess.node, online=bool(sess.online),
                   ready=bool(sess.online and sess.pipeline is not None), info_pending=sess.info is None,
                   status=sess.status, status_ns=int(sess.status_ns), stream_rate_sps=sess.stream_rate_sps,
                   excitation_frequency_hz=sess.excitation_frequency_hz)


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
    """

    def __init__(self, cfg: ServiceConfig, *, buses: list[can.BusABC] | None = None, zenoh_session=None,
                 notifier: SystemdNotifier | None = None, pipeline_factory: Callable | None = None,
                 on_states: Callable | None = None) -> None:
        self.cfg = cfg
        self._given_buses = buses
        if buses is not None and len(buses) != len(cfg.can):
            raise ValueError(f"{len(buses)} buses given for {len(cfg.can)} configured channels")
        self._buses: list[can.BusABC | None] = list(buses) if buses is not None else [None] * len(cfg.can)
        self._bus_locks = [threading.Lock() for _ in cfg.can]
        self._zenoh_session = zenoh_session
        self.notifier = notifier or SystemdNotifier()
        if pipeline_factory is None:
            from .pipeline import make_pipeline as pipeline_factory  # noqa: N813 - deferred: heavy imports
        self._pipeline_factory = pipeline_factory
        self._on_states = on_states
        self._lock = threading.RLock()
        self.proc = FrameProcessor(cfg, self._send, self._pipeline_factory, on_online=self._board_online)
        self.sessions = self.proc.sessions
        self.channel_stats = self.proc.channel_stats
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.zio = None
        self.ready = threading.Event()
        self._estimates_total = 0
        self._last_ping_estimates = -1
        self._latency_ns: collections.deque = collections.deque(maxlen=5000)
        self._recorder = None
        self._record_lock = threading.Lock()
        self._echoes = [collections.Counter() for _ in cfg.can]  # frames sent, echo not yet read
        self._started_ns = 0
        self._selector: selectors.BaseSelector | None = None   # made in start()
        self._wake_r = self._wake_w = -1
        self._prev_switch_s: float | None = None
        self._chan_lock = threading.Lock()
        self._pending: list[_Channel] = []       # handed over, not yet registered by the ingest thread
        self._handed: dict[int, _Channel] = {}   # idx -> channel handed over and not finished
        self._serving: dict[int, _Channel] = {}  # idx -> channel the ingest thread serves (its thread only)
        self.pacer = IngestPacer()
        # Controller commands: validated on Zenoh's threads, sent by the queue's own thread.
        self._commands = CommandQueue(self._send_command, cfg.limits.max_command_rate_hz)
        self._commands_open = True
        self._tx_closed = False   # set once every board got its drive-off: nothing may follow it

    # ================================================================ lifecycle
    def start(self) -> None:
        from .zenoh_io import ZenohIO

        import zenoh

        # No compile on the critical path: estimates come from the Python reference code until the
        # kernels (the observer's, the surface model's) are compiled or loaded in the background;
        # then every board switches to them. A cold compile takes ~12 s idle, a minute on a busy
        # host; a read-only file system may leave no place to cache them at all (see _jit).
        kernels.start_background(kalman=self.cfg.estimation.force_estimator == "kalman")
        self._started_ns = time.time_ns()
        ru = resource.getrusage(resource.RUSAGE_SELF)
        self._cpu_mark = (ru.ru_utime + ru.ru_stime, time.monotonic())
        owns = self._zenoh_session is None
        session = self._zenoh_session or zenoh.open(warn_if_exposed(self.cfg.zenoh.to_zenoh()))
        self.zio = ZenohIO(session, self.cfg.prefix, self.cfg.name, self._command, self._info, owns_session=owns,
                           on_coalesced=self._commands_coalesced)
        if self.cfg.record:
            self._recorder = can.Logger(self.cfg.record)
        limit_blas_threads(1)
        if sys.getswitchinterval() > SWITCH_INTERVAL_S:
            self._prev_switch_s = sys.getswitchinterval()
            sys.setswitchinterval(SWITCH_INTERVAL_S)
        self._selector = selectors.DefaultSelector()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        t = threading.Thread(target=self._ingest, name="can-ingest", daemon=True)
        t.start()
        self._threads.append(t)
        for idx in range(len(self.cfg.can)):
            t = threading.Thread(target=self._channel, args=(idx,), name=f"can-channel-{idx}", daemon=True)
            t.start()
            self._threads.append(t)
        t = threading.Thread(target=self._housekeeping, name="housekeeping", daemon=True)
        t.start()
        self._threads.append(t)
        log.info("solenoid-service %s started: %d CAN channel(s) [%s], prefix %r", __version__, len(self.cfg.can),
                 ", ".join(c.label for c in self.cfg.can), self.cfg.prefix)

    def stop(self, timeout_s: float = 0.8) -> None:
        """Stop taking commands, drive every board to zero, withdraw liveliness, close. Idempotent.

        The order is the point: first the command keys go (and a callback already running is
        refused), then the drive-off goes out under the command sender's lock, and from then on
        the service sends nothing, so drive-off is the last frame every board receives.
        """
        if self._stop.is_set():
            return
        self.notifier.stopping()
        self._commands_open = False
        if self.zio is not None:
            self.zio.close_commands()

        def drive_off_last() -> None:
            with self._lock:
                for s in self.sessions.values():
                    s.drive_off()
                self._tx_closed = True

        self._commands.close(drive_off_last)
        self._stop.set()
        self._wake()
        with self._chan_lock:
            for ch in self._handed.values():
                ch.done.set()
        deadline = time.monotonic() + timeout_s
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
        if not any(t.is_alive() for t in self._threads):  # else leave them: never write to a reused fd
            for fd in (self._wake_r, self._wake_w):
                if fd >= 0:
                    os.close(fd)
            self._wake_r = self._wake_w = -1
        if self._prev_switch_s is not None and sys.getswitchinterval() == SWITCH_INTERVAL_S:
            sys.setswitchinterval(self._prev_switch_s)
        if self.zio is not None:
            self.zio.close()
        if self._given_buses is None:
            for b in self._buses:
                if b is not None:
                    try:
                        b.shutdown()
                    except Exception:  # shutting down: nothing more to report to
                        pass
        if self._recorder is not None:
            with self._record_lock:
                self._recorder.stop()
        self.notifier.close()
        log.info("solenoid-service stopped")

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()

    # ================================================================ CAN in
    def _open(self, idx: int) -> can.BusABC | None:
        try:
            bus = open_bus(self.cfg.can[idx])
        except BusError as err:
            st = self.channel_stats[idx]
            st.errors += 1
            st.last_error = str(err)
            log.error("%s; retrying", err)
            return None
        log.info("CAN channel %s open", self.cfg.can[idx].label)
        return bus

    def _channel(self, idx: int) -> None:
        """Open channel ``idx``, have it read, and re-open it with back-off when it fails."""
        backoff = 0.2
        st = self.channel_stats[idx]
        label = self.cfg.can[idx].label
        while not self._stop.is_set():
            bus = self._buses[idx]
            if bus is None:
                bus = self._open(idx)
                if bus is None:
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2, 5.0)
                    continue
                with self._bus_locks[idx]:
                    self._buses[idx] = bus
                st.reopen += 1
                backoff = 0.2
            fd = selectable_fd(bus)
            err = self._poll_bus(idx, bus) if fd is None else self._serve(idx, bus, fd)
            if err is None:
                break  # stopping
            st.errors += 1
            st.last_error = str(err)
            log.error("CAN channel %s failed: %s; re-opening", label, err)
            if self._given_buses is None:
                with self._bus_locks[idx]:
                    try:
                        bus.shutdown()
                    except Exception:  # the bus is already broken
                        pass
                    self._buses[idx] = None
            self._stop.wait(backoff)
            backoff = min(backoff * 2, 5.0)

    def _serve(self, idx: int, bus: can.BusABC, fd: int) -> BaseException | None:
        """Hand a selectable bus to the ingest thread until it fails (its error) or we stop (None).

        The ingest thread owns the channel's drainer from here on and closes it when it drops the
        channel; this thread only waits (without waking up periodically: no GIL traffic).
        """
        ch = _Channel(idx, bus, fd, make_drainer(bus))
        with self._chan_lock:
            self._handed[idx] = ch
            self._pending.append(ch)
            stopping = self._stop.is_set()
        if stopping:  # stop() may have looked at _handed before we got here
            ch.done.set()
        self._wake()
        ch.done.wait()
        with self._chan_lock:
            self._handed.pop(idx, None)
        if stopping or self._stop.is_set():
            return None
        return ch.error

    def _poll_bus(self, idx: int, bus: can.BusABC) -> BaseException | None:
        """Read a bus that cannot be selected, in this thread: wait for one frame, take what else is queued."""
        drainer = make_drainer(bus)
        while not self._stop.is_set():
            try:
                msg = bus.recv(POLL_S)
                if msg is None:
                    continue
                batch = [msg]
                batch.extend(drainer.drain(MAX_BATCH - 1))  # never waits: latency stays that of one frame
            except (can.CanError, OSError, ValueError) as err:
                return err
            self._handle(idx, batch, time.time_ns())
        return None

    def _wake(self) -> None:
        if self._wake_w < 0:
            return
        try:
            os.write(self._wake_w, b"x")
        except OSError:  # pipe full: a wake-up is pending anyway
            pass

    def _apply_pending(self) -> None:
        with self._chan_lock:
            pending, self._pending = self._pending, []
        for ch in pending:
            if ch.done.is_set():  # stopped before it was served
                ch.drainer.close()
                continue
            try:
                self._selector.register(ch.fd, selectors.EVENT_READ, ch)
            except (KeyError, ValueError, OSError) as err:
                self._drop(ch, err)
                continue
            self._serving[ch.idx] = ch

    def _drop(self, ch: _Channel, err: BaseException | None = None) -> None:
        """Stop serving ``ch`` (ingest thread only); its channel thread takes over with ``err``."""
        if self._serving.get(ch.idx) is ch:
            try:
                self._selector.unregister(ch.fd)
            except (KeyError, ValueError, OSError):
                pass
            del self._serving[ch.idx]
        ch.drainer.close()
        ch.error = err
        ch.done.set()

    def _ingest(self) -> None:
        """Every selectable channel: wait for frames, read all that is queued, process, repeat."""
        self._selector.register(self._wake_r, selectors.EVENT_READ, None)
        pacer, select, now = self.pacer, self._selector.select, time.monotonic
        try:
            while not self._stop.is_set():
                try:
                    linger = pacer.linger_s(now())
                    if linger > 0.0:
                        time.sleep(linger)  # saturated: let the batches grow (see IngestPacer)
                    t_wait = now()
                    try:
                        events = select(POLL_S)
                    except (OSError, ValueError) as err:  # a descriptor went bad under us: drop that channel
                        self._drop_bad_descriptors(err)
                        continue
                    started = now()
                    batches = []
                    for key, _ in events:
                        ch = key.data
                        if ch is None:
                            try:
                                while os.read(self._wake_r, 4096):
                                    pass
                            except BlockingIOError:
                                pass
                            self._apply_pending()
                            continue
                        if self._serving.get(ch.idx) is not ch:  # dropped earlier in this pass
                            continue
                        try:
                            batch = ch.drainer.drain(MAX_BATCH)
                        except Exception as err:  # noqa: BLE001 - the channel is re-opened, never the thread lost
                            self._drop(ch, err)
                            continue
                        if batch:
                            batches.append((ch.idx, batch))
                    if batches:
                        arrival = time.time_ns()
                        for idx, batch in batches:
                            self._handle(idx, batch, arrival)
                        pacer.pass_done(started, started - t_wait, now())
                except Exception:  # resilient: a bug here must not stop ingest for every channel
                    log.exception("internal error in the ingest loop")
                    time.sleep(POLL_S)
        finally:
            for ch in list(self._serving.values()):
                self._drop(ch)
            with self._chan_lock:
                pending, self._pending = self._pending, []
            for ch in pending:
                ch.drainer.close()
                ch.done.set()
            self._selector.close()

    def _drop_bad_descriptors(self, err: BaseException) -> None:
        for ch in list(self._serving.values()):
            try:
                os.fstat(ch.fd)
            except OSError:
                self._drop(ch, err)

    def _handle(self, idx: int, batch: list[can.Message], arrival_ns: int) -> None:
        try:
            self._process(idx, batch, arrival_ns)
        except Exception:  # resilient in the loop: a bug in one batch must not stop ingest
            log.exception("internal error while processing a batch on %s", self.cfg.can[idx].label)

    def _process(self, idx: int, batch: list[can.Message], arrival_ns: int) -> None:
        if self._recorder is not None:
            self._record_received(idx, batch)
        with self._lock:
            published = self.proc.process(idx, batch, arrival_ns)
        for sess, states in published:
            put = self.zio.board(sess.name).publish_state
            for s in states:
                put(encode_state(s))
            now = time.time_ns()
            self._latency_ns.append(now - states[-1].t_ns)
            self._estimates_total += len(states)
            if self._on_states is not None:
                self._on_states(sess, states)
        if published and not self.ready.is_set():
            self.ready.set()
            self.notifier.ready(self._status_text())
            log.info("first estimates published; ready")

    def _record_received(self, idx: int, batch: list[can.Message]) -> None:
        """Write a received batch to the recording, less the echoes of frames we sent ourselves.

        Every frame the host sends is recorded once, when sent (direction Tx); on a bus that hands
        our sends back (``udp_multicast``, ``receive_own_messages``) the echo is recognised by its
        identifier and data and skipped, so the file holds what any other logger on the bus sees.
        A foreign frame identical to one of ours still in flight is taken for the echo and ours
        for the foreign one: the recording's frames stay the same, only which copy is dropped moves.
        """
        rec = self._recorder
        with self._record_lock:  # _send records from other threads
            pending = self._echoes[idx]
            for m in batch:
                if pending:
                    key = (m.arbitration_id, bytes(m.data))
                    if key in pending:
                        self._forget_echo(idx, key)
                        continue
                m.channel = idx  # so a multi-channel recording replays onto the right channel
                rec.on_message_received(m)
            if len(pending) > MAX_PENDING_ECHOES:  # echoes lost (never on loopback): do not grow
                pending.clear()

    def _board_online(self, sess: BoardSession) -> None:
        if sess.info is None:
            return
        sess.online = True
        self.zio.board(sess.name).set_online(True)
        log.info("board %s online", sess.name)

    # ================================================================ CAN out
    def _send(self, idx: int, node: int, msg) -> bool:
        bus = self._buses[idx]
        if bus is None or self._tx_closed:
            return False
        arb, data = encode(msg, node)
        frame = make_message(arb, data)
        echo = None
        if self._recorder is not None:
            frame.timestamp = time.time()
            frame.channel = idx
            frame.is_rx = False
            if echoes_own_sends(bus):
                # The bus will hand this frame back to our own reads: note it before sending (the
                # ingest thread may read the echo before send() returns), so that it is skipped there.
                echo = (arb, bytes(data))
                with self._record_lock:
                    self._echoes[idx][echo] += 1
        try:
            with self._bus_locks[idx]:
                bus.send(frame, timeout=0.05)
        except (can.CanError, OSError) as err:
            if echo is not None:
                with self._record_lock:
                    self._forget_echo(idx, echo)
            self.channel_stats[idx].errors += 1
            log.warning("CAN channel %s: send failed: %s", self.cfg.can[idx].label, err)
            return False
        if self._recorder is not None:
            with self._record_lock:
                self._recorder.on_message_received(frame)
        return True

    def _forget_echo(self, idx: int, key: tuple[int, bytes]) -> None:
        """One expected echo of ``key`` on channel ``idx`` less (the caller holds the record lock)."""
        pending = self._echoes[idx]
        n = pending.get(key, 0)
        if n > 1:
            pending[key] = n - 1
        elif n == 1:
            del pending[key]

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
            sess = self._find(name)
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
                raise BoardNotFound(f"no board {name} online within {timeout_s:.0f} s (boards seen: {seen})"
                                    + (f"; CAN: {errs}" if errs else ""))
            self._stop.wait(poll_s)

    def bus_errors(self) -> list[str]:
        """The last error of each CAN channel that has one."""
        return [st.last_error for st in self.channel_stats if st.last_error]

    def command(self, board: str, verb: str, payload: dict | bytes | None = None) -> dict:
        """Send one command exactly as a controller's ``cmd/<verb>`` query would: the same parsing,
        limits, board-rule checks and queue. Returns the reply body; raises
        :class:`~..errors.CommandRejected` (with the reply's ``reason``) when refused."""
        raw = payload if isinstance(payload, (bytes, type(None))) else json.dumps(payload).encode()
        ok, body = self._command(board, verb, raw)
        if not ok:
            raise CommandRejected(f"command {verb} for {board} refused: {body.get('error')}",
                                  reason=str(body.get("reason", "rejected")))
        return body

    def keep_alive(self, board: str) -> None:
        """Count as a live controller of ``board`` (the service then keeps its watchdog fed), as any
        accepted command does."""
        with self._lock:
            sess = self._find(board)
            if sess is not None:
                sess.controller_ns = time.time_ns()

    def info(self, board: str) -> dict | None:
        """The board's info record, as published on ``solenoid/<board>/info``."""
        return self._info(board)

    # ================================================================ Zenoh in
    def _find(self, name: str) -> BoardSession | None:
        for s in self.sessions.values():
            if s.name == name and s.info is not None:
                return s
        return None

    def _command(self, board: str, verb: str, payload: bytes | None) -> tuple[bool, dict]:
        """Validate one controller command and queue it; the reply (ok, body) for the caller.

        Runs on Zenoh's threads and never raises: every input, however broken, gets a reply.
        Never waits for the bus: the command queue's sender puts commands there.
        """
        try:
            return self._command_checked(board, verb, payload)
        except Exception as err:  # the boundary: a bug here must cost one command, not the reply
            log.exception("internal error handling command %s for board %r", verb[:40], board[:40])
            return False, {"ok": False, "board": board, "command": verb, "reason": "internal",
                           "error": f"internal error: {type(err).__name__}"}

    def _command_checked(self, board: str, verb: str, payload: bytes | None) -> tuple[bool, dict]:
        def refused(reason: str, error: str) -> tuple[bool, dict]:
            return False, {"ok": False, "board": board, "command": verb, "reason": reason, "error": error}

        if not self._commands_open:
            return refused("stopping", "the service is stopping; commands are no longer accepted")
        bad: tuple[str, str] | None = None   # not the exception itself: its traceback would pin frames
        try:
            obj = parse_payload(payload, self.cfg.limits.max_command_bytes)
        except CommandRejected as err:
            obj, bad = None, (err.reason, str(err))
        with self._lock:  # held for a dictionary lookup and pure checks only: ingest takes it too
            sess = self._find(board)
            if sess is None:
                return refused("unknown_board", f"unknown board {board!r}")
            if sess.conflict_active(time.time_ns()):
                # Two boards would obey it: refuse until the conflict is gone (health says why).
                sess.counters.commands_rejected += 1
                return refused("node_conflict", f"node id conflict on node {sess.node}: command refused")
            key = (sess.channel, sess.node)
            self._commands.attach(key, sess.command_stats)
            if bad is not None:
                sess.counters.commands_rejected += 1
                self._commands.refused(key, bad[0])
                return refused(*bad)
            try:
                streaming, rate = sess.expected_stream()
                scaling = sess.info.scaling
                ctx = CommandContext(stream_rate_sps=rate, excitation_frequency_hz=sess.expected_excitation_hz(),
                                     force_to_current=getattr(sess.pipeline, "force_to_current", None),
                                     adc_rate_sps=int(sess.info.identity.adc_rate_sps) or None,
                                     voltage_limit_v=float(scaling.voltage_limit_v),
                                     current_limit_a=float(scaling.current_limit_a),
                                     board_state=None if sess.status is None else int(sess.status.state),
                                     streaming=streaming)
                msgs = build_commands(verb, obj, self.cfg.limits, ctx)
            except CommandRejected as err:
                sess.counters.commands_rejected += 1
                self._commands.refused(key, err.reason)
                return refused(err.reason, str(err))
            kind = DRIVE if all(isinstance(m, SetDrive) for m in msgs) else CONFIG
            why = self._commands.submit(key, kind, msgs)
            if why is not None:
                sess.counters.commands_rejected += 1
                return refused(why, "the service is stopping" if why == "stopping" else
                               "too many configuration commands are waiting for the bus; retry later")
            now_ns = time.time_ns()
            sess.controller_ns = now_ns
            sess.note_accepted(msgs, now_ns)
        return True, {"ok": True, "board": board, "command": verb, "sent": [type(m).__name__ for m in msgs]}

    def _commands_coalesced(self, board: str, n: int) -> None:
        """``n`` drive puts for ``board`` were superseded before they were parsed."""
        with self._lock:
            sess = self._find(board)
            key = None if sess is None else (sess.channel, sess.node)
        if key is not None:
            self._commands.coalesced(key, n)

    def _send_command(self, key: tuple[int, int], msgs: list) -> None:
        """The command queue's sender: one accepted command onto the board's bus."""
        sess = self.proc.sessions.get(key)
        if sess is not None:
            sess.send_commands(msgs)

    def _info(self, board: str) -> dict | None:
        with self._lock:
            sess = self._find(board)
            if sess is None:
                return None
            pipe = sess.pipeline
            return {
                "board": sess.name, "channel": self.cfg.can[sess.channel].label, "node": sess.node,
                "info": sess.info.to_dict(),
                # usable or not, with the reason (CAL_UNUSABLE); the build error if there is no pipeline
                "calibration": pipe.calibration_dict() if pipe is not None else sess.calibration_status(),
                "config": {"estimation": self.cfg.estimation.__dict__, "limits": self.cfg.limits.__dict__,
                           "stream": self.cfg.stream.__dict__, "keepalive": self.cfg.keepalive.__dict__,
                           "prefix": self.cfg.prefix},
                "health": sess.health(),
            }

    # ================================================================ housekeeping
    def _housekeeping(self) -> None:
        next_health = time.monotonic() + HEALTH_PERIOD_S
        next_keepalive = time.monotonic()
        ping_s = self.notifier.watchdog_interval_s()
        next_ping = time.monotonic() + (ping_s or 0)
        last_health_est = 0
        last_health_t = time.monotonic()
        while not self._stop.wait(HOUSEKEEPING_S):
            now = time.monotonic()
            now_ns = time.time_ns()
            try:
                with self._lock:
                    self.proc.expire(now_ns)
                    for sess in list(self.sessions.values()):
                        if sess.info is None or sess.needs_info:
                            sess.request_info(now_ns)
                        if sess.online and sess.stale(now_ns):
                            sess.online = False
                            self.zio.board(sess.name).set_online(False)
                            log.warning("board %s silent for %.1f s; offline", sess.name,
                                        (now_ns - sess.last_frame_ns) / 1e9)
                    if now >= next_keepalive:
                        # Keep-alives keep the DC drive on; sensing needs none. In mode "controller"
                        # a board nobody commands is let go: its watchdog forces the drive to zero
                        # and the stream and VALID estimates carry on (PROTOCOL.md 4.6).
                        next_keepalive = now + self.cfg.keepalive.period_s
                        ka_ns = time.time_ns()  # after taking the lock: the decision is made now
                        for sess in self.sessions.values():
                            if sess.info is None or sess.stale(ka_ns):
                                sess.keepalive_active = False
                                continue
                            active = ka_ns - sess.controller_ns < self.cfg.keepalive.controller_timeout_s * 1e9
                            sess.keepalive_active = self.cfg.keepalive.mode == "always" or active
                            if sess.keepalive_active:
                                sess.keepalive()
                if ping_s and now >= next_ping:
                    next_ping = now + ping_s
                    # Only while the pipeline moves data: a stalled stream lets systemd restart us.
                    if self._estimates_total != self._last_ping_estimates and self.ready.is_set():
                        self._last_ping_estimates = self._estimates_total
                        self.notifier.watchdog()
                if now >= next_health:
                    dt = now - last_health_t
                    rate = (self._estimates_total - last_health_est) / dt if dt > 0 else 0.0
                    last_health_est, last_health_t = self._estimates_total, now
                    next_health = now + HEALTH_PERIOD_S
                    self._publish_health(rate)
            except Exception:  # housekeeping must keep running
                log.exception("internal error in housekeeping")

    def _publish_health(self, rate: float) -> None:
        lat = sorted(self._latency_ns)

        def pct(p: float) -> float | None:
            return None if not lat else lat[min(len(lat) - 1, int(p / 100 * len(lat)))] / 1e6

        ru = resource.getrusage(resource.RUSAGE_SELF)
        cpu_s = ru.ru_utime + ru.ru_stime
        now_s = time.monotonic()
        prev_cpu, prev_wall = self._cpu_mark
        self._cpu_mark = (cpu_s, now_s)
        cpu_fraction = (cpu_s - prev_cpu) / max(1e-9, now_s - prev_wall)  # over the last period
        with self._lock:
            boards = [s.health() for s in self.sessions.values()]
            for s, h in zip(self.sessions.values(), boards):
                if s.info is not None:
                    self.zio.board(s.name).publish_health(h)
        svc = {"service": self.cfg.name, "version": __version__, "pid": os.getpid(),
               "estimate_rate_hz": rate, "latency_ms": {"p50": pct(50), "p99": pct(99), "max": pct(100)},
               "cpu_fraction": cpu_fraction, "max_rss_kib": ru.ru_maxrss,
               "channels": [dict(label=c.label, **st.__dict__) for c, st in zip(self.cfg.can, self.channel_stats)],
               "sessions": {"pending": self.proc.pending_sessions(),
                            "expired": sum(st.expired_sessions for st in self.channel_stats),
                            "unclaimed_frames": sum(st.unclaimed_frames for st in self.channel_stats)},
               "kernels": kernels.kernel_state(),
               "boards": boards}
        self.zio.publish_service_health(svc)
        self.notifier.status(self._status_text(rate))

    def _status_text(self, rate: float | None = None) -> str:
        with self._lock:
            online = [s.name for s in self.sessions.values() if s.online]
        r = f", {rate:.0f} estimates/s" if rate is not None else ""
        return f"{len(online)} board(s) online: {', '.join(online) or '-'}{r}"
