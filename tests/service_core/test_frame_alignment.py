"""Windows end on frame ends: a stream whose frames start off the demodulator's own grid (the
usual case: a board's frames start wherever its stream started) still gets, from every frame, the
estimate that frame completes, timed at the frame's newest sample, not up to a frame older."""

import numpy as np
import pytest

from solenoid_service.estimate import chain as cchain
from solenoid_service.estimate.models import Calibration
from solenoid_service.estimate.stream import ClockMapper
from solenoid_service.runtime.pipeline import BoardPipeline

from .fakeboard import I_LSB, V_LSB, FakeBoard
from .test_pipeline_flags import INFO

FS = 20000
SPF = 20  # samples per frame (INFO page 0 says so too)


def stream(offset: int, n_frames: int, x_m: float = 0.003):
    """Codes of ``n_frames`` frames, the first starting at sample ``offset``."""
    fb = FakeBoard(bus=None, x_m=x_m)
    v, i = fb.waveform(offset, SPF * n_frames)
    vc = np.clip(np.round(v / V_LSB + 2048), 0, 4095).astype(np.uint16)
    ic = np.clip(np.round(i / I_LSB + 2048), 0, 4095).astype(np.uint16)
    return vc, ic


def pipeline(estimator="kalman", chain="auto", align=True) -> BoardPipeline:
    return BoardPipeline(
        INFO,
        Calibration.from_info(INFO.calibration),
        fs_hz=FS,
        f_carrier_hz=1000,
        force_estimator=estimator,
        chain=chain,
        align_to_frames=align,
    )


def feed(p: BoardPipeline, offset: int, vc, ic, per_call: int = 1):
    """Feed frames ``per_call`` at a time; returns [(index of the newest sample fed, records)]."""
    clock = ClockMapper(fs_hz=FS)
    clock.observe(offset + SPF - 1, 10**18)
    out = []
    n = len(vc) // SPF
    for k in range(0, n, per_call):
        a, b = SPF * k, SPF * min(n, k + per_call)
        out.append((offset + b - 1, p.feed(offset + a, vc[a:b], ic[a:b], after_gap=False, status=None, clock=clock)))
    return out


@pytest.mark.parametrize("offset", [7, 13, 19, 20 * 5000 + 3])
def test_each_frame_completes_a_window_ending_on_its_newest_sample(offset):
    vc, ic = stream(offset, 100)
    fed = feed(pipeline(), offset, vc, ic)
    assert all(len(recs) == 1 for _, recs in fed[2:])  # one window per frame, from the frame itself
    assert all(recs[0].sample_index == last for last, recs in fed[2:])  # timed at its newest sample
    st = [r for _, recs in fed for r in recs]
    assert all(s.valid for s in st[40:])
    assert np.mean([s.position_m for s in st[40:]]) == pytest.approx(0.003, abs=5e-6)


def test_without_alignment_the_window_ends_before_the_frame_that_completes_it():
    # The demodulator's own grid (multiples of 20): a frame starting at 7 completes the window
    # ending at its 13th sample, 7 samples (0.35 ms) before the frame's newest.
    offset = 7
    vc, ic = stream(offset, 60)
    fed = feed(pipeline(align=False), offset, vc, ic)
    assert all(last - recs[0].sample_index == 7 for last, recs in fed[2:] if recs)
    aligned = feed(pipeline(), offset, vc, ic)
    # the same steady signal: the same position, whichever samples the windows hold
    x0 = np.mean([r.position_m for _, recs in fed[40:] for r in recs])
    x1 = np.mean([r.position_m for _, recs in aligned[40:] for r in recs])
    assert x1 == pytest.approx(x0, abs=2e-6)


def test_direct_estimator_reports_the_centre_of_the_window_its_frame_completes():
    offset = 11
    vc, ic = stream(offset, 60)
    p = pipeline(estimator="direct")
    half = (p.demod.window_samples - 1) / 2  # the centre of a 40-sample window is 19.5 samples back
    fed = feed(p, offset, vc, ic)
    # (the centre lies between two samples: sample_index is one of them)
    assert all(abs(recs[0].sample_index - (last - half)) == 0.5 for last, recs in fed[2:])


def test_the_phase_is_the_first_frames_whatever_the_batching():
    offset = 20 * 123 + 9
    vc, ic = stream(offset, 50)
    one = [r for _, recs in feed(pipeline(), offset, vc, ic, per_call=1) for r in recs]
    ten = [r for _, recs in feed(pipeline(), offset, vc, ic, per_call=10) for r in recs]
    assert one == ten


def test_reset_takes_the_phase_of_the_next_frame():
    p = pipeline()
    vc, ic = stream(7, 30)
    feed(p, 7, vc, ic)
    assert p.phase == 7
    p.reset()
    vc, ic = stream(20 * 40 + 2, 30)
    fed = feed(p, 20 * 40 + 2, vc, ic)
    assert p.phase == 2
    assert all(recs[0].sample_index == last for last, recs in fed[2:])


@pytest.mark.skipif(not cchain.available(), reason="compiled chain not built")
@pytest.mark.parametrize("estimator", ["kalman", "direct"])
def test_both_chains_give_the_same_aligned_records(estimator):
    offset = 20 * 77 + 5
    vc, ic = stream(offset, 80)
    c = [r for _, recs in feed(pipeline(estimator, chain="c"), offset, vc, ic) for r in recs]
    py = [r for _, recs in feed(pipeline(estimator, chain="python"), offset, vc, ic) for r in recs]
    assert [(r.flags, r.seq, r.t_ns, r.sample_index) for r in c] == [
        (r.flags, r.seq, r.t_ns, r.sample_index) for r in py
    ]
    a = np.array([[r.position_m, r.velocity_m_s, r.force_ext_n, r.inductance_h, r.resistance_ohm] for r in c])
    b = np.array([[r.position_m, r.velocity_m_s, r.force_ext_n, r.inductance_h, r.resistance_ohm] for r in py])
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
