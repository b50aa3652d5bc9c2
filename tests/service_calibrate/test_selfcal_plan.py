"""The ``--self`` plan and record (tools/calibrate/selfcal.py): pure, no board."""

import numpy as np
import pytest

from solenoid_service.estimate.dsp import StreamingDemodulator
from solenoid_service.estimate.selfcal import Flight, Priors, StopContact
from solenoid_service.tools.calibrate.selfcal import (
    CONTACT_FACTORS,
    RELEASE_FACTORS,
    estimate_window_s,
    load_record,
    save_record,
    self_plan,
)


def test_plan_scales_with_the_pull_in_current_when_the_drive_can_reach_it():
    plan = self_plan(0.138, 1.0, 0.0, drive_max_a=0.35)  # DS-05A: 20 ohm, (10 - 3) V
    assert plan.pull_a == pytest.approx(CONTACT_FACTORS[0] * 0.138)
    assert plan.contact_a == pytest.approx(tuple(f * 0.138 for f in CONTACT_FACTORS))
    assert plan.release_a == pytest.approx(tuple(f * 0.138 for f in RELEASE_FACTORS))


def test_plan_keeps_the_contacts_within_what_the_drive_can_hold():
    # TAU0730: 40 ohm, (10 - 3) V -> 0.175 A, below twice its ~0.16 A pull-in: four distinct
    # contacts from the cap down to 70 % of it (not five copies of the cap).
    plan = self_plan(0.16, 1.0, 0.0, drive_max_a=0.175)
    assert plan.pull_a == pytest.approx(0.175)
    assert max(plan.contact_a) <= 0.175
    assert len(set(plan.contact_a)) == 4
    assert min(plan.contact_a) == pytest.approx(0.7 * 0.175)
    assert max(plan.release_a) < min(plan.contact_a)


def test_record_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    contacts = [StopContact(0.2, 19.4e-3, 2e-5, 200), StopContact(0.16, 19.5e-3, 2.1e-5, 201)]
    flights = [
        Flight(np.arange(50) * 1e-3, rng.normal(15e-3, 1e-3, 50), np.full(50, 0.03), 0.03, 1e-3, adc_saturated=2)
    ]
    prior = Priors(50.0, 4.8e-3, 3e-3, 4.55, 0.0, 5e-3)
    path = tmp_path / "run.npz"
    save_record(path, contacts, flights, prior)
    c2, f2, p2 = load_record(path)
    assert c2 == contacts and p2 == prior
    assert f2[0].release_current_a == 0.03 and f2[0].window_s == 1e-3 and f2[0].adc_saturated == 2
    np.testing.assert_array_equal(f2[0].inductance_h, flights[0].inductance_h)
    np.testing.assert_array_equal(f2[0].t_s, flights[0].t_s)


@pytest.mark.parametrize("fs_hz, carrier_hz", [(20000.0, 1000.0), (20000.0, 500.0), (40000.0, 2000.0)])
def test_a_flight_is_averaged_over_the_service_demodulators_window(fs_hz, carrier_hz):
    # The flight model averages x(t) over what one estimate saw: the demodulator's window (two
    # carrier periods), not the period between estimates (a 1 ms model read the TAU0730's fast
    # first 3 mm 20-50 um off).
    dm = StreamingDemodulator(fs_hz=fs_hz, f_carrier_hz=carrier_hz)
    assert estimate_window_s(carrier_hz) == pytest.approx(dm.window_samples / fs_hz)
    assert estimate_window_s(carrier_hz) == pytest.approx(2.0 * dm.hop / fs_hz)
