"""The board's outgoing stream: decimation to the stream rate, and the frames a board sends.

The acquisition chain the firmware (:mod:`solenoid_sim.firmware`) feeds: the stream-rate rules,
the linear-phase anti-alias FIR and its streaming polyphase :class:`Decimator` (whose group delay
is removed from the sample index), and the :class:`StreamEncoder`, which turns what the firmware
produces into protocol v1 frames built with :mod:`solenoid_protocol.codec`: SAMPLES (re-quantised
codes, 20 per frame, ``seq`` and ``sample_index``, encoded many at once), STATUS and INFO (from the
firmware's registers and the :class:`~solenoid_sim.spec.BoardSpec`) and FAULT. It also holds the
ground truth picked at the stream rate (:func:`pick_truth`), which leaves the simulator beside the
frames. Nothing here touches a bus: the runner pops the frames and reports their fate.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import numpy as np

from solenoid_protocol import codec
from solenoid_protocol.codec import (
    ADC_CODE_MAX,
    CAL_MODEL_QUADRATIC,
    SAMPLES_INDEX_MODULO,
    SAMPLES_PER_FRAME,
    FaultCode,
    InfoPage,
    MessageType,
)

from .spec import FIRMWARE_VERSION

if TYPE_CHECKING:
    from .firmware import Firmware

__all__ = [
    "MAX_FRAME_RATE_HZ",
    "MIN_STREAM_RATE_SPS",
    "PASSBAND_FRACTION",
    "STOPBAND_ATTENUATION_DB",
    "MIN_SAMPLES_PER_CYCLE",
    "allowed_stream_rates",
    "check_stream_rate",
    "design_decimation_filter",
    "Decimator",
    "SamplesOut",
    "TruthChunk",
    "TRUTH_NAMES",
    "pick_truth",
    "info_pages",
    "status_message",
    "StreamEncoder",
]

#: SAMPLES frames per second one board may send: a 64-byte frame takes 168 µs on a 1/5 Mbit/s
#: CAN FD bus (PROTOCOL.md section 5), so 5000 frames/s (100 kS/s) is 84 % of such a bus.
MAX_FRAME_RATE_HZ = 5000
MIN_STREAM_RATE_SPS = 1000
#: The FIR passes up to PASSBAND_FRACTION * fs and stops from the new Nyquist fs/2 on. fs/4 is the
#: highest carrier a stream rate allows (N >= 4 samples per cycle); at 20 kS/s that keeps the
#: carrier and the harmonics the host fits (1-3 kHz) in the passband. A wider passband costs group
#: delay, which every sample waits for before it can be sent: 0.93 ms at 0.4 fs, 0.37 ms at 0.25 fs.
PASSBAND_FRACTION = 0.25
STOPBAND_ATTENUATION_DB = 62.0
#: The excitation needs at least this many stream samples per carrier cycle.
MIN_SAMPLES_PER_CYCLE = 4


# --------------------------------------------------------------------------- stream rates and FIR
def allowed_stream_rates(adc_rate_sps: int, exc_frequency_hz: int) -> list[int]:
    """Stream rates the board accepts with a given excitation frequency (ascending).

    A rate is ``adc_rate_sps / D`` for an integer ``D`` such that the rate is an integer multiple
    of 10 S/s (STATUS reports it in 10 S/s steps), a whole number N >= 4 of samples spans one
    carrier cycle (so the carrier lies inside the FIR passband, 0.25 fs), and ``rate / 20``
    frames per second fit (:data:`MAX_FRAME_RATE_HZ`).
    """
    return [
        adc_rate_sps // d
        for d in range(adc_rate_sps // MIN_STREAM_RATE_SPS, 0, -1)
        if check_stream_rate(adc_rate_sps // d, adc_rate_sps, exc_frequency_hz) is None and adc_rate_sps % d == 0
    ]


def check_stream_rate(rate_sps: int, adc_rate_sps: int, exc_frequency_hz: int) -> str | None:
    """``None`` if ``rate_sps`` is allowed, else the reason it is not."""
    if rate_sps < MIN_STREAM_RATE_SPS:
        return f"stream rate {rate_sps} S/s below the minimum {MIN_STREAM_RATE_SPS} S/s"
    if adc_rate_sps % rate_sps:
        return f"stream rate {rate_sps} S/s does not divide the ADC rate {adc_rate_sps} S/s"
    if rate_sps % 10:
        return f"stream rate {rate_sps} S/s is not a multiple of 10 S/s"
    if rate_sps > MAX_FRAME_RATE_HZ * SAMPLES_PER_FRAME:
        return f"stream rate {rate_sps} S/s needs more than {MAX_FRAME_RATE_HZ} frames/s"
    if exc_frequency_hz > 0 and rate_sps % exc_frequency_hz:
        return f"stream rate {rate_sps} S/s is not a multiple of the excitation {exc_frequency_hz} Hz"
    if rate_sps < MIN_SAMPLES_PER_CYCLE * exc_frequency_hz:
        return (
            f"stream rate {rate_sps} S/s gives fewer than {MIN_SAMPLES_PER_CYCLE} samples per "
            f"{exc_frequency_hz} Hz carrier cycle"
        )
    return None


@lru_cache(maxsize=32)
def design_decimation_filter(decimation: int, adc_rate_sps: int) -> np.ndarray:
    """Linear-phase (odd length, symmetric) anti-alias FIR for decimating by ``decimation``.

    Kaiser-window design: passband to ``PASSBAND_FRACTION * fs_out``, at least
    ``STOPBAND_ATTENUATION_DB`` (>= 60 dB) from ``fs_out / 2`` on, unit DC gain. Its group delay is
    ``(len - 1) / 2`` ADC ticks, an integer, so it can be removed from the sample index exactly.
    For 20 kS/s from 200 kS/s: 5 kHz passband, 10 kHz stopband edge, ~150 taps (0.37 ms delay).
    """
    if decimation < 1:
        raise ValueError(f"decimation must be >= 1, got {decimation}")
    if decimation == 1:
        return np.ones(1)
    import scipy.signal

    fs_out = adc_rate_sps / decimation
    width = (0.5 - PASSBAND_FRACTION) * fs_out
    n_taps, beta = scipy.signal.kaiserord(STOPBAND_ATTENUATION_DB, width / (0.5 * adc_rate_sps))
    n_taps |= 1
    taps = scipy.signal.firwin(n_taps, (0.5 + PASSBAND_FRACTION) / 2 * fs_out, window=("kaiser", beta), fs=adc_rate_sps)
    return taps / taps.sum()


class Decimator:
    """Streaming polyphase FIR decimator for the two ADC channels, index-is-instant.

    Output sample ``k`` is the filter centred on ADC tick ``k * decimation``: the FIR's group delay
    is compensated by look-ahead, so sample ``k`` exists only once tick ``k * D + half`` has been
    appended. Input history before the first tick is the first sample repeated (the ADC's value at
    power-up). Codes go into one preallocated buffer; each :meth:`process` is one strided window
    view (stride ``D``: the polyphase decomposition) and one matrix-vector product.
    """

    def __init__(self, decimation: int, adc_rate_sps: int, capacity: int = 1 << 15):
        self._buf: np.ndarray | None = None  # (2, capacity) float64 codes, column 0 = tick self._t0
        self._t0 = 0
        self._n = 0  # columns in use
        self._capacity = int(capacity)
        self.next_k = 0
        self.set_decimation(decimation, adc_rate_sps)

    @property
    def half(self) -> int:
        return (self.taps.size - 1) // 2

    @property
    def end_tick(self) -> int:
        """One past the newest tick held."""
        return self._t0 + self._n

    def set_decimation(self, decimation: int, adc_rate_sps: int) -> None:
        """Switch rate; the next sample is the first new-rate instant the kept history allows."""
        old_t = self.next_k * getattr(self, "decimation", decimation)
        self.decimation = int(decimation)
        self.taps = design_decimation_filter(self.decimation, int(adc_rate_sps))
        self.next_k = -(-old_t // self.decimation)
        if self._buf is not None:
            self.next_k = max(self.next_k, -(-(self._t0 + self.half) // self.decimation))

    def append(self, v_codes: np.ndarray, i_codes: np.ndarray, t0_tick: int) -> None:
        """Append one block of ADC codes starting at tick ``t0_tick`` (contiguous with the last)."""
        n = v_codes.shape[0]
        if self._buf is None:
            h = self.half
            self._buf = np.empty((2, max(self._capacity, 4 * (2 * h + n))))
            self._buf[0, :h] = v_codes[0]
            self._buf[1, :h] = i_codes[0]
            self._t0, self._n = t0_tick - h, h
        if t0_tick != self._t0 + self._n:
            raise ValueError(f"non-contiguous append at tick {t0_tick}, expected {self._t0 + self._n}")
        if self._n + n > self._buf.shape[1]:
            self._compact(n)
        self._buf[0, self._n : self._n + n] = v_codes
        self._buf[1, self._n : self._n + n] = i_codes
        self._n += n

    def recent(self, n: int) -> np.ndarray:
        """View of the last ``n`` ticks appended, ``(2, n)`` float codes."""
        return self._buf[:, self._n - n : self._n]

    def process(self, compute: bool = True) -> tuple[int, np.ndarray | None]:
        """Samples made final by the ticks appended so far: ``(k0, out)``, ``out`` ``(2, m)`` float
        code values of samples ``k0 ..`` (``None`` if not ``compute``: they are skipped, not delayed)."""
        h, d = self.half, self.decimation
        k0 = self.next_k
        m = max(0, (self._t0 + self._n - 1 - h) // d + 1 - k0)  # samples k with k*d + h < end
        self.next_k = k0 + m
        if not compute:
            return k0, None
        if not m:
            return k0, np.empty((2, 0))
        buf = self._buf
        s0, s1 = buf.strides
        # The polyphase window view: row j of channel c is buf[c, (k0 + j) * d - h:][:taps] (no copy).
        windows = np.ndarray(
            (2, m, self.taps.size),
            dtype=buf.dtype,
            buffer=buf,
            offset=(k0 * d - h - self._t0) * s1,
            strides=(s0, s1 * d, s1),
        )
        return k0, np.dot(windows, self.taps)

    def push(self, codes: np.ndarray, t0_tick: int, compute: bool = True) -> tuple[int, np.ndarray | None]:
        """:meth:`append` codes ``(2, n)`` then :meth:`process`."""
        self.append(codes[0], codes[1], t0_tick)
        return self.process(compute)

    def _compact(self, incoming: int) -> None:
        keep = max(0, min(self.next_k * self.decimation - self.half - self._t0, self._n))
        rest = self._n - keep
        if rest + incoming > self._buf.shape[1]:
            grown = np.empty((2, 2 * (rest + incoming)))
            grown[:, :rest] = self._buf[:, keep : self._n]
            self._buf = grown
        else:
            self._buf[:, :rest] = self._buf[:, keep : self._n]
        self._t0 += keep
        self._n = rest


# --------------------------------------------------------------------------- what leaves the board
@dataclass(frozen=True)
class SamplesOut:
    """``n`` SAMPLES frames of one board before encoding: ``seq``, ``sample_index`` ``(n,)``,
    ``v_codes``, ``i_codes`` ``(n, 20)``."""

    seq: np.ndarray
    sample_index: np.ndarray
    v_codes: np.ndarray
    i_codes: np.ndarray

    def __len__(self) -> int:
        return int(self.seq.shape[0])

    def encode(self) -> np.ndarray:
        """``(n, 64)`` payloads (:func:`solenoid_protocol.codec.encode_samples_batch`)."""
        return codec.encode_samples_batch(self.seq, self.sample_index, self.v_codes, self.i_codes)

    @staticmethod
    def concat(parts: list[SamplesOut]) -> SamplesOut:
        return SamplesOut(
            np.concatenate([p.seq for p in parts]),
            np.concatenate([p.sample_index for p in parts]),
            np.concatenate([p.v_codes for p in parts]),
            np.concatenate([p.i_codes for p in parts]),
        )


@dataclass(frozen=True)
class TruthChunk:
    """Ground truth at the stream rate: sample ``k0 + j`` is the state at ADC tick ``(k0 + j) * D``.

    ``array``, when given, is a ``(rows, n)`` array whose rows ``data``'s values are: field ``j``
    of ``data`` is row ``array_rows[j]`` (default ``j``). The runner joins chunks with one
    concatenation instead of one per field.
    """

    k0: int
    decimation: int
    data: dict[str, np.ndarray]
    array: np.ndarray | None = None
    array_rows: tuple[int, ...] | None = None

    def __len__(self) -> int:
        if self.array is not None:
            return int(self.array.shape[1])
        return len(next(iter(self.data.values()))) if self.data else 0


TRUTH_NAMES = (
    "position_m",
    "velocity_m_s",
    "force_ext_n",
    "force_mag_n",
    "current_a",
    "inductance_h",
    "temperature_c",
)  # = solenoid_protocol.payloads.TRUTH_FIELDS


def truth_field(truth: Any, name: str) -> np.ndarray | None:
    """One truth array of a hardware block (a dict or an object with attributes), or ``None``."""
    if type(truth) is dict:
        return truth.get(name)
    if truth is None:
        return None
    return getattr(truth, name, None)


def pick_truth(t0: int, end_tick: int, decimation: int, blocks: list) -> TruthChunk | None:
    """Ground truth at the stream rate from hardware ``blocks`` covering ticks ``t0 .. end_tick``:
    sample ``k`` is the state at tick ``k * decimation`` (``None``: no such tick, or no truth)."""
    if blocks[0].truth is None:
        return None
    d = decimation
    k_first = -(-t0 // d)
    if k_first * d >= end_tick:
        return None
    # The blocks of one pass come from one hardware: the plant's all have their kernel rows.
    if getattr(blocks[0], "rows", None) is not None and getattr(blocks[-1], "rows", None) is not None:
        return _pick_rows(t0, k_first, d, blocks)
    names = [n for n in TRUTH_NAMES if truth_field(blocks[0].truth, n) is not None]
    picked: dict[str, list] = {n: [] for n in names}
    start = t0
    for blk in blocks:
        truth = blk.truth
        n = blk.i_codes.shape[0]
        first = (-start) % d  # offset of the first tick k*d in this block
        if first < n:
            for name in names:
                picked[name].append(truth_field(truth, name)[first::d])
        start += n
    data = {n: (parts[0] if len(parts) == 1 else np.concatenate(parts)) for n, parts in picked.items()}
    return TruthChunk(k_first, d, data)


@lru_cache(maxsize=8)
def _truth_row_index(row_names: tuple[str, ...]) -> np.ndarray:
    """Rows of a block's ``rows`` (named ``row_names``) holding :data:`TRUTH_NAMES`, in order."""
    return np.array([row_names.index(n) for n in TRUTH_NAMES])


def _pick_rows(t0: int, k_first: int, d: int, blocks: list) -> TruthChunk:
    """:func:`pick_truth` for the plant's blocks: a strided view of the kernel output's first rows
    per block, no copy (the same float64 values as field by field, at a fraction of the calls)."""
    index = _truth_row_index(type(blocks[0]).ROW_NAMES)
    span = int(index.max()) + 1
    parts = []
    start = t0
    for blk in blocks:
        rows = blk.rows
        first = (-start) % d
        if first < rows.shape[1]:
            parts.append(rows[:span, first::d])
        start += rows.shape[1]
    arr = parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)
    at = tuple(int(i) for i in index)
    return TruthChunk(k_first, d, {name: arr[i] for name, i in zip(TRUTH_NAMES, at)}, arr, at)


# --------------------------------------------------------------------------- STATUS and INFO
def status_message(fw: Firmware, heartbeat_seq: int, tx_overruns: int) -> codec.Status:
    """STATUS from the firmware's registers: what is in effect, each value inside its field's range.

    ``voltage_setpoint_v`` is the commanded voltage, the current loop's output, or a ramp's value.
    """
    if fw.ramping:
        v_sp = fw.dc_output_v
    elif fw.drive_mode is codec.DriveMode.VOLTAGE:
        v_sp = fw.voltage_setpoint_v
    elif fw.drive_mode is codec.DriveMode.CURRENT:
        v_sp = fw.loop_output_v
    else:
        v_sp = 0.0
    return codec.Status(
        protocol_version=codec.PROTOCOL_VERSION,
        state=int(fw.state),
        drive_mode=int(fw.drive_mode),
        fault_bits=fw.fault_bits,
        voltage_setpoint_v=_clamp(round(v_sp, 3), -32.768, 32.767),
        current_setpoint_a=_clamp(fw.current_setpoint_a, -0.65536, 0.65534),
        exc_amplitude_v=fw.exc_amplitude_v,
        exc_frequency_hz=fw.exc_frequency_hz,
        stream_rate_sps=fw.stream_rate_sps,
        board_temperature_c=_clamp(round(fw.board_temperature_c, 2), -327.68, 327.67),
        tx_overruns=tx_overruns,
        cmd_accepted=fw.cmd_accepted,
        cmd_rejected=fw.cmd_rejected,
        last_reject_code=int(fw.last_reject_code),
        boot_id=fw.boot_id,
        sample_counter=fw.sample_counter & 0xFFFFFFFF,
        watchdog_timeout_ms=fw.watchdog_timeout_ms,
        heartbeat_seq=heartbeat_seq,
    )


def info_pages(fw: Firmware) -> list[codec.InfoPageMsg]:
    """The INFO record (identity, scaling, stored calibration) of a board as configured now."""
    s = fw.spec
    adc_rate = int(s.adc_rate_sps)
    ident = codec.InfoIdentity(
        n_pages=len(InfoPage),
        info_protocol_version=codec.PROTOCOL_VERSION,
        fw_major=FIRMWARE_VERSION[0],
        fw_minor=FIRMWARE_VERSION[1],
        fw_patch=FIRMWARE_VERSION[2],
        adc_bits=s.adc_bits,
        samples_per_frame=SAMPLES_PER_FRAME,
        serial_number=fw.serial_number,
        adc_rate_sps=adc_rate,
        info_stream_rate_sps=fw.stream_rate_sps,
        info_exc_amplitude_v=fw.exc_amplitude_v,
        info_exc_frequency_hz=float(fw.exc_frequency_hz),
    )
    scaling = codec.InfoScaling(
        voltage_scale_v_per_lsb=s.voltage_scale_v_per_lsb,
        voltage_offset_lsb=s.voltage_offset_lsb,
        current_scale_a_per_lsb=s.current_scale_a_per_lsb,
        current_offset_lsb=s.current_offset_lsb,
        voltage_limit_v=s.voltage_limit_v,
        current_limit_a=s.current_limit_a,
        dac_period_s=s.dac_period_s,
        # The sample index is compensated for the FIR's group delay, so a sample is final (and
        # its frame can go) that long after the instant it describes.
        sample_latency_s=fw.decimator.half / adc_rate,
    )
    cal_fields = {f.name for f in dataclasses.fields(codec.InfoCalibration)}
    cal = {k: v for k, v in s.calibration.items() if k in cal_fields}
    cal["cal_model"] = int(cal.get("cal_model", CAL_MODEL_QUADRATIC))
    missing = cal_fields - cal.keys()
    if missing:
        raise ValueError(f"stored calibration lacks {sorted(missing)}")
    # Pages 3 and 4: the stored calibration record (PROTOCOL.md 4.7); page 3 alone says "none".
    return [ident, scaling, codec.InfoCalibration(**cal), *fw.cal_store.info_pages()]


# --------------------------------------------------------------------------- the encoder
class StreamEncoder:
    """One board's outgoing frames and their counters, before any bus.

    Low-rate frames (FAULT, INFO, STATUS) are encoded at once and queued in order; SAMPLES are
    framed as the decimator makes samples final and encoded later, all boards' at once, by the
    runner (:meth:`pop_samples`) or here (:meth:`pop_tx`). A frame only ever holds samples of one
    stream run: :meth:`restart_framing` drops a partial frame when the rate changes or streaming
    restarts. ``frames_sent`` and ``tx_overruns`` count what the runner reports.
    """

    def __init__(self, node_id: int):
        self.node_id = int(node_id)
        self._ids = {t: codec.make_arbitration_id(t, self.node_id) for t in MessageType}  # validates node_id
        self._tx: list[tuple[int, bytes]] = []
        self._samples: list[SamplesOut] = []
        self.truth: list[TruthChunk] = []
        #: SAMPLES ``seq`` of the next frame (mod 256).
        self.seq = 0
        self._pend_k0 = 0
        self._pend = np.empty((2, 0))
        self.heartbeat_seq = 0
        self.tx_overruns = 0
        self.frames_sent = 0

    @property
    def samples_id(self) -> int:
        """Arbitration id of this board's SAMPLES frames."""
        return self._ids[MessageType.SAMPLES]

    # ------------------------------------------------------------------ frames in
    def send(self, msg: Any) -> None:
        """Queue one low-rate message (FAULT, INFO page)."""
        self._tx.append(codec.encode(msg, self.node_id))

    def send_fault(self, code: FaultCode, active: bool, fault_bits: int, sample_counter: int) -> None:
        self.send(codec.Fault(int(code), int(active), fault_bits, sample_counter & 0xFFFFFFFF))

    def send_status(self, fw: Firmware) -> None:
        """Queue STATUS (:func:`status_message`); every STATUS sent advances ``heartbeat_seq``."""
        self._tx.append(codec.encode(status_message(fw, self.heartbeat_seq, self.tx_overruns), self.node_id))
        self.heartbeat_seq = (self.heartbeat_seq + 1) & 0xFF

    def send_info(self, pages: list) -> None:
        for page in pages:
            self.send(page)

    def restart_framing(self) -> None:
        """Drop a partial SAMPLES frame: the next frame starts at the next sample made final."""
        self._pend = np.empty((2, 0))

    def next_frame_start(self, next_k: int) -> int:
        """Index of the first sample of the next SAMPLES frame, ``next_k`` being the decimator's
        next sample: the partial frame's first, else (none pending) ``next_k``."""
        return self._pend_k0 if self._pend.shape[1] else int(next_k)

    def push_samples(self, k0: int, out: np.ndarray) -> None:
        """Re-quantise samples ``k0 ..`` (``(2, m)`` float codes) to ADC codes and queue whole
        frames (encoded later, many at once); the rest waits for the next samples."""
        np.rint(out, out=out)
        np.minimum(np.maximum(out, 0.0, out=out), float(ADC_CODE_MAX), out=out)  # the ADC's code range
        q = out.astype(np.uint16)
        if self._pend.shape[1] and self._pend_k0 + self._pend.shape[1] == k0:
            q = np.concatenate((self._pend, q), axis=1)
            k0 = self._pend_k0
        n_frames = q.shape[1] // SAMPLES_PER_FRAME
        if n_frames:
            used = n_frames * SAMPLES_PER_FRAME
            block = q[:, :used].reshape(2, n_frames, SAMPLES_PER_FRAME)
            seq = (self.seq + np.arange(n_frames)) & 0xFF
            index = (k0 + SAMPLES_PER_FRAME * np.arange(n_frames)) % SAMPLES_INDEX_MODULO
            self._samples.append(SamplesOut(seq, index, block[0], block[1]))
            self.seq = (self.seq + n_frames) & 0xFF
        self._pend = q[:, n_frames * SAMPLES_PER_FRAME :]
        self._pend_k0 = k0 + n_frames * SAMPLES_PER_FRAME

    # ------------------------------------------------------------------ frames out
    def pop_tx(self) -> list[tuple[int, bytes]]:
        """Frames to send as ``(arbitration_id, payload)``: FAULT/INFO/STATUS, then SAMPLES."""
        out, self._tx = self._tx, []
        samples = self.pop_samples()
        if samples is not None:
            arb = self._ids[MessageType.SAMPLES]
            out.extend((arb, row.tobytes()) for row in samples.encode())
        return out

    def pop_low_rate_tx(self) -> list[tuple[int, bytes]]:
        """FAULT/INFO/STATUS frames only (the runner encodes all boards' SAMPLES in one batch)."""
        out, self._tx = self._tx, []
        return out

    def pop_samples(self) -> SamplesOut | None:
        """SAMPLES frames produced since the last call, not yet encoded (``None``: none)."""
        if not self._samples:
            return None
        out = self._samples[0] if len(self._samples) == 1 else SamplesOut.concat(self._samples)
        self._samples = []
        return out

    def pop_truth(self) -> list[TruthChunk]:
        out, self.truth = self.truth, []
        return out

    def note_samples_sent(self, sent: int, dropped: int) -> None:
        """The runner reports a batch of this board's SAMPLES frames: sent, and dropped (overruns)."""
        self.frames_sent += sent
        self.tx_overruns = (self.tx_overruns + dropped) & 0xFFFF

    def note_tx_result(self, arbitration_id: int, sent: bool) -> None:
        """The runner reports each frame's fate; dropped SAMPLES count as ``tx_overruns``."""
        if sent:
            self.frames_sent += 1
        elif arbitration_id & ~0x1F == MessageType.SAMPLES:
            self.tx_overruns = (self.tx_overruns + 1) & 0xFFFF


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x
