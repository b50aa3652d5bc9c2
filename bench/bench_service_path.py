#!/usr/bin/env python3
"""The service's own cost per board, without simulators competing for the CPU.

``solenoid-bench --rows scale`` runs one simulator process per bus; on a small machine the
simulators (about half a core per four boards) take the CPU the service needs, so beyond a few
boards that row measures the machine rather than the service. This script replaces the
simulators by a *player*: one light process that sends pre-encoded protocol v1 frames (INFO,
STATUS at 10 Hz, SAMPLES at 1000 frames/s per board) on the udp_multicast buses at the boards'
real-time rate, in the same per-bus bursts the simulator sends (one burst per simulator tick).
The SAMPLES content is a steady-state stream the simulator itself produced (``--ideal``, DC
current 0.08 A), looped on whole carrier cycles, so the service's pipeline sees realistic data.

One ``solenoid-service`` process (the real command, or ``--service-cmd``) listens on four buses;
boards are added step by step (``--boards 1,4,8,12,16``) without restarting it. Per step it
reports the service's CPU (user+sys, by PID), CPU per board, lost frames and estimate rate from
the service's health record, and the end-to-end latency (described instant -> arrival at a Zenoh
subscriber) of one board's estimates; and, from the same record (PROTOCOL.md section 6, "Health"),
liveliness changes per minute, the share of the step the service called itself ``overloaded``,
its largest ingest lag and the socket drops. ``--threads`` adds CPU per OS thread of the service.

udp_multicast with hop limit 0 inside ``tools/in-netns`` only:

    tools/in-netns .venv/bin/python bench/bench_service_path.py --boards 1,4,16 --dwell 10

It prints and (``--output``) writes JSON; it asserts nothing and keeps no fixed figures.

``--breakdown`` measures one board's STATE latency stage by stage instead: the service runs as a
child process of this script (``--serve-traced``: the service as ``solenoid-service`` runs it, with
its ingest trace on), the player sends one board, and the hub (``solenoid_client``) receives; the
three records are joined on the sample index. The player and the hub share this process, as in
the steps. The same run measures how late the player's and a real ``solenoid-sim``'s SAMPLES
frames reach the bus against their ideal schedule (a passive listener), so a reader can tell
whether the sender or the service limits:

    tools/in-netns .venv/bin/python bench/bench_service_path.py --breakdown \
        --output bench/results/latency_breakdown.json

The played frames start at sample index 10 modulo 20 (``--frame-phase``): mid-cycle, as a
board's frames do after its stream started at an arbitrary instant.

``--busy 2`` runs two busy-loop processes meanwhile (the loaded row) and ``--realtime fifo:50``
runs the service, the player and the hub at that real-time policy, which is what that row needs.

``--budget`` gives one board's CPU per frame by stage instead, each measured in this process: the
udp_multicast receive and its parts (the select wake-up, the system call, msgpack, which SocketCAN
does not have, ``can.Message``), the frame path (frame ids, decode, tracking and clock, the
compiled chain, the records) and the publication (encode, Zenoh put on the calling thread and on
Zenoh's own threads, to a subscriber in another process).

``--before REV`` runs the service as it was at git revision ``REV`` too (its ``service/src``, on
``PYTHONPATH``, with this tree's built extension when ``_chain.c`` is the same), first, in the same
run: the steps, the in-process replay and the breakdown compare before and after.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import socket
import struct
import sys
import threading
import time
from pathlib import Path

import numpy as np
import psutil

from solenoid_bench.analysis import percentiles
from solenoid_bench.rig import BIN, BusAddr, Proc, Rig, ServiceSpec, require_private_netns
from solenoid_protocol import MessageType, codec
from solenoid_protocol import payloads as pl
from solenoid_protocol.codec import BoardState, DriveMode

PREFIX = "bench-svcpath"
SERVICE = "svc-path"
BOARDS_PER_BUS = 4
SERIAL_BASE = 300000
GROUPS = [BusAddr.number(40 + k) for k in range(4)]
HUB_PORT = 18790
FS = 20000
SPF = codec.SAMPLES_PER_FRAME


# ---------------------------------------------------------------------------------- template
@dataclasses.dataclass
class Template:
    info: list  # InfoIdentity, InfoScaling, InfoCalibration of the recorded board
    status: codec.Status
    v_codes: np.ndarray  # (frames, 20): steady-state stream, whole carrier cycles per frame
    i_codes: np.ndarray
    index_residue: int  # first sample index mod 20: the carrier phase is locked to the index


def make_template(seconds: float = 3.0, keep_s: float = 1.0) -> Template:
    """Run one simulated board (ideal, 0.08 A) as fast as possible on a virtual bus; keep its
    INFO record, a STATUS and the last ``keep_s`` of SAMPLES."""
    import can

    from solenoid_sim.plant import Nonidealities
    from solenoid_sim.runner import BoardConfig, SimRunner

    chan = f"svcpath-template-{os.getpid()}"
    tx = can.Bus(interface="virtual", channel=chan, receive_own_messages=False)
    rx = can.Bus(interface="virtual", channel=chan, receive_own_messages=False)
    cfg = BoardConfig(
        node_id=1,
        nonideal=Nonidealities.all_off(),
        autostream=True,
        watchdog_timeout_ms=0,
        initial_drive=(int(DriveMode.CURRENT), 0.08),
    )
    runner = SimRunner(tx, [cfg], realtime=False)
    rows, status = [], None
    info = None
    try:
        board = runner.boards[1]
        info = board.info_pages()
        runner.run_for(seconds)
        while True:
            m = rx.recv(0.0)
            if m is None:
                break
            mtype, _node = codec.split_arbitration_id(m.arbitration_id)
            if mtype is MessageType.SAMPLES:
                rows.append(bytes(m.data))
            elif mtype is MessageType.STATUS:
                status = codec.decode(m.arbitration_id, m.data)[1]
    finally:
        tx.shutdown()
        rx.shutdown()
    if status is None or not rows:
        raise RuntimeError("template run produced no STATUS or no SAMPLES")
    keep = int(keep_s * FS / SPF)
    batch = codec.decode_samples_batch(np.frombuffer(b"".join(rows[-keep:]), np.uint8).reshape(-1, 64))
    return Template(
        info=info,
        status=status,
        v_codes=np.asarray(batch.v_codes),
        i_codes=np.asarray(batch.i_codes),
        index_residue=int(batch.sample_index[0]) % SPF,
    )


def with_frame_phase(tpl: Template, phase: int) -> Template:
    """The template's stream cut into frames whose first sample index is ``phase`` modulo 20.

    A board's frames start wherever its stream started, so in general not on a carrier cycle
    (the demodulator's own grid); the stream itself (its samples, their carrier phase) is the
    same, only where the frames begin moves. The template loops on whole cycles, so the cut
    stream is rolled, not shortened.
    """
    shift = (int(phase) - tpl.index_residue) % SPF
    n = tpl.v_codes.shape[0]
    return dataclasses.replace(
        tpl,
        v_codes=np.roll(tpl.v_codes.ravel(), -shift).reshape(n, SPF),
        i_codes=np.roll(tpl.i_codes.ravel(), -shift).reshape(n, SPF),
        index_residue=(tpl.index_residue + shift) % SPF,
    )


# ---------------------------------------------------------------------------------- player
def _pack(arb: int, data: bytes) -> bytes:
    """The datagram python-can's udp_multicast bus sends for one CAN FD frame (msgpack)."""
    import msgpack

    return msgpack.packb(
        {
            "timestamp": 0.0,
            "arbitration_id": arb,
            "is_extended_id": False,
            "is_remote_frame": False,
            "is_error_frame": False,
            "channel": None,
            "dlc": len(data),
            "data": data,
            "is_fd": True,
            "bitrate_switch": True,
            "error_state_indicator": False,
        },
        use_bin_type=True,
    )


class PlayerBoard:
    def __init__(self, tpl: Template, node: int, serial: int, k0: int, boot_id: int):
        self.node, self.serial = node, serial
        ident = dataclasses.replace(tpl.info[0], serial_number=serial)
        self.info_dgrams = [_pack(*codec.encode(m, node)) for m in (ident, *tpl.info[1:])]
        self.status_tpl = dataclasses.replace(
            tpl.status, boot_id=boot_id, state=int(BoardState.STREAMING), watchdog_timeout_ms=0
        )
        self.k = k0  # index of the next frame's first sample
        self.seq = 0
        self.hb = 0
        self.row = (node * 97) % tpl.v_codes.shape[0]
        self.tpl = tpl
        self.samples_arb = codec.make_arbitration_id(MessageType.SAMPLES, node)

    def status_dgram(self) -> bytes:
        st = dataclasses.replace(self.status_tpl, sample_counter=self.k & 0xFFFFFFFF, heartbeat_seq=self.hb & 0xFF)
        self.hb += 1
        return _pack(*codec.encode(st, self.node))

    def samples_dgrams(self, n: int) -> list[bytes]:
        L = self.tpl.v_codes.shape[0]
        r = (self.row + np.arange(n)) % L
        seqs = (self.seq + np.arange(n)) & 0xFF
        idx = (self.k + SPF * np.arange(n)) % codec.SAMPLES_INDEX_MODULO
        enc = codec.encode_samples_batch(seqs, idx, self.tpl.v_codes[r], self.tpl.i_codes[r])
        self.row = (self.row + n) % L
        self.seq = (self.seq + n) & 0xFF
        self.k += SPF * n
        return [_pack(self.samples_arb, row.tobytes()) for row in enc]


class Player:
    """Boards on the udp_multicast buses, paced to the wall clock, one thread for all buses."""

    def __init__(self, tpl: Template):
        self.tpl = tpl
        self.buses: list[dict] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.late_s_max = 0.0
        self.sent = 0
        #: (node, first sample index (mod 2**32), host time after its burst was sent, ns) per SAMPLES
        #: frame while a list; None (the default) records nothing
        self.send_log: list[tuple[int, int, int]] | None = None

    def add_bus(self, addr: BusAddr, nodes: list[int], serial_base: int) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, struct.pack("@I", 0))  # never leaves the host
        now = time.time()
        k0 = int(now * FS) // SPF * SPF + self.tpl.index_residue  # index ~ wall clock, same carrier phase
        boot = (serial_base // 100) & 0xFF
        boards = [PlayerBoard(self.tpl, n, serial_base + n, k0, boot) for n in nodes]
        tick = min(0.02, max(0.001, 0.0005 * len(nodes)))  # the simulator's default tick
        bus = {
            "addr": addr,
            "sock": sock,
            "boards": boards,
            "tick": tick,
            "t0": time.monotonic(),
            "k0": k0,
            "next": time.monotonic() + tick,
            "next_status": time.monotonic(),
            "next_info": time.monotonic(),
            "info_period": 0.25,
        }
        with self._lock:
            self.buses.append(bus)

    def clear(self) -> None:
        with self._lock:
            for b in self.buses:
                b["sock"].close()
            self.buses = []

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="player", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)
        self.clear()

    def _send(self, bus: dict, dgrams: list[bytes]) -> None:
        dst = (bus["addr"].group, bus["addr"].port)
        for d in dgrams:
            try:
                bus["sock"].sendto(d, dst)
                self.sent += 1
            except OSError:  # a full socket buffer: the frame is lost, as on a busy bus
                pass

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                buses = list(self.buses)
            if not buses:
                self._stop.wait(0.01)
                continue
            now = time.monotonic()
            nxt = min(b["next"] for b in buses)
            if nxt > now:
                time.sleep(nxt - now)
                continue
            for b in buses:
                now = time.monotonic()
                if now < b["next"]:
                    continue
                self.late_s_max = max(self.late_s_max, now - b["next"])
                if now >= b["next_info"]:
                    self._send(b, [d for pb in b["boards"] for d in pb.info_dgrams])
                    b["next_info"] = now + b["info_period"]
                    b["info_period"] = min(2.0, b["info_period"] * 2)
                if now >= b["next_status"]:
                    self._send(b, [pb.status_dgram() for pb in b["boards"]])
                    b["next_status"] += 0.1
                # frames whose last sample has passed (board time = wall time since the bus began)
                due_k = b["k0"] + int((now - b["t0"]) * FS)
                out = []
                sent_k: list[tuple[int, int]] = []
                for pb in b["boards"]:
                    n = max(0, (due_k - pb.k) // SPF)
                    if n:
                        k_first = pb.k
                        out.extend(pb.samples_dgrams(min(n, 200)))
                        sent_k.extend((pb.node, k_first + SPF * j) for j in range(min(n, 200)))
                self._send(b, out)
                log = self.send_log
                if log is not None and sent_k:
                    t_sent = time.time_ns()
                    log.extend((nd, k % codec.SAMPLES_INDEX_MODULO, t_sent) for nd, k in sent_k)
                b["next"] += b["tick"]
                if b["next"] < now - 0.1:  # far behind: do not try to catch up in one go
                    b["next"] = now + b["tick"]


# ---------------------------------------------------------------------------------- measuring
def thread_cpu(pid: int) -> dict[str, float]:
    """CPU seconds (user+sys) per OS thread of ``pid``, keyed ``<tid>:<name>`` (``main``: tid == pid)."""
    return {k: v[0] for k, v in thread_stats(pid).items()}


def thread_stats(pid: int) -> dict[str, tuple[float, int]]:
    """Per OS thread of ``pid``, keyed ``<tid>:<name>`` (``main``: tid == pid): CPU seconds
    (user+sys) and context switches (voluntary + involuntary: each is a wake-up or a preemption)."""
    tck = os.sysconf("SC_CLK_TCK")
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            raw = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
            status = Path(f"/proc/{pid}/task/{tid}/status").read_text()
        except OSError:
            continue
        name = "main" if int(tid) == pid else raw[raw.index("(") + 1 : raw.rindex(")")]
        f = raw.rsplit(")", 1)[1].split()
        switches = sum(int(ln.split()[1]) for ln in status.splitlines() if "ctxt_switches:" in ln)
        out[f"{tid}:{name}"] = ((int(f[11]) + int(f[12])) / tck, switches)
    return out


def health(rig: Rig, timeout_s: float = 4.0) -> dict | None:
    return rig.hub.latest_json(pl.service_health_key(SERVICE, PREFIX), timeout_s)


def board_sums(h: dict) -> dict:
    tot = {"lost_frames": 0, "gaps": 0, "estimates": 0, "online": 0, "duplicates": 0, "late": 0}
    for b in (h or {}).get("boards", []):
        tot["lost_frames"] += b["stream"]["lost_frames"]
        tot["gaps"] += b["stream"]["gaps"]
        tot["duplicates"] += b["stream"]["duplicates"]
        tot["late"] += b["stream"]["late"]
        tot["estimates"] += b["estimates"]
        tot["online"] += 1 if b.get("online") else 0
    return tot


def replay_in_process(
    tpl: Template, chain: str, seconds: float = 4.0, per_call: int = 1, stages: dict | None = None
) -> dict:
    """The service's frame path without its sockets: the template's frames (INFO, STATUS at 10 Hz,
    SAMPLES) as python-can messages through :class:`~solenoid_service.runtime.frames.FrameProcessor`
    (decode, sample tracking, clock mapping, the board's pipeline, STATE records), ``per_call``
    frames per call as the ingest loop hands them over. CPU seconds (``time.process_time``) per
    frame, so a loaded machine inflates it little; CAN receive and the Zenoh put are not in it.
    ``stages``: a dict to fill with CPU ns per stage (:func:`_stage_timers`; the timers cost a
    little themselves)."""
    import can

    from solenoid_service.config import parse_config
    from solenoid_service.runtime.frames import FrameProcessor
    from solenoid_service.runtime.pipeline import make_pipeline

    cfg = parse_config({"can": [{"interface": "virtual", "channel": "x"}], "estimation": {"chain": chain}})
    pb = PlayerBoard(tpl, 1, SERIAL_BASE + 1, tpl.index_residue, 1)

    def msg(arb: int, data: bytes, t: float) -> can.Message:
        return can.Message(arbitration_id=arb, data=data, is_fd=True, is_extended_id=False, timestamp=t)

    t0 = 1_797_000_000.0
    msgs = [
        msg(*codec.encode(m, 1), t0) for m in (dataclasses.replace(tpl.info[0], serial_number=pb.serial), *tpl.info[1:])
    ]
    n = int(seconds * 1000)
    L = tpl.v_codes.shape[0]
    r = np.arange(n) % L
    enc = codec.encode_samples_batch(
        np.arange(n) & 0xFF,
        (tpl.index_residue + SPF * np.arange(n)) % codec.SAMPLES_INDEX_MODULO,
        tpl.v_codes[r],
        tpl.i_codes[r],
    )
    frames = []
    for k in range(n):
        if k % 100 == 0:
            st = dataclasses.replace(pb.status_tpl, sample_counter=k * SPF, heartbeat_seq=(k // 100) & 0xFF)
            frames.append(msg(*codec.encode(st, 1), t0 + k * 1e-3))
        frames.append(msg(pb.samples_arb, enc[k].tobytes(), t0 + (k + 1) * 1e-3 + 3e-4))
    proc = FrameProcessor(cfg, lambda idx, node, m: True, make_pipeline, trust_timestamps=True)
    proc.process(0, msgs, int(t0 * 1e9))
    warm = 200  # INFO seen, the pipeline built, the first windows (and any kernel) done
    for k in range(0, warm, per_call):
        proc.process(0, frames[k : k + per_call], int(frames[k + per_call - 1].timestamp * 1e9))
    sess = next(iter(proc.sessions.values()))
    undo = _stage_timers(sess, stages) if stages is not None else (lambda: None)
    n_states = 0
    try:
        c0 = time.process_time()
        for k in range(warm, len(frames) - per_call + 1, per_call):
            batch = frames[k : k + per_call]
            for _sess, states in proc.process(0, batch, int(frames[k + per_call - 1].timestamp * 1e9)):
                n_states += len(states)
        cpu = time.process_time() - c0
    finally:
        undo()
    n_samples = sum(1 for f in frames[warm:] if f.arbitration_id == pb.samples_arb)
    us = cpu / n_samples * 1e6
    if stages is not None:
        stages["frames"] = n_samples
        stages["total_ns"] = int(cpu * 1e9)
    return {
        "chain": getattr(sess.pipeline, "chain", None),
        "frames_per_call": per_call,
        "cpu_us_per_frame": us,
        "cpu_per_board": us * 1e-3,  # 1000 SAMPLES frames per second per board
        "boards_per_core": 1e3 / us,
        "states": n_states,
        "samples_frames": n_samples,
    }


def _stage_timers(sess, acc: dict):
    """Time (ns) a board session's stages: ``on_samples`` (the session's part: decode, tracking,
    clock, pipeline), the SAMPLES decode within it, the pipeline's ``feed`` and the compiled chain's
    ``feed`` within that. Returns the function that takes the timers off.

    Wall time inside each call (``perf_counter_ns``, ~50 ns a read): a thread CPU clock is a
    system call, several µs a read on a loaded box, more than the stages it would time. A call
    preempted meanwhile counts its wait too, so run this on a quiet machine."""
    import solenoid_service.runtime.session as session_mod

    clock = time.perf_counter_ns
    for k in ("session", "decode", "pipeline", "chain"):
        acc.setdefault(k, 0)

    def timed(key, fn):
        def wrapper(*a, **k):
            t0 = clock()
            try:
                return fn(*a, **k)
            finally:
                acc[key] += clock() - t0

        return wrapper

    saved = {name: getattr(session_mod, name) for name in ("decode_samples", "decode_samples_batch")}
    for name, fn in saved.items():
        setattr(session_mod, name, timed("decode", fn))
    sess.on_samples = timed("session", sess.on_samples)
    pipe = sess.pipeline
    pipe.feed = timed("pipeline", pipe.feed)
    real_chain = getattr(pipe, "_chain", None)
    if real_chain is not None:

        class _TimedChain:
            def __getattr__(self, name):
                return getattr(real_chain, name)

            feed = staticmethod(timed("chain", real_chain.feed))

        pipe._chain = _TimedChain()

    def undo():
        for name, fn in saved.items():
            setattr(session_mod, name, fn)
        del sess.on_samples, pipe.feed
        if real_chain is not None:
            pipe._chain = real_chain

    return undo


def receive_budget(n_frames: int = 5000) -> dict:
    """python-can ``udp_multicast`` receive per frame, CPU of the reading thread (µs): the
    service's reader (:func:`~solenoid_service.runtime.canbus.make_drainer`) one frame per read,
    and its parts: ``recvmsg`` alone, msgpack's unpack, ``can.Message(check=True)``, and a
    ``select`` that finds the frame. SocketCAN has the system call and ``can.Message``, not msgpack."""
    import selectors

    import can
    import msgpack

    from solenoid_service.runtime.canbus import make_drainer

    group, port = "239.74.163.250", 43999
    bus = can.Bus(interface="udp_multicast", channel=group, port=port, fd=True, hop_limit=0)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, struct.pack("@I", 0))
    frame = _pack(0x201, bytes(range(64)))
    drainer = make_drainer(bus)
    sock = getattr(drainer, "_sock", None)
    out: dict = {"reader": type(drainer).__name__}
    sel = selectors.DefaultSelector()
    sel.register(bus.fileno(), selectors.EVENT_READ)

    def per_frame(read_one) -> float:
        done, cpu = 0, 0
        while done < n_frames:
            for _ in range(200):  # (fewer than the default receive buffer holds)
                tx.sendto(frame, (group, port))
            time.sleep(0.02)
            t0 = time.thread_time_ns()
            while read_one():
                done += 1
            cpu += time.thread_time_ns() - t0
        return cpu / done / 1e3

    def raw_one() -> bool:
        try:
            sock.recvmsg(4096, 64, socket.MSG_DONTWAIT)
            return True
        except BlockingIOError:
            return False

    try:
        out["service_reader_us"] = per_frame(lambda: bool(drainer.drain(1)))
        if sock is not None:
            out["recvmsg_us"] = per_frame(raw_one)
        out["select_us"] = per_frame(lambda: bool(sel.select(0)) and raw_one())
        if sock is not None:
            out["select_us"] -= out["recvmsg_us"]
        fields = msgpack.unpackb(frame, raw=False)
        n = 20000
        t0 = time.thread_time_ns()
        for _ in range(n):
            msgpack.unpackb(frame, raw=False)
        out["msgpack_us"] = (time.thread_time_ns() - t0) / n / 1e3
        fields["timestamp"] = 1.0
        t0 = time.thread_time_ns()
        for _ in range(n):
            can.Message(check=True, **fields)
        out["can_message_us"] = (time.thread_time_ns() - t0) / n / 1e3
    finally:
        sel.close()
        drainer.close()
        bus.shutdown()
        tx.close()
    return out


def publish_budget(n_puts: int = 3000) -> dict:
    """One STATE record's publication, µs of CPU: ``encode_state``, and the put on a publisher
    declared as the service declares its STATE publishers, to a subscriber in another process,
    paced at 1 per ms: the putting thread's CPU and the whole process's (Zenoh's own threads)."""
    import subprocess

    import zenoh

    from solenoid_protocol.zenoh_config import loopback_config
    from solenoid_service.runtime.zenoh_io import STATE_ENCODING

    ep = "tcp/127.0.0.1:18799"
    session = zenoh.open(loopback_config(listen=[ep]))
    sub = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, threading, zenoh\n"
            "from solenoid_protocol.zenoh_config import loopback_config\n"
            f"s = zenoh.open(loopback_config(connect=[{ep!r}]))\n"
            "n = [0]\n"
            "sub = s.declare_subscriber('bench/budget/state', lambda smp: n.__setitem__(0, n[0] + 1))\n"
            "print('ready', flush=True)\n"
            "sys.stdin.read()\n"
            "print(n[0], flush=True)\n",
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        sub.stdout.readline()
        pub = session.declare_publisher(
            "bench/budget/state",
            encoding=STATE_ENCODING,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        time.sleep(0.5)  # the subscriber's declaration reaches us
        st = pl.State(1, 1, time.time_ns(), 1234, 1e-3, 0.0, 0.1, 0.1, 0.015, 5.0, 25.0, 0.08, 0.4)
        t0 = time.thread_time_ns()
        for _ in range(20000):
            pl.encode_state(st)
        encode_us = (time.thread_time_ns() - t0) / 20000 / 1e3
        payload = pl.encode_state(st)
        put_ns, sleep_ns = 0, 0
        p0 = time.process_time_ns()
        for _ in range(n_puts):
            a = time.thread_time_ns()
            pub.put(payload)
            b = time.thread_time_ns()
            time.sleep(0.001)
            put_ns += b - a
            sleep_ns += time.thread_time_ns() - b
        process_ns = time.process_time_ns() - p0
        time.sleep(0.3)
        sub.stdin.close()
        got = int(sub.stdout.readline() or 0)
        pub.undeclare()
    finally:
        sub.kill()
        sub.wait()
        session.close()
    return {
        "encode_state_us": encode_us,
        "put_caller_us": put_ns / n_puts / 1e3,
        # the process less the putting thread's own sleeping and putting: Zenoh's threads sending
        "put_zenoh_threads_us": (process_ns - put_ns - sleep_ns) / n_puts / 1e3,
        "sleep_wakeup_us": sleep_ns / n_puts / 1e3,
        "delivered": got,
        "puts": n_puts,
    }


def main_budget(args, tpl: Template) -> int:
    """``--budget``: one board's per-frame CPU by stage (see ``budget_table``)."""
    from solenoid_bench.meta import cpu_model, git_revision

    stages: dict = {}
    replay_in_process(tpl, "auto", per_call=1, stages=stages)
    r = replay_in_process(tpl, "auto", per_call=1)  # the same without the stage timers
    n = stages["frames"]
    us = {k: stages[k] / n / 1e3 for k in ("session", "decode", "pipeline", "chain")}
    frame_path = stages["total_ns"] / n / 1e3
    recv = receive_budget()
    pub = publish_budget()
    rows = [
        ("receive: select wake-up", recv["select_us"]),
        ("receive: recvmsg (system call)", recv.get("recvmsg_us", float("nan"))),
        ("receive: msgpack unpack (udp_multicast only)", recv["msgpack_us"]),
        ("receive: can.Message(check=True)", recv["can_message_us"]),
        ("frame ids, sessions (FrameProcessor)", frame_path - us["session"]),
        ("SAMPLES decode", us["decode"]),
        ("tracking, clock mapping, session", us["session"] - us["decode"] - us["pipeline"]),
        ("compiled chain (C)", us["chain"]),
        ("STATE records, host time (pipeline)", us["pipeline"] - us["chain"]),
        ("encode STATE", pub["encode_state_us"]),
        ("Zenoh put, calling thread", pub["put_caller_us"]),
        ("Zenoh put, Zenoh's threads", pub["put_zenoh_threads_us"]),
    ]
    total = sum(v for _, v in rows if v == v)
    doc = {
        "benchmark": "service_cpu_budget",
        "unit": "us CPU per SAMPLES frame, one board, one frame per read",
        "rows": [{"stage": k, "us": v} for k, v in rows],
        "sum_us": total,
        "sum_share_of_core_at_1000_frames_s": total * 1e-3,
        "receive": recv,
        "publish": pub,
        "frame_path_us": frame_path,
        "frame_path_untimed_us": r["cpu_us_per_frame"],
        "chain": r["chain"],
        "loadavg_1": psutil.getloadavg()[0],
        "git_rev": git_revision(),
        "cpu_model": cpu_model(),
        "command": "bench/bench_service_path.py --budget",
    }
    for k, v in rows:
        print(f"{k:48s} {v:7.2f} us")
    print(f"{'sum (one board: x 1000 frames/s)':48s} {total:7.2f} us = {total / 10:.1f} % of a core")
    print(
        f"(frame path untimed: {r['cpu_us_per_frame']:.1f} us; timed {frame_path:.1f} us; load {doc['loadavg_1']:.1f})"
    )
    if args.output:
        Path(args.output).write_text(json.dumps(doc, indent=1) + "\n")
    return 0


def replay_variants(tpl: Template, chains: list[str], trees: list[tuple[str, Path | None]], workdir: Path) -> list:
    """:func:`replay_in_process` per chain, 1 and 10 frames per call, for each service tree:
    ``(label, None)`` is the installed one, in this process; ``(label, src)`` runs a child
    process on ``PYTHONPATH=src`` (``--before``) with the same template."""
    import pickle
    import subprocess

    out = []
    tpl_path = workdir / "template.pkl"
    for label, src in trees:
        for chain in chains:
            for per_call in (1, 10):
                if src is None:
                    r = replay_in_process(tpl, chain, per_call=per_call)
                else:
                    if not tpl_path.exists():
                        tpl_path.write_bytes(pickle.dumps(tpl))
                    child = subprocess.run(
                        [sys.executable, str(Path(__file__).resolve()), "--replay-child", str(tpl_path), chain]
                        + [str(per_call)],
                        capture_output=True,
                        text=True,
                        env={**os.environ, "PYTHONPATH": str(src)},
                        check=True,
                    )
                    r = json.loads(child.stdout.strip().splitlines()[-1])
                r["tree"] = label
                out.append(r)
                print(
                    f"[{label} {chain}] in process, {per_call} frame(s) per call: {r['cpu_us_per_frame']:.1f} us CPU "
                    f"per frame ({r['cpu_per_board'] * 100:.2f} % of a core per board, {r['boards_per_core']:.0f} "
                    f"boards/core; chain {r['chain']}, {r['states']} states)",
                    flush=True,
                )
    return out


def service_trees(args, workdir: Path) -> list[tuple[str, Path | None]]:
    """The service trees a run compares: this one alone, or ``--before REV``'s and this one."""
    if not args.before:
        return [("this tree", None)]
    from bench_startup import before_tree  # (the script beside this one: one way to build a tree)

    return [(f"before {args.before}", before_tree(args.before, workdir / "before")), ("after", None)]


# ---------------------------------------------------------------------------------- breakdown
#: The stages of one estimate's latency, in the order they happen (the stacked bar, bottom up).
STAGES = (
    ("board", "board: described instant -> frame on the bus (kernel receive stamp; the sender's frame and tick)"),
    ("can_receive", "python-can udp_multicast receive: kernel stamp -> frame in the service (select, recv, msgpack)"),
    ("decode", "decode: frame ids, SAMPLES decode, stream tracking, clock"),
    ("estimate", "estimate: the board's estimation pipeline (its feed call)"),
    ("zenoh_put", "Zenoh put: encode STATE, put, health count (of the whole batch)"),
    (
        "subscriber",
        "Zenoh transport + subscriber wake-up (solenoid_client callback), from the batch's last put; "
        "negative when a batch of several estimates delivers its first before its last is put",
    ),
)
TRACE_FIELDS = ("sample_index", "t_ns", "kernel_rx_ns", "arrival_ns", "estimate_ns", "processed_ns", "published_ns")


def serve_traced(config: str, trace_out: str) -> int:
    """``--serve-traced``: the service, as ``solenoid-service --config`` runs it, with its ingest
    trace on; the trace is written to ``trace_out`` (``.npy``) when SIGTERM stops it.

    The stage times are the service's own ``Ingest.trace`` hook (off in a normal service) and, for
    the estimate stage, a timer around each board pipeline's ``feed``, wrapped through the
    service's ``pipeline_factory`` (the pipeline module is not changed for a benchmark).
    """
    import signal

    from solenoid_service.config import load_config
    from solenoid_service.logsetup import setup_logging
    from solenoid_service.runtime.pipeline import make_pipeline
    from solenoid_service.runtime.service import Service

    cfg = load_config(config)
    setup_logging(cfg.log_level)
    from solenoid_service.runtime.realtime import apply_realtime

    apply_realtime(cfg.realtime)  # as solenoid-service does, before any thread (--realtime)
    feed_ns = [0]

    def timed_pipeline(sess):
        pipe = make_pipeline(sess)
        feed = pipe.feed

        def timed_feed(*a, **k):
            t0 = time.perf_counter_ns()
            try:
                return feed(*a, **k)
            finally:
                feed_ns[0] += time.perf_counter_ns() - t0

        pipe.feed = timed_feed  # type: ignore[method-assign]
        return pipe

    rows: list[tuple] = []

    def trace(batch, arrival_ns: int, processed_ns: int, published_ns: int, published) -> None:
        est, feed_ns[0] = feed_ns[0], 0
        if not published:
            return
        # the frame that completed the batch: the newest kernel stamp in it
        k_rx = max((int(round(m.timestamp * 1e9)) for m in batch if m.timestamp), default=0)
        for _sess, states in published:
            for st in states:
                rows.append((st.sample_index, st.t_ns, k_rx, arrival_ns, est, processed_ns, published_ns))

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    svc = Service(cfg, pipeline_factory=timed_pipeline)
    svc.ingest.trace = trace
    svc.start()
    try:
        stop.wait()
    finally:
        svc.stop()
        np.save(trace_out, np.array(rows, dtype=np.int64).reshape(-1, len(TRACE_FIELDS)))
    os._exit(0)


def sim_send_jitter(rig: Rig, bus: BusAddr, seconds: float) -> dict:
    """The real simulator's pacing: one board (``solenoid-sim``, ideal plant, no truth) on ``bus``,
    its SAMPLES frames' kernel receive times against their ideal schedule, from a passive listener."""
    from solenoid_bench.analysis import frames_send_jitter_ms
    from solenoid_bench.rig import CanSniffer

    sniffer = CanSniffer(bus)
    sim = rig.start_sim(
        bus, "--ideal", "--autostream", "--watchdog-ms", "0", nodes=(1,), serial_base=SERIAL_BASE + 900, truth=False
    )
    try:
        t_end = time.monotonic() + 60.0
        while not sniffer.timed_frames() and time.monotonic() < t_end and sim.alive():
            time.sleep(0.1)
        time.sleep(1.0)  # past start-up (INFO, the first ticks)
        sniffer.clear()
        time.sleep(seconds)
        frames = sniffer.timed_frames()
    finally:
        rig.stop(sim)
        sniffer.close()
    out = frames_send_jitter_ms(frames, FS, node=1)
    out["error"] = sniffer.error
    return out


def measure_breakdown(args, tpl: Template, workdir: Path, src: Path | None = None, with_sim: bool = True) -> dict:
    """One board, the player, the traced service, the hub: each estimate's latency by stage.
    ``src``: the service tree to run (``PYTHONPATH``; default the installed one); ``with_sim``:
    also measure a real simulator's send lateness."""
    from solenoid_bench.analysis import send_jitter_s

    board = pl.board_name(SERIAL_BASE + 1)
    workdir.mkdir(parents=True, exist_ok=True)
    trace_path = workdir / "trace.npy"
    with Rig(workdir, hub_port=HUB_PORT + 2, follow=[(PREFIX, board)]) as rig:
        cfg = rig.service_config(ServiceSpec(name=SERVICE, prefix=PREFIX, buses=GROUPS[:1]))
        rt = realtime_setting(args.realtime)
        if rt is not None:
            with cfg.open("a") as fh:
                fh.write(f'[realtime]\nscheduling_policy = "{rt[0]}"\nscheduling_priority = {rt[1]}\n')
        svc = Proc(
            [sys.executable, str(Path(__file__).resolve()), "--serve-traced", str(cfg), "--trace", str(trace_path)],
            workdir / f"{SERVICE}.log",
            env={"PYTHONPATH": str(src)} if src is not None else None,
            name=SERVICE,
        )
        rig.procs.append(svc)
        player = Player(tpl)
        player.add_bus(GROUPS[0], [1], SERIAL_BASE)
        player.start()
        try:
            if not rig.hub.wait(lambda: rig.hub.count(PREFIX, board) > 0 or not svc.alive(), 120.0):
                raise RuntimeError(f"no estimates from {board}\n{rig.logs()}")
            if not svc.alive():
                raise RuntimeError(f"the traced service exited\n{rig.logs()}")
            time.sleep(args.settle)
            t0_ns = time.time_ns()
            player.send_log = []
            time.sleep(args.dwell)
            log = list(player.send_log)
            player.send_log = None
            t1_ns = time.time_ns()
            player_late_ms = player.late_s_max * 1e3
        finally:
            player.stop()
            rig.stop(svc)  # SIGTERM: the traced service writes its trace
        st = rig.hub.states(PREFIX, board, t0_ns)
        st = st[st["rx_ns"] < t1_ns]
        sim = sim_send_jitter(rig, GROUPS[1], args.dwell) if with_sim else {}
    trace = np.load(trace_path)
    tr = {f: trace[:, j] for j, f in enumerate(TRACE_FIELDS)}
    if not st.size or not trace.size or not log:
        raise RuntimeError(f"nothing to break down: {st.size} states, {trace.shape[0]} traced, {len(log)} frames sent")
    # join the service's trace and the subscriber's STATE on the sample index (the same numbering)
    order = np.argsort(tr["sample_index"], kind="stable")
    pos = np.searchsorted(tr["sample_index"][order], st["sample_index"].astype(np.int64))
    pos = np.clip(pos, 0, order.size - 1)
    hit = tr["sample_index"][order][pos] == st["sample_index"].astype(np.int64)
    st, row = st[hit], order[pos[hit]]
    sent = np.array(log, dtype=np.int64)
    k_sent = sent[:, 1]
    g = {f: tr[f][row] for f in TRACE_FIELDS}
    stage_ns = {
        "board": g["kernel_rx_ns"] - st["t_ns"],
        "can_receive": g["arrival_ns"] - g["kernel_rx_ns"],
        "decode": g["processed_ns"] - g["arrival_ns"] - g["estimate_ns"],
        "estimate": g["estimate_ns"],
        "zenoh_put": g["published_ns"] - g["processed_ns"],
        "subscriber": st["rx_ns"] - g["published_ns"],
    }
    total_ms = (st["rx_ns"] - st["t_ns"]) / 1e6
    stages = {k: {"description": d, **percentiles(stage_ns[k] / 1e6, (50, 90, 99, 100))} for k, d in STAGES}
    k_abs = np.unwrap(k_sent.astype(np.float64), period=float(codec.SAMPLES_INDEX_MODULO))
    player_jitter = send_jitter_s(k_abs + SPF - 1, sent[:, 2], FS) * 1e3
    return {
        "benchmark": "latency_breakdown",
        "unit": "ms",
        "boards": 1,
        "estimates_joined": int(st.size),
        "estimates_received": int(hit.size),
        "stages": stages,
        "total": percentiles(total_ms, (50, 90, 99, 100)),
        "service_only": percentiles(
            (g["published_ns"] - g["kernel_rx_ns"]) / 1e6, (50, 90, 99, 100)
        ),  # kernel stamp -> put done: what the service itself adds
        "estimate_instrumented": bool(np.any(g["estimate_ns"] > 0)),
        "sender_jitter": {
            "player": {**percentiles(player_jitter, (50, 99, 100)), "frames": int(player_jitter.size)},
            "simulator": sim,
        },
        "player_late_ms_max": player_late_ms,
        "loadavg_1": psutil.getloadavg()[0],
        "settings": {"dwell_s": args.dwell, "settle_s": args.settle, "bus": "udp_multicast, hop_limit 0, netns"},
    }


def plot_breakdown(doc: dict, png: Path) -> None:
    """p50 and p99 stacked by stage (each on its own scale), and the senders' lateness beside."""
    from solenoid_bench import plots

    fig, axes = plots.new(1, 3, figsize=(12, 4.8), gridspec_kw={"width_ratios": [1, 1, 1.2]})
    for ax, c in zip(axes[:2], ("p50", "p99")):
        bottom = 0.0
        for j, (key, _desc) in enumerate(STAGES):
            v = max(doc["stages"][key][c], 0.0)
            ax.bar([0], [v], bottom=bottom, color=f"C{j}", width=0.5, label=f"{key.replace('_', ' ')} {v:.3g}")
            bottom += v
        ax.plot([-0.3, 0.3], [doc["total"][c]] * 2, "k-", lw=2, label=f"measured total {doc['total'][c]:.3g}")
        ax.set(xticks=[], xlim=(-0.6, 1.6), ylabel="ms", title=f"{c} of each stage, one board")
        ax.legend(fontsize=7, loc="upper right")
    ax2 = axes[2]
    sj = doc["sender_jitter"]
    for j, c in enumerate(("p50", "p99", "max")):
        ax2.bar(
            np.arange(2) + (j - 1) * 0.27, [sj["player"][c], sj["simulator"][c]], width=0.27, label=c, color=f"C{j}"
        )
    ax2.axhline(doc["service_only"]["p99"], color="tab:red", ls="--", lw=1, label="service p99 (stamp -> put)")
    ax2.set_xticks(np.arange(2), ["frame player (breakdown)", "solenoid-sim"])
    ax2.set(ylabel="ms", title="senders: frames late against their schedule")
    ax2.legend(fontsize=7)
    fig.suptitle(f"STATE latency by stage (load average {doc['loadavg_1']:.1f} on {os.cpu_count()} CPUs)", fontsize=10)
    plots.save(fig, png, "bench/bench_service_path.py --breakdown")


def busy_loops(n: int) -> list:
    """``n`` processes that each spin one core at normal priority (the "two busy background
    processes" of the loaded latency row); the caller stops them by PID."""
    import subprocess

    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def realtime_setting(text: str | None) -> tuple[str, int] | None:
    """``--realtime fifo:50`` -> ("fifo", 50); None for none."""
    if not text:
        return None
    policy, _, prio = text.partition(":")
    if policy not in ("fifo", "rr"):
        raise SystemExit(f"--realtime: expected fifo:PRIO or rr:PRIO, got {text!r}")
    return policy, int(prio or 50)


def summary(doc: dict) -> dict:
    """The figures of a breakdown that a before/after comparison keeps."""
    return {
        "stages": {k: {c: doc["stages"][k][c] for c in ("p50", "p99")} for k, _ in STAGES},
        "total": doc["total"],
        "service_only": doc["service_only"],
        "estimates_joined": doc["estimates_joined"],
    }


def main_breakdown(args, tpl: Template, workdir: Path) -> int:
    from solenoid_bench.meta import cpu_model, git_revision

    loops = busy_loops(args.busy)  # first: a child made after the policy change would inherit it
    rt = realtime_setting(args.realtime)
    if rt is not None:
        # The bench's player and hub (threads made from here on inherit it) as well as the service:
        # a sender or subscriber left at normal priority would measure the busy loops, not us.
        pol = {"fifo": os.SCHED_FIFO, "rr": os.SCHED_RR}[rt[0]]
        os.sched_setscheduler(0, pol, os.sched_param(max(1, rt[1] - 1)))
    try:
        docs = []
        trees = service_trees(args, workdir)
        for k, (label, src) in enumerate(trees):
            d = measure_breakdown(args, tpl, workdir / f"tree{k}", src, with_sim=k == len(trees) - 1)
            d["tree"] = label
            docs.append(d)
    finally:
        for p in loops:
            p.kill()
            p.wait()
    doc = docs[-1]
    if len(docs) > 1:
        doc["before"] = {"tree": docs[0]["tree"], **summary(docs[0])}
    cmd = "bench/bench_service_path.py --breakdown" + (f" --before {args.before}" if args.before else "")
    cmd += (f" --busy {args.busy}" if args.busy else "") + (f" --realtime {args.realtime}" if args.realtime else "")
    doc.update(
        git_rev=git_revision(),
        cpu_model=cpu_model(),
        command=cmd,
        busy_loops=args.busy,
        realtime=args.realtime,
    )
    out = Path(args.output) if args.output else workdir / "latency_breakdown.json"
    png = Path(args.png) if args.png else out.with_name("fig_latency_breakdown.png")
    plot_breakdown(doc, png)
    doc["pngs"] = [png.name]
    out.write_text(json.dumps(doc, indent=1) + "\n")
    for d in docs:
        if len(docs) > 1:
            print(f"--- {d['tree']}")
        for key, desc in STAGES:
            q = d["stages"][key]
            print(f"{key:12s} p50 {q['p50']:7.3f}  p99 {q['p99']:7.3f}  max {q['max']:7.2f} ms   {desc}")
        t = d["total"]
        print(
            f"{'total':12s} p50 {t['p50']:7.3f}  p99 {t['p99']:7.3f}  max {t['max']:7.2f} ms "
            f"({d['estimates_joined']} estimates)"
        )
    sj = doc["sender_jitter"]
    for who in ("player", "simulator"):
        q = sj[who]
        if q:
            print(
                f"sender lateness, {who}: p50 {q['p50']:.3f}  p99 {q['p99']:.3f}  max {q['max']:.2f} ms "
                f"({q['frames']} frames)"
            )
    print(f"wrote {out} and {png}")
    return 0


def overload_figures(h0: dict | None, h1: dict | None, wall_s: float) -> dict:
    """Liveliness changes per minute, overloaded share, ingest lag, socket drops over one step
    (None where the service's health does not have them: an older --service-cmd)."""
    o0, o1 = (h0 or {}).get("overload"), (h1 or {}).get("overload")
    l0, l1 = (h0 or {}).get("liveliness_changes"), (h1 or {}).get("liveliness_changes")
    return {
        "liveliness_changes_per_min": (l1 - l0) * 60.0 / wall_s if l0 is not None and l1 is not None else None,
        # (the two records' instants differ a little from the step's: at most the whole step)
        "overloaded_share": min(1.0, (o1["overloaded_s"] - o0["overloaded_s"]) / wall_s) if o0 and o1 else None,
        "ingest_lag_max_s": o1["lag_max_s"] if o1 else None,
        "socket_drops": o1["socket_drops"] - o0["socket_drops"] if o0 and o1 else None,
        "state_at_end": (h1 or {}).get("state"),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--boards", default="1,4,8,12,16", help="board counts, ascending (default 1,4,8,12,16)")
    ap.add_argument("--dwell", type=float, default=10.0, help="seconds measured per step")
    ap.add_argument("--settle", type=float, default=2.0, help="seconds after all boards are online")
    ap.add_argument(
        "--service-cmd", default=str(BIN / "solenoid-service"), help="the service command (its --config is appended)"
    )
    ap.add_argument("--threads", action="store_true", help="CPU per OS thread of the service")
    ap.add_argument(
        "--during",
        default=None,
        metavar="CMD",
        help="run CMD ({pid}: the service's PID, {boards}: the step) during each step's dwell, "
        "e.g. 'py-spy record -p {pid} -d 8 -o /tmp/spy-{boards}.txt -f raw'",
    )
    ap.add_argument(
        "--chains",
        default="auto",
        help="[estimation] chain per run, comma-separated, one service each (e.g. c,python: the compiled "
        "chain against the Python reference in one run; default auto)",
    )
    ap.add_argument("--replay-only", action="store_true", help="only the in-process replay (no sockets, no service)")
    ap.add_argument("--workdir", default=None, help="process logs and config (default: a temporary dir)")
    ap.add_argument("--output", default=None, help="write the steps (or the breakdown) as JSON here")
    ap.add_argument(
        "--breakdown",
        action="store_true",
        help="instead of the steps: one board's STATE latency by stage (CAN receive, decode, estimate, "
        "Zenoh put, subscriber) and the senders' pacing; JSON to --output, a stacked bar to --png",
    )
    ap.add_argument("--png", default=None, help="the breakdown's stacked bar PNG (default: beside --output)")
    ap.add_argument(
        "--budget",
        action="store_true",
        help="instead of the steps: one board's CPU per frame by stage (receive and its parts, decode, "
        "tracking, chain, records, encode, Zenoh put), measured stage by stage in this process",
    )
    ap.add_argument(
        "--before",
        default=None,
        metavar="REV",
        help="also run the service as it was at git revision REV (its service/src, this tree's built "
        "extension when _chain.c is the same), before this tree's, in the same run",
    )
    ap.add_argument(
        "--frame-phase",
        type=int,
        default=10,
        help="first sample index of the played frames, modulo 20 (default 10: frames starting mid-cycle, "
        "as a board's do after its stream started at an arbitrary instant; 0: on the carrier cycle)",
    )
    ap.add_argument("--busy", type=int, default=0, help="--breakdown: N busy-loop processes meanwhile")
    ap.add_argument(
        "--realtime",
        default=None,
        metavar="POLICY:PRIO",
        help="--breakdown: run the service ([realtime] scheduling_policy/priority) and the bench's "
        "player and hub (one below) at this real-time policy, e.g. fifo:50",
    )
    ap.add_argument("--replay-child", nargs=3, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--serve-traced", default=None, metavar="CONFIG", help=argparse.SUPPRESS)
    ap.add_argument("--trace", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.serve_traced:  # the child process of --breakdown
        return serve_traced(args.serve_traced, args.trace)
    if args.replay_child:  # the child process of --before's replay
        import pickle

        path, chain, per_call = args.replay_child
        r = replay_in_process(pickle.loads(Path(path).read_bytes()), chain, per_call=int(per_call))
        print(json.dumps(r))
        return 0
    require_private_netns()
    steps_n = [int(x) for x in args.boards.split(",")]
    import tempfile

    workdir = Path(args.workdir or tempfile.mkdtemp(prefix="svcpath-"))
    tpl = with_frame_phase(make_template(), args.frame_phase)
    if args.breakdown:
        return main_breakdown(args, tpl, workdir)
    if args.budget:
        return main_budget(args, tpl)
    latency_board = pl.board_name(SERIAL_BASE + 1)
    chains = args.chains.split(",")
    trees = service_trees(args, workdir)
    replay = replay_variants(tpl, chains, trees, workdir)
    if args.replay_only:
        if args.output:
            Path(args.output).write_text(json.dumps({"replay_in_process": replay, "before": args.before}, indent=1))
        return 0
    results = []
    for k, (label, src) in enumerate(trees):
        for chain in chains:
            results += run_steps(args, tpl, steps_n, workdir / f"tree{k}" / chain, latency_board, chain, label, src)
    if args.output:
        Path(args.output).write_text(
            json.dumps(
                {"steps": results, "replay_in_process": replay, "service_cmd": args.service_cmd, "before": args.before},
                indent=1,
            )
        )
    return 0


def run_steps(
    args,
    tpl: Template,
    steps_n: list[int],
    workdir: Path,
    latency_board: str,
    chain: str,
    tree: str = "this tree",
    src: Path | None = None,
) -> list[dict]:
    """One service with ``[estimation] chain = chain``, boards added step by step; ``src``: the
    service tree it runs (``PYTHONPATH``, ``--before``; default the installed one)."""
    results: list[dict] = []
    workdir.mkdir(parents=True, exist_ok=True)
    with Rig(workdir, hub_port=HUB_PORT, follow=[(PREFIX, latency_board)]) as rig:
        cfg = rig.service_config(ServiceSpec(name=SERVICE, prefix=PREFIX, buses=GROUPS, estimation={"chain": chain}))
        svc = Proc(
            args.service_cmd.split() + ["--config", str(cfg)],
            workdir / f"{SERVICE}.log",
            env={"PYTHONPATH": str(src)} if src is not None else None,
            name=SERVICE,
        )
        rig.procs.append(svc)
        proc = psutil.Process(svc.pid)
        player = Player(tpl)
        player.start()
        try:
            nodes_on_bus = [0] * len(GROUPS)
            for n in steps_n:
                # fill buses one after the other (one board alone first, then whole buses)
                player.clear()
                left = n
                for k in range(len(GROUPS)):
                    nodes_on_bus[k] = min(BOARDS_PER_BUS, left)
                    left -= nodes_on_bus[k]
                for k, cnt in enumerate(nodes_on_bus):
                    if cnt:
                        player.add_bus(GROUPS[k], list(range(1, cnt + 1)), SERIAL_BASE + 100 * k)
                names = {
                    pl.board_name(SERIAL_BASE + 100 * k + j)
                    for k, c in enumerate(nodes_on_bus)
                    for j in range(1, c + 1)
                }
                t_wait = time.monotonic()
                while True:
                    h = health(rig)
                    online = sum(1 for b in (h or {}).get("boards", []) if b.get("online") and b["board"] in names)
                    if online == len(names):
                        break
                    if not svc.alive() or time.monotonic() - t_wait > 60:
                        raise RuntimeError(f"only {online} of {len(names)} boards online\n{rig.logs()}")
                time.sleep(args.settle)
                h0 = health(rig)
                c0, w0, t0_ns = sum(proc.cpu_times()[:2]), time.monotonic(), time.time_ns()
                th0 = thread_stats(svc.pid) if args.threads else {}
                pc0 = time.process_time()
                during = None
                if args.during:
                    import subprocess

                    during = subprocess.Popen(args.during.format(pid=svc.pid, boards=n), shell=True)
                time.sleep(args.dwell)
                if during is not None:
                    during.wait()
                c1, w1, t1_ns = sum(proc.cpu_times()[:2]), time.monotonic(), time.time_ns()
                th1 = thread_stats(svc.pid) if args.threads else {}
                pc1 = time.process_time()
                h1 = health(rig)
                s0, s1 = board_sums(h0), board_sums(h1)
                st = rig.hub.states(PREFIX, latency_board, t0_ns)
                st = st[st["rx_ns"] < t1_ns]
                lat = (st["rx_ns"] - st["t_ns"]) / 1e6
                cores = (c1 - c0) / (w1 - w0)
                step = {
                    "tree": tree,
                    "chain": chain,
                    "boards": n,
                    "service_cpu_cores": cores,
                    "service_cpu_per_board": cores / n,
                    "lost_frames": s1["lost_frames"] - s0["lost_frames"],
                    "gaps": s1["gaps"] - s0["gaps"],
                    "duplicates": s1["duplicates"] - s0["duplicates"],
                    "late": s1["late"] - s0["late"],
                    "estimate_rate_hz": (s1["estimates"] - s0["estimates"]) / (w1 - w0),
                    "expected_rate_hz": 1000.0 * n,
                    "latency_ms": percentiles(lat, (50, 90, 99, 100)) if lat.size else None,
                    "latency_samples": int(lat.size),
                    "service_latency_ms": (h1 or {}).get("latency_ms"),
                    "player_cpu_cores": (pc1 - pc0) / (w1 - w0),
                    "player_late_ms_max": player.late_s_max * 1e3,
                    "loadavg_1": psutil.getloadavg()[0],
                    **overload_figures(h0, h1, w1 - w0),
                }
                if args.threads:
                    frames = 1000.0 * n * (w1 - w0)  # SAMPLES frames sent meanwhile
                    per_thread = [
                        (
                            tid,
                            (th1[tid][0] - th0.get(tid, (0.0, 0))[0]) / (w1 - w0),
                            (th1[tid][1] - th0.get(tid, (0.0, 0))[1]) / frames,
                        )
                        for tid in th1
                    ]
                    step["threads_cpu_cores"] = [(t, c) for t, c, _ in sorted(per_thread, key=lambda x: -x[1])[:8]]
                    # context switches (wake-ups and preemptions) per SAMPLES frame, per thread
                    step["threads_switches_per_frame"] = [
                        (t, w) for t, _, w in sorted(per_thread, key=lambda x: -x[2])[:8]
                    ]
                    step["switches_per_frame"] = sum(w for _, _, w in per_thread)
                player.late_s_max = 0.0
                results.append(step)
                lat_s = (
                    f"{step['latency_ms']['p50']:.2f}/{step['latency_ms']['p99']:.2f}/{step['latency_ms']['max']:.1f}"
                    if step["latency_ms"]
                    else "-"
                )
                print(
                    f"[{tree} {chain}] {n:2d} boards: service {cores * 100:5.1f} % of a core "
                    f"({cores / n * 100:5.1f} % per board, "
                    f"{1 / max(cores / n, 1e-9):5.1f} boards/core), lost {step['lost_frames']}, estimates "
                    f"{step['estimate_rate_hz']:.0f}/{step['expected_rate_hz']:.0f} /s, latency p50/p99/max "
                    f"{lat_s} ms, player {step['player_cpu_cores'] * 100:.0f} %",
                    flush=True,
                )
                if step["liveliness_changes_per_min"] is not None:
                    print(
                        f"    liveliness changes {step['liveliness_changes_per_min']:.1f}/min, overloaded "
                        f"{step['overloaded_share'] * 100:.0f} % of the step, ingest lag max "
                        f"{step['ingest_lag_max_s'] * 1e3:.0f} ms, socket drops {step['socket_drops']}",
                        flush=True,
                    )
                if args.threads:
                    print(
                        "    threads (tid, cores): " + ", ".join(f"{t}:{c:.3f}" for t, c in step["threads_cpu_cores"])
                    )
                    print(
                        f"    context switches per frame {step['switches_per_frame']:.2f}: "
                        + ", ".join(f"{t}:{w:.2f}" for t, w in step["threads_switches_per_frame"])
                    )
        finally:
            player.stop()
            rig.stop(svc)
    return results


if __name__ == "__main__":
    sys.exit(main())
