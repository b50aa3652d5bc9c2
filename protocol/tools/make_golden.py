#!/usr/bin/env python3
"""Write the golden test vectors of protocol v1 (JSON and a line-based text twin).

Each CAN vector is one frame: identifier, payload bytes, the decoded physical values
and the raw field values. Each payload vector is one Zenoh STATE v1 or TRUTH v1
payload (PROTOCOL.md section 6): its bytes, its values and their raw form.
``data/golden_vectors.json`` is for any language with a JSON parser;
``data/golden_vectors.txt`` carries the same vectors in a form a few lines of C can read
(``protocol/c/golden_check.c`` checks them against the C code cantools generates from the
DBC; ``protocol/c/state_check.c`` checks the payload vectors against
``protocol/c/solenoid_state.h``). Both are committed; ``tests/protocol`` checks the Python
codec reproduces them exactly and that this script would write them unchanged.

    python protocol/tools/make_golden.py                 # rewrite both files
    python protocol/tools/make_golden.py --check         # exit 1 if they are stale
    python protocol/tools/make_golden.py --c-fields DIR  # write DIR/golden_fields.h

Text format, one record per line, ``#`` starts a comment::

    V <message> <arbitration id, hex> <data length> <payload, hex>    a CAN frame
    P <STATE|TRUTH> <payload length> <payload, hex>                 a Zenoh payload
    S <field> <raw integer>              integer field
    F <field> <IEEE-754 bits, hex>       float field (f32)
    A <field> <n> <bits> <bits> ...      TRUTH array of n f32, as bits
    E                                    end of vector

The raw value of a float field is its bit pattern, so the C side compares bits
and not decimal text (and a NaN is a value like any other). In the JSON a
physical value that is NaN is written ``null``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import struct
import sys
from pathlib import Path

import numpy as np

from solenoid_protocol import calrecord, codec, payloads
from solenoid_protocol.codec import (
    CAL_MODEL_QUADRATIC,
    INFO_ALL_PAGES,
    BoardState,
    CalAction,
    CalCommit,
    CalData,
    CalRecordStatus,
    CalStage,
    CalStatus,
    ClearFaults,
    DriveMode,
    Fault,
    FaultCode,
    InfoCalData,
    InfoCalibration,
    InfoCalRecord,
    InfoIdentity,
    InfoPage,
    InfoScaling,
    KeepAlive,
    RejectCode,
    RequestInfo,
    SamplesFrame,
    SetDrive,
    SetExcitation,
    SetWatchdog,
    Status,
    StreamControl,
    load_dbc,
)

DATA_DIR = Path(codec.__file__).resolve().parent / "data"
JSON_PATH = DATA_DIR / "golden_vectors.json"
TXT_PATH = DATA_DIR / "golden_vectors.txt"
C_DATABASE_NAME = "solenoid_v1"  # cantools generate_c_source --database-name

_rng = np.random.default_rng(20160201)  # fixed: the vectors must not change between runs
_RANDOM_V = _rng.integers(0, 4096, 20)
_RANDOM_I = _rng.integers(0, 4096, 20)

# x from 4 mm (L = 10 mH) to 0 mm (L = 20 mH), at 0 and 0.2 A (where saturation shifts it by 0.1 mm).
_RECORD = calrecord.CalRecord.table(
    [0.010, 0.015, 0.020],
    [0.0, 0.2],
    [[0.004, 0.002, 0.0], [0.0041, 0.0021, 0.0001]],
    stroke_min_m=0.0,
    stroke_max_m=0.005,
    frequency_hz=1000.0,
    method=2,
    date_unix_s=1_765_000_000,
)

# A de-saturated curve (PROTOCOL.md 4.8, model 2): 3 knots of (L_u, x), kappa 1.5 1/A^2 up to 0.3 A:
# 1 + 3 + 3 = 7 data words.
_CURVE = calrecord.CalRecord.curve(
    [0.010, 0.015, 0.020],
    [0.0051, 0.002, -0.0001],
    1.5,
    i_max_a=0.3,
    stroke_min_m=0.0,
    stroke_max_m=0.005,
    frequency_hz=1000.0,
    method=2,
    date_unix_s=1_765_000_000,
)

# (description, node id, message). A few per message: a typical value, the extremes
# of each range, and negative values where a field is signed.
VECTORS: list[tuple[str, int, codec.Message]] = [
    ("over-current raised", 0, Fault(FaultCode.OVER_CURRENT, 1, FaultCode.OVER_CURRENT.bit, 123456)),
    ("watchdog timeout cleared, counter at its maximum", 31, Fault(FaultCode.WATCHDOG_TIMEOUT, 0, 0, 0xFFFFFFFF)),
    ("current mode, +0.1 A", 1, SetDrive(DriveMode.CURRENT, 0.0, 0.1)),
    ("voltage mode, -12 V (lower bound)", 2, SetDrive(DriveMode.VOLTAGE, -12.0, 0.0)),
    ("current mode, -0.5 A (lower bound)", 3, SetDrive(DriveMode.CURRENT, 0.0, -0.5)),
    ("drive off", 31, SetDrive(DriveMode.OFF)),
    ("paper's excitation: 3 V, 1 kHz", 1, SetExcitation(3.0, 1000)),
    ("excitation upper bounds", 7, SetExcitation(12.0, 10000)),
    ("start at 20 kS/s", 1, StreamControl(1, 20000)),
    ("stop, keep rate", 5, StreamControl(0, 0)),
    ("start at 200 kS/s (upper bound)", 6, StreamControl(1, 200000)),
    ("watchdog 500 ms", 1, SetWatchdog(500)),
    ("watchdog off", 2, SetWatchdog(0)),
    ("watchdog 60 s (upper bound)", 3, SetWatchdog(60000)),
    ("keep-alive 0", 1, KeepAlive(0)),
    ("keep-alive 255", 30, KeepAlive(255)),
    ("clear all faults", 1, ClearFaults(0xFFFF)),
    ("clear watchdog timeout only", 4, ClearFaults(FaultCode.WATCHDOG_TIMEOUT.bit)),
    ("request all INFO pages", 1, RequestInfo(INFO_ALL_PAGES)),
    ("request calibration page", 9, RequestInfo(InfoPage.CALIBRATION)),
    # A 3 x 2 table x(L, I) (PROTOCOL.md 4.8): 3 + 2 + 6 = 11 data words, so one DATA frame.
    ("calibration record header", 1, _RECORD.begin()),
    ("calibration record data, all 11 words in one chunk", 1, _RECORD.data_frames()[0]),
    ("calibration data chunk at its largest offset and count", 31, CalData.of(65535 - 14, [-1e6] + [1e6] * 14)),
    ("commit the record", 1, _RECORD.commit()),
    ("erase the stored record", 2, CalCommit(CalAction.ERASE, 0)),
    ("record refused: not monotone", 1, CalStatus(CalStage.COMMIT, CalRecordStatus.NOT_MONOTONE, 11, _RECORD.crc32())),
    ("chunk accepted", 1, CalStatus(CalStage.DATA, CalRecordStatus.OK, 11, _RECORD.crc32())),
    ("curve record header (model 2)", 1, _CURVE.begin()),
    ("curve record data: kappa, then 3 L_u and 3 x knots", 1, _CURVE.data_frames()[0]),
    ("ramp of codes", 1, SamplesFrame(7, 0x123456, np.arange(20) * 200, 4095 - np.arange(20) * 200)),
    (
        "all ones, index and seq at their maxima",
        31,
        SamplesFrame(255, (1 << 24) - 1, np.full(20, 4095), np.full(20, 4095)),
    ),
    ("seeded random codes", 12, SamplesFrame(0, 0, _RANDOM_V, _RANDOM_I)),
    (
        "streaming in current mode",
        1,
        Status(
            1,
            BoardState.STREAMING,
            DriveMode.CURRENT,
            0,
            0.0,
            0.1,
            3.0,
            1000,
            20000,
            31.25,
            0,
            12,
            1,
            RejectCode.OUT_OF_RANGE,
            0xA5,
            987654321,
            500,
            42,
        ),
    ),
    (
        "negative setpoints and temperature, counters at their maxima",
        2,
        Status(
            1,
            BoardState.WATCHDOG_TIMEOUT,
            DriveMode.VOLTAGE,
            FaultCode.WATCHDOG_TIMEOUT.bit,
            -32.768,
            -0.65536,
            65.535,
            65535,
            655350,
            -40.0,
            65535,
            65535,
            65535,
            RejectCode.UNSUPPORTED,
            255,
            0xFFFFFFFF,
            65535,
            255,
        ),
    ),
    ("booting", 0, Status(1, BoardState.BOOTING, DriveMode.OFF, 0, 0.0, 0.0, 0.0, 0, 0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0)),
    ("identity", 1, InfoIdentity(3, 1, 1, 2, 3, 12, 20, 1001, 200000, 20000, 3.0, 1000.0)),
    (
        "ADC scaling of a 12-bit front end",
        1,
        InfoScaling(0.0064453125, 2048.0, 0.000244140625, 2048.0, 12.0, 0.5, 2e-05, 0.00038),
    ),
    # Table 1 of Nagai et al. (2016) in SI: a = 0.0335 mm/mH^2 = 33.5 m/H^2,
    # b = -1.56 mm/mH = -1.56 m/H, c = 17.8 mm = 0.0178 m; alpha = 4.55; k = 50 N/m;
    # m = 4.80 g; R = 20 ohm. Stroke 0..5 mm is L = 20.0..10.6 mH on that curve.
    (
        "paper's Table 1 calibration",
        1,
        InfoCalibration(
            CAL_MODEL_QUADRATIC,
            33.5,
            -1.56,
            0.0178,
            4.55,
            50.0,
            0.0048,
            0.003,
            20.0,
            25.0,
            0.0,
            0.005,
            0.0106,
            0.0200,
            1000.0,
        ),
    ),
    ("stored calibration record header", 1, _RECORD.info_page()),
    ("no calibration record stored", 4, InfoCalRecord(0, cal_last_write_status=CalRecordStatus.CRC_MISMATCH)),
    ("stored calibration record data", 1, InfoCalData.of(0, _RECORD.words())),
    ("stored curve record header", 2, _CURVE.info_page()),
]


# STATE v1 / TRUTH v1 payloads (payloads.py). Flag values are plain bits so that the vectors
# stay fixed whatever names payloads.StateFlags gains: VALID 0x001, OUT_OF_RANGE 0x002,
# AFTER_GAP 0x008, WARMUP 0x080, PREDICTED 0x100, NO_ESTIMATE 0x400 (lead's decision, issue 10).
_NAN = float("nan")
STATE_VECTORS: list[tuple[str, payloads.State]] = [
    # x = 1.9375 mm (the paper's check point, L = 15 mH), 4.00 g weight: F_ext = 4e-3 kg * 9.80665 = 39.2 mN
    (
        "valid Kalman estimate, extrapolated (VALID | PREDICTED = 0x101)",
        payloads.State(
            0x101,
            42,
            1_700_000_000_123_456_789,
            1_000_000,
            0.0019375,
            -0.0125,
            0.0392266,
            0.0613,
            0.015,
            20.4,
            30.1,
            0.1,
            2.04,
        ),
    ),
    (
        "no usable measurement: NaN estimate (NO_ESTIMATE | AFTER_GAP = 0x408), counters at their maxima",
        payloads.State(0x408, 0xFFFFFFFF, -1, (1 << 64) - 1, _NAN, _NAN, _NAN, _NAN, 0.0106, 20.0, 25.0, 0.0, 0.0),
    ),
    (
        "outside the calibrated range during warm-up (OUT_OF_RANGE | WARMUP = 0x082), negative values",
        payloads.State(0x082, 0, -(1 << 63), 0, -0.0001, -0.5, -0.0392266, -0.001, 0.0201, 15.25, -40.0, -0.1, -2.5),
    ),
]
TRUTH_VECTORS: list[tuple[str, payloads.TruthBlock]] = [
    # 3 samples at 20 kS/s: dt = 1e9 / 20000 = 50000 ns
    (
        "three samples at 20 kS/s",
        payloads.TruthBlock(
            1_700_000_000_000_000_000,
            50_000,
            123_456,
            {
                "position_m": [0.001, 0.0015, 0.002],
                "velocity_m_s": [0.05, 0.05, -0.025],
                "force_ext_n": [0.0392266, 0.0, -0.01],
                "force_mag_n": [0.06, 0.0605, 0.061],
                "current_a": [0.1, 0.1001, 0.0999],
                "inductance_h": [0.0185, 0.0177, 0.0169],
                "temperature_c": [25.0, 25.0, 25.5],
            },
        ),
    ),
    (
        "empty block, index at its maximum",
        payloads.TruthBlock(0, 5_000, 0xFFFFFFFF, {f: [] for f in payloads.TRUTH_FIELDS}),
    ),
]


def _f32_bits(v: float) -> int:
    return struct.unpack("<I", struct.pack("<f", v))[0]


def _json_float(v: float) -> float | None:
    return None if math.isnan(v) else float(v)


def build_payload_vectors() -> list[dict]:
    """STATE and TRUTH vectors: bytes, the values a receiver decodes, the raw fields."""
    out = []
    for description, state in STATE_VECTORS:
        data = payloads.encode_state(state)
        values = payloads.STATE_DTYPE.names
        rec = np.frombuffer(data, dtype=payloads.STATE_DTYPE)[0]
        raw = {n: (_f32_bits(float(rec[n])) if rec[n].dtype.kind == "f" else int(rec[n])) for n in values}
        decoded = dataclasses.asdict(payloads.decode_state(data))
        out.append(
            {
                "payload": "STATE",
                "description": description,
                "data_hex": data.hex(),
                "values": {k: (_json_float(v) if isinstance(v, float) else v) for k, v in decoded.items()},
                "raw": raw,
            }
        )
    for description, block in TRUTH_VECTORS:
        data = payloads.encode_truth(block)
        got = payloads.decode_truth(data)
        n = len(got.data[payloads.TRUTH_FIELDS[0]])
        header = {
            "version": payloads.TRUTH_VERSION,
            "n_fields": len(payloads.TRUTH_FIELDS),
            "n": n,
            "reserved": 0,
            "t0_ns": got.t0_ns,
            "dt_ns": got.dt_ns,
            "sample_index0": got.sample_index0,
        }
        out.append(
            {
                "payload": "TRUTH",
                "description": description,
                "data_hex": data.hex(),
                "values": {
                    "t0_ns": got.t0_ns,
                    "dt_ns": got.dt_ns,
                    "sample_index0": got.sample_index0,
                    **{f: [_json_float(float(x)) for x in got.data[f]] for f in payloads.TRUTH_FIELDS},
                },
                "raw": {**header, **{f: [_f32_bits(float(x)) for x in got.data[f]] for f in payloads.TRUTH_FIELDS}},
            }
        )
    return out


def _signals_of(dbc_msg, data: bytes):
    """The DBC signals present in this payload (the page's only, for a multiplexed message)."""
    if not dbc_msg.is_multiplexed():
        return list(dbc_msg.signals)
    page = data[0]
    return [s for s in dbc_msg.signals if s.is_multiplexer or s.multiplexer_ids == [page]]


def raw_values(name: str, data: bytes) -> dict[str, int]:
    """Raw field values of a payload: integers as sent; float fields as their IEEE-754 bits."""
    dbc_msg = load_dbc().get_message_by_name(name)
    raw = dbc_msg.decode(data, decode_choices=False, scaling=False)
    out = {}
    for s in _signals_of(dbc_msg, data):
        v = raw[s.name]
        out[s.name] = struct.unpack("<I", struct.pack("<f", v))[0] if s.is_float else int(v)
    return out


def physical_values(msg: codec.Message) -> dict:
    if isinstance(msg, SamplesFrame):
        return {
            "seq": msg.seq,
            "sample_index": msg.sample_index,
            "v_codes": [int(x) for x in msg.v_codes],
            "i_codes": [int(x) for x in msg.i_codes],
        }
    return {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)}


def build_vectors() -> list[dict]:
    out = []
    for description, node, msg in VECTORS:
        arb_id, data = codec.encode(msg, node)
        # Decoding the bytes gives the values as a receiver sees them (quantised to the field's LSB).
        _, decoded = codec.decode(arb_id, data)
        out.append(
            {
                "message": msg.DBC_NAME,
                "page": int(msg.PAGE) if hasattr(msg, "PAGE") else None,
                "description": description,
                "node_id": node,
                "arbitration_id": arb_id,
                "data_hex": data.hex(),
                "physical": physical_values(decoded),
                "raw": raw_values(msg.DBC_NAME, data),
            }
        )
    return out


def render_json(vectors: list[dict], payload_vectors: list[dict]) -> str:
    doc = {
        "generator": "protocol/tools/make_golden.py",
        "dbc": "solenoid_v1.dbc",
        "note": "raw values of float (f32) fields are their IEEE-754 bit patterns; a NaN value is null",
        "vectors": vectors,
        "payloads": payload_vectors,
    }
    return json.dumps(doc, indent=1, allow_nan=False) + "\n"


def render_txt(vectors: list[dict], payload_vectors: list[dict]) -> str:
    db = load_dbc()
    lines = [
        "# protocol v1 golden vectors; generated by protocol/tools/make_golden.py, do not edit",
        "# V <message> <arbitration id> <length> <payload hex> / S <field> <raw> / F <field> <f32 bits> / E",
        "# P <STATE|TRUTH> <length> <payload hex> / S / F / A <field> <n> <f32 bits>... / E (Zenoh payloads)",
    ]
    for v in vectors:
        m = db.get_message_by_name(v["message"])
        floats = {s.name for s in m.signals if s.is_float}
        data = bytes.fromhex(v["data_hex"])
        lines.append(f"# {v['message']}: {v['description']}")
        lines.append(f"V {v['message']} 0x{v['arbitration_id']:03X} {len(data)} {v['data_hex']}")
        for name, raw in v["raw"].items():
            lines.append(f"F {name} 0x{raw:08X}" if name in floats else f"S {name} {raw}")
        lines.append("E")
    floats = {name for name, (dt, _off) in payloads.STATE_DTYPE.fields.items() if dt.kind == "f"}
    for v in payload_vectors:
        data = bytes.fromhex(v["data_hex"])
        lines.append(f"# {v['payload']}: {v['description']}")
        lines.append(f"P {v['payload']} {len(data)} {v['data_hex']}")
        for name, raw in v["raw"].items():
            if isinstance(raw, list):
                lines.append(" ".join([f"A {name} {len(raw)}", *(f"0x{b:08X}" for b in raw)]))
            elif v["payload"] == "STATE" and name in floats:
                lines.append(f"F {name} 0x{raw:08X}")
            else:
                lines.append(f"S {name} {raw}")
        lines.append("E")
    # golden_check.c reads lines into a 512-byte buffer: a longer line would split into records.
    too_long = [line[:40] for line in lines if len(line) >= 500]
    if too_long:
        raise SystemExit(f"golden vector lines too long for the C readers: {too_long}")
    return "\n".join(lines) + "\n"


def render_c_fields() -> str:
    """``golden_fields.h``: X-macro lists of each message's fields for golden_check.c.

    Only names come from here; the C types and offsets come from the cantools
    header through ``_Generic`` and ``offsetof``, so nothing about the layout is
    restated.
    """
    db = load_dbc()
    ident = C_DATABASE_NAME.upper()
    lines = [
        "/* generated by protocol/tools/make_golden.py --c-fields; do not edit */",
        "#ifndef GOLDEN_FIELDS_H",
        "#define GOLDEN_FIELDS_H",
        "",
        "/* X(c name, DBC name, frame id, length) */",
        "#define GOLDEN_MESSAGES(X) \\",
    ]
    msgs = sorted(db.messages, key=lambda m: m.frame_id)
    for m in msgs:
        c = m.name.lower()
        lines.append(f"    X({c}, {m.name}, {ident}_{m.name}_FRAME_ID, {ident}_{m.name}_LENGTH) \\")
    lines.append("")
    for m in msgs:
        c = m.name.lower()
        lines.append(f"#define GOLDEN_FIELDS_{c}(F) \\")
        for s in m.signals:
            lines.append(f"    F({c}, {s.name}) \\")
        lines.append("")
    lines += ["#endif", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if the committed files are stale")
    parser.add_argument("--c-fields", type=Path, metavar="DIR", help="write DIR/golden_fields.h and stop")
    args = parser.parse_args(argv)
    if args.c_fields:
        args.c_fields.mkdir(parents=True, exist_ok=True)
        (args.c_fields / "golden_fields.h").write_text(render_c_fields(), encoding="utf-8")
        return 0
    vectors, payload_vectors = build_vectors(), build_payload_vectors()
    wanted = {JSON_PATH: render_json(vectors, payload_vectors), TXT_PATH: render_txt(vectors, payload_vectors)}
    stale = [p for p, text in wanted.items() if not p.exists() or p.read_text(encoding="utf-8") != text]
    if args.check:
        for p in stale:
            print(f"{p}: stale; run {Path(__file__).name}", file=sys.stderr)
        return 1 if stale else 0
    for p in stale:
        p.write_text(wanted[p], encoding="utf-8")
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
