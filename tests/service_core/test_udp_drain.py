"""The service's own reader for python-can's udp_multicast bus reads exactly what python-can reads.

It uses no private attribute of python-can (a bus whose internals moved is still read fast), and
where what it relies on does not hold it is not used: the service then reads through ``recv``,
and reads the same frames. With the python-can these tests run against, the fast reader must be
the one chosen: a python-can release that disengages it fails here loudly, not in production.

udp_multicast with hop limit 0, inside the test network namespace (``tools/in-netns``) only. On
loopback a datagram is in every receiver's queue when ``sendto`` returns, so nothing waits here.
"""

from __future__ import annotations

import logging
import os
import socket

import can
import pytest
from can.interfaces.udp_multicast import UdpMulticastBus as PythonCanUdpMulticastBus

from solenoid_service.config import CanChannelConfig
from solenoid_service.runtime import canbus
from solenoid_service.runtime.canbus import Drainer, UdpMulticastDrainer, make_drainer, open_bus, selectable_fd

GROUP, PORT = "239.74.163.30", 43190
FIELDS = (
    "arbitration_id",
    "is_extended_id",
    "is_remote_frame",
    "is_error_frame",
    "dlc",
    "is_fd",
    "bitrate_switch",
    "error_state_indicator",
    "channel",
)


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
        got = drainer.drain(5)  # a limit is a limit ...
        got += drainer.drain(1000)  # ... and the rest follows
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
        with socket.socket(fileno=os.dup(b.fileno())) as sock:
            got = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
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


def read_all(reader) -> list[can.Message]:
    """Everything queued, through a Drainer (all of it is queued already: see the module docstring)."""
    out, more = [], reader.drain(1000)
    while more:
        out += more
        more = reader.drain(1000)
    return out


def same_frames(got: list[can.Message], expected: list[can.Message]) -> None:
    assert len(got) == len(expected)
    for g, e in zip(got, expected):
        for f in FIELDS:
            assert getattr(g, f) == getattr(e, f), f
        assert bytes(g.data) == bytes(e.data)


class UdpMulticastBus(PythonCanUdpMulticastBus):
    """python-can's bus with its private state under another name, as a later release may keep it.

    Same class name (the service chooses readers by it) and the same public API; anything that
    reads ``bus._multicast`` (or what is behind it) fails with AttributeError here.
    """

    def fileno(self) -> int:
        return self._moved.fileno()

    def shutdown(self) -> None:
        can.BusABC.shutdown(self)
        self._moved.shutdown()


def moved(b: PythonCanUdpMulticastBus) -> UdpMulticastBus:
    b.__class__ = UdpMulticastBus
    b._moved = b.__dict__.pop("_multicast")
    return b


def test_fast_reader_needs_no_private_attribute_of_python_can():
    ref, ours, tx = bus(), moved(bus()), bus()
    with pytest.raises(AttributeError):
        ours._multicast  # noqa: B018 - the point: the private attribute is gone
    drainer = make_drainer(ours)
    try:
        assert isinstance(drainer, UdpMulticastDrainer)
        assert selectable_fd(ours) == ours.fileno()
        for m in frames():
            tx.send(m)
        expected = read_all(Drainer(ref))
        same_frames(read_all(drainer), expected)
    finally:
        drainer.close()
        for b in (ref, ours, tx):
            b.shutdown()


def pack_renamed_keys(message: can.Message) -> bytes:
    """python-can's wire format with a field renamed, as a later release might send it."""
    import msgpack

    return msgpack.packb(
        {
            "timestamp": message.timestamp,
            "can_id": message.arbitration_id,
            "data": bytes(message.data),
            "is_fd": message.is_fd,
        },
        use_bin_type=True,
    )


def pack_as_list(message: can.Message) -> bytes:
    """python-can's wire format as a positional array instead of a map."""
    import msgpack

    return msgpack.packb([message.timestamp, message.arbitration_id, bytes(message.data)], use_bin_type=True)


def pack_new_signature(message: can.Message, *, version: int) -> bytes:
    """python-can's ``pack_message`` with a new required argument."""
    raise AssertionError("not reached: the probe's TypeError comes first")


@pytest.mark.parametrize(
    "pack",
    [None, pack_renamed_keys, pack_as_list, pack_new_signature],
    ids=["missing", "renamed-keys", "as-list", "new-signature"],
)
def test_fast_reader_falls_back_to_recv_when_python_can_changes(monkeypatch, caplog, pack):
    monkeypatch.setattr(canbus, "_python_can_udp_pack", lambda: pack)
    ref, ours, tx = bus(), bus(), bus()
    caplog.set_level(logging.INFO, logger=canbus.__name__)
    drainer = make_drainer(ours)
    try:
        assert type(drainer) is Drainer
        assert "udp_multicast fast reader not used" in caplog.text  # said once, where an operator looks
        sent = frames()
        for m in sent:
            tx.send(m)
        expected = read_all(Drainer(ref))
        got = read_all(drainer)
        same_frames(got, expected)
        assert [bytes(m.data) for m in got] == [bytes(m.data) for m in sent]
    finally:
        drainer.close()
        for b in (ref, ours, tx):
            b.shutdown()


def test_fast_reader_is_not_used_on_a_filtered_bus():
    """python-can filters in software, after its recv: the fast reader would bypass the filters."""
    ours = can.Bus(
        interface="udp_multicast",
        channel=GROUP,
        port=PORT,
        hop_limit=0,
        fd=True,
        can_filters=[{"can_id": 0x201, "can_mask": 0x7FF, "extended": False}],
    )
    tx = bus()
    drainer = make_drainer(ours)
    try:
        assert type(drainer) is Drainer
        for m in frames():
            tx.send(m)
        assert [m.arbitration_id for m in read_all(drainer)] == [0x201]
    finally:
        drainer.close()
        ours.shutdown()
        tx.shutdown()


def test_fast_reader_is_not_used_on_a_classical_can_bus():
    """python-can in CAN 2.0 mode drops FD frames in its recv; only recv knows to."""
    ours = can.Bus(interface="udp_multicast", channel=GROUP, port=PORT, hop_limit=0, fd=False)
    tx = bus()
    drainer = make_drainer(ours)
    try:
        assert type(drainer) is Drainer
        for m in frames():
            tx.send(m)
        # A dropped frame ends a pass (recv returns None for it), so take one pass per datagram.
        got = [m for _ in frames() for m in drainer.drain(1000)]
        assert [m.arbitration_id for m in got] == [0x401, 0x123]  # the two CAN 2.0 frames
    finally:
        drainer.close()
        ours.shutdown()
        tx.shutdown()
