"""Several simulated boards on one ``can.BusABC``, paced to the wall clock or as fast as possible.

:class:`SimRunner` owns the boards (:class:`~solenoid_sim.board.Board`, built from
:class:`BoardConfig`), one receive path and one transmit path. All boards share one sample clock:
board time 0 is one wall-clock instant (``t0_ns``, ``CLOCK_REALTIME``). In real-time mode each tick
produces the ADC samples whose instants have passed and sends every frame as soon as it is final;
between ticks the runner blocks in ``bus.recv(timeout=<time to next tick>)`` so a command is
executed the moment it arrives (no polling delay, no extra thread). ``realtime=False`` runs ticks
back to back (offline generation, deterministic tests), polling the bus between ticks.

A tick ends where a board's SAMPLES frame becomes complete (``align_frames``): a real board
sends a frame the moment its newest sample is final, while a tick grid of its own would hold
each frame back by up to one tick (a phase that depends on when streaming started, and which a
host's clock mapping cannot see). Ticks keep their length, so this costs no CPU; with several
boards whose frames have different phases, the latest frame in the tick goes out at once and
the others wait as before.

Ground truth from the boards is stamped with host time (sample at tick ``t`` is
``t0_ns + t * 5 µs``), grouped into blocks of ~10 ms and handed to a
:class:`~solenoid_sim.truth.TruthSink`. The bus is the caller's: the runner never shuts it down.
"""

from __future__ import annotations

import gc
import heapq
import itertools
import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from solenoid_protocol import codec, payloads
from solenoid_protocol.codec import DriveMode
from solenoid_protocol.payloads import TruthBlock

from .board import Board, BoardSnapshot
from .canbus import FrameSender, install_command_filters
from .stream import SamplesOut, TruthChunk
from .truth import TruthSink

log = logging.getLogger(__name__)

__all__ = ["BoardConfig", "RunnerStats", "SimRunner", "build_board", "default_tick_s"]


@dataclass(frozen=True)
class BoardConfig:
    """One board of a :class:`SimRunner`.

    ``profile``/``scenario`` are names (``"ds05a"``, ``"weight"``) or paths to TOML files, or
    loaded objects; ``scenario=None`` means no external input. ``scenario_overrides`` are
    ``--set key=value`` overrides (``load_scenario(name, **overrides)``). The hardware starts at
    ``x_init_m``, else the scenario's initial gap, else the profile's rest gap. ``scenario_drive``
    applies the scenario's suggested drive and excitation at boot (unless ``initial_drive`` is
    given). ``hardware`` replaces the plant built from the profile (test fakes).
    ``serial_number`` defaults to the board's serial base + ``node_id``. ``temperature_c`` is the
    coil's temperature at power-on (default the profile's ambient; a hot environment is a profile
    with a warmer ambient, :func:`~solenoid_sim.profile.with_temperature_offset`).
    """

    node_id: int
    profile: Any = "ds05a"
    scenario: Any = None
    scenario_overrides: Mapping[str, Any] = field(default_factory=dict)
    nonideal: Any = None
    seed: int = 0
    serial_number: int | None = None
    x_init_m: float | None = None
    stream_rate_sps: int = 20000
    exc_amplitude_v: float = 3.0
    exc_frequency_hz: int = 1000
    watchdog_timeout_ms: int = 500
    autostream: bool = False
    initial_drive: tuple[int, float] | None = None
    boot_id: int | None = None
    scenario_drive: bool = False
    hardware: Any = None
    temperature_c: float | None = None
    #: The boards' flash (:class:`~solenoid_sim.nvram.Nvram`), shared by boards (keyed by serial).
    nvram: Any = None


def build_board(cfg: BoardConfig) -> Board:
    """A :class:`Board` with its hardware and scenario as described by ``cfg``."""
    scenario = cfg.scenario
    if isinstance(scenario, (str, os.PathLike)):
        from .scenarios import load_scenario

        scenario = load_scenario(scenario, **dict(cfg.scenario_overrides))
    elif cfg.scenario_overrides:
        raise ValueError("scenario overrides need a scenario name or path, not a loaded scenario")
    hardware = cfg.hardware
    if hardware is None:
        from .plant import Hardware, Nonidealities
        from .profile import load_profile

        profile = load_profile(cfg.profile) if isinstance(cfg.profile, (str, os.PathLike)) else cfg.profile
        nonideal = cfg.nonideal if cfg.nonideal is not None else Nonidealities()
        x_init = cfg.x_init_m if cfg.x_init_m is not None else getattr(scenario, "x_init_m", None)
        hardware = Hardware(profile, nonideal, seed=cfg.seed, x_init_m=x_init, temperature_c=cfg.temperature_c)
    exc_amplitude_v, exc_frequency_hz, initial_drive = cfg.exc_amplitude_v, cfg.exc_frequency_hz, cfg.initial_drive
    if cfg.scenario_drive and scenario is not None and initial_drive is None:
        d = scenario.drive
        exc_amplitude_v, exc_frequency_hz = float(d.exc_amplitude_v), int(round(d.exc_frequency_hz))
        mode = DriveMode[d.mode.upper()]
        initial_drive = (mode, d.voltage_setpoint_v if mode is DriveMode.VOLTAGE else d.current_setpoint_a)
    return Board(
        cfg.node_id,
        hardware,
        scenario=scenario,
        serial_number=cfg.serial_number,
        stream_rate_sps=cfg.stream_rate_sps,
        exc_amplitude_v=exc_amplitude_v,
        exc_frequency_hz=exc_frequency_hz,
        watchdog_timeout_ms=cfg.watchdog_timeout_ms,
        autostream=cfg.autostream,
        initial_drive=initial_drive,
        boot_id=cfg.boot_id,
        nvram=cfg.nvram,
    )


def default_tick_s(n_boards: int, realtime: bool) -> float:
    """Tick length: 1 ms for a few boards (low latency), 0.5 ms per board for more (each tick has a
    fixed cost per board: decimation, framing, encoding), at most 20 ms; 20 ms in fast mode."""
    if not realtime:
        return 0.02  # latency does not matter: fewer, larger passes
    return min(0.02, max(0.001, 0.0005 * n_boards))


@dataclass
class RunnerStats:
    ticks: int = 0
    frames_sent: int = 0
    frames_dropped: int = 0
    rx_frames: int = 0
    rx_commands: int = 0
    rx_ignored: int = 0
    lag_s: float = 0.0  # wall time minus the instant of the newest sample, after the last tick
    lag_max_s: float = 0.0
    late_ticks: int = 0  # ticks that ended more than lag_warn_s behind the wall clock
    busy_s: float = 0.0  # time spent computing and sending (not waiting)
    wall_s: float = 0.0
    #: Lag after each of the most recent ticks (real-time mode), for percentiles.
    lag_history: deque = field(default_factory=lambda: deque(maxlen=100_000), repr=False)


class SimRunner:
    """Boards on one bus. ``start()``/``stop()`` (background thread) or ``run_for(duration_s)``.

    Parameters
    ----------
    bus : can.BusABC
        The bus (``virtual`` in-process, ``udp_multicast``, ``socketcan``...); not closed here.
    boards : sequence of BoardConfig or Board
    realtime : bool
        Pace the sample clock to the wall clock (else as fast as possible).
    truth : TruthSink, optional
        Receives ground truth blocks (not closed here).
    tick_s : float, optional
        Tick length; default :func:`default_tick_s`.
    lag_warn_s : float
        A tick ending further behind the wall clock than this counts as late (and is logged).
    freeze_gc : bool
        ``gc.freeze()`` when the loop starts: the objects that exist by then (numba, scipy, the
        boards...) are never scanned again, so a full collection no longer stalls a tick for
        ~60 ms. Process-wide, hence off by default; the CLI turns it on in real-time mode.
    align_frames : bool
        In real-time mode, end ticks where a board's frame becomes complete (module docstring).
    """

    def __init__(
        self,
        bus: can.BusABC,
        boards: Sequence[BoardConfig | Board],
        *,
        realtime: bool = True,
        truth: TruthSink | None = None,
        tick_s: float | None = None,
        lag_warn_s: float = 0.02,
        truth_block_s: float = 0.01,
        max_catchup_s: float = 0.05,
        fd: bool = True,
        freeze_gc: bool = False,
        align_frames: bool = True,
    ):
        self.bus = bus
        built = [b if isinstance(b, Board) else build_board(b) for b in boards]
        ids = [b.node_id for b in built]
        if len(set(ids)) != len(ids):
            raise ValueError(f"duplicate node ids in {ids}")
        if not built:
            raise ValueError("no boards")
        self.boards: dict[int, Board] = {b.node_id: b for b in built}
        rates = {b.spec.adc_rate_sps for b in built}
        if len(rates) != 1:
            raise ValueError(f"boards with different ADC rates {rates} cannot share a sample clock")
        self.adc_rate = rates.pop()
        if 1_000_000_000 % self.adc_rate:
            raise ValueError(f"ADC rate {self.adc_rate} S/s has no whole-nanosecond period")
        self._ns_per_tick = 1_000_000_000 // self.adc_rate
        self._ovs = max(b.spec.dac_oversample for b in built)
        self.realtime = realtime
        self.truth = truth
        self.tick_s = tick_s if tick_s is not None else default_tick_s(len(built), realtime)
        self._tick_ticks = max(self._ovs, round(self.tick_s * self.adc_rate) // self._ovs * self._ovs)
        self.lag_warn_s = lag_warn_s
        self.freeze_gc = freeze_gc
        self.align_frames = bool(align_frames)
        self._truth_block_ticks = round(truth_block_s * self.adc_rate)
        self._max_catchup = max(self._tick_ticks, round(max_catchup_s * self.adc_rate))
        self.sender = FrameSender(bus, fd=fd)
        self.stats = RunnerStats()
        self.errors: list[tuple[int, BaseException]] = []
        self._failed: set[int] = set()
        for b in built:
            b.collect_truth = truth is not None
        self.tick = 0
        self.t0_ns: int | None = None  # host time of board time 0
        self._anchor: tuple[int, float] | None = None  # (tick, monotonic) for pacing
        self._truth_buf: dict[int, list[TruthChunk]] = {n: [] for n in self.boards}
        # What each buffer holds, kept as chunks arrive, so that a tick which completes no TRUTH
        # block costs no pass over the buffer: its length in ADC ticks, and whether it has a
        # discontinuity (then the part before it is due at once).
        self._truth_ticks: dict[int, int] = {n: 0 for n in self.boards}
        self._truth_split: set[int] = set()
        self._deferred: list = []  # (arrival tick, seq, board, frame): commands received while behind
        self._deferred_seq = itertools.count()
        self._lock = threading.RLock()
        self._cond = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_lag_log = 0.0
        self._closed = False
        # Non-command frames (other boards' SAMPLES, our own on udp_multicast) are dropped by the
        # kernel/adapter where it can; otherwise by _dispatch, one cheap id test per frame.
        install_command_filters(bus)

    # ------------------------------------------------------------------ public API
    @property
    def t_s(self) -> float:
        """Board time (s) of the newest sample produced."""
        return self.tick / self.adc_rate

    def board_name(self, node_id: int) -> str:
        return payloads.board_name(self.boards[node_id].serial_number)

    def snapshot(self, node_id: int) -> BoardSnapshot:
        with self._lock:
            return self.boards[node_id].snapshot()

    def call(self, fn: Callable[[], Any]) -> Any:
        """Run ``fn`` while no tick is in progress (consistent reads/changes of board state)."""
        with self._lock:
            return fn()

    def power_cycle(self, node_id: int, boot_id: int | None = None) -> None:
        """Switch board ``node_id`` off and on (between ticks): a new boot, only its nvram kept."""
        with self._lock:
            self.boards[node_id].power_cycle(boot_id)

    def wait_until(self, predicate: Callable[[SimRunner], bool], timeout_s: float) -> bool:
        """Wait (after each tick) until ``predicate(runner)`` holds; ``False`` on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self), timeout_s)

    def wait_for_board_time(self, t_s: float, timeout_s: float) -> bool:
        return self.wait_until(lambda r: r.t_s >= t_s, timeout_s)

    @property
    def running(self) -> bool:
        """True while the background thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def start(self, duration_s: float | None = None) -> SimRunner:
        """Run in a background thread until :meth:`stop` (or for ``duration_s`` of board time)."""
        if self._thread is not None:
            raise RuntimeError("runner already started")
        self._stop.clear()
        end = None if duration_s is None else self.tick + round(duration_s * self.adc_rate)
        self._thread = threading.Thread(target=self._run, args=(end,), name="solenoid-sim", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop the thread (if any), switch every drive off, flush truth. Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():  # pragma: no cover - a stuck backend
                log.error("runner thread did not stop within %.1f s", timeout_s)
            self._thread = None
        with self._lock:
            if not self._closed:
                self._closed = True
                for b in self.boards.values():
                    b.shutdown()
                self._flush_truth(force=True)
            with self._cond:
                self._cond.notify_all()

    def run_for(self, duration_s: float) -> None:
        """Run ``duration_s`` of board time in the calling thread (paced if ``realtime``)."""
        if self._thread is not None:
            raise RuntimeError("runner is running in the background")
        self._stop.clear()
        self._run(self.tick + round(duration_s * self.adc_rate))

    def __enter__(self) -> SimRunner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ loop
    def _run(self, end_tick: int | None) -> None:
        if self.realtime and self.tick == 0:
            # One DAC period before the clock starts: the first pass loads the numba kernel and
            # the DBC, which would otherwise put the first paced tick ~0.5 s behind.
            self.realtime = False
            try:
                self._iteration(self._ovs)
            finally:
                self.realtime = True
        if self.freeze_gc:
            gc.collect()
            gc.freeze()
        if self.t0_ns is None:
            self.t0_ns = time.time_ns() - self.tick * self._ns_per_tick
        if self.realtime:
            # Re-anchor: board time now maps to the wall clock now (and to t0_ns's clock).
            now_ns, now_mono = time.time_ns(), time.monotonic()
            self.t0_ns = now_ns - self.tick * self._ns_per_tick
            self._anchor = (self.tick, now_mono)
        wall0 = time.monotonic()
        try:
            while not self._stop.is_set() and (end_tick is None or self.tick < end_tick):
                if self.realtime:
                    target = self._wait_next_tick(end_tick)
                    if target is None:
                        continue
                else:
                    self._poll_rx()
                    target = self.tick + self._tick_ticks
                    if end_tick is not None:
                        target = min(target, end_tick)
                self._iteration(target)
        except Exception as err:
            log.exception("simulator loop failed")
            self.errors.append((-1, err))
            raise
        finally:
            self.stats.wall_s += time.monotonic() - wall0
            with self._cond:
                self._cond.notify_all()

    def _tick_time(self, tick: int) -> float:
        a_tick, a_mono = self._anchor  # type: ignore[misc]
        return a_mono + (tick - a_tick) / self.adc_rate

    def _wait_next_tick(self, end_tick: int | None) -> int | None:
        """Receive commands until the next tick is due; the tick to run to (``None``: stopped)."""
        due_tick = self.tick + self._tick_ticks
        if self.align_frames:
            due_tick = self._frame_end_before(due_tick)
        if end_tick is not None:
            due_tick = min(due_tick, end_tick)
        deadline = self._tick_time(due_tick)
        drained = False  # the last wait ran to the deadline with nothing received
        while not self._stop.is_set():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            msg = self._recv(min(remaining, 0.05))
            if msg is not None:
                with self._lock:
                    self._dispatch(msg)
                    self._send_pending()
                drained = False
            else:
                drained = remaining <= 0.05
        if self._stop.is_set():
            return None
        if not drained:  # behind the clock (no wait at all) or woken by a frame: take what came since
            self._poll_rx()
        a_tick, a_mono = self._anchor  # type: ignore[misc]
        now_tick = a_tick + math.floor((time.monotonic() - a_mono) * self.adc_rate)
        target = max(due_tick, now_tick // self._ovs * self._ovs)
        target = min(target, self.tick + self._max_catchup)
        if end_tick is not None:
            target = min(target, end_tick)
        return target

    def _frame_end_before(self, due_tick: int) -> int:
        """The latest tick in ``(tick, due_tick]`` at which a board's next frame is complete
        (rounded up to a DAC period, as the boards advance), else ``due_tick``."""
        best = None
        for node, board in self.boards.items():
            t = board.next_frame_tick() if node not in self._failed else None
            if t is None:
                continue
            t = -(-t // self._ovs) * self._ovs
            if self.tick < t <= due_tick and (best is None or t > best):
                best = t
        return due_tick if best is None else best

    def _recv(self, timeout: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout=timeout)
        except can.CanError as err:
            log.warning("CAN receive failed: %s", err)
            return None

    def _poll_rx(self) -> None:
        while True:
            msg = self._recv(0.0)
            if msg is None:
                return
            with self._lock:
                self._dispatch(msg)

    def _dispatch(self, msg: can.Message) -> None:
        self.stats.rx_frames += 1
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            self.stats.rx_ignored += 1
            return
        board = self.boards.get(msg.arbitration_id & 0x1F)
        if board is None or msg.arbitration_id & ~0x1F not in _COMMAND_BASES:
            self.stats.rx_ignored += 1
            return
        self.stats.rx_commands += 1
        if self.realtime and self.t0_ns is not None and msg.timestamp:
            # Behind the wall clock (the process was stalled): the board would have seen this frame
            # at the instant it arrived, so it waits until board time gets there. Otherwise the
            # watchdog would count the whole stall as host silence.
            arrival = int((msg.timestamp * 1e9 - self.t0_ns) // self._ns_per_tick)
            if self.tick + self._tick_ticks < arrival < self.tick + _MAX_DEFER_S * self.adc_rate:
                heapq.heappush(self._deferred, (arrival, next(self._deferred_seq), board, msg))
                return
        board.handle_frame(msg.arbitration_id, bytes(msg.data))

    def _advance_all(self, target: int) -> None:
        for node, board in self.boards.items():
            if node in self._failed:
                continue
            try:
                board.advance(target)
            except Exception as err:  # a firmware bug must not take the other boards down
                log.exception("node %d failed at tick %d; board stopped", node, board.tick)
                self.errors.append((node, err))
                self._failed.add(node)
                board.raise_internal_fault()

    def _iteration(self, target: int) -> None:
        t_start = time.monotonic()
        with self._lock:
            while self._deferred and self._deferred[0][0] <= target:  # commands at their arrival instant
                arrival, _, board, msg = heapq.heappop(self._deferred)
                at = -(-arrival // self._ovs) * self._ovs
                if at > self.tick:
                    self._advance_all(at)
                    self.tick = at
                board.handle_frame(msg.arbitration_id, bytes(msg.data))
            self._advance_all(target)
            self.tick = target
            self._send_pending()
            if self.truth is not None:
                for node, board in self.boards.items():
                    new = board.pop_truth()
                    if new:
                        self._buffer_truth(node, new)
                self._flush_truth()
            else:
                for board in self.boards.values():
                    board.pop_truth()
            self.stats.ticks += 1
            t_end = time.monotonic()
            self.stats.busy_s += t_end - t_start
            if self.realtime:
                lag = t_end - self._tick_time(self.tick)
                self.stats.lag_s = lag
                self.stats.lag_max_s = max(self.stats.lag_max_s, lag)
                self.stats.lag_history.append(lag)
                if lag > self.lag_warn_s:
                    self.stats.late_ticks += 1
                    if t_end - self._last_lag_log > 5.0:
                        self._last_lag_log = t_end
                        log.warning(
                            "simulation %.1f ms behind the wall clock (%d late ticks)", lag * 1e3, self.stats.late_ticks
                        )
            self._cond.notify_all()

    def _send_pending(self) -> None:
        """Send every board's frames: low-rate ones first, then SAMPLES, encoded in one batch."""
        parts: list[tuple[Board, SamplesOut]] = []
        for board in self.boards.values():
            for arb, data in board.pop_low_rate_tx():
                self._send(board, arb, data)
            samples = board.pop_samples()
            if samples is not None:
                parts.append((board, samples))
        if not parts:
            return
        rows = SamplesOut.concat([p for _, p in parts]).encode() if len(parts) > 1 else parts[0][1].encode()
        start = 0
        for board, p in parts:
            n = len(p)
            dropped = self.sender.send_rows(board.samples_id, rows[start : start + n])
            board.note_samples_sent(n - dropped, dropped)
            self.stats.frames_sent += n - dropped
            self.stats.frames_dropped += dropped
            start += n

    def _send(self, board: Board, arb: int, data: bytes) -> None:
        ok = self.sender.send(arb, data)
        board.note_tx_result(arb, ok)
        if ok:
            self.stats.frames_sent += 1
        else:
            self.stats.frames_dropped += 1

    # ------------------------------------------------------------------ truth
    def _buffer_truth(self, node: int, new: list[TruthChunk]) -> None:
        buf = self._truth_buf[node]
        for c in new:
            if buf and not _contiguous(buf[-1], c):
                self._truth_split.add(node)
            buf.append(c)
            self._truth_ticks[node] += len(c) * c.decimation

    def _flush_truth(self, force: bool = False) -> None:
        if self.truth is None:
            return
        for node, chunks in self._truth_buf.items():
            if not chunks:
                continue
            if not force and node not in self._truth_split and self._truth_ticks[node] < self._truth_block_ticks:
                continue  # one contiguous run, shorter than a block: what the grouping below keeps
            groups: list[list[TruthChunk]] = [[chunks[0]]]
            for c in chunks[1:]:
                if _contiguous(groups[-1][-1], c):
                    groups[-1].append(c)
                else:
                    groups.append([c])
            keep: list[TruthChunk] = []
            for i, g in enumerate(groups):
                n = sum(len(c) for c in g)
                last = i == len(groups) - 1
                if last and not force and n * g[0].decimation < self._truth_block_ticks:
                    keep = g
                    break
                self._publish_truth(node, g)
            self._truth_buf[node] = keep
            self._truth_ticks[node] = sum(len(c) * c.decimation for c in keep)
            self._truth_split.discard(node)

    def _publish_truth(self, node: int, group: list[TruthChunk]) -> None:
        """One TRUTH block per ``truth_block_s`` of contiguous samples (at most 65535: a u16 count)."""
        first = group[0]
        d = first.decimation
        arrays = [c.array for c in group if c.array is not None and c.array_rows == first.array_rows]
        if len(arrays) == len(group):  # the plant's chunks: one join for every field
            arr = arrays[0] if len(arrays) == 1 else np.concatenate(arrays, axis=1)
            at = first.array_rows if first.array_rows is not None else range(len(first.data))
            data = {k: arr[i] for k, i in zip(first.data, at)}
        else:
            data = {k: np.concatenate([c.data[k] for c in group]) for k in first.data}
        n = len(next(iter(data.values())))
        per_block = max(1, min(65535, self._truth_block_ticks // d))
        name = self.board_name(node)
        for a in range(0, n, per_block):
            k0 = first.k0 + a
            block = TruthBlock(
                t0_ns=int(self.t0_ns) + k0 * d * self._ns_per_tick,
                dt_ns=d * self._ns_per_tick,
                sample_index0=k0,
                data={k: v[a : a + per_block] for k, v in data.items()},
            )
            try:
                self.truth.publish(name, block)  # type: ignore[union-attr]
            except Exception as err:  # truth is for tests/benchmarks: never stop the boards for it
                log.warning("truth publish failed: %s", err)


def _contiguous(prev: TruthChunk, c: TruthChunk) -> bool:
    """``c`` continues ``prev``: same decimation and fields, the next sample index."""
    return c.decimation == prev.decimation and c.k0 == prev.k0 + len(prev) and c.data.keys() == prev.data.keys()


#: A frame stamped further ahead of board time than this has a clock we do not trust: run it now.
_MAX_DEFER_S = 30

_COMMAND_BASES = frozenset(int(t) for t in codec.MessageType if t.name.startswith("CMD_"))


def parse_drive(text: str) -> tuple[DriveMode, float]:
    """``"current:0.15"`` / ``"voltage:3"`` / ``"off"`` -> ``(DriveMode, value)``."""
    mode_s, _, value_s = text.partition(":")
    try:
        mode = DriveMode[mode_s.strip().upper()]
    except KeyError:
        raise ValueError(f"drive mode must be off, voltage or current, got {mode_s!r}") from None
    if mode is DriveMode.OFF:
        return mode, 0.0
    try:
        return mode, float(value_s)
    except ValueError:
        raise ValueError(f"drive {text!r}: expected {mode_s}:<number>") from None
