"""Shared helpers for tests/protocol: hypothesis strategies derived from the DBC, tool loading.

Strategies draw *raw* field values within each signal's DBC range and derive the
physical value as cantools does (raw * scale + offset), so a generated message
is exactly representable and round trips compare with ``==``.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import struct
import sys
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

from solenoid_protocol import codec
from tests.hypothesis_budget import examples

REPO = Path(__file__).resolve().parents[2]
PROTOCOL_DIR = REPO / "protocol"

# Hypothesis settings for this directory: no deadline (CI machines stall), a fixed
# example budget that keeps the whole protocol suite well under a minute (a quarter of it in
# `make test`: tests/hypothesis_budget.py).
SETTINGS = settings(max_examples=examples(150), deadline=None, suppress_health_check=[HealthCheck.too_slow])
FEW = settings(max_examples=examples(40), deadline=None, suppress_health_check=[HealthCheck.too_slow])

DB = codec.load_dbc()

NON_SAMPLES_CLASSES = (
    codec.Fault,
    codec.SetDrive,
    codec.SetExcitation,
    codec.StreamControl,
    codec.SetWatchdog,
    codec.KeepAlive,
    codec.ClearFaults,
    codec.RequestInfo,
    codec.CalBegin,
    codec.CalData,
    codec.CalCommit,
    codec.CalStatus,
    codec.Status,
    codec.InfoIdentity,
    codec.InfoScaling,
    codec.InfoCalibration,
    codec.InfoCalRecord,
    codec.InfoCalData,
)
# Fields whose only decodable value is the protocol version.
VERSION_FIELDS = {"protocol_version", "info_protocol_version"}


def load_tool(name: str):
    """Import protocol/tools/<name>.py (the tools are scripts, not a package)."""
    path = PROTOCOL_DIR / "tools" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"_protocol_tool_{name}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def dbc_message(cls):
    return DB.get_message_by_name(cls.DBC_NAME)


def signals_of(cls) -> dict:
    """DBC signals behind the dataclass fields of ``cls`` (one INFO page for INFO classes)."""
    msg = dbc_message(cls)
    by_name = {s.name: s for s in msg.signals}
    return {f.name: by_name[f.name] for f in dataclasses.fields(cls)}


def f32_inward(lo: float, hi: float) -> tuple[float, float]:
    """The float32-representable interval inside [lo, hi]."""
    flo, fhi = np.float32(lo), np.float32(hi)
    if float(flo) < lo:
        flo = np.nextafter(flo, np.float32(np.inf))
    if float(fhi) > hi:
        fhi = np.nextafter(fhi, np.float32(-np.inf))
    return float(flo), float(fhi)


def raw_bounds(sig) -> tuple[int, int]:
    """Raw integer range of an integer signal: its DBC range intersected with its bit width."""
    if sig.is_signed:
        bit_lo, bit_hi = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    else:
        bit_lo, bit_hi = 0, (1 << sig.length) - 1
    lo = math.ceil((sig.minimum - sig.offset) / sig.scale - 1e-9)
    hi = math.floor((sig.maximum - sig.offset) / sig.scale + 1e-9)
    return max(lo, bit_lo), min(hi, bit_hi)


def raw_strategy(sig):
    if sig.is_float:
        lo, hi = f32_inward(sig.minimum, sig.maximum)
        return st.floats(lo, hi, width=32, allow_nan=False, allow_infinity=False)
    lo, hi = raw_bounds(sig)
    return st.integers(lo, hi)


def to_physical(sig, raw, as_int: bool):
    if sig.is_float:
        return float(raw)
    if as_int:
        return int(raw * sig.scale + sig.offset)
    return raw * sig.scale + sig.offset


def f32_bits(x: float) -> int:
    return struct.unpack("<I", struct.pack("<f", x))[0]


@st.composite
def message_and_raw(draw, cls, versions_ok: bool = True):
    """(message instance, {signal: raw}) for a non-SAMPLES message class."""
    sigs = signals_of(cls)
    raws, kwargs = {}, {}
    for f in dataclasses.fields(cls):
        sig = sigs[f.name]
        raw = 1 if (versions_ok and f.name in VERSION_FIELDS) else draw(raw_strategy(sig))
        raws[f.name] = raw
        kwargs[f.name] = to_physical(sig, raw, f.type in ("int", int))
    return cls(**kwargs), raws


@st.composite
def samples_and_raw(draw):
    seq = draw(st.integers(0, 255))
    index = draw(st.integers(0, codec.SAMPLES_INDEX_MODULO - 1))
    codes = st.lists(st.integers(0, codec.ADC_CODE_MAX), min_size=20, max_size=20)
    v, i = draw(codes), draw(codes)
    raws = {"seq": seq, "sample_index": index}
    for k in range(20):
        raws[f"v_{k:02d}"] = v[k]
        raws[f"i_{k:02d}"] = i[k]
    return codec.SamplesFrame(seq, index, np.array(v, dtype=np.uint16), np.array(i, dtype=np.uint16)), raws


def any_message():
    """Any valid message of protocol v1 (every class, SAMPLES included)."""
    return st.one_of(
        [message_and_raw(c).map(lambda t: t[0]) for c in NON_SAMPLES_CLASSES] + [samples_and_raw().map(lambda t: t[0])]
    )


node_ids = st.integers(0, codec.NODE_COUNT - 1)
