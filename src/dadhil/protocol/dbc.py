"""The DBC as dadhil reads it: the contract every dadhil DBC must meet, and its checked model.

What it is for
    The DBC (``dbc/dadhil.dbc``, shipped as ``dadhil/data/dadhil.dbc``) is the only home of
    frame IDs, signal layouts, scales, ranges and cycle times. :class:`CheckedDbc` parses it
    once with cantools (strict) and checks two things: what the fast codec needs of every
    message (classic 8-byte frames, 11-bit IDs, integer little-endian signals, no
    multiplexing, a 4-bit ``Counter`` and a byte-aligned ``CRC``), and the contract the rest
    of dadhil relies on for the required messages (names, signals, senders, receivers,
    cycle times, value tables equal to the enums of :mod:`dadhil.protocol.values`). Any
    breach raises :class:`~dadhil.protocol.errors.DbcContractError` naming the file and
    every message at fault. The result is a plain model, :class:`MessageSpec` and
    :class:`SignalSpec`, that code generation (:mod:`dadhil.protocol.codegen`) and the
    runtime (:mod:`dadhil.protocol.codec`) read; neither needs cantools after this.

Limits
    Pure apart from reading the one file it is given. Float, big-endian, multiplexed and
    extended-ID messages are refused, not skipped. See docs/design.md §4.1.
"""

from __future__ import annotations

import enum
import hashlib
import importlib.resources
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import cantools.database

from dadhil.errors import ConfigError
from dadhil.files import read_text
from dadhil.protocol.errors import DbcContractError
from dadhil.protocol.values import (
    ControllerState,
    DriveCommand,
    DriveFault,
    DriveMode,
    DriveState,
    DriveStatus,
    EncoderPosition,
    EncoderStatus,
    Estop,
    EstopReason,
    Heartbeat,
    Node,
)

__all__ = [
    "CONTRACT",
    "COUNTER_SIGNAL",
    "CRC_SIGNAL",
    "REQUIRED_MESSAGES",
    "SOURCE_SIGNAL",
    "CheckedDbc",
    "Contract",
    "MessageSpec",
    "SignalSpec",
    "default_dbc_path",
    "required_signals",
]

COUNTER_SIGNAL = "Counter"
CRC_SIGNAL = "CRC"
SOURCE_SIGNAL = "Source"
_FRAME_LENGTH = 8  # classic CAN, every dadhil frame (a contract, not a layout)
_COUNTER_BITS = 4


# ---------------------------------------------------------------- the contract

_ALL_NODES = frozenset({"CTRL", "DRV1", "DRV2", "ENC"})


class Contract(NamedTuple):
    """What dadhil requires of one message, and the typed value it is decoded into."""

    senders: frozenset[str]
    """Exact senders, or the minimum set when ``any_sender``."""
    receivers: frozenset[str]
    """At least these."""
    cyclic: bool
    typed: type[tuple[Any, ...]]
    fields: tuple[tuple[str, type[enum.IntEnum] | type[enum.IntFlag] | None], ...]
    """Value signals in typed field order, each with the enum of its value table."""
    any_sender: bool = False


_DRIVE_CMD_FIELDS = (("Torque", None), ("Mode", DriveMode))
_DRIVE_STATUS_FIELDS = (
    ("State", DriveState),
    ("Fault", DriveFault),
    ("TorqueMeas", None),
    ("MotorVel", None),
)

CONTRACT: Mapping[str, Contract] = {
    "ESTOP": Contract(
        _ALL_NODES,
        _ALL_NODES,
        False,
        Estop,
        (("Source", Node), ("Reason", EstopReason)),
        any_sender=True,
    ),
    "DRV1_CMD": Contract(
        frozenset({"CTRL"}), frozenset({"DRV1"}), True, DriveCommand, _DRIVE_CMD_FIELDS
    ),
    "DRV2_CMD": Contract(
        frozenset({"CTRL"}), frozenset({"DRV2"}), True, DriveCommand, _DRIVE_CMD_FIELDS
    ),
    "ENC_POS": Contract(
        frozenset({"ENC"}),
        frozenset({"CTRL"}),
        True,
        EncoderPosition,
        (("Position", None), ("Velocity", None), ("Status", EncoderStatus)),
    ),
    "DRV1_STATUS": Contract(
        frozenset({"DRV1"}), frozenset({"CTRL"}), True, DriveStatus, _DRIVE_STATUS_FIELDS
    ),
    "DRV2_STATUS": Contract(
        frozenset({"DRV2"}), frozenset({"CTRL"}), True, DriveStatus, _DRIVE_STATUS_FIELDS
    ),
    "CTRL_HEARTBEAT": Contract(
        frozenset({"CTRL"}),
        frozenset({"DRV1", "DRV2"}),
        True,
        Heartbeat,
        (("State", ControllerState),),
    ),
}

REQUIRED_MESSAGES: tuple[str, ...] = tuple(CONTRACT)
"""Names of the messages every dadhil DBC must define."""


def required_signals(message_name: str) -> tuple[str, ...]:
    """Return the contract signal names of a required message (E2E signals last)."""
    return (*(name for name, _ in CONTRACT[message_name].fields), COUNTER_SIGNAL, CRC_SIGNAL)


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


# ---------------------------------------------------------------- checked DBC


@dataclass(frozen=True, eq=False)
class CheckedDbc:
    """A DBC that parsed and met the contract.

    Attributes:
        path: where it came from (named in every error message).
        text: its text, as parsed (the codec's generated module is keyed by it).
        database: the cantools database (for tools; not needed on the fast path).
        messages: every message by name, as :class:`MessageSpec`.
        nodes: the DBC node names.
    """

    path: str
    text: str
    database: Any
    messages: Mapping[str, MessageSpec]
    nodes: tuple[str, ...]

    @property
    def sha256(self) -> str:
        """Hex SHA-256 of :attr:`text` (UTF-8)."""
        return hashlib.sha256(self.text.encode("utf-8", "surrogatepass")).hexdigest()

    @classmethod
    def load(cls, path: str | Path | None = None) -> CheckedDbc:
        """Read, parse and check a DBC file (default: the packaged ``dadhil.dbc``).

        Raises:
            ConfigError: the file cannot be read or parsed (strict cantools).
            DbcContractError: it parses but breaks the dadhil contract.
        """
        where = default_dbc_path() if path is None else Path(path)
        text = read_text(where, "CAN database", encoding="cp1252")  # cantools' DBC default
        return cls.from_string(text, source=str(where))

    @classmethod
    def from_string(cls, text: str, source: str = "<string>") -> CheckedDbc:
        """Parse and check DBC text; ``source`` names it in error messages."""
        try:
            database = cantools.database.load_string(text, database_format="dbc", strict=True)
        except Exception as exc:  # cantools raises parser, strictness and value errors
            raise ConfigError(
                f"{source}: cannot parse CAN database: {_one_line(str(exc)) or type(exc).__name__}"
            ) from None
        return cls(source, text, database, _check(database, source), _node_names(database))


def default_dbc_path() -> Path:
    """Path of the packaged DBC (``dadhil/data/dadhil.dbc``).

    In a source checkout this is a symlink to ``dbc/dadhil.dbc``; in a wheel
    it is a copy of it.
    """
    return Path(str(importlib.resources.files("dadhil").joinpath("data", "dadhil.dbc")))


def _node_names(database: Any) -> tuple[str, ...]:
    return tuple(node.name for node in database.nodes)


def _check(database: Any, path: str) -> dict[str, MessageSpec]:
    """Every message's spec; raises DbcContractError listing every breach."""
    problems: list[str] = []
    specs: dict[str, MessageSpec] = {}
    by_name = {m.name: m for m in database.messages}
    for msg in database.messages:
        spec = _check_layout(msg, problems)
        if spec is not None:
            specs[msg.name] = spec
    for name, contract in CONTRACT.items():
        msg = by_name.get(name)
        if msg is None:
            problems.append(f"message {name}: missing")
            continue
        _check_contract(name, msg, specs.get(name), contract, problems)
    if problems:
        raise DbcContractError(f"{path}: " + "; ".join(_one_line(p) for p in problems))
    return specs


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
    contract = CONTRACT.get(msg.name)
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
    name: str, msg: Any, spec: MessageSpec | None, contract: Contract, problems: list[str]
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
                f"{enum_cls.__module__}.{enum_cls.__qualname__} {expected}"
            )
