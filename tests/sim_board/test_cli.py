"""``solenoid-sim`` as a subprocess: --help/--version, bad arguments, and a short run over
``udp_multicast`` (hop limit 0, inside the test network namespace) with truth on loopback Zenoh,
stopped by SIGTERM. Every process started here is stopped here, by PID."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import can
import numpy as np
import pytest
from conftest import Host

from solenoid_protocol import codec, payloads
from solenoid_protocol.codec import BoardState, MessageType

PY = sys.executable
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}
for _k in [k for k in ENV if k.startswith("CAN_")]:  # the tests say what bus they want
    del ENV[_k]


def run_cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "solenoid_sim", *args], capture_output=True, text=True, timeout=timeout, env=ENV)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_help_and_version():
    r = run_cli("--help")
    assert r.returncode == 0
    for opt in (
        "--interface",
        "--channel",
        "--no-fd",
        "--bitrate",
        "--data-bitrate",
        "--nodes",
        "--boards",
        "--profile",
        "--scenario",
        "--set",
        "--realtime",
        "--fast",
        "--duration",
        "--seed",
        "--no-adc-noise",
        "--truth",
        "--no-truth",
        "--zenoh-config",
        "--zenoh-listen",
        "--zenoh-connect",
        "--truth-file",
        "--log-level",
        "--autostream",
        "--drive",
    ):
        assert opt in r.stdout, opt
    r = run_cli("--version")
    assert r.returncode == 0 and r.stdout.startswith("solenoid-sim ") and "protocol 1" in r.stdout


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--nodes", "1,40"], "0..31"),
        (["--stream-rate", "12345"], "stream rate"),
        (["--fast"], "--duration"),
        (["--drive", "spin:3"], "drive mode"),
        (["--scenario", "nonexistent", "--fast", "--duration", "1", "-i", "virtual", "--no-truth"], "unknown scenario"),
        (["--set", "a=1"], "--set needs --scenario"),
        (["-i", "no_such_backend", "-c", "x", "--no-truth", "--fast", "--duration", "1"], "no_such_backend"),
        (["--zenoh-listen", "tcp/0.0.0.0:7448"], "'tcp/0.0.0.0:7448' is not on the loopback"),  # every interface
        (["--zenoh-connect", "tcp/192.168.1.5:7447"], "beyond loopback needs --zenoh-config"),
    ],
)
def test_bad_arguments_exit_nonzero_with_one_line(args, needle, capsys):
    from solenoid_sim.cli import main

    try:
        code = main(args)
    except SystemExit as exc:
        code = exc.code
    assert code not in (0, None)
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], lines


@pytest.mark.slow
def test_bad_argument_from_the_console_script():
    r = run_cli("--boards", "0")
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "--boards" in r.stderr


@pytest.mark.slow
def test_fast_run_writes_truth_file(tmp_path):
    path = tmp_path / "truth.npz"
    r = run_cli(
        "-i",
        "virtual",
        "-c",
        "cli-fast",
        "--fast",
        "--duration",
        "0.3",
        "--no-truth",
        "--truth-file",
        str(path),
        "--boards",
        "2",
        "--scenario",
        "weight",
        "--set",
        "start_s=0.1",
        "--scenario-drive",
        "--log-level",
        "WARNING",
    )
    assert r.returncode == 0, r.stderr
    from solenoid_sim.truth import load_truth_file

    data = load_truth_file(path)
    assert sorted(data) == ["sn100001", "sn100002"]
    d = data["sn100001"]
    assert d["sample_index"].size == 6000  # 0.3 s at 20 kS/s
    assert d["force_ext_n"][-1000:].mean() == pytest.approx(4.0e-3 * 9.80665, rel=0.05)  # the 4 g weight


@pytest.mark.slow
def test_short_run_over_udp_multicast_with_zenoh_truth(mcast_channel):
    import zenoh

    from solenoid_sim.truth import zenoh_config

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen(
        [
            PY,
            "-m",
            "solenoid_sim",
            "-i",
            "udp_multicast",
            "-c",
            mcast_channel,
            "--bus-option",
            "hop_limit=0",
            "--nodes",
            "3,4",
            "--autostream",
            "--drive",
            "current:0.08",
            "--zenoh-listen",
            endpoint,
            "--log-level",
            "INFO",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
    )
    bus = can.Bus(interface="udp_multicast", channel=mcast_channel, hop_limit=0)
    host = Host(bus)
    got_truth = threading.Event()
    truth_blocks: list = []

    def on_truth(sample) -> None:
        truth_blocks.append((str(sample.key_expr), payloads.decode_truth(sample.payload.to_bytes())))
        got_truth.set()

    session = zenoh.open(zenoh_config(listen=[], connect=[endpoint]))
    try:
        sub = session.declare_subscriber(payloads.truth_key("*"), on_truth)
        frames = host.wait_count(MessageType.SAMPLES, 200, node=3, timeout_s=30)
        host.wait_count(MessageType.SAMPLES, 200, node=4, timeout_s=10)
        status = host.wait_count(MessageType.STATUS, 2, node=4)
        assert status[-1].state == BoardState.STREAMING
        host.send(codec.RequestInfo(255), 3)
        info = host.wait_count(MessageType.INFO, 3, node=3)
        asm = codec.InfoAssembler()
        assert [asm.add(p) for p in info][-1].identity.serial_number == 100003
        seq = np.array([f.seq for f in frames])
        idx = np.array([f.sample_index for f in frames])
        assert np.all(np.diff(seq) % 256 == 1) and np.all(np.diff(idx) == 20)
        assert got_truth.wait(15), "no truth on Zenoh"
        # Both boards' truth, each as it comes: the first block to arrive may be either node's
        # (CI once saw only node 4's at the first block), so wait for node 3's, with a bound.
        deadline = time.monotonic() + 15
        while payloads.truth_key("sn100003") not in {k for k, _ in truth_blocks} and time.monotonic() < deadline:
            got_truth.clear()
            got_truth.wait(0.5)
        keys = {k for k, _ in truth_blocks}
        assert payloads.truth_key("sn100003") in keys, keys
        blk = truth_blocks[-1][1]
        assert blk.dt_ns == 50_000 and len(blk.data["position_m"]) > 0
        sub.undeclare()
    finally:
        session.close()
        host.close()
        bus.shutdown()
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGTERM)
        try:
            out, err = proc.communicate(timeout=60)  # exit after SIGTERM, on a loaded box
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            out, err = proc.communicate()
    assert proc.returncode == 0, err
    assert "stopped at board time" in err


def test_zenoh_config_file_and_explicit_endpoints(tmp_path):
    from solenoid_sim.truth import ZenohTruthPublisher, zenoh_config

    port = free_port()
    conf = zenoh_config(listen=[f"tcp/127.0.0.1:{port}"], connect=[])
    doc = json.loads(conf.get_json("listen/endpoints"))
    assert doc == [f"tcp/127.0.0.1:{port}"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    with pytest.raises(ValueError, match="not on the loopback"):
        zenoh_config(listen=["tcp/0.0.0.0:7448"])  # beyond loopback only with a config file
    path = tmp_path / "zenoh.json5"
    path.write_text(
        json.dumps(
            {
                "mode": "peer",
                "listen": {"endpoints": [f"tcp/127.0.0.1:{free_port()}"]},
                "scouting": {"multicast": {"enabled": False}},
            }
        )
    )
    from_file = zenoh_config(config_file=path)
    assert json.loads(from_file.get_json("scouting/multicast/enabled")) is False
    pub = ZenohTruthPublisher(from_file)  # opens a session on that loopback endpoint
    pub.close()
    pub.close()  # idempotent
