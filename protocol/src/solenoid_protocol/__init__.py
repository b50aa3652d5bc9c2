"""solenoid_protocol: CAN FD protocol v1 between a solenoid drive board and its host.

See ``PROTOCOL.md`` beside this package's sources. The DBC (``data/solenoid_v1.dbc``)
is the single source of truth for the frame layout; :mod:`.codec` reads it.
"""

from .codec import *  # noqa: F403
from .codec import __all__ as _codec_all  # noqa: F401
from .errors import *  # noqa: F403


def _version() -> str:
    # One place per package holds the version: its pyproject.toml, read back from the metadata.
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("solenoid-protocol")
    except PackageNotFoundError:  # sources on sys.path without an install
        return "0+unknown"


__version__ = _version()
