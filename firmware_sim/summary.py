"""What an emulator run reports: typed, frozen, and its JSON form (``--json``).

:class:`EmulatorSummary` is what :meth:`firmware_sim.emulator.Emulator.run`
returns and what a parent process (``dadhil hil``) reads back from the child's
``--json`` file: :meth:`EmulatorSummary.to_dict` gives the JSON object, key for
key, and :meth:`EmulatorSummary.from_dict` rebuilds the summary from it, exactly
(``from_dict(s.to_dict()) == s``). :class:`RigCounts` is the part the rig's core
counts in plant time (:meth:`firmware_sim.rig.Rig.summary`); in the JSON
its keys sit at the top level, between ``plant_step_s`` and ``send_errors``.

Pure data: no clock, no bus, no files. ``from_dict`` checks the type of every
value and raises one :class:`ValueError` naming the key path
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
from dataclasses import dataclass, field
from typing import Any, TypeVar

from dadhil.protocol.codec import DriveState, fault_names
from dadhil.protocol.odrive import AxisError, AxisState, ControlMode, InputMode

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


def _counts(value: Any, path: str) -> dict[str, int]:
    return _map(value, path, _int)


def _counts_by(value: Any, path: str) -> dict[str, dict[str, int]]:
    return _map(value, path, _counts)


class _Fields:
    """The values of one JSON object, each read with its checker and named by its path."""

    def __init__(self, value: Any, path: str = "") -> None:
        self.d = _obj(value, path)
        self.prefix = f"{path}." if path else ""

    def __call__(self, key: str, read: Callable[[Any, str], _T]) -> _T:
        return read(_get(self.d, key, self.prefix), self.prefix + key)


# ---------------------------------------------------------------- the parts


@dataclass(frozen=True)
class Rejections:
    """Received frames that failed the E2E check, by reason."""

    dlc: int = 0
    crc: int = 0
    stale: int = 0
    counter_jump: int = 0

    @property
    def total(self) -> int:
        return self.dlc + self.crc + self.stale + self.counter_jump

    def to_dict(self) -> dict[str, int]:
        return {
            "dlc": self.dlc,
            "crc": self.crc,
            "stale": self.stale,
            "counter_jump": self.counter_jump,
        }

    @classmethod
    def from_dict(cls, d: Any, path: str = "") -> Rejections:
        f = _Fields(d, path)
        return cls(f("dlc", _int), f("crc", _int), f("stale", _int), f("counter_jump", _int))


@dataclass(frozen=True)
class WatchdogTrips:
    """How often a drive's command watchdog (``TIMEOUT``) and heartbeat watchdog tripped."""

    timeout: int = 0
    heartbeat: int = 0

    def to_dict(self) -> dict[str, int]:
        return {"TIMEOUT": self.timeout, "HEARTBEAT": self.heartbeat}

    @classmethod
    def from_dict(cls, d: Any, path: str = "") -> WatchdogTrips:
        f = _Fields(d, path)
        return cls(f("TIMEOUT", _int), f("HEARTBEAT", _int))


@dataclass(frozen=True)
class DriveReport:
    """A drive at the end of the run: its state and its DRVx_STATUS ``Fault`` bits."""

    state: DriveState
    faults: int

    @property
    def fault_names(self) -> str:
        """The fault bits as ``"TIMEOUT|ESTOP"`` (``"NONE"``)."""
        return fault_names(self.faults)

    def to_dict(self) -> dict[str, Any]:
        return {"state": self.state.name, "faults": self.faults}

    @classmethod
    def from_dict(cls, d: Any, path: str = "") -> DriveReport:
        f = _Fields(d, path)
        return cls(f("state", _state), f("faults", _int))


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
class AxisReport:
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
    state: AxisState
    axis_error: int
    control_mode: ControlMode
    input_mode: InputMode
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

    def to_dict(self) -> dict[str, Any]:
        return {
            "node_id": self.node_id,
            "state": self.state.name,
            "axis_error": self.axis_error,
            "control_mode": self.control_mode.name,
            "input_mode": self.input_mode.name,
            "accepted": self.accepted,
            "rejected": dict(self.rejected),
            "ignored": self.ignored,
            "unknown": self.unknown,
            "unsupported": self.unsupported,
            "trips": dict(self.trips),
        }

    @classmethod
    def from_dict(cls, d: Any, path: str = "") -> AxisReport:
        f = _Fields(d, path)
        return cls(
            node_id=f("node_id", _int),
            state=f("state", _member(AxisState)),
            axis_error=f("axis_error", _int),
            control_mode=f("control_mode", _member(ControlMode)),
            input_mode=f("input_mode", _member(InputMode)),
            accepted=f("accepted", _int),
            rejected=f("rejected", _counts),
            ignored=f("ignored", _int),
            unknown=f("unknown", _int),
            unsupported=f("unsupported", _int),
            trips=f("trips", _counts),
        )


@dataclass(frozen=True)
class TransitionRecord:
    """One drive state change (:class:`firmware_sim.drive.Transition` without its detail text).

    JSON keys: ``t``, ``drive``, ``from`` (:attr:`old`), ``to`` (:attr:`new`),
    ``faults``, ``cause``, ``since_s``.
    """

    t: float
    drive: str
    old: DriveState
    new: DriveState
    faults: int
    cause: str
    since_s: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "t": self.t,
            "drive": self.drive,
            "from": self.old.name,
            "to": self.new.name,
            "faults": self.faults,
            "cause": self.cause,
            "since_s": self.since_s,
        }

    @classmethod
    def from_dict(cls, d: Any, path: str = "") -> TransitionRecord:
        f = _Fields(d, path)
        return cls(
            t=f("t", _num),
            drive=f("drive", _str),
            old=f("from", _state),
            new=f("to", _state),
            faults=f("faults", _int),
            cause=f("cause", _str),
            since_s=f("since_s", _opt_num),
        )


@dataclass(frozen=True)
class LagStats:
    """How far the realtime sends lagged their deadlines, us (None: no send measured)."""

    p50_us: float | None
    p99_us: float | None
    max_us: float | None
    mean_us: float | None

    def to_dict(self) -> dict[str, float | None]:
        return {
            "p50_us": self.p50_us,
            "p99_us": self.p99_us,
            "max_us": self.max_us,
            "mean_us": self.mean_us,
        }

    @classmethod
    def from_dict(cls, d: Any, path: str = "") -> LagStats:
        f = _Fields(d, path)
        return cls(*(f(key, _opt_num) for key in ("p50_us", "p99_us", "max_us", "mean_us")))


@dataclass(frozen=True)
class RealtimeReport:
    """The realtime loop's timing (a lockstep run has none).

    ``epoch_t0`` is plant time 0 in the ``time.time()`` clock (None: the loop
    never started); sends later than ``late_threshold_us`` count as late; a
    period the loop missed entirely is skipped, never sent in a burst.
    """

    epoch_t0: float | None
    lag: LagStats
    late_sends: int
    late_threshold_us: float
    skipped_periods: int
    spin_us: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "epoch_t0": self.epoch_t0,
            "lag": self.lag.to_dict(),
            "late_sends": self.late_sends,
            "late_threshold_us": self.late_threshold_us,
            "skipped_periods": self.skipped_periods,
            "spin_us": self.spin_us,
        }

    @classmethod
    def from_dict(cls, d: Any, path: str = "") -> RealtimeReport:
        f = _Fields(d, path)
        return cls(
            epoch_t0=f("epoch_t0", _opt_num),
            lag=f("lag", LagStats.from_dict),
            late_sends=f("late_sends", _int),
            late_threshold_us=f("late_threshold_us", _num),
            skipped_periods=f("skipped_periods", _int),
            spin_us=f("spin_us", _num),
        )


@dataclass(frozen=True)
class RigCounts:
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
    ODrive axes by drive name (``profile = "odrive"``; empty otherwise).
    """

    plant_time_s: float
    released_at_s: float | None
    sent: Mapping[str, int]
    received: Mapping[str, int]
    rejected: Mapping[str, Rejections]
    rejected_by_reason: Rejections
    ignored_frames: int
    watchdog_trips: Mapping[str, WatchdogTrips]
    fault_trips: Mapping[str, Mapping[str, int]]
    drives: Mapping[str, DriveReport]
    faults_injected: Mapping[str, Mapping[str, int]]
    transitions: tuple[TransitionRecord, ...]
    backlash_half_gap_rad: float
    gap_crossings_per_mesh: tuple[int, ...]
    axes: Mapping[str, AxisReport] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "plant_time_s": self.plant_time_s,
            "released_at_s": self.released_at_s,
            "sent": dict(self.sent),
            "received": dict(self.received),
            "rejected": {name: r.to_dict() for name, r in self.rejected.items()},
            "rejected_by_reason": self.rejected_by_reason.to_dict(),
            "ignored_frames": self.ignored_frames,
            "watchdog_trips": {name: w.to_dict() for name, w in self.watchdog_trips.items()},
            "fault_trips": {name: dict(t) for name, t in self.fault_trips.items()},
            "drives": {name: d.to_dict() for name, d in self.drives.items()},
            "faults_injected": {kind: dict(per) for kind, per in self.faults_injected.items()},
            "transitions": [tr.to_dict() for tr in self.transitions],
            "backlash_half_gap_rad": self.backlash_half_gap_rad,
            "gap_crossings_per_mesh": list(self.gap_crossings_per_mesh),
            **({"axes": {name: a.to_dict() for name, a in self.axes.items()}} if self.axes else {}),
        }

    @classmethod
    def from_dict(cls, d: Any, path: str = "") -> RigCounts:
        f = _Fields(d, path)
        return cls(
            plant_time_s=f("plant_time_s", _num),
            released_at_s=f("released_at_s", _opt_num),
            sent=f("sent", _counts),
            received=f("received", _counts),
            rejected=f("rejected", lambda v, p: _map(v, p, Rejections.from_dict)),
            rejected_by_reason=f("rejected_by_reason", Rejections.from_dict),
            ignored_frames=f("ignored_frames", _int),
            watchdog_trips=f("watchdog_trips", lambda v, p: _map(v, p, WatchdogTrips.from_dict)),
            fault_trips=f("fault_trips", _counts_by),
            drives=f("drives", lambda v, p: _map(v, p, DriveReport.from_dict)),
            faults_injected=f("faults_injected", _counts_by),
            transitions=f("transitions", _transitions),
            backlash_half_gap_rad=f("backlash_half_gap_rad", _num),
            gap_crossings_per_mesh=f("gap_crossings_per_mesh", _ints),
            axes=f("axes", lambda v, p: _map(v, p, AxisReport.from_dict)) if "axes" in f.d else {},
        )


def _list(value: Any, path: str) -> list[Any]:
    if not isinstance(value, list | tuple):
        raise _bad(path, "a JSON array", value)
    return list(value)


def _transitions(value: Any, path: str) -> tuple[TransitionRecord, ...]:
    return tuple(
        TransitionRecord.from_dict(v, f"{path}[{i}]") for i, v in enumerate(_list(value, path))
    )


def _ints(value: Any, path: str) -> tuple[int, ...]:
    return tuple(_int(v, f"{path}[{i}]") for i, v in enumerate(_list(value, path)))


# ---------------------------------------------------------------- the summary


@dataclass(frozen=True)
class EmulatorSummary:
    """The result of one emulator run (:meth:`firmware_sim.emulator.Emulator.run`).

    ``timing`` is ``"realtime"`` or ``"lockstep"``; ``stop_reason`` says why
    the run ended (``"duration reached"``, a signal name such as
    ``"SIGTERM"``, ``"bus failure"``, ``"stopped"``); ``period_s`` is the
    encoder period and ``plant_step_s`` the plant's sub-step; ``rig``: the
    core's counts; ``send_errors``: failed sends by message; ``wall_s`` and
    ``cpu_s``: the run's wall and CPU time, ``cpu_fraction`` their ratio
    (None without wall time); ``realtime``: None in lockstep; ``profile``:
    what the drives speak, ``"dadhil"`` (the DBC) or ``"odrive"`` (CAN Simple).
    """

    scenario: str
    timing: str
    seed: int
    stop_reason: str
    period_s: float
    plant_step_s: float
    rig: RigCounts
    send_errors: Mapping[str, int]
    wall_s: float
    cpu_s: float
    cpu_fraction: float | None
    realtime: RealtimeReport | None = None
    profile: str = "dadhil"

    @property
    def gap_crossings(self) -> int:
        """Times the truth plant's meshes entered their gaps, both meshes together."""
        return sum(self.rig.gap_crossings_per_mesh)

    def to_dict(self) -> dict[str, Any]:
        """The JSON object of ``--json``: the rig's keys at the top level, ``realtime`` if any.

        ``profile`` is written only when it is not ``"dadhil"`` (see the module docstring).
        """
        out: dict[str, Any] = {
            "scenario": self.scenario,
            **({} if self.profile == "dadhil" else {"profile": self.profile}),
            "timing": self.timing,
            "seed": self.seed,
            "stop_reason": self.stop_reason,
            "period_s": self.period_s,
            "plant_step_s": self.plant_step_s,
            **self.rig.to_dict(),
            "send_errors": dict(self.send_errors),
            "wall_s": self.wall_s,
            "cpu_s": self.cpu_s,
            "cpu_fraction": self.cpu_fraction,
        }
        if self.realtime is not None:
            out["realtime"] = self.realtime.to_dict()
        return out

    @classmethod
    def from_dict(cls, d: Any) -> EmulatorSummary:
        """The summary from :meth:`to_dict`'s object (``json.loads`` of a ``--json`` file)."""
        f = _Fields(d)
        realtime = f.d.get("realtime")
        return cls(
            scenario=f("scenario", _str),
            timing=f("timing", _str),
            seed=f("seed", _int),
            stop_reason=f("stop_reason", _str),
            period_s=f("period_s", _num),
            plant_step_s=f("plant_step_s", _num),
            rig=RigCounts.from_dict(f.d),
            send_errors=f("send_errors", _counts),
            wall_s=f("wall_s", _num),
            cpu_s=f("cpu_s", _num),
            cpu_fraction=f("cpu_fraction", _opt_num),
            realtime=None if realtime is None else f("realtime", RealtimeReport.from_dict),
            profile=f("profile", _str) if "profile" in f.d else "dadhil",
        )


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
        lines.append(f"  cpu: {summary.cpu_s:.3f} s ({100 * summary.cpu_fraction:.1f} %)")
    return "\n".join(lines)
