"""A self-calibration stored on the board as a curve record (issue 15, PROTOCOL.md 4.8).

``--self`` measures a de-saturated curve ``x_u(L_u)`` and ``kappa``; its table is that curve's
expansion. An 8 x 32 table record cannot hold such a table within a micrometre (the kinks where
each current's row meets a stop), so the curve itself is stored: up to 128 of its knots. These
tests take a made-up coil law (not the simulator's), go file -> record -> simulated firmware ->
INFO -> a fresh host's pipeline, and hold the host's table to the file's.
"""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from solenoid_protocol import codec
from solenoid_protocol.calrecord import CalRecord, check_record
from solenoid_protocol.codec import CalAction, CalCommit, CalRecordStatus
from solenoid_service.config import parse_config
from solenoid_service.errors import CalibrationError
from solenoid_service.estimate.board_table import board_curve, board_sized
from solenoid_service.estimate.calfile import dumps_calibration, load_calibration, loads_calibration, save_calibration
from solenoid_service.estimate.models import Calibration, DesaturatedCurve
from solenoid_service.runtime.pipeline import make_pipeline
from solenoid_service.tools.calibrate.store import board_calibration
from solenoid_sim.nvram import CalStore, Nvram

STROKE_M = (0.0, 5e-3)
MARGIN_M = 50e-6
L_A, L_B, GAP, SLOPE, KAPPA, I_MAX = 2.0e-3, 17.0e-3, 2.5e-3, 0.88, 0.8, 0.3


def l_u(x):
    return L_A + L_B / (1.0 + x / GAP) - SLOPE * x


def made_up_curve(n: int = 801) -> DesaturatedCurve:
    x = np.linspace(STROKE_M[0] - MARGIN_M, STROKE_M[1] + MARGIN_M, n)
    order = np.argsort(l_u(x))  # increasing L_u
    return DesaturatedCurve(tuple(l_u(x)[order]), tuple(x[order]), KAPPA, I_MAX)


def calibration(curve: DesaturatedCurve) -> Calibration:
    return Calibration(
        position=curve.table(),
        alpha=4.55,
        spring_k_n_per_m=50.0,
        mass_kg=0.0048,
        x0_m=0.003,
        r_nominal_ohm=20.0,
        r_reference_c=25.0,
        stroke_min_m=STROKE_M[0],
        stroke_max_m=STROKE_M[1],
        cal_frequency_hz=1000.0,
        description="made-up self-calibration",
        desaturated=curve,
    )


def stored_record_of(cal: Calibration) -> CalRecord:
    """The curve record ``--store`` sends for ``cal`` (its curve on the board's knots)."""
    small, _ = board_calibration(cal)
    c = small.desaturated
    assert c is not None
    return CalRecord.curve(
        c.inductance_h, c.position_m, c.saturation_per_a2, i_max_a=c.current_max_a,
        stroke_min_m=STROKE_M[0], stroke_max_m=STROKE_M[1], frequency_hz=1000.0,
    )  # fmt: skip


def firmware_stores(rec: CalRecord) -> Nvram:
    """The simulated board's write path (BEGIN, DATA..., COMMIT), drive off; its flash."""
    nv = Nvram(None)
    cs = CalStore(nv, 100001)
    assert cs.begin(rec.begin()).cal_record_status == CalRecordStatus.OK
    for f in rec.data_frames():
        assert cs.data(f).cal_record_status == CalRecordStatus.OK
    done = cs.commit(CalCommit(int(CalAction.COMMIT), rec.crc32()), drive_on=False)
    assert CalRecordStatus(done.cal_record_status) is CalRecordStatus.OK
    return nv


def host_pipeline(header, words):
    """A fresh host's pipeline on an INFO that carries this record (pages 3 and 4)."""
    ident = codec.InfoIdentity(5, 1, 1, 0, 0, 12, 20, 100001, 200000, 20000, 3.0, 1000.0)
    scaling = codec.InfoScaling(24 / 4096, 2048.0, 1 / 4096, 2048.0, 12.0, 0.5, 2e-05, 0.00038)
    quad = codec.InfoCalibration(
        1, 33.5, -1.56, 0.0178, 4.55, 50.0, 0.0048, 0.003, 20.0, 25.0, 0.0, 0.005, 0.0106, 0.02, 1000.0
    )
    page3 = codec.InfoCalRecord(cal_rec_present=1, **header.__dict__, cal_last_write_status=0)
    info = codec.BoardInfo(ident, scaling, quad, page3, tuple(words))
    cfg = parse_config({"can": [{"interface": "virtual", "channel": "unused"}]})
    sess = SimpleNamespace(
        cfg=cfg, info=info, serial=100001, node=1, channel=0, name="sn100001", stream_rate_sps=20000,
        excitation_frequency_hz=1000,
    )  # fmt: skip
    return make_pipeline(sess)


def fine_points(t, n_l=1200, n_i=61):
    lq, iq = np.meshgrid(np.linspace(t.inductance_h[0], t.inductance_h[-1], n_l), np.linspace(0, I_MAX, n_i))
    return lq.ravel(), iq.ravel()


def test_the_file_keeps_the_curve_and_refuses_a_table_that_is_not_its_expansion(tmp_path):
    cal = calibration(made_up_curve())
    path = tmp_path / "self.toml"
    save_calibration(cal, path)
    back = load_calibration(path)
    assert back.desaturated == cal.desaturated and back.position == cal.position
    text = dumps_calibration(cal)
    # a hand-edited table no longer matches the curve it claims to expand: refused, with the reason
    head, rest = text.split("\nposition_m = [", 1)
    table_block, tail = rest.split("\nsaturation_per_a2", 1)
    v = float(cal.position.position_m_table[8][128])
    assert np.isfinite(v) and repr(v) in table_block
    edited = head + "\nposition_m = [" + table_block.replace(repr(v), repr(v + 1e-7), 1) + "\nsaturation_per_a2" + tail
    with pytest.raises(CalibrationError, match="not this curve's expansion"):
        loads_calibration(edited)
    # the curve needs all its keys
    with pytest.raises(CalibrationError, match="saturation_per_a2"):
        loads_calibration("\n".join(ln for ln in text.splitlines() if not ln.startswith("saturation_per_a2")))
    # a file without the curve is a plain table (older files, the DC sweep)
    plain = "\n".join(ln for ln in text.splitlines() if not ln.startswith(("saturation_per_a2", "curve_")))
    assert loads_calibration(plain).desaturated is None


def test_every_row_reaches_both_stops_with_the_tolerance_to_spare():
    # PROTOCOL.md section 6: within stroke_tolerance_m (25 um) of the stroke is in range, so a
    # mover resting on a stop with its noise must be. The open end is where the L grid is coarse.
    t = made_up_curve().table()
    for i in np.linspace(0.0, I_MAX, 91):
        lo, hi = t.position_range_m(float(i))
        assert lo <= STROKE_M[0] - 25e-6 and hi >= STROKE_M[1] + 25e-6, (i, lo, hi)


def test_a_curve_record_plugs_and_plays_within_a_fraction_of_a_micrometre_of_the_file():
    cal = calibration(made_up_curve())
    small, fit = board_calibration(cal)
    assert small.desaturated is not None and fit.to_knots <= 128
    assert fit.max_error_m < 0.3e-6, fit.summary()  # 128 knots of a smooth curve (0.15 um here)
    rec = stored_record_of(cal)
    nv = firmware_stores(rec)
    stored = nv.get(100001)
    assert check_record(stored.header, stored.words) is CalRecordStatus.OK
    p = host_pipeline(stored.header, stored.words)
    st = p.calibration_status
    assert st["source"] == "board_table" and st["board_table"]["model"] == "curve", st
    host, ref = p.calibration.position, cal.position
    lq, iq = fine_points(ref)
    x_ref, x_host = ref.position_m(lq, iq), host.position_m(lq, iq)
    ok = np.isfinite(x_ref)
    assert ok.mean() > 0.5
    # where the file has a position the host has one too, and the same one
    assert np.all(np.isfinite(x_host[ok]))
    worst = float(np.max(np.abs(x_host[ok] - x_ref[ok])))
    print(f"\ncurve record: {fit.summary()}; host vs file on {ok.sum()} points: worst {worst * 1e9:.1f} nm")
    assert worst <= fit.max_error_m + 5e-9
    # The 8 x 32 table record of the same table, for comparison: micrometres off at the stops.
    sized = board_sized(
        ref, stroke_min_m=STROKE_M[0], stroke_max_m=STROKE_M[1], max_n_i=8, max_n_l=32
    )  # fmt: skip
    assert sized.max_error_m > 10 * worst


def test_the_knots_are_the_curves_own_and_the_error_is_measured_at_them():
    cur = made_up_curve()
    fit = board_curve(cur, max_knots=12)
    assert fit.to_knots == 12
    lh = np.asarray(cur.inductance_h)
    kept = np.asarray(fit.curve.inductance_h)
    # every stored knot is one of the curve's (as f32)
    assert np.all(np.min(np.abs(lh[None, :].astype(np.float32) - kept[:, None]), axis=1) == 0)
    err = np.abs(np.interp(lh, kept, fit.curve.position_m) - np.asarray(cur.position_m))
    assert fit.max_error_m == pytest.approx(float(err.max()))
    assert board_curve(cur, max_knots=128).max_error_m < fit.max_error_m


def test_a_board_that_knows_only_tables_refuses_a_curve_as_unsupported():
    """The compatibility rule (PROTOCOL.md 4.8): a first-release board answers CMD_CAL_BEGIN of an
    unknown model with ``unsupported`` and keeps what it had; the host then stores a table."""
    rec = stored_record_of(calibration(made_up_curve()))
    old_begin = dataclasses.replace(rec.begin(), cal_rec_model=7)  # a model this board does not know
    cs = CalStore(Nvram(None), 100001)
    assert CalRecordStatus(cs.begin(old_begin).cal_record_status) is CalRecordStatus.UNSUPPORTED
    # and a host that does not know a model falls back to INFO page 2 and says why
    p = host_pipeline(old_begin, rec.words())
    st = p.calibration_status
    assert st["source"] == "INFO" and st["fallback_reason"] == "board table refused: unsupported", st


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(2, 128),
    kappa=st.floats(0.0, 60.0),
    i_max=st.floats(1e-3, 0.5),
    seed=st.integers(0, 2**32 - 1),
    falling=st.booleans(),
)
def test_any_curve_record_the_board_accepts_gives_a_host_calibration_or_a_reason(n, kappa, i_max, seed, falling):
    """Whatever a board stores that passes its rules, a fresh host runs on it or falls back to page 2
    with a reason: it never raises (a board's flash is input)."""
    rng = np.random.default_rng(seed)
    lh = 0.005 + np.cumsum(rng.uniform(1e-6, 1e-3, n))
    xs = np.sort(rng.uniform(-0.2e-3, 5.2e-3, n))
    xs = np.linspace(xs[0], xs[-1] + 1e-5, n)  # strictly monotone after the f32 rounding
    rec = CalRecord.curve(
        lh, xs[::-1] if falling else xs, kappa, i_max_a=i_max, stroke_min_m=0.0, stroke_max_m=0.005,
        frequency_hz=1000.0,
    )  # fmt: skip
    if check_record(rec.begin(), rec.words()) is not CalRecordStatus.OK:
        return  # the board refuses it (kappa i_max^2 > 4 and the like): nothing reaches a host
    st_ = host_pipeline(rec.begin(), rec.words()).calibration_status
    assert st_["source"] in ("board_table", "INFO"), st_
    if st_["source"] == "INFO":
        assert st_["fallback_reason"], st_


def test_a_force_command_converts_on_a_table_calibration():
    """set_force on a self-calibrated board: F = (alpha/2)|dL/dx(x, I)| I^2 solved for I at the last
    position. With dL/dx taken at 1 A, beyond a table's currents, every force needed nan A and the
    service refused it (seen live: the bilateral loop on stored calibrations could not drive)."""
    rec = stored_record_of(calibration(made_up_curve()))
    p = host_pipeline(rec.begin(), rec.words())
    assert p.calibration_status["source"] == "board_table"
    assert p.force_to_current is None  # no position yet
    for x in (0.5e-3, 2.0e-3, 4.0e-3):
        p.last_valid_position_m = x
        conv = p.force_to_current
        for f in (1e-3, 0.02, 0.1):
            i = conv(f)
            assert math.isfinite(i) and i > 0, (x, f, i)
            if i <= I_MAX:  # inside the calibrated currents the law is met exactly
                assert float(p.calibration.force_mag_n(x, i)) == pytest.approx(f, rel=1e-6)
        assert conv(0.0) == 0.0
    # beyond the calibrated currents the law is held at its edge: still a number, and larger
    p.last_valid_position_m = 4.5e-3
    assert p.force_to_current(0.5) > p.force_to_current(0.1)
