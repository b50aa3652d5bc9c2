"""Self-calibration over the stroke (issue 15, "Bench rows"): every error against the simulator's truth.

Simulator, calibration tool and services are separate processes (udp_multicast CAN with hop
limit 0 inside ``tools/in-netns``, loopback Zenoh), as a user runs them:

1. **Calibrate**, one cold simulator per run, on a bus of its own (``CAL_BUS``) with no service on it:
   ``solenoid-calibrate --table`` (the DC sweep, the simulator's truth standing in for the
   reference sensor) and ``solenoid-calibrate --self`` (no reference), both as black boxes by
   subprocess with a timeout. A refusal or a timeout is recorded with its reason, never raised:
   the row goes on with the calibrations it has. ``nominal`` is the board's INFO quadratic.
2. **Verify** on another bus (``VERIFY_BUS``): one ``solenoid-service`` per calibration kind
   (``[[board]] calibration_file``; none for ``nominal`` and ``board_table``), all watching the
   same fresh simulator, so each kind sees *the same* motion. The bench commands DC currents
   through one of them and compares each service's mean position per level with the truth's.

Static positions are never calibration points and never the prescribed-position mechanism:

- ``free``: free equilibria at DC currents between the DC sweep's levels and the ``--self``
  release currents (fractions of INFO's predicted pull-in current, :data:`FREE_FRACTIONS`);
- ``held``: the mover held on the closed stop by currents between ``--self``'s contact levels
  (:data:`HELD_FRACTIONS`);
- ``stop``: the simulator's ``stop`` scenario, a stiff stop under the mover inside the pull-in
  range (where no free equilibrium exists), the mover pulled onto it and then held with a
  current that presses it by 20 mN;
- ``open``: the free mover under a constant push toward the open end (the ``weight`` scenario
  with negative gravity, no added mass), which reaches the gaps beyond the spring's rest point
  that no DC current can hold.

Then, per profile: the hot coil (the same free levels on a simulator started ``--hot-start 40``:
ambient and coil 40 K above the calibration's 20 degC), for both inductance methods; the
random-walk force (the simulator's ``ou`` scenario, sigma 30 mN, tau 0.2 s) per calibration
kind; storing the table on the board (``solenoid-calibrate --store`` with ``--nvram``), a power
cycle (a new simulator process on the same NVRAM file) and a fresh service that plugs and plays
on it (``calibration.source = board_table``), beside a service running the file it came from.
Finally the unit spread: units 1..N of one lot (``--unit-spread SEED --unit K``), each with its
own ``--self`` and the nominal INFO calibration.

Writes ``selfcal.json`` and ``fig_selfcal_*.png``. Run only when named: ``solenoid-bench --rows
selfcal`` or ``bench/bench_selfcal.py`` (options there: ``--units``, ``--profiles``, ``--short``).
"""

from __future__ import annotations

import collections
import os
import shutil
import signal
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from solenoid_protocol import payloads as pl

from . import plots
from .analysis import rms
from .report import Result
from .rig import BIN, BusAddr, Proc, Rig, can_table
from .runs import BOARD, NODE, SERIAL_BASE, Bench, RunData, RunError, Variant

HUB_PORT = 18830
VERIFY_BUS = BusAddr.number(60)
CAL_BUS = BusAddr.number(61)
#: The calibrating simulator's own truth endpoint (the tool's reference sensor; --self ignores it).
REFERENCE_PORT = 18835

PROFILES = ("ds05a", "tau0730")
KINDS = ("nominal", "dcsweep", "self")
KIND_LABEL = {
    "nominal": "nominal INFO",
    "dcsweep": "DC sweep (--table)",
    "self": "--self",
    "board_table": "stored on the board",
}
KIND_COLOR = {"nominal": "tab:gray", "dcsweep": "tab:orange", "self": "tab:blue", "board_table": "tab:green"}
LEVEL_MARKER = {"free": "o", "held": "s", "stop": "^", "open": "D"}

#: Free equilibria, as fractions of INFO's predicted pull-in current: between the DC sweep's 8
#: levels (k * 0.9 / 8) and away from --self's release currents (0.15, 0.22, 0.30).
FREE_FRACTIONS = (0.06, 0.19, 0.26, 0.40, 0.51, 0.62, 0.73, 0.84)
#: Closed-stop holds between --self's contact currents (1.15, 1.3, 1.5, 1.75, 2.0 x pull-in).
HELD_FRACTIONS = (1.4, 1.65)
#: ... where the amplifier cannot drive those (the TAU0730's 40 ohm): between 1.0, 1.15 and 1.3.
HELD_FALLBACK_FRACTIONS = (1.22, 1.08)
#: ``stop`` positions as fractions of the stroke (inside the pull-in range of both profiles).
STOP_FRACTIONS = (0.08, 0.2, 0.32)
STOP_PRESS_N = 0.02
#: ``open`` pushes: the rest gap at 0 A moved this far from INFO's x0 toward the open end.
OPEN_FRACTIONS = (0.45, 0.85)
OPEN_CURRENT_FRACTIONS = (0.0, 0.2)
UNIT_FREE_FRACTIONS = (0.19, 0.40, 0.62, 0.84)
UNIT_HELD_FRACTIONS = (1.4,)
OU_SIGMA_N, OU_TAU_S = 0.030, 0.2
OU_CURRENT_FRACTION = 0.35
HOT_K = 40.0
CURRENT_LIMIT_A = 0.4  # the service's default limits.current_a_max

GOAL_STATIC_M = 20e-6
GOAL_HELD_M = 30e-6
GOAL_STORE_M = 1e-6
GOAL_HOT_M = 10e-6
GOAL_VALID = 0.99

# Estimates whose inductance cannot be trusted (OUT_OF_RANGE is kept: it refers to the
# calibration's box, which the static levels leave on purpose for the DC sweep).
_BAD = int(
    pl.StateFlags.ADC_SATURATED
    | pl.StateFlags.AFTER_GAP
    | pl.StateFlags.STALE
    | pl.StateFlags.IDC_TOO_SMALL
    | pl.StateFlags.BOARD_FAULT
    | pl.StateFlags.WARMUP
)
PARTS = ("static", "hot", "ou", "store", "units")


@dataclass(frozen=True)
class CalVariant(Variant):
    """A service running one calibration kind (``nominal``/``board_table``: no file)."""

    kind: str = "nominal"

    @property
    def name(self) -> str:
        return f"{self.kind}-{self.method}"

    @property
    def prefix(self) -> str:
        return f"bench-selfcal-{self.kind}-{self.method}"

    @property
    def label(self) -> str:
        return f"{KIND_LABEL.get(self.kind, self.kind)} ({self.method})"


@dataclass(frozen=True)
class Options:
    short: bool = False
    profiles: tuple[str, ...] = PROFILES
    units: int = 20
    unit_profile: str = "ds05a"
    unit_seed: int = 7
    self_timeout_s: float = 1200.0
    sweep_timeout_s: float = 400.0
    parts: tuple[str, ...] = PARTS
    settle_s: float = 0.7
    average_s: float = 0.5
    ramp_s: float = 0.25
    ou_s: float = 30.0
    attempts: int = 2  # per calibration: a refused run is run once more (a timeout is not)

    @classmethod
    def for_mode(cls, short: bool, **kw: Any) -> Options:
        base = (
            cls(
                short=True,
                profiles=("ds05a",),
                units=2,
                self_timeout_s=600.0,
                settle_s=0.5,
                average_s=0.3,
                ou_s=6.0,
            )
            if short
            else cls()
        )
        return replace(base, **{k: v for k, v in kw.items() if v is not None})


@dataclass
class CalOutcome:
    """One ``solenoid-calibrate`` run: the file it wrote, or why not."""

    kind: str
    path: Path | None
    rc: int | None
    reason: str
    wall_s: float
    output: str = ""
    earlier: list[str] = field(default_factory=list)  # refusals of earlier attempts

    @property
    def ok(self) -> bool:
        return self.path is not None


@dataclass
class Level:
    """One static hold: DC current (A), how the position is held, and whether it is measured."""

    current_a: float
    how: str  # free | held | stop | open | transit
    note: str = ""

    @property
    def measured(self) -> bool:
        return self.how != "transit"


@dataclass
class Ctx:
    rig: Rig
    opts: Options
    workdir: Path
    out_dir: Path
    log: Callable[[str], None]
    res: Result
    calls: list = field(default_factory=list)


# ----------------------------------------------------------------------------- plan from INFO
def info_pull_in_a(profile: str) -> float | None:
    """INFO's predicted pull-in current (A), as the calibration tool computes it for its plan;
    None where INFO cannot predict it (its quadratic's range ends short of INFO's rest gap x0).

    From the profile's ``[stored_calibration]``, which is what every unit of it reports in INFO
    (the manufacturer's nominal numbers).
    """
    from solenoid_service.estimate.models import Calibration
    from solenoid_service.tools.calibrate.analysis import predicted_pull_in
    from solenoid_sim.profile import load_profile

    cal = Calibration.from_info(load_profile(profile).stored_calibration)  # type: ignore[arg-type]
    try:
        return float(predicted_pull_in(cal)[0])
    except ValueError:
        return None


def plant_pull_in_a(profile: str) -> float:
    """The nominal plant's pull-in current (A): the largest DC current with a free equilibrium,
    ``max_x sqrt(k (x0 - x) / ((alpha/2) |dL/dx|))`` from the profile's closed forms (no
    saturation, no friction). The bench's own guide for its levels where INFO cannot predict it."""
    from solenoid_sim.profile import load_profile

    prof = load_profile(profile)
    me = prof.mechanics
    xs = np.linspace(me.stroke_min_m + 1e-6, me.x0_m - 1e-6, 4000)
    slope = np.abs(np.array([float(prof.dinductance_dx_h_per_m(x)) for x in xs]))
    return float(np.max(np.sqrt(me.spring_k_n_per_m * (me.x0_m - xs) / (0.5 * me.alpha * slope))))


def pull_in_a(profile: str) -> float:
    """The current the plan's fractions refer to: INFO's prediction (the tool's own base), else
    the nominal plant's (and the tool is then given ``--max-current-a`` from it)."""
    i = info_pull_in_a(profile)
    return i if i is not None else plant_pull_in_a(profile)


def _stored(profile: str):
    from solenoid_sim.profile import load_profile

    return load_profile(profile).stored_calibration


def current_cap_a(profile: str) -> float:
    """Highest DC current a hold may ask for: below the service's limit and well inside what the
    12 V amplifier can drive through the coil (INFO's R) with the 3 V excitation on top."""
    st = _stored(profile)
    # rails 12 V less 0.3 V headroom, less the 3 V excitation peak, 5 % margin (cold coil)
    return min(0.85 * CURRENT_LIMIT_A, 0.95 * (11.7 - 3.0) / float(st.r_nominal_ohm))


def free_levels(profile: str, fractions=FREE_FRACTIONS, held=HELD_FRACTIONS) -> list[Level]:
    """Free levels ascending, then the closed-stop holds, highest first (it pulls the mover in).

    A hold the amplifier cannot drive (``current_cap_a``) is replaced by the next of
    :data:`HELD_FALLBACK_FRACTIONS`, also between --self's contact currents."""
    ipi = pull_in_a(profile)
    cap = current_cap_a(profile)
    out = [Level(f * ipi, "free", f"{f:.2f} x pull-in") for f in fractions]
    if held:
        usable = [f for f in (*held, *HELD_FALLBACK_FRACTIONS) if f * ipi <= cap][: len(held)]
        out += [Level(f * ipi, "held", f"{f:.2f} x pull-in (closed stop)") for f in sorted(usable, reverse=True)]
    return out


def stop_runs(profile: str, fractions=STOP_FRACTIONS) -> list[tuple[dict, list[Level]]]:
    """``stop`` runs: (scenario overrides, levels: a pull onto the stop, then the measured hold)."""
    from solenoid_sim.profile import load_profile
    from solenoid_sim.scenarios import stop_hold_current_a

    prof = load_profile(profile)  # the simulator's nominal plant: only to choose a pressing current
    st = prof.stored_calibration
    cap = current_cap_a(profile)
    pull = min(1.6 * pull_in_a(profile), cap)
    runs = []
    for f in fractions:
        x = f * (float(st.stroke_max_m) - float(st.stroke_min_m)) + float(st.stroke_min_m)
        hold = min(stop_hold_current_a(prof, x, "below", STOP_PRESS_N), cap)
        runs.append(
            (
                {"x_stop_m": x, "side": "below"},
                [Level(pull, "transit"), Level(hold, "stop", f"stop at {x * 1e3:.2f} mm")],
            )
        )
    return runs


def open_runs(profile: str) -> list[tuple[dict, list[Level]]]:
    """``open`` runs: a constant push toward the open end (weight scenario, g < 0, no added mass)."""
    st = _stored(profile)
    ipi = pull_in_a(profile)
    runs = []
    for f in OPEN_FRACTIONS:
        target = float(st.x0_m) + f * (float(st.stroke_max_m) - float(st.x0_m))
        push_n = float(st.spring_k_n_per_m) * (target - float(st.x0_m))
        sets = {
            "mass_kg": push_n / 9.80665,
            "g_m_s2": -9.80665,
            "start_s": 0.0,
            "on_s": 1.0e6,
            "off_s": 1.0,
            "ramp_s": 0.0,
            "inertial": "false",
        }
        lv = [Level(c * ipi, "open", f"push {push_n * 1e3:.0f} mN, {c:.2f} x pull-in") for c in OPEN_CURRENT_FRACTIONS]
        runs.append((sets, lv))
    return runs


# ----------------------------------------------------------------------------- calibrating
def _calibrate_config(ctx: Ctx, name: str, method: str = "impedance") -> Path:
    cfg = ctx.workdir / f"calibrate-{name}.toml"
    cfg.write_text(
        "\n".join(
            [
                "[service]",
                f'name = "bench-selfcal-calibrate-{name}"',
                'log_level = "warning"',
                *can_table(CAL_BUS),
                "[zenoh]",
                "listen = []",
                "connect = []",
                "multicast_scouting = false",
                "[estimation]",
                f'inductance_method = "{method}"',
                # A loaded 2-core box may stall the simulator or the tool for a second: that must
                # not end a calibration (the tool's own test does the same).
                "stale_after_s = 3.0",
                "[keepalive]",
                "board_watchdog_ms = 5000",
            ]
        )
        + "\n"
    )
    return cfg


def _first_error(text: str) -> str:
    for ln in text.splitlines():
        if ln.startswith("solenoid-calibrate:"):
            return ln[len("solenoid-calibrate:") :].strip()
    tail = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return tail[-1] if tail else "no output"


def run_tool(
    ctx: Ctx,
    kind: str,
    name: str,
    sim_args: Sequence[str],
    tool_args: Sequence[str],
    timeout_s: float,
    reference: bool = False,
) -> tuple[int | None, str, float, str]:
    """``solenoid-calibrate`` against a fresh simulator on ``CAL_BUS``: (rc or None on timeout,
    output, wall s, reason). The tool runs in a session of its own, so a timeout stops it and
    anything it started (its background kernel compile) by its process group."""
    cfg = _calibrate_config(ctx, name)
    cmd = [
        str(BIN / "solenoid-calibrate"),
        "--config",
        str(cfg),
        "--board",
        BOARD,
        "--reference-connect",
        f"tcp/127.0.0.1:{REFERENCE_PORT}",
        "--online-timeout-s",
        "90",
        *tool_args,
    ]
    # Not connected to the hub: the hub would hold every truth block of a long --self run. Its
    # truth is published only where a reference is read (the DC sweep); --self and --store run
    # with none at all, so nothing could stand in for a reference sensor by accident.
    sim_cmd = [
        str(BIN / "solenoid-sim"),
        "-i",
        "udp_multicast",
        "-c",
        CAL_BUS.group,
        "--bus-option",
        "hop_limit=0",
        "--bus-option",
        f"port={CAL_BUS.port}",
        "--nodes",
        str(NODE),
        "--serial-base",
        str(SERIAL_BASE),
        "--watchdog-ms",
        "0",
        "--log-level",
        "WARNING",
        *(["--zenoh-listen", f"tcp/127.0.0.1:{REFERENCE_PORT}"] if reference else ["--no-truth"]),
        *sim_args,
    ]
    sim = Proc(sim_cmd, ctx.workdir / f"sim-{name}.log", name=f"sim-{name}")
    ctx.rig.procs.append(sim)
    log_path = ctx.workdir / f"{name}.out"
    t0 = time.monotonic()
    rc: int | None
    try:
        with open(log_path, "w") as fh:
            p = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, start_new_session=True)
            try:
                rc = p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                rc = None
                for sig, wait_s in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 5.0)):
                    try:
                        os.killpg(p.pid, sig)  # our child's own process group (start_new_session)
                    except ProcessLookupError:
                        break
                    try:
                        p.wait(wait_s)
                        break
                    except subprocess.TimeoutExpired:
                        continue
    finally:
        ctx.rig.stop(sim)
    wall = time.monotonic() - t0
    text = log_path.read_text()
    if rc is None:
        reason = f"timed out after {timeout_s:.0f} s (stopped)"
    elif rc != 0:
        reason = _first_error(text)
    else:
        reason = ""
    ctx.calls.append({"kind": kind, "name": name, "rc": rc, "wall_s": wall, "reason": reason, "args": list(tool_args)})
    return rc, text, wall, reason


def calibrate(ctx: Ctx, kind: str, tag: str, sim_args: Sequence[str]) -> CalOutcome:
    """A ``dcsweep`` or ``self`` calibration file for the board ``sim_args`` describes."""
    out = ctx.workdir / f"{tag}-{kind}.toml"
    png = ctx.workdir / f"{tag}-{kind}.png"
    profile = sim_args[sim_args.index("--profile") + 1] if "--profile" in sim_args else "ds05a"
    # Where INFO cannot predict the pull-in current the tool refuses without --max-current-a:
    # give it the same base the bench's levels use (the sweep's top at 90 %, --self's pull at 2x).
    no_info = info_pull_in_a(profile) is None
    ipi = pull_in_a(profile)
    if kind == "dcsweep":
        args = ["--table", "--out", str(out), "--plot", str(png)]
        if ctx.opts.short:
            args += ["--steps", "4", "--settle-s", "0.6", "--average-s", "0.4"]
        if no_info:
            args += ["--max-current-a", f"{0.9 * ipi:.5g}"]
        timeout = ctx.opts.sweep_timeout_s
    else:
        args = ["--self", "--out", str(out), "--plot", str(png)]
        if no_info:
            args += ["--max-current-a", f"{min(2.0 * ipi, 0.9 * CURRENT_LIMIT_A):.5g}"]
        timeout = ctx.opts.self_timeout_s
    ctx.log(f"selfcal {tag}: solenoid-calibrate {'--self' if kind == 'self' else '--table (DC sweep)'}")
    earlier: list[str] = []
    total = 0.0
    for attempt in range(ctx.opts.attempts):
        rc, text, wall, reason = run_tool(
            ctx, kind, f"{tag}-{kind}-{attempt}", sim_args, args, timeout, reference=kind == "dcsweep"
        )
        total += wall
        ok = rc == 0 and out.exists()
        if rc == 0 and not out.exists():
            reason = "exit 0 but no file written"
        ctx.log(f"  {kind}: {'written' if ok else 'refused: ' + reason} ({wall:.0f} s)")
        if ok or rc is None:  # a timeout is not retried: it would only take as long again
            break
        # A user whose run is refused runs it once more: on a loaded box a gap in the estimates
        # ("a hole") refuses a run that the next one passes. Every refusal is kept.
        earlier.append(reason)
    if ok:
        reason = ""
    if earlier:
        reason = reason or earlier[-1]
    return CalOutcome(kind, out if ok else None, rc, reason, total, text, earlier)


# ----------------------------------------------------------------------------- verifying
def _free(o: Options) -> tuple[float, ...]:
    return UNIT_FREE_FRACTIONS if o.short else FREE_FRACTIONS


def _sim_args(profile: str, extra: Sequence[str] = ()) -> list[str]:
    return ["--profile", profile, *extra]


def levels_run(
    bench: Bench,
    ctx: Ctx,
    label: str,
    levels: Sequence[Level],
    sim_args: Sequence[str],
    scenario: str | None = None,
    sets: dict | None = None,
    on_online=None,
) -> list[dict]:
    """One simulator run through ``levels`` (each ramped over ``ramp_s`` in 5 steps: a step would
    ring the lightly damped mover and can pull it in), averaged over the last ``average_s`` of
    each measured level; one row per measured level with every variant's error."""
    o = ctx.opts
    sched: list[tuple[float, float]] = []
    segs: list[tuple[float, float, Level]] = []
    t, prev = 0.0, 0.0
    for lv in levels:
        for j in range(1, 6):
            sched.append((t + j * o.ramp_s / 5, prev + (lv.current_a - prev) * j / 5))
        t += o.ramp_s
        if lv.measured:
            segs.append((t + o.settle_s, t + o.settle_s + o.average_s, lv))
            t += o.settle_s + o.average_s
        else:
            t += o.settle_s
        prev = lv.current_a
    data = bench.run(
        label,
        attempts=2,
        scenario=scenario,
        sets=sets,
        current_a=0.0,
        settle_s=0.0,
        dwell_s=t,
        schedule=sched,
        sim_args=list(sim_args),
        on_online=on_online,
    )
    return [_level_row(data, bench, lo_s, hi_s, lv) for lo_s, hi_s, lv in segs]


def _level_row(data: RunData, bench: Bench, lo_s: float, hi_s: float, lv: Level) -> dict:
    lo, hi = data.segment(lo_s, hi_s)
    tr = data.truth_range(lo, hi)
    row: dict[str, Any] = {
        "how": lv.how,
        "note": lv.note,
        "current_a": lv.current_a,
        "i_true_a": float(np.mean(tr["current_a"])) if tr["current_a"].size else None,
        "x_true_m": float(np.mean(tr["position_m"])) if tr["position_m"].size else None,
        "x_true_span_m": float(np.ptp(tr["position_m"])) if tr["position_m"].size else None,
        "err_m": {},
        "n": {},
        "valid_fraction": {},
        "out_of_range_fraction": {},
    }
    for v in bench.variants:
        st = data.est_range(v.name, lo, hi, valid_only=False)
        ok = np.isfinite(st["position_m"]) & ((st["flags"] & _BAD) == 0)
        n = int(ok.sum())
        row["n"][v.name] = n
        row["valid_fraction"][v.name] = float(np.mean((st["flags"] & pl.StateFlags.VALID) != 0)) if st.size else None
        row["out_of_range_fraction"][v.name] = (
            float(np.mean((st["flags"] & pl.StateFlags.OUT_OF_RANGE) != 0)) if st.size else None
        )
        if n < 20:
            row["err_m"][v.name] = None
            continue
        # the truth at the estimates' own windows, so both means describe the same instants
        x_true = data.truth_cycle_mean_at_index(st["sample_index"][ok], "position_m")
        row["err_m"][v.name] = float(np.mean(st["position_m"][ok]) - np.mean(x_true))
    return row


def static_limits(rows: Sequence[dict], variant: str) -> str:
    """Where a static RMS comes from: the RMS of each kind of level, with its range of true positions."""
    parts = []
    for how, text in (("free", "free equilibria"), ("stop", "on the stops"), ("open", "pushed open")):
        sel = [r for r in rows if r["how"] == how and r["err_m"].get(variant) is not None]
        if sel:
            e = np.array([r["err_m"][variant] for r in sel])
            x = np.array([r["x_true_m"] for r in sel]) * 1e3
            parts.append(f"{text} ({x.min():.2f}-{x.max():.2f} mm) {rms(e) * 1e6:.1f} um RMS")
    return "by level: " + ", ".join(parts)


def errors_of(rows: Sequence[dict], variant: str, hows: Sequence[str]) -> np.ndarray:
    return np.array(
        [r["err_m"][variant] for r in rows if r["how"] in hows and r["err_m"].get(variant) is not None], dtype=float
    )


def _rms_or_none(a: np.ndarray) -> float | None:
    return rms(a) if a.size else None


def kind_of(v: Variant) -> str:
    return v.kind if isinstance(v, CalVariant) else "nominal"


def start(bench: Bench, files: dict[str, Path]) -> None:
    bench.start_services({v.name: files[kind_of(v)] for v in bench.variants if kind_of(v) in files})


# ----------------------------------------------------------------------------- one profile
def profile_part(ctx: Ctx, profile: str) -> dict:
    o, res, log = ctx.opts, ctx.res, ctx.log
    out: dict[str, Any] = {"profile": profile, "pull_in_a": pull_in_a(profile)}
    sim = _sim_args(profile)
    cals = {k: calibrate(ctx, k, profile, sim) for k in ("dcsweep", "self")}
    out["calibrations"] = {
        k: {"ok": c.ok, "rc": c.rc, "reason": c.reason, "wall_s": c.wall_s, "earlier_refusals": c.earlier}
        for k, c in cals.items()
    }
    files = {k: c.path for k, c in cals.items() if c.path is not None}
    for k, c in cals.items():
        png = ctx.workdir / f"{profile}-{k}.png"
        if c.ok and png.exists() and k == "self":
            dst = ctx.out_dir / f"fig_selfcal_fit_{profile}.png"
            shutil.copyfile(png, dst)
            res.pngs.append(dst.name)
        if c.ok:
            res.settings.setdefault("calibration_files", {})[f"{profile}-{k}"] = (
                f"{profile}-{k}.toml (workdir; not committed)"
            )
    kinds = ["nominal", *[k for k in ("dcsweep", "self") if k in files]]
    # Static levels with the direct estimator: it publishes the measured position itself. The
    # Kalman filter is not fed out-of-range measurements, so outside a calibration's box it would
    # report its prediction, not what that calibration makes of the inductance.
    imp = [CalVariant("impedance", "direct", k) for k in kinds]
    bench = Bench(ctx.rig, VERIFY_BUS, variants=imp, log=log)
    rows: list[dict] = []
    try:
        start(bench, files)
        if "static" in o.parts or "hot" in o.parts:
            log(f"selfcal {profile}: static levels, free equilibria and the closed stop")
            rows += levels_run(bench, ctx, f"{profile}-free", free_levels(profile, _free(o)), sim)
        if "static" in o.parts:
            stops = stop_runs(profile)[: (1 if o.short else None)]
            for j, (sets, lv) in enumerate(stops):
                log(f"selfcal {profile}: stop at {sets['x_stop_m'] * 1e3:.2f} mm")
                rows += levels_run(bench, ctx, f"{profile}-stop{j}", lv, sim, "stop", sets)
            opens = open_runs(profile)[: (1 if o.short else None)]
            for j, (sets, lv) in enumerate(opens):
                log(f"selfcal {profile}: constant push toward the open end ({lv[0].note})")
                rows += levels_run(bench, ctx, f"{profile}-open{j}", lv, sim, "weight", sets)
        out["static_rows"] = rows
        if "hot" in o.parts:
            log(f"selfcal {profile}: hot coil (+{HOT_K:.0f} K), impedance")
            hot = levels_run(
                bench,
                ctx,
                f"{profile}-hot",
                free_levels(profile, _free(o), held=()),
                _sim_args(profile, ["--hot-start", f"{HOT_K:g}"]),
            )
            out["hot"] = {"impedance": {"cold": [r for r in rows if r["how"] == "free"], "hot": hot}}
    finally:
        bench.stop_services()
    if "ou" in o.parts:
        # the force needs the observer: the service's default Kalman estimator
        bench = Bench(ctx.rig, VERIFY_BUS, variants=[CalVariant("impedance", "kalman", k) for k in kinds], log=log)
        try:
            start(bench, files)
            out["ou"] = ou_run(bench, ctx, profile)
        finally:
            bench.stop_services()
    if "hot" in o.parts:
        eq = [CalVariant("eq18", "direct", k) for k in kinds]
        bench = Bench(ctx.rig, VERIFY_BUS, variants=eq, log=log)
        try:
            start(bench, files)
            log(f"selfcal {profile}: cold and hot coil, Eq. 18 (the impedance-method files)")
            lv = free_levels(profile, _free(o), held=())
            cold = levels_run(bench, ctx, f"{profile}-eq18-cold", lv, sim)
            hot = levels_run(bench, ctx, f"{profile}-eq18-hot", lv, _sim_args(profile, ["--hot-start", f"{HOT_K:g}"]))
            out["hot"]["eq18"] = {"cold": cold, "hot": hot}
        finally:
            bench.stop_services()
    if "store" in o.parts:
        out["store"] = store_part(ctx, profile, cals, rows)
    report_profile(ctx, out, kinds)
    return out


def ou_run(bench: Bench, ctx: Ctx, profile: str) -> dict:
    """The random-walk force: per calibration kind, position and force RMS against the truth, VALID share."""
    o = ctx.opts
    i_a = OU_CURRENT_FRACTION * pull_in_a(profile)
    ctx.log(f"selfcal {profile}: random-walk force (OU {OU_SIGMA_N * 1e3:.0f} mN, {OU_TAU_S:g} s), {o.ou_s:.0f} s")
    sets = {"sigma_n": OU_SIGMA_N, "tau_s": OU_TAU_S, "seed": 3, "start_s": 0.0}
    data = bench.run(
        f"{profile}-ou",
        attempts=2,
        scenario="ou",
        sets=sets,
        current_a=i_a,
        settle_s=1.5,
        dwell_s=o.ou_s,
        sim_args=_sim_args(profile),
        check_drive=False,
    )
    tw = data.truth_window()
    out: dict[str, Any] = {
        "current_a": i_a,
        "x_true_range_m": [float(np.min(tw["position_m"])), float(np.max(tw["position_m"]))],
        "x_true_closed_fraction": float(np.mean(tw["position_m"] < 5e-6)),
        "f_true_std_n": float(np.std(tw["force_ext_n"])),
        "variants": {},
    }
    for v in bench.variants:
        st = data.est_window(v.name, valid_only=False)
        valid = (st["flags"] & pl.StateFlags.VALID) != 0
        usable = np.isfinite(st["position_m"]) & ((st["flags"] & _BAD) == 0)
        x_t = data.truth_cycle_mean_at_index(st["sample_index"], "position_m")
        f_t = data.truth_cycle_mean_at_index(st["sample_index"], "force_ext_n")
        ex = st["position_m"] - x_t
        ef = st["force_ext_n"] - f_t
        fin_f = valid & np.isfinite(ef)
        out["variants"][v.name] = {
            "kind": kind_of(v),
            "n": int(st.size),
            "valid_fraction": float(np.mean(valid)) if st.size else None,
            "out_of_range_fraction": float(np.mean((st["flags"] & pl.StateFlags.OUT_OF_RANGE) != 0))
            if st.size
            else None,
            "position_rms_valid_m": _rms_or_none(ex[valid]),
            "position_rms_all_m": _rms_or_none(ex[usable]),
            "force_rms_valid_n": _rms_or_none(ef[fin_f]),
        }
        # a 3 s excerpt for the figure (every 5th record)
        sel = slice(0, min(st.size, 3000), 5)
        out["variants"][v.name]["series"] = {
            "t_s": ((st["t_ns"][sel] - data.window_ns[0]) / 1e9).tolist(),
            "x_m": st["position_m"][sel].tolist(),
            "f_n": st["force_ext_n"][sel].tolist(),
            "x_true_m": x_t[sel].tolist(),
            "f_true_n": f_t[sel].tolist(),
        }
    return out


def board_sized(src: Path, dst: Path) -> dict:
    """The table of ``src`` resampled onto what a board stores (PROTOCOL.md 4.8), by the product's
    own ``solenoid-calibrate --store`` resampling (tools/calibrate/store.py). Writes ``dst``;
    returns the shapes, the inductance range kept and the resampling's position error."""
    from solenoid_service.estimate.calfile import load_calibration, save_calibration
    from solenoid_service.estimate.models import TableCalibration
    from solenoid_service.tools.calibrate.store import board_calibration

    small, sized = board_calibration(load_calibration(src))
    save_calibration(small, dst)
    assert isinstance(small.position, TableCalibration)  # board_calibration returns tables only
    lg = small.position.inductance_h
    return {
        "record": "curve" if small.desaturated is not None else "table",
        "from_shape": list(sized.from_shape),
        "to_shape": list(sized.to_shape),
        "inductance_range_h": [float(lg[0]), float(lg[-1])],
        "max_error_m": sized.max_error_m,
        "rms_error_m": sized.rms_error_m,
    }


def store_part(ctx: Ctx, profile: str, cals: dict[str, CalOutcome], cold_rows: list[dict]) -> dict:
    """Store a table on the board, power-cycle it (a new simulator process on the same NVRAM file)
    and verify a fresh service plugging and playing on it beside one running the file."""
    src_kind = "self" if cals["self"].ok else ("dcsweep" if cals["dcsweep"].ok else None)
    if src_kind is None:
        return {"skipped": "no table to store: " + "; ".join(f"{k}: {c.reason}" for k, c in cals.items())}
    full = cals[src_kind].path
    assert full is not None
    # `--store` writes a --self file as a curve record (its de-saturated curve on up to 128 knots)
    # and resamples any other table onto the 8 x 32 a table record holds, refusing beyond
    # --store-max-resample-error-um. The bench stores the file as the tool wrote it (the user's
    # path), records what the tool's resampling does to it ("resampled", the same function), and
    # compares with that file (what the row above ran on): so the figure includes what storing costs.
    src = ctx.workdir / f"{profile}-{src_kind}-board.toml"
    try:
        resampled = board_sized(full, src)
    except Exception as err:  # a table that cannot be resampled: say so, do not stop the row
        return {"source_kind": src_kind, "rc": None, "reason": f"cannot resample {full.name}: {err}"}
    nvram = ctx.workdir / f"{profile}-nvram.json"
    nvram.unlink(missing_ok=True)
    method = "self_calibration" if src_kind == "self" else "dc_sweep"
    ctx.log(f"selfcal {profile}: solenoid-calibrate --store ({src_kind} table), then a power cycle")
    rc, text, wall, reason = run_tool(
        ctx,
        "store",
        f"{profile}-store",
        _sim_args(profile, ["--nvram", str(nvram)]),
        ["--store", str(full), "--store-method", method],
        120.0,
    )
    out: dict[str, Any] = {"source_kind": src_kind, "rc": rc, "reason": reason, "wall_s": wall, "resampled": resampled}
    if rc != 0:
        ctx.log(f"  store refused: {reason}")
        return out
    variants = [CalVariant("impedance", "direct", "board_table"), CalVariant("impedance", "direct", src_kind)]
    bench = Bench(ctx.rig, VERIFY_BUS, variants=variants, log=ctx.log)
    seen: dict[str, Any] = {}

    def check_source(b: Bench) -> None:
        info = b.rig.hub.info(variants[0].prefix, BOARD)
        cal = info.calibration if info is not None else None
        seen["source"] = (cal or {}).get("source")
        seen["fallback_reason"] = (cal or {}).get("fallback_reason")
        seen["board_table"] = (cal or {}).get("board_table")

    try:
        start(bench, {src_kind: full})
        rows = levels_run(
            bench,
            ctx,
            f"{profile}-stored",
            free_levels(profile, _free(ctx.opts)),
            _sim_args(profile, ["--nvram", str(nvram)]),
            on_online=check_source,
        )
    finally:
        bench.stop_services()
    out.update(seen)
    out["rows"] = rows
    bt, fl = variants[0].name, variants[1].name
    diffs = np.array(
        [
            r["err_m"][bt] - r["err_m"][fl]
            for r in rows
            if r["err_m"].get(bt) is not None and r["err_m"].get(fl) is not None
        ]
    )
    out["same_run_diff_rms_m"] = _rms_or_none(diffs)
    out["same_run_diff_max_m"] = float(np.max(np.abs(diffs))) if diffs.size else None
    e_bt = errors_of(rows, bt, ("free", "held"))
    e_cold = errors_of(cold_rows, f"{src_kind}-impedance", ("free", "held"))
    out["board_table_rms_m"] = _rms_or_none(e_bt)
    out["file_rms_m"] = _rms_or_none(errors_of(rows, fl, ("free", "held")))
    out["row_above_rms_m"] = _rms_or_none(e_cold)
    return out


# ----------------------------------------------------------------------------- units
def units_part(ctx: Ctx) -> dict:
    o = ctx.opts
    p = o.unit_profile
    out: dict[str, Any] = {"profile": p, "seed": o.unit_seed, "units": []}
    for k in range(1, o.units + 1):
        # --unit K names unit K, serial = serial base + K: keep the board's name sn100001 for the bench
        sim = _sim_args(
            p, ["--unit-spread", str(o.unit_seed), "--unit", str(k), "--serial-base", str(SERIAL_BASE + NODE - k)]
        )
        tag = f"unit{k:02d}"
        ctx.log(f"selfcal units: unit {k}/{o.units} of lot {o.unit_seed} ({p})")
        cal = calibrate(ctx, "self", tag, sim)
        files = {"self": cal.path} if cal.path is not None else {}
        variants = [CalVariant("impedance", "direct", kd) for kd in ("nominal", *files)]
        bench = Bench(ctx.rig, VERIFY_BUS, variants=variants, log=ctx.log)
        rec: dict[str, Any] = {
            "unit": k,
            "self_ok": cal.ok,
            "reason": cal.reason,
            "self_wall_s": cal.wall_s,
            "earlier_refusals": cal.earlier,
        }
        try:
            start(bench, files)
            rows = levels_run(bench, ctx, tag, free_levels(p, UNIT_FREE_FRACTIONS, UNIT_HELD_FRACTIONS), sim)
        except RunError as err:
            rec["verify_error"] = str(err).splitlines()[0]
            rows = []
        finally:
            bench.stop_services()
        rec["rows"] = rows
        for kd in ("nominal", "self"):
            e = errors_of(rows, f"{kd}-impedance", ("free", "held"))
            rec[f"{kd}_rms_m"] = _rms_or_none(e)
        ctx.log(
            f"  unit {k}: nominal {_um(rec['nominal_rms_m'])}, --self "
            + (_um(rec["self_rms_m"]) if cal.ok else f"refused ({cal.reason})")
        )
        out["units"].append(rec)
    return out


def _um(v: float | None) -> str:
    return "-" if v is None else f"{v * 1e6:.1f} um"


# ----------------------------------------------------------------------------- report
def report_profile(ctx: Ctx, d: dict, kinds: Sequence[str]) -> None:
    res, p = ctx.res, d["profile"]
    rows = d.get("static_rows", [])
    for k in ("dcsweep", "self"):
        c = d["calibrations"][k]
        res.add(
            "calibration_wall",
            c["wall_s"],
            "s",
            f"solenoid-calibrate {k} wall time" + ("" if c["ok"] else f" (refused: {c['reason']})"),
            profile=p,
            kind=k,
        )
    for kd in kinds:
        v = f"{kd}-impedance"
        stroke = errors_of(rows, v, ("free", "stop", "open"))
        held = errors_of(rows, v, ("held",))
        n_none = sum(1 for r in rows if r["err_m"].get(v) is None)
        res.add(
            "static_rms_stroke",
            _rms_or_none(stroke),
            "m",
            "RMS position error over the stroke (free equilibria, stop, open-end push), no calibration point",
            profile=p,
            kind=kd,
            levels=int(stroke.size),
            levels_without_position=n_none,
        )
        res.add(
            "static_rms_held",
            _rms_or_none(held),
            "m",
            "RMS error on the closed stop, unused currents",
            profile=p,
            kind=kd,
        )
    self_ok = d["calibrations"]["self"]["ok"]
    reason = "" if self_ok else f"--self refused: {d['calibrations']['self']['reason']}"
    if "static" in ctx.opts.parts:
        e = _rms_or_none(errors_of(rows, "self-impedance", ("free", "stop", "open"))) if self_ok else None
        res.goal(
            f"selfcal: static RMS over the stroke after --self, {p}",
            e,
            "m",
            "<= 20 um",
            None if e is None and self_ok else (e is not None and e <= GOAL_STATIC_M),
            limit=GOAL_STATIC_M,
            limited_by=reason or (static_limits(rows, "self-impedance") if e is not None and e > GOAL_STATIC_M else ""),
            profile=p,
        )
        e = _rms_or_none(errors_of(rows, "self-impedance", ("held",))) if self_ok else None
        res.goal(
            f"selfcal: held at currents the calibration never used, {p}",
            e,
            "m",
            "<= 30 um",
            None if e is None and self_ok else (e is not None and e <= GOAL_HELD_M),
            limit=GOAL_HELD_M,
            limited_by=reason,
            profile=p,
        )
    hot = d.get("hot")
    if hot:
        for method, hc in hot.items():
            for kd in kinds:
                v = f"{kd}-{method}"
                cold = {round(r["current_a"], 6): r["err_m"].get(v) for r in hc["cold"]}
                sh = np.array(
                    [
                        r["err_m"][v] - cold[round(r["current_a"], 6)]
                        for r in hc["hot"]
                        if r["err_m"].get(v) is not None and cold.get(round(r["current_a"], 6)) is not None
                    ]
                )
                hc.setdefault("shift_m", {})[v] = sh.tolist()
                res.add(
                    "hot_shift_rms",
                    _rms_or_none(sh),
                    "m",
                    f"position error hot (+{HOT_K:.0f} K) minus cold, RMS over the free levels",
                    profile=p,
                    kind=kd,
                    method=method,
                )
                res.add(
                    "hot_shift_max",
                    float(np.max(np.abs(sh))) if sh.size else None,
                    "m",
                    "largest |hot - cold| over the free levels",
                    profile=p,
                    kind=kd,
                    method=method,
                )
                if kd == "self":
                    e = _rms_or_none(sh)
                    res.goal(
                        f"selfcal: hot-coil position shift (+40 K), --self, {method}, {p}",
                        e,
                        "m",
                        "<= 10 um",
                        None if e is None else e <= GOAL_HOT_M,
                        limit=GOAL_HOT_M,
                        profile=p,
                        method=method,
                    )
            if not self_ok:
                res.goal(
                    f"selfcal: hot-coil position shift (+40 K), --self, {method}, {p}",
                    None,
                    "m",
                    "<= 10 um",
                    False,
                    limit=GOAL_HOT_M,
                    limited_by=reason,
                    profile=p,
                    method=method,
                )
    ou = d.get("ou")
    if ou:
        for r in ou["variants"].values():
            tags = {"profile": p, "kind": r["kind"]}
            res.add("ou_valid_fraction", r["valid_fraction"], "1", "share of records flagged VALID", **tags)
            res.add("ou_out_of_range_fraction", r["out_of_range_fraction"], "1", "share flagged OUT_OF_RANGE", **tags)
            res.add("ou_position_rms", r["position_rms_valid_m"], "m", "position error RMS, VALID records", **tags)
            res.add(
                "ou_position_rms_all", r["position_rms_all_m"], "m", "position error RMS, all usable records", **tags
            )
            res.add("ou_force_rms", r["force_rms_valid_n"], "N", "F_ext error RMS, VALID records", **tags)
        r = ou["variants"].get("self-impedance")
        vf = r["valid_fraction"] if r else None
        res.goal(
            f"selfcal: VALID share under a random-walk force, --self, {p}",
            vf,
            "1",
            ">= 99 %",
            (vf is not None and vf >= GOAL_VALID) if self_ok else False,
            limit=GOAL_VALID,
            limited_by=reason,
            profile=p,
        )
    st = d.get("store")
    if st:
        if "skipped" in st or st.get("rc") != 0:
            why = st.get("skipped") or f"--store refused: {st.get('reason')}"
            res.goal(
                f"selfcal: stored on the board, power cycle, plug and play, {p}",
                None,
                "m",
                "within 1 um",
                False,
                limited_by=why,
                profile=p,
            )
        else:
            # "Equal to the row above": the stored calibration's static RMS (a fresh service, the
            # board after a power cycle) against the static part's with the file (the row above,
            # an earlier run of the same levels), and, on one motion, the stored record against
            # the file itself (a service of its own beside it), per level: both within 1 um. (The
            # run-to-run part is small: the same levels with the same file agree within ~0.4 um
            # across the two runs of selfcal.json at 9afb932; earlier runs that stored an 8 x 32
            # table differed by up to 8 um per level, which was the table's resampling.)
            a, f_rms, b = st.get("board_table_rms_m"), st.get("file_rms_m"), st.get("row_above_rms_m")
            diff_same = abs(a - f_rms) if a is not None and f_rms is not None else None
            diff_above = abs(a - b) if a is not None and b is not None else None
            same = st.get("same_run_diff_max_m")
            res.add("store_board_table_rms", a, "m", "static RMS with the stored table (plug and play)", profile=p)
            res.add("store_file_rms", f_rms, "m", "the same levels with the file, same motion", profile=p)
            res.add("store_row_above_rms", b, "m", "the same levels with the file, earlier run", profile=p)
            res.add(
                "store_same_run_diff_max", same, "m", "largest |board table - file| per level, same motion", profile=p
            )
            res.add("store_vs_file_same_run", diff_same, "m", "|RMS stored - RMS file|, same motion", profile=p)
            res.add("store_vs_row_above", diff_above, "m", "|RMS stored - RMS row above|, earlier run", profile=p)
            met = (
                st.get("source") == "board_table"
                and same is not None
                and same <= GOAL_STORE_M
                and diff_same is not None
                and diff_same <= GOAL_STORE_M
                and diff_above is not None
                and diff_above <= GOAL_STORE_M
            )
            lim = [] if st["source_kind"] == "self" else [f"stored the DC-sweep table ({reason})"]
            rs = st.get("resampled") or {}
            if rs.get("record") != "curve":
                worst_um = rs.get("max_error_m", 0) * 1e6
                lim.append(f"stored as an 8 x 32 table record (largest difference {worst_um:.1f} um)")
            if st.get("source") != "board_table":
                lim.append(f"calibration.source = {st.get('source')!r} ({st.get('fallback_reason')})")
            res.goal(
                f"selfcal: stored on the board, power cycle, plug and play, {p}",
                diff_above,
                "m",
                "equal to the row above within 1 um",
                met and st["source_kind"] == "self",
                limit=GOAL_STORE_M,
                limited_by="; ".join(lim),
                profile=p,
                source=st.get("source"),
            )


def report_units(ctx: Ctx, u: dict) -> None:
    res = ctx.res
    units = u["units"]
    refused = [x for x in units if not x["self_ok"]]
    reasons = collections.Counter(x["reason"] for x in refused)
    for x in units:
        res.add("unit_nominal_rms", x["nominal_rms_m"], "m", "static RMS, nominal INFO", unit_index=x["unit"])
        res.add(
            "unit_self_rms",
            x.get("self_rms_m"),
            "m",
            "static RMS after --self",
            unit_index=x["unit"],
            refused=x["reason"],
        )
    worst = max((x["self_rms_m"] for x in units if x.get("self_rms_m") is not None), default=None)
    text = f"{len(refused)} of {len(units)} refused" + (
        ": " + "; ".join(f"{n}x {r}" for r, n in reasons.most_common()) if refused else ""
    )
    u["summary"] = text
    res.note(f"unit spread ({u['profile']}, lot {u['seed']}): {text}")
    res.goal(
        f"selfcal: unit spread, --self <= 20 um for every unit ({len(units)} units)",
        worst,
        "m",
        "<= 20 um, every unit",
        bool(units) and not refused and worst is not None and worst <= GOAL_STATIC_M,
        limit=GOAL_STATIC_M,
        limited_by=text if refused else "",
    )


# ----------------------------------------------------------------------------- figures
def fig_static(ctx: Ctx, profiles: list[dict]) -> None:
    fig, axes = plots.new(1, max(1, len(profiles)), figsize=(6.0 * max(1, len(profiles)), 4.6), squeeze=False)
    for ax, d in zip(axes[0], profiles):
        rows = d.get("static_rows", [])
        for kd in ("nominal", "dcsweep", "self"):
            v = f"{kd}-impedance"
            for how, mk in LEVEL_MARKER.items():
                pts = [
                    (r["x_true_m"], r["err_m"][v]) for r in rows if r["how"] == how and r["err_m"].get(v) is not None
                ]
                if pts:
                    x, e = np.array(pts).T
                    ax.plot(
                        x * 1e3,
                        e * 1e6,
                        mk,
                        color=KIND_COLOR[kd],
                        ms=5,
                        label=f"{KIND_LABEL[kd]}, {how}",
                    )
        ax.axhspan(-20, 20, **plots.GOAL_STYLE)
        ax.set(
            xlabel="true position (mm)",
            ylabel="static position error (um)",
            title=f"{d['profile']}: static error vs x",
            yscale="symlog",
        )
        ax.axhline(0, color="k", lw=0.5)
        ax.legend(fontsize=6, ncol=2)
    png = plots.save(fig, ctx.out_dir / "fig_selfcal_static.png", "solenoid_bench.selfcal_row")
    ctx.res.pngs.append(png.name)


def fig_units(ctx: Ctx, u: dict) -> None:
    units = u["units"]
    fig, axes = plots.new(1, 2, figsize=(11, 4.4))
    k = np.array([x["unit"] for x in units])
    nom = np.array([np.nan if x["nominal_rms_m"] is None else x["nominal_rms_m"] * 1e6 for x in units])
    slf = np.array([np.nan if x.get("self_rms_m") is None else x["self_rms_m"] * 1e6 for x in units])
    axes[0].bar(k - 0.2, nom, 0.4, color=KIND_COLOR["nominal"], label="nominal INFO")
    axes[0].bar(k + 0.2, slf, 0.4, color=KIND_COLOR["self"], label="--self")
    for x in units:
        if not x["self_ok"]:
            axes[0].text(x["unit"] + 0.2, 1, "refused", rotation=90, fontsize=6, ha="center", va="bottom")
    axes[0].axhline(20, color="tab:green", ls="--", lw=1, label="goal 20 um")
    # log only with something to scale (every unit's verification may have failed on a loaded box)
    scale = "log" if np.any(np.isfinite(nom) | np.isfinite(slf)) else "linear"
    axes[0].set(xlabel="unit", ylabel="static RMS error (um)", yscale=scale, title=f"{u['profile']} lot {u['seed']}")
    axes[0].legend(fontsize=7)
    data = [a[np.isfinite(a)] for a in (nom, slf)]
    axes[1].boxplot([d if d.size else np.array([np.nan]) for d in data])
    axes[1].set_xticks([1, 2], ["nominal INFO", "--self"])
    axes[1].set(ylabel="static RMS error (um)", yscale=scale, title=u.get("summary", ""))
    png = plots.save(fig, ctx.out_dir / "fig_selfcal_units.png", "solenoid_bench.selfcal_row")
    ctx.res.pngs.append(png.name)


def fig_ou(ctx: Ctx, profiles: list[dict]) -> None:
    ds = [d for d in profiles if d.get("ou")]
    if not ds:
        return
    fig, axes = plots.new(2, len(ds), figsize=(6.5 * len(ds), 6.0), squeeze=False, sharex=True)
    for j, d in enumerate(ds):
        ou = d["ou"]
        first = True
        for v, r in ou["variants"].items():
            s = r["series"]
            if first:
                axes[0][j].plot(s["t_s"], np.array(s["x_true_m"]) * 1e3, "k-", lw=1.2, label="truth")
                axes[1][j].plot(s["t_s"], np.array(s["f_true_n"]) * 1e3, "k-", lw=1.2, label="truth")
                first = False
            c = KIND_COLOR.get(r["kind"], "k")
            vf = r["valid_fraction"]
            lab = f"{KIND_LABEL.get(r['kind'], r['kind'])} (VALID {vf:.1%})" if vf is not None else v
            axes[0][j].plot(s["t_s"], np.array(s["x_m"]) * 1e3, "-", color=c, lw=0.8, label=lab)
            axes[1][j].plot(s["t_s"], np.array(s["f_n"]) * 1e3, "-", color=c, lw=0.8, label=lab)
        axes[0][j].set(
            ylabel="position (mm)", title=f"{d['profile']}: OU force {OU_SIGMA_N * 1e3:.0f} mN, {OU_TAU_S} s"
        )
        axes[1][j].set(xlabel="time in window (s)", ylabel="F_ext (mN)")
        axes[0][j].legend(fontsize=6)
    png = plots.save(fig, ctx.out_dir / "fig_selfcal_ou.png", "solenoid_bench.selfcal_row")
    ctx.res.pngs.append(png.name)


def fig_hot(ctx: Ctx, profiles: list[dict]) -> None:
    ds = [d for d in profiles if d.get("hot")]
    if not ds:
        return
    fig, axes = plots.new(1, len(ds), figsize=(6.0 * len(ds), 4.4), squeeze=False)
    for ax, d in zip(axes[0], ds):
        for method, hc in d["hot"].items():
            for v, sh in hc.get("shift_m", {}).items():
                kd = v.rsplit("-", 1)[0]
                xs = [r["x_true_m"] * 1e3 for r in hc["hot"] if r["err_m"].get(v) is not None][: len(sh)]
                ax.plot(
                    xs,
                    np.array(sh) * 1e6,
                    "o-" if method == "impedance" else "^--",
                    color=KIND_COLOR.get(kd, "k"),
                    ms=4,
                    label=f"{KIND_LABEL.get(kd, kd)}, {method}",
                )
        ax.axhspan(-10, 10, **plots.GOAL_STYLE)
        ax.axhline(0, color="k", lw=0.5)
        ax.set(
            xlabel="true position (mm)", ylabel="hot - cold error (um)", title=f"{d['profile']}: +{HOT_K:.0f} K coil"
        )
        ax.legend(fontsize=6)
    png = plots.save(fig, ctx.out_dir / "fig_selfcal_hot.png", "solenoid_bench.selfcal_row")
    ctx.res.pngs.append(png.name)


# ----------------------------------------------------------------------------- the row
def row(out_dir: Path, workdir: Path, short: bool, log=print, **kw: Any) -> Result:
    """The ``selfcal`` row. ``kw``: :class:`Options` fields (``units``, ``profiles``, ``parts``...)."""
    opts = Options.for_mode(short, **kw)
    res = Result(
        name="selfcal",
        title="Self-calibration over the stroke, stored on the board, unit spread (issue 15)",
        paper="Sect. 5 (calibration), issue 15 bench rows",
        mode="short" if short else "full",
    )
    res.settings = {
        "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in opts.__dict__.items()},
        "free_fractions_of_pull_in": list(FREE_FRACTIONS),
        "held_fractions_of_pull_in": list(HELD_FRACTIONS),
        "stop_fractions_of_stroke": list(STOP_FRACTIONS),
        "open_fractions": list(OPEN_FRACTIONS),
        "ou": {"sigma_n": OU_SIGMA_N, "tau_s": OU_TAU_S, "current_fraction_of_pull_in": OU_CURRENT_FRACTION},
        "hot_k": HOT_K,
        "estimator": "direct for the static levels (the measured position itself), kalman (the default) for "
        "the random-walk force; positions are the services' published STATE",
        "verify_bus": str(VERIFY_BUS),
        "calibrate_bus": str(CAL_BUS),
    }
    workdir.mkdir(parents=True, exist_ok=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    with Rig(workdir, hub_port=HUB_PORT, follow=[]) as rig:
        ctx = Ctx(rig, opts, workdir, out_dir, log, res)
        profiles: list[dict] = []
        if set(opts.parts) - {"units"}:
            for p in opts.profiles:
                try:
                    profiles.append(profile_part(ctx, p))
                except RunError as err:  # one profile failing (an overloaded box) must not lose the rest
                    log(f"!! selfcal {p}: {str(err).splitlines()[0]}")
                    res.note(f"{p}: run failed: {str(err).splitlines()[0]}")
        units = None
        if "units" in opts.parts and opts.units > 0:
            units = units_part(ctx)
            report_units(ctx, units)
        res.settings["tool_calls"] = ctx.calls
        res.series["profiles"] = profiles
        if units is not None:
            res.series["units"] = units
        figs: list[tuple[Callable, Any]] = []
        if profiles:
            figs += [(fig_static, profiles), (fig_ou, profiles), (fig_hot, profiles)]
        if units is not None:
            figs.append((fig_units, units))
        for fn, arg in figs:
            try:
                fn(ctx, arg)
            except Exception as err:  # a figure of missing data must not lose the row's numbers
                log(f"!! selfcal: {fn.__name__} failed: {type(err).__name__}: {err}")
                res.note(f"{fn.__name__} not drawn: {type(err).__name__}: {err}")
    res.settings["wall_s"] = time.monotonic() - t0
    res.note(
        "errors are the service's published position minus the simulator's truth, averaged per level over "
        f"{opts.average_s:g} s after {opts.settle_s:g} s of settling; the Eq. 18 services use the impedance-method "
        "calibration files (the hot row's figure is their shift, hot minus cold, at the same currents)"
    )
    return res
