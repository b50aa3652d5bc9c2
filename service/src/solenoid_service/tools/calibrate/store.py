"""``solenoid-calibrate --store FILE``: write a calibration file's table to the board (PROTOCOL.md 4.8).

The board keeps it across power cycles and reports it in INFO pages 3 and 4, so any later host
plugs and plays on it (``calibration.source`` = ``board_table``). The file's position model must
be a table ``x(L, I)``; the mechanics in the file (alpha, spring, mass) are not stored: hosts keep
taking those from INFO page 2.

A ``--self`` file holds the de-saturated curve its table expands; it is stored as a curve record
(up to 128 of the curve's knots and kappa, PROTOCOL.md 4.8), which a fresh host expands into the
same table: plug and play then runs within a micrometre of the file. A board that does not know
curve records (an older firmware) refuses one as ``unsupported`` and keeps what it had;
:func:`store_file` then stores the file's table, resampled, instead (and says so).

Any other table goes as a table record. A table record holds at most 8 currents x 32
inductances, finite, inside the stroke and strictly monotonic in L (PROTOCOL.md 4.8); the DC
sweep writes larger tables, with NaN cells
and positions a little past the stops. :func:`board_calibration` resamples such a table onto one
the board accepts (:func:`~...estimate.board_table.board_sized`: NaN filled, positions clamped
into the stroke with the plateaus at the stops kept, knots picked on the file's grid, the cells
fitted by minimax and then mean error under the record's rules), checks the record with
the board's own rules, and reports the largest position difference from the file's table;
:func:`store_file` refuses to store it when that exceeds ``max_resample_error_um``.

Writing is local and privileged (the service offers it to programs through
:meth:`~...runtime.service.Service.store_calibration`, not on Zenoh). Like the calibration run,
it opens its own service on the configured channels: stop ``solenoid-service`` first, or give a
configuration with other Zenoh endpoints.
"""

from __future__ import annotations

import dataclasses
import time

from solenoid_protocol import CalMethod
from solenoid_protocol.calrecord import (
    CAL_RECORD_MAX_N_CURVE,
    CAL_RECORD_MAX_N_I,
    CAL_RECORD_MAX_N_L,
    CalRecord,
    check_record,
)
from solenoid_protocol.codec import CalRecordStatus

from ...config import ServiceConfig
from ...errors import BoardNotFound, CalibrationError, CommandRejected
from ...estimate.board_table import BoardCurve, BoardTable, board_curve, board_sized
from ...estimate.calfile import load_calibration
from ...estimate.models import Calibration, TableCalibration
from .procedure import CalibrateError

__all__ = ["METHODS", "DEFAULT_MAX_RESAMPLE_ERROR_UM", "board_calibration", "store_file"]

#: ``--store-max-resample-error-um`` default: the largest position difference (um) between the
#: file's table and what the board stores, beyond which ``--store`` refuses. A ``--self`` file
#: goes as a curve record and differs by well under 1 um. 25 is for a table record: the board's
#: 8 x 32 record with shared inductance knots cannot follow the kink where each current's row
#: meets a stop (``estimate.board_table``, "What limits the error"), and a real ``--self`` table
#: stored that way kept 12-20 um there however the cells were fitted, while away from the stops it
#: agreed within 8 um. A tighter bound refused every such table; 25 still refuses a table the
#: record cannot hold at all.
DEFAULT_MAX_RESAMPLE_ERROR_UM = 25.0

#: ``--store-method`` choices: how the table was made (INFO page 3 ``cal_rec_method``).
METHODS = {m.name.lower(): m for m in CalMethod if m is not CalMethod.NONE}


def board_calibration(cal: Calibration) -> tuple[Calibration, BoardTable | BoardCurve]:
    """``cal`` with its table resampled onto what a board's record holds, and the resampling.

    A self-calibration (``cal.desaturated``) goes as a curve record: its de-saturated curve on up
    to 128 of its own knots (:func:`~...estimate.board_table.board_curve`), well under a
    micrometre from the file. Any other table is resampled onto an 8 x 32 table record.
    The record is checked with the board's own rules (:func:`~solenoid_protocol.calrecord.check_record`)
    before anything is sent. Raises :class:`~...errors.CalibrationError` (not a table, or a
    table no resampling makes storable).
    """
    if cal.desaturated is not None:
        fit = board_curve(cal.desaturated, max_knots=CAL_RECORD_MAX_N_CURVE)
        c = fit.curve
        record = CalRecord.curve(
            c.inductance_h,
            c.position_m,
            c.saturation_per_a2,
            i_max_a=c.current_max_a,
            stroke_min_m=cal.stroke_min_m,
            stroke_max_m=cal.stroke_max_m,
            frequency_hz=cal.cal_frequency_hz,
        )
        status = check_record(record.begin(), record.words())
        if status is not CalRecordStatus.OK:
            raise CalibrationError(f"the curve record would be refused by the board: {status.name.lower()}")
        desc = f"{cal.description} [curve of {fit.to_knots} knots for the board]"
        return dataclasses.replace(cal, position=c.table(), desaturated=c, description=desc), fit
    if not isinstance(cal.position, TableCalibration):
        raise CalibrationError(f"the position model is a {cal.position.kind}; a board stores a table x(L, I) only")
    sized = board_sized(
        cal.position,
        stroke_min_m=cal.stroke_min_m,
        stroke_max_m=cal.stroke_max_m,
        max_n_i=CAL_RECORD_MAX_N_I,
        max_n_l=CAL_RECORD_MAX_N_L,
    )
    t = sized.table
    record = CalRecord.table(
        t.inductance_h.tolist(),
        t.current_a.tolist(),
        t.position_m_table.tolist(),
        stroke_min_m=cal.stroke_min_m,
        stroke_max_m=cal.stroke_max_m,
        frequency_hz=cal.cal_frequency_hz,
    )
    status = check_record(record.begin(), record.words())
    if status is not CalRecordStatus.OK:  # a bug here, or a file the board can never take
        raise CalibrationError(f"the resampled table would be refused by the board: {status.name.lower()}")
    if sized.unchanged:
        return cal, sized
    desc = f"{cal.description} [resampled to {sized.to_shape[0]} x {sized.to_shape[1]} for the board]"
    return dataclasses.replace(cal, position=t, description=desc, desaturated=None), sized


def store_file(
    cfg: ServiceConfig,
    path: str,
    *,
    board: str | None = None,
    method: str = "self_calibration",
    online_timeout_s: float = 10.0,
    max_resample_error_um: float = DEFAULT_MAX_RESAMPLE_ERROR_UM,
    say=print,
) -> dict:
    """Store the table of calibration file ``path`` on ``board`` (default: the only board online),
    resampled onto what the board holds (:func:`board_calibration`) unless it fits already.

    Raises :class:`~...errors.CalibrationError` (a file the board cannot store, or one whose
    resampling moves a position by more than ``max_resample_error_um``),
    :class:`~.procedure.CalibrateError` (no board, or the board refused it, with its reason).
    """
    import zenoh

    from ...runtime.service import Service

    def sized_for_board(file_cal: Calibration):
        try:
            cal, sized = board_calibration(file_cal)
        except CalibrationError as err:
            raise CalibrationError(f"{path}: {err}") from err
        say(f"{path}: {sized.summary()}")
        if sized.max_error_m * 1e6 > max_resample_error_um:
            raise CalibrationError(
                f"{path}: not stored: resampling to {sized.to_shape[0]} x {sized.to_shape[1]} moves a position by up "
                f"to {sized.max_error_m * 1e6:.1f} um (RMS {sized.rms_error_m * 1e6:.1f} um), more than "
                f"--store-max-resample-error-um {max_resample_error_um:g}; raise it to store this table anyway"
            )
        return cal, sized

    try:
        file_cal = load_calibration(path)
    except CalibrationError as err:
        raise CalibrationError(f"{path}: {err}") from err
    cal, sized = sized_for_board(file_cal)
    try:
        session = zenoh.open(cfg.zenoh.to_zenoh())
    except Exception as err:  # zenoh.ZError: endpoint in use (a running solenoid-service?)
        raise CalibrateError(f"cannot open the Zenoh session: {err} (stop solenoid-service while storing)") from err
    svc = Service(cfg, zenoh_session=session)
    try:
        svc.start()
        name = board or _only_board(svc, online_timeout_s)
        svc.wait_for_board(name, online_timeout_s)
        say(f"board {name} online; storing {path} ({cal.position!r}) as {method}")
        try:
            # Each step waits as long as the board may take to come online: a board's answer
            # comes within a millisecond, a loaded host's (or simulator's) much later.
            try:
                done = svc.store_calibration(name, cal, method=METHODS[method], timeout_s=online_timeout_s)
            except CommandRejected as err:
                if err.reason != "unsupported" or cal.desaturated is None:
                    raise
                # A firmware that knows only table records (PROTOCOL.md 4.8, compatibility): it
                # kept what it had; the table the file expands, resampled, is what it can hold.
                say(f"board {name} does not take curve records ({err.reason}): storing the table instead")
                cal, sized = sized_for_board(dataclasses.replace(file_cal, desaturated=None))
                done = svc.store_calibration(name, cal, method=METHODS[method], timeout_s=online_timeout_s)
        except CommandRejected as err:  # (a ValueError too: caught first)
            raise CalibrateError(f"board {name} did not store the record: {err.reason} ({err})") from err
        except ValueError as err:
            raise CalibrationError(f"{path}: {err}") from err
        say(
            f"stored on {name}: crc32 {done['crc32']}, {done['n_words']} words, method {done['method']}, "
            f"date {done['date_unix_s']}"
        )
        return {
            "board": name,
            **done,
            "record": "curve" if cal.desaturated is not None else "table",
            "from_shape": list(sized.from_shape),
            "to_shape": list(sized.to_shape),
            "resample_max_error_m": sized.max_error_m,
            "resample_rms_error_m": sized.rms_error_m,
        }
    except BoardNotFound as err:
        raise CalibrateError(str(err)) from err
    finally:
        svc.stop()
        session.close()


def _only_board(svc, timeout_s: float) -> str:
    deadline = time.monotonic() + timeout_s
    while True:
        ready = [b.name for b in svc.boards() if b.ready]
        if len(ready) == 1:
            return ready[0]
        if len(ready) > 1:
            raise CalibrateError(f"several boards online ({', '.join(sorted(ready))}): name one with --board")
        if time.monotonic() >= deadline:
            raise CalibrateError(f"no board online within {timeout_s:g} s")
        time.sleep(0.05)
