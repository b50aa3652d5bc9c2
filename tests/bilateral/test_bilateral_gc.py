"""The controller's telemetry reports its longest cyclic garbage collection per window."""

import gc

from solenoid_client.bilateral import runtime as rtmod


def test_gc_pause_is_timed_into_the_window_and_reset_with_it(monkeypatch):
    rt = rtmod.BilateralRuntime.__new__(rtmod.BilateralRuntime)  # no client: only the GC timer
    rt._window = rtmod._Window()
    rt._gc_t0 = None
    clock = iter([10.0, 10.004, 11.0, 11.0015])
    monkeypatch.setattr(rtmod.time, "perf_counter", lambda: next(clock))
    rt._gc_timer("start", {"generation": 2})
    rt._gc_timer("stop", {"generation": 2})
    rt._gc_timer("start", {"generation": 0})
    rt._gc_timer("stop", {"generation": 0})
    fig = rt._window.figures()
    assert abs(fig["gc_pause_max_s"] - 0.004) < 1e-12  # the longer of the two
    rt._window.reset()
    assert rt._window.figures()["gc_pause_max_s"] == 0.0


def test_a_real_collection_reaches_the_timer():
    rt = rtmod.BilateralRuntime.__new__(rtmod.BilateralRuntime)
    rt._window = rtmod._Window()
    rt._gc_t0 = None
    gc.callbacks.append(rt._gc_timer)
    try:
        gc.collect()
    finally:
        gc.callbacks.remove(rt._gc_timer)
    assert rt._window.gc_pause_max_s > 0.0 and rt._gc_t0 is None
