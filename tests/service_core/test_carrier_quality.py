"""VALID must mean valid: an excitation sweep 3 V -> 0 -> 3 V against the simulator's truth.

The simulated DS-05A (``solenoid_sim`` in this process, stepped as fast as it computes: no
wall clock, so a loaded machine only makes it slower) streams SAMPLES; the service's
:class:`~solenoid_service.runtime.pipeline.BoardPipeline` learns the board from its INFO pages and
its calibration from the example calibration file (a solenoid-calibrate run, not the
simulator's model). The amplitude is changed as the service would change it: the
``excitation`` command built by :func:`~solenoid_service.runtime.commands.build_commands` (with the
lower bound of ``[limits]`` lowered to 0 for the sweep), encoded and handed to the board's
firmware as CMD_SET_EXCITATION.

Every VALID estimate is compared with the truth averaged over its own window
(:func:`solenoid_sim.truth.window_mean`). The bound: 3 sigma of the allowed per-window noise
(``max_position_std_m`` = 16.7 um, so 50 um) plus the example calibration's own static error at
2.5 mm (a few tens of um: it is a quadratic fitted along the DC path), 120 um in all. Before the
carrier check (LOW_CARRIER) a 0.05 V carrier gave VALID estimates 0.35 mm off (median),
1.5 mm at worst.
"""

from pathlib import Path

import numpy as np
import pytest

from solenoid_protocol import DriveMode, InfoAssembler, encode
from solenoid_protocol.payloads import StateFlags
from solenoid_service.config import EstimationConfig, LimitsConfig
from solenoid_service.errors import CommandRejected
from solenoid_service.estimate.calfile import load_calibration
from solenoid_service.estimate.stream import ClockMapper
from solenoid_service.runtime.commands import CommandContext, build_commands
from solenoid_service.runtime.pipeline import BoardPipeline
from solenoid_sim.runner import BoardConfig, build_board
from solenoid_sim.truth import window_mean

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "calibration" / "ds05a-sim-sn100001.toml"
FS_HZ, W = 20000, 40
BOUND_M = 120e-6
SWEEP_V = (0.0, 0.05, 0.1, 0.3, 1.0, 3.0)
DWELL_S = 0.4
SETTLE_S = 0.01


def board_and_pipeline(seed: int, scenario: str, initial_drive, **board_kw):
    """A simulated board (streaming, no watchdog, 3 V carrier) and the service's pipeline for it,
    built from the board's own INFO and the example calibration, on a clock that starts at once."""
    board = build_board(
        BoardConfig(
            node_id=1,
            seed=seed,
            autostream=True,
            watchdog_timeout_ms=0,
            scenario=scenario,
            initial_drive=initial_drive,
            exc_amplitude_v=3.0,
            **board_kw,
        )
    )
    asm, info = InfoAssembler(), None
    for page in board.info_pages():
        info = asm.add(page) or info
    pipe = BoardPipeline(info, load_calibration(EXAMPLE), fs_hz=FS_HZ, f_carrier_hz=1000)
    clock = ClockMapper(fs_hz=FS_HZ)
    clock.observe(19, 10**18)
    return board, pipe, clock


def sweep(amplitudes=SWEEP_V, dwell_s=DWELL_S, seed=5):
    board, pipe, clock = board_and_pipeline(
        seed,
        "shaker",
        (DriveMode.CURRENT, 0.1),
        scenario_overrides={"center_m": 2.5e-3, "amplitude_m": 0.0},
    )
    limits = LimitsConfig(min_excitation_v=0.0)
    ctx = CommandContext(stream_rate_sps=FS_HZ, excitation_frequency_hz=1000)
    states, t_idx, t_x, segments = [], [], [], []

    def advance(duration_s):
        for _ in range(round(duration_s / 0.01)):
            board.advance_s(0.01)
            board.pop_low_rate_tx()  # STATUS/INFO: not needed here (pop_tx would take the SAMPLES too)
            for chunk in board.pop_truth():
                t_idx.append(chunk.k0 + np.arange(len(chunk)))
                t_x.append(chunk.data["position_m"])
            s = board.pop_samples()
            for j in range(0 if s is None else len(s)):
                states.extend(
                    pipe.feed(
                        int(s.sample_index[j]), s.v_codes[j], s.i_codes[j], after_gap=False, status=None, clock=clock
                    )
                )

    advance(0.6)  # 3 V: the observer warms up
    for amp in amplitudes:
        (msg,) = build_commands("excitation", {"amplitude_v": amp}, limits, ctx)
        assert board.handle_frame(*encode(msg, 1)) is None
        first = len(states)
        advance(dwell_s)
        segments.append((amp, first, len(states)))
    t_idx, t_x = np.concatenate(t_idx), np.concatenate(t_x)
    sidx = np.array([s.sample_index for s in states])
    x = np.array([s.position_m for s in states], dtype=np.float64)
    # PREDICTED: the record describes its window's newest sample, the window is the W before it
    err = np.abs(x - window_mean(t_idx, t_x, sidx - (W - 1), W))
    flags = np.array([int(s.flags) for s in states], dtype=np.int64)
    out = {}
    for amp, lo, hi in segments:
        valid = (flags[lo:hi] & int(StateFlags.VALID)) != 0
        e = err[lo:hi][valid]
        # steady: windows that start SETTLE_S after the step (a window holding the step is rightly
        # LOW_CARRIER: its fit residual is the step, not noise)
        steady = valid[round(SETTLE_S * 1000) :]
        out[amp] = {
            "n": hi - lo,
            "valid_fraction": float(valid.mean()),
            "steady_valid_fraction": float(steady.mean()),
            "worst_valid_error_m": float(e.max()) if e.size else 0.0,
            "median_valid_error_m": float(np.median(e)) if e.size else float("nan"),
            "low_carrier_fraction": float(np.mean((flags[lo:hi] & int(StateFlags.LOW_CARRIER)) != 0)),
        }
    return out


@pytest.mark.slow
def test_no_valid_estimate_beyond_the_bound_in_an_excitation_sweep():
    res = sweep()
    for amp, r in res.items():
        assert r["n"] > 0.9 * DWELL_S * 1000, (amp, r)  # the stream did flow
        assert r["worst_valid_error_m"] <= BOUND_M, (amp, r)
    # the carrier check must not cost the normal operating point its estimates
    assert res[3.0]["steady_valid_fraction"] >= 0.99, res[3.0]
    assert res[3.0]["median_valid_error_m"] < 0.5 * BOUND_M, res[3.0]
    # and a carrier of a few LSB (0.05 V: 2 LSB of current) is never VALID once the window holds it
    for amp in (0.0, 0.05, 0.1):
        assert res[amp]["steady_valid_fraction"] == 0.0, (amp, res[amp])


def test_excitation_below_the_lower_bound_is_refused_naming_it():
    limits = LimitsConfig()
    ctx = CommandContext(stream_rate_sps=FS_HZ, excitation_frequency_hz=1000)
    with pytest.raises(CommandRejected, match=r"limits\.min_excitation_v 1\.5"):
        build_commands("excitation", {"amplitude_v": 0.05}, limits, ctx)
    (msg,) = build_commands("excitation", {"amplitude_v": limits.min_excitation_v}, limits, ctx)
    assert msg.exc_amplitude_v == pytest.approx(1.5)


def test_default_bound_is_three_sigma_of_fifty_micrometres():
    assert 3 * EstimationConfig().max_position_std_m == pytest.approx(50e-6, rel=1e-4)
