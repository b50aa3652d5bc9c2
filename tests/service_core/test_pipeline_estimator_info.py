"""The [estimation] speed options reach the estimator, and the board's info publishes its delay and noise."""

import math

import pytest

from solenoid_protocol import BoardInfo, InfoCalibration, InfoIdentity, InfoScaling
from solenoid_service.config import parse_config
from solenoid_service.errors import ConfigError
from solenoid_service.estimate.models import Calibration
from solenoid_service.runtime.pipeline import BoardPipeline, estimator_options

from .fakeboard import A_CAL, B_CAL, C_CAL, I_LSB, V_LSB, l_of_x

INFO = BoardInfo(
    InfoIdentity(3, 1, 1, 0, 0, 12, 20, 7, 200000, 20000, 3.0, 1000.0),
    InfoScaling(V_LSB, 2048.0, I_LSB, 2048.0, 12.0, 0.5, 20e-6),
    InfoCalibration(
        1, A_CAL, B_CAL, C_CAL, 4.55, 50.0, 0.0048, 0.003, 20.0, 20.0, 0.0, 0.005, l_of_x(0.005), l_of_x(0.0), 1000.0
    ),
)
FIGURES = ("force_delay_s", "force_rw_delay_s", "force_noise_n", "position_delay_s", "position_noise_m")


def pipeline(estimation: dict) -> BoardPipeline:
    est = parse_config({"estimation": estimation}).estimation
    return BoardPipeline(
        INFO,
        Calibration.from_info(INFO.calibration),
        fs_hz=20000,
        f_carrier_hz=1000,
        force_estimator=est.force_estimator,
        measurement_noise_m=est.measurement_noise_m,
        estimator_options=estimator_options(est),
    )


def test_defaults_are_documented_values():
    est = parse_config({}).estimation
    assert (est.direct_cutoff_hz, est.kalman_force_rate_noise_n_per_sqrt_s) == (30.0, 0.15)


@pytest.mark.parametrize("key", ["direct_cutoff_hz", "kalman_force_rate_noise_n_per_sqrt_s"])
@pytest.mark.parametrize("bad", [0, -1.0, "fast"])
def test_bad_speed_options_are_refused(key, bad):
    with pytest.raises(ConfigError, match=key):
        parse_config({"estimation": {key: bad}})


def test_direct_cutoff_reaches_the_estimator_and_the_info():
    p = pipeline({"force_estimator": "direct", "direct_cutoff_hz": 60})
    assert p.estimator.cutoff_hz == 60.0
    e = p.calibration_dict()["estimator"]
    assert e["name"] == "direct" and e["cutoff_hz"] == 60.0
    assert all(math.isfinite(e[k]) for k in FIGURES)
    slow = pipeline({"force_estimator": "direct", "direct_cutoff_hz": 20}).estimator_dict()
    assert slow["force_noise_n"] < e["force_noise_n"]  # a lower corner is quieter


def test_kalman_speed_trades_delay_for_noise_in_the_info():
    fast = pipeline({"kalman_force_rate_noise_n_per_sqrt_s": 0.5}).calibration_dict()["estimator"]
    slow = pipeline({"kalman_force_rate_noise_n_per_sqrt_s": 0.05}).calibration_dict()["estimator"]
    assert fast["force_rate_noise_n_per_sqrt_s"] == 0.5
    assert fast["force_delay_s"] < slow["force_delay_s"] and fast["force_noise_n"] > slow["force_noise_n"]
    # the figures follow the configured position noise: with twice the noise the filter trusts the
    # measurement less (slower) and is still noisier (the force noise grows ~ sigma**(1/6) at fixed q_F)
    loud = pipeline({"kalman_force_rate_noise_n_per_sqrt_s": 0.05, "measurement_noise_m": 2e-5}).estimator_dict()
    assert loud["assumed_position_noise_m"] == 2e-5
    assert loud["force_noise_n"] > 1.05 * slow["force_noise_n"] and loud["force_delay_s"] > slow["force_delay_s"]


def test_no_calibration_publishes_no_figures():
    p = BoardPipeline(INFO, None, fs_hz=20000, f_carrier_hz=1000, calibration_error="broken")
    e = p.calibration_dict()["estimator"]
    assert e["name"] == "kalman" and all(e[k] is None for k in FIGURES)
