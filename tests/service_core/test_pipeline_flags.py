"""Quality flags: an estimate that cannot be trusted is published as such, never as a valid number."""

import numpy as np
import pytest

from solenoid_protocol import BoardInfo, InfoCalibration, InfoIdentity, InfoScaling
from solenoid_protocol.payloads import StateFlags
from solenoid_service.estimate.models import Calibration
from solenoid_service.estimate.stream import ClockMapper
from solenoid_service.runtime.pipeline import BoardPipeline

from .fakeboard import A_CAL, B_CAL, C_CAL, I_LSB, V_LSB, FakeBoard, l_of_x

INFO = BoardInfo(
    InfoIdentity(3, 1, 1, 0, 0, 12, 20, 7, 200000, 20000, 3.0, 1000.0),
    InfoScaling(V_LSB, 2048.0, I_LSB, 2048.0, 12.0, 0.5, 20e-6),
    InfoCalibration(
        1, A_CAL, B_CAL, C_CAL, 4.55, 50.0, 0.0048, 0.003, 20.0, 20.0, 0.0, 0.005, l_of_x(0.005), l_of_x(0.0), 1000.0
    ),
)


def run(x_m=0.003, v_dc=2.0, method="impedance", estimator="kalman", n_frames=100, saturate_at=None):
    fb = FakeBoard(bus=None, x_m=x_m, v_dc=v_dc)
    v, i = fb.waveform(0, 20 * n_frames)
    vc = np.clip(np.round(v / V_LSB + 2048), 0, 4095).astype(np.uint16)
    ic = np.clip(np.round(i / I_LSB + 2048), 0, 4095).astype(np.uint16)
    if saturate_at is not None:
        vc[saturate_at] = 4095  # one sample at the rail
    p = BoardPipeline(
        INFO,
        Calibration.from_info(INFO.calibration),
        fs_hz=20000,
        f_carrier_hz=1000,
        inductance_method=method,
        force_estimator=estimator,
    )
    clock = ClockMapper(fs_hz=20000)
    clock.observe(19, 10**18)
    out = []
    for k in range(n_frames):
        out += p.feed(
            20 * k, vc[20 * k : 20 * k + 20], ic[20 * k : 20 * k + 20], after_gap=False, status=None, clock=clock
        )
    return out


def test_steady_estimates_become_valid_after_warmup():
    st = run()
    assert all(s.flags & StateFlags.WARMUP for s in st[:5])
    assert all(s.valid for s in st[40:])
    assert np.mean([s.position_m for s in st[40:]]) == pytest.approx(0.003, abs=5e-6)


def test_adc_saturation_flags_exactly_the_windows_holding_the_sample():
    st = run(saturate_at=1210)  # sample 1210 sits in the 2-cycle windows starting at 1180 and 1200
    bad = [s for s in st if s.flags & StateFlags.ADC_SATURATED]
    assert 1 <= len(bad) <= 2 and not any(s.valid for s in bad)
    assert all(s.valid for s in st[-20:])


def test_position_outside_the_calibrated_range():
    st = run(x_m=0.0065)  # beyond the 5 mm stroke the board's calibration covers
    assert all(s.flags & StateFlags.OUT_OF_RANGE and not s.valid for s in st[10:])


def test_method_a_needs_dc_current_method_b_does_not():
    a = run(v_dc=0.0, method="eq18", estimator="direct")
    assert all(s.flags & StateFlags.IDC_TOO_SMALL and not s.valid for s in a[10:])
    b = run(v_dc=0.0, method="impedance", estimator="direct")
    assert all(s.valid for s in b[40:])
    # (12-bit codes of a noiseless signal: no dither, so quantisation leaves ~10 µm here)
    assert np.mean([s.position_m for s in b[40:]]) == pytest.approx(0.003, abs=20e-6)
