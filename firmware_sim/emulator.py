"""The emulator's shell: one bus, one clock, one :class:`~firmware_sim.rig.Rig` (docs/design.md §5).

What it is for
    The firmware emulator plays the ENC, DRV1 and DRV2 nodes and the truth
    plant on a CAN bus, for any client that speaks the DBC (or, with the odrive
    profile, CAN Simple). The rig (:mod:`firmware_sim.rig`) decides everything
    in plant time; :class:`Emulator` only moves frames between it and the bus
    and keeps the clock, in one of two timing modes: *realtime*, encoder
    deadlines on the monotonic clock (§5.1), or *lockstep*, where the
    controller's command pairs are the clock (§5.2). It measures how far the
    realtime sends lag their deadlines and returns an
    :class:`~firmware_sim.summary.EmulatorSummary`. The process plumbing
    (signals, priority, timer slack, bus opening) is :mod:`dadhil.bus.shell`'s,
    shared with the controller node; the command line is
    :mod:`firmware_sim.__main__`.

Limits
    In realtime a frame read in the last 60 us before a deadline is applied at
    the deadline's sub-step, and a delayed frame due in the spin window goes
    out with the deadline's frames (at most ``spin_s`` late). Realtime jitter
    depends on the host (a virtual machine's vCPU wake-up latency dominates
    it); the numbers of ``tools/bench_emulator.py`` are for one machine at one
    time. In lockstep a client must answer every ENC_POS with both commands.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import math
import os
import queue
import resource
import select
import threading
import time
from array import array
from collections.abc import Callable

import can

from dadhil.bus.port import EXTENDED, frame_port
from dadhil.bus.port import Frame as PortFrame
from dadhil.bus.realtime import Scheduling
from dadhil.bus.shell import lower_timer_slack
from dadhil.bus.timing import summary_us
from dadhil.config import Scenario
from dadhil.protocol.codec import Codec
from dadhil.protocol.frame import Frame
from firmware_sim.plant import advance
from firmware_sim.profiles import DEFAULT_ODRIVE_NODES
from firmware_sim.rig import NEVER_J, Rig
from firmware_sim.summary import EmulatorSummary, LagStats, RealtimeReport

__all__ = ["Emulator"]

log = logging.getLogger("firmware_sim")

_MAX_LAG_SAMPLES = 1 << 24  # about 4.6 h of lags at 1 kHz
MIN_SLEEP_SHARE = 0.1
"""Under SCHED_FIFO each realtime period sleeps at least this share of the period:
at most 90 % of a CPU, below the kernel's RT throttling (95 %) and, where that is
off, leaving the host its share (docs/design.md §5.4). Only an overloaded period
(or a spin near the period) ever waits for it."""


class _FrameSource:
    """Frames from the bus as ``(id, data, timestamp)`` with microsecond waits, woken
    early by a signal.

    With ``bus.fileno()`` (unixcan, socketcan, ...) it reads the bus's
    :class:`~dadhil.bus.port.FramePort` (no ``can.Message``) and waits in
    ``select()`` on the bus and on the signal wake-up pipe; without one, a reader
    thread feeds a queue (waits then poll the stop flag every 100 ms). Error and
    remote frames never come out; an extended frame's ID carries
    :data:`~dadhil.bus.port.EXTENDED`.
    """

    def __init__(self, bus: can.BusABC, wake_fd: int) -> None:
        self._bus = bus
        self._wake_fd = wake_fd
        fd = -1
        with contextlib.suppress(NotImplementedError, AttributeError, OSError, ValueError):
            fd = int(bus.fileno())
        self._fd = fd
        self._fds = [fd] + ([wake_fd] if wake_fd >= 0 else [])
        # queue.Queue, not SimpleQueue: CPython 3.11's SimpleQueue.get(timeout) waits
        # forever when a signal handler runs past its deadline (a SIGTERM during a
        # sub-millisecond wait hung a run; tools-free check in test_emulator_shell).
        self._queue: queue.Queue[PortFrame] | None = None
        self._pending: PortFrame | None = None
        self._closed = False
        self._recv = frame_port(bus).recv_frame
        if fd < 0:
            self._queue = queue.Queue()
            self._thread = threading.Thread(target=self._reader, name="can-reader", daemon=True)
            self._thread.start()

    def _reader(self) -> None:
        assert self._queue is not None
        while not self._closed:
            try:
                frame = self._recv(0.1)
            except can.CanError:
                if self._closed:
                    return
                continue
            if frame is not None:
                self._queue.put(frame)

    def wait(self, timeout: float | None) -> None:
        """Return when a frame may be ready, a signal came, or ``timeout`` passed."""
        if self._queue is None:
            ready, _, _ = select.select(self._fds, [], [], timeout)
            if self._wake_fd >= 0 and self._wake_fd in ready:
                with contextlib.suppress(OSError):
                    os.read(self._wake_fd, 512)
            return
        if self._pending is not None:
            return
        with contextlib.suppress(queue.Empty):
            self._pending = self._queue.get(timeout=0.1 if timeout is None else min(timeout, 0.1))

    def ready(self) -> bool:
        """Non-blocking: is a frame waiting?"""
        if self._queue is None:
            return bool(select.select([self._fd], [], [], 0)[0])
        return self._pending is not None or not self._queue.empty()

    def poll(self) -> PortFrame | None:
        """The next frame if one is waiting, else None (never blocks)."""
        if self._queue is None:
            return self._recv(0)
        if self._pending is not None:
            frame, self._pending = self._pending, None
            return frame
        try:
            return self._queue.get_nowait()
        except queue.Empty:
            return None

    def close(self) -> None:
        self._closed = True


class Emulator:
    """The imperative shell: one bus, one clock, one :class:`Rig`.

    Realtime (docs/design.md §5.1): between deadlines the loop sleeps in
    ``select()`` on the bus (timer slack lowered to 1 ns on Linux) until
    ``spin_s`` before the next deadline, then polls the bus in a busy loop and
    sends on time: the hybrid wait trades CPU (``spin_s / period``) for
    jitter. Under SCHED_FIFO (:attr:`scheduling`, set by the shell) a period
    that would not sleep before its spin (overloaded) sleeps
    :data:`MIN_SLEEP_SHARE` of a period first: every period blocks in the
    kernel. A frame's arrival time is its bus timestamp when the interface
    gives a plausible one in the ``time.time()`` clock, else the moment the
    loop read it.

    Lockstep (§5.2): nothing is sent before the first frame with an ID the
    emulator receives arrives (the controller's first heartbeat, say; foreign
    IDs on a shared bus do not count): a frame sent before the controller
    listens would be lost and both sides would wait for ever. Frames read then
    are handled at t = 0. Reading stops at the frame that completes the pair,
    so later frames belong to the next period.

    Args:
        scenario: the experiment (plant, drives, encoder, loop, emulator, faults).
        codec: the checked CAN database.
        bus: an open python-can bus (the caller shuts it down).
        timing: ``"realtime"`` or ``"lockstep"``.
        duration_s: stop after this much plant time (None: until :meth:`stop`).
        release: start fixture, see :class:`Rig` (None: the profile's default).
        preload_nm: preload of the held initial state (None: the scenario's).
        spin_s: realtime hybrid wait: busy-poll this long before each deadline.
        send_timeout_s: how long a send may block on a full receiver
            (None: realtime 0, a CAN sender never waits for a slow reader;
            lockstep 5 s, a lockstep run must not lose frames).
        wake_fd: read end of the signal wake-up pipe (-1: none).
        miswired: drives (1, 2) wired with the wrong sign.
        profile, odrive_nodes: what the drives speak, see :class:`Rig`.
    """

    def __init__(
        self,
        scenario: Scenario,
        codec: Codec,
        bus: can.BusABC,
        *,
        timing: str = "realtime",
        duration_s: float | None = None,
        release: str | None = None,
        preload_nm: float | None = None,
        spin_s: float = 150e-6,
        send_timeout_s: float | None = None,
        wake_fd: int = -1,
        miswired: tuple[int, ...] = (),
        profile: str = "dadhil",
        odrive_nodes: tuple[int, ...] = DEFAULT_ODRIVE_NODES,
    ) -> None:
        if timing not in ("realtime", "lockstep"):
            raise ValueError(f"timing must be realtime or lockstep, not {timing!r}")
        self.timing = timing
        self.rig = Rig(
            scenario,
            codec,
            lockstep=timing == "lockstep",
            release=release,
            preload_nm=preload_nm,
            miswired=miswired,
            profile=profile,
            odrive_nodes=odrive_nodes,
        )
        self.bus = bus
        self.scenario = scenario
        self.duration_j = NEVER_J if duration_s is None else round(duration_s / self.rig.dt)
        self.spin_s = max(0.0, spin_s)
        if send_timeout_s is None:
            send_timeout_s = 0.0 if timing == "realtime" else 5.0
        self.send_timeout_s = send_timeout_s
        self.source = _FrameSource(bus, wake_fd)
        self._send_frame = frame_port(bus).send_frame
        self._stop = False
        self.send_errors: dict[str, int] = {}
        self._send_error_logged: set[str] = set()
        self.lags: array[float] = array("d")
        self.late_sends = 0
        self.skipped_periods = 0
        self.late_threshold_s = max(50e-6, 0.1 * self.rig.period)
        self.epoch_t0: float | None = None
        self.wall_s = 0.0
        self.cpu_s = 0.0
        self.stop_reason = ""
        self.scheduling: Scheduling | None = None  # what the shell got from the host

    def stop(self, reason: str = "stopped") -> None:
        """Ask the loop to finish at the next opportunity (safe from a signal handler)."""
        self.stop_reason = self.stop_reason or reason
        self._stop = True

    # ------------------------------------------------------------ I/O helpers

    def _send(self, frames: list[Frame]) -> None:
        send = self._send_frame
        timeout = self.send_timeout_s
        for frame in frames:
            try:
                send(frame.arbitration_id, frame.data, timeout)
            except can.CanError as exc:
                name = self.rig.name_of(frame.arbitration_id)
                self.send_errors[name] = self.send_errors.get(name, 0) + 1
                if name not in self._send_error_logged:
                    self._send_error_logged.add(name)
                    log.warning(
                        "t=%.4f s send of %s failed: %s (further failures counted)",
                        self.rig.t,
                        name,
                        exc,
                    )

    def _flush_log(self) -> None:
        lines = self.rig.log_lines
        if lines:
            for level, text in lines:
                log.log(level, "%s", text)
            lines.clear()

    @staticmethod
    def _usable(frame: PortFrame) -> bool:
        return not frame[0] & EXTENDED  # the port gives no error or remote frames

    # ------------------------------------------------------------ runs

    def warm_up(self) -> None:
        """Compile or load numba's cache now (the shell: before it asks for SCHED_FIFO)."""
        warm = self.rig.x.copy()
        advance(warm, self.rig.p, 0.0, 0.0, 0.0, 1)

    def run(self) -> EmulatorSummary:
        """Run until the duration is reached or :meth:`stop` is called; return the summary."""
        self.warm_up()
        self._flush_log()
        cpu0 = _cpu_seconds()
        wall0 = time.monotonic()
        armed = "when both axes are in closed loop" if self.rig.axes else "when armed"
        drives = ", ".join(
            f"DRV{i + 1} = ODrive node {a.node_id}" for i, a in enumerate(self.rig.axes)
        )
        log.info(
            "%s run: scenario %s, period %.6f s, %d plant sub-steps per period, release %s%s",
            self.timing,
            self.scenario.name,
            self.rig.period,
            self.rig.n_sub,
            {"running": "on the RUNNING heartbeat", "armed": armed, "start": "at start"}[
                self.rig.release_mode
            ],
            f"; odrive profile: {drives}" if drives else "",
        )
        for line in self.rig.plan.describe():
            log.info("fault injection: %s", line)
        try:
            if self.timing == "lockstep":
                self._run_lockstep()
            else:
                self._run_realtime()
        finally:
            self.wall_s = time.monotonic() - wall0
            self.cpu_s = _cpu_seconds() - cpu0
            self.source.close()
            self._flush_log()
        return self.summary()

    def _receive_until(self, done: Callable[[], bool] | None) -> None:
        """Block on the bus handing usable frames to the rig until ``done()`` or a stop.

        With ``done=None``: until one frame with an ID the emulator receives has
        been handled (a foreign frame on a shared bus says nothing about the
        controller: it is counted as ignored and the wait goes on).
        """
        source, usable, rig = self.source, self._usable, self.rig
        while not self._stop and (done is None or not done()):
            frame = source.poll()
            if frame is None:
                source.wait(None)
                continue
            if usable(frame):
                fid, data, _ts = frame
                rig.receive(fid, data)
                if done is None and rig.receives(fid):
                    return

    def _run_lockstep(self) -> None:
        rig = self.rig
        self._receive_until(None)  # the controller is on the bus once it has sent a frame
        if self._stop:
            return
        self._send(rig.boundary())
        self._flush_log()
        while not self._stop:
            if rig.j >= self.duration_j:
                self.stop("duration reached")
                break
            self._receive_until(lambda: rig.pair_complete)
            if self._stop:
                break
            self._send(rig.step_period())
            self._flush_log()

    def _run_realtime(self) -> None:
        rig, source = self.rig, self.source
        dt, period, n_sub = rig.dt, rig.period, rig.n_sub
        spin = self.spin_s
        # The last integration, the sample and the packing (about 20 us) happen
        # this long before the deadline; a frame arriving later is applied at
        # the boundary sub-step, less than one sub-step after its arrival.
        finish = min(60e-6, spin)
        lags = self.lags
        monotonic = time.monotonic
        fifo = self.scheduling is not None and self.scheduling.realtime
        min_sleep = MIN_SLEEP_SHARE * period if fifo else 0.0
        lower_timer_slack()
        gc.collect()
        gc.freeze()
        t0 = monotonic() + 0.002
        self.epoch_t0 = time.time() - monotonic() + t0
        k = 0
        last_skip_log = -math.inf
        frames = rig.boundary()
        while monotonic() < t0:
            pass
        self._send(frames)
        self._flush_log()

        def drain(limit_j: int) -> None:
            while True:
                frame = source.poll()
                if frame is None:
                    return
                now = monotonic()
                arrival = now
                fid, data, stamp = frame
                if stamp:
                    on_wire = stamp - (time.time() - now)
                    if now - 0.05 <= on_wire <= now + 1e-3:
                        arrival = on_wire
                # It acts from the first sub-step boundary at or after its arrival.
                j_arrival = min(max(math.ceil((arrival - t0) / dt - 1e-6), rig.j), limit_j)
                self._send(rig.advance_to(j_arrival))
                if not fid & EXTENDED:
                    rig.receive(fid, data)

        while not self._stop:
            if rig.j >= self.duration_j:
                self.stop("duration reached")
                break
            k += 1
            deadline = t0 + k * period
            boundary_j = k * n_sub
            wake = deadline - spin
            if wake - monotonic() < min_sleep:
                # Overloaded: this period would only work and spin, and a FIFO loop
                # that never blocks takes its CPU from the host. It sleeps first.
                time.sleep(min_sleep)
            # Sleep phase: frames are handled as they come; delayed frames go out on time.
            while not self._stop:
                now = monotonic()
                send_j = rig.next_send_j()
                until = min(wake, t0 + send_j * dt) if send_j < boundary_j else wake
                if now >= until:
                    if send_j < boundary_j and now >= t0 + send_j * dt:
                        self._send(rig.advance_to(send_j))
                        continue
                    break
                source.wait(until - now)
                drain(boundary_j)
                self._flush_log()
            # Spin phase: poll, then integrate to the boundary and send on time.
            while monotonic() < deadline - finish:
                if source.ready():
                    drain(boundary_j)
            self._send(rig.advance_to(boundary_j))
            messages = rig.boundary()
            while (now := monotonic()) < deadline:
                pass
            if now - deadline >= period:
                # The host stalled us between the sample and its send: the plant has
                # moved on, and sent now the sample would carry a bus time a stall
                # later than its state (a reading the controller could only call a
                # jump). It is withdrawn, never sent: the period counts as skipped.
                rig.withdraw(messages)
                self.skipped_periods += 1
            else:
                self._send(messages)
            lag = now - deadline
            if len(lags) < _MAX_LAG_SAMPLES:
                lags.append(lag)
            if lag > self.late_threshold_s:
                self.late_sends += 1
            # Never past the duration: a run of D seconds ends at D of plant time.
            behind = min(int((monotonic() - t0) / period), self.duration_j // n_sub) - k
            if behind >= 1:
                # The next deadline has passed already: skip it rather than send a burst.
                self.skipped_periods += behind
                k += behind
                self._send(rig.advance_to(k * n_sub))
                if last_skip_log == -math.inf:
                    last_skip_log = now
                    log.warning(
                        "t=%.4f s %.2f ms late: the host did not run us in time; skipped "
                        "%d period(s) (later ones are counted in the summary)",
                        rig.t,
                        lag * 1e3,
                        behind,
                    )
                elif now - last_skip_log > 1.0:
                    last_skip_log = now
                    log.debug(
                        "t=%.4f s %.2f ms late: skipped %d period(s) (%d so far)",
                        rig.t,
                        lag * 1e3,
                        behind,
                        self.skipped_periods,
                    )
            self._flush_log()
        gc.unfreeze()

    # ------------------------------------------------------------ summary

    def summary(self) -> EmulatorSummary:
        """The run so far: the rig's counts and the shell's timing."""
        realtime = None
        periods = self.rig.j // self.rig.n_sub  # the periods of plant time run
        if self.timing == "realtime":
            realtime = RealtimeReport(
                epoch_t0=self.epoch_t0,
                lag=LagStats(**summary_us(self.lags)),
                late_sends=self.late_sends,
                late_threshold_us=self.late_threshold_s * 1e6,
                skipped_periods=self.skipped_periods,
                spin_us=self.spin_s * 1e6,
            )
        return EmulatorSummary(
            scenario=self.scenario.name,
            timing=self.timing,
            seed=self.scenario.seed,
            stop_reason=self.stop_reason or "stopped",
            period_s=self.rig.period,
            plant_step_s=self.rig.dt,
            rig=self.rig.summary(),
            send_errors=dict(self.send_errors),
            wall_s=self.wall_s,
            cpu_s=self.cpu_s,
            cpu_fraction=self.cpu_s / self.wall_s if self.wall_s > 0 else None,
            realtime=realtime,
            profile=self.rig.profile,
            cpu_per_period_us=self.cpu_s / periods * 1e6 if periods else None,
            scheduling=self.scheduling,
        )


def _cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime
