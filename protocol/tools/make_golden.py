#!/usr/bin/env python3
"""Write the golden test vectors of protocol v1 (JSON and a line-based text twin).

Each vector is one frame: identifier, payload bytes, the decoded physical values
and the raw field values. ``data/golden_vectors.json`` is for any language with a
JSON parser; ``data/golden_vectors.txt`` carries the same vectors in a form a few
lines of C can read (``protocol/c/golden_check.c`` checks them against the C code
cantools generates from the DBC). Both are committed; ``tests/protocol`` checks
the Python codec reproduces them exactly and that this script would write them
unchanged.

    python protocol/tools/make_golden.py                 # rewrite both files
    python protocol/tools/make_golden.py --check         # exit 1 if they are stale
    python protocol/tools/make_golden.py --c-fields DIR  # write DIR/golden_fields.h

Text format, one record per line, ``#`` starts a comment::

    V <message> <arbitration id, hex> <data length> <payload, hex>
    S <field> <raw integer>              integer field
    F <field> <IEEE-754 bits, hex>       float field (f32)
    E                                    end of vector

The raw value of a float field is its bit pattern, so the C side compares bits
and not decimal text.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import struct
import sys
from pathlib import Path

import numpy as np

from solenoid_protocol import codec
from solenoid_protocol.codec import (CAL_MODEL_QUADRATIC, INFO_ALL_PAGES, BoardState, ClearFaults, DriveMode,
                                     Fault, FaultCode, InfoCalibration, InfoIdentity, InfoPage, InfoScaling,
                                     KeepAlive, RejectCode, RequestInfo, SamplesFrame, SetDrive, SetExcitation,
                                     SetWatchdog, Status, StreamControl, load_dbc)

DATA_DIR = Path(codec.__file__).resolve().parent / "data"
JSON_PATH = DATA_DIR / "golden_vectors.json"
TXT_PATH = DATA_DIR / "golden_vectors.txt"
C_DATABASE_NAME = "solenoid_v1"  # cantools generate_c_source --database-name

_rng = np.random.default_rng(20160201)  # fixed: the vectors must not change between runs
_RANDOM_V = _rng.integers(0, 4096, 20)
_RANDOM_I = _rng.integers(0, 4096, 20)

# (description, node id, message). A few per message: a typical value, the extremes
# of each range, and negative values where a field is signed.
VECTORS: list[tuple[str, int, codec.Message]] = [
    ("over-current raised", 0, Fault(FaultCode.OVER_CURRENT, 1, FaultCode.OVER_CURRENT.bit, 123456)),
    ("watchdog timeout cleared, counter at its maximum", 31,
     Fault(FaultCode.WATCHDOG_TIMEOUT, 0, 0, 0xFFFFFFFF)),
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
    ("ramp of codes", 1, SamplesFrame(7, 0x123456, np.arange(20) * 200, 4095 - np.arange(20) * 200)),
    ("all ones, index and seq at their maxima", 31,
     SamplesFrame(255, (1 << 24) - 1, np.full(20, 4095), np.full(20, 4095))),
    ("seeded random codes", 12, SamplesFrame(0, 0, _RANDOM_V, _RANDOM_I)),
    ("streaming in current mode", 1,
     Status(1, BoardState.STREAMING, DriveMode.CURRENT, 0, 0.0, 0.1, 3.0, 1000, 20000, 31.25, 0, 12, 1,
            RejectCode.OUT_OF_RANGE, 0xA5, 987654321, 500, 42)),
    ("negative setpoints and temperature, counters at their maxima", 2,
     Status(1, BoardState.WATCHDOG_TIMEOUT, DriveMode.VOLTAGE, FaultCode.WATCHDOG_TIMEOUT.bit, -32.768, -0.65536,
            65.535, 65535, 655350, -40.0, 65535, 65535, 65535, RejectCode.UNSUPPORTED, 255, 0xFFFFFFFF, 65535,
            255)),
    ("booting", 0, Status(1, BoardState.BOOTING, DriveMode.OFF, 0, 0.0, 0.0, 0.0, 0, 0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0)),
    ("identity", 1, InfoIdentity(3, 1, 1, 2, 3, 12, 20, 1001, 200000, 20000, 3.0, 1000.0)),
    ("ADC scaling of a 12-bit front end", 1, InfoScaling(0.0064453125, 2048.0, 0.000244140625, 2048.0, 12.0, 0.5, 2e-05,
                                                                  0.00038)),
    # Table 1 of Nagai et al. (2016) in SI: a = 0.0335 mm/mH^2 = 33.5 m/H^2,
    # b = -1.56 mm/mH = -1.56 m/H, c = 17.8 mm = 0.0178 m; alpha = 4.55; k = 50 N/m;
    # m = 4.80 g; R = 20 ohm. Stroke 0..5 mm is L = 20.0..10.6 mH on that curve.
    ("paper's Table 1 calibration", 1,
     InfoCalibration(CAL_MODEL_QUADRATIC, 33.5, -1.56, 0.0178, 4.55, 50.0, 0.0048, 0.003, 20.0, 25.0, 0.0, 0.005,
                     0.0106, 0.0200, 1000.0)),
]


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
        return {"seq": msg.seq, "sample_index": msg.sample_index,
                "v_codes": [int(x) for x in msg.v_codes], "i_codes": [int(x) for x in msg.i_codes]}
    return {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)}


def build_vectors() -> list[dict]:
    out = []
    for description, node, msg in VECTORS:
        arb_id, data = codec.encode(msg, node)
        # Decoding the bytes gives the values as a receiver sees them (quantised to the field's LSB).
        _, decoded = codec.decode(arb_id, data)
        out.append({
            "message": msg.DBC_NAME,
            "page": int(msg.PAGE) if hasattr(msg, "PAGE") else None,
            "description": description,
            "node_id": node,
            "arbitration_id": arb_id,
            "data_hex": data.hex(),
            "physical": physical_values(decoded),
            "raw": raw_values(msg.DBC_NAME, data),
        })
    return out


def render_json(vectors: list[dict]) -> str:
    doc = {
        "generator": "protocol/tools/make_golden.py",
        "dbc": "solenoid_v1.dbc",
        "note": "raw values of float (f32) fields are their IEEE-754 bit patterns",
        "vectors": vectors,
    }
    return json.dumps(doc, indent=1, allow_nan=False) + "\n"


def render_txt(vectors: list[dict]) -> str:
    db = load_dbc()
    lines = ["# protocol v1 golden vectors; generated by protocol/tools/make_golden.py, do not edit",
             "# V <message> <arbitration id> <length> <payload hex> / S <field> <raw> / F <field> <f32 bits> / E"]
    for v in vectors:
        m = db.get_message_by_name(v["message"])
        floats = {s.name for s in m.signals if s.is_float}
        data = bytes.fromhex(v["data_hex"])
        lines.append(f"# {v['message']}: {v['description']}")
        lines.append(f"V {v['message']} 0x{v['arbitration_id']:03X} {len(data)} {v['data_hex']}")
        for name, raw in v["raw"].items():
            lines.append(f"F {name} 0x{raw:08X}" if name in floats else f"S {name} {raw}")
        lines.append("E")
    return "\n".join(lines) + "\n"


def render_c_fields() -> str:
    """``golden_fields.h``: X-macro lists of each message's fields for golden_check.c.

    Only names come from here; the C types and offsets come from the cantools
    header through ``_Generic`` and ``offsetof``, so nothing about the layout is
    restated.
    """
    db = load_dbc()
    ident = C_DATABASE_NAME.upper()
    lines = ["/* generated by protocol/tools/make_golden.py --c-fields; do not edit */",
             "#ifndef GOLDEN_FIELDS_H", "#define GOLDEN_FIELDS_H", "",
             "/* X(c name, DBC name, frame id, length) */", "#define GOLDEN_MESSAGES(X) \\"]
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
    vectors = build_vectors()
    wanted = {JSON_PATH: render_json(vectors), TXT_PATH: render_txt(vectors)}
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
