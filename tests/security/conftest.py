"""The secured topologies, as processes, with a simulated board on udp_multicast CAN:

- "router": a Zenoh router with deploy/zenoh/router-secure.json5 and the real solenoid-service
  as its authenticated client (service-secure.json5), as docker/compose.yaml lays it out;
- "peer": the service as the meeting point itself (service-peer-secure.json5), clients
  connecting to it directly.

Everything is on 127.0.0.1 inside the private network namespace of ``make test`` (CAN hop limit
0, Zenoh multicast scouting off); ports are free ones chosen by the kernel. The shipped files in
deploy/zenoh/ are used as they are, with only the certificate directory and the port replaced
(each replacement is asserted, so a change of the shipped files' shape fails here, not
silently). The router is a router-mode session of the Python binding (zenoh_router.py): the
official zenohd image cannot run here. The simulator's ground truth comes over a separate,
plain loopback session of its own: it is the test's view of the coil, not part of the secured
topology. Every process is stopped by the fixture that started it, by PID.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh

from solenoid_protocol import payloads as pl
from solenoid_protocol.zenoh_config import loopback_config

REPO = Path(__file__).resolve().parents[2]
SECURE = REPO / "deploy" / "zenoh"
BIN = Path(sys.executable).parent
sys.path.insert(0, str(REPO / "tools"))
from make_certs import make_all  # noqa: E402  (tools/ is not a package)

BOARD = "sn100001"
SHIPPED_CERTS = "/etc/solenoid/certs/"
SHIPPED_ENDPOINT = "tls/127.0.0.1:7447"
_group = [0]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def new_group() -> str:
    # apart from tests/e2e's 239.74.163.x, in case both run in one namespace
    _group[0] += 1
    return f"239.74.164.{_group[0]}"


def secure_config(name: str, certs: Path, port: int, out: Path, *, identity: str | None = None) -> Path:
    """deploy/zenoh/<name>-secure.json5 with this test's certificates and port; ``identity`` swaps
    the client certificate (e.g. a viewer's file carrying the rogue's certificate)."""
    text = (SECURE / f"{name}-secure.json5").read_text()
    assert SHIPPED_CERTS in text and SHIPPED_ENDPOINT in text, f"{name}-secure.json5 changed shape"
    if identity is not None:
        assert f"{SHIPPED_CERTS}{name}.pem" in text
        text = text.replace(f"{SHIPPED_CERTS}{name}.", f"{SHIPPED_CERTS}{identity}.")
    text = text.replace(SHIPPED_CERTS, f"{certs}/").replace(SHIPPED_ENDPOINT, f"tls/127.0.0.1:{port}")
    path = out / f"{name}-as-{identity or name}-{port}.json5"
    path.write_text(text)
    return path


def client_config(name: str, certs: Path, port: int, out: Path, *, identity: str | None = None) -> zenoh.Config:
    return zenoh.Config.from_file(str(secure_config(name, certs, port, out, identity=identity)))


class Proc:
    def __init__(self, args: list[str], log: Path, env: dict | None = None):
        self.log_path = log
        self._fh = open(log, "w")
        self.p = subprocess.Popen(args, stdout=self._fh, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})})

    def output(self) -> str:
        if not self._fh.closed:
            self._fh.flush()
        return self.log_path.read_text()

    def wait_for(self, text: str, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in self.output():
                return True
            if self.p.poll() is not None:
                return text in self.output()
            time.sleep(0.05)  # polling a log file: there is nothing to wait on
        return False

    def stop(self, timeout_s: float = 10.0) -> int | None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        self._fh.close()
        return self.p.returncode


@dataclass(repr=False)
class Watch:
    """What one session receives: STATE, board health, liveliness, and (truth session) ground truth."""

    session: zenoh.Session
    states: list = field(default_factory=list)  # (key, StateRecord)
    health: list = field(default_factory=list)  # board health dicts
    alive: list = field(default_factory=list)  # (key, kind)
    truth: list = field(default_factory=list)  # TruthBlock
    cond: threading.Condition = field(default_factory=threading.Condition)

    def subscribe(self) -> Watch:
        self._subs = [
            self.session.declare_subscriber("solenoid/*/state", self._on_state),
            self.session.declare_subscriber("solenoid/*/health", self._on_health),
            self.session.liveliness().declare_subscriber("solenoid/*/alive", self._on_alive, history=True),
        ]
        return self

    def subscribe_truth(self) -> Watch:
        self._subs = [self.session.declare_subscriber("solenoid-truth/*/truth", self._on_truth)]
        return self

    def _add(self, what: list, item) -> None:
        with self.cond:
            what.append(item)
            self.cond.notify_all()

    def _on_state(self, s):
        try:
            self._add(self.states, (str(s.key_expr), pl.decode_state(s.payload.to_bytes())))
        except Exception:  # a malformed payload is itself something a test may look for
            self._add(self.states, (str(s.key_expr), None))

    def _on_health(self, s):
        self._add(self.health, pl.decode_json(s.payload.to_bytes()))

    def _on_alive(self, s):
        self._add(self.alive, (str(s.key_expr), s.kind))

    def _on_truth(self, s):
        self._add(self.truth, pl.decode_truth(s.payload.to_bytes()))

    def wait(self, pred, timeout_s: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: pred(self), timeout_s)

    def __repr__(self) -> str:
        # pytest prints a failing test's arguments: the whole record lists would take minutes
        return (
            f"Watch({len(self.states)} states, {len(self.health)} health, {len(self.alive)} alive, "
            f"{len(self.truth)} truth blocks)"
        )

    def close(self) -> None:
        for s in getattr(self, "_subs", []):
            s.undeclare()
        self.session.close()


@dataclass(repr=False)
class SecureRig:
    tmp: Path
    certs: Path
    port: int
    truth_port: int
    topology: str
    router: Proc | None
    sim: Proc
    service: Proc
    watches: list = field(default_factory=list)

    def open(self, name: str, *, identity: str | None = None) -> zenoh.Session:
        """A client session from deploy/zenoh/<name>-secure.json5 (with another certificate if ``identity``)."""
        return zenoh.open(client_config(name, self.certs, self.port, self.tmp, identity=identity))

    def watch(self, name: str, *, identity: str | None = None) -> Watch:
        w = Watch(self.open(name, identity=identity)).subscribe()
        self.watches.append(w)
        return w

    def truth(self) -> Watch:
        w = Watch(zenoh.open(loopback_config(connect=[f"tcp/127.0.0.1:{self.truth_port}"]))).subscribe_truth()
        self.watches.append(w)
        return w

    def __repr__(self) -> str:
        return f"SecureRig({self.topology}, port {self.port}, {len(self.watches)} watches)"

    def logs(self) -> str:
        return "\n".join(
            f"--- {p.log_path.name}\n{p.output()[-3000:]}"
            for p in (self.router, self.sim, self.service)
            if p is not None
        )


@pytest.fixture(scope="session")
def certs(tmp_path_factory) -> Path:
    return make_all(tmp_path_factory.mktemp("certs"), days=2)


@pytest.fixture(scope="module", params=["router", "peer"])
def secure_rig(request, tmp_path_factory, certs):
    """Clients reach the service through a secured router, or the secured service directly."""
    topology = request.param
    tmp = tmp_path_factory.mktemp(f"secure-{topology}")
    port, truth_port, group = free_port(), free_port(), new_group()
    procs: list[Proc] = []
    rig = None
    try:
        router = None
        if topology == "router":
            router = Proc(
                [
                    sys.executable,
                    str(Path(__file__).with_name("zenoh_router.py")),
                    str(secure_config("router", certs, port, tmp)),
                ],
                tmp / "router.log",
            )
            procs.append(router)
            assert router.wait_for("ready", 30), router.output()
        service_zenoh = secure_config("service" if topology == "router" else "service-peer", certs, port, tmp)
        sim = Proc(
            [
                str(BIN / "solenoid-sim"),
                "-i",
                "udp_multicast",
                "-c",
                group,
                "--bus-option",
                "hop_limit=0",
                "--nodes",
                "1",
                "--scenario",
                "free",
                "--zenoh-listen",
                f"tcp/127.0.0.1:{truth_port}",
                "--log-level",
                "WARNING",
            ],
            tmp / "sim.log",
        )
        procs.append(sim)
        svc_toml = tmp / "service.toml"
        svc_toml.write_text(
            "\n".join(
                [
                    "[service]",
                    'name = "secure"',
                    "[[can]]",
                    'interface = "udp_multicast"',
                    f'channel = "{group}"',
                    "[can.options]",
                    "hop_limit = 0",
                    "[zenoh]",
                    f'config_file = "{service_zenoh}"',
                    # a drive set by a command stays until the next one: an effect of a command is then visible
                    "[keepalive]",
                    'mode = "always"',
                    "",
                ]
            )
        )
        service = Proc([str(BIN / "solenoid-service"), "--config", str(svc_toml)], tmp / "service.log")
        procs.append(service)
        # In the peer layout the service is what clients connect to: it listens once it logs
        # "started" (after compiling its estimator kernels on a first run).
        assert service.wait_for(" started: ", 180), service.output()
        rig = SecureRig(tmp, certs, port, truth_port, topology, router, sim, service)
        yield rig
    finally:
        for w in rig.watches if rig else []:
            w.close()
        for p in reversed(procs):
            p.stop()
