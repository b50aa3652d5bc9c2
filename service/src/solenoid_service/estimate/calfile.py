"""The calibration file: a :class:`~.models.Calibration` as TOML, units in every key.

:mod:`.models` holds what a calibration *is*; this module reads and writes it
(:func:`load_calibration`, :func:`save_calibration`, and their string forms). The
service loads a file at start (:mod:`..runtime.pipeline`); the calibration tool and the
bench write them. Reading is strict: a missing, unknown or misspelt key, a bad value or
a model that does not validate raises :class:`~..errors.CalibrationError` naming the
file and the key, so a bad file never becomes a valid-looking estimate.
"""

from __future__ import annotations

import json
import math
import os
import tomllib
from pathlib import Path
from typing import Any

from ..errors import CalibrationError
from .models import (
    Calibration,
    DesaturatedCurve,
    PositionModel,
    QuadraticCalibration,
    SurfaceCalibration,
    TableCalibration,
)

__all__ = [
    "load_calibration",
    "save_calibration",
    "dumps_calibration",
    "loads_calibration",
    "CALIBRATION_FORMAT",
    "CALIBRATION_VERSION",
]

CALIBRATION_FORMAT = "solenoid-calibration"
CALIBRATION_VERSION = 1


_TOP_KEYS = (
    "alpha",
    "spring_k_n_per_m",
    "mass_kg",
    "x0_m",
    "r_nominal_ohm",
    "r_reference_c",
    "stroke_min_m",
    "stroke_max_m",
    "cal_frequency_hz",
)
# damping_n_s_per_m: optional (0 when absent), so that files written before it still load and a
# file from a calibration that did not identify it says nothing it does not know
_TOP_OPTIONAL = ("temp_coefficient_per_k", "damping_n_s_per_m", "description")
_QUAD_KEYS = ("a_m_per_h2", "b_m_per_h", "c_m", "l_min_h", "l_max_h")
_TABLE_KEYS = ("inductance_h", "current_a", "position_m")
# A self-calibration's table is the expansion of a de-saturated curve (models.DesaturatedCurve);
# the file keeps the curve too, so that --store can put it on the board as it is.
_CURVE_KEYS = ("saturation_per_a2", "curve_inductance_h", "curve_position_m")
_SURFACE_ARRAYS = ("position_coef", "inductance_coef")
_MODELS = ("quadratic", "table", "surface")


def _toml_float(x: float) -> str:
    x = float(x)
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return repr(x)  # e.g. 33.5, 1e-05, -0.0: all valid TOML floats


def _toml_str(s: str) -> str:
    # JSON escapes are a subset of TOML basic-string escapes; TOML also forbids DEL.
    return json.dumps(s, ensure_ascii=True).replace("\x7f", "\\u007F")


def dumps_calibration(cal: Calibration) -> str:
    """The TOML text of ``cal`` (see :func:`save_calibration`)."""
    out = [
        "# Solenoid actuator calibration. SI units; every key names its unit.",
        f"format = {_toml_str(CALIBRATION_FORMAT)}",
        f"version = {CALIBRATION_VERSION}",
        f"model = {_toml_str(cal.position.kind)}",
        f"description = {_toml_str(cal.description)}",
        "",
        "# force law F_mag = (alpha/2) |dL/dx| I^2, spring F_spr = k (x0 - x) (Nagai et al. 2016, Eq. 2, 3)",
    ]
    for key in _TOP_KEYS + ("temp_coefficient_per_k",):
        out.append(f"{key} = {_toml_float(getattr(cal, key))}")
    if cal.damping_n_s_per_m:
        out.append("# viscous damping of the mover, m ddx = k (x0 - x) - c dx/dt - F_mag - F_ext")
        out.append(f"damping_n_s_per_m = {_toml_float(cal.damping_n_s_per_m)}")
    out.append("")
    pos = cal.position
    if isinstance(pos, QuadraticCalibration):
        out.append("# x = a L^2 + b L + c for l_min_h <= L <= l_max_h (paper Eq. 20 in SI)")
        out.append("[quadratic]")
        for key in _QUAD_KEYS:
            out.append(f"{key} = {_toml_float(getattr(pos, key))}")
    elif isinstance(pos, SurfaceCalibration):
        out.append("# l = (L - l_center_h)/l_scale_h, s = (x - x_center_m)/x_scale_m, u = (I_dc/i_scale_a)^2;")
        out.append("# x = sum position_coef[p][q] l^p u^q (m), L = sum inductance_coef[p][q] s^p u^q (H),")
        out.append("# valid for x_min_m <= x <= x_max_m and |I_dc| <= i_max_a")
        out.append("[surface]")
        for key in SurfaceCalibration._SCALARS:
            out.append(f"{key} = {_toml_float(getattr(pos, key))}")
        for key in ("position_coef", "inductance_coef"):
            out.append(f"{key} = [")
            for row in getattr(pos, key):
                out.append("    [" + ", ".join(_toml_float(v) for v in row) + "],")
            out.append("]")
    else:
        out.append("# position_m[j][k] = x at current_a[j] (|I_dc|), inductance_h[k]; nan = not calibrated")
        out.append("[table]")
        out.append("inductance_h = [" + ", ".join(_toml_float(v) for v in pos.inductance_h) + "]")
        out.append("current_a = [" + ", ".join(_toml_float(v) for v in pos.current_a) + "]")
        out.append("position_m = [")
        for row in pos.position_m_table:
            out.append("    [" + ", ".join(_toml_float(v) for v in row) + "],")
        out.append("]")
        cur = cal.desaturated
        if cur is not None:
            out.append("# the table expands this curve: x(L, I) = x_u(L (1 + saturation_per_a2 I^2)), x_u")
            out.append("# linear between the knots (curve_inductance_h: L_u, H; curve_position_m: x, m)")
            out.append(f"saturation_per_a2 = {_toml_float(cur.saturation_per_a2)}")
            out.append("curve_inductance_h = [" + ", ".join(_toml_float(v) for v in cur.inductance_h) + "]")
            out.append("curve_position_m = [" + ", ".join(_toml_float(v) for v in cur.position_m) + "]")
    return "\n".join(out) + "\n"


def save_calibration(cal: Calibration, path: str | os.PathLike) -> None:
    """Write ``cal`` as TOML (atomically: temporary file, then rename).

    The file has top-level keys ``format``, ``version``, ``model`` (``"quadratic"``,
    ``"table"`` or ``"surface"``), ``description``, the force-law constants (``alpha``,
    ``spring_k_n_per_m``, ``mass_kg``, ``x0_m``, ..., and the optional ``damping_n_s_per_m``,
    written only when non-zero), and one of: a ``[quadratic]`` table
    (``a_m_per_h2``, ``b_m_per_h``, ``c_m``, ``l_min_h``, ``l_max_h``), a ``[table]``
    table (``inductance_h``, ``current_a``, ``position_m``; a self-calibration's also holds the
    de-saturated curve it expands: ``saturation_per_a2``, ``curve_inductance_h``,
    ``curve_position_m``, and must equal that curve's expansion), or a ``[surface]`` table
    (:class:`SurfaceCalibration`'s scalars and its two coefficient arrays).
    """
    path = Path(path)
    text = dumps_calibration(cal)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _number(src: str, section: str, key: str, value: Any, allow_nan: bool = False) -> float:
    where = f"{src}: {section}{key}"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CalibrationError(f"{where}: expected a number, got {value!r}", key=key)
    v = float(value)
    if not (math.isfinite(v) or (allow_nan and math.isnan(v))):
        raise CalibrationError(f"{where}: must be finite, got {v!r}", key=key)
    return v


def _check_keys(src: str, section: str, data: dict, required: tuple, optional: tuple = ()) -> None:
    for key in data:  # first, so that a misspelt key is named as such
        if key not in required and key not in optional:
            raise CalibrationError(
                f"{src}: unknown key {section}{key} (expected one of {', '.join(required + optional)})", key=key
            )
    for key in required:
        if key not in data:
            raise CalibrationError(f"{src}: missing key {section}{key}", key=key)


def loads_calibration(text: str, source: str = "<string>") -> Calibration:
    """Parse and validate calibration TOML text (see :func:`load_calibration`)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise CalibrationError(f"{source}: not valid TOML: {err}") from err
    _check_keys(source, "", data, ("format", "version", "model") + _TOP_KEYS, _TOP_OPTIONAL + _MODELS)
    if data["format"] != CALIBRATION_FORMAT:
        raise CalibrationError(f"{source}: format = {data['format']!r}, expected {CALIBRATION_FORMAT!r}", key="format")
    if data["version"] != CALIBRATION_VERSION or isinstance(data["version"], bool):
        raise CalibrationError(
            f"{source}: version = {data['version']!r}, only {CALIBRATION_VERSION} is supported", key="version"
        )
    model = data["model"]
    if model not in _MODELS:
        raise CalibrationError(f"{source}: model = {model!r}, expected 'quadratic', 'table' or 'surface'", key="model")
    for other in _MODELS:
        if other != model and other in data:
            raise CalibrationError(f"{source}: model = {model!r} but a [{other}] table is present", key=other)
    if model not in data or not isinstance(data[model], dict):
        raise CalibrationError(f"{source}: model = {model!r} needs a [{model}] table", key=model)
    sec = data[model]
    curve: DesaturatedCurve | None = None
    try:
        if model == "quadratic":
            _check_keys(source, "quadratic.", sec, _QUAD_KEYS)
            vals = {k: _number(source, "quadratic.", k, sec[k]) for k in _QUAD_KEYS}
            pos: PositionModel = QuadraticCalibration(**vals)
        elif model == "surface":
            _check_keys(source, "surface.", sec, SurfaceCalibration._SCALARS + _SURFACE_ARRAYS)
            vals = {k: _number(source, "surface.", k, sec[k]) for k in SurfaceCalibration._SCALARS}
            for key in _SURFACE_ARRAYS:
                rows = sec[key]
                if not isinstance(rows, list) or not rows or not all(isinstance(r, list) for r in rows):
                    raise CalibrationError(f"{source}: surface.{key}: expected an array of arrays of numbers", key=key)
                arr = [[_number(source, "surface.", key, v) for v in r] for r in rows]
                if len({len(r) for r in arr}) > 1:
                    raise CalibrationError(f"{source}: surface.{key}: rows differ in length", key=key)
                vals[key] = arr
            pos = SurfaceCalibration(**vals)
        else:
            _check_keys(source, "table.", sec, _TABLE_KEYS, _CURVE_KEYS)
            grids = {}
            for key in ("inductance_h", "current_a"):
                arr = sec[key]
                if not isinstance(arr, list):
                    raise CalibrationError(f"{source}: table.{key}: expected an array of numbers", key=key)
                grids[key] = [_number(source, "table.", key, v) for v in arr]
            rows = sec["position_m"]
            if not isinstance(rows, list) or not all(isinstance(r, list) for r in rows):
                raise CalibrationError(
                    f"{source}: table.position_m: expected an array of arrays (one per current_a)", key="position_m"
                )
            table = [[_number(source, "table.", "position_m", v, allow_nan=True) for v in r] for r in rows]
            if len({len(r) for r in table}) > 1:
                raise CalibrationError(f"{source}: table.position_m: rows differ in length", key="position_m")
            pos = TableCalibration(grids["inductance_h"], grids["current_a"], table)
            curve = _curve_of(source, sec, pos)
    except CalibrationError as err:
        if err.args and str(err.args[0]).startswith(source):
            raise
        raise CalibrationError(f"{source}: {model}.{err.key}: {err}", key=err.key) from err
    kwargs = {k: _number(source, "", k, data[k]) for k in _TOP_KEYS}
    for key in ("temp_coefficient_per_k", "damping_n_s_per_m"):
        if key in data:
            kwargs[key] = _number(source, "", key, data[key])
    if "description" in data:
        if not isinstance(data["description"], str):
            raise CalibrationError(f"{source}: description: expected a string", key="description")
        kwargs["description"] = data["description"]
    if curve is not None:
        kwargs["desaturated"] = curve
    try:
        return Calibration(position=pos, **kwargs)
    except CalibrationError as err:
        raise CalibrationError(f"{source}: {err.key}: {err}", key=err.key) from err


def _curve_of(source: str, sec: dict, table: TableCalibration) -> DesaturatedCurve | None:
    """The ``[table]``'s de-saturated curve, or None when the file has none (all three keys or none)."""
    present = [k for k in _CURVE_KEYS if k in sec]
    if not present:
        return None
    if len(present) < len(_CURVE_KEYS):
        missing = next(k for k in _CURVE_KEYS if k not in sec)
        need = ", ".join(_CURVE_KEYS)
        raise CalibrationError(f"{source}: missing key table.{missing} (the curve needs all of {need})", key=missing)
    arrays = {}
    for key in ("curve_inductance_h", "curve_position_m"):
        if not isinstance(sec[key], list):
            raise CalibrationError(f"{source}: table.{key}: expected an array of numbers", key=key)
        arrays[key] = [_number(source, "table.", key, v) for v in sec[key]]
    return DesaturatedCurve(
        tuple(arrays["curve_inductance_h"]),
        tuple(arrays["curve_position_m"]),
        _number(source, "table.", "saturation_per_a2", sec["saturation_per_a2"]),
        float(table.current_a[-1]),
        int(table.current_a.size),
        int(table.inductance_h.size),
    )


def load_calibration(path: str | os.PathLike) -> Calibration:
    """Read and validate a calibration TOML file (format in :func:`save_calibration`).

    Raises
    ------
    CalibrationError
        Unreadable file, invalid TOML, a missing/unknown key or a bad value; the message
        names the file and the key.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise CalibrationError(f"{path}: cannot read calibration file: {err.strerror or err}") from err
    return loads_calibration(text, source=str(path))
