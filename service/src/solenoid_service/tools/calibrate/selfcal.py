"""``solenoid-calibrate --self``: drive the releases, fit them (:mod:`...estimate.selfcal`), write.

The procedure, through the service's public API only (as :class:`~.procedure.Calibrator`):

1. pull the mover onto the closed stop with ``pull_a`` (twice INFO's predicted pull-in current,
   within ``limits.current_a_max``) and step down through the contact currents, each held
   ``hold_s`` and averaged over its second half (:func:`~...estimate.selfcal.stop_contact`
   checks that it is a plateau): ``L(0, I)``, the saturation law at the closed stop;
2. for each release current: pull onto the stop again, step the drive to ``I_r`` and keep every
   per-cycle estimate for ``flight_s``: the flight to the open stop and its ring-down;
3. fit (:func:`~...estimate.selfcal.build_selfcal`) and build the calibration: the table
   ``x(L, |I|)``, INFO's ``k`` and ``alpha``, the mass ``k / omega**2``, ``x0`` and the viscous
   damping ``2 zeta omega m`` from the motion (the observers model it).

No reference sensor is used.
"""

from __future__ import annotations

import datetime as _dt
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from solenoid_protocol.payloads import StateFlags

from ... import __version__
from ...estimate.dsp import DEFAULT_N_CYCLES
from ...estimate.models import Calibration
from ...estimate.selfcal import Flight, Priors, SelfCalError, SelfCalReport, StopContact, build_selfcal, stop_contact
from ...extras import require
from .analysis import BoardConstants, first_drive, predicted_pull_in
from .procedure import CalibrateError, Calibrator, DriveInterrupted

#: Contact currents as multiples of the predicted pull-in current (held on the stop: above the
#: release current, which is below pull-in).
CONTACT_FACTORS = (2.0, 1.75, 1.5, 1.3, 1.15)
#: Contact currents as fractions of the top current when the drive caps it below twice the pull-in.
CAPPED_CONTACT_FACTORS = (1.0, 0.9, 0.8, 0.7)
#: Release currents as fractions of the predicted pull-in current (low: the magnetic term, whose
#: alpha is INFO's, stays small; three give the saturation axis a check).
RELEASE_FACTORS = (0.15, 0.22, 0.3)


def estimate_window_s(carrier_hz: float) -> float:
    """The span of the coil that one estimate averages: the service demodulator's window,
    ``DEFAULT_N_CYCLES`` carrier periods (2 ms at 1 kHz), not the one period between estimates.
    The flight model averages ``x(t)`` over it (:mod:`...estimate.selfcal`)."""
    return DEFAULT_N_CYCLES / float(carrier_hz)


@dataclass(frozen=True)
class SelfPlan:
    pull_a: float
    contact_a: tuple[float, ...]
    release_a: tuple[float, ...]
    hold_s: float = 0.4
    flight_s: float = 0.8
    contact_timeout_s: float = 3.0

    @property
    def duration_s(self) -> float:
        return self.hold_s * (1 + len(self.contact_a)) + len(self.release_a) * (self.hold_s + self.flight_s)


def self_plan(
    i_pull_in_a: float,
    current_max_a: float,
    lowest_a: float,
    *,
    hold_s: float = 0.4,
    flight_s: float = 0.8,
    drive_max_a: float = math.inf,
) -> SelfPlan:
    """The plan: contacts at :data:`CONTACT_FACTORS` of the pull-in current, releases at
    :data:`RELEASE_FACTORS`; ``drive_max_a`` the largest current the drive can hold (voltage).

    When the drive cannot reach twice the pull-in current (the TAU0730: 40 ohm, 0.175 A within
    10 V less the excitation's 3 V, pull-in ~0.15 A), the contacts are spread below the top
    instead, down to 70 % of it: once on the stop the mover is held by far less than the pull-in
    current (the gap is closed), and :func:`~...estimate.selfcal.stop_contact` drops one that is not.
    """
    top = min(CONTACT_FACTORS[0] * i_pull_in_a, 0.9 * current_max_a, drive_max_a)
    if top >= CONTACT_FACTORS[0] * i_pull_in_a:
        contacts = tuple(sorted({min(f * i_pull_in_a, top) for f in CONTACT_FACTORS}, reverse=True))
    else:
        contacts = tuple(top * f for f in CAPPED_CONTACT_FACTORS)
    release = tuple(max(lowest_a, f * i_pull_in_a) for f in RELEASE_FACTORS)
    return SelfPlan(top, contacts, tuple(sorted(set(release))), hold_s, flight_s)


def plan_pull_in(info_cal: Calibration) -> float:
    """The pull-in current (A) the plan is scaled by, from INFO (:func:`~.analysis.predicted_pull_in`).

    INFO's quadratic may end short of the spring's rest point (the TAU0730's ends at 4.40 mm, its
    x0 is 4.5 mm): then the balance ``k (x0 - x) = (alpha/2) |dL/dx| I**2`` is followed from the
    end of the range, with the spring's force still from ``x0``. Only the plan uses it (the
    releases at 15-30 % of it, the contacts above it), so a few per cent do not matter.
    """
    try:
        return predicted_pull_in(info_cal)[0]
    except ValueError:
        lo, hi = info_cal.position.position_range_m(0.0)
        x0 = info_cal.x0_m
        if not lo < hi < x0:
            raise
        x = np.linspace(hi, lo, 2000)
        g = 0.5 * info_cal.alpha * np.abs(info_cal.position.dl_dx_h_per_m(x, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            i = np.sqrt(info_cal.spring_k_n_per_m * (x0 - x) / g)
        i = np.where(np.isfinite(i), i, -np.inf)
        falls = np.flatnonzero(np.diff(i) < 0)
        return float(i[int(falls[0]) if falls.size else i.size - 1])


def priors_of(constants: BoardConstants) -> Priors:
    return Priors(
        spring_k_n_per_m=constants.spring_k_n_per_m,
        mass_kg=constants.mass_kg,
        x0_m=constants.x0_m,
        alpha=constants.alpha,
        stroke_min_m=constants.stroke_min_m,
        stroke_max_m=constants.stroke_max_m,
    )


class SelfCalibrator:
    """Steps 1-2 of the module docstring on a :class:`~.procedure.Calibrator` already prepared."""

    def __init__(self, cal: Calibrator) -> None:
        self.cal = cal

    def _step_to(self, current_a: float, what: str, timeout_s: float = 10.0) -> int:
        """Step the drive to ``current_a``; the instant (estimate time, ns) of the first estimate whose
        current has moved most of the way there. The windows are placed by the data, not by the
        host's clock at the command: a board (or simulator) running late stamps its estimates
        earlier than the command's host time, one running early later."""
        c = self.cal
        c.set_drive(current_a)
        prev = c.collector.newest_ns or 0
        start = None
        deadline = time.monotonic() + timeout_s
        while True:
            t, _, cur, _ = c.collector.series(prev + 1, 2**62)
            if start is None and cur.size:
                start = float(cur[0])
            if start is not None:
                near = np.flatnonzero(np.abs(cur - current_a) <= 0.3 * abs(start - current_a) + 2e-3)
                if near.size:
                    return int(t[near[0]])
            if time.monotonic() > deadline:
                raise DriveInterrupted(
                    f"board {c.board}: the current did not follow the step to {current_a * 1e3:.0f} mA while {what}"
                )
            c.wait_board_time((c.collector.newest_ns or 0) + 20_000_000, 5.0, what)

    def _contact(self, current_a: float, plan: SelfPlan, what: str) -> StopContact:
        """Drive ``current_a`` and wait for the closed-stop plateau: the last ``hold_s / 2`` of
        estimates pass :func:`~...estimate.selfcal.stop_contact`, at least ``hold_s`` after the step
        (the pull, the bounces on the stop and the coil's settling come first); up to
        ``contact_timeout_s``, then the contact's own refusal (``no end-stop contact detected``)."""
        c = self.cal
        t0 = self._step_to(current_a, what)
        t_min = t0 + int(plan.hold_s * 1e9)
        deadline = t0 + int(plan.contact_timeout_s * 1e9)
        half = int(0.5 * plan.hold_s * 1e9)
        t_check = t_min
        while True:
            c.wait_board_time(t_check, plan.hold_s + 5.0, what)
            _, lh, cur, fault = c.collector.series(t_check - half, t_check)
            if fault:
                raise DriveInterrupted(f"board {c.board} reported a fault while {what}")
            try:
                return stop_contact(lh, cur, halves=False)
            except SelfCalError:
                if t_check >= deadline:
                    raise
            t_check += int(0.1e9)

    def contacts(self, plan: SelfPlan) -> list[StopContact]:
        ui = self.cal.ui
        out = []
        self._contact(plan.pull_a, plan, "pulling onto the closed stop")
        for k, i_a in enumerate(plan.contact_a):
            ui.step_begin(k + 1, len(plan.contact_a), f"closed stop {i_a * 1e3:7.1f} mA")
            try:
                sc = self._contact(i_a, plan, f"holding the closed stop at {i_a * 1e3:.0f} mA")
            except SelfCalError as err:
                ui.step_end(f"dropped: {err}")
                continue
            out.append(sc)
            ui.step_end(f"L = {sc.inductance_h * 1e3:.5f} mH (sd {sc.inductance_sd_h * 1e6:.2f} uH, {sc.n} estimates)")
        return out

    def flight(self, k: int, n: int, plan: SelfPlan, i_r: float) -> Flight:
        c = self.cal
        c.ui.step_begin(k + 1, n, f"release {i_r * 1e3:7.1f} mA")
        # Refuses with "no end-stop contact detected" if the pull does not close the gap.
        self._contact(plan.pull_a, plan, "pulling onto the closed stop")
        t_step = self._step_to(i_r, f"releasing to {i_r * 1e3:.0f} mA")
        t_end = t_step + int(plan.flight_s * 1e9)
        c.wait_board_time(t_end, plan.flight_s + 5.0, f"estimates of the release at {i_r * 1e3:.0f} mA")
        t0 = t_step - 20_000_000
        t, lh, cur, fault = c.collector.series(t0, t_end)
        if fault:
            raise DriveInterrupted(f"board {c.board} reported a fault during the release at {i_r * 1e3:.0f} mA")
        sat = c.collector.count_flagged(t0, t_end, StateFlags.ADC_SATURATED)
        # A hole in the first half of the record (the board's stream disturbed: a loaded host, a
        # lost frame) leaves too little of the flight to fit: release again.
        first = t[(t >= t_step) & (t < t_step + int(0.5 * plan.flight_s * 1e9))]
        if first.size < 2 or np.max(np.diff(first)) > 5.0e9 / c.carrier_hz():
            raise DriveInterrupted(f"board {c.board}: the estimates of the release at {i_r * 1e3:.0f} mA have a hole")
        c.ui.step_end(f"{t.size} estimates, L {np.min(lh) * 1e3:.4f} .. {np.max(lh) * 1e3:.4f} mH")
        return Flight((t - t0) * 1e-9, lh, cur, i_r, estimate_window_s(c.carrier_hz()), adc_saturated=sat)

    def _retried(self, step, what: str, retries: int):
        """``step()``, again after an interruption (the board silent, or its watchdog cut the drive)."""
        for attempt in range(retries + 1):
            try:
                return step()
            except DriveInterrupted as err:
                if attempt == retries:
                    raise
                self.cal.ui.info(f"  {err}; {what} (retry {attempt + 1}/{retries})")
                self.cal.wait_online()
        raise AssertionError("unreachable")

    def run(self, plan: SelfPlan, retries: int = 2) -> tuple[list[StopContact], list[Flight]]:
        ui = self.cal.ui
        ui.sweep_begin(len(plan.contact_a) + len(plan.release_a))
        contacts = self._retried(lambda: self.contacts(plan), "holding the closed stop again", retries)
        flights = []
        for k, i_r in enumerate(plan.release_a):
            flights.append(
                self._retried(
                    lambda k=k, i_r=i_r: self.flight(k, len(plan.release_a), plan, i_r), "releasing again", retries
                )
            )
        self.cal.set_drive(0.0)
        return contacts, flights


def save_record(path: str | Path, contacts: Sequence[StopContact], flights: Sequence[Flight], prior: Priors) -> None:
    """``--self-record``: the measured contacts and flights and INFO's priors, as ``.npz``, so that a
    run's fit can be repeated offline (:func:`load_record`, :func:`~...estimate.selfcal.build_selfcal`)."""
    arrays: dict[str, np.ndarray] = {
        "contacts": np.array([[c.current_a, c.inductance_h, c.inductance_sd_h, c.n] for c in contacts], dtype=float),
        "priors": np.array(
            [prior.spring_k_n_per_m, prior.mass_kg, prior.x0_m, prior.alpha, prior.stroke_min_m, prior.stroke_max_m]
        ),
        "flights": np.array([[f.release_current_a, f.window_s, f.adc_saturated] for f in flights], dtype=float),
    }
    for k, f in enumerate(flights):
        arrays[f"flight{k}"] = np.vstack([f.t_s, f.inductance_h, f.current_a])
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.npz")
    savez: Any = np.savez  # numpy's stub reads **arrays as possibly its allow_pickle flag
    savez(tmp, **arrays)
    tmp.replace(path)


def load_record(path: str | Path) -> tuple[list[StopContact], list[Flight], Priors]:
    """What :func:`save_record` wrote: ``(contacts, flights, priors)``."""
    with np.load(path) as z:
        contacts = [StopContact(float(r[0]), float(r[1]), float(r[2]), int(r[3])) for r in z["contacts"]]
        prior = Priors(*(float(v) for v in z["priors"]))
        flights = []
        for k, (i_r, win, sat) in enumerate(z["flights"]):
            t, lh, cur = z[f"flight{k}"]
            flights.append(Flight(t, lh, cur, float(i_r), float(win), adc_saturated=int(sat)))
    return contacts, flights, prior


def calibration_of(report: SelfCalReport, constants: BoardConstants, f_carrier_hz: float, description: str):
    k = constants.spring_k_n_per_m
    # the ring-down's damping ratio, weighted as omega is; c = 2 zeta omega m with m = k / omega**2
    zeta = float(np.average([f.zeta for f in report.flights], weights=[f.t_s.size for f in report.flights]))
    return Calibration(
        position=report.table,
        alpha=constants.alpha,
        spring_k_n_per_m=k,
        mass_kg=k / report.omega_rad_s**2,
        x0_m=report.x0_m,
        r_nominal_ohm=constants.r_nominal_ohm,
        r_reference_c=constants.r_reference_c,
        stroke_min_m=constants.stroke_min_m,
        stroke_max_m=constants.stroke_max_m,
        cal_frequency_hz=float(f_carrier_hz),
        description=description,
        damping_n_s_per_m=2.0 * zeta * k / report.omega_rad_s,
        desaturated=report.curve,  # what a board stores as it is (solenoid-calibrate --store)
    )


def summary_lines(report: SelfCalReport) -> list[str]:
    lines = [
        f"self-calibration: {len(report.flights)} flights, {len(report.contacts)} closed-stop contacts "
        f"({', '.join(f'{c.current_a * 1e3:.0f}' for c in report.contacts)} mA)",
        f"  closed stop: L00 = {report.l00_h * 1e3:.5f} mH, saturation kappa = {report.saturation_per_a2:.4g} 1/A^2",
    ]
    for f in report.flights:
        lines.append(
            f"  release {f.release_current_a * 1e3:5.1f} mA: omega {f.omega_rad_s:.2f} rad/s "
            f"({f.omega_rad_s / (2 * math.pi):.2f} Hz), zeta {f.zeta:.4f}, x0 {f.x0_m * 1e3:.4f} mm, "
            f"F_c/k {f.friction_m * 1e6:.1f} um, restitution {f.restitution:.2f}, {f.impacts} impacts, "
            f"{f.t_s.size} estimates, residual {f.residual_rms_h * 1e6:.3f} uH RMS "
            f"({f.residual_rms_h / f.noise_h:.2f} x scatter)"
        )
    lines += [f"  dropped: {d}" for d in report.dropped]
    lines.append(
        f"  flights agree within {report.spread_m * 1e6:.1f} um after de-saturation; table "
        f"{report.table.current_a.size} x {report.table.inductance_h.size} over 0 .. "
        f"{report.table.current_a[-1] * 1e3:.0f} mA"
    )
    return lines


def plot_selfcal(report: SelfCalReport, path: str | Path, *, title: str = "") -> None:
    """Three panels: the flights x(t) with L(t), the inductance residuals, the (L, I) coverage."""
    require("matplotlib", "the calibration PNG")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(14.0, 4.6), dpi=100)
    FigureCanvasAgg(fig)
    ax1, ax2, ax3 = fig.subplots(1, 3)
    for f in report.flights:
        t = f.t_s - f.t_s[0]
        ax1.plot(t * 1e3, f.position_m * 1e3, lw=1.0, label=f"x(t) fitted, {f.release_current_a * 1e3:.0f} mA")
        ax2.plot(t * 1e3, f.residual_h * 1e6, ".", ms=2, label=f"{f.release_current_a * 1e3:.0f} mA")
    ax1.set_xlabel("time since release (ms)")
    ax1.set_ylabel("fitted position (mm)")
    ax1.set_title("flights (ODE fit)")
    ax1.legend(fontsize=7)
    ax2.set_xlabel("time since release (ms)")
    ax2.set_ylabel("L measured - model (uH)")
    ax2.set_title("residuals")
    ax2.legend(fontsize=7)
    tab = report.table
    for j in range(0, tab.current_a.size, max(1, tab.current_a.size // 6)):
        ax3.plot(tab.inductance_h * 1e3, tab.position_m_table[j] * 1e3, lw=0.8, color="0.6")
    for f in report.flights:
        ax3.plot(
            f.inductance_h * 1e3, f.position_m * 1e3, ".", ms=1.5, label=f"flight {f.release_current_a * 1e3:.0f} mA"
        )
    ax3.plot([c.inductance_h * 1e3 for c in report.contacts], [0.0] * len(report.contacts), "k^", label="closed stop")
    ax3.set_xlabel("inductance (mH)")
    ax3.set_ylabel("position (mm)")
    ax3.set_title("coverage: samples and table rows x(L, I)")
    ax3.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, format="png")
    tmp.replace(path)


def run_self(cal_tool: Calibrator, cfg, opts, display, info_cal: Calibration | None, constants: BoardConstants):
    """``--self`` inside :func:`~.cli.run`: returns ``(calibration, description, plot_fn, lines)``."""
    if info_cal is None:
        raise CalibrateError("--self needs the board's INFO mechanics (the INFO calibration is unusable)")
    try:
        i_pull = plan_pull_in(info_cal)
    except ValueError as err:
        raise CalibrateError(f"cannot predict the pull-in current from INFO ({err})") from None
    if opts.maximum is not None:
        i_pull = opts.maximum / CONTACT_FACTORS[0]
    lowest = first_drive(cfg, "current", constants.r_nominal_ohm)
    # The largest current the drive can hold: the limit, and what the voltage limit drives through
    # the coil's resistance (the TAU0730's 40 ohm at 12 V: 0.3 A, less once warm).
    # The largest current the drive can hold: what the voltage limit, less the excitation's
    # amplitude riding on it, drives through the coil's resistance (the TAU0730's 40 ohm:
    # (10 - 3) V / 40 ohm = 0.175 A; above it the output clips and the current never settles).
    drive_max = (cfg.limits.voltage_v_max - cfg.stream.excitation_amplitude_v) / max(constants.r_nominal_ohm, 1e-9)
    plan = self_plan(i_pull, cfg.limits.current_a_max, lowest, drive_max_a=drive_max)
    display.info(
        f"self-calibration of board {cal_tool.board}: closed stop at "
        f"{', '.join(f'{i * 1e3:.0f}' for i in plan.contact_a)} mA, releases to "
        f"{', '.join(f'{i * 1e3:.0f}' for i in plan.release_a)} mA (~{plan.duration_s:.0f} s), no reference sensor"
    )
    cal_tool.prepare(reference=False)
    contacts, flights = SelfCalibrator(cal_tool).run(plan)
    f_carrier = cal_tool.carrier_hz()
    prior = priors_of(constants)
    if opts.self_record is not None:
        save_record(opts.self_record, contacts, flights, prior)
        display.info(f"recorded the contacts and flights in {opts.self_record}")
    display.info(f"fitting {len(flights)} flights (no reference) ...")
    t_fit = time.perf_counter()
    report = build_selfcal(flights, contacts, prior)
    display.info(f"  fitted in {time.perf_counter() - t_fit:.1f} s")
    now = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    desc = (
        f"solenoid-calibrate {__version__}, {now}: board {cal_tool.board}, self-calibration (no reference): "
        f"{len(flights)} releases to {', '.join(f'{i * 1e3:.0f}' for i in plan.release_a)} mA, closed stop at "
        f"{len(contacts)} currents, excitation {cfg.stream.excitation_amplitude_v:g} V {f_carrier:g} Hz"
    )
    cal = calibration_of(report, constants, f_carrier, desc)
    return cal, desc, (lambda path, title: plot_selfcal(report, path, title=title)), summary_lines(report)


__all__: Sequence[str] = (
    "SelfPlan",
    "estimate_window_s",
    "SelfCalibrator",
    "self_plan",
    "run_self",
    "plot_selfcal",
    "summary_lines",
    "save_record",
    "load_record",
)
