"""Hosts for multi-host tests: network namespaces joined by veth pairs to one bridge.

A :class:`Site` builds N "hosts" inside the namespace the test already runs in, which must be a
private one (``tools/in-netns``, as ``make test`` does): each host is an ``unshare --net`` holder
process (``tools/netns_setup.py`` brings its ``lo`` up with a multicast route, so a host's own
udp_multicast CAN bus stays on its ``lo``), one end of a veth pair moved into it by the holder's
PID as ``eth0`` with a private address (``10.77.0.<i+1>/24``), the other end on a bridge in the
parent namespace. Commands run in a host by ``nsenter --net=/proc/<pid>/ns/net``; a host's link is
cut and restored by bringing its bridge-side veth down and up (a pulled cable: the host sees
NO-CARRIER, nothing it sent or was sent crosses). :meth:`Site.close` kills the holders by PID and
deletes the bridge; the veths go with their namespaces.

Every ``ip`` command runs either in the parent namespace, which :func:`require_private_netns`
checks is not the machine's own, or in a host namespace this module created: no packet can leave
the test's namespaces and the machine's real network is never touched.
"""

from __future__ import annotations

import itertools
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
NETNS_SETUP = REPO / "tools" / "netns_setup.py"
DEFAULT_SUBNET = "10.77.0"  # private (RFC 1918) and only ever inside the test's namespaces
_site_ids = itertools.count(1)


class HostsError(RuntimeError):
    """The harness could not build, drive or tear down its namespaces."""


def _netns_id(pid: int | str) -> str:
    return os.readlink(f"/proc/{pid}/ns/net")


def require_private_netns() -> None:
    """Raise unless this process is outside the machine's own network namespace (PID 1's).

    Without privilege over PID 1 (``tools/in-netns`` as a normal user runs in a user namespace)
    the link is unreadable, and then no ``ip`` command here could change the real namespace either.
    """
    try:
        ours, init = _netns_id("self"), _netns_id(1)
    except PermissionError:
        return
    if ours == init:
        raise HostsError(
            "refusing to create links in the machine's own network namespace: "
            "run under tools/in-netns (as `make test` does)"
        )


def missing_tools() -> list[str]:
    """The programs a Site needs that this machine lacks (a test skips, naming them)."""
    return [t for t in ("ip", "unshare", "nsenter") if shutil.which(t) is None]


def _run(argv: list[str], timeout_s: float = 10.0) -> subprocess.CompletedProcess:
    r = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s)
    if r.returncode != 0:
        raise HostsError(f"{' '.join(argv)}: exit {r.returncode}: {r.stderr.strip() or r.stdout.strip()}")
    return r


@dataclass
class Host:
    """One host: a network namespace held open by ``holder``, reachable at ``addr``."""

    name: str
    addr: str
    veth: str  # the bridge-side end, in the parent namespace
    holder: subprocess.Popen

    @property
    def pid(self) -> int:
        return self.holder.pid

    @property
    def netns(self) -> str:
        return f"/proc/{self.pid}/ns/net"

    def argv(self, *cmd: str) -> list[str]:
        """``cmd`` as run in this host: nsenter execs it, so a Popen's PID is the program's own."""
        return ["nsenter", f"--net={self.netns}", "--", *cmd]

    def run(self, *cmd: str, timeout_s: float = 10.0, check: bool = True) -> subprocess.CompletedProcess:
        if check:
            return _run(self.argv(*cmd), timeout_s)
        return subprocess.run(self.argv(*cmd), capture_output=True, text=True, timeout=timeout_s)

    def popen(self, cmd: list[str], **kwargs) -> subprocess.Popen:
        return subprocess.Popen(self.argv(*cmd), **kwargs)


class Site:
    """N hosts on one bridge. Use as a context manager (``with Site(["a", "b"]) as site:``)."""

    def __init__(self, names: list[str], subnet: str = DEFAULT_SUBNET, start_timeout_s: float = 10.0) -> None:
        if not names or len(set(names)) != len(names) or len(names) > 200:
            raise ValueError(f"names: expected 1..200 distinct host names, got {names!r}")
        self.names = list(names)
        self.subnet = subnet
        self.start_timeout_s = start_timeout_s
        sid = next(_site_ids)
        # Interface names are at most 15 characters and unique in the parent namespace.
        self.bridge = f"mh{os.getpid() % 10000}b{sid}"
        self._veth_prefix = f"mh{os.getpid() % 10000}s{sid}h"
        self.hosts: dict[str, Host] = {}

    def __getitem__(self, name: str) -> Host:
        return self.hosts[name]

    def __enter__(self) -> Site:
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        require_private_netns()
        _run(["ip", "link", "add", self.bridge, "type", "bridge"])
        _run(["ip", "link", "set", self.bridge, "up"])
        for i, name in enumerate(self.names):
            self._add_host(i, name)

    def _add_host(self, i: int, name: str) -> None:
        # The holder unshares, brings its lo up (netns_setup.py), then execs sleep: once its
        # command line is "sleep", the namespace is ready for the veth.
        holder = subprocess.Popen(
            ["unshare", "--net", "--", sys.executable, str(NETNS_SETUP), "sleep", "infinity"],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        host = Host(name, f"{self.subnet}.{i + 1}", f"{self._veth_prefix}{i}", holder)
        self.hosts[name] = host
        deadline = time.monotonic() + self.start_timeout_s
        while True:
            if holder.poll() is not None:
                raise HostsError(
                    f"host {name}: namespace holder exited {holder.returncode}: "
                    f"{holder.stderr.read().decode(errors='replace') if holder.stderr else ''}"
                )
            try:
                if Path(f"/proc/{holder.pid}/cmdline").read_bytes().startswith(b"sleep\0"):
                    break
            except FileNotFoundError:
                pass
            if time.monotonic() > deadline:
                raise HostsError(f"host {name}: namespace not ready within {self.start_timeout_s:g} s")
            time.sleep(0.01)  # polling /proc: a holder has nothing to signal readiness with
        _run(["ip", "link", "add", host.veth, "type", "veth", "peer", "name", "eth0", "netns", str(holder.pid)])
        _run(["ip", "link", "set", host.veth, "master", self.bridge])
        _run(["ip", "link", "set", host.veth, "up"])
        host.run("ip", "addr", "add", f"{host.addr}/24", "dev", "eth0")
        host.run("ip", "link", "set", "eth0", "up")

    def cut(self, name: str) -> None:
        """Pull host ``name``'s cable: its bridge-side veth down."""
        _run(["ip", "link", "set", self.hosts[name].veth, "down"])

    def restore(self, name: str) -> None:
        _run(["ip", "link", "set", self.hosts[name].veth, "up"])

    def close(self) -> None:
        """Kill every holder by PID and delete the bridge. Idempotent; processes a test started in a
        host are the test's to stop (a namespace lives on while a process is still in it)."""
        for host in self.hosts.values():
            if host.holder.poll() is None:
                host.holder.send_signal(signal.SIGTERM)
                try:
                    host.holder.wait(5)
                except subprocess.TimeoutExpired:
                    host.holder.kill()
                    host.holder.wait(5)
            if host.holder.stderr:
                host.holder.stderr.close()
        self.hosts.clear()
        if self.has_link(self.bridge):
            _run(["ip", "link", "del", self.bridge])

    @staticmethod
    def has_link(name: str) -> bool:
        """Whether this namespace has link ``name`` (not /sys/class/net: sysfs shows the namespace
        it was mounted in, the machine's own)."""
        return subprocess.run(["ip", "link", "show", "dev", name], capture_output=True, timeout=10).returncode == 0
