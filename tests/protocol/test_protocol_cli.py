"""The solenoid-protocol command and the decode benchmark, run as subprocesses so they stay true."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from proto_strategies import REPO

from solenoid_protocol import __version__, busload, codec

pytestmark = pytest.mark.slow  # slow throughout (a ~3 s+ module fixture or every test): not in test-fast


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "solenoid_protocol", *args], capture_output=True, text=True, timeout=60
    )


def test_version_and_help():
    r = _cli("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"solenoid-protocol {__version__} (protocol v1)"
    r = _cli("--help")
    assert r.returncode == 0
    for sub in ("dbc-path", "busload", "decode"):
        assert sub in r.stdout


def test_console_script_is_installed():
    script = Path(sys.executable).with_name("solenoid-protocol")
    if not script.exists():
        pytest.skip("package not installed with its console script")
    r = subprocess.run([str(script), "--version"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "protocol v1" in r.stdout


def test_dbc_path():
    r = _cli("dbc-path")
    assert r.returncode == 0 and Path(r.stdout.strip()) == Path(codec.dbc_path()) and Path(r.stdout.strip()).is_file()


def test_busload_prints_the_table():
    r = _cli("busload")
    assert r.returncode == 0 and r.stdout == busload.load_table_markdown()
    r = _cli("busload", "--stream-rate", "10000", "--max-load", "0.5")
    assert r.returncode == 0 and r.stdout == busload.load_table_markdown(10_000, 0.5)


def test_decode_text_and_json():
    # CMD_SET_DRIVE to node 1, current mode, 5000 * 2e-05 A = 0.1 A
    r = _cli("decode", "081", "0200000088130000")
    assert r.returncode == 0, r.stderr
    assert "CMD_SET_DRIVE" in r.stdout and "node 1" in r.stdout and "current_setpoint_a = 0.1 A" in r.stdout
    r = _cli("decode", "0x081", "02 00 00 00 88 13 00 00", "--json")
    assert json.loads(r.stdout) == {
        "message": "CMD_SET_DRIVE",
        "page": None,
        "node_id": 1,
        "fields": {"drive_mode": 2, "voltage_setpoint_v": 0.0, "current_setpoint_a": 0.1},
    }


@pytest.mark.parametrize(
    "args, status, reason",
    [
        (("decode", "zz", "00"), 2, "not a hexadecimal identifier"),
        (("decode", "081", "0g"), 2, "not a hexadecimal payload"),
        (("decode", "081"), 2, "give both ID and HEX, or neither"),
        (("decode", "203", "0011"), 1, "expected 64 data bytes, got 2"),
        (("decode", "7ff", "00"), 1, "unknown arbitration id 0x7FF"),
        (("busload", "--max-load", "2"), 2, "must be in (0, 1]"),
        (("frobnicate",), 2, "invalid choice"),
        ((), 2, "required"),
    ],
)
def test_bad_arguments_exit_non_zero_with_one_line(args, status, reason):
    r = _cli(*args)
    assert r.returncode == status
    assert r.stdout == ""
    assert len(r.stderr.strip().splitlines()) == 1 and reason in r.stderr


def test_bench_decode_tiny_run(tmp_path):
    # Keeps bench/bench_decode.py from rotting; asserts no timing (that is the full run's job).
    out = tmp_path / "decode.json"
    r = subprocess.run(
        [
            sys.executable,
            str(REPO / "bench" / "bench_decode.py"),
            "--frames",
            "200",
            "--min-time-s",
            "0.001",
            "--output",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    report = json.loads(out.read_text())
    results = report["results"]
    assert {x["name"] for x in results} == {"batch", "batch_bytes", "per_frame", "per_frame_cantools"}
    assert all(x["unit"] == "frames/s" and x["value"] > 0 for x in results)
    assert report["git_rev"] and report["cpu_model"] and report["frames"] == 200
    assert "frames/s" in r.stdout
