"""The bilateral loop through the whole real pipeline, as separate processes, against the truth.

One simulator process with four boards on one udp_multicast bus: node 1 (an operator's hand,
1 mm at 1 Hz) paired with node 2 (free air), node 3 (the hand pressing about 30 mN) paired with
node 4 (the 2000 N/m wall at 2.0 mm). One solenoid-service, two solenoid-bilateral processes (one
per pair). One start-up for both pairs: on a loaded 2-core machine each process start costs tens
of seconds. Every error is computed from the simulator's truth on Zenoh, never from the
estimates. The goals are asserted at 3x the issue's figures (the bench holds the tight ones).

Then the service is killed (SIGKILL, no orderly stop): no command can reach the boards any
more, and every board's true coil current must fall to zero within the bound the controller's
docstring states for that case: the service's last keep-alive (at most ``keepalive.period_s``
= 0.1 s before the kill) + the board's command watchdog (0.5 s) + the drive ramp (0.1 s at most).
That bound is measured on the boards' own time axis (the truth's stamps), so a simulator that
lags the wall clock under load does not eat into it.
"""
import json
import signal
import time

import numpy as np
import pytest
import zenoh

from solenoid_protocol import payloads as pl

from .conftest import BIN, Proc

pytestmark = pytest.mark.slow

PAIRS = {"free": ("sn100001", "sn100002"), "contact": ("sn100003", "sn100004")}
SCENARIOS = ("1=hand_sine", "2=free", "3=hand_press", "4=wall")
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

    def active_since(self):
        """rx time of the first record of the current active stretch (None: not active)."""
        t = None
        for r in self.records:
            t = (t or r["rx_ns"]) if r["mode"] == "active" else None
        return t


def on_grid(a, b, field, t0, t1):
    t = np.arange(t0, t1, 1_000_000, dtype=np.int64)  # 1 ms grid on the shared CLOCK_REALTIME axis
    return np.interp(t, a["t_ns"], a[field]), np.interp(t, b["t_ns"], b[field])


def test_bilateral_free_contact_and_service_killed(rig):
    sess_truth = {}

    def on_truth(s):
        board = str(s.key_expr).split("/")[-2]
        sess_truth.setdefault(board, []).append(s.payload.to_bytes())

    rig.start_sim("--nodes", "1,2,3,4", *[a for sc in SCENARIOS for a in ("--node-scenario", sc)])
    cfg = rig.service_config()  # keepalive mode "controller", board watchdog 500 ms: the defaults
    svc = rig.start_service(cfg)
    col = rig.collector()
    tsub = col.session.declare_subscriber(f"{pl.DEFAULT_TRUTH_PREFIX}/*/truth", on_truth)
    boards = [b for pair in PAIRS.values() for b in pair]
    alive = lambda c: all((f"solenoid/{b}/alive", zenoh.SampleKind.PUT) in c.alive for b in boards)  # noqa: E731
    assert col.wait(alive, 240), rig.logs()

    tel = {}
    for name, (m, s) in PAIRS.items():
        p = Proc([str(BIN / "solenoid-bilateral"), "--master", m, "--slave", s, "--name", name,
                  "--connect", f"tcp/127.0.0.1:{rig.svc_port}", "--wait", "120", "--log-level", "WARNING"],
                 rig.tmp / f"bilateral-{name}.log")
        rig.procs.append(p)
        tel[name] = Telemetry(col.session, name)
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and not all(t.active_since() for t in tel.values()):
        time.sleep(0.1)
    assert all(t.active_since() for t in tel.values()), rig.logs()

    # free: 4 s of the 1 Hz sine after 1 s to settle; contact: the first press plateau of
    # hand_press (press from board time 1.0 s over 0.2 s, hold 3 s), taken in board time
    t_act = max(t.active_since() for t in tel.values())
    t0, t1 = t_act + 1_000_000_000, t_act + 5_000_000_000

    def got_until(t_end):
        return all(sess_truth.get(b) and pl.decode_truth(sess_truth[b][-1]).t_ns[-1] >= t_end for b in boards)

    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not got_until(t1 + 3_000_000_000):
        time.sleep(0.2)
    assert got_until(t1), rig.logs()
    truth = {b: _truth(sess_truth[b]) for b in boards}

    xm, xs = on_grid(truth["sn100001"], truth["sn100002"], "position_m", t0, t1)
    x_rms = float(np.sqrt(np.mean((xm - xs) ** 2)))
    assert np.ptp(xm) > 1.0e-3, f"the hand did not move the master: {np.ptp(xm) * 1e3:.2f} mm p-p"
    assert x_rms < 3 * 20e-6, f"free motion: RMS x_m - x_s {x_rms * 1e6:.1f} um (goal 20 um)\n{rig.logs()}"

    # contact: wherever the slave is on the wall (true x_s below the wall at 2.0 mm) for 1 s or more
    tm, ts = truth["sn100003"], truth["sn100004"]
    lo, hi = max(tm["t_ns"][0], ts["t_ns"][0], t_act), min(tm["t_ns"][-1], ts["t_ns"][-1])
    xm, xs = on_grid(tm, ts, "position_m", lo, hi)
    fm, fs = on_grid(tm, ts, "force_ext_n", lo, hi)
    in_contact = fs < -5e-3   # the wall pushes the slave up: F_ext < 0 (DESIGN.md signs)
    assert in_contact.sum() > 1000, f"the slave never pressed the wall: min F_s {fs.min() * 1e3:.1f} mN"
    f_rms = float(np.sqrt(np.mean((fm + fs)[in_contact] ** 2)))
    xc_rms = float(np.sqrt(np.mean((xm - xs)[in_contact] ** 2)))
    assert f_rms < 3 * 3e-3, f"contact: RMS F_m + F_s {f_rms * 1e3:.2f} mN (goal 3 mN)"
    assert xc_rms < 3 * 30e-6, f"contact: RMS x_m - x_s {xc_rms * 1e6:.1f} um (goal 30 um)"

    # the service dies: every board's true current reaches zero within the bound
    t_kill = time.time_ns()
    svc.signal(signal.SIGKILL)
    svc.wait(10)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not got_until(t_kill + int(2 * OFF_BOUND_S * 1e9)):
        time.sleep(0.2)
    for b in boards:
        tr = _truth(sess_truth[b])
        after = tr["t_ns"] >= t_kill
        assert after.sum() > 0, b
        i = np.abs(tr["current_a"][after])
        t = tr["t_ns"][after]
        on = np.nonzero(i > 1e-3)[0]
        t_off = t[on[-1]] if on.size else t_kill
        assert (t_off - t_kill) / 1e9 < OFF_BOUND_S, f"{b}: current {i[-1] * 1e3:.1f} mA still flowing " \
            f"{(t_off - t_kill) / 1e9:.3f} s after the kill (bound {OFF_BOUND_S} s)"
        assert t[-1] - t_off > 0.2e9, f"{b}: no stretch of zero current recorded after the drive went off"
    tsub.undeclare()


def _truth(raw):
    blocks = [pl.decode_truth(d) for d in raw]
    out = {"t_ns": np.concatenate([b.t_ns for b in blocks])}
    for f in ("position_m", "force_ext_n", "current_a"):
        out[f] = np.concatenate([b.data[f] for b in blocks])
    order = np.argsort(out["t_ns"], kind="stable")
    return {k: v[order] for k, v in out.items()}
