"""Force and motion estimators over the per-cycle position measurements.

Input, once per carrier cycle: the position measured from inductance (:mod:`.models`
applied to :mod:`.estimation`), the instant it describes (the demodulation window's
centre), the DC current, and whether the measurement is usable. Output: position,
velocity, external force and magnetic force (:class:`Estimate`). The force law comes
from :class:`~solenoid_service.estimate.models.Calibration` (the paper's Eqs. 2-4, with this
project's sign convention: ``F_ext`` positive toward ``x = 0``)::

    m ddx = k (x0 - x) - c dx - F_mag(x, I) - F_ext,      F_mag = (alpha/2) |dL/dx| I**2

with the viscous damping ``c`` the calibration's ``damping_n_s_per_m`` (0 unless a
self-calibration identified it: INFO carries none; then the damping force shows in ``F_ext``).

Two estimators share one interface (:meth:`update`, :meth:`reset`) and are chosen by
name with :func:`make_estimator`:

* ``"direct"`` (:class:`DirectEstimator`): the paper's Eq. 19,
  ``F_ext = F_spr - F_mag - m ddx``, term by term from each measurement.
* ``"kalman"`` (:class:`KalmanEstimator`): a Kalman filter on ``[x, dx/dt, F_ext]`` that
  uses the same equation as its model, and predicts its output forward from the
  window centre to the newest sample.

Delay against noise
-------------------
Both estimators trade the freshness of ``F_ext`` against its noise: the inertia term needs
``ddx`` of a noisy position. The least noise any estimator can have at a given delay follows
from the position noise and the dynamics alone.

*Model.* Linearised at an operating point (deviations; ``k' = k + dF_mag/dx``, the total
stiffness) the mover is ``m ddx = -k' x - F`` (F = F_ext), so ``X = G F`` with
``G(jw) = -1 / (k' - m w**2)``. Each estimate measures ``z_n = x(t_n) + e_n`` at the rate
``1/T`` (T = 1 ms, one per carrier cycle) with white Gaussian error of variance ``sigma**2``:
its two-sided spectral density is ``r = sigma**2 T``. (The demodulation windows overlap, so
consecutive errors correlate; what matters in the force band, far below ``1/(2T)``, is the
low-frequency density, ``r = N_w sigma_w**2 T`` for ``N_w``-cycle windows of per-estimate std
``sigma_w``: the one-cycle Cramer-Rao bound squared times ``T``.) An estimator is linear and
time-invariant in steady state, ``F_hat = H z`` plus known terms, with signal response
``S(jw) = H(jw) G(jw)`` (unit gain at DC, or it is biased) and noise at rest
``N**2 = r int |H|**2 dw / 2 pi``.

*Delay.* Define the random-walk delay ``Delta = int |1 - S(jw)|**2 / w**2 dw / 2 pi``. Two
facts make it the right measure: for a pure delay ``S = exp(-jwd)``,
``Delta = int 4 sin(w d/2)**2 / w**2 dw / 2 pi = d`` exactly; and for a random-walk force of
intensity ``q`` (``E[(F(t + h) - F(t))**2] = q h``, spectrum ``q / w**2``) the signal part of
the error is ``E[(F_hat - F)**2] = q Delta``. The bench's best-fit delay on an OU force
(sigma 30 mN, tau 0.2 s, nearly a random walk above 1 Hz) is the shift ``d`` minimising
``E[(F_hat(t) - F(t - d))**2]``; it is about 1.25 ``Delta`` on the Kalman filters below.

*Bound.* ``N**2`` and ``Delta`` are both convex quadratics in ``H``, so the least ``N`` with
``Delta <= Delta_0`` is found by minimising ``N**2 + q Delta`` for the multiplier ``q``. That sum
is the mean-square error for a random-walk force of intensity ``q`` seen through the model
with measurement density ``r``, whose minimiser over causal estimators is the Wiener filter of
that model: the steady-state Kalman filter on ``[x, v, F]`` with ``q_F = q`` (reported at the
instant it describes, i.e. predicted from the window centre to the newest sample). Hence the
curve ``(Delta(q_F), N(q_F))`` of :class:`KalmanEstimator` with the true ``sigma``, mass and
stiffness is exactly the lower bound ``N_min(Delta)``; any other estimator (a Kalman filter with
another model, the direct method at any cutoff, a smoother, which is a filter reporting an
older instant) lies on or above it. :func:`delay_noise_frontier` computes it from the discrete
steady-state Riccati solution, with the window average and the report latency included.

*Closed form.* Where the band is far above the resonance ``sqrt(k'/m)`` (16 Hz on the DS-05A)
the spring drops out and ``dddx = -w_F / m``: the Kalman filter of a triple integrator, whose
closed loop is the third-order Butterworth of corner ``w_c = (q_F / (m**2 r))**(1/6)``,
``S = w_c**3 / B_3(s)`` with ``B_3 = s**3 + 2 w_c s**2 + 2 w_c**2 s + w_c**3``. With
``int (u**4 + 4) / (1 + u**6) du = 10 pi / 3`` and ``int u**4 / (1 + u**6) du = 2 pi / 3`` this gives
``Delta = 5 / (3 w_c)`` and ``N**2 = m**2 r w_c**5 / 3``, so::

    N_min(Delta) = sqrt(3125 / 729) m sqrt(r) Delta**-2.5  ~  2.07 m sqrt(r) Delta**-2.5

(:func:`inertia_noise_bound`; the noise grows as the delay to the -5/2: the ``sigma / d**2`` of a
second derivative, averaged over ``d / T`` estimates). For the DS-05A (m = 4.8 g) at 10 um per
1 kHz estimate (``r = 1e-13 m**2 s``): 3.1 mN at 4 ms, 6.4 mN at 3 ms. The exact curve is
lower (the spring carries the slow part of the force at no cost in noise) and shifted by the
report latency: with the 2-cycle window the data end 0.975 ms before the report.

*Assumptions.* Linear dynamics (magnetic stiffness linearised, no end stops), white Gaussian
position noise of known level, a steady state, the model's mass, stiffness and damping exact, no
friction. An unseen board violates the last two: its points lie above the bound by what its
model error costs.

*Damping.* With viscous damping ``c`` the plant is ``m ddx = -k' x - c dx - F``; its bound is the
Kalman family of that model (:func:`delay_noise_frontier` with ``model_damping_n_s_per_m``). ``c``
moves the bound little (the inertia term sets it at 3-8 ms) but a filter that models none reads
``F + c v`` as the force: ``F_eff / F = (k' - m w**2) / (k' - m w**2 + j c w)``, a lag below the
resonance and a lead above it (-7.5 deg at 10 Hz, +11 deg at 20 Hz for the DS-05A: ``c`` = 0.05
N s/m, ``k'`` = 42.7 N/m at 0.1 A), and a force error that grows toward the resonance, where the
mover rings. INFO carries no damping; a self-calibration identifies it from the ring-down (the
calibration's ``damping_n_s_per_m``, ``2 zeta omega m``), and both estimators then model it. On the
bench's unseen board (``bench/bench_force_delay.py``, mechanics identified from one simulated free
flight of the same board, no truth used) the default filter's random-walk delay away from the end
stops falls from 5.9 to 4.7 ms at the same noise (3.1 mN), from 2.5x to 1.3x the bound (over the
whole run, end stops included, from 4.3x to 2.5x), and its 10 Hz phase from -32 to -20 deg.
What is left is Coulomb friction (2 mN on the simulated DS-05A, which the fit of a free flight
partly reads as extra viscous damping: zeta 0.071 with 0.9 mN of friction, against the plant's
0.051 and 2 mN): on a plant without it, and the filter told its true damping, the phases are the
exact model's to 1.5 deg (-1.7, -8.7, -17.5 deg at 1, 5, 10 Hz). The sign change of
``F_c sgn(v)`` is a force step at each reversal that no linear model holds; a smooth friction
term in the filter would turn the velocity noise at rest into force noise.

*What else was checked.* The stiffness: swapping INFO's ``alpha`` (4.55) for the plant's (4.30),
or the 0.3 % scale error of INFO's position curve, moves the 10 Hz phase by < 0.5 deg and the
delay by < 0.1 ms: not a limit. The measurement noise: only the ratio ``q_F / r`` sets the steady
state, so an adaptive or learned ``R`` moves a filter along its own family, not toward the
bound; what sets the bound is the low-frequency density of the position error, ``r = N_w
sigma_w**2 T`` (8.5-8.8 um white-equivalent on the bench's board), which the per-window std
(6.8 um) understates because consecutive windows overlap. The configured ``measurement_noise_m``
(10 um) stays, and the published figures are the filter's with it.

*The issue's goal.* A best-fit delay of 4 ms at 3 mN is below this bound at the bench board's
8.5 um: the exact-model family gives 3 mN at 5.4 ms (``Delta`` 4.25 ms) and needs 7.1 mN at 4 ms;
3 mN at 4 ms needs < 4 um per 1 kHz estimate (white-equivalent), e.g. a carrier about twice as
large. No estimator whose error is not concentrated at the resonance can meet it there.

*Figures.* :func:`kalman_delay_noise` and :func:`direct_delay_noise` give each setting's
noise, random-walk delay and best-fit delay from the same steady-state analysis; the pipeline
publishes them in the board's info (:func:`estimator_figures`). With 10 um and the spring
alone (``k' = 50 N/m``, no damping):

=====================  ===========  =============  =================
setting                F noise      Delta          best-fit delay
=====================  ===========  =============  =================
kalman sqrt(q_F) 0.03  1.0 mN       6.6 ms         8.3 ms
kalman 0.1             2.8 mN       4.6 ms         5.8 ms
kalman 0.3             7.0 mN       3.4 ms         4.2 ms
kalman 1               18.9 mN      2.5 ms         3.1 ms
=====================  ===========  =============  =================

At a given ``Delta`` the bound is proportional to ``sigma``. So 3 mN at ``Delta`` = 4 ms needs at
most 7 um per 1 kHz estimate (white-equivalent; the Cramer-Rao bound of one 3 V carrier cycle is
9 um, the bench's board shows 8.8 um, where the bound at 4 ms is 3.7 mN), and 3 mN at a
best-fit delay of 4 ms would need about 4 um from the Kalman family. The best-fit
delay is not bounded the same way: an estimator whose error sits near the resonance (the
direct method, whose unfiltered spring term and low-passed inertia term disagree there) can
reach a shorter best-fit delay at a given noise than the Kalman family, at the price of a far
larger mean-square error (``Delta`` of 10-30 ms against 4-7 ms).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..errors import ConfigError
from ._jit import compiled_ready
from .models import Calibration, QuadraticCalibration, SurfaceCalibration

__all__ = [
    "Estimate",
    "EstimateBatch",
    "update_batch",
    "Estimator",
    "DirectEstimator",
    "KalmanEstimator",
    "ESTIMATORS",
    "make_estimator",
    "discretize",
]


@dataclass(frozen=True, slots=True)
class Estimate:
    """One estimator output.

    Attributes
    ----------
    t_s : float
        Board time (s) the values describe (``KalmanEstimator``: the reporting instant
        after prediction; ``DirectEstimator``: the measurement instant).
    position_m, velocity_m_s : float
        Mover position (m) and velocity (m/s).
    force_ext_n, force_mag_n : float
        External and magnetic force (N), positive toward ``x = 0``.
    force_spring_n : float
        Spring force ``k (x0 - x)`` (N), positive away from ``x = 0`` (Eq. 3).
    measurement_used : bool
        False when this update had no usable measurement (KF: prediction only;
        direct: all values NaN).
    position_std_m, force_ext_std_n : float
        KF posterior standard deviations (m, N); NaN for the direct method.
    """

    t_s: float
    position_m: float
    velocity_m_s: float
    force_ext_n: float
    force_mag_n: float
    force_spring_n: float
    measurement_used: bool
    position_std_m: float = float("nan")
    force_ext_std_n: float = float("nan")


class Estimator(Protocol):
    """What the pipeline needs of an estimator."""

    name: str

    def update(
        self, t_s: float, x_meas_m: float, i_dc_a: float, valid: bool, t_report_s: float | None = None
    ) -> Estimate: ...

    def reset(self) -> None: ...


def _nan_estimate(t_s: float) -> Estimate:
    nan = float("nan")
    return Estimate(float(t_s), nan, nan, nan, nan, nan, False)


def _check_time(t_s: float, t_last: float | None) -> float:
    t = float(t_s)
    if not math.isfinite(t):
        raise ValueError(f"t_s must be finite, got {t_s!r}")
    if t_last is not None and t <= t_last:
        raise ValueError(f"t_s must increase: got {t!r} after {t_last!r}")
    return t


class DirectEstimator:
    """The paper's direct method (Eq. 19): ``F_ext = k (x0 - x) - F_mag(x, I) - m ddx``.

    Position is the measurement itself; ``F_spr`` and ``F_mag`` use it unfiltered (no
    added lag). Velocity and acceleration need derivatives of a signal with ~10 um of
    white noise per 1 ms cycle; differentiating raw data would give
    ``sigma sqrt(6) / dt**2 ~ 25 m/s**2`` of acceleration noise, i.e. 0.12 N of ``m ddx`` for
    a 4.8 g mover. So ``x`` is first low-passed by two cascaded first-order sections
    (time constant ``tau = 1 / (2 pi cutoff_hz)``, each discretised exactly for the actual
    step: ``y += (1 - exp(-dt/tau)) (u - y)``, so uneven steps and gaps are handled), then
    differentiated causally: ``v_n = (y_n - y_{n-1}) / dt``, ``a_n = (v_n - v_{n-1}) / dt``.
    Above the cutoff the two poles cancel the ``w**2`` of the double difference, so the
    acceleration noise is about ``sigma (2 pi f_c)**2 / sqrt(2)`` (0.25 m/s**2, 1.2 mN of
    ``m ddx``, at 30 Hz); the price is a group delay of ``2 tau`` (10.6 ms at 30 Hz) on the
    velocity and inertia terms only. The paper's experiment took ``m ddx = 0``
    (``include_inertia=False``). A calibration with viscous damping ``c`` (its
    ``damping_n_s_per_m``) also subtracts ``c dx/dt``, with the same filtered velocity.

    Parameters
    ----------
    calibration : Calibration
        Force law and mass.
    cutoff_hz : float, optional
        Low-pass corner for the derivatives (Hz).
    include_inertia : bool, optional
        Subtract ``m ddx`` (True) or assume it zero like the paper's experiment (False).
    """

    name = "direct"

    def __init__(self, calibration: Calibration, *, cutoff_hz: float = 30.0, include_inertia: bool = True):
        if not (math.isfinite(cutoff_hz) and cutoff_hz > 0):
            raise ConfigError(f"DirectEstimator: cutoff_hz must be > 0, got {cutoff_hz!r}")
        self.calibration = calibration
        self.cutoff_hz = float(cutoff_hz)
        self.include_inertia = bool(include_inertia)
        self._tau = 1.0 / (2.0 * math.pi * self.cutoff_hz)
        self.reset()

    def reset(self) -> None:
        """Forget the filter state and the last time."""
        self._t: float | None = None
        self._y1 = self._y2 = 0.0
        self._v = 0.0
        self._a = 0.0
        self._n = 0

    def update(
        self, t_s: float, x_meas_m: float, i_dc_a: float, valid: bool, t_report_s: float | None = None
    ) -> Estimate:
        """Process one measurement; ``t_report_s`` is ignored (the values describe ``t_s``).

        Parameters
        ----------
        t_s : float
            Instant the measurement describes (s), strictly increasing.
        x_meas_m : float
            Measured position (m).
        i_dc_a : float
            DC current (A).
        valid : bool
            False: the measurement is not used; the output is NaN with
            ``measurement_used=False`` (the direct method has nothing to predict with).
        """
        t = _check_time(t_s, self._t)
        x = float(x_meas_m)
        if not valid or not math.isfinite(x) or not math.isfinite(float(i_dc_a)):
            return _nan_estimate(t)
        cal = self.calibration
        if self._t is None:
            self._y1 = self._y2 = x
            self._v = self._a = 0.0
        else:
            dt = t - self._t
            beta = -math.expm1(-dt / self._tau)
            self._y1 += beta * (x - self._y1)
            y2_new = self._y2 + beta * (self._y1 - self._y2)
            v_new = (y2_new - self._y2) / dt
            self._a = (v_new - self._v) / dt if self._n >= 2 else 0.0
            self._v = v_new
            self._y2 = y2_new
        self._t = t
        self._n += 1
        f_mag, _ = cal.force_mag_and_stiffness(x, i_dc_a)
        f_spr = float(cal.force_spring_n(x))
        inertia = cal.mass_kg * self._a if self.include_inertia else 0.0
        # the calibration's viscous damping (0 unless identified) on the same filtered velocity
        damping = cal.damping_n_s_per_m * self._v
        return Estimate(t, x, self._v, f_spr - f_mag - inertia - damping, f_mag, f_spr, True)


def discretize(a: np.ndarray, b: np.ndarray, qc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact discretisation of ``ds/dt = A s + b + w`` (``E[w w'] = Qc delta``) over ``dt``.

    Van Loan's method on the state augmented with a constant 1 (for the affine ``b``):
    with ``A' = [[A, b], [0, 0]]`` and ``M = [[-A', Qc'], [0, A'^T]] dt``,
    ``expm(M) = [[., G], [0, F]]`` gives ``Phi' = F^T`` and ``Q' = Phi' G``.

    Returns
    -------
    phi : ndarray (n, n)
        State transition ``expm(A dt)``.
    gamma : ndarray (n,)
        Response to the constant input, ``integral_0^dt expm(A s) ds b``.
    q : ndarray (n, n)
        Process noise covariance ``integral_0^dt expm(A s) Qc expm(A s)^T ds``.
    """
    n = a.shape[0]
    aa = np.zeros((n + 1, n + 1))
    aa[:n, :n] = a
    aa[:n, n] = b
    qa = np.zeros((n + 1, n + 1))
    qa[:n, :n] = qc
    m = np.zeros((2 * n + 2, 2 * n + 2))
    m[: n + 1, : n + 1] = -aa
    m[: n + 1, n + 1 :] = qa
    m[n + 1 :, n + 1 :] = aa.T
    # scipy here, not at import: scipy.linalg costs ~0.3 s of CPU to import, and the compiled chain's
    # start (which builds its estimators' matrices in closed form) needs none of it
    from scipy.linalg import expm

    e = expm(m * dt)
    phi_aug = e[n + 1 :, n + 1 :].T
    q_aug = phi_aug @ e[: n + 1, n + 1 :]
    return phi_aug[:n, :n], phi_aug[:n, n], 0.5 * (q_aug[:n, :n] + q_aug[:n, :n].T)


# 6-point Gauss-Legendre rule on [0, 1]: exact for polynomials of degree <= 11.
_GL_X, _GL_W = np.polynomial.legendre.leggauss(6)
_GL_NODES = tuple(float(v) for v in 0.5 * (_GL_X + 1.0))
_GL_WEIGHTS = tuple(float(v) for v in 0.5 * _GL_W)


def _oscillator_functions(lam: float, t: float) -> tuple[float, float, float]:
    """``C, S1, S2`` solving ``x'' = -lam x + u``: ``x(t) = C x0 + S1 v0 + S2 u``, ``v(t) = -lam S1 x0 + C v0 + S1 u``.

    ``C = cos(w t)``, ``S1 = sin(w t)/w``, ``S2 = (1 - cos(w t))/w**2`` with ``w = sqrt(lam)``
    (hyperbolic for ``lam < 0``), by their power series in ``z = -lam t**2`` when small.
    """
    z = -lam * t * t
    if abs(z) < 1e-2:
        # C = sum z^n/(2n)!, S1 = t sum z^n/(2n+1)!, S2 = t^2 sum z^n/(2n+2)!  (error < 1e-17)
        c = 1.0 + z * (0.5 + z * (1 / 24 + z * (1 / 720 + z / 40320)))
        s1 = t * (1.0 + z * (1 / 6 + z * (1 / 120 + z * (1 / 5040 + z / 362880))))
        s2 = t * t * (0.5 + z * (1 / 24 + z * (1 / 720 + z * (1 / 40320 + z / 3628800))))
        return c, s1, s2
    if lam > 0:
        w = math.sqrt(lam)
        c = math.cos(w * t)
        return c, math.sin(w * t) / w, (1.0 - c) / lam
    w = math.sqrt(-lam)
    c = math.cosh(w * t)
    return c, math.sinh(w * t) / w, (1.0 - c) / lam


#: Terms of the power series in :func:`_damped_oscillator_functions`: within its reach (both
#: ``sqrt(|lam|) t`` and ``2 beta t`` at most 1) the n-th term is below ``2**n / n!`` of the first,
#: so 24 terms leave < 1e-16.
DAMPED_SERIES_TERMS = 24
#: KalmanEstimator's restart bound (a std, m) for a calibration without a stroke span
DEFAULT_RESTART_STD_M = 0.01


def _damped_reach(lam: float, beta: float, t: float) -> float:
    """How far ``t`` is into the damped power series' reach (<= 1: inside)."""
    return max(math.sqrt(abs(lam)), 2.0 * abs(beta)) * t


def _damped_oscillator_functions(lam: float, beta: float, t: float) -> tuple[float, float, float]:
    """``P00, P01, S2`` solving ``x'' + 2 beta x' + lam x = u`` for ``_damped_reach(lam, beta, t) <= 1``.

    ``x(t) = P00 x0 + P01 v0 + S2 u`` and ``v(t) = -lam P01 x0 + (P00 - 2 beta P01) v0 + P01 u``
    (``d/dt P00 = -lam P01``; ``P00 - 2 beta P01`` and ``d/dt P01`` obey the same equation with the
    same start; ``S2 = int_0^t P01``). With ``beta = 0`` these are :func:`_oscillator_functions`.
    By the power series ``y = sum c_n``, ``c_n = a_n t**n``, whose coefficients follow from the
    equation: ``c_{n+2} = -(2 beta t (n+1) c_{n+1} + lam t**2 c_n) / ((n+2)(n+1))``, started at
    ``(1, 0)`` for ``P00``, ``(0, t)`` for ``P01`` and ``(0, 0, t**2/2)`` for ``S2`` (the forcing
    enters at ``n = 0`` only). One formula for any sign of ``lam`` (a magnetic stiffness above the
    spring's) and for ``lam`` near 0, where ``(1 - P00) / lam`` would cancel.
    """
    bt = 2.0 * beta * t
    lt = lam * t * t
    p0, p1 = 1.0, 0.0  # P00: c_n, c_{n+1}
    q0, q1 = 0.0, t  # P01
    r0, r1 = 0.0, 0.5 * t * t  # S2 from n = 1: c_1 = 0, c_2 = t^2 / 2
    sp, sq, sr = 1.0, t, r1
    for n in range(DAMPED_SERIES_TERMS):
        d = 1.0 / ((n + 2) * (n + 1))
        p0, p1 = p1, -(bt * (n + 1) * p1 + lt * p0) * d
        q0, q1 = q1, -(bt * (n + 1) * q1 + lt * q0) * d
        dr = 1.0 / ((n + 3) * (n + 2))
        r0, r1 = r1, -(bt * (n + 2) * r1 + lt * r0) * dr
        sp += p1
        sq += q1
        sr += r1
    return sp, sq, sr


def _spring_mass_discretize(
    lam: float,
    inv_m: float,
    c_in: float,
    q_a: float,
    q_f: float,
    dt: float,
    with_noise: bool = True,
    beta: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``discretize`` specialised to ``A = [[0, 1, 0], [-lam, -2 beta, -1/m], [0, 0, 0]]``, ``b = [0, c, 0]``.

    Closed form for ``Phi`` and ``gamma`` (see :func:`_oscillator_functions`; with damping,
    ``beta = c / (2 m) > 0``, :func:`_damped_oscillator_functions`); ``Q`` by
    6-point Gauss-Legendre quadrature of ``Phi(s) Qc Phi(s)^T`` (columns of ``Phi(s)``:
    for ``v``, ``[P01, P11, 0]``; for ``F``, ``[-S2/m, -P01/m, 1]``), exact to rounding while
    ``sqrt(|lam|) dt <= 1`` (and ``2 beta dt <= 1``). About 10x faster than the general Van Loan expm.
    ``with_noise=False`` skips ``Q`` (returns None).
    """
    if beta == 0.0:
        c, s1, s2 = _oscillator_functions(lam, dt)
        c11 = c
    else:
        c, s1, s2 = _damped_oscillator_functions(lam, beta, dt)
        c11 = c - 2.0 * beta * s1
    phi = np.array([[c, s1, -s2 * inv_m], [-lam * s1, c11, -s1 * inv_m], [0.0, 0.0, 1.0]])
    gamma = np.array([s2 * c_in, s1 * c_in, 0.0])
    if not with_noise:
        return phi, gamma, None
    q00 = q01 = q02 = q11 = q12 = q22 = 0.0
    for node, weight in zip(_GL_NODES, _GL_WEIGHTS):
        if beta == 0.0:
            cc, a1, a2 = _oscillator_functions(lam, node * dt)
        else:
            c0, a1, a2 = _damped_oscillator_functions(lam, beta, node * dt)
            cc = c0 - 2.0 * beta * a1  # P11, the v column's v
        fw = weight * dt
        fx, fv = -a2 * inv_m, -a1 * inv_m  # F column
        q00 += fw * (q_a * a1 * a1 + q_f * fx * fx)
        q01 += fw * (q_a * a1 * cc + q_f * fx * fv)
        q02 += fw * q_f * fx
        q11 += fw * (q_a * cc * cc + q_f * fv * fv)
        q12 += fw * q_f * fv
        q22 += fw * q_f
    q = np.array([[q00, q01, q02], [q01, q11, q12], [q02, q12, q22]])
    return phi, gamma, q


def _compose(
    phi: np.ndarray, gamma: np.ndarray, q: np.ndarray | None, n: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(Phi, gamma, Q)`` of ``n`` consecutive steps of one ``s' = Phi s + gamma + w``, ``E[w w'] = Q``."""
    assert q is not None
    phi_n, gamma_n, q_n = np.eye(3), np.zeros(3), np.zeros((3, 3))
    for _ in range(n):
        gamma_n = phi @ gamma_n + gamma
        q_n = phi @ q_n @ phi.T + q
        phi_n = phi @ phi_n
    return phi_n, gamma_n, q_n


class KalmanEstimator:
    """Kalman filter on ``s = [x, v, F_ext]`` driven by the measured current.

    Model (continuous time; ``F_ext`` a random walk; ``c`` the calibration's damping)::

        dx/dt = v
        dv/dt = (k (x0 - x) - c v - F_mag(x, I) - F_ext) / m + w_a      E[w_a**2] = q_a
        dF_ext/dt = w_F                                             E[w_F**2] = q_F
        z = x + n,   E[n**2] = position_noise_m**2

    ``F_mag`` is linearised at the current estimate once per step (an extended KF):
    ``F_mag(x) ~ F_mag(x^) + g (x - x^)`` with the magnetic stiffness
    ``g = dF_mag/dx`` (negative: the pull grows as the gap closes; near the closed end it
    can exceed ``k``, so leaving it out would mis-state the dynamics' stability). The
    model is discretised exactly for each step's ``dt`` (:func:`discretize`), so gaps and
    uneven steps are handled.

    Timing. A measurement describes its window centre ``t_s``, half a window older than
    the newest sample. The filter updates at ``t_s`` and then *predicts a copy* forward
    to the reporting instant (``t_report_s``, default ``t_s + lookahead_s``), using the
    current that is flowing; the report is that prediction, and the caller sets the
    PREDICTED flag. The filter's own state stays at ``t_s``. An invalid measurement
    advances the filter by prediction only. A prediction whose position variance exceeds the
    stroke's square (only an unstable linearisation, predicted long, gets there) is dropped: the
    next valid measurement restarts the filter as its first one did.

    Tuning. ``position_noise_m`` is the per-cycle position noise (about 10 um for this
    hardware: L noise ~1e-3 relative per window times ``|dx/dL|``). ``q_F`` sets how fast
    the force estimate follows changes: with the measurement noise ``r = sigma**2 dt`` as a
    density, the force is seen through the spring (static gain ``1/k``), giving a
    bandwidth of order ``sqrt(q_F / (k**2 r))`` rad/s, and through the mass (``x'' = -F/m``),
    of order ``(q_F / (m**2 r))**(1/6)``; the second dominates for a 4.8 g mover, so the
    force estimate is essentially ``F_spr - F_mag - m ddx`` with ``ddx`` filtered at that
    bandwidth. The trade-off, measured with 10 um white position noise at 1 kHz on the
    paper's actuator (k = 50 N/m, m = 4.8 g, I = 0.15 A), prescribed 0.5 mm sinusoids and a
    39.2 mN step:

    ==============  ===============  ==================  ====================  ==================
    sqrt(q_F)       F noise (RMS)    F lag at 5 Hz       F lag at 10 Hz        39 mN step to 90 %
    ==============  ===============  ==================  ====================  ==================
    0.03 N/sqrt(s)  1.0 mN           13 deg (7 ms)       27 deg                12 ms
    0.1             2.8 mN           9 deg (5 ms)        18 deg                8 ms
    0.3             7.0 mN           6 deg (3.5 ms)      13 deg                6 ms
    ==============  ===============  ==================  ====================  ==================

    The force amplitude is right (gain 1.00) at all these frequencies; the error is a
    delay. The reported position keeps only a small lag: at 5 Hz, with the 0.975 ms
    delay of the default two-cycle window, 0.56 deg remains (the lagging force estimate
    feeds the model) against 1.76 deg for the raw measurement; its error is about the
    measurement noise (no smoothing, but no delay). Raise ``q_F`` to follow faster forces,
    lower it for a quieter static force. ``q_a`` (default 0) absorbs model error in the acceleration
    (e.g. a wrong mass).

    The default ``sqrt(q_F) = 0.15`` is the fastest setting whose force noise at rest stays near
    3 mN on the bench's unseen board (8.8 um white-equivalent position noise): 3.1 mN and a
    best-fit delay of 5.4 ms there, against 2.2 mN and 5.7 ms for the former 0.1, 5.2 mN and
    4.5 ms for 0.3 (``bench/results/force_delay.json``). Each setting is the optimal filter of
    its model, i.e. on the delay-noise bound (module docstring) when the model is right. With
    INFO's mechanics the unmodelled damping and friction add a delay near the mover's resonance
    (the 10 Hz phase, -32 deg) that no ``q_F`` removes; with the damping of a self-calibration
    (the calibration's ``damping_n_s_per_m``) the same setting gives 3.1 mN, 5.1 ms best-fit,
    -20 deg at 10 Hz, 1.3x the bound away from the end stops. It stays the default: the
    exact-model family reaches 3 mN at 5.4 ms best-fit on this board's position noise, so a
    faster setting buys delay only with noise (0.3: 5.2 mN, 4.5 ms, -17 deg at 10 Hz).

    Parameters
    ----------
    calibration : Calibration
        Force law, spring, mass.
    position_noise_m : float, optional
        Measurement noise standard deviation (m).
    force_rate_noise_n_per_sqrt_s : float, optional
        ``sqrt(q_F)`` (N/sqrt(s)).
    accel_noise_m_per_s2_per_sqrt_s : float, optional
        ``sqrt(q_a)`` (m/s**2/sqrt(s)).
    lookahead_s : float, optional
        Default prediction horizon from the measurement instant to the report (s), e.g.
        the demodulator's ``delay_s``; overridden per call by ``t_report_s``.
    magnetic_stiffness : bool, optional
        Include ``g = dF_mag/dx`` in the linearisation.
    initial_velocity_std_m_s, initial_force_std_n : float, optional
        Prior standard deviations at the first measurement (the prior mean is rest:
        ``v = 0``, ``F_ext = k (x0 - x) - F_mag``).
    """

    name = "kalman"

    def __init__(
        self,
        calibration: Calibration,
        *,
        position_noise_m: float = 10e-6,
        force_rate_noise_n_per_sqrt_s: float = 0.15,
        accel_noise_m_per_s2_per_sqrt_s: float = 0.0,
        lookahead_s: float = 0.0,
        magnetic_stiffness: bool = True,
        initial_velocity_std_m_s: float = 0.05,
        initial_force_std_n: float = 0.1,
    ):
        checks = {
            "position_noise_m": (position_noise_m, True),
            "lookahead_s": (lookahead_s, False),
            "force_rate_noise_n_per_sqrt_s": (force_rate_noise_n_per_sqrt_s, False),
            "accel_noise_m_per_s2_per_sqrt_s": (accel_noise_m_per_s2_per_sqrt_s, False),
            "initial_velocity_std_m_s": (initial_velocity_std_m_s, False),
            "initial_force_std_n": (initial_force_std_n, False),
        }
        for name, (val, strict) in checks.items():
            v = float(val)
            if not math.isfinite(v) or v < 0 or (strict and v == 0):
                raise ConfigError(f"KalmanEstimator: {name} must be {'> 0' if strict else '>= 0'}, got {val!r}")
        self.calibration = calibration
        self.r = float(position_noise_m) ** 2
        self._q_a = float(accel_noise_m_per_s2_per_sqrt_s) ** 2
        self._q_f = float(force_rate_noise_n_per_sqrt_s) ** 2
        self.qc = np.diag([0.0, self._q_a, self._q_f])
        self.lookahead_s = float(lookahead_s)
        self.magnetic_stiffness = bool(magnetic_stiffness)
        self._p0_v = float(initial_velocity_std_m_s) ** 2
        self._p0_f = float(initial_force_std_n) ** 2
        # A prior whose position variance exceeds the stroke's square knows nothing the measurement
        # does not (its weight is r / P00 < 1e-5 of the measurement's), and such a prior comes only
        # from a long prediction of an unstable linearisation (the magnetic stiffness beyond the
        # spring's near the closed end: lam < 0, P grows as cosh(sqrt(-lam) dt)**2, 1e11 over a
        # 150 ms gap). Its covariance is then singular to double precision (condition ~1e16), so
        # the update's gains for v and F_ext are rounding, and two exact implementations part by
        # 1e-6 relative within a few steps. The filter restarts from the measurement instead, as
        # at its first one (update).
        span_m = float(calibration.stroke_max_m) - float(calibration.stroke_min_m)
        self._restart_var = (span_m if math.isfinite(span_m) and span_m > 0 else DEFAULT_RESTART_STD_M) ** 2
        self.reset()

    def reset(self) -> None:
        """Forget the state; the next valid measurement re-initialises the filter."""
        self._t: float | None = None
        self.state: np.ndarray | None = None
        self.covariance: np.ndarray | None = None
        self._i_last = 0.0
        # the force _predict falls back on where the model gives none (it was set only after a return: unset)
        self._f_mag_last = 0.0

    # -- compiled batch path (quadratic and surface position models: their force laws have closed forms)
    @property
    def compiled_ok(self) -> bool:
        return isinstance(self.calibration.position, (QuadraticCalibration, SurfaceCalibration))

    def _kernel_params(self) -> np.ndarray:
        from . import _kf_kernel as K

        p = self.__dict__.get("_kparams")
        if p is None:
            cal = self.calibration
            pos = cal.position
            lo, hi = pos.position_range_m()
            p = np.zeros(K.N_PARAMS)
            p[K.P_M], p[K.P_K], p[K.P_X0], p[K.P_ALPHA] = cal.mass_kg, cal.spring_k_n_per_m, cal.x0_m, cal.alpha
            if isinstance(pos, SurfaceCalibration):
                p[K.P_MODEL] = K.MODEL_SURFACE
                p[K.P_XC], p[K.P_XS], p[K.P_IS], p[K.P_IMAX] = pos.x_center_m, pos.x_scale_m, pos.i_scale_a, pos.i_max_a
                # a writable copy: the model's array is read-only, which numba would compile for anew
                self._kcoef = np.array(pos.inductance_coef, dtype=np.float64)
            else:
                p[K.P_MODEL] = K.MODEL_QUADRATIC
                p[K.P_A], p[K.P_B], p[K.P_C] = pos.a_m_per_h2, pos.b_m_per_h, pos.c_m
                self._kcoef = np.zeros((2, 1))
            p[K.P_LO], p[K.P_HI] = lo, hi
            p[K.P_QA], p[K.P_QF], p[K.P_R] = self.qc[1, 1], self.qc[2, 2], self.r
            p[K.P_P0V], p[K.P_P0F] = self._p0_v, self._p0_f
            p[K.P_MAGSTIFF] = 1.0 if self.magnetic_stiffness else 0.0
            p[K.P_BETA] = cal.damping_rate_per_s
            p[K.P_RESTART] = self._restart_var
            self._kparams = p
        return p

    def _update_batch_compiled(self, t, x, i, valid, t_rep) -> EstimateBatch:
        from . import _kf_kernel as K

        n = t.shape[0]
        if n and self._t is not None and not t[0] > self._t:
            raise ValueError(f"t_s must increase: got {t[0]!r} after {self._t!r}")
        if n > 1 and not np.all(np.diff(t) > 0):
            raise ValueError("t_s must increase")
        if not np.all(t_rep >= t):
            raise ValueError("t_report_s must be >= t_s")
        out = np.empty((n, 8))
        state = np.zeros(3) if self.state is None else self.state.copy()
        cov = np.zeros((3, 3)) if self.covariance is None else self.covariance.copy()
        meta = np.array([self._t if self._t is not None else 0.0, self._i_last, 0.0 if self.state is None else 1.0])
        j = 0
        while j < n:
            done = K.kf_batch(
                self._kernel_params(),
                self._kcoef,
                state,
                cov,
                meta,
                t[j:],
                x[j:],
                i[j:],
                valid[j:],
                t_rep[j:],
                out[j:],
                K.GL_NODES,
                K.GL_WEIGHTS,
            )
            self._t = float(meta[K.M_T]) if meta[K.M_INIT] else None
            self._i_last = float(meta[K.M_I])
            self.state = state.copy() if meta[K.M_INIT] else None
            self.covariance = cov.copy() if meta[K.M_INIT] else None
            j += done
            if j < n:  # a step beyond the closed form (long gap): the Python method, then resume
                e = self.update(float(t[j]), float(x[j]), float(i[j]), bool(valid[j]), float(t_rep[j]))
                out[j] = (
                    e.position_m,
                    e.velocity_m_s,
                    e.force_ext_n,
                    e.force_mag_n,
                    e.force_spring_n,
                    float(e.measurement_used),
                    e.position_std_m,
                    e.force_ext_std_n,
                )
                if self.state is not None:
                    state[:] = self.state
                    cov[:, :] = self.covariance
                    meta[:] = (self._t, self._i_last, 1.0)
                else:
                    meta[K.M_INIT] = 0.0
                j += 1
        return EstimateBatch(t_rep.copy(), out[:, 0], out[:, 1], out[:, 2], out[:, 3], out[:, 4], out[:, 5] > 0.5)

    def _predict(
        self, s: np.ndarray, p: np.ndarray, dt: float, i_dc_a: float, process_noise: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        if dt <= 0:
            return s, p
        cal = self.calibration
        m, k = cal.mass_kg, cal.spring_k_n_per_m
        x_hat = float(s[0])
        f_mag, g = cal.force_mag_and_stiffness(x_hat, i_dc_a)
        if not math.isfinite(f_mag):
            # Outside what the calibration describes (e.g. a current beyond a table's grid):
            # keep the last usable force rather than poisoning the state with NaN.
            f_mag, g = self._f_mag_last, 0.0
        else:
            self._f_mag_last = f_mag
        if not (self.magnetic_stiffness and math.isfinite(g)):
            g = 0.0
        lam = (k + g) / m
        beta = cal.damping_rate_per_s
        c_in = (k * cal.x0_m - f_mag + g * x_hat) / m
        reach = _damped_reach(lam, beta, dt)
        if reach <= 1.0:
            phi, gamma, q = _spring_mass_discretize(lam, 1.0 / m, c_in, self._q_a, self._q_f, dt, process_noise, beta)
        elif beta == 0.0:  # long step (after a gap): the general method
            a = np.array([[0.0, 1.0, 0.0], [-lam, 0.0, -1.0 / m], [0.0, 0.0, 0.0]])
            phi, gamma, q = discretize(a, np.array([0.0, c_in, 0.0]), self.qc, dt)
        else:
            # Damped: Van Loan's block matrix holds expm(-A dt), which grows as exp(|eigenvalue| dt)
            # (exp(121) for a strongly damped mover over 0.2 s), and its Q cancels to nothing.
            # The step is instead n equal sub-steps of the same linear model, each exact.
            phi, gamma, q = _compose(
                *_spring_mass_discretize(lam, 1.0 / m, c_in, self._q_a, self._q_f, dt / math.ceil(reach), True, beta),
                math.ceil(reach),
            )
            q = q if process_noise else None
        p_new = phi @ p @ phi.T
        return phi @ s + gamma, (p_new + q) if q is not None else p_new

    def _report(self, t_report: float, i_dc_a: float, used: bool) -> Estimate:
        # Over the ~1 ms look-ahead the process noise adds ~q_F dt^5 / (20 m^2), (0.15 um)^2 at
        # the default q_F, to a position variance of ~(10 um)^2; it is left out of the reported std.
        s, p = self._predict(self.state, self.covariance, t_report - self._t, i_dc_a, process_noise=False)
        cal = self.calibration
        x = float(s[0])
        f_mag, _ = cal.force_mag_and_stiffness(x, i_dc_a)
        if not math.isfinite(f_mag):
            f_mag = self._f_mag_last
        return Estimate(
            t_report,
            x,
            float(s[1]),
            float(s[2]),
            f_mag,
            float(cal.force_spring_n(x)),
            used,
            math.sqrt(max(p[0, 0], 0.0)),
            math.sqrt(max(p[2, 2], 0.0)),
        )

    def _start(self, t: float, t_rep: float, x: float, i: float) -> Estimate:
        """(Re)initialise on the measurement ``x``: at rest, ``F_ext`` the rest model's balance."""
        f0 = float(self.calibration.force_spring_n(x)) - self.calibration.force_mag_and_stiffness(x, i)[0]
        self.state = np.array([x, 0.0, f0])
        self.covariance = np.diag([self.r, self._p0_v, self._p0_f])
        self._t, self._i_last = t, i
        return self._report(t_rep, i, True)

    def update(
        self, t_s: float, x_meas_m: float, i_dc_a: float, valid: bool, t_report_s: float | None = None
    ) -> Estimate:
        """Predict to ``t_s``, update with the measurement if ``valid``, report at ``t_report_s``.

        Parameters
        ----------
        t_s : float
            Instant the measurement describes (s), strictly increasing.
        x_meas_m : float
            Measured position (m) (ignored unless ``valid``).
        i_dc_a : float
            DC current (A) during the step.
        valid : bool
            Use the measurement (True) or predict only (False).
        t_report_s : float, optional
            Instant to report (s), ``>= t_s``; default ``t_s + lookahead_s``.

        Returns
        -------
        Estimate
            At ``t_report_s``; all NaN with ``measurement_used=False`` until the first
            valid measurement.
        """
        t = _check_time(t_s, self._t)
        t_rep = t + self.lookahead_s if t_report_s is None else float(t_report_s)
        if not t_rep >= t:
            raise ValueError(f"t_report_s must be >= t_s, got {t_report_s!r} < {t!r}")
        x = float(x_meas_m)
        i = float(i_dc_a)
        use = bool(valid) and math.isfinite(x) and math.isfinite(i)
        if not math.isfinite(i):
            i = self._i_last  # no current reading: assume it unchanged
        if self.state is None:
            if not use:
                return _nan_estimate(t_rep)
            return self._start(t, t_rep, x, i)
        s, p = self._predict(self.state, self.covariance, t - self._t, i)
        if use and p[0, 0] > self._restart_var:  # an uninformative prior (__init__)
            return self._start(t, t_rep, x, i)
        if use:
            # Scalar measurement z = H s + n, H = [1, 0, 0]; Joseph form keeps P symmetric PSD.
            innov = x - s[0]
            s_var = p[0, 0] + self.r
            gain = p[:, 0] / s_var
            s = s + gain * innov
            ikh = np.eye(3)
            ikh[:, 0] -= gain
            p = ikh @ p @ ikh.T + self.r * np.outer(gain, gain)
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(p))):  # pragma: no cover - defensive
            self.reset()
            return _nan_estimate(t_rep)
        self.state, self.covariance, self._t, self._i_last = s, p, t, i
        return self._report(t_rep, i, use)


@dataclass(frozen=True)
class EstimateBatch:
    """Many :class:`Estimate` s as arrays (one element per update, in order)."""

    t_s: np.ndarray
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    force_ext_n: np.ndarray
    force_mag_n: np.ndarray
    force_spring_n: np.ndarray
    measurement_used: np.ndarray

    @staticmethod
    def from_estimates(est: list[Estimate]) -> EstimateBatch:
        cols = {
            f: np.array([getattr(e, f) for e in est], dtype=bool if f == "measurement_used" else float)
            for f in (
                "t_s",
                "position_m",
                "velocity_m_s",
                "force_ext_n",
                "force_mag_n",
                "force_spring_n",
                "measurement_used",
            )
        }
        return EstimateBatch(**cols)


def update_batch(estimator, t_s, x_meas_m, i_dc_a, valid, t_report_s=None) -> EstimateBatch:
    """``estimator.update`` for each element, as arrays; the Kalman filter's compiled path when it can.

    Same results as calling ``update`` in a loop (the compiled loop is tested against it), which is
    also the path taken while the service's kernels are still compiling.
    """
    t_s = np.asarray(t_s, dtype=np.float64)
    n = t_s.shape[0]
    t_rep = None if t_report_s is None else np.asarray(t_report_s, dtype=np.float64)
    # compiled_ready(): False only while the daemon's kernels compile in the background (._jit); the
    # estimator's state lives in Python either way, so a board switches paths between two batches.
    if isinstance(estimator, KalmanEstimator) and estimator.compiled_ok and compiled_ready():
        return estimator._update_batch_compiled(
            t_s,
            np.asarray(x_meas_m, dtype=np.float64),
            np.asarray(i_dc_a, dtype=np.float64),
            np.asarray(valid, dtype=np.bool_),
            t_s + estimator.lookahead_s if t_rep is None else t_rep,
        )
    est = [
        estimator.update(
            float(t_s[j]),
            float(x_meas_m[j]),
            float(i_dc_a[j]),
            bool(valid[j]),
            None if t_rep is None else float(t_rep[j]),
        )
        for j in range(n)
    ]
    return EstimateBatch.from_estimates(est)


ESTIMATORS: dict[str, type] = {"direct": DirectEstimator, "kalman": KalmanEstimator}


def make_estimator(name: str, calibration: Calibration, **options) -> DirectEstimator | KalmanEstimator:
    """Build the estimator called ``name`` (``"direct"`` or ``"kalman"``) with ``options``.

    Raises
    ------
    ConfigError
        Unknown name or option.
    """
    try:
        cls = ESTIMATORS[name]
    except KeyError:
        raise ConfigError(f"unknown estimator {name!r}; choose one of {', '.join(sorted(ESTIMATORS))}") from None
    try:
        return cls(calibration, **options)
    except TypeError as err:
        raise ConfigError(f"estimator {name!r}: {err}") from err


# ---------------------------------------------------------------------------------------------------
# Delay and noise of the estimators (the derivation is in the module docstring, "Delay against noise")

#: Time constant of the reference force for the published best-fit delay (s): the bench's OU force.
REFERENCE_FORCE_TAU_S = 0.2


@dataclass(frozen=True)
class DelayNoise:
    """Steady-state delay and noise figures of one estimator setting (arrays for a family).

    Attributes
    ----------
    force_noise_n : float or ndarray
        RMS of ``F_ext_hat`` at rest, from the position noise alone (N).
    delay_s : float or ndarray
        Random-walk delay ``Delta`` (s): ``E[(F_hat - F)^2]`` from the signal is ``q Delta`` for a
        random-walk force of intensity ``q``; exactly ``d`` for a pure delay ``d``.
    best_fit_delay_s : float or ndarray
        Shift ``d`` minimising ``E[(F_hat(t) - F(t - d))^2]`` for an OU force of time constant
        ``ou_tau_s`` (the bench's definition), relative to the record's ``t_ns`` (s).
    position_noise_m, position_delay_s : float or ndarray
        RMS of ``x_hat`` at rest (m) and its phase delay at 5 Hz (s).
    """

    force_noise_n: np.ndarray | float
    delay_s: np.ndarray | float
    best_fit_delay_s: np.ndarray | float
    position_noise_m: np.ndarray | float
    position_delay_s: np.ndarray | float


def _freq_grid(dt_s: float, n: int = 1024) -> np.ndarray:
    # up to the Nyquist frequency of the estimate rate; the noise is white there (aliasing folds it in)
    return np.linspace(math.pi / dt_s / n, math.pi / dt_s, n)


def _figures(
    w: np.ndarray,
    hz_f: np.ndarray,
    hz_x: np.ndarray,
    plant: np.ndarray,
    sigma_m: float,
    dt_s: float,
    offset_s: float,
    ou_tau_s: float,
) -> tuple[float, float, float, float, float]:
    """Figures from the discrete responses ``hz_f``, ``hz_x`` (measurement -> F_hat, x_hat) at ``w``.

    ``plant`` is the response from ``F_ext`` to the measured position (window average included);
    ``offset_s`` how much older the measurement is than the record's stamp.
    """
    dw = w[1] - w[0]
    lag = np.exp(-1j * w * offset_s)
    t_f = hz_f * plant * lag  # F -> F_hat
    noise_f = math.sqrt(sigma_m**2 * dt_s * np.sum(np.abs(hz_f) ** 2) * dw / math.pi)
    noise_x = math.sqrt(sigma_m**2 * dt_s * np.sum(np.abs(hz_x) ** 2) * dw / math.pi)
    # Delta = int |1 - T|^2 / w^2 dw / 2 pi over all w; beyond Nyquist the estimate passes nothing
    # (|1 - T| = 1), which adds 2 / (2 pi w_N) = dt / pi**2.
    delta = float(np.sum(np.abs(1.0 - t_f) ** 2 / w**2) * dw / math.pi + dt_s / math.pi**2)
    s_ou = 1.0 / (1.0 + (w * ou_tau_s) ** 2)
    # best-fit shift: the maximum of c(d) = sum S Re(T e^{jwd}), on a 0.5 ms grid, then Newton
    ds = np.arange(-0.01, 0.04, 5e-4)
    corr = np.real(np.exp(1j * np.outer(ds, w)) @ (t_f * s_ou))
    d_best = float(ds[int(np.argmax(corr))])
    for _ in range(4):
        e = t_f * s_ou * np.exp(1j * w * d_best)
        c1, c2 = float(np.real(1j * w @ e)), float(np.real(-(w * w) @ e))
        if not c2 < 0:
            break
        d_best -= c1 / c2
    w5 = 2 * math.pi * 5.0
    i5 = int(np.argmin(np.abs(w - w5)))
    t_x = hz_x * lag  # x -> x_hat (window average ~1 at 5 Hz)
    pos_delay = float(-np.angle(t_x[i5]) / w[i5])
    return noise_f, delta, d_best, noise_x, pos_delay


#: Damping ratio assumed for the figures' plant when the calibration gives no damping (the
#: estimators then model none; a lightly damped spring-mass, so that the direct method's error at
#: resonance stays finite). A calibration's ``damping_n_s_per_m`` replaces it, in plant and model.
PLANT_DAMPING_RATIO = 0.05


def damping_ratio_of(mass_kg: float, stiffness_n_per_m: float, damping_n_s_per_m: float) -> float:
    """``zeta = c / (2 sqrt(k m))`` (``|k|``: a negative total stiffness has no resonance to damp)."""
    return damping_n_s_per_m / (2.0 * math.sqrt(abs(stiffness_n_per_m) * mass_kg))


def _plant_response(
    w: np.ndarray, mass_kg: float, stiffness_n_per_m: float, window_s: float, damping_ratio: float = PLANT_DAMPING_RATIO
) -> np.ndarray:
    # m x'' + c x' = -k' x - F (deviations from the operating point), seen through a window average
    c = 2.0 * damping_ratio * math.sqrt(abs(stiffness_n_per_m) * mass_kg)
    return -np.sinc(w * window_s / (2 * math.pi)) / (stiffness_n_per_m - mass_kg * w**2 + 1j * c * w)


def _kalman_responses(
    mass_kg: float,
    stiffness_n_per_m: float,
    sigma_m: float,
    q_f: float,
    q_a: float,
    dt_s: float,
    lookahead_s: float,
    w: np.ndarray,
    damping_n_s_per_m: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Steady-state Kalman filter (discrete algebraic Riccati equation) -> responses to the measurement."""
    from scipy.linalg import expm, solve_discrete_are

    a = np.array(
        [
            [0.0, 1.0, 0.0],
            [-stiffness_n_per_m / mass_kg, -damping_n_s_per_m / mass_kg, -1.0 / mass_kg],
            [0.0, 0.0, 0.0],
        ]
    )
    phi, _, q = discretize(a, np.zeros(3), np.diag([0.0, q_a, q_f]), dt_s)
    h = np.array([[1.0, 0.0, 0.0]])
    p = solve_discrete_are(phi.T, h.T, q + 1e-30 * np.eye(3), np.array([[sigma_m**2]]))  # prior covariance
    gain = p[:, 0] / (p[0, 0] + sigma_m**2)
    f2 = (np.eye(3) - np.outer(gain, h[0])) @ phi  # posterior recursion s_k = f2 s_{k-1} + gain z_k
    phi_rep = expm(a * lookahead_s)  # report: predicted to the newest sample
    zinv = np.exp(-1j * w * dt_s)
    m = np.eye(3)[None, :, :] - f2[None, :, :] * zinv[:, None, None]
    resp = np.linalg.solve(m, np.broadcast_to(gain, (len(w), 3))[..., None])[..., 0]
    return resp @ phi_rep[2], resp @ phi_rep[0]


def kalman_delay_noise(
    mass_kg: float,
    stiffness_n_per_m: float,
    position_noise_m: float,
    force_rate_noise_n_per_sqrt_s: float,
    *,
    accel_noise_m_per_s2_per_sqrt_s: float = 0.0,
    dt_s: float = 1e-3,
    lookahead_s: float = 0.975e-3,
    window_s: float = 2e-3,
    ou_tau_s: float = REFERENCE_FORCE_TAU_S,
    filter_noise_m: float | None = None,
    damping_ratio: float = PLANT_DAMPING_RATIO,
    model_damping_n_s_per_m: float = 0.0,
    n_freq: int = 1024,
) -> DelayNoise:
    """Steady-state delay and noise of :class:`KalmanEstimator` on a linear plant.

    Parameters
    ----------
    mass_kg, stiffness_n_per_m : float
        Mover mass (kg) and total stiffness ``k + dF_mag/dx`` at the operating point (N/m).
    position_noise_m : float
        White position noise per estimate at the rate ``1 / dt_s`` (m), the true one.
    force_rate_noise_n_per_sqrt_s, accel_noise_m_per_s2_per_sqrt_s : float
        The filter's ``sqrt(q_F)``, ``sqrt(q_a)``.
    dt_s, lookahead_s, window_s : float
        Estimate period, report horizon past the window centre, demodulation window (s).
    filter_noise_m : float, optional
        Measurement noise the filter assumes (m); default ``position_noise_m``.
    damping_ratio : float, optional
        Of the plant the figures assume.
    model_damping_n_s_per_m : float, optional
        The viscous damping the filter models (its calibration's ``damping_n_s_per_m``).
    n_freq : int, optional
        Frequency points up to Nyquist for the integrals.
    """
    w = _freq_grid(dt_s, n_freq)
    sf = position_noise_m if filter_noise_m is None else filter_noise_m
    hz_f, hz_x = _kalman_responses(
        mass_kg,
        stiffness_n_per_m,
        sf,
        force_rate_noise_n_per_sqrt_s**2,
        accel_noise_m_per_s2_per_sqrt_s**2,
        dt_s,
        lookahead_s,
        w,
        model_damping_n_s_per_m,
    )
    return DelayNoise(
        *_figures(
            w,
            hz_f,
            hz_x,
            _plant_response(w, mass_kg, stiffness_n_per_m, window_s, damping_ratio),
            position_noise_m,
            dt_s,
            lookahead_s,
            ou_tau_s,
        )
    )


def direct_delay_noise(
    mass_kg: float,
    stiffness_n_per_m: float,
    position_noise_m: float,
    cutoff_hz: float,
    *,
    include_inertia: bool = True,
    dt_s: float = 1e-3,
    window_s: float = 2e-3,
    ou_tau_s: float = REFERENCE_FORCE_TAU_S,
    damping_ratio: float = PLANT_DAMPING_RATIO,
    model_damping_n_s_per_m: float = 0.0,
    n_freq: int = 1024,
) -> DelayNoise:
    """Steady-state delay and noise of :class:`DirectEstimator` (stamped at the window centre).

    Same terms as :func:`kalman_delay_noise`. The plant must be damped (``damping_ratio > 0``):
    the direct method's inertia term does not cancel the spring's at resonance, where an
    undamped mover's response to a force is unbounded.
    """
    w = _freq_grid(dt_s, n_freq)
    zinv = np.exp(-1j * w * dt_s)
    beta = -math.expm1(-dt_s * 2 * math.pi * cutoff_hz)
    l1 = beta / (1.0 - (1.0 - beta) * zinv)
    vel = (1.0 - zinv) / dt_s * l1 * l1  # z -> v: two sections, one backward difference
    acc = (1.0 - zinv) / dt_s * vel  # z -> a: and a second one
    hz_f = -(stiffness_n_per_m + (mass_kg * acc if include_inertia else 0.0) + model_damping_n_s_per_m * vel)
    return DelayNoise(
        *_figures(
            w,
            hz_f,
            np.ones_like(w, dtype=complex),
            _plant_response(w, mass_kg, stiffness_n_per_m, window_s, damping_ratio),
            position_noise_m,
            dt_s,
            0.0,
            ou_tau_s,
        )
    )


def delay_noise_frontier(
    mass_kg: float, stiffness_n_per_m: float, position_noise_m: float, force_rate_noise_n_per_sqrt_s, **kw
) -> DelayNoise:
    """The bound: :func:`kalman_delay_noise` for each ``sqrt(q_F)`` (arrays), the filter told the true noise.

    The plant is the filter's own model (known mass, stiffness and damping: none unless
    ``model_damping_n_s_per_m`` is given), so each point
    is the least force noise any linear estimator can have at its random-walk delay
    ``delay_s`` (module docstring); ``best_fit_delay_s`` places it in the bench's terms.
    """
    # the plant the filter models: each point is then optimal
    kw.setdefault("damping_ratio", damping_ratio_of(mass_kg, stiffness_n_per_m, kw.get("model_damping_n_s_per_m", 0.0)))
    figs = [
        kalman_delay_noise(mass_kg, stiffness_n_per_m, position_noise_m, float(q), **kw)
        for q in np.atleast_1d(force_rate_noise_n_per_sqrt_s)
    ]
    return DelayNoise(
        *(
            np.array([getattr(f, name) for f in figs])
            for name in ("force_noise_n", "delay_s", "best_fit_delay_s", "position_noise_m", "position_delay_s")
        )
    )


def inertia_noise_bound(delay_s, mass_kg: float, position_noise_density_m2_s: float):
    """Closed-form bound where the inertia term dominates: ``sqrt(3125 / 729) m sqrt(r) Delta**-2.5`` (N)."""
    d = np.asarray(delay_s, dtype=np.float64)
    return math.sqrt(3125.0 / 729.0) * mass_kg * math.sqrt(position_noise_density_m2_s) * d**-2.5


@functools.lru_cache(maxsize=64)
def _cached_figures(
    kind: str,
    setting: tuple,
    mass_kg: float,
    stiffness_n_per_m: float,
    position_noise_m: float,
    dt_s: float,
    lookahead_s: float,
    window_s: float,
    damping_n_s_per_m: float = 0.0,
) -> DelayNoise:
    # boards with one calibration and config share the figures (tens of ms of numpy each). A
    # calibration that gives the damping is taken as the plant's; without it, the plant is the
    # lightly damped default and the estimators model none.
    plant = (
        {"damping_ratio": damping_ratio_of(mass_kg, stiffness_n_per_m, damping_n_s_per_m)} if damping_n_s_per_m else {}
    )
    if kind == "kalman":
        q_f, q_a = setting
        return kalman_delay_noise(
            mass_kg,
            stiffness_n_per_m,
            position_noise_m,
            q_f,
            accel_noise_m_per_s2_per_sqrt_s=q_a,
            dt_s=dt_s,
            lookahead_s=lookahead_s,
            window_s=window_s,
            model_damping_n_s_per_m=damping_n_s_per_m,
            **plant,
        )
    cutoff_hz, inertia = setting
    return direct_delay_noise(
        mass_kg,
        stiffness_n_per_m,
        position_noise_m,
        cutoff_hz,
        include_inertia=inertia,
        dt_s=dt_s,
        window_s=window_s,
        model_damping_n_s_per_m=damping_n_s_per_m,
        **plant,
    )


def estimator_figures(
    estimator, *, position_noise_m: float, dt_s: float = 1e-3, lookahead_s: float = 0.975e-3, window_s: float = 2e-3
) -> dict:
    """Delay and noise of ``estimator`` at rest on its own calibration's spring, for the board's info.

    The operating point is the spring alone (no DC current: ``k' = k``); a DC current lowers
    ``k'`` by the magnetic stiffness, and a model error (an unseen board) adds to the delay.
    The plant's damping is the calibration's ``damping_n_s_per_m`` when it gives one (the
    estimators model it too), else :data:`PLANT_DAMPING_RATIO`.
    Delays are relative to the record's ``t_ns``.
    """
    cal = estimator.calibration
    m, k, c = float(cal.mass_kg), float(cal.spring_k_n_per_m), float(cal.damping_n_s_per_m)
    if isinstance(estimator, KalmanEstimator):
        q_f, q_a = math.sqrt(estimator._q_f), math.sqrt(estimator._q_a)
        f = _cached_figures("kalman", (q_f, q_a), m, k, float(position_noise_m), dt_s, lookahead_s, window_s, c)
        setting = {"force_rate_noise_n_per_sqrt_s": q_f}
    else:
        f = _cached_figures(
            "direct",
            (estimator.cutoff_hz, estimator.include_inertia),
            m,
            k,
            float(position_noise_m),
            dt_s,
            0.0,
            window_s,
            c,
        )
        setting = {"cutoff_hz": estimator.cutoff_hz}
    return {
        "name": estimator.name,
        **setting,
        "force_delay_s": float(f.best_fit_delay_s),
        "force_rw_delay_s": float(f.delay_s),
        "force_noise_n": float(f.force_noise_n),
        "position_delay_s": float(f.position_delay_s),
        "position_noise_m": float(f.position_noise_m),
        "assumed_position_noise_m": float(position_noise_m),
    }
