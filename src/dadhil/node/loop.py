"""The controller node's shell: bus, clock and records around the pure :class:`Supervisor`.

Each wake-up moves events in and frames out, nothing else: **read** a frame
(or learn that the bus was idle), hand it with the time to the supervisor
(:mod:`dadhil.node.supervisor`, which decodes it, steps the controller and
decides the phase), **write** the frames it returns, and keep the timestamps
of RUNNING cycles in preallocated arrays. The garbage collector is off while
the loop runs. Nothing is drawn here: a monitor in another process
(``dadhil monitor``) reads the bus and this node's telemetry
(:mod:`dadhil.node.telemetry`).

Time: the shell's clock is ``time.perf_counter()`` (monotonic); the frames'
bus timestamps are ``time.time()`` (the sender's send time on unixcan, the
kernel's receive time on SocketCAN). Latency is measured from the moment
``recv`` returned the encoder frame to the moment the second command was
handed to the bus. A cycle is *missed* when the next encoder frame was already
on the bus (its bus timestamp) before the commands of the previous one went out.

Limits: one bus, one controller, Linux (SCHED_FIFO by default and ``--cpu`` where
permitted, :mod:`dadhil.bus.realtime`; the summary says what the run got, and the
thread's CPU time per RUNNING cycle). A failed send enters SAFE; SAFE's own sends
wait at most 10 ms.
"""

from __future__ import annotations

import gc
import logging
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import can
import numpy as np

from dadhil.bus.port import FramePort, frame_port
from dadhil.bus.realtime import Scheduling, apply_realtime
from dadhil.bus.shell import install_stop_handlers
from dadhil.bus.timing import percentile
from dadhil.config import Scenario
from dadhil.control.metrics import scenario_metrics
from dadhil.errors import DadhilError
from dadhil.node.events import NOTHING, CycleRecord, Output, Phase, SupervisorOptions
from dadhil.node.kernel import O_CMD2, O_K, O_SPEED, O_U, CycleKernel
from dadhil.node.reading import NO_READING
from dadhil.node.recorder import LoopRecorder
from dadhil.node.records import CycleLog, LoopSummary, LoopTiming, RecorderStats
from dadhil.node.supervisor import Supervisor
from dadhil.node.telemetry import TELEMETRY_PERIOD_S, Telemetry
from dadhil.protocol.encoder import counts_to_rad

log = logging.getLogger("dadhil.node")

SAFE_SEND_TIMEOUT_S = 0.01
LOCKSTEP_WALL_TIMEOUT_S = 120.0  # start and arm timeouts of a lockstep run (wall clock)
BUS_TIME_TOLERANCE_S = 2.0  # a frame's bus timestamp this far from our wall clock is not used
_SAFE = Phase.SAFE  # a module global: Phase.SAFE costs ~170 ns per read on Python 3.11
SPIN_S = 100e-6


@dataclass(frozen=True)
class LoopOptions:
    """The supervisor's rules and the shell's host settings of one run."""

    supervisor: SupervisorOptions
    rt_priority: int | None = None  # SCHED_FIFO priority (None: the default; 0: off)
    cpu: int | None = None  # CPU affinity
    # Busy-poll from this long before the next ENC_POS is due to this long after it;
    # block in the kernel at every other moment (0: never spin).
    spin_s: float = SPIN_S

    @classmethod
    def for_run(
        cls,
        scenario: Scenario,
        *,
        duration_s: float | None,
        encoder_timeout_ms: float | None,
        rt_priority: int | None = None,
        cpu: int | None = None,
        start_timeout_s: float = 10.0,
        encoder_may_skip: bool = False,
        spin_s: float = SPIN_S,
    ) -> LoopOptions:
        """Options of a command-line run: the scenario's duration unless one is given.

        ``encoder_may_skip``: the encoder is our emulator, its frames stamped with its
        send times (unixcan), so its skipped periods are told by bus time (realtime).
        """
        lockstep = scenario.emulator.timing == "lockstep"
        return cls(
            SupervisorOptions(
                duration_s=scenario.duration_s if duration_s is None else duration_s,
                # Lockstep runs as fast as the host allows: a slow one (a VM under
                # emulation) needs far more wall time to boot and arm the drives.
                start_timeout_s=max(start_timeout_s, LOCKSTEP_WALL_TIMEOUT_S)
                if lockstep
                else start_timeout_s,
                arm_timeout_s=LOCKSTEP_WALL_TIMEOUT_S if lockstep else 10.0,
                encoder_timeout_periods=encoder_timeout_periods(
                    encoder_timeout_ms, scenario.period_s, scenario.emulator.timing
                ),
                bus_time_is_plant_time=scenario.emulator.timing == "realtime",
                encoder_may_skip=encoder_may_skip and scenario.emulator.timing == "realtime",
            ),
            rt_priority=rt_priority,
            cpu=cpu,
            spin_s=spin_s,
        )


def encoder_timeout_periods(timeout_ms: float | None, period_s: float, timing: str) -> float:
    """The encoder timeout in periods: 3 by default (docs/design.md §4.5), or ``timeout_ms``.

    In lockstep the emulator only answers our commands, so wall-clock silence
    means a slow machine, not a dead encoder: the default there is 10 s.
    """
    if timeout_ms is not None:
        if timeout_ms <= 0:
            raise DadhilError(f"--encoder-timeout-ms {timeout_ms:g}: must be positive")
        return timeout_ms * 1e-3 / period_s
    return 3.0 if timing == "realtime" else 10.0 / period_s


FIFO_SPIN_SHARE = 0.5
"""Under SCHED_FIFO the controller's unixcan spin (``--spin-us``, ``busy_poll_us``) is at
most this share of the period: the spin in ``recv`` then ends before the next encoder
frame and the loop blocks in the kernel once per period (docs/design.md §5.4)."""


def check_fifo_spin(spin_us: float | None, rt_priority: int | None, period_s: float) -> None:
    """Refuse a spin that would keep a SCHED_FIFO loop from sleeping in every period.

    The loop busy-polls from ``spin_us`` before the next ENC_POS is due to ``spin_us``
    after it: that window, twice ``spin_us``, may take at most FIFO_SPIN_SHARE of the period.
    """
    limit_us = FIFO_SPIN_SHARE * period_s * 1e6
    if spin_us is not None and rt_priority != 0 and 2.0 * spin_us > limit_us:
        raise DadhilError(
            f"--spin-us {spin_us:g}: with SCHED_FIFO (the default) the busy-poll window "
            f"(twice --spin-us) is at most {FIFO_SPIN_SHARE:.0%} of the period "
            f"({limit_us:g} us), so that the loop sleeps in every period; --rt-priority 0 "
            "to spin longer at normal priority"
        )


class ControlLoop:
    """One controller on one bus; :meth:`run` returns the :class:`LoopSummary`."""

    def __init__(
        self,
        bus: can.BusABC,
        scenario: Scenario,
        options: LoopOptions,
        *,
        supervisor: Supervisor | None = None,
        peer_alive: Callable[[], bool] | None = None,
        telemetry: Telemetry | None = None,
        recorder: LoopRecorder | None = None,
    ) -> None:
        self.bus = bus
        self.recorder = recorder
        self.scenario = scenario
        self.options = options
        self.supervisor = supervisor or Supervisor(scenario, options.supervisor)
        self.peer_alive = peer_alive  # e.g. "the emulator process still runs"
        sup = self.supervisor
        self.log = CycleLog(math.ceil(options.supervisor.duration_s / sup.period) + 16)
        self.port: FramePort = frame_port(bus)  # frames without can.Message (dadhil.bus.port)
        self.telemetry = telemetry
        self._telemetry_cycles = max(1, round(TELEMETRY_PERIOD_S / sup.period))
        self._stop: str | None = None
        self._wall_offset = time.time() - time.perf_counter()
        self.safe_wall: float | None = None
        self.summary: LoopSummary | None = None
        self.scheduling: Scheduling | None = None  # what run_controller got from the host
        # (thread CPU time, cycles logged) when RUNNING began and when it ended
        self._running_cpu: list[tuple[float, int]] = []

    def request_stop(self, signal_name: str) -> None:
        """Ask for SAFE at the next wake-up (safe to call from a signal handler)."""
        self._stop = signal_name

    # -------------------------------------------------------------------- run

    def run(self) -> LoopSummary:
        """Run to the end of the scenario or to SAFE; nothing recorded is lost."""
        clock = time.perf_counter
        # Only our IDs reach recv: in the kernel on SocketCAN, in python-can elsewhere
        # (the shells also pass them at open, before anything can queue up).
        filters = cast("can.typechecking.CanFilters", self.supervisor.can_filters)
        self.bus.set_filters(filters)
        self._drain()
        self._wall_offset = time.time() - clock()
        if self.recorder is not None:
            self.recorder.start(self.log, self.supervisor)
        self._emit(self.supervisor.start(clock()))
        gc.collect()
        gc.freeze()
        gc.disable()
        try:
            try:
                self._serve()
            except KeyboardInterrupt:  # no handler installed (not the main thread)
                self._emit(self.supervisor.on_signal(clock(), "SIGINT"))
                self._serve()  # until SAFE is complete
        finally:
            gc.enable()
            gc.unfreeze()
            recording = None if self.recorder is None else self.recorder.stop()
        self.summary = self._summarize(recording)
        return self.summary

    def _drain(self, limit: int = 10_000) -> int:
        """Discard what queued up before the node listened (stale: never a cycle's input).

        Between opening the bus and the first cycle the process builds its
        controller; the frames of that time are old news, and their bus times
        would read as an encoder that went silent.
        """
        n = 0
        while n < limit and self.bus.recv(0) is not None:
            n += 1
        return n

    def _serve(self) -> None:
        """Wake-ups until the supervisor is done; no exception leaves with the drives armed.

        Whatever raises inside a wake-up (a bug in a cycle, a value nothing
        checked) is handed to the supervisor, which enters SAFE and returns the
        disarm; the loop then runs the SAFE window out as after any other cause.
        A second error in SAFE sends the disarm directly and is raised.
        """
        sup = self.supervisor
        errors = 0
        while True:
            try:
                if self._serve_until_error():
                    return
            except can.CanError:
                raise  # a send failure was handled in _emit; a recv failure ends the run
            except Exception as exc:
                errors += 1
                log.error("error in the control loop, entering SAFE", exc_info=True)
                if errors > 1:
                    self._emit(sup.on_internal_error(time.perf_counter(), exc))
                    raise
                self._emit(sup.on_internal_error(time.perf_counter(), exc))

    def _serve_until_error(self) -> bool:
        sup = self.supervisor
        recv = self.port.recv_frame
        emit = self._emit
        clock = time.perf_counter
        peer_alive = self.peer_alive
        offset = self._wall_offset
        recorder = self.recorder
        kernel = sup.kernel
        enc_id = sup.reading.enc_id
        period = sup.period
        spin = self.options.spin_s
        expect = -math.inf  # when the next ENC_POS is due (shell clock)
        # on_timer does nothing before deadline(), so both run only from the due time
        # known last: a kernel cycle can only move it later (its reading is newer), and
        # after any other event it is asked again (-inf: now).
        due = -math.inf
        idle = False
        while True:
            now = clock()
            if self._stop is not None:
                name, self._stop = self._stop, None
                emit(sup.on_signal(now, name))
                due = -math.inf
            elif sup.awaiting_encoder and peer_alive is not None and not peer_alive():
                emit(sup.on_peer_exit(now, "the emulator process exited before its first frame"))
                due = -math.inf
            if now >= due:
                out = sup.on_timer(now, bus_idle=idle)
                if out is not NOTHING:
                    emit(out)
                if sup.done:
                    return True
                due = sup.deadline()
            wait = due - now
            if sup.awaiting_encoder:
                wait = min(wait, 0.05)  # look after the peer meanwhile
            wait = max(0.0, wait)
            if spin and now < expect + spin:  # spin only around the frame's moment
                limit = min(wait, expect + spin - now)
                frame = recv(limit, expect - spin)
            else:
                limit = wait
                frame = recv(wait)
            if frame is None:
                idle = limit >= wait  # the whole wait passed with nothing queued
                continue
            idle = False
            rx = clock()
            fid, data, ts = frame
            # A bus timestamp is evidence of bus time only if it is in our wall clock.
            bus_time = ts if abs(rx + offset - ts) < BUS_TIME_TOLERANCE_S else None
            if fid == enc_id:
                expect = rx + period
                if kernel is not None and kernel.active:
                    if kernel.run(rx, data, bus_time):
                        if recorder is not None:
                            recorder.received_frame(fid, data, ts)
                        self._emit_kernel(kernel, rx, ts)
                        if not kernel.active:  # a send failed: SAFE took the state back
                            due = -math.inf
                        continue
                    # Declined (nothing changed): the reference's turn, without the
                    # supervisor asking the kernel about the same frame again.
                    kernel.release()
            out = sup.on_frame(rx, fid, data, bus_time)
            if recorder is not None:  # before what it caused: the file is in causal order
                recorder.received_frame(fid, data, ts)
            if out is not NOTHING:
                emit(out, rx, ts)
            due = -math.inf

    def _emit_kernel(self, kernel: CycleKernel, rx: float, bus_ts: float) -> None:
        """The commands and the record of a cycle the kernel ran (its buffer holds them)."""
        k, counts, c1, c2 = kernel.I[O_K : O_CMD2 + 1].tolist()
        send = self.port.send_frame
        recorder = self.recorder
        id1, id2 = self.supervisor.cmd_ids
        d1 = c1.to_bytes(8, "little", signed=True)
        d2 = c2.to_bytes(8, "little", signed=True)
        try:
            before = time.time() if recorder is not None else 0.0
            send(id1, d1)
            wall = time.time()  # bounds when the cycle's commands were out (see _emit)
            send(id2, d2)
        except can.CanError as exc:
            self._emit(self.supervisor.on_send_error(time.perf_counter(), exc))
            return
        if recorder is not None:
            recorder.sent(before, id1, d1)
            recorder.sent(wall, id2, d2)
        record = (k, counts, *kernel.F[O_U : O_SPEED + 1].tolist())
        self.log.add(time.perf_counter(), time.time(), rx, wall, bus_ts, record)
        if self.telemetry is not None and k % self._telemetry_cycles == 0:
            self.supervisor.publish()
            self._telemetry(Output(None, (), CycleRecord(*record), ()))

    def _emit(self, out: Output, rx: float = 0.0, bus_ts: float = 0.0) -> None:
        """Send what the supervisor returned: commands first, then the other frames."""
        sup = self.supervisor
        timeout = SAFE_SEND_TIMEOUT_S if sup.phase is _SAFE else None
        send = self.port.send_frame
        try:
            cmds = out.commands
            if cmds is not None:
                (id1, data1), (id2, data2) = cmds
                recorder = self.recorder
                # A recorded frame is stamped just before its send (the bus order).
                before = time.time() if recorder is not None else 0.0
                send(id1, data1, timeout)
                # The instant before the second command bounds when the cycle's
                # commands were out: a lockstep peer cannot answer before it.
                wall = time.time()
                send(id2, data2, timeout)
                if recorder is not None:
                    recorder.sent(before, id1, data1)
                    recorder.sent(wall, id2, data2)
                cycle = out.cycle
                if cycle is not None:
                    self.log.add(time.perf_counter(), time.time(), rx, wall, bus_ts, cycle)
                    if self.telemetry is not None and cycle.k % self._telemetry_cycles == 0:
                        self._telemetry(out)
            for frame in out.frames:
                before = time.time()
                send(frame.arbitration_id, frame.data, timeout)
                if self.recorder is not None:
                    self.recorder.sent(before, frame.arbitration_id, frame.data)
        except can.CanError as exc:
            if sup.phase is Phase.SAFE:
                log.warning("SAFE frames could not be sent: %s", exc)
            else:
                self._emit(sup.on_send_error(time.perf_counter(), exc))
        if out.changes:
            self._note_running(out)
            if self.safe_wall is None and any(c.new is Phase.SAFE for c in out.changes):
                self.safe_wall = time.time()
            if self.recorder is not None:
                self.recorder.changed(out.changes, None if sup.safe is None else sup.safe.detail)
            if self.telemetry is not None:
                self._telemetry(out)

    def _note_running(self, out: Output) -> None:
        """The thread's CPU time where RUNNING begins and where it ends (the phase changes)."""
        marks = self._running_cpu
        for change in out.changes:
            if (change.new is Phase.RUNNING and not marks) or (
                change.old is Phase.RUNNING and len(marks) == 1
            ):
                marks.append((time.thread_time(), self.log.n))

    def _cpu_per_cycle_us(self) -> float | None:
        """The node's thread CPU over its RUNNING cycles, per cycle (None: none ran)."""
        marks = self._running_cpu
        if not marks:
            return None
        cpu0, n0 = marks[0]
        cpu1, n1 = marks[1] if len(marks) > 1 else (time.thread_time(), self.log.n)
        return (cpu1 - cpu0) / (n1 - n0) * 1e6 if n1 > n0 else None

    def _telemetry(self, out: Output) -> None:
        """A record for the monitor, after the cycle's commands (about 10 per second)."""
        assert self.telemetry is not None
        sup = self.supervisor
        ctrl = sup.controller
        lg = self.log
        n = lg.n
        record: dict[str, Any] = {
            "phase": sup.phase.value,
            "cause": None if sup.safe is None else sup.safe.detail,
            "cycles": n,
            "lost_encoder_frames": sup.reading.lost_frames,
            "rejected": sup.rx.stats.rejected,
        }
        cycle = out.cycle
        if cycle is not None and n:
            t = cycle.k * sup.period
            record.update(
                t=t,
                r=ctrl.reference(t)[0],
                error_estimate=ctrl.error,
                disturbance=cycle.disturbance,
                u=cycle.u,
                tau1=cycle.tau1,
                tau2=cycle.tau2,
                latency_us=(lg.sent[n - 1] - lg.rx[n - 1]) * 1e6,
            )
        self.telemetry.send(record)

    # ---------------------------------------------------------------- results

    def _summarize(self, recording: RecorderStats | None) -> LoopSummary:
        sup = self.supervisor
        sup.publish()  # the counts, should a run end with the kernel owning them
        sc = self.scenario
        lg = self.log
        n = lg.n
        metrics: dict[str, Any] = {}
        timing = None
        period = sup.period
        reading = sup.reading
        tracking_of = "ENC_POS" if reading.source == "load" else "reading"
        if n:
            t = lg.k[:n] * period
            metrics = self._tracking(lg.k[:n], lg.counts[:n])
            witness = sup.load_witness
            if reading.source != "load" and any(c != NO_READING for _, c in witness):
                # A motor-side reading hides the backlash: the load encoder, still on the
                # bus as a witness, says how the load tracked; the reading's own figure too.
                reading_rmse = metrics.get("rmse_rad")
                ks, cs = (np.array(column, dtype=np.int64) for column in zip(*witness, strict=True))
                metrics = self._tracking(ks, cs)
                metrics["reading_rmse_rad"] = reading_rmse
                tracking_of = "ENC_POS"
            timing = self._timing(n, period, float(t[-1] + period))
        last = reading.last_at
        return LoopSummary(
            scenario=sc.name,
            drive=sc.controller.drive,
            observer=sc.controller.observer,
            rate_hz=sc.loop.rate_hz,
            cycles=n,
            phase=sup.phase.value,
            cause=None if sup.safe is None else sup.safe.detail,
            safe_cause=None if sup.safe is None else sup.safe.cause.value,
            lost_encoder_frames=reading.lost_frames,
            sequence_gaps=reading.sequence_gaps,
            skipped_encoder_periods=reading.skipped_periods,
            rejected=sup.rx.stats.by_reason(),
            estop_sent=sup.estop_sent,
            safe_entered_wall=self.safe_wall,
            last_encoder_wall=None if last is None else last + self._wall_offset,
            metrics=metrics,
            timing=timing,
            recording=recording,
            angle_source=reading.source,
            tracking_of=tracking_of,
            profile=sup.profile,
            bus=bus_description(self.bus),
            scheduling=self.scheduling,
            cpu_per_cycle_us=self._cpu_per_cycle_us(),
            kernel_cycles=None if sup.kernel is None else sup.kernel.cycles,
        )

    def _tracking(self, k: np.ndarray, counts: np.ndarray) -> dict[str, Any]:
        """dadhil.control.metrics of readings ``counts`` at cycles ``k`` (NO_READING left out)."""
        sup = self.supervisor
        cpr = self.scenario.encoder.counts_per_rev
        valid = counts != NO_READING
        t = k[valid] * sup.period
        ref = np.array([sup.controller.reference(tk)[0] for tk in t])
        theta = np.array([counts_to_rad(int(c), cpr) for c in counts[valid]])
        return scenario_metrics(self.scenario, t, theta - ref, until_s=sup.options.duration_s)

    def _timing(self, n: int, period: float, duration_s: float) -> LoopTiming:
        lg = self.log
        lat = (lg.sent[:n] - lg.rx[:n]) * 1e6
        lat_bus = (lg.done_wall[:n] - lg.bus_ts[:n]) * 1e6
        missed = int(np.sum(lg.bus_ts[1:n] < lg.sent_wall[: n - 1]))
        enc_iv = np.diff(lg.rx[:n]) * 1e6
        cmd_iv = np.diff(lg.sent[:n]) * 1e6
        per_us = period * 1e6
        return LoopTiming(
            latency_p50_us=percentile(lat, 50),
            latency_p99_us=percentile(lat, 99),
            latency_max_us=float(np.max(lat)),
            latency_from_bus_p50_us=percentile(lat_bus, 50),
            latency_from_bus_p99_us=percentile(lat_bus, 99),
            latency_from_bus_max_us=float(np.max(lat_bus)),
            missed_cycles=missed,
            missed_fraction=missed / n,
            enc_interval_p50_us=percentile(enc_iv, 50),
            enc_interval_max_us=float(np.max(enc_iv)) if enc_iv.size else 0.0,
            enc_gaps_over_3_periods=int(np.sum(enc_iv > 3 * per_us)),
            encoder_timeout_us=self.supervisor.encoder_timeout_s * 1e6,
            enc_jitter_p99_us=percentile(np.abs(enc_iv - per_us), 99),
            cmd_interval_p50_us=percentile(cmd_iv, 50),
            cmd_jitter_p99_us=percentile(np.abs(cmd_iv - per_us), 99),
            duration_s=duration_s,
        )


def bus_description(bus: can.BusABC) -> str:
    """python-can's ``channel_info`` of ``bus``, or its class where it says only "unknown"
    (python-can's slcan interface, for one)."""
    info = bus.channel_info
    return info if info and info != "unknown" else type(bus).__name__


def run_controller(
    bus: can.BusABC,
    scenario: Scenario,
    options: LoopOptions,
    *,
    supervisor: Supervisor | None = None,
    telemetry: str | None = None,
    peer_alive: Callable[[], bool] | None = None,
    recorder: LoopRecorder | None = None,
) -> ControlLoop:
    """Run one controller on ``bus`` with signal handling, real-time settings and telemetry.

    ``telemetry``: a Unix socket path a monitor (``dadhil monitor --telemetry``)
    listens on; drawing never happens in this process. ``recorder``: records
    the run (``--record``, ``--foxglove``) from its own process. ``supervisor``: the
    node built by the caller (who opened the bus with its ``can_filters``); by
    default one is built from ``scenario`` and ``options``. Returns the finished
    loop: ``.summary`` is the :class:`LoopSummary` (its ``cause`` says why it
    went SAFE), ``.log`` the per-cycle records.
    """
    sender = Telemetry(telemetry) if telemetry else None
    loop = ControlLoop(
        bus,
        scenario,
        options,
        supervisor=supervisor,
        peer_alive=peer_alive,
        telemetry=sender,
        recorder=recorder,
    )
    granted = apply_realtime(options.rt_priority, options.cpu)
    for warning in granted.warnings:
        print(f"dadhil: warning: {warning}", file=sys.stderr)
    loop.scheduling = granted.scheduling
    restore = install_stop_handlers(loop.request_stop)
    try:
        loop.run()
        return loop
    finally:
        restore()
        granted.restore()  # the caller's process as it was (a test runs many loops)
        if sender is not None:
            sender.close()
