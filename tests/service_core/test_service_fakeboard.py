"""The daemon end to end in one process: FakeBoard -> virtual CAN -> Service -> Zenoh -> subscriber."""

import json
import threading
import time

import pytest
import zenoh

from solenoid_protocol import DriveMode, SetDrive, SetExcitation, SetWatchdog, StreamControl
from solenoid_protocol import payloads as pl
from solenoid_protocol.zenoh_config import loopback_config

from .fakeboard import service_on_virtual_bus

PORT = 17461


def zcfg(listen=None, connect=None):
    return loopback_config(listen=listen or [], connect=connect or [])


@pytest.fixture
def rig(request):
    with service_on_virtual_bus(f"fake-{request.node.name}", PORT) as (svc, board):
        client = zenoh.open(zcfg(connect=[f"tcp/127.0.0.1:{PORT}"]))
        yield svc, board, client
        client.close()


def wait_for(pred, timeout=5.0, step=None):
    """Poll a predicate (the fake board needs pumping, so this is a loop, not a sleep)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if step:
            step()
        if pred():
            return True
        time.sleep(0.005)
    return False


def test_discovery_info_configuration_and_estimates(rig):
    svc, board, client = rig
    states = []
    got = threading.Event()

    def on_state(s):
        states.append(pl.decode_state(s.payload.to_bytes()))
        if len(states) >= 200:
            got.set()

    sub = client.declare_subscriber("solenoid/*/state", on_state)
    alive = []
    live = client.liveliness().declare_subscriber("solenoid/*/alive", lambda s: alive.append((str(s.key_expr), s.kind)))
    board.status()
    # The service answers the heartbeat with REQUEST_INFO, then configures the board once INFO is complete.
    assert wait_for(lambda: any(type(c).__name__ == "StreamControl" for c in board.commands), step=board.poll)
    kinds = [type(c) for c in board.commands]
    assert kinds.index(SetWatchdog) < kinds.index(SetExcitation) < kinds.index(StreamControl)
    for _ in range(30):
        board.status()  # heartbeat, as a real board keeps sending
        board.frames(10)
        board.poll()
        if got.wait(0.05):
            break
    assert got.is_set(), f"only {len(states)} estimates"
    valid = [s for s in states if s.valid]
    assert len(valid) > 100
    # The fake coil sits at x = 3 mm on the board's own quadratic: the chain must give it back.
    x = [s.position_m for s in valid[-50:]]
    assert abs(sum(x) / len(x) - 0.003) < 5e-6
    # one estimate per carrier cycle: sequence numbers strictly increasing, and (congestion control
    # DROP may shed a few of a burst) nearly all of them delivered
    seqs = [s.seq for s in states]
    assert all(b > a for a, b in zip(seqs, seqs[1:]))
    # (the first few may be published before the subscriber's declaration reached the service)
    tail = seqs[-100:]
    # (DROP sheds more of a burst on a busy box: 100 of 129 was seen with two busy loops)
    assert len(tail) >= 0.7 * (tail[-1] - tail[0] + 1)
    assert all(
        b.t_ns - a.t_ns == pytest.approx(1_000_000 * (b.seq - a.seq), abs=20_000)
        for a, b in zip(states[-20:], states[-19:])
    )
    assert ("solenoid/sn4242/alive", zenoh.SampleKind.PUT) in alive
    # info queryable
    replies = list(client.get("solenoid/sn4242/info", timeout=2.0))
    info = json.loads(replies[0].ok.payload.to_bytes())
    assert info["info"]["identity"]["serial_number"] == 4242
    assert info["calibration"]["source"] == "INFO"
    sub.undeclare()
    live.undeclare()


def test_gap_is_counted_and_flagged(rig):
    svc, board, client = rig
    states = []
    sub = client.declare_subscriber("solenoid/*/state", lambda s: states.append(pl.decode_state(s.payload.to_bytes())))
    board.status()
    assert wait_for(lambda: svc.sessions and next(iter(svc.sessions.values())).ready, timeout=30.0, step=board.poll)
    sess = next(iter(svc.sessions.values()))

    def pre_roll():
        board.status()
        board.frames(10)
        board.poll()
        time.sleep(0.01)  # 10 frames are 10 ms of the board's stream: sent at about its own pace

    # Until the first estimates arrive: the subscriber's declaration reaches the service
    # asynchronously, and on a busy box the gap's estimates were once all published before it had
    # (2 of 75 received). Only then the frames the test is about.
    assert wait_for(lambda: len(states) > 0, timeout=30.0, step=pre_roll), "no estimate from the pre-roll"
    n0 = len(states)
    gaps0, lost0 = sess.tracker.counters.gaps, sess.tracker.counters.lost_frames
    board.status()
    board.frames(60)
    board.status()
    board.frames(20, skip=5)  # five frames lost on the wire
    # wait for the service to have taken in the gap (a busy box is slow), then for the estimates
    # (DROP congestion control may shed a few of a burst, hence 60 of the 75 these frames make)
    assert wait_for(lambda: sess.tracker.counters.gaps == gaps0 + 1, timeout=30.0)
    assert wait_for(lambda: len(states) - n0 >= 60, timeout=30.0), len(states) - n0
    assert sess.tracker.counters.lost_frames - lost0 == 5 and sess.tracker.counters.gaps - gaps0 == 1
    assert gaps0 == 0 and lost0 == 0  # and the pre-roll itself was seamless
    flagged = [s for s in states[n0:] if s.flags & pl.StateFlags.AFTER_GAP]
    assert len(flagged) >= 1 and not any(s.valid for s in flagged)
    assert any(s.valid for s in states[-10:])  # and the stream recovers
    sub.undeclare()


def test_commands_validated_and_forwarded(rig):
    svc, board, client = rig
    board.status()
    assert wait_for(lambda: svc.sessions and next(iter(svc.sessions.values())).ready, step=board.poll)
    board.commands.clear()
    ok = list(client.get("solenoid/sn4242/cmd/current", payload=json.dumps({"current_a": 0.1}), timeout=2.0))
    assert ok[0].ok is not None and json.loads(ok[0].ok.payload.to_bytes())["ok"] is True
    assert wait_for(lambda: any(isinstance(c, SetDrive) for c in board.commands), step=board.poll)
    sd = [c for c in board.commands if isinstance(c, SetDrive)][-1]
    assert sd.drive_mode == DriveMode.CURRENT and sd.current_setpoint_a == pytest.approx(0.1, abs=2e-5)
    for payload, why in [({"current_a": 9.0}, "outside"), ({"current_a": "x"}, "number")]:
        r = list(client.get("solenoid/sn4242/cmd/current", payload=json.dumps(payload), timeout=2.0))
        assert r[0].err is not None and why in json.loads(r[0].err.payload.to_bytes())["error"]
    # Not this service's board: no reply, and the query ends without waiting for its timeout.
    t0 = time.monotonic()
    r = list(client.get("solenoid/nosuchboard/cmd/current", payload=json.dumps({"current_a": 0.1}), timeout=5.0))
    assert r == [] and time.monotonic() - t0 < 2.5
    nan_body = b'{"current_a": NaN}'
    r = list(client.get("solenoid/sn4242/cmd/current", payload=nan_body, timeout=2.0))
    assert r[0].err is not None


def test_stop_drives_board_to_zero(rig):
    svc, board, client = rig
    board.status()
    assert wait_for(lambda: svc.sessions and next(iter(svc.sessions.values())).ready, step=board.poll)
    board.commands.clear()
    svc.stop()
    board.poll()
    offs = [c for c in board.commands if isinstance(c, SetDrive) and c.drive_mode == DriveMode.OFF]
    assert offs, board.commands


def test_samples_without_heartbeat_are_flagged_stale(rig):
    svc, board, client = rig
    states = []
    sub = client.declare_subscriber("solenoid/*/state", lambda s: states.append(pl.decode_state(s.payload.to_bytes())))
    board.status()
    assert wait_for(lambda: svc.sessions and next(iter(svc.sessions.values())).ready, step=board.poll)
    sess = next(iter(svc.sessions.values()))
    # Heartbeats stop while samples keep coming: make the last heartbeat look 1 s old.
    sess.status_ns -= 1_000_000_000
    # Frames keep coming in small bursts, as from a board: one burst of 40 published at once may
    # be shed in part by congestion control (DROP) or precede the subscriber's declaration.
    assert wait_for(lambda: len(states) >= 30, step=lambda: board.frames(5))
    assert all(s.flags & pl.StateFlags.STALE and not s.valid for s in states[-10:])
    sub.undeclare()
