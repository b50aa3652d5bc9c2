"""Resampling a calibration table onto what a board's record holds (issue 15, PROTOCOL.md 4.8).

``solenoid-calibrate --self`` writes 17 x 257 cells with NaN where a row leaves the measured
region and positions a little past both stops; a record holds 8 x 32 finite cells inside the
stroke, strictly monotonic in L. The tables here are made up (smooth functions of L and I shaped
like a saturating coil's x(L, I)), not the simulator's truth: the checks are about the
resampling, its reported error, and what the firmware accepts.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from solenoid_protocol.calrecord import CAL_RECORD_MAX_N_I, CAL_RECORD_MAX_N_L, CalRecord, check_record
from solenoid_protocol.codec import CalAction, CalCommit, CalRecordStatus
from solenoid_service.errors import CalibrationError
from solenoid_service.estimate.board_table import board_sized
from solenoid_service.estimate.calfile import save_calibration
from solenoid_service.estimate.models import Calibration, QuadraticCalibration, TableCalibration
from solenoid_service.tools.calibrate import store
from solenoid_sim.nvram import CalStore, Nvram

STROKE_M = (0.0, 5e-3)
L_RANGE_H = (10e-3, 20e-3)
CURRENTS_A = np.linspace(0.0, 0.28, 17)


SAT = 0.6  # 1/A**2: L at a given x falls by SAT I**2 (saturation)
L_GRID_H = (L_RANGE_H[0] * (1 - SAT * CURRENTS_A[-1] ** 2), L_RANGE_H[1])  # every row reaches both stops


def x_of(lh: np.ndarray, ia: np.ndarray, *, overshoot_m: float = 0.0, bend: float = 1.0) -> np.ndarray:
    """A smooth x(L, I): falls from ``overshoot_m`` past the open end (at L_RANGE_H[0] for I = 0)
    to ``overshoot_m`` past the closed stop (L_RANGE_H[1]) as L rises; a higher current lowers
    L at a given x (saturation), so its row shifts to lower L."""
    lo, hi = STROKE_M
    u = (lh[None, :] / (1.0 - SAT * ia[:, None] ** 2) - L_RANGE_H[0]) / (L_RANGE_H[1] - L_RANGE_H[0])
    span = hi - lo + 2 * overshoot_m
    return hi + overshoot_m - span * np.sign(u) * np.abs(u) ** bend


def inside(lh: np.ndarray, ia: np.ndarray, bend: float = 1.3) -> np.ndarray:
    """A smooth x(L, I) strictly inside the stroke (0.1 .. 4.9 mm), curved along both axes."""
    s = (lh[None, :] - lh[0]) / (lh[-1] - lh[0])
    return 0.1e-3 + 4.8e-3 * (1.0 - s**bend) * (1.0 - 0.3 * ia[:, None] ** 2)


def self_like(overshoot_m: float = 50e-6) -> TableCalibration:
    """17 x 257, NaN past +-overshoot beyond the stops (as --self writes it), the rest finite."""
    lh = np.linspace(*L_GRID_H, 257)
    x = x_of(lh, CURRENTS_A, overshoot_m=overshoot_m, bend=0.8)
    lo, hi = STROKE_M
    x[(x < lo - overshoot_m) | (x > hi + overshoot_m)] = np.nan
    return TableCalibration(lh, CURRENTS_A, x)


def sized(t: TableCalibration):
    return board_sized(
        t, stroke_min_m=STROKE_M[0], stroke_max_m=STROKE_M[1], max_n_i=CAL_RECORD_MAX_N_I, max_n_l=CAL_RECORD_MAX_N_L
    )


@functools.cache
def sized_self_like():
    """``sized(self_like())``, computed once: the fit takes seconds on a 17 x 257 table."""
    return self_like(), sized(self_like())


def errors_on(orig: TableCalibration, t: TableCalibration, lq: np.ndarray, iq: np.ndarray) -> np.ndarray:
    """``|t - clip(orig)|`` at the points where ``orig`` is valid (``t`` queried inside its own axes)."""
    x0 = orig.position_m(lq, iq)
    ok = np.isfinite(x0)
    lk, ik = t.inductance_h, t.current_a
    x1 = t.position_m(np.clip(lq[ok], lk[0], lk[-1]), np.clip(iq[ok], ik[0], ik[-1]))
    assert np.all(np.isfinite(x1))
    return np.abs(x1 - np.clip(x0[ok], *STROKE_M))


def record_of(t: TableCalibration) -> CalRecord:
    return CalRecord.table(
        t.inductance_h.tolist(),
        t.current_a.tolist(),
        t.position_m_table.tolist(),
        stroke_min_m=STROKE_M[0],
        stroke_max_m=STROKE_M[1],
        frequency_hz=1000.0,
    )


def firmware_verdict(rec: CalRecord) -> CalRecordStatus:
    """What the simulated board answers to the write (BEGIN, DATA..., COMMIT), drive off."""
    cs = CalStore(Nvram(None), 100001)
    assert cs.begin(rec.begin()).cal_record_status == CalRecordStatus.OK
    for f in rec.data_frames():
        assert cs.data(f).cal_record_status == CalRecordStatus.OK
    return CalRecordStatus(cs.commit(CalCommit(int(CalAction.COMMIT), rec.crc32()), drive_on=False).cal_record_status)


def test_a_smooth_table_resamples_within_its_reported_error():
    lh = np.linspace(*L_RANGE_H, 257)
    orig = TableCalibration(lh, CURRENTS_A, inside(lh, CURRENTS_A))
    assert orig.position_m_table.min() > STROKE_M[0] and orig.position_m_table.max() < STROKE_M[1]
    b = sized(orig)
    assert b.to_shape == (CAL_RECORD_MAX_N_I, CAL_RECORD_MAX_N_L) and b.from_shape == (17, 257)
    assert not b.unchanged
    # The fit (not the knots' own values) brings it under 1.5 um; values at greedy knots gave 2.4 um.
    assert 0 < b.max_error_m < 1.5e-6 and b.rms_error_m <= 0.5e-6 and b.rms_error_m <= b.max_error_m
    # The report is an upper bound: check it independently at random points of the domain.
    rng = np.random.default_rng(7)
    lq = rng.uniform(*L_RANGE_H, 20000)
    iq = rng.uniform(0, CURRENTS_A[-1], 20000)
    x0, x1 = orig.position_m(lq, iq), b.table.position_m(lq, iq)
    ok = np.isfinite(x0)
    assert ok.mean() > 0.9 and np.all(np.isfinite(x1[ok]))
    assert np.max(np.abs(x1[ok] - x0[ok])) <= b.max_error_m + 1e-9
    # Both axes are picks of the original's own grid.
    assert np.all(np.isin(np.float32(b.table.inductance_h), np.float32(orig.inductance_h)))
    assert np.all(np.isin(np.float32(b.table.current_a), np.float32(orig.current_a)))


def test_nan_cells_and_positions_past_the_stops_become_a_record_the_board_accepts():
    orig, b = sized_self_like()
    assert np.isnan(orig.position_m_table).any()
    assert np.nanmin(orig.position_m_table) < STROKE_M[0] and np.nanmax(orig.position_m_table) > STROKE_M[1]
    # As it is, the board refuses it (the defect this fixes): too many points.
    assert orig.inductance_h.size > CAL_RECORD_MAX_N_L and orig.current_a.size > CAL_RECORD_MAX_N_I
    pos = b.table.position_m_table
    assert b.filled_cells == int(np.isnan(orig.position_m_table).sum()) and b.clamped_cells > 0
    assert np.all(np.isfinite(pos)) and pos.min() >= STROKE_M[0] and pos.max() <= STROKE_M[1]
    assert np.all(np.diff(pos, axis=1) < 0)  # strictly monotone, as the firmware requires
    # ... and still so once the record rounds it to f32, by the fit's 10 nm margin at least.
    assert np.all(np.diff(np.float32(pos).astype(np.float64), axis=1) < -9e-9)
    rec = record_of(b.table)
    assert check_record(rec.begin(), rec.words()) is CalRecordStatus.OK
    assert firmware_verdict(rec) is CalRecordStatus.OK
    # The closed-stop plateau (x = 0 at high L) is kept, not cut away: at the highest L every
    # row reads the stop, within the plateau's tilt (<= 31 x 10 nm).
    assert b.table.inductance_h[-1] == pytest.approx(L_GRID_H[1], rel=1e-6)
    assert np.all(pos[:, -1] - STROKE_M[0] < 0.5e-6)
    assert b.table.inductance_h[0] == pytest.approx(L_GRID_H[0], rel=1e-6)
    assert np.all(STROKE_M[1] - pos[:, 0] < 0.5e-6)
    # The error is measured against the original clamped into the stroke, on its valid domain, on
    # a grid 4x finer than the original's. Off that grid it holds as well, but for the cells the
    # clamp cuts, where the peak lies on the curve the original meets the stop and may fall
    # between the grid's points: a grid not aligned with it finds at most a fraction of a um more.
    lq, iq = np.meshgrid(np.linspace(*L_GRID_H, 999), np.linspace(0, CURRENTS_A[-1], 57))
    err = errors_on(orig, b.table, lq.ravel(), iq.ravel())
    assert np.max(err) <= b.max_error_m + 0.5e-6


def test_on_a_table_with_plateaus_the_fit_beats_the_originals_values_at_the_same_knots():
    """The defect: cells were the original's values at the knots (clamped, tilted). A fit of the
    cells over the whole valid domain must do clearly better on the same knots, and it brings the
    table within bounds the old greedy resampling (31.2 um max, 4.6 um RMS here) did not meet."""
    orig, b = sized_self_like()
    lk, ik = b.table.inductance_h.astype(np.float64), b.table.current_a.astype(np.float64)
    # The original's own values at the stored knots (the generator on the original's grid points),
    # clamped into the stroke and given a 1 pm/cell tilt so that a TableCalibration takes the plateaus.
    at_knots = (
        np.clip(x_of(lk, ik, overshoot_m=50e-6, bend=0.8), *STROKE_M) + (lk.size - 1 - np.arange(lk.size)) * 1e-12
    )
    baseline = TableCalibration(lk, ik, at_knots)
    rng = np.random.default_rng(11)
    lq, iq = rng.uniform(*L_GRID_H, 100_000), rng.uniform(0, CURRENTS_A[-1], 100_000)
    e_fit, e_knots = errors_on(orig, b.table, lq, iq), errors_on(orig, baseline, lq, iq)
    assert e_fit.size > 80_000
    assert np.max(e_fit) < 0.8 * np.max(e_knots)
    assert np.sqrt(np.mean(e_fit**2)) < 0.8 * np.sqrt(np.mean(e_knots**2))
    assert b.max_error_m < 22e-6 and b.rms_error_m < 3e-6


def test_a_table_the_board_holds_already_is_stored_unchanged():
    lh = np.linspace(*L_RANGE_H, 24)
    ia = np.array([0.0, 0.1, 0.2, 0.3])
    t = TableCalibration(lh, ia, inside(lh, ia))
    b = sized(t)
    assert b.unchanged and b.table is t and b.max_error_m == 0.0


def test_a_row_flat_at_a_stop_is_tilted_not_refused():
    """Rows already clamped to the stroke (flat: the firmware refuses a flat row) are tilted by 10 nm a cell."""
    lh = np.linspace(*L_RANGE_H, 20)
    ia = np.array([0.0, 0.2])
    lo, hi = STROKE_M
    k = np.arange(lh.size)
    # Plateaus at both stops, strictly monotonic by 0.1 pm a cell in f64 (a TableCalibration needs
    # that), which the record's f32 flattens at the open end (5 mm: an f32 step is 0.47 nm).
    x = np.clip(x_of(lh, ia, overshoot_m=1e-3), lo, hi)
    t = TableCalibration(lh, ia, np.minimum(np.maximum(x, lo + (lh.size - 1 - k) * 1e-13), hi - k * 1e-13))
    raw = record_of(t)
    assert check_record(raw.begin(), raw.words()) is CalRecordStatus.NOT_MONOTONE
    b = sized(t)
    assert b.to_shape[0] == 2 and b.to_shape[1] <= 20 and b.max_error_m < 0.5e-6
    assert firmware_verdict(record_of(b.table)) is CalRecordStatus.OK


def test_store_refuses_a_resampling_beyond_the_bound_before_it_opens_anything(tmp_path):
    cal = Calibration(
        position=self_like(),
        alpha=1.0,
        spring_k_n_per_m=100.0,
        mass_kg=0.01,
        x0_m=0.0,
        r_nominal_ohm=10.0,
        r_reference_c=20.0,
        stroke_min_m=STROKE_M[0],
        stroke_max_m=STROKE_M[1],
        cal_frequency_hz=1000.0,
    )
    path = tmp_path / "self.toml"
    save_calibration(cal, path)
    said: list[str] = []
    # cfg=None: a refusal must come before the tool touches the configuration or the network.
    with pytest.raises(CalibrationError, match="store-max-resample-error-um"):
        store.store_file(None, str(path), max_resample_error_um=1e-3, say=said.append)  # type: ignore[arg-type]
    assert any("17 x 257 to 8 x 32" in s for s in said)
    small, b = store.board_calibration(cal)
    assert small.position is b.table and "resampled" in small.description
    # ... and the default bound lets a --self-like table through (the stop kinks the record
    # cannot follow cost it 12-20 um on real ones; a 5 um default refused every one of them)
    assert 5.0 < b.max_error_m * 1e6 <= store.DEFAULT_MAX_RESAMPLE_ERROR_UM
    assert dataclasses.replace(small, position=cal.position, description=cal.description) == cal
    quad = dataclasses.replace(cal, position=QuadraticCalibration(0.0, -0.5, 0.01, 0.01, 0.02))
    with pytest.raises(CalibrationError, match="stores a table"):
        store.board_calibration(quad)
