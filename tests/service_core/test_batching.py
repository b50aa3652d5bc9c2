"""Batching in the service: results never depend on where a batch ends, a batch never waits for
frames that are not there, and the ingest loop only holds back when it is saturated.

No sleeps stand in for synchronisation here and nothing asserts a duration: the pacer is pure
logic on given times, and the daemon tests wait on predicates (``wait_for``) or on the bus's own
record of what it was asked.
"""

from __future__ import annotations

import collections
import random
import socket
import threading

import can
import numpy as np
import pytest

from solenoid_protocol.payloads import decode_states, encode_state
from solenoid_service.config import parse_config
from solenoid_service.estimate import stream as ingest_mod
from solenoid_service.estimate.stream import ClockMapper, SegmentedClock
from solenoid_service.runtime import canbus
from solenoid_service.runtime.frames import FrameProcessor, _timestamp_us_ns_text, timestamp_us_ns
from solenoid_service.runtime.ingest import IngestPacer
from solenoid_service.runtime.pipeline import make_pipeline
from solenoid_service.runtime.service import Service

from .fakeboard import FakeBoard
from .test_service_fakeboard import wait_for


class Collector:
    """A stand-in bus for FakeBoard: keeps what the board sends."""

    def __init__(self):
        self.sent: list[can.Message] = []

    def send(self, msg, timeout=None):
        self.sent.append(msg)

    def recv(self, timeout=None):
        return None


def board_stream(
    seed: int, n_frames: int = 600, gaps: bool = True, nodes=(1, 2), shrinking_delay: bool = False
) -> list[can.Message]:
    """INFO, STATUS at 10 Hz and SAMPLES of ``nodes``, with arrival times that jitter (so the clock
    mapping moves, also in the middle of a batch), a gap and a duplicate per board. With
    ``shrinking_delay`` the transport delay keeps falling, so nearly every frame moves the mapping."""
    rng = random.Random(seed)
    t0 = 1_797_000_000.0
    out: list[can.Message] = []
    boards = []
    for node in nodes:
        col = Collector()
        b = FakeBoard(col, node=node, serial=7000 + node, x_m=0.001 + 0.001 * node)
        b.status()
        b.info()
        boards.append((b, col))
    for _b, col in boards:
        for m in col.sent:
            m.timestamp = t0
            out.append(m)
        col.sent.clear()
    for k in range(n_frames):
        for b, col in boards:
            if k % 100 == 0:
                b.status()
            b.frames(1, skip=3 if gaps and k == n_frames // 2 else 0)
            sent, col.sent = col.sent, []
            # arrival: the frame's last sample instant plus a random transport delay
            due = t0 + 0.001 * (b.k / 20)
            for m in sent:
                if shrinking_delay:
                    m.timestamp = due + 0.004 * (1 - k / n_frames) + rng.uniform(0, 2e-6)
                else:
                    m.timestamp = due + rng.expovariate(1 / 0.0008) + (0.02 if rng.random() < 0.01 else 0.0)
                out.append(m)
            if gaps and k == n_frames // 3 and sent:  # the same SAMPLES frame twice
                dup = can.Message(
                    arbitration_id=sent[-1].arbitration_id,
                    data=sent[-1].data,
                    is_fd=True,
                    is_extended_id=False,
                    timestamp=sent[-1].timestamp + 1e-4,
                )
                out.append(dup)
    return out


def same_estimates(a: np.ndarray, b: np.ndarray) -> None:
    """Flags, sequence, time and sample index exactly; the numbers to rounding (the observer's
    batch arithmetic may differ from its step-by-step arithmetic in the last bits)."""
    assert a.shape == b.shape
    for f in a.dtype.names:
        if a.dtype[f].kind == "f":
            np.testing.assert_allclose(b[f], a[f], rtol=1e-6, atol=1e-12, err_msg=f)
        else:
            np.testing.assert_array_equal(b[f], a[f], err_msg=f)


def run(cfg, msgs: list[can.Message], sizes) -> dict[str, list[bytes]]:
    proc = FrameProcessor(cfg, lambda idx, node, msg: True, make_pipeline, trust_timestamps=True)
    got: dict[str, list[bytes]] = collections.defaultdict(list)
    i = 0
    while i < len(msgs):
        n = sizes(i)
        batch = msgs[i : i + n]
        i += n
        for sess, states in proc.process(0, batch, int(batch[-1].timestamp * 1e9)):
            got[sess.name].extend(encode_state(s) for s in states)
    acct = {s.name: (s.tracker.counters.__dict__.copy(), s.counters.__dict__.copy()) for s in proc.sessions.values()}
    return dict(got), acct


@pytest.mark.slow
@pytest.mark.parametrize("shrinking_delay", [False, True], ids=["jitter", "shrinking-delay"])
@pytest.mark.parametrize("estimator", ["kalman", "direct"])
def test_estimates_do_not_depend_on_batch_boundaries(estimator, shrinking_delay):
    cfg = parse_config(
        {"can": [{"interface": "virtual", "channel": "x"}], "estimation": {"force_estimator": estimator}}
    )
    msgs = board_stream(seed=3, shrinking_delay=shrinking_delay)
    one, acct_one = run(cfg, msgs, lambda i: 1)
    rng = random.Random(5)
    mixed, acct_mixed = run(cfg, msgs, lambda i: rng.randint(1, 60))
    big, acct_big = run(cfg, msgs, lambda i: 512)
    assert set(one) == {"sn7001", "sn7002"} and all(len(v) > 500 for v in one.values())
    for other in (mixed, big):
        assert set(other) == set(one)
        for name in one:
            same_estimates(decode_states(one[name]), decode_states(other[name]))
    assert acct_mixed == acct_one and acct_big == acct_one  # gaps, losses, duplicates, estimates
    t = acct_one["sn7001"][0]
    assert t["gaps"] == 1 and t["lost_frames"] == 3 and t["duplicates"] == 1


def test_a_run_is_one_pipeline_call_even_where_the_clock_mapping_moves(monkeypatch):
    """Kalman (the default) reports at a window's newest sample: a batch needs one pipeline call
    per board even when new minimum delays move the clock mapping inside it."""
    cfg = parse_config({"can": [{"interface": "virtual", "channel": "x"}]})
    calls = collections.Counter()
    moved = collections.Counter()

    def factory(sess):
        pipe = make_pipeline(sess)
        feed = pipe.feed

        def counting_feed(*a, **k):
            calls[sess.name] += 1
            return feed(*a, **k)

        pipe.feed = counting_feed
        return pipe

    observe = ClockMapper.observe

    def counting_observe(self, last_index, arrival_ns):
        changed = observe(self, last_index, arrival_ns)
        moved["all"] += changed
        return changed

    monkeypatch.setattr(ClockMapper, "observe", counting_observe)
    msgs = board_stream(seed=11, gaps=False, nodes=(1,), shrinking_delay=True)
    proc = FrameProcessor(cfg, lambda idx, node, msg: True, factory, trust_timestamps=True)
    is_samples = [(m.arbitration_id >> 5) == 0x10 for m in msgs]  # SAMPLES: 0x200 | node
    first = is_samples.index(True)
    head = msgs[:first]  # STATUS and INFO
    samples = [m for m, s in zip(msgs, is_samples) if s]  # (no STATUS between batches)
    proc.process(0, head, 0)
    n_batches = 0
    for i in range(0, len(samples), 40):
        proc.process(0, samples[i : i + 40], 0)
        n_batches += 1
    assert moved["all"] > 2 * n_batches  # the mapping moved inside batches ...
    assert calls["sn7001"] == n_batches  # ... and still one call per batch


def test_segmented_clock_maps_each_range_like_its_own_mapping():
    c = ClockMapper(fs_hz=20000.0, fixed_latency_ns=1000)
    maps = []
    for k, delay in enumerate((900_000, 700_000, 400_000)):
        c.observe(19 + 20 * k, 1_797_000_000_000_000_000 + (20 + 20 * k) * 50_000 + delay)
        maps.append(c.mapping())
    seg = SegmentedClock(c, [40, 60], maps)
    idx = np.array([0.0, 39.0, 40.0, 59.0, 60.0, 1000.0])
    want = np.concatenate(
        [
            c.frozen_from(maps[0]).to_host_ns(idx[:2]),
            c.frozen_from(maps[1]).to_host_ns(idx[2:4]),
            c.frozen_from(maps[2]).to_host_ns(idx[4:]),
        ]
    )
    np.testing.assert_array_equal(seg.to_host_ns(idx), want)
    assert seg.to_host_ns(45) == c.frozen_from(maps[1]).to_host_ns(45)
    assert seg.fs_hz == 20000.0
    with pytest.raises(ValueError):
        SegmentedClock(c, [60, 40], maps)


def test_timestamp_rounding_is_the_text_logs_rounding():
    rng = random.Random(1)
    values = [1_797_115_288.0 + k * 0.5e-6 for k in range(20000)]  # µs ties and near-ties
    values += [rng.uniform(0, 2e9) for _ in range(20000)]
    values += [rng.random() * 10.0 ** rng.randint(-8, 9) for _ in range(20000)]
    values += [0.5, 1.5, 2.5, 5e-7, 1.5e-6, 2.5e-6, 0.0, -1.25, 1797115288.8367585]
    assert [timestamp_us_ns(v) for v in values] == [_timestamp_us_ns_text(v) for v in values]


# ------------------------------------------------------------------------------ the pacer
def test_pacer_never_holds_back_a_loop_that_waited_for_its_frames():
    p = IngestPacer(busy_target=0.75, max_linger_s=0.02)
    assert p.linger_s(0.0) == 0.0  # nothing known yet
    # one board: a frame, 0.4 ms of work, then the loop waits for the next one
    for k in range(100):
        t = k * 0.001
        p.pass_done(started=t, waited_s=0.0006, finished=t + 0.0004)
        assert p.linger_s(t + 0.0004) == 0.0


def test_pacer_lets_batches_grow_when_saturated_and_bounds_the_wait():
    p = IngestPacer(busy_target=0.75, max_linger_s=0.02)
    # frames were already waiting (no wait before the pass), 3 ms of work
    nb = p.pass_done(started=1.0, waited_s=0.0, finished=1.003)
    assert nb == pytest.approx(1.004)  # 3 ms busy of 4 ms
    assert p.linger_s(1.003) == pytest.approx(0.001)
    assert p.linger_s(1.0045) == 0.0
    # a very long pass: the hold-back is bounded
    p.pass_done(started=2.0, waited_s=0.0, finished=2.2)
    assert p.linger_s(2.2) == pytest.approx(0.02)
    # the load goes away: the next pass had to wait, so no more holding back
    p.pass_done(started=3.0, waited_s=0.01, finished=3.001)
    assert p.linger_s(3.001) == 0.0
    with pytest.raises(ValueError):
        IngestPacer(busy_target=0.0)
    assert IngestPacer(busy_target=1.0).pass_done(0.0, 0.0, 1.0) == float("-inf")  # 1.0: never hold back


# ------------------------------------------------------------------------------ the daemon
class QueueBus(can.BusABC):
    """An in-process bus that can be selected (a socket pair signals each queued frame) and
    records the timeout of every receive call."""

    def __init__(self, channel="queue"):
        super().__init__(channel=channel)
        self._q: collections.deque = collections.deque()
        self._r, self._w = socket.socketpair()
        self._r.setblocking(False)
        self._lock = threading.Lock()
        self.timeouts: list = []
        self.sent: list[can.Message] = []
        self._protocol = can.CanProtocol.CAN_FD

    def put(self, msgs: list[can.Message]) -> None:
        with self._lock:
            self._q.extend(msgs)
            self._w.send(b"x" * len(msgs))  # all at once: one wake-up for the whole group

    def _recv_internal(self, timeout):
        self.timeouts.append(timeout)
        with self._lock:
            if self._q:
                self._r.recv(1)
                return self._q.popleft(), False
        if timeout:
            import select

            select.select([self._r], [], [], timeout)
            with self._lock:
                if self._q:
                    self._r.recv(1)
                    return self._q.popleft(), False
        return None, False

    def fileno(self) -> int:
        return self._r.fileno()

    def send(self, msg, timeout=None):
        self.sent.append(msg)

    def shutdown(self):
        super().shutdown()
        self._r.close()
        self._w.close()


def _boards_on(bus, n: int) -> list[FakeBoard]:
    col = Collector()
    boards = [FakeBoard(col, node=k, serial=8100 + k) for k in range(1, n + 1)]
    for b in boards:
        b.status()
        b.info()
    bus.put(col.sent)
    col.sent.clear()
    return boards, col


def _frames(boards, col, n: int) -> list[can.Message]:
    for b in boards:
        b.status()
        b.frames(n)
    out, col.sent = list(col.sent), []
    return out


@pytest.mark.parametrize("selectable", [True, False])
def test_queued_frames_are_one_batch_per_board_and_nothing_waits_for_more(monkeypatch, selectable):
    """Frames that are already queued are taken in one pass (one pipeline call per board), and no
    receive call after a frame has arrived ever waits: latency stays that of the frames at hand.
    (The ingest thread serves selectable buses; others are read by their channel's own thread.)"""
    monkeypatch.setattr(canbus, "SELECTABLE_BUS_TYPES", {"QueueBus"} if selectable else set())
    bus = QueueBus()
    feeds = collections.defaultdict(list)

    def factory(sess):
        pipe = make_pipeline(sess)
        feed = pipe.feed

        def recording_feed(first_index, v, i, **k):
            feeds[sess.name].append(len(v) // 20)
            return feed(first_index, v, i, **k)

        pipe.feed = recording_feed
        return pipe

    cfg = parse_config(
        {
            "can": [{"interface": "virtual", "channel": "queue"}],
            "zenoh": {"listen": ["tcp/127.0.0.1:17511" if selectable else "tcp/127.0.0.1:17512"]},
        }
    )
    with Service(cfg, buses=[bus], pipeline_factory=factory) as svc:
        boards, col = _boards_on(bus, 4)
        assert wait_for(lambda: len(svc.sessions) == 4 and all(s.ready for s in svc.sessions.values()), timeout=10)
        feeds.clear()
        bus.timeouts.clear()
        bus.put(_frames(boards, col, 12))
        assert wait_for(lambda: sum(s.counters.samples_frames for s in svc.sessions.values()) == 48, timeout=10)
        assert wait_for(lambda: sum(sum(v) for v in feeds.values()) == 48, timeout=10)
    assert {name: calls for name, calls in feeds.items()} == {f"sn{8100 + k}": [12] for k in range(1, 5)}
    # every receive call that could have waited for more frames was a poll (timeout 0), except
    # the ones that waited for the first frame of a batch while nothing was queued
    assert all(t == 0.0 for t in bus.timeouts if t not in (None, 0.05)), sorted(set(bus.timeouts))


def test_ingest_thread_reopens_a_failing_selectable_channel(monkeypatch):
    monkeypatch.setattr(canbus, "SELECTABLE_BUS_TYPES", {"QueueBus"})
    bus = QueueBus()
    fail = {"left": 1}
    real = bus._recv_internal

    def flaky(timeout):
        if fail["left"] and bus._q:
            fail["left"] -= 1
            raise can.CanOperationError("Network is down (simulated)")
        return real(timeout)

    bus._recv_internal = flaky
    cfg = parse_config(
        {"can": [{"interface": "virtual", "channel": "queue"}], "zenoh": {"listen": ["tcp/127.0.0.1:17513"]}}
    )
    with Service(cfg, buses=[bus]) as svc:
        boards, col = _boards_on(bus, 1)
        assert wait_for(lambda: svc.channel_stats[0].errors == 1, timeout=10)
        assert "Network is down" in svc.channel_stats[0].last_error

        def pump():
            bus.put(_frames(boards, col, 2))

        assert wait_for(
            lambda: svc.sessions and all(s.counters.estimates > 10 for s in svc.sessions.values()),
            timeout=10,
            step=pump,
        )


def test_blas_is_limited_to_one_thread_in_the_service():
    import ctypes
    import os

    from solenoid_service.runtime.tuning import limit_blas_threads

    if os.environ.get("OPENBLAS_NUM_THREADS"):
        pytest.skip("OPENBLAS_NUM_THREADS set: the service leaves it alone")
    import scipy.linalg  # noqa: F401 - load scipy's OpenBLAS too

    assert limit_blas_threads(1) >= 1
    with open("/proc/self/maps") as fh:
        libs = {ln.split()[-1] for ln in fh if "openblas" in ln.lower() and ln.rstrip().split()[-1].startswith("/")}
    for path in libs:
        lib = ctypes.CDLL(path)
        get = next(
            (
                getattr(lib, s)
                for s in (
                    "openblas_get_num_threads",
                    "scipy_openblas_get_num_threads",
                    "scipy_openblas_get_num_threads64_",
                )
                if hasattr(lib, s)
            ),
            None,
        )
        if get is not None:
            assert get() == 1, path


def test_segmented_clock_is_only_used_for_newest_sample_reporting(monkeypatch):
    """The direct estimator reports window centres: there the run is split where the mapping moves."""
    made = []
    real_init = SegmentedClock.__init__

    def spy(self, *a, **k):
        made.append(1)
        real_init(self, *a, **k)

    monkeypatch.setattr(ingest_mod.SegmentedClock, "__init__", spy)
    msgs = board_stream(seed=2, n_frames=200, gaps=False, nodes=(1,))
    for est, expect in (("direct", False), ("kalman", True)):
        made.clear()
        cfg = parse_config({"can": [{"interface": "virtual", "channel": "x"}], "estimation": {"force_estimator": est}})
        run(cfg, msgs, lambda i: 100)
        assert bool(made) is expect, est
