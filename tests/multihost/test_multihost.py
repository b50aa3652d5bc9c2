"""Services on two hosts, a controller on a third, over a Zenoh router mesh (issue 16).

Hosts are network namespaces on one bridge (hosts.py), inside the private namespace of
``make test``. Host A runs solenoid-sim (4 boards, serials 100001..100004) and solenoid-service on
its own udp_multicast bus (hop limit 0 on A's own lo); host B the same with serials
200001..200004; host C the controller (agent.py: solenoid_client in C's namespace). Two layouts,
with the shipped files of deploy/zenoh/ (only endpoints replaced, each replacement asserted):

- ``per-host``: a router on each of A, B and C (router-host.json5, each connecting to the other
  two); services and the controller are clients of their own host's router on 127.0.0.1;
- ``site``: one router on a host R of its own (router-site.json5); services and the controller are
  its clients over the bridge.

The routers are router-mode sessions of the Zenoh Python binding (tests/security/zenoh_router.py,
eclipse-zenoh 1.10.2): no zenohd binary can be installed here. Every process is stopped by the
fixture that started it, by PID.

What is checked, with the bounds stated here (a busy 2-core box):
- C sees all 8 boards by liveliness within DISCOVERY_BOUND_S of the controller's start, reads
  each one's info (its serial), receives every board's STATE, and commands one board on A and one
  on B (reply ok); solenoid-monitor on C lists all 8; a second controller on A gives the
  same-host latency beside the cross-host one;
- a router killed (SIGKILL) and restarted on the same address: services and controller reconnect
  by themselves and every board's stream reaches C again within RESUME_BOUND_S of the restart; a
  drive C held on a board it was cut off from stops, one it was not cut off from holds on, and
  (when the simulators keep time well enough to tell) the cut-off board's own watchdog trips;
- host B's link cut for longer than Zenoh's lease and restored: A's boards keep streaming to C
  throughout (at least UNAFFECTED_RATE of their rate before, no gap over UNAFFECTED_GAP_S), B's
  resume within RESUME_BOUND_S of the restore.
The measured times are printed (``-s``) and kept in the test's report sections.
"""

from __future__ import annotations

import json
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from datetime import datetime
from pathlib import Path

import pytest

from .hosts import Site, missing_tools

# `long` (make test-long): both layouts are two minutes or more of eight cold processes' start-up and
# two outages on 2 cores. `make test` keeps multi-host routing in tests/deploy/test_deploy_multihost.py
# (two host routers carry a service's STATE to a viewer on the other) and who-answers/duplicates in
# test_duplicate_board.py.
pytestmark = [
    pytest.mark.slow,
    pytest.mark.long,
    pytest.mark.skipif(bool(missing_tools()), reason=f"needs {missing_tools()}"),
]

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy" / "zenoh"
ROUTER = REPO / "tests" / "security" / "zenoh_router.py"
AGENT = Path(__file__).with_name("agent.py")
BIN = Path(sys.executable).parent
PORT = 7447  # every host has its own namespace: the shipped port fits everywhere
SERIAL_BASE = {"a": 100000, "b": 200000}
NODES = (1, 2, 3, 4)
BOARDS = {h: [f"sn{base + n}" for n in NODES] for h, base in SERIAL_BASE.items()}
ALL_BOARDS = sorted(BOARDS["a"] + BOARDS["b"])
# Eight boards' plants at 200 kS/s and two services on two cores shared with the rest of the suite:
# a quarter of the default stream (5 kS/s, 250 estimates/s per board) keeps the simulators near
# real time; what crosses the hosts is the same kind of traffic, only less of it.
STREAM_RATE_SPS = 5000
CARRIER_HZ = 250
STARTUP_BOUND_S = 120.0  # eight cold Python processes with numba on two shared cores
DISCOVERY_BOUND_S = 10.0  # controller start -> all 8 boards online (liveliness)
RESUME_BOUND_S = 30.0  # router back / link back -> every stream reaches C again
# "Unaffected": at C, a board's STATE rate during an outage of 5 s or more is at least a quarter of
# its rate over the same time before it, and no gap is as long as UNAFFECTED_GAP_S. A board really
# cut off shows a gap of the whole outage (>= CUT_S, or the lease of 10 s) and a rate near zero;
# on a loaded box a simulator that falls behind the wall clock catches up in bursts, with nothing
# cut: gaps up to ~1 s, and past 3 s above load 20, where the tighter bounds this had (3 s, half
# the rate) failed. Both bounds stay well clear of what a cut looks like.
UNAFFECTED_GAP_S = 6.0
UNAFFECTED_RATE = 0.25
UNAFFECTED_RATE_MIN_SPAN_S = 5.0
CUT_S = 12.0  # > Zenoh's default lease (10 s): the sessions across the cut drop
SHIPPED_LOCAL = "tcp/127.0.0.1:7447"


class Proc:
    """A process in a host, its output in a log file; stopped by PID."""

    def __init__(self, argv: list[str], log: Path, **kw) -> None:
        self.log_path = log
        self._fh = open(log, "w")
        self.p = subprocess.Popen(argv, stdout=kw.pop("stdout", self._fh), stderr=self._fh, **kw)

    def output(self) -> str:
        if not self._fh.closed:
            self._fh.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> None:
        if self.p.poll() is None:
            self.p.send_signal(sig)
            try:
                self.p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        self._fh.close()


class Agent(Proc):
    """The controller on host C, asked over its stdin (agent.py)."""

    def __init__(self, argv: list[str], log: Path) -> None:
        super().__init__(argv, log, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        self._lines: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        first = self._next(60.0)
        assert first.get("ready"), first

    def _read(self) -> None:
        for line in self.p.stdout:
            self._lines.put(json.loads(line))

    def _next(self, timeout_s: float) -> dict:
        try:
            return self._lines.get(timeout=timeout_s)
        except queue.Empty:
            raise AssertionError(
                f"controller did not answer within {timeout_s:g} s:\n{self.output()[-3000:]}"
            ) from None

    def ask(self, answer_within_s: float = 60.0, **req) -> dict:
        self.p.stdin.write(json.dumps(req) + "\n")
        self.p.stdin.flush()
        return self._next(answer_within_s)

    def stats(self, since_ns: int, until_ns: int | None = None) -> dict:
        return self.ask(op="stats", since_ns=since_ns, until_ns=until_ns)["boards"]


def wait_until(pred, timeout_s: float, poll_s: float = 0.1) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(poll_s)
    return bool(pred())


def shipped(name: str, out: Path, replace: dict[str, str]) -> Path:
    """deploy/zenoh/<name> with ``replace`` applied; each old text must be in the file exactly once,
    so a change of the shipped files' shape fails here, not silently."""
    text = (DEPLOY / name).read_text()
    for old, new in replace.items():
        assert text.count(old) == 1, f"{name}: expected {old!r} once"
        text = text.replace(old, new)
    path = out / f"{out.name}-{name}"
    path.write_text(text)
    return path


class Rig:
    def __init__(self, topology: str, tmp: Path) -> None:
        self.topology, self.tmp = topology, tmp
        names = ["a", "b", "c"] + (["r"] if topology == "site" else [])
        self.site = Site(names).__enter__()
        self.procs: list[Proc] = []
        self.routers: dict[str, tuple[list[str], Path]] = {}
        self.agent: Agent | None = None

    def addr(self, host: str) -> str:
        return f"tcp/{self.site[host].addr}:{PORT}"

    def start(self) -> None:
        h = self.tmp
        if self.topology == "per-host":
            peers_line = '["tcp/host-b.site.example:7447", "tcp/host-c.site.example:7447"]'
            for host in "abc":
                others = json.dumps([self.addr(o) for o in "abc" if o != host])
                cfg = shipped("router-host.json5", self._dir(f"router-{host}"), {peers_line: others})
                self.start_router(host, cfg)
            client_cfg = {host: {} for host in "abc"}  # the shipped 127.0.0.1 fits
        else:
            self.start_router("r", DEPLOY / "router-site.json5")
            client_cfg = {host: {SHIPPED_LOCAL: self.addr("r")} for host in "abc"}
        for host in "ab":
            group = "239.74.165.1"  # each host has its own lo: the same group cannot cross
            sim = [
                str(BIN / "solenoid-sim"),
                "-i",
                "udp_multicast",
                "-c",
                group,
                "--bus-option",
                "hop_limit=0",
                "--boards",
                str(len(NODES)),
                "--serial-base",
                str(SERIAL_BASE[host]),
                "--stream-rate",
                str(STREAM_RATE_SPS),
                "--exc-frequency",
                str(CARRIER_HZ),
                "--tick-ms",
                "10",
                "--no-truth",
                "--log-level",
                "WARNING",
            ]
            self.spawn(host, sim, f"sim-{host}")
            zcfg = shipped("service-client.json5", self._dir(f"service-{host}"), client_cfg[host])
            toml = h / f"service-{host}.toml"
            toml.write_text(
                "\n".join(
                    [
                        "[service]",
                        f'name = "svc-{host}"',
                        "[[can]]",
                        'interface = "udp_multicast"',
                        f'channel = "{group}"',
                        "[can.options]",
                        "hop_limit = 0",
                        "[stream]",
                        f"rate_sps = {STREAM_RATE_SPS}",
                        f"excitation_frequency_hz = {CARRIER_HZ}",
                        "[zenoh]",
                        f'config_file = "{zcfg}"',
                        "",
                    ]
                )
            )
            self.spawn(host, [str(BIN / "solenoid-service"), "--config", str(toml)], f"service-{host}")
        # The controller starts once both services have found their boards, so the time it takes
        # to see all 8 is discovery, not the services' start-up.
        for host in "ab":
            svc = self.proc(f"service-{host}")
            assert (
                wait_until(
                    lambda s=svc: s.output().count(" online") >= len(NODES) or s.p.poll() is not None,
                    STARTUP_BOUND_S,
                    0.5,
                )
                and svc.p.poll() is None
            ), self.logs()
        self.client_cfg = client_cfg
        self.agent = self.controller("c")

    def controller(self, host: str) -> Agent:
        cfg = shipped("controller-client.json5", self._dir(f"controller-{host}"), self.client_cfg[host])
        agent = Agent(self.site[host].argv(sys.executable, str(AGENT), str(cfg)), self.tmp / f"controller-{host}.log")
        self.procs.append(agent)
        return agent

    def _dir(self, name: str) -> Path:
        d = self.tmp / name
        d.mkdir(exist_ok=True)
        return d

    def spawn(self, host: str, argv: list[str], name: str) -> Proc:
        p = Proc(self.site[host].argv(*argv), self.tmp / f"{name}.log")
        p.name = name
        self.procs.append(p)
        return p

    def proc(self, name: str) -> Proc:
        return next(p for p in reversed(self.procs) if getattr(p, "name", None) == name)

    def start_router(self, host: str, cfg: Path) -> Proc:
        p = self.spawn(host, [sys.executable, str(ROUTER), str(cfg)], f"router-{host}")
        self.routers[host] = cfg
        assert wait_until(lambda: "ready" in p.output() or p.p.poll() is not None, 30), p.output()
        assert p.p.poll() is None, p.output()
        return p

    def logs(self) -> str:
        return "\n".join(f"--- {p.log_path.name}\n{p.output()[-2500:]}" for p in self.procs)

    def close(self) -> None:
        for p in reversed(self.procs):
            p.stop()
        self.site.close()


# Two layouts, the same services, controller and checks (the whole module is `long`, see pytestmark).
@pytest.fixture(scope="module", params=["per-host", "site"])
def rig(request, tmp_path_factory):
    r = Rig(request.param, tmp_path_factory.mktemp(request.param))
    try:
        r.start()
        yield r
    finally:
        r.close()


def report(request, title: str, text: str) -> None:
    print(f"\n[{title}] {text}")
    request.node.add_report_section("call", title, text)


def streams_at(agent: Agent, n_min: int, timeout_s: float = 60.0) -> tuple[dict, float]:
    """Wait until every board's STATE has reached ``agent`` ``n_min`` times from now; the stats and the wait."""
    t0 = time.time_ns()
    wait_until(lambda: all(agent.stats(t0).get(n, {}).get("count", 0) >= n_min for n in ALL_BOARDS), timeout_s, 0.25)
    t1 = time.time_ns()
    return agent.stats(t0, t1), (t1 - t0) / 1e9


def latency_ms(stats: dict, boards: list[str]) -> tuple[float, float]:
    """The median over ``boards`` of their STATE t_ns -> arrival p50 and p99, ms."""
    med = lambda k: round(sorted(stats[n][k] for n in boards)[len(boards) // 2] * 1e3, 1)  # noqa: E731
    return med("latency_p50_s"), med("latency_p99_s")


def test_controller_sees_and_commands_every_board(rig, request):
    got = rig.agent.ask(op="boards", n=8, timeout_s=DISCOVERY_BOUND_S + 5)
    assert got["ok"] and got["boards"] == ALL_BOARDS, (got, rig.logs())
    assert got["since_start_s"] < DISCOVERY_BOUND_S, got
    for name in ALL_BOARDS:
        info = rig.agent.ask(op="info", board=name)
        assert info["ok"] and f"sn{info['serial']}" == name, info
    # One STATE per carrier cycle: 250/s per board, so 500 take 2 s when the simulators keep time.
    stats, took_s = streams_at(rig.agent, 500)
    low = {n: s.get("count", 0) for n, s in stats.items() if s.get("count", 0) < 500}
    assert set(stats) == set(ALL_BOARDS) and not low, (stats, rig.logs())
    for board in (BOARDS["a"][0], BOARDS["b"][0]):
        r = rig.agent.ask(op="command", board=board, verb="current", fields={"current_a": 0.05})
        assert r["ok"] and r["sent"], r
        assert rig.agent.ask(op="command", board=board, verb="off")["ok"]
    # solenoid-monitor on C, with the shipped controller file, lists every board too.
    cfg = next((rig.tmp / "controller-c").glob("*.json5"))
    mon = rig.site["c"].run(
        str(BIN / "solenoid-monitor"),
        "--zenoh-config",
        str(cfg),
        "--json",
        "--duration",
        "4",
        timeout_s=60,
        check=False,
    )
    seen = {json.loads(line)["board"] for line in mon.stdout.splitlines() if line.startswith("{")}
    assert seen == set(ALL_BOARDS), (seen, mon.stdout[-2000:], mon.stderr[-2000:])
    # The same-host figure beside the cross-host one: a second controller on host A, at the same time.
    local = rig.controller("a")
    try:
        assert local.ask(op="boards", n=8, timeout_s=DISCOVERY_BOUND_S + 5)["ok"]
        t0 = time.time_ns()
        streams_at(local, 500)
        t1 = time.time_ns()
        at_a, at_c = local.stats(t0, t1), rig.agent.stats(t0, t1)
    finally:
        local.stop()
    report(
        request,
        f"{rig.topology} discovery",
        f"all 8 boards online {got['since_start_s']:.2f} s after the "
        f"controller started; 500 STATE from every board in {took_s:.2f} s; A's boards' STATE t_ns -> "
        f"arrival p50/p99 ms, median over boards: on host A {latency_ms(at_a, BOARDS['a'])}, on host C "
        f"{latency_ms(at_c, BOARDS['a'])} (B's boards on C {latency_ms(at_c, BOARDS['b'])})",
    )


def unaffected(rig: Rig, boards: list[str], start_ns: int, end_ns: int) -> dict[str, dict]:
    """Each board's rate and longest gap at C in [start, end) against the same span before it;
    the boards that fail the "unaffected" rule are marked ``"failed": True``."""
    during = rig.agent.stats(start_ns, end_ns)
    before = rig.agent.stats(2 * start_ns - end_ns, start_ns)
    out = {}
    for n in boards:
        d, b = during.get(n, {"count": 0}), before.get(n, {"count": 0})
        out[n] = {
            "rate_ratio": round(d["count"] / max(1, b["count"]), 2),
            "max_gap_s": round(d.get("max_gap_s", (end_ns - start_ns) / 1e9), 3),
        }
        # Over a span of a second or two, bursts make the rate noise: there only the gap counts.
        rate_counts = end_ns - start_ns >= UNAFFECTED_RATE_MIN_SPAN_S * 1e9
        out[n]["failed"] = (
            rate_counts and out[n]["rate_ratio"] < UNAFFECTED_RATE or out[n]["max_gap_s"] >= UNAFFECTED_GAP_S
        )
    return out


def lost_records(rig: Rig, start_ns: int, boards: list[str]) -> dict[str, tuple[int, int]]:
    """Per board, STATE records C missed (by seq) from ``start_ns`` to now, and over the same span
    just before it: on this loaded box records are dropped (congestion control DROP) with nothing cut."""
    now = time.time_ns()
    during, before = rig.agent.stats(start_ns, now), rig.agent.stats(2 * start_ns - now, start_ns)
    return {n: (during.get(n, {}).get("lost", 0), before.get(n, {}).get("lost", 0)) for n in boards}


def _resumed(rig: Rig, boards: list[str], since_ns: int) -> dict[str, float]:
    """Seconds from ``since_ns`` to each board's first STATE at C after it (missing: not yet)."""
    st = rig.agent.stats(since_ns)
    return {n: (st[n]["first_ns"] - since_ns) / 1e9 for n in boards if st.get(n, {}).get("count", 0) > 0}


SIM_LOG_TIME = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) .*node (\d+): watchdog_timeout", re.M)


def watchdog_trips(rig: Rig, host: str, node: int, start_ns: int, end_ns: int) -> int:
    """How often the simulator on ``host`` logged node ``node``'s watchdog turning its drive off in
    [start, end): the boards' ground truth, which the service never sees first-hand."""
    return sum(
        int(nd) == node and start_ns <= _log_ns(stamp) < end_ns
        for stamp, nd in SIM_LOG_TIME.findall(rig.proc(f"sim-{host}").output())
    )


SIM_LAG = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) .*simulation ([\d.]+) ms behind the wall clock", re.M)
WATCHDOG_MS = 500  # the service's default keepalive.board_watchdog_ms


def _log_ns(stamp: str) -> int:
    return int(datetime.strptime(stamp, "%Y-%m-%d %H:%M:%S,%f").timestamp() * 1e9)  # the log's local time


def sim_lag_ms(rig: Rig, host: str, start_ns: int) -> float:
    """The simulator's worst lag behind the wall clock it logged since ``start_ns``, ms. Its
    watchdog runs on board time: lagging by more than the watchdog's period, the time its log
    gives a trip no longer says whether the trip came while commands could not arrive."""
    lags = [float(ms) for stamp, ms in SIM_LAG.findall(rig.proc(f"sim-{host}").output()) if _log_ns(stamp) >= start_ns]
    return max(lags, default=0.0)


def test_router_killed_and_restarted(rig, request):
    host = "a" if rig.topology == "per-host" else "r"
    router = rig.proc(f"router-{host}")
    # A controller holds a drive on a board of A and one of B: where the router's loss cuts the
    # controller off, the board's own watchdog must turn the drive off.
    held = {"a": BOARDS["a"][0], "b": BOARDS["b"][0]}
    hold_ns = time.time_ns()
    for board in held.values():
        assert rig.agent.ask(op="hold", board=board, current_a=0.05)["ok"]
    killed_ns = time.time_ns()
    router.stop(signal.SIGKILL)
    cut_off = BOARDS["a"] if rig.topology == "per-host" else ALL_BOARDS
    # The kill must be seen to bite: no STATE from the cut-off boards for a second.
    assert wait_until(
        lambda: all(
            s.get("count", 0) == 0 for n, s in rig.agent.stats(time.time_ns() - 1_000_000_000).items() if n in cut_off
        ),
        15,
    ), rig.agent.stats(time.time_ns() - 1_000_000_000)
    restarted_ns = time.time_ns()
    rig.start_router(host, rig.routers[host])
    assert wait_until(lambda: len(_resumed(rig, ALL_BOARDS, restarted_ns)) == 8, RESUME_BOUND_S, 0.25), (
        rig.agent.stats(restarted_ns),
        rig.logs(),
    )
    resumed = _resumed(rig, ALL_BOARDS, restarted_ns)
    lost = lost_records(rig, hold_ns, ALL_BOARDS)
    if rig.topology == "per-host":
        # B's path to C (router B -> router C) never went through A's router.
        u = unaffected(rig, BOARDS["b"], killed_ns, restarted_ns)
        assert not any(v["failed"] for v in u.values()), u
    released_ns = time.time_ns()
    release = {h: rig.agent.ask(op="release", board=b) for h, b in held.items()}
    # Where the controller was cut off its drive stopped; where it was not, it held on.
    assert release["a"]["stopped_by"], release
    if rig.topology == "per-host":
        assert release["b"]["stopped_by"] is None, release
    else:
        assert release["b"]["stopped_by"], release
    # The boards' own side, from the simulators' logs, when they kept board time close enough to
    # the wall clock for a log's time to tell (sim_lag_ms); otherwise the report says it was not.
    lag = {h: sim_lag_ms(rig, h, hold_ns - 5 * 10**9) for h in "ab"}
    watchdog = {}
    for h in "ab":
        tripped_expected = h == "a" or rig.topology == "site"
        if lag[h] > WATCHDOG_MS / 2:
            watchdog[h] = f"not checked: simulator {lag[h]:.0f} ms behind"
        elif tripped_expected:
            # logged by another process: give the last lines a moment (a bound, not a sleep)
            assert wait_until(lambda h=h: watchdog_trips(rig, h, 1, killed_ns, released_ns) >= 1, 10), (
                release,
                rig.proc(f"sim-{h}").output()[-2000:],
            )
            watchdog[h] = "tripped while cut off"
        else:
            assert watchdog_trips(rig, h, 1, hold_ns, released_ns) == 0, rig.proc(f"sim-{h}").output()[-2000:]
            watchdog[h] = "held, no trip"
    r = rig.agent.ask(op="command", board=cut_off[-1], verb="current", fields={"current_a": 0.05})
    assert r["ok"], r
    assert rig.agent.ask(op="command", board=cut_off[-1], verb="off")["ok"]
    report(
        request,
        f"{rig.topology} router restart",
        f"router on host {host} down "
        f"{(restarted_ns - killed_ns) / 1e9:.1f} s; first STATE at C after the restart, s: "
        f"max {max(resumed[n] for n in cut_off):.2f} over {cut_off}; "
        f"records lost (outage, same span before) {lost}; held drives: {release}; "
        f"board watchdogs: {watchdog}",
    )


def test_link_cut_and_restored(rig, request):
    cut_ns = time.time_ns()
    rig.site.cut("b")
    time.sleep(CUT_S)  # the outage itself: long enough for Zenoh's lease to expire across the cut
    restored_ns = time.time_ns()
    rig.site.restore("b")
    during = rig.agent.stats(cut_ns, restored_ns)
    u = unaffected(rig, BOARDS["a"], cut_ns, restored_ns)
    assert not any(v["failed"] for v in u.values()), (u, rig.logs())
    gaps_a = {n: (v["max_gap_s"], v["rate_ratio"]) for n, v in u.items()}
    assert all(
        during.get(n, {}).get("count", 0) == 0 or during[n]["last_ns"] < cut_ns + 2 * 10**9 for n in BOARDS["b"]
    ), during
    assert wait_until(lambda: len(_resumed(rig, BOARDS["b"], restored_ns)) == 4, RESUME_BOUND_S, 0.25), (
        rig.agent.stats(restored_ns),
        rig.logs(),
    )
    resumed = _resumed(rig, BOARDS["b"], restored_ns)
    lost = lost_records(rig, cut_ns, ALL_BOARDS)
    report(
        request,
        f"{rig.topology} link cut",
        f"host b cut {CUT_S:g} s; A's boards at C (longest gap s, rate vs before) {gaps_a}; "
        f"B's first STATE at C after the restore, s: max {max(resumed.values()):.2f}; "
        f"records lost (outage, same span before) {lost}",
    )
