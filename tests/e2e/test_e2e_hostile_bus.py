"""End to end, separate processes: a hostile sender on the board's bus, refereed by the ground truth.

Issue 14 section 4 found, from a separate process at 5,000 frames/s, that random SAMPLES payloads on a
board's id cut its estimates to about 30 % and that corrupt frames could become estimates. The
in-process tests (tests/service_core/test_ingest_hostile.py) hold the tracker to the exact rules;
this one runs the shipped programs: solenoid-sim, solenoid-service, and an attacker process on the
same udp_multicast bus (inside the test's network namespace, hop_limit=0), and judges the
published estimates against the simulator's truth, matched by board sample index.

Asserted loosely enough for a loaded 2-core box (the bench holds tight figures):
- the estimates keep coming: the share received during the attack is at least 80 % of the share
  received just before it (a starved subscriber misses publications either way, so the two are
  compared, not the absolute rate);
- no VALID estimate during the attack is wrong: its position error against the truth stays inside
  the baseline's worst error plus 50 um (a corrupt window gives errors of millimetres).
"""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

from solenoid_bench import faults
from solenoid_protocol import payloads as pl

from .conftest import RT_PRIORITY, realtime_prefix

# The test is about what the frames say, not about CPU: on a busy 2-core box the attacker (a
# Python process sending 5,000 frames/s) and other jobs starve the board and the service alike,
# and the rate fell to 56 % of the baseline for that reason alone. Where SCHED_FIFO is allowed
# the board and the service run as a real-time host runs them (deploy/README.md); the attacker
# keeps the normal policy.
RT = realtime_prefix()

pytestmark = pytest.mark.slow

BASELINE_S = 3.0
ATTACK_S = 4.0
ATTACK_RATE_HZ = 5000
ATTACK_MAX_FRAMES = int(ATTACK_S * ATTACK_RATE_HZ)  # a bounded load
FS = 20_000

# The attacker of the fault-injection suite (one implementation): it learns the board's SAMPLES id
# from the bus as a sniffer would, then sends random 64-byte payloads on it at a paced rate.
ATTACKER = faults.ATTACKER
UDP_PORT = 43113  # python-can's udp_multicast default, which this rig's processes use


def _errors_by_index(states: list, truth: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(sample_index, valid, |x_hat - x_true| m) of estimates whose instant the truth covers."""
    k_t = truth["sample_index"]
    order = np.argsort(k_t)
    k_t, x_t = k_t[order], truth["position_m"][order]
    k = np.array([s.sample_index for s in states], dtype=np.int64)
    ok = (k >= k_t[0]) & (k <= k_t[-1])
    x_hat = np.array([s.position_m for s in states])[ok]
    err = np.abs(x_hat - np.interp(k[ok], k_t, x_t))
    valid = np.array([s.valid for s in states])[ok]
    return k[ok], valid, err


def test_random_samples_payloads_from_another_process(rig):
    rig.start_sim("--nodes", "1", "--scenario", "free", prefix=RT or [])
    rt = {"realtime": {"scheduling_policy": "fifo", "scheduling_priority": RT_PRIORITY}} if RT else {}
    rig.start_service(rig.service_config(**rt))
    col = rig.collector()
    assert col.wait(lambda c: len(c.states) > 0, 90), rig.logs()
    t_base = col.states[-1][0]
    assert col.wait(lambda c: c.states[-1][0] >= t_base + BASELINE_S * 1e9, BASELINE_S + 60), rig.logs()

    attacker = subprocess.Popen(
        [sys.executable, "-c", ATTACKER, "samples", rig.group, str(UDP_PORT), str(ATTACK_RATE_HZ), str(ATTACK_S), "14"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        first = attacker.stdout.readline()
        assert first.startswith("attacking"), first + attacker.stdout.read()
        t_attack0 = time.time_ns()
        out, _ = attacker.communicate(timeout=ATTACK_S * 10 + 60)
        t_attack1 = time.time_ns()
    finally:
        if attacker.poll() is None:
            attacker.kill()
            attacker.wait()
    assert attacker.returncode == 0, out
    sent = int(out.split()[out.split().index("sent") + 1])
    assert sent == ATTACK_MAX_FRAMES, out
    # Let the estimates of the attack window arrive (and the truth cover them).
    assert col.wait(lambda c: c.states[-1][0] > t_attack1 + 1e9, 60), rig.logs()

    with col.cond:
        base = [s for rx, _, s in col.states if t_base <= rx < t_attack0]
        during = [s for rx, _, s in col.states if t_attack0 + 0.2e9 <= rx < t_attack1]
    truth = col.truth_arrays()
    kb, vb, eb = _errors_by_index(base, truth)
    kd, vd, ed = _errors_by_index(during, truth)
    assert vb.sum() > 100 and kd.size > 100, (len(base), len(during))

    # Estimates received per board second (1,000 expected), before and during the attack.
    def share(k):
        return np.unique(k).size / max(1.0, (k.max() - k.min()) / FS * 1000)

    s_base, s_during = share(kb), share(kd)
    worst_base = float(eb[vb].max())
    worst_during = float(ed[vd].max()) if vd.any() else 0.0
    print(
        f"attack: {sent} random SAMPLES frames in {(t_attack1 - t_attack0) / 1e9:.2f} s; estimates received "
        f"{s_base:.1%} before, {s_during:.1%} during; VALID {vb.mean():.1%} / {vd.mean():.1%}; worst VALID "
        f"error {worst_base * 1e6:.1f} um before, {worst_during * 1e6:.1f} um during"
    )
    assert s_during >= 0.8 * s_base, f"estimates fell from {s_base:.1%} to {s_during:.1%} of the rate"
    assert vd.mean() >= 0.8 * vb.mean(), f"VALID share fell from {vb.mean():.1%} to {vd.mean():.1%}"
    assert worst_during <= worst_base + 50e-6, (
        f"a VALID estimate {worst_during * 1e6:.0f} um from the truth during the attack"
    )
    # The service counted what it refused (health), rather than believing it.
    flags = pl.StateFlags
    assert not any(s.flags & flags.ID_CONFLICT for s in during)
