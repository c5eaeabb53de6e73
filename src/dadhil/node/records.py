"""The controller node's records: the cycle log, the run's summary and timing figures.

:class:`CycleLog` holds each RUNNING cycle's figures in preallocated arrays (the
loop writes them, the recorder's child process reads them behind it from shared
memory); :class:`LoopSummary` is one run's result (:meth:`LoopSummary.to_dict` its
JSON), with :class:`LoopTiming` (how the cycles kept time) and
:class:`RecorderStats` (what the recording wrote). Data only: the loop
(:mod:`dadhil.node.loop`) fills them and the recorder (:mod:`dadhil.node.recorder`)
reads them, so neither imports the other.
"""

from __future__ import annotations

import mmap
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from dadhil.bus.realtime import Scheduling

_CYCLE_FLOATS = (
    *("rx", "sent", "sent_wall", "done_wall", "bus_ts"),
    *("u", "tau1", "tau2", "disturbance", "r", "theta_hat", "speed"),
)


@dataclass
class CycleLog:
    """Preallocated per-cycle records of the RUNNING phase (no allocation per cycle)."""

    capacity: int
    rx: np.ndarray = field(init=False)
    sent: np.ndarray = field(init=False)
    sent_wall: np.ndarray = field(init=False)  # time.time(), comparable to bus timestamps
    done_wall: np.ndarray = field(init=False)  # time.time() once both commands were out
    bus_ts: np.ndarray = field(init=False)
    counts: np.ndarray = field(init=False)
    k: np.ndarray = field(init=False)
    u: np.ndarray = field(init=False)
    tau1: np.ndarray = field(init=False)
    tau2: np.ndarray = field(init=False)
    disturbance: np.ndarray = field(init=False)
    r: np.ndarray = field(init=False)
    theta_hat: np.ndarray = field(init=False)
    speed: np.ndarray = field(init=False)
    filled: np.ndarray = field(init=False)  # [n], for a reader in another process
    n: int = 0
    _shared: mmap.mmap | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        for name in _CYCLE_FLOATS:
            setattr(self, name, np.zeros(self.capacity))
        self.counts = np.zeros(self.capacity, dtype=np.int64)
        self.k = np.zeros(self.capacity, dtype=np.int64)
        self.filled = np.zeros(1, dtype=np.int64)

    def share(self) -> None:
        """Move every array into one shared anonymous mapping (before a ``fork``), values kept.

        A forked child then sees each record the moment the loop writes it
        (:mod:`dadhil.node.recorder`); ``filled[0]`` says how many are complete.
        """
        names = (*_CYCLE_FLOATS, "counts", "k", "filled")
        sizes = [getattr(self, name).nbytes for name in names]
        self._shared = mmap.mmap(-1, max(1, sum(sizes)))
        offset = 0
        for name, size in zip(names, sizes, strict=True):
            old = getattr(self, name)
            new = np.frombuffer(self._shared, dtype=old.dtype, count=old.size, offset=offset)
            new[:] = old
            setattr(self, name, new)
            offset += size

    def full(self) -> bool:
        return self.n >= self.capacity

    def add(
        self,
        sent: float,
        done_wall: float,
        rx: float,
        sent_wall: float,
        bus_ts: float,
        cycle: tuple[Any, ...],
    ) -> None:
        """One cycle's times and its :class:`~dadhil.node.events.CycleRecord` (or a tuple in
        its order); a full log keeps what it has."""
        i = self.n
        if i >= self.capacity:
            return
        self.sent[i] = sent
        self.done_wall[i] = done_wall
        self.rx[i] = rx
        self.sent_wall[i] = sent_wall
        self.bus_ts[i] = bus_ts
        (
            self.k[i],
            self.counts[i],
            self.u[i],
            self.tau1[i],
            self.tau2[i],
            self.disturbance[i],
            self.r[i],
            self.theta_hat[i],
            self.speed[i],
        ) = cycle
        self.n = i + 1
        self.filled[0] = i + 1


@dataclass(frozen=True)
class LoopTiming:
    """How the RUNNING cycles kept time (microseconds unless the name says otherwise)."""

    latency_p50_us: float | None
    latency_p99_us: float | None
    latency_max_us: float
    # From the frame's bus timestamp: includes any time it waited in our queue.
    latency_from_bus_p50_us: float | None
    latency_from_bus_p99_us: float | None
    latency_from_bus_max_us: float
    missed_cycles: int
    missed_fraction: float
    enc_interval_p50_us: float | None
    enc_interval_max_us: float
    enc_gaps_over_3_periods: int
    encoder_timeout_us: float
    enc_jitter_p99_us: float | None
    cmd_interval_p50_us: float | None
    cmd_jitter_p99_us: float | None
    duration_s: float


@dataclass(frozen=True)
class LoopSummary:
    """The result of one controller run; :meth:`to_dict` is its JSON."""

    scenario: str
    drive: str
    observer: str
    rate_hz: float
    cycles: int
    phase: str
    cause: str | None  # why it ended in SAFE, one line (None after a clean run)
    safe_cause: str | None  # the SafeCause's value
    lost_encoder_frames: int
    sequence_gaps: int
    # RUNNING periods whose reading never came, by the bus's clock (realtime: the
    # encoder skipped them, its counter stepping by one); coasted through.
    skipped_encoder_periods: int
    rejected: dict[str, int]
    estop_sent: bool
    safe_entered_wall: float | None
    last_encoder_wall: float | None
    metrics: dict[str, Any]  # dadhil.control.metrics over the RUNNING cycles (empty: none)
    timing: LoopTiming | None
    recording: RecorderStats | None = None  # with --record / --foxglove
    angle_source: str = "load"  # [drive] angle_source: what the controller read
    # Whose angle the metrics are of: "ENC_POS" (the load encoder), or "reading" (the
    # controller's own, a motor-side one when no load encoder was on the bus).
    tracking_of: str = "ENC_POS"
    profile: str = "dadhil"  # [drive] profile: the drives' protocol (dadhil, odrive)
    bus: str = ""  # python-can's channel_info of the bus the controller ran on
    scheduling: Scheduling | None = None  # what the host granted the loop (None: not asked)
    # The loop thread's CPU time over its RUNNING cycles, per cycle (None: none ran).
    cpu_per_cycle_us: float | None = None
    # RUNNING cycles the compiled kernel ran (dadhil.node.kernel; None: no kernel)
    kernel_cycles: int | None = None

    def to_dict(self) -> dict[str, Any]:
        skip = ("metrics", "timing", "recording", "scheduling")
        out = {k: v for k, v in asdict(self).items() if k not in skip}
        out["scheduling"] = None if self.scheduling is None else self.scheduling.to_dict()
        out.update(self.metrics)
        if self.timing is not None:
            out.update(asdict(self.timing))
        if self.recording is not None:
            out.update(self.recording.to_dict())
        return out


@dataclass(frozen=True)
class RecorderStats:
    """What the recorder wrote, and what it could not (in the run's summary)."""

    frames: int
    cycles: int
    events: int
    dropped_frames: int
    error: str | None  # a sink that failed (the run went on without it)

    def to_dict(self) -> dict[str, Any]:
        return {
            "recorded_frames": self.frames,
            "recorded_cycles": self.cycles,
            "recorded_events": self.events,
            "record_dropped_frames": self.dropped_frames,
            "record_error": self.error,
        }
