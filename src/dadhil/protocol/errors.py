"""The protocol's errors: a DBC that breaks the contract, a value that cannot be sent, a frame
that is rejected.

All derive from :class:`dadhil.errors.ProtocolError`. A receiving node catches
:class:`FrameError` (one subclass per E2E reason, so it can count them) and never crashes
on garbage from the bus. The generated unpackers (:mod:`dadhil.protocol.codegen`) raise
these classes by name. See docs/design.md §4.3.
"""

from __future__ import annotations

from dadhil.errors import ProtocolError

__all__ = [
    "CounterJumpError",
    "CrcError",
    "DbcContractError",
    "DlcError",
    "FrameError",
    "SignalRangeError",
    "SignalValueError",
    "StaleCounterError",
    "UnknownIdError",
]


class DbcContractError(ProtocolError):
    """The CAN database parses but breaks the dadhil contract (names file and message)."""


class SignalRangeError(ProtocolError):
    """A value to encode is outside its signal's DBC range (or NaN)."""


class FrameError(ProtocolError):
    """A received frame was rejected; base of the per-reason errors below.

    Attributes:
        message_name: DBC name of the message, or None for an unknown ID.
        arbitration_id: the frame's arbitration ID.
    """

    def __init__(self, message_name: str | None, arbitration_id: int, detail: str) -> None:
        self.message_name = message_name
        self.arbitration_id = arbitration_id
        self.detail = detail
        label = message_name if message_name is not None else "frame"
        super().__init__(f"{label} (ID 0x{arbitration_id:03X}): {detail}")


class UnknownIdError(FrameError):
    """The arbitration ID is not a message this receiver handles."""


class DlcError(FrameError):
    """The payload length differs from the DBC length of the message."""


class CrcError(FrameError):
    """The E2E CRC byte does not match the data ID and payload."""


class StaleCounterError(FrameError):
    """The alive counter repeats the last accepted one (a stale or repeated frame)."""


class CounterJumpError(FrameError):
    """The alive counter moved further than the allowed step (frames were lost)."""


class SignalValueError(FrameError):
    """A frame that passed E2E carries a value outside its DBC range (every unpacker) or
    outside its value table (typed decode)."""
