"""The board's parts on their own: the stream encoder without a firmware, the command handler and
firmware without a Board, and the Board as their composition (its attributes are the parts').

test_board_firmware.py tests the behaviour through the Board; these pin the seams between the parts.
"""

from __future__ import annotations

import numpy as np
import pytest
from fakes import FakeHardware

from solenoid_protocol import codec
from solenoid_protocol.codec import SAMPLES_INDEX_MODULO, BoardState, DriveMode, MessageType, RejectCode
from solenoid_sim.board import Board
from solenoid_sim.commands import CommandHandler
from solenoid_sim.firmware import Firmware
from solenoid_sim.stream import StreamEncoder

NODE = 5


def _codes(k0: int, m: int) -> np.ndarray:
    """Float code values whose sample k is (k mod 4096) on v and 4095 - that on i: each frame's
    content says which samples it holds."""
    k = np.arange(k0, k0 + m) % 4096
    return np.vstack([k, 4095 - k]).astype(float)


def _frames(enc: StreamEncoder) -> list[codec.SamplesFrame]:
    return [codec.decode(a, d)[1] for a, d in enc.pop_tx()]


def test_encoder_frames_twenty_samples_and_carries_the_rest_over():
    enc = StreamEncoder(NODE)
    enc.push_samples(100, _codes(100, 45))  # 2 frames (100..139), 5 samples wait
    enc.push_samples(145, _codes(145, 15))  # contiguous: 5 + 15 = the third frame (140..159)
    frames = _frames(enc)
    assert [f.sample_index for f in frames] == [100, 120, 140]
    assert [f.seq for f in frames] == [0, 1, 2]
    for f in frames:  # v holds k mod 4096, i its complement: every sample where it belongs
        assert list(f.v_codes) == list(range(f.sample_index, f.sample_index + 20))
        assert list(f.i_codes) == [4095 - k for k in f.v_codes]
    assert enc.samples_id == codec.make_arbitration_id(MessageType.SAMPLES, NODE)


def test_encoder_restart_drops_a_partial_frame_and_requantises():
    enc = StreamEncoder(NODE)
    enc.push_samples(0, _codes(0, 30))  # one frame, 10 samples wait
    enc.restart_framing()  # e.g. streaming stopped: those 10 are not sent
    out = np.full((2, 20), 2048.4)
    out[0, 0], out[1, 1] = -3.0, 5000.0  # outside the 12-bit range: clipped to it
    enc.push_samples(40, out)
    frames = _frames(enc)
    assert [f.sample_index for f in frames] == [0, 40]
    assert frames[1].v_codes[0] == 0 and frames[1].i_codes[1] == 4095 and frames[1].v_codes[1] == 2048


def test_encoder_index_wraps_at_2_pow_24_and_seq_at_256():
    enc = StreamEncoder(NODE)
    enc.seq = 255
    k0 = SAMPLES_INDEX_MODULO - 20  # the second frame starts at 2^24, sent as index 0
    enc.push_samples(k0, _codes(k0, 40))
    frames = _frames(enc)
    assert [(f.seq, f.sample_index) for f in frames] == [(255, SAMPLES_INDEX_MODULO - 20), (0, 0)]


def test_encoder_counts_what_the_runner_reports():
    enc = StreamEncoder(NODE)
    enc.note_samples_sent(7, 3)
    enc.note_tx_result(codec.make_arbitration_id(MessageType.STATUS, NODE), True)
    enc.note_tx_result(codec.make_arbitration_id(MessageType.SAMPLES, NODE), False)
    enc.note_tx_result(codec.make_arbitration_id(MessageType.STATUS, NODE), False)  # not an overrun
    assert (enc.frames_sent, enc.tx_overruns) == (8, 4)


def test_encoder_refuses_a_bad_node_id():
    with pytest.raises(Exception, match="node"):
        StreamEncoder(32)


def test_command_handler_drives_a_firmware_without_a_board():
    hw = FakeHardware()
    tx = StreamEncoder(NODE)
    fw = Firmware(NODE, hw, hw.board_spec(), tx, boot_id=1)
    commands = CommandHandler(fw)
    frame = codec.encode(codec.SetDrive(int(DriveMode.VOLTAGE), 2.0, 0.0), NODE)
    assert commands.handle_frame(*frame) is RejectCode.NOT_ALLOWED_IN_STATE  # still booting
    fw.advance(round(0.06 * 200_000))
    assert fw.state is BoardState.IDLE
    assert commands.handle_frame(*frame) is None
    assert fw.drive_mode is DriveMode.VOLTAGE and fw.voltage_setpoint_v == 2.0
    assert commands.handle_frame(*codec.encode(codec.SetDrive(int(DriveMode.VOLTAGE), 2.0, 0.0), NODE + 1)) is None
    assert (fw.cmd_accepted, fw.cmd_rejected) == (1, 1)  # the other node's command is not counted
    assert commands.handle_frame(frame[0], b"\x01") is RejectCode.MALFORMED
    assert (fw.cmd_rejected, fw.last_reject_code) == (2, RejectCode.MALFORMED)
    sent = [type(codec.decode(a, d)[1]).__name__ for a, d in tx.pop_low_rate_tx()]
    assert sent[:4] == ["Status", "InfoIdentity", "InfoScaling", "InfoCalibration"]  # boot: STATUS, INFO


def test_board_attributes_are_its_parts():
    b = Board(NODE, FakeHardware(), boot_id=9)
    b.advance(round(0.06 * 200_000))
    assert b.tick == b.firmware.tick and b.state is b.firmware.state is BoardState.IDLE
    b.cmd_accepted = 0xFFFF  # a register written through the Board is the firmware's
    assert b.firmware.cmd_accepted == 0xFFFF
    b.collect_truth = False
    assert b.firmware.collect_truth is False
    status = [a for a, _ in b.pop_tx() if a == codec.make_arbitration_id(MessageType.STATUS, NODE)]
    # STATUS at power-on (BOOTING) and on entering IDLE at 50 ms; each one advances heartbeat_seq.
    assert b.heartbeat_seq == b.tx.heartbeat_seq == len(status) == 2
    assert b.frames_sent == b.tx.frames_sent == 0  # nothing was reported sent: no runner here
    with pytest.raises(AttributeError):
        b.state = BoardState.FAULT  # derived: read-only, as it always was
