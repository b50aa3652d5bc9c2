"""Service configuration: one loader, one frozen validated result.

``load_config(path)`` reads the service's TOML file and returns a
:class:`ServiceConfig`; every problem is reported as a :class:`ConfigError`
naming the key (``can[0].channel: expected a string, got 3``). Zenoh settings
are not re-invented: either a standard Zenoh JSON5 file (``zenoh.config_file``)
or a few endpoints written as standard Zenoh JSON5
(``solenoid_protocol.zenoh_config.explicit_json5``); the default is loopback only with multicast
scouting off.
python-can settings left out of a ``[[can]]`` table are filled by python-can
itself (its config files and ``CAN_*`` environment variables).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import socket
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ConfigError
from .estimate.inductance import DEFAULT_NOISE_SMOOTHING_WINDOWS
from .estimate.stream import CLOCK_MIN_SLOTS, CLOCK_MIN_WINDOW_S, CLOCK_SLOT_S

DEFAULT_ZENOH_LISTEN = ("tcp/127.0.0.1:7447",)
INDUCTANCE_METHODS = ("impedance", "eq18")
FORCE_ESTIMATORS = ("kalman", "direct")
# auto: the compiled chain where it is built and supports the board's configuration, else Python
ESTIMATION_CHAINS = ("auto", "c", "python")
KEEPALIVE_MODES = ("controller", "always")
LOG_LEVELS = ("debug", "info", "warning", "error")
SCHED_POLICIES = ("other", "batch", "idle", "fifo", "rr")


@dataclass(frozen=True)
class CanChannelConfig:
    """One CAN channel. ``None`` fields are left for python-can's own configuration."""

    interface: str | None = None
    channel: str | None = None
    fd: bool = True
    bitrate: int | None = None
    data_bitrate: int | None = None
    options: Mapping[str, Any] = field(default_factory=dict)  # extra python-can kwargs

    @property
    def label(self) -> str:
        return f"{self.interface or 'default'}:{self.channel or 'default'}"


@dataclass(frozen=True)
class ZenohConfig:
    config_file: str | None = None
    listen: tuple[str, ...] = DEFAULT_ZENOH_LISTEN
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    mode: str = "peer"

    def to_zenoh(self, env: Mapping[str, str] | None = None):
        """A ``zenoh.Config`` (imported lazily so config parsing needs no Zenoh).

        Precedence: ``zenoh.config_file``; else the file named by Zenoh's own
        ``ZENOH_CONFIG`` environment variable; else the endpoints of this table.
        """
        import zenoh

        from solenoid_protocol.zenoh_config import explicit_json5

        env = os.environ if env is None else env
        path = self.config_file or env.get(zenoh.Config.DEFAULT_CONFIG_PATH_ENV)
        if path:
            key = "zenoh.config_file" if self.config_file else zenoh.Config.DEFAULT_CONFIG_PATH_ENV
            path = expand_credentials(path, env, key)
            try:
                text = Path(path).read_text(encoding="utf-8")
            except (OSError, UnicodeDecodeError) as err:
                raise ConfigError(f"{key}: cannot read {path}: {err}") from err
            try:
                if CREDENTIALS_REF not in text:
                    return zenoh.Config.from_file(path)
                # Keys and certificates from systemd's LoadCredential= (deploy/README.md): the file
                # names them under ${CREDENTIALS_DIRECTORY}, which only the running unit knows.
                if not path.endswith((".json5", ".json")):
                    raise ConfigError(f"{key}: {path}: {CREDENTIALS_REF} is expanded in JSON5 files only")
                return zenoh.Config.from_json5(expand_credentials(text, env, f"{key} {path}"))
            except ConfigError:
                raise
            except Exception as err:  # zenoh raises ZError with the parser's message
                raise ConfigError(f"{key}: {path}: {err}") from err
        # A deployment may listen or connect beyond loopback: the operator's endpoints, as given.
        # Gossip stays at Zenoh's default (the [zenoh] table does not name it).
        try:
            text = explicit_json5(
                mode=self.mode,
                listen=self.listen,
                connect=self.connect,
                multicast_scouting=self.multicast_scouting,
                allow_non_loopback=True,
            )
        except ValueError as err:
            raise ConfigError(f"zenoh: {err}") from err
        return zenoh.Config.from_json5(text)


@dataclass(frozen=True)
class EstimationConfig:
    inductance_method: str = "impedance"
    force_estimator: str = "kalman"
    min_idc_a: float = 0.01  # method (a) needs |I_dc| above this
    measurement_noise_m: float = 10e-6
    # How fast each estimator's force follows (observer docstring, "Delay against noise"): the
    # direct method's derivative low-pass corner, and the Kalman filter's random-walk intensity
    # sqrt(q_F). Faster means fresher and noisier; the board's info publishes both figures.
    direct_cutoff_hz: float = 30.0
    kalman_force_rate_noise_n_per_sqrt_s: float = 0.15
    stale_after_s: float = 0.5  # no SAMPLES/STATUS for this long -> STALE, board offline
    # A reported position this far outside the calibration's stroke is OUT_OF_RANGE: ~3.5 sigma of
    # the ~10 um per-cycle position noise, so a mover resting on a stop stays VALID (PROTOCOL.md §6).
    stroke_tolerance_m: float = 25e-6
    # LOW_CARRIER (PROTOCOL.md §6): a carrier current below this many LSB of the board's current
    # ADC, or a predicted per-window position noise above this, is not a measurement.
    min_carrier_current_lsb: float = 16.0
    max_position_std_m: float = 1.6667e-5  # 50 um at 3 sigma
    # ... judged on the fit's residual noise averaged over this many recent windows of the board
    # (never below the window's own): one window's residual is good to ~13 % only, and the windows
    # it under-reports would pass (estimate/inductance.py, "Noise of the inductance"). 1: per window.
    noise_smoothing_windows: int = DEFAULT_NOISE_SMOOTHING_WINDOWS
    # Which implementation of the per-frame chain a board runs (estimate/chain.py): the compiled one
    # or the Python reference; each board's info says which it got (estimator.chain).
    chain: str = "auto"


@dataclass(frozen=True)
class StreamConfig:
    autostart: bool = True
    rate_sps: int = 20000
    excitation_amplitude_v: float = 3.0
    excitation_frequency_hz: int = 1000


@dataclass(frozen=True)
class LimitsConfig:
    current_a_max: float = 0.4
    voltage_v_max: float = 10.0
    force_n_max: float = 0.3
    excitation_v_max: float = 5.0
    # Controller commands reach each board's bus at most this often; a faster stream of drive
    # setpoints is coalesced (the newest wins), so a flooding client cannot crowd out SAMPLES.
    max_command_rate_hz: float = 200.0
    # Longest command body accepted, checked before any parsing.
    max_command_bytes: int = 4096
    # Below this the carrier is too small for the position bound of [estimation] on the DS-05A
    # (every estimate would be LOW_CARRIER): PROTOCOL.md §6, README. 0 disables the check.
    min_excitation_v: float = 1.5


#: Longest DC-drive ramp-down a protocol v1 board may take after a watchdog timeout (PROTOCOL.md 4.4).
DRIVE_RAMP_MAX_S = 0.1


@dataclass(frozen=True)
class KeepaliveConfig:
    mode: str = "controller"  # controller: keep the board alive only while controllers command
    board_watchdog_ms: int = 500
    period_s: float = 0.1
    controller_timeout_s: float = 0.5

    def drive_off_bound_s(self, ramp_s: float = DRIVE_RAMP_MAX_S) -> float | None:
        """Worst-case time from a controller's last command to the DC drive at zero (PROTOCOL.md 4.6).

        The service keeps a board alive for ``controller_timeout_s`` after a controller's last
        command; its last keep-alive may leave up to one keep-alive ``period_s`` late (it is decided
        at a housekeeping tick); the board's watchdog then expires ``board_watchdog_ms`` after it,
        and the drive ramps down within ``ramp_s``. ``None`` where nothing bounds it: mode
        ``always`` (the service keeps every board alive while it runs) or a disabled watchdog.
        """
        if self.mode == "always" or self.board_watchdog_ms == 0:
            return None
        return self.controller_timeout_s + self.period_s + self.board_watchdog_ms / 1000.0 + ramp_s


@dataclass(frozen=True)
class BoardOverride:
    serial: int | None = None
    node: int | None = None
    channel: int | None = None  # index into [[can]]
    name: str | None = None
    calibration_file: str | None = None


@dataclass(frozen=True)
class ClockConfig:
    fixed_latency_s: float = 0.0  # subtracted from the min-delay mapping (known transport delay)
    window_s: float = 2.0  # span of the arrival minima the mapping is fitted to (ClockMapper.for_window)


@dataclass(frozen=True)
class HealthConfig:
    """``[health]``: when the service calls itself overloaded, and how liveliness rides out noise.

    The service is ``overloaded`` (PROTOCOL.md §6) when, over one health period, ingest fell
    more than ``overload_lag_s`` behind the frames' receive times, or found
    ``overload_backlog_frames`` or more frames waiting at one read, or the kernel dropped frames
    on a channel's socket; it is ``ok`` again once none of that (with the thresholds halved) was
    seen for ``overload_clear_s``. A board's liveliness, once withdrawn, is declared again only
    after its frames have arrived without a silence longer than ``estimation.stale_after_s`` for
    ``liveliness_settle_s``.
    """

    overload_lag_s: float = 0.2
    overload_backlog_frames: int = 512  # MAX_BATCH of runtime/ingest.py: a read that found its fill
    overload_clear_s: float = 3.0
    liveliness_settle_s: float = 1.0


@dataclass(frozen=True)
class RealtimeConfig:
    """``[realtime]``: what a real-time host gives the service (runtime/realtime.py). All off by default."""

    cpu_affinity: tuple[int, ...] = ()  # CPUs the service's threads may run on; () = all
    scheduling_policy: str = "other"  # one of SCHED_POLICIES
    scheduling_priority: int = 0  # 1..99 for fifo/rr, 0 otherwise
    lock_memory: bool = False  # mlockall(MCL_CURRENT | MCL_FUTURE)


@dataclass(frozen=True)
class ServiceConfig:
    name: str = "solenoid-service"
    # The host this service runs on, as health names it (PROTOCOL.md section 6) and in the
    # service's board owner tokens: a plain key chunk. Default: the machine's host name.
    host: str = field(default_factory=lambda: default_host())
    log_level: str = "info"
    prefix: str = "solenoid"
    can: tuple[CanChannelConfig, ...] = (CanChannelConfig(interface="virtual", channel="solenoid"),)
    zenoh: ZenohConfig = ZenohConfig()
    estimation: EstimationConfig = EstimationConfig()
    stream: StreamConfig = StreamConfig()
    limits: LimitsConfig = LimitsConfig()
    keepalive: KeepaliveConfig = KeepaliveConfig()
    clock: ClockConfig = ClockConfig()
    health: HealthConfig = HealthConfig()
    boards: tuple[BoardOverride, ...] = ()
    realtime: RealtimeConfig = RealtimeConfig()
    record: str | None = None  # write raw CAN traffic to this file (python-can Logger by suffix)

    def board_override(self, serial: int | None, node: int, channel: int) -> BoardOverride | None:
        for b in self.boards:
            if b.serial is not None and b.serial == serial:
                return b
            if b.serial is None and b.node == node and (b.channel is None or b.channel == channel):
                return b
        return None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


CREDENTIALS_VAR = "CREDENTIALS_DIRECTORY"
#: The one reference expanded in ``zenoh.config_file`` and inside the Zenoh file it names: the
#: directory where systemd puts a unit's ``LoadCredential=`` files (systemd.exec(5)).
CREDENTIALS_REF = "${" + CREDENTIALS_VAR + "}"


def expand_credentials(text: str, env: Mapping[str, str], where: str) -> str:
    """``text`` with :data:`CREDENTIALS_REF` replaced by ``$CREDENTIALS_DIRECTORY``.

    Nothing else is expanded (a ``$`` elsewhere in a Zenoh file stays as written). A reference
    while the variable is unset is a :class:`ConfigError`: the keys would not be found, and the
    message says why rather than naming a path that does not exist.
    """
    if CREDENTIALS_REF not in text:
        return text
    directory = env.get(CREDENTIALS_VAR, "")
    if not directory:
        raise ConfigError(
            f"{where}: refers to {CREDENTIALS_REF}, but {CREDENTIALS_VAR} is not set (systemd sets it "
            f"for a unit with LoadCredential=; deploy/systemd/solenoid-service.service.d/credentials.conf.example)"
        )
    return text.replace(CREDENTIALS_REF, directory.rstrip("/"))


def default_host() -> str:
    """``socket.gethostname()`` made a plain key chunk (a host name has no such character, but a
    container's may be anything): the default of ``[service] host``."""
    return re.sub(r"[/*$?#@\s]", "_", socket.gethostname()) or "localhost"


def _plain_chunk(v: str) -> str | None:
    return (
        None
        if v and not any(c in v for c in "/*$?#@") and not any(c.isspace() for c in v)
        else ("must be one plain key chunk (no / * $ ? # @ or spaces)")
    )


# ------------------------------------------------------------------ validation helpers
def _type_name(v: Any) -> str:
    return type(v).__name__


def _take(table: Mapping, key: str, where: str, kind, default, *, check=None, choices=None):
    if key not in table:
        return default
    v = table[key]
    path = f"{where}.{key}" if where else key
    if kind is float and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if kind is tuple:
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise ConfigError(f"{path}: expected a list of strings, got {v!r}")
        v = tuple(v)
    elif not isinstance(v, kind) or (kind is int and isinstance(v, bool)):
        raise ConfigError(f"{path}: expected {kind.__name__}, got {_type_name(v)} {v!r}")
    if kind is float and not math.isfinite(v):
        raise ConfigError(f"{path}: must be finite, got {v!r}")
    if choices is not None and v not in choices:
        raise ConfigError(f"{path}: must be one of {', '.join(map(repr, choices))}, got {v!r}")
    if check is not None:
        problem = check(v)
        if problem:
            raise ConfigError(f"{path}: {problem}, got {v!r}")
    return v


def _positive(v) -> str | None:
    return None if v > 0 else "must be > 0"


def _non_negative(v) -> str | None:
    return None if v >= 0 else "must be >= 0"


def _finite_non_negative(v) -> str | None:
    return None if 0 <= v < float("inf") else "must be finite and >= 0"


def _unknown_keys(table: Mapping, allowed: set[str], where: str) -> None:
    extra = sorted(set(table) - allowed)
    if extra:
        raise ConfigError(
            f"{where or 'top level'}: unknown key(s) {', '.join(extra)}; allowed: {', '.join(sorted(allowed))}"
        )


def _table(root: Mapping, key: str) -> Mapping:
    v = root.get(key, {})
    if not isinstance(v, dict):
        raise ConfigError(f"{key}: expected a table, got {_type_name(v)}")
    return v


def _dc_from(cls, table: Mapping, where: str, spec: dict[str, tuple]) -> Any:
    _unknown_keys(table, set(spec), where)
    defaults = cls()
    kwargs = {}
    for key, (kind, extra) in spec.items():
        kwargs[key] = _take(table, key, where, kind, getattr(defaults, key), **extra)
    return cls(**kwargs)


def parse_config(data: Mapping[str, Any]) -> ServiceConfig:
    """Validate a parsed TOML mapping into a :class:`ServiceConfig`."""
    _unknown_keys(
        data,
        {
            "service",
            "can",
            "zenoh",
            "estimation",
            "stream",
            "limits",
            "keepalive",
            "clock",
            "health",
            "board",
            "realtime",
        },
        "",
    )
    svc = _table(data, "service")
    _unknown_keys(svc, {"name", "host", "log_level", "prefix", "record"}, "service")
    name = _take(svc, "name", "service", str, "solenoid-service", check=lambda v: None if v else "must not be empty")
    host = _take(svc, "host", "service", str, None, check=_plain_chunk)
    log_level = _take(svc, "log_level", "service", str, "info", choices=LOG_LEVELS)
    prefix = _take(
        svc,
        "prefix",
        "service",
        str,
        "solenoid",
        check=lambda v: (
            None
            if v and not any(c in v for c in "*$?#") and not v.startswith("/") and not v.endswith("/")
            else "must be a plain key expression"
        ),
    )
    record = _take(svc, "record", "service", str, None)

    can_list = data.get("can", None)
    channels: list[CanChannelConfig] = []
    if can_list is None:
        channels = list(ServiceConfig().can)
    else:
        if not isinstance(can_list, list) or not can_list:
            raise ConfigError("can: expected one or more [[can]] tables")
        for n, t in enumerate(can_list):
            where = f"can[{n}]"
            if not isinstance(t, dict):
                raise ConfigError(f"{where}: expected a table, got {_type_name(t)}")
            _unknown_keys(t, {"interface", "channel", "fd", "bitrate", "data_bitrate", "options"}, where)
            opts = t.get("options", {})
            if not isinstance(opts, dict):
                raise ConfigError(f"{where}.options: expected a table of python-can keyword arguments")
            channels.append(
                CanChannelConfig(
                    interface=_take(t, "interface", where, str, None),
                    channel=_take(t, "channel", where, str, None),
                    fd=_take(t, "fd", where, bool, True),
                    bitrate=_take(t, "bitrate", where, int, None, check=_positive),
                    data_bitrate=_take(t, "data_bitrate", where, int, None, check=_positive),
                    options=dict(opts),
                )
            )
            if not channels[-1].fd:
                raise ConfigError(f"{where}.fd: protocol v1 requires CAN FD (64-byte SAMPLES frames); set fd = true")

    zt = _table(data, "zenoh")
    zenoh_cfg = _dc_from(
        ZenohConfig,
        zt,
        "zenoh",
        {
            "config_file": (str, {}),
            "listen": (tuple, {}),
            "connect": (tuple, {}),
            "multicast_scouting": (bool, {}),
            "mode": (str, {"choices": ("peer", "client", "router")}),
        },
    )
    if zenoh_cfg.config_file is not None:
        zpath = expand_credentials(zenoh_cfg.config_file, os.environ, "zenoh.config_file")
        if not Path(zpath).is_file():
            raise ConfigError(f"zenoh.config_file: no such file {zpath!r}")

    est = _dc_from(
        EstimationConfig,
        _table(data, "estimation"),
        "estimation",
        {
            "inductance_method": (str, {"choices": INDUCTANCE_METHODS}),
            "force_estimator": (str, {"choices": FORCE_ESTIMATORS}),
            "min_idc_a": (float, {"check": _non_negative}),
            "measurement_noise_m": (float, {"check": _positive}),
            "direct_cutoff_hz": (float, {"check": _positive}),
            "kalman_force_rate_noise_n_per_sqrt_s": (float, {"check": _positive}),
            "stale_after_s": (float, {"check": _positive}),
            "stroke_tolerance_m": (float, {"check": _finite_non_negative}),
            "min_carrier_current_lsb": (float, {"check": _finite_non_negative}),
            "max_position_std_m": (float, {"check": _positive}),
            "noise_smoothing_windows": (int, {"check": _positive}),
            "chain": (str, {"choices": ESTIMATION_CHAINS}),
        },
    )
    stream = _dc_from(
        StreamConfig,
        _table(data, "stream"),
        "stream",
        {
            "autostart": (bool, {}),
            "rate_sps": (int, {"check": _positive}),
            "excitation_amplitude_v": (float, {"check": _positive}),
            "excitation_frequency_hz": (int, {"check": _positive}),
        },
    )
    if stream.rate_sps % stream.excitation_frequency_hz:
        raise ConfigError(
            f"stream.rate_sps: must be an integer multiple of stream.excitation_frequency_hz "
            f"({stream.excitation_frequency_hz}), got {stream.rate_sps}"
        )
    limits = _dc_from(
        LimitsConfig,
        _table(data, "limits"),
        "limits",
        {
            "current_a_max": (float, {"check": _positive}),
            "voltage_v_max": (float, {"check": _positive}),
            "force_n_max": (float, {"check": _positive}),
            "excitation_v_max": (float, {"check": _positive}),
            "max_command_rate_hz": (float, {"check": _positive}),
            "max_command_bytes": (int, {"check": _positive}),
            "min_excitation_v": (float, {"check": _finite_non_negative}),
        },
    )
    if limits.min_excitation_v > limits.excitation_v_max:
        raise ConfigError(
            f"limits.min_excitation_v: above limits.excitation_v_max ({limits.excitation_v_max}), "
            f"got {limits.min_excitation_v}"
        )
    if stream.excitation_amplitude_v < limits.min_excitation_v:
        raise ConfigError(
            f"stream.excitation_amplitude_v: below limits.min_excitation_v "
            f"({limits.min_excitation_v}), got {stream.excitation_amplitude_v}"
        )
    if stream.excitation_amplitude_v > limits.excitation_v_max:
        raise ConfigError(
            f"stream.excitation_amplitude_v: above limits.excitation_v_max "
            f"({limits.excitation_v_max}), got {stream.excitation_amplitude_v}"
        )
    keep = _dc_from(
        KeepaliveConfig,
        _table(data, "keepalive"),
        "keepalive",
        {
            "mode": (str, {"choices": KEEPALIVE_MODES}),
            "board_watchdog_ms": (int, {"check": lambda v: None if 0 <= v <= 60000 else "must be in 0..60000"}),
            "period_s": (float, {"check": _positive}),
            "controller_timeout_s": (float, {"check": _positive}),
        },
    )
    if keep.board_watchdog_ms and keep.period_s * 1000 >= keep.board_watchdog_ms:
        raise ConfigError(
            f"keepalive.period_s: must be shorter than keepalive.board_watchdog_ms "
            f"({keep.board_watchdog_ms} ms), got {keep.period_s}"
        )
    clock = _dc_from(
        ClockConfig,
        _table(data, "clock"),
        "clock",
        {
            "fixed_latency_s": (float, {"check": _non_negative}),
            "window_s": (
                float,
                {
                    "check": lambda v: (
                        None
                        if math.isfinite(v) and v >= CLOCK_MIN_WINDOW_S
                        else f"must be >= {CLOCK_MIN_WINDOW_S} (a drift needs {CLOCK_MIN_SLOTS} slots of "
                        f"{CLOCK_SLOT_S} s)"
                    )
                },
            ),
        },
    )
    health = _dc_from(
        HealthConfig,
        _table(data, "health"),
        "health",
        {
            "overload_lag_s": (float, {"check": _positive}),
            "overload_backlog_frames": (int, {"check": _positive}),
            "overload_clear_s": (float, {"check": _positive}),
            "liveliness_settle_s": (float, {"check": _finite_non_negative}),
        },
    )

    boards = []
    blist = data.get("board", [])
    if not isinstance(blist, list):
        raise ConfigError("board: expected [[board]] tables")
    for n, t in enumerate(blist):
        where = f"board[{n}]"
        if not isinstance(t, dict):
            raise ConfigError(f"{where}: expected a table")
        b = _dc_from(
            BoardOverride,
            t,
            where,
            {
                "serial": (int, {"check": _non_negative}),
                "node": (int, {"check": lambda v: None if 0 <= v <= 31 else "must be in 0..31"}),
                "channel": (
                    int,
                    {
                        "check": lambda v: (
                            None if 0 <= v < len(channels) else f"must index [[can]] (0..{len(channels) - 1})"
                        )
                    },
                ),
                "name": (
                    str,
                    {
                        "check": lambda v: (
                            None
                            if v and v != "service" and not any(c in v for c in "/*$?#@")
                            else "must be one plain key chunk other than 'service'"
                        )
                    },
                ),
                "calibration_file": (str, {}),
            },
        )
        if b.serial is None and b.node is None:
            raise ConfigError(f"{where}: needs serial or node to say which board it applies to")
        if b.calibration_file is not None and not Path(b.calibration_file).is_file():
            raise ConfigError(f"{where}.calibration_file: no such file {b.calibration_file!r}")
        boards.append(b)

    realtime = _realtime(_table(data, "realtime"))
    return ServiceConfig(
        name=name,
        host=host if host is not None else default_host(),
        log_level=log_level,
        prefix=prefix,
        can=tuple(channels),
        zenoh=zenoh_cfg,
        estimation=est,
        stream=stream,
        limits=limits,
        keepalive=keep,
        clock=clock,
        health=health,
        boards=tuple(boards),
        realtime=realtime,
        record=record,
    )


def _realtime(t: Mapping) -> RealtimeConfig:
    _unknown_keys(t, {"cpu_affinity", "scheduling_policy", "scheduling_priority", "lock_memory"}, "realtime")
    cpus = t.get("cpu_affinity", [])
    if (
        not isinstance(cpus, list)
        or not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in cpus)
        or len(set(cpus)) != len(cpus)
    ):
        raise ConfigError(f"realtime.cpu_affinity: expected a list of distinct CPU numbers >= 0, got {cpus!r}")
    policy = _take(t, "scheduling_policy", "realtime", str, "other", choices=SCHED_POLICIES)
    lo, hi = (1, 99) if policy in ("fifo", "rr") else (0, 0)
    prio = _take(
        t,
        "scheduling_priority",
        "realtime",
        int,
        lo,
        check=lambda v: None if lo <= v <= hi else f"must be in {lo}..{hi} for policy {policy!r}",
    )
    lock = _take(t, "lock_memory", "realtime", bool, False)
    return RealtimeConfig(
        cpu_affinity=tuple(cpus), scheduling_policy=policy, scheduling_priority=prio, lock_memory=lock
    )


def load_config(path: str | Path | None) -> ServiceConfig:
    """Read and validate a TOML config file (``None``: the built-in loopback default)."""
    if path is None:
        return ServiceConfig()
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as err:
        raise ConfigError(f"cannot read config {p}: {err.strerror or err}") from err
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"{p}: not valid TOML: {err}") from err
    return parse_config(data)
