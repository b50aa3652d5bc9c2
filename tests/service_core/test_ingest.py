"""SampleTracker and ClockMapper: index unwrapping, gap/duplicate/late/reset, min-delay clock."""

import numpy as np
import pytest

from solenoid_service.estimate.stream import (
    DUPLICATE,
    FIRST,
    GAP,
    IMPLAUSIBLE,
    LATE,
    OK,
    RESET,
    ClockMapper,
    SampleTracker,
)

M = 1 << 24  # SAMPLES.sample_index modulus


def feed(tr, starts):
    return [tr.classify(k // 20 & 0xFF, k % M) for k in starts]


def test_contiguous_then_wrap_of_24_bit_index():
    tr = SampleTracker()
    # 3 frames just before the 2^24 wrap and 3 after: absolute indices keep growing.
    starts = [M - 60, M - 40, M - 20, M, M + 20, M + 40]
    out = feed(tr, starts)
    assert [v for v, _ in out] == [FIRST, OK, OK, OK, OK, OK]
    assert [a for _, a in out] == starts
    assert tr.counters.gaps == 0


def test_gap_counts_lost_frames_and_keeps_absolute_index():
    tr = SampleTracker()
    out = feed(tr, [0, 20, 100, 120])  # frames at 40, 60, 80 lost = 3 frames
    assert [v for v, _ in out] == [FIRST, OK, GAP, OK]
    assert tr.counters.lost_frames == 3 and tr.counters.gaps == 1
    assert out[2][1] == 100


def test_duplicate_and_late_frames_are_dropped():
    tr = SampleTracker()
    feed(tr, [0, 20, 40])
    assert tr.classify(2, 40)[0] == DUPLICATE  # same frame again
    assert tr.classify(4, 80)[0] == GAP  # 60 skipped...
    assert tr.classify(3, 60)[0] == LATE  # ...and arrives late
    assert tr.classify(5, 100)[0] == OK
    assert (tr.counters.duplicates, tr.counters.late) == (1, 1)


def test_backwards_jump_is_a_reset_once_confirmed():
    tr = SampleTracker()
    feed(tr, [1_000_000, 1_000_020])
    # One frame proves nothing (it may be corrupt); three consistent ones, with the old stream
    # silent, are a restart (PROTOCOL.md 4.1, "Plausibility").
    assert [tr.classify(k, 20 * k)[0] for k in range(2)] == [IMPLAUSIBLE, IMPLAUSIBLE]
    v, a = tr.classify(2, 40)
    assert v == RESET and a == 40 and tr.counters.resets == 1
    assert tr.classify(3, 60)[0] == OK


def test_status_sample_counter_places_first_frame_in_absolute_time():
    tr = SampleTracker()
    # The board has produced 3 * 2^24 + 500 samples; the frame's low 24 bits are 480.
    tr.seed_high_bits(3 * M + 500)
    v, a = tr.classify(0, 480)
    assert v == FIRST and a == 3 * M + 480


def test_clock_mapper_recovers_offset_as_lower_envelope():
    fs = 20000.0
    rng = np.random.default_rng(1)
    t0 = 1_700_000_000_000_000_000
    cm = ClockMapper(fs_hz=fs)
    min_delay = 120_000  # ns
    for f in range(2000):  # 2 s of frames
        last = f * 20 + 19
        arrival = t0 + round(last * 1e9 / fs) + min_delay + int(rng.exponential(300_000))
        cm.observe(last, arrival)
    # The mapped instant of sample k is t0 + k/fs + min_delay, within the jitter floor (~ a few µs).
    k = 39_990
    err = cm.to_host_ns(k) - (t0 + round(k * 1e9 / fs) + min_delay)
    assert abs(err) < 20_000


def test_clock_mapper_follows_drift():
    fs = 20000.0
    t0 = 10**18
    cm = ClockMapper(fs_hz=fs)
    ppm = 50e-6  # board crystal 50 ppm fast relative to the host
    for f in range(4000):
        last = f * 20 + 19
        cm.observe(last, t0 + round(last * 1e9 / fs * (1 + ppm)) + 100_000)
    k = 80_000
    truth = t0 + round(k * 1e9 / fs * (1 + ppm)) + 100_000
    assert abs(cm.to_host_ns(k) - truth) < 5_000  # without drift tracking the error would be 200 µs


def test_clock_mapper_without_data_raises():
    with pytest.raises(RuntimeError):
        ClockMapper(fs_hz=20000.0).to_host_ns(0)
