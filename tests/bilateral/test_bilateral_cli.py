"""solenoid-bilateral's command line: --help, --version, and a one-line non-zero exit on bad arguments."""

from __future__ import annotations

import subprocess
import sys

import pytest

CMD = [sys.executable, "-m", "solenoid_client.bilateral.cli"]


def _run(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([*CMD, *args], capture_output=True, text=True, timeout=timeout_s)


@pytest.mark.slow
def test_help_and_version():
    r = _run("--help")
    assert r.returncode == 0 and "--master" in r.stdout and "--gains" in r.stdout and "SIGUSR1" in r.stdout
    r = _run("--version")
    assert r.returncode == 0 and r.stdout.startswith("solenoid-bilateral ")


@pytest.mark.parametrize(
    "args, words",
    [
        ((), "required"),
        (("--master", "sn1", "--slave", "sn1"), "two boards"),
        (("--master", "sn1", "--slave", "a/b"), "board name"),
        (("--master", "sn1", "--slave", "sn2", "--duration", "-1"), "--duration"),
        (("--master", "sn1", "--slave", "sn2", "--gains", "/nonexistent/g.toml"), "cannot read gains file"),
        (("--master", "sn1", "--slave", "sn2", "--inject-delay-ms", "nan"), "--inject-delay-ms"),
        (("--master", "sn1", "--slave", "sn2", "--inject-delay-ms", "-2"), "--inject-delay-ms"),
    ],
)
@pytest.mark.slow
def test_bad_arguments_exit_non_zero_with_one_line(args, words):
    r = _run(*args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], r.stderr


def test_bad_gains_value(tmp_path):
    g = tmp_path / "g.toml"
    g.write_text("[gains]\nkf = 'a lot'\n")
    r = _run("--master", "sn1", "--slave", "sn2", "--gains", str(g))
    assert r.returncode == 2 and "kf" in r.stderr and len(r.stderr.strip().splitlines()) == 1
