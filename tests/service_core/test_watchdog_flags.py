"""The board's command watchdog stops the DC drive, never sensing (PROTOCOL.md 4.6).

A STATUS whose only latched fault is ``watchdog_timeout`` leaves estimates VALID and marks them
DRIVE_WATCHDOG; any other fault bit still sets BOARD_FAULT (and clears VALID). The per-board
health reports the state, the number of watchdog events and whether the drive is forced off.
"""

import numpy as np
import pytest

from solenoid_protocol import (
    BoardInfo,
    BoardState,
    ClearFaults,
    DriveMode,
    FaultCode,
    InfoCalibration,
    InfoIdentity,
    InfoScaling,
    SetExcitation,
    SetWatchdog,
    Status,
    StreamControl,
)
from solenoid_protocol.payloads import StateFlags
from solenoid_service.config import KeepaliveConfig, ServiceConfig
from solenoid_service.estimate.models import Calibration
from solenoid_service.estimate.stream import ClockMapper
from solenoid_service.runtime.pipeline import BoardPipeline
from solenoid_service.runtime.session import BoardSession

from .fakeboard import A_CAL, B_CAL, C_CAL, I_LSB, V_LSB, FakeBoard, l_of_x

INFO = BoardInfo(
    InfoIdentity(3, 1, 1, 0, 0, 12, 20, 7, 200000, 20000, 3.0, 1000.0),
    InfoScaling(V_LSB, 2048.0, I_LSB, 2048.0, 12.0, 0.5, 20e-6),
    InfoCalibration(
        1, A_CAL, B_CAL, C_CAL, 4.55, 50.0, 0.0048, 0.003, 20.0, 20.0, 0.0, 0.005, l_of_x(0.005), l_of_x(0.0), 1000.0
    ),
)
WD = FaultCode.WATCHDOG_TIMEOUT.bit


def status(state: BoardState, fault_bits: int, heartbeat_seq: int = 0) -> Status:
    return Status(
        protocol_version=1,
        state=int(state),
        drive_mode=int(DriveMode.OFF),
        fault_bits=fault_bits,
        voltage_setpoint_v=0.0,
        current_setpoint_a=0.0,
        exc_amplitude_v=3.0,
        exc_frequency_hz=1000,
        stream_rate_sps=20000,
        board_temperature_c=25.0,
        tx_overruns=0,
        cmd_accepted=3,
        cmd_rejected=0,
        last_reject_code=0,
        boot_id=7,
        sample_counter=0,
        watchdog_timeout_ms=500,
        heartbeat_seq=heartbeat_seq,
    )


def estimates(st: Status | None, n_frames: int = 100):
    """Drive-off coil (V_dc = 0, impedance method needs no DC current) fed with ``st`` as the heartbeat."""
    fb = FakeBoard(bus=None, x_m=0.003, v_dc=0.0)
    v, i = fb.waveform(0, 20 * n_frames)
    vc = np.clip(np.round(v / V_LSB + 2048), 0, 4095).astype(np.uint16)
    ic = np.clip(np.round(i / I_LSB + 2048), 0, 4095).astype(np.uint16)
    p = BoardPipeline(INFO, Calibration.from_info(INFO.calibration), fs_hz=20000, f_carrier_hz=1000)
    clock = ClockMapper(fs_hz=20000)
    clock.observe(19, 10**18)
    out = []
    for k in range(n_frames):
        out += p.feed(
            20 * k, vc[20 * k : 20 * k + 20], ic[20 * k : 20 * k + 20], after_gap=False, status=st, clock=clock
        )
    return out[40:]  # past WARMUP


def test_watchdog_alone_keeps_estimates_valid_and_says_so():
    st = estimates(status(BoardState.WATCHDOG_TIMEOUT, WD))
    assert len(st) > 20
    assert all(s.valid for s in st)
    assert all(s.flags & StateFlags.DRIVE_WATCHDOG for s in st)
    assert not any(s.flags & StateFlags.BOARD_FAULT for s in st)
    # the numbers are the same as without the watchdog: it changes the flag, nothing else
    ref = estimates(status(BoardState.STREAMING, 0))
    assert [s.position_m for s in st] == [s.position_m for s in ref]
    assert not any(s.flags & StateFlags.DRIVE_WATCHDOG for s in ref)


@pytest.mark.slow
@pytest.mark.parametrize("code", [c for c in FaultCode if c is not FaultCode.WATCHDOG_TIMEOUT])
def test_other_faults_still_invalidate(code):
    alone = estimates(status(BoardState.FAULT, code.bit))
    assert all(s.flags & StateFlags.BOARD_FAULT and not s.valid for s in alone)
    assert not any(s.flags & StateFlags.DRIVE_WATCHDOG for s in alone)
    both = estimates(status(BoardState.FAULT, code.bit | WD))
    assert all(s.flags & StateFlags.BOARD_FAULT and s.flags & StateFlags.DRIVE_WATCHDOG and not s.valid for s in both)


def test_drive_watchdog_is_not_invalidating():
    from solenoid_protocol.payloads import INVALIDATING

    assert StateFlags.DRIVE_WATCHDOG == 1 << 9
    assert not StateFlags.DRIVE_WATCHDOG & INVALIDATING


# ---------------------------------------------------------------- session: health and configuration
def session(sent: list) -> BoardSession:
    def send(msg):
        sent.append(msg)
        return True

    return BoardSession(channel=0, node=1, cfg=ServiceConfig(), send=send)


def test_health_counts_watchdog_events_once_each():
    sess = session([])
    seq = iter(range(1000))

    def hb(state, bits):
        sess.on_message(status(state, bits, next(seq) & 0xFF), 1)

    hb(BoardState.STREAMING, 0)
    h = sess.health()
    assert h["state"] == "streaming"
    assert h["watchdog"] == {"timeout_ms": 500, "expired": False, "events": 0, "keepalive": False}
    assert h["drive_forced_off"] is False
    for _ in range(3):  # one event, repeated in every heartbeat while it lasts
        hb(BoardState.WATCHDOG_TIMEOUT, WD)
    h = sess.health()
    assert h["state"] == "watchdog_timeout"
    assert h["watchdog"]["expired"] is True and h["watchdog"]["events"] == 1
    assert h["drive_forced_off"] is True
    hb(BoardState.STREAMING, 0)  # a controller cleared it
    hb(BoardState.WATCHDOG_TIMEOUT, WD)  # and went quiet again
    hb(BoardState.FAULT, WD | FaultCode.OVER_TEMPERATURE.bit)
    h = sess.health()
    assert h["watchdog"]["events"] == 2 and h["watchdog"]["expired"] is True
    assert h["state"] == "fault" and h["drive_forced_off"] is True


def test_configuring_a_board_in_watchdog_timeout_clears_it_first():
    # The board rejects CMD_SET_EXCITATION in watchdog_timeout (PROTOCOL.md 4.5); leaving that state
    # leaves the drive off, so clearing it is safe and lets the excitation be set.
    sent: list = []
    sess = session(sent)
    sess.on_message(status(BoardState.WATCHDOG_TIMEOUT, WD), 1)
    sess.configure_board()
    assert sent[0] == ClearFaults(WD)
    assert [type(m) for m in sent[1:]] == [SetWatchdog, SetExcitation, StreamControl]
    sent.clear()
    sess.on_message(status(BoardState.STREAMING, 0), 2)
    sess.configure_board()
    assert [type(m) for m in sent] == [SetWatchdog, SetExcitation, StreamControl]


def test_drive_off_bound_follows_the_keepalive_config():
    k = KeepaliveConfig()
    # 0.5 s controller timeout + 0.1 s keep-alive period + 0.5 s board watchdog + 0.1 s ramp (PROTOCOL.md 4.4)
    assert k.drive_off_bound_s() == pytest.approx(1.2)
    assert KeepaliveConfig(controller_timeout_s=2.0, board_watchdog_ms=1000).drive_off_bound_s(
        ramp_s=0.01
    ) == pytest.approx(2.0 + 0.1 + 1.0 + 0.01)
    assert KeepaliveConfig(board_watchdog_ms=0).drive_off_bound_s() is None  # no watchdog: no bound
    assert KeepaliveConfig(mode="always").drive_off_bound_s() is None  # kept alive while the service runs
