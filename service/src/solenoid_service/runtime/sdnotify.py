"""systemd notify protocol (sd_notify) without libsystemd.

Messages are datagrams of ``KEY=value`` lines sent to the AF_UNIX socket named
by ``NOTIFY_SOCKET`` (a leading ``@`` means the abstract namespace). When the
variable is unset every call is a no-op, so the daemon runs the same way from a
terminal. ``watchdog_interval_s()`` reads ``WATCHDOG_USEC`` (and honours
``WATCHDOG_PID``) and returns how often to ping: half the period, as sd_watchdog_enabled(3)
recommends.
"""

from __future__ import annotations

import os
import socket


class SystemdNotifier:
    def __init__(self, env: dict[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        self._addr = env.get("NOTIFY_SOCKET") or None
        self._sock: socket.socket | None = None
        if self._addr:
            if self._addr.startswith("@"):
                self._addr = "\0" + self._addr[1:]
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        usec = env.get("WATCHDOG_USEC")
        pid = env.get("WATCHDOG_PID")
        self._watchdog_s: float | None = None
        if usec and (not pid or pid == str(os.getpid())):
            try:
                v = int(usec)
                self._watchdog_s = v / 1e6 if v > 0 else None
            except ValueError:
                self._watchdog_s = None

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def watchdog_interval_s(self) -> float | None:
        return None if self._watchdog_s is None else self._watchdog_s / 2.0

    def notify(self, **fields: str | int) -> bool:
        """Send ``KEY=value`` lines (keys upper-cased); False if no socket or the send failed."""
        if self._sock is None:
            return False
        msg = "\n".join(f"{k.upper()}={v}" for k, v in fields.items()).encode()
        try:
            self._sock.sendto(msg, self._addr)
            return True
        except OSError:
            return False

    def ready(self, status: str | None = None) -> bool:
        return self.notify(READY=1, **({"STATUS": status} if status else {}))

    def watchdog(self) -> bool:
        return self.notify(WATCHDOG=1)

    def status(self, text: str) -> bool:
        return self.notify(STATUS=text)

    def stopping(self) -> bool:
        return self.notify(STOPPING=1)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
