"""The pieces that make the self-calibration fit fast and robust (estimate/selfcal.py), on synthetic
data with a known answer: the exact-step integrator against an independent fine-step one, omega
from the turning points, and the multi-start that escapes a local minimum the single start falls in.
"""

import math

import numpy as np
import pytest

from solenoid_service.estimate.selfcal import (
    Flight,
    SelfCalError,
    fit_flight,
    fit_stop_saturation,
    omega_from_turning_points,
    simulate_xv,
    turning_points,
)

from .test_selfcal_fit import MASS, NOISE_H, PRIOR, STROKE, K, Priors, contacts, make_flight


def fine_reference(theta, stroke, t1, dl_coef, g, i_of_t, dt=1e-6):
    """Semi-implicit Euler at 1 us: walls as instant reversals, friction by the velocity's sign,
    the mover stuck when a step reverses it and the net force is within f_c (the model's rule)."""
    omega, zeta, x0, fc, e = theta[:5]
    w2, c2 = omega * omega, 2 * zeta * omega
    x = v = 0.0
    n = int(t1 / dt)
    xs = np.empty(n)
    stuck = False
    for j in range(n):
        i = i_of_t(j * dt)
        m = g * abs(np.polyval(dl_coef, x)) * i * i if dl_coef is not None else 0.0
        net = x0 - x - m
        if stuck:
            if abs(net) <= fc:
                xs[j] = x
                continue
            stuck = False
        sgn = math.copysign(1.0, v) if v != 0 else math.copysign(1.0, net)
        vn = v + dt * (w2 * (net - fc * sgn) - c2 * v)
        if vn * v < 0 and abs(net) <= fc:
            vn, stuck = 0.0, True
        v = vn
        x += v * dt
        if x > stroke:
            x, v = stroke - (x - stroke) * e, -e * v
        elif x < 0.0:
            x, v = -x * e, -e * v
        xs[j] = x
    return np.arange(n) * dt, xs


def test_exact_step_integrator_matches_a_fine_reference():
    # DS-05A-like: 100 rad/s, light damping, Coulomb friction, restitution 0.35, and a magnetic
    # term from a falling current (a steep L'(x) near the closed stop, as a real coil).
    theta = (102.0, 0.05, 3.1e-3, 30e-6, 0.35, 0.0, 0.0, 1.0)
    dl = np.array([-400.0, 4.0, -3.0])  # L'(x) = -400 x**2 + 4 x - 3 (H/m), |L'| ~ 3 H/m
    g = 4.3 / (2 * 50.0)
    ct = np.linspace(0.0, 0.4, 4001)
    ca = 0.03 + 0.17 * np.exp(-ct / 2e-3)
    t_m, x_m, _, hits = simulate_xv(0.0, 0.3, theta, STROKE, ct, ca, g, dl)
    t_f, x_f = fine_reference(theta, STROKE, 0.3, dl, g, lambda t: float(np.interp(t, ct, ca)))
    err = np.abs(np.interp(t_m, t_f, x_f) - x_m)
    print(f"\nexact-step integrator vs 1 us reference: worst {err.max() * 1e6:.2f} um, {len(hits)} impacts")
    assert len(hits) >= 1  # the open stop
    assert all(w == STROKE for _, w in hits)
    assert err.max() < 2e-6


def test_turning_points_give_omega():
    fl = make_flight(0.03, seed=5)
    inst, kinds = turning_points(fl.t_s, fl.inductance_h, NOISE_H)
    assert inst.size >= 6 and set(kinds.tolist()) == {-1, 1}
    assert np.all(np.diff(kinds) != 0)  # they alternate: the scatter made no extra ones
    w = omega_from_turning_points(fl.t_s, fl.inductance_h, NOISE_H)
    assert w is not None
    # 1.2 % low here: the pull's negative stiffness at 30 mA; the fit's start scan is +-2 % about it.
    assert w == pytest.approx(math.sqrt(K / MASS), rel=0.02)
    # A plateau (no motion) has none.
    flat = np.full(300, 19e-3) + np.random.default_rng(1).normal(0, NOISE_H, 300)
    assert omega_from_turning_points(np.arange(300) * 1e-3, flat, NOISE_H) is None


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_multistart_recovers_the_flight_from_far_off_priors():
    # Far from every start value: INFO's k/m 70 % high (omega 30 % off the prior, outside the
    # prior scan; the turning points give it), x0 0.5 mm low and a stiff rebound (e = 0.85, above
    # the former start's 0.3). Before the starts were checked in turn, the best short fit from the
    # grid (e = 0.25, cost 1.6e7) led the full fit to a stalled mover and a wrong refusal.
    prior = Priors(
        spring_k_n_per_m=PRIOR.spring_k_n_per_m,
        mass_kg=PRIOR.mass_kg / 1.7,
        x0_m=PRIOR.x0_m - 0.5e-3,
        alpha=PRIOR.alpha,
        stroke_min_m=0.0,
        stroke_max_m=STROKE,
    )
    fl = make_flight(0.03, e=0.85, seed=21)
    l00, kappa = fit_stop_saturation(contacts())
    best = fit_flight(fl, prior, l00, kappa, noise_h=NOISE_H)
    assert best.omega_rad_s == pytest.approx(math.sqrt(K / MASS), rel=0.01)
    assert best.restitution == pytest.approx(0.85, abs=0.05)
    assert best.x0_m == pytest.approx(3.1e-3, abs=40e-6)
    assert best.residual_rms_h < 2 * NOISE_H


def test_a_flight_that_fits_no_start_is_refused():
    # Pure noise about a constant: no start makes a flight of it; refused with a reason, not fitted.
    rng = np.random.default_rng(4)
    t = np.arange(700) * 1e-3
    lh = 15e-3 + rng.normal(0, 2e-3, t.size)
    lh[:20] = 19.9e-3
    fl = Flight(t, lh, np.full(t.size, 0.03), 0.03, 1e-3)
    l00, kappa = fit_stop_saturation(contacts())
    with pytest.raises(SelfCalError) as ei:
        fit_flight(fl, PRIOR, l00, kappa, noise_h=NOISE_H)
    assert ei.value.reason == "friction"
