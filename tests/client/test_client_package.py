"""The distribution: exactly two runtime dependencies, and importing it pulls no numba, scipy or service."""

from __future__ import annotations

import importlib.metadata
import re
import subprocess
import sys

import pytest

import solenoid_client


def test_declared_dependencies_are_exactly_protocol_and_zenoh():
    reqs = importlib.metadata.requires("solenoid-client") or []
    names = sorted(re.split(r"[\s<>=!~;\[]", r, maxsplit=1)[0].lower() for r in reqs)
    assert names == ["eclipse-zenoh", "solenoid-protocol"], reqs
    assert solenoid_client.__version__ == importlib.metadata.version("solenoid-client")


@pytest.mark.slow
def test_import_pulls_no_heavy_or_service_modules():
    code = (
        "import sys, solenoid_client\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
        "{'numba', 'scipy', 'matplotlib', 'solenoid_service', 'solenoid_sim'})\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""
