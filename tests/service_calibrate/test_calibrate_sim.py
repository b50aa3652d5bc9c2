"""``solenoid-calibrate`` end to end against the simulated DS-05A, loopback only.

One simulated board (``SimRunner``, paced to the wall clock) on an in-process python-can
``virtual`` bus; its ground truth is published as TRUTH v1 on a loopback Zenoh port, standing in
for the paper's laser sensor, and also kept in memory for the checks. The tool runs in this
process through its ``main`` exactly as the console script does: it opens the CAN channel
through the service's normal path and the reference through Zenoh. The point of the test:
with the file it writes, the service's position error at static currents is much smaller than
with the board's INFO calibration (the manufacturer's nominal quadratic, which the simulated
plant deliberately misses by a few per cent).

The ``virtual`` channels declare ``protocol = "CAN_FD"``: python-can's virtual bus reports
CAN 2.0 unless told otherwise (the value is declarative only), and the service refuses a
channel that says it cannot carry FD frames.
"""

import contextlib
import io
import math
import socket
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from solenoid_service.config import parse_config
from solenoid_service.estimate.calfile import load_calibration
from solenoid_service.estimate.models import Calibration, QuadraticCalibration, TableCalibration
from solenoid_service.runtime.commands import CommandContext, build_commands
from solenoid_service.runtime.service import Service
from solenoid_service.tools import calibrate
from solenoid_sim.runner import BoardConfig, SimRunner
from solenoid_sim.truth import MemoryTruthSink, TeeTruthSink, ZenohTruthPublisher, zenoh_config

pytestmark = pytest.mark.slow  # slow throughout (a ~3 s+ module fixture or every test): not in test-fast

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "calibration" / "ds05a-sim-sn100001.toml"
BOARD = "sn100001"
# Short timing keeps the suite fast; the simulated mover settles within ~0.3 s of a ramp
# (static friction stops its ringing).
FAST = ["--settle-s", "0.35", "--average-s", "0.25", "--ramp-s", "0.15"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Rig:
    def __init__(
        self, tmp: Path, scenario: str | None = None, overrides: dict | None = None, seed: int = 11, profile="ds05a"
    ) -> None:
        self.tmp = tmp
        self.channel = f"calibrate-{uuid.uuid4().hex[:8]}"
        self.truth_port = free_port()
        self.bus = can.Bus(interface="virtual", channel=self.channel)
        self.truth = MemoryTruthSink()
        self.publisher = ZenohTruthPublisher(zenoh_config(listen=[f"tcp/127.0.0.1:{self.truth_port}"]))
        board = BoardConfig(
            node_id=1, profile=profile, scenario=scenario, scenario_overrides=overrides or {}, seed=seed
        )
        self.runner = SimRunner(self.bus, [board], realtime=True, truth=TeeTruthSink([self.publisher, self.truth]))
        self.runner.start()

    def service_config(self, name: str, tolerant: bool = True) -> Path:
        """The tool's service configuration; ``tolerant``: a loaded CI host may stall the
        simulator or the service for a second, which should not end a test about fitting."""
        path = self.tmp / f"{name}.toml"
        lines = [
            "[service]",
            f'name = "{name}"',
            "[[can]]",
            'interface = "virtual"',
            f'channel = "{self.channel}"',
            'options = { protocol = "CAN_FD" }',
            "[zenoh]",
            f'listen = ["tcp/127.0.0.1:{free_port()}"]',
        ]
        if tolerant:
            lines += ["[estimation]", "stale_after_s = 3.0", "[keepalive]", "board_watchdog_ms = 5000"]
        path.write_text("\n".join(lines) + "\n")
        return path

    def calibrate(self, *args: str) -> tuple[int, str, str]:
        out, err = io.StringIO(), io.StringIO()
        # The tool's default 10 s for the board to come online is a user's patience on an idle host;
        # late in a full suite on a busy 2-core box the in-process rig needed longer (seen: no board
        # within 10 s), so the tests wait for the condition with a generous bound.
        wait = [] if "--online-timeout-s" in args else ["--online-timeout-s", "60"]
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = calibrate.main(["--reference-connect", f"tcp/127.0.0.1:{self.truth_port}", *wait, *args])
        return rc, out.getvalue(), err.getvalue()

    def truth_newer_than(self, t_ns: int, timeout_s: float) -> bool:
        # Truth leaves the runner in ~10 ms blocks: wait for board time a block past t_ns.
        return self.runner.wait_until(lambda r: r.t0_ns + r.t_s * 1e9 >= t_ns + 30e6, timeout_s)

    def close(self) -> None:
        self.runner.stop()
        self.publisher.close()
        self.bus.shutdown()


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    r = Rig(tmp_path_factory.mktemp("calibrate"))
    yield r
    r.close()


@pytest.fixture(scope="module")
def default_run(rig):
    """A sweep with the default range (90 % of the INFO pull-in current) and 5 steps."""
    cfg = rig.service_config("cal1")
    out = rig.tmp / "cal.toml"
    plot = rig.tmp / "cal.png"
    rc, stdout, stderr = rig.calibrate(
        "--config", str(cfg), "--steps", "5", *FAST, "--out", str(out), "--plot", str(plot)
    )
    return {"rc": rc, "stdout": stdout, "stderr": stderr, "out": out, "plot": plot}


class VerifyService:
    """A service running the board with ``cal_path`` (direct estimator), collecting its estimates.

    Direct estimator: it publishes the measured position itself. Watchdog and staleness far longer
    than any stall of a loaded CI host: the checks are about positions.
    """

    def __init__(self, rig: Rig, cal_path: Path, name: str = "verify") -> None:
        self.cal_path = cal_path
        self.cfg = parse_config(
            {
                "service": {"name": name},
                "can": [{"interface": "virtual", "channel": rig.channel, "options": {"protocol": "CAN_FD"}}],
                "zenoh": {"listen": [f"tcp/127.0.0.1:{free_port()}"]},
                "estimation": {"force_estimator": "direct", "stale_after_s": 3.0},
                "keepalive": {"mode": "always", "board_watchdog_ms": 10000},
                "board": [{"node": 1, "calibration_file": str(cal_path)}],
            }
        )
        self.cond = threading.Condition()
        self.states = []
        self.svc = Service(self.cfg, on_states=self._on_states)

    def _on_states(self, _sess, st):
        with self.cond:
            self.states.extend(st)
            self.cond.notify_all()

    def _board(self):
        with self.svc._lock:
            for s in self.svc.sessions.values():
                if s.online and s.pipeline is not None and s.pipeline.calibration_source == str(self.cal_path):
                    return s
        return None

    def __enter__(self):
        self.svc.__enter__()
        try:
            with self.cond:
                # Its heartbeat too: the board, left by the last controller, is in WATCHDOG_TIMEOUT,
                # which send_commands clears only once the session has seen that state.
                assert self.cond.wait_for(
                    lambda: self._board() is not None and self._board().status is not None and self.states, timeout=10
                ), "verify service: no board"
        except BaseException:
            self.svc.__exit__(None, None, None)  # the with-block never starts: stop the service here
            raise
        self.sess = self._board()
        return self

    def __exit__(self, *exc):
        return self.svc.__exit__(*exc)


def static_errors(rig: Rig, cal_path: Path, currents_a, settle_s=0.5, average_s=0.3) -> dict:
    """Position errors at static currents: the service running with ``cal_path``, and INFO."""
    rows = []
    with VerifyService(rig, cal_path) as vs:
        svc, cfg, cond, states = vs.svc, vs.cfg, vs.cond, vs.states
        sess = vs.sess
        info_cal = Calibration.from_info(sess.info.calibration)
        file_cal = load_calibration(cal_path)
        ctx = CommandContext(sess.stream_rate_sps, sess.excitation_frequency_hz)
        i_prev = 0.0
        for i_a in currents_a:
            # Ramped over 0.2 s of board time like the tool's levels: a step would ring the
            # lightly damped mover, and from 70 to 110 mA its overshoot can pull it in.
            for j in range(1, 11):
                with svc._lock:
                    value = i_prev + (i_a - i_prev) * j / 10
                    sess.send_commands(build_commands("current", {"current_a": value}, cfg.limits, ctx))
                t_next = time.time_ns() + 20_000_000
                with cond:
                    assert cond.wait_for(lambda t_next=t_next: states[-1].t_ns >= t_next, timeout=10)
            i_prev = i_a
            t_a = time.time_ns() + int(settle_s * 1e9)
            t_b = t_a + int(average_s * 1e9)
            with cond:
                assert cond.wait_for(lambda t_b=t_b: states[-1].t_ns >= t_b, timeout=10)
                win = [s for s in states if t_a <= s.t_ns < t_b and s.valid]
            assert rig.truth_newer_than(t_b, 10)
            tr = rig.truth.arrays(BOARD)
            # Truth at the estimates' own instants (host time), so both means describe the same
            # moments even if some estimates were not valid.
            t_est = np.array([s.t_ns for s in win], dtype=np.int64)
            x_true = float(np.mean(np.interp(t_est, tr["t_ns"], tr["position_m"])))
            lh = np.array([s.inductance_h for s in win])
            idc = np.array([s.current_dc_a for s in win])
            rows.append(
                {
                    "current_a": i_a,
                    "x_true_m": x_true,
                    "n": len(win),
                    "x_service_m": float(np.mean([s.position_m for s in win])),
                    "x_file_m": float(np.mean(file_cal.position.position_m(lh, idc))),
                    "x_info_m": float(np.mean(info_cal.position.position_m(lh, idc))),
                }
            )
        with svc._lock:
            sess.drive_off()
    err = lambda key: np.array([r[key] - r["x_true_m"] for r in rows])  # noqa: E731
    return {"rows": rows, "service_m": err("x_service_m"), "file_m": err("x_file_m"), "info_m": err("x_info_m")}


def rms(a) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


# ----------------------------------------------------------------------------- the default run
def test_writes_a_calibration_that_loads(default_run):
    assert default_run["rc"] == 0, default_run["stderr"] + default_run["stdout"]
    cal = load_calibration(default_run["out"])
    assert isinstance(cal.position, QuadraticCalibration)  # the sim's saturation is mild: no table needed
    assert cal.cal_frequency_hz == 1000.0
    assert cal.spring_k_n_per_m == 50.0 and cal.mass_kg == pytest.approx(4.8e-3)  # kept from INFO
    assert 19.0 < cal.r_nominal_ohm < 21.0  # measured cold: the plant's 20 ohm at 20 degC
    assert 2.9e-3 < cal.x0_m < 3.0e-3  # rest gap, less the carrier's mean pull and friction
    assert 4.0 < cal.alpha < 5.5
    text = default_run["out"].read_text()
    assert "a_m_per_h2" in text and "solenoid-calibrate" in text and "sn100001" in text
    png = default_run["plot"].read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20000


def test_quadratic_differs_from_info(default_run):
    assert default_run["rc"] == 0
    q = load_calibration(default_run["out"]).position
    # INFO is the paper's Table 1: a = 33.5 m/H^2, b = -1.56 m/H, c = 0.0178 m.
    assert abs(q.a_m_per_h2 - 33.5) > 1.0
    assert abs(q.b_m_per_h + 1.56) > 0.05
    # And the curves differ by more than noise over the calibrated range (tens of um).
    lh = np.linspace(q.l_min_h, q.l_max_h, 50)
    info = QuadraticCalibration(33.5, -1.56, 0.0178, 10.633064e-3, 20.0e-3)
    assert np.max(np.abs(q.position_m(lh) - info.position_m(lh))) > 20e-6


def test_progress_and_summary_are_printed(default_run):
    out = default_run["stdout"]
    assert default_run["rc"] == 0
    # Plain progress lines (stdout is not a terminal here): one per step and its result.
    assert "step  1/11 up" in out and "step 11/11 down" in out
    assert out.count("x_ref =") == 11
    assert "residual" in out and "alpha =" in out and "wrote" in out
    assert "0 on the end stop" in out


def test_position_error_with_the_file_is_much_smaller_than_with_info(rig, default_run):
    assert default_run["rc"] == 0
    # Static currents between the sweep's levels (0, 24.9, 49.7, 74.6, 99.5, 124.3 mA).
    res = static_errors(rig, default_run["out"], [0.035, 0.07, 0.11])
    info_rms, file_rms, svc_rms = rms(res["info_m"]), rms(res["file_m"]), rms(res["service_m"])
    print(
        f"\nstatic position error RMS: INFO {info_rms * 1e6:.1f} um, calibration file {file_rms * 1e6:.2f} um "
        f"(service publishing with the file: {svc_rms * 1e6:.2f} um); per current [um]: "
        + ", ".join(
            f"{r['current_a'] * 1e3:.0f} mA: INFO {e_i * 1e6:+.1f} / file {e_f * 1e6:+.2f}"
            for r, e_i, e_f in zip(res["rows"], res["info_m"], res["file_m"])
        )
    )
    assert all(r["n"] > 100 for r in res["rows"])
    assert all(r["x_true_m"] > 1.5e-3 for r in res["rows"])  # free, inside the calibrated range
    assert file_rms * 2 <= info_rms  # the bar
    assert file_rms < 10e-6  # and in absolute terms: a few um (noise, friction-free x(L), heating)
    assert svc_rms == pytest.approx(file_rms, abs=2e-6)  # the service uses the file as written


def test_shipped_example_agrees_with_a_fresh_calibration(default_run):
    """examples/calibration/ holds a run of the defaults; it must stay true to the simulator."""
    assert default_run["rc"] == 0
    example = load_calibration(EXAMPLE)
    fresh = load_calibration(default_run["out"])
    lo = max(example.position.l_min_h, fresh.position.l_min_h)
    hi = min(example.position.l_max_h, fresh.position.l_max_h)
    lh = np.linspace(lo, hi, 50)
    assert hi - lo > 1.5e-3
    assert np.max(np.abs(example.position.position_m(lh) - fresh.position.position_m(lh))) < 15e-6
    assert example.alpha == pytest.approx(fresh.alpha, rel=0.05)


# ----------------------------------------------------------------------------- past pull-in
def test_end_stop_points_are_dropped_and_measure_saturation(rig, default_run):
    # Past the pull-in current (~0.135 A) the mover snaps to its stop: those points are
    # dropped from the fits, and (position fixed, current changing) give the saturation.
    cfg = rig.service_config("cal2")
    out = rig.tmp / "cal-table.toml"
    # Levels 0, 28, ..., 140, 168 mA: 140 mA pulls the mover in (free at 130 mA), 168 mA holds it,
    # and on the way down 140 mA still does (release needs less, ~0.12 A); 112 mA is free again.
    rc, stdout, stderr = rig.calibrate(
        "--config",
        str(cfg),
        "--board",
        BOARD,
        "--steps",
        "6",
        "--max-current-a",
        "0.168",
        "--table",
        *FAST,
        "--out",
        str(out),
    )
    assert rc == 0, stderr + stdout
    cal = load_calibration(out)
    assert isinstance(cal.position, TableCalibration)
    m = next(line for line in stdout.splitlines() if line.startswith("points:"))
    n_stop = int(m.split(",")[2].split()[0])
    assert n_stop == 3, m
    assert "from end stop" in stdout
    # The mover's free range is still covered at rest (up to the rest gap, ~2.95 mm, over 0.8 mm
    # and more) and at 0.1 A.
    lo, hi = cal.position.position_range_m(0.0)
    assert hi > 2.9e-3 and hi - lo > 0.8e-3, (lo, hi)
    assert math.isfinite(float(cal.position.position_m(14.4e-3, 0.1)))


# ----------------------------------------------------------------------------- a stalled host
def test_a_level_cut_by_the_watchdog_is_measured_again(rig, monkeypatch):
    # Fault injection: no keep-alives from the start of the third level until the tool measures it
    # again, as when a loaded host stalls; the board's 500 ms watchdog ramps the drive to zero, the
    # tool sees it in STATUS, and measures the level again (the next command clears the watchdog).
    # The stall ends on that condition, not after a fixed time: a fixed 0.9 s from the level's
    # start was once over before a loaded simulator's board time had reached its watchdog. The
    # longer settle keeps the level's window well past the cut (ramp 0.15 s + 0.5 s watchdog, then
    # a STATUS 250 ms after the last command), so the cut falls into this level, not the next.
    from solenoid_service.runtime import session as session_mod

    begun: dict[int, int] = {}
    level = [0]
    step_begin = calibrate.Display.step_begin

    def mark(self, k, n, text):
        begun[k] = begun.get(k, 0) + 1
        level[0] = k
        return step_begin(self, k, n, text)

    keepalive = session_mod.BoardSession.keepalive

    def flaky_keepalive(self):
        if level[0] == 3 and begun[3] == 1:  # the third level's first attempt
            return None
        return keepalive(self)

    monkeypatch.setattr(calibrate.Display, "step_begin", mark)
    monkeypatch.setattr(session_mod.BoardSession, "keepalive", flaky_keepalive)
    cfg = rig.service_config("cal3", tolerant=False)  # the board's 500 ms watchdog is the point here
    out = rig.tmp / "cal-retry.toml"
    # In voltage mode, which this run covers as well (levels 0, 1.24, 2.49 V from 90 % of the
    # INFO pull-in current times INFO's 20 ohm).
    rc, stdout, stderr = rig.calibrate(
        "--config", str(cfg), "--mode", "voltage", "--steps", "2", *FAST, "--settle-s", "1.0", "--out", str(out)
    )
    assert rc == 0, stderr + stdout
    assert "voltage sweep 0 .. 2.486 V" in stdout
    assert "watchdog cut the drive" in stdout and "measuring this level again (retry 1/2)" in stdout
    # (a late keep-alive on a loaded box may cut another level too: that one is measured again as well)
    assert stdout.count("step  3/5") == 2 and stdout.count("x_ref =") == 5
    load_calibration(out)


# ----------------------------------------------------------------------------- which board
def test_several_boards_need_board(tmp_path):
    chan = f"calibrate-two-{uuid.uuid4().hex[:8]}"
    bus = can.Bus(interface="virtual", channel=chan)
    runner = SimRunner(bus, [BoardConfig(node_id=1), BoardConfig(node_id=2)], realtime=True)
    runner.start()
    try:
        cfg = tmp_path / "two.toml"
        cfg.write_text(
            f'[[can]]\ninterface = "virtual"\nchannel = "{chan}"\noptions = {{ protocol = "CAN_FD" }}\n'
            f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n'
        )
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = calibrate.main(["--config", str(cfg), "--reference-connect", "none"])
        assert rc == 2
        assert "several boards online (sn100001, sn100002); choose one with --board" in err.getvalue()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = calibrate.main(
                [
                    "--config",
                    str(cfg),
                    "--reference-connect",
                    "none",
                    "--board",
                    "sn100002",
                    "--reference-key",
                    "nobody/publishes/here",
                ]
            )
        # The named board is found and the procedure starts; then nothing publishes on the
        # reference key: a runtime failure. On a loaded box the two simulated boards, the embedded
        # service and the tool share one interpreter, and the board's watchdog may cut the drive
        # first, or the simulator thread, starved, falls silent past the stale bound and the board
        # goes offline: each a runtime failure on the named board (the other is never commanded).
        assert rc == 1
        msg = err.getvalue()
        assert any(
            m in msg
            for m in (
                "the reference sensor on 'nobody/publishes/here'",
                "board sn100002's watchdog cut the drive",
                "board sn100002 went offline during the calibration",
            )
        ), msg
        assert "no board" not in msg, msg
    finally:
        runner.stop()
        bus.shutdown()
