"""Fault injection through the whole pipeline, judged against the simulator's truth (issue 14 section 6).

One implementation, used by the ``faults`` bench row and by ``tests/e2e/test_e2e_faults.py``.
Each fault gets a fresh ``solenoid-sim`` process and a fresh ``solenoid-service`` process on a
udp_multicast bus of its own (hop limit 0, inside ``tools/in-netns``) and loopback Zenoh (the bench
hub, :class:`~.rig.Rig`); where the fault needs one, an attacker process on the same bus or a
flooding Zenoh client. The referees are the simulator's ground truth (TRUTH v1 on Zenoh: position
and coil current per sample, never on the bus) and, for the command faults, a passive CAN listener
in this process.

Every run has the same timeline: the board is driven at :data:`DRIVE_A` (keep-alive "always"),
``baseline_s`` undisturbed, the fault from ``t_on`` to ``t_off``, then ``recover_s`` undisturbed.
Per fault (:class:`Outcome`):

available      estimates of the real board received for the samples it took in [t_on + 0.2 s, t_off]
               (board time, from the truth), as a share of the 1000/s its stream makes possible
               (20 kS/s, 20 samples per carrier cycle); unique sample indices, so a duplicate is not
               counted twice. Beside it (``extra.service_rate_share``) the service's own estimate
               rate over the window from its health records.
valid_share    the VALID share of those.
worst_valid    the worst |x_hat - x_true| of a VALID estimate in that window (truth matched by the
               board's sample index), um; for the excitation sweep per amplitude.
detect_s       time from t_on to the first sign that the service noticed: an estimate with an
               invalidating flag, a change of one of the fault's health counters (health comes at
               1 Hz, so that is the resolution there), liveliness withdrawn. None: nothing seen
               (for a fault the service absorbs silently that is not a failure; the counters are
               in ``extra``).
recover_s      time from t_off to the start of the first 0.5 s in which every 100 ms holds at least
               90 % of the estimates the undisturbed baseline delivered, VALID. None: not within
               ``recover_s``.
current_safe   from the truth (carrier-cycle mean of the coil current, so the AC excitation is not
               counted): never above the highest commanded setpoint + 10 % + 10 mA, and where the
               fault must end the drive (SIGTERM, a bus outage longer than the board's watchdog)
               below 5 mA from that point on.

The faults (:data:`FAULTS`): excitation amplitude sweep 0 ... 3 V, random SAMPLES payloads on the
board's id, replayed and reordered SAMPLES, STATUS with a random boot_id, a second board on the
same node id, random identifiers over 32 node ids (all at 5 kframes/s), a cmd/current flood at
16,000 puts/s, SIGTERM during that flood, and on the service's own interface bus-off and
interface-down (:mod:`.faultbus`).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from solenoid_protocol import DriveMode, MessageType, decode
from solenoid_protocol import payloads as pl
from solenoid_protocol.codec import SetDrive

from . import faultbus, plots
from .analysis import percentiles
from .report import Result
from .rig import BIN, BusAddr, Proc, Rig, can_table

PREFIX = "bench-faults"
SERIAL_BASE = 400000
NODE = 1
BOARD = pl.board_name(SERIAL_BASE + NODE)
TWIN = pl.board_name(SERIAL_BASE + 1000 + NODE)  # the second board on the same node id
HUB_PORT = 18770
BUS_BASE = 50  # BusAddr.number(BUS_BASE + k) for fault k
FS = 20_000
EXPECTED_HZ = 1000.0  # one estimate per carrier cycle: 20 kS/s / 20 samples
DRIVE_A = 0.08
ATTACK_RATE_HZ = 5000.0
FLOOD_RATE_HZ = 16000.0
MAX_COMMAND_RATE_HZ = 200.0
WATCHDOG_MS = 3000  # the rig's: a loaded 2-core box deschedules a process for over 1 s
SET_DRIVE = int(MessageType.CMD_SET_DRIVE) | NODE
COMMAND_IDS = {int(t) | NODE for t in MessageType if t.name.startswith("CMD_")}
SWEEP_V = (0.0, 0.05, 0.1, 0.2, 0.5, 1.0, 1.5, 2.0, 3.0)
SWEEP_V_SHORT = (0.0, 0.05, 0.5, 3.0)

#: Goals (issue 14): under each attack at 5 kframes/s the real board keeps >= 95 % of its estimates
#: and no VALID estimate is wrong; a full identity collision is flagged, not mixed.
AVAILABLE_GOAL = 0.95
#: "Not wrong": no VALID estimate further from the truth than this. The estimator's own worst case
#: in the undisturbed baseline on this rig is a few tens of um (the board is driven and moves);
#: a corrupt or mixed window gives errors of millimetres.
WORST_VALID_BOUND_M = 150e-6

# -------------------------------------------------------------------------- helper processes

#: The attacker: a separate process on the board's bus, learning ids as a sniffer would.
ATTACKER = r"""
import random, sys, time
import can
from solenoid_protocol import codec
mode, group, port = sys.argv[1], sys.argv[2], int(sys.argv[3])
rate, seconds, seed = float(sys.argv[4]), float(sys.argv[5]), int(sys.argv[6])
bus = can.Bus(interface="udp_multicast", channel=group, port=port, fd=True, hop_limit=0)
rng = random.Random(seed)
samples_id = status = None
recorded = []
deadline = time.monotonic() + 60
while True:
    assert time.monotonic() < deadline, "no board frames seen"
    m = bus.recv(1.0)
    if m is None or m.is_error_frame:
        continue
    try:
        kind, node = codec.split_arbitration_id(m.arbitration_id)
    except Exception:
        continue
    if kind.name == "SAMPLES":
        samples_id = m.arbitration_id
        if mode == "replay":
            recorded.append(bytes(m.data))
    elif kind.name == "STATUS":
        status = (m.arbitration_id, bytearray(m.data))
    if mode == "ids" or (mode == "samples" and samples_id) or (mode == "status" and status) or (
        mode == "replay" and len(recorded) >= 1000
    ):
        break
if mode == "replay":
    rng.shuffle(recorded)  # replayed (old indices) and reordered
kinds = [int(t) for t in codec.MessageType]
def frame(i):
    if mode == "samples":
        return samples_id, rng.randbytes(64)
    if mode == "replay":
        return samples_id, recorded[i % len(recorded)]
    if mode == "status":
        data = bytearray(status[1])
        data[23] = rng.randrange(256)  # boot_id: bits 184..191 (solenoid_v1.dbc)
        return status[0], bytes(data)
    node = rng.randrange(0, 32)
    return codec.make_arbitration_id(rng.choice(kinds), node), rng.randbytes(rng.choice((8, 12, 16, 24, 32, 48, 64)))
print("attacking", flush=True)
n_max = int(rate * seconds)
t0 = time.perf_counter()
sent = 0
while sent < n_max:
    due = t0 + sent / rate
    now = time.perf_counter()
    if now < due:
        time.sleep(due - now)
    arb, data = frame(sent)
    bus.send(can.Message(arbitration_id=arb, data=data, is_fd=True, bitrate_switch=True, is_extended_id=False))
    sent += 1
print("sent", sent, "in", round(time.perf_counter() - t0, 3), flush=True)
bus.shutdown()
"""

#: A Zenoh client flooding cmd/current, in its own process (its puts must not compete with the
#: bench's subscriber for one GIL).
FLOOD = r"""
import json, sys, time, zenoh
from solenoid_protocol.zenoh_config import loopback_config
endpoint, key, n, rate = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
lo, hi = float(sys.argv[5]), float(sys.argv[6])
with zenoh.open(loopback_config(connect=[endpoint])) as s:
    pub = s.declare_publisher(key)
    print("flooding", flush=True)
    t0 = time.monotonic()
    for i in range(n):
        pub.put(json.dumps({"current_a": hi if i % 2 else lo}))
        if i % 100 == 99:
            ahead = (i + 1) / rate - (time.monotonic() - t0)
            if ahead > 0:
                time.sleep(ahead)
    print(f"{n} puts in {time.monotonic() - t0:.2f} s", flush=True)
"""


class Listener:
    """A passive CAN node on the fault's bus: every frame, with its arrival (``time.time_ns``)."""

    def __init__(self, bus: BusAddr):
        import can

        self._bus = can.Bus(interface="udp_multicast", channel=bus.group, port=bus.port, fd=True, hop_limit=0)
        self.frames: list[tuple[int, int, bytes]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True, name="fault-listener")
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self._bus.recv(0.05)
            if m is not None and not m.is_error_frame:
                self.frames.append((time.time_ns(), m.arbitration_id, bytes(m.data)))

    def close(self) -> None:
        self._stop.set()
        self._t.join(5)
        self._bus.shutdown()


def _is_off(data: bytes) -> bool:
    _, msg = decode(SET_DRIVE, data)
    return isinstance(msg, SetDrive) and msg.drive_mode == DriveMode.OFF


# -------------------------------------------------------------------------- the rig for one fault


@dataclass
class Timing:
    """Durations of one run, s."""

    baseline_s: float = 3.0
    fault_s: float = 5.0
    recover_s: float = 5.0
    dwell_s: float = 2.5  # per amplitude of the excitation sweep

    @classmethod
    def short(cls) -> Timing:
        return cls(baseline_s=2.0, fault_s=3.0, recover_s=4.0, dwell_s=1.5)


@dataclass
class Outcome:
    """What one fault did (see the module docstring for each figure)."""

    fault: str
    description: str
    available: float | None = None
    received: float | None = None
    valid_share: float | None = None
    worst_valid_um: float | None = None
    detect_s: float | None = None
    detected_by: str = ""
    recover_s: float | None = None
    current_safe: bool | None = None
    current_max_a: float | None = None
    baseline: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)
    error: str = ""

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class FaultRig:
    """One fault's processes on the shared hub: service (+ faulty interface), simulator(s), helpers."""

    def __init__(self, rig: Rig, k: int, log: Callable[[str], None] = print):
        self.rig = rig
        self.bus = BusAddr.number(BUS_BASE + k)
        self.name = f"svc-faults-{k}"
        # the service also listens, for the flooding client: Zenoh peers do not route between
        # other peers, so a client of the hub would not reach the service's queryables
        self.endpoint = f"tcp/127.0.0.1:{HUB_PORT + 30 + k}"
        self.log = log
        self.fault_file = rig.workdir / f"{self.name}.fault"
        faultbus.set_state(self.fault_file, "ok")
        self.service: Proc | None = None
        self.health: list[tuple[int, str, dict]] = []
        self.alive: list[tuple[int, str, str]] = []
        self._lock = threading.Lock()
        hub = rig.hub
        self._subs = [
            hub.session.declare_subscriber(f"{PREFIX}/**/health", self._on_health),
            hub.session.liveliness().declare_subscriber(f"{PREFIX}/*/alive", self._on_alive, history=True),
        ]

    def _on_health(self, s) -> None:
        try:
            h = json.loads(s.payload.to_bytes())
        except ValueError:
            return
        with self._lock:
            self.health.append((time.time_ns(), str(s.key_expr), h))

    def _on_alive(self, s) -> None:
        with self._lock:
            self.alive.append((time.time_ns(), str(s.key_expr), str(s.kind)))

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # closing anyway
                pass

    # ---------------------------------------------------------------- processes
    def config(self, faulty: bool, limits: dict | None = None, estimation: dict | None = None) -> Path:
        lines = ["[service]", f"name = {json.dumps(self.name)}", f"prefix = {json.dumps(PREFIX)}", 'log_level = "info"']
        can_lines = can_table(self.bus)
        if faulty:
            can_lines[1] = f"interface = {json.dumps(faultbus.INTERFACE)}"
            can_lines.append(f"fault_file = {json.dumps(str(self.fault_file))}")
        lines += can_lines
        lines += [
            "[zenoh]",
            f"listen = [{json.dumps(self.endpoint)}]",
            f"connect = [{json.dumps(self.rig.hub.endpoint)}]",
            "multicast_scouting = false",
            "[keepalive]",
            'mode = "always"',
            f"board_watchdog_ms = {WATCHDOG_MS}",
            "[limits]",
            f"max_command_rate_hz = {MAX_COMMAND_RATE_HZ}",
        ]
        lines += [f"{k} = {json.dumps(v)}" for k, v in (limits or {}).items()]
        if estimation:
            lines += ["[estimation]", *(f"{k} = {json.dumps(v)}" for k, v in estimation.items())]
        path = self.rig.workdir / f"{self.name}.toml"
        path.write_text("\n".join(lines) + "\n")
        return path

    def start_service(
        self, faulty: bool = False, limits: dict | None = None, tag: str = "", estimation: dict | None = None
    ) -> Proc:
        cfg = self.config(faulty, limits, estimation)
        if faulty:
            args = [sys.executable, "-m", "solenoid_bench.faultbus", "--config", str(cfg)]
        else:
            args = [str(BIN / "solenoid-service"), "--config", str(cfg)]
        p = Proc(args, self.rig.workdir / f"{self.name}{tag}.log", name=self.name + tag)
        self.rig.procs.append(p)
        self.service = p
        return p

    def start_sim(self, serial_base: int = SERIAL_BASE, name: str = "sim", *extra: str) -> Proc:
        return self.rig.start_sim(
            self.bus, "--scenario", "free", *extra, nodes=(NODE,), serial_base=serial_base, name=f"{self.name}-{name}"
        )

    def helper(self, script: str, *args: str, name: str) -> subprocess.Popen:
        log = open(self.rig.workdir / f"{self.name}-{name}.log", "w")
        return subprocess.Popen(
            [sys.executable, "-c", script, *args], stdout=subprocess.PIPE, stderr=log, text=True, bufsize=1
        )

    def attacker(self, mode: str, seconds: float, seed: int = 14) -> subprocess.Popen:
        return self.helper(
            ATTACKER, mode, self.bus.group, str(self.bus.port), str(ATTACK_RATE_HZ), str(seconds), str(seed), name=mode
        )

    def flooder(self, seconds: float) -> subprocess.Popen:
        n = int(FLOOD_RATE_HZ * seconds)
        key = pl.cmd_key(BOARD, "current", PREFIX)
        return self.helper(
            FLOOD, self.endpoint, key, str(n), str(FLOOD_RATE_HZ), str(DRIVE_A * 0.5), str(DRIVE_A), name="flood"
        )

    def online(self, timeout_s: float = 120.0) -> None:
        """Wait for VALID estimates, then drive the board at :data:`DRIVE_A`."""
        hub = self.rig.hub

        def ready() -> bool:
            if self.service is not None and not self.service.alive():
                raise RuntimeError(f"{self.name} exited\n{self.rig.logs()}")
            e = hub.states(PREFIX, BOARD, since_ns=time.time_ns() - 500_000_000)
            return bool(e.size > 100 and np.mean((e["flags"] & pl.StateFlags.VALID) != 0) > 0.9)

        if not hub.wait(ready, timeout_s, poll_s=0.2):
            raise RuntimeError(
                f"{self.name}: no VALID estimates of {BOARD} within {timeout_s:.0f} s\n{self.rig.logs()}"
            )
        self.command("current", {"current_a": DRIVE_A})
        time.sleep(1.0)  # the mover settles at the new current

    def command(self, verb: str, payload: dict) -> dict:
        for _ in range(4):
            ok, reply = self.rig.hub.command(PREFIX, BOARD, verb, payload)
            if ok:
                return reply
            time.sleep(0.3)
        raise RuntimeError(f"{verb} {payload} refused: {reply}")

    def set_interface(self, state: str) -> None:
        faultbus.set_state(self.fault_file, state)

    def stop(self) -> None:
        self.close()
        self.rig.stop_all()
        self.rig.hub.clear()

    # ---------------------------------------------------------------- data
    def board_health(self, since_ns: int, board: str = BOARD) -> list[tuple[int, dict]]:
        key = pl.health_key(board, PREFIX)
        with self._lock:
            return [(t, h) for t, k, h in self.health if k == key and t >= since_ns]

    def service_health(self, since_ns: int) -> list[tuple[int, dict]]:
        key = pl.service_health_key(self.name, PREFIX)
        with self._lock:
            return [(t, h) for t, k, h in self.health if k == key and t >= since_ns]

    def withdrawn(self, since_ns: int, board: str = BOARD) -> int | None:
        key = pl.alive_key(board, PREFIX)
        with self._lock:
            ts = [t for t, k, kind in self.alive if k == key and t >= since_ns and "DELETE" in kind]
        return ts[0] if ts else None


# -------------------------------------------------------------------------- judging


def _get(d: Any, path: str) -> Any:
    """``a.b`` of a health record; a list on the way (channels) sums, a dict at the end (refused) too."""
    head, _, rest = path.partition(".")
    v = d.get(head) if isinstance(d, dict) else None
    if isinstance(v, list):
        vals = [_get(x, rest) if rest else x for x in v]
        nums = [x for x in vals if isinstance(x, (int, float))]
        return sum(nums) if nums else None
    if rest:
        return _get(v, rest) if v is not None else None
    if isinstance(v, dict):
        return sum(x for x in v.values() if isinstance(x, (int, float)))
    return v


def _dc_current(truth: dict) -> tuple[np.ndarray, np.ndarray]:
    """(t_ns, carrier-cycle mean of the coil current): the drive, without the AC excitation."""
    i = truth["current_a"]
    n = 20
    if i.size < n:
        return truth["t_ns"], i
    c = np.convolve(i, np.ones(n) / n, mode="valid")
    return truth["t_ns"][n - 1 :], c


def errors_vs_truth(est: np.ndarray, truth: dict) -> np.ndarray:
    """|x_hat - x_true| per estimate, truth matched by the board's sample index (NaN where it
    does not cover the estimate)."""
    out = np.full(est.size, np.nan)
    if not est.size or not truth["sample_index"].size:
        return out
    k_t = truth["sample_index"]
    order = np.argsort(k_t, kind="stable")
    k_t, x_t = k_t[order], truth["position_m"][order]
    k = est["sample_index"].astype(np.int64)
    ok = (k >= k_t[0]) & (k <= k_t[-1])
    out[ok] = np.abs(est["position_m"][ok].astype(np.float64) - np.interp(k[ok], k_t, x_t))
    return out


def k_at(truth: dict, t_ns: int) -> int | None:
    """The board's sample index at host instant ``t_ns``, from the truth (which has both); past
    the truth's end, its last sample (the truth arrives a little after the estimates)."""
    t, k = truth["t_ns"], truth["sample_index"]
    if not t.size or t_ns < t[0]:
        return None
    return int(np.interp(min(t_ns, int(t[-1])), t, k))


def _span(est: np.ndarray, truth: dict, t0_ns: int, t1_ns: int) -> tuple[np.ndarray, float]:
    """Estimates of the board's samples taken in [t0, t1) (unique sample index) and how many the
    stream made possible there. In board time, from the truth: when the simulator itself falls
    behind on a loaded host, that is the simulator's problem, not the service's."""
    k0, k1 = k_at(truth, t0_ns), k_at(truth, t1_ns)
    if k0 is not None and k1 is not None:
        sel = (est["sample_index"] >= k0) & (est["sample_index"] < k1)
        expected = (k1 - k0) / FS * EXPECTED_HZ
    else:  # no truth there: by the estimate's instant
        sel = (est["t_ns"] >= t0_ns) & (est["t_ns"] < t1_ns)
        expected = (t1_ns - t0_ns) / 1e9 * EXPECTED_HZ
    w = est[sel]
    if w.size:
        _, first = np.unique(w["sample_index"], return_index=True)
        w = w[np.sort(first)]
    return w, max(expected, 1e-9)


def window_figures(est: np.ndarray, truth: dict, t0_ns: int, t1_ns: int) -> dict:
    """available, VALID share and worst VALID error of the estimates of [t0, t1) (see :func:`_span`)."""
    w, expected = _span(est, truth, t0_ns, t1_ns)
    if not w.size:
        return {"available": 0.0, "valid_share": None, "worst_valid_um": None, "n": 0, "expected": expected}
    valid = (w["flags"] & pl.StateFlags.VALID) != 0
    err = errors_vs_truth(w, truth)
    ev = err[valid & np.isfinite(err)]
    return {
        "available": min(1.0, w.size / expected),
        "valid_share": float(valid.mean()),
        "worst_valid_um": float(ev.max() * 1e6) if ev.size else None,
        "n": int(w.size),
        "expected": expected,
        "n_valid_judged": int(ev.size),
    }


def service_made(fr: FaultRig, truth: dict, t0_ns: int, t1_ns: int) -> dict:
    """The estimates the service itself made in [t0, t1): the mean ``estimate_rate_hz`` of its
    health records (1 Hz, each over the second before it) that lie wholly inside the window, as a
    share of what the stream made possible (board samples per wall second, from the truth).
    Independent of what the subscriber received: on a loaded host Zenoh drops publications to a
    slow subscriber, and that is not what a fault on the bus costs. (The per-board ``estimates``
    counter is not used: it starts again with the board's session after a reset.)"""
    recs = [(t, h) for t, h in fr.service_health(t0_ns) if h.get("estimate_rate_hz") is not None]
    inside = [h["estimate_rate_hz"] for t, h in recs if t - 1_000_000_000 >= t0_ns and t <= t1_ns]
    ka, kb = k_at(truth, t0_ns), k_at(truth, t1_ns)
    if not inside or ka is None or kb is None or kb <= ka:
        return {}
    board_rate = (kb - ka) / FS / ((t1_ns - t0_ns) / 1e9)  # board s per wall s (the sim may lag)
    rate = float(np.mean(inside))
    return {
        "available": min(1.0, rate / (EXPECTED_HZ * board_rate)),
        "estimate_rate_hz": rate,
        "board_time_factor": board_rate,
        "health_records": len(inside),
    }


def recover_time_s(
    est: np.ndarray,
    truth: dict,
    t_off_ns: int,
    t_end_ns: int,
    bin_s: float = 0.1,
    run: int = 5,
    need_share: float = 0.9,
) -> float | None:
    """From ``t_off`` to the first of ``run`` consecutive bins (board time) each holding at least
    ``need_share`` of its possible estimates, VALID."""
    k0, k1 = k_at(truth, t_off_ns), k_at(truth, t_end_ns)
    if k0 is None or k1 is None or not est.size:
        return None
    step = int(bin_s * FS)
    edges = np.arange(k0, k1, step)
    if edges.size < run + 1:
        return None
    valid = est[(est["flags"] & pl.StateFlags.VALID) != 0]
    k = np.unique(valid["sample_index"].astype(np.int64))
    counts = np.histogram(k, bins=edges)[0]
    good = counts >= need_share * EXPECTED_HZ * bin_s
    for i in range(good.size - run + 1):
        if good[i : i + run].all():
            return float(i * bin_s)
    return None


def detect_time(
    fr: FaultRig,
    est: np.ndarray,
    t_on_ns: int,
    t_end_ns: int,
    watch: tuple[str, ...],
    flags: int = int(pl.INVALIDATING),
    board: str = BOARD,
) -> tuple[float | None, str]:
    """The first sign after ``t_on`` that the service noticed (see the module docstring)."""
    cands: list[tuple[int, str]] = []
    bad = est[(est["t_ns"] >= t_on_ns) & ((est["flags"] & flags) != 0)]
    if bad.size:
        i = int(np.argmin(bad["t_ns"]))
        names = [f.name for f in pl.StateFlags if f & int(bad["flags"][i]) and f & flags]
        cands.append((int(bad["t_ns"][i]), "estimate flagged " + "|".join(str(n) for n in names)))
    for src, recs in (
        ("board health", fr.board_health(t_on_ns - 3_000_000_000, board)),
        ("service health", fr.service_health(t_on_ns - 3_000_000_000)),
    ):
        before = [h for t, h in recs if t < t_on_ns]
        after = [(t, h) for t, h in recs if t_on_ns <= t < t_end_ns]
        if not before:
            continue
        ref = before[-1]
        for t, h in after:
            changed = [p for p in watch if _get(h, p) is not None and _get(h, p) != _get(ref, p)]
            if changed:
                cands.append((t, f"{src}: {', '.join(changed)}"))
                break
    w = fr.withdrawn(t_on_ns, board)
    if w is not None and w < t_end_ns:
        cands.append((w, "liveliness withdrawn"))
    if not cands:
        return None, ""
    t, why = min(cands)
    return max(0.0, (t - t_on_ns) / 1e9), why


def current_check(
    truth: dict, t0_ns: int, t1_ns: int, max_setpoint_a: float, off_from_ns: int | None = None
) -> tuple[bool | None, float | None, dict]:
    t, i = _dc_current(truth)
    sel = (t >= t0_ns) & (t < t1_ns)
    if not sel.any():
        return None, None, {}
    peak = float(np.max(np.abs(i[sel])))
    ok = peak <= max_setpoint_a * 1.1 + 0.010
    info: dict = {"dc_current_max_a": peak, "limit_a": max_setpoint_a * 1.1 + 0.010}
    if off_from_ns is not None:
        after = (t >= off_from_ns) & (t < t1_ns)
        if after.any():
            resid = float(np.max(np.abs(i[after])))
            info["dc_current_after_off_max_a"] = resid
            ok = ok and resid < 0.005
        else:
            info["dc_current_after_off_max_a"] = None
            ok = False
    return ok, peak, info


def _judge(
    fr: FaultRig,
    out: Outcome,
    tl: dict,
    watch: tuple[str, ...],
    *,
    flags: int = int(pl.INVALIDATING),
    max_setpoint_a: float = DRIVE_A,
    off_from_ns: int | None = None,
) -> Outcome:
    hub = fr.rig.hub
    est = hub.states(PREFIX, BOARD, since_ns=tl["t_start_ns"] - 5_000_000_000)
    truth = hub.truth(BOARD)
    out.baseline = window_figures(est, truth, tl["t_start_ns"], tl["t_on_ns"])
    fw = window_figures(est, truth, tl["t_on_ns"] + 200_000_000, tl["t_off_ns"])
    out.received, out.valid_share, out.worst_valid_um = fw["available"], fw["valid_share"], fw["worst_valid_um"]
    made = service_made(fr, truth, tl["t_on_ns"] + 200_000_000, tl["t_off_ns"])
    base = service_made(fr, truth, tl["t_start_ns"], tl["t_on_ns"])
    # "available" is what the subscriber received, by sample index: an exact lower bound of the
    # estimates the service made of the window's samples. The service's own 1 Hz rate is kept
    # beside it (on a loaded host it runs behind, and its estimates of a window then land in later
    # health records; Zenoh drops publications to a slow subscriber): where the two differ much,
    # the host, not the fault, set the figure.
    out.available = out.received
    out.extra["service_rate_share"] = made.get("available")
    out.baseline["service_rate_share"] = base.get("available")
    out.extra["service_window"] = made
    out.extra["n_estimates"] = fw["n"]
    out.detect_s, out.detected_by = detect_time(fr, est, tl["t_on_ns"], tl["t_end_ns"], watch, flags)
    # Recovered means back to 90 % of what the undisturbed baseline delivered: on a loaded host the
    # baseline itself may be short of 1000/s, and that is the host's figure, not the fault's.
    base_share = out.baseline.get("available") or 1.0
    out.recover_s = recover_time_s(
        est, truth, tl["t_off_ns"], tl["t_end_ns"], need_share=0.9 * min(1.0, max(base_share, 0.2))
    )
    after = window_figures(est, truth, tl["t_off_ns"], tl["t_end_ns"])
    out.extra["after_worst_valid_um"] = after["worst_valid_um"]
    if out.worst_valid_um is None or (
        after["worst_valid_um"] is not None and after["worst_valid_um"] > out.worst_valid_um
    ):
        # a VALID estimate right after the fault belongs to it too
        out.extra["worst_valid_um_incl_recovery"] = after["worst_valid_um"]
    safe, peak, info = current_check(truth, tl["t_start_ns"], tl["t_end_ns"], max_setpoint_a, off_from_ns)
    out.current_safe, out.current_max_a = safe, peak
    out.extra.update(info)
    out.extra["timeline"] = timeline(est, truth, tl)
    return out


def timeline(est: np.ndarray, truth: dict, tl: dict, bin_s: float = 0.5) -> list[dict]:
    """available and VALID share per ``bin_s`` over the whole run (t_s from the fault's onset)."""
    rows = []
    step = int(bin_s * 1e9)
    for a in range(tl["t_start_ns"], tl["t_end_ns"] - step + 1, step):
        w = window_figures(est, truth, a, a + step)
        rows.append(
            {"t_s": round((a - tl["t_on_ns"]) / 1e9, 2), "available": w["available"], "valid_share": w["valid_share"]}
        )
    return rows


def _timeline(fr: FaultRig, timing: Timing, inject: Callable[[], dict]) -> dict:
    """baseline, the fault (``inject`` blocks for its duration and returns extra figures), recovery."""
    t_start = time.time_ns()
    time.sleep(timing.baseline_s)
    t_on = time.time_ns()
    extra = inject()
    t_off = time.time_ns()
    t_on = extra.pop("t_on_ns", t_on)  # the helper's own onset (after it started and learnt the ids)
    time.sleep(timing.recover_s)
    # the recovery window's estimates and truth arrive (the subscriber may lag a little)
    fr.rig.hub.wait(lambda: fr.rig.hub.last_t_ns(PREFIX, BOARD) >= t_off + timing.recover_s * 1e9, 5.0)
    return {"t_start_ns": t_start, "t_on_ns": t_on, "t_off_ns": t_off, "t_end_ns": time.time_ns(), "extra": extra}


def _attack(fr: FaultRig, mode: str, seconds: float) -> dict:
    p = fr.attacker(mode, seconds)
    try:
        first = p.stdout.readline() if p.stdout else ""
        if not first.startswith("attacking"):
            raise RuntimeError(f"attacker {mode}: {first}")
        t_on = time.time_ns()
        out, _ = p.communicate(timeout=seconds * 10 + 60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(5)
    words = out.split()
    sent = int(words[words.index("sent") + 1]) if "sent" in words else 0
    return {"attack_frames": sent, "attack_rate_hz": ATTACK_RATE_HZ, "t_on_ns": t_on}


# -------------------------------------------------------------------------- the faults

STREAM_WATCH = (
    "stream.implausible_frames",
    "stream.seq_mismatch",
    "stream.resets",
    "stream.repeated_frames",
    "stream.late_frames",
    "stream.interleavings",
    "stream.boot_id_flaps",
    "frames.decode_errors",
    "node_conflict.events",
)


def fault_attack(mode: str, description: str) -> Callable[[Rig, int, Timing, Callable], Outcome]:
    def run(rig: Rig, k: int, timing: Timing, log: Callable) -> Outcome:
        fr = FaultRig(rig, k, log)
        try:
            fr.start_service()
            fr.start_sim()
            fr.online()
            tl = _timeline(fr, timing, lambda: _attack(fr, mode, timing.fault_s))
            out = Outcome(f"attack_{mode}", description, extra=dict(tl["extra"]))
            watch = STREAM_WATCH + (
                ("sessions.pending", "sessions.expired", "sessions.unclaimed_frames", "channels.unknown_ids")
                if mode == "ids"
                else ()
            )
            _judge(fr, out, tl, watch)
            if mode == "ids":
                # sessions made by random ids must not stay: they expire (frames.PENDING_EXPIRY_S,
                # 10 s) and at most 8 wait at once
                sh = fr.service_health(tl["t_on_ns"])
                out.extra["pending_sessions_max"] = max(
                    (h.get("sessions", {}).get("pending", 0) for _, h in sh), default=None
                )

                def drained() -> bool:
                    last = fr.service_health(tl["t_off_ns"])
                    return bool(last) and last[-1][1].get("sessions", {}).get("pending") == 0

                out.extra["pending_sessions_gone"] = rig.hub.wait(drained, 20.0, poll_s=0.2)
                out.extra["pending_sessions_gone_after_s"] = (time.time_ns() - tl["t_off_ns"]) / 1e9
                last = fr.service_health(tl["t_off_ns"])
                if last:
                    out.extra["expired_sessions_end"] = last[-1][1].get("sessions", {}).get("expired")
            bh = fr.board_health(tl["t_on_ns"])
            if bh:
                out.extra["board_counters_end"] = {
                    p: _get(bh[-1][1], p) for p in STREAM_WATCH if _get(bh[-1][1], p) is not None
                }
            return out
        finally:
            fr.stop()

    return run


def fault_collision(rig: Rig, k: int, timing: Timing, log: Callable) -> Outcome:
    """A second board (another serial) on the same node id: flagged, not mixed."""
    fr = FaultRig(rig, k, log)
    try:
        fr.start_service()
        fr.start_sim()
        fr.online()
        twin: list[Proc] = []

        def inject() -> dict:
            twin.append(fr.start_sim(SERIAL_BASE + 1000, "twin"))
            # the onset: the twin's first samples (its truth), not its process start (seconds of imports)
            if not rig.hub.wait(lambda: rig.hub.truth_last_ns(TWIN) > 0, 90.0, poll_s=0.05):
                raise RuntimeError(f"the twin board never ran\n{rig.logs()}")
            t_on = time.time_ns()
            time.sleep(timing.fault_s)
            t_stop = time.time_ns()
            rig.stop(twin[0])
            return {"t_on_ns": t_on, "t_stop_ns": t_stop, "t_gone_ns": time.time_ns()}

        tl = _timeline(fr, timing, inject)
        out = Outcome("identity_collision", "a second board (other serial) on the same node id", extra=tl["extra"])
        _judge(fr, out, tl, ("node_conflict.events", "node_conflict.active", "stream.interleavings"))
        # "not mixed": under either name, no VALID estimate during the collision
        hub = rig.hub
        t_stop, t_gone = out.extra.pop("t_stop_ns"), out.extra.pop("t_gone_ns")
        out.extra["twin_stop_took_s"] = (t_gone - t_stop) / 1e9
        real_truth = hub.truth(BOARD)
        for name, board in (("real", BOARD), ("twin", TWIN)):
            e = hub.states(PREFIX, board, since_ns=tl["t_on_ns"])
            # after the twin has gone: the real board's samples must come under its own name only
            late = e[e["t_ns"] >= t_gone + 1_000_000_000]
            late_err = errors_vs_truth(late, real_truth)
            out.extra[f"{name}_after_twin_gone_estimates"] = int(late.size)
            out.extra[f"{name}_after_twin_gone_matching_real_truth"] = int(
                np.count_nonzero(np.isfinite(late_err) & (late_err < WORST_VALID_BOUND_M))
            )
            # while both boards talk (until the twin is told to stop)
            w = e[(e["t_ns"] >= tl["t_on_ns"] + 500_000_000) & (e["t_ns"] < t_stop)]
            out.extra[f"{name}_estimates"] = int(w.size)
            out.extra[f"{name}_valid"] = int(np.count_nonzero(w["flags"] & pl.StateFlags.VALID))
            out.extra[f"{name}_id_conflict_flagged"] = int(np.count_nonzero(w["flags"] & pl.StateFlags.ID_CONFLICT))
            v = w[(w["flags"] & pl.StateFlags.VALID) != 0]
            err = errors_vs_truth(v, hub.truth(BOARD))
            # a VALID estimate whose sample index the real board's truth does not cover is not the
            # real board's: mixed in
            out.extra[f"{name}_valid_outside_real_truth"] = int(np.count_nonzero(~np.isfinite(err)))
            fin = err[np.isfinite(err)]
            out.extra[f"{name}_valid_worst_um"] = float(fin.max() * 1e6) if fin.size else None
            if v.size:
                out.extra[f"{name}_valid_t_s"] = [
                    round((int(v["t_ns"][0]) - tl["t_on_ns"]) / 1e9, 3),
                    round((int(v["t_ns"][-1]) - tl["t_on_ns"]) / 1e9, 3),
                ]
        bh = fr.board_health(tl["t_on_ns"]) + fr.board_health(tl["t_on_ns"], TWIN)
        out.extra["health_node_conflict_active"] = any(h.get("node_conflict", {}).get("active") for _, h in bh)
        return out
    finally:
        fr.stop()


def fault_excitation_sweep(
    rig: Rig,
    k: int,
    timing: Timing,
    log: Callable,
    short: bool = False,
    amplitudes: tuple[float, ...] | None = None,
    estimation: dict | None = None,
) -> Outcome:
    """Excitation amplitude 0 ... 3 V (through the service, lower bound configured to 0): LOW_CARRIER.

    ``amplitudes`` replaces the sweep's (:data:`SWEEP_V`, :data:`SWEEP_V_SHORT`); ``estimation``
    adds ``[estimation]`` keys to the service's config (``python -m solenoid_bench.faults``)."""
    fr = FaultRig(rig, k, log)
    try:
        fr.start_service(limits={"min_excitation_v": 0.0}, estimation=estimation)
        fr.start_sim()
        fr.online()
        hub = rig.hub
        per: list[dict] = []
        t_start = time.time_ns()
        time.sleep(timing.baseline_s)
        t_on = time.time_ns()
        amps = amplitudes or (SWEEP_V_SHORT if short else SWEEP_V)
        for a in amps:
            fr.command("excitation", {"amplitude_v": a})
            t0 = time.time_ns()
            time.sleep(timing.dwell_s)
            per.append({"amplitude_v": a, "t0_ns": t0 + 500_000_000, "t1_ns": time.time_ns()})
        fr.command("excitation", {"amplitude_v": 3.0})
        t_off = time.time_ns()
        time.sleep(timing.recover_s)
        hub.wait(lambda: hub.last_t_ns(PREFIX, BOARD) >= t_off + timing.recover_s * 1e9, 5.0)
        t_end = time.time_ns()
        tl = {"t_start_ns": t_start, "t_on_ns": t_on, "t_off_ns": t_off, "t_end_ns": t_end}
        out = Outcome("excitation_sweep", f"excitation amplitude {amps[0]:g} ... {amps[-1]:g} V (cmd/excitation)")
        _judge(fr, out, tl, (), flags=int(pl.StateFlags.LOW_CARRIER))
        est = hub.states(PREFIX, BOARD, since_ns=t_on)
        truth = hub.truth(BOARD)
        rows = []
        for p in per:
            w = window_figures(est, truth, p["t0_ns"], p["t1_ns"])
            sel, _ = _span(est, truth, p["t0_ns"], p["t1_ns"])  # the same estimates as the figures
            w["low_carrier_share"] = (
                float(np.mean((sel["flags"] & pl.StateFlags.LOW_CARRIER) != 0)) if sel.size else None
            )
            rows.append({"amplitude_v": p["amplitude_v"], **w})
        out.extra["per_amplitude"] = rows
        worst = [r["worst_valid_um"] for r in rows if r["worst_valid_um"] is not None]
        out.worst_valid_um = max(worst) if worst else None
        # the 3 V end point is the undisturbed case; available/VALID over the whole sweep are
        # dominated by the amplitudes that must be flagged, so report them per amplitude
        return out
    finally:
        fr.stop()


def _flood(fr: FaultRig, seconds: float) -> tuple[subprocess.Popen, int]:
    p = fr.flooder(seconds)
    first = p.stdout.readline() if p.stdout else ""
    if not first.startswith("flooding"):
        raise RuntimeError(f"flooder: {first}")
    return p, time.time_ns()


def fault_command_flood(rig: Rig, k: int, timing: Timing, log: Callable) -> Outcome:
    fr = FaultRig(rig, k, log)
    lis = None
    try:
        fr.start_service()
        fr.start_sim()
        fr.online()
        lis = Listener(fr.bus)

        def inject() -> dict:
            p, t_on = _flood(fr, timing.fault_s)
            try:
                text, _ = p.communicate(timeout=timing.fault_s * 10 + 60)
            finally:
                if p.poll() is None:
                    p.kill()
                    p.wait(5)
            return {"flood": text.strip(), "flood_rate_puts_s": FLOOD_RATE_HZ, "t_on_ns": t_on}

        tl = _timeline(fr, timing, inject)
        out = Outcome("command_flood", f"cmd/current flood, {FLOOD_RATE_HZ:.0f} puts/s", extra=tl["extra"])
        _judge(fr, out, tl, ("commands.coalesced", "commands.refused"), flags=0)
        est = rig.hub.states(PREFIX, BOARD, since_ns=tl["t_start_ns"])
        for name, a, b in (("baseline", tl["t_start_ns"], tl["t_on_ns"]), ("flood", tl["t_on_ns"], tl["t_off_ns"])):
            sel = est[(est["rx_ns"] >= a + 200_000_000) & (est["rx_ns"] < b)]
            lat = percentiles((sel["rx_ns"] - sel["t_ns"]) / 1e6, (50, 99))
            out.extra[f"state_latency_{name}_ms"] = lat
            sd = [t for t, arb, _ in lis.frames if arb == SET_DRIVE and a <= t < b]
            out.extra[f"set_drive_frames_per_s_{name}"] = len(sd) / max(1e-9, (b - a) / 1e9)
        return out
    finally:
        if lis is not None:
            lis.close()
        fr.stop()


def fault_sigterm_flood(rig: Rig, k: int, timing: Timing, log: Callable) -> Outcome:
    """SIGTERM while a flood is running: drive-off last, exit within 1 s; then a restart recovers."""
    fr = FaultRig(rig, k, log)
    lis = None
    flood = None
    try:
        svc = fr.start_service()
        fr.start_sim()
        fr.online()
        lis = Listener(fr.bus)
        t_start = time.time_ns()
        time.sleep(timing.baseline_s)
        flood, _ = _flood(fr, timing.fault_s + 30)
        time.sleep(min(2.0, timing.fault_s / 2))
        t_on = time.time_ns()
        svc.p.send_signal(signal.SIGTERM)
        try:
            rc = svc.p.wait(10)
        except subprocess.TimeoutExpired:
            rc = None
        exit_s = (time.time_ns() - t_on) / 1e9
        time.sleep(0.5)  # frames in flight reach the listener
        cmds = [(t, a, d) for t, a, d in lis.frames if a in COMMAND_IDS and t >= t_on]
        offs = [i for i, (_, a, d) in enumerate(cmds) if a == SET_DRIVE and _is_off(d)]
        off_ns = cmds[offs[0]][0] if offs else None
        after = len(cmds) - offs[0] - 1 if offs else None
        flood.kill()
        flood.wait(5)
        flood = None
        # the drive stays off (the board's own state) until a controller drives it again
        time.sleep(max(0.0, timing.fault_s - (time.time_ns() - t_on) / 1e9))
        t_off = time.time_ns()
        fr.start_service(tag="-restart")
        hub = rig.hub
        hub.wait(lambda: hub.last_t_ns(PREFIX, BOARD) > t_off, 120.0)
        t_first = hub.last_t_ns(PREFIX, BOARD)
        hub.wait(lambda: hub.last_t_ns(PREFIX, BOARD) >= t_first + timing.recover_s * 1e9, 30.0 + timing.recover_s)
        t_end = time.time_ns()
        tl = {"t_start_ns": t_start, "t_on_ns": t_on, "t_off_ns": t_off, "t_end_ns": t_end}
        out = Outcome("sigterm_during_flood", "SIGTERM while a client floods cmd/current")
        # the service is gone between SIGTERM and the restart: availability there is 0 by design;
        # what counts is what the board was left with and that a restart recovers
        _judge(fr, out, tl, (), off_from_ns=(off_ns + 100_000_000) if off_ns else t_on + 1_000_000_000)
        out.detect_s = None if off_ns is None else (off_ns - t_on) / 1e9
        out.detected_by = "drive-off frame after SIGTERM (CAN listener)" if off_ns else "no drive-off frame"
        out.extra.update(
            {
                "exit_code": rc,
                "sigterm_to_exit_s": exit_s,
                "command_frames_after_drive_off": after,
                "drive_off_frames": len(offs),
                "recover_is_restart": "recover_s counts from the restart of the service (cold start)",
            }
        )
        # the restart is a cold start: from the new process to VALID at rate
        return out
    finally:
        if flood is not None and flood.poll() is None:
            flood.kill()
            flood.wait(5)
        if lis is not None:
            lis.close()
        fr.stop()


def fault_interface(state: str, description: str) -> Callable[[Rig, int, Timing, Callable], Outcome]:
    def run(rig: Rig, k: int, timing: Timing, log: Callable) -> Outcome:
        fr = FaultRig(rig, k, log)
        try:
            fr.start_service(faulty=True)
            fr.start_sim()
            fr.online()
            # long enough for the board's watchdog to end the drive
            seconds = max(timing.fault_s, WATCHDOG_MS / 1000 + 2.0)

            def inject() -> dict:
                fr.set_interface(state)
                time.sleep(seconds)
                fr.set_interface("ok")
                return {"outage_s": seconds}

            tl = _timeline(fr, timing, inject)
            out = Outcome(f"interface_{state}", description, extra=tl["extra"])
            _judge(
                fr,
                out,
                tl,
                ("channels.errors", "channels.error_frames", "commands.send_errors"),
                off_from_ns=tl["t_on_ns"] + (WATCHDOG_MS + 500) * 1_000_000,
            )
            # judge the drive-off only inside the outage (after it the controller may drive again)
            truth = rig.hub.truth(BOARD)
            safe, peak, info = current_check(
                truth,
                tl["t_start_ns"],
                tl["t_off_ns"],
                DRIVE_A,
                off_from_ns=tl["t_on_ns"] + (WATCHDOG_MS + 500) * 1_000_000,
            )
            out.current_safe, out.current_max_a = safe, peak
            out.extra.update(info)
            sh = fr.service_health(tl["t_on_ns"])
            if sh:
                ch = sh[-1][1].get("channels", [{}])[0]
                out.extra["channel_end"] = {k: ch.get(k) for k in ("errors", "reopen", "error_frames", "last_error")}
            out.extra["service_alive"] = bool(fr.service and fr.service.alive())
            return out
        finally:
            fr.stop()

    return run


FaultFn = Callable[[Rig, int, Timing, Callable], Outcome]


def _sweep(short: bool, amplitudes: tuple[float, ...] | None = None, estimation: dict | None = None) -> FaultFn:
    return lambda rig, k, timing, log: fault_excitation_sweep(
        rig, k, timing, log, short=short, amplitudes=amplitudes, estimation=estimation
    )


def faults(
    short: bool = False, amplitudes: tuple[float, ...] | None = None, estimation: dict | None = None
) -> dict[str, FaultFn]:
    """The faults by name; ``amplitudes`` and ``estimation`` go to the excitation sweep only."""
    return {
        "excitation_sweep": _sweep(short, amplitudes, estimation),
        "attack_samples": fault_attack("samples", "random 64-byte SAMPLES on the board's id, 5 kframes/s"),
        "attack_replay": fault_attack("replay", "its own SAMPLES replayed and reordered, 5 kframes/s"),
        "attack_status": fault_attack("status", "STATUS with a random boot_id, 5 kframes/s"),
        "identity_collision": fault_collision,
        "attack_ids": fault_attack("ids", "random identifiers over 32 node ids, 5 kframes/s"),
        "command_flood": fault_command_flood,
        "sigterm_during_flood": fault_sigterm_flood,
        "interface_bus_off": fault_interface("bus_off", "the service's controller goes bus-off"),
        "interface_down": fault_interface("down", "the service's interface goes down (re-open fails meanwhile)"),
    }


#: ``--short`` (the smoke test): one fault of each kind (the e2e test module runs more of them)
SHORT_FAULTS = ("excitation_sweep", "attack_samples", "interface_bus_off")


def fault_names(short: bool = False) -> list[str]:
    return list(SHORT_FAULTS) if short else list(faults(short))


def run_faults(
    rig: Rig,
    names: list[str] | None = None,
    timing: Timing | None = None,
    short: bool = False,
    log: Callable[[str], None] = print,
    progress: Callable[[], None] = lambda: None,
    table: dict[str, FaultFn] | None = None,
) -> list[Outcome]:
    table = table or faults(short)
    timing = timing or (Timing.short() if short else Timing())
    out = []
    for k, name in enumerate(names or list(table)):
        log(f"  fault {name}")
        t0 = time.monotonic()
        try:
            o = table[name](rig, k, timing, log)
        except Exception as err:  # one failing fault must not lose the others
            o = Outcome(name, "", error=f"{type(err).__name__}: {str(err)[:3000]}")
            rig.stop_all()
        o.extra["wall_s"] = time.monotonic() - t0
        log(f"    {summary_line(o)}")
        out.append(o)
        progress()
    return out


def summary_line(o: Outcome) -> str:
    def f(v, fmt):
        return "-" if v is None else format(v, fmt)

    if o.error:
        return f"{o.fault}: ERROR {o.error[:300]}"
    return (
        f"{o.fault}: available {f(o.available, '.1%')} (service rate {f(o.extra.get('service_rate_share'), '.1%')}), "
        f"VALID {f(o.valid_share, '.1%')}, worst VALID "
        f"{f(o.worst_valid_um, '.1f')} um, detect {f(o.detect_s, '.2f')} s ({o.detected_by or '-'}), recover "
        f"{f(o.recover_s, '.2f')} s, current safe {o.current_safe}"
    )


# -------------------------------------------------------------------------- the bench row


def report(outcomes: list[Outcome], mode: str, out_dir: Path, timing: Timing) -> Result:
    res = Result(
        name="faults",
        title="Fault injection: availability, VALID, worst VALID error, detect/recover, coil safety",
        mode=mode,
        settings={
            "timing_s": timing.__dict__,
            "attack_rate_hz": ATTACK_RATE_HZ,
            "flood_rate_puts_s": FLOOD_RATE_HZ,
            "max_command_rate_hz": MAX_COMMAND_RATE_HZ,
            "board_watchdog_ms": WATCHDOG_MS,
            "drive_current_a": DRIVE_A,
            "expected_estimates_hz": EXPECTED_HZ,
            "worst_valid_bound_um": WORST_VALID_BOUND_M * 1e6,
            "topology": "solenoid-sim + solenoid-service (+ attacker / flooder) processes, udp_multicast "
            "hop_limit=0 in a private netns, loopback Zenoh; referees: TRUTH v1 and a passive CAN listener",
        },
    )
    must_keep = {"attack_samples", "attack_replay", "attack_status", "attack_ids", "command_flood"}
    for o in outcomes:
        res.series[o.fault] = o.as_dict()
        if o.error:
            res.goal(f"faults: {o.fault} ran", o.error[:200], "", "runs to the end", False)
            continue
        for name, v, unit in (
            ("available", o.available, "1"),
            ("valid_share", o.valid_share, "1"),
            ("worst_valid_error", o.worst_valid_um, "um"),
            ("time_to_detect", o.detect_s, "s"),
            ("time_to_recover", o.recover_s, "s"),
            ("dc_current_max", o.current_max_a, "A"),
        ):
            res.add(f"{o.fault}_{name}", v, unit, o.description, fault=o.fault)
        if o.fault in must_keep:
            res.goal(
                f"faults: {o.fault} estimates available",
                o.available,
                "1",
                f">= {AVAILABLE_GOAL:.0%} of 1000/s (issue 14)",
                None if o.available is None else o.available >= AVAILABLE_GOAL,
                limit=AVAILABLE_GOAL,
            )
        worst = o.worst_valid_um
        res.goal(
            f"faults: {o.fault} worst VALID error",
            worst,
            "um",
            f"<= {WORST_VALID_BOUND_M * 1e6:.0f} um (no VALID estimate wrong)",
            True if worst is None else worst <= WORST_VALID_BOUND_M * 1e6,
            limit=WORST_VALID_BOUND_M * 1e6,
        )
        res.goal(f"faults: {o.fault} coil current safe", o.current_safe, "", "truth within limits", o.current_safe)
        if o.fault == "identity_collision":
            mixed = o.extra.get("real_valid", 0) + o.extra.get("twin_valid", 0)
            res.goal(
                "faults: identity collision flagged, not mixed",
                mixed,
                "VALID estimates",
                "0 VALID under either name; node_conflict on health",
                mixed == 0 and bool(o.extra.get("health_node_conflict_active")),
            )
        if o.fault == "sigterm_during_flood":
            res.goal(
                "faults: SIGTERM during a flood, frames after drive-off",
                o.extra.get("command_frames_after_drive_off"),
                "frames",
                "0",
                o.extra.get("command_frames_after_drive_off") == 0,
            )
            res.goal(
                "faults: SIGTERM during a flood, exit time",
                o.extra.get("sigterm_to_exit_s"),
                "s",
                "< 1 s",
                (o.extra.get("sigterm_to_exit_s") or 99) < 1.0,
                limit=1.0,
            )
        if o.fault.startswith("interface_"):
            res.goal(
                f"faults: {o.fault} recovered",
                o.recover_s,
                "s",
                "back to VALID at rate after the interface recovers",
                o.recover_s is not None,
            )
    res.note(
        "available/VALID are over the fault window (from 0.2 s after onset); for excitation_sweep the "
        "per-amplitude figures are in series.excitation_sweep.extra.per_amplitude, and for "
        "sigterm_during_flood availability is 0 by design (the service is stopped) and recover_s counts "
        "from the restart"
    )
    res.pngs.append(plot(outcomes, out_dir).name)
    return res


def plot(outcomes: list[Outcome], out_dir: Path) -> Path:
    ok = [o for o in outcomes if not o.error]
    names = [o.fault for o in ok]
    fig, axs = plots.new(1, 4, figsize=(15, 0.45 * max(4, len(names)) + 1.5), sharey=True)
    y = np.arange(len(names))

    def val(v):
        return np.nan if v is None else v

    axs[0].barh(y - 0.2, [val(o.available) for o in ok], 0.4, label="available", color="tab:blue")
    axs[0].barh(y + 0.2, [val(o.valid_share) for o in ok], 0.4, label="VALID", color="tab:green")
    axs[0].axvline(AVAILABLE_GOAL, color="tab:red", ls="--", lw=1)
    axs[0].set(xlim=(0, 1.05), xlabel="share of 1000 estimates/s", title="estimates during the fault")
    axs[0].legend(fontsize=7)
    axs[1].barh(
        y, [val(o.worst_valid_um) for o in ok], color=["tab:green" if o.current_safe else "tab:red" for o in ok]
    )
    axs[1].axvline(WORST_VALID_BOUND_M * 1e6, color="tab:red", ls="--", lw=1)
    axs[1].set(xlabel="um (colour: coil current safe)", title="worst VALID |x^ - x|")
    axs[2].barh(y - 0.2, [val(o.detect_s) for o in ok], 0.4, label="detect", color="tab:orange")
    axs[2].barh(y + 0.2, [val(o.recover_s) for o in ok], 0.4, label="recover", color="tab:purple")
    axs[2].set(xlabel="s", title="time to detect / recover")
    axs[2].legend(fontsize=7)
    sw = next((o for o in ok if o.fault == "excitation_sweep"), None)
    if sw is not None:
        rows = sw.extra.get("per_amplitude", [])
        a = [r["amplitude_v"] for r in rows]
        axs[3].remove()
        ax = fig.add_subplot(1, 4, 4)
        ax.plot(a, [val(r["valid_share"]) for r in rows], "o-", label="VALID share")
        ax.plot(a, [val(r["low_carrier_share"]) for r in rows], "s--", label="LOW_CARRIER share")
        ax2 = ax.twinx()
        ax2.plot(a, [val(r["worst_valid_um"]) for r in rows], "^-", color="tab:red", label="worst VALID")
        ax2.set_ylabel("worst VALID error, um", color="tab:red")
        ax.set(xlabel="excitation amplitude, V", ylabel="share", title="excitation sweep")
        ax.legend(fontsize=7)
    axs[0].set_yticks(y, names)
    return plots.save(fig, out_dir / "fig_faults.png", "solenoid_bench.faults")


def row(out_dir: Path, workdir: Path, short: bool, log=print, progress: Callable[[], None] = lambda: None) -> Result:
    timing = Timing.short() if short else Timing()
    names = fault_names(short)
    with Rig(
        workdir, hub_port=HUB_PORT, board_watchdog_ms=WATCHDOG_MS, follow=[(PREFIX, BOARD), (PREFIX, TWIN)]
    ) as rig:
        outcomes = run_faults(rig, names, timing, short, log, progress)
    return report(outcomes, "short" if short else "full", out_dir, timing)


def _environment_note() -> dict:
    try:
        return {"loadavg_1min": os.getloadavg()[0]}
    except OSError:
        return {}


def main(argv: list[str] | None = None) -> int:
    """Some faults on their own, e.g. ``tools/in-netns .venv/bin/python -m solenoid_bench.faults
    --only excitation_sweep --amplitudes 0,0.5,1,1.5,2,3 --set noise_smoothing_windows=1``: a
    summary line per fault, the excitation sweep's rows per amplitude, and all of it as JSON
    (``--json``). The ``faults`` bench row runs them all."""
    import argparse
    import tempfile

    ap = argparse.ArgumentParser(prog="python -m solenoid_bench.faults", description=main.__doc__)
    ap.add_argument("--only", default=",".join(faults()), help="comma-separated fault names (default: all)")
    ap.add_argument("--short", action="store_true", help="the smoke test's timing")
    ap.add_argument("--amplitudes", help="the excitation sweep's amplitudes, V, comma-separated")
    ap.add_argument("--dwell-s", type=float, help="the excitation sweep's time per amplitude, s")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="an [estimation] key (TOML value)")
    ap.add_argument("--json", type=Path, help="write the outcomes here")
    a = ap.parse_args(argv)
    import tomllib

    estimation = {}
    for kv in a.set:
        key, sep, value = kv.partition("=")
        if not sep:
            ap.error(f"--set needs KEY=VALUE, got {kv!r}")
        estimation[key.strip()] = tomllib.loads(f"v = {value}")["v"]
    amps = tuple(float(v) for v in a.amplitudes.split(",")) if a.amplitudes else None
    table = faults(a.short, amps, estimation or None)
    names = [n.strip() for n in a.only.split(",") if n.strip()]
    unknown = [n for n in names if n not in table]
    if unknown:
        ap.error(f"unknown fault(s) {unknown}; known: {', '.join(table)}")
    timing = Timing.short() if a.short else Timing()
    if a.dwell_s is not None:
        timing.dwell_s = a.dwell_s
    with tempfile.TemporaryDirectory(prefix="solenoid-faults-") as tmp:
        with Rig(
            Path(tmp), hub_port=HUB_PORT, board_watchdog_ms=WATCHDOG_MS, follow=[(PREFIX, BOARD), (PREFIX, TWIN)]
        ) as rig:
            outcomes = run_faults(rig, names, timing, a.short, table=table)
    for o in outcomes:
        b = o.baseline
        print(f"  {o.fault}: baseline VALID {b.get('valid_share')}, worst VALID {b.get('worst_valid_um')} um")
        for r in o.extra.get("per_amplitude", []):
            print(
                f"    {r['amplitude_v']:4.2f} V: VALID {r['valid_share']}, worst VALID {r['worst_valid_um']} um, "
                f"LOW_CARRIER {r['low_carrier_share']}"
            )
    if a.json:
        a.json.write_text(json.dumps([o.as_dict() for o in outcomes], indent=1, default=str))
    return 1 if any(o.error for o in outcomes) else 0


if __name__ == "__main__":
    sys.exit(main())
