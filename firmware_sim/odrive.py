"""One ODrive axis (firmware 0.6.x, CAN Simple) as a pure model stepped with plant time.

What it is for
    The ``odrive`` drive profile of the emulator: an :class:`OdriveAxis` decides
    what an ODrive axis does with the CAN Simple frames a controller sends and
    with the passing of time, in the shape of :class:`firmware_sim.drive.DriveFirmware`:
    no clock, no bus; every method takes the plant time ``t`` in seconds and
    returns what happened (state changes as :class:`OdriveTransition`, frames
    as :class:`Frame`). The bytes come from :mod:`dadhil.protocol.odrive`.

Behaviour (a torque-mode subset of the firmware, simplified where noted)
    * After power-up (t = 0) the axis is ``IDLE`` with no error, control mode
      ``POSITION_CONTROL`` and input mode ``PASSTHROUGH`` (the firmware's
      defaults; no boot delay, no calibration modelled).
    * Set_Controller_Mode stores both modes. Changing away from
      ``TORQUE_CONTROL`` / ``PASSTHROUGH`` while in closed loop disarms with
      ``BAD_CONFIG`` (simplification: the firmware would switch loops, but
      this model only has a torque loop).
    * Set_Axis_State ``CLOSED_LOOP_CONTROL`` arms only with the modes
      ``TORQUE_CONTROL`` / ``PASSTHROUGH`` and no error latched. Otherwise the
      axis stays ``IDLE`` and ``Procedure_Result`` becomes ``DISARMED``; a mode
      mismatch also latches ``BAD_CONFIG`` (simplification: the firmware would
      arm in the other modes). Arming sets the torque to zero and feeds the
      watchdog. ``IDLE`` disarms. Every other state (the calibrations, homing,
      ...) is not modelled: the request is counted in
      :attr:`OdriveStats.unsupported` and changes nothing.
    * Set_Input_Torque sets the torque and feeds the watchdog while in closed
      loop; in ``IDLE`` it is ignored (counted), so a torque sent before arming
      is never applied.
    * Estop latches ``ESTOP_REQUESTED`` and disarms, in any state. It is obeyed
      whatever its length: a stop request is never discarded for its shape.
    * Clear_Errors clears every latched bit and resets ``Procedure_Result``;
      the axis stays in its state (``IDLE`` after a trip), so it has to be
      armed again.
    * Watchdog: in closed loop, no valid Set_Input_Torque for
      ``watchdog_timeout_s`` latches ``WATCHDOG_TIMER_EXPIRED`` and disarms.
      The firmware 0.5.x source (``can_simple.cpp``) feeds it on any frame
      addressed to the axis; here only a valid Set_Input_Torque (and arming)
      does, the stricter reading that suits a torque stream.
    * Output torque (:attr:`OdriveAxis.output`) is the last set point while in
      ``CLOSED_LOOP_CONTROL``, zero otherwise.
    * Cyclic frames: Heartbeat every ``heartbeat_rate_s`` and
      Get_Encoder_Estimates every ``encoder_rate_s``, the first at t = 0, on a
      fixed grid (a late call sends one frame, not a burst, and keeps the grid).
      A rate of 0 disables the message, as ``*_msg_rate_ms = 0`` does;
      :meth:`OdriveAxis.estimates` builds the estimates off the grid (the rig
      then samples them with its load encoder, at the loop rate).
    * Garbage (a wrong length, NaN torque, a value outside its table) is
      counted in :attr:`OdriveAxis.stats` by reason and changes nothing, and
      does not feed the watchdog. Commands this model does not know are counted
      as ``unknown``. Nothing a frame carries raises.

Defaults (:class:`OdriveTiming`)
    Heartbeat 100 ms and encoder estimates 10 ms are the firmware defaults
    (``axis.config.can.heartbeat_msg_rate_ms`` / ``encoder_msg_rate_ms``; 0.5.x
    source ``axis.hpp``, and the GenMsgCycleTime of dbc/odrive-cansimple.dbc).
    The firmware ships with the watchdog *off* (``enable_watchdog = false``,
    ``watchdog_timeout = 0``); this model turns it on with 50 ms, the command
    watchdog of dadhil's own drive (:class:`firmware_sim.drive.DriveTiming`),
    because a HIL rig whose drive keeps its last torque after the controller
    died is the failure the emulator exists to show. ``enable_watchdog=False``
    gives the factory behaviour.

Time
    As in :mod:`firmware_sim.drive`: each method first runs the watchdog up to
    ``t`` (:meth:`OdriveAxis.tick`), so a timeout that expires at the instant a
    frame arrives wins; deadlines compare with a 1 ns tolerance; a trip is dated
    at its deadline; times must not go backwards.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from dadhil.protocol import odrive as od
from dadhil.protocol.errors import FrameError, UnknownIdError
from dadhil.protocol.frame import Frame
from dadhil.protocol.odrive import AxisError, AxisState, ControlMode, InputMode, OdriveCmd

__all__ = [
    "TIME_TOLERANCE_S",
    "Frame",
    "OdriveAxis",
    "OdriveStats",
    "OdriveTiming",
    "OdriveTransition",
]

TIME_TOLERANCE_S = 1e-9
"""Slack on timer comparisons: plant time is a float sum of sub-steps."""

_TORQUE_MODES = (ControlMode.TORQUE_CONTROL, InputMode.PASSTHROUGH)


@dataclass(frozen=True)
class OdriveTiming:
    """Timers of one axis in seconds of plant time (see the module docstring for the defaults)."""

    watchdog_timeout_s: float = 0.05
    enable_watchdog: bool = True
    heartbeat_rate_s: float = 0.1
    encoder_rate_s: float = 0.01

    def __post_init__(self) -> None:
        for name in ("watchdog_timeout_s", "heartbeat_rate_s", "encoder_rate_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"OdriveTiming.{name} must be finite and >= 0, got {value!r}")
        if self.enable_watchdog and self.watchdog_timeout_s <= 0:
            raise ValueError("OdriveTiming.watchdog_timeout_s must be > 0 when enabled")


@dataclass(frozen=True)
class OdriveTransition:
    """Something that happened to the axis: a state change, or a bit latched in place.

    ``cause`` is one of ``arm``, ``idle``, ``refused``, ``mode``, ``watchdog``,
    ``estop``; ``old == new`` when only ``axis_error`` changed (or an arm request
    was refused). ``since_s`` is, for the watchdog, the time since its last feed.
    """

    t: float
    node_id: int
    old: AxisState
    new: AxisState
    axis_error: AxisError
    cause: str
    detail: str = ""
    since_s: float | None = None

    def describe(self) -> str:
        text = f"t={self.t:.4f} s odrive{self.node_id}: {self.old.name} -> {self.new.name}"
        if self.axis_error:
            text += f" ({self.axis_error!r})"
        text += f" [{self.cause}]"
        return f"{text} {self.detail}" if self.detail else text


@dataclass
class OdriveStats:
    """What the axis received, counted (never raised).

    ``rejected`` maps a :class:`~dadhil.protocol.errors.FrameError` class name
    (``DlcError``, ``SignalValueError``) to its count; ``ignored`` counts valid
    frames that had no effect in the current state (torque while ``IDLE``).
    """

    accepted: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    unknown: int = 0
    unsupported: int = 0
    ignored: int = 0
    other_node: int = 0

    @property
    def garbage(self) -> int:
        return sum(self.rejected.values())


class OdriveAxis:
    """One ODrive axis, stepped with plant time (see the module docstring).

    Attributes:
        node_id: CAN Simple node ID (0..63).
        axis_state: current :class:`AxisState` (``IDLE`` or ``CLOSED_LOOP_CONTROL``).
        control_mode, input_mode: the controller modes last set.
        input_torque: last accepted torque set point [N m] (0 outside closed loop).
        axis_error: latched :class:`AxisError` bits.
        procedure_result: what the heartbeat reports as ``Procedure_Result``.
        stats: counts of what was received.
    """

    def __init__(self, node_id: int, timing: OdriveTiming | None = None) -> None:
        od.frame_id(node_id, 0)  # range check, ProtocolError
        self.node_id = node_id
        self.timing = OdriveTiming() if timing is None else timing
        self.axis_state = AxisState.IDLE
        self.control_mode = ControlMode.POSITION_CONTROL
        self.input_mode = InputMode.PASSTHROUGH
        self.input_torque = 0.0
        self.axis_error = AxisError.NONE
        self.procedure_result = od.ProcedureResult.SUCCESS
        self.stats = OdriveStats()
        self._t = 0.0
        self._last_feed = -math.inf
        self._rate = {
            OdriveCmd.HEARTBEAT: self.timing.heartbeat_rate_s,
            OdriveCmd.GET_ENCODER_ESTIMATES: self.timing.encoder_rate_s,
        }
        # Index of the next slot of each cyclic message on its grid k * rate:
        # products, not a running sum, so the grid does not drift.
        self._slot = dict.fromkeys(self._rate, 0)

    # ------------------------------------------------------------ outputs

    @property
    def closed_loop(self) -> bool:
        return self.axis_state is AxisState.CLOSED_LOOP_CONTROL

    @property
    def output(self) -> float:
        """Torque handed to the power stage [N m]: zero unless in closed loop."""
        return self.input_torque if self.closed_loop else 0.0

    def next_deadline(self) -> float:
        """Plant time of the next event: a watchdog trip or a cyclic frame (``inf`` if none)."""
        return min(self._watchdog_due(), *(self._next(cmd) for cmd in self._rate))

    def due(self, t: float) -> tuple[OdriveCmd, ...]:
        """The cyclic messages due at plant time ``t`` (nothing is consumed)."""
        return tuple(cmd for cmd in self._rate if t >= self._next(cmd) - TIME_TOLERANCE_S)

    def frames(self, t: float, pos_turns: float, vel_turns_s: float) -> list[Frame]:
        """The cyclic frames due at ``t``, built and marked sent.

        ``pos_turns`` / ``vel_turns_s`` are the motor's position [turns] and
        velocity [turns/s] for the encoder estimates (as the encoder sees them;
        quantisation is the caller's). Runs :meth:`tick` first, so a heartbeat
        sent at a watchdog deadline already reports the trip.
        """
        self.tick(t)
        out: list[Frame] = []
        for cmd in self.due(t):
            if cmd is OdriveCmd.HEARTBEAT:
                data = od.heartbeat(
                    self.axis_error,
                    self.axis_state,
                    self.procedure_result,
                    # No trajectories in torque mode: the firmware's flag starts true.
                    trajectory_done=True,
                )
            else:
                data = od.encoder_estimates(pos_turns, vel_turns_s)
            out.append(Frame(od.frame_id(self.node_id, cmd), data))
            # Keep the grid: skip the slots missed by a late call, send once.
            self._slot[cmd] = math.floor((t + TIME_TOLERANCE_S) / self._rate[cmd]) + 1
        return out

    def estimates(self, pos_turns: float, vel_turns_s: float) -> Frame:
        """Get_Encoder_Estimates now, off the cyclic grid (``encoder_rate_s = 0`` then).

        For a rig that samples the motor encoders with its load encoder, every
        period: a controller whose angle source is the motors (the firmware's
        ``encoder_msg_rate_ms`` set to the loop period).
        """
        fid = od.frame_id(self.node_id, OdriveCmd.GET_ENCODER_ESTIMATES)
        return Frame(fid, od.encoder_estimates(pos_turns, vel_turns_s))

    # ------------------------------------------------------------ inputs

    def tick(self, t: float) -> list[OdriveTransition]:
        """Run the watchdog up to plant time ``t``; return what happened."""
        if t < self._t - TIME_TOLERANCE_S:
            raise ValueError(f"odrive{self.node_id}: time went backwards ({t} < {self._t})")
        self._t = max(t, self._t)
        due = self._watchdog_due()
        if t < due - TIME_TOLERANCE_S:
            return []
        since = due - self._last_feed
        detail = f"no Set_Input_Torque for {since:.4f} s"
        return [self._trip(due, AxisError.WATCHDOG_TIMER_EXPIRED, "watchdog", detail, since)]

    def receive_frame(self, t: float, arbitration_id: int, data: bytes) -> list[OdriveTransition]:
        """A frame from the bus: handled if it is addressed to this node, else counted."""
        try:
            node, cmd = od.split_id(arbitration_id)
        except UnknownIdError:
            self._reject("UnknownIdError")
            return self.tick(t)
        if node != self.node_id:
            self.stats.other_node += 1
            return self.tick(t)
        return self.receive(t, cmd, data)

    def receive(self, t: float, cmd: int, data: bytes) -> list[OdriveTransition]:
        """A frame with command ID ``cmd`` for this node arrived at plant time ``t``."""
        out = self.tick(t)
        arbitration_id = (self.node_id << od.CMD_BITS) | (cmd & 0x1F)
        try:
            if cmd == OdriveCmd.ESTOP:
                self.stats.accepted += 1
                out.append(self._trip(t, AxisError.ESTOP_REQUESTED, "estop", "Estop frame"))
            elif cmd == OdriveCmd.SET_INPUT_TORQUE:
                self._torque(t, od.parse_set_input_torque(data, arbitration_id))
            elif cmd == OdriveCmd.SET_AXIS_STATE:
                out.extend(self._request(t, od.parse_set_axis_state(data, arbitration_id)))
            elif cmd == OdriveCmd.SET_CONTROLLER_MODE:
                modes = od.parse_set_controller_mode(data, arbitration_id)
                out.extend(self._modes(t, modes))
            elif cmd == OdriveCmd.CLEAR_ERRORS:
                od.parse_clear_errors(data, arbitration_id)
                self.stats.accepted += 1
                self.axis_error = AxisError.NONE
                self.procedure_result = od.ProcedureResult.SUCCESS
            else:
                # Heartbeat / estimates from another sender, or a command not modelled.
                self.stats.unknown += 1
        except FrameError as exc:
            self._reject(type(exc).__name__)
        return out

    # ------------------------------------------------------------ internals

    def _next(self, cmd: OdriveCmd) -> float:
        rate = self._rate[cmd]
        return self._slot[cmd] * rate if rate > 0 else math.inf

    def _watchdog_due(self) -> float:
        if not (self.timing.enable_watchdog and self.closed_loop):
            return math.inf
        return self._last_feed + self.timing.watchdog_timeout_s

    def _reject(self, reason: str) -> None:
        self.stats.rejected[reason] = self.stats.rejected.get(reason, 0) + 1

    def _torque(self, t: float, torque: float) -> None:
        if not self.closed_loop:
            self.stats.ignored += 1
            return
        self.stats.accepted += 1
        self.input_torque = torque
        self._last_feed = t

    def _request(self, t: float, state: AxisState) -> list[OdriveTransition]:
        if state is AxisState.IDLE:
            self.stats.accepted += 1
            if not self.closed_loop:
                return []
            return [self._move(t, AxisState.IDLE, "idle", "Set_Axis_State IDLE")]
        if state is not AxisState.CLOSED_LOOP_CONTROL:
            self.stats.unsupported += 1
            return []
        self.stats.accepted += 1
        if self.closed_loop:
            return []
        if (self.control_mode, self.input_mode) != _TORQUE_MODES:
            self.procedure_result = od.ProcedureResult.DISARMED
            detail = f"modes {self.control_mode.name}/{self.input_mode.name}, torque loop only"
            return [self._trip(t, AxisError.BAD_CONFIG, "refused", detail)]
        if self.axis_error:
            self.procedure_result = od.ProcedureResult.DISARMED
            detail = f"errors latched: {self.axis_error!r}"
            return [self._move(t, AxisState.IDLE, "refused", detail)]
        self.procedure_result = od.ProcedureResult.SUCCESS
        self._last_feed = t
        return [self._move(t, AxisState.CLOSED_LOOP_CONTROL, "arm")]

    def _modes(self, t: float, modes: od.ControllerMode) -> list[OdriveTransition]:
        self.stats.accepted += 1
        self.control_mode, self.input_mode = modes
        if self.closed_loop and tuple(modes) != _TORQUE_MODES:
            detail = f"modes {self.control_mode.name}/{self.input_mode.name} in closed loop"
            return [self._trip(t, AxisError.BAD_CONFIG, "mode", detail)]
        return []

    def _move(
        self, t: float, new: AxisState, cause: str, detail: str = "", since: float | None = None
    ) -> OdriveTransition:
        old = self.axis_state
        self.axis_state = new
        # Entering or leaving closed loop starts from zero torque.
        if new is not old:
            self.input_torque = 0.0
        return OdriveTransition(t, self.node_id, old, new, self.axis_error, cause, detail, since)

    def _trip(
        self, t: float, bit: AxisError, cause: str, detail: str, since: float | None = None
    ) -> OdriveTransition:
        """Latch ``bit`` and disarm (to IDLE); in IDLE only the bit changes."""
        self.axis_error |= bit
        return self._move(t, AxisState.IDLE, cause, detail, since)
