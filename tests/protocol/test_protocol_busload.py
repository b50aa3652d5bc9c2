"""Worst-case frame lengths and bus load, against hand-computed values.

Reference: ISO 11898-1:2015 field lengths and the Linux kernel's can_frame_bits()
(include/linux/can/length.h, 2023), whose commit message tabulates the maximum
frame lengths with worst-case stuffing and intermission: classical SFF 135 bits,
classical EFF 160, CAN FD SFF 712, CAN FD EFF 736 (8 resp. 64 data bytes). The
classical form is also Davis et al. (2007), C = g + 8s + 13 + floor((g + 8s - 1)/4)
with g = 34 (11-bit id): for s = 8, 34 + 64 + 13 + floor(97/4) = 111 + 24 = 135.
"""

from __future__ import annotations

import math

import pytest

from solenoid_protocol import busload
from solenoid_protocol.busload import board_load, boards_per_bus, frame_bits, frame_time_s


@pytest.mark.parametrize(
    "n, expected",
    [
        # 47 + 8n fixed bits (SOF..CRC 34 + 8n, CRC delim 1, ACK 2, EOF 7, IFS 3) + floor((33 + 8n)/4)
        (0, 47 + 8),  # floor(33/4) = 8  -> 55
        (1, 55 + 10),  # 47 + 8 = 55 fixed, floor(41/4) = 10 -> 65
        (8, 111 + 24),  # 47 + 64 = 111 fixed, floor(97/4) = 24 -> 135
    ],
)
def test_classical_standard_frames(n, expected):
    assert frame_bits(n, fd=False) == (expected, 0)
    # Classical frames have no BRS: the flag changes nothing.
    assert frame_bits(n, fd=False, brs=False) == (expected, 0)


def test_classical_extended_8_bytes():
    # stuffed region SOF..CRC = 54 + 64 = 118 bits -> + floor(117/4) = 29; + CRC delim 1,
    # ACK 2, EOF 7, IFS 3 = 13 -> 118 + 29 + 13 = 160 (kernel table: 160)
    assert frame_bits(8, fd=False, extended=True) == (160, 0)


@pytest.mark.parametrize(
    "n, nominal, data",
    [
        # nominal: SOF..BRS 17 + 3 stuff bits inside + ACK 1 + ACK delim 1 + EOF 7 + IFS 3 = 32
        # data: stuffed(22 + 8n) - 20 + CRC field (CRC-17: 4 + 17 + 6 + 1 = 28; CRC-21: 4 + 21 + 7 + 1 = 33)
        (0, 32, 27 - 20 + 28),  # stuffed(22) = 22 + 5 = 27            -> 35
        (8, 32, 107 - 20 + 28),  # stuffed(86) = 86 + 21 = 107          -> 115
        (16, 32, 187 - 20 + 28),  # stuffed(150) = 150 + 37 = 187        -> 195
        (20, 32, 227 - 20 + 33),  # stuffed(182) = 182 + 45 = 227, CRC-21 -> 240
        (32, 32, 347 - 20 + 33),  # stuffed(278) = 278 + 69 = 347        -> 360
        (64, 32, 667 - 20 + 33),  # stuffed(534) = 534 + 133 = 667       -> 680
    ],
)
def test_fd_standard_frames_with_brs(n, nominal, data):
    assert frame_bits(n) == (nominal, data)


def test_fd_64_bytes_matches_kernel_table():
    # kernel: CAN-FD SFF bitstuffing 712, EFF 736 (64 bytes, intermission included)
    assert sum(frame_bits(64)) == 712
    assert sum(frame_bits(64, extended=True)) == 736
    # extended: SOF..BRS is 36 bits with 8 stuff bits inside (after bits 5, 9, ..., 33) -> 36 + 8 + 12 = 56
    assert frame_bits(64, extended=True) == (56, 680)


def test_fd_without_brs_is_all_nominal():
    assert frame_bits(64, brs=False) == (712, 0)
    assert frame_bits(8, brs=False) == (147, 0)


def test_frame_times():
    # 32 bits at 1 Mbit/s + 680 bits at 2 Mbit/s = 32 us + 340 us
    assert frame_time_s(64, 1e6, 2e6) == pytest.approx(372e-6, rel=1e-12)
    # 32 us + 680 / 5 us = 32 + 136 = 168 us
    assert frame_time_s(64, 1e6, 5e6) == pytest.approx(168e-6, rel=1e-12)
    # classical: 135 bits at 1 Mbit/s; the data rate is irrelevant
    assert frame_time_s(8, 1e6, 123.0, fd=False) == pytest.approx(135e-6, rel=1e-12)


def test_board_load_at_20_ksps():
    # 1000 SAMPLES/s (20 kS/s / 20 pairs) + 10 STATUS/s (32 bytes: 32 nominal + 360 data bits)
    # 1/2 Mbit/s: 1000 * 372 us + 10 * (32 + 180) us = 0.372 + 0.00212
    assert board_load(20_000, 1e6, 2e6) == pytest.approx(0.37412, rel=1e-12)
    # 1/5 Mbit/s: 1000 * 168 us + 10 * (32 + 72) us = 0.168 + 0.00104
    assert board_load(20_000, 1e6, 5e6) == pytest.approx(0.16904, rel=1e-12)
    # classical 1 Mbit/s: 10000 frames of 2 pairs * 135 us + 10 * 4 frames * 135 us = 1.35 + 0.0054
    assert board_load(20_000, 1e6, 1e6, fd=False) == pytest.approx(1.3554, rel=1e-12)


def test_boards_per_bus():
    assert boards_per_bus(20_000, 1e6, 2e6) == 1  # floor(0.70 / 0.37412) = floor(1.87)
    assert boards_per_bus(20_000, 1e6, 5e6) == 4  # floor(0.70 / 0.16904) = floor(4.14)
    assert boards_per_bus(20_000, 1e6, 1e6, fd=False) == 0
    assert boards_per_bus(20_000, 1e6, 5e6, max_load=1.0) == 5  # floor(5.92)


def test_boards_per_bus_exact_quotient_is_not_rounded_down():
    # Pick max_load as exactly 3 board loads: float division must still give 3.
    load = board_load(20_000, 1e6, 5e6)
    assert boards_per_bus(20_000, 1e6, 5e6, max_load=3 * load) == 3


def test_load_scales_linearly_with_stream_rate():
    status_only = board_load(0, 1e6, 2e6)
    assert status_only == pytest.approx(10 * 212e-6)
    assert board_load(40_000, 1e6, 2e6) - status_only == pytest.approx(2 * (board_load(20_000, 1e6, 2e6) - status_only))


def test_load_table_rows():
    rows = busload.load_table()
    assert [r.boards for r in rows] == [1, 4, 0]
    assert [round(r.load, 5) for r in rows] == [0.37412, 0.16904, 1.3554]
    assert [r.frames_per_s for r in rows] == [1000, 1000, 10000]


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(payload_len=9),  # no DLC for 9 bytes in CAN FD
        dict(payload_len=65),
        dict(payload_len=-1),
        dict(payload_len=12, fd=False),  # classical stops at 8
        dict(payload_len=1.5),
    ],
)
def test_frame_bits_rejects_impossible_lengths(kwargs):
    with pytest.raises(ValueError):
        frame_bits(**kwargs)


@pytest.mark.parametrize("args", [(64, 0, 2e6), (64, 1e6, -1), (64, math.nan, 2e6), (64, 1e6, math.inf)])
def test_frame_time_rejects_bad_rates(args):
    with pytest.raises(ValueError):
        frame_time_s(*args)


def test_bad_load_arguments():
    with pytest.raises(ValueError):
        board_load(-1, 1e6, 2e6)
    with pytest.raises(ValueError):
        boards_per_bus(20_000, 1e6, 2e6, max_load=0)
    with pytest.raises(ValueError):
        boards_per_bus(20_000, 1e6, 2e6, max_load=1.5)
