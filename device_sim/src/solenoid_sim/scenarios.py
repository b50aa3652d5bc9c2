"""Scenarios: what the world does to the mover, and how the drive is modulated, over time.

A :class:`Scenario` is a pure function of time: :meth:`Scenario.external` gives the
:class:`~solenoid_sim.plant.ExternalInput` for any array of sample times (external force, contact
object, prescribed motion) and :meth:`Scenario.drive_offset` the offset the firmware
(:mod:`solenoid_sim.firmware`) adds to the commanded DC setpoint. Built-in kinds (``free``,
``weight``, ``stop``, ``contact``, ``modulated``, ``shaker``, ``push``, ``hand``, ``ou``) are defined here with
their default parameters; a TOML file (``scenarios/<name>.toml`` or any path) picks a kind and overrides
parameters, and :func:`load_scenario` takes further overrides as keywords. Each scenario also
carries a suggested drive (:class:`DriveSuggestion`) the runner may apply at start.

Kinds and parameters (SI units)
-------------------------------
free
    No external action.
weight
    A weight ``mass_kg`` (4.00 g: 39.2 mN, paper Sect. 6.4/7.4) placed at ``start_s`` and then
    every ``on_s + off_s``, left on for ``on_s``; placement and removal are raised-cosine ramps of
    ``ramp_s``. ``F_ext = mass*g*w(t)``; with ``inertial`` the weight also rides on the mover
    (added mass ``mass*w(t)``).
stop
    A static hold without prescribed motion: a stiff object at ``x_stop_m`` (``k_n_per_m``
    1e5 N/m, ``d_n_s_per_m`` 30 N s/m: a steel stop in a slightly compliant mount; 0.5 N of
    press compresses it by 5 µm, which the truth position shows) that the mover rests against.
    ``side = "below"``: under the mover, so a current that pulls harder than the spring at that
    gap presses the mover onto it; ``"above"``: over the mover, so the spring presses it there
    while the pull is weaker. Either way the true gap sits at the stop (minus its compression),
    every force (spring, pull, friction, the stop's reaction in ``force_ext_n``) is physical,
    and the current is free to be any value on the pressing side: :func:`stop_side` says which
    side holds a given (gap, current), :func:`stop_hold_current_a` the current for a given press.
    The mover starts at the stop. No drive modulation.
contact
    Spring-damper object at ``x_e_m`` (``k_n_per_m``, ``d_n_s_per_m``; paper Eq. 24, Sect. 6.3),
    with the DC drive modulated like ``modulated`` (``frequency_hz``, ``amplitude_a``/``amplitude_v``).
modulated
    DC drive plus ``amplitude_a*sin(2 pi f t + phase_rad)`` in current mode (A) or
    ``amplitude_v*sin(...)`` in voltage mode (V) (paper Sect. 6.1/6.2).
shaker
    Prescribed gap ``x(t) = center_m + amplitude_m*sin(2 pi f t)``, to measure an estimator's
    frequency response; the mover starts at ``center_m``.
push
    Human-like pushes: ``sin^2`` force pulses (toward x = 0) with amplitude in
    [``force_min_n``, ``force_max_n``], duration in [``duration_min_s``, ``duration_max_s``] and
    pauses in [``gap_min_s``, ``gap_max_s``], drawn from ``seed``; the first starts at ``start_s``.
ou
    A random-walk external force: an Ornstein-Uhlenbeck process (toward x = 0 when positive) of
    stationary standard deviation ``sigma_n`` and correlation time ``tau_s``, zero until
    ``start_s`` and then starting from 0; sampled exactly on a ``dt_s`` grid (drawn in fixed
    blocks from ``seed``, so any call pattern yields the same path) and linearly interpolated.
hand
    An operator's hand holding the mover (the master of a bilateral pair): a mass-spring-damper
    impedance (``mass_kg``, ``k_n_per_m``, ``d_n_s_per_m``) that pulls the mover toward an intended
    gap ``x_d(t)``. The external force on the mover is that impedance's force,
    ``F_ext = K_h*(x - x_d) + D_h*(v - v_d) + m_h*a`` (positive toward x = 0: a hand above its
    intent pushes the mover down), the hand mass riding on the mover. ``trajectory`` picks x_d:

    - ``"sine"``: ``center_m + amplitude_m*sin(2 pi f t)`` (f = ``frequency_hz``);
    - ``"step"``: a square wave between ``center_m + amplitude_m`` and ``center_m - amplitude_m``,
      period ``1/frequency_hz``, edges raised-cosine over ``ramp_s``;
    - ``"press"``: at ``center_m`` until ``start_s``, then pressed down to ``center_m - amplitude_m``
      (raised cosine over ``ramp_s``) and held ``hold_s``, released for ``release_s``, repeating.
      Against an object the hand's force is about ``K_h * (x_contact - x_d)``.

    Hand-like values (chosen, with their source): Hajian & Howe (1997, ASME J. Biomech. Eng.
    119:109) identified fingertip impedances of a few grams of effective mass, a few N s/m of
    damping and a few hundred N/m of stiffness at grip forces of 2-20 N, stiffness and damping
    rising with grip force. The operator here touches a 4.8 g mover with tens of mN, two orders
    below those grip forces, so the defaults take the light end: m_h = 5 g, K_h = 100 N/m
    (30 mN of press for 0.3 mm of hand compression), D_h = 1 N s/m (damping ratio of hand plus
    mover, 1/(2*sqrt((100 + 50)*0.0098)) = 0.41: a hand is well damped).

    The plant integrates the impedance exactly, inside its ODE, rather than from the state at block
    boundaries: the kernel's spring-damper object (:class:`~solenoid_sim.plant.Contact`) is linear
    wherever ``x < x_e``, so a contact at a far anchor ``x_e = 0.1 m`` gives ``K_h*(x - x_e) + D_h*v``
    over the whole stroke (its one-sided clamp would act only above v = K_h*(x_e - x)/D_h ~ 9 m/s),
    and the applied force ``K_h*(x_e - x_d(t)) - D_h*v_d(t)`` moves the spring's rest point to x_d.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from .plant import CONTACT_SIDES, Contact, ExternalInput
from .profile import Profile, SolenoidSimError

__all__ = [
    "ScenarioError",
    "DriveSuggestion",
    "Scenario",
    "load_scenario",
    "available_scenarios",
    "KINDS",
    "STANDARD_GRAVITY_M_S2",
    "HAND_TRAJECTORIES",
    "hand_target",
    "stop_side",
    "stop_hold_current_a",
]

STANDARD_GRAVITY_M_S2 = 9.80665


class ScenarioError(SolenoidSimError, ValueError):
    """A scenario name, file, parameter or override is unknown or out of range."""


@dataclass(frozen=True)
class DriveSuggestion:
    """The drive a scenario is meant to run with (the runner may apply it at start).

    ``mode`` is ``"off"``, ``"voltage"`` (``voltage_setpoint_v``) or ``"current"``
    (``current_setpoint_a``); the AC excitation is ``exc_amplitude_v`` (peak) at ``exc_frequency_hz``.
    """

    mode: str = "current"
    voltage_setpoint_v: float = 0.0
    current_setpoint_a: float = 0.08
    exc_amplitude_v: float = 3.0
    exc_frequency_hz: float = 1000.0


_DRIVE_MODES = ("off", "voltage", "current")


def _mode_name(mode: Any) -> str:
    """'off' | 'voltage' | 'current' from a string or the DBC drive_mode value (0, 1, 2 / DriveMode)."""
    if isinstance(mode, str):
        name = mode.lower()
    else:
        try:
            name = _DRIVE_MODES[int(mode)]
        except (TypeError, ValueError, IndexError):
            raise ScenarioError(f"drive mode must be one of {_DRIVE_MODES} or 0..2, got {mode!r}") from None
    if name not in _DRIVE_MODES:
        raise ScenarioError(f"drive mode must be one of {_DRIVE_MODES}, got {mode!r}")
    return name


@dataclass(frozen=True)
class _Kind:
    defaults: Mapping[str, Any]
    duration_s: float
    external: Callable[[Scenario, np.ndarray], ExternalInput]
    offset: Callable[[Scenario, np.ndarray, str], np.ndarray] | None
    check: Callable[[Mapping[str, Any]], None]
    x_init: Callable[[Mapping[str, Any]], float | None] = lambda prm: None


@dataclass(frozen=True)
class Scenario:
    """A scenario: name, kind, default duration, initial gap, parameters and suggested drive.

    Attributes
    ----------
    name : str
    kind : str
        One of :data:`KINDS`.
    duration_s : float
        Default run length.
    x_init_m : float or None
        Initial gap for the hardware (None: the profile's rest gap).
    parameters : Mapping
        The kind's parameters (defaults merged with the file and overrides), read-only.
    drive : DriveSuggestion
    description : str
    """

    name: str
    kind: str
    duration_s: float
    x_init_m: float | None
    parameters: Mapping[str, Any]
    drive: DriveSuggestion = DriveSuggestion()
    description: str = ""
    _cache: dict = field(default_factory=dict, init=False, compare=False, repr=False)

    def external(self, t_s: np.ndarray) -> ExternalInput:
        """External input at the sample times ``t_s`` (s, 1-D): arrays of ``len(t_s)``.

        The arrays may be shared between calls and are then read-only (the hardware only reads them).
        """
        t = np.asarray(t_s, dtype=np.float64)
        if t.ndim != 1:
            raise ScenarioError(f"{self.name}: t_s must be 1-D, got shape {t.shape}")
        return KINDS[self.kind].external(self, t)

    def drive_offset(self, t_s: np.ndarray, mode: Any) -> np.ndarray:
        """Offset added to the commanded DC setpoint at times ``t_s``.

        Parameters
        ----------
        t_s : array_like
            Times (s).
        mode : str or int
            ``"current"`` (offset in A), ``"voltage"`` (offset in V) or ``"off"`` (zeros); the DBC
            ``drive_mode`` values 0/1/2 (or ``DriveMode``) are accepted too.

        Returns
        -------
        ndarray
            Same shape as ``t_s``; zeros for kinds without modulation.
        """
        t = np.asarray(t_s, dtype=np.float64)
        name = _mode_name(mode)
        fn = KINDS[self.kind].offset
        if fn is None or name == "off":
            return np.zeros(t.shape)
        return fn(self, t, name)


# ------------------------------------------------------------------------------------- kinds
def _zeros(sc: Scenario, n: int) -> np.ndarray:
    """A read-only zero force array of length n, cached (the kernel only reads it)."""
    key = ("zeros", n)
    z = sc._cache.get(key)
    if z is None:
        z = np.zeros(n)
        z.flags.writeable = False
        sc._cache[key] = z
    return z


def _free_external(sc: Scenario, t: np.ndarray) -> ExternalInput:
    key = ("free", t.shape[0])
    ext = sc._cache.get(key)
    if ext is None:
        ext = sc._cache[key] = ExternalInput(_zeros(sc, t.shape[0]))
    return ext


def _sine_offset(sc: Scenario, t: np.ndarray, mode: str) -> np.ndarray:
    prm = sc.parameters
    amp = prm["amplitude_a"] if mode == "current" else prm["amplitude_v"]
    return amp * np.sin(2.0 * np.pi * prm["frequency_hz"] * t + prm.get("phase_rad", 0.0))


def _weight_window(prm: Mapping[str, Any], t: np.ndarray) -> np.ndarray:
    """0..1: on for on_s every on_s + off_s from start_s, raised-cosine edges of ramp_s."""
    on, ramp = prm["on_s"], prm["ramp_s"]
    tau = t - prm["start_s"]
    phase = np.mod(tau, on + prm["off_s"])
    w = np.where(phase < on, 1.0, 0.0)
    if ramp > 0:
        rise = phase < ramp
        w = np.where(rise, 0.5 * (1.0 - np.cos(np.pi * phase / ramp)), w)
        fall = (phase >= on) & (phase < on + ramp)
        w = np.where(fall, 0.5 * (1.0 + np.cos(np.pi * (phase - on) / ramp)), w)
    return np.where(tau < 0, 0.0, w)


def _weight_external(sc: Scenario, t: np.ndarray) -> ExternalInput:
    prm = sc.parameters
    w = _weight_window(prm, t)
    m = prm["mass_kg"] * w
    return ExternalInput(m * prm["g_m_s2"], added_mass_kg=m if prm["inertial"] else None)


def _contact_external(sc: Scenario, t: np.ndarray) -> ExternalInput:
    key = ("contact", t.shape[0])
    ext = sc._cache.get(key)
    if ext is None:
        prm = sc.parameters
        ext = sc._cache[key] = ExternalInput(
            _zeros(sc, t.shape[0]), contact=Contact(prm["k_n_per_m"], prm["d_n_s_per_m"], prm["x_e_m"])
        )
    return ext


def _stop_external(sc: Scenario, t: np.ndarray) -> ExternalInput:
    key = ("stop", t.shape[0])
    ext = sc._cache.get(key)
    if ext is None:
        prm = sc.parameters
        ext = sc._cache[key] = ExternalInput(
            _zeros(sc, t.shape[0]),
            contact=Contact(prm["k_n_per_m"], prm["d_n_s_per_m"], prm["x_stop_m"], side=prm["side"]),
        )
    return ext


def _static_pull_n(profile: Profile, x_m: float, current_a: float) -> float:
    """The plant's static magnetic pull at small signal, no saturation (N, toward x = 0)."""
    me = profile.mechanics
    return 0.5 * me.alpha * abs(float(profile.dinductance_dx_h_per_m(x_m))) * current_a * current_a


def stop_side(profile: Profile, x_m: float, current_a: float) -> str:
    """Which side a ``stop`` object must be on to hold the mover at ``x_m`` with DC ``current_a``.

    ``"below"`` where the pull exceeds the spring's push ``k*(x0 - x)`` (the mover would close
    further), else ``"above"``. From the profile's closed forms (no saturation, no friction): near
    the balance the press is small and static friction (a few mN) may keep the mover off the stop;
    :func:`stop_hold_current_a` gives a current with a stated press instead.
    """
    me = profile.mechanics
    spring = me.spring_k_n_per_m * (me.x0_m - x_m)
    return "below" if _static_pull_n(profile, x_m, current_a) > spring else "above"


def stop_hold_current_a(profile: Profile, x_m: float, side: str, press_n: float) -> float:
    """DC current at which the mover presses a ``stop`` at ``x_m`` with ``press_n`` (N, >= 0).

    ``below``: pull = spring + press; ``above``: pull = spring - press (0 A where the spring alone
    presses harder than ``press_n``: any smaller current then holds too). Closed forms, no
    saturation: at the DS-05A's currents saturation lowers the pull by < 1 %.
    """
    if side not in CONTACT_SIDES:
        raise ScenarioError(f"side must be one of {CONTACT_SIDES}, got {side!r}")
    if not (math.isfinite(press_n) and press_n >= 0):
        raise ScenarioError(f"press_n must be finite and >= 0, got {press_n!r}")
    me = profile.mechanics
    if not me.stroke_min_m <= x_m <= me.stroke_max_m:
        raise ScenarioError(f"x_m must lie in the stroke [{me.stroke_min_m}, {me.stroke_max_m}] m, got {x_m!r}")
    need = me.spring_k_n_per_m * (me.x0_m - x_m) + (press_n if side == "below" else -press_n)
    return math.sqrt(max(need, 0.0) / _static_pull_n(profile, x_m, 1.0))


def _shaker_external(sc: Scenario, t: np.ndarray) -> ExternalInput:
    prm = sc.parameters
    x = prm["center_m"] + prm["amplitude_m"] * np.sin(2.0 * np.pi * prm["frequency_hz"] * t)
    return ExternalInput(_zeros(sc, t.shape[0]), x_prescribed_m=x)


def _push_schedule(sc: Scenario, horizon_s: float) -> np.ndarray:
    """Pulses (start_s, duration_s, force_n) up to ``horizon_s``, drawn lazily from the seed.

    The schedule only ever grows, continuing the same random stream, so any call pattern yields
    the same pulses.
    """
    cache = sc._cache
    if "push_rng" not in cache:
        cache["push_rng"] = np.random.default_rng(int(sc.parameters["seed"]))
        cache["push_pulses"] = np.zeros((0, 3))
        cache["push_next_s"] = float(sc.parameters["start_s"])
    prm = sc.parameters
    rows = []
    t_next = cache["push_next_s"]
    rng = cache["push_rng"]
    while t_next <= horizon_s:
        dur = rng.uniform(prm["duration_min_s"], prm["duration_max_s"])
        amp = rng.uniform(prm["force_min_n"], prm["force_max_n"])
        gap = rng.uniform(prm["gap_min_s"], prm["gap_max_s"])
        rows.append((t_next, dur, amp))
        t_next += dur + gap
    if rows:
        cache["push_pulses"] = np.vstack((cache["push_pulses"], np.array(rows)))
        cache["push_next_s"] = t_next
    return cache["push_pulses"]


def _push_external(sc: Scenario, t: np.ndarray) -> ExternalInput:
    f = np.zeros(t.shape[0])
    if t.shape[0] == 0:
        return ExternalInput(f)
    pulses = _push_schedule(sc, float(t.max()))
    t_lo = float(t.min())
    for start, dur, amp in pulses[(pulses[:, 0] + pulses[:, 1] >= t_lo) & (pulses[:, 0] <= t.max())]:
        inside = (t >= start) & (t <= start + dur)
        f[inside] += amp * np.sin(np.pi * (t[inside] - start) / dur) ** 2
    return ExternalInput(f)


#: Samples of the ``ou`` grid drawn at a time: fixed, so the path does not depend on how the
#: hardware slices time into calls.
_OU_BLOCK = 4096


def _ou_path(sc: Scenario, horizon_s: float) -> np.ndarray:
    """The OU force on the grid ``start_s + k*dt_s`` up to ``horizon_s`` (grows lazily, never changes)."""
    cache = sc._cache
    prm = sc.parameters
    if "ou_rng" not in cache:
        cache["ou_rng"] = np.random.default_rng(int(prm["seed"]))
        cache["ou_f"] = np.zeros(1)  # f(start_s) = 0: the first tau is a ramp-in
    dt = prm["dt_s"]
    a = math.exp(-dt / prm["tau_s"])
    b = prm["sigma_n"] * math.sqrt(1.0 - a * a)  # exact discretisation: stationary std sigma_n
    f = cache["ou_f"]
    need = int(math.ceil((horizon_s - prm["start_s"]) / dt)) + 2
    while f.size < need:
        w = cache["ou_rng"].standard_normal(_OU_BLOCK) * b
        block = np.empty(_OU_BLOCK)
        last = f[-1]
        for j in range(_OU_BLOCK):  # a first-order recursion: no vector form without scipy
            last = a * last + w[j]
            block[j] = last
        f = np.concatenate((f, block))
    cache["ou_f"] = f
    return f


def _ou_external(sc: Scenario, t: np.ndarray) -> ExternalInput:
    if t.shape[0] == 0:
        return ExternalInput(np.zeros(0))
    prm = sc.parameters
    f = _ou_path(sc, float(t.max()))
    # Linear interpolation by index (the grid is uniform): O(len(t)), whatever the path's length.
    u = np.maximum(t - prm["start_s"], 0.0) / prm["dt_s"]
    k = np.minimum(u.astype(np.int64), f.size - 2)
    frac = u - k
    out = f[k] * (1.0 - frac) + f[k + 1] * frac
    return ExternalInput(np.where(t < prm["start_s"], 0.0, out))


#: The intended trajectories of the ``hand`` kind.
HAND_TRAJECTORIES = ("sine", "step", "press")

# Far anchor of the hand's spring (see the module docstring): beyond the stroke by ~20 times its
# length, so the one-sided contact law is linear at any speed a mover reaches, and small enough that
# the two cancelling forces (~10 N for K_h = 100 N/m) keep ~1e-15 N of float64 resolution.
_HAND_ANCHOR_M = 0.1


def _raised_edge(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """0..1 raised-cosine edge of u in [0, 1] (clipped) and its derivative d/du."""
    uc = np.clip(u, 0.0, 1.0)
    inside = (u > 0.0) & (u < 1.0)
    return 0.5 * (1.0 - np.cos(np.pi * uc)), np.where(inside, 0.5 * np.pi * np.sin(np.pi * uc), 0.0)


def hand_target(parameters: Mapping[str, Any], t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ``hand`` kind's intended gap x_d(t) (m) and its rate v_d(t) (m/s) at times ``t_s`` (s)."""
    prm = parameters
    t = np.asarray(t_s, dtype=np.float64)
    c, a, traj = prm["center_m"], prm["amplitude_m"], prm["trajectory"]
    if traj == "sine":
        w = 2.0 * np.pi * prm["frequency_hz"]
        wt = w * t  # once for both (the same values, one array operation fewer per block)
        return c + a * np.sin(wt), a * w * np.cos(wt)
    ramp = prm["ramp_s"]
    if traj == "step":
        # Level +1 for the first half period, -1 for the second; each edge starts at the half period.
        half = 0.5 / prm["frequency_hz"]
        n = np.floor(t / half)
        tau = t - n * half
        level_from = np.where(np.mod(n, 2) == 0, -1.0, 1.0)  # the level before this edge
        if ramp > 0:
            e, de = _raised_edge(tau / ramp)
            de = de / ramp
        else:
            e, de = np.ones_like(t), np.zeros_like(t)
        # Before t = 0 there is no earlier half period: start on the first level, not on an edge.
        e = np.where(t < half, 1.0, e)
        de = np.where(t < half, 0.0, de)
        level = level_from + (-2.0 * level_from) * e
        return c + a * level, a * (-2.0 * level_from) * de
    # press: down over ramp_s from each cycle start, held, up over ramp_s at the end of hold_s.
    period = prm["hold_s"] + prm["release_s"]
    tau = t - prm["start_s"]
    phase = np.mod(tau, period)
    if ramp > 0:
        down, ddown = _raised_edge(phase / ramp)
        up, dup = _raised_edge((phase - prm["hold_s"]) / ramp)
        depth = np.where(tau < 0, 0.0, down - up)
        rate = np.where(tau < 0, 0.0, (ddown - dup) / ramp)
    else:
        depth = np.where((tau >= 0) & (phase < prm["hold_s"]), 1.0, 0.0)
        rate = np.zeros_like(t)
    return c - a * depth, -a * rate


def _hand_external(sc: Scenario, t: np.ndarray) -> ExternalInput:
    prm = sc.parameters
    x_d, v_d = hand_target(prm, t)
    k_h, d_h = prm["k_n_per_m"], prm["d_n_s_per_m"]
    f = k_h * (_HAND_ANCHOR_M - x_d) - d_h * v_d
    mass = sc._cache.get(("hand_mass", t.shape[0]))
    if mass is None and prm["mass_kg"] > 0:
        mass = np.full(t.shape[0], prm["mass_kg"])
        mass.flags.writeable = False
        sc._cache[("hand_mass", t.shape[0])] = mass
    contact = sc._cache.get("hand_contact")
    if contact is None:  # one (immutable) object for every call: its checks run once
        contact = sc._cache["hand_contact"] = Contact(k_h, d_h, _HAND_ANCHOR_M)
    return ExternalInput(f, contact=contact, added_mass_kg=mass)


def _require(prm: Mapping[str, Any], cond: bool, key: str, text: str) -> None:
    if not cond:
        raise ScenarioError(f"parameter {key} must be {text}, got {prm[key]!r}")


def _check_none(prm: Mapping[str, Any]) -> None:
    return None


def _check_sine(prm: Mapping[str, Any]) -> None:
    _require(prm, prm["frequency_hz"] > 0, "frequency_hz", "> 0")


def _check_weight(prm: Mapping[str, Any]) -> None:
    _require(prm, prm["mass_kg"] >= 0, "mass_kg", ">= 0")
    _require(prm, prm["on_s"] > 0, "on_s", "> 0")
    _require(prm, prm["off_s"] > 0, "off_s", "> 0")
    _require(prm, 0 <= prm["ramp_s"] <= min(prm["on_s"], prm["off_s"]), "ramp_s", "in [0, min(on_s, off_s)]")


def _check_contact(prm: Mapping[str, Any]) -> None:
    _check_sine(prm)
    _require(prm, prm["k_n_per_m"] >= 0, "k_n_per_m", ">= 0")
    _require(prm, prm["d_n_s_per_m"] >= 0, "d_n_s_per_m", ">= 0")


def _check_stop(prm: Mapping[str, Any]) -> None:
    _require(prm, prm["side"] in CONTACT_SIDES, "side", f"one of {CONTACT_SIDES}")
    _require(prm, prm["k_n_per_m"] > 0, "k_n_per_m", "> 0")
    _require(prm, prm["d_n_s_per_m"] >= 0, "d_n_s_per_m", ">= 0")


def _check_shaker(prm: Mapping[str, Any]) -> None:
    _check_sine(prm)
    _require(prm, prm["amplitude_m"] >= 0, "amplitude_m", ">= 0")


def _check_push(prm: Mapping[str, Any]) -> None:
    for lo, hi in (("force_min_n", "force_max_n"), ("duration_min_s", "duration_max_s"), ("gap_min_s", "gap_max_s")):
        _require(prm, prm[lo] >= 0, lo, ">= 0")
        _require(prm, prm[hi] >= prm[lo], hi, f">= {lo}")
    _require(prm, prm["duration_min_s"] > 0, "duration_min_s", "> 0")
    _require(prm, prm["duration_min_s"] + prm["gap_min_s"] > 0, "gap_min_s", "> 0 or duration_min_s > 0")


def _check_ou(prm: Mapping[str, Any]) -> None:
    _require(prm, prm["sigma_n"] >= 0, "sigma_n", ">= 0")
    _require(prm, prm["tau_s"] > 0, "tau_s", "> 0")
    _require(prm, 0 < prm["dt_s"] <= prm["tau_s"], "dt_s", "in (0, tau_s]")
    _require(prm, prm["start_s"] >= 0, "start_s", ">= 0")


def _check_hand(prm: Mapping[str, Any]) -> None:
    _require(prm, prm["trajectory"] in HAND_TRAJECTORIES, "trajectory", f"one of {HAND_TRAJECTORIES}")
    for key in ("mass_kg", "k_n_per_m", "d_n_s_per_m", "amplitude_m", "ramp_s"):
        _require(prm, prm[key] >= 0, key, ">= 0")
    _check_sine(prm)
    _require(prm, prm["hold_s"] > 0, "hold_s", "> 0")
    _require(prm, prm["release_s"] > 0, "release_s", "> 0")
    _require(
        prm,
        prm["ramp_s"] <= min(prm["hold_s"], prm["release_s"], 0.5 / prm["frequency_hz"]),
        "ramp_s",
        "<= min(hold_s, release_s, half the step period)",
    )


_SINE = {"frequency_hz": 1.0, "amplitude_a": 0.02, "amplitude_v": 0.4, "phase_rad": 0.0}

#: The built-in scenario kinds.
KINDS: Mapping[str, _Kind] = MappingProxyType(
    {
        "free": _Kind({}, 10.0, _free_external, None, _check_none),
        "weight": _Kind(
            {
                "mass_kg": 4.00e-3,
                "g_m_s2": STANDARD_GRAVITY_M_S2,
                "start_s": 1.0,
                "on_s": 2.0,
                "off_s": 2.0,
                "ramp_s": 0.01,
                "inertial": True,
            },
            20.0,
            _weight_external,
            None,
            _check_weight,
        ),
        "stop": _Kind(
            {"x_stop_m": 2.0e-3, "side": "below", "k_n_per_m": 1.0e5, "d_n_s_per_m": 30.0},
            10.0,
            _stop_external,
            None,
            _check_stop,
            lambda prm: prm["x_stop_m"],
        ),
        "contact": _Kind(
            {
                "x_e_m": 2.0e-3,
                "k_n_per_m": 1000.0,
                "d_n_s_per_m": 0.1,
                **_SINE,
                "amplitude_a": 0.01,
                "amplitude_v": 0.2,
            },
            10.0,
            _contact_external,
            _sine_offset,
            _check_contact,
        ),
        "modulated": _Kind(dict(_SINE), 10.0, _free_external, _sine_offset, _check_sine),
        "shaker": _Kind(
            {"center_m": 2.5e-3, "amplitude_m": 0.5e-3, "frequency_hz": 5.0},
            5.0,
            _shaker_external,
            None,
            _check_shaker,
            lambda prm: prm["center_m"],
        ),
        "push": _Kind(
            {
                "seed": 0,
                "start_s": 0.5,
                "force_min_n": 0.010,
                "force_max_n": 0.040,
                "duration_min_s": 0.15,
                "duration_max_s": 0.6,
                "gap_min_s": 0.3,
                "gap_max_s": 1.5,
            },
            30.0,
            _push_external,
            None,
            _check_push,
        ),
        "ou": _Kind(
            {"seed": 0, "sigma_n": 0.030, "tau_s": 0.2, "start_s": 0.5, "dt_s": 1e-4},
            30.0,
            _ou_external,
            None,
            _check_ou,
        ),
        "hand": _Kind(
            {
                "trajectory": "sine",
                "center_m": 2.5e-3,
                "amplitude_m": 1.0e-3,
                "frequency_hz": 1.0,
                "ramp_s": 0.02,
                "start_s": 1.0,
                "hold_s": 3.0,
                "release_s": 2.0,
                "mass_kg": 5.0e-3,
                "k_n_per_m": 100.0,
                "d_n_s_per_m": 1.0,
            },
            10.0,
            _hand_external,
            None,
            _check_hand,
            lambda prm: prm["center_m"],
        ),
    }
)


# ------------------------------------------------------------------------------------- loading
def _coerce(key: str, value: Any, default: Any, where: str) -> Any:
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ScenarioError(f"{where}: parameter {key} must be true/false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{where}: parameter {key} must be an integer, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ScenarioError(f"{where}: parameter {key} must be a finite number, got {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ScenarioError(f"{where}: parameter {key} must be a string, got {value!r}")
        return value
    raise ScenarioError(f"{where}: parameter {key} has unsupported value {value!r}")  # pragma: no cover


def _build(
    name: str,
    kind: str,
    description: str,
    params: dict,
    duration_s: Any,
    x_init_m: Any,
    drive: dict,
    overrides: Mapping[str, Any],
    where: str,
) -> Scenario:
    if kind not in KINDS:
        raise ScenarioError(f"{where}: unknown kind {kind!r}; kinds: {sorted(KINDS)}")
    spec = KINDS[kind]
    drive_fields = {f.name: f.default for f in dataclasses.fields(DriveSuggestion)}
    merged = dict(spec.defaults)
    for source, table in (("file", params), ("override", overrides)):
        for key, value in table.items():
            if source == "override" and key in ("duration_s", "x_init_m"):
                continue
            if source == "override" and key in drive_fields:
                drive = {**drive, key: value}
                continue
            if key not in spec.defaults:
                allowed = sorted(spec.defaults) + (
                    ["duration_s", "x_init_m", *drive_fields] if source == "override" else []
                )
                raise ScenarioError(f"{where}: unknown parameter {key!r} for kind {kind!r}; allowed: {allowed}")
            merged[key] = _coerce(key, value, spec.defaults[key], where)
    try:
        spec.check(merged)
    except ScenarioError as err:
        raise ScenarioError(f"{where}: {err}") from None
    if "duration_s" in overrides:
        duration_s = overrides["duration_s"]
    if duration_s is None:
        duration_s = spec.duration_s
    if isinstance(duration_s, bool) or not isinstance(duration_s, (int, float)) or not duration_s > 0:
        raise ScenarioError(f"{where}: duration_s must be a number > 0, got {duration_s!r}")
    if "x_init_m" in overrides:
        x_init_m = overrides["x_init_m"]
    elif x_init_m is None:
        x_init_m = spec.x_init(merged)
    if x_init_m is not None and (
        isinstance(x_init_m, bool) or not isinstance(x_init_m, (int, float)) or not math.isfinite(x_init_m)
    ):
        raise ScenarioError(f"{where}: x_init_m must be a finite number (m), got {x_init_m!r}")
    unknown = sorted(set(drive) - set(drive_fields))
    if unknown:
        raise ScenarioError(f"{where}: unknown [drive] key(s) {unknown}; allowed: {sorted(drive_fields)}")
    dvals = {}
    for key, default in drive_fields.items():
        dvals[key] = _coerce(key, drive.get(key, default), default, where)
    try:
        dvals["mode"] = _mode_name(dvals["mode"])
    except ScenarioError as err:
        raise ScenarioError(f"{where}: {err}") from None
    if not dvals["exc_frequency_hz"] > 0 or not dvals["exc_amplitude_v"] >= 0:
        raise ScenarioError(
            f"{where}: drive needs exc_frequency_hz > 0 and exc_amplitude_v >= 0, got "
            f"{dvals['exc_frequency_hz']!r}, {dvals['exc_amplitude_v']!r}"
        )
    return Scenario(
        name=name,
        kind=kind,
        duration_s=float(duration_s),
        x_init_m=None if x_init_m is None else float(x_init_m),
        parameters=MappingProxyType(merged),
        drive=DriveSuggestion(**dvals),
        description=description,
    )


def available_scenarios() -> list[str]:
    """Names :func:`load_scenario` accepts: the shipped TOML files and the built-in kinds."""
    root = resources.files("solenoid_sim") / "scenarios"
    files = {p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml")}
    return sorted(files | set(KINDS))


def load_scenario(name_or_path: str | Path, **overrides: Any) -> Scenario:
    """Load a scenario by name (``scenarios/<name>.toml``, else a built-in kind) or TOML path.

    Parameters
    ----------
    name_or_path : str or Path
        ``"free"``, ``"weight"``, ``"contact"``, ``"modulated"``, ``"shaker"``, ``"push"`` (see
        :func:`available_scenarios`) or the path of a TOML file::

            name = "slow_weight"      # optional, default: the file name
            kind = "weight"
            description = "..."       # optional
            duration_s = 30.0         # optional, default per kind
            x_init_m = 3.0e-3         # optional
            [parameters]              # any of the kind's parameters
            on_s = 5.0
            [drive]                   # optional DriveSuggestion fields
            mode = "current"
            current_setpoint_a = 0.1
    **overrides
        Parameter values (e.g. ``frequency_hz=10``), ``duration_s``, ``x_init_m`` or drive fields.

    Raises
    ------
    ScenarioError
        Unknown name/kind/parameter, bad TOML, wrong type or out-of-range value.
    """
    path: Path | None = None
    s = str(name_or_path)
    if isinstance(name_or_path, Path) or s.endswith(".toml") or "/" in s:
        path = Path(name_or_path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as err:
            raise ScenarioError(f"cannot read scenario {path}: {err}") from err
        where, default_name = str(path), path.stem
    else:
        res = resources.files("solenoid_sim") / "scenarios" / f"{s}.toml"
        if res.is_file():
            text, where, default_name = res.read_text(encoding="utf-8"), f"scenario {s}", s
        elif s in KINDS:
            return _build(s, s, "", {}, None, None, {}, overrides, f"scenario {s}")
        else:
            raise ScenarioError(f"unknown scenario {s!r}; available: {available_scenarios()}")
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{where}: not valid TOML: {err}") from err
    top = {"name", "kind", "description", "duration_s", "x_init_m", "parameters", "drive"}
    unknown = sorted(set(doc) - top)
    if unknown:
        raise ScenarioError(f"{where}: unknown top-level key(s) {unknown}; allowed: {sorted(top)}")
    if "kind" not in doc:
        raise ScenarioError(f"{where}: missing 'kind' (one of {sorted(KINDS)})")
    for table in ("parameters", "drive"):
        if not isinstance(doc.get(table, {}), dict):
            raise ScenarioError(f"{where}: [{table}] must be a table")
    return _build(
        str(doc.get("name", default_name)),
        str(doc["kind"]),
        str(doc.get("description", "")),
        doc.get("parameters", {}),
        doc.get("duration_s"),
        doc.get("x_init_m"),
        doc.get("drive", {}),
        overrides,
        where,
    )
