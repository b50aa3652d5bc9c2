"""protocol/c/solenoid_state.h says what payloads.py says: STATE/TRUTH offsets, types, flag bits.

Read as text (no compiler needed): the header's _Static_asserts state each offset, so
comparing them with payloads.STATE_DTYPE and the TRUTH header struct ties the C layout
to the Python one; the compiler then holds the structs to those asserts
(test_protocol_c.py). The header defines the flag bits the lead decided for issue 10
(DRIVE_WATCHDOG, NO_ESTIMATE, CAL_UNUSABLE) even where payloads.StateFlags does not have
them yet; a header flag that StateFlags lacks is skipped, never allowed to collide.
"""

from __future__ import annotations

import re
import struct

from proto_strategies import PROTOCOL_DIR

from solenoid_protocol import payloads

HEADER = (PROTOCOL_DIR / "c" / "solenoid_state.h").read_text(encoding="utf-8")
_C_TYPES = {"uint8_t": "u1", "uint16_t": "<u2", "uint32_t": "<u4", "uint64_t": "<u8", "int64_t": "<i8", "float": "<f4"}
_STRUCT_OF = {"u1": "B", "<u2": "H", "<u4": "I", "<u8": "Q", "<i8": "q", "<f4": "f"}


def _struct_members(name: str) -> list[tuple[str, str]]:
    body = re.search(rf"struct {name} \{{(.*?)\n\}};", HEADER, re.S).group(1)
    return [(m.group(2), _C_TYPES[m.group(1)]) for m in re.finditer(r"^\s+(\w+) (\w+);", body, re.M)]


def _asserted_offsets(name: str) -> dict[str, int]:
    return {m.group(1): int(m.group(2)) for m in re.finditer(rf"offsetof\(struct {name}, (\w+)\) == (\d+)", HEADER)}


def _define(name: str) -> int:
    return int(re.search(rf"#define {name} (\d+)\b", HEADER).group(1))


def test_state_struct_matches_payloads():
    want = [(n, "u1" if dt.str == "|u1" else dt.str) for n, (dt, _off) in payloads.STATE_DTYPE.fields.items()]
    assert _struct_members("solenoid_state_v1") == want
    offsets = {n: off for n, (_dt, off) in payloads.STATE_DTYPE.fields.items()}
    assert _asserted_offsets("solenoid_state_v1") == offsets
    assert "sizeof(struct solenoid_state_v1) == SOLENOID_STATE_V1_SIZE" in HEADER
    assert _define("SOLENOID_STATE_V1_SIZE") == payloads.STATE_SIZE == 64
    assert _define("SOLENOID_STATE_V1_VERSION") == payloads.STATE_VERSION


def test_truth_header_struct_matches_payloads():
    members = _struct_members("solenoid_truth_v1_header")
    assert "<" + "".join(_STRUCT_OF[t] for _n, t in members) == payloads._TRUTH_HDR.format
    offsets, off = {}, 0
    for name, t in members:
        offsets[name] = off
        off += struct.calcsize("<" + _STRUCT_OF[t])
    assert _asserted_offsets("solenoid_truth_v1_header") == offsets
    assert _define("SOLENOID_TRUTH_V1_HEADER_SIZE") == payloads._TRUTH_HDR.size == off == 24
    assert _define("SOLENOID_TRUTH_V1_N_FIELDS") == len(payloads.TRUTH_FIELDS)
    enum = re.findall(r"SOLENOID_TRUTH_(\w+) = (\d+)", HEADER)
    assert [(n.lower(), int(v)) for n, v in enum] == [(f, k) for k, f in enumerate(payloads.TRUTH_FIELDS)]
    assert _define("SOLENOID_TRUTH_V1_VERSION") == payloads.TRUTH_VERSION


def _header_flags() -> dict[str, int]:
    return {
        m.group(1): 1 << int(m.group(2))
        for m in re.finditer(r"#define SOLENOID_STATE_FLAG_(\w+) \(1u << (\d+)\)", HEADER)
    }


def test_flag_bits_match_payloads():
    header = _header_flags()
    # The lead's bits for issue 10, defined here whatever this branch's StateFlags has.
    assert {k: header[k] for k in ("DRIVE_WATCHDOG", "NO_ESTIMATE", "CAL_UNUSABLE")} == {
        "DRIVE_WATCHDOG": 1 << 9,
        "NO_ESTIMATE": 1 << 10,
        "CAL_UNUSABLE": 1 << 11,
    }
    for flag in payloads.StateFlags:
        assert header.get(flag.name) == flag.value, f"solenoid_state.h lacks or misnumbers {flag.name}"
    known = {f.name for f in payloads.StateFlags}
    bits = {f.value: f.name for f in payloads.StateFlags}
    for name, value in header.items():
        if name not in known:  # added in another branch: only its bit must be free here
            assert value not in bits, f"{name} reuses the bit of {bits[value]}"
    assert len(set(header.values())) == len(header)


def test_invalidating_mask_matches_payloads():
    text = re.search(r"#define SOLENOID_STATE_FLAGS_INVALIDATING\s*\\?\s*\((.*?)\)\n", HEADER, re.S).group(1)
    names = set(re.findall(r"SOLENOID_STATE_FLAG_(\w+)", text))
    assert {"NO_ESTIMATE", "CAL_UNUSABLE"} <= names and not names & {"VALID", "PREDICTED", "DRIVE_WATCHDOG"}
    known = {f.name for f in payloads.StateFlags}
    assert {n for n in names if n in known} == {f.name for f in payloads.StateFlags if f & payloads.INVALIDATING}
