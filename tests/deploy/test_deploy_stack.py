"""`docker compose up`, without Docker: the four compose services run as the processes their
containers would run (the argv compose.yaml and the Dockerfile give them), inside the test network
namespace. Only the CAN bus differs: vcan0 becomes python-can's udp_multicast, since this kernel may
have no vcan. Both images' health probes must pass, and the monitor must see the simulated board's
estimates arrive through the router."""

from __future__ import annotations

import json
import select
import signal
import subprocess
import time
from pathlib import Path

import pytest
import zenoh
from deploytools import (
    CAN_GROUP,
    ROUTER_CONFIG,
    VENV_BIN,
    cli_path,
    compose,
    docker_config_on_udp_multicast,
    effective_argv,
    healthcheck,
    with_timeout,
)

STARTUP_S = 60.0


def on_udp_multicast(argv: list[str]) -> list[str]:
    out = list(argv)
    out[out.index("--interface") + 1] = "udp_multicast"
    out[out.index("--channel") + 1] = CAN_GROUP
    return out


def spawn(argv: list[str], **kwargs) -> subprocess.Popen:
    cli_path(argv[0])
    return subprocess.Popen(
        [str(VENV_BIN / argv[0])] + argv[1:], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kwargs
    )


def read_json_lines_until(proc: subprocess.Popen, accept, timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    seen = []
    while (left := deadline - time.monotonic()) > 0:
        ready, _, _ = select.select([proc.stdout], [], [], left)
        if not ready:
            break
        line = proc.stdout.readline()
        if not line:
            break  # the monitor exited
        seen.append(line.rstrip())
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if accept(row):
            return row
    pytest.fail(f"the monitor never showed an online board with estimates flowing; its output: {seen[-20:]}")


@pytest.mark.slow
def test_compose_stack_runs_end_to_end(tmp_path):
    services = compose()["services"]
    sim_argv = on_udp_multicast(effective_argv("sim"))
    service_argv = effective_argv("service")
    config_in_container = service_argv[service_argv.index("--config") + 1]
    assert any(v.endswith(":" + config_in_container + ":ro") for v in services["service"]["volumes"])
    service_argv[service_argv.index("--config") + 1] = str(docker_config_on_udp_multicast(tmp_path))
    monitor_argv = effective_argv("monitor") + ["--json"]  # a line per board instead of the TUI

    serial_base = 100000  # solenoid-sim's default --serial-base; node 1 -> sn100001
    procs: list[subprocess.Popen] = []
    with zenoh.open(zenoh.Config.from_file(str(ROUTER_CONFIG))):
        try:
            procs.append(spawn(sim_argv))
            procs.append(spawn(service_argv))
            for image in ("sim", "service"):
                argv, env, docker_timeout_s = healthcheck(image)
                if image == "sim":
                    env.update(CAN_INTERFACE="udp_multicast", CAN_CHANNEL=CAN_GROUP)
                probe = subprocess.run(
                    with_timeout(argv, STARTUP_S),
                    env=env,
                    capture_output=True,
                    text=True,
                    timeout=STARTUP_S + docker_timeout_s,
                )
                assert probe.returncode == 0, f"{image} probe: {probe.stdout}{probe.stderr}"
            monitor = spawn(monitor_argv)
            procs.append(monitor)
            read_json_lines_until(
                monitor,
                lambda r: (
                    r.get("board") == f"sn{serial_base + 1}"
                    and r.get("online")
                    and (r.get("estimates") or 0) > 0
                    and (r.get("rate_hz") or 0) > 0
                ),
                STARTUP_S,
            )
            for proc in procs:
                assert proc.poll() is None, f"{proc.args[0]} exited {proc.returncode}"
        finally:
            for proc in reversed(procs):
                proc.terminate()
            outputs = {Path(p.args[0]).name: (p.wait(15), p.stdout.read()) for p in procs}
    for name, (code, output) in outputs.items():
        # docker stop sends SIGTERM: the sim and the service turn the drives off and exit 0; the
        # monitor holds nothing and may simply die of it.
        clean = (0, -signal.SIGTERM) if name == "solenoid-monitor" else (0,)
        assert code in clean and "Traceback" not in output, f"{name} exited {code}:\n{output[-3000:]}"
