"""A real in-process service on a python-can ``virtual`` bus, fake boards pumped in real time, loopback Zenoh.

The fake boards (tests/service_core/fakeboard.py) are ideal R-L coils that the service learns only
from their INFO; a pump thread streams each one's SAMPLES at its own rate (200 samples every 10 ms =
20 kS/s), sends a heartbeat every 50 ms and answers commands, as a board's firmware would. A board
can be paused (it falls silent: the service takes it offline) and resumed.
"""

from __future__ import annotations

import socket
import threading
import time

import can
import zenoh

from solenoid_protocol.zenoh_config import loopback_config
from solenoid_service.config import parse_config
from solenoid_service.runtime.service import Service

from ..service_core.fakeboard import FakeBoard

PUMP_PERIOD_S = 0.01
FRAMES_PER_PUMP = 10  # 10 frames x 20 samples / 20 kS/s = 10 ms of signal per 10 ms tick


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def zenoh_peer(listen: str) -> zenoh.Session:
    """A loopback-only session of the test itself, to publish what a service would not.

    It listens on ``listen`` and the client under test connects to it as well as to the service:
    peers do not forward one another's traffic, so it must be a direct neighbour of the client.
    """
    return zenoh.open(loopback_config(listen=[listen]))


def wait_for(pred, timeout_s: float = 10.0) -> bool:
    """Poll a condition with a generous bound (a busy 2-core CI box); True once it holds."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return bool(pred())


class Rig:
    def __init__(
        self,
        name: str,
        boards: tuple[tuple[int, int], ...] = ((1, 4242),),
        keepalive: dict | None = None,
        active: tuple[int, ...] | None = None,
    ) -> None:
        chan = f"client-{name}"
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self._buses = [can.Bus(interface="virtual", channel=chan, receive_own_messages=False)]
        self.cfg = parse_config(
            {
                "can": [{"interface": "virtual", "channel": chan}],
                "zenoh": {"listen": [self.endpoint]},
                "keepalive": keepalive or {"mode": "controller"},
            }
        )
        self.svc = Service(self.cfg, buses=[self._buses[0]])
        self.boards: dict[int, FakeBoard] = {}
        for node, serial in boards:
            bus = can.Bus(interface="virtual", channel=chan, receive_own_messages=False)
            self._buses.append(bus)
            self.boards[serial] = FakeBoard(bus, node=node, serial=serial)
        self.active = set(self.boards if active is None else active)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._pump = threading.Thread(target=self._run, name="fake-boards", daemon=True)

    def start(self) -> Rig:
        self.svc.start()
        self._pump.start()
        return self

    def _run(self) -> None:
        tick = 0
        next_t = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                for serial, b in self.boards.items():
                    if serial not in self.active:
                        b.poll()  # a silent board still listens
                        continue
                    if tick % 5 == 0:
                        b.status()
                    b.frames(FRAMES_PER_PUMP)
                    b.poll()
            tick += 1
            next_t += PUMP_PERIOD_S
            # paced to the wall clock like a board's crystal; a late tick is not made up twice over
            next_t = max(next_t, time.monotonic() - 5 * PUMP_PERIOD_S)
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def set_active(self, serial: int, active: bool) -> None:
        with self._lock:
            (self.active.add if active else self.active.discard)(serial)

    def commands(self, serial: int, kind: type | None = None) -> list:
        with self._lock:
            cmds = list(self.boards[serial].commands)
        return [c for c in cmds if kind is None or isinstance(c, kind)]

    def close(self) -> None:
        self._stop.set()
        if self._pump.is_alive():
            self._pump.join(5.0)
        self.svc.stop()
        for b in self._buses:
            b.shutdown()
