"""BoardSession: the host-time mapping subtracts the board's INFO sample_latency_s and spans
``[clock] window_s``, and a stream rate that no longer matches INFO makes the session ask for INFO
again."""

import dataclasses

import pytest

from solenoid_protocol.codec import BoardInfo, InfoCalibration, InfoIdentity, InfoScaling, Status
from solenoid_service.config import parse_config
from solenoid_service.errors import ConfigError
from solenoid_service.estimate.stream import ClockMapper
from solenoid_service.runtime.session import BoardSession


def _info(latency_s: float, rate_sps: int = 20000) -> BoardInfo:
    ident = InfoIdentity(3, 1, 1, 0, 0, 12, 20, 1001, 200000, rate_sps, 3.0, 1000.0)
    scaling = InfoScaling(0.0064453125, 2048.0, 0.000244140625, 2048.0, 12.0, 0.5, 2e-05, latency_s)
    cal = InfoCalibration(
        0, 33.5, -1.56, 0.0178, 4.55, 50.0, 0.0048, 0.003, 20.0, 25.0, 0.0, 0.005, 0.0106, 0.02, 1000.0
    )
    return BoardInfo(ident, scaling, cal)


def _session(cfg=None) -> BoardSession:
    sent = []
    s = BoardSession(
        channel=0,
        node=1,
        cfg=cfg or parse_config({}),
        send=lambda m: sent.append(m) or True,
        make_pipeline=lambda sess: object(),
    )
    s.sent = sent
    return s


def _mapped_ns(latency_s: float, fixed_s: float = 0.0) -> int:
    cfg = parse_config({"clock": {"fixed_latency_s": fixed_s}})
    s = _session(cfg)
    s._on_info(_info(latency_s))
    for k in range(5):  # frames arriving 2 ms after their last sample's nominal instant
        s.clock.observe(20 * k + 19, 1_000_000_000 + (20 * k + 19) * 50_000 + 2_000_000)
    return int(s.clock.to_host_ns(99))


def test_mapping_subtracts_the_board_latency_and_the_configured_one():
    base = _mapped_ns(0.0)
    assert base - _mapped_ns(0.38e-3) == 380_000
    assert base - _mapped_ns(0.38e-3, fixed_s=0.1e-3) == 480_000


def test_a_bad_latency_is_ignored_not_trusted():
    assert _mapped_ns(5.0) == _mapped_ns(0.0)


def test_stream_rate_change_requests_info_again():
    s = _session()
    s._on_info(_info(0.38e-3, rate_sps=20000))
    assert not s.needs_info
    st = Status(1, 2, 0, 0, 0.0, 0.0, 3.0, 1000, 20000, 25.0, 0, 0, 0, 0, 7, 1000, 500, 0)
    s._on_status(st, 1)
    assert not s.needs_info
    s._on_status(dataclasses.replace(st, stream_rate_sps=10000), 2)
    assert s.needs_info


def _delay_after_step_ns(window_s: float) -> int:
    """Mapped host time minus the true instant, 3 s into a stream whose transport delay was 1 ms for
    its first 0.5 s and 4 ms from then on (a congested bus, say): the window decides how long the
    mapping keeps trusting the old, smaller delay."""
    s = _session(parse_config({"clock": {"window_s": window_s}}))
    s._on_info(_info(0.0))
    fs, t0_ns = 20000, 1_000_000_000
    for k in range(3 * fs // 20):  # one frame per 20 samples, 3 s
        last = 20 * k + 19
        delay_ns = 1_000_000 if last < fs // 2 else 4_000_000
        s.clock.observe(last, t0_ns + last * 50_000 + delay_ns)
    last = 3 * fs - 1
    return int(s.clock.to_host_ns(last)) - (t0_ns + last * 50_000)


def test_clock_window_s_sets_how_long_an_old_minimum_is_kept():
    # With a 1 s window the 1 ms minima have left it 3 s in: the mapping sits on the 4 ms delay.
    # A 4 s window still holds them: its line through the slot minima (two at 1 ms, ten at 4 ms)
    # is pulled below the 4 ms ones, so the mapping stays early by a good part of a millisecond.
    short = _delay_after_step_ns(1.0)
    long = _delay_after_step_ns(4.0)
    assert abs(short - 4_000_000) < 50_000
    assert long < 3_600_000
    s = _session(parse_config({"clock": {"window_s": 4.0}}))
    s._on_info(_info(0.0))
    assert s.clock.n_slots == 16  # 4 s of 0.25 s slots


def test_clock_window_too_short_for_a_drift_fit_is_a_config_error():
    with pytest.raises(ConfigError, match=r"clock\.window_s.*0\.75"):
        parse_config({"clock": {"window_s": 0.5}})
    parse_config({"clock": {"window_s": 0.75}})  # three slots: the shortest that fits a drift
    with pytest.raises(ValueError, match="0.75"):
        ClockMapper.for_window(fs_hz=20000.0, window_s=0.5)
