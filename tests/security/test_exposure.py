"""The start-up warning: a Zenoh session that unauthenticated nodes can reach is reported once.

The check reads a real ``zenoh.Config`` (built as the service builds it, or from the shipped
secure files), so Zenoh's own defaults are what is judged: a peer without ``listen`` listens on
every interface, and multicast scouting is on unless turned off.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import pytest
import zenoh

from solenoid_service.config import ZenohConfig
from solenoid_service.runtime.exposure import exposure, is_loopback_endpoint, warn_if_exposed

REPO = Path(__file__).resolve().parents[2]
SECURE = REPO / "deploy" / "zenoh"


def json5_config(obj: dict) -> zenoh.Config:
    return zenoh.Config.from_json5(json.dumps(obj))


@pytest.mark.parametrize(
    "endpoint, loopback",
    [
        ("tcp/127.0.0.1:7447", True),
        ("tcp/127.3.4.5:7447", True),
        ("tls/localhost:7447", True),
        ("tcp/[::1]:7447", True),
        ("udp/127.0.0.1:7447#rel=0", True),
        ("unixsock-stream/tmp/z.sock", True),
        ("tcp/0.0.0.0:7447", False),
        ("tcp/[::]:0", False),
        ("tcp/192.168.1.20:7447", False),
        ("tls/router.example.org:7447", False),
        ("quic/[fe80::1%eth0]:7447", False),
    ],
)
def test_loopback_endpoints(endpoint, loopback):
    assert is_loopback_endpoint(endpoint) is loopback


def test_the_loopback_default_is_not_exposed():
    assert exposure(ZenohConfig().to_zenoh(env={})) == []


def test_plain_tcp_beyond_loopback_is_exposed():
    reasons = exposure(ZenohConfig(listen=("tcp/127.0.0.1:7447", "tcp/0.0.0.0:7447")).to_zenoh(env={}))
    assert len(reasons) == 1 and "tcp/0.0.0.0:7447" in reasons[0] and "127.0.0.1" not in reasons[0]


def test_zenoh_defaults_are_exposed():
    # An empty config file: Zenoh's peer default listens on tcp/[::]:0 and scouts by multicast.
    reasons = exposure(json5_config({}))
    assert any("tcp/[::]:0" in r for r in reasons) and any("multicast scouting" in r for r in reasons)


def test_multicast_scouting_alone_is_exposed():
    reasons = exposure(ZenohConfig(multicast_scouting=True).to_zenoh(env={}))
    assert reasons and "multicast scouting" in reasons[0]
    # a client only scouts for routers to connect to; it accepts nobody
    assert exposure(ZenohConfig(mode="client", listen=(), multicast_scouting=True).to_zenoh(env={})) == []


TLS_LISTEN = {
    "mode": "peer",
    "listen": {"endpoints": ["tls/0.0.0.0:7447"]},
    "scouting": {"multicast": {"enabled": False}},
}


def test_tls_without_client_certificates_is_exposed():
    assert exposure(json5_config(TLS_LISTEN))
    # mTLS without a CA of its own would trust the public Web PKI: still exposed
    assert exposure(json5_config({**TLS_LISTEN, "transport": {"link": {"tls": {"enable_mtls": True}}}}))


def test_mutual_tls_or_usrpwd_is_authenticated(tmp_path):
    mtls = {"transport": {"link": {"tls": {"enable_mtls": True, "root_ca_certificate": str(tmp_path / "ca.pem")}}}}
    assert exposure(json5_config({**TLS_LISTEN, **mtls})) == []
    # mTLS protects tls endpoints only: a plain tcp listener beside it is still open
    both = {**TLS_LISTEN, **mtls, "listen": {"endpoints": ["tls/0.0.0.0:7447", "tcp/0.0.0.0:7448"]}}
    assert [r for r in exposure(json5_config(both)) if "tcp/0.0.0.0:7448" in r and "tls/" not in r]
    dictionary = tmp_path / "users.txt"
    dictionary.write_text("controller:secret\n")
    usrpwd = {
        "mode": "peer",
        "listen": {"endpoints": ["tcp/0.0.0.0:7447"]},
        "transport": {"auth": {"usrpwd": {"dictionary_file": str(dictionary)}}},
    }
    assert exposure(json5_config(usrpwd)) == []


@pytest.mark.parametrize("name", ["router", "service", "service-peer", "controller", "viewer"])
def test_the_shipped_secure_configs_are_not_exposed(name):
    assert exposure(zenoh.Config.from_file(str(SECURE / f"{name}-secure.json5"))) == []


def test_warning_is_one_log_record(caplog):
    cfg = ZenohConfig(listen=("tcp/0.0.0.0:7447",)).to_zenoh(env={})
    with caplog.at_level(logging.WARNING, logger="solenoid_service"):
        assert warn_if_exposed(cfg) is cfg
        warn_if_exposed(ZenohConfig().to_zenoh(env={}))
    records = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(records) == 1 and "tcp/0.0.0.0:7447" in records[0].getMessage()
    assert "Securing a deployment" in records[0].getMessage()


# ------------------------------------------------------------------ the service's start-up log
def _run_service_until(tmp_path: Path, zenoh_lines: list[str], text: str, timeout_s: float = 120.0) -> str:
    """Start solenoid-service (in-process virtual CAN, no board) and return its log once ``text`` is in it."""
    import subprocess
    import time

    cfg = tmp_path / "service.toml"
    cfg.write_text("\n".join(["[service]", 'name = "exposure"', "[zenoh]", *zenoh_lines, ""]))
    log_path = tmp_path / "service.log"
    with open(log_path, "w") as fh:
        p = subprocess.Popen(
            [str(Path(sys.executable).parent / "solenoid-service"), "--config", str(cfg)],
            stdout=fh,
            stderr=subprocess.STDOUT,
        )
        try:
            deadline = time.monotonic() + timeout_s
            while text not in log_path.read_text() and p.poll() is None and time.monotonic() < deadline:
                time.sleep(0.1)  # polling a log file: there is nothing to wait on
        finally:
            p.terminate()
            p.wait(15)
    return log_path.read_text()


@pytest.mark.slow
def test_service_warns_once_when_listening_beyond_loopback(tmp_path):
    # 0.0.0.0 inside the test namespace (tools/in-netns): only loopback exists there
    log_text = _run_service_until(tmp_path, ['listen = ["tcp/0.0.0.0:0"]'], "started")
    assert "started" in log_text, log_text
    warnings = [ln for ln in log_text.splitlines() if "WARNING" in ln and "any host that can reach it" in ln]
    assert len(warnings) == 1 and "tcp/0.0.0.0:0" in warnings[0], log_text


@pytest.mark.slow
def test_service_on_loopback_does_not_warn(tmp_path):
    log_text = _run_service_until(tmp_path, ['listen = ["tcp/127.0.0.1:0"]'], "started")
    assert "started" in log_text and "any host that can reach it" not in log_text, log_text


def test_the_secure_service_example_uses_the_secure_client_config():
    import tomllib

    from solenoid_service.config import parse_config

    text = (REPO / "deploy" / "etc" / "solenoid" / "service-secure.toml").read_text()
    installed = "/etc/solenoid/zenoh/service-secure.json5"
    assert installed in text
    cfg = parse_config(tomllib.loads(text.replace(installed, str(SECURE / "service-secure.json5"))))
    z = cfg.zenoh.to_zenoh(env={})
    assert json.loads(z.get_json("mode")) == "client" and exposure(z) == []
