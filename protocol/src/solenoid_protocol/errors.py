"""The protocol package's exception tree.

Everything the codec raises derives from :class:`ProtocolError`. Decoding bad
bytes raises a :class:`DecodeError` subclass; encoding a value the DBC does not
allow raises :class:`EncodeRangeError`, naming the message, the field, the bound
and the value. Stdlib mixins (``ValueError``, ``KeyError``) let callers catch
these the ordinary way too.
"""

from __future__ import annotations

__all__ = [
    "ProtocolError",
    "DecodeError",
    "FrameLengthError",
    "UnknownFrameError",
    "UnsupportedVersionError",
    "FieldRangeError",
    "CandumpFormatError",
    "EncodeError",
    "EncodeRangeError",
]


class ProtocolError(Exception):
    """Root of every error raised by :mod:`solenoid_protocol`."""


class DecodeError(ProtocolError, ValueError):
    """Bytes received from a bus (or a Zenoh payload) could not be decoded."""


class FrameLengthError(DecodeError):
    """A frame's payload length does not match its message definition."""

    def __init__(self, message: str, expected: int, got: int):
        super().__init__(f"{message}: expected {expected} data bytes, got {got}")
        self.message_name = message
        self.expected = expected
        self.got = got


class UnknownFrameError(DecodeError, KeyError):
    """The arbitration identifier does not belong to protocol v1."""

    def __init__(self, arbitration_id: int):
        super().__init__(f"unknown arbitration id 0x{arbitration_id:03X}")
        self.arbitration_id = arbitration_id

    def __str__(self) -> str:  # KeyError would otherwise quote the message
        return str(self.args[0])


class UnsupportedVersionError(DecodeError):
    """A frame or payload announces a protocol/payload version this code does not speak."""

    def __init__(self, what: str, version: int, supported: tuple[int, ...]):
        super().__init__(f"{what}: unsupported version {version} (supported: {', '.join(map(str, supported))})")
        self.version = version
        self.supported = supported


class FieldRangeError(DecodeError):
    """A decoded field lies outside the range its definition allows."""

    def __init__(self, message: str, field: str, value: float, minimum: float, maximum: float):
        super().__init__(f"{message}.{field} = {value!r} outside [{minimum}, {maximum}]")
        self.message_name = message
        self.field = field
        self.value = value
        self.minimum = minimum
        self.maximum = maximum


class CandumpFormatError(DecodeError):
    """A line of text is not a frame in either of candump's formats (:mod:`solenoid_protocol.candump`)."""


class EncodeError(ProtocolError, ValueError):
    """A message could not be encoded."""


class EncodeRangeError(EncodeError):
    """A value to be encoded lies outside its field's range (or is not finite)."""

    def __init__(self, message: str, field: str, value: object, bound: str, limit: float):
        super().__init__(f"{message}.{field} = {value!r} violates {bound} bound {limit}")
        self.message_name = message
        self.field = field
        self.value = value
        self.bound = bound
        self.limit = limit
