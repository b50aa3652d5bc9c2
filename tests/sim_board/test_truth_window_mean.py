"""``solenoid_sim.truth.window_mean``: the truth averaged over an estimate's window (analytic checks)."""

import numpy as np
import pytest

from solenoid_sim.truth import window_mean

FS_HZ = 20000.0
N_PER_CYCLE = 20  # 1 kHz carrier at 20 kS/s


def test_whole_cycles_cancel_the_carrier_ripple_a_single_phase_does_not():
    k = np.arange(10_000)
    ripple_n = 5e-3 * np.sin(2 * np.pi * 1000.0 * k / FS_HZ + 0.7)
    f = 39.2e-3 + ripple_n
    first = np.arange(100, 9000, N_PER_CYCLE)  # phase-locked windows, as the estimates are
    # at one phase: 39.2 + 5 sin(0.7) = 42.42 mN every time
    assert np.allclose(f[first], 39.2e-3 + 5e-3 * np.sin(0.7))
    # two cycles (the demodulation window): the sine sums to zero over whole periods
    assert np.allclose(window_mean(k, f, first, 2 * N_PER_CYCLE), 39.2e-3, atol=1e-12)


def test_ramp_mean_is_the_window_midpoint_and_gaps_count_only_present_samples():
    k = np.concatenate([np.arange(0, 100), np.arange(150, 300)])  # samples 100..149 missing
    x = 2.0 * k.astype(float)
    # window [10, 50): mean of 2k = 2 * 29.5
    assert window_mean(k, x, [10], 40)[0] == pytest.approx(59.0)
    # window [90, 160) holds 90..99 and 150..159 only: mean of those
    assert window_mean(k, x, [90], 70)[0] == pytest.approx(np.mean(2.0 * np.r_[90:100, 150:160]))
    assert np.isnan(window_mean(k, x, [90], 70, full=True)[0])
    assert np.isnan(window_mean(k, x, [110], 20)[0])  # nothing in the window


def test_a_non_finite_sample_spoils_only_its_own_windows():
    k = np.arange(100)
    x = np.ones(100)
    x[30] = np.nan
    m = window_mean(k, x, [0, 21, 31, 60], 10)  # [21, 31) holds sample 30, [31, 41) does not
    assert m[0] == 1.0 and np.isnan(m[1]) and m[2] == 1.0 and m[3] == 1.0


def test_bad_arguments_raise_value_error():
    with pytest.raises(ValueError, match="n_samples"):
        window_mean(np.arange(3), np.ones(3), [0], 0)
    with pytest.raises(ValueError, match="shapes"):
        window_mean(np.arange(3), np.ones(4), [0], 2)
