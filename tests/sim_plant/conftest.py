"""Fixtures of the plant tests; makes ``solenoid_sim`` importable from the source tree if it is
not installed (the plant needs nothing else from the project)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

try:
    import solenoid_sim  # noqa: F401
except ImportError:  # pragma: no cover - depends on the environment
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "device_sim" / "src"))

from solenoid_sim import Nonidealities, load_profile


@pytest.fixture(scope="session")
def profile():
    return load_profile("ds05a")


@pytest.fixture(scope="session")
def physics_only():
    """Converters ideal (no ADC/DAC/filter/supply effects), all physics on."""
    return Nonidealities().without_converters()
