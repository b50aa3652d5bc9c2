"""Controller commands on their way to the bus: coalesced, rate-limited, stoppable.

Zenoh callbacks only validate a command and :meth:`CommandQueue.submit` it; one
sender thread puts commands on the bus. Per board there is one *drive slot*
(current, force, voltage, off: the newest setpoint replaces one not yet sent,
which is counted as coalesced) and a short FIFO of configuration commands
(excitation, stream, clear_faults: each one matters, in order; when it is full
the command is refused). The sender sends at most one command per board every
``1 / rate_hz`` seconds, configuration before drive. So a client flooding
``cmd/current`` costs the bus at most ``rate_hz`` frames per second per board and
the ingest path never waits for command handling: a callback holds the queue's
lock for a few dictionary operations, never across a bus send.

:meth:`CommandQueue.close` is the safe stop: it takes the lock the sender holds
while it sends, marks the queue closed (later submits are refused, commands
still queued are dropped) and runs the caller's final action (drive-off) under
that lock, so no queued command can reach a board after it.

Knows nothing about boards or buses: keys are opaque, ``send(key, msgs)`` does
the I/O. The daemon supplies both.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field

log = logging.getLogger(__name__)

#: Configuration commands that may wait per board; beyond this a command is refused.
CONFIG_QUEUE_MAX = 8
DRIVE, CONFIG = "drive", "config"


@dataclass
class CommandStats:
    """Per-board counts (read by health; written under the queue's lock)."""

    submitted: int = 0
    coalesced: int = 0  # drive setpoints replaced by a newer one before they were sent
    sent: int = 0  # commands handed to the bus
    refused: dict = field(default_factory=dict)  # reason -> count

    def as_dict(self) -> dict:
        return {
            "submitted": self.submitted,
            "coalesced": self.coalesced,
            "forwarded": self.sent,
            "refused": dict(self.refused),
        }


@dataclass
class _Slot:
    drive: list | None = None
    config: collections.deque = field(default_factory=collections.deque)
    next_s: float = float("-inf")
    stats: CommandStats = field(default_factory=CommandStats)

    def pending(self) -> bool:
        return self.drive is not None or bool(self.config)


class CommandQueue:
    """Per-key command slots drained by one sender thread at most ``rate_hz`` per key.

    Parameters
    ----------
    send : callable(key, msgs) -> None
        Puts one command (a list of codec messages) on the bus. Called from the sender thread
        only, never with the queue's state lock held (with the send lock held: see :meth:`close`).
    rate_hz : float
        Most commands sent per key per second.
    """

    def __init__(
        self, send: Callable[[Hashable, list], None], rate_hz: float, clock: Callable[[], float] = time.monotonic
    ) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self._send = send
        self.interval_s = 1.0 / float(rate_hz)
        self._clock = clock
        self._cond = threading.Condition(threading.Lock())  # the slots
        self._send_lock = threading.Lock()  # held across a send, and by close()
        self._slots: dict[Hashable, _Slot] = {}
        self._closed = False
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------ producers (any thread)
    def submit(self, key: Hashable, kind: str, msgs: list) -> str | None:
        """Queue one validated command; ``None`` if queued, else the refusal reason."""
        with self._cond:
            slot = self._slots.get(key)
            if slot is None:
                slot = self._slots[key] = _Slot()
            if self._closed:
                self._count_refused(slot, "stopping")
                return "stopping"
            if kind == DRIVE:
                if slot.drive is not None:
                    slot.stats.coalesced += 1
                slot.drive = msgs
            else:
                if len(slot.config) >= CONFIG_QUEUE_MAX:
                    self._count_refused(slot, "queue_full")
                    return "queue_full"
                slot.config.append(msgs)
            slot.stats.submitted += 1
            self._start_locked()
            self._cond.notify()
        return None

    def attach(self, key: Hashable, stats: CommandStats) -> None:
        """Count ``key``'s commands in ``stats`` (an object its owner reports in health)."""
        with self._cond:
            slot = self._slots.get(key)
            if slot is None:
                self._slots[key] = _Slot(stats=stats)
            elif slot.stats is not stats:
                slot.stats = stats

    def coalesced(self, key: Hashable, n: int) -> None:
        """Count ``n`` drive commands superseded before they reached the queue."""
        with self._cond:
            slot = self._slots.get(key)
            if slot is None:
                slot = self._slots[key] = _Slot()
            slot.stats.coalesced += n

    def refused(self, key: Hashable, reason: str) -> None:
        """Count a command refused before it reached the queue (validation)."""
        with self._cond:
            slot = self._slots.get(key)
            if slot is None:
                slot = self._slots[key] = _Slot()
            self._count_refused(slot, reason)

    def stats(self, key: Hashable) -> dict:
        with self._cond:
            slot = self._slots.get(key)
            return slot.stats.as_dict() if slot is not None else CommandStats().as_dict()

    @staticmethod
    def _count_refused(slot: _Slot, reason: str) -> None:
        slot.stats.refused[reason] = slot.stats.refused.get(reason, 0) + 1

    # ------------------------------------------------------------ the sender
    def _start_locked(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="command-sender", daemon=True)
            self._thread.start()

    def _take_due(self) -> list[tuple[Hashable, list]] | None:
        """Wait until some key has a command due; take one per due key. ``None``: closed."""
        with self._cond:
            while True:
                if self._closed:
                    return None
                now = self._clock()
                due, wake = [], None
                for key, slot in self._slots.items():
                    if not slot.pending():
                        continue
                    if slot.next_s <= now:
                        if slot.config:
                            msgs = slot.config.popleft()
                        else:
                            msgs, slot.drive = slot.drive, None
                        slot.next_s = now + self.interval_s
                        due.append((key, msgs))
                    else:
                        wake = slot.next_s if wake is None else min(wake, slot.next_s)
                if due:
                    return due
                self._cond.wait(None if wake is None else max(0.0, wake - now))

    def _run(self) -> None:
        while True:
            due = self._take_due()
            if due is None:
                return
            with self._send_lock:
                if self._closed:  # close() ran while we waited for the lock: its drive-off was last
                    return
                for key, msgs in due:
                    try:
                        self._send(key, msgs)
                    except Exception:
                        log.exception("internal error sending a command")
            with self._cond:
                for key, _ in due:
                    self._slots[key].stats.sent += 1

    # ------------------------------------------------------------ stop
    def close(self, final: Callable[[], None] | None = None, timeout_s: float = 0.2) -> None:
        """Refuse and drop every command from now on; run ``final`` as the last send. Idempotent."""
        with self._send_lock:
            with self._cond:
                already = self._closed
                self._closed = True
                for slot in self._slots.values():
                    slot.drive = None
                    slot.config.clear()
                self._cond.notify_all()
            if final is not None and not already:
                final()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout_s)
