"""The LOW_CARRIER gate's noise average (estimation.inductance.NoiseSmoother), on its own.

Its statistics are what the gate's bound rests on (module docstring of
``solenoid_service.estimate.inductance``, "Noise of the inductance"): the per-window residual
variance of the default fit is ``sigma**2 chi2_30/30``; neighbouring windows (hop = half a window)
share half their samples (a correlation of ~0.46), which makes the exponential average of weight
1/K worth about ``30 K`` degrees of freedom. Checked here on white noise through the real
demodulator; the rules (start, restart, skip, clip, never below the window's own) on hand-made
residuals with the arithmetic beside them.
"""

import math

import numpy as np
import pytest

from solenoid_service.estimate.dsp import demodulate
from solenoid_service.estimate.inductance import NOISE_CLIP_RATIO, NoiseSmoother

FS, FC, N = 20000.0, 1000.0, 20


def residual_rms(n_win: int, sigma: float, seed: int, hop: int = N) -> np.ndarray:
    """Residual RMS of ``n_win`` windows of white noise (plus a carrier, which the fit removes)."""
    rng = np.random.default_rng(seed)
    k = np.arange((n_win + 1) * hop + 2 * N)
    y = 0.3 * np.sin(2 * np.pi * k / N + 0.4) + 1.0 + rng.normal(0.0, sigma, k.size)
    d = demodulate(y, y, FS, FC, hop=hop)
    return np.asarray(d.v_resid_rms_v)[:n_win]


def run(sm: NoiseSmoother, rms, restart=None, skip=None):
    rms = np.asarray(rms, dtype=np.float64)
    z = np.zeros(rms.size, dtype=bool)
    return sm.update(rms, rms, z if restart is None else restart, z if skip is None else skip)[0]


def test_one_window_is_unbiased_with_thirty_degrees_of_freedom():
    s2 = residual_rms(20000, 1e-3, seed=1, hop=2 * N) ** 2 / 1e-6  # independent windows
    assert s2.mean() == pytest.approx(1.0, abs=0.01)  # W - p = 30: unbiased
    assert s2.var() == pytest.approx(2 / 30, rel=0.05)  # chi2_30 / 30


def test_overlapping_neighbours_correlate_by_one_half():
    s2 = residual_rms(40000, 1e-3, seed=2) ** 2
    r1 = np.corrcoef(s2[:-1], s2[1:])[0, 1]
    r2 = np.corrcoef(s2[:-2], s2[2:])[0, 1]
    # 20 of 40 samples shared: 1/2 for plain sums of squares, a little less after the fit's projection
    assert 0.42 < r1 < 0.5
    assert abs(r2) < 0.03  # two hops apart: no sample shared


@pytest.mark.parametrize("k", [4, 8, 16])
def test_the_average_has_thirty_k_degrees_of_freedom(k):
    s = residual_rms(60000, 1e-3, seed=k)
    sm = NoiseSmoother(k)
    m = np.empty(s.size)
    for j in range(s.size):  # the average itself: the gate's max() aside, one window at a time
        run(sm, s[j : j + 1])
        m[j] = sm._v_var_v2
    m = m[20 * k :] / 1e-6
    assert m.mean() == pytest.approx(1.0, abs=0.01)
    # var of an EMA of weight a over a series with lag-1 correlation rho only:
    # a (1 + 2 rho (1 - a)) / (2 - a) of one window's, i.e. a for rho = 1/2: 2 / (30 k)
    assert m.var() == pytest.approx(2 / (30 * k), rel=0.12)


def test_one_window_is_todays_gate():
    s = residual_rms(500, 1e-3, seed=3)
    np.testing.assert_array_equal(run(NoiseSmoother(1), s), s**2)


def test_never_below_the_windows_own_and_a_plain_mean_at_start():
    s = np.sqrt([1.0, 2.0, 3.0, 0.25, 0.25])
    g = run(NoiseSmoother(8), s)
    # running means 1, 1.5, 2, 1.5625, 1.3; the gate takes the larger of it and the window's own
    np.testing.assert_allclose(g, [1.0, 2.0, 3.0, 1.5625, 1.3], rtol=1e-12)
    assert np.all(g >= s**2)


def test_exponential_after_k_windows():
    sm = NoiseSmoother(4)
    run(sm, [1.0] * 4)
    run(sm, [np.sqrt(2.0)])  # 1 + (2 - 1) / 4
    assert sm._v_var_v2 == pytest.approx(1.25, rel=1e-12)


def test_an_event_moves_the_average_by_a_bounded_step():
    sm = NoiseSmoother(8)
    run(sm, [1.0] * 20)
    g = run(sm, [1e3])  # a step's residual, 1e6 times the noise variance
    assert g[0] == 1e6  # that window is judged on its own residual
    assert sm._v_var_v2 == pytest.approx(1.0 + (NOISE_CLIP_RATIO - 1.0) / 8, rel=1e-15)
    # while a lasting rise of the noise is believed within a few K windows (the clip lets the
    # average grow by at most 1 + 3/K per window; the windows themselves are judged on their own)
    g = run(sm, [3.0] * 20)
    assert np.all(g == 9.0) and sm._v_var_v2 > 8.0


def test_restart_and_skip():
    sm = NoiseSmoother(8)
    run(sm, [1.0] * 10)
    g = run(sm, [2.0, 1.0], restart=np.array([True, False]))
    np.testing.assert_allclose(g, [4.0, 2.5])  # afresh: 4, then the mean of 4 and 1
    before = sm._v_var_v2
    g = run(sm, [0.0, 100.0], skip=np.array([True, True]))  # a rail: no residual worth averaging
    assert sm._v_var_v2 == before and g[0] == before and g[1] == 1e4
    sm.reset()
    np.testing.assert_allclose(run(sm, [3.0]), [9.0])


def test_a_restart_at_a_skipped_window_leaves_nothing_to_average():
    sm = NoiseSmoother(8)
    run(sm, [1.0] * 10)
    g = run(sm, [5.0, 2.0], restart=np.array([True, False]), skip=np.array([True, False]))
    np.testing.assert_allclose(g, [25.0, 4.0])


def test_a_non_finite_residual_stays_itself_and_does_not_poison_the_average():
    sm = NoiseSmoother(8)
    run(sm, [1.0] * 10)
    g = run(sm, [math.nan, math.inf, 1.0])
    assert math.isnan(g[0]) and math.isinf(g[1]) and g[2] == 1.0
    assert sm._v_var_v2 == 1.0


def test_a_noiseless_stretch_does_not_stick_the_average_at_zero():
    sm = NoiseSmoother(8)
    run(sm, [0.0] * 10)  # exactly constant codes: residual 0
    run(sm, [1.0])
    assert sm._v_var_v2 == pytest.approx(1 / 8)


@pytest.mark.parametrize("bad", [0, -3, 1.5, True, "8"])
def test_windows_must_be_a_positive_integer(bad):
    with pytest.raises(ValueError, match="noise smoothing windows"):
        NoiseSmoother(bad)


def test_mismatched_lengths_are_refused():
    with pytest.raises(ValueError, match="one length"):
        NoiseSmoother(8).update(np.ones(3), np.ones(3), np.zeros(2, bool), np.zeros(3, bool))
