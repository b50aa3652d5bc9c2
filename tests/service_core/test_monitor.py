"""solenoid-monitor and examples/subscribe_state.py: say what they wait for; ``--plot`` draws the fields."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from solenoid_protocol import payloads as pl

from .test_service_fakeboard import zcfg

BIN = Path(sys.executable).parent
EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
BOUND_S = 60.0  # a loaded 2-core box: every wait is on a condition, with this bound


class FakePublisher:
    """STATE v1 payloads for a few boards on loopback Zenoh, ~200 per second each, once started; like
    the service, each board's liveliness token is declared when its stream starts."""

    def __init__(self, port: int, boards: list[str]) -> None:
        self.session = zenoh.open(zcfg(listen=[f"tcp/127.0.0.1:{port}"]))
        self.pubs = {b: self.session.declare_publisher(pl.state_key(b)) for b in boards}
        self.go = threading.Event()
        self.stop = threading.Event()
        self.sent = 0
        self.tokens: list = []
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        k = 0
        while not self.stop.is_set():
            if not self.go.wait(0.05):
                continue
            if not self.tokens:
                self.tokens = [self.session.liveliness().declare_token(pl.alive_key(b)) for b in self.pubs]
            t = time.time_ns()
            for j, pub in enumerate(self.pubs.values()):
                x = 0.002 + 0.001 * j + 0.0005 * math.sin(k / 50)
                pub.put(
                    pl.encode_state(
                        pl.State(
                            int(pl.StateFlags.VALID), k, t, 20 * k, x, 0.0, 0.01 * j, 0.02, 0.03, 20.0, 25.0, 0.1, 2.0
                        )
                    )
                )
            self.sent += 1
            k += 1
            time.sleep(0.005)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.session.close()


def read_stderr_until(proc: subprocess.Popen, needle: str, timeout_s: float) -> str:
    got = []
    found = threading.Event()

    def reader():
        for line in proc.stderr:
            got.append(line)
            if needle in line:
                found.set()
                return

    threading.Thread(target=reader, daemon=True).start()
    found.wait(timeout_s)
    return "".join(got)


def finish(proc: subprocess.Popen) -> tuple[int, str]:
    try:
        out = proc.communicate(timeout=BOUND_S)[0]
    except subprocess.TimeoutExpired:
        proc.kill()
        out = proc.communicate(timeout=10)[0]
    return proc.returncode, out


def test_monitor_says_what_it_waits_for_then_prints_rows():
    port = 17521
    pub = FakePublisher(port, ["sn7"])
    proc = subprocess.Popen(
        [
            str(BIN / "solenoid-monitor"),
            "--json",
            "--period",
            "0.2",
            "--duration",
            "600",
            "--zenoh-connect",
            f"tcp/127.0.0.1:{port}",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        err = read_stderr_until(proc, "waiting for", BOUND_S)
        assert f"waiting for solenoid/*/state on tcp/127.0.0.1:{port}\u2026" in err, err
        pub.go.set()
        row = None
        deadline = time.monotonic() + BOUND_S
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            r = json.loads(line)
            if "position_mm" in r:
                row = r
                break
        assert row is not None and row["board"] == "sn7"
        assert 1.4 < row["position_mm"] < 2.6
    finally:
        proc.terminate()
        finish(proc)
        pub.close()


def test_subscribe_example_says_what_it_waits_for():
    port = 17522
    pub = FakePublisher(port, ["sn8"])
    proc = subprocess.Popen(
        [sys.executable, str(EXAMPLES / "subscribe_state.py"), "--connect", f"tcp/127.0.0.1:{port}", "--count", "5"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        err = read_stderr_until(proc, "waiting for", BOUND_S)
        assert f"waiting for solenoid/*/state on tcp/127.0.0.1:{port}\u2026" in err, err
        pub.go.set()
        rc, out = finish(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
        pub.close()
    assert rc == 0, out
    assert out.count("solenoid/sn8/state") >= 5


def png_description(path: Path) -> dict:
    from PIL import Image

    with Image.open(path) as im:
        assert im.format == "PNG" and im.size[0] > 300
        return json.loads(im.text["Description"])


@pytest.mark.slow
def test_monitor_plot_saves_one_line_per_field_and_board(tmp_path):
    port = 17523
    pub = FakePublisher(port, ["sn1", "sn2"])
    pub.go.set()
    png = tmp_path / "live.png"
    try:
        proc = subprocess.Popen(
            [
                str(BIN / "solenoid-monitor"),
                "--plot",
                "position_m,force_ext_n",
                "--plot-save",
                str(png),
                "--plot-window",
                "5",
                "--period",
                "0.2",
                "--duration",
                "6",
                "--zenoh-connect",
                f"tcp/127.0.0.1:{port}",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        rc, out = finish(proc)
    finally:
        pub.close()
    assert rc == 0, out
    assert png.exists() and f"wrote {png}: 4 line(s)" in out, out
    meta = png_description(png)
    assert meta["fields"] == ["position_m", "force_ext_n"]
    assert meta["boards"] == ["sn1", "sn2"] and meta["lines"] == 4
    assert meta["points"] > 20


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["--plot", "nosuchfield"], "unknown field"),
        (["--plot-save", "x.png"], "needs --plot"),
        (["--plot", "position_m", "--plot-window", "0"], "--plot-window must be > 0"),
    ],
)
@pytest.mark.slow
def test_monitor_plot_bad_arguments(argv, needle):
    p = subprocess.run([str(BIN / "solenoid-monitor"), *argv], capture_output=True, text=True, timeout=BOUND_S)
    assert p.returncode == 2 and needle in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
