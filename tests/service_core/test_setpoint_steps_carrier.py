"""How big a step of the DC drive the LOW_CARRIER gate tolerates, on the simulated board (issue 13).

The live bilateral loop tripped to safe again and again on "3 invalid states in a row (flags
PREDICTED|LOW_CARRIER)": its commands reached the board as steps of the current setpoint (the
start from off asked ~85 mA at once, and the service's 5 ms command drain made the board apply
every fifth of the 1 kHz setpoints, steps five times as large), and a window that holds a step of
the DC drive has a fit residual that is the step, not noise (PROTOCOL.md section 6): LOW_CARRIER.
The controller now moves each board's current by at most ``Gains.current_step_a`` per command
and the service forwards a 1 kHz stream without coalescing it. Here a current-mode board (the
simulator, stepped as fast as it computes) gets the same ramp of setpoints either way: one per
1 ms of at most ``current_step_a`` (what the controller now sends) keeps every window VALID; the
same ramp as one step every 5 ms (what the board saw before) does not. The service learns the
board from its INFO pages and the example calibration file, not from the simulator's model.
"""

import numpy as np

from solenoid_client.bilateral.core import Gains
from solenoid_protocol import DriveMode, encode
from solenoid_protocol.payloads import StateFlags
from solenoid_service.config import LimitsConfig
from solenoid_service.runtime.commands import CommandContext, build_commands

from .test_carrier_quality import FS_HZ, board_and_pipeline

TARGET_A = 0.06  # about the current the live loop's start asked for the master


def ramp_flags(step_a: float, period_s: float, seed: int = 3) -> np.ndarray:
    """STATE flags while a current-mode board is ramped 0 -> TARGET_A by ``step_a`` every ``period_s``."""
    board, pipe, clock = board_and_pipeline(seed, "free", (DriveMode.CURRENT, 0.0))
    limits, ctx = LimitsConfig(), CommandContext(stream_rate_sps=FS_HZ, excitation_frequency_hz=1000)
    states: list = []

    def advance(duration_s: float) -> None:
        board.advance_s(duration_s)
        board.pop_low_rate_tx()
        board.pop_truth()
        s = board.pop_samples()
        for j in range(0 if s is None else len(s)):
            states.extend(
                pipe.feed(int(s.sample_index[j]), s.v_codes[j], s.i_codes[j], after_gap=False, status=None, clock=clock)
            )

    advance(0.5)  # the observer warms up at zero current
    first, i = len(states), 0.0
    while i < TARGET_A:
        i = min(TARGET_A, i + step_a)
        (msg,) = build_commands("current", {"current_a": i}, limits, ctx)
        assert board.handle_frame(*encode(msg, 1)) is None
        advance(period_s)
    advance(0.02)  # and the windows after the last step
    return np.array([int(s.flags) for s in states[first:]], dtype=np.int64)


def longest_run(mask: np.ndarray) -> int:
    best = run = 0
    for m in mask:
        run = run + 1 if m else 0
        best = max(best, run)
    return best


def test_the_controllers_current_steps_keep_every_window_valid_and_coalesced_ones_do_not():
    step_a = Gains().current_step_a
    limited = ramp_flags(step_a, 1e-3)
    assert len(limited) > 0.9 * TARGET_A / step_a  # the stream did flow (one window per ms)
    assert (limited & int(StateFlags.LOW_CARRIER)).sum() == 0, "a step of current_step_a made a LOW_CARRIER window"
    assert (limited & int(StateFlags.VALID)).all()
    # the same ramp rate, 2 A/s, as the board saw it through a 5 ms drain: a step every 5 ms
    coalesced = ramp_flags(5 * 2 * step_a, 5e-3)
    low = (coalesced & int(StateFlags.LOW_CARRIER)) != 0
    assert low.mean() > 0.2, f"only {low.mean():.0%} of the windows LOW_CARRIER"
    # and the start the loop made before, one command from zero: more than one window lost
    assert longest_run((ramp_flags(TARGET_A, 1e-3)[:10] & int(StateFlags.LOW_CARRIER)) != 0) >= 2
