"""solenoid_service: the host daemon for sensorless solenoid boards.

Signal chain (pure, testable without a bus): :mod:`.dsp` demodulates the streamed coil
voltage and current into carrier phasors and DC levels; :mod:`.estimation` turns them
into inductance and resistance; :mod:`.estimate.models` maps inductance to position and
holds the force law; :mod:`.observer` estimates velocity and force. :mod:`.errors` is
the exception tree. The service never imports the simulator (``solenoid_sim``).
"""


def _version() -> str:
    # One place per package holds the version: its pyproject.toml, read back from the metadata.
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("solenoid-service")
    except PackageNotFoundError:  # sources on sys.path without an install
        return "0+unknown"


__version__ = _version()
