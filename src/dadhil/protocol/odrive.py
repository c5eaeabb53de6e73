"""ODrive "CAN Simple" protocol (firmware 0.6.x): the frames dadhil uses, packed and parsed.

What it is for
    A drive profile that talks to an ODrive (the controller) or pretends to be
    one (the emulator, :mod:`firmware_sim.odrive`) needs the bytes of a few
    CAN Simple messages and nothing else. This module is that codec: pure
    functions over ``bytes``, no clock, no bus, no files. The layouts are those
    of ``dbc/odrive-cansimple.dbc``, which is checked against the vendor's
    ``odrive-cansimple-0.6.10.dbc`` (shipped by the ``odrive-can`` package), and
    this module is checked against both by ``tests/unit/test_odrive_protocol.py``
    with cantools as the independent implementation.

Frame IDs
    ``frame_id = node_id << 5 | cmd_id`` with ``node_id`` 0..63 and ``cmd_id``
    0..31 (:class:`OdriveCmd`), standard 11-bit IDs. :func:`frame_id` builds one,
    :func:`split_id` takes one apart.

Messages (little-endian, float = IEEE 754 float32, unused bytes sent as zero)
    ====================== ===== === ===============================================
    message                cmd   DLC payload
    ====================== ===== === ===============================================
    Heartbeat              0x001  8  Axis_Error u32, Axis_State u8, Procedure_Result
                                     u8, Trajectory_Done_Flag bit 48 (1 bit)
    Estop                  0x002  0  none
    Set_Axis_State         0x007  8  Axis_Requested_State u32
    Get_Encoder_Estimates  0x009  8  Pos_Estimate f32 [turns], Vel_Estimate f32
                                     [turns/s]
    Set_Controller_Mode    0x00B  8  Control_Mode u32, Input_Mode u32
    Set_Input_Torque       0x00E  8  Input_Torque f32 [N m] (bytes 4..7 unused)
    Clear_Errors           0x018  1  Identify u8 (nonzero also blinks the LED)
    ====================== ===== === ===============================================

Errors
    Packing a value that cannot be sent (a NaN or infinite float, a float beyond
    float32, an integer outside its field) raises
    :class:`~dadhil.protocol.errors.SignalRangeError`. Parsing raises a
    :class:`~dadhil.protocol.errors.FrameError`, so that a receiving node counts
    garbage instead of crashing: :class:`~dadhil.protocol.errors.DlcError` for a
    payload whose length is not the vendor DLC,
    :class:`~dadhil.protocol.errors.SignalValueError` for a non-finite float or a
    value outside its value table. Each parser takes the frame's arbitration ID
    only to name it in the error (default: node 0's ID of that message).

Limits
    Only the seven messages above; no remote (RTR) requests, no extended IDs, no
    SDO (RxSdo/TxSdo) endpoint access. The enums are those of the 0.6.10 DBC
    value tables (the vendor table's stray ``5 "SENSORLESS_CONTROL"``, a
    0.5.x leftover that 0.6 firmware does not have, is left out of
    :class:`AxisState`). Length checks are strict: a 4-byte Set_Input_Torque
    that older clients send is a :class:`DlcError` here.
"""

from __future__ import annotations

import enum
import math
import struct
from typing import NamedTuple, TypeVar

from dadhil.errors import ProtocolError
from dadhil.protocol.errors import DlcError, SignalRangeError, SignalValueError, UnknownIdError
from dadhil.protocol.frame import Frame
from dadhil.protocol.values import DriveState

__all__ = [
    "CMD_BITS",
    "DLC",
    "ENCODER_ESTIMATES_CYCLE_S",
    "HEARTBEAT_CYCLE_S",
    "MAX_NODE_ID",
    "MESSAGE_NAMES",
    "AxisError",
    "AxisState",
    "ControlMode",
    "ControllerMode",
    "EncoderEstimates",
    "Heartbeat",
    "InputMode",
    "OdriveCmd",
    "ProcedureResult",
    "axis_request",
    "clear_errors",
    "drive_state",
    "encoder_estimates",
    "estop",
    "frame_id",
    "heartbeat",
    "parse_clear_errors",
    "parse_encoder_estimates",
    "parse_estop",
    "parse_heartbeat",
    "parse_set_axis_state",
    "parse_set_controller_mode",
    "parse_set_input_torque",
    "set_axis_state",
    "set_controller_mode",
    "set_input_torque",
    "split_id",
]

CMD_BITS = 5
"""Low bits of the arbitration ID that carry the command; the node ID sits above."""
MAX_NODE_ID = 0x3F
"""Largest node ID of an 11-bit CAN Simple ID (6 bits)."""
HEARTBEAT_CYCLE_S = 0.1
"""Heartbeat period of the firmware's default (``heartbeat_msg_rate_ms`` = 100; the
GenMsgCycleTime of dbc/odrive-cansimple.dbc)."""
ENCODER_ESTIMATES_CYCLE_S = 0.01
"""Get_Encoder_Estimates period of the firmware's default (``encoder_msg_rate_ms`` = 10;
the GenMsgCycleTime of dbc/odrive-cansimple.dbc)."""
_CMD_MASK = (1 << CMD_BITS) - 1
_MAX_STANDARD_ID = 0x7FF
_E = TypeVar("_E", bound=enum.IntEnum)


# ---------------------------------------------------------------- value tables
# Mirrors of the VAL_ tables of dbc/odrive-cansimple.dbc (names and values, as
# in the vendor's 0.6.10 DBC); the oracle test checks them against both DBCs.


class OdriveCmd(enum.IntEnum):
    """CAN Simple command IDs (the low 5 bits of the arbitration ID) dadhil uses."""

    HEARTBEAT = 0x001
    ESTOP = 0x002
    SET_AXIS_STATE = 0x007
    GET_ENCODER_ESTIMATES = 0x009
    SET_CONTROLLER_MODE = 0x00B
    SET_INPUT_TORQUE = 0x00E
    CLEAR_ERRORS = 0x018


class AxisState(enum.IntEnum):
    """Heartbeat ``Axis_State`` and Set_Axis_State ``Axis_Requested_State``."""

    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    MOTOR_CALIBRATION = 4
    ENCODER_INDEX_SEARCH = 6
    ENCODER_OFFSET_CALIBRATION = 7
    CLOSED_LOOP_CONTROL = 8
    LOCKIN_SPIN = 9
    ENCODER_DIR_FIND = 10
    HOMING = 11
    ENCODER_HALL_POLARITY_CALIBRATION = 12
    ENCODER_HALL_PHASE_CALIBRATION = 13
    ANTICOGGING_CALIBRATION = 14


class ControlMode(enum.IntEnum):
    """Set_Controller_Mode ``Control_Mode``."""

    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(enum.IntEnum):
    """Set_Controller_Mode ``Input_Mode``."""

    INACTIVE = 0
    PASSTHROUGH = 1
    VEL_RAMP = 2
    POS_FILTER = 3
    MIX_CHANNELS = 4
    TRAP_TRAJ = 5
    TORQUE_RAMP = 6
    MIRROR = 7
    TUNING = 8


class ProcedureResult(enum.IntEnum):
    """Heartbeat ``Procedure_Result``."""

    SUCCESS = 0
    BUSY = 1
    CANCELLED = 2
    DISARMED = 3
    NO_RESPONSE = 4
    POLE_PAIR_CPR_MISMATCH = 5
    PHASE_RESISTANCE_OUT_OF_RANGE = 6
    PHASE_INDUCTANCE_OUT_OF_RANGE = 7
    UNBALANCED_PHASES = 8
    INVALID_MOTOR_TYPE = 9
    ILLEGAL_HALL_STATE = 10
    TIMEOUT = 11
    HOMING_WITHOUT_ENDSTOP = 12
    INVALID_STATE = 13
    NOT_CALIBRATED = 14
    NOT_CONVERGING = 15


class AxisError(enum.IntFlag):
    """Heartbeat ``Axis_Error`` bits (ODriveError of 0.6.x).

    Bits the table does not name are kept (a newer firmware may set them).
    """

    NONE = 0
    INITIALIZING = 0x1
    SYSTEM_LEVEL = 0x2
    TIMING_ERROR = 0x4
    MISSING_ESTIMATE = 0x8
    BAD_CONFIG = 0x10
    DRV_FAULT = 0x20
    MISSING_INPUT = 0x40
    DC_BUS_OVER_VOLTAGE = 0x100
    DC_BUS_UNDER_VOLTAGE = 0x200
    DC_BUS_OVER_CURRENT = 0x400
    DC_BUS_OVER_REGEN_CURRENT = 0x800
    CURRENT_LIMIT_VIOLATION = 0x1000
    MOTOR_OVER_TEMP = 0x2000
    INVERTER_OVER_TEMP = 0x4000
    VELOCITY_LIMIT_VIOLATION = 0x8000
    POSITION_LIMIT_VIOLATION = 0x10000
    WATCHDOG_TIMER_EXPIRED = 0x1000000
    ESTOP_REQUESTED = 0x2000000
    SPINOUT_DETECTED = 0x4000000
    BRAKE_RESISTOR_DISARMED = 0x8000000
    THERMISTOR_DISCONNECTED = 0x10000000
    CALIBRATION_ERROR = 0x40000000


DLC: dict[OdriveCmd, int] = {
    OdriveCmd.HEARTBEAT: 8,
    OdriveCmd.ESTOP: 0,
    OdriveCmd.SET_AXIS_STATE: 8,
    OdriveCmd.GET_ENCODER_ESTIMATES: 8,
    OdriveCmd.SET_CONTROLLER_MODE: 8,
    OdriveCmd.SET_INPUT_TORQUE: 8,
    OdriveCmd.CLEAR_ERRORS: 1,
}
"""Payload length of every message, as in the vendor DBC."""

MESSAGE_NAMES: dict[OdriveCmd, str] = {
    OdriveCmd.HEARTBEAT: "Heartbeat",
    OdriveCmd.ESTOP: "Estop",
    OdriveCmd.SET_AXIS_STATE: "Set_Axis_State",
    OdriveCmd.GET_ENCODER_ESTIMATES: "Get_Encoder_Estimates",
    OdriveCmd.SET_CONTROLLER_MODE: "Set_Controller_Mode",
    OdriveCmd.SET_INPUT_TORQUE: "Set_Input_Torque",
    OdriveCmd.CLEAR_ERRORS: "Clear_Errors",
}
"""DBC message names (dbc/odrive-cansimple.dbc), for error messages."""


# ---------------------------------------------------------------- typed values


class Heartbeat(NamedTuple):
    """Heartbeat: the axis' latched errors, state and last procedure result."""

    axis_error: AxisError
    axis_state: AxisState
    procedure_result: ProcedureResult
    trajectory_done: bool


class EncoderEstimates(NamedTuple):
    """Get_Encoder_Estimates: position [turns] and velocity [turns/s] (float32 values)."""

    pos_turns: float
    vel_turns_s: float


class ControllerMode(NamedTuple):
    """Set_Controller_Mode: control mode and input mode."""

    control_mode: ControlMode
    input_mode: InputMode


# ---------------------------------------------------------------- IDs


def frame_id(node_id: int, cmd: int) -> int:
    """Arbitration ID of command ``cmd`` (0..31) for node ``node_id`` (0..63).

    Raises:
        ProtocolError: ``node_id`` or ``cmd`` out of range.
    """
    if not 0 <= node_id <= MAX_NODE_ID:
        raise ProtocolError(f"ODrive node_id {node_id!r} out of range 0..{MAX_NODE_ID}")
    if not 0 <= cmd <= _CMD_MASK:
        raise ProtocolError(f"ODrive cmd_id {cmd!r} out of range 0..{_CMD_MASK}")
    return (node_id << CMD_BITS) | cmd


def split_id(arbitration_id: int) -> tuple[int, int]:
    """``(node_id, cmd_id)`` of a standard 11-bit arbitration ID.

    ``cmd_id`` is a plain int: it may be a command this module does not know.

    Raises:
        UnknownIdError: not an 11-bit ID (a frame a receiver should count and drop).
    """
    if not 0 <= arbitration_id <= _MAX_STANDARD_ID:
        raise UnknownIdError(None, arbitration_id, "not an 11-bit CAN Simple ID")
    return arbitration_id >> CMD_BITS, arbitration_id & _CMD_MASK


def node_ids(node_id: int) -> tuple[int, int]:
    """Node ``node_id``'s first and last frame ID: the 32 IDs ``node_id << 5 | 0..31``.

    A DBC message among them would be read as a CAN Simple frame of that node and
    the other way round, so a drive profile refuses such a node (the emulator's and
    ``dadhil check``'s, with :meth:`~dadhil.protocol.codec.Codec.messages_between`).

    Raises:
        ProtocolError: ``node_id`` out of range.
    """
    return frame_id(node_id, 0), frame_id(node_id, _CMD_MASK)


# ---------------------------------------------------------------- layouts

_HEARTBEAT = struct.Struct("<IBBBx")  # error, state, procedure result, flag byte, reserved
_U32 = struct.Struct("<I4x")  # Set_Axis_State
_U32_U32 = struct.Struct("<II")  # Set_Controller_Mode
_F32 = struct.Struct("<f4x")  # Set_Input_Torque
_F32_F32 = struct.Struct("<ff")  # Get_Encoder_Estimates
_U8 = struct.Struct("<B")  # Clear_Errors
_TRAJECTORY_DONE_BIT = 0x01  # bit 48 = bit 0 of byte 6
_U32_MAX = 0xFFFFFFFF
_ESTOP = b""


# ---------------------------------------------------------------- packing


def _finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise SignalRangeError(f"ODrive {name} must be finite, got {value!r}")
    return value


def _pack_floats(layout: struct.Struct, name: str, *values: float) -> bytes:
    try:
        return layout.pack(*values)
    except OverflowError:
        # struct refuses a finite double beyond float32 (about 3.4e38).
        raise SignalRangeError(f"ODrive {name} {values!r} does not fit a float32") from None


def _u32(name: str, value: int) -> int:
    value = int(value)
    if not 0 <= value <= _U32_MAX:
        raise SignalRangeError(f"ODrive {name} {value!r} does not fit a u32")
    return value


def set_input_torque(torque_nm: float) -> bytes:
    """Set_Input_Torque payload: torque set point [N m] as float32 (rounded to nearest)."""
    return _pack_floats(_F32, "Input_Torque", _finite("Input_Torque", torque_nm))


def set_axis_state(state: int) -> bytes:
    """Set_Axis_State payload: the requested :class:`AxisState` (any u32 is sent as is)."""
    return _U32.pack(_u32("Axis_Requested_State", state))


def set_controller_mode(control: int, input_mode: int) -> bytes:
    """Set_Controller_Mode payload: :class:`ControlMode` and :class:`InputMode`."""
    return _U32_U32.pack(_u32("Control_Mode", control), _u32("Input_Mode", input_mode))


def clear_errors(identify: bool = False) -> bytes:
    """Clear_Errors payload (1 byte): ``identify`` also blinks the node's LED."""
    return _U8.pack(1 if identify else 0)


def estop() -> bytes:
    """Estop payload: empty (DLC 0)."""
    return _ESTOP


def heartbeat(
    axis_error: int,
    axis_state: int,
    procedure_result: int = ProcedureResult.SUCCESS,
    trajectory_done: bool = False,
) -> bytes:
    """Heartbeat payload (the emulator sends it; a controller only parses it)."""
    state, result = int(axis_state), int(procedure_result)
    if not (0 <= state <= 0xFF and 0 <= result <= 0xFF):
        raise SignalRangeError(
            f"ODrive Axis_State {state!r} / Procedure_Result {result!r} do not fit a u8"
        )
    flags = _TRAJECTORY_DONE_BIT if trajectory_done else 0
    return _HEARTBEAT.pack(_u32("Axis_Error", axis_error), state, result, flags)


def encoder_estimates(pos_turns: float, vel_turns_s: float) -> bytes:
    """Get_Encoder_Estimates payload: position [turns], velocity [turns/s] as float32."""
    pos = _finite("Pos_Estimate", pos_turns)
    vel = _finite("Vel_Estimate", vel_turns_s)
    return _pack_floats(_F32_F32, "encoder estimates", pos, vel)


# ---------------------------------------------------------------- parsing


def _check_length(cmd: OdriveCmd, data: bytes | bytearray, arbitration_id: int | None) -> int:
    where = int(cmd) if arbitration_id is None else arbitration_id
    if len(data) != DLC[cmd]:
        raise DlcError(MESSAGE_NAMES[cmd], where, f"DLC {len(data)}, expected {DLC[cmd]}")
    return where


def _enum(kind: type[_E], signal: str, value: int, cmd: OdriveCmd, where: int) -> _E:
    try:
        return kind(value)
    except ValueError:
        raise SignalValueError(
            MESSAGE_NAMES[cmd], where, f"{signal} {value} is not a {kind.__name__}"
        ) from None


def parse_heartbeat(data: bytes | bytearray, arbitration_id: int | None = None) -> Heartbeat:
    """Parse a Heartbeat; reserved bits are ignored.

    Raises:
        DlcError: not 8 bytes.
        SignalValueError: an axis state or procedure result outside its table.
    """
    where = _check_length(OdriveCmd.HEARTBEAT, data, arbitration_id)
    error, state, result, flags = _HEARTBEAT.unpack(data)
    cmd = OdriveCmd.HEARTBEAT
    return Heartbeat(
        AxisError(error),
        _enum(AxisState, "Axis_State", state, cmd, where),
        _enum(ProcedureResult, "Procedure_Result", result, cmd, where),
        bool(flags & _TRAJECTORY_DONE_BIT),
    )


def parse_encoder_estimates(
    data: bytes | bytearray, arbitration_id: int | None = None
) -> EncoderEstimates:
    """Parse Get_Encoder_Estimates.

    Raises:
        DlcError: not 8 bytes.
        SignalValueError: a NaN or infinite estimate (unusable as feedback).
    """
    cmd = OdriveCmd.GET_ENCODER_ESTIMATES
    where = _check_length(cmd, data, arbitration_id)
    pos, vel = _F32_F32.unpack(data)
    if not (math.isfinite(pos) and math.isfinite(vel)):
        raise SignalValueError(MESSAGE_NAMES[cmd], where, f"non-finite estimate {pos}, {vel}")
    return EncoderEstimates(pos, vel)


def parse_set_input_torque(data: bytes | bytearray, arbitration_id: int | None = None) -> float:
    """Parse Set_Input_Torque: the torque set point [N m].

    Raises:
        DlcError: not 8 bytes.
        SignalValueError: NaN or infinite torque.
    """
    where = _check_length(OdriveCmd.SET_INPUT_TORQUE, data, arbitration_id)
    (torque,) = _F32.unpack(data)
    if not math.isfinite(torque):
        raise SignalValueError(
            MESSAGE_NAMES[OdriveCmd.SET_INPUT_TORQUE], where, f"non-finite Input_Torque {torque}"
        )
    return float(torque)


def parse_set_axis_state(data: bytes | bytearray, arbitration_id: int | None = None) -> AxisState:
    """Parse Set_Axis_State: the requested state.

    Raises:
        DlcError: not 8 bytes.
        SignalValueError: a value that is not an :class:`AxisState`.
    """
    where = _check_length(OdriveCmd.SET_AXIS_STATE, data, arbitration_id)
    (state,) = _U32.unpack(data)
    return _enum(AxisState, "Axis_Requested_State", state, OdriveCmd.SET_AXIS_STATE, where)


def parse_set_controller_mode(
    data: bytes | bytearray, arbitration_id: int | None = None
) -> ControllerMode:
    """Parse Set_Controller_Mode.

    Raises:
        DlcError: not 8 bytes.
        SignalValueError: a control or input mode outside its table.
    """
    cmd = OdriveCmd.SET_CONTROLLER_MODE
    where = _check_length(cmd, data, arbitration_id)
    control, input_mode = _U32_U32.unpack(data)
    return ControllerMode(
        _enum(ControlMode, "Control_Mode", control, cmd, where),
        _enum(InputMode, "Input_Mode", input_mode, cmd, where),
    )


def parse_clear_errors(data: bytes | bytearray, arbitration_id: int | None = None) -> bool:
    """Parse Clear_Errors: True when the sender also asks the node to identify itself.

    Raises:
        DlcError: not 1 byte.
    """
    _check_length(OdriveCmd.CLEAR_ERRORS, data, arbitration_id)
    return data[0] != 0


def parse_estop(data: bytes | bytearray, arbitration_id: int | None = None) -> None:
    """Check an Estop frame (no payload).

    Raises:
        DlcError: not empty.
    """
    _check_length(OdriveCmd.ESTOP, data, arbitration_id)


# ------------------------------------------------- a torque-mode master's use of the axes


def axis_request(node_id: int, closed_loop: bool) -> list[Frame]:
    """The frames that ask an axis for torque control or for rest, in order.

    Closed loop: Set_Controller_Mode (TORQUE_CONTROL, PASSTHROUGH: Set_Input_Torque
    acts at once), then Set_Axis_State (CLOSED_LOOP_CONTROL). Rest: Set_Axis_State
    (IDLE). The controller node and ``dadhil check`` arm and disarm with these.
    """
    out = []
    if closed_loop:
        mode = set_controller_mode(ControlMode.TORQUE_CONTROL, InputMode.PASSTHROUGH)
        out.append(Frame(frame_id(node_id, OdriveCmd.SET_CONTROLLER_MODE), mode))
    state = AxisState.CLOSED_LOOP_CONTROL if closed_loop else AxisState.IDLE
    out.append(Frame(frame_id(node_id, OdriveCmd.SET_AXIS_STATE), set_axis_state(state)))
    return out


def drive_state(beat: Heartbeat) -> DriveState:
    """A Heartbeat as a drive's state (docs/design.md §4.7): an axis error is FAULT,
    CLOSED_LOOP_CONTROL ARMED, IDLE IDLE, anything else (startup, a calibration) BOOT."""
    if beat.axis_error:
        return DriveState.FAULT
    if beat.axis_state is AxisState.CLOSED_LOOP_CONTROL:
        return DriveState.ARMED
    if beat.axis_state is AxisState.IDLE:
        return DriveState.IDLE
    return DriveState.BOOT
