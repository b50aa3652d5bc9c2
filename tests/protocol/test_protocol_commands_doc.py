"""PROTOCOL.md's controller commands (section 6, "Commands") are what the service parses.

Every verb of payloads.COMMAND_VERBS has a row; each row's example body is accepted by the
service's pure command parser (solenoid_service.runtime.commands.build_commands, no bus) and gives
the frame the row names; the defaults the text quotes are the config's; the error example
is the parser's own message. The reply shapes are checked on a live service in
tests/service_core/test_board_naming.py.
"""

from __future__ import annotations

import json
import re

import pytest
from proto_strategies import PROTOCOL_DIR

from solenoid_protocol import codec, payloads

commands = pytest.importorskip("solenoid_service.runtime.commands")
config = pytest.importorskip("solenoid_service.config")
errors = pytest.importorskip("solenoid_service.errors")

DOC = (PROTOCOL_DIR / "PROTOCOL.md").read_text(encoding="utf-8")
SECTION = DOC[DOC.index("### Commands\n") : DOC.index("### Lost and restarted STATE records\n")]
LIMITS = config.LimitsConfig()
# A board streaming at 20 kS/s with a 1 kHz carrier, and a stand-in force -> current conversion
# (the real one needs a position estimate; the parser only needs a finite current back).
CTX = commands.CommandContext(stream_rate_sps=20000, excitation_frequency_hz=1000, force_to_current=lambda f: 0.1)


def _rows() -> dict[str, list[str]]:
    rows = {}
    for line in SECTION.splitlines():
        m = re.match(r"^\| `(\w+)` \| (.*) \|$", line)
        if m:
            rows[m.group(1)] = [c.strip() for c in m.group(2).split(" | ")]
    return rows


def test_every_verb_is_documented():
    assert list(_rows()) == list(payloads.COMMAND_VERBS)


@pytest.mark.parametrize("verb", payloads.COMMAND_VERBS)
def test_documented_example_body_is_accepted(verb):
    example, fields, frames = _rows()[verb]
    body = json.loads(example.strip("`"))
    msgs = commands.build_commands(verb, body, LIMITS, CTX)
    assert len(msgs) == 1
    msg = msgs[0]
    assert frames.startswith(msg.DBC_NAME)
    if isinstance(msg, codec.SetDrive):
        mode = {
            "current mode": codec.DriveMode.CURRENT,
            "voltage mode": codec.DriveMode.VOLTAGE,
            "drive off": codec.DriveMode.OFF,
        }[frames.split(", ", 1)[1]]
        assert msg.drive_mode == mode
    # every key of the example is a documented field
    for key in body:
        assert f"`{key}`" in fields, key


def test_quoted_defaults_are_the_configs():
    lim, keep = config.LimitsConfig(), config.KeepaliveConfig()
    for name, unit in (("current_a_max", "A"), ("force_n_max", "N"), ("voltage_v_max", "V")):
        text = f"{name}]` (`[limits]`, {getattr(lim, name):g} {unit})"
        assert text in SECTION, text
    text = (
        f"`[min_excitation_v, excitation_v_max]` (`[limits]`, {lim.min_excitation_v:g} V and {lim.excitation_v_max:g} V"
    )
    assert text in SECTION, text
    assert f"board_watchdog_ms`, {keep.board_watchdog_ms} ms" in SECTION
    assert f"every `period_s` ({keep.period_s:g} s)" in SECTION
    assert f"`controller_timeout_s` ({keep.controller_timeout_s:g} s)" in SECTION
    assert f'`mode = "{keep.mode}"` (the default)' in SECTION


def test_documented_replies():
    blocks = [json.loads(b) for b in re.findall(r"```json\n(.*?)```", SECTION, re.S)]
    ok, err = blocks
    assert ok["ok"] is True and set(ok) == {"ok", "board", "command", "sent"}
    assert err["ok"] is False and set(err) == {"ok", "board", "command", "reason", "error"}
    # the error text is the parser's, for the body it implies
    value = float(re.search(r"current_a: ([\d.]+) outside", err["error"]).group(1))
    with pytest.raises(errors.CommandRejected) as info:
        commands.build_commands(err["command"], {"current_a": value}, LIMITS, CTX)
    assert str(info.value) == err["error"] and info.value.reason == err["reason"]
    # and the accepted example's frame list is what the parser returns for that verb
    assert [type(m).__name__ for m in commands.build_commands(ok["command"], {"current_a": 0.1}, LIMITS, CTX)] == ok[
        "sent"
    ]
