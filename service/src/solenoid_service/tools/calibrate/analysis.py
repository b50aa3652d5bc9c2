"""The calibration's pure half: the sweep plan, and the fits from collected points to a calibration.

Nagai et al. (2016), Sect. 5, fit the position-inductance relation by the quadratic
``x = a L**2 + b L + c`` (Eq. 20, Fig. 4, Table 1) and the force coefficient ``alpha`` from the
static balance of spring and magnet under DC current, ``k (x0 - x) = (alpha/2) |dL/dx| I**2``
(Eqs. 2, 3; Fig. 5). Here the points are what :mod:`.procedure` collected from the board's own
carrier measurement and a reference position sensor; nothing in this module does I/O, so every
step is tested against analytic answers (tests/service_calibrate/test_calibrate_fit.py).

* Points where the mover sits on its end stop are detected and dropped from the fits
  (:func:`detect_end_stop`; there the stop, not the spring, balances the magnet); at the stop the
  position is fixed, so those points still measure the coil's saturation (incremental inductance
  falling with current).
* :func:`fit_points` fits Eq. 20 (:func:`~...estimate.fit.fit_quadratic`), a table
  ``x(L, I_dc)`` built from the quadratic in the de-saturated inductance
  (:func:`~...estimate.fit.saturation_table`), and ``alpha`` with ``x0``
  (:func:`~...estimate.fit.fit_alpha`).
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
  cold; its temperature is the given coil temperature (default: the INFO reference temperature,
  i.e. the coil is assumed to be at that temperature before the sweep).
* The model written is the quadratic unless a table is asked for or the quadratic's residual
  grows with current: it is above three times the points' noise and half the scatter of a
  single estimate, and the table, which adds only the current dependence, removes at least
  half of it, significantly (:func:`residual_grows_with_current` explains why a single path
  calls for this form of the test). Both residuals are reported.
* Positioner calibration (:func:`fit_positioner`): every per-cycle estimate is paired with the
  reference position at its instant (the clock lag between the two is found as the one that
  minimises the fit residual) and :class:`~...estimate.models.SurfaceCalibration` is fitted,
  valid over the whole stroke and current range.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ...config import ServiceConfig
from ...errors import CalibrationError
from ...estimate.fit import (
    AlphaFit,
    SaturationFit,
    SurfaceFit,
    dc_resistance_ohm,
    fit_alpha,
    fit_quadratic,
    fit_surface,
    fit_sweep_saturation,
    inductance_margin_h,
    position_residual_m,
    static_balance_residual_n,
    sweep_noise_m,
)
from ...estimate.models import Calibration, PositionModel, QuadraticCalibration, TableCalibration

#: Current above which V_dc / I_dc is a usable resistance (the estimator's own threshold).
R_MIN_CURRENT_A = 0.01
#: Half-widths of the calibrated inductance range beyond the extreme points, in per-window
#: standard deviations: single estimates at the extreme levels scatter by this much around
#: their mean, and without the margin half of them (e.g. every other estimate at rest) would
#: be flagged out of range.
RANGE_MARGIN_SD = 4.0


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


def sweep_plan(mode: str, maximum: float, steps: int, *, settle_s: float, average_s: float, ramp_s: float) -> SweepPlan:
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
    return SweepPlan(
        mode,
        tuple(up + down),
        tuple(["up"] * len(up) + ["down"] * len(down)),
        float(settle_s),
        float(average_s),
        float(ramp_s),
    )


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


def column(points: Sequence[CalPoint], name: str) -> np.ndarray:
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


def detect_end_stop(
    current_a, position_m, stroke_min_m: float, *, tol_m: float = 20e-6, min_current_span_a: float = 1e-3
) -> np.ndarray:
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


def residual_grows_with_current(
    current_a, residual_m, noise_m: float, table_residual_m=None, table_extra_params: int = 0, floor_m: float = 0.0
) -> bool:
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

        ssr_q, ssr_t = n * rms_q**2, n * rms_t**2
        f_stat = ((ssr_q - ssr_t) / table_extra_params) / (ssr_t / dof) if ssr_t > 0 else math.inf
        return bool(f_stat > f_dist.ppf(0.99, table_extra_params, dof))
    i, r = i[ok], r[ok]
    order = np.argsort(i, kind="stable")
    half = i.size // 2
    return _rms(r[order[i.size - half :]]) > 2.0 * _rms(r[order[:half]])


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
    def from_info(cls, info_cal) -> BoardConstants:
        # INFO travels as float32: 7 significant digits are all it holds (4.8e-3, not
        # 0.004800000227987766, in the calibration file).
        def f32(v) -> float:
            return float(f"{float(v):.7g}")

        return cls(
            f32(info_cal.spring_k_n_per_m),
            f32(info_cal.mass_kg),
            f32(info_cal.x0_m),
            f32(info_cal.alpha),
            f32(info_cal.r_nominal_ohm),
            f32(info_cal.r_reference_c),
            f32(info_cal.stroke_min_m),
            f32(info_cal.stroke_max_m),
        )


def fit_points(
    points: Sequence[CalPoint],
    constants: BoardConstants,
    *,
    info: Calibration | None,
    f_carrier_hz: float,
    force_table: bool = False,
    coil_temperature_c: float | None = None,
    stop_tol_m: float = 20e-6,
    min_current_span_a: float = 1e-3,
    description: str = "",
    position_model: PositionModel | None = None,
    position_model_source: str = "",
) -> FitReport:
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
    lh = column(pts, "inductance_h")
    lsd = column(pts, "inductance_sd_h")
    cur = column(pts, "current_a")
    x = column(pts, "position_m")
    xsd = column(pts, "position_sd_m")
    n_est = np.maximum(column(pts, "n_estimates"), 1.0)
    n_ref = np.maximum(column(pts, "n_reference"), 1.0)
    finite = np.isfinite(lh) & np.isfinite(cur) & np.isfinite(x)
    at_stop = (
        detect_end_stop(cur, x, constants.stroke_min_m, tol_m=stop_tol_m, min_current_span_a=min_current_span_a)
        & finite
    )
    used = finite & ~at_stop
    if used.sum() < 4:
        raise CalibrationError(
            f"only {int(used.sum())} usable points off the end stop ({int(finite.sum())} "
            f"measured, {int(at_stop.sum())} on the stop); need at least 4 — use more "
            f"--steps or a smaller --max-current-a"
        )
    if np.ptp(x[used]) < 5 * stop_tol_m:
        raise CalibrationError(
            f"the mover hardly moved ({np.ptp(x[used]) * 1e6:.1f} um over the sweep); "
            f"raise --max-current-a / --max-voltage-v"
        )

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
    grows = residual_grows_with_current(
        cur[used],
        res_q[used],
        noise,
        None if res_t is None else res_t[used],
        table_extra_params=1 if joint else 0,
        floor_m=floor,
    )
    if (force_table or grows) and table is None:
        raise CalibrationError(
            f"a table was {'requested' if force_table else 'needed'} but could not be built ({note})"
        )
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
            raise CalibrationError(
                f"the given position model does not cover {missing} of the sweep's {int(used.sum())} points"
            )

    k = constants.spring_k_n_per_m
    a_fit = fit_alpha(cur[used], x[used], model, k, constants.x0_m, fit_x0=True)
    a_info_x0 = fit_alpha(cur[used], x[used], model, k, constants.x0_m, fit_x0=False)
    a_res = static_balance_residual_n(model, cur, x, a_fit.alpha, a_fit.x0_m, k)

    # R_nom from the first level with enough current, coil still cold.
    r_nom, r_src = constants.r_nominal_ohm, "INFO (no level with |I_dc| >= 10 mA)"
    first = dc_resistance_ohm(cur, column(pts, "voltage_v"), finite, min_current_a=R_MIN_CURRENT_A)
    if first is not None:
        r_nom, j = first
        r_src = f"V_dc/I_dc at step {pts[j].index + 1} ({pts[j].current_a * 1e3:.1f} mA)"
    if not (math.isfinite(r_nom) and r_nom > 0):
        r_nom, r_src = constants.r_nominal_ohm, "INFO (measured V_dc/I_dc not positive)"
    t_ref = constants.r_reference_c if coil_temperature_c is None else float(coil_temperature_c)

    info_rms = float("nan") if info is None else _rms(position_residual_m(info.position, lh, cur, x)[used])

    cal = Calibration(
        position=model,
        alpha=a_fit.alpha,
        spring_k_n_per_m=k,
        mass_kg=constants.mass_kg,
        x0_m=a_fit.x0_m,
        r_nominal_ohm=r_nom,
        r_reference_c=t_ref,
        stroke_min_m=constants.stroke_min_m,
        stroke_max_m=constants.stroke_max_m,
        cal_frequency_hz=float(f_carrier_hz),
        description=description,
    )
    return FitReport(
        points=pts,
        at_stop=at_stop,
        used=used,
        quadratic=quad,
        quadratic_residual_m=res_q,
        quadratic_rms_m=q_rms,
        table=table,
        table_quadratic=table_quad,
        saturation=sat,
        table_residual_m=res_t,
        table_rms_m=t_rms,
        table_note=note,
        residual_grows=grows,
        noise_m=noise,
        window_sd_m=window_sd_m,
        model_kind=kind,
        model_reason=reason,
        alpha=a_fit,
        alpha_info_x0=a_info_x0,
        alpha_residual_n=a_res,
        info=info,
        info_rms_m=info_rms,
        r_nominal_ohm=r_nom,
        r_reference_c=t_ref,
        r_source=r_src,
        calibration=cal,
    )


# ============================================================================ positioner
@dataclass(frozen=True)
class PositionerLevel:
    """One held current of a positioner calibration: the estimates and the reference over its dwell."""

    setpoint_a: float
    t_ns: np.ndarray  # estimate instants (host CLOCK_REALTIME ns)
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


def pair_with_reference(
    t_ns: np.ndarray, ref_t_ns: np.ndarray, ref_position_m: np.ndarray, lag_ns: float = 0.0, max_gap_ns: int = 5_000_000
) -> np.ndarray:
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


def fit_positioner(
    levels: Sequence[PositionerLevel],
    constants: BoardConstants,
    *,
    f_carrier_hz: float,
    info: Calibration | None = None,
    force_law: Calibration | None = None,
    force_law_source: str = "INFO",
    coil_temperature_c: float | None = None,
    lag_search_s: float = 0.005,
    lag_step_s: float = 1e-4,
    description: str = "",
) -> PositionerReport:
    """Fit :class:`~...estimate.models.SurfaceCalibration` to a positioner calibration (pure).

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
        raise CalibrationError(
            "the estimates and the reference do not overlap in time (is the reference "
            "sensor's clock the host's? see --reference-key)"
        )
    jb = int(np.argmin(rms))
    lag = float(lags[jb])
    if 0 < jb < lags.size - 1 and np.all(np.isfinite(rms[jb - 1 : jb + 2])):
        y0, y1, y2 = rms[jb - 1 : jb + 2]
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
        cal = Calibration(
            position=fit.model,
            alpha=src.alpha,
            spring_k_n_per_m=src.spring_k_n_per_m,
            mass_kg=src.mass_kg,
            x0_m=src.x0_m,
            r_nominal_ohm=src.r_nominal_ohm,
            r_reference_c=src.r_reference_c,
            stroke_min_m=src.stroke_min_m,
            stroke_max_m=src.stroke_max_m,
            cal_frequency_hz=float(f_carrier_hz),
            temp_coefficient_per_k=src.temp_coefficient_per_k,
            description=description,
        )
    else:
        cal = Calibration(
            position=fit.model,
            alpha=constants.alpha,
            spring_k_n_per_m=constants.spring_k_n_per_m,
            mass_kg=constants.mass_kg,
            x0_m=constants.x0_m,
            r_nominal_ohm=constants.r_nominal_ohm,
            r_reference_c=t_ref,
            stroke_min_m=constants.stroke_min_m,
            stroke_max_m=constants.stroke_max_m,
            cal_frequency_hz=float(f_carrier_hz),
            description=description,
        )
    return PositionerReport(
        levels=lv,
        lag_s=lag,
        lag_curve=(lags, rms),
        inductance_h=lh,
        current_a=cur,
        position_m=x,
        fit=fit,
        residual_m=resid,
        info_rms_m=info_rms,
        force_law_source=force_law_source,
        calibration=cal,
    )


def positioner_summary_lines(report: PositionerReport) -> list[str]:
    f = report.fit
    m = report.model
    lines = [
        f"positioner calibration: {len(report.levels)} current levels "
        f"({', '.join(f'{abs(v.setpoint_a) * 1e3:.0f}' for v in report.levels)} mA), "
        f"{f.n_points} per-cycle points ({f.n_rejected} rejected)",
        f"  surface x(L, I) over {m.x_min_m * 1e3:.3f} .. {m.x_max_m * 1e3:.3f} mm, |I| <= {m.i_max_a * 1e3:.0f} mA: "
        f"residual RMS {f.residual_rms_m * 1e6:.2f} um (max {f.residual_max_m * 1e6:.1f} um; one cycle's "
        f"noise included), inverse L(x, I) {f.inverse_residual_rms_m * 1e6:.2f} um",
        f"  reference lag {report.lag_s * 1e3:.3f} ms (estimate instants vs reference)",
    ]
    if math.isfinite(report.info_rms_m):
        lines.append(f"  INFO quadratic on the same points: {report.info_rms_m * 1e6:.1f} um RMS")
    c = report.calibration
    lines.append(
        f"  force law from {report.force_law_source}: alpha {c.alpha:.4g}, k {c.spring_k_n_per_m:.4g} N/m, "
        f"x0 {c.x0_m * 1e3:.4f} mm (run a free-mover sweep with --position-model to fit alpha and x0 "
        f"with this surface)"
    )
    return lines


def equilibrium_curve(
    model: PositionModel, alpha: float, spring_k_n_per_m: float, x0_m: float, n: int = 400
) -> tuple[np.ndarray, np.ndarray]:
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
    return i[: j + 1], f[: j + 1]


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
        sd = f" +- {s.saturation_sd_per_a2:.2g}" if s is not None and math.isfinite(s.saturation_sd_per_a2) else ""
        out.append(
            f"table x(L, |I_dc|): {report.table.current_a.size} x {report.table.inductance_h.size}, "
            f"residual {report.table_rms_m * 1e6:.2f} um RMS; saturation kappa = "
            f"{s.saturation_per_a2 if s else 0.0:.4g}{sd} 1/A^2 from {s.source if s else '-'} "
            f"(incremental L {100 * (s.drop_at(i_top) if s else 0.0):.2f} % lower at {i_top * 1e3:.0f} mA)"
        )
    if report.table_note:
        out.append(f"table: {report.table_note}")
    if math.isfinite(report.info_rms_m):
        out.append(f"INFO quadratic on the same points: {report.info_rms_m * 1e6:.1f} um RMS error")
    a = report.alpha
    out.append(
        f"alpha = {a.alpha:.4f}, x0 = {a.x0_m * 1e3:.4f} mm (fitted together; force residual "
        f"{a.residual_rms_n * 1e3:.3f} mN RMS over {a.n_points} points); with the INFO x0 "
        f"{report.alpha_info_x0.x0_m * 1e3:.3f} mm: alpha = {report.alpha_info_x0.alpha:.4f}, "
        f"{report.alpha_info_x0.residual_rms_n * 1e3:.3f} mN RMS"
    )
    out.append(f"R_nom = {report.r_nominal_ohm:.4f} ohm at {report.r_reference_c:.1f} degC ({report.r_source})")
    out.append(f"model written: {report.model_kind} ({report.model_reason})")
    return out
