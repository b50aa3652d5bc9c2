"""The command path's pure parts: bounded parsing, the board's own rules, the coalescing queue."""

import threading
import time

import pytest

from solenoid_protocol import BoardState, DriveMode, SetDrive, SetExcitation, StreamControl
from solenoid_service.config import LimitsConfig
from solenoid_service.errors import CommandRejected
from solenoid_service.runtime.command_queue import CONFIG, CONFIG_QUEUE_MAX, DRIVE, CommandQueue
from solenoid_service.runtime.commands import REASONS, CommandContext, build_commands, parse_payload

LIM = LimitsConfig()
# The fake board's facts: 200 kS/s ADC, streaming at 20 kS/s with a 1 kHz carrier, 12 V / 0.5 A limits.
BOARD = CommandContext(
    stream_rate_sps=20000,
    excitation_frequency_hz=1000,
    adc_rate_sps=200000,
    voltage_limit_v=12.0,
    current_limit_a=0.5,
    board_state=int(BoardState.STREAMING),
    streaming=True,
)


def rejected(verb, body, ctx=BOARD, limits=LIM) -> CommandRejected:
    with pytest.raises(CommandRejected) as ei:
        build_commands(verb, body, limits, ctx)
    assert ei.value.reason in REASONS
    return ei.value


# ------------------------------------------------------------------ parsing: the crashes
@pytest.mark.parametrize(
    "body",
    [
        b'{"current_a": ' + b"9" * 400 + b"}",  # OverflowError in math.isfinite before
        b'{"current_a": ' + b"9" * 5000 + b"}",  # ValueError (int_max_str_digits) before
    ],
)
def test_huge_integers_are_refused_not_raised(body):
    try:
        obj = parse_payload(body, max_bytes=1 << 20)
    except CommandRejected as err:
        assert err.reason in ("too_large", "malformed")
        return
    # a literal too long to be an exact int is read as a float: here inf, never a valid setpoint
    assert rejected("current", obj).reason in ("invalid_field", "out_of_range")


def test_huge_integer_in_an_integer_field_is_out_of_range():
    obj = parse_payload(b'{"action": "start", "rate_sps": ' + b"1" * 300 + b"}", max_bytes=4096)
    assert rejected("stream", obj).reason == "out_of_range"
    # an exact int of many digits still compares exactly (no float rounding to a valid value)
    assert rejected("clear_faults", {"mask": 10**30}).reason == "out_of_range"


def test_deep_nesting_is_refused_before_json_recurses():
    body = b"[" * 100_000 + b"]" * 100_000  # RecursionError before
    with pytest.raises(CommandRejected) as ei:
        parse_payload(body, max_bytes=1 << 20)
    assert ei.value.reason == "malformed" and "deep" in str(ei.value)
    # brackets inside strings are not nesting
    assert parse_payload(b'{"action": "[[[[[[[[[[[[[[[[[["}', 4096) == {"action": "[" * 18}


def test_size_is_bounded_before_parsing():
    with pytest.raises(CommandRejected) as ei:
        parse_payload(b" " * 4097, max_bytes=4096)
    assert ei.value.reason == "too_large" and "4097" in str(ei.value) and "4096" in str(ei.value)


@pytest.mark.parametrize("body", [b"\xff\xfe", b"{", b"nul", b'{"a": 1}garbage'])
def test_not_json_is_malformed(body):
    with pytest.raises(CommandRejected) as ei:
        parse_payload(body, 4096)
    assert ei.value.reason == "malformed"


def test_nan_and_infinity_literals_are_refused():
    for lit in (b"NaN", b"Infinity", b"-Infinity", b"1e999"):
        obj = parse_payload(b'{"current_a": ' + lit + b"}", 4096)
        assert rejected("current", obj).reason in ("invalid_field", "out_of_range")


def test_empty_body_is_an_empty_object():
    assert parse_payload(b"", 4096) == {} and parse_payload(None, 4096) == {}


# ------------------------------------------------------------------ the board's rules (false success)
def test_stream_rate_must_divide_the_adc_rate():
    err = rejected("stream", {"action": "start", "rate_sps": 7000})  # 200000 / 7000 is not whole
    assert err.reason == "rate_not_divisor_of_adc_rate" and "7000" in str(err) and "200000" in str(err)


def test_rate_change_while_streaming_is_refused():
    err = rejected("stream", {"action": "start", "rate_sps": 10000})
    assert err.reason == "rate_change_while_streaming" and "20000" in str(err) and "10000" in str(err)
    # stopping with a new rate is what the board accepts, and so is the same rate while streaming
    assert build_commands("stream", {"action": "stop", "rate_sps": 10000}, LIM, BOARD) == [StreamControl(0, 10000)]
    assert build_commands("stream", {"action": "start", "rate_sps": 20000}, LIM, BOARD) == [StreamControl(1, 20000)]
    idle = CommandContext(**{**BOARD.__dict__, "streaming": False, "board_state": int(BoardState.IDLE)})
    assert build_commands("stream", {"action": "start", "rate_sps": 10000}, LIM, idle) == [StreamControl(1, 10000)]


def test_excitation_needs_four_samples_per_cycle():
    err = rejected("excitation", {"amplitude_v": 3.0, "frequency_hz": 10000})  # N = 20000 / 10000 = 2
    assert err.reason == "samples_per_cycle_below_4" and "2" in str(err)
    assert build_commands("excitation", {"amplitude_v": 3.0, "frequency_hz": 5000}, LIM, BOARD) == [
        SetExcitation(3.0, 5000)
    ]  # N = 4


@pytest.mark.parametrize(
    "rate,reason",
    [
        (20005, "rate_not_divisor_of_adc_rate"),  # 200000 / 20005 not whole
        (2000, "samples_per_cycle_below_4"),  # 2000 / 1000 = 2
    ],
)
def test_stream_rules(rate, reason):
    idle = CommandContext(**{**BOARD.__dict__, "streaming": False})
    assert rejected("stream", {"action": "start", "rate_sps": rate}, idle).reason == reason


def test_board_limits_tighter_than_the_config_apply():
    ctx = CommandContext(**{**BOARD.__dict__, "current_limit_a": 0.2})
    err = rejected("current", {"current_a": 0.3}, ctx)  # within limits.current_a_max 0.4, above the board's 0.2
    assert err.reason == "out_of_range" and "current_limit_a" in str(err)


def test_state_rules():
    fault = CommandContext(**{**BOARD.__dict__, "board_state": int(BoardState.FAULT)})
    assert rejected("current", {"current_a": 0.1}, fault).reason == "not_allowed_in_state"
    assert rejected("excitation", {"amplitude_v": 2.0}, fault).reason == "not_allowed_in_state"
    assert build_commands("off", {}, LIM, fault) == [SetDrive(int(DriveMode.OFF), 0.0, 0.0)]
    booting = CommandContext(**{**BOARD.__dict__, "board_state": int(BoardState.BOOTING)})
    assert rejected("off", {}, booting).reason == "not_allowed_in_state"


# ------------------------------------------------------------------ the queue
class Recorder:
    def __init__(self):
        self.sent = []
        self.cond = threading.Condition()

    def __call__(self, key, msgs):
        with self.cond:
            self.sent.append((time.monotonic(), key, msgs))
            self.cond.notify_all()

    def wait(self, n, timeout=10.0):
        with self.cond:
            return self.cond.wait_for(lambda: len(self.sent) >= n, timeout)


def drive(i):
    return [SetDrive(int(DriveMode.CURRENT), 0.0, i * 1e-4)]


def test_flood_is_coalesced_newest_wins_and_rate_limited():
    rec = Recorder()
    q = CommandQueue(rec, rate_hz=50.0)  # at most one command per 20 ms per board
    t0 = time.monotonic()
    n = 0
    while time.monotonic() - t0 < 0.5:
        n += 1
        assert q.submit("b", DRIVE, drive(n)) is None
    last = drive(n)
    # the newest setpoint is the one that goes out last
    assert rec.wait(1)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and rec.sent[-1][2] != last:
        time.sleep(0.01)
    assert rec.sent[-1][2] == last
    elapsed = rec.sent[-1][0] - rec.sent[0][0]
    # 50 Hz: sends are >= 20 ms apart; over the flood's ~0.5 s that is at most ~26 commands
    gaps = [b[0] - a[0] for a, b in zip(rec.sent, rec.sent[1:])]
    assert min(gaps) >= 0.019, gaps
    assert len(rec.sent) <= elapsed / 0.02 + 1
    st = q.stats("b")
    assert st["submitted"] == n and st["forwarded"] == len(rec.sent) and st["coalesced"] == n - len(rec.sent)
    q.close()


def test_config_commands_keep_their_order_and_are_bounded():
    rec = Recorder()
    gate = threading.Event()

    def slow(key, msgs):
        gate.wait(5)
        rec(key, msgs)

    q = CommandQueue(slow, rate_hz=1000.0)
    cmds = [[StreamControl(0, 0)], [SetExcitation(1.0, 1000)], [StreamControl(1, 0)]]
    for c in cmds:
        assert q.submit("b", CONFIG, c) is None
    # the sender holds one command while the gate is shut; fill the rest of the FIFO
    reasons = [q.submit("b", CONFIG, [StreamControl(1, 0)]) for _ in range(CONFIG_QUEUE_MAX + 2)]
    assert "queue_full" in reasons
    gate.set()
    assert rec.wait(3)
    assert [m for _, _, m in rec.sent[:3]] == cmds
    assert q.stats("b")["refused"]["queue_full"] == reasons.count("queue_full")
    q.close()


def test_close_makes_the_final_action_the_last_send():
    rec = Recorder()
    q = CommandQueue(rec, rate_hz=10000.0)
    stop = threading.Event()

    def flood():
        i = 0
        while not stop.is_set():
            i += 1
            q.submit("b", DRIVE, drive(i % 1000))

    threads = [threading.Thread(target=flood) for _ in range(3)]
    for t in threads:
        t.start()
    assert rec.wait(20)
    q.close(final=lambda: rec("b", ["OFF"]))
    n_at_close = len(rec.sent)
    time.sleep(0.1)  # floods keep submitting after close: nothing of theirs may be sent
    stop.set()
    for t in threads:
        t.join()
    assert rec.sent[-1][2] == ["OFF"] and len(rec.sent) == n_at_close
    assert q.submit("b", DRIVE, drive(1)) == "stopping"
    assert q.stats("b")["refused"]["stopping"] >= 1


def test_protocol_doc_lists_every_reason():
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[2] / "protocol" / "PROTOCOL.md").read_text()
    section = doc[doc.index("#### Command handling in the service") : doc.index("### 4.6 ")]
    listed = [line.split("|")[1].strip().strip("`") for line in section.splitlines() if line.startswith("| `")]
    assert listed == list(REASONS)
