"""The emulated rig in plant time: the emulator's functional core (docs/design.md §1.3, §5).

What it is for
    :class:`Rig` is the rig when there is no rig: the truth plant
    (:mod:`firmware_sim.plant`), two drives (dadhil's drive firmware,
    :mod:`firmware_sim.drive`, or ODrive axes, :mod:`firmware_sim.odrive`), the
    load encoder node (:mod:`firmware_sim.encoder`), the fault plan
    (:mod:`firmware_sim.faults`) and the E2E receiver, with no clock and no
    bus. Frames go in at the current plant time (:meth:`Rig.receive`); every
    call that moves plant time returns the frames to send (:class:`Frame`)
    and collects what happened (transitions, log lines, the counts of
    :class:`~firmware_sim.summary.RigCounts`). The shell that gives it a bus
    and a clock is :mod:`firmware_sim.emulator`; the profiles and releases it
    is built with are :mod:`firmware_sim.profiles`. It imports the plant, the
    codec and the scenario, never the controller.

Limits
    One object plays all three nodes: frames come out in a fixed order
    (ENC_POS, DRV1_STATUS, DRV2_STATUS, then delayed ones), without
    arbitration. The encoder velocity is a difference of readings over 4 ms,
    with its quantization and lag. With the odrive profile, fault injection is
    limited to what the profile has (frame faults on ENC_POS, bus silence,
    encoder and backlash faults).
"""

from __future__ import annotations

import logging
import math
from typing import Any

from dadhil.config import Scenario
from dadhil.protocol import odrive as od
from dadhil.protocol.codec import Codec
from dadhil.protocol.encoder import TWO_PI
from dadhil.protocol.errors import FrameError
from dadhil.protocol.frame import Frame
from dadhil.protocol.odrive import AxisState, OdriveCmd
from dadhil.protocol.values import ControllerState, DriveState, EstopReason, Node, enum_name
from firmware_sim.drive import DriveFirmware, DriveTiming, Transition
from firmware_sim.encoder import EncoderNode
from firmware_sim.faults import EMULATOR_RECEIVES, EMULATOR_SENDS, FaultPlan, FrameFates
from firmware_sim.odrive import OdriveAxis, OdriveTiming, OdriveTransition
from firmware_sim.plant import (
    P,
    PeriodStepper,
    S,
    advance,
    initial_state,
    plant_params,
)
from firmware_sim.profiles import (
    DEFAULT_ODRIVE_NODES,
    RELEASE_MODES,
    check_profile,
    default_release,
)
from firmware_sim.summary import (
    AXIS_TRIP_CAUSES,
    AxisReport,
    DriveReport,
    Rejections,
    RigCounts,
    TransitionRecord,
    WatchdogTrips,
)

__all__ = [
    "NEVER_J",
    "Rig",
    "default_preload",
    "load_torque",
]

ODRIVE_RECEIVES = (
    OdriveCmd.SET_AXIS_STATE,
    OdriveCmd.SET_CONTROLLER_MODE,
    OdriveCmd.SET_INPUT_TORQUE,
    OdriveCmd.CLEAR_ERRORS,
    OdriveCmd.ESTOP,
)
"""The CAN Simple commands an emulated axis acts on."""
ODRIVE_SENDS = (OdriveCmd.HEARTBEAT, OdriveCmd.GET_ENCODER_ESTIMATES)
"""The cyclic CAN Simple messages each emulated axis sends."""
NEVER_J = 1 << 62
"""A plant sub-step no run reaches: the time of what is never due."""

_MAX_TRANSITIONS = 1000  # transitions kept for the summary


def default_preload(scenario: Scenario) -> float:
    """Preload of the held initial state: the offline simulation's (``Scenario.preload_nm``)."""
    return scenario.preload_nm


def load_torque(scenario: Scenario, s: float) -> float:
    """External load torque (load side, N m) at scenario time ``s``."""
    return scenario.load_torque_nm(s)


def odrive_frame_name(node_id: int, cmd: OdriveCmd) -> str:
    """Name of an emulated axis' frame in the counts: ``Axis1_Heartbeat`` (node 1)."""
    return f"Axis{node_id}_{od.MESSAGE_NAMES[cmd]}"


class Rig:
    """The emulated rig in plant time: the functional core of the emulator.

    Two ways to move time, never mixed in one run:

    * realtime: :meth:`advance_to` integrates to a sub-step (splitting at drive
      timers and delayed frames), :meth:`boundary` at each encoder period;
    * lockstep: :meth:`step_period` once the pair is complete (it calls
      :meth:`boundary` itself).

    Received frames go to :meth:`receive` at the current plant time. Frames
    to send come back as lists of :class:`Frame`. Log lines collect in
    :attr:`log_lines` (the shell drains them), transitions in
    :attr:`transitions`.

    The load encoder node is an :class:`~firmware_sim.encoder.EncoderNode`
    (:attr:`encoder`), sampled at every encoder period.

    Start fixture (docs/design.md §5): a brake holds the plant in the
    scenario's initial state, preloaded with ``preload_nm`` (None: the
    offline simulation's, the bias torque when the drive is dual), and the
    plant is not integrated until the ``release``
    (:data:`~firmware_sim.profiles.RELEASE_MODES`; None: the profile's
    default). From the release on a lockstep run can match the offline
    simulation step for step, with encoder noise only when the release is at
    t = 0 (the noise stream starts with the first sample).

    The odrive profile (docs/design.md §4.7, §4.8; the axis model is
    :mod:`firmware_sim.odrive`): the drives are ODrive axes at the CAN Simple
    nodes ``odrive_nodes`` (drive 1, drive 2), their watchdog the scenario's
    ``emulator.command_watchdog_s``, their output through the plant's clamp,
    slew limit and lag as a native drive's. ENC_POS stays, with its E2E;
    DRVx_STATUS is not sent; of the DBC only CTRL_HEARTBEAT is heard, by the
    brake (``release="running"``), and DRVx_CMD, the DBC's ESTOP and every ID
    of another node are counted as ignored. With a motor-side angle source the
    axes' estimates go with every ENC_POS, not on their 10 ms grid. In
    lockstep a pair is one Set_Input_Torque for each node, valid or not (a NaN
    torque ticks the clock but never feeds the watchdog), the arming frames
    before the torques of the same period; ``"armed"``, the profile's default
    release, lets go the first instant both axes are in CLOSED_LOOP_CONTROL.

    A drive named in ``miswired`` (1, 2) is wired with the wrong sign: the
    plant gets the opposite of the torque it applies, as with swapped motor
    phases, while the drive reports its own torque and motor velocity in its
    own (wrong) sense (``dadhil check``'s sign test).
    """

    def __init__(
        self,
        scenario: Scenario,
        codec: Codec,
        *,
        lockstep: bool,
        release: str | None = None,
        preload_nm: float | None = None,
        miswired: tuple[int, ...] = (),
        profile: str = "dadhil",
        odrive_nodes: tuple[int, ...] = DEFAULT_ODRIVE_NODES,
    ) -> None:
        if release is None:
            release = default_release(profile)
        if release not in RELEASE_MODES:
            raise ValueError(f"release must be one of {RELEASE_MODES}, not {release!r}")
        check_profile(
            profile, release=release, odrive_nodes=odrive_nodes, faults=scenario.faults, codec=codec
        )
        self.profile = profile
        self.scenario = scenario
        self.lockstep = lockstep
        em = scenario.emulator
        plant, drive = scenario.plant, scenario.drive
        self.dt = plant.step_s
        self.period = scenario.period_s
        self.n_sub = round(self.period / self.dt)
        self.p = plant_params(plant, drive)
        self.alpha0 = float(self.p[P.ALPHA])
        self.gear = float(self.p[P.N])
        self.preload_nm = default_preload(scenario) if preload_nm is None else preload_nm
        self.x = initial_state(plant, drive, self.preload_nm)
        self.j = 0
        self.release_mode = release
        if any(k not in (1, 2) for k in miswired):
            raise ValueError(f"miswired drives must be 1 or 2, not {miswired!r}")
        # +1, or -1 for a drive wired with the wrong sign: the plant sees sign * output.
        self.polarity = tuple(-1.0 if k in miswired else 1.0 for k in (1, 2))
        self.j_release: int | None = 0 if release == "start" else None
        self._release_asked = False
        # Gap crossings when the controller's run ended (its heartbeat left RUNNING):
        # what the drives do once disabled is not the controller's tracking.
        self._crossings_at_end: tuple[int, int] | None = None
        self.stepper: PeriodStepper | None = None
        if lockstep and self.j_release is not None:
            # Released at t = 0: the lockstep plant runs from the first period on.
            self.stepper = PeriodStepper(self.x, self.p, self.period, scenario.loop.command_delay_s)
        pr = scenario.protocol
        timing = DriveTiming(
            em.boot_delay_s,
            em.command_watchdog_s,
            em.heartbeat_watchdog_s,
            e2e_burst=pr.e2e_burst,
            e2e_window_s=pr.e2e_window_s,
        )
        odrive = profile == "odrive"
        # The two torque sources the plant sees: dadhil's drive firmware, or ODrive
        # axes whose watchdog is the scenario's command watchdog.
        self._actuators: tuple[DriveFirmware | OdriveAxis, DriveFirmware | OdriveAxis]
        self.drives: tuple[DriveFirmware, ...] = ()
        self.axes: tuple[OdriveAxis, ...] = ()
        # A motor-side angle source: the axes' estimates go with every encoder sample.
        self._estimates_with_encoder = odrive and drive.angle_source != "load"
        if odrive:
            axis_timing = OdriveTiming(
                watchdog_timeout_s=em.command_watchdog_s,
                encoder_rate_s=0.0 if self._estimates_with_encoder else OdriveTiming.encoder_rate_s,
            )
            axis1, axis2 = (OdriveAxis(node, axis_timing) for node in odrive_nodes)
            self.axes = self._actuators = (axis1, axis2)
        else:
            drive1, drive2 = DriveFirmware("DRV1", timing), DriveFirmware("DRV2", timing)
            self.drives = self._actuators = (drive1, drive2)
        self._axis_index = {axis.node_id: i for i, axis in enumerate(self.axes)}
        self._axis_rx = {od.frame_id(a.node_id, cmd) for a in self.axes for cmd in ODRIVE_RECEIVES}
        self._axis_trips = [dict.fromkeys(AXIS_TRIP_CAUSES, 0) for _ in self.axes]
        self.axis_transitions: list[OdriveTransition] = []
        self.receiver = codec.receiver(
            messages=EMULATOR_RECEIVES, max_counter_jump=scenario.protocol.max_counter_jump
        )
        # With odrive the rig's brake fixture still hears the controller's heartbeat
        # (release "running"); the drives' commands are the axes'.
        rx_names = ("CTRL_HEARTBEAT",) if odrive else EMULATOR_RECEIVES
        self._rx_ids = {codec.frame_id(n): n for n in rx_names}
        self._pair_ids = (codec.frame_id("DRV1_CMD"), codec.frame_id("DRV2_CMD"))
        self._drive_of = dict(zip(("DRV1_CMD", "DRV2_CMD"), self.drives, strict=False))
        self._tx = {name: codec.encoder(name, saturate=True) for name in EMULATOR_SENDS}
        # The last frame of each message packed here, with the counter it took: a frame
        # withdrawn before it went out gives its counter back (see withdraw).
        self._last_packed: dict[str, tuple[Frame, int]] = {}
        self._tx_ids = {name: codec.frame_id(name) for name in EMULATOR_SENDS}
        sends: tuple[str, ...] = ("ENC_POS",) if odrive else EMULATOR_SENDS
        self._axis_names = [
            {int(cmd): odrive_frame_name(a.node_id, cmd) for cmd in ODRIVE_SENDS} for a in self.axes
        ]
        for a, names in zip(self.axes, self._axis_names, strict=True):
            for cmd, name in names.items():
                self._tx_ids[name] = od.frame_id(a.node_id, cmd)
        self._names = {fid: name for name, fid in self._tx_ids.items()}
        sends += tuple(name for names in self._axis_names for name in names.values())
        self._e2e_timeout = {
            "DRV1_CMD": em.command_watchdog_s,
            "DRV2_CMD": em.command_watchdog_s,
            "CTRL_HEARTBEAT": em.heartbeat_watchdog_s,
            "ESTOP": em.heartbeat_watchdog_s,
        }
        self._last_valid: dict[str, float] = {}
        self.plan = FaultPlan(scenario.faults, scenario.seed)
        # Drops, corruptions and delays both ways; the delayed frames wait there.
        crc_byte = {name: codec.message(name).crc_byte for name in codec.messages}
        self.fates = FrameFates(self.plan, crc_byte, self.dt)
        self.disturbances = scenario.disturbances
        self.load = 0.0
        status_cycle = codec.cycle_time_s("DRV1_STATUS") or 0.01
        self.status_every = max(1, round(status_cycle / self.dt))
        self._next_status_j = 0
        self._limits = [0, 0]
        self.encoder = EncoderNode(
            scenario.encoder,
            scenario.seed,
            self.period,
            self.dt,
            codec.limits("ENC_POS", "Velocity"),
        )
        self.cpr = self.encoder.cpr
        self._frozen: dict[str, int] = {}
        self.pair = [False, False]
        self.transitions: list[Transition] = []
        self.log_lines: list[tuple[int, str]] = []
        self.sent: dict[str, int] = dict.fromkeys(sends, 0)
        self.ignored = 0
        self.rejections_logged: set[tuple[str, str]] = set()

    # ------------------------------------------------------------ clocks

    @property
    def t(self) -> float:
        """Plant time, s."""
        return self.j * self.dt

    @property
    def released(self) -> bool:
        return self.j_release is not None

    @property
    def scenario_time(self) -> float:
        """Seconds since the release; ``-inf`` before it."""
        if self.j_release is None:
            return -math.inf
        return (self.j - self.j_release) * self.dt

    @property
    def pair_complete(self) -> bool:
        return self.pair[0] and self.pair[1]

    def receives(self, frame_id: int) -> bool:
        """Is ``frame_id`` one the emulator acts on (a command, the heartbeat, ESTOP)?"""
        return frame_id in self._rx_ids or frame_id in self._axis_rx

    # ------------------------------------------------------------ frames in

    def receive(self, frame_id: int, data: bytes | bytearray) -> bool:
        """Handle one received frame at the current plant time.

        Returns True when the frame has a DRVx_CMD ID (a lockstep tick), valid or not;
        with the odrive profile, a Set_Input_Torque ID of either node.
        """
        if self.axes:
            return self._receive_odrive(frame_id, bytes(data))
        name = self._rx_ids.get(frame_id)
        if name is None:
            self.ignored += 1
            return False
        is_pair = False
        if frame_id == self._pair_ids[0]:
            self.pair[0] = is_pair = True
        elif frame_id == self._pair_ids[1]:
            self.pair[1] = is_pair = True
        payload = self.fates.received(name, frame_id, bytes(data), self.scenario_time, self.j)
        if payload is not None:
            self._deliver(name, frame_id, payload)
        return is_pair

    def _receive_odrive(self, frame_id: int, data: bytes) -> bool:
        if frame_id in self._rx_ids:  # CTRL_HEARTBEAT: for the brake (release "running")
            self._deliver("CTRL_HEARTBEAT", frame_id, data)
            if not self.lockstep:
                self._check_release()
            return False
        node, cmd = frame_id >> od.CMD_BITS, frame_id & 0x1F
        index = self._axis_index.get(node) if frame_id <= 0x7FF else None
        if index is None:
            self.ignored += 1
            return False
        self._record_axis(index, self.axes[index].receive(self.t, cmd, data))
        is_pair = cmd == OdriveCmd.SET_INPUT_TORQUE
        if is_pair:
            self.pair[index] = True
        if not self.lockstep:
            self._check_release()
        return is_pair

    def _deliver(self, name: str, frame_id: int, data: bytes) -> None:
        t = self.t
        last = self._last_valid.get(name)
        if last is not None and t - last > self._e2e_timeout[name]:
            # E2E timeout: after a silence the next frame is a first frame again.
            self.receiver.reset(name)
            del self._last_valid[name]
        try:
            _, values = self.receiver.unpack(frame_id, data)
        except FrameError as exc:
            self._rejected(name, exc)
            addressee = self._drive_of.get(name)
            if addressee is not None:  # the drive's E2E burst rule (PROTOCOL)
                self._record(addressee.rejected(t, type(exc).__name__))
            return
        self._last_valid[name] = t
        drive = self._drive_of.get(name)
        if drive is not None:
            torque, mode = values
            self._record(drive.command(t, mode, torque))
        elif name == "CTRL_HEARTBEAT":
            for drive in self.drives:
                self._record(drive.heartbeat(t))
            if values[0] == ControllerState.RUNNING:
                self._release_asked = True
            elif self.released and self._release_asked and self._crossings_at_end is None:
                self._crossings_at_end = (int(self.x[S.CROSS1]), int(self.x[S.CROSS2]))
        else:  # ESTOP
            source, reason = values
            detail = f"from {enum_name(Node, source)}, reason {enum_name(EstopReason, reason)}"
            for drive in self.drives:
                self._record(drive.estop(t, detail))
        if not self.lockstep:
            self._check_release()

    def _rejected(self, name: str, exc: FrameError) -> None:
        reason = type(exc).__name__
        key = (name, reason)
        if key not in self.rejections_logged:
            self.rejections_logged.add(key)
            self.log_lines.append(
                (
                    logging.WARNING,
                    f"t={self.t:.4f} s rejected {exc} (further {reason} of {name}: "
                    "counted in the summary)",
                )
            )

    # ------------------------------------------------------------ time

    def advance_to(self, j_target: int) -> list[Frame]:
        """Realtime: integrate to sub-step ``j_target``, stopping at every timer on the way."""
        out: list[Frame] = []
        self._run_timers(out)
        while self.j < j_target:
            nxt = min(j_target, self._next_timer_j())
            self._integrate(nxt - self.j)
            self.j = nxt
            self._run_timers(out)
        return out

    def step_period(self) -> list[Frame]:
        """Lockstep: the pair is complete; advance one period and return the next frames."""
        self._check_release()
        stepper = self.stepper
        if stepper is not None:
            pol1, pol2 = self.polarity
            drive1, drive2 = self._actuators
            stepper.period(pol1 * drive1.output, pol2 * drive2.output, self.load)
            self._limits[0] |= int(self.x[S.LIMIT1])
            self._limits[1] |= int(self.x[S.LIMIT2])
        self.j += self.n_sub
        self.pair[0] = self.pair[1] = False
        return self.boundary()

    def boundary(self) -> list[Frame]:
        """Frames of the encoder period that starts now; scenario events due now first."""
        s = self.scenario_time
        if self.j_release is not None:
            for line in self.plan.window_changes(s):
                self.log_lines.append((logging.INFO, f"t={self.t:.4f} s {line}"))
            self.load = load_torque(self.scenario, s)
            for index, bit in self.plan.drive_faults_due(s):
                self._record(self.drives[index - 1].inject(self.t, bit))
            if self.plan.has_backlash_growth:
                self.p[P.ALPHA] = self.plan.backlash_half_gap(self.alpha0, s)
        late: list[Frame] = []
        self._run_timers(late)
        out = self._sample(s)
        out.extend(late)
        return out

    def next_send_j(self) -> int:
        """Sub-step at which a delayed frame (or an axis' cyclic frame) is due (realtime wakes)."""
        held = self.fates.next_sent_j()
        nxt = NEVER_J if held is None else held
        for axis in self.axes:
            deadline = axis.next_deadline()
            if deadline != math.inf:
                nxt = min(nxt, max(self.j + 1, math.ceil(deadline / self.dt - 1e-6)))
        return nxt

    def _next_timer_j(self) -> int:
        nxt = NEVER_J
        for timer in self._actuators:
            deadline = timer.next_deadline()
            if deadline != math.inf:
                nxt = min(nxt, math.ceil(deadline / self.dt - 1e-6))
        held = self.fates.next_j()
        if held is not None:
            nxt = min(nxt, held)
        return max(nxt, self.j + 1)

    def _integrate(self, n: int) -> None:
        if n <= 0 or self.j_release is None:
            return
        x = self.x
        pol1, pol2 = self.polarity
        drive1, drive2 = self._actuators
        advance(x, self.p, pol1 * drive1.output, pol2 * drive2.output, self.load, n)
        self._limits[0] |= int(x[S.LIMIT1])
        self._limits[1] |= int(x[S.LIMIT2])

    def _run_timers(self, out: list[Frame]) -> None:
        t = self.t
        for drive in self.drives:
            if drive.next_deadline() <= t + 1e-9:
                self._record(drive.tick(t))
        for index, axis in enumerate(self.axes):
            if axis.next_deadline() <= t + 1e-9:
                self._record_axis(index, axis.tick(t))
                if axis.due(t):
                    pos, vel = self._motor_turns(index)
                    for f in axis.frames(t, pos, vel):
                        frame = self._emit(self._axis_names[index][f.arbitration_id & 0x1F], f.data)
                        if frame is not None:
                            out.append(frame)
        for frame_id, data in self.fates.due_received(self.j):
            self._deliver(self._rx_ids[frame_id], frame_id, data)
        for name, data in self.fates.due_sent(self.j):
            frame = self._emit(name, data)
            if frame is not None:
                out.append(frame)

    def _check_release(self) -> None:
        if self.j_release is not None:
            return
        if self.release_mode == "running":
            if not self._release_asked:
                return
        elif self.axes:
            if not all(axis.closed_loop for axis in self.axes):
                return
        elif not any(drive.armed for drive in self.drives):
            return
        self.j_release = self.j
        if self.lockstep:
            self.stepper = PeriodStepper(
                self.x, self.p, self.period, self.scenario.loop.command_delay_s
            )
        self.load = load_torque(self.scenario, 0.0)
        self.log_lines.append(
            (logging.INFO, f"t={self.t:.4f} s released: the plant runs, scenario time 0")
        )

    def _record(self, transitions: list[Transition]) -> None:
        for tr in transitions:
            if len(self.transitions) < _MAX_TRANSITIONS:
                self.transitions.append(tr)
            level = logging.WARNING if tr.new is DriveState.FAULT else logging.INFO
            self.log_lines.append((level, tr.describe()))
            internal = tr.cause in ("watchdog", "heartbeat", "injected")
            if internal and tr.old is DriveState.ARMED and self.stepper is not None:
                # A timer or internal fault cuts the output now, not after the
                # command delay that models the bus.
                prev1, prev2 = self.stepper.applied
                self.stepper.applied = (0.0, prev2) if tr.drive == "DRV1" else (prev1, 0.0)

    def _record_axis(self, index: int, transitions: list[OdriveTransition]) -> None:
        for tr in transitions:
            if len(self.axis_transitions) < _MAX_TRANSITIONS:
                self.axis_transitions.append(tr)
            latched = tr.cause in self._axis_trips[index]
            if latched:
                self._axis_trips[index][tr.cause] += 1
            self.log_lines.append((logging.WARNING if latched else logging.INFO, tr.describe()))
            cut = tr.cause == "watchdog" and tr.old is AxisState.CLOSED_LOOP_CONTROL
            if cut and self.stepper is not None:
                # As for a native drive's watchdog: the output is cut now, not after
                # the command delay that models the bus.
                prev1, prev2 = self.stepper.applied
                self.stepper.applied = (0.0, prev2) if index == 0 else (prev1, 0.0)

    # ------------------------------------------------------------ frames out

    def _motor_turns(self, index: int) -> tuple[float, float]:
        """Axis ``index``'s rotor angle [turns] and speed [turns/s] in the motor's own sense.

        The plant's motor states are load side with the load's sign: the rotor turns
        ``N`` times as far, and motor 2 is mounted mirrored. A miswired drive sees its
        rotor in its own (wrong) sense, as its status does with the dadhil profile.
        The angle is a motor encoder's with ``encoder.counts_per_rev`` per turn: the
        middle of its count (the speed is not quantized).
        """
        x = self.x
        sign = self.polarity[index] * (1.0 if index == 0 else -1.0) * self.gear / TWO_PI
        theta, omega = (S.THETA_M1, S.OMEGA_M1) if index == 0 else (S.THETA_M2, S.OMEGA_M2)
        turns = sign * float(x[theta])
        cpr = self.cpr
        return (math.floor(turns * cpr) + 0.5) / cpr, sign * float(x[omega])

    def _sample(self, s: float) -> list[Frame]:
        out: list[Frame] = []
        x = self.x
        counts, velocity, status = self.encoder.sample(self.j, float(x[S.THETA]), s, self.plan)
        frame = self._transmit("ENC_POS", s, counts, velocity, int(status))
        if frame is not None:
            out.append(frame)
        if self._estimates_with_encoder:  # drive 2's first: drive 1's starts the cycle
            for index in (1, 0):
                est = self.axes[index].estimates(*self._motor_turns(index))
                name = self._axis_names[index][int(OdriveCmd.GET_ENCODER_ESTIMATES)]
                frame = self._emit(name, est.data)
                if frame is not None:
                    out.append(frame)
        if self.drives and self.j >= self._next_status_j:
            while self._next_status_j <= self.j:
                self._next_status_j += self.status_every
            held = self.j_release is None
            limit = float(self.p[P.LIMIT])
            for i, name in ((0, "DRV1_STATUS"), (1, "DRV2_STATUS")):
                drive = self.drives[i]
                limited = bool(self._limits[i])
                self._limits[i] = 0
                if held:  # against the brake: what is asked, within the clamp; no motion
                    torque = min(max(drive.output, -limit), limit)
                    limited = torque != drive.output
                    omega = 0.0
                else:
                    # A miswired drive sees its own torque and rotor in its own sense.
                    pol = self.polarity[i]
                    torque = pol * float(x[S.TAU1 if i == 0 else S.TAU2])
                    omega = pol * (float(x[S.OMEGA_M1]) if i == 0 else -float(x[S.OMEGA_M2]))
                frame = self._transmit(
                    name,
                    s,
                    int(drive.state),
                    int(drive.status_fault(limited)),
                    torque,
                    self.gear * omega,
                )
                if frame is not None:
                    out.append(frame)
        return out

    def _transmit(self, name: str, s: float, *values: Any) -> Frame | None:
        encoder = self._tx[name]
        if self.plan.counter_frozen(name, s):
            frozen = self._frozen.setdefault(name, (encoder.counter - 1) & 15)
            encoder.reset(frozen)
        elif self._frozen:
            self._frozen.pop(name, None)
        counter = encoder.counter
        data = self.fates.sent(name, encoder.pack(*values), s, self.j)
        frame = None if data is None else self._emit(name, data)
        if frame is not None:
            self._last_packed[name] = (frame, counter)
        return frame

    def withdraw(self, frames: list[Frame]) -> None:
        """Frames emitted but never sent (the shell found their sample stale).

        They are uncounted, and the latest frame of a message gives its alive
        counter back: no receiver saw it, so the next frame steps by one.
        """
        for frame in reversed(frames):
            name = self._names[frame.arbitration_id]
            self.sent[name] -= 1
            last = self._last_packed.get(name)
            if last is not None and last[0] is frame:
                self._tx[name].reset(last[1])
                del self._last_packed[name]

    def _emit(self, name: str, data: bytes) -> Frame | None:
        if self.plan.silent(self.scenario_time):
            self.plan.count_silenced(name)
            return None
        self.sent[name] += 1
        return Frame(self._tx_ids[name], data)

    def name_of(self, arbitration_id: int) -> str:
        """The name a frame of the rig's is counted under (``ENC_POS``, ``Axis1_Heartbeat``)."""
        return self._names[arbitration_id]

    # ------------------------------------------------------------ reporting

    def summary(self) -> RigCounts:
        """Counts of the run so far (frames, rejections, trips, faults, transitions)."""
        stats = self.receiver.stats
        rejected = {
            name: Rejections(s.dlc, s.crc, s.stale, s.counter_jump)
            for name, s in stats.per_message.items()
        }
        return RigCounts(
            plant_time_s=self.t,
            released_at_s=None if self.j_release is None else self.j_release * self.dt,
            sent=dict(self.sent),
            received={name: s.accepted for name, s in stats.per_message.items()},
            rejected=rejected,
            rejected_by_reason=Rejections(stats.dlc, stats.crc, stats.stale, stats.counter_jump),
            ignored_frames=self.ignored,
            watchdog_trips={
                d.name: WatchdogTrips(d.trips.get("TIMEOUT", 0), d.trips.get("HEARTBEAT", 0))
                for d in self.drives
            },
            fault_trips={d.name: dict(d.trips) for d in self.drives},
            drives={d.name: DriveReport(d.state, int(d.faults)) for d in self.drives},
            faults_injected={k: dict(v) for k, v in self.plan.counts.items()},
            transitions=tuple(
                TransitionRecord(
                    tr.t, tr.drive, tr.old, tr.new, int(tr.faults), tr.cause, tr.since_s
                )
                for tr in self.transitions
            ),
            backlash_half_gap_rad=float(self.p[P.ALPHA]),
            # Truth-plant counts a controller cannot see: times each mesh entered its gap,
            # over the controller's run (until its heartbeat left RUNNING), else so far.
            gap_crossings_per_mesh=self._crossings_at_end
            or (int(self.x[S.CROSS1]), int(self.x[S.CROSS2])),
            axes={
                f"DRV{i + 1}": AxisReport(
                    node_id=a.node_id,
                    state=a.axis_state,
                    axis_error=int(a.axis_error),
                    control_mode=a.control_mode,
                    input_mode=a.input_mode,
                    accepted=a.stats.accepted,
                    rejected=dict(a.stats.rejected),
                    ignored=a.stats.ignored,
                    unknown=a.stats.unknown,
                    unsupported=a.stats.unsupported,
                    trips=dict(self._axis_trips[i]),
                )
                for i, a in enumerate(self.axes)
            },
        )
