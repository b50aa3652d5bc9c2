"""Controller commands are validated before anything reaches a board."""

import math

import pytest

from solenoid_protocol import ClearFaults, DriveMode, SetDrive, SetExcitation, StreamControl, encode
from solenoid_service.config import LimitsConfig
from solenoid_service.errors import CommandRejected
from solenoid_service.runtime.commands import CommandContext, build_commands

LIM = LimitsConfig(current_a_max=0.4, voltage_v_max=10.0, force_n_max=0.3, excitation_v_max=5.0)
CTX = CommandContext(stream_rate_sps=20000, excitation_frequency_hz=1000, force_to_current=lambda f: math.sqrt(f))


@pytest.mark.parametrize(
    "verb,payload,expected",
    [
        ("current", {"current_a": 0.12}, [SetDrive(int(DriveMode.CURRENT), 0.0, 0.12)]),
        ("voltage", {"voltage_v": -2.5}, [SetDrive(int(DriveMode.VOLTAGE), -2.5, 0.0)]),
        ("off", {}, [SetDrive(int(DriveMode.OFF), 0.0, 0.0)]),
        ("force", {"force_n": 0.04}, [SetDrive(int(DriveMode.CURRENT), 0.0, 0.2)]),  # sqrt(0.04) = 0.2 A
        ("excitation", {"amplitude_v": 3.0, "frequency_hz": 500}, [SetExcitation(3.0, 500)]),
        ("stream", {"action": "start"}, [StreamControl(1, 0)]),
        ("stream", {"action": "stop", "rate_sps": 10000}, [StreamControl(0, 10000)]),
        ("clear_faults", {}, [ClearFaults(0xFFFF)]),
    ],
)
def test_valid_commands(verb, payload, expected):
    msgs = build_commands(verb, payload, LIM, CTX)
    assert msgs == expected
    for m in msgs:  # and the codec accepts them
        encode(m, 1)


@pytest.mark.parametrize(
    "verb,payload,why",
    [
        ("current", {"current_a": float("nan")}, "finite"),
        ("current", {"current_a": float("inf")}, "finite"),
        ("current", {"current_a": 0.41}, "outside"),
        ("current", {"current_a": "0.1"}, "expected a number"),
        ("current", {"current_a": True}, "expected a number"),
        ("current", {}, "missing"),
        ("current", {"current_a": 0.1, "extra": 1}, "unknown field"),
        ("voltage", {"voltage_v": 11}, "outside"),
        ("force", {"force_n": -0.1}, "outside"),
        ("excitation", {"amplitude_v": 3.0, "frequency_hz": 300}, "does not divide"),
        ("excitation", {"amplitude_v": 6.0}, "outside"),
        ("stream", {"action": "go"}, "expected 'start' or 'stop'"),
        ("stream", {"action": "start", "rate_sps": 12345}, "not a multiple"),
        ("launch", {}, "unknown command"),
        ("current", [1, 2], "JSON object"),
    ],
)
def test_invalid_commands_are_rejected_with_reason(verb, payload, why):
    with pytest.raises(CommandRejected, match=why):
        build_commands(verb, payload, LIM, CTX)


def test_force_needs_a_position_estimate():
    ctx = CommandContext(stream_rate_sps=20000, excitation_frequency_hz=1000, force_to_current=None)
    with pytest.raises(CommandRejected, match="no valid position"):
        build_commands("force", {"force_n": 0.01}, LIM, ctx)


def test_force_beyond_current_limit_rejected():
    ctx = CommandContext(stream_rate_sps=20000, excitation_frequency_hz=1000, force_to_current=lambda f: 10 * f)
    with pytest.raises(CommandRejected, match="beyond limits.current_a_max"):
        build_commands("force", {"force_n": 0.1}, LIM, ctx)  # 1.0 A > 0.4 A
