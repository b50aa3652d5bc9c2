"""The client's pure layers without a network: reply parsing, command bodies, Zenoh config, the stream queue."""

from __future__ import annotations

import json
import threading
import time

import pytest
import zenoh

import solenoid_client as sc
from solenoid_client.replies import command_body, parse_command_reply, parse_info_reply
from solenoid_client.stream import StateFanout
from solenoid_protocol import DecodeError, FrameLengthError, UnsupportedVersionError
from solenoid_protocol import payloads as pl
from solenoid_protocol.zenoh_config import loopback_config


def state(seq: int) -> bytes:
    return pl.encode_state(
        pl.State(int(pl.StateFlags.VALID), seq, 1_000 * seq, 20 * seq, 0.003, 0.0, 0.0, 0.0, 0.02, 20.0, 25.0, 0.1, 2.0)
    )


# ---------------------------------------------------------------- replies
@pytest.mark.parametrize(
    "ok, body, exc, reason",
    [
        (
            False,
            {"ok": False, "board": "sn1", "command": "current", "error": "current_a: 9 outside [-0.4, 0.4]"},
            sc.CommandRejected,
            "current_a: 9 outside [-0.4, 0.4]",
        ),
        (False, {"ok": False, "error": "unknown board 'sn1'"}, sc.UnknownBoardError, "unknown board 'sn1'"),
        # an ok reply that says it is not ok is a refusal all the same
        (True, {"ok": False, "error": "busy"}, sc.CommandRejected, "busy"),
        (False, {"ok": False}, sc.CommandRejected, "rejected without a reason: {'ok': False}"),
    ],
)
def test_refusals(ok, body, exc, reason):
    with pytest.raises(exc) as ei:
        parse_command_reply("sn1", "current", ok, json.dumps(body).encode())
    assert type(ei.value) is exc and ei.value.reason == reason and ei.value.board == "sn1"
    assert str(ei.value) == f"sn1: command 'current' rejected: {reason}"


def test_accepted_reply():
    r = parse_command_reply("sn1", "off", True, b'{"ok":true,"board":"sn1","command":"off","sent":["SetDrive"]}')
    assert (r.board, r.command, r.sent) == ("sn1", "off", ("SetDrive",))


@pytest.mark.parametrize("payload", [b"not json", b"[1, 2]", b'{"ok": true, "sent": "SetDrive"}'])
def test_malformed_replies_are_decode_errors(payload):
    with pytest.raises(DecodeError):
        parse_command_reply("sn1", "off", True, payload)


class _Reply:
    """What a Zenoh query yields: ``ok`` or ``err``, each with a payload."""

    def __init__(self, ok: bytes | None = None, err: bytes | None = None) -> None:
        def wrap(b):
            return None if b is None else type("S", (), {"payload": zenoh.ZBytes(b)})()

        self.ok, self.err = wrap(ok), wrap(err)


UNKNOWN = b'{"ok": false, "reason": "unknown_board", "error": "unknown board \'sn1\'"}'


@pytest.mark.parametrize(
    "replies, expect",
    [
        # services on other hosts disown the board, often before its own service answers
        ([_Reply(err=UNKNOWN), _Reply(ok=b'{"ok": true}')], (True, b'{"ok": true}')),
        (
            [_Reply(err=UNKNOWN), _Reply(err=b'{"ok": false, "error": "busy"}')],
            (False, b'{"ok": false, "error": "busy"}'),
        ),
        # no service has it: the disowning is the verdict, also when Zenoh's timeout ends the query
        ([_Reply(err=UNKNOWN), _Reply(err=UNKNOWN)], (False, UNKNOWN)),
        ([_Reply(err=UNKNOWN), _Reply(err=b"Timeout")], (False, UNKNOWN)),
    ],
)
def test_unknown_board_from_one_service_is_not_the_verdict(replies, expect):
    from solenoid_client.client import _first_reply

    assert _first_reply(iter(replies), "solenoid/sn1/info", 1.0) == expect


def test_no_reply_or_only_zenohs_error_is_service_unavailable():
    from solenoid_client.client import _first_reply

    for replies in ([], [_Reply(err=b"Timeout")]):
        with pytest.raises(sc.ServiceUnavailable):
            _first_reply(iter(replies), "solenoid/sn1/info", 1.0)


def test_info_reply_fields_are_checked():
    good = {
        "board": "sn5",
        "node": 3,
        "channel": "virtual:x",
        "config": {},
        "health": {},
        "calibration": None,
        "info": {"identity": {"serial_number": 5}, "scaling": {}, "calibration": {}},
    }
    info = parse_info_reply("sn5", True, json.dumps(good).encode())
    assert (info.serial_number, info.node, info.calibration) == (5, 3, None)
    for broken, why in [
        ({**good, "node": "3"}, "node: expected int"),
        ({**good, "info": {"scaling": {}}}, "missing field 'identity'"),
        ({**good, "calibration": [1]}, "calibration: expected an object"),
    ]:
        with pytest.raises(DecodeError, match=why):
            parse_info_reply("sn5", True, json.dumps(broken).encode())
    with pytest.raises(sc.UnknownBoardError):
        parse_info_reply("sn5", False, b'{"ok": false, "error": "unknown board \'sn5\'"}')


def test_command_bodies():
    assert json.loads(command_body("current", {"current_a": 0.1})) == {"current_a": 0.1}
    assert json.loads(command_body("off")) == {}
    for verb, fields, why in [
        ("current", {"current_a": float("inf")}, "finite"),
        ("current", {"current_a": True}, "expected a number"),
        ("warp", None, "unknown command verb"),
    ]:
        with pytest.raises(sc.InvalidArgument, match=why):
            command_body(verb, fields)


# ---------------------------------------------------------------- config
def test_zenoh_config_from_endpoints_and_json5():
    conf = sc.zenoh_config(["tcp/127.0.0.1:1234", "tcp/127.0.0.1:1235"])
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1234", "tcp/127.0.0.1:1235"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == []
    assert json.loads(sc.zenoh_config().get_json("connect/endpoints")) == [sc.DEFAULT_ENDPOINT]
    # an endpoint given beside a config replaces that config's connect list
    conf = sc.zenoh_config("tcp/127.0.0.1:9", '{mode: "client", connect: {endpoints: ["tcp/10.0.0.1:7447"]}}')
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9"]
    assert json.loads(conf.get_json("mode")) == "client"
    given = zenoh.Config()
    assert sc.zenoh_config(config=given) is given
    for bad in ([], ["tcp 127.0.0.1:1"], "/tmp/x"):
        with pytest.raises(sc.ClientConfigError):
            sc.zenoh_config(bad)
    with pytest.raises(sc.ClientConfigError, match="expected a zenoh.Config"):
        sc.zenoh_config(config=42)  # type: ignore[arg-type]


# ---------------------------------------------------------------- streams
def test_stream_order_timeout_end_and_overflow():
    f = StateFanout("sn1")
    s = f.open_stream(timeout_s=0.05, maxlen=3)
    t0 = time.monotonic()
    with pytest.raises(sc.StateTimeout, match="no STATE within 0.05 s"):
        s.get()
    assert time.monotonic() - t0 >= 0.05
    for k in range(5):
        f.deliver(state(k), "solenoid/sn1/state")
    assert s.dropped == 2 and f.received == 5 and f.latest.seq == 4  # a slow reader keeps the newest three
    f.deliver(b"\x01short", "solenoid/sn1/state")
    f.offline("board sn1 is not online")
    assert [s.get().seq for _ in range(2)] == [3, 4]  # states received before the end come first
    with pytest.raises(FrameLengthError):  # then the bad payload, in its place
        s.get()
    for _ in range(2):  # then the end, on every call
        with pytest.raises(sc.BoardOffline, match="not online"):
            s.get()
    assert f.latest.seq == 4 and f.decode_errors == 1


def test_stream_wakes_a_waiting_consumer_and_closes_cleanly():
    f = StateFanout("sn1")
    s = f.open_stream(timeout_s=5.0, maxlen=10)
    threading.Timer(0.05, f.deliver, args=(state(7), "k")).start()
    assert s.get().seq == 7
    threading.Timer(0.05, s.close).start()
    t0 = time.monotonic()
    assert list(s) == []  # close ends a for loop, and promptly
    assert time.monotonic() - t0 < 2.0
    f.deliver(state(8), "k")  # a closed stream is no longer fed
    with pytest.raises(sc.StreamClosed):
        s.get()


def test_callbacks_errors_and_a_faulty_consumer():
    f = StateFanout("sn1")
    got, errs = [], []

    def broken(_s):
        raise RuntimeError("consumer bug")

    f.add_callback(broken, None)
    sub = f.add_callback(got.append, errs.append)
    f.deliver(state(1), "k")
    f.deliver(bytes([9]) + state(2)[1:], "k")
    f.offline("gone")
    assert [s.seq for s in got] == [1] and f.callback_errors == 1  # the broken one did not stop the other
    assert [type(e) for e in errs] == [UnsupportedVersionError, sc.BoardOffline]
    sub.close()
    f.deliver(state(3), "k")
    assert len(got) == 1


def test_a_borrowed_session_is_left_open_and_arguments_are_checked():
    conf = loopback_config()  # no endpoints at all
    with zenoh.open(conf) as session:  # talks to nobody: nothing leaves this process
        with sc.Client(session=session) as c:
            assert c.boards == () and c.session is session
            with pytest.raises(sc.ServiceUnavailable, match="no service answered solenoid/sn1/info"):
                c.board("sn1").info()
        assert not session.is_closed()  # the client did not close what it did not open
        session.put("test/after", b"still open")
        with pytest.raises(sc.InvalidArgument, match="either session or endpoint"):
            sc.Client("tcp/127.0.0.1:7447", session=session)
        for kwargs, why in [({"prefix": "sol/*"}, "prefix"), ({"query_timeout_s": 0}, "query_timeout_s")]:
            with pytest.raises(sc.InvalidArgument, match=why):
                sc.Client(session=session, **kwargs)
