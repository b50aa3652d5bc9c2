"""Fitting the position models and the force law to calibration points (pure functions).

Arrays in, a validated model (:mod:`.models`) or a small result dataclass out; no I/O. The
calibration tool (:mod:`..tools.calibrate`) collects the points and calls these; so does the
bench. Every fit refuses, with a :class:`~..errors.CalibrationError` that says why, input
that cannot determine its model (too few points, no spread in current, a non-monotonic
result), rather than returning a model that would later give valid-looking nonsense.

* :func:`fit_quadratic`: the paper's Eq. 20, ``x = a L**2 + b L + c``, linear least squares.
* :func:`fit_table`: ``x(L, |I|)`` on a grid from scattered points by a 2-D polynomial in
  ``L`` and ``I**2``.
* :func:`fit_surface`: :class:`~.models.SurfaceCalibration` (forward and inverse polynomials)
  from a positioner calibration, with robust rejection of outliers.
* :func:`fit_alpha`: the paper's ``alpha`` (and optionally ``x0``) from the static balance
  ``k (x0 - x) = (alpha/2) |dL/dx| I**2`` (Eqs. 2, 3; their Fig. 5).
* :func:`fit_saturation`, :func:`fit_quadratic_saturating`, :func:`saturation_table`: the
  incremental-inductance saturation model ``L_inc = L0 / (1 + kappa I**2)`` that turns a
  single DC sweep into a table valid off the sweep path.

scipy is imported inside the functions that use it: the service imports :mod:`.models` and
:mod:`.calfile` but never fits, and ``scipy.optimize`` alone costs a noticeable part of its
start-up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import CalibrationError
from .models import Calibration, QuadraticCalibration, SurfaceCalibration, TableCalibration

__all__ = [
    "fit_quadratic",
    "fit_table",
    "SurfaceFit",
    "fit_surface",
    "surface_design",
    "AlphaFit",
    "fit_alpha",
    "SaturationFit",
    "fit_saturation",
    "fit_quadratic_saturating",
    "saturation_table",
    "position_residual_m",
    "inductance_margin_h",
    "sweep_noise_m",
    "SweepSaturation",
    "fit_sweep_saturation",
    "static_balance_residual_n",
    "dc_resistance_ohm",
]


def fit_quadratic(
    inductance_h, position_m, l_min_h: float | None = None, l_max_h: float | None = None
) -> QuadraticCalibration:
    """Least-squares Eq. 20, ``x = a L**2 + b L + c``, from calibration points.

    Parameters
    ----------
    inductance_h, position_m : array_like
        Measured inductance (H) and reference position (m), at least 3 points.
    l_min_h, l_max_h : float, optional
        Valid range (H); default the range of the data (no extrapolation).
    """
    lh = np.asarray(inductance_h, dtype=np.float64).ravel()
    x = np.asarray(position_m, dtype=np.float64).ravel()
    if lh.shape != x.shape or lh.size < 3:
        raise CalibrationError(
            f"fit_quadratic: need >= 3 matching (inductance_h, position_m) points, got {lh.size} and {x.size}"
        )
    ok = np.isfinite(lh) & np.isfinite(x)
    if ok.sum() < 3:
        raise CalibrationError("fit_quadratic: fewer than 3 finite points")
    poly = np.polynomial.Polynomial.fit(lh[ok], x[ok], 2).convert()
    c, b, a = (list(poly.coef) + [0.0, 0.0, 0.0])[:3]
    return QuadraticCalibration(
        a,
        b,
        c,
        float(lh[ok].min()) if l_min_h is None else l_min_h,
        float(lh[ok].max()) if l_max_h is None else l_max_h,
    )


def _finite_points(owner: str, inductance_h, i_dc_a, position_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flat ``(L, |I|, x)`` arrays of the points where all three are finite."""
    lh = np.asarray(inductance_h, dtype=np.float64).ravel()
    cur = np.abs(np.asarray(i_dc_a, dtype=np.float64).ravel())
    x = np.asarray(position_m, dtype=np.float64).ravel()
    if not lh.shape == cur.shape == x.shape:
        raise CalibrationError(f"{owner}: inductance_h, i_dc_a and position_m must have the same length")
    ok = np.isfinite(lh) & np.isfinite(cur) & np.isfinite(x)
    return lh[ok], cur[ok], x[ok]


def fit_table(
    inductance_h,
    i_dc_a,
    position_m,
    *,
    inductance_grid_h=None,
    current_grid_a=None,
    n_inductance: int = 33,
    degree_inductance: int = 3,
    degree_current_sq: int = 2,
) -> TableCalibration:
    """Table ``x(L, |I|)`` from scattered calibration points by a smooth 2-D polynomial.

    The points (e.g. a position sweep at each of several DC currents) are fitted by
    least squares with ``x = sum_{p, q} c_pq Ln**p Un**q`` (``Ln`` the normalised inductance,
    ``Un = I**2 / max(I**2)``, ``p <= degree_inductance``, ``q <= degree_current_sq``):
    saturation depends on ``I**2`` to lowest order, and a low-degree polynomial averages
    the measurement noise instead of interpolating it. The fit is evaluated on the grid;
    cells outside the convex hull of the data (in normalised ``(L, I)``) are NaN.

    Parameters
    ----------
    inductance_h, i_dc_a, position_m : array_like
        Calibration points: inductance (H), DC current (A), reference position (m).
    inductance_grid_h : array_like, optional
        Inductance grid (H); default ``n_inductance`` points spanning the data.
    current_grid_a : array_like, optional
        Current grid (A, >= 0); default the distinct ``|I|`` levels of the data (rounded
        to 0.1 mA) when there are at most 16, else 9 levels spanning them.
    n_inductance : int, optional
    degree_inductance, degree_current_sq : int, optional
        Polynomial degrees in ``L`` and in ``I**2``.

    Raises
    ------
    CalibrationError
        Too few points for the polynomial, or a fitted row that is not monotonic in L.
    """
    from scipy.spatial import Delaunay

    lh, cur, x = _finite_points("fit_table", inductance_h, i_dc_a, position_m)
    n_terms = (degree_inductance + 1) * (degree_current_sq + 1)
    if lh.size < 2 * n_terms:
        raise CalibrationError(
            f"fit_table: need at least {2 * n_terms} finite points for degrees "
            f"({degree_inductance}, {degree_current_sq}), got {lh.size}"
        )
    l_mid, l_half = 0.5 * (lh.max() + lh.min()), 0.5 * (lh.max() - lh.min())
    i_max = cur.max()
    if l_half <= 0:
        raise CalibrationError("fit_table: the inductance data do not span a range")

    def design(lq, iq):
        ln = (lq - l_mid) / l_half
        un = (iq / i_max) ** 2 if i_max > 0 else np.zeros_like(iq)
        return np.stack(
            [ln**p * un**q for p in range(degree_inductance + 1) for q in range(degree_current_sq + 1)], axis=-1
        )

    coef, *_ = np.linalg.lstsq(design(lh, cur), x, rcond=None)
    if inductance_grid_h is None:
        lgrid = np.linspace(lh.min(), lh.max(), int(n_inductance))
    else:
        lgrid = np.asarray(inductance_grid_h, dtype=np.float64)
    if current_grid_a is None:
        levels = np.unique(np.round(cur, 4))
        igrid = levels if levels.size <= 16 else np.linspace(levels.min(), levels.max(), 9)
    else:
        igrid = np.asarray(current_grid_a, dtype=np.float64)
    gi, gl = np.meshgrid(igrid, lgrid, indexing="ij")
    table = design(gl, gi) @ coef
    # Convex hull of the data in normalised coordinates (a small tolerance keeps grid
    # points that lie on the hull's edges).
    span_i = i_max if i_max > 0 else 1.0
    pts = np.column_stack([(lh - l_mid) / l_half, cur / span_i])
    try:
        hull = Delaunay(pts)
        inside = (
            hull.find_simplex(np.column_stack([((gl - l_mid) / l_half).ravel(), (gi / span_i).ravel()]), tol=1e-9) >= 0
        )
    except Exception as err:  # degenerate (e.g. one current level): fall back to the L span
        if igrid.size < 2:
            raise CalibrationError("fit_table: need data at two or more current levels") from err
        raise CalibrationError(f"fit_table: cannot triangulate the calibration points: {err}") from err
    table = np.where(inside.reshape(table.shape), table, np.nan)
    return TableCalibration(lgrid, igrid, table)


@dataclass(frozen=True)
class SurfaceFit:
    """Result of :func:`fit_surface`: the model and how well it fits its points."""

    model: SurfaceCalibration
    residual_rms_m: float
    residual_max_m: float
    inverse_residual_rms_m: float
    n_points: int
    n_rejected: int


def surface_design(s: np.ndarray, u: np.ndarray, deg_s: int, deg_u: int) -> np.ndarray:
    """Design matrix of ``sum_{p <= deg_s, q <= deg_u} c_pq s**p u**q``: column ``p (deg_u + 1) + q``
    is ``s**p u**q`` (the order :class:`~.models.SurfaceCalibration`'s coefficients reshape to)."""
    return np.stack([s**p * u**q for p in range(deg_s + 1) for q in range(deg_u + 1)], axis=-1)


def fit_surface(
    inductance_h,
    i_dc_a,
    position_m,
    *,
    degree_inductance: int = 5,
    degree_position: int = 6,
    degree_current_sq: int = 2,
    reject_sigma: float = 4.0,
    iterations: int = 3,
    x_range_m: tuple[float, float] | None = None,
    i_max_a: float | None = None,
) -> SurfaceFit:
    """:class:`SurfaceCalibration` from scattered ``(L, I_dc, x)`` points (a positioner calibration).

    Both polynomials are fitted by linear least squares in the normalised variables (see
    :class:`SurfaceCalibration`); points further than ``reject_sigma`` robust standard deviations
    (1.4826 MAD of the position residual) from the fit are dropped and the fit repeated, so a few
    windows hit by a transient do not bend the surface. The box is the data's: positions
    ``[min x, max x]`` (or ``x_range_m``) and currents up to the largest ``|I|`` (plus 2 % and
    1 mA, the current loop's ripple around its top level).

    Raises
    ------
    CalibrationError
        Too few points, fewer distinct current levels than the current degree needs, or a
        fitted pair that is not monotonic or not mutually inverse on the box.
    """
    lh, cur, x = _finite_points("fit_surface", inductance_h, i_dc_a, position_m)
    n_terms = (max(degree_inductance, degree_position) + 1) * (degree_current_sq + 1)
    if lh.size < 4 * n_terms:
        raise CalibrationError(f"fit_surface: need at least {4 * n_terms} finite points, got {lh.size}")
    levels = np.unique(np.round(cur, 3))
    if levels.size < degree_current_sq + 1:
        raise CalibrationError(
            f"fit_surface: the points hold {levels.size} distinct current level(s) "
            f"({', '.join(f'{v * 1e3:.0f} mA' for v in levels)}); a current degree of "
            f"{degree_current_sq} needs at least {degree_current_sq + 1}"
        )
    l_c, l_s = 0.5 * (lh.max() + lh.min()), 0.5 * (lh.max() - lh.min())
    x_c, x_s = 0.5 * (x.max() + x.min()), 0.5 * (x.max() - x.min())
    i_s = float(cur.max())
    if not (l_s > 0 and x_s > 0 and i_s > 0):
        raise CalibrationError("fit_surface: the points do not span a range of inductance, position and current")
    u = (cur / i_s) ** 2
    a_fwd = surface_design((lh - l_c) / l_s, u, degree_inductance, degree_current_sq)
    a_inv = surface_design((x - x_c) / x_s, u, degree_position, degree_current_sq)
    keep = np.ones(x.size, dtype=bool)
    for _ in range(max(1, int(iterations))):
        c_fwd, *_ = np.linalg.lstsq(a_fwd[keep], x[keep], rcond=None)
        r = a_fwd @ c_fwd - x
        sigma = 1.4826 * np.median(np.abs(r[keep] - np.median(r[keep])))
        new_keep = np.abs(r) <= reject_sigma * max(sigma, 1e-9)
        if np.array_equal(new_keep, keep) or new_keep.sum() < 4 * n_terms:
            break
        keep = new_keep
    c_fwd, *_ = np.linalg.lstsq(a_fwd[keep], x[keep], rcond=None)
    c_inv, *_ = np.linalg.lstsq(a_inv[keep], lh[keep], rcond=None)
    r = (a_fwd @ c_fwd - x)[keep]
    lo, hi = (float(x[keep].min()), float(x[keep].max())) if x_range_m is None else map(float, x_range_m)
    model = SurfaceCalibration(
        l_center_h=l_c,
        l_scale_h=l_s,
        x_center_m=x_c,
        x_scale_m=x_s,
        i_scale_a=i_s,
        i_max_a=float(i_s * 1.02 + 1e-3) if i_max_a is None else float(i_max_a),
        x_min_m=lo,
        x_max_m=hi,
        position_coef=c_fwd.reshape(degree_inductance + 1, degree_current_sq + 1),
        inductance_coef=c_inv.reshape(degree_position + 1, degree_current_sq + 1),
    )
    # The inverse's residual in position units: L error divided by the local slope.
    l_err = (a_inv @ c_inv - lh)[keep]
    slope = model._dl_dx_raw(x[keep], cur[keep])
    inv_rms = float(np.sqrt(np.mean((l_err / slope) ** 2)))
    return SurfaceFit(
        model, float(np.sqrt(np.mean(r**2))), float(np.max(np.abs(r))), inv_rms, int(keep.sum()), int((~keep).sum())
    )


@dataclass(frozen=True)
class AlphaFit:
    """Result of :func:`fit_alpha`: ``alpha``, ``x0_m`` (fitted or given), RMS force residual (N)."""

    alpha: float
    x0_m: float
    residual_rms_n: float
    n_points: int


def fit_alpha(i_dc_a, position_m, model, spring_k_n_per_m: float, x0_m: float, *, fit_x0: bool = False) -> AlphaFit:
    """The paper's ``alpha`` from a static sweep: ``k (x0 - x) = (alpha/2) |dL/dx| I**2``.

    Each point is a mover at rest (no external force, ``m ddx = 0``) at position ``x``
    under DC current ``I``; the spring balances the magnetic force (their Fig. 5).
    Solved with :func:`scipy.optimize.least_squares` (robust to adding ``x0`` as an
    unknown with ``fit_x0``).

    Parameters
    ----------
    i_dc_a, position_m : array_like
        DC current (A) and measured rest position (m) of each point.
    model : QuadraticCalibration, TableCalibration, SurfaceCalibration or Calibration
        Supplies ``dL/dx`` (H/m).
    spring_k_n_per_m : float
        Spring constant (N/m).
    x0_m : float
        Rest position at zero current (m); the starting value when ``fit_x0``.
    fit_x0 : bool, optional
        Also fit ``x0``.
    """
    from scipy.optimize import least_squares

    pos_model = model.position if isinstance(model, Calibration) else model
    i = np.asarray(i_dc_a, dtype=np.float64).ravel()
    x = np.asarray(position_m, dtype=np.float64).ravel()
    if i.shape != x.shape:
        raise CalibrationError("fit_alpha: i_dc_a and position_m must have the same length")
    g = 0.5 * np.abs(pos_model.dl_dx_h_per_m(x, i)) * i * i  # F_mag per unit alpha (N)
    ok = np.isfinite(g) & np.isfinite(x)
    need = 3 if fit_x0 else 2
    if ok.sum() < need or not np.any(g[ok] > 0):
        raise CalibrationError(
            f"fit_alpha: need at least {need} points inside the calibrated range with "
            f"non-zero current, got {int(ok.sum())}"
        )
    g, x = g[ok], x[ok]
    k = float(spring_k_n_per_m)
    alpha0 = float(np.dot(g, k * (x0_m - x)) / np.dot(g, g))

    if fit_x0:

        def resid(p):
            return k * (p[1] - x) - p[0] * g

        sol = least_squares(resid, x0=[alpha0, float(x0_m)], x_scale=[max(abs(alpha0), 1.0), 1e-3])
        alpha, x0 = float(sol.x[0]), float(sol.x[1])
    else:

        def resid(p):
            return k * (x0_m - x) - p[0] * g

        sol = least_squares(resid, x0=[alpha0])
        alpha, x0 = float(sol.x[0]), float(x0_m)
    r = k * (x0 - x) - alpha * g
    return AlphaFit(alpha, x0, float(np.sqrt(np.mean(r * r))), int(ok.sum()))


# ----------------------------------------------------------------------------- saturation
# A DC sweep moves the mover along one path in (L, I_dc): every current has its own rest
# position, so a general table x(L, I) cannot be fitted from it (the 2-D polynomial of
# :func:`fit_table` is undetermined off the path). A saturating iron circuit, however, lowers
# the incremental inductance by a factor that depends on the current and, to lowest order,
# not on the gap: with the magnetisation curve i = lam (1 + (lam/I_s)**2) the incremental
# inductance is L(x) / (1 + 3 (lam/I_s)**2) ~ L(x) / (1 + kappa I**2), kappa = 3 / I_s**2.
# That one constant is measurable where the position is fixed (the mover held on its end
# stop while the current changes), and it turns a quadratic in the de-saturated inductance
# L (1 + kappa I**2) into a table x(L, I) valid off the sweep path too.
@dataclass(frozen=True)
class SaturationFit:
    """Incremental-inductance saturation ``L_inc = L0 / (1 + kappa I**2)``.

    Attributes
    ----------
    saturation_per_a2 : float
        ``kappa`` (1/A**2); 0 means no measurable saturation.
    saturation_sd_per_a2 : float
        Its standard error (1/A**2) from the least-squares Jacobian; NaN if not estimable.
    n_points : int
        Points used.
    source : str
        Where it came from (free text, e.g. ``"end stop"``).
    """

    saturation_per_a2: float
    saturation_sd_per_a2: float
    n_points: int
    source: str = ""

    def drop_at(self, current_a: float) -> float:
        """Relative fall of the incremental inductance at ``current_a`` (A): ``1 - 1/(1 + kappa I**2)``."""
        u = self.saturation_per_a2 * float(current_a) ** 2
        return u / (1.0 + u)


def _lsq_sd(sol) -> np.ndarray:
    """Standard errors of a :func:`least_squares` solution (NaN when not estimable)."""
    j = np.asarray(sol.jac, dtype=np.float64)
    dof = j.shape[0] - j.shape[1]
    if dof <= 0:
        return np.full(j.shape[1], np.nan)
    s2 = float(np.sum(sol.fun**2)) / dof
    try:
        cov = np.linalg.inv(j.T @ j) * s2
    except np.linalg.LinAlgError:
        return np.full(j.shape[1], np.nan)
    return np.sqrt(np.abs(np.diag(cov)))


def fit_saturation(i_dc_a, inductance_h, *, source: str = "") -> SaturationFit:
    """``kappa`` from inductance measured at one fixed position and several currents.

    Fits ``L = L0 / (1 + kappa I**2)`` by :func:`scipy.optimize.least_squares`.

    Parameters
    ----------
    i_dc_a, inductance_h : array_like
        DC current (A) and incremental inductance (H) at one mover position, at least
        two distinct ``|I|``.
    source : str, optional
        Stored in the result.

    Raises
    ------
    CalibrationError
        Fewer than two finite points, or all at the same current.
    """
    from scipy.optimize import least_squares

    i = np.abs(np.asarray(i_dc_a, dtype=np.float64).ravel())
    lh = np.asarray(inductance_h, dtype=np.float64).ravel()
    if i.shape != lh.shape:
        raise CalibrationError("fit_saturation: i_dc_a and inductance_h must have the same length")
    ok = np.isfinite(i) & np.isfinite(lh)
    i, lh = i[ok], lh[ok]
    if i.size < 2 or np.ptp(i * i) <= 0:
        raise CalibrationError(
            f"fit_saturation: need points at two or more currents, got {i.size} "
            f"point(s) spanning {np.ptp(i) if i.size else 0.0!r} A"
        )
    u = i * i
    # Linear start: 1/L = (1 + kappa u)/L0 is linear in u.
    slope, icpt = np.polyfit(u, 1.0 / lh, 1)
    l0_start = 1.0 / icpt if icpt > 0 else float(lh.max())
    k_start = slope / icpt if icpt > 0 else 0.0
    u_scale = 1.0 / max(float(u.max()), 1e-12)

    def resid(p):
        return (p[0] / (1.0 + p[1] * u) - lh) / l0_start

    sol = least_squares(resid, x0=[l0_start, k_start], x_scale=[l0_start, u_scale])
    sd = _lsq_sd(sol)
    return SaturationFit(float(sol.x[1]), float(sd[1]), int(i.size), source)


def fit_quadratic_saturating(
    inductance_h, i_dc_a, position_m, *, saturation_per_a2: float | None = None, l_margin_h: float = 0.0
) -> tuple[QuadraticCalibration, SaturationFit]:
    """Eq. 20 in the de-saturated inductance: ``x = a Lu**2 + b Lu + c``, ``Lu = L (1 + kappa I**2)``.

    With ``saturation_per_a2`` given (e.g. from :func:`fit_saturation` at the end stop) only
    ``a, b, c`` are fitted (linear least squares); otherwise ``kappa`` is fitted jointly with
    them by :func:`scipy.optimize.least_squares`. On a single sweep path ``kappa`` is then
    only weakly determined (the quadratic absorbs part of it); its standard error says how
    weakly.

    Parameters
    ----------
    inductance_h, i_dc_a, position_m : array_like
        Calibration points: incremental inductance (H), DC current (A), reference position (m).
    saturation_per_a2 : float, optional
        Known ``kappa`` (1/A**2).
    l_margin_h : float, optional
        The quadratic's valid range is the data's ``Lu`` range widened by this (H) each side.

    Returns
    -------
    quadratic : QuadraticCalibration
        ``x(Lu)`` on the (widened) ``Lu`` range.
    saturation : SaturationFit
    """
    from scipy.optimize import least_squares

    lh = np.asarray(inductance_h, dtype=np.float64).ravel()
    i = np.abs(np.asarray(i_dc_a, dtype=np.float64).ravel())
    x = np.asarray(position_m, dtype=np.float64).ravel()
    if not lh.shape == i.shape == x.shape:
        raise CalibrationError(
            "fit_quadratic_saturating: inductance_h, i_dc_a and position_m must have the same length"
        )
    ok = np.isfinite(lh) & np.isfinite(i) & np.isfinite(x)
    lh, i, x = lh[ok], i[ok], x[ok]
    if saturation_per_a2 is not None:
        kappa = float(saturation_per_a2)
        sat = SaturationFit(kappa, float("nan"), int(lh.size), "given")
    else:
        if lh.size < 5:
            raise CalibrationError(
                f"fit_quadratic_saturating: need >= 5 points to fit kappa with the quadratic, got {lh.size}"
            )
        q0 = fit_quadratic(lh, x)
        l_mid = 0.5 * (lh.min() + lh.max())
        i2_max = max(float(np.max(i * i)), 1e-12)

        # Scaled so that every parameter and the residual (in micrometres) are of order one:
        # least_squares' default tolerances are absolute on the gradient.
        def resid(p):  # p = (a, b, c) at L scaled by l_mid, kappa scaled by 1/i2_max
            lu = lh * (1.0 + p[3] * (i * i) / i2_max) / l_mid
            return ((p[0] * lu + p[1]) * lu + p[2] - x) * 1e6

        p0 = [q0.a_m_per_h2 * l_mid**2, q0.b_m_per_h * l_mid, q0.c_m, 0.0]
        sol = least_squares(resid, x0=p0, x_scale="jac")
        sd = _lsq_sd(sol)
        kappa = float(sol.x[3]) / i2_max
        sat = SaturationFit(kappa, float(sd[3]) / i2_max, int(lh.size), "sweep path (joint fit)")
    lu = lh * (1.0 + kappa * i * i)
    quad = fit_quadratic(lu, x, float(lu.min()) - l_margin_h, float(lu.max()) + l_margin_h)
    return quad, sat


def saturation_table(
    quadratic: QuadraticCalibration,
    saturation_per_a2: float,
    current_max_a: float,
    *,
    n_current: int = 16,
    n_inductance: int = 65,
) -> TableCalibration:
    """Table ``x(L, |I|) = quadratic(L (1 + kappa I**2))`` on ``|I|`` in ``[0, current_max_a]``.

    Cells whose de-saturated inductance falls more than one column outside the quadratic's
    range are NaN, so every row covers (at least) the same position range.

    Parameters
    ----------
    quadratic : QuadraticCalibration
        ``x`` as a function of the de-saturated inductance (from :func:`fit_quadratic_saturating`).
    saturation_per_a2 : float
        ``kappa`` (1/A**2), >= 0.
    current_max_a : float
        Largest calibrated ``|I_dc|`` (A), > 0.
    n_current : int, optional
        Rows (currents from 0 to ``current_max_a``).
    n_inductance : int, optional
        Columns across the zero-current row's range; more below it down to where the top row
        starts.
    """
    kappa = float(saturation_per_a2)
    if not (math.isfinite(kappa) and kappa >= 0):
        raise CalibrationError(f"saturation_table: saturation_per_a2 must be finite and >= 0, got {kappa!r}")
    if not (math.isfinite(current_max_a) and current_max_a > 0):
        raise CalibrationError(f"saturation_table: current_max_a must be > 0, got {current_max_a!r}")
    igrid = np.linspace(0.0, float(current_max_a), int(n_current))
    lo_u, hi_u = quadratic.l_min_h, quadratic.l_max_h
    # Columns on the zero-current row's range exactly (ends included), extended by whole steps
    # down to where the top row starts: a row loses the part of its range in a cell that touches
    # a NaN corner, and at rest (I = 0, the commonest state) that would cost up to a step.
    step = (hi_u - lo_u) / (int(n_inductance) - 1)
    m = int(math.ceil((lo_u - lo_u / (1.0 + kappa * igrid[-1] ** 2)) / step - 1e-9))
    lgrid = lo_u + step * np.arange(-m, int(n_inductance))
    lgrid[-1] = hi_u
    lu = lgrid[None, :] * (1.0 + kappa * igrid[:, None] ** 2)
    # Each row keeps the first grid point beyond either end of its range (the quadratic
    # extrapolated by less than one column), so that a query anywhere in the quadratic's range
    # finds finite corners in both rows around its current, at every current.
    tol = step * (1.0 + kappa * igrid[:, None] ** 2) * (1.0 + 1e-9)
    inside = (lu >= lo_u - tol) & (lu <= hi_u + tol)
    table = np.where(inside, quadratic.position_m(lu, extrapolate=True), np.nan)
    return TableCalibration(lgrid, igrid, table)


# ----------------------------------------------------------------------------- a DC sweep's pieces
# The steps of the calibration tool's sweep fit (:func:`..tools.calibrate.fit_points`), each a pure
# function of the points' arrays so that it can be tested against an analytic answer on its own. The
# tool keeps what is a decision about the procedure (which points are on the end stop, which model to
# write, messages that name its options); the arithmetic is here.
def _rms(a) -> float:
    """RMS of the finite values of ``a`` (NaN when there are none)."""
    a = np.asarray(a, dtype=np.float64)
    a = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(a * a))) if a.size else float("nan")


def position_residual_m(model, inductance_h, i_dc_a, position_m) -> np.ndarray:
    """``r = x_ref - x_model(L, I)`` (m) at each point.

    A :class:`~.models.QuadraticCalibration` is extrapolated beyond its inductance range (its
    curve is defined everywhere, and a residual there is what a comparison wants to see); the
    other models give NaN outside their calibrated region.
    """
    x = np.asarray(position_m, dtype=np.float64)
    if isinstance(model, QuadraticCalibration):
        return x - model.position_m(inductance_h, i_dc_a, extrapolate=True)
    return x - model.position_m(inductance_h, i_dc_a)


def inductance_margin_h(inductance_sd_h, n_sd: float) -> float:
    """``m = n_sd * median(sd_L)`` (H): how far a fitted range extends beyond the extreme points.

    Single estimates at the extreme levels scatter by ``sd_L`` around their mean; without the
    margin about half of them would fall outside the calibrated range. 0 when the median is not
    finite (a point without a standard deviation).
    """
    sd = np.asarray(inductance_sd_h, dtype=np.float64)
    if not np.any(np.isfinite(sd)):
        return 0.0
    m = float(n_sd) * float(np.median(sd))
    return m if math.isfinite(m) else 0.0


def sweep_noise_m(
    quadratic: QuadraticCalibration,
    inductance_h,
    inductance_sd_h,
    n_estimates,
    position_sd_m,
    n_reference,
    *,
    floor_m: float = 0.5e-6,
) -> tuple[float, float]:
    """The points' position noise and a single window's position scatter (m), through Eq. 20.

    A window's inductance scatter ``sd_L`` maps to position through ``|dx/dL| = |2 a L + b|``:
    ``sd_w = |2 a L + b| sd_L``. A point averages ``n_e`` windows and ``n_r`` reference samples,
    so its standard error is ``se = sqrt((sd_w / sqrt(n_e))**2 + (sd_x / sqrt(n_r))**2)``
    (reference samples are correlated, so this is a lower bound; hence ``floor_m``).

    Returns
    -------
    noise_m : float
        ``max(sqrt(mean(se**2)), floor_m)`` over the points whose ``se`` is finite.
    window_sd_m : float
        ``median(sd_w)``: what a user of the calibration sees of one estimate anyway.
    """
    lh = np.asarray(inductance_h, dtype=np.float64)
    lsd = np.asarray(inductance_sd_h, dtype=np.float64)
    n_e = np.maximum(np.asarray(n_estimates, dtype=np.float64), 1.0)
    n_r = np.maximum(np.asarray(n_reference, dtype=np.float64), 1.0)
    sd_w = np.abs(2 * quadratic.a_m_per_h2 * lh + quadratic.b_m_per_h) * lsd
    se = np.sqrt((sd_w / np.sqrt(n_e)) ** 2 + (np.asarray(position_sd_m, dtype=np.float64) / np.sqrt(n_r)) ** 2)
    noise = max(float(np.sqrt(np.nanmean(se**2))), floor_m)  # stays NaN if no se is finite
    return noise, float(np.median(sd_w))


@dataclass(frozen=True)
class SweepSaturation:
    """Result of :func:`fit_sweep_saturation`.

    Attributes
    ----------
    table : TableCalibration or None
        ``x(L, |I|)`` from :func:`saturation_table`; None when it could not be built (``note`` says why).
    quadratic : QuadraticCalibration or None
        ``x`` in the de-saturated inductance ``L (1 + kappa I**2)``.
    saturation : SaturationFit or None
        ``kappa`` as measured (at the end stop, or jointly along the path); may be set with no table.
    residual_m : ndarray or None
        ``x_ref - table(L, I)`` at every point (m).
    rms_m : float
        RMS of ``residual_m`` over the points off the stop (NaN without a table).
    note : str
        Why ``kappa`` was changed or no table was built ("" when neither).
    """

    table: TableCalibration | None
    quadratic: QuadraticCalibration | None
    saturation: SaturationFit | None
    residual_m: np.ndarray | None
    rms_m: float
    note: str


def fit_sweep_saturation(
    inductance_h,
    i_dc_a,
    position_m,
    at_stop,
    *,
    l_margin_h: float,
    min_current_span_a: float,
    current_margin: float = 1.05,
) -> SweepSaturation:
    """The saturation table of a DC sweep: ``x(L, |I|) = q(L (1 + kappa I**2))``.

    ``kappa`` (``L_inc = L0 / (1 + kappa I**2)``) is measured where the position is fixed: at the
    end stop (``at_stop``) when it holds two or more points spanning ``min_current_span_a``
    (:func:`fit_saturation`), and then ``q`` is fitted to the free points with that ``kappa``.
    Otherwise ``kappa`` is fitted jointly with ``q`` along the sweep path
    (:func:`fit_quadratic_saturating`; weakly determined there, its standard error says how
    weakly); a negative ``kappa`` is unphysical (an iron circuit does not gain inductance with
    current) and is replaced by 0. The table (:func:`saturation_table`) covers
    ``|I| <= current_margin * max |I|`` (estimates at the top level scatter around it), and must
    cover every free point.

    A failure is not raised but reported: ``table`` is None and ``note`` says why, since the
    caller may not need the table (the quadratic alone may do).

    Parameters
    ----------
    inductance_h, i_dc_a, position_m : array_like
        All the sweep's points: incremental inductance (H), DC current (A), reference position (m).
    at_stop : array_like of bool
        Points on the end stop (not used for ``q``, only for ``kappa``).
    l_margin_h : float
        Widening of ``q``'s range each side (H), see :func:`inductance_margin_h`.
    min_current_span_a : float
        Current span (A) the stop points need to measure ``kappa``.
    current_margin : float, optional
        The table's top current over the largest measured ``|I|``.
    """
    lh = np.asarray(inductance_h, dtype=np.float64)
    cur = np.asarray(i_dc_a, dtype=np.float64)
    x = np.asarray(position_m, dtype=np.float64)
    finite = np.isfinite(lh) & np.isfinite(cur) & np.isfinite(x)
    stop = np.asarray(at_stop, dtype=bool) & finite
    used = finite & ~stop
    sat = None
    note = ""
    try:
        if stop.sum() >= 2 and np.ptp(np.abs(cur[stop])) >= min_current_span_a:
            sat = fit_saturation(cur[stop], lh[stop], source="end stop (fixed position)")
            kappa = max(sat.saturation_per_a2, 0.0)
            quad, _ = fit_quadratic_saturating(
                lh[used], cur[used], x[used], saturation_per_a2=kappa, l_margin_h=l_margin_h
            )
        else:
            quad, sat = fit_quadratic_saturating(lh[used], cur[used], x[used], l_margin_h=l_margin_h)
            kappa = sat.saturation_per_a2
            if kappa < 0:
                note = f"joint fit gave kappa = {kappa:.3g} 1/A^2 < 0; table built with kappa = 0"
                kappa = 0.0
                quad, _ = fit_quadratic_saturating(
                    lh[used], cur[used], x[used], saturation_per_a2=0.0, l_margin_h=l_margin_h
                )
        i_top = float(np.max(np.abs(cur[finite])))
        table = saturation_table(quad, kappa, current_margin * i_top)
        res = x - table.position_m(lh, cur)
        missing = int(np.sum(~np.isfinite(res[used])))
        if missing:
            raise CalibrationError(f"the table does not cover {missing} of the calibration points")
    except CalibrationError as err:
        return SweepSaturation(None, None, sat, None, float("nan"), f"no table: {err}")
    return SweepSaturation(table, quad, sat, res, _rms(res[used]), note)


def static_balance_residual_n(
    model, i_dc_a, position_m, alpha: float, x0_m: float, spring_k_n_per_m: float
) -> np.ndarray:
    """``r = k (x0 - x) - (alpha/2) |dL/dx| I**2`` (N): the static balance's misfit at each point.

    Zero at a mover at rest under DC current ``I`` with no external force (Eqs. 2, 3 with
    ``m ddx = 0``); what :func:`fit_alpha` minimises. NaN where ``model`` gives no ``dL/dx``.
    ``model`` is a position model (or a :class:`~.models.Calibration`, whose model is used).
    """
    pos_model = model.position if isinstance(model, Calibration) else model
    i = np.asarray(i_dc_a, dtype=np.float64)
    x = np.asarray(position_m, dtype=np.float64)
    g = 0.5 * np.abs(pos_model.dl_dx_h_per_m(x, i)) * i * i
    return float(spring_k_n_per_m) * (float(x0_m) - x) - float(alpha) * g


def dc_resistance_ohm(current_a, voltage_v, valid, *, min_current_a: float) -> tuple[float, int] | None:
    """``R = V_dc / I_dc`` (ohm) at the first valid point with ``|I_dc| >= min_current_a``, and its index.

    The first such level of a sweep is taken because the coil is then still at the temperature it
    started at (the calibration states that temperature beside ``R``); below ``min_current_a`` the
    ratio is dominated by offsets. None when no point qualifies (or its voltage is not finite).
    """
    i = np.asarray(current_a, dtype=np.float64)
    v = np.asarray(voltage_v, dtype=np.float64)
    ok = np.asarray(valid, dtype=bool) & (np.abs(i) >= min_current_a) & np.isfinite(v)
    idx = np.flatnonzero(ok)
    if not idx.size:
        return None
    j = int(idx[0])
    return float(v[j] / i[j]), j
