"""``--self`` writes the ring-down's viscous damping into the calibration (and the file keeps it)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from solenoid_service.estimate.calfile import dumps_calibration, loads_calibration
from solenoid_service.estimate.models import TableCalibration
from solenoid_service.tools.calibrate.analysis import BoardConstants
from solenoid_service.tools.calibrate.selfcal import calibration_of


def test_the_calibration_carries_two_zeta_omega_m():
    # two flights, zeta 0.05 and 0.06, weighted by their estimates (300 and 100): zeta = 0.0525;
    # omega = 100 rad/s and INFO's k = 50 N/m give m = k / omega^2 = 5 g and
    # c = 2 zeta omega m = 2 * 0.0525 * 100 * 0.005 = 0.0525 N s/m
    table = TableCalibration(
        np.linspace(0.0106, 0.02, 5), np.array([0.0, 0.2]), np.tile(np.linspace(5e-3, 0.0, 5), (2, 1))
    )
    flights = (SimpleNamespace(zeta=0.05, t_s=np.zeros(300)), SimpleNamespace(zeta=0.06, t_s=np.zeros(100)))
    report = SimpleNamespace(table=table, omega_rad_s=100.0, x0_m=2.95e-3, flights=flights, curve=None)
    constants = BoardConstants(50.0, 4.8e-3, 3e-3, 4.55, 20.0, 20.0, 0.0, 5e-3)
    cal = calibration_of(report, constants, 1000.0, "self-calibration (no reference)")
    assert cal.mass_kg == pytest.approx(0.005, rel=1e-12)
    assert cal.damping_n_s_per_m == pytest.approx(0.0525, rel=1e-12)
    # the free mover's decay rate is zeta omega again
    assert cal.damping_rate_per_s == pytest.approx(0.0525 * 100.0, rel=1e-12)
    assert loads_calibration(dumps_calibration(cal)).damping_n_s_per_m == cal.damping_n_s_per_m
    assert math.isclose(cal.x0_m, 2.95e-3)
