"""The board firmware: one simulated solenoid drive board speaking protocol v1.

A :class:`Board` owns one :class:`~solenoid_sim.plant.Hardware` (the coil, amplifier and ADCs) and
does what the firmware of a real board would: it builds the DAC waveform every 20 µs (DC drive plus
the AC excitation, phase-locked to sample index 0), closes the DC current loop once per carrier
cycle, decimates the 200 kS/s ADC samples to the stream rate with a linear-phase FIR whose delay is
removed from the sample index, and produces SAMPLES, STATUS, FAULT and INFO frames; it executes the
commands addressed to it, runs the command watchdog and latches faults. Board time is the ADC tick
count, so everything here is deterministic for a given hardware seed and command sequence.

The board never touches a bus: :meth:`Board.handle_frame` takes received bytes, :meth:`Board.advance`
runs the hardware, and :meth:`Board.pop_tx` hands out the frames to send (``(arbitration_id, payload)``
built with :mod:`solenoid_protocol.codec`). :mod:`solenoid_sim.runner` does the I/O and pacing;
ground truth leaves through :meth:`Board.pop_truth` to :mod:`solenoid_sim.truth`.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import random
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Callable, Optional

import numpy as np

from solenoid_protocol import codec
from solenoid_protocol.codec import (
    ADC_CODE_MAX,
    CAL_MODEL_QUADRATIC,
    INFO_ALL_PAGES,
    SAMPLES_INDEX_MODULO,
    SAMPLES_PER_FRAME,
    BoardState,
    DriveMode,
    FaultCode,
    InfoPage,
    MessageType,
    RejectCode,
)
from solenoid_protocol.errors import DecodeError, FieldRangeError, UnknownFrameError

log = logging.getLogger(__name__)

__all__ = [
    "FIRMWARE_VERSION", "BoardSpec", "BoardSnapshot", "Board", "CurrentLoop", "Decimator",
    "design_decimation_filter", "allowed_stream_rates", "check_stream_rate", "TruthChunk", "SamplesOut",
]

FIRMWARE_VERSION = (1, 0, 0)
#: Heartbeat period (STATUS at 10 Hz), boot duration, watchdog ramp-down of the DC drive.
HEARTBEAT_PERIOD_S = 0.1
BOOT_DURATION_S = 0.05
WATCHDOG_RAMP_S = 0.010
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
#: Board reactions (PROTOCOL.md 4.4). Every fault but the watchdog puts the board in FAULT.
#: These switch the output stage off at once (DC drive and excitation) while latched:
_OUTPUT_OFF_FAULTS = FaultCode.OVER_CURRENT.bit | FaultCode.SUPPLY_LIMIT.bit | FaultCode.INTERNAL.bit
#: These ramp the DC drive to zero (WATCHDOG_RAMP_S) and leave the excitation on:
_RAMP_FAULTS = FaultCode.OVER_TEMPERATURE.bit | FaultCode.ADC_SATURATION.bit | FaultCode.WATCHDOG_TIMEOUT.bit
_FAULT_STATE_FAULTS = 0xFFFF & ~FaultCode.WATCHDOG_TIMEOUT.bit
#: Margin the current loop keeps below the amplifier limit.
LOOP_HEADROOM_V = 0.2
#: The excitation needs at least this many stream samples per carrier cycle.
MIN_SAMPLES_PER_CYCLE = 4
_COMMAND_TYPES = frozenset(t for t in MessageType if t.name.startswith("CMD_"))


# --------------------------------------------------------------------------- stream rates and FIR
def allowed_stream_rates(adc_rate_sps: int, exc_frequency_hz: int) -> list[int]:
    """Stream rates the board accepts with a given excitation frequency (ascending).

    A rate is ``adc_rate_sps / D`` for an integer ``D`` such that the rate is an integer multiple
    of 10 S/s (STATUS reports it in 10 S/s steps), a whole number N >= 4 of samples spans one
    carrier cycle (so the carrier lies inside the FIR passband, 0.25 fs), and ``rate / 20``
    frames per second fit (:data:`MAX_FRAME_RATE_HZ`).
    """
    return [adc_rate_sps // d for d in range(adc_rate_sps // MIN_STREAM_RATE_SPS, 0, -1)
            if check_stream_rate(adc_rate_sps // d, adc_rate_sps, exc_frequency_hz) is None
            and adc_rate_sps % d == 0]


def check_stream_rate(rate_sps: int, adc_rate_sps: int, exc_frequency_hz: int) -> Optional[str]:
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
        return (f"stream rate {rate_sps} S/s gives fewer than {MIN_SAMPLES_PER_CYCLE} samples per "
                f"{exc_frequency_hz} Hz carrier cycle")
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
    import scipy.signal  # noqa: PLC0415 - a heavy import, needed once per rate


    fs_out = adc_rate_sps / decimation
    width = (0.5 - PASSBAND_FRACTION) * fs_out
    n_taps, beta = scipy.signal.kaiserord(STOPBAND_ATTENUATION_DB, width / (0.5 * adc_rate_sps))
    n_taps |= 1
    taps = scipy.signal.firwin(n_taps, (0.5 + PASSBAND_FRACTION) / 2 * fs_out,
                               window=("kaiser", beta), fs=adc_rate_sps)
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
        self._buf: Optional[np.ndarray] = None  # (2, capacity) float64 codes, column 0 = tick self._t0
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
        self._buf[0, self._n:self._n + n] = v_codes
        self._buf[1, self._n:self._n + n] = i_codes
        self._n += n

    def recent(self, n: int) -> np.ndarray:
        """View of the last ``n`` ticks appended, ``(2, n)`` float codes."""
        return self._buf[:, self._n - n:self._n]

    def process(self, compute: bool = True) -> tuple[int, Optional[np.ndarray]]:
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
        windows = np.ndarray((2, m, self.taps.size), dtype=buf.dtype, buffer=buf,
                             offset=(k0 * d - h - self._t0) * s1, strides=(s0, s1 * d, s1))
        return k0, np.dot(windows, self.taps)

    def push(self, codes: np.ndarray, t0_tick: int, compute: bool = True) -> tuple[int, Optional[np.ndarray]]:
        """:meth:`append` codes ``(2, n)`` then :meth:`process`."""
        self.append(codes[0], codes[1], t0_tick)
        return self.process(compute)

    def _compact(self, incoming: int) -> None:
        keep = max(0, min(self.next_k * self.decimation - self.half - self._t0, self._n))
        rest = self._n - keep
        if rest + incoming > self._buf.shape[1]:
            grown = np.empty((2, 2 * (rest + incoming)))
            grown[:, :rest] = self._buf[:, keep:self._n]
            self._buf = grown
        else:
            self._buf[:, :rest] = self._buf[:, keep:self._n]
        self._t0 += keep
        self._n = rest


# --------------------------------------------------------------------------- current loop
@dataclass
class CurrentLoop:
    """I-P regulator of the cycle-averaged coil current, one update per control period.

    The measurement ``y`` is the mean ADC current over the last whole control period (whole carrier
    cycles, so the AC component averages out); the output is the DC voltage held over the next one:
    ``x += Ki (r - y)``, ``u = x - Kp y``. The proportional term acts on the measurement only, so a
    setpoint step does not kick the output (no overshoot). Gains are scaled by the nominal
    resistance and tuned on the discrete model of an R-L coil (20 Ohm, 15 mH, 1 ms period): ~7 ms
    to 2 % without overshoot nominally, at most 0.5 % overshoot for R in 17..24 Ohm and L in
    10..20 mH. Anti-windup: at the supply limit (less the excitation amplitude) the integrator is
    set to the value that gives the limited output (back-calculation).
    """

    r_nominal_ohm: float
    period_s: float
    integrator_v: float = 0.0
    saturated: bool = False

    @property
    def gains(self) -> tuple[float, float]:
        """(Kp in V/A, Ki in V/A per period)."""
        t_ref = 1e-3
        if self.period_s <= t_ref:
            return 0.7 * self.r_nominal_ohm, 0.7 * self.r_nominal_ohm * self.period_s / t_ref
        # Slower carriers: the coil settles within a period; a mostly integral law, softer P.
        return 0.25 * self.r_nominal_ohm * min(1.0, 2e-3 / self.period_s), 0.6 * self.r_nominal_ohm

    def reset(self, output_v: float) -> None:
        """Bumpless start from the DC voltage applied now (the current it drives is ~V/R)."""
        kp, _ = self.gains
        self.integrator_v = float(output_v) * (1.0 + kp / self.r_nominal_ohm)
        self.saturated = False

    def update(self, setpoint_a: float, measured_a: float, limit_v: float) -> float:
        kp, ki = self.gains
        integ = self.integrator_v + ki * (setpoint_a - measured_a)
        u = integ - kp * measured_a
        self.saturated = abs(u) > limit_v
        if self.saturated:
            # Back-calculation: the integrator tracks the limited output, so nothing winds up and
            # the loop leaves the limit as soon as the error changes sign.
            u = limit_v if u > 0 else -limit_v
            integ = u + kp * measured_a
        self.integrator_v = integ
        return u


# --------------------------------------------------------------------------- what a board knows
@dataclass(frozen=True)
class BoardSpec:
    """Board constants: ADC/DAC, limits, thermal model and the stored calibration it reports.

    Built from the profile and hardware by :meth:`from_hardware`; the field names of
    ``calibration`` are those of :class:`solenoid_protocol.codec.InfoCalibration`.
    """

    adc_rate_sps: int
    dac_oversample: int
    adc_bits: int
    voltage_scale_v_per_lsb: float
    voltage_offset_lsb: float
    current_scale_a_per_lsb: float
    current_offset_lsb: float
    supply_v: float  # amplifier rail: |v_dac| beyond it is clipped (SUPPLY_LIMIT)
    voltage_limit_v: float  # largest |DC voltage setpoint| accepted
    current_limit_a: float  # largest |DC current setpoint| accepted
    exc_amplitude_limit_v: float
    over_current_a: float  # |i| trip level (OVER_CURRENT)
    over_temperature_c: float  # board temperature trip level (OVER_TEMPERATURE)
    ambient_c: float
    board_thermal_coupling: float  # board temperature = ambient + coupling * (coil - ambient)
    r_nominal_ohm: float
    serial_base: int
    calibration: dict[str, float] = field(default_factory=dict)

    @property
    def dac_period_s(self) -> float:
        return self.dac_oversample / self.adc_rate_sps

    @classmethod
    def from_hardware(cls, hardware: Any, profile: Any = None) -> "BoardSpec":
        """Read the constants from a ``Hardware`` (and its profile)."""
        spec = getattr(hardware, "board_spec", None)
        if callable(spec):  # test fakes (and any hardware) may describe themselves directly
            return spec()
        return _spec_from_profile(hardware, profile)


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
    def concat(parts: list["SamplesOut"]) -> "SamplesOut":
        return SamplesOut(np.concatenate([p.seq for p in parts]), np.concatenate([p.sample_index for p in parts]),
                          np.concatenate([p.v_codes for p in parts]), np.concatenate([p.i_codes for p in parts]))


@dataclass(frozen=True)
class TruthChunk:
    """Ground truth at the stream rate: sample ``k0 + j`` is the state at ADC tick ``(k0 + j) * D``."""

    k0: int
    decimation: int
    data: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(next(iter(self.data.values()))) if self.data else 0


@dataclass(frozen=True)
class BoardSnapshot:
    """What a test may want to know about a board at one instant (board time ``tick``)."""

    node_id: int
    serial_number: int
    tick: int
    state: BoardState
    fault_bits: int
    drive_mode: DriveMode
    voltage_setpoint_v: float
    current_setpoint_a: float
    dc_output_v: float
    exc_amplitude_v: float
    exc_frequency_hz: int
    stream_rate_sps: int
    streaming: bool
    board_temperature_c: float
    cmd_accepted: int
    cmd_rejected: int
    last_reject_code: RejectCode
    tx_overruns: int
    watchdog_timeout_ms: int
    boot_id: int
    sample_counter: int
    frames_sent: int


_FAULT_ORDER = tuple(FaultCode)


class Board:
    """One board's firmware around one ``Hardware``.

    Parameters
    ----------
    node_id : int
        CAN node id, 0..31.
    hardware : Hardware
        The plant and converters; :meth:`Hardware.step` is driven by this board.
    scenario : Scenario, optional
        External inputs and drive offsets over time (``None``: no external force).
    serial_number : int, optional
        Default ``spec.serial_base + node_id``.
    stream_rate_sps, exc_amplitude_v, exc_frequency_hz, watchdog_timeout_ms
        Power-on defaults (20 kS/s, 3 V, 1 kHz, 500 ms).
    autostream : bool
        Start streaming when boot completes (demos without a host).
    initial_drive : (DriveMode, float), optional
        Drive applied when boot completes, e.g. ``(DriveMode.CURRENT, 0.15)``.
    boot_id : int, optional
        STATUS boot id; random per boot if not given.

    Notes
    -----
    Behaviour follows protocol/PROTOCOL.md section 4, with these choices:

    - Boot lasts 50 ms (commands rejected ``not_allowed_in_state``), then IDLE with the INFO record
      sent once; STATUS every 100 ms of board time and at once on every state change.
    - Excitation ``A sin(2 pi f n T_dac)`` from DAC update 0 = sample 0 (paper Eq. 8), so the phase
      of stream sample ``k`` is ``2 pi (k mod N) / N``, ``N = fs / f``, across rate and frequency
      changes. Voltage mode adds the scenario's offset to ``V_dc``; current mode closes an I-P loop
      on the carrier-cycle mean of the ADC current (:class:`CurrentLoop`).
    - The watchdog (default 500 ms, 0 disables) is armed by the first well-formed command and
      restarted by every well-formed command (accepted or rejected); on expiry the DC drive ramps
      to zero over 10 ms and the state is WATCHDOG_TIMEOUT until CLEAR_FAULTS.
    - Faults latch (one FAULT frame per transition, in code order); every fault but the watchdog's
      is the FAULT state. Over-current, supply limit (amplifier clipping) and internal switch the
      output stage off at once; over-temperature and ADC saturation ramp the DC drive to zero and
      keep the excitation. CLEAR_FAULTS clears only faults whose cause is gone (last 1 ms).
    - STATUS reports what is in effect: in current mode ``voltage_setpoint_v`` is the loop's
      output, during a ramp the ramp's present value. Keep-alives are not counted.
    """

    def __init__(self, node_id: int, hardware: Any, *, scenario: Any = None, spec: BoardSpec | None = None,
                 serial_number: int | None = None, stream_rate_sps: int = 20000,
                 exc_amplitude_v: float = 3.0, exc_frequency_hz: int = 1000,
                 watchdog_timeout_ms: int = 500, autostream: bool = False,
                 initial_drive: tuple[int, float] | None = None, boot_id: int | None = None,
                 boot_duration_s: float = BOOT_DURATION_S):
        codec.make_arbitration_id(MessageType.STATUS, node_id)  # validates node_id
        self.node_id = int(node_id)
        self.hardware = hardware
        self.scenario = scenario
        self.spec = spec if spec is not None else BoardSpec.from_hardware(hardware, getattr(hardware, "profile", None))
        s = self.spec
        self.serial_number = int(serial_number if serial_number is not None else s.serial_base + node_id)
        self.boot_id = int(boot_id if boot_id is not None else random.SystemRandom().randrange(256)) & 0xFF
        self._adc_rate = int(s.adc_rate_sps)
        self._ovs = int(s.dac_oversample)
        if exc_frequency_hz <= 0 or self._adc_rate % exc_frequency_hz:
            raise ValueError(f"excitation frequency must divide the ADC rate {self._adc_rate} Hz, got {exc_frequency_hz}")
        reason = check_stream_rate(int(stream_rate_sps), self._adc_rate, int(exc_frequency_hz))
        if reason:
            raise ValueError(reason)
        if not 0 <= exc_amplitude_v <= s.exc_amplitude_limit_v:
            raise ValueError(f"excitation amplitude must be in [0, {s.exc_amplitude_limit_v}] V, got {exc_amplitude_v}")
        if not 0 <= watchdog_timeout_ms <= 60000:
            raise ValueError(f"watchdog timeout must be in [0, 60000] ms, got {watchdog_timeout_ms}")
        self._heartbeat_ticks = round(HEARTBEAT_PERIOD_S * self._adc_rate)
        self._boot_end = self._dac_align(round(boot_duration_s * self._adc_rate))
        self._ramp_ticks = round(WATCHDOG_RAMP_S * self._adc_rate)

        # Board state (board time = ADC ticks since power-on).
        self.tick = 0
        self.fault_bits = 0
        self.drive_mode = DriveMode.OFF
        self.voltage_setpoint_v = 0.0
        self.current_setpoint_a = 0.0
        self.exc_amplitude_v = float(exc_amplitude_v)
        self.exc_frequency_hz = int(exc_frequency_hz)
        self.stream_rate_sps = int(stream_rate_sps)
        self.streaming = False
        self.watchdog_timeout_ms = int(watchdog_timeout_ms)
        self._wd_armed = False
        self._wd_deadline: Optional[int] = None
        self._ramp: Optional[tuple[int, float]] = None  # (start tick, start volts)
        self._dc_out_v = 0.0  # DC part of the last DAC value
        self._autostream = bool(autostream)
        self._initial_drive = initial_drive
        self._booted = False

        self.cmd_accepted = 0
        self.cmd_rejected = 0
        self._n_keepalives = 0
        self.last_reject_code = RejectCode.NONE
        self.tx_overruns = 0
        self.frames_sent = 0
        self.heartbeat_seq = 0
        self._next_heartbeat = 0
        self._seq = 0
        self.coil_temperature_c = s.ambient_c
        self.board_temperature_c = s.ambient_c

        self._decimator = Decimator(self._adc_rate // self.stream_rate_sps, self._adc_rate)
        self._pend_k0 = 0
        self._pend = np.empty((2, 0))
        self._period_key = 0
        self._period = 0
        self._loop = CurrentLoop(s.r_nominal_ohm, self._control_period_ticks() / self._adc_rate)
        self._loop_acc = (0, 0.0, 0)  # (period start tick, sum of current codes, n samples)
        self._loop_v = 0.0  # DC output of the current loop over the present control period
        self._tx: list[tuple[int, bytes]] = []
        self._samples: list[SamplesOut] = []
        #: The runner turns this off when nobody takes the ground truth (saves the picking).
        self.collect_truth = True
        self._exc_key: Optional[tuple[float, int]] = None
        self._clipped_last = False
        self._t_base = np.zeros(0)  # tick offsets in s, for the scenario's sample times
        self._cause_window = round(1e-3 * self._adc_rate)  # CLEAR_FAULTS looks at the last 1 ms
        self._clipped = False
        self._reported_state: Optional[BoardState] = None
        self._offset_cache: Optional[tuple[int, int, np.ndarray]] = None
        self._exc_table = np.zeros(1)
        self._truth: list[TruthChunk] = []
        self._compile_thresholds()
        self._ids = {t: codec.make_arbitration_id(t, self.node_id) for t in MessageType}

    # ------------------------------------------------------------------ derived state
    @property
    def state(self) -> BoardState:
        if not self._booted:
            return BoardState.BOOTING
        if self.fault_bits & _FAULT_STATE_FAULTS:
            return BoardState.FAULT
        if self.fault_bits & FaultCode.WATCHDOG_TIMEOUT.bit:
            return BoardState.WATCHDOG_TIMEOUT
        return BoardState.STREAMING if self.streaming else BoardState.IDLE

    @property
    def decimation(self) -> int:
        return self._adc_rate // self.stream_rate_sps

    @property
    def t_s(self) -> float:
        """Board time: seconds since power-on."""
        return self.tick / self._adc_rate

    @property
    def sample_counter(self) -> int:
        """Index (at the stream rate) of the next sample to be acquired: ``ceil(tick / D)``."""
        return -(-self.tick // self.decimation)

    @property
    def output_enabled(self) -> bool:
        return self._booted and not self.fault_bits & _OUTPUT_OFF_FAULTS

    def snapshot(self) -> BoardSnapshot:
        return BoardSnapshot(
            self.node_id, self.serial_number, self.tick, self.state, self.fault_bits, self.drive_mode,
            self.voltage_setpoint_v, self.current_setpoint_a, self._dc_out_v, self.exc_amplitude_v,
            self.exc_frequency_hz, self.stream_rate_sps, self.streaming, self.board_temperature_c,
            self.cmd_accepted, self.cmd_rejected, self.last_reject_code, self.tx_overruns,
            self.watchdog_timeout_ms, self.boot_id, self.sample_counter, self.frames_sent)

    def _dac_align(self, tick: int) -> int:
        return -(-int(tick) // self._ovs) * self._ovs

    def _control_period_ticks(self) -> int:
        """Whole carrier cycles spanning a whole number of DAC periods."""
        if self._period_key != self.exc_frequency_hz:
            cycle = self._adc_rate // self.exc_frequency_hz
            self._period = cycle * self._ovs // math.gcd(cycle, self._ovs)
            self._period_key = self.exc_frequency_hz
        return self._period

    def _compile_thresholds(self) -> None:
        s = self.spec
        trip = s.over_current_a / s.current_scale_a_per_lsb
        self._oc_hi = s.current_offset_lsb + trip
        self._oc_lo = s.current_offset_lsb - trip

    # ------------------------------------------------------------------ I/O for the runner
    def pop_tx(self) -> list[tuple[int, bytes]]:
        """Frames to send as ``(arbitration_id, payload)``: FAULT/INFO/STATUS, then SAMPLES."""
        out, self._tx = self._tx, []
        samples = self.pop_samples()
        if samples is not None:
            arb = self._ids[MessageType.SAMPLES]
            out.extend((arb, row.tobytes()) for row in samples.encode())
        return out

    @property
    def samples_id(self) -> int:
        """Arbitration id of this board's SAMPLES frames."""
        return self._ids[MessageType.SAMPLES]

    def pop_low_rate_tx(self) -> list[tuple[int, bytes]]:
        """FAULT/INFO/STATUS frames only (the runner encodes all boards' SAMPLES in one batch)."""
        out, self._tx = self._tx, []
        return out

    def pop_samples(self) -> Optional["SamplesOut"]:
        """SAMPLES frames produced since the last call, not yet encoded (``None``: none)."""
        if not self._samples:
            return None
        out = self._samples[0] if len(self._samples) == 1 else SamplesOut.concat(self._samples)
        self._samples = []
        return out

    def pop_truth(self) -> list[TruthChunk]:
        out, self._truth = self._truth, []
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

    # ------------------------------------------------------------------ commands
    def handle_frame(self, arbitration_id: int, data: bytes | bytearray | memoryview) -> Optional[RejectCode]:
        """Execute one received frame. Returns ``None`` if accepted (or not for this board),
        else the :class:`RejectCode`. Never raises for bad input."""
        try:
            mtype, node = codec.split_arbitration_id(arbitration_id)
        except UnknownFrameError:
            return None
        if node != self.node_id or mtype not in _COMMAND_TYPES:
            return None
        try:
            _, msg = codec.decode(arbitration_id, data)
        except FieldRangeError:
            code = RejectCode.OUT_OF_RANGE  # right length: well-formed, it feeds the watchdog
        except DecodeError:
            return self._reject(RejectCode.MALFORMED)
        except Exception:  # the codec should only raise DecodeError; stay up whatever happens
            log.exception("node %d: unexpected error decoding 0x%03X", self.node_id, arbitration_id)
            return self._reject(RejectCode.MALFORMED)
        else:
            code = None
        if not self._booted:
            return self._reject(RejectCode.NOT_ALLOWED_IN_STATE)
        if code is None:
            handler: Callable[[Any], Optional[RejectCode]] = getattr(self, "_cmd_" + type(msg).__name__)
            try:
                code = handler(msg)
            except Exception:
                log.exception("node %d: error executing %r", self.node_id, msg)
                code = RejectCode.MALFORMED
        # Every well-formed command, accepted or rejected, restarts the watchdog (PROTOCOL.md 4.6),
        # with the timeout in effect after it.
        self._kick_watchdog()
        if code is not None:
            self._reject(code)
        elif mtype is MessageType.CMD_KEEPALIVE:  # keep-alives are not counted (PROTOCOL.md 4.5)
            self._n_keepalives += 1
        else:
            self.cmd_accepted = (self.cmd_accepted + 1) & 0xFFFF
        self._status_if_state_changed()
        return code

    def _reject(self, code: RejectCode) -> RejectCode:
        self.cmd_rejected = (self.cmd_rejected + 1) & 0xFFFF
        self.last_reject_code = code
        return code

    def _kick_watchdog(self) -> None:
        self._wd_armed = True
        self._wd_deadline = (None if self.watchdog_timeout_ms == 0 else
                             self.tick + self.watchdog_timeout_ms * self._adc_rate // 1000)

    def _cmd_SetDrive(self, m: codec.SetDrive) -> Optional[RejectCode]:
        mode = DriveMode(m.drive_mode)
        if mode is not DriveMode.OFF and self.state in (BoardState.FAULT, BoardState.WATCHDOG_TIMEOUT):
            return RejectCode.NOT_ALLOWED_IN_STATE
        if mode is DriveMode.VOLTAGE and abs(m.voltage_setpoint_v) > self.spec.voltage_limit_v + 1e-9:
            return RejectCode.OUT_OF_RANGE
        if mode is DriveMode.CURRENT and abs(m.current_setpoint_a) > self.spec.current_limit_a + 1e-9:
            return RejectCode.OUT_OF_RANGE
        self._set_drive(mode, m.voltage_setpoint_v, m.current_setpoint_a)
        return None

    def _set_drive(self, mode: DriveMode, voltage_v: float, current_a: float) -> None:
        if mode is DriveMode.CURRENT and self.drive_mode is not DriveMode.CURRENT:
            self._loop.reset(self._dc_out_v)  # bumpless: start from the DC voltage applied now
            self._loop_v = self._dc_out_v
            self._loop_acc = (self.tick, 0.0, 0)
        self.drive_mode = mode
        self.voltage_setpoint_v = float(voltage_v) if mode is DriveMode.VOLTAGE else 0.0
        self.current_setpoint_a = float(current_a) if mode is DriveMode.CURRENT else 0.0
        if mode is not DriveMode.CURRENT:
            self._loop.saturated = False
        self._ramp = None

    def _cmd_SetExcitation(self, m: codec.SetExcitation) -> Optional[RejectCode]:
        f = int(m.exc_frequency_hz)
        if self.state not in (BoardState.IDLE, BoardState.STREAMING):
            return RejectCode.NOT_ALLOWED_IN_STATE
        if m.exc_amplitude_v > self.spec.exc_amplitude_limit_v + 1e-9:
            return RejectCode.OUT_OF_RANGE
        if self._adc_rate % f or check_stream_rate(self.stream_rate_sps, self._adc_rate, f):
            return RejectCode.OUT_OF_RANGE
        self.exc_amplitude_v = float(m.exc_amplitude_v)
        if f != self.exc_frequency_hz:
            self.exc_frequency_hz = f
            self._loop.period_s = self._control_period_ticks() / self._adc_rate
            self._loop_acc = (self.tick, 0.0, 0)
        return None

    def _cmd_StreamControl(self, m: codec.StreamControl) -> Optional[RejectCode]:
        rate = int(m.stream_rate_sps) or self.stream_rate_sps
        if check_stream_rate(rate, self._adc_rate, self.exc_frequency_hz):
            return RejectCode.OUT_OF_RANGE
        if rate != self.stream_rate_sps and self.streaming and m.stream_action:
            return RejectCode.NOT_ALLOWED_IN_STATE  # stop first (PROTOCOL.md 4.5)
        if rate != self.stream_rate_sps:
            self.stream_rate_sps = rate
            self._decimator.set_decimation(self._adc_rate // rate, self._adc_rate)
            self._pend = np.empty((2, 0))
        start = bool(m.stream_action)
        if start and not self.streaming:
            self._pend = np.empty((2, 0))
        self.streaming = start
        return None

    def _cmd_SetWatchdog(self, m: codec.SetWatchdog) -> Optional[RejectCode]:
        self.watchdog_timeout_ms = int(m.watchdog_timeout_ms)
        return None  # the deadline is re-armed by the acceptance itself

    def _cmd_KeepAlive(self, m: codec.KeepAlive) -> Optional[RejectCode]:
        return None

    def _fault_causes(self) -> int:
        """Faults whose cause persists: their condition holds over the last 1 ms of samples."""
        tail = self._decimator.recent(min(self._cause_window, self._decimator.end_tick - self._decimator._t0))
        bits = self._fault_conditions(tail.max(axis=1), tail.min(axis=1), self.output_enabled)
        if self._clipped_last and self.output_enabled:
            bits |= FaultCode.SUPPLY_LIMIT.bit
        return bits

    def _cmd_ClearFaults(self, m: codec.ClearFaults) -> Optional[RejectCode]:
        # Only faults whose cause is gone are cleared; the others stay latched, unreported.
        cleared = self.fault_bits & int(m.clear_mask) & ~self._fault_causes()
        for code in _FAULT_ORDER:
            if cleared & code.bit:
                self._set_fault(code, False)
        return None  # a ramp-down in progress runs to its end

    def _cmd_RequestInfo(self, m: codec.RequestInfo) -> Optional[RejectCode]:
        page = int(m.info_page)
        pages = self.info_pages()
        if page == INFO_ALL_PAGES:
            chosen = pages
        elif page in (p.PAGE for p in pages):
            chosen = [p for p in pages if p.PAGE == page]
        else:
            return RejectCode.UNSUPPORTED
        for p in chosen:
            self._tx.append(codec.encode(p, self.node_id))
        return None

    def info_pages(self) -> list[codec.InfoPageMsg]:
        s = self.spec
        ident = codec.InfoIdentity(
            n_pages=len(InfoPage), info_protocol_version=codec.PROTOCOL_VERSION,
            fw_major=FIRMWARE_VERSION[0], fw_minor=FIRMWARE_VERSION[1], fw_patch=FIRMWARE_VERSION[2],
            adc_bits=s.adc_bits, samples_per_frame=SAMPLES_PER_FRAME, serial_number=self.serial_number,
            adc_rate_sps=self._adc_rate, info_stream_rate_sps=self.stream_rate_sps,
            info_exc_amplitude_v=self.exc_amplitude_v, info_exc_frequency_hz=float(self.exc_frequency_hz))
        scaling = codec.InfoScaling(
            voltage_scale_v_per_lsb=s.voltage_scale_v_per_lsb, voltage_offset_lsb=s.voltage_offset_lsb,
            current_scale_a_per_lsb=s.current_scale_a_per_lsb, current_offset_lsb=s.current_offset_lsb,
            voltage_limit_v=s.voltage_limit_v, current_limit_a=s.current_limit_a, dac_period_s=s.dac_period_s,
            # The sample index is compensated for the FIR's group delay, so a sample is final (and
            # its frame can go) that long after the instant it describes.
            sample_latency_s=self._decimator.half / self._adc_rate)
        cal_fields = {f.name for f in dataclasses.fields(codec.InfoCalibration)}
        cal = {k: v for k, v in s.calibration.items() if k in cal_fields}
        cal["cal_model"] = int(cal.get("cal_model", CAL_MODEL_QUADRATIC))
        missing = cal_fields - cal.keys()
        if missing:
            raise ValueError(f"stored calibration lacks {sorted(missing)}")
        return [ident, scaling, codec.InfoCalibration(**cal)]

    # ------------------------------------------------------------------ faults
    def _set_fault(self, code: FaultCode, active: bool) -> None:
        """Latch or clear one fault: FAULT frame, and the board's reaction (PROTOCOL.md 4.4)."""
        was = bool(self.fault_bits & code.bit)
        if was == active:
            return
        self.fault_bits ^= code.bit
        self._tx.append(codec.encode(codec.Fault(int(code), int(active), self.fault_bits,
                                                 self.sample_counter & 0xFFFFFFFF), self.node_id))
        if not active:
            log.info("node %d: %s fault cleared", self.node_id, code.name.lower())
            return
        if code.bit & _OUTPUT_OFF_FAULTS:
            log.warning("node %d: %s fault, output stage off", self.node_id, code.name.lower())
            self._set_drive(DriveMode.OFF, 0.0, 0.0)
            self._dc_out_v = 0.0
        elif code.bit & _RAMP_FAULTS:
            log.warning("node %d: %s fault, DC drive ramping to zero", self.node_id, code.name.lower())
            if self._ramp is None and (self.drive_mode is not DriveMode.OFF or self._dc_out_v != 0.0):
                self._ramp = (self.tick, self._dc_out_v)

    def raise_internal_fault(self) -> None:
        """For the runner: something went wrong in this board's tick; output off."""
        self._set_fault(FaultCode.INTERNAL, True)

    def _status_if_state_changed(self) -> None:
        """STATUS goes out at once on every state change, besides the 10 Hz heartbeat."""
        state = self.state
        if state is not self._reported_state:
            self._send_status()

    def _send_status(self) -> None:
        self._tx.append(codec.encode(self._status(), self.node_id))
        self._reported_state = self.state
        self.heartbeat_seq = (self.heartbeat_seq + 1) & 0xFF

    # ------------------------------------------------------------------ time
    def advance(self, target_tick: int) -> None:
        """Run the hardware up to ADC tick ``target_tick`` (rounded up to a DAC period).

        The hardware is stepped in chunks that end at every instant the firmware acts on (end of
        boot, watchdog deadline, current-loop period boundary); the ADC blocks are then decimated,
        framed and checked in one vectorised pass.
        """
        target = self._dac_align(target_tick)
        while self.tick < target:
            # A pass ends at each 100 ms heartbeat instant, at the end of boot and at the watchdog
            # deadline, so STATUS and state changes go out at the instant they happen.
            seg_end = min(target, max(self._next_heartbeat, self.tick + self._ovs))
            if not self._booted and self.tick < self._boot_end:
                seg_end = min(seg_end, self._boot_end)
            if self._wd_deadline is not None and self._wd_deadline > self.tick:
                seg_end = min(seg_end, self._dac_align(self._wd_deadline))
            t_start = self.tick
            ext_all = self._external(t_start, seg_end - t_start)
            blocks = []
            while self.tick < seg_end:
                self._events_at_chunk_start()
                if ext_all is None and self._steady_current_mode():
                    self._current_periods(seg_end, blocks)
                    if self.tick >= seg_end:
                        break
                end = self._chunk_end(seg_end)
                ext = ext_all if (ext_all is None or end - self.tick == seg_end - t_start) else \
                    _slice_external(ext_all, self.tick - t_start, end - t_start)
                blocks.append(self._step_chunk(end - self.tick, ext))
            self._post_process(t_start, blocks)

    def _steady_current_mode(self) -> bool:
        return (self.drive_mode is DriveMode.CURRENT and self._ramp is None and self._booted
                and not self.fault_bits & _OUTPUT_OFF_FAULTS and self.tick % self._control_period_ticks() == 0)

    def _current_periods(self, seg_end: int, blocks: list) -> None:
        """The hot path: whole control periods in current mode with no external input.

        Same arithmetic as :meth:`_step_chunk` with :meth:`_current_loop_step` (nothing else can
        happen inside a pass: faults are raised after it, commands between passes), without the
        per-chunk bookkeeping.
        """
        p = self._control_period_ticks()
        exc = self._excitation(self.tick, p // self._ovs)
        step = self.hardware.step
        loop = self._loop
        s = self.spec
        limit = max(0.0, s.supply_v - self.exc_amplitude_v - LOOP_HEADROOM_V)
        offset_lsb, scale = s.current_offset_lsb, s.current_scale_a_per_lsb
        tick = self.tick
        while tick + p <= seg_end:
            start, acc, n = self._loop_acc
            if n == p and start == tick - p:
                setpoint = self.current_setpoint_a + self._current_offset(tick, p)
                self._loop_v = loop.update(setpoint, (acc / n - offset_lsb) * scale, limit)
            v = self._loop_v + exc
            blk = step(v, None)
            i_codes = blk.i_codes
            self._loop_acc = (tick, float(np.add.reduce(i_codes, dtype=np.int64)), i_codes.shape[0])
            tick += p
            self.tick = tick
            blocks.append(blk)
        self._dc_out_v = self._loop_v

    def advance_s(self, duration_s: float) -> None:
        self.advance(self.tick + round(duration_s * self._adc_rate))

    def shutdown(self) -> None:
        """Power stage off (used when the simulator stops)."""
        self._set_drive(DriveMode.OFF, 0.0, 0.0)
        self.streaming = False

    def _chunk_end(self, target: int) -> int:
        end = target
        if not self._booted:
            end = min(end, self._boot_end)
        if self._wd_deadline is not None and self._wd_armed and self._wd_deadline > self.tick \
                and not self.fault_bits & FaultCode.WATCHDOG_TIMEOUT.bit:
            end = min(end, self._dac_align(self._wd_deadline))
        if self.drive_mode is DriveMode.CURRENT and self._ramp is None and self.output_enabled:
            p = self._control_period_ticks()
            end = min(end, (self.tick // p + 1) * p)
        return max(end, self.tick + self._ovs)

    def _events_at_chunk_start(self) -> None:
        if not self._booted and self.tick >= self._boot_end:
            self._booted = True
            if self._initial_drive is not None:
                mode, value = self._initial_drive
                mode = DriveMode(mode)
                self._set_drive(mode, value if mode is DriveMode.VOLTAGE else 0.0,
                                value if mode is DriveMode.CURRENT else 0.0)
            if self._autostream:
                self.streaming = True
            for page in self.info_pages():  # the INFO record once on entering IDLE
                self._tx.append(codec.encode(page, self.node_id))
            self._status_if_state_changed()
        if (self._wd_armed and self._wd_deadline is not None and self.tick >= self._wd_deadline
                and not self.fault_bits & FaultCode.WATCHDOG_TIMEOUT.bit):
            self._wd_deadline = None
            self._set_fault(FaultCode.WATCHDOG_TIMEOUT, True)
            self._status_if_state_changed()

    def _dc_waveform(self, t0: int, n_dac: int, t_dac_s: np.ndarray) -> np.ndarray:
        if self._ramp is not None:
            start, v0 = self._ramp
            frac = 1.0 - (t0 + self._ovs * np.arange(n_dac) - start) / self._ramp_ticks
            return v0 * np.clip(frac, 0.0, 1.0)
        mode = self.drive_mode
        if mode is DriveMode.OFF:
            return np.zeros(n_dac)
        if mode is DriveMode.VOLTAGE:
            dc = np.full(n_dac, self.voltage_setpoint_v)
            if self.scenario is not None:
                dc = dc + self.scenario.drive_offset(t_dac_s, mode)
            return dc
        return np.full(n_dac, self._loop_v)

    def _excitation(self, t0: int, n_dac: int) -> np.ndarray:
        """``A sin(2 pi f n T_dac)`` for DAC updates ``t0/4 ..``: phase 0 at tick 0 (paper Eq. 8).

        One table per control period (a whole number of carrier cycles and of DAC periods) with
        the phase computed in integers, so the waveform is exactly periodic and phase-locked.
        """
        key = (self.exc_amplitude_v, self.exc_frequency_hz)
        if self._exc_key != key:
            n_tab = self._control_period_ticks() // self._ovs
            phase = (np.arange(n_tab, dtype=np.int64) * self._ovs * self.exc_frequency_hz) % self._adc_rate
            self._exc_table = self.exc_amplitude_v * np.sin(2 * np.pi * phase / self._adc_rate)
            self._exc_key = key
        table = self._exc_table
        start = (t0 // self._ovs) % table.size
        if start == 0 and n_dac == table.size:
            return table
        return np.take(table, (start + np.arange(n_dac)) % table.size)

    def _step_chunk(self, n_ticks: int, ext: Any) -> Any:
        """Build the DAC waveform for ``n_ticks`` ADC ticks and step the hardware; close the
        current loop and end a watchdog ramp where they fall due."""
        s = self.spec
        t0 = self.tick
        n_dac = n_ticks // self._ovs
        if not self.output_enabled:
            v = np.zeros(n_dac)
            self._dc_out_v = 0.0
        elif self.drive_mode is DriveMode.CURRENT and self._ramp is None:
            self._current_loop_step(t0)
            # The loop's output limit leaves room for the excitation: no clipping here.
            v = self._loop_v + self._excitation(t0, n_dac)
            self._dc_out_v = self._loop_v
        else:
            t_dac_s = (t0 + self._ovs * np.arange(n_dac)) / self._adc_rate
            dc = self._dc_waveform(t0, n_dac, t_dac_s)
            v = dc + self._excitation(t0, n_dac) if self.exc_amplitude_v > 0 else dc
            if np.abs(v).max(initial=0.0) > s.supply_v:
                v = np.clip(v, -s.supply_v, s.supply_v)
                self._clipped = True  # the amplifier would clip: SUPPLY_LIMIT at the end of the pass
            self._dc_out_v = float(dc[-1]) if n_dac else self._dc_out_v
        blk = self.hardware.step(v, ext)
        self.tick = t0 + n_ticks
        if self.drive_mode is DriveMode.CURRENT and self._ramp is None:
            start, acc, cnt = self._loop_acc
            i_codes = blk.i_codes
            self._loop_acc = (start, acc + float(i_codes.sum(dtype=np.int64)), cnt + i_codes.shape[0])
        if self._ramp is not None and self.tick >= self._ramp[0] + self._ramp_ticks:
            self._ramp = None
            self._set_drive(DriveMode.OFF, 0.0, 0.0)
            self._dc_out_v = 0.0
        return blk

    def _external(self, t0: int, n_ticks: int) -> Any:
        """The scenario's external input over ``n_ticks`` from ``t0``; ``None`` when it does nothing
        (the hardware's own no-input path, no arrays to slice per chunk)."""
        if self.scenario is None:
            return None
        if self._t_base.size < n_ticks:
            self._t_base = np.arange(max(n_ticks, 2 * self._t_base.size)) / self._adc_rate
        ext = self.scenario.external(t0 / self._adc_rate + self._t_base[:n_ticks])
        if (getattr(ext, "contact", None) is None and getattr(ext, "x_prescribed_m", None) is None
                and getattr(ext, "added_mass_kg", None) is None and not ext.f_ext_n.any()):
            return None
        return ext

    def _current_loop_step(self, t0: int) -> None:
        """At a control-period boundary: V_dc for the next period from the mean current of the last.

        Only a period measured whole (the loop was active all through it) updates the output.
        """
        p = self._control_period_ticks()
        if t0 % p:
            return
        start, acc, n = self._loop_acc
        if n == p and start == t0 - p:
            s = self.spec
            mean_a = (acc / n - s.current_offset_lsb) * s.current_scale_a_per_lsb
            setpoint = self.current_setpoint_a + self._current_offset(t0, p)
            # The loop never asks for more than the amplifier gives: DC + excitation peak stays
            # LOOP_HEADROOM_V inside the rail (output-filter overshoot), so it cannot clip.
            limit = max(0.0, s.supply_v - self.exc_amplitude_v - LOOP_HEADROOM_V)
            self._loop_v = self._loop.update(setpoint, mean_a, limit)
        self._loop_acc = (t0, 0.0, 0)

    def _current_offset(self, tick: int, period: int) -> float:
        """The scenario's current offset at a control-period boundary (evaluated ~0.1 s at a time)."""
        if self.scenario is None:
            return 0.0
        cache = self._offset_cache
        if cache is None or not cache[0] <= tick < cache[0] + cache[1] * cache[2].size or cache[1] != period:
            ticks = tick + period * np.arange(max(1, self._heartbeat_ticks // period))
            cache = (tick, period, np.asarray(self.scenario.drive_offset(ticks / self._adc_rate, DriveMode.CURRENT),
                                               dtype=float).ravel())
            self._offset_cache = cache
        return float(cache[2][(tick - cache[0]) // period])

    def _post_process(self, t0: int, blocks: list) -> None:
        """ADC saturation, over-current, temperature, decimation and SAMPLES, truth and heartbeat
        for ticks ``t0 .. self.tick`` (the concatenation of ``blocks``)."""
        s = self.spec
        dec = self._decimator
        if len(blocks) == 1:
            v_codes, i_codes = blocks[0].v_codes, blocks[0].i_codes
        else:
            v_codes = np.concatenate([b.v_codes for b in blocks])
            i_codes = np.concatenate([b.i_codes for b in blocks])
        dec.append(v_codes, i_codes, t0)
        hi = (int(v_codes.max()), int(i_codes.max()))
        lo = (int(v_codes.min()), int(i_codes.min()))
        self.board_temperature_c = s.ambient_c + s.board_thermal_coupling * (self._coil_temperature(blocks) - s.ambient_c)
        raised = self._fault_conditions(hi, lo, self.output_enabled)
        if self._clipped or any(getattr(b, "n_supply_limited", 0) for b in blocks):  # amplifier clip flag
            raised |= FaultCode.SUPPLY_LIMIT.bit
        self._clipped_last, self._clipped = bool(raised & FaultCode.SUPPLY_LIMIT.bit), False
        for code in _FAULT_ORDER:  # several at once: one FAULT frame each, in code order
            if raised & code.bit:
                self._set_fault(code, True)
        k0, out = dec.process(compute=self.streaming)
        if out is not None and out.shape[1]:
            self._emit_samples(k0, out)
        self._pick_truth(t0, blocks)
        if self.tick >= self._next_heartbeat:
            self._send_status()
            while self._next_heartbeat <= self.tick:
                self._next_heartbeat += self._heartbeat_ticks
        else:
            self._status_if_state_changed()

    def _fault_conditions(self, hi: np.ndarray, lo: np.ndarray, output_on: bool) -> int:
        """Fault bits whose condition holds for ADC code extremes ``hi``, ``lo`` (v, i)."""
        bits = 0
        if output_on and (hi[1] > self._oc_hi or lo[1] < self._oc_lo):
            bits |= FaultCode.OVER_CURRENT.bit
        if self.board_temperature_c > self.spec.over_temperature_c:
            bits |= FaultCode.OVER_TEMPERATURE.bit
        if hi[0] >= ADC_CODE_MAX or hi[1] >= ADC_CODE_MAX or lo[0] <= 0 or lo[1] <= 0:
            bits |= FaultCode.ADC_SATURATION.bit
        return bits

    def _coil_temperature(self, blocks: list) -> float:
        temp = _truth_field(blocks[-1].truth, "temperature_c")
        if temp is not None and len(temp):
            self.coil_temperature_c = float(temp[-1])
        return self.coil_temperature_c

    def _pick_truth(self, t0: int, blocks: list) -> None:
        """Ground truth at the stream rate: sample ``k`` is the state at tick ``k * D``."""
        if not self.collect_truth or blocks[0].truth is None:
            return
        d = self.decimation
        k_first = -(-t0 // d)
        if k_first * d >= self.tick:
            return
        names = [n for n in _TRUTH_NAMES if _truth_field(blocks[0].truth, n) is not None]
        picked: dict[str, list] = {n: [] for n in names}
        start = t0
        for blk in blocks:
            truth = blk.truth
            n = blk.i_codes.shape[0]
            first = (-start) % d  # offset of the first tick k*d in this block
            if first < n:
                for name in names:
                    picked[name].append(_truth_field(truth, name)[first::d])
            start += n
        data = {n: (parts[0] if len(parts) == 1 else np.concatenate(parts)) for n, parts in picked.items()}
        self._truth.append(TruthChunk(k_first, d, data))

    def _emit_samples(self, k0: int, out: np.ndarray) -> None:
        """Re-quantise to ADC codes and queue whole frames (encoded later, many at once)."""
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
            seq = (self._seq + np.arange(n_frames)) & 0xFF
            index = (k0 + SAMPLES_PER_FRAME * np.arange(n_frames)) % SAMPLES_INDEX_MODULO
            self._samples.append(SamplesOut(seq, index, block[0], block[1]))
            self._seq = (self._seq + n_frames) & 0xFF
        self._pend = q[:, n_frames * SAMPLES_PER_FRAME:]
        self._pend_k0 = k0 + n_frames * SAMPLES_PER_FRAME

    def _status(self) -> codec.Status:
        # What is in effect: the commanded voltage, the current loop's output, or a ramp's value.
        if self._ramp is not None:
            v_sp = self._dc_out_v
        elif self.drive_mode is DriveMode.VOLTAGE:
            v_sp = self.voltage_setpoint_v
        elif self.drive_mode is DriveMode.CURRENT:
            v_sp = self._loop_v
        else:
            v_sp = 0.0
        return codec.Status(
            protocol_version=codec.PROTOCOL_VERSION, state=int(self.state), drive_mode=int(self.drive_mode),
            fault_bits=self.fault_bits, voltage_setpoint_v=_clamp(round(v_sp, 3), -32.768, 32.767),
            current_setpoint_a=_clamp(self.current_setpoint_a, -0.65536, 0.65534),
            exc_amplitude_v=self.exc_amplitude_v, exc_frequency_hz=self.exc_frequency_hz,
            stream_rate_sps=self.stream_rate_sps, board_temperature_c=_clamp(round(self.board_temperature_c, 2), -327.68, 327.67),
            tx_overruns=self.tx_overruns, cmd_accepted=self.cmd_accepted, cmd_rejected=self.cmd_rejected,
            last_reject_code=int(self.last_reject_code), boot_id=self.boot_id,
            sample_counter=self.sample_counter & 0xFFFFFFFF, watchdog_timeout_ms=self.watchdog_timeout_ms,
            heartbeat_seq=self.heartbeat_seq)


#: Firmware constants that are not the plant's business (a profile may not state them).
DEFAULT_SERIAL_BASE = 100000
CURRENT_SETPOINT_FRACTION = 0.8  # of the current ADC full scale: room for the AC ripple
OVER_CURRENT_FRACTION = 0.9  # of the current ADC full scale
OVER_TEMPERATURE_C = 70.0  # board sensor
BOARD_THERMAL_COUPLING = 0.5  # board sensor = ambient + coupling * (coil - ambient)


def _spec_from_profile(hardware: Any, profile: Any) -> BoardSpec:
    """BoardSpec from a :class:`solenoid_sim.profile.Profile` (``[board]``, ``[stored_calibration]``)."""
    if profile is None:
        raise ValueError("the board needs the hardware's profile (hardware.profile) to know its constants")
    b = profile.board
    adc_rate = round(b.adc_rate_hz)
    amp_limit = min(b.amplifier_limit_v, b.dac_full_scale_v)
    cal = profile.stored_calibration
    cal_fields = cal.as_info_fields() if hasattr(cal, "as_info_fields") else dataclasses.asdict(cal)
    return BoardSpec(
        adc_rate_sps=adc_rate, dac_oversample=int(b.dac_oversample), adc_bits=int(b.adc_bits),
        voltage_scale_v_per_lsb=float(b.voltage_lsb_v), voltage_offset_lsb=float(b.adc_offset_code),
        current_scale_a_per_lsb=float(b.current_lsb_a), current_offset_lsb=float(b.adc_offset_code),
        supply_v=float(amp_limit), voltage_limit_v=float(amp_limit),
        current_limit_a=round(CURRENT_SETPOINT_FRACTION * b.adc_current_full_scale_a, 6),
        exc_amplitude_limit_v=float(amp_limit),
        over_current_a=OVER_CURRENT_FRACTION * b.adc_current_full_scale_a,
        over_temperature_c=OVER_TEMPERATURE_C, ambient_c=float(profile.thermal.ambient_c),
        board_thermal_coupling=BOARD_THERMAL_COUPLING, r_nominal_ohm=float(cal.r_nominal_ohm),
        serial_base=int(getattr(b, "serial_base", DEFAULT_SERIAL_BASE)),
        calibration={k: float(v) for k, v in cal_fields.items()})


_TRUTH_NAMES = ("position_m", "velocity_m_s", "force_ext_n", "force_mag_n", "current_a",
                "inductance_h", "temperature_c")  # = solenoid_protocol.payloads.TRUTH_FIELDS


_EXT_FIELDS: dict[type, tuple[str, ...]] = {}


def _slice_external(ext: Any, a: int, b: int) -> Any:
    """Ticks ``a:b`` of an ``ExternalInput`` (its per-tick arrays sliced, the rest kept)."""
    cls = type(ext)
    names = _EXT_FIELDS.get(cls)
    if names is None:
        names = _EXT_FIELDS[cls] = tuple(f.name for f in dataclasses.fields(cls))
    n = None
    kwargs = {}
    for name in names:
        value = getattr(ext, name)
        if isinstance(value, np.ndarray) and value.ndim >= 1:
            n = value.shape[0] if n is None else n
            value = value[a:b]
        kwargs[name] = value
    return cls(**kwargs)


def _truth_field(truth: Any, name: str) -> Optional[np.ndarray]:
    if type(truth) is dict:
        return truth.get(name)
    if truth is None:
        return None
    return getattr(truth, name, None)


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x
