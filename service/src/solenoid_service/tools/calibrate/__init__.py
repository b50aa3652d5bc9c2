"""``solenoid-calibrate``: the paper's Sect. 5 calibration of one board against a reference sensor.

Nagai et al. (2016) fit the position-inductance quadratic (Eq. 20) and the force coefficient
``alpha`` (Eqs. 2, 3) from an LCR meter and a laser sensor; this tool does the same with the
board's own carrier measurement and any reference position sensor publishing TRUTH v1 on Zenoh,
and writes a calibration file the service loads. Its rooms:

* :mod:`.analysis` (pure): the sweep plan, end-stop detection, the fits, the reports;
* :mod:`.plots`: the PNGs of the fits (matplotlib, the ``[plot]`` extra, imported lazily);
* :mod:`.procedure`: :class:`~.procedure.Calibrator` drives the board through the service's
  public API and collects estimates and reference samples;
* :mod:`.cli`: argparse, :func:`main` and its exit codes (``solenoid-calibrate``,
  ``python -m solenoid_service.tools.calibrate``).
"""

from .analysis import (
    BoardConstants,
    CalPoint,
    FitReport,
    PositionerLevel,
    PositionerReport,
    SweepPlan,
    detect_end_stop,
    equilibrium_curve,
    first_drive,
    fit_points,
    fit_positioner,
    predicted_pull_in,
    residual_grows_with_current,
    sweep_plan,
)
from .cli import Display, main
from .procedure import CalibrateError, Calibrator, DriveInterrupted, Options, UsageError

__all__ = [
    "main",
    "Display",
    "Calibrator",
    "Options",
    "CalibrateError",
    "DriveInterrupted",
    "UsageError",
    "BoardConstants",
    "CalPoint",
    "FitReport",
    "PositionerLevel",
    "PositionerReport",
    "SweepPlan",
    "detect_end_stop",
    "equilibrium_curve",
    "first_drive",
    "fit_points",
    "fit_positioner",
    "predicted_pull_in",
    "residual_grows_with_current",
    "sweep_plan",
]
