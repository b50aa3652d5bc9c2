#!/usr/bin/env python3
"""Write ``data/solenoid_v1_all_nodes.dbc``: every message of solenoid_v1.dbc, once per node id.

``solenoid_v1.dbc`` (the single source of truth) names each message at its node-0
identifier, ``base``; on the bus a frame carries ``base | node_id``. Generic DBC
tools match identifiers exactly, so ``cantools decode`` and ``cantools monitor``
reading that file report ``Unknown frame id 0x81`` for node 1. This script writes
a derived file holding each message 32 times, at ``base | node_id`` for node ids
0..31, named ``<MESSAGE>_N<node_id>`` (``CMD_SET_DRIVE_N1`` is 0x081) with the
source's signals, ranges, units, comments, value tables and CAN FD/BRS
attributes unchanged. Those tools read it as it is, and show each board apart.

The file is committed and shipped in the wheel; ``tests/protocol`` checks that it
holds exactly what this script derives from the source DBC (message by message,
not text, so another cantools version's formatting does not matter).

    python protocol/tools/make_all_nodes_dbc.py          # rewrite the file
    python protocol/tools/make_all_nodes_dbc.py --check  # exit 1 if it is stale
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

import cantools

from solenoid_protocol import codec

OUT_PATH = Path(codec.all_nodes_dbc_path())


def node_message_name(name: str, node_id: int) -> str:
    """Name of message ``name`` from/to ``node_id`` in the all-nodes file: ``CMD_SET_DRIVE_N1``."""
    return f"{name}_N{node_id}"


def build_database() -> cantools.database.can.Database:
    """The all-nodes database, derived from the source DBC."""
    src = codec.load_dbc()
    messages = []
    for node in range(codec.NODE_COUNT):
        for m in sorted(src.messages, key=lambda m: m.frame_id):
            c = copy.deepcopy(m)  # signals, comments, choices, mux and DBC attributes come along
            c.frame_id = codec.make_arbitration_id(m.frame_id, node)
            c.name = node_message_name(m.name, node)
            messages.append(c)
    return cantools.database.can.Database(
        messages=messages,
        nodes=copy.deepcopy(src.nodes),
        buses=copy.deepcopy(src.buses),
        version=src.version,
        dbc_specifics=copy.deepcopy(src.dbc),
        strict=True,
    )


def render() -> str:
    # The source's signal order (not cantools' default re-sort by start bit), so the file reads like it.
    return build_database().as_dbc_string(sort_signals=None)


def _signal_key(s) -> tuple:
    return (
        s.name,
        s.start,
        s.length,
        s.byte_order,
        s.is_signed,
        s.is_float,
        s.scale,
        s.offset,
        s.minimum,
        s.maximum,
        s.unit,
        s.comment,
        s.is_multiplexer,
        s.multiplexer_ids,
        s.multiplexer_signal,
        tuple(sorted((int(k), str(v)) for k, v in (s.choices or {}).items())),
    )


def message_key(m) -> tuple:
    """Everything a decoder uses about a message (and its documentation), for comparing two databases."""
    attrs = {k: a.value for k, a in m.dbc.attributes.items()} if m.dbc is not None else {}
    return (
        m.name,
        m.frame_id,
        m.length,
        m.is_extended_frame,
        m.is_fd,
        tuple(m.senders),
        m.comment,
        tuple(sorted(attrs.items())),
        tuple(_signal_key(s) for s in m.signals),
    )


def is_up_to_date(path: Path = OUT_PATH) -> bool:
    if not path.exists():
        return False
    shipped = cantools.database.load_file(str(path), strict=True)
    want = build_database()
    return [message_key(m) for m in shipped.messages] == [
        message_key(m) for m in want.messages
    ] and shipped.version == want.version


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if the committed file is stale")
    args = parser.parse_args(argv)
    if args.check:
        if not is_up_to_date():
            print(f"{OUT_PATH}: stale; run {Path(__file__).name}", file=sys.stderr)
            return 1
        return 0
    text = render()
    if not OUT_PATH.exists() or OUT_PATH.read_text(encoding="utf-8") != text:
        OUT_PATH.write_text(text, encoding="utf-8")
        print(f"wrote {OUT_PATH}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
