"""The calibration procedure: drive one board through a sweep and collect what the fits need.

:class:`Calibrator` does steps 1-3 of the paper's Sect. 5 calibration with the board's own carrier
measurement (the fits, steps 4-5, are :mod:`.analysis`):

1. It runs the service in this process (:class:`~...runtime.service.Service` with the
   configuration's CAN channels, opened exactly as the daemon opens them, so a real ``can0``
   works as well as the simulator), and waits for the board to come online with its INFO record.
2. It sets the excitation, then steps the DC drive (current or voltage mode) from zero up to a
   maximum and back down, ramping between levels so that the lightly damped mover does not
   overshoot into pull-in. The service keeps the board's watchdog fed as for any controller.
3. At every level it waits the settle time of board time, then averages over the same host-time
   window (``t_ns``, CLOCK_REALTIME) the service's *raw* per-cycle inductance and DC current (only
   windows without invalidating flags; the position the service publishes is not used, because
   the position model is what is being fitted) and the reference sensor's position. A level
   interrupted by the board falling silent or by its watchdog (a stalled host) is measured again.

The tool is a client of the service like any controller: it uses only the service's public API
(:meth:`~...runtime.service.Service.boards`, ``board``, ``command``, ``keep_alive``, ``info``,
``bus_errors``), so its commands pass the same parsing, limits, board-rule checks and queue as a
controller's ``cmd/<verb>`` query, and it never holds a board session the ingest thread changes
(tests/service_calibrate/test_calibrate_api.py checks that).

Positioner mode: a DC sweep only visits the DC equilibria (about 1.5-3.0 mm of the DS-05A's 5 mm),
where position and current change together, so saturation cannot be told from position. With a
stage moving the mover slowly back and forth over the stroke, :meth:`Calibrator.positioner` holds
each current for the dwell time and keeps every per-cycle estimate and reference sample
(:func:`~.analysis.fit_positioner` pairs them).

Reference sensor: any node publishing TRUTH v1 payloads (:mod:`solenoid_protocol.payloads`,
PROTOCOL.md) on the reference key works, e.g. a laser-sensor node: only the header (``t0_ns``
of the first sample in host CLOCK_REALTIME ns, ``dt_ns``) and the ``position_m`` array are read;
the other six arrays may be NaN. With the simulator, its ground-truth channel stands in for the
laser sensor. A reference on another host needs its clock synchronised with this one (PTP,
NTP): samples are matched to estimates by host time; the levels are static, so a few ms of
offset do not matter.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from solenoid_protocol import BoardInfo, BoardState, FaultCode, InfoCalibration, InfoIdentity, InfoScaling, fault_names
from solenoid_protocol.payloads import StateFlags, board_name, truth_key

from ...config import ServiceConfig
from ...errors import CommandRejected, ConfigError, ServiceError
from .analysis import CalPoint, PositionerLevel, SweepPlan, first_drive

if TYPE_CHECKING:
    from ...runtime.service import BoardView, Service

log = logging.getLogger("solenoid_service.tools.calibrate")

#: Flags that make an estimate's raw inductance or current unusable. OUT_OF_RANGE is *not*
#: among them: it says the old position model does not cover this inductance, which is exactly
#: what a calibration may find.
BAD_FLAGS = (
    StateFlags.ADC_SATURATED
    | StateFlags.AFTER_GAP
    | StateFlags.STALE
    | StateFlags.IDC_TOO_SMALL
    | StateFlags.BOARD_FAULT
    | StateFlags.WARMUP
)
#: Setpoint update interval while ramping between levels (s of board time).
RAMP_UPDATE_S = 0.02
#: How long after a command a board's STATUS may still show the state before it (ns): the
#: heartbeat period (0.1 s) plus transport (the service's command queue included).
STATUS_GRACE_NS = 250_000_000
#: How often the waits look at the board's state and renew the keep-alive mark that keeps
#: the service sending keep-alives (s); well inside the keep-alive timeout (0.5 s).
CHECK_PERIOD_S = 0.05


class UsageError(ConfigError):
    """A command-line argument is invalid (exit status 2)."""


class CalibrateError(ServiceError, RuntimeError):
    """The calibration procedure could not be completed (exit status 1)."""


class DriveInterrupted(CalibrateError):
    """The level could not be measured as commanded (the board went silent, or its watchdog cut
    the drive because keep-alives stalled); the level can be measured again."""


class BoardOffline(DriveInterrupted):
    """The board stopped sending for longer than ``estimation.stale_after_s``."""


# ============================================================================ I/O: estimates and reference
class EstimateCollector:
    """Takes the service's estimates (``on_states``) for one board and keeps them for averaging."""

    def __init__(self, cond: threading.Condition, maxlen: int = 400_000) -> None:
        self._cond = cond
        self._target: str | None = None
        self._buf: collections.deque = collections.deque(maxlen=maxlen)
        self.newest_ns: int | None = None
        self.count = 0

    def select(self, board: str) -> None:
        """Keep the estimates of board ``board`` (by name) from now on, and only those."""
        with self._cond:
            self._target = board
            self._buf.clear()
            self.newest_ns = None

    def on_states(self, session, states) -> None:
        # Called on the service's CAN reader thread, outside the service lock; the session is
        # only asked its name, as the service's own publisher does.
        if not states or session.name != self._target:
            return
        with self._cond:
            for s in states:
                self._buf.append((s.t_ns, s.inductance_h, s.current_dc_a, s.voltage_dc_v, s.flags))
            self.count += len(states)
            self.newest_ns = states[-1].t_ns
            self._cond.notify_all()

    def _good(self, t0_ns: int, t1_ns: int) -> tuple[np.ndarray, np.ndarray, bool]:
        """``(t_ns, [[L, I, V], ...])`` of the good estimates with ``t0_ns <= t_ns < t1_ns``, and whether any
        estimate in that window carried BOARD_FAULT (the drive may have been cut meanwhile)."""
        with self._cond:
            rows = [r for r in self._buf if t0_ns <= r[0] < t1_ns]
        if not rows:
            return np.zeros(0, np.int64), np.zeros((0, 3)), False
        t = np.array([r[0] for r in rows], dtype=np.int64)
        arr = np.array([r[1:4] for r in rows], dtype=np.float64)
        flags = np.array([r[4] for r in rows], dtype=np.int64)
        good = ((flags & int(BAD_FLAGS)) == 0) & np.isfinite(arr[:, 0]) & np.isfinite(arr[:, 1])
        fault = bool(np.any(flags & int(StateFlags.BOARD_FAULT)))
        return t[good], arr[good], fault

    def window(self, t0_ns: int, t1_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """``(L, I, V)`` of the good estimates in ``[t0_ns, t1_ns)``, and the BOARD_FAULT flag."""
        _, arr, fault = self._good(t0_ns, t1_ns)
        return arr[:, 0], arr[:, 1], arr[:, 2], fault

    def count_flagged(self, t0_ns: int, t1_ns: int, flag: int) -> int:
        """How many estimates in ``[t0_ns, t1_ns)`` carried ``flag`` (they are not in :meth:`series`)."""
        with self._cond:
            return sum(1 for r in self._buf if t0_ns <= r[0] < t1_ns and r[4] & int(flag))

    def series(self, t0_ns: int, t1_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """``(t_ns, L, I)`` of the good estimates in ``[t0_ns, t1_ns)``, and the BOARD_FAULT flag."""
        t, arr, fault = self._good(t0_ns, t1_ns)
        return t, arr[:, 0], arr[:, 1], fault


class ReferenceSubscriber:
    """The reference position sensor: TRUTH v1 payloads on one Zenoh key, kept for averaging."""

    def __init__(self, session, key: str, cond: threading.Condition, keep_s: float = 120.0) -> None:
        from solenoid_protocol.payloads import decode_truth  # noqa: F401 - fail early if missing

        self.key = key
        self._cond = cond
        self._keep_ns = int(keep_s * 1e9)
        self._blocks: collections.deque = collections.deque()
        self.newest_ns: int | None = None
        self.samples = 0
        self.decode_errors = 0
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        from solenoid_protocol.errors import DecodeError
        from solenoid_protocol.payloads import decode_truth

        try:
            blk = decode_truth(sample.payload.to_bytes())
        except DecodeError:
            self.decode_errors += 1  # resilient: a bad payload costs itself only
            return
        t = blk.t_ns
        pos = np.asarray(blk.data["position_m"], dtype=np.float64)
        if t.size == 0:
            return
        with self._cond:
            self._blocks.append((t, pos))
            while self._blocks and self._blocks[0][0][-1] < t[-1] - self._keep_ns:
                self._blocks.popleft()
            self.samples += t.size
            self.newest_ns = int(t[-1]) if self.newest_ns is None else max(self.newest_ns, int(t[-1]))
            self._cond.notify_all()

    def window(self, t0_ns: int, t1_ns: int) -> np.ndarray:
        """Finite reference positions (m) with ``t0_ns <= t < t1_ns``, in time order."""
        return self.series(t0_ns, t1_ns)[1]

    def series(self, t0_ns: int, t1_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """``(t_ns, position_m)`` of the finite reference samples with ``t0_ns <= t < t1_ns``, in time order."""
        with self._cond:
            blocks = [(t, p, (t >= t0_ns) & (t < t1_ns)) for t, p in self._blocks if t[-1] >= t0_ns and t[0] < t1_ns]
        if not blocks:
            return np.zeros(0, np.int64), np.zeros(0)
        t = np.concatenate([a[m] for a, _, m in blocks]).astype(np.int64)
        x = np.concatenate([b[m] for _, b, m in blocks])
        order = np.argsort(t, kind="stable")
        t, x = t[order], x[order]
        ok = np.isfinite(x)
        return t[ok], x[ok]

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:  # session already closing: nothing left to undeclare
            pass


# ============================================================================ the procedure
@dataclass
class Options:
    """Validated command-line options (SI)."""

    board: str | None
    reference_key: str | None
    reference_connect: str
    mode: str
    maximum: float | None
    steps: int
    settle_s: float
    average_s: float
    ramp_s: float
    out: Path | None
    plot: Path | None
    table: bool
    online_timeout_s: float
    coil_temperature_c: float | None
    stop_tol_m: float = 20e-6
    positioner: bool = False
    dwell_s: float = 10.0
    force_law: Path | None = None
    position_model: Path | None = None
    self_cal: bool = False
    self_record: Path | None = None  # --self-record: the raw contacts and flights (.npz)


class Progress(Protocol):
    """Where the procedure reports its progress (the command line's :class:`~.cli.Display`)."""

    def info(self, text: str) -> None: ...

    def sweep_begin(self, n_steps: int) -> None: ...

    def step_begin(self, k: int, n: int, text: str) -> None: ...

    def step_progress(self, fraction: float) -> None: ...

    def step_end(self, text: str) -> None: ...


def board_info_of(record: dict) -> BoardInfo:
    """The :class:`~solenoid_protocol.BoardInfo` in a board's info record (:meth:`Service.info`,
    ``solenoid/<board>/info``): the record carries it as ``BoardInfo.to_dict()``."""
    rec = record["info"]
    return BoardInfo(
        InfoIdentity(**rec["identity"]), InfoScaling(**rec["scaling"]), InfoCalibration(**rec["calibration"])
    )


class Calibrator:
    """Runs the sweep against one board through an in-process :class:`~...runtime.service.Service`.

    Only the service's public API is used: the board is known by its name (:attr:`board`), its
    state by snapshots (:class:`~...runtime.service.BoardView`), its INFO by its info record.
    """

    def __init__(self, cfg: ServiceConfig, opts: Options, display: Progress) -> None:
        self.cfg = cfg
        self.opts = opts
        self.ui = display
        self._cond = threading.Condition()
        self.collector = EstimateCollector(self._cond)
        self.svc: Service | None = None
        self.session = None
        self.board: str | None = None  # the board's name, once found
        self.board_info: BoardInfo | None = None
        self.ref: ReferenceSubscriber | None = None
        self._view: BoardView | None = None  # the last snapshot taken by _check_board
        self._setpoint = 0.0
        self._last_command_ns = 0
        self._last_check = 0.0

    # ---------------------------------------------------------------- lifecycle
    def open(self) -> None:
        import zenoh

        from ...runtime.service import Service

        # --self has no reference sensor to connect to.
        zconf = zenoh_config(self.cfg, "none" if self.opts.self_cal else self.opts.reference_connect)
        try:
            self.session = zenoh.open(zconf)
        except Exception as err:  # zenoh.ZError: endpoint in use or unreachable configuration
            raise CalibrateError(
                f"cannot open the Zenoh session: {err} (is solenoid-service running with the "
                f"same zenoh.listen endpoints? stop it while calibrating)"
            ) from err
        self.svc = Service(self.cfg, zenoh_session=self.session, on_states=self.collector.on_states)
        self.svc.start()

    def close(self) -> None:
        if self.ref is not None:
            self.ref.close()
        if self.svc is not None:
            self.svc.stop()  # drives every board off, as the daemon does on shutdown
        if self.session is not None:
            try:
                self.session.close()
            except Exception:  # already closed by a failing open path
                pass

    # ---------------------------------------------------------------- the board's state
    def view(self) -> BoardView:
        """A fresh snapshot of the board; :class:`BoardOffline` if the service no longer knows it."""
        view = self.svc.board(self.board)
        if view is None:
            raise BoardOffline(f"board {self.board} is no longer known to the service")
        self._view = view
        return view

    @property
    def serial(self) -> int:
        return int(self.board_info.identity.serial_number)

    def carrier_hz(self) -> float:
        """The board's excitation frequency as the service knows it (the configured one until then)."""
        f = self.view().excitation_frequency_hz
        return float(f) if f else float(self.cfg.stream.excitation_frequency_hz)

    # ---------------------------------------------------------------- waiting
    def _wait(
        self, predicate: Callable[[], bool], timeout_s: float, what: str, on_tick: Callable[[], None] | None = None
    ) -> None:
        """Block until ``predicate()`` (checked on every new estimate/reference block)."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._cond:
                if predicate():
                    return
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise CalibrateError(f"timed out after {timeout_s:.1f} s waiting for {what}")
                self._cond.wait(min(remaining, 0.1))
            now = time.monotonic()
            if now - self._last_check >= CHECK_PERIOD_S:  # not on every estimate batch: the lock is shared
                self._last_check = now
                self._check_board()
                if on_tick is not None:
                    on_tick()

    def _check_board(self) -> None:
        """Keep the board's watchdog fed (as a controller would) and stop on faults.

        Also refreshes the snapshot that the waits' predicates read (:attr:`_view`), so that a
        predicate checked on every estimate batch never takes the service's lock.
        """
        if self.board is None:
            return
        self.svc.keep_alive(self.board)
        view = self.svc.board(self.board)
        self._view = view
        if view is None or not view.online:
            raise BoardOffline(f"board {self.board} went offline during the calibration")
        st = view.status
        # A command clears a watchdog timeout (the service's BoardSession.send_commands), but the
        # STATUS saying so arrives up to a heartbeat later: only a status sent after the last
        # command counts.
        fresh = self._last_command_ns > 0 and view.status_ns > self._last_command_ns + STATUS_GRACE_NS
        if fresh and st is not None and st.state == int(BoardState.WATCHDOG_TIMEOUT):
            # The host stalled for longer than the board's watchdog (a loaded machine): the next
            # command clears it, so the level can be measured again.
            raise DriveInterrupted(f"board {self.board}'s watchdog cut the drive (keep-alives late)")
        if fresh and st is not None and st.state == int(BoardState.FAULT):
            raise CalibrateError(
                f"board {self.board} stopped the drive: state {BoardState(st.state).name.lower()}, "
                f"faults {', '.join(fault_names(st.fault_bits)) or 'none'}"
            )

    def wait_board_time(self, t_ns: int, timeout_s: float, what: str, on_tick=None) -> None:
        """Wait until the estimates reach host time ``t_ns`` (board time, as mapped by the service)."""
        self._wait_board_time(t_ns, timeout_s, what, on_tick)

    def wait_online(self) -> None:
        """After a :class:`DriveInterrupted`: wait for the board to stream again."""
        self._wait_online()

    def _wait_board_time(self, t_ns: int, timeout_s: float, what: str, on_tick=None) -> None:
        c = self.collector
        self._wait(lambda: c.newest_ns is not None and c.newest_ns >= t_ns, timeout_s, what, on_tick)

    # ---------------------------------------------------------------- board
    def find_board(self) -> None:
        """Wait for the board (``--board`` or the only one) to be online with INFO."""
        svc, want = self.svc, self.opts.board
        deadline = time.monotonic() + self.opts.online_timeout_s
        first_seen = None
        found: str | None = None
        while found is None:
            views = svc.boards()
            online = [v.name for v in views if v.ready]
            pending = [v for v in views if v.info_pending]
            now = time.monotonic()
            # Asking for a board's INFO and configuring it armed the board's watchdog; until the
            # first command, the service's keep-alives must hold it off, or a slow start (a loaded
            # host) finds the board in watchdog_timeout. Only for boards this run may calibrate.
            for name in online:
                if want is None or name == want:
                    svc.keep_alive(name)
            if want is not None:
                if want in online:
                    found = want
                    break
            elif online:
                first_seen = first_seen or now
                # Other boards on the bus are discovered by their first frame; give those whose
                # INFO is still on its way a moment, so that "the only board" means it.
                if not pending or now - first_seen > 1.0:
                    if len(online) > 1:
                        raise UsageError(
                            f"several boards online ({', '.join(sorted(online))}); choose one with --board"
                        )
                    found = online[0]
                    break
            if now > deadline:
                seen = ", ".join(sorted(v.name for v in views)) or "none"
                errs = "; ".join(svc.bus_errors())
                raise CalibrateError(
                    f"no board {want + ' ' if want else ''}online within "
                    f"{self.opts.online_timeout_s:.0f} s (boards seen: {seen})" + (f"; CAN: {errs}" if errs else "")
                )
            with self._cond:
                self._cond.wait(0.05)
        record = svc.info(found)
        if record is None:  # cannot happen for a board just seen ready, unless it was replaced meanwhile
            raise CalibrateError(f"board {found} has no info record")
        self.board, self.board_info = found, board_info_of(record)
        self.collector.select(found)
        self.view()

    def command(self, verb: str, payload: dict) -> None:
        """Send one command to the board as a controller would (the service validates it against
        its limits and the board's rules, and queues it); :class:`CalibrateError` if refused."""
        try:
            self.svc.command(self.board, verb, payload)
        except CommandRejected as err:
            raise CalibrateError(f"command {verb} {payload} rejected: {err}") from err
        self._last_command_ns = time.time_ns()

    def set_drive(self, value: float) -> None:
        key = "current_a" if self.opts.mode == "current" else "voltage_v"
        self.command(self.opts.mode, {key: float(value)})
        self._setpoint = float(value)

    # ---------------------------------------------------------------- procedure
    def prepare(self, reference: bool = True) -> None:
        """Excitation as configured, streaming on, drive at zero, first good estimates and (unless
        ``reference`` is false: ``--self``) the reference."""
        name = self.board

        # The board's state decides what the first command must do (a board left by its last
        # controller sits in WATCHDOG_TIMEOUT, which the service's first command to it clears),
        # so wait for its heartbeat rather than command blind. The service refuses every command
        # while the last STATUS says booting (PROTOCOL.md 4.5), and the INFO that made the board
        # ready can arrive before the first heartbeat that says the board is up: wait for that.
        def booted() -> bool:
            v = self._view
            return v is not None and v.status is not None and v.status.state != int(BoardState.BOOTING)

        self._wait(booted, 5.0, f"a STATUS heartbeat from board {name} (booted)")
        st = self._view.status
        other = st.fault_bits & ~FaultCode.WATCHDOG_TIMEOUT.bit
        if other:
            raise CalibrateError(
                f"board {name} has active faults ({', '.join(fault_names(other))}); "
                f"clear their cause (and the faults) before calibrating"
            )
        s = self.cfg.stream
        self.command("excitation", {"amplitude_v": s.excitation_amplitude_v, "frequency_hz": s.excitation_frequency_hz})
        self.command("stream", {"action": "start"})
        # Eq. 18 divides by I_dc: at zero drive there is no estimate to wait for, so start at the
        # smallest current it measures (the sweep's zero levels are then dropped, with a warning).
        self.set_drive(first_drive(self.cfg, self.opts.mode, float(self.board_info.calibration.r_nominal_ohm)))
        c = self.collector

        def healthy():
            v = self._view
            return (
                v is not None
                and v.status_ns > self._last_command_ns + STATUS_GRACE_NS
                and v.status is not None
                and v.status.state not in (int(BoardState.FAULT), int(BoardState.WATCHDOG_TIMEOUT))
            )

        self._wait(healthy, 3.0, f"board {name} to accept the drive (STATUS without faults)")

        def good_estimates():
            if c.newest_ns is None:
                return False
            return c.window(c.newest_ns - 50_000_000, c.newest_ns + 1)[0].size > 0

        self._wait(good_estimates, 10.0, f"valid estimates from board {name}")
        if not reference:
            return
        # The simulator names its truth by serial, whatever name the configuration gives the board.
        key = self.opts.reference_key or truth_key(board_name(self.serial))
        self.ref = ReferenceSubscriber(self.session, key, self._cond)
        ref = self.ref
        try:
            self._wait(lambda: ref.newest_ns is not None, 5.0, f"the reference sensor on {key!r}")
        except CalibrateError as err:
            bad = f" ({ref.decode_errors} undecodable payloads: not TRUTH v1?)" if ref.decode_errors else ""
            raise CalibrateError(f"{err}{bad}; check --reference-key and --reference-connect") from None

    def measure(self, k: int, n: int, setpoint: float, direction: str, plan: SweepPlan) -> CalPoint:
        unit = plan.unit
        self.ui.step_begin(
            k + 1, n, f"{direction:<4} {setpoint * (1e3 if unit == 'A' else 1):8.2f} {'mA' if unit == 'A' else 'V'}"
        )
        t_begin = time.time_ns()
        total_ns = int((plan.ramp_s + plan.settle_s + plan.average_s) * 1e9)
        c = self.collector

        def tick():
            if c.newest_ns is not None:
                self.ui.step_progress((c.newest_ns - t_begin) / total_ns)

        # Ramp, paced by board time: a step would ring the lightly damped mover (zeta ~ 0.05)
        # and, near the top of the sweep, its overshoot could pull it in.
        self._ramp_to(setpoint, plan.ramp_s, tick)
        t_a = time.time_ns() + int(plan.settle_s * 1e9)
        t_b = t_a + int(plan.average_s * 1e9)
        budget = plan.settle_s + plan.average_s + 5.0
        self._wait_board_time(t_b, budget, f"estimates at step {k + 1}", tick)
        ref = self.ref
        self._wait(
            lambda: ref.newest_ns is not None and ref.newest_ns >= t_b,
            5.0,
            f"the reference sensor on {ref.key!r} at step {k + 1}",
            tick,
        )
        lh, cur, volt, fault = c.window(t_a, t_b)
        if fault:
            # The reference saw whatever the mover did after the fault; the estimates flagged
            # with it are excluded: the two averages would describe different states.
            raise DriveInterrupted(f"board {self.board} reported a fault during the averaging window")
        pos = ref.window(t_a, t_b)
        expected = plan.average_s * self.carrier_hz()
        if lh.size < max(3, 0.2 * expected) or pos.size == 0:
            log.warning(
                "step %d: only %d good estimates and %d reference samples; point dropped", k + 1, lh.size, pos.size
            )
            nan = float("nan")
            point = CalPoint(
                k, direction, setpoint, nan, nan, nan, nan, nan, nan, int(lh.size), int(pos.size), t_a, t_b
            )
            self.ui.step_end(f"dropped: {lh.size} good estimates, {pos.size} reference samples")
            return point
        point = CalPoint(
            k,
            direction,
            setpoint,
            float(lh.mean()),
            float(lh.std()),
            float(cur.mean()),
            float(volt.mean()),
            float(pos.mean()),
            float(pos.std()),
            int(lh.size),
            int(pos.size),
            t_a,
            t_b,
        )
        self.ui.step_end(
            f"L = {point.inductance_h * 1e3:.5f} mH  I_dc = {point.current_a * 1e3:7.2f} mA  "
            f"V_dc = {point.voltage_v:6.3f} V  x_ref = {point.position_m * 1e3:.4f} mm  "
            f"({point.n_estimates} estimates, {point.n_reference} reference samples)"
        )
        return point

    def _ramp_to(self, setpoint: float, ramp_s: float, tick=None) -> None:
        """Ramp the drive to ``setpoint``, paced by board time (a step would ring the mover)."""
        start = self._setpoint
        n_ramp = max(1, math.ceil(ramp_s / RAMP_UPDATE_S))
        for j in range(1, n_ramp + 1):
            self.set_drive(start + (setpoint - start) * j / n_ramp)
            if j < n_ramp:
                self._wait_board_time(time.time_ns() + int(RAMP_UPDATE_S * 1e9), 5.0, "estimates while ramping", tick)

    def hold_level(
        self, k: int, n: int, setpoint_a: float, settle_s: float, dwell_s: float, ramp_s: float
    ) -> PositionerLevel:
        """Positioner mode: hold ``setpoint_a`` for ``dwell_s`` and keep every estimate and reference sample."""
        self.ui.step_begin(k + 1, n, f"hold {setpoint_a * 1e3:8.2f} mA")
        t_begin = time.time_ns()
        total_ns = int((ramp_s + settle_s + dwell_s) * 1e9)
        c = self.collector

        def tick():
            if c.newest_ns is not None:
                self.ui.step_progress((c.newest_ns - t_begin) / total_ns)

        self._ramp_to(setpoint_a, ramp_s, tick)
        t_a = time.time_ns() + int(settle_s * 1e9)
        t_b = t_a + int(dwell_s * 1e9)
        self._wait_board_time(t_b, settle_s + dwell_s + 5.0, f"estimates at level {k + 1}", tick)
        ref = self.ref
        self._wait(
            lambda: ref.newest_ns is not None and ref.newest_ns >= t_b + 20_000_000,
            5.0,
            f"the reference sensor on {ref.key!r} at level {k + 1}",
            tick,
        )
        t, lh, cur, fault = c.series(t_a, t_b)
        if fault:
            raise DriveInterrupted(f"board {self.board} reported a fault while holding level {k + 1}")
        rt, rx = ref.series(t_a - 20_000_000, t_b + 20_000_000)
        expected = dwell_s * self.carrier_hz()
        if t.size < 0.5 * expected or rt.size < 2:
            raise DriveInterrupted(
                f"level {k + 1}: only {t.size} good estimates of ~{expected:.0f} and {rt.size} reference samples"
            )
        self.ui.step_end(
            f"{t.size} estimates, I_dc = {np.mean(cur) * 1e3:7.2f} mA, x_ref "
            f"{np.min(rx) * 1e3:.3f} .. {np.max(rx) * 1e3:.3f} mm"
        )
        return PositionerLevel(float(setpoint_a), t, lh, cur, rt, rx)

    def positioner(
        self, levels_a: Sequence[float], settle_s: float, dwell_s: float, ramp_s: float, retries: int = 2
    ) -> list[PositionerLevel]:
        n = len(levels_a)
        self.ui.sweep_begin(n)
        out = []
        for k, sp in enumerate(levels_a):
            for attempt in range(retries + 1):
                try:
                    out.append(self.hold_level(k, n, sp, settle_s, dwell_s, ramp_s))
                    break
                except DriveInterrupted as err:
                    if attempt == retries:
                        raise
                    self.ui.info(f"  {err}; holding this level again (retry {attempt + 1}/{retries})")
                    self._wait_online()
        self._ramp_to(0.0, ramp_s)
        return out

    def sweep(self, plan: SweepPlan, retries: int = 2) -> list[CalPoint]:
        """Measure every level; a level interrupted (board silent, watchdog) is measured again."""
        n = len(plan.setpoints)
        self.ui.sweep_begin(n)
        points = []
        for k, (sp, d) in enumerate(zip(plan.setpoints, plan.directions)):
            for attempt in range(retries + 1):
                try:
                    points.append(self.measure(k, n, sp, d, plan))
                    break
                except DriveInterrupted as err:
                    if attempt == retries:
                        raise
                    self.ui.info(f"  {err}; measuring this level again (retry {attempt + 1}/{retries})")
                    self._wait_online()
        self.set_drive(0.0)
        return points

    def _wait_online(self) -> None:
        """After a silence: wait for the stream, and ramp from zero if the watchdog cut the drive."""
        deadline = time.monotonic() + self.opts.online_timeout_s
        while True:
            self.svc.keep_alive(self.board)
            view = self.svc.board(self.board)
            if view is not None and view.online:
                break
            if time.monotonic() > deadline:
                raise CalibrateError(f"board {self.board} did not come back within {self.opts.online_timeout_s:.0f} s")
            with self._cond:
                self._cond.wait(0.05)
        self._view = view
        st = view.status
        if st is not None and st.state in (int(BoardState.WATCHDOG_TIMEOUT), int(BoardState.FAULT)):
            self._setpoint = 0.0  # the board ramped its drive to zero; start the level's ramp there
            self._last_command_ns = 0  # its STATUS says so until the next command clears it


def zenoh_config(cfg: ServiceConfig, reference_connect: str):
    """The service's Zenoh configuration plus the reference sensor's endpoint to connect to."""
    zc = cfg.zenoh.to_zenoh()
    if reference_connect.lower() == "none":
        return zc
    try:
        eps = json.loads(zc.get_json("connect/endpoints"))
    except Exception:  # unset in a user's file: nothing to keep
        eps = []
    if not isinstance(eps, list):
        raise UsageError(
            "zenoh.config_file: connect/endpoints is not a plain list; add the reference sensor's "
            "endpoint there and pass --reference-connect none"
        )
    if reference_connect not in eps:
        eps.append(reference_connect)
    zc.insert_json5("connect/endpoints", json.dumps(eps))
    return zc
