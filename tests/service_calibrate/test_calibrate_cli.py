"""The ``solenoid-calibrate`` command line: help, version, refusals (exit 2), and the documented
two-process run (examples/calibration/README.md) with the simulator in its own process."""

import contextlib
import io
import random
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from solenoid_service import __version__
from solenoid_service.estimate.calfile import load_calibration
from solenoid_service.estimate.models import QuadraticCalibration
from solenoid_service.tools import calibrate

CALIBRATE = [sys.executable, "-m", "solenoid_service.tools.calibrate"]
SIM = [sys.executable, "-m", "solenoid_sim"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_main(*args: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = calibrate.main(list(args))
        except SystemExit as e:  # argparse's own refusals and --help exit through SystemExit
            rc = e.code
    return rc, out.getvalue(), err.getvalue()


def test_help_as_a_subprocess():
    p = subprocess.run([*CALIBRATE, "--help"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    for opt in (
        "--config",
        "--board",
        "--reference-key",
        "--reference-connect",
        "--mode",
        "--max-current-a",
        "--max-voltage-v",
        "--steps",
        "--settle-s",
        "--average-s",
        "--out",
        "--plot",
        "--table",
        "--version",
    ):
        assert opt in p.stdout
    assert "TRUTH v1" in p.stdout  # any reference sensor publishing that layout works


def test_version_as_a_subprocess():
    p = subprocess.run([*CALIBRATE, "--version"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0
    assert p.stdout.strip() == f"solenoid-calibrate {__version__}"


def test_bad_config_as_a_subprocess(tmp_path):
    p = subprocess.run(
        [*CALIBRATE, "--config", str(tmp_path / "missing.toml")], capture_output=True, text=True, timeout=60
    )
    assert p.returncode == 2
    assert p.stderr.count("\n") == 1 and "cannot read config" in p.stderr and "missing.toml" in p.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("[stream]\nrate_spss = 20000\n")
    p = subprocess.run([*CALIBRATE, "--config", str(bad)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert p.stderr.count("\n") == 1 and "rate_spss" in p.stderr


@pytest.mark.parametrize(
    "args, reason",
    [
        (["--steps", "0"], "--steps: must be in 2..100"),
        (["--steps", "many"], "expected an integer"),
        (["--settle-s", "-1"], "must be >= 0"),
        (["--average-s", "0"], "must be > 0"),
        (["--max-current-a", "nan"], "must be > 0"),
        (["--mode", "force"], "invalid choice"),
        (["--max-current-a", "5"], "above limits.current_a_max 0.4"),
        (["--mode", "voltage", "--max-voltage-v", "50"], "above limits.voltage_v_max 10.0"),
        (["--mode", "voltage", "--max-current-a", "0.1"], "--max-current-a needs --mode current"),
        (["--max-voltage-v", "2"], "--max-voltage-v needs --mode voltage"),
        (["--reference-connect", "127.0.0.1:7448"], "expected a Zenoh endpoint"),
        (["--reference-key", "a key"], "not a Zenoh key expression"),
        (["--out", "/nonexistent-dir/cal.toml"], "does not exist"),
        (["--plot", "/nonexistent-dir/cal.png"], "does not exist"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(args, reason):
    rc, out, err = run_main(*args)
    assert rc == 2
    assert err.count("\n") == 1, err  # one line saying why, no usage dump
    assert reason in err and err.startswith("solenoid-calibrate")
    assert out == ""


def test_no_board_is_a_runtime_failure(tmp_path):
    # Nobody on this channel: exit 1 (not 2), saying what was waited for.
    cfg = tmp_path / "lonely.toml"
    cfg.write_text(
        f'[[can]]\ninterface = "virtual"\nchannel = "nobody-{random.randrange(1 << 30)}"\n'
        f'options = {{ protocol = "CAN_FD" }}\n[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n'
    )
    rc, out, err = run_main("--config", str(cfg), "--online-timeout-s", "0.5", "--reference-connect", "none")
    assert rc == 1
    assert "no board online within" in err and "boards seen: none" in err


def test_documented_two_process_run(tmp_path):
    """examples/calibration/README.md: solenoid-sim in one process, solenoid-calibrate in another."""
    group = f"239.74.{random.randrange(1, 255)}.{random.randrange(1, 255)}"
    truth_port = free_port()
    sim = subprocess.Popen(
        [
            *SIM,
            "-i",
            "udp_multicast",
            "-c",
            group,
            "--bus-option",
            "hop_limit=0",
            "--zenoh-listen",
            f"tcp/127.0.0.1:{truth_port}",
            "--log-level",
            "WARNING",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        cfg = tmp_path / "calib.toml"
        # As documented, plus tolerance for a loaded CI host stalling the simulator process.
        cfg.write_text(
            f'[[can]]\ninterface = "udp_multicast"\nchannel = "{group}"\n'
            f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n'
            f"[estimation]\nstale_after_s = 3.0\n[keepalive]\nboard_watchdog_ms = 5000\n"
        )
        out = tmp_path / "sn100001.toml"
        p = subprocess.run(
            [
                *CALIBRATE,
                "--config",
                str(cfg),
                "--reference-connect",
                f"tcp/127.0.0.1:{truth_port}",
                "--steps",
                "3",
                "--settle-s",
                "0.35",
                "--average-s",
                "0.2",
                "--ramp-s",
                "0.1",
                "--online-timeout-s",
                "30",
                "--out",
                str(out),
            ],
            capture_output=True,
            text=True,
            timeout=90,
        )
    finally:
        sim.send_signal(signal.SIGINT)
        try:
            sim.wait(timeout=60)  # exit after SIGINT, on a loaded box
        except subprocess.TimeoutExpired:
            sim.kill()
            sim.wait()
    assert p.returncode == 0, p.stderr + p.stdout + "\nsimulator: " + sim.stderr.read()
    assert "step  7/7 down" in p.stdout and "wrote" in p.stdout
    cal = load_calibration(out)
    assert isinstance(cal.position, QuadraticCalibration)
    assert Path(out.with_suffix(".png")).stat().st_size > 20000
