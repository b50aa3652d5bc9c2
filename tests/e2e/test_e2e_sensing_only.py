"""End to end, separate processes: sensing needs no controller; the watchdog only stops the drive.

The service runs with its default keep-alive mode (``controller``), so with nobody commanding the
board its watchdog expires about 0.5 s after the service configures it. PROTOCOL.md 4.3/4.6: the
DC drive goes to zero, the excitation and the stream carry on, the estimates stay VALID and carry
DRIVE_WATCHDOG. Then a controller commands a current for a while and goes quiet: the simulator's
ground truth shows the drive falling to zero within the documented bound
(``KeepaliveConfig.drive_off_bound_s``) while VALID estimates continue.
"""

import collections
import threading
import time

import numpy as np
import pytest
import zenoh

from solenoid_protocol import payloads as pl
from solenoid_service.config import KeepaliveConfig

from .test_e2e_estimation import BOARD, FS

pytestmark = pytest.mark.slow

# phase 1: seconds of stream measured with no command ever sent (10 s are 10,000 estimates, and
# the watchdog expires 0.5 s in: what the fractions below need; this was 30 s)
SENSE_S = 10.0
CURRENT_A = 0.15
COMMAND_S = 1.0  # phase 2: how long the controller keeps commanding
COMMAND_PERIOD_S = 0.1  # well inside controller_timeout_s, as a controller would
SPC = 20  # stream samples per carrier cycle (20 kS/s, 1 kHz): whole cycles cancel the AC
BUSY_SLACK_S = 0.8  # the service and simulator share 2 busy cores with other work
# A starved subscriber (this test, in Python, on a busy 2-core box) misses publications: the counts
# only have to show that the stream ran, the fractions are what is asserted.
MIN_RECEIVED = 0.25  # of the 1 kHz estimate rate


class Health:
    """The board's health JSON as the subscriber sees it (1 Hz), and how late the truth arrives."""

    def __init__(self, session: zenoh.Session):
        self.items: list[tuple[int, dict]] = []
        self.truth_lag_s: list[float] = []
        self.cond = threading.Condition()
        self.subs = [
            session.declare_subscriber(f"solenoid/{BOARD}/health", self._on),
            session.declare_subscriber(f"solenoid-truth/{BOARD}/truth", self._on_truth),
        ]

    def _on(self, s):
        h = pl.decode_json(s.payload.to_bytes())
        with self.cond:
            self.items.append((time.time_ns(), h))
            self.cond.notify_all()

    def _on_truth(self, s):
        # Arrival minus the stamp of the block's last sample: the simulator's lag behind the wall
        # clock plus the transport (the stamps are its board clock, which a starved simulator trails).
        rx = time.time_ns()
        b = pl.decode_truth(s.payload.to_bytes())
        with self.cond:
            self.truth_lag_s.append((rx - int(b.t_ns[-1])) / 1e9)

    def close(self):
        for s in self.subs:
            s.undeclare()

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


def cycle_means(tr: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stamp ns, first sample index, mean current A) of every whole carrier cycle in the truth."""
    k = tr["sample_index"].astype(np.int64)
    c0 = k.min() // SPC
    cyc = k // SPC - c0
    n = np.bincount(cyc)
    whole = np.flatnonzero(n == SPC)
    cur = np.bincount(cyc, weights=tr["current_a"])[whole] / SPC
    t = np.bincount(cyc, weights=tr["t_ns"].astype(np.float64))[whole] / SPC
    return t, (whole + c0) * SPC, cur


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
        why = collections.Counter(pl.StateFlags(s.flags).name for s in sensed if not s.valid)
        print(
            f"phase 1: {n} estimates in {SENSE_S:.0f} s, {valid / n:.2%} VALID, {wd / n:.2%} DRIVE_WATCHDOG; "
            f"invalid: {dict(why)}"
        )
        assert n > MIN_RECEIVED * SENSE_S * 1000, f"only {n} estimates in {SENSE_S} s (1 kHz expected)"
        assert valid >= 0.99 * n, f"{n - valid} of {n} estimates not VALID with no controller: {dict(why)}"
        # The watchdog did expire (0.5 s after configuration): this is the state the issue is about.
        assert wd >= 0.9 * n, f"DRIVE_WATCHDOG on only {wd} of {n} estimates"
        h = health.wait(lambda h: h.get("state") == "watchdog_timeout", t_start, 10)
        assert h is not None, rig.logs()
        assert h["watchdog"]["expired"] and h["watchdog"]["events"] >= 1 and h["drive_forced_off"], h
        assert h["watchdog"]["keepalive"] is False, h
        events_before = h["watchdog"]["events"]

        # ---------------- phase 2: a controller commands a current, then goes quiet
        def command() -> tuple[int, int]:
            sent = time.time_ns()
            ok, reply = rig.command(col.session, BOARD, "current", {"current_a": CURRENT_A})
            assert ok, reply
            return sent, time.time_ns()

        def driven(c) -> bool:  # the truth's last 10 carrier cycles at the setpoint
            if not c.truth:
                return False
            i = c.truth[-1].data["current_a"]
            return i.size >= 10 * SPC and abs(float(np.mean(i[-10 * SPC :])) - CURRENT_A) < 0.01

        t_cmd0 = time.time_ns()
        t_last_sent, t_last_reply = command()
        # Keep commanding at a controller's pace until the drive is at the setpoint (a busy box may
        # delay the first command), then for COMMAND_S more, then stop.
        while not col.wait(driven, COMMAND_PERIOD_S):
            assert time.time_ns() - t_cmd0 < 30e9, "the commanded current never reached the coil\n" + rig.logs()
            t_last_sent, t_last_reply = command()
        t_on = time.time_ns()
        while time.time_ns() - t_on < COMMAND_S * 1e9:
            time.sleep(COMMAND_PERIOD_S)  # the controller's own pace, not synchronisation
            t_last_sent, t_last_reply = command()
        with health.cond:
            lag = np.array(health.truth_lag_s[-300:])  # the last 3 s
        bound_s = KeepaliveConfig().drive_off_bound_s()
        # Wait for the truth and the estimates to cover well past the drive going off.
        horizon = t_last_reply + int((bound_s + BUSY_SLACK_S + 2.5) * 1e9)
        assert col.wait(lambda c: c.truth and c.truth[-1].t0_ns > horizon, 30), rig.logs()
        k_horizon = col.truth[-1].sample_index0
        assert col.wait(lambda c: c.states and c.states[-1][2].sample_index > k_horizon, 30), rig.logs()
        t_cyc, k_cyc, i_cyc = cycle_means(col.truth_arrays())

        # the command took hold: DC current at the setpoint just before the controller stopped
        on = (t_cyc > t_last_sent - 0.3e9) & (t_cyc < t_last_sent)
        assert on.sum() > 100 and np.all(np.abs(i_cyc[on] - CURRENT_A) < 0.02), (
            f"drive not at {CURRENT_A} A before the stop: {i_cyc[on][:5]} ... (n={on.sum()})"
        )
        # the drive falls to zero after the stop, within the documented bound, and stays there: the
        # moment it went off for good is the first off cycle after the last on cycle. (A service
        # starved for over 0.5 s lets the watchdog cut the drive while the controller is still
        # active, and the controller's next command brings it back: that is the watchdog working.)
        is_on = np.abs(i_cyc) >= 0.005
        since = np.flatnonzero(t_cyc > t_last_sent)
        assert since.size and not is_on[since[-1]], "the DC drive never fell to zero after the controller stopped"
        last_on = since[is_on[since]]
        first_off = last_on[-1] + 1 if last_on.size else since[0]
        t_zero = t_cyc[first_off]
        assert (t_cyc[-1] - t_zero) / 1e9 > 2.0, "the truth does not reach 2 s past the drive going off"
        cuts = int(np.sum(is_on[:-1] & ~is_on[1:] & (t_cyc[1:] > t_on - 0.5e9) & (t_cyc[1:] < t_zero)))
        delay_s = (t_zero - t_last_reply) / 1e9
        print(
            f"phase 2: drive at zero {(t_zero - t_last_sent) / 1e9:.3f} s after the last command "
            f"(documented bound {bound_s:.2f} s); truth arrives {np.median(lag) * 1e3:.0f} ms "
            f"(max {lag.max() * 1e3:.0f} ms) after its stamps; {cuts} earlier cut(s) while commanding"
        )
        # never before the board's own watchdog could have expired (the command restarts it) ...
        assert (t_zero - t_last_sent) / 1e9 > 0.3, f"drive off only {(t_zero - t_last_sent) / 1e9:.3f} s after"
        # ... and within the bound (the slack is for the busy box, not for the design)
        assert delay_s < bound_s + BUSY_SLACK_S, f"drive off {delay_s:.3f} s after the last command"
        # ... and it stays off (checked above: no on cycle after t_zero, over more than 2 s of truth)
        assert np.sum((t_cyc > t_zero) & (t_cyc < t_zero + 2e9)) > 1000, "truth missing after the drive went off"

        # VALID estimates carry on, flagged DRIVE_WATCHDOG once the board reports watchdog_timeout.
        # Estimates are matched to the truth by board sample index: the service's host-time mapping
        # (from arrival times) and the simulator's stamps (its board clock) part when it lags.
        k_zero = int(k_cyc[first_off])
        with col.cond:
            est = [s for _, _, s in col.states]
        tail = [s for s in est if k_zero <= s.sample_index < k_zero + 2 * FS]
        assert len(tail) > MIN_RECEIVED * 2000, f"only {len(tail)} estimates in the 2 s after the drive went off"
        v = sum(1 for s in tail if s.valid) / len(tail)
        flagged = [s for s in tail if s.sample_index >= k_zero + 0.2 * FS]  # STATUS follows a state change at once
        w = sum(1 for s in flagged if s.flags & pl.StateFlags.DRIVE_WATCHDOG) / len(flagged)
        print(f"phase 2: {v:.2%} VALID in the 2 s after the drive went off, {w:.2%} DRIVE_WATCHDOG")
        assert v >= 0.95, f"{v:.2%} VALID after the drive went off"
        assert w >= 0.95, f"DRIVE_WATCHDOG on {w:.2%} of the estimates after the watchdog expired"
        # while the controller was commanding, the watchdog was cleared and kept fed
        k_last = np.interp(t_last_sent, t_cyc, k_cyc)
        driven = [s for s in est if k_last - 0.5 * FS <= s.sample_index < k_last]
        assert driven and not any(s.flags & pl.StateFlags.DRIVE_WATCHDOG for s in driven)
        h = health.wait(
            lambda h: h["watchdog"]["events"] > events_before and h["state"] == "watchdog_timeout", t_last_reply, 10
        )
        assert h is not None and h["drive_forced_off"], rig.logs()
        assert svc.p.poll() is None
    finally:
        health.close()
