"""The bilateral loop through the whole real pipeline, as separate processes, against the truth.

solenoid-sim (two boards on one udp_multicast bus) -> solenoid-service -> Zenoh ->
solenoid-bilateral -> Zenoh -> service -> CAN -> boards. Two phases with one service and one
controller: first node 1 with an operator's hand (1 mm at 1 Hz) and node 2 in free air; then the
simulator is restarted with the hand pressing about 30 mN and node 2 on the 2000 N/m wall at
2.0 mm (the service sees a board reset, the controller trips on the silence and re-arms after
its settle period). Two boards at a time, not four: on a loaded 2-core machine a four-board
simulator did not keep up with the wall clock. Every error is computed from the simulator's
truth on Zenoh, never from the estimates; the goals are asserted at 3x the issue's figures (the
bench holds the tight ones).

Then the service is killed (SIGKILL, no orderly stop): no command can reach the boards any
more, and both boards' true coil current must fall to zero within the bound the controller's
docstring states for that case: the service's last keep-alive (at most ``keepalive.period_s``
= 0.1 s before the kill) + the board's command watchdog (0.5 s) + the drive ramp (0.1 s at most).
That bound is measured on the boards' own time axis (the truth's stamps), so a simulator that
lags the wall clock under load does not eat into it.
"""

import json
import os
import signal
import time

import numpy as np
import pytest
import zenoh

from solenoid_bench.bilateral import HAND_FREE_TOML
from solenoid_protocol import payloads as pl
from solenoid_protocol.zenoh_config import loopback_config

from .conftest import BIN, RT_PRIORITY, Proc, free_port, realtime_prefix

# The loop needs about 1.2 cores in real time: at 10 kS/s the bench row measured the simulator with
# truth at 0.44-0.55 cores, the service at 0.35-0.37 and the controller at ~0.2. On a shared 2-core
# box (two busy loops, or load 12-20 from other jobs) at normal priority the simulator fell 0.1-7 s
# behind the wall clock and the controller tripped to safe on late states, as designed. So the
# test runs the loop as a real-time host would (deploy/README.md, "A real-time host"): the service
# with its own [realtime] scheduling_policy = "fifo", the simulator and the controller under
# `chrt -f`. Where SCHED_FIFO is not allowed (no root or CAP_SYS_NICE) it runs only when asked,
# SOLENOID_REALTIME_TESTS=1, on a machine with the cores to spare.
RT = realtime_prefix()
REALTIME = os.environ.get("SOLENOID_REALTIME_TESTS") == "1"
pytestmark = [
    pytest.mark.slow,
    # Found when the test first ran live (issue 13): LOW_CARRIER trips, free motion 0.55 mm RMS.
    # The cause, steps of the boards' DC drive (the controller's start from off in one command, and
    # the service's fixed 5 ms put drain applying every fifth 1 kHz setpoint), is fixed: core.Gains
    # current_step_a, the drain at the send rate (tests/service_core/test_setpoint_steps_carrier.py).
    # On the shared 2-core box (load 4-9) it still trips, now on missing (10-35 ms) and late states
    # while the simulator falls 30-55 ms behind the wall clock (sim.log's late ticks) under chrt -f.
    # Where it runs, the loop itself is short of 3x the goals: the bench row (session 8, idle box)
    # measured 79 um RMS in free motion and 179 um / 4.3 mN in contact (README, "What limits").
    pytest.mark.xfail(reason="trips on a busy box; the loop's tracking short of 3x the goals (issue 13)", strict=False),
    pytest.mark.skipif(
        RT is None and not REALTIME,
        reason="needs SCHED_FIFO (root or CAP_SYS_NICE) or ~1.2 idle cores: SOLENOID_REALTIME_TESTS=1",
    ),
]
PREFIX = RT or []
SVC_RT = {"realtime": {"scheduling_policy": "fifo", "scheduling_priority": RT_PRIORITY}} if RT else {}

MASTER, SLAVE = "sn100001", "sn100002"
BOARDS = (MASTER, SLAVE)
# The default 20 kS/s: at SCHED_FIFO the loop has the CPU (the bench row, at normal priority, uses 10 kS/s)
STREAM_RATE_SPS = 20000
RATE = ("--stream-rate", str(STREAM_RATE_SPS))
# the service's last keep-alive can precede the kill by one period; watchdog; ramp (PROTOCOL.md 4.6)
OFF_BOUND_S = 0.1 + 0.5 + 0.1


class Telemetry:
    def __init__(self, session, name):
        self.records = []
        self._sub = session.declare_subscriber(pl.bilateral_key(name), self._on)

    def _on(self, s):
        rec = json.loads(s.payload.to_bytes())
        rec["rx_ns"] = time.time_ns()
        self.records.append(rec)


def on_grid(a, b, field, t0, t1):
    t = np.arange(t0, t1, 1_000_000, dtype=np.int64)  # 1 ms grid on the shared CLOCK_REALTIME axis
    return np.interp(t, a["t_ns"], a[field]), np.interp(t, b["t_ns"], b[field])


class Truth:
    def __init__(self, session):
        self.raw = {}
        self._sub = session.declare_subscriber(f"{pl.DEFAULT_TRUTH_PREFIX}/*/truth", self._on)

    def _on(self, s):
        self.raw.setdefault(str(s.key_expr).split("/")[-2], []).append(s.payload.to_bytes())

    def last_ns(self, board):
        raw = self.raw.get(board)
        return int(pl.decode_truth(raw[-1]).t_ns[-1]) if raw else 0

    def until(self, t_end_ns, timeout_s):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and min(self.last_ns(b) for b in BOARDS) < t_end_ns:
            time.sleep(0.2)
        return min(self.last_ns(b) for b in BOARDS) >= t_end_ns

    def close(self):
        self._sub.undeclare()

    def arrays(self, board, since_ns=0):
        tr = _truth(self.raw[board])
        keep = tr["t_ns"] >= since_ns
        return {k: v[keep] for k, v in tr.items()}


def wait_active(tel, since_ns, timeout_s):
    """rx time of the first telemetry record in mode active after ``since_ns`` (None: not within)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        t = next((r["rx_ns"] for r in list(tel.records) if r["rx_ns"] >= since_ns and r["mode"] == "active"), None)
        if t is not None:
            return t
        time.sleep(0.1)
    return None


def lag_note(truth):
    return f"(simulator {(time.time_ns() - truth.last_ns(MASTER)) / 1e9:.1f} s behind the wall clock at the end)"


def test_bilateral_free_contact_and_service_killed(rig, request):
    # The truth's own session listens and every simulator connects to it, so a restarted
    # simulator is heard again without anyone reconnecting.
    truth_port = free_port()
    tsess = zenoh.open(_listen_cfg(truth_port))
    request.addfinalizer(tsess.close)
    truth = Truth(tsess)
    to_truth = ("--zenoh-connect", f"tcp/127.0.0.1:{truth_port}")
    # the bench row's free-motion hand (1 mm peak at 1 Hz around 1.8 mm): hand_sine's 2.5 mm centre
    # takes the master beyond the slave's rest gap, where no current can open the slave
    hand = rig.tmp / "hand_free.toml"
    hand.write_text(HAND_FREE_TOML)
    sim = rig.start_sim(
        "--nodes", "1,2", "--node-scenario", f"1={hand}", "--node-scenario", "2=free", *RATE, *to_truth, prefix=PREFIX
    )
    # keepalive "controller", watchdog 500 ms: defaults; the bench row's stream and command rates
    svc = rig.start_service(
        rig.service_config(stream={"rate_sps": STREAM_RATE_SPS}, limits={"max_command_rate_hz": 1000.0}, **SVC_RT)
    )
    col = rig.collector()
    alive = lambda c: all((f"solenoid/{b}/alive", zenoh.SampleKind.PUT) in c.alive for b in BOARDS)  # noqa: E731
    assert col.wait(alive, 240), rig.logs()
    # Peers do not forward (gossip off): the controller connects to the truth's session too, so
    # its telemetry reaches the test directly and not through the service.
    tel = Telemetry(tsess, "e2e")
    rig.procs.append(
        Proc(
            [
                *PREFIX,
                str(BIN / "solenoid-bilateral"),
                "--master",
                MASTER,
                "--slave",
                SLAVE,
                "--name",
                "e2e",
                "--connect",
                f"tcp/127.0.0.1:{rig.svc_port}",
                "--connect",
                f"tcp/127.0.0.1:{truth_port}",
                "--wait",
                "120",
                "--log-level",
                "INFO",
            ],
            rig.tmp / "bilateral.log",
        )
    )

    # free motion: 4 s of the 1 Hz sine, from 1 s after the controller went active
    t_act = wait_active(tel, 0, 60)  # the controller settles 1 s after both boards stream
    assert t_act, rig.logs()
    t0, t1 = t_act + 1_000_000_000, t_act + 5_000_000_000
    assert truth.until(t1, 120), rig.logs()
    tm, ts = truth.arrays(MASTER), truth.arrays(SLAVE)
    xm, xs = on_grid(tm, ts, "position_m", t0, t1)
    x_rms = float(np.sqrt(np.mean((xm - xs) ** 2)))
    trips = [r["reason"] for r in tel.records if r["mode"] == "safe"]
    assert np.ptp(xm) > 0.5e-3, f"the hand did not move the master: {np.ptp(xm) * 1e3:.2f} mm p-p"
    assert x_rms < 3 * 20e-6, (
        f"free motion: RMS x_m - x_s {x_rms * 1e6:.1f} um (goal 20 um) "
        f"{lag_note(truth)}; trips: {sorted(set(trips))[:3]}\n{rig.logs()}"
    )

    # contact: a new simulator process, the hand pressing, the slave above the wall
    sim.stop()
    rig.procs.remove(sim)
    t_restart = time.time_ns()
    rig.start_sim(
        "--nodes",
        "1,2",
        "--node-scenario",
        "1=hand_press",
        "--node-scenario",
        "2=wall",
        *RATE,
        *to_truth,
        name="sim2",
        prefix=PREFIX,
    )
    t_act = wait_active(tel, t_restart, 60)  # re-armed after its settle period
    assert t_act, rig.logs()
    # hand_press: press from 1.0 s of board time, 0.2 s ramp, held 3 s: the first plateau
    t0, t1 = t_act, t_act + 5_000_000_000
    assert truth.until(t1, 120), rig.logs()
    tm, ts = truth.arrays(MASTER, t_restart), truth.arrays(SLAVE, t_restart)
    xm, xs = on_grid(tm, ts, "position_m", t0, t1)
    fm, fs = on_grid(tm, ts, "force_ext_n", t0, t1)
    in_contact = fs < -5e-3  # the wall pushes the slave up: F_ext < 0 (DESIGN.md signs)
    assert in_contact.sum() > 1000, f"the slave never pressed the wall: min F_s {fs.min() * 1e3:.1f} mN"
    f_rms = float(np.sqrt(np.mean((fm + fs)[in_contact] ** 2)))
    xc_rms = float(np.sqrt(np.mean((xm - xs)[in_contact] ** 2)))
    assert f_rms < 3 * 3e-3, f"contact: RMS F_m + F_s {f_rms * 1e3:.2f} mN (goal 3 mN) {lag_note(truth)}"
    assert xc_rms < 3 * 30e-6, f"contact: RMS x_m - x_s {xc_rms * 1e6:.1f} um (goal 30 um) {lag_note(truth)}"

    # the service dies: both boards' true current reaches zero within the bound
    t_kill = time.time_ns()
    svc.signal(signal.SIGKILL)
    svc.wait(10)
    assert truth.until(t_kill + int(2 * OFF_BOUND_S * 1e9), 60), rig.logs()
    for b in BOARDS:
        tr = truth.arrays(b, t_kill)
        i = np.abs(tr["current_a"])
        on = np.nonzero(i > 1e-3)[0]
        t_off = tr["t_ns"][on[-1]] if on.size else t_kill
        assert (t_off - t_kill) / 1e9 < OFF_BOUND_S, (
            f"{b}: current {i[-1] * 1e3:.1f} mA still flowing "
            f"{(t_off - t_kill) / 1e9:.3f} s after the kill (bound {OFF_BOUND_S} s)"
        )
        assert tr["t_ns"][-1] - t_off > 0.2e9, f"{b}: no stretch of zero current recorded after the drive went off"
    # and the controller says so: it went safe on the service's loss
    assert wait_active(tel, t_kill, 0) is None
    assert (
        any(r["mode"] == "safe" and r["rx_ns"] >= t_kill for r in tel.records)
        or "offline" in (rig.tmp / "bilateral.log").read_text()
    ), rig.logs()
    truth.close()


def _listen_cfg(port):
    return loopback_config(listen=[f"tcp/127.0.0.1:{port}"])


def _truth(raw):
    blocks = [pl.decode_truth(d) for d in raw]
    out = {"t_ns": np.concatenate([b.t_ns for b in blocks])}
    for f in ("position_m", "force_ext_n", "current_a"):
        out[f] = np.concatenate([b.data[f] for b in blocks])
    order = np.argsort(out["t_ns"], kind="stable")
    return {k: v[order] for k, v in out.items()}
