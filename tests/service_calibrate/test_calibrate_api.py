"""The calibration tool is a client of the service: it uses the service's public API only.

Two checks. A static one: an AST scan of every module of ``tools/calibrate/`` refuses the ways
the tool used to reach into the daemon (``svc._lock``, ``svc.sessions``, building and sending
commands itself, setting a session's controller mark) and any private attribute of an object
other than ``self``; the scan is first shown to catch exactly those on a sample of the old code.
A behavioural one: :class:`Calibrator` runs its board search and its commands against a stand-in
that has the public API and nothing else (any other attribute raises), so a private access
fails the test, and a refusal by the service reaches the user as a :class:`CalibrateError`
carrying the service's reason.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import solenoid_service.tools.calibrate as calibrate_pkg
from solenoid_protocol import BoardInfo, InfoCalibration, InfoIdentity, InfoScaling
from solenoid_service.config import parse_config
from solenoid_service.errors import CommandRejected
from solenoid_service.runtime.service import BoardView
from solenoid_service.tools.calibrate.procedure import CalibrateError, Calibrator, Options, UsageError

TOOL_DIR = Path(calibrate_pkg.__file__).parent

#: Attributes of the service (and of its board sessions) the tool must never touch.
FORBIDDEN_ATTRS = {
    "_lock",
    "sessions",
    "proc",
    "channel_stats",
    "send_commands",
    "controller_ns",
    "_command",
    "_find",
    "_info",
    "_commands",
}
#: Names that mean the tool composes or sends commands itself instead of asking the service.
FORBIDDEN_NAMES = {"build_commands", "CommandContext", "BoardSession", "FrameProcessor"}
#: runtime/ modules the tool may import: the service (its public class and snapshot type) only.
ALLOWED_RUNTIME = {"service"}


def violations(source: str, filename: str = "<src>") -> list[str]:
    """Every place in ``source`` where the tool would reach past the service's public API."""
    out = []
    for node in ast.walk(ast.parse(source, filename)):
        where = f"{filename}:{getattr(node, 'lineno', 0)}"
        if isinstance(node, ast.Attribute):
            if node.attr in FORBIDDEN_ATTRS:
                out.append(f"{where}: .{node.attr}")
            elif (
                node.attr.startswith("_")
                and not node.attr.startswith("__")
                and not (isinstance(node.value, ast.Name) and node.value.id in ("self", "cls"))
            ):
                out.append(f"{where}: private attribute .{node.attr} of another object")
        elif isinstance(node, ast.Name) and node.id in FORBIDDEN_NAMES:
            out.append(f"{where}: {node.id}")
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            parts = mod.split(".")
            if "runtime" in parts:
                rest = parts[parts.index("runtime") + 1 :]
                names = rest or [a.name for a in node.names]
                bad = [n for n in names if n not in ALLOWED_RUNTIME]
                if bad:
                    out.append(f"{where}: imports runtime.{'/'.join(bad)}")
            out += [f"{where}: imports {a.name}" for a in node.names if a.name in FORBIDDEN_NAMES]
        elif isinstance(node, ast.Import):
            out += [
                f"{where}: imports {a.name}"
                for a in node.names
                if ".runtime." in f".{a.name}." and not a.name.endswith(".runtime.service")
            ]
    return out


# What the tool did before issue 11 (abridged from calibrate.py): four kinds of reaching in.
OLD = """
from ...runtime.commands import CommandContext, build_commands

def find_board(self):
    with svc._lock:
        sessions = list(svc.sessions.values())

def command(self, verb, payload):
    sess = self.sess
    with self.svc._lock:
        ctx = CommandContext(stream_rate_sps=sess.stream_rate_sps, excitation_frequency_hz=1000)
        msgs = build_commands(verb, payload, self.cfg.limits, ctx)
        sess.controller_ns = 0
        sess.send_commands(msgs)
"""


def test_the_scan_catches_the_old_ways_in():
    found = violations(OLD)
    text = "\n".join(found)
    for what in (
        "._lock",
        ".sessions",
        ".controller_ns",
        ".send_commands",
        "imports runtime.commands",
        "build_commands",
        "CommandContext",
    ):
        assert what in text, (what, found)
    assert sum("._lock" in v for v in found) == 2  # both ``with ..._lock`` of the sample
    # The public API passes: nothing to report.
    assert (
        violations(
            "svc.command(name, 'current', {'current_a': 0.1})\nv = svc.board(name)\n"
            "self._cond.wait(0.1)\nfrom ...runtime.service import Service\n"
        )
        == []
    )


def test_the_tool_uses_only_the_services_public_api():
    files = sorted(TOOL_DIR.glob("*.py"))
    assert {"analysis.py", "plots.py", "procedure.py", "cli.py", "__init__.py"} <= {f.name for f in files}
    found = [v for f in files for v in violations(f.read_text(), f.name)]
    assert found == []


# ----------------------------------------------------------------------------- behaviour
IDENTITY = InfoIdentity(
    n_pages=3,
    info_protocol_version=1,
    fw_major=1,
    fw_minor=0,
    fw_patch=0,
    adc_bits=12,
    samples_per_frame=20,
    serial_number=100001,
    adc_rate_sps=200000,
    info_stream_rate_sps=20000,
    info_exc_amplitude_v=3.0,
    info_exc_frequency_hz=1000.0,
)
SCALING = InfoScaling(
    voltage_scale_v_per_lsb=0.01,
    voltage_offset_lsb=2048.0,
    current_scale_a_per_lsb=1e-4,
    current_offset_lsb=2048.0,
    voltage_limit_v=12.0,
    current_limit_a=0.5,
    dac_period_s=2e-5,
)
CALIB = InfoCalibration(
    cal_model=1,
    cal_a_m_per_h2=33.5,
    cal_b_m_per_h=-1.56,
    cal_c_m=0.0178,
    alpha=4.55,
    spring_k_n_per_m=50.0,
    mass_kg=4.8e-3,
    x0_m=3e-3,
    r_nominal_ohm=20.0,
    r_reference_c=20.0,
    stroke_min_m=0.0,
    stroke_max_m=5e-3,
    l_min_h=10.6e-3,
    l_max_h=20e-3,
    cal_frequency_hz=1000.0,
)


def view(name: str, node: int, ready: bool = True) -> BoardView:
    return BoardView(
        name=name,
        channel=0,
        node=node,
        online=ready,
        ready=ready,
        info_pending=not ready,
        status=None,
        status_ns=0,
        stream_rate_sps=20000.0,
        excitation_frequency_hz=1000.0,
    )


class PublicServiceOnly:
    """The service's public API and nothing else: any other attribute is an error."""

    PUBLIC = {"boards", "board", "wait_for_board", "command", "keep_alive", "info", "bus_errors"}

    def __init__(self, views: list[BoardView], refuse: str | None = None) -> None:
        object.__setattr__(self, "state", {"views": views, "refuse": refuse, "commands": [], "keep_alive": []})

    def __getattribute__(self, name: str):
        if name in type(self).PUBLIC or name in ("state", "__class__"):
            return object.__getattribute__(self, name)
        raise AssertionError(f"the tool used Service.{name}, which is not public API")

    def boards(self):
        return list(self.state["views"])

    def board(self, name):
        return next((v for v in self.state["views"] if v.name == name and v.ready), None)

    def wait_for_board(self, name, timeout_s):  # pragma: no cover - part of the API, unused here
        raise NotImplementedError

    def bus_errors(self):
        return ["can0: no such device"]

    def keep_alive(self, board):
        self.state["keep_alive"].append(board)

    def info(self, board):
        if self.board(board) is None:
            return None
        return {"board": board, "info": BoardInfo(IDENTITY, SCALING, CALIB).to_dict()}

    def command(self, board, verb, payload=None):
        self.state["commands"].append((board, verb, payload))
        if self.state["refuse"]:
            raise CommandRejected(
                f"command {verb} for {board} refused: {self.state['refuse']}", reason=self.state["refuse"]
            )
        return {"ok": True, "board": board, "command": verb}


def calibrator(svc, board: str | None = None, timeout_s: float = 0.3) -> Calibrator:
    cfg = parse_config({"can": [{"interface": "virtual", "channel": "unused"}]})
    opts = Options(
        board=board,
        reference_key=None,
        reference_connect="none",
        mode="current",
        maximum=None,
        steps=2,
        settle_s=0.1,
        average_s=0.1,
        ramp_s=0.0,
        out=None,
        plot=None,
        table=False,
        online_timeout_s=timeout_s,
        coil_temperature_c=None,
    )

    class Quiet:
        def __getattr__(self, _name):
            return lambda *a, **k: None

    cal = Calibrator(cfg, opts, Quiet())
    cal.svc = svc  # instead of open(): no service, no Zenoh
    return cal


def test_find_board_and_command_through_the_public_api():
    svc = PublicServiceOnly([view("sn100001", 1)])
    cal = calibrator(svc)
    cal.find_board()
    assert cal.board == "sn100001"
    assert svc.state["keep_alive"] == ["sn100001"]  # the watchdog is held off from the moment it is found
    assert cal.serial == 100001 and cal.board_info.calibration == CALIB  # from the info record
    cal.set_drive(0.05)
    assert svc.state["commands"] == [("sn100001", "current", {"current_a": 0.05})]
    assert cal._last_command_ns > 0
    cal._check_board()  # online, no STATUS yet: nothing to stop for; the watchdog is fed
    assert svc.state["keep_alive"] == ["sn100001", "sn100001"]


def test_a_refused_command_is_a_procedure_failure_with_the_services_reason():
    svc = PublicServiceOnly([view("sn100001", 1)], refuse="out_of_range")
    cal = calibrator(svc, board="sn100001")
    cal.find_board()
    with pytest.raises(CalibrateError, match="rejected: .*out_of_range"):
        cal.set_drive(5.0)
    assert cal._last_command_ns == 0  # nothing was accepted


def test_several_boards_and_no_board():
    cal = calibrator(PublicServiceOnly([view("sn100002", 2), view("sn100001", 1)]))
    with pytest.raises(UsageError, match=r"several boards online \(sn100001, sn100002\)"):
        cal.find_board()
    cal = calibrator(PublicServiceOnly([view("sn100009", 9, ready=False)]), board="sn100001")
    with pytest.raises(
        CalibrateError,
        match=r"no board sn100001 online within .*boards seen: sn100009.*"
        r"CAN: can0: no such device",
    ):
        cal.find_board()


def test_a_board_gone_from_the_service_is_offline():
    svc = PublicServiceOnly([view("sn100001", 1)])
    cal = calibrator(svc)
    cal.find_board()
    svc.state["views"] = []
    with pytest.raises(calibrate_pkg.procedure.BoardOffline):
        cal._check_board()
