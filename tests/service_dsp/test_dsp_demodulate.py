"""dsp.demodulate and StreamingDemodulator against analytic signals.

Signals are written down here from their equations (carrier phasor, DC level, ramp,
harmonics, white noise); expected values follow from those equations, with the
arithmetic in comments.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from solenoid_service.estimate.dsp import (
    Demodulated,
    StreamingDemodulator,
    demodulate,
    projection_matrix,
    samples_per_cycle,
)
from tests.hypothesis_budget import examples

FS = 20_000.0
FC = 1_000.0
N = 20  # samples per carrier cycle = 20000 / 1000
W_OMEGA = 2 * np.pi * FC
V_PH = 3.0 * np.exp(0.7j)  # 3 V carrier, phase 0.7 rad at index 0
I_PH = 0.03 * np.exp(-0.65j)  # 30 mA, lagging


def carrier(ph: complex, k: np.ndarray) -> np.ndarray:
    """Re(ph e^{j 2 pi f_c k / fs}) with the phase taken from the integer index (exact)."""
    return np.real(ph * np.exp(2j * np.pi * (k % N) / N))


def plain_dft_phasor(y: np.ndarray, k0: int) -> complex:
    """One-cycle DFT estimate (2/N) sum y e^{-j phi(k)}: the baseline without a trend term."""
    k = k0 + np.arange(N)
    return 2.0 / N * np.sum(y[:N] * np.exp(-2j * np.pi * (k % N) / N))


# ----------------------------------------------------------------------------- (i) exact
@pytest.mark.parametrize(
    "n_cycles,trend_order,n_harmonics", [(1, 0, 1), (1, 1, 1), (1, 2, 3), (2, 1, 3), (2, 2, 3), (3, 1, 1)]
)
@pytest.mark.parametrize("first_index", [0, 7, 123_456_789])
def test_pure_sinusoid_and_dc_exact(n_cycles, trend_order, n_harmonics, first_index):
    k = first_index + np.arange(400)
    v = 6.0 + carrier(V_PH, k)
    i = 0.25 + carrier(I_PH, k)
    d = demodulate(
        v, i, FS, FC, n_cycles=n_cycles, trend_order=trend_order, n_harmonics=n_harmonics, first_index=first_index
    )
    # 400 samples, W = 20 n_cycles, hop 20 -> (400 - W) / 20 + 1 windows.
    assert len(d) == (400 - 20 * n_cycles) // 20 + 1
    np.testing.assert_allclose(d.v_ac_v, V_PH, rtol=1e-9)  # phase referenced to the absolute index
    np.testing.assert_allclose(d.i_ac_a, I_PH, rtol=1e-9)
    np.testing.assert_allclose(d.v_dc_v, 6.0, rtol=1e-9)
    np.testing.assert_allclose(d.i_dc_a, 0.25, rtol=1e-9)
    np.testing.assert_allclose(d.dv_dt_v_per_s, 0.0, atol=1e-6)
    assert np.all(d.start_index == first_index + 20 * np.arange(len(d)))
    np.testing.assert_allclose(d.center_index, d.start_index + (20 * n_cycles - 1) / 2)


def test_amplitude_and_phase_read_back():
    k = np.arange(200)
    v = 1.0 + 2.5 * np.cos(2 * np.pi * FC * k / FS - 0.4)  # Re(2.5 e^{-0.4j} e^{jwt})
    d = demodulate(v, v, FS, FC)
    np.testing.assert_allclose(np.abs(d.v_ac_v), 2.5, rtol=1e-9)
    np.testing.assert_allclose(np.angle(d.v_ac_v), -0.4, atol=1e-9)


def test_axis_and_leading_dimensions():
    k = np.arange(300)
    v = np.stack([1.0 + carrier(V_PH * s, k) for s in (1.0, 0.5, 2.0)])  # (3, 300)
    i = np.stack([0.1 + carrier(I_PH * s, k) for s in (1.0, 0.5, 2.0)])
    d_last = demodulate(v, i, FS, FC)
    d_first = demodulate(v.T, i.T, FS, FC, axis=0)
    assert d_last.v_ac_v.shape == (3, len(d_last))
    assert d_first.v_ac_v.shape == (len(d_last), 3)
    np.testing.assert_allclose(d_first.v_ac_v.T, d_last.v_ac_v, rtol=1e-12)
    np.testing.assert_allclose(d_last.v_ac_v[1], 0.5 * V_PH, rtol=1e-9)


# ----------------------------------------------------------------------------- (ii) ramps
def test_dc_ramp_does_not_leak_with_trend_but_does_in_plain_dft():
    slope_v = 1000.0  # 1 V/ms
    slope_i = 50.0  # 50 A/s: the same ramp through 20 ohm
    k = np.arange(1000)
    t = k / FS
    v = 2.0 + slope_v * t + carrier(V_PH, k)
    i = 0.1 + slope_i * t + carrier(I_PH, k)

    # Plain one-cycle DFT: a ramp s t leaks (2/N) sum s (n/fs) e^{-j 2 pi n/N}; since
    # sum n z^n = N / (z - 1) for z = e^{-j 2 pi/N} over a whole cycle, its magnitude is
    # s / (fs sin(pi/N)) = 1000 / (20000 sin(pi/20)) = 0.3196 V (10.7 % of 3 V), or
    # 50 / (20000 sin(pi/20)) = 16 mA for the current (53 % of 30 mA).
    leak_v = slope_v / (FS * np.sin(np.pi / N))
    err_v = abs(plain_dft_phasor(v, 0) - V_PH)
    err_i = abs(plain_dft_phasor(i, 0) - I_PH)
    assert err_v == pytest.approx(leak_v, rel=1e-9)
    assert err_v / abs(V_PH) > 0.01 and err_i / abs(I_PH) > 0.01
    # demodulate with trend_order=0 and one cycle is that same DFT (same leakage).
    d0 = demodulate(v, i, FS, FC, n_cycles=1, trend_order=0, n_harmonics=1)
    np.testing.assert_allclose(np.abs(d0.v_ac_v - V_PH), leak_v, rtol=1e-9)

    for n_cycles, order in [(1, 1), (1, 2), (2, 1), (2, 2)]:
        d = demodulate(v, i, FS, FC, n_cycles=n_cycles, trend_order=order)
        assert np.max(np.abs(d.v_ac_v - V_PH)) / abs(V_PH) < 1e-6
        assert np.max(np.abs(d.i_ac_a - I_PH)) / abs(I_PH) < 1e-6
        np.testing.assert_allclose(d.dv_dt_v_per_s, slope_v, rtol=1e-9)
        np.testing.assert_allclose(d.di_dt_a_per_s, slope_i, rtol=1e-9)
        # DC level is the ramp's value at the window centre.
        np.testing.assert_allclose(d.v_dc_v, 2.0 + slope_v * d.t_center_s, rtol=1e-9)


def test_quadratic_trend_needs_order_two():
    k = np.arange(800)
    t = k / FS
    v = 1.0 + 2e6 * t * t + carrier(V_PH, k)  # curvature 4e6 V/s^2
    d1 = demodulate(v, v, FS, FC, trend_order=1)
    d2 = demodulate(v, v, FS, FC, trend_order=2)
    assert np.max(np.abs(d2.v_ac_v - V_PH)) / 3.0 < 1e-9
    assert np.max(np.abs(d1.v_ac_v - V_PH)) / 3.0 > 1e-4  # order 1 cannot represent t^2
    np.testing.assert_allclose(d2.dv_dt_v_per_s, 4e6 * d2.t_center_s, rtol=1e-8)  # d/dt (2e6 t^2)


def test_harmonics_2_and_3_do_not_leak_with_default_model():
    k = np.arange(1000)
    t = k / FS
    harmonics = 0.1 * np.cos(2 * 2 * np.pi * FC * t + 0.3) + 0.05 * np.cos(3 * 2 * np.pi * FC * t - 1.0)
    v = 2.0 + 500.0 * t + carrier(V_PH, k) + harmonics
    d = demodulate(v, v, FS, FC)  # n_cycles=2, trend_order=2, n_harmonics=3
    assert np.max(np.abs(d.v_ac_v - V_PH)) / 3.0 < 1e-9
    # Without the harmonic columns, the ramp column makes harmonics leak; the amount is
    # exactly the projection of the harmonic onto the carrier estimator, A^+ h.
    d_no = demodulate(v, v, FS, FC, trend_order=1, n_harmonics=1)
    _, pinv = projection_matrix(N, 2, 1, 1)
    h0 = harmonics[:40]  # window 0 (start index 0: relative phase = absolute phase)
    c = pinv @ h0
    predicted = c[2] - 1j * c[3]
    assert abs(d_no.v_ac_v[0] - V_PH) == pytest.approx(abs(predicted), rel=1e-6)
    assert abs(predicted) > 1e-3  # i.e. > 0.03 % of 3 V: not negligible for L


def test_default_trend_keeps_a_50hz_drive_modulation_out_of_the_carrier():
    # A DC current modulated at 50 Hz (the top of the Ep row) is curved over a 2 ms window; a
    # ramp-only trend leaves the curvature to leak into the carrier at ~5e-3 of the modulation
    # amplitude (a few per cent of a 16 mA carrier current for 0.1 A of modulation).
    k = np.arange(4000)
    t = k / FS
    i = 0.1 + 0.1 * np.sin(2 * np.pi * 50.0 * t + 0.4) + carrier(0.016, k)
    err1 = np.max(np.abs(demodulate(i, i, FS, FC, trend_order=1).i_ac_a - 0.016))
    err_default = np.max(np.abs(demodulate(i, i, FS, FC).i_ac_a - 0.016))
    err3 = np.max(np.abs(demodulate(i, i, FS, FC, trend_order=3).i_ac_a - 0.016))
    assert err1 > 2e-4  # order 1: > 1 % of the carrier
    assert err_default < err1 / 8  # order 2 (default): an order of magnitude less
    assert err3 < err_default / 8


# ----------------------------------------------------------------------------- (iii) noise
def _amplitude_std_theory(pinv: np.ndarray, order: int, ph_rel: complex, sigma: float) -> float:
    """Std of |Y| to first order: d|Y| = Re(dY conj(e)), dY = da - j db, e = Y/|Y|.

    Re((da - j db)(e_r - j e_i)) = e_r da - e_i db, so var = sigma^2 |e_r p_cos - e_i p_sin|^2.
    """
    e = ph_rel / abs(ph_rel)
    g = e.real * pinv[order + 1] - e.imag * pinv[order + 2]
    return sigma * float(np.sqrt(g @ g))


@pytest.mark.parametrize("n_cycles,trend_order,n_harmonics", [(1, 0, 1), (2, 1, 3), (2, 0, 1)])
def test_white_noise_amplitude_std(n_cycles, trend_order, n_harmonics):
    rng = np.random.default_rng(42)
    w = 20 * n_cycles
    n_win = 20_000
    sigma = 0.05
    k = np.arange(w * n_win)
    ph = 1.0 * np.exp(0.3j)
    v = 0.5 + carrier(ph, k) + sigma * rng.standard_normal(k.size)
    d = demodulate(
        v, v, FS, FC, n_cycles=n_cycles, trend_order=trend_order, n_harmonics=n_harmonics, hop=w
    )  # hop = W: independent windows
    measured = np.std(np.abs(d.v_ac_v))
    simple = sigma * np.sqrt(2.0 / w)  # plain DFT: each quadrature (2/W) sum noise -> var 2 sigma^2 / W
    # Sample std of 20000 values has a relative standard error 1/sqrt(2 * 20000) = 0.5 %.
    assert measured == pytest.approx(simple, rel=0.10)
    _, pinv = projection_matrix(N, n_cycles, trend_order, n_harmonics)
    exact = _amplitude_std_theory(pinv, trend_order, ph, sigma)  # start phase 0 for every window
    assert measured == pytest.approx(exact, rel=0.03)
    # The residual RMS estimates sigma (unbiased variance: SSR / (W - p)).
    assert np.mean(d.v_resid_rms_v**2) == pytest.approx(sigma**2, rel=0.02)


def test_one_cycle_trend_noise_penalty_is_documented():
    # The module docstring's table: one cycle with a ramp inflates the worst-quadrature
    # noise std 1.60x (sqrt(2.555)); two cycles with harmonics 2-3: 1.09x.
    for (nc, order, nh), expected in {(1, 1, 1): 1.598, (2, 1, 3): 1.091, (1, 1, 3): 2.206}.items():
        _, pinv = projection_matrix(N, nc, order, nh)
        w = 20 * nc
        worst = max(np.sqrt(pinv[order + 1] @ pinv[order + 1]), np.sqrt(pinv[order + 2] @ pinv[order + 2]))
        assert worst / np.sqrt(2.0 / w) == pytest.approx(expected, abs=2e-3)


# ----------------------------------------------------------------------------- (iv) streaming
def _signal(n: int, seed: int = 3):
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    t = k / FS
    v = 3.0 + 200 * np.sin(2 * np.pi * 7 * t) * 1e-3 + carrier(V_PH, k) + 2e-3 * rng.standard_normal(n)
    i = 0.15 + 0.02 * np.sin(2 * np.pi * 7 * t) + carrier(I_PH, k) + 1e-4 * rng.standard_normal(n)
    return v, i


@pytest.mark.slow
@pytest.mark.parametrize("hop", [None, 7, 40])
def test_streaming_random_chunks_equals_batch(hop):
    v, i = _signal(5000)
    batch = demodulate(v, i, FS, FC, hop=hop)
    rng = np.random.default_rng(7)
    sd = StreamingDemodulator(FS, FC, hop=hop)
    parts, pos = [], 0
    while pos < v.size:
        n = int(rng.integers(1, 97))
        parts.append(sd.feed(v[pos : pos + n], i[pos : pos + n], pos))
        pos += n
    out = Demodulated.concatenate(parts)
    assert np.array_equal(out.start_index, batch.start_index)
    for name in ("v_ac_v", "i_ac_a", "v_dc_v", "i_dc_a", "dv_dt_v_per_s", "di_dt_a_per_s"):
        np.testing.assert_allclose(getattr(out, name), getattr(batch, name), rtol=1e-10, atol=1e-13)
    # The residual comes from y.y - c'Gc, a difference of nearly equal sums (~1 vs ~4e-7
    # here), so it agrees only to ~1e-16 / 4e-7 ~ 1e-9 relative between chunkings.
    np.testing.assert_allclose(out.i_resid_rms_a, batch.i_resid_rms_a, rtol=1e-6)
    assert not out.after_gap.any()
    assert sd.next_index == v.size


def test_streaming_gap_drops_partial_window_and_realigns():
    v, i = _signal(3000)
    sd = StreamingDemodulator(FS, FC)  # W = 40, hop = 20
    first = sd.feed(v[:1010], i[:1010], 0)
    # windows start 0, 20, ..., and need 40 samples: last start <= 1010 - 40 = 970 -> 49 windows
    assert len(first) == 49 and first.start_index[-1] == 960
    # Samples 1010..1332 are lost; the stream resumes at 1333.
    later = sd.feed(v[1333:2000], i[1333:2000], 1333)
    # next aligned start >= 1333 is 1340; windows 1340 .. 1960 (1960 + 40 = 2000) -> 32
    assert later.start_index[0] == 1340 and later.start_index[-1] == 1960 and len(later) == 32
    assert later.after_gap[0] and not later.after_gap[1:].any()
    ref = demodulate(v[1340:2000], i[1340:2000], FS, FC, first_index=1340)
    np.testing.assert_allclose(later.v_ac_v, ref.v_ac_v, rtol=1e-10)
    # Absolute phase survives the gap: the carrier phasor before and after agrees with the truth.
    np.testing.assert_allclose(np.angle(later.v_ac_v / V_PH), 0.0, atol=2e-3)
    np.testing.assert_allclose(np.angle(first.v_ac_v / V_PH), 0.0, atol=2e-3)
    # The window started at 980 and 1000 (partial when the gap came) were dropped.
    assert not np.isin([980, 1000, 1320], np.concatenate([first.start_index, later.start_index])).any()


def test_streaming_gap_flag_waits_for_a_complete_window():
    v, i = _signal(400)
    sd = StreamingDemodulator(FS, FC)
    sd.feed(v[:100], i[:100], 0)
    assert len(sd.feed(v[150:170], i[150:170], 150)) == 0  # gap, but no window complete yet
    out = sd.feed(v[170:260], i[170:260], 170)
    assert out.start_index[0] == 160 and out.after_gap.tolist() == [True, False, False, False]


def test_streaming_rejects_old_or_repeated_index_without_changing_state():
    v, i = _signal(400)
    sd = StreamingDemodulator(FS, FC)
    sd.feed(v[:100], i[:100], 0)
    with pytest.raises(ValueError, match="repeats or precedes"):
        sd.feed(v[90:120], i[90:120], 90)
    with pytest.raises(ValueError, match="repeats or precedes"):
        sd.feed(v[:20], i[:20], 0)
    assert sd.next_index == 100
    out = sd.feed(v[100:400], i[100:400], 100)  # continues as if nothing happened
    ref = demodulate(v, i, FS, FC)
    np.testing.assert_allclose(out.v_ac_v, ref.v_ac_v[-len(out) :], rtol=1e-10)
    assert not out.after_gap.any()


def test_streaming_reset_and_empty_feed():
    v, i = _signal(200)
    sd = StreamingDemodulator(FS, FC)
    assert len(sd.feed(v[:0], i[:0], 0)) == 0
    sd.feed(v[:100], i[:100], 0)
    sd.reset()
    out = sd.feed(v[50:200], i[50:200], 50)  # after reset an earlier index is fine, and no gap flag
    assert out.start_index[0] == 60 and not out.after_gap.any()
    assert sd.delay_s == pytest.approx(39 / 2 / FS)  # (W - 1) / (2 fs) = 0.975 ms


# ----------------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(f_carrier_hz=1100.0), "must be an integer"),
        (dict(fs_hz=-1.0), "fs_hz must be a positive"),
        (dict(f_carrier_hz=10_000.0), "at least 4 samples"),
        (dict(trend_order=4), "trend_order"),
        (dict(n_harmonics=10), "below Nyquist"),
        (dict(n_cycles=0), "n_cycles"),
        (dict(hop=0), "hop"),
        (dict(axis=2), "out of bounds"),
    ],
)
def test_validation_messages(kwargs, match):
    args = dict(fs_hz=FS, f_carrier_hz=FC)
    args.update(kwargs)
    v = np.zeros(100)
    with pytest.raises(ValueError, match=match):
        demodulate(v, v, **args)


def test_validation_shapes_and_length():
    with pytest.raises(ValueError, match="same shape"):
        demodulate(np.zeros(100), np.zeros(99), FS, FC)
    with pytest.raises(ValueError, match="at least one window of 40"):
        demodulate(np.zeros(39), np.zeros(39), FS, FC)
    with pytest.raises(ValueError, match="1-D"):
        StreamingDemodulator(FS, FC).feed(np.zeros((2, 2)), np.zeros((2, 2)), 0)
    assert samples_per_cycle(20_000, 1_000) == 20
    assert samples_per_cycle(20_000, 20_000 / 30) == 30  # float ratio within 1e-9


def test_nan_sample_only_spoils_its_windows():
    v, i = _signal(400)
    v = v.copy()
    v[205] = np.nan
    d = demodulate(v, i, FS, FC)
    bad = ~np.isfinite(d.v_ac_v)
    # windows [s, s + 40) containing 205: s = 180, 200 -> indices 9, 10
    assert np.flatnonzero(bad).tolist() == [9, 10]
    assert np.isfinite(d.i_ac_a).all()


# ----------------------------------------------------------------------------- property
_V_PROP, _I_PROP = _signal(600, seed=9)
_BATCH_PROP = demodulate(_V_PROP, _I_PROP, FS, FC)


@settings(max_examples=examples(40), deadline=None)
@given(st.lists(st.integers(min_value=1, max_value=600), min_size=1, max_size=40))
def test_streaming_any_chunking_equals_batch(cuts):
    """Whatever the chunk boundaries, the windows are the batch's windows."""
    bounds = sorted({0, 600, *(c for c in cuts if c < 600)})
    sd = StreamingDemodulator(FS, FC)
    parts = [sd.feed(_V_PROP[a:b], _I_PROP[a:b], a) for a, b in zip(bounds[:-1], bounds[1:])]
    out = Demodulated.concatenate(parts)
    assert np.array_equal(out.start_index, _BATCH_PROP.start_index)
    np.testing.assert_allclose(out.v_ac_v, _BATCH_PROP.v_ac_v, rtol=1e-10)
    np.testing.assert_allclose(out.i_dc_a, _BATCH_PROP.i_dc_a, rtol=1e-10)
