"""Cross-process rig: solenoid-sim and solenoid-service as separate processes.

CAN between them is python-can's ``udp_multicast`` (hop limit 0) — only valid
because the whole suite runs inside the private network namespace that
``make test`` creates. Zenoh is loopback TCP with multicast scouting off. Every
process a test starts is stopped by the test, by PID.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import zenoh

from solenoid_protocol import payloads as pl
from solenoid_protocol.zenoh_config import loopback_config

BIN = Path(sys.executable).parent
_next_port = [17600]
_next_group = [40]


def free_port() -> int:
    _next_port[0] += 1
    return _next_port[0]


def new_group() -> str:
    _next_group[0] += 1
    return f"239.74.163.{_next_group[0]}"


#: SCHED_FIFO priority the real-time tests give their processes (below the kernel's own threads).
RT_PRIORITY = 40


def realtime_prefix() -> list[str] | None:
    """``chrt -f RT_PRIORITY`` when this host lets us use SCHED_FIFO, else None.

    A loop that must keep real time on a busy 2-core box (the bilateral e2e) is what a real-time
    host runs at SCHED_FIFO (deploy/README.md, "A real-time host"); the test does the same. The
    probe starts ``chrt`` on ``true``: it fails without root or CAP_SYS_NICE (or without chrt).
    """
    args = ["chrt", "-f", str(RT_PRIORITY)]
    try:
        ok = subprocess.run([*args, "true"], capture_output=True, timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        ok = False
    return args if ok else None


def zcfg(connect: list[str]):
    return loopback_config(connect=connect)


class Proc:
    def __init__(self, args: list[str], log: Path, env: dict | None = None):
        self.args = args
        self.log_path = log
        self._fh = open(log, "w")
        self.p = subprocess.Popen(args, stdout=self._fh, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})})

    @property
    def pid(self) -> int:
        return self.p.pid

    def signal(self, sig=signal.SIGTERM) -> None:
        if self.p.poll() is None:
            self.p.send_signal(sig)

    def wait(self, timeout: float) -> int:
        return self.p.wait(timeout)

    def stop(self, timeout: float = 10.0) -> int | None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        self._fh.close()
        return self.p.returncode

    def output(self) -> str:
        if not self._fh.closed:
            self._fh.flush()
        return self.log_path.read_text()


@dataclass
class Collector:
    """Zenoh subscriber side: estimates, truth, liveliness events."""

    session: zenoh.Session
    states: list = field(default_factory=list)
    truth: list = field(default_factory=list)
    alive: list = field(default_factory=list)
    cond: threading.Condition = field(default_factory=threading.Condition)

    def start(self, prefix="solenoid", truth_prefix="solenoid-truth"):
        self._subs = [
            self.session.declare_subscriber(f"{prefix}/*/state", self._on_state),
            self.session.declare_subscriber(f"{truth_prefix}/*/truth", self._on_truth),
            self.session.liveliness().declare_subscriber(f"{prefix}/*/alive", self._on_alive, history=True),
        ]
        return self

    def _on_state(self, s):
        st = pl.decode_state(s.payload.to_bytes())
        with self.cond:
            self.states.append((time.time_ns(), str(s.key_expr), st))
            self.cond.notify_all()

    def _on_truth(self, s):
        tb = pl.decode_truth(s.payload.to_bytes())
        with self.cond:
            self.truth.append(tb)
            self.cond.notify_all()

    def _on_alive(self, s):
        with self.cond:
            self.alive.append((str(s.key_expr), s.kind))
            self.cond.notify_all()

    def wait(self, pred, timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: pred(self), timeout)

    def truth_arrays(self) -> dict[str, np.ndarray]:
        with self.cond:
            blocks = list(self.truth)
        out = {
            "t_ns": np.concatenate([b.t_ns for b in blocks]),
            "sample_index": np.concatenate(
                [b.sample_index0 + np.arange(len(b.data[pl.TRUTH_FIELDS[0]])) for b in blocks]
            ),
        }
        for f in pl.TRUTH_FIELDS:
            out[f] = np.concatenate([b.data[f] for b in blocks])
        return out

    def state_array(self, since_ns: int = 0):
        with self.cond:
            sts = [s for (rx, _, s) in self.states if rx >= since_ns]
        return np.frombuffer(b"".join(pl.encode_state(s) for s in sts), dtype=pl.STATE_DTYPE)

    def close(self):
        for s in self._subs:
            s.undeclare()


@dataclass
class Rig:
    tmp: Path
    group: str
    sim_port: int
    svc_port: int
    procs: list = field(default_factory=list)

    def start_sim(self, *extra: str, name="sim", prefix: list[str] = ()) -> Proc:
        args = [
            *prefix,
            str(BIN / "solenoid-sim"),
            "-i",
            "udp_multicast",
            "-c",
            self.group,
            "--bus-option",
            "hop_limit=0",
            "--zenoh-listen",
            f"tcp/127.0.0.1:{self.sim_port}",
            "--log-level",
            "WARNING",
            *extra,
        ]
        p = Proc(args, self.tmp / f"{name}.log")
        self.procs.append(p)
        return p

    def service_config(self, **sections) -> Path:
        lines = [
            "[service]",
            'name = "e2e"',
            "[[can]]",
            'interface = "udp_multicast"',
            f'channel = "{self.group}"',
            "[can.options]",
            "hop_limit = 0",
            "[zenoh]",
            f'listen = ["tcp/127.0.0.1:{self.svc_port}"]',
        ]
        for sec, kv in sections.items():
            lines.append(f"[{sec}]")
            for k, v in kv.items():
                lines.append(f"{k} = {json.dumps(v)}")
        path = self.tmp / "service.toml"
        path.write_text("\n".join(lines) + "\n")
        return path

    def start_service(self, config: Path, env: dict | None = None, *extra: str) -> Proc:
        p = Proc([str(BIN / "solenoid-service"), "--config", str(config), *extra], self.tmp / "service.log", env=env)
        self.procs.append(p)
        return p

    def collector(self) -> Collector:
        sess = zenoh.open(zcfg([f"tcp/127.0.0.1:{self.sim_port}", f"tcp/127.0.0.1:{self.svc_port}"]))
        c = Collector(sess).start()
        self._collectors.append(c)
        return c

    def command(self, session, board: str, verb: str, payload: dict):
        replies = list(session.get(pl.cmd_key(board, verb), payload=json.dumps(payload), timeout=2.0))
        assert replies, "no reply to command query"
        r = replies[0]
        return (
            (True, json.loads(r.ok.payload.to_bytes()))
            if r.ok is not None
            else (False, json.loads(r.err.payload.to_bytes()))
        )

    def logs(self) -> str:
        return "\n".join(f"--- {p.log_path.name}\n{p.output()[-3000:]}" for p in self.procs)


@pytest.fixture
def rig(tmp_path):
    r = Rig(tmp_path, new_group(), free_port(), free_port())
    r._collectors = []
    yield r
    for c in r._collectors:
        c.close()
        c.session.close()
    for p in reversed(r.procs):
        p.stop()


def truth_at(tr: dict, t_ns: np.ndarray, field: str) -> np.ndarray:
    t0 = tr["t_ns"][0]
    return np.interp((t_ns - t0) / 1e9, (tr["t_ns"] - t0) / 1e9, tr[field])
