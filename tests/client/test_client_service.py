"""solenoid_client against the real in-process service, fake boards on a virtual CAN bus, loopback Zenoh."""

from __future__ import annotations

import itertools
import json
import math
import threading
import time

import pytest

import solenoid_client as sc
from solenoid_protocol import (
    ClearFaults,
    DecodeError,
    DriveMode,
    FrameLengthError,
    KeepAlive,
    SetDrive,
    UnsupportedVersionError,
)
from solenoid_protocol import payloads as pl

from .rig import Rig, free_port, wait_for, zenoh_peer

BOARD = "sn4242"
X_TRUE_M = 0.003  # where the fake coil sits (FakeBoard's default), on its own INFO quadratic


@pytest.fixture
def rig(request):
    r = Rig(request.node.name).start()
    yield r
    r.close()


@pytest.fixture
def client(rig):
    with sc.Client(rig.endpoint) as c:
        c.wait_for_board(BOARD, timeout_s=15.0)
        yield c


def valid_state(board: sc.Board, timeout_s: float = 15.0) -> sc.State:
    """The first VALID state (the estimator warms up first)."""
    with board.states(timeout_s=timeout_s) as stream:
        deadline = time.monotonic() + timeout_s
        for s in stream:
            if s.valid:
                return s
            assert time.monotonic() < deadline, "no valid state"
    raise AssertionError("stream ended")


# ---------------------------------------------------------------- connect, discover
def test_connect_by_endpoint_json5_text_and_file(rig, tmp_path):
    conf = {
        "mode": "peer",
        "scouting": {"multicast": {"enabled": False}},
        "listen": {"endpoints": []},
        "connect": {"endpoints": [rig.endpoint]},
    }
    path = tmp_path / "zenoh.json5"
    path.write_text("// a comment, as JSON5 allows\n" + json.dumps(conf))
    for how in ({"endpoint": rig.endpoint}, {"config": json.dumps(conf)}, {"config": path}, {"config": str(path)}):
        with sc.Client(**how) as c:
            assert c.wait_for_board(timeout_s=15.0).name == BOARD, how
            assert c.boards == (BOARD,)
    with pytest.raises(sc.ClientConfigError, match="not a Zenoh endpoint"):
        sc.Client("127.0.0.1:7447")
    with pytest.raises(sc.ClientConfigError, match="no such Zenoh configuration file"):
        sc.Client(config=tmp_path / "missing.json5")
    with pytest.raises(sc.ClientConfigError, match="invalid Zenoh JSON5"):
        sc.Client(config="{mode: ")


def test_discovery_follows_liveliness_as_boards_come_and_go(request):
    r = Rig(request.node.name, boards=((1, 4242), (2, 4343)), active=(4242,)).start()
    try:
        events: list[tuple[str, bool]] = []
        with sc.Client(r.endpoint) as c:
            sub = c.on_board(lambda name, online: events.append((name, online)))
            c.wait_for_board(BOARD, timeout_s=15.0)
            assert c.boards == (BOARD,)
            r.set_active(4343, True)  # a second board is plugged in
            assert c.wait_for_board("sn4343", timeout_s=15.0).online
            assert c.boards == (BOARD, "sn4343")
            r.set_active(4343, False)  # ... and falls silent: the service withdraws its token
            assert wait_for(lambda: c.boards == (BOARD,), timeout_s=15.0), c.boards
            assert not c.board("sn4343").online
            assert (BOARD, True) in events and ("sn4343", True) in events and ("sn4343", False) in events
            assert events.index(("sn4343", True)) < events.index(("sn4343", False))
            sub.close()
            n = len(events)
            r.set_active(4343, True)
            c.wait_for_board("sn4343", timeout_s=15.0)
            assert len(events) == n  # a closed listener hears nothing more
            with pytest.raises(sc.ClientTimeoutError, match="sn999 not online"):
                c.wait_for_board("sn999", timeout_s=0.2)
    finally:
        r.close()


# ---------------------------------------------------------------- state
def test_stream_by_iterator_and_latest(client):
    board = client.board(BOARD)
    assert client.board(BOARD) is board  # one handle per name
    valid_state(board)
    got = []
    with board.states(timeout_s=5.0) as stream:
        for s in stream:
            got.append(s)
            if len(got) == 50:
                break
    assert all(isinstance(s, sc.State) for s in got)
    seqs = [s.seq for s in got]
    assert all(b > a for a, b in itertools.pairwise(seqs))
    valid = [s for s in got if s.valid]
    assert len(valid) >= 40
    assert sum(s.position_m for s in valid) / len(valid) == pytest.approx(X_TRUE_M, abs=5e-6)
    assert board.latest is not None and board.latest.seq >= got[-1].seq
    assert board.latest_received_ns > 0 and board.decode_errors == 0
    # a closed stream ends iteration; get() says why
    assert list(stream) == []
    with pytest.raises(sc.StreamClosed):
        stream.get()


def test_stream_by_callback(client):
    board = client.board(BOARD)
    got: list[sc.State] = []
    enough = threading.Event()

    def on_state(s: sc.State) -> None:
        got.append(s)
        if len(got) >= 30:
            enough.set()

    sub = board.on_state(on_state)
    assert enough.wait(15.0), len(got)
    sub.close()
    n = len(got)
    # states keep coming (another stream sees them) but the closed callback hears none
    with board.states(timeout_s=5.0) as stream:
        for _ in range(20):
            stream.get()
    assert len(got) == n
    assert [s.seq for s in got] == sorted(s.seq for s in got)


def test_iterator_timeout_when_token_present_but_no_state(rig):
    # A token with no estimates behind it (a service that hung): the iterator raises, it does not hang.
    ep = f"tcp/127.0.0.1:{free_port()}"
    with zenoh_peer(ep) as z, sc.Client([rig.endpoint, ep]) as c:
        tok = z.liveliness().declare_token(pl.alive_key("sn777"))
        board = c.wait_for_board("sn777", timeout_s=15.0)
        t0 = time.monotonic()
        with pytest.raises(sc.StateTimeout, match="no STATE within 0.2 s") as ei:
            next(iter(board.states(timeout_s=0.2)))
        assert 0.2 <= time.monotonic() - t0 < 5.0
        assert isinstance(ei.value, TimeoutError) and ei.value.board == "sn777"
        tok.undeclare()


def test_bad_state_payloads_raise_decode_errors_in_place(rig):
    ep = f"tcp/127.0.0.1:{free_port()}"
    z = zenoh_peer(ep)
    client = sc.Client([rig.endpoint, ep])
    board = client.wait_for_board(BOARD, timeout_s=15.0)
    valid_state(board)
    good = pl.encode_state(pl.State(pl.StateFlags.VALID, 1, 0, 0, *([0.0] * 9)))
    wrong_version = bytes([2]) + good[1:]
    wrong_length = good[:60]
    errors: list[Exception] = []
    sub = board.on_state(lambda s: None, on_error=errors.append)
    with board.states(timeout_s=5.0) as stream:
        for bad in (wrong_version, wrong_length):
            z.put(pl.state_key(BOARD), bad)
        seen: list[type] = []
        deadline = time.monotonic() + 15.0
        while len(seen) < 2 and time.monotonic() < deadline:
            try:
                stream.get()
            except DecodeError as err:  # the protocol's DecodeError subclass, in its place in the stream
                seen.append(type(err))
                assert "received on solenoid/sn4242/state" in "".join(getattr(err, "__notes__", []))
        assert seen == [UnsupportedVersionError, FrameLengthError]
        assert stream.get().seq > 0  # and the stream goes on with the service's states
    assert board.decode_errors == 2
    assert [type(e) for e in errors] == [UnsupportedVersionError, FrameLengthError]
    assert board.latest is not None and board.latest.seq != 1  # a bad payload never becomes `latest`
    sub.close()
    client.close()
    z.close()


def test_service_going_away_ends_the_stream(client, rig):
    board = client.board(BOARD)
    stream = board.states(timeout_s=5.0)
    stream.get()
    t0 = time.monotonic()
    rig.svc.stop()  # withdraws every board's liveliness token
    with pytest.raises(sc.BoardOffline, match="sn4242 is not online") as ei:
        while True:
            stream.get()
    # bound stated in the client's README: an orderly stop is seen at once (here well under 2 s)
    assert time.monotonic() - t0 < 2.0
    assert isinstance(ei.value, ConnectionError)
    with pytest.raises(sc.BoardOffline):  # and on every later call
        stream.get()
    with pytest.raises(sc.BoardOffline):  # a new stream fails fast
        board.states()
    assert not board.online and client.boards == ()
    with pytest.raises(sc.ServiceUnavailable, match="no service answered"):
        board.set_current(0.01)


# ---------------------------------------------------------------- info and commands
def test_info(client):
    info = client.board(BOARD).info()
    assert info.board == BOARD and info.serial_number == 4242 and info.node == 1
    assert info.calibration is not None and info.calibration["source"] == "INFO"
    assert (
        info.stored_calibration["a_m_per_h2"] == pytest.approx(33.5)
        if "a_m_per_h2" in info.stored_calibration
        else info.stored_calibration
    )
    assert info.config["keepalive"]["mode"] == "controller"


def test_each_verb_reply_and_what_the_board_receives(client, rig):
    board = client.board(BOARD)
    valid_state(board)  # the force verb needs a valid position estimate

    def last_drive():
        return (rig.commands(4242, SetDrive) or [SetDrive(int(DriveMode.OFF), 0.0, 0.0)])[-1]

    r = board.set_current(0.1)
    assert (r.board, r.command, r.sent) == (BOARD, "current", ("SetDrive",))
    assert wait_for(
        lambda: (
            last_drive().drive_mode == DriveMode.CURRENT
            and math.isclose(last_drive().current_setpoint_a, 0.1, abs_tol=2e-5)
        )
    )
    r = board.set_voltage(1.5)
    assert r.command == "voltage" and r.sent == ("SetDrive",)
    assert wait_for(
        lambda: (
            last_drive().drive_mode == DriveMode.VOLTAGE
            and math.isclose(last_drive().voltage_setpoint_v, 1.5, abs_tol=1e-3)
        )
    )
    r = board.set_force(0.01)
    assert r.command == "force" and r.sent == ("SetDrive",)
    assert wait_for(lambda: last_drive().drive_mode == DriveMode.CURRENT and last_drive().current_setpoint_a > 0)
    r = board.off()
    assert r.command == "off"
    assert wait_for(lambda: last_drive().drive_mode == DriveMode.OFF)
    r = board.clear_faults()
    assert r.command == "clear_faults" and r.sent == ("ClearFaults",)
    r = board.clear_faults(mask=0x0001)
    assert wait_for(lambda: [c.clear_mask for c in rig.commands(4242, ClearFaults)][-2:] == [0xFFFF, 0x0001])
    # fire-and-forget: no reply, and the board still gets it
    assert board.set_current(0.02, reply=False) is None
    assert wait_for(lambda: math.isclose(last_drive().current_setpoint_a, 0.02, abs_tol=2e-5))


def test_rejection_raises_with_the_services_reason(client, rig):
    board = client.board(BOARD)
    lim = rig.cfg.limits.current_a_max
    with pytest.raises(sc.CommandRejected) as ei:
        board.set_current(lim + 0.5)
    err = ei.value
    assert not isinstance(err, sc.UnknownBoardError) and isinstance(err, ValueError)
    assert err.reason == f"current_a: {lim + 0.5} outside [{-lim}, {lim}] (limits.current_a_max)"
    assert err.code == "out_of_range"
    assert (err.board, err.command, err.reply["ok"]) == (BOARD, "current", False)
    with pytest.raises(sc.CommandRejected, match="stream rate"):
        board.command("excitation", {"amplitude_v": 2.0, "frequency_hz": 3})
    n = len(rig.commands(4242, SetDrive))
    with pytest.raises(sc.InvalidArgument, match="must be finite"):  # refused before anything is sent
        board.set_current(float("nan"))
    assert len(rig.commands(4242, SetDrive)) == n


def test_unknown_board_fails_fast(client):
    ghost = client.board("sn999")
    assert not ghost.online
    t0 = time.monotonic()
    with pytest.raises(sc.UnknownBoardError, match="unknown board 'sn999'") as ei:
        ghost.set_current(0.05)
    assert isinstance(ei.value, LookupError) and ei.value.reason == "unknown board 'sn999'"
    with pytest.raises(sc.UnknownBoardError):
        ghost.info()
    with pytest.raises(sc.BoardOffline, match=f"online now: {BOARD}"):
        ghost.states()
    assert time.monotonic() - t0 < 1.0  # three refusals, none of them waited for a timeout
    with pytest.raises(sc.InvalidArgument):
        client.board("sn*/x")


def test_no_service_at_all_fails_fast():
    with sc.Client(f"tcp/127.0.0.1:{free_port()}") as c:
        assert c.boards == ()
        t0 = time.monotonic()
        with pytest.raises(sc.ServiceUnavailable, match="no service answered solenoid/sn1/cmd/off"):
            c.board("sn1").off()
        assert time.monotonic() - t0 < 1.0


def test_a_closed_client_raises_its_own_error_not_zenohs():
    """A command, a query or an info after the session closed (a callback racing a shutdown, as
    the bilateral controller's did) raise ClientClosed, a ClientError and a ConnectionError."""
    c = sc.Client(f"tcp/127.0.0.1:{free_port()}")
    board = c.board("sn1")
    c.close()
    for call in (lambda: board.off(reply=False), lambda: board.set_current(0.01), board.info):
        with pytest.raises(sc.ClientClosed, match="sn1") as ei:
            call()
        assert isinstance(ei.value, sc.ClientError) and isinstance(ei.value, ConnectionError)


# ---------------------------------------------------------------- held drive
def test_held_drive_resends_and_is_turned_off_on_exit(client, rig):
    board = client.board(BOARD)
    n0 = len(rig.commands(4242, SetDrive))
    k0 = len(rig.commands(4242, KeepAlive))
    with board.hold_current(0.05, period_s=0.05) as drive:
        assert drive.reply is not None and drive.reply.command == "current"
        assert wait_for(lambda: drive.resends >= 6), drive.resends
        # the service keeps the board's watchdog fed because this controller keeps commanding
        assert wait_for(lambda: len(rig.commands(4242, KeepAlive)) > k0 + 2)
        drive.set(0.07)
        assert wait_for(lambda: math.isclose(rig.commands(4242, SetDrive)[-1].current_setpoint_a, 0.07, abs_tol=2e-5))
        assert drive.set(0.08, reply=True).command == "current"
        assert wait_for(lambda: drive.resends >= 9)
    held = rig.commands(4242, SetDrive)[n0:]
    assert sum(1 for c in held if math.isclose(c.current_setpoint_a, 0.05, abs_tol=2e-5)) >= 6
    assert wait_for(lambda: rig.commands(4242, SetDrive)[-1].drive_mode == DriveMode.OFF)
    # after the off, nothing re-sends a setpoint
    n1 = len(rig.commands(4242, SetDrive))
    with board.states(timeout_s=5.0) as stream:
        for _ in range(200):  # 200 carrier cycles = 0.2 s, four re-send periods
            stream.get()
    assert len(rig.commands(4242, SetDrive)) == n1
    with pytest.raises(sc.InvalidArgument, match="outside its with block"):
        drive.set(0.01)


def test_held_drive_is_turned_off_on_an_exception(client, rig):
    board = client.board(BOARD)
    with pytest.raises(RuntimeError, match="controller bug"), board.hold_voltage(1.0, period_s=0.05) as drive:
        assert wait_for(lambda: drive.resends >= 2)
        raise RuntimeError("controller bug")
    assert wait_for(lambda: rig.commands(4242, SetDrive)[-1].drive_mode == DriveMode.OFF)


def test_held_drive_refused_or_misconfigured_raises_before_the_block(client, rig):
    board = client.board(BOARD)
    ran = []
    with pytest.raises(sc.CommandRejected, match="outside"), board.hold_current(rig.cfg.limits.current_a_max * 2):
        ran.append(1)
    timeout_s = rig.cfg.keepalive.controller_timeout_s
    with pytest.raises(sc.InvalidArgument, match="controller_timeout_s"):
        with board.hold_current(0.01, period_s=timeout_s):
            ran.append(2)
    assert ran == []


def test_held_drive_stops_when_the_board_goes_offline(client, rig):
    board = client.board(BOARD)
    with pytest.raises(sc.BoardOffline), board.hold_current(0.05, period_s=0.05) as drive:
        rig.set_active(4242, False)  # the board falls silent; the service withdraws its token
        assert wait_for(lambda: drive.error is not None, timeout_s=15.0)
        with pytest.raises(sc.BoardOffline):
            drive.set(0.06)
