"""The calibration record a host stores on a board (PROTOCOL.md 4.8): its bytes, CRC, frames, rules.

A record is one of two models, with its validity box, the date and the method that made it:

* ``CAL_RECORD_MODEL_TABLE`` (1), a table ``x(L, I)``: ``n_l`` inductance points (H), ``n_i`` DC
  current points (A) and ``n_i`` rows of ``n_l`` positions (m). Data words: the inductance axis,
  the current axis, then the rows, current by current (``n_l + n_i + n_l n_i``).
* ``CAL_RECORD_MODEL_CURVE`` (2), a de-saturated curve: ``n_l`` knots ``(L_u, x)`` of the
  position against the de-saturated inductance, and the saturation law
  ``L = L_u / (1 + kappa I**2)``, so ``x(L, I) = x_u(L (1 + kappa I**2))`` for ``|I| <= i_max``.
  ``n_i`` is 1 (one row). Data words: ``kappa`` (1/A**2), the ``L_u`` knots, then the ``x`` knots
  (``2 n_l + 1``). This is the form ``solenoid-calibrate --self`` measures, so storing it loses
  nothing to resampling (a table of 8 x 32 cells cannot follow it within a micrometre).

On the wire a record is a header (CMD_CAL_BEGIN, INFO page 3) and ``n_words`` f32 *data
words* (CMD_CAL_DATA, INFO page 4, 15 a frame). Its CRC-32 covers the *record bytes*: the header packed
as ``<BBBBHxxIffffff`` (model, method, n_l, n_i, n_words, two zero bytes, date, l_min, l_max,
i_max, stroke_min, stroke_max, frequency) followed by the data words as little-endian f32. Every
value is an f32 on the wire, so :class:`CalRecord` rounds to f32 once, on construction, and the
CRC a host computes is the CRC the board computes from the frames.

:func:`check_record` is the rule book the board applies before it stores a record, and the host
applies again to a record it reads from INFO (a board's storage can rot). This module is pure:
no bus, no I/O; the codec's message classes are its only frames.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .codec import (
    CAL_DATA_WORDS_PER_FRAME,
    CAL_RECORD_MODEL_CURVE,
    CAL_RECORD_MODEL_TABLE,
    CalAction,
    CalBegin,
    CalCommit,
    CalData,
    CalMethod,
    CalRecordStatus,
    InfoCalRecord,
)

__all__ = [
    "CAL_RECORD_MAX_N_L",
    "CAL_RECORD_MAX_N_I",
    "CAL_RECORD_MIN_POINTS",
    "CAL_RECORD_MAX_N_CURVE",
    "CAL_RECORD_CURVE_MARGIN",
    "CAL_RECORD_MAX_SATURATION",
    "CalRecord",
    "n_words_for",
    "record_bytes",
    "record_crc32",
    "check_record",
]

CAL_RECORD_MAX_N_L = 32
CAL_RECORD_MAX_N_I = 8
CAL_RECORD_MIN_POINTS = 2  # per axis: a table interpolates between at least two points
#: Knots of a curve record at most (2 n + 1 = 257 words: within the 296 of an 8 x 32 table).
CAL_RECORD_MAX_N_CURVE = 128
#: A curve record's positions may run this fraction of the stroke past each stop: the curve must
#: reach past the stops for a mover resting on one, with its noise, to stay in range (PROTOCOL.md 6).
CAL_RECORD_CURVE_MARGIN = 0.05
#: ``kappa * i_max**2`` at most (the inductance falls to a fifth at i_max): a larger one is no coil.
CAL_RECORD_MAX_SATURATION = 4.0
_MODELS = (CAL_RECORD_MODEL_TABLE, CAL_RECORD_MODEL_CURVE)
_HEADER = struct.Struct("<BBBBHxxIffffff")


def _f32(v: float) -> float:
    return float(np.float32(v))


def n_words_for(n_l: int, n_i: int, model: int = CAL_RECORD_MODEL_TABLE) -> int:
    """Data words of a record: an ``n_l`` x ``n_i`` table's axes and cells, or a curve's
    ``kappa`` and ``n_l`` knots of ``(L_u, x)``."""
    if int(model) == CAL_RECORD_MODEL_CURVE:
        return 2 * int(n_l) + 1
    return int(n_l) + int(n_i) + int(n_l) * int(n_i)


def record_bytes(header: CalBegin | InfoCalRecord, words: Sequence[float]) -> bytes:
    """The bytes the CRC covers: the packed header, then the data words as f32 LE."""
    head = _HEADER.pack(
        int(header.cal_rec_model),
        int(header.cal_rec_method),
        int(header.cal_rec_n_l),
        int(header.cal_rec_n_i),
        int(header.cal_rec_n_words),
        int(header.cal_rec_date_unix_s),
        header.cal_rec_l_min_h,
        header.cal_rec_l_max_h,
        header.cal_rec_i_max_a,
        header.cal_rec_stroke_min_m,
        header.cal_rec_stroke_max_m,
        header.cal_rec_frequency_hz,
    )
    return head + np.asarray(words, dtype="<f4").tobytes()


def record_crc32(header: CalBegin | InfoCalRecord, words: Sequence[float]) -> int:
    """CRC-32 (IEEE 802.3, reflected, init and final xor 0xFFFFFFFF: ``zlib.crc32``) of the record bytes."""
    return zlib.crc32(record_bytes(header, words)) & 0xFFFFFFFF


@dataclass(frozen=True)
class CalRecord:
    """One calibration record, values already rounded to f32 (what the wire carries).

    A table: ``position_m[j][k]`` is ``x`` at ``current_a[j]`` and ``inductance_h[k]``, the
    layout of ``TableCalibration.position_m_table``. A curve: ``inductance_h`` the de-saturated
    ``L_u`` knots, ``position_m`` one row of their positions, ``current_a`` empty and
    ``saturation_per_a2`` the ``kappa``. Build one with :meth:`table` or :meth:`curve`; read one
    back from frames with :meth:`from_words`.
    """

    method: int
    date_unix_s: int
    inductance_h: tuple[float, ...]
    current_a: tuple[float, ...]
    position_m: tuple[tuple[float, ...], ...]
    l_min_h: float
    l_max_h: float
    i_max_a: float
    stroke_min_m: float
    stroke_max_m: float
    frequency_hz: float
    model: int = CAL_RECORD_MODEL_TABLE
    saturation_per_a2: float = 0.0

    @classmethod
    def curve(
        cls,
        inductance_h: Sequence[float],
        position_m: Sequence[float],
        saturation_per_a2: float,
        *,
        i_max_a: float,
        stroke_min_m: float,
        stroke_max_m: float,
        frequency_hz: float,
        method: int = CalMethod.SELF_CALIBRATION,
        date_unix_s: int = 0,
        l_min_h: float | None = None,
        l_max_h: float | None = None,
    ) -> CalRecord:
        """A record of a de-saturated curve (knots ``(L_u, x)``, ``kappa``); the box's inductance
        range defaults to the knots' (no check here: :func:`check_record` judges)."""
        lh = tuple(_f32(v) for v in inductance_h)
        xs = tuple(_f32(v) for v in position_m)
        return cls(
            method=int(method),
            date_unix_s=int(date_unix_s),
            inductance_h=lh,
            current_a=(),
            position_m=(xs,),
            l_min_h=_f32(lh[0] if l_min_h is None else l_min_h),
            l_max_h=_f32(lh[-1] if l_max_h is None else l_max_h),
            i_max_a=_f32(i_max_a),
            stroke_min_m=_f32(stroke_min_m),
            stroke_max_m=_f32(stroke_max_m),
            frequency_hz=_f32(frequency_hz),
            model=CAL_RECORD_MODEL_CURVE,
            saturation_per_a2=_f32(saturation_per_a2),
        )

    @classmethod
    def table(
        cls,
        inductance_h: Sequence[float],
        current_a: Sequence[float],
        position_m: Sequence[Sequence[float]],
        *,
        stroke_min_m: float,
        stroke_max_m: float,
        frequency_hz: float,
        method: int = CalMethod.SELF_CALIBRATION,
        date_unix_s: int = 0,
        l_min_h: float | None = None,
        l_max_h: float | None = None,
        i_max_a: float | None = None,
    ) -> CalRecord:
        """A record of a table; the validity box defaults to the grid's extent (no check here:
        :func:`check_record` judges, as the board will)."""
        lh = tuple(_f32(v) for v in inductance_h)
        ia = tuple(_f32(v) for v in current_a)
        rows = tuple(tuple(_f32(v) for v in row) for row in position_m)
        return cls(
            method=int(method),
            date_unix_s=int(date_unix_s),
            inductance_h=lh,
            current_a=ia,
            position_m=rows,
            l_min_h=_f32(lh[0] if l_min_h is None else l_min_h),
            l_max_h=_f32(lh[-1] if l_max_h is None else l_max_h),
            i_max_a=_f32(ia[-1] if i_max_a is None else i_max_a),
            stroke_min_m=_f32(stroke_min_m),
            stroke_max_m=_f32(stroke_max_m),
            frequency_hz=_f32(frequency_hz),
        )

    @property
    def n_l(self) -> int:
        return len(self.inductance_h)

    @property
    def n_i(self) -> int:
        return 1 if self.model == CAL_RECORD_MODEL_CURVE else len(self.current_a)

    @property
    def n_words(self) -> int:
        return len(self.words())

    def words(self) -> tuple[float, ...]:
        """The data words: a table's L axis, I axis, then the rows (current by current); a
        curve's kappa, L_u knots, then x knots."""
        cells = tuple(v for row in self.position_m for v in row)
        if self.model == CAL_RECORD_MODEL_CURVE:
            return (self.saturation_per_a2,) + self.inductance_h + cells
        return self.inductance_h + self.current_a + cells

    def begin(self, crc32: int | None = None) -> CalBegin:
        """CMD_CAL_BEGIN of this record (``crc32`` overrides the true CRC, for tests of the board)."""
        head = CalBegin(
            cal_rec_model=self.model,
            cal_rec_method=self.method,
            cal_rec_n_l=self.n_l,
            cal_rec_n_i=self.n_i,
            cal_rec_n_words=self.n_words,
            cal_rec_date_unix_s=self.date_unix_s,
            cal_rec_crc32=0,
            cal_rec_l_min_h=self.l_min_h,
            cal_rec_l_max_h=self.l_max_h,
            cal_rec_i_max_a=self.i_max_a,
            cal_rec_stroke_min_m=self.stroke_min_m,
            cal_rec_stroke_max_m=self.stroke_max_m,
            cal_rec_frequency_hz=self.frequency_hz,
        )
        crc = self.crc32() if crc32 is None else int(crc32)
        return CalBegin(**{**head.__dict__, "cal_rec_crc32": crc})

    def crc32(self) -> int:
        # The header's own CRC field is not part of the record bytes, so any value will do here.
        return record_crc32(self.begin(crc32=0), self.words())

    def data_frames(self) -> list[CalData]:
        w = self.words()
        n = CAL_DATA_WORDS_PER_FRAME
        return [CalData.of(k, w[k : k + n]) for k in range(0, len(w), n)]  # type: ignore[misc]

    def commit(self) -> CalCommit:
        return CalCommit(int(CalAction.COMMIT), self.crc32())

    def info_page(self, last_write_status: int = CalRecordStatus.OK) -> InfoCalRecord:
        """INFO page 3 announcing this record as stored."""
        b = self.begin()
        return InfoCalRecord(
            cal_rec_present=1,
            **{k: v for k, v in b.__dict__.items()},
            cal_last_write_status=int(last_write_status),
        )

    @classmethod
    def from_words(cls, header: CalBegin | InfoCalRecord, words: Sequence[float]) -> CalRecord:
        """The record a header and its data words describe; ``ValueError`` if the lengths disagree."""
        n_l, n_i, model = int(header.cal_rec_n_l), int(header.cal_rec_n_i), int(header.cal_rec_model)
        need = n_words_for(n_l, n_i, model)
        if int(header.cal_rec_n_words) != need or len(words) != need:
            raise ValueError(
                f"record of {n_l} x {n_i} points needs {need} words; header says "
                f"{header.cal_rec_n_words}, got {len(words)}"
            )
        w = tuple(_f32(v) for v in words)
        kappa = 0.0
        lh: tuple[float, ...]
        ia: tuple[float, ...]
        rows: tuple[tuple[float, ...], ...]
        if model == CAL_RECORD_MODEL_CURVE:
            kappa, lh, ia, rows = w[0], w[1 : 1 + n_l], (), (w[1 + n_l : 1 + 2 * n_l],)
        else:
            lh, ia = w[:n_l], w[n_l : n_l + n_i]
            rows = tuple(w[n_l + n_i + j * n_l : n_l + n_i + (j + 1) * n_l] for j in range(n_i))
        return cls(
            method=int(header.cal_rec_method),
            date_unix_s=int(header.cal_rec_date_unix_s),
            inductance_h=lh,
            current_a=ia,
            position_m=rows,
            l_min_h=_f32(header.cal_rec_l_min_h),
            l_max_h=_f32(header.cal_rec_l_max_h),
            i_max_a=_f32(header.cal_rec_i_max_a),
            stroke_min_m=_f32(header.cal_rec_stroke_min_m),
            stroke_max_m=_f32(header.cal_rec_stroke_max_m),
            frequency_hz=_f32(header.cal_rec_frequency_hz),
            model=model,
            saturation_per_a2=kappa,
        )


def check_header(header: CalBegin | InfoCalRecord) -> CalRecordStatus:
    """What CMD_CAL_BEGIN alone can already refuse: an unknown model or method, bad dimensions."""
    model = int(header.cal_rec_model)
    if model not in _MODELS or int(header.cal_rec_method) not in {int(m) for m in CalMethod}:
        return CalRecordStatus.UNSUPPORTED
    n_l, n_i = int(header.cal_rec_n_l), int(header.cal_rec_n_i)
    if model == CAL_RECORD_MODEL_CURVE:
        dims_ok = CAL_RECORD_MIN_POINTS <= n_l <= CAL_RECORD_MAX_N_CURVE and n_i == 1
    else:
        dims_ok = (
            CAL_RECORD_MIN_POINTS <= n_l <= CAL_RECORD_MAX_N_L and CAL_RECORD_MIN_POINTS <= n_i <= CAL_RECORD_MAX_N_I
        )
    if not (dims_ok and int(header.cal_rec_n_words) == n_words_for(n_l, n_i, model)):
        return CalRecordStatus.BAD_LENGTH
    return CalRecordStatus.OK


def check_record(header: CalBegin | InfoCalRecord, words: Sequence[float]) -> CalRecordStatus:
    """The board's verdict on a record (PROTOCOL.md 4.8), in this order of precedence:

    unsupported model or method; bad length (dimensions, ``n_words``, words received); CRC
    mismatch; out of range (a non-finite value, an empty validity box, a frequency <= 0, an
    axis outside the box, a position outside the stroke); not monotone (an axis not strictly
    increasing, a row not strictly monotonic in L or not in the same direction as the others).
    A curve's positions may run :data:`CAL_RECORD_CURVE_MARGIN` of the stroke past each stop, and
    its ``kappa`` must be >= 0 with ``kappa i_max**2 <=`` :data:`CAL_RECORD_MAX_SATURATION`.
    """
    status = check_header(header)
    if status is not CalRecordStatus.OK:
        return status
    if len(words) != int(header.cal_rec_n_words):
        return CalRecordStatus.BAD_LENGTH
    if record_crc32(header, words) != int(header.cal_rec_crc32):
        return CalRecordStatus.CRC_MISMATCH
    rec = CalRecord.from_words(header, words)
    box = (rec.l_min_h, rec.l_max_h, rec.i_max_a, rec.stroke_min_m, rec.stroke_max_m, rec.frequency_hz)
    if not all(math.isfinite(v) for v in box + rec.words()):
        return CalRecordStatus.OUT_OF_RANGE
    if not (rec.l_min_h < rec.l_max_h and rec.i_max_a >= 0 and rec.stroke_min_m < rec.stroke_max_m):
        return CalRecordStatus.OUT_OF_RANGE
    if rec.frequency_hz <= 0:
        return CalRecordStatus.OUT_OF_RANGE
    lh, ia = np.asarray(rec.inductance_h), np.asarray(rec.current_a)
    table = np.asarray(rec.position_m)
    if rec.model == CAL_RECORD_MODEL_CURVE:
        kappa = rec.saturation_per_a2
        if not (kappa >= 0 and kappa * rec.i_max_a**2 <= CAL_RECORD_MAX_SATURATION):
            return CalRecordStatus.OUT_OF_RANGE
        if not np.all(np.diff(lh) > 0):
            return CalRecordStatus.NOT_MONOTONE
        if lh[0] < rec.l_min_h or lh[-1] > rec.l_max_h:
            return CalRecordStatus.OUT_OF_RANGE
        margin = CAL_RECORD_CURVE_MARGIN * (rec.stroke_max_m - rec.stroke_min_m)
        if np.any(table < rec.stroke_min_m - margin) or np.any(table > rec.stroke_max_m + margin):
            return CalRecordStatus.OUT_OF_RANGE
        d = np.diff(table[0])
        return CalRecordStatus.OK if (np.all(d > 0) or np.all(d < 0)) else CalRecordStatus.NOT_MONOTONE
    if not (np.all(np.diff(lh) > 0) and np.all(np.diff(ia) > 0)):
        return CalRecordStatus.NOT_MONOTONE
    if lh[0] < rec.l_min_h or lh[-1] > rec.l_max_h or ia[0] < 0 or ia[-1] > rec.i_max_a:
        return CalRecordStatus.OUT_OF_RANGE
    if np.any(table < rec.stroke_min_m) or np.any(table > rec.stroke_max_m):
        return CalRecordStatus.OUT_OF_RANGE
    d = np.diff(table, axis=1)
    if not (np.all(d > 0) or np.all(d < 0)):
        return CalRecordStatus.NOT_MONOTONE
    return CalRecordStatus.OK
