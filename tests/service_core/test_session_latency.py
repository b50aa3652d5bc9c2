"""BoardSession: the host-time mapping subtracts the board's INFO sample_latency_s, and a stream
rate that no longer matches INFO makes the session ask for INFO again."""
import dataclasses

from solenoid_protocol.codec import BoardInfo, InfoCalibration, InfoIdentity, InfoScaling, Status
from solenoid_service.config import parse_config
from solenoid_service.runtime.session import BoardSession


def _info(latency_s: float, rate_sps: int = 20000) -> BoardInfo:
    ident = InfoIdentity(3, 1, 1, 0, 0, 12, 20, 1001, 200000, rate_sps, 3.0, 1000.0)
    scaling = InfoScaling(0.0064453125, 2048.0, 0.000244140625, 2048.0, 12.0, 0.5, 2e-05, latency_s)
    cal = InfoCalibration(0, 33.5, -1.56, 0.0178, 4.55, 50.0, 0.0048, 0.003, 20.0, 25.0, 0.0, 0.005, 0.0106, 0.02,
                          1000.0)
    return BoardInfo(ident, scaling, cal)


def _session(cfg=None) -> BoardSession:
    sent = []
    s = BoardSession(channel=0, node=1, cfg=cfg or parse_config({}), send=lambda m: sent.append(m) or True,
                     make_pipeline=lambda sess: object())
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
