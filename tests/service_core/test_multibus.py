"""Several buses per service, several boards per bus: each board found, named and estimated on its own."""

import can

from solenoid_service.config import parse_config
from solenoid_service.runtime.service import Service

from .fakeboard import FakeBoard
from .test_service_fakeboard import wait_for


def test_two_buses_three_boards():
    chans = ["multi-a", "multi-b"]
    # one bus handle per fake board: a board drains its handle, so two boards must not share one
    board_buses = [can.Bus(interface="virtual", channel=c) for c in (chans[0], chans[0], chans[1])]
    svc_buses = [can.Bus(interface="virtual", channel=c) for c in chans]
    cfg = parse_config(
        {
            "can": [{"interface": "virtual", "channel": c} for c in chans],
            "zenoh": {"listen": ["tcp/127.0.0.1:17498"]},
            "board": [{"serial": 303, "name": "right-finger"}],
        }
    )
    boards = [
        FakeBoard(board_buses[0], node=1, serial=101, x_m=0.002),
        FakeBoard(board_buses[1], node=2, serial=202, x_m=0.0025),
        FakeBoard(board_buses[2], node=1, serial=303, x_m=0.0035),
    ]
    with Service(cfg, buses=svc_buses) as svc:

        def pump():
            for b in boards:
                b.status()
                b.frames(5)
                b.poll()

        assert wait_for(
            lambda: len(svc.sessions) == 3 and all(s.counters.estimates > 60 for s in svc.sessions.values()),
            timeout=40,
            step=pump,
        ), [
            (s.name, s.counters.estimates, s.counters.samples_frames, s.tracker.counters.__dict__)
            for s in svc.sessions.values()
        ]
        by_name = {s.name: s for s in svc.sessions.values()}
        assert set(by_name) == {"sn101", "sn202", "right-finger"}
        assert (by_name["sn101"].channel, by_name["sn202"].channel, by_name["right-finger"].channel) == (0, 0, 1)
        for name, x in (("sn101", 0.002), ("sn202", 0.0025), ("right-finger", 0.0035)):
            est = by_name[name].last_estimate
            assert est.valid and abs(est.position_m - x) < 10e-6, (name, est)
    for b in board_buses + svc_buses:
        b.shutdown()
