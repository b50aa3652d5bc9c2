"""Per-board SAMPLES bookkeeping: sample-index unwrapping, gaps, duplicates, resets, clock mapping.

Pure logic, no I/O: :class:`SampleTracker` turns the 24-bit ``sample_index`` of
each SAMPLES frame into an absolute (64-bit) index and classifies the frame:

* ``ok``          -- the next expected frame;
* ``gap``         -- frames were lost (the index jumped forward by no more than the time since
                     the last frame explains, and ``seq`` agrees); counted, and the demodulator
                     is told so that it resumes on the carrier phase (phase is a function of the
                     absolute index, so it survives);
* ``duplicate``   -- a frame seen before (same index: repeated or replayed); dropped;
* ``late``        -- an older frame arriving out of order, within the reorder window of delay
                     (how far behind it is plus the time since the newest frame); dropped (the
                     window it belonged to was already closed as a gap);
* ``implausible`` -- fits neither: held as a candidate and dropped until confirmed;
* ``reset``       -- a run of consistent candidates confirmed while the stream was silent (the
                     board restarted); the pipeline restarts from this frame;
* ``conflict``    -- such a run confirmed while the stream went on: a second sender on the
                     same identifier. The stream is kept; the caller flags its estimates.

Counters count events: one corrupt frame moves each of them by at most one.

:class:`ClockMapper` maps board sample indices onto the host clock with a
minimum-delay filter: every frame's arrival time bounds the instant of its last
sample from above, so the lower envelope of ``arrival - index * dt`` is the
offset plus the smallest transport delay. The envelope is kept per time slot
(so it follows drift between the board's crystal and the host clock) and a
line fitted through the slot minima gives offset and rate. The slots kept span the mapping's
window (``[clock] window_s``, :meth:`ClockMapper.for_window`).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field

import numpy as np

# The SAMPLES layout comes from the DBC (solenoid_protocol.SAMPLES_PER_FRAME, SAMPLES_INDEX_MODULO);
# this pure module does not load the codec (cantools pulls in python-can), so the runtime passes
# the DBC's values in (runtime/session.py) and tests/architecture checks these defaults equal them.
V1_SAMPLES_PER_FRAME = 20
V1_INDEX_MODULO = 1 << 24

OK, GAP, DUPLICATE, LATE, RESET, FIRST = "ok", "gap", "duplicate", "late", "reset", "first"
#: ClockMapper: one minimum per slot; a drift needs a line through at least three of them.
CLOCK_SLOT_S = 0.25
CLOCK_MIN_SLOTS = 3
CLOCK_MIN_WINDOW_S = CLOCK_MIN_SLOTS * CLOCK_SLOT_S

IMPLAUSIBLE = "implausible"  # does not fit the stream; held as a candidate, dropped
CONFLICT = "conflict"  # a second stream interleaves with this one on the same identifier


@dataclass
class TrackerCounters:
    """Events, never index deltas: a single corrupt frame moves each counter by at most one."""

    frames: int = 0
    lost_frames: int = 0  # frames lost in confirmed gaps (bounded by elapsed time x frame rate)
    gaps: int = 0
    duplicates: int = 0  # repeated frames (same index seen again)
    late: int = 0
    resets: int = 0  # confirmed restarts of the stream
    seq_mismatch: int = 0
    implausible_frames: int = 0  # frames that fitted neither the stream nor a confirmed jump
    interleavings: int = 0  # a second consistent stream confirmed beside this one


@dataclass
class _Candidate:
    """A run of mutually consistent frames that does not fit the stream (yet)."""

    next_index24: int
    next_seq: int
    first_index24: int
    count: int
    accepted_at: int  # the stream's accepted-frame count when this run began


@dataclass
class SampleTracker:
    """Unwraps 24-bit sample indices of one board's SAMPLES stream, and refuses implausible ones.

    A frame that fits the stream (the next index, a repeat, a late frame, or a forward gap that the
    time since the last accepted frame can explain, with ``seq`` advanced to match) is classified at
    once. Any other frame (a jump back, or forward further than time allows: what a corrupt or
    foreign frame looks like) is held as a *candidate*: only ``confirm_frames`` consecutive mutually
    consistent frames (index +20, seq +1) confirm a jump, and only if the stream itself fell silent
    meanwhile; if the stream kept going, two streams interleave on this identifier and the run is
    reported as a ``CONFLICT`` instead (the stream is kept). Unconfirmed candidates are dropped and
    counted (``implausible_frames``). PROTOCOL.md 4.1, "Plausibility".

    Parameters
    ----------
    samples_per_frame : int
        Sample pairs per SAMPLES frame (20 in protocol v1).
    reset_threshold : int
        Reorder window in samples: a frame whose implied delay (how far behind the stream it is,
        plus the time since the newest accepted frame) exceeds this is not a late frame.
    fs_hz : float
        Stream rate, for the largest gap the elapsed time can explain.
    confirm_frames : int
        Consecutive consistent frames that confirm a jump or a reset.
    """

    samples_per_frame: int = V1_SAMPLES_PER_FRAME
    index_modulo: int = V1_INDEX_MODULO
    reset_threshold: int = 20_000 * 2
    fs_hz: float = 20_000.0
    confirm_frames: int = 3
    max_candidates: int = 4
    next_index: int | None = None  # absolute index expected next
    last_seq: int | None = None
    counters: TrackerCounters = field(default_factory=TrackerCounters)
    _recent: collections.deque = field(default_factory=lambda: collections.deque(maxlen=64))
    _candidates: list = field(default_factory=list)
    _accepted: int = 0  # frames accepted into the stream since it (re)started
    _last_arrival_ns: int | None = None  # arrival of the last accepted frame
    _hint: int | None = None

    @property
    def accepted_frames(self) -> int:
        """Frames taken into the stream since it (re)started (the session's "is it quiet" test)."""
        return self._accepted

    def seed_high_bits(self, sample_counter: int) -> None:
        """Use STATUS.sample_counter (32-bit) to place the first frame in absolute time."""
        if self.next_index is None:
            self._hint = int(sample_counter)

    def classify(self, seq: int, index24: int, arrival_ns: int | None = None) -> tuple[str, int]:
        """(verdict, absolute index of the frame's first sample).

        ``arrival_ns`` (host time of arrival) bounds how far forward a gap may go; without it
        any forward jump within half the index range counts as explainable (the old rule).
        """
        c = self.counters
        c.frames += 1
        seq &= 0xFF
        index24 = int(index24)
        if self.next_index is None:
            hint = self._hint
            absolute = self._unwrap_near(index24, hint) if hint is not None else index24
            if hint is not None and abs(absolute - hint) > self.reset_threshold:
                # STATUS says where the stream is; a first frame far from it is not believed alone.
                return self._candidate(seq, index24, arrival_ns)
            self._accept(seq, absolute, arrival_ns)
            return FIRST, absolute
        absolute = self._unwrap_near(index24, self.next_index)
        delta = absolute - self.next_index
        if delta == 0:
            if self.last_seq is not None and seq != (self.last_seq + 1) & 0xFF:
                c.seq_mismatch += 1
            self._accept(seq, absolute, arrival_ns)
            return OK, absolute
        if delta < 0:
            if absolute in self._recent:
                c.duplicates += 1
                return DUPLICATE, absolute
            if self._late_plausible(-delta, arrival_ns):
                c.late += 1
                return LATE, absolute
        elif self._gap_plausible(seq, delta, arrival_ns):
            c.gaps += 1
            c.lost_frames += delta // self.samples_per_frame
            self._accept(seq, absolute, arrival_ns)
            return GAP, absolute
        return self._candidate(seq, index24, arrival_ns)

    def _late_plausible(self, behind: int, arrival_ns: int | None) -> bool:
        """A frame ``behind`` samples behind the stream is a late one only if the delay that implies
        is within the reorder window: it was produced ``behind`` samples before the newest accepted
        frame and arrives the time since that one later still. A frame further back than time
        allows is a candidate (a restart, or noise): a board that reboots with the same boot_id (1
        in 256) after a short run starts below the old index, and must not be taken for late
        frames until its index catches up."""
        if behind > self.reset_threshold:
            return False
        if arrival_ns is None or self._last_arrival_ns is None:
            return True
        silent_s = max(0.0, (arrival_ns - self._last_arrival_ns) * 1e-9)
        return behind + silent_s * self.fs_hz <= self.reset_threshold

    def _gap_plausible(self, seq: int, delta: int, arrival_ns: int | None) -> bool:
        spf = self.samples_per_frame
        if delta % spf:
            return False  # inside one stream, frames are 20 samples apart
        lost = delta // spf
        if lost < 256 and self.last_seq is not None and seq != (self.last_seq + lost + 1) & 0xFF:
            return False  # seq counts every frame produced, lost ones included
        if arrival_ns is None or self._last_arrival_ns is None:
            return delta <= self.index_modulo // 2 - self.reset_threshold
        # The board cannot have produced more samples than the time since the last accepted frame
        # allows; arrivals jitter, so allow half as much again and 50 ms of transport delay.
        elapsed_s = max(0.0, (arrival_ns - self._last_arrival_ns) * 1e-9)
        return delta <= (1.5 * elapsed_s + 0.05) * self.fs_hz + spf

    def _candidate(self, seq: int, index24: int, arrival_ns: int | None) -> tuple[str, int]:
        c = self.counters
        m = self.index_modulo
        spf = self.samples_per_frame
        for cand in self._candidates:
            if cand.next_index24 == index24 and cand.next_seq == seq:
                cand.count += 1
                cand.next_index24 = (index24 + spf) % m
                cand.next_seq = (seq + 1) & 0xFF
                if cand.count < self.confirm_frames:
                    c.implausible_frames += 1
                    return IMPLAUSIBLE, index24
                self._candidates.remove(cand)
                if self.next_index is None:  # no stream yet: the run starts it
                    c.implausible_frames -= cand.count - 1
                    hint = self._hint
                    absolute = self._unwrap_near(index24, hint) if hint is not None else index24
                    self._accept(seq, absolute, arrival_ns)
                    return FIRST, absolute
                if self._accepted > cand.accepted_at:
                    # The stream went on while this run grew: two senders share the identifier.
                    c.interleavings += 1
                    c.implausible_frames += 1
                    return CONFLICT, index24
                # The stream fell silent and a consistent run took over: a restart. The run's
                # earlier frames were counted implausible; they are the restart's, not noise.
                c.implausible_frames -= cand.count - 1
                return self._reset(seq, index24, arrival_ns)
        if len(self._candidates) >= self.max_candidates:
            self._candidates.pop(0)
        self._candidates.append(_Candidate((index24 + spf) % m, (seq + 1) & 0xFF, index24, 1, self._accepted))
        c.implausible_frames += 1
        return IMPLAUSIBLE, index24

    def board_reset(self) -> None:
        """A new boot_id was confirmed: the next frame starts a new stream."""
        self.next_index = None
        self.last_seq = None
        self._recent.clear()
        self._candidates.clear()
        self._accepted = 0
        self._last_arrival_ns = None
        self._hint = None

    def _reset(self, seq: int, index24: int, arrival_ns: int | None) -> tuple[str, int]:
        self.counters.resets += 1
        self.board_reset()
        self._accept(seq, index24, arrival_ns)
        return RESET, index24

    def _accept(self, seq: int, absolute: int, arrival_ns: int | None) -> None:
        self.next_index = absolute + self.samples_per_frame
        self.last_seq = seq
        self._recent.append(absolute)
        self._accepted += 1
        if arrival_ns is not None:
            self._last_arrival_ns = int(arrival_ns)

    def _unwrap_near(self, index24: int, reference: int) -> int:
        """The absolute index congruent to ``index24`` (mod 2^24) nearest to ``reference``."""
        m = self.index_modulo
        base = reference - (reference % m)
        cand = base + int(index24)
        if cand - reference > m // 2:
            cand -= m
        elif reference - cand > m // 2:
            cand += m
        if cand < 0:  # before the stream's start: the same residue one period later
            cand += m
        return cand


@dataclass
class ClockMapper:
    """Board sample index -> host time (ns), by a minimum-delay filter on arrival times.

    ``observe(last_index, arrival_ns)`` is called per frame with the index of
    the frame's last sample and the host arrival time. ``to_host_ns(index)``
    returns the host time of the instant that sample describes.

    Model: ``arrival = t0 + index * dt + d`` with transport delay ``d >= d_min``.
    Per slot of ``slot_s`` the minimum of ``arrival - index * dt_nominal`` is
    kept; a least-squares line through the last ``n_slots`` minima gives offset
    and drift. ``fixed_latency_ns`` (a known part of ``d_min``, e.g. the CAN frame
    time) is subtracted.
    """

    fs_hz: float
    fixed_latency_ns: int = 0
    slot_s: float = CLOCK_SLOT_S
    n_slots: int = 8
    _slots: collections.deque = field(default_factory=lambda: collections.deque(maxlen=8))
    _cur_slot: int | None = None
    _cur_min: tuple[int, int] | None = None  # (residual_ns, index)
    _fit: tuple[float, float, int] | None = None  # (offset_ns at ref, drift ns/sample, ref index)

    def __post_init__(self) -> None:
        self._slots = collections.deque(maxlen=self.n_slots)
        self._dt_ns = 1e9 / self.fs_hz
        self._epoch_ns: int | None = None

    @classmethod
    def for_window(cls, fs_hz: float, window_s: float, fixed_latency_ns: int = 0) -> ClockMapper:
        """A mapper whose minima span ``window_s`` (whole slots of :data:`CLOCK_SLOT_S`).

        A longer window averages the drift over more minima but follows a change of the transport
        delay more slowly; 2 s (8 slots) is the default. Fewer than :data:`CLOCK_MIN_SLOTS` slots
        could not fit a drift, so a window shorter than :data:`CLOCK_MIN_WINDOW_S` is refused.
        """
        n_slots = round(float(window_s) / CLOCK_SLOT_S)
        if not math.isfinite(window_s) or n_slots < CLOCK_MIN_SLOTS:
            raise ValueError(
                f"clock window must be >= {CLOCK_MIN_WINDOW_S} s "
                f"({CLOCK_MIN_SLOTS} slots of {CLOCK_SLOT_S} s), got {window_s}"
            )
        return cls(fs_hz=fs_hz, fixed_latency_ns=fixed_latency_ns, slot_s=CLOCK_SLOT_S, n_slots=n_slots)

    def reset(self) -> None:
        self._slots.clear()
        self._cur_slot = None
        self._cur_min = None
        self._fit = None
        self._epoch_ns = None

    def observe(self, last_index: int, arrival_ns: int) -> bool:
        """Add one frame's arrival; True if the mapping changed."""
        # Residuals are kept relative to an integer epoch: a float64 holding 1.8e18 ns would
        # only resolve 256 ns, and replayed and live runs must map to the same nanosecond.
        resid_abs = int(arrival_ns) - int(round(last_index * self._dt_ns))
        if self._epoch_ns is None:
            self._epoch_ns = resid_abs
        resid = resid_abs - self._epoch_ns
        slot = int(last_index * self._dt_ns / (self.slot_s * 1e9))
        if self._cur_slot is None or slot != self._cur_slot:
            if self._cur_min is not None:
                self._slots.append(self._cur_min)
            self._cur_slot = slot
            self._cur_min = (resid, last_index)
        elif resid < self._cur_min[0]:
            self._cur_min = (resid, last_index)
        else:
            return False  # not a new minimum: the fit is unchanged
        before = self._fit
        self._refit()
        return self._fit != before

    def _refit(self) -> None:
        pts = list(self._slots) + ([self._cur_min] if self._cur_min is not None else [])
        if len(pts) < 3:
            # not enough slots to fit a drift: the smallest residual so far
            best = min(pts)
            self._fit = (float(best[0]), 0.0, best[1])
            return
        r = np.array([p[0] for p in pts], dtype=np.float64)
        k = np.array([p[1] for p in pts], dtype=np.float64)
        ref = int(k[-1])
        kk = k - ref
        A = np.vstack([np.ones_like(kk), kk]).T
        (off, drift), *_ = np.linalg.lstsq(A, r, rcond=None)
        # The line must stay a lower envelope: shift it down to the lowest point.
        off += float(np.min(r - (off + drift * kk)))
        # Drift between crystals is tens of ppm; anything larger is noise in the minima.
        drift = float(np.clip(drift, -1e-3 * self._dt_ns, 1e-3 * self._dt_ns))
        self._fit = (off, drift, ref)

    @property
    def ready(self) -> bool:
        return self._fit is not None

    def frozen(self) -> ClockMapper:
        """A copy that keeps today's mapping (for estimates of frames already observed)."""
        return self.frozen_from(self.mapping())

    def mapping(self) -> tuple:
        """Today's mapping as an opaque immutable value (cheap, unlike :meth:`frozen`)."""
        return self._fit, self._epoch_ns

    def frozen_from(self, mapping: tuple) -> ClockMapper:
        """A copy that keeps ``mapping`` (an earlier :meth:`mapping` of this mapper)."""
        c = ClockMapper(
            fs_hz=self.fs_hz, fixed_latency_ns=self.fixed_latency_ns, slot_s=self.slot_s, n_slots=self.n_slots
        )
        c._fit, c._epoch_ns = mapping
        return c

    def to_host_ns(self, index) -> np.ndarray | int:
        """Host CLOCK_REALTIME ns of the instant sample ``index`` describes."""
        if self._fit is None:
            raise RuntimeError("ClockMapper has no observations yet")
        off, drift, ref = self._fit
        if type(index) is float:
            # One instant (the compiled chain's usual frame): the same IEEE operations in Python
            # floats, without numpy's per-call overhead (a few microseconds per record).
            rel_f = index * self._dt_ns + float(off) + float(drift) * (index - ref) - self.fixed_latency_ns
            return self._epoch_ns + int(round(rel_f))
        idx = np.asarray(index, dtype=np.float64)
        rel = idx * self._dt_ns + off + drift * (idx - ref) - self.fixed_latency_ns
        if np.ndim(rel) == 0:
            return self._epoch_ns + int(round(float(rel)))
        return self._epoch_ns + np.round(rel).astype(np.int64)


class SegmentedClock:
    """Several successive mappings of one :class:`ClockMapper`, each for a range of sample indices.

    ``mappings[k]`` (from :meth:`ClockMapper.mapping`) maps the indices below ``bounds[k]`` and
    at or above ``bounds[k - 1]``; the last mapping maps everything from ``bounds[-1]`` on. An
    estimate reported at a window's newest sample is thus mapped exactly as it would have been
    had its window been fed with the frames up to its own, whatever else came in the same batch.
    Only :meth:`to_host_ns` is segmented; any other attribute is the live mapper's.
    """

    def __init__(self, clock: ClockMapper, bounds: list[int], mappings: list[tuple]) -> None:
        if len(mappings) != len(bounds) + 1 or any(b1 <= b0 for b0, b1 in zip(bounds, bounds[1:])):
            raise ValueError("need increasing bounds and one mapping more than bounds")
        self._clock = clock
        self._bounds = list(bounds)
        self._frozen = [clock.frozen_from(m) for m in mappings]

    def __getattr__(self, name):
        return getattr(self._clock, name)

    def to_host_ns(self, index) -> np.ndarray | int:
        idx = np.asarray(index, dtype=np.float64)
        seg = np.searchsorted(np.asarray(self._bounds, dtype=np.float64), idx, side="right")
        if np.ndim(idx) == 0:
            return self._frozen[int(seg)].to_host_ns(index)
        out = np.empty(idx.shape, dtype=np.int64)
        for k in np.unique(seg).tolist():
            sel = seg == k
            out[sel] = self._frozen[k].to_host_ns(idx[sel])
        return out
