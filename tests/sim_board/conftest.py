"""Fixtures for the board/runner tests: a test-side host on a python-can bus.

The host encodes commands with the codec and collects what the boards send, by message type;
waiting is always on a condition with a timeout (never a sleep standing in for synchronisation).
"""

from __future__ import annotations

import itertools
import os
import sys
import threading
import uuid
from collections import defaultdict
from collections.abc import Callable

import can
import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))

from solenoid_protocol import codec
from solenoid_protocol.codec import MessageType


class Host(can.Listener):
    """A host on the bus: sends commands, records every received frame (decoded) per type."""

    def __init__(self, bus: can.BusABC):
        self.bus = bus
        self.cond = threading.Condition()
        self.frames: dict[MessageType, list[tuple[float, int, object]]] = defaultdict(list)
        self.raw: list[can.Message] = []
        self.decode_errors: list[tuple[int, bytes, Exception]] = []
        self.notifier = can.Notifier(bus, [self], timeout=0.05)

    # can.Listener
    def on_message_received(self, msg: can.Message) -> None:
        try:
            mtype, _ = codec.split_arbitration_id(msg.arbitration_id)
            node, decoded = codec.decode(msg.arbitration_id, bytes(msg.data))
        except Exception as err:  # recorded, the test decides
            with self.cond:
                self.decode_errors.append((msg.arbitration_id, bytes(msg.data), err))
            return
        with self.cond:
            self.raw.append(msg)
            self.frames[mtype].append((msg.timestamp, node, decoded))
            self.cond.notify_all()

    def send(self, msg, node_id: int) -> None:
        arb, data = codec.encode(msg, node_id)
        self.send_raw(arb, data)

    def send_raw(self, arb: int, data: bytes, **kw) -> None:
        opts = dict(is_extended_id=False, is_fd=True, bitrate_switch=True)
        opts.update(kw)
        self.bus.send(can.Message(arbitration_id=arb, data=data, **opts))

    def of(self, mtype: MessageType, node: int | None = None) -> list:
        with self.cond:
            return [m for _, n, m in self.frames[mtype] if node is None or n == node]

    def timed(self, mtype: MessageType, node: int | None = None) -> list[tuple[float, object]]:
        with self.cond:
            return [(t, m) for t, n, m in self.frames[mtype] if node is None or n == node]

    def wait_for(self, predicate: Callable[[Host], bool], timeout_s: float = 5.0) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: predicate(self), timeout_s)

    def wait_count(self, mtype: MessageType, n: int, node: int | None = None, timeout_s: float = 5.0) -> list:
        ok = self.wait_for(lambda h: len(h.of(mtype, node)) >= n, timeout_s)
        got = self.of(mtype, node)
        assert ok, f"waited {timeout_s} s for {n} {mtype.name} frames, got {len(got)}"
        return got

    def clear(self) -> None:
        with self.cond:
            self.frames.clear()
            self.raw.clear()

    def close(self) -> None:
        self.notifier.stop()


@pytest.fixture
def channel() -> str:
    return f"sim-test-{uuid.uuid4().hex[:8]}"


@pytest.fixture
def buses(channel):
    """(sim_bus, host_bus) on one in-process virtual channel."""
    sim = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    host = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    yield sim, host
    sim.shutdown()
    host.shutdown()


@pytest.fixture
def host(buses):
    h = Host(buses[1])
    yield h
    h.close()


_group = itertools.count(1)


@pytest.fixture
def mcast_channel() -> str:
    """A fresh udp_multicast group per test (the suite runs in its own network namespace)."""
    return f"239.74.163.{10 + next(_group) % 200}"


def samples_arrays(frames: list) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(seq, first index, v codes, i codes) of decoded SAMPLES frames, in arrival order."""
    seq = np.array([f.seq for f in frames])
    idx = np.array([f.sample_index for f in frames])
    v = np.concatenate([f.v_codes for f in frames]) if frames else np.zeros(0)
    i = np.concatenate([f.i_codes for f in frames]) if frames else np.zeros(0)
    return seq, idx, v, i
