"""The service's exception tree.

Everything :mod:`solenoid_service` raises on purpose derives from :class:`ServiceError`.
Each subclass also inherits the stdlib exception a caller would naturally catch
(``ValueError`` for bad arguments, configuration or calibration; ``OSError`` for the
bus), in the style of python-can's ``CanTimeoutError(CanError, TimeoutError)``.
Messages name the offending key or argument, the bound and the value received.
Driver errors are wrapped with ``raise BusError(...) from err``.
"""

from __future__ import annotations

__all__ = [
    "ServiceError",
    "ConfigError",
    "CalibrationError",
    "CommandRejected",
    "BusError",
    "BoardNotFound",
    "MissingExtraError",
]


class ServiceError(Exception):
    """Root of every error raised on purpose by :mod:`solenoid_service`."""


class ConfigError(ServiceError, ValueError):
    """A configuration value (file, environment or argument) is missing or invalid."""


class CalibrationError(ServiceError, ValueError):
    """A calibration record (INFO page or calibration file) is missing, malformed or inconsistent."""

    def __init__(self, message: str, key: str | None = None):
        super().__init__(message)
        self.key = key


class CommandRejected(ServiceError, ValueError):
    """A command was refused, by the service's own checks or by the board.

    Parameters
    ----------
    message : str
        Human-readable explanation.
    reason : str
        Short machine-readable reason, e.g. ``"out_of_range"`` or ``"not_allowed_in_state"``.
    """

    def __init__(self, message: str, reason: str = "rejected"):
        super().__init__(message)
        self.reason = reason


class BusError(ServiceError, OSError):
    """The CAN bus (or its driver) failed; the driver's exception is chained as ``__cause__``."""


class BoardNotFound(ServiceError, LookupError):
    """No board of that name is online (with its INFO) within the time allowed."""


class MissingExtraError(ServiceError, ImportError):
    """An optional dependency a tool needs is not installed; the message names the extra to install."""
