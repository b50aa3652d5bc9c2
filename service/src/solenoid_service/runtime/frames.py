"""Frames in, estimates out: the bus-independent core shared by the daemon and replay.

:class:`FrameProcessor` owns the board sessions. ``process(channel, batch,
arrival_ns)`` classifies each received frame (unknown identifier, CAN 2.0
where FD is required, foreign command, SAMPLES, other), creates a session for
each new board, groups SAMPLES per board so they are decoded and estimated in
one vectorised call, and returns the new estimates per board. It does no I/O
of its own: replies to the boards go through the ``send`` callable, and the
caller publishes. The live daemon and ``solenoid-service replay`` both use it,
which is why replaying a recording reproduces the live estimates exactly.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from solenoid_protocol import DecodeError, MessageType, decode, split_arbitration_id
from solenoid_protocol.errors import UnknownFrameError
from solenoid_protocol.payloads import State

from ..config import ServiceConfig
from .session import BoardSession

if TYPE_CHECKING:
    import can  # frames arrive as python-can messages; only canbus opens or reads a bus

log = logging.getLogger("solenoid_service")

PENDING_EXPIRY_S = 10.0  # a session that has not completed INFO by then is dropped ...
MAX_PENDING_SESSIONS = 8  # ... and at most this many wait for INFO at once, per channel

COMMAND_TYPES = {
    MessageType.CMD_SET_DRIVE,
    MessageType.CMD_SET_EXCITATION,
    MessageType.CMD_STREAM,
    MessageType.CMD_WATCHDOG,
    MessageType.CMD_KEEPALIVE,
    MessageType.CMD_CLEAR_FAULTS,
    MessageType.CMD_REQUEST_INFO,
}


@dataclass
class ChannelStats:
    frames: int = 0
    errors: int = 0
    reopen: int = 0
    error_frames: int = 0
    unknown_ids: int = 0
    foreign_commands: int = 0
    unclaimed_frames: int = 0  # frames of a node id that has no session (pending limit, or retired)
    expired_sessions: int = 0  # sessions dropped for never completing INFO
    last_error: str = ""


def arrival_ns(msg: can.Message, fallback_ns: int) -> int:
    """The frame's receive time on the host clock, in whole microseconds.

    The driver's timestamp is used when it is one on this clock (socketcan and
    udp_multicast stamp in the kernel). Microseconds, because that is what every
    python-can log format keeps: a replay then sees exactly the live times.
    """
    ts = msg.timestamp
    if ts and abs(ts * 1e9 - fallback_ns) < 5e9:
        return timestamp_us_ns(ts)
    return (fallback_ns // 1000) * 1000


def timestamp_us_ns(ts: float) -> int:
    """A python-can float timestamp (s) -> ns, rounded to the µs exactly as text logs write it.

    ``round(ts * 1e6)`` can differ from the decimal ``f"{ts:.6f}"`` by 1 µs at ties (the
    product is rounded in binary first); formatting is the rounding the log writers use.
    That rounding is done here in exact integer arithmetic on the float's value (correct
    rounding, ties to even, as ``format`` does), which gives the same integer at half the cost.
    """
    if ts > 0.0:
        try:
            num, den = ts.as_integer_ratio()  # den is a power of two: exact
        except (OverflowError, ValueError):  # inf, nan: as the formatting path reports them
            return _timestamp_us_ns_text(ts)
        q, r = divmod(num * 1_000_000, den)
        r += r
        if r > den or (r == den and q & 1):
            q += 1
        return q * 1000
    return _timestamp_us_ns_text(ts)


def _timestamp_us_ns_text(ts: float) -> int:
    whole, _, frac = f"{ts:.6f}".partition(".")
    return (int(whole) * 1_000_000 + int(frac)) * 1000


class FrameProcessor:
    def __init__(
        self,
        cfg: ServiceConfig,
        send: Callable[[int, int, object], bool],
        pipeline_factory: Callable,
        on_online: Callable[[BoardSession], None] | None = None,
        trust_timestamps: bool = False,
    ) -> None:
        self.cfg = cfg
        self._send = send
        self._pipeline_factory = pipeline_factory
        self._on_online = on_online
        self._trust_timestamps = trust_timestamps  # replay: recorded times are the arrival times
        self.sessions: dict[tuple[int, int], BoardSession] = {}
        self.channel_stats = [ChannelStats() for _ in cfg.can]
        # arbitration id -> (type, node, a command?, SAMPLES?), known ids only
        self._ids: dict[int, tuple[MessageType, int, bool, bool]] = {}
        # (channel, node) of expired sessions -> (not before ns, INFO back-off s): a node id that
        # never answered is not asked again sooner than its back-off, however often it is seen.
        self._retired: dict[tuple[int, int], tuple[int, float]] = {}

    def session(self, idx: int, node: int, now_ns: int | None = None) -> BoardSession | None:
        """The session of ``node`` on channel ``idx``, created on first sight; None while that node
        id is retired (it never completed INFO) or the channel has its fill of pending sessions."""
        key = (idx, node)
        sess = self.sessions.get(key)
        if sess is None:
            now_ns = time.time_ns() if now_ns is None else now_ns
            retired = self._retired.get(key)
            if retired is not None and now_ns < retired[0]:
                return None
            pending = sum(1 for (i, _), s in self.sessions.items() if i == idx and s.info is None)
            if pending >= MAX_PENDING_SESSIONS:
                return None
            sess = BoardSession(
                channel=idx,
                node=node,
                cfg=self.cfg,
                send=lambda msg, i=idx, n=node: self._send(i, n, msg),
                make_pipeline=self._pipeline_factory,
                created_ns=now_ns,
            )
            if retired is not None:
                sess.info_backoff_s = retired[1]  # the back-off survives expiry
                del self._retired[key]
            self.sessions[key] = sess
            log.info("board discovered on %s, node %d", self.cfg.can[idx].label, node)
            sess.request_info(now_ns)
        return sess

    def expire(self, now_ns: int) -> list[BoardSession]:
        """Drop sessions that have not completed INFO within ``PENDING_EXPIRY_S`` (random or
        corrupt identifiers create them); returns those dropped."""
        gone = []
        for key, sess in list(self.sessions.items()):
            if sess.info is None and now_ns - sess.created_ns > PENDING_EXPIRY_S * 1e9:
                del self.sessions[key]
                self._retired[key] = (now_ns + int(sess.info_backoff_s * 1e9), sess.info_backoff_s)
                self.channel_stats[key[0]].expired_sessions += 1
                log.info("node %d on %s never completed INFO; session dropped", key[1], self.cfg.can[key[0]].label)
                gone.append(sess)
        return gone

    def pending_sessions(self) -> int:
        return sum(1 for s in self.sessions.values() if s.info is None)

    def _online(self, sess: BoardSession) -> None:
        if self._on_online is not None:
            self._on_online(sess)
        else:
            sess.online = sess.info is not None

    def process(self, idx: int, batch: list[can.Message], arrival: int) -> list[tuple[BoardSession, list[State]]]:
        st = self.channel_stats[idx]
        label = self.cfg.can[idx].label
        st.frames += len(batch)
        samples: dict[int, tuple[list, list]] = {}
        published: list[tuple[BoardSession, list[State]]] = []
        ids = self._ids

        def flush(node: int) -> None:
            # SAMPLES of one board are estimated in one vectorised call, but never across another
            # frame of the same board: the result must not depend on where a batch happens to end.
            pending = samples.pop(node, None)
            if not pending:
                return
            sess = self.session(idx, node)
            if sess is None:
                st.unclaimed_frames += len(pending[0])
                return
            states = sess.on_samples(*pending)
            if states:
                if not sess.online:
                    self._online(sess)
                published.append((sess, states))

        for m in batch:
            if m.is_error_frame:
                st.error_frames += 1
                log.warning("CAN channel %s: error frame received", label)
                continue
            if m.is_extended_id or m.is_remote_frame:
                st.unknown_ids += 1
                continue
            arb = m.arbitration_id
            split = ids.get(arb)
            if split is None:
                try:
                    mtype, node = split_arbitration_id(arb)
                except UnknownFrameError:
                    st.unknown_ids += 1
                    log.warning("CAN channel %s: unknown identifier 0x%03X", label, arb)
                    continue
                # (what each frame asks of an identifier, once: an enum's hash is a Python call)
                split = ids[arb] = (mtype, node, mtype in COMMAND_TYPES, mtype is MessageType.SAMPLES)
            mtype, node, is_command, is_samples = split
            if is_command:
                st.foreign_commands += 1  # another host commanding the bus (or our own, recorded)
                continue
            t_ns = timestamp_us_ns(m.timestamp) if self._trust_timestamps else arrival_ns(m, arrival)
            sess = self.session(idx, node, t_ns)
            if sess is None:
                st.unclaimed_frames += 1
                continue
            if not m.is_fd:
                sess.counters.classic_frames += 1
                log.error(
                    "board %s sends CAN 2.0 frames (id 0x%03X); protocol v1 needs CAN FD — check the "
                    "board's and the interface's FD settings",
                    sess.name,
                    m.arbitration_id,
                )
                continue
            if is_samples:
                pend = samples.get(node)
                if pend is None:
                    pend = samples[node] = ([], [])
                pend[0].append(bytes(m.data))
                pend[1].append(t_ns)
                continue
            flush(node)
            try:
                _, msg = decode(m.arbitration_id, m.data)
            except DecodeError as err:
                sess.counters.decode_errors += 1
                log.warning("board %s: cannot decode %s frame: %s", sess.name, mtype.name, err)
                continue
            was_ready = sess.ready
            sess.on_message(msg, t_ns)
            if sess.ready and not was_ready:
                self._online(sess)
        for node in list(samples):
            flush(node)
        return published
