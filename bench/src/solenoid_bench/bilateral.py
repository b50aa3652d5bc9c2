"""Bench row ``bilateral``: the bilateral loop through the whole real pipeline, against the truth.

Separate processes, as deployed: one ``solenoid-sim`` with two boards on one udp_multicast bus
(node 1 the master with an operator's hand scenario, node 2 the slave with its environment) ->
``solenoid-service`` -> Zenoh -> ``solenoid-bilateral`` -> Zenoh -> service -> CAN -> boards. The
bench's hub (:mod:`solenoid_bench.rig`) records both boards' ground truth, their estimates and the
controller's telemetry. Every error is computed from the simulator's truth, never from the
estimates: position tracking from the true gaps, force from the true external forces.

Runs (each a fresh simulator, service and controller):

- ``free``: an operator's hand, 1 mm peak at 1 Hz around 1.8 mm (:data:`HAND_FREE_TOML`: inside
  the slave's reach, which ends at its rest gap) on the master, free air on the slave: RMS of
  x_m - x_s.
- ``contact``: hand_press on the master (about 30 mN of press), the 2000 N/m wall on the slave:
  RMS of F_m + F_s and of x_m - x_s over the press plateaus (in contact).
- ``delay_<ms>``: free motion again with ``--inject-delay-ms`` 0, 2, 5, 10: the residual oscillation
  (RMS of the band-passed true x_m - x_s above 3 Hz, where the 1 Hz sine is not) and the trips.
- ``soft_<hz>``: a sine of operator force on the soft object (200 N/m): the transfer -F_s / F_m
  (ratio and phase) at each frequency, from the true forces.

A run's window starts once the controller has been active for 1.5 s in a row: its first seconds
(its imports, the service's first info query and first commands, both on the same 2 cores) can
trip it, and the figures are the loop's in its steady state. The trips before the window are
counted and reported with the run (``startup_trips``).

Every run is checked before its figures count: it is *invalid* (its goals then say "not
measurable" and why, instead of reporting a broken loop as the controller's error) when the
simulator did not keep real time over the window (the lateness of its TRUTH blocks on arrival,
beyond their best, above :data:`LATE_LIMIT_S` at the 99th percentile: a late simulator delays
every state and every command by as much, so the loop measured is not the loop built) or when the
controller tripped to ``safe`` inside the window. An invalid run is tried again once; after
:data:`GIVE_UP_AFTER` invalid runs in a row the remaining runs are not started (each would wait
minutes for the same verdict) and are reported invalid with that reason.

The boards stream at :data:`STREAM_RATE_SPS` (10 kS/s, PROTOCOL.md section 4.5 allows it; the
1 kHz carrier keeps 10 samples per cycle, more than the 4 needed): two boards at 20 kS/s with
their truth, the service, the controller and the bench's hub need ~1.5 of the development box's
2 cores, and the simulator then falls behind at the first other job. 10 kS/s halves the
service's share and the hub's, at the price of 1 ms more of frame fill in the state's age. The
service forwards controller commands at up to 1 kHz per board (``[limits] max_command_rate_hz``;
its default of 200 Hz would hold each of the controller's 1 kHz commands up to 5 ms).

Loop timing comes from three places: the controller's own telemetry (state arrival -> command
handed to Zenoh; state instant -> arrival), a CAN sniffer on the bus (command arrival on CAN,
matched to the controller's by time), and the truth (the first change of the true coil current
after a command frame).
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from solenoid_protocol import DecodeError
from solenoid_protocol import payloads as pl

from .analysis import percentiles
from .rig import BIN, BusAddr, CanSniffer, Proc, Rig, ServiceSpec, gc_paused

MASTER, SLAVE = "sn100001", "sn100002"
PREFIX = "solenoid"
#: the boards' stream rate (module docstring: why not the default 20 kS/s)
STREAM_RATE_SPS = 10000
FS_HZ = float(STREAM_RATE_SPS)
CARRIER_HZ = 1000
#: the controller's commands reach the bus at its own rate (the service's default is 200 Hz)
COMMAND_RATE_HZ = 1000.0
#: a run is invalid when the simulator's TRUTH blocks arrive later than this beyond their best
#: (99th percentile over the window): the state's age bound of the controller is 30 ms, and a few
#: ms of lateness already add to the loop's own 5-10 ms of delay
LATE_LIMIT_S = 0.010
#: The simulator's scheduling priority, relative to the bench's (rig.start_sim): two boards are
#: two boards' hardware, with CPUs of their own; the software under test keeps the normal
#: priority and gets what is left.
SIM_NICE = -10
ATTEMPTS = 3
#: after this many invalid runs in a row the row stops trying (each would wait minutes)
GIVE_UP_AFTER = 4


@dataclass
class Telemetry:
    """Collects the controller's telemetry records (JSON) from the hub's session."""

    records: list = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self, s) -> None:
        try:
            rec = json.loads(s.payload.to_bytes())
        except ValueError:
            return
        rec["rx_ns"] = time.time_ns()
        with self.lock:
            self.records.append(rec)

    def since(self, t_ns: int) -> list:
        with self.lock:
            return [r for r in self.records if r["rx_ns"] >= t_ns]


@dataclass
class CommandLog:
    """The controller's command puts as the hub's session sees them (``<prefix>/<board>/cmd/<verb>``):
    the instant each was handed to Zenoh, plus the transport to the hub (microseconds on loopback)."""

    records: list = field(default_factory=list)

    def __call__(self, s) -> None:
        now = time.time_ns()
        parts = str(s.key_expr).split("/")
        if len(parts) >= 3:
            self.records.append((now, parts[-3]))  # list.append: atomic, no lock on the Zenoh thread


def set_drive_frames(timed_frames, nodes: dict[int, str]) -> dict[str, np.ndarray]:
    """SetDrive frames of the nodes ``nodes`` (node -> board) seen on the bus: per board an array
    of (kernel receive time ns, current setpoint A)."""
    from solenoid_protocol import MessageType, codec

    out: dict[str, list] = {b: [] for b in nodes.values()}
    for arb, data, t_ns in timed_frames:
        try:
            mtype, node = codec.split_arbitration_id(arb)
        except codec.UnknownFrameError:
            continue
        if mtype is not MessageType.CMD_SET_DRIVE or node not in nodes:
            continue
        try:
            _, msg = codec.decode(arb, data)
        except DecodeError:  # a damaged frame: not a command the board would act on either
            continue
        out[nodes[node]].append((t_ns, float(getattr(msg, "current_setpoint_a", 0.0))))
    return {b: np.array(v, dtype=np.float64).reshape(-1, 2) for b, v in out.items()}


def command_to_can_ms(puts: Sequence[tuple[int, str]], frames: dict[str, np.ndarray]) -> np.ndarray:
    """For each SetDrive frame on the bus: its time after the newest command put for that board
    before it (ms). The service forwards the newest setpoint, so that put is the one on the bus."""
    out = []
    for board, fr in frames.items():
        t_put = np.sort(np.array([t for t, b in puts if b == board], dtype=np.float64))
        if not t_put.size or not fr.size:
            continue
        j = np.searchsorted(t_put, fr[:, 0], side="right") - 1
        ok = j >= 0
        out.append((fr[ok, 0] - t_put[j[ok]]) / 1e6)
    return np.concatenate(out) if out else np.zeros(0)


def can_to_current_onset_ms(
    frames: np.ndarray,
    truth: dict[str, np.ndarray],
    fs_hz: float = FS_HZ,
    carrier_samples: int = STREAM_RATE_SPS // CARRIER_HZ,
    window_s: float = 0.25,
    lags_s: tuple[float, float] = (-0.002, 0.010),
) -> np.ndarray:
    """When the true coil current starts to follow the commands seen on CAN, per ``window_s`` (ms).

    At 1 kHz a command is never alone (the next comes 1 ms later), so one command's onset cannot
    be told from the last one's. Instead, per window: the setpoint *changes* as an impulse train
    at their CAN instants, cross-correlated with the change of the true coil current's slope with
    the excitation removed (the current minus the current one carrier period before, which the
    phase-locked excitation repeats exactly; then its sample-to-sample increment). A new setpoint
    changes the drive voltage, so the slope changes from the instant the board applies it: the
    onset is the first lag at which the correlation reaches half its peak. Negative values are the
    simulator's tick: a command is applied from the start of the next simulated tick, stamped in
    board time, which may lie before the frame's arrival on the host clock.
    """
    t = truth["t_ns"].astype(np.int64)
    i = truth["current_a"].astype(np.float64)
    n = int(carrier_samples)
    if frames.shape[0] < 10 or i.size < 4 * n:
        return np.zeros(0)
    d = i[n:] - i[:-n]
    e = np.diff(d)  # e[m] belongs to truth sample m + n + 1
    te = t[n + 1 :]
    sp = frames[:, 1]
    step = np.diff(sp, prepend=sp[0])
    k = np.searchsorted(te, frames[:, 0].astype(np.int64))
    lo, hi = int(round(lags_s[0] * fs_hz)), int(round(lags_s[1] * fs_hz))
    lags = np.arange(lo, hi + 1)
    per = int(round(window_s * fs_hz))
    out = []
    for w0 in range(0, e.size - per, per):
        sel = (k >= w0 - lo) & (k < w0 + per - hi) & (step != 0)
        if sel.sum() < 20:
            continue
        kk, ss = k[sel], step[sel]
        xc = np.array([np.dot(ss, e[kk + lag]) for lag in lags])
        peak = xc.max()
        if not peak > 0:
            continue
        first = int(np.argmax(xc >= 0.5 * peak))
        out.append(lags[first] / fs_hz * 1e3)
    return np.array(out)


@dataclass
class RunResult:
    """One run's recordings: truth and estimates per role, telemetry, timing of the run."""

    name: str
    truth: dict[str, dict[str, np.ndarray]]
    states: dict[str, np.ndarray]
    telemetry: list
    t_active_ns: int  # first telemetry record in mode active
    logs: str = ""
    sim_lag_s: float = 0.0  # largest lag of the simulator behind the wall clock over the run
    #: loop-timing stages measured outside the controller (ms arrays): command put -> SetDrive on
    #: CAN, and SetDrive on CAN -> the true coil current changing (per window)
    stages_ms: dict[str, np.ndarray] = field(default_factory=dict)
    #: whether the run's figures count (module docstring), and if not why
    valid: bool = True
    invalid_reason: str = ""
    #: TRUTH blocks' lateness on arrival beyond their best over the window (s): p50 / p99 / max
    lateness_s: dict = field(default_factory=dict)
    #: CPU used over the window by each process, in cores (1.0 = one core busy)
    cpu_cores: dict = field(default_factory=dict)
    attempts: int = 1
    #: trips between the first active record and the window (the loop's start-up), with reasons
    startup_trips: list = field(default_factory=list)

    def limits(self) -> str:
        """What the run's figures are limited by, in numbers (for a goal that is not met)."""
        trips = sorted({r.get("reason", "") for r in self.telemetry if r.get("mode") == "safe"})
        age = _window_quantiles(self.telemetry, "state_age_s")
        late = self.lateness_s.get("p99")
        parts = [f"simulator up to {self.sim_lag_s:.2f} s behind the wall clock"]
        if late is not None:
            parts.append(f"its truth {late * 1e3:.1f} ms late at p99")
        if age["p50"] is not None:
            parts.append(f"state age at the controller p50 {age['p50'] * 1e3:.1f} ms, max {age['max'] * 1e3:.1f} ms")
        if trips:
            parts.append(f"{len(trips)} distinct trip reasons, e.g. {trips[0]!r}")
        gcs = [r["window"].get("gc_pause_max_s") or 0.0 for r in self.telemetry if isinstance(r.get("window"), dict)]
        if gcs:
            parts.append(f"the controller's longest GC pause {max(gcs) * 1e3:.1f} ms")
        return "; ".join(parts)


def start_service(rig: Rig, spec: ServiceSpec, port: int) -> Proc:
    """The rig's service, but also listening on ``port``: the controller connects to the service
    itself (Zenoh peers do not route between two other peers, so through the hub it would see
    nothing); the hub stays the recorder."""
    cfg = rig.service_config(spec)
    text = cfg.read_text().replace("listen = []", f'listen = ["tcp/127.0.0.1:{port}"]', 1)
    # the row's stream rate and the controller's command rate (module docstring)
    text += f"[stream]\nrate_sps = {STREAM_RATE_SPS}\n[limits]\nmax_command_rate_hz = {COMMAND_RATE_HZ}\n"
    cfg.write_text(text)
    p = Proc([str(BIN / "solenoid-service"), "--config", str(cfg)], rig.workdir / f"{spec.name}.log", name=spec.name)
    rig.procs.append(p)
    return p


def start_controller(rig: Rig, endpoint: str, *extra: str, name: str = "bilateral") -> Proc:
    args = [
        str(BIN / "solenoid-bilateral"),
        "--master",
        MASTER,
        "--slave",
        SLAVE,
        "--connect",
        endpoint,
        "--wait",
        "120",
        "--log-level",
        "WARNING",
        *extra,
    ]
    p = Proc(args, rig.workdir / f"{name}.log", name=name)
    rig.procs.append(p)
    return p


def _cpu_s(pid: int) -> float:
    """CPU time (user + system) a process has used so far, s (0 if it is gone)."""
    import os

    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def truth_lateness_s(rig: Rig, t0: int, t1: int) -> dict:
    """Lateness of both boards' TRUTH blocks on arrival over [t0, t1), beyond the best block: p50 /
    p99 / max (s). A block's arrival minus its last instant is the block's length plus transport
    plus the simulator's lateness; the smallest of them is taken as on time."""
    out = []
    for b in (MASTER, SLAVE):
        with rig.hub._lock:
            raw = list(zip(rig.hub._truth.get(b, ()), rig.hub._truth_rx.get(b, ())))
        lag = []
        for data, rx in raw:
            blk = pl.decode_truth(data)
            if t0 <= blk.t0_ns < t1:
                lag.append((rx - int(blk.t_ns[-1])) / 1e9)
        if lag:
            a = np.array(lag)
            out.append(a - a.min())
    if not out:
        return {"p50": None, "p99": None, "max": None, "blocks": 0}
    v = np.concatenate(out)
    return {**{k: float(x) for k, x in percentiles(v, (50, 99, 100)).items()}, "blocks": int(v.size)}


def run_case(
    workdir: Path,
    name: str,
    master_scenario: Sequence[str],
    slave_scenario: str,
    duration_s: float,
    hub_port: int,
    bus: BusAddr,
    controller_args: Sequence[str] = (),
    sim_args: Sequence[str] = (),
    settle_s: float = 1.5,
    timing: bool = False,
    boards: Sequence[dict] = (),
) -> RunResult:
    """Start sim (two boards), service, controller; record ``duration_s`` after the loop is active.

    ``master_scenario``: the master's ``--node-scenario`` value plus any ``--set`` arguments for it
    are not possible per node, so scenario variants are TOML files written by the caller.
    ``timing``: also observe the loop from outside (command puts on Zenoh, SetDrive frames on the
    bus, the true coil current) for the loop-timing stages. ``boards``: the service's ``[[board]]``
    tables (e.g. a ``calibration_file`` per serial).

    A run that cannot be measured (boards not online, controller never active, simulator late,
    a trip in the window) comes back with ``valid`` False and the reason, never as an exception:
    a busy machine is a condition to report, not a crash of the row.
    """
    tel = Telemetry()
    cmds = CommandLog()
    stages: dict[str, np.ndarray] = {}
    empty = {"t_ns": np.zeros(0, np.int64), "position_m": np.zeros(0), "force_ext_n": np.zeros(0)}
    # the hub measures (the truth's lateness among others) without the cyclic GC's pauses: what it
    # reports is the loop's, not its own waits
    with gc_paused(), Rig(workdir / name, hub_port=hub_port, board_watchdog_ms=500) as rig:
        sub = rig.hub.session.declare_subscriber(pl.bilateral_key("default", PREFIX), tel)
        # passive observers of the loop: the controller's command puts, and the bus (as candump would)
        cmd_sub = rig.hub.session.declare_subscriber(f"{PREFIX}/*/cmd/*", cmds) if timing else None
        sniffer = CanSniffer(bus) if timing else None

        def invalid(why: str) -> RunResult:
            return RunResult(
                name,
                {"master": empty, "slave": empty},
                {},
                tel.since(0),
                0,
                rig.logs(),
                valid=False,
                invalid_reason=why,
            )

        try:
            sim = rig.start_sim(
                bus,
                "--node-scenario",
                f"1={master_scenario[0]}",
                "--node-scenario",
                f"2={slave_scenario}",
                "--stream-rate",
                str(STREAM_RATE_SPS),
                *sim_args,
                nodes=(1, 2),
                name="sim",
                nice=SIM_NICE,
            )
            svc = start_service(rig, ServiceSpec("svc", PREFIX, [bus], boards=boards), hub_port + 1)
            ok = rig.hub.wait(lambda: rig.hub.alive(PREFIX, MASTER) and rig.hub.alive(PREFIX, SLAVE), 240.0)
            if not ok:
                return invalid("boards not online within 240 s")
            # to the service (STATE, commands) and to the hub: peers do not route for each other, so
            # without that link the hub would hear neither the telemetry nor the command puts
            ctrl = start_controller(
                rig, f"tcp/127.0.0.1:{hub_port + 1}", "--connect", rig.hub.endpoint, *controller_args
            )
            # The window starts once the loop has stayed active for settle_s: the controller's and
            # the service's first seconds (imports, the first info query, the first commands) can
            # trip it, and a run measures the loop in its steady state. Those trips are counted.
            ok = rig.hub.wait(
                lambda: (s := active_streak_start(tel.since(0))) is not None and time.time_ns() - s >= settle_s * 1e9,
                60.0,
            )
            if not ok:
                last = (tel.since(0)[-1:] or [{}])[0]
                return invalid(
                    f"controller never active for {settle_s:g} s in a row in 60 s (mode {last.get('mode')!r}:"
                    f" {last.get('reason', '')!r})"
                )
            t_active = next(r["rx_ns"] for r in tel.since(0) if r.get("mode") == "active")
            start_trips = startup_trips(tel.since(0))
            t0 = time.time_ns()
            t_end = t0 + int(duration_s * 1e9)
            cpu0 = {p.name: _cpu_s(p.pid) for p in (sim, svc, ctrl)}
            w0 = time.monotonic()
            rig.hub.wait(
                lambda: min(rig.hub.truth_last_ns(MASTER), rig.hub.truth_last_ns(SLAVE)) >= t_end,
                duration_s * 6 + 60.0,
                poll_s=0.2,
            )
            wall = max(time.monotonic() - w0, 1e-3)
            cpu = {n: (_cpu_s(p.pid) - cpu0[n]) / wall for n, p in (("sim", sim), ("svc", svc), ("bilateral", ctrl))}
            truth = {r: _cut(rig.hub.truth(b), t0, t_end) for r, b in (("master", MASTER), ("slave", SLAVE))}
            states = {r: rig.hub.states(PREFIX, b) for r, b in (("master", MASTER), ("slave", SLAVE))}
            logs = rig.logs()
            lag = max(rig.hub.truth_lag_s(MASTER, t0), rig.hub.truth_lag_s(SLAVE, t0))
            late = truth_lateness_s(rig, t0, t_end)
            if sniffer is not None:
                timed = [f for f in sniffer.timed_frames() if t0 <= f[2] < t_end]
                frames = set_drive_frames(timed, {1: MASTER, 2: SLAVE})
                stages["command_to_can"] = command_to_can_ms([p for p in cmds.records if p[0] >= t0 - 10**8], frames)
                stages["can_to_current"] = np.concatenate(
                    [can_to_current_onset_ms(frames[b], truth[r]) for r, b in (("master", MASTER), ("slave", SLAVE))]
                )
                stages["set_drive_frames"] = np.array([sum(len(v) for v in frames.values())])
        finally:
            sub.undeclare()
            if cmd_sub is not None:
                cmd_sub.undeclare()
            if sniffer is not None:
                sniffer.close()
    res = RunResult(
        name,
        truth,
        states,
        tel.since(0),
        t_active,
        logs,
        lag,
        stages,
        lateness_s=late,
        cpu_cores=cpu,
        startup_trips=start_trips,
    )
    why = []
    if min(truth["master"]["t_ns"].size, truth["slave"]["t_ns"].size) < duration_s * FS_HZ * 0.5:
        why.append("less than half the window's truth arrived")
    if late["p99"] is not None and late["p99"] > LATE_LIMIT_S:
        why.append(
            f"simulator late: its truth arrived {late['p99'] * 1e3:.0f} ms (p99) / {late['max'] * 1e3:.0f} ms (max) "
            f"beyond its best (limit {LATE_LIMIT_S * 1e3:g} ms at p99)"
        )
    trips = [r for r in res.telemetry if t0 <= r["rx_ns"] < t_end + 10**8 and r.get("mode") != "active"]
    if trips:
        why.append(f"controller left active in the window ({trips[0].get('mode')}: {trips[0].get('reason', '')})")
    if why:
        res.valid, res.invalid_reason = False, "; ".join(why)
    return res


def active_streak_start(tel: list) -> int | None:
    """Arrival of the first record of the current run of ``active`` telemetry, or None if the
    newest record is not active."""
    start = None
    for r in tel:
        if r.get("mode") == "active":
            start = r["rx_ns"] if start is None else start
        else:
            start = None
    return start


def startup_trips(tel: list) -> list[str]:
    """The reasons of the trips after the loop first went active (each trip once: its first
    non-active record after an active one)."""
    out, was_active = [], False
    for r in tel:
        active = r.get("mode") == "active"
        if was_active and not active:
            out.append(str(r.get("reason", "")))
        was_active = was_active and active or active
    return out


def _cut(tr: dict[str, np.ndarray], t0: int, t1: int) -> dict[str, np.ndarray]:
    m = (tr["t_ns"] >= t0) & (tr["t_ns"] < t1)
    return {k: v[m] for k, v in tr.items()}


def on_grid(res: RunResult, fields: Sequence[str], step_s: float = 1e-3) -> dict[str, np.ndarray]:
    """Both boards' truth resampled on one common wall-clock grid (the truth is stamped in
    CLOCK_REALTIME, DESIGN.md, so two boards' streams compare by time)."""
    tm, ts = res.truth["master"], res.truth["slave"]
    lo = max(tm["t_ns"][0], ts["t_ns"][0])
    hi = min(tm["t_ns"][-1], ts["t_ns"][-1])
    t = np.arange(lo, hi, int(step_s * 1e9), dtype=np.int64)
    out = {"t_s": (t - lo) / 1e9}
    for r, tr in (("m", tm), ("s", ts)):
        for f in fields:
            out[f"{f}_{r}"] = np.interp(t, tr["t_ns"], tr[f])
    return out


def estimate_split(res: RunResult, g: dict, field: str = "position_m", mask=None) -> dict[str, float]:
    """Where a tracking error comes from: the RMS of the *estimated* x_m - x_s (what the controller
    closes its loop on) and of each board's estimate against its truth, on the grid of
    :func:`on_grid` (``mask``: its samples to count). If the first is small and the true error is
    not, the estimates limit the figure, not the control."""
    lo = max(res.truth["master"]["t_ns"][0], res.truth["slave"]["t_ns"][0])
    t = lo + (g["t_s"] * 1e9).astype(np.int64)
    est = {}
    for role, suf in (("master", "m"), ("slave", "s")):
        st = res.states[role]
        ok = np.isfinite(st[field])
        est[suf] = np.interp(t, st["t_ns"][ok], st[field][ok]) if ok.sum() > 1 else np.full(t.size, np.nan)
    m = np.ones(t.size, bool) if mask is None else mask
    return {
        "estimated_error": rms((est["m"] - est["s"])[m]),
        "master_estimate_error": rms((est["m"] - g[f"{field}_m"])[m]),
        "slave_estimate_error": rms((est["s"] - g[f"{field}_s"])[m]),
    }


def _split_text(sp: dict[str, float], scale: float, unit: str) -> str:
    return (
        f"estimated x_m - x_s (what the controller closes on) {sp['estimated_error'] * scale:.1f} {unit} RMS; "
        f"the estimates' own errors {sp['master_estimate_error'] * scale:.1f} (master) and "
        f"{sp['slave_estimate_error'] * scale:.1f} {unit} (slave) RMS"
    )


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else math.nan


HAND_TOML = """# written by solenoid_bench.bilateral: {comment}
kind = "hand"
description = "{description}"
duration_s = 60.0

[parameters]
trajectory = "sine"
center_m = {center_m}
amplitude_m = {amplitude_m}
frequency_hz = {f}
mass_kg = 5.0e-3
k_n_per_m = 100.0
d_n_s_per_m = 1.0

[drive]
mode = "current"
current_setpoint_a = 0.08
exc_amplitude_v = 3.0
exc_frequency_hz = 1000.0
"""

#: The free-motion operator: 1 mm peak at 1 Hz, as the simulator's hand_sine, but around 1.8 mm
#: instead of 2.5 mm. hand_sine reaches 3.5 mm, beyond the slave's rest gap (~2.95 mm, where its
#: spring holds it with no current): a solenoid only pulls, so nothing can open the slave further,
#: and the first run of the row (hand_sine) measured 184 um RMS, nearly all of it that clipping (its
#: harmonics also read as a 40-51 um "oscillation" above 3 Hz at every injected delay).
HAND_FREE_TOML = HAND_TOML.format(
    comment="operator hand, 1 mm peak at 1 Hz inside both strokes",
    description="operator hand, intended gap 1.8 mm + 1 mm sin(2 pi 1 Hz t)",
    center_m=1.8e-3,
    amplitude_m=1.0e-3,
    f=1.0,
)


def hand_soft_toml(f_hz: float) -> str:
    """The soft-object operator: a sine of intent at ``f_hz`` pressing into the object. The intent
    stays below the object's surface (2.0 mm), so the slave never leaves it: the hand's 100 N/m in
    series with the object's 200 N/m give 67 N/m * (2.0 mm - x_d), 10-30 mN."""
    return HAND_TOML.format(
        comment="operator hand, a sine of intent pressing into the soft object",
        description=f"operator hand, sine {f_hz:g} Hz around 1.7 mm (soft object at 2.0 mm)",
        center_m=1.7e-3,
        amplitude_m=0.15e-3,
        f=f_hz,
    )


def sine_fit(t_s: np.ndarray, y: np.ndarray, f_hz: float) -> complex:
    """Complex amplitude of ``y`` at ``f_hz`` (least squares with a constant): a e^{j phi}."""
    w = 2 * np.pi * f_hz * t_s
    a = np.column_stack([np.cos(w), np.sin(w), np.ones_like(t_s)])
    c, s, _ = np.linalg.lstsq(a, y, rcond=None)[0]
    return complex(c, -s)


def band_rms(x: np.ndarray, fs_hz: float, f_lo_hz: float) -> float:
    """RMS of ``x`` above ``f_lo_hz`` (FFT mask): the oscillation left once the 1 Hz motion is out."""
    spec = np.fft.rfft(x - x.mean())
    f = np.fft.rfftfreq(x.size, 1 / fs_hz)
    spec[f < f_lo_hz] = 0
    return rms(np.fft.irfft(spec, x.size))


def _window_quantiles(tel: list, key: str) -> dict:
    vals = [r["window"][key] for r in tel if r.get("mode") == "active" and r["window"]["steps"]]
    out = {}
    for qn in ("p50", "p99", "max"):
        v = [w[qn] for w in vals if w[qn] is not None]
        # p50: the median of the windows' medians; p99/max: the worst window's
        out[qn] = (float(np.median(v)) if qn == "p50" else float(np.max(v))) if v else None
    return out


def row(out_dir: Path, workdir: Path, short: bool, log=print):
    """The ``bilateral`` row: runs, figures, goals, PNGs; returns the :class:`Result`."""
    from solenoid_client.bilateral.core import Gains

    from . import plots
    from .report import Result

    res = Result(
        "bilateral",
        "bilateral loop through the whole real pipeline (truth-based errors)",
        mode="short" if short else "full",
    )
    res.settings.update(
        give_up_after=GIVE_UP_AFTER,
        stream_rate_sps=STREAM_RATE_SPS,
        max_command_rate_hz=COMMAND_RATE_HZ,
        sim_nice=SIM_NICE,
        late_limit_s=LATE_LIMIT_S,
        attempts=ATTEMPTS,
        gains={k: v for k, v in vars(Gains()).items()},
    )
    dur = 4.0 if short else 8.0
    port = [18760]
    bus_k = [60]
    failed_in_a_row = [0]

    def case(name, master, slave, ctrl=(), duration=dur, timing=False) -> RunResult:
        if failed_in_a_row[0] >= GIVE_UP_AFTER:
            # the machine has not run the loop in real time for the last runs: the remaining runs
            # would wait minutes each for the same verdict
            why = f"not run: the {failed_in_a_row[0]} runs before it were invalid (machine overloaded?)"
            log(f"bilateral: {name}: {why}")
            r = RunResult(name, {}, {}, [], 0, valid=False, invalid_reason=why, attempts=0)
            res.add(
                "run", False, "bool", f"run {name}: valid (module docstring)", run=name, attempt=0, invalid_reason=why
            )
            return r
        for attempt in range(1, ATTEMPTS + 1):
            if attempt > 1 and failed_in_a_row[0] >= GIVE_UP_AFTER:
                break
            port[0] += 2
            bus_k[0] += 1
            log(f"bilateral: {name}" + (f" (attempt {attempt})" if attempt > 1 else ""))
            r = run_case(
                workdir,
                name if attempt == 1 else f"{name}_{attempt}",
                [master],
                slave,
                duration,
                port[0],
                BusAddr.number(bus_k[0]),
                controller_args=ctrl,
                timing=timing,
            )
            r.attempts = attempt
            cpu = ", ".join(f"{k} {v:.2f}" for k, v in r.cpu_cores.items())
            log(f"bilateral: {name}: {'valid' if r.valid else 'INVALID: ' + r.invalid_reason} (cores: {cpu or '-'})")
            res.add(
                "run",
                r.valid,
                "bool",
                f"run {name}: valid (module docstring)",
                run=name,
                attempt=attempt,
                invalid_reason=r.invalid_reason,
                truth_lateness_s=r.lateness_s,
                sim_lag_s=r.sim_lag_s,
                cpu_cores=r.cpu_cores,
                startup_trips=r.startup_trips,
            )
            if r.startup_trips:
                log(f"bilateral: {name}: {len(r.startup_trips)} trip(s) before the window: {r.startup_trips[0]}")
            if r.valid:
                failed_in_a_row[0] = 0
                break
            failed_in_a_row[0] += 1
        return r

    def goal(
        r: RunResult, row_: str, value_si: float, scale: float, unit: str, text: str, limit: float, why: str = ""
    ) -> None:
        if not r.valid:
            res.goal(row_, None, unit, text, None, limit=limit, limited_by=f"run invalid: {r.invalid_reason}")
            return
        v = value_si * scale
        met = v <= limit
        res.goal(
            row_,
            v,
            unit,
            text,
            met,
            limit=limit,
            limited_by="" if met else "; ".join(p for p in (why, r.limits()) if p),
        )

    workdir.mkdir(parents=True, exist_ok=True)
    hand_free = workdir / "hand_free.toml"
    hand_free.write_text(HAND_FREE_TOML)
    free = case("free", str(hand_free), "free", timing=True)
    if free.valid:
        g = on_grid(free, ["position_m", "force_ext_n"])
        x_free = rms(g["position_m_m"] - g["position_m_s"])
        res.add("free_x_error_rms", x_free, "m", "free motion, hand 1 mm at 1 Hz: RMS true x_m - x_s")
        res.add("free_master_travel_pp", float(np.ptp(g["position_m_m"])), "m", "master's true travel, peak to peak")
        free_split = estimate_split(free, g)
        res.add("free_error_split", free_split, "m", "RMS: estimated x_m - x_s, each estimate against its truth")
        _plot_run(
            plots, free, g, out_dir / "fig_bilateral_free.png", "free motion (hand 1.8 mm + 1 mm sine / free air)"
        )
        res.pngs.append("fig_bilateral_free.png")
    else:
        x_free = math.nan
    goal(
        free,
        "free motion: RMS true x_m - x_s",
        x_free,
        1e6,
        "um",
        "<= 20 um",
        20.0,
        _split_text(free_split, 1e6, "um") if free.valid else "",
    )

    con = case("contact", "hand_press", "wall")
    f_sum = x_con = math.nan
    con_why = ""
    if con.valid:
        g = on_grid(con, ["position_m", "force_ext_n"])
        m = g["force_ext_n_s"] < -5e-3  # in contact: the wall pushes the slave up (F_ext < 0)
        res.add("contact_samples", int(m.sum()), "ms", "time in contact with the wall")
        if m.sum() < 500:
            con.valid, con.invalid_reason = False, f"the slave was in contact for {int(m.sum())} ms only"
        else:
            f_sum = rms((g["force_ext_n_m"] + g["force_ext_n_s"])[m])
            x_con = rms((g["position_m_m"] - g["position_m_s"])[m])
            res.add("contact_force_mean", float(np.mean(g["force_ext_n_m"][m])), "N", "mean true F_m in contact")
            con_split = estimate_split(con, g, mask=m)
            res.add("contact_error_split", con_split, "m", "in contact, RMS: estimated x_m - x_s, estimates vs truth")
            con_why = _split_text(con_split, 1e6, "um")
        _plot_run(plots, con, g, out_dir / "fig_bilateral_contact.png", "contact (hand_press / 2000 N/m wall)")
        res.pngs.append("fig_bilateral_contact.png")
    goal(con, "contact (2000 N/m wall): RMS true F_m + F_s", f_sum, 1e3, "mN", "<= 3 mN", 3.0)
    goal(con, "contact: RMS true x_m - x_s", x_con, 1e6, "um", "<= 30 um", 30.0, con_why)

    fails_at = None
    measured = []
    for d_ms in (0, 2, 5, 10):
        r = free if d_ms == 0 else case(f"delay_{d_ms}", str(hand_free), "free", ("--inject-delay-ms", str(d_ms)))
        if not r.valid:
            res.add("delay_oscillation_rms", None, "m", "RMS of true x_m - x_s above 3 Hz", delay_ms=d_ms)
            continue
        gd = on_grid(r, ["position_m"])
        osc = band_rms(gd["position_m_m"] - gd["position_m_s"], 1000.0, 3.0)
        res.add(
            "delay_oscillation_rms",
            osc,
            "m",
            "RMS of true x_m - x_s above 3 Hz",
            delay_ms=d_ms,
            x_error_rms_m=rms(gd["position_m_m"] - gd["position_m_s"]),
            sim_lag_s=r.sim_lag_s,
        )
        measured.append(d_ms)
        if fails_at is None and osc > 10e-6:
            fails_at = d_ms
    all_valid = len(measured) == 4
    res.goal(
        "stability with 0/2/5/10 ms injected one-way delay",
        fails_at,
        "ms",
        "no sustained oscillation above 10 um; the delay at which it fails",
        (fails_at is None) if (all_valid or fails_at is not None) else None,
        limited_by=(
            ""
            if fails_at is None and all_valid
            else (free.limits() if fails_at is not None else f"measured only at {measured} ms: other runs invalid")
        ),
    )

    if free.valid:
        for stage, key in (
            ("state instant -> arrival at the controller", "state_age_s"),
            ("state arrival -> command handed to Zenoh", "loop_s"),
        ):
            qs = _window_quantiles(free.telemetry, key)
            res.add(f"timing_{key}", qs, "s", stage)
        for stage, key in (
            ("command handed to Zenoh -> SetDrive on CAN (passive listener; per frame)", "command_to_can"),
            ("SetDrive on CAN -> true coil current changing (truth; per 0.25 s window)", "can_to_current"),
        ):
            v = free.stages_ms.get(key, np.zeros(0))
            qs = {k: (x / 1e3 if math.isfinite(x) else None) for k, x in percentiles(v, (50, 99, 100)).items()}
            res.add(f"timing_{key}", qs, "s", stage, samples=int(v.size))
    res.note(
        "loop timing: state arrival -> command from the controller's telemetry (p50 the median of its "
        "windows' medians, p99/max the worst window's); command -> CAN from the hub's view of the "
        "command puts and a passive udp_multicast listener; CAN -> coil current from the truth "
        "(can_to_current_onset_ms). Each stage's percentiles are its own: they do not add up."
    )

    freqs = (1.0, 5.0) if short else (0.5, 1.0, 2.0, 5.0, 10.0, 20.0)
    fr, ratio, phase = [], [], []
    for f in freqs:
        toml = workdir / f"hand_soft_{f:g}.toml"
        workdir.mkdir(parents=True, exist_ok=True)
        toml.write_text(hand_soft_toml(f))
        r = case(f"soft_{f:g}", str(toml), "soft", duration=max(dur, 4.0 / f))
        if not r.valid:
            res.add("soft_force_transfer", None, "", "-F_s / F_m (true)", frequency_hz=f)
            continue
        gs = on_grid(r, ["force_ext_n"])
        fm = sine_fit(gs["t_s"], gs["force_ext_n_m"], f)
        fs = sine_fit(gs["t_s"], -gs["force_ext_n_s"], f)
        h = fs / fm if abs(fm) > 0 else complex("nan")
        fr.append(f)
        ratio.append(abs(h))
        phase.append(float(np.degrees(np.angle(h))))
        res.add(
            "soft_force_transfer",
            {"ratio": abs(h), "phase_deg": phase[-1], "operator_force_amplitude_n": abs(fm)},
            "",
            "-F_s / F_m (true)",
            frequency_hz=f,
        )
    res.series["soft_force_transfer"] = {"frequency_hz": fr, "ratio": ratio, "phase_deg": phase}
    if fr:
        _plot_transfer(plots, fr, ratio, phase, out_dir / "fig_bilateral_soft.png")
        res.pngs.append("fig_bilateral_soft.png")
    return res


def _plot_run(plots, r: RunResult, g: dict, path: Path, title: str) -> None:
    fig, (ax1, ax2) = plots.new(2, 1, figsize=(7.5, 6.0), sharex=True)
    ax1.plot(g["t_s"], g["position_m_m"] * 1e3, label="x_m true")
    ax1.plot(g["t_s"], g["position_m_s"] * 1e3, label="x_s true")
    ax2.plot(g["t_s"], g["force_ext_n_m"] * 1e3, label="F_m true")
    ax2.plot(g["t_s"], -g["force_ext_n_s"] * 1e3, label="-F_s true")
    t_lo = r.truth["master"]["t_ns"][0]
    for role, suf in (("master", "m"), ("slave", "s")):
        st = r.states[role]
        ok = (st["t_ns"] >= t_lo) & (st["t_ns"] <= t_lo + int(g["t_s"][-1] * 1e9))
        ts = (st["t_ns"][ok] - t_lo) / 1e9
        ax1.plot(ts, st["position_m"][ok] * 1e3, lw=0.6, alpha=0.6, label=f"x_{suf} estimate")
        sign = 1 if role == "master" else -1
        ax2.plot(
            ts,
            sign * st["force_ext_n"][ok] * 1e3,
            lw=0.6,
            alpha=0.6,
            label=f"{'F_m' if role == 'master' else '-F_s'} estimate",
        )
    ax1.set_ylabel("gap (mm)")
    ax2.set_ylabel("external force (mN)")
    ax2.set_xlabel("time (s)")
    ax1.set_title(title)
    ax1.legend(fontsize=7, ncol=2)
    ax2.legend(fontsize=7, ncol=2)
    plots.save(fig, path, "solenoid-bench --rows bilateral")


def _plot_transfer(plots, freqs, ratio, phase, path: Path) -> None:
    fig, (ax1, ax2) = plots.new(2, 1, figsize=(7.5, 5.5), sharex=True)
    ax1.semilogx(freqs, ratio, "o-")
    ax1.axhline(1.0, color="0.6", lw=0.8)
    ax1.set_ylabel("|-F_s / F_m|")
    ax2.semilogx(freqs, phase, "o-")
    ax2.set_ylabel("phase (deg)")
    ax2.set_xlabel("operator force frequency (Hz)")
    ax1.set_title("force tracking on the soft object (200 N/m), true forces")
    plots.save(fig, path, "solenoid-bench --rows bilateral")
