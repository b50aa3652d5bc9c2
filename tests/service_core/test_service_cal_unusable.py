"""A board whose INFO calibration the service cannot use still comes online and keeps publishing.

The issue's board: its stored quadratic turns over inside its own valid L range. Before, the
service logged one ERROR and published nothing for it (health: offline). Now, end to end in one
process (FakeBoard -> virtual CAN -> Service -> Zenoh -> subscriber): the board comes online,
STATE records flow with CAL_UNUSABLE, NaN position and forces and the coil's finite inductance,
and both its health and the info query carry the reason.
"""

import dataclasses
import json
import math
import threading

import pytest
import zenoh

from solenoid_protocol import InfoCalibration
from solenoid_protocol import payloads as pl

from .fakeboard import FakeBoard, l_of_x, service_on_virtual_bus
from .test_service_fakeboard import wait_for, zcfg

PORT = 17533
# The vertex of x = aL^2 + bL + c, L = -b / 2a = 1.56 / 67 = 23.3 mH, lies inside [l_of_x(5 mm), 30 mH].
L_MAX_NON_MONOTONE_H = 0.030


class NonMonotoneBoard(FakeBoard):
    """A FakeBoard whose INFO page 2 states an L range that spans the parabola's vertex."""

    def info_calibration(self) -> InfoCalibration:
        return dataclasses.replace(super().info_calibration(), l_max_h=L_MAX_NON_MONOTONE_H)


@pytest.fixture
def rig(request):
    with service_on_virtual_bus(f"fake-{request.node.name}", PORT, board_cls=NonMonotoneBoard) as (svc, board):
        client = zenoh.open(zcfg(connect=[f"tcp/127.0.0.1:{PORT}"]))
        yield svc, board, client
        client.close()


def test_unusable_info_calibration_is_reported_and_the_board_keeps_publishing(rig):
    svc, board, client = rig
    states, healths = [], []
    got = threading.Event()

    def on_state(s):
        states.append(pl.decode_state(s.payload.to_bytes()))
        if len(states) >= 60:
            got.set()

    sub = client.declare_subscriber("solenoid/sn4242/state", on_state)
    hsub = client.declare_subscriber(
        "solenoid/sn4242/health", lambda s: healths.append(json.loads(s.payload.to_bytes()))
    )
    alive = []
    live = client.liveliness().declare_subscriber("solenoid/*/alive", lambda s: alive.append((str(s.key_expr), s.kind)))
    board.status()
    assert wait_for(lambda: any(type(c).__name__ == "StreamControl" for c in board.commands), step=board.poll)
    # Frames in small bursts with heartbeats, as from a board, until enough estimates have arrived.
    assert wait_for(got.is_set, timeout=20.0, step=lambda: (board.status(), board.frames(5), board.poll()))
    tail = states[-30:]
    assert all(
        s.flags & pl.StateFlags.CAL_UNUSABLE and s.flags & pl.StateFlags.NO_ESTIMATE and not s.valid for s in tail
    )
    assert all(math.isnan(s.position_m) and math.isnan(s.force_ext_n) for s in tail)
    # the coil is still measured: the fake board's coil sits at x = 3 mm on the paper's curve
    assert all(abs(s.inductance_h - l_of_x(0.003)) < 1e-3 * l_of_x(0.003) for s in tail)
    assert all(abs(s.current_dc_a - 0.1) < 2e-3 and math.isfinite(s.temperature_c) for s in tail)
    assert wait_for(lambda: ("solenoid/sn4242/alive", zenoh.SampleKind.PUT) in alive, timeout=5.0)
    # health (1 Hz) and the info query say why
    assert wait_for(
        lambda: any(h.get("calibration") for h in healths),
        timeout=5.0,
        step=lambda: (board.status(), board.frames(2), board.poll()),
    )
    health = [h for h in healths if h.get("calibration")][-1]
    assert health["online"] is True
    assert health["calibration"]["usable"] is False and health["calibration"]["source"] == "INFO"
    assert "not monotonic" in health["calibration"]["error"]
    replies = list(client.get("solenoid/sn4242/info", timeout=2.0))
    info = json.loads(replies[0].ok.payload.to_bytes())
    assert info["calibration"]["usable"] is False and "not monotonic" in info["calibration"]["error"]
    assert info["calibration"]["toml"] is None
    assert info["info"]["calibration"]["l_max_h"] == pytest.approx(L_MAX_NON_MONOTONE_H)
    sub.undeclare()
    hsub.undeclare()
    live.undeclare()
