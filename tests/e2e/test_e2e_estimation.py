"""End to end, separate processes: solenoid-sim -> udp_multicast CAN -> solenoid-service -> Zenoh.

A subscriber compares the published estimates with the simulator's ground truth.
The service runs plug-and-play from the board's INFO record (the nominal
calibration a manufacturer stores, deliberately not the simulated plant's true
curve), so the position tolerance here is the plug-and-play one; the bench
measures the calibrated figures.
"""

import numpy as np
import pytest

from solenoid_protocol import payloads as pl

from .conftest import truth_at

BOARD = "sn100001"
FS = 20000.0


def board_time_map(tr):
    """(t_ns -> board time s) from the truth's own stamps."""
    t = tr["t_ns"]
    k = tr["sample_index"] / FS
    return lambda t_ns: np.interp(t_ns, t, k)


def start(rig, *sim_args, keepalive="always", **svc_sections):
    sim = rig.start_sim("--nodes", "1", *sim_args)
    cfg = rig.service_config(keepalive={"mode": keepalive}, **svc_sections)
    svc = rig.start_service(cfg)
    col = rig.collector()
    assert col.wait(lambda c: (f"solenoid/{BOARD}/alive", __import__("zenoh").SampleKind.PUT) in c.alive, 60), (
        rig.logs()
    )
    return sim, svc, col


def plateau(est, tr, to_board, t0, t1):
    tb = to_board(est["t_ns"].astype(np.float64))
    m = (tb >= t0) & (tb <= t1) & ((est["flags"] & pl.StateFlags.VALID) > 0)
    assert m.sum() > 0.5 * (t1 - t0) * 1000, f"only {m.sum()} valid estimates in [{t0}, {t1}] s"
    e = est[m]
    return e, {f: truth_at(tr, e["t_ns"], f) for f in ("position_m", "force_ext_n", "current_a")}


@pytest.mark.slow
def test_static_position_and_weight(rig):
    # weight on 3-5 s, off 5-7 s, on 7-9 s (board time)
    sim, svc, col = start(rig, "--scenario", "weight", "--set", "start_s=3", "--set", "on_s=2", "--set", "off_s=2")
    ok, reply = rig.command(col.session, BOARD, "current", {"current_a": 0.06})
    assert ok, reply
    assert col.wait(lambda c: c.truth and c.truth[-1].sample_index0 / FS > 9.0, 40), rig.logs()
    tr = col.truth_arrays()
    est = col.state_array()
    to_board = board_time_map(tr)
    off, off_t = plateau(est, tr, to_board, 5.6, 6.9)
    on1, on1_t = plateau(est, tr, to_board, 3.6, 4.9)
    on2, on2_t = plateau(est, tr, to_board, 7.6, 8.9)
    # static position, plug-and-play calibration (INFO quadratic vs the plant's reluctance curve)
    for e, t in ((off, off_t), (on1, on1_t), (on2, on2_t)):
        err = np.mean(e["position_m"]) - np.mean(t["position_m"])
        # plug and play: the INFO quadratic misses the plant's curve by ~30-90 µm here (the bench's
        # calibrated rows hold the accuracy goal); a wiring or timing fault would be off by mm
        assert abs(err) < 150e-6, f"static position error {err * 1e6:.1f} µm"
    # the 4.00 g weight: 39.2 mN (paper Sect. 6.4/7.4), seen as the step of the force estimate
    f_on = 0.5 * (np.mean(on1["force_ext_n"]) + np.mean(on2["force_ext_n"]))
    f_off = np.mean(off["force_ext_n"])
    assert abs((f_on - f_off) - 0.0392) < 0.006, f"weight step {1e3 * (f_on - f_off):.1f} mN"
    assert abs(f_off) < 0.006
    assert abs(np.mean(on1["force_ext_n"]) - np.mean(on1_t["force_ext_n"])) < 0.008


@pytest.mark.slow
def test_contact_force_follows_truth(rig):
    # Spring-damper object (paper Eq. 24, Ke = 1000 N/m, De = 0.1 N s/m), DC drive modulated at 2 Hz.
    sim, svc, col = start(rig, "--scenario", "contact", "--set", "frequency_hz=2")
    ok, reply = rig.command(col.session, BOARD, "current", {"current_a": 0.12})
    assert ok, reply
    assert col.wait(lambda c: c.truth and c.truth[-1].sample_index0 / FS > 6.0, 40), rig.logs()
    tr = col.truth_arrays()
    est = col.state_array()
    to_board = board_time_map(tr)
    e, t = plateau(est, tr, to_board, 4.0, 6.0)  # four whole periods
    tb = to_board(e["t_ns"].astype(np.float64))
    basis = np.column_stack([np.ones_like(tb), np.cos(2 * np.pi * 2 * tb), np.sin(2 * np.pi * 2 * tb)])
    ce = np.linalg.lstsq(basis, e["force_ext_n"], rcond=None)[0]
    ct = np.linalg.lstsq(basis, t["force_ext_n"], rcond=None)[0]
    amp_e, amp_t = np.hypot(*ce[1:]), np.hypot(*ct[1:])
    assert amp_t > 0.005, f"the contact force hardly varies ({amp_t * 1e3:.2f} mN): scenario not in contact?"
    ratio_db = 10 * np.log10(amp_t / amp_e)  # paper Eq. 25
    assert abs(ratio_db) < 1.0, f"Ef = {ratio_db:.2f} dB (true {amp_t * 1e3:.1f} mN, est {amp_e * 1e3:.1f} mN)"
