"""The client's exception tree.

Everything :mod:`solenoid_client` raises on purpose derives from :class:`ClientError`, each
subclass also inheriting the stdlib exception a caller would naturally catch (``ValueError``
for a refused command or bad argument, ``LookupError`` for an unknown board,
``ConnectionError`` when the other end is gone, ``TimeoutError`` when nothing came in time),
in the style of python-can's ``CanTimeoutError(CanError, TimeoutError)``. A STATE payload or
a reply that cannot be decoded raises the protocol package's
:class:`solenoid_protocol.DecodeError` (or a subclass) instead: bad bytes are the protocol's
business, wherever they are met.
"""

from __future__ import annotations

__all__ = [
    "BoardOffline",
    "ClientConfigError",
    "ClientError",
    "ClientTimeoutError",
    "CommandRejected",
    "InvalidArgument",
    "ServiceUnavailable",
    "StateTimeout",
    "StreamClosed",
    "UnknownBoardError",
]


class ClientError(Exception):
    """Root of every error raised on purpose by :mod:`solenoid_client`."""


class InvalidArgument(ClientError, ValueError):
    """An argument the client refuses before anything is sent (a non-finite setpoint, a bad board name)."""


class ClientConfigError(InvalidArgument):
    """An endpoint or a Zenoh configuration is invalid, or Zenoh could not open a session with it."""


class CommandRejected(ClientError, ValueError):
    """The service refused a command; :attr:`reason` is the service's own explanation.

    Attributes
    ----------
    board : str
        The board the command was for, e.g. ``"sn4242"``.
    command : str
        The command verb, e.g. ``"current"``.
    reason : str
        The service's ``error`` text, verbatim (e.g. ``"current_a: 0.9 outside [-0.4, 0.4]
        (limits.current_a_max)"``): for people.
    code : str or None
        The service's machine-readable ``reason`` code (e.g. ``"out_of_range"``; PROTOCOL.md 4.5,
        "Command handling in the service"): for programs. None from a service too old to send one.
    reply : dict
        The service's whole JSON reply.
    """

    def __init__(self, board: str, command: str, reason: str, reply: dict | None = None):
        super().__init__(f"{board}: command {command!r} rejected: {reason}")
        self.board = board
        self.command = command
        self.reason = reason
        self.reply = reply if reply is not None else {}
        code = self.reply.get("reason")
        self.code: str | None = code if isinstance(code, str) and code else None


class UnknownBoardError(CommandRejected, LookupError):
    """The service does not know the board a command or an info query named."""


class ServiceUnavailable(ClientError, ConnectionError):
    """No service answered a query (none reachable on this prefix, or it did not reply in time)."""


class BoardOffline(ClientError, ConnectionError):
    """The board's liveliness token is gone: the service stopped, lost the board, or the link dropped.

    A STATE stream open on the board ends with this exception (after the states received before it).
    """

    def __init__(self, board: str, message: str):
        super().__init__(message)
        self.board = board


class ClientClosed(ClientError, ConnectionError):
    """This client's Zenoh session is closed (by :meth:`Client.close`, or Zenoh shut it): nothing can be sent."""


class StreamClosed(ClientError):
    """The stream was closed on this side (by its owner, or by closing the client); iteration just stops."""


class ClientTimeoutError(ClientError, TimeoutError):
    """Something the caller waited for did not happen within its timeout."""


class StateTimeout(ClientTimeoutError):
    """No STATE arrived from the board within the stream's timeout (the board is still announced)."""

    def __init__(self, board: str, timeout_s: float):
        super().__init__(
            f"{board}: no STATE within {timeout_s:g} s (its liveliness token is still present: "
            f"the service is up but not publishing this board's estimates)"
        )
        self.board = board
        self.timeout_s = timeout_s
