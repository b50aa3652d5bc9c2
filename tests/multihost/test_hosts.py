"""The multi-host harness itself: hosts reach each other over the bridge, a cut link stops that,
a restored one resumes it, and nothing is left behind.

Two hosts, a TCP echo server on one and a client on the other (plain sockets: this tests the
network the Zenoh tests stand on, not Zenoh).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import pytest

from .hosts import HostsError, Site, missing_tools, require_private_netns

pytestmark = pytest.mark.skipif(bool(missing_tools()), reason=f"needs {missing_tools()}")

PORT = 7600
SERVER = f"""
import socket
s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind(("0.0.0.0", {PORT})); s.listen(8); print("ready", flush=True)
while True:
    c, _ = s.accept()
    c.sendall(c.recv(64).upper()); c.close()
"""
CLIENT = f"""
import socket, sys
try:
    with socket.create_connection((sys.argv[1], {PORT}), timeout=1.5) as c:
        c.sendall(b"ping"); print(c.recv(64).decode())
except OSError as err:
    print("failed:", type(err).__name__, err); sys.exit(1)
"""


def ping(site: Site, src: str, dst: str) -> tuple[bool, str]:
    r = site[src].run(sys.executable, "-c", CLIENT, site[dst].addr, timeout_s=10, check=False)
    return r.returncode == 0 and r.stdout.strip() == "PING", (r.stdout + r.stderr).strip()


def wait_until(pred, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.1)
    return bool(pred())


@pytest.fixture
def site():
    with Site(["a", "b"]) as s:
        yield s


def test_refuses_the_machines_own_namespace():
    # Under tools/in-netns this passes silently; the check itself is what keeps links off the real
    # namespace, so it must not raise here and must compare something real.
    require_private_netns()
    assert os.readlink("/proc/self/ns/net").startswith("net:[")


def test_hosts_are_separate_namespaces_with_their_address(site):
    ns = {n: os.readlink(h.netns) for n, h in site.hosts.items()}
    assert len(set(ns.values()) | {os.readlink("/proc/self/ns/net")}) == 3
    out = site["b"].run("ip", "-o", "-4", "addr", "show").stdout
    assert f"{site['b'].addr}/24" in out and "127.0.0.1/8" in out
    # A host's only ways out are lo and its eth0: nothing routes past the bridge.
    links = site["a"].run("ip", "-o", "link", "show").stdout
    assert sorted(line.split(":")[1].strip().split("@")[0] for line in links.splitlines()) == ["eth0", "lo"]


def test_tcp_across_the_bridge_and_a_cut_link(site, tmp_path: Path):
    log = open(tmp_path / "server.log", "w+")
    server = site["b"].popen([sys.executable, "-u", "-c", SERVER], stdout=log, stderr=log)
    try:
        assert wait_until(lambda: "ready" in Path(log.name).read_text(), 10), Path(log.name).read_text()
        ok, out = ping(site, "a", "b")
        assert ok, out
        site.cut("b")
        ok, out = ping(site, "a", "b")
        assert not ok and "failed" in out, out
        site.restore("b")
        # A bridge without STP forwards as soon as the port is up; the bound covers a busy box.
        assert wait_until(lambda: ping(site, "a", "b")[0], 15), ping(site, "a", "b")[1]
    finally:
        server.kill()
        server.wait(5)
        log.close()


def test_close_leaves_nothing():
    s = Site(["x", "y", "z"])
    with s:
        holders = [h.holder for h in s.hosts.values()]
        bridge = s.bridge
        assert s.has_link(bridge) and all(p.poll() is None for p in holders)
    assert not Site.has_link(bridge)
    assert all(p.returncode is not None for p in holders)  # killed and reaped: their namespaces are gone


def test_bad_names_are_refused():
    with pytest.raises(ValueError, match="distinct"):
        Site(["a", "a"])
    assert issubclass(HostsError, RuntimeError)
