"""Zenoh payloads (payloads.py): STATE v1 / TRUTH v1 round trips, bad input, keys, JSON."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from proto_strategies import SETTINGS

from solenoid_protocol import payloads as pl
from solenoid_protocol.errors import DecodeError, EncodeRangeError, FrameLengthError, UnsupportedVersionError

f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)

states = st.builds(
    pl.State,
    flags=st.integers(0, 0xFFFF),
    seq=st.integers(0, 0xFFFFFFFF),
    t_ns=st.integers(-(1 << 63), (1 << 63) - 1),
    sample_index=st.integers(0, (1 << 64) - 1),
    position_m=f32,
    velocity_m_s=f32,
    force_ext_n=f32,
    force_mag_n=f32,
    inductance_h=f32,
    resistance_ohm=f32,
    temperature_c=f32,
    current_dc_a=f32,
    voltage_dc_v=f32,
)


@pytest.mark.slow
@SETTINGS
@given(s=states)
def test_state_round_trip(s):
    data = pl.encode_state(s)
    assert len(data) == pl.STATE_SIZE == 64 and data[0] == pl.STATE_VERSION
    assert pl.decode_state(data) == s
    # the structured dtype reads the same bytes the same way (PROTOCOL.md documents both)
    arr = pl.decode_states([data, data])
    assert arr.shape == (2,) and arr["sample_index"][1] == s.sample_index
    assert arr["t_ns"][0] == s.t_ns and arr["flags"][0] == s.flags
    assert np.float32(arr["force_ext_n"][0]) == np.float32(s.force_ext_n)


def test_state_golden_bytes():
    s = pl.State(
        flags=pl.StateFlags.VALID | pl.StateFlags.PREDICTED,
        seq=7,
        t_ns=1_700_000_000_123_456_789,
        sample_index=0x0102030405,
        position_m=0.0025,
        velocity_m_s=0.0,
        force_ext_n=0.0392,
        force_mag_n=0.0,
        inductance_h=0.015,
        resistance_ohm=20.0,
        temperature_c=25.0,
        current_dc_a=0.1,
        voltage_dc_v=2.0,
    )
    data = pl.encode_state(s)
    # byte 0 version 01, byte 1 reserved 00, flags VALID | PREDICTED = 0x0101 -> 01 01, seq 7 -> 07 00 00 00
    assert data[:8] == bytes.fromhex("0100010107000000")
    # t_ns little-endian i64 at 8, sample_index u64 at 16: 0x0102030405 -> 05 04 03 02 01 00 00 00
    assert data[8:16] == (1_700_000_000_123_456_789).to_bytes(8, "little")
    assert data[16:24] == bytes.fromhex("0504030201000000")
    # f32 20.0 = 0x41A00000 at offset 44 (resistance_ohm); reserved u32 at 60 is zero
    assert data[44:48] == bytes.fromhex("0000a041") and data[60:] == b"\x00" * 4
    assert struct.unpack_from("<f", data, 24)[0] == pytest.approx(0.0025, rel=1e-7)


def test_state_seq_wraps():
    s = pl.State(0, (1 << 32) + 5, 0, 0, *([0.0] * 9))
    assert pl.decode_state(pl.encode_state(s)).seq == 5


def test_state_bad_input():
    good = pl.encode_state(pl.State(1, 0, 0, 0, *([0.0] * 9)))
    with pytest.raises(FrameLengthError):
        pl.decode_state(b"")
    with pytest.raises(FrameLengthError):
        pl.decode_state(good[:-1])
    with pytest.raises(FrameLengthError):
        pl.decode_state(good + b"\x00")
    with pytest.raises(UnsupportedVersionError) as err:
        pl.decode_state(b"\x02" + good[1:])
    assert err.value.version == 2
    with pytest.raises(FrameLengthError):
        pl.decode_states([good, good[:10]])
    with pytest.raises(UnsupportedVersionError):
        pl.decode_states([good, b"\x09" + good[1:]])
    assert pl.decode_states([]).shape == (0,)


@pytest.mark.parametrize(
    "field, value",
    [("flags", 0x10000), ("flags", -1), ("t_ns", 1 << 63), ("sample_index", -1), ("sample_index", 1 << 64)],
)
def test_state_encode_out_of_range(field, value):
    kwargs = dict(flags=0, seq=0, t_ns=0, sample_index=0) | {field: value}
    with pytest.raises(EncodeRangeError) as err:
        pl.encode_state(
            pl.State(
                **kwargs,
                **{k: 0.0 for k in pl.State.__dataclass_fields__ if k not in ("flags", "seq", "t_ns", "sample_index")},
            )
        )
    assert err.value.field == field


def test_state_flags():
    assert not pl.INVALIDATING & (pl.StateFlags.VALID | pl.StateFlags.PREDICTED)
    s = pl.State(int(pl.StateFlags.VALID), 0, 0, 0, *([0.0] * 9))
    assert s.valid and not pl.State(int(pl.StateFlags.STALE), 0, 0, 0, *([0.0] * 9)).valid


@SETTINGS
@given(
    n=st.integers(0, 50),
    t0=st.integers(-(1 << 62), 1 << 62),
    dt=st.integers(0, 0xFFFFFFFF),
    idx0=st.integers(0, (1 << 40)),
    seed=st.integers(0, 2**32 - 1),
)
def test_truth_round_trip(n, t0, dt, idx0, seed):
    rng = np.random.default_rng(seed)
    data = {f: rng.normal(size=n).astype(np.float32).astype(np.float64) for f in pl.TRUTH_FIELDS}
    payload = pl.encode_truth(pl.TruthBlock(t0, dt, idx0, data))
    assert len(payload) == 24 + 4 * len(pl.TRUTH_FIELDS) * n
    back = pl.decode_truth(payload)
    assert (back.t0_ns, back.dt_ns, back.sample_index0) == (t0, dt, idx0 & 0xFFFFFFFF)
    for f in pl.TRUTH_FIELDS:
        assert np.array_equal(back.data[f], data[f])
    if n:  # (t0 kept within +-2^62 so t0 + 49 dt cannot overflow int64)
        assert back.t_ns[-1] == t0 + dt * (n - 1)


def test_truth_bad_input():
    block = pl.TruthBlock(0, 5000, 0, {f: np.zeros(3) for f in pl.TRUTH_FIELDS})
    payload = pl.encode_truth(block)
    with pytest.raises(FrameLengthError):
        pl.decode_truth(payload[:10])
    with pytest.raises(FrameLengthError):
        pl.decode_truth(payload[:-1])
    with pytest.raises(UnsupportedVersionError):
        pl.decode_truth(b"\x02" + payload[1:])
    with pytest.raises(FrameLengthError):  # n_fields says 6
        pl.decode_truth(payload[:1] + b"\x06" + payload[2:])
    with pytest.raises(ValueError):
        pl.encode_truth(pl.TruthBlock(0, 1, 0, {f: np.zeros(3 if f != "current_a" else 4) for f in pl.TRUTH_FIELDS}))
    with pytest.raises(ValueError):
        pl.encode_truth(pl.TruthBlock(0, 1, 0, {"position_m": np.zeros(3)}))
    with pytest.raises(EncodeRangeError):
        pl.encode_truth(pl.TruthBlock(0, 1, 0, {f: np.zeros(70_000) for f in pl.TRUTH_FIELDS}))
    with pytest.raises(EncodeRangeError):
        pl.encode_truth(pl.TruthBlock(0, -1, 0, {f: np.zeros(1) for f in pl.TRUTH_FIELDS}))


def test_keys():
    assert pl.state_key("sn12") == "solenoid/sn12/state"
    assert pl.cmd_key("sn12", "current", prefix="lab") == "lab/sn12/cmd/current"
    assert pl.truth_key("sn12") == "solenoid-truth/sn12/truth"
    assert pl.service_health_key("svc") == "solenoid/service/svc/health"
    with pytest.raises(ValueError):
        pl.cmd_key("sn12", "explode")


def test_json_helpers():
    obj = {"a": np.int64(3), "b": np.float32(0.5), "c": np.arange(3), "d": pl.State(1, 0, 0, 0, *([0.0] * 9))}
    assert pl.decode_json(pl.encode_json(obj)) == {
        "a": 3,
        "b": 0.5,
        "c": [0, 1, 2],
        "d": pl.decode_json(pl.encode_json(obj["d"])),
    }
    with pytest.raises(ValueError):
        pl.encode_json({"x": float("nan")})  # JSON has no NaN
    with pytest.raises(DecodeError):
        pl.decode_json(b"{not json")
    with pytest.raises(DecodeError):
        pl.decode_json(b"\xff\xfe")
