"""The codec and cantools (reading the same DBC) agree, both ways, on random values of every message.

For the low-rate messages the codec wraps cantools, so this mostly guards the
dataclass <-> signal mapping, scaling and the range checks; for SAMPLES the
numpy fast path is independent of cantools and this is the proof they are equal.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from proto_strategies import (
    DB,
    NON_SAMPLES_CLASSES,
    SETTINGS,
    dbc_message,
    f32_bits,
    message_and_raw,
    node_ids,
    samples_and_raw,
)

from solenoid_protocol import codec


def _raw_of(cantools_raw: dict, sig) -> int | float:
    return f32_bits(cantools_raw[sig.name]) if sig.is_float else int(cantools_raw[sig.name])


def _expected_raw(raws: dict, msg_cls) -> dict:
    sigs = {s.name: s for s in dbc_message(msg_cls).signals}
    return {k: (f32_bits(v) if sigs[k].is_float else int(v)) for k, v in raws.items()}


@pytest.mark.slow
@pytest.mark.parametrize("cls", NON_SAMPLES_CLASSES, ids=lambda c: c.__name__)
@SETTINGS
@given(data=st.data(), node=node_ids)
def test_codec_encode_cantools_decode(cls, data, node):
    msg, raws = data.draw(message_and_raw(cls))
    arb_id, payload = codec.encode(msg, node)
    dbc_msg = DB.get_message_by_frame_id(arb_id & ~0x1F)
    assert dbc_msg.name == cls.DBC_NAME and arb_id & 0x1F == node
    decoded = dbc_msg.decode(payload, decode_choices=False, scaling=False)
    sigs = {s.name: s for s in dbc_msg.signals}
    assert {k: _raw_of(decoded, sigs[k]) for k in raws} == _expected_raw(raws, cls)
    if hasattr(cls, "PAGE"):
        assert decoded["info_page"] == cls.PAGE


@pytest.mark.slow
@pytest.mark.parametrize("cls", NON_SAMPLES_CLASSES, ids=lambda c: c.__name__)
@SETTINGS
@given(data=st.data(), node=node_ids)
def test_cantools_encode_codec_decode(cls, data, node):
    msg, raws = data.draw(message_and_raw(cls))
    dbc_msg = dbc_message(cls)
    values = dict(raws)
    if hasattr(cls, "PAGE"):
        values["info_page"] = int(cls.PAGE)
    payload = dbc_msg.encode(values, scaling=False, strict=True)
    got_node, got = codec.decode(dbc_msg.frame_id | node, payload)
    assert got_node == node
    assert got == msg


@pytest.mark.slow
@SETTINGS
@given(pair=samples_and_raw(), node=node_ids)
def test_samples_codec_encode_cantools_decode(pair, node):
    msg, raws = pair
    arb_id, payload = codec.encode(msg, node)
    assert arb_id == 0x200 | node
    assert DB.get_message_by_name("SAMPLES").decode(payload, scaling=False) == raws


@pytest.mark.slow
@SETTINGS
@given(pair=samples_and_raw(), node=node_ids)
def test_samples_cantools_encode_codec_decode(pair, node):
    msg, raws = pair
    payload = DB.get_message_by_name("SAMPLES").encode(raws, strict=True)
    assert codec.decode(0x200 | node, payload) == (node, msg)
    # the batch encoder writes exactly cantools' bytes
    assert codec.encode_samples_batch(msg.seq, msg.sample_index, msg.v_codes, msg.i_codes)[0].tobytes() == payload


@pytest.mark.slow
@SETTINGS
@given(st.lists(st.binary(min_size=64, max_size=64), min_size=1, max_size=30))
def test_samples_batch_decode_equals_cantools_per_frame(frames):
    """(h) Any 64 bytes are a valid SAMPLES payload; batch decode must equal cantools frame by frame."""
    batch = codec.decode_samples_batch(np.frombuffer(b"".join(frames), dtype=np.uint8).reshape(-1, 64))
    also = codec.decode_samples_batch(b"".join(frames))
    dbc_msg = DB.get_message_by_name("SAMPLES")
    for k, frame in enumerate(frames):
        ref = dbc_msg.decode(frame, scaling=False)
        assert batch.seq[k] == ref["seq"]
        assert batch.sample_index[k] == ref["sample_index"]
        assert batch.v_codes[k].tolist() == [ref[f"v_{j:02d}"] for j in range(20)]
        assert batch.i_codes[k].tolist() == [ref[f"i_{j:02d}"] for j in range(20)]
        single = codec.decode_samples(frame)
        assert single.seq == ref["seq"] and single.sample_index == ref["sample_index"]
        assert np.array_equal(single.v_codes, batch.v_codes[k]) and np.array_equal(single.i_codes, batch.i_codes[k])
    for field in ("seq", "sample_index", "v_codes", "i_codes"):
        assert np.array_equal(getattr(batch, field), getattr(also, field))
    assert batch.v_codes.dtype == np.uint16 and batch.sample_index.dtype == np.uint32


def test_samples_batch_of_many_frames_equals_cantools():
    # A larger deterministic batch than hypothesis draws, to cover the vectorised path at size.
    rng = np.random.default_rng(7)
    arr = rng.integers(0, 256, (500, 64), dtype=np.uint8)
    batch = codec.decode_samples_batch(arr)
    dbc_msg = DB.get_message_by_name("SAMPLES")
    for k in range(0, 500, 7):
        ref = dbc_msg.decode(arr[k].tobytes(), scaling=False)
        assert batch.sample_index[k] == ref["sample_index"]
        assert batch.v_codes[k, 19] == ref["v_19"] and batch.i_codes[k, 0] == ref["i_00"]
