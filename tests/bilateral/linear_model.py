"""A linearised two-mass model of the bilateral loop, for the stability tests.

Two movers (paper Eq. 4, deviations from an operating point inside the actuator's range): the
master carries the operator's hand (mass-spring-damper, x_d = 0), the slave an environment
(free: nothing; in contact: a spring-damper K_e, D_e). The controller sees each board's position,
velocity and external force ``delay_samples`` estimate periods late, the force through a
first-order lag of ``force_lag_s`` (the service's observer), and its command acts one period after
the step that computed it (zero-order hold). The magnet realises ``force_gain`` times the commanded
force (a calibration error). The one-period map of this linear system is built by unit
perturbations of the real control law (:func:`solenoid_client.bilateral.core.modal_accelerations`
and the core's Eq. 2), so the eigenvalues say whether the law's gains give a stable loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from solenoid_client.bilateral.core import Gains, modal_accelerations


@dataclass(frozen=True)
class Loop:
    gains: Gains = Gains()
    mass_kg: float = 4.8e-3  # DS-05A mover (profile and calibration agree)
    spring_k_n_per_m: float = 50.0
    damping_n_s_per_m: float = 0.05
    hand_mass_kg: float = 5e-3  # the hand scenario's defaults
    hand_k_n_per_m: float = 100.0
    hand_d_n_s_per_m: float = 1.0
    env_k_n_per_m: float = 0.0  # 0: free air; 200 soft; 2000 the wall
    env_d_n_s_per_m: float = 0.0
    delay_samples: int = 3  # state latency, estimate periods
    force_lag_s: float = 0.002
    force_gain: float = 1.0
    dt_s: float = 1e-3
    substeps: int = 20


def _step(loop: Loop, z: np.ndarray) -> np.ndarray:
    """One estimate period of the closed loop; z = [x_m, v_m, x_s, v_s, Fh_m, Fh_s, u_m, u_s,
    then delay_samples rows of (x_m, v_m, Fh_m, x_s, v_s, Fh_s), oldest first]."""
    d = loop.delay_samples
    x_m, v_m, x_s, v_s, fh_m, fh_s, u_m, u_s = z[:8]
    hist = z[8:].reshape(d, 6) if d else np.zeros((0, 6))
    # The controller acts on the oldest sample in the pipeline (or the present one without delay).
    seen = hist[0] if d else np.array([x_m, v_m, fh_m, x_s, v_s, fh_s])
    a_m, a_s, _, _ = modal_accelerations(loop.gains, loop.mass_kg, seen[0], seen[1], seen[2], seen[3], seen[4], seen[5])
    k, m = loop.spring_k_n_per_m, loop.mass_kg
    new_u_m = -k * seen[0] - loop.gains.dob * seen[2] - m * a_m  # core Eq. 2 about the operating point
    new_u_s = -k * seen[3] - loop.gains.dob * seen[5] - m * a_s
    # Plant over one period with the previous command (the new one leaves after this step).
    h = loop.dt_s / loop.substeps
    lag = 1.0 - np.exp(-h / loop.force_lag_s) if loop.force_lag_s > 0 else 1.0
    c = loop.damping_n_s_per_m
    for _ in range(loop.substeps):
        f_hand = loop.hand_k_n_per_m * x_m + loop.hand_d_n_s_per_m * v_m
        acc_m = (-k * x_m - loop.force_gain * u_m - f_hand - c * v_m) / (m + loop.hand_mass_kg)
        f_m = f_hand + loop.hand_mass_kg * acc_m  # what the observer sees: the hand's whole force
        f_s = loop.env_k_n_per_m * x_s + loop.env_d_n_s_per_m * v_s
        acc_s = (-k * x_s - loop.force_gain * u_s - f_s - c * v_s) / m
        v_m += h * acc_m
        x_m += h * v_m
        v_s += h * acc_s
        x_s += h * v_s
        fh_m += lag * (f_m - fh_m)
        fh_s += lag * (f_s - fh_s)
    now = np.array([x_m, v_m, fh_m, x_s, v_s, fh_s])
    new_hist = np.vstack((hist[1:], now)) if d else hist
    return np.concatenate(([x_m, v_m, x_s, v_s, fh_m, fh_s, new_u_m, new_u_s], new_hist.ravel()))


def transition_matrix(loop: Loop) -> np.ndarray:
    """The one-period map (exactly linear: built column by column from unit states)."""
    n = 8 + 6 * loop.delay_samples
    return np.column_stack([_step(loop, e) for e in np.eye(n)])


def spectral_radius(loop: Loop) -> float:
    return float(np.abs(np.linalg.eigvals(transition_matrix(loop))).max())


def simulate(loop: Loop, z0: np.ndarray, n: int) -> np.ndarray:
    z = np.array(z0, dtype=float)
    out = [z]
    for _ in range(n):
        z = _step(loop, z)
        out.append(z)
    return np.array(out)
