"""What an emulator run reports: typed, frozen, and its JSON form (``--json``).

:class:`EmulatorSummary` is what :meth:`firmware_sim.emulator.Emulator.run`
returns and what a parent process (``dadhil hil``) reads back from the child's
``--json`` file: :meth:`EmulatorSummary.to_dict` gives the JSON object, key for
key, and :meth:`EmulatorSummary.from_dict` rebuilds the summary from it, exactly
(``from_dict(s.to_dict()) == s``). :class:`RigCounts` is the part the rig's core
counts in plant time (:meth:`firmware_sim.rig.Rig.summary`); in the JSON
its keys sit at the top level, between ``plant_step_s`` and ``send_errors``.

Pure data: no clock, no bus, no files. Every part's ``to_dict`` / ``from_dict``
is one generic pair driven by its dataclass fields: a field is a JSON key and
value, read with the checker of its type, unless its metadata names another key
or a converter (enums by name, nested parts). ``from_dict`` checks the type of
every value and raises one :class:`ValueError` naming the key path
(``rejected.DRV1_CMD.crc``), as ``json.loads`` does for malformed text; it
converts nothing, so a value read back is the value written.

The drive profile: with ``odrive`` the two drives are ODrive axes, the JSON
says ``"profile": "odrive"`` (after ``scenario``) and ``axes`` (after
``gap_crossings_per_mesh``) holds an :class:`AxisReport` per drive (``DRV1``,
``DRV2``), while ``drives``, ``watchdog_trips`` and ``fault_trips`` (dadhil's
drive state machines) are empty. A dadhil-profile summary has neither key,
so its JSON is what it was before profiles existed; ``from_dict`` reads a
missing ``profile`` as ``"dadhil"`` and missing ``axes`` as none.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from typing import Any, NamedTuple, Self, TypeVar, get_type_hints

from dadhil.bus.realtime import Scheduling
from dadhil.protocol.odrive import AxisError, AxisState, ControlMode, InputMode
from dadhil.protocol.values import DriveState, fault_names

__all__ = [
    "AXIS_TRIP_CAUSES",
    "AxisReport",
    "DriveReport",
    "EmulatorSummary",
    "LagStats",
    "RealtimeReport",
    "Rejections",
    "RigCounts",
    "TransitionRecord",
    "WatchdogTrips",
    "axis_error_names",
    "format_summary",
]

_T = TypeVar("_T")
_E = TypeVar("_E", bound=enum.IntEnum)


# ---------------------------------------------------------------- reading JSON values


def _bad(path: str, what: str, value: Any) -> ValueError:
    return ValueError(f"emulator summary: {path}: expected {what}, not {value!r}")


def _obj(value: Any, path: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise _bad(path or "summary", "a JSON object", value)
    return value


def _get(d: Mapping[str, Any], key: str, path: str) -> Any:
    try:
        return d[key]
    except KeyError:
        raise ValueError(f"emulator summary: {path}{key}: missing") from None


def _int(value: Any, path: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _bad(path, "an integer", value)
    return value


def _num(value: Any, path: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _bad(path, "a number", value)
    return value


def _opt_num(value: Any, path: str) -> float | None:
    return None if value is None else _num(value, path)


def _str(value: Any, path: str) -> str:
    if not isinstance(value, str):
        raise _bad(path, "a string", value)
    return value


def _bool(value: Any, path: str) -> bool:
    if not isinstance(value, bool):
        raise _bad(path, "true or false", value)
    return value


def _scheduling(value: Any, path: str) -> Scheduling | None:
    if value is None:
        return None
    f = _Fields(value, path)
    return Scheduling(
        f("policy", _str), f("priority", _int), f("memory_locked", _bool), f("cpus", _ints)
    )


def _state(value: Any, path: str) -> DriveState:
    if not isinstance(value, str) or value not in DriveState.__members__:
        raise _bad(path, f"a drive state ({', '.join(DriveState.__members__)})", value)
    return DriveState[value]


def _member(kind: type[_E]) -> Callable[[Any, str], _E]:
    """A checker of an enum member written by its name (``"CLOSED_LOOP_CONTROL"``)."""

    def read(value: Any, path: str) -> _E:
        if not isinstance(value, str) or value not in kind.__members__:
            raise _bad(path, f"a {kind.__name__} ({', '.join(kind.__members__)})", value)
        return kind[value]

    return read


def _map(value: Any, path: str, item: Callable[[Any, str], _T]) -> dict[str, _T]:
    return {str(k): item(v, f"{path}.{k}") for k, v in _obj(value, path).items()}


def _list(value: Any, path: str) -> list[Any]:
    if not isinstance(value, list | tuple):
        raise _bad(path, "a JSON array", value)
    return list(value)


def _items(value: Any, path: str, item: Callable[[Any, str], _T]) -> tuple[_T, ...]:
    return tuple(item(v, f"{path}[{i}]") for i, v in enumerate(_list(value, path)))


def _counts(value: Any, path: str) -> dict[str, int]:
    return _map(value, path, _int)


def _counts_by(value: Any, path: str) -> dict[str, dict[str, int]]:
    return _map(value, path, _counts)


def _ints(value: Any, path: str) -> tuple[int, ...]:
    return _items(value, path, _int)


class _Fields:
    """The values of one JSON object, each read with its checker and named by its path."""

    def __init__(self, value: Any, path: str = "") -> None:
        self.d = _obj(value, path)
        self.prefix = f"{path}." if path else ""

    def __call__(self, key: str, read: Callable[[Any, str], _T]) -> _T:
        return read(_get(self.d, key, self.prefix), self.prefix + key)


# ---------------------------------------------------------------- fields <-> JSON


@dataclass(frozen=True)
class _Json:
    """How one field goes to JSON and back (its metadata under ``"json"``).

    ``write`` gives the JSON value, ``read(value, path)`` checks and rebuilds
    it (both None: by the field's type, :data:`_PLAIN`). ``key`` is the JSON
    key (None: the field's name). ``omit_default``: left out while it holds
    its default, and read as the default when missing. ``after``: written
    right after that key, not in field order. ``flatten``: a part whose keys
    sit in this object's, read from this same object.
    """

    write: Callable[[Any], Any] | None = None
    read: Callable[[Any, str], Any] | None = None
    key: str | None = None
    omit_default: bool = False
    after: str | None = None
    flatten: bool = False


def _same(value: _T) -> _T:
    return value


_PLAIN: dict[Any, tuple[Callable[[Any], Any], Callable[[Any, str], Any]]] = {
    int: (_same, _int),
    float: (_same, _num),
    float | None: (_same, _opt_num),
    str: (_same, _str),
    Mapping[str, int]: (dict, _counts),
    Mapping[str, Mapping[str, int]]: (lambda v: {k: dict(c) for k, c in v.items()}, _counts_by),
    tuple[int, ...]: (list, _ints),
}
"""Writer and reader of each field type that needs no metadata."""


def _json(**how: Any) -> dict[str, _Json]:
    """Field metadata: see :class:`_Json`."""
    return {"json": _Json(**how)}


def _enum(
    kind: type[_E], read: Callable[[Any, str], Any] | None = None, **how: Any
) -> dict[str, _Json]:
    """Metadata of a field holding an enum member, written by its name."""
    return _json(write=lambda v: v.name, read=read or _member(kind), **how)


def _part(kind: type[_Part], optional: bool = False, **how: Any) -> dict[str, _Json]:
    """Metadata of a field holding a part (``optional``: or None)."""

    def read(v: Any, p: str) -> Any:
        return None if optional and v is None else kind.from_dict(v, p)

    return _json(write=lambda v: None if v is None else v.to_dict(), read=read, **how)


def _parts_by_name(kind: type[_Part], **how: Any) -> dict[str, _Json]:
    """Metadata of a field holding parts by name (a JSON object of objects)."""
    return _json(
        write=lambda v: {name: part.to_dict() for name, part in v.items()},
        read=lambda v, p: _map(v, p, kind.from_dict),
        **how,
    )


def _parts_in_order(kind: type[_Part]) -> dict[str, _Json]:
    """Metadata of a field holding a tuple of parts (a JSON array of objects)."""
    return _json(
        write=lambda v: [part.to_dict() for part in v],
        read=lambda v, p: _items(v, p, kind.from_dict),
    )


class _Key(NamedTuple):
    """One field of a part as its JSON key, with everything filled in."""

    name: str
    key: str
    write: Callable[[Any], Any]
    read: Callable[[Any, str], Any]
    how: _Json
    default: Callable[[], Any]


_SPECS: dict[type, tuple[_Key, ...]] = {}


def _spec(kind: type) -> tuple[_Key, ...]:
    """The fields of a part as JSON keys, those without metadata read by their type."""
    spec = _SPECS.get(kind)
    if spec is None:
        hints = get_type_hints(kind)
        keys = []
        for f in fields(kind):
            how = f.metadata.get("json", _Json())
            write, read = (how.write, how.read) if how.read else _PLAIN[hints[f.name]]
            assert write is not None
            default = f.default_factory if callable(f.default_factory) else _const(f.default)
            keys.append(_Key(f.name, how.key or f.name, write, read, how, default))
        spec = _SPECS[kind] = tuple(keys)
    return spec


def _const(value: Any) -> Callable[[], Any]:
    return lambda: value


class _Part:
    """A summary part's JSON form, from its dataclass fields (see :class:`_Json`)."""

    def to_dict(self) -> dict[str, Any]:
        """The JSON object, key for key."""
        out: dict[str, Any] = {}
        moved: list[tuple[str, str, Any]] = []
        for k in _spec(type(self)):
            value = getattr(self, k.name)
            if k.how.omit_default and value == k.default():
                continue
            if k.how.flatten:
                out.update(k.write(value))
            elif k.how.after is not None:
                moved.append((k.how.after, k.key, k.write(value)))
            else:
                out[k.key] = k.write(value)
        for after, key, value in moved:
            items = list(out.items())
            at = list(out).index(after) + 1
            out = dict([*items[:at], (key, value), *items[at:]])
        return out

    @classmethod
    def from_dict(cls, d: Any, path: str = "") -> Self:
        """The part from :meth:`to_dict`'s object; ``path`` names it in errors."""
        values = _Fields(d, path)
        kwargs: dict[str, Any] = {}
        for k in _spec(cls):
            if k.how.flatten:
                kwargs[k.name] = k.read(values.d, path)
            elif k.how.omit_default and k.key not in values.d:
                kwargs[k.name] = k.default()
            else:
                kwargs[k.name] = values(k.key, k.read)
        return cls(**kwargs)


# ---------------------------------------------------------------- the parts


@dataclass(frozen=True)
class Rejections(_Part):
    """Received frames that failed the E2E check, by reason."""

    dlc: int = 0
    crc: int = 0
    stale: int = 0
    counter_jump: int = 0

    @property
    def total(self) -> int:
        return self.dlc + self.crc + self.stale + self.counter_jump


@dataclass(frozen=True)
class WatchdogTrips(_Part):
    """How often a drive's command watchdog (``TIMEOUT``) and heartbeat watchdog tripped."""

    timeout: int = field(default=0, metadata=_json(key="TIMEOUT"))
    heartbeat: int = field(default=0, metadata=_json(key="HEARTBEAT"))


@dataclass(frozen=True)
class DriveReport(_Part):
    """A drive at the end of the run: its state and its DRVx_STATUS ``Fault`` bits."""

    state: DriveState = field(metadata=_enum(DriveState, _state))
    faults: int

    @property
    def fault_names(self) -> str:
        """The fault bits as ``"TIMEOUT|ESTOP"`` (``"NONE"``)."""
        return fault_names(self.faults)


AXIS_TRIP_CAUSES = ("watchdog", "estop", "mode", "refused")
"""Causes of an ODrive axis' error latches (:class:`firmware_sim.odrive.OdriveTransition`)."""


def axis_error_names(bits: int) -> str:
    """ODrive ``Axis_Error`` bits as ``"WATCHDOG_TIMER_EXPIRED|ESTOP_REQUESTED"`` (``"NONE"``)."""
    names = [e.name for e in AxisError if e.name and e.value and bits & e.value == e.value]
    rest = bits & ~sum(e.value for e in AxisError)
    if rest:
        names.append(f"0x{rest:X}")
    return "|".join(names) or "NONE"


@dataclass(frozen=True)
class AxisReport(_Part):
    """An ODrive axis at the end of the run (``profile = "odrive"``).

    ``node_id`` is its CAN Simple node; ``state``, ``axis_error`` (the
    Heartbeat's ``Axis_Error`` bits), ``control_mode`` and ``input_mode`` are
    where it ended. ``accepted`` counts valid commands that acted, ``rejected``
    garbage by reason (``DlcError``, ``SignalValueError``), ``ignored`` valid
    commands with no effect (a torque while ``IDLE``), ``unknown`` commands the
    model does not know and ``unsupported`` axis states it does not model
    (:class:`firmware_sim.odrive.OdriveStats`). ``trips`` counts the error
    latches by cause (:data:`AXIS_TRIP_CAUSES`; ``watchdog`` is the watchdog).
    """

    node_id: int
    state: AxisState = field(metadata=_enum(AxisState))
    axis_error: int
    control_mode: ControlMode = field(metadata=_enum(ControlMode))
    input_mode: InputMode = field(metadata=_enum(InputMode))
    accepted: int
    rejected: Mapping[str, int]
    ignored: int
    unknown: int
    unsupported: int
    trips: Mapping[str, int]

    @property
    def watchdog_trips(self) -> int:
        return self.trips.get("watchdog", 0)

    @property
    def error_names(self) -> str:
        return axis_error_names(self.axis_error)


@dataclass(frozen=True)
class TransitionRecord(_Part):
    """One drive state change (:class:`firmware_sim.drive.Transition` without its detail text).

    JSON keys: ``t``, ``drive``, ``from`` (:attr:`old`), ``to`` (:attr:`new`),
    ``faults``, ``cause``, ``since_s``.
    """

    t: float
    drive: str
    old: DriveState = field(metadata=_enum(DriveState, _state, key="from"))
    new: DriveState = field(metadata=_enum(DriveState, _state, key="to"))
    faults: int
    cause: str
    since_s: float | None = None


@dataclass(frozen=True)
class LagStats(_Part):
    """How far the realtime sends lagged their deadlines, us (None: no send measured)."""

    p50_us: float | None
    p99_us: float | None
    max_us: float | None
    mean_us: float | None


@dataclass(frozen=True)
class RealtimeReport(_Part):
    """The realtime loop's timing (a lockstep run has none).

    ``epoch_t0`` is plant time 0 in the ``time.time()`` clock (None: the loop
    never started); sends later than ``late_threshold_us`` count as late; a
    period the loop missed entirely is skipped, never sent in a burst.
    """

    epoch_t0: float | None
    lag: LagStats = field(metadata=_part(LagStats))
    late_sends: int
    late_threshold_us: float
    skipped_periods: int
    spin_us: float


@dataclass(frozen=True)
class RigCounts(_Part):
    """What the rig's core counted in plant time (:meth:`firmware_sim.rig.Rig.summary`).

    Frames ``sent`` and ``received`` (valid ones) by message name; rejected
    frames by message (``rejected``) and over all (``rejected_by_reason``);
    ``ignored_frames`` had an ID the emulator does not receive. By drive name
    (``DRV1``, ``DRV2``): ``watchdog_trips``, ``fault_trips`` (trips into
    FAULT by fault bit name) and ``drives`` (state at the end);
    ``faults_injected`` by kind, then message or target; ``transitions``: the
    first 1000 drive state changes. The truth plant's
    ``backlash_half_gap_rad`` at the end and ``gap_crossings_per_mesh`` (times
    each mesh entered its gap) are what a controller cannot see. ``axes``: the
    ODrive axes by drive name (``profile = "odrive"``; empty otherwise, and
    then not in the JSON).
    """

    plant_time_s: float
    released_at_s: float | None
    sent: Mapping[str, int]
    received: Mapping[str, int]
    rejected: Mapping[str, Rejections] = field(metadata=_parts_by_name(Rejections))
    rejected_by_reason: Rejections = field(metadata=_part(Rejections))
    ignored_frames: int
    watchdog_trips: Mapping[str, WatchdogTrips] = field(metadata=_parts_by_name(WatchdogTrips))
    fault_trips: Mapping[str, Mapping[str, int]]
    drives: Mapping[str, DriveReport] = field(metadata=_parts_by_name(DriveReport))
    faults_injected: Mapping[str, Mapping[str, int]]
    transitions: tuple[TransitionRecord, ...] = field(metadata=_parts_in_order(TransitionRecord))
    backlash_half_gap_rad: float
    gap_crossings_per_mesh: tuple[int, ...]
    axes: Mapping[str, AxisReport] = field(
        default_factory=dict, metadata=_parts_by_name(AxisReport, omit_default=True)
    )


# ---------------------------------------------------------------- the summary


@dataclass(frozen=True)
class EmulatorSummary(_Part):
    """The result of one emulator run (:meth:`firmware_sim.emulator.Emulator.run`).

    ``timing`` is ``"realtime"`` or ``"lockstep"``; ``stop_reason`` says why
    the run ended (``"duration reached"``, a signal name such as
    ``"SIGTERM"``, ``"bus failure"``, ``"stopped"``); ``period_s`` is the
    encoder period and ``plant_step_s`` the plant's sub-step; ``rig``: the
    core's counts; ``send_errors``: failed sends by message; ``wall_s`` and
    ``cpu_s``: the run's wall and CPU time, ``cpu_fraction`` their ratio
    (None without wall time), ``cpu_per_period_us`` the CPU time per period of
    plant time run (None: none ran); ``realtime``: None in lockstep; ``profile``:
    what the drives speak, ``"dadhil"`` (the DBC) or ``"odrive"`` (CAN Simple);
    ``scheduling``: what the host granted the process
    (:class:`~dadhil.bus.realtime.Scheduling`; None: not reported).

    :meth:`to_dict` is the JSON object of ``--json``: the rig's keys at the top
    level, ``realtime`` only when there is one, ``profile`` only when it is not
    ``"dadhil"`` (see the module docstring); :meth:`from_dict` takes
    ``json.loads`` of such a file.
    """

    scenario: str
    timing: str
    seed: int
    stop_reason: str
    period_s: float
    plant_step_s: float
    rig: RigCounts = field(metadata=_part(RigCounts, flatten=True))
    send_errors: Mapping[str, int]
    wall_s: float
    cpu_s: float
    cpu_fraction: float | None
    realtime: RealtimeReport | None = field(
        default=None, metadata=_part(RealtimeReport, optional=True, omit_default=True)
    )
    profile: str = field(default="dadhil", metadata=_json(omit_default=True, after="scenario"))
    cpu_per_period_us: float | None = field(
        default=None, metadata=_json(omit_default=True, after="cpu_fraction")
    )
    scheduling: Scheduling | None = field(
        default=None,
        metadata=_json(
            write=lambda v: None if v is None else v.to_dict(), read=_scheduling, omit_default=True
        ),
    )

    @property
    def gap_crossings(self) -> int:
        """Times the truth plant's meshes entered their gaps, both meshes together."""
        return sum(self.rig.gap_crossings_per_mesh)


def format_summary(summary: EmulatorSummary) -> str:
    """The final summary as a few human lines."""
    rig = summary.rig
    profile = "" if summary.profile == "dadhil" else f" ({summary.profile} drives)"
    lines = [
        f"firmware_sim summary: {summary.timing} run of {summary.scenario}{profile}, "
        f"plant time {rig.plant_time_s:.3f} s, wall {summary.wall_s:.3f} s, "
        f"stopped: {summary.stop_reason}"
    ]
    sent = ", ".join(f"{k} {v}" for k, v in rig.sent.items())
    lines.append(f"  sent: {sent}")
    received = ", ".join(f"{k} {v}" for k, v in rig.received.items())
    lines.append(f"  received (valid): {received}")
    rejected = ", ".join(f"{k} {v}" for k, v in rig.rejected_by_reason.to_dict().items())
    lines.append(f"  rejected: {rejected}; ignored frames {rig.ignored_frames}")
    trips = "; ".join(
        f"{name} " + ", ".join(f"{k} {v}" for k, v in t.to_dict().items())
        for name, t in rig.watchdog_trips.items()
    )
    if rig.watchdog_trips:
        lines.append(f"  watchdog trips: {trips}")
    for name, axis in rig.axes.items():
        rejected_axis = sum(axis.rejected.values())
        lines.append(
            f"  {name} (ODrive node {axis.node_id}): {axis.state.name}, "
            f"error {axis.error_names}; accepted {axis.accepted}, rejected {rejected_axis}, "
            f"ignored {axis.ignored}, unknown {axis.unknown}; "
            f"watchdog trips {axis.watchdog_trips}"
        )
    if any(rig.fault_trips.values()):
        faults = "; ".join(
            f"{name} " + ", ".join(f"{k} {v}" for k, v in t.items())
            for name, t in rig.fault_trips.items()
            if t
        )
        lines.append(f"  fault trips: {faults}")
    if rig.faults_injected:
        done = "; ".join(
            f"{kind} " + ", ".join(f"{k} {v}" for k, v in per.items())
            for kind, per in rig.faults_injected.items()
        )
        lines.append(f"  faults injected: {done}")
    if summary.send_errors:
        lines.append(f"  send errors: {dict(summary.send_errors)}")
    rt = summary.realtime
    if rt is not None and rt.lag.p50_us is not None:
        lag = rt.lag
        lines.append(
            f"  lag behind deadlines: p50 {lag.p50_us:.0f} us, p99 {lag.p99_us:.0f} us, "
            f"max {lag.max_us:.0f} us; late sends {rt.late_sends} "
            f"(> {rt.late_threshold_us:.0f} us), skipped periods {rt.skipped_periods}"
        )
    if summary.cpu_fraction is not None:
        per = summary.cpu_per_period_us
        lines.append(
            f"  cpu: {summary.cpu_s:.3f} s ({100 * summary.cpu_fraction:.1f} %)"
            + ("" if per is None else f", {per:.0f} us per period")
        )
    if summary.scheduling is not None:
        lines.append(f"  scheduling: {summary.scheduling.describe()}")
    return "\n".join(lines)
