"""Fault injection for the emulator: the schedule of what goes wrong, and its seeded draws.

What it is for
    A scenario's ``[[fault]]`` tables and the ``--fault`` options become one
    :class:`FaultPlan`. The emulator asks it, frame by frame and sample by
    sample, what to do at a given scenario time: drop a frame, delay it,
    corrupt its CRC, freeze its alive counter, falsify the encoder reading,
    raise a drive fault, widen the backlash, or stay silent. The plan is pure:
    no clock, no bus; randomness comes from one generator per fault, seeded
    from the scenario seed (``numpy.random.default_rng([seed, 1 + index])``),
    so a run is reproducible and adding a fault does not change the draws of
    the others. A generator draws only when its fault is active and the frame
    is of its message, so identical input gives identical decisions.

Kinds (fields of :class:`dadhil.config.FaultConfig`; times in scenario time, the
window is ``[start_s, start_s + duration_s)``, ``duration_s = 0``: to the end)
    ``drop``            each frame of ``message`` lost with ``probability``
    ``delay``           each frame of ``message`` held back ``delay_s`` plus a
                        uniform ``[0, jitter_s)`` draw (frames may overtake each other)
    ``corrupt_crc``     CRC byte of a frame of ``message`` inverted with ``probability``
    ``counter_freeze``  the alive counter of ``message`` (one the emulator sends)
                        repeats its last value in the window: receivers see stale frames
    ``encoder_stuck``   the position reading holds the value it had when the window opened
    ``encoder_noise``   Gaussian noise of standard deviation ``value`` rad on the reading
    ``encoder_offset``  ``value`` rad added to the reading
    ``drive_fault``     drive ``drive`` enters FAULT with bit ``fault`` at ``start_s``
    ``backlash_growth`` the backlash half gap grows by ``value`` rad/s from
                        ``start_s`` (gear wear), for ``duration_s`` if given, then stays
    ``bus_silence``     the emulator sends nothing in the window (it still receives)

``drop``, ``delay`` and ``corrupt_crc`` act on frames the emulator sends
(ENC_POS, DRVx_STATUS) and on frames it receives (DRVx_CMD, CTRL_HEARTBEAT,
ESTOP) alike: a received frame is treated as if the bus had done it before the
drive saw it. ``probability`` is always the per-frame chance (1.0: every
frame of the window).

:class:`FrameFates` carries a plan's frame faults out on the rig's frames in
plant sub-steps (drop, corrupt, hold back until due). Validation against the CAN
database (names of messages and fault bits) is :func:`validate_faults`; it raises
one-line :class:`~dadhil.errors.ConfigError`.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from typing import Any, get_type_hints

import numpy as np

from dadhil.config import FAULT_KINDS, FaultConfig, Scenario
from dadhil.errors import ConfigError
from dadhil.protocol.values import DriveFault

__all__ = [
    "EMULATOR_RECEIVES",
    "EMULATOR_SENDS",
    "FaultPlan",
    "FrameFate",
    "FrameFates",
    "parse_fault_option",
    "validate_faults",
]

EMULATOR_SENDS = ("ENC_POS", "DRV1_STATUS", "DRV2_STATUS")
"""Messages the emulated nodes (ENC, DRV1, DRV2) put on the bus."""

EMULATOR_RECEIVES = ("DRV1_CMD", "DRV2_CMD", "CTRL_HEARTBEAT", "ESTOP")
"""Messages the emulated drives act on."""

_FRAME_KINDS = ("drop", "delay", "corrupt_crc", "counter_freeze")
_INJECTABLE = tuple(
    f.name for f in DriveFault if f.name and f not in (DriveFault.NONE, DriveFault.CLAMP)
)


@dataclasses.dataclass(frozen=True)
class FrameFate:
    """What the bus does to one frame: lose it, hold it back, or spoil its CRC."""

    drop: bool = False
    delay_s: float = 0.0
    corrupt: bool = False


_CLEAN = FrameFate()


def validate_faults(
    faults: Iterable[FaultConfig], messages: Iterable[str], where: Sequence[str] | str
) -> None:
    """Check faults against the CAN database; raise one-line ConfigError on the first problem.

    Args:
        faults: the faults, in order.
        messages: message names of the DBC.
        where: a label per fault (``"scenario:paper fault[0]"``, ``"--fault drop:..."``)
            or one label for all.
    """
    known = set(messages)
    for index, fault in enumerate(faults):
        label = where if isinstance(where, str) else where[index]
        if fault.kind in _FRAME_KINDS:
            if not fault.message:
                raise ConfigError(f"{label}: kind {fault.kind!r} needs message=NAME")
            if fault.message not in known:
                raise ConfigError(
                    f"{label}: message {fault.message!r} is not in the CAN database "
                    f"(messages: {', '.join(sorted(known))})"
                )
            handled = (
                EMULATOR_SENDS
                if fault.kind == "counter_freeze"
                else (EMULATOR_SENDS + EMULATOR_RECEIVES)
            )
            if fault.message not in handled:
                raise ConfigError(
                    f"{label}: {fault.kind} on {fault.message!r}: the emulator only "
                    f"{'sends' if fault.kind == 'counter_freeze' else 'sends or receives'} "
                    f"{', '.join(handled)}"
                )
        if fault.kind == "drive_fault" and fault.fault not in _INJECTABLE:
            raise ConfigError(
                f"{label}: fault = {fault.fault!r} is not a DriveFault bit "
                f"(allowed: {', '.join(_INJECTABLE)})"
            )
        if fault.kind == "encoder_noise" and fault.value < 0:
            raise ConfigError(f"{label}: value = {fault.value!r}: a standard deviation is >= 0")


def plan_faults(
    scenario: Scenario, options: Sequence[str], messages: Iterable[str]
) -> tuple[FaultConfig, ...]:
    """The scenario's ``[[fault]]`` tables and the ``--fault`` options, checked against the DBC.

    One home for the check, so that ``dadhil hil`` refuses a bad plan before it
    starts any process, with the line the emulator would print.
    """
    cli = [parse_fault_option(text) for text in options]
    labels = [f"{scenario.source}: fault[{i}]" for i in range(len(scenario.faults))]
    labels += [f"--fault {text}" for text in options]
    faults = (*scenario.faults, *cli)
    validate_faults(faults, messages, labels)
    return faults


def parse_fault_option(text: str) -> FaultConfig:
    """Parse ``KIND:key=value,key=value`` (the CLI form of a ``[[fault]]`` table).

    Keys and ranges are those of :class:`~dadhil.config.FaultConfig`, checked
    by the same validator as scenario files. Raises ConfigError naming the option.
    """
    label = f"--fault {text}"
    kind, _, rest = text.partition(":")
    kind = kind.strip()
    if kind not in FAULT_KINDS:
        raise ConfigError(f"{label}: unknown kind {kind!r} (allowed: {', '.join(FAULT_KINDS)})")
    hints = get_type_hints(FaultConfig)
    fields = {f.name for f in dataclasses.fields(FaultConfig)} - {"kind"}
    table: dict[str, Any] = {"kind": kind}
    for item in filter(None, (part.strip() for part in rest.split(","))):
        key, eq, raw = item.partition("=")
        key, raw = key.strip(), raw.strip()
        if not eq or not key:
            raise ConfigError(f"{label}: expected key=value, got {item!r}")
        if key not in fields:
            allowed = ", ".join(sorted(fields))
            raise ConfigError(f"{label}: unknown key {key!r} (allowed: {allowed})")
        hint = hints[key]
        try:
            table[key] = float(raw) if hint is float else int(raw) if hint is int else raw
        except ValueError:
            kind_name = "a number" if hint is float else "an integer"
            raise ConfigError(f"{label}: {key} = {raw!r}: expected {kind_name}") from None
    return _build_fault(table, label)


def _build_fault(table: dict[str, Any], label: str) -> FaultConfig:
    # The scenario loader's validator, so --fault and [[fault]] accept exactly the same values.
    from dadhil.config import build_fault

    try:
        fault = build_fault(table, label, "fault")
    except ConfigError as exc:
        raise ConfigError(str(exc).replace(f"{label}: fault.", f"{label}: ")) from None
    return fault


class FaultPlan:
    """The faults of one run, asked at scenario time ``s`` (seconds since the release).

    Negative ``s`` (before the scenario clock starts) activates nothing. Counts
    of what was done are in :attr:`counts` (by kind, then message or target).
    """

    def __init__(self, faults: Sequence[FaultConfig], seed: int) -> None:
        self.faults = tuple(faults)
        self._rngs = [np.random.default_rng([seed, 1 + i]) for i in range(len(self.faults))]
        self._frame: dict[str, list[int]] = {}
        for i, f in enumerate(self.faults):
            if f.kind in ("drop", "delay", "corrupt_crc"):
                self._frame.setdefault(f.message, []).append(i)
        self._freeze = {i: f for i, f in enumerate(self.faults) if f.kind == "counter_freeze"}
        self._encoder = [i for i, f in enumerate(self.faults) if f.kind.startswith("encoder_")]
        self._silence = [f for f in self.faults if f.kind == "bus_silence"]
        self._growth = [f for f in self.faults if f.kind == "backlash_growth"]
        self._drive_faults = sorted(
            (f.start_s, i) for i, f in enumerate(self.faults) if f.kind == "drive_fault"
        )
        self._next_drive_fault = 0
        self._stuck: dict[int, float] = {}
        self._windows = [i for i, f in enumerate(self.faults) if f.kind != "drive_fault"]
        self._open: set[int] = set()
        self.counts: dict[str, dict[str, int]] = {}

    # ------------------------------------------------------------ frames

    def has_frame_faults(self, message: str) -> bool:
        return message in self._frame

    def frame_fate(self, message: str, s: float) -> FrameFate:
        """Fate of one frame of ``message`` at scenario time ``s`` (draws when active)."""
        indices = self._frame.get(message)
        if indices is None or s < 0:
            return _CLEAN
        drop = corrupt = False
        delay = 0.0
        for i in indices:
            f = self.faults[i]
            if not f.active(s):
                continue
            rng = self._rngs[i]
            if f.kind == "drop":
                if rng.random() < f.probability:
                    drop = True
            elif f.kind == "corrupt_crc":
                if rng.random() < f.probability:
                    corrupt = True
            else:
                delay += f.delay_s + (rng.uniform(0.0, f.jitter_s) if f.jitter_s > 0 else 0.0)
        if drop:
            self._count("dropped", message)
            return FrameFate(drop=True)
        if corrupt:
            self._count("corrupted", message)
        if delay > 0:
            self._count("delayed", message)
        return FrameFate(False, delay, corrupt) if (corrupt or delay > 0) else _CLEAN

    def counter_frozen(self, message: str, s: float) -> bool:
        """True when the alive counter of ``message`` must repeat at scenario time ``s``."""
        if s < 0:
            return False
        for f in self._freeze.values():
            if f.message == message and f.active(s):
                self._count("counter_frozen", message)
                return True
        return False

    def silent(self, s: float) -> bool:
        """True inside a bus-silence window: the emulator sends nothing."""
        return s >= 0 and any(f.active(s) for f in self._silence)

    def count_silenced(self, message: str) -> None:
        self._count("silenced", message)

    # ------------------------------------------------------------ encoder and plant

    def encoder_reading(self, theta_rad: float, s: float) -> float:
        """The angle the encoder reports for a true (already noisy) angle at time ``s``."""
        if not self._encoder or s < 0:
            return theta_rad
        value = theta_rad
        stuck_index = -1
        for i in self._encoder:
            f = self.faults[i]
            if not f.active(s):
                self._stuck.pop(i, None)
                continue
            if f.kind == "encoder_offset":
                value += f.value
            elif f.kind == "encoder_noise":
                if f.value > 0:
                    value += float(self._rngs[i].normal(0.0, f.value))
            else:
                stuck_index = i
        if stuck_index >= 0:
            held = self._stuck.setdefault(stuck_index, value)
            self._count("encoder_stuck", "ENC_POS")
            return held
        return value

    def backlash_half_gap(self, alpha0: float, s: float) -> float:
        """Half gap at scenario time ``s``: ``alpha0`` plus the wear of every growth fault."""
        alpha = alpha0
        for f in self._growth:
            if s <= f.start_s:
                continue
            end = math.inf if f.duration_s == 0 else f.start_s + f.duration_s
            alpha += f.value * (min(s, end) - f.start_s)
        return max(alpha, 0.0)

    @property
    def has_backlash_growth(self) -> bool:
        return bool(self._growth)

    def drive_faults_due(self, s: float) -> list[tuple[int, DriveFault]]:
        """Drive faults whose time has come (each returned once): ``(drive, bit)``."""
        out: list[tuple[int, DriveFault]] = []
        while self._next_drive_fault < len(self._drive_faults):
            start, i = self._drive_faults[self._next_drive_fault]
            if s < start:
                break
            f = self.faults[i]
            out.append((f.drive, DriveFault[f.fault]))
            self._count("drive_fault", f"DRV{f.drive}")
            self._next_drive_fault += 1
        return out

    def next_drive_fault_s(self) -> float:
        """Scenario time of the next drive fault still to come (``inf`` if none)."""
        if self._next_drive_fault < len(self._drive_faults):
            return self._drive_faults[self._next_drive_fault][0]
        return math.inf

    def window_changes(self, s: float) -> list[str]:
        """Faults whose window opened or closed since the last call (for the log)."""
        if s < 0:
            return []
        out = []
        for i in self._windows:
            f = self.faults[i]
            if f.active(s) != (i in self._open):
                self._open.symmetric_difference_update({i})
                out.append(f"fault {_describe(f)}: {'on' if i in self._open else 'off'}")
        return out

    # ------------------------------------------------------------ bookkeeping

    def _count(self, what: str, target: str) -> None:
        per = self.counts.setdefault(what, {})
        per[target] = per.get(target, 0) + 1

    def describe(self) -> list[str]:
        """One human line per fault, for the start-up log."""
        return [_describe(f) for f in self.faults]


class FrameFates:
    """A :class:`FaultPlan`'s frame faults carried out on frames, in plant sub-steps.

    The rig hands every frame here, both ways, with the scenario time ``s``
    (the fault windows) and its sub-step ``j``. A message without frame faults
    passes untouched; otherwise the plan draws its fate: a dropped frame is
    gone, a corrupted one has its CRC byte inverted (a frame too short to have
    one passes unchanged), a delayed one is held ``round(delay_s / step_s)``
    sub-steps and comes back from :meth:`due_received` or :meth:`due_sent`
    (ties in the order they were held; a delay under half a sub-step is none).

    Args:
        plan: the run's faults.
        crc_byte: the index of each message's CRC byte, by name.
        step_s: the plant's sub-step.
    """

    def __init__(self, plan: FaultPlan, crc_byte: Mapping[str, int], step_s: float) -> None:
        self.plan = plan
        self._crc_byte = crc_byte
        self._dt = step_s
        self._received: list[tuple[int, int, int, bytes]] = []  # (due, seq, frame ID, data)
        self._sent: list[tuple[int, int, str, bytes]] = []  # (due, seq, name, data)
        self._seq = 0

    def received(self, name: str, frame_id: int, data: bytes, s: float, j: int) -> bytes | None:
        """A received frame to handle now (maybe corrupted), or None: lost, or held back."""
        return self._fate(name, data, s, j, self._received, frame_id)

    def sent(self, name: str, data: bytes, s: float, j: int) -> bytes | None:
        """A frame to send now (maybe corrupted), or None: lost, or held back."""
        return self._fate(name, data, s, j, self._sent, name)

    def due_received(self, j: int) -> Iterator[tuple[int, bytes]]:
        """The held received frames due at sub-step ``j``: ``(frame ID, data)``, in order."""
        held = self._received
        while held and held[0][0] <= j:
            _, _, frame_id, data = heapq.heappop(held)
            yield frame_id, data

    def due_sent(self, j: int) -> Iterator[tuple[str, bytes]]:
        """The held frames to send due at sub-step ``j``: ``(name, data)``, in order."""
        held = self._sent
        while held and held[0][0] <= j:
            _, _, name, data = heapq.heappop(held)
            yield name, data

    def next_sent_j(self) -> int | None:
        """Sub-step of the next held frame to send (None: none held)."""
        return self._sent[0][0] if self._sent else None

    def next_j(self) -> int | None:
        """Sub-step of the next held frame either way (None: none held)."""
        due = [held[0][0] for held in (self._received, self._sent) if held]
        return min(due) if due else None

    def _fate(
        self, name: str, data: bytes, s: float, j: int, held: list[Any], key: Any
    ) -> bytes | None:
        if not self.plan.has_frame_faults(name):
            return data
        fate = self.plan.frame_fate(name, s)
        if fate.drop:
            return None
        if fate.corrupt:
            data = self._corrupt(name, data)
        steps = round(fate.delay_s / self._dt)
        if steps > 0:
            self._seq += 1
            heapq.heappush(held, (j + steps, self._seq, key, data))
            return None
        return data

    def _corrupt(self, name: str, data: bytes) -> bytes:
        index = self._crc_byte[name]
        if index >= len(data):
            return data
        spoiled = bytearray(data)
        spoiled[index] ^= 0xFF
        return bytes(spoiled)


def _describe(f: FaultConfig) -> str:
    window = f"from {f.start_s:g} s" + (f" for {f.duration_s:g} s" if f.duration_s else "")
    detail: Mapping[str, str] = {
        "drop": f"{f.message} p={f.probability:g}",
        "delay": f"{f.message} {f.delay_s:g} s"
        + (f" + U[0, {f.jitter_s:g}) s" if f.jitter_s > 0 else ""),
        "corrupt_crc": f"{f.message} p={f.probability:g}",
        "counter_freeze": f.message,
        "encoder_stuck": "",
        "encoder_noise": f"sd {f.value:g} rad",
        "encoder_offset": f"{f.value:g} rad",
        "drive_fault": f"DRV{f.drive} {f.fault}",
        "backlash_growth": f"{f.value:g} rad/s",
        "bus_silence": "",
    }
    text = detail.get(f.kind, "")
    return f"{f.kind} {text} {window}".replace("  ", " ")
