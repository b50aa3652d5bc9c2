"""Smoke test of the benchmark suite: ``solenoid-bench --short`` on two fast rows, as a subprocess.

One sub-benchmark script (``kernel``: bench/bench_kernel.py) and one end-to-end row (``latency``:
solenoid-sim -> udp_multicast CAN -> solenoid-service -> Zenoh -> the bench's subscriber, separate
processes in the private network namespace ``make test`` runs the suite in). It checks that the
result files and PNGs are written with the expected keys and units; it asserts no timing goal
(the machine is shared and noisy).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from solenoid_bench.rig import require_private_netns

BIN = Path(sys.executable).parent
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def bench_out(tmp_path_factory):
    try:
        require_private_netns()
    except RuntimeError as err:
        pytest.skip(str(err))
    out = tmp_path_factory.mktemp("bench-results")
    p = subprocess.run(
        [str(BIN / "solenoid-bench"), "--short", "--rows", "kernel,latency", "--plain", "--out-dir", str(out)],
        capture_output=True,
        text=True,
        # a hang guard, not a goal: 99 s alone at load ~10; under make test at load ~20 the 120 s this
        # had errored all three tests
        timeout=600,
    )
    assert p.returncode == 0, p.stdout[-4000:] + p.stderr[-4000:]
    return out, p.stdout


def test_summary_lists_the_files_and_goals(bench_out):
    out, stdout = bench_out
    summary = json.loads((out / "summary_short.json").read_text())
    assert summary["mode"] == "short"
    assert set(summary["files"]) == {"kernel.json", "latency.json"}
    assert summary["errors"] == {}
    assert summary["git_rev"] and summary["machine"]["cpu_model"]
    rows = {g["row"] for g in summary["goals"]}
    assert "Real-time Dt, end to end" in rows
    for g in summary["goals"]:
        assert {"measured", "unit", "goal", "met"} <= set(g)
    assert "wall time" in stdout


def test_latency_row_has_units_settings_and_png(bench_out):
    out, _ = bench_out
    doc = json.loads((out / "latency.json").read_text())
    assert doc["schema"] == "solenoid-bench/result/v1" and doc["mode"] == "short"
    assert doc["git_rev"] and doc["cpu_model"] and doc["settings"]
    figures = {f["name"]: f for f in doc["figures"]}
    # Eq. 23 shift at arrival and the latency percentiles, each with its unit
    assert figures["dt_arrival_single_service"]["unit"] == "ms"
    for name in ("latency_p50", "latency_p99", "latency_max"):
        assert figures[name]["unit"] == "ms"
    assert all(isinstance(f["unit"], str) for f in doc["figures"])
    assert doc["pngs"] == ["fig_latency.png"]
    png = out / "fig_latency.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_kernel_subbenchmark_keeps_its_own_format(bench_out):
    out, _ = bench_out
    doc = json.loads((out / "kernel.json").read_text())
    assert doc["benchmark"] == "kernel" and doc["git_rev"] and doc["cpu_model"]
    units = {r["name"]: r["unit"] for r in doc["results"]}
    assert units["chain_stream"] == "sample_pairs/s"
    assert (out / doc["pngs"][0]).read_bytes()[:4] == b"\x89PNG"


@pytest.fixture(scope="module")
def faults_out(tmp_path_factory):
    try:
        require_private_netns()
    except RuntimeError as err:
        pytest.skip(str(err))
    out = tmp_path_factory.mktemp("bench-faults")
    p = subprocess.run(
        [str(BIN / "solenoid-bench"), "--short", "--rows", "faults,soak", "--plain", "--out-dir", str(out)],
        capture_output=True,
        text=True,
        timeout=900,  # three faults and a 60 s soak, each with fresh processes, on a busy 2-core box
    )
    assert p.returncode == 0, p.stdout[-4000:] + p.stderr[-4000:]
    return out


# The fault and soak rows' smoke run takes 3-4 min of fresh processes (6+ min at load 20): `long`
# (make test-long). The faults it runs are tests/e2e/test_e2e_faults.py's implementation, whose
# bus-off case is in the default run.
@pytest.mark.long
def test_faults_row_reports_every_figure_per_fault(faults_out):
    doc = json.loads((faults_out / "faults.json").read_text())
    assert doc["benchmark"] == "faults" and doc["mode"] == "short"
    assert set(doc["series"]) == {"excitation_sweep", "attack_samples", "interface_bus_off"}
    for name, o in doc["series"].items():
        assert not o["error"], (name, o["error"])
        assert {"available", "valid_share", "worst_valid_um", "detect_s", "recover_s", "current_safe"} <= set(o)
    units = {f["name"]: f["unit"] for f in doc["figures"]}
    assert units["attack_samples_worst_valid_error"] == "um" and units["interface_bus_off_time_to_recover"] == "s"
    assert doc["pngs"] == ["fig_faults.png"]
    assert (faults_out / "fig_faults.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.long
def test_soak_row_samples_rss_losses_and_latency(faults_out):
    doc = json.loads((faults_out / "soak.json").read_text())
    assert doc["benchmark"] == "soak" and doc["settings"]["duration_s"] == 60.0
    samples = doc["series"]["samples"]
    assert len(samples) >= 10
    assert {"t_s", "rss_mib", "lost_frames", "arrival_latency_p99_ms", "estimate_rate_hz"} <= set(samples[0])
    units = {f["name"]: f["unit"] for f in doc["figures"]}
    assert units["rss_slope"] == "MiB/min" and units["lost_frames"] == "frames"
    assert (faults_out / "fig_soak.png").read_bytes()[:4] == b"\x89PNG"
