"""The compiled per-frame chain: which configurations it supports, and its parameters.

:mod:`._chain` (C, ``_chain.c``; built by the package's install step, ``service/setup.py``) runs a
board's whole estimation path, ADC codes to the numbers and flags of its STATE records, in one
call per frame over persistent per-board state. The Python/numpy chain
(:class:`~solenoid_service.runtime.pipeline.BoardPipeline` over :mod:`.dsp`, :mod:`.inductance`,
:mod:`.models`, :mod:`.observer`) stays the reference: the tests hold the two equal to 1e-9 with
identical flags. This module is the pure half of the bridge: :func:`unsupported` says why a
configuration must stay on the Python chain (``None``: the C chain can run it), and
:func:`chain_params` turns the configured pieces into the constructor's dict, computing once with
numpy everything that depends only on the configuration (the demodulation basis and its
pseudo-inverse, the phasor noise gain, the calibration's constants, the estimator's settings).

Supported: both inductance methods; the quadratic, the surface and the table position models (a
table, ``x(L, I)`` on a grid, is what a self-calibrated board stores: plug and play runs on it; its
grids, cells and per-row ``dx/dL`` are handed over once, at construction); the Kalman and the
direct estimator; any demodulator configuration; no calibration at all (CAL_UNUSABLE records).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from .dsp import StreamingDemodulator, _basis_and_pinv, _rotations
from .inductance import NOISE_CLIP_RATIO, phasor_noise_gain
from .models import Calibration, QuadraticCalibration, SurfaceCalibration, TableCalibration
from .observer import _GL_NODES, _GL_WEIGHTS, DirectEstimator, KalmanEstimator

if TYPE_CHECKING:
    from ._chain import Chain

__all__ = ["available", "import_error", "unsupported", "chain_params", "make_chain"]

try:
    from . import _chain as _ext
except ImportError as _err:  # not built (a source tree without `pip install`), or a broken build
    _ext = None  # type: ignore[assignment]
    _IMPORT_ERROR: str | None = f"{type(_err).__name__}: {_err}"
else:
    _IMPORT_ERROR = None


def available() -> bool:
    """Is the compiled extension importable?"""
    return _ext is not None


def import_error() -> str | None:
    """Why the extension is not importable (``None`` when it is)."""
    return _IMPORT_ERROR


_MODELS = (QuadraticCalibration.kind, SurfaceCalibration.kind, TableCalibration.kind)


def unsupported(calibration: Calibration | None, estimator: object | None, method: str) -> str | None:
    """Why this configuration needs the Python chain; ``None`` when the C chain runs it."""
    if method not in ("impedance", "eq18"):
        return f"inductance method {method!r}"
    if calibration is None:
        return None
    # Every model models.py defines runs here; a model added there stays on the Python chain until
    # _chain.c learns it (by kind: the type checker knows today's union is exhausted).
    if type(calibration.position).kind not in _MODELS:
        return f"the {calibration.position.kind} position model"
    if type(estimator) not in (KalmanEstimator, DirectEstimator):
        return f"estimator {type(estimator).__name__}"
    return None


def _poly(params: dict, key: str, coef: np.ndarray) -> None:
    arr = np.ascontiguousarray(coef, dtype=np.float64)
    params[key] = arr
    params[f"{key}_np"], params[f"{key}_nq"] = int(arr.shape[0]), int(arr.shape[1])


def chain_params(
    *,
    scaling: Any,
    code_max: int,
    demod: StreamingDemodulator,
    f_carrier_hz: float,
    method: str,
    min_idc_a: float,
    r_initial_ohm: float,
    temperature: tuple[float, float, float] | None,
    calibration: Calibration | None,
    estimator: KalmanEstimator | DirectEstimator | None,
    predicts: bool,
    stroke_m: tuple[float, float],
    min_carrier_current_a: float,
    max_position_std_m: float,
    noise_smoothing_windows: int,
    flags: dict[str, int],
    warmup_estimates: int,
    f32_max: float,
) -> dict:
    """The :class:`._chain.Chain` constructor's dict (the C side reads every key by name).

    ``temperature`` is ``(r_ref_ohm, t_ref_c, alpha_per_k)`` of ``T = t_ref + (R/r_ref - 1)/alpha``,
    or ``None`` when the temperature is unknown (NaN). ``flags`` maps ``sat, gap, idc, oor, pred,
    warm, valid, noest, calbad, lowc, invalidating`` to the STATE flag bits.
    """
    why = unsupported(calibration, estimator, method)
    if why is not None:
        raise ValueError(f"the C chain does not support {why}")
    n_per_cycle = demod._n_per_cycle
    _, _, both = _basis_and_pinv(n_per_cycle, demod.n_cycles, demod.trend_order, demod.n_harmonics)
    rot = _rotations(n_per_cycle)
    p: dict[str, Any] = {
        "v_offset": float(scaling.voltage_offset_lsb),
        "v_scale": float(scaling.voltage_scale_v_per_lsb),
        "i_offset": float(scaling.current_offset_lsb),
        "i_scale": float(scaling.current_scale_a_per_lsb),
        "code_max": float(code_max),
        "n_per_cycle": int(n_per_cycle),
        "window": int(demod.window_samples),
        "hop": int(demod.hop or n_per_cycle),  # (set by __post_init__; None only before it)
        "n_par": int(both.shape[1] // 2),
        "trend_order": int(demod.trend_order),
        "both": np.ascontiguousarray(both, dtype=np.float64),
        "rot_re": np.ascontiguousarray(rot.real, dtype=np.float64),
        "rot_im": np.ascontiguousarray(rot.imag, dtype=np.float64),
        "fs_hz": float(demod.fs_hz),
        # the reference's 2 pi f_c (estimate_inductance, inductance_std_h), rounded the same way
        "omega_rad_s": float(2.0 * np.pi * float(f_carrier_hz)),
        "method": 0 if method == "impedance" else 1,
        "min_idc_a": float(min_idc_a),
        "k2": phasor_noise_gain(n_per_cycle, demod.n_cycles, demod.trend_order, demod.n_harmonics),
        "r_initial_ohm": float(r_initial_ohm),
        "temperature_ok": 0 if temperature is None else 1,
        "t_r_ref_ohm": math.nan if temperature is None else float(temperature[0]),
        "t_ref_c": math.nan if temperature is None else float(temperature[1]),
        "t_alpha_per_k": math.nan if temperature is None else float(temperature[2]),
        "has_calibration": 0 if calibration is None else 1,
        "model": 0,
        "stroke_lo_m": float(stroke_m[0]),
        "stroke_hi_m": float(stroke_m[1]),
        "min_carrier_current_a": float(min_carrier_current_a),
        "max_position_std_m": float(max_position_std_m),
        # the LOW_CARRIER gate's noise average (inductance.NoiseSmoother)
        "noise_smoothing_windows": int(noise_smoothing_windows),
        "noise_clip_ratio": float(NOISE_CLIP_RATIO),
        "estimator": 0,
        "predicts": 1 if predicts else 0,
        "warmup_estimates": int(warmup_estimates),
        "f32_max": float(f32_max),
        **{f"f_{k}": int(v) for k, v in flags.items()},
    }
    if calibration is None:
        return p
    p.update(
        mass_kg=float(calibration.mass_kg),
        spring_k_n_per_m=float(calibration.spring_k_n_per_m),
        x0_m=float(calibration.x0_m),
        alpha=float(calibration.alpha),
        damping_n_s_per_m=float(calibration.damping_n_s_per_m),
        damping_rate_per_s=float(calibration.damping_rate_per_s),
    )
    pos = calibration.position
    if isinstance(pos, QuadraticCalibration):
        lo, hi = pos.position_range_m()
        p.update(
            model=0,
            q_a=pos.a_m_per_h2,
            q_b=pos.b_m_per_h,
            q_c=pos.c_m,
            q_l_min_h=pos.l_min_h,
            q_l_max_h=pos.l_max_h,
            q_x_lo_m=float(lo),
            q_x_hi_m=float(hi),
        )
    elif isinstance(pos, TableCalibration):
        # The model's own arrays, including its precomputed dx/dL rows (np.gradient, edge_order=2):
        # the C side interpolates them exactly as TableCalibration does, it recomputes nothing.
        p.update(
            model=2,
            t_n_l=int(pos.inductance_h.size),
            t_n_i=int(pos.current_a.size),
            t_direction=float(pos._direction),
            t_inductance_h=np.ascontiguousarray(pos.inductance_h, dtype=np.float64),
            t_current_a=np.ascontiguousarray(pos.current_a, dtype=np.float64),
            t_position_m=np.ascontiguousarray(pos.position_m_table, dtype=np.float64),
            t_grad=np.ascontiguousarray(pos._grad, dtype=np.float64),
        )
    else:
        assert isinstance(pos, SurfaceCalibration)
        p.update(
            model=1,
            s_l_center_h=pos.l_center_h,
            s_l_scale_h=pos.l_scale_h,
            s_x_center_m=pos.x_center_m,
            s_x_scale_m=pos.x_scale_m,
            s_i_scale_a=pos.i_scale_a,
            s_i_max_a=pos.i_max_a,
            s_x_min_m=pos.x_min_m,
            s_x_max_m=pos.x_max_m,
        )
        _poly(p, "s_position_coef", pos.position_coef)
        _poly(p, "s_dl1", pos._dl1)
        _poly(p, "s_dl2", pos._dl2)
    if isinstance(estimator, KalmanEstimator):
        p.update(
            estimator=0,
            k_r=estimator.r,
            k_q_a=estimator._q_a,
            k_q_f=estimator._q_f,
            k_p0_v=estimator._p0_v,
            k_p0_f=estimator._p0_f,
            k_restart_var=estimator._restart_var,
            k_magnetic_stiffness=1 if estimator.magnetic_stiffness else 0,
            gl_nodes=np.array(_GL_NODES, dtype=np.float64),
            gl_weights=np.array(_GL_WEIGHTS, dtype=np.float64),
        )
    else:
        assert isinstance(estimator, DirectEstimator)
        p.update(estimator=1, d_tau_s=estimator._tau, d_include_inertia=1 if estimator.include_inertia else 0)
    return p


def make_chain(params: dict) -> Chain:
    """A :class:`._chain.Chain` over ``params`` (:func:`chain_params`); ImportError without the extension."""
    if _ext is None:
        raise ImportError(f"the compiled chain is not built ({_IMPORT_ERROR})")
    return _ext.Chain(params)
