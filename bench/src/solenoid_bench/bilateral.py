"""Bench row ``bilateral``: the bilateral loop through the whole real pipeline, against the truth.

Separate processes, as deployed: one ``solenoid-sim`` with two boards on one udp_multicast bus
(node 1 the master with an operator's hand scenario, node 2 the slave with its environment) ->
``solenoid-service`` -> Zenoh -> ``solenoid-bilateral`` -> Zenoh -> service -> CAN -> boards. The
bench's hub (:mod:`solenoid_bench.rig`) records both boards' ground truth, their estimates and the
controller's telemetry. Every error is computed from the simulator's truth, never from the
estimates: position tracking from the true gaps, force from the true external forces.

Runs (each a fresh simulator, service and controller):

- ``free``: hand_sine (1 mm at 1 Hz) on the master, free air on the slave: RMS of x_m - x_s.
- ``contact``: hand_press on the master (about 30 mN of press), the 2000 N/m wall on the slave:
  RMS of F_m + F_s and of x_m - x_s over the press plateaus (in contact).
- ``delay_<ms>``: free motion again with ``--inject-delay-ms`` 0, 2, 5, 10: the residual oscillation
  (RMS of the band-passed true x_m - x_s above 3 Hz, where the 1 Hz sine is not) and the trips.
- ``soft_<hz>``: a sine of operator force on the soft object (200 N/m): the transfer -F_s / F_m
  (ratio and phase) at each frequency, from the true forces.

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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from solenoid_protocol import payloads as pl

from .rig import BIN, BusAddr, Proc, Rig, ServiceSpec

MASTER, SLAVE = "sn100001", "sn100002"
PREFIX = "solenoid"
FS_HZ = 20000.0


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
class RunResult:
    """One run's recordings: truth and estimates per role, telemetry, timing of the run."""

    name: str
    truth: dict[str, dict[str, np.ndarray]]
    states: dict[str, np.ndarray]
    telemetry: list
    t_active_ns: int          # first telemetry record in mode active
    logs: str = ""


def start_service(rig: Rig, spec: ServiceSpec, port: int) -> Proc:
    """The rig's service, but also listening on ``port``: the controller connects to the service
    itself (Zenoh peers do not route between two other peers, so through the hub it would see
    nothing); the hub stays the recorder."""
    cfg = rig.service_config(spec)
    text = cfg.read_text().replace("listen = []", f'listen = ["tcp/127.0.0.1:{port}"]', 1)
    cfg.write_text(text)
    p = Proc([str(BIN / "solenoid-service"), "--config", str(cfg)], rig.workdir / f"{spec.name}.log",
             name=spec.name)
    rig.procs.append(p)
    return p


def start_controller(rig: Rig, endpoint: str, *extra: str, name: str = "bilateral") -> Proc:
    args = [str(BIN / "solenoid-bilateral"), "--master", MASTER, "--slave", SLAVE,
            "--connect", endpoint, "--wait", "120", "--log-level", "WARNING", *extra]
    p = Proc(args, rig.workdir / f"{name}.log", name=name)
    rig.procs.append(p)
    return p


def run_case(workdir: Path, name: str, master_scenario: Sequence[str], slave_scenario: str,
             duration_s: float, hub_port: int, bus: BusAddr, controller_args: Sequence[str] = (),
             sim_args: Sequence[str] = (), settle_s: float = 1.5) -> RunResult:
    """Start sim (two boards), service, controller; record ``duration_s`` after the loop is active.

    ``master_scenario``: the master's ``--node-scenario`` value plus any ``--set`` arguments for it
    are not possible per node, so scenario variants are TOML files written by the caller.
    """
    tel = Telemetry()
    with Rig(workdir / name, hub_port=hub_port, board_watchdog_ms=500) as rig:
        sub = rig.hub.session.declare_subscriber(pl.bilateral_key("default", PREFIX), tel)
        try:
            rig.start_sim(bus, "--node-scenario", f"1={master_scenario[0]}", "--node-scenario", f"2={slave_scenario}",
                          *sim_args, nodes=(1, 2), name="sim")
            start_service(rig, ServiceSpec("svc", PREFIX, [bus]), hub_port + 1)
            ok = rig.hub.wait(lambda: rig.hub.alive(PREFIX, MASTER) and rig.hub.alive(PREFIX, SLAVE), 240.0)
            if not ok:
                raise RuntimeError(f"{name}: boards not online\n{rig.logs()}")
            start_controller(rig, f"tcp/127.0.0.1:{hub_port + 1}", *controller_args)
            ok = rig.hub.wait(lambda: any(r.get("mode") == "active" for r in tel.since(0)), 60.0)
            if not ok:
                raise RuntimeError(f"{name}: controller never active\n{rig.logs()}")
            t_active = next(r["rx_ns"] for r in tel.since(0) if r.get("mode") == "active")
            t0 = t_active + int(settle_s * 1e9)
            t_end = t0 + int(duration_s * 1e9)
            rig.hub.wait(lambda: min(rig.hub.truth_last_ns(MASTER), rig.hub.truth_last_ns(SLAVE)) >= t_end,
                         duration_s * 6 + 60.0, poll_s=0.2)
            truth = {r: _cut(rig.hub.truth(b), t0, t_end) for r, b in (("master", MASTER), ("slave", SLAVE))}
            states = {r: rig.hub.states(PREFIX, b) for r, b in (("master", MASTER), ("slave", SLAVE))}
            logs = rig.logs()
        finally:
            sub.undeclare()
    return RunResult(name, truth, states, tel.since(0), t_active, logs)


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


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else math.nan
