"""Arbitrary bytes and JSON at every command verb, as put and as query: every query gets exactly
one reply, and the service keeps estimating. In-process service, virtual CAN, the fake board."""

import json
import threading
import time

import can
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from solenoid_protocol import payloads as pl
from solenoid_protocol.payloads import COMMAND_VERBS
from solenoid_service.config import parse_config
from solenoid_service.runtime.commands import REASONS
from solenoid_service.runtime.service import Service
from tests.hypothesis_budget import examples

from .fakeboard import FakeBoard
from .test_service_fakeboard import wait_for, zcfg

PORT = 17483
BOARD = "sn4242"
FIELDS = ["current_a", "force_n", "voltage_v", "amplitude_v", "frequency_hz", "action", "rate_sps", "mask"]


@pytest.fixture(scope="module")
def rig():
    chan = "fuzz-commands"
    board_bus = can.Bus(interface="virtual", channel=chan, receive_own_messages=False)
    svc_bus = can.Bus(interface="virtual", channel=chan, receive_own_messages=False)
    cfg = parse_config(
        {"can": [{"interface": "virtual", "channel": chan}], "zenoh": {"listen": [f"tcp/127.0.0.1:{PORT}"]}}
    )
    svc = Service(cfg, buses=[svc_bus])
    svc.start()
    client = zenoh.open(zcfg(connect=[f"tcp/127.0.0.1:{PORT}"]))
    board = FakeBoard(board_bus)
    states = []
    sub = client.declare_subscriber(pl.state_key(BOARD), lambda s: states.append(s.payload.to_bytes()))
    stop = threading.Event()

    def run_board():  # a board keeps talking whatever the controller does (10 ms of samples per tick)
        while not stop.is_set():
            board.status()
            board.frames(10)
            board.poll()
            board.commands.clear()
            stop.wait(0.01)

    t = threading.Thread(target=run_board, daemon=True)
    t.start()
    assert wait_for(lambda: len(states) > 20, timeout=30), "no estimates before fuzzing"
    yield svc, client, states
    stop.set()
    t.join(5)
    sub.undeclare()
    client.close()
    svc.stop()
    board_bus.shutdown()
    svc_bus.shutdown()


scalars = (
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20)
    | st.sampled_from(["start", "stop"])
)
json_values = st.recursive(
    scalars, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4), max_leaves=12
)
objects = st.dictionaries(st.sampled_from(FIELDS) | st.text(max_size=8), json_values, max_size=4)
crafted = st.one_of(
    st.integers(300, 6000).map(lambda n: b'{"current_a": ' + b"9" * n + b"}"),  # huge integers
    st.integers(20, 20_000).map(lambda n: b"[" * n + b"]" * n),  # deep nesting
    st.integers(20, 3000).map(lambda n: b'{"mask": ' + b"[" * n + b"1" + b"]" * n + b"}"),
    st.sampled_from(
        [
            b'{"current_a": NaN}',
            b'{"voltage_v": Infinity}',
            b'{"amplitude_v": -Infinity}',
            b'{"action": "start", "rate_sps": 1e999}',
            b"",
            b"null",
            b"[]",
            b'"x"',
        ]
    ),
    st.integers(4000, 9000).map(lambda n: b'{"action": "' + b"a" * n + b'"}'),  # size bound
)
bodies = st.one_of(
    st.binary(max_size=64),
    json_values.map(lambda v: json.dumps(v).encode()),
    objects.map(lambda v: json.dumps(v).encode()),
    crafted,
)
verbs = st.sampled_from([*COMMAND_VERBS, "launch"])


@pytest.mark.slow
@settings(
    max_examples=examples(80), deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large]
)
@given(verb=verbs, body=bodies, board=st.sampled_from([BOARD, BOARD, "sn1"]))
def test_every_query_gets_exactly_one_reply(rig, verb, body, board):
    svc, client, states = rig
    key = f"solenoid/{board}/cmd/{verb}"  # by hand: pl.cmd_key refuses an unknown verb
    client.put(key, body)
    t0 = time.monotonic()
    replies = list(client.get(key, payload=body, timeout=10.0))
    if board != BOARD:
        # Not this service's board: no reply at all (its owner would answer; PROTOCOL.md 6,
        # "Several services"), and the query ends well before its timeout.
        assert replies == [] and time.monotonic() - t0 < 5.0, (verb, body[:80], replies)
        return
    assert len(replies) == 1, (verb, body[:80], replies)
    r = replies[0]
    reply = json.loads((r.ok or r.err).payload.to_bytes())
    if r.ok is not None:
        assert reply["ok"] is True
    else:
        assert reply["ok"] is False and reply["reason"] in REASONS and reply["reason"] != "internal", reply


def test_service_still_estimates_after_the_fuzz(rig):
    svc, client, states = rig
    n = len(states)
    assert wait_for(lambda: len(states) > n + 50, timeout=20), "estimates stopped"
    sess = next(iter(svc.sessions.values()))
    assert sess.health()["commands"]["refused"], "the fuzz refused nothing: it tested nothing"
