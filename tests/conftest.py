"""Suite-wide switches: the tests marked ``long`` run only when asked.

``make test`` has to stay well under 10 minutes on a busy 2-core box. The exhaustive and
minutes-long tests (the e2e fault suite beyond its representative faults, the bench's fault and
soak smoke rows, a second multi-host layout, ...) carry ``@pytest.mark.long`` and are deselected
unless ``SOLENOID_LONG_TESTS=1`` (``make test-long`` sets it and runs everything). Each feature they
cover keeps a default-run test that fails when the feature is missing; README "The two commands"
lists what is left to ``make test-long`` and why.

A long test may name its own older switch too, ``@pytest.mark.long(env="SOLENOID_SELFCAL_SIM_TESTS")``:
then either variable set to 1 runs it.
"""

from __future__ import annotations

import os

import pytest

LONG_ENV = "SOLENOID_LONG_TESTS"
_LEFT = pytest.StashKey[int]()


def _wanted(item: pytest.Item) -> bool:
    mark = item.get_closest_marker("long")
    if mark is None or os.environ.get(LONG_ENV) == "1":
        return True
    own = mark.kwargs.get("env")
    return own is not None and os.environ.get(own) == "1"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    keep = [it for it in items if _wanted(it)]
    left = [it for it in items if not _wanted(it)]
    if left:
        # deselected rather than skipped: -ra would otherwise list each of them on every run
        config.hook.pytest_deselected(items=left)
        items[:] = keep
    config.stash[_LEFT] = len(left)


def pytest_terminal_summary(terminalreporter, exitstatus, config: pytest.Config) -> None:
    n = config.stash.get(_LEFT, 0)
    if n:
        terminalreporter.write_line(
            f"{n} tests marked long were not run (deselected): {LONG_ENV}=1 or `make test-long` runs them"
        )
