"""A linearised two-mass model of the bilateral loop, for the stability tests.

Two movers (paper Eq. 4, deviations from an operating point inside the actuator's range): the
master carries the operator's hand (mass-spring-damper, x_d = 0), the slave an environment
(free: nothing; in contact: a spring-damper K_e, D_e). The controller sees each board's position,
velocity and external force ``delay_samples`` estimate periods late, the force through a
first-order lag of ``force_lag_s`` (the service's observer), and its command acts one period after
the step that computed it (zero-order hold). The magnet realises ``force_gain`` times the commanded
force (a calibration error), and the observer sees that error as part of the external force, as
the service's does (it explains the motion by the *modelled* magnet). The one-period map of this
linear system is built by unit perturbations of the real control law
(:func:`solenoid_client.bilateral.core.modal_accelerations`, :func:`~solenoid_client.bilateral.core.modal_compensation`
and the core's Eq. 6 low-pass, whose two stages are states here), so the eigenvalues say whether
the law's gains give a stable loop. ``x_d``/``v_d`` of :func:`simulate` are the hand's intent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from solenoid_client.bilateral.core import Gains, modal_accelerations, modal_compensation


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


N_FIXED = 12  # x_m, v_m, x_s, v_s, Fh_m, Fh_s, u_m, u_s, and the two low-pass stages per board


def _step(loop: Loop, z: np.ndarray, x_d: float = 0.0, v_d: float = 0.0) -> np.ndarray:
    """One estimate period of the closed loop; z = [x_m, v_m, x_s, v_s, Fh_m, Fh_s, u_m, u_s,
    p1_m, p2_m, p1_s, p2_s, then delay_samples rows of (x_m, v_m, Fh_m, x_s, v_s, Fh_s), oldest first]."""
    d = loop.delay_samples
    x_m, v_m, x_s, v_s, fh_m, fh_s, u_m, u_s, p1_m, p2_m, p1_s, p2_s = z[:N_FIXED]
    hist = z[N_FIXED:].reshape(d, 6) if d else np.zeros((0, 6))
    # The controller acts on the oldest sample in the pipeline (or the present one without delay).
    seen = hist[0] if d else np.array([x_m, v_m, fh_m, x_s, v_s, fh_s])
    a_m, a_s, _, _ = modal_accelerations(loop.gains, loop.mass_kg, seen[0], seen[1], seen[2], seen[3], seen[4], seen[5])
    c_m, c_s = modal_compensation(loop.gains, seen[2], seen[5])
    k, m = loop.spring_k_n_per_m, loop.mass_kg
    # core Eq. 2' about the operating point, the part beyond the spring through Eq. 6's two stages
    f_lp = loop.gains.command_lp_hz
    g = 1.0 - np.exp(-2 * np.pi * f_lp * loop.dt_s) if f_lp > 0 else 1.0
    p1_m += g * (-c_m - m * a_m - p1_m)
    p2_m += g * (p1_m - p2_m)
    p1_s += g * (-c_s - m * a_s - p1_s)
    p2_s += g * (p1_s - p2_s)
    new_u_m = -k * seen[0] + p2_m
    new_u_s = -k * seen[3] + p2_s
    # Plant over one period with the previous command (the new one leaves after this step).
    h = loop.dt_s / loop.substeps
    lag = 1.0 - np.exp(-h / loop.force_lag_s) if loop.force_lag_s > 0 else 1.0
    c = loop.damping_n_s_per_m
    for _ in range(loop.substeps):
        f_hand = loop.hand_k_n_per_m * (x_m - x_d) + loop.hand_d_n_s_per_m * (v_m - v_d)
        acc_m = (-k * x_m - loop.force_gain * u_m - f_hand - c * v_m) / (m + loop.hand_mass_kg)
        f_m = f_hand + loop.hand_mass_kg * acc_m  # what the observer sees: the hand's whole force
        f_s = loop.env_k_n_per_m * x_s + loop.env_d_n_s_per_m * v_s
        acc_s = (-k * x_s - loop.force_gain * u_s - f_s - c * v_s) / m
        v_m += h * acc_m
        x_m += h * v_m
        v_s += h * acc_s
        x_s += h * v_s
        # the observer explains the motion by the modelled magnet: its error shows up as force
        fh_m += lag * (f_m + (loop.force_gain - 1.0) * u_m - fh_m)
        fh_s += lag * (f_s + (loop.force_gain - 1.0) * u_s - fh_s)
    now = np.array([x_m, v_m, fh_m, x_s, v_s, fh_s])
    new_hist = np.vstack((hist[1:], now)) if d else hist
    head = [x_m, v_m, x_s, v_s, fh_m, fh_s, new_u_m, new_u_s, p1_m, p2_m, p1_s, p2_s]
    return np.concatenate((head, new_hist.ravel()))


def transition_matrix(loop: Loop) -> np.ndarray:
    """The one-period map (exactly linear: built column by column from unit states)."""
    n = N_FIXED + 6 * loop.delay_samples
    return np.column_stack([_step(loop, e) for e in np.eye(n)])


def spectral_radius(loop: Loop) -> float:
    return float(np.abs(np.linalg.eigvals(transition_matrix(loop))).max())


def simulate(loop: Loop, z0: np.ndarray, n: int, x_d=None, v_d=None) -> np.ndarray:
    """``n`` periods from ``z0``; ``x_d(t_s)``, ``v_d(t_s)``: the hand's intent (default 0)."""
    z = np.array(z0, dtype=float)
    out = [z]
    for k in range(n):
        t = k * loop.dt_s
        z = _step(loop, z, x_d(t) if x_d else 0.0, v_d(t) if v_d else 0.0)
        out.append(z)
    return np.array(out)


def state_size(loop: Loop) -> int:
    return N_FIXED + 6 * loop.delay_samples
