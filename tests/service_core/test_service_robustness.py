"""The service under a failing bus, classic CAN frames, garbage, and its keep-alive policy."""

import io
import json
import logging
import os
import subprocess
import sys
import time

import can
import pytest
import zenoh

from solenoid_protocol import KeepAlive, SetDrive
from solenoid_protocol import payloads as pl
from solenoid_service.config import parse_config
from solenoid_service.errors import BusError
from solenoid_service.logsetup import JournalFormatter, RateLimitFilter, setup_logging
from solenoid_service.runtime import canbus
from solenoid_service.runtime.service import Service

from .fakeboard import FakeBoard
from .test_service_fakeboard import wait_for, zcfg


class FlakyBus(can.BusABC):
    """Wraps a virtual bus; its first recv raises as a vanished interface would."""

    def __init__(self, inner):
        super().__init__(channel=inner.channel_info)
        self.inner = inner
        self.failed = False

    def _recv_internal(self, timeout):
        if not self.failed:
            self.failed = True
            raise can.CanOperationError("Network is down (simulated)")
        return self.inner._recv_internal(timeout)

    def send(self, msg, timeout=None):
        self.inner.send(msg, timeout)

    def shutdown(self):
        super().shutdown()
        self.inner.shutdown()


def test_vanishing_interface_is_reported_and_reopened(monkeypatch, caplog):
    chan = "flaky"
    opened = []

    def fake_open(ch):
        opened.append(ch)
        if len(opened) == 1:
            raise BusError("cannot open CAN channel virtual:flaky: No such device (simulated)")
        inner = can.Bus(interface="virtual", channel=chan)
        return FlakyBus(inner) if len(opened) == 2 else inner

    monkeypatch.setattr(canbus, "open_bus", fake_open)  # what Buses.open calls
    board_bus = can.Bus(interface="virtual", channel=chan)
    cfg = parse_config(
        {"can": [{"interface": "virtual", "channel": chan}], "zenoh": {"listen": ["tcp/127.0.0.1:17491"]}}
    )
    caplog.set_level(logging.INFO)
    with Service(cfg) as svc:
        board = FakeBoard(board_bus)
        # open fails -> retried; the reopened bus fails on first recv -> closed and reopened again
        assert wait_for(lambda: len(opened) >= 3, timeout=10)
        assert wait_for(
            lambda: svc.sessions and next(iter(svc.sessions.values())).ready,
            step=lambda: (board.status(), board.poll()),
            timeout=10,
        )
        st = svc.channel_stats[0]
        assert st.errors >= 2 and "Network is down" in st.last_error
    msgs = " ".join(r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR)
    assert "No such device" in msgs and "Network is down" in msgs
    board_bus.shutdown()


def test_classic_frames_and_garbage_are_counted_not_fatal():
    chan = "garbage"
    board_bus = can.Bus(interface="virtual", channel=chan)
    svc_bus = can.Bus(interface="virtual", channel=chan)
    cfg = parse_config(
        {"can": [{"interface": "virtual", "channel": chan}], "zenoh": {"listen": ["tcp/127.0.0.1:17492"]}}
    )
    with Service(cfg, buses=[svc_bus]) as svc:
        board = FakeBoard(board_bus)
        board.status()
        assert wait_for(lambda: svc.sessions and next(iter(svc.sessions.values())).ready, step=board.poll)
        sess = next(iter(svc.sessions.values()))
        # a CAN 2.0 frame from the board, a SAMPLES frame of the wrong length, an unknown id, random STATUS bytes
        board_bus.send(can.Message(arbitration_id=0x401, data=bytes(8), is_fd=False, is_extended_id=False))
        board_bus.send(can.Message(arbitration_id=0x201, data=bytes(12), is_fd=True, is_extended_id=False))
        board_bus.send(can.Message(arbitration_id=0x7E1, data=bytes(8), is_fd=True, is_extended_id=False))
        board_bus.send(can.Message(arbitration_id=0x401, data=bytes([0xFF] * 32), is_fd=True, is_extended_id=False))
        board_bus.send(can.Message(arbitration_id=0x1234567, data=bytes(8), is_fd=True, is_extended_id=True))
        assert wait_for(
            lambda: (
                sess.counters.classic_frames == 1
                and sess.counters.decode_errors >= 2
                and svc.channel_stats[0].unknown_ids >= 2
            )
        )
        # ... and the stream goes on
        n = sess.counters.estimates
        board.status()
        board.frames(20)
        assert wait_for(lambda: sess.counters.estimates > n + 10)
    board_bus.shutdown()
    svc_bus.shutdown()


def test_keepalive_only_while_a_controller_commands():
    chan = "keepalive"
    board_bus = can.Bus(interface="virtual", channel=chan)
    svc_bus = can.Bus(interface="virtual", channel=chan)
    cfg = parse_config(
        {
            "can": [{"interface": "virtual", "channel": chan}],
            "zenoh": {"listen": ["tcp/127.0.0.1:17493"]},
            "keepalive": {"mode": "controller", "period_s": 0.05, "controller_timeout_s": 0.3},
        }
    )
    with Service(cfg, buses=[svc_bus]) as svc:
        client = zenoh.open(zcfg(connect=["tcp/127.0.0.1:17493"]))
        board = FakeBoard(board_bus)

        def beat():  # a live board: heartbeat and samples keep coming
            board.status()
            board.frames(2)
            board.poll()

        board.status()
        assert wait_for(lambda: svc.sessions and next(iter(svc.sessions.values())).ready, step=beat)
        board.commands.clear()
        # no controller: no keep-alives for a while (so the board's watchdog would drop its drive)
        wait_for(lambda: False, timeout=0.5, step=beat)
        assert not any(isinstance(c, KeepAlive) for c in board.commands)
        r = list(client.get(pl.cmd_key("sn4242", "current"), payload=json.dumps({"current_a": 0.05}), timeout=2))
        assert r[0].ok is not None
        assert wait_for(lambda: sum(isinstance(c, KeepAlive) for c in board.commands) >= 3, step=beat)
        # the controller goes quiet: keep-alives stop after controller_timeout_s
        wait_for(lambda: False, timeout=0.6, step=beat)
        n = sum(isinstance(c, KeepAlive) for c in board.commands)
        wait_for(lambda: False, timeout=0.4, step=beat)
        assert sum(isinstance(c, KeepAlive) for c in board.commands) == n
        assert any(isinstance(c, SetDrive) for c in board.commands)
        client.close()
    board_bus.shutdown()
    svc_bus.shutdown()


def test_health_is_published():
    chan = "health"
    board_bus = can.Bus(interface="virtual", channel=chan)
    svc_bus = can.Bus(interface="virtual", channel=chan)
    cfg = parse_config(
        {
            "can": [{"interface": "virtual", "channel": chan}],
            "service": {"name": "hs"},
            "zenoh": {"listen": ["tcp/127.0.0.1:17494"]},
        }
    )
    got = {}
    with Service(cfg, buses=[svc_bus]):
        client = zenoh.open(zcfg(connect=["tcp/127.0.0.1:17494"]))
        sub = client.declare_subscriber(
            "solenoid/**/health", lambda s: got.__setitem__(str(s.key_expr), json.loads(s.payload.to_bytes()))
        )
        board = FakeBoard(board_bus)

        def pump():
            board.status()
            board.frames(5)
            board.poll()

        assert wait_for(
            lambda: "solenoid/sn4242/health" in got and "solenoid/service/hs/health" in got, timeout=6, step=pump
        )
        b = got["solenoid/sn4242/health"]
        assert b["online"] and b["frames"]["samples"] > 0 and b["estimates"] > 0
        s = got["solenoid/service/hs/health"]
        assert (
            s["latency_ms"]["p50"] is not None and 0 <= s["cpu_fraction"] <= os.cpu_count() + 0.5
        )  # whole process, all threads
        sub.undeclare()
        client.close()
    board_bus.shutdown()
    svc_bus.shutdown()


def test_journal_format_and_rate_limit():
    rec = logging.LogRecord("solenoid_service", logging.WARNING, __file__, 1, "board %s: bad frame", ("x",), None)
    assert JournalFormatter("%(message)s").format(rec) == "<4>solenoid_service: board x: bad frame"
    f = RateLimitFilter(period_s=60, burst=3)
    passed = [f.filter(logging.LogRecord("a", logging.WARNING, "", 1, "same %d", (i,), None)) for i in range(10)]
    assert passed == [True] * 3 + [False] * 7
    buf = io.StringIO()
    import os

    os.environ["JOURNAL_STREAM"] = "8:1234"
    try:
        setup_logging("info", stream=buf)
        logging.getLogger("solenoid_service").info("hello")
    finally:
        del os.environ["JOURNAL_STREAM"]
        setup_logging("warning")
    assert buf.getvalue() == "<6>solenoid_service: hello\n"  # no timestamp: journald adds its own


@pytest.mark.parametrize(
    "args,code,text",
    [
        (["--help"], 0, "Sensorless position/force"),
        (["--version"], 0, "solenoid-service 0.1.0"),
        (["--config", "/nonexistent.toml"], 2, "cannot read config"),
        (["--bogus"], 2, "unrecognized arguments"),
    ],
)
def test_cli_arguments(args, code, text):
    p = subprocess.run([sys.executable, "-m", "solenoid_service", *args], capture_output=True, text=True, timeout=60)
    assert p.returncode == code
    assert text in p.stdout + p.stderr


def test_cli_bad_config_names_the_key(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[estimation]\ninductance_method = "magic"\n')
    p = subprocess.run(
        [sys.executable, "-m", "solenoid_service", "--config", str(cfg)], capture_output=True, text=True, timeout=60
    )
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "estimation.inductance_method" in lines[0]


@pytest.mark.slow
def test_monitor_shows_boards(tmp_path):
    chan = "monitor"
    board_bus = can.Bus(interface="virtual", channel=chan)
    svc_bus = can.Bus(interface="virtual", channel=chan)
    cfg = parse_config(
        {"can": [{"interface": "virtual", "channel": chan}], "zenoh": {"listen": ["tcp/127.0.0.1:17495"]}}
    )
    with Service(cfg, buses=[svc_bus]) as svc:
        board = FakeBoard(board_bus)
        board.status()
        assert wait_for(lambda: svc.sessions and next(iter(svc.sessions.values())).ready, step=board.poll)
        mon = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "solenoid_service.tools.monitor",
                "--json",
                "--period",
                "0.3",
                "--duration",
                "60",
                "--zenoh-connect",
                "tcp/127.0.0.1:17495",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            rows = []
            deadline = time.monotonic() + 30
            import selectors

            sel = selectors.DefaultSelector()
            sel.register(mon.stdout, selectors.EVENT_READ)
            while time.monotonic() < deadline and not any("position_mm" in r for r in rows):
                board.status()
                board.frames(20)
                board.poll()
                if sel.select(timeout=0.05):
                    rows.append(json.loads(mon.stdout.readline()))
            row = next(r for r in rows if "position_mm" in r)
            assert row["board"] == "sn4242" and row["online"] is True
            assert abs(row["position_mm"] - 3.0) < 0.02
        finally:
            mon.terminate()
            mon.wait(60)  # exit after SIGTERM, on a loaded box
    board_bus.shutdown()
    svc_bus.shutdown()


def test_default_config_opens_its_virtual_channel():
    """The built-in default (python-can `virtual`) must pass the CAN FD check."""
    from solenoid_service.config import ServiceConfig
    from solenoid_service.runtime.canbus import open_bus

    bus = open_bus(ServiceConfig().can[0])
    try:
        assert bus.protocol == can.CanProtocol.CAN_FD
    finally:
        bus.shutdown()


def test_classic_only_interface_is_refused_loudly():
    from solenoid_service.config import CanChannelConfig
    from solenoid_service.runtime.canbus import open_bus

    with pytest.raises(BusError, match="classical CAN 2.0 only"):
        open_bus(CanChannelConfig(interface="virtual", channel="classic", options={"protocol": can.CanProtocol.CAN_20}))
