"""solenoid_client: a controller's view of the boards a solenoid-service publishes on Zenoh.

    import solenoid_client as sc

    with sc.connect("tcp/127.0.0.1:7447") as client:
        board = client.wait_for_board(timeout_s=5.0)
        print(board.info().serial_number)
        with board.hold_current(0.05) as drive:       # re-sent every 0.1 s, off on exit
            for state in board.states(timeout_s=1.0):  # typed STATE v1, raises instead of hanging
                if state.valid:
                    drive.set(0.05 + 0.1 * state.position_m)

Depends on ``solenoid-protocol`` (keys, STATE decoding, its exception tree) and
``eclipse-zenoh`` only. The wire contract is ``protocol/PROTOCOL.md``; a program in another
language reads the same keys with the byte offsets given there.
"""

from solenoid_protocol.payloads import State, StateFlags

from .client import Board, Client, PendingCommand, connect
from .config import DEFAULT_ENDPOINT, zenoh_config
from .drive import Drive
from .errors import (
    BoardOffline,
    ClientClosed,
    ClientConfigError,
    ClientError,
    ClientTimeoutError,
    CommandRejected,
    InvalidArgument,
    ServiceUnavailable,
    StateTimeout,
    StreamClosed,
    UnknownBoardError,
)
from .replies import BoardInfo, CommandReply
from .stream import StateStream, Subscription


def _version() -> str:
    # One place per package holds the version: its pyproject.toml, read back from the metadata.
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("solenoid-client")
    except PackageNotFoundError:  # sources on sys.path without an install
        return "0+unknown"


__version__ = _version()

__all__ = [
    "DEFAULT_ENDPOINT",
    "Board",
    "BoardInfo",
    "BoardOffline",
    "Client",
    "ClientClosed",
    "ClientConfigError",
    "ClientError",
    "ClientTimeoutError",
    "CommandRejected",
    "CommandReply",
    "Drive",
    "InvalidArgument",
    "PendingCommand",
    "ServiceUnavailable",
    "State",
    "StateFlags",
    "StateStream",
    "StateTimeout",
    "StreamClosed",
    "Subscription",
    "UnknownBoardError",
    "__version__",
    "connect",
    "zenoh_config",
]
