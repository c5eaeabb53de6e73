"""The controller node's pure core: events with explicit times in, frames to send out.

:class:`Supervisor` decides everything the controller node does on the bus
and keeps no clock, no bus and no threads: every method takes the time ``t``
(seconds of the shell's monotonic clock) and returns an :class:`Output`, the
frames to send now. The shell (:mod:`dadhil.node.loop`) only reads the bus and
the clock, calls these methods and sends what they return. Tests feed frames
by hand with explicit times (``tests/unit/test_supervisor.py``).

Events
    ``start(t)``, ``on_frame(t, frame_id, data)`` (dispatches to
    ``on_encoder``, ``on_status``, ``on_estop``; other IDs are not ours and
    are ignored), ``on_timer(t, bus_idle=...)`` (at every wake-up of the shell;
    ``bus_idle`` says the bus had nothing queued until ``t``),
    ``on_signal(t, name)``, ``on_peer_exit(t, what)``, ``on_send_error(t, exc)``.
    :meth:`Supervisor.deadline` says when ``on_timer`` is due at the latest.

Phases (docs/design.md §4.4), each visible in CTRL_HEARTBEAT's State
    1. ``INIT``: DISABLE to both drives on every encoder frame until they
       report IDLE (or ARMED).
    2. ``READY``: enable them (torque mode, zero torque) until both report
       ARMED, then ramp the preload bias in over ``ramp_s`` while the rig's
       brake still holds the pendulum, and hold it for ``settle_s``.
    3. ``RUNNING``: announced at once by a heartbeat (the rig releases its
       brake on it); cycle k is at reference time t = k T.
    4. ``STOPPING`` after the run time: DISABLE for ``stop_cycles`` encoder
       frames, then ``STOPPED`` (the end of a clean run).
    5. ``SAFE`` from any phase, for one :class:`SafeCause`: torques to zero and
       drives disabled at once, repeated every period whatever the encoder
       does; an ESTOP when a drive still reports ARMED (or no drive ever
       spoke) ``safe_window_s`` later, and the run ends. The first cause is kept.

Cycles (read -> decide -> write)
    :class:`~dadhil.node.reading.Reading` reads the frames that carry the angle
    (ENC_POS, or the ODrive estimates of a motor-side source, docs/design.md
    §4.8) into cycles: each is one cycle of the drives' command stream, after
    the periods it says never came (lost frames, skipped periods), which are
    coasted through so that the controller's reference time stays the plant's.
    The supervisor decides on them (phases, SAFE, the controller step); the
    drive profile (:mod:`dadhil.node.drives`) writes the decisions as frames.
    The heartbeat goes out every ``heartbeat_period_s`` worth of readings
    (plant time, so lockstep runs keep it in step), after the commands, and
    from the timer when no reading comes. With a motor-side source, ENC_POS is
    a witness only: its reading is kept per RUNNING cycle
    (:attr:`Supervisor.load_witness`) for the tracking figures.

Limits: one controller, two drives, one encoder. Nothing here raises for a
frame from the bus: a bad frame is counted and may lead to SAFE.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from dadhil.config import Scenario
from dadhil.control.controller import Controller, build_controller
from dadhil.node.drives import DriveLink, drive_profile
from dadhil.node.events import (
    HEARTBEAT_STATE,
    NOTHING,
    CycleRecord,
    Output,
    Phase,
    PhaseChange,
    Safe,
    SafeCause,
    SupervisorOptions,
)
from dadhil.node.limits import LimitRule, SensorCheck
from dadhil.node.reading import CYCLE, HOLD, NO_READING, Read, Reading
from dadhil.protocol.codec import Codec
from dadhil.protocol.errors import FrameError
from dadhil.protocol.frame import Frame
from dadhil.protocol.values import ControllerState, DriveMode, DriveState, EstopReason, Node

if TYPE_CHECKING:
    from dadhil.node.kernel import CycleKernel

log = logging.getLogger("dadhil.node")


# The hot path's names for the phases. An enum member read through its class
# (``Phase.RUNNING``) costs ~170 ns on Python 3.11 (the enum metaclass's
# attribute hook), a module global ~15 ns; a cycle compares phases a dozen times.
_INIT, _READY, _RUNNING = Phase.INIT, Phase.READY, Phase.RUNNING
_STOPPED, _SAFE = Phase.STOPPED, Phase.SAFE
_QUIET = frozenset((Phase.SAFE, Phase.STOPPED))  # phases without heartbeats


_LIMIT_CAUSE = {
    LimitRule.JUMP: SafeCause.ENCODER_JUMP,
    LimitRule.INNOVATION: SafeCause.INNOVATION,
    LimitRule.STUCK: SafeCause.ENCODER_STUCK,
    LimitRule.ENVELOPE: SafeCause.ENVELOPE,
    LimitRule.TRACKING: SafeCause.TRACKING_ERROR,
}


_new = tuple.__new__

BUSY_ENCODER_LIMIT_S = 0.05


class _Pending:
    """Frames and phase changes gathered while one event is handled."""

    __slots__ = ("changes", "commands", "cycle", "frames")

    def __init__(self) -> None:
        self.commands: tuple[Frame, Frame] | None = None
        self.frames: list[Frame] = []
        self.cycle: CycleRecord | None = None
        self.changes: list[PhaseChange] = []

    def output(self) -> Output:
        if self.commands is None and not self.frames and not self.changes:
            return NOTHING
        return Output(self.commands, tuple(self.frames), self.cycle, tuple(self.changes))


class Supervisor:
    """The controller node in shell-clock time: phases, SAFE, coasting, heartbeats."""

    def __init__(
        self,
        scenario: Scenario,
        options: SupervisorOptions,
        controller: Controller | None = None,
        codec: Codec | None = None,
        *,
        use_kernel: bool = True,
    ) -> None:
        self.scenario = scenario
        self.options = options
        self.codec = codec = codec or Codec.load()
        self.controller = controller or build_controller(scenario)
        self.period = scenario.period_s
        self.dual = scenario.controller.drive == "dual"
        self.bias = scenario.controller.bias_nm if self.dual else 0.0
        self._mode2 = DriveMode.TORQUE if self.dual else DriveMode.DISABLE
        # The packers want plain ints: an IntEnum costs them ~7 us.
        self._mode1_run = DriveMode.TORQUE
        self._wire_torque = int(DriveMode.TORQUE)
        self._wire_mode2 = int(self._mode2)
        self._end_s = options.duration_s - 1e-9
        self._protocol = scenario.protocol
        self.rx = codec.receiver("CTRL", max_counter_jump=scenario.protocol.max_counter_jump)
        # read: the frames that carry the angle, in cycles (dadhil.node.reading)
        self.reading = reading = Reading(
            scenario,
            codec,
            self.rx,
            timeout_periods=options.encoder_timeout_periods,
            bus_time_is_plant_time=options.bus_time_is_plant_time,
            slots=options.encoder_may_skip,
        )
        self.encoder_timeout_s = reading.timeout_s
        # However busy the bus keeps us, this long without a valid reading is SAFE: the
        # drives' command watchdog (docs/design.md §4.6) has given up on us by then.
        self._busy_limit_s = max(2.0 * self.encoder_timeout_s, BUSY_ENCODER_LIMIT_S)
        self._read_running = reading.running
        self._fast_id = reading.fast_id
        self._readers = reading.handlers
        self._slots = reading.slots
        self._motor_source = reading.source != "load"
        self.load_witness: list[tuple[int, int]] = []  # (k, ENC_POS counts) per RUNNING cycle
        self._hb = codec.encoder("CTRL_HEARTBEAT")
        self._estop = codec.encoder("ESTOP")
        # write: the drive profile (docs/design.md §4.7): what the commands, the drives'
        # reports and the arming look like on the bus; nothing else depends on it.
        self.profile = scenario.drive.profile
        self.drives = drives = DriveLink(drive_profile(scenario.drive, codec, self.rx))
        self._pack1, self._pack2 = drives.profile.pack
        self.cmd_ids = drives.profile.cmd_ids
        report_ids = drives.profile.report_ids
        # python-can can_filters passing exactly what the node reads: its CTRL receiver's
        # IDs, and the drive profile's and the angle source's beyond the DBC. The shells
        # give them when the bus is opened (in the kernel on SocketCAN): a busy bus would
        # otherwise fill the node's receive queue before its first cycle.
        self.can_filters: list[dict[str, Any]] = self.rx.can_filters() + [
            {"can_id": fid, "can_mask": 0x7FF, "extended": False}
            for fid in (*drives.profile.filters(), *reading.handlers)
            if fid != reading.enc_id
        ]
        self._dispatch: dict[int, Callable[[float, bytes | bytearray], None]] = {
            report_ids[0]: self._report1,
            report_ids[1]: self._report2,
            codec.frame_id("ESTOP"): self._estop_frame,
        }
        self._ramp_cycles = max(1, round(options.ramp_s / self.period))
        self._settle_cycles = round(options.settle_s / self.period)
        self._hb_cycles = max(1, round(options.heartbeat_period_s / self.period))

        self.phase = Phase.INIT
        self.safe: Safe | None = None
        self.done = False  # the run is over (STOPPED, or SAFE complete)
        self.estop_sent = False
        self.started_at: float | None = None
        self._rejects: deque[float] = deque()
        self._k_run = 0  # cycles since RUNNING
        self._armed_k = 0  # cycles since both drives reported ARMED (READY)
        self._stop_k = 0  # DISABLE cycles in STOPPING
        self._last_hb = -math.inf
        self._last_disarm = -math.inf
        self.sensor_check = SensorCheck(
            scenario.limits,
            self.period,
            scenario.encoder.counts_per_rev,
            self.controller.allocation.u_max,
        )
        self._held = (0.0, 0.0, DriveMode.DISABLE, DriveMode.DISABLE)
        self._p = _Pending()
        # The common RUNNING cycle compiled (dadhil.node.kernel); this class stays the
        # reference and runs every other event, from state the kernel hands back.
        self.kernel: CycleKernel | None = None
        if use_kernel:
            from dadhil.node.kernel import build_kernel  # numba: imported when a node is built

            self.kernel = build_kernel(self)

    # ------------------------------------------------------------------ events

    def start(self, t: float) -> Output:
        """The node is on the bus: announce INIT."""
        p = self._begin()
        self.started_at = t
        self._heartbeat(t)
        return p.output()

    def on_frame(
        self, t: float, frame_id: int, data: bytes | bytearray, bus_time: float | None = None
    ) -> Output:
        """A frame read from the bus at ``t``; IDs that are not ours are ignored.

        ``bus_time``: when the frame was on the bus (its bus timestamp, any
        clock, seconds), None when the interface gives none worth trusting.
        """
        if frame_id == self._fast_id and self.phase is _RUNNING:
            kernel = self.kernel
            if kernel is not None:
                if kernel.active:
                    out = kernel.cycle(t, data, bus_time)
                    if out is not None:
                        return out
                    kernel.release()
                out = self._running_encoder(t, data, bus_time)
                if self.phase is _RUNNING:
                    kernel.acquire()
                return out
            return self._running_encoder(t, data, bus_time)
        reader = self._readers.get(frame_id)
        if reader is not None:
            p = self._begin()
            out = self._on_read(t, reader(t, data, bus_time))
            return p.output() if out is None else out
        handler = self._dispatch.get(frame_id)
        if handler is None:
            return NOTHING
        p = self._begin()
        handler(t, data)
        return p.output()

    def on_encoder(
        self, t: float, data: bytes | bytearray, bus_time: float | None = None
    ) -> Output:
        return self.on_frame(t, self.reading.enc_id, data, bus_time)

    def on_status(self, t: float, drive: int, data: bytes | bytearray) -> Output:
        """Drive ``drive``'s report (1 or 2): DRVn_STATUS, or an ODrive Heartbeat."""
        p = self._begin()
        self._report(t, drive - 1, data)
        return p.output()

    def on_estop(self, t: float, data: bytes | bytearray) -> Output:
        p = self._begin()
        self._estop_frame(t, data)
        return p.output()

    def on_signal(self, t: float, name: str) -> Output:
        """SIGINT / SIGTERM: a clean run that is already stopping just finishes."""
        p = self._begin()
        if self.phase not in (Phase.SAFE, Phase.STOPPING, Phase.STOPPED):
            self._enter_safe(t, SafeCause.SIGNAL, f"stopped by {name}")
        return p.output()

    def on_peer_exit(self, t: float, what: str) -> Output:
        """The process playing the rig is gone (before its first frame)."""
        p = self._begin()
        self._enter_safe(t, SafeCause.PEER_EXIT, what)
        return p.output()

    def on_send_error(self, t: float, error: Exception) -> Output:
        """A send failed: the drives may not get their commands."""
        p = self._begin()
        self._enter_safe(t, SafeCause.BUS_ERROR, f"bus send failed: {error}")
        return p.output()

    def on_internal_error(self, t: float, error: BaseException) -> Output:
        """An exception escaped an event (a bug, or a value nothing checked): SAFE now.

        The node's state may be half-updated; SAFE needs none of it but the
        drives' IDs, so the disarm still goes out.
        """
        p = self._begin()
        detail = f"internal error: {type(error).__name__}: {error}"
        if self.phase is Phase.SAFE:
            self._disarm(t)  # once more; the shell stops on a second error
        else:
            self._enter_safe(t, SafeCause.INTERNAL_ERROR, detail)
        return p.output()

    def on_timer(self, t: float, *, bus_idle: bool = False) -> Output:
        """Time-driven rules, at every wake-up of the shell.

        ``bus_idle``: the bus had nothing queued until ``t``. The encoder timeout
        is declared then: a frame that waited in our queue while this process
        was not scheduled is late, not missing. On a busy bus (a flood of other
        frames, never idle) it is declared at twice the timeout, and at least at
        the drives' 50 ms command watchdog, whatever is queued.
        """
        p = self._begin()
        opt = self.options
        if self.phase is Phase.SAFE:
            self._safe_timer(t)
            return p.output()
        if self.phase is Phase.STOPPED:
            return p.output()
        if t - self._last_hb >= 2.0 * opt.heartbeat_period_s:
            self._heartbeat(t)  # while no encoder frames come
        oldest = self.reading.oldest()
        if oldest is None:
            if self.started_at is not None and t - self.started_at > opt.start_timeout_s:
                self._enter_safe(
                    t,
                    SafeCause.START_TIMEOUT,
                    f"no {self.reading.name} frame within {opt.start_timeout_s:g} s: "
                    "is the emulator or rig on this bus?",
                )
            return p.output()
        last, what = oldest
        first = self.reading.first_at
        if (
            self.phase in (Phase.INIT, Phase.READY)
            and first is not None
            and t - first > opt.arm_timeout_s
        ):
            states = ", ".join(
                f"DRV{i + 1} {s.name if self.drives.seen[i] else 'silent'}"
                for i, s in enumerate(self.drives.state)
            )
            self._enter_safe(
                t,
                SafeCause.ARM_TIMEOUT,
                f"drives not armed within {opt.arm_timeout_s:g} s of the first encoder frame "
                f"({states})",
            )
        elif self.phase is not Phase.INIT and (
            (bus_idle and t - last > self.encoder_timeout_s) or t - last > self._busy_limit_s
        ):
            self._enter_safe(
                t,
                SafeCause.ENCODER_TIMEOUT,
                f"encoder timeout: no valid {what} for {(t - last) * 1e3:.1f} ms "
                f"({opt.encoder_timeout_periods:g} periods)",
            )
        return p.output()

    def deadline(self) -> float:
        """The latest shell time at which :meth:`on_timer` must run next."""
        opt = self.options
        if self.phase is Phase.SAFE:
            assert self.safe is not None
            return min(self._last_disarm + self.period, self.safe.t + opt.safe_window_s)
        due = self._last_hb + 2.0 * opt.heartbeat_period_s
        oldest = self.reading.oldest()
        if oldest is None:
            if self.started_at is not None:
                due = min(due, self.started_at + opt.start_timeout_s + 1e-4)
            return due
        due = min(due, oldest[0] + self.encoder_timeout_s + 1e-4)
        first = self.reading.first_at
        if self.phase in (Phase.INIT, Phase.READY) and first is not None:
            due = min(due, first + opt.arm_timeout_s + 1e-4)
        return due

    def publish(self) -> None:
        """Bring the Python objects up to date with the kernel's state (it keeps owning it).

        For whoever reads the controller, the reading or the counts while a run goes
        on (the loop's telemetry, tests); the supervisor's own decisions never need it.
        """
        if self.kernel is not None:
            self.kernel.publish()

    @property
    def awaiting_encoder(self) -> bool:
        """No ENC_POS frame yet (the shell then watches that its peer still lives)."""
        return self.reading.last_at is None and self.phase is not Phase.SAFE

    # ---------------------------------------------------------------- handlers

    def _begin(self) -> _Pending:
        p = self._p  # one object, emptied per event: no allocation in the cycle
        p.commands = None
        p.frames.clear()
        p.cycle = None
        p.changes.clear()
        return p

    def _running_encoder(self, t: float, data: bytes | bytearray, bus_time: float | None) -> Output:
        """ENC_POS in RUNNING: the hot path, whose time is the cycle's latency.

        The common frame (the reading's counts: :meth:`Reading.running`) goes
        straight to the control step; anything else takes :meth:`_on_read`,
        with the same result.
        """
        read = self._read_running(t, data, bus_time)
        if isinstance(read, int):
            out = self._control(t, read, 0)
            return self._p.output() if out is None else out
        p = self._begin()
        out = self._on_read(t, read)
        return p.output() if out is None else out

    def _on_read(self, t: float, read: Read) -> Output | None:
        """Decide on what a reading frame told (see :meth:`_control` for the return).

        A rejected frame counts toward the E2E burst; a rejected reading is
        answered with the commands held (the drives' command stream and a
        lockstep peer must go on) without a control step; a sender silent
        beyond the timeout by the bus's clock is SAFE once the drives are
        asked to arm (READY on), even though this frame came.
        """
        if read.error is not None:
            self._reject(t, read.name, read.error)
        step = read.step
        ph = self.phase
        if step is not CYCLE:
            if step is HOLD and ph not in _QUIET:
                self._hold()
            return None
        if ph is _SAFE:
            return None
        if read.silence is not None and ph is not _INIT and ph is not _STOPPED:
            self._enter_safe(t, SafeCause.ENCODER_TIMEOUT, f"encoder timeout: {read.silence}")
            return None
        k = self._k_run
        out = self._cycle(t, read.counts, read.coast)
        if self._motor_source and ph is _RUNNING:  # a control cycle: its witness
            self.load_witness.append((k, self.reading.take_witness()))
        return out

    def _report1(self, t: float, data: bytes | bytearray) -> None:
        self._report(t, 0, data)

    def _report2(self, t: float, data: bytes | bytearray) -> None:
        self._report(t, 1, data)

    def _report(self, t: float, index: int, data: bytes | bytearray) -> None:
        """A drive's report (DRVn_STATUS, an ODrive Heartbeat): its state; FAULT is SAFE."""
        try:
            report = self.drives.report(index, data)
        except FrameError as exc:
            self._reject(t, self.drives.profile.report_names[index], exc)
            return
        if report.state is DriveState.FAULT and self.phase in (Phase.READY, Phase.RUNNING):
            self._enter_safe(t, SafeCause.DRIVE_FAULT, report.detail)

    def _estop_frame(self, t: float, data: bytes | bytearray) -> None:
        try:
            source, reason = self.rx.unpacker("ESTOP")(data)
        except FrameError as exc:
            self._reject(t, "ESTOP", exc)
            return
        if source != Node.CTRL:
            self._enter_safe(
                t,
                SafeCause.ESTOP,
                f"ESTOP from {Node(source).name} ({EstopReason(reason).name})",
            )

    def _reject(self, t: float, name: str, exc: FrameError) -> None:
        window = self._protocol.e2e_window_s
        rejects = self._rejects
        rejects.append(t)
        while rejects and rejects[0] < t - window:
            rejects.popleft()
        if len(rejects) >= self._protocol.e2e_burst and self.phase is not Phase.SAFE:
            self._enter_safe(
                t,
                SafeCause.E2E_BURST,
                f"E2E error burst: {len(rejects)} rejected frames within "
                f"{window * 1e3:.0f} ms (last: {type(exc).__name__} on {name})",
            )

    # ------------------------------------------------------------------ cycles

    def _cycle(self, t: float, counts: int | None, lost: int) -> Output | None:
        """One encoder frame: the commands of the phase, then the heartbeat if due."""
        ph = self.phase
        if ph is _RUNNING:
            return self._control(t, counts, lost)
        if ph is Phase.INIT:
            self._commands(0.0, 0.0, DriveMode.DISABLE, DriveMode.DISABLE)
            ready = (DriveState.IDLE, DriveState.ARMED)
            s1, s2 = self.drives.state
            if s1 in ready and (not self.dual or s2 in ready):
                self._set_phase(t, Phase.READY)
                self._armed_k = 0
        elif ph is Phase.READY:
            s1, s2 = self.drives.state
            armed = s1 is DriveState.ARMED and (not self.dual or s2 is DriveState.ARMED)
            if not armed:  # enable with zero torque; the ramp starts once both are ARMED
                self._commands(0.0, 0.0, DriveMode.TORQUE, self._mode2)
            else:
                self._armed_k += 1
                b = self.bias * min(1.0, self._armed_k / self._ramp_cycles)
                self._commands(b, b if self.dual else 0.0, DriveMode.TORQUE, self._mode2)
                if self._armed_k >= self._ramp_cycles + self._settle_cycles:
                    self._set_phase(t, Phase.RUNNING)
                    self._k_run = 0
        elif ph is Phase.STOPPING:
            self._commands(0.0, 0.0, DriveMode.DISABLE, DriveMode.DISABLE)
            self._stop_k += 1
            if self._stop_k >= self.options.stop_cycles:
                self._set_phase(t, Phase.STOPPED)
                self.done = True
        self._heartbeat_if_due(t)
        return None

    def _heartbeat_if_due(self, t: float) -> None:
        if self.reading.ticks % self._hb_cycles == 0 and self.phase not in _QUIET:
            self._heartbeat(t)

    def _control(self, t: float, counts: int | None, lost: int) -> Output | None:
        """One RUNNING cycle (the hot path: its output is the cycle's latency).

        Returns the :class:`Output` itself for a plain cycle (two commands and
        the record, nothing else pending), None after writing into the pending
        output when the cycle did more (a heartbeat, the end of the run, SAFE).
        """
        ctrl = self.controller
        period = self.period
        k = self._k_run
        for _ in range(lost):  # frames that never came: the drives held the command
            ctrl.coast(k * period)
            k += 1
        tref = k * period
        tau1, tau2 = ctrl.step(tref, counts)
        u = ctrl.u
        r = ctrl.r
        # tuple.__new__ builds the named tuples at half the cost of their constructors.
        id1, id2 = self.cmd_ids
        commands = (
            _new(Frame, (id1, self._pack1(tau1, self._wire_torque))),
            _new(Frame, (id2, self._pack2(tau2, self._wire_mode2))),
        )
        self._held = (tau1, tau2, self._mode1_run, self._mode2)
        cycle = _new(
            CycleRecord,
            (
                k,
                NO_READING if counts is None else counts,
                u,
                tau1,
                tau2,
                ctrl.disturbance,
                r,
                r + ctrl.error,
                ctrl.speed,
            ),
        )
        self._k_run = k + 1
        reading = self.reading
        if self._slots:
            reading.placed(k)
        # The rules look at what this cycle computed (its reading, innovation, u):
        # on a breach the disarm replaces the commands before anything is sent.
        elapsed = lost + 1
        if reading.bus_periods > elapsed:  # a late reading: the plant had that long to move
            elapsed = reading.bus_periods
        breach = self.sensor_check.cycle(counts, elapsed, u, ctrl.innovation, r)
        end = tref + period >= self._end_s
        if breach is None and not end and reading.ticks % self._hb_cycles:
            return _new(Output, (commands, (), cycle, ()))
        p = self._begin()  # nothing is pending when a RUNNING cycle runs
        p.commands = commands
        p.cycle = cycle
        if breach is not None:  # the commands above are replaced by the disarm
            self._enter_safe(t, _LIMIT_CAUSE[breach.rule], breach.detail)
            return None
        if end:
            self._set_phase(t, Phase.STOPPING)
            self._stop_k = 0
        self._heartbeat_if_due(t)
        return None

    # ----------------------------------------------------------------- writing

    def _commands(self, tau1: float, tau2: float, mode1: DriveMode, mode2: DriveMode) -> None:
        if self.kernel is not None:
            self.kernel.release()  # the encoders' counters are the reference's again
        self._p.commands = self.drives.commands(tau1, tau2, mode1, mode2)
        self._held = (tau1, tau2, mode1, mode2)
        # after the commands (an ODrive axis arms on the next torque)
        self._p.frames.extend(self.drives.requests(mode1, mode2))

    def _hold(self) -> None:
        """The last commands again (fresh counters): a period without a control step."""
        self._commands(*self._held)

    def _heartbeat(self, t: float) -> None:
        self._p.frames.append(
            Frame(self._hb.frame_id, self._hb.pack(int(HEARTBEAT_STATE[self.phase])))
        )
        self._last_hb = t
        self._p.frames.extend(self.drives.again())  # who does not report what it was asked

    def _set_phase(self, t: float, phase: Phase) -> None:
        if phase is self.phase:
            return
        if self.kernel is not None:
            self.kernel.release()
        log.info("phase %s -> %s", self.phase.value, phase.value)
        self._p.changes.append(PhaseChange(t, self.phase, phase))
        if self.phase is _RUNNING:
            self.reading.unplaced()  # no cycles any more: no slots
        self.phase = phase
        if phase is not Phase.SAFE:
            self._heartbeat(t)

    # -------------------------------------------------------------------- SAFE

    def _enter_safe(self, t: float, cause: SafeCause, detail: str) -> None:
        """Torques to zero and drives disabled now; the rest follows on the timer."""
        if self.phase is Phase.SAFE:
            return
        if self.safe is None:
            self.safe = Safe(cause, detail, t)
        log.info("SAFE: %s", detail)  # the caller reports it once, from the summary
        self._set_phase(t, Phase.SAFE)
        self.done = False
        self._disarm(t)

    def _disarm(self, t: float) -> None:
        self._commands(0.0, 0.0, DriveMode.DISABLE, DriveMode.DISABLE)
        self._p.frames.extend(self.drives.disable_armed())  # with every disarm, not only the first
        self._p.frames.append(Frame(self._hb.frame_id, self._hb.pack(int(ControllerState.FAULT))))
        self._last_disarm = t

    def _safe_timer(self, t: float) -> None:
        """Repeat the disarm every period; ESTOP if unconfirmed at the window's end."""
        assert self.safe is not None
        if self.done:
            return
        if t >= self._last_disarm + self.period:
            self._disarm(t)
        if t - self.safe.t >= self.options.safe_window_s - 1e-9:
            if not self.drives.disarm_confirmed and not self.estop_sent:
                log.warning(
                    "drives did not confirm the disarm within %.0f ms: ESTOP",
                    self.options.safe_window_s * 1e3,
                )
                data = self._estop.pack(int(Node.CTRL), int(self.estop_reason))
                self._p.frames.append(Frame(self._estop.frame_id, data))
                self._p.frames.extend(self.drives.profile.estop_frames())  # ODrive: each axis's
                self.estop_sent = True
            self.done = True

    @property
    def estop_reason(self) -> EstopReason:
        """LIMIT after a sensor or envelope rule, FAULT after anything else."""
        if self.safe is not None and self.safe.cause in _LIMIT_CAUSE.values():
            return EstopReason.LIMIT
        return EstopReason.FAULT
