"""Resample any table ``x(L, I)`` onto one a board's calibration record holds (PROTOCOL.md 4.8).

A board stores at most ``max_n_i`` currents x ``max_n_l`` inductances (8 x 32), every cell
finite, every position inside ``[stroke_min_m, stroke_max_m]`` and every row *strictly*
monotonic in ``L`` (``solenoid_protocol.calrecord.check_record``, which the simulated firmware
applies as it is). ``solenoid-calibrate --self`` writes 17 x 257 cells, NaN where a row leaves
the region it measured, and positions a little past both stops (it extrapolates the flights to
the stops). :func:`board_sized` turns such a table into a storable one:

1. *Fill.* Each row's NaN cells are extended linearly in ``L`` from the row's two end cells
   (the row's own slope at that end). The cells are past a stop in practice, so step 2 makes
   them the stop; they are outside the original's valid domain and do not count in the error.
2. *Clamp.* The reference is the filled table clipped into the stroke: a position past a stop
   counts as that stop, where the mover is. A row then has a plateau at a stop (``x = 0`` at
   high ``L``, the closed stop) and a kink where it meets it.
3. *Pick knots.* ``L`` knots from the original's inductance grid and currents from its current
   grid (both ends of each axis included, the record's full 8 x 32). First greedily: add the knot
   (an ``L`` or an ``I``, whichever lowers the maximum interpolation error more) at the grid
   point of the largest error, until the record is full. Then a coordinate descent: each inner
   knot moved to the grid point within 4 of it that lowers that error (its maximum, then its sum
   of squares) most, for up to 3 rounds. Both steps score a knot set by interpolating the
   reference's own values at the knots: cheap (no fit), so they can try hundreds of sets.
4. *Fit the cells.* With the knots fixed, the stored table's value at any point is a fixed
   linear combination of its cells: bilinear weights ``w(L, I)``, the tensor product of the two
   axes' linear-interpolation weights. So ``e = W c - x_ref`` at sample points is linear in the
   cells ``c``, and every rule of the record is a linear constraint on them: the box
   ``lo <= c <= hi`` (bounds), strict monotonicity ``c[j, k+1] - c[j, k] <= -step_m`` (rows
   falling with ``L``; the other sign for rising rows). The cells are the solution of two linear
   programmes (``scipy.optimize.linprog``, HiGHS, in um so its 1e-7 tolerance is 0.1 pm):

   a. *minimax*: minimise ``t`` subject to ``-t <= (W c - x_ref)_s <= t`` at every sample ``s``
      and the record's rules. The gate (``--store-max-resample-error-um``) is on the largest
      error, so that is what this minimises, not the RMS; and bounds plus monotonicity are
      plain linear constraints here, with no reparametrisation needed.
   b. *mean error*: among the cells whose largest error is within 2 % of stage a's, minimise
      the weighted mean absolute error (residual variables ``r_s >= |e_s|``, again an LP).
      Stage a alone leaves every sample below the worst one free anywhere within ``t``; stage b
      pulls the bulk of the table onto the reference (the bench's static RMS is what a user sees).

   Samples: the points of the 4x finer grid where the original is valid, which is where the
   error is measured. In a cell the clamp does not cut, both tables are bilinear (the stored
   knots are on the original's grid lines), so their difference peaks at the cell's corners and
   the original's grid points stand for the cell (weight 16, the fine points it holds); a cut
   cell is sampled at all its fine points. Grid points outside the valid domain (filled) get
   weight 1e-3 in stage b: they only pin cells no data reach.

   The step margin: the tilt of the old plateau handling becomes the monotonicity margin
   ``step_m`` (10 nm), which stays well above an f32's resolution at 5 mm (0.47 nm), so rows stay
   strictly monotonic once the record rounds them; the fit accounts for the margin's cost.

What limits the error on a real ``--self`` table is the kink at each stop: the row meets the
stop at an ``L`` that moves with the current, and a tensor grid with shared ``L`` knots cannot put
a knot on every row's kink. On a DS-05A table, stage a alone, measured at the original's grid
points, still errs by 12.7 um with all 257 inductances kept and the best of four 8-current
choices tried (15.2 um with the greedy's), at those kinks.

The error reported (:attr:`BoardTable.max_error_m`) is the largest ``|stored - clip(original)|``
over the 4x finer grid inside the original's valid domain (its finite cells), the stored table
as the record holds it (f32). A table already storable as it is (small enough, finite, inside
the stroke, strictly monotonic) is returned unchanged.

A self-calibration's table is the expansion of a de-saturated curve and ``kappa``
(:class:`~.models.DesaturatedCurve`); such a table is stored as a *curve record* instead
(:func:`board_curve`): up to 128 of the curve's own knots, which hold it to well under a
micrometre where the 8 x 32 table errs by 12-20 um at the stops' kinks.

Pure: numpy and scipy; the record's limits are parameters (this layer does not import the protocol).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linprog

from ..errors import CalibrationError
from .models import DesaturatedCurve, TableCalibration

__all__ = ["BoardTable", "BoardCurve", "board_sized", "board_curve", "DEFAULT_STEP_M"]

#: The strict-monotonicity margin between neighbouring cells of a row (m): module docstring, step 4.
DEFAULT_STEP_M = 10e-9


@dataclass(frozen=True)
class BoardTable:
    """The storable table and what resampling did to it."""

    table: TableCalibration
    from_shape: tuple[int, int]  # (n_i, n_l) of the original
    to_shape: tuple[int, int]  # (n_i, n_l) stored
    max_error_m: float  # largest |stored - clip(original)| over the original's valid domain
    rms_error_m: float  # its RMS over the same points
    clamped_cells: int  # cells of the (filled) original grid moved into the stroke
    filled_cells: int  # NaN cells of the original grid filled
    unchanged: bool  # the original was storable as it is

    def summary(self) -> str:
        if self.unchanged:
            return f"table {self.to_shape[0]} x {self.to_shape[1]} (currents x inductances) stored as it is"
        return (
            f"table resampled for the board from {self.from_shape[0]} x {self.from_shape[1]} to "
            f"{self.to_shape[0]} x {self.to_shape[1]} (currents x inductances); {self.filled_cells} "
            f"NaN cells filled, {self.clamped_cells} cells clamped into the stroke; largest position "
            f"difference over the original's valid domain {self.max_error_m * 1e6:.2f} um (RMS "
            f"{self.rms_error_m * 1e6:.2f} um)"
        )


def _f32(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def _storable(t: TableCalibration, lo: float, hi: float, max_n_i: int, max_n_l: int) -> bool:
    """What the record's check would say of ``t`` as it is (after the f32 rounding)."""
    pos = _f32(t.position_m_table)
    if t.current_a.size > max_n_i or t.inductance_h.size > max_n_l or not np.all(np.isfinite(pos)):
        return False
    if np.any(pos < float(np.float32(lo))) or np.any(pos > float(np.float32(hi))):
        return False
    d = np.diff(pos, axis=1)
    axes_ok = np.all(np.diff(_f32(t.inductance_h)) > 0) and np.all(np.diff(_f32(t.current_a)) > 0)
    return bool(axes_ok and (np.all(d > 0) or np.all(d < 0)))


def _fill_rows(lg: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, int]:
    """Each row's NaN cells extended linearly from its end cells (finite cells are contiguous)."""
    out = pos.copy()
    filled = 0
    for row in out:
        fin = np.flatnonzero(np.isfinite(row))
        a, b = fin[0], fin[-1]
        if a > 0:
            slope = (row[a + 1] - row[a]) / (lg[a + 1] - lg[a])
            row[:a] = row[a] + slope * (lg[:a] - lg[a])
            filled += a
        if b < row.size - 1:
            slope = (row[b] - row[b - 1]) / (lg[b] - lg[b - 1])
            row[b + 1 :] = row[b] + slope * (lg[b + 1 :] - lg[b])
            filled += row.size - 1 - b
    return out, filled


def _reconstruct(full: np.ndarray, lg: np.ndarray, ig: np.ndarray, li: list[int], ii: list[int]) -> np.ndarray:
    """The table on knots ``(ii, li)``, bilinearly interpolated back onto the full grid."""
    li_s, ii_s = sorted(li), sorted(ii)
    sub = full[np.ix_(ii_s, li_s)]
    along_l = np.array([np.interp(lg, lg[li_s], r) for r in sub])  # (len(ii), n_l)
    return np.array([np.interp(ig, ig[ii_s], col) for col in along_l.T]).T  # (n_i, n_l)


def _pick_knots(
    full: np.ndarray, ref: np.ndarray, valid: np.ndarray, lg: np.ndarray, ig: np.ndarray, max_n_i: int, max_n_l: int
) -> tuple[list[int], list[int]]:
    li = sorted({0, lg.size - 1})
    ii = sorted({0, ig.size - 1})

    def max_err(li_, ii_) -> tuple[float, int, int]:
        e = np.where(valid, np.abs(_reconstruct(full, lg, ig, li_, ii_) - ref), 0.0)
        j, k = np.unravel_index(int(np.argmax(e)), e.shape)
        return float(e[j, k]), int(j), int(k)

    err, j, k = max_err(li, ii)
    while err > 0:
        tries = []
        if len(li) < min(max_n_l, lg.size):
            cand = k if k not in li else _worst_missing(full, ref, valid, lg, ig, li, ii, axis=1)
            if cand is not None:
                tries.append((max_err(sorted(li + [cand]), ii), "l", cand))
        if len(ii) < min(max_n_i, ig.size):
            cand = j if j not in ii else _worst_missing(full, ref, valid, lg, ig, li, ii, axis=0)
            if cand is not None:
                tries.append((max_err(li, sorted(ii + [cand])), "i", cand))
        if not tries:
            break
        (err, j, k), axis, cand = min(tries, key=lambda t: t[0][0])
        if axis == "l":
            li = sorted(li + [cand])
        else:
            ii = sorted(ii + [cand])
    return li, ii


def _worst_missing(full, ref, valid, lg, ig, li, ii, axis: int) -> int | None:
    """The grid index along ``axis`` (not yet a knot) whose row (axis 0) or column (1) errs most."""
    e = np.where(valid, np.abs(_reconstruct(full, lg, ig, li, ii) - ref), 0.0).max(axis=1 - axis)
    taken = ii if axis == 0 else li
    e[list(taken)] = -1.0
    best = int(np.argmax(e))
    return best if e[best] > 0 else None


#: How far (grid points) :func:`_refine_knots` tries moving a knot, and its rounds at most.
_REFINE_REACH = 4
_REFINE_ROUNDS = 3
#: The minimax fit's slack given to the second (mean error) stage: see the module docstring, step 4.
_MINIMAX_SLACK = 0.02
#: Fit weight of a cell outside the original's valid domain (filled): it only pins cells no data reach.
_OUTSIDE_WEIGHT = 1e-3
_UM = 1e6  # the fit works in um: HiGHS's tolerances (1e-7) are then 0.1 pm


def _cut_cells(filled: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Cells of the original grid the clamp cuts: a corner past a stop (the mover at the stop's contact)."""
    out = (filled < lo) | (filled > hi)
    return out[:-1, :-1] | out[1:, :-1] | out[:-1, 1:] | out[1:, 1:]


def _refine_knots(
    ref: np.ndarray, valid: np.ndarray, lg: np.ndarray, ig: np.ndarray, li: list[int], ii: list[int]
) -> tuple[list[int], list[int]]:
    """Coordinate descent on the knots (module docstring, step 3): each inner knot moved to the
    grid point within ``_REFINE_REACH`` that lowers the interpolation error (its maximum, then
    its sum of squares) most, for a few rounds. Cheap (no fit), so it can try many moves."""

    def cost(li_: list[int], ii_: list[int]) -> tuple[float, float]:
        e = np.where(valid, np.abs(_reconstruct(ref, lg, ig, li_, ii_) - ref), 0.0)
        return float(e.max()), float(np.sum(e * e))

    li, ii = list(li), list(ii)
    best = cost(li, ii)
    for _ in range(_REFINE_ROUNDS):
        moved = False
        for knots in (ii, li):
            for q in range(1, len(knots) - 1):
                lo_k, hi_k = (
                    max(knots[q - 1] + 1, knots[q] - _REFINE_REACH),
                    min(knots[q + 1], knots[q] + _REFINE_REACH + 1),
                )
                for cand in range(lo_k, hi_k):
                    if cand == knots[q]:
                        continue
                    old, knots[q] = knots[q], cand
                    c = cost(li, ii)
                    if c < best:
                        best, moved = c, True
                    else:
                        knots[q] = old
        if not moved:
            break
    return li, ii


def _interp_matrix(grid: np.ndarray, knots: np.ndarray) -> sp.csr_matrix:
    """Weights (``grid.size`` x ``knots.size``) of linear interpolation at ``grid`` from values at
    ``knots`` (increasing, spanning ``grid``): the stored table's own interpolation along one axis."""
    n = grid.size
    k = np.clip(np.searchsorted(knots, grid, side="right") - 1, 0, knots.size - 2)
    f = np.clip((grid - knots[k]) / (knots[k + 1] - knots[k]), 0.0, 1.0)
    rows = np.r_[np.arange(n), np.arange(n)]
    return sp.csr_matrix((np.r_[1.0 - f, f], (rows, np.r_[k, k + 1])), shape=(n, knots.size))


def _fine_axes(orig: TableCalibration, factor: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """The grid ``factor`` x finer than ``orig``'s on which the fit samples and the error is measured."""
    lg, ig = orig.inductance_h, orig.current_a
    lf = np.interp(np.linspace(0, lg.size - 1, factor * (lg.size - 1) + 1), np.arange(lg.size), lg)
    i_f = np.interp(np.linspace(0, ig.size - 1, factor * (ig.size - 1) + 1), np.arange(ig.size), ig)
    return lf, i_f


def _fit_cells(
    orig: TableCalibration,
    filled: np.ndarray,
    ref: np.ndarray,
    li: list[int],
    ii: list[int],
    lo: float,
    hi: float,
    step_m: float,
    direction: float,
) -> np.ndarray:
    """The stored cells on knots ``(ii, li)``: the two linear programmes of the module docstring, step 4."""
    lg, ig = orig.inductance_h, orig.current_a
    lk, ik = lg[li], ig[ii]
    n_i, n_l = len(ii), len(li)
    nc = n_i * n_l
    # Sample points: the 4x finer grid where the original is valid (what _errors measures). In a
    # cell wholly inside the stroke both tables are bilinear and their difference peaks at the
    # cell's corners, so the original's grid points stand for it (weight 16: the fine points it
    # holds); a cell the clamp cuts (a corner past a stop) is sampled at all its fine points.
    lf, i_f = _fine_axes(orig)
    lq, iq = np.meshgrid(lf, i_f)
    x0 = orig.position_m(lq.ravel(), iq.ravel()).reshape(lq.shape)
    cut = _cut_cells(filled, lo, hi)
    a, b = np.meshgrid(np.arange(i_f.size), np.arange(lf.size), indexing="ij")
    in_cut = cut[np.minimum(a // 4, ig.size - 2), np.minimum(b // 4, lg.size - 2)]
    on_grid = (a % 4 == 0) & (b % 4 == 0)
    # A grid point on a cut cell's edge is in a cut cell too: sample it once (as a fine point).
    take = np.isfinite(x0) & (in_cut | on_grid)
    w = np.where(in_cut, 1.0, 16.0)[take]
    a_s = sp.kron(_interp_matrix(i_f, ik), _interp_matrix(lf, lk), format="csr")[np.flatnonzero(take.ravel())]
    b_s = np.clip(x0[take], lo, hi) * _UM
    # The original's grid points outside its valid domain (filled, clamped), weighted lightly.
    out = ~np.isfinite(orig.position_m_table)
    a_o = sp.kron(_interp_matrix(ig, ik), _interp_matrix(lg, lk), format="csr")[np.flatnonzero(out.ravel())]
    b_o = ref[out] * _UM
    # Strict monotonicity with the plateau margin: c[k+1] - c[k] <= -step (rows falling with L).
    eye = sp.eye(n_l, format="csr")
    d1 = (eye[1:] - eye[:-1]) if direction < 0 else (eye[:-1] - eye[1:])
    mono = sp.kron(sp.eye(n_i), d1, format="csr")
    mono_b = np.full(mono.shape[0], -step_m * _UM)
    box = [(lo * _UM, hi * _UM)] * nc
    ns = a_s.shape[0]
    # Stage 1: minimise t subject to |A c - b| <= t at every sample.
    col = sp.csr_matrix(np.ones((ns, 1)))
    a1 = sp.vstack(
        [sp.hstack([a_s, -col]), sp.hstack([-a_s, -col]), sp.hstack([mono, sp.csr_matrix((mono.shape[0], 1))])]
    )
    r1 = linprog(
        np.r_[np.zeros(nc), 1.0],
        A_ub=a1.tocsr(),
        b_ub=np.r_[b_s, -b_s, mono_b],
        bounds=box + [(0.0, None)],
        method="highs",
    )
    if r1.status != 0:
        raise CalibrationError(f"the board table's fit failed: {r1.message}")
    t_max = float(r1.x[-1]) * (1.0 + _MINIMAX_SLACK) + 1e-4
    # Stage 2: the weighted mean absolute error, with every sample still within t_max.
    a_all = sp.vstack([a_s, a_o]).tocsr()
    b_all = np.r_[b_s, b_o]
    w_all = np.r_[w, np.full(b_o.size, _OUTSIDE_WEIGHT)]
    n = a_all.shape[0]
    eye_n = sp.eye(n, format="csr")
    z_s, z_m = sp.csr_matrix((ns, n)), sp.csr_matrix((mono.shape[0], n))
    a2 = sp.vstack(
        [
            sp.hstack([a_all, -eye_n]),
            sp.hstack([-a_all, -eye_n]),
            sp.hstack([a_s, z_s]),
            sp.hstack([-a_s, z_s]),
            sp.hstack([mono, z_m]),
        ]
    )
    r2 = linprog(
        np.r_[np.zeros(nc), w_all],
        A_ub=a2.tocsr(),
        b_ub=np.r_[b_all, -b_all, b_s + t_max, -b_s + t_max, mono_b],
        bounds=box + [(0.0, None)] * n,
        method="highs",
    )
    x = r2.x[:nc] if r2.status == 0 else r1.x[:nc]  # stage 1's cells are feasible: fall back on them
    # HiGHS meets a bound to its tolerance (0.1 pm here): clip onto the box exactly.
    return np.clip(x.reshape(n_i, n_l) / _UM, lo, hi)


def board_sized(
    table: TableCalibration,
    *,
    stroke_min_m: float,
    stroke_max_m: float,
    max_n_i: int,
    max_n_l: int,
    step_m: float = DEFAULT_STEP_M,
) -> BoardTable:
    """``table`` as a board's record can hold it (module docstring); raises
    :class:`~..errors.CalibrationError` for a stroke too short for the plateau tilt."""
    lo, hi = float(stroke_min_m), float(stroke_max_m)
    lg, ig = np.asarray(table.inductance_h), np.asarray(table.current_a)
    shape = (int(ig.size), int(lg.size))
    if not (hi - lo > 4 * max_n_l * step_m):
        raise CalibrationError(f"stroke [{lo!r}, {hi!r}] m too short to store a table on")
    if _storable(table, lo, hi, max_n_i, max_n_l):
        return BoardTable(table, shape, shape, 0.0, 0.0, 0, 0, True)
    pos = np.asarray(table.position_m_table)
    valid = np.isfinite(pos)
    filled, n_filled = _fill_rows(lg, pos)
    n_clamped = int(np.count_nonzero((filled < lo) | (filled > hi)))
    ref = np.clip(filled, lo, hi)
    # A row's direction: every finite row of a TableCalibration runs the same way.
    direction = float(np.sign(np.nanmean(np.diff(pos, axis=1))))
    li, ii = _pick_knots(ref, ref, valid, lg, ig, max_n_i, max_n_l)
    li, ii = _refine_knots(ref, valid, lg, ig, li, ii)
    sub = _fit_cells(table, filled, ref, li, ii, lo, hi, step_m, direction)
    # Store what the record will hold (f32), so the error below is the board's table's own.
    small = TableCalibration(_f32(lg[li]), _f32(ig[ii]), _f32(sub))
    if not _storable(small, lo, hi, max_n_i, max_n_l):  # the fit's constraints say it cannot happen
        raise CalibrationError("the fitted table is not storable (a bug in the resampling)")
    worst, rms = _errors(table, small, lo, hi)
    return BoardTable(small, shape, (len(ii), len(li)), worst, rms, n_clamped, n_filled, False)


def _errors(orig: TableCalibration, small: TableCalibration, lo: float, hi: float) -> tuple[float, float]:
    """Largest and RMS ``|small - clip(orig)|`` on a grid 4x finer than ``orig``'s (the fit's own
    samples), where ``orig`` is valid. Exact in a cell inside the stroke (the peak is at a corner);
    in a cell the clamp cuts the peak lies on the curve where the original meets the stop and can
    fall between the samples (by 0.3 um on the tests' table)."""
    lf, i_f = _fine_axes(orig)
    l_q, i_q = (a.ravel() for a in np.meshgrid(lf, i_f))
    x0 = orig.position_m(l_q, i_q)
    ok = np.isfinite(x0)
    if not np.any(ok):
        raise CalibrationError("the table has no valid cell")
    # The stored table's grid may start a hair inside the original's after the f32 rounding.
    x1 = small.position_m(
        np.clip(l_q[ok], small.inductance_h[0], small.inductance_h[-1]),
        np.clip(i_q[ok], small.current_a[0], small.current_a[-1]),
    )
    e = np.abs(x1 - np.clip(x0[ok], lo, hi))
    return float(np.max(e)), float(np.sqrt(np.mean(e**2)))


# ----------------------------------------------------------------------------- curve records
@dataclass(frozen=True)
class BoardCurve:
    """A de-saturated curve as a board's curve record holds it (PROTOCOL.md 4.8), and its cost.

    Knots picked from the original's own (``greedy``: the knot of the largest interpolation
    error added until the record is full or the error is below 1 nm), every value rounded to
    f32 as the record carries it. The curve is piecewise linear on both sides, so the largest
    difference of the two curves lies at a knot of one of them: measured at the original's
    knots it is exact, and it bounds the position difference of the two expansions at any
    ``(L, I)`` (both expand the same way, :meth:`~.models.DesaturatedCurve.table`; their grids
    differ by the f32 rounding of the ends only).
    """

    curve: DesaturatedCurve
    from_knots: int
    to_knots: int
    max_error_m: float
    rms_error_m: float

    # the BoardTable interface store.py prints and checks
    @property
    def from_shape(self) -> tuple[int, int]:
        return (1, self.from_knots)

    @property
    def to_shape(self) -> tuple[int, int]:
        return (1, self.to_knots)

    @property
    def unchanged(self) -> bool:
        return self.from_knots == self.to_knots and self.max_error_m == 0.0

    def summary(self) -> str:
        return (
            f"de-saturated curve (kappa {self.curve.saturation_per_a2:.4g} 1/A^2) stored as a curve record: "
            f"{self.from_knots} knots -> {self.to_knots}; largest position difference "
            f"{self.max_error_m * 1e6:.3f} um (RMS {self.rms_error_m * 1e6:.3f} um)"
        )


def board_curve(curve: DesaturatedCurve, *, max_knots: int, tol_m: float = 1e-9) -> BoardCurve:
    """``curve`` on at most ``max_knots`` of its own knots, in f32 (class docstring)."""
    if max_knots < 2:
        raise CalibrationError(f"a curve record needs at least 2 knots, got max_knots={max_knots}")
    lh, xs = np.asarray(curve.inductance_h), np.asarray(curve.position_m)
    chosen = {0, lh.size - 1}
    while True:
        k = np.array(sorted(chosen))
        err = np.abs(np.interp(lh, lh[k], xs[k]) - xs)
        j = int(np.argmax(err))
        if err[j] <= tol_m or len(chosen) >= max_knots:
            break
        chosen.add(j)
    k = np.array(sorted(chosen))
    small = DesaturatedCurve(
        tuple(_f32(lh[k])),
        tuple(_f32(xs[k])),
        float(_f32(curve.saturation_per_a2)),
        float(_f32(curve.current_max_a)),
        curve.n_current,
        curve.n_inductance,
    )
    e = np.interp(lh, np.asarray(small.inductance_h), np.asarray(small.position_m)) - xs
    return BoardCurve(small, int(lh.size), int(k.size), float(np.max(np.abs(e))), float(np.sqrt(np.mean(e**2))))
