"""The E2E codec at run time: encoders and receivers of the checked DBC's messages.

What it is for
    :class:`Codec` is the checked DBC (:mod:`dadhil.protocol.dbc`) and the factory of the
    objects both nodes use on the bus: each side asks for a :class:`MessageEncoder` per
    message it sends and one :class:`Receiver` for the messages it receives. Their fast
    path is generated from the DBC once per load as a module file
    (:mod:`dadhil.protocol.codegen`), so a 1 kHz control loop can afford it.

E2E protection (AUTOSAR E2E profile 1 style, docs/design.md §4.3)
    Every frame carries a 4-bit alive ``Counter`` and a ``CRC`` byte
    (:mod:`dadhil.protocol.crc`). An encoder owns its counter (0, then one up per encoded
    frame). A receiver keeps the last accepted counter per message (per ``Source`` for
    ESTOP) and rejects, each with its own :mod:`dadhil.protocol.errors` class and count
    (:attr:`Receiver.stats`), a wrong DLC, a bad CRC, a repeated counter, a step beyond
    ``max_counter_jump`` and a value outside its DBC range; the first frame after
    creation or :meth:`Receiver.reset` is accepted with any counter.

Encoding out of range
    Values are physical (SI as in the DBC units). A value outside its signal's DBC range,
    or NaN, raises ``SignalRangeError``; an encoder made with ``saturate=True`` clamps
    instead (value-table signals and NaN still raise). Rounding follows cantools:
    ``round((value - offset) / scale)``.

Typed API and fast API
    ``MessageEncoder.encode(DriveCommand(...))`` and ``Receiver.decode(id, data)`` speak
    the typed values of :mod:`dadhil.protocol.values`. ``MessageEncoder.pack(*values)``,
    ``Receiver.unpack(id, data)`` and ``Receiver.unpacker(name)`` speak plain tuples in the
    same field order and are what a real-time loop should call.

Limits
    The decoder looks at the arbitration ID only: filter extended, remote and error frames
    before calling it. Encoders and receivers hold state and are not thread-safe: one per
    thread. No clock: a receiver cannot know that a sender went silent, so the caller's
    watchdog calls :meth:`Receiver.reset` when it declares a timeout.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from dadhil.errors import ProtocolError
from dadhil.protocol import codegen
from dadhil.protocol.dbc import CONTRACT, CheckedDbc, Contract, MessageSpec, SignalSpec
from dadhil.protocol.errors import SignalRangeError, SignalValueError, UnknownIdError
from dadhil.protocol.values import TypedValue, Values

__all__ = [
    "DEFAULT_MAX_COUNTER_JUMP",
    "Codec",
    "MessageEncoder",
    "MessageStats",
    "Receiver",
    "ReceiverStats",
]

DEFAULT_MAX_COUNTER_JUMP = 3
"""Largest accepted counter step: up to two lost frames in a row are tolerated."""


# ---------------------------------------------------------------- sender


class MessageEncoder:
    """Sender side of one message: owns the alive counter, computes the CRC.

    Attributes:
        pack: ``pack(*values) -> bytes``, the fast path; values are physical,
            in :attr:`fields` order (the typed field order). It is a function of the
            generated module (:mod:`dadhil.protocol.codegen`).
    """

    __slots__ = (
        "_get_counter",
        "_set_counter",
        "_spec",
        "_typed",
        "pack",
        "saturate",
    )

    def __init__(
        self,
        spec: MessageSpec,
        typed: type[tuple[Any, ...]] | None,
        saturate: bool,
        generated: codegen.GeneratedModule,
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

        self.pack, self._get_counter, self._set_counter = generated.packer(
            spec.frame_id, out_of_range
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
    get_last: Callable[[], Any]
    set_last: Callable[[Any], None]


def _make_converter(
    spec: MessageSpec, contract: Contract | None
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
        generated: codegen.GeneratedModule,
    ) -> None:
        if not 1 <= max_counter_jump <= 15:
            raise ValueError(f"max_counter_jump must be in 1..15, not {max_counter_jump}")
        self.max_counter_jump = max_counter_jump
        self._entries: dict[str, _RxEntry] = {}
        self._dispatch: dict[int, tuple[str, Callable[[Any], Values]]] = {}
        self._convert: dict[str, Callable[[Values], Any]] = {}
        for spec in specs:
            unpack, counts, reset, clear, get_last, set_last = generated.unpacker(
                spec.frame_id, max_counter_jump
            )
            convert = _make_converter(spec, CONTRACT.get(spec.name))
            self._entries[spec.name] = _RxEntry(
                spec, unpack, counts, reset, clear, convert, get_last, set_last
            )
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

    def e2e_state(self, message_name: str) -> Any:
        """The E2E state of one message: its last accepted counter (-1: none yet; a dict
        by source for a per-source message). With :meth:`restore_e2e_state`, the state
        moves to another implementation of the same checks and back (the emulator's
        compiled kernel, :mod:`firmware_sim.kernel`)."""
        return self._entry(message_name).get_last()

    def restore_e2e_state(self, message_name: str, state: Any) -> None:
        """Set the E2E state of one message, as :meth:`e2e_state` returned it."""
        self._entry(message_name).set_last(state)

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


class Codec:
    """The checked CAN database and the factory of encoders and receivers.

    Attributes:
        dbc: the checked DBC (text, cantools database, message specs).
        path: where the DBC came from (used in every error message).
        database: the cantools database (for tools; not needed on the fast path).
        messages: every message of the DBC by name, as :class:`MessageSpec`.
        nodes: the DBC node names.
        generated: the generated module of its fast path, with its file
            (``generated.path``; None when it could only be compiled in memory).
    """

    def __init__(self, dbc: CheckedDbc) -> None:
        self.dbc = dbc
        self.path = dbc.path
        self.database = dbc.database
        self.messages: Mapping[str, MessageSpec] = dbc.messages
        self.nodes: tuple[str, ...] = dbc.nodes
        self.generated = codegen.load(dbc)
        self._by_id = {spec.frame_id: spec for spec in dbc.messages.values()}

    # ------------------------------------------------------------ construction

    @classmethod
    def load(cls, path: str | Path | None = None) -> Codec:
        """Load and check a DBC (default: the packaged ``dadhil.dbc``).

        Raises:
            ConfigError: the file cannot be read or parsed (strict cantools).
            DbcContractError: it parses but breaks the dadhil contract.
        """
        return cls(CheckedDbc.load(path))

    @classmethod
    def from_string(cls, text: str, source: str = "<string>") -> Codec:
        """Load and check DBC text; ``source`` names it in error messages."""
        return cls(CheckedDbc.from_string(text, source))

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

    def messages_between(self, first: int, last: int) -> list[str]:
        """The DBC's messages whose ID is in ``first..last``, in the DBC's order."""
        return [name for name in self.messages if first <= self.frame_id(name) <= last]

    def id_clash(self, first: int, last: int) -> str:
        """Which of the DBC's messages take IDs ``first..last``, as a line's end
        (``"IDs 0x100..0x11F hold DRV1_CMD, DRV2_CMD of the DBC"``); ``""``: none."""
        clash = self.messages_between(first, last)
        if not clash:
            return ""
        return f"IDs 0x{first:03X}..0x{last:03X} hold {', '.join(clash)} of the DBC"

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
        contract = CONTRACT.get(message_name)
        typed = contract.typed if contract else None
        return MessageEncoder(spec, typed, saturate, self.generated)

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
        return Receiver(chosen.values(), max_counter_jump, known, self.generated)

    def __repr__(self) -> str:
        return f"Codec({self.path!r}, {len(self.messages)} messages)"
