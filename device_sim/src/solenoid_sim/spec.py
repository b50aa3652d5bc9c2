"""What a simulated board knows about itself: its constants and the calibration it stores.

:class:`BoardSpec` gathers the ADC/DAC scaling, the limits and trip levels, the thermal model of the
board's sensor and the stored calibration the board reports in INFO, read from a
:class:`~solenoid_sim.profile.Profile` (``[board]``, ``[stored_calibration]``) or from a hardware
that describes itself (test fakes). The firmware (:mod:`solenoid_sim.firmware`) acts on these
constants; the stream encoder (:mod:`solenoid_sim.stream`) reports them in INFO.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

__all__ = ["FIRMWARE_VERSION", "DEFAULT_SERIAL_BASE", "BoardSpec"]

FIRMWARE_VERSION = (1, 0, 0)

#: Firmware constants that are not the plant's business (a profile may not state them).
DEFAULT_SERIAL_BASE = 100000
CURRENT_SETPOINT_FRACTION = 0.8  # of the current ADC full scale: room for the AC ripple
OVER_CURRENT_FRACTION = 0.9  # of the current ADC full scale
OVER_TEMPERATURE_C = 70.0  # board sensor
BOARD_THERMAL_COUPLING = 0.5  # board sensor = ambient + coupling * (coil - ambient)


@dataclass(frozen=True)
class BoardSpec:
    """Board constants: ADC/DAC, limits, thermal model and the stored calibration it reports.

    Built from the profile and hardware by :meth:`from_hardware`; the field names of
    ``calibration`` are those of :class:`solenoid_protocol.codec.InfoCalibration`.
    """

    adc_rate_sps: int
    dac_oversample: int
    adc_bits: int
    voltage_scale_v_per_lsb: float
    voltage_offset_lsb: float
    current_scale_a_per_lsb: float
    current_offset_lsb: float
    supply_v: float  # amplifier rail: |v_dac| beyond it is clipped (SUPPLY_LIMIT)
    voltage_limit_v: float  # largest |DC voltage setpoint| accepted
    current_limit_a: float  # largest |DC current setpoint| accepted
    exc_amplitude_limit_v: float
    over_current_a: float  # |i| trip level (OVER_CURRENT)
    over_temperature_c: float  # board temperature trip level (OVER_TEMPERATURE)
    ambient_c: float
    board_thermal_coupling: float  # board temperature = ambient + coupling * (coil - ambient)
    r_nominal_ohm: float
    serial_base: int
    calibration: dict[str, float] = field(default_factory=dict)

    @property
    def dac_period_s(self) -> float:
        return self.dac_oversample / self.adc_rate_sps

    @classmethod
    def from_hardware(cls, hardware: Any, profile: Any = None) -> BoardSpec:
        """Read the constants from a ``Hardware`` (and its profile)."""
        spec = getattr(hardware, "board_spec", None)
        if callable(spec):  # test fakes (and any hardware) may describe themselves directly
            return spec()
        return _spec_from_profile(hardware, profile)


def _spec_from_profile(hardware: Any, profile: Any) -> BoardSpec:
    """BoardSpec from a :class:`solenoid_sim.profile.Profile` (``[board]``, ``[stored_calibration]``)."""
    if profile is None:
        raise ValueError("the board needs the hardware's profile (hardware.profile) to know its constants")
    b = profile.board
    adc_rate = round(b.adc_rate_hz)
    amp_limit = min(b.amplifier_limit_v, b.dac_full_scale_v)
    cal = profile.stored_calibration
    cal_fields = cal.as_info_fields() if hasattr(cal, "as_info_fields") else dataclasses.asdict(cal)
    return BoardSpec(
        adc_rate_sps=adc_rate,
        dac_oversample=int(b.dac_oversample),
        adc_bits=int(b.adc_bits),
        voltage_scale_v_per_lsb=float(b.voltage_lsb_v),
        voltage_offset_lsb=float(b.adc_offset_code),
        current_scale_a_per_lsb=float(b.current_lsb_a),
        current_offset_lsb=float(b.adc_offset_code),
        supply_v=float(amp_limit),
        voltage_limit_v=float(amp_limit),
        current_limit_a=round(CURRENT_SETPOINT_FRACTION * b.adc_current_full_scale_a, 6),
        exc_amplitude_limit_v=float(amp_limit),
        over_current_a=OVER_CURRENT_FRACTION * b.adc_current_full_scale_a,
        over_temperature_c=OVER_TEMPERATURE_C,
        ambient_c=float(profile.thermal.ambient_c),
        board_thermal_coupling=BOARD_THERMAL_COUPLING,
        r_nominal_ohm=float(cal.r_nominal_ohm),
        serial_base=int(getattr(b, "serial_base", DEFAULT_SERIAL_BASE)),
        calibration={k: float(v) for k, v in cal_fields.items()},
    )
