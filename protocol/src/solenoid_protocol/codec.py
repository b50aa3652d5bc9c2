"""Protocol v1 codec: frames <-> typed messages, driven by the DBC.

The DBC shipped in ``data/solenoid_v1.dbc`` is the single source of truth for the
CAN layout. Low-rate frames (STATUS, FAULT, INFO, commands) are encoded and
decoded by :mod:`cantools` reading that DBC; this module only adds strict range
checks, typed dataclasses whose field names *are* the DBC signal names, and the
exception tree of :mod:`solenoid_protocol.errors`.

SAMPLES, the hot path, is decoded with numpy. The fast path is not written by
hand: at import the DBC's SAMPLES signals are checked to form one dense array
of 12-bit little-endian fields (v_00, i_00, v_01, ...), and the numpy slicing is
derived from those start bits; ``tests/protocol`` prove it equal to cantools.

Arbitration identifiers are ``base + node_id`` with ``node_id`` in 0..31; the
base (a message type in the upper 6 bits) sets CAN priority: FAULT < commands <
SAMPLES < STATUS < INFO (lower wins).
"""

from __future__ import annotations

import dataclasses
import enum
import math
import numbers
from collections.abc import Iterable
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from typing import ClassVar, cast

import cantools
import numpy as np
from numpy.typing import ArrayLike

from .errors import (
    DecodeError,
    EncodeRangeError,
    FieldRangeError,
    FrameLengthError,
    UnknownFrameError,
    UnsupportedVersionError,
)

__all__ = [
    "PROTOCOL_VERSION",
    "SUPPORTED_VERSIONS",
    "NODE_COUNT",
    "load_dbc",
    "dbc_path",
    "all_nodes_dbc_path",
    "MessageType",
    "BoardState",
    "DriveMode",
    "FaultCode",
    "fault_names",
    "RejectCode",
    "InfoPage",
    "INFO_ALL_PAGES",
    "CAL_MODEL_QUADRATIC",
    "CAL_RECORD_MODEL_TABLE",
    "CAL_RECORD_MODEL_CURVE",
    "CAL_DATA_WORDS_PER_FRAME",
    "CalMethod",
    "CalRecordStatus",
    "CalAction",
    "CalStage",
    "make_arbitration_id",
    "split_arbitration_id",
    "Fault",
    "SetDrive",
    "SetExcitation",
    "StreamControl",
    "SetWatchdog",
    "KeepAlive",
    "ClearFaults",
    "RequestInfo",
    "CalBegin",
    "CalData",
    "CalCommit",
    "CalStatus",
    "Status",
    "InfoIdentity",
    "InfoScaling",
    "InfoCalibration",
    "InfoCalRecord",
    "InfoCalData",
    "InfoPageMsg",
    "SamplesFrame",
    "Message",
    "COMMAND_TYPES",
    "encode_message",
    "encode",
    "decode",
    "samples_layout",
    "SAMPLES_PER_FRAME",
    "SAMPLES_INDEX_MODULO",
    "ADC_CODE_MAX",
    "SamplesBatch",
    "decode_samples_batch",
    "decode_samples",
    "encode_samples_batch",
    "encode_samples",
    "BoardInfo",
    "InfoAssembler",
    "codes_to_si",
]

PROTOCOL_VERSION = 1
SUPPORTED_VERSIONS = (1,)
NODE_COUNT = 32
NODE_MASK = 0x1F


@lru_cache(maxsize=1)
def load_dbc() -> cantools.database.can.Database:
    """The protocol v1 database (parsed once)."""
    with resources.as_file(resources.files(__package__) / "data" / "solenoid_v1.dbc") as path:
        # load_file returns a CAN or a diagnostics database by file type; a .dbc is always CAN.
        return cast(cantools.database.can.Database, cantools.database.load_file(str(path), strict=True))


def dbc_path() -> str:
    """Filesystem path of the shipped DBC (for ``cantools``/firmware tooling)."""
    return str(resources.files(__package__) / "data" / "solenoid_v1.dbc")


def all_nodes_dbc_path() -> str:
    """Path of the derived DBC with every message at every node's identifier (``CMD_SET_DRIVE_N1`` = 0x081).

    For tools that match identifiers exactly (``cantools decode``/``monitor``); generated from
    :func:`dbc_path`'s file by ``protocol/tools/make_all_nodes_dbc.py``.
    """
    return str(resources.files(__package__) / "data" / "solenoid_v1_all_nodes.dbc")


class MessageType(enum.IntEnum):
    """Identifier base of each message; ``arbitration_id = base | node_id``."""

    FAULT = 0x020
    CMD_SET_DRIVE = 0x080
    CMD_SET_EXCITATION = 0x0A0
    CMD_STREAM = 0x0C0
    CMD_WATCHDOG = 0x0E0
    CMD_KEEPALIVE = 0x100
    CMD_CLEAR_FAULTS = 0x120
    CMD_REQUEST_INFO = 0x140
    # The calibration record write (PROTOCOL.md 4.8): the least urgent commands, still ahead of
    # the sample stream; the board's answer follows the stream (a write is rare and paced).
    CMD_CAL_BEGIN = 0x160
    CMD_CAL_DATA = 0x180
    CMD_CAL_COMMIT = 0x1A0
    SAMPLES = 0x200
    CAL_STATUS = 0x220
    STATUS = 0x400
    INFO = 0x600


class BoardState(enum.IntEnum):
    BOOTING = 0
    IDLE = 1
    STREAMING = 2
    FAULT = 3
    WATCHDOG_TIMEOUT = 4


class DriveMode(enum.IntEnum):
    OFF = 0
    VOLTAGE = 1
    CURRENT = 2


class FaultCode(enum.IntEnum):
    OVER_CURRENT = 1
    OVER_TEMPERATURE = 2
    ADC_SATURATION = 3
    SUPPLY_LIMIT = 4
    WATCHDOG_TIMEOUT = 5
    INTERNAL = 6

    @property
    def bit(self) -> int:
        return 1 << (self.value - 1)


def fault_names(bits: int) -> list[str]:
    """Names of the faults set in a ``fault_bits`` field."""
    return [c.name.lower() for c in FaultCode if bits & c.bit]


class RejectCode(enum.IntEnum):
    NONE = 0
    MALFORMED = 1
    OUT_OF_RANGE = 2
    NOT_ALLOWED_IN_STATE = 3
    UNSUPPORTED = 4


class InfoPage(enum.IntEnum):
    IDENTITY = 0
    SCALING = 1
    CALIBRATION = 2
    CAL_RECORD = 3
    CAL_DATA = 4


INFO_ALL_PAGES = 255
CAL_MODEL_QUADRATIC = 1
#: ``cal_rec_model`` of a table x(L, I) (PROTOCOL.md 4.8).
CAL_RECORD_MODEL_TABLE = 1
#: ``cal_rec_model`` of a de-saturated curve x(L_u) with a saturation law L = L_u / (1 + kappa I**2)
#: (PROTOCOL.md 4.8; what ``solenoid-calibrate --self`` measures, stored without resampling loss).
CAL_RECORD_MODEL_CURVE = 2
#: f32 words of record data in one CMD_CAL_DATA frame or INFO page 4 frame.
CAL_DATA_WORDS_PER_FRAME = 15


class CalMethod(enum.IntEnum):
    """How a calibration record was made (``cal_rec_method``)."""

    NONE = 0
    FACTORY_QUADRATIC = 1
    SELF_CALIBRATION = 2
    POSITIONER = 3
    DC_SWEEP = 4


class CalRecordStatus(enum.IntEnum):
    """The board's verdict on a calibration record write (``cal_record_status``)."""

    OK = 0
    CRC_MISMATCH = 1
    NOT_MONOTONE = 2
    OUT_OF_RANGE = 3
    BAD_LENGTH = 4
    BUSY = 5
    NO_TRANSFER = 6
    UNSUPPORTED = 7


class CalAction(enum.IntEnum):
    ABORT = 0
    COMMIT = 1
    ERASE = 2


class CalStage(enum.IntEnum):
    """Which CMD_CAL_* command a CAL_STATUS answers."""

    BEGIN = 1
    DATA = 2
    COMMIT = 3


def make_arbitration_id(message_type: MessageType | int, node_id: int) -> int:
    """``base | node_id``; raises ``ValueError`` for a node outside 0..31."""
    if not 0 <= int(node_id) < NODE_COUNT:
        raise ValueError(f"node_id must be in 0..{NODE_COUNT - 1}, got {node_id}")
    return int(message_type) | int(node_id)


_BASES = {int(t): t for t in MessageType}


def split_arbitration_id(arbitration_id: int) -> tuple[MessageType, int]:
    """(message type, node id) of an 11-bit identifier; :class:`UnknownFrameError` otherwise."""
    mtype = _BASES.get(int(arbitration_id) & ~NODE_MASK)
    if mtype is None or not 0 <= int(arbitration_id) < 0x800:
        raise UnknownFrameError(int(arbitration_id))
    return mtype, int(arbitration_id) & NODE_MASK


# --------------------------------------------------------------------------- messages
@dataclass(frozen=True)
class _Msg:
    TYPE: ClassVar[MessageType]
    DBC_NAME: ClassVar[str]


@dataclass(frozen=True)
class Fault(_Msg):
    TYPE: ClassVar[MessageType] = MessageType.FAULT
    DBC_NAME: ClassVar[str] = "FAULT"
    fault_code: int
    fault_event: int
    fault_bits: int
    sample_counter: int


@dataclass(frozen=True)
class SetDrive(_Msg):
    TYPE: ClassVar[MessageType] = MessageType.CMD_SET_DRIVE
    DBC_NAME: ClassVar[str] = "CMD_SET_DRIVE"
    drive_mode: int
    voltage_setpoint_v: float = 0.0
    current_setpoint_a: float = 0.0


@dataclass(frozen=True)
class SetExcitation(_Msg):
    TYPE: ClassVar[MessageType] = MessageType.CMD_SET_EXCITATION
    DBC_NAME: ClassVar[str] = "CMD_SET_EXCITATION"
    exc_amplitude_v: float
    exc_frequency_hz: int


@dataclass(frozen=True)
class StreamControl(_Msg):
    TYPE: ClassVar[MessageType] = MessageType.CMD_STREAM
    DBC_NAME: ClassVar[str] = "CMD_STREAM"
    stream_action: int
    stream_rate_sps: int = 0


@dataclass(frozen=True)
class SetWatchdog(_Msg):
    TYPE: ClassVar[MessageType] = MessageType.CMD_WATCHDOG
    DBC_NAME: ClassVar[str] = "CMD_WATCHDOG"
    watchdog_timeout_ms: int


@dataclass(frozen=True)
class KeepAlive(_Msg):
    TYPE: ClassVar[MessageType] = MessageType.CMD_KEEPALIVE
    DBC_NAME: ClassVar[str] = "CMD_KEEPALIVE"
    keepalive_counter: int


@dataclass(frozen=True)
class ClearFaults(_Msg):
    TYPE: ClassVar[MessageType] = MessageType.CMD_CLEAR_FAULTS
    DBC_NAME: ClassVar[str] = "CMD_CLEAR_FAULTS"
    clear_mask: int = 0xFFFF


@dataclass(frozen=True)
class RequestInfo(_Msg):
    TYPE: ClassVar[MessageType] = MessageType.CMD_REQUEST_INFO
    DBC_NAME: ClassVar[str] = "CMD_REQUEST_INFO"
    info_page: int = INFO_ALL_PAGES


@dataclass(frozen=True)
class CalBegin(_Msg):
    """Start a calibration record write: the record's header (PROTOCOL.md 4.8)."""

    TYPE: ClassVar[MessageType] = MessageType.CMD_CAL_BEGIN
    DBC_NAME: ClassVar[str] = "CMD_CAL_BEGIN"
    cal_rec_model: int
    cal_rec_method: int
    cal_rec_n_l: int
    cal_rec_n_i: int
    cal_rec_n_words: int
    cal_rec_date_unix_s: int
    cal_rec_crc32: int
    cal_rec_l_min_h: float
    cal_rec_l_max_h: float
    cal_rec_i_max_a: float
    cal_rec_stroke_min_m: float
    cal_rec_stroke_max_m: float
    cal_rec_frequency_hz: float


@dataclass(frozen=True)
class _CalChunk(_Msg):
    """Up to 15 f32 words of record data starting at word ``cal_data_offset``."""

    cal_data_offset: int
    cal_data_count: int
    cal_data_00: float = 0.0
    cal_data_01: float = 0.0
    cal_data_02: float = 0.0
    cal_data_03: float = 0.0
    cal_data_04: float = 0.0
    cal_data_05: float = 0.0
    cal_data_06: float = 0.0
    cal_data_07: float = 0.0
    cal_data_08: float = 0.0
    cal_data_09: float = 0.0
    cal_data_10: float = 0.0
    cal_data_11: float = 0.0
    cal_data_12: float = 0.0
    cal_data_13: float = 0.0
    cal_data_14: float = 0.0

    @classmethod
    def of(cls, offset: int, words: Iterable[float]) -> _CalChunk:
        """The chunk holding ``words`` (at most 15) from word ``offset``; unused words are 0."""
        values = [float(w) for w in words]
        if not 1 <= len(values) <= CAL_DATA_WORDS_PER_FRAME:
            raise ValueError(f"a chunk holds 1..{CAL_DATA_WORDS_PER_FRAME} words, got {len(values)}")
        padded = values + [0.0] * (CAL_DATA_WORDS_PER_FRAME - len(values))
        return cls(int(offset), len(values), *padded)

    @property
    def words(self) -> tuple[float, ...]:
        """The ``cal_data_count`` words this chunk carries (fewer if the count exceeds 15)."""
        n = min(int(self.cal_data_count), CAL_DATA_WORDS_PER_FRAME)
        return tuple(getattr(self, f"cal_data_{k:02d}") for k in range(n))


@dataclass(frozen=True)
class CalData(_CalChunk):
    TYPE: ClassVar[MessageType] = MessageType.CMD_CAL_DATA
    DBC_NAME: ClassVar[str] = "CMD_CAL_DATA"


@dataclass(frozen=True)
class CalCommit(_Msg):
    TYPE: ClassVar[MessageType] = MessageType.CMD_CAL_COMMIT
    DBC_NAME: ClassVar[str] = "CMD_CAL_COMMIT"
    cal_action: int
    cal_rec_crc32: int = 0


@dataclass(frozen=True)
class CalStatus(_Msg):
    TYPE: ClassVar[MessageType] = MessageType.CAL_STATUS
    DBC_NAME: ClassVar[str] = "CAL_STATUS"
    cal_stage: int
    cal_record_status: int
    cal_words_received: int
    cal_rec_crc32: int


@dataclass(frozen=True)
class Status(_Msg):
    TYPE: ClassVar[MessageType] = MessageType.STATUS
    DBC_NAME: ClassVar[str] = "STATUS"
    protocol_version: int
    state: int
    drive_mode: int
    fault_bits: int
    voltage_setpoint_v: float
    current_setpoint_a: float
    exc_amplitude_v: float
    exc_frequency_hz: int
    stream_rate_sps: int
    board_temperature_c: float
    tx_overruns: int
    cmd_accepted: int
    cmd_rejected: int
    last_reject_code: int
    boot_id: int
    sample_counter: int
    watchdog_timeout_ms: int
    heartbeat_seq: int


@dataclass(frozen=True)
class InfoIdentity(_Msg):
    TYPE: ClassVar[MessageType] = MessageType.INFO
    DBC_NAME: ClassVar[str] = "INFO"
    PAGE: ClassVar[int] = InfoPage.IDENTITY
    n_pages: int
    info_protocol_version: int
    fw_major: int
    fw_minor: int
    fw_patch: int
    adc_bits: int
    samples_per_frame: int
    serial_number: int
    adc_rate_sps: int
    info_stream_rate_sps: int
    info_exc_amplitude_v: float
    info_exc_frequency_hz: float


@dataclass(frozen=True)
class InfoScaling(_Msg):
    TYPE: ClassVar[MessageType] = MessageType.INFO
    DBC_NAME: ClassVar[str] = "INFO"
    PAGE: ClassVar[int] = InfoPage.SCALING
    voltage_scale_v_per_lsb: float
    voltage_offset_lsb: float
    current_scale_a_per_lsb: float
    current_offset_lsb: float
    voltage_limit_v: float
    current_limit_a: float
    dac_period_s: float
    #: Instant of a frame's last sample -> start of its transmission (s), at the stream rate in
    #: effect: what a receiver subtracts when it places samples in time from arrival times.
    sample_latency_s: float = 0.0


@dataclass(frozen=True)
class InfoCalibration(_Msg):
    TYPE: ClassVar[MessageType] = MessageType.INFO
    DBC_NAME: ClassVar[str] = "INFO"
    PAGE: ClassVar[int] = InfoPage.CALIBRATION
    cal_model: int
    cal_a_m_per_h2: float
    cal_b_m_per_h: float
    cal_c_m: float
    alpha: float
    spring_k_n_per_m: float
    mass_kg: float
    x0_m: float
    r_nominal_ohm: float
    r_reference_c: float
    stroke_min_m: float
    stroke_max_m: float
    l_min_h: float
    l_max_h: float
    cal_frequency_hz: float


@dataclass(frozen=True)
class InfoCalRecord(_Msg):
    """INFO page 3: the header of the stored calibration record (or ``cal_rec_present = 0``)."""

    TYPE: ClassVar[MessageType] = MessageType.INFO
    DBC_NAME: ClassVar[str] = "INFO"
    PAGE: ClassVar[int] = InfoPage.CAL_RECORD
    cal_rec_present: int
    cal_rec_model: int = 0
    cal_rec_method: int = 0
    cal_rec_n_l: int = 0
    cal_rec_n_i: int = 0
    cal_rec_n_words: int = 0
    cal_rec_date_unix_s: int = 0
    cal_rec_crc32: int = 0
    cal_rec_l_min_h: float = 0.0
    cal_rec_l_max_h: float = 0.0
    cal_rec_i_max_a: float = 0.0
    cal_rec_stroke_min_m: float = 0.0
    cal_rec_stroke_max_m: float = 0.0
    cal_rec_frequency_hz: float = 0.0
    cal_last_write_status: int = 0


@dataclass(frozen=True)
class InfoCalData(_CalChunk):
    """INFO page 4: one chunk of the stored record's data (as many frames as the data needs)."""

    TYPE: ClassVar[MessageType] = MessageType.INFO
    DBC_NAME: ClassVar[str] = "INFO"
    PAGE: ClassVar[int] = InfoPage.CAL_DATA


InfoPageMsg = InfoIdentity | InfoScaling | InfoCalibration | InfoCalRecord | InfoCalData
_INFO_PAGES: dict[int, type] = {
    c.PAGE: c for c in (InfoIdentity, InfoScaling, InfoCalibration, InfoCalRecord, InfoCalData)
}
#: The pages every protocol v1 board sends (a board of the first release sends only these).
_BASE_PAGES = (InfoPage.IDENTITY, InfoPage.SCALING, InfoPage.CALIBRATION)


@dataclass(frozen=True)
class SamplesFrame(_Msg):
    """One SAMPLES frame: raw ADC codes of consecutive (v, i) pairs."""

    TYPE: ClassVar[MessageType] = MessageType.SAMPLES
    DBC_NAME: ClassVar[str] = "SAMPLES"
    seq: int
    sample_index: int  # index of the first sample, modulo 2**24
    v_codes: np.ndarray = field(compare=False)
    i_codes: np.ndarray = field(compare=False)

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, SamplesFrame)
            and self.seq == other.seq
            and self.sample_index == other.sample_index
            and np.array_equal(self.v_codes, other.v_codes)
            and np.array_equal(self.i_codes, other.i_codes)
        )


Message = (
    Fault
    | SetDrive
    | SetExcitation
    | StreamControl
    | SetWatchdog
    | KeepAlive
    | ClearFaults
    | RequestInfo
    | CalBegin
    | CalData
    | CalCommit
    | CalStatus
    | Status
    | InfoIdentity
    | InfoScaling
    | InfoCalibration
    | InfoCalRecord
    | InfoCalData
    | SamplesFrame
)
COMMAND_TYPES = (
    SetDrive,
    SetExcitation,
    StreamControl,
    SetWatchdog,
    KeepAlive,
    ClearFaults,
    RequestInfo,
    CalBegin,
    CalData,
    CalCommit,
)
_BY_TYPE: dict[MessageType, type] = {c.TYPE: c for c in (Fault, *COMMAND_TYPES, CalStatus, Status)}


# --------------------------------------------------------------------------- generic (cantools)
def _dbc_message(name: str) -> cantools.database.can.Message:
    return load_dbc().get_message_by_name(name)


def _check_encode_range(msg_name: str, values: dict, signals: Iterable[cantools.database.can.Signal]) -> dict:
    """Range-check ``values`` and return them as plain Python numbers for cantools.

    cantools takes anything without a ``.value`` attribute for a number only if it
    is a Python int/float (numpy scalars crash it) and treats a str as a choice
    name, so both are normalised or refused here.
    """
    plain = dict(values)
    for sig in signals:
        if sig.name not in values:
            continue
        value = values[sig.name]
        if isinstance(value, (str, bytes)) or not isinstance(value, (numbers.Real, np.generic)):
            raise EncodeRangeError(msg_name, sig.name, value, "type", float("nan"))
        try:
            fval = float(value)
        except (TypeError, ValueError):
            raise EncodeRangeError(msg_name, sig.name, value, "type", float("nan")) from None
        if not math.isfinite(fval):
            raise EncodeRangeError(msg_name, sig.name, value, "finite", float("inf"))
        if sig.minimum is not None and fval < sig.minimum:
            raise EncodeRangeError(msg_name, sig.name, value, "minimum", sig.minimum)
        if sig.maximum is not None and fval > sig.maximum:
            raise EncodeRangeError(msg_name, sig.name, value, "maximum", sig.maximum)
        if not sig.is_float and sig.scale == 1 and sig.offset == 0 and fval != int(fval):
            raise EncodeRangeError(msg_name, sig.name, value, "integer", int(fval))
        if (
            not sig.is_float
            and float(sig.scale).is_integer()
            and sig.scale > 1
            and (fval - sig.offset) % sig.scale != 0
        ):
            # e.g. STATUS.stream_rate_sps (10 S/s steps): an integer quantity must not be
            # silently rounded to a different integer.
            raise EncodeRangeError(msg_name, sig.name, value, "multiple", sig.scale)
        if sig.is_float or sig.scale != 1 or sig.offset != 0:
            plain[sig.name] = fval
        else:
            plain[sig.name] = int(fval)
    return plain


def encode_message(msg: Message) -> bytes:
    """Payload bytes of one message (no identifier). Strict range checks."""
    if isinstance(msg, SamplesFrame):
        return encode_samples(msg.seq, msg.sample_index, msg.v_codes, msg.i_codes)
    dbc_msg = _dbc_message(msg.DBC_NAME)
    values = {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)}
    if dbc_msg.is_multiplexed():  # only the INFO pages are, and each has a PAGE
        page = int(getattr(msg, "PAGE", -1))
        values["info_page"] = page
        signals = [s for s in dbc_msg.signals if s.multiplexer_ids in (None, [page])]
    else:
        signals = dbc_msg.signals
    values = _check_encode_range(msg.DBC_NAME, values, signals)
    try:
        return bytes(dbc_msg.encode(values, scaling=True, strict=True))
    except cantools.database.errors.EncodeError as err:  # pragma: no cover - guarded above
        raise EncodeRangeError(msg.DBC_NAME, "?", None, str(err), float("nan")) from err


def encode(msg: Message, node_id: int) -> tuple[int, bytes]:
    """(arbitration id, payload) for ``msg`` sent by/to ``node_id``."""
    return make_arbitration_id(msg.TYPE, node_id), encode_message(msg)


def _check_decode_range(msg_name: str, values: dict, signals: Iterable[cantools.database.can.Signal]) -> None:
    for sig in signals:
        if sig.name not in values:
            continue
        v = values[sig.name]
        lo = sig.minimum if sig.minimum is not None else -math.inf
        hi = sig.maximum if sig.maximum is not None else math.inf
        # Raw integers scaled by e.g. 2e-05 do not land exactly on the bound: allow half an LSB.
        tol = 0.0 if sig.is_float else abs(sig.scale) * 0.5
        if not (lo - tol <= v <= hi + tol):  # also rejects NaN
            raise FieldRangeError(msg_name, sig.name, v, lo, hi)


def decode(arbitration_id: int, data: bytes | bytearray | memoryview) -> tuple[int, Message]:
    """(node id, message) of one received frame, or a :class:`DecodeError`."""
    mtype, node = split_arbitration_id(arbitration_id)
    if mtype is MessageType.SAMPLES:
        return node, decode_samples(data)
    name = mtype.name  # the DBC message names are the MessageType names
    dbc_msg = _dbc_message(name)
    if len(data) != dbc_msg.length:
        raise FrameLengthError(name, dbc_msg.length, len(data))
    try:
        # Not a container message, so a dict; decode_choices=False keeps every value a number.
        values = cast("dict[str, float]", dbc_msg.decode(bytes(data), decode_choices=False, scaling=True))
    except (cantools.database.errors.DecodeError, KeyError, ValueError) as err:
        raise DecodeError(f"{name}: {err}") from err
    if mtype is MessageType.INFO:
        page = int(values.pop("info_page"))
        cls = _INFO_PAGES.get(page)
        if cls is None:
            raise DecodeError(f"INFO: unknown page {page}")
        signals = [s for s in dbc_msg.signals if s.multiplexer_ids == [page]]
    else:
        cls = _BY_TYPE[mtype]
        signals = dbc_msg.signals
    _check_decode_range(name, values, signals)
    kwargs = {}
    for f in dataclasses.fields(cls):
        v = values[f.name]
        kwargs[f.name] = int(v) if f.type in ("int", int) else float(v)
    msg = cls(**kwargs)
    if isinstance(msg, Status) and msg.protocol_version not in SUPPORTED_VERSIONS:
        raise UnsupportedVersionError("STATUS", msg.protocol_version, SUPPORTED_VERSIONS)
    if isinstance(msg, InfoIdentity) and msg.info_protocol_version not in SUPPORTED_VERSIONS:
        raise UnsupportedVersionError("INFO", msg.info_protocol_version, SUPPORTED_VERSIONS)
    return node, msg


# --------------------------------------------------------------------------- SAMPLES fast path
@dataclass(frozen=True)
class _SamplesLayout:
    """The SAMPLES layout as read from the DBC, verified to be a dense 12-bit array."""

    length: int
    seq_byte: int
    index_byte: int
    index_bits: int
    first_pair_byte: int
    n_pairs: int
    code_bits: int


@lru_cache(maxsize=1)
def samples_layout() -> _SamplesLayout:
    msg = _dbc_message("SAMPLES")
    sig = {s.name: s for s in msg.signals}

    def need(cond: bool, what: str) -> None:
        if not cond:
            raise RuntimeError(f"SAMPLES layout in the DBC is not the dense array the fast codec expects: {what}")

    seq, idx = sig["seq"], sig["sample_index"]
    need(seq.start % 8 == 0 and seq.length == 8, "seq must be a byte")
    need(idx.start % 8 == 0 and idx.length == 24, "sample_index must be 3 bytes")
    pairs = sorted(n for n in sig if n.startswith("v_"))
    n = len(pairs)
    first = sig["v_00"].start
    need(first % 8 == 0, "pairs must start on a byte boundary")
    for k in range(n):
        v, i = sig[f"v_{k:02d}"], sig[f"i_{k:02d}"]
        need(v.length == 12 and i.length == 12, "codes are 12-bit")
        need(v.start == first + 24 * k and i.start == first + 24 * k + 12, f"pair {k} not dense")
        need(v.byte_order == "little_endian" and not v.is_signed, "little-endian unsigned")
    need(first // 8 + 3 * n == msg.length, "pairs fill the frame")
    return _SamplesLayout(msg.length, seq.start // 8, idx.start // 8, idx.length, first // 8, n, 12)


SAMPLES_PER_FRAME = samples_layout().n_pairs
SAMPLES_INDEX_MODULO = 1 << samples_layout().index_bits
ADC_CODE_MAX = (1 << samples_layout().code_bits) - 1


@dataclass(frozen=True)
class SamplesBatch:
    """Many SAMPLES frames decoded at once (arrays along the first axis)."""

    seq: np.ndarray  # (n,) uint8
    sample_index: np.ndarray  # (n,) uint32, modulo 2**24
    v_codes: np.ndarray  # (n, 20) uint16
    i_codes: np.ndarray  # (n, 20) uint16


def decode_samples_batch(data: np.ndarray | bytes | Iterable[bytes]) -> SamplesBatch:
    """Decode ``n`` SAMPLES payloads given as an ``(n, 64)`` uint8 array (or bytes)."""
    lay = samples_layout()
    if isinstance(data, (bytes, bytearray, memoryview)):
        arr = np.frombuffer(data, dtype=np.uint8)
        if arr.size % lay.length:
            raise FrameLengthError("SAMPLES", lay.length, arr.size)
        arr = arr.reshape(-1, lay.length)
    elif isinstance(data, np.ndarray):
        arr = data
        if arr.ndim == 1 and arr.size == lay.length:  # one frame as a flat array
            arr = arr.reshape(1, lay.length)
        if arr.dtype != np.uint8 and arr.size:
            # Casting would wrap e.g. 300 to 44 silently: refuse anything that is not a byte.
            if (not np.issubdtype(arr.dtype, np.integer)) or arr.min() < 0 or arr.max() > 255:
                raise DecodeError(f"SAMPLES: payload array must hold integer byte values 0..255, got dtype {arr.dtype}")
    else:
        rows = list(data)
        for r in rows:
            if len(r) != lay.length:
                raise FrameLengthError("SAMPLES", lay.length, len(r))
        arr = np.frombuffer(b"".join(bytes(r) for r in rows), dtype=np.uint8).reshape(-1, lay.length)
    if arr.ndim != 2 or arr.shape[1] != lay.length:
        raise FrameLengthError("SAMPLES", lay.length, arr.shape[-1] if arr.ndim else 0)
    arr = arr.astype(np.uint8, copy=False)
    seq = arr[:, lay.seq_byte].copy()
    ib = arr[:, lay.index_byte : lay.index_byte + 3].astype(np.uint32)
    index = ib[:, 0] | (ib[:, 1] << 8) | (ib[:, 2] << 16)
    p = arr[:, lay.first_pair_byte :].reshape(arr.shape[0], lay.n_pairs, 3).astype(np.uint16)
    v = p[:, :, 0] | ((p[:, :, 1] & 0x0F) << 8)
    i = (p[:, :, 1] >> 4) | (p[:, :, 2] << 4)
    return SamplesBatch(seq, index, v, i)


# One 24-bit (v, i) pair as numpy sees it: a little-endian u16 (v's 12 bits, then i's low
# 4) followed by a byte (i's high 8). Only valid because samples_layout() proved the
# pairs dense, 12-bit and little-endian.
_PAIR_DTYPE = np.dtype([("lo", "<u2"), ("hi", "u1")])
assert _PAIR_DTYPE.itemsize == 3


def decode_samples(data: bytes | bytearray | memoryview) -> SamplesFrame:
    """Decode one SAMPLES payload (same result as row 0 of :func:`decode_samples_batch`)."""
    lay = samples_layout()
    if not isinstance(data, (bytes, bytearray)):
        data = bytes(data)
    if len(data) != lay.length:
        raise FrameLengthError("SAMPLES", lay.length, len(data))
    # Per-frame decode is dominated by numpy call overhead: a structured view needs
    # five array operations where the batch slicing needs a dozen.
    pairs = np.frombuffer(data, dtype=_PAIR_DTYPE, count=lay.n_pairs, offset=lay.first_pair_byte)
    lo = pairs["lo"]
    v = lo & 0x0FFF
    i = (lo >> 12) | (pairs["hi"].astype(np.uint16) << 4)
    k = lay.index_byte
    index = data[k] | (data[k + 1] << 8) | (data[k + 2] << 16)
    return SamplesFrame(data[lay.seq_byte], index, v, i)


def encode_samples_batch(seq: ArrayLike, sample_index: ArrayLike, v_codes: ArrayLike, i_codes: ArrayLike) -> np.ndarray:
    """Encode ``n`` frames; returns an ``(n, 64)`` uint8 array. Strict range checks."""
    lay = samples_layout()
    v = np.asarray(v_codes)
    i = np.asarray(i_codes)
    if v.ndim == 1:
        v, i = v[None, :], i[None, :]
    seq_a = np.atleast_1d(np.asarray(seq))
    idx_a = np.atleast_1d(np.asarray(sample_index))
    n = v.shape[0]
    if v.shape != (n, lay.n_pairs) or i.shape != (n, lay.n_pairs) or seq_a.shape != (n,) or idx_a.shape != (n,):
        raise EncodeRangeError("SAMPLES", "shape", (v.shape, i.shape), "shape", lay.n_pairs)
    for name, a, hi in (
        ("seq", seq_a, 255),
        ("sample_index", idx_a, SAMPLES_INDEX_MODULO - 1),
        ("v_codes", v, ADC_CODE_MAX),
        ("i_codes", i, ADC_CODE_MAX),
    ):
        if a.size and (not np.issubdtype(a.dtype, np.integer)):
            bad = ~np.isfinite(a) | (a != np.round(a))
            if np.any(bad):  # name the first offending value, not just the first value
                raise EncodeRangeError("SAMPLES", name, a[bad].flat[0], "integer", 0)
        if a.size and a.min() < 0:
            raise EncodeRangeError("SAMPLES", name, a.min(), "minimum", 0)
        if a.size and a.max() > hi:
            raise EncodeRangeError("SAMPLES", name, a.max(), "maximum", hi)
    out = np.zeros((n, lay.length), dtype=np.uint8)
    idx_u = idx_a.astype(np.uint32)
    out[:, lay.seq_byte] = seq_a.astype(np.uint8)
    out[:, lay.index_byte] = idx_u & 0xFF
    out[:, lay.index_byte + 1] = (idx_u >> 8) & 0xFF
    out[:, lay.index_byte + 2] = (idx_u >> 16) & 0xFF
    vu = v.astype(np.uint16)
    iu = i.astype(np.uint16)
    p = out[:, lay.first_pair_byte :].reshape(n, lay.n_pairs, 3)
    p[:, :, 0] = vu & 0xFF
    p[:, :, 1] = ((vu >> 8) & 0x0F) | ((iu & 0x0F) << 4)
    p[:, :, 2] = iu >> 4
    return out


def encode_samples(seq: int, sample_index: int, v_codes: ArrayLike, i_codes: ArrayLike) -> bytes:
    """Payload of one SAMPLES frame."""
    return bytes(encode_samples_batch(seq, sample_index, v_codes, i_codes)[0].tobytes())


# --------------------------------------------------------------------------- INFO assembly
@dataclass(frozen=True)
class BoardInfo:
    """A board's complete INFO record: identity, ADC scaling, nominal calibration, and the stored
    calibration record when the board has pages 3 and 4 (PROTOCOL.md 4.7).

    ``cal_record`` is None for a board that sends only pages 0..2 (``n_pages`` 3);
    ``cal_data`` holds the record's data words once every one arrived (None when the record is
    absent, or when the assembler gave up waiting for its pages: :meth:`InfoAssembler.partial`).
    """

    identity: InfoIdentity
    scaling: InfoScaling
    calibration: InfoCalibration
    cal_record: InfoCalRecord | None = None
    cal_data: tuple[float, ...] | None = None

    def pages(self) -> list[InfoPageMsg]:
        out: list[InfoPageMsg] = [self.identity, self.scaling, self.calibration]
        if self.cal_record is not None:
            out.append(self.cal_record)
            words = self.cal_data or ()
            for k in range(0, len(words), CAL_DATA_WORDS_PER_FRAME):
                out.append(cast(InfoCalData, InfoCalData.of(k, words[k : k + CAL_DATA_WORDS_PER_FRAME])))
        return out

    @property
    def record_complete(self) -> bool:
        """A stored record is announced and all its data words are here."""
        r = self.cal_record
        return r is not None and bool(r.cal_rec_present) and self.cal_data is not None

    def to_dict(self) -> dict:
        return {
            "identity": dataclasses.asdict(self.identity),
            "scaling": dataclasses.asdict(self.scaling),
            "calibration": dataclasses.asdict(self.calibration),
            "cal_record": None if self.cal_record is None else dataclasses.asdict(self.cal_record),
            "cal_data_words": None if self.cal_data is None else len(self.cal_data),
        }


class InfoAssembler:
    """Collects INFO pages (in any order) until a complete :class:`BoardInfo` exists.

    Complete means pages 0..2 and, when page 0 announces more than 3 pages, page 3 and (if it
    says a record is present) every data word its page-4 chunks must carry. A board that sends
    only pages 0..2 is complete without them, so an old board is never waited for. A newer board
    whose record pages go missing is the caller's to give up on: :meth:`partial` returns pages
    0..2 with what arrived of the record, and ``cal_data`` None.
    """

    def __init__(self) -> None:
        self._pages: dict[int, InfoPageMsg] = {}
        self._chunks: dict[int, tuple[float, ...]] = {}

    def add(self, page: InfoPageMsg) -> BoardInfo | None:
        if isinstance(page, InfoCalData):
            self._chunks[int(page.cal_data_offset)] = page.words
        else:
            if isinstance(page, InfoCalRecord):
                old = self._pages.get(InfoPage.CAL_RECORD)
                if old is not None and old != page:
                    self._chunks.clear()  # another record: its chunks are not the old one's
            self._pages[int(page.PAGE)] = page
        return self._assemble(partial=False)

    def partial(self) -> BoardInfo | None:
        """Pages 0..2 with whatever of the record arrived (``cal_data`` None unless complete)."""
        return self._assemble(partial=True)

    def _words(self, n_words: int) -> tuple[float, ...] | None:
        out: list[float | None] = [None] * n_words
        for off, words in self._chunks.items():
            for k, w in enumerate(words):
                if 0 <= off + k < n_words:
                    out[off + k] = w
        if any(w is None for w in out):
            return None
        return tuple(cast("list[float]", out))

    def _assemble(self, partial: bool) -> BoardInfo | None:
        if any(p not in self._pages for p in _BASE_PAGES):
            return None
        ident = cast(InfoIdentity, self._pages[InfoPage.IDENTITY])
        record = cast("InfoCalRecord | None", self._pages.get(InfoPage.CAL_RECORD))
        data = None
        if record is not None and record.cal_rec_present:
            data = self._words(int(record.cal_rec_n_words))
        if not partial and int(ident.n_pages) > InfoPage.CAL_RECORD:
            if record is None or (record.cal_rec_present and data is None):
                return None
        # _INFO_PAGES maps each page number to its class, so the casts restate what add() stored.
        return BoardInfo(
            ident,
            cast(InfoScaling, self._pages[InfoPage.SCALING]),
            cast(InfoCalibration, self._pages[InfoPage.CALIBRATION]),
            record,
            data,
        )

    def reset(self) -> None:
        self._pages.clear()
        self._chunks.clear()


def codes_to_si(v_codes: ArrayLike, i_codes: ArrayLike, scaling: InfoScaling) -> tuple[np.ndarray, np.ndarray]:
    """ADC codes -> (voltage_v, current_a) with the board's INFO scaling."""
    v = (np.asarray(v_codes, dtype=np.float64) - scaling.voltage_offset_lsb) * scaling.voltage_scale_v_per_lsb
    i = (np.asarray(i_codes, dtype=np.float64) - scaling.current_offset_lsb) * scaling.current_scale_a_per_lsb
    return v, i
