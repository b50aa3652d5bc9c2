"""Hardware API: block layout, determinism, block-size invariance, snapshots, scaling, errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from solenoid_sim import TRUTH_NAMES, ExternalInput, Hardware, Nonidealities

from .plant_helpers import constant_force, run


def _drive(n_dac: int) -> np.ndarray:
    t = np.arange(n_dac) * 20e-6
    return 1.6 + 3.0 * np.sin(2 * np.pi * 1000.0 * t)


def test_block_layout(profile):
    hw = Hardware(profile, seed=5)
    blk = hw.step(_drive(50))
    assert blk.n == 200 and blk.sample_index == 0 and hw.sample_index == 200
    assert blk.v_codes.dtype == np.uint16 and blk.i_codes.dtype == np.uint16
    assert blk.v_codes.max() <= 4095
    assert tuple(blk.truth) == TRUTH_NAMES
    for name, arr in blk.truth.items():
        assert arr.dtype == np.float64 and arr.shape == (200,), name
    np.testing.assert_allclose(blk.t_s, np.arange(200) * 5e-6)
    assert hw.t_s == pytest.approx(1e-3)
    blk2 = hw.step(_drive(50))
    assert blk2.sample_index == 200 and blk2.t0_s == pytest.approx(1e-3)
    np.testing.assert_allclose(hw.sample_times_s(4), (400 + np.arange(4)) * 5e-6)


def test_same_seed_same_codes_any_block_size(profile):
    """Splitting the run into other blocks changes nothing (constant external input)."""
    a = run(Hardware(profile, seed=7), _drive(2000), constant_force(0.01), block_dac=2000)
    b = run(Hardware(profile, seed=7), _drive(2000), constant_force(0.01), block_dac=37)
    for key in ("v_codes", "i_codes", "position_m", "current_a", "temperature_c"):
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_snapshot_restore_and_reset(profile):
    hw = Hardware(profile, seed=11)
    first = hw.step(_drive(300))
    snap = hw.state
    cont = hw.step(_drive(300))
    other = Hardware(profile, seed=999)
    other.restore(snap)
    again = other.step(_drive(300))
    np.testing.assert_array_equal(cont.v_codes, again.v_codes)
    np.testing.assert_array_equal(cont.truth["current_a"], again.truth["current_a"])
    assert again.sample_index == cont.sample_index
    assert snap.t_s == pytest.approx(300 * 4 * 5e-6) and snap.current_a == pytest.approx(
        first.truth["current_a"][-1], abs=2e-3
    )
    with pytest.raises(dataclasses.FrozenInstanceError):
        snap.position_m = 0.0
    hw.reset()
    assert hw.sample_index == 0
    np.testing.assert_array_equal(hw.step(_drive(300)).i_codes, first.i_codes)
    hw.reset(x_init_m=1e-3, temperature_c=50.0)
    assert hw.state.position_m == 1e-3 and hw.state.temperature_c == 50.0


def test_scaling_matches_the_protocol(profile):
    codec = pytest.importorskip("solenoid_protocol.codec")
    hw = Hardware(profile)
    info = codec.InfoScaling(**hw.scaling.as_info_fields())
    # 24 V / 4096 = 5.859 mV per LSB, 1 A / 4096 = 0.244 mA per LSB, offset 2048, DAC every 20 us
    assert info.voltage_scale_v_per_lsb == 24.0 / 4096 and info.current_scale_a_per_lsb == 1.0 / 4096
    assert info.voltage_offset_lsb == 2048 and info.current_offset_lsb == 2048
    assert info.dac_period_s == 20e-6 and info.current_limit_a == 0.5
    blk = Hardware(profile, Nonidealities().replace(adc_quantisation=True)).step(_drive(100))
    v, i = codec.codes_to_si(blk.v_codes, blk.i_codes, info)
    np.testing.assert_allclose(v, blk.v_adc_v, rtol=1e-12)
    np.testing.assert_allclose(i, blk.i_adc_a, rtol=1e-12)
    cal = codec.InfoCalibration(**profile.stored_calibration.as_info_fields())
    assert cal.cal_model == codec.CAL_MODEL_QUADRATIC


def test_codes_follow_the_truth_within_noise(profile):
    hw = Hardware(profile, seed=1)
    tr = run(hw, _drive(5000))
    lsb_i = hw.scaling.current_scale_a_per_lsb
    err = (tr["i_codes"].astype(float) - 2048) * lsb_i - tr["current_a"]
    assert np.abs(err).max() < 5 * lsb_i  # 1 LSB noise, Irwin-Hall bounded at 3.46 LSB, + rounding


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"x_init_m": 6e-3}, "x_init_m"),
        ({"temperature_c": -300.0}, "temperature_c"),
        ({"substeps": 3}, "substeps"),
    ],
)
def test_bad_construction(profile, kwargs, match):
    with pytest.raises(ValueError, match=match):
        Hardware(profile, **kwargs)


def test_bad_steps(profile):
    hw = Hardware(profile)
    with pytest.raises(ValueError, match="finite"):
        hw.step(np.array([0.0, np.nan]))
    with pytest.raises(ValueError, match="finite"):
        hw.step(np.zeros(2), ExternalInput(np.array([0.0] * 7 + [np.inf])))
    with pytest.raises(ValueError, match="non-empty"):
        hw.step(np.zeros(0))
    with pytest.raises(ValueError, match="1-D"):
        hw.step(np.zeros((2, 2)))
    assert hw.sample_index == 0  # a refused step does not advance the hardware
    with pytest.raises(TypeError):
        Hardware(profile, nonideal={"saturation": False})


def test_profile_by_name_and_none_external(profile):
    hw = Hardware("ds05a")
    assert hw.profile == profile
    blk = hw.step(np.zeros(10), ExternalInput.none(40))
    assert np.all(blk.truth["force_ext_n"] == 0.0)


def test_filter_discretisation_matches_scipy_expm():
    """The plant's BLAS-free discretisation of the output filter against scipy's expm."""
    import scipy.linalg

    from solenoid_sim.plant import _lpf_matrices

    w, q = 2 * np.pi * 15e3, 2**-0.5
    m = np.zeros((5, 5))
    m[0, 1], m[1, 0], m[1, 1], m[1, 3], m[2, 0], m[3, 4] = 1.0, -w * w, -w / q, w * w, 1.0, 1.0
    for dt in (2.5e-6, 5e-6, 1e-4):
        ref = scipy.linalg.expm(m * dt)
        phi, g0, g1 = _lpf_matrices(15e3, q, dt)
        got = np.column_stack((phi, g0, g1))
        np.testing.assert_allclose(got, ref[:3], rtol=1e-11, atol=1e-15 * np.abs(ref).max())
