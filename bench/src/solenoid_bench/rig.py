"""The cross-process rig: simulator and service as separate processes, the bench as subscriber.

Adapted from ``tests/e2e/conftest.py`` (copied, not imported: the bench never imports tests).
CAN between the processes is python-can's ``udp_multicast`` with hop limit 0, which is only
acceptable inside the private network namespace that ``tools/in-netns`` creates (``make bench``
runs the whole bench there); :func:`require_private_netns` refuses to start otherwise.

The bench reads the services as a controller does, through ``solenoid_client`` (:class:`Hub`).
Zenoh topology: the bench is the hub. Its session *listens* on one explicit
``tcp/127.0.0.1`` port with multicast scouting off; every simulator (``--zenoh-connect``) and
every service (``[zenoh] connect``, nothing listened on) connects to it. A simulator can then be
restarted (a new scenario, a new frequency) while the services and the hub keep running: the new
process simply connects again, and the services see a board reset (new ``boot_id``).

This is the only module of the bench that knows python-can backends and Zenoh configuration.
Every process started here is stopped here, by PID (SIGTERM, then SIGKILL after a timeout).
"""

from __future__ import annotations

import contextlib
import gc
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import solenoid_client as sc
from solenoid_protocol import DecodeError
from solenoid_protocol import payloads as pl
from solenoid_protocol.zenoh_config import loopback_config

BIN = Path(sys.executable).parent
HUB_PORT_BASE = 18700  # the tests use 176xx; a separate range avoids any overlap
GROUP_PREFIX = "239.74.164."  # udp_multicast "buses" (the tests use 239.74.163.x)
UDP_PORT_BASE = 43300  # python-can's udp_multicast default is 43113


@dataclass(frozen=True)
class BusAddr:
    """One udp_multicast "bus": a group *and* a UDP port.

    python-can's udp_multicast binds its socket to ``("", port)`` and Linux delivers every
    group joined on the host to every socket bound to that port (``IP_MULTICAST_ALL``), so
    buses that share the default port are not separate at all. A port per bus keeps them apart.
    """

    group: str
    port: int

    @classmethod
    def number(cls, k: int) -> BusAddr:
        return cls(f"{GROUP_PREFIX}{k}", UDP_PORT_BASE + k)

    def __str__(self) -> str:
        return f"{self.group}:{self.port}"


def require_private_netns() -> None:
    """Refuse to run udp_multicast unless only loopback exists (the in-netns namespace).

    ``tools/in-netns`` creates a namespace whose only interface is ``lo``; on a normal host
    there is at least one more. ``socket.if_nameindex()`` asks the kernel about the current
    namespace (``/sys/class/net`` would show the namespace sysfs was mounted in).
    """
    import socket

    try:
        ifaces = sorted(name for _, name in socket.if_nameindex())
    except OSError:  # cannot tell, so refuse
        ifaces = ["unknown"]
    if ifaces != ["lo"]:
        raise RuntimeError(
            "the end-to-end benchmarks use udp_multicast CAN and must run in a private network namespace "
            f"(interfaces here: {', '.join(ifaces)}); run them as `make bench` or "
            "`tools/in-netns .venv/bin/solenoid-bench ...`"
        )


_NICE_OK: dict[int, bool] = {}


def _nice_prefix(nice: int) -> list[str]:
    """``nice -n N`` if this process may start children ``N`` below (or above) its own niceness
    (raising a priority needs CAP_SYS_NICE), else nothing; checked once per value."""
    if nice == 0:
        return []
    if nice not in _NICE_OK:
        try:
            # `nice` alone prints the niceness it runs at: ours plus N (clamped to -20..19) only
            # where raising it was allowed
            want = max(-20, min(19, os.nice(0) + nice))
            r = subprocess.run(["nice", "-n", str(nice), "nice"], capture_output=True, text=True, timeout=10)
            ok = r.returncode == 0 and r.stdout.strip() == str(want)
        except (OSError, subprocess.SubprocessError):
            ok = False
        _NICE_OK[nice] = ok
        if not ok:
            print(f"bench: cannot start processes at nice {nice} here (CAP_SYS_NICE); at the normal priority")
    return ["nice", "-n", str(nice)] if _NICE_OK[nice] else []


@contextlib.contextmanager
def gc_paused():
    """No cyclic garbage collection in this process while held (the hub records thousands of
    estimates a second). Its full collections scan every tracked object, and with numba and scipy
    imported (solenoid-bench's calibration rows import the service's estimation) the hub's ~100k
    objects plus a run's records made 85-120 ms pauses of its Zenoh callbacks, which read as the
    simulator's truth arriving late and invalidated most ``bilateral`` runs. Reference counting
    still frees everything acyclic; one collection runs on exit."""
    was = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was:
            gc.enable()
        gc.collect()


class Proc:
    """A child process with its output in a log file; stopped by PID."""

    def __init__(self, args: list[str], log: Path, env: dict | None = None, name: str = ""):
        self.args = args
        self.name = name or Path(args[0]).name
        self.log_path = log
        self._fh = open(log, "w")
        self.started_ns = time.time_ns()
        self.p = subprocess.Popen(args, stdout=self._fh, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})})

    @property
    def pid(self) -> int:
        return self.p.pid

    def alive(self) -> bool:
        return self.p.poll() is None

    def stop(self, timeout: float = 10.0) -> int | None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        if not self._fh.closed:
            self._fh.close()
        return self.p.returncode

    def output(self, tail: int = 3000) -> str:
        if not self._fh.closed:
            self._fh.flush()
        try:
            return self.log_path.read_text()[-tail:]
        except OSError:
            return ""


def _state_row(s: pl.State) -> tuple:
    """One typed STATE as a row of :data:`STATE_DTYPE <solenoid_protocol.payloads.STATE_DTYPE>`."""
    return (
        pl.STATE_VERSION,
        0,
        s.flags,
        s.seq,
        s.t_ns,
        s.sample_index,
        s.position_m,
        s.velocity_m_s,
        s.force_ext_n,
        s.force_mag_n,
        s.inductance_h,
        s.resistance_ohm,
        s.temperature_c,
        s.current_dc_a,
        s.voltage_dc_v,
        0,
    )


class Hub:
    """The bench's Zenoh session: a controller's view of the services (through ``solenoid_client``),
    plus the simulator's TRUTH, recorded as they arrive.

    STATE, board discovery, INFO and commands go through :mod:`solenoid_client`, exactly as a
    controller of the project's users gets them: one :class:`solenoid_client.Client` per service
    prefix on the hub's one session, one board handle per board the bench follows. A board is
    followed from the moment the bench first asks about it (``alive``, ``count``, ``states``...), or
    from the start when given in ``follow``; following only those keeps the subscriber light at
    scale. Each STATE callback stores the typed state and its arrival time (``time.time_ns()`` as
    the client hands it over, the instant a controller could act on it); the arrays are built in
    bulk afterwards. TRUTH is the simulator's, not part of the service's contract, and is read raw.
    """

    def __init__(self, port: int, follow: Iterable[tuple[str, str]] = (), truth: bool = True):
        import zenoh

        self.port = port
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.session = zenoh.open(loopback_config(listen=[self.endpoint]))
        self._lock = threading.Lock()
        self._clients: dict[str, sc.Client] = {}
        self._boards: dict[tuple[str, str], sc.Board] = {}
        self._subscriptions: list[sc.Subscription] = []
        self._states: dict[tuple[str, str], list[tuple[int, pl.State]]] = {}
        self._truth: dict[str, list] = {}
        self._truth_rx: dict[str, list] = {}
        self._subs = []
        if truth:
            self._subs.append(self.session.declare_subscriber(f"{pl.DEFAULT_TRUTH_PREFIX}/*/truth", self._on_truth))
        for prefix, board in follow:
            self.board(prefix, board)

    # ------------------------------------------------------------- the client side
    def client(self, prefix: str) -> sc.Client:
        """The :class:`solenoid_client.Client` of service prefix ``prefix`` (on the hub's session)."""
        with self._lock:
            c = self._clients.get(prefix)
        if c is None:
            c = sc.Client(session=self.session, prefix=prefix)
            with self._lock:
                c = self._clients.setdefault(prefix, c)
        return c

    def board(self, prefix: str, board: str) -> sc.Board:
        """The handle of ``board`` under ``prefix``; its STATE is recorded from the first call on."""
        key = (prefix, board)
        with self._lock:
            b = self._boards.get(key)
        if b is not None:
            return b
        b = self.client(prefix).board(board)
        rows: list[tuple[int, pl.State]] = []

        def record(state: pl.State) -> None:
            rows.append((time.time_ns(), state))  # list.append is atomic: no lock on the hot path

        with self._lock:
            if key in self._boards:  # another thread was first
                return self._boards[key]
            self._states[key] = rows
            self._boards[key] = b
            self._subscriptions.append(b.on_state(record))
        return b

    # ------------------------------------------------------------- callbacks (Zenoh threads)
    def _on_truth(self, s) -> None:
        now = time.time_ns()
        board = str(s.key_expr).split("/")[-2]
        data = s.payload.to_bytes()
        with self._lock:
            self._truth.setdefault(board, []).append(data)
            self._truth_rx.setdefault(board, []).append(now)

    # ------------------------------------------------------------- reading
    def clear(self) -> None:
        with self._lock:
            for rows in self._states.values():
                rows.clear()
            self._truth.clear()
            self._truth_rx.clear()

    def truth_lag_s(self, board: str, since_ns: int = 0) -> float:
        """Largest delay between a truth block's last instant and its arrival: how far the
        simulator fell behind the wall clock (plus transport), since ``since_ns``."""
        with self._lock:
            raw = list(zip(self._truth.get(board, ()), self._truth_rx.get(board, ())))
        lag = 0.0
        for data, rx in raw:
            b = pl.decode_truth(data)
            if b.t0_ns >= since_ns:
                lag = max(lag, (rx - int(b.t_ns[-1])) / 1e9)
        return lag

    def alive(self, prefix: str, board: str) -> bool:
        """The board's liveliness token is present (the client's discovery)."""
        return self.board(prefix, board).online

    def _rows(self, prefix: str, board: str) -> list[tuple[int, pl.State]]:
        self.board(prefix, board)
        with self._lock:
            return self._states[(prefix, board)]

    def count(self, prefix: str, board: str) -> int:
        return len(self._rows(prefix, board))

    def last_t_ns(self, prefix: str, board: str) -> int:
        """The instant (t_ns) the newest estimate of ``board`` describes (0: none yet)."""
        rows = self._rows(prefix, board)
        return rows[-1][1].t_ns if rows else 0

    def last_rx_ns(self, prefix: str, board: str) -> int:
        """Arrival time of the newest estimate of ``board`` (0: none yet)."""
        rows = self._rows(prefix, board)
        return rows[-1][0] if rows else 0

    def states(self, prefix: str, board: str, since_ns: int = 0) -> np.ndarray:
        """Estimates received since ``since_ns``: STATE_DTYPE fields plus ``rx_ns`` (arrival)."""
        rows = [r for r in list(self._rows(prefix, board)) if r[0] >= since_ns]
        dtype = np.dtype(pl.STATE_DTYPE.descr + [("rx_ns", "<i8")])
        return np.array([(*_state_row(s), t) for t, s in rows], dtype=dtype)

    def truth(self, board: str, since_ns: int = 0) -> dict[str, np.ndarray]:
        """Ground truth of ``board``: ``t_ns``, ``sample_index`` and the TRUTH v1 fields."""
        with self._lock:
            raw = list(self._truth.get(board, ()))
        blocks = [pl.decode_truth(d) for d in raw]
        blocks = [b for b in blocks if b.t0_ns >= since_ns]
        if not blocks:
            return {
                "t_ns": np.zeros(0, np.int64),
                "sample_index": np.zeros(0, np.int64),
                **{f: np.zeros(0) for f in pl.TRUTH_FIELDS},
            }
        out = {
            "t_ns": np.concatenate([b.t_ns for b in blocks]),
            "sample_index": np.concatenate(
                [b.sample_index0 + np.arange(len(b.data[pl.TRUTH_FIELDS[0]])) for b in blocks]
            ).astype(np.int64),
        }
        for f in pl.TRUTH_FIELDS:
            out[f] = np.concatenate([b.data[f] for b in blocks])
        order = np.argsort(out["t_ns"], kind="stable")
        return {k: v[order] for k, v in out.items()}

    def truth_last_ns(self, board: str) -> int:
        with self._lock:
            raw = self._truth.get(board)
            last = raw[-1] if raw else None
        if last is None:
            return 0
        b = pl.decode_truth(last)
        return int(b.t_ns[-1])

    def truth_tail(self, board: str, since_ns: int, n: int, field: str = "current_a") -> np.ndarray | None:
        """The last ``n`` truth samples of ``field`` if they all lie after ``since_ns``, else None."""
        with self._lock:
            raw = self._truth.get(board)
            last = raw[-1] if raw else None
        if last is None:
            return None
        b = pl.decode_truth(last)
        t = b.t_ns
        keep = t >= since_ns
        if keep.sum() < min(n, t.size):
            return None
        return b.data[field][keep][-n:]

    def wait(self, pred, timeout_s: float, poll_s: float = 0.05) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if pred():
                return True
            time.sleep(poll_s)
        return bool(pred())

    # ------------------------------------------------------------- queries
    def command(self, prefix: str, board: str, verb: str, payload: dict, timeout_s: float = 2.0) -> tuple[bool, dict]:
        """A controller command through the service, by the client: (accepted, the service's reply).

        A refusal is ``(False, reply)`` with the service's ``error`` in it; no service answering is
        ``(False, {"error": ...})``: the bench's runs decide whether to try again.
        """
        try:
            reply = self.board(prefix, board).command(verb, payload, timeout_s=timeout_s)
        except sc.CommandRejected as err:
            return False, dict(err.reply) or {"error": err.reason}
        except sc.ClientError as err:  # no service answered (a Zenoh-level timeout, say)
            return False, {"error": str(err)}
        return True, dict(reply.raw) if reply is not None else {}

    def info(self, prefix: str, board: str, timeout_s: float = 2.0) -> sc.BoardInfo | None:
        """The service's record of ``board`` (INFO, calibration in use, config), or None."""
        try:
            return self.board(prefix, board).info(timeout_s)
        except sc.ClientError:
            return None
        except DecodeError:  # a reply that is not the record PROTOCOL.md describes
            return None

    def latest_json(self, key: str, timeout_s: float = 3.0) -> dict | None:
        """Wait for the next JSON sample on ``key`` (the service's health record, which the client
        library does not carry: a controller has no use for it)."""
        got: list = []
        ev = threading.Event()

        def cb(s):
            if not got:
                got.append(json.loads(s.payload.to_bytes()))
                ev.set()

        sub = self.session.declare_subscriber(key, cb)
        try:
            ev.wait(timeout_s)
        finally:
            sub.undeclare()
        return got[0] if got else None

    def close(self) -> None:
        for s in self._subscriptions:
            s.close()
        for c in list(self._clients.values()):
            c.close()  # borrowed session: the client leaves it open
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # closing anyway
                pass
        self.session.close()


@dataclass
class ServiceSpec:
    """One service instance: a name, its Zenoh prefix, estimation settings, CAN buses, boards."""

    name: str
    prefix: str
    buses: Sequence[BusAddr]
    estimation: dict = field(default_factory=dict)
    boards: Sequence[dict] = ()  # [[board]] tables, e.g. {"serial": 100001, "calibration_file": ...}


@dataclass
class Rig:
    """Starts and stops processes; owns the hub. Use as a context manager."""

    workdir: Path
    hub_port: int = HUB_PORT_BASE
    procs: list = field(default_factory=list)
    board_watchdog_ms: int = 3000
    follow: Sequence[tuple[str, str]] = ()  # (prefix, board) the hub records from the start
    _hub: Hub | None = field(default=None, init=False, repr=False)

    @property
    def hub(self) -> Hub:
        """The hub, which exists while the rig is entered (``with Rig(...) as rig``)."""
        if self._hub is None:
            raise RuntimeError("the rig's hub exists only inside `with Rig(...)`")
        return self._hub

    def __enter__(self) -> Rig:
        require_private_netns()
        self.workdir.mkdir(parents=True, exist_ok=True)
        self._hub = Hub(self.hub_port, follow=self.follow)
        return self

    def __exit__(self, *exc) -> None:
        self.stop_all()
        if self._hub is not None:
            self._hub.close()
            self._hub = None

    # ------------------------------------------------------------------ processes
    def start_sim(
        self,
        bus: BusAddr,
        *extra: str,
        nodes: Sequence[int] = (1,),
        serial_base: int = 100000,
        name: str = "sim",
        truth: bool = True,
        nice: int = 0,
    ) -> Proc:
        """``nice`` < 0: the simulator that much above the bench's scheduling priority (the boards'
        hardware, which has CPUs of its own, must keep real time beside the software under test),
        where the bench may raise a priority (CAP_SYS_NICE); else at the bench's, said once."""
        args = [
            *_nice_prefix(nice),
            str(BIN / "solenoid-sim"),
            "-i",
            "udp_multicast",
            "-c",
            bus.group,
            "--bus-option",
            "hop_limit=0",
            "--bus-option",
            f"port={bus.port}",
            "--nodes",
            ",".join(str(n) for n in nodes),
            "--serial-base",
            str(serial_base),
            "--zenoh-connect",
            self.hub.endpoint,
            "--log-level",
            "WARNING",
        ]
        if not truth:
            args.append("--no-truth")
        args.extend(extra)
        p = Proc(args, self.workdir / f"{name}.log", name=name)
        self.procs.append(p)
        return p

    def service_config(self, spec: ServiceSpec) -> Path:
        lines = [
            "[service]",
            f"name = {json.dumps(spec.name)}",
            f"prefix = {json.dumps(spec.prefix)}",
            'log_level = "warning"',
        ]
        for b in spec.buses:
            lines += can_table(b)
        lines += [
            "[zenoh]",
            "listen = []",
            f"connect = [{json.dumps(self.hub.endpoint)}]",
            "multicast_scouting = false",
        ]
        if spec.estimation:
            lines.append("[estimation]")
            lines += [f"{k} = {json.dumps(v)}" for k, v in spec.estimation.items()]
        # The bench is a controller that commands once per run; keep the boards alive regardless.
        # The board watchdog is set well above the default 500 ms: on a shared, loaded 2-core
        # machine a process can be descheduled for longer than that without anything being wrong.
        lines += ["[keepalive]", 'mode = "always"', f"board_watchdog_ms = {self.board_watchdog_ms}"]
        for board in spec.boards:
            lines.append("[[board]]")
            lines += [f"{k} = {json.dumps(v)}" for k, v in board.items()]
        path = self.workdir / f"{spec.name}.toml"
        path.write_text("\n".join(lines) + "\n")
        return path

    def start_service(self, spec: ServiceSpec) -> Proc:
        cfg = self.service_config(spec)
        p = Proc(
            [str(BIN / "solenoid-service"), "--config", str(cfg)], self.workdir / f"{spec.name}.log", name=spec.name
        )
        self.procs.append(p)
        return p

    def stop(self, p: Proc, timeout: float = 10.0) -> None:
        p.stop(timeout)
        if p in self.procs:
            self.procs.remove(p)

    def stop_all(self) -> None:
        for p in reversed(list(self.procs)):
            p.stop()
        self.procs.clear()

    def logs(self) -> str:
        return "\n".join(f"--- {p.name} (pid {p.pid})\n{p.output()}" for p in self.procs)


def can_table(bus: BusAddr) -> list[str]:
    """The ``[[can]]`` table of a service config for one bus."""
    return [
        "[[can]]",
        'interface = "udp_multicast"',
        f"channel = {json.dumps(bus.group)}",
        "[can.options]",
        "hop_limit = 0",
        f"port = {bus.port}",
    ]


class CanSniffer:
    """A passive listener on one udp_multicast group: raw SAMPLES of one node, as a real candump would.

    Used to measure the stream's own noise (for the Cramér-Rao bound) and the sender's pacing
    (each frame's receive time, stamped by the kernel); it never sends.
    """

    def __init__(self, bus: BusAddr):
        import can

        self._bus = can.Bus(interface="udp_multicast", channel=bus.group, port=bus.port, hop_limit=0, fd=True)
        # (arbitration id, data, kernel receive time in ns on the host's CLOCK_REALTIME)
        self._frames: list[tuple[int, bytes, int]] = []
        self.error = ""
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True, name="sniffer")
        self._t.start()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                m = self._bus.recv(0.1)
                if m is not None and not m.is_error_frame:
                    self._frames.append((m.arbitration_id, bytes(m.data), int(round(m.timestamp * 1e9))))
        except Exception as err:  # reported with the (missing) frames, not lost in a thread
            self.error = f"{type(err).__name__}: {err}"

    def frames(self) -> list[tuple[int, bytes]]:
        return [(a, d) for a, d, _ in list(self._frames)]

    def timed_frames(self) -> list[tuple[int, bytes, int]]:
        """The frames with the instant each reached the bus (kernel receive time, ns)."""
        return list(self._frames)

    def clear(self) -> None:
        self._frames = []

    def close(self) -> None:
        self._stop.set()
        self._t.join(2.0)
        self._bus.shutdown()
