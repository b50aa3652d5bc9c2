"""solenoid_client.bilateral: a 4-channel bilateral controller between two boards.

:mod:`.core` is the pure controller (law, actuator bounds, safe-state machine; its docstring
derives the law and the deadline bound), :mod:`.runtime` its I/O over :mod:`solenoid_client`,
:mod:`.cli` the ``solenoid-bilateral`` program. Like the rest of the client: no numpy.
"""

from .core import (
    ROLES,
    ActuatorModel,
    BilateralCore,
    Command,
    Gains,
    SafetyConfig,
    StepResult,
    load_gains_file,
    modal_accelerations,
)

__all__ = [
    "ROLES",
    "ActuatorModel",
    "BilateralCore",
    "Command",
    "Gains",
    "SafetyConfig",
    "StepResult",
    "load_gains_file",
    "modal_accelerations",
]
