"""One board's estimation chain: ADC codes -> phasors -> L, R -> x -> force -> STATE payloads.

``BoardPipeline.feed`` takes a run of contiguous samples (absolute index of the
first one, raw codes) and returns one :class:`~solenoid_protocol.payloads.State`
per completed demodulation window (one per carrier cycle). It chains the pure
pieces: :func:`solenoid_protocol.codes_to_si` with the board's INFO scaling,
:class:`~.dsp.StreamingDemodulator`, :func:`~.estimation.estimate_inductance`,
the board's :class:`~.calibration.Calibration` and a force/motion estimator
from :mod:`.observer`.

Timing. A window describes its centre instant; the direct estimator reports
that instant, the Kalman observer predicts forward to the window's newest
sample (flag PREDICTED). ``t_ns`` is that instant mapped onto the host clock by
the board's :class:`~.ingest.ClockMapper`; ``sample_index`` is the same instant
as a board sample index.

Quality. Every estimate carries flags; VALID is set only when none of the
invalidating ones is (see ``payloads.INVALIDATING``), so an estimate that
cannot be trusted is published as such, with its numbers, never as a number
that looks valid.
"""
from __future__ import annotations

import logging
import math

import numpy as np

from solenoid_protocol import ADC_CODE_MAX, BoardInfo, FaultCode, Status, codes_to_si
from solenoid_protocol.payloads import INVALIDATING, State, StateFlags

from .calibration import Calibration, load_calibration
from .dsp import StreamingDemodulator
from .estimation import estimate_inductance
from .observer import make_estimator, update_batch

log = logging.getLogger(__name__)

WARMUP_ESTIMATES = 20  # windows after (re)start during which the observer is converging

# Plain ints: IntFlag arithmetic on numpy arrays goes through enum machinery per operation.
_SAT, _GAP, _IDC, _OOR = (int(StateFlags.ADC_SATURATED), int(StateFlags.AFTER_GAP), int(StateFlags.IDC_TOO_SMALL),
                          int(StateFlags.OUT_OF_RANGE))
_FAULT, _STALE, _PRED, _WARM, _VALID = (int(StateFlags.BOARD_FAULT), int(StateFlags.STALE), int(StateFlags.PREDICTED),
                                        int(StateFlags.WARMUP), int(StateFlags.VALID))
_INVALIDATING = int(INVALIDATING)
_DRIVE_WD, _WD_BIT = int(StateFlags.DRIVE_WATCHDOG), int(FaultCode.WATCHDOG_TIMEOUT.bit)


class BoardPipeline:
    """The estimation chain of one board (not thread-safe; the daemon serialises calls)."""

    def __init__(self, info: BoardInfo, calibration: Calibration, *, fs_hz: float, f_carrier_hz: float,
                 inductance_method: str = "impedance", force_estimator: str = "kalman", min_idc_a: float = 0.01,
                 measurement_noise_m: float = 10e-6, calibration_source: str = "INFO") -> None:
        self.info = info
        self.calibration = calibration
        self.calibration_source = calibration_source
        self.fs_hz = float(fs_hz)
        self.f_carrier_hz = float(f_carrier_hz)
        self.method = inductance_method
        self.min_idc_a = float(min_idc_a)
        self.demod = StreamingDemodulator(fs_hz=self.fs_hz, f_carrier_hz=self.f_carrier_hz)
        self.estimator_name = force_estimator
        opts = {"position_noise_m": measurement_noise_m, "lookahead_s": self.demod.delay_s} \
            if force_estimator == "kalman" else {}
        self.estimator = make_estimator(force_estimator, calibration, **opts)
        self.predicts = force_estimator == "kalman"
        if abs(calibration.cal_frequency_hz - self.f_carrier_hz) > 1e-6 * self.f_carrier_hz:
            log.warning("board %d: calibration measured at %.0f Hz but the carrier is %.0f Hz; inductance differs "
                        "with frequency (eddy currents)", info.identity.serial_number, calibration.cal_frequency_hz,
                        self.f_carrier_hz)
        self.reset()

    def reset(self) -> None:
        """Forget all stream state (board reset or stream restart)."""
        self.demod.reset()
        self.estimator.reset()
        self._r_last = float(self.calibration.r_nominal_ohm)
        self._sat_indices = np.zeros(0, dtype=np.int64)  # recent saturated sample indices
        self._used_total = 0
        self._gap_flag_pending = False
        self._seq = 0
        self.last_valid_position_m: float | None = None

    # ------------------------------------------------------------------ main path
    def feed(self, first_index: int, v_codes: np.ndarray, i_codes: np.ndarray, *, after_gap: bool,
             status: Status | None, clock, stale: bool = False) -> list[State]:
        """Estimates for every window the new samples complete (vectorised over windows)."""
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
        est = estimate_inductance(d, self.f_carrier_hz, method=self.method, min_idc_a=self.min_idc_a,
                                  r_dc_initial_ohm=self._r_last)
        r_last = est.last_resistance_ohm
        if math.isfinite(r_last):
            self._r_last = r_last
        pos = self.calibration.position.evaluate(est.inductance_h, d.i_dc_a)
        temp_c = self.calibration.temperature_c(est.resistance_ohm)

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
        if self.method == "eq18":
            flags[np.asarray(est.idc_too_small, dtype=bool)] |= _IDC
        lvalid = np.asarray(est.valid, dtype=bool)
        in_range = np.asarray(pos.in_range, dtype=bool)
        flags[lvalid & ~in_range] |= _OOR
        if status is not None:
            # The watchdog only forces the DC drive to zero; the excitation and the stream go on, so
            # it is reported (DRIVE_WATCHDOG) but never invalidates. Any other latched fault does.
            if status.fault_bits & ~_WD_BIT:
                flags |= _FAULT
            if status.fault_bits & _WD_BIT:
                flags |= _DRIVE_WD
        if stale:
            flags |= _STALE
        measured = lvalid & in_range & ~satw
        t_meas = d.center_index / self.fs_hz
        if self.predicts:
            report_index = end.astype(np.float64)
            flags |= _PRED
        else:
            report_index = np.asarray(d.center_index, dtype=np.float64)
        e = update_batch(self.estimator, t_meas, pos.position_m, d.i_dc_a, measured,
                         report_index / self.fs_hz if self.predicts else None)
        used = e.measurement_used
        # WARMUP until WARMUP_ESTIMATES measurements have been used (counting earlier batches)
        used_before = self._used_total + np.concatenate([[0], np.cumsum(used)[:-1]])
        flags[used_before < WARMUP_ESTIMATES] |= _WARM
        self._used_total += int(used.sum())
        finite = np.isfinite(e.position_m) & np.isfinite(e.force_ext_n)
        ok = ((flags & _INVALIDATING) == 0) & finite & (used | self.predicts)
        flags[ok] |= _VALID
        if ok.any():
            self.last_valid_position_m = float(e.position_m[np.flatnonzero(ok)[-1]])
        t_ns = clock.to_host_ns(report_index)
        sidx = np.round(report_index).astype(np.int64)
        seq0 = self._seq
        self._seq = (self._seq + n) & 0xFFFFFFFF
        cols = (flags.tolist(), t_ns.tolist(), sidx.tolist(), e.position_m.tolist(), e.velocity_m_s.tolist(),
                e.force_ext_n.tolist(), e.force_mag_n.tolist(), np.asarray(est.inductance_h).tolist(),
                np.asarray(est.resistance_ohm).tolist(), np.asarray(temp_c).tolist(),
                np.asarray(d.i_dc_a).tolist(), np.asarray(d.v_dc_v).tolist())
        return [State(fl, (seq0 + k) & 0xFFFFFFFF, tn, si, x, vel, fe, fm, li, r, tc, idc, vdc)
                for k, (fl, tn, si, x, vel, fe, fm, li, r, tc, idc, vdc) in enumerate(zip(*cols))]

    # ------------------------------------------------------------------ helpers for commands/info
    @property
    def force_to_current(self):
        """``f -> I`` with ``F_mag = (alpha/2)|dL/dx| I^2`` at the last valid position; None without one."""
        x = self.last_valid_position_m
        if x is None:
            return None
        cal = self.calibration

        def convert(force_n: float) -> float:
            f_unit = float(cal.force_mag_n(x, 1.0))  # force per A^2
            return math.sqrt(force_n / f_unit) if f_unit > 0 else float("nan")

        return convert

    def calibration_dict(self) -> dict:
        from .calibration import dumps_calibration

        return {"source": self.calibration_source, "toml": dumps_calibration(self.calibration),
                "inductance_method": self.method, "force_estimator": self.estimator_name,
                "fs_hz": self.fs_hz, "f_carrier_hz": self.f_carrier_hz}


def make_pipeline(session) -> BoardPipeline:
    """Pipeline factory used by the daemon: INFO (or the configured calibration file) -> pipeline."""
    cfg = session.cfg
    info = session.info
    ov = cfg.board_override(session.serial, session.node, session.channel)
    if ov is not None and ov.calibration_file:
        cal = load_calibration(ov.calibration_file)
        source = ov.calibration_file
    else:
        cal = Calibration.from_info(info.calibration)
        source = "INFO"
    return BoardPipeline(info, cal, fs_hz=float(session.stream_rate_sps),
                         f_carrier_hz=float(session.excitation_frequency_hz),
                         inductance_method=cfg.estimation.inductance_method,
                         force_estimator=cfg.estimation.force_estimator, min_idc_a=cfg.estimation.min_idc_a,
                         measurement_noise_m=cfg.estimation.measurement_noise_m, calibration_source=source)
