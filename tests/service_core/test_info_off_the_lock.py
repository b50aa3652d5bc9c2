"""The info record's slow part never holds up ingest (issue 13, found by the bilateral row).

A board's info record carries its estimator's delay and noise figures: scipy's import and a
Riccati solve, a few hundred ms the first time. The first controller to ask used to compute them
inside ``Service.info`` while holding the service lock, which ingest takes for every frame: the
service stalled 0.3-0.5 s ("ingest lag 0.48 s") and the controller then tripped on the states that
piled up. Now ``Service.info`` builds the calibration record outside the lock. (The figures are
not computed ahead of the first query: the compiled chain's start loads no scipy,
tests/architecture/test_lazy_imports.py.)
"""

import threading

import pytest

from solenoid_service.runtime.pipeline import make_pipeline

from .fakeboard import service_on_virtual_bus
from .test_service_fakeboard import wait_for

PORT = 17613


class SlowRecord:
    """Wraps a pipeline; its calibration record blocks until released (the slow figures)."""

    def __init__(self, pipe) -> None:
        self._pipe = pipe
        self.entered = threading.Event()
        self.release = threading.Event()

    def __getattr__(self, name):
        return getattr(self._pipe, name)

    def calibration_dict(self) -> dict:
        self.entered.set()
        assert self.release.wait(30.0)
        return self._pipe.calibration_dict()


@pytest.fixture
def rig(request):
    built = []

    def factory(session):
        p = request.param(make_pipeline(session))
        built.append(p)
        return p

    with service_on_virtual_bus(f"fake-{request.node.name}", PORT, pipeline_factory=factory) as (svc, board):
        yield svc, board, built


def _online(svc, board) -> object:
    board.status()
    assert wait_for(lambda: svc.sessions and next(iter(svc.sessions.values())).ready, timeout=30.0, step=board.poll)
    return next(iter(svc.sessions.values()))


@pytest.mark.parametrize("rig", [SlowRecord], indirect=True)
def test_a_slow_info_record_does_not_hold_the_service_lock(rig):
    svc, board, built = rig
    sess = _online(svc, board)
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("info", svc.info(sess.name)), daemon=True)
    t.start()
    slow = built[-1]
    try:
        assert slow.entered.wait(30.0), "info never reached the calibration record"
        # ingest's lock is free while the record is being built ...
        assert svc._lock.acquire(timeout=10.0), "Service.info holds the service lock while it builds the record"
        svc._lock.release()
        # ... so frames sent meanwhile are taken in: ingest is not waiting on the info query
        frames0 = sess.tracker.counters.frames
        board.frames(20)
        assert wait_for(lambda: sess.tracker.counters.frames >= frames0 + 20, timeout=30.0)
        assert not slow.release.is_set() and t.is_alive()  # the info query is still in its slow part
    finally:
        slow.release.set()
    t.join(30.0)
    assert out["info"]["calibration"]["source"] == "INFO"
    assert out["info"]["calibration"]["estimator"]["force_delay_s"] is not None
