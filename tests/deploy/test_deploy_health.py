"""The images' health probes (docker/healthcheck.py) and the daemon contract the systemd unit
relies on, run for real inside the test network namespace: a Zenoh router from
docker/zenoh-router.json5, the service on a udp_multicast CAN bus, a notify socket in place of
systemd. The probes run exactly as the Dockerfile's HEALTHCHECK states, with the image's ENV."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import threading
import time

import pytest
import zenoh
from deploytools import (
    CAN_GROUP,
    DOCKER,
    ROUTER_CONFIG,
    SYSTEMD,
    cli_path,
    docker_config_on_udp_multicast,
    healthcheck,
    read_unit,
    unit_value,
    with_timeout,
)


@pytest.fixture
def router():
    with zenoh.open(zenoh.Config.from_file(str(ROUTER_CONFIG))) as session:
        yield session


# ------------------------------------------------------------------ the router's config
def test_router_config_is_loopback_only_without_scouting():
    conf = zenoh.Config.from_file(str(ROUTER_CONFIG))
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_service_config_reaches_the_router(router):
    """docker/service.toml's [zenoh], through the service's own loader, meets the router."""
    from solenoid_service.config import load_config

    router.declare_queryable("solenoid/deploy-test", lambda q: q.reply(q.key_expr, b"pong"))
    with zenoh.open(load_config(DOCKER / "service.toml").zenoh.to_zenoh()) as client:
        replies = [r.ok.payload.to_bytes() for r in client.get("solenoid/deploy-test", timeout=5) if r.ok is not None]
    assert replies == [b"pong"]


# ------------------------------------------------------------------ zenoh probe (service image)
def test_zenoh_probe_sees_a_published_health_record(router):
    argv, env, _ = healthcheck("service")
    key = env["SOLENOID_HEALTH_KEY"]
    matched = threading.Event()
    pub = router.declare_publisher(key)
    listener = pub.declare_matching_listener(lambda status: status.matching and matched.set())
    proc = subprocess.Popen(with_timeout(argv, 10), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert matched.wait(10), "the probe never subscribed to the health key"
        pub.put(json.dumps({"status": "ok"}))
        out, err = proc.communicate(timeout=15)
    finally:
        proc.kill()
        listener.undeclare()
    assert proc.returncode == 0, out + err


def test_zenoh_probe_accepts_a_query_reply(router):
    argv, env, _ = healthcheck("service")
    key = env["SOLENOID_HEALTH_KEY"]
    router.declare_queryable(key, lambda q: q.reply(key, json.dumps({"status": "ok"})))
    proc = subprocess.run(with_timeout(argv, 5), env=env, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_zenoh_probe_fails_when_nothing_is_published(router):
    argv, env, _ = healthcheck("service")
    proc = subprocess.run(with_timeout(argv, 0.5), env=env, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 1 and "unhealthy" in proc.stderr, proc.stdout + proc.stderr


def test_zenoh_probe_fails_without_a_router():
    argv, env, _ = healthcheck("service")
    proc = subprocess.run(with_timeout(argv, 0.5), env=env, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 1 and "cannot reach" in proc.stderr, proc.stdout + proc.stderr


# ------------------------------------------------------------------ CAN probe (simulator image)
def run_can_probe(frame_id: int, data: bytes, timeout_s: float) -> subprocess.CompletedProcess:
    import can

    argv, env, _ = healthcheck("sim")
    env.update(CAN_INTERFACE="udp_multicast", CAN_CHANNEL=CAN_GROUP)
    proc = subprocess.Popen(
        with_timeout(argv, timeout_s), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        # The probe says when its bus is open; one frame after that must reach it.
        assert "waiting" in proc.stdout.readline()
        with can.Bus(interface="udp_multicast", channel=CAN_GROUP, fd=True) as bus:
            bus.send(
                can.Message(arbitration_id=frame_id, data=data, is_fd=True, bitrate_switch=True, is_extended_id=False)
            )
            out, err = proc.communicate(timeout=timeout_s + 15)
    finally:
        proc.kill()
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


def test_can_probe_sees_a_board_frame():
    import numpy as np

    from solenoid_protocol import codec

    codes = np.zeros(codec.SAMPLES_PER_FRAME, dtype=np.uint16)
    data = codec.encode_samples(0, 0, codes, codes)
    proc = run_can_probe(codec.make_arbitration_id(codec.MessageType.SAMPLES, 1), data, 10)
    assert proc.returncode == 0, proc.stdout + proc.stderr


@pytest.mark.slow
def test_can_probe_ignores_host_commands():
    """The service's keep-alives are on the same bus: they are no sign of a live board."""
    from solenoid_protocol import codec

    arb_id, data = codec.encode(codec.KeepAlive(keepalive_counter=1), 1)
    proc = run_can_probe(arb_id, data, 1)
    assert proc.returncode == 1, proc.stdout + proc.stderr


# ------------------------------------------------------------------ the real service
def seconds(value: str) -> float:
    m = re.fullmatch(r"(\d+(?:\.\d+)?)(ms|s|min)?", value)
    return float(m.group(1)) * {"ms": 1e-3, "s": 1.0, "min": 60.0, None: 1.0}[m.group(2)]


def recv_until(sock: socket.socket, wanted: str, timeout_s: float, proc: subprocess.Popen) -> list[str]:
    """Notify datagrams until ``wanted``; fails at once if the daemon exits first."""
    deadline = time.monotonic() + timeout_s
    seen: list[str] = []
    while (left := deadline - time.monotonic()) > 0:
        sock.settimeout(min(left, 0.5))
        try:
            lines = sock.recv(4096).decode().splitlines()
        except TimeoutError:
            lines = None
        if lines is None:
            if proc.poll() is not None and wanted != "STOPPING=1":
                pytest.fail(
                    f"solenoid-service exited {proc.returncode} before {wanted}:\n{proc.communicate()[0][-4000:]}"
                )
            continue
        seen += lines
        if wanted in lines:
            return seen
    pytest.fail(f"no {wanted} within {timeout_s} s; got {len(seen)} other line(s): {sorted(set(seen))}")


UNIT = read_unit(SYSTEMD / "solenoid-service.service")
WATCHDOG_S = seconds(unit_value(UNIT, "Service", "WatchdogSec"))
START_S = 30.0  # health probes: the unit waits for readiness without a limit (TimeoutStartSec=infinity)
STOP_S = seconds(unit_value(UNIT, "Service", "TimeoutStopSec"))


@pytest.mark.slow
def test_service_passes_the_image_healthcheck(router, tmp_path):
    """The service image's HEALTHCHECK, as Docker runs it, against the real service (no board
    on the bus: the service is healthy while it runs, whether boards are online or not)."""
    proc = subprocess.Popen(
        [str(cli_path("solenoid-service")), "--config", str(docker_config_on_udp_multicast(tmp_path))],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        argv, probe_env, docker_timeout_s = healthcheck("service")
        # Docker allows --start-period before a failing probe counts; the service is up well within.
        probe = subprocess.run(
            with_timeout(argv, START_S),
            env=probe_env,
            capture_output=True,
            text=True,
            timeout=START_S + docker_timeout_s,
        )
        assert probe.returncode == 0, probe.stdout + probe.stderr
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(STOP_S) == 0
    finally:
        proc.kill()
        output = proc.communicate()[0]
    assert "Traceback" not in output, output


@pytest.mark.slow
def test_service_keeps_the_units_notify_contract_on_an_idle_bus(tmp_path):
    """solenoid-service.service: Type=notify, TimeoutStartSec=infinity, WatchdogSec, TimeoutStopSec.
    With no board powered the service is not ready (READY=1 means estimates are being published)
    and must not feed the watchdog (nothing moves), which is why the unit waits for readiness
    without a start timeout; SIGTERM must still bring STOPPING=1 and a clean exit within
    TimeoutStopSec. (tests/e2e/test_systemd_notify.py checks the sequence with a board.)"""
    unit = (SYSTEMD / "solenoid-service.service").read_text()
    assert "TimeoutStartSec=infinity" in unit and "Type=notify" in unit
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify"))
    notify.settimeout(0.2)
    env = {**os.environ, "NOTIFY_SOCKET": str(tmp_path / "notify"), "WATCHDOG_USEC": str(int(WATCHDOG_S * 1e6))}
    config = docker_config_on_udp_multicast(tmp_path)
    # The unit's own Zenoh set-up needs no router: a peer listening on loopback (the example's).
    config.write_text(config.read_text().split("[zenoh]")[0])
    proc = subprocess.Popen(
        [str(cli_path("solenoid-service")), "--config", str(config)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        seen = []
        deadline = time.monotonic() + 2 * WATCHDOG_S
        while time.monotonic() < deadline:
            try:
                seen.append(notify.recv(4096).decode())
            except TimeoutError:
                pass
        assert not any("READY=1" in m or "WATCHDOG=1" in m for m in seen), seen
        proc.send_signal(signal.SIGTERM)
        recv_until(notify, "STOPPING=1", STOP_S, proc)
        assert proc.wait(STOP_S) == 0
    finally:
        proc.kill()
        output = proc.stdout.read() if proc.stdout and not proc.stdout.closed else ""
        proc.wait()
        notify.close()
    assert "Traceback" not in output, output
