"""The firmware emulator: ENC, DRV1 and DRV2 nodes and the truth plant, on a CAN bus.

What it is for
    The emulator is the rig when there is no rig. Any CAN client talks to it
    through the DBC: it sends ``ENC_POS`` at the loop rate and ``DRV1_STATUS`` /
    ``DRV2_STATUS`` at their DBC cycle time, and acts on ``DRV1_CMD``,
    ``DRV2_CMD``, ``CTRL_HEARTBEAT`` and ``ESTOP``, like drive firmware would.
    It imports the plant (:mod:`firmware_sim.plant`), the codec and the
    scenario, never the controller.

Structure (functional core, imperative shell)
    :class:`Rig` is the core: plant state, the two drive state machines
    (:mod:`firmware_sim.drive`), the encoder node, the fault plan
    (:mod:`firmware_sim.faults`) and the E2E receiver (a DRVx_CMD frame it
    rejects is also reported to its drive, whose E2E burst rule raises
    PROTOCOL), stepped in plant time with no clock and no bus: it takes
    frames (``receive``) and gives frames (``boundary``, ``advance_to``,
    ``step_period``). :class:`Emulator` is the
    shell: it owns the bus and the clock and runs one of two timing modes.
    What a run reports is typed in :mod:`firmware_sim.summary` (the rig's
    :class:`~firmware_sim.summary.RigCounts` inside the shell's
    :class:`~firmware_sim.summary.EmulatorSummary`); the process plumbing
    (signals, priority, timer slack, bus opening) is :mod:`dadhil.bus.shell`'s,
    shared with the controller node.

Time
    *Plant time* ``t`` starts at 0 with the first ENC_POS frame; boot, the
    watchdogs, ``--duration`` and every log line use it. The plant integrates
    in fixed sub-steps of ``plant.step_s``; an encoder period is a whole number
    of sub-steps. *Scenario time* ``s`` starts at the release (below); load
    steps (``[[disturbance]]``) and injected faults (``[[fault]]``) use it, and
    take effect at the first encoder period at or after their time, as in the
    offline simulation.

Start fixture (release)
    The rig has a brake that holds the pendulum in the scenario's initial
    state (as a real inverted-pendulum rig must while its drives boot and
    arm). While held the plant is not integrated: the encoder reads the
    initial angle, the drives report the torque they are asked for (clamped)
    and no motion. The brake lets go at the *release*:

    * ``release="running"`` (the default): when a valid CTRL_HEARTBEAT says
      RUNNING. This is the controller's announcement that its run starts
      (``dadhil.node.loop`` arms the drives, ramps the preload in against the
      brake, then sends it), so scenario time 0 is its first running cycle;
    * ``release="armed"``: the first instant a drive is ARMED (``odrive``
      profile: the first instant *both* axes are in CLOSED_LOOP_CONTROL, see
      below; its default, since CAN Simple has no controller heartbeat:
      ``running`` still works when the controller sends our CTRL_HEARTBEAT);
    * ``release="start"``: at t = 0; the plant runs through the boot, unpowered.

    The held state is the offline simulation's initial state: preloaded with
    the scenario's bias torque when its drive is dual (``--preload``
    overrides), which is what a controller that ramped its bias in against
    the brake has built up. So from the release on a lockstep run can match
    the offline simulation step for step (with encoder noise only when the
    release is at t = 0, as the noise stream starts with the first sample).

Realtime mode
    Encoder deadlines are ``t0 + k * period`` on the monotonic clock (no
    drift; a send more than a threshold after its deadline counts as late; a
    period the loop missed entirely is skipped and counted, never sent in a
    burst). Between deadlines the loop sleeps in ``select()`` on the bus
    (timer slack lowered to 1 ns on Linux) until ``spin_s`` before the next
    deadline, then polls the bus in a busy loop and sends on time: the hybrid
    wait trades CPU (``spin_s / period``) for jitter. A received frame is
    applied at its arrival time to the sub-step: the plant is integrated with
    the old drive outputs up to the first sub-step at or after the arrival, the
    frame is handled, the integration goes on with the new outputs (so a
    scenario's ``loop.command_delay_s`` plays no part: the delay is the real
    one of the bus and the controller). The arrival time is the frame's
    bus timestamp when the interface gives a plausible one in the
    ``time.time()`` clock (unixcan: the sender's send time; socketcan: the
    kernel's receive time), else the moment the loop read it. Drive timers
    (boot end, watchdogs) split the integration at their exact sub-step too.
    Plant time follows the wall clock; how far the sends lag their deadlines
    is reported.

Lockstep mode (exact, for tests and offline-equal runs)
    The controller is the clock. Nothing is sent before the first frame with
    an ID the emulator receives arrives (the controller's first heartbeat,
    say; foreign IDs on a shared bus do not count): a frame sent before the
    controller listens would be lost and both sides would wait for ever;
    frames read then are handled at t = 0. The emulator sends the frames due
    at plant time ``t_k = k * period`` (ENC_POS(k), status frames at their
    cycle, delayed frames that are due) and then blocks on the bus until it
    has received one frame with the DRV1_CMD ID and one with the DRV2_CMD ID (a *pair*). Every
    frame read meanwhile is handled at plant time ``t_k``, in arrival order;
    reading stops at the frame that completes the pair, so later frames
    belong to the next period. A pair frame counts as the period's tick
    whether or not it passes its E2E check (or is dropped by an injected
    fault): validity is for the drive to judge, and a controller that sends
    corrupt frames must see its drives fault in plant time (PROTOCOL at the
    ``[protocol]`` E2E burst; the command watchdog if the burst rule is set
    out of reach). When the pair is complete the plant advances one period
    with :class:`~firmware_sim.plant.PeriodStepper` (the offline simulation's
    timing, with ``loop.command_delay_s``), ``k`` grows by one, and the cycle
    repeats. Drive timers are evaluated at period boundaries (exact when a
    timer is a whole number of periods, as the defaults are); a drive that
    leaves ARMED by a timer or an injected fault outputs zero from that
    boundary on, not after the command delay. Identical input frames give
    byte-identical output frames, whatever the speed of the machine. A client
    must answer every ENC_POS with both commands (DISABLE while it waits for
    the boot); faults that suppress ENC_POS need a client that answers
    a missing frame after a timeout of its own.

Drive profiles (``profile``)
    ``"dadhil"`` (the default): the drives are DRV1 / DRV2 of the DBC, as
    above. ``"odrive"``: the two drives are ODrive axes speaking CAN Simple
    0.6 (:mod:`dadhil.protocol.odrive`), modelled by
    :class:`firmware_sim.odrive.OdriveAxis`; drive 1 is node
    ``odrive_nodes[0]`` (default 1), drive 2 node ``odrive_nodes[1]``
    (default 2). The load encoder stays the DBC's ENC_POS node at the loop
    rate (with its E2E protection); DRVx_STATUS is not sent, and no DBC
    frame is received (DRVx_CMD, CTRL_HEARTBEAT and the DBC's ESTOP are
    counted as ignored, as is every ID of another node). Frames addressed
    to the two nodes go to their axis: Set_Axis_State, Set_Controller_Mode,
    Set_Input_Torque, Clear_Errors and Estop act; other commands are counted
    by the axis (``unknown``). The torque an axis outputs (:attr:`OdriveAxis.output`,
    N m, motor side, positive pushes its own motor forward, as a DRVx_CMD
    torque) goes through the same clamp, slew limit and lag of the plant as
    a native drive's. Each axis sends its Heartbeat (100 ms) and
    Get_Encoder_Estimates (10 ms: its rotor's angle in turns and speed in
    turns/s, ``N * theta_i / 2 pi`` in the motor's own sense, so mirrored for
    motor 2) on its own grid from t = 0. The position is that of a motor
    encoder with the scenario's ``encoder.counts_per_rev`` per motor turn
    (2^14: the ODrive S1 / Pro on-board encoder), the middle of its count, zero
    where the load is at zero with the rotor centred in its gap; the speed is
    the rotor's, unquantized. With a motor-side angle source
    (``drive.angle_source`` ``motor`` or ``motor1``, docs/design.md §4.8) the
    controller's cycle runs on these estimates: both axes then send them with
    every ENC_POS instead (the loop rate; a rig sets
    ``axis.config.can.encoder_msg_rate_ms`` to the period), after it and
    drive 2's first, so drive 1's, which starts the cycle, finds the same
    sample of drive 2 and of the load encoder. Its watchdog (the scenario's
    ``emulator.command_watchdog_s``, 50 ms) runs in plant time. In lockstep
    a *pair* is one Set_Input_Torque frame for each node, valid or not (a
    NaN torque ticks the clock but never feeds the watchdog), so a client
    answers every ENC_POS with two Set_Input_Torque frames, zero torque
    while an axis is not in closed loop (ignored and counted); the arming
    frames (Set_Controller_Mode TORQUE_CONTROL / PASSTHROUGH, Set_Axis_State
    CLOSED_LOOP_CONTROL) go before the torques of the same period. The
    release: CAN Simple has no controller heartbeat, so ``"armed"`` (the
    profile's default) lets go the first instant both axes are in
    CLOSED_LOOP_CONTROL: a controller arms both (each starts at zero
    torque), then streams its torques. The brake is the rig's fixture, not
    the drives', so it still hears the DBC's CTRL_HEARTBEAT: ``"running"``
    lets go at the RUNNING announcement of dadhil's controller, as with the
    native drives (``dadhil hil --profile odrive``: the same transient). Fault injection
    is limited to what the profile has: frame faults on ENC_POS, bus
    silence, encoder and backlash faults (no ``drive_fault``, no faults on
    DBC drive messages). :func:`check_profile` says what is refused.

Faulty rigs (``miswired``)
    A drive named in ``miswired`` (``--miswire-drive N``) is wired with the
    wrong sign: the plant gets the opposite of the torque that drive applies,
    as with swapped motor phases. The drive itself does not know: its status
    reports its own torque and motor velocity in its own (wrong) sense. This
    is for ``dadhil check``'s sign test; a rig with another backlash gap is a
    scenario file with another ``plant.backlash_half_gap_rad``.

Limits
    One process plays all three nodes; frames are sent in a fixed order (ENC_POS,
    DRV1_STATUS, DRV2_STATUS, then delayed ones) without arbitration. The
    encoder velocity is the difference of positions over a 4 ms window (see
    :class:`Rig`), with its quantization and lag. In realtime mode a frame
    read in the last 60 us before a deadline is applied at the deadline's
    sub-step, and a delayed frame due in the spin window goes out with the
    deadline's frames (at most ``spin_s`` late). Realtime jitter depends on
    the host (a virtual machine's vCPU wake-up latency dominates it); the
    numbers of ``tools/bench_emulator.py`` are for one machine at one time.
"""

from __future__ import annotations

import contextlib
import gc
import heapq
import logging
import math
import os
import queue
import resource
import select
import threading
import time
from array import array
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from dadhil.bus.shell import lower_timer_slack
from dadhil.bus.timing import summary_us
from dadhil.config import FaultConfig, Scenario
from dadhil.errors import ConfigError
from dadhil.protocol import odrive as od
from dadhil.protocol.codec import Codec
from dadhil.protocol.encoder import TWO_PI, quantize
from dadhil.protocol.errors import FrameError
from dadhil.protocol.odrive import AxisState, OdriveCmd
from dadhil.protocol.values import ControllerState, DriveState, EncoderStatus, EstopReason, Node
from firmware_sim.drive import DriveFirmware, DriveTiming, Transition
from firmware_sim.faults import EMULATOR_RECEIVES, EMULATOR_SENDS, FaultPlan
from firmware_sim.odrive import OdriveAxis, OdriveTiming, OdriveTransition
from firmware_sim.plant import (
    P,
    PeriodStepper,
    S,
    advance,
    initial_state,
    plant_params,
)
from firmware_sim.summary import (
    AXIS_TRIP_CAUSES,
    AxisReport,
    DriveReport,
    EmulatorSummary,
    LagStats,
    RealtimeReport,
    Rejections,
    RigCounts,
    TransitionRecord,
    WatchdogTrips,
)

__all__ = [
    "DEFAULT_ODRIVE_NODES",
    "PROFILES",
    "RELEASE_MODES",
    "VELOCITY_WINDOW_S",
    "Emulator",
    "EmulatorSummary",
    "Outgoing",
    "Rig",
    "check_profile",
    "default_preload",
    "default_release",
    "load_torque",
]

log = logging.getLogger("firmware_sim")

RELEASE_MODES = ("running", "armed", "start")
PROFILES = ("dadhil", "odrive")
"""What the two drives speak: the dadhil DBC, or ODrive CAN Simple 0.6."""
DEFAULT_ODRIVE_NODES = (1, 2)
"""CAN Simple node IDs of drive 1 and drive 2 with ``profile="odrive"``."""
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
VELOCITY_WINDOW_S = 0.004
"""Window of the encoder node's velocity estimate (position difference over it)."""

_MAX_TRANSITIONS = 1000  # transitions kept for the summary
_MAX_LAG_SAMPLES = 1 << 24  # about 4.6 h of lags at 1 kHz
_FAR = 1 << 62


def default_preload(scenario: Scenario) -> float:
    """Preload of the held initial state: the offline simulation's (``Scenario.preload_nm``)."""
    return scenario.preload_nm


def load_torque(scenario: Scenario, s: float) -> float:
    """External load torque (load side, N m) at scenario time ``s``."""
    return scenario.load_torque_nm(s)


def default_release(profile: str) -> str:
    """The release of a profile: the RUNNING heartbeat (dadhil), both axes armed (odrive)."""
    return "armed" if profile == "odrive" else "running"


def odrive_frame_name(node_id: int, cmd: OdriveCmd) -> str:
    """Name of an emulated axis' frame in the counts: ``Axis1_Heartbeat`` (node 1)."""
    return f"Axis{node_id}_{od.MESSAGE_NAMES[cmd]}"


def check_profile(
    profile: str,
    *,
    release: str,
    odrive_nodes: tuple[int, ...] = DEFAULT_ODRIVE_NODES,
    faults: tuple[FaultConfig, ...] = (),
    codec: Codec | None = None,
) -> None:
    """Refuse what a drive profile cannot do, with one line naming the option.

    Raises:
        ConfigError: an unknown profile; with ``odrive``: not two distinct node
            IDs 0..63, a node whose 32 IDs hold a message of ``codec``'s DBC, a
            ``drive_fault`` or a frame fault on a message other than ENC_POS.
    """
    if profile not in PROFILES:
        raise ConfigError(f"profile {profile!r}: expected one of {', '.join(PROFILES)}")
    if profile != "odrive":
        return
    nodes = tuple(odrive_nodes)
    if len(nodes) != 2 or nodes[0] == nodes[1]:
        raise ConfigError(f"--odrive-nodes {nodes!r}: expected two distinct node IDs")
    for node in nodes:
        if not 0 <= node <= od.MAX_NODE_ID:
            raise ConfigError(f"--odrive-nodes: node {node} out of range 0..{od.MAX_NODE_ID}")
        if codec is None:
            continue
        lo, hi = od.frame_id(node, 0), od.frame_id(node, 0x1F)
        clash = [name for name in codec.messages if lo <= codec.frame_id(name) <= hi]
        if clash:
            raise ConfigError(
                f"--odrive-nodes: node {node} uses IDs 0x{lo:03X}..0x{hi:03X}, which hold "
                f"{', '.join(clash)} of the DBC"
            )
    for fault in faults:
        if fault.kind == "drive_fault":
            raise ConfigError(
                "fault drive_fault: the odrive profile has no dadhil drive firmware to inject into"
            )
        if fault.message and fault.message != "ENC_POS":
            raise ConfigError(
                f"fault {fault.kind} on {fault.message}: with the odrive profile the emulator "
                "sends and receives no DBC message but ENC_POS"
            )


@dataclass(frozen=True)
class Outgoing:
    """A frame the emulator puts on the bus."""

    frame_id: int
    data: bytes
    name: str


class Rig:
    """The emulated rig in plant time: the functional core of the emulator.

    Two ways to move time, never mixed in one run:

    * realtime: :meth:`advance_to` integrates to a sub-step (splitting at drive
      timers and delayed frames), :meth:`boundary` at each encoder period;
    * lockstep: :meth:`step_period` once the pair is complete (it calls
      :meth:`boundary` itself).

    Received frames go to :meth:`receive` at the current plant time. Frames
    to send come back as lists of :class:`Outgoing`. Log lines collect in
    :attr:`log_lines` (the shell drains them), transitions in
    :attr:`transitions`.

    Encoder node: reading = ``quantize(theta + noise)`` after encoder faults;
    velocity = difference of the readings over :data:`VELOCITY_WINDOW_S`
    (rounded to whole periods, at least one) times the count size, i.e. what
    a real encoder node computes, with its quantization (one count over 4 ms
    is 0.096 rad/s at 2^14 counts/rev) and about 2 ms of lag; it saturates at
    the DBC range and then reports ``VELOCITY_SATURATED``.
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
        self._last_packed: dict[str, tuple[Outgoing, int]] = {}
        self._tx_ids = {name: codec.frame_id(name) for name in EMULATOR_SENDS}
        sends: tuple[str, ...] = ("ENC_POS",) if odrive else EMULATOR_SENDS
        self._axis_names = [
            {int(cmd): odrive_frame_name(a.node_id, cmd) for cmd in ODRIVE_SENDS} for a in self.axes
        ]
        for a, names in zip(self.axes, self._axis_names, strict=True):
            for cmd, name in names.items():
                self._tx_ids[name] = od.frame_id(a.node_id, cmd)
        sends += tuple(name for names in self._axis_names for name in names.values())
        self._crc_byte = {name: codec.message(name).crc_byte for name in codec.messages}
        self._e2e_timeout = {
            "DRV1_CMD": em.command_watchdog_s,
            "DRV2_CMD": em.command_watchdog_s,
            "CTRL_HEARTBEAT": em.heartbeat_watchdog_s,
            "ESTOP": em.heartbeat_watchdog_s,
        }
        self._last_valid: dict[str, float] = {}
        self.plan = FaultPlan(scenario.faults, scenario.seed)
        self.disturbances = scenario.disturbances
        self.load = 0.0
        status_cycle = codec.cycle_time_s("DRV1_STATUS") or 0.01
        self.status_every = max(1, round(status_cycle / self.dt))
        self._next_status_j = 0
        self._limits = [0, 0]
        self.cpr = scenario.encoder.counts_per_rev
        self._count_rad = TWO_PI / self.cpr
        self._vel_lo, self._vel_hi = codec.limits("ENC_POS", "Velocity")
        window = max(1, round(VELOCITY_WINDOW_S / self.period))
        self._enc_hist: deque[tuple[int, int]] = deque(maxlen=window + 1)
        self._noise_sd = scenario.encoder.noise_rad
        # The offline simulation's noise stream: default_rng(seed), one draw per
        # sample from t = 0 (equal to it when the release is at t = 0).
        self._noise = np.random.default_rng(scenario.seed)
        self._frozen: dict[str, int] = {}
        self._outbox: list[tuple[int, int, str, bytes]] = []
        self._inbox: list[tuple[int, int, int, bytes]] = []
        self._seq = 0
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
        payload = self._apply_frame_faults(
            name, bytes(data), self.scenario_time, self._inbox, frame_id
        )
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

    def _apply_frame_faults(
        self, name: str, data: bytes, s: float, queue: list[Any], key: Any
    ) -> bytes | None:
        """Injected drop / corruption / delay of one frame, in either direction.

        Returns the (maybe corrupted) frame to handle now, or None when it was
        dropped or queued on ``queue`` (keyed by ``key``) for its delayed time.
        """
        if not self.plan.has_frame_faults(name):
            return data
        fate = self.plan.frame_fate(name, s)
        if fate.drop:
            return None
        if fate.corrupt:
            data = self._corrupt(name, data)
        steps = round(fate.delay_s / self.dt)
        if steps > 0:
            self._seq += 1
            heapq.heappush(queue, (self.j + steps, self._seq, key, data))
            return None
        return data

    def _corrupt(self, name: str, data: bytes) -> bytes:
        index = self._crc_byte[name]
        if index >= len(data):
            return data
        spoiled = bytearray(data)
        spoiled[index] ^= 0xFF
        return bytes(spoiled)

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
            detail = f"from {_enum_name(Node, source)}, reason {_enum_name(EstopReason, reason)}"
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

    def advance_to(self, j_target: int) -> list[Outgoing]:
        """Realtime: integrate to sub-step ``j_target``, stopping at every timer on the way."""
        out: list[Outgoing] = []
        self._run_timers(out)
        while self.j < j_target:
            nxt = min(j_target, self._next_timer_j())
            self._integrate(nxt - self.j)
            self.j = nxt
            self._run_timers(out)
        return out

    def step_period(self) -> list[Outgoing]:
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

    def boundary(self) -> list[Outgoing]:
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
        late: list[Outgoing] = []
        self._run_timers(late)
        out = self._sample(s)
        out.extend(late)
        return out

    def next_send_j(self) -> int:
        """Sub-step at which a delayed frame (or an axis' cyclic frame) is due (realtime wakes)."""
        nxt = self._outbox[0][0] if self._outbox else _FAR
        for axis in self.axes:
            deadline = axis.next_deadline()
            if deadline != math.inf:
                nxt = min(nxt, max(self.j + 1, math.ceil(deadline / self.dt - 1e-6)))
        return nxt

    def _next_timer_j(self) -> int:
        nxt = _FAR
        for timer in self._actuators:
            deadline = timer.next_deadline()
            if deadline != math.inf:
                nxt = min(nxt, math.ceil(deadline / self.dt - 1e-6))
        if self._inbox:
            nxt = min(nxt, self._inbox[0][0])
        if self._outbox:
            nxt = min(nxt, self._outbox[0][0])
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

    def _run_timers(self, out: list[Outgoing]) -> None:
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
        while self._inbox and self._inbox[0][0] <= self.j:
            _, _, frame_id, data = heapq.heappop(self._inbox)
            self._deliver(self._rx_ids[frame_id], frame_id, data)
        while self._outbox and self._outbox[0][0] <= self.j:
            _, _, name, data = heapq.heappop(self._outbox)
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

    def _sample(self, s: float) -> list[Outgoing]:
        out: list[Outgoing] = []
        x = self.x
        theta = float(x[S.THETA])
        if self._noise_sd > 0:
            theta += float(self._noise.normal(0.0, self._noise_sd))
        counts = quantize(self.plan.encoder_reading(theta, s), self.cpr)
        hist = self._enc_hist
        hist.append((self.j, counts))
        j0, c0 = hist[0]
        velocity = 0.0
        if j0 != self.j:
            velocity = (counts - c0) * self._count_rad / ((self.j - j0) * self.dt)
        status = EncoderStatus.OK
        if not self._vel_lo <= velocity <= self._vel_hi:
            status = EncoderStatus.VELOCITY_SATURATED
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

    def _transmit(self, name: str, s: float, *values: Any) -> Outgoing | None:
        encoder = self._tx[name]
        if self.plan.counter_frozen(name, s):
            frozen = self._frozen.setdefault(name, (encoder.counter - 1) & 15)
            encoder.reset(frozen)
        elif self._frozen:
            self._frozen.pop(name, None)
        counter = encoder.counter
        data = self._apply_frame_faults(name, encoder.pack(*values), s, self._outbox, name)
        frame = None if data is None else self._emit(name, data)
        if frame is not None:
            self._last_packed[name] = (frame, counter)
        return frame

    def withdraw(self, frames: list[Outgoing]) -> None:
        """Frames emitted but never sent (the shell found their sample stale).

        They are uncounted, and the latest frame of a message gives its alive
        counter back: no receiver saw it, so the next frame steps by one.
        """
        for frame in reversed(frames):
            self.sent[frame.name] -= 1
            last = self._last_packed.get(frame.name)
            if last is not None and last[0] is frame:
                self._tx[frame.name].reset(last[1])
                del self._last_packed[frame.name]

    def _emit(self, name: str, data: bytes) -> Outgoing | None:
        if self.plan.silent(self.scenario_time):
            self.plan.count_silenced(name)
            return None
        self.sent[name] += 1
        return Outgoing(self._tx_ids[name], data, name)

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


def _enum_name(enum_cls: Any, value: int) -> str:
    try:
        return str(enum_cls(value).name)
    except ValueError:
        return str(value)


# ---------------------------------------------------------------- the shell


class _FrameSource:
    """Frames from the bus with microsecond waits, woken early by a signal.

    With ``bus.fileno()`` (unixcan, socketcan, ...) it waits in ``select()`` on
    the bus and on the signal wake-up pipe; without one, a reader thread feeds
    a queue (waits then poll the stop flag every 100 ms).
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
        self._queue: queue.Queue[can.Message] | None = None
        self._pending: can.Message | None = None
        self._closed = False
        if fd < 0:
            self._queue = queue.Queue()
            self._thread = threading.Thread(target=self._reader, name="can-reader", daemon=True)
            self._thread.start()

    def _reader(self) -> None:
        assert self._queue is not None
        while not self._closed:
            try:
                msg = self._bus.recv(0.1)
            except can.CanError:
                if self._closed:
                    return
                continue
            if msg is not None:
                self._queue.put(msg)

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

    def poll(self) -> can.Message | None:
        """The next frame if one is waiting, else None (never blocks)."""
        if self._queue is None:
            return self._bus.recv(0)
        if self._pending is not None:
            msg, self._pending = self._pending, None
            return msg
        try:
            return self._queue.get_nowait()
        except queue.Empty:
            return None

    def close(self) -> None:
        self._closed = True


class Emulator:
    """The imperative shell: one bus, one clock, one :class:`Rig`.

    Args:
        scenario: the experiment (plant, drives, encoder, loop, emulator, faults).
        codec: the checked CAN database.
        bus: an open python-can bus (the caller shuts it down).
        timing: ``"realtime"`` or ``"lockstep"``.
        duration_s: stop after this much plant time (None: until :meth:`stop`).
        release: start fixture, see the module docstring (None: the profile's default).
        preload_nm: preload of the held initial state (None: the scenario's).
        spin_s: realtime hybrid wait: busy-poll this long before each deadline.
        send_timeout_s: how long a send may block on a full receiver
            (None: realtime 0, a CAN sender never waits for a slow reader;
            lockstep 5 s, a lockstep run must not lose frames).
        wake_fd: read end of the signal wake-up pipe (-1: none).
        miswired: drives (1, 2) wired with the wrong sign.
        profile, odrive_nodes: what the drives speak, see the module docstring.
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
        self.duration_j = _FAR if duration_s is None else round(duration_s / self.rig.dt)
        self.spin_s = max(0.0, spin_s)
        if send_timeout_s is None:
            send_timeout_s = 0.0 if timing == "realtime" else 5.0
        self.send_timeout_s = send_timeout_s
        self.source = _FrameSource(bus, wake_fd)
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

    def stop(self, reason: str = "stopped") -> None:
        """Ask the loop to finish at the next opportunity (safe from a signal handler)."""
        self.stop_reason = self.stop_reason or reason
        self._stop = True

    # ------------------------------------------------------------ I/O helpers

    def _send(self, frames: list[Outgoing]) -> None:
        if frames:
            self._send_messages(self._messages(frames))

    @staticmethod
    def _messages(frames: list[Outgoing]) -> list[tuple[Outgoing, can.Message]]:
        return [
            (f, can.Message(arbitration_id=f.frame_id, data=f.data, is_extended_id=False))
            for f in frames
        ]

    def _send_messages(self, messages: list[tuple[Outgoing, can.Message]]) -> None:
        bus = self.bus
        timeout = self.send_timeout_s
        for frame, msg in messages:
            try:
                bus.send(msg, timeout=timeout)
            except can.CanError as exc:
                self.send_errors[frame.name] = self.send_errors.get(frame.name, 0) + 1
                if frame.name not in self._send_error_logged:
                    self._send_error_logged.add(frame.name)
                    log.warning(
                        "t=%.4f s send of %s failed: %s (further failures counted)",
                        self.rig.t,
                        frame.name,
                        exc,
                    )

    def _flush_log(self) -> None:
        lines = self.rig.log_lines
        if lines:
            for level, text in lines:
                log.log(level, "%s", text)
            lines.clear()

    @staticmethod
    def _usable(msg: can.Message) -> bool:
        return not (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id)

    # ------------------------------------------------------------ runs

    def run(self) -> EmulatorSummary:
        """Run until the duration is reached or :meth:`stop` is called; return the summary."""
        warm = self.rig.x.copy()
        advance(warm, self.rig.p, 0.0, 0.0, 0.0, 1)  # compile or load numba's cache now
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
            msg = source.poll()
            if msg is None:
                source.wait(None)
                continue
            if usable(msg):
                rig.receive(msg.arbitration_id, msg.data)
                if done is None and rig.receives(msg.arbitration_id):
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
                msg = source.poll()
                if msg is None:
                    return
                now = monotonic()
                arrival = now
                stamp = msg.timestamp
                if stamp:
                    on_wire = stamp - (time.time() - now)
                    if now - 0.05 <= on_wire <= now + 1e-3:
                        arrival = on_wire
                # It acts from the first sub-step boundary at or after its arrival.
                j_arrival = min(max(math.ceil((arrival - t0) / dt - 1e-6), rig.j), limit_j)
                self._send(rig.advance_to(j_arrival))
                if self._usable(msg):
                    rig.receive(msg.arbitration_id, msg.data)

        while not self._stop:
            if rig.j >= self.duration_j:
                self.stop("duration reached")
                break
            k += 1
            deadline = t0 + k * period
            boundary_j = k * n_sub
            wake = deadline - spin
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
            messages = self._messages(rig.boundary())
            while (now := monotonic()) < deadline:
                pass
            if now - deadline >= period:
                # The host stalled us between the sample and its send: the plant has
                # moved on, and sent now the sample would carry a bus time a stall
                # later than its state (a reading the controller could only call a
                # jump). It is withdrawn, never sent: the period counts as skipped.
                rig.withdraw([frame for frame, _ in messages])
                self.skipped_periods += 1
            else:
                self._send_messages(messages)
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
        )


def _cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime
