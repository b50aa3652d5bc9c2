"""The secured deployment holds: only authenticated nodes connect, and each may do only its part.

One rig per topology (conftest.py): a router with deploy/zenoh/router-secure.json5 and the real
solenoid-service connected to it with deploy/zenoh/service-secure.json5; or the service alone
with deploy/zenoh/service-peer-secure.json5; each with a simulated board.
Clients use the shipped controller/viewer files; the rogue is a viewer file carrying the rogue's
certificate (a valid certificate of an identity the policy does not name), the impostor one
claiming CN "service" from another CA. A command's effect is judged from the simulator's ground
truth and the service's per-board command counter, never from the reply alone.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import zenoh

from solenoid_protocol import payloads as pl

from .conftest import BOARD, client_config

pytestmark = pytest.mark.slow

ALIVE = f"solenoid/{BOARD}/alive"
PUT = zenoh.SampleKind.PUT
MARK = (1 << 63) + 4242  # a fake record's sample index: far beyond any a board reaches


@pytest.fixture(scope="module")
def rig(secure_rig):
    """The rig once the service is online: a viewer sees the board's liveliness token and estimates."""
    w = secure_rig.watch("viewer")
    assert w.wait(lambda w: (ALIVE, PUT) in w.alive and len(w.states) > 20, 90), secure_rig.logs()
    return secure_rig


def mean_truth_current(truth, since_ns: int) -> float | None:
    blocks = [b for b in truth.truth if b.t0_ns >= since_ns]
    if len(blocks) < 5:
        return None
    # whole blocks of the 20 kS/s truth: the AC excitation averages out, the DC drive stays
    return float(np.mean(np.concatenate([b.data["current_a"] for b in blocks])))


def commands_rejected(watch, board: str = BOARD) -> list[int]:
    """The service's count of commands it refused (per board health, once a second).

    Its "sent" count also counts keep-alives; "rejected" moves only when a command reached the
    service and failed its checks, so an out-of-range command is a probe of whether commands
    arrive at all."""
    return [h["commands"]["rejected"] for h in watch.health if h.get("board") == board]


def query(session, key: str, payload: dict, timeout_s: float = 5.0):
    t0 = time.monotonic()
    replies = list(session.get(key, payload=json.dumps(payload), timeout=timeout_s))
    return replies, time.monotonic() - t0


# ------------------------------------------------------------------ who may connect
def plain_config(endpoint: str, tls: dict | None = None) -> zenoh.Config:
    obj = {"mode": "client", "connect": {"endpoints": [endpoint]}, "scouting": {"multicast": {"enabled": False}}}
    if tls is not None:
        obj["transport"] = {"link": {"tls": tls}}
    return zenoh.Config.from_json5(json.dumps(obj))


def test_anonymous_clients_cannot_connect(rig):
    anonymous = {
        "plain tcp": plain_config(f"tcp/127.0.0.1:{rig.port}"),
        # server-authenticated TLS only: the router demands a client certificate (CertificateRequired)
        "tls without a certificate": plain_config(
            f"tls/127.0.0.1:{rig.port}", {"root_ca_certificate": str(rig.certs / "ca.pem")}
        ),
    }
    for what, cfg in anonymous.items():
        with pytest.raises(zenoh.ZError):
            zenoh.open(cfg).close()
            pytest.fail(f"{what}: connected")
    # the same router is reachable with a certificate: the refusals above are about credentials
    rig.open("viewer").close()


def test_a_certificate_from_another_ca_cannot_connect(rig):
    # The impostor's certificate claims CN "service", signed by a CA the router does not trust.
    with pytest.raises(zenoh.ZError):
        zenoh.open(client_config("service", rig.certs, rig.port, rig.tmp, identity="impostor")).close()
    if rig.router is not None:  # the service's own session does not log Zenoh's link errors
        assert rig.router.wait_for("UnknownIssuer", 10), rig.router.output()[-2000:]


# ------------------------------------------------------------------ what each identity may do
def test_viewer_gets_state_health_and_info(rig):
    w = rig.watch("viewer")
    ours = pl.state_key(BOARD)
    assert w.wait(lambda w: sum(1 for k, s in w.states if k == ours and s is not None) > 50, 30), rig.logs()
    assert w.wait(lambda w: commands_rejected(w), 10), "no board health reached the viewer"
    assert (ALIVE, PUT) in w.alive
    replies, _ = query(w.session, pl.info_key(BOARD), {})
    assert [r.ok is not None for r in replies] == [True], replies
    assert json.loads(replies[0].ok.payload.to_bytes())["board"] == BOARD


def test_viewer_commands_have_no_effect(rig):
    truth, w = rig.truth(), rig.watch("viewer")
    assert w.wait(lambda w: commands_rejected(w), 10)
    rejected_before = commands_rejected(w)[-1]
    viewer = w.session
    t_first_ns = time.time_ns()
    durations = []
    for _ in range(5):
        # a valid setpoint (its effect would show in the truth) and an out-of-range one (the
        # service would count it rejected), each as a put and as a query
        for payload in ({"current_a": 0.3}, {"current_a": 5.0}):
            viewer.put(pl.cmd_key(BOARD, "current"), json.dumps(payload))
            replies, dt = query(viewer, pl.cmd_key(BOARD, "current"), payload)
            # denied by the router: no reply at all, neither ok nor error
            assert replies == [], [r.ok or r.err for r in replies]
            durations.append(dt)
    t_last_ns = time.time_ns()
    # a second of the coil's life after the last denied command, and two health records
    assert truth.wait(lambda t: t.truth and t.truth[-1].t0_ns > t_last_ns + 1_000_000_000, 30), rig.logs()
    n_health = len(w.health)
    assert w.wait(lambda w: len(w.health) >= n_health + 2, 10)
    i_mean = mean_truth_current(truth, t_first_ns)
    assert i_mean is not None and abs(i_mean - 0.3) > 0.1, f"the viewer's 0.3 A reached the coil: {i_mean} A"
    assert commands_rejected(w)[-1] == rejected_before, "the service received a viewer's command"
    # the figure deploy/README.md quotes: a denied query ends at once, it does not wait out its timeout
    assert max(durations) < 2.5, durations
    print(
        f"denied cmd query: get() ended after {1e3 * np.median(durations):.1f} ms median "
        f"({1e3 * max(durations):.1f} ms max) of a 5 s timeout, with no reply"
    )


def test_controller_commands_work(rig):
    truth, w = rig.truth(), rig.watch("controller")
    assert w.wait(lambda w: commands_rejected(w), 10)
    rejected_before = commands_rejected(w)[-1]
    t0_ns = time.time_ns()
    replies, _ = query(w.session, pl.cmd_key(BOARD, "current"), {"current_a": 0.1})
    assert [r.ok is not None for r in replies] == [True], [r.err.payload.to_bytes() for r in replies if r.err]
    # a refused value is answered by the service itself: the controller sees why
    replies, _ = query(w.session, pl.cmd_key(BOARD, "current"), {"current_a": 5.0})
    assert len(replies) == 1 and replies[0].err is not None
    assert "outside" in json.loads(replies[0].err.payload.to_bytes())["error"]
    assert truth.wait(
        lambda t: (m := mean_truth_current(t, t0_ns + 300_000_000)) is not None and abs(m - 0.1) < 0.01, 30
    ), (mean_truth_current(truth, t0_ns), rig.logs())
    # the same counter that shows a viewer's commands never arrived moves for the controller's
    assert w.wait(lambda w: commands_rejected(w)[-1] == rejected_before + 1, 10), commands_rejected(w)
    w.session.put(pl.cmd_key(BOARD, "off"), "{}")  # a put is fire-and-forget, and allowed too
    t1_ns = time.time_ns()
    assert truth.wait(lambda t: (m := mean_truth_current(t, t1_ns + 300_000_000)) is not None and abs(m) < 0.01, 30), (
        mean_truth_current(truth, t1_ns)
    )


@pytest.mark.parametrize("identity", ["rogue", "viewer"])
def test_fake_state_and_liveliness_do_not_reach_subscribers(rig, identity):
    """An authenticated node that is not the service cannot publish STATE or liveliness."""
    sub = rig.watch("controller")
    assert sub.wait(lambda w: (ALIVE, PUT) in w.alive and w.states, 30)
    fake = rig.open("viewer", identity=None if identity == "viewer" else identity)
    try:
        fake_board = "sn999"
        # a board that does not exist, and a second token for the real one (it would keep the
        # board "online" after the service withdrew its own; Zenoh shows subscribers one token
        # per key, so only the sn999 one can be checked while the service's is up)
        tokens = [fake.liveliness().declare_token(pl.alive_key(b)) for b in (fake_board, BOARD)]
        record = pl.State(
            flags=int(pl.StateFlags.VALID),
            seq=4242,
            t_ns=time.time_ns(),
            sample_index=MARK,
            position_m=0.00123,
            velocity_m_s=0.0,
            force_ext_n=0.0,
            force_mag_n=0.0,
            inductance_h=0.1,
            resistance_ohm=20.0,
            temperature_c=25.0,
            current_dc_a=0.0,
            voltage_dc_v=0.0,
        )
        for key in (pl.state_key(BOARD), pl.state_key(fake_board)):
            for _ in range(100):
                fake.put(key, pl.encode_state(record))
        # The service's estimates (1 kHz) go on: wait for plenty sent after the last fake.
        n = len(sub.states)
        assert sub.wait(lambda w: len(w.states) > n + 300, 30), rig.logs()
        # Ask for the live tokens until the service's is among them (on a loaded machine the
        # board can go stale for a moment, and the service then withdraws its token): every
        # answer must leave the fake one out.
        deadline = time.monotonic() + 30
        answers = []
        while time.monotonic() < deadline:
            answers.append(
                [str(r.ok.key_expr) for r in sub.session.liveliness().get("solenoid/*/alive", timeout=5.0) if r.ok]
            )
            if ALIVE in answers[-1]:
                break
            time.sleep(0.2)  # the next question; the token's return has no event to wait on here
        for t in tokens:
            t.undeclare()
    finally:
        fake.close()
    fakes = [s for k, s in sub.states if s is None or s.sample_index == MARK or k == pl.state_key(fake_board)]
    assert not fakes, f"{len(fakes)} fake STATE records from {identity} reached a subscriber"
    assert ALIVE in answers[-1], (answers, rig.logs())
    assert not [a for a in answers if pl.alive_key(fake_board) in a], answers
    assert (pl.alive_key(fake_board), PUT) not in sub.alive


def test_the_secure_service_logs_no_exposure_warning(rig):
    assert "started" in rig.service.output()
    assert "any host that can reach it" not in rig.service.output()
