"""bench/bench_service_path.py's pure helpers: the played stream cut at another frame phase, the
real-time option, per-thread figures (the benchmark itself runs only by hand, in a namespace)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

import bench_service_path as bsp  # (a script beside the package, not a module of it)


def _template(residue: int) -> bsp.Template:
    # 5 frames of a ramp: sample k has code k, so where every frame starts can be read off
    k = np.arange(5 * bsp.SPF)
    return bsp.Template(
        info=[],
        status=None,
        v_codes=k.reshape(5, bsp.SPF),
        i_codes=(1000 + k).reshape(5, bsp.SPF),
        index_residue=residue,
    )


@pytest.mark.parametrize("residue, phase", [(0, 10), (3, 3), (7, 2), (19, 0)])
def test_frames_are_cut_at_the_asked_phase_from_the_same_looped_stream(residue, phase):
    tpl = _template(residue)
    cut = bsp.with_frame_phase(tpl, phase)
    assert cut.index_residue == phase
    shift = (phase - residue) % bsp.SPF
    # the same samples in the same order, the first frame starting `shift` samples later, and the
    # loop closing on itself (a rolled stream, not a shortened one)
    assert cut.v_codes.shape == tpl.v_codes.shape
    assert cut.v_codes.ravel().tolist() == np.roll(np.arange(5 * bsp.SPF), -shift).tolist()
    assert (cut.i_codes - cut.v_codes == 1000).all()


def test_realtime_setting():
    assert bsp.realtime_setting(None) is None
    assert bsp.realtime_setting("fifo:50") == ("fifo", 50)
    assert bsp.realtime_setting("rr") == ("rr", 50)
    with pytest.raises(SystemExit):
        bsp.realtime_setting("other:1")


def test_thread_stats_reads_cpu_and_context_switches():
    stats = bsp.thread_stats(os.getpid())
    main = [v for k, v in stats.items() if k.endswith(":main")]
    assert len(main) == 1
    cpu_s, switches = main[0]
    assert cpu_s > 0 and switches >= 1  # this test process has run and been scheduled
    assert bsp.thread_cpu(os.getpid()).keys() == stats.keys()
