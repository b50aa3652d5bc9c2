"""The compiled chain (estimate/_chain.c) gives the Python reference chain's STATE records.

Two :class:`~solenoid_service.runtime.pipeline.BoardPipeline` s, one with ``chain="python"`` (the
numpy reference) and one with ``chain="c"``, are fed the same frames; every record must agree:
flags, seq, ``t_ns`` and ``sample_index`` exactly, each number to 1e-9 (relative, or 1e-9 of that
field's largest magnitude in the stream where the value itself is near zero, e.g. a velocity at
rest), NaN where the other is NaN. The streams: the simulated DS-05A recorded in this process (a
shaker, the board's own INFO calibration, the example surface calibration and a table ``x(L, I)``
with saturation and NaN corners), and random
streams (hypothesis) with gaps short and long, board resets, saturated samples, a carrier that
drops out, positions beyond the calibration, no DC current, board faults and a stale heartbeat,
currents beyond a table's current grid, carriers near the LOW_CARRIER threshold (the gate's noise
average, ``noise_smoothing_windows``, across gaps, resets, rails and a noise burst), for each
estimator, inductance method and position model the C chain supports; and a board's own stored
table (INFO pages 3 and 4) through make_pipeline.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from solenoid_protocol import BoardInfo, FaultCode, InfoAssembler, InfoCalibration, InfoIdentity, InfoScaling
from solenoid_protocol.calrecord import CalRecord
from solenoid_protocol.payloads import StateFlags
from solenoid_service.config import parse_config
from solenoid_service.errors import ConfigError
from solenoid_service.estimate import chain as cchain
from solenoid_service.estimate.calfile import load_calibration
from solenoid_service.estimate.models import Calibration, TableCalibration
from solenoid_service.estimate.stream import ClockMapper
from solenoid_service.runtime.pipeline import BOARD_TABLE_SOURCE, BoardPipeline, make_pipeline
from tests.hypothesis_budget import examples

pytestmark = pytest.mark.skipif(not cchain.available(), reason=f"compiled chain not built: {cchain.import_error()}")

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "calibration"
SURFACE = load_calibration(EXAMPLES / "demo-board.toml")
FS, FC, SPF = 20000, 1000, 20
V_LSB, I_LSB = 24.0 / 4096, 1.0 / 4096
A_CAL, B_CAL, C_CAL = 33.5, -1.56, 0.0178
NUMBERS = (
    "position_m",
    "velocity_m_s",
    "force_ext_n",
    "force_mag_n",
    "inductance_h",
    "resistance_ohm",
    "temperature_c",
    "current_dc_a",
    "voltage_dc_v",
)


def _l_of_x(x_m: float) -> float:
    return (-B_CAL - math.sqrt(B_CAL**2 - 4 * A_CAL * (C_CAL - x_m))) / (2 * A_CAL)


INFO = BoardInfo(
    InfoIdentity(3, 1, 1, 0, 0, 12, 20, 7, 200000, FS, 3.0, float(FC)),
    InfoScaling(V_LSB, 2048.0, I_LSB, 2048.0, 12.0, 0.5, 20e-6),
    InfoCalibration(
        1, A_CAL, B_CAL, C_CAL, 4.55, 50.0, 0.0048, 0.003, 20.0, 20.0, 0.0, 0.005, _l_of_x(0.005), _l_of_x(0.0), 1000.0
    ),
)
QUADRATIC = Calibration.from_info(INFO.calibration)
# a self-calibration's viscous damping (the DS-05A's c = 0.05 N s/m: zeta 0.051)
DAMPED = dataclasses.replace(QUADRATIC, damping_n_s_per_m=0.05)


def saturating_table(
    quad: Calibration,
    *,
    rising: bool = False,
    n_l: int = 17,
    l_span=(0.62, 1.04),
    currents_a=(0.0, 0.05, 0.1, 0.15, 0.2, 0.3),
) -> Calibration:
    """A table x(L, |I|) made from a quadratic: the coil's inductance falls with current, L = L0(x)
    (1 - 0.36 (I / 0.3 A)**2), as a saturating iron circuit's does, on an L grid wide enough that each
    row's ends lie off the stroke (NaN cells, so the box has ragged NaN corners). ``rising``: x grows
    with L (the mirrored stroke), the other direction of the rows. Made up for the arithmetic only."""
    q = quad.position
    lg = np.linspace(l_span[0] * q.l_min_h, l_span[1] * q.l_max_h, n_l)
    ig = np.array(currents_a)
    rows = []
    for i in ig:
        l0 = lg / (1.0 - 0.36 * (i / 0.3) ** 2)
        x = np.asarray(q.position_m(l0), dtype=np.float64)
        rows.append(quad.stroke_max_m + quad.stroke_min_m - x if rising else x)
    return dataclasses.replace(quad, position=TableCalibration(lg, ig, np.array(rows)))


TABLE = saturating_table(QUADRATIC)
TABLE_RISING = saturating_table(QUADRATIC, rising=True, n_l=9)
TABLE_MAX_I_A = 0.3
# A carrier amplitude (V) at which synth's noise puts the predicted sigma_x near max_position_std_m
# (16.7 um at 3 mm): windows fall on both sides of the LOW_CARRIER threshold.
A_EDGE_V = 1.9


# ------------------------------------------------------------------ driving both chains
def pair(info=INFO, calibration=QUADRATIC, **kw):
    """The reference and the compiled pipeline, built alike."""
    extra = {} if calibration is not None else {"calibration_error": "none given"}
    py = BoardPipeline(info, calibration, fs_hz=FS, f_carrier_hz=FC, chain="python", **extra, **kw)
    c = BoardPipeline(info, calibration, fs_hz=FS, f_carrier_hz=FC, chain="c", **extra, **kw)
    assert (py.chain, c.chain) == ("python", "c"), c.chain_reason
    return py, c


class Status:
    """What feed reads of a STATUS: its latched fault bits."""

    def __init__(self, fault_bits: int) -> None:
        self.fault_bits = fault_bits


def run(pipe: BoardPipeline, events) -> list:
    """Apply ``events`` (("feed", first, v, i, after_gap, fault_bits | None, stale) or ("reset",))."""
    clock = ClockMapper(fs_hz=FS)
    clock.observe(SPF - 1, 10**18)
    out = []
    for ev in events:
        if ev[0] == "reset":
            pipe.reset()
            out.append(("reset", pipe.last_valid_position_m))
            continue
        _, first, v, i, gap, fault, stale = ev
        status = None if fault is None else Status(fault)
        recs = pipe.feed(first, v, i, after_gap=gap, status=status, clock=clock, stale=stale)
        out.append((recs, pipe.last_valid_position_m, np.array(pipe.last_position_std_m, dtype=np.float64)))
    return out


def assert_same(ref: list, got: list) -> int:
    """Every record equal (module docstring); returns the number of records compared."""
    assert len(ref) == len(got)
    recs_r = [s for step in ref if step[0] != "reset" for s in step[0]]
    recs_c = [s for step in got if step[0] != "reset" for s in step[0]]
    assert len(recs_r) == len(recs_c)
    for a, b in zip(recs_r, recs_c):
        assert (a.flags, a.seq, a.t_ns, a.sample_index) == (b.flags, b.seq, b.t_ns, b.sample_index), (a, b)
    for name in NUMBERS:
        x = np.array([getattr(s, name) for s in recs_r], dtype=np.float64)
        y = np.array([getattr(s, name) for s in recs_c], dtype=np.float64)
        fin = np.isfinite(x)
        scale = float(np.max(np.abs(x[fin]))) if fin.any() else 0.0
        np.testing.assert_allclose(y, x, rtol=1e-9, atol=1e-9 * scale, equal_nan=True, err_msg=name)
    for a, b in zip(ref, got):
        if a[0] == "reset":
            assert a == b
            continue
        if a[1] is None or b[1] is None:
            assert a[1] is b[1]
        else:
            assert b[1] == pytest.approx(a[1], rel=1e-9, abs=1e-15)
        # sigma_x: the fit's residual is a difference of two sums of squares (dsp docstring): its
        # relative rounding is ~1e-16 of the window's energy over the residual's, so compare it to
        # 1e-6 (it only ever meets a threshold, far from where 1e-6 could move a flag)
        np.testing.assert_allclose(b[2], a[2], rtol=1e-6, atol=0, equal_nan=True)
    return len(recs_r)


def frames(first: int, v, i, spf: int = SPF, **kw):
    """A run of contiguous samples as per-frame feed events."""
    return [
        (
            "feed",
            first + k,
            v[k : k + spf],
            i[k : k + spf],
            kw.get("gap", False),
            kw.get("fault"),
            kw.get("stale", False),
        )
        for k in range(0, len(v) - spf + 1, spf)
    ]


# ------------------------------------------------------------------ recorded: the simulator in process
@pytest.fixture(scope="module")
def recorded():
    """1.2 s of the simulated DS-05A on a shaker (0.8 mm at 3 Hz), its INFO and its SAMPLES frames."""
    from solenoid_protocol import DriveMode
    from solenoid_sim.runner import BoardConfig, build_board

    board = build_board(
        BoardConfig(
            node_id=1,
            seed=11,
            autostream=True,
            watchdog_timeout_ms=0,
            scenario="shaker",
            scenario_overrides={"center_m": 2.5e-3, "amplitude_m": 0.8e-3, "frequency_hz": 3.0},
            initial_drive=(DriveMode.CURRENT, 0.1),
            exc_amplitude_v=3.0,
        )
    )
    asm, info = InfoAssembler(), None
    for page in board.info_pages():
        info = asm.add(page) or info
    out = []
    for _ in range(120):
        board.advance_s(0.01)
        board.pop_low_rate_tx()
        board.pop_truth()
        s = board.pop_samples()
        for j in range(0 if s is None else len(s)):
            out.append((int(s.sample_index[j]), s.v_codes[j].copy(), s.i_codes[j].copy()))
    assert len(out) > 1000
    return info, out


# Four corners of the 16 (model, method, estimator) cases run in `make test`: every model once,
# every method and every estimator twice, every method x estimator pair once. The other twelve are
# `long` (make test-long): the same chains on the same frames, a minute or more on 2 cores.
CORNERS = {("info", "impedance", "kalman"), ("surface", "eq18", "kalman"), ("table", "impedance", "direct")}
CORNERS |= {("damped", "eq18", "direct")}
GRID = [
    pytest.param(model, method, estimator, marks=() if (model, method, estimator) in CORNERS else pytest.mark.long)
    for model in ("info", "surface", "table", "damped")
    for method in ("impedance", "eq18")
    for estimator in ("kalman", "direct")
]


@pytest.mark.slow  # (the simulator's 1.2 s and eight pairs of chains: ~1 min on the CI box)
@pytest.mark.parametrize(("model", "method", "estimator"), GRID)
def test_simulated_board_records_equal(recorded, estimator, method, model):
    info, fr = recorded
    quad = Calibration.from_info(info.calibration)
    damped = dataclasses.replace(quad, damping_n_s_per_m=0.05)
    cal = {"info": quad, "surface": SURFACE, "table": saturating_table(quad), "damped": damped}[model]
    py, c = pair(info, cal, force_estimator=estimator, inductance_method=method)
    events = [("feed", k, v, i, False, None, False) for k, v, i in fr]
    # a lost stretch of 7 frames, then a board reset half-way through
    events = events[:300] + events[307:600] + [("reset",)] + events[600:]
    ref = run(py, events)
    n = assert_same(ref, run(c, events))
    assert n > 1000
    recs = [s for step in ref if step[0] != "reset" for s in step[0]]
    assert sum(s.valid for s in recs) > 500  # a stream that exercises the estimate, not only flags
    assert any(s.flags & StateFlags.AFTER_GAP for s in recs)


@pytest.mark.slow
def test_simulated_board_in_batches_equal(recorded):
    """The service feeds a run of frames in one call: the same records either way, both chains."""
    info, fr = recorded
    cal = Calibration.from_info(info.calibration)
    py, c = pair(info, cal)
    events = []
    for k in range(0, len(fr) - 5, 5):
        k0 = fr[k][0]
        events.append(
            (
                "feed",
                k0,
                np.concatenate([f[1] for f in fr[k : k + 5]]),
                np.concatenate([f[2] for f in fr[k : k + 5]]),
                False,
                None,
                False,
            )
        )
    assert_same(run(py, events), run(c, events))


# ------------------------------------------------------------------ random streams
def synth(
    rng: np.random.Generator,
    n: int,
    cal: Calibration,
    *,
    amp_v=3.0,
    i_dc=0.1,
    x_span=(0.5e-3, 4.5e-3),
    i_model_a: float | None = None,
):
    """ADC codes of an R-L coil whose gap wanders (a random walk) through ``x_span``; outside the
    calibration's range the inductance keeps changing (so positions there are OUT_OF_RANGE).
    ``i_model_a``: the current at which the calibration gives the coil's inductance (default
    ``i_dc``; a current beyond a table's grid needs one inside it)."""
    k = np.arange(n)
    steps = rng.normal(0.0, 2e-6, n)
    x = np.clip(x_span[0] + np.cumsum(steps) + rng.uniform(0, x_span[1] - x_span[0]), *x_span)
    i_m = i_dc if i_model_a is None else i_model_a
    lo, hi = cal.position.position_range_m(i_m)
    xc = np.clip(x, lo, hi)
    lh = np.asarray(cal.position.inductance_h_at(xc, i_m), dtype=np.float64) * (1.0 - 20.0 * (x - xc))
    w = 2 * np.pi * FC
    z = 20.0 + 1j * w * lh
    phase = 2 * np.pi * (k % (FS // FC)) / (FS // FC)
    i_ac = amp_v / np.abs(z)
    i = i_dc + i_ac * np.sin(phase - np.angle(z))
    v = 20.0 * i_dc + amp_v * np.sin(phase)
    vc = np.clip(np.round(v / V_LSB + 2048 + rng.normal(0, 0.6, n)), 0, 4095).astype(np.uint16)
    ic = np.clip(np.round(i / I_LSB + 2048 + rng.normal(0, 0.6, n)), 0, 4095).astype(np.uint16)
    return vc, ic


@st.composite
def stream(draw):
    """Events: frames of random length, with gaps, resets, rails, faults, a lost carrier."""
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    cal = draw(st.sampled_from([QUADRATIC, SURFACE, TABLE, TABLE_RISING, DAMPED]))
    table = isinstance(cal.position, TableCalibration)
    n_segments = draw(st.integers(1, 4))
    events, k = [], draw(st.integers(0, 3)) * 7
    for _ in range(n_segments):
        n = draw(st.integers(60, 400)) * SPF
        # a table: also currents between its rows, and one beyond its grid (no row: no position,
        # and the Kalman filter's force law has none either)
        i_dc = draw(st.sampled_from([0.1, 0.1, 0.0, 0.2] + ([0.127, 0.36] if table else [])))
        amp = draw(st.sampled_from([3.0, 3.0, 0.02, A_EDGE_V]))
        x_span = draw(st.sampled_from([(0.5e-3, 4.5e-3), (-0.5e-3, 0.5e-3), (4.5e-3, 6e-3)]))
        i_model = min(i_dc, TABLE_MAX_I_A) if table else None
        vc, ic = synth(rng, n, cal, amp_v=amp, i_dc=i_dc, x_span=x_span, i_model_a=i_model)
        for _ in range(draw(st.integers(0, 3))):  # a sample at a rail
            j = int(rng.integers(0, n))
            (vc if rng.random() < 0.5 else ic)[j] = 4095 if rng.random() < 0.5 else 0
        spf = draw(st.sampled_from([SPF, SPF, 7, 45]))
        fault = draw(st.sampled_from([None, None, 0, int(FaultCode.WATCHDOG_TIMEOUT.bit), 1]))
        stale = draw(st.booleans()) and draw(st.booleans())
        events += frames(k, vc, ic, spf=spf, fault=fault, stale=stale)
        k += len(vc)
        after = draw(st.sampled_from(["gap", "long gap", "reset", "none"]))
        if after == "gap":
            k += int(rng.integers(1, 200))
        elif after == "long gap":  # beyond the Kalman step's closed form (sqrt(k/m) dt > 1)
            k += int(rng.integers(400, 4000))
        elif after == "reset":
            events.append(("reset",))
            k = int(rng.integers(0, 50))
    # the service's after_gap hint on some frame
    if len(events) > 3 and events[2][0] == "feed":
        e = events[2]
        events[2] = (e[0], e[1], e[2], e[3], True, e[5], e[6])
    return cal, events


@pytest.mark.slow
@settings(
    max_examples=examples(40), deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large]
)
@given(
    s=stream(),
    estimator=st.sampled_from(["kalman", "direct"]),
    method=st.sampled_from(["impedance", "eq18"]),
    cutoff=st.sampled_from([30.0, 80.0]),
    noise_k=st.sampled_from([1, 8, 3]),
)
def test_random_streams_equal(s, estimator, method, cutoff, noise_k):
    cal, events = s
    opts = {"cutoff_hz": cutoff} if estimator == "direct" else {"force_rate_noise_n_per_sqrt_s": cutoff / 200}
    py, c = pair(
        calibration=cal,
        force_estimator=estimator,
        inductance_method=method,
        estimator_options=opts,
        noise_smoothing_windows=noise_k,
    )
    assert_same(run(py, events), run(c, events))


@pytest.mark.parametrize("method", ["impedance", "eq18"])
def test_a_long_gap_near_the_closed_end_restarts_both_kalman_filters(method):
    """Hypothesis's find: the mover near the closed end (the magnetic stiffness beyond the spring's),
    a 152 ms gap, then mid-stroke. The prediction over the gap grows ~1e11 to a covariance singular
    to double precision, and the two chains' gains for v and F_ext were rounding (1e-8 m apart
    within six records); both now restart the filter on the next measurement (KalmanEstimator)."""
    rng = np.random.default_rng(7)
    va, ia = synth(rng, 60 * SPF, QUADRATIC, x_span=(0.1e-3, 0.2e-3))
    vb, ib = synth(rng, 60 * SPF, QUADRATIC, x_span=(3.9e-3, 4.1e-3))
    events = frames(0, va, ia) + frames(len(va) + 3040, vb, ib)
    py, c = pair(force_estimator="kalman", inductance_method=method)
    assert_same(run(py, events), run(c, events))


@pytest.mark.parametrize("noise_k", [1, 3, 8])
@pytest.mark.parametrize("method", ["impedance", "eq18"])
def test_the_noise_average_near_the_threshold_across_gaps_resets_and_rails(noise_k, method):
    """LOW_CARRIER on the averaged residual noise (inductance.NoiseSmoother), with windows on both
    sides of the threshold: a restart at every gap (lost frames, the service's hint), a reset,
    saturated samples (kept out of the average), a noise burst (the clip), odd framings."""
    rng = np.random.default_rng(60 + noise_k)
    span = (2.9e-3, 3.1e-3)
    vc, ic = synth(rng, 300 * SPF, QUADRATIC, amp_v=A_EDGE_V, x_span=span)
    for j in (777, 2001, 4100):  # rails
        vc[j] = 4095
    vb, ib = synth(rng, 200 * SPF, QUADRATIC, amp_v=A_EDGE_V, x_span=span)
    burst = slice(1500, 1700)  # ten cycles of ten times the noise
    ib[burst] = np.clip(ib[burst].astype(np.int64) + np.round(rng.normal(0, 6.0, 200)), 0, 4095).astype(np.uint16)
    vq, iq = synth(rng, 150 * SPF, QUADRATIC, amp_v=0.7 * A_EDGE_V, x_span=span)  # noisier: mostly LOW_CARRIER
    events = (
        frames(0, vc, ic, spf=7)
        + frames(len(vc) + 37, vb, ib)  # a gap of 37 samples
        + frames(len(vc) + 37 + len(vb), vq, iq, spf=45)
        + [("reset",)]
        + frames(0, vb, ib, spf=33)
    )
    k = next(n for n, e in enumerate(events) if e[0] == "feed" and e[1] >= 2 * len(vc) // 3)
    e = events[k]
    events[k] = (e[0], e[1], e[2], e[3], True, e[5], e[6])  # the service's after_gap hint
    py, c = pair(inductance_method=method, noise_smoothing_windows=noise_k)
    ref = run(py, events)
    assert_same(ref, run(c, events))
    recs = [s for step in ref if step[0] != "reset" for s in step[0]]
    low = np.array([bool(s.flags & StateFlags.LOW_CARRIER) for s in recs])
    assert 0.1 < low.mean() < 0.9, low.mean()  # near the threshold: both outcomes, many times


@settings(max_examples=examples(15), deadline=None)
@given(seed=st.integers(0, 2**32 - 1), method=st.sampled_from(["impedance", "eq18"]))
def test_no_calibration_records_equal(seed, method):
    """CAL_UNUSABLE: inductance, resistance, temperature from INFO's constants; NaN elsewhere."""
    rng = np.random.default_rng(seed)
    vc, ic = synth(rng, 200 * SPF, QUADRATIC)
    py, c = pair(calibration=None, inductance_method=method)
    events = frames(0, vc, ic)
    ref = run(py, events)
    assert_same(ref, run(c, events))
    assert all(s.flags & StateFlags.CAL_UNUSABLE for step in ref for s in step[0])


def test_warmup_counts_across_frames_and_restarts_on_reset():
    """WARMUP: the first 20 used measurements after a start or reset, whatever the framing."""
    rng = np.random.default_rng(3)
    vc, ic = synth(rng, 120 * SPF, QUADRATIC, x_span=(2.9e-3, 3.1e-3))
    py, c = pair()
    events = frames(0, vc, ic, spf=7) + [("reset",)] + frames(0, vc, ic, spf=33)
    ref, got = run(py, events), run(c, events)
    assert_same(ref, got)
    reset_at = next(n for n, step in enumerate(got) if step[0] == "reset")
    for part in (got[:reset_at], got[reset_at + 1 :]):
        recs = [s for step in part for s in step[0]]
        warm = [bool(s.flags & StateFlags.WARMUP) for s in recs]
        assert all(warm[:20]) and not any(warm[20:])


@pytest.mark.parametrize(
    "cal", [QUADRATIC, SURFACE, TABLE, DAMPED, dataclasses.replace(QUADRATIC, damping_n_s_per_m=3.0)]
)
@pytest.mark.parametrize("gap_samples", [300, 4000, 40000])
def test_a_long_gap_beyond_the_closed_form_step(cal, gap_samples):
    """A step with sqrt(k/m) dt > 1: the reference takes the general Van Loan expm, the C chain a
    composite Gauss-Legendre quadrature of the same integral (a single 6-point rule errs ~4e-4)."""
    rng = np.random.default_rng(gap_samples)
    vc, ic = synth(rng, 100 * SPF, cal, x_span=(2.9e-3, 3.1e-3))
    events = frames(0, vc, ic) + frames(len(vc) + gap_samples, vc, ic)
    py, c = pair(calibration=cal)
    ref = run(py, events)
    assert_same(ref, run(c, events))
    after = [s for step in ref[100:] for s in step[0]]
    assert after[0].flags & StateFlags.AFTER_GAP and sum(s.valid for s in after) > 50


def test_a_repeated_index_is_refused_by_both():
    py, c = pair()
    v = np.full(40, 2048, dtype=np.uint16)
    for p in (py, c):
        clock = ClockMapper(fs_hz=FS)
        clock.observe(SPF - 1, 10**18)
        p.feed(100, v, v, after_gap=False, status=None, clock=clock)
        with pytest.raises(ValueError):
            p.feed(120, v, v, after_gap=False, status=None, clock=clock)


def test_a_poisoned_kalman_state_restarts_the_filter():
    """The C chain's own reset path (a diverged state), as the reference's."""
    rng = np.random.default_rng(4)
    vc, ic = synth(rng, 200 * SPF, QUADRATIC, x_span=(2.9e-3, 3.1e-3))
    py, c = pair()
    ev = frames(0, vc, ic)
    a, b = run(py, ev[:100]), run(c, ev[:100])
    py.estimator.state[:] = np.nan
    c._chain._poison()
    a += run(py, ev[100:])
    b += run(c, ev[100:])
    assert_same(a, b)


# ------------------------------------------------------------------ the table model
@pytest.mark.parametrize("cal", [TABLE, TABLE_RISING], ids=["falling", "rising"])
@pytest.mark.parametrize("estimator", ["kalman", "direct"])
def test_table_across_its_box_and_beyond_its_currents(cal, estimator):
    """One stream through every case of the table's arithmetic: positions inside the box and off
    both ends of the stroke, currents on a grid row, between rows and beyond the grid."""
    rng = np.random.default_rng(12)
    events, k = [], 0
    for i_dc, span in [
        (0.1, (0.5e-3, 4.5e-3)),
        (0.127, (0.5e-3, 4.5e-3)),
        (0.127, (4.5e-3, 6e-3)),
        (0.36, (0.5e-3, 4.5e-3)),
        (0.2, (-0.5e-3, 0.5e-3)),
        (0.0, (1e-3, 4e-3)),
    ]:
        vc, ic = synth(rng, 80 * SPF, cal, i_dc=i_dc, x_span=span, i_model_a=min(i_dc, TABLE_MAX_I_A))
        events += frames(k, vc, ic)
        k += len(vc)
    py, c = pair(calibration=cal, force_estimator=estimator)
    ref = run(py, events)
    assert_same(ref, run(c, events))
    recs = [s for step in ref for s in step[0]]
    # the stream reaches every case: estimates, out of range, and no row at the current
    assert sum(s.valid for s in recs) > 150
    assert sum(bool(s.flags & StateFlags.OUT_OF_RANGE) for s in recs) > 50
    beyond = [s for s in recs if abs(s.current_dc_a) > TABLE_MAX_I_A]
    assert beyond and not any(s.valid for s in beyond)


def _board_table_session(chain: str):
    """make_pipeline's view of a board whose INFO carries a stored table (pages 3 and 4)."""
    # a record holds finite cells only: an L grid that every row covers (x from 0.5 to ~3 mm)
    tab = saturating_table(QUADRATIC, n_l=12, l_span=(1.0, 0.84), currents_a=(0.0, 0.1, 0.2)).position
    assert isinstance(tab, TableCalibration) and np.all(np.isfinite(tab.position_m_table))
    pos = tab.position_m_table
    rec = CalRecord.table(
        tab.inductance_h, tab.current_a, pos, stroke_min_m=0.0, stroke_max_m=0.005, frequency_hz=float(FC)
    )
    info = BoardInfo(INFO.identity, INFO.scaling, INFO.calibration, rec.info_page(), tuple(rec.words()))
    cfg = parse_config({"can": [{"interface": "virtual", "channel": "unused"}], "estimation": {"chain": chain}})
    return SimpleNamespace(
        cfg=cfg, info=info, serial=7, node=1, channel=0, name="sn7", stream_rate_sps=FS, excitation_frequency_hz=FC
    )


def test_a_board_table_pipeline_runs_the_c_chain_and_equals_the_reference():
    """Plug and play on a self-calibrated board: make_pipeline takes the board's stored table
    (calibration.source board_table) and, by default, the compiled chain, with the same records."""
    auto = make_pipeline(_board_table_session("auto"))
    ref = make_pipeline(_board_table_session("python"))
    assert auto.calibration_status["source"] == BOARD_TABLE_SOURCE
    assert isinstance(auto.calibration.position, TableCalibration)
    assert auto.calibration == ref.calibration
    assert auto.chain == "c" and auto.chain_reason is None
    info = auto.estimator_dict()
    assert info["chain"] == "c" and info["chain_reason"] is None
    assert ref.chain == "python"
    rng = np.random.default_rng(5)
    vc, ic = synth(rng, 150 * SPF, auto.calibration, i_dc=0.12, x_span=(0.3e-3, 3.5e-3))
    events = frames(0, vc, ic) + [("reset",)] + frames(0, vc, ic, spf=33)
    r = run(ref, events)
    assert assert_same(r, run(auto, events)) > 250
    assert sum(s.valid for step in r if step[0] != "reset" for s in step[0]) > 200


# ------------------------------------------------------------------ selection
def test_selection_auto_c_python_and_the_info_says_which(caplog, monkeypatch):
    auto = BoardPipeline(INFO, QUADRATIC, fs_hz=FS, f_carrier_hz=FC)
    assert auto.chain == "c" and auto.chain_reason is None
    assert auto.estimator_dict()["chain"] == "c"
    assert BoardPipeline(INFO, QUADRATIC, fs_hz=FS, f_carrier_hz=FC, chain="python").chain == "python"
    t_auto = BoardPipeline(INFO, TABLE, fs_hz=FS, f_carrier_hz=FC)
    assert t_auto.chain == "c" and t_auto.chain_reason is None  # a table board runs compiled too
    assert t_auto.estimator_dict()["chain"] == "c"
    # A configuration the C chain cannot run (none is left among the shipped ones: stand one in)
    monkeypatch.setattr(cchain, "unsupported", lambda *_: "the test's estimator")
    fb = BoardPipeline(INFO, TABLE, fs_hz=FS, f_carrier_hz=FC)
    assert fb.chain == "python" and "the test's estimator" in fb.chain_reason
    info = fb.estimator_dict()
    assert info["chain"] == "python" and "the test's estimator" in info["chain_reason"]
    with caplog.at_level(logging.WARNING):
        t_c = BoardPipeline(INFO, TABLE, fs_hz=FS, f_carrier_hz=FC, chain="c")
    assert t_c.chain == "python" and "the test's estimator" in caplog.text  # asked for C: said loudly
    with pytest.raises(ConfigError):
        BoardPipeline(INFO, QUADRATIC, fs_hz=FS, f_carrier_hz=FC, chain="fortran")


def test_config_switch():
    base = {"can": [{"interface": "virtual", "channel": "x"}]}
    assert parse_config(base).estimation.chain == "auto"
    assert parse_config({**base, "estimation": {"chain": "python"}}).estimation.chain == "python"
    with pytest.raises(ConfigError, match="chain"):
        parse_config({**base, "estimation": {"chain": "rust"}})
