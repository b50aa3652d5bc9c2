"""The compiled Kalman batch path equals the Python reference step by step."""

import math
import time

import numpy as np
import pytest

from solenoid_service.estimate import _jit
from solenoid_service.estimate.fit import fit_surface
from solenoid_service.estimate.models import Calibration, QuadraticCalibration, SurfaceCalibration
from solenoid_service.estimate.observer import KalmanEstimator, update_batch
from solenoid_service.runtime import kernels

A, B, C = 33.5, -1.56, 0.0178  # paper Table 1 in SI


# the fixture may wait for a background numba compile (about 60 s idle, minutes on a busy box)
pytestmark = pytest.mark.timeout(900)


@pytest.fixture(autouse=True)
def compiled_path_in_use():
    """An in-process Service started earlier in this pytest process defers the kernels until its
    background compile is done; until then every call site takes the Python path, and these tests
    would compare Python with Python. A Service whose boards all ran the compiled C chain deferred
    them "until needed" and compiles nothing: these tests need them, so start that compile here
    (idempotent: an earlier background compile is shared). Then wait for the kernels (a
    condition, generously bounded)."""
    if not _jit.compiled_ready():
        kernels.start_background()
    deadline = time.monotonic() + 600.0
    while not _jit.compiled_ready():
        assert time.monotonic() < deadline, f"compiled kernels never became ready: {kernels.kernel_state()}"
        time.sleep(0.1)


def _quadratic():
    lo = (-B - math.sqrt(B * B - 4 * A * (C - 0.005))) / (2 * A)
    hi = (-B - math.sqrt(B * B - 4 * A * C)) / (2 * A)
    return QuadraticCalibration(A, B, C, lo, hi)


def _surface():
    """The paper's curve with an inductance that falls 5 % at 0.2 A, fitted as a surface."""
    q = _quadratic()
    xg, ig = np.meshgrid(np.linspace(0.0002, 0.0048, 40), np.linspace(0.0, 0.2, 6))
    lh = q.inductance_h_at(xg) * (1.0 - 0.05 * (ig / 0.2) ** 2)
    return fit_surface(lh.ravel(), ig.ravel(), xg.ravel()).model


def cal(model="quadratic", damping_n_s_per_m=0.0):
    pos = _quadratic() if model == "quadratic" else _surface()
    return Calibration(
        pos,
        alpha=4.55,
        spring_k_n_per_m=50.0,
        mass_kg=0.0048,
        x0_m=0.003,
        r_nominal_ohm=20.0,
        r_reference_c=20.0,
        stroke_min_m=0.0,
        stroke_max_m=0.005,
        cal_frequency_hz=1000.0,
        damping_n_s_per_m=damping_n_s_per_m,
    )


def scenario(n=600, seed=3):
    rng = np.random.default_rng(seed)
    t = 0.001 * np.arange(1, n + 1) + 0.0004875
    x = 0.0025 + 0.0004 * np.sin(2 * np.pi * 5 * t) + rng.normal(0, 10e-6, n)
    i = 0.08 + 0.02 * np.sin(2 * np.pi * 3 * t)
    valid = rng.random(n) > 0.05
    valid[:3] = False  # no valid measurement yet: NaN output, filter not initialised
    x[50] = np.nan
    t[300:] += 0.05  # a 50 ms gap: beyond the closed form's step, the Python fallback runs
    return t, x, i, valid, t + 0.0005


@pytest.mark.parametrize("model", ["quadratic", "surface"])
@pytest.mark.parametrize("stiff", [True, False])
@pytest.mark.parametrize("damping", [0.0, 0.05])  # none (INFO), the DS-05A's c (a self-calibration)
def test_compiled_batch_equals_python_steps(stiff, model, damping):
    t, x, i, valid, trep = scenario()
    if model == "surface":
        i = i * 2.5  # up to 0.25 A: beyond the surface's 0.2 A box, where the force law is held
    ref = KalmanEstimator(cal(model, damping), magnetic_stiffness=stiff)
    py = [ref.update(t[j], x[j], i[j], bool(valid[j]), trep[j]) for j in range(len(t))]
    kf = KalmanEstimator(cal(model, damping), magnetic_stiffness=stiff)
    assert kf.compiled_ok
    # in uneven chunks, as the pipeline would feed it
    parts = []
    edges = [0, 1, 7, 50, 51, 299, 300, 301, 450, len(t)]
    for a, b in zip(edges, edges[1:]):
        parts.append(update_batch(kf, t[a:b], x[a:b], i[a:b], valid[a:b], trep[a:b]))
    for f in ("position_m", "velocity_m_s", "force_ext_n", "force_mag_n", "force_spring_n"):
        got = np.concatenate([getattr(p, f) for p in parts])
        want = np.array([getattr(e, f) for e in py])
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-15, equal_nan=True, err_msg=f)
    used = np.concatenate([p.measurement_used for p in parts])
    assert list(used) == [e.measurement_used for e in py]
    assert np.allclose(kf.state, ref.state, rtol=1e-9) and kf._t == ref._t


@pytest.mark.parametrize("model", ["quadratic", "surface"])
def test_compiled_batch_restarts_where_python_does(model):
    """An unstable linearisation near the closed end, a 150 ms gap, a prediction past the stroke:
    the kernel restarts the filter on the next measurement exactly as the reference does."""
    n = 200
    rng = np.random.default_rng(5)
    t = 0.001 * np.arange(1, n + 1) + 0.0004875
    t[100:] += 0.15
    x = 0.0003 + rng.normal(0, 10e-6, n)
    i = np.full(n, 0.15)
    valid = np.ones(n, dtype=bool)
    valid[100:103] = False  # predict-only steps first: the restart waits for a measurement
    trep = t + 0.0005
    ref = KalmanEstimator(cal(model))
    py = []
    restarted = []
    for j in range(n):
        py.append(ref.update(t[j], x[j], i[j], bool(valid[j]), trep[j]))
        restarted.append(ref.state[1] == 0.0 and ref.covariance[1, 1] == ref._p0_v)
    assert restarted[103] and not any(restarted[1:103]) and not any(restarted[104:])
    kf = KalmanEstimator(cal(model))
    parts = [update_batch(kf, t[a:b], x[a:b], i[a:b], valid[a:b], trep[a:b]) for a, b in ((0, 90), (90, n))]
    for f in ("position_m", "velocity_m_s", "force_ext_n", "force_mag_n"):
        got = np.concatenate([getattr(p, f) for p in parts])
        want = np.array([getattr(e, f) for e in py])
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-15, equal_nan=True, err_msg=f)


def test_the_kernels_damped_series_is_the_observers():
    from solenoid_service.estimate import _kf_kernel as K
    from solenoid_service.estimate import observer

    assert K.DAMPED_SERIES_TERMS == observer.DAMPED_SERIES_TERMS
    for lam, beta, t in ((1.04e4, 5.2, 1e-3), (-2e4, 30.0, 5e-4), (0.0, 5.2, 1e-3)):
        np.testing.assert_allclose(
            K._damped_osc(lam, beta, t), observer._damped_oscillator_functions(lam, beta, t), rtol=1e-14
        )


def test_compiled_path_rejects_time_going_back():
    kf = KalmanEstimator(cal())
    t, x, i, valid, trep = (a[:20] for a in scenario())
    update_batch(kf, t, x, i, valid, trep)
    with pytest.raises(ValueError):
        update_batch(kf, t[:2], x[:2], i[:2], valid[:2], trep[:2])


def test_surface_force_law_closed_form_matches_finite_differences():
    c = cal("surface")
    assert isinstance(c.position, SurfaceCalibration)
    for x, i in ((0.001, 0.05), (0.0025, 0.15), (0.004, 0.19)):
        f, g = c.force_mag_and_stiffness(x, i)
        assert f == pytest.approx(float(c.force_mag_n(x, i)), rel=1e-12)
        assert g == pytest.approx(float(c.magnetic_stiffness_n_per_m(x, i)), rel=1e-5)
        # dL/dx from the surface's own L(x, I) equals the quadratic's times the saturation factor
        want = float(_quadratic().dl_dx_h_per_m(x)) * (1.0 - 0.05 * (i / 0.2) ** 2)
        assert float(c.position.dl_dx_h_per_m(x, i)) == pytest.approx(want, rel=5e-3)  # degree-6 fit of a sqrt
