"""Self-calibration of ``x(L, I)`` with no reference sensor: free flights between the end stops.

The board alone can do three things that know a position: hold the mover on the closed stop
(``x = 0``), let it hit the open stop (``x = stroke_max`` from INFO), and let the spring move it,
whose motion has a known shape. This module turns inductance trajectories measured at the
carrier rate (1 kHz) into positions with those three facts; it is pure (numpy, scipy), so every
step is tested on synthetic data with a known answer (tests/service_calibrate/test_selfcal_fit.py).

Derivation
----------
The mover (Nagai et al. 2016, Eqs. 2-4) obeys

    m x'' = k (x0 - x) - c x' - F_c sgn(x') - (alpha/2) |dL/dx| I**2,    0 <= x <= stroke,

with the end stops as inelastic walls (restitution ``e``). Divided by ``k`` and with
``omega**2 = k/m`` and ``2 zeta omega = c/m``:

    x'' = omega**2 (x0 - x - f_c sgn(x') - g |L'(x)| I(t)**2) - 2 zeta omega x',    g = alpha / (2 k).

The release: the mover is pulled onto the closed stop with a large current (a *contact*: the
inductance rises to its largest value and stays there, a plateau); the drive is then stepped to a
low release current ``I_r``. The spring throws the mover across the stroke; it hits the open stop
(``x0 + (x0 - 0) > stroke`` for any usable solenoid with ``x0`` above mid-stroke: for the DS-05A
3 mm + 3 mm > 5 mm), rebounds and rings down around its equilibrium until static friction holds
it. The inductance ``L_k`` measured over that flight is ``L(x(t_k), I_r)`` averaged over the
demodulator's window (two carrier periods by default, hopped by one: :mod:`.dsp`), with
``L(., I_r)`` unknown but smooth and monotone. The window is the demodulator's, not the hop: the
TAU0730's mover crosses its stroke in ~13 ms, 0.8 mm in one 2 ms window, and a model that averaged
over 1 ms read the fast first 3 mm of the stroke up to 20-50 um off (recorded TAU0730 flights
refitted: 17 and 33 um RMS over the stroke with a 1 ms window, 12 and 17 um with the right 2 ms).

The fit is a separable least-squares problem (variable projection). For a given set of
dynamic parameters ``theta = (omega, zeta, x0, f_c, e, t_r, g_scale)`` (``t_r``: the instant the
mover leaves the stop, at rest at ``x = 0``; the magnetic pull of the decaying current after the
step is modelled from the measured current) the ODE is integrated (exact steps of 0.5 ms, the
stops as walls with the impact resolved inside the step: *Integration* below), giving ``x(t)``;
the curve ``L(x) = sum_j c_j T_j(u)`` (Chebyshev, ``u`` spanning the stroke) is then linear in
``c`` and found by linear least squares from the window-averaged basis, together with an anchor
row ``L(0) = L_stop(I_r)``: the closed-stop inductance, measured on the stop at several
currents and carried to ``I_r`` by the saturation law ``L(0, I) = L00 / (1 + kappa I**2)``
(the same law :func:`~.fit.fit_saturation` fits). ``theta`` minimises the inductance residual
(:func:`scipy.optimize.least_squares`), with INFO's ``omega = sqrt(k/m)`` and ``x0`` as weak
priors. The magnetic term uses ``L'(x)`` of the previous pass (two to six passes, until it stops
changing).

Integration (the cost of every residual). Within one step the friction's sign is constant and the
magnetic term ``m = g |L'(x)| I**2`` is held at its value at the step's predicted midpoint, so the
ODE is the linear damped oscillator ``y'' + 2 zeta omega y' + omega**2 y = 0`` in
``y = x - x_e``, ``x_e = x0 - f_c sgn(x') - m``, whose exact transition over ``h`` is the 2x2
matrix (``sigma = zeta omega``, ``omega_d = omega sqrt(1 - zeta**2)``)

    y(h) = e^(-sigma h) [(cos + sigma/omega_d sin) y0 + sin/omega_d v0]
    v(h) = e^(-sigma h) [-omega**2/omega_d sin y0 + (cos - sigma/omega_d sin) v0]   (of omega_d h).

The events are solved inside the step instead of being stepped over: a turning point at the root
of ``v(tau) = 0``, ``tan(omega_d tau) = v0 omega_d / (omega**2 y0 + sigma v0)`` (there the friction
reverses, or static friction holds), an impact at the root of ``x(tau) = wall`` (Newton on the
exact ``x(tau)``), where ``v -> -e v``. The remaining error is the magnetic term's change within
one step, second order in ``h`` and a few per cent of the spring's force: a 0.5 ms step agrees
with a 1 us reference within ~1 um over a whole flight (tests/service_calibrate/
test_selfcal_start.py), where the former RK4 needed 0.25 ms and four force evaluations a step.
Positions inside a step (the estimate's window points) are the cubic Hermite interpolant of
``x`` and ``v`` at the grid, and two straight segments at an impact's cusp.

The start (the residual has local minima). A wrong restitution or release instant shifts every
later turning point; the fit can trade that against omega and x0 and settle with ``e`` at a bound
and the residual far above the scatter (seen on the simulator: 26 times). So the fit starts from
the best of short fits (:data:`START_FITS`) from the best points of a grid: omega from the
turning points of ``L(t)`` (:func:`omega_from_turning_points`: ``L`` is monotone in ``x``, so the
maxima of ``L`` are the turning points nearest the closed stop, one damped period apart unless an
impact cut the cycle short; the longest interval is a free one) and a scan of the prior's
+-20 %, times ``e`` in :data:`START_RESTITUTION` and ``t_r`` in :data:`START_RELEASE_S`; each
grid point costs one residual (no fit). The final fit starts from the winner, and its residual is
still bounded (refusal ``friction``): a start that found no good minimum is refused, not written.

What anchors what:

* ``x = 0``: the anchor row (the contact plateau, the largest inductance). The release is fast
  (0.3-0.5 mm before the first estimate clearly off the stop, on the DS-05A): between the stop
  and the lowest sampled position the curve is a monotone quadratic bridge from the anchor that
  joins the fitted curve with its slope there, not the polynomial's free extrapolation;
* ``x = stroke``: the impacts. An impact is a velocity reversal inside one sample, a cusp in
  ``L(t)``; a smooth turning point before the stop cannot reproduce it, so the trajectory must
  reach ``stroke`` at the cusp. A flight that never reaches the open stop (too much friction, or
  ``x0`` too low) leaves the scale unanchored and is refused;
* ``omega``: the time between turning points of the ring-down (half a damped period each,
  whatever the friction: Coulomb friction only moves the centre of each half-cycle);
* ``zeta`` and ``f_c``: the decay of the turning points (geometric for viscous damping, linear for
  Coulomb friction); ``x0`` and ``f_c`` separate because the outward and inward half-cycles are
  centred on ``x0 - f_c`` and ``x0 + f_c``;
* ``k`` is not identified (only ``k/m`` and ``f_c = F_c/k``): INFO's ``k`` is kept and the mass
  written is ``k/omega**2``; ``alpha`` is INFO's (only ``g = alpha/(2k)`` enters, through the
  magnetic term, which is small at the low release currents used).

The saturation axis: each flight gives ``L(x, I_r)``; de-saturated, ``L(x, I_r) (1 + kappa I_r**2)``
must be one curve (their spread is reported), and the table ``x(L, I)`` is that curve's inverse at
``L (1 + kappa I**2)`` over ``0 <= I <= I_max`` (the largest contact current). The curve runs
``margin_m`` past both stops, and every row of the table reaches at least that far
(:meth:`~.models.DesaturatedCurve.table`), so that a mover resting on a stop, with its noise, is
in range at every current. The curve and ``kappa`` are kept (:attr:`SelfCalReport.curve`): a board
stores them as they are (PROTOCOL.md 4.8, curve record).

Error budget (simulated DS-05A, 1 kHz, per-estimate inductance scatter ~20 uH, i.e. ~10 um of
position): the curve from the ~350 estimates of each flight is good to a few um, and two flights
at 21 and 30 mA agree within ~5 um after de-saturation; the window of the closed stop
(0-0.3 mm, the bridge) is the least certain part; a 6 % error in INFO's ``alpha`` shifts the magnetic term by
``0.06 g |L'| I_r**2``: ~1 um at 40 mA, ~6 um at 80 mA; the window averaging is modelled, so
the motion's smearing of one estimate (0.4 mm per 2 ms window at full speed) is not an error; the
saturation law's error enters as ``dx/dL L dkappa I**2``. What is *not* modelled is any
motion-dependent bias of the inductance estimate itself (the coil's back-EMF at 0.2 m/s); it
shows in the residual, which the fit bounds (refusal ``fit``).

Refusals (:class:`SelfCalError`, ``reason``): ``contact`` (no closed-stop plateau), ``adc``
(a saturated ADC in a record), ``samples`` (too few estimates), ``friction`` (the flight stalls
before the open stop, or does not fit the ODE), ``monotone`` (the curve is not monotone over
the stroke), ``spread`` (the flights disagree by more than the bound).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import CalibrationError
from .models import DesaturatedCurve, TableCalibration

#: ODE integration step (s): each step is the exact linear solution (:func:`simulate_xv`), events
#: (impacts, turning points) solved inside it; only the magnetic term is held over a step.
STEP_S = 0.5e-3
#: Below this impact speed a mover reaching a stop rests on it (no rebound, not counted as an impact).
REST_SPEED_M_S = 1e-4
#: The start grid of the fit (:func:`_best_start`): restitution, release instant before the first
#: fitted estimate (s), how many short fits from the grid's best points, and their length
#: (least_squares iterations).
START_RESTITUTION = (0.1, 0.3, 0.5, 0.7, 0.9)
START_RELEASE_S = (-0.5e-3, -2e-3, -4e-3, -7e-3)
START_FITS = 3
START_NFEV = 8
#: least_squares iterations per pass of the full fit (it converges in 10-50 from a good start).
PASS_NFEV = 60
#: Longest hole in a flight's estimates that the fit bridges, in estimate periods (the hop).
MAX_GAP_CYCLES = 5.0
#: Longest stretch of a flight fitted (s): the ring-down's later, small cycles add little.
MAX_FLIGHT_S = 0.35
#: Chebyshev degree of the curve L(x) over the stroke.
CURVE_DEGREE = 9
#: Points in the estimate window at which x(t) is averaged (the window-average model).
WINDOW_POINTS = 5


class SelfCalError(CalibrationError):
    """The data cannot support a self-calibration; :attr:`reason` names the check that failed
    (``contact``, ``adc``, ``samples``, ``friction``, ``monotone``, ``spread``)."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message, key=reason)
        self.reason = reason


# ============================================================================ data
@dataclass(frozen=True)
class Priors:
    """INFO's nominal mechanics (SI): the priors and the frame (stroke) of the fit."""

    spring_k_n_per_m: float
    mass_kg: float
    x0_m: float
    alpha: float
    stroke_min_m: float
    stroke_max_m: float

    @property
    def omega_rad_s(self) -> float:
        return math.sqrt(self.spring_k_n_per_m / self.mass_kg)


@dataclass(frozen=True)
class StopContact:
    """The mover held on the closed stop at one current: the mean inductance over a plateau."""

    current_a: float
    inductance_h: float
    inductance_sd_h: float
    n: int


@dataclass(frozen=True)
class Flight:
    """One release: the per-cycle estimates from the step to the release current on.

    ``t_s`` any origin (s); ``window_s`` the estimate's averaging window (the demodulator's
    window, ``n_cycles`` carrier periods: 2 ms at 1 kHz by default, not the 1 ms between estimates);
    ``adc_saturated`` how many estimates of the record carried ADC_SATURATED (they are not in the
    arrays, but a saturated ADC clips the very samples a flight needs).
    """

    t_s: np.ndarray
    inductance_h: np.ndarray
    current_a: np.ndarray
    release_current_a: float
    window_s: float
    adc_saturated: int = 0


@dataclass(frozen=True)
class FlightFit:
    """What one flight's fit found."""

    release_current_a: float
    omega_rad_s: float
    zeta: float
    x0_m: float
    friction_m: float  # f_c = F_c / k
    restitution: float
    alpha_scale: float  # fitted alpha/k over INFO's
    curve: np.ndarray  # Chebyshev coefficients of the de-saturated L_u(x) (H) on u = 2 x / stroke - 1
    t_s: np.ndarray  # the fitted samples
    inductance_h: np.ndarray  # measured, de-saturated: L (1 + kappa I**2)
    current_a: np.ndarray
    position_m: np.ndarray  # x(t) of the model at the samples (window centre)
    residual_h: np.ndarray  # measured - model inductance
    noise_h: float
    x_reach_m: tuple[float, float]  # lowest and highest x of the fitted samples
    impacts: int

    @property
    def residual_rms_h(self) -> float:
        return float(np.sqrt(np.mean(self.residual_h**2)))

    def inductance_at(self, position_m, stroke_m: float) -> np.ndarray:
        return np.polynomial.chebyshev.chebval(2.0 * np.asarray(position_m) / stroke_m - 1.0, self.curve)


@dataclass(frozen=True)
class SelfCalReport:
    flights: tuple[FlightFit, ...]
    contacts: tuple[StopContact, ...]
    l00_h: float
    saturation_per_a2: float
    position_grid_m: np.ndarray
    desaturated_h: np.ndarray  # the mean de-saturated curve L_u(x) on the grid
    spread_m: float  # largest flight-to-flight disagreement, as position
    omega_rad_s: float
    x0_m: float
    friction_m: float
    table: TableCalibration  # curve.table()
    dropped: tuple[str, ...] = ()  # flights not used, with the reason
    curve: DesaturatedCurve | None = None  # the de-saturated curve and kappa the table expands


# ============================================================================ contacts
def stop_contact(inductance_h, current_a, *, rel_slope_max: float = 2e-3, halves: bool = True) -> StopContact:
    """The closed-stop contact in one record of a held current, or :class:`SelfCalError`.

    A contact is a plateau: the inductance of the record's second half (``halves``; else the
    whole record) does not drift (the change of a straight-line fit over it is within three
    standard errors of that fit plus ``rel_slope_max`` of the value: a mover still moving, or
    creeping, drifts).
    """
    lh = np.asarray(inductance_h, dtype=np.float64)
    cur = np.asarray(current_a, dtype=np.float64)
    ok = np.isfinite(lh) & np.isfinite(cur)
    lh, cur = lh[ok], cur[ok]
    if lh.size < 20:
        raise SelfCalError("samples", f"only {lh.size} estimates while holding the closed stop (need 20)")
    half = lh[lh.size // 2 :] if halves else lh
    s = np.arange(half.size, dtype=np.float64)
    slope, icpt = np.polyfit(s, half, 1)
    resid = half - (slope * s + icpt)
    sd = float(np.std(resid))
    se = sd / math.sqrt(max(1.0, np.sum((s - s.mean()) ** 2)))
    drift = abs(slope) * half.size
    if drift > 3.0 * se * half.size + rel_slope_max * abs(icpt):
        raise SelfCalError(
            "contact",
            f"no end-stop contact detected: the inductance drifts by {drift * 1e6:.2f} uH over the hold "
            f"(a mover on its stop holds it within {rel_slope_max * abs(icpt) * 1e6:.2f} uH)",
        )
    return StopContact(float(np.mean(np.abs(cur))), float(np.mean(half)), sd, int(half.size))


def fit_stop_saturation(contacts: Sequence[StopContact]) -> tuple[float, float]:
    """``(L00, kappa)`` of ``L(0, I) = L00 / (1 + kappa I**2)`` from the closed-stop contacts."""
    i = np.array([c.current_a for c in contacts])
    lh = np.array([c.inductance_h for c in contacts])
    if i.size < 2 or np.ptp(i * i) <= 0:
        raise SelfCalError("contact", f"need closed-stop contacts at two or more currents, got {i.size}")
    # 1/L = (1 + kappa I**2)/L00 is linear in I**2.
    slope, icpt = np.polyfit(i * i, 1.0 / lh, 1)
    if not icpt > 0:
        raise SelfCalError("contact", "the closed-stop inductances do not follow a saturation law")
    return float(1.0 / icpt), float(max(0.0, slope / icpt))


# ============================================================================ the flight model
def _cheb_power(curve: np.ndarray, stroke: float) -> np.ndarray:
    """Power-series coefficients of ``dL/dx`` in ``x`` (highest first, for Horner)."""
    d = np.polynomial.chebyshev.chebder(curve) * (2.0 / stroke)
    # Chebyshev in u = 2x/s - 1 -> power series in x.
    p = np.polynomial.chebyshev.cheb2poly(d)  # in u, lowest first
    poly_u = np.polynomial.Polynomial(p)
    poly_x = poly_u(np.polynomial.Polynomial([-1.0, 2.0 / stroke]))
    return poly_x.coef[::-1].copy()


def _transition(omega: float, zeta: float, tau: float) -> tuple[float, float, float, float]:
    """The damped oscillator's exact state transition over ``tau``: ``(a11, a12, a21, a22)`` with
    ``y(tau) = a11 y + a12 v``, ``v(tau) = a21 y + a22 v`` for ``y'' + 2 zeta omega y' + omega**2 y = 0``
    (``zeta < 1``)."""
    sig = zeta * omega
    wd = omega * math.sqrt(max(1e-12, 1.0 - zeta * zeta))
    ex = math.exp(-sig * tau)
    co, si = math.cos(wd * tau), math.sin(wd * tau)
    return (
        ex * (co + sig * si / wd),
        ex * si / wd,
        -ex * omega * omega * si / wd,
        ex * (co - sig * si / wd),
    )


def _turn_time(omega: float, zeta: float, y: float, v: float) -> float:
    """The first ``tau > 0`` at which the free oscillator from ``(y, v)`` has ``v = 0``:
    ``v(tau) = e^(-sigma tau) (v cos(wd tau) - (omega**2 y + sigma v) / wd sin(wd tau))``, so
    ``tan(wd tau) = v wd / (omega**2 y + sigma v)``, the smallest positive root."""
    sig = zeta * omega
    wd = omega * math.sqrt(max(1e-12, 1.0 - zeta * zeta))
    den = omega * omega * y + sig * v
    phi = math.atan(v * wd / den) if den != 0.0 else 0.5 * math.pi
    if phi <= 0.0:
        phi += math.pi
    return phi / wd


def simulate_xv(
    t0_s: float,
    t1_s: float,
    theta: Sequence[float],
    stroke_m: float,
    current_t_s: np.ndarray,
    current_a: np.ndarray,
    g_m_per_h_a2: float,
    dl_dx_power: np.ndarray | None,
    step_s: float = STEP_S,
    kappa: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[tuple[float, float]]]:
    """``(t, x, v, hits)`` on a uniform grid of ``step_s`` from ``t0_s`` (see :func:`simulate`);
    ``hits`` the impacts, ``(instant, wall position)`` each.

    Exact piecewise propagation instead of a Runge-Kutta rule: within one step the friction's sign
    and the magnetic term ``m`` are constant (``m`` at the step's predicted midpoint and mid-step
    current), so the ODE is the linear oscillator about ``x_e = x0 - f_c sgn - m`` and one step is
    its 2x2 transition matrix (computed once per call). The events inside a step are then solved,
    not stepped over: a turning point (``v = 0``) at its closed-form instant (:func:`_turn_time`),
    where the friction reverses or static friction holds; a wall at its crossing instant (Newton on
    the exact ``x(tau)``), where the velocity reverses by ``-e``. What remains is the magnetic term's
    variation within a step (a few per cent of the spring's force, held at its midpoint value: a
    second-order error, < 0.1 um at 0.5 ms), so the step can be 0.5 ms where RK4 needed 0.25 ms and
    each step costs a handful of float operations (the fit's residual is this call).
    """
    omega, zeta, x0, fc, e, x, v = (float(a) for a in theta[:7])
    g_scale = float(theta[7]) if len(theta) > 7 else 1.0
    n = max(2, int(math.ceil((t1_s - t0_s) / step_s)) + 1)
    h = float(step_s)
    t = t0_s + h * np.arange(n)
    i2h = np.interp(t + 0.5 * h, current_t_s, current_a) ** 2
    # I**2 / (1 + kappa I**2): the force of the incremental (saturated) slope.
    i2h = (i2h / (1.0 + kappa * i2h)).tolist()
    coef = [] if dl_dx_power is None else [float(c) for c in dl_dx_power]
    g = float(g_m_per_h_a2) * g_scale
    a11, a12, a21, a22 = _transition(omega, zeta, h)

    def mag(xx: float, ii: float) -> float:
        if not coef:
            return 0.0
        xx = min(max(xx, 0.0), stroke_m)
        d = 0.0
        for c in coef:
            d = d * xx + c
        return g * abs(d) * ii

    def xv_at(y: float, vv: float, xe: float, tau: float) -> tuple[float, float]:
        b11, b12, b21, b22 = _transition(omega, zeta, tau)
        return xe + b11 * y + b12 * vv, b21 * y + b22 * vv

    xs = np.empty(n)
    vs = np.empty(n)
    xs[0], vs[0] = x, v
    stuck = False
    hits: list[tuple[float, float]] = []
    for k in range(1, n):
        m = mag(x + 0.5 * h * v, i2h[k - 1])
        if stuck:
            # Static friction holds while the net force is within f_c (the fit ends before the
            # mover sticks for good; this only keeps the tail of the model sane).
            if abs(x0 - x - m) <= fc:
                xs[k], vs[k] = x, 0.0
                continue
            stuck = False
        left = h
        for _ in range(6):  # events inside one step: a turning point, an impact, rarely both
            net = x0 - x - m
            if (x <= 0.0 and v <= 0.0 and net <= 0.0) or (x >= stroke_m and v >= 0.0 and net >= 0.0):
                # Pressed against a stop (before the release the pull holds it on the closed one).
                x, v = (0.0 if x <= 0.0 else stroke_m), 0.0
                break
            sgn = 1.0 if v > 0 else (-1.0 if v < 0 else (1.0 if net > 0 else -1.0))
            if v == 0.0 and abs(net) <= fc:
                stuck = True
                break
            xe = x0 - fc * sgn - m
            y = x - xe
            if left == h:
                xn, vn = xe + a11 * y + a12 * v, a21 * y + a22 * v
            else:
                xn, vn = xv_at(y, v, xe, left)
            # A turning point inside the step: v changes sign (from rest the sign above is the net
            # force's, and the motion starts with it).
            t_turn = _turn_time(omega, zeta, y, v) if vn * v < 0.0 else math.inf
            wall = stroke_m if xn > stroke_m else (0.0 if xn < 0.0 else None)
            t_wall = math.inf
            if wall is not None:
                # Newton on x(tau) = wall from the straight line between the step's ends.
                tau = left * min(1.0, max(0.0, (wall - x) / (xn - x))) if xn != x else left
                for _ in range(4):
                    xt, vt = xv_at(y, v, xe, tau)
                    if vt == 0.0:
                        break
                    tau = min(left, max(0.0, tau - (xt - wall) / vt))
                t_wall = tau
            if wall is None and t_turn >= left:
                x, v = xn, vn
                break
            if t_turn < t_wall:
                x, _ = xv_at(y, v, xe, t_turn)
                v = 0.0
                left -= t_turn
                if abs(x0 - x - m) <= fc:
                    stuck = True
                    break
                continue
            _, vt = xv_at(y, v, xe, t_wall)
            x, v = float(wall), -e * vt  # type: ignore[arg-type]
            if abs(vt) > REST_SPEED_M_S:
                hits.append((float(t[k - 1]) + (h - left) + t_wall, float(wall)))  # type: ignore[arg-type]
            else:
                v = 0.0  # a touch, not a bounce: at rest on the stop (the check above holds it)
            left -= t_wall
            if left <= 1e-12:
                break
        x = min(max(x, 0.0), stroke_m)
        xs[k], vs[k] = x, v
    return t, xs, vs, hits


def simulate(
    t0_s: float,
    t1_s: float,
    theta: Sequence[float],
    stroke_m: float,
    current_t_s: np.ndarray,
    current_a: np.ndarray,
    g_m_per_h_a2: float,
    dl_dx_power: np.ndarray | None,
    step_s: float = STEP_S,
    kappa: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, int]:
    """``(t, x, impacts)``: the flight from ``(x_s, v_s)`` at ``t0_s`` to ``t1_s``.

    ``theta = (omega, zeta, x0, f_c, e, x_s, v_s[, g_scale])``; the magnetic term is
    ``g_scale g |L'(x)| I(t)**2`` with ``L'`` from ``dl_dx_power`` (None: left out), the coil's
    incremental inductance at ``I`` (the curve is de-saturated: ``L' = L_u' / (1 + kappa I**2)``).
    """
    t, x, _, hits = simulate_xv(
        t0_s, t1_s, theta, stroke_m, current_t_s, current_a, g_m_per_h_a2, dl_dx_power, step_s, kappa
    )
    return t, x, len(hits)


def _positions_at(t_grid, x_grid, v_grid, hits, q: np.ndarray) -> np.ndarray:
    """x(q) from the integrator's grid: cubic Hermite from x and v at the grid points (the grid is
    0.5 ms, where a straight line between points would err by h**2 |x''| / 8 ~ 1 um at full swing);
    on the stop (0) before the grid starts; and in a step holding an impact, the two straight
    segments into and out of the wall at the impact's instant (a cusp no cubic follows)."""
    h = float(t_grid[1] - t_grid[0])
    n = t_grid.size
    s = (q - float(t_grid[0])) / h
    idx = np.clip(np.floor(s).astype(np.int64), 0, n - 2)
    u = np.clip(s - idx, 0.0, 1.0)
    x_a, x_b = x_grid[idx], x_grid[idx + 1]
    v_a, v_b = v_grid[idx] * h, v_grid[idx + 1] * h
    u2, u3 = u * u, u * u * u
    out = (2 * u3 - 3 * u2 + 1) * x_a + (u3 - 2 * u2 + u) * v_a + (-2 * u3 + 3 * u2) * x_b + (u3 - u2) * v_b
    for t_hit, wall in hits:
        k = min(max(int((t_hit - float(t_grid[0])) // h), 0), n - 2)
        ta, tb = float(t_grid[k]), float(t_grid[k + 1])
        into = (q >= ta) & (q < t_hit)
        outo = (q >= t_hit) & (q < tb)
        if t_hit > ta:
            out[into] = x_grid[k] + (wall - x_grid[k]) * (q[into] - ta) / (t_hit - ta)
        if tb > t_hit:
            out[outo] = wall + (x_grid[k + 1] - wall) * (q[outo] - t_hit) / (tb - t_hit)
    return np.where(q < float(t_grid[0]), 0.0, out)


def _window_offsets(window_s: float) -> np.ndarray:
    return window_s * ((np.arange(WINDOW_POINTS) + 0.5) / WINDOW_POINTS - 0.5)


def _basis(x_win: np.ndarray, stroke: float, degree: int) -> np.ndarray:
    u = 2.0 * x_win / stroke - 1.0
    v = np.polynomial.chebyshev.chebvander(u, degree)  # (n, W, degree+1)
    return v.mean(axis=1)


def _flight_window(fl: Flight, l_stop_h: float, noise_h: float = 0.0) -> tuple[int, int]:
    """Indices of the fit: from the first estimate clearly off the stop to where the mover rests."""
    lh = fl.inductance_h
    lo, hi = float(np.min(lh)), float(np.max(lh))
    span = hi - lo
    # On the stop at the pull current the coil is more saturated than at the release current:
    # the inductance first rises as the current falls (the mover still on the stop), peaks, and
    # only then falls with the motion. The flight starts after that peak, at the first estimate
    # clearly below it (four scatters, at least 0.2 % of the span): the release is fast (0.4 mm
    # in the first 5 ms on the DS-05A), and every estimate skipped leaves the curve near x = 0 to
    # the anchor alone.
    j_top = int(np.argmax(lh))
    off = np.flatnonzero(lh[j_top:] < lh[j_top] - max(4.0 * noise_h, 0.002 * span))
    if off.size == 0:
        raise SelfCalError("friction", "the mover never left the closed stop after the release")
    s0 = j_top + int(off[0])
    # Not before the current has settled near the release current: the estimates of the few
    # cycles in which the DC current steps carry the step in their carrier measurement (seen:
    # 0.2 mH low at 160 mA on the way from 276 to 21 mA). The trajectory itself starts at the
    # release, at x = 0, whatever the first fitted sample.
    settled = np.flatnonzero(np.abs(fl.current_a) <= 1.5 * abs(fl.release_current_a) + 5e-3)
    if settled.size:
        s0 = max(s0, int(settled[0]))
    # The rest: the last sample at which a 40-sample window still spans more than 2 % of the span.
    w = 40
    s1 = lh.size
    for j in range(s0 + w, lh.size - w, 5):
        if np.ptp(lh[j : j + w]) < 0.02 * span:
            s1 = j + w // 2
            break
    return s0, s1


@dataclass
class _FitState:
    t: np.ndarray
    lh: np.ndarray
    cur_t: np.ndarray
    cur: np.ndarray
    window_s: float
    stroke: float
    g: float
    dl_power: np.ndarray | None
    l_anchor: float
    anchor_w: float
    kappa: float
    sigma: float
    prior: Priors
    degree: int


def _solve(st: _FitState, theta) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Residual (scaled), curve, model x at samples, model L at samples, impacts."""
    # The mover leaves the closed stop at rest at t_r = t[0] + theta[5]: x = 0 anchors the scale
    # of the whole flight (without it, a flight scaled about the open stop fits as well).
    t_r = float(st.t[0]) + float(theta[5])
    sim_theta = (theta[0], theta[1], theta[2], theta[3], theta[4], 0.0, 0.0, theta[6])
    tg, xg, vg, hits = simulate_xv(
        t_r,
        float(st.t[-1]) + st.window_s,
        sim_theta,
        st.stroke,
        st.cur_t,
        st.cur,
        st.g,
        st.dl_power,
        kappa=st.kappa,
    )
    imp = len(hits)
    # Before the release the mover is on the stop (the first window may straddle it).
    xw = _positions_at(tg, xg, vg, hits, st.t[:, None] + _window_offsets(st.window_s)[None, :])
    b = _basis(xw, st.stroke, st.degree)
    a0 = np.polynomial.chebyshev.chebvander(np.array([-1.0]), st.degree)[0]
    a = np.vstack([b, st.anchor_w * a0[None, :]])
    y = np.concatenate([st.lh, [st.anchor_w * st.l_anchor]])
    c, *_ = np.linalg.lstsq(a, y, rcond=None)
    model = b @ c
    r = (st.lh - model) / st.sigma
    ra = st.anchor_w * (a0 @ c - st.l_anchor) / st.sigma
    om0 = st.prior.omega_rad_s
    priors = np.array(
        [
            (theta[0] - om0) / (0.2 * om0),
            (theta[2] - st.prior.x0_m) / (0.5 * st.stroke),
            (theta[6] - 1.0) / 0.3,  # alpha / k within ~30 % of INFO's
        ]
    )
    x_mid = _positions_at(tg, xg, vg, hits, st.t)
    return np.concatenate([r, [ra], priors]), c, x_mid, model, imp


def _vertex(t: np.ndarray, y: np.ndarray, j: int, half: int = 3) -> float:
    """The instant of an extremum to a fraction of a sample: the vertex of a parabola through the
    ``2 half + 1`` points around index ``j`` (the sample's own instant if that is not a vertex
    inside them)."""
    a, b = max(0, j - half), min(y.size, j + half + 1)
    if b - a < 3:
        return float(t[j])
    tt = t[a:b] - t[j]
    c2, c1, _ = np.polyfit(tt, y[a:b], 2)
    if c2 == 0:
        return float(t[j])
    tv = -c1 / (2.0 * c2)
    return float(t[j] + tv) if tt[0] <= tv <= tt[-1] else float(t[j])


def turning_points(t_s: np.ndarray, inductance_h: np.ndarray, noise_h: float) -> tuple[np.ndarray, np.ndarray]:
    """``(instants, kinds)`` of the extrema of ``L(t)`` (kind +1 a maximum, -1 a minimum).

    ``L`` is monotone in ``x``, so these are the mover's turning points (and its impacts, cusps).
    Found with hysteresis on a 5-estimate moving average: an extremum counts once the signal has
    left it by six of the average's scatters, so the scatter makes none of its own; its instant
    is that of the averaged signal's extreme value.
    """
    t = np.asarray(t_s, dtype=np.float64)
    lh = np.asarray(inductance_h, dtype=np.float64)
    w = 5
    if lh.size < 3 * w:
        return np.empty(0), np.empty(0, dtype=np.int64)
    sm = np.convolve(lh, np.ones(w) / w, mode="valid")
    ts = np.convolve(t, np.ones(w) / w, mode="valid")
    thr = 6.0 * max(float(noise_h), 1e-15) / math.sqrt(w)
    inst: list[float] = []
    kinds: list[int] = []
    # Until the first departure by thr the direction is unknown: the first extremum is not counted
    # (the record starts mid-motion or on the stop).
    j_hi = j_lo = 0
    direction = 0
    for j in range(1, sm.size):
        if direction == 0:
            j_hi = j if sm[j] > sm[j_hi] else j_hi
            j_lo = j if sm[j] < sm[j_lo] else j_lo
            if sm[j] < sm[j_hi] - thr:
                direction, j_ext = -1, j
            elif sm[j] > sm[j_lo] + thr:
                direction, j_ext = 1, j
            continue
        if direction > 0:
            if sm[j] > sm[j_ext]:
                j_ext = j
            elif sm[j] < sm[j_ext] - thr:
                inst.append(_vertex(ts, sm, j_ext))
                kinds.append(1)
                direction, j_ext = -1, j
        else:
            if sm[j] < sm[j_ext]:
                j_ext = j
            elif sm[j] > sm[j_ext] + thr:
                inst.append(_vertex(ts, sm, j_ext))
                kinds.append(-1)
                direction, j_ext = 1, j
    return np.array(inst), np.array(kinds, dtype=np.int64)


def omega_from_turning_points(t_s: np.ndarray, inductance_h: np.ndarray, noise_h: float) -> float | None:
    """The natural frequency (rad/s) from the time between the flight's low-``x`` turning points.

    Consecutive maxima of ``L`` (the mover nearest the closed stop, never an impact: the open
    stop is the other side) are one damped period apart, ``2 pi / (omega sqrt(1 - zeta**2))``,
    whatever the Coulomb friction (it only shifts each half-cycle's centre), unless an impact on
    the open stop in between cut that cycle short: the longest such interval is the free one.
    ``zeta`` of these solenoids is ~0.05, so the damped period gives ``omega`` to 0.13 %, but the
    pull's negative stiffness lowers it by ~1 % at the release currents (a start, not a result). None when
    the flight holds fewer than two maxima. The instants are parabola vertices (:func:`_vertex`),
    and the period is the median of the free intervals.
    """
    inst, kinds = turning_points(t_s, inductance_h, noise_h)
    tmax = inst[kinds > 0] if inst.size else inst
    if tmax.size < 2:
        return None
    d = np.diff(tmax)
    # The free cycles: the intervals within 10 % of the longest (an impact cuts a cycle by more).
    period = float(np.median(d[d >= 0.9 * np.max(d)]))
    return 2.0 * math.pi / period if period > 0 else None


def _best_start(fun, theta, lo, hi, st: _FitState, om0: float, refine) -> list[np.ndarray]:
    """Starts for the fit: short fits from the best points of a coarse grid, lowest cost first.

    The inductance residual has local minima in the restitution ``e`` and the release instant
    ``t_r`` (a wrong rebound speed shifts every later turning point; the fit can trade it against
    omega and x0, and settle with ``e`` at a bound and the residual far above the scatter), and in
    omega (a neighbouring ring-down phase). So: omega from the turning points (when the flight has
    them) and a scan about the prior, times a grid in ``e`` and ``t_r``; the cost at every point
    (no fit, ~2 ms each); short fits from the best few with distinct ``(e, t_r)``, ordered by
    their cost.
    """
    omegas = list(om0 * np.linspace(0.8, 1.2, 9))
    w_tp = omega_from_turning_points(st.t, st.lh, st.sigma)
    if w_tp is not None and lo[0] < w_tp < hi[0]:
        omegas += [0.98 * w_tp, w_tp, 1.02 * w_tp]
    grid = []
    for e in START_RESTITUTION:
        for tr in START_RELEASE_S:
            for w in omegas:
                th = theta.copy()
                th[0], th[4], th[5] = w, e, tr
                cost = float(np.sum(fun(th) ** 2))
                grid.append((cost if math.isfinite(cost) else math.inf, e, tr, th))
    grid.sort(key=lambda g: g[0])
    starts, seen = [], set()
    for _, e, tr, th in grid:
        if (e, tr) not in seen:
            seen.add((e, tr))
            starts.append(th)
        if len(starts) == START_FITS:
            break
    fitted = []
    for th in starts:
        sol = refine(th, max_nfev=START_NFEV)
        if np.isfinite(sol.cost):
            fitted.append((float(sol.cost), np.asarray(sol.x)))
    fitted.sort(key=lambda f: f[0])
    return [x for _, x in fitted]


def fit_flight(
    fl: Flight,
    prior: Priors,
    l00_h: float,
    kappa_per_a2: float,
    *,
    noise_h: float,
    degree: int = CURVE_DEGREE,
    min_samples: int = 120,
    max_residual_sd: float = 3.0,
    stroke_tol_m: float = 20e-6,
    multistart: bool = True,
) -> FlightFit:
    """Fit one flight (module docstring); ``l00_h`` and ``kappa_per_a2`` the closed stop's
    saturation law, ``noise_h`` the per-estimate inductance scatter (from the contacts).

    The measured inductance is de-saturated sample by sample, ``L (1 + kappa I(t)**2)``: the current
    is not constant over a flight (it settles after the step for some ms, and the back-EMF moves it),
    and at 0.2 A a 1 % change of the saturation is 20 uH, a hundred times the scatter. The curve
    found is the de-saturated ``L_u(x)``; its anchor is ``L_u(0) = L00``.
    """
    from scipy.optimize import least_squares

    if fl.adc_saturated:
        raise SelfCalError(
            "adc",
            f"{fl.adc_saturated} estimates of the flight at {fl.release_current_a * 1e3:.0f} mA had a saturated "
            f"ADC: lower the excitation amplitude",
        )
    t = np.asarray(fl.t_s, dtype=np.float64)
    lh = np.asarray(fl.inductance_h, dtype=np.float64)
    cur = np.asarray(fl.current_a, dtype=np.float64)
    ok = np.isfinite(t) & np.isfinite(lh) & np.isfinite(cur)
    t, lh, cur = t[ok], lh[ok], cur[ok]
    if lh.size < min_samples:
        raise SelfCalError("samples", f"only {lh.size} estimates in the flight record (need {min_samples})")
    kappa = float(kappa_per_a2)
    lh = lh * (1.0 + kappa * cur * cur)
    s0, s1 = _flight_window(Flight(t, lh, cur, fl.release_current_a, fl.window_s), float(l00_h), float(noise_h))
    s1 = min(s1, int(np.searchsorted(t, t[s0] + MAX_FLIGHT_S)))
    # A record with a hole (estimates lost or flagged for more than a few cycles) is fitted only
    # up to it: a hole is where the board's stream was disturbed, and the fit needs its timing.
    # Measured in estimate periods (the hop: the typical spacing), not in averaging windows.
    hop = float(np.median(np.diff(t))) if t.size > 1 else float(fl.window_s)
    holes = np.flatnonzero(np.diff(t[s0:s1]) > MAX_GAP_CYCLES * hop)
    if holes.size:
        s1 = s0 + int(holes[0]) + 1
    if s1 - s0 < min_samples:
        raise SelfCalError(
            "friction",
            f"the flight at {fl.release_current_a * 1e3:.0f} mA lasted only {s1 - s0} estimates before the "
            f"mover stopped (need {min_samples}): too much friction for a free flight",
        )
    stroke = prior.stroke_max_m - prior.stroke_min_m
    sigma = max(float(noise_h), 1e-12)
    st = _FitState(
        t[s0:s1] - t[s0],
        lh[s0:s1],
        t - t[s0],
        np.abs(cur),
        float(fl.window_s),
        stroke,
        prior.alpha / (2.0 * prior.spring_k_n_per_m),
        None,
        float(l00_h),
        10.0,
        kappa,
        sigma,
        prior,
        degree,
    )
    om0 = prior.omega_rad_s
    x0 = prior.x0_m - prior.stroke_min_m
    # The release: a few ms before the first estimate clearly off the stop.
    lo = np.array([0.5 * om0, 0.0, 0.2 * stroke, 0.0, 0.0, -0.015, 0.2])
    hi = np.array([2.0 * om0, 0.5, 0.95 * stroke, 0.1 * stroke, 0.95, 0.0, 3.0])
    theta = np.array([om0, 0.05, x0, 0.005 * stroke, 0.3, -0.004, 1.0])

    def fun(th):
        return _solve(st, th)[0]

    # least_squares works on scaled parameters, all of order one: its finite-difference step is
    # diff_step * max(1, |p|), which on the raw SI values would be 0.1 mm of x0 and f_c and 0.1 ms
    # of t_r (a secant across a good part of the valley), and here is 0.5 um and 0.1 us.
    scale = np.array([om0, 1.0, stroke, stroke, 1.0, 1e-3, 1.0])

    def refine(th, max_nfev=None):
        sol = least_squares(
            lambda p: fun(p * scale),
            np.clip(th, lo, hi) / scale,
            bounds=(lo / scale, hi / scale),
            x_scale=(hi - lo) / scale,
            diff_step=1e-4,
            max_nfev=max_nfev,
            # Converged when the cost (a chi-square of ~n) changes by 1e-6 of itself: far below one
            # unit of chi-square, the scale that matters; the default 1e-8 spent most of the fit
            # on the last digits.
            ftol=1e-6,
            xtol=1e-6,
        )
        sol.x = sol.x * scale
        return sol

    # The former single start: the best omega of a coarse scan about the prior.
    best_cost, plain = math.inf, theta
    for f in np.linspace(0.8, 1.2, 9):
        th = theta.copy()
        th[0] = om0 * f
        cost = float(np.sum(fun(th) ** 2))
        if cost < best_cost:
            best_cost, plain = cost, th
    # Multi-start: the short fits' results, best first, and the plain start last, so that the
    # multi-start can only do better than the single start. The full fit runs from each in turn
    # until one passes the checks below (almost always the first: one full fit).
    starts = [*_best_start(fun, theta, lo, hi, st, om0, refine), plain] if multistart else [plain]
    xq = np.linspace(0.0, stroke, 101)
    name = f"the flight at {fl.release_current_a * 1e3:.0f} mA"
    first_err: SelfCalError | None = None
    for theta in starts[: START_FITS + 1]:
        st.dl_power = None
        st.dl_power = _cheb_power(_solve(st, theta)[1], stroke)
        # The magnetic term's L'(x) is the previous pass's curve: passes until it stops changing
        # (0.2 % of the slope: the force it makes is then right to 0.2 % of a term that is itself a
        # few per cent of the spring's).
        for _ in range(6):
            # A cap on each pass: a later pass starts at the minimum of the one before, and where the
            # model's events (a turning point at the static-friction bound) make the cost a little
            # rough it would otherwise spend its 700 default evaluations without gaining (seen: a
            # chi-square of 52.1 held for 700, 60 s of a 96 s fit).
            theta = refine(theta, max_nfev=PASS_NFEV).x
            old = np.abs(np.polyval(st.dl_power, xq))
            st.dl_power = _cheb_power(_solve(st, theta)[1], stroke)
            change = float(np.max(np.abs(np.abs(np.polyval(st.dl_power, xq)) - old)) / np.max(old))
            if change < 2e-3:
                break
        res, c, xm, model, imp = _solve(st, theta)
        resid = st.lh - model
        rms = float(np.sqrt(np.mean(resid**2)))
        x_hi = float(np.max(xm))
        if imp == 0 or x_hi < stroke - stroke_tol_m - 0.3 * float(np.max(np.abs(np.diff(xm)))):
            first_err = first_err or SelfCalError(
                "friction",
                f"{name} never reached the open stop (fitted reach {x_hi * 1e3:.3f} mm of {stroke * 1e3:.3f} mm): "
                f"friction stalls it and the scale is not anchored",
            )
            continue
        if rms > max_residual_sd * sigma:
            first_err = first_err or SelfCalError(
                "friction",
                f"{name} does not fit the spring-mass ODE: inductance residual {rms * 1e6:.3f} uH RMS, "
                f"{rms / sigma:.1f} times the estimate scatter (too much friction, or a stuck mover)",
            )
            continue
        first_err = None
        break
    if first_err is not None:
        raise first_err
    return FlightFit(
        float(fl.release_current_a),
        float(theta[0]),
        float(theta[1]),
        float(theta[2]) + prior.stroke_min_m,
        float(theta[3]),
        float(theta[4]),
        float(theta[6]),
        c,
        st.t + t[s0],
        st.lh,
        cur[s0:s1],
        xm + prior.stroke_min_m,
        resid,
        sigma,
        (float(np.min(xm)) + prior.stroke_min_m, x_hi + prior.stroke_min_m),
        int(imp),
    )


# ============================================================================ the calibration
def build_selfcal(
    flights: Sequence[Flight],
    contacts: Sequence[StopContact],
    prior: Priors,
    *,
    n_current: int = 17,
    n_inductance: int = 257,
    margin_m: float = 50e-6,
    max_spread_m: float = 60e-6,
) -> SelfCalReport:
    """Fit every flight, check they agree, and build the table ``x(L, |I|)`` (module docstring)."""
    if not flights:
        raise SelfCalError("samples", "no flights recorded")
    if not contacts:
        raise SelfCalError("contact", "no end-stop contact detected")
    l00, kappa = fit_stop_saturation(contacts)
    noise = float(np.median([c.inductance_sd_h for c in contacts]))
    # A flight that cannot be fitted (stalled, disturbed, or a fit that stays well above the
    # scatter: a local minimum of the ODE fit) is dropped, with its reason, as long as another
    # one fits; the refusal is raised when none does. A saturated ADC refuses the whole run.
    kept: list[FlightFit] = []
    dropped: list[str] = []
    first_err: SelfCalError | None = None
    for rec in sorted(flights, key=lambda r: r.release_current_a):
        try:
            kept.append(fit_flight(rec, prior, l00, kappa, noise_h=noise))
        except SelfCalError as err:
            if err.reason == "adc":
                raise
            first_err = first_err or err
            dropped.append(str(err))
    if not kept:
        assert first_err is not None
        raise first_err
    fits = tuple(kept)
    stroke = prior.stroke_max_m - prior.stroke_min_m
    xg = np.linspace(-margin_m, stroke + margin_m, 801)
    # Below the lowest position any flight sampled (the release covers the first few tenths of a
    # millimetre within the first estimates) the curve is an extrapolation pinned only by the
    # anchor L(0) = L00, free to overshoot it: there it is replaced by the quadratic through the
    # anchor that joins the curve at that position with its slope (a line if that quadratic is not
    # monotone), and by that line's continuation beyond the closed stop.
    x_lo = max(0.0, min(f.x_reach_m[0] for f in fits) - prior.stroke_min_m)
    curves = []
    for f in fits:
        lx = f.inductance_at(xg, stroke)
        if x_lo > 0:
            lc = float(f.inductance_at(x_lo, stroke))
            dc = float(
                np.polynomial.chebyshev.chebval(2.0 * x_lo / stroke - 1.0, np.polynomial.chebyshev.chebder(f.curve))
                * 2.0
                / stroke
            )
            b_lin = 2.0 * (lc - l00) / x_lo - dc
            if b_lin * dc > 0:
                c_q = (dc - b_lin) / (2.0 * x_lo)
            else:
                b_lin, c_q = (lc - l00) / x_lo, 0.0
            xb = np.clip(xg, 0.0, None)
            bridge = l00 + b_lin * xb + c_q * xb * xb + b_lin * np.minimum(xg, 0.0)
            lx = np.where(xg < x_lo, bridge, lx)
        dl = np.diff(lx)
        if not (np.all(dl < 0) or np.all(dl > 0)):
            raise SelfCalError(
                "monotone",
                f"the flight at {f.release_current_a * 1e3:.0f} mA gives an L(x) that is not monotone over the "
                f"stroke: no position model can invert it",
            )
        curves.append(lx)  # de-saturated already
    cu = np.array(curves)
    weights = np.array([f.t_s.size for f in fits], dtype=np.float64)
    lu = (weights[:, None] * cu).sum(axis=0) / weights.sum()
    slope = np.gradient(lu, xg)
    # Over the sampled range only (the bridge and the margins are not measurements).
    inside = (xg >= x_lo) & (xg <= stroke)
    dev = np.abs((cu - lu[None, :]) / slope[None, :])[:, inside]
    spread = float(np.max(dev)) if len(fits) > 1 else 0.0
    if spread > max_spread_m:
        raise SelfCalError(
            "spread",
            f"the flights disagree by up to {spread * 1e6:.1f} um after de-saturation "
            f"(bound {max_spread_m * 1e6:.0f} um): the saturation law or the flights are wrong",
        )
    i_max = max([c.current_a for c in contacts] + [f.release_current_a for f in fits])
    order = np.argsort(lu)  # increasing L (L falls with x)
    curve = DesaturatedCurve(
        tuple(lu[order]), tuple(xg[order] + prior.stroke_min_m), kappa, i_max, n_current, n_inductance
    )
    model = curve.table()
    return SelfCalReport(
        fits,
        tuple(contacts),
        l00,
        kappa,
        xg + prior.stroke_min_m,
        lu,
        spread,
        float(np.average([f.omega_rad_s for f in fits], weights=weights)),
        float(np.average([f.x0_m for f in fits], weights=weights)),
        float(np.average([f.friction_m for f in fits], weights=weights)),
        model,
        tuple(dropped),
        curve,
    )
