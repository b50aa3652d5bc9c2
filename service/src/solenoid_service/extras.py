"""Optional dependencies: the daemon needs neither rich nor matplotlib, the tools around it may.

``pip install 'solenoid-service[monitor]'`` brings rich (the monitor's live table, the calibration
progress bars), ``[plot]`` matplotlib (calibration and replay PNGs, ``solenoid-monitor --plot``),
``[all]`` both. A tool checks before it starts work, so a missing plotting library never costs a
finished calibration run.
"""

from __future__ import annotations

import importlib.util

from .errors import MissingExtraError

EXTRA_OF = {"rich": "monitor", "matplotlib": "plot"}


def available(module: str) -> bool:
    """Whether ``module`` can be imported (without importing it)."""
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def require(module: str, purpose: str) -> None:
    """Raise :class:`MissingExtraError` naming the extra when ``module`` is not installed."""
    if not available(module):
        raise MissingExtraError(
            f"{purpose} needs {module}, which is not installed: pip install 'solenoid-service[{EXTRA_OF[module]}]'"
        )
