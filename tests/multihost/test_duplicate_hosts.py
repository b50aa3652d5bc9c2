"""The same board serial on two hosts (issue 16): detected and reported on both, across a router.

Hosts A and B (network namespaces on one bridge, hosts.py) each run solenoid-sim with one board of
serial 300001 on their own udp_multicast bus and solenoid-service (names svc-a / svc-b, hosts
host-a / host-b); host R runs the site router (deploy/zenoh/router-site.json5, the router-mode
stand-in tests/security/zenoh_router.py) and an observer, a plain Zenoh client of it. Within
DETECT_BOUND_S of both boards being online the observer must see sn300001's health from both
services with the fault ``duplicate_board`` naming the other service and host, and no VALID
STATE on sn300001 from then on; each service's log names the other. Every process is stopped by
PID.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from .hosts import Site, missing_tools
from .test_multihost import BIN, CARRIER_HZ, DEPLOY, ROUTER, STARTUP_BOUND_S, STREAM_RATE_SPS, Proc, wait_until

# `long` (make test-long): four processes and a router across namespaces, half a minute on 2 cores;
# `make test` keeps duplicate detection across two services in test_duplicate_board.py.
pytestmark = [
    pytest.mark.slow,
    pytest.mark.long,
    pytest.mark.skipif(bool(missing_tools()), reason=f"needs {missing_tools()}"),
]

SERIAL_BASE = 300000
BOARD = f"sn{SERIAL_BASE + 1}"
DETECT_BOUND_S = 20.0  # both online -> both health records report the duplicate, and 200 records after
OBSERVER = r"""
import json, sys, threading, time
import zenoh
from solenoid_protocol import payloads as pl
endpoint, board, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
conf = zenoh.Config.from_json5(json.dumps({"mode": "client", "connect": {"endpoints": [endpoint]},
                                           "scouting": {"multicast": {"enabled": False}}}))
seen, states = {}, {"valid": 0, "invalid": 0, "id_conflict": 0}
lock = threading.Lock()
def on_health(s):
    h = json.loads(s.payload.to_bytes())
    with lock:
        if h.get("duplicate_board", {}).get("active"):
            seen.setdefault(h["host"], {"faults": h["faults"], "duplicate_board": h["duplicate_board"],
                                        "t": time.time()})
def on_state(s):
    st = pl.decode_state(s.payload.to_bytes())
    with lock:
        if seen.keys() >= {"host-a", "host-b"}:  # from the moment both have reported it
            states["valid" if st.valid else "invalid"] += 1
            states["id_conflict"] += bool(st.flags & pl.StateFlags.ID_CONFLICT)
with zenoh.open(conf) as z:
    z.declare_subscriber(pl.health_key(board), on_health)
    z.declare_subscriber(pl.state_key(board), on_state)
    deadline = time.time() + seconds
    while time.time() < deadline:
        with lock:
            done = seen.keys() >= {"host-a", "host-b"} and states["invalid"] >= 200
        if done:
            break
        time.sleep(0.1)
    with lock:
        print(json.dumps({"seen": seen, "states": states}), flush=True)
"""


@pytest.fixture
def site(tmp_path):
    procs: list[Proc] = []
    s = Site(["a", "b", "r"]).__enter__()
    try:
        yield s, procs, tmp_path
    finally:
        for p in reversed(procs):
            p.stop()
        s.close()


def test_same_serial_on_two_hosts_is_reported_on_both(site):
    s, procs, tmp = site
    endpoint = f"tcp/{s['r'].addr}:7447"
    router = Proc(s["r"].argv(sys.executable, str(ROUTER), str(DEPLOY / "router-site.json5")), tmp / "router.log")
    procs.append(router)
    assert wait_until(lambda: "ready" in router.output() or router.p.poll() is not None, 30), router.output()
    zcfg = tmp / "service-client.json5"
    text = (DEPLOY / "service-client.json5").read_text()
    assert text.count("tcp/127.0.0.1:7447") == 1
    zcfg.write_text(text.replace("tcp/127.0.0.1:7447", endpoint))
    services = {}
    for h in "ab":
        group = "239.74.165.1"  # each host has its own lo: the same group cannot cross
        sim = [
            str(BIN / "solenoid-sim"),
            *("-i", "udp_multicast", "-c", group, "--bus-option", "hop_limit=0", "--boards", "1"),
            *("--serial-base", str(SERIAL_BASE), "--stream-rate", str(STREAM_RATE_SPS)),
            *("--exc-frequency", str(CARRIER_HZ), "--tick-ms", "10", "--no-truth", "--log-level", "WARNING"),
        ]
        procs.append(Proc(s[h].argv(*sim), tmp / f"sim-{h}.log"))
        toml = tmp / f"service-{h}.toml"
        toml.write_text(
            f'[service]\nname = "svc-{h}"\nhost = "host-{h}"\n'
            f'[[can]]\ninterface = "udp_multicast"\nchannel = "{group}"\n[can.options]\nhop_limit = 0\n'
            f"[stream]\nrate_sps = {STREAM_RATE_SPS}\nexcitation_frequency_hz = {CARRIER_HZ}\n"
            f'[zenoh]\nconfig_file = "{zcfg}"\n'
        )
        services[h] = Proc(s[h].argv(str(BIN / "solenoid-service"), "--config", str(toml)), tmp / f"service-{h}.log")
        procs.append(services[h])
    for svc in services.values():
        assert wait_until(
            lambda svc=svc: f"board {BOARD} online" in svc.output() or svc.p.poll() is not None, STARTUP_BOUND_S, 0.5
        ), "\n".join(f"--- {p.log_path.name}\n{p.output()[-2000:]}" for p in procs)
    obs = subprocess.run(
        s["r"].argv(sys.executable, "-c", OBSERVER, endpoint, BOARD, str(DETECT_BOUND_S)),
        capture_output=True,
        text=True,
        timeout=DETECT_BOUND_S + 60,
    )
    assert obs.returncode == 0, obs.stderr[-3000:]
    got = json.loads(obs.stdout.strip().splitlines()[-1])
    assert set(got["seen"]) == {"host-a", "host-b"}, (
        got,
        services["a"].output()[-2000:],
        services["b"].output()[-2000:],
    )
    for host, other in (("host-a", "b"), ("host-b", "a")):
        rep = got["seen"][host]
        assert "duplicate_board" in rep["faults"], rep
        assert rep["duplicate_board"]["others"] == [
            {"service": f"svc-{other}", "host": f"host-{other}", "service_id": f"svc-{other}@host-{other}"}
        ], rep
    # No VALID STATE under the doubly claimed key once both report it; and the records do flow.
    assert got["states"]["invalid"] >= 200 and got["states"]["valid"] == 0, got["states"]
    assert got["states"]["id_conflict"] == got["states"]["invalid"], got["states"]
    for h, other in (("a", "b"), ("b", "a")):
        assert f"also claimed by service svc-{other}@host-{other}" in services[h].output(), services[h].output()[-2000:]
