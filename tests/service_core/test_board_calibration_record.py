"""Plug and play with a calibration the board stores (issue 15, PROTOCOL.md 4.7, 4.8), end to end.

One simulated board (``SimRunner``, paced to the wall clock, its nvram a JSON file) on an
in-process python-can ``virtual`` bus, and services started and stopped beside it. A service
writes a table ``x(L, I)`` to the board with ``Service.store_calibration``; the board is power
cycled; a fresh service, which knows nothing but what INFO says, then runs on that table
(``calibration.source`` = ``board_table``) and its positions are those of the same table loaded
from a calibration file. A board without a table, a refused table, and a host that never sees
pages 3 and 4 all still give estimates from INFO page 2.

The table is made up (a smooth curve across the stroke, not the plant's truth): the checks are
about which calibration the service uses and that it uses it exactly, not about accuracy.
"""

from __future__ import annotations

import math
import socket
import threading
import uuid
from types import SimpleNamespace

import can
import numpy as np
import pytest

from solenoid_protocol import codec
from solenoid_protocol.calrecord import CalRecord
from solenoid_service.config import parse_config
from solenoid_service.errors import CommandRejected
from solenoid_service.estimate.calfile import load_calibration, loads_calibration, save_calibration
from solenoid_service.estimate.models import Calibration, TableCalibration
from solenoid_service.runtime.pipeline import make_pipeline
from solenoid_service.runtime.service import Service
from solenoid_sim.nvram import Nvram, StoredRecord
from solenoid_sim.runner import BoardConfig, SimRunner

slow = pytest.mark.slow  # services against a paced simulator: seconds per test

BOARD = "sn100001"
ONLINE_S = 60.0  # generous: a busy 2-core CI box can stall a paced simulator for seconds


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class IgnoresRecordPages(can.BusABC):
    """The bus as a host that knows only INFO pages 0..2 sees it: pages 3 and 4 never arrive."""

    def __init__(self, inner: can.BusABC) -> None:
        self.inner = inner
        super().__init__(channel=inner.channel_info)
        self._can_protocol = can.CanProtocol.CAN_FD
        self.dropped = 0

    def _recv_internal(self, timeout):
        m = self.inner.recv(timeout)
        if m is not None and m.arbitration_id & ~0x1F == codec.MessageType.INFO and m.data[0] >= 3:
            self.dropped += 1
            return None, False
        return m, False

    def send(self, msg, timeout=None):
        self.inner.send(msg, timeout)


class Rig:
    """One paced board of its own per test: a simulator that a loaded host made fall behind the
    wall clock in one test (it then holds commands until its time catches up) does not slow the
    next. ``record``: a record already in the board's flash when it boots."""

    def __init__(self, tmp, record: CalRecord | None = None) -> None:
        self.tmp = tmp
        self.channel = f"calrec-{uuid.uuid4().hex[:8]}"
        self.bus = can.Bus(interface="virtual", channel=self.channel)
        self.nvram_path = tmp / "nvram.json"
        nvram = Nvram(self.nvram_path)
        if record is not None:
            nvram.put(100001, StoredRecord(record.begin(), record.words()))
        board = BoardConfig(node_id=1, seed=5, nvram=nvram)
        self.runner = SimRunner(self.bus, [board], realtime=True)
        self.runner.start()

    def service(self, name: str, *, buses=None, **extra) -> tuple[Service, list]:
        cfg = parse_config(
            {
                "service": {"name": name},
                "can": [{"interface": "virtual", "channel": self.channel, "options": {"protocol": "CAN_FD"}}],
                "zenoh": {"listen": [f"tcp/127.0.0.1:{free_port()}"]},
                # direct: the published position is the calibration's x(L, I) itself
                "estimation": {"force_estimator": "direct", "stale_after_s": 3.0},
                "keepalive": {"mode": "always", "board_watchdog_ms": 10000},
                **extra,
            }
        )
        states: list = []
        lock = threading.Lock()

        def on_states(_sess, st):
            with lock:
                states.extend(st)

        svc = Service(cfg, buses=buses, on_states=on_states)
        svc.start()
        return svc, states

    def close(self) -> None:
        self.runner.stop()
        self.bus.shutdown()


@pytest.fixture
def rig(tmp_path):
    r = Rig(tmp_path)
    yield r
    r.close()


def _some_record() -> CalRecord:
    # 10.6..20 mH over the 5 mm stroke of the DS-05A's INFO range; any valid table will do
    lh = np.linspace(0.0106, 0.020, 8)
    return CalRecord.table(
        lh, [0.0, 0.3], [np.linspace(0.0049, 0.0001, 8)] * 2, stroke_min_m=0.0, stroke_max_m=0.005, frequency_hz=1000.0
    )


def wait_for(pred, timeout_s: float) -> bool:
    ev = threading.Event()
    deadline = timeout_s
    step = 0.05
    while deadline > 0:
        if pred():
            return True
        ev.wait(step)
        deadline -= step
    return pred()


def calibration_of(svc: Service) -> dict:
    info = svc.info(BOARD)
    return {} if info is None else info["calibration"]


def valid_positions(states: list, n: int, timeout_s: float) -> list:
    def got():
        return [s for s in list(states) if s.valid and math.isfinite(s.position_m)]

    assert wait_for(lambda: len(got()) >= n, timeout_s), f"fewer than {n} valid estimates"
    return got()


def made_up_table(info: dict) -> TableCalibration:
    """A table across the board's INFO inductance range: x falls over the stroke as L rises,
    a little less at higher current (as saturation does). Finite, monotone, inside the stroke."""
    c = info["info"]["calibration"]
    lh = np.linspace(0.9 * c["l_min_h"], 1.1 * c["l_max_h"], 24)
    ia = np.array([0.0, 0.1, 0.2, 0.3, 0.45])
    lo, hi = c["stroke_min_m"], c["stroke_max_m"]
    s = (lh - lh[0]) / (lh[-1] - lh[0])
    rows = [lo + (hi - lo) * (0.97 - 0.9 * s**0.8) * (1 - 0.02 * j) for j in range(ia.size)]
    return TableCalibration(lh, ia, np.array(rows))


def board_info(rig) -> tuple[dict, Calibration]:
    """The board's info record and the calibration it reports, read by a service that stops
    again (the test fails if the board reports none)."""
    svc, _ = rig.service("reader")
    try:
        svc.wait_for_board(BOARD, ONLINE_S)
        info = svc.info(BOARD)
    finally:
        svc.stop()
    toml = info["calibration"]["toml"]
    assert toml, "the board reports no calibration"
    return info, loads_calibration(toml)


def store_args(rig) -> list[str]:
    """``solenoid-calibrate`` arguments for the rig's board: a config on its virtual bus (a Zenoh
    listener of its own on loopback)."""
    config = rig.tmp / "store.toml"
    config.write_text(
        "\n".join(
            [
                "[[can]]",
                'interface = "virtual"',
                f'channel = "{rig.channel}"',
                'options = { protocol = "CAN_FD" }',
                "[zenoh]",
                f'listen = ["tcp/127.0.0.1:{free_port()}"]',
            ]
        )
        + "\n"
    )
    return ["--config", str(config), "--board", BOARD, "--online-timeout-s", str(ONLINE_S)]


def self_like_curve(info: dict):
    """What ``--self`` measures, made up: L_u falls from 1.05 x l_max 50 um before the closed stop
    to 0.95 x l_min 50 um past the open one, curved; kappa 0.5 1/A^2 up to 0.3 A."""
    from solenoid_service.estimate.models import DesaturatedCurve

    c = info["info"]["calibration"]
    lo, hi = c["stroke_min_m"], c["stroke_max_m"]
    x = np.linspace(hi + 50e-6, lo - 50e-6, 801)
    s = (hi + 50e-6 - x) / (hi - lo + 100e-6)
    lu = 0.95 * c["l_min_h"] + (1.05 * c["l_max_h"] - 0.95 * c["l_min_h"]) * s**1.25
    return DesaturatedCurve(tuple(lu), tuple(x), 0.5, 0.3)


@slow
def test_board_without_a_table_runs_on_its_info_quadratic(rig):
    svc, states = rig.service("no-table")
    try:
        svc.wait_for_board(BOARD, ONLINE_S)
        cal = calibration_of(svc)
        assert cal["source"] == "INFO" and cal["usable"]
        assert cal["board_table"] is None and cal["fallback_reason"] is None
        assert svc.info(BOARD)["info"]["cal_record"]["cal_rec_present"] == 0
        valid_positions(states, 20, ONLINE_S)
    finally:
        svc.stop()


@slow
def test_stored_table_survives_a_power_cycle_and_a_fresh_service_uses_it(rig, tmp_path):
    svc, _ = rig.service("writer")
    try:
        svc.wait_for_board(BOARD, ONLINE_S)
        info = svc.info(BOARD)
        table = made_up_table(info)
        # a table beyond the stroke is refused by the board, with its reason, and nothing is stored
        with pytest.raises(CommandRejected) as err:
            svc.store_calibration(
                BOARD, table, stroke_max_m=0.5 * info["info"]["calibration"]["stroke_max_m"], timeout_s=ONLINE_S
            )
        assert err.value.reason == "out_of_range"
        with pytest.raises(ValueError, match="finite"):
            pos = table.position_m_table.copy()
            pos[0, 0] = np.nan
            svc.store_calibration(BOARD, TableCalibration(table.inductance_h, table.current_a, pos))
        done = svc.store_calibration(BOARD, table, date_unix_s=1_765_432_100, timeout_s=ONLINE_S)
        assert done["n_words"] == 24 + 5 + 24 * 5 and done["method"] == "self_calibration"
        # the writer's own service switches to the table once INFO comes back with it
        assert wait_for(lambda: calibration_of(svc).get("source") == "board_table", ONLINE_S)
    finally:
        svc.stop()

    rig.runner.power_cycle(1)
    # the file holds it too: the next simulator process would boot with it
    assert Nvram(rig.nvram_path).get(100001).header.cal_rec_crc32 == int(done["crc32"], 16)

    fresh, states = rig.service("fresh")
    try:
        assert wait_for(lambda: calibration_of(fresh).get("source") == "board_table", ONLINE_S)
        cal = calibration_of(fresh)
        assert cal["usable"] and cal["fallback_reason"] is None
        assert cal["board_table"] == {
            "crc32": done["crc32"],
            "date_unix_s": 1_765_432_100,
            "method": "self_calibration",
            "n_l": 24,
            "n_i": 5,
            "model": "table",
        }
        health = fresh.info(BOARD)["health"]["calibration"]
        assert health["source"] == "board_table" and health["board_table"]["crc32"] == done["crc32"]

        # The same table from a file (as f32, which is what the board stores) gives the same positions.
        rec = CalRecord.table(
            table.inductance_h, table.current_a, table.position_m_table, stroke_min_m=0, stroke_max_m=1, frequency_hz=1
        )
        board_cal = loads_calibration(cal["toml"])
        file_cal = Calibration(
            position=TableCalibration(rec.inductance_h, rec.current_a, rec.position_m),
            alpha=board_cal.alpha,
            spring_k_n_per_m=board_cal.spring_k_n_per_m,
            mass_kg=board_cal.mass_kg,
            x0_m=board_cal.x0_m,
            r_nominal_ohm=board_cal.r_nominal_ohm,
            r_reference_c=board_cal.r_reference_c,
            stroke_min_m=board_cal.stroke_min_m,
            stroke_max_m=board_cal.stroke_max_m,
            cal_frequency_hz=board_cal.cal_frequency_hz,
        )
        path = tmp_path / "same-table.toml"
        save_calibration(file_cal, path)
        from_file = load_calibration(path)
        got = valid_positions(states, 40, ONLINE_S)[-40:]
        lh = np.array([s.inductance_h for s in got])
        i_dc = np.array([s.current_dc_a for s in got])
        x_published = np.array([s.position_m for s in got])
        x_file = from_file.position.position_m(lh, i_dc)
        np.testing.assert_allclose(x_published, x_file, rtol=1e-9, atol=0)
        # and everywhere on (and between) the grid, not only where the mover happened to be
        lq = np.linspace(rec.inductance_h[0], rec.inductance_h[-1], 97)
        iq = np.linspace(0.0, rec.current_a[-1], 13)[:, None]
        np.testing.assert_allclose(
            board_cal.position.position_m(lq, iq), from_file.position.position_m(lq, iq), rtol=1e-9, atol=0
        )
    finally:
        fresh.stop()


@slow
def test_a_host_that_never_sees_pages_3_and_4_still_gets_estimates(tmp_path):
    rig = Rig(tmp_path, record=_some_record())
    inner = can.Bus(interface="virtual", channel=rig.channel)
    bus = IgnoresRecordPages(inner)
    svc, states = rig.service("old-host", buses=[bus])
    try:
        # page 3 never arrives: after its INFO retries the service runs on page 2, and says why
        assert wait_for(lambda: calibration_of(svc).get("source") == "INFO", ONLINE_S)
        cal = calibration_of(svc)
        assert cal["usable"] and "page 3" in cal["fallback_reason"]
        assert bus.dropped > 0
        valid_positions(states, 20, ONLINE_S)
    finally:
        svc.stop()
        inner.shutdown()
        rig.close()


def test_a_corrupt_record_in_info_falls_back_to_the_quadratic_and_says_so():
    """No bus: a board's INFO whose record data fails its CRC (rotten storage, a bad board)."""
    rec = CalRecord.table(
        [0.0106, 0.015, 0.020],
        [0.0, 0.3],
        [[0.005, 0.002, 0.0], [0.0049, 0.0019, 0.0001]],
        stroke_min_m=0.0,
        stroke_max_m=0.005,
        frequency_hz=1000.0,
    )
    ident = codec.InfoIdentity(5, 1, 1, 0, 0, 12, 20, 100001, 200000, 20000, 3.0, 1000.0)
    scaling = codec.InfoScaling(24 / 4096, 2048.0, 1 / 4096, 2048.0, 12.0, 0.5, 2e-05, 0.00038)
    quad = codec.InfoCalibration(
        1, 33.5, -1.56, 0.0178, 4.55, 50.0, 0.0048, 0.003, 20.0, 25.0, 0.0, 0.005, 0.0106, 0.02, 1000.0
    )
    cfg = parse_config({"can": [{"interface": "virtual", "channel": "unused"}]})
    words = list(rec.words())

    def pipeline(ws):
        info = codec.BoardInfo(ident, scaling, quad, rec.info_page(), tuple(ws))
        sess = SimpleNamespace(
            cfg=cfg,
            info=info,
            serial=100001,
            node=1,
            channel=0,
            name=BOARD,
            stream_rate_sps=20000,
            excitation_frequency_hz=1000,
        )
        return make_pipeline(sess)

    good = pipeline(words)
    assert good.calibration_status["source"] == "board_table"
    words[-1] += 1e-5
    bad = pipeline(words)
    st = bad.calibration_status
    assert st["source"] == "INFO" and st["usable"]
    assert st["fallback_reason"] == "board table refused: crc_mismatch"
    assert st["board_table"]["crc32"] == f"{rec.crc32():08x}"


@slow
def test_solenoid_calibrate_store_writes_a_calibration_file_to_the_board(rig, capsys):
    tmp_path = rig.tmp
    from solenoid_service.tools import calibrate

    info, board_cal = board_info(rig)
    assert board_cal is not None
    table = made_up_table(info)
    shifted = TableCalibration(table.inductance_h, table.current_a, 0.99 * table.position_m_table)
    path = tmp_path / "table.toml"
    save_calibration(Calibration(**{**board_cal.__dict__, "position": shifted, "description": "store test"}), path)
    args = store_args(rig)
    assert calibrate.main([*args, "--store", str(path), "--store-method", "dc_sweep"]) == 0
    out = capsys.readouterr().out
    assert "stored on sn100001" in out and "dc_sweep" in out
    stored = Nvram(rig.nvram_path).get(100001)
    assert stored is not None and stored.header.cal_rec_method == codec.CalMethod.DC_SWEEP
    # the board holds the file's table, as f32
    got = CalRecord.from_words(stored.header, stored.words)
    np.testing.assert_array_equal(np.array(got.position_m), shifted.position_m_table.astype(np.float32))
    assert f"crc32 {stored.header.cal_rec_crc32:08x}" in out
    # a quadratic file is not a table: refused before anything is sent
    quad = tmp_path / "quad.toml"
    save_calibration(board_cal if board_cal.position.kind != "table" else Calibration.from_info(_page2(info)), quad)
    assert calibrate.main([*args, "--store", str(quad)]) == 1
    assert "stores a table" in capsys.readouterr().err


def self_sized_table(info: dict) -> TableCalibration:
    """Shaped like what ``--self`` writes: 17 x 257 cells running 50 um past both stops, NaN
    beyond that (each row leaves the measured region at its own L: saturation shifts it)."""
    c = info["info"]["calibration"]
    lo, hi, ov = c["stroke_min_m"], c["stroke_max_m"], 50e-6
    lh = np.linspace(0.95 * c["l_min_h"], 1.05 * c["l_max_h"], 257)
    ia = np.linspace(0.0, 0.3, 17)
    u = (lh[None, :] / (1 - 0.5 * ia[:, None] ** 2) - c["l_min_h"]) / (c["l_max_h"] - c["l_min_h"])
    x = hi + ov - (hi - lo + 2 * ov) * np.sign(u) * np.abs(u) ** 0.8
    x[(x < lo - ov) | (x > hi + ov)] = np.nan
    return TableCalibration(lh, ia, x)


@slow
def test_solenoid_calibrate_store_resamples_a_self_sized_table_the_board_then_holds(rig, capsys):
    """The defect of issue 15's bench row: ``--store`` of a 17 x 257 table with NaN cells and
    positions past the stops was refused by the board (bad_length, out_of_range)."""
    tmp_path = rig.tmp
    from solenoid_service.tools import calibrate
    from solenoid_service.tools.calibrate.store import board_calibration

    info, board_cal = board_info(rig)
    big = self_sized_table(info)
    path = tmp_path / "self.toml"
    file_cal = Calibration(**{**board_cal.__dict__, "position": big, "description": "self-sized"})
    save_calibration(file_cal, path)
    args = store_args(rig)
    _, expected = board_calibration(file_cal)
    # a bound below the resampling's error refuses before anything is written ...
    tight = f"{expected.max_error_m * 1e6 / 2:.3f}"
    assert calibrate.main([*args, "--store", str(path), "--store-max-resample-error-um", tight]) == 1
    assert "store-max-resample-error-um" in capsys.readouterr().err
    assert Nvram(rig.nvram_path).get(100001) is None
    # ... one above it stores the resampled table, and says how far it moved
    loose = f"{expected.max_error_m * 1e6 * 2 + 1:.3f}"
    assert calibrate.main([*args, "--store", str(path), "--store-max-resample-error-um", loose]) == 0
    out = capsys.readouterr().out
    assert "from 17 x 257 to 8 x 32" in out and f"{expected.max_error_m * 1e6:.2f} um" in out
    assert "stored on sn100001" in out
    stored = Nvram(rig.nvram_path).get(100001)
    assert stored is not None
    got = CalRecord.from_words(stored.header, stored.words)
    assert (got.n_i, got.n_l) == (8, 32)
    np.testing.assert_array_equal(np.array(got.position_m), expected.table.position_m_table.astype(np.float32))
    # the closed-stop plateau is in the stored table: the highest L reads x = stroke_min (within 1 um)
    assert np.all(np.array(got.position_m)[:, -1] - board_cal.stroke_min_m < 1e-6)


@slow
def test_a_self_calibration_goes_as_a_curve_and_a_fresh_host_reads_what_the_file_reads(rig, capsys):
    """``--store`` of a file holding a de-saturated curve (what ``--self`` writes) stores the curve
    record (model 2); after a power cycle a fresh service expands it into the file's table."""
    tmp_path = rig.tmp
    from solenoid_service.tools import calibrate

    info, board_cal = board_info(rig)
    curve = self_like_curve(info)
    file_cal = Calibration(
        **{**board_cal.__dict__, "position": curve.table(), "desaturated": curve, "description": "self-like"}
    )
    path = tmp_path / "self-curve.toml"
    save_calibration(file_cal, path)
    args = store_args(rig)
    assert calibrate.main([*args, "--store", str(path)]) == 0
    out = capsys.readouterr().out
    assert "curve record" in out and "stored on sn100001" in out
    stored = Nvram(rig.nvram_path).get(100001)
    assert stored is not None and stored.header.cal_rec_model == codec.CAL_RECORD_MODEL_CURVE
    assert stored.header.cal_rec_n_l <= 128 and stored.header.cal_rec_n_words == 2 * stored.header.cal_rec_n_l + 1

    rig.runner.power_cycle(1)
    fresh, states = rig.service("fresh")
    try:
        assert wait_for(lambda: calibration_of(fresh).get("source") == "board_table", ONLINE_S)
        cal = calibration_of(fresh)
        assert cal["board_table"]["model"] == "curve" and cal["fallback_reason"] is None, cal
        got = valid_positions(states, 40, ONLINE_S)[-40:]
        lh = np.array([s.inductance_h for s in got])
        i_dc = np.array([s.current_dc_a for s in got])
        x_published = np.array([s.position_m for s in got])
        x_file = load_calibration(path).position.position_m(lh, i_dc)
        # the curve's resampling onto <= 128 knots, well under a micrometre, and f32 on the wire
        np.testing.assert_allclose(x_published, x_file, rtol=0, atol=0.5e-6)
    finally:
        fresh.stop()


@slow
def test_a_board_that_knows_only_tables_gets_the_files_table_instead_of_its_curve(rig, capsys, monkeypatch):
    """PROTOCOL.md 4.8, compatibility: a firmware of the table-only release answers a curve's
    CMD_CAL_BEGIN with ``unsupported``; ``--store`` then stores the file's table, resampled."""
    tmp_path = rig.tmp
    import types

    from solenoid_protocol import calrecord as real
    from solenoid_service.tools import calibrate
    from solenoid_sim import nvram as sim_nvram

    def old_check_header(header):
        if int(header.cal_rec_model) != codec.CAL_RECORD_MODEL_TABLE:
            return codec.CalRecordStatus.UNSUPPORTED
        return real.check_header(header)

    # the simulated firmware's rule book only (the host's is the real one)
    old_rules = types.SimpleNamespace(**{**vars(real), "check_header": old_check_header})
    monkeypatch.setattr(sim_nvram, "calrecord", old_rules)
    info, board_cal = board_info(rig)
    curve = self_like_curve(info)
    path = tmp_path / "self-curve.toml"
    save_calibration(
        Calibration(**{**board_cal.__dict__, "position": curve.table(), "desaturated": curve, "description": "c"}),
        path,
    )
    args = store_args(rig)
    assert calibrate.main([*args, "--store", str(path), "--store-max-resample-error-um", "100"]) == 0
    out = capsys.readouterr().out
    assert "does not take curve records (unsupported): storing the table instead" in out, out
    stored = Nvram(rig.nvram_path).get(100001)
    assert stored is not None and stored.header.cal_rec_model == codec.CAL_RECORD_MODEL_TABLE
    assert stored.header.cal_rec_n_l <= 32 and stored.header.cal_rec_n_i <= 8


def _page2(info: dict) -> codec.InfoCalibration:
    return codec.InfoCalibration(**info["info"]["calibration"])


def test_a_session_stops_waiting_for_record_pages_that_never_come():
    """No bus: pages 0..2 of a board announcing 5 pages, then silence on pages 3 and 4."""
    from solenoid_service.runtime.session import RECORD_WAIT_REQUESTS, BoardSession

    cfg = parse_config({"can": [{"interface": "virtual", "channel": "unused"}]})
    sent = []
    sess = BoardSession(0, 1, cfg, send=lambda m: sent.append(m) or True)
    ident = codec.InfoIdentity(5, 1, 1, 0, 0, 12, 20, 100001, 200000, 20000, 3.0, 1000.0)
    scaling = codec.InfoScaling(24 / 4096, 2048.0, 1 / 4096, 2048.0, 12.0, 0.5, 2e-05, 0.00038)
    quad = codec.InfoCalibration(
        1, 33.5, -1.56, 0.0178, 4.55, 50.0, 0.0048, 0.003, 20.0, 25.0, 0.0, 0.005, 0.0106, 0.02, 1000.0
    )
    now = 1_000_000_000
    sess.request_info(now)
    for page in (ident, scaling, quad):
        sess.on_message(page, now)
    assert sess.info is None  # page 3 is announced: wait for it, asking again
    asked = 0
    while sess.info is None and asked < 10:
        now += 60_000_000_000  # past any back-off
        sess.request_info(now)
        asked += 1
    assert asked == RECORD_WAIT_REQUESTS + 1
    assert sess.info is not None and sess.info.cal_record is None and sess.info.calibration == quad
    assert sum(isinstance(m, codec.RequestInfo) for m in sent) == 1 + RECORD_WAIT_REQUESTS
