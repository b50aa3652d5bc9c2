"""The runner over a python-can ``virtual`` bus: a test-side host sends commands with the codec and
reads STATUS, FAULT, INFO and SAMPLES; dispatch to several boards; pacing and latency; overruns."""

from __future__ import annotations

import threading
import time

import can
import numpy as np
import pytest
from conftest import samples_arrays
from fakes import FakeHardware
from scipy.stats import theilslopes

from solenoid_protocol import codec
from solenoid_protocol.codec import BoardState, DriveMode, FaultCode, MessageType, RejectCode
from solenoid_sim.runner import BoardConfig, SimRunner
from solenoid_sim.truth import MemoryTruthSink


def run_until(runner: SimRunner, predicate, max_board_s: float = 2.0, step_s: float = 0.002) -> None:
    """Fast mode: run in small steps until ``predicate()`` holds (the virtual bus delivers from
    another thread), failing after ``max_board_s`` of board time."""
    t_end = runner.t_s + max_board_s
    while not predicate():
        assert runner.t_s < t_end, "condition not reached"
        runner.run_for(step_s)


def fake_board(node: int, **kw) -> BoardConfig:
    return BoardConfig(node_id=node, hardware=FakeHardware(**kw.pop("hw", {})), boot_id=node, **kw)


def test_every_command_over_the_bus_fast(buses, host):
    sim_bus, _ = buses
    runner = SimRunner(sim_bus, [fake_board(5)], realtime=False)
    runner.run_for(0.06)  # boot
    host.wait_count(MessageType.STATUS, 1)
    host.send(codec.SetWatchdog(2000), 5)
    host.send(codec.StreamControl(1, 0), 5)
    host.send(codec.SetExcitation(2.0, 2000), 5)
    host.send(codec.SetDrive(DriveMode.CURRENT, 0.0, 0.1), 5)
    host.send(codec.KeepAlive(7), 5)
    host.send(codec.RequestInfo(255), 5)
    host.send(codec.ClearFaults(0xFFFF), 5)
    host.send(codec.SetDrive(DriveMode.CURRENT, 0.0, 0.49), 5)  # beyond the 0.4 A limit
    # The virtual bus delivers asynchronously: run until the board has seen all eight.
    run_until(runner, lambda: runner.snapshot(5).cmd_accepted + runner.snapshot(5).cmd_rejected >= 7)
    runner.run_for(0.3)
    snap = runner.snapshot(5)
    # Seven counted (the keep-alive is not), one of them rejected.
    assert (snap.cmd_accepted, snap.cmd_rejected, snap.last_reject_code) == (6, 1, RejectCode.OUT_OF_RANGE)
    assert snap.state is BoardState.STREAMING and snap.drive_mode is DriveMode.CURRENT
    assert (snap.exc_amplitude_v, snap.exc_frequency_hz, snap.watchdog_timeout_ms) == (2.0, 2000, 2000)
    info = host.wait_count(MessageType.INFO, 3, node=5)
    asm = codec.InfoAssembler()
    assert [asm.add(p) for p in info][-1].identity.serial_number == 1005
    status = host.wait_for(lambda h: any(s.cmd_accepted == 6 for s in h.of(MessageType.STATUS, 5)))
    assert status
    frames = host.wait_count(MessageType.SAMPLES, 250, node=5)
    seq, idx, _, i = samples_arrays(frames)
    assert np.all(np.diff(seq) % 256 == 1) and np.all(np.diff(idx) == 20)
    scaling = info[1]
    i_a = (i.astype(float) - scaling.current_offset_lsb) * scaling.current_scale_a_per_lsb
    assert i_a[-2000:].mean() == pytest.approx(0.1, abs=1e-3)  # the current loop, seen on the stream
    assert not host.decode_errors
    runner.stop()


def test_commands_are_dispatched_to_their_board(buses, host):
    runner = SimRunner(buses[0], [fake_board(n) for n in (1, 2, 3)], realtime=False)
    runner.run_for(0.06)
    host.send(codec.StreamControl(1, 0), 2)
    host.send(codec.SetDrive(DriveMode.VOLTAGE, 1.0, 0.0), 3)
    host.send_raw(codec.make_arbitration_id(MessageType.CMD_STREAM, 9), b"\x01" + bytes(7))  # nobody's
    host.send_raw(0x7F0, b"\x00")  # not protocol v1
    host.send_raw(codec.make_arbitration_id(MessageType.CMD_STREAM, 1), b"\x01" + bytes(7), is_extended_id=True)
    # The bus filters keep the non-command and extended frames out; node 9's command comes in.
    run_until(runner, lambda: runner.stats.rx_frames >= 3)
    runner.run_for(0.05)
    s = {n: runner.snapshot(n) for n in (1, 2, 3)}
    assert [s[n].streaming for n in (1, 2, 3)] == [False, True, False]
    assert [s[n].drive_mode for n in (1, 2, 3)] == [DriveMode.OFF, DriveMode.OFF, DriveMode.VOLTAGE]
    assert [s[n].cmd_accepted + s[n].cmd_rejected for n in (1, 2, 3)] == [0, 1, 1]
    assert runner.stats.rx_ignored >= 1
    frames = host.wait_count(MessageType.SAMPLES, 10, node=2)
    assert frames and not host.of(MessageType.SAMPLES, 1) and not host.of(MessageType.SAMPLES, 3)
    runner.stop()


def test_random_bytes_on_the_bus_are_counted_not_fatal(buses, host):
    runner = SimRunner(buses[0], [fake_board(4, watchdog_timeout_ms=0)], realtime=False)
    runner.run_for(0.06)
    rng = np.random.default_rng(7)
    n = 0
    for base in (0x080, 0x0A0, 0x0C0, 0x0E0, 0x100, 0x120, 0x140):
        for _ in range(40):
            host.send_raw(
                base | 4, rng.integers(0, 256, int(rng.choice([0, 1, 2, 4, 5, 8, 16, 64])), dtype=np.uint8).tobytes()
            )
            n += 1
    run_until(runner, lambda: runner.stats.rx_commands >= n)
    runner.run_for(0.2)
    snap = runner.snapshot(4)
    n_keepalive = runner.boards[4].firmware.n_keepalives  # valid keep-alives are not counted
    assert snap.cmd_accepted + snap.cmd_rejected + n_keepalive == n
    assert snap.cmd_rejected > 0
    assert not runner.errors
    assert host.wait_for(lambda h: any(s.cmd_rejected == snap.cmd_rejected for s in h.of(MessageType.STATUS, 4)))
    runner.stop()


def test_paced_stream_continuity_and_frame_timing(buses, host):
    runner = SimRunner(buses[0], [fake_board(1, autostream=True)], realtime=True, tick_s=0.001)
    runner.start()
    try:
        host.wait_count(MessageType.SAMPLES, 1500, node=1, timeout_s=10)
    finally:
        runner.stop()
    timed = host.timed(MessageType.SAMPLES, 1)
    t_rx = np.array([t for t, _ in timed])
    seq, idx, _, _ = samples_arrays([m for _, m in timed])
    assert np.all(np.diff(seq) % 256 == 1) and np.all(np.diff(idx) == 20)
    # A frame is final when tick (k + 19) * 10 + half has been produced; latency after that instant.
    half = runner.boards[1].firmware.decimator.half
    final_ns = runner.t0_ns + ((idx + 19) * 10 + half + 1) * 5000
    # Frame rate: 20 kS/s / 20 = 1000 frames/s of host time. Measured as the robust (Theil-Sen)
    # slope of arrival time against the frame's simulated time, so that one stall of a busy
    # machine near either end (the runner then catches up in a burst) does not read as a slow
    # stream; end-to-end spans did (890 frames/s after one 324 ms stall in CI).
    slope = theilslopes(t_rx, final_ns / 1e9)[0]
    assert 1.0 / slope == pytest.approx(1.0, rel=0.05)
    latency_s = t_rx - final_ns / 1e9
    # Typically ~1 ms (the 1 ms tick). On a loaded machine another process can stall this one for
    # a while; the runner must then catch up, not drift: the median, overall and over the last
    # 200 frames, stays at a few ms.
    assert np.median(latency_s) < 0.005
    assert np.median(latency_s[-200:]) < 0.005
    assert latency_s.min() > -0.0005  # never before its samples exist (virtual bus stamps at send)


def test_paced_command_latency(buses, host):
    runner = SimRunner(buses[0], [fake_board(2)], realtime=True, tick_s=0.002)
    runner.start()
    try:
        host.wait_count(MessageType.STATUS, 2, node=2)
        lat = []
        for _ in range(20):
            n0 = len(host.of(MessageType.INFO, 2))
            t0 = time.time()
            host.send(codec.RequestInfo(0), 2)
            host.wait_count(MessageType.INFO, n0 + 1, node=2)
            t_rx = [t for t, _ in host.timed(MessageType.INFO, 2)][n0]
            lat.append(t_rx - t0)
    finally:
        runner.stop()
    assert np.median(lat) < 0.005  # recv() wakes the runner as the frame arrives


def test_tx_overruns_when_a_receiver_queue_is_full(channel):
    sim_bus = can.Bus(interface="virtual", channel=channel)
    stuck = can.Bus(interface="virtual", channel=channel, rx_queue_size=5)  # never read
    try:
        runner = SimRunner(sim_bus, [fake_board(6, autostream=True)], realtime=False)
        runner.run_for(0.5)
        snap = runner.snapshot(6)
        assert snap.tx_overruns > 0
        assert runner.stats.frames_dropped >= snap.tx_overruns
        assert not runner.errors
        runner.stop()
    finally:
        sim_bus.shutdown()
        stuck.shutdown()


def test_watchdog_over_the_bus(buses, host):
    runner = SimRunner(buses[0], [fake_board(7)], realtime=False)
    runner.run_for(0.06)
    host.send(codec.SetDrive(DriveMode.VOLTAGE, 2.0, 0.0), 7)
    run_until(runner, lambda: runner.snapshot(7).cmd_accepted >= 1, step_s=0.001)
    runner.run_for(0.6)
    faults = host.wait_count(MessageType.FAULT, 1, node=7)
    assert (faults[0].fault_code, faults[0].fault_event) == (FaultCode.WATCHDOG_TIMEOUT, 1)
    assert host.wait_for(lambda h: h.of(MessageType.STATUS, 7)[-1].state == BoardState.WATCHDOG_TIMEOUT)
    host.send(codec.ClearFaults(0xFFFF), 7)
    run_until(runner, lambda: runner.snapshot(7).cmd_accepted >= 2, step_s=0.001)
    faults = host.wait_count(MessageType.FAULT, 2, node=7)
    assert (faults[1].fault_code, faults[1].fault_event, faults[1].fault_bits) == (FaultCode.WATCHDOG_TIMEOUT, 0, 0)
    runner.stop()


def test_truth_blocks_are_stamped_and_contiguous(buses):
    sink = MemoryTruthSink()
    runner = SimRunner(buses[0], [fake_board(1)], realtime=False, truth=sink)
    runner.run_for(0.2)
    runner.stop()
    a = sink.arrays(runner.board_name(1))
    assert runner.board_name(1) == "sn1001"
    assert np.all(np.diff(a["sample_index"]) == 1) and a["sample_index"][0] == 0
    assert a["sample_index"].size == 4000  # 0.2 s at 20 kS/s
    np.testing.assert_array_equal(np.diff(a["t_ns"]), 50_000)
    assert a["t_ns"][0] == runner.t0_ns
    for block in sink.blocks[runner.board_name(1)]:
        assert block.t0_ns == runner.t0_ns + block.sample_index0 * 50_000


def test_stop_switches_drives_off(buses):
    runner = SimRunner(buses[0], [fake_board(1, initial_drive=(DriveMode.VOLTAGE, 1.0))], realtime=False)
    runner.run_for(0.1)
    assert runner.snapshot(1).drive_mode is DriveMode.VOLTAGE
    runner.stop()
    assert runner.snapshot(1).drive_mode is DriveMode.OFF


def test_over_current_fault_over_the_bus(buses, host):
    runner = SimRunner(buses[0], [fake_board(8, watchdog_timeout_ms=0)], realtime=False)
    runner.run_for(0.06)
    host.send(codec.SetExcitation(0.0, 1000), 8)  # no excitation: 11 V DC does not clip
    host.send(codec.SetDrive(DriveMode.VOLTAGE, 11.0, 0.0), 8)  # 0.55 A in 20 Ohm: over-current
    run_until(runner, lambda: runner.snapshot(8).fault_bits != 0)
    runner.run_for(0.02)
    faults = host.wait_count(MessageType.FAULT, 2, node=8)
    assert [(f.fault_code, f.fault_event) for f in faults[:2]] == [
        (FaultCode.OVER_CURRENT, 1),
        (FaultCode.ADC_SATURATION, 1),
    ]  # one frame each, in code order
    assert host.wait_for(lambda h: h.of(MessageType.STATUS, 8)[-1].state == BoardState.FAULT)
    host.send(codec.SetDrive(DriveMode.VOLTAGE, 1.0, 0.0), 8)
    host.send(codec.ClearFaults(0xFFFF), 8)
    run_until(runner, lambda: runner.snapshot(8).cmd_accepted + runner.snapshot(8).cmd_rejected >= 4)
    runner.run_for(0.02)
    snap = runner.snapshot(8)
    assert snap.last_reject_code is RejectCode.NOT_ALLOWED_IN_STATE and snap.fault_bits == 0
    cleared = host.wait_count(MessageType.FAULT, 4, node=8)[2:]
    assert {(f.fault_code, f.fault_event) for f in cleared} == {
        (FaultCode.OVER_CURRENT, 0),
        (FaultCode.ADC_SATURATION, 0),
    }
    assert cleared[-1].fault_bits == 0
    assert host.wait_for(lambda h: h.of(MessageType.STATUS, 8)[-1].state == BoardState.IDLE)
    runner.stop()


def test_commands_received_during_a_stall_apply_at_their_arrival_instant(buses, host):
    """A stalled simulator catches up; the keep-alives that arrived meanwhile count at the instants
    they arrived, so the watchdog does not see the stall as host silence."""
    runner = SimRunner(buses[0], [fake_board(9, watchdog_timeout_ms=200)], realtime=True, tick_s=0.002)
    runner.start()
    stop = threading.Event()

    def keepalives() -> None:  # a host sending a keep-alive every 50 ms (its behaviour, not a sync)
        k = 0
        while not stop.wait(0.05):
            host.send(codec.KeepAlive(k & 0xFF), 9)
            k += 1

    sender = threading.Thread(target=keepalives)
    try:
        assert runner.wait_for_board_time(0.3, 10)
        sender.start()
        assert runner.wait_for_board_time(0.6, 10)
        stalled = threading.Event()
        runner.call(lambda: stalled.wait(0.6))  # hold the runner for 600 ms: it falls behind
        assert runner.wait_for_board_time(runner.t_s + 0.5, 10)  # caught up and ran on
        assert runner.stats.lag_max_s > 0.4
        snap = runner.snapshot(9)
        assert snap.state is BoardState.IDLE and not snap.fault_bits & FaultCode.WATCHDOG_TIMEOUT.bit
    finally:
        stop.set()
        if sender.is_alive():
            sender.join()
        runner.stop()
