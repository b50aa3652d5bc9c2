"""The service's own reader for python-can's udp_multicast bus reads exactly what python-can reads.

udp_multicast with hop limit 0, inside the test network namespace (``tools/in-netns``) only. On
loopback a datagram is in every receiver's queue when ``sendto`` returns, so nothing waits here.
"""
from __future__ import annotations

import socket

import can
import pytest

from solenoid_service.runtime.canbus import Drainer, UdpMulticastDrainer, make_drainer, open_bus, selectable_fd
from solenoid_service.config import CanChannelConfig

GROUP, PORT = "239.74.163.30", 43190
FIELDS = ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "dlc", "is_fd",
          "bitrate_switch", "error_state_indicator", "channel")


def only_loopback() -> bool:
    return sorted(name for _, name in socket.if_nameindex()) == ["lo"]


pytestmark = pytest.mark.skipif(not only_loopback(), reason="udp_multicast only inside tools/in-netns")


def bus() -> can.BusABC:
    return can.Bus(interface="udp_multicast", channel=GROUP, port=PORT, hop_limit=0, fd=True)


def frames() -> list[can.Message]:
    return [
        can.Message(arbitration_id=0x201, data=bytes(range(64)), is_fd=True, bitrate_switch=True, is_extended_id=False),
        can.Message(arbitration_id=0x401, data=bytes(8), is_fd=False, is_extended_id=False),
        can.Message(arbitration_id=0x1234567, data=b"\x01\x02", is_fd=True, is_extended_id=True),
        can.Message(arbitration_id=0x7E1, data=bytes(12), is_fd=True, is_extended_id=False, error_state_indicator=True),
        can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=4, is_extended_id=False),
    ]


def test_drainer_reads_what_python_can_reads():
    ref, ours, tx = bus(), bus(), bus()
    drainer = make_drainer(ours)
    try:
        assert isinstance(drainer, UdpMulticastDrainer)
        assert selectable_fd(ours) == ours.fileno()
        sent = frames() * 3
        for m in sent:
            tx.send(m)
        expected = []
        while (m := ref.recv(0.0)) is not None:
            expected.append(m)
        got = drainer.drain(5)          # a limit is a limit ...
        got += drainer.drain(1000)      # ... and the rest follows
        assert drainer.drain(1000) == []  # empty: returns at once
        assert len(expected) == len(got) == len(sent)
        for e, g, s in zip(expected, got, sent):
            for f in FIELDS:
                assert getattr(g, f) == getattr(e, f), f
            assert bytes(g.data) == bytes(e.data) == bytes(s.data)
            assert abs(g.timestamp - e.timestamp) < 1.0 and g.timestamp > 1e9  # the kernel's receive time
    finally:
        drainer.close()
        for b in (ref, ours, tx):
            b.shutdown()


def test_drainer_refuses_what_python_can_refuses():
    ref, ours = bus(), bus()
    drainer = make_drainer(ours)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
    try:
        raw.sendto(b"\xc1 not msgpack", (GROUP, PORT))
        with pytest.raises(can.CanOperationError):
            ref.recv(0.0)
        with pytest.raises(can.CanOperationError):
            drainer.drain(10)
    finally:
        raw.close()
        drainer.close()
        ref.shutdown()
        ours.shutdown()


def test_service_bus_gets_a_larger_receive_buffer():
    plain = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    default = plain.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    plain.close()
    b = open_bus(CanChannelConfig(interface="udp_multicast", channel=GROUP, options={"port": PORT}))
    try:
        with open("/proc/sys/net/core/rmem_max") as fh:
            rmem_max = int(fh.read())
        got = b._multicast._socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        assert got >= default and (got > default or rmem_max <= default // 2)
    finally:
        b.shutdown()


def test_other_buses_are_drained_by_recv():
    v = can.Bus(interface="virtual", channel="drain-virtual", receive_own_messages=True)
    try:
        assert selectable_fd(v) is None
        d = make_drainer(v)
        assert type(d) is Drainer
        for m in frames()[:3]:
            v.send(m)
        assert [m.arbitration_id for m in d.drain(2)] == [0x201, 0x401]
        assert [m.arbitration_id for m in d.drain(10)] == [0x1234567]
        assert d.drain(10) == []
    finally:
        v.shutdown()
