"""--inject-delay-ms: every command leaves the runtime the stated delay after the law made it, in order.

The runtime is driven with a fake client (the boards record when each command reaches them);
the timer loop runs for real, so the poll's ``off`` re-sends while ``starting`` go through the
delayed path too.
"""

from __future__ import annotations

import threading
import time

import pytest

from solenoid_client.bilateral.core import SafetyConfig
from solenoid_client.bilateral.runtime import BilateralRuntime


class FakeBoard:
    def __init__(self, name, log):
        self.name, self.log = name, log

    def off(self, reply=True):
        self.log.append((time.monotonic(), self.name, "off"))

    def command(self, verb, fields, reply=True):
        self.log.append((time.monotonic(), self.name, verb))


class FakePublisher:
    def put(self, body):
        pass

    def undeclare(self):
        pass


class FakeSession:
    def declare_publisher(self, key, encoding=None):
        return FakePublisher()


class FakeClient:
    prefix = "solenoid"
    session = FakeSession()

    def __init__(self):
        self.log = []
        self.boards = {}

    def board(self, name):
        return self.boards.setdefault(name, FakeBoard(name, self.log))


def test_bad_delay_refused():
    with pytest.raises(ValueError, match="inject_delay_s"):
        BilateralRuntime(FakeClient(), "sn1", "sn2", inject_delay_s=-0.001)


@pytest.mark.parametrize("delay_s", [0.0, 0.02])
def test_off_on_exit_and_delayed_sends(delay_s, monkeypatch):
    from solenoid_client.bilateral import runtime as rt_mod
    from solenoid_client.bilateral.core import Command, StepResult

    client = FakeClient()
    rt = BilateralRuntime(client, "sn1", "sn2", safety=SafetyConfig(), inject_delay_s=delay_s)
    rt.core = object.__new__(rt_mod.BilateralCore)  # a core that only polls: sends a force pair once
    sent_at = []

    def poll(now_s):
        if not sent_at:
            sent_at.append(time.monotonic())
            return StepResult("active", {"master": Command("force", 0.01), "slave": Command("force", 0.02)})
        return StepResult("active")

    monkeypatch.setattr(rt.core, "poll", poll, raising=False)
    monkeypatch.setattr(rt.core, "snapshot", lambda: {}, raising=False)
    t = threading.Thread(target=rt.run, kwargs={"duration_s": 0.3})
    t.start()
    t.join(10)
    assert not t.is_alive()
    forces = [(at, name) for at, name, verb in client.log if verb == "force"]
    assert [n for _, n in forces] == ["sn1", "sn2"], client.log  # in the law's order
    lag = forces[0][0] - sent_at[0]
    # not before the delay; a loaded machine may add scheduling time, never remove any
    assert lag >= delay_s - 1e-4 and lag < delay_s + 0.25, lag
    # both drives off on the way out, after the forces
    assert [n for _, n, v in client.log[-2:] if v == "off"] == ["sn1", "sn2"], client.log
