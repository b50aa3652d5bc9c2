"""Invariants of every STATE record, under random INFO calibration records and random sample streams.

1. A record with any non-finite number is never VALID and carries NO_ESTIMATE (so PREDICTED is
   never the only flag of a NaN record).
2. A VALID record's position lies within the calibration's stroke, widened by ``stroke_tolerance_m``.
3. No INFO calibration record, however broken, makes the pipeline raise or go silent: samples still
   give records, with CAL_UNUSABLE and NaN position/forces when the calibration is unusable, and
   the reason reaches the board's health.
4. Every record survives the STATE v1 encoding with its flags.

The sample streams are random chunks: an ideal R-L coil at a random position (inside and outside
the stroke), random codes, rails, constant codes (no carrier: no inductance), gaps, board resets,
faults and stale heartbeats. The coil's inductance comes from the paper's curve, not from the
calibration under test (which is random): the invariants hold whatever the board's INFO says.
"""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from solenoid_protocol import (
    BoardInfo,
    BoardState,
    InfoCalibration,
    InfoIdentity,
    InfoScaling,
    Status,
    encode_samples_batch,
)
from solenoid_protocol.payloads import INVALIDATING, StateFlags, decode_state, encode_state
from solenoid_service.config import parse_config
from solenoid_service.errors import CalibrationError
from solenoid_service.estimate.models import Calibration
from solenoid_service.estimate.stream import ClockMapper
from solenoid_service.runtime.pipeline import make_pipeline
from solenoid_service.runtime.session import BoardSession
from tests.hypothesis_budget import examples

from .fakeboard import A_CAL, B_CAL, C_CAL, I_LSB, V_LSB, l_of_x

FS, F_EXC, SPF = 20000, 1000, 20
IDENTITY = InfoIdentity(3, 1, 1, 0, 0, 12, SPF, 7, 200000, FS, 3.0, float(F_EXC))
SCALING = InfoScaling(V_LSB, 2048.0, I_LSB, 2048.0, 12.0, 0.5, 20e-6)
NOMINAL = dict(
    cal_model=1,
    cal_a_m_per_h2=A_CAL,
    cal_b_m_per_h=B_CAL,
    cal_c_m=C_CAL,
    alpha=4.55,
    spring_k_n_per_m=50.0,
    mass_kg=0.0048,
    x0_m=0.003,
    r_nominal_ohm=20.0,
    r_reference_c=20.0,
    stroke_min_m=0.0,
    stroke_max_m=0.005,
    l_min_h=l_of_x(0.005),
    l_max_h=l_of_x(0.0),
    cal_frequency_hz=1000.0,
)
FLOAT_FIELDS = [k for k in NOMINAL if k != "cal_model"]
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
TOL_M = 25e-6
_NOEST, _CALBAD, _VALID = int(StateFlags.NO_ESTIMATE), int(StateFlags.CAL_UNUSABLE), int(StateFlags.VALID)

# Every value an f32 INFO field can hold, weighted toward the ones that break things.
WILD = st.one_of(
    st.sampled_from([0.0, -0.0, math.nan, math.inf, -math.inf, -1.0, 1e30, -1e30, 1e-30, 3e38]), st.floats(width=32)
)


def _as_f32(v: float) -> float:
    return float(np.float32(v))  # INFO fields are f32 on the wire


@st.composite
def info_calibrations(draw) -> InfoCalibration:
    mode = draw(
        st.sampled_from(["nominal", "perturbed", "one_wild", "random", "non_monotone", "inverted", "off_stroke"])
    )
    f = dict(NOMINAL)
    if mode == "perturbed":
        for k in FLOAT_FIELDS:
            f[k] = NOMINAL[k] * draw(st.floats(0.8, 1.25))
    elif mode == "one_wild":
        k = draw(st.sampled_from(list(NOMINAL)))
        f[k] = draw(st.integers(0, 255)) if k == "cal_model" else draw(WILD)
    elif mode == "random":
        for k in FLOAT_FIELDS:
            f[k] = draw(WILD)
        f["cal_model"] = draw(st.sampled_from([0, 1, 1, 2, 255]))
    elif mode == "non_monotone":
        # The parabola's vertex, L = -b / 2a = 23.3 mH, inside the valid L range (the board).
        f["l_max_h"] = draw(st.floats(0.024, 0.05))
    elif mode == "off_stroke":
        # the same curve moved by a few mm: partly or wholly off the stroke
        f["cal_c_m"] = NOMINAL["cal_c_m"] + draw(st.floats(-0.02, 0.02))
    elif mode == "inverted":
        f["l_min_h"], f["l_max_h"] = NOMINAL["l_max_h"], NOMINAL["l_min_h"]
        if draw(st.booleans()):
            f["stroke_min_m"], f["stroke_max_m"] = NOMINAL["stroke_max_m"], NOMINAL["stroke_min_m"]
    return InfoCalibration(**{k: (v if k == "cal_model" else _as_f32(v)) for k, v in f.items()})


# ------------------------------------------------------------------ sample streams
CHUNK_KINDS = ("coil", "coil", "coil", "random", "rail", "constant", "gap", "reset")


@st.composite
def streams(draw) -> list[tuple]:
    """A list of chunks: (kind, n_frames, seed, fault, stale)."""
    chunks = draw(
        st.lists(
            st.tuples(
                st.sampled_from(CHUNK_KINDS),
                st.integers(1, 25),
                st.integers(0, 2**32 - 1),
                st.booleans(),
                st.booleans(),
            ),
            min_size=1,
            max_size=8,
        )
    )
    # One clean, long stretch of coil samples at the end, so that every board has something to say.
    return chunks + [("coil", 40, draw(st.integers(0, 2**32 - 1)), False, False)]


def coil_codes(rng: np.random.Generator, k0: int, n: int, clean: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Codes of an ideal R-L coil (paper's curve) at a random position and drive, with ADC noise."""
    x = 0.003 if clean else rng.uniform(-0.3e-3, 7e-3)
    v_dc = 2.0 if clean else rng.uniform(-4.0, 10.0)
    amp = 3.0 if clean else rng.uniform(0.0, 5.0)
    r_ohm, w = 20.0, 2 * math.pi * F_EXC
    L = l_of_x(x)
    k = np.arange(k0, k0 + n)
    ph = w * k / FS
    v = v_dc + amp * np.sin(ph)
    i = v_dc / r_ohm + amp / abs(complex(r_ohm, w * L)) * np.sin(ph - math.atan2(w * L, r_ohm))
    noise = 0.0 if clean else rng.uniform(0.0, 3.0)
    vc = np.round(v / V_LSB + 2048 + noise * rng.standard_normal(n))
    ic = np.round(i / I_LSB + 2048 + noise * rng.standard_normal(n))
    return np.clip(vc, 0, 4095).astype(np.uint16), np.clip(ic, 0, 4095).astype(np.uint16)


def chunk_codes(kind: str, rng: np.random.Generator, k0: int, n: int, clean: bool = False):
    if kind == "coil":
        return coil_codes(rng, k0, n, clean)
    if kind == "random":
        return rng.integers(0, 4096, n).astype(np.uint16), rng.integers(0, 4096, n).astype(np.uint16)
    if kind == "rail":
        return (rng.choice([0, 4095], n).astype(np.uint16), rng.choice([0, 2048, 4095], n).astype(np.uint16))
    # constant codes: no carrier at all, so no inductance
    return np.full(n, rng.integers(1, 4095), np.uint16), np.full(n, rng.integers(1, 4095), np.uint16)


def status(fault: bool) -> Status:
    return Status(
        1, int(BoardState.STREAMING), 0, 1 if fault else 0, 0.0, 0.0, 3.0, F_EXC, FS, 25.0, 0, 0, 0, 0, 7, 0, 500, 0
    )


def fake_session(info: BoardInfo, cfg) -> SimpleNamespace:
    """What make_pipeline reads of a BoardSession."""
    return SimpleNamespace(
        cfg=cfg,
        info=info,
        serial=int(info.identity.serial_number),
        node=1,
        channel=0,
        name="sn7",
        stream_rate_sps=FS,
        excitation_frequency_hz=F_EXC,
    )


CFG = {
    est: {
        m: parse_config(
            {
                "can": [{"interface": "virtual", "channel": "inv"}],
                "estimation": {"force_estimator": est, "inductance_method": m},
            }
        )
        for m in ("impedance", "eq18")
    }
    for est in ("kalman", "direct")
}


def run_stream(pipeline, chunks) -> tuple[list, list[bool]]:
    """Feed ``chunks``; returns the records and, per record, whether its window held clean coil samples."""
    clock = ClockMapper(fs_hz=FS)
    k, t_ns = 0, 10**18
    after_gap = False
    out, clean_windows = [], []
    for kind, n_frames, seed, fault, stale in chunks:
        rng = np.random.default_rng(seed)
        if kind == "gap":
            k += SPF * n_frames
            after_gap = True
            continue
        if kind == "reset":
            pipeline.reset()
            clock.reset()
            k = SPF * int(rng.integers(0, 50))
            continue
        n = SPF * n_frames
        last = kind == "coil" and n_frames == 40 and not fault and not stale
        v, i = chunk_codes(kind, rng, k, n, clean=last)
        t_ns += int(n / FS * 1e9)
        clock.observe(k + n - 1, t_ns)
        got = pipeline.feed(k, v, i, after_gap=after_gap, status=status(fault), clock=clock, stale=stale)
        out += got
        clean_windows += [last] * len(got)
        after_gap = False
        k += n
    return out, clean_windows


def check_record(s, stroke_m: tuple[float, float] | None) -> None:
    values = [getattr(s, f) for f in NUMBERS]
    if not all(math.isfinite(v) for v in values):
        assert not s.flags & _VALID, s
        assert s.flags & _NOEST and s.flags & int(INVALIDATING), s
    if s.flags & _VALID:
        assert stroke_m is not None, s
        assert stroke_m[0] - TOL_M <= s.position_m <= stroke_m[1] + TOL_M, s
        assert not s.flags & int(INVALIDATING), s
    back = decode_state(encode_state(s))  # never too large for the wire
    assert back.flags == s.flags
    for f in NUMBERS:  # what is finite stays finite on the wire (f32), and NaN stays NaN
        assert math.isfinite(getattr(back, f)) == math.isfinite(getattr(s, f)), (f, s)


def usable(cal_info: InfoCalibration) -> Calibration | None:
    try:
        return Calibration.from_info(cal_info)
    except CalibrationError:
        return None


# ------------------------------------------------------------------ the invariants
@pytest.mark.slow
@settings(max_examples=examples(60), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    cal_info=info_calibrations(),
    chunks=streams(),
    estimator=st.sampled_from(["kalman", "direct"]),
    method=st.sampled_from(["impedance", "impedance", "eq18"]),
)
def test_random_calibrations_and_streams_keep_the_invariants(cal_info, chunks, estimator, method):
    info = BoardInfo(IDENTITY, SCALING, cal_info)
    cal = usable(cal_info)
    pipeline = make_pipeline(fake_session(info, CFG[estimator][method]))  # never raises
    states, clean = run_stream(pipeline, chunks)
    # not silent: the last 40 clean frames alone complete ~38 two-cycle windows
    assert len(states) >= 30
    stroke = None if cal is None else (cal.stroke_min_m, cal.stroke_max_m)
    for s in states:
        check_record(s, stroke)
    if cal is None:
        status_ = pipeline.calibration_status
        assert status_["usable"] is False and status_["error"]
        assert all(s.flags & _CALBAD and not s.flags & _VALID for s in states)
        assert all(
            math.isnan(getattr(s, f))
            for s in states
            for f in ("position_m", "velocity_m_s", "force_ext_n", "force_mag_n")
        )
        # ... but the coil is still measured: the clean stretch gives finite inductance and current
        tail = [s for s, c in zip(states, clean) if c][5:]
        assert tail and all(
            math.isfinite(s.inductance_h) and math.isfinite(s.current_dc_a) and math.isfinite(s.resistance_ohm)
            for s in tail
        )
        assert all(abs(s.inductance_h - l_of_x(0.003)) < 0.02 * l_of_x(0.003) for s in tail)
    else:
        assert pipeline.calibration_status == {
            "source": "INFO",
            "usable": True,
            "error": None,
            "board_table": None,
            "fallback_reason": None,
        }
        assert not any(s.flags & _CALBAD for s in states)


def test_the_paper_calibration_gives_valid_records_on_a_clean_stream():
    """The invariants' other side: the test stream does give VALID records when nothing is wrong."""
    info = BoardInfo(IDENTITY, SCALING, InfoCalibration(**NOMINAL))
    pipeline = make_pipeline(fake_session(info, CFG["kalman"]["impedance"]))
    states, _ = run_stream(pipeline, [("coil", 40, 1, False, False)])
    assert sum(s.valid for s in states[-15:]) == 15
    assert all(abs(s.position_m - 0.003) < 20e-6 for s in states[-15:])


@settings(max_examples=examples(40), deadline=None)
@given(cal_info=info_calibrations())
def test_a_session_with_any_info_comes_online_and_reports_its_calibration(cal_info):
    """Through the BoardSession: INFO in, the board is ready, health says whether and why not."""
    sent = []
    sess = BoardSession(
        channel=0,
        node=1,
        cfg=CFG["kalman"]["impedance"],
        send=lambda m: sent.append(m) or True,
        make_pipeline=make_pipeline,
    )
    sess.on_message(status(False), 10**18)
    for page in (IDENTITY, SCALING, cal_info):
        sess.on_message(page, 10**18)
    assert sess.ready
    health = sess.health()["calibration"]
    cal = usable(cal_info)
    assert health["usable"] is (cal is not None) and health["source"] == "INFO"
    assert (health["error"] is None) is (cal is not None)
    if cal is None:
        assert "InfoCalibration." in health["error"]  # names the INFO field
    # SAMPLES frames through the session's own decode path give records
    v, i = coil_codes(np.random.default_rng(0), 0, 20 * SPF, clean=True)
    rows = encode_samples_batch(np.arange(20) & 0xFF, SPF * np.arange(20), v.reshape(20, SPF), i.reshape(20, SPF))
    states = sess.on_samples([r.tobytes() for r in rows], [10**18 + 1_000_000 * k for k in range(20)])
    assert len(states) >= 15
    assert all(bool(s.flags & _CALBAD) is (cal is None) for s in states)


@pytest.mark.parametrize("l_max_h", [0.024, 0.03])
def test_a_non_monotone_quadratic_is_unusable_with_a_reason(l_max_h):
    """The issue's board: the INFO quadratic turns over inside its own L range."""
    cal_info = InfoCalibration(**{**NOMINAL, "l_max_h": l_max_h})
    pipeline = make_pipeline(fake_session(BoardInfo(IDENTITY, SCALING, cal_info), CFG["kalman"]["impedance"]))
    assert "not monotonic" in pipeline.calibration_status["error"]
    states, _ = run_stream(pipeline, [("coil", 40, 2, False, False)])
    tail = states[5:]
    assert tail and all(s.flags & _CALBAD and s.flags & _NOEST and not s.valid for s in tail)
    # L, R, temperature, current and voltage are still what the coil gives (20 ohm at 20 degC: T = 20 degC)
    assert all(abs(s.inductance_h - l_of_x(0.003)) < 1e-3 * l_of_x(0.003) for s in tail)
    assert all(abs(s.resistance_ohm - 20.0) < 0.5 and abs(s.temperature_c - 20.0) < 7.0 for s in tail)
    assert all(abs(s.current_dc_a - 0.1) < 2e-3 and abs(s.voltage_dc_v - 2.0) < 2e-2 for s in tail)


def test_a_quadratic_whose_range_lies_off_the_stroke_is_unusable():
    """Every estimate would be OUT_OF_RANGE: refused with the reason rather than run on."""
    off = InfoCalibration(**{**NOMINAL, "cal_c_m": NOMINAL["cal_c_m"] + 0.006})  # x in [6, 11] mm
    with pytest.raises(CalibrationError, match="outside the stroke"):
        Calibration.from_info(off)
    part = InfoCalibration(**{**NOMINAL, "cal_c_m": NOMINAL["cal_c_m"] + 0.004})  # x in [4, 9] mm: usable
    assert Calibration.from_info(part).position.position_range_m()[0] == pytest.approx(0.004, abs=1e-6)


def test_a_pipeline_that_cannot_be_built_is_reported_in_health():
    """Anything else a factory raises (a bug, not a calibration) is shown, not only logged."""

    def broken(_session):
        raise RuntimeError("no pipeline today")

    sess = BoardSession(channel=0, node=1, cfg=CFG["kalman"]["impedance"], send=lambda m: True, make_pipeline=broken)
    assert sess.health()["calibration"] is None  # nothing known before INFO
    for page in (IDENTITY, SCALING, InfoCalibration(**NOMINAL)):
        sess.on_message(page, 10**18)
    assert sess.health()["calibration"] == {"source": None, "usable": False, "error": "RuntimeError: no pipeline today"}


# ------------------------------------------------------------------ the cases, one by one
def feed_frames(pipeline, kinds_frames, clock=None, k0=0):
    """Feed (kind, n_frames, x_m) pieces back to back from sample ``k0``; returns records per piece."""
    clock = clock or ClockMapper(fs_hz=FS)
    k, out = k0, []
    for kind, n_frames, x_m in kinds_frames:
        n = SPF * n_frames
        if kind == "coil":
            w = 2 * math.pi * F_EXC
            L = l_of_x(x_m)
            ph = w * np.arange(k, k + n) / FS
            v = 2.0 + 3.0 * np.sin(ph)
            i = 0.1 + 3.0 / abs(complex(20.0, w * L)) * np.sin(ph - math.atan2(w * L, 20.0))
            vc = np.clip(np.round(v / V_LSB + 2048), 0, 4095).astype(np.uint16)
            ic = np.clip(np.round(i / I_LSB + 2048), 0, 4095).astype(np.uint16)
        else:  # the carrier stops: constant codes, no inductance
            vc, ic = np.full(n, 2400, np.uint16), np.full(n, 2148, np.uint16)
        clock.observe(k + n - 1, 10**18 + int(k / FS * 1e9))
        out.append(pipeline.feed(k, vc, ic, after_gap=False, status=None, clock=clock))
        k += n
    return out


def nominal_pipeline(estimator="kalman", **cal):
    info = BoardInfo(IDENTITY, SCALING, InfoCalibration(**{**NOMINAL, **cal}))
    return make_pipeline(fake_session(info, CFG[estimator]["impedance"]))


@pytest.mark.parametrize("estimator", ["kalman", "direct"])
def test_no_carrier_after_warmup_is_out_of_range_and_nan_is_no_estimate(estimator):
    """The carrier stops: the inductance is noise over noise, never a valid position."""
    good, lost = feed_frames(nominal_pipeline(estimator), [("coil", 60, 0.003), ("none", 20, 0.0)])
    assert all(s.valid for s in good[-10:])
    assert all(s.flags & StateFlags.OUT_OF_RANGE and not s.valid for s in lost[2:])
    if estimator == "direct":  # nothing to predict with: NaN, with the reason and NO_ESTIMATE
        assert all(math.isnan(s.position_m) and s.flags & _NOEST for s in lost[2:])


@pytest.mark.parametrize("chain", ["python", "c"])
def test_a_filter_that_loses_its_state_warms_up_again(chain):
    """The issue's NaN records with only PREDICTED: a Kalman filter without state reports NaN."""
    info = BoardInfo(IDENTITY, SCALING, InfoCalibration(**NOMINAL))
    cfg = CFG["kalman"]["impedance"]
    cfg = dataclasses.replace(cfg, estimation=dataclasses.replace(cfg.estimation, chain=chain))
    p = make_pipeline(fake_session(info, cfg))
    assert p.chain == chain
    (good,) = feed_frames(p, [("coil", 60, 0.003)])
    assert good[-1].valid
    # as if it had diverged: the next step finds it non-finite and restarts
    if chain == "c":
        p._chain._poison()
    else:
        p.estimator.state[:] = np.nan
    (after,) = feed_frames(p, [("coil", 60, 0.003)], k0=SPF * 60)
    nan_records = [s for s in after if math.isnan(s.position_m)]
    assert nan_records and all(s.flags & _NOEST and s.flags & StateFlags.WARMUP and not s.valid for s in nan_records)
    first = after.index(nan_records[-1]) + 1  # the filter starts again here, from a measurement
    assert all(s.flags & StateFlags.WARMUP and not s.valid for s in after[first : first + 20])
    assert all(s.valid for s in after[first + 25 :])


def test_a_position_beyond_the_stops_is_out_of_range():
    """The calibration's L range reaches 0.3 mm past the x = 0 stop: positions there are not VALID."""
    p_of = lambda: nominal_pipeline(l_max_h=_as_f32(l_of_x(-0.3e-3)))  # noqa: E731 - a fresh pipeline each time
    (inside,) = feed_frames(p_of(), [("coil", 60, -0.010e-3)])  # 10 um past the stop: within the tolerance
    (beyond,) = feed_frames(p_of(), [("coil", 60, -0.200e-3)])  # 200 um past it: the mover cannot be there
    assert all(s.valid for s in inside[-10:])
    assert all(abs(s.position_m + 0.010e-3) < 5e-6 for s in inside[-10:])
    assert all(s.flags & StateFlags.OUT_OF_RANGE and not s.valid for s in beyond[25:])
    assert all(abs(s.position_m + 0.200e-3) < 5e-6 for s in beyond[-10:])  # the number is still given
