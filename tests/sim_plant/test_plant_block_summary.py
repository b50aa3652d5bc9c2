"""The per-block figures the firmware takes from the plant instead of computing them itself: the
kernel's code extremes and current-code sum, and the stream-rate truth picked from the kernel's
whole output. Each must equal what the numpy path (kept for stand-in hardware) gives."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from solenoid_sim import Hardware
from solenoid_sim.plant import ExternalInput
from solenoid_sim.stream import pick_truth


def _blocks(profile, volts: float, n_blocks: int = 5, n_dac: int = 37, seed: int = 3) -> list:
    hw = Hardware(profile, seed=seed)
    t = np.arange(n_blocks * n_dac) * hw.dac_period_s
    v = volts + 3.0 * np.sin(2 * np.pi * 1000.0 * t)
    return [hw.step(v[k * n_dac : (k + 1) * n_dac]) for k in range(n_blocks)]


@pytest.mark.parametrize("volts", [2.0, 40.0])  # 40 V: the amplifier clips and the current ADC saturates
def test_kernel_code_summaries_equal_numpy_reductions(profile, volts):
    blocks = _blocks(profile, volts)
    saturated = False
    for b in blocks:
        assert b.code_max == (int(b.v_codes.max()), int(b.i_codes.max()))
        assert b.code_min == (int(b.v_codes.min()), int(b.i_codes.min()))
        assert b.i_code_sum == int(b.i_codes.sum(dtype=np.int64))
        saturated |= b.adc_saturated
    assert saturated == (volts > 12)  # the high-voltage case does reach the code range's ends


@pytest.mark.parametrize("decimation", [10, 20, 40])
@pytest.mark.parametrize("t0", [0, 4, 148])
def test_truth_from_kernel_rows_equals_field_by_field(profile, decimation, t0):
    blocks = _blocks(profile, 2.0, n_blocks=4, n_dac=23)
    end = t0 + sum(b.n for b in blocks)
    fast = pick_truth(t0, end, decimation, blocks)
    slow = pick_truth(t0, end, decimation, [dataclasses.replace(b, rows=None) for b in blocks])
    assert fast is not None and slow is not None and fast.array is not None and slow.array is None
    assert (fast.k0, fast.decimation, list(fast.data)) == (slow.k0, slow.decimation, list(slow.data))
    assert len(fast) == len(slow) > 0
    for name in slow.data:
        np.testing.assert_array_equal(fast.data[name], slow.data[name])


def test_a_negative_rider_mass_is_refused_even_in_a_slice_of_a_checked_array(profile):
    hw = Hardware(profile)
    n_dac, n = 10, 40
    shared = np.full(2 * n, 0.005)
    shared.flags.writeable = False
    hw.step(np.zeros(n_dac), ExternalInput(np.zeros(n), added_mass_kg=shared[:n]))  # checked once
    hw.step(np.zeros(n_dac), ExternalInput(np.zeros(n), added_mass_kg=shared[n:]))
    bad = np.full(n, -0.001)
    with pytest.raises(ValueError, match="added_mass_kg"):
        hw.step(np.zeros(n_dac), ExternalInput(np.zeros(n), added_mass_kg=bad))
    writable = np.full(2 * n, 0.005)  # a writeable array is checked every time
    hw.step(np.zeros(n_dac), ExternalInput(np.zeros(n), added_mass_kg=writable[:n]))
    writable[n:] = -1.0
    with pytest.raises(ValueError, match="added_mass_kg"):
        hw.step(np.zeros(n_dac), ExternalInput(np.zeros(n), added_mass_kg=writable[n:]))
