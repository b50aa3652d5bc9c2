"""The daemon runs without rich and matplotlib; the tools that need one say which extra to install.

The subprocesses get a ``sitecustomize`` on PYTHONPATH that makes both libraries unimportable
(a meta-path finder refusing them), as on a host that installed ``solenoid-service`` without extras.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent
BOUND_S = 60.0

BLOCKER = '''
import sys

class _Blocked:
    """Refuses rich and matplotlib, as if not installed."""
    BLOCKED = ("rich", "matplotlib")

    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in self.BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r} (blocked by the test)", name=name)
        return None

sys.meta_path.insert(0, _Blocked())
'''


@pytest.fixture
def env(tmp_path):
    site = tmp_path / "block"
    site.mkdir()
    (site / "sitecustomize.py").write_text(BLOCKER)
    return {**os.environ, "PYTHONPATH": str(site)}


def run(argv, env, **kw):
    return subprocess.run(argv, env=env, capture_output=True, text=True, timeout=BOUND_S, **kw)


def test_the_blocker_blocks(env):
    p = run([sys.executable, "-c", "import rich"], env)
    assert p.returncode != 0 and "blocked by the test" in p.stderr
    p = run([sys.executable, "-c", "import matplotlib"], env)
    assert p.returncode != 0 and "blocked by the test" in p.stderr


@pytest.mark.slow
def test_daemon_entry_points_import_without_rich_and_matplotlib(env):
    code = (
        "import sys\n"
        "import solenoid_service, solenoid_service.cli\n"
        "import solenoid_service.runtime.service, solenoid_service.runtime.pipeline\n"
        "import solenoid_service.tools.replay, solenoid_service.tools.monitor, solenoid_service.tools.calibrate\n"
        "import solenoid_service.runtime.zenoh_io, solenoid_service.runtime.canbus, solenoid_service.runtime.session\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('rich', 'matplotlib')]\n"
        "assert not bad, bad\n"
    )
    p = run([sys.executable, "-c", code], env)
    assert p.returncode == 0, p.stderr
    p = run([str(BIN / "solenoid-service"), "--help"], env)
    assert p.returncode == 0 and "--record" in p.stdout, p.stderr


@pytest.mark.slow
def test_daemon_runs_without_rich_and_matplotlib(env, tmp_path):
    cfg = tmp_path / "svc.toml"
    cfg.write_text('[[can]]\ninterface = "virtual"\nchannel = "no-extras"\n[zenoh]\nlisten = ["tcp/127.0.0.1:17525"]\n')
    log = tmp_path / "service.log"
    with open(log, "w") as out:
        proc = subprocess.Popen(
            [str(BIN / "solenoid-service"), "--config", str(cfg), "--log-level", "info"],
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
        try:
            deadline = time.monotonic() + BOUND_S
            while time.monotonic() < deadline and "CAN channel" not in log.read_text() and proc.poll() is None:
                time.sleep(0.05)
            assert proc.poll() is None and "CAN channel" in log.read_text(), log.read_text()
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(BOUND_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
    text = log.read_text()
    assert proc.returncode == 0 and "stopped" in text and "Traceback" not in text, text


@pytest.mark.parametrize(
    "argv",
    [
        ["solenoid-monitor", "--plot", "position_m"],
        ["solenoid-calibrate"],
        ["solenoid-service", "replay", "no-such-recording.blf", "--out", "est.npz"],
    ],
)
@pytest.mark.slow
def test_tools_name_the_extra_they_need(env, tmp_path, argv):
    p = run([str(BIN / argv[0]), *argv[1:]], env, cwd=tmp_path)
    assert p.returncode == 2, p.stdout + p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "pip install 'solenoid-service[plot]'" in lines[0], p.stderr
    assert "Traceback" not in p.stderr


@pytest.mark.slow
def test_monitor_json_runs_without_rich(env):
    # --json and --plain never need rich (the live table, on a terminal, falls back to them)
    p = run(
        [str(BIN / "solenoid-monitor"), "--json", "--duration", "0.5", "--zenoh-connect", "tcp/127.0.0.1:17526"], env
    )
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr


def test_bench_has_a_version():
    from importlib.metadata import version

    p = subprocess.run([str(BIN / "solenoid-bench"), "--version"], capture_output=True, text=True, timeout=BOUND_S)
    assert p.returncode == 0 and p.stdout.strip() == f"solenoid-bench {version('solenoid-bench')}", p.stdout
