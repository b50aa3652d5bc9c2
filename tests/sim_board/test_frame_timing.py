"""When the simulator sends a SAMPLES frame: at the tick its newest sample becomes final, as a real
board would, not on a tick grid of its own (which would hold each frame back by up to a tick, by a
phase that depends on when streaming started). Offline and deterministic: no wall clock."""

from __future__ import annotations

import can
from fakes import FakeHardware

from solenoid_protocol import codec
from solenoid_protocol.codec import SAMPLES_PER_FRAME
from solenoid_sim.runner import BoardConfig, SimRunner, build_board


def _streaming_board(start_tick: int):
    """A board that started streaming at ADC tick ``start_tick`` (so its frames have that phase)."""
    board = build_board(BoardConfig(node_id=1, hardware=FakeHardware(), boot_id=1))
    board.advance(start_tick)
    board.firmware.set_stream(board.firmware.stream_rate_sps, True)
    return board


def _frames(board) -> list[int]:
    """First sample index of each SAMPLES frame produced since the last call."""
    out = board.pop_samples()
    return [] if out is None else [int(k) for k in out.sample_index]


def test_next_frame_tick_is_the_first_tick_at_which_that_frame_exists():
    for start in (12000, 12004, 12136, 12196):  # after boot (10,000 ticks), several stream phases
        board = _streaming_board(start)
        _frames(board)
        ovs = board.firmware._ovs
        for _ in range(5):
            t = board.next_frame_tick()
            first = board.tx.next_frame_start(board.firmware.decimator.next_k)
            due = -(-t // ovs) * ovs  # the board advances in whole DAC periods
            board.advance(due - ovs)
            assert first not in _frames(board)  # one DAC period earlier: not complete yet
            board.advance(due)
            made = _frames(board)
            assert made[-1:] == [first]  # now it is, and it is the newest frame


def test_a_not_streaming_board_has_no_frame_to_wait_for():
    board = build_board(BoardConfig(node_id=1, hardware=FakeHardware(), boot_id=1))
    board.firmware.set_stream(board.firmware.stream_rate_sps, False)
    assert board.next_frame_tick() is None


def _waits(align: bool, shift: int) -> tuple[list[int], int]:
    """ADC ticks each tick's newest frame waited after it was complete (20 ticks of 1 ms, driven
    without the wall clock) after one tick ``shift`` DAC periods long (as a catch-up after a stall
    makes one: the tick grid's phase moves); and the DAC period."""
    chan = f"frame-timing-{align}-{shift}"
    tx = can.Bus(interface="virtual", channel=chan, receive_own_messages=False)
    rx = can.Bus(interface="virtual", channel=chan, receive_own_messages=False)
    try:
        runner = SimRunner(
            tx, [BoardConfig(node_id=1, hardware=FakeHardware(), boot_id=1)], realtime=False, tick_s=0.001
        )
        runner.align_frames = align
        fw = runner.boards[1].firmware
        runner.run_for(0.06)  # past boot
        fw.set_stream(fw.stream_rate_sps, True)
        runner._iteration(runner.tick + shift * fw._ovs)
        while rx.recv(0.0) is not None:
            pass
        waits = []
        for _ in range(20):
            due = runner.tick + runner._tick_ticks
            runner._iteration(runner._frame_end_before(due) if align else due)
            newest = None
            while (m := rx.recv(0.0)) is not None:
                mtype, _node = codec.split_arbitration_id(m.arbitration_id)
                if mtype is codec.MessageType.SAMPLES:
                    newest = codec.decode_samples(bytes(m.data)).sample_index
            if newest is not None:
                done = (newest + SAMPLES_PER_FRAME - 1) * fw.decimation + fw.decimator.half + 1
                waits.append(runner.tick - done)
        return waits, fw._ovs
    finally:
        tx.shutdown()
        rx.shutdown()


def test_realtime_ticks_end_where_the_frame_is_complete():
    """From the second tick on, every frame goes out in the tick that completes it, less than a
    DAC period after; on the runner's own grid (alignment off) a frame waits up to a tick, by a
    phase that moves whenever the runner catches up."""
    unaligned = []
    for shift in (1, 11, 23, 37):  # grid phases 40 to 180 ADC ticks apart
        waits, ovs = _waits(True, shift)
        assert len(waits) >= 18 and 0 <= min(waits) and max(waits[1:]) < ovs
        waits, ovs = _waits(False, shift)
        assert len(waits) >= 18 and min(waits) >= 0
        unaligned.append(max(waits))
    assert max(unaligned) >= 25 * ovs  # (a frame lasts 50 DAC periods: some phase is far off)
