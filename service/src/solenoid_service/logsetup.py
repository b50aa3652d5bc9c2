"""Logging that fits journald and terminals, with rate-limited repeats.

Under systemd (``JOURNAL_STREAM`` or ``INVOCATION_ID`` set) records are written
as ``<N>logger: message`` — the ``<N>`` syslog priority prefix journald parses,
and no timestamp, because the journal adds its own. On a terminal a timestamp
is shown. :class:`RateLimitFilter` lets at most ``burst`` records with the same
(logger, message template) through per ``period_s`` and reports how many were
suppressed when the next one passes, so a stream of bad frames cannot flood the log.
"""

from __future__ import annotations

import logging
import os
import sys
import time

_SYSLOG_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3, logging.CRITICAL: 2}


class JournalFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        prio = _SYSLOG_PRIORITY.get(record.levelno, 6)
        return f"<{prio}>{record.name}: {super().format(record)}"


class RateLimitFilter(logging.Filter):
    def __init__(self, period_s: float = 10.0, burst: int = 5) -> None:
        super().__init__()
        self.period_s = period_s
        self.burst = burst
        self._state: dict[tuple[str, str], list] = {}

    def filter(self, record: logging.LogRecord) -> bool:
        key = (record.name, str(record.msg))
        now = time.monotonic()
        st = self._state.get(key)
        if st is None or now - st[0] >= self.period_s:
            suppressed = st[2] if st else 0
            self._state[key] = [now, 1, 0]
            if suppressed:
                record.msg = f"{record.msg} [{suppressed} similar messages suppressed]"
            return True
        st[1] += 1
        if st[1] <= self.burst:
            return True
        st[2] += 1
        return False


def under_systemd(env=None) -> bool:
    env = os.environ if env is None else env
    return bool(env.get("JOURNAL_STREAM") or env.get("INVOCATION_ID"))


def setup_logging(level: str = "info", stream=None) -> None:
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    handler = logging.StreamHandler(stream or sys.stderr)
    if under_systemd():
        handler.setFormatter(JournalFormatter("%(message)s"))
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(name)s: %(message)s"))
    handler.addFilter(RateLimitFilter())
    root.addHandler(handler)
    root.setLevel(getattr(logging, level.upper(), logging.INFO))
