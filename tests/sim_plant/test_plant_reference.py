"""The block integrator against a high-accuracy reference integration of the same equations.

Reference: ``scipy.integrate.solve_ivp`` (DOP853, rtol 1e-10) on :func:`_kernel.plant_rhs`, the
right-hand side the kernel itself uses, over each 20 µs DAC period separately (the input is linear
within a period and kinked at its ends). Scenario: a 1.6 V DC step plus a 3 V, 1 kHz carrier for
40 ms: the mover moves ~1 mm, the current has DC, carrier and motional parts. Converter
non-idealities off (so the coil sees the DAC samples joined linearly), physics on (saturation, eddy
branch, heating, viscous damping); Coulomb friction off (its stick/slip switching is not an ODE).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from solenoid_sim import Hardware
from solenoid_sim import _kernel as K

pytestmark = pytest.mark.slow  # slow throughout (a ~3 s+ module fixture or every test): not in test-fast

DURATION_S = 0.04
ATOL = [1e-13, 1e-13, 1e-13, 1e-11, 1e-9]  # Psi_a, Psi_b (Wb), x (m), v (m/s), T (degC)


def _reference(hw: Hardware, v_dac: np.ndarray) -> np.ndarray:
    """States at every ADC tick from solve_ivp, the input ``v_dac`` joined linearly one period late."""
    p, td, ovs = hw._p, hw.dac_period_s, hw.dac_oversample
    knots = np.concatenate(([0.0], v_dac))  # the first-order hold starts from the previous value (0 V)
    u = np.zeros(K.N_INPUTS)
    st = hw.state
    y = np.array([0.0, 0.0, st.position_m, 0.0, st.temperature_c])
    ys = np.empty((5, len(v_dac) * ovs))
    for m in range(len(v_dac)):
        ta, va, vb = m * td, knots[m], knots[m + 1]

        def rhs(t, yy, ta=ta, va=va, vb=vb):
            u[K.U_VCOIL] = va + (vb - va) * (t - ta) / td
            return K.plant_rhs(yy, u, p)

        sol = solve_ivp(
            rhs, (ta, ta + td), y, method="DOP853", t_eval=np.linspace(ta, ta + td, ovs + 1), rtol=1e-10, atol=ATOL
        )
        assert sol.status == 0
        ys[:, m * ovs : (m + 1) * ovs] = sol.y[:, :ovs]
        y = sol.y[:, ovs]
    return ys


@pytest.fixture(scope="module")
def reference_run(profile, physics_only):
    ni = physics_only.replace(coulomb_friction=False)
    hw0 = Hardware(profile, ni)
    n_dac = int(round(DURATION_S / hw0.dac_period_s))
    t_dac = np.arange(n_dac) * hw0.dac_period_s
    v_dac = 1.6 + 3.0 * np.sin(2 * np.pi * 1000.0 * t_dac)
    ys = _reference(hw0, v_dac)
    p = hw0._p
    i_ref = np.array([K._em(ys[0, k], ys[1, k], ys[2, k], ys[4, k], p)[2] for k in range(ys.shape[1])])
    return ni, v_dac, ys, i_ref


def _rel_rms(a, b):
    return float(np.sqrt(np.mean((a - b) ** 2)) / np.ptp(b))


@pytest.mark.parametrize("substeps, tol", [(1, 1e-6), (4, 1e-8)])
def test_current_and_position_match_the_reference(profile, reference_run, substeps, tol):
    ni, v_dac, ys, i_ref = reference_run
    hw = Hardware(profile, ni, substeps=substeps)
    blocks = [hw.step(v_dac[a : a + 250]) for a in range(0, len(v_dac), 250)]
    i_sim = np.concatenate([b.truth["current_a"] for b in blocks])
    x_sim = np.concatenate([b.truth["position_m"] for b in blocks])
    assert np.ptp(ys[2]) > 0.5e-3  # the mover really moves (about 1 mm)
    # the criterion: within 0.5 % RMS of the range ...
    assert _rel_rms(i_sim, i_ref) < 5e-3 and _rel_rms(x_sim, ys[2]) < 5e-3
    # ... and what RK4 at this step actually achieves (20 us steps: ~6e-8; 5 us steps: ~2e-10)
    assert _rel_rms(i_sim, i_ref) < tol
    assert _rel_rms(x_sim, ys[2]) < tol
    np.testing.assert_allclose(np.concatenate([b.truth["temperature_c"] for b in blocks]), ys[4], atol=1e-9)


def test_voltage_is_the_dac_input_joined_linearly(profile, reference_run):
    ni, v_dac, _, _ = reference_run
    hw = Hardware(profile, ni)
    blk = hw.step(v_dac[:100])
    knots = np.concatenate(([0.0], v_dac[:100]))
    t = blk.t_s
    expect = np.interp(t, np.arange(101) * hw.dac_period_s, knots)
    np.testing.assert_allclose(blk.truth["voltage_v"], expect, atol=1e-12)
