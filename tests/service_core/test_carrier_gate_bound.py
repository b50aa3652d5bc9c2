"""LOW_CARRIER's noise bound must hold for the windows it lets through (issue 14 section 1, at ~1 V).

A synthetic coil, no simulator: the fake board's quadratic INFO calibration, R = 20 ohm, the mover
at rest at 3 mm, 0.1 A DC, white Gaussian noise of 0.7 LSB on both ADC channels before the 12-bit
rounding. The carrier amplitude sets the real per-window position noise; the levels below put it
from 0.70 to 1.60 times ``max_position_std_m`` (the DS-05A simulator at 1.0 V is about 1.15). The
truth is known exactly: every window's own position, its STATE's ``inductance_h`` through the
calibration, against the 3 mm. The real noise of a level is the scatter of all its windows.

The gate compares a predicted sigma_x with ``max_position_std_m``. Predicted from one window's fit
residual (``noise_smoothing_windows = 1``, the gate before the average) it is good to ~13 %, and
the windows whose residual happened to be low passed, with the error of the real noise:
:func:`test_one_window_gate_lets_the_bound_be_broken` shows it (the reproduction; on this branch,
at 1.09, 1.17 and 1.28 times the bound 18 %, 10 % and 2.3 % of the windows passed, and 15 of the
1217 passed there were beyond 3 sigma_max). With the default average the windows it passes have
real noise within the bound: :func:`test_the_averaged_gate_holds_the_bound` (0.08 %, 0 and 0
passed at those levels). Both chains, equal flags.
"""

from __future__ import annotations

import numpy as np
import pytest

from solenoid_protocol import BoardInfo, InfoCalibration, InfoIdentity, InfoScaling
from solenoid_protocol.payloads import StateFlags
from solenoid_service.config import EstimationConfig
from solenoid_service.estimate import chain as cchain
from solenoid_service.estimate.models import Calibration
from solenoid_service.estimate.stream import ClockMapper
from solenoid_service.runtime.pipeline import BoardPipeline

from .fakeboard import A_CAL, B_CAL, C_CAL, I_LSB, V_LSB, l_of_x

INFO = BoardInfo(
    InfoIdentity(3, 1, 1, 0, 0, 12, 20, 7, 200000, 20000, 3.0, 1000.0),
    InfoScaling(V_LSB, 2048.0, I_LSB, 2048.0, 12.0, 0.5, 20e-6),
    InfoCalibration(
        1, A_CAL, B_CAL, C_CAL, 4.55, 50.0, 0.0048, 0.003, 20.0, 20.0, 0.0, 0.005, l_of_x(0.005), l_of_x(0.0), 1000.0
    ),
)
CAL = Calibration.from_info(INFO.calibration)
FS, FC, N = 20000, 1000, 20
X_M, R_OHM, I_DC_A, NOISE_LSB = 0.003, 20.0, 0.1, 0.7
SIGMA_MAX_M = EstimationConfig.max_position_std_m
N_WINDOWS = 4000  # per level
# carrier amplitudes (V); the real noise each gives, in units of sigma_max, is measured (about
# 2.1 V / amplitude: 0.70, 0.88, 0.99, 1.09, 1.17, 1.28, 1.39, 1.60)
LEVELS_V = (3.0, 2.4, 2.1, 1.9, 1.8, 1.65, 1.5, 1.3)
CHAINS = ["python", "c"] if cchain.available() else ["python"]


def codes(amp_v: float, seed: int, n_windows: int = N_WINDOWS):
    rng = np.random.default_rng(seed)
    k = np.arange((n_windows + 1) * N)
    lh = float(CAL.position.inductance_h_at(X_M, I_DC_A))
    z = complex(R_OHM, 2 * np.pi * FC * lh)
    ph = 2 * np.pi * (k % N) / N
    v = R_OHM * I_DC_A + amp_v * np.sin(ph)
    i = I_DC_A + amp_v / abs(z) * np.sin(ph - np.angle(z))
    vc = np.round(v / V_LSB + 2048 + rng.normal(0, NOISE_LSB, k.size)).astype(np.uint16)
    ic = np.round(i / I_LSB + 2048 + rng.normal(0, NOISE_LSB, k.size)).astype(np.uint16)
    return vc, ic


def level(amp_v: float, seed: int, chain: str, windows: int | None = None) -> dict:
    """Per window of one level: the real error of its own position (m), and whether the gate passed it."""
    kw = {} if windows is None else {"noise_smoothing_windows": windows}
    p = BoardPipeline(INFO, CAL, fs_hz=FS, f_carrier_hz=FC, chain=chain, **kw)
    assert p.chain == chain
    clock = ClockMapper(fs_hz=FS)
    clock.observe(N - 1, 10**18)
    vc, ic = codes(amp_v, seed)
    recs = []
    for k in range(0, vc.size, 10 * N):  # ten frames per call, as the service feeds a backlog
        recs += p.feed(k, vc[k : k + 10 * N], ic[k : k + 10 * N], after_gap=False, status=None, clock=clock)
    lh = np.array([s.inductance_h for s in recs])
    x = np.asarray(CAL.position.position_m(lh), dtype=np.float64)
    flags = np.array([int(s.flags) for s in recs])
    return {
        "err_m": x - X_M,
        "passed": (flags & int(StateFlags.LOW_CARRIER)) == 0,
        "flags": flags,
    }


def figures(runs: dict) -> dict:
    out = {}
    for amp, r in runs.items():
        e, ok = r["err_m"], r["passed"]
        out[amp] = {
            "real_over_max": float(np.std(e) / SIGMA_MAX_M),
            "passed": float(ok.mean()),
            "beyond_3_max": int(np.count_nonzero(np.abs(e[ok]) > 3 * SIGMA_MAX_M)),
            "n_passed": int(ok.sum()),
        }
    return out


@pytest.fixture(scope="module")
def default_gate():
    return {c: {a: level(a, 40 + j, c) for j, a in enumerate(LEVELS_V)} for c in CHAINS}


def test_the_levels_straddle_the_bound(default_gate):
    f = figures(default_gate["python"])
    ratios = [f[a]["real_over_max"] for a in LEVELS_V]
    assert ratios == sorted(ratios)
    assert ratios[0] < 0.75 and ratios[-1] > 1.4, ratios
    assert sum(1.05 <= r <= 1.3 for r in ratios) >= 3, ratios


def test_the_averaged_gate_holds_the_bound(default_gate):
    for chain, runs in default_gate.items():
        f = figures(runs)
        for a, r in f.items():
            if r["real_over_max"] >= 1.05:
                # real noise 5 % beyond the bound or more: the average (nu ~ 240) is under the bound
                # with chi2_240/240 <= 1/1.05**2, 15 %, and the window's own residual must be too
                assert r["passed"] <= 0.005, (chain, a, r)
                assert r["beyond_3_max"] == 0, (chain, a, r)
            if r["real_over_max"] <= 0.75:
                assert r["passed"] >= 0.97, (chain, a, r)  # the operating point keeps its estimates
        # of all the windows passed, those beyond 3 sigma_max are no more than noise of sigma_max
        # itself would give (0.27 %)
        n_passed = sum(r["n_passed"] for r in f.values())
        beyond = sum(r["beyond_3_max"] for r in f.values())
        assert n_passed > 5000 and beyond <= 0.0027 * n_passed, (chain, f)


@pytest.mark.skipif(len(CHAINS) < 2, reason="compiled chain not built")
def test_both_chains_pass_the_same_windows(default_gate):
    for a in LEVELS_V:
        np.testing.assert_array_equal(default_gate["c"][a]["flags"], default_gate["python"][a]["flags"])


def test_one_window_gate_lets_the_bound_be_broken():
    """The reproduction: gated on one window's residual, windows of real noise beyond the bound pass,
    and with them errors beyond 3 sigma_max (the chains are equal: the compiled one where built)."""
    runs = {a: level(a, 40 + j, CHAINS[-1], windows=1) for j, a in enumerate(LEVELS_V)}
    f = figures(runs)
    above = [r for r in f.values() if 1.05 <= r["real_over_max"] <= 1.3]
    assert len(above) >= 3 and all(r["passed"] >= 0.01 for r in above), f
    n_passed = sum(r["n_passed"] for r in above)
    beyond = sum(r["beyond_3_max"] for r in above)
    assert beyond >= 5 and beyond >= 0.005 * n_passed, f


def test_the_setting_is_validated():
    from solenoid_service.config import parse_config
    from solenoid_service.errors import ConfigError

    base = {"can": [{"interface": "virtual", "channel": "x"}]}
    assert parse_config(base).estimation.noise_smoothing_windows == 8
    assert parse_config({**base, "estimation": {"noise_smoothing_windows": 1}}).estimation.noise_smoothing_windows == 1
    for bad in (0, -2, 2.5, "8"):
        with pytest.raises(ConfigError, match="noise_smoothing_windows"):
            parse_config({**base, "estimation": {"noise_smoothing_windows": bad}})
    with pytest.raises(ValueError, match="noise smoothing windows"):
        BoardPipeline(INFO, CAL, fs_hz=FS, f_carrier_hz=FC, noise_smoothing_windows=0)
