"""End to end: a board that goes silent or restarts, invalid commands, SIGTERM with the board at zero drive."""

import re
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from solenoid_protocol import payloads as pl

from .test_e2e_estimation import BOARD, FS, start

pytestmark = pytest.mark.slow  # slow throughout (a ~3 s+ module fixture or every test): not in test-fast

PUT, DELETE = zenoh.SampleKind.PUT, zenoh.SampleKind.DELETE
ALIVE = f"solenoid/{BOARD}/alive"
UNIT = Path(__file__).resolve().parents[2] / "deploy" / "systemd" / "solenoid-service.service"
STOP_TIMEOUT_S = float(re.search(r"^TimeoutStopSec=(\d+)s$", UNIT.read_text(), re.M).group(1))


def test_silent_board_and_restart_are_survived(rig):
    # The restart draws the boot_id it had, the case a random boot_id hits once in 256 (and CI did):
    # only the STATUS counter and the sample index going back tell the service it rebooted.
    sim, svc, col = start(rig, "--scenario", "free", "--boot-id", "7")
    assert col.wait(lambda c: len(c.states) > 50, 20)
    sim.stop()  # the board goes silent
    assert col.wait(lambda c: (ALIVE, DELETE) in c.alive, 10), rig.logs()
    assert svc.p.poll() is None, "service must survive a silent board"
    n_before = len(col.states)
    rig.start_sim("--nodes", "1", "--scenario", "free", "--boot-id", "7", name="sim2")  # the board restarts
    assert col.wait(lambda c: c.alive.count((ALIVE, PUT)) >= 2, 60), rig.logs()
    assert col.wait(lambda c: sum(1 for _, _, s in c.states[n_before:] if s.valid) > 50, 30), rig.logs()
    assert svc.p.poll() is None


def test_invalid_commands_are_rejected_then_sigterm_leaves_board_at_zero_drive(rig):
    # One simulator and service for both checks (a cold start of each is seconds on 2 cores): the
    # rejected commands first, then the SIGTERM that ends the service.
    sim, svc, col = start(rig, "--scenario", "free")
    # Online is not yet streaming: a board still BOOTING refuses every command before its payload
    # is looked at (seen at load 12). The first estimate means it has left BOOTING.
    assert col.wait(lambda c: len(c.states) > 0, 60), rig.logs()
    invalid_commands_are_rejected(rig, svc, col)
    sigterm_leaves_board_at_zero_drive(rig, svc, col)


def invalid_commands_are_rejected(rig, svc, col):
    for payload, why in [
        ({"current_a": 5.0}, "outside"),
        ({"current_a": "lots"}, "number"),
        ({"voltage_v": 1.0}, "unknown field"),
        ({}, "missing"),
    ]:
        ok, reply = rig.command(col.session, BOARD, "current", payload)
        assert not ok and why in reply["error"], reply
    # A board the service does not have gets no reply at all (its owner, if any, answers), and
    # the query ends at once rather than at its timeout (PROTOCOL.md 6, "Several services").
    t0 = time.monotonic()
    assert list(col.session.get(pl.cmd_key("sn999", "current"), payload=b'{"current_a": 0.1}', timeout=5.0)) == []
    assert time.monotonic() - t0 < 2.5
    ok, reply = rig.command(col.session, BOARD, "stream", {"action": "explode"})
    assert not ok
    assert svc.p.poll() is None


def sigterm_leaves_board_at_zero_drive(rig, svc, col):
    ok, reply = rig.command(col.session, BOARD, "current", {"current_a": 0.1})
    assert ok, reply

    def mean_current(c, since_index):
        blocks = [b for b in c.truth if b.sample_index0 >= since_index]
        if len(blocks) < 5:
            return None
        return float(np.mean(np.concatenate([b.data["current_a"] for b in blocks[-5:]])))

    assert col.wait(lambda c: (m := mean_current(c, 0)) is not None and abs(m - 0.1) < 0.01, 20), rig.logs()
    t0 = time.monotonic()
    svc.signal(signal.SIGTERM)
    rc = svc.wait(60)  # waited for generously; the bound that matters is the next assertion's
    elapsed = time.monotonic() - t0
    assert rc == 0, rig.logs()
    # The deployed contract: systemd kills a service that takes longer (the board would keep its
    # drive until its own watchdog). A wall-clock bound tighter than that fails on a loaded box.
    assert elapsed < STOP_TIMEOUT_S, f"service took {elapsed:.2f} s to stop (TimeoutStopSec={STOP_TIMEOUT_S})"
    last_index = col.truth[-1].sample_index0
    # 100 ms of board time after the stop: the DC current is gone (the AC excitation averages out)
    assert col.wait(lambda c: c.truth[-1].sample_index0 > last_index + 0.2 * FS, 10)
    m = mean_current(col, last_index + int(0.1 * FS))
    assert m is not None and abs(m) < 0.003, f"DC current after SIGTERM: {m}"
