"""How many examples a hypothesis test tries: its stated budget in ``make test-long``, a quarter of it
(at least MIN_EXAMPLES) in ``make test``.

A test states the budget it is written for, ``settings(max_examples=examples(150), ...)``. The
default run keeps every property test and its strategies (a broken property still fails within the
first few examples almost always: hypothesis tries the boundary values first and shrinks), but
``make test`` must stay well under 10 minutes on 2 cores, and the property tests were a minute and a
half of it. ``SOLENOID_LONG_TESTS=1`` (``make test-long``) or ``SOLENOID_HYPOTHESIS_PROFILE=ci-long``
runs the full budgets.
"""

from __future__ import annotations

import os

MIN_EXAMPLES = 10
FULL = os.environ.get("SOLENOID_LONG_TESTS") == "1" or os.environ.get("SOLENOID_HYPOTHESIS_PROFILE") == "ci-long"


def examples(n: int) -> int:
    """``n`` in the full run, else a quarter of it (never fewer than MIN_EXAMPLES, never more than ``n``)."""
    return n if FULL else min(n, max(MIN_EXAMPLES, n // 4))
