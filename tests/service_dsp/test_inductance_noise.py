"""Predicted inductance noise (estimation.inductance_std_h) against Monte Carlo on analytic signals.

The prediction is what LOW_CARRIER rests on, so it is checked against the scatter of the
inductance itself: a coil ``Z = R + j w L`` driven by a pure carrier, white Gaussian noise
added to both channels, many independent windows.
"""

import numpy as np
import pytest

from solenoid_service.estimate.dsp import demodulate
from solenoid_service.estimate.inductance import estimate_inductance, inductance_std_h, phasor_noise_gain

FS, FC, N = 20000.0, 1000.0, 20
R, L = 20.0, 0.015
W_RAD = 2 * np.pi * FC


def windows(amp_v, sigma_v, sigma_i, n_win=4000, seed=1, i_dc=0.1):
    rng = np.random.default_rng(seed)
    k = np.arange(n_win * 2 * N)
    z = complex(R, W_RAD * L)
    i_ph = amp_v / z
    ph = np.exp(2j * np.pi * k / N)
    v = (amp_v * ph).real + R * i_dc + rng.normal(0, sigma_v, k.size)
    i = (i_ph * ph).real + i_dc + rng.normal(0, sigma_i, k.size)
    # hop = W: independent windows, so their scatter is the single-window noise
    return demodulate(v, i, FS, FC, hop=2 * N)


def test_noise_gain_of_a_plain_dft_is_two_times_two_over_w():
    # one cycle, no trend beyond the mean, no harmonics: the DFT, each quadrature sigma sqrt(2/W)
    assert phasor_noise_gain(N, 1, 0, 1) == pytest.approx(2 * 2 / N, rel=1e-12)
    # the default fit costs a little (module table of dsp: 1.09 and 1.03 -> 1.09**2 + 1.03**2 = 2.25)
    assert phasor_noise_gain(N, 2) / (2 / (2 * N)) == pytest.approx(2.25, abs=0.02)


@pytest.mark.parametrize("method", ["impedance", "eq18"])
@pytest.mark.parametrize(
    "amp_v,sigma_v,sigma_i", [(3.0, 6e-3, 2.5e-4), (0.3, 6e-3, 2.5e-4), (1.0, 0.0, 1e-3), (1.0, 3e-2, 0.0)]
)
def test_predicted_inductance_std_matches_the_scatter(method, amp_v, sigma_v, sigma_i):
    d = windows(amp_v, sigma_v, sigma_i)
    est = estimate_inductance(d, method=method)
    pred = inductance_std_h(d, est.inductance_h, method=method)
    measured = np.std(est.inductance_h)
    # 4000 windows: the sample std is good to ~1.1 %; the circular-noise approximation (quadrature
    # gains 1.03 and 1.09) and first-order error propagation add a few per cent at these SNRs
    assert np.median(pred) == pytest.approx(measured, rel=0.08)
    assert np.all(np.isfinite(pred)) and np.all(pred > 0)


def test_no_carrier_is_noise_far_beyond_any_inductance():
    d = windows(0.0, 0.0, 0.0, n_win=10)  # phasors and residuals are rounding dust: a ratio of noise
    assert np.all(inductance_std_h(d) > 1e3 * L)
    exact = windows(0.0, 0.0, 0.0, n_win=10, i_dc=0.0)  # zero samples: exactly no carrier
    assert np.all(np.isinf(inductance_std_h(exact)))
