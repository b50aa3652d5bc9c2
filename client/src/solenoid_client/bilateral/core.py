"""The bilateral controller's pure core: the control law, the actuator bounds, the safe-state machine.

No I/O, no clock, no numpy: every method takes the time it runs at, so the whole controller is
tested with synthetic states (``tests/bilateral``). :mod:`solenoid_client.bilateral.runtime` feeds
it STATE samples from :mod:`solenoid_client` and sends what it returns.

The law (4-channel, acceleration-based, after Ohnishi's group: Iida & Ohnishi 2004; Katsura,
Matsumoto & Ohnishi 2007)
--------------------------------------------------------------------------------------------------
Each mover obeys the paper's Eq. 4 with the gap x (0 = closed) and F_ext positive toward x = 0::

    m x'' = k (x0 - x) - F_mag - F_ext - c x'                                  (1)

The actuator is F_mag >= 0 (a solenoid only pulls toward x = 0). With the nominal m_n, k_n, x0_n
of the board's calibration, commanding::

    F_mag = k_n (x0_n - x) - beta F^_ext - m_n a_ref                           (2)

where F^_ext is the service's estimate of the external force (its observer is a reaction-force
observer: it explains the measured motion by the modelled magnet and spring, and what is left is
F^_ext, model errors of the magnet included), gives, for beta = 1, ``m x'' = m_n a_ref + (F^_ext -
F_ext) + (model error)``: the disturbance-observer structure, which turns each mover into a mass
that follows an acceleration reference. The cancellation is split into the two modes (Eq. 2')::

    beta F^_ext  ->  beta_c (F^_m + F^_s) / 2  +-  beta_d (F^_m - F^_s) / 2             (2')

The external forces are set apart by the Hadamard transform too (x_diff = x_m - x_s, F_sum =
F_m + F_s, both goals are zero)::

    a_diff = -K_p x_diff - K_v x_diff'                     position: x_m -> x_s  (3)
    a_com  = -K_f F^_sum / m_n - D_c (x_m' + x_s')        force: F_m + F_s -> 0 (4)
    a_ref,m = (a_com + a_diff) / 2,   a_ref,s = (a_com - a_diff) / 2             (5)

(m_n in (4) is the mean of the two boards' nominal masses.) Each board's command beyond its
spring, ``-(compensation) - m_n a_ref``, then passes a two-pole low-pass at ``command_lp_hz``
(Eq. 6) before the actuator bounds.

Tuning (issue 13; the defaults of :class:`Gains`)
-------------------------------------------------
- beta_d = 1. In a steady contact every board holds ``F_i = comp_i + m a_ref,i``, so the
  differential force that is *not* cancelled, ``(1 - beta_d)(F_m - F_s)``, must be held by the
  position loop, whose stiffness is m_n K_p (12 N/m at the earlier 8 Hz): with the earlier beta =
  0.5 the hand's 30 mN on the wall would leave 0.27 mm between the movers (the operator feels
  3 mN and the slave barely touches), and in free air the uncancelled half of the hand's force
  left ~75 um of tracking error at 1 Hz. With beta_d = 1 only estimation errors reach the
  position loop: a static difference of Delta F between the two boards' force errors costs
  Delta F / (m_n K_p), 53 um per mN at 10 Hz.
- K_f = beta_c + beta_d (1 with beta_c = 0). Then a board's command holds no share of its own
  F^_ext (the coefficients -(beta_c + beta_d)/2 + K_f/2 vanish) and gets the other board's
  F^_ext in full: force reflection. A slave's own delayed F^_ext on a stiff wall is a delayed
  positive feedback of K_e, the instability that had made the earlier beta < 1 necessary.
- Eq. 6 at 40 Hz. On the 2000 N/m wall the slave is a lightly damped resonance at 103 Hz
  (zeta 0.016); the loop's delay (the state's age, the command path and the force estimate's own
  ~5 ms lag: 5-15 ms together) turns any feedback there into a random phase, and without the
  low-pass the wall loop is unstable in bands of delay (5-7 ms and above 13 ms on the model
  below). With it, the model is stable on the wall for 1-20 ms.
- 10 Hz, zeta 0.7 for the position mode; D_c = 10 /s. On the model, 1 mm at 1 Hz then tracks to
  7-14 um RMS for 4-8 ms of delay (8 Hz: 10-21 um), and the free and soft cases stay stable up to
  ~18 and ~10 ms.

``tests/bilateral`` checks the default gains on a linearised two-mass model with the operator's
hand on the master and free air, the soft object or the wall on the slave (its observer sees the
magnet's force error, as the service's does): stable for 1-10 ms from the instant a state
describes to its command acting, a 2 or 5 ms lag of F^_ext and a +-10 % error of the magnet's
force.

On the live pipeline (issue 13, sim -> udp_multicast -> service -> Zenoh -> controller, separate
processes; ``solenoid_bench.bilateral``) the controller's own stage, state arrival -> both
commands handed to Zenoh, is ~1 ms p50 (Python, the lock, two puts). The bench row reports
the other stages and marks a run invalid when the simulator does not keep real time.

Actuator bounds and saturation
------------------------------
At a gap x the magnet can pull ``0 <= F_mag <= F_max(x) = (alpha/2) |dL/dx(x)| I_max^2`` (the
paper's Eq. 21; dL/dx from the board's quadratic x(L) calibration; I_max the smaller of the board's
and the service's current limit; never above the service's force limit). Against the spring that
is a net force toward x = 0 between ``-k (x0 - x)`` and ``F_max(x) - k (x0 - x)``. The law's F_mag
of (2) is clipped to [0, F_max(x)]; the law has no integrator, so clipping winds nothing up, and
the loop goes on; every clipped cycle is counted, per board, in the telemetry (``saturated``,
the requested and the sent force).

The current's step limit
------------------------
Each command is one step of the board's DC drive, and a demodulation window that holds a step of
the drive is LOW_CARRIER (its fit residual is the step, not noise: PROTOCOL.md section 6). Live
(issue 13) the loop's start from off asked ~85 mA at once and the slave's spring-and-position
demand kept changing by several mA per command: every window for ~5 ms after each step was
LOW_CARRIER, the third in a row tripped the loop, and the drive's fall to zero was another step.
On the simulated board a step of 1 mA per 1 ms command is estimated in every window, 10 mA every
5 ms is not (``tests/service_core/test_setpoint_steps_carrier.py``). So each command moves the
coil current (Eq. 21 inverted at the state's gap, ``I = sqrt(2 F / (alpha |dL/dx|))``) by at most
``Gains.current_step_a`` (1 mA) from the previous command's, zero after ``off``: the start ramps
up in ~0.1 s (inside the settle period's scale) and a 1 Hz, 1 mm tracking needs ~0.2 mA per
command. Commands so limited are counted in the telemetry (``step_limited``). It is a per-command
limit, 1 A/s at the estimate rate: a faster demand (a force sine of more than ~1 A/s of current,
e.g. 8 mA at 20 Hz) is followed with a lag.

The safe-state machine and its deadline bound
---------------------------------------------
Modes: ``starting`` (not yet both boards seen valid and fresh), ``active``, ``safe`` (both drives
off; a reason says why). A step of the law runs when both boards have delivered a new state since
the last step (1 kHz: the estimate rate), using the newest of each. The rules, with the defaults of
:class:`SafetyConfig`:

- *missing*: no state from a board for ``max_gap_s`` (10 ms, 10 estimate periods). Checked by
  :meth:`BilateralCore.poll`, which the runtime calls every ``poll_period_s`` (1 ms) and on every
  arrival: the trip happens at most ``max_gap_s + poll_period_s`` after the last state arrived.
- *late*: a state whose physical instant (``t_ns``) is more than ``max_age_s`` (30 ms) before its
  arrival (host clocks are CLOCK_REALTIME, DESIGN.md): trips on that arrival.
- *invalid*: ``max_invalid`` (3) consecutive states of a board that are not VALID or carry a
  non-finite position, velocity or force: trips on the third, 3 estimate periods after the first;
  until then the law holds the last command (it never acts on an invalid number).
- *offline*: the board's liveliness token went (the client's ``on_board``): trips at once.
- *service gone*: its tokens go within milliseconds of a dead process (the client's README), and
  its states stop: whichever comes first of *offline* and *missing*.

On a trip the core returns ``off`` for both boards at once (fire-and-forget puts), and again every
``off_period_s`` (0.1 s) while safe. The telemetry's ``reason`` is the trip's cause, kept while
safe (what follows a trip, such as the LOW_CARRIER windows of the drives' ramp to zero, restarts
the settle period without replacing it), and each trip is logged once. Bound from the last good
state to the controller in ``safe``: ``max_gap_s + poll_period_s`` = 11 ms (plus the runtime's
scheduling jitter). Bound to zero drive at the boards with the service alive: that + one put
through Zenoh and the service (< 2 ms on loopback) + the board's 10 ms drive ramp (PROTOCOL.md
section 4.6), ~23 ms. With the service
gone no command can reach the boards, and the board's command watchdog drops the drive:
``board_watchdog_ms + ramp`` (0.51 s with the service's defaults) after the service's last
keep-alive (PROTOCOL.md section 4.6).

Recovery: only when told (:meth:`BilateralCore.rearm`) or, if ``settle_s`` > 0 (default 1.0 s),
once both boards have been online with fresh, valid states for ``settle_s`` without a break. The
same settle period guards the first start. ``settle_s = 0`` means: only when told.
"""

from __future__ import annotations

import logging
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from solenoid_protocol.payloads import State, StateFlags

from ..errors import ClientConfigError

log = logging.getLogger("solenoid_bilateral")

__all__ = [
    "ROLES",
    "Gains",
    "SafetyConfig",
    "ActuatorModel",
    "Command",
    "StepResult",
    "BilateralCore",
    "load_gains_file",
    "modal_accelerations",
    "modal_compensation",
    "CommandFilter",
]

ROLES = ("master", "slave")

MODE_STARTING, MODE_ACTIVE, MODE_SAFE = "starting", "active", "safe"


def _finite_number(where: str, name: str, value: Any, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ClientConfigError(f"{where}: {name} must be a finite number, got {value!r}")
    if positive and not value > 0:
        raise ClientConfigError(f"{where}: {name} must be > 0, got {value!r}")
    if nonneg and not value >= 0:
        raise ClientConfigError(f"{where}: {name} must be >= 0, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class Gains:
    """Gains of the law (module docstring, Eqs. 2-5).

    Attributes
    ----------
    kp_1_s2 : float
        K_p, position gain of the differential mode (1/s^2): sqrt(K_p) is its natural frequency.
    kv_1_s : float
        K_v, velocity gain of the differential mode (1/s).
    kf : float
        K_f, force gain of the common mode (dimensionless): the operator moves 2 m_n / K_f.
    dc_1_s : float
        D_c, velocity damping of the common mode (1/s).
    dob : float
        beta_c, the share of the *common* part of the estimated external forces,
        (F^_m + F^_s) / 2, that the disturbance compensation cancels (Eq. 2'; 0..1).
    dob_diff : float
        beta_d, the share of the *differential* part, (F^_m - F^_s) / 2, it cancels (0..1). What
        is not cancelled there acts on the position loop, whose stiffness is only m_n K_p
        (19 N/m at the defaults): with beta_d = 0.5, 30 mN of contact force left 0.27 mm between
        the movers (module docstring, "Tuning"). Hence 1.
    command_lp_hz : float
        Corner of the two-pole low-pass on each board's commanded force beyond its spring
        (Eq. 6; 0: none). It keeps the loop's gain small at the wall's contact resonance
        (sqrt(2000 N/m / 4.8 g) = 103 Hz), where the loop's 5-15 ms of delay turn any feedback
        into a random phase.
    current_step_a : float
        Largest change of each board's coil current from one command to the next (A; 0: none),
        from the current of the previous command (zero after ``off``): module docstring, "The
        current's step limit". Per command, not per second: each command is one step of the
        board's DC drive, whatever time passed since the previous one.
    """

    kp_1_s2: float = (2 * math.pi * 10.0) ** 2  # 10 Hz position bandwidth
    kv_1_s: float = 2 * 0.7 * 2 * math.pi * 10.0  # damping ratio 0.7
    kf: float = 1.0
    dc_1_s: float = 10.0
    dob: float = 0.0
    dob_diff: float = 1.0
    command_lp_hz: float = 40.0
    current_step_a: float = 1e-3

    def __post_init__(self) -> None:
        for f in fields(self):
            _finite_number("gains", f.name, getattr(self, f.name), nonneg=True)


@dataclass(frozen=True)
class SafetyConfig:
    """Deadlines of the safe-state machine (module docstring)."""

    max_gap_s: float = 0.010
    max_age_s: float = 0.030
    max_invalid: int = 3
    poll_period_s: float = 0.001
    off_period_s: float = 0.1
    settle_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("max_gap_s", "max_age_s", "poll_period_s", "off_period_s"):
            _finite_number("safety", name, getattr(self, name), positive=True)
        _finite_number("safety", "settle_s", self.settle_s, nonneg=True)
        if isinstance(self.max_invalid, bool) or not isinstance(self.max_invalid, int) or self.max_invalid < 1:
            raise ClientConfigError(f"safety: max_invalid must be an integer >= 1, got {self.max_invalid!r}")

    @property
    def trip_bound_s(self) -> float:
        """Longest time from a board's last state to the controller in ``safe`` (missing rule)."""
        return self.max_gap_s + self.poll_period_s


def load_gains_file(path: str | Path) -> tuple[Gains, SafetyConfig]:
    """Read a gains file: TOML with optional ``[gains]`` and ``[safety]`` tables (field names as in
    :class:`Gains` and :class:`SafetyConfig`, units in the names). Unknown keys are refused."""
    try:
        doc = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as err:
        raise ClientConfigError(f"cannot read gains file {path}: {err}") from err
    except tomllib.TOMLDecodeError as err:
        raise ClientConfigError(f"gains file {path}: not valid TOML: {err}") from err
    unknown = sorted(set(doc) - {"gains", "safety"})
    if unknown:
        raise ClientConfigError(f"gains file {path}: unknown table(s) {unknown}; allowed: ['gains', 'safety']")
    out: list[Any] = []
    for table, cls in (("gains", Gains), ("safety", SafetyConfig)):
        values = doc.get(table, {})
        if not isinstance(values, dict):
            raise ClientConfigError(f"gains file {path}: [{table}] must be a table")
        allowed = {f.name for f in fields(cls)}
        bad = sorted(set(values) - allowed)
        if bad:
            raise ClientConfigError(f"gains file {path}: unknown key(s) {bad} in [{table}]; allowed: {sorted(allowed)}")
        out.append(cls(**values))
    return out[0], out[1]


@dataclass(frozen=True)
class ActuatorModel:
    """What the controller knows of one board, from its calibration (INFO page 2) and the limits.

    ``x(L) = cal_a*L^2 + cal_b*L + cal_c`` (m, H) on its lower branch over the stroke; the magnetic
    force ``F_mag = (alpha/2) |dL/dx| I^2`` (paper Eq. 21).
    """

    mass_kg: float
    spring_k_n_per_m: float
    x0_m: float
    alpha: float
    cal_a_m_per_h2: float
    cal_b_m_per_h: float
    cal_c_m: float
    stroke_min_m: float
    stroke_max_m: float
    current_max_a: float
    force_max_n: float

    def __post_init__(self) -> None:
        for f in fields(self):
            _finite_number("actuator", f.name, getattr(self, f.name))
        for name in ("mass_kg", "alpha", "current_max_a", "force_max_n"):
            _finite_number("actuator", name, getattr(self, name), positive=True)
        if not self.stroke_max_m > self.stroke_min_m:
            raise ClientConfigError(f"actuator: stroke [{self.stroke_min_m}, {self.stroke_max_m}] m is empty")
        # The quadratic must be monotonic over the stroke, or |dL/dx| is not defined there.
        for x in (self.stroke_min_m, self.stroke_max_m):
            if not math.isfinite(self.dl_dx_h_per_m(x)):
                raise ClientConfigError(f"actuator: calibration x(L) has no inverse at x = {x} m")

    @classmethod
    def from_info(cls, info: Any) -> ActuatorModel:
        """From a :class:`solenoid_client.BoardInfo`: stored calibration, scaling and service limits."""
        cal = dict(info.stored_calibration)
        where = f"{getattr(info, 'board', 'board')}: calibration"
        if int(cal.get("cal_model", 0)) != 1:
            raise ClientConfigError(
                f"{where}: the controller needs the quadratic model (cal_model 1), got {cal.get('cal_model')!r}"
            )
        limits = info.config.get("limits", {}) if isinstance(info.config, Mapping) else {}
        i_max = [
            v
            for v in (info.scaling.get("current_limit_a"), limits.get("current_a_max"))
            if isinstance(v, (int, float)) and v > 0
        ]
        f_max = limits.get("force_n_max")
        try:
            return cls(
                mass_kg=cal["mass_kg"],
                spring_k_n_per_m=cal["spring_k_n_per_m"],
                x0_m=cal["x0_m"],
                alpha=cal["alpha"],
                cal_a_m_per_h2=cal["cal_a_m_per_h2"],
                cal_b_m_per_h=cal["cal_b_m_per_h"],
                cal_c_m=cal["cal_c_m"],
                stroke_min_m=cal["stroke_min_m"],
                stroke_max_m=cal["stroke_max_m"],
                current_max_a=min(i_max) if i_max else float("nan"),
                force_max_n=f_max if isinstance(f_max, (int, float)) else float("inf"),
            )
        except KeyError as err:
            raise ClientConfigError(f"{where}: missing {err.args[0]!r}") from None
        except ClientConfigError as err:
            raise ClientConfigError(f"{where}: {err}") from None

    def dl_dx_h_per_m(self, x_m: float) -> float:
        """dL/dx (H/m, < 0) of the calibration at gap x (clamped to the stroke)."""
        x = min(max(x_m, self.stroke_min_m), self.stroke_max_m)
        a, b, c = self.cal_a_m_per_h2, self.cal_b_m_per_h, self.cal_c_m
        if a == 0:
            return 1.0 / b if b != 0 else math.nan
        disc = b * b - 4 * a * (c - x)
        if disc <= 0:
            return math.nan
        # Lower branch L = (-b - sqrt(disc)) / (2a): dx/dL = 2aL + b = -sqrt(disc).
        return -1.0 / math.sqrt(disc)

    def force_mag_max_n(self, x_m: float) -> float:
        """F_max(x): the largest magnetic force reachable at gap x (N)."""
        f = 0.5 * self.alpha * abs(self.dl_dx_h_per_m(x_m)) * self.current_max_a**2
        return min(f, self.force_max_n)

    def current_for_force_a(self, force_n: float, x_m: float) -> float:
        """The coil current (A, >= 0) that pulls ``force_n`` (>= 0) at gap x: Eq. 21 inverted."""
        return math.sqrt(2.0 * max(force_n, 0.0) / (self.alpha * abs(self.dl_dx_h_per_m(x_m))))

    def force_for_current_n(self, current_a: float, x_m: float) -> float:
        """The magnetic force (N) of the coil current ``current_a`` at gap x (Eq. 21)."""
        return 0.5 * self.alpha * abs(self.dl_dx_h_per_m(x_m)) * current_a**2

    def spring_n(self, x_m: float) -> float:
        """The nominal spring force along +x at gap x, k (x0 - x) (N): what holding x needs of F_mag."""
        return self.spring_k_n_per_m * (self.x0_m - x_m)


@dataclass(frozen=True)
class Command:
    """What to send to one board: ``verb`` ``"force"`` (``force_n``) or ``"off"``."""

    verb: str
    force_n: float = 0.0


@dataclass(frozen=True)
class StepResult:
    """Commands for the boards (by role; empty: send nothing) and the mode after this call."""

    mode: str
    commands: Mapping[str, Command] = field(default_factory=dict)
    reason: str = ""


def modal_accelerations(
    gains: Gains, mass_n_kg: float, x_m: float, v_m: float, f_m: float, x_s: float, v_s: float, f_s: float
) -> tuple[float, float, float, float]:
    """Eqs. 3-5: (a_ref master, a_ref slave, a_diff, a_com) in m/s^2 from the two estimates."""
    a_diff = -gains.kp_1_s2 * (x_m - x_s) - gains.kv_1_s * (v_m - v_s)
    a_com = -gains.kf * (f_m + f_s) / mass_n_kg - gains.dc_1_s * (v_m + v_s)
    return 0.5 * (a_com + a_diff), 0.5 * (a_com - a_diff), a_diff, a_com


def modal_compensation(gains: Gains, f_m: float, f_s: float) -> tuple[float, float]:
    """Eq. 2': the estimated external force each board's command cancels (master, slave), in N.

    beta_c of the common part and beta_d of the differential part:
    ``beta_c (F_m + F_s) / 2 +- beta_d (F_m - F_s) / 2``. With beta_c = beta_d = beta this is the
    per-board ``beta F^_ext`` of Eq. 2.
    """
    c, d = 0.5 * (f_m + f_s), 0.5 * (f_m - f_s)
    return gains.dob * c + gains.dob_diff * d, gains.dob * c - gains.dob_diff * d


class CommandFilter:
    """Eq. 6: two cascaded first-order low-passes at ``corner_hz`` on one board's commanded force
    beyond its spring, stepped once per estimate; ``corner_hz = 0`` passes it through.

    The first value after :meth:`reset` initialises both stages (no transient from zero when the
    loop starts or recovers). ``dt_s`` is the time since the previous step, taken from the states
    themselves, so a missed estimate does not make the filter faster.
    """

    def __init__(self, corner_hz: float) -> None:
        self.corner_hz = float(corner_hz)
        self.reset()

    def reset(self) -> None:
        self._y1: float | None = None
        self._y2 = 0.0

    def step(self, u: float, dt_s: float) -> float:
        if self.corner_hz <= 0:
            return u
        if self._y1 is None:
            self._y1 = self._y2 = u
            return u
        a = 1.0 - math.exp(-2.0 * math.pi * self.corner_hz * dt_s)
        self._y1 += a * (u - self._y1)
        self._y2 += a * (self._y1 - self._y2)
        return self._y2


def _usable(s: State) -> bool:
    return (
        bool(s.flags & StateFlags.VALID)
        and math.isfinite(s.position_m)
        and math.isfinite(s.velocity_m_s)
        and math.isfinite(s.force_ext_n)
    )


@dataclass
class _Channel:
    """What the core tracks of one board."""

    online: bool = True
    last: State | None = None  # newest usable state
    arrived_s: float | None = None  # monotonic arrival time of the newest state, usable or not
    fresh: bool = False  # a usable state arrived since the last step
    invalid_run: int = 0
    sent: Command | None = None
    saturated: int = 0
    requested_n: float = math.nan
    current_a: float = 0.0  # the coil current the last command asked for (0 after off)
    step_limited: int = 0


class BilateralCore:
    """The controller without I/O. Feed it states, liveliness and timer ticks; send what it returns.

    Parameters
    ----------
    master, slave : ActuatorModel
    gains : Gains
    safety : SafetyConfig

    Call :meth:`on_state` for every STATE (``now_s``: a monotonic arrival time; ``wall_ns``: the
    CLOCK_REALTIME arrival time, compared with ``state.t_ns``), :meth:`set_online` when a board's
    liveliness changes, and :meth:`poll` every ``safety.poll_period_s``. Each returns a
    :class:`StepResult`; its commands are to be sent at once.
    """

    def __init__(
        self, master: ActuatorModel, slave: ActuatorModel, gains: Gains = Gains(), safety: SafetyConfig = SafetyConfig()
    ) -> None:
        self.act = {"master": master, "slave": slave}
        self.gains = gains
        self.safety = safety
        self.mass_n_kg = 0.5 * (master.mass_kg + slave.mass_kg)
        self.ch = {r: _Channel() for r in ROLES}
        self.mode = MODE_STARTING
        self.reason = "waiting for both boards"
        self.trips = 0
        self.steps = 0
        self._good_since_s: float | None = None
        self._last_off_s = -math.inf
        self._rearm = False
        # The newest step's figures, for telemetry.
        self.x_error_m = math.nan
        self.f_sum_n = math.nan
        self.a_ref = (math.nan, math.nan)
        self._filters = {r: CommandFilter(gains.command_lp_hz) for r in ROLES}
        self._last_step_t_ns = 0

    # ------------------------------------------------------------------ inputs
    def on_state(self, role: str, state: State, now_s: float, wall_ns: int) -> StepResult:
        """A STATE from ``role``'s board arrived at ``now_s`` (monotonic) / ``wall_ns`` (realtime)."""
        ch = self.ch[role]
        ch.arrived_s = now_s
        age_s = (wall_ns - state.t_ns) * 1e-9
        if not _usable(state):
            ch.invalid_run += 1
            if ch.invalid_run >= self.safety.max_invalid:
                return self._trip(
                    now_s,
                    f"{role}: {ch.invalid_run} invalid states in a row (flags {StateFlags(state.flags & 0xFFFF)!r})",
                )
            return self.poll(now_s)
        ch.invalid_run = 0
        if age_s > self.safety.max_age_s:
            return self._trip(
                now_s, f"{role}: state {age_s * 1e3:.1f} ms old on arrival (bound {self.safety.max_age_s * 1e3:g} ms)"
            )
        ch.last = state
        ch.fresh = True
        res = self.poll(now_s)
        if res.mode == MODE_ACTIVE and all(c.fresh for c in self.ch.values()):
            return self._step()
        return res

    def set_online(self, role: str, online: bool, now_s: float) -> StepResult:
        """The board of ``role`` came online or went offline."""
        self.ch[role].online = online
        if not online:
            return self._trip(now_s, f"{role}: board offline")
        return self.poll(now_s)

    def rearm(self) -> None:
        """Told to recover: leave ``safe`` at the next poll at which both boards are online and fresh."""
        self._rearm = True

    def poll(self, now_s: float) -> StepResult:
        """Timer tick: apply the missing-state rule, re-send ``off`` while safe, and recover."""
        for role, ch in self.ch.items():
            if self.mode == MODE_ACTIVE and (ch.arrived_s is None or now_s - ch.arrived_s > self.safety.max_gap_s):
                gap = math.inf if ch.arrived_s is None else now_s - ch.arrived_s
                return self._trip(
                    now_s, f"{role}: no state for {gap * 1e3:.1f} ms (bound {self.safety.max_gap_s * 1e3:g} ms)"
                )
        if self.mode == MODE_ACTIVE:
            return StepResult(self.mode)
        good = all(
            ch.online
            and ch.last is not None
            and ch.invalid_run == 0
            and ch.arrived_s is not None
            and now_s - ch.arrived_s <= self.safety.max_gap_s
            for ch in self.ch.values()
        )
        if not good:
            self._good_since_s = None
        elif self._good_since_s is None:
            self._good_since_s = now_s
        settled = (
            good
            and self.safety.settle_s > 0
            and self._good_since_s is not None
            and now_s - self._good_since_s >= self.safety.settle_s
        )
        if good and (self._rearm or settled):
            self._rearm = False
            self.mode, self.reason = MODE_ACTIVE, "told to recover" if not settled else "settled"
            for ch in self.ch.values():
                ch.fresh = False  # the first step waits for a new pair
            for flt in self._filters.values():
                flt.reset()  # start from the first command, not from what was filtered before the trip
            self._last_step_t_ns = 0
            return StepResult(self.mode, reason=self.reason)
        if self.mode == MODE_SAFE and now_s - self._last_off_s >= self.safety.off_period_s:
            self._last_off_s = now_s
            return StepResult(self.mode, self._off(), self.reason)
        return StepResult(self.mode, reason=self.reason)

    # ------------------------------------------------------------------ internals
    def _off(self) -> dict[str, Command]:
        off = Command("off")
        for ch in self.ch.values():
            ch.sent = off
            ch.current_a = 0.0  # the board ramps its drive to zero: the next start steps up from there
        return {r: off for r in ROLES}

    def _trip(self, now_s: float, reason: str) -> StepResult:
        if self.mode != MODE_SAFE:
            self.trips += 1
            # The reason is the cause, kept while safe: what follows a trip (the drives' ramp to
            # zero makes a few LOW_CARRIER windows, a board resets) restarts the settle period but
            # would otherwise hide why the loop stopped.
            self.reason = reason
            log.warning("bilateral loop to safe: %s", reason)
        self.mode = MODE_SAFE
        self._good_since_s = None
        self._rearm = False
        self._last_off_s = now_s
        return StepResult(self.mode, self._off(), reason)

    def _step(self) -> StepResult:
        m, s = self.ch["master"].last, self.ch["slave"].last
        assert m is not None and s is not None  # fresh implies a usable state
        a_m, a_s, _, _ = modal_accelerations(
            self.gains,
            self.mass_n_kg,
            m.position_m,
            m.velocity_m_s,
            m.force_ext_n,
            s.position_m,
            s.velocity_m_s,
            s.force_ext_n,
        )
        self.a_ref = (a_m, a_s)
        self.x_error_m = m.position_m - s.position_m
        self.f_sum_n = m.force_ext_n + s.force_ext_n
        comp = dict(zip(ROLES, modal_compensation(self.gains, m.force_ext_n, s.force_ext_n), strict=True))
        # the states' own spacing (1 ms at the estimate rate), bounded: a gap longer than the
        # missing-state rule allows has tripped the loop already
        dt_s = (
            min(max((m.t_ns - self._last_step_t_ns) * 1e-9, 1e-4), self.safety.max_gap_s)
            if self._last_step_t_ns
            else 1e-3
        )
        self._last_step_t_ns = m.t_ns
        cmds: dict[str, Command] = {}
        for role, st, a in (("master", m, a_m), ("slave", s, a_s)):
            act, ch = self.act[role], self.ch[role]
            # Eq. 2', the low-pass of Eq. 6 on what is not the spring, then the actuator's reachable
            # range at this gap.
            want = act.spring_n(st.position_m) + self._filters[role].step(-comp[role] - act.mass_kg * a, dt_s)
            hi = act.force_mag_max_n(st.position_m)
            f = min(max(want, 0.0), hi)
            ch.requested_n = want
            if f != want:
                ch.saturated += 1
            f = self._limit_step(act, ch, f, st.position_m)
            ch.fresh = False
            ch.sent = cmds[role] = Command("force", f)
        self.steps += 1
        return StepResult(self.mode, cmds)

    def _limit_step(self, act: ActuatorModel, ch: _Channel, force_n: float, x_m: float) -> float:
        """``force_n`` with its coil current moved at most ``current_step_a`` from the previous
        command's (module docstring, "The current's step limit")."""
        i_want = act.current_for_force_a(force_n, x_m)
        step = self.gains.current_step_a
        if step <= 0 or not math.isfinite(i_want) or abs(i_want - ch.current_a) <= step:
            ch.current_a = i_want if math.isfinite(i_want) else ch.current_a
            return force_n
        ch.current_a += step if i_want > ch.current_a else -step
        ch.step_limited += 1
        return act.force_for_current_n(ch.current_a, x_m)

    def snapshot(self) -> dict[str, Any]:
        """The core's figures for telemetry (plain JSON types)."""

        def num(v: float) -> float | None:
            return v if math.isfinite(v) else None

        return {
            "mode": self.mode,
            "reason": self.reason,
            "trips": self.trips,
            "steps": self.steps,
            "x_error_m": num(self.x_error_m),
            "f_sum_n": num(self.f_sum_n),
            "boards": {
                r: {
                    "online": ch.online,
                    "saturated": ch.saturated,
                    "step_limited": ch.step_limited,
                    "requested_force_n": num(ch.requested_n),
                    "sent": None if ch.sent is None else {"verb": ch.sent.verb, "force_n": ch.sent.force_n},
                }
                for r, ch in self.ch.items()
            },
        }


def with_changes(cfg: Any, **changes: Any) -> Any:
    """A copy of a frozen config with some fields changed (validated again)."""
    return replace(cfg, **changes)
