"""Self-calibration (estimate/selfcal.py) on synthetic flights whose answer is known.

The flights are made here, independently of the module's own integrator and of the simulator:
a coil law of another form than either (``L = (L_a + L_b / (1 + x/g) - s x) / (1 + kappa I**2)``),
mechanics off INFO's nominal values by a few per cent, a current that decays after the step
with its own time constant, symplectic Euler at 2 us with static friction above sliding friction,
and each estimate the mean of ``L`` over its window (1 ms, or the demodulator's 2 ms hopped by 1 ms)
plus white noise.
"""

import math

import numpy as np
import pytest

from solenoid_service.errors import CalibrationError
from solenoid_service.estimate.selfcal import (
    Flight,
    Priors,
    SelfCalError,
    build_selfcal,
    fit_stop_saturation,
    stop_contact,
)

# Each flight's fit takes seconds (minutes on a loaded box): slow, and a longer timeout.
pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]

# The truth.
L_A, L_B, GAP, SLOPE, KAPPA = 2.0e-3, 17.0e-3, 2.5e-3, 0.88, 0.8
MASS, K, X0, ALPHA, ZETA, F_C, F_S, E = 5.0e-3, 52.0, 3.1e-3, 4.3, 0.04, 1.5e-3, 2.2e-3, 0.35
STROKE = 5.0e-3
#: INFO's nominal mechanics: k, m, x0, alpha each off the truth.
PRIOR = Priors(spring_k_n_per_m=50.0, mass_kg=4.8e-3, x0_m=3.0e-3, alpha=4.55, stroke_min_m=0.0, stroke_max_m=STROKE)
NOISE_H = 5e-6  # per estimate; the simulated DS-05A board scatters ~20 uH at 1 kHz
TRUTH: dict = {}  # the last flight's true x(t), v(t) (for a failing test's report)
WINDOW_S = 1e-3


def l_true(x, i):
    x = np.asarray(x, dtype=np.float64)
    return (L_A + L_B / (1.0 + x / GAP) - SLOPE * x) / (1.0 + KAPPA * np.asarray(i) ** 2)


def dl_dx_true(x, i):
    return (-L_B / GAP / (1.0 + x / GAP) ** 2 - SLOPE) / (1.0 + KAPPA * i * i)


def x_of_l(lh, i):
    """The truth's inverse (bisection on the monotone curve)."""
    lo, hi = np.zeros_like(lh), np.full_like(lh, STROKE + 1e-3)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        above = l_true(mid, i) > lh  # L falls with x: still left of the answer
        lo, hi = np.where(above, mid, lo), np.where(above, hi, mid)
    return 0.5 * (lo + hi)


def make_flight(
    i_r,
    *,
    hold_a=0.2,
    tau_s=2e-3,
    duration_s=0.7,
    f_c=F_C,
    f_s=F_S,
    seed=1,
    noise_h=NOISE_H,
    stroke=STROKE,
    e=E,
    window_s=WINDOW_S,
    told_window_s=None,
) -> Flight:
    """One release; each estimate the mean over ``window_s`` centred on its instant, one per
    ``WINDOW_S`` (the demodulator's windows overlap when ``window_s`` is longer); the flight says
    its window is ``told_window_s`` (default the true one)."""
    rng = np.random.default_rng(seed)
    dt = 2e-6
    n = int(duration_s / dt)
    c = 2 * ZETA * math.sqrt(K * MASS)
    x, v, stuck = 0.0, 0.0, True
    xs = np.empty(n)
    vs = np.empty(n)
    cur = np.empty(n)
    for j in range(n):
        t = j * dt
        i = i_r + (hold_a - i_r) * math.exp(-(t - 0.02) / tau_s) if t > 0.02 else hold_a  # step at 20 ms
        f_mag = 0.5 * ALPHA * abs(dl_dx_true(x, i)) * i * i
        f_net = K * (X0 - x) - f_mag  # the magnet closes the gap
        if stuck:
            against_stop = (x <= 0.0 and f_net <= 0) or (x >= stroke and f_net >= 0)
            if against_stop or abs(f_net) <= f_s:
                xs[j], cur[j] = x, i
                continue
            stuck = False
        f = f_net - c * v - f_c * math.copysign(1.0, v if v != 0 else f_net)
        vn = v + f / MASS * dt
        if vn * v < 0 and abs(f_net) <= f_s:
            vn, stuck = 0.0, True
        v = vn
        x += v * dt
        if x > stroke:
            x, v = stroke, -e * v
        elif x < 0.0:
            x, v = 0.0, -e * v
            if abs(v) < 1e-3:
                v, stuck = 0.0, True
        xs[j], vs[j], cur[j] = x, v, i
    TRUTH.update(t=np.arange(n) * dt, x=xs, v=vs)
    hop, span = int(round(WINDOW_S / dt)), int(round(window_s / dt))
    m = (n - span) // hop + 1
    csum_l = np.concatenate([[0.0], np.cumsum(l_true(xs, cur))])
    csum_i = np.concatenate([[0.0], np.cumsum(cur)])
    start = np.arange(m) * hop
    lw = (csum_l[start + span] - csum_l[start]) / span
    iw = (csum_i[start + span] - csum_i[start]) / span
    t = (start + 0.5 * span) * dt
    told = window_s if told_window_s is None else told_window_s
    return Flight(t, lw + rng.normal(0, noise_h, m), iw + rng.normal(0, 1e-4, m), i_r, told)


def contacts(currents=(0.12, 0.16, 0.2, 0.25, 0.3), n=200, seed=3):
    rng = np.random.default_rng(seed)
    out = []
    for i in currents:
        lh = l_true(0.0, i) + rng.normal(0, NOISE_H, n)
        out.append(stop_contact(lh, np.full(n, i)))
    return out


@pytest.fixture(scope="module")
def report():
    flights = [make_flight(i, seed=10 + j) for j, i in enumerate((0.02, 0.03, 0.04))]
    return build_selfcal(flights, contacts(), PRIOR)


def test_stop_saturation_is_recovered():
    l00, kappa = fit_stop_saturation(contacts())
    assert l00 == pytest.approx(float(l_true(0.0, 0.0)), rel=1e-4)
    assert kappa == pytest.approx(KAPPA, rel=0.05)


def test_dynamics_are_identified_from_the_motion(report):
    w_true = math.sqrt(K / MASS)  # 102.0 rad/s; INFO says 102.1: a prior off by 2 %
    for f in report.flights:
        assert f.omega_rad_s == pytest.approx(w_true, rel=0.01), f
        assert f.impacts >= 1
        # The impact falls between two estimates: the highest sampled x is within a sample's
        # travel (~0.2 mm at the impact speed) below the stop, never beyond it.
        assert STROKE - 0.25e-3 < f.x_reach_m[1] <= STROKE
        # residual near the noise: the ODE and the window model describe the flight (a stalled
        # or sticking flight leaves hundreds of times the scatter)
        assert f.residual_rms_h < 8 * NOISE_H
    # x0 (3.1 mm, INFO says 3.0) from the motion, with the friction split off it
    assert report.x0_m == pytest.approx(X0, abs=40e-6)
    assert report.friction_m == pytest.approx(F_C / K, abs=15e-6)


def test_position_is_recovered_over_the_whole_stroke(report):
    # Bound: 10 um over 0.05-4.95 mm at the release currents and at currents no flight used
    # (0, 0.1, 0.2 A: the saturation law from the stop carries the curve there).
    x = np.linspace(0.05e-3, 4.95e-3, 60)
    worst = 0.0
    for i in (0.0, 0.03, 0.05, 0.1, 0.2):
        xe = report.table.position_m(l_true(x, i), np.full(x.size, i))
        assert np.all(np.isfinite(xe)), i
        worst = max(worst, float(np.max(np.abs(xe - x))))
    print(f"\nself-calibration on synthetic flights: worst position error {worst * 1e6:.2f} um")
    assert worst < 10e-6
    # A quadratic in L over the stroke (the INFO form) errs by far more on this coil.
    q = np.polyfit(l_true(x, 0.0), x, 2)
    assert np.max(np.abs(np.polyval(q, l_true(x, 0.0)) - x)) > 5 * worst


def test_the_flights_agree_after_desaturation(report):
    assert report.spread_m < 10e-6
    assert report.saturation_per_a2 == pytest.approx(KAPPA, rel=0.05)


def test_a_mover_resting_on_either_stop_is_in_range_at_every_current(report):
    # PROTOCOL.md section 6: inside the stroke plus stroke_tolerance_m (25 um by default) is in
    # range. The table's L grid is coarse at the open end (|dL/dx| smallest), so a row that ended
    # at its last grid point inside the curve stopped short of the open stop at some currents.
    tol = 25e-6
    i_max = float(report.table.current_a[-1])
    for i in np.linspace(0.0, i_max, 97):
        lo, hi = report.table.position_range_m(float(i))
        assert lo <= -tol and hi >= STROKE + tol, (i, lo, hi)
        # ... and the true inductance on each stop gives the stop, not an extrapolation far off it
        xs = report.table.position_m(l_true(np.array([0.0, STROKE]), i), np.full(2, i))
        assert np.all(np.abs(xs - [0.0, STROKE]) < 10e-6), (i, xs)


# ----------------------------------------------------------------------------- refusals
def test_no_contact_is_refused():
    # A mover still moving (or creeping) while "held": the inductance drifts.
    lh = np.linspace(19e-3, 18.5e-3, 200)
    with pytest.raises(SelfCalError, match="no end-stop contact detected") as ei:
        stop_contact(lh, np.full(200, 0.15))
    assert ei.value.reason == "contact"
    assert isinstance(ei.value, CalibrationError)
    with pytest.raises(SelfCalError, match="no end-stop contact"):
        build_selfcal([make_flight(0.04)], [], PRIOR)


def test_a_saturated_adc_is_refused():
    fl = make_flight(0.04)
    bad = Flight(fl.t_s, fl.inductance_h, fl.current_a, fl.release_current_a, fl.window_s, adc_saturated=3)
    with pytest.raises(SelfCalError, match="saturated ADC") as ei:
        build_selfcal([bad], contacts(), PRIOR)
    assert ei.value.reason == "adc"


def test_too_few_samples_are_refused():
    fl = make_flight(0.04, duration_s=0.1)
    with pytest.raises(SelfCalError) as ei:
        build_selfcal([fl], contacts(), PRIOR)
    assert ei.value.reason in ("samples", "friction")


def test_too_much_friction_is_refused():
    # Sliding friction of 40 mN (0.8 mm of spring): the mover stalls short of the open stop.
    fl = make_flight(0.04, f_c=40e-3, f_s=45e-3)
    with pytest.raises(SelfCalError, match="friction|open stop") as ei:
        build_selfcal([fl], contacts(), PRIOR)
    assert ei.value.reason == "friction"


def test_a_non_monotone_curve_is_refused(monkeypatch):
    import solenoid_service.estimate.selfcal as sc

    real = sc.fit_flight

    def bumpy(*a, **kw):
        f = real(*a, **kw)
        curve = f.curve.copy()
        curve[3] += 5e-3  # a wiggle much larger than the slope
        return sc.FlightFit(**{**f.__dict__, "curve": curve})

    monkeypatch.setattr(sc, "fit_flight", bumpy)
    with pytest.raises(SelfCalError, match="not monotone") as ei:
        build_selfcal([make_flight(0.04)], contacts(), PRIOR)
    assert ei.value.reason == "monotone"


def _worst_error_m(rep, i_a=0.03):
    x = np.linspace(0.05e-3, 4.95e-3, 60)
    return float(np.max(np.abs(rep.table.position_m(l_true(x, i_a), np.full(x.size, i_a)) - x)))


def test_the_fit_averages_over_the_demodulators_window():
    # The service's estimates each average 2 ms, one per 1 ms. Told so, the fit is as good as on
    # 1 ms windows; told 1 ms (the bug before), the fast part of the flight is read wrong.
    kw = {"window_s": 2e-3, "seed": 21}
    right = build_selfcal([make_flight(0.03, **kw)], contacts(), PRIOR)
    wrong = build_selfcal([make_flight(0.03, told_window_s=1e-3, **kw)], contacts(), PRIOR)
    e_right, e_wrong = _worst_error_m(right), _worst_error_m(wrong)
    print(f"\n2 ms windows: worst error {e_right * 1e6:.2f} um told 2 ms, {e_wrong * 1e6:.2f} um told 1 ms")
    assert e_right < 10e-6
    assert e_wrong > 1.5 * e_right
