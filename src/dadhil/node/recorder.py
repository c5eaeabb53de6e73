"""The controller's recording: what its loop saw and did, written by a thread of its own.

What it is for
    ``dadhil run/hil --record FILE.mcap`` (and ``--foxglove``): the frames the
    loop received and sent, each RUNNING cycle's figures and the phase changes,
    in an MCAP file (:class:`~dadhil.bus.mcaplog.McapWriter`'s channels) and,
    live, to any other :class:`Sink`. The loop never waits on disk.

How the loop hands things over
    The loop thread only appends references: each frame it received (the
    python-can message itself) and each command it sent (its ID, bytes and wall
    time) go into a bounded queue (a :class:`collections.deque`, whose append is
    atomic: no lock); a frame that finds it full is counted in
    :attr:`RecorderStats.dropped_frames`, never lost silently. The cycles are
    already in the loop's preallocated :class:`~dadhil.node.loop.CycleLog`,
    which the thread reads behind the loop (up to its ``n``), so no cycle
    record is ever dropped. Every ``interval_s`` the thread takes what is new
    and writes it to every sink.

Channels written (besides the bus channels of the MCAP writer)
    ``/dadhil/controller`` (JSON, schema ``dadhil.ControllerCycle``, at the
    cycle's wall time once its commands were out): ``k``, ``t`` (reference
    time k T), ``counts`` (null for a predicted cycle), ``theta`` (the reading,
    rad), ``r``, ``e`` (theta - r), ``theta_hat``, ``omega_hat`` (the
    controller's estimates), ``disturbance`` (the observer's d, rad/s^2), ``u``,
    ``tau1``, ``tau2`` (N m), ``latency_us`` (frame read to both commands sent),
    ``phase`` (the phase the cycle ran in: RUNNING; the node's phase changes are
    the other topic). ``/dadhil/events`` (``dadhil.PhaseChange``): ``old``, ``new``,
    ``cause`` (the SAFE cause's detail, else null).

The GIL
    While this thread runs Python code, the loop thread waking from ``recv``
    waits for the interpreter lock up to the switch interval (5 ms by default):
    :meth:`LoopRecorder.start` sets it to :data:`SWITCH_INTERVAL_S` for the run
    (and restores it), so a wake-up waits at most that long.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import can

from dadhil.protocol.encoder import counts_to_rad

if TYPE_CHECKING:
    from dadhil.bus.mcaplog import McapWriter
    from dadhil.node.loop import CycleLog
    from dadhil.node.supervisor import PhaseChange, Supervisor

log = logging.getLogger("dadhil.node")

CONTROLLER_TOPIC = "/dadhil/controller"
SUPERVISOR_METADATA = "dadhil.supervisor"  # the SupervisorOptions of the run, as JSON
EVENTS_TOPIC = "/dadhil/events"
SWITCH_INTERVAL_S = 2e-4
DEFAULT_QUEUE = 1 << 16  # frames: 20 s of a 1 kHz run's traffic
DEFAULT_INTERVAL_S = 0.02

_NUM = {"type": "number"}
_NUM_OR_NULL = {"type": ["number", "null"]}
CONTROLLER_SCHEMA: dict[str, Any] = {
    "title": "dadhil.ControllerCycle",
    "description": "One RUNNING control cycle of the dadhil controller node",
    "type": "object",
    "properties": {
        "k": {"type": "integer", "description": "cycle index since RUNNING"},
        "t": {**_NUM, "description": "reference time k T [s]"},
        "counts": {"type": ["integer", "null"], "description": "encoder reading used"},
        "theta": {**_NUM_OR_NULL, "description": "the reading [rad]"},
        "r": {**_NUM, "description": "reference [rad]"},
        "e": {**_NUM_OR_NULL, "description": "theta - r [rad]"},
        "theta_hat": {**_NUM, "description": "estimated angle [rad]"},
        "omega_hat": {**_NUM, "description": "estimated speed [rad/s]"},
        "disturbance": {
            **_NUM,
            "description": "the observer's disturbance estimate d, an acceleration [rad/s^2] "
            "(gravity and load lumped, docs/design.md 3.1)",
        },
        "u": {**_NUM, "description": "net torque command [N m]"},
        "tau1": {**_NUM, "description": "drive 1 torque [N m]"},
        "tau2": {**_NUM, "description": "drive 2 torque [N m]"},
        "latency_us": {**_NUM, "description": "frame read to both commands sent [us]"},
        "phase": {"type": "string"},
    },
    "required": ["k", "t", "r", "u", "tau1", "tau2", "phase"],
}
EVENTS_SCHEMA: dict[str, Any] = {
    "title": "dadhil.PhaseChange",
    "type": "object",
    "properties": {
        "old": {"type": "string"},
        "new": {"type": "string"},
        "cause": {"type": ["string", "null"]},
    },
    "required": ["old", "new"],
}


class Sink(Protocol):
    """Where the recorder writes (an MCAP file, a live server); called from its thread only."""

    def frame(self, msg: can.Message) -> None: ...

    def json(self, topic: str, schema: dict[str, Any], record: dict[str, Any], ns: int) -> None: ...

    def close(self) -> None: ...


class McapSink:
    """A :class:`Sink` over an :class:`McapWriter` (the bus channels and the JSON topics)."""

    def __init__(self, writer: McapWriter) -> None:
        self.writer = writer

    def frame(self, msg: can.Message) -> None:
        self.writer.on_message_received(msg)

    def json(self, topic: str, schema: dict[str, Any], record: dict[str, Any], ns: int) -> None:
        self.writer.write_json(topic, schema["title"], schema, record, ns)

    def close(self) -> None:
        self.writer.stop()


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


class LoopRecorder:
    """Records one controller run into ``sinks`` from a background thread.

    The loop calls :meth:`received`, :meth:`sent` and :meth:`changed` (cheap,
    never blocking) and :meth:`start` / :meth:`stop` around the run.
    """

    def __init__(
        self,
        sinks: Sequence[Sink],
        channel: str | int | None,
        *,
        queue_size: int = DEFAULT_QUEUE,
        interval_s: float = DEFAULT_INTERVAL_S,
    ) -> None:
        if queue_size < 1:
            raise ValueError(f"queue_size must be at least 1, not {queue_size}")
        self.sinks = list(sinks)
        self.channel = channel
        self.queue_size = queue_size
        self.interval_s = interval_s
        self._queue: deque[Any] = deque()
        self.dropped = 0
        self._frames = 0
        self._cycles = 0
        self._events = 0
        self._error: str | None = None
        self._done = 0  # cycles of the log written
        self._log: CycleLog | None = None
        self._sup: Supervisor | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._switch = sys.getswitchinterval()

    # ------------------------------------------------------------ loop thread

    def received(self, msg: can.Message) -> None:
        q = self._queue
        if len(q) < self.queue_size:
            q.append(msg)
        else:
            self.dropped += 1

    def sent(self, wall: float, frame_id: int, data: bytes) -> None:
        q = self._queue
        if len(q) < self.queue_size:
            q.append((wall, frame_id, data))
        else:
            self.dropped += 1

    def changed(self, changes: Sequence[PhaseChange], cause: str | None) -> None:
        """Phase changes; ``cause`` goes with a change to SAFE (kept even when the
        frame queue is full: there are few)."""
        wall = time.time()
        for c in changes:
            why = cause if c.new.value == "SAFE" else None
            self._queue.append(("event", wall, c.old.value, c.new.value, why))

    def start(self, cycle_log: CycleLog, supervisor: Supervisor) -> None:
        """Begin: the supervisor's rules go into the MCAP file (``dadhil rerun`` needs them)."""
        self._log = cycle_log
        self._sup = supervisor
        options = json.dumps(dataclasses.asdict(supervisor.options))
        for sink in self.sinks:
            if isinstance(sink, McapSink):
                sink.writer.write_metadata(SUPERVISOR_METADATA, {"options": options})
        self._switch = sys.getswitchinterval()
        sys.setswitchinterval(min(self._switch, SWITCH_INTERVAL_S))
        self._thread = threading.Thread(target=self._run, name="dadhil-recorder", daemon=True)
        self._thread.start()

    def stop(self) -> RecorderStats:
        """Write what is left, close the sinks; the stats (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
            sys.setswitchinterval(self._switch)
        self._drain()
        for sink in self.sinks:
            try:
                sink.close()
            except Exception as exc:  # the run's results are kept; the file says what it has
                self._fail(exc)
        self.sinks = []
        return self.stats

    @property
    def stats(self) -> RecorderStats:
        return RecorderStats(self._frames, self._cycles, self._events, self.dropped, self._error)

    # --------------------------------------------------------- its own thread

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            self._drain()

    def _fail(self, exc: BaseException) -> None:
        if self._error is None:
            self._error = f"{type(exc).__name__}: {exc}"
            log.error("recording failed, the run goes on without it: %s", self._error)

    def _drain(self) -> None:
        if not self.sinks:
            return
        try:
            self._write_frames()
            self._write_cycles()
        except Exception as exc:  # a full disk, a closed socket: never the loop's problem
            self._fail(exc)
            self.sinks = []

    def _write_frames(self) -> None:
        q = self._queue
        channel = self.channel
        sinks = self.sinks
        for _ in range(len(q)):
            item = q.popleft()
            if isinstance(item, can.Message):
                for sink in sinks:
                    sink.frame(item)
                self._frames += 1
            elif item[0] == "event":
                _, wall, old, new, cause = item
                record = {"old": old, "new": new, "cause": cause}
                for sink in sinks:
                    sink.json(EVENTS_TOPIC, EVENTS_SCHEMA, record, int(wall * 1e9))
                self._events += 1
            else:
                wall, frame_id, data = item
                msg = can.Message(
                    timestamp=wall,
                    arbitration_id=frame_id,
                    is_extended_id=False,
                    data=data,
                    is_rx=False,
                    channel=channel,
                )
                for sink in sinks:
                    sink.frame(msg)
                self._frames += 1

    def _write_cycles(self) -> None:
        lg, sup = self._log, self._sup
        if lg is None or sup is None:
            return
        end = lg.n
        if end <= self._done:
            return
        from dadhil.node.supervisor import NO_READING

        period = sup.period
        cpr = sup.scenario.encoder.counts_per_rev
        sinks = self.sinks
        for i in range(self._done, end):
            counts = int(lg.counts[i])
            r = float(lg.r[i])
            theta = None if counts == NO_READING else counts_to_rad(counts, cpr)
            k = int(lg.k[i])
            record = {
                "k": k,
                "t": k * period,
                "counts": None if theta is None else counts,
                "theta": theta,
                "r": r,
                "e": None if theta is None else theta - r,
                "theta_hat": float(lg.theta_hat[i]),
                "omega_hat": float(lg.speed[i]),
                "disturbance": float(lg.disturbance[i]),
                "u": float(lg.u[i]),
                "tau1": float(lg.tau1[i]),
                "tau2": float(lg.tau2[i]),
                "latency_us": float(lg.sent[i] - lg.rx[i]) * 1e6,
                "phase": "RUNNING",
            }
            ns = int(float(lg.done_wall[i]) * 1e9)
            for sink in sinks:
                sink.json(CONTROLLER_TOPIC, CONTROLLER_SCHEMA, record, ns)
        self._cycles += end - self._done
        self._done = end
