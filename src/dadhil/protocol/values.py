"""The protocol's vocabulary: the DBC value tables as enums and one typed value per message.

The enums mirror the ``VAL_`` tables of ``dbc/dadhil.dbc`` so code can say
``DriveState.ARMED``; the DBC still decides, because loading a codec checks every enum
against its table, names and values (:mod:`dadhil.protocol.dbc`). The NamedTuples are the
typed values of :meth:`MessageEncoder.encode <dadhil.protocol.codec.MessageEncoder.encode>`
and :meth:`Receiver.decode <dadhil.protocol.codec.Receiver.decode>`, fields in the order
of the fast API's plain tuples. Pure data, no DBC needed. See docs/design.md §4.2.
"""

from __future__ import annotations

import enum
from typing import Any, NamedTuple

__all__ = [
    "ControllerState",
    "DriveCommand",
    "DriveFault",
    "DriveMode",
    "DriveState",
    "DriveStatus",
    "EncoderPosition",
    "EncoderStatus",
    "Estop",
    "EstopReason",
    "Heartbeat",
    "Node",
    "TypedValue",
    "Values",
    "fault_names",
]

# Codec.load checks that each enum matches its DBC table exactly (names and values).


class Node(enum.IntEnum):
    """Bus nodes (DBC ``BU_``) as ESTOP ``Source`` values; EXTERNAL is an outside tool."""

    EXTERNAL = 0
    CTRL = 1
    DRV1 = 2
    DRV2 = 3
    ENC = 4


class EstopReason(enum.IntEnum):
    """ESTOP ``Reason``."""

    UNSPECIFIED = 0
    OPERATOR = 1
    FAULT = 2
    LIMIT = 3
    HEARTBEAT_LOST = 4
    COMMAND_TIMEOUT = 5
    PROTOCOL = 6
    SHUTDOWN = 7


class DriveMode(enum.IntEnum):
    """DRVx_CMD ``Mode``: DISABLE turns the output off, TORQUE arms and follows Torque."""

    DISABLE = 0
    TORQUE = 1


class DriveState(enum.IntEnum):
    """DRVx_STATUS ``State`` (drive state machine)."""

    BOOT = 0
    IDLE = 1
    ARMED = 2
    FAULT = 3


class DriveFault(enum.IntFlag):
    """DRVx_STATUS ``Fault`` bits. CLAMP is a flag (torque clamped or slew limited)."""

    NONE = 0
    TIMEOUT = 1
    HEARTBEAT = 2
    ESTOP = 4
    CLAMP = 8
    PROTOCOL = 16
    OVERTEMP = 32
    OVERSPEED = 64
    INTERNAL = 128


def fault_names(faults: int) -> str:
    """DRVx_STATUS ``Fault`` bits as ``"TIMEOUT|ESTOP"``; ``"NONE"`` when no bit is set.

    Bits the DBC does not name are shown as their value (``"0x100"``).
    """
    known = 0
    names = []
    for bit in DriveFault:
        if bit.value and faults & bit.value:
            names.append(str(bit.name))
            known |= bit.value
    if faults & ~known:
        names.append(hex(faults & ~known))
    return "|".join(names) if names else "NONE"


class EncoderStatus(enum.IntEnum):
    """ENC_POS ``Status``."""

    OK = 0
    NOT_READY = 1
    VELOCITY_SATURATED = 2
    ERROR = 3


class ControllerState(enum.IntEnum):
    """CTRL_HEARTBEAT ``State``."""

    INIT = 0
    READY = 1
    RUNNING = 2
    STOPPING = 3
    FAULT = 4


# ---------------------------------------------------------------- typed values


class DriveCommand(NamedTuple):
    """DRV1_CMD / DRV2_CMD: motor-side torque [N m] and mode."""

    torque_nm: float
    mode: DriveMode


class EncoderPosition(NamedTuple):
    """ENC_POS: load-shaft position [counts], velocity [rad/s] and status."""

    position_counts: int
    velocity_rad_s: float
    status: EncoderStatus


class DriveStatus(NamedTuple):
    """DRV1_STATUS / DRV2_STATUS."""

    state: DriveState
    fault: DriveFault
    torque_meas_nm: float
    motor_vel_rad_s: float


class Heartbeat(NamedTuple):
    """CTRL_HEARTBEAT: controller state."""

    state: ControllerState


class Estop(NamedTuple):
    """ESTOP: who raised it and why."""

    source: Node
    reason: EstopReason


TypedValue = DriveCommand | EncoderPosition | DriveStatus | Heartbeat | Estop
Values = tuple[Any, ...]
"""Physical values of one frame in field order (ints for integer signals)."""


def enum_name(kind: type[enum.Enum], value: int) -> str:
    """The name of ``value`` in ``kind`` (``"ARMED"``), or the number when it has none.

    For values a peer sent: a number outside the table is shown, not raised.
    """
    try:
        return str(kind(value).name)
    except ValueError:
        return str(value)
