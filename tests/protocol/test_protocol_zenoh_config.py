"""The one builder of loopback Zenoh configurations (solenoid_protocol.zenoh_config).

Table-driven: which endpoints count as loopback, what the JSON5 says, which calls are refused and
with what message; then that the protocol package builds the text without Zenoh, and that two
sessions built by :func:`loopback_config` do talk to each other over 127.0.0.1 (and nothing else).
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading

import pytest

from solenoid_protocol.zenoh_config import (
    check_endpoints,
    explicit_json5,
    is_loopback_endpoint,
    loopback_config,
    loopback_json5,
)

LOOPBACK = [
    "tcp/127.0.0.1:7447",
    "tcp/127.0.0.1:0",
    "udp/127.0.0.1:7447",
    "tcp/127.3.4.5:7447",  # all of 127.0.0.0/8 is the loopback interface
    "tcp/[::1]:7447",
    "tcp/localhost:7447",
    "tcp/LOCALHOST:7447",
    "tls/127.0.0.1:7447?iface=lo",  # metadata after ? is not part of the address
    "tcp/127.0.0.1:7447#rx_buffer_size=65536",
    "unixsock-stream//tmp/zenoh.sock",
]
NOT_LOOPBACK = [
    "tcp/0.0.0.0:7447",  # every interface
    "tcp/[::]:7447",
    "tcp/192.168.1.10:7447",
    "udp/224.0.0.224:7446",  # a multicast group
    "tcp/[fe80::1]:7447",
    "tcp/router.example:7447",  # a host name may resolve anywhere
    "tcp/127.0.0.1",  # no port: not an address Zenoh would take either
    "tcp/[::1:7447",  # unclosed bracket
    "serial//dev/ttyUSB0",  # leaves the host on a wire
    "127.0.0.1:7447",  # no protocol
    "tcp/",
]


@pytest.mark.parametrize("endpoint", LOOPBACK)
def test_loopback_endpoints_are_recognised(endpoint):
    assert is_loopback_endpoint(endpoint)


@pytest.mark.parametrize("endpoint", NOT_LOOPBACK)
def test_other_endpoints_are_not(endpoint):
    assert not is_loopback_endpoint(endpoint)


def test_the_json5_names_every_endpoint_and_turns_scouting_off():
    text = loopback_json5(listen=["tcp/127.0.0.1:7448"], connect=["tcp/127.0.0.1:7447", "tcp/[::1]:7449"])
    assert json.loads(text) == {
        "mode": "peer",
        "listen": {"endpoints": ["tcp/127.0.0.1:7448"]},
        "connect": {"endpoints": ["tcp/127.0.0.1:7447", "tcp/[::1]:7449"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    # Both lists are always written: an absent listen list makes a peer listen everywhere.
    empty = json.loads(loopback_json5(mode="client"))
    assert empty["mode"] == "client" and empty["listen"] == {"endpoints": []} and empty["connect"] == {"endpoints": []}


def test_a_non_loopback_endpoint_is_refused_by_name_unless_allowed():
    with pytest.raises(
        ValueError,
        match=r"connect endpoint 'tcp/10\.0\.0\.7:7447' is not on the loopback.*"
        r"allow_non_loopback=True",
    ):
        loopback_json5(connect=["tcp/127.0.0.1:7447", "tcp/10.0.0.7:7447"])
    with pytest.raises(ValueError, match=r"listen endpoint 'tcp/0\.0\.0\.0:7447'"):
        loopback_json5(listen=["tcp/0.0.0.0:7447"])
    allowed = json.loads(loopback_json5(connect=["tcp/10.0.0.7:7447"], allow_non_loopback=True))
    assert allowed["connect"]["endpoints"] == ["tcp/10.0.0.7:7447"]
    assert allowed["scouting"]["gossip"] == {"enabled": False}  # still no scouting of any kind


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"connect": "tcp/127.0.0.1:7447"}, "expected a sequence of endpoints, got the string"),
        ({"listen": ["7447"]}, r"listen endpoint '7447': expected '<proto>/<address>'"),
        ({"connect": [7447]}, r"connect endpoint 7447: expected '<proto>/<address>'"),
        ({"mode": "server"}, "zenoh mode must be one of peer, client, router, got 'server'"),
    ],
)
def test_malformed_arguments_are_value_errors_even_when_anything_is_allowed(kwargs, message):
    with pytest.raises(ValueError, match=message):
        loopback_json5(allow_non_loopback=True, **kwargs)


def test_explicit_json5_leaves_gossip_to_zenoh_and_multicast_to_the_caller():
    # The service's [zenoh] loader and the client's default use this form: the operator's choices.
    conf = json.loads(
        explicit_json5(mode="router", listen=["tcp/0.0.0.0:7447"], multicast_scouting=True, allow_non_loopback=True)
    )
    assert conf["scouting"] == {"multicast": {"enabled": True}}
    assert conf["listen"]["endpoints"] == ["tcp/0.0.0.0:7447"] and conf["mode"] == "router"
    assert check_endpoints(("tcp/127.0.0.1:1",), "connect") == ["tcp/127.0.0.1:1"]


def test_the_protocol_package_builds_the_text_without_importing_zenoh():
    code = (
        "import sys; from solenoid_protocol.zenoh_config import loopback_json5; "
        "loopback_json5(listen=['tcp/127.0.0.1:7447']); import solenoid_protocol; "
        "print('zenoh' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "False"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_sessions_from_loopback_config_meet_on_127_0_0_1():
    zenoh = pytest.importorskip("zenoh")
    ep = f"tcp/127.0.0.1:{_free_port()}"
    conf = loopback_config(listen=[ep])
    assert json.loads(conf.get_json("listen/endpoints")) == [ep]
    assert json.loads(conf.get_json("connect/endpoints")) == []
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    got = threading.Event()
    with zenoh.open(conf) as a, zenoh.open(loopback_config(connect=[ep])) as b:
        sub = a.declare_subscriber("test/loopback", lambda s: got.set())
        pub = b.declare_publisher("test/loopback")
        # The connection and the subscription's declaration take a moment: put until it arrives.
        for _ in range(200):
            pub.put(b"x")
            if got.wait(0.05):
                break
        sub.undeclare()
    assert got.is_set(), f"nothing arrived over {ep} within 10 s"
