"""The board firmware's state machine: drive, current loop, watchdog, faults and board time.

A :class:`Firmware` owns one :class:`~solenoid_sim.plant.Hardware` (the coil, amplifier and ADCs) and
does what the firmware of a real board would between commands: it builds the DAC waveform every
20 µs (DC drive plus the AC excitation, phase-locked to sample index 0), closes the DC current loop
once per carrier cycle (:class:`CurrentLoop`), feeds the ADC codes to the decimator, runs the
command watchdog, latches faults and reacts to them, boots, and says when STATUS, INFO and FAULT
are due. Board time is the ADC tick count, so everything here is deterministic for a given
hardware seed and command sequence.

Its neighbours: :mod:`solenoid_sim.commands` decodes and checks the commands and calls the
``set_*``/``clear_faults`` actions here; :mod:`solenoid_sim.stream` turns what the firmware produces
into frames (:class:`~solenoid_sim.stream.StreamEncoder`, the ``tx`` given at construction);
:mod:`solenoid_sim.board` puts the three together behind the :class:`~solenoid_sim.board.Board` API.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import random
from dataclasses import dataclass
from typing import Any

import numpy as np

from solenoid_protocol.codec import ADC_CODE_MAX, BoardState, DriveMode, FaultCode, RejectCode

from .nvram import CalStore, Nvram
from .spec import BoardSpec
from .stream import Decimator, StreamEncoder, check_stream_rate, info_pages, pick_truth, truth_field

log = logging.getLogger(__name__)

__all__ = ["HEARTBEAT_PERIOD_S", "BOOT_DURATION_S", "WATCHDOG_RAMP_S", "LOOP_HEADROOM_V", "CurrentLoop", "Firmware"]

#: Heartbeat period (STATUS at 10 Hz), boot duration, watchdog ramp-down of the DC drive.
HEARTBEAT_PERIOD_S = 0.1
BOOT_DURATION_S = 0.05
WATCHDOG_RAMP_S = 0.010
#: Board reactions (PROTOCOL.md 4.4). Every fault but the watchdog puts the board in FAULT.
#: These switch the output stage off at once (DC drive and excitation) while latched:
_OUTPUT_OFF_FAULTS = FaultCode.OVER_CURRENT.bit | FaultCode.SUPPLY_LIMIT.bit | FaultCode.INTERNAL.bit
#: These ramp the DC drive to zero (WATCHDOG_RAMP_S) and leave the excitation on:
_RAMP_FAULTS = FaultCode.OVER_TEMPERATURE.bit | FaultCode.ADC_SATURATION.bit | FaultCode.WATCHDOG_TIMEOUT.bit
_FAULT_STATE_FAULTS = 0xFFFF & ~FaultCode.WATCHDOG_TIMEOUT.bit
#: Margin the current loop keeps below the amplifier limit.
LOOP_HEADROOM_V = 0.2
_FAULT_ORDER = tuple(FaultCode)
#: Plain-int bits, looked up once: ``FaultCode.bit`` is a property (an enum attribute and a
#: shift on every access), and the hot path tests them every pass.
_WATCHDOG_BIT = FaultCode.WATCHDOG_TIMEOUT.bit
_SUPPLY_LIMIT_BIT = FaultCode.SUPPLY_LIMIT.bit
_OVER_CURRENT_BIT = FaultCode.OVER_CURRENT.bit
_OVER_TEMPERATURE_BIT = FaultCode.OVER_TEMPERATURE.bit
_ADC_SATURATION_BIT = FaultCode.ADC_SATURATION.bit
_ALL_FAULT_BITS = sum({c.bit for c in _FAULT_ORDER})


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


class Firmware:
    """One board's firmware around one ``Hardware``: its registers and what it does over time.

    Parameters are those of :class:`~solenoid_sim.board.Board`, plus the board's constants
    (``spec``) and the encoder its frames go to (``tx``). The behaviour (PROTOCOL.md section 4) is
    described in the Notes of :class:`~solenoid_sim.board.Board`.

    The registers STATUS reports are plain attributes (``fault_bits``, ``drive_mode``, the
    setpoints, ``cmd_accepted``, ...); the command handler changes them only through the actions
    (:meth:`set_drive`, :meth:`set_excitation`, :meth:`set_stream`, :meth:`clear_faults`, the
    watchdog and the counters).
    """

    def __init__(
        self,
        node_id: int,
        hardware: Any,
        spec: BoardSpec,
        tx: StreamEncoder,
        *,
        scenario: Any = None,
        serial_number: int | None = None,
        stream_rate_sps: int = 20000,
        exc_amplitude_v: float = 3.0,
        exc_frequency_hz: int = 1000,
        watchdog_timeout_ms: int = 500,
        autostream: bool = False,
        initial_drive: tuple[int, float] | None = None,
        boot_id: int | None = None,
        boot_duration_s: float = BOOT_DURATION_S,
        nvram: Nvram | None = None,
        start_tick: int = 0,
    ):
        self.node_id = int(node_id)
        self.hardware = hardware
        self.scenario = scenario
        self.spec = spec
        self.tx = tx
        s = self.spec
        self.serial_number = int(serial_number if serial_number is not None else s.serial_base + node_id)
        #: The stored calibration record and its write transfer (PROTOCOL.md 4.8); the record lives
        #: in ``nvram``, which outlives this firmware (a power cycle builds a new one around it).
        self.cal_store = CalStore(nvram if nvram is not None else Nvram(), self.serial_number)
        self.boot_id = int(boot_id if boot_id is not None else random.SystemRandom().randrange(256)) & 0xFF
        self._adc_rate = int(s.adc_rate_sps)
        self._ovs = int(s.dac_oversample)
        if exc_frequency_hz <= 0 or self._adc_rate % exc_frequency_hz:
            raise ValueError(
                f"excitation frequency must divide the ADC rate {self._adc_rate} Hz, got {exc_frequency_hz}"
            )
        reason = check_stream_rate(int(stream_rate_sps), self._adc_rate, int(exc_frequency_hz))
        if reason:
            raise ValueError(reason)
        if not 0 <= exc_amplitude_v <= s.exc_amplitude_limit_v:
            raise ValueError(f"excitation amplitude must be in [0, {s.exc_amplitude_limit_v}] V, got {exc_amplitude_v}")
        if not 0 <= watchdog_timeout_ms <= 60000:
            raise ValueError(f"watchdog timeout must be in [0, 60000] ms, got {watchdog_timeout_ms}")
        self._heartbeat_ticks = round(HEARTBEAT_PERIOD_S * self._adc_rate)
        start_tick = self._dac_align(start_tick)  # a power cycle boots at the runner's present tick
        self._boot_end = self._dac_align(start_tick + round(boot_duration_s * self._adc_rate))
        self._ramp_ticks = round(WATCHDOG_RAMP_S * self._adc_rate)

        # Board state (board time = ADC ticks since power-on).
        self.tick = start_tick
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
        self._wd_deadline: int | None = None
        self._ramp: tuple[int, float] | None = None  # (start tick, start volts)
        self._dc_out_v = 0.0  # DC part of the last DAC value
        self._autostream = bool(autostream)
        self._initial_drive = initial_drive
        self._booted = False

        # Registers STATUS reports (the command handler counts, the encoder counts what is sent).
        self.cmd_accepted = 0
        self.cmd_rejected = 0
        self.n_keepalives = 0  # valid keep-alives: not counted in cmd_accepted (PROTOCOL.md 4.5)
        self.last_reject_code = RejectCode.NONE
        self._next_heartbeat = start_tick
        self.coil_temperature_c = s.ambient_c
        self.board_temperature_c = s.ambient_c

        self.decimator = Decimator(self._adc_rate // self.stream_rate_sps, self._adc_rate)
        self.decimator.next_k = -(-start_tick // self.decimation)  # the first sample of this boot
        self._period_key = 0
        self._period = 0
        self._loop = CurrentLoop(s.r_nominal_ohm, self._control_period_ticks() / self._adc_rate)
        self._loop_acc = (start_tick, 0.0, 0)  # (period start tick, sum of current codes, n samples)
        self._loop_v = 0.0  # DC output of the current loop over the present control period
        #: The runner turns this off when nobody takes the ground truth (saves the picking).
        self.collect_truth = True
        self._exc_key: tuple[float, int] | None = None
        self._clipped_last = False
        self._t_base = np.zeros(0)  # tick offsets in s, for the scenario's sample times
        self._cause_window = round(1e-3 * self._adc_rate)  # CLEAR_FAULTS looks at the last 1 ms
        self._clipped = False
        self._reported_state: BoardState | None = None
        self._offset_cache: tuple[int, int, np.ndarray] | None = None
        self._exc_table = np.zeros(1)
        self._exc_table2 = np.zeros(2)
        self._compile_thresholds()

    # ------------------------------------------------------------------ derived state
    @property
    def state(self) -> BoardState:
        if not self._booted:
            return BoardState.BOOTING
        if self.fault_bits & _FAULT_STATE_FAULTS:
            return BoardState.FAULT
        if self.fault_bits & _WATCHDOG_BIT:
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

    @property
    def adc_rate_sps(self) -> int:
        return self._adc_rate

    @property
    def booted(self) -> bool:
        return self._booted

    @property
    def ramping(self) -> bool:
        """The DC drive is ramping to zero after a fault (STATUS reports the ramp's value)."""
        return self._ramp is not None

    @property
    def dc_output_v(self) -> float:
        """DC part of the last DAC value."""
        return self._dc_out_v

    @property
    def loop_output_v(self) -> float:
        """DC output of the current loop over the present control period."""
        return self._loop_v

    @property
    def current_loop(self) -> CurrentLoop:
        return self._loop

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

    # ------------------------------------------------------------------ actions of the commands
    def count_rejected(self, code: RejectCode) -> RejectCode:
        self.cmd_rejected = (self.cmd_rejected + 1) & 0xFFFF
        self.last_reject_code = code
        return code

    def count_accepted(self, keepalive: bool) -> None:
        if keepalive:  # keep-alives are not counted (PROTOCOL.md 4.5)
            self.n_keepalives += 1
        else:
            self.cmd_accepted = (self.cmd_accepted + 1) & 0xFFFF

    def kick_watchdog(self) -> None:
        self._wd_armed = True
        self._wd_deadline = (
            None if self.watchdog_timeout_ms == 0 else self.tick + self.watchdog_timeout_ms * self._adc_rate // 1000
        )

    def set_drive(self, mode: DriveMode, voltage_v: float, current_a: float) -> None:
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

    def set_excitation(self, amplitude_v: float, frequency_hz: int) -> None:
        self.exc_amplitude_v = float(amplitude_v)
        if frequency_hz != self.exc_frequency_hz:
            self.exc_frequency_hz = int(frequency_hz)
            self._loop.period_s = self._control_period_ticks() / self._adc_rate
            self._loop_acc = (self.tick, 0.0, 0)

    def set_stream(self, rate_sps: int, start: bool) -> None:
        """Stream rate and on/off; a partial frame never spans a rate change or a restart."""
        if rate_sps != self.stream_rate_sps:
            self.stream_rate_sps = int(rate_sps)
            self.decimator.set_decimation(self._adc_rate // rate_sps, self._adc_rate)
            self.tx.restart_framing()
        if start and not self.streaming:
            self.tx.restart_framing()
        self.streaming = bool(start)

    def fault_causes(self) -> int:
        """Faults whose cause persists: their condition holds over the last 1 ms of samples."""
        tail = self.decimator.recent(min(self._cause_window, self.decimator.end_tick - self.decimator._t0))
        bits = self._fault_conditions(tail.max(axis=1), tail.min(axis=1), self.output_enabled)
        if self._clipped_last and self.output_enabled:
            bits |= FaultCode.SUPPLY_LIMIT.bit
        return bits

    def clear_faults(self, mask: int) -> None:
        # Only faults whose cause is gone are cleared; the others stay latched, unreported.
        # A ramp-down in progress runs to its end.
        cleared = self.fault_bits & int(mask) & ~self.fault_causes()
        for code in _FAULT_ORDER:
            if cleared & code.bit:
                self._set_fault(code, False)

    # ------------------------------------------------------------------ faults
    def _set_fault(self, code: FaultCode, active: bool) -> None:
        """Latch or clear one fault: FAULT frame, and the board's reaction (PROTOCOL.md 4.4)."""
        was = bool(self.fault_bits & code.bit)
        if was == active:
            return
        self.fault_bits ^= code.bit
        self.tx.send_fault(code, active, self.fault_bits, self.sample_counter)
        if not active:
            log.info("node %d: %s fault cleared", self.node_id, code.name.lower())
            return
        if code.bit & _OUTPUT_OFF_FAULTS:
            log.warning("node %d: %s fault, output stage off", self.node_id, code.name.lower())
            self.set_drive(DriveMode.OFF, 0.0, 0.0)
            self._dc_out_v = 0.0
        elif code.bit & _RAMP_FAULTS:
            log.warning("node %d: %s fault, DC drive ramping to zero", self.node_id, code.name.lower())
            if self._ramp is None and (self.drive_mode is not DriveMode.OFF or self._dc_out_v != 0.0):
                self._ramp = (self.tick, self._dc_out_v)

    def raise_internal_fault(self) -> None:
        """For the runner: something went wrong in this board's tick; output off."""
        self._set_fault(FaultCode.INTERNAL, True)

    def status_if_state_changed(self) -> None:
        """STATUS goes out at once on every state change, besides the 10 Hz heartbeat."""
        state = self.state
        if state is not self._reported_state:
            self._send_status()

    def _send_status(self) -> None:
        self.tx.send_status(self)
        self._reported_state = self.state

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
                ext = (
                    ext_all
                    if (ext_all is None or end - self.tick == seg_end - t_start)
                    else _slice_external(ext_all, self.tick - t_start, end - t_start)
                )
                blocks.append(self._step_chunk(end - self.tick, ext))
            self._post_process(t_start, blocks)

    def _steady_current_mode(self) -> bool:
        return (
            self.drive_mode is DriveMode.CURRENT
            and self._ramp is None
            and self._booted
            and not self.fault_bits & _OUTPUT_OFF_FAULTS
            and self.tick % self._control_period_ticks() == 0
        )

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
            self._loop_acc = (tick, _i_code_sum(blk), i_codes.shape[0])
            tick += p
            self.tick = tick
            blocks.append(blk)
        self._dc_out_v = self._loop_v

    def advance_s(self, duration_s: float) -> None:
        self.advance(self.tick + round(duration_s * self._adc_rate))

    def shutdown(self) -> None:
        """Power stage off (used when the simulator stops)."""
        self.set_drive(DriveMode.OFF, 0.0, 0.0)
        self.streaming = False

    def _chunk_end(self, target: int) -> int:
        end = target
        if not self._booted:
            end = min(end, self._boot_end)
        if (
            self._wd_deadline is not None
            and self._wd_armed
            and self._wd_deadline > self.tick
            and not self.fault_bits & _WATCHDOG_BIT
        ):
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
                self.set_drive(
                    mode, value if mode is DriveMode.VOLTAGE else 0.0, value if mode is DriveMode.CURRENT else 0.0
                )
            if self._autostream:
                self.streaming = True
            self.tx.send_info(info_pages(self))  # the INFO record once on entering IDLE
            self.status_if_state_changed()
        if (
            self._wd_armed
            and self._wd_deadline is not None
            and self.tick >= self._wd_deadline
            and not self.fault_bits & _WATCHDOG_BIT
        ):
            self._wd_deadline = None
            self._set_fault(FaultCode.WATCHDOG_TIMEOUT, True)
            self.status_if_state_changed()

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
            # Two periods back to back: any window of up to one period is a slice (no index array).
            self._exc_table2 = np.concatenate((self._exc_table, self._exc_table))
            self._exc_key = key
        table = self._exc_table
        start = (t0 // self._ovs) % table.size
        if start == 0 and n_dac == table.size:
            return table
        if n_dac <= table.size:
            return self._exc_table2[start : start + n_dac]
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
            self._loop_acc = (start, acc + _i_code_sum(blk), cnt + blk.i_codes.shape[0])
        if self._ramp is not None and self.tick >= self._ramp[0] + self._ramp_ticks:
            self._ramp = None
            self.set_drive(DriveMode.OFF, 0.0, 0.0)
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
        if (
            getattr(ext, "contact", None) is None
            and getattr(ext, "x_prescribed_m", None) is None
            and getattr(ext, "added_mass_kg", None) is None
            and not ext.f_ext_n.any()
        ):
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
            cache = (
                tick,
                period,
                np.asarray(self.scenario.drive_offset(ticks / self._adc_rate, DriveMode.CURRENT), dtype=float).ravel(),
            )
            self._offset_cache = cache
        return float(cache[2][(tick - cache[0]) // period])

    def _post_process(self, t0: int, blocks: list) -> None:
        """ADC saturation, over-current, temperature, decimation and SAMPLES, truth and heartbeat
        for ticks ``t0 .. self.tick`` (the concatenation of ``blocks``)."""
        s = self.spec
        dec = self.decimator
        if len(blocks) == 1:
            v_codes, i_codes = blocks[0].v_codes, blocks[0].i_codes
        else:
            v_codes = np.concatenate([b.v_codes for b in blocks])
            i_codes = np.concatenate([b.i_codes for b in blocks])
        dec.append(v_codes, i_codes, t0)
        if len(blocks) == 1 and getattr(blocks[0], "code_max", None) is not None:  # from the plant's kernel
            hi, lo = blocks[0].code_max, blocks[0].code_min
        elif all(getattr(b, "code_max", None) is not None for b in blocks):
            hi = (max(b.code_max[0] for b in blocks), max(b.code_max[1] for b in blocks))
            lo = (min(b.code_min[0] for b in blocks), min(b.code_min[1] for b in blocks))
        else:
            hi = (int(v_codes.max()), int(i_codes.max()))
            lo = (int(v_codes.min()), int(i_codes.min()))
        self.board_temperature_c = s.ambient_c + s.board_thermal_coupling * (
            self._coil_temperature(blocks) - s.ambient_c
        )
        raised = self._fault_conditions(hi, lo, self.output_enabled)
        if self._clipped or any(getattr(b, "n_supply_limited", 0) for b in blocks):  # amplifier clip flag
            raised |= _SUPPLY_LIMIT_BIT
        self._clipped_last, self._clipped = bool(raised & _SUPPLY_LIMIT_BIT), False
        if raised & ~self.fault_bits & _ALL_FAULT_BITS:  # a new one: _set_fault ignores latched ones
            for code in _FAULT_ORDER:  # several at once: one FAULT frame each, in code order
                if raised & code.bit:
                    self._set_fault(code, True)
        k0, out = dec.process(compute=self.streaming)
        if out is not None and out.shape[1]:
            self.tx.push_samples(k0, out)
        if self.collect_truth:
            chunk = pick_truth(t0, self.tick, self.decimation, blocks)
            if chunk is not None:
                self.tx.truth.append(chunk)
        if self.tick >= self._next_heartbeat:
            self._send_status()
            while self._next_heartbeat <= self.tick:
                self._next_heartbeat += self._heartbeat_ticks
        else:
            self.status_if_state_changed()

    def _fault_conditions(self, hi: np.ndarray, lo: np.ndarray, output_on: bool) -> int:
        """Fault bits whose condition holds for ADC code extremes ``hi``, ``lo`` (v, i)."""
        bits = 0
        if output_on and (hi[1] > self._oc_hi or lo[1] < self._oc_lo):
            bits |= _OVER_CURRENT_BIT
        if self.board_temperature_c > self.spec.over_temperature_c:
            bits |= _OVER_TEMPERATURE_BIT
        if hi[0] >= ADC_CODE_MAX or hi[1] >= ADC_CODE_MAX or lo[0] <= 0 or lo[1] <= 0:
            bits |= _ADC_SATURATION_BIT
        return bits

    def _coil_temperature(self, blocks: list) -> float:
        temp = truth_field(blocks[-1].truth, "temperature_c")
        if temp is not None and len(temp):
            self.coil_temperature_c = float(temp[-1])
        return self.coil_temperature_c


def _i_code_sum(blk: Any) -> float:
    """Sum of a block's current codes (the plant's kernel computes it; a stand-in may not)."""
    total = getattr(blk, "i_code_sum", None)
    return float(total) if total is not None else float(np.add.reduce(blk.i_codes, dtype=np.int64))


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
