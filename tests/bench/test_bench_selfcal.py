"""The ``selfcal`` bench row (issue 15): its plan, its report, and a ``--short`` smoke run.

The plan tests hold the row to the issue's rule that static positions are no calibration points:
the free and held currents are checked against the calibration tool's own plan (its sweep levels
and its ``--self`` release and contact currents), not against numbers copied here. The report
tests feed synthetic level rows with a refusal in them: the row must record it with its reason
and fail the goal, never crash or pass it. The smoke run drives the real processes (simulator,
``solenoid-calibrate``, services) in the private network namespace, ``--self`` with a short
timeout: whether it finishes or not, the row must say which.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from solenoid_bench import selfcal_row as sr
from solenoid_bench.report import Result

REPO = Path(__file__).resolve().parents[2]


# ----------------------------------------------------------------------------- plan
@pytest.mark.parametrize("profile", sr.PROFILES)
def test_static_currents_are_no_calibration_points(profile):
    from solenoid_service.tools.calibrate.analysis import sweep_plan
    from solenoid_service.tools.calibrate.cli import PULL_IN_FRACTION
    from solenoid_service.tools.calibrate.selfcal import CONTACT_FACTORS, RELEASE_FACTORS

    ipi = sr.pull_in_a(profile)
    assert 0.01 < ipi < 0.4
    # the full plan and the short one (units, --short)
    levels = sr.free_levels(profile) + sr.free_levels(profile, sr.UNIT_FREE_FRACTIONS, sr.UNIT_HELD_FRACTIONS)
    free = np.array([lv.current_a for lv in levels if lv.how == "free"])
    held = np.array([lv.current_a for lv in levels if lv.how == "held"])
    # the DC sweep's default levels, from the tool's own plan: 8 steps up to 90 % of the same pull-in
    plan = sweep_plan("current", PULL_IN_FRACTION * ipi, 8, settle_s=0.8, average_s=0.5, ramp_s=0.2)
    sweep = np.unique(np.asarray(plan.setpoints, dtype=float))
    assert sweep.size == 9
    release = np.array(RELEASE_FACTORS) * ipi
    used = np.concatenate([sweep, release])
    gap = np.min(np.abs(free[:, None] - used[None, :]), axis=1)
    assert np.all(gap > 0.02 * ipi), (free, used)
    assert free.max() < 0.9 * ipi  # below pull-in: free equilibria
    contacts = np.array(CONTACT_FACTORS) * ipi
    assert np.all(held > ipi)  # above pull-in: on the closed stop
    assert np.all(np.min(np.abs(held[:, None] - contacts[None, :]), axis=1) > 0.05 * ipi)


@pytest.mark.parametrize("profile", sr.PROFILES)
def test_stop_and_open_runs_cover_the_ends_of_the_stroke(profile):
    from solenoid_sim.profile import load_profile

    me = load_profile(profile).stored_calibration
    stops = sr.stop_runs(profile)
    xs = [sets["x_stop_m"] for sets, _ in stops]
    assert min(xs) < 0.1 * me.stroke_max_m and all(0 < x < me.x0_m for x in xs)
    for _, lv in stops:
        assert [x.how for x in lv] == ["transit", "stop"]
        assert 0 < lv[1].current_a <= sr.current_cap_a(profile)
    opens = sr.open_runs(profile)
    for sets, _ in opens:
        assert sets["g_m_s2"] < 0 and sets["mass_kg"] > 0  # a push toward the open end
    # the largest push moves the 0 A rest gap most of the way from x0 to the open end
    push_n = max(sets["mass_kg"] * -sets["g_m_s2"] for sets, _ in opens)
    assert me.x0_m + push_n / me.spring_k_n_per_m > me.x0_m + 0.8 * (me.stroke_max_m - me.x0_m)


# ----------------------------------------------------------------------------- report
def _row(how, i_a, x, errs):
    return {"how": how, "current_a": i_a, "x_true_m": x, "err_m": dict(errs), "note": ""}


def _ctx(tmp_path, parts=sr.PARTS):
    res = Result(name="selfcal", title="t")
    ctx = sr.Ctx(rig=None, opts=sr.Options(parts=parts), workdir=tmp_path, out_dir=tmp_path, log=print, res=res)  # type: ignore[arg-type]
    return ctx, res


def test_report_judges_self_and_records_a_refusal(tmp_path):
    ctx, res = _ctx(tmp_path, parts=("static",))
    rows = [
        _row("free", 0.03, 2.9e-3, {"nominal-impedance": 90e-6, "self-impedance": 12e-6}),
        _row("stop", 0.10, 0.4e-3, {"nominal-impedance": -150e-6, "self-impedance": -15e-6}),
        _row("held", 0.19, 0.0, {"nominal-impedance": 200e-6, "self-impedance": 25e-6}),
    ]
    d = {
        "profile": "ds05a",
        "calibrations": {
            "dcsweep": {"ok": False, "rc": 1, "reason": "board silent", "wall_s": 3.0},
            "self": {"ok": True, "rc": 0, "reason": "", "wall_s": 300.0},
        },
        "static_rows": rows,
    }
    sr.report_profile(ctx, d, ["nominal", "self"])
    goals = {g["row"]: g for g in res.goals}
    g = goals["selfcal: static RMS over the stroke after --self, ds05a"]
    assert g["measured"] == pytest.approx(np.sqrt((12e-6**2 + 15e-6**2) / 2))
    assert g["met"] is True
    assert goals["selfcal: held at currents the calibration never used, ds05a"]["met"] is True
    walls = [f for f in res.figures if f["name"] == "calibration_wall" and f["kind"] == "dcsweep"]
    assert "refused: board silent" in walls[0]["description"]

    # the same rows with --self refused: the goal fails, with the reason, and measures nothing
    ctx, res = _ctx(tmp_path, parts=("static",))
    d["calibrations"]["self"] = {"ok": False, "rc": 1, "reason": "no end-stop contact detected", "wall_s": 9.0}
    sr.report_profile(ctx, d, ["nominal"])
    g = {g["row"]: g for g in res.goals}["selfcal: static RMS over the stroke after --self, ds05a"]
    assert g["met"] is False and g["measured"] is None
    assert "no end-stop contact detected" in g["limited_by"]


def test_units_report_counts_refusals_with_their_reasons(tmp_path):
    ctx, res = _ctx(tmp_path)
    units = {
        "profile": "ds05a",
        "seed": 7,
        "units": [
            {"unit": 1, "self_ok": True, "reason": "", "nominal_rms_m": 80e-6, "self_rms_m": 9e-6},
            {"unit": 2, "self_ok": False, "reason": "timed out after 60 s (stopped)", "nominal_rms_m": 70e-6},
            {"unit": 3, "self_ok": False, "reason": "timed out after 60 s (stopped)", "nominal_rms_m": 95e-6},
        ],
    }
    for u in units["units"]:
        u.setdefault("self_rms_m", None)
    sr.report_units(ctx, units)
    assert units["summary"] == "2 of 3 refused: 2x timed out after 60 s (stopped)"
    (g,) = res.goals
    assert g["met"] is False and g["measured"] == pytest.approx(9e-6)
    sr.fig_units(ctx, units)
    assert (tmp_path / "fig_selfcal_units.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    ctx, res = _ctx(tmp_path)
    units["units"] = units["units"][:1]
    sr.report_units(ctx, units)
    assert res.goals[0]["met"] is True


def test_hot_shift_is_hot_minus_cold_at_the_same_current(tmp_path):
    ctx, res = _ctx(tmp_path, parts=("hot",))
    cold = [_row("free", i, 2e-3, {"self-impedance": e}) for i, e in ((0.03, 5e-6), (0.06, -3e-6))]
    hot = [_row("free", i, 2e-3, {"self-impedance": e}) for i, e in ((0.03, 9e-6), (0.06, -15e-6))]
    d = {
        "profile": "ds05a",
        "calibrations": {
            "dcsweep": {"ok": False, "rc": 1, "reason": "x", "wall_s": 1.0},
            "self": {"ok": True, "rc": 0, "reason": "", "wall_s": 1.0},
        },
        "hot": {"impedance": {"cold": cold, "hot": hot}},
    }
    sr.report_profile(ctx, d, ["self"])
    assert d["hot"]["impedance"]["shift_m"]["self-impedance"] == pytest.approx([4e-6, -12e-6])
    (g,) = [g for g in res.goals if "hot-coil" in g["row"]]
    assert g["measured"] == pytest.approx(np.sqrt((16 + 144) / 2) * 1e-6)
    assert g["met"] is True  # 8.9 um RMS <= 10 um, though one level moved 12 um


# ----------------------------------------------------------------------------- smoke (processes)
@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    from solenoid_bench.rig import require_private_netns

    try:
        require_private_netns()
    except RuntimeError as err:
        pytest.skip(str(err))
    out = tmp_path_factory.mktemp("selfcal-results")
    work = out / "work"
    # --self with a short timeout: on a branch where it is slow, the row must record the timeout
    # as a refusal (and store the DC sweep's table instead); where it is quick, it is judged.
    p = subprocess.run(
        [
            sys.executable,
            str(REPO / "bench" / "bench_selfcal.py"),
            "--short",
            "--parts",
            "static,store,units",
            "--units",
            "1",
            "--self-timeout-s",
            "45",
            "--out-dir",
            str(out),
            "--workdir",
            str(work),
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert p.returncode == 0, p.stdout[-4000:] + p.stderr[-4000:]
    return json.loads((out / "selfcal.json").read_text()), out, p.stdout


# About 5 min of processes (a --self run, services per calibration kind): `make test-long`.
@pytest.mark.long
@pytest.mark.slow
@pytest.mark.timeout(960)
def test_short_row_runs_end_to_end_and_says_what_it_refused(smoke):
    doc, out, stdout = smoke
    assert doc["benchmark"] == "selfcal" and doc["mode"] == "short"
    (prof,) = doc["series"]["profiles"]
    cal = prof["calibrations"]
    assert cal["dcsweep"]["ok"], cal  # the DC sweep works on every branch
    rows = prof["static_rows"]
    assert {r["how"] for r in rows} == {"free", "held", "stop", "open"}
    # positions over the stroke, from the closed stop to beyond the spring's rest point
    xs = [r["x_true_m"] for r in rows]
    assert min(xs) < 5e-6 and max(xs) > 3.3e-3
    figs = {(f["name"], f.get("kind")): f["value"] for f in doc["figures"] if f.get("profile") == "ds05a"}
    nominal = figs[("static_rms_stroke", "nominal")]
    assert nominal is not None and nominal > 20e-6  # INFO's quadratic misses this plant (issue 15: 95 um)
    goals = {g["row"]: g for g in doc["goals"]}
    g = goals["selfcal: static RMS over the stroke after --self, ds05a"]
    if cal["self"]["ok"]:
        assert g["measured"] is not None
    else:
        assert g["met"] is False and cal["self"]["reason"] in g["limited_by"]
    assert "earlier_refusals" in cal["self"]
    st = prof["store"]
    if st["source_kind"] == "self":  # a --self file goes as a curve record, anything else as a table
        assert st["resampled"]["record"] == "curve" and st["resampled"]["to_shape"][1] <= 128, st
    else:
        assert st["resampled"]["to_shape"][0] <= 8 and st["resampled"]["to_shape"][1] <= 32
    assert st["rc"] == 0, st  # the file as the tool wrote it is stored
    assert st["source"] == "board_table", st  # the fresh service plugged and played on the stored table
    assert st["same_run_diff_max_m"] is not None
    (unit,) = doc["series"]["units"]["units"]
    # on a loaded box a unit's verification run may fail (the simulator falls behind): then said
    assert unit["nominal_rms_m"] is not None or unit["verify_error"]
    assert unit["self_ok"] or unit["reason"]
    assert "refused" in doc["series"]["units"]["summary"]
    for png in doc["pngs"]:
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "fig_selfcal_static.png" in doc["pngs"] and "fig_selfcal_units.png" in doc["pngs"]
