"""``dadhil check``: the preflight a person runs before the first closed-loop run on a rig.

What it is for
    A new rig (or the emulator playing a faulty one) is checked in two parts,
    each item judged PASS / WARN / FAIL with one line that says what to fix:

    * **passive** (always; sends nothing at all): listen ``--listen-s`` seconds
      and report which nodes were heard, each message's rate against its DBC
      cycle time, the E2E health (rejections by reason, the codec's
      :class:`~dadhil.protocol.codec.Receiver`), the drives' states and fault
      bits, the encoder's mean angle and noise, the bus load, and whether
      another controller is on the bus (a FAIL: two controllers must never
      command the same drives);
    * **jog** (``--jog --torque-limit NM --envelope-rad RAD``): act as the
      controller for a few seconds, as ``dadhil.node.supervisor`` does
      (heartbeats, INIT then READY arming, RUNNING releases the emulator's
      brake), and measure the drive signs, the backlash gap and the preload.

Drive profiles (``--profile``, default the scenario's ``[drive] profile``; docs/design.md §4.7)
    ``dadhil``: the drives are DRV1 / DRV2 of the DBC (DRVn_CMD, DRVn_STATUS,
    E2E). ``odrive``: two ODrive axes speaking CAN Simple 0.6 at
    ``drive.odrive_node1`` / ``odrive_node2`` (:mod:`dadhil.protocol.odrive`);
    the load encoder stays the DBC's ENC_POS node (E2E protected) in both, and
    the CTRL_HEARTBEAT and ESTOP are the DBC's in both. For ``odrive`` the
    passive part reports each axis's Heartbeat rate against the firmware
    default (:data:`~dadhil.protocol.odrive.HEARTBEAT_CYCLE_S`), whether its
    encoder estimates are heard (informative: the jog reads ENC_POS; with a
    motor-side ``drive.angle_source`` they must come every loop period), its
    state (IDLE is ready; CLOSED_LOOP_CONTROL with no controller of ours or a
    latched axis error is a FAIL naming the :class:`~dadhil.protocol.odrive.AxisError`
    flags and the operator's Clear_Errors), and any Set_Input_Torque,
    Set_Axis_State or Set_Controller_Mode frame for our nodes as another
    controller; the E2E item covers the DBC's frames only. The jog is the same
    procedure: :class:`_Jog` speaks torques and reads a DriveState per drive,
    and a :class:`DriveLink` per profile puts them on the bus as the supervisor
    does (:class:`OdriveLink`: Set_Input_Torque to both nodes every cycle, which
    feeds the axes' watchdog; a drive that gets a torque is armed with
    Set_Controller_Mode TORQUE_CONTROL / PASSTHROUGH then Set_Axis_State
    CLOSED_LOOP_CONTROL, a disabled one is asked IDLE, each asked again with the
    heartbeat until its Heartbeat reports it; Heartbeat -> DriveState as in
    :func:`drive_state_of`). The end of the jog asks IDLE of both until the
    Heartbeats say so (at most 3 Heartbeat periods), then sends the DBC's ESTOP
    and each axis's Estop if one is still in CLOSED_LOOP_CONTROL (that latches
    ESTOP_REQUESTED: the operator clears it).

Jog procedure (docs/design.md §2 for the plant, §4 for the protocol)
    The pendulum is unstable under gravity (inverted) and the drives are
    torque sources, so nothing stands still on its own once the brake lets go.
    Every step watches the load encoder: an angle more than ``--envelope-rad``
    from the start angle stops the jog at once (both drives DISABLE, then
    ESTOP if a drive still says ARMED), and so does a drive FAULT or Ctrl-C.

    1. *Sign of drive 1*: drive 2 DISABLEd, drive 1 ramps to +``jog`` (the
       torque limit) in 30 ms and holds it until the load has moved a fifth of the
       envelope (or 0.6 s). The jog torque is required to be at least twice the
       gravity torque at the envelope's edge (checked before anything is sent),
       so the direction of travel is the drive's sign and not gravity's.
    2. *Hold*: drive 1 alone, with the sign just measured, holds the start
       angle with a PD law (natural frequency 15 rad/s on the scenario's
       inertia). Gravity presses its mesh to one side, so the hold does not
       cross the gap.
    3. *Sign of drive 2*: while drive 1 holds, drive 2 pushes +``jog``/2 for
       0.3 s; the hold gives way by ``N tau / Kp``, positive for a drive that
       pushes the load positive. Drive 2 must push it negative (mirrored).
    4. *Gap* (both signs right), three times, median: from a dual-drive hold
       (step 5's allocation at the bias), drive 2 is DISABLEd and drive 1 steps
       to -``jog``. Its rotor leaves its positive flank, crosses the whole gap
       2 alpha in free flight (relative acceleration a_r = N tau / J_m'), hits
       the negative flank and drags the load along. The load encoder sees free
       fall under gravity (plus the hold's residual motion, a line fitted to its
       last 30 ms) until the hit and the pair accelerating after it; the flight
       time t_f is fitted to the measured excess over that (a one-parameter
       least-squares fit of :func:`excess_model`, with the hit's restitution
       from the mesh stiffness and damping), and alpha = a_r t_f^2 / 4. It uses
       the scenario's rotor and load inertias: it measures alpha J_m', not alpha.
       The step ends 10 mrad beyond free fall, well inside the envelope.
    5. *Preload* (a proxy): under a dual-drive hold (tau_1 = b + max(u, 0),
       tau_2 = b + max(-u, 0), as the controller allocates), the preload b is
       halved from ``controller.bias_nm`` down to bias/8, and the smallest b
       at which the load stays still (encoder std below 3 counts over the last
       0.3 s of 0.8 s: no chatter across the gap) is reported. The configured
       bias must hold; the smallest holding preload is what the rig needs at
       rest, not under the run's accelerations (the emulator holds at any b > 0).

    The drives are DISABLEd (ODrive: IDLE) at the end, also on Ctrl-C and on any
    error. "DISABLE" above is IDLE for an ODrive axis, and a drive's FAULT an
    axis error.

Accuracy (the emulator, ``paper``, 0.05 N m, envelope 0.2 rad, 2-core VM)
    Signs: travel of +40 to +45 mrad (drive 1) and -24 to -31 mrad (drive 2),
    against a threshold of 1 % of the envelope, with either profile. Gap (the
    median of three steps; 5 native and 6 ODrive runs, load average 2-4): -12 %
    to +28 % on a correct rig, +80 % to +98 % with twice the configured gap (3
    runs), hence :data:`GAP_TOLERANCE` = 50 %. The jog takes about 6 s.

Structure
    The judgements are pure functions (numbers in, :class:`Item` verdicts out,
    ``tests/unit/test_check.py``), and so are the passive :class:`Tally` and
    the drive links (frames in, frames and states out); :class:`BusSession`,
    :func:`listen` and :func:`run_jog` are the shell that owns the bus and the
    clock.

Limits
    The two drive profiles above (the packaged DBC or ``--dbc`` for the
    encoder and the native drives; CAN Simple 0.6 for ODrives, standard IDs,
    the node IDs of the scenario); one encoder, two drives; the gap estimate
    assumes torque-source drives (their command delay and current-loop lag
    from the scenario) and an inelastic hit. ODrive: the axes must be
    calibrated and IDLE at start (the check runs no calibration or startup
    sequence, and never sends Clear_Errors); the jog does not use their
    encoder estimates. Drive 2 is asked IDLE and CLOSED_LOOP_CONTROL again
    around every gap step; a real axis enters closed loop some milliseconds
    after the request, which the holds before drive 2 pushes (0.15 s) and
    before each step (0.8 s) cover; the jog waits for drive 1's Heartbeat to
    report it. Against the emulator, run it with ``--release running``: with
    its odrive default (``armed``) the brake only lets go once both axes are
    armed, and the sign of drive 1 (drive 2 disabled) reads no motion.
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import gc
import json
import logging
import math
import signal
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import can
import numpy as np

from dadhil.bus.busload import bus_load, frame_bits
from dadhil.bus.shell import (
    EXIT_FAULT,
    EXIT_OK,
    EXIT_USAGE,
    OneLineParser,
    add_bus_arguments,
    apply_rig_bus,
    bus_kwargs,
    number,
    open_bus,
)
from dadhil.config import Scenario, load_scenario
from dadhil.errors import ConfigError, DadhilError
from dadhil.protocol import odrive
from dadhil.protocol.codec import (
    Codec,
    ControllerState,
    DriveMode,
    DriveState,
    EstopReason,
    FrameError,
    Node,
    fault_names,
)
from dadhil.protocol.codec import enum_name as _enum_name
from dadhil.protocol.encoder import TWO_PI, counts_to_rad
from dadhil.protocol.odrive import AxisError, AxisState, OdriveCmd

log = logging.getLogger("dadhil.check")

DEFAULT_BITRATE = 1_000_000
GAP_TOLERANCE = 0.50
"""Relative error of the measured backlash gap that still passes.

Measured on the emulator (``paper``, 0.05 N m jog, the median of 3 steps per run,
5 native and 6 ODrive runs on a loaded 2-core VM): -12 % to +28 % on a correct
rig, +80 % to +98 % on one with twice the configured gap (3 runs). Timing the flight from the
command without the rig's command delay and half a period read +25 % to +58 %
(the flight's square is the gap); :class:`GapModel` now counts them. 50 % passes
the first and fails the second."""
RATE_WARN = 0.10  # a cyclic message 10 % off its DBC rate is a WARN, 50 % a FAIL
RATE_FAIL = 0.50
BUS_LOAD_WARN = 0.5
BUS_LOAD_FAIL = 0.8
NOISE_WARN_COUNTS = 3.0  # beyond the scenario's noise plus quantization
GRAVITY_MARGIN = 2.0  # the jog torque must beat gravity at the envelope's edge by this
HOLD_OMEGA = 15.0  # rad/s, natural frequency of the PD hold
HOLD_ZETA = 0.8
GAP_STEP_TRAVEL_RAD = 0.01  # the gap step ends when the load has moved this beyond free fall


class CheckError(DadhilError):
    """Bad input to ``dadhil check`` (refused before anything is sent)."""


class Verdict(enum.Enum):
    PASS = "PASS"
    WARN = "WARN"
    FAIL = "FAIL"
    SKIP = "SKIP"  # not measured (a previous step failed or was not asked for)


@dataclass(frozen=True)
class Item:
    """One line of the report: what was checked, the figure, the verdict, what to do."""

    name: str
    verdict: Verdict
    value: str
    advice: str = ""
    figures: dict[str, Any] = field(default_factory=dict)


def overall(items: Sequence[Item]) -> Verdict:
    """FAIL if any item fails, else PASS (WARN and SKIP items do not fail a check)."""
    return Verdict.FAIL if any(i.verdict is Verdict.FAIL for i in items) else Verdict.PASS


# --------------------------------------------------------------------------- passive core


@dataclass
class AxisObservation:
    """What the passive listen heard of one ODrive axis (the ``odrive`` profile)."""

    node_id: int
    heartbeats: int = 0
    malformed: int = 0  # Heartbeat / Get_Encoder_Estimates frames that do not parse
    estimates: int = 0  # Get_Encoder_Estimates (informative: the load angle is ENC_POS)
    state: int | None = None  # AxisState of the last Heartbeat (None: not heard)
    error: int = 0  # OR of the Axis_Error bits seen
    commands: int = 0  # Set_Input_Torque / Set_Axis_State / Set_Controller_Mode heard for it


@dataclass(frozen=True)
class Observation:
    """What the passive listen saw, as plain numbers (the input of :func:`judge_passive`)."""

    window_s: float
    counts: dict[str, int]  # accepted frames per message name
    rejected: dict[str, int]  # E2E rejections by reason
    drive_state: dict[int, int | None]  # last DriveState value per drive (None: not heard)
    drive_fault: dict[int, int]  # OR of the fault bits seen per drive
    encoder_counts: list[int]
    heartbeat_states: list[int]  # CTRL_HEARTBEAT states heard from another controller
    busy_s: float  # bus time of every frame heard
    bitrate: int
    profile: str = "dadhil"
    axes: dict[int, AxisObservation] = field(default_factory=dict)  # odrive: drive -> its axis


class Tally:
    """The passive listen's counting, frame by frame: frames in, an :class:`Observation` out.

    Pure (no clock, no bus): :func:`listen` feeds it what the bus delivers. DBC
    frames go through the codec's E2E receiver; with the ``odrive`` profile the
    frames of the two axes' node IDs are parsed with :mod:`dadhil.protocol.odrive`
    (CAN Simple has no E2E), every other ID only counts for the bus load.
    """

    def __init__(self, codec: Codec, scenario: Scenario, bitrate: int) -> None:
        self.bitrate = bitrate
        self.profile = scenario.drive.profile
        self.rx = codec.receiver(None)
        self.names = {codec.frame_id(n): n for n in codec.messages}
        self.counts: dict[str, int] = {}
        self.state: dict[int, int | None] = {1: None, 2: None}
        self.faults = {1: 0, 2: 0}
        self.enc: list[int] = []
        self.hbs: list[int] = []
        self.busy = 0.0
        self.axes: dict[int, AxisObservation] = {}
        self._axis_of: dict[int, int] = {}  # ODrive node ID -> drive
        if self.profile == "odrive":
            for k, node in enumerate(odrive_nodes(scenario), start=1):
                self.axes[k] = AxisObservation(node)
                self._axis_of[node] = k

    def add(self, msg: can.Message) -> None:
        bits = frame_bits(
            len(msg.data),
            extended=msg.is_extended_id,
            fd=msg.is_fd,
            bitrate_switch=msg.bitrate_switch,
            remote=msg.is_remote_frame,
            error=msg.is_error_frame,
        )
        self.busy += bits.duration(self.bitrate)
        if msg.is_error_frame or msg.is_extended_id or msg.is_remote_frame:
            return
        fid = msg.arbitration_id
        k = self._axis_of.get(fid >> odrive.CMD_BITS)
        if k is not None:
            self._axis(self.axes[k], fid & ((1 << odrive.CMD_BITS) - 1), bytes(msg.data), fid)
            return
        if fid not in self.names:
            return
        try:
            name, values = self.rx.unpack(fid, msg.data)
        except FrameError:
            return
        self.counts[name] = self.counts.get(name, 0) + 1
        if name == "ENC_POS":
            self.enc.append(values[0])
        elif name in ("DRV1_STATUS", "DRV2_STATUS"):
            k = 1 if name == "DRV1_STATUS" else 2
            self.state[k] = values[0]
            self.faults[k] |= values[1] & ~8  # CLAMP is a flag, not a fault
        elif name == "CTRL_HEARTBEAT":
            self.hbs.append(values[0])

    @staticmethod
    def _axis(axis: AxisObservation, cmd: int, data: bytes, fid: int) -> None:
        try:
            if cmd == OdriveCmd.HEARTBEAT:
                beat = odrive.parse_heartbeat(data, fid)
                axis.heartbeats += 1
                axis.state = int(beat.axis_state)
                axis.error |= int(beat.axis_error)
            elif cmd == OdriveCmd.GET_ENCODER_ESTIMATES:
                odrive.parse_encoder_estimates(data, fid)
                axis.estimates += 1
            elif cmd in _ODRIVE_COMMANDS:
                axis.commands += 1  # only a controller sends these, and we send nothing
        except FrameError:
            axis.malformed += 1

    def observation(self, window_s: float) -> Observation:
        return Observation(
            window_s=window_s,
            counts=dict(self.counts),
            rejected={k: v for k, v in self.rx.stats.by_reason().items() if k != "unknown_id"},
            drive_state=dict(self.state),
            drive_fault=dict(self.faults),
            encoder_counts=list(self.enc),
            heartbeat_states=list(self.hbs),
            busy_s=self.busy,
            bitrate=self.bitrate,
            profile=self.profile,
            axes={k: dataclasses.replace(a) for k, a in self.axes.items()},
        )


_ODRIVE_COMMANDS = (
    OdriveCmd.SET_INPUT_TORQUE,
    OdriveCmd.SET_AXIS_STATE,
    OdriveCmd.SET_CONTROLLER_MODE,
)


def odrive_nodes(scenario: Scenario) -> tuple[int, int]:
    """CAN Simple node IDs of drive 1 and drive 2 (``[drive] odrive_node1/2``)."""
    return scenario.drive.odrive_node1, scenario.drive.odrive_node2


def check_profile(scenario: Scenario, codec: Codec) -> None:
    """Refuse (:class:`CheckError`) ODrive node IDs whose 32 frame IDs hold a DBC message."""
    if scenario.drive.profile != "odrive":
        return
    for k, node in enumerate(odrive_nodes(scenario), start=1):
        lo, hi, clash = odrive.dbc_clash(codec, node)
        if clash:
            raise CheckError(
                f"drive.odrive_node{k} = {node} of {scenario.source}: its IDs "
                f"0x{lo:03X}..0x{hi:03X} hold {', '.join(clash)} of the DBC"
            )


_SENDER = {
    "ENC_POS": ("ENC", "is the encoder node powered and on this bus"),
    "DRV1_STATUS": ("DRV1", "is drive 1 powered and on this bus"),
    "DRV2_STATUS": ("DRV2", "is drive 2 powered and on this bus"),
}


def judge_rate(
    name: str,
    count: int,
    window_s: float,
    cycle_s: float,
    bitrate: int,
    *,
    sender: tuple[str, str] | None = None,
    reference: str = "DBC",
    setting: str = "its cycle time setting",
) -> Item:
    """A cyclic message: heard at all, and at its rate (10 % off WARN, 50 % FAIL, after
    one frame's slack for the window's edges).

    ``cycle_s`` is the DBC's cycle time (``reference`` "DBC") or another
    documented one; ``sender``: (node, what to ask when it is silent), by
    default that of the DBC message ``name``; ``setting``: where the sender's
    rate is set.
    """
    node, question = _SENDER[name] if sender is None else sender
    expected = window_s / cycle_s
    figures = {"count": count, "rate_hz": count / window_s, "expected_rate_hz": 1.0 / cycle_s}
    if count == 0:
        return Item(
            name,
            Verdict.FAIL,
            "not heard",
            f"{name} not heard: {question} at {bitrate / 1e6:g} Mbit/s?",
            figures,
        )
    ratio = count / expected
    value = f"{count / window_s:.1f} Hz ({reference} {1.0 / cycle_s:g} Hz)"
    # A window holds one frame more or fewer than its length says, whatever the rate.
    off = max(abs(count - expected) - 1.0, 0.0) / expected
    if off > RATE_FAIL:
        return Item(
            name,
            Verdict.FAIL,
            value,
            f"{node} sends {name} at {ratio:.0%} of its {reference} rate: check {setting} "
            "and the bus load",
            figures,
        )
    if off > RATE_WARN:
        return Item(
            name,
            Verdict.WARN,
            value,
            f"{node} rate is {ratio:.0%} of the {reference}'s: frames lost or a slow host",
            figures,
        )
    return Item(name, Verdict.PASS, value, "", figures)


def judge_other_controller(states: Sequence[int], axis_commands: int = 0) -> Item:
    """A second controller on the bus while we send nothing: FAIL.

    ``states``: the CTRL_HEARTBEAT states heard; ``axis_commands``: the
    ``odrive`` profile's Set_Input_Torque / Set_Axis_State / Set_Controller_Mode
    frames heard for our two nodes.
    """
    if not states and not axis_commands:
        return Item("other controller", Verdict.PASS, "none", "")
    parts = []
    if states:
        names = sorted({_enum_name(ControllerState, s) for s in states})
        parts.append(f"{len(states)} CTRL_HEARTBEAT ({', '.join(names)})")
    if axis_commands:
        parts.append(f"{axis_commands} ODrive commands to our nodes")
    return Item(
        "other controller",
        Verdict.FAIL,
        ", ".join(parts),
        "another controller is on the bus: stop it (dadhil run / hil, odrivetool, a script) "
        "before checking or running",
        {"heartbeats": len(states), "axis_commands": axis_commands},
    )


def judge_e2e(rejected: dict[str, int]) -> Item:
    """E2E rejections by reason: any CRC, DLC or value error is a FAIL, counter jumps a WARN."""
    total = sum(rejected.values())
    value = "none" if total == 0 else ", ".join(f"{k} {v}" for k, v in rejected.items() if v)
    hard = rejected.get("crc", 0) + rejected.get("dlc", 0) + rejected.get("value", 0)
    if hard:
        return Item(
            "E2E",
            Verdict.FAIL,
            value,
            "corrupted frames: check termination (60 ohm between CAN_H and CAN_L), "
            "wiring, and that every node uses this DBC",
            dict(rejected),
        )
    if total:
        return Item(
            "E2E",
            Verdict.WARN,
            value,
            "counter jumps or repeats: frames are lost or repeated (bus load, a slow host)",
            dict(rejected),
        )
    return Item("E2E", Verdict.PASS, value, "", dict(rejected))


def judge_drive(drive: int, state: int | None, faults: int) -> Item:
    """A drive's reported state: IDLE is ready, BOOT a WARN, ARMED or FAULT a FAIL."""
    name = f"DRV{drive} state"
    if state is None:
        return Item(name, Verdict.SKIP, "not heard", "")
    st = _enum_name(DriveState, state)
    value = f"{st}, faults {fault_names(faults)}"
    figures = {"state": st, "faults": faults}
    if state == DriveState.FAULT:
        return Item(
            name,
            Verdict.FAIL,
            value,
            f"drive {drive} in FAULT ({fault_names(faults)}): fix the cause, a DISABLE "
            "command clears it",
            figures,
        )
    if state == DriveState.ARMED:
        return Item(
            name,
            Verdict.FAIL,
            value,
            f"drive {drive} is ARMED with no controller of ours: something else commands it",
            figures,
        )
    if state == DriveState.BOOT:
        return Item(name, Verdict.WARN, value, f"drive {drive} still booting: check again", figures)
    return Item(name, Verdict.PASS, value, "", figures)


def clear_errors_line(node_id: int, channel: str = "can0") -> str:
    """How an operator clears an axis' latched errors: odrivetool, or one ``cansend`` frame."""
    fid = odrive.frame_id(node_id, OdriveCmd.CLEAR_ERRORS)
    return (
        f"odrivetool: odrv0.clear_errors(), or `cansend {channel} "
        f"{fid:03X}#{odrive.clear_errors().hex().upper()}` (Clear_Errors)"
    )


def judge_axis(drive: int, axis: AxisObservation, channel: str = "can0") -> Item:
    """An ODrive axis' Heartbeat: IDLE is ready, an axis error or closed loop a FAIL.

    A state other than IDLE and CLOSED_LOOP_CONTROL (startup, a calibration)
    is a WARN. The advice for an error names the flags (:class:`AxisError`)
    and the operator's reset (Clear_Errors, :func:`clear_errors_line`):
    dadhil never clears an error itself.
    """
    name = f"DRV{drive} state"
    if axis.state is None:
        return Item(name, Verdict.SKIP, "not heard", "")
    st = _enum_name(AxisState, axis.state)
    flags = axis_error_names(axis.error)
    value = f"{st}, axis error {flags} (ODrive node {axis.node_id})"
    figures = {"state": st, "axis_error": axis.error, "node_id": axis.node_id}
    if axis.error:
        return Item(
            name,
            Verdict.FAIL,
            value,
            f"drive {drive} (ODrive node {axis.node_id}) has latched {flags}: fix the cause, "
            f"then clear it ({clear_errors_line(axis.node_id, channel)}); it stays IDLE",
            figures,
        )
    if axis.state == AxisState.CLOSED_LOOP_CONTROL:
        return Item(
            name,
            Verdict.FAIL,
            value,
            f"drive {drive} is in CLOSED_LOOP_CONTROL with no controller of ours: something "
            "else commands it (or its startup sequence enters closed loop: turn that off)",
            figures,
        )
    if axis.state != AxisState.IDLE:
        return Item(
            name,
            Verdict.WARN,
            value,
            f"drive {drive} is in {st}, not IDLE: let it finish (startup, calibration), "
            "then check again",
            figures,
        )
    return Item(name, Verdict.PASS, value, "", figures)


def axis_error_names(error: int) -> str:
    """``Axis_Error`` bits by name (``NONE`` for 0; unnamed bits in hex)."""
    if not error:
        return "NONE"
    known = AxisError(error)
    names = [flag.name for flag in AxisError if flag and flag in known and flag.name]
    rest = error & ~sum(int(f) for f in AxisError)
    if rest:
        names.append(f"0x{rest:x}")
    return "|".join(names)


def judge_axis_link(drive: int, axis: AxisObservation, window_s: float, bitrate: int) -> Item:
    """An axis' Heartbeat rate against the firmware default (and its malformed frames)."""
    node = axis.node_id
    name = f"DRV{drive} Heartbeat"
    if axis.malformed:
        return Item(
            name,
            Verdict.FAIL,
            f"{axis.malformed} malformed frames from node {node}",
            f"ODrive node {node} sends frames that are not CAN Simple 0.6 (firmware 0.6.x?), "
            "or another device uses its IDs",
            {"malformed": axis.malformed},
        )
    return judge_rate(
        name,
        axis.heartbeats,
        window_s,
        odrive.HEARTBEAT_CYCLE_S,
        bitrate,
        sender=(
            f"ODrive node {node}",
            f"is drive {drive}'s ODrive powered, on this bus, at node ID {node} "
            f"(drive.odrive_node{drive}) and",
        ),
        reference="ODrive default",
        setting="axis.config.can.heartbeat_msg_rate_ms",
    )


def judge_estimates(
    drive: int,
    axis: AxisObservation,
    window_s: float,
    bitrate: int = DEFAULT_BITRATE,
    needed_period_s: float | None = None,
) -> Item:
    """Get_Encoder_Estimates: informative when the load angle is the ENC_POS node's;
    with a motor-side ``angle_source`` (``needed_period_s``: the loop period) they are
    the controller's reading and must come every period."""
    name = f"DRV{drive} encoder estimates"
    if needed_period_s is not None:
        node = axis.node_id
        return judge_rate(
            name,
            axis.estimates,
            window_s,
            needed_period_s,
            bitrate,
            sender=(
                f"ODrive node {node}",
                f"the controller reads its angle from them (drive.angle_source): is node "
                f"{node} sending Get_Encoder_Estimates",
            ),
            reference="loop",
            setting=f"axis.config.can.encoder_msg_rate_ms = {needed_period_s * 1e3:g}",
        )
    rate = axis.estimates / window_s
    figures = {"count": axis.estimates, "rate_hz": rate}
    if not axis.estimates:
        return Item(
            name, Verdict.SKIP, "not heard (informative: the jog reads ENC_POS)", "", figures
        )
    default = 1.0 / odrive.ENCODER_ESTIMATES_CYCLE_S
    return Item(name, Verdict.PASS, f"{rate:.1f} Hz (ODrive default {default:g} Hz)", "", figures)


def encoder_stats(counts: Sequence[int], counts_per_rev: int) -> tuple[float, float]:
    """Mean angle (rad, the middle of the mean count) and std (counts) of the readings."""
    if not counts:
        return math.nan, math.nan
    mean = statistics.fmean(counts)
    std = statistics.pstdev(counts) if len(counts) > 1 else 0.0
    return counts_to_rad(0, counts_per_rev) + mean * TWO_PI / counts_per_rev, std


def judge_encoder(counts: Sequence[int], counts_per_rev: int, noise_rad: float) -> Item:
    """Encoder noise over the window against the scenario's noise plus quantization."""
    if not counts:
        return Item("encoder", Verdict.SKIP, "no reading", "")
    mean, std = encoder_stats(counts, counts_per_rev)
    q = TWO_PI / counts_per_rev
    expected = math.hypot(noise_rad / q, math.sqrt(1 / 12))
    value = f"{mean:+.4f} rad, std {std:.2f} counts ({counts_per_rev} counts/rev)"
    figures = {"mean_rad": mean, "std_counts": std, "expected_std_counts": expected}
    if std > expected + NOISE_WARN_COUNTS:
        return Item(
            "encoder",
            Verdict.WARN,
            value,
            f"noisier than the scenario's {expected:.2f} counts: is the rig moving, "
            "or the encoder cable shielded?",
            figures,
        )
    return Item("encoder", Verdict.PASS, value, "", figures)


def judge_busload(load: float) -> Item:
    """Worst-case bus load over the window: 50 % WARN, 80 % FAIL."""
    value = f"{load:.1%}"
    figures = {"bus_load": load}
    if load > BUS_LOAD_FAIL:
        return Item(
            "bus load", Verdict.FAIL, value, "bus nearly saturated: raise the bitrate", figures
        )
    if load > BUS_LOAD_WARN:
        return Item(
            "bus load", Verdict.WARN, value, "little headroom left for the controller", figures
        )
    return Item("bus load", Verdict.PASS, value, "", figures)


def judge_passive(
    obs: Observation, codec: Codec, scenario: Scenario, channel: str = "can0"
) -> list[Item]:
    """Every passive item from one :class:`Observation`, in its drive profile's terms.

    ``channel``: the SocketCAN interface the ``cansend`` advice names.
    """
    # The encoder sends at the loop rate (the DBC's cycle time is its nominal 1 kHz).
    count = obs.counts.get("ENC_POS", 0)
    cycle = scenario.period_s
    nominal = codec.cycle_time_s("ENC_POS")
    assert nominal is not None  # cyclic by the DBC contract
    if abs(cycle - nominal) < 1e-9:
        items = [judge_rate("ENC_POS", count, obs.window_s, cycle, obs.bitrate)]
    else:
        items = [
            judge_rate(
                "ENC_POS",
                count,
                obs.window_s,
                cycle,
                obs.bitrate,
                reference="loop",
                setting="the encoder's rate against loop.rate_hz",
            )
        ]
    if obs.profile == "odrive":
        for k, axis in sorted(obs.axes.items()):
            items.append(judge_axis_link(k, axis, obs.window_s, obs.bitrate))
            source = scenario.drive.angle_source
            reads = source == "motor" or (source == "motor1" and k == 1)
            period = scenario.period_s if reads else None
            items.append(judge_estimates(k, axis, obs.window_s, obs.bitrate, period))
    else:
        for name in ("DRV1_STATUS", "DRV2_STATUS"):
            status_cycle = codec.cycle_time_s(name)
            assert status_cycle is not None
            count = obs.counts.get(name, 0)
            items.append(judge_rate(name, count, obs.window_s, status_cycle, obs.bitrate))
    commands = sum(a.commands for a in obs.axes.values())
    items.append(judge_other_controller(obs.heartbeat_states, commands))
    items.append(judge_e2e(obs.rejected))  # the DBC's frames (ENC_POS in both profiles)
    for drive in (1, 2):
        if obs.profile == "odrive":
            items.append(judge_axis(drive, obs.axes[drive], channel))
        else:
            state, faults = obs.drive_state.get(drive), obs.drive_fault.get(drive, 0)
            items.append(judge_drive(drive, state, faults))
    items.append(
        judge_encoder(
            obs.encoder_counts, scenario.encoder.counts_per_rev, scenario.encoder.noise_rad
        )
    )
    items.append(judge_busload(bus_load(obs.busy_s, obs.window_s)))
    return items


# --------------------------------------------------------------------------- jog core


@dataclass(frozen=True)
class JogLimits:
    torque_nm: float
    envelope_rad: float


def gravity_torque_nm(scenario: Scenario, angle_rad: float) -> float:
    """Motor-side torque gravity exerts at a load angle: m g l |sin| / N."""
    p = scenario.plant
    return p.mass_kg * p.gravity_m_s2 * p.com_distance_m * abs(math.sin(angle_rad)) / p.gear_ratio


def check_jog_limits(
    scenario: Scenario, torque_nm: float | None, envelope_rad: float | None
) -> JogLimits:
    """The jog's limits, refused (:class:`CheckError`) before anything is sent."""
    if torque_nm is None or envelope_rad is None:
        raise CheckError("--jog needs --torque-limit NM and --envelope-rad RAD")
    limit = scenario.drive.torque_limit_nm
    if not 0 < torque_nm <= limit:
        raise CheckError(
            f"--torque-limit {torque_nm:g}: expected 0 < NM <= the drive limit "
            f"drive.torque_limit_nm = {limit:g} of {scenario.source}"
        )
    if not 0 < envelope_rad <= 1.0:
        raise CheckError(f"--envelope-rad {envelope_rad:g}: expected 0 < RAD <= 1")
    edge = abs(scenario.plant.initial_angle_rad) + envelope_rad
    need = GRAVITY_MARGIN * gravity_torque_nm(scenario, min(edge, math.pi / 2))
    if torque_nm < need:
        raise CheckError(
            f"--torque-limit {torque_nm:g}: gravity at the envelope's edge needs at least "
            f"{need:.4g} N m for the jog's direction to be the drive's"
        )
    return JogLimits(torque_nm, envelope_rad)


def judge_sign(drive: int, moved_rad: float | None, envelope_rad: float) -> Item:
    """Drive 1 positive must move the load positive, drive 2 positive negative.

    ``moved_rad``: load travel caused by a positive command on the drive (None:
    not measured). Less than 1 % of the envelope is no evidence either way.
    """
    name = f"DRV{drive} sign"
    if moved_rad is None:
        return Item(name, Verdict.SKIP, "not measured", "")
    want = 1.0 if drive == 1 else -1.0
    value = f"{moved_rad:+.4f} rad for a positive command"
    figures = {"moved_rad": moved_rad}
    if abs(moved_rad) < 0.01 * envelope_rad:
        return Item(
            name,
            Verdict.FAIL,
            value,
            f"drive {drive} did not move the load: is its motor connected and the brake off?",
            figures,
        )
    if math.copysign(1.0, moved_rad) != want:
        way = "positive" if drive == 1 else "negative (mirrored mount)"
        return Item(
            name,
            Verdict.FAIL,
            value,
            f"drive {drive} sign is wrong: a positive command must move the load {way}; "
            "swap its motor phases or invert its torque sign in the drive",
            figures,
        )
    return Item(name, Verdict.PASS, value, "", figures)


@dataclass(frozen=True)
class GapModel:
    """What :func:`estimate_gap` assumes of the rig (all from the scenario, load side)."""

    rotor_accel: float  # N tau / J_m': the free rotor's acceleration relative to the load
    pair_accel: float  # N tau / (J + J_m'): the load's extra acceleration once in contact
    lag_s: float  # command delay, half a period and the current-loop lag: tau this late
    restitution: float = 0.0  # of the hit: the load gets (1 + e) times the inelastic momentum

    @classmethod
    def of(cls, scenario: Scenario, torque_nm: float) -> GapModel:
        p = scenario.plant
        n = p.gear_ratio
        jm = p.motor_inertia_kg_m2 * n * n
        j = p.load_inertia_kg_m2 + p.mass_kg * p.com_distance_m**2
        # A damped contact spring between the rotor and the (much heavier) load:
        # zeta = c_s / (2 sqrt(k_s J_m')), e = exp(-pi zeta / sqrt(1 - zeta^2)).
        zeta = p.mesh_damping_nms_rad / (2 * math.sqrt(p.mesh_stiffness_nm_rad * jm))
        e = math.exp(-math.pi * zeta / math.sqrt(1 - zeta * zeta)) if zeta < 1 else 0.0
        # The step reaches the rotor after the command delay (the rig's, from the
        # scenario), half a period on average (commands act at period boundaries),
        # and the current loop's lag: a flight timed from the send without them
        # reads long, and the gap (t_f squared) longer still.
        lag = scenario.drive.current_lag_s + scenario.loop.command_delay_s + 0.5 * scenario.period_s
        return cls(n * torque_nm / jm, n * torque_nm / (j + jm), lag, e)


def excess_model(model: GapModel, flight_s: float, t: float) -> float:
    """Load travel beyond free fall at ``t`` after the step, for a flight of ``flight_s``.

    After the hit (at ``lag + flight``) the load takes the rotor's momentum
    and the pair accelerates together: ``dv (t - t_hit) + a (t - t_hit)^2 / 2``
    with ``dv = (1 + e) a_pair * flight`` (the rotor's relative velocity a_r t_f
    times J_m' / (J + J_m'), times 1 + e for a hit with restitution e).
    """
    dt = t - model.lag_s - flight_s
    if dt <= 0:
        return 0.0
    kick = (1.0 + model.restitution) * model.pair_accel * flight_s
    return kick * dt + 0.5 * model.pair_accel * dt * dt


def estimate_gap(
    model: GapModel, times: Sequence[float], excess: Sequence[float]
) -> tuple[float, float]:
    """Backlash half gap alpha from one step: ``(alpha_rad, flight_s)``.

    ``times``: seconds since the step command; ``excess``: load travel beyond
    free fall (rad, signed in the step's direction). The flight time is the
    least-squares fit of :func:`excess_model` (a grid of 0.1 ms, 0..200 ms),
    and alpha = a_r t_f^2 / 4 (the rotor crosses 2 alpha from rest relative
    to the load). Raises ValueError with fewer than 10 samples.
    """
    if len(times) < 10 or len(times) != len(excess):
        raise ValueError("estimate_gap needs at least 10 samples of times and excess")
    tf = np.arange(2001)[:, None] * 1e-4
    dt = np.maximum(np.asarray(times)[None, :] - model.lag_s - tf, 0.0)
    kick = 1.0 + model.restitution
    predicted = model.pair_accel * (kick * tf * dt + 0.5 * dt * dt)  # excess_model, vectorised
    cost = ((np.asarray(excess)[None, :] - predicted) ** 2).sum(axis=1)
    best = float(tf[int(np.argmin(cost)), 0])
    return model.rotor_accel * best * best / 4.0, best


def judge_gap(measured: Sequence[float], configured: float, tolerance: float) -> Item:
    """Median of the measured half gaps against ``plant.backlash_half_gap_rad``."""
    if not measured:
        return Item("backlash gap", Verdict.SKIP, "not measured", "")
    med = statistics.median(measured)
    rel = (med - configured) / configured if configured > 0 else math.inf
    value = f"half gap {med * 1e3:.1f} mrad (scenario {configured * 1e3:.1f} mrad, {rel:+.0%})"
    figures = {"measured_rad": list(measured), "median_rad": med, "configured_rad": configured}
    figures["relative_error"] = rel
    if abs(rel) > tolerance:
        return Item(
            "backlash gap",
            Verdict.FAIL,
            value,
            f"backlash gap off by {rel:+.0%} (tolerance {tolerance:.0%}): set "
            "plant.backlash_half_gap_rad to the rig's, or fix the gear mesh",
            figures,
        )
    return Item("backlash gap", Verdict.PASS, value, "", figures)


def judge_preload(holds: dict[float, bool], bias_nm: float) -> Item:
    """``holds``: preload tried -> the load stayed still. The configured bias must hold."""
    if not holds:
        return Item("preload", Verdict.SKIP, "not measured", "")
    held = sorted(b for b, ok in holds.items() if ok)
    smallest = held[0] if held else None
    figures = {"tried_nm": {f"{b:g}": ok for b, ok in holds.items()}, "smallest_nm": smallest}
    figures["bias_nm"] = bias_nm
    if smallest is None or not holds.get(bias_nm, False):
        return Item(
            "preload",
            Verdict.FAIL,
            f"the bias {bias_nm:g} N m does not hold the load still",
            "raise controller.bias_nm, or look for friction or ripple in the drives",
            figures,
        )
    return Item(
        "preload",
        Verdict.PASS,
        f"holds from {smallest:g} N m (bias {bias_nm:g} N m)",
        "",
        figures,
    )


def still(angles: Sequence[float], count_rad: float) -> bool:
    """The preload test's "the load stays still": the readings' std is below 3 counts.

    A mesh that opens under the hold chatters across its gap (a limit cycle of
    many counts); the hold's steady offset from the start angle (gravity over
    the PD's stiffness) is not the mesh's doing and is not judged.
    """
    if len(angles) < 10:
        return False
    return statistics.pstdev(angles) < 3 * count_rad


# --------------------------------------------------------------------------- the shell


class JogStop(Exception):
    """The jog stops now (envelope, a drive FAULT, a signal): the reason is the message."""


@dataclass
class _Reading:
    t: float
    theta: float
    omega: float


class Tx(NamedTuple):
    """A frame to send: standard 11-bit ID and payload."""

    arbitration_id: int
    data: bytes


class DriveLink:
    """The two drives in one profile's frames, as the jog sees them (docs/design.md §4.7).

    The jog speaks torques (``None``: disabled) and reads one
    :class:`~dadhil.protocol.codec.DriveState` per drive; a link turns the one
    into frames and the drives' reports into the other, as
    ``dadhil.node.supervisor`` does for each profile. Pure: frames out are
    returned, frames in are handed over; :class:`BusSession` moves them.
    """

    profile = ""
    disarm_window_s = 0.05
    """How long a disarm waits for every drive to stop reporting ARMED before the ESTOP."""

    def __init__(self) -> None:
        self.state: dict[int, DriveState | None] = {1: None, 2: None}

    @property
    def armed(self) -> bool:
        return DriveState.ARMED in self.state.values()

    def commands(self, tau1: float | None, tau2: float | None) -> list[Tx]:
        """One cycle's commands to drive 1 and drive 2 (``None``: disabled)."""
        raise NotImplementedError

    def with_heartbeat(self) -> list[Tx]:
        """Frames that go out with each controller heartbeat."""
        return []

    def receive(self, arbitration_id: int, data: bytes) -> None:
        """A frame that is not ENC_POS: a drive's report updates :attr:`state`."""
        raise NotImplementedError

    def estop_frames(self) -> list[Tx]:
        """The profile's own stop, sent with the DBC's ESTOP."""
        return []

    def fault_text(self, drive: int) -> str:
        """What a drive in FAULT reports, for the jog's stop line."""
        raise NotImplementedError


class NativeLink(DriveLink):
    """``dadhil``: DRVn_CMD (torque, TORQUE / DISABLE; E2E) and DRVn_STATUS."""

    profile = "dadhil"
    disarm_window_s = 0.05  # DRVn_STATUS comes every 10 ms

    def __init__(self, codec: Codec) -> None:
        super().__init__()
        self.rx = codec.receiver(None)
        self._status = {codec.frame_id(f"DRV{k}_STATUS"): k for k in (1, 2)}
        self._cmd = {k: codec.encoder(f"DRV{k}_CMD", saturate=True) for k in (1, 2)}
        self.fault: dict[int, int] = {1: 0, 2: 0}
        self.torque_meas: dict[int, float] = {1: 0.0, 2: 0.0}

    def commands(self, tau1: float | None, tau2: float | None) -> list[Tx]:
        out = []
        for k, tau in ((1, tau1), (2, tau2)):
            enc = self._cmd[k]
            if tau is None:
                out.append(Tx(enc.frame_id, enc.pack(0.0, int(DriveMode.DISABLE))))
            else:
                out.append(Tx(enc.frame_id, enc.pack(tau, int(DriveMode.TORQUE))))
        return out

    def receive(self, arbitration_id: int, data: bytes) -> None:
        k = self._status.get(arbitration_id)
        if k is None:
            return
        try:
            _, values = self.rx.unpack(arbitration_id, data)
        except FrameError:
            return
        self.state[k] = DriveState(values[0])
        self.fault[k] = values[1]
        self.torque_meas[k] = values[2]

    def fault_text(self, drive: int) -> str:
        return fault_names(self.fault[drive])


drive_state_of = odrive.drive_state  # an ODrive Heartbeat as a DriveState, as the supervisor


class OdriveLink(DriveLink):
    """``odrive``: two ODrive axes in CAN Simple 0.6, as the supervisor drives them.

    Set_Input_Torque to both nodes every cycle (zero for a disabled axis; it
    feeds the axis watchdog); a torque after ``None`` arms the axis with
    Set_Controller_Mode (TORQUE_CONTROL, PASSTHROUGH) then Set_Axis_State
    (CLOSED_LOOP_CONTROL), ``None`` after a torque asks IDLE; each heartbeat
    asks again an axis that does not report what it was asked. The stop is the
    axes' Estop (which latches ESTOP_REQUESTED: an operator clears it).
    """

    profile = "odrive"
    disarm_window_s = 3 * odrive.HEARTBEAT_CYCLE_S  # IDLE shows in the next Heartbeat

    def __init__(self, nodes: tuple[int, int]) -> None:
        super().__init__()
        self.nodes = {1: nodes[0], 2: nodes[1]}
        self._beat = {odrive.frame_id(n, OdriveCmd.HEARTBEAT): k for k, n in self.nodes.items()}
        self._torque_id = {
            k: odrive.frame_id(n, OdriveCmd.SET_INPUT_TORQUE) for k, n in self.nodes.items()
        }
        self.requested: dict[int, bool | None] = {1: None, 2: None}  # closed loop asked
        self.axis_error: dict[int, int] = {1: 0, 2: 0}
        self.axis_state: dict[int, AxisState | None] = {1: None, 2: None}
        self.malformed = 0

    def _request(self, drive: int, closed_loop: bool) -> list[Tx]:
        self.requested[drive] = closed_loop
        return [Tx(fid, data) for fid, data in odrive.axis_request(self.nodes[drive], closed_loop)]

    def commands(self, tau1: float | None, tau2: float | None) -> list[Tx]:
        out: list[Tx] = []
        torques = ((1, tau1), (2, tau2))
        for k, tau in torques:
            if self.requested[k] != (tau is not None):
                out += self._request(k, tau is not None)  # before the torque: it applies at once
        for k, tau in torques:
            out.append(Tx(self._torque_id[k], odrive.set_input_torque(0.0 if tau is None else tau)))
        return out

    def with_heartbeat(self) -> list[Tx]:
        out: list[Tx] = []
        for k, want in self.requested.items():
            if want is not None and want != (self.state[k] is DriveState.ARMED):
                out += self._request(k, want)
        return out

    def receive(self, arbitration_id: int, data: bytes) -> None:
        k = self._beat.get(arbitration_id)
        if k is None:
            return
        try:
            beat = odrive.parse_heartbeat(data, arbitration_id)
        except FrameError:
            self.malformed += 1
            return
        self.axis_error[k] = int(beat.axis_error)
        self.axis_state[k] = beat.axis_state
        self.state[k] = drive_state_of(beat)

    def estop_frames(self) -> list[Tx]:
        return [
            Tx(odrive.frame_id(n, OdriveCmd.ESTOP), odrive.estop()) for n in self.nodes.values()
        ]

    def fault_text(self, drive: int) -> str:
        return (
            f"ODrive node {self.nodes[drive]} axis error {axis_error_names(self.axis_error[drive])}"
        )


def drive_link(scenario: Scenario, codec: Codec) -> DriveLink:
    """The link of the scenario's ``[drive] profile``."""
    if scenario.drive.profile == "odrive":
        return OdriveLink(odrive_nodes(scenario))
    return NativeLink(codec)


MIN_DISARM_S = 0.05  # a disarm sends its commands at least this long


class BusSession:
    """The bus, the clock and the frames: everything the jog needs, nothing it decides.

    :meth:`cycle` sends the commands given (``None`` torque: disabled) through
    the profile's :class:`DriveLink`, and a heartbeat every 100 ms;
    :meth:`next_reading` waits for the next ENC_POS (the DBC's encoder in both
    profiles) and hands every other frame to the link.
    """

    def __init__(
        self, bus: can.BusABC, codec: Codec, scenario: Scenario, link: DriveLink | None = None
    ) -> None:
        self.bus = bus
        self.codec = codec
        self.scenario = scenario
        self.link = NativeLink(codec) if link is None else link
        self.rx = codec.receiver(None)
        self.cpr = scenario.encoder.counts_per_rev
        self.enc_id = codec.frame_id("ENC_POS")
        self._hb = codec.encoder("CTRL_HEARTBEAT")
        self._estop = codec.encoder("ESTOP")
        self.hb_state = ControllerState.INIT
        self._last_hb = -math.inf
        self.stop_reason: str | None = None
        self.last: _Reading | None = None

    @property
    def state(self) -> dict[int, DriveState | None]:
        return self.link.state

    def send(self, frames: Sequence[Tx]) -> float:
        """Send ``frames`` in order; return the wall time just before the first went out."""
        t = time.time()
        for f in frames:
            msg = can.Message(arbitration_id=f.arbitration_id, data=f.data, is_extended_id=False)
            self.bus.send(msg, timeout=0.01)
        return t

    def heartbeat(self, state: ControllerState) -> None:
        """CTRL_HEARTBEAT (the emulator's brake lets go on RUNNING) and the link's frames."""
        self.hb_state = state
        beat = Tx(self._hb.frame_id, self._hb.pack(int(state)))
        self.send([beat, *self.link.with_heartbeat()])
        self._last_hb = time.monotonic()

    def _frame(self, msg: can.Message) -> _Reading | None:
        if msg.arbitration_id != self.enc_id:
            self.link.receive(msg.arbitration_id, bytes(msg.data))
            return None
        try:
            _, values = self.rx.unpack(msg.arbitration_id, msg.data)
        except FrameError:
            return None
        return _Reading(msg.timestamp, counts_to_rad(values[0], self.cpr), values[1])

    def next_reading(self, timeout_s: float = 0.5, *, stoppable: bool = True) -> _Reading:
        deadline = time.monotonic() + timeout_s
        while True:
            if stoppable and self.stop_reason is not None:
                raise JogStop(self.stop_reason)
            left = deadline - time.monotonic()
            if left <= 0:
                raise JogStop(f"no ENC_POS for {timeout_s:g} s")
            msg = self.bus.recv(min(left, 0.05))
            if msg is None or msg.is_error_frame or msg.is_extended_id:
                continue
            reading = self._frame(msg)
            if reading is not None:
                self.last = reading
                return reading

    def cycle(self, tau1: float | None, tau2: float | None) -> float:
        """Commands now (None: disabled), and the heartbeat when 100 ms are up.

        Returns the wall time the commands went out (the bus time of ENC_POS).
        """
        t = self.send(self.link.commands(tau1, tau2))
        if time.monotonic() - self._last_hb >= 0.1:
            self.heartbeat(self.hb_state)
        return t

    def disarm(self) -> None:
        """Disable both until no drive reports ARMED (at least 50 ms, at most the
        link's window), then ESTOP (and the profile's own stop) if one still does."""
        start = time.monotonic()
        self.hb_state = ControllerState.STOPPING
        while True:
            elapsed = time.monotonic() - start
            if elapsed >= self.link.disarm_window_s:
                break
            if elapsed >= MIN_DISARM_S and not self.link.armed:
                break
            self.cycle(None, None)
            with _suppress_stop():
                self.next_reading(0.02, stoppable=False)
        if self.link.armed:
            log.warning("a drive still reports ARMED after the disarm: ESTOP")
            estop = Tx(
                self._estop.frame_id, self._estop.pack(int(Node.CTRL), int(EstopReason.FAULT))
            )
            self.send([estop, *self.link.estop_frames()])


class _suppress_stop:
    def __enter__(self) -> None:
        return None

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> bool:
        return exc_type is JogStop


def listen(
    bus: can.BusABC, codec: Codec, scenario: Scenario, seconds: float, bitrate: int
) -> Observation:
    """The passive part: read every frame for ``seconds`` into a :class:`Tally`; send nothing."""
    tally = Tally(codec, scenario, bitrate)
    start = time.monotonic()
    end = start + seconds
    while (left := end - time.monotonic()) > 0:
        msg = bus.recv(min(left, 0.1))
        if msg is not None:
            tally.add(msg)
    return tally.observation(time.monotonic() - start)


@dataclass
class JogResult:
    moved: dict[int, float | None] = field(default_factory=lambda: {1: None, 2: None})
    gap_traces: list[tuple[list[float], list[float]]] = field(default_factory=list)
    gaps: list[float] = field(default_factory=list)
    flights_s: list[float] = field(default_factory=list)
    preload_holds: dict[float, bool] = field(default_factory=dict)
    preload_stats: dict[str, tuple[float, float]] = field(
        default_factory=dict
    )  # mean off, std counts
    start_rad: float | None = None
    stopped: str | None = None


class _Jog:
    """The jog procedure of the module docstring, step by step, over a :class:`BusSession`."""

    def __init__(self, s: BusSession, scenario: Scenario, limits: JogLimits) -> None:
        self.s = s
        self.sc = scenario
        self.lim = limits
        p = scenario.plant
        self.n = p.gear_ratio
        self.j = p.load_inertia_kg_m2 + p.mass_kg * p.com_distance_m**2
        self.jm = p.motor_inertia_kg_m2 * self.n**2
        self.g = p.mass_kg * p.gravity_m_s2 * p.com_distance_m
        self.g *= 1.0 if p.orientation == "inverted" else -1.0
        jt = self.j + self.jm
        self.kp = (jt * HOLD_OMEGA**2 + max(self.g, 0.0)) / self.n  # motor side, per rad
        self.kd = 2 * HOLD_ZETA * jt * HOLD_OMEGA / self.n
        self.theta0 = 0.0
        self.r = JogResult()

    def reading(self) -> _Reading:
        rd = self.s.next_reading()
        if self.r.start_rad is not None and abs(rd.theta - self.theta0) > self.lim.envelope_rad:
            raise JogStop(
                f"load left the envelope: {rd.theta - self.theta0:+.3f} rad from the start"
            )
        for k in (1, 2):
            if self.s.state[k] == DriveState.FAULT:
                raise JogStop(f"drive {k} FAULT ({self.s.link.fault_text(k)})")
        return rd

    def pd(self, rd: _Reading, sign: float) -> float:
        u = -self.kp * (rd.theta - self.theta0) - self.kd * rd.omega
        u = max(-self.lim.torque_nm, min(self.lim.torque_nm, u))
        return sign * u

    def arm(self) -> None:
        s = self.s
        s.heartbeat(ControllerState.INIT)
        t_end = time.monotonic() + 10.0
        while not (s.state[1] in (DriveState.IDLE, DriveState.ARMED) and s.state[2] is not None):
            if time.monotonic() > t_end:
                raise JogStop(f"drives not IDLE within 10 s (DRV1 {s.state[1]}, DRV2 {s.state[2]})")
            self.reading()
            s.cycle(None, None)
        s.heartbeat(ControllerState.READY)
        while s.state[1] != DriveState.ARMED:
            if time.monotonic() > t_end:
                raise JogStop("drive 1 not ARMED within 10 s")
            self.reading()
            s.cycle(0.0, None)
        rd = self.reading()
        self.theta0 = rd.theta
        self.r.start_rad = rd.theta
        s.heartbeat(ControllerState.RUNNING)  # the emulator's brake lets go

    def sign1(self) -> None:
        tau = self.lim.torque_nm
        t0 = None
        while True:
            rd = self.reading()
            if t0 is None:
                t0 = rd.t
            el = rd.t - t0
            moved = rd.theta - self.theta0
            if abs(moved) >= 0.2 * self.lim.envelope_rad or el > 0.6:
                self.r.moved[1] = moved
                return
            self.s.cycle(tau * min(1.0, el / 0.03), None)

    def hold(
        self, seconds: float, sign1: float, tau2: Callable[[float], float | None]
    ) -> list[_Reading]:
        out: list[_Reading] = []
        t0 = None
        while True:
            rd = self.reading()
            t0 = rd.t if t0 is None else t0
            if rd.t - t0 > seconds:
                return out
            out.append(rd)
            self.s.cycle(self.pd(rd, sign1), tau2(rd.t - t0))

    def sign2(self, sign1: float) -> None:
        self.hold(0.6, sign1, lambda _t: None)
        before = self.hold(0.15, sign1, lambda _t: 0.0)
        push = 0.5 * self.lim.torque_nm
        during = self.hold(0.3, sign1, lambda t: push * min(1.0, t / 0.03))
        base = statistics.fmean(r.theta for r in _tail(before, 0.1))
        moved = statistics.fmean(r.theta for r in _tail(during, 0.1)) - base
        self.r.moved[2] = moved
        self.hold(0.3, sign1, lambda _t: None)

    def gap(self, repeats: int) -> None:
        tau = self.lim.torque_nm
        for _ in range(repeats):
            held = self.dual_hold(0.8, self.sc.controller.bias_nm)
            # Where the load would have gone without the step: a line through the
            # hold's last 30 ms (its residual motion), plus free fall below.
            tail = _tail(held, 0.03)
            slope, theta_h = np.polyfit(
                [r.t - tail[-1].t for r in tail], [r.theta for r in tail], 1
            )
            t_last = tail[-1].t
            direction = -1.0  # drive 1's rotor leaves its positive flank for the negative one
            a_g = self.g * math.sin(theta_h) / (self.j + self.jm)
            t_step = self.s.cycle(direction * tau, None)
            times, excess = [], []
            while True:
                rd = self.reading()
                t = rd.t - t_step
                if t > 0:
                    times.append(t)
                    free = 0.5 * a_g * t * t
                    line = theta_h + slope * (rd.t - t_last)
                    excess.append(direction * (rd.theta - line - free))
                # Enough after the hit for the fit, and back to the hold well inside the envelope.
                if (excess and excess[-1] > GAP_STEP_TRAVEL_RAD) or t > 0.2:
                    break
                self.s.cycle(direction * tau, None)
            # The fit runs after the jog: a stall here would trip the drives' watchdog.
            self.r.gap_traces.append((times, excess))

    def dual_hold(self, seconds: float, b: float) -> list[_Reading]:
        """Both drives, as the controller allocates: tau_1 - tau_2 = u, min(tau_1, tau_2) = b."""
        out: list[_Reading] = []
        t0 = None
        while True:
            rd = self.reading()
            t0 = rd.t if t0 is None else t0
            if rd.t - t0 > seconds:
                return out
            out.append(rd)
            u = self.pd(rd, 1.0)
            self.s.cycle(b + max(u, 0.0), b + max(-u, 0.0))

    def preload(self) -> None:
        bias = self.sc.controller.bias_nm
        count_rad = TWO_PI / self.s.cpr
        for b in (bias, bias / 2, bias / 4, bias / 8):
            angles = [r.theta for r in _tail(self.dual_hold(0.8, b), 0.3)]
            self.r.preload_holds[b] = still(angles, count_rad)
            self.r.preload_stats[f"{b:g}"] = (
                statistics.fmean(angles) - self.theta0 if angles else math.nan,
                statistics.pstdev(angles) / count_rad if len(angles) > 1 else math.nan,
            )


def _tail(readings: list[_Reading], seconds: float) -> list[_Reading]:
    """The readings of the last ``seconds`` (bus time): the same window at any loop rate."""
    if not readings:
        return readings
    start = readings[-1].t - seconds
    return [r for r in readings if r.t > start]


def run_jog(
    session: BusSession, scenario: Scenario, limits: JogLimits, gap_repeats: int = 3
) -> JogResult:
    """The whole jog; the drives are DISABLEd at the end whatever happens."""
    jog = _Jog(session, scenario, limits)
    gc_was = gc.isenabled()
    gc.disable()  # a collection in the middle of a step is a stall the drives see
    try:
        jog.arm()
        jog.sign1()
        m1 = jog.r.moved[1]
        if m1 is None or abs(m1) < 0.01 * limits.envelope_rad:
            return jog.r
        sign1 = math.copysign(1.0, m1)
        jog.sign2(sign1)
        m2 = jog.r.moved[2]
        if sign1 > 0 and m2 is not None and m2 < 0:
            jog.gap(gap_repeats)
            jog.preload()
    except JogStop as exc:
        jog.r.stopped = str(exc)
    finally:
        session.disarm()
        if gc_was:
            gc.enable()
    model = GapModel.of(scenario, limits.torque_nm)
    for times, excess in jog.r.gap_traces:
        try:
            alpha, tf = estimate_gap(model, times, excess)
        except ValueError:
            continue
        jog.r.gaps.append(alpha)
        jog.r.flights_s.append(tf)
    return jog.r


def judge_jog(r: JogResult, scenario: Scenario, limits: JogLimits) -> list[Item]:
    items = [
        judge_sign(1, r.moved[1], limits.envelope_rad),
        judge_sign(2, r.moved[2], limits.envelope_rad),
    ]
    items.append(judge_gap(r.gaps, scenario.plant.backlash_half_gap_rad, GAP_TOLERANCE))
    items.append(judge_preload(r.preload_holds, scenario.controller.bias_nm))
    if r.stopped is not None:
        items.append(
            Item(
                "jog",
                Verdict.FAIL,
                "stopped early",
                f"jog stopped: {r.stopped}",
                {"stopped": r.stopped},
            )
        )
    return items


# --------------------------------------------------------------------------- report


def render(items: Sequence[Item], verdict: Verdict) -> None:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    table = Table(title="dadhil check")
    for col in ("item", "verdict", "value", "what to do"):
        table.add_column(col)
    colour = {
        Verdict.PASS: "green",
        Verdict.WARN: "yellow",
        Verdict.FAIL: "red",
        Verdict.SKIP: "dim",
    }
    for i in items:
        v = f"[{colour[i.verdict]}]{i.verdict.value}[/]"
        table.add_row(escape(i.name), v, escape(i.value), escape(i.advice))
    console = Console(width=160)
    console.print(table)
    failed = [i.name for i in items if i.verdict is Verdict.FAIL]
    tail = f" ({', '.join(failed)})" if failed else ""
    console.print(f"overall: {verdict.value}{tail}", markup=False, highlight=False)


def to_json(items: Sequence[Item], verdict: Verdict, extra: dict[str, Any]) -> dict[str, Any]:
    return {
        "overall": verdict.value,
        "items": [{**dataclasses.asdict(i), "verdict": i.verdict.value} for i in items],
        **extra,
    }


def cmd_check(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario).with_rate_option(args.rate)
    if args.profile is not None:
        scenario = scenario.with_drive(profile=args.profile)
    limits = None
    if args.jog:
        limits = check_jog_limits(scenario, args.torque_limit, args.envelope_rad)
    elif args.torque_limit is not None or args.envelope_rad is not None:
        raise CheckError("--torque-limit and --envelope-rad go with --jog")
    codec = Codec.load(args.dbc)
    check_profile(scenario, codec)
    apply_rig_bus(args, scenario.bus)  # a rig file's [bus]: what the command line leaves out
    bitrate = int(args.bitrate or DEFAULT_BITRATE)
    bus = open_bus(args.interface, args.channel, args.bitrate, **bus_kwargs(args.bus_kwargs))
    profile = scenario.drive.profile
    extra: dict[str, Any] = {"scenario": scenario.name, "profile": profile, "bitrate": bitrate}
    if profile == "odrive":
        extra["odrive_nodes"] = list(odrive_nodes(scenario))
    # The cansend line of the advice names a SocketCAN interface: this one, or a placeholder.
    channel = str(args.channel) if args.interface == "socketcan" and args.channel else "can0"
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        obs = listen(bus, codec, scenario, args.listen_s, bitrate)
        items = judge_passive(obs, codec, scenario, channel)
        extra["passive"] = dataclasses.asdict(obs) | {"encoder_counts": len(obs.encoder_counts)}
        if limits is not None:
            session = BusSession(bus, codec, scenario, drive_link(scenario, codec))

            def on_signal(signum: int, _frame: Any) -> None:
                session.stop_reason = f"stopped by {signal.Signals(signum).name}"

            signal.signal(signal.SIGINT, on_signal)
            signal.signal(signal.SIGTERM, on_signal)
            result = run_jog(session, scenario, limits)
            items += judge_jog(result, scenario, limits)
            extra["jog"] = dataclasses.asdict(result) | {
                "torque_limit_nm": limits.torque_nm,
                "envelope_rad": limits.envelope_rad,
                "preload_holds": {f"{k:g}": v for k, v in result.preload_holds.items()},
            }
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        bus.shutdown()
    verdict = overall(items)
    render(items, verdict)
    if args.json is not None:
        try:
            args.json.write_text(
                json.dumps(to_json(items, verdict, extra), indent=2, default=str) + "\n"
            )
        except OSError as exc:
            raise ConfigError(f"cannot write {args.json}: {exc.strerror}") from None
    return EXIT_OK if verdict is Verdict.PASS else EXIT_FAULT


def add_check_command(subparsers: argparse._SubParsersAction) -> None:
    """``dadhil check``: the preflight before the first closed-loop run on a rig."""
    p = subparsers.add_parser(
        "check",
        help="preflight a rig: nodes, rates, E2E, drive states; --jog: signs, gap, preload",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    add_bus_arguments(p)
    p.add_argument("--scenario", default="paper", help="packaged scenario name or TOML file")
    p.add_argument(
        "--dbc",
        help="CAN database of the encoder, heartbeat and ESTOP, and of the drives with "
        "--profile dadhil (default: the packaged dadhil.dbc)",
    )
    p.add_argument(
        "--profile",
        choices=("dadhil", "odrive"),
        help="the drives' protocol: dadhil (our DBC, E2E) or odrive (CAN Simple 0.6 at the "
        "scenario's drive.odrive_node1/2); default: the scenario's [drive] profile",
    )
    p.add_argument(
        "--rate",
        type=number(0, lo_open=True),
        metavar="HZ",
        help="the rig's loop rate, Hz: the encoder's rate and the jog's (default: the scenario's)",
    )
    p.add_argument(
        "--listen-s",
        type=number(0.1, 60),
        default=2.0,
        metavar="S",
        help="passive listen time (default 2)",
    )
    p.add_argument("--json", type=Path, metavar="OUT.json", help="write every figure here")
    jog = p.add_argument_group("jog (sends commands: the rig moves)")
    jog.add_argument(
        "--jog", action="store_true", help="act as the controller: signs, backlash gap, preload"
    )
    jog.add_argument(
        "--torque-limit",
        type=number(0, lo_open=True),
        metavar="NM",
        help="largest drive torque of the jog (motor side), at most the scenario's drive limit",
    )
    jog.add_argument(
        "--envelope-rad",
        type=number(0, lo_open=True),
        metavar="RAD",
        help="stop at once when the load leaves this band around its start angle",
    )
    p.set_defaults(func=cmd_check)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m dadhil.app.check ...``: ``dadhil check`` before the CLI has it."""
    parser = OneLineParser(prog="dadhil")
    add_check_command(parser.add_subparsers(dest="command", parser_class=OneLineParser))
    args = parser.parse_args(["check", *(sys.argv[1:] if argv is None else argv)])
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format="dadhil: %(message)s")
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except DadhilError as exc:
        print(f"dadhil: error: {exc}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
