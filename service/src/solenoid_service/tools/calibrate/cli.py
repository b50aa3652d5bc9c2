"""``solenoid-calibrate``: the command line around the calibration procedure.

Parses and checks the arguments (:func:`options_from_args`: every refusal is one line on
stderr), runs :class:`~.procedure.Calibrator` against the board, fits what it collected
(:mod:`.analysis`), writes the calibration file and its PNG (:mod:`.plots`) and prints the
summary. Progress goes to stdout: a rich bar per sweep step on a terminal, plain lines otherwise.

Exit codes: 0 calibration written; 1 the procedure failed (no board, silent reference, fit
failed); 2 bad arguments or configuration (one line on stderr); 130 interrupted.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import logging
import math
import re
import sys
from collections.abc import Callable
from pathlib import Path

from ... import __version__
from ...config import ServiceConfig, load_config
from ...errors import CalibrationError, ServiceError
from ...estimate.calfile import load_calibration, save_calibration
from ...estimate.models import Calibration
from ...extras import available, require
from . import plots, store
from .analysis import (
    BoardConstants,
    first_drive,
    fit_points,
    fit_positioner,
    positioner_summary_lines,
    predicted_pull_in,
    summary_lines,
    sweep_plan,
)
from .procedure import CalibrateError, Calibrator, Options, UsageError

log = logging.getLogger("solenoid_service.tools.calibrate")

PROG = "solenoid-calibrate"
DEFAULT_REFERENCE_CONNECT = "tcp/127.0.0.1:7448"
#: Default sweep maximum as a fraction of the pull-in current predicted from INFO.
PULL_IN_FRACTION = 0.9
#: Default top current of a positioner calibration, as a fraction of limits.current_a_max: the
#: stage holds the mover, so pull-in does not bound it, and the estimator should be calibrated
#: over the currents a controller may command.
POSITIONER_MAX_FRACTION = 0.75


# ============================================================================ display
class Display:
    """Progress: a rich bar per sweep step on a terminal, plain lines otherwise."""

    def __init__(self, stream=None, live: bool | None = None) -> None:
        self.stream = stream if stream is not None else sys.stdout
        # progress bars need rich (the [monitor] extra); without it, plain lines
        self.live = (bool(self.stream.isatty()) and available("rich")) if live is None else live
        self._progress = None
        self._overall = None
        self._task = None

    def __enter__(self) -> Display:
        if self.live:
            from rich.console import Console
            from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn

            self._progress = Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                TaskProgressColumn(),
                TimeElapsedColumn(),
                console=Console(file=self.stream),
            )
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


# ============================================================================ command line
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
        "Exit status: 0 written, 1 procedure failed, 2 bad arguments or configuration.",
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    p.add_argument(
        "--config",
        metavar="FILE",
        help="service configuration (TOML: CAN channels, zenoh, stream, limits); default: built-in",
    )
    p.add_argument("--board", metavar="NAME", help="board to calibrate, e.g. sn1001 (default: the only board online)")
    p.add_argument(
        "--reference-key",
        metavar="KEY",
        help="Zenoh key of the reference position sensor's TRUTH v1 payloads "
        "(default: solenoid-truth/sn<serial>/truth, the simulator's ground truth)",
    )
    p.add_argument(
        "--reference-connect",
        metavar="ENDPOINT",
        default=DEFAULT_REFERENCE_CONNECT,
        help="Zenoh endpoint to connect to for the reference sensor, added to the config's "
        "zenoh.connect ('none': add nothing) (default %(default)s)",
    )
    p.add_argument(
        "--mode",
        choices=("current", "voltage"),
        default="current",
        help="DC drive mode of the sweep (default %(default)s)",
    )
    p.add_argument(
        "--max-current-a",
        type=_positive_float,
        metavar="A",
        help="top of the current sweep (default: 90 %% of the pull-in current predicted from the "
        "board's INFO calibration)",
    )
    p.add_argument(
        "--max-voltage-v",
        type=_positive_float,
        metavar="V",
        help="top of the voltage sweep (default: that current times INFO's R_nom)",
    )
    p.add_argument(
        "--steps",
        type=_steps,
        default=8,
        metavar="N",
        help="levels above zero: 0, max/N, ..., max and back down (2N+1 points) (default %(default)s)",
    )
    p.add_argument(
        "--settle-s",
        type=_non_negative_float,
        default=0.8,
        metavar="S",
        help="board time to wait at each level before averaging (default %(default)s)",
    )
    p.add_argument(
        "--average-s",
        type=_positive_float,
        default=0.5,
        metavar="S",
        help="board time to average over at each level (default %(default)s)",
    )
    p.add_argument(
        "--ramp-s",
        type=_non_negative_float,
        default=0.2,
        metavar="S",
        help="ramp time between levels (default %(default)s)",
    )
    p.add_argument(
        "--positioner",
        action="store_true",
        help="positioner calibration: an external stage moves the mover slowly back and forth over "
        "the whole stroke (the reference sensor measures it) while the DC current is held at "
        "--steps + 1 levels from 0 to --max-current-a for --dwell-s each; fits a surface "
        "x(L, I_dc) valid over the whole stroke and current range (needs --mode current)",
    )
    p.add_argument(
        "--dwell-s",
        type=_positive_float,
        default=10.0,
        metavar="S",
        help="--positioner: time held at each current (s; at least one full stroke of the stage; default 10)",
    )
    p.add_argument(
        "--force-law",
        metavar="FILE",
        help="--positioner: take alpha, k, mass, x0 and R from this calibration file (an earlier "
        "sweep) instead of the board's INFO",
    )
    p.add_argument(
        "--position-model",
        metavar="FILE",
        help="sweep: keep the position model of this calibration file (e.g. a --positioner "
        "surface) and fit only alpha and x0 with it",
    )
    p.add_argument(
        "--self",
        dest="self_cal",
        action="store_true",
        help="self-calibration, no reference sensor: pull the mover onto the closed stop, release it to a "
        "few low currents and fit the free spring-mass flight to the open stop (and its ring-down) to the "
        "inductance at 1 kHz; writes a table x(L, I_dc) over the whole stroke (README, calibration). "
        "--max-current-a sets the pull current",
    )
    p.add_argument(
        "--self-record",
        metavar="FILE",
        help="with --self: also save the measured closed-stop contacts and flights (and INFO's priors) as "
        ".npz, before the fit, so that the fit can be repeated offline",
    )
    p.add_argument("--out", metavar="FILE", help="calibration file to write (default: <board>-calibration.toml)")
    p.add_argument(
        "--store",
        metavar="FILE",
        help="do not calibrate: write the calibration x(L, I) of FILE to the board, which keeps it "
        "and reports it in INFO (PROTOCOL.md 4.8): a --self file as its de-saturated curve (a curve "
        "record), any other table as a table record; local only, never offered on Zenoh",
    )
    p.add_argument(
        "--store-method",
        choices=sorted(store.METHODS),
        default="self_calibration",
        help="with --store: how the table was made, as the board will report it (default self_calibration)",
    )
    p.add_argument(
        "--store-max-resample-error-um",
        type=float,
        default=store.DEFAULT_MAX_RESAMPLE_ERROR_UM,
        metavar="UM",
        help="with --store: a table larger than the board holds (8 currents x 32 inductances) is "
        "resampled, a curve put on at most 128 of its knots; refuse to store when that moves a "
        "position by more than UM micrometres "
        f"(default {store.DEFAULT_MAX_RESAMPLE_ERROR_UM:g})",
    )
    p.add_argument("--plot", metavar="FILE", help="PNG to write (default: the --out file with .png)")
    p.add_argument(
        "--table",
        action="store_true",
        help="write the table x(L, I_dc) instead of the quadratic (chosen automatically when the "
        "quadratic's residual grows with current; both residuals are always reported). Sweeping "
        "past the pull-in current puts the top levels on the end stop: they are not fitted, but "
        "measure the coil's saturation at a fixed position for the table",
    )
    p.add_argument(
        "--coil-temperature-c",
        type=_finite_float,
        metavar="DEGC",
        help="coil temperature at the start, for R_nom (default: INFO's reference temperature)",
    )
    p.add_argument(
        "--online-timeout-s",
        type=_positive_float,
        default=10.0,
        metavar="S",
        help="how long to wait for the board (default %(default)s)",
    )
    p.add_argument(
        "--log-level",
        choices=("debug", "info", "warning", "error"),
        default="warning",
        help="service log level on stderr (default %(default)s)",
    )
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
        raise UsageError(
            f"--reference-connect: expected a Zenoh endpoint like tcp/127.0.0.1:7448 or 'none', got {ref!r}"
        )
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
    if args.self_cal and (args.positioner or args.position_model or args.table or args.mode != "current"):
        raise UsageError(
            "--self is a calibration of its own, in current mode (no --positioner, --position-model, --table)"
        )
    if args.self_record and not args.self_cal:
        raise UsageError("--self-record needs --self")
    if args.self_record and not Path(args.self_record).parent.is_dir():
        raise UsageError(f"--self-record: directory {str(Path(args.self_record).parent)!r} does not exist")
    if args.force_law and not args.positioner:
        raise UsageError("--force-law needs --positioner (a sweep fits the force law itself)")
    files = {}
    for name, val in (("--force-law", args.force_law), ("--position-model", args.position_model)):
        if val:
            pth = Path(val)
            if not pth.is_file():
                raise UsageError(f"{name}: no such file {val!r}")
            files[name] = pth
    return Options(
        board=args.board,
        reference_key=args.reference_key,
        reference_connect=ref,
        mode=args.mode,
        maximum=maximum,
        steps=args.steps,
        settle_s=args.settle_s,
        average_s=args.average_s,
        ramp_s=args.ramp_s,
        out=out,
        plot=plot,
        table=args.table,
        online_timeout_s=args.online_timeout_s,
        coil_temperature_c=args.coil_temperature_c,
        positioner=bool(args.positioner),
        dwell_s=args.dwell_s,
        force_law=files.get("--force-law"),
        position_model=files.get("--position-model"),
        self_cal=bool(args.self_cal),
        self_record=Path(args.self_record) if args.self_record else None,
    )


def _sweep_maximum(opts: Options, cfg: ServiceConfig, info_cal: Calibration | None, constants: BoardConstants) -> float:
    if opts.maximum is not None:
        return opts.maximum
    if info_cal is None:
        raise UsageError(
            "the board's INFO calibration is unusable, so the pull-in current cannot be predicted; "
            f"give --max-{'current-a' if opts.mode == 'current' else 'voltage-v'}"
        )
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
        if args.store:
            return _store(cfg, args)
        opts = options_from_args(args, cfg)
        require("matplotlib", plots.PURPOSE)  # before the run, not after it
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


def _store(cfg: ServiceConfig, args: argparse.Namespace) -> int:
    try:
        with _service_logging(args.log_level):
            store.store_file(
                cfg,
                args.store,
                board=args.board,
                method=args.store_method,
                online_timeout_s=args.online_timeout_s,
                max_resample_error_um=args.store_max_resample_error_um,
            )
    except (CalibrateError, CalibrationError, ServiceError) as err:
        print(f"{PROG}: {err}", file=sys.stderr)
        return 1
    return 0


def run(cfg: ServiceConfig, opts: Options, display: Display) -> int:
    """The whole procedure: sweep, fit, write. Raises on failure (see :func:`main`)."""
    cal_tool = Calibrator(cfg, opts, display)
    with display:
        try:
            display.info(
                f"{PROG} {__version__}: waiting for {opts.board or 'the board'} on "
                f"{', '.join(c.label for c in cfg.can)} ..."
            )
            cal_tool.open()
            cal_tool.find_board()
            board = cal_tool.board
            info = cal_tool.board_info
            try:
                info_cal = Calibration.from_info(info.calibration)
            except CalibrationError as err:
                log.warning("board %s: INFO calibration unusable (%s); no comparison", board, err)
                info_cal = None
            constants = BoardConstants.from_info(info.calibration)
            if opts.positioner:
                return _run_positioner(cal_tool, cfg, opts, display, info_cal, constants)
            if opts.self_cal:
                from .selfcal import run_self

                cal, desc, plot_fn, lines = run_self(cal_tool, cfg, opts, display, info_cal, constants)
                return _write_outputs(opts, display, board, cal, desc, plot_fn, lines)
            maximum = _sweep_maximum(opts, cfg, info_cal, constants)
            plan = sweep_plan(
                opts.mode, maximum, opts.steps, settle_s=opts.settle_s, average_s=opts.average_s, ramp_s=opts.ramp_s
            )
            f_carrier = float(cfg.stream.excitation_frequency_hz)
            duration_s = len(plan.setpoints) * (plan.ramp_s + plan.settle_s + plan.average_s)
            display.info(
                f"board {board} (serial {cal_tool.serial}, node {cal_tool.view().node}) online; "
                f"excitation {cfg.stream.excitation_amplitude_v:g} V at {f_carrier:g} Hz; {opts.mode} "
                f"sweep 0 .. {maximum:.4g} {plan.unit} in {opts.steps} steps up and down "
                f"({len(plan.setpoints)} points, ~{duration_s:.0f} s)"
            )
            cal_tool.prepare()
            display.info(f"reference sensor: {cal_tool.ref.key}")
            points = cal_tool.sweep(plan)
            f_carrier = cal_tool.carrier_hz()
        finally:
            cal_tool.close()
    step = maximum / opts.steps
    min_span = 0.5 * (step if opts.mode == "current" else step / max(constants.r_nominal_ohm, 1e-9))
    now = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    key = cal_tool.ref.key if cal_tool.ref is not None else "-"
    desc = (
        f"{PROG} {__version__}, {now}: board {board}, {opts.mode} sweep 0..{maximum:.4g} {plan.unit} "
        f"in {opts.steps} steps up and down, excitation {cfg.stream.excitation_amplitude_v:g} V "
        f"{f_carrier:g} Hz, reference {key}"
    )
    given = None
    if opts.position_model is not None:
        given = load_calibration(opts.position_model).position
        desc += f", position model from {opts.position_model.name}"
    report = fit_points(
        points,
        constants,
        info=info_cal,
        f_carrier_hz=f_carrier,
        force_table=opts.table,
        coil_temperature_c=opts.coil_temperature_c,
        stop_tol_m=opts.stop_tol_m,
        min_current_span_a=min_span,
        description=desc,
        position_model=given,
        position_model_source=str(opts.position_model) if given is not None else "",
    )
    return _write_outputs(
        opts,
        display,
        board,
        report.calibration,
        desc,
        lambda path, title: plots.plot_fit(report, path, title=title),
        summary_lines(report),
    )


def _write_outputs(
    opts: Options,
    display: Display,
    board: str,
    calibration: Calibration,
    desc: str,
    plot_fn: Callable[[Path, str], None],
    lines: list[str],
) -> int:
    """Write the calibration file and its PNG, print the summary; exit code 0."""
    out = opts.out or Path(f"{board}-calibration.toml")
    plot = opts.plot or out.with_suffix(".png")
    save_calibration(calibration, out)
    plot_fn(plot, desc.split(": ", 1)[-1])
    for line in lines:
        print(line, file=display.stream)
    print(f"wrote {out} and {plot}", file=display.stream, flush=True)
    return 0


def _run_positioner(
    cal_tool: Calibrator,
    cfg: ServiceConfig,
    opts: Options,
    display: Display,
    info_cal: Calibration | None,
    constants: BoardConstants,
) -> int:
    """``--positioner``: hold current levels while the stage moves, fit the surface, write (inside ``run``)."""
    board = cal_tool.board
    force_law = load_calibration(opts.force_law) if opts.force_law is not None else None
    maximum = opts.maximum if opts.maximum is not None else POSITIONER_MAX_FRACTION * cfg.limits.current_a_max
    lowest = first_drive(cfg, "current", constants.r_nominal_ohm)  # Eq. 18: none at I_dc = 0
    levels = [lowest + (maximum - lowest) * k / opts.steps for k in range(opts.steps + 1)]
    f_carrier = float(cfg.stream.excitation_frequency_hz)
    duration_s = len(levels) * (opts.ramp_s + opts.settle_s + opts.dwell_s)
    display.info(
        f"board {board} (serial {cal_tool.serial}, node {cal_tool.view().node}) online; excitation "
        f"{cfg.stream.excitation_amplitude_v:g} V at {f_carrier:g} Hz; positioner calibration at "
        f"{len(levels)} currents 0 .. {maximum * 1e3:.0f} mA, {opts.dwell_s:g} s each (~{duration_s:.0f} s)"
    )
    cal_tool.prepare()
    display.info(f"reference sensor: {cal_tool.ref.key}")
    held = cal_tool.positioner(levels, opts.settle_s, opts.dwell_s, opts.ramp_s)
    f_carrier = cal_tool.carrier_hz()
    now = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    src = str(opts.force_law) if opts.force_law is not None else "board INFO"
    desc = (
        f"{PROG} {__version__}, {now}: board {board}, positioner calibration at {len(levels)} currents "
        f"0..{maximum:.4g} A, {opts.dwell_s:g} s each, excitation {cfg.stream.excitation_amplitude_v:g} V "
        f"{f_carrier:g} Hz, reference {cal_tool.ref.key}, force law from {src}"
    )
    report = fit_positioner(
        held,
        constants,
        f_carrier_hz=f_carrier,
        info=info_cal,
        force_law=force_law,
        force_law_source=src,
        coil_temperature_c=opts.coil_temperature_c,
        description=desc,
    )
    return _write_outputs(
        opts,
        display,
        board,
        report.calibration,
        desc,
        lambda path, title: plots.plot_positioner(report, path, title=title),
        positioner_summary_lines(report),
    )
