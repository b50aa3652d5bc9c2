"""Generic CAN tools decode every node's frames with a shipped DBC, as they are.

solenoid_v1.dbc names each message at its node-0 identifier, so a tool that matches
identifiers exactly (cantools decode/monitor) does not know 0x081. The shipped
``solenoid_v1_all_nodes.dbc`` (protocol/tools/make_all_nodes_dbc.py) has every message
at every node's identifier; cantools can also mask the node bits with the single file
(``frame_id_mask=0x7E0``, ``cantools decode -m 0x7E0``). Frames are made by our codec;
cantools reading the shipped files must give the values the codec decodes.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import cantools
import pytest
from proto_strategies import PROTOCOL_DIR, load_tool

from solenoid_protocol import codec

NODES = (0, 1, 31)
MASK = 0x7FF & ~codec.NODE_MASK  # 0x7E0: the message bits of an 11-bit identifier
ALL_NODES = cantools.database.load_file(codec.all_nodes_dbc_path(), strict=True)
MASKED = cantools.database.load_file(codec.dbc_path(), frame_id_mask=MASK, strict=True)
VECTORS = load_tool("make_golden").VECTORS  # a few messages of every kind, with extreme values


def _codec_values(msg: codec.Message) -> dict:
    """Signal name -> value, as our codec decodes it."""
    if isinstance(msg, codec.SamplesFrame):
        out = {"seq": msg.seq, "sample_index": msg.sample_index}
        for k in range(codec.SAMPLES_PER_FRAME):
            out[f"v_{k:02d}"], out[f"i_{k:02d}"] = int(msg.v_codes[k]), int(msg.i_codes[k])
        return out
    out = {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)}
    if hasattr(msg, "PAGE"):
        out["info_page"] = int(msg.PAGE)
    return out


@pytest.mark.slow
def test_all_nodes_file_is_what_the_tool_derives():
    # What --check does (message by message, not text, so a cantools version's formatting does not
    # matter), against the shipped file this module already loaded: loading it again is ~10 s on 2 cores.
    tool = load_tool("make_all_nodes_dbc")
    want = tool.build_database()
    stale = "stale: run protocol/tools/make_all_nodes_dbc.py"
    assert [tool.message_key(m) for m in ALL_NODES.messages] == [tool.message_key(m) for m in want.messages], stale
    assert ALL_NODES.version == want.version, stale


def test_all_nodes_file_has_every_message_at_every_node():
    src = codec.load_dbc()
    assert len(ALL_NODES.messages) == codec.NODE_COUNT * len(src.messages)  # 32 * 11 = 352
    for m in src.messages:
        for node in range(codec.NODE_COUNT):
            got = ALL_NODES.get_message_by_frame_id(m.frame_id | node)
            assert got.name == f"{m.name}_N{node}"
            assert got.is_fd and not got.is_extended_frame and int(got.dbc.attributes["CANFD_BRS"].value) == 1
            assert [s.name for s in got.signals] == [s.name for s in m.signals]


def test_the_node_0_file_alone_does_not_know_node_1():
    # The symptom, kept as a test so the documentation's reason stays true.
    with pytest.raises(KeyError):
        codec.load_dbc().get_message_by_frame_id(0x081)


@pytest.mark.parametrize("node", NODES)
@pytest.mark.parametrize("description, _node, msg", VECTORS, ids=[f"{m.DBC_NAME}:{d}" for d, _n, m in VECTORS])
def test_cantools_with_the_shipped_files_decodes_codec_frames(description, _node, msg, node):
    arb_id, data = codec.encode(msg, node)
    got_node, decoded = codec.decode(arb_id, data)
    assert got_node == node
    want = _codec_values(decoded)

    m = ALL_NODES.get_message_by_frame_id(arb_id)
    assert m.name == f"{msg.DBC_NAME}_N{node}"
    assert m.decode(data, decode_choices=False) == want
    assert ALL_NODES.decode_message(arb_id, data, decode_choices=False) == want

    # The single file with the node bits masked decodes the same frame to the same values. The mask
    # applies to get_message_by_frame_id (what cantools decode/monitor use), not to decode_message.
    masked = MASKED.get_message_by_frame_id(arb_id)
    assert masked.name == msg.DBC_NAME
    assert masked.decode(data, decode_choices=False) == want


def _candump_lines(fmt: str) -> tuple[str, list[tuple[int, codec.Message]]]:
    """candump text of a few frames from/to nodes 0, 1 and 31, in candump's ``-L`` or default format."""
    frames = [
        (0, codec.SetDrive(codec.DriveMode.CURRENT, 0.0, 0.1)),
        (1, codec.StreamControl(1, 20000)),
        (
            31,
            codec.Status(
                1,
                codec.BoardState.STREAMING,
                codec.DriveMode.CURRENT,
                0,
                0.0,
                0.1,
                3.0,
                1000,
                20000,
                25.5,
                0,
                2,
                0,
                0,
                0xA5,
                123456,
                500,
                7,
            ),
        ),
        (31, VECTORS[[d for d, _n, _m in VECTORS].index("ramp of codes")][2]),
    ]
    lines = []
    for k, (node, msg) in enumerate(frames):
        arb_id, data = codec.encode(msg, node)
        if fmt == "log":  # candump -L: (time) iface ID##<flags><data>, flags 1 = BRS
            lines.append(f"(1700000000.{k:06d}) can0 {arb_id:03X}##1{data.hex().upper()}")
        else:  # candump: iface ID [NN] XX XX ..., CAN FD lengths as two digits
            lines.append(f"  can0  {arb_id:03X}  [{len(data):02d}]  {' '.join(f'{b:02X}' for b in data)}")
    return "\n".join(lines) + "\n", frames


@pytest.mark.slow
# Each candump format once and each way of naming the nodes once (all-nodes file, or the mask on
# the single file): a cold cantools process per case that loads the DBC, seconds on 2 cores.
@pytest.mark.parametrize("fmt, how", [("log", "all-nodes"), ("default", "mask")])
def test_cantools_decode_cli_reads_candump_output(fmt, how):
    # The commands PROTOCOL.md gives: candump ... | python -m cantools decode <all-nodes DBC>, or
    # python -m cantools decode -m 0x7E0 <DBC>.
    text, frames = _candump_lines(fmt)
    args = [codec.all_nodes_dbc_path()] if how == "all-nodes" else ["-m", hex(MASK), codec.dbc_path()]
    r = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", "--single-line", *args],
        input=text,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    out = r.stdout.splitlines()
    assert len(out) == len(frames)
    suffix = args[0] == codec.all_nodes_dbc_path()
    for line, (node, msg) in zip(out, frames):
        name = f"{msg.DBC_NAME}_N{node}" if suffix else msg.DBC_NAME
        assert f" :: {name}(" in line, line
    assert "current_setpoint_a: 0.1 A" in out[0] and "stream_rate_sps: 20000 S/s" in out[1]
    assert "board_temperature_c: 25.5 degC" in out[2] and "i_19: 295" in out[3]  # 4095 - 19 * 200


def test_protocol_md_shows_these_commands():
    doc = (PROTOCOL_DIR / "PROTOCOL.md").read_text(encoding="utf-8")
    for text in (
        "DBC=$(solenoid-protocol dbc-path --all-nodes)",
        'candump -L can0 | python -m cantools decode "$DBC"',
        'candump can0    | python -m cantools decode "$DBC"',
        "cantools decode -m 0x7E0",
        "frame_id_mask=0x7E0",
        "candump -L can0 | solenoid-protocol decode",
        "`CMD_SET_DRIVE_N1` = 0x081",
    ):
        assert text in doc, text
    assert hex(MASK) == "0x7e0"
