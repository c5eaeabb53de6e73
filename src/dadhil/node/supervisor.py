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

Cycles
    Every ENC_POS frame is one cycle of the drives' command stream. Frames
    lost on the bus are learnt from the alive counter (the CRC checked) and
    coasted through, so the controller's reference time stays in step with the
    plant's. The heartbeat goes out every ``heartbeat_period_s`` worth of
    encoder frames (plant time, so lockstep runs keep it in step), after the
    commands, and from the timer when no encoder frame comes.

Angle source (``[drive] angle_source``, docs/design.md §4.8)
    ``load`` (the default): ENC_POS is the reading and starts every cycle, as
    above. ``motor`` / ``motor1`` (the ``odrive`` profile): drive 1's
    Get_Encoder_Estimates starts every cycle instead, and the reading is the
    load angle of the rotors, in counts of the ``[encoder]`` resolution:
    ``theta = (2 pi / N) (p1 - p2) / 2`` for ``motor`` (p1, p2 the axes'
    positions in turns, drive 2 mirrored; drive 2's latest estimate), or
    ``2 pi p1 / N`` for ``motor1``. The estimates carry no alive counter: no
    frame is learnt lost, and the encoder timeout (both axes for ``motor``) is
    the only rule on their timing. A non-finite estimate, or an angle beyond
    ENC_POS's 32-bit range, is rejected like a bad frame. ENC_POS, when it
    comes, is a witness only: its reading is kept per RUNNING cycle
    (:attr:`Supervisor.load_witness`) for the tracking figures.

Limits: one controller, two drives, one encoder. Nothing here raises for a
frame from the bus: a bad frame is counted and may lead to SAFE.
"""

from __future__ import annotations

import enum
import logging
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

from dadhil.config import Scenario
from dadhil.control.controller import Controller, build_controller
from dadhil.node.drives import Frame, drive_profile
from dadhil.node.limits import LimitRule, SensorCheck
from dadhil.protocol import odrive
from dadhil.protocol.codec import (
    Codec,
    ControllerState,
    CounterJumpError,
    DriveMode,
    DriveState,
    EstopReason,
    FrameError,
    Node,
    SignalValueError,
)

log = logging.getLogger("dadhil.node")


class Phase(enum.Enum):
    INIT = "INIT"
    READY = "READY"
    RUNNING = "RUNNING"
    STOPPING = "STOPPING"
    STOPPED = "STOPPED"
    SAFE = "SAFE"


HEARTBEAT_STATE = {
    Phase.INIT: ControllerState.INIT,
    Phase.READY: ControllerState.READY,
    Phase.RUNNING: ControllerState.RUNNING,
    Phase.STOPPING: ControllerState.STOPPING,
    Phase.STOPPED: ControllerState.STOPPING,
    Phase.SAFE: ControllerState.FAULT,
}
"""CTRL_HEARTBEAT State of each phase (the DBC has no STOPPED: it is the end of STOPPING)."""

# The hot path's names for the phases. An enum member read through its class
# (``Phase.RUNNING``) costs ~170 ns on Python 3.11 (the enum metaclass's
# attribute hook), a module global ~15 ns; a cycle compares phases a dozen times.
_INIT, _READY, _RUNNING = Phase.INIT, Phase.READY, Phase.RUNNING
_STOPPED, _SAFE = Phase.STOPPED, Phase.SAFE
_QUIET = frozenset((Phase.SAFE, Phase.STOPPED))  # phases without heartbeats


class SafeCause(enum.Enum):
    """Why the node entered SAFE."""

    SIGNAL = "signal"  # SIGINT or SIGTERM
    ENCODER_TIMEOUT = "encoder_timeout"
    DRIVE_FAULT = "drive_fault"
    E2E_BURST = "e2e_burst"
    ESTOP = "estop"  # another node raised one
    START_TIMEOUT = "start_timeout"  # no ENC_POS at all
    ARM_TIMEOUT = "arm_timeout"
    PEER_EXIT = "peer_exit"  # the emulator process died before its first frame
    BUS_ERROR = "bus_error"  # a send failed
    INTERNAL_ERROR = "internal_error"  # an exception inside a cycle (a bug): never armed on
    # The sensor and envelope rules of dadhil.node.limits (ESTOP reason LIMIT):
    ENCODER_JUMP = "encoder_jump"
    INNOVATION = "innovation"
    ENCODER_STUCK = "encoder_stuck"
    ENVELOPE = "envelope"
    TRACKING_ERROR = "tracking_error"


_LIMIT_CAUSE = {
    LimitRule.JUMP: SafeCause.ENCODER_JUMP,
    LimitRule.INNOVATION: SafeCause.INNOVATION,
    LimitRule.STUCK: SafeCause.ENCODER_STUCK,
    LimitRule.ENVELOPE: SafeCause.ENVELOPE,
    LimitRule.TRACKING: SafeCause.TRACKING_ERROR,
}


@dataclass(frozen=True)
class Safe:
    """The SAFE entry: its cause, a one-line detail for a person, and when (shell clock)."""

    cause: SafeCause
    detail: str
    t: float

    def __str__(self) -> str:
        return self.detail


@dataclass(frozen=True)
class SupervisorOptions:
    """The node's timing rules (docs/design.md §4.5); times in seconds."""

    duration_s: float  # run time in RUNNING (reference time)
    ramp_s: float = 0.2  # preload ramp while the brake holds
    settle_s: float = 0.1  # hold after the ramp
    encoder_timeout_periods: float = 3.0
    start_timeout_s: float = 10.0  # the first ENC_POS must come within this
    arm_timeout_s: float = 10.0  # drives ARMED this long after the first ENC_POS
    safe_window_s: float = 0.05  # drives must confirm the disarm within this
    heartbeat_period_s: float = 0.1
    stop_cycles: int = 3  # DISABLE cycles of STOPPING
    bus_time_is_plant_time: bool = True  # realtime: frames' bus times follow the plant's clock
    # The encoder may skip periods, its counter stepping by one, and its frames carry
    # its own send times (our emulator on unixcan, on a host that stalls it): RUNNING
    # readings are then placed in their periods by bus time (docs/design.md §3.10).
    # Never for a real encoder: a USB adapter's host-side stamps jitter by periods.
    encoder_may_skip: bool = False


class PhaseChange(NamedTuple):
    t: float
    old: Phase
    new: Phase


NO_READING = -(2**63)
"""``CycleRecord.counts`` of a cycle without a valid encoder reading."""


class CycleRecord(NamedTuple):
    """What one RUNNING control cycle computed (the shell adds its times)."""

    k: int  # cycle index since RUNNING: reference time k T
    counts: int  # the reading used, or NO_READING
    u: float
    tau1: float
    tau2: float
    disturbance: float
    r: float  # the reference r(k T)
    theta_hat: float  # the controller's estimates after this reading
    speed: float


class Output(NamedTuple):
    """What to send now, in order: ``commands`` (DRV1_CMD, DRV2_CMD) first, then ``frames``.

    ``cycle`` is set when a RUNNING control cycle ran; ``changes`` lists the
    phase changes this event caused.
    """

    commands: tuple[Frame, Frame] | None = None
    frames: tuple[Frame, ...] = ()
    cycle: CycleRecord | None = None
    changes: tuple[PhaseChange, ...] = ()


NOTHING = Output()
_new = tuple.__new__
_WIRE_MODE = {mode: int(mode) for mode in DriveMode}

BUSY_ENCODER_LIMIT_S = 0.05
BUS_SLOT_SLACK = 0.02
"""A reading is in its period's slot until ``1 - BUS_SLOT_SLACK`` periods late by the
bus's clock (see :meth:`Supervisor._bus_behind`); later, a period was skipped. The
emulator never sends a frame a whole period late (it withdraws it): the slack only
absorbs the jitter of its send stamps against the earliest one."""
BUS_BASE_RISE = 1.0 / 1024
"""Per cycle, the share of a later bus-time offset the slot base takes on (it drops to
an earlier one at once): it follows a sender's clock drifting against the bus's."""


def can_filters(codec: Codec, scenario: Scenario | None = None) -> list[dict[str, Any]]:
    """python-can ``can_filters`` passing exactly what the node reads (its CTRL receiver).

    Give them when the bus is opened (in the kernel on SocketCAN): a busy bus
    would otherwise fill the node's receive queue before its first cycle. With
    the ``odrive`` drive profile, the two axes' heartbeats too.
    """
    rx = codec.receiver("CTRL")
    filters = rx.can_filters()
    if scenario is not None and scenario.drive.profile == "odrive":
        drive = scenario.drive
        nodes = (drive.odrive_node1, drive.odrive_node2)
        fids = drive_profile(scenario, codec, rx).filters()
        if drive.angle_source != "load":  # the reading: drive 1's estimates (and drive 2's)
            used = nodes if drive.angle_source == "motor" else nodes[:1]
            fids += [odrive.frame_id(n, odrive.OdriveCmd.GET_ENCODER_ESTIMATES) for n in used]
        for fid in fids:
            filters.append({"can_id": fid, "can_mask": 0x7FF, "extended": False})
    return filters


_INT32 = 2**31
"""A reading must fit ENC_POS's Position (32-bit signed counts), whatever its source."""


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
    ) -> None:
        self.scenario = scenario
        self.options = options
        codec = codec or Codec.load()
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
        self.encoder_timeout_s = options.encoder_timeout_periods * self.period
        # However busy the bus keeps us, this long without a valid ENC_POS is SAFE: the
        # drives' command watchdog (docs/design.md §4.6) has given up on us by then.
        self._busy_limit_s = max(2.0 * self.encoder_timeout_s, BUSY_ENCODER_LIMIT_S)
        # A frame this soon after the last (bus time) is neither a timeout nor a
        # counter wrap (see _frames_lost): the hot path needs no more checks.
        self._on_time_s = min(self.encoder_timeout_s, 8.0 * self.period)
        # Periods per second of bus time, when the bus's clock is the plant's (realtime):
        # how far the plant moved between two readings is bounded by their bus times
        # too, not only by their counters (an encoder the host stalled sends its next
        # frame one counter step on, many periods later). 0: lockstep, counters only.
        self._bus_rate = 1.0 / self.period if options.bus_time_is_plant_time else 0.0
        self._bus_periods = 0  # bus-time periods between the last two valid readings
        # encoder_may_skip, RUNNING: the bus time of a cycle's reading less its own time
        # (k periods), at its lowest (a time-triggered sender is late, never early). A
        # reading a whole period past its slot follows periods in which the encoder
        # sent nothing, its counter stepping by one (the emulator on a host that
        # stalled it skips periods): they are coasted through, so that the controller's
        # time stays the plant's. _bus_late: the bus time from which the next reading
        # is past its slot (the hot path's one test). See docs/design.md §3.10.
        self._slots = options.encoder_may_skip and options.bus_time_is_plant_time
        self._bus_base: float | None = None
        self._bus_late = math.inf
        self._protocol = scenario.protocol
        self.rx = codec.receiver("CTRL", max_counter_jump=scenario.protocol.max_counter_jump)
        self._unpack_enc = self.rx.unpacker("ENC_POS")
        self._enc_counter = codec.counter_reader("ENC_POS")
        self._hb = codec.encoder("CTRL_HEARTBEAT")
        self._estop = codec.encoder("ESTOP")
        self._enc_id = codec.frame_id("ENC_POS")
        self.scenario_can_filters = can_filters(codec, scenario)
        # The drive profile (docs/design.md §4.7): what the commands, the drives'
        # reports and the arming look like on the bus; nothing else depends on it.
        self.profile = scenario.drive.profile
        self.drives = drive_profile(scenario, codec, self.rx)
        self._asks_modes = self.drives.asks_modes
        self._requested: list[DriveMode | None] = [None, None]  # the mode asked of each drive
        self.odrive_nodes = (scenario.drive.odrive_node1, scenario.drive.odrive_node2)
        self._pack1, self._pack2 = self.drives.pack
        self.cmd_ids = self.drives.cmd_ids
        status = {
            self.drives.report_ids[0]: self._report1,
            self.drives.report_ids[1]: self._report2,
        }
        # The angle source (docs/design.md §4.8): which frame starts a cycle and
        # carries the reading. ENC_POS's flat RUNNING path only for the load encoder.
        self.angle_source = scenario.drive.angle_source
        self._fast_id = self._enc_id
        self._reading_name = "ENC_POS"
        reading: dict[int, Callable[[float, bytes | bytearray, float | None], Output | None]]
        reading = {self._enc_id: self._encoder_frame}
        self.load_witness: list[tuple[int, int]] = []  # (k, ENC_POS counts) per RUNNING cycle
        self._witness = NO_READING  # ENC_POS counts since the last cycle (motor source)
        self._est2: float | None = None  # drive 2's latest position [turns]
        self._est2_at: float | None = None
        self.estimates_rejected = 0
        self._dual_estimates = self.angle_source == "motor"
        if self.angle_source != "load":
            n1, n2 = self.odrive_nodes
            est = odrive.OdriveCmd.GET_ENCODER_ESTIMATES
            self._fast_id = -1  # no frame takes ENC_POS's flat path
            self._reading_name = f"Get_Encoder_Estimates of DRV1 (ODrive node {n1})"
            self._est1_id = odrive.frame_id(n1, est)
            # counts per turn of each rotor, in the load's sense (motor 2 mirrored)
            gear = scenario.plant.gear_ratio
            cpr = scenario.encoder.counts_per_rev
            self._counts_per_turn = cpr / gear
            reading = {self._enc_id: self._witness_frame, self._est1_id: self._estimates1}
            if self._dual_estimates:
                reading[odrive.frame_id(n2, est)] = self._estimates2
        self._dispatch = {
            **reading,
            **status,
            codec.frame_id("ESTOP"): self._estop_frame,
        }
        self._ramp_cycles = max(1, round(options.ramp_s / self.period))
        self._settle_cycles = round(options.settle_s / self.period)
        self._hb_cycles = max(1, round(options.heartbeat_period_s / self.period))

        self.phase = Phase.INIT
        self.safe: Safe | None = None
        self.done = False  # the run is over (STOPPED, or SAFE complete)
        self.drive_state = [DriveState.BOOT, DriveState.BOOT]
        self.drive_fault = [0, 0]  # the last report's fault bits (DriveFault; ODrive: axis error)
        self.drive_seen = [False, False]
        self.lost_frames = 0
        self.sequence_gaps = 0
        self.skipped_periods = 0  # RUNNING periods with no reading by the bus's clock
        self.estop_sent = False
        self.started_at: float | None = None
        self.first_encoder_at: float | None = None
        self.last_encoder_at: float | None = None
        self.last_encoder_bus: float | None = None  # bus time of the last valid ENC_POS
        self._rejects: deque[float] = deque()
        self._last_counter: int | None = None
        self._counter_step = 0  # of the last ENC_POS with a checked CRC
        self._k_enc = 0  # encoder frames since the start (heartbeat schedule)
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
            return self._running_encoder(t, data, bus_time)
        handler = self._dispatch.get(frame_id)
        if handler is None:
            return NOTHING
        p = self._begin()
        out = handler(t, data, bus_time)
        return p.output() if out is None else out

    def on_encoder(
        self, t: float, data: bytes | bytearray, bus_time: float | None = None
    ) -> Output:
        return self.on_frame(t, self._enc_id, data, bus_time)

    def on_status(self, t: float, drive: int, data: bytes | bytearray) -> Output:
        """Drive ``drive``'s report (1 or 2): DRVn_STATUS, or an ODrive Heartbeat."""
        p = self._begin()
        self._report(t, drive - 1, data)
        return p.output()

    def on_estop(self, t: float, data: bytes | bytearray) -> Output:
        p = self._begin()
        self._estop_frame(t, data, None)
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
        last = self.last_encoder_at
        if last is None:
            if self.started_at is not None and t - self.started_at > opt.start_timeout_s:
                self._enter_safe(
                    t,
                    SafeCause.START_TIMEOUT,
                    f"no {self._reading_name} frame within {opt.start_timeout_s:g} s: "
                    "is the emulator or rig on this bus?",
                )
            return p.output()
        what = self._reading_name
        if self._dual_estimates and self._drive2_reading_at() < last:
            last = self._drive2_reading_at()
            what = f"Get_Encoder_Estimates of DRV2 (ODrive node {self.odrive_nodes[1]})"
        first = self.first_encoder_at
        if (
            self.phase in (Phase.INIT, Phase.READY)
            and first is not None
            and t - first > opt.arm_timeout_s
        ):
            states = ", ".join(
                f"DRV{i + 1} {s.name if self.drive_seen[i] else 'silent'}"
                for i, s in enumerate(self.drive_state)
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

    def _drive2_reading_at(self) -> float:
        """When drive 2's estimates last came (``motor``; before any: drive 1's first)."""
        at = self._est2_at if self._est2_at is not None else self.first_encoder_at
        assert at is not None
        return at

    def deadline(self) -> float:
        """The latest shell time at which :meth:`on_timer` must run next."""
        opt = self.options
        if self.phase is Phase.SAFE:
            assert self.safe is not None
            return min(self._last_disarm + self.period, self.safe.t + opt.safe_window_s)
        due = self._last_hb + 2.0 * opt.heartbeat_period_s
        last = self.last_encoder_at
        if last is None:
            if self.started_at is not None:
                due = min(due, self.started_at + opt.start_timeout_s + 1e-4)
            return due
        if self._dual_estimates:
            last = min(last, self._drive2_reading_at())
        due = min(due, last + self.encoder_timeout_s + 1e-4)
        if self.phase in (Phase.INIT, Phase.READY) and self.first_encoder_at is not None:
            due = min(due, self.first_encoder_at + opt.arm_timeout_s + 1e-4)
        return due

    @property
    def awaiting_encoder(self) -> bool:
        """No ENC_POS frame yet (the shell then watches that its peer still lives)."""
        return self.last_encoder_at is None and self.phase is not Phase.SAFE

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

        The common frame (valid, one counter step after the last, on time by
        the bus's clock) is handled inline; anything else takes the general
        path of :meth:`_encoder_frame`, with the same result.
        """
        try:
            counts, _vel, _status = self._unpack_enc(data)
        except FrameError as exc:
            p = self._begin()
            out = self._encoder_error(t, data, bus_time, exc)
            return p.output() if out is None else out
        counter = self._enc_counter(data)
        last = self._last_counter
        last_bus = self.last_encoder_bus
        if (
            last is None
            or (counter - last) & 15 != 1
            or (
                bus_time is not None
                and last_bus is not None
                and (bus_time - last_bus > self._on_time_s or bus_time >= self._bus_late)
            )
        ):
            p = self._begin()
            out = self._encoder_valid(t, data, bus_time, counts)
            return p.output() if out is None else out
        self._last_counter = counter
        self._counter_step = 1
        self.last_encoder_at = t
        self._bus_periods = (
            0
            if last_bus is None or bus_time is None
            else round((bus_time - last_bus) * self._bus_rate)
        )
        self.last_encoder_bus = bus_time
        self._k_enc += 1
        out = self._control(t, counts, 0)
        return self._p.output() if out is None else out

    def _encoder_frame(
        self, t: float, data: bytes | bytearray, bus_time: float | None
    ) -> Output | None:
        """One ENC_POS: a control cycle if it is valid (see :meth:`_control` for the return).

        Only time and the counters of CRC-checked frames say how many cycles
        passed: a rejected frame (bad CRC or DLC, stale counter, a value out of
        range) is answered with the commands held (the drives' command stream
        and a lockstep peer must go on) without stepping the controller, so
        forged or corrupted frames cannot move its clock ahead of the plant's.
        A counter jump beyond the tolerance is a CRC-checked frame whose counter
        says how many went missing: those are coasted through, and the cycle
        is a prediction (the reading itself is not trusted).
        """
        try:
            counts, _vel, _status = self._unpack_enc(data)
        except FrameError as exc:
            return self._encoder_error(t, data, bus_time, exc)
        return self._encoder_valid(t, data, bus_time, counts)

    def _encoder_error(
        self, t: float, data: bytes | bytearray, bus_time: float | None, exc: FrameError
    ) -> Output | None:
        self._reject(t, "ENC_POS", exc)
        if isinstance(exc, CounterJumpError):
            lost = self._frames_lost(data, bus_time)
            self._encoder_tick(t, bus_time)
            if self.phase is not _SAFE:
                return self._cycle(t, None, lost)
        elif self.phase not in _QUIET:
            self._hold()
        return None

    def _encoder_valid(
        self, t: float, data: bytes | bytearray, bus_time: float | None, counts: int
    ) -> Output | None:
        last_bus = self.last_encoder_bus
        lost = self._frames_lost(data, bus_time)
        self._encoder_tick(t, bus_time)
        if (
            bus_time is not None
            and last_bus is not None
            and self._counter_step == 1
            and bus_time - last_bus > self.encoder_timeout_s
            and self.phase not in (Phase.INIT, Phase.SAFE, Phase.STOPPED)
        ):
            # The encoder sent nothing in between (its counter stepped by one), for
            # longer than the timeout by the bus's clock: it was silent, even though
            # this frame came. (Frames lost on the way to us step the counter more.)
            self._enter_safe(
                t,
                SafeCause.ENCODER_TIMEOUT,
                f"encoder timeout: ENC_POS silent for {(bus_time - last_bus) * 1e3:.1f} ms "
                f"of bus time ({self.options.encoder_timeout_periods:g} periods)",
            )
            return None
        if self.phase is not _SAFE:
            return self._cycle(t, counts, lost)
        return None

    # -------------------------------------------- motor-side angle (docs/design.md §4.8)

    def _estimates1(
        self, t: float, data: bytes | bytearray, bus_time: float | None
    ) -> Output | None:
        """Drive 1's Get_Encoder_Estimates: one cycle, as ENC_POS is with the load source.

        A rejected frame is answered with the commands held, without a control
        step (as a rejected ENC_POS is); the bus time since the last one says
        whether the axis was silent beyond the timeout (there is no counter).
        """
        name = self._reading_name
        try:
            pos1 = odrive.parse_encoder_estimates(data, self._est1_id).pos_turns
            counts: int | None = self._motor_counts(pos1)
        except FrameError as exc:
            self.estimates_rejected += 1
            self._reject(t, name, exc)
            if self.phase not in _QUIET:
                self._hold()
            return None
        last_bus = self.last_encoder_bus
        self._encoder_tick(t, bus_time)
        ph = self.phase
        if ph is _SAFE:
            return None
        if ph is not _INIT and ph is not _STOPPED:
            silent = None
            if (
                bus_time is not None
                and last_bus is not None
                and bus_time - last_bus > self.encoder_timeout_s
            ):
                silent = (name, bus_time - last_bus, "of bus time")
            if self._dual_estimates and t - self._drive2_reading_at() > self.encoder_timeout_s:
                node2 = self.odrive_nodes[1]
                silent = (
                    f"Get_Encoder_Estimates of DRV2 (ODrive node {node2})",
                    t - self._drive2_reading_at(),
                    "",
                )
            if silent is not None:
                what, gap, clock = silent
                self._enter_safe(
                    t,
                    SafeCause.ENCODER_TIMEOUT,
                    f"encoder timeout: {what} silent for {gap * 1e3:.1f} ms{' ' if clock else ''}"
                    f"{clock} ({self.options.encoder_timeout_periods:g} periods; the axes "
                    f"must send them every period: encoder_msg_rate_ms = {self.period * 1e3:g})",
                )
                return None
        if self._dual_estimates and self._est2 is None:
            counts = None  # no reading of drive 2 yet (INIT): nothing to average
        k = self._k_run
        skipped = self._bus_behind(bus_time) if ph is _RUNNING else 0
        if skipped > 0:  # no counter here: the bus's clock alone tells a skipped period
            self.skipped_periods += skipped
        out = self._cycle(t, counts, max(0, skipped))
        if ph is _RUNNING:  # this was a control cycle: its witness
            self.load_witness.append((k, self._witness))
            self._witness = NO_READING
        return out

    def _estimates2(self, t: float, data: bytes | bytearray, _bus_time: float | None) -> None:
        """Drive 2's Get_Encoder_Estimates: kept for the next cycle (source ``motor``)."""
        fid = odrive.frame_id(self.odrive_nodes[1], odrive.OdriveCmd.GET_ENCODER_ESTIMATES)
        try:
            pos2 = odrive.parse_encoder_estimates(data, fid).pos_turns
            self._check_counts(-pos2 * self._counts_per_turn, fid)
        except FrameError as exc:
            self.estimates_rejected += 1
            self._reject(
                t, f"Get_Encoder_Estimates of DRV2 (ODrive node {self.odrive_nodes[1]})", exc
            )
            return
        self._est2 = pos2
        self._est2_at = t

    def _motor_counts(self, pos1: float) -> int:
        """The reading of drive 1's position [turns] (and drive 2's latest), in load counts.

        Rotor i's load angle is ``2 pi p_i / N`` in its own sense; motor 2 is mounted
        mirrored, so the load's sense is ``-p2``. The mean of the two cancels the
        half gap while the preload holds them on opposite flanks.
        """
        x = pos1 * self._counts_per_turn
        if self._dual_estimates and self._est2 is not None:
            x = 0.5 * (x - self._est2 * self._counts_per_turn)
        self._check_counts(x, self._est1_id)
        return math.floor(x)

    @staticmethod
    def _check_counts(x: float, fid: int) -> None:
        if not -_INT32 <= x < _INT32:
            raise SignalValueError(
                "Get_Encoder_Estimates", fid, f"angle of {x:.6g} counts beyond ENC_POS's range"
            )

    def _witness_frame(self, t: float, data: bytes | bytearray, _bus_time: float | None) -> None:
        """ENC_POS with a motor-side source: the load encoder's reading, for the figures only."""
        try:
            counts, _vel, _status = self._unpack_enc(data)
        except FrameError as exc:
            self._reject(t, "ENC_POS", exc)
            return
        self._witness = counts

    def _report1(self, t: float, data: bytes | bytearray, _bus_time: float | None) -> None:
        self._report(t, 0, data)

    def _report2(self, t: float, data: bytes | bytearray, _bus_time: float | None) -> None:
        self._report(t, 1, data)

    def _report(self, t: float, index: int, data: bytes | bytearray) -> None:
        """A drive's report (DRVn_STATUS, an ODrive Heartbeat): its state; FAULT is SAFE."""
        try:
            report = self.drives.read(index, data)
        except FrameError as exc:
            self._reject(t, self.drives.report_names[index], exc)
            return
        self.drive_state[index] = report.state
        self.drive_fault[index] = report.fault
        self.drive_seen[index] = True
        if report.state is DriveState.FAULT and self.phase in (Phase.READY, Phase.RUNNING):
            self._enter_safe(t, SafeCause.DRIVE_FAULT, report.detail)

    def _estop_frame(
        self, t: float, data: bytes | bytearray, _bus_time: float | None = None
    ) -> None:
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
            s1, s2 = self.drive_state
            if s1 in ready and (not self.dual or s2 in ready):
                self._set_phase(t, Phase.READY)
                self._armed_k = 0
        elif ph is Phase.READY:
            s1, s2 = self.drive_state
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
        if self._k_enc % self._hb_cycles == 0 and self.phase not in _QUIET:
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
        bus = self.last_encoder_bus
        if self._slots and bus is not None:
            offset = bus - tref
            base = self._bus_base
            if base is None or offset < base:
                base = offset
            else:
                base += (offset - base) * BUS_BASE_RISE
            self._bus_base = base
            self._bus_late = base + (k + 2 - BUS_SLOT_SLACK) * period
        # The rules look at what this cycle computed (its reading, innovation, u):
        # on a breach the disarm replaces the commands before anything is sent.
        elapsed = lost + 1
        if self._bus_periods > elapsed:  # a late reading: the plant had that long to move
            elapsed = self._bus_periods
        breach = self.sensor_check.cycle(counts, elapsed, u, ctrl.innovation, r)
        end = tref + period >= self._end_s
        if breach is None and not end and self._k_enc % self._hb_cycles:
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

    def _encoder_tick(self, t: float, bus_time: float | None) -> None:
        if self.first_encoder_at is None:
            self.first_encoder_at = t
        self.last_encoder_at = t
        prev = self.last_encoder_bus
        self._bus_periods = (
            0 if prev is None or bus_time is None else round((bus_time - prev) * self._bus_rate)
        )
        self.last_encoder_bus = bus_time
        self._k_enc += 1

    def _frames_lost(self, data: bytes | bytearray, bus_time: float | None) -> int:
        """The periods to coast through before this ENC_POS (its CRC checked).

        The alive counter tells the frames lost modulo 16; when the bus's
        timestamps follow the plant's clock (realtime), the bus time since the
        last valid frame tells how many times 16 more went missing (a
        receiver's queue that overflowed during a host stall). In RUNNING the
        bus time of the reading's slot (:meth:`_bus_behind`) also tells the
        periods the encoder skipped, sending nothing (its counter stepped by
        one): those are coasted through too, and counted in
        :attr:`skipped_periods`. Lockstep has no such clock: the counter alone
        decides there.
        """
        counter = self._enc_counter(data)
        last = self._last_counter
        self._last_counter = counter
        if last is None:
            self._counter_step = 0
            return 0
        self._counter_step = (counter - last) % 16
        told = lost = max(0, self._counter_step - 1)
        prev = self.last_encoder_bus
        if self.options.bus_time_is_plant_time and bus_time is not None and prev is not None:
            periods = round((bus_time - prev) / self.period)
            if periods - 1 >= lost + 8:  # about 16 more: the counter wrapped
                lost += 16 * round((periods - 1 - lost) / 16)
        total = lost
        if self.phase is _RUNNING and self._bus_base is not None and bus_time is not None:
            # The slot says how many periods passed; the counter how many frames of
            # them were lost (modulo 16): the wraps read into the gap above may not
            # exceed the slot's count, and the rest the encoder skipped.
            total = max(told, self._bus_behind(bus_time))
            lost = told + 16 * min((lost - told) // 16, (total - told) // 16)
            self.skipped_periods += total - lost
        if lost:
            self.sequence_gaps += 1
            self.lost_frames += lost
        return total

    def _bus_behind(self, bus_time: float | None) -> int:
        """Periods between the next cycle's slot and this reading's, by the bus's clock.

        The reading's bus time, less the slot base (the earliest offset of a
        reading from its cycle's time), in whole periods, a reading up to
        ``1 - BUS_SLOT_SLACK`` periods late counted in its own slot; negative when
        the controller is ahead of the bus. 0 before the first cycle that set the
        base (``encoder_may_skip`` only); the callers ask in RUNNING only.
        """
        base = self._bus_base
        if base is None or bus_time is None:
            return 0
        return math.floor((bus_time - base) * self._bus_rate + BUS_SLOT_SLACK) - self._k_run

    # ----------------------------------------------------------------- writing

    def _commands(self, tau1: float, tau2: float, mode1: DriveMode, mode2: DriveMode) -> None:
        ids = self.cmd_ids
        wire = _WIRE_MODE  # the packers want plain ints: an IntEnum costs them ~7 us
        self._p.commands = (
            Frame(ids[0], self._pack1(tau1, wire[mode1])),
            Frame(ids[1], self._pack2(tau2, wire[mode2])),
        )
        self._held = (tau1, tau2, mode1, mode2)
        if self._asks_modes:
            for index, mode in ((0, mode1), (1, mode2)):
                if mode is not self._requested[index]:
                    self._request_axis(index, mode)

    def _request_axis(self, index: int, mode: DriveMode) -> None:
        """Ask drive ``index`` for ``mode`` (a profile that asks apart from the commands:
        the ODrive's closed loop for TORQUE, IDLE for DISABLE), and remember it."""
        self._p.frames.extend(self.drives.request(index, mode))
        self._requested[index] = mode

    def _axis_requests_again(self) -> None:
        """With each heartbeat: ask an axis again that does not report what it was asked."""
        for index in (0, 1):
            want = self._requested[index]
            state = self.drive_state[index]
            if want is not None and (want is DriveMode.TORQUE) != (state is DriveState.ARMED):
                self._request_axis(index, want)

    def _hold(self) -> None:
        """The last commands again (fresh counters): a period without a control step."""
        self._commands(*self._held)

    def _heartbeat(self, t: float) -> None:
        self._p.frames.append(
            Frame(self._hb.frame_id, self._hb.pack(int(HEARTBEAT_STATE[self.phase])))
        )
        self._last_hb = t
        if self._asks_modes:
            self._axis_requests_again()

    def _set_phase(self, t: float, phase: Phase) -> None:
        if phase is self.phase:
            return
        log.info("phase %s -> %s", self.phase.value, phase.value)
        self._p.changes.append(PhaseChange(t, self.phase, phase))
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
        if self._asks_modes:  # asked again with every disarm, not only the first
            for index in (0, 1):
                if self.drive_state[index] is DriveState.ARMED:
                    self._request_axis(index, DriveMode.DISABLE)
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
            if not self.disarm_confirmed and not self.estop_sent:
                log.warning(
                    "drives did not confirm the disarm within %.0f ms: ESTOP",
                    self.options.safe_window_s * 1e3,
                )
                data = self._estop.pack(int(Node.CTRL), int(self.estop_reason))
                self._p.frames.append(Frame(self._estop.frame_id, data))
                self._p.frames.extend(self.drives.estop_frames())  # ODrive: each axis's
                self.estop_sent = True
            self.done = True

    @property
    def estop_reason(self) -> EstopReason:
        """LIMIT after a sensor or envelope rule, FAULT after anything else."""
        if self.safe is not None and self.safe.cause in _LIMIT_CAUSE.values():
            return EstopReason.LIMIT
        return EstopReason.FAULT

    @property
    def disarm_confirmed(self) -> bool:
        """Every drive that spoke reports it is not ARMED (and one spoke at all)."""
        seen, state = self.drive_seen, self.drive_state
        return any(seen) and all(not seen[i] or state[i] is not DriveState.ARMED for i in range(2))
