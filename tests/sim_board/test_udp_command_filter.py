"""The kernel socket filter on a ``udp_multicast`` bus: the simulator no longer receives (and
decodes) its own frames, or any other non-command frame, while commands still arrive.

The socket tests need the test network namespace (udp_multicast with hop limit 0), as every
udp_multicast test here does.
"""

from __future__ import annotations

import sys

import can
import pytest
from can.interfaces.udp_multicast.utils import pack_message
from conftest import Host
from fakes import FakeHardware

from solenoid_protocol import codec
from solenoid_protocol.codec import DriveMode, MessageType
from solenoid_sim.canbus import COMMAND_ID_RANGE, attach_udp_command_filter, install_command_filters
from solenoid_sim.runner import BoardConfig, SimRunner

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="socket filters are Linux's")


def test_the_layout_the_filter_reads_is_python_cans():
    """The program reads the identifier at byte 35 of python-can's msgpack packing; if python-can
    changed it, the filter would accept everything (safe, but the saving would be gone)."""
    for arb in (0x001, 0x07F, 0x080, 0x0FF, 0x1BF, 0x201, 0x7FF):
        raw = pack_message(
            can.Message(arbitration_id=arb, data=bytes(64), is_extended_id=False, is_fd=True, bitrate_switch=True)
        )
        assert raw[:12] == b"\x8b\xa9timestamp\xcb" and raw[20:35] == b"\xaearbitration_id"
        enc = raw[35]
        got = enc if enc < 0x80 else raw[36] if enc == 0xCC else int.from_bytes(raw[36:38], "big")
        assert got == arb
    assert COMMAND_ID_RANGE == (int(MessageType.CMD_SET_DRIVE), int(MessageType.CMD_CAL_COMMIT) | 0x1F)


def _udp_pair(channel: str, port: int) -> tuple[can.BusABC, can.BusABC]:
    opts = dict(interface="udp_multicast", channel=channel, port=port, hop_limit=0)
    return can.Bus(**opts), can.Bus(**opts)


def _drain(bus: can.BusABC, quiet_s: float = 0.3) -> list[can.Message]:
    out = []
    while (m := bus.recv(quiet_s)) is not None:
        out.append(m)
    return out


@linux_only
def test_filter_keeps_commands_and_drops_the_rest(mcast_channel):
    sim, host = _udp_pair(mcast_channel, 43620)
    try:
        assert attach_udp_command_filter(sim)
        ids = [0x001, 0x020, 0x07F, 0x080, 0x0A5, 0x0FF, 0x100, 0x1BF, 0x1C0, 0x201, 0x405, 0x605, 0x7FF]
        for arb in ids:
            host.send(can.Message(arbitration_id=arb, data=bytes(8), is_extended_id=False, is_fd=True))
        sim.send(can.Message(arbitration_id=0x203, data=bytes(64), is_extended_id=False, is_fd=True))  # its own
        got = [m.arbitration_id for m in _drain(sim)]
        lo, hi = COMMAND_ID_RANGE
        assert got == [a for a in ids if lo <= a <= hi]
        # The other socket on the bus is untouched: it hears everything, the simulator's frame too.
        assert [m.arbitration_id for m in _drain(host)] == [*ids, 0x203]
    finally:
        sim.shutdown()
        host.shutdown()


@linux_only
def test_runner_on_udp_multicast_never_sees_its_own_samples(mcast_channel):
    sim_bus, host_bus = _udp_pair(mcast_channel, 43621)
    host = Host(host_bus)
    board = BoardConfig(node_id=3, hardware=FakeHardware(), boot_id=3, autostream=True, watchdog_timeout_ms=0)
    runner = SimRunner(sim_bus, [board], realtime=True)
    runner.start()
    try:
        host.wait_count(MessageType.SAMPLES, 200, node=3, timeout_s=30)
        assert runner.stats.frames_sent >= 200
        host.send_raw(0x7F0, b"\x00")  # not protocol v1: dropped before the runner too
        host.send(codec.SetDrive(DriveMode.VOLTAGE, 1.0, 0.0), 3)
        assert runner.wait_until(lambda r: r.snapshot(3).drive_mode is DriveMode.VOLTAGE, 10.0)
        # Its later frames reach its socket as they reach the host's: once the host has 100 more,
        # the runner (which reads its socket every tick) would have counted them, unfiltered.
        n_seen = len(host.of(MessageType.SAMPLES, 3))
        host.wait_count(MessageType.SAMPLES, n_seen + 100, node=3, timeout_s=30)
        # Everything it received is the one command: none of its hundreds of frames, nor 0x7F0.
        assert runner.stats.rx_frames == runner.stats.rx_commands == 1
    finally:
        runner.stop()
        host.close()
        sim_bus.shutdown()
        host_bus.shutdown()


def test_backends_without_a_socket_are_left_alone(buses):
    assert not install_command_filters(buses[0])  # virtual: python-can filters in software
