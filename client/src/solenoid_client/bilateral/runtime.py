"""The bilateral controller's I/O: STATE in from :mod:`solenoid_client`, commands and telemetry out.

Event-driven: every STATE callback (Zenoh's thread) runs :meth:`BilateralCore.on_state` under one
lock and sends what it returns at once, as fire-and-forget puts (``reply=False``; a query round
trip is ~8 ms under load, longer than the 1 ms period). A timer thread calls
:meth:`BilateralCore.poll` every ``poll_period_s`` (the missing-state rule and the ``off`` re-sends)
and publishes the telemetry every ``telemetry_period_s`` on
:func:`solenoid_protocol.payloads.bilateral_key`. The control law, its bounds and its deadlines
are in :mod:`solenoid_client.bilateral.core`; nothing here decides anything.
"""

from __future__ import annotations

import collections
import functools
import gc
import json
import logging
import math
import threading
import time
from typing import Any

from solenoid_protocol import payloads as pl
from solenoid_protocol.payloads import State

from ..client import Board, Client
from ..errors import BoardOffline, ClientClosed, ClientError
from .core import ROLES, ActuatorModel, BilateralCore, Command, Gains, SafetyConfig, StepResult

log = logging.getLogger(__name__)

__all__ = ["BilateralRuntime", "telemetry_payload"]


def _quantiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p99": None, "max": None}
    v = sorted(values)
    return {"p50": v[len(v) // 2], "p99": v[min(len(v) - 1, int(0.99 * len(v)))], "max": v[-1]}


def telemetry_payload(snapshot: dict[str, Any], window: dict[str, Any]) -> bytes:
    """The telemetry JSON (PROTOCOL.md section 6): the core's snapshot plus the window's figures."""
    return json.dumps({"version": 1, **snapshot, "window": window}, allow_nan=False).encode()


class _Window:
    """Figures over one telemetry period: tracking errors, loop timing, saturation."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.x_err_sq = 0.0
        self.f_sum_sq = 0.0
        self.n = 0
        self.x_err_max = 0.0
        self.loop_s: list[float] = []  # state arrival -> last command handed to Zenoh
        self.gc_pause_max_s = 0.0  # the longest cyclic garbage collection in this process
        self.age_s: list[float] = []  # physical instant of the state -> its arrival
        self.saturated = {r: 0 for r in ROLES}

    def add(self, core: BilateralCore, loop_s: float, age_s: float, sat_before: dict[str, int]) -> None:
        if math.isfinite(core.x_error_m):
            self.x_err_sq += core.x_error_m**2
            self.f_sum_sq += core.f_sum_n**2
            self.x_err_max = max(self.x_err_max, abs(core.x_error_m))
            self.n += 1
        self.loop_s.append(loop_s)
        self.age_s.append(age_s)
        for r in ROLES:
            self.saturated[r] += core.ch[r].saturated - sat_before[r]

    def figures(self) -> dict[str, Any]:
        return {
            "steps": self.n,
            "x_error_rms_m": math.sqrt(self.x_err_sq / self.n) if self.n else None,
            "x_error_max_m": self.x_err_max if self.n else None,
            "f_sum_rms_n": math.sqrt(self.f_sum_sq / self.n) if self.n else None,
            "loop_s": _quantiles(self.loop_s),
            "state_age_s": _quantiles(self.age_s),
            "saturated_steps": dict(self.saturated),
            "gc_pause_max_s": self.gc_pause_max_s,
        }


class BilateralRuntime:
    """Runs a :class:`BilateralCore` between two boards of a :class:`solenoid_client.Client`.

    Parameters
    ----------
    client : Client
    master, slave : str
        Board names (``sn<serial>``).
    gains, safety : Gains, SafetyConfig
    name : str
        The controller's name in its telemetry key.
    telemetry_period_s : float
    inject_delay_s : float
        Extra one-way delay added to every command on its way out (a test of the loop's delay
        margin, the bench's ``bilateral`` row): a sender thread puts each command ``inject_delay_s``
        after the law produced it, in order. 0 (the default) sends from the STATE callback at once.
    """

    def __init__(
        self,
        client: Client,
        master: str,
        slave: str,
        gains: Gains = Gains(),
        safety: SafetyConfig = SafetyConfig(),
        name: str = "default",
        telemetry_period_s: float = 0.02,
        inject_delay_s: float = 0.0,
    ) -> None:
        if not (math.isfinite(inject_delay_s) and 0.0 <= inject_delay_s <= 1.0):
            raise ValueError(f"inject_delay_s must be in [0, 1] s, got {inject_delay_s!r}")
        self.client = client
        self.boards: dict[str, Board] = {"master": client.board(master), "slave": client.board(slave)}
        self.gains, self.safety = gains, safety
        self.name = name
        self.telemetry_key = pl.bilateral_key(name, client.prefix)
        self.telemetry_period_s = telemetry_period_s
        self.core: BilateralCore | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._window = _Window()
        self._send_errors = 0
        self._bad_payloads = 0
        self._subs: list[Any] = []
        self.inject_delay_s = inject_delay_s
        # (due monotonic time, role, command), FIFO: a constant delay keeps them in order
        self._delayed: collections.deque[tuple[float, str, Command]] = collections.deque()
        self._delayed_cond = threading.Condition()
        self._sender: threading.Thread | None = None
        self._gc_t0: float | None = None

    # ------------------------------------------------------------------ setup
    def connect(self, timeout_s: float = 10.0) -> BilateralCore:
        """Wait for both boards, read their calibrations, subscribe. Returns the core."""
        models = {}
        for role, board in self.boards.items():
            self.client.wait_for_board(board.name, timeout_s=timeout_s)
            models[role] = ActuatorModel.from_info(board.info())
        self.core = BilateralCore(models["master"], models["slave"], self.gains, self.safety)
        by_name = {b.name: r for r, b in self.boards.items()}
        self._subs.append(self.client.on_board(lambda name, online: self._on_board(by_name.get(name), online)))
        for role, board in self.boards.items():
            self._subs.append(
                board.on_state(functools.partial(self._on_state, role), functools.partial(self._on_bad_payload, role))
            )
        # Everything made so far (modules, the session, the models) lives as long as the process:
        # out of the cyclic collector's sight, its full collections scan only what the loop makes,
        # a few ms shorter each, and a pause is a missing state at 1 kHz (the 10 ms bound).
        gc.collect()
        gc.freeze()
        return self.core

    def _gc_timer(self, phase: str, info: dict) -> None:
        # gc.callbacks: runs in whichever thread collects, possibly inside _on_state (self._lock
        # held), so no lock here; a float's max under the GIL is enough for a diagnostic.
        if phase == "start":
            self._gc_t0 = time.perf_counter()
        elif self._gc_t0 is not None:
            d = time.perf_counter() - self._gc_t0
            self._gc_t0 = None
            if d > self._window.gc_pause_max_s:
                self._window.gc_pause_max_s = d

    # ------------------------------------------------------------------ events
    def _on_state(self, role: str, state: State) -> None:
        t0 = time.monotonic()
        wall = time.time_ns()
        with self._lock:
            core = self.core
            if core is None:
                return
            sat = {r: core.ch[r].saturated for r in ROLES}
            steps = core.steps
            res = core.on_state(role, state, t0, wall)
            self._send(res)
            if core.steps != steps:
                self._window.add(core, time.monotonic() - t0, (wall - state.t_ns) * 1e-9, sat)

    def _on_bad_payload(self, role: str, err: Exception) -> None:
        if isinstance(err, BoardOffline):
            # the stream's view of the token going; on_board trips the core on the same event
            with self._lock:
                if self.core is not None:
                    self._send(self.core.set_online(role, False, time.monotonic()))
            return
        # A STATE of a wrong version or length carries no number to act on: the missing-state
        # rule trips if no good state follows. Rate-limited: it may come at 1 kHz.
        self._bad_payloads += 1
        if self._bad_payloads in (1, 10, 100) or self._bad_payloads % 1000 == 0:
            log.warning("%s: undecodable STATE (%d so far): %s", role, self._bad_payloads, err)

    def _on_board(self, role: str | None, online: bool) -> None:
        if role is None:
            return
        with self._lock:
            if self.core is not None:
                self._send(self.core.set_online(role, online, time.monotonic()))

    def _send(self, res: StepResult) -> None:
        if self.inject_delay_s > 0 and res.commands:
            due = time.monotonic() + self.inject_delay_s
            with self._delayed_cond:
                self._delayed.extend((due, role, cmd) for role, cmd in res.commands.items())
                self._delayed_cond.notify()
            return
        for role, cmd in res.commands.items():
            self._send_one(role, cmd)

    def _delayed_sender(self) -> None:
        while True:
            with self._delayed_cond:
                while not self._delayed and not self._stop.is_set():
                    self._delayed_cond.wait(0.1)
                if not self._delayed:
                    return  # stopped, queue drained
                due, role, cmd = self._delayed[0]
                wait = due - time.monotonic()
                if wait > 0:
                    self._delayed_cond.wait(wait)
                    continue
                self._delayed.popleft()
            self._send_one(role, cmd)

    def _send_one(self, role: str, cmd: Command) -> None:
        board = self.boards[role]
        try:
            if cmd.verb == "off":
                board.off(reply=False)
            else:
                board.command("force", {"force_n": cmd.force_n}, reply=False)
        except BoardOffline:
            pass  # the liveliness callback trips the core
        except ClientClosed:
            pass  # stopping: a state that raced the session's close; the boards' watchdogs hold them safe
        except ClientError as err:
            self._send_errors += 1
            if self._send_errors in (1, 10, 100) or self._send_errors % 1000 == 0:
                log.error("%s: command failed (%d so far): %s", role, self._send_errors, err)

    # ------------------------------------------------------------------ the loop
    def rearm(self) -> None:
        with self._lock:
            if self.core is not None:
                self.core.rearm()

    def stop(self) -> None:
        self._stop.set()

    def run(self, duration_s: float | None = None) -> None:
        """Poll and publish until :meth:`stop` (or ``duration_s``); both drives off on the way out."""
        if self.core is None:
            raise RuntimeError("BilateralRuntime.run before connect")
        period = self.safety.poll_period_s
        end = math.inf if duration_s is None else time.monotonic() + duration_s
        next_tel = time.monotonic() + self.telemetry_period_s
        pub = self.client.session.declare_publisher(self.telemetry_key, encoding=pl.JSON_ENCODING)
        gc.callbacks.append(self._gc_timer)
        if self.inject_delay_s > 0:
            self._sender = threading.Thread(target=self._delayed_sender, name="bilateral-delay", daemon=True)
            self._sender.start()
        try:
            while not self._stop.wait(period):
                now = time.monotonic()
                if now >= end:
                    break
                with self._lock:
                    self._send(self.core.poll(now))
                    if now >= next_tel:
                        next_tel = now + self.telemetry_period_s
                        body = telemetry_payload(self.core.snapshot(), self._window.figures())
                        self._window.reset()
                    else:
                        body = None
                if body is not None:
                    pub.put(body)
        finally:
            if self._gc_timer in gc.callbacks:
                gc.callbacks.remove(self._gc_timer)
            for s in self._subs:
                s.close()
            self._subs.clear()
            self._stop.set()
            if self._sender is not None:
                with self._delayed_cond:
                    self._delayed.clear()  # the final off below supersedes whatever is queued
                    self._delayed_cond.notify()
                self._sender.join(2.0)
            for role in ROLES:
                self._send_one(role, Command("off"))
            pub.undeclare()
