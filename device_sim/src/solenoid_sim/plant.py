"""The physical plant and the board's converters: what a board's firmware drives and samples.

:class:`Hardware` is the coil, mover and spring of one solenoid plus the board electronics around
it: a 12-bit DAC updated every 20 µs (zero-order hold), a 2nd-order output low-pass filter, an
amplifier clipped by the ±12 V supply, and two 12-bit ADCs at 200 kS/s sampling the coil voltage and
current with white noise. :meth:`Hardware.step` takes one block of DAC values in volts and an
:class:`ExternalInput` (external force, contact object, or prescribed motion from
:mod:`solenoid_sim.scenarios`) and returns a :class:`HardwareBlock`: raw ADC codes for the
firmware (:mod:`solenoid_sim.firmware`) and ground truth at the ADC rate. The integration itself is
the numba kernel in :mod:`solenoid_sim._kernel`; its equations are listed there and in
:class:`~solenoid_sim.profile.Magnetics`. Every non-ideality can be switched off through
:class:`Nonidealities`.

Time: sample ``k`` of a hardware (its ``sample_index``) is the instant ``k / adc_rate_hz`` after
construction or :meth:`Hardware.reset`; a block's sample ``j`` is the state at
``(block.sample_index + j) / fs``, and the DAC value ``m`` of the block is output from tick
``4*m`` of the block on.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from . import _kernel as K
from .profile import Profile, load_profile

__all__ = [
    "Nonidealities",
    "Contact",
    "CONTACT_SIDES",
    "ExternalInput",
    "HardwareBlock",
    "PlantState",
    "AdcScaling",
    "Hardware",
    "pack_params",
    "TRUTH_NAMES",
    "measure_impedance",
    "measure_equilibrium",
]

#: Keys of :attr:`HardwareBlock.truth`.
TRUTH_NAMES = K.TRUTH_ROWS
_N_TRUTH = len(TRUTH_NAMES)
_MASK64 = (1 << 64) - 1


@dataclass(frozen=True)
class Nonidealities:
    """One switch per non-ideality; all on by default (the realistic board).

    Attributes
    ----------
    saturation : bool
        Cubic magnetisation curve ``i = lam*(1 + (lam/I_s)^2)``; off: ``Psi = L(x)*i``.
    eddy_currents : bool
        Eddy branch ``R_e`` across ``beta*L``; off: ``beta = 0`` (L_eff(f) = L at every f).
    self_heating : bool
        Coil temperature from ``C_th dT/dt = R(T) i^2 - (T - T_amb)/R_th``; off: T stays at its
        initial value (R constant).
    adc_quantisation : bool
        The reported ADC reading (:attr:`HardwareBlock.v_adc_v`, ``i_adc_a``) is the 12-bit code
        times the LSB; off: it is the unrounded analog value (plus noise, if on). The codes
        themselves are always integers (the protocol carries codes).
    adc_noise : bool
        White noise of ``adc_noise_lsb_rms`` on each ADC channel before rounding.
    dac_staircase : bool
        DAC rounds to 12 bits and holds each value for 20 µs (ZOH); off: unquantised values joined
        linearly (first-order hold, one DAC period late).
    output_filter : bool
        2nd-order low-pass between DAC and amplifier; off: the amplifier follows the DAC.
    supply_limit : bool
        Amplifier output clipped at ``±(supply_v - amplifier_headroom_v)``.
    viscous_damping : bool
        ``c*v`` damping of the mover.
    coulomb_friction : bool
        Coulomb friction while sliding, static friction (stick) at rest.
    """

    saturation: bool = True
    eddy_currents: bool = True
    self_heating: bool = True
    adc_quantisation: bool = True
    adc_noise: bool = True
    dac_staircase: bool = True
    output_filter: bool = True
    supply_limit: bool = True
    viscous_damping: bool = True
    coulomb_friction: bool = True

    @classmethod
    def all_off(cls) -> Nonidealities:
        """Every switch off: ideal converters and the bare Eq. 4-7 physics with L(x) only."""
        return cls(**{f.name: False for f in dataclasses.fields(cls)})

    def without_converters(self) -> Nonidealities:
        """A copy with the converter non-idealities (ADC, DAC, filter, supply) off, physics kept."""
        return dataclasses.replace(
            self, adc_quantisation=False, adc_noise=False, dac_staircase=False, output_filter=False, supply_limit=False
        )

    def replace(self, **changes: bool) -> Nonidealities:
        """A copy with some switches changed."""
        return dataclasses.replace(self, **changes)


#: Sides a :class:`Contact` object can be on.
CONTACT_SIDES = ("below", "above")


@dataclass(frozen=True)
class Contact:
    """A spring-damper object touching the mover (paper Eq. 24), unilateral.

    ``side="below"`` (default): an object under the mover; for ``x < x_e_m`` it pushes the mover up
    with ``K_e*(x_e - x) - D_e*v`` (never pulling: clamped at 0); its contribution to F_ext
    (positive toward x = 0) is minus that. ``side="above"``: a stop over the mover; for
    ``x > x_e_m`` it pushes the mover down with ``K_e*(x - x_e) + D_e*v`` (clamped at 0), which
    adds to F_ext. The paper's hard object is ``K_e = 1000 N/m``, ``D_e = 0.1 N s/m``; it does not
    give x_e.
    """

    k_n_per_m: float = 1000.0
    d_n_s_per_m: float = 0.1
    x_e_m: float = 2.0e-3
    side: str = "below"

    def __post_init__(self) -> None:
        if self.side not in CONTACT_SIDES:
            raise ValueError(f"Contact.side must be one of {CONTACT_SIDES}, got {self.side!r}")
        if not (math.isfinite(self.k_n_per_m) and self.k_n_per_m >= 0):
            raise ValueError(f"Contact.k_n_per_m must be finite and >= 0, got {self.k_n_per_m!r}")
        if not (math.isfinite(self.d_n_s_per_m) and self.d_n_s_per_m >= 0):
            raise ValueError(f"Contact.d_n_s_per_m must be finite and >= 0, got {self.d_n_s_per_m!r}")
        if not math.isfinite(self.x_e_m):
            raise ValueError(f"Contact.x_e_m must be finite, got {self.x_e_m!r}")

    def force_ext_n(self, x_m, v_m_s):
        """The contact's contribution to F_ext: ``-max(0, K_e*(x_e - x) - D_e*v)`` where x < x_e
        (below), ``+max(0, K_e*(x - x_e) + D_e*v)`` where x > x_e (above)."""
        x = np.asarray(x_m, dtype=float)
        v = np.asarray(v_m_s, dtype=float)
        if self.side == "above":
            f = self.k_n_per_m * (x - self.x_e_m) + self.d_n_s_per_m * v
            return np.where(x > self.x_e_m, np.maximum(f, 0.0), 0.0)
        f = self.k_n_per_m * (self.x_e_m - x) - self.d_n_s_per_m * v
        return -np.where(x < self.x_e_m, np.maximum(f, 0.0), 0.0)

    @property
    def kernel_flag(self) -> float:
        """The kernel's contact flag: 1 below the mover, -1 above it."""
        return -1.0 if self.side == "above" else 1.0


@dataclass(frozen=True)
class ExternalInput:
    """What the world does to the mover during one block (arrays at the ADC rate, length n_adc).

    Attributes
    ----------
    f_ext_n : ndarray
        Applied external force (N), positive toward x = 0 (a weight is +m*g); held over each tick.
    contact : Contact or None
        Spring-damper object below (or a stop above) the mover; its force adds to F_ext.
    x_prescribed_m : ndarray or None
        If given, the gap is imposed (a shaker): x(t) linear between samples, velocity and
        acceleration from finite differences; the truth ``force_ext_n`` then reports the total
        external force the motion requires, ``k(x0 - x) - F_mag - F_friction - m*a``.
    added_mass_kg : ndarray or None
        Mass riding on the mover (a placed weight): it adds to the inertia, and its reaction
        ``m_add*a`` adds to the truth ``force_ext_n``.
    """

    f_ext_n: np.ndarray
    contact: Contact | None = None
    x_prescribed_m: np.ndarray | None = None
    added_mass_kg: np.ndarray | None = None

    @classmethod
    def none(cls, n_adc: int) -> ExternalInput:
        """No external action for ``n_adc`` ticks."""
        return cls(np.zeros(n_adc))


@dataclass(slots=True, eq=False)
class HardwareBlock:
    """One block of ADC samples and the ground truth at the same instants (treat as read-only).

    Attributes
    ----------
    sample_index : int
        Hardware sample index of the first sample (time ``sample_index / fs_hz``).
    fs_hz : float
        ADC rate.
    v_codes, i_codes : ndarray of uint16
        Coil voltage and current ADC codes, 0..4095 offset binary (2048 = 0).
    v_adc_v, i_adc_a : ndarray of float64
        The ADC reading in SI: code times LSB with quantisation on, else the unrounded (but noisy and
        range-clipped) analog value.
    truth : dict of str to ndarray
        Float64 arrays at the ADC rate (keys :data:`TRUTH_NAMES`): ``position_m`` (gap),
        ``velocity_m_s``, ``acceleration_m_s2``, ``force_ext_n`` (total external force on the mover,
        + toward x = 0: applied force, contact, rider-mass reaction, shaker), ``force_mag_n``
        (+ toward x = 0), ``force_friction_n`` (viscous + Coulomb/static friction, + toward x = 0),
        ``current_a`` (terminal current), ``voltage_v`` (coil terminal voltage, after the amplifier),
        ``inductance_h`` (true incremental DC inductance dPsi/di at the present gap and current,
        ``L(x)/(1 + 3*(lam/I_s)^2)``), ``temperature_c`` (coil), ``resistance_ohm`` (R(T)),
        ``flux_linkage_wb`` (total Psi).
    n_supply_limited : int
        Samples at which the amplifier output was clipped.
    n_adc_saturated_v, n_adc_saturated_i : int
        Samples clipped to code 0 or 4095 on each channel.
    n_end_stop_impacts : int
        Impacts on an end stop during the block.
    code_max, code_min : (int, int) or None
        Largest and smallest (voltage, current) code of the block.
    i_code_sum : int or None
        Sum of the current codes (the current loop's measurement).
    rows : ndarray or None
        The kernel's whole ``(N_ROWS, n)`` output that ``truth`` and the ADC readings are views
        of (``_kernel.R_*`` rows): the firmware picks the stream-rate truth from it in one
        indexing operation instead of one per field.
    """

    sample_index: int
    fs_hz: float
    v_codes: np.ndarray
    i_codes: np.ndarray
    v_adc_v: np.ndarray
    i_adc_a: np.ndarray
    truth: dict
    n_supply_limited: int
    n_adc_saturated_v: int
    n_adc_saturated_i: int
    n_end_stop_impacts: int
    code_max: tuple[int, int] | None = None
    code_min: tuple[int, int] | None = None
    i_code_sum: int | None = None
    rows: np.ndarray | None = None
    #: Names of the first rows of ``rows`` (the ground truth), in order.
    ROW_NAMES: ClassVar[tuple[str, ...]] = K.TRUTH_ROWS

    @property
    def n(self) -> int:
        """Number of ADC samples."""
        return int(self.v_codes.shape[0])

    @property
    def t0_s(self) -> float:
        """Time of the first sample (s)."""
        return self.sample_index / self.fs_hz

    @property
    def t_s(self) -> np.ndarray:
        """Sample times (s)."""
        return (self.sample_index + np.arange(self.n)) / self.fs_hz

    @property
    def supply_limited(self) -> bool:
        """True if the amplifier clipped at any sample of the block."""
        return self.n_supply_limited > 0

    @property
    def adc_saturated(self) -> bool:
        """True if either ADC channel was clipped at any sample of the block."""
        return (self.n_adc_saturated_v + self.n_adc_saturated_i) > 0


@dataclass(frozen=True)
class PlantState:
    """A snapshot of everything a :class:`Hardware` integrates (for :meth:`Hardware.restore`)."""

    sample_index: int
    fs_hz: float
    position_m: float
    velocity_m_s: float
    flux_linkage_main_wb: float
    flux_linkage_eddy_wb: float
    temperature_c: float
    current_a: float
    filter_output_v: float
    filter_slope_v_per_s: float
    dac_previous_v: float
    dac_current_v: float
    rng_state: tuple
    prescribed_last_m: float | None

    @property
    def t_s(self) -> float:
        """Time of the next sample (s)."""
        return self.sample_index / self.fs_hz


@dataclass(frozen=True)
class AdcScaling:
    """ADC scaling a board reports in INFO (the field names of ``InfoScaling``).

    ``voltage = (code - voltage_offset_lsb) * voltage_scale_v_per_lsb``, likewise current.
    ``voltage_limit_v`` is the amplifier's output limit (supply less headroom);
    ``current_limit_a`` is the current ADC's full scale.
    """

    voltage_scale_v_per_lsb: float
    voltage_offset_lsb: float
    current_scale_a_per_lsb: float
    current_offset_lsb: float
    voltage_limit_v: float
    current_limit_a: float
    dac_period_s: float

    def as_info_fields(self) -> dict[str, float]:
        """Keyword arguments for ``solenoid_protocol.codec.InfoScaling``."""
        return dataclasses.asdict(self)


def _expm_small(m: list[list[float]]) -> list[list[float]]:
    """exp(M) of a small matrix by scaling and squaring with a Taylor series, in plain Python.

    Deliberately not ``scipy.linalg.expm``: any BLAS call wakes OpenBLAS worker threads that then
    spin on another core for a while, which costs a multi-board simulator a CPU. The norm is scaled
    to <= 1/2 and 20 terms are summed (truncation < 0.5^21/21! ~ 1e-26), then squared back.
    """
    n = len(m)
    norm = max(sum(abs(v) for v in row) for row in m)
    s = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0.5 else 0
    a = [[v / 2.0**s for v in row] for row in m]

    def mul(x, y):
        """Matrix product of two n x n lists."""
        return [[sum(x[i][k] * y[k][j] for k in range(n)) for j in range(n)] for i in range(n)]

    result = [[float(i == j) for j in range(n)] for i in range(n)]
    term = [row[:] for row in result]
    for k in range(1, 21):
        term = [[v / k for v in row] for row in mul(term, a)]
        result = [[result[i][j] + term[i][j] for j in range(n)] for i in range(n)]
    for _ in range(s):
        result = mul(result, result)
    return result


def _lpf_matrices(cutoff_hz: float, q: float, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact discretisation over ``dt_s`` of the output filter augmented with its integral.

    ``y'' + (w/Q)*y' + w^2*y = w^2*u`` and ``W' = y``; with state ``z = (y, y', W)`` and
    ``u(t) = u0 + r*t`` the solution is ``z(dt) = Phi z(0) + G0*u0 + G1*r``, read off
    ``expm(M*dt)`` of the system augmented with ``u' = r``, ``r' = 0``.
    """
    w = 2.0 * math.pi * cutoff_hz
    m = np.zeros((5, 5))
    m[0, 1] = 1.0
    m[1, 0] = -w * w
    m[1, 1] = -w / q
    m[1, 3] = w * w
    m[2, 0] = 1.0
    m[3, 4] = 1.0
    # Balance first (state y, y'/w, w*W, u, r/w): every entry becomes O(w), so few squarings and
    # no loss to the 1 .. w^2 spread of the raw matrix. exp(M dt) = D^-1 exp(D M D^-1 dt) D.
    d = np.array([1.0, 1.0 / w, w, 1.0, 1.0 / w])
    mb = d[:, None] * m / d[None, :]
    e = np.array(_expm_small((mb * dt_s).tolist())) * d[None, :] / d[:, None]
    return e[:3, :3].copy(), e[:3, 3].copy(), e[:3, 4].copy()


def pack_params(profile: Profile, nonideal: Nonidealities = Nonidealities(), substeps: int = 1) -> np.ndarray:
    """The kernel's float64 parameter vector (layout ``_kernel.P_*``) for a profile and switches."""
    bd = profile.board
    if substeps < 1 or bd.dac_oversample % substeps:
        raise ValueError(f"substeps must divide dac_oversample ({bd.dac_oversample}), got {substeps}")
    me, mg, el, th, bd = profile.mechanics, profile.magnetics, profile.electrical, profile.thermal, profile.board
    p = np.zeros(K.N_PARAMS)
    p[K.P_M] = me.mass_kg
    p[K.P_K] = me.spring_k_n_per_m
    p[K.P_X0] = me.x0_m
    p[K.P_C] = me.viscous_damping_n_s_per_m if nonideal.viscous_damping else 0.0
    p[K.P_FC] = me.coulomb_friction_n if nonideal.coulomb_friction else 0.0
    p[K.P_FS] = max(me.static_friction_n, me.coulomb_friction_n) if nonideal.coulomb_friction else 0.0
    p[K.P_COULOMB] = 1.0 if nonideal.coulomb_friction else 0.0
    p[K.P_REST] = me.restitution
    p[K.P_XMIN] = me.stroke_min_m
    p[K.P_XMAX] = me.stroke_max_m
    p[K.P_VREST] = me.stop_rest_speed_m_s
    p[K.P_ALPHA] = me.alpha
    p[K.P_LLEAK] = mg.leakage_inductance_h
    p[K.P_LM] = mg.gap_inductance_h
    p[K.P_GC] = mg.core_equivalent_gap_m
    p[K.P_W] = mg.fringing_length_m
    p[K.P_S] = mg.plunger_slope_h_per_m
    p[K.P_ISINV2] = 1.0 / mg.saturation_current_a**2 if nonideal.saturation else 0.0
    beta = mg.eddy_fraction if nonideal.eddy_currents else 0.0
    p[K.P_BETA] = beta
    p[K.P_RE] = mg.eddy_resistance_ohm
    p[K.P_INV_1MB] = 1.0 / (1.0 - beta)
    p[K.P_INV_B] = 1.0 / beta if beta > 0 else 0.0
    p[K.P_RREF] = el.resistance_ohm
    p[K.P_TREF] = el.resistance_reference_c
    p[K.P_TC] = el.resistance_tempco_per_k
    p[K.P_TAMB] = th.ambient_c
    p[K.P_INV_CTH] = 1.0 / th.thermal_capacitance_j_per_k
    p[K.P_INV_RTH] = 1.0 / th.thermal_resistance_k_per_w
    p[K.P_HEAT] = 1.0 if nonideal.self_heating else 0.0
    h = 1.0 / bd.adc_rate_hz
    p[K.P_H] = h
    p[K.P_NSUB] = substeps
    p[K.P_OVS] = bd.dac_oversample
    p[K.P_VLSB] = bd.voltage_lsb_v
    p[K.P_ILSB] = bd.current_lsb_a
    p[K.P_ADC_OFF] = bd.adc_offset_code
    p[K.P_ADC_MAX] = bd.adc_code_max
    p[K.P_QUANT] = 1.0 if nonideal.adc_quantisation else 0.0
    p[K.P_NOISE] = bd.adc_noise_lsb_rms if nonideal.adc_noise else 0.0
    p[K.P_DAC_LSB] = bd.dac_lsb_v
    p[K.P_DAC_CMIN] = -(1 << (bd.dac_bits - 1))
    p[K.P_DAC_CMAX] = (1 << (bd.dac_bits - 1)) - 1
    p[K.P_STAIR] = 1.0 if nonideal.dac_staircase else 0.0
    p[K.P_LPF] = 1.0 if nonideal.output_filter else 0.0
    p[K.P_SUPPLY] = 1.0 if nonideal.supply_limit else 0.0
    p[K.P_VLIM] = bd.amplifier_limit_v
    p[K.P_DAC_T] = bd.dac_period_s
    for base, dt in ((K.P_LPF_HALF, 0.5 * h), (K.P_LPF_TICK, h)):
        phi, g0, g1 = _lpf_matrices(bd.output_filter_cutoff_hz, bd.output_filter_q, dt)
        p[base : base + K.N_LPF] = np.concatenate((phi.ravel(), g0, g1))
    return p


def _seed_words(seed: int) -> np.ndarray:
    """xoshiro256+ state from a seed by SplitMix64 (never all zero)."""
    z = int(seed) & _MASK64
    words = []
    for _ in range(4):
        z = (z + 0x9E3779B97F4A7C15) & _MASK64
        r = z
        r = ((r ^ (r >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
        r = ((r ^ (r >> 27)) * 0x94D049BB133111EB) & _MASK64
        words.append(r ^ (r >> 31))
    return np.array(words, dtype=np.uint64)


class Hardware:
    """One solenoid and its board electronics, advanced block by block.

    Parameters
    ----------
    profile : Profile or str
        The plant (``load_profile`` result, or a profile name/path).
    nonideal : Nonidealities
        Which non-idealities are simulated (all by default).
    seed : int
        Seed of the ADC noise (same seed, same inputs: same codes).
    x_init_m : float, optional
        Initial gap; default the rest gap ``x0`` of the profile. The mover starts at rest, the coil
        without current, the output filter at 0 V.
    temperature_c : float, optional
        Initial coil temperature (a hot start); default the ambient temperature.
    substeps : int
        Integration steps per 20 µs DAC period: 1 (default), 2 or 4 (one step per ADC tick); see
        :mod:`solenoid_sim._kernel` for the scheme and the tests for its accuracy.
    """

    def __init__(
        self,
        profile: Profile | str = "ds05a",
        nonideal: Nonidealities = Nonidealities(),
        seed: int = 0,
        x_init_m: float | None = None,
        *,
        temperature_c: float | None = None,
        substeps: int = 1,
    ) -> None:
        self.profile = load_profile(profile) if not isinstance(profile, Profile) else profile
        if not isinstance(nonideal, Nonidealities):
            raise TypeError(f"nonideal must be a Nonidealities, got {type(nonideal).__name__}")
        self.nonideal = nonideal
        self.seed = int(seed)
        self.substeps = int(substeps)
        self._p = pack_params(self.profile, nonideal, self.substeps)
        bd = self.profile.board
        self.adc_rate_hz = float(bd.adc_rate_hz)
        self.dac_oversample = int(bd.dac_oversample)
        self.dac_period_s = bd.dac_period_s
        self.scaling = AdcScaling(
            voltage_scale_v_per_lsb=bd.voltage_lsb_v,
            voltage_offset_lsb=float(bd.adc_offset_code),
            current_scale_a_per_lsb=bd.current_lsb_a,
            current_offset_lsb=float(bd.adc_offset_code),
            voltage_limit_v=bd.amplifier_limit_v,
            current_limit_a=bd.adc_current_full_scale_a,
            dac_period_s=bd.dac_period_s,
        )
        self._x_init_m = x_init_m
        self._temperature_c = temperature_c
        self._zeros: dict[int, np.ndarray] = {}
        self._empty = np.zeros(0)
        self._no_contact = np.zeros(4)
        self._contact_key: Contact | None = None
        self._contact = self._no_contact
        self._madd_checked: np.ndarray | None = None
        self._scratch = np.zeros((2, 2 * self.dac_oversample // self.substeps + 1))
        self._counters = np.zeros(K.N_COUNTERS, dtype=np.int64)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self, x_init_m: float | None = None, temperature_c: float | None = None) -> None:
        """Back to sample 0: mover at rest at ``x_init_m`` (default: the constructor's, else x0),
        no current, coil at ``temperature_c`` (default: the constructor's, else ambient), noise
        generator reseeded."""
        me = self.profile.mechanics
        x = x_init_m if x_init_m is not None else (self._x_init_m if self._x_init_m is not None else me.x0_m)
        if not (me.stroke_min_m <= x <= me.stroke_max_m):
            raise ValueError(f"x_init_m must lie in the stroke [{me.stroke_min_m}, {me.stroke_max_m}] m, got {x!r}")
        t = (
            temperature_c
            if temperature_c is not None
            else (self._temperature_c if self._temperature_c is not None else self.profile.thermal.ambient_c)
        )
        if not (math.isfinite(t) and t > -273.15):
            raise ValueError(f"temperature_c must be a finite temperature above -273.15, got {t!r}")
        self._st = np.zeros(K.N_STATE)
        self._st[K.S_X] = x
        self._st[K.S_T] = t
        self._rng = _seed_words(self.seed)
        self._index = 0
        self._xp_last: float | None = None

    @property
    def sample_index(self) -> int:
        """Index of the next sample (ADC ticks since reset)."""
        return self._index

    @property
    def t_s(self) -> float:
        """Time of the next sample (s since reset)."""
        return self._index / self.adc_rate_hz

    def sample_times_s(self, n_adc: int) -> np.ndarray:
        """Times of the next ``n_adc`` samples (what :meth:`step` will describe), for scenarios."""
        return (self._index + np.arange(n_adc)) / self.adc_rate_hz

    @property
    def state(self) -> PlantState:
        """Snapshot of the integrator state (copy; see :meth:`restore`)."""
        st = self._st
        em = K._em(st[K.S_PSI_A], st[K.S_PSI_B], st[K.S_X], st[K.S_T], self._p)
        return PlantState(
            sample_index=self._index,
            fs_hz=self.adc_rate_hz,
            position_m=float(st[K.S_X]),
            velocity_m_s=float(st[K.S_V]),
            flux_linkage_main_wb=float(st[K.S_PSI_A]),
            flux_linkage_eddy_wb=float(st[K.S_PSI_B]),
            temperature_c=float(st[K.S_T]),
            current_a=float(em[2]),
            filter_output_v=float(st[K.S_LPF_Y]),
            filter_slope_v_per_s=float(st[K.S_LPF_D]),
            dac_previous_v=float(st[K.S_DAC_PREV]),
            dac_current_v=float(st[K.S_DAC_CUR]),
            rng_state=tuple(int(w) for w in self._rng),
            prescribed_last_m=self._xp_last,
        )

    def restore(self, state: PlantState) -> None:
        """Continue from a :attr:`state` snapshot (of this or an identically built hardware)."""
        st = np.zeros(K.N_STATE)
        st[K.S_PSI_A] = state.flux_linkage_main_wb
        st[K.S_PSI_B] = state.flux_linkage_eddy_wb
        st[K.S_X] = state.position_m
        st[K.S_V] = state.velocity_m_s
        st[K.S_T] = state.temperature_c
        st[K.S_LPF_Y] = state.filter_output_v
        st[K.S_LPF_D] = state.filter_slope_v_per_s
        st[K.S_DAC_PREV] = state.dac_previous_v
        st[K.S_DAC_CUR] = state.dac_current_v
        self._st = st
        self._rng = np.array(state.rng_state, dtype=np.uint64)
        self._index = int(state.sample_index)
        self._xp_last = state.prescribed_last_m

    # ------------------------------------------------------------------ stepping
    def _array(self, a, n: int, name: str) -> np.ndarray:
        arr = np.ascontiguousarray(a, dtype=np.float64)
        if arr.shape != (n,):
            raise ValueError(
                f"ExternalInput.{name} must have shape ({n},) (4 ADC ticks per DAC value), got {arr.shape}"
            )
        return arr

    def step(self, v_dac_v: np.ndarray, ext: ExternalInput | None = None) -> HardwareBlock:
        """Advance ``len(v_dac_v)`` DAC periods (``n_adc = dac_oversample * len(v_dac_v)`` ADC ticks).

        Parameters
        ----------
        v_dac_v : ndarray, shape (n_dac,)
            DAC output requested for each 20 µs period (V); quantised to 12 bits and clipped to the
            DAC range by the hardware.
        ext : ExternalInput, optional
            External force / contact / prescribed motion over the block (arrays of length n_adc);
            None means no external action.

        Returns
        -------
        HardwareBlock
            ADC codes and ground truth for the samples ``sample_index .. sample_index + n_adc - 1``.

        Raises
        ------
        ValueError
            Empty or non-finite DAC values, input arrays of the wrong length, or a prescribed gap
            outside the stroke.
        """
        v = np.ascontiguousarray(v_dac_v, dtype=np.float64)
        if v.ndim != 1 or v.shape[0] == 0:
            raise ValueError(f"v_dac_v must be a non-empty 1-D array, got shape {v.shape}")
        n = v.shape[0] * self.dac_oversample
        empty = self._empty
        contact = self._no_contact
        madd = xp = vp = ap = empty
        if ext is None:
            f = self._zeros.get(n)
            if f is None:
                f = self._zeros[n] = np.zeros(n)
            self._xp_last = None
        else:
            f = self._array(ext.f_ext_n, n, "f_ext_n")
            if ext.contact is not None:
                c = ext.contact
                if c is not self._contact_key:  # a scenario hands the same Contact every block
                    self._contact = np.array([c.kernel_flag, c.k_n_per_m, c.d_n_s_per_m, c.x_e_m])
                    self._contact_key = c
                contact = self._contact
            if ext.added_mass_kg is not None:
                madd = self._array(ext.added_mass_kg, n, "added_mass_kg")
                # A read-only array checked before cannot have changed: scenarios share theirs,
                # and the firmware hands slices of it (whose base is that array).
                root = madd.base if isinstance(madd.base, np.ndarray) else madd
                if root is not self._madd_checked or root.flags.writeable:
                    if madd.min() < 0.0:
                        raise ValueError(f"ExternalInput.added_mass_kg must be >= 0, got min {madd.min()!r}")
                    if not root.flags.writeable and (root is madd or root.min() >= 0.0):
                        self._madd_checked = root
            if ext.x_prescribed_m is not None:
                xp, vp, ap = self._prescribed(self._array(ext.x_prescribed_m, n, "x_prescribed_m"))
            else:
                self._xp_last = None
        out = np.empty((K.N_ROWS, n))
        codes = np.empty((2, n), dtype=np.uint16)
        cnt = self._counters
        cnt.fill(0)
        K.run_block(self._st, self._p, v, f, madd, contact, xp, vp, ap, self._rng, self._scratch, out, codes, cnt)
        s, sv, si, imp, bad, vmax, imax, vmin, imin, isum = cnt.tolist()
        if bad:
            raise ValueError("v_dac_v and the ExternalInput arrays must be finite")
        index = self._index
        self._index = index + n
        return HardwareBlock(
            index,
            self.adc_rate_hz,
            codes[0],
            codes[1],
            out[K.R_VADC],
            out[K.R_IADC],
            dict(zip(TRUTH_NAMES, out[:_N_TRUTH])),
            s,
            sv,
            si,
            imp,
            (vmax, imax),
            (vmin, imin),
            isum,
            out,
        )

    def _prescribed(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions at t_0..t_n and central-difference velocity/acceleration at t_0..t_{n-1}."""
        me = self.profile.mechanics
        lo, hi = float(x.min()), float(x.max())
        if lo < me.stroke_min_m or hi > me.stroke_max_m:
            raise ValueError(
                f"ExternalInput.x_prescribed_m must lie in the stroke [{me.stroke_min_m}, "
                f"{me.stroke_max_m}] m, got range [{lo}, {hi}]"
            )
        n = x.shape[0]
        h = 1.0 / self.adc_rate_hz
        ext = np.empty(n + 2)
        ext[1 : n + 1] = x
        # The sample after the block is not known yet: quadratic extrapolation keeps the last
        # velocity and acceleration second- and first-order accurate (n >= 4: one DAC period).
        nxt = 3.0 * x[-1] - 3.0 * x[-2] + x[-3] if n > 2 else x[-1]
        ext[n + 1] = min(max(nxt, me.stroke_min_m), me.stroke_max_m)
        if self._xp_last is not None:
            ext[0] = self._xp_last
        else:
            ext[0] = 3.0 * x[0] - 3.0 * x[1] + x[2] if n > 2 else x[0]
        self._xp_last = float(x[-1])
        vp = (ext[2:] - ext[:-2]) / (2.0 * h)
        ap = (ext[2:] - 2.0 * ext[1:-1] + ext[:-2]) / (h * h)
        return np.ascontiguousarray(ext[1:]), vp, ap


# ---------------------------------------------------------------------- virtual bench instruments
def measure_impedance(
    profile: Profile | str,
    x_m: float,
    f_hz: float = 1000.0,
    amplitude_v: float = 3.0,
    nonideal: Nonidealities = Nonidealities(),
    settle_s: float = 0.03,
    cycles: int = 10,
    seed: int = 0,
) -> complex:
    """What an LCR meter reads with the mover clamped at gap ``x_m``: the terminal impedance (ohm).

    A sine of ``amplitude_v`` (peak) at ``f_hz`` is put out by the DAC (no DC) with the gap held
    by prescribed motion; after ``settle_s`` (the L/R transient, ~1 ms, must have died out: 30 ms
    leave e^-29 of it) current and flux linkage are demodulated over ``cycles`` whole periods,
    ``X1 = sum(x*exp(-j*w*t))``. The voltage's continuous-time fundamental is taken from the
    terminal relation ``v = R*i + dPsi/dt``: ``V1 = R*I1 + j*w*Psi1`` (as an analog meter sees it;
    the sampled staircase voltage itself would alias the DAC images near 200 kHz onto ``f_hz``).
    ``Z = V1/I1``; the series equivalents are ``L_eff = Im(Z)/w``, ``R_eff = Re(Z)`` (paper Sect. 5:
    3 V, 1 kHz).
    """
    hw = Hardware(profile, nonideal, seed=seed, x_init_m=x_m)
    fs = hw.adc_rate_hz
    n_settle = int(round(settle_s * fs / hw.dac_oversample)) * hw.dac_oversample
    n_meas = int(round(cycles * fs / f_hz))
    if n_meas % hw.dac_oversample or abs(n_meas - cycles * fs / f_hz) > 1e-9:
        raise ValueError(f"cycles/f_hz must span a whole number of DAC periods, got {cycles} cycles at {f_hz} Hz")
    n = n_settle + n_meas
    t_dac = np.arange(n // hw.dac_oversample) * hw.dac_period_s
    blk = hw.step(
        amplitude_v * np.sin(2.0 * np.pi * f_hz * t_dac),
        ExternalInput(np.zeros(n), x_prescribed_m=np.full(n, float(x_m))),
    )
    t = blk.t_s[n_settle:]
    ph = np.exp(-2j * np.pi * f_hz * t)
    tr = blk.truth
    i1 = np.dot(tr["current_a"][n_settle:], ph)
    psi1 = np.dot(tr["flux_linkage_wb"][n_settle:], ph)
    r = float(tr["resistance_ohm"][n_settle:].mean())
    return complex(r + 2j * np.pi * f_hz * psi1 / i1)


def measure_equilibrium(
    profile: Profile | str,
    voltage_v: float,
    nonideal: Nonidealities = Nonidealities(),
    ramp_s: float = 0.5,
    hold_s: float = 0.5,
    average_s: float = 0.1,
    seed: int = 0,
) -> tuple[float, float]:
    """Static DC operating point with no load: (current_a, position_m), as in the paper's Fig. 5.

    The DC voltage is ramped from 0 to ``voltage_v`` over ``ramp_s`` (quasi-static, so the mover is
    not thrown past pull-in), held for ``hold_s``, and the true current and gap are averaged over
    the last ``average_s``. The elastic force of Fig. 5 is then ``k*(x0 - x)``.
    """
    hw = Hardware(profile, nonideal, seed=seed)
    n_dac = int(round((ramp_s + hold_s) / hw.dac_period_s))
    t_dac = np.arange(n_dac) * hw.dac_period_s
    v = voltage_v * np.clip(t_dac / ramp_s, 0.0, 1.0) if ramp_s > 0 else np.full(n_dac, float(voltage_v))
    blk = hw.step(v)
    k = max(1, int(round(average_s * hw.adc_rate_hz)))
    return float(blk.truth["current_a"][-k:].mean()), float(blk.truth["position_m"][-k:].mean())
