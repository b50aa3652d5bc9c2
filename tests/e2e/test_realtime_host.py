"""``[realtime]``: the real service process honours CPU affinity, scheduling policy and memory locking.

Run as ``solenoid-service`` itself (a subprocess), then every one of its threads - Python's, python-can's
and Zenoh's - is read back from the kernel. SCHED_BATCH needs no privilege, so the policy part runs
anywhere; SCHED_FIFO is checked where this machine allows it and otherwise must be refused with a
one-line reason and exit code 2, never silently ignored.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from .conftest import free_port

pytestmark = pytest.mark.slow  # four service processes started and stopped

SERVICE = Path(sys.executable).with_name("solenoid-service")
START_BOUND_S = 90.0  # a loaded 2-core box: numba, Zenoh and python-can imports take a while


def _config(tmp_path: Path, realtime: str) -> Path:
    cfg = tmp_path / "service.toml"
    cfg.write_text(f"""
[[can]]
interface = "virtual"
channel = "rt-{os.getpid()}"

[zenoh]
listen = ["tcp/127.0.0.1:{free_port()}"]

[realtime]
{realtime}
""")
    return cfg


def _start(tmp_path: Path, realtime: str) -> tuple[subprocess.Popen, Path]:
    log = tmp_path / "service.log"
    f = log.open("w")
    proc = subprocess.Popen([str(SERVICE), "--config", str(_config(tmp_path, realtime))], stdout=f, stderr=f)
    f.close()
    return proc, log


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _wait_started(proc: subprocess.Popen, log: Path) -> None:
    deadline = time.monotonic() + START_BOUND_S
    while "started" not in log.read_text():
        assert proc.poll() is None, f"service exited {proc.returncode}: {log.read_text()[-2000:]}"
        assert time.monotonic() < deadline, f"no start within {START_BOUND_S} s: {log.read_text()[-2000:]}"
        time.sleep(0.1)


def _threads(pid: int) -> list[int]:
    return [int(t) for t in os.listdir(f"/proc/{pid}/task")]


def _name(pid: int, tid: int) -> str:
    try:
        return Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip()
    except OSError:
        return "?"


def _vm_locked_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmLck:"):
            return int(line.split()[1])
    raise AssertionError("no VmLck in /proc status")


def test_affinity_policy_and_locking_reach_every_thread(tmp_path):
    cpu = min(os.sched_getaffinity(0))
    proc, log = _start(tmp_path, f'cpu_affinity = [{cpu}]\nscheduling_policy = "batch"\nlock_memory = true')
    try:
        _wait_started(proc, log)
        tids = _threads(proc.pid)
        assert len(tids) >= 4, tids  # ingest, commands, housekeeping, Zenoh's runtime ...
        for tid in tids:
            who = f"thread {tid} ({_name(proc.pid, tid)})"
            assert os.sched_getaffinity(tid) == {cpu}, f"{who}: {os.sched_getaffinity(tid)}"
            assert os.sched_getscheduler(tid) & 0xFF == os.SCHED_BATCH, f"{who} policy"
        try:
            locked = _vm_locked_kib(proc.pid)
        except AssertionError:
            pytest.skip("this kernel does not report VmLck")
        assert locked > 10_000, f"only {locked} KiB locked"
        assert "realtime: CPUs" in log.read_text()
    finally:
        _stop(proc)


def test_default_changes_nothing(tmp_path):
    proc, log = _start(tmp_path, "")
    try:
        _wait_started(proc, log)
        assert os.sched_getscheduler(proc.pid) == os.sched_getscheduler(0)
        assert os.sched_getaffinity(proc.pid) == os.sched_getaffinity(0)
        assert _vm_locked_kib(proc.pid) < 1024  # a library may lock a page or two (12 KiB seen), not the heap
        assert "realtime:" not in log.read_text()
    finally:
        _stop(proc)


def test_fifo_is_applied_or_refused_with_a_reason(tmp_path):
    proc, log = _start(tmp_path, 'scheduling_policy = "fifo"\nscheduling_priority = 10')
    try:
        deadline = time.monotonic() + START_BOUND_S
        while "started" not in log.read_text() and proc.poll() is None:
            assert time.monotonic() < deadline, log.read_text()[-2000:]
            time.sleep(0.1)
        if proc.poll() is not None:
            text = log.read_text().strip()
            assert proc.returncode == 2, text
            assert "realtime.scheduling_policy" in text and "CAP_SYS_NICE" in text, text
            assert "Traceback" not in text, text
        else:
            for tid in _threads(proc.pid):
                assert os.sched_getscheduler(tid) & 0xFF == os.SCHED_FIFO, f"thread {tid} ({_name(proc.pid, tid)})"
                assert os.sched_getparam(tid).sched_priority == 10
    finally:
        _stop(proc)


def test_an_unavailable_cpu_is_refused(tmp_path):
    proc, log = _start(tmp_path, f"cpu_affinity = [{max(os.sched_getaffinity(0)) + 64}]")
    try:
        assert proc.wait(timeout=START_BOUND_S) == 2
        text = log.read_text()
        assert "realtime.cpu_affinity" in text and "not available" in text and "Traceback" not in text, text
    finally:
        _stop(proc)
