"""The calibration record (PROTOCOL.md 4.8): bytes, CRC, frames, the board's rules, INFO assembly.

Round trips go through the DBC codec (encode -> decode) frame by frame, as the record travels;
the rules are checked one refusal at a time on an otherwise valid record, so each test shows the
one reason it is about.
"""

from __future__ import annotations

import dataclasses
import struct
import zlib

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from proto_strategies import SETTINGS

from solenoid_protocol import calrecord, codec
from solenoid_protocol.calrecord import CalRecord, check_record, n_words_for
from solenoid_protocol.codec import CalRecordStatus as S

STROKE = (0.0, 0.005)


def _record(n_l=5, n_i=3, **kw) -> CalRecord:
    # x falls from 4.5 mm to 0.5 mm as L rises over 10..20 mH; each current step shifts it by 50 um.
    lh = np.linspace(0.010, 0.020, n_l)
    ia = np.linspace(0.0, 0.3, n_i)
    rows = [np.linspace(0.0045, 0.0005, n_l) + 5e-5 * j for j in range(n_i)]
    return CalRecord.table(
        lh,
        ia,
        rows,
        stroke_min_m=STROKE[0],
        stroke_max_m=STROKE[1],
        frequency_hz=1000.0,
        date_unix_s=1_765_000_000,
        **kw,
    )


def _wire(msg, node=3):
    arb, data = codec.encode(msg, node)
    got_node, got = codec.decode(arb, data)
    assert got_node == node
    return got


def test_crc_is_zlib_crc32_of_the_packed_header_and_the_f32_words():
    rec = _record(n_l=2, n_i=2)
    # header: model 1, method 2, 2 x 2, 8 words, date, box; then 8 words as f32 LE
    head = struct.pack("<BBBBHxxIffffff", 1, 2, 2, 2, 8, 1_765_000_000, 0.010, 0.020, 0.3, 0.0, 0.005, 1000.0)
    body = struct.pack("<8f", 0.010, 0.020, 0.0, 0.3, 0.0045, 0.0005, 0.00455, 0.00055)
    assert calrecord.record_bytes(rec.begin(), rec.words()) == head + body
    assert rec.crc32() == zlib.crc32(head + body)
    assert rec.begin().cal_rec_crc32 == rec.crc32() == rec.commit().cal_rec_crc32


def test_frames_carry_the_record_and_the_board_rules_accept_it():
    rec = _record(n_l=32, n_i=8)  # the largest table: 32 + 8 + 256 = 296 words, 20 chunks
    assert rec.n_words == n_words_for(32, 8) == 296
    frames = rec.data_frames()
    assert len(frames) == 20 and [f.cal_data_offset for f in frames] == list(range(0, 296, 15))
    assert frames[-1].cal_data_count == 296 - 19 * 15
    header = _wire(rec.begin())
    words = [w for f in frames for w in _wire(f).words]
    assert check_record(header, words) is S.OK
    assert CalRecord.from_words(header, words) == rec


@SETTINGS
@given(
    n_l=st.integers(2, 32),
    n_i=st.integers(2, 8),
    method=st.sampled_from(list(codec.CalMethod)),
    date=st.integers(0, 2**32 - 1),
    seed=st.integers(0, 2**32 - 1),
)
def test_any_valid_table_round_trips_through_the_codec(n_l, n_i, method, date, seed):
    rng = np.random.default_rng(seed)
    lh = np.cumsum(rng.uniform(1e-4, 1e-3, n_l)) + 0.005
    ia = np.cumsum(rng.uniform(0.01, 0.1, n_i)) - 0.01
    rows = [np.sort(rng.uniform(0.0, 0.005, n_l))[::-1] for _ in range(n_i)]
    # distinct values: strictly monotone rows (float32 rounding must not make neighbours equal)
    rows = [np.linspace(r[0], r[-1] - 1e-5, n_l) for r in rows]
    rec = CalRecord.table(lh, ia, rows, stroke_min_m=-1e-5, stroke_max_m=0.005, frequency_hz=1000.0, method=method)
    rec = dataclasses.replace(rec, date_unix_s=date)
    header = _wire(rec.begin())
    words = [w for f in rec.data_frames() for w in _wire(f).words]
    assert CalRecord.from_words(header, words) == rec
    assert check_record(header, words) is S.OK
    page3 = _wire(rec.info_page())
    assert check_record(page3, words) is S.OK


def _refusal(rec: CalRecord, words=None, **header_changes) -> S:
    header = dataclasses.replace(rec.begin(), **header_changes)
    return check_record(header, rec.words() if words is None else words)


def test_a_corrupt_word_fails_the_crc():
    rec = _record()
    words = list(rec.words())
    words[7] = float(np.nextafter(np.float32(words[7]), np.float32(1)))  # one LSB of one position
    assert _refusal(rec, words) is S.CRC_MISMATCH
    assert _refusal(rec, cal_rec_date_unix_s=1) is S.CRC_MISMATCH  # the header is covered too


def _check(rec: CalRecord) -> S:
    return check_record(rec.begin(), rec.words())


def test_not_monotone_in_l_is_refused():
    rec = _record()
    rows = [list(r) for r in rec.position_m]
    rows[1][2], rows[1][3] = rows[1][3], rows[1][2]  # one swap at one current
    assert _check(dataclasses.replace(rec, position_m=tuple(map(tuple, rows)))) is S.NOT_MONOTONE
    # rows in opposite directions are not one table
    rows = [list(r) for r in rec.position_m]
    rows[0] = rows[0][::-1]
    assert _check(dataclasses.replace(rec, position_m=tuple(map(tuple, rows)))) is S.NOT_MONOTONE
    assert _check(dataclasses.replace(rec, current_a=(0.0, 0.2, 0.1))) is S.NOT_MONOTONE


def test_out_of_range_is_refused():
    rec = _record()
    rows = [list(r) for r in rec.position_m]
    rows[2][0] = 0.0051  # 0.1 mm beyond the 5 mm stroke
    assert _check(dataclasses.replace(rec, position_m=tuple(map(tuple, rows)))) is S.OUT_OF_RANGE
    rows[2][0] = float("inf")
    assert _check(dataclasses.replace(rec, position_m=tuple(map(tuple, rows)))) is S.OUT_OF_RANGE
    assert _check(dataclasses.replace(rec, l_max_h=0.019)) is S.OUT_OF_RANGE  # the L axis leaves the box
    assert _check(dataclasses.replace(rec, i_max_a=0.2)) is S.OUT_OF_RANGE
    assert _check(dataclasses.replace(rec, current_a=(-0.1, 0.1, 0.3))) is S.OUT_OF_RANGE
    assert _check(dataclasses.replace(rec, frequency_hz=0.0)) is S.OUT_OF_RANGE


def test_bad_lengths_and_unknown_models_are_refused():
    rec = _record()
    assert _refusal(rec, rec.words()[:-1]) is S.BAD_LENGTH
    assert _refusal(rec, cal_rec_n_words=rec.n_words + 1) is S.BAD_LENGTH
    assert _check(_record(n_l=33, n_i=2)) is S.BAD_LENGTH
    assert _check(_record(n_l=4, n_i=1)) is S.BAD_LENGTH
    assert _check(dataclasses.replace(rec, model=3)) is S.UNSUPPORTED
    assert _check(dataclasses.replace(rec, method=9)) is S.UNSUPPORTED


def test_a_nan_word_cannot_be_encoded():
    with pytest.raises(codec.EncodeRangeError, match="cal_data_00"):
        codec.encode(codec.CalData.of(0, [float("nan")]), 1)


# --------------------------------------------------------------------------- INFO assembly
def _base_pages(n_pages: int):
    ident = codec.InfoIdentity(n_pages, 1, 1, 2, 0, 12, 20, 1001, 200000, 20000, 3.0, 1000.0)
    scaling = codec.InfoScaling(0.0064453125, 2048.0, 0.000244140625, 2048.0, 12.0, 0.5, 2e-05, 0.00038)
    cal = codec.InfoCalibration(
        1, 33.5, -1.56, 0.0178, 4.55, 50.0, 0.0048, 0.003, 20.0, 25.0, 0.0, 0.005, 0.0106, 0.02, 1000.0
    )
    return [ident, scaling, cal]


def test_assembler_does_not_wait_for_pages_an_old_board_never_sends():
    asm = codec.InfoAssembler()
    results = [asm.add(p) for p in _base_pages(3)]
    assert results[:2] == [None, None]
    assert results[2] is not None and results[2].cal_record is None and results[2].cal_data is None


def test_assembler_completes_on_a_record_absent_page():
    asm = codec.InfoAssembler()
    for p in _base_pages(5):
        assert asm.add(p) is None  # page 0 announced pages 3 and 4
    info = asm.add(codec.InfoCalRecord(0))
    assert info is not None and not info.record_complete and info.cal_data is None


def test_assembler_collects_the_record_in_any_order_and_gives_up_on_request():
    rec = _record(n_l=10, n_i=4)  # 10 + 4 + 40 = 54 words: 4 chunks
    pages = [
        *_base_pages(5),
        rec.info_page(),
        *[codec.InfoCalData.of(f.cal_data_offset, f.words) for f in rec.data_frames()],
    ]
    asm = codec.InfoAssembler()
    order = [0, 5, 1, 7, 2, 3, 6]  # pages 4.. are the chunks at offsets 0, 15, 30, 45: all but offset 0
    for k in order:
        assert asm.add(pages[k]) is None
    partial = asm.partial()
    assert partial is not None and partial.cal_record == rec.info_page() and partial.cal_data is None
    info = asm.add(pages[4])
    assert info is not None and info.record_complete
    assert CalRecord.from_words(info.cal_record, info.cal_data) == rec
    # a BoardInfo gives back the pages it was made of
    assert [_wire(p) for p in info.pages()[3:]] == info.pages()[3:]
    assert info.pages()[3:] == pages[3:]


# ----------------------------------------------------------------------------- curve records
def _curve(n=40, kappa=1.5, **kw) -> CalRecord:
    # x falls from 5.2 mm (0.2 mm past the open stop) to -0.1 mm as L_u rises over 10..20 mH
    lh = np.linspace(0.010, 0.020, n)
    xs = np.linspace(0.0052, -0.0001, n)
    args = {"i_max_a": 0.3, "stroke_min_m": STROKE[0], "stroke_max_m": STROKE[1], "frequency_hz": 1000.0}
    args.update(kw)
    return CalRecord.curve(lh, xs, kappa, date_unix_s=1_765_000_000, **args)


def test_a_curve_record_is_kappa_then_the_knots_and_round_trips_through_the_codec():
    rec = _curve(n=128)  # the largest curve: 2 x 128 + 1 = 257 words, 18 chunks
    assert rec.model == codec.CAL_RECORD_MODEL_CURVE == 2
    assert rec.n_words == n_words_for(128, 1, rec.model) == 257 and rec.n_i == 1
    assert rec.words()[0] == pytest.approx(1.5) and rec.words()[1:129] == rec.inductance_h
    header = _wire(rec.begin())
    words = [w for f in rec.data_frames() for w in _wire(f).words]
    assert len(rec.data_frames()) == 18
    assert check_record(header, words) is S.OK
    assert CalRecord.from_words(header, words) == rec
    assert check_record(_wire(rec.info_page()), words) is S.OK


def test_a_curve_record_keeps_its_own_rules():
    rec = _curve()
    assert _check(rec) is S.OK
    assert _check(_curve(n=129)) is S.BAD_LENGTH
    assert _refusal(rec, cal_rec_n_i=2) is S.BAD_LENGTH
    assert _refusal(rec, cal_rec_n_words=82) is S.BAD_LENGTH
    # past a stop by more than 5 % of the stroke (0.25 mm): refused; within it: kept
    assert _check(_curve(stroke_max_m=0.00496)) is S.OK
    assert _check(_curve(stroke_max_m=0.00496, stroke_min_m=0.00005)) is S.OK
    assert _check(_curve(stroke_max_m=0.0049)) is S.OUT_OF_RANGE
    assert _check(_curve(kappa=-0.1)) is S.OUT_OF_RANGE
    assert _check(_curve(kappa=4.0 / 0.3**2 * 1.01)) is S.OUT_OF_RANGE
    assert _check(_curve(kappa=float("nan"))) is S.OUT_OF_RANGE
    xs = list(rec.position_m[0])
    xs[10], xs[11] = xs[11], xs[10]
    assert _check(dataclasses.replace(rec, position_m=(tuple(xs),))) is S.NOT_MONOTONE
    lh = list(rec.inductance_h)
    lh[3], lh[4] = lh[4], lh[3]
    assert _check(dataclasses.replace(rec, inductance_h=tuple(lh))) is S.NOT_MONOTONE
    assert _check(dataclasses.replace(rec, l_min_h=0.011)) is S.OUT_OF_RANGE
    words = list(rec.words())
    words[0] = float(np.nextafter(np.float32(words[0]), np.float32(10)))  # kappa is covered by the CRC
    assert _refusal(rec, words) is S.CRC_MISMATCH
