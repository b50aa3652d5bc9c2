"""A small stand-in for ``solenoid_sim.plant.Hardware``: a linear R-L coil with fixed L.

It follows the DESIGN.md hardware API (``step(v_dac_v, ext) -> block`` with 12-bit ``v_codes`` and
``i_codes`` at 200 kS/s and ``truth`` arrays at the same rate) so the firmware's command, watchdog,
fault and INFO paths can be tested without the physics. ADC sample ``j`` of a block and
``truth[j]`` describe the same instant, tick ``t0 + j``; the DAC value ``v_dac[n]`` is held over
ticks ``4n .. 4n + 3`` and the coil current is integrated exactly over each tick.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.signal

from solenoid_sim.spec import BoardSpec

ADC_RATE = 200_000
OVS = 4
CAL = dict(
    cal_a_m_per_h2=0.0335e3,
    cal_b_m_per_h=-1.56,
    cal_c_m=17.8e-3,
    alpha=4.55,
    spring_k_n_per_m=50.0,
    mass_kg=4.8e-3,
    x0_m=3.0e-3,
    r_nominal_ohm=20.0,
    r_reference_c=25.0,
    stroke_min_m=0.0,
    stroke_max_m=5.0e-3,
    l_min_h=10.6e-3,
    l_max_h=20.0e-3,
    cal_frequency_hz=1000.0,
)


@dataclass
class FakeBlock:
    v_codes: np.ndarray
    i_codes: np.ndarray
    truth: dict


class FakeHardware:
    """R-L coil, ideal amplifier (clips at the rail), 12-bit ADCs with optional white noise.

    ``v_signal``: if given, a function of time (s) that replaces the measured voltage, so that the
    decimation chain can be fed an analytic signal sampled at exactly the ADC instants.
    """

    def __init__(
        self,
        r_ohm: float = 20.0,
        l_h: float = 15e-3,
        *,
        supply_v: float = 11.7,
        v_full_scale: float = 12.0,
        i_full_scale: float = 0.5,
        noise_lsb: float = 0.0,
        seed: int = 0,
        temperature_c: float = 25.0,
        x_m: float = 3.0e-3,
        v_signal: Callable[[np.ndarray], np.ndarray] | None = None,
        over_temperature_c: float = 70.0,
        over_current_a: float = 0.45,
    ):
        self.r, self.l = r_ohm, l_h
        self.supply_v = supply_v
        self.v_lsb = 2 * v_full_scale / 4096
        self.i_lsb = 2 * i_full_scale / 4096
        self.noise_lsb = noise_lsb
        self.rng = np.random.default_rng(seed)
        self.temperature_c = temperature_c
        self.x_m = x_m
        self.v_signal = v_signal
        self.over_temperature_c = over_temperature_c
        self.over_current_a = over_current_a
        self.current_a = 0.0
        self.tick = 0
        self.steps = 0

    def board_spec(self) -> BoardSpec:
        return BoardSpec(
            adc_rate_sps=ADC_RATE,
            dac_oversample=OVS,
            adc_bits=12,
            voltage_scale_v_per_lsb=self.v_lsb,
            voltage_offset_lsb=2048.0,
            current_scale_a_per_lsb=self.i_lsb,
            current_offset_lsb=2048.0,
            supply_v=self.supply_v,
            voltage_limit_v=self.supply_v,
            current_limit_a=0.4,
            exc_amplitude_limit_v=self.supply_v,
            over_current_a=self.over_current_a,
            over_temperature_c=self.over_temperature_c,
            ambient_c=25.0,
            board_thermal_coupling=0.5,
            r_nominal_ohm=20.0,
            serial_base=1000,
            calibration=dict(CAL),
        )

    def _codes(self, x: np.ndarray, lsb: float) -> np.ndarray:
        c = 2048.0 + x / lsb
        if self.noise_lsb:
            c = c + self.rng.normal(0.0, self.noise_lsb, c.shape)
        return np.clip(np.rint(c), 0, 4095).astype(np.uint16)

    def step(self, v_dac_v: np.ndarray, ext=None) -> FakeBlock:
        v_dac = np.clip(np.asarray(v_dac_v, dtype=float), -self.supply_v, self.supply_v)
        v = np.repeat(v_dac, OVS)
        n = v.size
        a = np.exp(-self.r / self.l / ADC_RATE)
        # i[j] is the current at tick j (start of the tick); i[j+1] = a i[j] + (1 - a) v[j] / R.
        drive = np.concatenate(([0.0], (1 - a) * v[:-1] / self.r))
        i, _ = scipy.signal.lfilter([1.0], [1.0, -a], drive, zi=[self.current_a])
        self.current_a = a * i[-1] + (1 - a) * v[-1] / self.r
        t = (self.tick + np.arange(n)) / ADC_RATE
        v_meas = self.v_signal(t) if self.v_signal is not None else v
        truth = dict(
            position_m=np.full(n, self.x_m),
            velocity_m_s=np.zeros(n),
            force_ext_n=np.zeros(n),
            force_mag_n=np.zeros(n),
            current_a=i,
            voltage_v=v,
            inductance_h=np.full(n, self.l),
            temperature_c=np.full(n, self.temperature_c),
            t_s=t,
        )
        self.tick += n
        self.steps += 1
        return FakeBlock(self._codes(v_meas, self.v_lsb), self._codes(i, self.i_lsb), truth)
