"""The controller's recording: what its loop saw and did, written by a process of its own.

What it is for
    ``dadhil run/hil --record FILE.mcap`` (and ``--foxglove``): the frames the
    loop received and sent, each RUNNING cycle's figures and the phase changes,
    in an MCAP file (:class:`~dadhil.bus.mcaplog.McapWriter`'s channels) and,
    live, to any other :class:`Sink`. The loop never waits on disk.

Why a process, and how the loop hands things over
    A recorder *thread* in the controller's process was measured first
    (``tools/bench_hil.py``, 1 kHz): it doubled the latency p99 (360 to 760 us)
    and missed 1.6 % of the cycles, because a loop thread waking from ``recv``
    waits for the interpreter lock while the recorder encodes. So the writing
    happens in a child process (forked at :meth:`LoopRecorder.start`, sinks
    built there), and the loop only writes into shared memory:

    * each frame it received or sent goes into a ring of fixed 32-byte slots
      (one ``struct.pack_into``, about 1 us, no lock, no system call); a
      recorder that falls a whole ring behind finds overwritten slots and
      counts them in :attr:`RecorderStats.dropped_frames`, never silently;
    * the cycles are already in the loop's preallocated
      :class:`~dadhil.node.records.CycleLog`, whose arrays move into shared
      memory at the start; the child reads them behind the loop (its
      ``filled`` counter), so no cycle record is ever dropped;
    * the phase changes (a few per run) go through a non-blocking pipe.

    Every ``interval_s`` the child takes what is new and writes it to every
    sink, in the idle scheduling class (``SCHED_IDLE``: only on a CPU that nothing
    else wants, so it never delays the loop or the emulator). It ignores SIGINT
    (the loop handles Ctrl-C and then stops it), ends
    its file cleanly on SIGTERM and when the controller's process dies
    (``PR_SET_PDEATHSIG``).

Channels written (besides the bus channels of the MCAP writer)
    ``/dadhil/controller`` (JSON, schema ``dadhil.ControllerCycle``, at the
    cycle's wall time once its commands were out): ``k``, ``t`` (reference
    time k T), ``counts`` (null for a predicted cycle), ``theta`` (the reading,
    rad), ``r``, ``e`` (theta - r), ``theta_hat``, ``omega_hat`` (the
    controller's estimates), ``disturbance`` (the observer's d, rad/s^2), ``u``,
    ``tau1``, ``tau2`` (N m), ``latency_us`` (frame read to both commands sent),
    ``phase`` (the phase the cycle ran in: RUNNING; the node's phase changes are
    the other topic). ``/dadhil/events`` (``dadhil.PhaseChange``): ``old``,
    ``new``, ``cause`` (the SAFE cause's detail, else null).

Limits
    Linux (``fork``, ``prctl``). The child inherits the parent's open files
    (the bus socket among them) until it exits at the end of the run.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import mmap
import multiprocessing
import os
import select
import signal
import struct
import threading
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, Protocol

import can

from dadhil.bus.port import EXTENDED
from dadhil.bus.shell import die_with_parent
from dadhil.errors import DadhilError
from dadhil.node.records import CycleLog, RecorderStats
from dadhil.protocol.encoder import counts_to_rad

if TYPE_CHECKING:
    from dadhil.bus.mcaplog import McapWriter
    from dadhil.node.events import PhaseChange
    from dadhil.node.supervisor import Supervisor

log = logging.getLogger("dadhil.node")

CONTROLLER_TOPIC = "/dadhil/controller"
SUPERVISOR_METADATA = "dadhil.supervisor"  # the SupervisorOptions of the run, as JSON
EVENTS_TOPIC = "/dadhil/events"
DEFAULT_QUEUE = 1 << 16  # ring slots: 20 s of a 1 kHz run's traffic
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
    """Where the recorder writes (an MCAP file, a live server); used in its process only."""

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


class RecorderError(DadhilError):
    """The recorder could not start (its file, its live server): before the run."""


SinkFactory = Callable[[], Sequence[Sink]]

# One frame in the ring: sequence number, timestamp, ID, flags, DLC, 8 data bytes.
_SLOT = struct.Struct("<QdIBB8s2x")
_HEAD = struct.Struct("<Q")
_RING_HEADER = 64
_RX, _EXT, _ERR, _RTR = 1, 2, 4, 8
_KEEP_CLEAR = 64  # slots behind the writer the reader never reads (they may be rewritten)
START_TIMEOUT_S = 30.0


class LoopRecorder:
    """Records one controller run from a child process into the sinks ``make_sinks`` builds.

    The loop calls :meth:`received`, :meth:`sent` and :meth:`changed` (cheap,
    never blocking, never raising) and :meth:`start` / :meth:`stop` around
    the run. ``make_sinks`` runs in the child.
    """

    def __init__(
        self,
        make_sinks: SinkFactory,
        channel: str | int | None,
        *,
        queue_size: int = DEFAULT_QUEUE,
        interval_s: float = DEFAULT_INTERVAL_S,
    ) -> None:
        if queue_size < 2 * _KEEP_CLEAR:
            raise ValueError(f"queue_size must be at least {2 * _KEEP_CLEAR}, not {queue_size}")
        self.make_sinks = make_sinks
        self.channel = channel
        self.queue_size = queue_size
        self.interval_s = interval_s
        self.live_port: int | None = None  # the live server's port, once started
        self._ring = mmap.mmap(-1, _RING_HEADER + queue_size * _SLOT.size)
        self._head = 0
        self._events_r, self._events_w = os.pipe()
        os.set_blocking(self._events_w, False)
        self._result_r, self._result_w = os.pipe()
        self._child: Any = None
        self._lost_events = 0
        self._stats: RecorderStats | None = None

    # ------------------------------------------------------------ loop thread

    def received(self, msg: can.Message) -> None:
        flags = _RX
        if msg.is_extended_id:
            flags |= _EXT
        if msg.is_error_frame:
            flags |= _ERR
        if msg.is_remote_frame:
            flags |= _RTR
        self._put(msg.timestamp, msg.arbitration_id, flags, msg.dlc, bytes(msg.data[:8]))

    def received_frame(self, frame_id: int, data: bytes, timestamp: float) -> None:
        """A frame as a :class:`~dadhil.bus.port.FramePort` gives it (the loop's hot path)."""
        if frame_id & EXTENDED:
            self._put(timestamp, frame_id & ~EXTENDED, _RX | _EXT, len(data), data[:8])
        else:
            self._put(timestamp, frame_id, _RX, len(data), data[:8])

    def sent(self, wall: float, frame_id: int, data: bytes) -> None:
        self._put(wall, frame_id, 0, len(data), data[:8])

    def _put(self, stamp: float, frame_id: int, flags: int, dlc: int, data: bytes) -> None:
        """One frame into the ring the child reads (no allocation, no lock: one writer)."""
        h = self._head
        _SLOT.pack_into(
            self._ring,
            _RING_HEADER + (h % self.queue_size) * _SLOT.size,
            h,
            stamp,
            frame_id,
            flags,
            dlc,
            data,
        )
        self._head = h + 1
        _HEAD.pack_into(self._ring, 0, h + 1)

    def changed(self, changes: Sequence[PhaseChange], cause: str | None) -> None:
        """Phase changes; ``cause`` goes with a change to SAFE."""
        wall = time.time()
        for c in changes:
            why = cause if c.new.value == "SAFE" else None
            line = json.dumps({"wall": wall, "old": c.old.value, "new": c.new.value, "cause": why})
            self._write_event(line)

    def _write_event(self, line: str) -> None:
        try:
            os.write(self._events_w, line.encode() + b"\n")
        except OSError:  # a full pipe (the child stuck) or a dead child: counted, not fatal
            self._lost_events += 1

    # ------------------------------------------------------------ start, stop

    def start(self, cycle_log: CycleLog, supervisor: Supervisor) -> None:
        """Move the cycle log into shared memory and fork the recording process.

        Raises:
            RecorderError: the child could not build its sinks (the file, the
                server's port), before anything was sent.
        """
        cycle_log.share()
        options = json.dumps(dataclasses.asdict(supervisor.options))
        period = supervisor.period
        cpr = supervisor.scenario.encoder.counts_per_rev
        ctx = multiprocessing.get_context("fork")
        self._child = ctx.Process(
            target=self._child_main,
            args=(cycle_log, options, period, cpr),
            name="dadhil-recorder",
            daemon=True,
        )
        self._child.start()
        os.close(self._result_w)
        os.close(self._events_r)
        reply = self._read_result(START_TIMEOUT_S)
        if reply is None or "error" in reply:
            self._child.join(5)
            why = "it did not start" if reply is None else reply["error"]
            raise RecorderError(f"recording: {why}")
        self.live_port = reply.get("live_port")

    def stop(self) -> RecorderStats:
        """Tell the child to write what is left and close its sinks; the stats (idempotent)."""
        if self._stats is not None:
            return self._stats
        if self._child is None:
            self._stats = RecorderStats(0, 0, 0, 0, "the recorder never started")
            return self._stats
        os.set_blocking(self._events_w, True)
        with contextlib.suppress(OSError):
            os.write(self._events_w, b'{"stop": true}\n')
        reply = self._read_result(120.0)
        self._child.join(10)
        if self._child.is_alive():
            self._child.kill()
        os.close(self._events_w)
        os.close(self._result_r)
        if reply is None:
            code = self._child.exitcode
            self._stats = RecorderStats(0, 0, 0, 0, f"the recorder process ended ({code})")
        else:
            error = reply.get("error")
            if self._lost_events:
                error = (error or "") + f"{self._lost_events} phase changes not handed over"
            self._stats = RecorderStats(
                reply["frames"], reply["cycles"], reply["events"], reply["dropped"], error
            )
        return self._stats

    def _read_result(self, timeout: float) -> dict[str, Any] | None:
        ready, _, _ = select.select([self._result_r], [], [], timeout)
        if not ready:
            return None
        data = b""
        while not data.endswith(b"\n"):
            chunk = os.read(self._result_r, 65536)
            if not chunk:
                break
            data += chunk
        try:
            reply: dict[str, Any] = json.loads(data.splitlines()[0]) if data else {}
        except ValueError:
            return None
        return reply or None

    # -------------------------------------------------------------- the child

    def _child_main(self, lg: CycleLog, options: str, period: float, cpr: int) -> None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the loop's to handle
        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        die_with_parent()
        # Behind the loop and the emulator on a busy host: the ring waits for us, they do
        # not. SCHED_IDLE runs only on a CPU nothing else wants, and a waking loop preempts
        # it at once (nice 10 measured 0.4 % missed cycles at 1 kHz, against 0.02 % off).
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        os.close(self._events_w)
        os.close(self._result_r)
        writer = _ChildWriter(self, lg, period, cpr)
        try:
            sinks = list(self.make_sinks())
        except Exception as exc:
            self._reply({"error": f"{type(exc).__name__}: {exc}" if not str(exc) else str(exc)})
            return
        writer.sinks = sinks
        live = next((getattr(s, "port", None) for s in sinks if hasattr(s, "port")), None)
        for sink in sinks:
            if isinstance(sink, McapSink):
                sink.writer.write_metadata(SUPERVISOR_METADATA, {"options": options})
        self._reply({"ready": True, "live_port": live})
        events = os.fdopen(self._events_r, "rb", buffering=0)
        os.set_blocking(self._events_r, False)
        pending = b""
        done = False
        while not done:
            ready, _, _ = select.select([events], [], [], self.interval_s)
            if ready:
                try:
                    chunk = os.read(self._events_r, 65536)
                except BlockingIOError:
                    chunk = b""
                if not chunk:
                    done = True  # the loop's end of the pipe closed: it is gone
                pending += chunk
                *lines, pending = pending.split(b"\n")
                for line in lines:
                    item = json.loads(line)
                    if item.get("stop"):
                        done = True
                    else:
                        writer.event(item)
            if stop.is_set():
                done = True
            writer.drain()
        writer.drain()
        writer.close()
        self._reply(writer.result())

    def _reply(self, payload: dict[str, Any]) -> None:
        with contextlib.suppress(OSError):
            os.write(self._result_w, json.dumps(payload).encode() + b"\n")


class _ChildWriter:
    """The child's side: reads the ring, the cycle log and the events, writes the sinks."""

    def __init__(self, rec: LoopRecorder, lg: CycleLog, period: float, cpr: int) -> None:
        self.rec = rec
        self.lg = lg
        self.period = period
        self.cpr = cpr
        self.sinks: list[Sink] = []
        self.tail = 0
        self.frames = 0
        self.dropped = 0
        self.cycles = 0
        self.events = 0
        self.error: str | None = None
        self._ring = rec._ring
        self._size = rec.queue_size

    def fail(self, exc: BaseException) -> None:
        if self.error is None:
            self.error = f"{type(exc).__name__}: {exc}"
            log.error("recording failed, the run goes on without it: %s", self.error)
        self.sinks = []

    def event(self, item: dict[str, Any]) -> None:
        record = {"old": item["old"], "new": item["new"], "cause": item.get("cause")}
        try:
            for sink in self.sinks:
                sink.json(EVENTS_TOPIC, EVENTS_SCHEMA, record, int(item["wall"] * 1e9))
        except Exception as exc:
            self.fail(exc)
        self.events += 1

    def drain(self) -> None:
        try:
            self._frames()
            self._cycles()
        except Exception as exc:  # a full disk, a closed socket: never the loop's problem
            self.fail(exc)

    def _frames(self) -> None:
        ring, size, slot = self._ring, self._size, _SLOT
        (head,) = _HEAD.unpack_from(ring, 0)
        oldest = head - size + _KEEP_CLEAR
        if self.tail < oldest:
            self.dropped += oldest - self.tail
            self.tail = oldest
        channel = self.rec.channel
        sinks = self.sinks
        if not sinks:  # failed earlier (reported): nothing more is written
            self.tail = head
            return
        for seq in range(self.tail, head):
            self.tail = seq + 1
            got, ts, ident, flags, dlc, data = slot.unpack_from(
                ring, _RING_HEADER + (seq % size) * slot.size
            )
            if got != seq:  # rewritten while we read: the writer lapped us
                self.dropped += 1
                continue
            msg = can.Message(
                timestamp=ts,
                arbitration_id=ident,
                is_extended_id=bool(flags & _EXT),
                is_error_frame=bool(flags & _ERR),
                is_remote_frame=bool(flags & _RTR),
                is_rx=bool(flags & _RX),
                dlc=dlc,
                data=data[:dlc],
                channel=channel,
            )
            for sink in sinks:
                sink.frame(msg)
            self.frames += 1

    def _cycles(self) -> None:
        from dadhil.node.reading import NO_READING

        lg = self.lg
        end = int(lg.filled[0])
        if end <= self.cycles or not self.sinks:
            return
        period, cpr, sinks = self.period, self.cpr, self.sinks
        for i in range(self.cycles, end):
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
            self.cycles = i + 1

    def close(self) -> None:
        for sink in self.sinks:
            try:
                sink.close()
            except Exception as exc:  # the file says what it has (dadhil log recover)
                self.fail(exc)

    def result(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "cycles": self.cycles,
            "events": self.events,
            "dropped": self.dropped,
            "error": self.error,
        }
