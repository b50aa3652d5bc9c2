"""Diagnostic for issue 13: the bilateral loop's state ages at the hub, and each process's CPU.

Not a bench row: one run of the bilateral row's topology (one ``solenoid-sim`` with two boards at
the row's stream rate, ``solenoid-service``, ``solenoid-bilateral`` connected to the service and
the hub), printing the age of every STATE at the hub (arrival - ``t_ns``) before and after the
controller starts, the CPU cores of each process per second, LOW_CARRIER runs and the processes'
warnings (the controller logs each trip's cause). It found the 0.3-0.5 s ingest stall of the first
info query (Service.info held the service lock) and showed that, with the loop active, sim +
service + controller + hub need ~1.9 of this box's 2 cores.

    tools/in-netns .venv/bin/python bench/probe_bilateral.py WORKDIR [SECONDS] [controller args...]

``SPY=sim,svc,ctrl,hub`` also records a py-spy profile of those processes to /tmp/spy_<name>.txt
(py-spy installed separately); ``SVC_EXTRA='[section]\\nkey = value'`` restarts the service with
that TOML appended.
"""

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from solenoid_bench.bilateral import MASTER, PREFIX, SLAVE, STREAM_RATE_SPS, Telemetry, start_controller, start_service
from solenoid_bench.rig import BusAddr, Rig, ServiceSpec
from solenoid_protocol import payloads as pl

wd = Path(sys.argv[1])
dur = float(sys.argv[2]) if len(sys.argv) > 2 else 20
extra_ctrl = sys.argv[3:]
port = 18900
tel = Telemetry()
with Rig(wd, hub_port=port, board_watchdog_ms=500) as rig:
    sub = rig.hub.session.declare_subscriber(pl.bilateral_key("default", PREFIX), tel)
    bus = BusAddr.number(77)
    sim = rig.start_sim(
        bus,
        "--node-scenario",
        "1=hand_sine",
        "--node-scenario",
        "2=free",
        "--stream-rate",
        str(STREAM_RATE_SPS),
        nodes=(1, 2),
        name="sim",
    )
    svc = start_service(rig, ServiceSpec("svc", PREFIX, [bus]), port + 1)
    if os.environ.get("SVC_EXTRA"):
        svc.stop()
        cfgp = wd / "svc.toml"
        cfgp.write_text(cfgp.read_text() + os.environ["SVC_EXTRA"].replace("\\n", "\n") + "\n")
        from solenoid_bench.rig import BIN, Proc

        svc = Proc([str(BIN / "solenoid-service"), "--config", str(cfgp)], wd / "svc2.log", name="svc2")
        rig.procs.append(svc)
    ok = rig.hub.wait(lambda: rig.hub.alive(PREFIX, MASTER) and rig.hub.alive(PREFIX, SLAVE), 240.0)
    print("online", ok, flush=True)
    t_start = time.time_ns()
    rig.hub.wait(lambda: time.time_ns() > t_start + 3e9, 10)
    ctrl = start_controller(rig, f"tcp/127.0.0.1:{port + 1}", "--connect", rig.hub.endpoint, *extra_ctrl)
    t_c = time.time_ns()
    import os

    from solenoid_bench.bilateral import _cpu_s

    procs = {"sim": sim.pid, "svc": svc.pid, "ctrl": ctrl.pid, "hub": os.getpid()}
    marks = []
    import subprocess

    spies = (
        [
            subprocess.Popen(
                [
                    "/work/main/.venv/bin/py-spy",
                    "record",
                    "-d",
                    "6",
                    "-r",
                    "200",
                    "-f",
                    "raw",
                    "-o",
                    f"/tmp/spy_{n}.txt",
                    "-p",
                    str(p),
                    "--nonblocking",
                ],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            for n, p in procs.items()
            if n in os.environ.get("SPY", "").split(",")
        ]
        if os.environ.get("SPY")
        else []
    )
    for k in range(int(dur)):
        until_ns = t_c + (k + 1) * 10**9
        rig.hub.wait(lambda until_ns=until_ns: time.time_ns() > until_ns, 5)
        marks.append({n: _cpu_s(p) for n, p in procs.items()})
    for sp in spies:
        sp.wait()
    for k in range(1, len(marks)):
        print(f"cpu s {k}: " + "  ".join(f"{n} {marks[k][n] - marks[k - 1][n]:.2f}" for n in procs))
    for b in (MASTER, SLAVE):
        st = rig.hub.states(PREFIX, b)
        age = (st["rx_ns"] - st["t_ns"]) / 1e6
        pre = age[st["rx_ns"] < t_c]
        post = age[st["rx_ns"] >= t_c]
        print(
            b,
            f"hub age ms before ctrl: p50 {np.median(pre):.2f} p99 {np.percentile(pre, 99):.2f} "
            f"max {pre.max():.2f} n {pre.size}",
        )
        print(
            b,
            f"hub age ms after ctrl : p50 {np.median(post):.2f} p99 {np.percentile(post, 99):.2f} "
            f"max {post.max():.2f} n {post.size}",
        )
        # arrival gaps
        rx = st["rx_ns"][st["rx_ns"] >= t_c] / 1e6
        print(b, f"arrival gap max {np.diff(rx).max():.1f} ms")
        fl = st["flags"][st["rx_ns"] >= t_c]
        before = np.mean(st["flags"][st["rx_ns"] < t_c] & 0x1000 > 0)
        print(b, f"LOW_CARRIER share after ctrl {np.mean(fl & 0x1000 > 0):.3f}, before {before:.3f}")
    for r in tel.since(0)[:: max(1, len(tel.since(0)) // 40)]:
        print(
            f"{(r['rx_ns'] - t_c) / 1e9:.2f}",
            r.get("mode"),
            r.get("reason", "")[:80],
            json.dumps(r.get("loop", r.get("timing", "")))[:200],
        )
    print(rig.logs()[-3000:])
    sub.undeclare()
    for b in (MASTER, SLAVE):
        st = rig.hub.states(PREFIX, b)
        lc = np.flatnonzero(st["flags"] & 0x1000)
        print(
            b,
            "LOW_CARRIER at",
            [
                (
                    round((st["rx_ns"][i] - t_c) / 1e9, 3),
                    round(st["position_m"][i] * 1e3, 3),
                    round(st["current_dc_a"][i], 4),
                )
                for i in lc[:20]
            ],
        )
        for i in lc[:3]:
            sl = slice(max(0, i - 6), i + 4)
            print(
                "   around: pos mm",
                np.round(st["position_m"][sl] * 1e3, 3),
                "I",
                np.round(st["current_dc_a"][sl], 4),
                "flags",
                [hex(f) for f in st["flags"][sl]],
            )
    # time series: per 250 ms bin max hub age, and truth lateness
    for b in (MASTER,):
        st = rig.hub.states(PREFIX, b)
        with rig.hub._lock:
            raw = list(zip(rig.hub._truth.get(b, ()), rig.hub._truth_rx.get(b, ())))
        tl = np.array([((rx - int(pl.decode_truth(d).t_ns[-1])) / 1e6, (rx - t_c) / 1e9) for d, rx in raw])
        rx = (st["rx_ns"] - t_c) / 1e9
        age = (st["rx_ns"] - st["t_ns"]) / 1e6
        for k in np.arange(np.floor(rx.min()), rx.max(), 0.25):
            m = (rx >= k) & (rx < k + 0.25)
            mt = (tl[:, 1] >= k) & (tl[:, 1] < k + 0.25)
            if m.any():
                late = tl[mt, 0].max() if mt.any() else -1
                print(
                    f"t {k:6.2f}  age max {age[m].max():7.1f} p50 {np.median(age[m]):5.1f}  n {m.sum():4d}  "
                    f"truthlate max {late:7.1f}"
                )
