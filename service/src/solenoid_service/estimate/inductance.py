"""Inductance, resistance and coil temperature from demodulated phasors.

Input is :class:`~solenoid_service.estimate.dsp.Demodulated` (per-window carrier phasors and DC
levels from :mod:`.dsp`); output is per-window inductance (H) and resistance (ohm), which
:mod:`.models` maps to position. Two inductance methods:

(a) The paper's Eq. 18 (Nagai et al. 2016). With ``v_ac = (V_dc/I_dc) i_ac + L di_ac/dt``
    (their Eq. 14, where ``V_dc/I_dc = R + dL/dt`` by Eq. 13), a sinusoidal ``i_ac`` gives
    ``|v_ac| = |i_ac| sqrt((V_dc/I_dc)**2 + (w L)**2)`` (Eq. 16), hence::

        L = (1/w) sqrt((|v_ac|/|i_ac|)**2 - (V_dc/I_dc)**2)                  (Eq. 18)

    It uses amplitudes only, and needs ``I_dc`` away from zero. It assumes the series
    resistance seen by the carrier equals ``V_dc/I_dc``. A real coil at 1 kHz has extra
    eddy-current loss, i.e. an AC resistance ``R_ac = R_dc + R_eddy``. With
    ``|Z|**2 = R_ac**2 + (w L)**2`` the estimate becomes
    ``L_a = (1/w) sqrt(R_ac**2 - R_dc**2 + (w L)**2) = L sqrt(1 + (R_ac**2 - R_dc**2)/(w L)**2)``,
    a relative bias of about ``(R_ac**2 - R_dc**2) / (2 (w L)**2)`` (0.7 % for 23 vs 20 ohm
    at ``w L = 94 ohm``). During a DC current ramp ``V_dc/I_dc`` also contains
    ``L (dI_dc/dt) / I_dc``, which method (a) cannot separate.

(b) Complex impedance. The phasors carry the phase, so ``Z = V/I`` gives
    ``R_ac = Re(Z)`` and ``L = Im(Z)/w`` directly, independent of ``R`` and of ``I_dc``
    (works at ``I_dc = 0``). This is the default.

Resistance for temperature comes from DC (``R_dc = V_dc/I_dc``), never from ``Re(Z)``:
the AC resistance includes the eddy-current loss, which has nothing to do with the
copper temperature. Method (b) removes the inductive part of a DC ramp,
``R_dc = (V_dc - L dI_dc/dt) / I_dc`` with ``L`` the carrier (incremental) inductance,
because ``d(Psi)/dt = (dPsi/di) di/dt + (dPsi/dx) dx/dt`` and ``dPsi/di`` is what the
carrier measures; the motional term ``I dL/dx dx/dt`` remains (small at the speeds
involved). Where ``|I_dc|`` is too small the last good value is carried.

Noise of the inductance (carrier quality)
-----------------------------------------
A small carrier gives an inductance that is mostly noise, and a position that looks as
good as any other. :func:`inductance_std_h` predicts each window's inductance standard
deviation from the noise the fit itself measures, so that the pipeline can refuse such a
window (flag LOW_CARRIER, PROTOCOL.md section 6) instead of publishing it as VALID.

*Phasor noise.* The carrier phasor is ``Y = c_a - j c_b`` with ``c = A^+ y``
(:func:`~.dsp.projection_matrix`). For white noise of variance ``sigma**2`` per sample,
``var(c_a) = sigma**2 ||A^+_a||**2`` and likewise for ``c_b``, so
``E|dY|**2 = k2 sigma**2`` with ``k2 = ||A^+_a||**2 + ||A^+_b||**2``; for the plain DFT
of ``W`` samples ``k2 = 2 (2/W)`` (each quadrature ``sigma sqrt(2/W)``), for the default
fit (2 cycles of 20 samples, trend order 2, harmonics 3) ``k2 = 2.26 (2/W)``. The noise
``sigma`` is the fit's residual RMS (``v_resid_rms_v``, ``i_resid_rms_a``: unbiased, with
``W - p`` = 30 degrees of freedom, so it is itself good to ~13 %). We treat ``dY`` as
circular (both quadratures ``sigma sqrt(k2/2)``; the true ones differ by <= 9 %).

*Impedance.* ``Z = V/I``, so to first order ``dZ = Z e`` with ``e = dV/V - dI/I``. With
independent voltage and current noise ``e`` is circular with per-quadrature variance
``s_e**2 = (k2/2) (sigma_v**2/|V|**2 + sigma_i**2/|I|**2)``, and multiplying by ``Z``
only rotates it and scales it by ``|Z|``:

* method (b), ``L = Im(Z)/w``: ``sigma_L = |Z| s_e / w``;
* method (a), ``L = sqrt(|Z|**2 - R**2)/w`` with ``d|Z| = |Z| Re(e')`` (``e'`` ``e``
  rotated, same statistics): ``dL = |Z| d|Z| / (w**2 L)``, ``sigma_L = (|Z|/(w L)) |Z| s_e / w``
  (the DC resistance's own noise is negligible: ``I_dc`` is averaged over ``W`` samples).

*Position.* ``sigma_x = sigma_L / |dL/dx|`` with the calibration's slope at the estimate.
Since ``|V|/|I| = |Z|`` is fixed by the coil, both terms scale as ``1/A`` for an excitation
amplitude ``A``: at 3 V the DS-05A simulator gives ``|I|`` ~ 30 mA (~130 LSB of 0.24 mA)
and ``sigma_x`` of a few um; at 0.05 V it is ~50 times more, and ``|I|`` is 2 LSB, where
quantisation (not white, correlated with the signal) makes even ``sigma`` meaningless:
hence also an absolute floor on ``|I|`` in LSB of the board's INFO scaling.

*Why one window's residual is not enough.* The gate passes a window when its predicted
``sigma_x`` is at most ``sigma_max`` (``[estimation] max_position_std_m``). Predicted from the
window's own residual, ``s**2 = sigma**2 chi2_nu/nu`` with ``nu = 30``, and the residual is
independent of the phasor's error (for white noise they are projections on orthogonal subspaces).
So a window whose real noise is ``c sigma_max`` passes with probability
``P(chi2_nu/nu <= 1/c**2)``, and once passed it has the error of the real noise, not of the noise
it reported: for ``nu = 30`` that is 6.4 % at ``c = 1.25`` and still 0.4 % at ``c = 1.5``, and
of the windows passed at ``c = 1.25``, 1.6 % are beyond ``3 sigma_max``. The threshold then bounds
nothing: the fault suite's excitation sweep at 1.0 V (``c`` ~ 1.2) had 15 % of its estimates
VALID, the worst 152 um off against a baseline of ~80 um.

*The average.* The noise per sample is the board's front end (ADC, amplifier, quantisation): the
same from window to window, while ``|V|``, ``|I|`` and ``dL/dx``, which change with the excitation
and the position, are measured well in each window. So :class:`NoiseSmoother` averages the
residual *variances* (voltage and current apart) over the board's recent windows, and the gate
keeps each window's own ``|V|``, ``|I|`` and slope: a drop of the carrier shows in the same window.
The average is an exponential one of weight ``a = 1/K`` (``[estimation] noise_smoothing_windows``),
after a plain mean of the first ``K`` windows. Windows hop by half their length: neighbours share
20 of their 40 samples, and their residual variances correlate by ``rho`` ~ 0.46 (1/2 for plain
sums of squares; a little less after the fit's projection), windows two apart not at all
(``tests/service_dsp/test_noise_smoother.py`` measures both). With only the lag-1 correlation, an
exponential average of a series of variance ``v`` has variance ``v a (1 + 2 rho (1 - a)) / (2 - a)``,
which for ``rho = 1/2`` is exactly ``v a``: the average is ``sigma**2 chi2_nu/nu`` with about
``nu = 30 K`` degrees of freedom (249 for ``K = 8`` at ``rho = 0.46``; to the accuracy of the
chi-square shape). A plain mean of ``n < K`` windows (after a start or a gap) has
``nu`` ~ ``30 n**2/(2n - 1)``.

*What the threshold now bounds.* A window passes only if the average does, so one whose real noise
is ``c sigma_max`` passes with ``P(chi2_{30K}/(30K) <= 1/c**2)``. For the default ``K = 8``
(``nu = 240``): 2.3 % at ``c = 1.1``, 0.2 % at 1.15, 1e-4 at 1.2, 7e-8 at 1.3 (against
26 %, 17 %, 11 % and 3.8 % for one window). A VALID window's real noise is thus within ~20 % of
``sigma_max`` but for a ~1e-4 chance per window, and its error within the calibration's static
error plus ``3 x 1.2 sigma_max`` as often as a Gaussian's is within 3 sigma. Where the real noise
is below the bound the average costs nothing: at ``c = 0.7`` a window passes with 99.93 % (only
its own residual, the old gate, ever stops it). ``tests/service_core/test_carrier_gate_bound.py``
measures it on a synthetic coil: at 1.09, 1.17 and 1.28 times the bound one window's residual let
18 %, 10 % and 2.3 % of the windows through (1.2 % of those beyond ``3 sigma_max``), the average
0.08 %, 0 and 0.

*Guards.* The gate's variance is ``max(average, own)``: the average cannot hide a sudden rise of
the noise (the window's own residual shows it at once), and a window's own low residual cannot
pass it. The new gate is the old one *and* the average's, so it can only take VALID away. A
window enters the average as at most :data:`NOISE_CLIP_RATIO` (4) times it: for pure noise that is
``chi2_30 > 120``, a 1e-12 event, so the clip only cuts short an event (a step of the excitation, a
knock of the mover) that would otherwise hold the average up for ``K ln(ratio)`` windows, and a
lasting rise is believed within a few ``K`` windows (the average grows by at most ``1 + 3/K`` per
window meanwhile; the windows are judged on their own residual anyway). A window holding a
saturated sample does not enter it (its residual is the rail, not noise), nor a non-finite one.
The average restarts with the stream (:meth:`NoiseSmoother.reset`) and at every gap, as the
demodulator does: after a start WARMUP (20 measurements) outlasts the filling for ``K <= 20``;
after a gap the first window is AFTER_GAP and the next ``K - 1`` have the plain mean of fewer
windows. ``K`` trades the
degrees of freedom (the bound above) against how long the average lags a *fall* of the noise and
fills after a gap: 8 windows (8 ms at 1 kHz) gives ``nu = 240``; 16 would give 480, i.e.
2e-5 at ``c = 1.15``, at twice the lag. ``K = 1`` is the per-window gate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .dsp import DEFAULT_N_HARMONICS, DEFAULT_TREND_ORDER, Demodulated, projection_matrix, samples_per_cycle

__all__ = [
    "ALPHA_COPPER_PER_K",
    "DEFAULT_MIN_IDC_A",
    "inductance_eq18",
    "inductance_impedance",
    "resistance_dc",
    "temperature_from_resistance",
    "InductanceEstimate",
    "estimate_inductance",
    "phasor_noise_gain",
    "inductance_std_h",
    "DEFAULT_NOISE_SMOOTHING_WINDOWS",
    "NOISE_CLIP_RATIO",
    "NoiseSmoother",
]

ALPHA_COPPER_PER_K = 0.00393  # temperature coefficient of copper resistance near 20 degC (1/K)
# With ~22 uA noise on I_dc per window (0.4 LSB * 1/4096 A / sqrt(W)), 10 mA keeps V_dc/I_dc
# within ~0.2 %; through Eq. 18 that is ~(R/wL)**2 * 0.2 % ~ 0.01 % of L.
DEFAULT_MIN_IDC_A = 0.01


def _omega(omega_rad_s):
    if isinstance(omega_rad_s, (float, int)) and not isinstance(omega_rad_s, bool):
        if not (math.isfinite(omega_rad_s) and omega_rad_s > 0):
            raise ValueError(f"omega_rad_s must be positive and finite, got {omega_rad_s!r}")
        return float(omega_rad_s)
    w = np.asarray(omega_rad_s, dtype=np.float64)
    if not np.all(np.isfinite(w) & (w > 0)):
        raise ValueError(f"omega_rad_s must be positive and finite, got {omega_rad_s!r}")
    return w


def _min_idc(min_idc_a: float) -> float:
    m = float(min_idc_a)
    if not (math.isfinite(m) and m >= 0):
        raise ValueError(f"min_idc_a must be a non-negative finite current (A), got {min_idc_a!r}")
    return m


def inductance_eq18(
    v_ac_amp_v, i_ac_amp_a, v_dc_v, i_dc_a, omega_rad_s, min_idc_a: float = DEFAULT_MIN_IDC_A
) -> tuple[np.ndarray, np.ndarray]:
    """Method (a): the paper's Eq. 18, ``L = (1/w) sqrt((|v_ac|/|i_ac|)**2 - (V_dc/I_dc)**2)``.

    Parameters
    ----------
    v_ac_amp_v, i_ac_amp_a : array_like
        Carrier amplitudes of voltage (V) and current (A) (complex phasors are accepted;
        their magnitude is used).
    v_dc_v, i_dc_a : array_like
        DC voltage (V) and current (A).
    omega_rad_s : float
        Carrier angular frequency (rad/s).
    min_idc_a : float, optional
        ``|I_dc|`` below this (A) makes ``V_dc/I_dc`` meaningless: result NaN.

    Returns
    -------
    inductance_h : ndarray
        Inductance (H); NaN where ``|I_dc| < min_idc_a``, ``|i_ac| == 0`` or the radicand
        is negative (resistance larger than the impedance magnitude: noise or a wrong model).
    valid : ndarray of bool
        Where ``inductance_h`` is finite.
    """
    w = _omega(omega_rad_s)
    m = _min_idc(min_idc_a)
    va = np.abs(np.asarray(v_ac_amp_v))
    ia = np.abs(np.asarray(i_ac_amp_a))
    vdc = np.asarray(v_dc_v, dtype=np.float64)
    idc = np.asarray(i_dc_a, dtype=np.float64)
    ok_i = np.abs(idc) >= m
    with np.errstate(divide="ignore", invalid="ignore"):
        zmag = va / ia
        r = np.where(ok_i, vdc / np.where(ok_i, idc, 1.0), np.nan)
        radicand = zmag * zmag - r * r
        valid = ok_i & (ia > 0) & np.isfinite(radicand) & (radicand >= 0)
        inductance = np.where(valid, np.sqrt(np.where(valid, radicand, 0.0)) / w, np.nan)
    return inductance, valid


def inductance_impedance(v_ac_v, i_ac_a, omega_rad_s) -> tuple[np.ndarray, np.ndarray]:
    """Method (b): ``Z = V/I``; ``L = Im(Z)/w``, ``R_ac = Re(Z)``.

    Parameters
    ----------
    v_ac_v, i_ac_a : array_like of complex
        Carrier phasors of voltage (V) and current (A) with a common phase reference.
    omega_rad_s : float
        Carrier angular frequency (rad/s).

    Returns
    -------
    inductance_h : ndarray
        Series inductance (H); NaN where ``i_ac == 0``.
    resistance_ac_ohm : ndarray
        Series resistance at the carrier (ohm), copper plus eddy-current loss.
    """
    w = _omega(omega_rad_s)
    vv = np.asarray(v_ac_v, dtype=np.complex128)
    ii = np.asarray(i_ac_a, dtype=np.complex128)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = vv / ii
    zero = ii == 0
    if zero.any():  # rare: keep NaN (not inf) where there is no carrier current
        z = np.where(zero, complex(np.nan, np.nan), z)
    return z.imag / w, z.real


def resistance_dc(v_dc_v, i_dc_a, min_idc_a: float = DEFAULT_MIN_IDC_A) -> tuple[np.ndarray, np.ndarray]:
    """DC resistance ``R_dc = V_dc / I_dc`` where ``|I_dc| >= min_idc_a``.

    Parameters
    ----------
    v_dc_v, i_dc_a : array_like
        DC voltage (V) and current (A).
    min_idc_a : float, optional
        Minimum ``|I_dc|`` (A).

    Returns
    -------
    resistance_ohm : ndarray
        NaN where the current is too small.
    valid : ndarray of bool
    """
    m = _min_idc(min_idc_a)
    vdc = np.asarray(v_dc_v, dtype=np.float64)
    idc = np.asarray(i_dc_a, dtype=np.float64)
    valid = np.abs(idc) >= m
    r = np.full(np.broadcast_shapes(vdc.shape, idc.shape), np.nan)
    np.divide(vdc, idc, out=r, where=valid)
    valid &= np.isfinite(r)
    return r, valid


def temperature_from_resistance(
    r_ohm, r_ref_ohm: float, t_ref_c: float, alpha_per_k: float = ALPHA_COPPER_PER_K
) -> np.ndarray:
    """Coil temperature from its resistance, ``T = T_ref + (R/R_ref - 1)/alpha`` (degC).

    Inverts the linear model ``R(T) = R_ref (1 + alpha (T - T_ref))``.

    Parameters
    ----------
    r_ohm : array_like
        Resistance (ohm), from DC (see the module docstring).
    r_ref_ohm : float
        Resistance at ``t_ref_c`` (ohm), > 0.
    t_ref_c : float
        Reference temperature (degC).
    alpha_per_k : float, optional
        Temperature coefficient (1/K); copper 0.00393.
    """
    if not (math.isfinite(r_ref_ohm) and r_ref_ohm > 0):
        raise ValueError(f"r_ref_ohm must be a positive resistance, got {r_ref_ohm!r}")
    if not (math.isfinite(alpha_per_k) and alpha_per_k > 0):
        raise ValueError(f"alpha_per_k must be positive, got {alpha_per_k!r}")
    if not math.isfinite(t_ref_c):
        raise ValueError(f"t_ref_c must be finite, got {t_ref_c!r}")
    return t_ref_c + (np.asarray(r_ohm, dtype=np.float64) / r_ref_ohm - 1.0) / alpha_per_k


@dataclass(frozen=True)
class InductanceEstimate:
    """Per-window inductance and resistance (arrays shaped like the Demodulated's).

    Attributes
    ----------
    inductance_h : ndarray
        Inductance (H); NaN where ``valid`` is False.
    resistance_ohm : ndarray
        Coil (DC) resistance to use for temperature (ohm): ``resistance_dc_ohm`` where
        available, else the last available value (``resistance_carried``), else NaN.
    resistance_dc_ohm : ndarray
        This window's own DC resistance (ohm); NaN where ``idc_too_small``.
    resistance_ac_ohm : ndarray
        ``Re(V/I)`` at the carrier (ohm), including eddy loss (method b; NaN for a).
    idc_too_small : ndarray of bool
        ``|I_dc| < min_idc_a``: no DC resistance, and no inductance for method (a).
    resistance_carried : ndarray of bool
        ``resistance_ohm`` comes from an earlier window.
    valid : ndarray of bool
        ``inductance_h`` is finite.
    method : str
        ``"impedance"`` or ``"eq18"``.
    """

    inductance_h: np.ndarray
    resistance_ohm: np.ndarray
    resistance_dc_ohm: np.ndarray
    resistance_ac_ohm: np.ndarray
    idc_too_small: np.ndarray
    resistance_carried: np.ndarray
    valid: np.ndarray
    method: str

    @property
    def last_resistance_ohm(self) -> float:
        """The newest carried resistance (for ``r_dc_initial_ohm`` of the next call); NaN if none."""
        r = np.asarray(self.resistance_ohm)
        if r.ndim == 0:
            return float(r)
        if r.shape[-1] == 0:
            return float("nan")
        last = r[..., -1]
        return float(last) if last.ndim == 0 else last


def _forward_fill(x: np.ndarray, initial: float) -> tuple[np.ndarray, np.ndarray]:
    """Replace NaN along the last axis by the previous finite value (or ``initial``)."""
    good = np.isfinite(x)
    if good.all():
        return x, ~good
    idx = np.where(good, np.arange(x.shape[-1]), -1)
    idx = np.maximum.accumulate(idx, axis=-1)
    filled = np.take_along_axis(x, np.maximum(idx, 0), axis=-1)
    filled = np.where(idx >= 0, filled, initial)
    return filled, ~good


def estimate_inductance(
    demod: Demodulated,
    f_carrier_hz: float | None = None,
    method: str = "impedance",
    min_idc_a: float = DEFAULT_MIN_IDC_A,
    r_dc_initial_ohm: float = float("nan"),
    ramp_correction: bool = True,
) -> InductanceEstimate:
    """Inductance and resistance of every window of ``demod``.

    Parameters
    ----------
    demod : Demodulated
        Output of :func:`~solenoid_service.estimate.dsp.demodulate` or the streaming demodulator.
    f_carrier_hz : float, optional
        Carrier frequency (Hz); default ``demod.f_carrier_hz``.
    method : {"impedance", "eq18"}, optional
        (b) complex impedance (default) or (a) the paper's Eq. 18.
    min_idc_a : float, optional
        Minimum ``|I_dc|`` (A) for a DC resistance (and for method a at all).
    r_dc_initial_ohm : float, optional
        Resistance carried into windows before the first usable one (ohm), e.g. the
        previous call's :attr:`InductanceEstimate.last_resistance_ohm`, or ``R_nom``.
    ramp_correction : bool, optional
        Method (b) only: subtract ``L dI_dc/dt`` from ``V_dc`` before dividing by ``I_dc``.

    Returns
    -------
    InductanceEstimate
    """
    fc = demod.f_carrier_hz if f_carrier_hz is None else float(f_carrier_hz)
    omega = 2.0 * np.pi * fc
    m = _min_idc(min_idc_a)
    idc = np.asarray(demod.i_dc_a)
    too_small = ~(np.abs(idc) >= m)
    if method == "impedance":
        inductance, r_ac = inductance_impedance(demod.v_ac_v, demod.i_ac_a, omega)
        vdc = demod.v_dc_v
        valid = np.isfinite(inductance)
        if ramp_correction:
            vdc = vdc - (inductance if valid.all() else np.where(valid, inductance, 0.0)) * demod.di_dt_a_per_s
        r_dc, _ = resistance_dc(vdc, idc, m)
    elif method == "eq18":
        inductance, valid = inductance_eq18(demod.v_ac_v, demod.i_ac_a, demod.v_dc_v, idc, omega, m)
        r_dc, _ = resistance_dc(demod.v_dc_v, idc, m)
        r_ac = np.full(np.shape(inductance), np.nan)
    else:
        raise ValueError(f"method must be 'impedance' or 'eq18', got {method!r}")
    r_dc = np.asarray(r_dc, dtype=np.float64)
    if r_dc.ndim == 0 or r_dc.shape[-1] == 0:
        filled, carried = r_dc.copy(), np.zeros(r_dc.shape, dtype=bool)
    else:
        filled, carried = _forward_fill(r_dc, float(r_dc_initial_ohm))
    return InductanceEstimate(
        inductance_h=inductance,
        resistance_ohm=filled,
        resistance_dc_ohm=r_dc,
        resistance_ac_ohm=r_ac,
        idc_too_small=too_small,
        resistance_carried=carried,
        valid=valid,
        method=method,
    )


def phasor_noise_gain(
    n_per_cycle: int, n_cycles: int, trend_order: int = DEFAULT_TREND_ORDER, n_harmonics: int = DEFAULT_N_HARMONICS
) -> float:
    """``k2 = E|dY|**2 / sigma**2`` of the carrier phasor of :func:`~.dsp.demodulate` (dimensionless).

    For white noise of variance ``sigma**2`` per sample; ``2 (2/W)`` for a plain DFT of ``W``
    samples (see the module docstring).
    """
    _, pinv = projection_matrix(n_per_cycle, n_cycles, trend_order, n_harmonics)
    p = int(trend_order)
    return float(np.sum(pinv[p + 1] ** 2) + np.sum(pinv[p + 2] ** 2))


def inductance_std_h(
    demod: Demodulated,
    inductance_h=None,
    method: str = "impedance",
    trend_order: int = DEFAULT_TREND_ORDER,
    n_harmonics: int = DEFAULT_N_HARMONICS,
    v_noise_var_v2=None,
    i_noise_var_a2=None,
) -> np.ndarray:
    """Predicted standard deviation (H) of each window's inductance, from the fit's own residual.

    ``sigma_L = (|Z|/w) sqrt(k2/2) sqrt(sigma_v**2/|V|**2 + sigma_i**2/|I|**2)`` for method (b),
    times ``|Z|/(w L)`` for method (a) (derivation in the module docstring).

    Parameters
    ----------
    demod : Demodulated
        Phasors and residual RMS per window.
    inductance_h : array_like, optional
        The windows' inductance (H); needed for method (a) only.
    method : {"impedance", "eq18"}, optional
    trend_order, n_harmonics : int, optional
        The demodulator's configuration (the noise gain depends on it).
    v_noise_var_v2, i_noise_var_a2 : array_like, optional
        Per-sample noise variances (V**2, A**2) to use instead of the windows' own squared
        residual RMS: :meth:`NoiseSmoother.update`'s, which the LOW_CARRIER gate uses.

    Returns
    -------
    ndarray
        ``sigma_L`` (H); infinite where ``|I| == 0`` or ``|V| == 0``, NaN where an input is NaN.
    """
    n_per_cycle = samples_per_cycle(demod.fs_hz, demod.f_carrier_hz)
    k2 = phasor_noise_gain(n_per_cycle, demod.window_samples // n_per_cycle, trend_order, n_harmonics)
    w = 2.0 * np.pi * demod.f_carrier_hz
    va = np.abs(np.asarray(demod.v_ac_v))
    ia = np.abs(np.asarray(demod.i_ac_a))
    with np.errstate(divide="ignore", invalid="ignore"):
        zmag = va / ia
        v2 = np.asarray(demod.v_resid_rms_v) ** 2 if v_noise_var_v2 is None else np.asarray(v_noise_var_v2)
        i2 = np.asarray(demod.i_resid_rms_a) ** 2 if i_noise_var_a2 is None else np.asarray(i_noise_var_a2)
        rel2 = v2 / va**2 + i2 / ia**2
        sigma = zmag / w * np.sqrt(0.5 * k2 * rel2)
        if method == "eq18":
            if inductance_h is None:
                raise ValueError("method 'eq18' needs inductance_h for its noise")
            sigma = sigma * zmag / (w * np.asarray(inductance_h, dtype=np.float64))
        elif method != "impedance":
            raise ValueError(f"method must be 'impedance' or 'eq18', got {method!r}")
    # 0/0 (no carrier at all, noiseless) is NaN; nothing measured is as bad as infinite noise
    return np.where((ia == 0) | (va == 0), np.inf, sigma)


# The default K of NoiseSmoother, ``[estimation] noise_smoothing_windows`` (module docstring).
DEFAULT_NOISE_SMOOTHING_WINDOWS = 8
# A window's residual variance enters the average as at most this multiple of it: for pure noise
# that is chi2_30 > 120, a ~1e-12 event, so it only ever cuts an event (a step, a knock) short.
NOISE_CLIP_RATIO = 4.0


@dataclass
class NoiseSmoother:
    """One board's running average of its windows' residual variances, for the LOW_CARRIER gate.

    Per window, separately for the voltage and the current residual ``s**2``: the average ``m``
    starts at the first window after a start, a :meth:`reset` or a gap, is the plain mean of the
    windows so far while it holds fewer than ``windows`` (K), and from then on an exponential
    average with weight ``1/K``; a window enters it as ``min(s**2, NOISE_CLIP_RATIO * m)``, and a
    saturated window or a non-finite residual not at all. The gate's variance is ``max(m, s**2)``
    (a non-finite ``s**2`` stays itself): the average cannot hide a sudden rise of the noise, and a
    window's own low residual cannot pass it. ``windows=1`` is the window's own residual (the gate
    before the average). Derivation and figures: the module docstring, "Noise of the inductance".
    (The compiled chain, ``_chain.c`` ``noise_update``, does the same arithmetic in the same order.)

    Parameters
    ----------
    windows : int
        K >= 1.
    """

    windows: int = DEFAULT_NOISE_SMOOTHING_WINDOWS
    _v_var_v2: float = field(default=0.0, repr=False)
    _i_var_a2: float = field(default=0.0, repr=False)
    _n: int = field(default=0, repr=False)  # windows in the average since it (re)started

    def __post_init__(self) -> None:
        k = self.windows
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise ValueError(f"noise smoothing windows must be an integer >= 1, got {k!r}")
        self.windows = int(k)

    def reset(self) -> None:
        """Forget the average (board reset or stream restart)."""
        self._v_var_v2 = self._i_var_a2 = 0.0
        self._n = 0

    def update(self, v_resid_rms_v, i_resid_rms_a, restart, skip) -> tuple[np.ndarray, np.ndarray]:
        """Gate variances of consecutive windows, oldest first, updating the average.

        Parameters
        ----------
        v_resid_rms_v, i_resid_rms_a : array_like, 1-D
            The windows' residual RMS (V, A), :class:`~.dsp.Demodulated`'s.
        restart : array_like of bool
            The average starts afresh at this window (the window after a gap).
        skip : array_like of bool
            The window does not enter the average (a saturated sample in it: its residual is the
            rail, not noise).

        Returns
        -------
        v_var_v2, i_var_a2 : ndarray
            Per window, the variances (V**2, A**2) for :func:`inductance_std_h`.
        """
        v2 = np.square(np.asarray(v_resid_rms_v, dtype=np.float64)).tolist()
        i2 = np.square(np.asarray(i_resid_rms_a, dtype=np.float64)).tolist()
        rs = np.asarray(restart, dtype=bool).tolist()
        sk = np.asarray(skip, dtype=bool).tolist()
        if not len(v2) == len(i2) == len(rs) == len(sk):
            raise ValueError("update needs residuals, restart and skip of one length per window")
        k, clip = self.windows, NOISE_CLIP_RATIO
        mv, mi, n = self._v_var_v2, self._i_var_a2, self._n
        gv, gi = [0.0] * len(v2), [0.0] * len(v2)
        isfinite = math.isfinite
        # A plain loop: the same operations in the same order as the C chain's, and one window per
        # frame is the usual batch.
        for j, (xv, xi) in enumerate(zip(v2, i2)):
            if rs[j]:
                n = 0
            if not sk[j] and isfinite(xv) and isfinite(xi):
                if n == 0:
                    mv, mi = xv, xi
                else:
                    # (1 - w) m + w x, not m + w (x - m): exactly x at w = 1, so K = 1 is the window's own
                    w = 1.0 / min(n + 1, k)
                    mv = (1.0 - w) * mv + w * (min(xv, clip * mv) if mv > 0.0 else xv)
                    mi = (1.0 - w) * mi + w * (min(xi, clip * mi) if mi > 0.0 else xi)
                n += 1
            # (nothing averaged yet, or a non-finite residual: the window's own)
            gv[j] = xv if n == 0 or not isfinite(xv) else max(mv, xv)
            gi[j] = xi if n == 0 or not isfinite(xi) else max(mi, xi)
        self._v_var_v2, self._i_var_a2, self._n = mv, mi, n
        return np.array(gv, dtype=np.float64), np.array(gi, dtype=np.float64)
