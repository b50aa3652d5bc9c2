"""The anti-alias FIR and the streaming decimator: analytic signals, stated tolerances.

Convention under test: decimated sample ``k`` is the signal at the instant ``k / fs`` exactly
(the FIR's group delay is compensated by look-ahead, not left in the index).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal
from fakes import FakeHardware

from solenoid_protocol import codec
from solenoid_sim.board import Board
from solenoid_sim.stream import (
    PASSBAND_FRACTION,
    Decimator,
    allowed_stream_rates,
    check_stream_rate,
    design_decimation_filter,
)

FS_ADC = 200_000


@pytest.mark.parametrize("decimation", [2, 4, 5, 8, 10, 20, 40, 100])
def test_fir_is_linear_phase_with_60_db_at_the_new_nyquist(decimation):
    h = design_decimation_filter(decimation, FS_ADC)
    fs_out = FS_ADC / decimation
    assert h.size % 2 == 1 and np.allclose(h, h[::-1])  # type I: integer delay (N - 1) / 2
    assert h.sum() == pytest.approx(1.0, abs=1e-12)
    w, resp = scipy.signal.freqz(h, worN=1 << 15, fs=FS_ADC)
    mag_db = 20 * np.log10(np.maximum(np.abs(resp), 1e-12))
    assert mag_db[w >= 0.5 * fs_out].max() <= -60.0
    passband = mag_db[w <= PASSBAND_FRACTION * fs_out]
    assert np.abs(passband).max() < 0.01  # dB


def test_fir_for_20ks_has_the_documented_edges():
    h = design_decimation_filter(10, FS_ADC)
    w, resp = scipy.signal.freqz(h, worN=[1000.0, 3000.0, 5000.0, 10000.0], fs=FS_ADC)
    mag = np.abs(resp)
    assert mag[0] == pytest.approx(1.0, abs=1e-3)  # the 1 kHz carrier passes at unit gain
    assert mag[1] == pytest.approx(1.0, abs=1e-3)  # its 3rd harmonic, the highest the host fits
    assert mag[2] == pytest.approx(1.0, abs=1e-3)  # passband edge 5 kHz
    assert mag[3] < 1e-3  # 10 kHz, the new Nyquist: >= 60 dB down
    assert (h.size - 1) // 2 / FS_ADC < 0.4e-3  # group delay: what every sample waits before it is sent


def _push_in_chunks(dec: Decimator, x: np.ndarray, chunks: list[int]) -> tuple[int, np.ndarray]:
    outs, k0, t = [], None, 0
    for n in chunks:
        k, y = dec.push(x[:, t : t + n], t)
        if y.shape[1]:
            if k0 is None:
                k0 = k
            outs.append(y)
        t += n
    return k0, np.concatenate(outs, axis=1)


@pytest.mark.parametrize("decimation, f_hz", [(10, 1000.0), (10, 4500.0), (5, 3000.0), (40, 1000.0)])
def test_decimated_sinusoid_has_unit_gain_and_zero_phase(decimation, f_hz):
    fs = FS_ADC / decimation
    n = 40000
    t = np.arange(n) / FS_ADC
    phi = 0.3
    x = np.vstack((1000 * np.sin(2 * np.pi * f_hz * t + phi), 500 * np.cos(2 * np.pi * f_hz * t)))
    dec = Decimator(decimation, FS_ADC)
    rng = np.random.default_rng(0)
    cuts = np.unique(rng.integers(1, n, 150))
    chunks = list(np.diff(np.concatenate(([0], cuts, [n]))))
    k0, y = _push_in_chunks(dec, x, chunks)
    assert k0 == 0
    k = np.arange(y.shape[1])
    tk = k / fs
    skip = dec.half // decimation + 1  # the first samples see the padded history
    for row, amp, ref in ((0, 1000, np.sin(2 * np.pi * f_hz * tk + phi)), (1, 500, np.cos(2 * np.pi * f_hz * tk))):
        err = y[row, skip:] - amp * ref[skip:]
        # Kaiser passband ripple < 0.01 dB (1.2e-3 relative) bounds the error.
        assert np.abs(err).max() < 1.5e-3 * amp
        # Least-squares phase: a 1 µs lag would be 2 pi f * 1e-6 = 6e-3 rad at 1 kHz.
        c = np.exp(-1j * 2 * np.pi * f_hz * tk[skip:])
        z = np.sum(y[row, skip:] * c)
        zr = np.sum(amp * ref[skip:] * c)
        assert abs(np.angle(z / zr)) < 1e-5
        assert abs(abs(z) / abs(zr) - 1) < 1.5e-3


def test_decimator_output_does_not_depend_on_chunking():
    x = np.random.default_rng(3).normal(size=(2, 20000))
    a = _push_in_chunks(Decimator(10, FS_ADC), x, [20000])
    b = _push_in_chunks(Decimator(10, FS_ADC), x, [4] * 5000)
    c = _push_in_chunks(Decimator(10, FS_ADC), x, [1, 999, 3000, 7, 15993])
    assert a[0] == b[0] == c[0] == 0
    np.testing.assert_allclose(a[1], b[1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(a[1], c[1], rtol=0, atol=1e-12)


def test_look_ahead_is_half_the_filter():
    dec = Decimator(10, FS_ADC)
    k0, y = dec.push(np.zeros((2, 1000)), 0)
    # Sample k needs ticks up to 10 k + half: with ticks 0..999 pushed, k <= (999 - half) / 10.
    assert y.shape[1] == (999 - dec.half) // 10 + 1


def test_allowed_rates():
    rates = allowed_stream_rates(FS_ADC, 1000)
    assert 20000 in rates and 100000 in rates and 200000 not in rates and 12500 not in rates
    assert all(check_stream_rate(r, FS_ADC, 1000) is None for r in rates)
    assert all(FS_ADC % r == 0 and r % 1000 == 0 and r // 20 <= 5000 for r in rates)


def test_board_stream_of_known_sinusoid_index_is_instant():
    """End to end through the board: SAMPLES sample k equals the input at instant k / fs."""
    amp_v, f_hz = 3.0, 1000.0
    hw = FakeHardware(v_signal=lambda t: amp_v * np.sin(2 * np.pi * f_hz * t))
    board = Board(1, hw, boot_id=0)
    board.advance(12000)
    board.handle_frame(*codec.encode(codec.StreamControl(1, 0), 1))
    board.advance(12000 + 40000)
    frames = [codec.decode(a, d)[1] for a, d in board.pop_tx()]
    frames = [f for f in frames if isinstance(f, codec.SamplesFrame)]
    scaling = board.info_pages()[1]
    k = np.concatenate([f.sample_index + np.arange(20) for f in frames])
    v, _ = codec.codes_to_si(np.concatenate([f.v_codes for f in frames]), np.zeros(k.size), scaling)
    ref = amp_v * np.sin(2 * np.pi * f_hz * k / 20000)
    lsb = scaling.voltage_scale_v_per_lsb
    # ADC quantisation (+-0.5 LSB at 200 kS/s, averaged by the FIR) and re-quantisation (+-0.5 LSB).
    assert np.abs(v - ref).max() <= 1.0 * lsb
    c = np.exp(-1j * 2 * np.pi * f_hz * k / 20000)
    assert abs(np.angle(np.sum(v * c) / np.sum(ref * c))) < 1e-3  # rad: < 0.16 µs at 1 kHz
    assert abs(np.abs(np.sum(v * c)) / np.abs(np.sum(ref * c)) - 1) < 2e-3


def test_info_reports_the_filter_latency_at_the_stream_rate():
    board = Board(1, FakeHardware(), boot_id=0)
    page = board.info_pages()[1]
    dec = Decimator(10, FS_ADC)  # the default 20 kS/s from 200 kS/s
    assert page.sample_latency_s == pytest.approx(dec.half / FS_ADC)
    assert 0.3e-3 < page.sample_latency_s < 0.4e-3
    # at a lower stream rate the filter is longer, and INFO says so
    board.advance(12000)  # past booting
    board.handle_frame(*codec.encode(codec.StreamControl(1, 10000), 1))
    board.advance(2000)
    slower = board.info_pages()[1].sample_latency_s
    assert slower == pytest.approx(Decimator(20, FS_ADC).half / FS_ADC) and slower > page.sample_latency_s
