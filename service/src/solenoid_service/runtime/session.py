"""One board as the service sees it: discovery, INFO, stream bookkeeping, commands.

A :class:`BoardSession` is created when a board's first frame arrives (normally its
heartbeat). It asks for the INFO record, configures the board (watchdog,
excitation, streaming) once INFO is complete, and from then on turns SAMPLES
frames into estimates through a :class:`~solenoid_service.runtime.pipeline.BoardPipeline`.
It never raises on bad input from the bus: every problem is counted and logged
(rate-limited), and frames already accepted are kept.

I/O is injected: ``send(msg)`` puts a codec message on this board's bus; the
session itself does no Zenoh and no threading (the daemon holds its lock).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from solenoid_protocol import (
    SAMPLES_INDEX_MODULO,
    SAMPLES_PER_FRAME,
    BoardInfo,
    BoardState,
    CalStatus,
    ClearFaults,
    DecodeError,
    DriveMode,
    Fault,
    FaultCode,
    InfoAssembler,
    InfoCalData,
    InfoCalibration,
    InfoCalRecord,
    InfoIdentity,
    InfoScaling,
    KeepAlive,
    RequestInfo,
    SetDrive,
    SetExcitation,
    SetWatchdog,
    Status,
    StreamControl,
    decode_samples,
    decode_samples_batch,
    fault_names,
)
from solenoid_protocol.payloads import State, StateFlags, board_name

from ..config import ServiceConfig
from ..estimate.stream import (
    CONFLICT,
    DUPLICATE,
    FIRST,
    GAP,
    IMPLAUSIBLE,
    LATE,
    RESET,
    ClockMapper,
    SampleTracker,
    SegmentedClock,
)
from .command_queue import CommandStats

log = logging.getLogger(__name__)

DROPPED = (DUPLICATE, LATE, IMPLAUSIBLE)

INFO_RETRY_S = 0.5  # first INFO retry; it doubles per unanswered request ...
INFO_RETRY_MAX_S = 30.0  # ... up to this (a node id that never answers is asked rarely)
#: INFO requests answered with pages 0..2 but not the whole calibration record (pages 3, 4) before
#: the session stops waiting and runs on page 2 (PROTOCOL.md 4.7): a record must never keep a
#: board from being used.
RECORD_WAIT_REQUESTS = 3
CONFLICT_HOLD_S = 2.0  # a node id conflict lasts this long after its last evidence
#: A new boot_id is confirmed by this many STATUS frames carrying it, each one progressing from the
#: one before (heartbeat_seq +1 .. +BOOT_MAX_SEQ_STEP, sample_counter forward as time allows),
#: while the old boot's STATUS and SAMPLES stay quiet (PROTOCOL.md 4.1, "Plausibility").
BOOT_CONFIRM_STATUS = 2
BOOT_MAX_SEQ_STEP = 16  # STATUS frames lost between two of a chain (1.6 s of heartbeats)
BOOT_CHAINS_PER_ID = 8  # chains kept per foreign boot_id: a flood on that boot_id cannot evict a real one
BOOT_CHAIN_MAX_AGE_S = 1.0  # a chain not extended within this is dropped (STATUS comes every 100 ms)
#: A reboot that drew the board's own boot_id again (1 in 256) shows as its STATUS going back: a
#: chain of those confirms it only once the old boot's STATUS has been missing this long (more
#: than three heartbeats), so two replayed STATUS frames between a live board's heartbeats are not one.
SAME_BOOT_QUIET_S = 0.35
#: After the sample index restarted, a STATUS of the same boot whose counter is within this of the
#: new stream's index is the board's new baseline (its counter went back with the stream's).
RESYNC_MATCH_S = 0.5
_VALID = int(StateFlags.VALID)
_ID_CONFLICT = int(StateFlags.ID_CONFLICT)  # a plain int: IntFlag arithmetic goes through enum machinery
_WD_BIT = FaultCode.WATCHDOG_TIMEOUT.bit
#: A stream or excitation command the service accepted describes the board better than a STATUS
#: that arrived less than this after it (STATUS comes every 100 ms and may have been in flight).
EXPECT_HOLD_NS = 300_000_000


@dataclass
class SessionCounters:
    decode_errors: int = 0
    classic_frames: int = 0
    status_frames: int = 0
    fault_frames: int = 0
    samples_frames: int = 0
    estimates: int = 0
    invalid_estimates: int = 0
    commands_sent: int = 0
    commands_rejected: int = 0
    send_errors: int = 0
    watchdog_events: int = 0  # times the board's command watchdog expired (seen in STATUS)
    boot_id_flaps: int = 0  # STATUS with a new boot_id that was not (yet) confirmed
    implausible_status: int = 0  # STATUS not used: an unconfirmed boot, or one going backwards
    status_used: int = 0  # STATUS frames of the confirmed boot that were used
    info_requests: int = 0


@dataclass
class _BootChain:
    """STATUS frames of a boot_id other than the board's, each progressing from the one before.

    A reset, or frames to distrust: it confirms a new boot only once it has
    :data:`BOOT_CONFIRM_STATUS` frames and the old boot stayed quiet since it began.
    """

    heartbeat_seq: int
    sample_counter: int
    arrival_ns: int
    status_mark: int  # the session's count of used STATUS frames when the chain began
    stream_mark: tuple[int, int]  # (tracker resets, tracker accepted frames) when the chain began
    frames: int = 1


@dataclass
class NodeConflict:
    """Evidence that two boards share this (channel, node): PROTOCOL.md 4.1, "Plausibility"."""

    serials: set = field(default_factory=set)
    boot_ids: set = field(default_factory=set)
    events: int = 0
    reasons: set = field(default_factory=set)
    first_ns: int = 0
    last_ns: int = 0


@dataclass
class BoardSession:
    channel: int
    node: int
    cfg: ServiceConfig
    send: Callable[[object], bool]
    make_pipeline: Callable[[BoardSession], object] | None = None
    counters: SessionCounters = field(default_factory=SessionCounters)
    status: Status | None = None
    status_ns: int = 0
    last_frame_ns: int = 0
    # Start of the current run of frames with no silence longer than estimation.stale_after_s
    # between them (receive times): liveliness comes back only after a settled run (housekeeping).
    heard_since_ns: int = 0
    liveliness_changes: int = 0  # liveliness declared or withdrawn (housekeeping counts them)
    info: BoardInfo | None = None
    online: bool = False
    pipeline: object | None = None
    pipeline_error: str | None = None  # why the last pipeline could not be built (health, info)
    tracker: SampleTracker = field(
        default_factory=lambda: SampleTracker(samples_per_frame=SAMPLES_PER_FRAME, index_modulo=SAMPLES_INDEX_MODULO)
    )
    clock: ClockMapper | None = None
    controller_ns: int = 0  # last controller command (keep-alive policy)
    keepalive_active: bool = False  # the service is sending this board keep-alives (daemon sets it)
    _assembler: InfoAssembler = field(default_factory=InfoAssembler)
    _info_next_ns: int = 0  # earliest time of the next INFO request
    info_backoff_s: float = INFO_RETRY_S
    created_ns: int = 0
    _boot_id: int | None = None
    _boot_chains: dict[int, list[_BootChain]] = field(default_factory=dict)  # foreign boot_id -> chains
    _boot_resets_at: int | None = None  # tracker resets when the last boot_id change was confirmed
    _resync_status: bool = False  # the sample index restarted: the next matching STATUS is the baseline
    conflict: NodeConflict | None = None
    _conflict_seen_ns: int = 0  # last evidence of the conflict whose end was handled
    _reverify: bool = False  # a conflict ended: flagged until INFO says who is on the node now
    _configured: bool = False
    needs_info: bool = False  # the board reset: ask again, and configure it again
    _keepalive_counter: int = 0
    _pending_gap: bool = False
    last_estimate: State | None = None
    command_stats: CommandStats = field(default_factory=CommandStats)  # the daemon's command queue fills it
    _expect_stream: tuple[bool, int, int] | None = None  # (streaming, rate, accepted at ns)
    _expect_exc_hz: tuple[int, int] | None = None  # (frequency, accepted at ns)
    #: CAL_STATUS answers not yet taken by a calibration writer (Service.store_calibration).
    cal_replies: list[CalStatus] = field(default_factory=list)
    _record_waits: int = 0  # INFO requests while pages 0..2 were here but the record was not

    # ------------------------------------------------------------ identity
    @property
    def serial(self) -> int | None:
        return None if self.info is None else int(self.info.identity.serial_number)

    @property
    def name(self) -> str:
        ov = self.cfg.board_override(self.serial, self.node, self.channel)
        if ov is not None and ov.name:
            return ov.name
        if self.serial is not None:
            return board_name(self.serial)
        return f"can{self.channel}-n{self.node}"

    @property
    def ready(self) -> bool:
        return self.info is not None and self.pipeline is not None

    @property
    def stream_rate_sps(self) -> int:
        if self.status is not None and self.status.stream_rate_sps:
            return int(self.status.stream_rate_sps)
        if self.info is not None:
            return int(self.info.identity.info_stream_rate_sps)
        return self.cfg.stream.rate_sps

    @property
    def excitation_frequency_hz(self) -> int:
        if self.status is not None and self.status.exc_frequency_hz:
            return int(self.status.exc_frequency_hz)
        return self.cfg.stream.excitation_frequency_hz

    # ------------------------------------------------------------ frames in
    def on_message(self, msg, arrival_ns: int) -> None:
        """A decoded non-SAMPLES message from this board."""
        self._heard(arrival_ns, arrival_ns)
        if isinstance(msg, Status):
            self._on_status(msg, arrival_ns)
        elif isinstance(msg, Fault):
            self.counters.fault_frames += 1
            what = FaultCode(msg.fault_code).name.lower() if msg.fault_code in iter(FaultCode) else str(msg.fault_code)
            level = logging.WARNING if msg.fault_event else logging.INFO
            if msg.fault_code == FaultCode.WATCHDOG_TIMEOUT and not self.keepalive_active:
                # Nobody was keeping the board alive: its drive is off by design, sensing goes on.
                level = logging.INFO
            log.log(
                level,
                "board %s: fault %s %s (active: %s)",
                self.name,
                what,
                "raised" if msg.fault_event else "cleared",
                ", ".join(fault_names(msg.fault_bits)) or "none",
            )
        elif isinstance(msg, CalStatus):
            del self.cal_replies[:-63]  # nobody is writing: keep the last few, not all
            self.cal_replies.append(msg)
        elif isinstance(msg, (InfoIdentity, InfoScaling, InfoCalibration, InfoCalRecord, InfoCalData)):
            info = self._assembler.add(msg)
            if info is None:
                return
            serial = int(info.identity.serial_number)
            if (
                self.info is not None
                and serial != self.serial
                and (not self.needs_info or self._conflict_held(arrival_ns))
            ):
                # Two serials answer on one node id: keep the first (the session keeps its name)
                # and flag every estimate until the evidence stops. Even a reset does not let the
                # other serial in while the conflict lasts: which board reset is not known.
                self._assembler.reset()
                self.note_conflict("serials", arrival_ns, serials=(self.serial, serial))
            elif self._reverify and info == self.info:
                # The board still here is the one the session had: carry on, nothing to rebuild.
                self._reverify = False
                self.needs_info = False
                self.info_backoff_s = INFO_RETRY_S
                log.info("board %s: INFO after the node id conflict confirms serial %d", self.name, serial)
            elif self.info is None or info != self.info or self.needs_info:
                if self.info is not None and serial != self.serial:
                    log.warning(
                        "node %d on %s: now serial %d (was %d)",
                        self.node,
                        self.cfg.can[self.channel].label,
                        serial,
                        self.serial,
                    )
                self._reverify = False
                self._on_info(info)

    def _on_status(self, st: Status, arrival_ns: int) -> None:
        self.counters.status_frames += 1
        confirmed = self._boot_plausible(st, arrival_ns)
        if confirmed is None:
            self.counters.implausible_status += 1
            return  # a STATUS of another boot (one frame proves nothing), or a stale one: not used
        self.counters.status_used += 1
        self._check_conflict_end(arrival_ns)
        prev = self.status
        self.status = st
        self.status_ns = arrival_ns
        # STATUS, not FAULT, counts watchdog events: one STATUS stream is in order and repeats the
        # latched bits, so each expiry is one rising edge here however the FAULT frames fared.
        if st.fault_bits & _WD_BIT and not (prev is not None and prev.fault_bits & _WD_BIT):
            self.counters.watchdog_events += 1
        if (
            self.info is not None
            and not self.needs_info
            and st.stream_rate_sps
            and int(st.stream_rate_sps) != int(self.info.identity.info_stream_rate_sps)
        ):
            # INFO (its latency, its rate) describes the stream as it was when INFO was sent.
            log.info(
                "board %s: stream rate now %d S/s (INFO said %d); requesting INFO again",
                self.name,
                st.stream_rate_sps,
                self.info.identity.info_stream_rate_sps,
            )
            self._want_info()
        if confirmed:
            log.warning(
                "board %s reset (boot_id %d -> %d%s); restarting its pipeline",
                self.name,
                self._boot_id,
                st.boot_id,
                ", its sample counter went back" if st.boot_id == self._boot_id else "",
            )
            if self.tracker.counters.resets == self._boot_resets_at:
                self.tracker.counters.resets += 1  # one reset, whether the index or the boot_id saw it first
            self.tracker.board_reset()
            self._boot_chains.clear()
            self._restart_board()
        self._boot_id = st.boot_id
        self.tracker.seed_high_bits(st.sample_counter)
        if self.needs_info:
            self.request_info(arrival_ns)
        if prev is not None and prev.stream_rate_sps != st.stream_rate_sps and self.info is not None:
            log.info("board %s: stream rate %d -> %d S/s", self.name, prev.stream_rate_sps, st.stream_rate_sps)
            self._rebuild_pipeline()

    def _counter_plausible(self, prev_sc: int, prev_ns: int, st: Status, arrival_ns: int) -> bool:
        """``st.sample_counter`` is at or ahead of ``prev_sc`` by no more than the time allows."""
        d = (int(st.sample_counter) - prev_sc) & 0xFFFFFFFF
        elapsed_s = max(0.0, (arrival_ns - prev_ns) * 1e-9)
        fs = max(self.stream_rate_sps, int(st.stream_rate_sps))
        return d <= (1.5 * elapsed_s + 0.05) * fs + 20

    def _restart_board(self) -> None:
        """After a reset, whether the boot_id or the sample index showed it (PROTOCOL.md 4.1): INFO
        again, the board configured again, clock mapping and pipeline from scratch."""
        self._configured = False
        self._want_info()
        self._assembler.reset()
        if self.clock is not None:
            self.clock.reset()
        if self.pipeline is not None:
            self.pipeline.reset()

    def _counter_matches_stream(self, st: Status) -> bool:
        """``st.sample_counter`` (the next sample the board makes) is near the restarted stream's
        next index, within :data:`RESYNC_MATCH_S`: the low 24 bits count the same samples."""
        nxt = self.tracker.next_index
        if nxt is None:
            return False
        m = self.tracker.index_modulo
        d = (int(st.sample_counter) - int(nxt)) % m
        d = d - m if d >= m // 2 else d
        return abs(d) <= RESYNC_MATCH_S * max(self.stream_rate_sps, int(st.stream_rate_sps))

    def _boot_plausible(self, st: Status, arrival_ns: int) -> bool | None:
        """Whether ``st`` is used: False for the confirmed boot's STATUS, True for the STATUS that
        confirms a new boot (the caller restarts the board), None for one not to be used.

        The confirmed boot's STATUS is used unless it repeats the last one exactly or its
        ``sample_counter`` went back or further ahead than the time allows (a replay). A new
        boot_id is confirmed by :data:`BOOT_CONFIRM_STATUS` STATUS frames carrying it, each
        progressing from the one before (``heartbeat_seq`` +1 to +:data:`BOOT_MAX_SEQ_STEP`,
        ``sample_counter`` forward as the time between them allows), with the old boot quiet since
        the first: no STATUS of it used, and no SAMPLES frame taken into its stream unless the
        sample index itself restarted. Random or replayed boot_ids never progress; a progressing
        chain beside a live old boot is a second board (a node id conflict). A STATUS of the
        board's own boot_id whose counter went back is a reboot that drew the same boot_id, or a
        replay: it starts such a chain too, confirmed only once the old STATUS has been missing
        :data:`SAME_BOOT_QUIET_S`, and never a conflict. After the sample index restarted, the
        first STATUS that matches the new stream is taken as the baseline (PROTOCOL.md 4.1).
        """
        prev = self.status
        same = False
        if self._boot_id is None or st.boot_id == self._boot_id:
            if prev is not None and self._boot_id is not None:
                if st == prev:
                    return None  # the same STATUS again (heartbeat_seq too): a replay says nothing new
                if not self._counter_plausible(int(prev.sample_counter), self.status_ns, st, arrival_ns):
                    if self._resync_status and self._counter_matches_stream(st):
                        self._resync_status = False
                        return False  # the stream restarted (same boot_id) and this STATUS with it
                    if ((int(st.sample_counter) - int(prev.sample_counter)) & 0xFFFFFFFF) < 1 << 31:
                        return None  # further ahead than the time allows: not this boot's next
                    # Backwards: a replay, or a reboot that drew the same boot_id (1 in 256). A
                    # chain decides, as for a new boot_id (once the old STATUS is quiet long enough).
                    same = True
            if not same:
                self._resync_status = False
                return False
        if not same:
            self.counters.boot_id_flaps += 1
        boot = int(st.boot_id)
        hb, sc = int(st.heartbeat_seq), int(st.sample_counter)
        max_age_ns = int(BOOT_CHAIN_MAX_AGE_S * 1e9)
        chains = [c for c in self._boot_chains.get(boot, ()) if arrival_ns - c.arrival_ns <= max_age_ns]
        self._boot_chains[boot] = chains
        for c in chains:
            if hb == c.heartbeat_seq and sc == c.sample_counter:
                return None  # a repeat of this chain's last frame: neither extends nor starts one
            step = (hb - c.heartbeat_seq) & 0xFF
            if not 1 <= step <= BOOT_MAX_SEQ_STEP or not self._counter_plausible(
                c.sample_counter, c.arrival_ns, st, arrival_ns
            ):
                continue
            c.heartbeat_seq, c.sample_counter, c.arrival_ns = hb, sc, arrival_ns
            c.frames += 1
            if c.frames < BOOT_CONFIRM_STATUS:
                return None
            resets, accepted = self.tracker.counters.resets, self.tracker.accepted_frames
            stream_quiet = resets != c.stream_mark[0] or accepted == c.stream_mark[1]
            old_quiet = self.counters.status_used == c.status_mark and stream_quiet
            if same and not (old_quiet and arrival_ns - self.status_ns >= SAME_BOOT_QUIET_S * 1e9):
                # Not (yet) a reboot: the old boot may still be heard. Never a conflict: the same
                # boot_id going back beside a live stream is what a replay of its own STATUS is.
                return None
            if old_quiet:
                self._boot_resets_at = c.stream_mark[0]
                if not same:
                    self.counters.boot_id_flaps -= c.frames  # the chain was the new boot's, not noise
                self.counters.implausible_status -= c.frames - 1
                return True
            # The old boot went on while this one progressed: two boards on one node id.
            self.note_conflict("boot_ids", arrival_ns, boot_ids=(self._boot_id, boot))
            c.frames, c.status_mark, c.stream_mark = 1, self.counters.status_used, (resets, accepted)
            return None
        if len(chains) >= BOOT_CHAINS_PER_ID:
            chains.pop(0)
        chains.append(
            _BootChain(
                hb,
                sc,
                arrival_ns,
                self.counters.status_used,
                (self.tracker.counters.resets, self.tracker.accepted_frames),
            )
        )
        return None

    # ------------------------------------------------------------ node id conflict
    def note_conflict(self, reason: str, now_ns: int, serials=(), boot_ids=()) -> None:
        """Record evidence of a second board on this node id (estimates are flagged while it lasts)."""
        c = self.conflict
        if c is None or now_ns - c.last_ns > CONFLICT_HOLD_S * 1e9:
            if c is None:
                c = self.conflict = NodeConflict()
            c.first_ns = now_ns
            log.error(
                "board %s: node id conflict on %s node %d (%s): estimates flagged ID_CONFLICT, commands refused",
                self.name,
                self.cfg.can[self.channel].label,
                self.node,
                reason,
            )
        c.events += 1
        c.reasons.add(reason)
        c.serials.update(s for s in serials if s is not None)
        c.boot_ids.update(int(b) for b in boot_ids if b is not None)
        c.last_ns = max(c.last_ns, now_ns)

    def _conflict_held(self, now_ns: int) -> bool:
        c = self.conflict
        return c is not None and now_ns - c.last_ns <= CONFLICT_HOLD_S * 1e9

    def conflict_active(self, now_ns: int) -> bool:
        """A conflict's evidence is recent, or it ended and INFO has not yet said who is left."""
        return self._reverify or self._conflict_held(now_ns)

    def _check_conflict_end(self, now_ns: int) -> None:
        """When a conflict's hold runs out, ask INFO again before anything is VALID: while two boards
        answered, a reset or INFO of the other one may have been taken (the session must not carry
        on under a serial that is not the board still streaming)."""
        c = self.conflict
        if c is None or c.last_ns <= self._conflict_seen_ns or self._conflict_held(now_ns):
            return
        self._conflict_seen_ns = c.last_ns
        self._reverify = True
        log.warning("board %s: node id conflict over; reading INFO again before estimates are VALID", self.name)
        self._want_info()

    def _on_info(self, info: BoardInfo) -> None:
        first = self.info is None or self.needs_info
        self.needs_info = False
        self._record_waits = 0

        self.info_backoff_s = INFO_RETRY_S
        self.info = info
        log.info(
            "board %s: INFO serial %d fw %d.%d.%d, %d S/s, excitation %.2f V %.0f Hz",
            self.name,
            info.identity.serial_number,
            info.identity.fw_major,
            info.identity.fw_minor,
            info.identity.fw_patch,
            info.identity.info_stream_rate_sps,
            info.identity.info_exc_amplitude_v,
            info.identity.info_exc_frequency_hz,
        )
        self._rebuild_pipeline()
        if first or not self._configured:
            self.configure_board()

    def _rebuild_pipeline(self) -> None:
        if self.make_pipeline is None or self.info is None:
            return
        # The board's own latency (its anti-alias filter's group delay) is part of every arrival's
        # delay that the minimum-delay filter cannot see; INFO says how long it is.
        board_latency_s = float(self.info.scaling.sample_latency_s)
        if not (math.isfinite(board_latency_s) and 0.0 <= board_latency_s < 1.0):
            log.warning("board %s: INFO sample_latency_s = %r ignored", self.name, board_latency_s)
            board_latency_s = 0.0
        self.tracker.fs_hz = float(self.stream_rate_sps)
        self.clock = ClockMapper.for_window(
            fs_hz=float(self.stream_rate_sps),
            window_s=self.cfg.clock.window_s,
            fixed_latency_ns=int(round((self.cfg.clock.fixed_latency_s + board_latency_s) * 1e9)),
        )
        try:
            # (An unusable calibration is not an error here: make_pipeline builds a pipeline without
            # one, flagged CAL_UNUSABLE. What arrives here is unexpected; health and info show it.)
            self.pipeline = self.make_pipeline(self)
            self.pipeline_error = None
        except Exception as err:  # no failure to build a pipeline may take the service down
            log.error("board %s: cannot build its estimation pipeline: %s", self.name, err)
            self.pipeline = None
            self.pipeline_error = f"{type(err).__name__}: {err}"

    def on_samples(self, datas: list[bytes], arrivals_ns: list[int]) -> list[State]:
        """A batch of SAMPLES payloads from this board, in arrival order."""
        if not datas:
            return []
        self._heard(arrivals_ns[0], arrivals_ns[-1], arrivals_ns)
        self.counters.samples_frames += len(datas)
        try:
            if len(datas) == 1:
                # The usual batch at a few boards: one frame. The one-frame decoder (five array
                # operations, proven equal to the batch one) costs a third of the batch path.
                f = decode_samples(datas[0])
                seqs, indices, v_codes, i_codes = [f.seq], [f.sample_index], f.v_codes[None], f.i_codes[None]
            else:
                b = decode_samples_batch(np.frombuffer(b"".join(datas), dtype=np.uint8).reshape(len(datas), -1))
                seqs, indices, v_codes, i_codes = b.seq.tolist(), b.sample_index.tolist(), b.v_codes, b.i_codes
        except (DecodeError, ValueError):
            # One bad frame must not cost the others: fall back to frame-by-frame.
            good = []
            for d, t in zip(datas, arrivals_ns):
                try:
                    decode_samples_batch(np.frombuffer(bytes(d), dtype=np.uint8).reshape(1, -1))
                    good.append((d, t))
                except (DecodeError, ValueError):
                    self.counters.decode_errors += 1
            if not good:
                return []
            return self.on_samples([g[0] for g in good], [g[1] for g in good])
        if not self.ready:
            return []  # no INFO yet: nothing can be estimated; frames counted above
        return self._feed(seqs, indices, v_codes, i_codes, arrivals_ns)

    def _feed(
        self, seqs: list[int], indices: list[int], v_codes: np.ndarray, i_codes: np.ndarray, arrivals_ns: list[int]
    ) -> list[State]:
        """Decoded frames (``seq``, 24-bit first index, ``(n, 20)`` codes) -> estimates."""
        spf = v_codes.shape[1]
        out: list[State] = []
        # The heartbeat is the board's word that it is alive and well; samples without it are suspect.
        heartbeat_stale = (
            self.status is None or arrivals_ns[-1] - self.status_ns > self.cfg.estimation.stale_after_s * 1e9
        )
        run_start = None
        run_rows: list[int] = []
        run_gap = False
        pipeline, clock, tracker = self.pipeline, self.clock, self.tracker
        # Where the clock mapping moves inside a run, the frames before keep the mapping they had.
        # A pipeline that reports each window at its newest sample (the Kalman observer's
        # PREDICTED instant) gets the whole run in one call and a clock that maps every window
        # with the mapping in force when its last frame arrived; any other is called once per
        # piece. Both give exactly what frame-by-frame feeding gives.
        one_call = getattr(pipeline, "predicts", False) is True
        seg_bounds: list[int] = []  # first sample index of each frame where the mapping moved
        seg_maps: list[tuple] = []  # the mapping before each of those frames

        def flush(clock_for_run=None):
            nonlocal run_rows, run_start, run_gap
            if run_rows:
                r0, r1 = run_rows[0], run_rows[-1] + 1
                if r1 - r0 == len(run_rows):  # contiguous rows (the usual case): views, no copies
                    v, i = v_codes[r0:r1].ravel(), i_codes[r0:r1].ravel()
                else:
                    rows = np.asarray(run_rows)
                    v, i = v_codes[rows].ravel(), i_codes[rows].ravel()
                if seg_bounds:
                    clock_for_run = SegmentedClock(self.clock, seg_bounds, [*seg_maps, self.clock.mapping()])
                out.extend(
                    pipeline.feed(
                        run_start,
                        v,
                        i,
                        after_gap=run_gap,
                        status=self.status,
                        clock=clock_for_run or self.clock,
                        stale=heartbeat_stale,
                    )
                )
            run_rows, run_start, run_gap = [], None, False
            seg_bounds.clear()
            seg_maps.clear()

        for r in range(len(seqs)):
            verdict, absolute = tracker.classify(seqs[r], indices[r], arrivals_ns[r])
            if verdict == CONFLICT:
                self.note_conflict("interleaved streams", arrivals_ns[r])
                continue
            if verdict in DROPPED:
                continue
            if verdict == RESET:
                flush()
                log.warning("board %s: sample index went back; board reset assumed", self.name)
                self._restart_board()
                # and resynchronise from the next STATUS that matches the new stream (a reboot
                # that drew the same boot_id sends STATUS whose counter went back too)
                self._resync_status = True
            if verdict == GAP:
                flush()
                self._pending_gap = True
            if verdict == FIRST:
                self._pending_gap = False
            before = clock.mapping()
            if clock.observe(absolute + spf - 1, arrivals_ns[r]) and run_rows:
                # The mapping moved: frames before this one keep the mapping they had, so the
                # result does not depend on where a batch happens to end (replay == live).
                if one_call:
                    seg_bounds.append(absolute)
                    seg_maps.append(before)
                else:
                    flush(clock.frozen_from(before))
            if run_start is None:
                run_start = absolute
                run_gap = self._pending_gap
                self._pending_gap = False
            run_rows.append(r)
        flush()
        self._check_conflict_end(arrivals_ns[-1])
        if out and self.conflict_active(arrivals_ns[-1]):
            # Which board these samples came from is not known for sure: never VALID.
            out = [dataclasses.replace(s, flags=(s.flags & ~_VALID) | _ID_CONFLICT) for s in out]
        if out:
            self.counters.estimates += len(out)
            self.counters.invalid_estimates += sum(1 for s in out if not s.flags & _VALID)
            self.last_estimate = out[-1]
        return out

    def _heard(self, first_ns: int, last_ns: int, arrivals_ns: list[int] | None = None) -> None:
        """Frames received from ``first_ns`` to ``last_ns``: the board's newest frame, and its run."""
        gap_ns = self.cfg.estimation.stale_after_s * 1e9
        if self.last_frame_ns == 0 or first_ns - self.last_frame_ns > gap_ns:
            self.heard_since_ns = first_ns
        if arrivals_ns is not None and last_ns - first_ns > gap_ns:  # a silence inside one batch (rare)
            for a, b in zip(arrivals_ns, arrivals_ns[1:]):
                if b - a > gap_ns:
                    self.heard_since_ns = b
        self.last_frame_ns = max(self.last_frame_ns, last_ns)

    # ------------------------------------------------------------ frames out
    def request_info(self, now_ns: int) -> None:
        """Ask for INFO unless asked recently; each unanswered request doubles the wait."""
        if now_ns >= self._info_next_ns:
            partial = self._assembler.partial() if (self.info is None or self.needs_info) else None
            if partial is not None:
                self._record_waits += 1
                if self._record_waits > RECORD_WAIT_REQUESTS:
                    log.warning(
                        "board %s: INFO pages 0..2 arrived but not its whole calibration record after %d "
                        "requests; using page 2's calibration",
                        self.name,
                        RECORD_WAIT_REQUESTS,
                    )
                    self._on_info(partial)
                    return
            self._info_next_ns = now_ns + int(self.info_backoff_s * 1e9)
            self.info_backoff_s = min(2.0 * self.info_backoff_s, INFO_RETRY_MAX_S)
            self.counters.info_requests += 1
            self._send(RequestInfo())

    def want_info(self) -> None:
        """Ask for INFO again at once (e.g. after a calibration record was stored)."""
        self._want_info()

    def _want_info(self) -> None:
        """A real change (confirmed reset, new stream rate): ask for INFO at once, back-off restarted."""
        self.needs_info = True
        self._info_next_ns = 0
        self.info_backoff_s = INFO_RETRY_S

    def configure_board(self) -> None:
        """Watchdog, excitation and (if configured) streaming, in that order.

        A board found in ``watchdog_timeout`` (its last host went quiet) is cleared first: it would
        refuse the excitation there, and leaving that state leaves the DC drive off (PROTOCOL.md 4.6).
        """
        s = self.cfg.stream
        ok = True
        if self.status is not None and self.status.state == BoardState.WATCHDOG_TIMEOUT:
            ok &= self._send(ClearFaults(_WD_BIT))
        ok &= self._send(SetWatchdog(self.cfg.keepalive.board_watchdog_ms))
        ok &= self._send(SetExcitation(s.excitation_amplitude_v, s.excitation_frequency_hz))
        if s.autostart:
            ok &= self._send(StreamControl(1, s.rate_sps))
        self._configured = ok

    def keepalive(self) -> None:
        self._keepalive_counter = (self._keepalive_counter + 1) & 0xFF
        self._send(KeepAlive(self._keepalive_counter))

    def drive_off(self) -> bool:
        return self._send(SetDrive(int(DriveMode.OFF), 0.0, 0.0))

    # ------------------------------------------------------------ what the board will do
    def _expect_fresh(self, accepted_ns: int) -> bool:
        return self.status is None or self.status_ns < accepted_ns + EXPECT_HOLD_NS

    def expected_stream(self) -> tuple[bool | None, int]:
        """(streaming, stream rate) once the commands accepted so far are applied.

        ``streaming`` is ``None`` where the last STATUS cannot say (fault, booting: STATUS then
        reports the state, not whether the stream is on).
        """
        e = self._expect_stream
        if e is not None and self._expect_fresh(e[2]):
            return e[0], e[1]
        st = self.status
        streaming = None
        if st is not None and st.state in (BoardState.IDLE, BoardState.STREAMING):
            streaming = st.state == BoardState.STREAMING
        return streaming, self.stream_rate_sps

    def expected_excitation_hz(self) -> int:
        e = self._expect_exc_hz
        if e is not None and self._expect_fresh(e[1]):
            return e[0]
        return self.excitation_frequency_hz

    def note_accepted(self, msgs: list, now_ns: int) -> None:
        """A controller command was accepted: later commands are checked against its effect."""
        for m in msgs:
            if isinstance(m, StreamControl):
                rate = int(m.stream_rate_sps) or self.expected_stream()[1]
                self._expect_stream = (bool(m.stream_action), rate, now_ns)
            elif isinstance(m, SetExcitation):
                self._expect_exc_hz = (int(m.exc_frequency_hz), now_ns)

    def send_commands(self, msgs: list) -> None:
        """Forward validated controller commands; leaves the watchdog state first if needed."""
        if self.status is not None and self.status.state == BoardState.WATCHDOG_TIMEOUT:
            self._send(ClearFaults(FaultCode.WATCHDOG_TIMEOUT.bit))
        for m in msgs:
            self._send(m)

    def send_command(self, msg) -> bool:
        """Send one command as it is (the calibration writer's frames); counted like every command."""
        return self._send(msg)

    def _send(self, msg) -> bool:
        ok = self.send(msg)
        if ok:
            self.counters.commands_sent += 1
        else:
            self.counters.send_errors += 1
        return ok

    # ------------------------------------------------------------ health
    def calibration_status(self) -> dict | None:
        """``{"source", "usable", "error"}`` of this board's calibration; None before INFO."""
        if self.pipeline is not None:
            status = getattr(self.pipeline, "calibration_status", None)
            return dict(status) if isinstance(status, dict) else None
        if self.pipeline_error is not None:
            return {"source": None, "usable": False, "error": self.pipeline_error}
        return None

    def health(self) -> dict:
        c = self.counters
        t = self.tracker.counters
        st = self.status
        now_ns = self.last_frame_ns
        conflict = self.conflict_active(now_ns)
        cf = self.conflict
        return {
            "board": self.name,
            "channel": self.channel,
            "node": self.node,
            "serial": self.serial,
            "online": self.online,
            "state": BoardState(st.state).name.lower() if st is not None and st.state in iter(BoardState) else None,
            "faults": (fault_names(st.fault_bits) if st is not None else []) + (["node_conflict"] if conflict else []),
            "node_conflict": {
                "active": conflict,
                "events": cf.events if cf else 0,
                "reasons": sorted(cf.reasons) if cf else [],
                "serials": sorted(cf.serials) if cf else [],
                "boot_ids": sorted(cf.boot_ids) if cf else [],
                "since_ns": cf.first_ns if conflict else None,
            },
            # Any latched fault (the watchdog's included) holds the DC drive at zero until cleared.
            "drive_forced_off": bool(st is not None and st.state in (BoardState.FAULT, BoardState.WATCHDOG_TIMEOUT)),
            "watchdog": {
                "timeout_ms": st.watchdog_timeout_ms if st is not None else None,
                "expired": bool(st is not None and st.fault_bits & _WD_BIT),
                "events": c.watchdog_events,
                "keepalive": self.keepalive_active,
            },
            "frames": {
                "samples": c.samples_frames,
                "status": c.status_frames,
                "fault": c.fault_frames,
                "decode_errors": c.decode_errors,
                "classic_frames": c.classic_frames,
            },
            # duplicates/late are the older names of repeated_frames/late_frames, kept for readers.
            "stream": {
                "gaps": t.gaps,
                "lost_frames": t.lost_frames,
                "duplicates": t.duplicates,
                "late": t.late,
                "resets": t.resets,
                "seq_mismatch": t.seq_mismatch,
                "repeated_frames": t.duplicates,
                "late_frames": t.late,
                "implausible_frames": t.implausible_frames,
                "interleavings": t.interleavings,
                "boot_id_flaps": c.boot_id_flaps,
                "implausible_status": c.implausible_status,
            },
            "info_requests": c.info_requests,
            "liveliness_changes": self.liveliness_changes,
            "estimates": c.estimates,
            "invalid_estimates": c.invalid_estimates,
            "calibration": self.calibration_status(),
            "commands": {
                "sent": c.commands_sent,
                "send_errors": c.send_errors,
                "rejected": c.commands_rejected,
                "board_rejected": st.cmd_rejected if st is not None else 0,
                **self.command_stats.as_dict(),
                "board_tx_overruns": st.tx_overruns if st is not None else 0,
            },
        }
