"""Record/replay: a recording replays to exactly the estimates the live run published."""

import dataclasses
import signal
import subprocess
import sys
import threading
import time

import can
import numpy as np
import pytest

from solenoid_protocol import payloads as pl
from solenoid_service.config import parse_config
from solenoid_service.runtime.service import Service
from solenoid_service.tools.replay import replay_file, write_estimates

from .fakeboard import FakeBoard
from .test_service_fakeboard import wait_for

EXIT_BOUND_S = 60.0
FIELDS = [f for f in pl.STATE_DTYPE.names if not f.startswith("reserved")]


def live_run(tmp_path, suffix, port):
    chan = f"rec-{suffix}-{port}"
    board_bus = can.Bus(interface="virtual", channel=chan, receive_own_messages=False)
    svc_bus = can.Bus(interface="virtual", channel=chan, receive_own_messages=False)
    rec = tmp_path / f"live{suffix}"
    cfg = parse_config(
        {
            "can": [{"interface": "virtual", "channel": chan}],
            "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"]},
            "service": {"record": str(rec)},
        }
    )
    live = []
    svc = Service(cfg, buses=[svc_bus], on_states=lambda sess, states: live.extend(states))
    svc.start()
    board = FakeBoard(board_bus, x_m=0.0025)
    try:
        board.status()
        assert wait_for(lambda: svc.sessions and next(iter(svc.sessions.values())).ready, step=board.poll)
        for k in range(12):
            board.status()
            board.frames(10, skip=3 if k == 6 else 0)  # a gap in the middle, for good measure
            board.poll()
        assert wait_for(lambda: len(live) >= 100)
        # wait until the service has drained everything the board sent (the counter stops moving)
        last = -1
        while len(live) != last:
            last = len(live)
            wait_for(lambda: False, timeout=0.2)
    finally:
        svc.stop()
        board_bus.shutdown()
        svc_bus.shutdown()
    return cfg, rec, np.frombuffer(b"".join(pl.encode_state(s) for s in live), dtype=pl.STATE_DTYPE)


@pytest.mark.slow
@pytest.mark.parametrize("suffix,port", [(".blf", 17471), (".asc", 17472), (".log", 17473)])
def test_replay_equals_live(tmp_path, suffix, port):
    cfg, rec, live = live_run(tmp_path, suffix, port)
    assert rec.exists() and rec.stat().st_size > 0
    replayed = replay_file(dataclasses.replace(cfg, record=None), rec)
    assert list(replayed) == ["sn4242"]
    rep = replayed["sn4242"]
    assert rep.size == live.size
    for f in FIELDS:
        if f == "t_ns" and suffix == ".asc":
            # ASC stores times relative to a header date kept to the millisecond, and the relative
            # times are float differences: the time base moves by a constant and arrival
            # times by a microsecond, which can move the min-delay mapping by a few; every other
            # field is identical.
            assert np.max(np.abs(np.diff(rep[f]) - np.diff(live[f]))) <= 10_000
            # (python-can's ASC writer dates the file when the logger opens, not at the first frame,
            # so the base can sit up to the service's start-up time away)
            assert abs(int(rep[f][0]) - int(live[f][0])) < 5_000_000_000
            continue
        np.testing.assert_array_equal(rep[f], live[f], err_msg=f)
    files = write_estimates(replayed, tmp_path / "est.npz")
    assert files[1].suffix == ".png" and files[1].stat().st_size > 5000
    with np.load(files[0]) as z:
        np.testing.assert_array_equal(z["sn4242/position_m"], live["position_m"])
    csv = write_estimates(replayed, tmp_path / "est.csv")[0].read_text().splitlines()
    assert csv[0].startswith("board,flags") and len(csv) == live.size + 1


def wait_until(pred, timeout_s: float, step=None) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if step is not None:
            step()
        if pred():
            return True
        time.sleep(0.01)
    return pred()


@pytest.mark.slow
def test_can_logger_recording_replays(tmp_path):
    """A log written by python-can's own `can.logger` (udp_multicast inside the test netns)."""
    log = tmp_path / "candump.log"
    group = "239.74.163.21"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "can.logger",
            "-i",
            "udp_multicast",
            "-c",
            group,
            "--fd",
            "-f",
            str(log),
            "--bus-kwargs",
            "hop_limit=0",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    # Read can.logger's output to the end in the background: a pipe nobody reads fills up, and a
    # logger blocked writing to it never gets to its SIGINT handling.
    output: list[str] = []
    connected = threading.Event()

    def drain() -> None:
        for text_line in proc.stdout:
            output.append(text_line)
            if "Connected" in text_line:
                connected.set()
        connected.set()

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    try:
        # can.logger prints "Connected to ..." once its bus is open
        assert connected.wait(EXIT_BOUND_S) and any("Connected" in t for t in output), "".join(output)
        bus = can.Bus(interface="udp_multicast", channel=group, fd=True, hop_limit=0)
        board = FakeBoard(bus, x_m=0.002)
        board.status()
        board.info()
        for _ in range(8):
            board.status()
            board.frames(10)
        n_sent = 1 + 3 + 8 * 11  # status, 3 INFO pages, 8 x (status + 10 SAMPLES)
        # can.logger drops what it has not read when SIGINT arrives, and writes through a file
        # buffer: pad with heartbeats until the file holds more complete lines than the frames that
        # matter (one datagram stream, read and written in order), however slow the box is.
        assert wait_until(
            lambda: log.exists() and log.read_text().count("\n") >= n_sent, EXIT_BOUND_S, step=board.status
        ), "can.logger wrote too few frames"
        bus.shutdown()
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=EXIT_BOUND_S)  # a loaded 2-core box: wait for the exit, generously
        except subprocess.TimeoutExpired:
            # can.logger's own exit is not what this test is about: the lines it wrote are in the
            # file (checked above, read back from disk), and the replay below is the assertion.
            print("can.logger ignored SIGINT for", EXIT_BOUND_S, "s:", "".join(output)[-500:])
            proc.kill()
            proc.wait(10)
    cfg = parse_config({"can": [{"interface": "udp_multicast", "channel": group}]})
    out = replay_file(cfg, log)
    est = out["sn4242"]
    v = (est["flags"] & 1).astype(bool)
    assert est.size > 50 and v.sum() > 30
    assert abs(np.mean(est["position_m"][v]) - 0.002) < 20e-6  # 12-bit codes, no dither: a few µm
