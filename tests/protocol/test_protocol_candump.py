"""candump text -> frames (solenoid_protocol.candump) and ``solenoid-protocol decode`` reading it on stdin.

The line formats are can-utils' (lib.c sprint_canframe / sprint_long_canframe, candump.c):
log format ``(time) iface ID#DATA`` / ``ID##<flags>DATA`` for CAN FD, and the default
``iface ID  [len]  XX XX ...`` where a CAN FD length is printed with two digits.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from solenoid_protocol import codec
from solenoid_protocol.candump import CandumpFrame, parse_candump_line
from solenoid_protocol.errors import CandumpFormatError, DecodeError

DRIVE = bytes.fromhex("0200000088130000")  # CMD_SET_DRIVE, current mode, 5000 * 2e-05 A = 0.1 A

PARSED = [
    # candump -L, CAN FD with BRS (flags nibble 1), interface and timestamp
    (
        "(1700000000.123456) can0 081##10200000088130000",
        CandumpFrame(0x081, DRIVE, True, bitrate_switch=True, channel="can0", timestamp="1700000000.123456"),
    ),
    # CAN FD without BRS (flags 0), lower-case hex and the newer trailing direction marker
    (
        "(1700000000.123456) vcan0 081##00200000088130000 R",
        CandumpFrame(0x081, DRIVE, True, bitrate_switch=False, channel="vcan0", timestamp="1700000000.123456"),
    ),
    # classical frame, log format; cansend's bare form; dots as byte separators
    (
        "(0.5) can0 081#0200000088130000",
        CandumpFrame(0x081, DRIVE, False, bitrate_switch=False, channel="can0", timestamp="0.5"),
    ),
    ("can1 081#02.00.00.00.88.13.00.00", CandumpFrame(0x081, DRIVE, False, bitrate_switch=False, channel="can1")),
    ("081##1" + DRIVE.hex(), CandumpFrame(0x081, DRIVE, True, bitrate_switch=True)),
    ("123#R", CandumpFrame(0x123, b"", False, bitrate_switch=False, is_remote_frame=True)),
    ("1FFFFFFF#00", CandumpFrame(0x1FFFFFFF, b"\x00", False, is_extended_id=True, bitrate_switch=False)),
    # default format: classical "[8]" (three spaces after the id), CAN FD "[08]"/"[64]" (two)
    ("  can0  081   [8]  02 00 00 00 88 13 00 00", CandumpFrame(0x081, DRIVE, False, channel="can0")),
    ("  can0  081  [08]  02 00 00 00 88 13 00 00", CandumpFrame(0x081, DRIVE, True, channel="can0")),
    ("  can0  201  [64]  " + " ".join(["AB"] * 64), CandumpFrame(0x201, b"\xab" * 64, True, channel="can0")),
    # -t a timestamp, -a ASCII column, -x direction/BRS/ESI columns
    (
        "(1700000000.000001)  can0  081   [8]  02 00 00 00 88 13 00 00   '........'",
        CandumpFrame(0x081, DRIVE, False, channel="can0", timestamp="1700000000.000001"),
    ),
    (
        "  can0  RX B -  081  [08]  02 00 00 00 88 13 00 00",
        CandumpFrame(0x081, DRIVE, True, bitrate_switch=True, channel="can0"),
    ),
    ("  can0  123   [2]  remote request", CandumpFrame(0x123, b"", False, is_remote_frame=True, channel="can0")),
    # error frames: 8 digits with CAN_ERR_FLAG (0x20000000)
    (
        "  can0  20000004   [8]  00 00 00 00 00 00 00 00   ERRORFRAME",
        CandumpFrame(0x4, bytes(8), False, is_extended_id=True, is_error_frame=True, channel="can0"),
    ),
]


@pytest.mark.parametrize("line, frame", PARSED, ids=[p[0][:40] for p in PARSED])
def test_parse_candump_line(line, frame):
    assert parse_candump_line(line) == frame
    assert parse_candump_line(line + "\n") == frame


def test_blank_lines_are_none():
    assert parse_candump_line("") is None and parse_candump_line("   \n") is None


@pytest.mark.parametrize(
    "line, reason",
    [
        ("hello", "not a candump line"),
        ("  can0  081   [3]  02 00", "announces 3 data bytes, the line has 2"),
        ("081#" + "00" * 9, "9 data bytes do not fit a classical frame"),
        ("081##1" + "00" * 65, "65 data bytes do not fit a CAN FD frame"),
        ("  can0  081  [08]  zz", "unreadable data bytes"),
        ("081#0", "not a candump line"),  # odd number of hex digits
        ("0812#00", "not a candump line"),  # ids are 3 or 8 digits
    ],
)
def test_bad_lines_raise_a_decode_error(line, reason):
    with pytest.raises(CandumpFormatError, match=reason) as info:
        parse_candump_line(line)
    assert isinstance(info.value, DecodeError)


# ----------------------------------------------------------------------- solenoid-protocol decode < candump
def _frames() -> list[tuple[int, codec.Message]]:
    return [
        (0, codec.SetDrive(codec.DriveMode.CURRENT, 0.0, 0.1)),
        (1, codec.StreamControl(1, 20000)),
        (31, codec.SamplesFrame(3, 1000, list(range(0, 4000, 200)), list(range(4000, 0, -200)))),
        (31, codec.InfoIdentity(3, 1, 1, 2, 3, 12, 20, 100001, 200000, 20000, 3.0, 1000.0)),
    ]


def _text(fmt: str) -> str:
    lines = []
    for k, (node, msg) in enumerate(_frames()):
        arb_id, data = codec.encode(msg, node)
        if fmt == "log":
            lines.append(f"(1700000000.{k:06d}) can0 {arb_id:03X}##1{data.hex().upper()}")
        else:
            lines.append(f"  can0  {arb_id:03X}  [{len(data):02d}]  {' '.join(f'{b:02X}' for b in data)}")
    return "\n".join(lines) + "\n"


def _decode(stdin: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "solenoid_protocol", "decode", *args],
        input=stdin,
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["log", "default"])
def test_decode_reads_candump_lines_on_stdin(fmt):
    r = _decode(_text(fmt), "--json")
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""
    objs = [json.loads(line) for line in r.stdout.splitlines()]
    assert [(o["node_id"], o["message"]) for o in objs] == [(n, m.DBC_NAME) for n, m in _frames()]
    assert objs[0]["fields"]["current_setpoint_a"] == 0.1
    assert objs[1]["fields"] == {"stream_action": 1, "stream_rate_sps": 20000}
    assert objs[2]["fields"]["i_codes"][19] == 4000 - 19 * 200 and objs[2]["arbitration_id"] == 0x21F
    assert objs[3]["page"] == 0 and objs[3]["fields"]["serial_number"] == 100001
    assert all(o["channel"] == "can0" for o in objs)
    assert [o["timestamp"] for o in objs] == ([f"1700000000.{k:06d}" for k in range(4)] if fmt == "log" else [None] * 4)
    # the text form: one title line per frame, then its fields
    r = _decode(_text(fmt))
    assert r.returncode == 0, r.stderr
    titles = [line for line in r.stdout.splitlines() if not line.startswith("  ")]
    assert len(titles) == 4 and titles[1].endswith("can0 0C1: CMD_STREAM from/to node 1 (StreamControl)")
    assert "  current_setpoint_a = 0.1 A" in r.stdout


@pytest.mark.slow
def test_decode_stdin_reports_bad_lines_and_goes_on():
    good = _text("log").splitlines()
    text = (
        "\n".join(
            [
                good[0],
                "garbage",
                "(1.0) can0 7FF##100",
                "",
                "(1.0) can0 12345678#00",
                "  can0  20000004   [8]  00 00 00 00 00 00 00 00   ERRORFRAME",
                "(1.0) can0 081##10000",
                good[1],
            ]
        )
        + "\n"
    )
    r = _decode(text, "--json")
    assert r.returncode == 1
    assert [json.loads(line)["message"] for line in r.stdout.splitlines()] == ["CMD_SET_DRIVE", "CMD_STREAM"]
    err = r.stderr.splitlines()
    assert len(err) == 5
    assert err[0].startswith("solenoid-protocol: line 2: not a candump line")
    assert "line 3: cannot decode can0 7FF: unknown arbitration id 0x7FF" in err[1]
    assert "line 5: can0 12345678: 29-bit identifier" in err[2]
    assert "line 6: can0 00000004: error frame" in err[3]
    assert "line 7: cannot decode can0 081: CMD_SET_DRIVE: expected 8 data bytes, got 2" in err[4]


@pytest.mark.slow
def test_decode_empty_stdin_is_fine():
    r = _decode("")
    assert r.returncode == 0 and r.stdout == "" and r.stderr == ""
