"""Small helpers shared by the plant tests: drive a Hardware through long runs in blocks."""

from __future__ import annotations

import dataclasses

import numpy as np

from solenoid_sim import ExternalInput, Hardware


def run(hw: Hardware, v_dac: np.ndarray, ext_fn=None, block_dac: int = 500) -> dict:
    """Step ``hw`` through ``v_dac`` (V per DAC period) in blocks; concatenated truth and codes.

    ``ext_fn(t_s) -> ExternalInput`` gives the external input of each block (None: nothing).
    """
    parts = []
    for a in range(0, len(v_dac), block_dac):
        v = v_dac[a : a + block_dac]
        ext = ext_fn(hw.sample_times_s(len(v) * hw.dac_oversample)) if ext_fn is not None else None
        parts.append(hw.step(v, ext))
    res = {k: np.concatenate([b.truth[k] for b in parts]) for k in parts[0].truth}
    res["t_s"] = np.concatenate([b.t_s for b in parts])
    res["v_codes"] = np.concatenate([b.v_codes for b in parts])
    res["i_codes"] = np.concatenate([b.i_codes for b in parts])
    res["v_adc_v"] = np.concatenate([b.v_adc_v for b in parts])
    res["i_adc_a"] = np.concatenate([b.i_adc_a for b in parts])
    for name in ("n_supply_limited", "n_adc_saturated_v", "n_adc_saturated_i", "n_end_stop_impacts"):
        res[name] = sum(getattr(b, name) for b in parts)
    return res


def dac_times(hw: Hardware, duration_s: float) -> np.ndarray:
    """Start times of the DAC periods covering ``duration_s`` from the hardware's present time."""
    n = int(round(duration_s / hw.dac_period_s))
    return hw.t_s + np.arange(n) * hw.dac_period_s


def constant_force(f_n: float):
    """ext_fn applying a constant external force (N, + toward x = 0)."""
    return lambda t: ExternalInput(np.full(t.shape[0], f_n))


def with_mechanics(profile, **changes):
    """A profile copy with some [mechanics] values changed."""
    return dataclasses.replace(profile, mechanics=dataclasses.replace(profile.mechanics, **changes))


def lockin(sig: np.ndarray, t_s: np.ndarray, f_hz: float) -> complex:
    """Complex amplitude of the f_hz component over whole cycles: (2/N) sum(sig * exp(-j w t))."""
    return complex(2.0 / len(sig) * np.dot(sig, np.exp(-2j * np.pi * f_hz * t_s)))


def mechanical_energy(tr: dict, profile, f_ext_n: float = 0.0) -> np.ndarray:
    """1/2 m v^2 + 1/2 k (x - x0)^2 + F_ext*x (a constant F_ext toward x = 0 has potential F*x)."""
    me = profile.mechanics
    x, v = tr["position_m"], tr["velocity_m_s"]
    return 0.5 * me.mass_kg * v**2 + 0.5 * me.spring_k_n_per_m * (x - me.x0_m) ** 2 + f_ext_n * x
