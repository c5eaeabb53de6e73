"""The dadhil CAN protocol: DBC contract check and fast end-to-end (E2E) codec.

What it is for
    The DBC (``dbc/dadhil.dbc``, shipped as ``dadhil/data/dadhil.dbc``) is the
    only home of frame IDs, signal layouts, scales, ranges and cycle times. This
    module loads it once with cantools, checks it against the contract the rest
    of dadhil relies on (message and signal names, senders, receivers, 8-byte
    classic frames, value tables), and compiles every message into two small
    specialised Python functions, one that packs and one that unpacks, so that
    a 1 kHz control loop can afford them. The controller and the firmware
    emulator both use it: each side asks for encoders of the messages it sends
    and a receiver for the messages it receives.

E2E protection (AUTOSAR E2E profile 1 style)
    Every frame carries a 4-bit alive ``Counter`` and a ``CRC`` byte:
    CRC-8 SAE J1850 (:mod:`dadhil.protocol.crc`) over the data ID (the frame ID as two
    bytes, little-endian) and every payload byte except the CRC byte.

    * Sender: a :class:`MessageEncoder` owns the counter of its message; it
      starts at 0 and goes up by one per encoded frame (15 wraps to 0). A frame
      that fails to encode does not consume a counter value.
    * Receiver: a :class:`Receiver` keeps, per message, the last accepted
      counter. With ``delta = (counter - last) mod 16`` it rejects a wrong DLC
      (:class:`DlcError`), a bad CRC (:class:`CrcError`), ``delta == 0``
      (:class:`StaleCounterError`) and ``delta > max_counter_jump``
      (:class:`CounterJumpError`). The first frame after creation or
      :meth:`Receiver.reset` is accepted with any counter. After a jump the
      receiver re-synchronises on the new counter (the jumped frame itself is
      rejected), so a burst of lost frames costs one more frame, not sixteen.
      Messages with several senders and a ``Source`` signal (ESTOP) keep one
      counter state per source value. Every outcome is counted
      (:attr:`Receiver.stats`).

Encoding out of range
    Values are physical (SI as in the DBC units). A value outside the DBC
    ``[min|max]`` of its signal, or NaN, raises :class:`SignalRangeError` by
    default. An encoder made with ``saturate=True`` clamps finite and infinite
    values to the range instead (signals with a value table and NaN still
    raise): use it where saturation is the intended behaviour, e.g. a torque
    command. Rounding follows cantools: ``round((value - offset) / scale)``.

Fast path and its limits
    The layout (start bit, length, signedness, scale, offset) is read from the
    DBC at load time and turned into Python source that is compiled with
    ``exec``, in the way :func:`collections.namedtuple` does; only numbers from
    the DBC reach the generated text, never names. The generated source is
    kept on the objects (``.source``) for inspection. Supported layouts:
    classic CAN frames with a standard 11-bit ID, integer little-endian
    (Intel) signals, no multiplexing, no float signals; anything else is
    rejected when the DBC is loaded. The decoder looks at the arbitration ID
    only: filter extended, remote and error frames before calling it. Encoders
    and receivers hold state and are not thread-safe: one per thread. The core
    is pure (no clock, no bus, no files after loading): a receiver cannot know
    that a sender went silent; the caller's watchdog calls
    :meth:`Receiver.reset` when it declares a timeout.

Typed API and fast API
    ``MessageEncoder.encode(DriveCommand(...))`` and ``Receiver.decode(id,
    data)`` speak the typed values below (NamedTuples with enums).
    ``MessageEncoder.pack(*values)``, ``Receiver.unpack(id, data)`` and
    ``Receiver.unpacker(name)`` speak plain tuples in the same field order and
    are what a real-time loop should call. The enums mirror the DBC value
    tables and are checked against them at load, so the DBC still decides.
"""

from __future__ import annotations

import enum
import importlib.resources
import math
import struct
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import cantools.database

from dadhil.errors import ConfigError, ProtocolError
from dadhil.files import read_text
from dadhil.protocol import crc as _crc

__all__ = [
    "DEFAULT_MAX_COUNTER_JUMP",
    "REQUIRED_MESSAGES",
    "Codec",
    "ControllerState",
    "CounterJumpError",
    "CrcError",
    "DbcContractError",
    "DlcError",
    "DriveCommand",
    "DriveFault",
    "DriveMode",
    "DriveState",
    "DriveStatus",
    "EncoderPosition",
    "EncoderStatus",
    "Estop",
    "EstopReason",
    "FrameError",
    "Heartbeat",
    "MessageEncoder",
    "MessageSpec",
    "MessageStats",
    "Node",
    "Receiver",
    "ReceiverStats",
    "SignalRangeError",
    "SignalSpec",
    "SignalValueError",
    "StaleCounterError",
    "TypedValue",
    "UnknownIdError",
    "Values",
    "default_dbc_path",
    "enum_name",
    "fault_names",
    "required_signals",
]

DEFAULT_MAX_COUNTER_JUMP = 3
"""Largest accepted counter step: up to two lost frames in a row are tolerated."""

COUNTER_SIGNAL = "Counter"
CRC_SIGNAL = "CRC"
SOURCE_SIGNAL = "Source"
_FRAME_LENGTH = 8  # classic CAN, every dadhil frame (a contract, not a layout)
_COUNTER_BITS = 4


# --------------------------------------------------------------------------- errors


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
    """A valid frame carries a value outside its value table (typed decode only)."""


# ---------------------------------------------------------------- value tables
# Mirrors of the DBC VAL_ tables, so code can say DriveState.ARMED. Codec.load
# checks that each one matches its table exactly (names and values).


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


def enum_name(kind: type[enum.Enum], value: int) -> str:
    """The name of ``value`` in ``kind`` (``"ARMED"``), or the number when it has none.

    For values a peer sent: a number outside the table is shown, not raised.
    """
    try:
        return str(kind(value).name)
    except ValueError:
        return str(value)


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


# ---------------------------------------------------------------- the contract

_ALL_NODES = frozenset({"CTRL", "DRV1", "DRV2", "ENC"})


class _Contract(NamedTuple):
    senders: frozenset[str]  # exact senders, or the minimum set when any_sender
    receivers: frozenset[str]  # at least these
    cyclic: bool
    typed: type[tuple[Any, ...]]
    fields: tuple[tuple[str, type[enum.IntEnum] | type[enum.IntFlag] | None], ...]
    any_sender: bool = False


_DRIVE_CMD_FIELDS = (("Torque", None), ("Mode", DriveMode))
_DRIVE_STATUS_FIELDS = (
    ("State", DriveState),
    ("Fault", DriveFault),
    ("TorqueMeas", None),
    ("MotorVel", None),
)

_CONTRACT: dict[str, _Contract] = {
    "ESTOP": _Contract(
        _ALL_NODES,
        _ALL_NODES,
        False,
        Estop,
        (("Source", Node), ("Reason", EstopReason)),
        any_sender=True,
    ),
    "DRV1_CMD": _Contract(
        frozenset({"CTRL"}), frozenset({"DRV1"}), True, DriveCommand, _DRIVE_CMD_FIELDS
    ),
    "DRV2_CMD": _Contract(
        frozenset({"CTRL"}), frozenset({"DRV2"}), True, DriveCommand, _DRIVE_CMD_FIELDS
    ),
    "ENC_POS": _Contract(
        frozenset({"ENC"}),
        frozenset({"CTRL"}),
        True,
        EncoderPosition,
        (("Position", None), ("Velocity", None), ("Status", EncoderStatus)),
    ),
    "DRV1_STATUS": _Contract(
        frozenset({"DRV1"}), frozenset({"CTRL"}), True, DriveStatus, _DRIVE_STATUS_FIELDS
    ),
    "DRV2_STATUS": _Contract(
        frozenset({"DRV2"}), frozenset({"CTRL"}), True, DriveStatus, _DRIVE_STATUS_FIELDS
    ),
    "CTRL_HEARTBEAT": _Contract(
        frozenset({"CTRL"}),
        frozenset({"DRV1", "DRV2"}),
        True,
        Heartbeat,
        (("State", ControllerState),),
    ),
}

REQUIRED_MESSAGES: tuple[str, ...] = tuple(_CONTRACT)
"""Names of the messages every dadhil DBC must define."""


def required_signals(message_name: str) -> tuple[str, ...]:
    """Return the contract signal names of a required message (E2E signals last)."""
    return (*(name for name, _ in _CONTRACT[message_name].fields), COUNTER_SIGNAL, CRC_SIGNAL)


# ---------------------------------------------------------------- DBC model


@dataclass(frozen=True)
class SignalSpec:
    """One signal as read from the DBC (little-endian start bit)."""

    name: str
    start: int
    length: int
    signed: bool
    scale: float
    offset: float
    minimum: float
    """Lowest physical value accepted by encoders (DBC min, or the raw range)."""
    maximum: float
    """Highest physical value accepted by encoders (DBC max, or the raw range)."""
    unit: str
    choices: Mapping[int, str] | None
    comment: str | None

    @property
    def is_identity(self) -> bool:
        """True when physical == raw (scale 1, offset 0): decoded as int."""
        return self.scale == 1 and self.offset == 0

    @property
    def raw_min(self) -> int:
        return -(1 << (self.length - 1)) if self.signed else 0

    @property
    def raw_max(self) -> int:
        return (1 << (self.length - 1)) - 1 if self.signed else (1 << self.length) - 1


@dataclass(frozen=True)
class MessageSpec:
    """One message as read from the DBC, with its E2E fields and field order."""

    name: str
    frame_id: int
    length: int
    senders: frozenset[str]
    receivers: frozenset[str]
    cycle_time_ms: int | None
    """GenMsgCycleTime; None for event-driven messages (cycle time 0 or absent)."""
    signals: Mapping[str, SignalSpec]
    fields: tuple[str, ...]
    """Value signals in API order (typed field order, else DBC order), E2E excluded."""
    counter: SignalSpec
    crc_byte: int
    comment: str | None = None
    per_source_e2e: bool = False
    """True when receivers keep one counter state per ``Source`` value."""

    @property
    def cycle_time_s(self) -> float | None:
        return None if self.cycle_time_ms is None else self.cycle_time_ms / 1000.0


# ---------------------------------------------------------------- code generation

_TABLE = _crc.TABLE
_TABLE_FINAL = tuple(value ^ _crc.XOR_OUT for value in _TABLE)


def _zero_run_table(count: int, final: bool) -> tuple[int, ...]:
    """Register after ``count`` zero bytes, per starting register (xor-out if final)."""
    out = []
    for register in range(256):
        for _ in range(count):
            register = _TABLE[register]
        out.append(register ^ _crc.XOR_OUT if final else register)
    return tuple(out)


def _crc_expression(frame_id: int, byte_exprs: list[str | None], tables: dict[str, Any]) -> str:
    """Unrolled CRC over ``byte_exprs`` (None = constant zero byte) after the data ID.

    Leading constant bytes are folded into the start register; runs of zero
    bytes collapse into one lookup of a precomputed run table; the final XOR
    is folded into the last table. Names of the tables used go into ``tables``.
    """
    register = _crc.crc8_update(_crc.INIT, _crc.data_id_bytes(frame_id))
    ops: list[tuple[str, str | int]] = []
    for expr in byte_exprs:
        if expr is not None:
            ops.append(("T", expr))
        elif not ops:
            register = _TABLE[register]
        elif ops[-1][0] == "Z":
            ops[-1] = ("Z", int(ops[-1][1]) + 1)
        else:
            ops.append(("Z", 1))
    if not ops:
        return str(register ^ _crc.XOR_OUT)
    text = str(register)
    tables["_T"] = _TABLE
    tables["_TF"] = _TABLE_FINAL
    for index, (kind, arg) in enumerate(ops):
        final = index == len(ops) - 1
        if kind == "T":
            text = f"{'_TF' if final else '_T'}[{text} ^ {arg}]"
        else:
            name = f"_Z{arg}{'F' if final else ''}"
            tables[name] = _zero_run_table(int(arg), final)
            text = f"{name}[{text}]"
    return text


def _byte_expression(byte: int, parts: list[tuple[str, int, int, bool]]) -> str | None:
    """Expression for payload byte ``byte`` from raw ints ``(var, start, length, masked)``.

    ``masked`` is False when the variable is known to be in ``[0, 2**length)``.
    """
    low = 8 * byte
    terms = []
    for var, start, length, masked in parts:
        end = start + length
        if end <= low or start >= low + 8:
            continue
        full = (1 << length) - 1
        need_mask = masked or end > low + 8
        if start <= low:
            shift = low - start
            mask = (full >> shift) & 0xFF
            term = f"({var} >> {shift})" if shift else var
        else:
            shift = start - low
            mask = (full << shift) & 0xFF
            term = f"({var} << {shift})"
        terms.append(f"({term} & {mask})" if need_mask else term)
    return " | ".join(terms) if terms else None


_STRUCT_CODES = {16: "h", 32: "i", 64: "q"}


def _raw_from_data(sig: SignalSpec) -> str:
    """Expression reading the raw value of a non-struct signal from ``data``."""
    first, last = sig.start // 8, (sig.start + sig.length - 1) // 8
    pieces = [f"data[{first}]"]
    pieces += [f"(data[{j}] << {8 * (j - first)})" for j in range(first + 1, last + 1)]
    combined = pieces[0] if len(pieces) == 1 else "(" + " | ".join(pieces) + ")"
    shift = sig.start - 8 * first
    text = f"({combined} >> {shift})" if shift else combined
    if shift or sig.start + sig.length != 8 * (last + 1):
        text = f"({text} & {(1 << sig.length) - 1})"
    if sig.signed:
        half = 1 << (sig.length - 1)
        text = f"(({text} ^ {half}) - {half})"
    return text


def _physical(sig: SignalSpec, raw: str) -> str:
    # Same operations in the same order as cantools, so results are bit-identical.
    if sig.is_identity:
        return raw
    text = f"{raw} * {sig.scale!r}"
    return f"{text} + {sig.offset!r}" if sig.offset else text


def _compile(source: str, namespace: dict[str, Any], label: str) -> Any:
    code = compile(source, f"<dadhil.protocol.codec {label}>", "exec")
    exec(code, namespace)
    return namespace["_make"]()


def _generate_packer(
    spec: MessageSpec, out_of_range: Callable[[int, float], float]
) -> tuple[Callable[..., bytes], Callable[[], int], Callable[[int], None], str]:
    """Compile ``pack(*values) -> bytes`` for one message, with counter and CRC."""
    params = [f"v{i}" for i in range(len(spec.fields))]
    body: list[str] = []
    parts: list[tuple[str, int, int, bool]] = []
    for i, name in enumerate(spec.fields):
        sig = spec.signals[name]
        body.append(f"        if not ({sig.minimum!r} <= v{i} <= {sig.maximum!r}):")
        body.append(f"            v{i} = _range({i}, v{i})")
        if sig.is_identity:
            body.append(f"        r{i} = round(v{i})")
        elif sig.offset:
            body.append(f"        r{i} = round((v{i} - {sig.offset!r}) / {sig.scale!r})")
        else:
            body.append(f"        r{i} = round(v{i} / {sig.scale!r})")
        # Load-time checks keep an unsigned raw value within its bits: no mask needed.
        parts.append((f"r{i}", sig.start, sig.length, sig.signed))
    parts.append(("c", spec.counter.start, spec.counter.length, False))
    body.append("        c = counter")
    byte_exprs: dict[int, str | None] = {}  # payload bytes except the CRC's
    for j in range(spec.length):
        if j == spec.crc_byte:
            continue
        expr = _byte_expression(j, parts)
        if expr is not None:
            body.append(f"        b{j} = {expr}")
        byte_exprs[j] = None if expr is None else f"b{j}"
    namespace: dict[str, Any] = {"_range": out_of_range, "round": round}
    crc_expr = _crc_expression(spec.frame_id, list(byte_exprs.values()), namespace)
    body.append(f"        b{spec.crc_byte} = {crc_expr}")
    body.append("        counter = (c + 1) & 15")
    args = ", ".join(
        f"b{j}" if (j == spec.crc_byte or byte_exprs[j] is not None) else "0"
        for j in range(spec.length)
    )
    body.append(f"        return _pack({args})")
    namespace["_pack"] = struct.Struct(f"{spec.length}B").pack
    source = "\n".join(
        [
            "def _make():",
            "    counter = 0",
            f"    def pack({', '.join(params)}):",
            "        nonlocal counter",
            *body,
            "    def get_counter():",
            "        return counter",
            "    def set_counter(value):",
            "        nonlocal counter",
            "        counter = value",
            "    return pack, get_counter, set_counter",
        ]
    )
    pack, get_counter, set_counter = _compile(source, namespace, f"pack {spec.name}")
    return pack, get_counter, set_counter, source


def _raw_bounds(sig: SignalSpec) -> tuple[int, int]:
    """The raw values whose physical value is inside the signal's DBC range."""
    a = (sig.minimum - sig.offset) / sig.scale
    b = (sig.maximum - sig.offset) / sig.scale
    lo, hi = min(a, b), max(a, b)
    return max(sig.raw_min, math.ceil(lo - 1e-9)), min(sig.raw_max, math.floor(hi + 1e-9))


def _generate_unpacker(
    spec: MessageSpec, max_jump: int
) -> tuple[
    Callable[[Any], Values],
    Callable[[], tuple[int, ...]],
    Callable[[], None],
    Callable[[], None],
    str,
]:
    """Compile ``unpack(data) -> values`` for one message, with the E2E checks."""
    namespace: dict[str, Any] = {
        "_name": spec.name,
        "_fid": spec.frame_id,
        "_DlcError": DlcError,
        "_CrcError": CrcError,
        "_StaleCounterError": StaleCounterError,
        "_CounterJumpError": CounterJumpError,
        "_SignalValueError": SignalValueError,
    }
    crc_inputs: list[str | None] = [f"data[{j}]" for j in range(spec.length) if j != spec.crc_byte]
    crc_expr = _crc_expression(spec.frame_id, crc_inputs, namespace)
    counter_expr = _raw_from_data(spec.counter)

    # Byte-aligned 16/32/64-bit signals come out of one struct call.
    aligned = sorted(
        (spec.signals[name] for name in spec.fields),
        key=lambda s: s.start,
    )
    aligned = [s for s in aligned if s.start % 8 == 0 and s.length in _STRUCT_CODES]
    raw_of: dict[str, str] = {}
    struct_line = ""
    if aligned:
        fmt, pos = "<", 0
        names: list[str] = []
        for s in aligned:
            fmt += "x" * (s.start // 8 - pos)
            code = _STRUCT_CODES[s.length]
            fmt += code if s.signed else code.upper()
            pos = s.start // 8 + s.length // 8
            var = f"r{len(names)}"
            names.append(var)
            raw_of[s.name] = var
        namespace["_unpack"] = struct.Struct(fmt).unpack_from
        struct_line = f"        {', '.join(names)}, = _unpack(data)"
    values = []
    # A signal whose DBC range is narrower than its raw field (State [0|3] in 8 bits)
    # can carry a value no sender may send: rejected like a bad CRC, after the
    # counter (the frame did come from its sender), counted as "value".
    range_checks: list[str] = []
    for name in spec.fields:
        sig = spec.signals[name]
        raw = raw_of.get(name) or _raw_from_data(sig)
        lo, hi = _raw_bounds(sig)
        if lo > sig.raw_min or hi < sig.raw_max:
            var = f"q{len(range_checks)}"
            range_checks += [
                f"        {var} = {raw}",
                f"        if not {lo} <= {var} <= {hi}:",
                "            n_value += 1",
                f'            raise _SignalValueError(_name, _fid, f"{name} {{{var}}} outside '
                f'[{lo}, {hi}]")',
            ]
            raw = var
        values.append(_physical(sig, raw))

    length = spec.length
    check = [
        "        nonlocal n_ok, n_dlc, n_crc, n_stale, n_jump, n_value"
        + ("" if spec.per_source_e2e else ", last"),
        f"        if len(data) != {length}:",
        "            n_dlc += 1",
        f'            raise _DlcError(_name, _fid, f"DLC {{len(data)}}, expected {length}")',
        f"        x = {crc_expr}",
        f"        if x != data[{spec.crc_byte}]:",
        "            n_crc += 1",
        f'            raise _CrcError(_name, _fid, f"CRC 0x{{data[{spec.crc_byte}]:02X}}, '
        'computed 0x{x:02X}")',
        f"        c = {counter_expr}",
    ]
    if spec.per_source_e2e:
        key = _raw_from_data(spec.signals[SOURCE_SIGNAL])
        check += [f"        k = {key}", "        last = lasts.get(k, -1)"]
        store, state_init, reset_body = "lasts[k] = c", "    lasts = {}", "        lasts.clear()"
        nonlocal_reset = ""
    else:
        store, state_init, reset_body = "last = c", "    last = -1", "        last = -1"
        nonlocal_reset = "        nonlocal last"
    check += [
        "        if last >= 0:",
        "            d = (c - last) & 15",
        "            if d == 0:",
        "                n_stale += 1",
        '                raise _StaleCounterError(_name, _fid, f"counter {c} repeated")',
        f"            if d > {max_jump}:",
        "                n_jump += 1",
        "                p = last",
        f"                {store}",
        f'                m = f"counter jumped {{p}} -> {{c}} (max step {max_jump})"',
        "                raise _CounterJumpError(_name, _fid, m)",
        f"        {store}",
    ]
    if struct_line:
        check.append(struct_line)
    check += [*range_checks, "        n_ok += 1"]
    check.append(f"        return ({', '.join(values)},)")
    source = "\n".join(
        [
            "def _make():",
            state_init,
            "    n_ok = n_dlc = n_crc = n_stale = n_jump = n_value = 0",
            "    def unpack(data):",
            *check,
            "    def counts():",
            "        return (n_ok, n_dlc, n_crc, n_stale, n_jump, n_value)",
            "    def reset():",
            *([nonlocal_reset] if nonlocal_reset else []),
            reset_body,
            "    def clear_counts():",
            "        nonlocal n_ok, n_dlc, n_crc, n_stale, n_jump, n_value",
            "        n_ok = n_dlc = n_crc = n_stale = n_jump = n_value = 0",
            "    return unpack, counts, reset, clear_counts",
        ]
    )
    unpack, counts, reset, clear_counts = _compile(source, namespace, f"unpack {spec.name}")
    return unpack, counts, reset, clear_counts, source


# ---------------------------------------------------------------- sender


class MessageEncoder:
    """Sender side of one message: owns the alive counter, computes the CRC.

    Attributes:
        pack: ``pack(*values) -> bytes``, the fast path; values are physical,
            in :attr:`fields` order (the typed field order).
        source: the generated Python source of ``pack``.
    """

    __slots__ = (
        "_get_counter",
        "_set_counter",
        "_spec",
        "_typed",
        "pack",
        "saturate",
        "source",
    )

    def __init__(
        self, spec: MessageSpec, typed: type[tuple[Any, ...]] | None, saturate: bool
    ) -> None:
        self._spec = spec
        self._typed = typed
        self.saturate = saturate
        limits = [spec.signals[name] for name in spec.fields]

        def out_of_range(index: int, value: float) -> float:
            sig = limits[index]
            if saturate and sig.choices is None and not math.isnan(value):
                return sig.minimum if value < sig.minimum else sig.maximum
            unit = f" {sig.unit}" if sig.unit else ""
            raise SignalRangeError(
                f"{spec.name}.{sig.name}: {value!r} outside [{sig.minimum!r}, "
                f"{sig.maximum!r}]{unit}"
            )

        self.pack, self._get_counter, self._set_counter, self.source = _generate_packer(
            spec, out_of_range
        )

    @property
    def name(self) -> str:
        return self._spec.name

    @property
    def frame_id(self) -> int:
        return self._spec.frame_id

    @property
    def length(self) -> int:
        return self._spec.length

    @property
    def fields(self) -> tuple[str, ...]:
        """DBC signal names taken by :attr:`pack`, in order."""
        return self._spec.fields

    @property
    def cycle_time_s(self) -> float | None:
        return self._spec.cycle_time_s

    @property
    def counter(self) -> int:
        """Alive counter the next frame will carry."""
        return int(self._get_counter())

    def reset(self, counter: int = 0) -> None:
        """Set the counter the next frame will carry (0..15)."""
        if not 0 <= counter <= 15:
            raise ValueError(f"counter must be in 0..15, not {counter}")
        self._set_counter(counter)

    def encode(self, value: TypedValue | Values) -> bytes:
        """Encode a typed value (or a plain tuple in :attr:`fields` order)."""
        typed = self._typed
        if typed is not None and type(value) is not tuple and not isinstance(value, typed):
            raise TypeError(f"{self.name} encodes {typed.__name__}, not {type(value).__name__}")
        return self.pack(*value)

    def __repr__(self) -> str:
        return f"MessageEncoder({self.name!r}, frame_id=0x{self.frame_id:03X})"


# ---------------------------------------------------------------- receiver


@dataclass(frozen=True)
class MessageStats:
    """Frame counts of one message at one receiver."""

    accepted: int = 0
    dlc: int = 0
    crc: int = 0
    stale: int = 0
    counter_jump: int = 0
    value: int = 0  # a signal outside its DBC range

    @property
    def rejected(self) -> int:
        return self.dlc + self.crc + self.stale + self.counter_jump + self.value


@dataclass(frozen=True)
class ReceiverStats:
    """Snapshot of a receiver's counts: accepted frames and rejections by reason.

    ``value`` counts frames that passed E2E but carry a signal outside its
    DBC range (rejected by every unpacker, not in ``accepted``) or a value
    outside its value table in typed decoding (:class:`SignalValueError`; those
    are also in ``accepted``).
    """

    accepted: int
    dlc: int
    crc: int
    stale: int
    counter_jump: int
    unknown_id: int
    value: int
    per_message: Mapping[str, MessageStats] = field(default_factory=dict)

    @property
    def rejected(self) -> int:
        return self.dlc + self.crc + self.stale + self.counter_jump + self.unknown_id + self.value

    def by_reason(self) -> dict[str, int]:
        return {
            "dlc": self.dlc,
            "crc": self.crc,
            "stale": self.stale,
            "counter_jump": self.counter_jump,
            "unknown_id": self.unknown_id,
            "value": self.value,
        }


class _RxEntry(NamedTuple):
    spec: MessageSpec
    unpack: Callable[[Any], Values]
    counts: Callable[[], tuple[int, ...]]
    reset: Callable[[], None]
    clear_counts: Callable[[], None]
    convert: Callable[[Values], Any]
    source: str


def _make_converter(
    spec: MessageSpec, contract: _Contract | None
) -> Callable[[Values], TypedValue | dict[str, Any]]:
    if contract is None:
        fields = spec.fields

        def as_dict(values: Values) -> dict[str, Any]:
            return dict(zip(fields, values, strict=True))

        return as_dict

    make = contract.typed._make  # type: ignore[attr-defined]
    enums = [e for _, e in contract.fields]
    name, fid = spec.name, spec.frame_id

    def convert(values: Values) -> TypedValue:
        try:
            return make([v if e is None else e(v) for e, v in zip(enums, values, strict=True)])
        except ValueError as exc:
            raise SignalValueError(name, fid, str(exc)) from None

    return convert


class Receiver:
    """Receiver side: per-message E2E state, dispatch on arbitration ID, counts.

    Make one with :meth:`Codec.receiver`. ``unpack`` and ``unpacker`` are the
    fast path (plain tuples); ``decode`` returns typed values.
    """

    def __init__(
        self,
        specs: Iterable[MessageSpec],
        max_counter_jump: int,
        known_ids: Mapping[int, str],
    ) -> None:
        if not 1 <= max_counter_jump <= 15:
            raise ValueError(f"max_counter_jump must be in 1..15, not {max_counter_jump}")
        self.max_counter_jump = max_counter_jump
        self._entries: dict[str, _RxEntry] = {}
        self._dispatch: dict[int, tuple[str, Callable[[Any], Values]]] = {}
        self._convert: dict[str, Callable[[Values], Any]] = {}
        for spec in specs:
            unpack, counts, reset, clear, source = _generate_unpacker(spec, max_counter_jump)
            convert = _make_converter(spec, _CONTRACT.get(spec.name))
            self._entries[spec.name] = _RxEntry(spec, unpack, counts, reset, clear, convert, source)
            self._dispatch[spec.frame_id] = (spec.name, unpack)
            self._convert[spec.name] = convert
        self._known_ids = dict(known_ids)
        self._n_unknown = 0
        self._n_value = 0

    @property
    def message_names(self) -> tuple[str, ...]:
        return tuple(self._entries)

    def accepts(self, arbitration_id: int) -> bool:
        """True when frames with this ID are handled by this receiver."""
        return arbitration_id in self._dispatch

    def can_filters(self) -> list[dict[str, Any]]:
        """python-can ``can_filters`` that pass exactly the handled standard IDs."""
        return [
            {"can_id": e.spec.frame_id, "can_mask": 0x7FF, "extended": False}
            for e in self._entries.values()
        ]

    def _unknown(self, arbitration_id: int) -> UnknownIdError:
        self._n_unknown += 1
        name = self._known_ids.get(arbitration_id)
        detail = "ID not in the CAN database" if name is None else f"{name} not handled here"
        return UnknownIdError(None, arbitration_id, detail)

    def unpack(self, arbitration_id: int, data: bytes | bytearray) -> tuple[str, Values]:
        """E2E-check one frame and return ``(message_name, values)`` as a plain tuple.

        Raises:
            UnknownIdError, DlcError, CrcError, StaleCounterError, CounterJumpError.
        """
        try:
            name, unpack = self._dispatch[arbitration_id]
        except (KeyError, TypeError):
            raise self._unknown(arbitration_id) from None
        return name, unpack(data)

    def decode(
        self, arbitration_id: int, data: bytes | bytearray
    ) -> tuple[str, TypedValue | dict[str, Any]]:
        """Like :meth:`unpack`, returning a typed value (a dict for untyped messages).

        Raises:
            the errors of :meth:`unpack`, and SignalValueError for a value that
            is not in its value table.
        """
        name, values = self.unpack(arbitration_id, data)
        try:
            return name, self._convert[name](values)
        except SignalValueError:
            self._n_value += 1
            raise

    def unpacker(self, message_name: str) -> Callable[[bytes | bytearray], Values]:
        """The fastest path: ``f(data) -> values`` for one message (ID already known)."""
        return self._entry(message_name).unpack

    def source(self, message_name: str) -> str:
        """Generated Python source of a message's unpacker (for inspection)."""
        return self._entry(message_name).source

    def _entry(self, message_name: str) -> _RxEntry:
        try:
            return self._entries[message_name]
        except KeyError:
            raise ProtocolError(
                f"receiver does not handle {message_name!r} (handles {', '.join(self._entries)})"
            ) from None

    def reset(self, message_name: str | None = None) -> None:
        """Forget the E2E counter state (all messages, or one): next frame is a first frame."""
        entries = self._entries.values() if message_name is None else [self._entry(message_name)]
        for entry in entries:
            entry.reset()

    def clear_stats(self) -> None:
        for entry in self._entries.values():
            entry.clear_counts()
        self._n_unknown = 0
        self._n_value = 0

    @property
    def stats(self) -> ReceiverStats:
        """A snapshot of the counts (cheap, but not meant for every frame)."""
        per = {name: MessageStats(*e.counts()) for name, e in self._entries.items()}
        return ReceiverStats(
            accepted=sum(s.accepted for s in per.values()),
            dlc=sum(s.dlc for s in per.values()),
            crc=sum(s.crc for s in per.values()),
            stale=sum(s.stale for s in per.values()),
            counter_jump=sum(s.counter_jump for s in per.values()),
            unknown_id=self._n_unknown,
            value=self._n_value + sum(s.value for s in per.values()),
            per_message=per,
        )


# ---------------------------------------------------------------- loading


def default_dbc_path() -> Path:
    """Path of the packaged DBC (``dadhil/data/dadhil.dbc``).

    In a source checkout this is a symlink to ``dbc/dadhil.dbc``; in a wheel
    it is a copy of it.
    """
    return Path(str(importlib.resources.files("dadhil").joinpath("data", "dadhil.dbc")))


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _signal_spec(sig: Any) -> SignalSpec:
    conv = sig.conversion
    scale, offset = conv.scale, conv.offset
    length, signed = int(sig.length), bool(sig.is_signed)
    raw_lo = -(1 << (length - 1)) if signed else 0
    raw_hi = (1 << (length - 1)) - 1 if signed else (1 << length) - 1
    ends = sorted((raw_lo * scale + offset, raw_hi * scale + offset))
    minimum = ends[0] if sig.minimum is None else sig.minimum
    maximum = ends[1] if sig.maximum is None else sig.maximum
    choices = None
    if sig.choices:
        choices = {int(raw): str(name) for raw, name in sig.choices.items()}
    return SignalSpec(
        name=sig.name,
        start=int(sig.start),
        length=length,
        signed=signed,
        scale=scale,
        offset=offset,
        minimum=minimum,
        maximum=maximum,
        unit=sig.unit or "",
        choices=choices,
        comment=sig.comment,
    )


def _check_layout(msg: Any, problems: list[str]) -> MessageSpec | None:
    """Check what the fast codec needs of any message; return its spec or None."""
    where = f"message {msg.name}"
    before = len(problems)
    if msg.is_extended_frame or msg.frame_id > 0x7FF:
        problems.append(f"{where}: extended ID 0x{msg.frame_id:X} (only 11-bit IDs)")
    if msg.is_fd or msg.length != _FRAME_LENGTH:
        problems.append(f"{where}: length {msg.length}, expected {_FRAME_LENGTH} (classic CAN)")
    if msg.is_multiplexed():
        problems.append(f"{where}: multiplexed messages are not supported")
    signals: dict[str, SignalSpec] = {}
    for sig in msg.signals:
        before_signal = len(problems)
        if sig.byte_order != "little_endian":
            problems.append(f"{where}: signal {sig.name} is big-endian (Intel only)")
        if sig.is_float:
            problems.append(f"{where}: signal {sig.name} is a float (integers only)")
        if sig.conversion.scale == 0:
            problems.append(f"{where}: signal {sig.name} has scale 0")
        if len(problems) > before_signal:
            continue
        spec = _signal_spec(sig)
        lo = round((spec.minimum - spec.offset) / spec.scale)
        hi = round((spec.maximum - spec.offset) / spec.scale)
        if not (spec.raw_min <= min(lo, hi) and max(lo, hi) <= spec.raw_max):
            problems.append(
                f"{where}: signal {sig.name} range [{spec.minimum}|{spec.maximum}] does not "
                f"fit {spec.length} {'signed' if spec.signed else 'unsigned'} bits"
            )
        signals[sig.name] = spec
    counter = signals.get(COUNTER_SIGNAL)
    crc = signals.get(CRC_SIGNAL)
    if counter is None or crc is None:
        missing = [n for n, s in ((COUNTER_SIGNAL, counter), (CRC_SIGNAL, crc)) if s is None]
        problems.append(f"{where}: missing E2E signal(s) {', '.join(missing)}")
    else:
        if counter.length != _COUNTER_BITS or counter.signed or not counter.is_identity:
            problems.append(f"{where}: Counter must be a plain unsigned 4-bit signal")
        elif counter.start // 8 != (counter.start + 3) // 8:
            problems.append(f"{where}: Counter must lie within one byte")
        if crc.length != 8 or crc.start % 8 or crc.signed or not crc.is_identity:
            problems.append(f"{where}: CRC must be a plain unsigned byte-aligned 8-bit signal")
    if len(problems) > before or counter is None or crc is None:
        return None
    contract = _CONTRACT.get(msg.name)
    if contract is not None:
        fields = tuple(name for name, _ in contract.fields)
    else:
        fields = tuple(s.name for s in msg.signals if s.name not in (COUNTER_SIGNAL, CRC_SIGNAL))
    senders = frozenset(msg.senders)
    cycle = msg.cycle_time
    return MessageSpec(
        name=msg.name,
        frame_id=int(msg.frame_id),
        length=int(msg.length),
        senders=senders,
        receivers=frozenset(msg.receivers),
        cycle_time_ms=int(cycle) if cycle else None,
        signals=signals,
        fields=fields,
        counter=counter,
        crc_byte=crc.start // 8,
        comment=msg.comment,
        per_source_e2e=len(senders) > 1 and SOURCE_SIGNAL in signals,
    )


def _check_contract(
    name: str, msg: Any, spec: MessageSpec | None, contract: _Contract, problems: list[str]
) -> None:
    where = f"message {name}"
    present = {s.name for s in msg.signals}
    missing = [s for s in required_signals(name) if s not in present]
    if missing:
        problems.append(f"{where}: missing signal(s) {', '.join(missing)}")
    senders = frozenset(msg.senders)
    if contract.any_sender:
        if not contract.senders <= senders:
            lack = ", ".join(sorted(contract.senders - senders))
            problems.append(f"{where}: must be sendable by every node, missing sender(s) {lack}")
    elif senders != contract.senders:
        problems.append(
            f"{where}: sender(s) {', '.join(sorted(senders)) or 'none'}, "
            f"expected {', '.join(sorted(contract.senders))}"
        )
    lack_rx = contract.receivers - frozenset(msg.receivers)
    if lack_rx:
        problems.append(f"{where}: missing receiver(s) {', '.join(sorted(lack_rx))}")
    cycle = msg.cycle_time
    if contract.cyclic and not cycle:
        problems.append(f"{where}: cyclic message without a GenMsgCycleTime")
    if msg.length != _FRAME_LENGTH:
        return  # already reported by the layout check
    if spec is None or missing:
        return
    for sig_name, enum_cls in contract.fields:
        if enum_cls is None:
            continue
        table = dict(spec.signals[sig_name].choices or {})
        expected = {int(m.value): m_name for m_name, m in enum_cls.__members__.items()}
        if table != expected:
            problems.append(
                f"{where}: signal {sig_name} value table {table} does not match "
                f"dadhil.protocol.codec.{enum_cls.__name__} {expected}"
            )


class Codec:
    """The checked CAN database and the factory of encoders and receivers.

    Attributes:
        path: where the DBC came from (used in every error message).
        database: the cantools database (for tools; not needed on the fast path).
        messages: every message of the DBC by name, as :class:`MessageSpec`.
        nodes: the DBC node names.
    """

    def __init__(self, database: Any, path: str) -> None:
        self.path = path
        self.database = database
        problems: list[str] = []
        specs: dict[str, MessageSpec] = {}
        by_name = {m.name: m for m in database.messages}
        for msg in database.messages:
            spec = _check_layout(msg, problems)
            if spec is not None:
                specs[msg.name] = spec
        for name, contract in _CONTRACT.items():
            msg = by_name.get(name)
            if msg is None:
                problems.append(f"message {name}: missing")
                continue
            _check_contract(name, msg, specs.get(name), contract, problems)
        if problems:
            raise DbcContractError(f"{path}: " + "; ".join(_one_line(p) for p in problems))
        self.messages: Mapping[str, MessageSpec] = specs
        self.nodes: tuple[str, ...] = tuple(node.name for node in database.nodes)
        self._by_id = {spec.frame_id: spec for spec in specs.values()}

    # ------------------------------------------------------------ construction

    @classmethod
    def load(cls, path: str | Path | None = None) -> Codec:
        """Load and check a DBC (default: the packaged ``dadhil.dbc``).

        Raises:
            ConfigError: the file cannot be read or parsed (strict cantools).
            DbcContractError: it parses but breaks the dadhil contract.
        """
        where = default_dbc_path() if path is None else Path(path)
        text = read_text(where, "CAN database", encoding="cp1252")  # cantools' DBC default
        return cls.from_string(text, source=str(where))

    @classmethod
    def from_string(cls, text: str, source: str = "<string>") -> Codec:
        """Load and check DBC text; ``source`` names it in error messages."""
        try:
            database = cantools.database.load_string(text, database_format="dbc", strict=True)
        except Exception as exc:  # cantools raises parser, strictness and value errors
            raise ConfigError(
                f"{source}: cannot parse CAN database: {_one_line(str(exc)) or type(exc).__name__}"
            ) from None
        return cls(database, source)

    # ------------------------------------------------------------ look-ups

    def message(self, name: str) -> MessageSpec:
        try:
            return self.messages[name]
        except KeyError:
            raise ProtocolError(f"{self.path}: no message named {name!r}") from None

    def message_by_id(self, frame_id: int) -> MessageSpec:
        try:
            return self._by_id[frame_id]
        except KeyError:
            raise UnknownIdError(None, frame_id, f"not in {self.path}") from None

    def frame_id(self, name: str) -> int:
        return self.message(name).frame_id

    def cycle_time_s(self, name: str) -> float | None:
        """GenMsgCycleTime of a message in seconds; None for event messages."""
        return self.message(name).cycle_time_s

    def counter_reader(self, message_name: str) -> Callable[[bytes | bytearray], int]:
        """The alive counter of a frame of ``message_name``, read without any check.

        For gap accounting after the E2E check has passed (how many frames were
        lost in between); the bit position comes from the DBC.
        """
        sig = self.message(message_name).counter
        shift, mask = sig.start, (1 << sig.length) - 1

        def read(data: bytes | bytearray) -> int:
            return (int.from_bytes(data, "little") >> shift) & mask

        return read

    def limits(self, message_name: str, signal_name: str) -> tuple[float, float]:
        """Physical encode range ``(min, max)`` of a signal, from the DBC."""
        sig = self._signal(message_name, signal_name)
        return sig.minimum, sig.maximum

    def _signal(self, message_name: str, signal_name: str) -> SignalSpec:
        spec = self.message(message_name)
        try:
            return spec.signals[signal_name]
        except KeyError:
            raise ProtocolError(
                f"{self.path}: message {message_name} has no signal {signal_name!r}"
            ) from None

    def _check_node(self, node: str) -> None:
        if node not in self.nodes:
            raise ProtocolError(
                f"{self.path}: no node named {node!r} (nodes: {', '.join(self.nodes)})"
            )

    # ------------------------------------------------------------ factories

    def encoder(self, message_name: str, *, saturate: bool = False) -> MessageEncoder:
        """A sender for one message, with its own alive counter (starting at 0)."""
        spec = self.message(message_name)
        contract = _CONTRACT.get(message_name)
        return MessageEncoder(spec, contract.typed if contract else None, saturate)

    def encoders(self, node: str, *, saturate: bool = False) -> dict[str, MessageEncoder]:
        """Senders for every message ``node`` may send, by message name."""
        self._check_node(node)
        return {
            name: self.encoder(name, saturate=saturate)
            for name, spec in self.messages.items()
            if node in spec.senders
        }

    def receiver(
        self,
        node: str | Iterable[str] | None = None,
        *,
        messages: Iterable[str] | None = None,
        max_counter_jump: int = DEFAULT_MAX_COUNTER_JUMP,
    ) -> Receiver:
        """A receiver with fresh E2E state.

        Args:
            node: node name(s) whose received messages to handle (DBC signal
                receivers); ``None`` with ``messages=None`` handles every message.
            messages: explicit message names instead of (or on top of) ``node``.
            max_counter_jump: largest accepted counter step (1..15).
        """
        chosen: dict[str, MessageSpec] = {}
        if node is not None:
            nodes = [node] if isinstance(node, str) else list(node)
            for one in nodes:
                self._check_node(one)
            for name, spec in self.messages.items():
                if spec.receivers & set(nodes):
                    chosen[name] = spec
        if messages is not None:
            for name in messages:
                chosen[name] = self.message(name)
        if node is None and messages is None:
            chosen = dict(self.messages)
        known = {spec.frame_id: name for name, spec in self.messages.items()}
        return Receiver(chosen.values(), max_counter_jump, known)

    def __repr__(self) -> str:
        return f"Codec({self.path!r}, {len(self.messages)} messages)"
