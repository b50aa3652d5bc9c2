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
2. *Clamp.* Positions are clipped into the stroke. A row then has a plateau at a stop (``x = 0``
   at high ``L``, the closed stop: the region the bench used to cut away), and a plateau is not
   strictly monotonic. The plateau is kept, tilted by ``step_m`` per cell: cell ``k`` of a row
   (in its direction of increasing ``x``) is held in ``[lo + k step, hi - (n-1-k) step]``. The
   maximum of a non-decreasing sequence and a strictly increasing one is strictly increasing,
   so the row is strictly monotonic, and the tilt moves a position by at most
   ``(n_l - 1) step_m`` (0.3 µm at the default 10 nm, 32 cells). 10 nm stays well above an f32's
   resolution at 5 mm (0.47 nm), so the rows stay strictly monotonic once the record rounds them.
3. *Pick knots.* ``L`` knots from the original's inductance grid and currents from its current
   grid, greedily: starting from both ends of each axis, add the knot (an ``L`` or an ``I``,
   whichever lowers the maximum error more) at the grid point of the largest error, until the
   record is full. Knots on the original grid make the stored cells the original's own values
   there, and both tables are bilinear between grid points, so the error is largest on the
   original's grid points, where the greedy step measures it.

The error reported (:attr:`BoardTable.max_error_m`) is the largest ``|stored - clip(original)|``
over a grid 4x finer than the original's, inside the original's valid domain (its finite cells):
a position past a stop counts as that stop, where the mover is. A table already storable as it
is (small enough, finite, inside the stroke, strictly monotonic) is returned unchanged.

Pure: numpy only; the record's limits are parameters (this layer does not import the protocol).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import CalibrationError
from .models import TableCalibration

__all__ = ["BoardTable", "board_sized", "DEFAULT_STEP_M"]

#: The tilt given to a plateau at a stop, per cell (m): see the module docstring, step 2.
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


def _strict_clamp(rows: np.ndarray, lo: float, hi: float, step_m: float, direction: float) -> np.ndarray:
    """Rows clipped into ``[lo, hi]``, their plateaus tilted by ``step_m`` a cell (docstring, step 2)."""
    n = rows.shape[1]
    k = np.arange(n, dtype=np.float64)
    if direction < 0:  # x falls with L: cell k is the (n-1-k)-th in the direction of increasing x
        k = k[::-1]
    floor = lo + k * step_m
    ceil = hi - (n - 1 - k) * step_m
    return np.minimum(np.maximum(np.clip(rows, lo, hi), floor), ceil)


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
    sub = _strict_clamp(ref[np.ix_(ii, li)], lo, hi, step_m, direction)
    # Store what the record will hold (f32), so the error below is the board's table's own.
    small = TableCalibration(_f32(lg[li]), _f32(ig[ii]), _f32(sub))
    worst, rms = _errors(table, small, lo, hi)
    return BoardTable(small, shape, (len(ii), len(li)), worst, rms, n_clamped, n_filled, False)


def _errors(orig: TableCalibration, small: TableCalibration, lo: float, hi: float) -> tuple[float, float]:
    """Largest and RMS ``|small - clip(orig)|`` on a grid 4x finer than ``orig``'s, where ``orig`` is valid."""
    lg, ig = orig.inductance_h, orig.current_a
    lf = np.interp(np.linspace(0, lg.size - 1, 4 * (lg.size - 1) + 1), np.arange(lg.size), lg)
    i_f = np.interp(np.linspace(0, ig.size - 1, 4 * (ig.size - 1) + 1), np.arange(ig.size), ig)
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
