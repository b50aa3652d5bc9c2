"""End to end, separate processes: sensing needs no controller; the watchdog only stops the drive.

The service runs with its default keep-alive mode (``controller``), so with nobody commanding the
board its watchdog expires about 0.5 s after the service configures it. PROTOCOL.md 4.3/4.6: the
DC drive goes to zero, the excitation and the stream carry on, the estimates stay VALID and carry
DRIVE_WATCHDOG. Then a controller commands a current for a while and goes quiet: the simulator's
ground truth shows the drive falling to zero within the documented bound
(``KeepaliveConfig.drive_off_bound_s``) while VALID estimates continue.
"""
import threading
import time

import numpy as np
import pytest
import zenoh

from solenoid_protocol import payloads as pl
from solenoid_service.config import KeepaliveConfig

from .test_e2e_estimation import BOARD

pytestmark = pytest.mark.slow

SENSE_S = 30.0          # phase 1: seconds of stream measured with no command ever sent
CURRENT_A = 0.15
COMMAND_S = 1.0         # phase 2: how long the controller keeps commanding
COMMAND_PERIOD_S = 0.1  # well inside controller_timeout_s, as a controller would
SPC = 20                # stream samples per carrier cycle (20 kS/s, 1 kHz): whole cycles cancel the AC
BUSY_SLACK_S = 0.8      # the service and simulator share 2 busy cores with other work


class Health:
    """The board's health JSON as the subscriber sees it (1 Hz)."""

    def __init__(self, session: zenoh.Session):
        self.items: list[tuple[int, dict]] = []
        self.cond = threading.Condition()
        self.sub = session.declare_subscriber(f"solenoid/{BOARD}/health", self._on)

    def _on(self, s):
        h = pl.decode_json(s.payload.to_bytes())
        with self.cond:
            self.items.append((time.time_ns(), h))
            self.cond.notify_all()

    def wait(self, pred, since_ns: int, timeout: float) -> dict | None:
        """The first health published after ``since_ns`` that satisfies ``pred``."""
        found: list[dict] = []

        def check():
            for rx, h in self.items:
                if rx >= since_ns and pred(h):
                    found.append(h)
                    return True
            return False

        with self.cond:
            self.cond.wait_for(check, timeout)
        return found[0] if found else None


def cycle_means(tr: dict) -> tuple[np.ndarray, np.ndarray]:
    """(host time ns, mean current A) of every whole carrier cycle in the truth."""
    cyc = tr["sample_index"] // SPC
    cyc = cyc - cyc.min()
    n = np.bincount(cyc)
    whole = np.flatnonzero(n == SPC)
    cur = np.bincount(cyc, weights=tr["current_a"])[whole] / SPC
    t = np.bincount(cyc, weights=tr["t_ns"].astype(np.float64))[whole] / SPC
    return t, cur


def test_sensing_without_controller_then_drive_watchdog(rig):
    rig.start_sim("--nodes", "1", "--scenario", "free")
    svc = rig.start_service(rig.service_config())  # default [keepalive]: mode "controller"
    col = rig.collector()
    health = Health(col.session)
    try:
        # ---------------- phase 1: no command is ever sent
        assert col.wait(lambda c: len(c.states) > 0, 90), rig.logs()  # readiness: the first estimate
        t_start = col.states[0][0]
        t_end = t_start + int(SENSE_S * 1e9)
        assert col.wait(lambda c: c.states[-1][0] >= t_end, SENSE_S + 60), rig.logs()
        with col.cond:
            sensed = [s for rx, _, s in col.states if t_start <= rx < t_end]
        n = len(sensed)
        valid = sum(1 for s in sensed if s.valid)
        wd = sum(1 for s in sensed if s.flags & pl.StateFlags.DRIVE_WATCHDOG)
        print(f"phase 1: {n} estimates in {SENSE_S:.0f} s, {valid / n:.2%} VALID, {wd / n:.2%} DRIVE_WATCHDOG")
        assert n > 0.5 * SENSE_S * 1000, f"only {n} estimates in {SENSE_S} s (1 kHz expected)"
        assert valid >= 0.99 * n, f"{n - valid} of {n} estimates not VALID with no controller"
        # The watchdog did expire (0.5 s after configuration): this is the state the issue is about.
        assert wd >= 0.9 * n, f"DRIVE_WATCHDOG on only {wd} of {n} estimates"
        h = health.wait(lambda h: h.get("state") == "watchdog_timeout", t_start, 10)
        assert h is not None, rig.logs()
        assert h["watchdog"]["expired"] and h["watchdog"]["events"] >= 1 and h["drive_forced_off"], h
        assert h["watchdog"]["keepalive"] is False, h
        events_before = h["watchdog"]["events"]

        # ---------------- phase 2: a controller commands a current, then goes quiet
        t_cmd0 = time.time_ns()
        t_last_sent = t_last_reply = t_cmd0
        while time.time_ns() - t_cmd0 < COMMAND_S * 1e9:
            t_last_sent = time.time_ns()
            ok, reply = rig.command(col.session, BOARD, "current", {"current_a": CURRENT_A})
            t_last_reply = time.time_ns()
            assert ok, reply
            time.sleep(COMMAND_PERIOD_S)  # the controller's own pace, not synchronisation
        bound_s = KeepaliveConfig().drive_off_bound_s()
        # Wait for the truth and the estimates to cover well past the drive going off.
        horizon = t_last_reply + int((bound_s + BUSY_SLACK_S + 2.5) * 1e9)
        assert col.wait(lambda c: c.truth and c.truth[-1].t0_ns > horizon
                        and c.states and c.states[-1][2].t_ns > horizon, 30), rig.logs()
        t_cyc, i_cyc = cycle_means(col.truth_arrays())

        # the command took hold: DC current at the setpoint just before the controller stopped
        on = (t_cyc > t_last_sent - 0.3e9) & (t_cyc < t_last_sent)
        assert on.sum() > 100 and np.all(np.abs(i_cyc[on] - CURRENT_A) < 0.02), \
            f"drive not at {CURRENT_A} A before the stop: {i_cyc[on][:5]} ... (n={on.sum()})"
        # the drive falls to zero after the stop, within the documented bound
        after = np.flatnonzero((t_cyc > t_last_sent) & (np.abs(i_cyc) < 0.005))
        assert after.size, "the DC drive never fell to zero after the controller stopped"
        t_zero = t_cyc[after[0]]
        delay_s = (t_zero - t_last_reply) / 1e9
        print(f"phase 2: drive at zero {(t_zero - t_last_sent) / 1e9:.3f} s after the last command "
              f"(documented bound {bound_s:.2f} s)")
        # never before the board's own watchdog could have expired (the command restarts it) ...
        assert (t_zero - t_last_sent) / 1e9 > 0.3, f"drive off only {(t_zero - t_last_sent) / 1e9:.3f} s after"
        # ... and within the bound (the slack is for the busy box, not for the design)
        assert delay_s < bound_s + BUSY_SLACK_S, f"drive off {delay_s:.3f} s after the last command"
        # ... and it stays off
        later = (t_cyc > t_zero + 0.05e9) & (t_cyc < t_zero + 2e9)
        assert later.sum() > 1000 and np.all(np.abs(i_cyc[later]) < 0.005)

        # VALID estimates carry on, flagged DRIVE_WATCHDOG once the board reports watchdog_timeout
        with col.cond:
            est = [s for _, _, s in col.states]
        tail = [s for s in est if t_zero <= s.t_ns < t_zero + 2e9]
        assert len(tail) > 1000, f"only {len(tail)} estimates in the 2 s after the drive went off"
        v = sum(1 for s in tail if s.valid) / len(tail)
        flagged = [s for s in tail if s.t_ns >= t_zero + 0.2e9]  # STATUS follows a state change at once
        w = sum(1 for s in flagged if s.flags & pl.StateFlags.DRIVE_WATCHDOG) / len(flagged)
        print(f"phase 2: {v:.2%} VALID in the 2 s after the drive went off, {w:.2%} DRIVE_WATCHDOG")
        assert v >= 0.95, f"{v:.2%} VALID after the drive went off"
        assert w >= 0.95, f"DRIVE_WATCHDOG on {w:.2%} of the estimates after the watchdog expired"
        # while the controller was commanding, the watchdog was cleared and kept fed
        driven = [s for s in est if t_last_sent - 0.5e9 <= s.t_ns < t_last_sent]
        assert driven and not any(s.flags & pl.StateFlags.DRIVE_WATCHDOG for s in driven)
        h = health.wait(lambda h: h["watchdog"]["events"] > events_before and h["state"] == "watchdog_timeout",
                        t_last_reply, 10)
        assert h is not None and h["drive_forced_off"], rig.logs()
        assert svc.p.poll() is None
    finally:
        health.sub.undeclare()
