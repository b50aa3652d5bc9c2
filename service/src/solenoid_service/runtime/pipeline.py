"""One board's estimation chain: ADC codes -> phasors -> L, R -> x -> force -> STATE payloads.

``BoardPipeline.feed`` takes a run of contiguous samples (absolute index of the
first one, raw codes) and returns one :class:`~solenoid_protocol.payloads.State`
per completed demodulation window (one per carrier cycle). It chains the pure
pieces: :func:`solenoid_protocol.codes_to_si` with the board's INFO scaling,
:class:`~.dsp.StreamingDemodulator`, :func:`~.estimation.estimate_inductance`,
the board's :class:`~..estimate.models.Calibration` and a force/motion estimator
from :mod:`.observer`.

Timing. A window describes its centre instant; the direct estimator reports
that instant, the Kalman observer predicts forward to the window's newest
sample (flag PREDICTED). ``t_ns`` is that instant mapped onto the host clock by
the board's :class:`~.ingest.ClockMapper`; ``sample_index`` is the same instant
as a board sample index.

Windows end on frame ends (``align_to_frames``, the default). A board's frames start wherever
its stream happened to start, so a window on the demodulator's own grid (multiples of ``hop``)
would end up to a frame minus one sample before the frame that completes it: its estimate
would be that much older when it can first be computed (0.95 ms at 20 samples per frame and
20 kS/s). So the grid is moved by ``phase`` samples, set by the first frame after a (re)start
(:meth:`reset`), and each frame's newest sample is a window's newest. Both chains see indices
less ``phase`` and the records get it back; the demodulator's phasors then refer to a carrier
phase ``phase`` samples off, which cancels in everything published (``V/I`` ratios, magnitudes).

Quality. Every estimate carries flags; VALID is set only when none of the
invalidating ones is (see ``payloads.INVALIDATING``), so an estimate that
cannot be trusted is published as such, with its numbers, never as a number
that looks valid. Every non-finite number (including one beyond the ``f32``
range of STATE v1) carries NO_ESTIMATE; a reported position outside the
calibration's stroke by more than ``stroke_tolerance_m`` is OUT_OF_RANGE.

Which calibration (:func:`make_pipeline`): a ``calibration_file`` configured for the board;
else the table the board stores (INFO pages 3 and 4, PROTOCOL.md 4.7), if it passes the record's
rules again here (source ``board_table``); else INFO page 2's quadratic (source ``INFO``), with
``calibration_fallback`` saying why a table the board announced was not used.

A calibration the service cannot use (:class:`~.errors.CalibrationError` from
INFO or the configured file) does not stop the board: :func:`make_pipeline`
builds a pipeline without one, which publishes inductance, resistance,
temperature, current and voltage with CAL_UNUSABLE and NaN position and forces,
and carries the reason (``calibration_error``) to health and info.

Two implementations of the chain. The Python/numpy one above is the reference; the compiled one
(:mod:`..estimate.chain`, C) does the same arithmetic from codes to the STATE numbers and flags in
one call per frame, and ``feed`` is then left with the clock mapping and building the records.
Which one a board runs is decided once, when its pipeline is built (``chain``: ``"auto"`` takes
the C chain where the extension is built and supports the configuration, ``"c"`` insists on the
extension, ``"python"`` is the reference), and said in its info (``estimator.chain``).
"""

from __future__ import annotations

import logging
import math

import numpy as np

from solenoid_protocol import (
    ADC_CODE_MAX,
    BoardInfo,
    CalMethod,
    CalRecordStatus,
    FaultCode,
    InfoPage,
    Status,
    calrecord,
    codes_to_si,
)
from solenoid_protocol.codec import CAL_RECORD_MODEL_CURVE
from solenoid_protocol.payloads import INVALIDATING, State, StateFlags

from ..config import ESTIMATION_CHAINS, EstimationConfig
from ..errors import CalibrationError, ConfigError
from ..estimate import chain as cchain
from ..estimate.calfile import load_calibration
from ..estimate.dsp import StreamingDemodulator
from ..estimate.inductance import (
    ALPHA_COPPER_PER_K,
    NoiseSmoother,
    estimate_inductance,
    inductance_std_h,
    temperature_from_resistance,
)
from ..estimate.models import Calibration, DesaturatedCurve, SurfaceCalibration, TableCalibration
from ..estimate.observer import EstimateBatch, estimator_figures, make_estimator, update_batch

log = logging.getLogger(__name__)

WARMUP_ESTIMATES = 20  # windows after (re)start during which the observer is converging

# Plain ints: IntFlag arithmetic on numpy arrays goes through enum machinery per operation.
_SAT, _GAP, _IDC, _OOR = (
    int(StateFlags.ADC_SATURATED),
    int(StateFlags.AFTER_GAP),
    int(StateFlags.IDC_TOO_SMALL),
    int(StateFlags.OUT_OF_RANGE),
)
_FAULT, _STALE, _PRED, _WARM, _VALID = (
    int(StateFlags.BOARD_FAULT),
    int(StateFlags.STALE),
    int(StateFlags.PREDICTED),
    int(StateFlags.WARMUP),
    int(StateFlags.VALID),
)
_NOEST, _CALBAD, _LOWC = int(StateFlags.NO_ESTIMATE), int(StateFlags.CAL_UNUSABLE), int(StateFlags.LOW_CARRIER)
_INVALIDATING = int(INVALIDATING)
_DRIVE_WD, _WD_BIT = int(StateFlags.DRIVE_WATCHDOG), int(FaultCode.WATCHDOG_TIMEOUT.bit)
# STATE v1 carries f32: a larger finite float64 would be infinity on the wire (and struct refuses it).
_F32_MAX = float(np.finfo(np.float32).max)


def _wire(columns) -> np.ndarray:
    """The numbers of a STATE as one (n_fields, n) float64 array, with every value beyond the f32
    range made infinite (what STATE v1 carries of it)."""
    a = np.vstack(columns).astype(np.float64, copy=False)
    big = np.abs(a) > _F32_MAX  # (NaN compares False, without a warning)
    return np.where(big, np.copysign(np.inf, a), a) if big.any() else a


class BoardPipeline:
    """The estimation chain of one board (not thread-safe; the daemon serialises calls)."""

    def __init__(
        self,
        info: BoardInfo,
        calibration: Calibration | None,
        *,
        fs_hz: float,
        f_carrier_hz: float,
        inductance_method: str = "impedance",
        force_estimator: str = "kalman",
        min_idc_a: float = 0.01,
        measurement_noise_m: float = 10e-6,
        calibration_source: str = "INFO",
        stroke_tolerance_m: float = EstimationConfig.stroke_tolerance_m,
        calibration_error: str | None = None,
        min_carrier_current_lsb: float = EstimationConfig.min_carrier_current_lsb,
        max_position_std_m: float = EstimationConfig.max_position_std_m,
        noise_smoothing_windows: int = EstimationConfig.noise_smoothing_windows,
        estimator_options: dict | None = None,
        chain: str = "auto",
        calibration_fallback: str | None = None,
        board_table: dict | None = None,
        align_to_frames: bool = True,
    ) -> None:
        if (calibration is None) != (calibration_error is not None):
            raise ValueError("give either a calibration or the reason there is none (calibration_error)")
        tol = float(stroke_tolerance_m)
        if not 0.0 <= tol < math.inf:
            raise ValueError(f"stroke_tolerance_m must be finite and >= 0, got {stroke_tolerance_m!r}")
        self.info = info
        self.calibration = calibration
        self.calibration_source = calibration_source
        self.calibration_error = calibration_error
        #: Why the board's stored table is not the calibration in use although INFO announced one.
        self.calibration_fallback = calibration_fallback
        #: The stored table's identity (crc32, date, method, dims) when it is in use or was refused.
        self.board_table = board_table
        self.stroke_tolerance_m = tol
        floor_lsb, max_std = float(min_carrier_current_lsb), float(max_position_std_m)
        if not 0.0 <= floor_lsb < math.inf:
            raise ValueError(f"min_carrier_current_lsb must be finite and >= 0, got {min_carrier_current_lsb!r}")
        if not 0.0 < max_std <= math.inf:
            raise ValueError(f"max_position_std_m must be > 0, got {max_position_std_m!r}")
        self.max_position_std_m = max_std
        # LOW_CARRIER gates on the residual noise averaged over this board's recent windows, not on
        # one window's (estimate/inductance.py, "Noise of the inductance"); ValueError if K < 1.
        self.noise = NoiseSmoother(noise_smoothing_windows)
        # The floor in amperes, from the board's own ADC scaling (INFO page 1): a few LSB of
        # carrier is quantisation, not a measurement, whatever the residual says.
        self.min_carrier_current_a = floor_lsb * abs(float(info.scaling.current_scale_a_per_lsb))
        self.fs_hz = float(fs_hz)
        self.f_carrier_hz = float(f_carrier_hz)
        self.method = inductance_method
        self.min_idc_a = float(min_idc_a)
        self.demod = StreamingDemodulator(fs_hz=self.fs_hz, f_carrier_hz=self.f_carrier_hz)
        spf = int(getattr(info.identity, "samples_per_frame", 0) or 0)
        #: Samples per SAMPLES frame when windows are aligned to frames (module docstring), else None.
        self.frame_samples = spf if align_to_frames and spf > 0 else None
        self.phase = 0  # samples the grid is moved by (the chains see index - phase); see reset()
        self.estimator_name = force_estimator
        # (without a calibration nothing is predicted: L, R, ... describe the window's centre)
        self.predicts = force_estimator == "kalman" and calibration is not None
        if calibration is None:
            # Without a calibration there is no position, hence nothing for an estimator to do; the
            # coil's resistance and temperature still come from INFO's constants where they are usable.
            self.estimator = None
            self._temperature = _info_temperature(info)
            self._r_nominal_ohm = _usable_positive(getattr(info.calibration, "r_nominal_ohm", math.nan))
            self._stroke_m = (math.nan, math.nan)
            self._select_chain(chain)
            self.reset()
            return
        opts = (
            {"position_noise_m": measurement_noise_m, "lookahead_s": self.demod.delay_s}
            if force_estimator == "kalman"
            else {}
        )
        opts.update(estimator_options or {})
        self.estimator = make_estimator(force_estimator, calibration, **opts)
        self.measurement_noise_m = float(measurement_noise_m)
        self._temperature = calibration.temperature_c
        self._r_nominal_ohm = float(calibration.r_nominal_ohm)
        self._stroke_m = (calibration.stroke_min_m - tol, calibration.stroke_max_m + tol)
        if abs(calibration.cal_frequency_hz - self.f_carrier_hz) > 1e-6 * self.f_carrier_hz:
            log.warning(
                "board %d: calibration measured at %.0f Hz but the carrier is %.0f Hz; inductance differs "
                "with frequency (eddy currents)",
                info.identity.serial_number,
                calibration.cal_frequency_hz,
                self.f_carrier_hz,
            )
        self._select_chain(chain)
        self.reset()

    def _select_chain(self, chain: str) -> None:
        """Build the compiled chain where it is asked for and can run this configuration."""
        if chain not in ESTIMATION_CHAINS:
            raise ConfigError(f"estimation.chain: expected one of {', '.join(ESTIMATION_CHAINS)}, got {chain!r}")
        self._chain = None
        self.chain_reason: str | None = None  # why the Python chain runs, when it was not asked for
        if chain == "python":
            self.chain = "python"
            return
        if not cchain.available():
            if chain == "c":
                raise ConfigError(
                    f"estimation.chain = 'c' but the compiled chain is not built: {cchain.import_error()}"
                )
            self.chain, self.chain_reason = "python", f"the compiled chain is not built ({cchain.import_error()})"
            return
        why = cchain.unsupported(self.calibration, self.estimator, self.method)
        if why is not None:
            # Not an error even when "c" was asked for: the board still estimates, on the reference.
            (log.warning if chain == "c" else log.info)(
                "board %d: the compiled chain does not support %s; this board runs the Python chain",
                self.info.identity.serial_number,
                why,
            )
            self.chain, self.chain_reason = "python", f"the compiled chain does not support {why}"
            return
        temp = None
        if self.calibration is not None:
            cal = self.calibration
            temp = (float(cal.r_nominal_ohm), float(cal.r_reference_c), float(cal.temp_coefficient_per_k))
        else:
            c = self.info.calibration
            try:
                r_ref, t_ref = float(c.r_nominal_ohm), float(c.r_reference_c)
                temperature_from_resistance(1.0, r_ref, t_ref, ALPHA_COPPER_PER_K)
                temp = (r_ref, t_ref, ALPHA_COPPER_PER_K)
            except (TypeError, ValueError):
                temp = None
        params = cchain.chain_params(
            scaling=self.info.scaling,
            code_max=ADC_CODE_MAX,
            demod=self.demod,
            f_carrier_hz=self.f_carrier_hz,
            method=self.method,
            min_idc_a=self.min_idc_a,
            r_initial_ohm=self._r_nominal_ohm,
            temperature=temp,
            calibration=self.calibration,
            estimator=self.estimator,
            predicts=self.predicts,
            stroke_m=self._stroke_m,
            min_carrier_current_a=self.min_carrier_current_a,
            max_position_std_m=self.max_position_std_m,
            noise_smoothing_windows=self.noise.windows,
            flags={
                "sat": _SAT,
                "gap": _GAP,
                "idc": _IDC,
                "oor": _OOR,
                "pred": _PRED,
                "warm": _WARM,
                "valid": _VALID,
                "noest": _NOEST,
                "calbad": _CALBAD,
                "lowc": _LOWC,
                "invalidating": _INVALIDATING,
            },
            warmup_estimates=WARMUP_ESTIMATES,
            f32_max=_F32_MAX,
        )
        self._chain = cchain.make_chain(params)
        self.chain = "c"

    def reset(self) -> None:
        """Forget all stream state (board reset or stream restart)."""
        if self._chain is not None:
            self._chain.reset()
        self.demod.reset()
        self.noise.reset()
        if self.estimator is not None:
            self.estimator.reset()
        self._r_last = self._r_nominal_ohm
        self._sat_indices = np.zeros(0, dtype=np.int64)  # recent saturated sample indices
        self._used_total = 0  # measurements used since the estimator last (re)started
        self._gap_flag_pending = False
        self._seq = 0
        self._phase_set = self.frame_samples is None  # the next feed sets the phase when aligning
        self.phase = 0
        self.last_valid_position_m: float | None = None
        self.last_position_std_m = np.zeros(0)  # predicted sigma_x of the last batch (m), for tools
        self._std_stale = False

    # ------------------------------------------------------------------ main path
    def feed(
        self,
        first_index: int,
        v_codes: np.ndarray,
        i_codes: np.ndarray,
        *,
        after_gap: bool,
        status: Status | None,
        clock,
        stale: bool = False,
    ) -> list[State]:
        """Estimates for every window the new samples complete (vectorised over windows).

        ``first_index`` is the board's absolute index of the first sample; with frame alignment
        the first call after :meth:`reset` must start on a frame (the session's runs do)."""
        if not self._phase_set:
            # The window whose newest sample is this frame's newest: W - 1 samples back from it.
            spf, dm = int(self.frame_samples or 0), self.demod
            phase = (int(first_index) + spf - dm.window_samples) % dm.hop
            # (a shift the other way where this one would take the stream below index 0)
            self.phase = phase if phase <= first_index else phase - dm.hop
            self._phase_set = True
        first_index = int(first_index) - self.phase
        if self._chain is not None:
            return self._feed_c(first_index, v_codes, i_codes, after_gap, status, clock, stale)
        v_codes = np.asarray(v_codes)
        i_codes = np.asarray(i_codes)
        sat = (v_codes == 0) | (v_codes == ADC_CODE_MAX) | (i_codes == 0) | (i_codes == ADC_CODE_MAX)
        if sat.any():
            self._sat_indices = np.concatenate([self._sat_indices, first_index + np.flatnonzero(sat)])
        if after_gap:
            self._gap_flag_pending = True
        v, i = codes_to_si(v_codes, i_codes, self.info.scaling)
        d = self.demod.feed(v, i, int(first_index))
        n = len(d)
        if n == 0:
            return []
        est = estimate_inductance(
            d, self.f_carrier_hz, method=self.method, min_idc_a=self.min_idc_a, r_dc_initial_ohm=self._r_last
        )
        r_last = est.last_resistance_ohm
        if math.isfinite(r_last):
            self._r_last = r_last
        temp_c = self._temperature(est.resistance_ohm)

        start = d.start_index.astype(np.int64)
        end = d.end_index.astype(np.int64)
        flags = np.zeros(n, dtype=np.int64)
        satw = np.zeros(n, dtype=bool)
        if self._sat_indices.size:
            # a saturated sample inside [start, end] of a window
            satw = np.searchsorted(self._sat_indices, end, "right") > np.searchsorted(self._sat_indices, start, "left")
            self._sat_indices = self._sat_indices[self._sat_indices >= end[-1] - 2 * self.demod.window_samples]
        flags[satw] |= _SAT
        gap = np.asarray(d.after_gap, dtype=bool).copy()
        if self._gap_flag_pending:
            gap[0] = True
            self._gap_flag_pending = False
        flags[gap] |= _GAP
        # the noise the gate believes: the board's recent windows' (restarted after a gap), never
        # less than this window's own
        v_var, i_var = self.noise.update(d.v_resid_rms_v, d.i_resid_rms_a, restart=gap, skip=satw)
        sigma_l = inductance_std_h(
            d,
            est.inductance_h,
            method=self.method,
            trend_order=self.demod.trend_order,
            n_harmonics=self.demod.n_harmonics,
            v_noise_var_v2=v_var,
            i_noise_var_a2=i_var,
        )
        # not (>=): a NaN amplitude is no carrier either
        low_carrier = ~(np.abs(d.i_ac_a) >= self.min_carrier_current_a)
        if self.method == "eq18":
            flags[np.asarray(est.idc_too_small, dtype=bool)] |= _IDC
        if status is not None:
            # The watchdog only forces the DC drive to zero; the excitation and the stream go on, so
            # it is reported (DRIVE_WATCHDOG) but never invalidates. Any other latched fault does.
            if status.fault_bits & ~_WD_BIT:
                flags |= _FAULT
            if status.fault_bits & _WD_BIT:
                flags |= _DRIVE_WD
        if stale:
            flags |= _STALE
        if self.predicts:
            report_index = end.astype(np.float64)
            flags |= _PRED
        else:
            report_index = np.asarray(d.center_index, dtype=np.float64)
        if self.calibration is None:
            e = _no_estimate(n)
            flags |= _CALBAD
            self.last_position_std_m = np.full(n, np.nan)
        else:
            e = self._estimate(d, est, satw, flags, report_index, sigma_l, low_carrier)
        flags[low_carrier] |= _LOWC
        numbers = _wire(
            (
                e.position_m,
                e.velocity_m_s,
                e.force_ext_n,
                e.force_mag_n,
                est.inductance_h,
                est.resistance_ohm,
                temp_c,
                d.i_dc_a,
                d.v_dc_v,
            )
        )
        finite = np.isfinite(numbers).all(axis=0)
        flags[~finite] |= _NOEST
        x = numbers[0]
        if self.calibration is not None:
            # The observer may predict (or a calibration's range reach) beyond the mechanical stops:
            # a position the mover cannot have is not a valid one, however good the measurement.
            flags[(x < self._stroke_m[0]) | (x > self._stroke_m[1])] |= _OOR
        ok = ((flags & _INVALIDATING) == 0) & finite & (e.measurement_used | self.predicts)
        flags[ok] |= _VALID
        if ok.any():
            self.last_valid_position_m = float(x[np.flatnonzero(ok)[-1]])
        # The board's own index again (rounded before the shift, as the compiled chain does: a
        # centre at k + 0.5 rounds to even in the shifted numbering).
        sidx = np.round(report_index).astype(np.int64) + self.phase
        t_ns = clock.to_host_ns(report_index + self.phase)
        seq0 = self._seq
        self._seq = (self._seq + n) & 0xFFFFFFFF
        cols = (flags.tolist(), t_ns.tolist(), sidx.tolist(), *numbers.tolist())
        return [
            State(fl, (seq0 + k) & 0xFFFFFFFF, tn, si, x, vel, fe, fm, li, r, tc, idc, vdc)
            for k, (fl, tn, si, x, vel, fe, fm, li, r, tc, idc, vdc) in enumerate(zip(*cols))
        ]

    def _feed_c(self, first_index, v_codes, i_codes, after_gap, status, clock, stale) -> list[State]:
        """:meth:`feed` on the compiled chain: the same records (tests/service_dsp/test_chain_equal.py)."""
        extra = _STALE if stale else 0
        if status is not None:
            # as in feed: the watchdog is reported, any other latched fault invalidates
            if status.fault_bits & ~_WD_BIT:
                extra |= _FAULT
            if status.fault_bits & _WD_BIT:
                extra |= _DRIVE_WD
        v = v_codes if type(v_codes) is np.ndarray and v_codes.flags.c_contiguous else np.ascontiguousarray(v_codes)
        i = i_codes if type(i_codes) is np.ndarray and i_codes.flags.c_contiguous else np.ascontiguousarray(i_codes)
        rows, last_valid = self._chain.feed(int(first_index), v, i, extra, bool(after_gap))
        if not rows:
            return []
        if last_valid is not None:
            self.last_valid_position_m = last_valid
        self._std_stale = True
        ph = self.phase  # rows carry the shifted indices (report as float, sample_index as int)
        if len(rows) == 1:  # the usual frame: one window, the clock's scalar path
            r = rows[0]
            return [State(r[0], r[1], clock.to_host_ns(r[2] + ph), r[3] + ph, *r[4:])]
        t_ns = clock.to_host_ns(np.array([r[2] for r in rows]) + ph).tolist()
        return [State(r[0], r[1], t, r[3] + ph, *r[4:]) for r, t in zip(rows, t_ns)]

    @property
    def last_position_std_m(self) -> np.ndarray:
        """Predicted sigma_x (m) of each window of the last batch, for tools (NaN without a calibration)."""
        if self._chain is not None and self._std_stale:
            self._last_position_std_m = np.array(self._chain.last_position_std(), dtype=np.float64)
            self._std_stale = False
        return self._last_position_std_m

    @last_position_std_m.setter
    def last_position_std_m(self, value: np.ndarray) -> None:
        self._last_position_std_m = value

    def _estimate(
        self,
        d,
        est,
        satw: np.ndarray,
        flags: np.ndarray,
        report_index: np.ndarray,
        sigma_l: np.ndarray,
        low_carrier: np.ndarray,
    ) -> EstimateBatch:
        """Position from inductance, then the force/motion estimator; sets OUT_OF_RANGE and WARMUP,
        and adds to ``low_carrier`` (in place) the windows whose predicted position noise is too large."""
        pos = self.calibration.position.evaluate(est.inductance_h, d.i_dc_a)
        lvalid = np.asarray(est.valid, dtype=bool)
        in_range = np.asarray(pos.in_range, dtype=bool)
        flags[lvalid & ~in_range] |= _OOR
        x_meas = np.asarray(pos.position_m, dtype=np.float64)
        # sigma_x = sigma_L / |dL/dx| (estimation module docstring). Only where the position is
        # in range: elsewhere the slope is NaN and OUT_OF_RANGE already says why.
        with np.errstate(divide="ignore", invalid="ignore"):
            sigma_x = np.asarray(sigma_l, dtype=np.float64) / np.abs(np.asarray(pos.dl_dx_h_per_m, dtype=np.float64))
        self.last_position_std_m = sigma_x
        low_carrier |= in_range & ~(sigma_x <= self.max_position_std_m)
        # A noisy window is kept out of the observer too: it would drag the state by the noise.
        measured = lvalid & in_range & ~satw & np.isfinite(x_meas) & ~low_carrier
        t_meas = d.center_index / self.fs_hz
        e = update_batch(
            self.estimator, t_meas, x_meas, d.i_dc_a, measured, report_index / self.fs_hz if self.predicts else None
        )
        used = np.asarray(e.measurement_used, dtype=bool)
        # WARMUP until WARMUP_ESTIMATES measurements have been used since the estimator last started,
        # counting earlier batches. A Kalman filter that has no state (not yet initialised, or reset
        # after its state went non-finite) reports NaN: it starts again from the next measurement,
        # so the count restarts there too (without this, such NaN records carried only PREDICTED).
        count = np.cumsum(used)
        used_before = self._used_total + np.concatenate([[0], count[:-1]])
        if self.predicts:
            lost = ~np.isfinite(e.position_m)
            if lost.any():
                last_lost = np.maximum.accumulate(np.where(lost, np.arange(len(used)), -1))
                base = np.where(last_lost >= 0, count[np.maximum(last_lost, 0)], 0)
                # windows after the newest loss count from it; windows up to it, from the batch start
                used_before = np.where(last_lost >= 0, np.concatenate([[0], count[:-1]]) - base, used_before)
                used_before[lost] = 0
        flags[used_before < WARMUP_ESTIMATES] |= _WARM
        self._used_total = int(used_before[-1]) + int(used[-1])
        return e

    # ------------------------------------------------------------------ helpers for commands/info
    @property
    def force_to_current(self):
        """``f -> I`` with ``F_mag = (alpha/2)|dL/dx(x, I)| I^2`` at the last valid position; None
        without one.

        The quadratic's ``dL/dx`` does not depend on the current: one division. A table's or a
        surface's does (saturation) and is defined only up to the largest calibrated current: the
        force per A^2 is taken at the current being solved for, held inside the calibrated range
        (its edge value beyond, as the force law does), by fixed-point iteration from the middle
        of the range. It converges in a few steps (``|dL/dx|`` changes a few per cent over the
        range). (Taken at 1 A, as it was, a table had no ``dL/dx``: every force command was
        refused as needing ``nan`` A.)
        """
        x = self.last_valid_position_m
        if x is None or self.calibration is None:
            return None
        cal = self.calibration
        pos = cal.position
        if isinstance(pos, TableCalibration):
            i_lo, i_hi = float(pos.current_a[0]), float(pos.current_a[-1])
        elif isinstance(pos, SurfaceCalibration):
            i_lo, i_hi = 0.0, float(pos.i_max_a)
        else:  # the quadratic: no current dependence
            i_lo = i_hi = 1.0

        def per_a2(i_a: float) -> float:
            ie = min(max(abs(i_a), i_lo), i_hi)
            if ie <= 0.0:
                ie = 0.5 * i_hi
            return float(cal.force_mag_n(x, ie)) / (ie * ie)

        def convert(force_n: float) -> float:
            f = max(float(force_n), 0.0)
            i = 0.5 * (i_lo + i_hi)
            for _ in range(20):
                f_unit = per_a2(i)
                if not f_unit > 0:  # NaN too
                    return float("nan")
                i_new = math.sqrt(f / f_unit)
                if abs(i_new - i) <= 1e-9:
                    return i_new
                i = i_new
            return i

        return convert

    def calibration_dict(self) -> dict:
        from ..estimate.calfile import dumps_calibration

        usable = self.calibration is not None
        return {
            "source": self.calibration_source,
            "usable": usable,
            "error": self.calibration_error,
            "fallback_reason": self.calibration_fallback,
            "board_table": self.board_table,
            "toml": dumps_calibration(self.calibration) if usable else None,
            "inductance_method": self.method,
            "force_estimator": self.estimator_name,
            "fs_hz": self.fs_hz,
            "f_carrier_hz": self.f_carrier_hz,
            "stroke_tolerance_m": self.stroke_tolerance_m,
            "estimator": self.estimator_dict(),
        }

    def estimator_dict(self) -> dict:
        """The force/motion estimator, its setting and its steady-state delay and noise (PROTOCOL.md, info).

        Computed once per pipeline (a few hundred ms of numpy: the first info request pays it) from
        the calibration's mass and spring, the configured position noise and the window timing;
        ``None`` figures without a calibration.
        """
        cached = self.__dict__.get("_estimator_dict")
        if cached is not None:
            return cached
        if self.estimator is None:
            d = {
                "name": self.estimator_name,
                "force_delay_s": None,
                "force_rw_delay_s": None,
                "force_noise_n": None,
                "position_delay_s": None,
                "position_noise_m": None,
            }
        else:
            try:
                d = estimator_figures(
                    self.estimator,
                    position_noise_m=self.measurement_noise_m,
                    dt_s=self.demod.hop / self.fs_hz,
                    lookahead_s=self.demod.delay_s if self.predicts else 0.0,
                    window_s=self.demod.window_samples / self.fs_hz,
                )
            except (ValueError, ArithmeticError, np.linalg.LinAlgError) as err:
                # A calibration the estimator runs with but the steady-state analysis cannot (e.g. a
                # negative stiffness): the figures are unknown, never made up.
                log.warning("board %d: estimator figures unavailable: %s", self.info.identity.serial_number, err)
                d = {
                    "name": self.estimator_name,
                    "force_delay_s": None,
                    "force_rw_delay_s": None,
                    "force_noise_n": None,
                    "position_delay_s": None,
                    "position_noise_m": None,
                }
        d = {**d, "chain": self.chain, "chain_reason": self.chain_reason}
        self._estimator_dict = d
        return d

    @property
    def calibration_status(self) -> dict:
        """Where the calibration came from, whether it is usable, and why not (for health)."""
        return {
            "source": self.calibration_source,
            "usable": self.calibration is not None,
            "error": self.calibration_error,
            "fallback_reason": self.calibration_fallback,
            "board_table": self.board_table,
        }


def _usable_positive(v) -> float:
    v = float(v)
    return v if math.isfinite(v) and v > 0 else math.nan


def _info_temperature(info: BoardInfo):
    """Coil temperature from INFO's resistance constants alone (no usable calibration); NaN if unusable."""
    c = info.calibration
    try:
        r_ref, t_ref = float(c.r_nominal_ohm), float(c.r_reference_c)
        temperature_from_resistance(1.0, r_ref, t_ref, ALPHA_COPPER_PER_K)  # validates the constants
    except (TypeError, ValueError):
        return lambda r_ohm: np.full(np.shape(r_ohm), np.nan)
    return lambda r_ohm: temperature_from_resistance(r_ohm, r_ref, t_ref, ALPHA_COPPER_PER_K)


def _no_estimate(n: int) -> EstimateBatch:
    nan = np.full(n, np.nan)
    return EstimateBatch(nan, nan, nan, nan, nan, nan, np.zeros(n, dtype=bool))


BOARD_TABLE_SOURCE = "board_table"


def board_table_calibration(info: BoardInfo) -> tuple[Calibration | None, dict | None, str | None]:
    """The board's stored table as a :class:`Calibration`, with its identity, or why not.

    Returns ``(calibration, identity, fallback_reason)``: ``(None, None, None)`` when the board
    has no record (a board of the first release, or page 3 says absent); ``(None, identity,
    reason)`` when it has one the service must not use (incomplete, failing the record rules of
    PROTOCOL.md 4.8, e.g. its CRC, or not a usable table). The table gives ``x(L, I)`` and the
    stroke; the mechanics (alpha, spring, mass, resistance) are page 2's, the record has none.
    """
    rec = info.cal_record
    if rec is None and int(info.identity.n_pages) > int(InfoPage.CAL_RECORD):
        # The board announced pages 3 and 4 but page 3 never came (the session gave up waiting).
        return (
            None,
            None,
            f"board announced {info.identity.n_pages} INFO pages but its record header (page 3) never arrived",
        )
    if rec is None or not rec.cal_rec_present:
        return None, None, None
    ident = {
        "crc32": f"{int(rec.cal_rec_crc32):08x}",
        "date_unix_s": int(rec.cal_rec_date_unix_s),
        "method": CalMethod(rec.cal_rec_method).name.lower()
        if rec.cal_rec_method in {int(m) for m in CalMethod}
        else int(rec.cal_rec_method),
        "n_l": int(rec.cal_rec_n_l),
        "n_i": int(rec.cal_rec_n_i),
        "model": "curve" if int(rec.cal_rec_model) == CAL_RECORD_MODEL_CURVE else "table",
    }
    if info.cal_data is None:
        return None, ident, "board table incomplete: not every INFO page 4 chunk arrived"
    status = calrecord.check_record(rec, info.cal_data)
    if status is not CalRecordStatus.OK:
        return None, ident, f"board table refused: {status.name.lower()}"
    table = calrecord.CalRecord.from_words(rec, info.cal_data)
    c = info.calibration
    try:
        curve = None
        if table.model == CAL_RECORD_MODEL_CURVE:
            # expanded onto the grid a --self file's table has, so that plug and play runs on the
            # table the file would give (estimate.models.DesaturatedCurve.table)
            curve = DesaturatedCurve(table.inductance_h, table.position_m[0], table.saturation_per_a2, table.i_max_a)
            position = curve.table()
        else:
            position = TableCalibration(table.inductance_h, table.current_a, table.position_m)
        cal = Calibration(
            position=position,
            desaturated=curve,
            alpha=c.alpha,
            spring_k_n_per_m=c.spring_k_n_per_m,
            mass_kg=c.mass_kg,
            x0_m=c.x0_m,
            r_nominal_ohm=c.r_nominal_ohm,
            r_reference_c=c.r_reference_c,
            stroke_min_m=table.stroke_min_m,
            stroke_max_m=table.stroke_max_m,
            cal_frequency_hz=table.frequency_hz,
            description=f"board table crc32 {ident['crc32']}, {ident['method']}, date {ident['date_unix_s']}",
        )
    except CalibrationError as err:
        return None, ident, f"board table unusable: {err}"
    return cal, ident, None


def make_pipeline(session) -> BoardPipeline:
    """Pipeline factory used by the daemon: the configured calibration file, else the board's
    stored table (INFO pages 3, 4), else INFO page 2's quadratic -> pipeline."""
    cfg = session.cfg
    info = session.info
    ov = cfg.board_override(session.serial, session.node, session.channel)
    cal: Calibration | None = None
    error = None
    fallback = None
    ident = None
    try:
        if ov is not None and ov.calibration_file:
            source = str(ov.calibration_file)
            cal = load_calibration(ov.calibration_file)
        else:
            cal, ident, fallback = board_table_calibration(info)
            if cal is not None:
                source = BOARD_TABLE_SOURCE
            else:
                if fallback is not None:
                    log.warning("board %s: %s; using INFO page 2's quadratic", session.name, fallback)
                source = "INFO"
                cal = Calibration.from_info(info.calibration)
    except CalibrationError as err:
        # Not silence: the board still gives L, R, temperature, current and voltage (CAL_UNUSABLE),
        # and health and info say why its position cannot be had.
        error = str(err)
        log.error(
            "board %s: calibration (%s) unusable: %s; publishing inductance, resistance, temperature, "
            "current and voltage only, flagged CAL_UNUSABLE",
            session.name,
            source,
            error,
        )
    return BoardPipeline(
        info,
        cal,
        fs_hz=float(session.stream_rate_sps),
        f_carrier_hz=float(session.excitation_frequency_hz),
        inductance_method=cfg.estimation.inductance_method,
        force_estimator=cfg.estimation.force_estimator,
        min_idc_a=cfg.estimation.min_idc_a,
        measurement_noise_m=cfg.estimation.measurement_noise_m,
        calibration_source=source,
        stroke_tolerance_m=cfg.estimation.stroke_tolerance_m,
        calibration_error=error,
        min_carrier_current_lsb=cfg.estimation.min_carrier_current_lsb,
        max_position_std_m=cfg.estimation.max_position_std_m,
        noise_smoothing_windows=cfg.estimation.noise_smoothing_windows,
        estimator_options=estimator_options(cfg.estimation),
        chain=cfg.estimation.chain,
        calibration_fallback=fallback,
        board_table=ident,
    )


def estimator_options(est: EstimationConfig) -> dict:
    """The [estimation] options of the configured force estimator, as its keyword arguments."""
    if est.force_estimator == "direct":
        return {"cutoff_hz": est.direct_cutoff_hz}
    return {"force_rate_noise_n_per_sqrt_s": est.kalman_force_rate_noise_n_per_sqrt_s}
