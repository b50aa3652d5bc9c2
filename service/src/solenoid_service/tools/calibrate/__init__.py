"""``solenoid-calibrate``: the paper's Sect. 5 calibration of one board against a reference sensor.

Nagai et al. (2016), Sect. 5, calibrate the DS-05A with an LCR meter (3 V, 1 kHz) and a laser
sensor: the position-inductance relation is fitted by the quadratic ``x = a L**2 + b L + c``
(Eq. 20, Fig. 4, Table 1), and the force coefficient ``alpha`` from the static balance of spring
and magnet under DC current, ``k (x0 - x) = (alpha/2) |dL/dx| I**2`` (Eqs. 2, 3; Fig. 5). This
tool does the same with the board's own carrier measurement:

1. It runs the service machinery in this process (:class:`~.daemon.Service` with the
   configuration's CAN channels, opened exactly as the daemon opens them, so a real ``can0``
   works as well as the simulator), and waits for the board to come online with its INFO record.
2. It sets the excitation, then steps the DC drive (current or voltage mode) from zero up to a
   maximum and back down, ramping between levels so that the lightly damped mover does not
   overshoot into pull-in. The service keeps the board's watchdog fed as for any controller.
3. At every level it waits ``--settle-s`` of board time, then averages over the same host-time
   window (``t_ns``, CLOCK_REALTIME) the service's *raw* per-cycle inductance and DC current (only
   windows without invalidating flags; the position the service publishes is not used, because
   the position model is what is being fitted) and the reference sensor's position. A level
   interrupted by the board falling silent or by its watchdog (a stalled host) is measured again.
4. Points where the mover sits on its end stop are detected and dropped from the fits (there the
   stop, not the spring, balances the magnet); at the stop the position is fixed, so those
   points still measure the coil's saturation (incremental inductance falling with current).
5. It fits Eq. 20 (:func:`~.calibration.fit_quadratic`), a table ``x(L, I_dc)`` built from the
   quadratic in the de-saturated inductance (:func:`~.calibration.saturation_table`), and
   ``alpha`` with ``x0`` (:func:`~.calibration.fit_alpha`), writes the calibration file
   (:func:`~.calibration.save_calibration`, units stated) and a PNG of both fits.

Why these choices:

* ``x0`` is fitted together with ``alpha``: the reference sensor measures the rest position
  directly (the zero-current points at both ends of the sweep), in its own frame, which is the
  frame of the fitted ``x(L)``; the INFO ``x0`` is a nominal value in the manufacturer's frame.
  The fitted ``x0`` also absorbs the carrier's own mean force, ``(alpha/2)|dL/dx| i_ac,rms**2``,
  which Eq. 2 with ``I_dc`` alone leaves out but which is always present while the board
  measures (some 40 um for the DS-05A at 3 V, 1 kHz). An error ``dx0`` biases every force
  estimate by ``k dx0`` (5 mN for 0.1 mm). ``k`` cannot be fitted: a static balance only
  determines ``alpha / k``, so ``k`` (and the mass) stay as INFO says. Both ``alpha`` fits
  (with and without ``x0``) are reported.
* ``R_nom`` is ``V_dc / I_dc`` at the first level with at least 10 mA, while the coil is still
  cold; its temperature is ``--coil-temperature-c`` (default: the INFO reference temperature, i.e.
  the coil is assumed to be at that temperature before the sweep).
* The model written is the quadratic unless ``--table`` is given or the quadratic's residual
  grows with current: it is above three times the points' noise and half the scatter of a
  single estimate, and the table, which adds only the current dependence, removes at least
  half of it, significantly (:func:`residual_grows_with_current` explains why a single path
  calls for this form of the test). Both residuals are reported.

Positioner mode (``--positioner``): a DC sweep only visits the DC equilibria (about 1.5-3.0 mm of
the DS-05A's 5 mm), where position and current change together, so saturation cannot be told
from position. With a stage moving the mover slowly back and forth over the stroke, the tool
holds ``--steps`` + 1 currents (0 .. ``--max-current-a``; Eq. 18 from twice ``min_idc_a``) for
``--dwell-s`` each, pairs every per-cycle estimate with the reference position at its instant
(the clock lag between the two is found as the one that minimises the fit residual, see
:func:`fit_positioner`) and fits :class:`~.calibration.SurfaceCalibration`, valid over the whole
stroke and current range. The force law comes from ``--force-law FILE`` or INFO; a free-mover
sweep with ``--position-model`` that file then fits ``alpha`` and ``x0`` with the surface.

Reference sensor: any node publishing TRUTH v1 payloads (:mod:`solenoid_protocol.payloads`,
PROTOCOL.md) on ``--reference-key`` works, e.g. a laser-sensor node: only the header (``t0_ns``
of the first sample in host CLOCK_REALTIME ns, ``dt_ns``) and the ``position_m`` array are read;
the other six arrays may be NaN. With the simulator, its ground-truth channel stands in for the
laser sensor. A reference on another host needs its clock synchronised with this one (PTP,
NTP): samples are matched to estimates by host time; the levels are static, so a few ms of
offset do not matter.

Exit codes: 0 calibration written; 1 the procedure failed (no board, silent reference, fit
failed); 2 bad arguments or configuration (one line on stderr); 130 interrupted.
"""
from __future__ import annotations

import argparse
import collections
import contextlib
import datetime as _dt
import json
import logging
import math
import re
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from solenoid_protocol.payloads import StateFlags, board_name, truth_key

from ... import __version__
from ...extras import available, require
from ...estimate.models import Calibration, PositionModel, QuadraticCalibration, TableCalibration
from ...estimate.calfile import load_calibration, save_calibration
from ...estimate.fit import (AlphaFit, SaturationFit, SurfaceFit, dc_resistance_ohm, fit_alpha, fit_quadratic,
                             fit_surface, fit_sweep_saturation, inductance_margin_h, position_residual_m,
                             static_balance_residual_n, sweep_noise_m)
from ...config import ServiceConfig, load_config
from ...errors import CalibrationError, CommandRejected, ConfigError, ServiceError

log = logging.getLogger("solenoid_service.tools.calibrate")

PROG = "solenoid-calibrate"
DEFAULT_REFERENCE_CONNECT = "tcp/127.0.0.1:7448"
#: Flags that make an estimate's raw inductance or current unusable. OUT_OF_RANGE is *not*
#: among them: it says the old position model does not cover this inductance, which is exactly
#: what a calibration may find.
BAD_FLAGS = (StateFlags.ADC_SATURATED | StateFlags.AFTER_GAP | StateFlags.STALE | StateFlags.IDC_TOO_SMALL
             | StateFlags.BOARD_FAULT | StateFlags.WARMUP)
#: Setpoint update interval while ramping between levels (s of board time).
RAMP_UPDATE_S = 0.02
#: How long after a command a board's STATUS may still show the state before it (ns): the
#: heartbeat period (0.1 s) plus transport.
STATUS_GRACE_NS = 250_000_000
#: How often the waits look at the board's state and refresh the controller mark that keeps
#: the service sending keep-alives (s); well inside the keep-alive timeout (0.5 s).
CHECK_PERIOD_S = 0.05
#: Current above which V_dc / I_dc is a usable resistance (the estimator's own threshold).
R_MIN_CURRENT_A = 0.01
#: Default sweep maximum as a fraction of the pull-in current predicted from INFO.
PULL_IN_FRACTION = 0.9
#: Default top current of a positioner calibration, as a fraction of limits.current_a_max: the
#: stage holds the mover, so pull-in does not bound it, and the estimator should be calibrated
#: over the currents a controller may command.
POSITIONER_MAX_FRACTION = 0.75
#: Half-widths of the calibrated inductance range beyond the extreme points, in per-window
#: standard deviations: single estimates at the extreme levels scatter by this much around
#: their mean, and without the margin half of them (e.g. every other estimate at rest) would
#: be flagged out of range.
RANGE_MARGIN_SD = 4.0


class UsageError(ConfigError):
    """A command-line argument is invalid (exit status 2)."""


class CalibrateError(ServiceError, RuntimeError):
    """The calibration procedure could not be completed (exit status 1)."""


class DriveInterrupted(CalibrateError):
    """The level could not be measured as commanded (the board went silent, or its watchdog cut
    the drive because keep-alives stalled); the level can be measured again."""


class BoardOffline(DriveInterrupted):
    """The board stopped sending for longer than ``estimation.stale_after_s``."""


# ============================================================================ data
@dataclass(frozen=True)
class SweepPlan:
    """The DC levels to visit and the timing at each.

    Attributes
    ----------
    mode : {"current", "voltage"}
    setpoints : tuple of float
        Levels in order (A or V): zero, up to the maximum, back down to zero.
    directions : tuple of str
        ``"up"`` or ``"down"`` per level (the first zero counts as up).
    settle_s, average_s, ramp_s : float
        Board time to wait after reaching a level, to average over, and to ramp between levels (s).
    """

    mode: str
    setpoints: tuple[float, ...]
    directions: tuple[str, ...]
    settle_s: float
    average_s: float
    ramp_s: float

    @property
    def unit(self) -> str:
        return "A" if self.mode == "current" else "V"


def first_drive(cfg: ServiceConfig, mode: str, r_nominal_ohm: float) -> float:
    """The lowest drive that yields estimates: 0, or for Eq. 18 twice ``estimation.min_idc_a`` (A or V)."""
    if cfg.estimation.inductance_method != "eq18":
        return 0.0
    i_a = max(2.0 * cfg.estimation.min_idc_a, 0.02)
    return i_a if mode == "current" else i_a * r_nominal_ohm


def sweep_plan(mode: str, maximum: float, steps: int, *, settle_s: float, average_s: float,
               ramp_s: float) -> SweepPlan:
    """Levels ``0, max/N, ..., max, ..., max/N, 0`` (``2N + 1`` points), as in the paper's Fig. 5.

    Going up and back down shows the hysteresis of static friction instead of hiding it in one
    direction's bias; the fits then average it out.
    """
    if mode not in ("current", "voltage"):
        raise ValueError(f"mode must be 'current' or 'voltage', got {mode!r}")
    if not (math.isfinite(maximum) and maximum > 0):
        raise ValueError(f"maximum must be > 0, got {maximum!r}")
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps!r}")
    up = [maximum * k / steps for k in range(steps + 1)]
    down = up[-2::-1]
    return SweepPlan(mode, tuple(up + down), tuple(["up"] * len(up) + ["down"] * len(down)),
                     float(settle_s), float(average_s), float(ramp_s))


@dataclass(frozen=True)
class CalPoint:
    """One averaged level of the sweep.

    Attributes
    ----------
    index : int
        Position in the sweep (0-based).
    direction : str
        ``"up"`` or ``"down"``.
    setpoint : float
        Commanded DC level (A or V, per the sweep's mode).
    inductance_h, inductance_sd_h : float
        Mean and per-window standard deviation of the estimates' raw inductance (H).
    current_a, voltage_v : float
        Mean DC current (A) and DC voltage (V).
    position_m, position_sd_m : float
        Mean and standard deviation of the reference position (m).
    n_estimates, n_reference : int
        Estimates (good windows) and reference samples averaged.
    t_start_ns, t_end_ns : int
        The averaging window (host CLOCK_REALTIME ns).
    """

    index: int
    direction: str
    setpoint: float
    inductance_h: float
    inductance_sd_h: float
    current_a: float
    voltage_v: float
    position_m: float
    position_sd_m: float
    n_estimates: int
    n_reference: int
    t_start_ns: int
    t_end_ns: int

    @property
    def usable(self) -> bool:
        return all(math.isfinite(v) for v in (self.inductance_h, self.current_a, self.position_m))


def _column(points: Sequence[CalPoint], name: str) -> np.ndarray:
    return np.array([getattr(p, name) for p in points], dtype=np.float64)


# ============================================================================ pure fitting
def predicted_pull_in(cal: Calibration, n: int = 2000) -> tuple[float, float]:
    """Current (A) and position (m) at which the mover leaves its static equilibrium.

    On the stable branch from ``x0`` toward ``x = 0`` the balance
    ``k (x0 - x) = (alpha/2) |dL/dx| I**2`` gives ``I(x) = sqrt(k (x0 - x) / ((alpha/2)|dL/dx|))``.
    It rises as the gap closes until either the magnet's stiffness exceeds the spring's
    (``dI/dx = 0``: pull-in, the mover snaps to the stop) or the model's range ends; beyond that
    current no free equilibrium exists.

    Raises
    ------
    ValueError
        ``x0`` outside the model's position range (nothing to predict from).
    """
    lo, hi = cal.position.position_range_m(0.0)
    x0 = cal.x0_m
    if not lo < x0 <= hi + 1e-12:
        raise ValueError(f"x0_m = {x0!r} is outside the calibrated position range [{lo!r}, {hi!r}] m")
    x = np.linspace(x0, lo, n)[1:]
    g = 0.5 * cal.alpha * np.abs(cal.position.dl_dx_h_per_m(x, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        i = np.sqrt(cal.spring_k_n_per_m * (x0 - x) / g)
    i = np.where(np.isfinite(i), i, -np.inf)
    # The stable branch ends at the first local maximum of I(x) (or at the end of the range).
    falls = np.flatnonzero(np.diff(i) < 0)
    j = int(falls[0]) if falls.size else i.size - 1
    return float(i[j]), float(x[j])


def detect_end_stop(current_a, position_m, stroke_min_m: float, *, tol_m: float = 20e-6,
                    min_current_span_a: float = 1e-3) -> np.ndarray:
    """Points at which the mover rests on its end stop (bool array).

    Two signs, either suffices:

    * the reference reads the closed position: ``x <= stroke_min_m + tol_m``;
    * the position stops changing while the current changes: the points within ``tol_m`` of the
      lowest position differ in ``|I|`` by at least ``min_current_span_a``, and that position is
      well away (``> 5 tol_m``) from the rest position at the lowest current (so that a mover
      held by static friction near rest is not taken for one held by the stop).

    Parameters
    ----------
    current_a, position_m : array_like
        Mean DC current (A) and reference position (m) of each point.
    stroke_min_m : float
        Closed position in the reference's frame (m).
    tol_m : float, optional
        Position tolerance (m).
    min_current_span_a : float, optional
        Current difference that must leave a free mover's position changed (A).
    """
    i = np.abs(np.asarray(current_a, dtype=np.float64))
    x = np.asarray(position_m, dtype=np.float64)
    ok = np.isfinite(i) & np.isfinite(x)
    at = ok & (x <= stroke_min_m + tol_m)
    if ok.sum() >= 3:
        x_min = float(np.min(x[ok]))
        i_low = float(np.min(i[ok]))
        rest = ok & (i <= i_low + min_current_span_a)
        x_rest = float(np.median(x[rest]))
        group = ok & (np.abs(x - x_min) <= tol_m)
        if x_rest - x_min > 5 * tol_m and np.ptp(i[group]) >= min_current_span_a:
            at |= group
    return at


def residual_grows_with_current(current_a, residual_m, noise_m: float, table_residual_m=None,
                                table_extra_params: int = 0, floor_m: float = 0.0) -> bool:
    """Whether the quadratic's residual is a current dependence (the sign that saturation matters).

    Along a single sweep path a quadratic in ``L`` absorbs much of a current dependence, since
    ``x`` and ``I`` vary together; what it cannot absorb shows as a residual that is largest at
    the ends of the path (the top current and zero current), not only at the top. So the test is:
    the quadratic's residual must be real (RMS above three times the points' noise) and matter
    (above ``floor_m``, e.g. half the scatter of a single estimate: a systematic error well below
    that is not worth a more complex model), and a model
    that adds only the current dependence (``table_residual_m``, the saturation table) must remove
    at least half of it -- significantly, by an F-test at 99 % when that model fitted
    ``table_extra_params`` more parameters to the same points (``kappa`` from the path itself;
    0 when ``kappa`` was measured elsewhere, at the end stop). Without a table residual, the RMS
    of the upper half of the points (by ``|I|``) must exceed twice the lower half's. At least 6
    points are needed.

    Parameters
    ----------
    current_a, residual_m : array_like
        DC current (A) and the quadratic's position residual (m) of each point.
    noise_m : float
        Typical standard error of a point's position (m).
    table_residual_m : array_like, optional
        The current-dependent model's residual (m) at the same points.
    table_extra_params : int, optional
        Parameters that model fitted beyond the quadratic's three.
    floor_m : float, optional
        Residual RMS (m) below which the quadratic is good enough whatever the rest says.
    """
    i = np.abs(np.asarray(current_a, dtype=np.float64))
    r = np.asarray(residual_m, dtype=np.float64)
    ok = np.isfinite(i) & np.isfinite(r)
    n = int(ok.sum())
    if n < 6:
        return False
    rms_q = _rms(r[ok])
    if not rms_q > max(3.0 * noise_m, floor_m):
        return False
    if table_residual_m is not None:
        rt = np.asarray(table_residual_m, dtype=np.float64)
        rms_t = _rms(rt[ok])
        if not (math.isfinite(rms_t) and rms_t <= 0.5 * rms_q):
            return False
        dof = n - 3 - table_extra_params
        if table_extra_params <= 0:
            return True
        if dof < 1:
            return False
        from scipy.stats import f as f_dist

        ssr_q, ssr_t = n * rms_q ** 2, n * rms_t ** 2
        f_stat = ((ssr_q - ssr_t) / table_extra_params) / (ssr_t / dof) if ssr_t > 0 else math.inf
        return bool(f_stat > f_dist.ppf(0.99, table_extra_params, dof))
    i, r = i[ok], r[ok]
    order = np.argsort(i, kind="stable")
    half = i.size // 2
    return _rms(r[order[i.size - half:]]) > 2.0 * _rms(r[order[:half]])


def _rms(a) -> float:
    a = np.asarray(a, dtype=np.float64)
    a = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(a * a))) if a.size else float("nan")


@dataclass(frozen=True)
class FitReport:
    """Everything fitted from the sweep, and the calibration built from it.

    Position residuals are ``x_ref - x_model`` at the points (m); ``*_rms_m`` over the points
    used in the fits (not on the end stop).
    """

    points: tuple[CalPoint, ...]
    at_stop: np.ndarray
    used: np.ndarray
    quadratic: QuadraticCalibration
    quadratic_residual_m: np.ndarray
    quadratic_rms_m: float
    table: TableCalibration | None
    table_quadratic: QuadraticCalibration | None
    saturation: SaturationFit | None
    table_residual_m: np.ndarray | None
    table_rms_m: float
    table_note: str
    residual_grows: bool
    noise_m: float
    window_sd_m: float
    model_kind: str
    model_reason: str
    alpha: AlphaFit
    alpha_info_x0: AlphaFit
    alpha_residual_n: np.ndarray
    info: Calibration | None
    info_rms_m: float
    r_nominal_ohm: float
    r_reference_c: float
    r_source: str
    calibration: Calibration

    @property
    def model(self) -> PositionModel:
        return self.calibration.position


@dataclass(frozen=True)
class BoardConstants:
    """What the fit keeps from the board's INFO record (SI)."""

    spring_k_n_per_m: float
    mass_kg: float
    x0_m: float
    alpha: float
    r_nominal_ohm: float
    r_reference_c: float
    stroke_min_m: float
    stroke_max_m: float

    @classmethod
    def from_info(cls, info_cal) -> "BoardConstants":
        # INFO travels as float32: 7 significant digits are all it holds (4.8e-3, not
        # 0.004800000227987766, in the calibration file).
        def f32(v) -> float:
            return float(f"{float(v):.7g}")

        return cls(f32(info_cal.spring_k_n_per_m), f32(info_cal.mass_kg), f32(info_cal.x0_m),
                   f32(info_cal.alpha), f32(info_cal.r_nominal_ohm), f32(info_cal.r_reference_c),
                   f32(info_cal.stroke_min_m), f32(info_cal.stroke_max_m))


def fit_points(points: Sequence[CalPoint], constants: BoardConstants, *, info: Calibration | None,
               f_carrier_hz: float, force_table: bool = False, coil_temperature_c: float | None = None,
               stop_tol_m: float = 20e-6, min_current_span_a: float = 1e-3,
               description: str = "", position_model: PositionModel | None = None,
               position_model_source: str = "") -> FitReport:
    """Fit Eq. 20, the saturation table and ``alpha`` to the sweep's points (pure).

    The arithmetic is in :mod:`...estimate.fit`, one function per step with its equation
    (:func:`~...estimate.fit.sweep_noise_m`, :func:`~...estimate.fit.fit_sweep_saturation`,
    :func:`~...estimate.fit.static_balance_residual_n`, ...); this function picks the points
    (end stop, enough spread), chooses the model and assembles the report.

    Parameters
    ----------
    points : sequence of CalPoint
        The sweep, in order.
    constants : BoardConstants
        ``k``, mass, nominal ``x0``, stroke, nominal R from INFO.
    info : Calibration, optional
        The INFO calibration, for the before/after comparison.
    f_carrier_hz : float
        Carrier frequency of the measurement (Hz), stored as ``cal_frequency_hz``.
    force_table : bool, optional
        Write the table even if the quadratic's residual does not grow with current.
    coil_temperature_c : float, optional
        Coil temperature at the first levels (degC); default INFO's reference temperature.
    stop_tol_m, min_current_span_a : float, optional
        See :func:`detect_end_stop`.
    description : str, optional
        Stored in the calibration file.
    position_model : PositionModel, optional
        Keep this position model (e.g. a positioner calibration's surface) instead of the one
        fitted here; ``alpha`` and ``x0`` are then fitted with its ``dL/dx``. The quadratic and
        table are still fitted and reported, for comparison.
    position_model_source : str, optional
        Where ``position_model`` came from (for the report).

    Raises
    ------
    CalibrationError
        Too few usable points, or a fit that yields no valid model.
    """
    pts = tuple(points)
    lh = _column(pts, "inductance_h")
    lsd = _column(pts, "inductance_sd_h")
    cur = _column(pts, "current_a")
    x = _column(pts, "position_m")
    xsd = _column(pts, "position_sd_m")
    n_est = np.maximum(_column(pts, "n_estimates"), 1.0)
    n_ref = np.maximum(_column(pts, "n_reference"), 1.0)
    finite = np.isfinite(lh) & np.isfinite(cur) & np.isfinite(x)
    at_stop = detect_end_stop(cur, x, constants.stroke_min_m, tol_m=stop_tol_m,
                              min_current_span_a=min_current_span_a) & finite
    used = finite & ~at_stop
    if used.sum() < 4:
        raise CalibrationError(f"only {int(used.sum())} usable points off the end stop ({int(finite.sum())} "
                               f"measured, {int(at_stop.sum())} on the stop); need at least 4 — use more "
                               f"--steps or a smaller --max-current-a")
    if np.ptp(x[used]) < 5 * stop_tol_m:
        raise CalibrationError(f"the mover hardly moved ({np.ptp(x[used]) * 1e6:.1f} um over the sweep); "
                               f"raise --max-current-a / --max-voltage-v")

    # Quadratic (Eq. 20); its range is the data's, widened by the estimates' own scatter.
    margin_h = inductance_margin_h(lsd[used], RANGE_MARGIN_SD)
    quad = fit_quadratic(lh[used], x[used], float(lh[used].min()) - margin_h, float(lh[used].max()) + margin_h)
    res_q = position_residual_m(quad, lh, cur, x)
    q_rms = _rms(res_q[used])
    noise, window_sd_m = sweep_noise_m(quad, lh[used], lsd[used], n_est[used], xsd[used], n_ref[used])

    # Saturation: measured where the position is fixed (end stop) if possible, else jointly
    # with the quadratic along the sweep path (weakly determined there; its error bar says so).
    st = fit_sweep_saturation(lh, cur, x, at_stop, l_margin_h=margin_h, min_current_span_a=min_current_span_a)
    table, table_quad, sat, res_t, t_rms, note = st.table, st.quadratic, st.saturation, st.residual_m, st.rms_m, st.note

    joint = sat is not None and not sat.source.startswith("end stop")
    # A systematic misfit well below a single estimate's scatter does not call for a table.
    floor = 0.5 * window_sd_m if math.isfinite(window_sd_m) else 0.0
    grows = residual_grows_with_current(cur[used], res_q[used], noise, None if res_t is None else res_t[used],
                                        table_extra_params=1 if joint else 0, floor_m=floor)
    if (force_table or grows) and table is None:
        raise CalibrationError(f"a table was {'requested' if force_table else 'needed'} but could not be "
                               f"built ({note})")
    if force_table:
        kind, reason = "table", "--table given"
    elif grows:
        kind, reason = "table", "the quadratic's residual grows with current"
    else:
        kind, reason = "quadratic", "the quadratic's residual does not grow with current"
    model: PositionModel = table if kind == "table" else quad  # type: ignore[assignment]
    if position_model is not None:
        model = position_model
        kind, reason = position_model.kind, f"given ({position_model_source or 'position model'})"
        missing = int(np.sum(~np.isfinite(position_model.position_m(lh[used], cur[used]))))
        if missing:
            raise CalibrationError(f"the given position model does not cover {missing} of the sweep's "
                                   f"{int(used.sum())} points")

    k = constants.spring_k_n_per_m
    a_fit = fit_alpha(cur[used], x[used], model, k, constants.x0_m, fit_x0=True)
    a_info_x0 = fit_alpha(cur[used], x[used], model, k, constants.x0_m, fit_x0=False)
    a_res = static_balance_residual_n(model, cur, x, a_fit.alpha, a_fit.x0_m, k)

    # R_nom from the first level with enough current, coil still cold.
    r_nom, r_src = constants.r_nominal_ohm, "INFO (no level with |I_dc| >= 10 mA)"
    first = dc_resistance_ohm(cur, _column(pts, "voltage_v"), finite, min_current_a=R_MIN_CURRENT_A)
    if first is not None:
        r_nom, j = first
        r_src = f"V_dc/I_dc at step {pts[j].index + 1} ({pts[j].current_a * 1e3:.1f} mA)"
    if not (math.isfinite(r_nom) and r_nom > 0):
        r_nom, r_src = constants.r_nominal_ohm, "INFO (measured V_dc/I_dc not positive)"
    t_ref = constants.r_reference_c if coil_temperature_c is None else float(coil_temperature_c)

    info_rms = float("nan") if info is None else _rms(position_residual_m(info.position, lh, cur, x)[used])

    cal = Calibration(position=model, alpha=a_fit.alpha, spring_k_n_per_m=k, mass_kg=constants.mass_kg,
                      x0_m=a_fit.x0_m, r_nominal_ohm=r_nom, r_reference_c=t_ref,
                      stroke_min_m=constants.stroke_min_m, stroke_max_m=constants.stroke_max_m,
                      cal_frequency_hz=float(f_carrier_hz), description=description)
    return FitReport(points=pts, at_stop=at_stop, used=used, quadratic=quad, quadratic_residual_m=res_q,
                     quadratic_rms_m=q_rms, table=table, table_quadratic=table_quad, saturation=sat,
                     table_residual_m=res_t, table_rms_m=t_rms, table_note=note, residual_grows=grows,
                     noise_m=noise, window_sd_m=window_sd_m, model_kind=kind, model_reason=reason,
                     alpha=a_fit, alpha_info_x0=a_info_x0,
                     alpha_residual_n=a_res, info=info, info_rms_m=info_rms, r_nominal_ohm=r_nom,
                     r_reference_c=t_ref, r_source=r_src, calibration=cal)


# ============================================================================ positioner
@dataclass(frozen=True)
class PositionerLevel:
    """One held current of a positioner calibration: the estimates and the reference over its dwell."""

    setpoint_a: float
    t_ns: np.ndarray          # estimate instants (host CLOCK_REALTIME ns)
    inductance_h: np.ndarray
    current_a: np.ndarray
    ref_t_ns: np.ndarray
    ref_position_m: np.ndarray


@dataclass(frozen=True)
class PositionerReport:
    """What :func:`fit_positioner` found, and the calibration built from it."""

    levels: tuple[PositionerLevel, ...]
    lag_s: float
    lag_curve: tuple[np.ndarray, np.ndarray]  # (candidate lag (s), forward-fit RMS (m))
    inductance_h: np.ndarray
    current_a: np.ndarray
    position_m: np.ndarray
    fit: SurfaceFit
    residual_m: np.ndarray
    info_rms_m: float
    force_law_source: str
    calibration: Calibration

    @property
    def model(self) -> PositionModel:
        return self.calibration.position


def pair_with_reference(t_ns: np.ndarray, ref_t_ns: np.ndarray, ref_position_m: np.ndarray,
                        lag_ns: float = 0.0, max_gap_ns: int = 5_000_000) -> np.ndarray:
    """The reference position at each estimate instant ``t_ns + lag_ns`` (linear interpolation, m).

    NaN where the instant lies outside the reference's coverage or inside a gap of more than
    ``max_gap_ns`` between reference samples (a dropped block must not be bridged by a line).
    """
    t = np.asarray(t_ns, dtype=np.float64) + float(lag_ns)
    rt = np.asarray(ref_t_ns, dtype=np.int64)
    if rt.size < 2:
        return np.full(t.shape, np.nan)
    base = rt[0]
    rtf = (rt - base).astype(np.float64)
    tf = t - base
    x = np.interp(tf, rtf, np.asarray(ref_position_m, dtype=np.float64))
    k = np.clip(np.searchsorted(rtf, tf), 1, rtf.size - 1)
    bad = (tf < rtf[0]) | (tf > rtf[-1]) | ((rtf[k] - rtf[k - 1]) > max_gap_ns)
    return np.where(bad, np.nan, x)


def fit_positioner(levels: Sequence[PositionerLevel], constants: BoardConstants, *, f_carrier_hz: float,
                   info: Calibration | None = None, force_law: Calibration | None = None,
                   force_law_source: str = "INFO", coil_temperature_c: float | None = None,
                   lag_search_s: float = 0.005, lag_step_s: float = 1e-4, description: str = "") -> PositionerReport:
    """Fit :class:`~.calibration.SurfaceCalibration` to a positioner calibration (pure).

    Every per-cycle estimate ``(L, I_dc)`` is paired with the reference position at its instant.
    The two clocks can be offset by a fixed lag (the service places an estimate at the instant its
    samples describe to within the transport delay it cannot see; a reference node has its own
    latency), and with the mover moving at mm/s one millisecond is micrometres. The lag is found
    as the one that minimises the surface fit's residual (the positioner moves both ways, so a
    wrong lag shows as a hysteresis the smooth surface cannot follow), searched over
    ``+-lag_search_s`` in steps of ``lag_step_s`` and refined by a parabola through the best three.

    The force law (``alpha``, ``k``, mass, ``x0``, R) is not measured here: it comes from
    ``force_law`` (an earlier sweep's calibration file) or the board's INFO (``constants``); a
    free-mover sweep with ``--position-model`` then fits ``alpha`` and ``x0`` with this surface.
    """
    lv = tuple(levels)
    if not lv:
        raise CalibrationError("no positioner levels measured")
    lh = np.concatenate([v.inductance_h for v in lv])
    cur = np.concatenate([v.current_a for v in lv])

    def paired(lag_ns):
        return np.concatenate([pair_with_reference(v.t_ns, v.ref_t_ns, v.ref_position_m, lag_ns) for v in lv])

    # Lag search on a forward-only least-squares fit (the full fit, with its inverse and checks, once).
    lags = np.arange(-lag_search_s, lag_search_s + 0.5 * lag_step_s, lag_step_s)
    lc, ls = 0.5 * (np.nanmax(lh) + np.nanmin(lh)), 0.5 * (np.nanmax(lh) - np.nanmin(lh))
    i_s = max(float(np.nanmax(np.abs(cur))), 1e-9)
    from ...estimate.fit import surface_design
    design = surface_design((lh - lc) / max(ls, 1e-12), (cur / i_s) ** 2, 5, 2)
    rms = np.full(lags.size, np.inf)
    for j, lag in enumerate(lags):
        x = paired(lag * 1e9)
        ok = np.isfinite(x) & np.all(np.isfinite(design), axis=1)
        if ok.sum() < 4 * design.shape[1]:
            continue
        coef, *_ = np.linalg.lstsq(design[ok], x[ok], rcond=None)
        r = design[ok] @ coef - x[ok]
        rms[j] = float(np.sqrt(np.mean(r * r)))
    if not np.isfinite(rms).any():
        raise CalibrationError("the estimates and the reference do not overlap in time (is the reference "
                               "sensor's clock the host's? see --reference-key)")
    jb = int(np.argmin(rms))
    lag = float(lags[jb])
    if 0 < jb < lags.size - 1 and np.all(np.isfinite(rms[jb - 1:jb + 2])):
        y0, y1, y2 = rms[jb - 1:jb + 2]
        den = y0 - 2 * y1 + y2
        if den > 0:
            lag += 0.5 * (y0 - y2) / den * lag_step_s
    x = paired(lag * 1e9)
    fit = fit_surface(lh, cur, x)
    resid = x - fit.model.position_m(lh, cur)
    info_rms = float("nan")
    if info is not None:
        pos = info.position
        xi = pos.position_m(lh, extrapolate=True) if isinstance(pos, QuadraticCalibration) else pos.position_m(lh, cur)
        info_rms = _rms((x - xi)[np.isfinite(x)])
    src = force_law if force_law is not None else None
    t_ref = constants.r_reference_c if coil_temperature_c is None else float(coil_temperature_c)
    if src is not None:
        cal = Calibration(position=fit.model, alpha=src.alpha, spring_k_n_per_m=src.spring_k_n_per_m,
                          mass_kg=src.mass_kg, x0_m=src.x0_m, r_nominal_ohm=src.r_nominal_ohm,
                          r_reference_c=src.r_reference_c, stroke_min_m=src.stroke_min_m,
                          stroke_max_m=src.stroke_max_m, cal_frequency_hz=float(f_carrier_hz),
                          temp_coefficient_per_k=src.temp_coefficient_per_k, description=description)
    else:
        cal = Calibration(position=fit.model, alpha=constants.alpha, spring_k_n_per_m=constants.spring_k_n_per_m,
                          mass_kg=constants.mass_kg, x0_m=constants.x0_m, r_nominal_ohm=constants.r_nominal_ohm,
                          r_reference_c=t_ref, stroke_min_m=constants.stroke_min_m,
                          stroke_max_m=constants.stroke_max_m, cal_frequency_hz=float(f_carrier_hz),
                          description=description)
    return PositionerReport(levels=lv, lag_s=lag, lag_curve=(lags, rms), inductance_h=lh, current_a=cur,
                            position_m=x, fit=fit, residual_m=resid, info_rms_m=info_rms,
                            force_law_source=force_law_source, calibration=cal)


def plot_positioner(report: PositionerReport, path: str | Path, *, title: str = "") -> None:
    """PNG: the measured L(x) at every held current with the surface, and the residual over x."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = report.model
    fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(15, 4.6))
    cmap = plt.get_cmap("viridis")
    top = max(float(np.nanmax(np.abs(report.current_a))), 1e-9)
    ok = np.isfinite(report.position_m)
    step = max(1, int(ok.sum() // 6000))
    sel = np.flatnonzero(ok)[::step]
    ax1.scatter(report.position_m[sel] * 1e3, report.inductance_h[sel] * 1e3, s=1, c=np.abs(report.current_a[sel]),
                cmap=cmap, vmin=0, vmax=top)
    xg = np.linspace(m.x_min_m, m.x_max_m, 200)
    for lvl in report.levels:
        ia = abs(lvl.setpoint_a)
        ax1.plot(xg * 1e3, m.inductance_h_at(xg, min(ia, m.i_max_a)) * 1e3, color=cmap(ia / top), lw=1,
                 label=f"{ia * 1e3:.0f} mA")
    ax1.set_xlabel("reference position x (mm)")
    ax1.set_ylabel("carrier inductance L (mH)")
    ax1.set_title("measured (dots) and surface L(x, I)")
    ax1.legend(fontsize=7, ncol=2)
    ax2.scatter(report.position_m[sel] * 1e3, report.residual_m[sel] * 1e6, s=1, c=np.abs(report.current_a[sel]),
                cmap=cmap, vmin=0, vmax=top)
    ax2.axhline(0, color="k", lw=0.5)
    ax2.set_xlabel("reference position x (mm)")
    ax2.set_ylabel("x_ref - x(L, I) (um)")
    ax2.set_title(f"per-cycle residual, RMS {report.fit.residual_rms_m * 1e6:.2f} um"
                  + (f" (INFO quadratic: {report.info_rms_m * 1e6:.0f} um)" if math.isfinite(report.info_rms_m) else ""))
    lags, rms = report.lag_curve
    fin = np.isfinite(rms)
    ax3.plot(lags[fin] * 1e3, rms[fin] * 1e6)
    ax3.axvline(report.lag_s * 1e3, color="r", lw=0.8)
    ax3.set_xlabel("reference lag (ms)")
    ax3.set_ylabel("fit RMS (um)")
    ax3.set_title(f"time alignment: lag {report.lag_s * 1e3:.2f} ms")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def positioner_summary_lines(report: PositionerReport) -> list[str]:
    f = report.fit
    m = report.model
    lines = [f"positioner calibration: {len(report.levels)} current levels "
             f"({', '.join(f'{abs(v.setpoint_a) * 1e3:.0f}' for v in report.levels)} mA), "
             f"{f.n_points} per-cycle points ({f.n_rejected} rejected)",
             f"  surface x(L, I) over {m.x_min_m * 1e3:.3f} .. {m.x_max_m * 1e3:.3f} mm, |I| <= {m.i_max_a * 1e3:.0f} mA: "
             f"residual RMS {f.residual_rms_m * 1e6:.2f} um (max {f.residual_max_m * 1e6:.1f} um; one cycle's "
             f"noise included), inverse L(x, I) {f.inverse_residual_rms_m * 1e6:.2f} um",
             f"  reference lag {report.lag_s * 1e3:.3f} ms (estimate instants vs reference)"]
    if math.isfinite(report.info_rms_m):
        lines.append(f"  INFO quadratic on the same points: {report.info_rms_m * 1e6:.1f} um RMS")
    c = report.calibration
    lines.append(f"  force law from {report.force_law_source}: alpha {c.alpha:.4g}, k {c.spring_k_n_per_m:.4g} N/m, "
                 f"x0 {c.x0_m * 1e3:.4f} mm (run a free-mover sweep with --position-model to fit alpha and x0 "
                 f"with this surface)")
    return lines


def equilibrium_curve(model: PositionModel, alpha: float, spring_k_n_per_m: float, x0_m: float,
                      n: int = 400) -> tuple[np.ndarray, np.ndarray]:
    """Static balance ``k (x0 - x) = (alpha/2)|dL/dx| I**2`` as ``(I (A), F_spr (N))`` on the stable branch.

    Parametric in ``x`` from ``x0`` toward the stop, up to the pull-in point (where ``I(x)``
    peaks); a table's ``dL/dx`` depends on ``I`` too, which a few fixed-point passes resolve.
    """
    lo, hi = model.position_range_m(0.0)
    top = min(float(hi), float(x0_m))
    if not lo < top:
        return np.zeros(0), np.zeros(0)
    x = np.linspace(top, float(lo), n)[1:]
    i = np.zeros_like(x)
    with np.errstate(divide="ignore", invalid="ignore"):
        for _ in range(4 if isinstance(model, TableCalibration) else 1):
            g = 0.5 * alpha * np.abs(model.dl_dx_h_per_m(x, i))
            i = np.sqrt(spring_k_n_per_m * (x0_m - x) / g)
    f = spring_k_n_per_m * (x0_m - x)
    ok = np.isfinite(i)
    i, f = i[ok], f[ok]
    if i.size == 0:
        return i, f
    j = int(np.argmax(i))
    return i[:j + 1], f[:j + 1]


# ============================================================================ plot
def plot_fit(report: FitReport, path: str | Path, *, title: str = "") -> None:
    """Two panels as PNG: x vs L (Fig. 4) and elastic force vs I_dc (Fig. 5), residuals annotated."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    pts = report.points
    lh = _column(pts, "inductance_h")
    cur = _column(pts, "current_a")
    x = _column(pts, "position_m")
    up = np.array([p.direction == "up" for p in pts])
    used, stop = report.used, report.at_stop
    cal = report.calibration

    fig = Figure(figsize=(11.0, 4.6), dpi=110)
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(1, 2)

    # --- x(L): points, the fitted quadratic, the INFO quadratic, the table's rows.
    l_lo, l_hi = float(np.nanmin(lh[used])), float(np.nanmax(lh[used]))
    pad = 0.15 * (l_hi - l_lo)
    view = (l_lo - pad, l_hi + pad)
    q = report.quadratic
    lq = np.linspace(q.l_min_h, q.l_max_h, 200)
    ax1.plot(lq * 1e3, q.position_m(lq) * 1e3, "-", color="C0",
             label=f"fit: a={q.a_m_per_h2 * 1e-3:.4g} mm/mH², b={q.b_m_per_h:.4g} mm/mH, c={q.c_m * 1e3:.4g} mm")
    if report.info is not None and isinstance(report.info.position, QuadraticCalibration):
        iq = report.info.position
        li = np.linspace(max(iq.l_min_h, view[0]), min(iq.l_max_h, view[1]), 200)
        if li.size and li[0] < li[-1]:
            ax1.plot(li * 1e3, iq.position_m(li) * 1e3, "--", color="0.4", label="INFO quadratic (nominal)")
    if report.table is not None:
        t = report.table
        for j, style, color in ((0, ":", "C2"), (t.current_a.size - 1, "-.", "C4")):
            row = t.position_m_table[j]
            ok = np.isfinite(row)
            ax1.plot(t.inductance_h[ok] * 1e3, row[ok] * 1e3, style, color=color, lw=1,
                     label=f"table row |I| = {t.current_a[j] * 1e3:.0f} mA")
    ax1.plot(lh[used & up] * 1e3, x[used & up] * 1e3, "^", color="C1", ms=6, label="sweep up")
    ax1.plot(lh[used & ~up] * 1e3, x[used & ~up] * 1e3, "v", color="C3", ms=6, label="sweep down")
    if stop.any():
        ax1.plot(lh[stop] * 1e3, x[stop] * 1e3, "x", color="k", ms=7, label="end stop (not fitted)")
    ax1.set_xlabel("inductance L at the carrier [mH]")
    ax1.set_ylabel("reference position x [mm]")
    ax1.set_title("position vs inductance (Eq. 20)")
    txt = [f"quadratic residual {report.quadratic_rms_m * 1e6:.2f} µm RMS"]
    if math.isfinite(report.table_rms_m):
        txt.append(f"table residual {report.table_rms_m * 1e6:.2f} µm RMS")
    if math.isfinite(report.info_rms_m):
        txt.append(f"INFO quadratic error {report.info_rms_m * 1e6:.1f} µm RMS")
    txt.append(f"written: {report.model_kind}")
    ax1.text(0.97, 0.97, "\n".join(txt), transform=ax1.transAxes, ha="right", va="top", fontsize=8,
             bbox=dict(boxstyle="round", fc="white", ec="0.7"))
    ax1.legend(loc="lower left", fontsize=7)
    ax1.grid(True, alpha=0.3)

    # --- Fig. 5: elastic force vs DC current.
    k = cal.spring_k_n_per_m
    f_pts = k * (cal.x0_m - x)
    ax2.plot(np.abs(cur[used & up]) * 1e3, f_pts[used & up] * 1e3, "^", color="C1", ms=6, label="sweep up")
    ax2.plot(np.abs(cur[used & ~up]) * 1e3, f_pts[used & ~up] * 1e3, "v", color="C3", ms=6, label="sweep down")
    if stop.any():
        ax2.plot(np.abs(cur[stop]) * 1e3, f_pts[stop] * 1e3, "x", color="k", ms=7, label="end stop (not fitted)")
    ic, fc = equilibrium_curve(cal.position, cal.alpha, k, cal.x0_m)
    ax2.plot(ic * 1e3, fc * 1e3, "-", color="C0",
             label=f"fit: α = {cal.alpha:.3f}, x0 = {cal.x0_m * 1e3:.3f} mm")
    if report.info is not None:
        ii, fi = equilibrium_curve(report.info.position, report.info.alpha, report.info.spring_k_n_per_m,
                                   report.info.x0_m)
        ax2.plot(ii * 1e3, fi * 1e3, "--", color="0.4",
                 label=f"paper/INFO: α = {report.info.alpha:.3g}, x0 = {report.info.x0_m * 1e3:.3f} mm")
    ax2.set_xlabel("DC current I_dc [mA]")
    ax2.set_ylabel("elastic force k(x0 − x) [mN]")
    ax2.set_title("static balance (Fig. 5): k(x0 − x) = (α/2)|dL/dx| I²")
    ax2.text(0.03, 0.97, f"force residual {report.alpha.residual_rms_n * 1e3:.2f} mN RMS\n"
             f"(x0 fixed at INFO: α = {report.alpha_info_x0.alpha:.3f}, "
             f"{report.alpha_info_x0.residual_rms_n * 1e3:.2f} mN RMS)",
             transform=ax2.transAxes, ha="left", va="top", fontsize=8,
             bbox=dict(boxstyle="round", fc="white", ec="0.7"))
    ax2.legend(loc="lower right", fontsize=7)
    ax2.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, format="png")
    tmp.replace(path)


def summary_lines(report: FitReport) -> list[str]:
    """The human-readable result (paper units beside SI)."""
    q = report.quadratic
    out = [
        f"points: {len(report.points)} measured, {int(report.used.sum())} fitted, "
        f"{int(report.at_stop.sum())} on the end stop (dropped)",
        f"quadratic x = aL^2 + bL + c on L = {q.l_min_h * 1e3:.4f}..{q.l_max_h * 1e3:.4f} mH "
        f"(x = {q.position_range_m()[0] * 1e3:.3f}..{q.position_range_m()[1] * 1e3:.3f} mm):",
        f"  a = {q.a_m_per_h2:.6g} m/H^2 ({q.a_m_per_h2 * 1e-3:.5g} mm/mH^2), "
        f"b = {q.b_m_per_h:.6g} m/H ({q.b_m_per_h:.5g} mm/mH), c = {q.c_m:.6g} m ({q.c_m * 1e3:.5g} mm)",
        f"  residual {report.quadratic_rms_m * 1e6:.2f} um RMS (point noise ~{report.noise_m * 1e6:.2f} um, one "
        f"estimate scatters {report.window_sd_m * 1e6:.1f} um); grows with current: "
        f"{'yes' if report.residual_grows else 'no'}",
    ]
    if report.table is not None:
        s = report.saturation
        i_top = float(report.table.current_a[-1]) / 1.05
        sd = (f" +- {s.saturation_sd_per_a2:.2g}" if s is not None and math.isfinite(s.saturation_sd_per_a2)
              else "")
        out.append(f"table x(L, |I_dc|): {report.table.current_a.size} x {report.table.inductance_h.size}, "
                   f"residual {report.table_rms_m * 1e6:.2f} um RMS; saturation kappa = "
                   f"{s.saturation_per_a2 if s else 0.0:.4g}{sd} 1/A^2 from {s.source if s else '-'} "
                   f"(incremental L {100 * (s.drop_at(i_top) if s else 0.0):.2f} % lower at {i_top * 1e3:.0f} mA)")
    if report.table_note:
        out.append(f"table: {report.table_note}")
    if math.isfinite(report.info_rms_m):
        out.append(f"INFO quadratic on the same points: {report.info_rms_m * 1e6:.1f} um RMS error")
    a = report.alpha
    out.append(f"alpha = {a.alpha:.4f}, x0 = {a.x0_m * 1e3:.4f} mm (fitted together; force residual "
               f"{a.residual_rms_n * 1e3:.3f} mN RMS over {a.n_points} points); with the INFO x0 "
               f"{report.alpha_info_x0.x0_m * 1e3:.3f} mm: alpha = {report.alpha_info_x0.alpha:.4f}, "
               f"{report.alpha_info_x0.residual_rms_n * 1e3:.3f} mN RMS")
    out.append(f"R_nom = {report.r_nominal_ohm:.4f} ohm at {report.r_reference_c:.1f} degC ({report.r_source})")
    out.append(f"model written: {report.model_kind} ({report.model_reason})")
    return out


# ============================================================================ I/O: estimates and reference
class EstimateCollector:
    """Takes the service's estimates (``on_states``) for one board and keeps them for averaging."""

    def __init__(self, cond: threading.Condition, maxlen: int = 400_000) -> None:
        self._cond = cond
        self._target = None
        self._buf: collections.deque = collections.deque(maxlen=maxlen)
        self.newest_ns: int | None = None
        self.count = 0

    def select(self, session) -> None:
        with self._cond:
            self._target = session
            self._buf.clear()
            self.newest_ns = None

    def on_states(self, session, states) -> None:
        # Called on the service's CAN reader thread, outside the service lock.
        if session is not self._target or not states:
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


# ============================================================================ I/O: display
class Display:
    """Progress: a rich bar per sweep step on a terminal, plain lines otherwise."""

    def __init__(self, stream=None, live: bool | None = None) -> None:
        self.stream = stream if stream is not None else sys.stdout
        # progress bars need rich (the [monitor] extra); without it, plain lines
        self.live = (bool(self.stream.isatty()) and available("rich")) if live is None else live
        self._progress = None
        self._overall = None
        self._task = None

    def __enter__(self) -> "Display":
        if self.live:
            from rich.console import Console
            from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn

            self._progress = Progress(TextColumn("{task.description}"), BarColumn(), TaskProgressColumn(),
                                      TimeElapsedColumn(), console=Console(file=self.stream))
            self._progress.start()
        return self

    def __exit__(self, *exc) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None

    def info(self, text: str) -> None:
        if self._progress is not None:
            self._progress.console.print(text, markup=False, highlight=False)
        else:
            print(text, file=self.stream, flush=True)

    def sweep_begin(self, n_steps: int) -> None:
        if self._progress is not None:
            self._overall = self._progress.add_task("sweep", total=n_steps)

    def step_begin(self, k: int, n: int, text: str) -> None:
        if self._progress is not None:
            self._task = self._progress.add_task(f"step {k:>2}/{n} {text}", total=1.0)
        else:
            self.info(f"step {k:>2}/{n} {text}")

    def step_progress(self, fraction: float) -> None:
        if self._progress is not None and self._task is not None:
            self._progress.update(self._task, completed=min(max(fraction, 0.0), 1.0))

    def step_end(self, text: str) -> None:
        if self._progress is not None:
            if self._task is not None:
                self._progress.update(self._task, completed=1.0)
            if self._overall is not None:
                self._progress.advance(self._overall)
            self._progress.console.print(f"  {text}", markup=False, highlight=False)
        else:
            self.info(f"  {text}")


# ============================================================================ I/O: the procedure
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


class Calibrator:
    """Runs the sweep against one board through an in-process :class:`~.daemon.Service`."""

    def __init__(self, cfg: ServiceConfig, opts: Options, display: Display) -> None:
        self.cfg = cfg
        self.opts = opts
        self.ui = display
        self._cond = threading.Condition()
        self.collector = EstimateCollector(self._cond)
        self.svc = None
        self.session = None
        self.sess = None
        self.ref: ReferenceSubscriber | None = None
        self._setpoint = 0.0
        self._last_command_ns = 0
        self._last_check = 0.0

    # ---------------------------------------------------------------- lifecycle
    def open(self) -> None:
        import zenoh

        from ...runtime.service import Service

        zconf = zenoh_config(self.cfg, self.opts.reference_connect)
        try:
            self.session = zenoh.open(zconf)
        except Exception as err:  # zenoh.ZError: endpoint in use or unreachable configuration
            raise CalibrateError(f"cannot open the Zenoh session: {err} (is solenoid-service running with the "
                                 f"same zenoh.listen endpoints? stop it while calibrating)") from err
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

    # ---------------------------------------------------------------- waiting
    def _wait(self, predicate: Callable[[], bool], timeout_s: float, what: str,
              on_tick: Callable[[], None] | None = None) -> None:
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
        """Keep the board's watchdog fed (as a controller would) and stop on faults."""
        sess = self.sess
        if sess is None:
            return
        from solenoid_protocol import BoardState, fault_names

        with self.svc._lock:
            sess.controller_ns = time.time_ns()
            st = sess.status
            status_ns = sess.status_ns
            online = sess.online
        if not online:
            raise BoardOffline(f"board {sess.name} went offline during the calibration")
        # A command clears a watchdog timeout (BoardSession.send_commands), but the STATUS saying
        # so arrives up to a heartbeat later: only a status sent after the last command counts.
        fresh = self._last_command_ns > 0 and status_ns > self._last_command_ns + STATUS_GRACE_NS
        if fresh and st is not None and st.state == int(BoardState.WATCHDOG_TIMEOUT):
            # The host stalled for longer than the board's watchdog (a loaded machine): the next
            # command clears it (BoardSession.send_commands), so the level can be measured again.
            raise DriveInterrupted(f"board {sess.name}'s watchdog cut the drive (keep-alives late)")
        if fresh and st is not None and st.state == int(BoardState.FAULT):
            raise CalibrateError(f"board {sess.name} stopped the drive: state {BoardState(st.state).name.lower()}, "
                                 f"faults {', '.join(fault_names(st.fault_bits)) or 'none'}")

    def _wait_board_time(self, t_ns: int, timeout_s: float, what: str, on_tick=None) -> None:
        c = self.collector
        self._wait(lambda: c.newest_ns is not None and c.newest_ns >= t_ns, timeout_s, what, on_tick)

    # ---------------------------------------------------------------- board
    def find_board(self) -> None:
        """Wait for the board (``--board`` or the only one) to be online with INFO."""
        svc, want = self.svc, self.opts.board
        deadline = time.monotonic() + self.opts.online_timeout_s
        first_seen = None
        while True:
            with svc._lock:
                sessions = list(svc.sessions.values())
                online = [s for s in sessions if s.online and s.pipeline is not None]
                pending = [s for s in sessions if s.info is None]
            now = time.monotonic()
            if want is not None:
                hit = [s for s in online if s.name == want]
                if hit:
                    self.sess = hit[0]
                    break
            elif online:
                first_seen = first_seen or now
                # Other boards on the bus are discovered by their first frame; give those whose
                # INFO is still on its way a moment, so that "the only board" means it.
                if not pending or now - first_seen > 1.0:
                    if len(online) > 1:
                        raise UsageError(f"several boards online ({', '.join(sorted(s.name for s in online))}); "
                                         f"choose one with --board")
                    self.sess = online[0]
                    break
            if now > deadline:
                seen = ", ".join(sorted(s.name for s in sessions)) or "none"
                errs = "; ".join(st.last_error for st in svc.channel_stats if st.last_error)
                raise CalibrateError(f"no board {want + ' ' if want else ''}online within "
                                     f"{self.opts.online_timeout_s:.0f} s (boards seen: {seen})"
                                     + (f"; CAN: {errs}" if errs else ""))
            with self._cond:
                self._cond.wait(0.05)
        self.collector.select(self.sess)

    def command(self, verb: str, payload: dict) -> None:
        """Build (validated against the configured limits) and send one command to the board."""
        from ...runtime.commands import CommandContext, build_commands

        sess = self.sess
        with self.svc._lock:
            ctx = CommandContext(stream_rate_sps=sess.stream_rate_sps,
                                 excitation_frequency_hz=sess.excitation_frequency_hz)
            try:
                msgs = build_commands(verb, payload, self.cfg.limits, ctx)
            except CommandRejected as err:
                raise CalibrateError(f"command {verb} {payload} rejected: {err}") from err
            sess.controller_ns = time.time_ns()
            sess.send_commands(msgs)
            self._last_command_ns = time.time_ns()

    def set_drive(self, value: float) -> None:
        key = "current_a" if self.opts.mode == "current" else "voltage_v"
        self.command(self.opts.mode, {key: float(value)})
        self._setpoint = float(value)

    # ---------------------------------------------------------------- procedure
    def prepare(self) -> None:
        """Excitation as configured, streaming on, drive at zero, first good estimates and reference."""
        from solenoid_protocol import BoardState, FaultCode, fault_names

        sess = self.sess
        # The board's state decides what the first command must do (a board left by its last
        # controller sits in WATCHDOG_TIMEOUT, which BoardSession.send_commands clears), so
        # wait for its heartbeat rather than command blind.
        self._wait(lambda: sess.status is not None, 3.0, f"a STATUS heartbeat from board {sess.name}")
        st = sess.status
        other = st.fault_bits & ~FaultCode.WATCHDOG_TIMEOUT.bit
        if other:
            raise CalibrateError(f"board {sess.name} has active faults ({', '.join(fault_names(other))}); "
                                 f"clear their cause (and the faults) before calibrating")
        s = self.cfg.stream
        self.command("excitation", {"amplitude_v": s.excitation_amplitude_v,
                                    "frequency_hz": s.excitation_frequency_hz})
        self.command("stream", {"action": "start"})
        # Eq. 18 divides by I_dc: at zero drive there is no estimate to wait for, so start at the
        # smallest current it measures (the sweep's zero levels are then dropped, with a warning).
        self.set_drive(first_drive(self.cfg, self.opts.mode,
                                   self.sess.info.calibration.r_nominal_ohm if self.sess.info else 20.0))
        c = self.collector

        def healthy():
            st = sess.status
            return (sess.status_ns > self._last_command_ns + STATUS_GRACE_NS and st is not None
                    and st.state not in (int(BoardState.FAULT), int(BoardState.WATCHDOG_TIMEOUT)))

        self._wait(healthy, 3.0, f"board {sess.name} to accept the drive (STATUS without faults)")

        def good_estimates():
            if c.newest_ns is None:
                return False
            return c.window(c.newest_ns - 50_000_000, c.newest_ns + 1)[0].size > 0

        self._wait(good_estimates, 10.0, f"valid estimates from board {self.sess.name}")
        # The simulator names its truth by serial, whatever name the configuration gives the board.
        key = self.opts.reference_key or truth_key(board_name(sess.serial))
        self.ref = ReferenceSubscriber(self.session, key, self._cond)
        ref = self.ref
        try:
            self._wait(lambda: ref.newest_ns is not None, 5.0, f"the reference sensor on {key!r}")
        except CalibrateError as err:
            bad = f" ({ref.decode_errors} undecodable payloads: not TRUTH v1?)" if ref.decode_errors else ""
            raise CalibrateError(f"{err}{bad}; check --reference-key and --reference-connect") from None

    def measure(self, k: int, n: int, setpoint: float, direction: str, plan: SweepPlan) -> CalPoint:
        unit = plan.unit
        self.ui.step_begin(k + 1, n, f"{direction:<4} {setpoint * (1e3 if unit == 'A' else 1):8.2f} "
                                     f"{'mA' if unit == 'A' else 'V'}")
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
        self._wait(lambda: ref.newest_ns is not None and ref.newest_ns >= t_b, 5.0,
                   f"the reference sensor on {ref.key!r} at step {k + 1}", tick)
        lh, cur, volt, fault = c.window(t_a, t_b)
        if fault:
            # The reference saw whatever the mover did after the fault; the estimates flagged
            # with it are excluded: the two averages would describe different states.
            raise DriveInterrupted(f"board {self.sess.name} reported a fault during the averaging window")
        pos = ref.window(t_a, t_b)
        expected = plan.average_s * self.sess.excitation_frequency_hz
        if lh.size < max(3, 0.2 * expected) or pos.size == 0:
            log.warning("step %d: only %d good estimates and %d reference samples; point dropped", k + 1,
                        lh.size, pos.size)
            nan = float("nan")
            point = CalPoint(k, direction, setpoint, nan, nan, nan, nan, nan, nan, int(lh.size), int(pos.size),
                             t_a, t_b)
            self.ui.step_end(f"dropped: {lh.size} good estimates, {pos.size} reference samples")
            return point
        point = CalPoint(k, direction, setpoint, float(lh.mean()), float(lh.std()), float(cur.mean()),
                         float(volt.mean()), float(pos.mean()), float(pos.std()), int(lh.size), int(pos.size),
                         t_a, t_b)
        self.ui.step_end(f"L = {point.inductance_h * 1e3:.5f} mH  I_dc = {point.current_a * 1e3:7.2f} mA  "
                         f"V_dc = {point.voltage_v:6.3f} V  x_ref = {point.position_m * 1e3:.4f} mm  "
                         f"({point.n_estimates} estimates, {point.n_reference} reference samples)")
        return point

    def _ramp_to(self, setpoint: float, ramp_s: float, tick=None) -> None:
        """Ramp the drive to ``setpoint``, paced by board time (a step would ring the mover)."""
        start = self._setpoint
        n_ramp = max(1, math.ceil(ramp_s / RAMP_UPDATE_S))
        for j in range(1, n_ramp + 1):
            self.set_drive(start + (setpoint - start) * j / n_ramp)
            if j < n_ramp:
                self._wait_board_time(time.time_ns() + int(RAMP_UPDATE_S * 1e9), 5.0, "estimates while ramping",
                                      tick)

    def hold_level(self, k: int, n: int, setpoint_a: float, settle_s: float, dwell_s: float,
                   ramp_s: float) -> PositionerLevel:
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
        self._wait(lambda: ref.newest_ns is not None and ref.newest_ns >= t_b + 20_000_000, 5.0,
                   f"the reference sensor on {ref.key!r} at level {k + 1}", tick)
        t, lh, cur, fault = c.series(t_a, t_b)
        if fault:
            raise DriveInterrupted(f"board {self.sess.name} reported a fault while holding level {k + 1}")
        rt, rx = ref.series(t_a - 20_000_000, t_b + 20_000_000)
        expected = dwell_s * self.sess.excitation_frequency_hz
        if t.size < 0.5 * expected or rt.size < 2:
            raise DriveInterrupted(f"level {k + 1}: only {t.size} good estimates of ~{expected:.0f} and "
                                   f"{rt.size} reference samples")
        self.ui.step_end(f"{t.size} estimates, I_dc = {np.mean(cur) * 1e3:7.2f} mA, x_ref "
                         f"{np.min(rx) * 1e3:.3f} .. {np.max(rx) * 1e3:.3f} mm")
        return PositionerLevel(float(setpoint_a), t, lh, cur, rt, rx)

    def positioner(self, levels_a: Sequence[float], settle_s: float, dwell_s: float, ramp_s: float,
                   retries: int = 2) -> list[PositionerLevel]:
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
        from solenoid_protocol import BoardState

        sess = self.sess
        deadline = time.monotonic() + self.opts.online_timeout_s
        while True:
            with self.svc._lock:
                online = sess.online
                sess.controller_ns = time.time_ns()
                st = sess.status
            if online:
                break
            if time.monotonic() > deadline:
                raise CalibrateError(f"board {sess.name} did not come back within {self.opts.online_timeout_s:.0f} s")
            with self._cond:
                self._cond.wait(0.05)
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
        raise UsageError("zenoh.config_file: connect/endpoints is not a plain list; add the reference sensor's "
                         "endpoint there and pass --reference-connect none")
    if reference_connect not in eps:
        eps.append(reference_connect)
    zc.insert_json5("connect/endpoints", json.dumps(eps))
    return zc


# ============================================================================ CLI
class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2 (argparse would print the usage too)
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _float_arg(accept: Callable[[float], bool], requirement: str) -> Callable[[str], float]:
    """An argparse ``type`` for a float that must satisfy ``accept`` (NaN and inf never do)."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not (math.isfinite(v) and accept(v)):
            raise argparse.ArgumentTypeError(f"must be {requirement}, got {text}")
        return v
    return parse


_positive_float = _float_arg(lambda v: v > 0, "> 0")
_non_negative_float = _float_arg(lambda v: v >= 0, ">= 0")
_finite_float = _float_arg(lambda v: True, "finite")


def _steps(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 2 <= v <= 100:
        raise argparse.ArgumentTypeError(f"must be in 2..100, got {v}")
    return v


_ENDPOINT = re.compile(r"^[a-z][a-z0-9+-]*/\S+$")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog=PROG,
        description="Calibrate a solenoid board as in Nagai et al. 2016, Sect. 5: sweep the DC drive up and "
                    "down, average the board's carrier inductance and DC current and a reference position "
                    "sensor at each level, fit x = aL^2 + bL + c (and a table x(L, I_dc)) and the force "
                    "coefficient alpha, write a calibration file (TOML, SI units) and a PNG of the fits.",
        epilog="Reference sensor: any node publishing TRUTH v1 payloads (solenoid_protocol.payloads, PROTOCOL.md) "
               "on --reference-key works, e.g. a laser-sensor node; only t0_ns, dt_ns and position_m are read. "
               "The simulator's ground truth (solenoid-sim, default tcp/127.0.0.1:7448) stands in for it. "
               "Stop solenoid-service while calibrating; at the end every board the tool saw is switched off. "
               "Exit status: 0 written, 1 procedure failed, 2 bad arguments or configuration.")
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    p.add_argument("--config", metavar="FILE",
                   help="service configuration (TOML: CAN channels, zenoh, stream, limits); default: built-in")
    p.add_argument("--board", metavar="NAME", help="board to calibrate, e.g. sn1001 (default: the only board online)")
    p.add_argument("--reference-key", metavar="KEY",
                   help="Zenoh key of the reference position sensor's TRUTH v1 payloads "
                        "(default: solenoid-truth/sn<serial>/truth, the simulator's ground truth)")
    p.add_argument("--reference-connect", metavar="ENDPOINT", default=DEFAULT_REFERENCE_CONNECT,
                   help="Zenoh endpoint to connect to for the reference sensor, added to the config's "
                        "zenoh.connect ('none': add nothing) (default %(default)s)")
    p.add_argument("--mode", choices=("current", "voltage"), default="current",
                   help="DC drive mode of the sweep (default %(default)s)")
    p.add_argument("--max-current-a", type=_positive_float, metavar="A",
                   help="top of the current sweep (default: 90 %% of the pull-in current predicted from the "
                        "board's INFO calibration)")
    p.add_argument("--max-voltage-v", type=_positive_float, metavar="V",
                   help="top of the voltage sweep (default: that current times INFO's R_nom)")
    p.add_argument("--steps", type=_steps, default=8, metavar="N",
                   help="levels above zero: 0, max/N, ..., max and back down (2N+1 points) (default %(default)s)")
    p.add_argument("--settle-s", type=_non_negative_float, default=0.8, metavar="S",
                   help="board time to wait at each level before averaging (default %(default)s)")
    p.add_argument("--average-s", type=_positive_float, default=0.5, metavar="S",
                   help="board time to average over at each level (default %(default)s)")
    p.add_argument("--ramp-s", type=_non_negative_float, default=0.2, metavar="S",
                   help="ramp time between levels (default %(default)s)")
    p.add_argument("--positioner", action="store_true",
                   help="positioner calibration: an external stage moves the mover slowly back and forth over "
                        "the whole stroke (the reference sensor measures it) while the DC current is held at "
                        "--steps + 1 levels from 0 to --max-current-a for --dwell-s each; fits a surface "
                        "x(L, I_dc) valid over the whole stroke and current range (needs --mode current)")
    p.add_argument("--dwell-s", type=_positive_float, default=10.0, metavar="S",
                   help="--positioner: time held at each current (s; at least one full stroke of the stage; "
                        "default 10)")
    p.add_argument("--force-law", metavar="FILE",
                   help="--positioner: take alpha, k, mass, x0 and R from this calibration file (an earlier "
                        "sweep) instead of the board's INFO")
    p.add_argument("--position-model", metavar="FILE",
                   help="sweep: keep the position model of this calibration file (e.g. a --positioner "
                        "surface) and fit only alpha and x0 with it")
    p.add_argument("--out", metavar="FILE", help="calibration file to write (default: <board>-calibration.toml)")
    p.add_argument("--plot", metavar="FILE", help="PNG to write (default: the --out file with .png)")
    p.add_argument("--table", action="store_true",
                   help="write the table x(L, I_dc) instead of the quadratic (chosen automatically when the "
                        "quadratic's residual grows with current; both residuals are always reported). Sweeping "
                        "past the pull-in current puts the top levels on the end stop: they are not fitted, but "
                        "measure the coil's saturation at a fixed position for the table")
    p.add_argument("--coil-temperature-c", type=_finite_float, metavar="DEGC",
                   help="coil temperature at the start, for R_nom (default: INFO's reference temperature)")
    p.add_argument("--online-timeout-s", type=_positive_float, default=10.0, metavar="S",
                   help="how long to wait for the board (default %(default)s)")
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default="warning",
                   help="service log level on stderr (default %(default)s)")
    return p


def options_from_args(args: argparse.Namespace, cfg: ServiceConfig) -> Options:
    """Check the arguments against each other and the configuration (:class:`UsageError`)."""
    if args.mode == "current" and args.max_voltage_v is not None:
        raise UsageError("--max-voltage-v needs --mode voltage")
    if args.mode == "voltage" and args.max_current_a is not None:
        raise UsageError("--max-current-a needs --mode current (use --max-voltage-v)")
    maximum = args.max_current_a if args.mode == "current" else args.max_voltage_v
    if args.mode == "current" and maximum is not None and maximum > cfg.limits.current_a_max:
        raise UsageError(f"--max-current-a {maximum} is above limits.current_a_max {cfg.limits.current_a_max}")
    if args.mode == "voltage" and maximum is not None and maximum > cfg.limits.voltage_v_max:
        raise UsageError(f"--max-voltage-v {maximum} is above limits.voltage_v_max {cfg.limits.voltage_v_max}")
    ref = args.reference_connect.strip()
    if ref.lower() != "none" and not _ENDPOINT.match(ref):
        raise UsageError(f"--reference-connect: expected a Zenoh endpoint like tcp/127.0.0.1:7448 or 'none', "
                         f"got {ref!r}")
    if args.reference_key is not None and (not args.reference_key or any(c in args.reference_key for c in " ?#$")):
        raise UsageError(f"--reference-key: not a Zenoh key expression: {args.reference_key!r}")
    out = Path(args.out) if args.out else None
    plot = Path(args.plot) if args.plot else None
    for name, pth in (("--out", out), ("--plot", plot)):
        if pth is not None and not pth.parent.is_dir():
            raise UsageError(f"{name}: directory {str(pth.parent)!r} does not exist")
        if pth is not None and pth.is_dir():
            raise UsageError(f"{name}: {str(pth)!r} is a directory")
    if cfg.stream.excitation_amplitude_v <= 0:
        raise UsageError("stream.excitation_amplitude_v must be > 0 to measure inductance")
    if args.positioner and args.mode != "current":
        raise UsageError("--positioner needs --mode current (the current is held while the stage moves)")
    if args.positioner and args.position_model:
        raise UsageError("--position-model is for the free-mover sweep; --positioner fits the position model")
    if args.force_law and not args.positioner:
        raise UsageError("--force-law needs --positioner (a sweep fits the force law itself)")
    files = {}
    for name, val in (("--force-law", args.force_law), ("--position-model", args.position_model)):
        if val:
            pth = Path(val)
            if not pth.is_file():
                raise UsageError(f"{name}: no such file {val!r}")
            files[name] = pth
    return Options(board=args.board, reference_key=args.reference_key,
                   reference_connect=ref, mode=args.mode, maximum=maximum, steps=args.steps,
                   settle_s=args.settle_s, average_s=args.average_s, ramp_s=args.ramp_s, out=out, plot=plot,
                   table=args.table, online_timeout_s=args.online_timeout_s,
                   coil_temperature_c=args.coil_temperature_c, positioner=bool(args.positioner),
                   dwell_s=args.dwell_s, force_law=files.get("--force-law"),
                   position_model=files.get("--position-model"))


def _sweep_maximum(opts: Options, cfg: ServiceConfig, info_cal: Calibration | None,
                   constants: BoardConstants) -> float:
    if opts.maximum is not None:
        return opts.maximum
    if info_cal is None:
        raise UsageError("the board's INFO calibration is unusable, so the pull-in current cannot be predicted; "
                         f"give --max-{'current-a' if opts.mode == 'current' else 'voltage-v'}")
    try:
        i_pull, _ = predicted_pull_in(info_cal)
    except ValueError as err:
        raise UsageError(f"cannot predict the pull-in current from INFO ({err}); give --max-current-a") from None
    i_max = min(PULL_IN_FRACTION * i_pull, cfg.limits.current_a_max)
    if opts.mode == "current":
        return i_max
    return min(i_max * constants.r_nominal_ohm, cfg.limits.voltage_v_max)


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time (the tool may run inside another program)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


@contextlib.contextmanager
def _service_logging(level: str):
    """The service's log records on stderr at ``level`` for the duration; restored afterwards."""
    logger = logging.getLogger("solenoid_service")
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    old_level, old_propagate = logger.level, logger.propagate
    logger.addHandler(handler)
    logger.setLevel(level.upper())
    logger.propagate = False  # an embedding program's root handlers would print them twice
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.setLevel(old_level)
        logger.propagate = old_propagate


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``solenoid-calibrate`` (returns the exit status)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cfg = load_config(args.config)
        opts = options_from_args(args, cfg)
        require("matplotlib", "the calibration PNG")  # before the run, not after it
    except ServiceError as err:
        print(f"{PROG}: {err}", file=sys.stderr)
        return 2
    display = Display()
    try:
        with _service_logging(args.log_level):
            return run(cfg, opts, display)
    except UsageError as err:
        print(f"{PROG}: {err}", file=sys.stderr)
        return 2
    except (CalibrateError, CalibrationError, ServiceError) as err:
        print(f"{PROG}: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; drive switched off, nothing written", file=sys.stderr)
        return 130


def run(cfg: ServiceConfig, opts: Options, display: Display) -> int:
    """The whole procedure: sweep, fit, write. Raises on failure (see :func:`main`)."""
    cal_tool = Calibrator(cfg, opts, display)
    with display:
        try:
            display.info(f"{PROG} {__version__}: waiting for {opts.board or 'the board'} on "
                         f"{', '.join(c.label for c in cfg.can)} ...")
            cal_tool.open()
            cal_tool.find_board()
            sess = cal_tool.sess
            info = sess.info
            try:
                info_cal = Calibration.from_info(info.calibration)
            except CalibrationError as err:
                log.warning("board %s: INFO calibration unusable (%s); no comparison", sess.name, err)
                info_cal = None
            constants = BoardConstants.from_info(info.calibration)
            if opts.positioner:
                return _run_positioner(cal_tool, cfg, opts, display, info_cal, constants)
            maximum = _sweep_maximum(opts, cfg, info_cal, constants)
            plan = sweep_plan(opts.mode, maximum, opts.steps, settle_s=opts.settle_s, average_s=opts.average_s,
                              ramp_s=opts.ramp_s)
            f_carrier = float(cfg.stream.excitation_frequency_hz)
            duration_s = len(plan.setpoints) * (plan.ramp_s + plan.settle_s + plan.average_s)
            display.info(f"board {sess.name} (serial {sess.serial}, node {sess.node}) online; excitation "
                         f"{cfg.stream.excitation_amplitude_v:g} V at {f_carrier:g} Hz; {opts.mode} sweep "
                         f"0 .. {maximum:.4g} {plan.unit} in {opts.steps} steps up and down "
                         f"({len(plan.setpoints)} points, ~{duration_s:.0f} s)")
            cal_tool.prepare()
            display.info(f"reference sensor: {cal_tool.ref.key}")
            points = cal_tool.sweep(plan)
            f_carrier = float(sess.excitation_frequency_hz)
            board = sess.name
        finally:
            cal_tool.close()
    step = maximum / opts.steps
    min_span = 0.5 * (step if opts.mode == "current" else step / max(constants.r_nominal_ohm, 1e-9))
    now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    key = cal_tool.ref.key if cal_tool.ref is not None else "-"
    desc = (f"{PROG} {__version__}, {now}: board {board}, {opts.mode} sweep 0..{maximum:.4g} {plan.unit} "
            f"in {opts.steps} steps up and down, excitation {cfg.stream.excitation_amplitude_v:g} V "
            f"{f_carrier:g} Hz, reference {key}")
    given = None
    if opts.position_model is not None:
        given = load_calibration(opts.position_model).position
        desc += f", position model from {opts.position_model.name}"
    report = fit_points(points, constants, info=info_cal, f_carrier_hz=f_carrier, force_table=opts.table,
                        coil_temperature_c=opts.coil_temperature_c, stop_tol_m=opts.stop_tol_m,
                        min_current_span_a=min_span, description=desc, position_model=given,
                        position_model_source=str(opts.position_model) if given is not None else "")
    return _write_outputs(opts, display, board, report.calibration, desc, lambda path, title: plot_fit(
        report, path, title=title), summary_lines(report))


def _write_outputs(opts: Options, display: Display, board: str, calibration: Calibration, desc: str,
                   plot_fn: Callable[[Path, str], None], lines: list[str]) -> int:
    """Write the calibration file and its PNG, print the summary; exit code 0."""
    out = opts.out or Path(f"{board}-calibration.toml")
    plot = opts.plot or out.with_suffix(".png")
    save_calibration(calibration, out)
    plot_fn(plot, desc.split(": ", 1)[-1])
    for line in lines:
        print(line, file=display.stream)
    print(f"wrote {out} and {plot}", file=display.stream, flush=True)
    return 0


def _run_positioner(cal_tool: "Calibrator", cfg: ServiceConfig, opts: Options, display: Display,
                    info_cal: Calibration | None, constants: BoardConstants) -> int:
    """``--positioner``: hold current levels while the stage moves, fit the surface, write (inside ``run``)."""
    sess = cal_tool.sess
    force_law = load_calibration(opts.force_law) if opts.force_law is not None else None
    maximum = opts.maximum if opts.maximum is not None else POSITIONER_MAX_FRACTION * cfg.limits.current_a_max
    lowest = first_drive(cfg, "current", constants.r_nominal_ohm)  # Eq. 18: none at I_dc = 0
    levels = [lowest + (maximum - lowest) * k / opts.steps for k in range(opts.steps + 1)]
    f_carrier = float(cfg.stream.excitation_frequency_hz)
    duration_s = len(levels) * (opts.ramp_s + opts.settle_s + opts.dwell_s)
    display.info(f"board {sess.name} (serial {sess.serial}, node {sess.node}) online; excitation "
                 f"{cfg.stream.excitation_amplitude_v:g} V at {f_carrier:g} Hz; positioner calibration at "
                 f"{len(levels)} currents 0 .. {maximum * 1e3:.0f} mA, {opts.dwell_s:g} s each (~{duration_s:.0f} s)")
    cal_tool.prepare()
    display.info(f"reference sensor: {cal_tool.ref.key}")
    held = cal_tool.positioner(levels, opts.settle_s, opts.dwell_s, opts.ramp_s)
    f_carrier = float(sess.excitation_frequency_hz)
    board = sess.name
    now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    src = str(opts.force_law) if opts.force_law is not None else "board INFO"
    desc = (f"{PROG} {__version__}, {now}: board {board}, positioner calibration at {len(levels)} currents "
            f"0..{maximum:.4g} A, {opts.dwell_s:g} s each, excitation {cfg.stream.excitation_amplitude_v:g} V "
            f"{f_carrier:g} Hz, reference {cal_tool.ref.key}, force law from {src}")
    report = fit_positioner(held, constants, f_carrier_hz=f_carrier, info=info_cal, force_law=force_law,
                            force_law_source=src, coil_temperature_c=opts.coil_temperature_c, description=desc)
    return _write_outputs(opts, display, board, report.calibration, desc, lambda path, title: plot_positioner(
        report, path, title=title), positioner_summary_lines(report))


if __name__ == "__main__":
    sys.exit(main())
