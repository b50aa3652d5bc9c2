"""Position from inductance, and the force law: the models a calibration holds.

:mod:`.inductance` yields per-window inductance; this module maps it to mover position
and supplies the derivative ``dL/dx`` that the force law needs (:mod:`.observer`). A board
is known to the service only through its INFO record (:meth:`Calibration.from_info`,
the paper's quadratic) or through a calibration file (:mod:`.calfile`), which may instead
hold a table ``x(L, I_dc)`` for a coil whose incremental inductance at the carrier falls
with DC current (saturation), or a surface from a positioner calibration. The functions
that fit these models to measured points are in :mod:`.fit`; nothing here imports scipy.

Position models (all return NaN and an out-of-range flag outside their calibrated
range, never a clipped, valid-looking number):

* :class:`QuadraticCalibration`, the paper's Eq. 20 in SI units: ``x = a L**2 + b L + c``
  on ``[l_min_h, l_max_h]``. Differentiating, ``dx/dL = 2 a L + b``, so
  ``dL/dx = 1 / (2 a L + b)``. Eliminating ``L`` with the root of ``a L**2 + b L + (c - x) = 0``
  on the calibrated branch, ``2 a L + b = s sqrt(b**2 - 4 a (c - x))`` with
  ``s = sign(2 a L + b)`` on that branch, so ``dL/dx = s / sqrt(b**2 - 4 a (c - x))``; the
  paper's Eq. 21 is the case ``s = -1`` (L falls as the gap opens).
  Table 1 of the paper (mm, mH): a = 0.0335 mm/mH**2, b = -1.56 mm/mH, c = 17.8 mm, i.e.
  a = 0.0335e-3 m / (1e-3 H)**2 = 33.5 m/H**2, b = -1.56 m/H, c = 0.0178 m.
* :class:`SurfaceCalibration`: ``x(L, |I|)`` and ``L(x, |I|)`` as 2-D polynomials over the
  whole stroke and current range, from a positioner calibration (``solenoid-calibrate
  --positioner``); its force law is in closed form, so the compiled Kalman filter uses it.
  Its numba kernels are in :mod:`._surface_kernel`, imported on their first use, so that this
  module costs no numba (the service on the compiled chain never needs it);
  :mod:`..runtime.kernels` compiles them off the critical path.
* :class:`TableCalibration`: ``x`` on a grid of ``(|I_dc|, L)``, bilinear interpolation;
  ``dL/dx`` at ``(x, I)`` by inverting the interpolated row at that current and
  interpolating the row's (second-order, central) ``dx/dL``.

The force law is the paper's Eq. 2, ``F_mag = (alpha/2) |dL/dx| I**2``, with the spring
``F_spr = k (x0 - x)`` (Eq. 3); :class:`Calibration` holds these constants and
evaluates them.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import CalibrationError
from ._jit import compiled_ready
from .inductance import ALPHA_COPPER_PER_K

if TYPE_CHECKING:  # the record's type only: the codec (cantools, python-can) is the runtime's
    from solenoid_protocol.codec import InfoCalibration

# INFO page CALIBRATION's cal_model for the quadratic (PROTOCOL.md); tests/architecture holds it
# equal to solenoid_protocol.codec.CAL_MODEL_QUADRATIC, so the DBC side stays the source.
CAL_MODEL_QUADRATIC = 1

__all__ = [
    "PositionEstimate",
    "QuadraticCalibration",
    "TableCalibration",
    "SurfaceCalibration",
    "DesaturatedCurve",
    "PositionModel",
    "Calibration",
]


@dataclass(frozen=True)
class PositionEstimate:
    """Position with its validity and the force law's ``dL/dx`` (arrays, same shape).

    Attributes
    ----------
    position_m : ndarray
        Position (m); NaN where not ``in_range``.
    in_range : ndarray of bool
        The inductance (and current) lie inside the calibrated range.
    dl_dx_h_per_m : ndarray
        ``dL/dx`` at that position and current (H/m); NaN where not ``in_range``.
    """

    position_m: np.ndarray
    in_range: np.ndarray
    dl_dx_h_per_m: np.ndarray


def _finite_number(owner: str, name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise CalibrationError(f"{owner}.{name}: expected a number, got {value!r}", key=name)
    v = float(value)
    if not math.isfinite(v):
        raise CalibrationError(f"{owner}.{name}: must be finite, got {v!r}", key=name)
    return v


# ----------------------------------------------------------------------------- quadratic
@dataclass(frozen=True)
class QuadraticCalibration:
    """Paper Eq. 20 in SI: ``x = a L**2 + b L + c`` for ``l_min_h <= L <= l_max_h``.

    Parameters
    ----------
    a_m_per_h2 : float
        ``a`` (m/H**2).
    b_m_per_h : float
        ``b`` (m/H).
    c_m : float
        ``c`` (m).
    l_min_h, l_max_h : float
        Calibrated inductance range (H); ``x(L)`` must be strictly monotonic on it.

    Raises
    ------
    CalibrationError
        Non-finite coefficient, empty range, or the parabola's vertex inside the range.
    """

    a_m_per_h2: float
    b_m_per_h: float
    c_m: float
    l_min_h: float
    l_max_h: float
    kind = "quadratic"

    def __post_init__(self) -> None:
        owner = "QuadraticCalibration"
        for f in fields(self):
            object.__setattr__(self, f.name, _finite_number(owner, f.name, getattr(self, f.name)))
        if not 0 < self.l_min_h < self.l_max_h:
            raise CalibrationError(
                f"{owner}: need 0 < l_min_h < l_max_h, got l_min_h = {self.l_min_h!r}, l_max_h = {self.l_max_h!r}",
                key="l_min_h",
            )
        s_lo = 2 * self.a_m_per_h2 * self.l_min_h + self.b_m_per_h
        s_hi = 2 * self.a_m_per_h2 * self.l_max_h + self.b_m_per_h
        if s_lo == 0 or s_hi == 0 or (s_lo > 0) != (s_hi > 0):
            raise CalibrationError(
                f"{owner}: x(L) is not monotonic on [l_min_h, l_max_h] = [{self.l_min_h!r}, {self.l_max_h!r}] H "
                f"(dx/dL = 2aL + b is {s_lo!r} .. {s_hi!r} m/H; vertex at L = "
                f"{-self.b_m_per_h / (2 * self.a_m_per_h2) if self.a_m_per_h2 else float('inf')!r} H)",
                key="l_max_h",
            )
        object.__setattr__(self, "_sign", 1.0 if s_lo > 0 else -1.0)
        x_a = self._x(self.l_min_h)
        x_b = self._x(self.l_max_h)
        object.__setattr__(self, "_x_range", (min(x_a, x_b), max(x_a, x_b)))

    def _x(self, inductance_h):
        return (self.a_m_per_h2 * inductance_h + self.b_m_per_h) * inductance_h + self.c_m

    def in_range(self, inductance_h, i_dc_a=None) -> np.ndarray:
        """``l_min_h <= L <= l_max_h`` (bool array; NaN is out of range). ``i_dc_a`` is ignored."""
        lh = np.asarray(inductance_h, dtype=np.float64)
        return (lh >= self.l_min_h) & (lh <= self.l_max_h)

    def position_m(self, inductance_h, i_dc_a=None, *, extrapolate: bool = False) -> np.ndarray:
        """Position (m) from inductance (H); NaN outside ``[l_min_h, l_max_h]`` unless ``extrapolate``."""
        lh = np.asarray(inductance_h, dtype=np.float64)
        x = self._x(lh)
        return x if extrapolate else np.where(self.in_range(lh), x, np.nan)

    def position_range_m(self, i_dc_a=None) -> tuple[float, float]:
        """``(x_min, x_max)`` (m) covered by the calibrated inductance range."""
        return self._x_range

    def dl_dx_h_per_m(self, position_m, i_dc_a=None) -> np.ndarray:
        """``dL/dx = s / sqrt(b**2 - 4 a (c - x))`` (H/m) (Eq. 21 generalised); NaN outside the range."""
        x = np.asarray(position_m, dtype=np.float64)
        lo, hi = self._x_range
        ok = (x >= lo) & (x <= hi)
        disc = self.b_m_per_h**2 - 4.0 * self.a_m_per_h2 * (self.c_m - x)
        with np.errstate(invalid="ignore", divide="ignore"):
            d = self._sign / np.sqrt(np.where(ok, disc, np.nan))
        return d

    def dl_dx_at_inductance_h_per_m(self, inductance_h) -> np.ndarray:
        """``dL/dx = 1 / (2 a L + b)`` (H/m) at inductance ``L`` (H); NaN outside the range."""
        lh = np.asarray(inductance_h, dtype=np.float64)
        with np.errstate(divide="ignore"):  # 2aL + b = 0 only off the range (the vertex)
            return np.where(self.in_range(lh), 1.0 / (2.0 * self.a_m_per_h2 * lh + self.b_m_per_h), np.nan)

    def inductance_h_at(self, position_m, i_dc_a=None) -> np.ndarray:
        """Inverse of :meth:`position_m`: inductance (H) at position (m); NaN outside the range."""
        x = np.asarray(position_m, dtype=np.float64)
        lo, hi = self._x_range
        ok = (x >= lo) & (x <= hi)
        a, b, c, s = self.a_m_per_h2, self.b_m_per_h, self.c_m, self._sign
        with np.errstate(invalid="ignore", divide="ignore"):
            root = s * np.sqrt(np.where(ok, b * b - 4.0 * a * (c - x), np.nan))
            if s == math.copysign(1.0, b):
                lh = 2.0 * (x - c) / (b + root)  # no cancellation: b and root share a sign
            else:
                lh = (root - b) / (2.0 * a)
        return np.where(ok, lh, np.nan)

    def evaluate(self, inductance_h, i_dc_a=None) -> PositionEstimate:
        """Position, range flag and ``dL/dx`` from inductance in one call."""
        lh = np.asarray(inductance_h, dtype=np.float64)
        ok = (lh >= self.l_min_h) & (lh <= self.l_max_h)
        x = np.where(ok, self._x(lh), np.nan)
        with np.errstate(divide="ignore"):  # 2aL + b = 0 only off the range (the vertex)
            dldx = np.where(ok, 1.0 / (2.0 * self.a_m_per_h2 * lh + self.b_m_per_h), np.nan)
        return PositionEstimate(x, ok, dldx)


# ----------------------------------------------------------------------------- table
def _check_grid(name: str, g) -> np.ndarray:
    arr = np.asarray(g, dtype=np.float64)
    if arr.ndim != 1 or arr.size < 2:
        raise CalibrationError(
            f"TableCalibration.{name}: need a 1-D grid of at least 2 values, got shape {arr.shape}", key=name
        )
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"TableCalibration.{name}: grid values must be finite", key=name)
    if not np.all(np.diff(arr) > 0):
        raise CalibrationError(f"TableCalibration.{name}: grid must be strictly increasing", key=name)
    return arr


class TableCalibration:
    """Position on a grid of DC current and inductance, ``x(L, |I_dc|)``.

    Parameters
    ----------
    inductance_h : array_like, shape (n_l,)
        Inductance grid (H), strictly increasing.
    current_a : array_like, shape (n_i,)
        DC current grid (A), strictly increasing, >= 0. Queries use ``|I_dc|`` (the
        saturation of a plain iron circuit does not depend on the current's sign).
    position_m : array_like, shape (n_i, n_l)
        ``position_m[j, k]`` is ``x`` at ``current_a[j]``, ``inductance_h[k]`` (m). NaN
        marks cells outside the calibrated region; in each row the finite values must be
        contiguous (at least 2) and strictly monotonic, all rows in the same direction.

    Attributes
    ----------
    inductance_h, current_a : ndarray
        The grids (read-only).
    position_m_table : ndarray
        The table (read-only); :meth:`position_m` is the interpolating method.

    Notes
    -----
    Interpolation is bilinear (linear in ``|I|`` between rows, then linear in ``L``);
    a cell touching a NaN corner is out of range. ``dL/dx`` at ``(x, I)``: the two rows
    around ``|I|`` are interpolated into one row ``x_I(L)``, ``x`` is located in it (the
    exact inverse of :meth:`position_m` at that current), and ``dx/dL`` is interpolated
    from the rows' second-order central differences, so the force law varies
    continuously with ``x`` instead of jumping at grid lines.

    Linear interpolation errs by at most ``(1/8) |d2x/ds2| ds**2`` along each axis ``s``.
    Along ``I`` the curvature of a saturating coil is large (``x`` depends on ``I**2``):
    for the test coil (L falling 36 % at 0.3 A) a 0.1 A current grid errs by ~75 um,
    a 25 mA grid by ~5 um. Make the current grid fine where the coil saturates.
    """

    kind = "table"
    __slots__ = ("inductance_h", "current_a", "position_m_table", "_grad", "_direction")
    # Set once in __init__ through object.__setattr__ (the instance is immutable); declared for the type checker.
    inductance_h: np.ndarray
    current_a: np.ndarray
    position_m_table: np.ndarray
    _grad: np.ndarray
    _direction: float

    def __setattr__(self, name, value):
        raise AttributeError(f"TableCalibration is immutable (cannot set {name!r})")

    def __init__(self, inductance_h, current_a, position_m):
        lg = _check_grid("inductance_h", inductance_h)
        ig = _check_grid("current_a", current_a)
        if ig[0] < 0:
            raise CalibrationError(
                f"TableCalibration.current_a: currents are magnitudes |I_dc| >= 0, got {ig[0]!r}", key="current_a"
            )
        pos = np.asarray(position_m, dtype=np.float64)
        if pos.shape != (ig.size, lg.size):
            raise CalibrationError(
                f"TableCalibration.position_m: expected shape (len(current_a), "
                f"len(inductance_h)) = {(ig.size, lg.size)}, got {pos.shape}",
                key="position_m",
            )
        if np.any(np.isinf(pos)):
            raise CalibrationError(
                "TableCalibration.position_m: infinite values (use nan outside the calibrated region)", key="position_m"
            )
        direction = 0.0
        grad = np.full(pos.shape, np.nan)
        for j, row in enumerate(pos):
            fin = np.flatnonzero(np.isfinite(row))
            if fin.size < 2 or fin[-1] - fin[0] + 1 != fin.size:
                raise CalibrationError(
                    f"TableCalibration.position_m: row {j} (current_a = {ig[j]!r}) needs at "
                    f"least 2 finite values, contiguous",
                    key="position_m",
                )
            seg = row[fin[0] : fin[-1] + 1]
            d = np.diff(seg)
            sgn = 1.0 if d[0] > 0 else -1.0
            if not np.all(d * sgn > 0) or (direction and sgn != direction):
                raise CalibrationError(
                    f"TableCalibration.position_m: row {j} (current_a = {ig[j]!r}) is not "
                    f"strictly monotonic in inductance_h, in the same direction as the "
                    f"other rows",
                    key="position_m",
                )
            direction = sgn
            lseg = lg[fin[0] : fin[-1] + 1]
            grad[j, fin[0] : fin[-1] + 1] = (
                np.gradient(seg, lseg, edge_order=2) if seg.size >= 3 else np.full(2, d[0] / (lseg[1] - lseg[0]))
            )
        for arr in (lg, ig, pos, grad):
            arr.setflags(write=False)
        object.__setattr__(self, "inductance_h", lg)
        object.__setattr__(self, "current_a", ig)
        object.__setattr__(self, "position_m_table", pos)
        object.__setattr__(self, "_grad", grad)
        object.__setattr__(self, "_direction", direction)

    def __repr__(self) -> str:
        return (
            f"TableCalibration(inductance_h=[{self.inductance_h[0]:.6g}..{self.inductance_h[-1]:.6g}] "
            f"x{self.inductance_h.size}, current_a=[{self.current_a[0]:.6g}..{self.current_a[-1]:.6g}] "
            f"x{self.current_a.size})"
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, TableCalibration):
            return NotImplemented
        return (
            np.array_equal(self.inductance_h, other.inductance_h)
            and np.array_equal(self.current_a, other.current_a)
            and np.array_equal(self.position_m_table, other.position_m_table, equal_nan=True)
        )

    # -- interpolation helpers
    @staticmethod
    def _locate(grid: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Segment index, fraction in it, and inside-the-grid mask (NaN -> outside)."""
        ok = (q >= grid[0]) & (q <= grid[-1])
        j = np.clip(np.searchsorted(grid, np.where(ok, q, grid[0]), side="right") - 1, 0, grid.size - 2)
        frac = (np.where(ok, q, grid[0]) - grid[j]) / (grid[j + 1] - grid[j])
        return j, frac, ok

    @staticmethod
    def _lerp(a: np.ndarray, b: np.ndarray, frac: np.ndarray) -> np.ndarray:
        # Exactly ``a`` at frac == 0 and ``b`` at frac == 1, even when the other end is NaN.
        with np.errstate(invalid="ignore"):
            mid = a + frac * (b - a)
        return np.where(frac == 0, a, np.where(frac == 1, b, mid))

    def _rows(self, i_dc_a, shape) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cur = np.abs(np.broadcast_to(np.asarray(0.0 if i_dc_a is None else i_dc_a, dtype=np.float64), shape))
        j, f, ok = self._locate(self.current_a, cur.ravel())
        f = f[:, None]
        rows = self._lerp(self.position_m_table[j], self.position_m_table[j + 1], f)
        grads = self._lerp(self._grad[j], self._grad[j + 1], f)
        rows[~ok] = np.nan
        grads[~ok] = np.nan
        return rows, grads, ok

    # -- public API (same as QuadraticCalibration)
    def position_m(self, inductance_h, i_dc_a=None) -> np.ndarray:
        """Position (m) at inductance (H) and DC current (A); NaN outside the table."""
        lh = np.asarray(inductance_h, dtype=np.float64)
        shape = np.broadcast_shapes(lh.shape, np.shape(0.0 if i_dc_a is None else i_dc_a))
        lq = np.broadcast_to(lh, shape).ravel()
        rows, _, _ = self._rows(i_dc_a, shape)
        k, f, ok = self._locate(self.inductance_h, lq)
        n = np.arange(lq.size)
        x = self._lerp(rows[n, k], rows[n, k + 1], f)
        return np.where(ok, x, np.nan).reshape(shape)

    def in_range(self, inductance_h, i_dc_a=None) -> np.ndarray:
        """Inside the calibrated region (bool)."""
        return np.isfinite(self.position_m(inductance_h, i_dc_a))

    def position_range_m(self, i_dc_a=None) -> tuple[np.ndarray, np.ndarray]:
        """``(x_min, x_max)`` (m) of the calibrated region at DC current ``i_dc_a`` (A)."""
        shape = np.shape(0.0 if i_dc_a is None else i_dc_a)
        rows, _, _ = self._rows(i_dc_a, shape)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows (current off the grid)
            lo, hi = np.nanmin(rows, axis=1), np.nanmax(rows, axis=1)
        if shape == ():
            return float(lo[0]), float(hi[0])
        return lo.reshape(shape), hi.reshape(shape)

    def _invert(self, position_m, i_dc_a):
        x = np.asarray(position_m, dtype=np.float64)
        shape = np.broadcast_shapes(x.shape, np.shape(0.0 if i_dc_a is None else i_dc_a))
        xq = np.broadcast_to(x, shape).ravel()[:, None]
        rows, grads, _ = self._rows(i_dc_a, shape)
        if self._direction < 0:  # make rows increasing in x
            rows, grads, lgrid = rows[:, ::-1], grads[:, ::-1], self.inductance_h[::-1]
        else:
            lgrid = self.inductance_h
        x0, x1 = rows[:, :-1], rows[:, 1:]
        with np.errstate(invalid="ignore"):
            seg = (x0 <= xq) & (xq <= x1)
        found = seg.any(axis=1)
        k = np.argmax(seg, axis=1)
        n = np.arange(k.size)
        xa, xb = x0[n, k], x1[n, k]
        f = (xq[:, 0] - xa) / (xb - xa)
        lh = lgrid[k] + f * (lgrid[k + 1] - lgrid[k])
        dxdl = self._lerp(grads[n, k], grads[n, k + 1], f)
        lh = np.where(found, lh, np.nan).reshape(shape)
        dxdl = np.where(found, dxdl, np.nan).reshape(shape)
        return lh, dxdl

    def inductance_h_at(self, position_m, i_dc_a=None) -> np.ndarray:
        """Inductance (H) at position (m) and current (A): inverse of :meth:`position_m`; NaN outside."""
        return self._invert(position_m, i_dc_a)[0]

    def dl_dx_h_per_m(self, position_m, i_dc_a=None) -> np.ndarray:
        """``dL/dx`` (H/m) at ``(x, |I_dc|)``: ``1 / (dx/dL)``; NaN outside the table."""
        _, dxdl = self._invert(position_m, i_dc_a)
        with np.errstate(divide="ignore"):
            return 1.0 / dxdl

    def evaluate(self, inductance_h, i_dc_a=None) -> PositionEstimate:
        """Position, range flag and ``dL/dx`` from inductance and current in one call."""
        lh = np.asarray(inductance_h, dtype=np.float64)
        shape = np.broadcast_shapes(lh.shape, np.shape(0.0 if i_dc_a is None else i_dc_a))
        lq = np.broadcast_to(lh, shape).ravel()
        rows, grads, _ = self._rows(i_dc_a, shape)
        k, f, ok = self._locate(self.inductance_h, lq)
        n = np.arange(lq.size)
        x = np.where(ok, self._lerp(rows[n, k], rows[n, k + 1], f), np.nan)
        dxdl = self._lerp(grads[n, k], grads[n, k + 1], f)
        good = np.isfinite(x)
        with np.errstate(divide="ignore", invalid="ignore"):
            dldx = np.where(good, 1.0 / dxdl, np.nan)
        return PositionEstimate(x.reshape(shape), good.reshape(shape), dldx.reshape(shape))


# ----------------------------------------------------------------------------- curve
@dataclass(frozen=True)
class DesaturatedCurve:
    """A coil whose saturation scales its inductance: ``L(x, I) = L_u(x) / (1 + kappa I**2)``.

    Then ``x(L, I) = x_u(L (1 + kappa I**2))``: one curve ``x_u`` of the de-saturated inductance
    ``L_u`` and one number ``kappa``. It is what ``solenoid-calibrate --self`` measures
    (:mod:`.selfcal`: the flights give ``L_u(x)``, the closed stop ``kappa``) and what a board's
    curve record holds (PROTOCOL.md 4.8). The service runs on its expansion, :meth:`table`.

    Parameters
    ----------
    inductance_h : sequence of float
        Knots of ``L_u`` (H), strictly increasing, at least 2.
    position_m : sequence of float
        ``x`` at each knot (m), strictly monotonic; linear in between. The curve may run past the
        stops (:meth:`table` keeps a mover resting on a stop in range).
    saturation_per_a2 : float
        ``kappa`` (1/A**2), >= 0.
    current_max_a : float
        Largest ``|I_dc|`` the curve was calibrated to (A), > 0.
    n_current, n_inductance : int
        The expansion's grid (:meth:`table`): currents ``0 .. current_max_a`` and inductances over
        the rows' whole range, evenly spaced.
    """

    inductance_h: tuple[float, ...]
    position_m: tuple[float, ...]
    saturation_per_a2: float
    current_max_a: float
    n_current: int = 17
    n_inductance: int = 257

    def __post_init__(self) -> None:
        lh = np.asarray(self.inductance_h, dtype=np.float64)
        xs = np.asarray(self.position_m, dtype=np.float64)
        if lh.ndim != 1 or lh.shape != xs.shape or lh.size < 2:
            raise CalibrationError("DesaturatedCurve: need as many positions as inductances, at least 2")
        if not (np.all(np.isfinite(lh)) and np.all(np.isfinite(xs))):
            raise CalibrationError("DesaturatedCurve: knots must be finite")
        if not np.all(np.diff(lh) > 0):
            raise CalibrationError("DesaturatedCurve.inductance_h: must be strictly increasing", key="inductance_h")
        d = np.diff(xs)
        if not (np.all(d > 0) or np.all(d < 0)):
            raise CalibrationError("DesaturatedCurve.position_m: must be strictly monotonic in L", key="position_m")
        k, imax = float(self.saturation_per_a2), float(self.current_max_a)
        if not (math.isfinite(k) and k >= 0):
            raise CalibrationError(f"DesaturatedCurve.saturation_per_a2: must be >= 0, got {k!r}")
        if not (math.isfinite(imax) and imax > 0):
            raise CalibrationError(f"DesaturatedCurve.current_max_a: must be > 0, got {imax!r}")
        if int(self.n_current) < 2 or int(self.n_inductance) < 2:
            raise CalibrationError("DesaturatedCurve: the expansion needs at least 2 x 2 points")
        object.__setattr__(self, "inductance_h", tuple(float(v) for v in lh))
        object.__setattr__(self, "position_m", tuple(float(v) for v in xs))
        object.__setattr__(self, "saturation_per_a2", k)
        object.__setattr__(self, "current_max_a", imax)
        object.__setattr__(self, "n_current", int(self.n_current))
        object.__setattr__(self, "n_inductance", int(self.n_inductance))

    def table(self) -> TableCalibration:
        """The curve on a grid, ``x(L, |I|)`` (:class:`TableCalibration`).

        Row ``j`` (current ``I_j``) is the curve at ``L = L_u / (1 + kappa I_j**2)``, linearly
        interpolated onto the inductance grid where the row reaches. The row's first finite cell
        can lie up to one grid step inside the curve's end, and at the open end, where ``|dL/dx|``
        is smallest, one step is tens of um of ``x`` (~70 um, TAU0730): a mover resting on the
        open stop read OUT_OF_RANGE there, against PROTOCOL.md section 6. So one more cell on each
        end, on the end segment's line, makes every row reach as far as the curve does.
        """
        lu = np.asarray(self.inductance_h)
        xo = np.asarray(self.position_m)
        igrid = np.linspace(0.0, self.current_max_a, self.n_current)
        rows_l = lu[None, :] / (1.0 + self.saturation_per_a2 * igrid[:, None] ** 2)
        lgrid = np.linspace(float(rows_l.min()), float(rows_l.max()), self.n_inductance)
        table = np.full((igrid.size, lgrid.size), np.nan)
        for j in range(igrid.size):
            rl = rows_l[j]
            inside = (lgrid >= rl[0]) & (lgrid <= rl[-1])
            table[j, inside] = np.interp(lgrid[inside], rl, xo)
            k = np.flatnonzero(inside)
            if k.size:
                lo, hi = int(k[0]) - 1, int(k[-1]) + 1
                if lo >= 0:
                    table[j, lo] = xo[0] + (xo[1] - xo[0]) / (rl[1] - rl[0]) * (lgrid[lo] - rl[0])
                if hi < lgrid.size:
                    table[j, hi] = xo[-1] + (xo[-1] - xo[-2]) / (rl[-1] - rl[-2]) * (lgrid[hi] - rl[-1])
        return TableCalibration(lgrid, igrid, table)

    def matches(self, table: TableCalibration, tol_m: float = 1e-12) -> bool:
        """Is ``table`` this curve's expansion (same grid, same NaN cells, positions within ``tol_m``)?"""
        mine = self.table()
        a, b = mine.position_m_table, np.asarray(table.position_m_table)
        if a.shape != b.shape or not np.array_equal(np.isnan(a), np.isnan(b)):
            return False
        ok = np.isfinite(a)
        grids = np.allclose(mine.inductance_h, table.inductance_h, rtol=0, atol=1e-15) and np.allclose(
            mine.current_a, table.current_a, rtol=0, atol=1e-15
        )
        return bool(grids and np.all(np.abs(a[ok] - b[ok]) <= tol_m))


# ----------------------------------------------------------------------------- surface
def _horner2_np(coef: np.ndarray, s: np.ndarray, u: np.ndarray) -> np.ndarray:
    """:func:`._surface_kernel._horner2` on arrays, in the same order of operations (so equal to it to rounding): the
    path used while the service's kernels compile in the background (:mod:`._jit`)."""
    n_p, n_q = coef.shape
    acc = np.zeros(np.broadcast_shapes(np.shape(s), np.shape(u)))
    for p in range(n_p - 1, -1, -1):
        col = np.zeros_like(acc)
        for q in range(n_q - 1, -1, -1):
            col = col * u + coef[p, q]
        acc = acc * s + col
    return acc


def _poly2(coef: np.ndarray, s, u) -> np.ndarray:
    """``sum_{p, q} coef[p, q] s**p u**q`` for broadcastable ``s``, ``u`` (compiled: the pipeline calls
    this once per frame, where numpy's per-operation overhead would dominate a handful of values)."""
    sb, ub = np.broadcast_arrays(np.asarray(s, dtype=np.float64), np.asarray(u, dtype=np.float64))
    if not compiled_ready():
        return _horner2_np(coef, sb, ub)
    from ._surface_kernel import poly2_flat  # numba: imported on the first compiled call only

    out = np.empty(sb.shape)
    # copies: writable and contiguous whatever came in (one compiled specialisation)
    poly2_flat(coef, np.array(sb, dtype=np.float64).ravel(), np.array(ub, dtype=np.float64).ravel(), out.reshape(-1))
    return out


def _poly2_ds(coef: np.ndarray, order: int = 1) -> np.ndarray:
    """Coefficients of ``d^order/ds^order`` of :func:`_poly2`'s polynomial."""
    c = coef
    for _ in range(order):
        if c.shape[0] == 1:
            return np.zeros((1, coef.shape[1]))
        c = c[1:] * np.arange(1, c.shape[0])[:, None]
    return c


class SurfaceCalibration:
    """Position over the whole stroke and current range: ``x(L, |I|)`` and ``L(x, |I|)`` as 2-D polynomials.

    The model a positioner calibration produces (``solenoid-calibrate --positioner``): the mover
    is moved across the stroke by an external stage while the DC current is held at several
    levels, so position and current vary independently and the carrier inductance's fall with
    current (saturation) is measured at every position, not only on the DC-equilibrium path.

    With normalised variables ``l = (L - l_center_h) / l_scale_h``, ``s = (x - x_center_m) /
    x_scale_m`` and ``u = (I / i_scale_a)**2`` (saturation is even in the current)::

        x(L, I) = sum_{p, q} position_coef[p, q] l**p u**q          (m)
        L(x, I) = sum_{p, q} inductance_coef[p, q] s**p u**q        (H)

    The first gives the position estimate; the second, fitted to the same points, gives the
    force law's ``dL/dx = dL/ds / x_scale_m`` and ``d2L/dx2`` in closed form at any ``(x, I)``
    (polynomial derivatives: cheap enough for the compiled Kalman step, unlike a table's
    inversion). For the simulated DS-05A degrees (5, 2) and (6, 2) leave ~0.1 um RMS of model
    error over 0.1-4.9 mm and 0-0.25 A, where the paper's quadratic leaves tens of um.

    Valid region: ``|I| <= i_max_a`` and ``x_min_m <= x <= x_max_m`` (the calibrated box; a
    polynomial is not trusted outside the data). Construction checks that the two polynomials
    are inverse to each other on that box within ``consistency_tol_m`` and that ``L(x)`` is
    strictly monotonic there, so a bad fit cannot load.
    """

    kind = "surface"
    _SCALARS = ("l_center_h", "l_scale_h", "x_center_m", "x_scale_m", "i_scale_a", "i_max_a", "x_min_m", "x_max_m")
    __slots__ = _SCALARS + ("position_coef", "inductance_coef", "_dl1", "_dl2", "_sign", "_consts")
    # Set once in __init__ through object.__setattr__ (the instance is immutable); declared for the type checker.
    l_center_h: float
    l_scale_h: float
    x_center_m: float
    x_scale_m: float
    i_scale_a: float
    i_max_a: float
    x_min_m: float
    x_max_m: float
    position_coef: np.ndarray
    inductance_coef: np.ndarray
    _dl1: np.ndarray
    _dl2: np.ndarray
    _sign: float
    _consts: np.ndarray

    def __setattr__(self, name, value):
        raise AttributeError(f"SurfaceCalibration is immutable (cannot set {name!r})")

    def __init__(
        self,
        *,
        l_center_h,
        l_scale_h,
        x_center_m,
        x_scale_m,
        i_scale_a,
        i_max_a,
        x_min_m,
        x_max_m,
        position_coef,
        inductance_coef,
        consistency_tol_m: float = 20e-6,
    ):
        owner = "SurfaceCalibration"
        vals = dict(
            l_center_h=l_center_h,
            l_scale_h=l_scale_h,
            x_center_m=x_center_m,
            x_scale_m=x_scale_m,
            i_scale_a=i_scale_a,
            i_max_a=i_max_a,
            x_min_m=x_min_m,
            x_max_m=x_max_m,
        )
        for name, v in vals.items():
            object.__setattr__(self, name, _finite_number(owner, name, v))
        for name in ("l_scale_h", "x_scale_m", "i_scale_a"):
            if not getattr(self, name) > 0:
                raise CalibrationError(f"{owner}.{name}: must be > 0, got {getattr(self, name)!r}", key=name)
        if not self.i_max_a >= 0:
            raise CalibrationError(f"{owner}.i_max_a: must be >= 0, got {self.i_max_a!r}", key="i_max_a")
        if not self.x_min_m < self.x_max_m:
            raise CalibrationError(
                f"{owner}: need x_min_m < x_max_m, got {self.x_min_m!r} >= {self.x_max_m!r}", key="x_min_m"
            )
        for name, c in (("position_coef", position_coef), ("inductance_coef", inductance_coef)):
            try:
                arr = np.array(c, dtype=np.float64)
            except (TypeError, ValueError) as err:
                raise CalibrationError(
                    f"{owner}.{name}: expected a rectangular array of numbers ({err})", key=name
                ) from None
            if arr.ndim != 2 or arr.shape[0] < 2 or arr.shape[1] < 1:
                raise CalibrationError(
                    f"{owner}.{name}: expected shape (degree + 1 >= 2, current degree + 1 >= 1), got {arr.shape}",
                    key=name,
                )
            if not np.all(np.isfinite(arr)):
                raise CalibrationError(f"{owner}.{name}: all coefficients must be finite", key=name)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        dl1, dl2 = _poly2_ds(self.inductance_coef, 1), _poly2_ds(self.inductance_coef, 2)
        for arr in (dl1, dl2):
            arr.setflags(write=False)
        object.__setattr__(self, "_dl1", dl1)
        object.__setattr__(self, "_dl2", dl2)
        consts = np.array(
            [
                self.l_center_h,
                self.l_scale_h,
                self.x_center_m,
                self.x_scale_m,
                self.i_scale_a,
                self.i_max_a,
                self.x_min_m,
                self.x_max_m,
            ]
        )
        consts.setflags(write=False)
        object.__setattr__(self, "_consts", consts)
        # Check on the calibrated box: L(x) strictly monotonic, and x(L(x)) = x.
        xg, ig = np.meshgrid(np.linspace(self.x_min_m, self.x_max_m, 61), np.linspace(0.0, self.i_max_a, 7))
        slope = self._dl_dx_raw(xg, ig)
        if not (np.all(slope > 0) or np.all(slope < 0)):
            raise CalibrationError(
                f"{owner}.inductance_coef: L(x) is not strictly monotonic on [x_min_m, x_max_m] x [0, i_max_a]",
                key="inductance_coef",
            )
        object.__setattr__(self, "_sign", 1.0 if slope.flat[0] > 0 else -1.0)
        err = np.max(np.abs(self._x_raw(self._l_raw(xg, ig), ig) - xg))
        if not err <= consistency_tol_m:
            raise CalibrationError(
                f"{owner}: position_coef and inductance_coef are not inverse to each other "
                f"on the calibrated box (worst |x(L(x)) - x| = {err * 1e6:.1f} um > "
                f"{consistency_tol_m * 1e6:.1f} um)",
                key="position_coef",
            )

    def __repr__(self) -> str:
        return (
            f"SurfaceCalibration(x=[{self.x_min_m * 1e3:.3f}..{self.x_max_m * 1e3:.3f}] mm, "
            f"|I|<={self.i_max_a:.4g} A, degrees {self.position_coef.shape[0] - 1}/"
            f"{self.position_coef.shape[1] - 1} and {self.inductance_coef.shape[0] - 1}/"
            f"{self.inductance_coef.shape[1] - 1})"
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SurfaceCalibration):
            return NotImplemented
        return (
            all(getattr(self, k) == getattr(other, k) for k in self._SCALARS)
            and np.array_equal(self.position_coef, other.position_coef)
            and np.array_equal(self.inductance_coef, other.inductance_coef)
        )

    # -- raw polynomials (no range check)
    def _u(self, i_dc_a):
        return (np.asarray(0.0 if i_dc_a is None else i_dc_a, dtype=np.float64) / self.i_scale_a) ** 2

    def _x_raw(self, inductance_h, i_dc_a):
        lh = np.asarray(inductance_h, dtype=np.float64)
        return _poly2(self.position_coef, (lh - self.l_center_h) / self.l_scale_h, self._u(i_dc_a))

    def _l_raw(self, position_m, i_dc_a):
        x = np.asarray(position_m, dtype=np.float64)
        return _poly2(self.inductance_coef, (x - self.x_center_m) / self.x_scale_m, self._u(i_dc_a))

    def _dl_dx_raw(self, position_m, i_dc_a):
        x = np.asarray(position_m, dtype=np.float64)
        return _poly2(self._dl1, (x - self.x_center_m) / self.x_scale_m, self._u(i_dc_a)) / self.x_scale_m

    def d2l_dx2_raw(self, position_m, i_dc_a):
        """``d2L/dx2`` (H/m**2) at ``(x, I)``, no range check (for the force law's stiffness)."""
        x = np.asarray(position_m, dtype=np.float64)
        return _poly2(self._dl2, (x - self.x_center_m) / self.x_scale_m, self._u(i_dc_a)) / self.x_scale_m**2

    def _inside(self, position_m, i_dc_a):
        x = np.asarray(position_m, dtype=np.float64)
        cur = np.abs(np.asarray(0.0 if i_dc_a is None else i_dc_a, dtype=np.float64))
        with np.errstate(invalid="ignore"):
            return (x >= self.x_min_m) & (x <= self.x_max_m) & (cur <= self.i_max_a)

    # -- public API (same as QuadraticCalibration)
    def position_m(self, inductance_h, i_dc_a=None) -> np.ndarray:
        """Position (m) at inductance (H) and DC current (A); NaN outside the calibrated box."""
        x = self._x_raw(inductance_h, i_dc_a)
        return np.where(self._inside(x, i_dc_a), x, np.nan)

    def in_range(self, inductance_h, i_dc_a=None) -> np.ndarray:
        return np.isfinite(self.position_m(inductance_h, i_dc_a))

    def position_range_m(self, i_dc_a=None) -> tuple[float, float]:
        """``(x_min_m, x_max_m)``: the box is the same at every current up to ``i_max_a``."""
        return self.x_min_m, self.x_max_m

    def inductance_h_at(self, position_m, i_dc_a=None) -> np.ndarray:
        lh = self._l_raw(position_m, i_dc_a)
        return np.where(self._inside(position_m, i_dc_a), lh, np.nan)

    def dl_dx_h_per_m(self, position_m, i_dc_a=None) -> np.ndarray:
        """``dL/dx`` (H/m) at ``(x, |I_dc|)`` from ``L(x, I)``; NaN outside the box."""
        d = self._dl_dx_raw(position_m, i_dc_a)
        return np.where(self._inside(position_m, i_dc_a), d, np.nan)

    def evaluate(self, inductance_h, i_dc_a=None) -> PositionEstimate:
        """Position, range flag and ``dL/dx`` from inductance and current in one call (compiled, or numpy
        while the service's kernels are not ready)."""
        lh, cur = np.broadcast_arrays(
            np.asarray(inductance_h, dtype=np.float64), np.asarray(0.0 if i_dc_a is None else i_dc_a, dtype=np.float64)
        )
        shape = lh.shape
        lh, cur = np.array(lh, dtype=np.float64).ravel(), np.array(cur, dtype=np.float64).ravel()
        if compiled_ready():
            from ._surface_kernel import surface_evaluate  # numba: imported on the first compiled call only

            x, ok, d = np.empty(lh.size), np.empty(lh.size, dtype=np.bool_), np.empty(lh.size)
            surface_evaluate(self.position_coef, self._dl1, lh, cur, self._consts, x, ok, d)
        else:
            x, ok, d = self._evaluate_np(lh, cur)
        return PositionEstimate(x.reshape(shape), ok.reshape(shape), d.reshape(shape))

    def _evaluate_np(self, lh: np.ndarray, cur: np.ndarray):
        """:func:`._surface_kernel.surface_evaluate` in numpy, operation for operation (while the kernels compile)."""
        k = self._consts
        u = (cur / k[4]) ** 2
        x = _horner2_np(self.position_coef, (lh - k[0]) / k[1], u)
        with np.errstate(invalid="ignore"):
            ok = (k[6] <= x) & (x <= k[7]) & (np.abs(cur) <= k[5])  # False for NaN
            d = _horner2_np(self._dl1, (x - k[2]) / k[3], u) / k[3]
        return np.where(ok, x, np.nan), ok, np.where(ok, d, np.nan)


PositionModel = QuadraticCalibration | TableCalibration | SurfaceCalibration


# ----------------------------------------------------------------------------- record
@dataclass(frozen=True)
class Calibration:
    """Everything the service knows about one actuator: position model and force law.

    Parameters
    ----------
    position : QuadraticCalibration, TableCalibration or SurfaceCalibration
        Inductance -> position model.
    alpha : float
        The paper's adjustment coefficient in ``F_mag = (alpha/2) |dL/dx| I**2`` (Eq. 2).
    spring_k_n_per_m : float
        Spring constant ``k`` (N/m).
    mass_kg : float
        Mover mass ``m`` (kg).
    x0_m : float
        Spring equilibrium with gravity at ``I_dc = 0`` (m), the ``x0`` of Eq. 3.
    r_nominal_ohm : float
        Coil resistance at ``r_reference_c`` (ohm).
    r_reference_c : float
        Reference temperature of ``r_nominal_ohm`` (degC).
    stroke_min_m, stroke_max_m : float
        Mechanical stroke (m).
    cal_frequency_hz : float
        Carrier frequency at which the position model was measured (Hz); the inductance
        measured at another frequency differs (eddy currents), so the pipeline should
        flag a carrier that does not match.
    temp_coefficient_per_k : float, optional
        Temperature coefficient of the coil resistance (1/K), copper by default.
    description : str, optional
        Free text (where the calibration came from).
    damping_n_s_per_m : float, optional
        Viscous damping ``c`` of the mover (N s/m), ``F_damp = c dx/dt`` against the motion:
        ``m ddx = k (x0 - x) - c dx/dt - F_mag - F_ext``. INFO carries none; a self-calibration
        identifies it from the ring-down (``c = 2 zeta omega m``). 0 (the default) is the model
        without damping; the observers then attribute the damping force to ``F_ext``.
    desaturated : DesaturatedCurve, optional
        The curve a table ``position`` is the expansion of (a self-calibration's): a board can
        store it as it is (PROTOCOL.md 4.8, curve record). ``position`` must then be exactly
        ``desaturated.table()``.
    """

    position: PositionModel
    alpha: float
    spring_k_n_per_m: float
    mass_kg: float
    x0_m: float
    r_nominal_ohm: float
    r_reference_c: float
    stroke_min_m: float
    stroke_max_m: float
    cal_frequency_hz: float
    temp_coefficient_per_k: float = ALPHA_COPPER_PER_K
    description: str = ""
    damping_n_s_per_m: float = 0.0
    desaturated: DesaturatedCurve | None = None

    _NUMERIC = (
        "alpha",
        "spring_k_n_per_m",
        "mass_kg",
        "x0_m",
        "r_nominal_ohm",
        "r_reference_c",
        "stroke_min_m",
        "stroke_max_m",
        "cal_frequency_hz",
        "temp_coefficient_per_k",
        "damping_n_s_per_m",
    )
    _POSITIVE = ("alpha", "spring_k_n_per_m", "mass_kg", "r_nominal_ohm", "cal_frequency_hz", "temp_coefficient_per_k")

    def __post_init__(self) -> None:
        if not isinstance(self.position, (QuadraticCalibration, TableCalibration, SurfaceCalibration)):
            raise CalibrationError(
                f"Calibration.position: expected a QuadraticCalibration, TableCalibration or "
                f"SurfaceCalibration, "
                f"got {type(self.position).__name__}",
                key="position",
            )
        for name in self._NUMERIC:
            object.__setattr__(self, name, _finite_number("Calibration", name, getattr(self, name)))
        for name in self._POSITIVE:
            if not getattr(self, name) > 0:
                raise CalibrationError(f"Calibration.{name}: must be > 0, got {getattr(self, name)!r}", key=name)
        if not self.damping_n_s_per_m >= 0:
            raise CalibrationError(
                f"Calibration.damping_n_s_per_m: must be >= 0, got {self.damping_n_s_per_m!r}", key="damping_n_s_per_m"
            )
        if not self.stroke_min_m < self.stroke_max_m:
            raise CalibrationError(
                f"Calibration.stroke_min_m: need stroke_min_m < stroke_max_m, got "
                f"{self.stroke_min_m!r} >= {self.stroke_max_m!r}",
                key="stroke_min_m",
            )
        if not isinstance(self.description, str):
            raise CalibrationError("Calibration.description: expected a string", key="description")
        if self.desaturated is not None:
            if not isinstance(self.desaturated, DesaturatedCurve):
                raise CalibrationError("Calibration.desaturated: expected a DesaturatedCurve", key="desaturated")
            if not (isinstance(self.position, TableCalibration) and self.desaturated.matches(self.position)):
                raise CalibrationError(
                    "Calibration.desaturated: the position table is not this curve's expansion (edited by hand?)",
                    key="desaturated",
                )
        if isinstance(self.position, QuadraticCalibration):
            # A curve whose whole valid L range lies off the stroke could never give a position the
            # mover can have: every estimate would be OUT_OF_RANGE. That is a calibration to refuse
            # (with this reason), not one to run on.
            lo, hi = self.position.position_range_m()
            if not (lo < self.stroke_max_m and hi > self.stroke_min_m):
                raise CalibrationError(
                    f"Calibration.position: the inductance range [{self.position.l_min_h!r}, "
                    f"{self.position.l_max_h!r}] H maps to x in [{lo!r}, {hi!r}] m, outside the stroke "
                    f"[{self.stroke_min_m!r}, {self.stroke_max_m!r}] m",
                    key="l_min_h",
                )

    @classmethod
    def from_info(cls, info: InfoCalibration, description: str = "board INFO") -> Calibration:
        """The calibration a board reports in its INFO record (page CALIBRATION).

        Raises
        ------
        CalibrationError
            Unknown ``cal_model`` or invalid values (the message names the INFO field).
        """
        if int(info.cal_model) != CAL_MODEL_QUADRATIC:
            raise CalibrationError(
                f"InfoCalibration.cal_model = {info.cal_model!r}: only {CAL_MODEL_QUADRATIC} (quadratic) is known",
                key="cal_model",
            )
        try:
            pos = QuadraticCalibration(
                info.cal_a_m_per_h2, info.cal_b_m_per_h, info.cal_c_m, info.l_min_h, info.l_max_h
            )
            return cls(
                position=pos,
                alpha=info.alpha,
                spring_k_n_per_m=info.spring_k_n_per_m,
                mass_kg=info.mass_kg,
                x0_m=info.x0_m,
                r_nominal_ohm=info.r_nominal_ohm,
                r_reference_c=info.r_reference_c,
                stroke_min_m=info.stroke_min_m,
                stroke_max_m=info.stroke_max_m,
                cal_frequency_hz=info.cal_frequency_hz,
                description=description,
            )
        except CalibrationError as err:
            info_key = {"a_m_per_h2": "cal_a_m_per_h2", "b_m_per_h": "cal_b_m_per_h", "c_m": "cal_c_m"}.get(
                err.key, err.key
            )
            raise CalibrationError(f"InfoCalibration.{info_key}: {err}", key=info_key) from err

    # -- force law (Eq. 2, Eq. 3)
    def _clipped(self, position_m, i_dc_a):
        lo, hi = self.position.position_range_m(i_dc_a)
        return np.clip(np.asarray(position_m, dtype=np.float64), lo, hi)

    def force_mag_n(self, position_m, i_dc_a) -> np.ndarray:
        """``F_mag = (alpha/2) |dL/dx| I**2`` (N), positive = toward x = 0.

        ``dL/dx`` is evaluated at ``x`` clipped into the calibrated position range at that
        current: beyond the range the force law is held at its edge value. This is a model
        extrapolation for the observer, not a position estimate.
        """
        i = np.asarray(i_dc_a, dtype=np.float64)
        pos = self.position
        if isinstance(pos, SurfaceCalibration):  # a current beyond the box: dL/dx held at i_max_a
            dldx = pos._dl_dx_raw(self._clipped(position_m, i), np.clip(i, -pos.i_max_a, pos.i_max_a))
        else:
            dldx = pos.dl_dx_h_per_m(self._clipped(position_m, i), i)
        return 0.5 * self.alpha * np.abs(dldx) * i * i

    def force_mag_and_stiffness(self, position_m: float, i_dc_a: float) -> tuple[float, float]:
        """Scalar ``(F_mag (N), dF_mag/dx (N/m))`` for the observers' inner loop.

        For the quadratic model, analytically: with ``D = b**2 - 4 a (c - x)``,
        ``|dL/dx| = D**-0.5`` so ``F = (alpha/2) I**2 D**-0.5`` and
        ``dF/dx = -alpha a I**2 D**-1.5`` (zero beyond the range, where the law is held).
        Otherwise by :meth:`force_mag_n` and :meth:`magnetic_stiffness_n_per_m`.
        """
        pos = self.position
        x = float(position_m)
        i = float(i_dc_a)
        if isinstance(pos, QuadraticCalibration):
            lo, hi = pos._x_range
            inside = lo <= x <= hi
            xc = min(max(x, lo), hi)
            d = pos.b_m_per_h**2 - 4.0 * pos.a_m_per_h2 * (pos.c_m - xc)
            if not d > 0:
                return float("nan"), float("nan")
            f = 0.5 * self.alpha * i * i / math.sqrt(d)
            g = -self.alpha * pos.a_m_per_h2 * i * i / (d * math.sqrt(d)) if inside else 0.0
            return f, g
        if isinstance(pos, SurfaceCalibration):
            # |dL/dx| and its derivative from L(x, I) in closed form; the law is held at the box's edge.
            inside = pos.x_min_m <= x <= pos.x_max_m
            xc = min(max(x, pos.x_min_m), pos.x_max_m)
            ic = math.copysign(min(abs(i), pos.i_max_a), i)
            d1 = float(pos._dl_dx_raw(xc, ic))
            f = 0.5 * self.alpha * abs(d1) * i * i
            g = 0.5 * self.alpha * math.copysign(1.0, d1) * float(pos.d2l_dx2_raw(xc, ic)) * i * i if inside else 0.0
            return f, g
        return float(self.force_mag_n(x, i)), float(self.magnetic_stiffness_n_per_m(x, i))

    @property
    def damping_rate_per_s(self) -> float:
        """``c / (2 m)`` (1/s): the decay rate of the free mover's oscillation, ``zeta omega``."""
        return self.damping_n_s_per_m / (2.0 * self.mass_kg)

    def force_spring_n(self, position_m) -> np.ndarray:
        """``F_spr = k (x0 - x)`` (N) (Eq. 3)."""
        return self.spring_k_n_per_m * (self.x0_m - np.asarray(position_m, dtype=np.float64))

    def magnetic_stiffness_n_per_m(self, position_m, i_dc_a, step_m: float = 1e-6) -> np.ndarray:
        """``dF_mag/dx`` (N/m) by a central difference of :meth:`force_mag_n` (zero beyond the range)."""
        x = np.asarray(position_m, dtype=np.float64)
        return (self.force_mag_n(x + step_m, i_dc_a) - self.force_mag_n(x - step_m, i_dc_a)) / (2.0 * step_m)

    def temperature_c(self, r_ohm) -> np.ndarray:
        """Coil temperature (degC) from its DC resistance (ohm)."""
        from .inductance import temperature_from_resistance

        return temperature_from_resistance(r_ohm, self.r_nominal_ohm, self.r_reference_c, self.temp_coefficient_per_k)
